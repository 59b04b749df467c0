"""The Ray executor: one Ray task per job."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from gradvar.sweep.executors.base import (
    ExecutorOptions,
    Report,
    cores,
    crashed_outcome,
    optional_import,
)
from gradvar.sweep.jobs import run_job
from gradvar.sweep.spec import Job


def run_ray(
    sweep_dir: Path, jobs: list[Job], options: ExecutorOptions, report: Report
) -> list[dict[str, Any]]:
    """One Ray task per job (``num_cpus=cpus_per_task``) on the cluster at ``options.address``,
    or on a Ray instance started here with ``workers`` CPUs. The sweep folder must be on a
    filesystem every node sees, and gradvar installed on every node."""
    ray = optional_import("ray", "ray")
    started = not ray.is_initialized()
    if started:
        if options.address:
            ray.init(address=options.address)
        else:
            ray.init(num_cpus=options.workers or cores(), include_dashboard=False)
    try:
        # a task whose worker dies is retried: the job resumes from its latest checkpoint;
        # Ray hides the GPUs from a task that asks for none
        task = ray.remote(
            num_cpus=options.cpus_per_task,
            num_gpus=1 if options.device == "cuda" else 0,
            max_retries=2,
        )(run_job)
        pending = {
            task.options(name=f"gradvar-sweep-{job.id}").remote(
                str(sweep_dir), job.to_dict(), options.device
            ): job
            for job in jobs
        }
        outcomes = []
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            job = pending.pop(ready[0])
            try:
                outcome = ray.get(ready[0])
            except Exception as err:  # RayTaskError, WorkerCrashedError, ...
                outcome = crashed_outcome(sweep_dir, job, err)
            outcomes.append(outcome)
            report(job, outcome)
        return outcomes
    finally:
        if started:
            ray.shutdown()
