"""The agent: a recurrent actor, its critic, an optional shadow critic and the AIS block."""

from __future__ import annotations

import gymnasium as gym
import torch
from torch import nn

from agents.ais import AISPredictor
from agents.config import TrainConfig
from agents.critics import CRITIC_OF_AGENT, SHADOW_OF, Critic, build_critic, history_encoder
from agents.networks import mlp, on_positions
from agents.rollout import EpisodeBatch, PolicyStep


class Agent(nn.Module):
    """pi(a_t | h_t) with a GRU history encoder, plus V from the agent's critic kind.

    Without AIS the actor and the critic have separate encoders (the reference); with AIS (or
    ``shared_encoder=True``) one encoder feeds actor, critic and AIS predictor. The shadow critic
    always has its own encoder, so training it never changes the policy.
    """

    def __init__(
        self,
        cfg: TrainConfig,
        obs_space: gym.Space,
        action_space: gym.Space,
        state_space: gym.Space,
    ):
        super().__init__()
        if not isinstance(action_space, gym.spaces.Discrete):
            raise TypeError(f"agents need a Discrete action space, got {action_space}")
        self.num_actions = int(action_space.n)
        self.hidden_size = cfg.hidden_size
        self.shared = cfg.encoder_shared
        self.seeds = 1  # agents.stacked.stack_agents makes agents of several seeds

        self.actor_encoder = history_encoder(cfg, obs_space, self.num_actions)
        kind = CRITIC_OF_AGENT[cfg.agent]
        self.critic = build_critic(
            kind, cfg, obs_space, self.num_actions, state_space, own_encoder=not self.shared
        )
        self.shadow = (
            build_critic(SHADOW_OF[kind], cfg, obs_space, self.num_actions, state_space)
            if cfg.shadow_critic
            else None
        )
        self.policy = mlp(cfg.hidden_size, cfg.head_sizes, self.num_actions)
        self.ais: AISPredictor | None = None
        if cfg.uses_ais:
            state_size = self.critic.state_encoder.size if self.critic.state_encoder else None
            self.ais = AISPredictor(
                cfg.hidden_size,
                self.actor_encoder.phi_a.size,
                state_size,
                cfg.ais_hidden,
                state_fixed=self.critic.state_encoder_fixed,
            )

    def initial_hidden(self, batch: int) -> torch.Tensor:
        return self.actor_encoder.initial(batch)

    def policy_step(
        self,
        prev_actions: torch.Tensor,
        obs: torch.Tensor,
        prev_rewards: torch.Tensor,
        h: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One step of the actor for running episodes: (logits (B, A), next hidden)."""
        h = self.actor_encoder.step(prev_actions, obs, prev_rewards, h)
        return self.policy(h), h

    @torch.no_grad()
    def frozen_policy_step(self) -> PolicyStep:
        """``policy_step`` of the current weights, laid out for small-batch sampling.

        The same function as :meth:`policy_step` (to float rounding) at about half its cost at
        batch 1, where dispatch, not arithmetic, is the price: the embeddings are folded into
        the GRU's input projection (a table lookup per step), weights are transposed once
        (``x @ W`` with a contiguous W is twice as fast as ``x @ W.T`` for one row), and no
        module is called. It copies the weights, so it is valid until they change: build one
        per batch of episodes.
        """
        enc, H = self.actor_encoder, self.hidden_size
        w_ih = enc.gru.rnn.weight_ih_l0.detach()
        size_a, size_o = enc.phi_a.size, enc.phi_o.size
        w_a, w_o = w_ih[:, :size_a], w_ih[:, size_a : size_a + size_o]
        if enc.phi_a.embedding is not None:
            table_a = enc.phi_a.embedding.weight @ w_a.t()  # its "nothing yet" row is zero
        else:  # one-hot actions, "nothing yet" encodes as zeros
            table_a = torch.cat([w_a.t(), w_a.new_zeros(1, 3 * H)])
        table_a = table_a + enc.gru.rnn.bias_ih_l0
        obs_embedded = isinstance(enc.phi_o, nn.Embedding)
        obs_weight = enc.phi_o.weight @ w_o.t() if obs_embedded else w_o.t().contiguous()
        w_r = w_ih[:, -1].clone() if enc.with_reward else None
        w_hh, b_hh = enc.gru.rnn.weight_hh_l0.t().contiguous(), enc.gru.rnn.bias_hh_l0.clone()
        layers = [
            (m.weight.t().contiguous(), m.bias.clone())
            for m in self.policy
            if isinstance(m, nn.Linear)
        ]
        last = len(layers) - 1

        @torch.no_grad()
        def step(
            prev_actions: torch.Tensor,
            obs: torch.Tensor,
            prev_rewards: torch.Tensor,
            h: torch.Tensor,
        ) -> tuple[torch.Tensor, torch.Tensor]:
            gi = table_a.index_select(0, prev_actions)
            if obs_embedded:
                gi += obs_weight.index_select(0, obs)
            else:
                gi = torch.addmm(gi, obs, obs_weight)
            if w_r is not None:
                gi.addcmul_(prev_rewards.unsqueeze(1), w_r)
            gh = torch.addmm(b_hh, h, w_hh)
            rz = torch.add(gi[:, : 2 * H], gh[:, : 2 * H]).sigmoid_()
            n = torch.addcmul(gi[:, 2 * H :], rz[:, :H], gh[:, 2 * H :]).tanh_()
            h = torch.lerp(n, h, rz[:, H:])
            x = h
            for i, (w, b) in enumerate(layers):
                x = torch.addmm(b, x, w)
                if i < last:
                    x.relu_()
            return x, h

        return step

    def features(self, batch: EpisodeBatch) -> torch.Tensor:
        """(B, T+1, H) actor history features (shared with the critic when the encoder is)."""
        return self.actor_encoder(batch.prev_actions, batch.obs, batch.prev_rewards)

    def log_probs(
        self, batch: EpisodeBatch, features: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(log pi(a_t | h_t), entropy of pi(. | h_t)), both (B, T), 0 on padding."""
        features = self.features(batch) if features is None else features

        def logp_and_entropy(rows: list[torch.Tensor]) -> torch.Tensor:
            feats, actions = rows
            logp_all = torch.log_softmax(self.policy(feats), dim=-1)
            logp = logp_all.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
            return torch.stack([logp, -(logp_all.exp() * logp_all).sum(-1)], dim=-1)

        where = batch.mask.bool() if batch.skip_padding else None
        out = on_positions(logp_and_entropy, [features[:, : batch.horizon], batch.actions], where)
        return out[..., 0], out[..., 1]

    def values(
        self, batch: EpisodeBatch, which: str = "critic", features: torch.Tensor | None = None
    ) -> torch.Tensor:
        """(B, T+1) values of the agent's critic (``critic``) or of the ``shadow`` critic."""
        crit = self.critic_named(which)
        if crit.history is None and "h" in crit.kind and features is None:
            features = self.features(batch)
        return crit(batch, features)

    def critic_named(self, which: str) -> Critic:
        if which == "critic":
            return self.critic
        if which == "shadow" and self.shadow is not None:
            return self.shadow
        raise ValueError(
            f"no critic {which!r}; this agent has: "
            f"{'critic, shadow' if self.shadow is not None else 'critic'}"
        )

    def critic_of_kind(self, kind: str) -> tuple[str, Critic] | None:
        """The critic (``critic`` or ``shadow``) estimating V of ``kind`` (h, hs, s), if any."""
        for which in ("critic", "shadow"):
            crit = self.critic if which == "critic" else self.shadow
            if crit is not None and crit.kind == kind:
                return which, crit
        return None
