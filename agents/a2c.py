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
from agents.rollout import EpisodeBatch, seed_means
from agents.stacked import seed_grad_norms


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
    target_encoder: nn.Module | None = None
    """With a shared encoder, the encoder the target critic reads (a full copy, as the
    reference's target models are); None when the critic has its own."""

    @classmethod
    def build(cls, agent: Agent, cfg: TrainConfig) -> Learner:
        enc = list(agent.actor_encoder.parameters())
        critic_params = list(agent.critic.parameters()) + (enc if agent.shared else [])
        # the AIS loss reaches a learned phi_s through the predictor's input (and, undetached,
        # its target); the reference's optimisers all cover every parameter, so it moves phi_s
        phi_s = (
            list(agent.critic.state_encoder.parameters())
            if agent.ais is not None and agent.ais.asymmetric
            else []
        )

        def adam(params: list[nn.Parameter], lr: float, eps: float) -> torch.optim.Adam:
            # fused: one kernel per step instead of a dozen passes; 5x faster at these sizes
            return torch.optim.Adam(_unique(params), lr=lr, eps=eps, fused=True)

        return cls(
            agent=agent,
            actor_opt=adam(enc + list(agent.policy.parameters()), cfg.actor_lr, cfg.actor_eps),
            critic_opt=adam(critic_params, cfg.critic_lr, cfg.critic_eps),
            shadow_opt=adam(list(agent.shadow.parameters()), cfg.critic_lr, cfg.critic_eps)
            if agent.shadow is not None
            else None,
            ais_opt=adam(list(agent.ais.parameters()) + enc + phi_s, cfg.ais_lr, cfg.ais_eps)
            if agent.ais is not None
            else None,
            target=_frozen_copy(agent.critic),
            target_shadow=_frozen_copy(agent.shadow) if agent.shadow is not None else None,
            target_encoder=_frozen_copy(agent.actor_encoder) if agent.shared else None,
        )

    def sync_targets(self) -> None:
        """Copy the online critics (and a shared encoder) into the target critics."""
        self.target.load_state_dict(self.agent.critic.state_dict())
        if self.target_shadow is not None:
            self.target_shadow.load_state_dict(self.agent.shadow.state_dict())
        if self.target_encoder is not None:
            self.target_encoder.load_state_dict(self.agent.actor_encoder.state_dict())

    def optimisers(self) -> dict[str, torch.optim.Adam]:
        named = {
            "actor": self.actor_opt,
            "critic": self.critic_opt,
            "shadow": self.shadow_opt,
            "ais": self.ais_opt,
        }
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


def _with_grad(opt: torch.optim.Optimizer) -> list[nn.Parameter]:
    return [p for g in opt.param_groups for p in g["params"] if p.grad is not None]


def _grad_norm(opt: torch.optim.Optimizer) -> float:
    grads = [p.grad.norm() for p in _with_grad(opt)]
    return float(torch.stack(grads).norm()) if grads else 0.0


def _step(opt: torch.optim.Optimizer, loss: torch.Tensor, max_norm: float | None) -> list[float]:
    """One optimiser step on ``loss`` (a number, or one per seed of a stacked agent); returns
    each seed's gradient norm before any clipping (each seed clipped on its own)."""
    opt.zero_grad(set_to_none=True)
    if loss.dim() == 0:
        loss.backward()
        if max_norm is None:
            norms = [_grad_norm(opt)]
        else:
            norms = [float(nn.utils.clip_grad_norm_(_with_grad(opt), max_norm))]
    else:
        # the seeds' parameters are disjoint slices, so the sum's gradient is each seed's own
        loss.sum().backward()
        norms = seed_grad_norms(_with_grad(opt), loss.shape[0], max_norm).tolist()
    opt.step()
    return norms


def _per_seed(x: torch.Tensor) -> list[float]:
    """A loss (0-dim for one seed, (seeds,) for a stacked agent) as one float per seed."""
    return [float(x)] if x.dim() == 0 else x.tolist()


