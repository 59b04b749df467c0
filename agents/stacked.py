"""Several seeds' agents as one: every weight stacked along a leading seed axis.

At 1-2 episodes per update an update is a few hundred small ops whose cost is dispatch, not
arithmetic, so K seeds trained one after another cost K times as much as one. Here the K agents
become one :class:`Agent` whose linear layers, embeddings and GRUs hold (K, ...) weights and run
as batched matmuls (``bmm``): one dispatch does the work of K. The agent's own code (encoders,
critics, AIS losses, the update) runs unchanged on a batch whose episodes come in K equal blocks,
seed-major (``EpisodeBatch.seeds``); each block meets only its own seed's weights, so the seeds
stay K independent runs. Adam is elementwise and so per seed by construction; gradient norms and
clipping are per seed (:func:`seed_grad_norms`).

Parameter names are those of a single agent, so :func:`seed_state` slices one seed's state dict
(and :func:`seed_optimiser_state` its optimiser state) out in the single-seed format: its
checkpoints load like any other run's.
"""

from __future__ import annotations

import copy
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from agents.agent import Agent
from agents.networks import GRU, gru_gate_derivatives
from agents.rollout import PolicyStep


def _blocks(x: torch.Tensor, seeds: int) -> torch.Tensor:
    """(seeds * n, ..., d) seed-major rows -> (seeds, n * ..., d)."""
    return x.reshape(seeds, -1, x.shape[-1])


