"""The study figures (matplotlib + seaborn), drawn from the tidy tables of
:mod:`gradvar.report.results`.

Every function returns one :class:`matplotlib.figure.Figure` with labelled axes and units; the
style (:func:`setup`) uses a white grid, large fonts and colour-blind-safe colours with line
styles that stay distinct in greyscale print. HOPG (history critic) is always blue and SHPG
(state-history critic) always orange; oracle-critic variants are dashed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import seaborn as sns
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import FixedLocator, LogFormatter, NullFormatter, ScalarFormatter

from gradvar.choices import FORMS

# seaborn's "colorblind" palette
_BLUE, _ORANGE, _GREEN, _RED, _PURPLE, _GREY = (
    "#0173b2",
    "#de8f05",
    "#029e73",
    "#d55e00",
    "#cc78bc",
    "#949494",
)
#: estimator -> (colour, line style, marker)
ESTIMATOR_STYLE = {
    "mc": (_GREY, "-", "o"),
    "mc-baseline": (_GREY, "--", "v"),
    "hopg": (_BLUE, "-", "s"),
    "shpg": (_ORANGE, "-", "^"),
    "hopg-oracle": (_BLUE, "--", "s"),
    "shpg-oracle": (_ORANGE, "--", "^"),
    "state": (_PURPLE, ":", "D"),
}
#: agent -> colour: the state-history critic agents orange, the history critic agents blue.
AGENT_COLOURS = {
    "asym-ac": _ORANGE,
    "asym-ac-ais": _RED,
    "sym-ac": _BLUE,
    "sym-ac-ais": _GREEN,
    "state-ac": _PURPLE,
}
AGENT_ORDER = ("asym-ac", "asym-ac-ais", "sym-ac", "sym-ac-ais", "state-ac")
CRITIC_COLOURS = {"V(h)": _BLUE, "V(h,s)": _ORANGE, "V(s)": _PURPLE}


def setup() -> None:
    """The shared style: readable on screen and in print."""
    sns.set_theme(style="whitegrid", context="notebook", font_scale=1.0)
    plt.rcParams.update(
        {
            "figure.dpi": 100,
            "savefig.dpi": 150,
            "axes.titlesize": 11,
            "axes.labelsize": 10,
            "legend.fontsize": 9,
            "lines.linewidth": 1.8,
            "figure.autolayout": False,
        }
    )


def _agent_of(variant: str) -> str:
    return variant.split(" (")[0]


def _variant_order(variants) -> list[str]:
    rank = {a: i for i, a in enumerate(AGENT_ORDER)}
    return sorted(set(variants), key=lambda v: (rank.get(_agent_of(v), len(rank)), v))


def _variant_colours(variants: list[str]) -> dict[str, str]:
    """One colour per variant: the agent's own for its first variant, others from a palette."""
    spare = iter(sns.color_palette("tab10", 10).as_hex() * 3)
    used, out = set(), {}
    for v in variants:
        colour = AGENT_COLOURS.get(_agent_of(v))
        if colour is None or colour in used:
            colour = next(c for c in spare if c not in used)
        used.add(colour)
        out[v] = colour
    return out


