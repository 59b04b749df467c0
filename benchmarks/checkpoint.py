"""What a checkpoint costs as a run's metrics table grows, written whole or as a tail.

Run: python benchmarks/checkpoint.py [--rows 10000,50000,200000]. With a real Heaven-Hell-3
asym-ac learner (the default sizes) and metrics rows of the training loop's columns, prints per
table size:
- "whole": one checkpoint that rewrites metrics.parquet with every row (gradvar before the tail:
  O(rows) per checkpoint);
- "tail": one checkpoint that carries the rows since the last rewrite (a 30-s window's worth at
  the rate below) in latest.pt, plus its share of the rewrite done every
  ``agents.rowlog.WRITE_SECONDS``;
- each as a share of the training time between two checkpoints (``checkpoint_every`` updates at
  ``--steps-per-update`` env steps and ``--rate`` steps/s; the defaults are a late 3M-step
  Heaven-Hell-3 run: 30 steps per update, 2,500 steps/s).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch

import agents
from agents import checkpoint as ckpt
from agents.a2c import Learner
from agents.config import resolve
from agents.rowlog import WRITE_SECONDS, RowLog
from agents.train import Counters, checkpoint_payload

COLUMNS = (
    "return_mean",
    "length_mean",
    "entropy_weight",
    "critic_loss",
    "critic_grad_norm",
    "critic_explained_variance",
    "actor_grad_norm",
    "actor_loss",
    "entropy",
    "advantage_mean",
    "wall_time",
    "steps_per_second",
)


def rows(n: int, rng: np.random.Generator) -> list[dict]:
    values = rng.standard_normal((n, len(COLUMNS))).tolist()
    return [
        {
            "kind": "train",
            "env_steps": 30 * i,
            "update": i,
            "episodes": 2 * i,
            **dict(zip(COLUMNS, v)),
        }
        for i, v in enumerate(values)
    ]


def timed(fn, repeats: int = 3) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", default="10000,50000,200000")
    parser.add_argument("--steps-per-update", type=float, default=30.0)
    parser.add_argument("--rate", type=float, default=2500.0, help="training env steps/s")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = resolve("heavenhell-3", "asym-ac", {})
    learner = Learner.build(agents.build_agent(cfg), cfg)
    env = agents.make_env(cfg, 2, seed=0)
    payload = checkpoint_payload(cfg, learner, torch.Generator(), env, Counters())
    between = cfg.checkpoint_every * args.steps_per_update / args.rate  # training s per checkpoint
    window = int(WRITE_SECONDS * args.rate / args.steps_per_update)  # rows per rewrite
    rng = np.random.default_rng(0)
    print(
        f"one checkpoint every {between:.2f} s of training; metrics.parquet rewritten every "
        f"{WRITE_SECONDS:.0f} s ({window} rows)"
    )
    print(
        f"{'rows':>8s} {'whole ms':>9s} {'% train':>8s} {'tail ms':>8s} {'% train':>8s} "
        f"{'ratio':>6s}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        path, latest = Path(tmp) / "metrics.parquet", Path(tmp) / "latest.pt"
        for n in (int(x) for x in args.rows.split(",")):
            table = rows(n, rng)
            written = pd.DataFrame(table[:-window])

            def whole() -> None:
                ckpt.atomic_write_parquet(path, pd.DataFrame(table))
                ckpt.save(latest, payload)

            def log_of(tail: list[dict]) -> RowLog:
                log = RowLog("metrics")
                log.written, log.tail = written, tail
                return log

            def tail() -> None:  # a checkpoint halfway through a window: half a window of rows
                ckpt.save(latest, {**payload, **log_of(table[-window : -window // 2]).state()})

            def rewrite() -> None:
                log_of(table[-window:]).write(path, force=True)

            t_whole = timed(whole)
            t_tail = timed(tail) + timed(rewrite) * between / WRITE_SECONDS
            print(
                f"{n:8d} {1e3 * t_whole:9.0f} {100 * t_whole / between:7.0f}% "
                f"{1e3 * t_tail:8.0f} {100 * t_tail / between:7.1f}% "
                f"{t_whole / t_tail:5.1f}x",
                flush=True,
            )


if __name__ == "__main__":
    main()
