"""The measurement: for frozen checkpoints, every estimator's minibatch gradients against a
reference, the variance decomposition and the verdict.

Per checkpoint:
1. critics: V(h), V(h, s), V(s) fitted afresh on the same on-policy data with the same budget
   (default), or the run's own critic and shadow critic;
2. a reference bank (``ref_episodes``, disjoint from everything else) gives g_ref, the mean of an
   unbiased estimator (``ref_estimator``), and its split-half cosine;
3. a measurement bank (``draws`` x the largest minibatch), sampled with exact beliefs, gets
   oracle values (Monte-Carlo continuations from set states) and critic values;
4. one pass of the batched gradient engine streams per-unit gradients of every estimator into
   minibatch draws for every M and into streaming statistics (no N x P matrix is stored).
Before them, a plan (:class:`gradvar.measure.plan.Planner`) states the work and time of each
stage, named as the stage times that every measurement records; the oracle's rollouts stop at
its horizon (``oracle_horizon``).
The unit is the episode (the i.i.d. unit) or, with ``unit="transitions"``, single transitions
(the paper's formula; g_ref is then the per-transition mean): i.i.d. draws of the policy's
transitions, one from each of ``draws`` x the largest M episodes (:func:`transition_bank`), so
that the draws are independent and every interval over them holds.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pandas as pd
import torch

import agents
from agents import LoadedAgent
from agents.critics import Critic
from agents.device import resolve_device
from agents.io import (
    atomic_write_parquet,
    atomic_write_text,
    machine,
    package_version,
    source_commit,
)
from agents.rollout import EpisodeBatch
from gradvar.choices import CHECKPOINT_WORDS, split_list
from gradvar.measure.config import MeasureConfig, MeasureError
from gradvar.measure.critic_fit import fit_critic_sets
from gradvar.measure.estimators import (
    AUXILIARY,
    CRITIC_KIND,
    NOISE_OF,
    REFIT,
    UNBIASED,
    WeightInputs,
    fit_of,
    needed_critics,
    needs_oracle,
    weights,
    with_fit,
)
from gradvar.measure.gradients import (
    large_blocks_mapped,
    mean_gradient,
    minibatch_estimates,
    per_episode_gradients,
)
from gradvar.measure.oracle import OracleValues, oracle_values
from gradvar.measure.plan import Log, Planner, planned_rollout_steps
from gradvar.measure.reference import ReferenceBudget, stream_reference
from gradvar.measure.stats import (
    ReferenceGroups,
    StreamingEstimates,
    bootstrap_ci,
    paired_difference,
    ratio_of_means,
    squared_mean_norm,
)
from gradvar.measure.verdict import verdict


def _critic_values(critics: dict[str, Critic], batch: EpisodeBatch) -> dict[str, torch.Tensor]:
    with torch.no_grad():
        return {k: c(batch).double() for k, c in critics.items()}


def _run_critics(loaded: LoadedAgent, kinds: tuple[str, ...]) -> dict[str, Critic]:
    found = {}
    for kind in kinds:
        hit = loaded.agent.critic_of_kind(kind)
        if hit is None:
            raise MeasureError(
                f"the run ({loaded.config.agent}) has no critic of kind {kind!r}; train with "
                "--shadow-critic, drop the estimators that need it, or use critics=fitted"
            )
        which, crit = hit
        shared = crit.history is None and "h" in kind
        found[kind] = _SharedFeatures(loaded.agent, which) if shared else crit
    return found


class _SharedFeatures(torch.nn.Module):
    """A run critic that reads the actor's shared encoder, callable on a batch alone."""

    def __init__(self, agent, which: str):
        super().__init__()
        self.agent, self.which = agent, which

    def forward(self, batch: EpisodeBatch) -> torch.Tensor:
        return self.agent.values(batch, self.which)


#: Tags the transition bank's keep-and-step stream apart from every env's and policy's seed.
_KEEP_STREAM = 0x6B656570


def transition_bank(
    loaded: LoadedAgent, n: int, pool_size: int, seed: int, belief: bool
) -> tuple[EpisodeBatch, np.ndarray]:
    """``n`` episodes and one step of each: i.i.d. draws of the policy's transitions.

    A transition drawn uniformly from all the transitions the policy makes comes from an episode
    of length L with probability proportional to L. So episodes of a pool are kept with
    probability L / (the pool's longest) and one step of each kept one is drawn uniformly: the
    kept steps are i.i.d. from that distribution, and no two share an episode, so minibatches
    of M of them are independent, like episode minibatches (transitions of one episode are
    correlated: drawn several per episode, the draws would share episodes and every interval
    over draws would be too narrow). A pool with too few kept episodes is replaced by a larger
    one with the next seed.
    """
    # its own stream: seeded like the pools' envs (default_rng(seed)), the uniform that keeps
    # an episode would be the one that drew its start state, and keeping would depend on it
    rng = np.random.default_rng(np.random.SeedSequence([seed, _KEEP_STREAM]))
    for attempt in range(20):
        pool = loaded.sample(pool_size, seed=seed + attempt, belief=belief)
        lengths = pool.lengths.cpu().numpy()
        kept = np.flatnonzero(rng.random(len(lengths)) * lengths.max() < lengths)
        if len(kept) >= n:
            kept = kept[:n]
            steps = np.minimum((rng.random(n) * lengths[kept]).astype(np.int64), lengths[kept] - 1)
            return pool.select(torch.from_numpy(kept)), steps
        pool_size = int(math.ceil(1.5 * pool_size * n / max(len(kept), 1)))
    raise MeasureError(f"could not draw {n} transitions from pools of up to {pool_size} episodes")


