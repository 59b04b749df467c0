"""Sweeps: a grid of envs x agents x seeds of `gradvar train` runs, each optionally measured.

A :class:`SweepSpec` (a TOML file, or the flags of ``gradvar sweep run``) expands into one
:class:`Job` per (env, agent, seed index). The jobs run through an executor of
:mod:`gradvar.executors` (a local process pool, Ray tasks, or SLURM job arrays through submitit);
every executor calls :func:`run_job`, which does all the bookkeeping, so they behave alike.

Layout of a sweep folder ``DIR``::

    DIR/manifest.json                      the spec and every job (id, seeds, resolved config)
    DIR/jobs/<id>/job.json                 the job
    DIR/jobs/<id>/lock                     flock'ed by the process that runs the job
    DIR/jobs/<id>/attempts.jsonl           one line per start and per end of an attempt
    DIR/jobs/<id>/run/                     the training run, exactly as `gradvar train` writes it
    DIR/jobs/<id>/measure/<checkpoint>/    `gradvar measure` results of that checkpoint
    DIR/jobs/<id>/error.txt                the last attempt's exception and traceback tail
    DIR/jobs/<id>/DONE                     written last: the job and its dataset rows are complete
    DIR/dataset/metrics/env=E/agent=A/seed=S/part-<id>.parquet   the run's metrics.parquet rows
    DIR/dataset/measure/env=E/agent=A/seed=S/part-<id>.parquet   measure summary rows

Ids. A job's id is a short hash of what defines it: env, agent, seed index, its derived seeds,
its config overrides, the reference flag and its measurements. It never depends on the folder
or on the rest of the grid, so growing a sweep (more seeds, another env) keeps the ids, and so
the results, of the jobs it already had.

Seeds. Every job's ``TrainConfig.seed`` (and its measurement seed) is drawn from
``numpy.random.SeedSequence([root_seed, hash(env, agent), seed index])``: distinct jobs get
distinct seeds, different agents included (checked at expansion), and the same spec always gives
the same seeds. Inside a run the seed is spawned again into separate env, action and evaluation
streams (``agents.train``), and all env copies of a run draw from the one env stream, so no two
copies, and no two jobs, share random numbers.

States. ``done``: DONE exists. ``running``: some process holds the job's lock (the kernel drops
a flock when its holder dies, SIGKILL included, so a killed sweep leaves no stale lock).
``failed``: error.txt exists. ``pending``: none of these (never started, or interrupted: a
rerun resumes it from its latest checkpoint). A rerun skips done and running jobs and retries
failed ones; a job runs only under its lock, so no job ever runs twice at once.

Dataset. A job's rows are written as whole files, atomically, after its run and measurements
finish, and a rerun replaces the same file, so rows are never lost or duplicated. The
partition ``seed`` is the run's ``TrainConfig.seed`` (as in its ``config.json``); the rows also
hold ``job_id`` and ``seed_index``. Read it with :func:`load_dataset`, which unifies the columns
of all files (jobs of different agents log different losses).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import io
import json
import os
import socket
import time
import traceback
from dataclasses import asdict, dataclass, field, fields, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import pandas as pd

import envs
from agents.checkpoint import atomic_write_parquet, atomic_write_text
from agents.config import AGENTS, ConfigError, TrainConfig, read_config_file, resolve
from agents.train import package_version
from gradvar.critic_fit import CriticFit
from gradvar.measure import MeasureConfig, MeasureError, defaults_for

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "gradvar-sweep"
STATES = ("done", "running", "failed", "pending")
DATASET_KINDS = ("metrics", "measure")
PARTITIONS = ("env", "agent", "seed")
#: Keys of a sweep TOML file.
FILE_KEYS = ("envs", "agents", "seeds", "steps", "root_seed", "overrides", "env_overrides",
             "agent_overrides", "reference", "config", "measure", "out", "executor")
#: TrainConfig fields the sweep sets itself for every job.
RESERVED = ("env", "agent", "seed")
CHECKPOINT_WORDS = ("start", "early", "mid", "final")
#: Measurement settings a spec may change (the seed derives from the root seed).
MEASURE_KEYS = ("checkpoints",) + tuple(f.name for f in fields(MeasureConfig) if f.name != "seed")
_ERROR_LINES = 40


class SweepError(ValueError):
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
        raise SweepError(f"{where} sets {reserved}: the sweep sets env and agent from its lists "
                         "and derives every seed from root_seed")
    return dict(table)


@dataclass(frozen=True)
class MeasureSpec:
    """Which checkpoints of each job to measure, and the measurement settings to change."""

    checkpoints: tuple[str, ...] = ("final",)
    """start, early, mid, final or env steps (see ``gradvar.measure.checkpoint_paths``)."""
    settings: dict[str, Any] = field(default_factory=dict)
    """MeasureConfig fields to change from the env's defaults; ``fit`` is a table of CriticFit."""

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "MeasureSpec":
        """Parse a ``[measure]`` table, naming the valid keys when one is unknown."""
        if not isinstance(data, dict):
            raise SweepError(f"measure must be a table, got {data!r}")
        unknown = sorted(set(data) - set(MEASURE_KEYS))
        if unknown:
            raise SweepError(f"unknown measure key(s) {unknown}; valid: {', '.join(MEASURE_KEYS)}"
                             " (measurement seeds derive from root_seed)")
        checkpoints = data.get("checkpoints", ["final"])
        if isinstance(checkpoints, str):
            checkpoints = [t.strip() for t in checkpoints.split(",") if t.strip()]
        checkpoints = tuple(str(t) for t in checkpoints)
        bad = [t for t in checkpoints if t not in CHECKPOINT_WORDS and not t.isdigit()]
        if not checkpoints or bad:
            raise SweepError(f"measure checkpoints must be {', '.join(CHECKPOINT_WORDS)} or env "
                             f"steps, got {list(checkpoints)}")
        settings = {k: v for k, v in data.items() if k != "checkpoints"}
        fit = settings.get("fit", {})
        valid_fit = [f.name for f in fields(CriticFit)]
        if not isinstance(fit, dict) or set(fit) - set(valid_fit):
            raise SweepError(f"measure.fit must be a table of {', '.join(valid_fit)}, got {fit!r}")
        return cls(tuple(dict.fromkeys(checkpoints)), settings)

    def to_dict(self) -> dict[str, Any]:
        return {"checkpoints": list(self.checkpoints), **self.settings}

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
    def from_dict(cls, data: dict[str, Any]) -> "SweepSpec":
        """Build and check a spec (the keys of a TOML file less ``out`` and ``executor``)."""
        valid = [k for k in FILE_KEYS if k not in ("out", "executor")]
        unknown = sorted(set(data) - set(valid))
        if unknown:
            raise SweepError(f"unknown sweep key(s) {unknown}; valid: {', '.join(FILE_KEYS)}")
        for key in ("envs", "agents"):
            if key not in data:
                raise SweepError(f"a sweep needs {key} (a list, or --{key} a,b on the command line)")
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
        if (not seed_list or len(set(seed_list)) != len(seed_list)
                or any(not isinstance(s, int) or isinstance(s, bool) or s < 0 for s in seed_list)):
            raise SweepError(f"seeds must be a count >= 1 or distinct indices >= 0, got {seeds!r}")
        steps = data.get("steps")
        if steps is not None and (not isinstance(steps, int) or isinstance(steps, bool)
                                  or steps < 1):
            raise SweepError(f"steps must be an integer >= 1, got {steps!r}")
        root = data.get("root_seed", 0)
        if not isinstance(root, int) or isinstance(root, bool) or root < 0:
            raise SweepError(f"root_seed must be an integer >= 0, got {root!r}")
        overrides: dict[str, Any] = {}
        if data.get("config") is not None:
            overrides.update(_check_config_keys(f"config file {data['config']}",
                                                read_config_file(data["config"])))
        overrides.update(_check_config_keys("overrides", data.get("overrides", {})))
        per_env = _per_key("env_overrides", data.get("env_overrides", {}), env_list, "envs")
        per_agent = _per_key("agent_overrides", data.get("agent_overrides", {}), agent_list,
                             "agents")
        reference = data.get("reference", False)
        if not isinstance(reference, bool):
            raise SweepError(f"reference must be true or false, got {reference!r}")
        measure = None
        if data.get("measure") is not None:
            measure = MeasureSpec.from_dict(data["measure"])
            for env in env_list:
                measure.config(env, 0)  # every env's measurement must be valid before any runs
        return cls(env_list, agent_list, seed_list, steps, root, overrides, per_env, per_agent,
                   reference, measure)

    def to_dict(self) -> dict[str, Any]:
        """The canonical form stored in the manifest (a ``config`` file is already merged in)."""
        return {"envs": list(self.envs), "agents": list(self.agents), "seeds": list(self.seeds),
                "steps": self.steps, "root_seed": self.root_seed, "overrides": self.overrides,
                "env_overrides": self.env_overrides, "agent_overrides": self.agent_overrides,
                "reference": self.reference,
                "measure": self.measure.to_dict() if self.measure else None}

    def digest(self) -> str:
        return _digest(self.to_dict())


