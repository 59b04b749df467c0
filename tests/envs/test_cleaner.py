"""Cleaner: map, encodings, rewards, horizon, set_states and the gym faces."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from envs.cleaner import WALLS, CleanerCore
from envs.core import BatchedEnv, SingleEnv

# The map as the reference code has it, top row first.
SPEC_MAP = """
#############
#.#.....#...#
#.###.###.###
#...#.......#
###.#####.#.#
#.........#.#
#.#######.#.#
#.......#.#.#
#####.#.#####
#.....#.....#
#.#####.###.#
#.#.......#.#
#############
""".split()
UP, DOWN, LEFT, RIGHT = range(4)
DELTA = {UP: (-1, 0), DOWN: (1, 0), LEFT: (0, -1), RIGHT: (0, 1)}
# Observation cell patterns: wall, clean, dirty, teammate, self.
W, C, D, M, S = [0, 0, 0], [1, 1, 1], [0, 1, 0], [0, 0, 1], [1, 0, 0]


def joint(robot0: int, robot1: int) -> int:
    return robot0 * 4 + robot1


def windows(obs: np.ndarray) -> np.ndarray:
    """The two robots' windows as (robot, 9 cells, 3 channels)."""
    return np.asarray(obs).reshape(2, 9, 3)


def reference_obs(dirt: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """The observation written out cell by cell, straight from the env's definition
    (docs/envs.md)."""
    out = []
    for robot in range(2):
        r, c = pos[robot]
        mate = tuple(pos[1 - robot])
        for i in range(3):
            for j in range(3):
                cell = (r + i - 1, c + j - 1)
                if i == 1 and j == 1:
                    out += S
                elif cell == mate:
                    out += M
                elif SPEC_MAP[cell[0]][cell[1]] == "#":
                    out += W
                else:
                    out += D if dirt[cell] else C
    return np.array(out, dtype=np.float32)


def reference_state(dirt: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """The one-hot state written out cell by cell: clean, wall, dirty, robot 0, robot 1."""
    grid = np.zeros((13, 13, 5), dtype=np.float32)
    for r in range(13):
        for c in range(13):
            grid[r, c, 1 if SPEC_MAP[r][c] == "#" else (2 if dirt[r, c] else 0)] = 1
    grid[pos[0][0], pos[0][1], 3] = 1
    grid[pos[1][0], pos[1][1], 4] = 1
    return grid.reshape(-1)


def fresh_single(**kwargs) -> SingleEnv:
    env = SingleEnv(CleanerCore(1, **kwargs), max_steps=None)
    env.reset(seed=0)
    return env


def test_map_and_spaces():
    np.testing.assert_array_equal(WALLS, np.array([[ch == "#" for ch in row] for row in SPEC_MAP]))
    assert WALLS.sum() == 98 and (~WALLS).sum() == 71
    core = CleanerCore(2)
    assert core.action_space.n == 16
    assert core.observation_space.shape == (54,) and core.state_space.shape == (845,)
    assert CleanerCore(1, time_in_state=True).state_space.shape == (846,)
    assert core.default_max_steps is None


def test_reset():
    env = SingleEnv(CleanerCore(1), max_steps=None)
    obs, info = env.reset(seed=0)
    core = env.core
    assert core.dirt[0].sum() == 71 and (core.dirt[0] == ~WALLS).all()
    np.testing.assert_array_equal(core.pos[0], [[1, 1], [1, 1]])
    state = info["state"]
    assert obs.shape == (54,) and obs.dtype == np.float32 and env.observation_space.contains(obs)
    assert state.shape == (845,) and state.sum() == 171 and env.state_space.contains(state)
    grid = state.reshape(13, 13, 5)
    assert grid[..., 1].sum() == 98 and grid[..., 2].sum() == 71 and grid[..., 0].sum() == 0
    assert grid[1, 1, 3] == 1 and grid[1, 1, 4] == 1 and grid[..., 3:].sum() == 2
    # At (1,1) only the cell below is free; the teammate shares the centre, which shows "self".
    expected = W + W + W + W + S + W + W + D + W
    np.testing.assert_array_equal(obs, expected + expected)


def test_obs_encoding_hand_checked():
    env = fresh_single()
    obs, reward, *_ = env.step(joint(DOWN, UP))
    # Robot 0 at (2,1) cleaned it, robot 1 stayed at (1,1) and cleaned that: both pay.
    assert reward == 2.0
    np.testing.assert_array_equal(windows(obs)[0], [W, M, W, W, S, W, W, D, D])
    np.testing.assert_array_equal(windows(obs)[1], [W, W, W, W, S, W, W, M, W])
    for action in (joint(DOWN, LEFT), joint(RIGHT, LEFT), joint(RIGHT, LEFT)):
        obs, *_ = env.step(action)
    # Robot 0 at (3,3): its left neighbour was cleaned on the way, the cell below is dirty.
    np.testing.assert_array_equal(windows(obs)[0], [W, W, W, C, S, W, W, D, W])
    np.testing.assert_array_equal(windows(obs)[1], [W, W, W, W, S, W, W, C, W])


def test_rewards_and_shared_cell_cleaned_once():
    env = fresh_single()
    # Both stay at the dirty start cell: robot 0 cleans it, robot 1 finds it clean.
    assert env.step(joint(UP, UP))[1] == 1.0
    assert env.step(joint(UP, LEFT))[1] == 0.0
    obs, reward, *_ = env.step(joint(DOWN, DOWN))
    assert reward == 1.0
    np.testing.assert_array_equal(env.core.pos[0], [[2, 1], [2, 1]])
    # Sharing a cell, each robot's centre shows itself, not the teammate.
    np.testing.assert_array_equal(windows(obs)[0], [W, C, W, W, S, W, W, D, D])
    np.testing.assert_array_equal(windows(obs)[1], windows(obs)[0])


def test_known_sequence_return():
    env = fresh_single()
    # Robot 0: down, down, right, right, right (blocked at (3,3)), down; robot 1 bumps its wall.
    moves = [DOWN, DOWN, RIGHT, RIGHT, RIGHT, DOWN]
    rewards = [env.step(joint(m, LEFT))[1] for m in moves]
    assert rewards == [2.0, 1.0, 1.0, 1.0, 0.0, 1.0]
    np.testing.assert_array_equal(env.core.pos[0], [[4, 3], [1, 1]])
    assert env.core.dirt[0].sum() == 71 - 6


def test_exactly_200_steps():
    env = fresh_single()
    rng = np.random.default_rng(0)
    for t in range(1, 201):
        _, _, terminated, truncated, _ = env.step(int(rng.integers(16)))
        assert terminated == (t == 200) and not truncated
    with pytest.raises(RuntimeError):
        env.step(0)
    batched = BatchedEnv(CleanerCore(8), max_steps=None, seed=0)
    batched.reset()
    ends = [t for t in range(1, 401) if batched.step(rng.integers(0, 16, size=8))[2].all()]
    assert ends == [200, 400]


def tour_actions() -> list[int]:
    """Robot 0's depth-first walk over the maze (a tree) from (1,1); robot 1 stands still."""
    actions: list[int] = []
    seen = {(1, 1)}

    def visit(cell: tuple[int, int]) -> None:
        for move, (dr, dc) in DELTA.items():
            nxt = (cell[0] + dr, cell[1] + dc)
            if SPEC_MAP[nxt[0]][nxt[1]] == "." and nxt not in seen:
                seen.add(nxt)
                back = {UP: DOWN, DOWN: UP, LEFT: RIGHT, RIGHT: LEFT}[move]
                actions.append(joint(move, UP))
                visit(nxt)
                actions.append(joint(back, UP))

    visit((1, 1))
    return actions


def test_return_is_at_most_71_and_reachable():
    actions = tour_actions()
    assert len(actions) == 2 * 70
    env = fresh_single()
    total = sum(env.step(a)[1] for a in actions)
    total += sum(env.step(joint(UP, UP))[1] for _ in range(200 - len(actions)))
    assert total == 71.0 and env.core.dirt.sum() == 0
    # Random play: every return equals the dirt removed, so never above 71.
    n = 512
    batched = BatchedEnv(CleanerCore(n), max_steps=None, seed=0)
    batched.reset()
    rng = np.random.default_rng(1)
    returns = np.zeros(n)
    for _ in range(200):
        _, rewards, terminated, _, info = batched.step(rng.integers(0, 16, size=n))
        assert np.isin(rewards, (0.0, 1.0, 2.0)).all()
        returns += rewards
    assert terminated.all()
    dirty_left = info["final_state"].reshape(n, 169, 5)[:, :, 2].sum(axis=1)
    np.testing.assert_array_equal(returns, 71 - dirty_left)
    # One uniformly random episode of the reference code cleaned 26 cells.
    assert returns.max() <= 71 and 15 <= returns.mean() <= 30


def test_obs_and_state_match_the_spec_encoding_along_random_rollouts():
    n = 32
    env = BatchedEnv(CleanerCore(n), max_steps=None, seed=0)
    obs, info = env.reset()
    rng = np.random.default_rng(2)
    for _ in range(120):
        obs, _, _, _, info = env.step(rng.integers(0, 16, size=n))
        core = env.core
        for i in range(n):
            np.testing.assert_array_equal(obs[i], reference_obs(core.dirt[i], core.pos[i]))
            np.testing.assert_array_equal(
                info["state"][i], reference_state(core.dirt[i], core.pos[i])
            )


def test_time_in_state():
    env = SingleEnv(CleanerCore(1, time_in_state=True), max_steps=None)
    _, info = env.reset(seed=0)
    assert info["state"].shape == (846,) and info["state"][-1] == 0.0
    for t in range(1, 201):
        _, _, terminated, _, info = env.step(5)
        assert info["state"][-1] == np.float32(t / 200)
        assert env.state_space.contains(info["state"])
    assert terminated and info["state"][-1] == 1.0
    # elapsed, not the state's time entry, sets the clock.
    env.set_state(info["state"], elapsed_steps=150)
    assert env.state[-1] == np.float32(0.75)
    for _ in range(50):
        terminated = env.step(0)[2]
    assert terminated


def test_beliefs_are_the_point_mass():
    env = SingleEnv(CleanerCore(1, belief=True), max_steps=None)
    _, info = env.reset(seed=0)
    for _ in range(5):
        np.testing.assert_array_equal(info["belief"], [1.0])
        support = env.belief_support(info["state"])
        assert support.shape == (1, 845)
        np.testing.assert_array_equal(support[0], info["state"])
        info = env.step(7)[4]


@pytest.mark.parametrize("time_in_state", [False, True])
def test_set_states_round_trip_and_same_future(time_in_state):
    n = 64
    env = BatchedEnv(CleanerCore(n, time_in_state=time_in_state), max_steps=None, seed=0)
    env.reset()
    rng = np.random.default_rng(3)
    for _ in range(137):
        env.step(rng.integers(0, 16, size=n))
    original = env.core
    states = original.states()
    other = CleanerCore(n, time_in_state=time_in_state)
    other.reset(np.ones(n, dtype=bool), np.random.default_rng(0))
    other.set_states(np.arange(n), states, np.full(n, 137))
    np.testing.assert_array_equal(other.states(), states)
    np.testing.assert_array_equal(other.obs, original.obs)
    for step in range(138, 201):
        actions = rng.integers(0, 16, size=n)
        r1, t1 = original.step(actions, rng)
        r2, t2 = other.step(actions, rng)
        np.testing.assert_array_equal(r1, r2)
        np.testing.assert_array_equal(t1, t2)
        assert t1.all() == (step == 200)
        np.testing.assert_array_equal(original.obs, other.obs)
        np.testing.assert_array_equal(original.states(), other.states())


def test_set_states_touches_only_idx_and_validates():
    core = CleanerCore(3)
    core.reset(np.ones(3, dtype=bool), np.random.default_rng(0))
    core.step(np.array([joint(DOWN, UP)] * 3), np.random.default_rng(0))
    moved = core.states()[0]
    core.reset(np.ones(3, dtype=bool), np.random.default_rng(0))
    start = core.states()
    core.set_states(np.array([1]), moved[None], np.array([1]))
    np.testing.assert_array_equal(core.states()[[0, 2]], start[[0, 2]])
    np.testing.assert_array_equal(core.states()[1], moved)
    np.testing.assert_array_equal(core.t, [0, 1, 0])

    def broken(edit):
        grid = moved.reshape(169, 5).copy()
        edit(grid)
        return grid.reshape(1, -1)

    def robot_on_wall(grid):
        grid[2 * 13 + 1, 3] = 0
        grid[0, 3] = 1

    def two_kinds(grid):
        grid[5 * 13 + 5, 0] = 1

    def wall_removed(grid):
        grid[0, 1] = 0
        grid[0, 0] = 1

    for bad in (broken(robot_on_wall), broken(two_kinds), broken(wall_removed), moved[None, :-1]):
        with pytest.raises(ValueError):
            core.set_states(np.array([0]), bad, np.array([0]))
    with pytest.raises(ValueError):
        core.set_states(np.array([0]), moved[None], np.array([200]))


@pytest.mark.parametrize("kwargs", [{}, {"time_in_state": True}, {"belief": True}])
def test_check_env(kwargs):
    check_env(SingleEnv(CleanerCore(1, **kwargs), max_steps=None), skip_render_check=True)


def test_batched_steps_equal_single_envs():
    n = 64
    batched = BatchedEnv(CleanerCore(n), max_steps=None, seed=0)
    singles = [SingleEnv(CleanerCore(1), max_steps=None) for _ in range(n)]
    obs, info = batched.reset()
    for i, single in enumerate(singles):
        o, inf = single.reset(seed=i)
        np.testing.assert_array_equal(o, obs[i])
        np.testing.assert_array_equal(inf["state"], info["state"][i])
    rng = np.random.default_rng(4)
    for _ in range(410):
        actions = rng.integers(0, 16, size=n)
        obs, rewards, terminated, truncated, info = batched.step(actions)
        assert not truncated.any()
        for i, single in enumerate(singles):
            o, r, term, trunc, inf = single.step(int(actions[i]))
            assert (r, term, trunc) == (rewards[i], terminated[i], False)
            if term:
                np.testing.assert_array_equal(o, info["final_obs"][i])
                np.testing.assert_array_equal(inf["state"], info["final_state"][i])
                o, inf = single.reset()
            np.testing.assert_array_equal(o, obs[i])
            np.testing.assert_array_equal(inf["state"], info["state"][i])
