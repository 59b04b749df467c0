"""gradvar.report.solve: windowed returns, confirmed solves and the stability measure, on
metrics tables written out by hand."""

import math

import numpy as np
import pandas as pd
import pytest

from gradvar.report.solve import solve, solve_table, window_means


def metrics(returns, episodes=2, evals=(), steps_per_update=20):
    """Train rows of the given per-update mean returns, and eval rows (steps, sampled return)."""
    rows = [
        {
            "kind": "train",
            "update": k,
            "episodes": episodes * (k + 1),  # the running count, as agents.train logs it
            "return_mean": r,
            "env_steps": (k + 1) * steps_per_update,
        }
        for k, r in enumerate(returns)
    ]
    rows += [{"kind": "eval", "env_steps": s, "eval_return_sampled": r} for s, r in evals]
    return pd.DataFrame(rows)


def test_window_means_cover_the_last_whole_updates_with_enough_episodes():
    frame = metrics([0, 1, 2, 3, 4], episodes=2)[lambda f: f.kind == "train"]
    means = window_means(frame, window=4)  # two updates of 2 episodes
    assert np.isnan(means.iloc[0])
    assert means.iloc[1:].tolist() == [0.5, 1.5, 2.5, 3.5]
    # updates of 1, 3, 1 and 2 episodes (the running count is logged)
    uneven = pd.DataFrame({"episodes": [1, 4, 5, 7], "return_mean": [10.0, 2.0, 4.0, 1.0]})
    # ending at update 3: updates 2-3 hold 3 episodes, too few for 4; 1-3 hold 6
    got = window_means(uneven, window=4).tolist()
    assert math.isnan(got[0])
    assert got[1:] == pytest.approx([(10 + 6) / 4, (6 + 4) / 4, (6 + 4 + 2) / 6])


def test_a_lucky_window_without_a_confirming_evaluation_is_not_a_solve():
    returns = [0.0] * 100 + [1.0] * 60 + [0.0] * 100
    m = metrics(returns, evals=[(2000, 0.2), (3000, 0.3), (5000, 0.1)])
    found = solve(m, optimum=1.0, eval_episodes=100)
    assert found.window_first is not None and found.steps is None
    assert found.largest_drop == pytest.approx(1.0)  # from 1 back to 0


def test_a_solve_is_confirmed_by_the_first_agreeing_evaluation_and_its_drop_measured():
    returns = [0.0] * 100 + [1.0] * 200 + [0.8] * 100
    # updates 0..399 end at env steps 20..8000; the window (50 updates) first reaches 0.9 at
    # update 144 (mean of updates 95..144: 45 ones of 50) -> env steps 2900
    evals = [(2000, 1.0), (3000, 0.5), (4000, 0.95), (6000, 1.0)]
    found = solve(metrics(returns, evals=evals), optimum=1.0, eval_episodes=100)
    assert found.threshold == pytest.approx(0.9)
    assert found.window_first == 2900
    assert found.steps == 4000  # 2000: the window was not there yet; 3000: the eval disagrees
    assert found.largest_drop == pytest.approx(0.2)
    assert found.final_window == pytest.approx(0.8)
    small = solve(metrics(returns, evals=evals), optimum=1.0, eval_episodes=32)
    assert small.steps is None and small.window_first == 2900


def test_never_reaching_and_bad_optimum():
    found = solve(metrics([0.1] * 80, evals=[(1000, 1.0)]), optimum=1.0, eval_episodes=100)
    assert found.steps is None and found.window_first is None and math.isnan(found.largest_drop)
    with pytest.raises(ValueError, match="positive optimum"):
        solve(metrics([0.1] * 80), optimum=0.0, eval_episodes=100)


def test_solve_table_has_a_row_per_run():
    a = metrics([1.0] * 120, evals=[(2400, 1.0)]).assign(env="e", agent="x", seed=1)
    b = metrics([0.0] * 120, evals=[(2400, 0.0)]).assign(env="e", agent="x", seed=2)
    table = solve_table(pd.concat([a, b]), {"e": 1.0}, {("e", "x", 1): 100, ("e", "x", 2): 100})
    assert table["steps_to_solve"].tolist()[0] == 2400 and pd.isna(table["steps_to_solve"][1])