class StackedLinear(nn.Module):
    """K ``nn.Linear`` layers: weight (K, out, in), bias (K, out); rows come in K blocks."""

    def __init__(self, layers: list[nn.Linear]):
        super().__init__()
        self.weight = nn.Parameter(torch.stack([m.weight.detach() for m in layers]))
        self.bias = nn.Parameter(torch.stack([m.bias.detach() for m in layers]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        K = self.weight.shape[0]
        out = torch.baddbmm(self.bias.unsqueeze(1), _blocks(x, K), self.weight.transpose(1, 2))
        return out.reshape(*x.shape[:-1], -1)

    def on_parts(self, parts: list[torch.Tensor]) -> torch.Tensor:
        """The layer on ``torch.cat(parts, -1)``, one matmul per part on its columns of the
        weight (see ``agents.networks.apply_to_parts``)."""
        K = self.weight.shape[0]
        out, start = self.bias.unsqueeze(1), 0
        for part in parts:
            width = part.shape[-1]
            w = self.weight[:, :, start : start + width].transpose(1, 2)
            out = out + torch.bmm(_blocks(part, K), w)
            start += width
        return out.reshape(*parts[0].shape[:-1], -1)


class StackedEmbedding(nn.Module):
    """K ``nn.Embedding`` tables (K, num, d); the rows of index blocks look up their own table.

    A ``padding_idx`` row stays zero with no gradient, as in ``nn.Embedding``, by masking.
    """

    def __init__(self, layers: list[nn.Embedding]):
        super().__init__()
        self.weight = nn.Parameter(torch.stack([m.weight.detach() for m in layers]))
        self.padding_idx = layers[0].padding_idx
        if hasattr(layers[0], "size"):  # space_encoder's embeddings carry their width
            self.size = layers[0].size

    def forward(self, idx: torch.Tensor) -> torch.Tensor:
        K, num, d = self.weight.shape
        block = torch.arange(K, device=idx.device).repeat_interleave(idx.shape[0] // K)
        flat = idx + (block * num).view(-1, *([1] * (idx.dim() - 1)))
        out = F.embedding(flat, self.weight.view(K * num, d))
        if self.padding_idx is not None:
            out = out * (idx != self.padding_idx).unsqueeze(-1)
        return out


class _StackedGRUSequence(torch.autograd.Function):
    """h_1..h_T of K GRUs from h_0 = 0 on (K, E, T, in) inputs, with the backward written out.

    The recurrence and backward of ``agents.networks.GRU``'s training path with ``bmm`` for the
    matmuls: the gates of all steps are recomputed at once, the recurrence takes four ops per
    step, and each weight gradient is one batched matmul.
    """

    @staticmethod
    def forward(ctx, x, w_ih, w_hh, b_ih, b_hh):  # type: ignore[override]
        out = _stacked_gru(x, w_ih, w_hh, b_ih, b_hh)
        ctx.save_for_backward(x, w_ih, w_hh, b_ih, b_hh, out)
        return out

    @staticmethod
    def backward(ctx, d_out):  # type: ignore[override]
        x, w_ih, w_hh, b_ih, b_hh, out = ctx.saved_tensors
        K, E, T, _ = x.shape
        H = w_hh.shape[2]
        h_prev = torch.cat([out.new_zeros(K, E, 1, H), out[:, :, :-1]], dim=2)
        x_rows, h_rows = x.reshape(K, E * T, -1), h_prev.reshape(K, E * T, H)
        gi = torch.baddbmm(b_ih.unsqueeze(1), x_rows, w_ih.transpose(1, 2)).view(K, E, T, 3 * H)
        gh = torch.baddbmm(b_hh.unsqueeze(1), h_rows, w_hh.transpose(1, 2)).view(K, E, T, 3 * H)
        z, c_n, coef = gru_gate_derivatives(gi, gh, h_prev)
        d_gh = torch.empty_like(coef)
        d_h = torch.empty_like(out)
        carry = x.new_zeros(K, E, H)
        steps = zip(
            d_out.unbind(2),
            d_h.unbind(2),
            d_gh.view(K, E, T, 3, H).unbind(2),
            coef.view(K, E, T, 3, H).unbind(2),
            z.unbind(2),
        )
        for d_out_t, d_h_t, d_gh_t, coef_t, z_t in reversed(list(steps)):
            dh = torch.add(d_out_t, carry, out=d_h_t)
            g = torch.mul(coef_t, dh.unsqueeze(2), out=d_gh_t)
            carry = torch.baddbmm(dh * z_t, g.view(K, E, 3 * H), w_hh)
        d_gi = d_gh.clone()
        d_gi[..., 2 * H :] = d_h * c_n
        d_gi, d_gh = d_gi.view(K, E * T, 3 * H), d_gh.view(K, E * T, 3 * H)
        d_x = torch.bmm(d_gi, w_ih).view(K, E, T, -1) if ctx.needs_input_grad[0] else None
        return (
            d_x,
            torch.bmm(d_gi.transpose(1, 2), x_rows),
            torch.bmm(d_gh.transpose(1, 2), h_rows),
            d_gi.sum(1),
            d_gh.sum(1),
        )


def _stacked_gru(
    x: torch.Tensor, w_ih: torch.Tensor, w_hh: torch.Tensor, b_ih: torch.Tensor, b_hh: torch.Tensor
) -> torch.Tensor:
    """The forward recurrence (K, E, T, in) -> (K, E, T, H), nn.GRU's gate order."""
    K, E, T, _ = x.shape
    H = w_hh.shape[2]
    gi = torch.baddbmm(b_ih.unsqueeze(1), x.reshape(K, E * T, -1), w_ih.transpose(1, 2))
    gi = gi.view(K, E, T, 3 * H)
    w_hh_t, b = w_hh.transpose(1, 2), b_hh.unsqueeze(1)
    out = x.new_empty(K, E, T, H)
    h = x.new_zeros(K, E, H)
    for g, h_t in zip(gi.unbind(2), out.unbind(2)):
        gh = torch.baddbmm(b, h, w_hh_t)
        rz = torch.add(g[..., : 2 * H], gh[..., : 2 * H]).sigmoid_()
        n = torch.addcmul(g[..., 2 * H :], rz[..., :H], gh[..., 2 * H :]).tanh_()
        h = torch.lerp(n, h, rz[..., H:], out=h_t)
    return out


class StackedGRU(nn.Module):
    """K :class:`agents.networks.GRU` (nn.GRU parameter names, (K, ...) each) over seed blocks."""

    def __init__(self, grus: list[GRU]):
        super().__init__()
        self.input_size, self.hidden_size = grus[0].input_size, grus[0].hidden_size
        self.rnn = nn.Module()
        for name, _ in grus[0].rnn.named_parameters():
            stacked = torch.stack([getattr(g.rnn, name).detach() for g in grus])
            self.rnn.register_parameter(name, nn.Parameter(stacked))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(K * E, T, input) seed-major -> (K * E, T, hidden) from a zero state."""
        rnn = self.rnn
        K = rnn.weight_ih_l0.shape[0]
        xk = x.reshape(K, -1, *x.shape[1:])
        weights = (rnn.weight_ih_l0, rnn.weight_hh_l0, rnn.bias_ih_l0, rnn.bias_hh_l0)
        if torch.is_grad_enabled() and (x.requires_grad or rnn.weight_hh_l0.requires_grad):
            out = _StackedGRUSequence.apply(xk, *weights)
        else:
            out = _stacked_gru(xk, *weights)
        return out.reshape(x.shape[0], *out.shape[2:])


_STACKED = {nn.Linear: StackedLinear, nn.Embedding: StackedEmbedding, GRU: StackedGRU}


def stack_modules(modules: list[nn.Module]) -> nn.Module:
    """One module of ``modules``' structure (one per seed, the same architecture) whose linear
    layers, embeddings and GRUs hold every seed's weights stacked."""
    stacked = copy.deepcopy(modules[0])
    for name, module in modules[0].named_modules():
        kind = _STACKED.get(type(module))
        if kind is None:
            continue
        parent_name, _, attr = name.rpartition(".")
        parent = stacked.get_submodule(parent_name) if parent_name else stacked
        setattr(parent, attr, kind([m.get_submodule(name) for m in modules]))
    return stacked


def stack_agents(agents: list[Agent]) -> Agent:
    """One agent holding the weights of ``agents`` (same config, one per seed) stacked."""
    stacked = stack_modules(agents)
    stacked.seeds = len(agents)  # type: ignore[attr-defined]
    return stacked  # type: ignore[return-value]


def stack_states(states: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Single-seed state dicts (one per seed) as the state dict of their stacked module."""
    return {name: torch.stack([s[name] for s in states]) for name in states[0]}


def seed_state(state: dict[str, torch.Tensor], k: int) -> dict[str, torch.Tensor]:
    """Seed ``k``'s slice of a stacked module's state dict, as independent tensors."""
    return {name: value[k].clone() for name, value in state.items()}


def _is_shared(key: str, value: torch.Tensor) -> bool:
    # Adam's step count is one number for all seeds: they step together
    return key == "step" or value.dim() == 0


def seed_optimiser_state(opt: torch.optim.Optimizer, k: int) -> dict[str, Any]:
    """Seed ``k``'s part of an optimiser over stacked parameters, in the single-seed format:
    per-parameter tensors sliced, the step count copied."""
    full = opt.state_dict()
    state = {
        idx: {
            key: value.clone() if _is_shared(key, value) else value[k].clone()
            for key, value in entry.items()
        }
        for idx, entry in full["state"].items()
    }
    return {"state": state, "param_groups": copy.deepcopy(full["param_groups"])}


def load_seed_optimiser_states(opt: torch.optim.Optimizer, states: list[dict[str, Any]]) -> None:
    """Stack single-seed optimiser states (with the same step count each) into ``opt``."""
    first = states[0]
    merged: dict[int, dict[str, torch.Tensor]] = {}
    for idx, entry in first["state"].items():
        merged[idx] = {}
        for key, value in entry.items():
            if _is_shared(key, value):
                counts = {float(s["state"][idx][key]) for s in states}
                if len(counts) != 1:
                    raise ValueError(f"optimiser {key} differs between the seeds: {sorted(counts)}")
                merged[idx][key] = value
            else:
                merged[idx][key] = torch.stack([s["state"][idx][key] for s in states])
    opt.load_state_dict({"state": merged, "param_groups": first["param_groups"]})


def seed_grad_norms(params: list[nn.Parameter], seeds: int, max_norm: float | None) -> torch.Tensor:
    """(seeds,) gradient norm of each seed over ``params``; clips each seed to ``max_norm`` as
    ``nn.utils.clip_grad_norm_`` clips one agent's."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros(seeds)
    norms = torch.stack(
        [torch.linalg.vector_norm(g.reshape(seeds, -1), dim=1) for g in grads]
    ).norm(dim=0)
    if max_norm is not None:
        coef = (max_norm / (norms + 1e-6)).clamp(max=1.0)
        for g in grads:
            g.mul_(coef.view(seeds, *([1] * (g.dim() - 1))))
    return norms


@torch.no_grad()
def stacked_policy_step(agent: Agent) -> PolicyStep:
    """The actor step of a stacked agent for K * E running episodes (seed-major rows).

    The same function as each seed's ``Agent.frozen_policy_step`` (to float rounding), laid out
    the same way: embeddings folded into the GRU's input projection, weights transposed once.
    Valid until the weights change.
    """
    K = agent.seeds
    enc, H = agent.actor_encoder, agent.hidden_size
    rnn = enc.gru.rnn
    w_ih = rnn.weight_ih_l0.detach()  # (K, 3H, in)
    size_a, size_o = enc.phi_a.size, enc.phi_o.size
    w_a, w_o = w_ih[:, :, :size_a], w_ih[:, :, size_a : size_a + size_o]
    if enc.phi_a.embedding is not None:  # its "nothing yet" row is zero
        table_a = torch.bmm(enc.phi_a.embedding.weight.detach(), w_a.transpose(1, 2))
    else:  # one-hot actions, "nothing yet" encodes as zeros
        table_a = torch.cat([w_a.transpose(1, 2), w_a.new_zeros(K, 1, 3 * H)], dim=1)
    table_a = table_a + rnn.bias_ih_l0.detach().unsqueeze(1)  # (K, A + 1, 3H)
    num_a = table_a.shape[1]
    table_a = table_a.reshape(K * num_a, 3 * H)
    obs_embedded = isinstance(enc.phi_o, StackedEmbedding)
    if obs_embedded:
        obs_table = torch.bmm(enc.phi_o.weight.detach(), w_o.transpose(1, 2))
        num_o = obs_table.shape[1]
        obs_table = obs_table.reshape(K * num_o, 3 * H)
    else:
        obs_weight = w_o.transpose(1, 2).contiguous()  # (K, d_o, 3H)
    w_r = w_ih[:, :, -1].clone() if enc.with_reward else None  # (K, 3H)
    w_hh = rnn.weight_hh_l0.detach().transpose(1, 2).contiguous()
    b_hh = rnn.bias_hh_l0.detach().clone().unsqueeze(1)
    layers = [
        (m.weight.detach().transpose(1, 2).contiguous(), m.bias.detach().clone().unsqueeze(1))
        for m in agent.policy
        if isinstance(m, StackedLinear)
    ]
    last = len(layers) - 1

    @torch.no_grad()
    def step(
        prev_actions: torch.Tensor,
        obs: torch.Tensor,
        prev_rewards: torch.Tensor,
        h: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        E = prev_actions.shape[0] // K
        block = torch.arange(K, device=prev_actions.device).repeat_interleave(E)
        gi = table_a.index_select(0, prev_actions + block * num_a).view(K, E, 3 * H)
        if obs_embedded:
            gi = gi + obs_table.index_select(0, obs + block * num_o).view(K, E, 3 * H)
        else:
            gi = torch.baddbmm(gi, obs.view(K, E, -1), obs_weight)
        if w_r is not None:
            gi = gi + prev_rewards.view(K, E, 1) * w_r.unsqueeze(1)
        hk = h.view(K, E, H)
        gh = torch.baddbmm(b_hh, hk, w_hh)
        rz = torch.add(gi[..., : 2 * H], gh[..., : 2 * H]).sigmoid_()
        n = torch.addcmul(gi[..., 2 * H :], rz[..., :H], gh[..., 2 * H :]).tanh_()
        hk = torch.lerp(n, hk, rz[..., H:])
        x = hk
        for i, (w, b) in enumerate(layers):
            x = torch.baddbmm(b, x, w)
            if i < last:
                x.relu_()
        return x.reshape(K * E, -1), hk.reshape(K * E, H)

    return step
