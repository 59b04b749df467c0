"""The update's losses against a step-by-step computation from the networks' outputs.

The fast-vs-plain update test swaps only the primitives, so a wrong discount, sign, mean or
target would pass it; these tests assemble the losses by hand, per episode and step, in float64.
"""

import copy

import pytest
import torch

import agents
import agents.a2c as a2c
from agents.config import resolve
from agents.rollout import EpisodeBatch, sample_episodes


def _batch(cfg, agent, seed=0) -> EpisodeBatch:
    env = agents.make_env(cfg, cfg.episodes_per_update, seed=seed)
    gen = torch.Generator().manual_seed(seed)
    return sample_episodes(
        env, agent.policy_step, agent.initial_hidden(cfg.episodes_per_update), gen
    )


def _tiny(agent_name, **changes):
    base = dict(
        episodes_per_update=12,
        hidden_size=16,
        embed_size=8,
        head_sizes=(32,),
        ais_hidden=16,
        max_episode_steps=40,
        q_estimator="td0",
        gamma=0.9,
    )
    cfg = resolve("heavenhell-3", agent_name, {**base, **changes})
    torch.manual_seed(0)
    return cfg, agents.build_agent(cfg)


@pytest.mark.parametrize("bootstrap", [True, False])
def test_critic_and_actor_losses_by_hand(bootstrap):
    cfg, agent = _tiny("asym-ac", bootstrap_truncation=bootstrap)
    learner = a2c.Learner.build(agent, cfg)
    # the online critic moves away from the target, so targets and advantages differ
    with torch.no_grad():
        for p in agent.critic.parameters():
            p.add_(0.3 * torch.randn_like(p))
    batch = _batch(cfg, agent)
    assert batch.terminated.any() and batch.truncated.any() and batch.padded
    with torch.no_grad():
        v = agent.values(batch).double()
        v_tgt = learner.target(batch).double()
        logp, ent = (x.double() for x in agent.log_probs(batch))
    w, g = 0.25, cfg.gamma
    critic_terms, actor_terms = [], []
    for b in range(batch.batch_size):
        T = int(batch.lengths[b])
        cut = bool(batch.truncated[b]) and bootstrap
        crit = act = 0.0
        for t in range(T):
            r = float(batch.rewards[b, t])
            last = t == T - 1
            nxt_tgt = 0.0 if last and not cut else float(v_tgt[b, t + 1])
            nxt = 0.0 if last and not cut else float(v[b, t + 1])
            crit += (float(v[b, t]) - (r + g * nxt_tgt)) ** 2
            adv = r + g * nxt - float(v[b, t])
            act += g**t * adv * -float(logp[b, t]) - w * float(ent[b, t])
        critic_terms.append(crit)
        actor_terms.append(act)
    metrics = a2c.update(learner, batch, cfg, w)
    assert metrics["critic_loss"] == pytest.approx(sum(critic_terms) / len(critic_terms), rel=1e-5)
    assert metrics["actor_loss"] == pytest.approx(sum(actor_terms) / len(actor_terms), rel=1e-5)


def test_advantage_after_the_critic_step_reads_the_stepped_critic():
    results = {}
    for after in (False, True):
        cfg, agent = _tiny("asym-ac", advantage_after_critic_step=after, critic_lr=0.05)
        learner = a2c.Learner.build(agent, cfg)
        batch = _batch(cfg, agent)
        stepped = copy.deepcopy(agent)
        results[after] = a2c.update(learner, batch, cfg, 0.0)["advantage_mean"]
        with torch.no_grad():
            v = (agent if after else stepped).values(batch)
            adv = a2c.advantages(batch, v, cfg)
        assert results[after] == pytest.approx(float(adv.sum() / batch.mask.sum()), rel=1e-5)
    assert results[False] != pytest.approx(results[True], rel=1e-3)


def test_detached_ais_targets_change_the_gradient_not_the_loss():
    grads, totals = {}, {}
    for detach in (True, False):
        cfg, agent = _tiny("asym-ac-ais", detach_ais_targets=detach)
        batch = _batch(cfg, agent)
        z = agent.features(batch)
        phi_s = agent.critic.state_encoder(batch.states)
        losses = agent.ais.losses(
            z, agent.actor_encoder.phi_a(batch.actions), phi_s, batch.rewards, batch.lengths, detach
        )
        losses["total"].sum().backward()
        totals[detach] = float(losses["total"].sum().detach())
        grads[detach] = agent.critic.state_encoder.weight.grad.clone()
    assert totals[True] == pytest.approx(totals[False], rel=1e-6)
    # detached, phi_s gets its gradient through the predictor's input only
    assert not torch.allclose(grads[True], grads[False], rtol=1e-3, atol=1e-6)


def test_explained_variance_against_its_closed_form():
    """1 - Var(y - V) / Var(y) over real steps only: padding never counts."""
    import math
    from types import SimpleNamespace

    from agents.a2c import explained_variance

    mask = torch.tensor([[1.0, 1.0, 1.0], [1.0, 0.0, 0.0]])
    batch = SimpleNamespace(mask=mask, horizon=3)
    y = torch.tensor([[1.0, 2.0, 4.0], [3.0, 99.0, -99.0]])
    v = torch.tensor([[1.5, 2.0, 3.0, 0.0], [2.0, 7.0, 7.0, 0.0]])  # (B, T+1)
    real_y, real_v = [1.0, 2.0, 4.0, 3.0], [1.5, 2.0, 3.0, 2.0]
    resid = [a - b for a, b in zip(real_y, real_v)]

    def var(x):
        m = sum(x) / len(x)
        return sum((a - m) ** 2 for a in x) / len(x)

    assert explained_variance(v, y, batch) == pytest.approx(1 - var(resid) / var(real_y))
    assert explained_variance(torch.cat([y, y[:, :1]], 1), y, batch) == pytest.approx(1.0)
    assert math.isnan(explained_variance(v, torch.ones_like(y), batch))
