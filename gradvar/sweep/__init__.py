"""Sweeps: a grid of envs x agents x seeds of `gradvar train` runs, each optionally measured.

A :class:`SweepSpec` (a TOML file, or the flags of ``gradvar sweep run``) expands into one
:class:`Job` per (env, agent, seed index). The jobs run through an executor of
:mod:`gradvar.sweep.executors` (a local process pool, Ray tasks, or SLURM job arrays through
submitit); every executor calls :func:`run_job`, which does all the bookkeeping, so they
behave alike.

Layout of a sweep folder ``DIR``::

    DIR/manifest.json                      the sweep spec and every job (id, seeds, resolved config)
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

from gradvar.sweep.dataset import DATASET_KINDS, PARTITIONS, load_dataset
from gradvar.sweep.executors import EXECUTORS, ExecutorOptions, run_jobs
from gradvar.sweep.jobs import (
    MANIFEST,
    attempts,
    error_text,
    is_running,
    job_dir,
    job_lock,
    lockstep_groups,
    manifest_jobs,
    prepare,
    read_manifest,
    record_failure,
    run_group,
    run_job,
)
from gradvar.sweep.spec import (
    CHECKPOINT_WORDS,
    Job,
    MeasureSpec,
    SweepError,
    SweepSpec,
    env_label,
    expand,
    job_seeds,
    load_spec,
    select_seed_indices,
)
from gradvar.sweep.status import (
    STATES,
    JobStatus,
    counts,
    format_status,
    job_status,
    resolve_sweep_dir,
    sweep_status,
)

__all__ = [
    "DATASET_KINDS",
    "PARTITIONS",
    "load_dataset",
    "EXECUTORS",
    "ExecutorOptions",
    "run_jobs",
    "MANIFEST",
    "attempts",
    "error_text",
    "is_running",
    "job_dir",
    "job_lock",
    "manifest_jobs",
    "prepare",
    "read_manifest",
    "record_failure",
    "run_group",
    "run_job",
    "lockstep_groups",
    "CHECKPOINT_WORDS",
    "Job",
    "MeasureSpec",
    "SweepError",
    "SweepSpec",
    "env_label",
    "expand",
    "job_seeds",
    "load_spec",
    "select_seed_indices",
    "STATES",
    "JobStatus",
    "counts",
    "format_status",
    "job_status",
    "resolve_sweep_dir",
    "sweep_status",
]
