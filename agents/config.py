"""The typed training config: every field documented, per-env defaults shipped as JSON.

Defaults follow the reference implementation's networks and losses with its known quirks
corrected; :meth:`TrainConfig.reference_quirks` switches every quirk back on for replication.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, fields
from importlib import resources
from typing import Any, Literal, get_args

from agents.device import DEVICES
from agents.solved import MIN_EVAL_EPISODES, solve_threshold
from envs.errors import GradvarError

AgentName = Literal["sym-ac", "asym-ac", "state-ac", "asym-ac-ais", "sym-ac-ais"]
"""sym-ac: critic V(h); asym-ac: V(h, s); state-ac: V(s); the -ais ones add an AIS predictor."""
AGENTS: tuple[AgentName, ...] = get_args(AgentName)
QEstimator = Literal["td0", "mc", "td-n", "td-lambda"]
"""How Q(h_t, a_t) is estimated from rewards and critic values (see :mod:`agents.returns`)."""
Q_ESTIMATORS: tuple[QEstimator, ...] = get_args(QEstimator)


class ConfigError(ValueError, GradvarError):
    """A config value or key that is not valid."""


@dataclass
class TrainConfig:
    """Everything that defines one training run (the resolved copy lands in ``config.json``)."""

    env: str = "heavenhell-3"
    """Env name (see ``envs.names()``) or path to a ``.pomdp`` file."""
    agent: AgentName = "asym-ac"
    """One of sym-ac (V(h)), asym-ac (V(h,s)), state-ac (V(s)), asym-ac-ais, sym-ac-ais."""
    steps: int = 200_000
    """Training budget in env steps (the run stops at the first update that reaches it)."""
    seed: int = 0
    """Fixes everything: network init, action sampling, env randomness."""

    gamma: float = 0.99
    """Training discount (logged returns are undiscounted)."""
    episodes_per_update: int = 16
    """Whole on-policy episodes per update, sampled in parallel (the reference used 1)."""
    q_estimator: QEstimator = "td0"
    """Q estimator for targets and advantages: td0, mc, td-n or td-lambda."""
    td_n: int = 5
    """n of the td-n estimator."""
    td_lambda: float = 0.7
    """lambda of the td-lambda estimator."""
    max_episode_steps: int | None = 1000
    """Episode cap for envs with no natural end (the reference's 1000); None: no cap."""
    bootstrap_truncation: bool = True
    """Bootstrap V at a time-limit cut (correct); False treats the cut as terminal (reference)."""

    actor_lr: float = 1e-4
    """Adam learning rate of the actor."""
    actor_eps: float = 1e-4
    """Adam epsilon of the actor."""
    critic_lr: float = 1e-4
    """Adam learning rate of the critic (and of the shadow critic)."""
    critic_eps: float = 1e-4
    """Adam epsilon of the critic."""
    ais_lr: float = 2e-4
    """Adam learning rate of the AIS loss's own optimiser."""
    ais_eps: float = 2e-4
    """Adam epsilon of the AIS optimiser."""
    max_grad_norm: float | None = None
    """Clip each optimiser's gradient to this global 2-norm before its step; None: no clipping
    (the reference). The logged ``*_grad_norm`` is the norm before clipping."""
    entropy_start: float = 1.0
    """Entropy weight at step 0 (linear schedule)."""
    entropy_end: float = 0.01
    """Entropy weight at ``entropy_steps`` and after (the AIS script of the reference used 0.1)."""
    entropy_steps: int = 2_000_000
    """Env steps over which the entropy weight decays linearly."""
    target_update_steps: int = 10_000
    """Copy the critic into the target critic every this many env steps (first update included)."""
    advantage_after_critic_step: bool = False
    """Compute advantages with the critic after its step (the AIS fork) instead of before
    (Baisero)."""

    hidden_size: int = 128
    """GRU hidden size of the history encoders."""
    embed_size: int = 64
    """Embedding size of actions, observations and states in tabular envs."""
    head_sizes: tuple[int, ...] = (512, 256)
    """Hidden layer sizes of the policy and value MLPs."""
    ais_hidden: int = 128
    """Hidden size of the AIS predictor's MLPs."""
    shared_encoder: bool | None = None
    """One encoder for actor and critic; None: shared with AIS, separate without (reference)."""
    detach_ais_targets: bool = True
    """Detach Z_{t+1} and phi_s(s_t) in the AIS losses (the reference did not: L_s unbounded)."""
    ais_weight_z: float = 1.0
    """Weight of the next-Z loss in the AIS loss."""
    ais_weight_s: float = 1.0
    """Weight of the state loss in the AIS loss."""
    shadow_critic: bool = False
    """Also train the critic the agent does not use (V(h) beside V(h,s) or the reverse)."""
    time_in_state: bool = False
    """Cleaner only: append the elapsed-time fraction to the state (the reference omits it)."""
    seed_before_init: bool = True
    """Seed before building the networks (the reference initialised first: not reproducible)."""

    checkpoint_every: int = 50
    """Write the latest checkpoint every this many updates (and at the end)."""
    milestones: tuple[float, ...] = (0.0, 0.1, 0.5, 1.0)
    """Fractions of ``steps`` at which a checkpoint is kept for the measurement harness."""
    eval_every: int = 0
    """Evaluate every this many env steps (0: only at the end); greedy and sampled returns."""
    eval_episodes: int = 32
    """Episodes per evaluation."""
    stop_when_solved: bool = False
    """End the run at the first evaluation that makes it solved (``agents.solved``: an
    evaluation of >= 100 episodes and the last >= 100 training episodes both at 90% of the
    env's optimum), before ``steps`` (needs ``eval_every`` and a built-in env's optimum)."""
    threads: int = 1
    """torch intra-op threads."""
    device: str = "cpu"
    """Where the networks and the A2C update run: cpu or cuda (the envs stay on CPU). Where a
    run runs, not what it is: a resume may change it."""
    lockstep: int = 1
    """How many seeds shared the process, trained together as one seed-stacked agent
    (``agents.train_lockstep`` sets it; 1: the run trained alone). Where a run runs, not what
    it is: a resume may change it."""
    log_gradients: bool = False
    """Log HOPG and SHPG estimates of every update into gradients.parquet (needs a shadow
    critic)."""
    log_gradients_ref_every: int = 10
    """With ``log_gradients``: every this many updates, also the cosine to a side-bank reference."""
    log_gradients_ref_episodes: int = 256
    """Episodes of the side bank for the reference gradient of ``log_gradients``."""
    tensorboard: bool = False
    """Also log metrics to TensorBoard under ``<out>/tb`` (needs the tensorboard extra)."""

    @property
    def uses_ais(self) -> bool:
        return self.agent.endswith("-ais")

    @property
    def encoder_shared(self) -> bool:
        return self.uses_ais if self.shared_encoder is None else self.shared_encoder

    def validate(self) -> TrainConfig:
        """Raise :class:`ConfigError` naming the first bad field and its valid values."""
        if self.agent not in AGENTS:
            raise ConfigError(f"unknown agent {self.agent!r}; valid: {', '.join(AGENTS)}")
        if self.device not in DEVICES:
            raise ConfigError(f"unknown device {self.device!r}; valid: {', '.join(DEVICES)}")
        if self.q_estimator not in Q_ESTIMATORS:
            raise ConfigError(
                f"unknown q_estimator {self.q_estimator!r}; valid: {', '.join(Q_ESTIMATORS)}"
            )
        positive = (
            "steps",
            "episodes_per_update",
            "td_n",
            "hidden_size",
            "embed_size",
            "ais_hidden",
            "checkpoint_every",
            "eval_episodes",
            "threads",
            "lockstep",
            "target_update_steps",
            "entropy_steps",
            "log_gradients_ref_every",
            "log_gradients_ref_episodes",
        )
        for name in positive:
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 < self.gamma <= 1.0:
            raise ConfigError(f"gamma must be in (0, 1], got {self.gamma}")
        if not 0.0 <= self.td_lambda <= 1.0:
            raise ConfigError(f"td_lambda must be in [0, 1], got {self.td_lambda}")
        if self.max_episode_steps is not None and self.max_episode_steps < 1:
            raise ConfigError(
                f"max_episode_steps must be >= 1 or null, got {self.max_episode_steps}"
            )
        if any(not 0.0 <= m <= 1.0 for m in self.milestones):
            raise ConfigError(f"milestones must be fractions in [0, 1], got {self.milestones}")
        if self.stop_when_solved and not self.eval_every:
            raise ConfigError(
                "stop_when_solved needs eval_every > 0 (a solve is confirmed by an evaluation)"
            )
        if self.stop_when_solved and self.eval_episodes < MIN_EVAL_EPISODES:
            raise ConfigError(
                f"stop_when_solved needs eval_episodes >= {MIN_EVAL_EPISODES}, "
                f"got {self.eval_episodes}"
            )
        if self.stop_when_solved and solve_threshold(self.env) is None:
            raise ConfigError(
                f"stop_when_solved needs a built-in env with a known optimum, not {self.env!r}"
            )
        if self.log_gradients and not self.shadow_critic:
            raise ConfigError("log_gradients needs shadow_critic=true (both critics are logged)")
        if self.log_gradients and self.agent.startswith("state"):
            raise ConfigError("log_gradients compares V(h) and V(h,s): use sym-ac or asym-ac(-ais)")
        for name in ("actor_lr", "critic_lr", "ais_lr", "actor_eps", "critic_eps", "ais_eps"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.max_grad_norm is not None and not self.max_grad_norm > 0:
            raise ConfigError(f"max_grad_norm must be > 0 or null, got {self.max_grad_norm}")
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """Build from a dict, rejecting unknown keys with the list of valid ones."""
        valid = {f.name: f for f in fields(cls)}
        unknown = sorted(set(data) - set(valid))
        if unknown:
            raise ConfigError(f"unknown config key(s) {unknown}; valid: {', '.join(valid)}")
        values = {}
        for key, value in data.items():
            if key in ("head_sizes", "milestones") and value is not None:
                value = tuple(value)
            values[key] = value
        return cls(**values).validate()

    def replace(self, **changes: Any) -> TrainConfig:
        return TrainConfig.from_dict({**self.to_dict(), **changes})

    def reference_quirks(self) -> TrainConfig:
        """This config with every reference quirk switched back on (for replication)."""
        return self.replace(
            bootstrap_truncation=False,
            detach_ais_targets=False,
            seed_before_init=False,
            time_in_state=False,
            episodes_per_update=1,
            entropy_end=0.1 if self.uses_ais else self.entropy_end,
            advantage_after_critic_step=self.uses_ais,
        )


def env_defaults(env: str) -> dict[str, Any]:
    """The shipped per-env overrides (``agents/configs/<env>.json``); {} for .pomdp files."""
    name = "tabular" if env.endswith(".pomdp") else env
    path = resources.files("agents") / "configs" / f"{name}.json"
    if not path.is_file():
        return {}
    return json.loads(path.read_text())


def parse_override(text: str) -> tuple[str, Any]:
    """``key=value`` with a JSON value (bare words are strings): ``--set critic_lr=3e-4``."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} is not key=value")
    key, raw = text.split("=", 1)
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return key.strip(), value


def read_config_file(path: str) -> dict[str, Any]:
    """The fields in a JSON config file; a clear ConfigError if it cannot be read."""
    try:
        with open(path) as fh:
            return json.load(fh)
    except (OSError, json.JSONDecodeError) as err:
        raise ConfigError(f"cannot read config file {path!r}: {err}") from None


#: The reference implementation's default run length (its code; the dataclass's is shorter).
REFERENCE_STEPS = 2_000_000


def resolve(
    env: str,
    agent: str,
    overrides: dict[str, Any] | None = None,
    config_file: str | None = None,
    reference: bool = False,
) -> TrainConfig:
    """Defaults < per-env JSON < config file < explicit overrides, validated.

    ``reference``: the reference implementation as its code runs: its hyper-parameters (the
    dataclass defaults, which are the reference's: its 1000-step episode cut included, and its
    2M env steps) in place of the per-env JSON, and its quirks
    (:meth:`TrainConfig.reference_quirks`, applied last, over the overrides too). The cap of 100
    that its hyper-parameter search used is ``--set max_episode_steps=100``.
    """
    shipped = {"steps": REFERENCE_STEPS} if reference else env_defaults(env)
    data: dict[str, Any] = {**shipped}
    if config_file is not None:
        data.update(read_config_file(config_file))
    data.update({"env": env, "agent": agent})
    data.update(overrides or {})
    cfg = TrainConfig.from_dict(data)
    return cfg.reference_quirks() if reference else cfg


__all__ = [
    "TrainConfig",
    "ConfigError",
    "AGENTS",
    "AgentName",
    "Q_ESTIMATORS",
    "QEstimator",
    "resolve",
    "env_defaults",
    "parse_override",
]
