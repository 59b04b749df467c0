"""What every executor shares: the options, the worker's thread setup, optional imports and the
outcome of a job whose worker died."""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from agents.device import DEVICES
from gradvar.sweep.jobs import error_text, record_failure
from gradvar.sweep.spec import Job, SweepError

EXECUTORS = ("local", "ray", "slurm")


SUBMITIT_CLUSTERS = ("slurm", "local", "debug")


Report = Callable[[Job, dict[str, Any]], None]


def cores() -> int:
    """CPU cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


@dataclass
class ExecutorOptions:
    """How to run a sweep's jobs (the ``[executor]`` table of a spec, or flags)."""

    kind: str = "local"
    """local (process pool), ray (Ray tasks) or slurm (job arrays through submitit)."""
    workers: int | None = None
    """local: worker processes (default: the cores); ray: CPUs of a Ray instance started here."""
    address: str | None = None
    """ray: the cluster to join (``auto``, ``host:port``, ``ray://...``); None: start one here."""
    partition: str | None = None
    """slurm: the partition."""
    time: int = 1440
    """slurm: minutes per job; a job that runs out is requeued and resumes from its checkpoint."""
    array_parallelism: int | None = None
    """slurm: at most this many array tasks at once."""
    cpus_per_task: int = 1
    """ray and slurm: CPUs per job (match the jobs' ``threads``)."""
    mem_gb: float | None = None
    """slurm: memory per job."""
    cluster: str = "slurm"
    """slurm: submitit's cluster; ``local`` runs the array as local processes (for testing)."""
    wait: bool = False
    """slurm: wait for the array to finish (local and ray always wait)."""
    device: str | None = None
    """cpu or cuda: where every job trains and measures (ray and slurm then ask one GPU per
    job); None: each job's own config (cpu by default). Not part of a job's id, so a sweep can
    be continued on another device."""
    lockstep: int = 1
    """local: train up to this many jobs that differ only in their seed in one process, as one
    seed-stacked agent (``agents.train_lockstep``); 1: one process per job. Not part of a job's
    id either."""

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ExecutorOptions:
        valid = [f.name for f in fields(cls)]
        unknown = sorted(set(data) - set(valid))
        if unknown:
            raise SweepError(f"unknown executor key(s) {unknown}; valid: {', '.join(valid)}")
        return cls(**data).validate()

    def validate(self) -> ExecutorOptions:
        if self.kind not in EXECUTORS:
            raise SweepError(f"unknown executor {self.kind!r}; valid: {', '.join(EXECUTORS)}")
        if self.cluster not in SUBMITIT_CLUSTERS:
            raise SweepError(
                f"unknown submitit cluster {self.cluster!r}; valid: {', '.join(SUBMITIT_CLUSTERS)}"
            )
        if self.device is not None and self.device not in DEVICES:
            raise SweepError(f"unknown device {self.device!r}; valid: {', '.join(DEVICES)}")
        if self.lockstep != 1 and self.kind != "local":
            raise SweepError(f"lockstep runs with the local executor only, not {self.kind}")
        for name in ("workers", "array_parallelism", "cpus_per_task", "time", "lockstep"):
            value = getattr(self, name)
            if value is not None and int(value) < 1:
                raise SweepError(f"executor {name} must be >= 1, got {value}")
        return self


def optional_import(module: str, extra: str):
    try:
        return importlib.import_module(module)
    except ImportError:
        raise SweepError(
            f'the {extra} executor needs {module}: pip install "gradvar[{extra}]"'
        ) from None


def crashed_outcome(sweep_dir: Path, job: Job, err: BaseException) -> dict[str, Any]:
    """The outcome of a job whose worker died or whose task the engine could not run."""
    text = f"no result from the executor (did a worker process die?): {error_text(err)}"
    record_failure(sweep_dir, job, text)
    return {"id": job.id, "outcome": "failed", "error": text.splitlines()[0], "seconds": 0.0}


def init_worker() -> None:
    # one torch thread per worker: N workers on N cores, none oversubscribed
    import torch

    torch.set_num_threads(1)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set in this process
        pass
