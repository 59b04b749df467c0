"""Tests for gradvar.measure.gradients: the batched per-episode engine against the naive loop.

Tiny networks (GRU 16, embeddings 8, one head layer of 32); banks mix episode lengths
(including T = 1) by concatenating batches sampled under different episode caps, so the
padding of shorter episodes is exercised. Gradients are compared per (estimator, episode) row
by relative norm error; float32 rounding gives ~1e-7.
"""

from __future__ import annotations

import math

import pytest
import torch

from agents.config import resolve
from agents.rollout import EpisodeBatch, sample_episodes
from agents.train import build_agent, make_env
from gradvar.measure.gradients import (
    actor_params,
    default_chunk,
    mean_gradient,
    minibatch_estimates,
    minibatch_means,
    naive_per_episode_gradients,
    num_params,
    per_episode_gradients,
    unflatten,
)
from gradvar.measure.stats import StreamingEstimates

TINY = dict(hidden_size=16, embed_size=8, head_sizes=(32,), ais_hidden=16)
TOL = 1e-5


def _bank(env: str, agent: str = "asym-ac", caps=(25, 1, 8), n: int = 6, **over):
    """A tiny agent and a bank of episodes mixing the lengths of several episode caps."""
    torch.manual_seed(0)
    cfg = resolve(env, agent, {**TINY, **over})
    ag = build_agent(cfg)
    parts = []
    for j, cap in enumerate(caps):
        c = cfg.replace(max_episode_steps=cap)
        parts.append(
            sample_episodes(
                make_env(c, n, seed=j),
                ag.policy_step,
                ag.initial_hidden(n),
                torch.Generator().manual_seed(j),
            )
        )
    return ag, EpisodeBatch.concat(parts)


def _weights(batch: EpisodeBatch, num: int = 3, seed: int = 0) -> torch.Tensor:
    return torch.randn(
        num, batch.batch_size, batch.horizon, generator=torch.Generator().manual_seed(seed)
    )


def _engine(agent, batch, weights, **kw) -> torch.Tensor:
    return torch.cat([g.clone() for g in per_episode_gradients(agent, batch, weights, **kw)], dim=1)


def _rel_err(got: torch.Tensor, ref: torch.Tensor) -> float:
    """Largest relative error over (estimator, episode) rows."""
    num = (got - ref).norm(dim=-1)
    den = ref.norm(dim=-1)
    assert bool((den > 0).all()), "a reference row is zero: the comparison would be vacuous"
    return float((num / den).max())


@pytest.fixture(scope="module")
def tabular():
    return _bank("heavenhell-3")


@pytest.fixture(scope="module")
def box():
    return _bank("cleaner", caps=(12, 1, 5))


@pytest.fixture(scope="module")
def tabular_naive(tabular):
    agent, batch = tabular
    w = _weights(batch)
    return w, naive_per_episode_gradients(agent, batch, w)


def test_banks_mix_lengths_and_include_t1(tabular, box):
    for _, batch in (tabular, box):
        lengths = batch.lengths
        assert int(lengths.min()) == 1 and int(lengths.max()) > 4
        assert len(set(lengths.tolist())) >= 3


def test_actor_params_are_the_actor_only():
    agent, _ = _bank("heavenhell-3", "asym-ac-ais", caps=(3,), n=2)
    params = actor_params(agent)
    assert all(n.startswith(("actor_encoder.", "policy.")) for n in params)
    expected = sum(p.numel() for m in (agent.actor_encoder, agent.policy) for p in m.parameters())
    assert num_params(agent) == expected == sum(p.numel() for p in params.values())
    critic_ids = {id(p) for p in agent.critic.parameters()}
    assert agent.critic.history is None  # the AIS agent's critic shares the actor's encoder
    assert not critic_ids & {id(p) for p in agent.policy.parameters()}
    flat = torch.arange(num_params(agent), dtype=torch.float32)
    named = unflatten(flat, agent)
    assert list(named) == list(params)
    assert all(named[n].shape == p.shape for n, p in params.items())
    assert torch.equal(torch.cat([v.reshape(-1) for v in named.values()]), flat)


@pytest.mark.parametrize("method", ["fused", "vmap"])
def test_per_episode_matches_naive_tabular(tabular, tabular_naive, method):
    agent, batch = tabular
    w, ref = tabular_naive
    got = _engine(agent, batch, w, chunk=5, method=method)
    assert got.shape == ref.shape == (3, batch.batch_size, num_params(agent))
    assert _rel_err(got, ref) < TOL
    # the rows really differ (the comparison is not between constants)
    assert _rel_err(ref[:, :1].expand_as(ref), ref) > 0.1


