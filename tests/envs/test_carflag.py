"""Car-Flag: constants, dynamics, observation band, beliefs, set_states and the gym faces."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from envs.carflag import FORCES, CarFlagCore
from envs.core import BatchedEnv, SingleEnv

LEFT, STAY, RIGHT = 0, 3, 6


def one_copy(x: float, v: float, heaven: int, belief: bool = False) -> CarFlagCore:
    core = CarFlagCore(1, belief=belief)
    core.set_states(np.array([0]), np.array([[x, v, heaven]], dtype=np.float32), np.array([0]))
    return core


def step_one(core: CarFlagCore, action: int) -> tuple[float, bool]:
    reward, terminated = core.step(np.array([action]), np.random.default_rng(0))
    return float(reward[0]), bool(terminated[0])


def test_spaces_and_constants():
    core = CarFlagCore(3)
    np.testing.assert_array_equal(FORCES, np.linspace(-1, 1, 7))
    assert core.action_space.n == 7
    for space in (core.observation_space, core.state_space):
        assert space.dtype == np.float32
        np.testing.assert_array_equal(space.low, np.float32([-1.1, -0.07, -1]))
        np.testing.assert_array_equal(space.high, np.float32([1.1, 0.07, 1]))
    assert core.default_max_steps == 1000


def test_start_distribution():
    env = BatchedEnv(CarFlagCore(20000), seed=0)
    obs, info = env.reset()
    state = info["state"]
    assert state.dtype == np.float32 and state.shape == (20000, 3)
    assert np.isin(state[:, 2], (-1.0, 1.0)).all()
    assert abs((state[:, 2] > 0).mean() - 0.5) < 0.02
    x = state[:, 0]
    assert x.min() >= -0.2 and x.max() <= 0.2
    assert abs(x.mean()) < 0.005 and abs(x.std() - 0.4 / np.sqrt(12)) < 0.003
    assert (state[:, 1] == 0).all()
    # Nobody starts in the priest's band, so no start observation shows the side.
    np.testing.assert_array_equal(obs[:, :2], state[:, :2])
    assert (obs[:, 2] == 0).all()


@pytest.mark.parametrize("action", range(7))
def test_one_step_from_rest_applies_the_force(action):
    core = one_copy(0.0, 0.0, 1)
    reward, terminated = step_one(core, action)
    speed = 0.0015 * FORCES[action]
    assert core.v[0] == speed and core.x[0] == speed
    assert reward == 0.0 and not terminated


def test_speed_and_position_clipping_and_left_wall():
    core = one_copy(0.0, 0.0695, 1)
    step_one(core, RIGHT)
    assert core.v[0] == 0.07
    # Clipping the position to 1.1 ends the episode at heaven's side.
    core = one_copy(1.09, 0.07, 1)
    reward, terminated = step_one(core, RIGHT)
    assert core.x[0] == 1.1 and terminated and reward == 1.0
    # Pinned at -1.1 while moving left: the speed is zeroed (and hell ends the episode).
    core = one_copy(-1.08, -0.07, 1)
    reward, terminated = step_one(core, LEFT)
    assert core.x[0] == -1.1 and core.v[0] == 0.0 and terminated and reward == -1.0


@pytest.mark.parametrize("heaven", [-1, 1])
@pytest.mark.parametrize("end", [-1, 1])
def test_ends_pay_plus_or_minus_one(heaven, end):
    core = one_copy(end * 0.99, end * 0.02, heaven)
    reward, terminated = step_one(core, STAY)
    assert terminated and reward == (1.0 if end == heaven else -1.0)
    core = one_copy(end * 0.97, end * 0.02, heaven)
    assert step_one(core, STAY) == (0.0, False)


@pytest.mark.parametrize(
    "x, shown",
    [(0.2999, False), (0.3, True), (0.5, True), (0.7, True), (0.7001, False), (-0.5, False)],
)
def test_direction_only_in_the_band(x, shown):
    for heaven in (-1, 1):
        core = one_copy(x, 0.0, heaven)
        assert core.obs[0, 2] == (heaven if shown else 0)


@pytest.mark.parametrize("x", [0.3, 0.7])
def test_band_edges_are_inside(x):
    # Exact float64 edges are not float32-representable, so set the internal position directly.
    core = one_copy(0.0, 0.0, -1)
    core.x[:] = x
    step_one(core, STAY)
    assert core.x[0] == x and core.obs[0, 2] == -1


def test_rollouts_direction_band_terminal_rewards_and_bounds():
    """Random-ish driving: every step obeys the band rule, the end rule and the spaces."""
    n = 512
    env = BatchedEnv(CarFlagCore(n), max_steps=1000, seed=1)
    obs, info = env.reset()
    rng = np.random.default_rng(2)
    # Each copy has a preferred direction so that cars reach the band and both ends.
    bias = rng.choice([LEFT, RIGHT], size=n)
    ends = 0
    for _ in range(300):
        actions = np.where(rng.random(n) < 0.8, bias, rng.integers(0, 7, size=n))
        obs, rewards, terminated, truncated, info = env.step(actions)
        assert not truncated.any()
        final_obs = info.get("final_obs", obs)
        final_state = info.get("final_state", info["state"])
        for o, s in ((obs, info["state"]), (final_obs, final_state)):
            assert env.observation_space.contains(o) and env.state_space.contains(s)
            in_band = (o[:, 0] >= np.float32(0.3)) & (o[:, 0] <= np.float32(0.7))
            np.testing.assert_array_equal(o[:, 2] != 0, in_band)
            np.testing.assert_array_equal(o[in_band, 2], s[in_band, 2])
        at_end = np.abs(final_state[:, 0]) >= 1.0
        np.testing.assert_array_equal(terminated, at_end)
        np.testing.assert_array_equal(
            rewards, np.where(at_end, np.sign(final_state[:, 0]) * final_state[:, 2], 0.0)
        )
        ends += terminated.sum()
    assert ends > n


def scripted_episode(seed: int) -> tuple[float, int, int, int]:
    """Go right until the side is shown, then drive to heaven: (return, length, heaven, seen at)."""
    env = SingleEnv(CarFlagCore(1), max_steps=1000)
    obs, info = env.reset(seed=seed)
    side, seen_at, total, length = 0, -1, 0.0, 0
    done = False
    while not done:
        if side == 0 and obs[2] != 0:
            side, seen_at = int(obs[2]), length
        action = RIGHT if side >= 0 else LEFT
        obs, reward, terminated, truncated, info = env.step(action)
        total += reward
        length += 1
        done = terminated or truncated
    return total, length, int(env.state[2]), seen_at


def test_scripted_policy_matches_the_measured_lengths():
    lengths = {-1: [], 1: []}
    seen = []
    seed = 0
    while min(len(v) for v in lengths.values()) < 50:
        total, length, heaven, seen_at = scripted_episode(seed)
        assert total == 1.0
        lengths[heaven].append(length)
        seen.append(seen_at)
        seed += 1
    assert 33 <= min(lengths[1]) and max(lengths[1]) <= 40
    assert 67 <= min(lengths[-1]) and max(lengths[-1]) <= 101
    # In the reference code the side is first seen around step 19.
    assert 15 <= np.mean(seen) <= 23


def test_belief_before_and_after_the_band():
    env = SingleEnv(CarFlagCore(1, belief=True), max_steps=1000)
    for seed in range(10):
        obs, info = env.reset(seed=seed)
        np.testing.assert_array_equal(info["belief"], [0.5, 0.5])
        heaven = info["state"][2]
        seen = False
        # Drive right through the band and on: once seen, the side stays known outside the band.
        while True:
            obs, _, terminated, truncated, info = env.step(RIGHT)
            seen |= obs[2] != 0
            support = env.belief_support(info["state"])
            assert support.dtype == np.float32
            np.testing.assert_array_equal(support[:, :2], np.stack([info["state"][:2]] * 2))
            np.testing.assert_array_equal(support[:, 2], [-1.0, 1.0])
            true_row = int(heaven > 0)
            np.testing.assert_array_equal(support[true_row], info["state"])
            if seen:
                np.testing.assert_array_equal(info["belief"], [heaven < 0, heaven > 0])
            else:
                np.testing.assert_array_equal(info["belief"], [0.5, 0.5])
            if terminated or truncated:
                break
        assert seen and obs[2] == 0


def test_set_states_round_trip_and_belief():
    env = BatchedEnv(CarFlagCore(64, belief=True), seed=3)
    env.reset()
    rng = np.random.default_rng(4)
    for _ in range(25):
        env.step(rng.integers(0, 7, size=64))
    states = env.core.states()
    other = CarFlagCore(64, belief=True)
    other.reset(np.ones(64, dtype=bool), np.random.default_rng(5))
    other.set_states(np.arange(64), states, np.full(64, 25))
    np.testing.assert_array_equal(other.states(), states)
    point_mass = np.stack([states[:, 2] < 0, states[:, 2] > 0], axis=1)
    np.testing.assert_array_equal(other.beliefs(), point_mass)
    in_band = (other.x >= 0.3) & (other.x <= 0.7)
    np.testing.assert_array_equal(other.obs[:, 2], np.where(in_band, states[:, 2], 0))
    # The same future under the same actions, up to the float32 rounding of the copied state.
    original = env.core
    alive = np.ones(64, dtype=bool)
    for _ in range(200):
        actions = rng.integers(0, 7, size=64)
        r1, t1 = original.step(actions, np.random.default_rng(0))
        r2, t2 = other.step(actions, np.random.default_rng(1))
        np.testing.assert_array_equal(r1[alive], r2[alive])
        np.testing.assert_array_equal(t1[alive], t2[alive])
        np.testing.assert_allclose(original.states()[alive], other.states()[alive], atol=1e-6)
        alive &= ~t1
    assert not alive.all()


def test_set_states_only_touches_the_given_copies_and_validates():
    core = CarFlagCore(4)
    core.reset(np.ones(4, dtype=bool), np.random.default_rng(0))
    before = core.states()
    core.set_states(np.array([2]), np.array([[0.5, 0.01, -1]], dtype=np.float32), np.array([7]))
    after = core.states()
    np.testing.assert_array_equal(after[[0, 1, 3]], before[[0, 1, 3]])
    np.testing.assert_array_equal(after[2], np.float32([0.5, 0.01, -1]))
    assert core.obs[2, 2] == -1
    with pytest.raises(ValueError):
        core.set_states(np.array([0]), np.array([[0.0, 0.0, 0.0]]), np.array([0]))
    with pytest.raises(ValueError):
        core.set_states(np.array([0]), np.array([[0.0, 0.08, 1.0]]), np.array([0]))


def test_check_env():
    check_env(SingleEnv(CarFlagCore(1), max_steps=1000), skip_render_check=True)
    check_env(SingleEnv(CarFlagCore(1, belief=True), max_steps=1000), skip_render_check=True)


def test_batched_steps_equal_single_cores():
    n = 16
    batched = CarFlagCore(n, belief=True)
    batched.reset(np.ones(n, dtype=bool), np.random.default_rng(0))
    # Round the start to float32 so that the single copies can be put in the very same state.
    start = batched.states()
    batched.set_states(np.arange(n), start, np.zeros(n, dtype=np.int64))
    singles = []
    for i in range(n):
        single = CarFlagCore(1, belief=True)
        single.set_states(np.array([0]), start[i : i + 1], np.array([0]))
        singles.append(single)
    rng = np.random.default_rng(1)
    bias = rng.choice([LEFT, RIGHT], size=n)
    for _ in range(150):
        actions = np.where(rng.random(n) < 0.7, bias, rng.integers(0, 7, size=n))
        rewards, terminated = batched.step(actions, rng)
        for i, single in enumerate(singles):
            r, t = single.step(actions[i : i + 1], rng)
            assert r[0] == rewards[i] and t[0] == terminated[i]
            np.testing.assert_array_equal(single.obs[0], batched.obs[i])
            np.testing.assert_array_equal(single.states()[0], batched.states()[i])
            np.testing.assert_array_equal(single.beliefs()[0], batched.beliefs()[i])


def test_batched_env_autoresets_and_truncates():
    env = BatchedEnv(CarFlagCore(8), max_steps=CarFlagCore.default_max_steps, seed=0)
    obs, _ = env.reset()
    for _ in range(1000):
        obs, _, terminated, truncated, info = env.step(np.full(8, STAY))
    # Standing still never ends an episode: all eight are cut at 1000 steps and restarted.
    assert truncated.all() and not terminated.any()
    assert (np.abs(info["state"][:, 0]) <= 0.2).all() and (info["state"][:, 1] == 0).all()
    assert (info["final_state"][:, 1] == 0).all()
