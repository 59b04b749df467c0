"""Per-episode score-function gradients for several estimators at once, and their minibatch means.

Every estimator of ``docs/measurement.md`` has the form

    g^e_i = grad_theta sum_t w^e_{i,t} log pi(a_t | h_t)        (episode i, estimator e)

with theta the ACTOR's parameters (``agent.actor_encoder`` and ``agent.policy``; a critic that
shares the encoder is not differentiated: only log pi is) and weights ``w`` of shape (E, B, T)
that already hold gamma^t and the estimator's psi_t. They share the score function, so:

* :func:`per_episode_gradients` runs ONE forward pass per chunk of episodes and one VJP batched
  over the E estimators, and yields the flattened per-episode gradients (E, b, P) chunk by chunk.
  The default engine (``method="fused"``) writes the actor's backward out by hand (GRU BPTT and
  the ReLU MLP) and forms each layer's per-episode weight gradient as one batched matmul of the
  layer's output cotangents with its inputs (sum over time inside the matmul): the same FLOPs as
  E ordinary backward passes. Within a chunk, episodes run sorted by length so finished ones drop
  out of the recurrence, and the MLP head runs on the real (unpadded) steps only. At the default
  network sizes it takes 0.9-1.3x the time of :func:`mean_gradient` (``benchmarks/gradients.py``).
  ``method="vmap"`` is the generic ``torch.func`` route (``vmap`` over episodes of ``vjp`` of
  the unrolled GRU, ``vmap`` over estimators inside): about 10x slower than ``fused`` (the
  per-episode W_hh gradient is accumulated step by step as outer products), but it only needs
  ``actor_encoder.unrolled`` and ``policy``.
* :func:`mean_gradient` is the physical limit: the bank mean per estimator with one forward and
  one ordinary backward per estimator (plus the two half-bank means, for the split-half cosine).
* :func:`minibatch_estimates` streams the per-episode gradients, in bank order, into disjoint
  episode-mean minibatch draws for every M and hands them to per-(estimator, M) sinks such as
  :class:`gradvar.measure.stats.StreamingEstimates`, without storing the draws.
* :func:`naive_per_episode_gradients` is the slow reference: a Python loop over episodes and
  estimators with ``torch.autograd.grad`` through ``agent.log_probs`` (packed ``nn.GRU``).

Masking happens HERE, not in the caller: every function ignores the weights at padded positions
(t >= the episode's length) by replacing them with 0 using ``torch.where`` before anything else,
so garbage there (even NaN or inf) cannot leak. Padded actions and observations affect log pi only
at padded positions (the GRU is causal), and those get weight 0; the fused engine does not even
evaluate the policy head there.

Flat layout: a gradient vector concatenates the flattened parameters in the order of
:func:`actor_params` (``actor_encoder.*`` then ``policy.*``, ``named_parameters`` order);
:func:`unflatten` splits one back into named tensors.

Memory: one yielded chunk is E * b * P floats; the default chunk size keeps it, together with
the engine's buffers (E * b * T * O(widths) floats), under ``memory_bytes`` (300 MB by
default). Nothing of size N x P (N = bank size) is ever built, except by the naive reference.
"""

from __future__ import annotations

import ctypes
import ctypes.util
from collections.abc import Callable, Hashable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import NamedTuple, Protocol

import torch
import torch.nn.functional as F
from torch import nn

from agents.agent import Agent
from agents.networks import BoxEncoder, DiscreteEncoder, HistoryEncoder
from agents.rollout import EpisodeBatch
from gradvar.measure.workspace import Workspace

__all__ = [
    "ACTOR_MODULES",
    "DEFAULT_MEMORY_BYTES",
    "MeanGradient",
    "MinibatchDraws",
    "StreamResult",
    "actor_params",
    "default_chunk",
    "mean_gradient",
    "minibatch_estimates",
    "minibatch_means",
    "naive_per_episode_gradients",
    "num_params",
    "per_episode_gradients",
    "unflatten",
]

#: The agent's submodules whose parameters make theta.
ACTOR_MODULES = ("actor_encoder", "policy")
#: Default bound on one chunk's memory (yielded gradients plus the engine's buffers).
DEFAULT_MEMORY_BYTES = 300 * 10**6
#: glibc's M_TRIM_THRESHOLD and M_MMAP_THRESHOLD options of mallopt; the mmap threshold set while
#: gradients stream (1 MiB) and the one set after (32 MiB, the most glibc's own adaptive
#: threshold reaches on 64 bits), with the trim threshold its adaptive rule pairs with it (2x).
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MAPPED_THRESHOLD, _HEAP_THRESHOLD = 1 << 20, 32 << 20


