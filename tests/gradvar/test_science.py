"""The science pinned against exact answers on small problems (measurement.md, last section)."""

from pathlib import Path

import numpy as np
import pytest
import torch

import envs
from agents import LoadedAgent, build_agent
from agents.config import resolve
from gradvar.measure.estimators import WeightInputs, weights
from gradvar.measure.gradients import actor_params, minibatch_estimates, per_episode_gradients
from gradvar.measure.oracle import oracle_values
from gradvar.measure.stats import StreamingEstimates

H = 3  # episode cap of the enumerated problems
GAMMA = 0.9

NOISY = """
# a two-cell chain seen through a noisy sensor: moving costs now and pays later
discount: 0.9
values: reward
states: ca cb
actions: stay move
observations: oa ob
start: uniform
T: stay identity
T: move : ca : cb 1.0
T: move : cb reset
O: * : ca : oa 0.8
O: * : ca : ob 0.2
O: * : cb : oa 0.3
O: * : cb : ob 0.7
R: stay : ca : * : * 0.1
R: move : ca : * : * -0.5
R: move : cb : * : * 2
"""

REVEALING = """
# an MDP written as a POMDP: every observation names the state
discount: 0.9
values: reward
states: a b
actions: stay move
observations: oa ob
start: a
T: stay identity
T: move : a : b 1.0
T: move : b reset
O: * : a : oa 1.0
O: * : b : ob 1.0
R: stay : a : * : * 0.5
R: move : b : * : * 2
R: move : a : * : * -0.2
"""


def frozen(tmp_path: Path, text: str, name: str, seed: int = 0) -> LoadedAgent:
    path = tmp_path / f"{name}.pomdp"
    path.write_text(text)
    cfg = resolve(
        str(path),
        "asym-ac",
        dict(
            hidden_size=8,
            embed_size=4,
            head_sizes=(16,),
            max_episode_steps=H,
            gamma=GAMMA,
            seed=seed,
        ),
    )
    torch.manual_seed(seed)
    agent = build_agent(cfg)
    agent.eval()
    for p in agent.parameters():
        p.requires_grad_(False)
    return LoadedAgent(agent, cfg, 0, path)


def exact_gradient(loaded: LoadedAgent) -> torch.Tensor:
    """grad J by enumerating every history up to the cap with the Bayes-filter joint."""
    model = envs.load_pomdp(loaded.config.env)
    agent = loaded.agent
    names = list(actor_params(agent))  # the engine's flat layout
    params = dict(agent.named_parameters())
    params = {n: params[n] for n in names}
    S, A, O = model.num_states, model.num_actions, model.num_observations
    for p in params.values():
        p.requires_grad_(True)
    r_bar = np.zeros((S, A))  # E[r | s, a]
    for s in range(S):
        for a in range(A):
            for s2, pt in enumerate(model.transition(s, a)):
                for o, po in enumerate(model.observation(a, s2)):
                    r_bar[s, a] += pt * po * model.reward(s, a, s2, o)
    J = torch.zeros(())
    # a node: (previous actions, observations so far, alpha_t(s) = P(s_t, o_1..t | a), pi product)
    nodes = [([A], [O], model.start.copy(), torch.ones(()))]
    for t in range(H):
        children = []
        for prev_a, obs, alpha, pi_prod in nodes:
            x = agent.actor_encoder(
                torch.tensor([prev_a]), torch.tensor([obs]), torch.zeros(1, len(obs))
            )
            pi = torch.softmax(agent.policy(x[0, -1]), -1)
            for a in range(A):
                J = J + GAMMA**t * pi_prod * pi[a] * float(alpha @ r_bar[:, a])
                alive = alpha * np.array([0.0 if model.terminal(s, a) else 1.0 for s in range(S)])
                pred = np.array(
                    [
                        sum(alive[s] * model.transition(s, a)[s2] for s in range(S))
                        for s2 in range(S)
                    ]
                )
                for o in range(O):
                    nxt = pred * np.array([model.observation(a, s2)[o] for s2 in range(S)])
                    if nxt.sum() > 0:
                        children.append((prev_a + [a], obs + [o], nxt, pi_prod * pi[a]))
        nodes = children
    grads = torch.autograd.grad(J, list(params.values()))
    for p in params.values():
        p.requires_grad_(False)
    return torch.cat([g.reshape(-1) for g in grads]).double()


