"""Critic uncertainty, bias and MSE: the squared bias from independent pairs, the ratio
interval over critic refits, and the exact-critic counterpart of the learned estimators."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from gradvar.measure.estimators import WeightInputs, psi
from gradvar.measure.stats import (
    StreamingEstimates,
    hierarchical_ratio,
    paired_ratio,
    positive_ratio,
    positive_ratio_interval,
    squared_mean_norm,
)


def test_squared_mean_norm_is_unbiased_where_the_norm_of_the_mean_is_not():
    """||E g||^2 = 1 for draws N(mu, I) in P = 50 dimensions; with 64 draws ||mean||^2 is
    1 + 50 / 64 on average, the pair estimate 1, and its SE matches its spread."""
    rng = np.random.default_rng(0)
    p, n, reps = 50, 64, 300
    mu = np.zeros(p)
    mu[0] = 1.0
    est, ses, naive = [], [], []
    for _ in range(reps):
        draws = torch.from_numpy(rng.normal(size=(n, p)) + mu)
        sink = StreamingEstimates(torch.ones(p, dtype=torch.float64), 1)
        sink.add(draws)
        b, se = squared_mean_norm(sink)
        est.append(b)
        ses.append(se)
        naive.append(float(sink.mean @ sink.mean))
    est = np.array(est)
    assert abs(est.mean() - 1.0) < 4 * est.std() / np.sqrt(reps)
    assert np.mean(naive) - 1.0 == pytest.approx(p / n, rel=0.15)
    assert np.mean(ses) == pytest.approx(est.std(), rel=0.2)


def test_hierarchical_ratio_covers_the_spread_between_fits():
    """No episode noise, three fits with ratios 0.5, 1 and 2: the pooled ratio is 3.5 / 3 and
    the interval reaches both extremes (a resample of three copies of one fit has
    probability 1/27 > 2.5%); an interval over the episodes alone would be a point."""
    den = np.ones((3, 40))
    num = np.array([0.5, 1.0, 2.0])[:, None] * den
    r = hierarchical_ratio(num, den, n_boot=4000, seed=1)
    assert r["mean"] == pytest.approx(3.5 / 3)
    assert r["lo"] == pytest.approx(0.5) and r["hi"] == pytest.approx(2.0)
    assert r["fits"] == 3


def test_hierarchical_ratio_with_one_fit_covers_the_true_ratio():
    """One fit: the percentile bootstrap of a ratio of means, covering the true ratio 2 of
    paired exponential units in about 95% of repetitions."""
    rng = np.random.default_rng(2)
    covered = 0
    reps = 200
    for i in range(reps):
        y = rng.exponential(1.0, size=(1, 120))
        x = 2.0 * y * rng.exponential(1.0, size=(1, 120))
        r = hierarchical_ratio(x, y, n_boot=400, seed=i)
        covered += r["lo"] <= 2.0 <= r["hi"]
    assert 0.88 <= covered / reps <= 0.995


def _inputs(values, v_hist, v_state, q_estimator="td0"):
    """A 3-episode batch (lengths 3, 2, 1; the first cut at the cap, the rest terminated)."""
    batch = SimpleNamespace(
        rewards=torch.tensor([[1.0, 0.5, -1.0], [0.2, 2.0, 0.0], [3.0, 0.0, 0.0]]),
        lengths=torch.tensor([3, 2, 1]),
        terminated=torch.tensor([False, True, True]),
        horizon=3,
        batch_size=3,
    )
    q = torch.randn(3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    oracle = SimpleNamespace(v_hist=v_hist, v_state=v_state, q_hist=q, q_state=q + 0.1)
    return WeightInputs(batch, 0.9, values, oracle, q_estimator, td_n=2, td_lambda=0.5)


@pytest.mark.parametrize("q_estimator", ["td0", "td-n", "td-lambda", "mc"])
@pytest.mark.parametrize("form", ["q", "advantage"])
def test_critic_error_of_exact_critics_is_zero(q_estimator, form):
    """The critic error is measured against the learned estimator's own form with exact V, so
    exact critics have none; against Q(h, a) they would (the TD target's sampling noise)."""
    gen = torch.Generator().manual_seed(1)
    v_hist = torch.randn(3, 3, dtype=torch.float64, generator=gen)
    v_state = torch.randn(3, 3, dtype=torch.float64, generator=gen)
    pad = torch.nn.functional.pad
    values = {"h": pad(v_hist, (0, 1), value=7.0), "hs": pad(v_state, (0, 1), value=-7.0)}
    inputs = _inputs(values, v_hist, v_state, q_estimator)
    for est in ("hopg", "shpg"):
        assert torch.equal(psi(f"{est}-critic-error", inputs, form), torch.zeros(3, 3))
    if q_estimator == "td0":  # not the oracle's Q: a zero error there would be a coincidence
        assert not torch.allclose(psi("hopg", inputs, form), psi("hopg-oracle", inputs, form))
    # a critic off by a constant has an error wherever its values are read (not by mc in the
    # Q form, which reads none)
    off = {"h": values["h"] + 1.0, "hs": values["hs"]}
    if q_estimator != "mc" or form == "advantage":
        err = psi("hopg-critic-error", _inputs(off, v_hist, v_state, q_estimator), form)
        assert err.abs().max() > 0


def test_refit_names_read_their_own_critics():
    gen = torch.Generator().manual_seed(2)
    v = torch.randn(3, 3, dtype=torch.float64, generator=gen)
    pad = torch.nn.functional.pad
    values = {"h": pad(v, (0, 1)), "h@2": pad(v + 1.0, (0, 1)), "hs": pad(v, (0, 1))}
    inputs = _inputs(values, v, v)
    assert torch.equal(psi("hopg-critic-error", inputs), torch.zeros(3, 3))
    assert psi("hopg-critic-error@2", inputs).abs().max() > 0
    assert not torch.equal(psi("hopg@2", inputs), psi("hopg", inputs))


def test_positive_ratio_interval_maps_a_side_at_or_below_zero():
    """Exact: a resample whose denominator is <= 0 is a ratio of +inf, one whose numerator is
    <= 0 a ratio of 0, one with both <= 0 is dropped; the bounds are resampled values."""

    lo, hi = positive_ratio_interval([1.0, 1.0, 1.0, 1.0], [1.0, 0.5, -1.0, 0.0], 0.5)
    assert (lo, hi) == (1.0, math.inf)
    assert positive_ratio_interval([-1.0, 2.0, -3.0], [1.0, 1.0, -1.0], 0.5) == (0.0, 2.0)
    assert all(math.isnan(x) for x in positive_ratio_interval([-1.0], [0.0]))
    assert positive_ratio(2.0, 4.0) == 0.5
    assert math.isnan(positive_ratio(-1.0, 4.0)) and math.isnan(positive_ratio(1.0, 0.0))


def test_hierarchical_ratio_with_a_denominator_that_cannot_be_told_from_zero():
    """Unbiased MSE estimates of a small quantity can be negative per unit: when the
    denominator's resampled means cross 0 the interval is [lo >= 0, inf], never a negative
    bound; a numerator whose estimate is <= 0 gives no point ratio and a lower bound of 0."""
    rng = np.random.default_rng(3)
    num = rng.exponential(1.0, size=(2, 60))
    den = 0.1 + rng.normal(0.0, 1.0, size=(2, 60))
    den -= den.mean() - 0.05  # a positive estimate whose resamples reach below 0
    r = hierarchical_ratio(num, den, n_boot=2000, seed=0)
    assert r["mean"] == pytest.approx(num.mean() / 0.05)
    assert 0.0 <= r["lo"] < r["mean"] and r["hi"] == math.inf
    neg = hierarchical_ratio(den - 0.1, num, n_boot=2000, seed=0)
    assert math.isnan(neg["mean"]) and neg["lo"] == 0.0 and 0.0 < neg["hi"] < math.inf


def test_paired_ratio_interval_stays_positive_when_the_noise_leaves_little():
    """The pair form leaves a small denominator whose resamples cross 0: the interval is
    [lo >= 0, inf] (the old percentile interval of raw ratios had a negative bound)."""

    g_ref = torch.ones(4, dtype=torch.float64)

    def sink(scale: float, gen: torch.Generator) -> StreamingEstimates:
        s = StreamingEstimates(g_ref, 1)
        s.add(scale * torch.randn(60, 4, generator=gen, dtype=torch.float64))
        return s

    for seed in range(50):  # the first seed whose denominator estimate is small but positive
        gen = torch.Generator().manual_seed(seed)
        a, b, na, nb = sink(3.0, gen), sink(1.0, gen), sink(1.0, gen), sink(1.0, gen)
        den = (b.pair_trace_values - nb.pair_trace_values).mean()
        if 0.0 < den < 0.2:
            break
    else:
        pytest.fail("no seed gave a small positive denominator")
    got = paired_ratio(a, b, noise=(na, nb), n_boot=1000, seed=0)
    assert got["mean"] > 0.0
    assert got["lo"] >= 0.0 and got["hi"] == math.inf
