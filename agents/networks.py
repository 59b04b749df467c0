"""Encoders, the GRU history model, MLP heads and their initialisation.

The GRU is written with ``F.linear`` (same parameters, gate order and init as ``nn.GRU``) so that
one cell serves step-by-step sampling and whole-sequence training, and so that ``torch.func.vmap``
can batch it (it does not batch ``nn.GRU``: pytorch issue 134606).
"""

from __future__ import annotations

import math

import gymnasium as gym
import torch
import torch.nn.functional as F
from torch import nn


class GRU(nn.Module):
    """A one-layer GRU: ``nn.GRU``'s parameters and init, three ways to run it.

    ``forward`` runs ``nn.GRU`` (its C++ loop: fast for training); ``step`` is one fused cell
    step (sampling); ``unrolled`` is the same recurrence written
    with ``F.linear`` in Python, which ``torch.func.vmap`` can batch (the measurement harness).
    """

    def __init__(self, input_size: int, hidden_size: int):
        super().__init__()
        self.input_size, self.hidden_size = input_size, hidden_size
        self.rnn = nn.GRU(input_size, hidden_size, batch_first=True)

    def _cell(self, gi: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        gh = F.linear(h, self.rnn.weight_hh_l0, self.rnn.bias_hh_l0)
        i_r, i_z, i_n = gi.chunk(3, dim=-1)
        h_r, h_z, h_n = gh.chunk(3, dim=-1)
        r = torch.sigmoid(i_r + h_r)
        z = torch.sigmoid(i_z + h_z)
        n = torch.tanh(i_n + r * h_n)
        return n + z * (h - n)

    def step(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """One step: ``x`` (B, input), ``h`` (B, hidden) -> next hidden.

        ATen's fused cell: the same arithmetic as ``_cell`` in one dispatch instead of twelve,
        which matters at the small batches of sampling.
        """
        rnn = self.rnn
        return torch.gru_cell(x, h, rnn.weight_ih_l0, rnn.weight_hh_l0, rnn.bias_ih_l0,
                              rnn.bias_hh_l0)

    def unrolled(self, x: torch.Tensor) -> torch.Tensor:
        """(..., T, input) -> (..., T, hidden) from a zero state, step by step (vmappable)."""
        gi = F.linear(x, self.rnn.weight_ih_l0, self.rnn.bias_ih_l0)  # all steps at once
        h = x.new_zeros(*x.shape[:-2], self.hidden_size)
        outs = []
        for t in range(x.shape[-2]):
            h = self._cell(gi[..., t, :], h)
            outs.append(h)
        return torch.stack(outs, dim=-2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, T, input) -> (B, T, hidden) from a zero state (nn.GRU's C++ loop).

        Padded sequences run unpacked: packing skips the padding but its backward slices
        every step into a full-size zero buffer, which measured 3x slower on CPU.
        """
        return self.rnn(x)[0]


def _hidden_linear(in_size: int, out_size: int) -> nn.Linear:
    layer = nn.Linear(in_size, out_size)
    nn.init.xavier_normal_(layer.weight, gain=math.sqrt(2.0))
    nn.init.zeros_(layer.bias)
    return layer


def output_linear(in_size: int, out_size: int) -> nn.Linear:
    """An output layer: Xavier-normal weights with gain 1, zero bias."""
    layer = nn.Linear(in_size, out_size)
    nn.init.xavier_normal_(layer.weight, gain=1.0)
    nn.init.zeros_(layer.bias)
    return layer


def trunk(in_size: int, hidden: tuple[int, ...]) -> nn.Sequential:
    """ReLU layers with Xavier-normal (gain sqrt 2) weights and zero biases."""
    layers: list[nn.Module] = []
    size = in_size
    for width in hidden:
        layers += [_hidden_linear(size, width), nn.ReLU()]
        size = width
    return nn.Sequential(*layers)


def mlp(in_size: int, hidden: tuple[int, ...], out_size: int) -> nn.Sequential:
    """A ReLU trunk followed by an output layer."""
    body = trunk(in_size, hidden)
    return nn.Sequential(*body, output_linear(hidden[-1] if hidden else in_size, out_size))


class DiscreteEncoder(nn.Module):
    """Index -> learned embedding, or -> one-hot; index ``num`` (one past the last) -> zeros.

    The extra index encodes "nothing yet" (the action before the first step).
    """

    def __init__(self, num: int, embed_size: int | None):
        super().__init__()
        self.num = num
        if embed_size is None:
            self.embedding = None
            self.size = num
        else:
            self.embedding = nn.Embedding(num + 1, embed_size, padding_idx=num)
            self.size = embed_size

    def forward(self, idx: torch.Tensor) -> torch.Tensor:
        if self.embedding is not None:
            return self.embedding(idx)
        return F.one_hot(idx, self.num + 1)[..., : self.num].float()


class BoxEncoder(nn.Module):
    """Identity encoding of a flat Box vector (Car-Flag, Cleaner)."""

    def __init__(self, size: int):
        super().__init__()
        self.size = size

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.float()


def space_encoder(space: gym.Space, embed_size: int) -> nn.Module:
    """Discrete spaces get learned embeddings (tabular envs); Box spaces pass through."""
    if isinstance(space, gym.spaces.Discrete):
        enc = nn.Embedding(int(space.n), embed_size)
        enc.size = embed_size  # type: ignore[attr-defined]
        return enc
    if isinstance(space, gym.spaces.Box) and len(space.shape) == 1:
        return BoxEncoder(int(space.shape[0]))
    raise TypeError(f"no encoder for space {space}")


class HistoryEncoder(nn.Module):
    """GRU over x_t = [phi_a(a_{t-1}), phi_o(o_t)(, r_{t-1})], initial state 0, a_{-1} = nothing."""

    def __init__(self, obs_space: gym.Space, num_actions: int, embed_size: int, hidden_size: int,
                 with_reward: bool = False):
        super().__init__()
        tabular = isinstance(obs_space, gym.spaces.Discrete)
        self.phi_a = DiscreteEncoder(num_actions, embed_size if tabular else None)
        self.phi_o = space_encoder(obs_space, embed_size)
        self.with_reward = with_reward
        in_size = self.phi_a.size + self.phi_o.size + int(with_reward)
        self.gru = GRU(in_size, hidden_size)
        self.hidden_size = hidden_size

    def inputs(self, prev_actions: torch.Tensor, obs: torch.Tensor,
               prev_rewards: torch.Tensor) -> torch.Tensor:
        parts = [self.phi_a(prev_actions), self.phi_o(obs)]
        if self.with_reward:
            parts.append(prev_rewards.unsqueeze(-1).float())
        return torch.cat(parts, dim=-1)

    def forward(self, prev_actions: torch.Tensor, obs: torch.Tensor,
                prev_rewards: torch.Tensor) -> torch.Tensor:
        """Sequences (B, T[, d]) -> history features (B, T, hidden); padding is computed too."""
        return self.gru(self.inputs(prev_actions, obs, prev_rewards))

    def unrolled(self, prev_actions: torch.Tensor, obs: torch.Tensor,
                 prev_rewards: torch.Tensor) -> torch.Tensor:
        """As ``forward`` without packing, in a form ``torch.func.vmap`` can batch."""
        return self.gru.unrolled(self.inputs(prev_actions, obs, prev_rewards))

    def step(self, prev_actions: torch.Tensor, obs: torch.Tensor, prev_rewards: torch.Tensor,
             h: torch.Tensor) -> torch.Tensor:
        """One step for a batch of running episodes."""
        return self.gru.step(self.inputs(prev_actions, obs, prev_rewards), h)

    def initial(self, batch: int) -> torch.Tensor:
        return torch.zeros(batch, self.hidden_size)