@pytest.mark.parametrize("method", ["fused", "vmap"])
def test_per_episode_matches_naive_box(box, method):
    agent, batch = box
    w = _weights(batch, num=4, seed=1)
    ref = naive_per_episode_gradients(agent, batch, w)
    assert _rel_err(_engine(agent, batch, w, chunk=4, method=method), ref) < TOL


@pytest.mark.parametrize("agent_kind", ["sym-ac-ais", "state-ac"])
def test_per_episode_matches_naive_other_agents(agent_kind):
    # sym-ac-ais: shared encoder with the reward input; state-ac: separate critic without h
    agent, batch = _bank("heavenhell-3", agent_kind, caps=(10, 1), n=4)
    w = _weights(batch, num=2, seed=2)
    ref = naive_per_episode_gradients(agent, batch, w)
    assert _rel_err(_engine(agent, batch, w, chunk=3), ref) < TOL


def test_t1_only_bank(tabular):
    agent, batch = tabular
    short = batch.select(torch.nonzero(batch.lengths == 1).squeeze(1))
    assert short.horizon == 1 and short.batch_size >= 2
    w = _weights(short, seed=3)
    assert _rel_err(_engine(agent, short, w), naive_per_episode_gradients(agent, short, w)) < TOL


def _garbage_padding(batch: EpisodeBatch, w: torch.Tensor, seed: int = 0):
    """Same real data; weights NaN/huge and actions/obs random past every episode's end."""
    gen = torch.Generator().manual_seed(seed)
    pad = ~batch.mask.bool()
    w_bad = w.clone()
    w_bad[:, pad] = (
        torch.tensor([math.nan, 1e30, -7.0])
        .repeat(int(pad.sum()) * w.shape[0] // 3 + 1)[: int(pad.sum()) * w.shape[0]]
        .view(w.shape[0], -1)
    )
    actions = batch.actions.clone()
    actions[pad] = torch.randint(batch.num_actions, (int(pad.sum()),), generator=gen)
    obs = batch.obs.clone()
    obs_pad = torch.arange(batch.horizon + 1)[None, :] > batch.lengths[:, None]
    if obs.dtype == torch.long:
        obs[obs_pad] = torch.randint(int(obs.max()) + 1, (int(obs_pad.sum()),), generator=gen)
    else:
        obs[obs_pad] = torch.rand(int(obs_pad.sum()), *obs.shape[2:], generator=gen) * 100
    rewards = batch.rewards.clone()
    rewards[pad] = 1e3
    from dataclasses import replace

    return replace(batch, actions=actions, obs=obs, rewards=rewards), w_bad


@pytest.mark.parametrize("bank", ["tabular", "box"])
def test_padding_does_not_leak(bank, request, tabular_naive):
    """Weights are masked inside every function (torch.where, so even NaN is harmless), and the
    padded actions/observations only feed masked steps."""
    agent, batch = request.getfixturevalue(bank)
    w = tabular_naive[0] if bank == "tabular" else _weights(batch)
    clean = _engine(agent, batch, w, chunk=5)
    dirty_batch, w_bad = _garbage_padding(batch, w)
    assert bool(torch.isnan(w_bad).any())
    for method in ("fused", "vmap"):
        dirty = _engine(agent, dirty_batch, w_bad, chunk=5, method=method)
        assert bool(torch.isfinite(dirty).all())
        assert _rel_err(dirty, clean) < TOL
    assert _rel_err(naive_per_episode_gradients(agent, dirty_batch, w_bad), clean) < TOL
    mg, mg_bad = mean_gradient(agent, batch, w), mean_gradient(agent, dirty_batch, w_bad)
    for a, b in zip(mg, mg_bad):
        assert _rel_err(b, a) < TOL
    # ...while a change at a REAL step does change the gradients (the test can fail)
    w_real = w.clone()
    w_real[:, 0, 0] += 1.0
    assert _rel_err(_engine(agent, batch, w_real, chunk=5)[:, :1], clean[:, :1]) > 1e-3


def test_sum_over_episodes_is_one_backward(tabular, tabular_naive):
    agent, batch = tabular
    w, _ = tabular_naive
    per_ep = _engine(agent, batch, w, chunk=7)
    mg = mean_gradient(agent, batch, w)
    B, half = batch.batch_size, batch.batch_size // 2
    assert _rel_err(mg.mean, per_ep.mean(dim=1)) < TOL
    assert _rel_err(mg.half1, per_ep[:, :half].mean(dim=1)) < TOL
    assert _rel_err(mg.half2, per_ep[:, half:].mean(dim=1)) < TOL
    assert torch.allclose(mg.mean, (half * mg.half1 + (B - half) * mg.half2) / B, atol=1e-7)
    # one autograd backward of the summed objective, straight through agent.log_probs
    params = [p for m in (agent.actor_encoder, agent.policy) for p in m.parameters()]
    for p in params:
        p.requires_grad_(True)
    logp, _ = agent.log_probs(batch)
    obj = (torch.where(batch.mask.bool(), w[1], 0.0) * logp).sum()
    flat = torch.cat([g.reshape(-1) for g in torch.autograd.grad(obj, params)])
    assert _rel_err(per_ep[1].sum(dim=0, keepdim=True), flat[None]) < TOL
    cos = mg.split_half_cosines()
    assert len(cos) == 3 and all(-1.0 <= c <= 1.0 for c in cos)


def test_chunk_size_does_not_change_results(tabular, tabular_naive):
    agent, batch = tabular
    w, _ = tabular_naive
    base = _engine(agent, batch, w, chunk=batch.batch_size)
    for chunk in (1, 4, 11, None):
        # the same up to float32 rounding (a chunk's horizon and order change the summation)
        assert _rel_err(_engine(agent, batch, w, chunk=chunk), base) < 1e-6
    reused = torch.cat(
        [g.clone() for g in per_episode_gradients(agent, batch, w, chunk=4, reuse_buffer=True)],
        dim=1,
    )
    assert _rel_err(reused, base) < 1e-6
    shapes = [tuple(g.shape) for g in per_episode_gradients(agent, batch, w, chunk=7)]
    P = num_params(agent)
    assert shapes == [(3, 7, P), (3, 7, P), (3, 4, P)]


def test_default_chunk_respects_memory():
    agent, batch = _bank("heavenhell-3", caps=(6,), n=4)
    P = num_params(agent)
    budget = 6 * 3 * P * 4  # the yielded gradients of 3 episodes, E = 6, float32
    chunk = default_chunk(agent, batch, 6, memory_bytes=budget)
    assert 1 <= chunk < 3  # the activation buffers need room too
    assert 6 * chunk * P * 4 <= budget
    assert default_chunk(agent, batch, 6, memory_bytes=1) == 1
    assert default_chunk(agent, batch, 6, memory_bytes=10**12) == batch.batch_size


def test_weight_shape_is_checked(tabular):
    agent, batch = tabular
    with pytest.raises(ValueError, match="weights must have shape"):
        per_episode_gradients(agent, batch, torch.zeros(2, batch.batch_size, 3))
    with pytest.raises(ValueError, match="unknown method"):
        per_episode_gradients(agent, batch, _weights(batch), method="magic")


# --- minibatch draws ----------------------------------------------------------------------


def _fake_chunks(E=2, N=23, P=5, chunk=4, seed=0):
    g = torch.randn(E, N, P, generator=torch.Generator().manual_seed(seed))
    return g, [g[:, i : i + chunk] for i in range(0, N, chunk)]


@pytest.mark.parametrize("reuse", [False, True])
@pytest.mark.parametrize("chunk", [1, 4, 23])
def test_minibatch_means_equal_explicit_means(chunk, reuse):
    g, chunks = _fake_chunks(chunk=chunk)
    sizes = [1, 2, 3, 5, 8, 23]
    got = {m: [] for m in sizes}
    for item in minibatch_means(chunks, sizes, reuse_buffers=reuse):
        assert item.start == sum(d.shape[1] for d in got[item.batch_size])
        # with reused buffers a draw is overwritten by the next: the consumer copies it
        got[item.batch_size].append(item.draws.clone() if reuse else item.draws)
    for m in sizes:
        k = g.shape[1] // m
        draws = torch.cat(got[m], dim=1)
        explicit = torch.stack([g[:, j * m : (j + 1) * m].mean(dim=1) for j in range(k)], dim=1)
        assert draws.shape == explicit.shape == (2, k, 5)
        assert torch.allclose(draws, explicit, atol=1e-6)


def test_minibatch_means_reuse_their_buffers():
    """With ``reuse_buffers`` the means of one M are written into the same memory chunk after
    chunk (no fresh memory per chunk); without, every chunk's are new."""
    _, chunks = _fake_chunks(N=24, chunk=4)
    for reuse in (False, True):
        ptrs = {item.draws.data_ptr() for item in minibatch_means(chunks, [2], reuse_buffers=reuse)}
        # fresh results may land on freed memory again, but not all on one block
        assert len(ptrs) == 1 if reuse else len(ptrs) > 1


def test_minibatch_estimates_feeds_sinks():
    g, chunks = _fake_chunks(E=3, N=20, P=7, chunk=3)
    names = ["mc", "hopg", "shpg"]
    g_ref = g.mean(dim=1)
    streams = {
        (name, m): StreamingEstimates(g_ref[e], m) for e, name in enumerate(names) for m in (1, 4)
    }
    seen = []
    sinks = {**streams, ("shpg", 3): lambda draws: seen.append(draws.clone())}
    res = minibatch_estimates(chunks, [1, 3, 4, 6], sinks, estimators=names)
    assert res.num_episodes == 20
    assert res.num_draws == {1: 20, 3: 6, 4: 5, 6: 3} and res.dropped == {1: 0, 3: 2, 4: 0, 6: 2}
    for e, name in enumerate(names):
        for m in (1, 4):
            s = streams[(name, m)]
            explicit = g[e].view(20 // m, m, 7).mean(dim=1)
            assert s.n_draws == 20 // m
            assert torch.allclose(s.mean, explicit.double().mean(dim=0), atol=1e-6)
            assert s.sq_norms == pytest.approx(explicit.double().square().sum(1).numpy(), rel=1e-5)
    explicit3 = g[2, :18].view(6, 3, 7).mean(dim=1)
    assert torch.allclose(torch.cat(seen), explicit3, atol=1e-6)


def test_minibatch_estimates_rejects_bad_keys():
    _, chunks = _fake_chunks()
    with pytest.raises(ValueError, match="not in batch_sizes"):
        minibatch_estimates(chunks, [1, 2], {(0, 4): lambda d: None})
    with pytest.raises(ValueError, match="unknown estimator"):
        minibatch_estimates(chunks, [1], {("x", 1): lambda d: None}, estimators=["a", "b"])
    with pytest.raises(ValueError, match="unknown estimator"):
        minibatch_estimates(chunks, [1], {(5, 1): lambda d: None})


def test_engine_into_streaming_estimates(tabular, tabular_naive):
    """End to end: engine chunks -> minibatch draws -> StreamingEstimates, with buffer reuse."""
    agent, batch = tabular
    w, ref = tabular_naive
    g_ref = ref.mean(dim=1)
    streams = {(e, m): StreamingEstimates(g_ref[e], m) for e in range(3) for m in (1, 2, 5)}
    chunks = per_episode_gradients(agent, batch, w, chunk=4, reuse_buffer=True)
    minibatch_estimates(chunks, [1, 2, 5], streams)
    for (e, m), s in streams.items():
        k = batch.batch_size // m
        explicit = ref[e, : k * m].view(k, m, -1).mean(dim=1).double()
        assert s.n_draws == k
        assert _rel_err(s.mean[None], explicit.mean(dim=0)[None]) < TOL
        assert s.sq_norms == pytest.approx(explicit.square().sum(1).numpy(), rel=1e-4)


def test_streamed_chunks_do_not_fragment_the_heap():
    """100 chunks of 24 MB streamed into a sink: with large blocks mapped the process stays
    within tens of MB of where it started; glibc's default grew it by about 1.8 GB."""
    from gradvar.measure.gradients import large_blocks_mapped
    from gradvar.measure.stats import StreamingEstimates

    def rss() -> float:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * 4096 / 1e9

    with large_blocks_mapped() as mapped:
        if not mapped:
            pytest.skip("not glibc: no mallopt")
        p = 1_000_000
        sink = StreamingEstimates(torch.randn(p, dtype=torch.float64), 1)
        start = rss()
        for _ in range(100):
            chunk = torch.randn(3, 2, p)  # (E, b, P): the sink gets a view of one row
            sink.add(chunk[0])
        assert rss() - start < 0.3, f"grew by {rss() - start:.2f} GB"


_FAULTS_SCRIPT = """
import resource, torch
from gradvar.measure.gradients import large_blocks_mapped

def faults_per_alloc():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(50):
        torch.ones(1 << 19)  # 2 MiB, written in full, freed at once
    return (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 50

with large_blocks_mapped() as mapped:
    inside = faults_per_alloc()
faults_per_alloc()  # the first allocations after the block grow the heap
print(mapped, inside, faults_per_alloc())
"""


def test_large_blocks_are_mapped_only_inside_the_block():
    """Megabyte temporaries allocated and freed in a loop (the oracle's and the critic fits'
    pattern) page-fault on every allocation while large blocks are mapped, and reuse the heap
    once the block is left: both thresholds are set back, not left at 1 MiB and glibc's
    128 KiB trim threshold. A fresh process, where glibc's adaptive thresholds have not
    moved yet."""
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-c", _FAULTS_SCRIPT], capture_output=True, text=True, check=True
    ).stdout.split()
    if out[0] != "True":
        pytest.skip("not glibc: no mallopt")
    inside, outside = float(out[1]), float(out[2])
    assert inside > 100  # 512 pages of 4 KiB, faulted in every time
    assert outside < 10