def _grid(n: int, ncols: int, width: float = 4.6, height: float = 3.4) -> tuple[Figure, np.ndarray]:
    ncols = max(1, min(n, ncols))
    nrows = max(1, math.ceil(n / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(width * ncols, height * nrows), squeeze=False)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    return fig, axes


class _PlainLogFormatter(LogFormatter):
    """Labels the ticks matplotlib would label, as plain numbers (0.2, 5, 1e+04)."""

    def __call__(self, x: float, pos: int | None = None) -> str:
        return f"{x:g}" if super().__call__(x, pos) else ""


def _log(ax, axis: str = "y") -> None:
    """A log axis labelled with plain numbers, minor ticks too on short ranges."""
    getattr(ax, f"set_{axis}scale")("log")
    target = ax.yaxis if axis == "y" else ax.xaxis
    target.set_major_formatter(_PlainLogFormatter(labelOnlyBase=False))
    target.set_minor_formatter(_PlainLogFormatter(labelOnlyBase=False, minor_thresholds=(1, 0.5)))


def _panel(ax, xlabel: str, ylabel: str, title: str, log_y: bool = False) -> None:
    """Labels, title and legend of one line-plot panel; ``log_y`` for positive quantities."""
    if log_y:
        _log(ax)
    ax.set(xlabel=xlabel, ylabel=ylabel, title=title)
    ax.legend(loc="best", fontsize=8)


def _batch_axis(ax, sizes) -> None:
    """log2 x axis with a tick at every minibatch size, labelled 1, 2, 4, ..."""
    ax.set_xscale("log", base=2)
    ax.xaxis.set_major_locator(FixedLocator(sorted(set(int(m) for m in sizes))))
    ax.xaxis.set_major_formatter(ScalarFormatter())
    ax.xaxis.set_minor_formatter(NullFormatter())


def _estimator_legend(fig: Figure, estimators: list[str]) -> None:
    """One legend under the figure showing each estimator's colour, line style and marker."""
    handles = [
        Line2D(
            [],
            [],
            color=ESTIMATOR_STYLE[e][0],
            linestyle=ESTIMATOR_STYLE[e][1],
            marker=ESTIMATOR_STYLE[e][2],
            label=e,
        )
        for e in estimators
    ]
    fig.legend(
        handles=handles,
        loc="lower center",
        ncol=len(handles),
        frameon=False,
        bbox_to_anchor=(0.5, 0.0),
        handlelength=3,
    )


def _finish(fig: Figure, title: str, legend_rows: int = 1) -> Figure:
    fig.suptitle(title, fontsize=12)
    fig.tight_layout(rect=(0, 0.06 * legend_rows, 1, 0.96))
    return fig


def learning_curves(
    curves: pd.DataFrame,
    band: str = "sd",
    optimal: Mapping[str, float | None] | None = None,
    ylabel: str = "undiscounted return",
) -> Figure:
    """Mean return against env steps per env (one panel each), a band of one sd or the 95% CI
    over seeds, and the env's optimal return as a dashed black line (Sinha & Mahajan, Fig. 2)."""
    envs = sorted(curves["env"].unique())
    fig, axes = _grid(len(envs), 3, *((6.4, 4.4) if len(envs) == 1 else (4.6, 3.4)))
    colours = _variant_colours(_variant_order(curves["variant"]))
    for ax, env in zip(axes.flat, envs):
        rows = curves[curves["env"] == env]
        for variant in _variant_order(rows["variant"]):
            c = rows[rows["variant"] == variant]
            n = int(c["n"].iloc[0])
            lo, hi = (
                (c["mean"] - c["sd"], c["mean"] + c["sd"])
                if band == "sd"
                else (c["ci_lo"], c["ci_hi"])
            )
            ax.plot(
                c["env_steps"],
                c["mean"],
                color=colours[variant],
                # AIS agents dash-dotted: asym-ac-ais apart from asym-ac also in greyscale
                linestyle="-." if _agent_of(variant).endswith("-ais") else "-",
                label=f"{variant} ({n} seed{'s' if n != 1 else ''})",
            )
            if n > 1:
                ax.fill_between(
                    c["env_steps"], lo, hi, color=colours[variant], alpha=0.2, linewidth=0
                )
        best = (optimal or {}).get(env)
        if best is not None:
            ax.axhline(best, color="black", linestyle="--", linewidth=1.2, label="optimal")
        ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))
        _panel(ax, "env steps", ylabel, env)
    what = "mean ± 1 sd" if band == "sd" else "mean and 95% CI"
    return _finish(fig, f"Learning curves ({what} over seeds)", legend_rows=0)


def _errorbar(ax, x, y, lo, hi, estimator: str) -> None:
    colour, style, marker = ESTIMATOR_STYLE.get(estimator, ("black", "-", "x"))
    y, lo, hi = (np.asarray(v, float) for v in (y, lo, hi))
    err = np.vstack([np.clip(y - lo, 0, None), np.clip(hi - y, 0, None)])
    err = np.where(np.isfinite(err), err, 0.0)
    ax.errorbar(
        x,
        y,
        yerr=err,
        color=colour,
        linestyle=style,
        marker=marker,
        markersize=5,
        capsize=3,
        label=estimator,
    )


def one_form(frame: pd.DataFrame) -> pd.DataFrame:
    """The rows of one weight form, the paper's Q form where it was measured: a measurement
    of both forms holds each estimator twice, and a figure draws one."""
    if "form" not in frame or frame["form"].nunique() <= 1:
        return frame
    forms = [f for f in FORMS if f in set(frame["form"])]
    return frame[frame["form"] == forms[0]]


