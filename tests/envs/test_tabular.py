"""TabularModel, RewardTable and TabularCore, alone and through the gymnasium wrappers.

Covers Heaven-Hell scripted play, the Shopping query and the query-first
policy, the Bayes filter against brute-force enumeration, and the samplers' frequencies.
"""

from __future__ import annotations

import copy
import itertools

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pomdp_references import reference

from envs.core import BatchedEnv, SingleEnv
from envs.generators import heavenhell, shopping
from envs.tabular import RewardTable, TabularCore, TabularModel


def random_model(seed: int, S: int = 3, A: int = 2, O: int = 3, zeros: bool = True) -> TabularModel:
    """A small dense random POMDP; with ``zeros`` some probabilities are exactly 0."""
    rng = np.random.default_rng(seed)

    def rows(*shape: int) -> np.ndarray:
        p = rng.random(shape)
        if zeros:
            p[rng.random(shape) < 0.3] = 0.0
            p[..., 0] += 0.01  # keep every row nonzero
        return p / p.sum(axis=-1, keepdims=True)

    reset = rng.random((A, S)) < 0.2
    return TabularModel(rows(A, S, S), rows(A, S, O), rng.normal(size=(A, S, S, O)), rows(S), reset)


# --- TabularModel and RewardTable ---------------------------------------------------------


def test_accessors_agree_with_dense_arrays():
    model = random_model(0)
    T, R = model.dense_transitions(), model.dense_rewards()
    for a, s, t, o in itertools.product(range(2), range(3), range(3), range(3)):
        assert model.transition(s, a)[t] == T[a, s, t]
        assert model.observation(a, t)[o] == model.O[a, t, o]
        assert model.reward(s, a, t, o) == R[a, s, t, o]
        assert model.terminal(s, a) == model.reset[a, s]
    s, a, t, o = (
        np.array(x) for x in zip(*itertools.product(range(3), range(2), range(3), range(3)))
    )
    np.testing.assert_array_equal(model.rewards(s, a, t, o), R[a, s, t, o])
    np.testing.assert_array_equal(model.terminals(s, a), model.reset[a, s])


def test_reward_table_round_trip_and_compactness():
    rng = np.random.default_rng(1)
    dense = np.repeat(rng.normal(size=(2, 4, 1, 3)), 4, axis=2)  # mostly s'-independent
    dense[1, 2, 3] = [7.0, 8.0, 9.0]
    dense[0, 1] = rng.normal(size=(4, 3))  # a block where every s' differs
    table = RewardTable.from_dense(dense)
    assert table.num_overrides == 1 + 3  # the block keeps one s' as its base row
    np.testing.assert_array_equal(table.dense(), dense)
    assert set(table.distinct_values().tolist()) == set(np.unique(dense).tolist())
    idx = np.array(list(itertools.product(range(2), range(4), range(4), range(3)))).T
    np.testing.assert_array_equal(table.lookup(*idx), dense[tuple(idx)])


def test_differences_find_every_single_entry_change():
    model = random_model(2)
    T, O, R = model.dense_transitions(), model.O.copy(), model.dense_rewards()
    assert model.differences(model) == [] and model.allclose(random_model(2))

    def changed(**kw) -> TabularModel:
        args = dict(transitions=T, observations=O, rewards=R, start=model.start, reset=model.reset)
        args.update(kw)
        return TabularModel(**args)

    T2 = T.copy()
    T2[1, 2] = np.roll(T2[1, 2], 1)
    O2 = O.copy()
    O2[0, 1] = np.roll(O2[0, 1], 1)
    reset2 = model.reset.copy()
    reset2[1, 1] ^= True
    for other in (
        changed(transitions=T2),
        changed(observations=O2),
        changed(reset=reset2),
        changed(start=np.roll(model.start, 1)),
    ):
        assert len(model.differences(other)) == 1 and not model.allclose(other)
    for index in [(0, 0, 0, 0), (1, 2, 2, 2), (1, 1, 0, 2)]:
        R2 = R.copy()
        R2[index] += 1e-6
        assert len(model.differences(changed(rewards=R2))) == 1
        assert model.allclose(changed(rewards=R2), atol=1e-5)


