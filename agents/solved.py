"""The solve rule, applied while a run trains (``TrainConfig.stop_when_solved``).

"Solved" must not be luck: with one or two episodes per update, a short window of a still
uniform Heaven-Hell policy can average 0.9 by chance. A run is solved at the first evaluation
of at least ``MIN_EVAL_EPISODES`` episodes whose sampled return reaches the threshold
(``SOLVED_FRACTION`` of the env's optimum) while the mean training return of the last
``WINDOW_EPISODES`` or more consecutive episodes (whole updates) also reaches it.
``gradvar.report.solve`` applies the same rule to a finished run's metrics.
"""

from __future__ import annotations

import math
from collections import deque

import envs

#: Consecutive training episodes a window mean covers, at least.
WINDOW_EPISODES = 100
#: Episodes an evaluation must have to confirm a solve, at least.
MIN_EVAL_EPISODES = 100
#: The fraction of the env's optimal return that counts as solved.
SOLVED_FRACTION = 0.9


def solve_threshold(env: str, fraction: float = SOLVED_FRACTION) -> float | None:
    """The return that counts as solved on a built-in env; None where its optimum is unknown."""
    optimum = envs.optimal_return(env)
    return None if optimum is None else fraction * optimum


class SolveWatch:
    """The windowed training return, update by update, and whether an evaluation confirms a
    solve (the rule of the module docstring)."""

    def __init__(self, threshold: float, window: int = WINDOW_EPISODES):
        self.threshold = float(threshold)
        self.window = int(window)
        self._updates: deque[tuple[int, float]] = deque()  # (episodes, return sum) per update
        self._episodes = 0
        self._sum = 0.0

    def add_update(self, episodes: int, return_mean: float) -> None:
        """Count one update's ``episodes`` episodes of mean return ``return_mean``."""
        self._updates.append((int(episodes), float(episodes) * float(return_mean)))
        self._episodes += int(episodes)
        self._sum += float(episodes) * float(return_mean)
        # the shortest run of whole updates that still holds at least `window` episodes
        while self._updates and self._episodes - self._updates[0][0] >= self.window:
            n, s = self._updates.popleft()
            self._episodes -= n
            self._sum -= s

    @property
    def window_mean(self) -> float:
        """Mean return of the current window; NaN until ``window`` episodes have been played."""
        return self._sum / self._episodes if self._episodes >= self.window else math.nan

    def confirms(self, eval_return_sampled: float, eval_episodes: int) -> bool:
        """Whether an evaluation now, of that sampled return and size, makes the run solved."""
        return (
            eval_episodes >= MIN_EVAL_EPISODES
            and eval_return_sampled >= self.threshold
            and self.window_mean >= self.threshold
        )