def _names(key: str, value: Any) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [v.strip() for v in value.split(",") if v.strip()]
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise SweepError(f"{key} must be a non-empty list of names, got {value!r}")
    if len(set(value)) != len(value):
        raise SweepError(f"{key} lists a name twice: {value}")
    return tuple(value)


def _per_key(where: str, table: Any, allowed: tuple[str, ...], what: str
             ) -> dict[str, dict[str, Any]]:
    if not isinstance(table, dict):
        raise SweepError(f"{where} must be a table of tables, got {table!r}")
    stray = sorted(set(table) - set(allowed))
    if stray:
        raise SweepError(f"{where} names {stray}, which are not in the sweep's {what}: "
                         f"{', '.join(allowed)}")
    return {k: _check_config_keys(f"{where}.{k}", v) for k, v in table.items()}


def load_spec(path: str | os.PathLike | None = None, changes: dict[str, Any] | None = None,
              ) -> tuple[SweepSpec, Path | None, dict[str, Any]]:
    """A spec from a TOML file and/or ``changes`` (the command line's flags, which win).

    ``changes`` may hold any spec key; its ``overrides`` and ``measure`` tables are merged into
    the file's rather than replacing them. Returns the spec, the file's ``out`` (or None) and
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
            raise SweepError(f"unknown sweep key(s) {unknown} in {path}; valid: "
                             f"{', '.join(FILE_KEYS)}")
    out = data.pop("out", None)
    executor = data.pop("executor", {})
    if not isinstance(executor, dict):
        raise SweepError(f"executor must be a table, got {executor!r}")
    return (SweepSpec.from_dict(_merge(data, changes or {})),
            Path(out) if out is not None else None, executor)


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
    def from_dict(cls, data: dict[str, Any]) -> "Job":
        return cls(**data)


def expand(spec: SweepSpec) -> list[Job]:
    """Every job of a spec, in env, agent, seed order, with its config resolved.

    A job whose overrides give an invalid config (e.g. a bad value in one env's overrides) is
    kept with its error and reported as failed; when no job resolves, the spec itself is bad
    and the first error is raised.
    """
    jobs = []
    first_error: ConfigError | None = None
    for env in spec.envs:
        for agent in spec.agents:
            for index in spec.seeds:
                seed, measure_seed = job_seeds(spec.root_seed, env, agent, index)
                overrides = {**({"steps": spec.steps} if spec.steps is not None else {}),
                             **spec.overrides, **spec.env_overrides.get(env, {}),
                             **spec.agent_overrides.get(agent, {})}
                measure = spec.measure.to_dict() if spec.measure else None
                key = {"env": env, "agent": agent, "seed_index": index, "seed": seed,
                       "measure_seed": measure_seed, "overrides": overrides,
                       "reference": spec.reference, "measure": measure}
                config, error = None, None
                try:
                    cfg = resolve(env, agent, {**overrides, "seed": seed},
                                  reference=spec.reference)
                    config = cfg.to_dict()
                    config = json.loads(json.dumps(config))  # tuples as lists, as in the manifest
                except ConfigError as err:
                    error = f"ConfigError: {err}"
                    first_error = first_error or err
                jobs.append(Job(_digest(key), env, agent, index, seed, measure_seed, overrides,
                                spec.reference, measure, config, error))
    seeds = [j.seed for j in jobs]
    if len(set(seeds)) != len(seeds):  # about 1e-5 for a 240-job grid; never silently shared
        raise SweepError("two jobs drew the same seed from this root_seed; choose another")
    if first_error is not None and all(j.error for j in jobs):
        raise first_error
    return jobs


def job_dir(sweep_dir: str | os.PathLike, job_id: str) -> Path:
    return Path(sweep_dir) / "jobs" / job_id


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def read_manifest(sweep_dir: str | os.PathLike) -> dict[str, Any]:
    """The manifest of a sweep folder (raises :class:`SweepError` where there is none)."""
    path = Path(sweep_dir) / MANIFEST
    if not path.is_file():
        raise SweepError(f"{sweep_dir} holds no sweep ({MANIFEST} not found)")
    data = json.loads(path.read_text())
    if data.get("format") != MANIFEST_FORMAT:
        raise SweepError(f"{path} is not a gradvar sweep manifest")
    return data


def manifest_jobs(sweep_dir: str | os.PathLike) -> list[Job]:
    return [Job.from_dict(j) for j in read_manifest(sweep_dir)["jobs"]]


def prepare(spec: SweepSpec, sweep_dir: str | os.PathLike, force: bool = False) -> list[Job]:
    """Expand ``spec`` into ``sweep_dir``: write the manifest and each job's folder.

    A folder whose manifest holds another spec is refused unless ``force``; then the manifest is
    replaced and dataset files of jobs the new spec lacks are removed (their run folders stay),
    so the dataset always holds exactly the manifest's jobs.
    """
    out = Path(sweep_dir).resolve()
    path = out / MANIFEST
    old = read_manifest(out) if path.exists() else None
    if old is not None and old["spec_digest"] == spec.digest():
        # the configs as resolved when the sweep began, so that a rerun resumes what it started
        # even if the shipped per-env defaults have changed since
        jobs = [Job.from_dict(j) for j in old["jobs"]]
    else:
        if old is not None and not force:
            new = spec.to_dict()
            differ = sorted(k for k in new if old["spec"].get(k) != new[k])
            raise SweepError(f"{out} holds a sweep of another spec (differs in: "
                             f"{', '.join(differ)}); choose another --out, or pass --force to "
                             "replace its manifest (jobs both specs share are kept)")
        jobs = expand(spec)
        if old is not None:
            _drop_foreign_parts(out, {j.id for j in jobs})
        atomic_write_text(path, json.dumps({
            "format": MANIFEST_FORMAT, "version": 1, "spec": spec.to_dict(),
            "spec_digest": spec.digest(), "package_version": package_version(),
            "created": _now(), "jobs": [j.to_dict() for j in jobs]}, indent=2))
    for job in jobs:
        jdir = job_dir(out, job.id)
        jdir.mkdir(parents=True, exist_ok=True)
        if not (jdir / "job.json").exists():
            atomic_write_text(jdir / "job.json", json.dumps(job.to_dict(), indent=2))
        if job.error and not (jdir / "error.txt").exists():
            atomic_write_text(jdir / "error.txt", job.error + "\n")
    return jobs


def _drop_foreign_parts(out: Path, keep: set[str]) -> None:
    for part in (out / "dataset").rglob("part-*.parquet"):
        if part.stem.removeprefix("part-") not in keep:
            part.unlink()


def _try_flock(fd: int, wait_s: float) -> bool:
    deadline = time.monotonic() + wait_s
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return True
        except BlockingIOError:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.05)


@contextlib.contextmanager
def job_lock(jdir: Path, wait_s: float = 2.0) -> Iterator[bool]:
    """Hold the job's exclusive lock inside the block; yields False if another process has it.

    It waits up to ``wait_s`` because :func:`is_running` takes the lock for an instant to probe.
    """
    jdir.mkdir(parents=True, exist_ok=True)
    fd = os.open(jdir / "lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        yield _try_flock(fd, wait_s)
    finally:
        os.close(fd)  # closing the last descriptor releases the flock


def is_running(jdir: Path) -> bool:
    """Whether some process holds the job's lock now."""
    if not (jdir / "lock").exists():
        return False
    fd = os.open(jdir / "lock", os.O_RDWR)
    try:
        return not _try_flock(fd, 0.0)
    finally:
        os.close(fd)


def _log_attempt(jdir: Path, event: str, **extra: Any) -> None:
    line = json.dumps({"event": event, "time": _now(), "host": socket.gethostname(),
                       "pid": os.getpid(), **extra})
    with open(jdir / "attempts.jsonl", "a") as fh:
        fh.write(line + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def attempts(jdir: Path) -> list[dict[str, Any]]:
    """The start and end events of a job's attempts, oldest first."""
    path = jdir / "attempts.jsonl"
    if not path.exists():
        return []
    # a kill can cut the last line short; such a line says nothing
    out = []
    for line in path.read_text().splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            out.append(json.loads(line))
    return out


def error_text(err: BaseException) -> str:
    """``Type: message``, a blank line, then the traceback's tail."""
    lines = "".join(traceback.format_exception(type(err), err, err.__traceback__)).splitlines()
    first = f"{type(err).__name__}: {err}".splitlines()[0] if str(err) else type(err).__name__
    return first + "\n\n" + "\n".join(lines[-_ERROR_LINES:]) + "\n"


def record_failure(sweep_dir: str | os.PathLike, job: Job, text: str) -> None:
    """Mark a job failed from outside it (e.g. its worker process died), unless it finished."""
    jdir = job_dir(sweep_dir, job.id)
    if not (jdir / "DONE").exists() and not is_running(jdir):
        atomic_write_text(jdir / "error.txt", text)


def _outcome(job: Job, outcome: str, start: float, error: str | None = None) -> dict[str, Any]:
    return {"id": job.id, "outcome": outcome, "error": error,
            "seconds": time.perf_counter() - start}


def run_job(sweep_dir: str | os.PathLike, job: dict[str, Any] | Job) -> dict[str, Any]:
    """Run one job to completion in this process: train (resuming), measure, write its rows.

    The entry point of every executor. It never raises for a failing job: the error goes to the
    job's error.txt and the returned outcome (``{"id", "outcome", "error", "seconds"}`` with
    outcome ``done``, ``skipped`` (already done), ``busy`` (another process runs it) or
    ``failed``), so that one failure never stops the other jobs.
    """
    job = job if isinstance(job, Job) else Job.from_dict(job)
    start = time.perf_counter()
    jdir = job_dir(sweep_dir, job.id)
    with job_lock(jdir) as held:
        if not held:
            return _outcome(job, "busy", start)
        if (jdir / "DONE").exists():
            return _outcome(job, "skipped", start)
        if job.config is None:
            atomic_write_text(jdir / "error.txt", f"{job.error}\n")
            return _outcome(job, "failed", start, job.error)
        (jdir / "error.txt").unlink(missing_ok=True)
        _log_attempt(jdir, "start")
        try:
            _train_and_measure(Path(sweep_dir), job, jdir)
        except Exception as err:  # any failure of this job is its own: report it, go on
            text = error_text(err)
            atomic_write_text(jdir / "error.txt", text)
            _log_attempt(jdir, "failed", error=text.splitlines()[0])
            return _outcome(job, "failed", start, text.splitlines()[0])
        atomic_write_text(jdir / "DONE", json.dumps({"finished": _now(), "id": job.id}))
        _log_attempt(jdir, "finished")
    return _outcome(job, "done", start)


def _train_and_measure(out: Path, job: Job, jdir: Path) -> None:
    import agents
    from gradvar.measure import checkpoint_paths, measure
    from gradvar.training_log import training_hooks

    cfg = TrainConfig.from_dict(job.config)
    run = agents.train(cfg, jdir / "run", resume=True, progress=False,
                       hooks=training_hooks(cfg))
    measured = {}
    if job.measure is not None:
        spec = MeasureSpec.from_dict(job.measure)
        mc = spec.config(job.env, job.measure_seed)
        for token in spec.checkpoints:
            mdir = jdir / "measure" / token
            # verdict.json is written last: present means this checkpoint's results are whole
            if not (mdir / "verdict.json").exists():
                measure(checkpoint_paths(run, token), mc, mdir, force=True,
                        extra_config={"sweep_job": job.id})
            measured[token] = mdir
    _write_parts(out, job, run, measured)


def _partition(out: Path, kind: str, job: Job) -> Path:
    return (out / "dataset" / kind / f"env={env_label(job.env)}" / f"agent={job.agent}"
            / f"seed={job.seed}")


def _part_frame(frame: pd.DataFrame, job: Job) -> pd.DataFrame:
    frame = frame.drop(columns=[c for c in PARTITIONS if c in frame.columns])
    frame.insert(0, "job_id", job.id)
    frame.insert(1, "seed_index", job.seed_index)
    return frame


def _write_parts(out: Path, job: Job, run: Path, measured: dict[str, Path]) -> None:
    name = f"part-{job.id}.parquet"
    for kind in DATASET_KINDS:  # temporary files of an attempt killed while writing
        for stale in _partition(out, kind, job).glob(f".{name}.*.tmp"):
            stale.unlink()
    metrics = _part_frame(pd.read_parquet(run / "metrics.parquet"), job)
    atomic_write_parquet(_partition(out, "metrics", job) / name, metrics)
    if measured:
        summary = pd.concat([pd.read_parquet(d / "summary.parquet").assign(checkpoint=token)
                             for token, d in measured.items()], ignore_index=True)
        atomic_write_parquet(_partition(out, "measure", job) / name, _part_frame(summary, job))


def load_dataset(sweep_dir: str | os.PathLike, kind: str = "metrics") -> pd.DataFrame:
    """All jobs' rows of one dataset (``metrics`` or ``measure``), with env, agent, seed columns.

    Unlike a bare ``pandas.read_parquet`` of the folder, which takes the first file's columns,
    this unifies the columns of every file (missing ones are null).
    """
    import pyarrow as pa
    import pyarrow.dataset as ds

    if kind not in DATASET_KINDS:
        raise SweepError(f"unknown dataset {kind!r}; valid: {', '.join(DATASET_KINDS)}")
    path = Path(sweep_dir) / "dataset" / kind
    if not path.is_dir() or not any(path.rglob("part-*.parquet")):
        return pd.DataFrame({"env": pd.Series(dtype=str), "agent": pd.Series(dtype=str),
                             "seed": pd.Series(dtype="int64")})
    partitioning = ds.partitioning(pa.schema([("env", pa.string()), ("agent", pa.string()),
                                              ("seed", pa.int64())]), flavor="hive")
    probe = ds.dataset(path, format="parquet", partitioning=partitioning)
    schema = pa.unify_schemas([f.physical_schema for f in probe.get_fragments()]
                              + [partitioning.schema], promote_options="permissive")
    frame = ds.dataset(path, format="parquet", partitioning=partitioning,
                       schema=schema).to_table().to_pandas()
    order = list(PARTITIONS) + [c for c in frame.columns if c not in PARTITIONS]
    return (frame[order].sort_values(["env", "agent", "seed", "job_id"], kind="stable")
            .reset_index(drop=True))


@dataclass
class JobStatus:
    """Where one job stands."""

    job: Job
    state: str
    """One of :data:`STATES`."""
    env_steps: int
    """Env steps of the run's last checkpoint (the budget once done)."""
    attempts: int
    """Attempts started so far."""
    error: str | None
    """First line of error.txt for failed jobs."""


def _steps_done(run: Path) -> int:
    done = run / "DONE"
    if done.exists():
        with contextlib.suppress(json.JSONDecodeError, KeyError):
            return int(json.loads(done.read_text())["env_steps"])
    if (run / "metrics.parquet").exists():
        # one read of the bytes: the file is replaced atomically, so one open sees one whole
        # version; parquet's reader looks the path up more than once (size, then bytes), and a
        # replace in between made a running job read as 0 steps
        with contextlib.suppress(Exception):
            data = io.BytesIO((run / "metrics.parquet").read_bytes())
            steps = pd.read_parquet(data, columns=["env_steps"])["env_steps"]
            return int(steps.max()) if len(steps) else 0
    return 0


def job_status(sweep_dir: str | os.PathLike, job: Job) -> JobStatus:
    """The state of one job, read from its folder."""
    jdir = job_dir(sweep_dir, job.id)
    starts = sum(a["event"] == "start" for a in attempts(jdir))
    if (jdir / "DONE").exists():
        state = "done"
    elif is_running(jdir):
        state = "running"
    elif (jdir / "error.txt").exists():
        state = "failed"
    else:
        state = "pending"
    error = None
    if state == "failed":
        text = (jdir / "error.txt").read_text().strip()
        error = text.splitlines()[0] if text else "failed (error.txt is empty)"
    return JobStatus(job, state, min(_steps_done(jdir / "run"), job.budget), starts, error)


def sweep_status(sweep_dir: str | os.PathLike) -> list[JobStatus]:
    """Every job of the sweep in ``sweep_dir`` with its state."""
    return [job_status(sweep_dir, job) for job in manifest_jobs(sweep_dir)]


def counts(statuses: list[JobStatus]) -> dict[str, int]:
    return {s: sum(st.state == s for st in statuses) for s in STATES}


def format_status(sweep_dir: str | os.PathLike, statuses: list[JobStatus],
                  bar_width: int = 30) -> str:
    """The status table: counts, an env-step progress bar, one line per job, failed jobs' errors."""
    n = counts(statuses)
    total = sum(s.job.budget for s in statuses)
    done = sum(s.env_steps for s in statuses)
    frac = done / total if total else 1.0
    fill = round(frac * bar_width)
    lines = [f"sweep {sweep_dir}: {len(statuses)} jobs: "
             + ", ".join(f"{n[s]} {s}" for s in STATES),
             f"[{'#' * fill}{'.' * (bar_width - fill)}] {frac:4.0%} of {total:,} env steps", ""]
    rows = [("id", "env", "agent", "seed", "state", "env steps", "tries", "error")]
    for s in statuses:
        steps = f"{s.env_steps:,}/{s.job.budget:,}" if s.job.budget else "-"
        err = s.error or ""
        rows.append((s.job.id, env_label(s.job.env), s.job.agent, str(s.job.seed_index), s.state,
                     steps, str(s.attempts), err if len(err) <= 60 else err[:57] + "..."))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]) - 1)]
    for r in rows:
        lines.append(("  ".join(c.ljust(w) for c, w in zip(r, widths)) + "  " + r[-1]).rstrip())
    failed = [s for s in statuses if s.state == "failed"]
    if failed:
        lines += ["", "failed jobs (full traceback in jobs/<id>/error.txt):"]
        lines += [f"  {s.job.id} ({s.job.label}): {s.error}" for s in failed]
    return "\n".join(lines).rstrip()


