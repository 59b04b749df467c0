"""Where a sweep's jobs run: a local process pool, Ray tasks, or SLURM job arrays via submitit.

Every executor runs :func:`gradvar.sweep.run_job` once per job and hands its outcome to the
``report`` callback; the job folder's lock, resume from checkpoints and the dataset writes all
live in ``run_job``, so the executors only place work. Ray and submitit are optional extras
(``pip install "gradvar[ray]"`` / ``"gradvar[slurm]"``).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import importlib
import multiprocessing
import os
import signal
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Callable

from gradvar.sweep import Job, SweepError, error_text, record_failure, run_job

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

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ExecutorOptions":
        valid = [f.name for f in fields(cls)]
        unknown = sorted(set(data) - set(valid))
        if unknown:
            raise SweepError(f"unknown executor key(s) {unknown}; valid: {', '.join(valid)}")
        return cls(**data).validate()

    def validate(self) -> "ExecutorOptions":
        if self.kind not in EXECUTORS:
            raise SweepError(f"unknown executor {self.kind!r}; valid: {', '.join(EXECUTORS)}")
        if self.cluster not in SUBMITIT_CLUSTERS:
            raise SweepError(f"unknown submitit cluster {self.cluster!r}; valid: "
                             f"{', '.join(SUBMITIT_CLUSTERS)}")
        for name in ("workers", "array_parallelism", "cpus_per_task", "time"):
            value = getattr(self, name)
            if value is not None and int(value) < 1:
                raise SweepError(f"executor {name} must be >= 1, got {value}")
        return self


def _optional(module: str, extra: str):
    try:
        return importlib.import_module(module)
    except ImportError:
        raise SweepError(f"the {extra} executor needs {module}: pip install \"gradvar[{extra}]\""
                         ) from None


def _crashed(sweep_dir: Path, job: Job, err: BaseException) -> dict[str, Any]:
    """The outcome of a job whose worker died or whose task the engine could not run."""
    text = f"no result from the executor (did a worker process die?): {error_text(err)}"
    record_failure(sweep_dir, job, text)
    return {"id": job.id, "outcome": "failed", "error": text.splitlines()[0], "seconds": 0.0}


def execute(sweep_dir: Path, jobs: list[Job], options: ExecutorOptions, report: Report
            ) -> list[dict[str, Any]]:
    """Run ``jobs`` with the executor ``options.kind``; returns their outcomes."""
    options.validate()
    if options.kind == "local":
        return run_local(sweep_dir, jobs, options.workers or cores(), report)
    if options.kind == "ray":
        return run_ray(sweep_dir, jobs, options, report)
    return run_slurm(sweep_dir, jobs, options, report)


def _die_with(parent: int) -> None:
    """Linux: have the kernel SIGTERM this worker when the sweep process dies, however it dies.

    Without it, a driver that is killed alone (a scheduler's SIGKILL, ``kill PID``) leaves its
    pool workers training to the end of their jobs. A worker's job resumes from its latest
    checkpoint on the next sweep, so being terminated loses at most that much work.
    """
    if not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    pr_set_pdeathsig = 1
    libc.prctl(pr_set_pdeathsig, signal.SIGTERM)
    if os.getppid() != parent:  # it died before the prctl: nobody would signal us
        os.kill(os.getpid(), signal.SIGTERM)


def _init_worker() -> None:
    # one torch thread per worker: N workers on N cores, none oversubscribed
    import torch

    torch.set_num_threads(1)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set in this process
        pass


def _init_pool_worker(parent: int) -> None:
    _die_with(parent)
    _init_worker()


def run_local(sweep_dir: Path, jobs: list[Job], workers: int, report: Report
              ) -> list[dict[str, Any]]:
    """A pool of ``workers`` processes on this machine, started with spawn (torch and fork do
    not mix), each with one torch thread."""
    outcomes = []
    context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=max(1, min(workers, len(jobs))), mp_context=context,
                               initializer=_init_pool_worker, initargs=(os.getpid(),))
    try:
        futures = {pool.submit(run_job, str(sweep_dir), job.to_dict()): job for job in jobs}
        for future in as_completed(futures):
            job = futures[future]
            try:
                outcome = future.result()
            except Exception as err:  # the worker died (e.g. the OOM killer): BrokenProcessPool
                outcome = _crashed(sweep_dir, job, err)
            outcomes.append(outcome)
            report(job, outcome)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return outcomes


def run_ray(sweep_dir: Path, jobs: list[Job], options: ExecutorOptions, report: Report
            ) -> list[dict[str, Any]]:
    """One Ray task per job (``num_cpus=cpus_per_task``) on the cluster at ``options.address``,
    or on a Ray instance started here with ``workers`` CPUs. The sweep folder must be on a
    filesystem every node sees, and gradvar installed on every node."""
    ray = _optional("ray", "ray")
    started = not ray.is_initialized()
    if started:
        if options.address:
            ray.init(address=options.address)
        else:
            ray.init(num_cpus=options.workers or cores(), include_dashboard=False)
    try:
        # a task whose worker dies is retried: the job resumes from its latest checkpoint
        task = ray.remote(num_cpus=options.cpus_per_task, max_retries=2)(run_job)
        pending = {task.options(name=f"gradvar-sweep-{job.id}").remote(str(sweep_dir),
                                                                         job.to_dict()): job
                   for job in jobs}
        outcomes = []
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            job = pending.pop(ready[0])
            try:
                outcome = ray.get(ready[0])
            except Exception as err:  # RayTaskError, WorkerCrashedError, ...
                outcome = _crashed(sweep_dir, job, err)
            outcomes.append(outcome)
            report(job, outcome)
        return outcomes
    finally:
        if started:
            ray.shutdown()


class SubmititTask:
    """What submitit runs for one job. It has a ``checkpoint`` method, so when SLURM preempts
    the job or its time runs out submitit requeues it; the requeued job resumes the run from
    its latest checkpoint, so resubmitting the same call is all a requeue needs."""

    def __init__(self, sweep_dir: str):
        self.sweep_dir = sweep_dir

    def __call__(self, job: dict[str, Any]) -> dict[str, Any]:
        _init_worker()
        return run_job(self.sweep_dir, job)

    def checkpoint(self, job: dict[str, Any]):
        from submitit.helpers import DelayedSubmission

        return DelayedSubmission(self, job)


def run_slurm(sweep_dir: Path, jobs: list[Job], options: ExecutorOptions, report: Report
              ) -> list[dict[str, Any]]:
    """One SLURM job array (through submitit) with a task per job; logs in ``DIR/slurm/``.

    Without ``options.wait`` it returns right after submitting (``gradvar sweep status`` follows
    the jobs); with it, it polls until every task has ended.
    """
    submitit = _optional("submitit", "slurm")
    try:
        executor = submitit.AutoExecutor(folder=Path(sweep_dir) / "slurm",
                                         cluster=options.cluster)
    except RuntimeError as err:  # submitit's word when this machine has no SLURM
        raise SweepError(f"slurm executor: {err} (--submitit-cluster local runs the array as "
                         "local processes)") from None
    params: dict[str, Any] = {"name": "gradvar-sweep", "timeout_min": options.time,
                              "cpus_per_task": options.cpus_per_task}
    if options.mem_gb is not None:
        params["mem_gb"] = options.mem_gb
    if options.partition is not None:
        params["slurm_partition"] = options.partition
    if options.array_parallelism is not None:
        params["slurm_array_parallelism"] = options.array_parallelism
    executor.update_parameters(**params)
    handles = executor.map_array(SubmititTask(str(sweep_dir)), [job.to_dict() for job in jobs])
    ids = sorted({h.job_id.split("_")[0] for h in handles})
    print(f"submitted {len(handles)} job(s) to {options.cluster} as {', '.join(ids)}; "
          f"logs in {Path(sweep_dir) / 'slurm'}", flush=True)
    if not options.wait:
        return []
    pending = dict(zip(handles, jobs))
    outcomes = []
    while pending:
        for handle in [h for h in pending if h.done()]:
            job = pending.pop(handle)
            try:
                outcome = handle.result()
            except Exception as err:  # the task was killed, cancelled or failed to start
                outcome = _crashed(sweep_dir, job, err)
            outcomes.append(outcome)
            report(job, outcome)
        if pending:
            time.sleep(1.0)
    return outcomes
