"""The decision rules and the plain-language statement, per checkpoint.

Variance is compared by the paired ratio tr Cov[SHPG] / tr Cov[HOPG] at M = 1 (the per-unit
variance: the ratio does not depend on M, and M = 1 has the most draws); alignment by the paired
difference of the mean cosine to g_ref at the largest M. With K independent critic fits the
learned ratio is sum_k tr Cov[SHPG_k] / sum_k tr Cov[HOPG_k], its interval resampling fits and
episodes together (:func:`gradvar.measure.stats.hierarchical_ratio`), and the mean squared
errors tr Cov + ||bias||^2 are compared the same way. A comparison is decided only when its
confidence interval excludes 1 (ratio) or 0 (difference); :func:`sec33` turns the two variance
comparisons into what they say of Sec. 3.3's claim and of its explanation.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd

from gradvar.measure.estimators import NOISE_OF, with_fit
from gradvar.measure.stats import (
    hierarchical_ratio,
    paired_difference,
    paired_ratio,
    squared_mean_norm,
)


def _side(lo: float, hi: float, null: float) -> str:
    # an infinite bound is a bound (a ratio whose denominator cannot be told from 0); NaN is not
    if math.isnan(lo) or math.isnan(hi):
        return "undetermined"
    if hi < null:
        return "shpg"
    if lo > null:
        return "hopg"
    return "tie"


def _fits(sinks, name: str) -> list:
    """The M = 1 sinks of ``name`` under fits 1, 2, ... as far as they were measured."""
    found = []
    while (with_fit(name, len(found) + 1), 1) in sinks:
        found.append(sinks[(with_fit(name, len(found) + 1), 1)])
    return found


def _refits(sinks, mc) -> dict[str, Any]:
    """The learned comparison over every critic fit: the pooled variance ratio, the spread
    between fits, and the MSE comparison where the critic errors were measured."""
    shpg, hopg = _fits(sinks, "shpg"), _fits(sinks, "hopg")
    k = min(len(shpg), len(hopg))
    num = [s.pair_trace_values for s in shpg[:k]]
    den = [s.pair_trace_values for s in hopg[:k]]
    per_fit = [float(a.mean() / b.mean()) for a, b in zip(num, den)]
    out: dict[str, Any] = {
        "refits": k,
        "variance_ratio_per_fit": per_fit,
        "variance_ratio_refit_sd": float(np.std(per_fit, ddof=1)) if k > 1 else math.nan,
    }
    if k > 1:
        out["pooled"] = hierarchical_ratio(num, den, mc.confidence, mc.seed, mc.n_boot)
    err_s, err_h = _fits(sinks, "shpg-critic-error"), _fits(sinks, "hopg-critic-error")
    if len(err_s) >= k and len(err_h) >= k:
        # per pair: tr Cov's pair value plus <d_a, d_b> (unbiased for ||bias||^2)
        mse_s = [a + e.pair_dot_values for a, e in zip(num, err_s)]
        mse_h = [b + e.pair_dot_values for b, e in zip(den, err_h)]
        mse = hierarchical_ratio(mse_s, mse_h, mc.confidence, mc.seed, mc.n_boot)
        out.update(
            mse_ratio_shpg_over_hopg=mse["mean"],
            mse_ratio_lo=mse["lo"],
            mse_ratio_hi=mse["hi"],
            lower_mse=_side(mse["lo"], mse["hi"], 1.0),
            bias_sq_shpg=float(np.mean([squared_mean_norm(e)[0] for e in err_s[:k]])),
            bias_sq_hopg=float(np.mean([squared_mean_norm(e)[0] for e in err_h[:k]])),
        )
    return out


def _compare(sinks, hopg: str, shpg: str, mc) -> dict[str, Any] | None:
    m_max = max(mc.batch_sizes)
    if (hopg, 1) not in sinks or (shpg, 1) not in sinks:
        return None
    # oracle estimators: their Monte-Carlo noise removed by the pair form where it was measured
    noise_keys = ((NOISE_OF.get(shpg), 1), (NOISE_OF.get(hopg), 1))
    noise = tuple(sinks[k] for k in noise_keys) if all(k in sinks for k in noise_keys) else None
    ratio = paired_ratio(
        sinks[(shpg, 1)],
        sinks[(hopg, 1)],
        "trace_cov",
        confidence=mc.confidence,
        seed=mc.seed,
        n_boot=mc.n_boot,
        noise=noise,
    )
    cos = paired_difference(
        sinks[(shpg, m_max)],
        sinks[(hopg, m_max)],
        "cos_ref",
        confidence=mc.confidence,
        seed=mc.seed,
        n_boot=mc.n_boot,
    )
    refits = _refits(sinks, mc) if hopg == "hopg" else {}
    ratio = refits.pop("pooled", None) or ratio  # several fits: their pooled ratio
    lower_var = _side(ratio["lo"], ratio["hi"], 1.0)
    # a difference SHPG - HOPG below 0 means HOPG has the higher cosine
    swap = {"shpg": "hopg", "hopg": "shpg"}
    side = _side(cos["lo"], cos["hi"], 0.0)
    better_cos = swap.get(side, side)
    return {
        "variance_ratio_shpg_over_hopg": ratio["mean"],
        "variance_ratio_lo": ratio["lo"],
        "variance_ratio_hi": ratio["hi"],
        "lower_variance": lower_var,
        "noise_corrected": noise is not None,
        "cos_ref_diff_shpg_minus_hopg": cos["mean"],
        "cos_ref_diff_lo": cos["lo"],
        "cos_ref_diff_hi": cos["hi"],
        "cos_batch_size": m_max,
        "higher_cosine": better_cos,
        **refits,
    }


def _fmt(c: dict[str, Any], key: str = "variance_ratio", name: str = "Var") -> str:
    """``name[SHPG]/name[HOPG] = r (95% CI lo-hi)``; without a point estimate (a side's
    noise-corrected estimate is <= 0) or an interval, says so instead of printing NaN."""
    ratio, lo, hi = (c[k] for k in (f"{key}_shpg_over_hopg", f"{key}_lo", f"{key}_hi"))
    text = f"{name}[SHPG]/{name}[HOPG] = " + (
        f"{ratio:.3g}" if math.isfinite(ratio) else "no point estimate"
    )
    return text + (f" (95% CI {lo:.3g}-{hi:.3g})" if not (math.isnan(lo) or math.isnan(hi)) else "")


def _refit_note(c: dict[str, Any]) -> str:
    per_fit = c.get("variance_ratio_per_fit") or []
    if len(per_fit) < 2:
        return ""
    return (
        f", pooled over {len(per_fit)} critic fits whose own ratios range "
        f"{min(per_fit):.3g}-{max(per_fit):.3g}"
    )


def _mse_sentence(c: dict[str, Any]) -> str:
    """The mean-squared-error comparison: a lower variance bought with bias is no win."""
    word = {
        "shpg": "SHPG has the lower MSE",
        "hopg": "HOPG has the lower MSE",
        "tie": "the MSEs do not differ significantly",
        "undetermined": "the MSE comparison is undetermined",
    }[c["lower_mse"]]
    return (
        f"Counting bias too (MSE = tr Cov + ||bias||^2 per unit, bias against the exact "
        f"critic), {word}: {_fmt(c, 'mse_ratio', 'MSE')}."
    )


#: The Sec. 3.3 sentence of a verdict, by (learned side, oracle side); None: any oracle side.
SEC33_SENTENCES = {
    ("shpg", "hopg"): "Sec. 3.3's claim (SHPG has lower variance) holds here for learned critics, "
    "but its explanation does not: with exact critics HOPG is lower, so the "
    "gain comes from how the critics learn (compare the critic-error terms), "
    "not from sampling (s, h) jointly.",
    ("shpg", "tie"): "Sec. 3.3's claim (SHPG has lower variance) holds here for learned critics, "
    "but its explanation does not: with exact critics SHPG is not "
    "significantly lower, so the gain comes from how the critics learn "
    "(compare the critic-error terms), not from sampling (s, h) jointly.",
    ("shpg", "shpg", "episodes"): "Sec. 3.3's claim (SHPG has lower variance) holds here for "
    "learned critics, but its explanation does not: SHPG is lower with exact critics too, and "
    "per episode that can only come from the cross term 2 Cov(g_H, g_S - g_H) (see the "
    "decomposition), not from the state-sampling term the explanation rests on, which only "
    "adds variance.",
    ("shpg", "shpg", "transitions"): "SHPG is lower with learned and with oracle critics; per "
    "transition exact critics forbid the latter, so check the "
    "oracle's Monte-Carlo noise first; whether Sec. 3.3's "
    "explanation holds is left open.",
    ("shpg", None): "Sec. 3.3's claim (SHPG has lower variance) holds here for learned critics; "
    "the oracle comparison is missing or undetermined, so whether its "
    "explanation holds is open.",
    ("hopg", None): "Sec. 3.3's claim does not hold here: HOPG has lower variance than SHPG "
    "with learned critics.",
    ("tie", None): "Sec. 3.3's claim is neither supported nor refuted here: with learned "
    "critics the two variances do not differ significantly.",
    ("undetermined", None): "Sec. 3.3's claim is not decided here: the learned comparison is "
    "undetermined.",
}


def verdict(sinks, meta: dict[str, Any], decomposition: pd.DataFrame, mc) -> dict[str, Any]:
    """Which estimator wins with learned and with oracle critics, and what that says of Sec. 3.3."""
    learned = _compare(sinks, "hopg", "shpg", mc)
    oracle = _compare(sinks, "hopg-oracle", "shpg-oracle", mc)
    return {"learned": learned, "oracle": oracle, **conclusions(learned, oracle, meta, mc.unit)}


def conclusions(
    learned: dict[str, Any] | None, oracle: dict[str, Any] | None, meta: dict[str, Any], unit: str
) -> dict[str, Any]:
    """Sec. 3.3's flags (:func:`sec33`) and the plain-language statement of two comparisons.

    A function of what ``verdict.json`` stores, so that results read later are stated with
    today's rules (``gradvar.report.results`` re-derives them).
    """
    lines = []
    if meta.get("ref_bank_too_small"):
        ref = meta.get("reference") or {}
        more = ref.get("episodes_to_resolve")
        # a streamed reference stops at its budget, a fixed one at its size
        knob = (
            "--ref-max-episodes or --ref-max-seconds" if ref.get("streamed") else "--ref-episodes"
        )
        lines.append(
            f"WARNING: the reference bank is too small (split-half cosine "
            f"{meta['ref_split_half_cos']:.3f} < 0.99); cosines to g_ref are "
            f"unreliable: raise {knob}."
            + (
                f" G is below resolution at {ref['episodes']:,} episodes; about {more:,} "
                "would resolve it (--ref-target)."
                if more
                else ""
            )
        )
    if learned:
        word = {
            "shpg": "SHPG has lower variance than HOPG",
            "hopg": "HOPG has lower variance than SHPG",
            "tie": "SHPG and HOPG variances do not differ significantly",
            "undetermined": "the variance comparison is undetermined",
        }[learned["lower_variance"]]
        lines.append(f"With learned critics, {word}: {_fmt(learned)}{_refit_note(learned)}.")
        if "mse_ratio_shpg_over_hopg" in learned:
            lines.append(_mse_sentence(learned))
    if oracle:
        word = {
            "shpg": "SHPG has LOWER variance than HOPG, which exact critics forbid per "
            "transition: suspect Monte-Carlo noise in the oracle values or too few "
            "draws"
            if unit == "transitions"
            else "SHPG has lower variance than HOPG: exact critics forbid it per "
            "transition, not per episode, where the cross term 2 Cov(g_H, g_S - "
            "g_H) can be negative (see the decomposition); rule out Monte-Carlo "
            "noise in the oracle values first",
            "hopg": "HOPG has lower variance than SHPG, as Rao-Blackwellisation predicts",
            "tie": "the two do not differ significantly (as when P(s|h) is nearly a point "
            "mass: the state-sampling term is small)",
            "undetermined": "the comparison is undetermined"
            + (
                " (with the oracle values' Monte-Carlo noise removed, a variance is not "
                "resolved above zero: the noise of the rollouts swamps it; more "
                "--oracle-rollouts resolve it)"
                if oracle.get("noise_corrected")
                else ""
            ),
        }[oracle["lower_variance"]]
        lines.append(f"With oracle critics, {word}: {_fmt(oracle)}.")
    sides = (learned and learned["lower_variance"], oracle and oracle["lower_variance"])
    claim, explanation = sec33(*sides, unit=unit)
    if learned:
        key = sides if sides != ("shpg", "shpg") else ("shpg", "shpg", unit)
        lines.append(SEC33_SENTENCES.get(key, SEC33_SENTENCES[sides[0], None]))
    return {
        "sec33_claim_holds": claim,
        "sec33_explanation_holds": explanation,
        "statement": " ".join(lines),
    }


def sec33(
    learned: str | None, oracle: str | None, unit: str = "episodes"
) -> tuple[bool | None, bool | None]:
    """(claim holds, explanation holds) of Sec. 3.3 from the two variance comparisons' sides.

    The claim (SHPG has lower variance with the critics an agent learns) holds when the learned
    comparison favours SHPG, fails when it favours HOPG, and is open (None) on a tie or an
    undetermined comparison: a non-significant result is not a negative finding. The
    explanation (the gain comes from sampling (s, h) jointly, so it must show with exact critics
    too) is judged only where the claim holds: it fails when the oracle comparison favours HOPG
    or ties (with exact critics SHPG is not lower) and is open when that comparison is
    undetermined. The explanation is the paper's mechanism, the state-sampling term, which
    only adds variance: SHPG lower with exact critics too does not support it per episode
    (there it can only come from the cross term 2 Cov(g_H, g_S - g_H), and is named as
    such) and is open per transition, where exact critics forbid it (a measurement problem
    first).
    """
    claim = {"shpg": True, "hopg": False}.get(learned or "")
    # per episode an exact-critic SHPG advantage is the cross term's, not the state-sampling
    # term's (which is >= 0); per transition it is forbidden, so a measurement problem first
    shpg_lower = None if unit == "transitions" else False
    explanation = (
        {"hopg": False, "tie": False, "shpg": shpg_lower}.get(oracle or "") if claim else None
    )
    return claim, explanation
