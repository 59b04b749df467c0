"""A sweep's spec: the grid of envs x agents x seeds, its overrides and measurements, and
its expansion into jobs with derived seeds and ids (see :mod:`gradvar.sweep`)."""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

import envs
from agents.config import AGENTS, ConfigError, TrainConfig, read_config_file, resolve
from envs.errors import GradvarError
from gradvar.choices import CHECKPOINT_WORDS, is_checkpoint_token, split_list
from gradvar.measure import MeasureConfig, MeasureError, defaults_for
from gradvar.measure.critic_fit import CriticFit

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]


#: Keys of a sweep TOML file.
FILE_KEYS = (
    "envs",
    "agents",
    "seeds",
    "steps",
    "root_seed",
    "overrides",
    "env_overrides",
    "agent_overrides",
    "reference",
    "config",
    "measure",
    "out",
    "executor",
)


#: TrainConfig fields the sweep sets itself for every job.
RESERVED = ("env", "agent", "seed")


#: Measurement settings a spec may change (the seed derives from the root seed).
MEASURE_KEYS = ("checkpoints", "agents", "transitions") + tuple(
    f.name for f in fields(MeasureConfig) if f.name != "seed"
)


class SweepError(ValueError, GradvarError):
    """A sweep spec or sweep folder that cannot be used as asked."""


def env_label(env: str) -> str:
    """An env's name in the dataset: built-in names as they are, ``.pomdp`` paths by stem."""
    return Path(env).stem if str(env).endswith(".pomdp") else str(env)


def _canonical_json(data: Any) -> str:
    return json.dumps(data, sort_keys=True, separators=(",", ":"))


def _digest(data: Any, length: int = 12) -> str:
    return hashlib.sha256(_canonical_json(data).encode()).hexdigest()[:length]


def _check_config_keys(where: str, table: Any) -> dict[str, Any]:
    """A table of TrainConfig overrides, with unknown and reserved keys rejected."""
    if not isinstance(table, dict):
        raise SweepError(f"{where} must be a table of TrainConfig fields, got {table!r}")
    valid = [f.name for f in fields(TrainConfig)]
    unknown = sorted(set(table) - set(valid))
    if unknown:
        raise ConfigError(f"unknown config key(s) {unknown} in {where}; valid: {', '.join(valid)}")
    reserved = sorted(set(table) & set(RESERVED))
    if reserved:
        raise SweepError(
            f"{where} sets {reserved}: the sweep sets env and agent from its lists "
            "and derives every seed from root_seed"
        )
    return dict(table)


def _checkpoint_list(key: str, value: Any) -> tuple[str, ...]:
    """A ``[measure]`` list of checkpoint tokens, without repeats; a bad one is refused."""
    tokens = split_list(value)
    bad = [t for t in tokens if not is_checkpoint_token(t)]
    if not tokens or bad:
        raise SweepError(
            f"measure {key} must be {', '.join(CHECKPOINT_WORDS)} or env steps, got {list(tokens)}"
        )
    return tuple(dict.fromkeys(tokens))


