"""When a run solves its env, and how stably it stays solved.

A run is solved by the rule of ``agents.solved`` (an evaluation of at least 100 episodes and
the training return of the last 100 or more episodes both at 90% of the optimum). The
stability measure is the largest drop of that windowed training return below its running
maximum after it first reaches the threshold.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from agents.solved import MIN_EVAL_EPISODES, SOLVED_FRACTION, WINDOW_EPISODES
from gradvar.measure.stats import t_half_width


@dataclass(frozen=True)
class Solve:
    """One run's solve and stability figures."""

    threshold: float
    """The return that counts as solved: ``fraction`` x the env's optimum."""
    steps: int | None
    """Env steps of the confirming evaluation; None when the run never solved."""
    window_first: int | None
    """Env steps at which the windowed training return first reached the threshold."""
    largest_drop: float
    """Largest fall of the windowed training return below its running maximum after
    ``window_first`` (0 when it never fell; NaN when it never reached the threshold)."""
    final_window: float
    """The windowed training return at the end of the run."""


def window_means(train: pd.DataFrame, window: int = WINDOW_EPISODES) -> pd.Series:
    """Per update: the mean return of the shortest run of whole updates, ending there, that
    holds at least ``window`` episodes (NaN until that many episodes have been played).

    ``train`` holds a run's ``kind == "train"`` rows in update order, with ``episodes`` (the
    episodes played so far, as ``agents.train`` logs it) and ``return_mean`` (the mean
    undiscounted return of the update's own episodes).
    """
    counts = np.concatenate([[0.0], train["episodes"].to_numpy(dtype=float)])
    episodes = np.diff(counts)  # each update's own episodes
    if (episodes < 0).any():
        raise ValueError("episodes must be the running count of episodes (non-decreasing)")
    sums = np.concatenate([[0.0], np.cumsum(episodes * train["return_mean"].to_numpy(float))])
    ends = np.arange(1, len(episodes) + 1)
    # the latest start s with counts[end] - counts[s] >= window
    starts = np.searchsorted(counts, counts[ends] - window, side="right") - 1
    valid = starts >= 0
    starts = np.clip(starts, 0, None)
    means = (sums[ends] - sums[starts]) / np.maximum(counts[ends] - counts[starts], 1.0)
    return pd.Series(np.where(valid, means, np.nan), index=train.index)


def solve(
    metrics: pd.DataFrame,
    optimum: float,
    eval_episodes: int,
    fraction: float = SOLVED_FRACTION,
    window: int = WINDOW_EPISODES,
    min_eval_episodes: int = MIN_EVAL_EPISODES,
) -> Solve:
    """The solve figures of one run from its ``metrics.parquet`` rows.

    ``eval_episodes`` is the run's evaluation size (its config's ``eval_episodes``): a run
    whose evaluations are smaller than ``min_eval_episodes`` can never count as solved.
    """
    if not optimum > 0:
        raise ValueError(f"a solve threshold needs a positive optimum, got {optimum}")
    threshold = fraction * optimum
    train = metrics[metrics["kind"] == "train"].sort_values("update", kind="stable")
    evals = metrics[metrics["kind"] == "eval"].sort_values("env_steps", kind="stable")
    means = window_means(train, window)
    steps = train["env_steps"].to_numpy()
    reached = np.flatnonzero(means.to_numpy() >= threshold)
    final = float(means.iloc[-1]) if len(means) else math.nan
    if not len(reached):
        return Solve(threshold, None, None, math.nan, final)
    first = reached[0]
    after = means.to_numpy()[first:]
    drop = float(np.max(np.maximum.accumulate(after) - after))
    confirmed = None
    if eval_episodes >= min_eval_episodes:
        # the windowed training return at each evaluation: that of the last update before it
        at = np.searchsorted(steps, evals["env_steps"].to_numpy(), side="right") - 1
        window_at = np.where(at >= 0, means.to_numpy()[np.clip(at, 0, None)], np.nan)
        ok = (evals["eval_return_sampled"].to_numpy() >= threshold) & (window_at >= threshold)
        if ok.any():
            confirmed = int(evals["env_steps"].to_numpy()[np.flatnonzero(ok)[0]])
    return Solve(threshold, confirmed, int(steps[first]), drop, final)


def solve_table(
    metrics: pd.DataFrame,
    optimum: dict[str, float],
    eval_episodes: dict[tuple[str, str, int], int],
    fraction: float = SOLVED_FRACTION,
) -> pd.DataFrame:
    """One row per (env, agent, seed) of a sweep's metrics dataset with its :class:`Solve`
    figures; ``eval_episodes`` maps each (env, agent, seed) to its run's evaluation size."""
    rows = []
    for (env, agent, seed), m in metrics.groupby(["env", "agent", "seed"], sort=True):
        found = solve(m, optimum[env], eval_episodes[(env, agent, int(seed))], fraction)
        rows.append(
            {
                "env": env,
                "agent": agent,
                "seed": int(seed),
                "env_steps": int(m["env_steps"].max()),
                "threshold": found.threshold,
                "steps_to_solve": found.steps,
                "window_first": found.window_first,
                "largest_drop": found.largest_drop,
                "final_window": found.final_window,
            }
        )
    table = pd.DataFrame(rows)
    return table.astype({"steps_to_solve": "Int64", "window_first": "Int64"})


def solve_summary(table: pd.DataFrame, confidence: float = 0.95) -> pd.DataFrame:
    """Per env and agent, over the seeds of a :func:`solve_table`: how many solved, the median
    and range of their steps to solve (unsolved runs count as "more than their budget", so the
    median is over all seeds and is None when half or more did not solve), the mean steps to
    solve with its Student-t interval over seeds (only when every seed solved: an unsolved run
    has no steps to average), the mean final windowed return with its Student-t interval, and
    the median largest drop."""
    rows = []
    for (env, agent), g in table.groupby(["env", "agent"], sort=True):
        steps = g["steps_to_solve"]
        solved = steps.dropna().astype(float).to_numpy()
        # unsolved runs sort last: the median exists while fewer than half are unsolved
        ordered = np.sort(np.r_[solved, np.full(len(g) - len(solved), np.inf)])
        median = float(np.median(ordered)) if len(ordered) else math.nan
        every = len(solved) == len(g) and len(g) > 0
        steps_half = float(t_half_width(solved, confidence=confidence)) if every else math.nan
        steps_mean = float(solved.mean()) if every else math.nan
        final = g["final_window"].to_numpy(dtype=float)
        half = float(t_half_width(final, confidence=confidence)) if len(final) else math.nan
        rows.append(
            {
                "env": env,
                "agent": agent,
                "seeds": len(g),
                "solved": len(solved),
                "steps_median": median if math.isfinite(median) else None,
                "steps_min": float(solved.min()) if len(solved) else None,
                "steps_max": float(solved.max()) if len(solved) else None,
                "steps_mean": steps_mean,
                "steps_lo": steps_mean - steps_half,
                "steps_hi": steps_mean + steps_half,
                "final_mean": float(final.mean()) if len(final) else math.nan,
                "final_lo": float(final.mean() - half),
                "final_hi": float(final.mean() + half),
                "largest_drop_median": float(np.nanmedian(g["largest_drop"]))
                if g["largest_drop"].notna().any()
                else math.nan,
            }
        )
    return pd.DataFrame(rows)
