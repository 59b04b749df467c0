"""The value functions: V(h), V(h, s) and V(s), and which one each agent uses."""

from __future__ import annotations

import gymnasium as gym
import torch
from torch import nn

from agents.networks import HistoryEncoder, apply_to_parts, mlp, on_positions, space_encoder
from agents.rollout import EpisodeBatch

#: The critic each agent trains and uses for its actor: h = history, hs = history and state,
#: s = state only.
CRITIC_OF_AGENT = {
    "sym-ac": "h",
    "asym-ac": "hs",
    "state-ac": "s",
    "asym-ac-ais": "hs",
    "sym-ac-ais": "h",
}
#: The shadow critic beside each critic kind: the one the agent does not use.
SHADOW_OF = {"h": "hs", "hs": "h", "s": "h"}


class Critic(nn.Module):
    """V(x_t) for x_t = h_t, (h_t, s_t) or s_t, over all T + 1 positions of an episode batch.

    With ``history=None`` the history features come from outside (a shared encoder).
    """

    def __init__(
        self,
        kind: str,
        history: HistoryEncoder | None,
        state_encoder: nn.Module | None,
        hidden_size: int,
        head_sizes: tuple[int, ...],
    ):
        super().__init__()
        if kind not in ("h", "hs", "s"):
            raise ValueError(f"unknown critic kind {kind!r}; valid: h, hs, s")
        self.kind = kind
        self.history = history
        self.state_encoder = state_encoder
        in_size = (hidden_size if "h" in kind else 0) + (state_encoder.size if "s" in kind else 0)
        self.head = mlp(in_size, head_sizes, 1)

    def forward(self, batch: EpisodeBatch, features: torch.Tensor | None = None) -> torch.Tensor:
        """(B, T+1) values, 0 past each episode's last position; ``features`` are the shared
        history features when ``history`` is None."""
        parts, constant = [], []
        if "h" in self.kind:
            if self.history is not None:
                features = self.history(batch.prev_actions, batch.obs, batch.prev_rewards)
            if features is None:
                raise ValueError("this critic shares its encoder: pass the history features")
            parts.append(features)
            constant.append(False)
        if "s" in self.kind:
            parts.append(self.state_encoder(batch.states))
            constant.append(self.state_encoder_fixed)
        where = batch.positions if batch.skip_padding else None
        return on_positions(
            lambda rows: apply_to_parts(self.head, rows, constant), parts, where
        ).squeeze(-1)

    @property
    def state_encoder_fixed(self) -> bool:
        """Whether phi_s has no parameters (a Box state passed through)."""
        return self.state_encoder is not None and not list(self.state_encoder.parameters())


def history_encoder(cfg, obs_space: gym.Space, num_actions: int) -> HistoryEncoder:
    """The GRU history encoder a config asks for (with r_{t-1} in the input under AIS)."""
    return HistoryEncoder(
        obs_space, num_actions, cfg.embed_size, cfg.hidden_size, with_reward=cfg.uses_ais
    )


def build_critic(
    kind: str,
    cfg,
    obs_space: gym.Space,
    num_actions: int,
    state_space: gym.Space,
    own_encoder: bool = True,
) -> Critic:
    """A fresh critic of ``kind`` sized by ``cfg`` (a TrainConfig); ``own_encoder=False`` makes
    it read shared history features."""
    history = history_encoder(cfg, obs_space, num_actions) if "h" in kind and own_encoder else None
    state = space_encoder(state_space, cfg.embed_size) if "s" in kind else None
    return Critic(kind, history, state, cfg.hidden_size, cfg.head_sizes)