def resolve_sweep_dir(target: str | os.PathLike) -> Path:
    """A sweep folder, given either the folder or the TOML spec whose ``out`` it is."""
    target = Path(target)
    if target.is_dir():
        return target
    if target.is_file():
        _, out, _ = load_spec(target)
        if out is None:
            raise SweepError(f"{target} sets no out folder; give the sweep folder instead")
        return out
    raise FileNotFoundError(f"no sweep folder or spec at {target}")


def run_jobs(sweep_dir: str | os.PathLike, jobs: list[Job], options: Any,
             report: Callable[[Job, dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Run every job of a prepared sweep that is not done through the executor ``options``.

    ``options`` is a :class:`gradvar.executors.ExecutorOptions`; ``report`` is called with each
    job and its outcome as it ends (done jobs are reported as ``skipped`` at once). Jobs running
    elsewhere (their lock is held) are left to that process and reported as ``busy``. Returns
    the outcomes; a SLURM submission that does not wait returns only those of unsubmitted jobs.
    """
    from gradvar import executors  # executors import run_job from this module

    out = Path(sweep_dir).resolve()
    report = report or (lambda job, outcome: None)
    outcomes, todo = [], []
    for job in jobs:
        jdir = job_dir(out, job.id)
        if (jdir / "DONE").exists():
            outcome = {"id": job.id, "outcome": "skipped", "error": None, "seconds": 0.0}
        elif is_running(jdir):
            outcome = {"id": job.id, "outcome": "busy", "error": None, "seconds": 0.0}
        elif job.config is None:
            outcome = {"id": job.id, "outcome": "failed", "error": job.error, "seconds": 0.0}
        else:
            todo.append(job)
            continue
        outcomes.append(outcome)
        report(job, outcome)
    if todo:
        outcomes += executors.execute(out, todo, options, report)
    return outcomes
