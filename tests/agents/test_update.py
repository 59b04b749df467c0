"""The fast update (hand-written GRU backward, fused Adam, matmul returns, heads on the real
positions only) equals the plain one."""

import copy

import pytest
import torch

import agents
import agents.a2c as a2c
import agents.ais
import agents.critics
import agents.networks as networks
import agents.returns as returns
from agents.config import resolve
from agents.rollout import EpisodeBatch, sample_episodes


def looped_lambda_returns(rewards, next_vals, lengths, gamma, lam):
    """The recursion G_t = r_t + gamma [(1 - lam) V_{t+1} + lam G_{t+1}], step by step."""
    B, T = rewards.shape
    out = torch.zeros_like(rewards)
    g = torch.zeros(B, dtype=rewards.dtype)
    for t in range(T - 1, -1, -1):
        g_next = torch.where(lengths - 1 == t, next_vals[:, t], g)
        g = rewards[:, t] + gamma * ((1.0 - lam) * next_vals[:, t] + lam * g_next)
        g = torch.where(t < lengths, g, torch.zeros_like(g))
        out[:, t] = g
    return out


def tiny(env_name: str, agent_name: str, num_batches: int, **changes):
    """(cfg, agent, batches): a small agent (torch seed 0) and batches its policy sampled."""
    base = dict(
        episodes_per_update=2,
        hidden_size=16,
        embed_size=8,
        head_sizes=(32,),
        ais_hidden=16,
        max_episode_steps=20,
    )
    cfg = resolve(env_name, agent_name, {**base, **changes})
    torch.manual_seed(0)
    agent = agents.build_agent(cfg)
    n = cfg.episodes_per_update
    env = agents.make_env(cfg, n, seed=0)
    gen = torch.Generator().manual_seed(0)
    batches = [
        sample_episodes(env, agent.policy_step, agent.initial_hidden(n), gen)
        for _ in range(num_batches)
    ]
    return cfg, agent, batches


def every_position(fn, parts, where):
    """``networks.on_positions`` as before it: the heads on every position, padding too."""
    return fn(parts)


def concatenated(net, parts, constant):
    """``networks.apply_to_parts`` as the plain concatenation."""
    return net(torch.cat(parts, dim=-1))


@pytest.mark.parametrize(
    "env_name,agent_name",
    [("heavenhell-3", "asym-ac"), ("heavenhell-3", "asym-ac-ais"), ("cleaner", "asym-ac-ais")],
)
def test_fast_update_equals_autograd_update(monkeypatch, env_name, agent_name):
    cfg, agent, batches = tiny(
        env_name,
        agent_name,
        8,
        episodes_per_update=3,
        max_episode_steps=30,
        q_estimator="td-lambda",
        shadow_critic=True,
    )
    if env_name == "cleaner":  # its episodes all run to the cap: pad them with shorter ones
        shorter = tiny(env_name, agent_name, 8, episodes_per_update=2, max_episode_steps=17)[2]
        batches = [EpisodeBatch.concat([b, c]) for b, c in zip(batches, shorter)]
    assert any(b.padded for b in batches)

    def train(a):
        learner = a2c.Learner.build(a, cfg)
        for batch in batches:
            a2c.update(learner, batch, cfg, 0.1)
        return a.state_dict()

    start = copy.deepcopy(agent.state_dict())
    fast = train(copy.deepcopy(agent))
    adam = torch.optim.Adam
    monkeypatch.setattr(networks.GRU, "forward", lambda self, x: self.rnn(x)[0])
    monkeypatch.setattr(returns, "lambda_returns", looped_lambda_returns)
    for module in (agents.agent, agents.critics, agents.ais):
        monkeypatch.setattr(module, "on_positions", every_position, raising=False)
        monkeypatch.setattr(module, "apply_to_parts", concatenated, raising=False)
    monkeypatch.setattr(
        torch.optim, "Adam", lambda params, fused=None, **kw: adam(params, foreach=False, **kw)
    )
    plain = train(copy.deepcopy(agent))
    for name in fast:
        moved = (plain[name] - start[name]).abs().max()
        assert torch.allclose(fast[name], plain[name], atol=1e-5), name
        if "weight" in name and "target" not in name and "embedding" not in name:
            assert moved > 1e-4, name  # the comparison is not between untouched weights


def test_max_grad_norm_clips_every_step_and_logs_the_norm_before():
    cfg, agent, (batch,) = tiny("cleaner", "asym-ac-ais", 1, max_grad_norm=1e-3)
    learner = a2c.Learner.build(agent, cfg)
    steps = []  # (optimiser, gradient norm it stepped with)
    for name, opt in learner.optimisers().items():

        def record(opt, args, kwargs, name=name):
            grads = [p.grad for g in opt.param_groups for p in g["params"] if p.grad is not None]
            steps.append((name, float(torch.stack([g.norm() for g in grads]).norm())))

        opt.register_step_pre_hook(record)
    metrics = a2c.update(learner, batch, cfg, 0.1)
    assert [n for n, _ in steps] == ["ais", "critic", "actor"]
    for name, norm in steps:
        assert norm == pytest.approx(1e-3, rel=1e-4), name
        assert metrics[f"{name}_grad_norm"] > 1e-2, name  # the logged norm is the unclipped one
    with pytest.raises(agents.ConfigError, match="max_grad_norm must be > 0 or null"):
        resolve("cleaner", "asym-ac", dict(max_grad_norm=0.0)).validate()


def tiny_ais(env: str):
    cfg, agent, batches = tiny(env, "asym-ac-ais", 3)
    return cfg, agent, a2c.Learner.build(agent, cfg), batches


def test_the_ais_step_moves_a_learned_state_embedding():
    # only the AIS step has a learning rate: whatever moves phi_s is the AIS loss (through the
    # predictor's input, the target being detached by default), as in the reference
    cfg, agent, learner, batches = tiny_ais("heavenhell-3")
    for opt in (learner.actor_opt, learner.critic_opt):
        for group in opt.param_groups:
            group["lr"] = 0.0
    phi_s = copy.deepcopy(agent.critic.state_encoder.state_dict())
    a2c.update(learner, batches[0], cfg, 0.1)
    moved = agent.critic.state_encoder.state_dict()
    assert any(not torch.equal(phi_s[k], moved[k]) for k in phi_s)


def test_a_shared_encoder_target_reads_the_encoder_of_the_last_sync():
    cfg, agent, learner, batches = tiny_ais("car-flag")
    learner.sync_targets()
    synced = copy.deepcopy(agent.actor_encoder.state_dict())
    seen = []  # the features the target critic is given
    learner.target.register_forward_pre_hook(lambda m, args: seen.append(args[1].clone()))
    for batch in batches:  # no sync in between: the online encoder moves, the target's does not
        a2c.update(learner, batch, cfg, 0.1)
    online = agent.actor_encoder.state_dict()
    assert any(not torch.equal(synced[k], online[k]) for k in synced)
    frozen = copy.deepcopy(agent.actor_encoder)
    frozen.load_state_dict(synced)
    with torch.no_grad():
        expected = frozen(batches[-1].prev_actions, batches[-1].obs, batches[-1].prev_rewards)
    torch.testing.assert_close(seen[-1], expected)
    learner.sync_targets()
    assert all(torch.equal(learner.target_encoder.state_dict()[k], online[k]) for k in online)