def test_solve_summary_counts_unsolved_runs_as_beyond_their_budget():
    from gradvar.report.solve import solve_summary

    table = pd.DataFrame(
        {
            "env": "e",
            "agent": "x",
            "seed": [1, 2, 3, 4],
            "steps_to_solve": pd.array([100, 300, None, 200], dtype="Int64"),
            "final_window": [1.0, 0.8, 0.2, 0.9],
            "largest_drop": [0.0, 0.2, float("nan"), 0.1],
        }
    )
    row = solve_summary(table).iloc[0]
    assert row.seeds == 4 and row.solved == 3
    assert row.steps_median == 250.0  # of 100, 200, 300, inf
    assert (row.steps_min, row.steps_max) == (100.0, 300.0)
    final = np.array([1.0, 0.8, 0.2, 0.9])
    half = 3.182446305284263 * final.std(ddof=1) / 2  # t(0.975, 3) s / sqrt(4)
    assert row.final_mean == pytest.approx(final.mean())
    assert (row.final_lo, row.final_hi) == pytest.approx((final.mean() - half, final.mean() + half))
    assert row.largest_drop_median == pytest.approx(0.1)
    assert np.isnan(row.steps_mean) and np.isnan(row.steps_lo)  # one seed never solved
    mostly_unsolved = table.assign(steps_to_solve=pd.array([100, None, None, None], dtype="Int64"))
    assert solve_summary(mostly_unsolved).iloc[0].steps_median is None
    # every seed solved: the mean steps with its t-interval over seeds
    every = solve_summary(table.assign(steps_to_solve=pd.array([100, 300, 400, 200], "Int64")))
    steps = np.array([100.0, 300.0, 400.0, 200.0])
    half = 3.182446305284263 * steps.std(ddof=1) / 2
    assert every.iloc[0].steps_mean == pytest.approx(250.0)
    assert (every.iloc[0].steps_lo, every.iloc[0].steps_hi) == pytest.approx(
        (250 - half, 250 + half)
    )


def test_the_online_watch_applies_the_same_rule_as_solve():
    """agents.solved.SolveWatch (what stop_when_solved reads while training) and solve() (on the
    finished metrics) agree update by update and on the confirming evaluation."""
    from agents.solved import SolveWatch

    rng = np.random.default_rng(0)
    solved = 0
    for _ in range(20):
        n = 300
        per_update = rng.integers(1, 6, n)
        returns = np.clip(np.linspace(0, 1.2, n) + rng.normal(0, 0.3, n), -1, 1)
        train = pd.DataFrame(
            {
                "kind": "train",
                "update": np.arange(n),
                "episodes": np.cumsum(per_update),
                "return_mean": returns,
                "env_steps": 20 * (np.arange(n) + 1),
            }
        )
        evals = {20 * (k + 1): rng.uniform(0.5, 1.0) for k in range(0, n, 10)}
        rows = pd.concat(
            [
                train,
                pd.DataFrame(
                    {
                        "kind": "eval",
                        "env_steps": list(evals),
                        "eval_return_sampled": evals.values(),
                    }
                ),
            ]
        )
        watch, online = SolveWatch(0.9), None
        offline = window_means(train).to_numpy()
        for k in range(n):
            watch.add_update(int(per_update[k]), float(returns[k]))
            got = watch.window_mean
            assert (math.isnan(got) and math.isnan(offline[k])) or got == pytest.approx(offline[k])
            step = 20 * (k + 1)
            if online is None and step in evals and watch.confirms(evals[step], 100):
                online = step
        assert online == solve(rows, optimum=1.0, eval_episodes=100).steps
        solved += online is not None
    assert 0 < solved < 20  # both outcomes were exercised
    assert not SolveWatch(0.0).confirms(1.0, 99)  # too small an evaluation never confirms
