"""Where a sweep's jobs run: a local process pool, Ray tasks, or SLURM job arrays via submitit.

Every executor runs :func:`gradvar.sweep.run_job` once per job and hands its outcome to the
``report`` callback; the job folder's lock, resume from checkpoints and the dataset writes all
live in ``run_job``, so the executors only place work. Ray and submitit are optional extras
(``pip install "gradvar[ray]"`` / ``"gradvar[slurm]"``).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from gradvar.sweep.executors.base import (
    EXECUTORS,
    SUBMITIT_CLUSTERS,
    ExecutorOptions,
    Report,
    cores,
)
from gradvar.sweep.executors.local import run_local
from gradvar.sweep.executors.ray import run_ray
from gradvar.sweep.executors.slurm import run_slurm
from gradvar.sweep.jobs import is_running, job_dir, lockstep_groups
from gradvar.sweep.spec import Job

__all__ = ["EXECUTORS", "SUBMITIT_CLUSTERS", "ExecutorOptions", "Report", "execute", "run_jobs"]


def execute(
    sweep_dir: Path,
    jobs: list[Job],
    options: ExecutorOptions,
    report: Report,
    groups: list[list[Job]] | None = None,
) -> list[dict[str, Any]]:
    """Run ``jobs`` with the executor ``options.kind``; returns their outcomes. ``groups``
    (local only) partitions them into jobs trained together; None: one job each."""
    options.validate()
    if options.kind == "local":
        groups = groups if groups is not None else [[job] for job in jobs]
        return run_local(sweep_dir, groups, options.workers or cores(), report, options.device)
    if options.kind == "ray":
        return run_ray(sweep_dir, jobs, options, report)
    return run_slurm(sweep_dir, jobs, options, report)


def run_jobs(
    sweep_dir: str | os.PathLike,
    jobs: list[Job],
    options: Any,
    report: Callable[[Job, dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Run every job of a prepared sweep that is not done through the executor ``options``.

    ``options`` is a :class:`ExecutorOptions` (with ``lockstep`` > 1, jobs that differ only in
    their seed train in groups of up to that many); ``report`` is called with each
    job and its outcome as it ends (done jobs are reported as ``skipped`` at once). Jobs running
    elsewhere (their lock is held) are left to that process and reported as ``busy``. Returns
    the outcomes; a SLURM submission that does not wait returns only those of unsubmitted jobs.
    """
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
    groups = None
    if options.lockstep > 1:
        # grouped over the whole sweep, then cut to the jobs to run (see lockstep_groups)
        pending = {job.id for job in todo}
        groups = [
            [job for job in group if job.id in pending]
            for group in lockstep_groups(jobs, options.lockstep)
        ]
        groups = [group for group in groups if group]
    if todo:
        outcomes += execute(out, todo, options, report, groups)
    return outcomes
