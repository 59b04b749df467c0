"""Checks every env must pass, run over all built-in names plus a loaded ``.pomdp`` file.

- the gymnasium checker (belief off and on) on ``envs.make`` and on ``gymnasium.make`` of every
  registered id, whose TimeLimit truncates at the registered cap, and ``gymnasium.make_vec``,
  which gives the batched env;
- ``info["state"]`` in ``state_space`` and, with ``belief=True``, a proper belief over
  ``belief_support(state)`` that gives the true state positive probability, at reset and every
  step (terminal steps and the batched ``final_*`` entries included);
- step limits (``max_steps`` truncates, never terminates; Cleaner terminates at 200);
- errors: unknown names, missing ``.pomdp`` files, bad options;
- the batched env against the single env: the same distribution of episode returns and lengths
  under a uniformly random policy (two-sample tests, plus a check that those tests do detect a
  real difference), seeding, ``clone`` and ``set_state``.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from scipy import stats

import envs

POMDPS = Path(__file__).resolve().parents[2].parent / "shared" / "reference" / "pomdps"
TIGER = POMDPS / "tiger.pomdp"

BUILTIN = envs.names()
TIGER_PARAM = pytest.param(
    str(TIGER),
    id="tiger.pomdp",
    marks=pytest.mark.skipif(
        not TIGER.is_file(),
        reason=f"reference model {TIGER} is not available (the shared/ "
        f"folder next to the repository holds it)",
    ),
)
ALL = [*BUILTIN, TIGER_PARAM]
#: The envs whose episodes only end by the step limit or by chance (not Cleaner's fixed 200).
NO_NATURAL_END = [name for name in BUILTIN if name != "cleaner"] + [TIGER_PARAM]
#: Action 0 never ends an episode within a few steps in any env (HH: N, Shopping: query,
#: Car-Flag: full left from near the middle, Cleaner: both up, Tiger: listen).
SAFE_ACTION = 0
#: The significance level of the two-sample tests (seeds are fixed, so the outcome is too; the
#: strict level keeps it robust to a change of seeds).
ALPHA = 1e-3


def is_tiger(name: str) -> bool:
    return name.endswith(".pomdp")


# --- helpers ---------------------------------------------------------------------------------


def support_index(support: np.ndarray, state: np.ndarray) -> int:
    """The position of ``state`` among the candidate states ``support`` (exactly one match)."""
    support, state = np.asarray(support), np.asarray(state)
    rows = support.reshape(len(support), -1)
    matches = np.flatnonzero((rows == state.reshape(1, -1)).all(axis=1))
    assert matches.size == 1, f"state {state!r} appears {matches.size} times in its support"
    return int(matches[0])


def check_state_and_belief(
    env, info: dict, belief: bool, state_key: str = "state", belief_key: str = "belief"
) -> None:
    """The checks of one SingleEnv info dict (``state_key`` may name ``final_state``)."""
    state = info[state_key]
    assert env.state_space.contains(state), f"{state!r} is not in {env.state_space}"
    assert (belief_key in info) == belief
    if belief:
        b = np.asarray(info[belief_key])
        support = env.belief_support(state)
        assert b.shape == (len(support),)
        assert (b >= 0).all()
        assert b.sum() == pytest.approx(1.0, abs=1e-9)
        assert b[support_index(support, state)] > 0


def random_single_episode(env, rng: np.random.Generator, seed: int | None = None):
    """(return, length) of one episode of ``env`` under uniformly random actions."""
    env.reset(seed=seed)
    n_actions = env.action_space.n
    total, length = 0.0, 0
    while True:
        _, reward, terminated, truncated, _ = env.step(int(rng.integers(n_actions)))
        total += reward
        length += 1
        if terminated or truncated:
            return total, length


def single_episodes(name: str, count: int, seed: int, max_steps) -> tuple[np.ndarray, np.ndarray]:
    env = envs.make(name, max_steps=max_steps)
    rng = np.random.default_rng(seed + 1)
    results = [random_single_episode(env, rng, seed=seed if i == 0 else None) for i in range(count)]
    returns, lengths = zip(*results)
    return np.array(returns), np.array(lengths)


def batched_first_episodes(
    name: str, num_envs: int, seed: int, max_steps
) -> tuple[np.ndarray, np.ndarray]:
    """(returns, lengths) of every copy's first episode under uniformly random actions.

    With same-step autoreset the reward of the step that ends an episode belongs to that episode,
    and the copy's later steps belong to its next episode (ignored here).
    """
    env = envs.make_batched(name, num_envs, seed=seed, max_steps=max_steps)
    rng = np.random.default_rng(seed + 1)
    env.reset()
    n_actions = env.single_action_space.n
    returns = np.zeros(num_envs)
    lengths = np.zeros(num_envs, dtype=np.int64)
    running = np.ones(num_envs, dtype=bool)
    t = 0
    while running.any():
        _, rewards, terminated, truncated, info = env.step(rng.integers(n_actions, size=num_envs))
        t += 1
        assert t <= 10_000, "episodes never end"
        returns[running] += rewards[running]
        done = terminated | truncated
        if done.any():
            np.testing.assert_array_equal(info["_final"], done)
        else:
            assert "_final" not in info
        lengths[done & running] = t
        running &= ~done
    return returns, lengths


def two_sample_pvalue(a: np.ndarray, b: np.ndarray) -> float:
    """p-value of "a and b come from the same distribution".

    Few distinct values (e.g. returns in {-1, 0, 1}): a chi-square test of homogeneity over the
    values, with rare neighbouring values pooled until every column has at least 10 counts (the
    KS test is very conservative with so many ties). Otherwise the two-sample KS test.
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    values = np.union1d(a, b)
    if values.size > 12:
        return float(stats.ks_2samp(a, b).pvalue)
    counts = np.array([[np.sum(x == v) for v in values] for x in (a, b)])
    columns, pending = [], np.zeros(2, dtype=np.int64)
    for column in counts.T:
        pending = pending + column
        if pending.sum() >= 10:
            columns.append(pending)
            pending = np.zeros(2, dtype=np.int64)
    if pending.sum():
        if columns:
            columns[-1] = columns[-1] + pending
        else:
            columns.append(pending)
    if len(columns) < 2:
        return 1.0
    return float(stats.chi2_contingency(np.array(columns).T).pvalue)