def q_hat(batch: EpisodeBatch, values: torch.Tensor, cfg: TrainConfig) -> torch.Tensor:
    """Q_hat(r, V)_t for every step of the batch, bootstrapping with ``values`` (B, T+1)."""
    nxt = next_values(values, batch.lengths, batch.terminated, cfg.bootstrap_truncation)
    return q_estimates(
        batch.rewards, nxt, batch.lengths, cfg.gamma, cfg.q_estimator, n=cfg.td_n, lam=cfg.td_lambda
    )


def critic_loss(values: torch.Tensor, targets: torch.Tensor, batch: EpisodeBatch) -> torch.Tensor:
    """Mean over episodes of sum_t (V(x_t) - y_t)^2; ``values`` (B, T+1), ``targets`` (B, T).

    One mean per seed, (seeds,), for the batch of a stacked agent.
    """
    per_episode = (((values[:, : batch.horizon] - targets) ** 2) * batch.mask).sum(1)
    return seed_means(per_episode, batch.seeds)


def explained_variance(values: torch.Tensor, targets: torch.Tensor, batch: EpisodeBatch) -> float:
    """1 - Var(y - V) / Var(y) over the batch's real steps (``values`` (B, T+1), ``targets``
    (B, T)): 1 for a critic that predicts its targets, 0 for a constant, below 0 for worse;
    NaN when the targets do not vary."""
    return _explained_variance(values[:, : batch.horizon], targets, batch.mask.bool())


def _explained_variance(values: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor) -> float:
    y = targets[mask].double()
    resid = y - values[mask].double()
    var_y = float(y.var(unbiased=False)) if y.numel() else 0.0
    if var_y == 0.0:
        return float("nan")
    return 1.0 - float(resid.var(unbiased=False)) / var_y


def _critic_step(
    learner: Learner,
    which: str,
    batch: EpisodeBatch,
    cfg: TrainConfig,
    features: torch.Tensor | None,
) -> tuple[torch.Tensor, dict[str, list[float]]]:
    """One critic step; returns the values before the step (no grad) and its metrics, one
    per seed."""
    agent = learner.agent
    crit = agent.critic_named(which)
    target = learner.target if which == "critic" else learner.target_shadow
    opt = learner.critic_opt if which == "critic" else learner.shadow_opt
    values = crit(batch, features)
    with torch.no_grad():
        # a shared-encoder critic's target reads the encoder as it was at the last sync
        tgt_features = (
            learner.target_encoder(batch.prev_actions, batch.obs, batch.prev_rewards)
            if features is not None and which == "critic"
            else None
        )
        y = q_hat(batch, target(batch, tgt_features), cfg)
    loss = critic_loss(values, y, batch)
    norm = _step(opt, loss, cfg.max_grad_norm)
    values = values.detach()
    # of the values the loss was taken on (before the step), as SB3 and TorchRL log it
    if batch.seeds == 1:
        explained = [explained_variance(values, y, batch)]
    else:
        v, mask = values[:, : batch.horizon], batch.mask.bool()
        explained = [_explained_variance(v[rows], y[rows], mask[rows]) for rows in _blocks(batch)]
    return values, {
        f"{which}_loss": _per_seed(loss.detach()),
        f"{which}_grad_norm": norm,
        f"{which}_explained_variance": explained,
    }


def _blocks(batch: EpisodeBatch) -> list[slice]:
    """The rows of each seed's episodes in a stacked agent's batch."""
    per_seed = batch.batch_size // batch.seeds
    return [slice(k * per_seed, (k + 1) * per_seed) for k in range(batch.seeds)]


def advantages(batch: EpisodeBatch, values: torch.Tensor, cfg: TrainConfig) -> torch.Tensor:
    """A_t = Q_hat(r, V)_t - V(x_t) with the online critic's values (B, T+1), no grad."""
    return (q_hat(batch, values, cfg) - values[:, : batch.horizon]) * batch.mask


