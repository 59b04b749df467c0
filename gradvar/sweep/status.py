"""Where a sweep stands: each job's state, read from its folder, and the status table."""

from __future__ import annotations

import contextlib
import io
import json
import os
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from gradvar.sweep.jobs import attempts, is_running, job_dir, manifest_jobs
from gradvar.sweep.spec import Job, SweepError, env_label, load_spec

STATES = ("done", "running", "failed", "pending")


@dataclass
class JobStatus:
    """Where one job stands."""

    job: Job
    state: str
    """One of :data:`STATES`."""
    env_steps: int
    """Env steps of the run's last checkpoint (the budget once done)."""
    attempts: int
    """Attempts started so far."""
    error: str | None
    """First line of error.txt for failed jobs."""


def _steps_done(run: Path) -> int:
    done = run / "DONE"
    if done.exists():
        with contextlib.suppress(json.JSONDecodeError, KeyError):
            return int(json.loads(done.read_text())["env_steps"])
    if (run / "metrics.parquet").exists():
        # one read of the bytes: the file is replaced atomically, so one open sees one whole
        # version; parquet's reader looks the path up more than once (size, then bytes), and a
        # replace in between made a running job read as 0 steps
        with contextlib.suppress(Exception):
            data = io.BytesIO((run / "metrics.parquet").read_bytes())
            steps = pd.read_parquet(data, columns=["env_steps"])["env_steps"]
            return int(steps.max()) if len(steps) else 0
    return 0


def job_status(sweep_dir: str | os.PathLike, job: Job) -> JobStatus:
    """The state of one job, read from its folder."""
    jdir = job_dir(sweep_dir, job.id)
    starts = sum(a["event"] == "start" for a in attempts(jdir))
    if (jdir / "DONE").exists():
        state = "done"
    elif is_running(jdir):
        state = "running"
    elif (jdir / "error.txt").exists():
        state = "failed"
    else:
        state = "pending"
    error = None
    if state == "failed":
        text = (jdir / "error.txt").read_text().strip()
        error = text.splitlines()[0] if text else "failed (error.txt is empty)"
    return JobStatus(job, state, min(_steps_done(jdir / "run"), job.budget), starts, error)


def sweep_status(sweep_dir: str | os.PathLike) -> list[JobStatus]:
    """Every job of the sweep in ``sweep_dir`` with its state."""
    return [job_status(sweep_dir, job) for job in manifest_jobs(sweep_dir)]


def counts(statuses: list[JobStatus]) -> dict[str, int]:
    return {s: sum(st.state == s for st in statuses) for s in STATES}


def format_status(
    sweep_dir: str | os.PathLike, statuses: list[JobStatus], bar_width: int = 30
) -> str:
    """The status table: counts, an env-step progress bar, one line per job, failed jobs' errors."""
    n = counts(statuses)
    total = sum(s.job.budget for s in statuses)
    done = sum(s.env_steps for s in statuses)
    frac = done / total if total else 1.0
    fill = round(frac * bar_width)
    lines = [
        f"sweep {sweep_dir}: {len(statuses)} jobs: " + ", ".join(f"{n[s]} {s}" for s in STATES),
        f"[{'#' * fill}{'.' * (bar_width - fill)}] {frac:4.0%} of {total:,} env steps",
        "",
    ]
    rows = [("id", "env", "agent", "seed", "state", "env steps", "tries", "error")]
    for s in statuses:
        steps = f"{s.env_steps:,}/{s.job.budget:,}" if s.job.budget else "-"
        err = s.error or ""
        rows.append(
            (
                s.job.id,
                env_label(s.job.env),
                s.job.agent,
                str(s.job.seed_index),
                s.state,
                steps,
                str(s.attempts),
                err if len(err) <= 60 else err[:57] + "...",
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]) - 1)]
    for r in rows:
        lines.append(("  ".join(c.ljust(w) for c, w in zip(r, widths)) + "  " + r[-1]).rstrip())
    failed = [s for s in statuses if s.state == "failed"]
    if failed:
        lines += ["", "failed jobs (full traceback in jobs/<id>/error.txt):"]
        lines += [f"  {s.job.id} ({s.job.label}): {s.error}" for s in failed]
    return "\n".join(lines).rstrip()


def resolve_sweep_dir(target: str | os.PathLike) -> Path:
    """A sweep folder, given either the folder or the TOML spec whose ``out`` it is."""
    target = Path(target)
    if target.is_dir():
        return target
    if target.is_file():
        _, out, _ = load_spec(target)
        if out is None:
            raise SweepError(f"{target} sets no out folder; give the sweep folder instead")
        return out
    raise FileNotFoundError(f"no sweep folder or spec at {target}")