# --- gymnasium checker and registration ----------------------------------------------------


@pytest.mark.parametrize("belief", [False, True], ids=["belief_off", "belief_on"])
@pytest.mark.parametrize("name", ALL)
def test_gymnasium_env_checker(name, belief):
    env = envs.make(name, belief=belief)
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert ("belief" in info) == belief


def test_gym_ids_cover_every_builtin_name():
    assert sorted(envs.GYM_IDS) == sorted(BUILTIN)
    assert len(set(envs.GYM_IDS.values())) == len(BUILTIN)
    assert all(
        gym_id.startswith("gradvar/") and gym_id.endswith("-v0") for gym_id in envs.GYM_IDS.values()
    )


@pytest.mark.parametrize("name", BUILTIN)
def test_gymnasium_make(name):
    gym_id = envs.GYM_IDS[name]
    env = gym.make(gym_id)  # wrapped in gymnasium's passive checker and order enforcer
    assert env.spec.id == gym_id
    direct = envs.make(name)
    assert isinstance(env.unwrapped, envs.SingleEnv)
    assert env.observation_space == direct.observation_space
    assert env.action_space == direct.action_space
    assert env.unwrapped.state_space == direct.state_space
    # The cap is gymnasium's TimeLimit, registered from the registry; the env has none inside.
    assert env.spec.max_episode_steps == direct.max_steps == envs.REGISTRY[name].max_episode_steps
    assert env.unwrapped.max_steps is None
    assert isinstance(env, gym.wrappers.TimeLimit) == (direct.max_steps is not None)
    # The same seed and actions give the same steps as envs.make.
    obs, info = env.reset(seed=4)
    obs2, info2 = direct.reset(seed=4)
    np.testing.assert_array_equal(obs, obs2)
    np.testing.assert_array_equal(info["state"], info2["state"])
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = int(rng.integers(env.action_space.n))
        out, out2 = env.step(a), direct.step(a)
        np.testing.assert_array_equal(out[0], out2[0])
        assert out[1:4] == out2[1:4]
        np.testing.assert_array_equal(out[4]["state"], out2[4]["state"])
        if out[2] or out[3]:
            env.reset()
            direct.reset()
    # Options reach the env through gymnasium.make as well.
    limited = gym.make(gym_id, max_steps=3, belief=True)
    _, info = limited.reset(seed=0)
    assert "belief" in info
    truncated = [limited.step(SAFE_ACTION)[3] for _ in range(3)]
    assert truncated == [False, False, True]


