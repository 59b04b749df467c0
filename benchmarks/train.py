"""Env steps per second of `gradvar train` against the reference code, measured in one run.

Run: python benchmarks/train.py [--steps 40000] [--episodes-per-update 2,16,32] [--threads 1,2]
         [--envs heavenhell-3,cleaner] [--agents asym-ac,asym-ac-ais] [--reps 2]
         [--reference-code auto|none] [--reference-sources DIR]
         [--reference-workdir runs/reference-code] [--warmup 10] [--window 60]
         [--out benchmarks/results/train_speed.csv]

For every env and agent, in this one invocation, rep by rep (every config once per rep, one
run at a time, so the machine's drift between reps falls on all configs alike):

- ``reference code``: the reference implementation's own steps/s at 1 thread and 1 episode per
  update (``benchmarks/reference_code.py``: asym-a2c of ``main_a2c.py``, or of the AIS fork's
  ``main_a2c_ais.py`` for asym-ac-ais), over ``--window`` seconds after ``--warmup``; skipped
  with a message where it cannot be installed or run;
- ``--reference``: `gradvar train --reference`, the reference's algorithm and
  hyper-parameters (1 episode per update);
- ``N ep/update``: the env's shipped config with N episodes per update (2 is shipped).

Per row: steps/s of the training loop (the last figure a run of ``--steps`` env steps logs) and
of the whole ``agents.train`` call; ``x ref``, the ratio to the mean of the reference code's
reps on that env and agent in this run (its 1-thread rate, also against gradvar's 2-thread
rows; empty where the reference code was skipped); FLOPs per env step (matmuls, padding
included) and the arithmetic limit they give at the machine's fp32 matmul throughput, measured
in the same run. Printed, and written to ``--out`` (one row per run) under a line naming the
version, commit, machine, date and command.
"""

from __future__ import annotations

import argparse
import itertools
import tempfile
import time
from pathlib import Path

import pandas as pd
import torch
from reference_code import reference_rate  # a sibling script
from torch.utils.flop_counter import FlopCounterMode

import agents
from agents.a2c import Learner, update
from agents.config import resolve
from agents.io import write_benchmark_csv
from agents.rollout import sample_episodes
from gradvar.choices import split_list

REFERENCE_CODE = "reference code"
REFERENCE_FLAG = "--reference"


def matmul_gflops(threads: int) -> float:
    """The machine's fp32 matmul throughput at ``threads`` (GFLOP/s), measured now."""
    torch.set_num_threads(threads)
    a, b = torch.randn(1024, 512), torch.randn(512, 512)
    for _ in range(5):
        a @ b
    n, start = 40, time.perf_counter()
    for _ in range(n):
        a @ b
    return 2 * 1024 * 512 * 512 * n / (time.perf_counter() - start) / 1e9


def flops_per_step(cfg) -> float:
    """Matmul FLOPs per env step of one sampling and one update of a fresh agent."""
    torch.manual_seed(0)
    agent = agents.build_agent(cfg)
    learner = Learner.build(agent, cfg)
    env = agents.make_env(cfg, cfg.episodes_per_update, seed=0)
    gen = torch.Generator().manual_seed(0)
    with FlopCounterMode(display=False) as counter:
        batch = sample_episodes(
            env, agent.frozen_policy_step(), agent.initial_hidden(env.num_envs), gen
        )
        update(learner, batch, cfg, 0.1)
    return counter.get_total_flops() / batch.num_steps


def train_rates(cfg) -> tuple[float, float]:
    """(steps/s of the training loop, steps/s of the whole ``agents.train`` call).

    The loop's figure is the last ``steps_per_second`` the run logs (what a long run sustains:
    sampling, updates, logging and the milestone checkpoints); the call's adds the set-up, the
    final evaluation and checkpoint, which a short benchmark run does not amortise.
    """
    # The first optimizer of a process imports torch._dynamo (seconds): pay it before timing.
    torch.optim.Adam([torch.zeros(1, requires_grad=True)])
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        run = agents.train(cfg, out, progress=False)
        elapsed = time.perf_counter() - start
        rows = pd.read_parquet(run / "metrics.parquet")
    train_rows = rows[rows["kind"] == "train"]
    return float(train_rows["steps_per_second"].iloc[-1]), rows["env_steps"].max() / elapsed


def gradvar_config(env: str, agent: str, config: str, steps: int, threads: int):
    """The TrainConfig of one gradvar row: ``--reference`` or ``N ep/update``."""
    fields = dict(steps=steps, threads=threads, checkpoint_every=10**6, eval_episodes=4)
    if config == REFERENCE_FLAG:
        return resolve(env, agent, fields, reference=True)
    return resolve(env, agent, {**fields, "episodes_per_update": int(config.split()[0])})


