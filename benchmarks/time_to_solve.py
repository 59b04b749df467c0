"""Wall-clock time to a solved policy: gradvar's shipped config against `--reference`.

Run: python benchmarks/time_to_solve.py [--envs heavenhell-3,car-flag,cleaner] [--seeds 5]
         [--agent asym-ac] [--cap 10000000] [--eval-every 20000] [--workers 1]
         [--out runs/time-to-solve] [--configs shipped,reference]
         [--reference-code auto|none] [--reference-sources DIR]

For every env, config and seed a run trains until it is solved (``--stop-when-solved``: an
evaluation of 100 episodes and the last >= 100 training episodes both at 90% of the env's
optimum, ``agents/solved.py``) or reaches the cap, whichever is first. ``shipped`` is the env's
shipped config (``agents/configs/<env>.json``); ``reference`` is ``gradvar train --reference``,
the reference implementation's algorithm and hyper-parameters. Seed i of both configs is the
same ``TrainConfig.seed``.

The runs are two sweeps (``OUT/shipped``, ``OUT/reference``), so a killed benchmark resumes
where it stopped and finished runs are never redone. A run's time is that of its sweep job,
start to end (set-up and evaluations included, what a user waits for). With ``--workers`` > 1,
runs share the machine, one core each. Prints, and writes to ``OUT/time_to_solve.csv`` (one row
per run) and ``OUT/summary.csv``: per env and config, how many seeds solved, the median and
range of minutes and of env steps to solve (an unsolved run counts as "> cap", so the median is
"> cap" when half or more did not solve), the mean steps/s, and the ratio of the medians.

The reference code's own time (config ``reference code``) is estimated as each ``reference``
run's steps to solve divided by the reference code's throughput on that env, measured in the
same invocation after the runs (``benchmarks/reference_code.py``: installed from its public
repositories into ``OUT/reference-code``, or from ``--reference-sources``; skipped with a
message where that fails, and with ``--reference-code none``).
"""

from __future__ import annotations

import argparse
import json
import math
from datetime import datetime
from pathlib import Path

import numpy as np
import pandas as pd

from agents.io import atomic_write_text, machine, package_version, source_commit
from gradvar.choices import split_list
from gradvar.sweep import (
    ExecutorOptions,
    SweepSpec,
    attempts,
    job_dir,
    manifest_jobs,
    prepare,
    run_jobs,
)

CONFIGS = ("shipped", "reference")
REFERENCE_CODE = "reference code"


def spec_of(config: str, envs: list[str], agent: str, seeds: int, cap: int, eval_every: int):
    """The sweep of one config: every env x seed, stopped at its solve or at ``cap`` steps."""
    return SweepSpec.from_dict(
        {
            "envs": list(envs),
            "agents": [agent],
            "seeds": seeds,
            "steps": cap,
            "reference": config == "reference",
            "overrides": {
                "stop_when_solved": True,
                "eval_every": eval_every,
                "eval_episodes": 100,
                "milestones": [],  # only latest.pt: nothing here is measured
            },
        }
    )


def run_config(config: str, spec: SweepSpec, out: Path, workers: int) -> Path:
    """Run (or resume) one config's sweep into ``out/<config>``; returns its folder."""
    folder = out / config
    jobs = prepare(spec, folder)

    def report(job, outcome) -> None:
        print(f"{config:9s} {job.env} seed {job.seed_index}: {outcome['outcome']}", flush=True)

    run_jobs(folder, jobs, ExecutorOptions(kind="local", workers=workers), report)
    return folder


def _seconds(jdir: Path) -> float:
    """Wall-clock seconds of a job's attempts, start to end, summed over resumes."""
    total, start = 0.0, None
    for a in attempts(jdir):
        t = datetime.fromisoformat(a["time"]).timestamp()
        if a["event"] == "start":
            start = t
        elif start is not None:
            total, start = total + t - start, None
    return total


def collect(config: str, folder: Path, cap: int) -> pd.DataFrame:
    """One row per finished run of a config's sweep: its solve step (None: not by the cap),
    its minutes and its training steps/s."""
    rows = []
    for job in manifest_jobs(folder):
        jdir = job_dir(folder, job.id)
        done = jdir / "run" / "DONE"
        if not (jdir / "DONE").exists() or not done.exists():
            continue
        summary = json.loads(done.read_text())
        metrics = pd.read_parquet(jdir / "run" / "metrics.parquet")
        train = metrics[metrics["kind"] == "train"]
        rows.append(
            {
                "env": job.env,
                "config": config,
                "seed_index": job.seed_index,
                "seed": job.seed,
                "solved_at": summary.get("solved_at"),
                "env_steps": int(summary["env_steps"]),
                "cap": cap,
                "minutes": _seconds(jdir) / 60.0,
                "steps_per_second": float(train["steps_per_second"].iloc[-1]),
            }
        )
    return pd.DataFrame(rows).astype({"solved_at": "Int64"}) if rows else pd.DataFrame()


