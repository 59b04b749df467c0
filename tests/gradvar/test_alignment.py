"""The noise-corrected alignment: E cos(g_M, G) from a reference too noisy to resolve G."""

import math

import numpy as np
import pytest
import torch

from gradvar.measure.stats import ReferenceGroups, StreamingEstimates


def _setup(rng, p=400, draws=256, groups=8, ref_noise=0.25, draw_noise=3.0):
    g = np.zeros(p)
    g[0] = 1.0  # |G| = 1
    # each group mean carries noise of total variance ref_noise^2 * p: cos(g_ref, G) ~ 0.4
    means = g + rng.normal(scale=ref_noise, size=(groups, p))
    x = g + rng.normal(scale=draw_noise / math.sqrt(p), size=(draws, p))
    return g, torch.from_numpy(means), torch.from_numpy(x)


def test_corrected_cosine_matches_the_cosine_to_the_true_gradient_where_the_raw_one_is_shrunk():
    """Draws g_k with E cos(g_k, G) = 1 / sqrt(1 + 9) ~ 0.32 (tr Sigma = 9, |G| = 1) against a
    reference whose 8 groups resolve G poorly: the raw cosine to their mean is about half the
    truth; the corrected one covers the truth (the mean cosine of the same draws to the exact
    G) in about 95% of repetitions."""
    rng = np.random.default_rng(0)
    covered, raw, est = 0, [], []
    reps = 60
    for i in range(reps):
        g, means, x = _setup(rng)
        groups = ReferenceGroups.of(means)
        sink = StreamingEstimates(means.mean(0), 1, ref_groups=groups)
        sink.add(x)
        summary = sink.summary(n_boot=400, seed=i)
        truth = float(np.mean(x.numpy() @ g / np.linalg.norm(x.numpy(), axis=1)))
        covered += summary["cos_true_lo"] <= truth <= summary["cos_true_hi"]
        raw.append(summary["cos_ref_mean"] / truth)
        est.append(summary["cos_true_mean"] / truth)
    assert 0.85 <= covered / reps <= 1.0
    assert np.mean(raw) < 0.6  # the raw cosine is shrunk by the reference's noise
    assert np.mean(est) == pytest.approx(1.0, abs=0.1)


def test_grad_sq_norm_of_distinct_groups_is_unbiased_and_unresolved_when_noise_swamps_it():
    rng = np.random.default_rng(1)
    vals, naive = [], []
    for _ in range(300):
        _, means, _ = _setup(rng, groups=8)
        groups = ReferenceGroups.of(means)
        vals.append(groups.grad_sq_norm().estimate)
        m = means.mean(0)
        naive.append(float(m @ m))
    assert np.mean(vals) == pytest.approx(1.0, abs=4 * np.std(vals) / np.sqrt(300))
    assert np.mean(naive) > 2.5  # ||g_ref||^2 = |G|^2 + tr Cov(g_ref) = 1 + 400 * 0.0625 / 8
    # G = 0: the interval of |G|^2 covers 0, and the alignment is not given a CI
    means = torch.from_numpy(rng.normal(scale=0.25, size=(8, 400)))
    sq = ReferenceGroups.of(means).grad_sq_norm()
    assert sq.lo < 0 < sq.hi


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_a_zero_draw_counts_as_a_cosine_of_zero_in_either_precision(dtype):
    """A minibatch whose gradient is exactly 0 (every weight 0: a transition after the last
    reward) has no direction: it counts as a cosine of 0, as the raw cosines count it. In
    float32 a norm floor of 1e-300 is 0, and 0 / 0 made the alignment NaN."""
    rng = np.random.default_rng(2)
    g, means, x = _setup(rng)
    x = x.to(dtype)
    x[::4] = 0.0
    groups = ReferenceGroups.of(means)
    sink = StreamingEstimates(means.mean(0), 1, ref_groups=groups)
    sink.add(x)
    summary = sink.summary(n_boot=200, seed=0)
    nonzero = x[1::4].double(), x[2::4].double(), x[3::4].double()
    dots = torch.cat([(v @ means.T) / v.norm(dim=1, keepdim=True) for v in nonzero])
    off = ~np.eye(means.shape[0], dtype=bool)
    expected = (
        float(dots.sum()) / (len(x) * means.shape[0]) / math.sqrt(float(groups.gram[off].mean()))
    )
    assert summary["cos_true_mean"] == pytest.approx(expected, rel=1e-5)
    assert summary["cos_true_lo"] <= summary["cos_true_mean"] <= summary["cos_true_hi"]
    assert summary["cos_ref_mean"] == pytest.approx(float(np.mean(sink.cos_ref_values)), rel=1e-12)