def test_constructor_rejects_bad_rows():
    model = random_model(3)
    T = model.dense_transitions()
    T[1, 2, 0] += 0.5
    with pytest.raises(ValueError, match=r"row of T for action 1 state 2 sums to 1.5"):
        TabularModel(T, model.O, model.dense_rewards(), model.start)
    O = model.O.copy()
    O[0, 1] = 0.0
    with pytest.raises(ValueError, match=r"row of O for action 0 next state 1 sums to 0"):
        TabularModel(model.T, O, model.R, model.start)
    with pytest.raises(ValueError, match=r"start must be a probability vector"):
        TabularModel(model.T, model.O, model.R, np.array([0.5, 0.5, 0.5]))


def test_model_is_immutable_and_shared_by_copies():
    model = reference("heavenhell_3")
    with pytest.raises(ValueError):
        model.O[0, 0, 0] = 0.5
    with pytest.raises(ValueError):
        model.T[0].data[0] = 0.5
    core = TabularCore(model, 4)
    assert copy.deepcopy(core).model is model


def test_samplers_follow_the_probabilities():
    model = random_model(4)
    rng = np.random.default_rng(0)
    n = 60_000
    T = model.dense_transitions()
    for a, s in itertools.product(range(2), range(3)):
        draws = model.sample_next(np.full(n, s), np.full(n, a), rng)
        freq = np.bincount(draws, minlength=3) / n
        np.testing.assert_allclose(freq, T[a, s], atol=0.01)
        assert (freq[T[a, s] == 0] == 0).all()
        obs = model.sample_obs(np.full(n, a), np.full(n, s), rng)
        freq = np.bincount(obs, minlength=3) / n
        np.testing.assert_allclose(freq, model.O[a, s], atol=0.01)
        assert (freq[model.O[a, s] == 0] == 0).all()
    starts = np.bincount(model.sample_start(n, rng), minlength=3) / n
    np.testing.assert_allclose(starts, model.start, atol=0.01)
    # Mixed rows in one call, from a sparse model (Shopping-5: reset rows spread over 25 states).
    shop = shopping(5)
    s, a = np.array([0, 26, 3] * 20000), np.array([5, 5, 2] * 20000)
    nxt = shop.sample_next(s, a, rng).reshape(-1, 3)
    assert set(nxt[:, 0].tolist()) == set(range(25)) and (nxt[:, 2] == 5 * 25 + 3).all()
    assert nxt[:, 1].max() < 25


# --- the Bayes filter ---------------------------------------------------------------------


def brute_force_belief(
    model: TabularModel,
    actions: list[int],
    observations: list[int],
    continued: list[bool] | None = None,
) -> np.ndarray:
    """P(s_t | a_0, o_1, ..., a_{t-1}, o_t, and which steps did not end the episode)
    by summing over every state sequence."""
    T, O = model.dense_transitions(), model.O
    continued = [True] * len(actions) if continued is None else continued
    weight = np.zeros(model.num_states)
    for path in itertools.product(range(model.num_states), repeat=len(actions) + 1):
        p = model.start[path[0]]
        for k, (a, o) in enumerate(zip(actions, observations)):
            alive = 0.0 if continued[k] and model.terminal(path[k], a) else 1.0
            p *= alive * T[a, path[k], path[k + 1]] * O[a, path[k + 1], o]
        weight[path[-1]] += p
    return weight / weight.sum()


@pytest.mark.parametrize("seed", [5, 6])
def test_belief_filter_matches_enumeration(seed):
    model = random_model(seed)
    copies, steps = 6, 5
    core = TabularCore(model, copies, belief=True)
    rng = np.random.default_rng(seed)
    core.reset(np.ones(copies, dtype=bool), rng)
    np.testing.assert_array_equal(core.beliefs(), np.tile(model.start, (copies, 1)))
    actions, observations, continued = [], [], []
    for _ in range(steps):
        a = rng.integers(0, 2, copies)
        _, terminated = core.step(a, rng)
        actions.append(a)
        observations.append(core.obs.copy())
        continued.append(~terminated)
        for n in range(copies):
            expected = brute_force_belief(
                model,
                [x[n] for x in actions],
                [x[n] for x in observations],
                [bool(x[n]) for x in continued],
            )
            np.testing.assert_allclose(core.beliefs()[n], expected, rtol=1e-10, atol=1e-14)
    last = [x[0] for x in actions], [x[0] for x in observations], [bool(x[0]) for x in continued]
    b = model.start
    for a, o, c in zip(*last):
        b = model.belief_update(b, a, o, continued=c)
    np.testing.assert_allclose(b, brute_force_belief(model, *last), rtol=1e-10)


