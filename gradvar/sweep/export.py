"""A sweep's finished runs as small files to keep: binned learning curves, solve figures and
provenance, merged into what the destination already holds.

A run's ``metrics.parquet`` has one row per update (tens of thousands per run, megabytes), and
its checkpoints are larger still; neither belongs in a repository, and a deterministic run can
be made again from its job. What a figure of learning curves or a solve table needs is far
smaller:

- ``curves.parquet``: each run's training rows binned by env steps (episodes summed; returns,
  lengths, entropies and explained variances episode-weighted; losses and gradient norms
  averaged over the bin's updates), its evaluation rows kept whole;
- ``solves.csv``: each run's :func:`gradvar.report.solve.solve` figures, computed from the full
  rows before binning;
- ``runs.csv``: each run's job id, env, agent, seeds, budget, env steps done, wall-clock
  seconds, package version, source commit and the machine it ran on;
- ``gradients.parquet``: for runs trained with ``log_gradients``, each run's HOPG and SHPG log
  binned by env steps (:func:`gradvar.measure.training_log.binned`: mean squared norms and
  cosines per bin, the reference rows whole);
- ``measure/<job id>/<checkpoint>/``: each finished measurement of the job (its config,
  summary, decomposition and verdict, tens of kilobytes; not the per-draw estimates), which
  the studies read as they read ``gradvar measure``'s own output.

The rows of jobs already in the destination are replaced and those of other jobs kept, so one
destination gathers a sweep run on several machines, a batch of jobs at a time; exports into
one destination from several processes at once take turns (a lock on the folder). A job's
measurements are merged likewise, checkpoint by checkpoint; where the job's run is not the one
the destination held (it ends at other env steps: trained on to a larger budget), the
destination's measurements of that job that the export does not replace are removed, since
they measured checkpoints of the earlier run.

:func:`merge` does the same from one export folder into another: the way to gather exports
made on machines whose sweep folders are gone.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

import envs
from agents.io import atomic_write, atomic_write_parquet, atomic_write_text, machine
from gradvar.measure import training_log
from gradvar.report.solve import solve
from gradvar.sweep.dataset import EXPORT_CURVES, EXPORT_GRADIENTS, EXPORT_RUNS, EXPORT_SOLVES
from gradvar.sweep.jobs import MANIFEST, job_dir, manifest_jobs
from gradvar.sweep.spec import Job, SweepError

#: A measurement's files that are kept (``estimates.parquet``, every draw's numbers, is not);
#: verdict.json last, as the measurement writes it: present means the folder is whole.
MEASURE_FILES = ("config.json", "summary.parquet", "decomposition.parquet", "verdict.json")
#: Env steps per bin of the exported training curves.
BIN_STEPS = 10_000
#: Columns averaged over a bin's episodes (where the run logged them).
_WEIGHTED = (
    "return_mean",
    "length_mean",
    "entropy",
    "critic_explained_variance",
    "shadow_explained_variance",
)
#: Columns averaged over a bin's updates (where the run logged them): one figure per update,
#: whatever its number of episodes. The gradient norms are those before any clipping.
_PER_UPDATE = (
    "critic_loss",
    "critic_grad_norm",
    "shadow_loss",
    "shadow_grad_norm",
    "actor_grad_norm",
    "ais_loss_total",
    "ais_grad_norm",
)
_EVAL = ("eval_return_greedy", "eval_length_greedy", "eval_return_sampled", "eval_length_sampled")
_KEYS = ["job_id", "env", "agent", "seed_index", "seed"]


@dataclass(frozen=True)
class Export:
    """What an export wrote."""

    runs: int
    """Finished runs found in the sweep and exported."""
    kept: int
    """Runs of other jobs that the destination already held and still holds."""
    out: Path
    measurements: int = 0
    """Finished measurements of the exported runs copied into ``out/measure``."""
    short: tuple[str, ...] = ()
    """Jobs whose run folder holds a run finished at another budget than the job's (a run
    copied in to be continued): not the job's run until the sweep has resumed it."""
    stale: int = 0
    """Measurements of an earlier run of an exported job removed from ``out/measure``."""


