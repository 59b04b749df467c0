"""Tests for gradvar.measure.stats against closed forms on synthetic gradients.

Notation: G is the true gradient, Sigma the per-episode covariance, an M-episode
minibatch estimate has covariance Sigma / M, B = tr Sigma / |G|^2 (noise scale).
High-dimensional closed forms (noise norms concentrate when the effective rank
(tr Sigma)^2 / tr Sigma^2 is large):
    E cos(g_M, G)        ~ 1 / sqrt(1 + B/M)
    E cos(g_a, g_b)      ~ 1 / (1 + B/M)
    E ||g_M - G|| / |G|  ~ sqrt(B/M)
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gradvar.measure.stats import (
    StreamingEstimates,
    bootstrap_ci,
    cosine,
    log_t_interval,
    noise_scale,
    paired_difference,
    paired_ratio,
    split_half_cosine,
)


def _unit(rng: np.random.Generator, p: int) -> np.ndarray:
    v = rng.standard_normal(p)
    return v / np.linalg.norm(v)


def _stream(draws: np.ndarray, g_ref: np.ndarray, m: int, **kw) -> StreamingEstimates:
    est = StreamingEstimates(torch.from_numpy(g_ref), m, **kw)
    est.add(torch.from_numpy(draws))
    return est


# --- (1) closed forms on Gaussian draws --------------------------------------------------


def test_gaussian_draws_match_closed_forms():
    rng = np.random.default_rng(1)
    p, m, k = 1000, 4, 400
    g = _unit(rng, p)  # |G|^2 = 1
    var = rng.uniform(0.5, 1.5, p)
    var *= 20.0 / var.sum()  # per-episode tr Sigma = 20, so B = 20
    tr_sigma, tr_m = var.sum(), var.sum() / m
    draws = g + rng.standard_normal((k, p)) * np.sqrt(var / m)
    s = _stream(draws, g, m).summary()

    # Gaussian: Var ||eps||^2 = 2 tr(Sigma_M^2); the sample form has ~1/(K-1) of it.
    sd_trace = math.sqrt(2 * np.sum((var / m) ** 2) / (k - 1))
    assert abs(s["trace_cov"] - tr_m) < 4 * sd_trace
    # The pair form has ~2x the sample form's variance; their difference ~1x (the sample
    # form is the efficient one), so the two forms agree within a few sd_trace.
    assert abs(s["trace_cov_pair"] - s["trace_cov"]) < 4 * sd_trace
    # CI (coverage is tested below): brackets the pair form, and its width is that of a
    # normal interval with the pair form's known sd, sqrt(2 tr(Sigma_M^2) / n_pairs).
    assert s["trace_cov_lo"] < s["trace_cov_pair"] < s["trace_cov_hi"]
    sd_pair = math.sqrt(2 * np.sum((var / m) ** 2) / (k // 2))
    assert s["trace_cov_hi"] - s["trace_cov_lo"] == pytest.approx(2 * 1.96 * sd_pair, rel=0.25)
    assert s["per_episode_variance"] == pytest.approx(m * s["trace_cov"])
    assert s["per_episode_variance_lo"] == pytest.approx(m * s["trace_cov_lo"])
    assert s["per_episode_variance_hi"] == pytest.approx(m * s["trace_cov_hi"])
    assert s["per_episode_variance"] == pytest.approx(tr_sigma, abs=4 * m * sd_trace)
    assert s["n_draws"] == k and s["n_pairs"] == k // 2 and s["batch_size"] == m

    b_over_m = tr_m  # |G| = 1
    assert s["cos_ref_mean"] == pytest.approx(1 / math.sqrt(1 + b_over_m), abs=0.01)
    assert s["cos_ref_lo"] < s["cos_ref_mean"] < s["cos_ref_hi"]
    assert s["rel_error"] == pytest.approx(math.sqrt(b_over_m), rel=0.01)
    assert s["pairwise_cos"] == pytest.approx(1 / (1 + b_over_m), abs=0.01)
    assert s["pairwise_cos_lo"] < s["pairwise_cos"] < s["pairwise_cos_hi"]

    # Unbiased, exact reference: ||mean - G||^2 ~ tr Cov / K.
    assert s["bias_cos"] == pytest.approx(1 / math.sqrt(1 + tr_m / k), abs=0.002)
    assert s["bias_rel"] == pytest.approx(math.sqrt(tr_m / k), rel=0.15)
    assert s["bias_rel_se"] == pytest.approx(math.sqrt(tr_m / k), rel=0.05)
    assert s["ref_trace_cov"] == 0.0 and s["grad_sq_norm"] == pytest.approx(1.0)
    assert s["noise_scale"] == pytest.approx(tr_sigma, abs=4 * m * sd_trace)
    assert s["cos_ref_predicted"] == pytest.approx(s["cos_ref_mean"], abs=0.01)


def test_trace_cov_sample_form_survives_large_mean():
    """tr Cov stays accurate when |G|^2 is 5 x 10^11 x the noise (cancellation guard)."""
    rng = np.random.default_rng(2)
    p, k = 200, 64
    g = 1e7 * _unit(rng, p)
    noise = rng.standard_normal((k, p))
    est = _stream(g + noise, g, 1)
    exact = float(np.sum(np.var(noise, axis=0, ddof=1)))
    assert est.trace_cov == pytest.approx(exact, rel=1e-9)


# --- (2) streaming in chunks -------------------------------------------------------------


@pytest.mark.parametrize(
    "chunks", [[1] * 101, [2, 3, 5, 7, 11, 13, 17, 19, 23, 1], [50, 51], [100, 1], [3, 98]]
)
def test_chunked_streaming_matches_one_chunk(chunks):
    rng = np.random.default_rng(3)
    p, k = 300, 101
    g = _unit(rng, p)
    draws = torch.from_numpy(g + 0.2 * rng.standard_normal((k, p))).float()
    g_ref = torch.from_numpy(g + 0.01 * rng.standard_normal(p))
    kw = dict(ref_trace_sigma=2.0, ref_num_episodes=1000)

    whole = StreamingEstimates(g_ref, 2, **kw)
    whole.add(draws.double())  # the same precision as the float64 buffer below
    single = StreamingEstimates(g_ref, 2, **kw)
    single.add(draws)  # float32 draws reduce in float32: equal to ~1e-6
    chunked = StreamingEstimates(g_ref, 2, **kw)
    buf = torch.empty(max(chunks), p, dtype=torch.float64)  # reused, as a harness might
    start = 0
    for c in chunks:
        buf[:c] = draws[start : start + c]
        chunked.add(buf[:c])
        buf.fill_(math.nan)  # a pair member kept as a view of buf would be poisoned
        start += c
    assert start == k

    # Pairs are consecutive draws of the whole stream, whatever the chunking.
    x = draws.double().numpy()
    direct = np.sum((x[0:100:2] - x[1:100:2]) ** 2, axis=1) / 2
    np.testing.assert_allclose(chunked.pair_trace_values, direct, rtol=1e-12)

    a, b, c = whole.summary(), chunked.summary(), single.summary()
    assert a.keys() == b.keys()
    for key in a:
        assert b[key] == pytest.approx(a[key], rel=1e-9, abs=1e-12, nan_ok=True), key
        assert c[key] == pytest.approx(a[key], rel=1e-5, abs=1e-7, nan_ok=True), key


# --- (3) bootstrap CIs cover at their nominal rate ---------------------------------------


def test_bootstrap_ci_coverage_of_a_mean():
    rng = np.random.default_rng(4)
    # BCa under-covers a little for skewed data at small n (~92 % at n = 40, ~94 % at 100).
    reps, n = 300, 100
    hits = 0
    for i in range(reps):
        x = rng.exponential(1.0, n)  # skewed on purpose; true mean 1
        ci = bootstrap_ci(x, confidence=0.95, seed=i, n_resamples=1000)
        assert ci.lo <= ci.estimate <= ci.hi
        hits += ci.lo <= 1.0 <= ci.hi
    assert 0.90 <= hits / reps <= 0.99


def test_trace_cov_ci_coverage():
    rng = np.random.default_rng(5)
    reps, p, k = 150, 20, 80
    var = rng.uniform(0.2, 2.0, p)
    g = _unit(rng, p)
    hits = 0
    for i in range(reps):
        draws = g + rng.standard_normal((k, p)) * np.sqrt(var)
        s = _stream(draws, g, 1).summary(n_boot=1000, seed=i)
        hits += s["trace_cov_lo"] <= var.sum() <= s["trace_cov_hi"]
    assert 0.88 <= hits / reps <= 0.99


def test_bootstrap_ci_degenerate_and_paired():
    assert math.isnan(bootstrap_ci([]).estimate)
    one = bootstrap_ci([3.0])
    assert one.estimate == 3.0 and math.isnan(one.lo) and math.isnan(one.hi)
    assert tuple(bootstrap_ci([2.0, 2.0, 2.0])) == (2.0, 2.0, 2.0)
    with pytest.raises(ValueError):
        bootstrap_ci([1.0, math.nan])
    with pytest.raises(ValueError):
        bootstrap_ci([1.0, 2.0], confidence=1.0)
    # 2-D input: rows resampled jointly; y = 2x exactly, so every resampled ratio is 0.5.
    x = np.random.default_rng(6).exponential(size=30)
    ci = bootstrap_ci(np.stack([x, 2 * x]), lambda a, b, axis=-1: a.mean(axis) / b.mean(axis))
    assert ci == pytest.approx((0.5, 0.5, 0.5))
    # Same seed, same interval.
    assert bootstrap_ci(x, seed=7) == bootstrap_ci(x, seed=7)


# --- (4) 1/M scaling ---------------------------------------------------------------------


def test_minibatch_variance_scales_as_one_over_m():
    rng = np.random.default_rng(8)
    p, k = 200, 256
    g = _unit(rng, p)
    scale = np.sqrt(rng.uniform(0.01, 0.09, p))
    # Non-Gaussian per-episode noise: centred exponentials, variance scale^2 per coordinate.
    episodes = g + scale * (rng.exponential(1.0, (k * 8, p)) - 1.0)
    tr_sigma = float(np.sum(scale**2))
    summaries = {}
    for m in (1, 2, 4, 8):
        minibatches = episodes[: k * m].reshape(k, m, p).mean(axis=1)
        # 99 %: the check below needs all four intervals at once.
        summaries[m] = _stream(minibatches, g, m).summary(confidence=0.99)
    for m, s in summaries.items():
        # The sample form's relative sd is ~1.5 % here (Var ||eps||^2 = 8 sum scale^4).
        assert s["per_episode_variance"] == pytest.approx(tr_sigma, rel=0.06), m
    # Constant within CI: one value lies inside every M's interval.
    assert max(s["per_episode_variance_lo"] for s in summaries.values()) < min(
        s["per_episode_variance_hi"] for s in summaries.values()
    )
    # ...while tr Cov itself does shrink: M=8 is clearly below M=1.
    assert summaries[8]["trace_cov_hi"] < summaries[1]["trace_cov_lo"]
    assert summaries[8]["trace_cov"] == pytest.approx(summaries[1]["trace_cov"] / 8, rel=0.15)


# --- (5) E cos(g_M, G) ~ 1 / sqrt(1 + B/M) ------------------------------------------------


def test_cosine_to_reference_follows_noise_scale():
    rng = np.random.default_rng(9)
    p, k, b = 2000, 200, 16.0
    g = _unit(rng, p)
    sigma2 = b / p  # isotropic, per coordinate, per episode
    for m in (1, 2, 4, 8, 16, 32, 64):
        draws = g + rng.standard_normal((k, p)) * math.sqrt(sigma2 / m)
        s = _stream(draws, g, m).summary()
        predicted = 1 / math.sqrt(1 + b / m)
        assert s["cos_ref_mean"] == pytest.approx(predicted, abs=0.01), m
        assert s["cos_ref_lo"] - 0.005 < predicted < s["cos_ref_hi"] + 0.005, m
        assert s["noise_scale"] == pytest.approx(b, rel=0.05), m
        # The harness's own consistency check, from measured quantities only.
        assert s["cos_ref_predicted"] == pytest.approx(s["cos_ref_mean"], abs=0.01), m


def test_split_half_cosine_and_helpers():
    rng = np.random.default_rng(10)
    p, n, b = 2000, 1000, 16.0
    g = _unit(rng, p)
    halves = g + rng.standard_normal((2, p)) * math.sqrt(b / p / (n // 2))
    c = split_half_cosine(torch.from_numpy(halves[0]), torch.from_numpy(halves[1]))
    assert c == pytest.approx(1 / (1 + 2 * b / n), abs=0.01)

    a = torch.tensor([1.0, 0.0])
    assert cosine(a, torch.tensor([0.0, 2.0])) == 0.0
    assert cosine(a, torch.tensor([-3.0, 0.0])) == -1.0
    assert cosine(a, torch.zeros(2)) == 0.0
    assert noise_scale(10.0, 2.0) == 5.0
    assert noise_scale(10.0, 0.0) == math.inf
    with pytest.raises(ValueError):
        noise_scale(-1.0, 1.0)


def test_noise_scale_removes_reference_noise_and_floors():
    rng = np.random.default_rng(11)
    p, k, n_ref = 1000, 100, 200
    # G lives on 10 nearly noiseless coordinates and the noise on the other 990, so the
    # reference's cross term 2<G, noise> is negligible next to its ||noise||^2 = 0.2.
    g = np.zeros(p)
    g[:10] = 1 / math.sqrt(10)
    var = np.full(p, 40.0 / 990)
    var[:10] = 1e-4
    tr_sigma = float(var.sum())
    g_ref = g + rng.standard_normal(p) * np.sqrt(var / n_ref)
    draws = g + rng.standard_normal((k, p)) * np.sqrt(var)
    kw = dict(ref_trace_sigma=tr_sigma, ref_num_episodes=n_ref)
    s = _stream(draws, g_ref, 1, **kw).summary()
    # ||g_ref||^2 ~ 1.2 +- 0.01: the correction recovers |G|^2 = 1, the raw norm would not.
    assert s["ref_sq_norm"] > 1.15
    assert s["grad_sq_norm"] == pytest.approx(1.0, abs=0.04)
    assert not s["grad_sq_norm_floored"]
    assert s["noise_scale"] == pytest.approx(tr_sigma, rel=0.05)

    # A reference that is all noise: |G|^2 is floored at the reference's noise level.
    pure_noise = rng.standard_normal(p) * math.sqrt(tr_sigma / p / 20)
    s = _stream(draws, pure_noise, 1, ref_trace_sigma=tr_sigma, ref_num_episodes=20).summary()
    assert s["grad_sq_norm_floored"]
    assert s["grad_sq_norm"] == pytest.approx(tr_sigma / 20)
    assert s["noise_scale"] == pytest.approx(s["per_episode_variance"] / (tr_sigma / 20))


# --- (6) bias detection ------------------------------------------------------------------


def test_bias_detected_only_when_present():
    rng = np.random.default_rng(12)
    p, m, k, tr_sigma = 500, 8, 400, 10.0
    g = _unit(rng, p)
    sd = math.sqrt(tr_sigma / p / m)

    def estimates(bias: np.ndarray, n_ref: int, with_ref_noise: bool = True):
        g_ref = g + rng.standard_normal(p) * math.sqrt(tr_sigma / p / n_ref)
        draws = g + bias + sd * rng.standard_normal((k, p))
        kw = dict(ref_trace_sigma=tr_sigma, ref_num_episodes=n_ref) if with_ref_noise else {}
        return _stream(draws, g_ref, m, **kw).summary()

    unbiased = estimates(np.zeros(p), n_ref=10_000)
    assert 0.7 < unbiased["bias_rel"] / unbiased["bias_rel_se"] < 1.5
    assert unbiased["bias_rel_excess"] < 0.05

    offset = 0.5 * _unit(rng, p)
    biased = estimates(offset, n_ref=10_000)
    assert biased["bias_rel"] / biased["bias_rel_se"] > 5
    assert biased["bias_rel_excess"] == pytest.approx(0.5, abs=0.05)
    assert biased["bias_cos"] < unbiased["bias_cos"] - 0.05

    # A small reference bank: its own noise must enter the SE, or an unbiased estimator
    # looks biased (here tr Cov(g_ref) = 8 x tr Cov(mean)).
    rng = np.random.default_rng(13)
    with_ref = estimates(np.zeros(p), n_ref=200)
    rng = np.random.default_rng(13)
    without_ref = estimates(np.zeros(p), n_ref=200, with_ref_noise=False)
    assert with_ref["bias_rel"] == without_ref["bias_rel"]
    assert 0.7 < with_ref["bias_rel"] / with_ref["bias_rel_se"] < 1.5
    assert without_ref["bias_rel"] / without_ref["bias_rel_se"] > 2.5


# --- (7) paired comparisons --------------------------------------------------------------


def test_paired_difference_uses_shared_noise():
    rng = np.random.default_rng(14)
    p, k = 500, 400
    g = _unit(rng, p)
    eps = rng.standard_normal((k, p)) * math.sqrt(4.0 / p)  # tr Cov_a = 4
    eta = rng.standard_normal((k, p)) * math.sqrt(0.04 / p)  # b adds tr 0.04 (1 %)
    g_ref = torch.from_numpy(g)
    a, b = StreamingEstimates(g_ref, 1), StreamingEstimates(g_ref, 1)
    a.add(torch.from_numpy(g + eps))
    b.add(torch.from_numpy(g + eps + eta))
    sa, sb = a.summary(), b.summary()

    diff = paired_difference(b, a, "trace_cov")
    # The estimate is of the resampled pair values (not summary()'s all-draws form), so the
    # interval is about it and holds it.
    pair_a, pair_b = a.pair_trace_values.mean(), b.pair_trace_values.mean()
    assert diff["mean"] == pytest.approx(pair_b - pair_a)
    assert diff["lo"] <= diff["mean"] <= diff["hi"]
    assert diff["lo"] > 0.0
    assert diff["mean"] == pytest.approx(0.04, abs=2 * (diff["hi"] - diff["lo"]))  # ~4 sd
    # Unpaired (independent resampling): half-widths add in quadrature and 0 is inside.
    unpaired_half = math.hypot(
        (sa["trace_cov_hi"] - sa["trace_cov_lo"]) / 2, (sb["trace_cov_hi"] - sb["trace_cov_lo"]) / 2
    )
    assert unpaired_half > diff["mean"]
    assert diff["hi"] - diff["lo"] < 0.25 * 2 * unpaired_half

    ratio = paired_ratio(b, a, "trace_cov")
    assert ratio["mean"] == pytest.approx(pair_b / pair_a)
    assert ratio["lo"] <= ratio["mean"] <= ratio["hi"]
    assert ratio["lo"] > 1.0
    assert ratio["mean"] == pytest.approx(1.01, abs=2 * (ratio["hi"] - ratio["lo"]))
    assert ratio["n"] == k // 2

    rel = paired_difference(b, a, "rel_error")
    assert rel["lo"] > 0.0 and rel["n"] == k
    unpaired_rel = math.hypot(
        (sa["rel_error_hi"] - sa["rel_error_lo"]) / 2, (sb["rel_error_hi"] - sb["rel_error_lo"]) / 2
    )
    assert rel["hi"] - rel["lo"] < 0.25 * 2 * unpaired_rel

    cos = paired_difference(b, a, "cos_ref")
    assert cos["hi"] < 0.0
    assert cos["mean"] == pytest.approx(sb["cos_ref_mean"] - sa["cos_ref_mean"])


def test_paired_comparison_rejects_unpaired_inputs():
    g = torch.ones(4)
    a, b = StreamingEstimates(g, 1), StreamingEstimates(g, 1)
    a.add(torch.randn(6, 4))
    b.add(torch.randn(5, 4))
    with pytest.raises(ValueError):
        paired_difference(a, b, "trace_cov")
    b.add(torch.randn(1, 4))
    with pytest.raises(ValueError):
        paired_difference(a, b, "variance")
    c = StreamingEstimates(2 * g, 1)
    c.add(torch.randn(6, 4))
    with pytest.raises(ValueError):
        paired_difference(a, c, "cos_ref")
    paired_difference(a, c, "trace_cov")  # no g_ref involved: allowed


def test_input_validation():
    with pytest.raises(ValueError):
        StreamingEstimates(torch.zeros(3), 1)
    with pytest.raises(ValueError):
        StreamingEstimates(torch.ones(3), 1, ref_trace_sigma=1.0)
    est = StreamingEstimates(torch.ones(3), 1)
    with pytest.raises(ValueError):
        est.add(torch.ones(2, 4))
    with pytest.raises(ValueError):
        est.add(torch.tensor([[1.0, math.inf, 0.0]]))
    est.add(torch.ones(3))  # a single (P,) draw
    with pytest.raises(ValueError):
        est.summary()


def test_log_t_interval_is_a_t_interval_on_logs():
    # logs 0, 1, 2: mean 1, sd 1, n 3; t(0.975, 2) = 4.302652729911275 (tables)
    est = log_t_interval([1.0, math.e, math.e**2])
    half = 4.302652729911275 / math.sqrt(3)
    assert est.estimate == pytest.approx(math.e)
    assert (est.lo, est.hi) == pytest.approx((math.exp(1 - half), math.exp(1 + half)))
    assert log_t_interval([2.0, 2.0]) == pytest.approx((2.0, 2.0, 2.0))
    # skewed in log, so neither the median (1) nor the arithmetic mean passes for it
    assert log_t_interval([1.0, 1.0, math.e**3]).estimate == pytest.approx(math.e)
    one = log_t_interval([3.0])
    assert one.estimate == pytest.approx(3.0) and math.isnan(one.lo) and math.isnan(one.hi)
    assert all(math.isnan(x) for x in log_t_interval([1.0, 0.0]))  # a ratio is positive
    assert all(math.isnan(x) for x in log_t_interval([]))


def test_paired_ratio_subtracts_the_noise_estimates_pair_by_pair():
    """The pair-form correction: each side's per-pair tr Cov values minus its noise estimate's
    on the same draws, then the ratio of the means (NaN where the noise swamps a side)."""
    from gradvar.measure.stats import StreamingEstimates, paired_ratio

    gen = torch.Generator().manual_seed(0)
    g_ref = torch.ones(5, dtype=torch.float64)

    def sink(scale: float) -> StreamingEstimates:
        s = StreamingEstimates(g_ref, 1)
        s.add(scale * torch.randn(40, 5, generator=gen, dtype=torch.float64))
        return s

    a, b, na, nb = sink(3.0), sink(2.0), sink(1.0), sink(0.5)
    got = paired_ratio(a, b, noise=(na, nb), n_boot=200)
    want = (a.pair_trace_values - na.pair_trace_values).mean() / (
        b.pair_trace_values - nb.pair_trace_values
    ).mean()
    assert got["mean"] == pytest.approx(want, rel=1e-12)
    assert got["lo"] < got["mean"] < got["hi"]
    assert paired_ratio(a, b, n_boot=200)["mean"] != pytest.approx(want)
    swamped = paired_ratio(a, nb, noise=(na, sink(10.0)), n_boot=200)
    assert math.isnan(swamped["mean"]) and math.isnan(swamped["lo"])
    with pytest.raises(ValueError, match="noise correction is for trace_cov"):
        paired_ratio(a, b, "cos_ref", noise=(na, nb))
