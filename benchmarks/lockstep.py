"""Several seeds trained in lockstep (agents.stacked) against one seed at a time, 1 episode each.

Prints env steps/s of sampling + update for K seeds stacked (K episodes per iteration, one per
seed) beside one seed's sample + update with 1 episode, measured in the same run, and the
ratio to the reference's 1,250 env steps/s.

    python benchmarks/lockstep.py --iters 30 --threads 1
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import torch

from agents import stacked
from agents.a2c import Learner, update, update_seeds
from agents.config import resolve
from agents.rollout import sample_episodes
from agents.train import build_agent, make_env

REFERENCE = 1250.0


def rate(cfg, seeds: int, iters: int) -> float:
    agents = []
    for k in range(seeds):
        torch.manual_seed(k)
        agents.append(build_agent(cfg))
    agent = stacked.stack_agents(agents) if seeds > 1 else agents[0]
    learner = Learner.build(agent, cfg)
    env = make_env(cfg, seeds, seed=1)
    gen = torch.Generator().manual_seed(0)
    steps, start = 0, time.perf_counter()
    for _ in range(iters):
        if seeds > 1:
            batch = sample_episodes(env, stacked.stacked_policy_step(agent),
                                    agent.initial_hidden(seeds), gen)
            update_seeds(learner, replace(batch, seeds=seeds), cfg, torch.full((seeds,), 0.5))
        else:
            batch = sample_episodes(env, agent.frozen_policy_step(), agent.initial_hidden(1), gen)
            update(learner, batch, cfg, 0.5)
        steps += batch.num_steps
    return steps / (time.perf_counter() - start)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--iters", type=int, default=30)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seeds", default="1,8,16,32")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    for env, agent in [("heavenhell-3", "asym-ac"), ("heavenhell-3", "asym-ac-ais"),
                       ("cleaner", "asym-ac"), ("cleaner", "asym-ac-ais")]:
        cfg = resolve(env, agent, {"episodes_per_update": 1})
        for k in (int(s) for s in args.seeds.split(",")):
            r = rate(cfg, k, args.iters if k > 1 else args.iters * 8)
            print(f"{env:13s} {agent:12s} seeds={k:3d} threads={args.threads}: "
                  f"{r:7.0f} env steps/s ({r / REFERENCE:.1f}x)", flush=True)


if __name__ == "__main__":
    main()
