"""One A2C update on a batch of whole episodes: (AIS step), critic step(s), actor step.

Losses as in the reference: per episode, the critic loss is sum_t (V(x_t) - y_t)^2 with targets
from the target critic, and the actor loss is sum_t gamma^t A_t (-log pi(a_t | h_t)) plus the
entropy bonus; both are averaged over the episodes of the batch.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from torch import nn

from agents.agent import Agent
from agents.config import TrainConfig
from agents.critics import Critic
from agents.returns import next_values, q_estimates
from agents.rollout import EpisodeBatch


@dataclass
class Learner:
    """The agent with its optimisers and target critics: everything an update changes."""

    agent: Agent
    actor_opt: torch.optim.Adam
    critic_opt: torch.optim.Adam
    shadow_opt: torch.optim.Adam | None
    ais_opt: torch.optim.Adam | None
    target: Critic
    target_shadow: Critic | None

    @classmethod
    def build(cls, agent: Agent, cfg: TrainConfig) -> "Learner":
        enc = list(agent.actor_encoder.parameters())
        critic_params = list(agent.critic.parameters()) + (enc if agent.shared else [])

        def adam(params: list[nn.Parameter], lr: float, eps: float) -> torch.optim.Adam:
            return torch.optim.Adam(_unique(params), lr=lr, eps=eps)

        return cls(
            agent=agent,
            actor_opt=adam(enc + list(agent.policy.parameters()), cfg.actor_lr, cfg.actor_eps),
            critic_opt=adam(critic_params, cfg.critic_lr, cfg.critic_eps),
            shadow_opt=adam(list(agent.shadow.parameters()), cfg.critic_lr, cfg.critic_eps)
            if agent.shadow is not None else None,
            ais_opt=adam(list(agent.ais.parameters()) + enc, cfg.ais_lr, cfg.ais_eps)
            if agent.ais is not None else None,
            target=_frozen_copy(agent.critic),
            target_shadow=_frozen_copy(agent.shadow) if agent.shadow is not None else None,
        )

    def sync_targets(self) -> None:
        """Copy the online critics into the target critics."""
        self.target.load_state_dict(self.agent.critic.state_dict())
        if self.target_shadow is not None:
            self.target_shadow.load_state_dict(self.agent.shadow.state_dict())

    def optimisers(self) -> dict[str, torch.optim.Adam]:
        named = {"actor": self.actor_opt, "critic": self.critic_opt, "shadow": self.shadow_opt,
                 "ais": self.ais_opt}
        return {k: v for k, v in named.items() if v is not None}


def _unique(params: list[nn.Parameter]) -> list[nn.Parameter]:
    seen: dict[int, nn.Parameter] = {}
    for p in params:
        seen.setdefault(id(p), p)
    return list(seen.values())


def _frozen_copy(module: nn.Module) -> nn.Module:
    target = copy.deepcopy(module)
    for p in target.parameters():
        p.requires_grad_(False)
    return target


def _grad_norm(opt: torch.optim.Optimizer) -> float:
    grads = [p.grad.norm() for g in opt.param_groups for p in g["params"] if p.grad is not None]
    return float(torch.stack(grads).norm()) if grads else 0.0


def _step(opt: torch.optim.Optimizer, loss: torch.Tensor) -> float:
    opt.zero_grad(set_to_none=True)
    loss.backward()
    norm = _grad_norm(opt)
    opt.step()
    return norm


def q_hat(batch: EpisodeBatch, values: torch.Tensor, cfg: TrainConfig) -> torch.Tensor:
    """Q_hat(r, V)_t for every step of the batch, bootstrapping with ``values`` (B, T+1)."""
    nxt = next_values(values, batch.lengths, batch.terminated, cfg.bootstrap_truncation)
    return q_estimates(batch.rewards, nxt, batch.lengths, cfg.gamma, cfg.q_estimator,
                       n=cfg.td_n, lam=cfg.td_lambda)


def length_groups(batch: EpisodeBatch, max_groups: int = 4,
                  slack: float = 1.5) -> list[tuple[EpisodeBatch, float]]:
    """Split a batch into groups of similar length, with each group's share of the episodes.

    The recurrent passes cost the padded size B x T_max; when lengths spread widely (an
    untrained policy hitting a 1000-step cap beside 20-step episodes) sorted groups cut the
    padding. Losses are means over episodes, so sum_g share_g * loss_g is the whole batch's loss.
    """
    real = batch.num_steps
    if batch.batch_size * batch.horizon <= slack * real:
        return [(batch, 1.0)]
    order = torch.argsort(batch.lengths, stable=True)
    groups = 1
    while groups < min(max_groups, batch.batch_size):
        groups *= 2
        parts = [p for p in torch.tensor_split(order, groups) if len(p)]
        if sum(len(p) * int(batch.lengths[p].max()) for p in parts) <= slack * real:
            break
    parts = [p for p in torch.tensor_split(order, groups) if len(p)]
    return [(batch.select(p), len(p) / batch.batch_size) for p in parts]


def _critic_step(learner: Learner, which: str, groups: list[tuple[EpisodeBatch, float]],
                 cfg: TrainConfig, shared: bool) -> tuple[list[torch.Tensor], dict[str, float]]:
    """One critic step over all groups; returns each group's values before the step (no grad)."""
    agent = learner.agent
    crit = agent.critic_named(which)
    target = learner.target if which == "critic" else learner.target_shadow
    opt = learner.critic_opt if which == "critic" else learner.shadow_opt
    loss = torch.zeros(())
    kept = []
    for sub, share in groups:
        features = agent.features(sub) if shared else None
        values = crit(sub, features)
        with torch.no_grad():
            # a shared-encoder critic reads the current encoder's features through its target head
            tgt_features = features.detach() if features is not None else None
            y = q_hat(sub, target(sub, tgt_features), cfg)
        T = sub.horizon
        loss = loss + share * (((values[:, :T] - y) ** 2) * sub.mask).sum(1).mean()
        kept.append(values.detach())
    norm = _step(opt, loss)
    return kept, {f"{which}_loss": float(loss.detach()), f"{which}_grad_norm": norm}


