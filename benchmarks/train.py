"""Env steps per second of `gradvar train` against the reference and the arithmetic limit.

Run: python benchmarks/train.py [--steps 40000] [--episodes-per-update 1,2,16] [--threads 1,2].
For asym-ac and asym-ac-ais on heavenhell-3 and cleaner at the default network sizes, with 1 and 2
torch threads (by default), and 1 episode per update (the reference's setting), 2 (the shipped
configs') and 16 (by default), prints:
- steps/s of the real training loop (`agents.train`, fresh run, no evaluation during training),
  as the run logs it, and of the whole call (set-up and the final evaluation included);
- the ratio to the reference implementation's 1,100-1,400 steps/s (its midpoint, 1,250);
- FLOPs per env step (torch's FlopCounterMode over one sampling + update, matmuls only);
- the machine's measured fp32 matmul throughput and the resulting arithmetic limit in steps/s,
  and how close training gets to it.
"""

from __future__ import annotations

import argparse
import itertools
import tempfile
import time

import pandas as pd
import torch
from torch.utils.flop_counter import FlopCounterMode

import agents
from agents.a2c import Learner, update
from agents.config import resolve
from agents.rollout import sample_episodes

REFERENCE_STEPS_PER_SECOND = 1250.0


def matmul_gflops(threads: int) -> float:
    torch.set_num_threads(threads)
    a, b = torch.randn(1024, 512), torch.randn(512, 512)
    for _ in range(5):
        a @ b
    n, start = 40, time.perf_counter()
    for _ in range(n):
        a @ b
    return 2 * 1024 * 512 * 512 * n / (time.perf_counter() - start) / 1e9


def flops_per_step(cfg) -> float:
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40_000, help="env steps per measurement")
    parser.add_argument(
        "--episodes-per-update",
        default="1,2,16",
        help="comma-separated episodes per update to measure",
    )
    parser.add_argument("--threads", default="1,2", help="comma-separated torch thread counts")
    parser.add_argument("--envs", default="heavenhell-3,cleaner", help="comma-separated envs")
    parser.add_argument("--agents", default="asym-ac,asym-ac-ais", help="comma-separated agents")
    args = parser.parse_args()
    batches = [int(x) for x in args.episodes_per_update.split(",")]
    thread_counts = [int(x) for x in args.threads.split(",")]
    print(
        f"{'env':13s} {'agent':12s} {'thr':>3s} {'ep/up':>5s} {'steps/s':>8s} {'x ref':>6s} "
        f"{'call st/s':>9s} "
        f"{'MFLOP/step':>10s} {'GFLOP/s mm':>10s} {'limit st/s':>10s} {'% limit':>7s}"
    )
    for threads in thread_counts:
        peak = matmul_gflops(threads)
        for env, agent, episodes in itertools.product(
            args.envs.split(","), args.agents.split(","), batches
        ):
            cfg = resolve(
                env,
                agent,
                dict(
                    steps=args.steps,
                    threads=threads,
                    episodes_per_update=episodes,
                    checkpoint_every=10**6,
                    eval_episodes=4,
                ),
            )
            torch.set_num_threads(threads)
            flops = flops_per_step(cfg)
            rate, call_rate = train_rates(cfg)
            limit = peak * 1e9 / flops
            print(
                f"{env:13s} {agent:12s} {threads:3d} {episodes:5d} {rate:8.0f} "
                f"{rate / REFERENCE_STEPS_PER_SECOND:5.1f}x {call_rate:9.0f} {flops / 1e6:10.2f} "
                f"{peak:10.0f} {limit:10.0f} {100 * rate / limit:6.0f}%",
                flush=True,
            )


if __name__ == "__main__":
    main()
