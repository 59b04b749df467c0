"""The SLURM executor: one job array through submitit."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from gradvar.sweep.executors.base import (
    ExecutorOptions,
    Report,
    crashed_outcome,
    init_worker,
    optional_import,
)
from gradvar.sweep.jobs import run_job
from gradvar.sweep.spec import Job, SweepError


class SubmititTask:
    """What submitit runs for one job. It has a ``checkpoint`` method, so when SLURM preempts
    the job or its time runs out submitit requeues it; the requeued job resumes the run from
    its latest checkpoint, so resubmitting the same call is all a requeue needs."""

    def __init__(self, sweep_dir: str, device: str | None = None):
        self.sweep_dir = sweep_dir
        self.device = device

    def __call__(self, job: dict[str, Any]) -> dict[str, Any]:
        init_worker()
        return run_job(self.sweep_dir, job, self.device)

    def checkpoint(self, job: dict[str, Any]):
        from submitit.helpers import DelayedSubmission

        return DelayedSubmission(self, job)


def run_slurm(
    sweep_dir: Path, jobs: list[Job], options: ExecutorOptions, report: Report
) -> list[dict[str, Any]]:
    """One SLURM job array (through submitit) with a task per job; logs in ``DIR/slurm/``.

    Without ``options.wait`` it returns right after submitting (``gradvar sweep status`` follows
    the jobs); with it, it polls until every task has ended.
    """
    submitit = optional_import("submitit", "slurm")
    try:
        executor = submitit.AutoExecutor(folder=Path(sweep_dir) / "slurm", cluster=options.cluster)
    except RuntimeError as err:  # submitit's word when this machine has no SLURM
        raise SweepError(
            f"slurm executor: {err} (--submitit-cluster local runs the array as local processes)"
        ) from None
    params: dict[str, Any] = {
        "name": "gradvar-sweep",
        "timeout_min": options.time,
        "cpus_per_task": options.cpus_per_task,
    }
    if options.mem_gb is not None:
        params["mem_gb"] = options.mem_gb
    if options.device == "cuda":
        params["gpus_per_node"] = 1
    if options.partition is not None:
        params["slurm_partition"] = options.partition
    if options.array_parallelism is not None:
        params["slurm_array_parallelism"] = options.array_parallelism
    executor.update_parameters(**params)
    handles = executor.map_array(
        SubmititTask(str(sweep_dir), options.device), [job.to_dict() for job in jobs]
    )
    ids = sorted({h.job_id.split("_")[0] for h in handles})
    print(
        f"submitted {len(handles)} job(s) to {options.cluster} as {', '.join(ids)}; "
        f"logs in {Path(sweep_dir) / 'slurm'}",
        flush=True,
    )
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
                outcome = crashed_outcome(sweep_dir, job, err)
            outcomes.append(outcome)
            report(job, outcome)
        if pending:
            time.sleep(1.0)
    return outcomes