def stream(loaded, bank, names, inputs, sizes=(1,), g_ref=None, form="q"):
    w = weights(names, inputs, form)
    g_ref = (
        torch.ones(sum(p.numel() for p in actor_params(loaded.agent).values()))
        if g_ref is None
        else g_ref
    )
    sinks = {(e, m): StreamingEstimates(g_ref, m) for e in names for m in sizes}
    minibatch_estimates(
        per_episode_gradients(loaded.agent, bank, w), list(sizes), sinks, estimators=names
    )
    return sinks


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    loaded = frozen(tmp_path_factory.mktemp("noisy"), NOISY, "noisy")
    bank = loaded.sample(6000, seed=1, belief=True)
    oracle = oracle_values(loaded, bank, num_rollouts=8, seed=2)
    return loaded, bank, oracle


def projections(loaded, bank, names, w, direction):
    """Per-episode <g_i, d> for a unit direction d, for each weighting."""
    sinks = {(e, 1): StreamingEstimates(direction, 1) for e in names}
    minibatch_estimates(per_episode_gradients(loaded.agent, bank, w), [1], sinks, estimators=names)
    return {e: s.cos_ref_values * np.sqrt(s.sq_norms) for (e, _), s in sinks.items()}


def z_scores(loaded, bank, names, w, g, seed=0):
    """z of the bank mean against the exact gradient, along g and two random directions."""
    gen = torch.Generator().manual_seed(seed)
    dirs = [g / g.norm()] + [torch.randn(g.shape, generator=gen, dtype=g.dtype) for _ in range(2)]
    out = {e: [] for e in names}
    for d in dirs:
        d = d / d.norm()
        proj = projections(loaded, bank, names, w, d)
        for e in names:
            p = proj[e]
            out[e].append((p.mean() - float(g @ d)) / (p.std(ddof=1) / np.sqrt(len(p))))
    return out


def test_unbiased_estimators_match_the_enumerated_gradient(noisy):
    loaded, bank, oracle = noisy
    g = exact_gradient(loaded)
    assert g.norm() > 0
    inputs = WeightInputs(bank, GAMMA, {}, oracle)
    names = ("mc", "hopg-oracle", "shpg-oracle")
    for e, z in z_scores(loaded, bank, names, weights(names, inputs), g).items():
        assert max(abs(v) for v in z) < 4, (e, z)
    # the reference gradient (the bank mean) points along the exact one
    sinks = stream(loaded, bank, ("hopg-oracle",), inputs, g_ref=g)
    cos = float(sinks[("hopg-oracle", 1)].mean @ g) / (
        float(sinks[("hopg-oracle", 1)].mean.norm()) * float(g.norm())
    )
    assert cos > 0.5
    # and the test can fail: the myopic weight psi_t = r_t (no future rewards) is biased
    w_bad = (GAMMA ** torch.arange(bank.horizon) * bank.rewards * bank.mask)[None]
    z_bad = z_scores(loaded, bank, ("mc",), w_bad, g)["mc"]
    assert max(abs(v) for v in z_bad) > 4, z_bad


def test_revealing_observations_make_oracle_hopg_equal_shpg(tmp_path):
    loaded = frozen(tmp_path, REVEALING, "mdp")
    bank = loaded.sample(200, seed=3, belief=True)
    real = bank.mask.bool()
    assert torch.all(bank.beliefs[:, :-1].max(-1).values[real] == 1.0)  # point masses
    oracle = oracle_values(loaded, bank, num_rollouts=4, seed=4)
    inputs = WeightInputs(bank, GAMMA, {}, oracle)
    for form in ("q", "advantage"):
        w = weights(("hopg-oracle", "shpg-oracle"), inputs, form)
        grads = torch.cat(list(per_episode_gradients(loaded.agent, bank, w)), dim=1)
        assert torch.equal(grads[0], grads[1])
        assert grads[0].abs().sum() > 0