def compact_metrics(metrics: pd.DataFrame, bin_steps: int = BIN_STEPS) -> pd.DataFrame:
    """One run's ``metrics.parquet`` rows as training bins of ``bin_steps`` env steps plus its
    evaluation rows (``kind`` "train" or "eval").

    A bin ends at the last update whose env steps fall in it: ``env_steps`` and ``episodes``
    (the running count) are that update's, ``bin_episodes`` the bin's own, and the weighted
    columns are means over the bin's episodes, so a bin's return is the mean return of its
    episodes, as one long update's would be; the per-update columns (losses, gradient norms)
    are means over the bin's updates.
    """
    if bin_steps < 1:
        raise ValueError(f"bin_steps must be >= 1, got {bin_steps}")
    train = metrics[metrics["kind"] == "train"]
    evals = metrics[metrics["kind"] == "eval"]
    cols = [c for c in _WEIGHTED if c in train]
    per_update = [c for c in _PER_UPDATE if c in train]
    # the logged count is the running total: each update's own episodes are its increments
    episodes = np.diff(np.concatenate([[0.0], train["episodes"].to_numpy(float)]))
    frame = pd.DataFrame(
        {"bin": (train["env_steps"].to_numpy() - 1) // bin_steps, "episodes": episodes}
    )
    for c in cols:
        frame[c] = train[c].to_numpy(float) * episodes
    for c in per_update:
        frame[c] = train[c].to_numpy(float)
    frame["env_steps"] = train["env_steps"].to_numpy()
    frame["running"] = train["episodes"].to_numpy()
    grouped = frame.groupby("bin", sort=True)
    binned = grouped[["episodes", *cols]].sum().rename(columns={"episodes": "bin_episodes"})
    for c in cols:
        binned[c] = binned[c] / binned["bin_episodes"].where(binned["bin_episodes"] > 0, np.nan)
    for c in per_update:
        binned[c] = grouped[c].mean()
    binned["env_steps"] = grouped["env_steps"].max()
    binned["episodes"] = grouped["running"].max()
    binned = binned.reset_index(drop=True).assign(kind="train")
    kept = evals[["env_steps", *[c for c in _EVAL if c in evals]]].assign(kind="eval")
    out = pd.concat([binned, kept], ignore_index=True)
    return out[["kind", "env_steps", *[c for c in out if c not in ("kind", "env_steps")]]]


def training_seconds(metrics: pd.DataFrame) -> float:
    """Wall-clock seconds of a run's training rows: its last train row's ``wall_time``, which
    sums every attempt since 0.5.2. Before, ``wall_time`` restarted from 0 at each resume, so
    there each attempt's last value is added (the rows a resume kept end at its checkpoint)."""
    wall = metrics.loc[metrics["kind"] == "train", "wall_time"].to_numpy(dtype=float)
    if not len(wall):
        return 0.0
    ends = np.flatnonzero(np.diff(wall) < 0)  # the last rows of every attempt but the last
    return float(wall[ends].sum() + wall[-1])


def export(sweep_dir: str | os.PathLike, out: str | os.PathLike, bin_steps: int = BIN_STEPS):
    """Write the finished runs of the sweep in ``sweep_dir`` into ``out`` (see the module)."""
    sweep_dir, out = Path(sweep_dir), Path(out)
    done = [j for j in manifest_jobs(sweep_dir) if (_run_dir(sweep_dir, j) / "DONE").exists()]
    configs = {j.id: json.loads((_run_dir(sweep_dir, j) / "config.json").read_text()) for j in done}
    # a run copied in to be continued to the job's larger budget is not yet the job's run
    short = tuple(j.id for j in done if int(configs[j.id]["steps"]) != j.budget)
    finished = [j for j in done if j.id not in short]
    if not finished:
        raise SweepError(f"{sweep_dir} has no finished runs to export")
    with _held(out):
        return _write(sweep_dir, out, finished, configs, short, bin_steps)


def _write(
    sweep_dir: Path,
    out: Path,
    finished: list[Job],
    configs: dict[str, dict],
    short: tuple[str, ...],
    bin_steps: int,
) -> Export:
    """:func:`export`'s writing of the ``finished`` jobs' files, with ``out`` held."""
    curves, solves, runs, gradients = [], [], [], []
    for job in finished:
        run = _run_dir(sweep_dir, job)
        metrics = pd.read_parquet(run / "metrics.parquet")
        config = configs[job.id]
        keys = {
            "job_id": job.id,
            "env": job.env,
            "agent": job.agent,
            "seed_index": job.seed_index,
            "seed": job.seed,
        }
        curves.append(compact_metrics(metrics, bin_steps).assign(**keys))
        if (run / training_log.FILE_NAME).exists():
            logged = pd.read_parquet(run / training_log.FILE_NAME)
            gradients.append(training_log.binned(logged, bin_steps).assign(**keys))
        optimum = envs.optimal_return(job.env)
        if optimum:
            found = solve(metrics, optimum, int(config.get("eval_episodes", 0)))
            solves.append({**keys, **found.__dict__, "budget": job.budget})
        runs.append(
            {
                **keys,
                "budget": job.budget,
                "env_steps": int(metrics["env_steps"].max()),
                "wall_seconds": training_seconds(metrics),
                "package_version": config.get("package_version"),
                "source_commit": config.get("source_commit"),
                # the training machine; runs from before 0.6.2 do not record it, and for
                # them it is this one, where the export runs
                "machine": config.get("machine", machine()),
            }
        )
    new_ids = {j.id for j in finished}
    runs_frame = pd.DataFrame(runs)
    retrained = _retrained(out, runs_frame)
    kept = _merge(out / EXPORT_RUNS, runs_frame, new_ids)
    _merge(out / EXPORT_SOLVES, pd.DataFrame(solves), new_ids)
    _merge(out / EXPORT_CURVES, pd.concat(curves, ignore_index=True), new_ids)
    if gradients or (out / EXPORT_GRADIENTS).exists():
        logged = pd.concat(gradients, ignore_index=True) if gradients else pd.DataFrame()
        _merge(out / EXPORT_GRADIENTS, logged, new_ids)
    measured, stale = 0, 0
    for job in finished:
        copied, removed = _copy_measurements(
            job_dir(sweep_dir, job.id) / "measure", out / "measure" / job.id, job.id in retrained
        )
        measured, stale = measured + copied, stale + removed
    return Export(
        runs=len(finished), kept=kept, out=out, measurements=measured, short=short, stale=stale
    )


def is_export(folder: str | os.PathLike) -> bool:
    """Whether ``folder`` is an export (a ``runs.csv``, no sweep manifest) rather than a sweep."""
    folder = Path(folder)
    return (folder / EXPORT_RUNS).is_file() and not (folder / MANIFEST).exists()


def merge(src: str | os.PathLike, out: str | os.PathLike) -> Export:
    """Merge the export folder ``src`` into the export folder ``out``, as :func:`export` merges
    a sweep's finished runs: the rows and measurements of ``src``'s jobs replace ``out``'s, the
    other jobs of ``out`` are kept."""
    src, out = Path(src), Path(out)
    if src.resolve() == out.resolve():
        raise SweepError(f"{src} cannot be merged into itself")
    if not is_export(src):
        raise SweepError(f"{src} is not an export folder ({EXPORT_RUNS} not found)")
    runs = pd.read_csv(src / EXPORT_RUNS)
    if runs.empty:
        raise SweepError(f"{src} has no runs to merge")
    with _held(out):
        return _merge_export(src, out, runs)


def _merge_export(src: Path, out: Path, runs: pd.DataFrame) -> Export:
    """:func:`merge`'s writing, with ``out`` held."""
    ids = set(runs["job_id"])
    retrained = _retrained(out, runs)
    kept = _merge(out / EXPORT_RUNS, runs, ids)
    for name in (EXPORT_SOLVES, EXPORT_CURVES, EXPORT_GRADIENTS):
        path = src / name
        if path.exists():
            rows = pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path)
            _merge(out / name, rows, ids)
        elif (out / name).exists():  # src's runs have none of these rows: none are kept
            _merge(out / name, pd.DataFrame(), ids)
    measured, stale = 0, 0
    for job_id in sorted(ids):
        copied, removed = _copy_measurements(
            src / "measure" / job_id, out / "measure" / job_id, job_id in retrained
        )
        measured, stale = measured + copied, stale + removed
    return Export(runs=len(ids), kept=kept, out=out, measurements=measured, stale=stale)