@pytest.mark.filterwarnings("ignore:.*is different from the unwrapped version")
@pytest.mark.parametrize("belief", [False, True], ids=["belief_off", "belief_on"])
@pytest.mark.parametrize("name", BUILTIN)
def test_gymnasium_make_passes_the_env_checker(name, belief):
    # The whole stack gymnasium.make builds (TimeLimit included), not just the unwrapped env.
    env = gym.make(envs.GYM_IDS[name], belief=belief)
    check_env(env, skip_render_check=True)
    assert ("belief" in env.reset(seed=0)[1]) == belief


#: An action that keeps each capped env going forever: HH's N stops at the junction, Shopping's
#: query, Car-Flag's zero force leaves the car at rest.
IDLE_ACTION = {
    "heavenhell-3": 0,
    "heavenhell-4": 0,
    "shopping-5": 0,
    "shopping-6": 0,
    "car-flag": 3,
}


@pytest.mark.parametrize("name", sorted(IDLE_ACTION))
def test_gymnasium_time_limit_truncates_at_the_registered_cap(name):
    cap = envs.REGISTRY[name].max_episode_steps
    assert cap == 1000
    for limit, kwargs in [(cap, {}), (7, {"max_episode_steps": 7})]:
        env = gym.make(envs.GYM_IDS[name], **kwargs)
        env.reset(seed=0)
        flags = [env.step(IDLE_ACTION[name])[2:4] for _ in range(limit)]
        assert flags[-1] == (False, True), (name, limit)
        assert set(flags[:-1]) == {(False, False)}, (name, limit)
    if name == "heavenhell-3":  # a longer limit is not cut short by a cap inside the env
        env = gym.make(envs.GYM_IDS[name], max_episode_steps=cap + 5)
        env.reset(seed=0)
        assert [env.step(0)[3] for _ in range(cap + 5)] == [False] * (cap + 4) + [True]


def test_gymnasium_make_cleaner_has_no_cap_and_ends_at_its_horizon():
    env = gym.make("gradvar/Cleaner-v0")
    assert env.spec.max_episode_steps is None
    assert not any(
        isinstance(layer, gym.wrappers.TimeLimit) for layer in (env, env.env, env.env.env)
    )
    env.reset(seed=0)
    horizon = envs.REGISTRY["cleaner"].horizon
    flags = [env.step(0)[2:4] for _ in range(horizon)]
    assert flags[-1] == (True, False) and set(flags[:-1]) == {(False, False)}


@pytest.mark.parametrize("name", BUILTIN)
def test_gymnasium_make_vec_gives_the_batched_env(name):
    gym_id = envs.GYM_IDS[name]
    vec = gym.make_vec(gym_id, num_envs=8)
    assert type(vec) is envs.BatchedEnv  # the numpy-batched env, not a SyncVectorEnv of copies
    assert vec.num_envs == vec.core.num_envs == 8
    assert vec.max_steps == envs.REGISTRY[name].max_episode_steps
    assert vec.spec.id == gym_id
    direct = envs.make_batched(name, 8)
    assert vec.single_observation_space == direct.single_observation_space
    assert vec.single_action_space == direct.single_action_space
    # The same seed and actions step it exactly as envs.make_batched does.
    obs, info = vec.reset(seed=3)
    obs2, info2 = direct.reset(seed=3)
    np.testing.assert_array_equal(obs, obs2)
    np.testing.assert_array_equal(info["state"], info2["state"])
    assert obs.shape[0] == info["state"].shape[0] == 8
    assert_same(
        record(vec, random_actions(vec, 30, seed=0)),
        record(direct, random_actions(direct, 30, seed=0)),
    )


