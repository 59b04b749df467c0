"""Fit V(h), V(h, s) and V(s) for a frozen policy on the same data with the same budget.

The run's own critic was trained while the policy moved and only one kind exists per agent, so a
fair comparison of HOPG and SHPG fits every critic kind afresh: the same on-policy batches, the
same number of updates, the same optimiser and the same TD targets as the agent's training
(``agents.a2c.q_hat`` with the run's Q estimator), target networks synced at the same period;
targets of a truncated episode stop at the cap, as the measured objective does.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch

from agents import LoadedAgent, sample_episodes
from agents.a2c import critic_loss, q_hat
from agents.critics import Critic, build_critic
from agents.train import make_env


@dataclass
class CriticFit:
    """How the critics of a measurement are fitted (recorded in the measurement's config)."""

    updates: int = 200
    """Gradient steps per critic."""
    episodes_per_update: int = 16
    """Fresh on-policy episodes per step (the same episodes for every critic)."""
    lr: float = 1e-3
    """Adam learning rate (eps as the run's critic)."""
    target_every: int = 20
    """Sync the target critics every this many steps."""


def fit_critics(
    loaded: LoadedAgent, kinds: tuple[str, ...], fit: CriticFit, seed: int
) -> dict[str, Critic]:
    """Fresh critics of each kind in ``kinds`` (h, hs, s) fitted to the frozen policy."""
    cfg = loaded.config
    env = make_env(cfg, fit.episodes_per_update, seed=seed)
    probe = env.single_observation_space, int(env.single_action_space.n), env.single_state_space
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    critics = {k: build_critic(k, cfg, *probe) for k in kinds}
    targets = {k: copy.deepcopy(c).requires_grad_(False) for k, c in critics.items()}
    opts = {
        k: torch.optim.Adam(c.parameters(), lr=fit.lr, eps=cfg.critic_eps, fused=True)
        for k, c in critics.items()
    }
    agent = loaded.agent
    policy = agent.frozen_policy_step()  # the policy is fixed while the critics fit
    # the measured objective is the return up to the episode cap (the estimators, the oracle and
    # mc all stop there), so the critics learn that value: no bootstrap at a truncation
    capped = cfg.replace(bootstrap_truncation=False)
    for step in range(fit.updates):
        if step % fit.target_every == 0:
            for k in kinds:
                targets[k].load_state_dict(critics[k].state_dict())
        batch = sample_episodes(env, policy, agent.initial_hidden(env.num_envs), gen)
        for k in kinds:
            with torch.no_grad():
                y = q_hat(batch, targets[k](batch), capped)
            loss = critic_loss(critics[k](batch), y, batch)
            opts[k].zero_grad(set_to_none=True)
            loss.backward()
            opts[k].step()
    for c in critics.values():
        c.eval().requires_grad_(False)
    return critics
