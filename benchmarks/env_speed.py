"""Env steps per second: one env in a Python loop vs make_batched at 1, 64 and 1024 copies.

Run: python benchmarks/env_speed.py [--seconds 1.0]. Uniformly random actions; prints one table with
the batched figures as ratios to the single env, all measured in this run.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import envs


def single_rate(name: str, seconds: float) -> float:
    env = envs.make(name)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    n_actions = env.action_space.n
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for a in rng.integers(n_actions, size=256):
            _, _, term, trunc, _ = env.step(int(a))
            if term or trunc:
                env.reset()
        steps += 256
    return steps / (time.perf_counter() - start)


def batched_rate(name: str, num_envs: int, seconds: float) -> float:
    env = envs.make_batched(name, num_envs, seed=0)
    rng = np.random.default_rng(0)
    env.reset()
    n_actions = env.single_action_space.n
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(16):
            env.step(rng.integers(n_actions, size=num_envs))
        steps += 16 * num_envs
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.0, help="time per measurement")
    args = parser.parse_args()
    print(
        f"{'env':14s} {'single':>10s} {'batch 1':>10s} {'batch 64':>11s} {'batch 1024':>12s}"
        f" {'x1024/single':>13s}"
    )
    for name in envs.names():
        single = single_rate(name, args.seconds)
        rates = [batched_rate(name, n, args.seconds) for n in (1, 64, 1024)]
        print(
            f"{name:14s} {single:10.0f} {rates[0]:10.0f} {rates[1]:11.0f} {rates[2]:12.0f}"
            f" {rates[2] / single:12.1f}x"
        )


if __name__ == "__main__":
    main()
