"""Two groups of runs compared over seeds (gradvar.report.compare), against closed forms."""

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from gradvar.report.compare import (
    compare_agents,
    compare_samples,
    findings,
    statements,
    welch_interval,
)


def test_welch_interval_matches_the_closed_form():
    a, b = [1.0, 2.0, 3.0], [2.0, 4.0, 6.0, 8.0]
    # means 2 and 5; variances of the means 1/3 and (20/3)/4 = 5/3; se^2 = 2
    # Welch-Satterthwaite: 4 / ((1/3)^2 / 2 + (5/3)^2 / 3) = 4 / (1/18 + 25/27) = 216/53
    df = 216 / 53
    half = stats.t.ppf(0.975, df) * math.sqrt(2.0)
    found = welch_interval(a, b)
    assert found.estimate == pytest.approx(3.0)
    assert (found.lo, found.hi) == pytest.approx((3.0 - half, 3.0 + half))
    # a 90% interval is narrower, the direction is b - a
    assert welch_interval(b, a, 0.9).estimate == pytest.approx(-3.0)
    assert welch_interval(a, b, 0.9).hi < found.hi
    # too few values or no spread: the estimate without bounds
    for a_, b_ in (([1.0], [2.0, 3.0]), ([1.0, 1.0], [2.0, 2.0])):
        one = welch_interval(a_, b_)
        assert math.isfinite(one.estimate) and math.isnan(one.lo) and math.isnan(one.hi)


def test_unreached_runs_rank_last_and_stay_out_of_the_means():
    nan = float("nan")
    a = [100.0, 200.0, 300.0, 400.0, 500.0]
    b = [600.0, 700.0, 800.0, nan, nan]  # two never solved
    found = compare_samples(a, b)
    assert (found.reached_a, found.reached_b) == (5, 3)
    assert found.median_a == 300.0 and found.median_b == 800.0
    assert found.mean_diff == pytest.approx(700.0 - 300.0)
    # every b ranks above every a: the exact two-sided p of complete separation, 2 / C(10, 5)
    assert found.mann_whitney_p == pytest.approx(2 / math.comb(10, 5))
    assert found.differ and found.higher == "b" and found.b_above_a == 1.0
    assert not found.interval_decides  # two b runs have no value
    # half or more never reached it: the median is inf
    assert compare_samples(a, [1.0, nan, nan, nan, nan]).median_b == math.inf


def test_means_of_the_runs_that_solved_do_not_decide_where_some_never_did():
    nan = float("nan")
    a = [100.0, 200.0, 300.0, 400.0, 500.0]
    b = [50.0, 60.0, nan, nan, nan]  # two lucky early solves, three never
    found = compare_samples(a, b)
    # the solved b runs' mean is far below a's, and Welch's interval of them excludes 0 ...
    assert found.mean_diff == pytest.approx(55.0 - 300.0) and found.mean_diff_hi < 0
    # ... but it covers a subset selected by success; ranked with the unsolved runs last, b is
    # above a in 3 * 5 of the 25 pairs, and the exact rank test does not reject
    assert not found.interval_decides and found.b_above_a == pytest.approx(15 / 25)
    exact = stats.mannwhitneyu([50, 60, 501, 501, 501], a, method="exact").pvalue
    assert found.mann_whitney_p == pytest.approx(exact) and exact > 0.05
    assert not found.differ and found.higher is None
    # every run solved: the interval decides
    full = compare_samples(a, [50.0, 60.0, 70.0, 80.0, 90.0])
    assert full.interval_decides and full.differ and full.higher == "a"


def test_samples_of_one_distribution_do_not_differ_and_the_test_can_fail():
    a, b = np.arange(1.0, 16.0, 2.0), np.arange(2.0, 17.0, 2.0)  # interleaved
    same = compare_samples(a, b)
    assert not same.differ and same.higher is None
    shifted = compare_samples(a, b - 20.0)
    assert shifted.differ and shifted.higher == "a" and shifted.mean_diff_hi < 0


def test_compare_agents_per_env_and_figure():
    solves = pd.DataFrame(
        {
            "env": ["e"] * 6 + ["f"] * 2,
            "agent": ["sym-ac"] * 3 + ["asym-ac"] * 3 + ["sym-ac"] * 2,
            "steps": [10.0, 12.0, 11.0, 30.0, 31.0, 33.0, 1.0, 2.0],
            "final_window": [1.0, 0.9, 0.95, 1.0, 0.9, 0.95, 1.0, 1.0],
        }
    )
    table = compare_agents(solves, "sym-ac", "asym-ac", {"steps": "steps", "final_window": "final"})
    # env f has no asym-ac runs: left out
    assert list(table["env"]) == ["e", "e"] and list(table["figure"]) == ["steps", "final"]
    steps, final = table.iloc[0], table.iloc[1]
    assert steps["higher"] == "asym-ac" and steps["mean_diff"] == pytest.approx(61 / 3)
    assert pd.isna(final["higher"]) and final["mean_diff"] == pytest.approx(0.0)