def _mallopt(option: int, value: int) -> bool:
    """Set one of glibc's malloc options; whether it was set (False off glibc)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.mallopt(option, value))
    except (OSError, AttributeError):
        return False


@contextmanager
def large_blocks_mapped() -> Iterator[bool]:
    """Inside the block, glibc serves allocations of 1 MiB and more by mmap; yields whether it
    could be set (False off glibc).

    glibc raises its mmap threshold (up to 32 MiB) each time a large block is freed, so the
    streamed gradient chunks and their per-sink temporaries (megabytes each, freed every
    chunk) end up on the heap, where the small long-lived allocations made between them (the
    per-draw scalars) pin the freed space: a stream of 100 chunks of 24 MB into one
    ``StreamingEstimates`` grew the process by 1.8 GB, and a default Cleaner measurement, with
    both forms and three refits, by 22 GB. A fixed threshold returns every large block to the
    system when it is freed.

    Only for the streaming stages: a mapped block is a fresh, zero-filled mapping, so code that
    allocates and frees the same megabyte-sized temporaries every step (the oracle's 4096-copy
    rollouts, the critic fits) pays page faults for each one; the oracle ran 1.8x slower under
    it on Car-Flag. On leaving, the threshold is fixed at 32 MiB and the trim threshold at 64
    MiB, where glibc's adaptive rule ends up once a large block has been freed.
    """
    ok = _mallopt(_M_MMAP_THRESHOLD, _MAPPED_THRESHOLD)
    try:
        yield ok
    finally:
        if ok:  # a fixed threshold also fixes the trim threshold: freed heap tops stay mapped
            _mallopt(_M_MMAP_THRESHOLD, _HEAP_THRESHOLD)
            _mallopt(_M_TRIM_THRESHOLD, 2 * _HEAP_THRESHOLD)


# --- parameters ----------------------------------------------------------------------------


def actor_params(agent: Agent) -> dict[str, torch.Tensor]:
    """theta: the actor's named parameters, ``actor_encoder.*`` then ``policy.*``.

    The values are ``detach()``ed references (they share storage with the agent's parameters,
    so they follow later in-place updates of the agent; clone them to freeze a copy).
    """
    out: dict[str, torch.Tensor] = {}
    for prefix in ACTOR_MODULES:
        for name, p in getattr(agent, prefix).named_parameters():
            out[f"{prefix}.{name}"] = p.detach()
    return out


def num_params(agent: Agent) -> int:
    """P, the number of actor parameters (the length of a flat gradient)."""
    return sum(p.numel() for p in actor_params(agent).values())


def unflatten(flat: torch.Tensor, agent: Agent) -> dict[str, torch.Tensor]:
    """Split flat gradients (..., P) into named views (..., *shape), :func:`actor_params` order."""
    params = actor_params(agent)
    total = sum(p.numel() for p in params.values())
    if flat.shape[-1] != total:
        raise ValueError(f"expected a last dimension of {total} (P), got {tuple(flat.shape)}")
    out, offset = {}, 0
    for name, p in params.items():
        out[name] = flat[..., offset : offset + p.numel()].unflatten(-1, p.shape)
        offset += p.numel()
    return out


def _flat_offsets(params: Mapping[str, torch.Tensor]) -> dict[str, tuple[int, int]]:
    offsets, offset = {}, 0
    for name, p in params.items():
        offsets[name] = (offset, offset + p.numel())
        offset += p.numel()
    return offsets


@contextmanager
def actor_requires_grad(agent: Agent):
    """Temporarily make exactly the actor parameters require grad (restored on exit)."""
    actor = {id(p) for m in ACTOR_MODULES for p in getattr(agent, m).parameters()}
    saved = [(p, p.requires_grad) for p in agent.parameters()]
    try:
        for p in agent.parameters():
            p.requires_grad_(id(p) in actor)
        with torch.enable_grad():
            yield [p for m in ACTOR_MODULES for p in getattr(agent, m).parameters()]
    finally:
        for p, flag in saved:
            p.requires_grad_(flag)


def unique_actor_parameters(agent: Agent) -> list[nn.Parameter]:
    """The parameter objects in :func:`actor_params` order (one entry per name)."""
    return [p for m in ACTOR_MODULES for _, p in getattr(agent, m).named_parameters()]


# --- weights and chunking --------------------------------------------------------------------


def _masked_weights(batch: EpisodeBatch, weights: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """(E, B, T) weights in ``dtype`` with every padded position set to exactly 0."""
    w = torch.as_tensor(weights)
    if w.dim() == 2:
        w = w.unsqueeze(0)
    if w.dim() != 3 or tuple(w.shape[1:]) != (batch.batch_size, batch.horizon):
        raise ValueError(
            f"weights must have shape (E, {batch.batch_size}, {batch.horizon}) "
            f"(estimators, episodes, steps), got {tuple(w.shape)}"
        )
    return torch.where(batch.mask.bool().unsqueeze(0), w.to(dtype), torch.zeros((), dtype=dtype))


def _buffer_widths(agent: Agent) -> tuple[int, int]:
    """Floats per (episode, step) of the fused engine's buffers: (per estimator, shared)."""
    hidden = agent.actor_encoder.hidden_size
    widths = [m.out_features for m in agent.policy if isinstance(m, nn.Linear)]
    # per estimator: dgi, dgh, real-step dgi (3H each), dfeat (H), the layer cotangents
    # (H + hidden widths, and the logits'); shared: gi (3H), h, r, z, n, h_n and three
    # coefficients (8H), the hidden activations
    return 10 * hidden + hidden + sum(widths), 11 * hidden + sum(widths[:-1])


