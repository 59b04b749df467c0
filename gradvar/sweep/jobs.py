"""One job's folder: the manifest, the job lock, attempt logs, and :func:`run_job`, which every
executor calls (train, measure, write the dataset rows)."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import time
import traceback
from collections.abc import Iterator
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from agents.config import TrainConfig
from agents.io import atomic_write_text, package_version, source_commit
from gradvar.sweep.dataset import drop_foreign_parts, write_parts
from gradvar.sweep.spec import Job, MeasureSpec, SweepError, SweepSpec, expand

MANIFEST = "manifest.json"


MANIFEST_FORMAT = "gradvar-sweep"


_ERROR_LINES = 40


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
            raise SweepError(
                f"{out} holds a sweep of another spec (differs in: "
                f"{', '.join(differ)}); choose another --out, or pass --force to "
                "replace its manifest (jobs both specs share are kept)"
            )
        jobs = expand(spec)
        if old is not None:
            drop_foreign_parts(out, {j.id for j in jobs})
        atomic_write_text(
            path,
            json.dumps(
                {
                    "format": MANIFEST_FORMAT,
                    "version": 1,
                    "spec": spec.to_dict(),
                    "spec_digest": spec.digest(),
                    "package_version": package_version(),
                    "source_commit": source_commit(),
                    "created": _now(),
                    "jobs": [j.to_dict() for j in jobs],
                },
                indent=2,
            ),
        )
    for job in jobs:
        jdir = job_dir(out, job.id)
        jdir.mkdir(parents=True, exist_ok=True)
        if not (jdir / "job.json").exists():
            atomic_write_text(jdir / "job.json", json.dumps(job.to_dict(), indent=2))
        if job.error and not (jdir / "error.txt").exists():
            atomic_write_text(jdir / "error.txt", job.error + "\n")
    return jobs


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
    line = json.dumps(
        {"event": event, "time": _now(), "host": socket.gethostname(), "pid": os.getpid(), **extra}
    )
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
    return {
        "id": job.id,
        "outcome": outcome,
        "error": error,
        "seconds": time.perf_counter() - start,
    }


def run_job(
    sweep_dir: str | os.PathLike, job: dict[str, Any] | Job, device: str | None = None
) -> dict[str, Any]:
    """Run one job to completion in this process: train (resuming), measure, write its rows.

    ``device`` (cpu or cuda) replaces the device of the job's training and measurement configs;
    None keeps theirs. It is where the job runs, not what it is, so the job keeps its id.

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
            run = _train(_train_config(job, device), jdir / "run")
            _measure_and_write(Path(sweep_dir), job, run, device)
        except Exception as err:  # any failure of this job is its own: report it, go on
            return _failed(jdir, job, err, start)
        _finished(jdir, job)
    return _outcome(job, "done", start)


def run_group(
    sweep_dir: str | os.PathLike, jobs: list[dict[str, Any] | Job], device: str | None = None
) -> list[dict[str, Any]]:
    """:func:`run_job` of jobs that differ only in their seed, trained together in this process
    (``agents.train_lockstep``); returns their outcomes in order.

    Each job keeps :func:`run_job`'s bookkeeping (its lock, attempts.jsonl, error.txt, DONE,
    measurement and dataset parts). A failure of the shared training fails every job trained;
    a failing measurement fails its own job only. Jobs whose runs were started apart (their
    checkpoints at different updates, e.g. by a sweep without lockstep) train one by one.
    """
    from agents.lockstep import resumable_together, train_lockstep

    jobs = [j if isinstance(j, Job) else Job.from_dict(j) for j in jobs]
    start = time.perf_counter()
    outcomes: dict[str, dict[str, Any]] = {}
    with contextlib.ExitStack() as locks:
        ready = []
        for job in jobs:
            jdir = job_dir(sweep_dir, job.id)
            if not locks.enter_context(job_lock(jdir)):
                outcomes[job.id] = _outcome(job, "busy", start)
            elif (jdir / "DONE").exists():
                outcomes[job.id] = _outcome(job, "skipped", start)
            elif job.config is None:
                atomic_write_text(jdir / "error.txt", f"{job.error}\n")
                outcomes[job.id] = _outcome(job, "failed", start, job.error)
            else:
                (jdir / "error.txt").unlink(missing_ok=True)
                _log_attempt(jdir, "start")
                ready.append(job)
        runs = [job_dir(sweep_dir, job.id) / "run" for job in ready]
        cfgs = [_train_config(job, device) for job in ready]
        trained = []
        if len(ready) > 1 and resumable_together(runs):
            try:
                train_lockstep(cfgs, runs, resume=True, progress=False)
                trained = list(zip(ready, runs))
            except Exception as err:  # the shared training failed: so did every job of it
                for job, run in zip(ready, runs):
                    outcomes[job.id] = _failed(run.parent, job, err, start)
        else:
            for job, cfg, run in zip(ready, cfgs, runs):
                try:
                    trained.append((job, _train(cfg, run)))
                except Exception as err:
                    outcomes[job.id] = _failed(run.parent, job, err, start)
        for job, run in trained:
            try:
                _measure_and_write(Path(sweep_dir), job, run, device)
            except Exception as err:
                outcomes[job.id] = _failed(run.parent, job, err, start)
                continue
            _finished(run.parent, job)
            outcomes[job.id] = _outcome(job, "done", start)
    return [outcomes[job.id] for job in jobs]


