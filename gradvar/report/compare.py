"""Two groups of runs compared over seeds: is one agent's figure higher than another's?

The seed is the unit: each run gives one value of a figure (steps to a confirmed solve, the
largest drop after first reaching the threshold, the final windowed return; see
:mod:`gradvar.report.solve`), and two agents' values are two independent samples. A figure is
compared by the difference of the means with a Welch interval and by the exact two-sided
Mann-Whitney U test; the two agents differ on it when p < 0.05, or when the interval excludes 0
and every run reached the figure.

A run that never reached a figure (NaN, e.g. it never solved) ranks after every run that did in
the rank test and in the medians (inf where half or more never reached it), and is left out of
the means: an unsolved run has no steps to solve, only "more than its budget". Where some run
never reached it, the means and their interval cover only the runs that did, a subset selected
by success (an agent that solves 2 seeds of 5 early by luck has the smaller mean), so they are
shown but only the rank test decides. The largest drop
after first reaching 90% is different: a run that never reached 90% has no such drop (it is not
the least stable run, it is one that never got there), so it is left out of that comparison.

:func:`findings` reads the comparisons as the two claims they test: the seed paper's Figure 2
finding (asym-ac-ais learns slightly more slowly than asym-ac and converges no higher) and the
learning consequence it draws from Sec. 3.3 (asym-ac learns faster and more stably than sym-ac).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike
from scipy import stats

from gradvar.measure.stats import Interval

#: Solve figures compared, with what they are (the ``solves.csv`` columns).
FIGURES = {
    "steps": "env steps to a confirmed solve",
    "window_first": "env steps to the windowed 90%",
    "largest_drop": "largest drop after first reaching 90%",
    "final_window": "final windowed return",
}
#: Figures whose NaN means "not defined" (left out), not "never reached" (ranked last).
UNDEFINED_WHEN_MISSING = frozenset({"largest_drop"})
#: How a figure reads when the other agent's is higher, and when it is lower.
_READS = {
    "env steps to a confirmed solve": ("solves later", "solves sooner"),
    "env steps to the windowed 90%": ("reaches 90% later", "reaches 90% sooner"),
    "largest drop after first reaching 90%": ("drops further", "drops less"),
    "final windowed return": ("ends higher", "ends lower"),
}


def welch_interval(a: ArrayLike, b: ArrayLike, confidence: float = 0.95) -> Interval:
    """mean(b) - mean(a) with its Welch (unequal variances, Welch-Satterthwaite degrees of
    freedom) t-interval, scipy's; NaN bounds when either sample has fewer than two values, or
    both have no spread."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if len(a) < 1 or len(b) < 1:
        return Interval(math.nan, math.nan, math.nan)
    diff = float(b.mean() - a.mean())
    if len(a) < 2 or len(b) < 2:
        return Interval(diff, math.nan, math.nan)
    if a.var() == 0 and b.var() == 0:
        return Interval(diff, math.nan, math.nan)
    ci = stats.ttest_ind(b, a, equal_var=False).confidence_interval(confidence)
    return Interval(diff, float(ci.low), float(ci.high))


