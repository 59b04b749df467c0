"""The streaming, adaptive reference gradient g_ref.

A trained policy's true gradient G is small next to the per-episode noise: two halves of N
episodes have E cos(half1, half2) ~ 1 / (1 + 2B / N) for a noise scale B = tr(Sigma) / |G|^2,
so a split-half cosine of 0.99 needs N ~ 200 B episodes, far more than a bank held in memory.
The reference therefore streams: episodes come in chunks, each chunk costs one forward and one
backward of its summed weighted log-probabilities (:func:`gradvar.measure.gradients.
summed_gradient`), and the chunk sums are folded round-robin into a fixed number of groups.
Memory is ``groups`` P-vectors whatever N is; the first and second half of the groups are the
split halves. It grows until the split-half cosine reaches ``target`` or a budget (episodes,
seconds) runs out, and records N, the time and the split-half cosine.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from agents import LoadedAgent
from agents.rollout import EpisodeBatch
from gradvar.measure.gradients import summed_gradient
from gradvar.measure.stats import split_half_cosine

#: chunk -> its weights (1, B, T) of the reference estimator (float32 gamma^t psi_t, masked)
Weigh = Callable[[EpisodeBatch], torch.Tensor]


@dataclass(frozen=True)
class ReferenceBudget:
    """How far the streaming reference may grow."""

    target: float = 0.99
    """Stop once the split-half cosine reaches this (in (0, 1))."""
    max_episodes: int = 100_000
    """Stop after this many episodes at most."""
    max_seconds: float = 600.0
    """Stop once this much time has gone (checked after each round of chunks)."""
    chunk: int = 256
    """Episodes sampled and differentiated at a time."""
    groups: int = 8
    """Groups the chunk sums are folded into (even; halves are the first and last half)."""
    min_episodes: int = 0
    """Never stop before this many episodes (e.g. the fixed-size reference's own size)."""

    def validate(self) -> ReferenceBudget:
        """Raise ValueError naming the first setting out of range."""
        if not 0.0 < self.target < 1.0:
            raise ValueError(f"reference target must be in (0, 1), got {self.target}")
        if self.max_episodes < 1 or not self.max_seconds > 0:
            raise ValueError(
                "reference budget must be positive: max_episodes "
                f"{self.max_episodes}, max_seconds {self.max_seconds}"
            )
        if self.chunk < 1 or self.groups < 2 or self.groups % 2:
            raise ValueError(
                f"reference chunk must be >= 1 and groups even >= 2, got {self.chunk}, "
                f"{self.groups}"
            )
        return self


@dataclass
class StreamedReference:
    """The reference and what it took."""

    mean: torch.Tensor
    """g_ref (P,): the mean gradient over all its episodes."""
    group_sums: torch.Tensor
    """(groups, P) sums of the chunks folded into each group."""
    group_episodes: np.ndarray
    """(groups,) episodes per group."""
    group_steps: np.ndarray
    """(groups,) env steps of each group's episodes (the transition unit's group sizes)."""
    episodes: int
    seconds: float
    split_half_cos: float
    resolved: bool
    """Whether the split-half cosine reached the target."""
    steps: int
    """Env steps of all its episodes."""
    returns_sum: float
    """Sum of its episodes' undiscounted returns."""
    longest: int
    """The longest of its episodes, in steps."""

    @property
    def halves(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The means of the first and the second half of the groups."""
        g = len(self.group_episodes) // 2
        n1, n2 = self.group_episodes[:g].sum(), self.group_episodes[g:].sum()
        return self.group_sums[:g].sum(0) / n1, self.group_sums[g:].sum(0) / n2

    def episodes_to_resolve(self, target: float) -> int | None:
        """About how many episodes would reach ``target``: from E cos ~ 1 / (1 + 2B/N) with
        B estimated from the split-half cosine now; None when that cosine is not positive."""
        c = self.split_half_cos
        if not c > 0:
            return None
        b = self.episodes * (1 / c - 1) / 2
        return int(math.ceil(2 * b * target / (1 - target)))

    def record(self) -> dict[str, float | int | bool | None]:
        """The ``reference`` record of ``verdict.json``."""
        return {
            "episodes": self.episodes,
            "seconds": self.seconds,
            "split_half_cos": self.split_half_cos,
            "resolved": self.resolved,
        }


def stream_reference(
    loaded: LoadedAgent,
    weigh: Weigh,
    budget: ReferenceBudget,
    seed: int,
    belief: bool = False,
    progress: Callable[[int], None] | None = None,
) -> StreamedReference:
    """Grow g_ref chunk by chunk until ``budget`` says stop (see the module docstring).

    Chunk k is sampled with its own seed, spawned from ``seed``, so the reference is the same
    for the same seed and budget, and independent of every other bank of the measurement.
    A stop is checked after every round of ``groups`` chunks, so every group holds as many
    chunks as every other; chunks shrink below ``budget.chunk`` where a round of them would
    pass ``max_episodes``. ``progress`` is called after every chunk with the episodes so far.
    """
    budget.validate()
    agent = loaded.agent
    # a round never overshoots the episode budget by more than its rounding
    size = max(1, min(budget.chunk, budget.max_episodes // budget.groups))
    seeds = np.random.SeedSequence(seed)
    sums: torch.Tensor | None = None
    counts = np.zeros(budget.groups, dtype=np.int64)
    group_steps = np.zeros(budget.groups, dtype=np.int64)
    steps, returns_sum, n, longest = 0, 0.0, 0, 0
    start = time.perf_counter()
    split = -1.0
    while True:
        for g in range(budget.groups):
            (child,) = seeds.spawn(1)
            chunk = loaded.sample(size, seed=int(child.generate_state(1)[0]), belief=belief)
            # the sums, like all the statistics, are kept on CPU in float64
            total = summed_gradient(agent, chunk, weigh(chunk))[0].double().cpu()
            sums = (
                torch.zeros(budget.groups, total.shape[0], dtype=torch.float64)
                if sums is None
                else sums
            )
            sums[g] += total
            counts[g] += chunk.batch_size
            group_steps[g] += chunk.num_steps
            longest = max(longest, int(chunk.lengths.max()))
            steps += chunk.num_steps
            returns_sum += float(chunk.returns().sum())
            n += chunk.batch_size
            if progress is not None:
                progress(n)
        half = budget.groups // 2
        split = split_half_cosine(
            sums[:half].sum(0) / counts[:half].sum(), sums[half:].sum(0) / counts[half:].sum()
        )
        seconds = time.perf_counter() - start
        if n >= budget.min_episodes and (
            split >= budget.target or n >= budget.max_episodes or seconds >= budget.max_seconds
        ):
            break
    return StreamedReference(
        mean=(sums.sum(0) / n),
        group_sums=sums,
        group_episodes=counts,
        group_steps=group_steps,
        episodes=n,
        seconds=seconds,
        split_half_cos=float(split),
        resolved=bool(split >= budget.target),
        steps=steps,
        returns_sum=returns_sum,
        longest=longest,
    )
