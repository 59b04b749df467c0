"""The measurement's gradient phase and its streaming reference against their physical limits.

Run: python benchmarks/measure.py [--episodes 256] [--ref-episodes 2048] [--threads 1]

For an untrained asym-ac policy at the default sizes on heavenhell-3 (cap 100) and cleaner, with a
bank of N episodes, the weightings of the env's default measurement (every estimator, refit and
decomposition term, in both forms) and minibatch sizes 1..16, times in one run:
  (m) the measurement: per-episode gradients streamed into minibatch draws and the streaming
      statistics of every (estimator, M), as `gradvar measure` runs it (the estimators at
      every M against a reference with 8 groups, the auxiliary weightings at M = 1 only, the
      stream's buffers reused across chunks);
  (a) the limit: one forward pass over the bank plus one backward per weighting;
  (n) the naive loop: for every M, draw and weighting, one backward over the draw's episodes
      (timed on a few draws per M and extrapolated, marked ~).
and prints (m)/(a) and (n)/(m).

Then, for every built-in env at its shipped config (untrained asym-ac policy at the default
sizes, its own episode cap), the streaming reference as `gradvar measure` runs it by default
(``mc-baseline`` weights from a history critic, chunks of 256 episodes sampled in one batched
env, one forward and one backward of each chunk's summed weighted log-probabilities), over
``--ref-episodes`` episodes, against its arithmetic limit: the forward and backward alone
(``summed_gradient``) over the same number of episodes. Prints the reference's episodes per
second and limit / reference (1 = no time outside the forward and backward; the target is
>= 0.5).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

import envs
from agents import LoadedAgent
from agents.config import resolve
from agents.rollout import sample_episodes
from agents.train import build_agent, make_env
from gradvar.measure.config import defaults_for
from gradvar.measure.critic_fit import CriticFit, fit_critics
from gradvar.measure.estimators import AUXILIARY, WeightInputs, fit_of, weights
from gradvar.measure.gradients import (
    large_blocks_mapped,
    mean_gradient,
    minibatch_estimates,
    num_params,
    per_episode_gradients,
    summed_gradient,
)
from gradvar.measure.reference import ReferenceBudget, stream_reference
from gradvar.measure.run import measured_names
from gradvar.measure.stats import ReferenceGroups, StreamingEstimates

SIZES = (1, 2, 4, 8, 16)
GROUPS = 8


def streamed_rows(env: str) -> list[tuple[str, bool]]:
    """(weighting, auxiliary) for every row the env's default measurement streams."""
    mc = defaults_for(env)[0]
    names = measured_names(mc)
    return [(f"{f}:{e}", fit_of(e)[0] in AUXILIARY) for f in mc.forms for e in names]


def bank_and_agent(env: str, episodes: int):
    cfg = resolve(env, "asym-ac", {"max_episode_steps": 100})
    torch.manual_seed(0)
    agent = build_agent(cfg).requires_grad_(False)
    batch = sample_episodes(
        make_env(cfg, episodes, seed=0),
        agent.frozen_policy_step(),
        agent.initial_hidden(episodes),
        torch.Generator().manual_seed(0),
    )
    w = torch.randn(len(streamed_rows(env)), batch.batch_size, batch.horizon) * batch.mask
    return agent, batch, w


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def measurement(agent, batch, w, rows: list[tuple[str, bool]]) -> None:
    p = num_params(agent)
    g_ref = torch.randn(p)
    groups = ReferenceGroups.of(g_ref + torch.randn(GROUPS, p))
    sinks = {
        (name, m): StreamingEstimates(g_ref, m, ref_groups=None if auxiliary else groups)
        for name, auxiliary in rows
        for m in SIZES
        if m == 1 or not auxiliary
    }
    stream = per_episode_gradients(agent, batch, w, reuse_buffer=True)
    with large_blocks_mapped():
        minibatch_estimates(
            stream, SIZES, sinks, estimators=[n for n, _ in rows], reuse_buffers=True
        )
    for s in sinks.values():
        _ = s.trace_cov  # the statistics a summary reads, without the bootstrap