@pytest.mark.parametrize("form", ["q", "advantage"])
def test_oracle_variance_gap_equals_the_state_sampling_term(noisy, form):
    """Per transition, Var[shpg-oracle] - Var[hopg-oracle] = E[|score|^2 Var_{s|h} psi~]
    (psi~ = Qtilde, or Qtilde - Vtilde in the advantage form)."""
    loaded, bank, oracle = noisy
    inputs = WeightInputs(bank, GAMMA, {}, oracle)
    names = ("hopg-oracle", "shpg-oracle", "state-sampling")
    w = weights(names, inputs, form)
    # transitions as units: one transition's weight per pseudo-episode
    ep = np.repeat(np.arange(bank.batch_size), bank.lengths.numpy())
    t = np.concatenate([np.arange(n) for n in bank.lengths.numpy()])
    sub = bank.select(torch.from_numpy(ep))
    one = torch.zeros(len(names), len(ep), sub.horizon)
    one[:, torch.arange(len(ep)), torch.from_numpy(t)] = w[
        :, torch.from_numpy(ep), torch.from_numpy(t)
    ]
    g_ref = torch.ones(sum(p.numel() for p in actor_params(loaded.agent).values()))
    sinks = {(e, 1): StreamingEstimates(g_ref, 1) for e in names}
    minibatch_estimates(per_episode_gradients(loaded.agent, sub, one), [1], sinks, estimators=names)
    var_h, var_s = sinks[("hopg-oracle", 1)].trace_cov, sinks[("shpg-oracle", 1)].trace_cov
    term = sinks[("state-sampling", 1)].sq_norms
    gap = var_s - var_h
    assert var_s > var_h > 0
    se = term.std(ddof=1) / np.sqrt(len(term))
    # the gap's own sampling error dominates; allow both
    n = len(term)
    diff_sq = sinks[("shpg-oracle", 1)].sq_norms - sinks[("hopg-oracle", 1)].sq_norms
    se_gap = diff_sq.std(ddof=1) / np.sqrt(n)
    assert abs(gap - term.mean()) < 4 * np.hypot(se, se_gap), (gap, term.mean(), se, se_gap)
    assert term.mean() > 4 * se  # the term is really there


def test_minibatch_variance_scales_as_one_over_m(noisy):
    loaded, bank, oracle = noisy
    inputs = WeightInputs(bank, GAMMA, {}, oracle)
    sizes = (1, 2, 4, 8)
    sinks = stream(loaded, bank, ("mc",), inputs, sizes=sizes)
    per_unit = [sinks[("mc", m)].trace_cov * m for m in sizes]
    assert max(per_unit) / min(per_unit) < 1.25, per_unit
    assert sinks[("mc", 8)].trace_cov < 0.2 * sinks[("mc", 1)].trace_cov


def test_transition_bank_with_the_real_sampler_keeps_episodes_in_proportion_to_length(noisy):
    """With the real sampler (whose env stream is seeded like the bank's), kept episodes have
    lengths distributed as L p(L) / E[L]: the stub-pool test cannot see a shared stream."""
    from gradvar.measure.run import transition_bank

    loaded, bank, _ = noisy
    lengths = bank.lengths.numpy()
    p = np.bincount(lengths, minlength=4)[1:] * np.arange(1, 4)
    want = p / p.sum()
    kept, _ = transition_bank(loaded, 6000, 20000, seed=5, belief=False)
    got = np.bincount(kept.lengths.numpy(), minlength=4)[1:] / 6000
    assert want.min() > 0.05  # every length is common enough to count
    assert np.abs(got - want).max() < 0.03, (got, want)


def test_reference_noise_is_measured_when_its_estimator_is_not_asked_for(noisy, tmp_path):
    """tr Cov(g_ref) comes from the reference estimator's per-episode variance, streamed even
    when that estimator is left out of --estimators (it was 0 then)."""
    from gradvar.measure import MeasureConfig, measure_checkpoint
    from gradvar.measure.critic_fit import CriticFit

    loaded, _, _ = noisy
    covs = {}
    for ests in (("mc", "hopg"), ("hopg",)):
        mc = MeasureConfig(
            batch_sizes=(1, 2),
            draws=16,
            ref_episodes=400,
            ref_target=None,
            estimators=ests,
            fit=CriticFit(updates=5),
            refits=1,
            n_boot=50,
        )
        summary = measure_checkpoint(loaded, mc)["summary"]
        assert set(summary["estimator"]) == set(ests)
        covs[ests] = summary[summary["estimator"] == "hopg"]["ref_trace_cov"].iloc[0]
    assert covs[("hopg",)] > 0
    assert covs[("hopg",)] == pytest.approx(covs[("mc", "hopg")], rel=1e-9)