def minibatch_scaling(summary: pd.DataFrame, title: str) -> Figure:
    """Per checkpoint (one row each): per-episode variance M tr Cov and tr Cov against M
    (log-log), and the cosine against M with its 95% CI (Ilyas et al. 2020): to the true
    gradient, noise-corrected, where it was measured, else the raw cosine to g_ref; a
    reference that did not resolve G is said so in the panel. One weight form
    (:func:`one_form`)."""
    summary = one_form(summary)
    steps = sorted(summary["checkpoint_steps"].unique())
    fig, axes = plt.subplots(len(steps), 3, figsize=(14, 3.6 * len(steps)), squeeze=False)
    unit = str(summary["unit"].iloc[0]) if "unit" in summary else "episodes"
    for row, step in zip(axes, steps):
        rows = summary[summary["checkpoint_steps"] == step]
        # the noise-corrected cosine where it was measured (the raw one is shrunk by g_ref's
        # own noise), and the reference's resolution said in the panel itself
        corrected = "cos_true_mean" in rows and rows["cos_true_mean"].notna().any()
        split = rows["ref_split_half_cos"].iloc[0] if "ref_split_half_cos" in rows else math.nan
        for est in [e for e in ESTIMATOR_STYLE if e in set(rows["estimator"])]:
            r = rows[rows["estimator"] == est].sort_values("batch_size")
            m = r["batch_size"].to_numpy()
            _errorbar(
                row[0],
                m,
                r["per_episode_variance"],
                r["per_episode_variance_lo"],
                r["per_episode_variance_hi"],
                est,
            )
            _errorbar(row[1], m, r["trace_cov"], r["trace_cov_lo"], r["trace_cov_hi"], est)
            if corrected:
                _errorbar(row[2], m, r["cos_true_mean"], r["cos_true_lo"], r["cos_true_hi"], est)
            else:
                _errorbar(row[2], m, r["cos_ref_mean"], r["cos_ref_lo"], r["cos_ref_hi"], est)
        for ax in row:
            _batch_axis(ax, rows["batch_size"])
            ax.set_xlabel(f"minibatch size M ({unit})")
        for ax in row[:2]:
            _log(ax)
        row[0].set_ylabel("M · tr Cov  (squared grad norm)")
        row[0].set_title(f"per-{unit[:-1]} variance @ {step:,} steps")
        row[1].set_ylabel("tr Cov[g_M]  (squared grad norm)")
        row[1].set_title(f"minibatch covariance trace @ {step:,} steps")
        if corrected:
            row[2].set_ylabel("E cos(g_M, G), noise-corrected")
            row[2].set_title(f"cosine to the true gradient (95% CI) @ {step:,} steps")
        else:
            row[2].set_ylabel("cos(g_M, g_ref), raw")
            row[2].set_title(f"cosine to the reference (95% CI) @ {step:,} steps")
        if math.isfinite(split) and split < 0.99:
            row[2].text(
                0.02,
                0.02,
                f"reference not resolved (split-half cos {split:.2f})",
                transform=row[2].transAxes,
                fontsize=8,
                color=_RED,
            )
    _estimator_legend(fig, [e for e in ESTIMATOR_STYLE if e in set(summary["estimator"])])
    return _finish(fig, title, legend_rows=1 if len(steps) > 1 else 1.5)


def bias_and_noise(summary: pd.DataFrame, title: str) -> Figure:
    """Per checkpoint, at M = 1 (the most draws), one weight form (:func:`one_form`):

    - the squared bias ||E g - E g_exact||^2 of each learned-critic estimator against the
      exact-critic estimator of its own form, with its 95% interval (+-1.96 SE), beside its
      MSE = tr Cov + ||bias||^2 (both unbiased, so either can come out below 0); estimators
      without a critic have no bias by construction and no bar;
    - the relative bias ||mean - g_ref|| / ||g_ref|| against its no-bias level (bias_rel_se):
      noise unless the reference resolved G, which the panel says;
    - the gradient noise scale B_simple.
    """
    summary = one_form(summary)
    rows = summary[summary["batch_size"] == summary["batch_size"].min()]
    steps = sorted(rows["checkpoint_steps"].unique())
    fig, axes = plt.subplots(len(steps), 3, figsize=(16, 3.4 * len(steps)), squeeze=False)
    for (ax_sq, ax_b, ax_n), step in zip(axes, steps):
        r = rows[rows["checkpoint_steps"] == step]
        r = r.set_index("estimator").reindex([e for e in ESTIMATOR_STYLE if e in set(r.estimator)])
        colours = [ESTIMATOR_STYLE[e][0] for e in r.index]
        x = np.arange(len(r))
        if "bias_sq" in r:
            biased = [e for e in r.index if e in ("hopg", "shpg") and pd.notna(r.at[e, "bias_sq"])]
            xb = np.arange(len(biased))
            b = r.loc[biased]
            err = 1.96 * b["bias_sq_se"].to_numpy(float)
            ax_sq.bar(
                xb - 0.2,
                b["bias_sq"],
                width=0.4,
                yerr=np.where(np.isfinite(err), err, 0.0),
                color=[ESTIMATOR_STYLE[e][0] for e in biased],
                edgecolor="black",
                linewidth=0.6,
                label="||bias||² (95% CI)",
            )
            ax_sq.bar(
                xb + 0.2,
                b["mse"],
                width=0.4,
                color=[ESTIMATOR_STYLE[e][0] for e in biased],
                edgecolor="black",
                linewidth=0.6,
                hatch="//",
                label="MSE = tr Cov + ||bias||²",
            )
            ax_sq.axhline(0.0, color="black", linewidth=0.8)
            ax_sq.set_xticks(xb, biased)
            ax_sq.legend(loc="best", fontsize=7)
        ax_sq.set_ylabel("squared grad norm, per unit")
        ax_sq.set_title(f"bias against the exact critic, MSE @ {step:,} steps")
        ax_sq.set_xlabel("estimator")
        ax_b.bar(x, r["bias_rel"], color=colours, edgecolor="black", linewidth=0.6)
        ax_b.scatter(
            x,
            r["bias_rel_se"],
            color="black",
            marker="_",
            s=400,
            zorder=3,
            label="no-bias level (bias_rel_se)",
        )
        ax_b.set_ylabel("||E g − g_ref|| / ||g_ref||")
        ax_b.set_title(f"relative bias to g_ref @ {step:,} steps", pad=12)
        split = r["ref_split_half_cos"].iloc[0] if "ref_split_half_cos" in r else math.nan
        if math.isfinite(split) and split < 0.99:
            ax_b.text(
                0.02,
                1.01,
                f"reference not resolved (split-half cos {split:.2f}): noise",
                transform=ax_b.transAxes,
                fontsize=7,
                color=_RED,
                va="bottom",
            )
        ax_n.bar(x, r["noise_scale"], color=colours, edgecolor="black", linewidth=0.6)
        ax_n.set_ylabel("B_simple = tr Σ / |G|²  (episodes)")
        ax_n.set_title(f"gradient noise scale @ {step:,} steps")
        if (r["noise_scale"] > 0).all() and r["noise_scale"].max() / max(
            r["noise_scale"].min(), 1e-300
        ) > 50:
            _log(ax_n)
        for ax in (ax_b, ax_n):
            ax.set_xticks(x, r.index, rotation=20)
            ax.set_xlabel("estimator")
        ax_b.legend(loc="best", fontsize=7)
    return _finish(fig, title, legend_rows=0)