def test_belief_update_on_tiger_and_impossible_observations():
    tiger = reference("tiger")
    b = tiger.belief_update(tiger.start, 0, 0)  # listen, hear left
    np.testing.assert_allclose(b, [0.85, 0.15])
    b = tiger.belief_update(b, 0, 0)
    np.testing.assert_allclose(b, [0.85**2, 0.15**2] / np.sum([0.85**2, 0.15**2]))
    # open ends the episode: its reset row is the start distribution
    np.testing.assert_allclose(tiger.belief_update(b, 1, 1, continued=False), [0.5, 0.5])
    with pytest.raises(ValueError, match="ends the episode in every state"):
        tiger.belief_update(b, 1, 1)
    hh = reference("heavenhell_3")
    with pytest.raises(
        ValueError, match=r"observation 'left' has zero probability after action 'N'"
    ):
        hh.belief_update(hh.start, 0, 13)


@pytest.mark.parametrize("name", ["heavenhell_3", "shopping_5.v1", "tiger", "4x3"])
def test_true_state_stays_in_the_belief_support(name):
    model = reference(name)
    env = BatchedEnv(TabularCore(model, 64, belief=True), max_steps=1000, seed=0)
    obs, info = env.reset()
    rng = np.random.default_rng(1)
    rows = np.arange(64)
    for _ in range(150):
        assert (info["belief"][rows, info["state"]] > 0).all()
        np.testing.assert_allclose(info["belief"].sum(axis=1), 1.0)
        obs, reward, terminated, truncated, info = env.step(rng.integers(0, model.num_actions, 64))
        if "_final" in info:
            done = info["_final"]
            assert (info["final_belief"][done, info["final_state"][done]] > 0).all()
            np.testing.assert_array_equal(
                info["belief"][done], np.tile(model.start, (done.sum(), 1))
            )
            assert (obs[done] == model.num_observations).all()


# --- TabularCore through the gymnasium wrappers -------------------------------------------


@pytest.mark.parametrize("belief", [False, True])
def test_single_env_passes_gymnasium_checker(belief):
    env = SingleEnv(TabularCore(reference("heavenhell_3"), 1, belief=belief), max_steps=1000)
    check_env(env, skip_render_check=True)
    assert env.observation_space.n == 16 and env.action_space.n == 4 and env.state_space.n == 28
    obs, info = env.reset(seed=3)
    assert obs == 15 and info["state"] in (0, 14)  # "no observation yet"
    assert ("belief" in info) == belief


def test_core_spaces_and_set_states():
    model = shopping(2)
    core = TabularCore(model, 5, belief=True)
    assert core.default_max_steps == 1000
    assert core.observation_space.n == 9 and core.state_space.n == 16
    np.testing.assert_array_equal(core.belief_support(np.int64(3)), np.arange(16))
    core.reset(np.ones(5, dtype=bool), np.random.default_rng(0))
    core.step(np.array([0, 1, 2, 3, 4]), np.random.default_rng(0))
    core.set_states(np.array([1, 3]), np.array([7, 9]), np.array([10, 10]))
    assert core.states()[[1, 3]].tolist() == [7, 9]
    assert core.obs[[1, 3]].tolist() == [8, 8]
    np.testing.assert_array_equal(core.beliefs()[1], np.eye(16)[7])
    with pytest.raises(ValueError, match=r"states must be in \[0, 16\)"):
        core.set_states(np.array([0]), np.array([16]), np.array([0]))