@dataclass(frozen=True)
class MeasureSpec:
    """Which checkpoints of each job to measure, and the measurement settings to change."""

    checkpoints: tuple[str, ...] = ("final",)
    """start, early, mid, final or env steps (see ``gradvar.measure.checkpoint_paths``)."""
    settings: dict[str, Any] = field(default_factory=dict)
    """MeasureConfig fields to change from the env's defaults; ``fit`` is a table of CriticFit."""
    agents: tuple[str, ...] | None = None
    """The agents whose runs are measured; None: every agent of the sweep."""
    transitions: tuple[str, ...] = ()
    """Checkpoints measured a second time with minibatches of transitions (the paper's own
    formula samples transitions), into ``measure/<checkpoint>-transitions``."""

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MeasureSpec:
        """Parse a ``[measure]`` table, naming the valid keys when one is unknown."""
        if not isinstance(data, dict):
            raise SweepError(f"measure must be a table, got {data!r}")
        unknown = sorted(set(data) - set(MEASURE_KEYS))
        if unknown:
            raise SweepError(
                f"unknown measure key(s) {unknown}; valid: {', '.join(MEASURE_KEYS)}"
                " (measurement seeds derive from root_seed)"
            )
        checkpoints = _checkpoint_list("checkpoints", data.get("checkpoints", ["final"]))
        transitions = data.get("transitions", [])
        transitions = _checkpoint_list("transitions", transitions) if transitions else ()
        agents = data.get("agents")
        if agents is not None:
            agents = split_list(agents)
            bad = sorted(set(agents) - set(AGENTS))
            if not agents or bad:
                raise SweepError(
                    f"measure agents must be a list of {', '.join(AGENTS)}, got {list(agents)}"
                )
            agents = tuple(dict.fromkeys(agents))
        settings = {
            k: v for k, v in data.items() if k not in ("checkpoints", "agents", "transitions")
        }
        if transitions and settings.get("unit", "episodes") != "episodes":
            raise SweepError('measure transitions needs unit = "episodes" for the checkpoints')
        fit = settings.get("fit", {})
        valid_fit = [f.name for f in fields(CriticFit)]
        if not isinstance(fit, dict) or set(fit) - set(valid_fit):
            raise SweepError(f"measure.fit must be a table of {', '.join(valid_fit)}, got {fit!r}")
        return cls(checkpoints, settings, agents, transitions)

    def to_dict(self) -> dict[str, Any]:
        agents = {} if self.agents is None else {"agents": list(self.agents)}
        transitions = {"transitions": list(self.transitions)} if self.transitions else {}
        return {"checkpoints": list(self.checkpoints), **agents, **transitions, **self.settings}

    def measurements(self, env: str, seed: int) -> list[tuple[str, str, MeasureConfig]]:
        """Every measurement of one job: (checkpoint token, folder name, its config)."""
        mc = self.config(env, seed)
        per_transition = replace(mc, unit="transitions").validate()
        return [(t, t, mc) for t in self.checkpoints] + [
            (t, f"{t}-transitions", per_transition) for t in self.transitions
        ]

    def measures(self, agent: str) -> bool:
        """Whether the runs of ``agent`` are measured."""
        return self.agents is None or agent in self.agents

    def config(self, env: str, seed: int) -> MeasureConfig:
        """The validated MeasureConfig of one job: the env's defaults, these settings, ``seed``."""
        base, _ = defaults_for(env)
        changes = dict(self.settings)
        fit = changes.pop("fit", {})
        for key in ("batch_sizes", "estimators"):
            if key in changes:
                changes[key] = tuple(changes[key])
        try:
            mc = replace(base, **changes, seed=seed)
        except TypeError as err:
            raise MeasureError(f"bad measure settings: {err}") from None
        if fit:
            mc = replace(mc, fit=replace(mc.fit, **fit))
        return mc.validate()


@dataclass(frozen=True)
class SweepSpec:
    """What a sweep runs: every (env, agent, seed index), with config overrides and measurements.

    Overrides apply in the order: the env's shipped config < ``config`` file < ``steps`` <
    ``overrides`` < ``env_overrides[env]`` < ``agent_overrides[agent]``.
    """

    envs: tuple[str, ...]
    """Env names (``envs.names()``) or ``.pomdp`` paths."""
    agents: tuple[str, ...]
    """Agents (``agents.AGENTS``)."""
    seeds: tuple[int, ...] = (0,)
    """Seed indices (a TOML integer n means 0..n-1); the seeds themselves derive from root_seed."""
    steps: int | None = None
    """Env steps per run; None: each env's shipped config."""
    root_seed: int = 0
    """The one seed every job's seeds derive from."""
    overrides: dict[str, Any] = field(default_factory=dict)
    """TrainConfig fields for every job."""
    env_overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Per env: TrainConfig fields for that env's jobs."""
    agent_overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Per agent: TrainConfig fields for that agent's jobs."""
    reference: bool = False
    """Run as the reference implementation's code does: its hyper-parameters and quirks
    (``gradvar train --reference``)."""
    measure: MeasureSpec | None = None
    """Measurements of every job's checkpoints; None: train only."""

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SweepSpec:
        """Build and check a spec (the keys of a TOML file less ``out`` and ``executor``)."""
        valid = [k for k in FILE_KEYS if k not in ("out", "executor")]
        unknown = sorted(set(data) - set(valid))
        if unknown:
            raise SweepError(f"unknown sweep key(s) {unknown}; valid: {', '.join(FILE_KEYS)}")
        for key in ("envs", "agents"):
            if key not in data:
                raise SweepError(
                    f"a sweep needs {key} (a list, or --{key} a,b on the command line)"
                )
        env_list = _names("envs", data["envs"])
        for env in env_list:
            envs.family(env)  # raises UnknownEnvError naming the valid envs
        agent_list = _names("agents", data["agents"])
        bad = [a for a in agent_list if a not in AGENTS]
        if bad:
            raise SweepError(f"unknown agent(s) {bad}; valid: {', '.join(AGENTS)}")
        seeds = data.get("seeds", 1)
        if isinstance(seeds, bool) or not isinstance(seeds, (int, list)):
            raise SweepError(f"seeds must be a count or a list of seed indices, got {seeds!r}")
        seed_list = tuple(range(seeds)) if isinstance(seeds, int) else tuple(seeds)
        if (
            not seed_list
            or len(set(seed_list)) != len(seed_list)
            or any(not isinstance(s, int) or isinstance(s, bool) or s < 0 for s in seed_list)
        ):
            raise SweepError(f"seeds must be a count >= 1 or distinct indices >= 0, got {seeds!r}")
        steps = data.get("steps")
        if steps is not None and (
            not isinstance(steps, int) or isinstance(steps, bool) or steps < 1
        ):
            raise SweepError(f"steps must be an integer >= 1, got {steps!r}")
        root = data.get("root_seed", 0)
        if not isinstance(root, int) or isinstance(root, bool) or root < 0:
            raise SweepError(f"root_seed must be an integer >= 0, got {root!r}")
        overrides: dict[str, Any] = {}
        if data.get("config") is not None:
            overrides.update(
                _check_config_keys(
                    f"config file {data['config']}", read_config_file(data["config"])
                )
            )
        overrides.update(_check_config_keys("overrides", data.get("overrides", {})))
        per_env = _per_key("env_overrides", data.get("env_overrides", {}), env_list, "envs")
        per_agent = _per_key(
            "agent_overrides", data.get("agent_overrides", {}), agent_list, "agents"
        )
        reference = data.get("reference", False)
        if not isinstance(reference, bool):
            raise SweepError(f"reference must be true or false, got {reference!r}")
        measure = None
        if data.get("measure") is not None:
            measure = MeasureSpec.from_dict(data["measure"])
            for env in env_list:
                measure.config(env, 0)  # every env's measurement must be valid before any runs
        return cls(
            env_list,
            agent_list,
            seed_list,
            steps,
            root,
            overrides,
            per_env,
            per_agent,
            reference,
            measure,
        )

    def to_dict(self) -> dict[str, Any]:
        """The canonical form stored in the manifest (a ``config`` file is already merged in)."""
        return {
            "envs": list(self.envs),
            "agents": list(self.agents),
            "seeds": list(self.seeds),
            "steps": self.steps,
            "root_seed": self.root_seed,
            "overrides": self.overrides,
            "env_overrides": self.env_overrides,
            "agent_overrides": self.agent_overrides,
            "reference": self.reference,
            "measure": self.measure.to_dict() if self.measure else None,
        }

    def digest(self) -> str:
        return _digest(self.to_dict())