def test_gymnasium_make_vec_passes_limits_and_options():
    vec = gym.make_vec("gradvar/Shopping-5-v0", num_envs=8, max_episode_steps=5, belief=True)
    _, info = vec.reset(seed=0)
    assert info["belief"].shape == (8, 625)
    truncated = [vec.step(np.zeros(8, dtype=np.int64))[3].all() for _ in range(5)]
    assert truncated == [False] * 4 + [True]
    assert gym.make_vec("gradvar/Shopping-5-v0", num_envs=2, max_episode_steps=-1).max_steps is None
    assert gym.make_vec("gradvar/Cleaner-v0", num_envs=2, time_in_state=True).max_steps is None
    with pytest.raises(ValueError, match="max_episode_steps"):
        gym.make_vec("gradvar/Shopping-5-v0", num_envs=2, max_steps=5)
    with pytest.raises(ValueError, match="bad option.*colour"):
        gym.make_vec("gradvar/Shopping-5-v0", num_envs=2, colour=3)


# --- hidden state and belief ------------------------------------------------------------------


@pytest.mark.parametrize("belief", [False, True], ids=["belief_off", "belief_on"])
@pytest.mark.parametrize("name", ALL)
def test_state_and_belief_at_every_step_of_single_env(name, belief):
    # A short step cap makes some episodes end by truncation; the envs with natural ends also
    # end some by termination (checked below), so terminal steps are covered too. Car-Flag's
    # random walk needs a few hundred steps to reach an end.
    cap, steps = (300, 1500) if name == "car-flag" else (60, 400)
    env = envs.make(name, belief=belief, max_steps=cap)
    rng = np.random.default_rng(0)
    ends = {"terminated": 0, "truncated": 0}
    _, info = env.reset(seed=1)
    check_state_and_belief(env, info, belief)
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(int(rng.integers(env.action_space.n)))
        check_state_and_belief(env, info, belief)
        np.testing.assert_array_equal(info["state"], env.state)
        if terminated or truncated:
            ends["terminated" if terminated else "truncated"] += 1
            _, info = env.reset()
            check_state_and_belief(env, info, belief)
    if not is_tiger(name):  # random play opens a door within a few steps
        assert ends["truncated"] > 0
    if name in ("heavenhell-3", "shopping-5", "car-flag") or is_tiger(name):
        assert ends["terminated"] > 0  # random play reaches an end within the cap


@pytest.mark.parametrize("name", ALL)
def test_state_and_belief_at_every_step_of_batched_env(name):
    n = 64
    env = envs.make_batched(name, n, seed=2, belief=True, max_steps=60)
    rng = np.random.default_rng(3)
    single_state_space = env.single_state_space

    def check(states: np.ndarray, beliefs: np.ndarray, rows: np.ndarray) -> None:
        assert len(states) == len(beliefs) == n
        for i in rows:
            assert single_state_space.contains(states[i])
            support = env.belief_support(states[i])
            assert beliefs[i].shape == (len(support),)
            assert beliefs[i].sum() == pytest.approx(1.0, abs=1e-9)
            assert beliefs[i][support_index(support, states[i])] > 0

    _, info = env.reset()
    assert env.state_space.contains(info["state"])
    check(info["state"], info["belief"], range(n))
    finals = 0
    for _ in range(90):
        _, _, terminated, truncated, info = env.step(
            rng.integers(env.single_action_space.n, size=n)
        )
        assert env.state_space.contains(info["state"])
        check(info["state"], info["belief"], range(n))
        if "_final" in info:
            done = np.flatnonzero(info["_final"])
            finals += done.size
            check(info["final_state"], info["final_belief"], done)
    assert finals >= n  # every copy was cut at step 60 at the latest


# --- step limits ------------------------------------------------------------------------------


@pytest.mark.parametrize("name", NO_NATURAL_END)
def test_max_steps_truncates_and_never_terminates(name):
    env = envs.make(name, max_steps=5)
    env.reset(seed=0)
    flags = [env.step(SAFE_ACTION)[2:4] for _ in range(5)]
    assert flags == [(False, False)] * 4 + [(False, True)]
    with pytest.raises(RuntimeError):
        env.step(SAFE_ACTION)  # the episode is over until reset
    env.reset()
    assert [env.step(SAFE_ACTION)[3] for _ in range(5)] == [False] * 4 + [True]

    batched = envs.make_batched(name, 8, seed=0, max_steps=5)
    batched.reset()
    for step in range(1, 6):
        _, _, terminated, truncated, info = batched.step(np.full(8, SAFE_ACTION))
        assert not terminated.any()
        assert truncated.all() == (step == 5) and truncated.any() == (step == 5)
    assert info["_final"].all() and (batched.elapsed_steps == 0).all()