def default_chunk(
    agent: Agent, batch: EpisodeBatch, num_estimators: int, memory_bytes: int = DEFAULT_MEMORY_BYTES
) -> int:
    """Episodes per chunk that keep one chunk's memory under ``memory_bytes``.

    Per episode: E * (P + T * per-estimator buffers) + T * shared buffers floats (T the bank's
    horizon, an upper bound for every chunk); the E * P yielded gradients dominate.
    """
    itemsize = next(agent.policy.parameters()).element_size()
    per_estimator, shared = _buffer_widths(agent)
    per_episode = (
        num_estimators * (num_params(agent) + batch.horizon * per_estimator)
        + batch.horizon * shared
    ) * itemsize
    return int(max(1, min(batch.batch_size, memory_bytes // per_episode)))


# --- the fused engine ------------------------------------------------------------------------


class _Packing(NamedTuple):
    """A chunk's episodes sorted by length, longest first, as the fused engine runs them."""

    order: torch.Tensor
    """Chunk row of each sorted episode."""
    sorted_len: torch.Tensor
    """``lengths[order]``."""
    lengths: list[int]
    """Sorted lengths, as Python ints."""
    rows: list[int]
    """``order`` as Python ints."""
    starts: list[int]
    """Where each sorted episode's real steps start among all real steps, packed."""
    active: list[int]
    """Number of episodes still going at each step t (a prefix of the sorted ones)."""
    valid: torch.Tensor
    """(b, T) real steps, in sorted order."""

    @classmethod
    def of(cls, lengths: torch.Tensor, T: int) -> _Packing:
        order = torch.argsort(lengths, descending=True, stable=True)
        sorted_len = lengths[order]
        Ls = sorted_len.tolist()
        starts = [0] * len(Ls)
        for k in range(1, len(Ls)):
            starts[k] = starts[k - 1] + Ls[k - 1]
        steps = torch.arange(T, device=lengths.device)
        active = (sorted_len[:, None] > steps[None, :]).sum(0).tolist()
        valid = steps[None, :] < sorted_len[:, None]
        return cls(order, sorted_len, Ls, order.tolist(), starts, active, valid)


class _GruTape(NamedTuple):
    """What the GRU's backward needs from its forward, all (b, T[+1], H) in sorted order."""

    hs: torch.Tensor
    """Hidden states h_{-1} .. h_{T-1} (b, T + 1, H), 0 past an episode's end."""
    r: torch.Tensor
    z: torch.Tensor
    c_n: torch.Tensor
    """d h_t / d a_n = (1 - z)(1 - n^2), a_n the candidate's pre-activation."""
    c_z: torch.Tensor
    """d h_t / d a_z = (h_prev - n) z (1 - z)."""
    c_r: torch.Tensor
    """d a_n / d a_r = h_n r (1 - r), h_n the hidden projection of the candidate."""


class _FusedActor:
    """The actor's forward and a hand-written backward, batched over estimators.

    Supports exactly the networks of :mod:`agents.networks`: a :class:`HistoryEncoder`
    (action and observation encoders: embedding, one-hot or Box pass-through; optional reward
    input) feeding the F.linear GRU, and a policy ``nn.Sequential`` of ``nn.Linear`` layers with
    ``nn.ReLU`` between them. Anything else raises ``NotImplementedError`` (use ``vmap``).
    """

    def __init__(self, agent: Agent, reuse_output: bool = False):
        enc = agent.actor_encoder
        if not isinstance(enc, HistoryEncoder):
            raise NotImplementedError(f"fused engine: unsupported encoder {type(enc).__name__}")
        self.names = {id(p): n for n, p in zip(actor_params(agent), unique_actor_parameters(agent))}
        self.offsets = _flat_offsets(actor_params(agent))
        self.num_params = sum(b - a for a, b in self.offsets.values())
        if not isinstance(enc.phi_a, DiscreteEncoder):
            raise NotImplementedError("fused engine: action encoder must be a DiscreteEncoder")
        self.num_actions = enc.phi_a.num
        emb = enc.phi_a.embedding
        self.emb_a = (
            None
            if emb is None
            else (emb.weight.detach(), emb.padding_idx, self.names[id(emb.weight)])
        )
        self.size_a = enc.phi_a.size
        if isinstance(enc.phi_o, nn.Embedding):
            if enc.phi_o.padding_idx is not None or enc.phi_o.max_norm is not None:
                raise NotImplementedError("fused engine: plain observation embeddings only")
            self.emb_o = (enc.phi_o.weight.detach(), None, self.names[id(enc.phi_o.weight)])
        elif isinstance(enc.phi_o, BoxEncoder):
            self.emb_o = None
        else:
            raise NotImplementedError(
                f"fused engine: unsupported observation encoder {type(enc.phi_o).__name__}"
            )
        self.size_o = enc.phi_o.size
        self.with_reward = enc.with_reward
        rnn = enc.gru.rnn
        self.hidden = enc.gru.hidden_size
        self.w_ih, self.b_ih = rnn.weight_ih_l0.detach(), rnn.bias_ih_l0.detach()
        self.w_hh, self.b_hh = rnn.weight_hh_l0.detach(), rnn.bias_hh_l0.detach()
        self.gru_names = tuple(
            self.names[id(p)]
            for p in (rnn.weight_ih_l0, rnn.weight_hh_l0, rnn.bias_ih_l0, rnn.bias_hh_l0)
        )
        self.layers: list[tuple[torch.Tensor, torch.Tensor | None, str, str | None]] = []
        modules = list(agent.policy)
        for i, m in enumerate(modules):
            if isinstance(m, nn.Linear):
                if i > 0 and not isinstance(modules[i - 1], nn.ReLU):
                    raise NotImplementedError(
                        "fused engine: policy layers must alternate Linear and ReLU"
                    )
                self.layers.append(
                    (
                        m.weight.detach(),
                        None if m.bias is None else m.bias.detach(),
                        self.names[id(m.weight)],
                        None if m.bias is None else self.names[id(m.bias)],
                    )
                )
            elif not (
                isinstance(m, nn.ReLU)
                and i + 1 < len(modules)
                and isinstance(modules[i + 1], nn.Linear)
            ):
                raise NotImplementedError(f"fused engine: unsupported policy layer {m}")
        self.dtype = self.w_hh.dtype
        self.workspace = Workspace(self.w_hh.device)
        self.reuse_output = reuse_output

    def _view(self, out: torch.Tensor, name: str, shape: tuple[int, ...]) -> torch.Tensor:
        """The (E, b, *shape) slice of the flat output that holds parameter ``name``."""
        lo, hi = self.offsets[name]
        return out[:, :, lo:hi].unflatten(-1, shape)

    def _linear_grads(
        self,
        out: torch.Tensor,
        w_name: str,
        b_name: str | None,
        d: torch.Tensor,
        inp: torch.Tensor,
        episodes: list[tuple[int, int, int]],
        padded: bool,
    ) -> None:
        """Per-episode grads of y = x W^T + b from output cotangents ``d`` and inputs ``inp``.

        ``episodes`` lists (output row, start, length). Packed rows (``padded=False``): d is
        (E, n, out), inp (n, in), the episode's steps are rows start .. start + length - 1.
        Padded (``padded=True``): d is (E, b, T, out), inp (b, T, in), ``start`` is the
        episode's index in b and its steps are 0 .. length - 1.
        The sum over the episode's steps happens inside one matmul per episode.
        """
        E, o, i = d.shape[0], d.shape[-1], inp.shape[-1]
        w_view = self._view(out, w_name, (o, i))
        b_view = None if b_name is None else self._view(out, b_name, (o,))
        for row, start, length in episodes:
            if padded:
                d_ep, x_ep = d[:, start, :length], inp[start, :length]
            else:
                d_ep, x_ep = d[:, start : start + length], inp[start : start + length]
            torch.bmm(d_ep.transpose(1, 2), x_ep.expand(E, length, i), out=w_view[:, row])
            if b_view is not None:
                torch.sum(d_ep, dim=1, out=b_view[:, row])

    def gradients(self, chunk: EpisodeBatch, w: torch.Tensor) -> torch.Tensor:
        """Per-episode gradients (E, b, P) of sum_t w[e, i, t] log pi(a_t | h_t).

        The chunk's episodes are processed sorted by length (longest first), so that at step t
        the recurrence only runs the episodes still going (like packed sequences); the MLP
        head runs on the packed real steps only. Results are written back in chunk order.
        """
        E, b, T = w.shape
        pack = _Packing.of(chunk.lengths, T)
        x, prev_a, obs = self._inputs(chunk, pack, T)
        tape = self._gru_forward(x, pack)
        out = (
            self.workspace.get("out", (E, b, self.num_params), self.dtype)
            if self.reuse_output
            else x.new_empty(E, b, self.num_params)
        )
        dfeat = self._head_pass(out, chunk, pack, tape.hs, w)
        dgi, dgh = self._gru_backward(dfeat, tape, pack)
        del dfeat
        name_ih, name_hh, name_bih, name_bhh = self.gru_names
        by_row = [(row, k, L) for k, (row, L) in enumerate(zip(pack.rows, pack.lengths))]
        self._linear_grads(out, name_ih, name_bih, dgi, x, by_row, padded=True)
        self._linear_grads(out, name_hh, name_bhh, dgh, tape.hs[:, :T], by_row, padded=True)
        del dgh
        if self.emb_a is not None or self.emb_o is not None:
            dgi_real = dgi[:, pack.valid]  # (E, n, 3H)
            episode = torch.repeat_interleave(pack.order, pack.sorted_len)  # its chunk row
            if self.emb_a is not None:
                self._embedding_grad(out, self.emb_a, 0, prev_a[pack.valid], episode, dgi_real)
            if self.emb_o is not None:
                self._embedding_grad(
                    out, self.emb_o, self.size_a, obs[pack.valid], episode, dgi_real
                )
        return out

    def _inputs(
        self, chunk: EpisodeBatch, pack: _Packing, T: int
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The GRU's inputs (b, T, in) in sorted order, with the sorted previous actions and
        observations that the embedding gradients index."""
        prev_a = chunk.prev_actions[pack.order, :T]
        obs = chunk.obs[pack.order, :T]
        dtype, parts = self.dtype, []
        if self.emb_a is None:
            parts.append(F.one_hot(prev_a, self.num_actions + 1)[..., : self.num_actions].to(dtype))
        else:
            parts.append(F.embedding(prev_a, self.emb_a[0], padding_idx=self.emb_a[1]))
        parts.append(obs.to(dtype) if self.emb_o is None else F.embedding(obs, self.emb_o[0]))
        if self.with_reward:
            parts.append(chunk.prev_rewards[pack.order, :T].unsqueeze(-1).to(dtype))
        return torch.cat(parts, dim=-1), prev_a, obs

    def _gru_forward(self, x: torch.Tensor, pack: _Packing) -> _GruTape:
        """The GRU over the sorted episodes, keeping what the backward needs."""
        dtype, H = self.dtype, self.hidden
        b, T = x.shape[:2]
        ws = self.workspace
        gi = ws.get("gi", (b, T, 3 * H), dtype)  # input projections of all steps at once
        torch.addmm(self.b_ih, x.view(b * T, -1), self.w_ih.t(), out=gi.view(b * T, 3 * H))
        hs = ws.get("hs", (b, T + 1, H), dtype, zero=True)  # h_{-1} = 0, ..., 0 past the end
        rz_all = ws.get("rz", (b, T, 2 * H), dtype, zero=True)
        n_all = ws.get("n", (b, T, H), dtype, zero=True)
        hn_all = ws.get("hn", (b, T, H), dtype, zero=True)
        w_hh_t = self.w_hh.t()
        h = hs[:, 0]
        for t in range(T):
            m = pack.active[t]
            h = h[:m]
            gh = torch.addmm(self.b_hh, h, w_hh_t)
            rz = torch.sigmoid(gi[:m, t, : 2 * H] + gh[:, : 2 * H])
            n = torch.tanh(gi[:m, t, 2 * H :] + rz[:, :H] * gh[:, 2 * H :])
            h = n + rz[:, H:] * (h - n)
            rz_all[:m, t] = rz
            n_all[:m, t] = n
            hn_all[:m, t] = gh[:, 2 * H :]
            hs[:m, t + 1] = h
        h_prev = hs[:, :T]
        r_all, z_all = rz_all[..., :H], rz_all[..., H:]
        # backward coefficients, shared by all estimators
        c_n = ws.get("c_n", (b, T, H), dtype)  # d h_t / d a_n = (1 - z)(1 - n^2)
        torch.mul(n_all, n_all, out=c_n).neg_().add_(1).mul_(1 - z_all)
        c_z = ws.get("c_z", (b, T, H), dtype)  # d h_t / d a_z = (h_prev - n) z (1 - z)
        torch.sub(h_prev, n_all, out=c_z).mul_(z_all).mul_(1 - z_all)
        c_r = ws.get("c_r", (b, T, H), dtype)  # d a_n / d a_r = h_n r (1 - r)
        torch.mul(hn_all, r_all, out=c_r).mul_(1 - r_all)
        return _GruTape(hs, r_all, z_all, c_n, c_z, c_r)

    def _head_pass(
        self,
        out: torch.Tensor,
        chunk: EpisodeBatch,
        pack: _Packing,
        hs: torch.Tensor,
        w: torch.Tensor,
    ) -> torch.Tensor:
        """The policy head forward on the real steps and its backward, batched over
        estimators: writes the head's per-episode gradients into ``out`` and returns the
        cotangents of the GRU's outputs (E, b, T, H), 0 on padded steps."""
        E, b, T = w.shape
        dtype, ws = self.dtype, self.workspace
        acts = [hs[:, 1:][pack.valid]]  # (n, H): the real steps, episode after episode
        a = acts[0]
        for i, (W, bias, _, _) in enumerate(self.layers):
            a = F.linear(a, W, bias)
            if i + 1 < len(self.layers):
                a = torch.relu(a)
                acts.append(a)
        probs = torch.softmax(a, dim=-1)  # (n, A)
        packed = list(zip(pack.rows, pack.starts, pack.lengths))
        onehot = F.one_hot(chunk.actions[pack.order, :T][pack.valid], probs.shape[-1]).to(dtype)
        d = w[:, pack.order][:, pack.valid].unsqueeze(-1) * (onehot - probs)  # d/d logits
        del onehot, probs
        for i in range(len(self.layers) - 1, -1, -1):
            W, _, w_name, b_name = self.layers[i]
            self._linear_grads(out, w_name, b_name, d, acts[i], packed, padded=False)
            d = torch.matmul(d, W, out=ws.get(f"d{i}", (E, d.shape[1], W.shape[1]), dtype))
            if i > 0:
                d.mul_(acts[i] > 0)
        dfeat = ws.get("dfeat", (E, b, T, self.hidden), dtype, zero=True)
        dfeat[:, pack.valid] = d
        return dfeat

    def _gru_backward(
        self, dfeat: torch.Tensor, tape: _GruTape, pack: _Packing
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """BPTT batched over estimators: the cotangents (E, b, T, 3H) of the input and the
        hidden projections, written (and read) on real steps only."""
        E, b, T, H = dfeat.shape
        dtype, ws = self.dtype, self.workspace
        dgi = ws.get("dgi", (E, b, T, 3 * H), dtype)
        dgh = ws.get("dgh", (E, b, T, 3 * H), dtype)
        carry = ws.get("carry", (E, b, H), dtype, zero=True)
        w_hh = self.w_hh
        for t in range(T - 1, -1, -1):
            m = pack.active[t]
            dh = dfeat[:, :m, t] + carry[:, :m]
            gi_t, gh_t = dgi[:, :m, t], dgh[:, :m, t]
            dan = torch.mul(dh, tape.c_n[:m, t], out=gi_t[..., 2 * H :])
            torch.mul(dan, tape.c_r[:m, t], out=gi_t[..., :H])
            torch.mul(dh, tape.c_z[:m, t], out=gi_t[..., H : 2 * H])
            gh_t[..., : 2 * H] = gi_t[..., : 2 * H]
            torch.mul(dan, tape.r[:m, t], out=gh_t[..., 2 * H :])
            carry[:, :m] = torch.matmul(gh_t, w_hh).addcmul_(dh, tape.z[:m, t])
        return dgi, dgh

    def _embedding_grad(
        self,
        out: torch.Tensor,
        emb: tuple,
        offset: int,
        idx: torch.Tensor,
        episode: torch.Tensor,
        dgi: torch.Tensor,
    ) -> None:
        """Per-episode grad of an embedding feeding the GRU input at columns ``offset``...

        Sums dgi over the steps that looked up each row first (E, b, K, 3H), then maps it
        through the matching columns of W_ih: K x 3H x size per episode instead of T x 3H x size.
        """
        weight, padding_idx, name = emb
        K, size = weight.shape
        E, b = out.shape[:2]
        summed = dgi.new_zeros(E, b * K, dgi.shape[-1])
        summed.index_add_(1, episode * K + idx, dgi)
        view = self._view(out, name, (K, size))
        view.copy_(torch.matmul(summed.view(E, b, K, -1), self.w_ih[:, offset : offset + size]))
        if padding_idx is not None:  # nn.Embedding never updates its padding row
            view[:, :, padding_idx] = 0


# --- the vmap engine ---------------------------------------------------------------------


class _UnrolledActor(nn.Module):
    """log pi(a_t | h_t) of one episode through the vmappable unrolled GRU.

    Mirrors ``HistoryEncoder.inputs``, except that a parameter-free one-hot action encoding
    arrives precomputed (``F.one_hot`` checks its input's values, which ``vmap`` cannot do).
    """

    def __init__(self, agent: Agent):
        super().__init__()
        self.actor_encoder = agent.actor_encoder
        self.policy = agent.policy

    def forward(self, prev_actions, onehot_actions, obs, prev_rewards, actions):
        enc = self.actor_encoder
        parts = [
            onehot_actions if enc.phi_a.embedding is None else enc.phi_a(prev_actions),
            enc.phi_o(obs),
        ]
        if enc.with_reward:
            parts.append(prev_rewards.unsqueeze(-1).float())
        feats = enc.gru.unrolled(torch.cat(parts, dim=-1))
        logp_all = torch.log_softmax(self.policy(feats), dim=-1)
        return logp_all.gather(-1, actions.unsqueeze(-1)).squeeze(-1)


def _vmap_gradients(agent: Agent, chunk: EpisodeBatch, w: torch.Tensor) -> torch.Tensor:
    module = _UnrolledActor(agent)
    params = actor_params(agent)
    T = w.shape[-1]
    prev_a = chunk.prev_actions[:, :T]
    num = agent.actor_encoder.phi_a.num
    onehot = F.one_hot(prev_a, num + 1)[..., :num].to(w.dtype)

    def one_episode(prev_a, onehot, obs, prev_r, actions, w_ep):  # w_ep (E, T)
        def logp(p):
            return torch.func.functional_call(module, p, (prev_a, onehot, obs, prev_r, actions))

        _, vjp_fn = torch.func.vjp(logp, params)
        return torch.func.vmap(vjp_fn)(w_ep)[0]

    grads = torch.func.vmap(one_episode, in_dims=(0, 0, 0, 0, 0, 1))(
        prev_a, onehot, chunk.obs[:, :T], chunk.prev_rewards[:, :T], chunk.actions[:, :T], w
    )
    E, b = w.shape[:2]
    return torch.cat([grads[n].transpose(0, 1).reshape(E, b, -1) for n in params], dim=-1)


# --- public engines ----------------------------------------------------------------------------


def per_episode_gradients(
    agent: Agent,
    batch: EpisodeBatch,
    weights: torch.Tensor,
    chunk: int | None = None,
    method: str = "fused",
    memory_bytes: int = DEFAULT_MEMORY_BYTES,
    reuse_buffer: bool = False,
) -> Iterator[torch.Tensor]:
    """Yield per-episode gradients (E, b, P), b episodes at a time, in bank order.

    Row [e, i] of the k-th chunk is grad_theta sum_t w[e, k*chunk + i, t] log pi(a_t | h_t),
    flattened in :func:`actor_params` order; weights at padded positions are ignored (see the
    module docstring). ``weights`` is (E, B, T) with T = ``batch.horizon`` ((B, T): E = 1).

    Args:
        chunk: episodes per chunk (the last one may be shorter); None: :func:`default_chunk`,
            the largest that keeps a chunk under ``memory_bytes``.
        method: ``"fused"`` (hand-written batched backward, fast; the agents' own networks
            only) or ``"vmap"`` (``torch.func.vmap`` over episodes of ``torch.func.vjp``
            through the unrolled GRU; generic and slower).
        reuse_buffer: fused engine only: yield the same buffer every chunk, overwritten when the
            next chunk is computed, so the caller must be done with a chunk (or copy it) before
            asking for the next. Saves the page faults of fresh memory (~20% of the engine's
            time at the default sizes); :func:`minibatch_estimates` is such a consumer as long
            as its sinks keep no references to the draws (``StreamingEstimates`` keeps none).
            Default False: every chunk is a fresh tensor the caller may keep.

    Each chunk runs one forward pass and one VJP batched over the E estimators, on the chunk
    trimmed to its own longest episode; no parameter's ``.grad`` is touched.
    """
    dtype = next(agent.policy.parameters()).dtype
    w_all = _masked_weights(batch, weights, dtype)  # arguments are checked here, not lazily
    E, B, _ = w_all.shape
    if chunk is None:
        chunk = default_chunk(agent, batch, E, memory_bytes)
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    if method == "fused":
        compute = _FusedActor(agent, reuse_output=reuse_buffer).gradients
    elif method == "vmap":

        def compute(sub: EpisodeBatch, w: torch.Tensor) -> torch.Tensor:
            return _vmap_gradients(agent, sub, w)
    else:
        raise ValueError(f"unknown method {method!r}; valid: fused, vmap")
    return _chunks(batch, w_all, chunk, compute)


def _chunks(
    batch: EpisodeBatch,
    w_all: torch.Tensor,
    chunk: int,
    compute: Callable[[EpisodeBatch, torch.Tensor], torch.Tensor],
) -> Iterator[torch.Tensor]:
    for start in range(0, batch.batch_size, chunk):
        stop = min(batch.batch_size, start + chunk)
        sub = batch.select(slice(start, stop))
        with torch.no_grad():
            yield compute(sub, w_all[:, start:stop, : sub.horizon])


def _summed_objective_grads(
    agent: Agent, batch: EpisodeBatch, w: torch.Tensor, params: list[nn.Parameter]
) -> torch.Tensor:
    """(E, P) sum over episodes of the gradients: one forward, one backward per estimator."""
    logp, _ = agent.log_probs(batch)
    rows = []
    for e in range(w.shape[0]):
        grads = torch.autograd.grad(
            (w[e] * logp).sum(), params, retain_graph=e + 1 < w.shape[0], allow_unused=True
        )
        rows.append(
            torch.cat(
                [
                    (torch.zeros_like(p) if g is None else g).reshape(-1)
                    for g, p in zip(grads, params)
                ]
            )
        )
    return torch.stack(rows)


def summed_gradient(agent: Agent, batch: EpisodeBatch, weights: torch.Tensor) -> torch.Tensor:
    """(E, P) sums over the batch's episodes of each weighting's gradient, in
    :func:`actor_params` order: one forward and one backward per weighting, nothing per
    episode (the unit of the streaming reference)."""
    dtype = next(agent.policy.parameters()).dtype
    w = _masked_weights(batch, weights, dtype)
    with actor_requires_grad(agent):
        return _summed_objective_grads(agent, batch, w, unique_actor_parameters(agent))


class MeanGradient(NamedTuple):
    """Bank means per estimator, each (E, P): all episodes, first half, second half."""

    mean: torch.Tensor
    half1: torch.Tensor
    half2: torch.Tensor

    def split_half_cosines(self) -> list[float]:
        """cos(half1[e], half2[e]) per estimator (``docs/measurement.md`` flags < 0.99)."""
        from gradvar.measure.stats import split_half_cosine

        return [split_half_cosine(a, b) for a, b in zip(self.half1, self.half2)]


def mean_gradient(agent: Agent, batch: EpisodeBatch, weights: torch.Tensor) -> MeanGradient:
    """The physical limit: mean over the bank of the gradients, with per-half means.

    The halves are episodes [0, B // 2) and [B // 2, B) (B >= 2). Each half gets one forward
    pass through ``agent.log_probs`` (packed ``nn.GRU``) and one ordinary backward per
    estimator, so the whole costs one forward over the bank plus one backward per estimator;
    ``mean`` is the episode-weighted combination of the two half sums. Padded weights are
    ignored as everywhere here.
    """
    dtype = next(agent.policy.parameters()).dtype
    w = _masked_weights(batch, weights, dtype)
    B = batch.batch_size
    if B < 2:
        raise ValueError(f"mean_gradient needs at least 2 episodes (two halves), got {B}")
    half = B // 2
    sums = []
    with actor_requires_grad(agent):
        params = unique_actor_parameters(agent)
        for sl in (slice(0, half), slice(half, B)):
            sub = batch.select(sl)
            sums.append(_summed_objective_grads(agent, sub, w[:, sl, : sub.horizon], params))
    return MeanGradient((sums[0] + sums[1]) / B, sums[0] / half, sums[1] / (B - half))


def naive_per_episode_gradients(
    agent: Agent, batch: EpisodeBatch, weights: torch.Tensor
) -> torch.Tensor:
    """Reference (slow): (E, B, P) by a Python loop over episodes and estimators.

    Each episode alone goes through ``agent.log_probs`` (packed ``nn.GRU``) and each estimator
    gets its own ``torch.autograd.grad``. Builds the full (E, B, P) tensor: small banks only.
    """
    dtype = next(agent.policy.parameters()).dtype
    w = _masked_weights(batch, weights, dtype)
    E, B, _ = w.shape
    out = torch.empty(E, B, num_params(agent), dtype=dtype, device=w.device)
    with actor_requires_grad(agent):
        params = unique_actor_parameters(agent)
        for i in range(B):
            sub = batch.select(slice(i, i + 1))
            logp, _ = agent.log_probs(sub)
            for e in range(E):
                grads = torch.autograd.grad(
                    (w[e, i : i + 1, : sub.horizon] * logp).sum(),
                    params,
                    retain_graph=e + 1 < E,
                    allow_unused=True,
                )
                out[e, i] = torch.cat(
                    [
                        (torch.zeros_like(p) if g is None else g).reshape(-1)
                        for g, p in zip(grads, params)
                    ]
                )
    return out


# --- minibatch draws ---------------------------------------------------------------------------


class MinibatchDraws(NamedTuple):
    """Draws ``start`` .. ``start + k - 1`` of minibatch size M, all estimators.

    ``draws[e, j]`` is the mean of estimator e's gradients over episodes
    [(start + j) M, (start + j + 1) M) of the bank (disjoint blocks: independent draws, and
    paired across estimators since every estimator uses the same episodes).
    """

    batch_size: int
    start: int
    draws: torch.Tensor  # (E, k, P)


def minibatch_means(
    grad_chunks: Iterable[torch.Tensor], batch_sizes: Sequence[int], reuse_buffers: bool = False
) -> Iterator[MinibatchDraws]:
    """Stream per-episode gradient chunks (E, b, P), in bank order, into minibatch draws.

    For each M in ``batch_sizes`` draw k is the mean of episodes [k M, (k + 1) M); chunk
    boundaries do not matter (a block split across chunks is accumulated in the draws' dtype and
    emitted by the chunk that completes it). Draws are in the gradients' dtype; for M = 1
    they are the gradients themselves (views, no copy). Episodes of a last incomplete block
    are dropped. Only one chunk and E x P floats of carry per M are held at any time.

    ``reuse_buffers``: the means and carries of every M live in buffers kept across chunks, so
    the draws yielded are overwritten by the next ones: the consumer must be done with them
    before asking for more. That saves the page faults of fresh memory on every chunk
    (megabytes per M, freed each chunk). Default False: every draw tensor is fresh.
    """
    sizes = [int(m) for m in batch_sizes]
    if any(m < 1 for m in sizes) or len(set(sizes)) != len(sizes):
        raise ValueError(f"batch sizes must be distinct integers >= 1, got {list(batch_sizes)}")
    carry: dict[int, torch.Tensor | None] = {m: None for m in sizes}
    filled = {m: 0 for m in sizes}
    next_draw = {m: 0 for m in sizes}
    buffers = Workspace() if reuse_buffers else None

    def out(name: str, m: int, shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor | None:
        """A kept buffer for ``torch.*(..., out=)``; None (a fresh result) without reuse."""
        return None if buffers is None else buffers.like(f"{name}{m}", shape, like)

    for g in grad_chunks:
        if g.dim() != 3:
            raise ValueError(f"gradient chunks must be (E, b, P), got {tuple(g.shape)}")
        E, b, P = g.shape
        for m in sizes:
            pos = 0
            if filled[m]:
                take = min(m - filled[m], b)
                carry[m] += torch.sum(g[:, :take], dim=1, out=out("part", m, (E, P), g))
                filled[m] += take
                pos = take
                if filled[m] == m:
                    done = torch.div(carry[m], m, out=out("done", m, (E, P), g))
                    yield MinibatchDraws(m, next_draw[m], done.to(g.dtype).unsqueeze(1))
                    next_draw[m] += 1
                    filled[m], carry[m] = 0, None
            full = (b - pos) // m
            if full:
                block = g[:, pos : pos + full * m]
                draws = (
                    block
                    if m == 1
                    else torch.mean(
                        block.reshape(E, full, m, P), dim=2, out=out("mean", m, (E, full, P), g)
                    )
                )
                yield MinibatchDraws(m, next_draw[m], draws)
                next_draw[m] += full
                pos += full * m
            if pos < b:
                carry[m] = torch.sum(g[:, pos:], dim=1, out=out("carry", m, (E, P), g))
                filled[m] = b - pos


class Sink(Protocol):
    """Takes a chunk of draws (k, P), like :class:`gradvar.measure.stats.StreamingEstimates`."""

    def add(self, draws: torch.Tensor) -> None: ...


SinkLike = Sink | Callable[[torch.Tensor], None]


class StreamResult(NamedTuple):
    """What :func:`minibatch_estimates` consumed: episodes, and draws and dropped episodes per M."""

    num_episodes: int
    num_draws: dict[int, int]
    dropped: dict[int, int]


def minibatch_estimates(
    grad_chunks: Iterable[torch.Tensor],
    batch_sizes: Sequence[int],
    sinks: Mapping[tuple[Hashable, int], SinkLike],
    estimators: Sequence[Hashable] | None = None,
    reuse_buffers: bool = False,
) -> StreamResult:
    """Feed the minibatch draws of every (estimator, M) to its sink, chunk by chunk.

    Args:
        grad_chunks: per-episode gradients (E, b, P) in bank order, e.g.
            ``per_episode_gradients(agent, bank, weights)``.
        batch_sizes: the minibatch sizes M (episodes per draw).
        sinks: ``{(estimator, M): sink}``; a sink has ``add(draws (k, P))`` (like
            :class:`gradvar.measure.stats.StreamingEstimates`) or is a callable taking the draws.
            Keys may cover any subset of estimators x ``batch_sizes``; draws without a sink are
            not computed at all (an M with no sink costs nothing).
        estimators: names of the E rows (``estimators[e]`` is row e); default: 0 .. E - 1.
        reuse_buffers: compute the draws in buffers kept across chunks (see
            :func:`minibatch_means`); only for sinks that keep no reference to the draws they
            are given (``StreamingEstimates`` keeps none).

    Draw k of size M is the mean of episodes [k M, (k + 1) M) (see :func:`minibatch_means`),
    so draws are independent and, across estimators, paired draw by draw. The draws are
    never stored here; a sink gets them in chunks (chunk boundaries are arbitrary).
    """
    sizes = [int(m) for m in batch_sizes]
    names = None if estimators is None else list(estimators)
    if names is not None and len(set(names)) != len(names):
        raise ValueError(f"estimator names must be distinct, got {names}")
    for key in sinks:
        if not (isinstance(key, tuple) and len(key) == 2):
            raise ValueError(f"sink keys must be (estimator, M) pairs, got {key!r}")
        if key[1] not in sizes:
            raise ValueError(f"sink {key!r}: M = {key[1]} is not in batch_sizes {sizes}")
        if names is not None and key[0] not in names:
            raise ValueError(f"sink {key!r}: unknown estimator {key[0]!r}; known: {names}")
    used = [m for m in sizes if any(key[1] == m for key in sinks)]
    counts = {"episodes": 0}

    def checked(chunks: Iterable[torch.Tensor]) -> Iterator[torch.Tensor]:
        nonlocal names
        for g in chunks:
            if names is None:
                names = list(range(g.shape[0]))
                for key in sinks:
                    if key[0] not in names:
                        raise ValueError(
                            f"sink {key!r}: unknown estimator {key[0]!r}; "
                            f"rows are 0 .. {g.shape[0] - 1}"
                        )
            if g.shape[0] != len(names):
                raise ValueError(
                    f"gradient chunk has {g.shape[0]} estimators, expected {len(names)} ({names})"
                )
            counts["episodes"] += g.shape[1]
            yield g

    draws_per_m = {m: 0 for m in sizes}
    for item in minibatch_means(checked(grad_chunks), used, reuse_buffers):
        for e, name in enumerate(names):
            sink = sinks.get((name, item.batch_size))
            if sink is None:
                continue
            add = getattr(sink, "add", None)
            (add if add is not None else sink)(item.draws[e])
        draws_per_m[item.batch_size] += item.draws.shape[1]
    n = counts["episodes"]
    num_draws = {m: n // m for m in sizes}
    for m in used:
        assert draws_per_m[m] == num_draws[m]
    return StreamResult(n, num_draws, {m: n - m * (n // m) for m in sizes})