#: decomposition terms drawn, in order, with their labels
DECOMPOSITION_TERMS = {
    "oracle_variance_gap": "Var[shpg-oracle] − Var[hopg-oracle]",
    "state_sampling_term": "state-sampling term",
    "shpg_minus_hopg_sq": "E||g_S − g_H||²",
    "cross_term": "cross term 2 Cov(g_H, g_S − g_H)",
    "hopg_critic_error": "HOPG critic error E||g − g_exact||²",
    "shpg_critic_error": "SHPG critic error E||g − g_exact||²",
}


def decomposition(decomp: pd.DataFrame, title: str) -> Figure:
    """Per checkpoint: the oracle variance gap beside the state-sampling term, and the learned
    critics' gradient errors, as horizontal bars with 95% CIs (one unit's squared grad norm).
    One weight form (:func:`one_form`)."""
    decomp = one_form(decomp)
    rows = decomp[decomp["term"].isin(list(DECOMPOSITION_TERMS))]
    steps = sorted(rows["checkpoint_steps"].unique())
    fig, axes = _grid(len(steps), 2, width=6.4, height=0.55 * len(DECOMPOSITION_TERMS) + 1.4)
    colour = {
        "oracle_variance_gap": _GREY,
        "state_sampling_term": _GREEN,
        "shpg_minus_hopg_sq": _GREEN,
        "cross_term": _PURPLE,
        "hopg_critic_error": _BLUE,
        "shpg_critic_error": _ORANGE,
    }
    for ax, step in zip(axes.flat, steps):
        r = rows[rows["checkpoint_steps"] == step].set_index("term")
        terms = [t for t in DECOMPOSITION_TERMS if t in r.index][::-1]
        r = r.loc[terms]
        y = np.arange(len(terms))
        v, lo, hi = (r[c].to_numpy(float) for c in ("value", "lo", "hi"))
        err = np.vstack([np.clip(v - lo, 0, None), np.clip(hi - v, 0, None)])
        err = np.where(np.isfinite(err), err, 0.0)
        ax.barh(
            y,
            v,
            xerr=err,
            color=[colour[t] for t in terms],
            edgecolor="black",
            linewidth=0.6,
            capsize=3,
        )
        ax.axvline(0, color="black", linewidth=0.8)
        ax.set_yticks(y, [DECOMPOSITION_TERMS[t] for t in terms])
        ax.set_xlabel("squared gradient norm per unit")
        ax.set_title(f"@ {step:,} steps")
    return _finish(fig, title, legend_rows=0)