def measure_rep(args, rep: int, peaks: dict[int, float]) -> list[dict]:
    """One rep of every env, agent and config, one run at a time."""
    rows = []
    configs = [REFERENCE_FLAG] + [f"{n} ep/update" for n in args.episodes_per_update]
    for env, agent in itertools.product(args.envs, args.agents):
        if args.reference_code == "auto":
            rate = reference_rate(
                env,
                args.reference_workdir,
                args.reference_sources,
                args.warmup,
                args.window,
                agent,
            )
            if rate is not None:
                rows.append(
                    dict(
                        rep=rep,
                        env=env,
                        agent=agent,
                        config=REFERENCE_CODE,
                        threads=1,
                        steps_per_second=rate,
                    )
                )
                print_row(rows[-1])
        for config, threads in itertools.product(configs, args.threads):
            cfg = gradvar_config(env, agent, config, args.steps, threads)
            torch.set_num_threads(threads)
            flops = flops_per_step(cfg)
            rate, call_rate = train_rates(cfg)
            limit = peaks[threads] * 1e9 / flops
            rows.append(
                dict(
                    rep=rep,
                    env=env,
                    agent=agent,
                    config=config,
                    threads=threads,
                    steps_per_second=rate,
                    call_steps_per_second=call_rate,
                    mflop_per_step=flops / 1e6,
                    matmul_gflops=peaks[threads],
                    limit_steps_per_second=limit,
                    percent_of_limit=100 * rate / limit,
                )
            )
            print_row(rows[-1])
    return rows


def print_row(row: dict) -> None:
    extra = ""
    if "limit_steps_per_second" in row:
        extra = (
            f" {row['call_steps_per_second']:9.0f} {row['mflop_per_step']:10.2f}"
            f" {row['limit_steps_per_second']:10.0f} {row['percent_of_limit']:6.0f}%"
        )
    print(
        f"rep {row['rep']} {row['env']:13s} {row['agent']:12s} {row['config']:15s}"
        f" {row['threads']:3d} {row['steps_per_second']:8.0f}{extra}",
        flush=True,
    )


def with_ratios(runs: pd.DataFrame) -> pd.DataFrame:
    """``x_ref``: each row's steps/s over the mean reference-code rate of its env and agent."""
    ref = runs[runs["config"] == REFERENCE_CODE].groupby(["env", "agent"])["steps_per_second"]
    base = ref.mean().rename("reference_code_steps_per_second")
    runs = runs.merge(base, left_on=["env", "agent"], right_index=True, how="left")
    return runs.assign(x_ref=runs["steps_per_second"] / runs["reference_code_steps_per_second"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=40_000, help="env steps per gradvar run")
    p.add_argument(
        "--episodes-per-update",
        type=lambda v: [int(x) for x in split_list(v)],
        default=[2, 16, 32],
        help="comma-separated episodes per update of the shipped-config rows",
    )
    p.add_argument("--threads", type=lambda v: [int(x) for x in split_list(v)], default=[1, 2])
    p.add_argument("--envs", type=split_list, default=["heavenhell-3", "cleaner"])
    p.add_argument("--agents", type=split_list, default=["asym-ac", "asym-ac-ais"])
    p.add_argument("--reps", type=int, default=2)
    p.add_argument("--reference-code", choices=("auto", "none"), default="auto")
    p.add_argument("--reference-sources", type=Path, help="local checkouts of the reference")
    p.add_argument("--reference-workdir", type=Path, default=Path("runs/reference-code"))
    p.add_argument("--warmup", type=float, default=10.0, help="reference code: seconds")
    p.add_argument("--window", type=float, default=60.0, help="reference code: seconds")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/train_speed.csv"))
    args = p.parse_args()
    peaks = {t: matmul_gflops(t) for t in args.threads}
    print(
        f"{'':5s} {'env':13s} {'agent':12s} {'config':15s} {'thr':>3s} {'steps/s':>8s}"
        f" {'call st/s':>9s} {'MFLOP/step':>10s} {'limit st/s':>10s} {'% limit':>7s}"
    )
    runs = pd.DataFrame([row for rep in range(args.reps) for row in measure_rep(args, rep, peaks)])
    runs = with_ratios(runs)
    header = write_benchmark_csv(args.out, runs, "benchmarks/train.py")
    table = runs.groupby(["env", "agent", "config", "threads"], sort=False).agg(
        steps_min=("steps_per_second", "min"),
        steps_max=("steps_per_second", "max"),
        x_ref_min=("x_ref", "min"),
        x_ref_max=("x_ref", "max"),
    )
    print(header + table.to_string(float_format=lambda v: f"{v:.2f}" if v < 100 else f"{v:.0f}"))


if __name__ == "__main__":
    main()
