"""Fit V(h), V(h, s) and V(s) for a frozen policy on the same data with the same budget.

The run's own critic was trained while the policy moved and only one kind exists per agent, so a
fair comparison of HOPG and SHPG fits every critic kind afresh: the same on-policy batches, the
same number of updates, the same optimiser and the same TD targets as the agent's training
(``agents.a2c.q_hat`` with the run's Q estimator), target networks synced at the same period;
targets of a truncated episode stop at the cap, as the measured objective does.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass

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
    others (:func:`gradvar.measure.estimators.with_fit`)."""
    if fits < 1:
        raise ValueError(f"fits must be >= 1, got {fits}")
    return _fit(loaded, [(f, k) for f in range(1, fits + 1) for k in kinds], fit, seed)


def fit_critic_sets(
    loaded: LoadedAgent,
    kinds: tuple[str, ...],
    fit: CriticFit,
    seed: int,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Critic]:
    """Critics for ``kinds`` written with their fit (``h``, ``hs``, ``s``, ``h@2``, ...), all
    fitted in one pass (:func:`fit_critics`); a kind only some fits ask for is fitted in those.
    ``progress`` is called after every update with the updates done."""
    wanted = sorted({fit_of(name)[::-1] for name in kinds})  # (fit, kind), fit 1's first
    return _fit(loaded, wanted, fit, seed, progress) if wanted else {}


def _fit(
    loaded: LoadedAgent,
    wanted: list[tuple[int, str]],
    fit: CriticFit,
    seed: int,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Critic]:
    """Fit one critic per (fit, kind) of ``wanted``.

    The fits share one batched sampler, each on its own ``episodes_per_update`` copies, so
    their episodes are distinct and i.i.d. while the per-step cost is paid once; every critic
    has its own initialisation, and every kind of one fit sees the same episodes.
    """
    cfg = loaded.config
    per_fit = fit.episodes_per_update
    fits = max(f for f, _ in wanted)
    env = make_env(cfg, per_fit * fits, seed=seed)
    probe = env.single_observation_space, int(env.single_action_space.n), env.single_state_space
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    names = [(with_fit(k, f), k, f) for f, k in wanted]
    critics = {name: build_critic(k, cfg, *probe) for name, k, _ in names}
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
        for name, _, f in names:
            part = parts[f - 1]
            with torch.no_grad():
                y = q_hat(part, targets[name](part), capped)
            loss = critic_loss(critics[name](part), y, part)
            opts[name].zero_grad(set_to_none=True)
            loss.backward()
            opts[name].step()
        if progress is not None:
            progress(step + 1)
    for c in critics.values():
        c.eval().requires_grad_(False)
    return critics