def training_gradients(gradients: pd.DataFrame, curves: pd.DataFrame | None = None) -> Figure:
    """HOPG against SHPG during training (``gradvar train --log-gradients``), per env and
    variant, from the binned log (:meth:`gradvar.report.results.Results.gradients`), on one
    env-steps axis with the return it drives (``curves``: :func:`gradvar.report.results.
    learning_curves` rows; mean ± 1 sd over seeds), so variance and learning speed read side by
    side:

    - E||g_SHPG||² / E||g_HOPG||² per bin of updates: the variance ratio of the two estimates of
      an update wherever noise dominates (E||g||² = ||E g||² + tr Cov); geometric mean over
      seeds, the band one sd of the log ratio;
    - the cosine of each estimate to the Monte-Carlo reference (where it was taken);
    - the cosine between the two estimates;

    mean ± 1 sd over seeds unless said. A bin sits at its updates' env steps before their
    batch, the return at the steps after it: one batch apart.
    """
    groups = sorted(gradients.groupby(["env", "variant"]).groups)
    with_return = curves is not None and len(curves) > 0
    ncols = 4 if with_return else 3
    fig, axes = plt.subplots(
        len(groups), ncols, figsize=(4.4 * ncols, 3.4 * len(groups)), squeeze=False, sharex="row"
    )
    for axes_row, (env, variant) in zip(axes, groups):
        row = axes_row
        g = gradients[(gradients["env"] == env) & (gradients["variant"] == variant)]
        if with_return:
            c = curves[(curves["env"] == env) & (curves["variant"] == variant)]
            ax = row[0]
            n = int(c["n"].max()) if "n" in c and len(c) else 0
            ax.plot(
                c["env_steps"],
                c["mean"],
                color=AGENT_COLOURS.get(_agent_of(variant), "k"),
                label=f"{n} seed{'s' if n != 1 else ''}",
            )
            ax.fill_between(
                c["env_steps"],
                c["mean"] - c["sd"],
                c["mean"] + c["sd"],
                color=AGENT_COLOURS.get(_agent_of(variant), "k"),
                alpha=0.2,
                linewidth=0,
            )
            ax.set_ylabel("return (training episodes)")
            ax.set_title(f"{env} {variant}: return")
            row = row[1:]
        bins = g[g["kind"] == "train"]
        bins = bins.assign(log_ratio=np.log(bins["shpg_sq"] / bins["hopg_sq"]))
        _mean_sd(
            row[0], bins, "log_ratio", _PURPLE, "E||g_SHPG||² / E||g_HOPG||²", by="bin", log=True
        )
        row[0].axhline(1.0, color="black", linestyle="--", linewidth=1)
        _log(row[0])
        row[0].set_ylabel("mean-square ratio")
        row[0].set_title(f"{env} {variant}: SHPG over HOPG" if not with_return else "SHPG / HOPG")
        ref = g[g["kind"] == "ref"]
        for col, colour, label in (
            ("cos_hopg_ref", _BLUE, "HOPG"),
            ("cos_shpg_ref", _ORANGE, "SHPG"),
        ):
            _mean_sd(row[1], ref, col, colour, label)
        row[1].set_ylabel("cos(g, g_ref)")
        row[1].set_title("cosine to the MC reference")
        _mean_sd(row[2], bins, "cos_hopg_shpg", _GREEN, "cos(g_HOPG, g_SHPG)", by="bin")
        row[2].set_ylabel("cosine")
        row[2].set_title("HOPG vs SHPG direction")
        for ax in axes_row:
            ax.set_xlabel("env steps")
            ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4))
            if ax.get_legend_handles_labels()[0]:
                ax.legend(loc="best", fontsize=8)
    return _finish(
        fig, "HOPG vs SHPG over training (mean ± 1 sd over seeds; ratios geometric)", legend_rows=0
    )


def _mean_sd(
    ax,
    frame: pd.DataFrame,
    col: str,
    colour: str,
    label: str,
    by: str = "update",
    log: bool = False,
) -> None:
    """Mean ± sd over runs of ``col`` at each value of ``by``: the logged ``update`` (runs log
    the same update indices) or the ``bin`` of :func:`gradvar.measure.training_log.binned`
    (runs binned alike share it); ``log``: ``col`` is a log, drawn as exp(mean) with the band
    exp(mean ± sd)."""
    if frame.empty:
        return
    stats = (
        frame.groupby(by)
        .agg(x=("env_steps", "mean"), m=(col, "mean"), s=(col, "std"))
        .sort_values("x")
    )
    m, lo, hi = stats["m"], stats["m"] - stats["s"].fillna(0), stats["m"] + stats["s"].fillna(0)
    if log:
        m, lo, hi = np.exp(m), np.exp(lo), np.exp(hi)
    ax.plot(stats["x"], m, color=colour, label=label)
    if stats["s"].notna().any():
        ax.fill_between(stats["x"], lo, hi, color=colour, alpha=0.2, linewidth=0)


def critic_errors(errors: pd.DataFrame) -> Figure:
    """Mean squared error of V(h) and V(h,s) against the oracle values at each measured
    checkpoint, per env, agent and critic mode (fitted or the run's own); mean over seeds with
    the range of the per-measurement 95% CIs."""
    groups = sorted(errors.groupby(["env", "agent", "critics"]).groups)
    fig, axes = _grid(len(groups), 3)
    for ax, (env, agent, critics) in zip(axes.flat, groups):
        g = errors[
            (errors["env"] == env) & (errors["agent"] == agent) & (errors["critics"] == critics)
        ]
        for critic in ("V(h)", "V(h,s)"):
            c = g[g["critic"] == critic]
            if c.empty:
                continue
            s = c.groupby("checkpoint_steps").agg(
                m=("mse", "mean"), lo=("lo", "min"), hi=("hi", "max"), n=("seed", "nunique")
            )
            ax.plot(
                s.index,
                s["m"],
                color=CRITIC_COLOURS[critic],
                marker="o",
                linestyle="-" if critic == "V(h)" else "--",
                label=f"{critic} ({int(s['n'].max())} seed(s))",
            )
            ax.fill_between(
                s.index, s["lo"], s["hi"], color=CRITIC_COLOURS[critic], alpha=0.2, linewidth=0
            )
        _panel(
            ax,
            "checkpoint (env steps)",
            "E[(V − V_oracle)²]  (return²)",
            f"{env} {agent}, {critics} critics",
            log_y=bool((g["mse"] > 0).all()),
        )
    return _finish(fig, "Critic error against the oracle values", legend_rows=0)


