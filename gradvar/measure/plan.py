"""What a measurement will cost, said before it starts, and its progress while it runs.

Before the stages of one checkpoint (critics, reference, bank and oracle, gradients,
statistics: the stage times of ``gradvar.measure.run``), :class:`Planner` samples a few probe
episodes of the policy, times the work of each stage on them and states one plan line: the
episodes, env steps and oracle rollout steps, and an estimated time per stage and in all
(``docs/measurement.md``, "Plan, progress and the oracle horizon"). While the heavy stages run,
:class:`Progress` reports the work done, the time elapsed and the time left, at most every
``PROGRESS_SECONDS``, and each stage says when it ends beside its planned time. A streamed
reference stops at its split-half cosine target, so its planned cost is its budget: an upper
bound. The statistics (bootstrap intervals) are not planned.

The oracle horizon: rollouts may stop after k steps. ``auto`` picks the smallest k with
gamma^k <= ``ORACLE_TOLERANCE``: beyond it, the rest of any return is at most that fraction of
the largest return the rewards allow, R_max / (1 - gamma). ``auto`` cuts nothing where k is at
least the episode cap (every built-in env at its shipped cap), and nothing where the env knows no
bound on its rewards. :func:`truncation_bias_bound` bounds what a cut costs each oracle value.

The probe has its own random streams, so a measurement's results do not depend on it.

The default sizes of a measurement are meant for episodes of up to ``LONG_EPISODE`` steps;
:func:`long_episode_defaults` is what `gradvar measure` uses for longer ones.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Collection
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

import envs
from agents import LoadedAgent
from agents.config import TrainConfig
from agents.rollout import EpisodeBatch
from agents.train import make_env
from gradvar.measure.config import MeasureConfig, MeasureError
from gradvar.measure.estimators import AUXILIARY, fit_of, needs_oracle
from gradvar.measure.gradients import per_episode_gradients, summed_gradient
from gradvar.measure.oracle import oracle_values
from gradvar.measure.stats import ReferenceGroups, StreamingEstimates

__all__ = [
    "LONG_EPISODE",
    "LONG_EPISODE_LADDER",
    "ORACLE_STEP_BUDGET",
    "ORACLE_TOLERANCE",
    "PROGRESS_SECONDS",
    "REFERENCE_STEP_BUDGET",
    "EpisodeWork",
    "Log",
    "OracleHorizon",
    "Planner",
    "Progress",
    "StagePlan",
    "auto_horizon",
    "episode_cap",
    "episode_work",
    "format_seconds",
    "long_episode_defaults",
    "oracle_horizon",
    "parse_horizon",
    "planned_rollout_steps",
    "truncation_bias_bound",
]

#: ``auto`` stops oracle rollouts once gamma^k is at most this (the rest of any return is then at
#: most this fraction of R_max / (1 - gamma)).
ORACLE_TOLERANCE = 0.01
#: The longest episodes the default measurement sizes are meant for (Car-Flag's cap and
#: Cleaner's length); longer ones get :func:`long_episode_defaults` in `gradvar measure`.
LONG_EPISODE = 200
#: The least time between two progress lines.
PROGRESS_SECONDS = 10.0
#: The most rollout steps the oracle of the long-episode defaults plans, about 5 minutes on one
#: core at the default network sizes (:func:`long_episode_defaults`).
ORACLE_STEP_BUDGET = 25_000_000
#: The most env steps the streamed reference of the long-episode defaults plans, about a minute
#: or two on one core (:func:`long_episode_defaults`).
REFERENCE_STEP_BUDGET = 1_000_000
#: The critic fits of the long-episode defaults (Cleaner's): a fit of long episodes costs most.
LONG_EPISODE_REFITS = 2
#: Smaller banks and fewer rollouts, tried in turn for long episodes: (batch sizes, draws,
#: oracle rollouts), the last the smallest measurement the defaults make.
LONG_EPISODE_LADDER = (
    ((1, 2, 4, 8), 32, 2),
    ((1, 2, 4, 8), 16, 2),
    ((1, 2, 4), 16, 2),
    ((1, 2, 4), 8, 2),
    ((1, 2, 4), 8, 1),
    ((1, 2), 8, 1),
)
#: Episodes of the probe that the episode length and the oracle's work are estimated from.
PROBE_EPISODES = 8
#: Episodes of the wider probe that times the sampling loop and the backward pass per copy.
PROBE_WIDE = 32
#: Steps of the probe's oracle rollouts (enough to time the rollout loop at full width).
PROBE_ROLLOUT_STEPS = 16
#: The copies the oracle runs at once (``oracle_values``' default chunk).
ORACLE_WIDTH = 4096
#: Episodes of one chunk and groups of the streamed reference (``ReferenceBudget``'s defaults).
REFERENCE_CHUNK, REFERENCE_GROUPS = 256, 8
#: The most env steps of the repeated wider probe that times a pass at a reference chunk's width.
WIDE_TIMING_STEPS = 64_000
#: Weightings of the probe that times the gradient engine and the statistics of its draws.
PROBE_WEIGHTINGS = 4
#: Tags the probe's random streams apart from the measurement's.
_PROBE_STREAM = 0x706C616E

#: Where the plan and progress lines go: one call per line.
Log = Callable[[str], None]


def parse_horizon(text: str) -> int | str | None:
    """The value of ``--oracle-horizon``: an integer N >= 1, ``auto`` or ``none``."""
    word = text.strip().lower()
    if word == "auto":
        return "auto"
    if word == "none":
        return None
    try:
        value = int(word)
    except ValueError:
        value = 0
    if value < 1:
        raise MeasureError(
            f"oracle horizon must be an integer >= 1 (steps), auto or none, got {text!r}"
        )
    return value


def episode_cap(cfg: TrainConfig) -> int | None:
    """The most steps an episode of the run can last: its cap or the env's own fixed length,
    whichever is shorter (None: neither)."""
    limits = [n for n in (cfg.max_episode_steps, envs.lookup(cfg.env).horizon) if n is not None]
    return min(limits) if limits else None


def _discounted_steps(gamma: float, start: int, stop: int | None) -> float:
    """gamma^start + ... + gamma^(stop - 1) (stop None: the infinite sum)."""
    if stop is not None and stop <= start:
        return 0.0
    if gamma >= 1.0:
        return math.inf if stop is None else float(stop - start)
    tail = 0.0 if stop is None else gamma**stop
    return (gamma**start - tail) / (1.0 - gamma)


def truncation_bias_bound(
    gamma: float, horizon: int | None, cap: int | None, reward_bound: float | None
) -> float | None:
    """The most a rollout cut after ``horizon`` steps can change an oracle value:
    R_max (gamma^k + ... + gamma^(n - 1)) for k = ``horizon`` and n = ``cap`` (the steps left at
    an episode's start, the most any value has), R_max gamma^k / (1 - gamma) without a cap.
    0 without a cut; None where the rewards have no known bound."""
    if horizon is None or (cap is not None and horizon >= cap):
        return 0.0
    if reward_bound is None:
        return None
    return reward_bound * _discounted_steps(gamma, horizon, cap)


def auto_horizon(
    gamma: float, cap: int | None, reward_bound: float | None, tol: float = ORACLE_TOLERANCE
) -> int | None:
    """The horizon ``auto`` picks: the smallest k with gamma^k <= ``tol``, or None (no cut)
    where that k is at least ``cap``, where gamma is 1, or where the rewards have no known
    bound (a cut whose cost cannot be bounded is not made silently)."""
    if reward_bound is None or gamma >= 1.0:
        return None
    k = max(1, math.ceil(math.log(tol) / math.log(gamma)))
    while gamma**k > tol:  # the logarithms' rounding
        k += 1
    while k > 1 and gamma ** (k - 1) <= tol:
        k -= 1
    return None if cap is not None and k >= cap else k


@dataclass(frozen=True)
class OracleHorizon:
    """Where the oracle's rollouts stop and what that may cost each value."""

    setting: int | str | None
    """What was asked: an integer, ``auto`` or None."""
    horizon: int | None
    """Steps after which a rollout stops (None: at its episode's end only)."""
    bias_bound: float | None
    """The most the cut can change one oracle value (0: no cut; None: not known)."""
    reward_bound: float | None
    """The largest |reward| of one step that the bound assumes (None: not known)."""

    def to_dict(self) -> dict[str, Any]:
        """The ``oracle_horizon`` record of ``verdict.json``."""
        return {
            "setting": self.setting,
            "horizon": self.horizon,
            "bias_bound": self.bias_bound,
            "reward_bound": self.reward_bound,
        }

    def describe(self) -> str:
        """One line for a person."""
        if self.horizon is None:
            return "oracle rollouts run to the episode's end (no horizon)"
        bound = "unknown" if self.bias_bound is None else f"{self.bias_bound:.3g}"
        return (
            f"oracle rollouts stop after {self.horizon} steps: each oracle value is within "
            f"{bound} of its uncut value"
        )


def oracle_horizon(cfg: TrainConfig, setting: int | str | None) -> OracleHorizon:
    """The horizon of ``setting`` (an integer, ``auto`` or None) for the run ``cfg``."""
    cap = episode_cap(cfg)
    bound = make_env(cfg, 1, seed=0).core.reward_bound()
    if setting == "auto":
        horizon = auto_horizon(cfg.gamma, cap, bound)
    else:
        horizon = setting if isinstance(setting, int) else None
    if horizon is not None and cap is not None and horizon >= cap:
        horizon = None  # it can never bind: the values are the uncut ones
    bias = truncation_bias_bound(cfg.gamma, horizon, cap, bound)
    return OracleHorizon(setting, horizon, bias, bound)


def planned_rollout_steps(batch: EpisodeBatch, num_rollouts: int, horizon: int | None) -> int:
    """An estimate of the env steps the oracle simulates on ``batch``: at every step t of every
    episode, (candidate states) x 2 (Q and V) x ``num_rollouts`` rollouts of min(L - t,
    ``horizon``) steps, each rollout standing in for the episode's own rest (of length L - t)."""
    T = batch.horizon
    left = batch.lengths.numpy()[:, None] - np.arange(T)[None, :]
    if horizon is not None:
        left = np.minimum(left, horizon)
    if batch.beliefs is None:
        candidates = np.ones_like(left)
    else:
        candidates = (batch.beliefs[:, :T] > 0).sum(-1).numpy()
    return int(np.where(left > 0, left * candidates, 0).sum()) * 2 * int(num_rollouts)


def format_seconds(seconds: float) -> str:
    """``45s``, ``3m20s``, ``2h05m``."""
    if not math.isfinite(seconds):
        return "?"
    s = int(round(max(seconds, 0.0)))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"


def _count(n: float) -> str:
    """1,234 below a million, then 1.2M, 3.4G."""
    if n < 1e6:
        return f"{int(round(n)):,}"
    if n < 1e9:
        return f"{n / 1e6:.1f}M"
    return f"{n / 1e9:.1f}G"


class Progress:
    """A throttled progress reporter: call it with the work done so far; it logs a line with the
    fraction done, the time elapsed and the time left, at most every ``every`` seconds.
    ``upto``: the total is a budget that the work may stop short of."""

    def __init__(
        self,
        what: str,
        total: float,
        log: Log,
        unit: str,
        upto: bool = False,
        every: float = PROGRESS_SECONDS,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.what, self.total, self.log, self.unit, self.upto = what, float(total), log, unit, upto
        self.every, self.clock = every, clock
        self.started = self.last = clock()

    def __call__(self, done: float) -> None:
        now = self.clock()
        if now - self.last < self.every:
            return
        self.last = now
        elapsed = now - self.started
        # the total is an estimate: past it, the end is near but not known
        frac = min(done / self.total, 0.99) if self.total > 0 else 0.99
        left = elapsed * (1.0 - frac) / frac if frac > 0 else math.inf
        of = "at most" if self.upto else "about"
        self.log(
            f"{self.what}: {frac:.0%} ({_count(done)} of {of} {_count(self.total)} "
            f"{self.unit}), {format_seconds(elapsed)} elapsed, {of} {format_seconds(left)} left"
        )


@dataclass(frozen=True)
class EpisodeWork:
    """What one episode of a policy costs a measurement, from probe episodes."""

    mean_length: float
    """The mean episode length."""
    oracle_steps: float
    """The oracle's rollout steps per episode with one rollout per value (and the horizon)."""

    def most(self, other: EpisodeWork) -> EpisodeWork:
        """The larger of two policies' costs, field by field."""
        return EpisodeWork(
            max(self.mean_length, other.mean_length), max(self.oracle_steps, other.oracle_steps)
        )


def _probe_seed(seed: int, loaded: LoadedAgent) -> int:
    entropy = [int(seed), int(loaded.config.seed), int(loaded.env_steps), _PROBE_STREAM]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


def episode_work(loaded: LoadedAgent, mc: MeasureConfig) -> EpisodeWork:
    """The cost of one episode of ``loaded``'s policy to a measurement with ``mc``, from the
    probe episodes its plan uses (seeded apart from every measurement stream)."""
    horizon = oracle_horizon(loaded.config, mc.oracle_horizon).horizon
    batch = loaded.sample(PROBE_EPISODES, seed=_probe_seed(mc.seed, loaded), belief=True)
    return EpisodeWork(
        float(batch.lengths.double().mean()),
        planned_rollout_steps(batch, 1, horizon) / PROBE_EPISODES,
    )


def long_episode_defaults(
    mc: MeasureConfig, work: EpisodeWork, given: Collection[str] = ()
) -> tuple[MeasureConfig, str | None]:
    """`gradvar measure`'s defaults for a policy whose episodes cost ``work``.

    The default sizes are meant for episodes of up to ``LONG_EPISODE`` steps: the oracle's work
    grows with the square of the episode length (rollouts from every step), the rest linearly.
    For longer episodes, the bank and the oracle rollouts shrink along ``LONG_EPISODE_LADDER``
    until the oracle plans at most ``ORACLE_STEP_BUDGET`` rollout steps (or the ladder ends; at
    one rollout the split-rollout noise correction, which needs two, is off); critic updates
    get the env steps of ``LONG_EPISODE``-step episodes, the critics ``LONG_EPISODE_REFITS``
    fits, and the streamed reference at most ``REFERENCE_STEP_BUDGET`` env steps. The fields
    named in ``given`` (set by the user) are kept. Returns the config and a line saying what
    changed (None: nothing).
    """
    if work.mean_length <= LONG_EPISODE:
        return mc, None

    def oracle_steps(c: MeasureConfig) -> float:
        return c.draws * c.max_batch * c.oracle_rollouts * work.oracle_steps

    small = mc
    if needs_oracle(tuple(mc.estimators)):
        for sizes, draws, rollouts in LONG_EPISODE_LADDER:
            if oracle_steps(small) <= ORACLE_STEP_BUDGET:
                break
            if "batch_sizes" not in given:
                kept = tuple(m for m in mc.batch_sizes if m <= max(sizes))
                small = replace(small, batch_sizes=kept or sizes)
            if "draws" not in given:
                small = replace(small, draws=min(mc.draws, draws))
            if "oracle_rollouts" not in given:
                small = replace(small, oracle_rollouts=min(mc.oracle_rollouts, rollouts))
    changes: dict[str, Any] = {}
    said = []
    if small.batch_sizes != mc.batch_sizes:
        changes["batch_sizes"] = small.batch_sizes
        said.append("batch sizes " + ",".join(str(m) for m in small.batch_sizes))
    if small.draws != mc.draws:
        changes["draws"] = small.draws
        said.append(f"{small.draws} draws")
    if small.oracle_rollouts != mc.oracle_rollouts:
        changes["oracle_rollouts"] = small.oracle_rollouts
        n = small.oracle_rollouts
        said.append(f"{n} oracle rollout{'s' if n != 1 else ''} per value")
        if n < 2 and mc.noise_correction and "noise_correction" not in given:
            changes["noise_correction"] = False
            said.append("no oracle noise correction")
    per_update = max(1, round(mc.fit.episodes_per_update * LONG_EPISODE / work.mean_length))
    fitted = mc.critics == "fitted"
    if fitted and "fit" not in given and per_update < mc.fit.episodes_per_update:
        changes["fit"] = replace(mc.fit, episodes_per_update=per_update)
        said.append(f"critic updates of {per_update} episodes")
    if fitted and "refits" not in given and mc.refits > LONG_EPISODE_REFITS:
        changes["refits"] = LONG_EPISODE_REFITS
        said.append(f"{LONG_EPISODE_REFITS} critic fits")
    ref_max = max(1, math.ceil(REFERENCE_STEP_BUDGET / work.mean_length))
    if mc.streams_reference and "ref_max_episodes" not in given and ref_max < mc.ref_max_episodes:
        changes["ref_max_episodes"] = ref_max
        said.append(f"a reference of at most {ref_max:,} episodes")
    if not changes:
        return mc, None
    line = (
        f"episodes last about {work.mean_length:.0f} steps (the default sizes are meant for up "
        f"to {LONG_EPISODE}): measuring with {', '.join(said)}; set any of them to choose"
    )
    return replace(mc, **changes), line


@dataclass(frozen=True)
class _Rates:
    """Throughputs measured on the probe (seconds)."""

    step: float
    """One step of the sampling loop, whatever the width (overhead per iteration)."""
    copy_step: float
    """One more copy in a step of the sampling loop."""
    rollout_step: float
    """One copy-step of the oracle's rollout loop (at full width)."""
    job: float
    """Starting one oracle rollout (its share of the starting points, memories, set_state)."""
    train_step: float
    """One step of a forward and backward pass, whatever the width."""
    train_copy: float
    """One more copy in a step of a forward and backward pass, up to ``PROBE_WIDE`` copies."""
    train_copy_wide: float
    """One more copy beyond ``PROBE_WIDE``: wider passes leave the caches, so a copy costs
    more there (on Car-Flag 1.3x at a reference chunk's 256 copies)."""
    engine: float
    """One episode's gradient of one weighting in the gradient engine."""
    draw: float
    """The streaming statistics of one minibatch draw (a P-vector)."""


@dataclass(frozen=True)
class StagePlan:
    """The planned work and time of one stage."""

    episodes: float
    """Episodes sampled."""
    env_steps: float
    """Their env steps."""
    rollout_steps: float
    """Env steps of the oracle's rollouts."""
    seconds: float
    """The estimated time."""
    upto: bool = False
    """Whether the stage may stop short of it (the streamed reference's budget)."""

    def record(self, seconds: float | None) -> dict[str, Any]:
        """The stage's entry in the ``plan`` record, with the ``seconds`` it took."""
        return {
            "episodes": self.episodes,
            "env_steps": self.env_steps,
            "rollout_steps": self.rollout_steps,
            "planned_seconds": self.seconds,
            "upper_bound": self.upto,
            "seconds": seconds,
        }


@dataclass
class Planner:
    """The plan of one checkpoint's measurement, its progress reports and its record.

    Made before the stages (:meth:`make` probes and logs the plan); the measurement then asks
    :meth:`progress` for each heavy stage's progress reporter, calls :meth:`finished` as each
    stage ends (the stage timer's callback) and stores :meth:`meta` beside its results.
    """

    horizon: OracleHorizon
    stages: dict[str, StagePlan]
    mean_length: float
    log: Log | None = None

    @classmethod
    def make(
        cls,
        loaded: LoadedAgent,
        mc: MeasureConfig,
        names: tuple[str, ...],
        kinds: tuple[str, ...],
        log: Log | None = None,
    ) -> Planner:
        """Probe the policy, estimate every stage of measuring it with ``mc`` (``names``: the
        weightings streamed, ``kinds``: the critics, with their fit) and log the plan."""
        cfg = loaded.config
        horizon = oracle_horizon(cfg, mc.oracle_horizon)
        oracle = needs_oracle(names)
        seed = _probe_seed(mc.seed, loaded)
        probe, narrow_s = _timed_sample(loaded, PROBE_EPISODES, seed, oracle)
        wide, wide_s = _timed_sample(loaded, PROBE_WIDE, seed + 1, oracle)
        steps = int(wide.lengths.max())
        copy_step = max(wide_s - narrow_s, 0.0) / ((PROBE_WIDE - PROBE_EPISODES) * steps)
        job, rollout_step = (
            _time_rollouts(loaded, probe, mc.oracle_rollouts, mc.draws * mc.max_batch)
            if oracle
            else (0.0, 0.0)
        )
        train_step, train_copy, train_copy_wide = _time_training(loaded, probe, wide)
        engine, draw = _time_gradients(loaded, probe)
        rates = _Rates(
            step=max(narrow_s / steps - PROBE_EPISODES * copy_step, 0.0),
            copy_step=copy_step,
            rollout_step=rollout_step,
            job=job,
            train_step=train_step,
            train_copy=train_copy,
            train_copy_wide=train_copy_wide,
            engine=engine,
            draw=draw,
        )
        stages = _stages(mc, names, kinds, rates, wide, horizon)
        plan = cls(horizon, stages, float(wide.lengths.double().mean()), log)
        plan._say(plan.line(loaded.env_steps))
        return plan

    def _say(self, line: str) -> None:
        if self.log is not None:
            self.log(line)

    def line(self, env_steps: int) -> str:
        """The plan in one line."""
        s = self.stages.values()
        upto = any(p.upto for p in s)
        work = (
            f"{_count(sum(p.episodes for p in s))} episodes, "
            f"{_count(sum(p.env_steps for p in s))} env steps, "
            f"{_count(sum(p.rollout_steps for p in s))} oracle rollout steps"
        )
        each = ", ".join(
            f"{name} {'at most ' if p.upto else ''}{format_seconds(p.seconds)}"
            for name, p in self.stages.items()
        )
        return (
            f"plan for the checkpoint at {env_steps:,} env steps (episodes of about "
            f"{self.mean_length:.0f} steps): {work}; {'at most ' if upto else ''}about "
            f"{format_seconds(sum(p.seconds for p in s))} ({each})"
        )

    def progress(
        self, stage: str, total: float, unit: str, upto: bool = False
    ) -> Callable[[float], None]:
        """The progress reporter of ``stage``: call it with the ``unit``s done of about
        ``total`` (``upto``: at most)."""
        if self.log is None:
            return lambda done: None
        return Progress(stage, total, self.log, unit, upto)

    def finished(self, stage: str, seconds: float) -> None:
        """Log that ``stage`` took ``seconds``, beside its plan (a stage that was not planned
        is not logged)."""
        planned = self.stages.get(stage)
        if planned is not None:
            bound = "at most " if planned.upto else ""
            self._say(
                f"{stage}: done in {format_seconds(seconds)} "
                f"(planned {bound}{format_seconds(planned.seconds)})"
            )

    def meta(self, seconds: dict[str, float]) -> dict[str, Any]:
        """What ``verdict.json`` records: the oracle horizon, and each planned stage's work and
        seconds beside the ``seconds`` it took (the stage times)."""
        return {
            "oracle_horizon": self.horizon.to_dict(),
            "plan": {
                "mean_episode_length": self.mean_length,
                "stages": {name: p.record(seconds.get(name)) for name, p in self.stages.items()},
            },
        }


def _timed_sample(
    loaded: LoadedAgent, n: int, seed: int, belief: bool
) -> tuple[EpisodeBatch, float]:
    """``n`` probe episodes and the seconds they took."""
    started = time.perf_counter()
    batch = loaded.sample(n, seed=seed, belief=belief)
    return batch, time.perf_counter() - started


def _time_training(
    loaded: LoadedAgent, probe: EpisodeBatch, wide: EpisodeBatch
) -> tuple[float, float, float]:
    """Seconds per step of a forward and backward pass through the actor, per copy and step up
    to the wider probe's width, and per copy and step from there to a reference chunk's
    (the wider probe repeated; where that would exceed ``WIDE_TIMING_STEPS``, the narrower
    per-copy cost stands for both)."""
    batches = [probe, wide]
    repeats = REFERENCE_CHUNK // wide.batch_size
    if repeats > 1 and repeats * wide.num_steps <= WIDE_TIMING_STEPS:
        batches.append(EpisodeBatch.concat([wide] * repeats))
    timed = []
    for batch in batches:
        started = time.perf_counter()
        summed_gradient(loaded.agent, batch, torch.ones(1, batch.batch_size, batch.horizon))
        timed.append(time.perf_counter() - started)
    steps = wide.horizon
    per_copy = max(timed[1] - timed[0], 0.0) / ((wide.batch_size - probe.batch_size) * steps)
    per_copy_wide = per_copy
    if len(timed) == 3:
        extra = batches[2].batch_size - wide.batch_size
        per_copy_wide = max(timed[2] - timed[1], 0.0) / (extra * steps)
    return (
        max(timed[0] / probe.horizon - probe.batch_size * per_copy, 0.0),
        per_copy,
        per_copy_wide,
    )


def _time_gradients(loaded: LoadedAgent, probe: EpisodeBatch) -> tuple[float, float]:
    """Seconds per episode and weighting of the gradient engine, and per draw of the streaming
    statistics (with the reference groups of the noise-corrected alignment), on the probe."""
    w = torch.ones(PROBE_WEIGHTINGS, probe.batch_size, probe.horizon)
    started = time.perf_counter()
    draws = torch.cat([g[0] for g in per_episode_gradients(loaded.agent, probe, w)])
    engine = (time.perf_counter() - started) / (PROBE_WEIGHTINGS * probe.batch_size)
    g_ref = draws.double().mean(0) + 1e-3  # any nonzero reference costs the same
    sink = StreamingEstimates(g_ref, 1, ref_groups=ReferenceGroups.of(draws[:REFERENCE_GROUPS]))
    started = time.perf_counter()
    sink.add(draws)
    return engine, (time.perf_counter() - started) / len(draws)


def _time_rollouts(
    loaded: LoadedAgent, probe: EpisodeBatch, num_rollouts: int, bank_n: int
) -> tuple[float, float]:
    """Seconds to start one oracle rollout and seconds per copy and step of the rollout loop,
    from oracle values on probe episodes at about the width the bank's oracle will run, once
    with rollouts of ``PROBE_ROLLOUT_STEPS`` steps and once a quarter as long (the difference
    is stepping alone)."""
    jobs = planned_rollout_steps(probe, num_rollouts, 1) / probe.batch_size  # per episode
    width = min(ORACLE_WIDTH, bank_n * jobs)
    sub = probe.select(torch.arange(int(min(probe.batch_size, max(1, width // max(jobs, 1.0))))))
    # the first rollouts of a process pay one-time set-up costs that would skew the short timing
    oracle_values(loaded, probe.select(torch.arange(1)), 1, seed=0, horizon=1)
    timed = []
    for steps in (PROBE_ROLLOUT_STEPS // 4, PROBE_ROLLOUT_STEPS):
        started = time.perf_counter()
        values = oracle_values(loaded, sub, num_rollouts, seed=0, horizon=steps)
        timed.append((time.perf_counter() - started, values.rollout_steps))
    (short, short_steps), (long, long_steps) = timed
    step = max(long - short, 0.0) / max(long_steps - short_steps, 1)
    started_jobs = values.points.num_points * 2 * num_rollouts
    return max(long - step * long_steps, 0.0) / max(started_jobs, 1), step


def _stages(
    mc: MeasureConfig,
    names: tuple[str, ...],
    kinds: tuple[str, ...],
    rates: _Rates,
    probe: EpisodeBatch,
    horizon: OracleHorizon,
) -> dict[str, StagePlan]:
    """The estimated stages, in the order they run, named as the measurement's stage times."""
    steps = probe.horizon
    length = float(probe.lengths.double().mean())
    # the oracle's rollout steps and rollouts started per episode
    per_rollout = planned_rollout_steps(probe, mc.oracle_rollouts, horizon.horizon)
    oracle_steps = per_rollout / probe.batch_size
    oracle_jobs = planned_rollout_steps(probe, mc.oracle_rollouts, 1) / probe.batch_size

    def sample(n: float) -> float:  # the sampling loop runs ``steps`` iterations, n copies wide
        return steps * (rates.step + n * rates.copy_step)

    def train(n: float, passes: float = 1.0) -> float:  # forward and backward over n episodes
        narrow = min(n, PROBE_WIDE)
        per_step = rates.train_step + narrow * rates.train_copy
        return passes * steps * (per_step + (n - narrow) * rates.train_copy_wide)

    def rollouts(n: float) -> float:
        return n * (oracle_steps * rates.rollout_step + oracle_jobs * rates.job)

    def stage(episodes: float, seconds: float, rollout_steps: float = 0.0, upto=False):
        return StagePlan(episodes, episodes * length, rollout_steps, seconds, upto)

    out = {}
    if mc.critics == "fitted" and kinds:
        per_fit = mc.fit.episodes_per_update
        width = per_fit * max(fit_of(k)[1] for k in kinds)  # the fits share one sampler
        # each critic: a forward for its targets, a forward and backward for its loss
        update = sample(width) + len(kinds) * train(per_fit, passes=1.3)
        out["critics"] = stage(mc.fit.updates * width, mc.fit.updates * update)
    ref_n = mc.ref_episodes or 100 * mc.max_batch
    if mc.streams_reference:
        # ``stream_reference`` checks its target and budget after every round of ``groups``
        # equal chunks and never stops below ``ref_episodes``; the planned cost is the
        # budget: its episodes, or the first round past the seconds cap if that comes first
        size = max(1, min(REFERENCE_CHUNK, mc.ref_max_episodes // REFERENCE_GROUPS))
        per_round = REFERENCE_GROUPS * size
        per_episode = (sample(size) + train(size, passes=1.3)) / size  # critic values too
        fewest = min(ref_n, mc.ref_max_episodes)
        by_time = max(fewest, mc.ref_max_seconds / max(per_episode, 1e-12))
        n = math.ceil(min(mc.ref_max_episodes, by_time) / per_round) * per_round
        out["reference"] = stage(n, n * per_episode, upto=True)
    else:
        oracle_ref = "oracle" in mc.ref_estimator
        seconds = sample(ref_n) + train(ref_n) + (rollouts(ref_n) if oracle_ref else 0.0)
        out["reference"] = stage(ref_n, seconds, ref_n * oracle_steps if oracle_ref else 0.0)
    bank_n = mc.draws * mc.max_batch
    # the transition bank keeps episodes with probability L / (the longest) from a larger pool
    pool = bank_n if mc.unit == "episodes" else 1.2 * bank_n * steps / max(length, 1.0)
    oracle = needs_oracle(names)
    out["bank and oracle"] = stage(
        pool,
        sample(pool) + (rollouts(bank_n) if oracle else 0.0),
        bank_n * oracle_steps if oracle else 0.0,
    )
    # every form's weightings of the bank's episodes (nothing is sampled), the critics' values
    # (a forward each) and the statistics of every (weighting, M)'s draws
    hidden = mc.ref_estimator not in mc.estimators  # streamed at M = 1 only, as the auxiliary
    draws = sum(
        bank_n
        if name in AUXILIARY or (hidden and name == mc.ref_estimator)
        else sum(bank_n / m for m in mc.batch_sizes)
        for name in names
    )
    out["gradients"] = stage(
        0,
        len(mc.forms) * (bank_n * len(names) * rates.engine + draws * rates.draw)
        + train(bank_n, passes=0.3 * len(kinds)),
    )
    return out
