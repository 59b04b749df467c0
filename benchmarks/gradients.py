"""Per-episode gradient engine against its physical limit and against the naive loop.

Run: python benchmarks/gradients.py [--episodes 256] [--estimators 6] [--repeats 3]

For an untrained asym-ac policy at the default network sizes (the default config: GRU 128, heads
512-256) on heavenhell-3 (episodes capped at 100 steps) and cleaner, with a bank of N episodes
and E estimators (random weights), times

  (a) the physical limit: ``mean_gradient`` = one forward over the bank + one ordinary backward
      per estimator of the summed objective (packed nn.GRU, autograd);
  (b) the batched per-episode engine ``per_episode_gradients`` (fused, default chunk), its
      chunks consumed and dropped; (b') the same with ``reuse_buffer=True`` (one output buffer
      for all chunks, as a streaming consumer like ``minibatch_estimates`` can use it);
  (v) the torch.func route ``per_episode_gradients(method="vmap")`` on a subset, extrapolated;
  (c) the naive loop ``naive_per_episode_gradients`` on a subset, extrapolated;

with torch.set_num_threads(1) and (2). Each figure is the minimum over ``--repeats`` runs, as
wall time and as process CPU time (on a shared machine the wall time includes waiting for a
core; the CPU time does not, and with 2 threads it sums both). Subsets are every k-th episode of
the bank and are extrapolated by N / n (marked with ~). The engine's bank sum is checked against
(a) before timing.
"""

from __future__ import annotations

import argparse
import time

import torch

from agents.config import resolve
from agents.rollout import sample_episodes
from agents.train import build_agent, make_env
from gradvar.measure.gradients import (
    default_chunk,
    mean_gradient,
    naive_per_episode_gradients,
    num_params,
    per_episode_gradients,
)

ENVS = {"heavenhell-3": dict(max_episode_steps=100), "cleaner": {}}


def timed(fn, repeats: int) -> tuple[float, float]:
    """(min wall seconds, min CPU seconds) of ``fn()`` over ``repeats`` runs."""
    wall, cpu = float("inf"), float("inf")
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall = min(wall, time.perf_counter() - w0)
        cpu = min(cpu, time.process_time() - c0)
    return wall, cpu


def consume(it) -> None:
    for _ in it:
        pass


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=256, help="bank size N")
    parser.add_argument("--estimators", type=int, default=6, help="E")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--naive-episodes", type=int, default=16, help="subset for (c)")
    parser.add_argument("--vmap-episodes", type=int, default=32, help="subset for (v)")
    parser.add_argument("--chunk", type=int, default=None, help="engine chunk (default: auto)")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--envs", nargs="+", default=list(ENVS))
    args = parser.parse_args()
    N, E = args.episodes, args.estimators

    rows = []
    for env in args.envs:
        torch.manual_seed(0)
        cfg = resolve(env, "asym-ac", ENVS.get(env, {}))
        agent = build_agent(cfg)
        for p in agent.parameters():
            p.requires_grad_(False)
        bank = sample_episodes(
            make_env(cfg, N, seed=0),
            agent.frozen_policy_step(),
            agent.initial_hidden(N),
            torch.Generator().manual_seed(0),
        )
        weights = torch.randn(E, N, bank.horizon, generator=torch.Generator().manual_seed(1))
        chunk = args.chunk or default_chunk(agent, bank, E)
        print(
            f"{env}: P = {num_params(agent)}, N = {N} episodes, {bank.num_steps} steps "
            f"(mean length {bank.lengths.float().mean():.1f}, max {bank.horizon}), E = {E}, "
            f"engine chunk = {chunk} episodes ({E * chunk * num_params(agent) * 4 / 1e6:.0f} MB)"
        )

        # correctness first: the engine's bank sum equals the physical limit's
        ref = mean_gradient(agent, bank, weights).mean
        total = torch.zeros_like(ref)
        for g in per_episode_gradients(agent, bank, weights, chunk=chunk):
            total += g.sum(dim=1)
        err = float(((total / N - ref).norm(dim=1) / ref.norm(dim=1)).max())
        print(f"  check: max_e ||sum_i g_i / N - mean_gradient|| / ||mean_gradient|| = {err:.1e}")

        def subset(n: int):
            idx = torch.arange(0, N, max(1, N // n))[:n]
            return bank.select(idx), weights[:, idx][:, :, : int(bank.lengths[idx].max())], len(idx)

        naive_bank, naive_w, n_naive = subset(args.naive_episodes)
        vmap_bank, vmap_w, n_vmap = subset(args.vmap_episodes)
        for threads in args.threads:
            torch.set_num_threads(threads)
            a = timed(lambda: mean_gradient(agent, bank, weights), args.repeats)
            b = timed(
                lambda: consume(per_episode_gradients(agent, bank, weights, chunk=chunk)),
                args.repeats,
            )
            br = timed(
                lambda: consume(
                    per_episode_gradients(agent, bank, weights, chunk=chunk, reuse_buffer=True)
                ),
                args.repeats,
            )
            v = timed(
                lambda: consume(
                    per_episode_gradients(
                        agent, vmap_bank, vmap_w, chunk=min(chunk, 8), method="vmap"
                    )
                ),
                1,
            )
            c = timed(lambda: naive_per_episode_gradients(agent, naive_bank, naive_w), 1)
            v = tuple(x * N / n_vmap for x in v)
            c = tuple(x * N / n_naive for x in c)
            rows.append((env, threads, a, b, br, v, c))

    print()
    print(
        f"N = {N} episodes, E = {E}; seconds as wall / CPU; ~ = extrapolated from a subset "
        f"({args.vmap_episodes} episodes for vmap, {args.naive_episodes} for naive)"
    )
    head = (
        f"{'env':13s} {'thr':>3s} {'(a) limit':>13s} {'(b) engine':>13s} "
        f"{'(b_) reuse':>13s} {'(v) vmap ~':>13s} {'(c) naive ~':>13s} {'b/a':>11s} "
        f"{'b_/a':>11s} {'c/b':>11s} {'v/b':>11s}"
    )
    print(head)
    print("-" * len(head))
    for env, threads, a, b, br, v, c in rows:

        def pair(x):
            return f"{x[0]:6.2f}/{x[1]:6.2f}"

        def ratio(x, y):
            return f"{x[0] / y[0]:5.2f}/{x[1] / y[1]:5.2f}"

        print(
            f"{env:13s} {threads:3d} {pair(a):>13s} {pair(b):>13s} {pair(br):>13s} "
            f"{pair(v):>13s} {pair(c):>13s} {ratio(b, a):>11s} {ratio(br, a):>11s} "
            f"{ratio(c, b):>11s} {ratio(v, b):>11s}"
        )


if __name__ == "__main__":
    main()