def critic_losses(curves: pd.DataFrame) -> Figure:
    """The critics' TD losses during training per env and variant, mean over seeds (curves of
    :func:`gradvar.report.results.seed_curves` by env, variant, critic and role): the agent's critic
    solid, the shadow critic dashed; each legend entry says over how many runs (an export made
    before 0.6.1 keeps no losses, so its runs are not among them)."""
    groups = sorted(curves.groupby(["env", "variant"]).groups)
    fig, axes = _grid(len(groups), 3)
    for ax, (env, variant) in zip(axes.flat, groups):
        g = curves[(curves["env"] == env) & (curves["variant"] == variant)]
        for (critic, role), c in g.groupby(["critic", "role"]):
            ax.plot(
                c["env_steps"],
                c["mean"],
                color=CRITIC_COLOURS.get(critic, "black"),
                linestyle="-" if role == "agent" else "--",
                label=f"{critic} ({role}, {int(c['n'].iloc[0])} runs)",
            )
        _panel(
            ax,
            "env steps",
            "TD loss  (sum over an episode)",
            f"{env} {variant}",
            log_y=bool((g["mean"] > 0).all()),
        )
    return _finish(fig, "Critic training losses (TD targets, not oracle errors)", legend_rows=0)


# --- the measurements pooled: one figure for a whole grid -----------------------------------------

#: the y range of the pooled decomposition figure, whose ratio should be near 1 (values
#: beyond it are drawn at its edge, hollow): a noisy ratio of two small estimates can be anything
RATIO_AXIS = (-1.0, 3.0)
#: the y range of the pooled bias share, which should lie in [0, 1] (beyond: at the edge)
SHARE_AXIS = (-0.5, 1.5)
#: weight form -> colour of its lines in the pooled figures
FORM_COLOURS = {"q": _PURPLE, "advantage": _GREEN}
#: what tells two runs' measurements apart besides the seed: panels never mix them
_RUN_KEYS = ["env", "agent", "training", "budget_steps", "critics"]


def _stage_axis(ax, stages) -> None:
    """x axis of training stages (checkpoint over budget), a tick at each, labelled in %."""
    ticks = sorted({float(s) for s in stages if math.isfinite(s)})
    ax.set_xticks(ticks, [f"{s:.0%}" for s in ticks])
    ax.set_xlim(-0.05, 1.1)
    ax.set_xlabel("training stage (checkpoint / budget)")


def _seed_points(ax, x, y, colour: str, marker: str, k: int, n: int) -> None:
    """One small point per seed, shifted sideways by line ``k`` of ``n`` so lines stay apart."""
    shift = (k - (n - 1) / 2) * 0.025
    ax.scatter(np.asarray(x, float) + shift, y, s=12, color=colour, marker=marker, alpha=0.45)


def _keyed(frame: pd.DataFrame) -> pd.DataFrame:
    """``frame`` with the run keys filled where missing ("" and -1), so that grouping and
    matching on them never meets a NaN."""
    fill = {"training": "", "budget_steps": -1, "critics": ""}
    return frame.assign(**{k: frame[k].fillna(v) if k in frame else v for k, v in fill.items()})


def _panel_title(key: dict[str, Any], unit: str) -> str:
    title = f"{key['env']} {key['agent']}" + (f" ({key['training']})" if key["training"] else "")
    return f"{title}\n{key['critics']} critics, unit: {unit}"


def _staged(frame: pd.DataFrame, verdicts: pd.DataFrame) -> pd.DataFrame:
    """Rows of a measurement's summary or decomposition with their checkpoint's stage and run
    keys (:meth:`gradvar.report.results.Results.verdicts`, by measurement and checkpoint)."""
    keys = ["measurement", "checkpoint_steps"]
    staged = _keyed(verdicts)[[*keys, "stage", "training", "budget_steps"]].drop_duplicates(keys)
    out = frame.drop(columns=["training", "budget_steps", "stage"], errors="ignore")
    return _keyed(out.merge(staged, on=keys, how="inner"))


def _one_form_each(frame: pd.DataFrame) -> pd.DataFrame:
    """:func:`one_form` of each measurement and checkpoint (a grid can hold measurements of
    different forms; a panel then shows each form apart)."""
    if frame.empty:
        return frame
    parts = [one_form(g) for _, g in frame.groupby(["measurement", "checkpoint_steps"])]
    return pd.concat(parts, ignore_index=True)


