"""Seed-stacked agents (agents.stacked) against the single-seed agents they stack."""

from dataclasses import replace

import pytest
import torch

from agents import stacked
from agents.a2c import Learner, update, update_seeds
from agents.config import resolve
from agents.rollout import sample_episodes
from agents.train import build_agent, make_env

CASES = [("heavenhell-3", "asym-ac", 1), ("heavenhell-3", "asym-ac-ais", 2),
         ("cleaner", "asym-ac-ais", 1), ("car-flag", "sym-ac", 2)]


def _seeds(cfg, k):
    agents = []
    for seed in range(k):
        torch.manual_seed(seed)
        agents.append(build_agent(cfg))
    return agents


@pytest.mark.parametrize("env_name,agent_name,E", CASES)
def test_stacked_update_equals_each_seeds_update(env_name, agent_name, E):
    cfg = resolve(env_name, agent_name, {"shadow_critic": True, "max_grad_norm": 0.5,
                                         "episodes_per_update": E})
    K = 3
    agents = _seeds(cfg, K)
    big = stacked.stack_agents(agents)
    env = make_env(cfg, K * E, seed=1)
    batch = sample_episodes(env, stacked.stacked_policy_step(big), big.initial_hidden(K * E),
                            torch.Generator().manual_seed(0))
    assert batch.padded or env_name == "cleaner"
    weights = torch.tensor([0.1, 0.2, 0.3])
    got = update_seeds(Learner.build(big, cfg), replace(batch, seeds=K), cfg, weights)
    grads = {n: p.grad for n, p in big.named_parameters()}
    for k, agent in enumerate(agents):
        want = update(Learner.build(agent, cfg), batch.select(slice(k * E, (k + 1) * E)), cfg,
                      float(weights[k]))
        assert got[k].keys() == want.keys()
        for key, value in want.items():
            assert got[k][key] == pytest.approx(value, rel=1e-4, abs=1e-6), key
        for name, p in agent.named_parameters():
            if p.grad is None:
                assert grads[name] is None, name
                continue
            scale = p.grad.abs().max().item() + 1e-12
            assert (grads[name][k] - p.grad).abs().max().item() <= 1e-4 * scale, name
        state = stacked.seed_state(big.state_dict(), k)
        for name, value in agent.state_dict().items():
            torch.testing.assert_close(state[name], value, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("env_name,agent_name,E", CASES)
def test_stacked_policy_step_equals_each_seeds_step(env_name, agent_name, E):
    cfg = resolve(env_name, agent_name, {})
    K = 3
    agents = _seeds(cfg, K)
    step = stacked.stacked_policy_step(stacked.stack_agents(agents))
    env = make_env(cfg, K * E, seed=2)
    obs, _ = env.reset()
    from agents.rollout import as_tensor
    obs = as_tensor(obs)
    g = torch.Generator().manual_seed(3)
    prev_a = torch.randint(0, env.single_action_space.n + 1, (K * E,), generator=g)
    prev_r = torch.randn(K * E, generator=g)
    h = torch.randn(K * E, cfg.hidden_size, generator=g)
    logits, h_next = step(prev_a, obs, prev_r, h)
    for k, agent in enumerate(agents):
        rows = slice(k * E, (k + 1) * E)
        want_logits, want_h = agent.frozen_policy_step()(prev_a[rows], obs[rows], prev_r[rows],
                                                         h[rows])
        torch.testing.assert_close(logits[rows], want_logits, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(h_next[rows], want_h, rtol=1e-5, atol=1e-5)