def _median_beyond(values: np.ndarray, solved: np.ndarray) -> float:
    """Median with unsolved runs as +inf ("> cap"): inf when half or more did not solve."""
    return float(np.median(np.where(solved, values, np.inf)))


def summarise(runs: pd.DataFrame) -> pd.DataFrame:
    """Per env and config: solved seeds, median and range of minutes and steps to solve."""
    rows = []
    for (env, config), g in runs.groupby(["env", "config"], sort=True):
        solved = g["solved_at"].notna().to_numpy()
        steps = g["solved_at"].astype(float).to_numpy()
        minutes = g["minutes"].to_numpy(float)
        rows.append(
            {
                "env": env,
                "config": config,
                "seeds": len(g),
                "solved": int(solved.sum()),
                "minutes_median": _median_beyond(minutes, solved),
                "minutes_min": float(minutes[solved].min()) if solved.any() else math.nan,
                "minutes_max": float(minutes[solved].max()) if solved.any() else math.nan,
                "steps_median": _median_beyond(steps, solved),
                "steps_min": float(steps[solved].min()) if solved.any() else math.nan,
                "steps_max": float(steps[solved].max()) if solved.any() else math.nan,
                "steps_per_second": float(g["steps_per_second"].mean()),
            }
        )
    table = pd.DataFrame(rows)
    wide = table.pivot(index="env", columns="config", values="minutes_median")
    for other in ("reference", REFERENCE_CODE):
        if {"shipped", other} <= set(wide.columns):
            ratio = (wide[other] / wide["shipped"]).rename(f"{other} / shipped")
            table = table.merge(ratio, left_on="env", right_index=True, how="left")
    return table


def reference_code_runs(
    runs: pd.DataFrame, agent: str, workdir: Path, sources: Path | None
) -> pd.DataFrame:
    """The reference runs again as the reference code would take them: the same steps to
    solve, at the reference code's own throughput for ``agent`` on the env (none where it is
    unavailable)."""
    from reference_code import reference_rate  # a sibling script

    rows = []
    for env, g in runs[runs["config"] == "reference"].groupby("env"):
        rate = reference_rate(env, workdir, sources, agent=agent)
        if rate is None:
            continue
        print(f"reference code on {env}: {rate:.0f} env steps/s", flush=True)
        steps = g["solved_at"].astype(float).fillna(g["env_steps"].astype(float))
        rows.append(
            g.assign(config=REFERENCE_CODE, minutes=steps / rate / 60.0, steps_per_second=rate)
        )
    return pd.concat(rows, ignore_index=True) if rows else pd.DataFrame()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--envs", type=split_list, default=["heavenhell-3", "car-flag", "cleaner"])
    p.add_argument("--configs", type=split_list, default=list(CONFIGS))
    p.add_argument("--agent", default="asym-ac")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--cap", type=int, default=10_000_000, help="env steps a run may take")
    p.add_argument("--eval-every", type=int, default=20_000, help="env steps between evals")
    p.add_argument("--workers", type=int, default=1, help="runs at once, one core each")
    p.add_argument("--out", type=Path, default=Path("runs/time-to-solve"))
    p.add_argument("--reference-code", choices=("auto", "none"), default="auto")
    p.add_argument("--reference-sources", type=Path, help="local checkouts of the reference")
    args = p.parse_args()
    bad = sorted(set(args.configs) - set(CONFIGS))
    if bad:
        raise SystemExit(f"unknown config(s) {bad}; valid: {', '.join(CONFIGS)}")
    args.out.mkdir(parents=True, exist_ok=True)
    frames = []
    for config in args.configs:
        spec = spec_of(config, args.envs, args.agent, args.seeds, args.cap, args.eval_every)
        folder = run_config(config, spec, args.out, args.workers)
        frames.append(collect(config, folder, args.cap))
    runs = pd.concat([f for f in frames if len(f)], ignore_index=True)
    if args.reference_code == "auto" and "reference" in args.configs:
        workdir = args.out / "reference-code"
        estimated = reference_code_runs(runs, args.agent, workdir, args.reference_sources)
        runs = pd.concat([runs, estimated], ignore_index=True)
    summary = summarise(runs)
    header = (
        f"# gradvar {package_version()} at {source_commit()}, {machine()}, "
        f"workers {args.workers}, cap {args.cap:,} steps\n"
    )
    atomic_write_text(args.out / "time_to_solve.csv", header + runs.to_csv(index=False))
    atomic_write_text(args.out / "summary.csv", header + summary.to_csv(index=False))
    print(header + summary.to_string(index=False))


if __name__ == "__main__":
    main()