def actor_objective(
    agent: Agent,
    batch: EpisodeBatch,
    weights: torch.Tensor,
    features: torch.Tensor | None = None,
    entropy_weight: float | torch.Tensor = 0.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(loss, mean entropy): mean over episodes of sum_t gamma^t psi_t (-log pi) - w H.

    ``weights`` is gamma^t psi_t (B, T), already discounted and masked. For the batch of a
    stacked agent both are (seeds,), one mean per seed, and w may be one per seed.
    """
    logp, entropy = agent.log_probs(batch, features)
    mask = batch.mask
    pg = seed_means((weights * -logp * mask).sum(1), batch.seeds)
    ent = seed_means((entropy * mask).sum(1), batch.seeds)
    return pg - entropy_weight * ent, ent


def update(
    learner: Learner, batch: EpisodeBatch, cfg: TrainConfig, entropy_weight: float
) -> dict[str, float]:
    """One update: AIS step (if any), critic and shadow steps, then the actor step."""
    if batch.seeds != 1:
        raise ValueError("a batch of several seeds is updated by update_seeds")
    return update_seeds(learner, batch, cfg, entropy_weight)[0]


def update_seeds(
    learner: Learner,
    batch: EpisodeBatch,
    cfg: TrainConfig,
    entropy_weight: float | torch.Tensor,
) -> list[dict[str, float]]:
    """:func:`update` of every seed of a batch (one, or a stacked agent's ``batch.seeds``);
    returns each seed's metrics. ``entropy_weight`` is one number or (seeds,)."""
    agent = learner.agent
    metrics: dict[str, list[float]] = {}
    if agent.ais is not None:
        z = agent.features(batch)
        phi_s = agent.critic.state_encoder(batch.states) if agent.ais.asymmetric else None
        losses = agent.ais.losses(
            z,
            agent.actor_encoder.phi_a(batch.actions),
            phi_s,
            batch.rewards,
            batch.lengths,
            cfg.detach_ais_targets,
            cfg.ais_weight_z,
            cfg.ais_weight_s,
            seeds=batch.seeds,
        )
        metrics["ais_grad_norm"] = _step(learner.ais_opt, losses["total"], cfg.max_grad_norm)
        metrics.update({f"ais_loss_{k}": _per_seed(v.detach()) for k, v in losses.items()})

    shared_features = agent.features(batch) if agent.shared and "h" in agent.critic.kind else None
    values, m = _critic_step(learner, "critic", batch, cfg, shared_features)
    metrics.update(m)
    if agent.shadow is not None:
        metrics.update(_critic_step(learner, "shadow", batch, cfg, None)[1])

    with torch.no_grad():
        if cfg.advantage_after_critic_step:
            values = agent.values(batch, "critic")
        adv = advantages(batch, values, cfg)
    disc = cfg.gamma ** torch.arange(batch.horizon, dtype=torch.float32, device=adv.device)
    loss, ent = actor_objective(agent, batch, disc * adv, entropy_weight=entropy_weight)
    metrics["actor_grad_norm"] = _step(learner.actor_opt, loss, cfg.max_grad_norm)
    metrics["actor_loss"] = _per_seed(loss.detach())
    if batch.seeds == 1:
        metrics["entropy"] = [float(ent.detach()) * batch.batch_size / batch.num_steps]
        metrics["advantage_mean"] = [float(adv.sum() / batch.mask.sum())]
    else:
        seeds = batch.seeds
        steps = batch.lengths.view(seeds, -1).sum(1).double()
        per_seed = batch.batch_size // seeds
        metrics["entropy"] = (ent.detach().double() * per_seed / steps).tolist()
        metrics["advantage_mean"] = (
            adv.view(seeds, -1).sum(1) / batch.mask.view(seeds, -1).sum(1)
        ).tolist()
    return [{k: v[i] for k, v in metrics.items()} for i in range(batch.seeds)]