def variance_ratios_pooled(verdicts: pd.DataFrame, pooled: pd.DataFrame) -> Figure:
    """Var[SHPG]/Var[HOPG] over training for every env and agent in one figure.

    One panel per env, agent, training config, budget, critics and unit; per weight form a
    line through the geometric mean over seeds with its 95% t-interval over seeds (``pooled``,
    from :func:`gradvar.report.results.across_seeds`), learned critics solid and oracle
    critics dashed, and each seed's own ratio as a small point beside it (``verdicts``). Below
    1 favours SHPG; the log axis makes a halving and a doubling equally far from 1 (a ratio of
    0 or below, possible for noise-corrected estimates, cannot be drawn on it).
    """
    verdicts, pooled = _keyed(verdicts), _keyed(pooled)
    unit_of = dict(zip(verdicts["setting"], verdicts["unit"]))
    form_of = dict(zip(verdicts["setting"], verdicts["form"]))
    pooled = pooled.assign(unit=pooled["setting"].map(unit_of), form=pooled["setting"].map(form_of))
    keys = [*_RUN_KEYS, "unit"]
    groups = list(pooled.groupby(keys, sort=True))
    fig, axes = _grid(len(groups), 3)
    for ax, (key, p) in zip(axes.flat, groups):
        key = dict(zip(keys, key))
        settings = sorted(
            p["setting"].unique(),
            key=lambda s: (FORMS.index(form_of[s]) if form_of[s] in FORMS else 9, s),
        )
        lines = [(which, s) for which in ("learned", "oracle") for s in settings]
        several = p.groupby("form")["setting"].nunique().max() > 1
        mine = verdicts
        for k in _RUN_KEYS:
            mine = mine[mine[k] == key[k]]
        for k, (which, setting) in enumerate(lines):
            rows = p[p["setting"] == setting].sort_values("stage")
            colour = FORM_COLOURS.get(form_of[setting], _GREY)
            marker = "o" if which == "learned" else "s"
            ratio, lo, hi = (rows[f"{which}_ratio{s}"] for s in ("", "_lo", "_hi"))
            if ratio.isna().all():
                continue
            label = f"{which}, form {form_of[setting]}"
            if several:
                label += f" ({setting.split(', ', 1)[-1]})"
            err = np.vstack([(ratio - lo).clip(lower=0), (hi - ratio).clip(lower=0)])
            ax.errorbar(
                rows["stage"],
                ratio,
                yerr=np.where(np.isfinite(err), err, 0.0),
                color=colour,
                linestyle="-" if which == "learned" else "--",
                marker=marker,
                markersize=5,
                capsize=3,
                label=f"{label} ({int(rows[f'{which}_seeds'].max())} seeds)",
            )
            v = mine[mine["setting"] == setting]
            _seed_points(
                ax, v["stage"], v[f"{which}_variance_ratio"], colour, marker, k, len(lines)
            )
        ax.axhline(1.0, color="black", linewidth=1)
        _panel(ax, "", "Var[SHPG] / Var[HOPG]", _panel_title(key, key["unit"]))
        _stage_axis(ax, p["stage"])
        if (p[["learned_ratio", "oracle_ratio"]] > 0).any().any():
            _log(ax)
    return _finish(
        fig,
        "Var[SHPG] / Var[HOPG] over training: geometric mean and 95% interval over seeds, "
        "each seed a point (below 1 favours SHPG)",
        legend_rows=0,
    )


def bias_share_pooled(summary: pd.DataFrame, verdicts: pd.DataFrame) -> Figure:
    """How much of each learned-critic estimator's error is bias, over training.

    At M = 1, one weight form per measurement (:func:`one_form`): ||bias||² / MSE of HOPG and
    SHPG against the exact-critic estimator of their own form, one point per seed and the
    median over seeds as a line; one panel per env, agent, training config, budget, critics,
    unit and form. Each checkpoint's stage is its row of ``verdicts``. Both numerator and
    denominator are unbiased estimates, so a ratio can fall outside [0, 1] by noise; 0 is pure
    variance, 1 pure bias. Points beyond :data:`SHARE_AXIS` are drawn at its edge.
    """
    rows = summary[summary["estimator"].isin(("hopg", "shpg")) & (summary["batch_size"] == 1)]
    rows = _one_form_each(rows[rows["bias_sq"].notna()])
    rows = _staged(rows, verdicts) if len(rows) else rows
    rows = rows.assign(share=rows["bias_sq"] / rows["mse"].where(rows["mse"] > 0))
    keys = [*_RUN_KEYS, "unit", "form"]
    groups = list(rows.groupby(keys, sort=True)) if len(rows) else []
    fig, axes = _grid(len(groups), 3)
    for ax, (key, g) in zip(axes.flat, groups):
        key = dict(zip(keys, key))
        for k, est in enumerate(("hopg", "shpg")):
            e = g[g["estimator"] == est]
            if e.empty:
                continue
            colour, style, marker = ESTIMATOR_STYLE[est]
            median = e.groupby("stage")["share"].median()
            n = int(e["seed"].nunique())
            ax.plot(
                median.index,
                median,
                color=colour,
                linestyle=style,
                marker=marker,
                label=f"{est} (median of {n} seed{'s' if n != 1 else ''})",
            )
            _seed_points(ax, e["stage"], e["share"].clip(*SHARE_AXIS), colour, marker, k, 2)
        ax.axhline(0.0, color="black", linewidth=0.8)
        ax.axhline(1.0, color="black", linewidth=0.8, linestyle=":")
        ax.set_ylim(SHARE_AXIS[0] - 0.1, SHARE_AXIS[1] + 0.1)
        title = _panel_title(key, key["unit"]) + f", form {key['form']}"
        _panel(ax, "", "||bias||² / MSE", title)
        _stage_axis(ax, g["stage"])
    return _finish(
        fig, "Share of the learned critics' gradient error that is bias (M = 1)", legend_rows=0
    )