def test_transition_unit_reports_the_policys_return_and_length(noisy):
    """The transition bank keeps long episodes more often; the reported policy return and
    episode length are those of i.i.d. episodes."""
    from gradvar.measure import MeasureConfig, measure_checkpoint
    from gradvar.measure.critic_fit import CriticFit

    loaded, bank, _ = noisy
    mc = MeasureConfig(
        batch_sizes=(1,),
        draws=16,
        ref_episodes=3000,
        estimators=("mc",),
        unit="transitions",
        fit=CriticFit(updates=5),
        n_boot=50,
    )
    meta = measure_checkpoint(loaded, mc)["meta"]
    returns = bank.returns().numpy()
    se = returns.std() * np.sqrt(1 / len(returns) + 1 / 3000)
    assert meta["bank_return_mean"] == pytest.approx(returns.mean(), abs=4 * se)
    length_se = bank.lengths.double().std().item() * np.sqrt(1 / len(returns) + 1 / 3000)
    assert meta["mean_episode_length"] == pytest.approx(
        bank.lengths.double().mean().item(), abs=4 * length_se
    )


@pytest.mark.parametrize("streamed", [True, False])
def test_the_transition_unit_reference_is_the_per_transition_mean(noisy, streamed):
    """g_ref is the gradient per transition, streamed or a fixed bank: the unbiased ``mc``
    estimator's per-transition mean agrees with it within its noise (on the per-episode
    scale, about 1 / the mean episode length of it, the relative bias would be near 1)."""
    from gradvar.measure import MeasureConfig, measure_checkpoint

    loaded, _, _ = noisy
    mc = MeasureConfig(
        batch_sizes=(1,),
        draws=2000,
        ref_episodes=4000,
        ref_target=0.99 if streamed else None,
        ref_max_episodes=4000,
        estimators=("mc",),
        unit="transitions",
        n_boot=20,
    )
    result = measure_checkpoint(loaded, mc)
    assert result["meta"]["reference"]["streamed"] is streamed
    row = result["summary"].query("estimator == 'mc' and batch_size == 1").iloc[0]
    assert row["bias_rel"] < 4 * row["bias_rel_se"] < 0.5


def test_transition_units_remove_the_oracle_noise_from_the_state_sampling_term(noisy):
    """Per transition the term is linear in Var_{s|h}, so the noise term is removed from it
    draw by draw (tests/gradvar/test_oracle.py: that difference is unbiased); per episode it
    is left as it is and said so."""
    import dataclasses

    from gradvar.measure import MeasureConfig, measure_checkpoint

    loaded, _, _ = noisy
    mc = MeasureConfig(
        batch_sizes=(1,),
        draws=64,
        ref_episodes=200,
        ref_target=None,
        estimators=("hopg-oracle", "shpg-oracle"),
        ref_estimator="mc",
        unit="transitions",
        oracle_rollouts=2,
        form="q",
        n_boot=20,
    )

    def terms(config):
        d = measure_checkpoint(loaded, config)["decomposition"].set_index("term")
        return d["value"], d["note"]

    value, note = terms(mc)
    raw, raw_note = terms(dataclasses.replace(mc, noise_correction=False))
    assert value["state_sampling_term"] == pytest.approx(
        raw["state_sampling_term"] - raw["oracle_noise_term"], rel=1e-9
    )
    assert raw["oracle_noise_term"] > 0
    assert "noise removed" in note["state_sampling_term"]
    assert "noise removed" not in raw_note["state_sampling_term"]
    per_episode, episode_note = terms(dataclasses.replace(mc, unit="episodes"))
    assert "noise in it" in episode_note["state_sampling_term"]