def naive_draw(agent, sub, w_sub) -> None:
    """One minibatch the naive way: a forward, then one backward per weighting."""
    params = [p for n, p in agent.named_parameters() if n.startswith(("actor_encoder.", "policy."))]
    for p in params:
        p.requires_grad_(True)
    logp, _ = agent.log_probs(sub)
    for e in range(w_sub.shape[0]):
        torch.autograd.grad((w_sub[e] * logp).sum(), params, retain_graph=e + 1 < w_sub.shape[0])
    for p in params:
        p.requires_grad_(False)


def naive_loop(agent, batch, w, draws_per_size: int = 3) -> float:
    """Seconds for the whole naive loop, extrapolated from ``draws_per_size`` draws per M."""
    total = 0.0
    for m in SIZES:
        n_draws = batch.batch_size // m
        tried = min(draws_per_size, n_draws)
        spent = 0.0
        for k in range(tried):
            sub = batch.select(slice(k * m, (k + 1) * m))
            spent += timed(lambda: naive_draw(agent, sub, w[:, k * m : (k + 1) * m, : sub.horizon]))
        total += spent / tried * n_draws
    return total


def reference_rates(env: str, episodes: int) -> tuple[float, float, float]:
    """(episodes/s of the streaming reference, seconds of it, seconds of its limit)."""
    cfg = resolve(env, "asym-ac")
    torch.manual_seed(0)
    agent = build_agent(cfg).requires_grad_(False)
    loaded = LoadedAgent(agent, cfg, 0, Path(env))
    critic = fit_critics(loaded, ("h",), CriticFit(updates=1, episodes_per_update=2), seed=0)

    def weigh(chunk):
        with torch.no_grad():
            values = {"h": critic["h"](chunk).double()}
        return weights(("mc-baseline",), WeightInputs(chunk, cfg.gamma, values))

    # a target no split half reaches: the reference runs to its episode budget
    budget = ReferenceBudget(target=1 - 1e-12, max_episodes=episodes, max_seconds=1e9)
    start = time.perf_counter()
    streamed = stream_reference(loaded, weigh, budget, seed=1)
    t_ref = time.perf_counter() - start
    t_limit = 0.0
    size = budget.chunk
    for k in range(streamed.episodes // size):
        chunk = loaded.sample(size, seed=100 + k)
        w = weigh(chunk)
        t_limit += timed(lambda: summed_gradient(agent, chunk, w))
    t_limit *= streamed.episodes / (size * (streamed.episodes // size))
    return streamed.episodes / t_ref, t_ref, t_limit


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=256)
    parser.add_argument("--ref-episodes", type=int, default=2048)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(
        f"{'env':13s} {'N':>5s} {'steps':>7s} {'(m) s':>7s} {'(a) s':>7s} {'~(n) s':>8s}"
        f" {'m/a':>5s} {'n/m':>6s}"
    )
    for env in ("heavenhell-3", "cleaner"):
        agent, batch, w = bank_and_agent(env, args.episodes)
        t_m = timed(lambda: measurement(agent, batch, w, streamed_rows(env)))
        t_a = timed(lambda: mean_gradient(agent, batch, w))
        t_n = naive_loop(agent, batch, w)
        print(
            f"{env:13s} {batch.batch_size:5d} {batch.num_steps:7d} {t_m:7.1f} {t_a:7.1f}"
            f" {t_n:8.1f} {t_m / t_a:5.2f} {t_n / t_m:6.1f}"
        )
    print()
    print(
        f"{'env':13s} {'N':>6s} {'episodes/s':>10s} {'ref s':>7s} {'limit s':>8s} {'limit/ref':>9s}"
    )
    for env in envs.names():
        rate, t_ref, t_limit = reference_rates(env, args.ref_episodes)
        print(
            f"{env:13s} {args.ref_episodes:6d} {rate:10.1f} {t_ref:7.1f} {t_limit:8.1f}"
            f" {t_limit / t_ref:9.2f}"
        )


if __name__ == "__main__":
    main()