class Episode:
    """Drives a SingleEnv from a chosen hidden state and records what it returns."""

    def __init__(self, env: SingleEnv, state: int):
        env.reset(seed=0)
        env.set_state(state)
        self.env, self.rewards, self.terminated = env, [], []

    def run(self, actions: list[int]) -> int:
        """Take ``actions``; return the last observation."""
        for a in actions:
            obs, r, terminated, truncated, _ = self.env.step(a)
            assert not truncated
            self.rewards.append(r)
            self.terminated.append(terminated)
        return obs


@pytest.mark.parametrize(
    "source, n", [("heavenhell_3", 3), ("heavenhell_4", 4), ("gen", 2), ("gen", 5)]
)
def test_heavenhell_scripted_optimal_play(source, n):
    model = heavenhell(n) if source == "gen" else reference(source)
    env = SingleEnv(TabularCore(model, 1), max_steps=1000)
    N, S, E, W = range(4)
    priest = 4 * n + 1
    for side in (0, 1):
        for trust_priest in (True, False):
            episode = Episode(env, side * (4 * n + 2))
            obs = episode.run([S] + [E] * n)
            assert obs == priest + side  # 13/14 for HH-3, 17/18 for HH-4
            heaven_is_left = (obs == priest) == trust_priest
            episode.run([W] * n + [N] * (n + 1) + [W if heaven_is_left else E] * n + [N])
            assert len(episode.rewards) == 4 * n + 3 == {3: 15, 4: 19}.get(n, 4 * n + 3)
            assert episode.rewards[-1] == (1.0 if trust_priest else -1.0)
            assert not any(episode.rewards[:-1]) and episode.terminated[-1]
            assert not any(episode.terminated[:-1])


def test_truncation_at_max_steps():
    env = SingleEnv(TabularCore(heavenhell(3), 1), max_steps=5)
    env.reset(seed=0)
    for step in range(5):
        _, r, terminated, truncated, _ = env.step(0)  # N until the junction, then in place
        assert r == 0.0 and not terminated and truncated == (step == 4)


@pytest.mark.parametrize(
    "source, n, mean, discounted",
    [
        ("shopping_5.v1", 5, 4.0, 3.6300),
        ("shopping_6.v1", 6, 3.0, 2.5933),
        ("gen", 3, 6.0, None),
    ],
)
def test_shopping_query_first_policy(source, n, mean, discounted):
    model = shopping(n) if source == "gen" else reference(source)
    env = SingleEnv(TabularCore(model, 1), max_steps=1000)
    query, right, up, buy = 0, 2, 3, 5
    returns, discounted_returns, lengths = [], [], []
    for item in range(n * n):  # every start state, each with probability 1 / n^2
        assert model.start[item] == pytest.approx(1 / n**2)
        env.reset(seed=0)
        env.set_state(item)
        obs, r, terminated, _, _ = env.step(query)
        assert obs == n * n + item and r == -2.0 and not terminated  # check 4: query
        ix, iy = divmod(int(obs) - n * n, n)
        rewards = [r]
        for a in [right] * ix + [up] * iy:
            obs, r, terminated, _, _ = env.step(a)
            assert r == -1.0 and not terminated
            rewards.append(r)
        obs, r, terminated, _, _ = env.step(buy)
        assert terminated and r == 10.0
        rewards.append(r)
        returns.append(sum(rewards))
        discounted_returns.append(sum(0.99**t * x for t, x in enumerate(rewards)))
        lengths.append(len(rewards))
    assert np.mean(returns) == pytest.approx(mean)
    assert np.mean(lengths) == pytest.approx(n + 1)
    if discounted is not None:
        assert np.mean(discounted_returns) == pytest.approx(discounted, abs=5e-5)


def test_belief_conditions_on_the_episode_continuing():
    """A buy that does not end Shopping proves the item is elsewhere (the filter must use it)."""
    from envs.generators import shopping

    model = shopping(3)
    buy = 5
    b = model.belief_update(model.start, buy, 0)  # agent at (0, 0) observes its own cell
    item_here = [s for s in range(model.num_states) if model.terminal(s, buy)]
    assert b[item_here].sum() == 0.0
    assert np.isclose(b.sum(), 1.0) and np.isclose(b.max(), 1 / 8)
    plain = model.belief_update(model.start, buy, 0, continued=False)
    assert plain[item_here].sum() > 0