def test_runs_measured_at_equal_steps_are_independent_and_a_rerun_is_identical(noisy):
    """Two runs at the same env steps (here: the same weights, another run seed) get their own
    banks, critic initialisations and fits; one checkpoint measured twice gets the same."""
    import dataclasses

    import pandas as pd

    from gradvar.measure import MeasureConfig, measure_checkpoint
    from gradvar.measure.critic_fit import CriticFit, fit_critics
    from gradvar.measure.run import measurement_streams

    loaded, _, _ = noisy
    other = dataclasses.replace(
        loaded, config=dataclasses.replace(loaded.config, seed=loaded.config.seed + 1)
    )
    assert other.env_steps == loaded.env_steps
    mine, theirs = measurement_streams(0, loaded), measurement_streams(0, other)
    assert measurement_streams(0, loaded) == mine
    assert all(a != b for a, b in zip(mine, theirs))
    # banks differ
    bank_a, bank_b = loaded.sample(64, seed=mine.bank), other.sample(64, seed=theirs.bank)
    assert not torch.equal(bank_a.actions, bank_b.actions)
    # critic initialisations and fits differ
    fit = CriticFit(updates=0)
    init_a = fit_critics(loaded, ("h",), fit, mine.fit)["h"]
    init_b = fit_critics(other, ("h",), fit, theirs.fit)["h"]
    assert any(not torch.equal(p, q) for p, q in zip(init_a.parameters(), init_b.parameters()))
    fit = CriticFit(updates=3)
    fit_a = fit_critics(loaded, ("h",), fit, mine.fit)["h"]
    fit_a2 = fit_critics(loaded, ("h",), fit, mine.fit)["h"]
    fit_b = fit_critics(other, ("h",), fit, theirs.fit)["h"]
    assert all(torch.equal(p, q) for p, q in zip(fit_a.parameters(), fit_a2.parameters()))
    assert any(not torch.equal(p, q) for p, q in zip(fit_a.parameters(), fit_b.parameters()))

    mc = MeasureConfig(
        batch_sizes=(1, 2),
        draws=8,
        ref_episodes=100,
        ref_target=None,
        estimators=("mc", "hopg", "shpg"),
        fit=CriticFit(updates=3),
        n_boot=20,
    )
    first, again, theirs_result = (measure_checkpoint(x, mc) for x in (loaded, loaded, other))
    pd.testing.assert_frame_equal(first["summary"], again["summary"])

    def timeless(meta):  # everything but the times the stages took and were planned to take
        reference = {**meta["reference"], "seconds": None}
        return {**meta, "reference": reference, "seconds": None, "plan": None}

    assert timeless(first["meta"]) == timeless(again["meta"])
    assert not first["summary"]["trace_cov"].equals(theirs_result["summary"]["trace_cov"])


def test_refits_are_independent_and_leave_the_banks_unchanged(noisy):
    """K = 3 fits, each with its own initialisation and episodes, on the same bank and
    reference as one fit (the estimators without a learned critic are unchanged); the learned
    verdict pools them and reports their spread."""
    import pandas as pd

    from gradvar.measure import MeasureConfig, measure_checkpoint
    from gradvar.measure.critic_fit import CriticFit

    loaded, _, _ = noisy
    base = dict(
        batch_sizes=(1, 2),
        draws=8,
        ref_episodes=100,
        ref_target=None,
        ref_estimator="mc",  # a reference without a critic: the same for every K
        estimators=("mc", "hopg", "shpg"),
        fit=CriticFit(updates=3),
        form="q",
        n_boot=50,
    )
    one = measure_checkpoint(loaded, MeasureConfig(**base, refits=1))
    three = measure_checkpoint(loaded, MeasureConfig(**base, refits=3))
    s1, s3 = one["summary"], three["summary"]
    cols = ["estimator", "batch_size", "trace_cov", "cos_ref_mean"]
    fit_free = [x[x["fit"] == 0][cols].reset_index(drop=True) for x in (s1, s3)]
    pd.testing.assert_frame_equal(*fit_free)
    tr = s3[s3["batch_size"] == 1].set_index("estimator")["trace_cov"]
    assert len({tr["hopg"], tr["hopg@2"], tr["hopg@3"]}) == 3
    learned = three["verdict"]["learned"]
    assert learned["refits"] == 3 and len(set(learned["variance_ratio_per_fit"])) == 3
    assert learned["variance_ratio_lo"] <= learned["variance_ratio_hi"]
    assert one["verdict"]["learned"]["refits"] == 1


# --- the streaming, adaptive reference -----------------------------------------------------------


def mc_weigh(loaded):
    from gradvar.measure.estimators import WeightInputs, weights

    return lambda chunk: weights(("mc",), WeightInputs(chunk, loaded.config.gamma, {}), "q")