@pytest.mark.parametrize("name", NO_NATURAL_END)
def test_default_limit_is_the_reference_1000_steps(name):
    env = envs.make(name)
    assert env.max_steps == 1000
    assert envs.make(name, max_steps=None).max_steps is None
    if name == "heavenhell-3":  # N forever: stuck at the junction, cut exactly at 1000
        env.reset(seed=0)
        flags = [env.step(0)[2:4] for _ in range(1000)]
        assert flags[-1] == (False, True) and set(flags[:-1]) == {(False, False)}


def test_cleaner_terminates_at_200_whatever_the_limit():
    for max_steps, ends_at, how in [
        ("default", 200, "terminated"),
        (None, 200, "terminated"),
        (300, 200, "terminated"),
        (200, 200, "terminated"),
        (5, 5, "truncated"),
    ]:
        kwargs = {} if max_steps == "default" else {"max_steps": max_steps}
        env = envs.make("cleaner", **kwargs)
        env.reset(seed=0)
        rng = np.random.default_rng(0)
        for step in range(1, ends_at + 1):
            _, _, terminated, truncated, _ = env.step(int(rng.integers(16)))
            if step < ends_at:
                assert not (terminated or truncated), (max_steps, step)
        assert (terminated, truncated) == (how == "terminated", how == "truncated"), max_steps
    batched = envs.make_batched("cleaner", 4, seed=0)
    batched.reset()
    for step in range(1, 201):
        _, _, terminated, truncated, info = batched.step(np.arange(4))
        assert terminated.all() == (step == 200) and not truncated.any()
    assert info["_final"].all()


# --- errors -----------------------------------------------------------------------------------


def test_unknown_name_lists_every_valid_name():
    for build in (lambda: envs.make("nope"), lambda: envs.make_batched("nope", 4)):
        with pytest.raises(envs.UnknownEnvError) as caught:
            build()
        message = str(caught.value)
        assert "nope" in message
        for name in BUILTIN:
            assert name in message
        assert ".pomdp" in message
    assert issubclass(envs.UnknownEnvError, ValueError)


def test_missing_pomdp_file_is_a_clear_error(tmp_path):
    path = str(tmp_path / "missing.pomdp")
    with pytest.raises(envs.UnknownEnvError, match="no such .pomdp file") as caught:
        envs.make(path)
    assert path in str(caught.value)
    with pytest.raises(envs.UnknownEnvError, match="no such .pomdp file"):
        envs.make_batched(path, 2)


@pytest.mark.parametrize("name", BUILTIN)
def test_bad_option_is_a_value_error_naming_it(name):
    with pytest.raises(ValueError, match="colour") as caught:
        envs.make(name, colour=3)
    assert name in str(caught.value)
    with pytest.raises(ValueError, match="colour"):
        envs.make_batched(name, 2, colour=3)


@pytest.mark.parametrize("bad", [{"max_steps": 0}, {"max_steps": -3}])
def test_bad_limits_and_sizes_are_rejected(bad):
    with pytest.raises(ValueError, match="max_steps"):
        envs.make("heavenhell-3", **bad)
    with pytest.raises(ValueError, match="max_steps"):
        envs.make_batched("heavenhell-3", 2, **bad)
    with pytest.raises(ValueError, match="num_envs"):
        envs.make_batched("heavenhell-3", 0)


# --- batched vs single: distributions ---------------------------------------------------------

#: Step caps for the random-policy comparison (the same on both sides): random walks in HH,
#: Shopping and Car-Flag take hundreds of steps, so a cap keeps the test fast while leaving
#: plenty of natural ends. Cleaner ends at 200 anyway; Tiger ends after a few steps.
CAPS = {
    "heavenhell-3": 150,
    "heavenhell-4": 150,
    "shopping-5": 100,
    "shopping-6": 100,
    "car-flag": 150,
    "cleaner": None,
}
SINGLE_EPISODES = {"cleaner": 200}  # 200 steps each; 400 for the others


