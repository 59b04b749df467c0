"""The local executor: a process pool on this machine."""

from __future__ import annotations

import ctypes
import ctypes.util
import multiprocessing
import os
import signal
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from gradvar.sweep.executors.base import Report, crashed_outcome, init_worker
from gradvar.sweep.jobs import run_group, run_job
from gradvar.sweep.spec import Job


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


def _init_pool_worker(parent: int) -> None:
    _die_with(parent)
    init_worker()


def run_local(
    sweep_dir: Path,
    groups: list[list[Job]],
    workers: int,
    report: Report,
    device: str | None = None,
) -> list[dict[str, Any]]:
    """A pool of ``workers`` processes on this machine, started with spawn (torch and fork do
    not mix), each with one torch thread; ``device`` as :func:`gradvar.sweep.run_job`'s.

    Each group of ``groups`` runs in one task: a job alone through ``run_job``, several (that
    differ only in their seed) through ``run_group``.
    """
    outcomes = []
    context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(
        max_workers=max(1, min(workers, len(groups))),
        mp_context=context,
        initializer=_init_pool_worker,
        initargs=(os.getpid(),),
    )
    try:
        futures = {}
        for group in groups:
            if len(group) == 1:
                future = pool.submit(run_job, str(sweep_dir), group[0].to_dict(), device)
            else:
                future = pool.submit(
                    run_group, str(sweep_dir), [job.to_dict() for job in group], device
                )
            futures[future] = group
        for future in as_completed(futures):
            group = futures[future]
            try:
                result = future.result()
                results = [result] if len(group) == 1 else result
            except Exception as err:  # the worker died (e.g. the OOM killer): BrokenProcessPool
                results = [crashed_outcome(sweep_dir, job, err) for job in group]
            for job, outcome in zip(group, results):
                outcomes.append(outcome)
                report(job, outcome)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return outcomes