def test_statements_say_which_way_in_the_figure_s_own_words():
    solves = pd.DataFrame(
        {
            "env": ["e"] * 6,
            "agent": ["asym-ac"] * 3 + ["asym-ac-ais"] * 3,
            "steps": [10.0, 12.0, 11.0, 30.0, 31.0, 33.0],
            "final_window": [1.0, 0.9, 0.95, 1.0, 0.9, 0.95],
        }
    )
    lines = statements(compare_agents(solves, "asym-ac", "asym-ac-ais"))
    assert lines[0].startswith("e, env steps to a confirmed solve: asym-ac-ais solves later than")
    assert "reached by 3 of 3 asym-ac-ais and 3 of 3 asym-ac runs" in lines[0]
    assert lines[-1].startswith("e, final windowed return: no difference resolved")


def test_a_drop_is_compared_only_among_runs_that_reached_90_percent():
    nan = float("nan")
    solves = pd.DataFrame(
        {
            "env": ["e"] * 6,
            "agent": ["asym-ac"] * 3 + ["sym-ac"] * 3,
            "largest_drop": [1.0, 2.0, 3.0, nan, nan, 0.5],
        }
    )
    row = compare_agents(solves, "asym-ac", "sym-ac").iloc[0]
    # the two sym-ac runs that never reached 90% have no drop: they are not ranked last
    assert (row["runs_b"], row["reached_b"]) == (3, 1)
    assert row["median_b"] == 0.5 and row["mean_diff"] == pytest.approx(0.5 - 2.0)
    assert row["mann_whitney_p"] == pytest.approx(stats.mannwhitneyu([1, 2, 3], [0.5]).pvalue)
    # ranked last, as "never reached", the drops would read as sym-ac dropping further
    last = compare_samples([1.0, 2.0, 3.0], [nan, nan, 0.5])
    assert last.median_b == math.inf
    # no run of one side reached 90%: nothing is compared
    none = compare_samples([1.0, 2.0], [nan, nan], missing="drop")
    assert math.isnan(none.mann_whitney_p) and none.higher is None and none.runs_b == 2
    never = solves.assign(largest_drop=[1.0, 2.0, 3.0] + [nan] * 3)
    lines = statements(compare_agents(never, "asym-ac", "sym-ac"))
    assert "no difference resolved" in lines[0] and "nothing to rank" in lines[0]
    with pytest.raises(ValueError, match="missing must be"):
        compare_samples([1.0], [2.0], missing="zero")


def test_findings_read_the_two_claims_env_by_env():
    nan = float("nan")
    fast, slow = [10.0, 11.0, 12.0, 13.0, 14.0], [30.0, 31.0, 32.0, 33.0, 34.0]
    high, low = [5.0, 5.1, 5.2, 5.3, 5.4], [1.0, 1.1, 1.2, 1.3, 1.4]
    mixed = [1.0, 3.0, 5.0, 7.0, 9.0]
    rows = []

    def runs(env, agent, steps, final, drop):
        for x, y, z in zip(steps, final, drop):
            row = {"env": env, "agent": agent, "steps": x, "final_window": y}
            rows.append({**row, "largest_drop": z})

    # e: asym-ac-ais solves later, ends alike (Figure 2's finding); sym-ac solves later, its
    # drops are not resolved apart (Sec. 3.3 partly)
    runs("e", "asym-ac", fast, high, mixed)
    runs("e", "asym-ac-ais", slow, high, mixed)
    runs("e", "sym-ac", slow, high, [x + 1.0 for x in mixed])
    # f: asym-ac-ais ends higher (against Figure 2); sym-ac never solves, so it has neither
    # steps nor drops: it solves later, the drop is not resolved
    runs("f", "asym-ac", mixed, low, mixed)
    runs("f", "asym-ac-ais", mixed, high, mixed)
    runs("f", "sym-ac", [nan] * 5, low, [nan] * 5)
    # g: asym-ac-ais faster (against); sym-ac: nothing resolved
    runs("g", "asym-ac", slow, high, mixed)
    runs("g", "asym-ac-ais", fast, high, mixed)
    runs("g", "sym-ac", [x - 0.5 for x in slow], high, mixed)
    solves = pd.DataFrame(rows)
    table = pd.concat(
        [compare_agents(solves, "asym-ac", other) for other in ("asym-ac-ais", "sym-ac")],
        ignore_index=True,
    )
    found = findings(table).set_index(["env", "claim"])["holds"]
    fig2 = "Figure 2: asym-ac-ais slightly slower, no better at convergence"
    sec33 = "Sec. 3.3: asym-ac learns faster and more stably than sym-ac"
    assert found[("e", fig2)] == "yes" and found[("e", sec33)] == "partly"
    assert found[("f", fig2)] == "no" and found[("f", sec33)] == "partly"
    assert found[("g", fig2)] == "no" and found[("g", sec33)] == "not resolved"
    parts = findings(table).set_index(["env", "claim"])["parts"]
    assert parts[("f", fig2)] == (
        "asym-ac-ais solves later: not resolved; asym-ac-ais ends no higher: against"
    )
    # a claim needs both agents: without sym-ac runs only Figure 2 is read
    assert set(findings(compare_agents(solves, "asym-ac", "asym-ac-ais"))["claim"]) == {fig2}
    assert findings(pd.DataFrame()).empty
