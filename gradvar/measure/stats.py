"""Streaming quality statistics for minibatch policy-gradient estimators.

For one estimator and one minibatch size M the harness draws K independent minibatch
estimates g_1..g_K (P-vectors; P up to ~10^6) and compares them with a reference
gradient g_ref, the mean of an unbiased estimator over a large, separate bank of episodes.
K x P draws do not fit in memory for every (estimator, M), so :class:`StreamingEstimates`
keeps only a float64 running sum vector plus a few scalars per draw and per pair of draws:

* per draw k:  ||g_k||^2, <g_k, g_ref>, ||g_k - g_ref||^2
* per pair j (draws 2j and 2j+1 of the whole stream):  <g_a, g_b>, ||g_a - g_b||^2

Every metric of ``docs/measurement.md`` ("Quantities") is a function of these, and every
per-draw or per-pair scalar is an i.i.d. sample, so confidence intervals come from
bootstrapping those scalars (:func:`bootstrap_ci`, which wraps ``scipy.stats.bootstrap``).
Draw k of every estimator uses the same episodes, so two estimators' scalars are paired and
:func:`paired_difference` / :func:`paired_ratio` resample them jointly.

Notation used in the docstrings: G = E[g] (the true gradient when the estimator is
unbiased), Sigma = per-episode covariance, so Cov(g_M) = Sigma / M for an episode-mean
minibatch; tr Cov(g_M) is ``trace_cov`` and tr Sigma = M * tr Cov(g_M).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import scipy.stats
import torch
from numpy.typing import ArrayLike

from gradvar.measure.workspace import Workspace

__all__ = [
    "Interval",
    "StreamingEstimates",
    "bootstrap_ci",
    "cosine",
    "log_t_interval",
    "noise_scale",
    "paired_difference",
    "paired_ratio",
    "positive_ratio",
    "positive_ratio_interval",
    "ratio_of_means",
    "split_half_cosine",
    "t_half_width",
]

DEFAULT_N_BOOT = 2000
# Bound on the elements of one resampling batch handed to scipy (n_values x batch rows):
# BCa's jackknife is an (n x n) array when unbatched, 800 MB for 10^4 draws.
_MAX_BATCH_ELEMENTS = 1 << 22
# Metrics that paired_difference / paired_ratio accept -> the StreamingEstimates property
# holding their i.i.d. per-pair or per-draw scalars.
_METRIC_VALUES = {
    "trace_cov": "pair_trace_values",
    "pairwise_cos": "pair_cos_values",
    "cos_ref": "cos_ref_values",
    "rel_error": "rel_error_values",
}


class Interval(NamedTuple):
    """A point estimate with a two-sided confidence interval."""

    estimate: float
    lo: float
    hi: float


def bootstrap_ci(
    values: ArrayLike,
    statistic: Callable[..., np.ndarray | float] = np.mean,
    confidence: float = 0.95,
    seed: int | None = None,
    n_resamples: int = DEFAULT_N_BOOT,
) -> Interval:
    """Bootstrap confidence interval of ``statistic(values)`` via ``scipy.stats.bootstrap``.

    ``values`` is either a 1-D array of i.i.d. observations, or a 2-D array of shape (s, n)
    holding s samples observed on the same n units; the columns are then resampled jointly
    (``paired=True``) and ``statistic`` is called as ``statistic(row_0, ..., row_{s-1})``.
    A statistic with an ``axis`` keyword (like ``np.mean``) is evaluated vectorised.

    Method: BCa (bias-corrected and accelerated, Efron 1987). Most statistics here are
    skewed (squared norms, cosines near 1, ratios of variances); BCa is second-order
    accurate and transformation-respecting, where the percentile interval is only first
    order. When BCa is undefined on a given bootstrap distribution (scipy returns NaN, e.g.
    the estimate lies outside every resampled value) the percentile interval of the same
    resamples is returned instead.

    Cost: the BCa acceleration needs the n leave-one-out jackknife statistics, O(n^2)
    work (about 1 s for n = 10^4 on one CPU core); memory is bounded by batching.

    Degenerate inputs: fewer than 2 observations give ``lo = hi = nan`` (a single value has
    no sampling spread to resample); zero spread (every sample constant) gives
    ``lo = hi = estimate``, the only value any resample can take.

    Raises:
        ValueError: on non-finite values, a confidence outside (0, 1), or ``values`` of
            more than two dimensions.
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    data = np.asarray(values, dtype=np.float64)
    if data.ndim == 1:
        samples = (data,)
    elif data.ndim == 2:
        samples = tuple(data)
    else:
        raise ValueError(f"values must be 1-D or 2-D (samples x units), got shape {data.shape}")
    if not np.all(np.isfinite(data)):
        raise ValueError("values contain non-finite entries")
    n = samples[0].shape[0] if samples else 0
    if n == 0:
        return Interval(math.nan, math.nan, math.nan)
    estimate = float(statistic(*samples))
    if n < 2:
        return Interval(estimate, math.nan, math.nan)
    if all(np.ptp(s) == 0.0 for s in samples):
        return Interval(estimate, estimate, estimate)

    kwargs = dict(
        paired=len(samples) > 1,
        confidence_level=confidence,
        batch=max(1, _MAX_BATCH_ELEMENTS // n),
    )
    rng = np.random.default_rng(seed)
    # A NaN BCa interval (degenerate bootstrap or jackknife distribution, which also makes
    # scipy divide 0 by 0 for the acceleration) is handled below by the percentile fallback.
    with warnings.catch_warnings(), np.errstate(invalid="ignore", divide="ignore"):
        warnings.simplefilter("ignore", scipy.stats.DegenerateDataWarning)
        res = scipy.stats.bootstrap(
            samples, statistic, n_resamples=n_resamples, method="BCa", rng=rng, **kwargs
        )
        lo, hi = res.confidence_interval
        if not (np.isfinite(lo) and np.isfinite(hi)):
            # n_resamples=0 with bootstrap_result reuses the resamples already drawn.
            res = scipy.stats.bootstrap(
                samples,
                statistic,
                n_resamples=0,
                method="percentile",
                rng=rng,
                bootstrap_result=res,
                **kwargs,
            )
            lo, hi = res.confidence_interval
    return Interval(estimate, float(lo), float(hi))


def log_t_interval(values: ArrayLike, confidence: float = 0.95) -> Interval:
    """Geometric mean of positive ``values`` with a Student-t interval on their logs.

    For ratios measured once per independent unit (one value per seed): the interval is over
    units, so it includes the seed-to-seed spread that each unit's own bootstrap CI leaves out.
    Fewer than two values give NaN bounds.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        logs = np.log(np.asarray(values, dtype=float))
    if logs.size == 0 or not np.all(np.isfinite(logs)):
        return Interval(math.nan, math.nan, math.nan)
    estimate = float(np.exp(logs.mean()))
    if logs.size < 2:
        return Interval(estimate, math.nan, math.nan)
    half = float(t_half_width(logs, confidence=confidence))
    return Interval(estimate, float(np.exp(logs.mean() - half)), float(np.exp(logs.mean() + half)))


def t_half_width(values: ArrayLike, axis: int = 0, confidence: float = 0.95) -> np.ndarray:
    """Half-width of the Student-t interval of the mean of ``values`` along ``axis``.

    NaN where there is only one value along ``axis`` (at least one is needed).
    """
    values = np.asarray(values, dtype=float)
    n = values.shape[axis]
    if n < 2:
        return np.full(values.mean(axis=axis).shape, np.nan)
    return (
        scipy.stats.t.ppf(0.5 + confidence / 2, n - 1)
        * values.std(axis=axis, ddof=1)
        / math.sqrt(n)
    )


def cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    """Cosine similarity of two tensors (flattened), computed in float64.

    A zero vector has no direction; its cosine with anything is defined as 0 (no
    alignment) rather than NaN, so an all-zero minibatch estimate still counts as a draw.
    """
    a64 = torch.as_tensor(a).detach().reshape(-1).to(torch.float64)
    b64 = torch.as_tensor(b).detach().reshape(-1).to(device=a64.device, dtype=torch.float64)
    if a64.shape != b64.shape:
        raise ValueError(f"shape mismatch: {tuple(a64.shape)} vs {tuple(b64.shape)}")
    denom = float(torch.linalg.vector_norm(a64)) * float(torch.linalg.vector_norm(b64))
    if denom == 0.0:
        return 0.0
    # Rounding can push |cos| a hair above 1.
    return float(np.clip(float(a64 @ b64) / denom, -1.0, 1.0))


def split_half_cosine(g1: torch.Tensor, g2: torch.Tensor) -> float:
    """Cosine between the reference gradients of two disjoint halves of the bank.

    With N/2 episodes per half and per-episode noise scale B (see :func:`noise_scale`),
    E cos(g1, g2) ~ 1 / (1 + 2B/N) in high dimension; the full-bank reference then has
    cos(g_ref, G) ~ sqrt(2c / (1 + c)) for split-half cosine c (the Spearman-Brown analogue).
    ``docs/measurement.md`` asks the report to flag c < 0.99 (bank too small).
    """
    return cosine(g1, g2)


def noise_scale(trace_sigma: float, grad_sq_norm: float) -> float:
    """Simple gradient noise scale B_simple = tr(Sigma) / |G|^2 (McCandlish et al. 2018).

    ``trace_sigma`` is the trace of the PER-EPISODE covariance (M * tr Cov of an M-episode
    minibatch mean), so B_simple is in episodes: the minibatch size at which noise and
    signal have equal squared norm. A non-positive ``grad_sq_norm`` (no resolvable signal)
    gives ``inf``.
    """
    if trace_sigma < 0.0:
        raise ValueError(f"trace_sigma must be >= 0, got {trace_sigma}")
    if grad_sq_norm <= 0.0:
        return math.inf
    return trace_sigma / grad_sq_norm


class ReferenceGroups(NamedTuple):
    """A reference's independent group means (G, P), each over the same number of episodes
    (or the two halves of a fixed bank), and their Gram matrix (G, G), float64."""

    means: torch.Tensor
    gram: np.ndarray

    @classmethod
    def of(cls, means: torch.Tensor) -> ReferenceGroups:
        means = means.detach().double()
        return cls(means.float(), _to_numpy(means @ means.T))

    def grad_sq_norm(
        self, confidence: float = 0.95, seed: int | None = 0, n_boot: int = DEFAULT_N_BOOT
    ) -> Interval:
        """|G|^2 as the mean of <m_i, m_j> over distinct groups (unbiased: they are
        independent), with a bootstrap over groups (NaN bounds with fewer than 4 groups)."""
        g = self.gram.shape[0]
        off = ~np.eye(g, dtype=bool)
        estimate = float(self.gram[off].mean())
        if g < 4:
            return Interval(estimate, math.nan, math.nan)
        boot = _pair_means(self.gram, np.random.default_rng(seed).integers(0, g, (n_boot, g)))
        alpha = (1 - confidence) / 2
        lo, hi = np.nanquantile(boot, [alpha, 1 - alpha])
        return Interval(estimate, float(lo), float(hi))


def _pair_means(gram: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Per resample (a row of group indices): the mean of gram over pairs of positions that
    hold distinct groups (a group drawn twice is not independent of itself); NaN if none."""
    sub = gram[idx[:, :, None], idx[:, None, :]]
    distinct = idx[:, :, None] != idx[:, None, :]
    count = distinct.sum((1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, (sub * distinct).sum((1, 2)) / count, np.nan)


def noise_corrected_alignment(
    dots: np.ndarray,
    gram: np.ndarray,
    confidence: float = 0.95,
    seed: int | None = 0,
    n_resamples: int = DEFAULT_N_BOOT,
) -> Interval:
    """E cos(g_M, G) without the shrinkage a noisy reference causes.

    ``dots[k, j]`` = <g_k / ||g_k||, m_j> for draw k and reference group j (independent of the
    draws), ``gram`` the groups' Gram matrix. Since E<u, m_j> = <E u, G> and, for distinct
    groups, E<m_i, m_j> = |G|^2, the estimate is mean_{k,j} dots / sqrt(mean_{i != j} gram):
    consistent, where the raw cosine to g_ref is shrunk by g_ref's own noise. The percentile
    interval resamples draws and groups together (only draws with fewer than 4 groups), a
    resample whose |G|^2 is not positive counting as a cosine of +-1; estimate and bounds are
    clipped to [-1, 1]. All NaN where the estimate of |G|^2 is not positive: G is below the
    reference's resolution.
    """
    k, g = dots.shape
    off = ~np.eye(g, dtype=bool)
    sq = float(gram[off].mean())
    if not sq > 0:
        return Interval(math.nan, math.nan, math.nan)
    estimate = float(dots.mean()) / math.sqrt(sq)
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, k, (n_resamples, k))
    per_draw = dots[draws]  # (n, k, G)
    if g >= 4:
        groups = rng.integers(0, g, (n_resamples, g))
        num = np.take_along_axis(per_draw, groups[:, None, :], axis=2).mean((1, 2))
        den = _pair_means(gram, groups)
    else:
        num, den = per_draw.mean((1, 2)), np.full(n_resamples, sq)
    with np.errstate(invalid="ignore", divide="ignore"):
        # a resample whose |G|^2 is not positive has a G too small to resolve: its cosine is
        # as large as a cosine can be, in the direction of its numerator
        boot = np.where(den > 0, num / np.sqrt(np.abs(den)), np.sign(num) * 2.0)
    alpha = (1 - confidence) / 2
    lo, hi = np.clip(np.nanquantile(boot, [alpha, 1 - alpha]), -1.0, 1.0)
    return Interval(float(np.clip(estimate, -1.0, 1.0)), float(lo), float(hi))


#: The k x P temporaries of :meth:`StreamingEstimates.add`, shared by every instance (one chunk
#: of draws at a time: megabytes).
_SCRATCH = Workspace()


class StreamingEstimates:
    """Streamed statistics of K independent minibatch gradient estimates against g_ref.

    Args:
        g_ref: reference gradient (P,), nonzero; from episodes DISJOINT from the draws, so
            its noise is independent of theirs (used by ``bias_rel_se``).
        batch_size: M, the number of episodes (or transitions) per minibatch estimate.
        ref_trace_sigma: trace of the per-episode covariance of the estimator that built
            g_ref; with ``ref_num_episodes`` (N) it gives the reference's own noise
            tr Cov(g_ref) = ref_trace_sigma / N. Both or neither must be given; neither
            treats g_ref as exact (ref noise 0), which understates ``bias_rel_se`` and
            overstates |G|^2 when the bank is small.
        ref_num_episodes: N, the number of episodes averaged into g_ref.
        ref_groups: the reference's independent group means (shared, not copied), for the
            noise-corrected alignment ``cos_true`` of :meth:`summary`.

    Draws arrive through :meth:`add` in chunks of any size; draws 2j and 2j+1 of the whole
    stream form the j-th independent pair, whatever the chunk boundaries.
    """

    def __init__(
        self,
        g_ref: torch.Tensor,
        batch_size: int,
        ref_trace_sigma: float | None = None,
        ref_num_episodes: int | None = None,
        ref_groups: ReferenceGroups | None = None,
    ) -> None:
        if g_ref.ndim != 1:
            raise ValueError(f"g_ref must be 1-D, got shape {tuple(g_ref.shape)}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if (ref_trace_sigma is None) != (ref_num_episodes is None):
            raise ValueError("give ref_trace_sigma and ref_num_episodes together, or neither")
        # Own float64 copy: the caller may reuse or mutate its buffer.
        self._g_ref = g_ref.detach().to(torch.float64).clone()
        self._g_ref32 = self._g_ref.float()
        self._ref_sq = float(self._g_ref @ self._g_ref)
        if not (math.isfinite(self._ref_sq) and self._ref_sq > 0.0):
            raise ValueError("g_ref must be finite and nonzero (relative metrics divide by it)")
        if ref_trace_sigma is None:
            self.ref_trace_cov = 0.0
        else:
            if ref_trace_sigma < 0.0 or ref_num_episodes < 1:
                raise ValueError("need ref_trace_sigma >= 0 and ref_num_episodes >= 1")
            self.ref_trace_cov = float(ref_trace_sigma) / int(ref_num_episodes)
        self.batch_size = int(batch_size)
        self.ref_groups = ref_groups
        self._draw_group_dots: list[np.ndarray] = []
        self._sum = torch.zeros_like(self._g_ref)
        self._n = 0
        self._draw_sq: list[np.ndarray] = []
        self._draw_ref_dot: list[np.ndarray] = []
        self._draw_err_sq: list[np.ndarray] = []
        self._pair_dot: list[np.ndarray] = []
        self._pair_diff_sq: list[np.ndarray] = []
        # Last draw of an odd-length stream, waiting for its pair partner in the next chunk.
        self._carry: torch.Tensor | None = None

    @property
    def dim(self) -> int:
        """P, the number of parameters."""
        return self._g_ref.shape[0]

    @property
    def g_ref(self) -> torch.Tensor:
        """The reference gradient (the instance's own float64 copy; do not modify)."""
        return self._g_ref

    @property
    def n_draws(self) -> int:
        """K, the number of draws added so far."""
        return self._n

    @property
    def n_pairs(self) -> int:
        """Number of complete independent pairs, floor(K / 2)."""
        return self._n // 2

    def add(self, draws: torch.Tensor) -> None:
        """Add a chunk of draws, shape (k, P) (or (P,) for a single draw), any float dtype."""
        x = draws.detach()
        if x.ndim == 1:
            x = x.unsqueeze(0)
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ValueError(f"draws must have shape (k, {self.dim}), got {tuple(draws.shape)}")
        if x.shape[0] == 0:
            return
        # Reductions run in the draws' own precision (float32 reductions over P are blocked, so
        # accurate to ~1e-6 relative, far below sampling error, and a float64 copy of every
        # draw cost 20x more); the running sum is accumulated in float64 chunk by chunk.
        if x.dtype not in (torch.float32, torch.float64):
            x = x.float()
        x = x.to(device=self._g_ref.device)
        g_ref = self._g_ref if x.dtype == torch.float64 else self._g_ref32
        sq = torch.linalg.vector_norm(x, dim=1).square().double()
        # NaN/inf anywhere in a draw reaches its squared norm, so this replaces a separate pass
        if not bool(torch.isfinite(sq).all()):
            raise ValueError("draws contain non-finite entries")
        self._draw_sq.append(_to_numpy(sq))
        # Every k x P temporary goes to one reused buffer: a fresh one per call is fresh memory
        # (page faults on every call while the gradient stream maps large blocks), which cost
        # 4x the arithmetic at P ~ 3e5.
        scratch = _SCRATCH.like("draws", tuple(x.shape), x)
        chunk_sum = torch.sum(x, dim=0, out=scratch[0])
        if chunk_sum.dtype != self._sum.dtype:  # widened in a buffer too: no fresh float64 P-vector
            chunk_sum = _SCRATCH.like("sum", tuple(chunk_sum.shape), self._sum).copy_(chunk_sum)
        self._sum += chunk_sum
        self._draw_ref_dot.append(_to_numpy((x @ g_ref).double()))
        # Computed directly, not as ||g||^2 - 2<g,g_ref> + ||g_ref||^2, which cancels
        # catastrophically when g is close to g_ref (large M).
        torch.sub(x, g_ref, out=scratch)
        self._draw_err_sq.append(
            _to_numpy(torch.linalg.vector_norm(scratch, dim=1).square().double())
        )
        if self.ref_groups is not None:
            # <g_k / ||g_k||, m_j> for every reference group j: the noise-corrected alignment.
            # A zero draw counts as 0, as in :func:`cosine`: the division is in float64, since a
            # floor of 1e-300 is 0 in float32, where 0 / 0 made the alignment NaN.
            groups = self.ref_groups.means.to(x.dtype)
            norms = sq.sqrt().clamp(min=1e-300)[:, None]
            self._draw_group_dots.append(_to_numpy((x @ groups.T).double() / norms))
        self._n += x.shape[0]

        rest = x
        if self._carry is not None:
            self._add_pairs(self._carry.to(x.dtype).unsqueeze(0), x[:1], scratch)
            self._carry = None
            rest = x[1:]
        n_pairs = rest.shape[0] // 2
        if n_pairs:
            self._add_pairs(rest[0 : 2 * n_pairs : 2], rest[1 : 2 * n_pairs : 2], scratch)
        if rest.shape[0] % 2:
            self._carry = rest[-1].clone()

    def _add_pairs(self, a: torch.Tensor, b: torch.Tensor, scratch: torch.Tensor) -> None:
        """Pairs (a_j, b_j), each (j, P); ``scratch`` holds at least j rows of P."""
        out = scratch[: a.shape[0]]
        self._pair_dot.append(_to_numpy(torch.mul(a, b, out=out).sum(dim=1).double()))
        # Direct difference for the same cancellation reason as ||g - g_ref||^2.
        self._pair_diff_sq.append(
            _to_numpy(torch.linalg.vector_norm(torch.sub(a, b, out=out), dim=1).square().double())
        )

    # --- per-draw / per-pair scalars (i.i.d. samples that the bootstrap resamples) ---

    @property
    def sq_norms(self) -> np.ndarray:
        """||g_k||^2 per draw, shape (K,)."""
        return _cat(self._draw_sq)

    @property
    def cos_ref_values(self) -> np.ndarray:
        """cos(g_k, g_ref) per draw, shape (K,); 0 for a zero draw (see :func:`cosine`)."""
        return _cos_from_dots(_cat(self._draw_ref_dot), self.sq_norms, self._ref_sq)

    @property
    def rel_error_values(self) -> np.ndarray:
        """||g_k - g_ref|| / ||g_ref|| per draw, shape (K,)."""
        return np.sqrt(_cat(self._draw_err_sq) / self._ref_sq)

    @property
    def pair_trace_values(self) -> np.ndarray:
        """||g_a - g_b||^2 / 2 per pair, shape (K // 2,); each is unbiased for tr Cov."""
        return _cat(self._pair_diff_sq) / 2.0

    @property
    def pair_dot_values(self) -> np.ndarray:
        """<g_a, g_b> per pair, shape (K // 2,); each is unbiased for ||E g||^2 (the two are
        independent), so their mean estimates the squared norm of the mean without the
        tr Cov / K that ||mean||^2 carries."""
        return _cat(self._pair_dot)

    @property
    def pair_cos_values(self) -> np.ndarray:
        """cos(g_a, g_b) per pair, shape (K // 2,); 0 when either member is zero."""
        sq, n_pairs = self.sq_norms, self.n_pairs
        return _cos_from_dots(
            _cat(self._pair_dot), sq[0 : 2 * n_pairs : 2], sq[1 : 2 * n_pairs : 2]
        )

    @property
    def mean(self) -> torch.Tensor:
        """The mean estimate (1/K) sum_k g_k, float64 (P,)."""
        if self._n == 0:
            raise ValueError("no draws added")
        return self._sum / self._n

    @property
    def trace_cov(self) -> float:
        """Unbiased sample estimate of tr Cov(g_M) from all K draws.

        Algebraically (sum_k ||g_k||^2 - K ||mean||^2) / (K - 1); evaluated shifted by
        g_ref, (sum_k ||g_k - g_ref||^2 - K ||mean - g_ref||^2) / (K - 1) (the sample
        variance is shift-invariant), because g_ref ~ E[g] makes both terms of the order of
        the noise instead of ||G||^2, so the subtraction does not cancel.
        """
        if self._n < 2:
            raise ValueError(f"tr Cov needs at least 2 draws, got {self._n}")
        d = self.mean - self._g_ref
        centred = float(np.sum(_cat(self._draw_err_sq))) - self._n * float(d @ d)
        # Rounding only: the exact value is a sum of squares.
        return max(centred, 0.0) / (self._n - 1)

    def summary(
        self,
        confidence: float = 0.95,
        n_boot: int = DEFAULT_N_BOOT,
        seed: int | None = 0,
    ) -> dict[str, float | int | bool]:
        """All metrics of ``docs/measurement.md`` for this (estimator, M), with bootstrap CIs.

        Keys (``*_lo`` / ``*_hi``: ``confidence`` bootstrap CI, see :func:`bootstrap_ci`):

        - ``n_draws`` (K), ``n_pairs``, ``batch_size`` (M), ``confidence``.
        - ``trace_cov``: tr Cov(g_M), the all-draws sample form (:attr:`trace_cov`).
          ``trace_cov_pair``: the pair form mean_j ||g_a - g_b||^2 / 2, also unbiased, with
          about twice the variance; it agrees with ``trace_cov`` within sampling error.
          The CI is the bootstrap over PAIRS of the pair form: the sample form's
          ||mean||^2 needs cross products of all draws, which are not stored. (So
          ``trace_cov`` can, rarely, sit just outside its own interval.)
        - ``per_episode_variance`` = M * trace_cov = tr Sigma (CI scaled by M); valid when
          a minibatch estimate is the mean of M i.i.d. units.
        - ``cos_ref_mean``: mean_k cos(g_k, g_ref). ``rel_error``: mean_k ||g_k - g_ref||
          / ||g_ref||. ``pairwise_cos``: mean_j cos(g_a, g_b) (Ilyas et al. 2020).
        - ``bias_cos`` = cos(mean, g_ref); ``bias_rel`` = ||mean - g_ref|| / ||g_ref||.
        - ``bias_rel_se`` = sqrt(trace_cov / K + ref_trace_cov) / ||g_ref||: the RMS of
          ``bias_rel`` when there is NO bias. With g_ref independent of the draws,
          E||mean - g_ref||^2 = ||bias||^2 + tr Cov(g_M) / K + tr Cov(g_ref) exactly, so
          bias_rel ~ bias_rel_se (high dimension: ratio ~ 1; P = 1: |z|) for an unbiased
          estimator, and bias_rel >> bias_rel_se flags a bias.
        - ``bias_rel_excess`` = sqrt(max(||mean - g_ref||^2 - (trace_cov/K + ref_trace_cov),
          0)) / ||g_ref||: the noise-corrected estimate of ||bias|| / ||g_ref||.
        - ``ref_trace_cov``: tr Cov(g_ref) = ref_trace_sigma / ref_num_episodes (0 if not
          given). ``ref_sq_norm`` = ||g_ref||^2.
        - ``grad_sq_norm``: |G|^2 estimated as ||g_ref||^2 - ref_trace_cov (unbiased:
          E||g_ref||^2 = |G|^2 + tr Cov(g_ref)), floored at ref_trace_cov, the squared
          norm of the reference's own noise and so the smallest signal the bank resolves;
          ``grad_sq_norm_floored`` says the floor was hit (||g_ref||^2 < 2 ref_trace_cov),
          in which case ``noise_scale`` is only a lower bound at the bank's resolution.
        - ``noise_scale``: B_simple = per_episode_variance / grad_sq_norm, in episodes.
        - ``cos_ref_predicted`` = grad_sq_norm / (sqrt(grad_sq_norm + trace_cov) ||g_ref||):
          the high-dimensional prediction of E cos(g_M, g_ref) for an unbiased estimator,
          = 1 / sqrt(1 + B_simple / M) when g_ref is exact; compare with ``cos_ref_mean``.
        """
        k = self._n
        if k < 2:
            raise ValueError(f"summary needs at least 2 draws, got {k}")
        m = self.batch_size
        ci = dict(confidence=confidence, seed=seed, n_resamples=n_boot)

        trace_cov = self.trace_cov
        pair_ci = bootstrap_ci(self.pair_trace_values, **ci)
        cos_ci = bootstrap_ci(self.cos_ref_values, **ci)
        rel_ci = bootstrap_ci(self.rel_error_values, **ci)
        pcos_ci = bootstrap_ci(self.pair_cos_values, **ci)

        mean = self.mean
        d = mean - self._g_ref
        bias_sq = float(d @ d)
        ref_norm = math.sqrt(self._ref_sq)
        noise_sq = trace_cov / k + self.ref_trace_cov

        raw_grad_sq = self._ref_sq - self.ref_trace_cov
        floored = raw_grad_sq < self.ref_trace_cov
        grad_sq = self.ref_trace_cov if floored else raw_grad_sq

        if self.ref_groups is not None:
            dots = np.concatenate(self._draw_group_dots)
            true = noise_corrected_alignment(dots, self.ref_groups.gram, **ci)
        else:
            true = Interval(math.nan, math.nan, math.nan)
        return {
            "cos_true_mean": true.estimate,
            "cos_true_lo": true.lo,
            "cos_true_hi": true.hi,
            "n_draws": k,
            "n_pairs": self.n_pairs,
            "batch_size": m,
            "confidence": confidence,
            "trace_cov": trace_cov,
            "trace_cov_pair": pair_ci.estimate,
            "trace_cov_lo": pair_ci.lo,
            "trace_cov_hi": pair_ci.hi,
            "per_episode_variance": m * trace_cov,
            "per_episode_variance_lo": m * pair_ci.lo,
            "per_episode_variance_hi": m * pair_ci.hi,
            "cos_ref_mean": cos_ci.estimate,
            "cos_ref_lo": cos_ci.lo,
            "cos_ref_hi": cos_ci.hi,
            "rel_error": rel_ci.estimate,
            "rel_error_lo": rel_ci.lo,
            "rel_error_hi": rel_ci.hi,
            "pairwise_cos": pcos_ci.estimate,
            "pairwise_cos_lo": pcos_ci.lo,
            "pairwise_cos_hi": pcos_ci.hi,
            "bias_cos": cosine(mean, self._g_ref),
            "bias_rel": math.sqrt(bias_sq) / ref_norm,
            "bias_rel_se": math.sqrt(noise_sq) / ref_norm,
            "bias_rel_excess": math.sqrt(max(bias_sq - noise_sq, 0.0)) / ref_norm,
            "ref_trace_cov": self.ref_trace_cov,
            "ref_sq_norm": self._ref_sq,
            "grad_sq_norm": grad_sq,
            "grad_sq_norm_floored": floored,
            "noise_scale": noise_scale(m * trace_cov, grad_sq),
            "cos_ref_predicted": grad_sq / (math.sqrt(grad_sq + trace_cov) * ref_norm),
        }


def paired_difference(
    a: StreamingEstimates,
    b: StreamingEstimates,
    metric: str,
    confidence: float = 0.95,
    seed: int | None = 0,
    n_boot: int = DEFAULT_N_BOOT,
    noise: tuple[StreamingEstimates, StreamingEstimates] | None = None,
) -> dict[str, float | int]:
    """Difference a - b of ``metric`` between two estimators streamed on the SAME episodes.

    ``metric`` is ``"trace_cov"``, ``"pairwise_cos"`` (per-pair scalars) or ``"cos_ref"``,
    ``"rel_error"`` (per-draw scalars). a and b must have been fed the draws in the same
    order (checked only through K and M), so that draw k of a and of b share episodes; their
    scalars are resampled jointly: the statistic is a difference of means, which equals the
    mean of the per-unit differences, so the joint resample is the bootstrap of those
    differences. Shared noise cancels in them, which makes this CI far narrower than one
    from independent resampling. The point estimate is the difference of the means of the
    same per-unit values (for ``trace_cov`` the pair forms, not the all-draws forms of
    :meth:`StreamingEstimates.summary`), so that it lies inside its own interval.

    ``noise`` (``trace_cov`` only): as in :func:`paired_ratio`, the split-rollout noise of a
    and b subtracted pair by pair. Returns ``{"mean", "lo", "hi", "n"}`` (n: number of
    resampled units).
    """
    va, vb, est_a, est_b = _paired_values(a, b, metric)
    if noise is not None:
        va, vb, est_a, est_b = _noise_removed(va, vb, est_a, est_b, a, metric, noise)
    interval = bootstrap_ci(va - vb, confidence=confidence, seed=seed, n_resamples=n_boot)
    return {"mean": est_a - est_b, "lo": interval.lo, "hi": interval.hi, "n": va.shape[0]}


def paired_ratio(
    a: StreamingEstimates,
    b: StreamingEstimates,
    metric: str = "trace_cov",
    confidence: float = 0.95,
    seed: int | None = 0,
    n_boot: int = DEFAULT_N_BOOT,
    noise: tuple[StreamingEstimates, StreamingEstimates] | None = None,
) -> dict[str, float | int]:
    """Ratio a / b of ``metric`` (default the variance ratio tr Cov_a / tr Cov_b), paired.

    Same metrics and pairing as :func:`paired_difference`; the statistic is
    mean(a units) / mean(b units) on jointly resampled units (BCa handles the ratio's
    skew) when every plain resample keeps both means positive, else
    :func:`positive_ratio_interval` of those resamples. ``noise`` (``trace_cov`` only):
    estimates on the same draws whose per-pair tr Cov values are subtracted from a's and b's
    first, the split-rollout pair form that removes the oracle values' Monte-Carlo noise.
    Returns ``{"mean", "lo", "hi", "n"}``.
    """
    va, vb, est_a, est_b = _paired_values(a, b, metric)
    if noise is not None:
        va, vb, est_a, est_b = _noise_removed(va, vb, est_a, est_b, a, metric, noise)
        if not (est_a > 0.0 and est_b > 0.0):  # the noise swamps a variance: no ratio to give
            return {"mean": math.nan, "lo": math.nan, "hi": math.nan, "n": va.shape[0]}
    mean = positive_ratio(est_a, est_b)
    # the plain resamples' means: BCa only where no resample takes a side to <= 0, where the
    # ratio of means is no longer a ratio of two positive quantities
    rng = np.random.default_rng(seed)
    units = rng.integers(0, va.shape[0], size=(n_boot, va.shape[0]))
    num_b, den_b = va[units].mean(1), vb[units].mean(1)
    if np.all(num_b > 0.0) and np.all(den_b > 0.0):
        interval = bootstrap_ci(
            np.stack([va, vb]),
            ratio_of_means,
            confidence=confidence,
            seed=seed,
            n_resamples=n_boot,
        )
        lo, hi = interval.lo, interval.hi
    else:
        lo, hi = positive_ratio_interval(num_b, den_b, confidence)
    return {"mean": mean, "lo": lo, "hi": hi, "n": va.shape[0]}


def squared_mean_norm(sink: StreamingEstimates) -> tuple[float, float]:
    """(estimate, standard error) of ||E g||^2 from independent pairs: mean and SE of
    <g_a, g_b>. Applied to the draws of g_learned - g_exact on the same episodes it is
    ||bias||^2 of the learned estimator, without a reference gradient."""
    dots = sink.pair_dot_values
    if dots.shape[0] < 2:
        raise ValueError(f"||E g||^2 needs at least 2 pairs, got {dots.shape[0]}")
    return float(np.mean(dots)), float(np.std(dots, ddof=1) / math.sqrt(dots.shape[0]))


def positive_ratio(num: float, den: float) -> float:
    """num / den for estimates of two quantities that are >= 0; NaN where either estimate is
    <= 0 (an unbiased estimate of a small variance or MSE can be, and then no ratio is
    estimated)."""
    return float(num / den) if num > 0.0 and den > 0.0 else math.nan


def positive_ratio_interval(
    num_b: np.ndarray, den_b: np.ndarray, confidence: float = 0.95
) -> tuple[float, float]:
    """Percentile interval of num / den from bootstrap resamples of both means, for two
    quantities that are >= 0: a resample whose denominator is <= 0 counts as a ratio of
    +inf, one whose numerator is <= 0 as 0, one with both <= 0 is left out. So the interval
    lies in [0, inf]: ``hi`` is inf where the denominator cannot be told from 0 (the
    resamples' ratio of means would otherwise jump between large negative and positive
    values, and a percentile interval of them means nothing). NaN, NaN when no resample is
    left."""
    num_b, den_b = np.asarray(num_b, float), np.asarray(den_b, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratios = np.where(
            den_b > 0.0,
            np.where(num_b > 0.0, num_b / den_b, 0.0),
            np.where(num_b > 0.0, np.inf, np.nan),
        )
    ratios = ratios[~np.isnan(ratios)]
    if ratios.size == 0:
        return math.nan, math.nan
    alpha = (1.0 - confidence) / 2.0
    # "lower"/"higher" pick resampled values, so an interval never interpolates into inf
    lo = np.quantile(ratios, alpha, method="lower")
    hi = np.quantile(ratios, 1.0 - alpha, method="higher")
    return float(lo), float(hi)


def hierarchical_ratio(
    num: np.ndarray,
    den: np.ndarray,
    confidence: float = 0.95,
    seed: int | None = 0,
    n_boot: int = DEFAULT_N_BOOT,
) -> dict[str, float | int]:
    """Ratio of means sum num / sum den over K critic fits and n shared units, (K, n) each.

    Unit i of every fit comes from the same episodes (one bank, K fits). The percentile
    interval resamples the fits with replacement and, independently, the units (the same
    units for every fit, so that what the episodes share stays paired): it covers the spread
    between fits as well as the episodes' noise. With K = 1 it is the percentile bootstrap
    of the paired ratio. Both sides are estimates of quantities that are >= 0 (variances,
    MSEs), so the interval is :func:`positive_ratio_interval`'s and the point is NaN where a
    side's estimate is <= 0. Returns ``{"mean", "lo", "hi", "n", "fits"}``.
    """
    num, den = np.atleast_2d(np.asarray(num, float)), np.atleast_2d(np.asarray(den, float))
    if num.shape != den.shape or num.shape[1] < 2:
        raise ValueError(f"need (K, n >= 2) arrays of one shape, got {num.shape}, {den.shape}")
    k, n = num.shape
    mean = positive_ratio(num.mean(), den.mean())
    rng = np.random.default_rng(seed)
    fits = rng.integers(0, k, size=(n_boot, k))
    units = rng.integers(0, n, size=(n_boot, n))
    # per resample: the mean over its units for every fit (n_boot, K), then over its fits
    num_b, den_b = num[:, units].mean(2).T, den[:, units].mean(2).T
    rows = np.arange(n_boot)[:, None]
    lo, hi = positive_ratio_interval(
        num_b[rows, fits].mean(1), den_b[rows, fits].mean(1), confidence
    )
    return {"mean": mean, "lo": float(lo), "hi": float(hi), "n": n, "fits": k}


def _noise_removed(va, vb, est_a, est_b, a: StreamingEstimates, metric: str, noise):
    """Per-pair tr Cov values and estimates of a and b less those of their noise weightings."""
    if metric != "trace_cov":
        raise ValueError(f"noise correction is for trace_cov, not {metric!r}")
    na, nb, est_na, est_nb = _paired_values(noise[0], noise[1], metric)
    if na.shape != va.shape or noise[0].batch_size != a.batch_size:
        raise ValueError("the noise estimates must be on the same draws")
    return va - na, vb - nb, est_a - est_na, est_b - est_nb


def ratio_of_means(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
    """mean(x) / mean(y) along ``axis``: a :func:`bootstrap_ci` statistic for paired units."""
    return np.mean(x, axis=axis) / np.mean(y, axis=axis)


def _paired_values(
    a: StreamingEstimates, b: StreamingEstimates, metric: str
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Per-unit scalars of ``metric`` for a and b, and their point estimates."""
    if metric not in _METRIC_VALUES:
        raise ValueError(f"metric must be one of {sorted(_METRIC_VALUES)}, got {metric!r}")
    if a.n_draws != b.n_draws or a.batch_size != b.batch_size:
        raise ValueError(
            "paired comparison needs the same draws: got "
            f"K={a.n_draws}, M={a.batch_size} vs K={b.n_draws}, M={b.batch_size}"
        )
    if a.n_draws < 2:
        raise ValueError("paired comparison needs at least 2 draws")
    if metric in ("cos_ref", "rel_error") and not torch.equal(a.g_ref, b.g_ref):
        raise ValueError(f"{metric} compares against g_ref: a and b must share it")
    va, vb = getattr(a, _METRIC_VALUES[metric]), getattr(b, _METRIC_VALUES[metric])
    # The point estimates come from the same per-unit values the bootstrap resamples (for
    # trace_cov the pairs, not the all-draws form of summary()): an interval must be about
    # its own estimate, or the estimate can fall outside it.
    return va, vb, float(np.mean(va)), float(np.mean(vb))


def _cos_from_dots(
    dots: np.ndarray, sq_a: np.ndarray | float, sq_b: np.ndarray | float
) -> np.ndarray:
    """Elementwise cosines from dot products and squared norms, with :func:`cosine`'s
    conventions (0 for a zero vector, clipped to [-1, 1] against rounding)."""
    denom = np.sqrt(sq_a * sq_b)
    nonzero = denom > 0.0
    return np.clip(np.where(nonzero, dots / np.where(nonzero, denom, 1.0), 0.0), -1.0, 1.0)


def _to_numpy(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy()


def _cat(chunks: list[np.ndarray]) -> np.ndarray:
    return np.concatenate(chunks) if chunks else np.zeros(0)
