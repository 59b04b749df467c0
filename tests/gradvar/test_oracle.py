"""Oracle critics (gradvar.measure.oracle) against exact answers.

(a) a tiny tiger-like POMDP with a 3-step cap, where Qtilde(s, h_t, a_t) and Vtilde(s, h_t) of the
    frozen GRU policy are computed exactly by enumerating every future (states, observations,
    actions) with the model and the policy's probabilities;
(b) an MDP written as a .pomdp (point-mass beliefs): history and state values coincide exactly;
(c) Heaven-Hell-3: a 2-point belief before the priest gives a positive state-sampling variance;
(d) Cleaner and Car-Flag smoke runs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

import agents
import envs
from agents.config import resolve
from agents.train import build_agent
from gradvar.measure.oracle import OracleValues, oracle_values

TIGER = """\
discount: 0.9
values: reward
states: tiger-left tiger-right
actions: listen open-left open-right
observations: hear-left hear-right
start: uniform
T: listen
  0.9 0.1
  0.2 0.8
T: open-left : * reset
T: open-right : * reset
O: listen
  0.8 0.2
  0.3 0.7
O: open-left uniform
O: open-right uniform
R: listen : * : * : * -0.1
R: open-left : tiger-left : * : * -1
R: open-left : tiger-right : * : * 1
R: open-right : tiger-left : * : * 1.5
R: open-right : tiger-right : * : * -1
R: listen : tiger-right : * : hear-right 0.3
"""

# Observations reveal the state (o = s'), the start is deterministic: every belief is a point mass.
MDP = """\
values: reward
states: 3
actions: 2
observations: 3
start: 0
T: 0
  0.6 0.4 0.0
  0.0 0.5 0.5
  0.3 0.0 0.7
T: 1
  0.2 0.8 0.0
  0.5 0.5 0.0
  0.0 0.1 0.9