@pytest.mark.parametrize("name", ALL)
def test_batched_and_single_give_the_same_episode_distributions(name):
    cap = CAPS.get(name, "default")
    batched_returns, batched_lengths = batched_first_episodes(name, 256, seed=10, max_steps=cap)
    single_returns, single_lengths = single_episodes(
        name, SINGLE_EPISODES.get(name, 400), seed=20, max_steps=cap
    )
    if name == "cleaner":
        assert (batched_lengths == 200).all() and (single_lengths == 200).all()
    else:
        # The comparison has something to compare: episodes end both ways (or, for Tiger, have
        # several lengths).
        assert np.unique(single_lengths).size > 3
    for what, a, b in [
        ("returns", batched_returns, single_returns),
        ("lengths", batched_lengths, single_lengths),
    ]:
        p = two_sample_pvalue(a, b)
        assert p > ALPHA, (
            f"{name}: batched and single episode {what} differ (p = {p:.2g}; "
            f"means {a.mean():.3f} vs {b.mean():.3f})"
        )


@pytest.mark.parametrize(
    "name, cap, other_cap, what",
    [
        ("heavenhell-3", 150, 120, "lengths"),
        ("shopping-5", 100, 70, "returns"),
        ("car-flag", 150, 100, "returns"),
    ],
)
def test_the_distribution_comparison_detects_a_real_difference(name, cap, other_cap, what):
    batched = batched_first_episodes(name, 256, seed=10, max_steps=cap)
    single = single_episodes(name, 400, seed=20, max_steps=other_cap)
    index = {"returns": 0, "lengths": 1}[what]
    assert two_sample_pvalue(batched[index], single[index]) < 1e-6


def test_two_sample_pvalue_pools_rare_values():
    rng = np.random.default_rng(0)
    a = rng.choice([-1, 0, 1], size=300, p=[0.05, 0.9, 0.05])
    b = rng.choice([-1, 0, 1], size=300, p=[0.05, 0.9, 0.05])
    assert two_sample_pvalue(a, b) > ALPHA
    assert two_sample_pvalue(a, rng.choice([-1, 0, 1], size=300, p=[0.3, 0.4, 0.3])) < 1e-6
    assert two_sample_pvalue(np.zeros(5), np.zeros(7)) == 1.0


# --- batched env: seeding, clone, set_state ---------------------------------------------------


def record(env, actions: np.ndarray) -> list[tuple]:
    """Every output of ``env.step`` over ``actions`` (one row of actions per step)."""
    out = []
    for row in actions:
        obs, rewards, terminated, truncated, info = env.step(row)
        out.append(
            (
                obs,
                rewards,
                terminated,
                truncated,
                {k: np.asarray(v).copy() for k, v in info.items()},
            )
        )
    return out


def assert_same(run_a: list[tuple], run_b: list[tuple]) -> None:
    assert len(run_a) == len(run_b)
    for step, (a, b) in enumerate(zip(run_a, run_b)):
        for x, y in zip(a[:4], b[:4]):
            np.testing.assert_array_equal(x, y, err_msg=f"step {step}")
        assert a[4].keys() == b[4].keys(), f"step {step}"
        for key in a[4]:
            np.testing.assert_array_equal(a[4][key], b[4][key], err_msg=f"step {step}: {key}")