def _names(key: str, value: Any) -> tuple[str, ...]:
    if isinstance(value, str):
        value = list(split_list(value))
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise SweepError(f"{key} must be a non-empty list of names, got {value!r}")
    if len(set(value)) != len(value):
        raise SweepError(f"{key} lists a name twice: {value}")
    return tuple(value)


def _per_key(
    where: str, table: Any, allowed: tuple[str, ...], what: str
) -> dict[str, dict[str, Any]]:
    if not isinstance(table, dict):
        raise SweepError(f"{where} must be a table of tables, got {table!r}")
    stray = sorted(set(table) - set(allowed))
    if stray:
        raise SweepError(
            f"{where} names {stray}, which are not in the sweep's {what}: {', '.join(allowed)}"
        )
    return {k: _check_config_keys(f"{where}.{k}", v) for k, v in table.items()}


def load_spec(
    path: str | os.PathLike | None = None,
    changes: dict[str, Any] | None = None,
) -> tuple[SweepSpec, Path | None, dict[str, Any]]:
    """A spec from a TOML file and/or ``changes`` (the command line's flags, which win).

    ``changes`` may hold any spec key; its ``overrides`` and ``measure`` tables are merged into
    the file's rather than replacing them. Returns the sweep spec, the file's ``out`` (or None) and
    its ``[executor]`` table.
    """
    data: dict[str, Any] = {}
    if path is not None:
        try:
            with open(path, "rb") as fh:
                data = tomllib.load(fh)
        except tomllib.TOMLDecodeError as err:
            raise SweepError(f"{path} is not valid TOML: {err}") from None
        unknown = sorted(set(data) - set(FILE_KEYS))
        if unknown:
            raise SweepError(
                f"unknown sweep key(s) {unknown} in {path}; valid: {', '.join(FILE_KEYS)}"
            )
    out = data.pop("out", None)
    executor = data.pop("executor", {})
    if not isinstance(executor, dict):
        raise SweepError(f"executor must be a table, got {executor!r}")
    return (
        SweepSpec.from_dict(_select(data, changes or {})),
        Path(out) if out is not None else None,
        executor,
    )