def _transition_stream(
    agent, bank: EpisodeBatch, w: torch.Tensor, steps: np.ndarray, block: int = 256
) -> Iterator[torch.Tensor]:
    """Per-transition gradients (E, b, P): step ``steps[i]`` of episode i, in bank order."""
    for start in range(0, len(steps), block):
        ep = torch.arange(start, min(start + block, len(steps)))
        t = torch.from_numpy(steps[start : start + block])
        sub = bank.select(ep)
        one_hot = torch.zeros(w.shape[0], len(ep), sub.horizon, device=w.device)
        one_hot[:, torch.arange(len(ep)), t] = w[:, ep, t]
        yield from per_episode_gradients(agent, sub, one_hot)


def _strip_states(batch: EpisodeBatch) -> EpisodeBatch:
    """The bank without states and beliefs (the score function needs neither)."""
    states = torch.zeros(batch.states.shape[:2], device=batch.states.device)
    return replace(batch, states=states, beliefs=None)


class Streams(NamedTuple):
    """The seeds of one checkpoint's measurement, one per random stream."""

    fit: int
    """Initialisation and fitting data of the fitted critics."""
    reference: int
    """The reference bank."""
    bank: int
    """The measurement bank."""
    rollouts: int
    """The oracle's Monte-Carlo rollouts."""


def measurement_streams(seed: int, loaded: LoadedAgent) -> Streams:
    """The streams of a measurement with ``seed`` of the checkpoint ``loaded``.

    They derive from the measurement seed, the run's own seed and the checkpoint's env steps,
    so that two runs measured at the same step count (every Cleaner run, whose episodes all
    last 200 steps) are independent replicates: no shared banks, critic initialisations or
    fitting data, and intervals over seeds hold. One checkpoint measured twice with one seed
    gets the same streams.
    """
    entropy = [int(seed), int(loaded.config.seed), int(loaded.env_steps)]
    return Streams(*(int(s) for s in np.random.SeedSequence(entropy).generate_state(4)))


@dataclass
class Reference:
    """The reference gradient g_ref of one checkpoint and how well it resolves G."""

    g_ref: torch.Tensor
    """(P,) float64; per transition in the transition unit."""
    episodes: int
    seconds: float
    split_half_cos: float
    resolved: bool
    episodes_to_resolve: int | None
    streamed: bool
    """Whether it was streamed to its target (else a fixed bank)."""
    steps: int
    """Env steps of its episodes."""
    longest: int
    """Its longest episode, in steps (the transition bank's pool is sized by it)."""
    return_mean: float
    """Mean undiscounted return of its episodes: the policy's, from i.i.d. episodes."""
    half_sizes: tuple[int, int]
    """Episodes in each of its split halves."""
    half_gap_sq: float
    """||half1 - half2||^2 of its per-episode split-half means (its noise, transition unit)."""
    groups: ReferenceGroups
    """Its independent group means (the halves of a fixed bank), for the noise-corrected
    alignment."""
    stopped_by: str
    """What ended it: ``target``, ``episodes``, ``seconds`` (streamed) or ``fixed``."""

    def record(self) -> dict[str, Any]:
        sq = self.groups.grad_sq_norm()
        return {
            "groups": int(self.groups.gram.shape[0]),
            "grad_sq_norm": sq.estimate,
            "grad_sq_norm_lo": sq.lo,
            "grad_sq_norm_hi": sq.hi,
            "episodes": self.episodes,
            "seconds": self.seconds,
            "split_half_cos": self.split_half_cos,
            "resolved": bool(self.resolved),
            "episodes_to_resolve": self.episodes_to_resolve,
            "streamed": self.streamed,
            "stopped_by": self.stopped_by,
        }


@dataclass
class Bank:
    """The measurement bank, its oracle values and, in the transition unit, the drawn steps."""

    episodes: EpisodeBatch
    oracle: OracleValues | None
    steps_drawn: np.ndarray | None