def random_actions(env, steps: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(
        env.single_action_space.n, size=(steps, env.num_envs)
    )


#: A short cap so that 50 steps include autoresets (and hence the final_* entries).
SEED_CAP = 20


@pytest.mark.parametrize("name", ALL)
def test_batched_seeding(name):
    def fresh(seed):
        return envs.make_batched(name, 16, seed=seed, belief=True, max_steps=SEED_CAP)

    a, b, c = fresh(7), fresh(7), fresh(8)
    actions = random_actions(a, 50, seed=0)
    resets = [env.reset() for env in (a, b, c)]
    np.testing.assert_array_equal(resets[0][0], resets[1][0])
    np.testing.assert_array_equal(resets[0][1]["state"], resets[1][1]["state"])
    run_a, run_b, run_c = record(a, actions), record(b, actions), record(c, actions)
    assert_same(run_a, run_b)
    assert any("_final" in step[4] for step in run_a)
    states_a = np.stack([resets[0][1]["state"]] + [step[4]["state"] for step in run_a])
    states_c = np.stack([resets[2][1]["state"]] + [step[4]["state"] for step in run_c])
    if name == "cleaner":  # no randomness besides the actions (docs/envs.md)
        assert_same(run_a, run_c)
    else:
        assert not np.array_equal(states_a, states_c), "different seeds gave the same states"

    # reset(seed=...) restarts the random stream, whatever happened before.
    record(b, random_actions(b, 13, seed=1))
    resets = [a.reset(seed=3), b.reset(seed=3)]
    np.testing.assert_array_equal(resets[0][1]["state"], resets[1][1]["state"])
    assert_same(record(a, actions), record(b, actions))
    # ... and equals a fresh env built with that seed.
    d = fresh(3)
    d.reset()
    c.reset(seed=3)
    assert_same(record(c, actions), record(d, actions))


@pytest.mark.parametrize("name", ALL)
def test_batched_clone_continues_identically_and_independently(name):
    env = envs.make_batched(name, 16, seed=5, belief=True, max_steps=SEED_CAP)
    env.reset()
    record(env, random_actions(env, 17, seed=0))
    twin = env.clone()
    actions = random_actions(env, 50, seed=1)
    # The clone runs first, all the way: had it shared anything with env, env would not then
    # produce the very same steps.
    run_twin = record(twin, actions)
    run_env = record(env, actions)
    assert_same(run_env, run_twin)
    assert any("_final" in step[4] for step in run_env)


@pytest.mark.parametrize("name", ALL)
def test_single_clone_continues_identically(name):
    env = envs.make(name, belief=True, max_steps=SEED_CAP)
    env.reset(seed=5)
    twin = env.clone()
    rng = np.random.default_rng(0)
    actions = [int(a) for a in rng.integers(env.action_space.n, size=15)]
    outputs = []
    for e in (twin, env):
        out = []
        for a in actions:
            obs, r, term, trunc, info = e.step(a)
            out.append(
                (
                    np.asarray(obs).tolist(),
                    r,
                    term,
                    trunc,
                    np.asarray(info["state"]).tolist(),
                    np.asarray(info["belief"]).tolist(),
                )
            )
            if term or trunc:
                break
        outputs.append(out)
    assert outputs[0] == outputs[1]


@pytest.mark.parametrize("name", BUILTIN)
def test_set_state_then_replay_follows_the_source_env(name):
    # Every built-in env is deterministic given the state (until an episode ends: a tabular
    # model's terminal step draws from the start distribution), so a copy put into another copy's
    # state, at its elapsed step, must produce the same rewards, ends and observations. Cleaner's
    # elapsed count matters: its copies reach the 200-step end during the replay.
    n, warmup, replay = 32, 170, 45
    source = envs.make_batched(name, n, seed=0)
    target = envs.make_batched(name, n, seed=99)
    source.reset()
    target.reset()
    _, _, _, _, info = record(source, random_actions(source, warmup, seed=1))[-1]
    target.set_state(info["state"], source.elapsed_steps.copy())
    np.testing.assert_array_equal(target.elapsed_steps, source.elapsed_steps)
    np.testing.assert_allclose(target.core.states(), info["state"], atol=1e-7)
    running = np.ones(n, dtype=bool)
    ended = 0
    for row in random_actions(source, replay, seed=2):
        out_s, out_t = source.step(row), target.step(row)
        rows = np.flatnonzero(running)
        for k in (1, 2, 3):  # rewards, terminated, truncated
            np.testing.assert_array_equal(out_t[k][rows], out_s[k][rows])
        done = out_s[2] | out_s[3]
        live = np.flatnonzero(running & ~done)
        np.testing.assert_allclose(out_t[0][live], out_s[0][live], atol=1e-6)
        np.testing.assert_allclose(out_t[4]["state"][live], out_s[4]["state"][live], atol=1e-6)
        ended += int((running & done).sum())
        running &= ~done
    if name == "cleaner":
        assert ended == n  # at step 200 = 170 + 30
    else:
        assert ended > 0


@pytest.mark.parametrize("n", [3, 4])
def test_heavenhell_set_state_into_the_terminal_cells(n):
    # Heaven-Hell's rewards by state: HH-3 s6 +1, s9 -1, s20 -1, s23 +1;
    # HH-4 s8 +1, s12 -1, s26 -1, s30 +1.
    cells = 4 * n + 2
    terminals = np.array([2 * n, 3 * n, cells + 2 * n, cells + 3 * n])
    assert terminals.tolist() == {3: [6, 9, 20, 23], 4: [8, 12, 26, 30]}[n]
    env = envs.make_batched(f"heavenhell-{n}", 4, seed=0, belief=True)
    env.reset()
    env.set_state(terminals)
    obs, rewards, terminated, truncated, info = env.step(np.array([0, 1, 2, 3]))  # any action
    assert rewards.tolist() == [1.0, -1.0, -1.0, 1.0]
    assert terminated.all() and not truncated.any() and info["_final"].all()
    # The tabular terminal step draws s' from the reset row (the start distribution), so the
    # final state is a start state, not the terminal cell.
    assert set(info["final_state"].tolist()) <= {0, cells}
    assert set(info["state"].tolist()) <= {0, cells}
    assert (obs == env.single_observation_space.n - 1).all()  # "no observation yet"
    np.testing.assert_allclose(info["belief"][:, [0, cells]], 0.5)

    # Entering a terminal cell pays 0 and does not end the episode (W from the cell before).
    single = envs.make(f"heavenhell-{n}")
    single.reset(seed=0)
    single.set_state(2 * n - 1)
    obs, reward, terminated, truncated, info = single.step(3)  # W
    assert (reward, terminated, truncated, int(info["state"])) == (0.0, False, False, 2 * n)
    assert obs == 2 * n  # each non-priest cell emits its own symbol
    assert single.step(0)[1:3] == (1.0, True)


def test_shopping_set_state_follows_the_model():
    n = 5
    query, right, buy = 0, 2, 5

    def index(ax, ay, ix, iy):
        return ((ax * n + ay) * n + ix) * n + iy

    env = envs.make("shopping-5")
    env.reset(seed=0)
    env.set_state(index(2, 3, 2, 3))
    assert index(2, 3, 2, 3) % 26 == 0
    assert env.step(buy)[1:4] == (10.0, True, False)
    env.reset(seed=0)
    env.set_state(index(0, 0, 4, 1))
    obs, reward, terminated, _, info = env.step(query)
    assert (obs, reward, terminated, int(info["state"])) == (
        n * n + 4 * n + 1,
        -2.0,
        False,
        index(0, 0, 4, 1),
    )
    obs, reward, terminated, _, info = env.step(right)
    assert (obs, reward, terminated, int(info["state"])) == (
        1 * n + 0,
        -1.0,
        False,
        index(1, 0, 4, 1),
    )
    assert env.step(buy)[1:3] == (-5.0, False)


@pytest.mark.parametrize(
    "x, v, heaven, reward",
    [
        (0.98, 0.03, 1.0, 1.0),
        (0.98, 0.03, -1.0, -1.0),
        (-0.98, -0.03, 1.0, -1.0),
        (-0.98, -0.03, -1.0, 1.0),
    ],
)
def test_carflag_set_state_follows_the_model(x, v, heaven, reward):
    env = envs.make("car-flag", belief=True)
    env.reset(seed=0)
    env.set_state(np.array([x, v, heaven], dtype=np.float32))
    obs, r, terminated, truncated, info = env.step(3)  # force 0: the car coasts past |x| = 1
    assert (r, terminated, truncated) == (reward, True, False)
    np.testing.assert_allclose(info["state"], [x + v, v, heaven], atol=1e-6)
    np.testing.assert_allclose(obs, [x + v, v, 0.0], atol=1e-6)
    assert env.state_space.contains(info["state"])


def test_cleaner_set_state_keeps_the_elapsed_count():
    env = envs.make("cleaner", time_in_state=True)
    env.reset(seed=0)
    state = env.state.copy()
    env.set_state(state, elapsed_steps=198)
    # Both robots pushed up into the wall stay on the start cell, which is dirty at reset.
    assert env.step(0)[1:4] == (1.0, False, False)
    _, reward, terminated, truncated, info = env.step(0)
    assert (terminated, truncated) == (True, False)
    assert info["state"][-1] == pytest.approx(1.0)  # t / 200 at the end
    assert reward == 0.0  # the start cell is clean now