def _select(data: dict[str, Any], changes: dict[str, Any]) -> dict[str, Any]:
    """The file's ``data`` with the command line's ``changes``. A narrower ``--envs`` or
    ``--agents`` selects from the file: its per-env or per-agent tables of names left out
    are checked against the file's own list (a misspelt name is still an error), then
    dropped, so that a spec with tables for several envs runs one env at a time."""
    data = dict(data)
    for key, names in (("env_overrides", "envs"), ("agent_overrides", "agents")):
        if names not in changes or names not in data or not isinstance(data.get(key), dict):
            continue
        _per_key(key, data[key], _names(names, data[names]), names)
        chosen = set(_names(names, changes[names]))
        data[key] = {k: v for k, v in data[key].items() if k in chosen}
    return _merge(data, changes)


def _merge(base: dict[str, Any], changes: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``changes``, tables merged key by key (so --set adds to [overrides])."""
    merged = dict(base)
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def job_seeds(root_seed: int, env: str, agent: str, index: int) -> tuple[int, int]:
    """(train seed, measurement seed) of one job, 32-bit, from (root seed, env, agent, index)."""
    name = np.frombuffer(hashlib.sha256(f"{env}\0{agent}".encode()).digest()[:16], np.uint32)
    words = np.random.SeedSequence([root_seed, *name.tolist(), index]).generate_state(2)
    return int(words[0]), int(words[1])


@dataclass(frozen=True)
class Job:
    """One run of a sweep (plain data, so that every executor can ship it to a worker)."""

    id: str
    env: str
    agent: str
    seed_index: int
    seed: int
    """The run's TrainConfig.seed (derived from the root seed)."""
    measure_seed: int
    overrides: dict[str, Any]
    reference: bool
    measure: dict[str, Any] | None
    """A MeasureSpec as a dict, or None."""
    config: dict[str, Any] | None
    """The resolved TrainConfig; None when the overrides do not give a valid one."""
    error: str | None = None
    """Why the config did not resolve."""

    @property
    def label(self) -> str:
        return f"{env_label(self.env)} {self.agent} seed {self.seed_index}"

    @property
    def budget(self) -> int:
        return int(self.config["steps"]) if self.config else 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Job:
        return cls(**data)


def select_seed_indices(
    jobs: list[Job], indices: tuple[int, ...], seeds: tuple[int, ...]
) -> list[Job]:
    """The jobs of the seed ``indices`` among a grid whose seed indices are ``seeds``, in order.

    A grid shared between machines runs a few seed indices on each; job ids and seeds do not
    depend on which indices run where, so every machine's export merges into one. An index
    outside the grid is one SweepError naming the valid ones.
    """
    wanted = set(indices)
    bad = sorted(wanted - set(seeds))
    if bad:
        raise SweepError(
            f"--seed-indices {', '.join(map(str, bad))} not in the grid; its seed indices: "
            f"{', '.join(map(str, seeds))}"
        )
    return [job for job in jobs if job.seed_index in wanted]


def expand(spec: SweepSpec) -> list[Job]:
    """Every job of a spec, in env, agent, seed order, with its config resolved.

    A job whose overrides give an invalid config (e.g. a bad value in one env's overrides) is
    kept with its error and reported as failed; when no job resolves, the sweep spec itself is bad
    and the first error is raised.
    """
    jobs = []
    first_error: ConfigError | None = None
    for env in spec.envs:
        for agent in spec.agents:
            for index in spec.seeds:
                seed, measure_seed = job_seeds(spec.root_seed, env, agent, index)
                overrides = {
                    **({"steps": spec.steps} if spec.steps is not None else {}),
                    **spec.overrides,
                    **spec.env_overrides.get(env, {}),
                    **spec.agent_overrides.get(agent, {}),
                }
                measured = spec.measure is not None and spec.measure.measures(agent)
                measure = spec.measure.to_dict() if measured else None
                key = {
                    "env": env,
                    "agent": agent,
                    "seed_index": index,
                    "seed": seed,
                    "measure_seed": measure_seed,
                    "overrides": overrides,
                    "reference": spec.reference,
                    "measure": measure,
                }
                config, error = None, None
                try:
                    cfg = resolve(env, agent, {**overrides, "seed": seed}, reference=spec.reference)
                    config = cfg.to_dict()
                    config = json.loads(json.dumps(config))  # tuples as lists, as in the manifest
                except ConfigError as err:
                    error = f"ConfigError: {err}"
                    first_error = first_error or err
                jobs.append(
                    Job(
                        _digest(key),
                        env,
                        agent,
                        index,
                        seed,
                        measure_seed,
                        overrides,
                        spec.reference,
                        measure,
                        config,
                        error,
                    )
                )
    seeds = [j.seed for j in jobs]
    if len(set(seeds)) != len(seeds):  # about 1e-5 for a 240-job grid; never silently shared
        raise SweepError("two jobs drew the same seed from this root_seed; choose another")
    if first_error is not None and all(j.error for j in jobs):
        raise first_error
    return jobs
