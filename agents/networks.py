"""Encoders, the GRU history model, MLP heads and their initialisation.

The GRU keeps ``nn.GRU``'s parameters, gate order and init, and runs three ways: a fused cell step
(sampling), a whole sequence with a hand-written backward (training), and an ``F.linear`` unrolling
that ``torch.func.vmap`` can batch (it does not batch ``nn.GRU``: pytorch issue 134606).
"""

from __future__ import annotations

import math

import gymnasium as gym
import torch
import torch.nn.functional as F
from torch import nn


def gru_gate_derivatives(
    gi: torch.Tensor, gh: torch.Tensor, h_prev: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(z, c_n, coef) of a GRU's backward from its gate pre-activations gi = W_ih x + b_ih and
    gh = W_hh h_prev + b_hh (last dim 3H, any leading dims): h_t = n + z (h_prev - n), so coef
    holds d h_t / d gh per gate (reset, update, new) and c_n = d h_t / d (n's pre-activation)."""
    H = h_prev.shape[-1]
    rz = torch.sigmoid(gi[..., : 2 * H] + gh[..., : 2 * H])
    r, z = rz[..., :H], rz[..., H:]
    h_n = gh[..., 2 * H :]
    n = torch.tanh(gi[..., 2 * H :] + r * h_n)
    c_n = (1 - n * n) * (1 - z)
    coef = torch.cat([c_n * h_n * r * (1 - r), (h_prev - n) * z * (1 - z), c_n * r], dim=-1)
    return z, c_n, coef


class _GRUSequence(torch.autograd.Function):
    """h_1..h_T of a GRU from h_0 = 0, with backpropagation through time written out.

    Autograd through ``nn.GRU`` on CPU records about a dozen small ops per step, and at the batch
    sizes of A2C updates (1-16 episodes) that bookkeeping, not arithmetic, is the cost. Here the
    forward is ``nn.GRU``'s C++ loop without recording, the backward recomputes the gates of all
    steps at once, runs a recurrence of four ops per step, and forms the weight gradients as one
    matmul each (sum over steps and episodes inside the matmul). Measured 2x faster per
    forward+backward at batch 1, T = 80.
    """

    @staticmethod
    def forward(ctx, x, rnn: nn.GRU, w_ih, w_hh, b_ih, b_hh):  # type: ignore[override]
        out = rnn(x)[0]
        ctx.save_for_backward(x, w_ih, w_hh, b_ih, b_hh, out)
        return out

    @staticmethod
    def backward(ctx, d_out):  # type: ignore[override]
        x, w_ih, w_hh, b_ih, b_hh, out = ctx.saved_tensors
        B, T, _ = x.shape
        H = w_hh.shape[1]
        h_prev = torch.cat([out.new_zeros(B, 1, H), out[:, :-1]], dim=1)
        gi = F.linear(x, w_ih, b_ih)
        gh = F.linear(h_prev, w_hh, b_hh)
        z, c_n, coef = gru_gate_derivatives(gi, gh, h_prev)
        d_gh = torch.empty_like(coef)  # d loss / d (W_hh h_prev + b_hh), all steps
        d_h = torch.empty_like(out)  # d loss / d h_t, all steps
        carry = x.new_zeros(B, H)
        # per-step views made once (unbind), not by indexing inside the loop
        steps = zip(
            d_out.unbind(1),
            d_h.unbind(1),
            d_gh.view(B, T, 3, H).unbind(1),
            coef.view(B, T, 3, H).unbind(1),
            z.unbind(1),
        )
        for d_out_t, d_h_t, d_gh_t, coef_t, z_t in reversed(list(steps)):
            dh = torch.add(d_out_t, carry, out=d_h_t)
            g = torch.mul(coef_t, dh.unsqueeze(1), out=d_gh_t)
            carry = torch.addmm(dh * z_t, g.view(B, 3 * H), w_hh)
        d_gi = d_gh.clone()
        d_gi[..., 2 * H :] = d_h * c_n
        d_gi, d_gh = d_gi.view(B * T, 3 * H), d_gh.view(B * T, 3 * H)
        d_x = (d_gi @ w_ih).view(B, T, -1) if ctx.needs_input_grad[0] else None
        return (
            d_x,
            None,
            d_gi.t() @ x.reshape(B * T, -1),
            d_gh.t() @ h_prev.reshape(B * T, H),
            d_gi.sum(0),
            d_gh.sum(0),
        )


class GRU(nn.Module):
    """A one-layer GRU: ``nn.GRU``'s parameters and init, three ways to run it.

    ``forward`` runs whole sequences (``nn.GRU``'s C++ loop, hand-written backward: training);
    ``step`` is one fused cell step (sampling); ``unrolled`` is the same recurrence written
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
        return torch.gru_cell(
            x, h, rnn.weight_ih_l0, rnn.weight_hh_l0, rnn.bias_ih_l0, rnn.bias_hh_l0
        )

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

        With gradients on, the backward is :class:`_GRUSequence`'s. Padded sequences run
        unpacked: packing skips the padding but autograd's backward through it slices every
        step into a full-size zero buffer, which measured 3x slower on CPU.
        """
        rnn = self.rnn
        if torch.is_grad_enabled() and (x.requires_grad or rnn.weight_hh_l0.requires_grad):
            return _GRUSequence.apply(
                x, rnn, rnn.weight_ih_l0, rnn.weight_hh_l0, rnn.bias_ih_l0, rnn.bias_hh_l0
            )
        return rnn(x)[0]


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


def on_positions(fn, parts: list[torch.Tensor], where: torch.Tensor | None) -> torch.Tensor:
    """``fn(parts)`` on the rows of the (B, T, d) ``parts`` where ``where`` (B, T) is True, zeros
    elsewhere; ``where=None`` runs every row.

    The heads are most of an update's arithmetic, and a batch of episodes of unequal lengths is
    mostly padding when a few run long (44% of a 32-episode Heaven-Hell-3 batch at the start),
    so they run on the real positions only.
    """
    if where is None:
        return fn(parts)
    rows = fn([p[where] for p in parts])
    out = rows.new_zeros(*where.shape, *rows.shape[1:])
    out[where] = rows
    return out


def apply_to_parts(
    net: nn.Sequential, parts: list[torch.Tensor], constant: list[bool]
) -> torch.Tensor:
    """``net(torch.cat(parts, -1))``, with a first layer that leaves the ``constant`` parts out
    of the backward.

    Autograd forms the input gradient of a concatenation for all its columns, so a wide part
    that needs none (Cleaner's 845-wide raw state beside a 128-wide history) costs a matmul
    whose result is thrown away, besides the copy into the concatenation: 10% of an asym-ac
    update on Cleaner. With a constant part, the first layer runs as one ``F.linear`` per part
    on its columns of the weight (the same sum, rounded differently); without one, it is the
    concatenation as before.
    """
    if not any(constant):
        return net(torch.cat(parts, dim=-1))
    first = net[0]
    if not isinstance(first, nn.Linear):  # a seed-stacked layer (agents.stacked)
        return net[1:](first.on_parts(parts))
    out, start = first.bias, 0
    for part in parts:
        width = part.shape[-1]
        out = out + F.linear(part, first.weight[:, start : start + width])
        start += width
    return net[1:](out)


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

    def __init__(
        self,
        obs_space: gym.Space,
        num_actions: int,
        embed_size: int,
        hidden_size: int,
        with_reward: bool = False,
    ):
        super().__init__()
        tabular = isinstance(obs_space, gym.spaces.Discrete)
        self.phi_a = DiscreteEncoder(num_actions, embed_size if tabular else None)
        self.phi_o = space_encoder(obs_space, embed_size)
        self.with_reward = with_reward
        in_size = self.phi_a.size + self.phi_o.size + int(with_reward)
        self.gru = GRU(in_size, hidden_size)
        self.hidden_size = hidden_size

    def inputs(
        self, prev_actions: torch.Tensor, obs: torch.Tensor, prev_rewards: torch.Tensor
    ) -> torch.Tensor:
        parts = [self.phi_a(prev_actions), self.phi_o(obs)]
        if self.with_reward:
            parts.append(prev_rewards.unsqueeze(-1).float())
        return torch.cat(parts, dim=-1)

    def forward(
        self, prev_actions: torch.Tensor, obs: torch.Tensor, prev_rewards: torch.Tensor
    ) -> torch.Tensor:
        """Sequences (B, T[, d]) -> history features (B, T, hidden); padding is computed too."""
        return self.gru(self.inputs(prev_actions, obs, prev_rewards))

    def unrolled(
        self, prev_actions: torch.Tensor, obs: torch.Tensor, prev_rewards: torch.Tensor
    ) -> torch.Tensor:
        """As ``forward`` without packing, in a form ``torch.func.vmap`` can batch."""
        return self.gru.unrolled(self.inputs(prev_actions, obs, prev_rewards))

    def step(
        self,
        prev_actions: torch.Tensor,
        obs: torch.Tensor,
        prev_rewards: torch.Tensor,
        h: torch.Tensor,
    ) -> torch.Tensor:
        """One step for a batch of running episodes."""
        return self.gru.step(self.inputs(prev_actions, obs, prev_rewards), h)

    def initial(self, batch: int) -> torch.Tensor:
        """The zero initial state (batch, hidden), on the encoder's device."""
        return self.gru.rnn.weight_hh_l0.new_zeros(batch, self.hidden_size)