def decomposition_pooled(decomp: pd.DataFrame, verdicts: pd.DataFrame) -> Figure:
    """Per transition, the oracle variance gap over the state-sampling term, every measured
    checkpoint one point.

    Theory says that per transition Var[shpg-oracle] − Var[hopg-oracle] equals
    E[‖γᵗ ∇log π‖² Var_{s|h} Q̃] (the state-sampling term), so the ratio is 1 up to noise.
    Per episode no value is predicted (the cross term 2 Cov(g_H, g_S − g_H) is not 0 there),
    so measurements in episode units are not drawn. One panel per env, agent, training
    config, budget and critics, one weight form per measurement (:func:`one_form`); x is the
    training stage (each checkpoint's row of ``verdicts``), the bar the gap's 95% interval
    over the term's estimate (the term's own noise is not in it). Ratios outside
    :data:`RATIO_AXIS` are drawn hollow at its edge.
    """
    d = decomp[decomp["unit"] == "transitions"] if "unit" in decomp else decomp.iloc[:0]
    d = _one_form_each(d[d["term"].isin(("oracle_variance_gap", "state_sampling_term"))])
    index = ["env", "agent", "critics", "seed", "measurement", "checkpoint_steps", "form"]
    if len(d):
        # set_index + unstack refuses duplicates: one value per checkpoint, form and term
        wide = d.set_index([*index, "term"])[["value", "lo", "hi"]].unstack("term")
        wide.columns = [f"{term}_{what}" for what, term in wide.columns]
        wide = _staged(wide.dropna().reset_index(), verdicts)
    else:
        wide = pd.DataFrame(columns=[*index, *_RUN_KEYS, "stage"])
    if len(wide):
        term = wide["state_sampling_term_value"].where(wide["state_sampling_term_value"] > 0)
        no_term = int(term.isna().sum())
        wide = wide.assign(
            ratio=wide["oracle_variance_gap_value"] / term,
            lo=wide["oracle_variance_gap_lo"] / term,
            hi=wide["oracle_variance_gap_hi"] / term,
        ).dropna(subset=["ratio"])
    else:
        no_term = 0
    groups = list(wide.groupby(_RUN_KEYS, sort=True)) if len(wide) else []
    fig, axes = _grid(max(len(groups), 1), 3)
    bottom, top = RATIO_AXIS
    for ax, (key, w) in zip(axes.flat, groups):
        key = dict(zip(_RUN_KEYS, key))
        inside = w["ratio"].between(bottom, top)
        # the checkpoints of one stage side by side, 0.02 apart
        rank, n = w.groupby("stage").cumcount(), w.groupby("stage")["stage"].transform("size")
        x = w["stage"] + (rank - (n - 1) / 2) * 0.02
        lo, hi = w["lo"].clip(bottom, top), w["hi"].clip(bottom, top)
        shown = w["ratio"].clip(bottom, top)
        err = np.vstack([(shown - lo).clip(lower=0), (hi - shown).clip(lower=0)])
        ax.errorbar(x, shown, yerr=err, fmt="none", ecolor=_GREEN, elinewidth=0.9, alpha=0.7)
        ax.scatter(x[inside], shown[inside], s=20, color=_GREEN, zorder=3, label="a checkpoint")
        if (~inside).any():
            ax.scatter(
                x[~inside],
                shown[~inside],
                s=24,
                facecolors="none",
                edgecolors=_GREEN,
                zorder=3,
                label="outside the axis",
            )
        ax.axhline(1.0, color="black", linestyle="--", linewidth=1, label="theory: 1")
        ax.axhline(0.0, color="black", linewidth=0.6)
        ax.set_ylim(bottom - 0.1, top + 0.1)
        _panel(ax, "", "gap / state-sampling term", _panel_title(key, "transitions"))
        _stage_axis(ax, w["stage"])
    if not groups:
        axes.flat[0].text(
            0.5,
            0.5,
            "no measurement per transition with an oracle",
            ha="center",
            transform=axes.flat[0].transAxes,
        )
    if no_term:  # the state is a function of the history there: no gap to explain
        fig.text(
            0.01,
            0.005,
            f"{no_term} checkpoint(s) with a state-sampling term of 0 left out "
            "(no state uncertainty given the history, so no gap to explain)",
            fontsize=8,
        )
    return _finish(
        fig,
        "Per transition: oracle variance gap Var[shpg-oracle] − Var[hopg-oracle] over the "
        "state-sampling term",
        legend_rows=0.4 if no_term else 0,
    )
