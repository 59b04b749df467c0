"""Sampling: the frozen policy step equals the module one, and actions follow softmax(logits)."""

import numpy as np
import pytest
import torch
from scipy import stats

import agents
from agents.config import resolve
from agents.rollout import as_tensor, sample_episodes

FAMILIES = [
    ("heavenhell-3", "asym-ac"),
    ("heavenhell-3", "sym-ac-ais"),
    ("cleaner", "asym-ac"),
    ("car-flag", "asym-ac-ais"),
]


@pytest.mark.parametrize("env_name,agent_name", FAMILIES)
def test_frozen_policy_step_equals_policy_step(env_name, agent_name):
    """Tabular and Box encoders, with and without the reward input (AIS), "nothing yet" included."""
    cfg = resolve(env_name, agent_name, dict(hidden_size=32, embed_size=8, head_sizes=(64, 16)))
    torch.manual_seed(0)
    agent = agents.build_agent(cfg)
    env = agents.make_env(cfg, 6, seed=0)
    obs = as_tensor(env.reset()[0])
    prev_a = torch.tensor([0, 1, 2, 0, 1, agent.num_actions])
    prev_r = torch.randn(6)
    h = torch.randn(6, 32)
    frozen = agent.frozen_policy_step()
    with torch.no_grad():
        want = agent.policy_step(prev_a, obs, prev_r, h)
    got = frozen(prev_a, obs, prev_r, h)
    for a, b in zip(got, want):
        assert torch.allclose(a, b, atol=1e-5)
    # a snapshot: later weight changes do not reach it
    with torch.no_grad():
        for p in agent.parameters():
            p.add_(1.0)
    for a, b in zip(frozen(prev_a, obs, prev_r, h), got):
        assert torch.equal(a, b)


def test_sampled_actions_follow_the_softmax():
    """First actions of 40,000 episodes under fixed logits: a chi-square test against softmax."""
    cfg = resolve("heavenhell-3", "asym-ac", {})
    env = agents.make_env(cfg, 40_000, seed=1)
    logits = torch.tensor([0.5, -1.0, 1.5, 0.0])[: env.single_action_space.n]

    def fixed(prev_a, obs, prev_r, h):
        return logits.expand(len(prev_a), -1), h

    batch = sample_episodes(env, fixed, torch.zeros(40_000, 1), torch.Generator().manual_seed(2))
    counts = np.bincount(batch.actions[:, 0].numpy(), minlength=len(logits))
    expected = torch.softmax(logits.double(), -1).numpy() * counts.sum()
    assert stats.chisquare(counts, expected).pvalue > 1e-4
    greedy = sample_episodes(env, fixed, torch.zeros(40_000, 1), torch.Generator(), greedy=True)
    assert torch.all(greedy.actions[:, 0] == logits.argmax())