def advantages(batch: EpisodeBatch, values: torch.Tensor, cfg: TrainConfig) -> torch.Tensor:
    """A_t = Q_hat(r, V)_t - V(x_t) with the online critic's values (B, T+1), no grad."""
    return (q_hat(batch, values, cfg) - values[:, : batch.horizon]) * batch.mask


def actor_objective(agent: Agent, batch: EpisodeBatch, weights: torch.Tensor,
                    features: torch.Tensor | None = None,
                    entropy_weight: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """(loss, mean entropy): mean over episodes of sum_t gamma^t psi_t (-log pi) - w H.

    ``weights`` is gamma^t psi_t (B, T), already discounted and masked.
    """
    logp, entropy = agent.log_probs(batch, features)
    mask = batch.mask
    pg = (weights * -logp * mask).sum(1).mean()
    ent = (entropy * mask).sum(1).mean()
    return pg - entropy_weight * ent, ent


def update(learner: Learner, batch: EpisodeBatch, cfg: TrainConfig,
           entropy_weight: float) -> dict[str, float]:
    """One update: AIS step (if any), critic and shadow steps, then the actor step."""
    agent = learner.agent
    metrics: dict[str, float] = {}
    groups = length_groups(batch)
    if agent.ais is not None:
        parts: dict[str, torch.Tensor] = {}
        for sub, share in groups:
            z = agent.features(sub)
            phi_s = agent.critic.state_encoder(sub.states) if agent.ais.asymmetric else None
            losses = agent.ais.losses(z, agent.actor_encoder.phi_a(sub.actions), phi_s,
                                      sub.rewards, sub.lengths, cfg.detach_ais_targets,
                                      cfg.ais_weight_z, cfg.ais_weight_s)
            for k, v in losses.items():
                parts[k] = parts.get(k, 0.0) + share * v
        metrics["ais_grad_norm"] = _step(learner.ais_opt, parts["total"])
        metrics.update({f"ais_loss_{k}": float(v.detach()) for k, v in parts.items()})

    shared = agent.shared and "h" in agent.critic.kind
    values, m = _critic_step(learner, "critic", groups, cfg, shared)
    metrics.update(m)
    if agent.shadow is not None:
        metrics.update(_critic_step(learner, "shadow", groups, cfg, False)[1])

    loss = torch.zeros(())
    entropy_sum = advantage_sum = 0.0
    for (sub, share), vals in zip(groups, values):
        with torch.no_grad():
            if cfg.advantage_after_critic_step:
                vals = agent.values(sub, "critic")
            adv = advantages(sub, vals, cfg)
        disc = cfg.gamma ** torch.arange(sub.horizon, dtype=torch.float32)
        part, ent = actor_objective(agent, sub, disc * adv, entropy_weight=entropy_weight)
        loss = loss + share * part
        entropy_sum += float(ent.detach()) * sub.batch_size
        advantage_sum += float(adv.sum())
    metrics["actor_grad_norm"] = _step(learner.actor_opt, loss)
    metrics.update({"actor_loss": float(loss.detach()), "entropy": entropy_sum / batch.num_steps,
                    "advantage_mean": advantage_sum / batch.num_steps})
    return metrics