@dataclass(frozen=True)
class TwoSamples:
    """One figure of two groups of runs (``a`` the baseline, ``b`` the other)."""

    runs_a: int
    runs_b: int
    reached_a: int
    """Runs of ``a`` with a value (e.g. that solved)."""
    reached_b: int
    median_a: float
    """Median over every run, a run without a value sorting last (inf: half or more)."""
    median_b: float
    mean_diff: float
    """mean(b) - mean(a) over the runs with a value."""
    mean_diff_lo: float
    mean_diff_hi: float
    mann_whitney_p: float
    """Exact two-sided Mann-Whitney U p-value, runs without a value ranked last."""
    b_above_a: float
    """Share of the compared pairs (one run of each) where ``b``'s value is the higher, ties
    counting one half: the Mann-Whitney U of ``b`` over the number of pairs."""
    interval_decides: bool
    """Whether the interval may decide: every compared run has a value. Otherwise it covers only
    the runs that reached the figure, a subset selected by success, and only the rank test
    decides."""

    @property
    def interval_excludes_zero(self) -> bool:
        """Whether the interval decides and excludes 0."""
        return self.interval_decides and (self.mean_diff_lo > 0 or self.mean_diff_hi < 0)

    @property
    def differ(self) -> bool:
        """Whether the interval decides and excludes 0, or the rank test rejects at 5%."""
        return bool(self.interval_excludes_zero or self.mann_whitney_p < 0.05)

    @property
    def higher(self) -> str | None:
        """ "a" or "b", whichever is higher where they differ; None where they do not. Read
        from the mean difference where the interval decides, else from the rank statistic."""
        if not self.differ:
            return None
        if self.interval_excludes_zero:
            return "b" if self.mean_diff > 0 else "a"
        return "b" if self.b_above_a > 0.5 else "a"