def measured_names(mc: MeasureConfig) -> tuple[str, ...]:
    """Every weighting a measurement streams: the estimators asked for, the decomposition's
    auxiliary weightings, the oracle noise (R >= 2), the critic errors and every refit's."""
    names = tuple(mc.estimators)
    if needs_oracle(names):
        names += ("diff-oracle", "state-sampling")
        if mc.oracle_rollouts >= 2:  # one rollout has no error estimate
            names += ("state-sampling-noise",)
        if mc.noise_correction:  # (validated: R >= 2)
            # the split-rollout noise of each oracle estimator (its tr Cov is subtracted)
            names += tuple(NOISE_OF[e] for e in mc.estimators if e in NOISE_OF)
            if all(e in mc.estimators for e in NOISE_OF):
                names += ("diff-oracle-noise",)
    if "hopg-oracle" in mc.estimators or "shpg-oracle" in mc.estimators:
        names += tuple(f"{e}-critic-error" for e in ("hopg", "shpg") if e in mc.estimators)
    if mc.critics == "fitted":
        names += tuple(with_fit(e, k) for k in range(2, mc.refits + 1) for e in REFIT if e in names)
    return names


def _reference(
    loaded: LoadedAgent,
    mc: MeasureConfig,
    critics: dict[str, Critic],
    streams: Streams,
    plan: Planner,
) -> Reference:
    """g_ref on its own episodes: a fixed bank, or streamed until it resolves G (``plan``
    reports the progress)."""
    cfg = loaded.config
    q_est = mc.q_estimator or cfg.q_estimator
    form = mc.forms[0]  # every form's estimators have the same mean G
    ref_critics = {k: critics[k] for k in needed_critics((mc.ref_estimator,))}

    def weigh(chunk: EpisodeBatch, oracle: OracleValues | None = None) -> torch.Tensor:
        values = _critic_values(ref_critics, chunk)  # only the critics its weights read
        inputs = WeightInputs(chunk, cfg.gamma, values, oracle, q_est, cfg.td_n, cfg.td_lambda)
        return weights((mc.ref_estimator,), inputs, form)

    if mc.streams_reference:
        return _streamed_reference(loaded, mc, weigh, streams, plan)
    return _fixed_reference(loaded, mc, weigh, streams, plan)