@contextlib.contextmanager
def _held(out: Path) -> Iterator[None]:
    """``out`` (made if missing) locked for this process: the read, merge and write of its
    files by two exports at once would lose one of them."""
    out.mkdir(parents=True, exist_ok=True)
    fd = os.open(out, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # released when fd is closed
        yield
    finally:
        os.close(fd)


def _retrained(out: Path, runs: pd.DataFrame) -> set[str]:
    """The jobs of ``runs`` that ``out`` holds a different run of (other final env steps)."""
    path = out / EXPORT_RUNS
    if not path.exists():
        return set()
    held = pd.read_csv(path)
    if "env_steps" not in held:
        return set(runs["job_id"]) & set(held["job_id"])
    held = held.set_index("job_id")["env_steps"]
    new = runs.set_index("job_id")["env_steps"]
    # a held row without env steps cannot be told to be the same run: treated as another one
    return {j for j in new.index.intersection(held.index) if not held[j] == new[j]}


def _copy_measurements(src: Path, dest: Path, retrained: bool) -> tuple[int, int]:
    """Copy the finished measurements in ``src`` (one job's ``measure/``) into ``dest``; where
    the job was ``retrained``, remove ``dest``'s others. Returns (copied, removed)."""
    finished = sorted(p.parent for p in src.glob("*/verdict.json"))
    for mdir in finished:
        for name in MEASURE_FILES:
            if (mdir / name).exists():
                target = dest / mdir.name / name
                atomic_write(target, lambda tmp, f=mdir / name: shutil.copyfile(f, tmp))
    removed = 0
    if retrained and dest.is_dir():
        for old in sorted(p for p in dest.iterdir() if p.is_dir()):
            if old.name not in {m.name for m in finished}:
                shutil.rmtree(old)
                removed += 1
    return len(finished), removed


def _run_dir(sweep_dir: Path, job: Job) -> Path:
    return job_dir(sweep_dir, job.id) / "run"


def _merge(path: Path, new: pd.DataFrame, new_ids: set[str]) -> int:
    """Replace the rows of ``new_ids`` in ``path`` by ``new``, keep the rest; returns the number
    of other jobs kept."""
    old = None
    if path.exists():
        old = pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path)
        old = old[~old["job_id"].isin(new_ids)]
    frame = pd.concat([old, new], ignore_index=True) if old is not None else new
    if frame.empty:  # nothing left to keep: no stale file either
        path.unlink(missing_ok=True)
        return 0
    order = [c for c in ("env", "agent", "seed_index", "kind", "env_steps") if c in frame]
    frame = frame.sort_values(order, kind="stable").reset_index(drop=True)
    frame = frame[[*_KEYS, *[c for c in frame if c not in _KEYS]]]
    if path.suffix == ".parquet":
        atomic_write_parquet(path, frame)
    else:
        atomic_write_text(path, frame.to_csv(index=False))
    return 0 if old is None else int(old["job_id"].nunique())