def compare_samples(
    a: ArrayLike, b: ArrayLike, confidence: float = 0.95, missing: str = "last"
) -> TwoSamples:
    """Two samples of one figure, NaN meaning "never reached" (``missing="last"``: ranked
    after every value, see the module) or "not defined" (``missing="drop"``: left out; where
    either side is then empty, nothing is compared and the p-value is NaN)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if not len(a) or not len(b):
        raise ValueError(f"two non-empty samples are needed, got {len(a)} and {len(b)} values")
    if missing not in ("last", "drop"):
        raise ValueError(f"missing must be 'last' or 'drop', got {missing!r}")
    if missing == "drop":
        runs = len(a), len(b)
        a, b = a[~np.isnan(a)], b[~np.isnan(b)]
        if not len(a) or not len(b):
            nan = math.nan
            return TwoSamples(*runs, len(a), len(b), nan, nan, nan, nan, nan, nan, nan, False)
        return replace(compare_samples(a, b, confidence), runs_a=runs[0], runs_b=runs[1])
    worst = np.nanmax(np.r_[a, b, 0.0]) + 1.0
    # b first: u.statistic counts the pairs where b is the higher
    u = stats.mannwhitneyu(
        np.where(np.isnan(b), worst, b), np.where(np.isnan(a), worst, a), method="exact"
    )
    medians = [float(np.median(np.where(np.isnan(x), np.inf, x))) for x in (a, b)]
    reached_a, reached_b = a[~np.isnan(a)], b[~np.isnan(b)]
    diff = welch_interval(reached_a, reached_b, confidence)
    return TwoSamples(
        len(a),
        len(b),
        len(reached_a),
        len(reached_b),
        medians[0],
        medians[1],
        diff.estimate,
        diff.lo,
        diff.hi,
        float(u.pvalue),
        float(u.statistic) / (len(a) * len(b)),
        bool(len(reached_a) == len(a) and len(reached_b) == len(b)),
    )


def compare_agents(
    solves: pd.DataFrame,
    baseline: str,
    other: str,
    figures: dict[str, str] = FIGURES,
    confidence: float = 0.95,
) -> pd.DataFrame:
    """Per env that has runs of both agents and per figure (those of ``figures`` that
    ``solves`` has): ``other`` against ``baseline`` over seeds (a :class:`TwoSamples` per row,
    ``higher`` naming the agent or None)."""
    rows = []
    for env, runs in solves.groupby("env", sort=True):
        a = runs[runs["agent"] == baseline]
        b = runs[runs["agent"] == other]
        if a.empty or b.empty:
            continue
        for column, label in figures.items():
            if column not in runs:
                continue
            missing = "drop" if column in UNDEFINED_WHEN_MISSING else "last"
            found = compare_samples(a[column], b[column], confidence, missing)
            side = found.higher
            rows.append(
                {
                    "env": env,
                    "figure": label,
                    "baseline": baseline,
                    "other": other,
                    **asdict(found),
                    "higher": {"a": baseline, "b": other}.get(side) if side else None,
                }
            )
    return pd.DataFrame(rows)


def statements(table: pd.DataFrame) -> list[str]:
    """One plain-language line per row of :func:`compare_agents`."""
    lines = []
    for r in table.itertuples():
        higher, lower = _READS.get(r.figure, ("is higher", "is lower"))
        if not isinstance(r.higher, str):
            said = f"no difference resolved in {r.figure}"
        else:
            said = f"{r.other} {higher if r.higher == r.other else lower} than {r.baseline}"
        subset = "" if r.interval_decides else ", of the runs that reached it"
        interval = (
            f"mean difference {r.mean_diff:.3g} (95% CI {r.mean_diff_lo:.3g} to "
            f"{r.mean_diff_hi:.3g}{subset})"
            if math.isfinite(r.mean_diff_lo)
            else "no interval"
        )
        test = (
            f"Mann-Whitney p = {r.mann_whitney_p:.2g}"
            if math.isfinite(r.mann_whitney_p)
            else "nothing to rank"
        )
        lines.append(
            f"{r.env}, {r.figure}: {said}; {interval}, {test}, "
            f"reached by {r.reached_b} of {r.runs_b} {r.other} and {r.reached_a} of "
            f"{r.runs_a} {r.baseline} runs"
        )
    return lines


#: The claims :func:`findings` reads: per claim, the baseline, the other agent and its parts,
#: each (figure, directional, reading). A directional part expects the other agent's figure
#: resolved higher; a part that is not expects it not resolved higher. Steps to a confirmed
#: solve measure speed, the largest drop after first reaching 90% stability.
CLAIMS = {
    "Figure 2: asym-ac-ais slightly slower, no better at convergence": (
        "asym-ac",
        "asym-ac-ais",
        [
            ("env steps to a confirmed solve", True, "asym-ac-ais solves later"),
            ("final windowed return", False, "asym-ac-ais ends no higher"),
        ],
    ),
    "Sec. 3.3: asym-ac learns faster and more stably than sym-ac": (
        "asym-ac",
        "sym-ac",
        [
            ("env steps to a confirmed solve", True, "sym-ac solves later"),
            ("largest drop after first reaching 90%", True, "sym-ac drops further"),
        ],
    ),
}


def findings(table: pd.DataFrame) -> pd.DataFrame:
    """Per env and claim of :data:`CLAIMS`, from :func:`compare_agents` rows: ``holds`` is
    "no" where any part goes against the claim, "yes" where every part goes its way, "partly"
    where a directional part is resolved its way and another is not resolved, else "not
    resolved"; ``parts`` gives each part's reading."""
    cols = ["env", "claim", "holds", "parts"]
    rows = []
    for claim, (baseline, other, parts) in CLAIMS.items():
        if table.empty:
            break
        mine = table[(table["baseline"] == baseline) & (table["other"] == other)]
        for env, g in mine.groupby("env", sort=True):
            by_figure = {r.figure: r for r in g.itertuples()}
            said, ways, resolved_its_way = [], [], False
            for figure, directional, reads in parts:
                r = by_figure.get(figure)
                if r is None:
                    continue
                other_higher = r.higher == other
                if not directional:
                    way = "against" if other_higher else "its way"
                elif not isinstance(r.higher, str):
                    way = "not resolved"
                else:
                    way = "its way" if other_higher else "against"
                    resolved_its_way |= other_higher
                ways.append(way)
                said.append(f"{reads}: {way}")
            if not ways:
                continue
            if "against" in ways:
                holds = "no"
            elif "not resolved" not in ways:
                holds = "yes"
            else:
                holds = "partly" if resolved_its_way else "not resolved"
            rows.append({"env": env, "claim": claim, "holds": holds, "parts": "; ".join(said)})
    return pd.DataFrame(rows, columns=cols)
