"""The sweep's dataset: each job's metrics and measurement rows as hive-partitioned parquet
files, written whole and atomically, read back with unified columns."""

from __future__ import annotations

import os
from pathlib import Path

import pandas as pd

from agents.io import atomic_write_parquet
from gradvar.sweep.spec import Job, SweepError, env_label

#: The files of a sweep export (``gradvar sweep export``): binned curves, solves, provenance.
EXPORT_CURVES, EXPORT_SOLVES, EXPORT_RUNS = "curves.parquet", "solves.csv", "runs.csv"
#: The export's binned gradient logs (runs trained with ``log_gradients``; absent without).
EXPORT_GRADIENTS = "gradients.parquet"

DATASET_KINDS = ("metrics", "measure")


PARTITIONS = ("env", "agent", "seed")


def drop_foreign_parts(out: Path, keep: set[str]) -> None:
    for part in (out / "dataset").rglob("part-*.parquet"):
        if part.stem.removeprefix("part-") not in keep:
            part.unlink()


def _partition(out: Path, kind: str, job: Job) -> Path:
    return (
        out
        / "dataset"
        / kind
        / f"env={env_label(job.env)}"
        / f"agent={job.agent}"
        / f"seed={job.seed}"
    )


def _part_frame(frame: pd.DataFrame, job: Job) -> pd.DataFrame:
    frame = frame.drop(columns=[c for c in PARTITIONS if c in frame.columns])
    frame.insert(0, "job_id", job.id)
    frame.insert(1, "seed_index", job.seed_index)
    return frame


def write_parts(out: Path, job: Job, run: Path, measured: dict[str, tuple[str, Path]]) -> None:
    """The job's dataset parts: its metrics and, from ``measured`` (folder name -> (checkpoint
    token, measurement folder)), the summaries of its measurements (each row names its unit)."""
    name = f"part-{job.id}.parquet"
    for kind in DATASET_KINDS:  # temporary files of an attempt killed while writing
        for stale in _partition(out, kind, job).glob(f".{name}.*.tmp"):
            stale.unlink()
    metrics = _part_frame(pd.read_parquet(run / "metrics.parquet"), job)
    atomic_write_parquet(_partition(out, "metrics", job) / name, metrics)
    if measured:
        summary = pd.concat(
            [
                pd.read_parquet(d / "summary.parquet").assign(checkpoint=token)
                for token, d in measured.values()
            ],
            ignore_index=True,
        )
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
        return pd.DataFrame(
            {
                "env": pd.Series(dtype=str),
                "agent": pd.Series(dtype=str),
                "seed": pd.Series(dtype="int64"),
            }
        )
    partitioning = ds.partitioning(
        pa.schema([("env", pa.string()), ("agent", pa.string()), ("seed", pa.int64())]),
        flavor="hive",
    )
    probe = ds.dataset(path, format="parquet", partitioning=partitioning)
    schema = pa.unify_schemas(
        [f.physical_schema for f in probe.get_fragments()] + [partitioning.schema],
        promote_options="permissive",
    )
    frame = (
        ds.dataset(path, format="parquet", partitioning=partitioning, schema=schema)
        .to_table()
        .to_pandas()
    )
    order = list(PARTITIONS) + [c for c in frame.columns if c not in PARTITIONS]
    return (
        frame[order]
        .sort_values(["env", "agent", "seed", "job_id"], kind="stable")
        .reset_index(drop=True)
    )