def _streamed_reference(
    loaded: LoadedAgent,
    mc: MeasureConfig,
    weigh: Callable[[EpisodeBatch], torch.Tensor],
    streams: Streams,
    plan: Planner,
) -> Reference:
    """g_ref streamed in groups of episodes until its split-half cosine reaches
    ``mc.ref_target`` or its budget is spent."""
    started = time.perf_counter()
    ref_n = mc.ref_episodes or 100 * mc.max_batch
    budget = ReferenceBudget(
        target=mc.ref_target,
        max_episodes=mc.ref_max_episodes,
        max_seconds=mc.ref_max_seconds,
        min_episodes=min(ref_n, mc.ref_max_episodes),
    )
    planned = plan.stages["reference"].episodes
    progress = plan.progress("reference", planned, "episodes", upto=True)
    streamed = stream_reference(loaded, weigh, budget, streams.reference, progress=progress)
    half1, half2 = streamed.halves
    n1 = int(streamed.group_episodes[: len(streamed.group_episodes) // 2].sum())
    # per transition: each group's gradient sum over its own steps, g_ref over all steps
    per = streamed.group_steps if mc.unit == "transitions" else streamed.group_episodes
    units = streamed.steps if mc.unit == "transitions" else streamed.episodes
    return Reference(
        g_ref=streamed.group_sums.sum(0) / units,
        episodes=streamed.episodes,
        seconds=time.perf_counter() - started,
        split_half_cos=streamed.split_half_cos,
        resolved=streamed.resolved,
        episodes_to_resolve=streamed.episodes_to_resolve(mc.ref_target),
        streamed=True,
        steps=streamed.steps,
        longest=streamed.longest,
        return_mean=streamed.returns_sum / streamed.episodes,
        half_sizes=(n1, streamed.episodes - n1),
        half_gap_sq=float((half1 - half2) @ (half1 - half2)),
        groups=ReferenceGroups.of(streamed.group_sums / torch.from_numpy(per)[:, None]),
        stopped_by="target"
        if streamed.resolved
        else "episodes"
        if streamed.episodes >= budget.max_episodes
        else "seconds",
    )


def _fixed_reference(
    loaded: LoadedAgent,
    mc: MeasureConfig,
    weigh: Callable[[EpisodeBatch, OracleValues | None], torch.Tensor],
    streams: Streams,
    plan: Planner,
) -> Reference:
    """g_ref of a bank of exactly ``mc.ref_episodes`` episodes (with oracle values where its
    estimator needs them), its halves the two groups."""
    started = time.perf_counter()
    ref_n = mc.ref_episodes or 100 * mc.max_batch
    oracle_ref = needs_oracle((mc.ref_estimator,))
    ref_bank = loaded.sample(ref_n, seed=streams.reference, belief=oracle_ref)
    ref_oracle = (
        _oracle(loaded, mc, ref_bank, streams.rollouts + 1, plan, "reference")
        if oracle_ref
        else None
    )
    ref = mean_gradient(loaded.agent, _strip_states(ref_bank), weigh(ref_bank, ref_oracle))
    # the reference, like all the statistics, is kept on CPU in float64
    g_ref = ref.mean[0].double().cpu()
    halves = torch.stack([ref.half1[0], ref.half2[0]]).double().cpu()
    if mc.unit == "transitions":
        # the per-transition mean; the halves' sums over their own steps likewise
        g_ref = g_ref * ref_n / ref_bank.num_steps
        n1 = ref_n // 2
        steps = ref_bank.lengths.double().cpu()
        halves = halves * torch.tensor([n1, ref_n - n1]).double()[:, None]
        halves = halves / torch.stack([steps[:n1].sum(), steps[n1:].sum()])[:, None]
    d = (ref.half1[0] - ref.half2[0]).double()
    split_half = ref.split_half_cosines()[0]
    return Reference(
        g_ref=g_ref,
        episodes=ref_n,
        seconds=time.perf_counter() - started,
        split_half_cos=split_half,
        resolved=split_half >= 0.99,
        episodes_to_resolve=None,
        streamed=False,
        steps=ref_bank.num_steps,
        longest=int(ref_bank.lengths.max()),
        return_mean=float(ref_bank.returns().mean()),
        half_sizes=(ref_n // 2, ref_n - ref_n // 2),
        half_gap_sq=float(d @ d),
        groups=ReferenceGroups.of(halves),
        stopped_by="fixed",
    )


def _oracle(
    loaded: LoadedAgent,
    mc: MeasureConfig,
    batch: EpisodeBatch,
    seed: int,
    plan: Planner,
    stage: str,
) -> OracleValues:
    """Oracle values on ``batch`` with the plan's horizon, their progress reported in
    ``stage``."""
    horizon = plan.horizon.horizon
    total = planned_rollout_steps(batch, mc.oracle_rollouts, horizon)
    progress = plan.progress(stage, total, "oracle rollout steps")
    return oracle_values(
        loaded, batch, mc.oracle_rollouts, seed, horizon=horizon, progress=progress
    )


def _bank(
    loaded: LoadedAgent,
    mc: MeasureConfig,
    names: tuple[str, ...],
    ref: Reference,
    streams: Streams,
    plan: Planner,
) -> Bank:
    """The measurement bank of draws x max M units, with oracle values where needed."""
    bank_n = mc.draws * mc.max_batch
    belief = needs_oracle(names)
    steps_drawn = None
    if mc.unit == "episodes":
        episodes = loaded.sample(bank_n, seed=streams.bank, belief=belief)
    else:  # a pool big enough that about 1.2 bank_n episodes are kept (see transition_bank)
        pool = int(math.ceil(1.2 * bank_n * ref.longest * ref.episodes / max(ref.steps, 1))) + 8
        episodes, steps_drawn = transition_bank(loaded, bank_n, pool, streams.bank, belief)
    oracle = (
        _oracle(loaded, mc, episodes, streams.rollouts, plan, "bank and oracle") if belief else None
    )
    return Bank(episodes, oracle, steps_drawn)


def _ref_noise(mc: MeasureConfig, ref: Reference, sink: StreamingEstimates | None) -> float:
    """tr Cov(g_ref), the reference's own noise."""
    if mc.unit == "episodes":
        # its estimator's per-episode variance on the measurement bank, over ref_n
        return sink.trace_cov / ref.episodes
    # g_ref = sum of ref_n episode gradients / the bank's steps, so tr Cov(g_ref) =
    # ref_n tr Sigma_episode / steps^2; per-transition variances would miss the correlation
    # within episodes. tr Sigma_episode from the half means: E||h1 - h2||^2 = tr Sigma
    # (1/n1 + 1/n2)
    n1, n2 = ref.half_sizes
    tr_sigma = ref.half_gap_sq / (1 / n1 + 1 / n2)
    return ref.episodes * tr_sigma / ref.steps**2


def _counted(
    stream: Iterator[torch.Tensor], progress: Callable[[float], None]
) -> Iterator[torch.Tensor]:
    """``stream``'s (E, b, P) blocks, ``progress`` called with the units done after each."""
    done = 0
    for block in stream:
        yield block
        done += block.shape[1]
        progress(done)


@dataclass
class GradientPass:
    """What the one gradient pass over the measurement bank gives: every (form, weighting)'s
    streaming statistics per minibatch size, and the weighting inputs they came from."""

    by_form: dict[str, dict[tuple[str, int], StreamingEstimates]]
    """Per form, the statistics of every (weighting, M) reported."""
    inputs: WeightInputs


def _gradient_pass(
    loaded: LoadedAgent,
    mc: MeasureConfig,
    names: tuple[str, ...],
    hidden_ref: bool,
    critics: dict[str, Critic],
    ref: Reference,
    bank: Bank,
    plan: Planner,
) -> GradientPass:
    """Stream every (form, weighting)'s per-unit gradients of the bank into minibatch draws of
    every M, once for all. ``hidden_ref``: the reference's estimator is streamed (at M = 1, for
    the reference's own noise) but not reported."""
    cfg = loaded.config
    q_est = mc.q_estimator or cfg.q_estimator
    values = _critic_values(critics, bank.episodes)
    inputs = WeightInputs(
        bank.episodes, cfg.gamma, values, bank.oracle, q_est, cfg.td_n, cfg.td_lambda
    )
    keys = [(f, e) for f in mc.forms for e in names]
    w = torch.cat([weights(names, inputs, f) for f in mc.forms])
    bare = _strip_states(bank.episodes)
    # the stream's chunks and draws live in buffers kept across chunks (the sinks keep none of
    # them): fresh ones page-fault in full every chunk, which cost more than the arithmetic
    stream = (
        per_episode_gradients(loaded.agent, bare, w, reuse_buffer=True)
        if mc.unit == "episodes"
        else _transition_stream(loaded.agent, bare, w, bank.steps_drawn)
    )
    sinks = {}
    for f, e in keys:
        auxiliary = fit_of(e)[0] in AUXILIARY
        for m in mc.batch_sizes:
            if not ((auxiliary or (hidden_ref and e == mc.ref_estimator)) and m != 1):
                # the auxiliary weightings' cosines are never reported: no alignment for them
                groups = None if auxiliary else ref.groups
                sinks[((f, e), m)] = StreamingEstimates(ref.g_ref, m, ref_groups=groups)
    units = plan.progress("gradients", bank.episodes.batch_size, mc.unit)
    with large_blocks_mapped():  # or the streamed chunks fragment the heap by gigabytes
        minibatch_estimates(
            _counted(stream, units),
            list(mc.batch_sizes),
            sinks,
            estimators=keys,
            reuse_buffers=True,
        )
    by_form = {f: {(e, m): s for ((g, e), m), s in sinks.items() if g == f} for f in mc.forms}
    ref_noise = _ref_noise(mc, ref, by_form[mc.forms[0]].get((mc.ref_estimator, 1)))
    for s in sinks.values():
        s.ref_trace_cov = ref_noise
    for f in mc.forms:  # reported only when asked for
        if hidden_ref:
            by_form[f].pop((mc.ref_estimator, 1))
    return GradientPass(by_form, inputs)


def _all_forms(parts: list[dict[str, Any]], mc: MeasureConfig, meta: dict) -> dict[str, Any]:
    """One checkpoint's results from every form's (:func:`_form_results`)."""
    first = parts[0]["verdict"]
    return {
        "summary": pd.concat([p["summary"] for p in parts], ignore_index=True),
        "estimates": pd.concat([p["estimates"] for p in parts], ignore_index=True),
        "decomposition": pd.concat([p["decomposition"] for p in parts], ignore_index=True),
        "meta": meta,
        # the first form's verdict at the top (what readers of one form expect), every form's
        # under "forms", and one statement of them all
        "verdict": {
            **first,
            "form": mc.forms[0],
            "forms": {f: p["verdict"] for f, p in zip(mc.forms, parts)},
            "statement": " ".join(
                f"{FORM_LABEL[f]}: {p['verdict']['statement']}" for f, p in zip(mc.forms, parts)
            )
            if len(mc.forms) > 1
            else first["statement"],
        },
    }


def measure_checkpoint(
    loaded: LoadedAgent, mc: MeasureConfig, log: Log | None = None
) -> dict[str, Any]:
    """All results of one frozen policy: summary rows, per-draw rows, decomposition, verdict,
    for every form of ``mc.forms`` (one bank, one oracle, one gradient pass for all), computed
    on the device of ``loaded``'s agent (:func:`measure` puts it on ``mc.device``).

    ``log`` gets the plan before the stages, progress lines while they run and a line as
    each ends (:class:`gradvar.measure.plan.Planner`)."""
    mc.validate()
    names = measured_names(mc)
    # the reference's own noise is its estimator's per-episode variance: streamed at M = 1 and
    # not reported when it is not among the estimators asked for
    hidden_ref = mc.unit == "episodes" and mc.ref_estimator not in names
    if hidden_ref:
        names += (mc.ref_estimator,)
    streams = measurement_streams(mc.seed, loaded)
    kinds = needed_critics(names + (mc.ref_estimator,))
    clock = _Stopwatch()
    plan = Planner.make(loaded, mc, names, kinds, log)
    clock.on_lap = plan.finished
    clock.lap("plan")
    if mc.critics == "fitted":
        critics = fit_critic_sets(
            loaded,
            kinds,
            mc.fit,
            streams.fit,
            progress=plan.progress("critics", mc.fit.updates, "updates"),
        )
        fit_record = critics.record.to_dict()
    else:
        critics, fit_record = _run_critics(loaded, kinds), None
    clock.lap("critics")
    ref = _reference(loaded, mc, critics, streams, plan)
    clock.lap("reference")
    bank = _bank(loaded, mc, names, ref, streams, plan)
    clock.lap("bank and oracle")
    grads = _gradient_pass(loaded, mc, names, hidden_ref, critics, ref, bank, plan)
    clock.lap("gradients")

    meta = _meta(loaded, mc, ref, bank)
    meta["critic_fit"] = fit_record
    parts = [_form_results(grads.by_form[f], f, mc, ref, meta) for f in mc.forms]
    if bank.oracle is not None:  # the critics' value errors do not depend on the form
        errors = _value_error_rows(bank, grads.inputs, mc, meta, mc.forms[0])
        parts[0]["decomposition"] = pd.concat(
            [parts[0]["decomposition"], errors], ignore_index=True
        )
    clock.lap("statistics")
    meta["seconds"] = clock.laps
    meta.update(plan.meta(clock.laps))
    return _all_forms(parts, mc, meta)


class _Stopwatch:
    """Wall-clock seconds per named stage, in order (what a measurement's time went to);
    ``on_lap`` (if set) is told each stage's seconds as it ends."""

    def __init__(self) -> None:
        self.laps: dict[str, float] = {}
        self.on_lap: Callable[[str, float], None] | None = None
        self._last = time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.laps[stage] = round(now - self._last, 3)
        self._last = now
        if self.on_lap is not None:
            self.on_lap(stage, self.laps[stage])


#: How a statement names each form.
FORM_LABEL = {"q": "Q form (the paper's formula)", "advantage": "Advantage form (as A2C trains)"}


def _meta(loaded: LoadedAgent, mc: MeasureConfig, ref: Reference, bank: Bank) -> dict[str, Any]:
    """What a checkpoint's measurement records beside its verdict."""
    bank_n = mc.draws * mc.max_batch
    # the transition bank keeps long episodes more often: the policy's return and length are
    # then the reference's, from i.i.d. episodes
    if mc.unit == "episodes":
        length = bank.episodes.num_steps / bank_n
        policy_return = float(bank.episodes.returns().mean())
    else:
        length, policy_return = ref.steps / ref.episodes, ref.return_mean
    return {
        "checkpoint_steps": loaded.env_steps,
        "checkpoint": str(loaded.path),
        "bank_episodes": bank_n,
        "bank_units": bank_n,
        "ref_episodes": ref.episodes,
        "ref_split_half_cos": ref.split_half_cos,
        "ref_bank_too_small": not ref.resolved,
        "reference": ref.record(),
        "refits": mc.refits if mc.critics == "fitted" else 1,
        "mean_episode_length": length,
        "bank_return_mean": policy_return,
        "oracle_rollout_steps": bank.oracle.rollout_steps if bank.oracle is not None else 0,
    }


def _bias(sinks, e: str) -> tuple[float, float]:
    """(||bias||^2, its SE) of estimator ``e`` (with its fit): 0 for the unbiased ones, from
    its critic error's pairs for a learned one, NaN where that was not measured."""
    base, fit = fit_of(e)
    if base in UNBIASED:
        return 0.0, 0.0
    err = sinks.get((with_fit(f"{base}-critic-error", fit), 1))
    return squared_mean_norm(err) if err is not None else (math.nan, math.nan)


def _form_results(
    sinks, form: str, mc: MeasureConfig, ref: Reference, meta: dict[str, Any]
) -> dict[str, Any]:
    """The summary, per-draw rows, decomposition and verdict of one form."""
    steps = meta["checkpoint_steps"]
    rows, draw_rows = [], []
    for (e, m), s in sinks.items():
        base, fit = fit_of(e)
        if base in AUXILIARY:
            continue
        summ = s.summary(confidence=mc.confidence, n_boot=mc.n_boot, seed=mc.seed)
        # an oracle estimator's tr Cov with its Monte-Carlo noise removed (the pair form; the
        # noise's per-unit tr Cov over m, as every unit's); NaN without the noise weighting
        noise = sinks.get((NOISE_OF.get(e), 1))
        noise_cov = noise.trace_cov / m if noise is not None else math.nan
        bias_sq, bias_se = _bias(sinks, e)
        rows.append(
            {
                "checkpoint_steps": steps,
                "estimator": e,
                "fit": fit if base in CRITIC_KIND else 0,
                "batch_size": m,
                "unit": mc.unit,
                "form": form,
                **summ,
                "trace_cov_noise": noise_cov,
                "trace_cov_exact": summ["trace_cov"] - noise_cov,
                "bias_sq": bias_sq,
                "bias_sq_se": bias_se,
                # the MSE of a size-m estimate: its variance plus its squared bias
                "mse": summ["trace_cov"] + bias_sq,
                "ref_split_half_cos": ref.split_half_cos,
            }
        )
        draw_rows.append(
            pd.DataFrame(
                {
                    "checkpoint_steps": steps,
                    "estimator": e,
                    "form": form,
                    "batch_size": m,
                    "draw": np.arange(s.n_draws),
                    "sq_norm": s.sq_norms,
                    "cos_ref": s.cos_ref_values,
                    "rel_error": s.rel_error_values,
                }
            )
        )
    decomposition = _decomposition(sinks, mc, steps, form)
    return {
        "summary": pd.DataFrame(rows),
        "estimates": pd.concat(draw_rows, ignore_index=True),
        "decomposition": decomposition,
        "verdict": verdict(sinks, meta, decomposition, mc),
    }


def _sq_mean_ci(
    sink: StreamingEstimates, mc: MeasureConfig, noise: StreamingEstimates | None = None
) -> tuple[float, float, float]:
    """E||g||^2 of a weighting with its CI; with ``noise`` (its split-rollout noise weighting,
    on the same draws) the noise's E||g_noise||^2 removed draw by draw."""
    values = sink.sq_norms if noise is None else sink.sq_norms - noise.sq_norms
    ci = bootstrap_ci(values, confidence=mc.confidence, seed=mc.seed, n_resamples=mc.n_boot)
    return ci.estimate, ci.lo, ci.hi


Row = Callable[[str, float, float, float, str], None]
"""Appends a decomposition row: term, value, interval, note."""


def _decomposition(sinks, mc: MeasureConfig, steps: int, form: str) -> pd.DataFrame:
    """Var[shpg-oracle] - Var[hopg-oracle] against its terms; critic errors. Where the oracle
    had R >= 2 rollouts its Monte-Carlo noise is removed by the split-rollout pair form."""
    rows = []

    def row(term: str, est: float, lo: float, hi: float, note: str) -> None:
        rows.append(
            {
                "checkpoint_steps": steps,
                "unit": mc.unit,
                "form": form,
                "term": term,
                "value": est,
                "lo": lo,
                "hi": hi,
                "note": note,
            }
        )

    if ("shpg-oracle", 1) in sinks and ("hopg-oracle", 1) in sinks:
        _oracle_gap_terms(sinks, mc, row)
    _critic_error_terms(sinks, mc, row)
    return pd.DataFrame(rows)


def _oracle_gap_terms(sinks, mc: MeasureConfig, row: Row) -> None:
    """The oracle variance gap Var[shpg-oracle] - Var[hopg-oracle] and its terms."""
    noise_keys = [(NOISE_OF[e], 1) for e in ("shpg-oracle", "hopg-oracle")]
    corrected = all(k in sinks for k in noise_keys)
    exact = " (Monte-Carlo noise removed)" if corrected else ""
    gap = paired_difference(
        sinks[("shpg-oracle", 1)],
        sinks[("hopg-oracle", 1)],
        "trace_cov",
        confidence=mc.confidence,
        seed=mc.seed,
        n_boot=mc.n_boot,
        noise=tuple(sinks[k] for k in noise_keys) if corrected else None,
    )
    row(
        "oracle_variance_gap",
        gap["mean"],
        gap["lo"],
        gap["hi"],
        f"Var[shpg-oracle] - Var[hopg-oracle] per unit (M = 1){exact}",
    )
    diff = _sq_mean_ci(sinks[("diff-oracle", 1)], mc, sinks.get(("diff-oracle-noise", 1)))
    row(
        "shpg_minus_hopg_sq",
        *diff,
        f"E||g_S - g_H||^2: the gap when the cross term vanishes (transitions){exact}",
    )
    noise_sink = sinks.get(("state-sampling-noise", 1))
    # per transition the term is linear in Var_{s|h}, whose Monte-Carlo bias is exactly
    # sum_s b(1-b) se_s^2 in expectation, so removing it draw by draw is unbiased; per
    # episode the term is a squared norm of a sum of square roots, where it is not
    removed = mc.unit == "transitions" and mc.noise_correction and noise_sink is not None
    row(
        "state_sampling_term",
        *_sq_mean_ci(sinks[("state-sampling", 1)], mc, noise_sink if removed else None),
        "E[||gamma^t grad log pi||^2 Var_{s|h} Qtilde] (exact per transition"
        + (", Monte-Carlo noise removed)" if removed else ")")
        if mc.unit == "transitions"
        else "E||sum_t gamma^t grad log pi sqrt(Var_{s|h} Qtilde)||^2 (episode units: "
        "not the gap, see shpg_minus_hopg_sq and the cross term; with the oracle's "
        "Monte-Carlo noise in it, see oracle_noise_term)",
    )
    if noise_sink is not None:
        row(
            "oracle_noise_term",
            *_sq_mean_ci(noise_sink, mc),
            "the Monte-Carlo noise of the oracle values, E[||gamma^t grad log pi||^2 "
            "sum_s b(1-b) se_s^2]"
            + (
                ", removed from state_sampling_term"
                if removed
                else ", expected in state_sampling_term"
            ),
        )
    if mc.unit == "episodes":
        row(
            "cross_term",
            gap["mean"] - diff[0],
            math.nan,
            math.nan,
            "gap - E||g_S - g_H||^2 = 2 Cov(g_H, g_S - g_H): nonzero per episode because "
            "later histories depend on s_t",
        )


def _critic_error_terms(sinks, mc: MeasureConfig, row: Row) -> None:
    """Every critic fit's error E||g - g_exact||^2 and squared bias ||E g - G||^2."""
    for est in ("hopg", "shpg"):
        for fit in range(1, mc.refits + 1):
            key = (with_fit(f"{est}-critic-error", fit), 1)
            if key in sinks:
                suffix = "" if fit == 1 else f"@{fit}"
                row(
                    f"{est}_critic_error{suffix}",
                    *_sq_mean_ci(sinks[key], mc),
                    f"E||g_{est} - g_exact||^2 per unit, g_exact the same form with the "
                    f"oracle's V (critic fit {fit})",
                )
                b, se = squared_mean_norm(sinks[key])
                z = 1.959963984540054  # the normal quantile of a 95% interval
                row(
                    f"{est}_bias_sq{suffix}",
                    b,
                    b - z * se,
                    b + z * se,
                    f"||E g_{est} - G||^2 from independent pairs of g_{est} - g_exact "
                    f"(critic fit {fit}; normal interval)",
                )


def _value_error_rows(
    bank: Bank, inputs: WeightInputs, mc: MeasureConfig, meta: dict[str, Any], form: str
) -> pd.DataFrame:
    """mean (V_kind - V_oracle)^2 over the bank's steps per learned critic kind. With R >= 2
    rollouts the oracle's noise is removed by the pair form: with the rollouts split into two
    independent halves of means V1, V2, E[(V - V1)(V - V2)] = (V - V_exact)^2."""
    o, ep = bank.oracle, bank.episodes
    mask = ep.mask.bool()
    rows = []
    for kind in ("h", "hs"):
        if kind not in inputs.values:
            continue
        sq = o.squared_errors(inputs.values[kind][:, : ep.horizon], kind)
        sq = torch.where(mask, sq, 0.0)
        # the steps of an episode are correlated: the episodes (their sums of squared errors
        # and their lengths) are what is resampled
        per_episode = np.stack([sq.sum(1).cpu().numpy(), mask.sum(1).cpu().numpy()])
        ci = bootstrap_ci(
            per_episode.astype(np.float64),
            ratio_of_means,
            confidence=mc.confidence,
            seed=mc.seed,
            n_resamples=mc.n_boot,
        )
        rows.append(
            {
                "checkpoint_steps": meta["checkpoint_steps"],
                "unit": mc.unit,
                "form": form,
                "term": f"critic_value_mse_{kind}",
                "value": ci.estimate,
                "lo": ci.lo,
                "hi": ci.hi,
                "note": f"mean (V_{kind} - oracle V)^2 over the bank's steps (CI over episodes)"
                + (
                    "; oracle noise removed by the split-rollout pair form"
                    if o.noise is not None
                    else ""
                ),
            }
        )
    return pd.DataFrame(rows)


def checkpoint_paths(run_dir: Path, which: str) -> list[Path]:
    """Resolve ``final``, ``early,mid,final``, ``start`` or explicit env steps to files."""
    kept = agents.list_checkpoints(run_dir)
    if not kept:
        raise MeasureError(f"{run_dir} has no kept checkpoints (checkpoints/step_*.pt)")
    named = {
        "start": kept[0],
        "early": kept[min(1, len(kept) - 1)],
        "mid": kept[len(kept) // 2],
        "final": kept[-1],
    }
    out = []
    for token in split_list(which):
        if token in named:
            out.append(named[token][1])
        elif token.isdigit():
            match = [p for s, p in kept if s == int(token)]
            if not match:
                raise MeasureError(
                    f"no checkpoint at {token} steps; kept: {', '.join(str(s) for s, _ in kept)}"
                )
            out.append(match[0])
        else:
            raise MeasureError(
                f"unknown checkpoint {token!r}; use {', '.join(CHECKPOINT_WORDS)} or env steps"
            )
    return list(dict.fromkeys(out))


def check_out(out: Path, force: bool) -> None:
    """Refuse to overwrite finished results silently."""
    if (Path(out) / "verdict.json").exists() and not force:
        raise MeasureError(
            f"{out} already holds finished measurement results; choose another "
            "--out or pass --force"
        )


def measure(
    paths: list[Path],
    mc: MeasureConfig,
    out: Path,
    force: bool = False,
    extra_config: dict | None = None,
    log: Log | None = None,
) -> dict[str, Any]:
    """Measure every checkpoint in ``paths`` on ``mc.device`` and write the results into
    ``out`` (``log``: see :func:`measure_checkpoint`)."""
    mc.validate()
    device = resolve_device(mc.device)
    out = Path(out)
    check_out(out, force)
    # the version and commit of the code now running, read before the hours of measuring in
    # which the checkout may move on (both are cached), and the machine it runs on
    provenance = {
        "package_version": package_version(),
        "source_commit": source_commit(),
        "machine": machine(),
    }
    loaded = [agents.load_file(p, device) for p in paths]
    results = [measure_checkpoint(run, mc, log) for run in loaded]
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(
        out / "config.json",
        json.dumps(
            {
                "measure": asdict(mc),
                "checkpoints": [str(p) for p in paths],
                "runs": [run.config.to_dict() for run in loaded],
                **provenance,
                **(extra_config or {}),
            },
            indent=2,
            default=str,
        ),
    )
    for name in ("summary", "estimates", "decomposition"):
        atomic_write_parquet(
            out / f"{name}.parquet", pd.concat([r[name] for r in results], ignore_index=True)
        )
    verdicts = {"checkpoints": [{**r["meta"], **r["verdict"]} for r in results]}
    atomic_write_text(out / "verdict.json", json.dumps(verdicts, indent=2, default=float))
    return {"results": results, "verdict": verdicts}
