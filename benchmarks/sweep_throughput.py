"""Total env steps per second of a grid of seeds, lockstep against one process per seed.

Run: python benchmarks/sweep_throughput.py [--k 4,8,16] [--cores N] [--warmup 20] [--window 60]
         [--out benchmarks/results/sweep_throughput.csv]

For each (env, agent) at its shipped config (agents/configs/<env>.json, 2 episodes per update)
and each K, on a machine of N cores (all of them by default), in one run:

- ``per-seed``: one process per seed, N at a time, 1 thread each (``gradvar sweep``'s default);
- ``lockstep``: N processes of K seeds each (``agents.train_lockstep``), 1 thread each;
- ``lockstep-1p``: one process of K seeds with N threads;

and the ratios of the lockstep rows to ``per-seed``. Every process runs the training loop's
sampling and update (``agents.train``'s, or ``agents.train_lockstep``'s for a stack of seeds)
for ``--warmup`` seconds, then counts the env steps of its seeds over a ``--window`` of
seconds; all processes of a row run at once, so the row's figure is the sum of their rates.

Two phases: ``early`` (fresh networks: Heaven-Hell episodes run to the 100-step cap) and
``late`` (episodes cut at ``--late-steps``, 10 by default, the length of a solved Heaven-Hell
episode, where the per-update cost dominates).

Prints one line per row as it is measured and writes every row to ``--out`` (CSV, a first
comment line with the version, commit, machine, date and command).

The figures are only meaningful from a quiet machine: any other load on the cores changes
them (and the ratios, since the rows do not meet it alike).
"""

from __future__ import annotations

import argparse
import os
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import pandas as pd
import torch

from agents.a2c import Learner, update, update_seeds
from agents.config import resolve
from agents.io import write_benchmark_csv
from agents.rollout import sample_episodes, sample_seed_blocks
from agents.stacked import stack_agents, stacked_policy_step
from agents.train import build_agent, entropy_weight, make_env, stream_seeds

CASES = [
    ("heavenhell-3", "asym-ac"),
    ("heavenhell-3", "asym-ac-ais"),
    ("cleaner", "asym-ac"),
]


def seed_rate(
    env: str,
    agent: str,
    seeds: list[int],
    threads: int,
    max_steps: int | None,
    warmup: float,
    window: float,
) -> float:
    """Env steps/s of ``seeds`` trained in one process (stacked when several) over ``window``
    seconds after ``warmup`` seconds."""
    torch.set_num_threads(threads)
    overrides = {"episodes_per_update": 2}
    if max_steps is not None:
        overrides["max_episode_steps"] = max_steps
    cfgs = [resolve(env, agent, {**overrides, "seed": s}) for s in seeds]
    agents_ = []
    for cfg in cfgs:
        torch.manual_seed(cfg.seed)
        agents_.append(build_agent(cfg))
    cfg = cfgs[0]
    E = cfg.episodes_per_update
    envs = [make_env(c, E, seed=stream_seeds(c.seed)[0]) for c in cfgs]
    gens = [torch.Generator().manual_seed(stream_seeds(c.seed)[1]) for c in cfgs]
    stacked = len(seeds) > 1
    model = stack_agents(agents_) if stacked else agents_[0]
    learner = Learner.build(model, cfg)
    env_steps, counting, counted = 0, False, 0
    start = time.perf_counter()
    while True:
        now = time.perf_counter()
        if not counting and now - start >= warmup:
            counting, start, counted = True, now, 0
        elif counting and now - start >= window:
            return counted / (now - start)
        if stacked:
            batch = sample_seed_blocks(
                envs, stacked_policy_step(model), model.initial_hidden(len(seeds) * E), gens
            )
            weight = torch.tensor([entropy_weight(cfg, env_steps)] * len(seeds))
            update_seeds(learner, batch, cfg, weight)
        else:
            batch = sample_episodes(
                envs[0], model.frozen_policy_step(), model.initial_hidden(E), gens[0]
            )
            update(learner, batch, cfg, entropy_weight(cfg, env_steps))
        env_steps += batch.num_steps // len(seeds)
        counted += batch.num_steps


def row_rate(
    pool: ProcessPoolExecutor,
    env: str,
    agent: str,
    groups: list[list[int]],
    threads: int,
    max_steps: int | None,
    warmup: float,
    window: float,
) -> float:
    """The summed rate of ``groups`` of seeds, one process each, all at once."""
    futures = [
        pool.submit(seed_rate, env, agent, g, threads, max_steps, warmup, window) for g in groups
    ]
    return sum(f.result() for f in futures)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--k", default="4,8,16", help="seeds per lockstep process")
    p.add_argument("--cores", type=int, default=os.cpu_count())
    p.add_argument("--warmup", type=float, default=20.0, help="seconds before counting")
    p.add_argument("--window", type=float, default=60.0, help="seconds counted")
    p.add_argument("--late-steps", type=int, default=10, help="episode cap of the late phase")
    p.add_argument("--cases", default=",".join(f"{e}:{a}" for e, a in CASES))
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/sweep_throughput.csv"))
    args = p.parse_args()
    cores = args.cores
    ks = [int(k) for k in args.k.split(",")]
    print(f"{cores} cores, warm-up {args.warmup:g} s, window {args.window:g} s")
    print(
        f"{'env':13s} {'agent':12s} {'phase':5s} {'K':>3s} {'per-seed':>9s} "
        f"{'lockstep':>9s} {'ratio':>6s} {'lockstep-1p':>11s} {'ratio':>6s}"
    )
    rows = []
    with ProcessPoolExecutor(max_workers=cores, mp_context=get_context("spawn")) as pool:
        for case in args.cases.split(","):
            env, agent = case.split(":")
            for phase, cap in (("early", None), ("late", args.late_steps)):
                timing = (args.warmup, args.window)
                single = row_rate(pool, env, agent, [[s] for s in range(cores)], 1, cap, *timing)
                for k in ks:
                    groups = [list(range(c * k, (c + 1) * k)) for c in range(cores)]
                    lock = row_rate(pool, env, agent, groups, 1, cap, *timing)
                    one = row_rate(pool, env, agent, [list(range(k))], cores, cap, *timing)
                    row = dict(
                        env=env,
                        agent=agent,
                        phase=phase,
                        k=k,
                        cores=cores,
                        per_seed=single,
                        lockstep=lock,
                        lockstep_ratio=lock / single,
                        lockstep_1p=one,
                        lockstep_1p_ratio=one / single,
                    )
                    rows.append(row)
                    print(
                        f"{env:13s} {agent:12s} {phase:5s} {k:3d} {single:9.0f} {lock:9.0f} "
                        f"{row['lockstep_ratio']:5.2f}x {one:11.0f} "
                        f"{row['lockstep_1p_ratio']:5.2f}x",
                        flush=True,
                    )
    write_benchmark_csv(args.out, pd.DataFrame(rows), "benchmarks/sweep_throughput.py")
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
