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

import numpy as np
import torch

from agents import LoadedAgent, sample_episodes
from agents.a2c import critic_loss, q_hat
from agents.critics import Critic, build_critic
from agents.train import make_env
from gradvar.measure.estimators import fit_of, with_fit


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
    loaded: LoadedAgent, kinds: tuple[str, ...], fit: CriticFit, seed: int, fits: int = 1
) -> dict[str, Critic]:
    """Fresh critics of each kind in ``kinds`` (h, hs, s) fitted to the frozen policy, ``fits``
    times independently: keys ``h``, ``hs``, ... for the first fit and ``h@2``, ... for the
    others (:func:`gradvar.measure.estimators.with_fit`).

    The fits share one batched sampler, each on its own ``episodes_per_update`` copies, so
    that their episodes are distinct and i.i.d. while the per-step cost is paid once; each
    has its own initialisation. Every kind of one fit sees the same episodes.
    """
    if fits < 1:
        raise ValueError(f"fits must be >= 1, got {fits}")
    cfg = loaded.config
    per_fit = fit.episodes_per_update
    env = make_env(cfg, per_fit * fits, seed=seed)
    probe = env.single_observation_space, int(env.single_action_space.n), env.single_state_space
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    names = [(with_fit(k, f), k) for f in range(1, fits + 1) for k in kinds]
    critics = {name: build_critic(k, cfg, *probe) for name, k in names}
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
            for name in critics:
                targets[name].load_state_dict(critics[name].state_dict())
        batch = sample_episodes(env, policy, agent.initial_hidden(env.num_envs), gen)
        parts = (
            [batch]
            if fits == 1
            else [batch.select(slice(f * per_fit, (f + 1) * per_fit)) for f in range(fits)]
        )
        for name, _ in names:
            part = parts[fit_of(name)[1] - 1]
            with torch.no_grad():
                y = q_hat(part, targets[name](part), capped)
            loss = critic_loss(critics[name](part), y, part)
            opts[name].zero_grad(set_to_none=True)
            loss.backward()
            opts[name].step()
    for c in critics.values():
        c.eval().requires_grad_(False)
    return critics


def fit_critic_sets(
    loaded: LoadedAgent, kinds: tuple[str, ...], fit: CriticFit, seed: int
) -> dict[str, Critic]:
    """Critics for ``kinds`` written with their fit (``h``, ``hs``, ``h@2``, ...): the kinds
    of the first fit and those repeated by the later ones (:func:`fit_critics`); a kind only
    the first fit asks for (``s``) is fitted once, from its own stream."""
    by_fit: dict[int, set[str]] = {}
    for name in kinds:
        base, k = fit_of(name)
        by_fit.setdefault(k, set()).add(base)
    if not by_fit:
        return {}
    fits = max(by_fit)
    repeated = tuple(sorted(set.intersection(*(by_fit.get(k, set()) for k in range(1, fits + 1)))))
    critics = fit_critics(loaded, repeated, fit, seed, fits=fits) if repeated else {}
    once = tuple(sorted(by_fit.get(1, set()) - set(repeated)))
    if once:
        once_seed = int(np.random.SeedSequence([seed, 0x6F6E6365]).generate_state(1)[0])
        critics.update(fit_critics(loaded, once, fit, once_seed))
    return critics
