"""The transition unit's bank (gradvar.measure.transition_bank).

Pins: the drawn transitions come one from each of n distinct episodes (so minibatch draws are
independent, as every interval over them assumes), episodes are kept in proportion to their
length (a transition drawn uniformly from all the policy's transitions), and the step within a
kept episode is uniform.
"""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from gradvar.measure.run import transition_bank


class Pool:
    """Episodes of length 1 or 10, half each: what transition_bank reads of a batch."""

    def __init__(self, n: int, seed: int):
        rng = np.random.default_rng(seed)
        self.lengths = torch.from_numpy(rng.choice([1, 10], size=n))
        self.ids = torch.arange(n) + 1_000_000 * seed

    def select(self, idx: torch.Tensor) -> SimpleNamespace:
        return SimpleNamespace(lengths=self.lengths[idx], ids=self.ids[idx])


def test_transitions_are_drawn_one_per_episode_in_proportion_to_length():
    loaded = SimpleNamespace(sample=lambda n, seed, belief: Pool(n, seed))
    n = 4000
    bank, steps = transition_bank(loaded, n, pool_size=1000, seed=3, belief=False)
    lengths = bank.lengths.numpy()
    assert len(lengths) == n and len(set(bank.ids.tolist())) == n  # n distinct episodes
    # P(kept episode has length 10) = 10 / (10 + 1) when kept with probability L / 10
    assert (lengths == 10).mean() == pytest.approx(10 / 11, abs=0.02)
    assert ((steps >= 0) & (steps < lengths)).all()
    long = steps[lengths == 10]
    assert np.bincount(long, minlength=10) / len(long) == pytest.approx(np.full(10, 0.1), abs=0.02)