def lockstep_groups(jobs: list[Job], size: int) -> list[list[Job]]:
    """``jobs`` in groups of up to ``size`` that differ only in their seed (env, agent and the
    rest of the config alike), in the order of their first job; a job that cannot train in
    lockstep (no config, gradient logging, tensorboard) is a group of its own.

    Grouping the whole sweep, not only its pending jobs, keeps a group the same across reruns,
    so a killed group resumes with the seeds it had.
    """
    groups: dict[str, list[list[Job]]] = {}
    alone: list[list[Job]] = []
    order: list[tuple[str, int] | list[Job]] = []
    for job in jobs:
        config = job.config
        if config is None or config.get("log_gradients") or config.get("tensorboard"):
            alone.append([job])
            order.append(alone[-1])
            continue
        key = json.dumps(
            {"config": {k: v for k, v in config.items() if k != "seed"}, "measure": job.measure},
            sort_keys=True,
        )
        chunks = groups.setdefault(key, [])
        if not chunks or len(chunks[-1]) == size:
            chunks.append([])
            order.append((key, len(chunks) - 1))
        chunks[-1].append(job)
    return [item if isinstance(item, list) else groups[item[0]][item[1]] for item in order]


def _train_config(job: Job, device: str | None) -> TrainConfig:
    cfg = TrainConfig.from_dict(job.config)
    return cfg.replace(device=device) if device is not None else cfg


def _failed(jdir: Path, job: Job, err: BaseException, start: float) -> dict[str, Any]:
    """Record a failure of ``job`` (error.txt, attempts.jsonl); returns its outcome."""
    text = error_text(err)
    atomic_write_text(jdir / "error.txt", text)
    _log_attempt(jdir, "failed", error=text.splitlines()[0])
    return _outcome(job, "failed", start, text.splitlines()[0])


def _finished(jdir: Path, job: Job) -> None:
    atomic_write_text(jdir / "DONE", json.dumps({"finished": _now(), "id": job.id}))
    _log_attempt(jdir, "finished")


def _train(cfg: TrainConfig, run: Path) -> Path:
    import agents
    from gradvar.measure.training_log import training_hooks

    return agents.train(cfg, run, resume=True, progress=False, hooks=training_hooks(cfg))


def _measure_and_write(out: Path, job: Job, run: Path, device: str | None) -> None:
    """The job's measurement (if its spec asks) of its finished run, then its dataset parts."""
    from gradvar.measure import checkpoint_paths, measure

    jdir = job_dir(out, job.id)
    measured = {}
    if job.measure is not None:
        spec = MeasureSpec.from_dict(job.measure)
        for token, name, mc in spec.measurements(job.env, job.measure_seed):
            if device is not None:
                mc = replace(mc, device=device)
            mdir = jdir / "measure" / name
            # verdict.json is written last: present means this checkpoint's results are whole
            if not (mdir / "verdict.json").exists():
                measure(
                    checkpoint_paths(run, token),
                    mc,
                    mdir,
                    force=True,
                    extra_config={"sweep_job": job.id},
                )
            measured[name] = (token, mdir)
    write_parts(out, job, run, measured)