def test_streaming_reference_is_the_mean_of_its_chunks_with_group_halves(noisy):
    """Chunk sums folded round-robin into the groups: g_ref is the mean over every episode of
    every chunk (as the fixed bank's mean_gradient gives it chunk by chunk) and the split-half
    cosine is that of the two halves of the groups."""
    from gradvar.measure.gradients import mean_gradient
    from gradvar.measure.reference import ReferenceBudget, stream_reference
    from gradvar.measure.stats import split_half_cosine

    loaded, _, _ = noisy
    budget = ReferenceBudget(target=0.999999, max_episodes=200, chunk=50, groups=2)
    ref = stream_reference(loaded, mc_weigh(loaded), budget, seed=9)
    assert ref.episodes == 200 and not ref.resolved
    assert ref.group_sums.shape == (2, ref.mean.shape[0])  # fixed memory, whatever N
    sums = []
    for child in np.random.SeedSequence(9).spawn(4):
        chunk = loaded.sample(50, seed=int(child.generate_state(1)[0]))
        sums.append(mean_gradient(loaded.agent, chunk, mc_weigh(loaded)(chunk)).mean[0] * 50)
    groups = [(sums[0] + sums[2]).double(), (sums[1] + sums[3]).double()]
    torch.testing.assert_close(ref.mean, (groups[0] + groups[1]) / 200, rtol=1e-5, atol=1e-8)
    assert ref.split_half_cos == pytest.approx(
        split_half_cosine(groups[0] / 100, groups[1] / 100), abs=1e-5
    )
    assert ref.steps > 0 and ref.record()["episodes"] == 200


def test_streaming_reference_stops_at_its_target_or_its_budget(noisy):
    from gradvar.measure.reference import ReferenceBudget, stream_reference

    loaded, _, _ = noisy
    weigh = mc_weigh(loaded)
    easy = stream_reference(
        loaded, weigh, ReferenceBudget(target=0.3, max_episodes=50_000, chunk=64), seed=1
    )
    assert easy.resolved and easy.split_half_cos >= 0.3 and easy.episodes < 50_000
    capped = stream_reference(
        loaded, weigh, ReferenceBudget(target=0.9999, max_episodes=512, chunk=64), seed=1
    )
    assert not capped.resolved and capped.episodes == 512
    floor = stream_reference(
        loaded, weigh, ReferenceBudget(target=0.01, min_episodes=1024, chunk=64), seed=1
    )
    assert floor.episodes >= 1024
    # N* from E cos ~ 1 / (1 + 2B/N): B = N (1/c - 1) / 2, N* = 2 B t / (1 - t)
    c, n = capped.split_half_cos, capped.episodes
    if c > 0:
        b = n * (1 / c - 1) / 2
        assert capped.episodes_to_resolve(0.99) == int(np.ceil(2 * b * 0.99 / 0.01))


def test_measurement_with_a_streaming_reference_records_it(noisy):
    from gradvar.measure import MeasureConfig, MeasureError, measure_checkpoint
    from gradvar.measure.critic_fit import CriticFit

    loaded, _, _ = noisy
    mc = MeasureConfig(
        batch_sizes=(1, 2),
        draws=8,
        ref_episodes=128,
        ref_target=0.9999,
        ref_max_episodes=256,
        estimators=("mc", "hopg", "shpg"),
        fit=CriticFit(updates=3),
        n_boot=20,
    )
    result = measure_checkpoint(loaded, mc)
    ref = result["meta"]["reference"]
    assert ref["episodes"] == result["meta"]["ref_episodes"] == 256 and not ref["resolved"]
    assert ref["seconds"] > 0 and -1 <= ref["split_half_cos"] <= 1
    assert "below resolution at 256 episodes" in result["verdict"]["statement"]
    assert ref["streamed"] and mc.streams_reference
    # the transition unit streams too; an oracle reference estimator needs a fixed bank
    assert MeasureConfig(unit="transitions").streams_reference
    assert not MeasureConfig(ref_estimator="hopg-oracle").streams_reference
    for bad, match in (
        (dict(ref_target=1.0), r"target must be in \(0, 1\)"),
        (dict(ref_target=0.9, ref_max_episodes=0), "budget must be positive"),
        (dict(ref_target=0.9, ref_max_seconds=0.0), "budget must be positive"),
    ):
        with pytest.raises(MeasureError, match=match):
            MeasureConfig(**bad).validate()