T: 1 : 2 reset
O: * : 0 : 0 1.0
O: * : 1 : 1 1.0
O: * : 2 : 2 1.0
R: 0 : * : * : * 0.2
R: 1 : 1 : * : * -0.5
R: 1 : 2 : * : * 2.0
R: 0 : 2 : 1 : * 1.0
"""


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Small batches on a shared machine: one intra-op thread is faster and steadier."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def tiny_agent(
    env: str, cap: int | None, seed: int = 0, kind: str = "asym-ac", **overrides
) -> agents.LoadedAgent:
    cfg = resolve(
        env,
        kind,
        dict(
            hidden_size=16,
            embed_size=8,
            head_sizes=(32,),
            max_episode_steps=cap,
            seed=seed,
            **overrides,
        ),
    )
    torch.manual_seed(seed)
    agent = build_agent(cfg)
    agent.eval()
    for p in agent.parameters():
        p.requires_grad_(False)
    return agents.LoadedAgent(agent, cfg, 0, Path("."))


def write(tmp_path: Path, text: str, name: str) -> str:
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def check_masked(values: OracleValues, batch) -> None:
    B, T = batch.batch_size, batch.horizon
    pad = batch.mask == 0
    for name in (
        "q_state",
        "q_hist",
        "v_state",
        "v_hist",
        "q_var_state",
        "q_state_se",
        "q_hist_se",
        "v_state_se",
        "v_hist_se",
        "q_var_state_noise",
    ):
        x = getattr(values, name)
        assert x.shape == (B, T) and x.dtype == torch.float64, name
        assert (x[pad] == 0).all(), name
        assert torch.isfinite(x[~pad]).all(), name


# --- (a) exactness by enumeration ----------------------------------------------------------------


#: About 100 estimates per check, from a few hundred rollouts of skewed discrete returns: 4.5 SE
#: keeps chance failures rare (any seed, any network init) while every bug tried fails by far.
Z_MAX = 4.5


class Enumerator:
    """Exact Qtilde / Vtilde of the frozen GRU policy by enumerating all futures up to the cap.

    Each value comes with the second moment of the return, so the test knows the exact standard
    error of an n-rollout mean (sample SEs are 0 when a rare outcome never shows up).
    """

    def __init__(self, model: envs.TabularModel, agent, gamma: float, cap: int):
        self.T = model.dense_transitions()  # (A, S, S)
        self.O = model.O  # (A, S', O)
        self.R = model.dense_rewards()  # (A, S, S', O)
        self.reset = model.reset  # (A, S)
        self.agent, self.gamma, self.cap = agent, gamma, cap

    def q(self, s: int, t: int, h: torch.Tensor, a: int) -> tuple[float, float]:
        """E[G], E[G^2]: take ``a`` in ``s`` after ``t`` steps with memory ``h``, then follow pi."""
        m1 = m2 = 0.0
        ends = bool(self.reset[a, s]) or t + 1 >= self.cap
        g = self.gamma
        for s2 in np.flatnonzero(self.T[a, s]):
            for o in np.flatnonzero(self.O[a, s2]):
                p = self.T[a, s, s2] * self.O[a, s2, o]
                r = float(self.R[a, s, s2, o])
                f1 = f2 = 0.0
                if not ends:
                    logits, h2 = self.agent.policy_step(
                        torch.tensor([a]),
                        torch.tensor([int(o)]),
                        torch.tensor([r], dtype=torch.float32),
                        h,
                    )
                    pi = torch.softmax(logits, -1)[0].double().numpy()
                    for a2 in range(len(pi)):
                        n1, n2 = self.q(int(s2), t + 1, h2, a2)
                        f1, f2 = f1 + pi[a2] * n1, f2 + pi[a2] * n2
                m1 += p * (r + g * f1)
                m2 += p * (r * r + 2 * g * r * f1 + g * g * f2)
        return m1, m2

    def v(self, s: int, t: int, h: torch.Tensor) -> tuple[float, float]:
        pi = torch.softmax(self.agent.policy(h), -1)[0].double().numpy()
        moments = np.array([self.q(s, t, h, a) for a in range(len(pi))])
        return tuple(pi @ moments)


def exact_values(enum: Enumerator, values: OracleValues, features: torch.Tensor, batch):
    """Exact (Qtilde, Var) and (Vtilde, Var) of a single return at every point of ``values``."""
    out = {"q": [], "v": []}
    with torch.no_grad():
        for i, t, s in zip(
            values.points.episode.tolist(),
            values.points.step.tolist(),
            values.points.support_index.tolist(),
        ):
            h = features[i, t][None]
            out["q"].append(enum.q(s, t, h, int(batch.actions[i, t])))
            out["v"].append(enum.v(s, t, h))
    result = []
    for key in ("q", "v"):
        m = np.array(out[key])
        result.append((m[:, 0], np.maximum(m[:, 1] - m[:, 0] ** 2, 0.0)))
    return result


@pytest.fixture(scope="module")
def tiger(tmp_path_factory):
    path = write(tmp_path_factory.mktemp("tiger"), TIGER, "tiger.pomdp")
    cap = 3
    # An AIS agent's GRU also reads the previous reward (which here depends on the observation).
    loaded = tiny_agent(path, cap, seed=3, kind="asym-ac-ais")
    with torch.no_grad():
        # A policy that depends strongly on its memory, and favours listening so that episodes
        # often run to the cap.
        loaded.agent.policy[-1].weight *= 6.0
        loaded.agent.policy[-1].bias[0] = 1.5
        loaded.agent.actor_encoder.gru.rnn.weight_ih_l0[:, -1] *= 20.0  # the reward input
    batch = loaded.sample(16, seed=5, belief=True)
    assert (batch.lengths == cap).sum() >= 4 and (batch.lengths < cap).any()
    gamma = 0.9
    enum = Enumerator(envs.load_pomdp(path), loaded.agent, gamma, cap)
    features = loaded.agent.features(batch)
    return loaded, batch, gamma, lambda values: exact_values(enum, values, features, batch)


def test_mc_values_match_exact_enumeration(tiger):
    loaded, batch, gamma, exact = tiger
    R = 400
    values = oracle_values(loaded, batch, num_rollouts=R, seed=11, gamma=gamma, chunk=1000)
    assert values.gamma == gamma and values.num_rollouts == R
    pts = values.points
    # Both tiger states are possible at every step (noisy observations): 2 points per step.
    assert pts.num_points == 2 * batch.num_steps
    (q_exact, q_var), (v_exact, v_var) = exact(values)
    for mc, se, ex, var in ((pts.q, pts.q_se, q_exact, q_var), (pts.v, pts.v_se, v_exact, v_var)):
        mc, se = mc.numpy(), se.numpy()
        exact_se = np.sqrt(var / R)
        err = np.abs(mc - ex)
        # Every estimate within Z_MAX exact standard errors (1e-9: float noise of deterministic
        # returns) ...
        bad = err > Z_MAX * exact_se + 1e-9
        assert not bad.any(), np.c_[mc, ex, exact_se][bad]
        # ... and the reported standard errors are the right size.
        random = exact_se > 1e-3
        assert random.sum() > 20
        assert 0.5 < np.mean(((mc - ex)[random] / exact_se[random]) ** 2) < 1.6
        # (On average: a single sample SE is poor when a rare outcome never shows up.)
        assert 0.8 < np.mean(se[random] ** 2) / np.mean(exact_se[random] ** 2) < 1.25
    # The weights are the exact beliefs (our own Bayes filter along each episode) ...
    model = envs.load_pomdp(loaded.config.env)
    exact_belief = np.zeros((batch.batch_size, batch.horizon, model.num_states))
    for i in range(batch.batch_size):
        b = model.start
        for t in range(int(batch.lengths[i])):
            if t > 0:
                b = model.belief_update(b, int(batch.actions[i, t - 1]), int(batch.obs[i, t]))
            exact_belief[i, t] = b
    w = exact_belief[pts.episode, pts.step, pts.support_index]
    np.testing.assert_allclose(pts.weight.numpy(), w, rtol=1e-6)
    # ... and the history values are the belief averages of the exact state values.
    flat = (pts.episode * batch.horizon + pts.step).numpy()
    q_hist, q_hist_var = np.zeros(batch.batch_size * batch.horizon), np.zeros(flat.max() + 1)
    np.add.at(q_hist, flat, w * q_exact)
    np.add.at(q_hist_var, flat, w**2 * q_var / R)
    err = np.abs(values.q_hist.numpy().reshape(-1) - q_hist)[: flat.max() + 1]
    assert (err <= Z_MAX * np.sqrt(q_hist_var) + 1e-6).all()  # 1e-6: float32 beliefs
    # The state values are those at the bank's true state.
    true = pts.is_true.numpy()
    assert true.sum() == batch.num_steps
    i, t = pts.episode[true], pts.step[true]
    np.testing.assert_array_equal(batch.states[i, t], pts.support_index[true])
    for table, point_values in (
        (values.q_state, pts.q),
        (values.v_state, pts.v),
        (values.q_state_se, pts.q_se),
    ):
        assert torch.equal(table[i, t], point_values[true])
    check_masked(values, batch)


def test_mc_error_shrinks_with_rollouts(tiger):
    loaded, batch, gamma, exact = tiger
    errors, ses = [], []
    for rollouts in (16, 256):
        values = oracle_values(loaded, batch, num_rollouts=rollouts, seed=2, gamma=gamma)
        (q_exact, q_var), (v_exact, v_var) = exact(values)
        pts = values.points
        err = np.r_[pts.q.numpy() - q_exact, pts.v.numpy() - v_exact]
        errors.append(np.sqrt(np.mean(err**2)))
        expected = np.sqrt(np.mean(np.r_[q_var, v_var]) / rollouts)
        assert 0.6 < errors[-1] / expected < 1.5  # the RMS error is the MC error, nothing else
        ses.append(np.sqrt(np.mean(np.r_[pts.q_se.numpy(), pts.v_se.numpy()] ** 2)))
    # 16x the rollouts: the error and the standard errors shrink about 4x.
    assert errors[1] < 0.5 * errors[0]
    assert 2.5 < ses[0] / ses[1] < 6.0


def test_seeded_and_gamma_default(tiger):
    loaded, batch, _, _ = tiger
    a = oracle_values(loaded, batch, num_rollouts=8, seed=4)
    b = oracle_values(loaded, batch, num_rollouts=8, seed=4)
    c = oracle_values(loaded, batch, num_rollouts=8, seed=5)
    assert a.gamma == loaded.config.gamma
    for name in ("q_state", "q_hist", "v_state", "v_hist", "q_var_state", "q_state_se"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert not torch.equal(a.v_hist, c.v_hist)


def test_needs_beliefs(tiger):
    loaded, _, _, _ = tiger
    with pytest.raises(ValueError, match="belief=True"):
        oracle_values(loaded, loaded.sample(2, seed=0), num_rollouts=2, seed=0)


# --- (b) observations reveal the state -----------------------------------------------------------


def test_point_mass_beliefs_give_identical_history_and_state_values(tmp_path):
    path = write(tmp_path, MDP, "mdp.pomdp")
    loaded = tiny_agent(path, 6, seed=1)
    batch = loaded.sample(16, seed=2, belief=True)
    assert ((batch.beliefs == 0) | (batch.beliefs == 1)).all()  # point masses
    values = oracle_values(loaded, batch, num_rollouts=8, seed=3, chunk=100)
    assert values.points.is_true.all() and values.points.num_points == batch.num_steps
    assert torch.equal(values.q_hist, values.q_state)
    assert torch.equal(values.v_hist, values.v_state)
    assert (values.q_var_state == 0).all() and (values.q_var_state_noise == 0).all()
    torch.testing.assert_close(values.q_hist_se, values.q_state_se)
    assert (values.q_state_se[batch.mask > 0] > 0).any()  # the values are random, not trivial
    check_masked(values, batch)


# --- (c) Heaven-Hell: split beliefs --------------------------------------------------------------


def test_heavenhell_split_belief_has_state_sampling_variance():
    loaded = tiny_agent("heavenhell-3", 30, seed=2)
    batch = loaded.sample(16, seed=1, belief=True)
    values = oracle_values(loaded, batch, num_rollouts=8, seed=2)
    pts = values.points
    key = (pts.episode * batch.horizon + pts.step).numpy()
    counts = np.bincount(key, minlength=batch.batch_size * batch.horizon)
    q_hist = values.q_hist.reshape(-1).numpy()
    q_var = values.q_var_state.reshape(-1).numpy()
    q_state = values.q_state.reshape(-1).numpy()
    valid = batch.mask.reshape(-1).numpy() > 0
    assert set(counts[valid].tolist()) <= {1, 2}
    split = np.flatnonzero(counts == 2)
    single = np.flatnonzero(valid & (counts == 1))
    assert split.size > 0 and single.size > 0  # some episodes meet the priest within 30 steps
    order = np.argsort(key, kind="stable")
    q = pts.q.numpy()[order].copy()
    w = pts.weight.numpy()[order].copy()
    sk = key[order]
    first = np.searchsorted(sk, split)
    q1, q2, w1, w2 = q[first], q[first + 1], w[first], w[first + 1]
    np.testing.assert_allclose(w1 + w2, 1.0)
    np.testing.assert_allclose(w1, 0.5, atol=1e-6)  # the heaven side is a fair coin
    lo, hi = np.minimum(q1, q2), np.maximum(q1, q2)
    assert ((lo - 1e-12 <= q_hist[split]) & (q_hist[split] <= hi + 1e-12)).all()
    np.testing.assert_allclose(q_var[split], w1 * w2 * (q1 - q2) ** 2, rtol=1e-9, atol=1e-15)
    differ = q1 != q2
    # Heaven and hell differ wherever some rollout reaches an end (else both are 0 by the cap).
    assert differ.sum() >= 10 and (differ | (q1 == 0)).all()
    assert (q_var[split][differ] > 0).all()
    # Once the priest has shown the side, the belief is a point mass again.
    assert (q_var[single] == 0).all() and (q_hist[single] == q_state[single]).all()
    assert (batch.lengths < batch.horizon).any()  # so the padding check below bites
    check_masked(values, batch)


# --- (d) Cleaner and Car-Flag --------------------------------------------------------------------


def test_cleaner_smoke():
    loaded = tiny_agent("cleaner", 12, seed=0)
    batch = loaded.sample(2, seed=0, belief=True)
    values = oracle_values(loaded, batch, num_rollouts=2, seed=0, chunk=16)
    assert values.points.num_points == batch.num_steps
    check_masked(values, batch)
    assert torch.equal(values.q_hist, values.q_state) and (values.q_var_state == 0).all()
    # Rewards are cleaned cells (>= 0), and the first step always cleans something.
    assert (values.q_state >= 0).all() and (values.v_state[:, 0] > 0).all()


def test_carflag_smoke():
    loaded = tiny_agent("car-flag", 40, seed=0)
    batch = loaded.sample(3, seed=0, belief=True)
    values = oracle_values(loaded, batch, num_rollouts=2, seed=0)
    check_masked(values, batch)
    pts = values.points
    true = pts.is_true
    # The true state's row in [[x, v, -1], [x, v, +1]] is given by its heaven sign.
    heaven = batch.states[pts.episode[true], pts.step[true], 2]
    assert torch.equal(pts.support_index[true], (heaven > 0).long())
    assert (pts.weight[~true] > 0).all()  # the other side only while it is unknown


# --- (c) the oracle values' Monte-Carlo noise removed by the split-rollout pair form -----------


class CachedEnumerator(Enumerator):
    """The enumeration with every (state, step, memory, action) computed once: episodes of a
    bank share most of their histories."""

    def __init__(self, *args):
        super().__init__(*args)
        self.cache: dict = {}

    def q(self, s: int, t: int, h: torch.Tensor, a: int) -> tuple[float, float]:
        key = (s, t, h.numpy().tobytes(), a)
        if key not in self.cache:
            self.cache[key] = super().q(s, t, h, a)
        return self.cache[key]


def per_episode(loaded, batch, names, inputs, form) -> dict[str, np.ndarray]:
    """(N, P) per-episode gradients of each weighting."""
    from gradvar.measure.estimators import weights
    from gradvar.measure.gradients import per_episode_gradients

    w = weights(names, inputs, form)
    chunks = list(per_episode_gradients(loaded.agent, batch, w))
    return {n: torch.cat([c[e] for c in chunks]).double().numpy() for e, n in enumerate(names)}


@pytest.mark.parametrize("form", ["q", "advantage"])
def test_pair_form_removes_the_oracle_noise_at_two_rollouts(tmp_path_factory, form):
    """At R = 2 the oracle estimators' tr Cov minus their noise weightings' matches the
    tr Cov of the same estimators with exact values (enumerated) on the same episodes, within
    its error; without the correction both are far above it."""
    import dataclasses

    from gradvar.measure.estimators import WeightInputs

    path = write(tmp_path_factory.mktemp("tiger-noise"), TIGER, "tiger.pomdp")
    cap, gamma = 3, 0.9
    loaded = tiny_agent(path, cap, seed=3)
    with torch.no_grad():
        loaded.agent.policy[-1].weight *= 6.0
    batch = loaded.sample(1500, seed=7, belief=True)
    values = oracle_values(loaded, batch, num_rollouts=2, seed=8, gamma=gamma)
    enum = CachedEnumerator(envs.load_pomdp(path), loaded.agent, gamma, cap)
    (q_ex, _), (v_ex, _) = exact_values(enum, values, loaded.agent.features(batch), batch)
    pts = values.points
    flat = (pts.episode * batch.horizon + pts.step).numpy()

    def hist(x: np.ndarray) -> torch.Tensor:
        out = np.zeros(batch.batch_size * batch.horizon)
        np.add.at(out, flat, pts.weight.numpy() * x)
        return torch.from_numpy(out.reshape(batch.batch_size, batch.horizon))

    def state(x: np.ndarray) -> torch.Tensor:
        out = np.zeros(batch.batch_size * batch.horizon)
        true = pts.is_true.numpy()
        out[flat[true]] = x[true]
        return torch.from_numpy(out.reshape(batch.batch_size, batch.horizon))

    exact = dataclasses.replace(
        values, q_hist=hist(q_ex), v_hist=hist(v_ex), q_state=state(q_ex), v_state=state(v_ex)
    )
    names = ("hopg-oracle", "shpg-oracle", "diff-oracle")
    names += ("hopg-oracle-noise", "shpg-oracle-noise", "diff-oracle-noise")
    mc = per_episode(loaded, batch, names, WeightInputs(batch, gamma, {}, values), form)
    ex = per_episode(loaded, batch, names[:3], WeightInputs(batch, gamma, {}, exact), form)

    def centred_sq(g: np.ndarray) -> np.ndarray:  # per-episode terms of tr Cov (ddof 1)
        n = g.shape[0]
        return ((g - g.mean(axis=0)) ** 2).sum(axis=1) * n / (n - 1)

    n = batch.batch_size
    for est in ("hopg-oracle", "shpg-oracle"):
        truth = centred_sq(ex[est])
        raw = centred_sq(mc[est])
        corrected = raw - centred_sq(mc[f"{est}-noise"])
        bias_raw, bias = raw - truth, corrected - truth
        se_raw, se = bias_raw.std() / np.sqrt(n), bias.std() / np.sqrt(n)
        assert abs(bias.mean()) < 4 * se, (est, bias.mean(), se, truth.mean())
        assert bias_raw.mean() > 4 * se_raw, (est, bias_raw.mean(), se_raw, truth.mean())
    # E||g_S - g_H||^2 of the decomposition, likewise, draw by draw
    truth = (ex["diff-oracle"] ** 2).sum(1)
    raw = (mc["diff-oracle"] ** 2).sum(1)
    corrected = raw - (mc["diff-oracle-noise"] ** 2).sum(1)
    bias_raw, bias = raw - truth, corrected - truth
    se_raw, se = bias_raw.std() / np.sqrt(n), bias.std() / np.sqrt(n)
    assert abs(bias.mean()) < 4 * se, (bias.mean(), se, truth.mean())
    assert bias_raw.mean() > 4 * se_raw, (bias_raw.mean(), se_raw, truth.mean())
    # critic value errors against the oracle: a critic off the exact V by a fixed pattern
    gen = torch.Generator().manual_seed(9)
    mask = batch.mask.bool()
    for kind, v_exact in (("h", exact.v_hist), ("hs", exact.v_state)):
        critic = v_exact + 0.1 * torch.randn(v_exact.shape, generator=gen, dtype=torch.float64)
        truth = ((critic - v_exact) ** 2)[mask].numpy()
        pair = values.squared_errors(critic, kind)[mask].numpy()
        plain = ((critic - (values.v_hist if kind == "h" else values.v_state)) ** 2)[mask].numpy()
        bias, bias_raw = pair - truth, plain - truth
        se, se_raw = bias.std() / np.sqrt(bias.size), bias_raw.std() / np.sqrt(bias.size)
        assert abs(bias.mean()) < 4 * se, (kind, bias.mean(), se, truth.mean())
        assert bias_raw.mean() > 4 * se_raw, (kind, bias_raw.mean(), se_raw, truth.mean())
    # the state-sampling variance Var_{s|h}: its noise table is its Monte-Carlo bias, so the
    # difference is unbiased for the exact one per transition (what the transition unit's
    # state_sampling_term removes draw by draw)
    exact_var = {
        "q": hist((q_ex - hist(q_ex).numpy().reshape(-1)[flat]) ** 2),
        "advantage": hist(
            ((q_ex - v_ex) - (hist(q_ex) - hist(v_ex)).numpy().reshape(-1)[flat]) ** 2
        ),
    }[form]
    raw_var, noise_var = {
        "q": (values.q_var_state, values.q_var_state_noise),
        "advantage": (values.a_var_state, values.a_var_state_noise),
    }[form]
    truth = exact_var[mask].numpy()
    bias_raw = raw_var[mask].numpy() - truth
    bias = (raw_var - noise_var)[mask].numpy() - truth
    se, se_raw = bias.std() / np.sqrt(bias.size), bias_raw.std() / np.sqrt(bias.size)
    assert abs(bias.mean()) < 4 * se, (bias.mean(), se, truth.mean())
    assert bias_raw.mean() > 4 * se_raw, (bias_raw.mean(), se_raw, truth.mean())
    # the noise weightings have mean zero: no bias
    for est in ("hopg-oracle-noise", "shpg-oracle-noise", "diff-oracle-noise"):
        g = mc[est]
        z = g.mean(axis=0) / (g.std(axis=0) / np.sqrt(n) + 1e-12)
        assert np.abs(z).max() < 5.0


def test_one_rollout_has_no_noise_tables(tiger):
    loaded, batch, gamma, _ = tiger
    assert oracle_values(loaded, batch, num_rollouts=1, seed=0, gamma=gamma).noise is None
    assert oracle_values(loaded, batch, num_rollouts=3, seed=0, gamma=gamma).noise is not None
