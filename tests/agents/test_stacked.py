"""Seed-stacked agents (agents.stacked) against the single-seed agents they stack."""

import pytest
import torch

from agents import stacked
from agents.a2c import Learner, update, update_seeds
from agents.config import resolve
from agents.rollout import as_tensor, sample_episodes
from agents.train import build_agent, make_env

# (env, agent, episodes per seed, config changes): every critic kind, AIS with a learned and a
# fixed phi_s, embedded and Box observations, the td-lambda targets
CASES = [
    ("heavenhell-3", "asym-ac", 1, {}),
    ("heavenhell-3", "asym-ac-ais", 2, {"q_estimator": "td-lambda"}),
    ("heavenhell-3", "sym-ac-ais", 2, {"advantage_after_critic_step": True}),
    ("cleaner", "asym-ac-ais", 1, {}),
    ("car-flag", "sym-ac", 2, {"q_estimator": "td-n"}),
    ("car-flag", "state-ac", 1, {}),
]


def _seed_agents(cfg, k):
    agents = []
    for seed in range(k):
        torch.manual_seed(seed)
        agents.append(build_agent(cfg))
    return agents


@pytest.mark.parametrize("env_name,agent_name,E,changes", CASES)
def test_stacked_update_equals_each_seeds_update(env_name, agent_name, E, changes):
    """Metrics to 1e-4 relative and every gradient to 1e-4 of its scale, with the shadow
    critic and clipping on, on a padded batch."""
    cfg = resolve(
        env_name,
        agent_name,
        {"shadow_critic": True, "max_grad_norm": 0.5, "episodes_per_update": E, **changes},
    )
    K = 3
    agents = _seed_agents(cfg, K)
    big = stacked.stack_agents(agents)
    env = make_env(cfg, K * E, seed=1)
    batch = sample_episodes(
        env,
        stacked.stacked_policy_step(big),
        big.initial_hidden(K * E),
        torch.Generator().manual_seed(0),
    )
    assert batch.padded or env_name == "cleaner"
    batch.seeds = K
    weights = torch.tensor([0.1, 0.2, 0.3])
    got = update_seeds(Learner.build(big, cfg), batch, cfg, weights)
    grads = {n: p.grad for n, p in big.named_parameters()}
    batch.seeds = 1
    for k, agent in enumerate(agents):
        own = batch.select(slice(k * E, (k + 1) * E))
        want = update(Learner.build(agent, cfg), own, cfg, float(weights[k]))
        assert list(got[k]) == list(want)
        for key, value in want.items():
            assert got[k][key] == pytest.approx(value, rel=1e-4, abs=1e-6, nan_ok=True), key
        for name, p in agent.named_parameters():
            if p.grad is None:
                assert grads[name] is None, name
                continue
            scale = p.grad.abs().max().item() + 1e-12
            assert (grads[name][k] - p.grad).abs().max().item() <= 1e-4 * scale, name
        state = stacked.seed_state(big.state_dict(), k)
        for name, value in agent.state_dict().items():
            torch.testing.assert_close(state[name], value, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("env_name,agent_name,E,changes", CASES[:5])
def test_stacked_policy_step_equals_each_seeds_step(env_name, agent_name, E, changes):
    cfg = resolve(env_name, agent_name, changes)
    K = 3
    agents = _seed_agents(cfg, K)
    step = stacked.stacked_policy_step(stacked.stack_agents(agents))
    env = make_env(cfg, K * E, seed=2)
    obs = as_tensor(env.reset()[0])
    g = torch.Generator().manual_seed(3)
    prev_a = torch.randint(0, env.single_action_space.n + 1, (K * E,), generator=g)
    prev_r = torch.randn(K * E, generator=g)
    h = torch.randn(K * E, cfg.hidden_size, generator=g)
    logits, h_next = step(prev_a, obs, prev_r, h)
    for k, agent in enumerate(agents):
        rows = slice(k * E, (k + 1) * E)
        want_logits, want_h = agent.frozen_policy_step()(
            prev_a[rows], obs[rows], prev_r[rows], h[rows]
        )
        torch.testing.assert_close(logits[rows], want_logits, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(h_next[rows], want_h, rtol=1e-5, atol=1e-5)


def test_optimiser_states_slice_and_stack_back():
    """A seed's optimiser state sliced out of a stack loads into its own agent's optimiser and
    stacks back to the same state."""
    cfg = resolve("heavenhell-3", "asym-ac-ais", {"episodes_per_update": 1})
    K = 2
    big = stacked.stack_agents(_seed_agents(cfg, K))
    learner = Learner.build(big, cfg)
    batch = sample_episodes(
        make_env(cfg, K, seed=1),
        stacked.stacked_policy_step(big),
        big.initial_hidden(K),
        torch.Generator().manual_seed(0),
    )
    batch.seeds = K
    update_seeds(learner, batch, cfg, 0.1)
    for name, opt in learner.optimisers().items():
        parts = [stacked.seed_optimiser_state(opt, k) for k in range(K)]
        single = Learner.build(build_agent(cfg), cfg).optimisers()[name]
        single.load_state_dict(parts[1])
        again = Learner.build(stacked.stack_agents(_seed_agents(cfg, K)), cfg).optimisers()[name]
        stacked.load_seed_optimiser_states(again, parts)
        for idx, entry in opt.state_dict()["state"].items():
            for key, value in entry.items():
                torch.testing.assert_close(again.state_dict()["state"][idx][key], value)
