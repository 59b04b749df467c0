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


def training_gradients(gradients: pd.DataFrame) -> Figure:
    """HOPG against SHPG during training (``gradvar train --log-gradients``), per env and agent:
    the cosine of each update's estimate to the Monte-Carlo reference, the cosine between the two
    estimates, and the norm ratio ||g_SHPG|| / ||g_HOPG||; mean ± 1 sd over seeds."""
    groups = sorted(gradients.groupby(["env", "variant"]).groups)
    fig, axes = plt.subplots(len(groups), 3, figsize=(14, 3.4 * len(groups)), squeeze=False)
    for row, (env, variant) in zip(axes, groups):
        g = gradients[(gradients["env"] == env) & (gradients["variant"] == variant)]
        ref = g[g["cos_hopg_ref"].notna()]
        for col, colour, label in (
            ("cos_hopg_ref", _BLUE, "HOPG"),
            ("cos_shpg_ref", _ORANGE, "SHPG"),
        ):
            _mean_sd(row[0], ref, col, colour, label)
        _mean_sd(row[1], g, "cos_hopg_shpg", _GREEN, "cos(g_HOPG, g_SHPG)")
        ratio = g.assign(norm_ratio=g["shpg_norm"] / g["hopg_norm"])
        _mean_sd(row[2], ratio, "norm_ratio", _PURPLE, "||g_SHPG|| / ||g_HOPG||")
        row[2].axhline(1.0, color="black", linestyle="--", linewidth=1)
        row[0].set_ylabel("cos(g, g_ref)")
        row[0].set_title(f"{env} {variant}: cosine to the MC reference")
        row[1].set_ylabel("cosine")
        row[1].set_title("HOPG vs SHPG direction")
        row[2].set_ylabel("norm ratio")
        row[2].set_title("||g_SHPG|| / ||g_HOPG||")
        for ax in row:
            ax.set_xlabel("env steps")
            ax.legend(loc="best", fontsize=8)
    return _finish(fig, "HOPG vs SHPG over training (mean ± 1 sd over seeds)", legend_rows=0)


def _mean_sd(ax, frame: pd.DataFrame, col: str, colour: str, label: str) -> None:
    """Mean ± sd over runs at each logged update (runs log the same update indices)."""
    if frame.empty:
        return
    stats = (
        frame.groupby("update")
        .agg(x=("env_steps", "mean"), m=(col, "mean"), s=(col, "std"))
        .sort_values("x")
    )
    ax.plot(stats["x"], stats["m"], color=colour, label=label)
    if stats["s"].notna().any():
        ax.fill_between(
            stats["x"],
            stats["m"] - stats["s"].fillna(0),
            stats["m"] + stats["s"].fillna(0),
            color=colour,
            alpha=0.2,
            linewidth=0,
        )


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
    solid, the shadow critic dashed."""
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
                label=f"{critic} ({role})",
            )
        _panel(
            ax,
            "env steps",
            "TD loss  (sum over an episode)",
            f"{env} {variant}",
            log_y=bool((g["mean"] > 0).all()),
        )
    return _finish(fig, "Critic training losses (TD targets, not oracle errors)", legend_rows=0)
