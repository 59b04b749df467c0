"""The ``.pomdp`` reader: the reference files, every grammar form, its errors, and
the renormalising of probabilities rounded to six decimals."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from pomdp_references import REFERENCE, reference

import envs
from envs import pomdp_file
from envs.pomdp_file import (
    ROUNDING_TOL,
    PomdpFormatError,
    PomdpRoundingWarning,
    load_pomdp,
    parse_pomdp,
)
from envs.tabular import ROW_SUM_TOL, TabularModel


def write(tmp_path: Path, text: str, name: str = "model.pomdp") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# --- the four benchmark files -----------------------------------------------------

BENCHMARKS = {
    # name: (S, A, O, start states, states whose every action resets, reward values)
    "heavenhell_3": (28, 4, 15, {0, 14}, {6, 9, 20, 23}, {-1.0, 0.0, 1.0}),
    "heavenhell_4": (36, 4, 19, {0, 18}, {8, 12, 26, 30}, {-1.0, 0.0, 1.0}),
    "shopping_5.v1": (625, 6, 50, set(range(25)), None, {-5.0, -2.0, -1.0, 10.0}),
    "shopping_6.v1": (1296, 6, 72, set(range(36)), None, {-5.0, -2.0, -1.0, 10.0}),
}


@pytest.mark.parametrize("name", sorted(BENCHMARKS))
def test_benchmark_files_match_the_spec(name):
    S, A, O, start, terminal, rewards = BENCHMARKS[name]
    model = reference(name)
    assert (model.num_states, model.num_actions, model.num_observations) == (S, A, O)
    assert set(np.flatnonzero(model.start).tolist()) == start
    np.testing.assert_allclose(model.start[sorted(start)], 1.0 / len(start))
    assert model.discount == pytest.approx(0.99)
    if terminal is not None:  # Heaven-Hell: every action in a terminal cell ends the episode
        assert set(np.flatnonzero(model.reset.any(axis=0)).tolist()) == terminal
        assert model.reset[:, sorted(terminal)].all()
    else:  # Shopping: only buy on the item, states 26k (n=5) / 37k (n=6)
        n = int(round(S**0.25))
        assert model.action_names == ["query", "left", "right", "up", "down", "buy"]
        assert not model.reset[:5].any()
        assert np.flatnonzero(model.reset[5]).tolist() == list(range(0, S, n * n + 1))
    assert set(model.R.distinct_values().tolist()) == rewards
    # Deterministic observations: one probability-1 symbol per (a, s').
    assert set(np.unique(model.O).tolist()) == {0.0, 1.0}
    assert (model.O.sum(axis=-1) == 1.0).all()
    # Reset rows carry the start distribution, as in the reference parser.
    a, s = np.argwhere(model.reset)[0]
    np.testing.assert_array_equal(model.transition(s, a), model.start)


def test_heavenhell_3_entries():
    model = reference("heavenhell_3")
    N, S, E, W = range(4)
    assert model.action_names == ["N", "S", "E", "W"] and model.state_names is None
    assert model.observation_names[13:] == ["left", "right"]
    assert model.transition(0, N)[1] == 1.0
    assert model.transition(0, S)[10] == 1.0
    assert model.transition(3, W)[4] == 1.0 and model.transition(3, E)[7] == 1.0
    assert model.transition(12, E)[13] == 1.0
    assert model.transition(11, N)[11] == 1.0  # every other move is a self-loop
    assert model.observation(N, 13)[13] == 1.0 and model.observation(W, 27)[14] == 1.0
    assert model.observation(E, 17)[3] == 1.0  # same cell symbol on both sides
    assert model.reward(6, E, 0, 0) == 1.0 and model.reward(20, E, 0, 0) == -1.0
    assert model.reward(9, N, 14, 0) == -1.0 and model.reward(23, S, 14, 0) == 1.0
    assert model.reward(5, W, 6, 6) == 0.0  # entering the terminal cell gives nothing


def test_tiger():
    model = reference("tiger")
    assert (model.num_states, model.num_actions, model.num_observations) == (2, 3, 2)
    assert model.state_names == ["tiger-left", "tiger-right"]
    assert model.action_names == ["listen", "open-left", "open-right"]
    assert model.discount == 0.95
    np.testing.assert_array_equal(model.start, [0.5, 0.5])
    np.testing.assert_array_equal(model.dense_transitions()[0], np.eye(2))
    np.testing.assert_array_equal(model.dense_transitions()[1:], 0.5)
    np.testing.assert_array_equal(model.reset, [[False, False], [True, True], [True, True]])
    np.testing.assert_array_equal(model.O[0], [[0.85, 0.15], [0.15, 0.85]])
    np.testing.assert_array_equal(model.O[1:], 0.5)
    R = model.dense_rewards()
    assert (R[0] == -1).all()
    assert (R[1, 0] == -100).all() and (R[1, 1] == 10).all()
    assert (R[2, 0] == 10).all() and (R[2, 1] == -100).all()


def test_4x3():
    model = reference("4x3")
    assert (model.num_states, model.num_actions, model.num_observations) == (11, 4, 6)
    assert model.state_names is None and model.action_names == ["n", "s", "e", "w"]
    assert model.observation_names == ["left", "right", "neither", "both", "good", "bad"]
    assert model.start[3] == 0.0 and model.start[6] == 0.0
    assert model.start[7] == 0.111112 and model.start[0] == 0.111111
    np.testing.assert_allclose(model.transition(0, 0), [0.9, 0.1] + [0.0] * 9)
    np.testing.assert_allclose(model.transition(10, 3), [0] * 6 + [0.1, 0, 0, 0.8, 0.1])
    np.testing.assert_array_equal(model.transition(3, 2), model.start)  # "reset" by hand
    assert not model.reset.any()
    assert model.observation(1, 3)[4] == 1.0 and model.observation(0, 6)[5] == 1.0
    R = model.dense_rewards()
    assert (R[:, 3] == 1.0).all() and (R[:, 6] == -1.0).all()
    assert set(np.unique(R[:, [0, 1, 2, 4, 5, 7, 8, 9, 10]]).tolist()) == {-0.04}


# --- grammar forms --------------------------------------------------------------------------

HEADER = """# preamble in an unusual order
observations: 2
actions: go stay
values: reward
states: a b-1 c   # names may contain dashes
discount: 0.9
"""


def test_start_forms():
    def start_of(line: str) -> list[float]:
        return parse_pomdp(HEADER + line + "\nT: * uniform\nO: * uniform\n").start.tolist()

    assert start_of("") == pytest.approx([1 / 3] * 3)  # no start: uniform
    assert start_of("start: uniform") == pytest.approx([1 / 3] * 3)
    assert start_of("start:\n 0.2\n 0.3 0.5") == [0.2, 0.3, 0.5]
    assert start_of("start: b-1") == [0, 1, 0]
    assert start_of("start: 2") == [0, 0, 1]
    assert start_of("start include: a c") == [0.5, 0, 0.5]
    assert start_of("start exclude: 0") == [0, 0.5, 0.5]


def test_transition_forms_apply_in_file_order():
    model = parse_pomdp(
        HEADER
        + """
start: a
T: go identity
T: go : a : b-1 1.0        # override one row: a -> b-1 (keeps the identity entry a -> a)
T: go : a : a 0
T: go : c
  0.25 0.25
  0.5
T: stay uniform
T: stay : b-1 : * 0.0      # blank the row, then fill it
T: stay : b-1 : c 1
T: * : c reset
O: * uniform
"""
    )
    T = model.dense_transitions()
    np.testing.assert_array_equal(T[0], [[0, 1, 0], [0, 1, 0], [1, 0, 0]])  # reset row = start
    np.testing.assert_allclose(T[1], [[1 / 3] * 3, [0, 0, 1], [1, 0, 0]])
    np.testing.assert_array_equal(model.reset, [[False, False, True], [False, False, True]])


def test_transition_matrix_and_later_blanket_entries():
    model = parse_pomdp(
        HEADER
        + """
T: go : a : c 1.0
T: go
0 1 0
0 0 1
1 0 0
T: stay : * uniform
T: stay : 1 : 1 1.0
T: stay : 1 : 0 0.0
T: stay : 1 : 2 0.0
O: * uniform
"""
    )
    T = model.dense_transitions()
    np.testing.assert_array_equal(T[0], np.roll(np.eye(3), 1, axis=1))  # matrix replaced the entry
    np.testing.assert_allclose(T[1], [[1 / 3] * 3, [0, 1, 0], [1 / 3] * 3])


def test_observation_forms():
    model = parse_pomdp(
        HEADER
        + """
T: * identity
O: go
1 0
0 1
0.5 0.5
O: stay uniform
O: stay : c 0.9 0.1
O: stay : a : 0 1.0
O: stay : a : 1 0.0
O: * : b-1 : * 0.5
"""
    )
    np.testing.assert_allclose(model.O[0], [[1, 0], [0.5, 0.5], [0.5, 0.5]])
    np.testing.assert_allclose(model.O[1], [[1, 0], [0.5, 0.5], [0.9, 0.1]])


def test_reward_forms_apply_in_file_order():
    model = parse_pomdp(
        HEADER
        + """
T: * identity
O: * uniform
R: * : * : * : * -1
R: go : a : * : * 5          # depends on (a, s) only
R: go : b-1 : c : 1 7        # one (s', o) entry
R: go : b-1 : * : 0 2        # blanket over s' for o = 0, also over the earlier override
R: stay : c : a  3 4         # a row over o
R: stay : a
1 2
3 4
5 6
R: stay : b-1
8 9
8 9
8 9
"""
    )
    R = model.dense_rewards()
    assert (R[0, 0] == 5).all() and (R[0, 2] == -1).all()
    np.testing.assert_array_equal(R[0, 1], [[2, -1], [2, -1], [2, 7]])
    np.testing.assert_array_equal(R[1, 2], [[3, 4], [-1, -1], [-1, -1]])
    np.testing.assert_array_equal(R[1, 0], [[1, 2], [3, 4], [5, 6]])
    np.testing.assert_array_equal(R[1, 1], [[8, 9]] * 3)
    # Rows over o and (a, s) blocks stay compact; only the s'-dependent entries are overrides.
    assert model.R.num_overrides == 1 + 1 + 3


def test_load_pomdp_reads_a_file(tmp_path):
    path = write(tmp_path, HEADER + "T: * identity\nO: * uniform\n")
    model = load_pomdp(path)
    assert model.state_names == ["a", "b-1", "c"] and model.discount == 0.9


# --- errors: file name, line number and problem --------------------------------------------

GOOD_BODY = "T: * identity\nO: * uniform\n"


@pytest.mark.parametrize(
    "text, line, problem",
    [
        (
            "states: 2\nvalues: cost\nactions: 1\nobservations: 1\n" + GOOD_BODY,
            2,
            "values: cost is not supported",
        ),
        (HEADER + "start: d\n" + GOOD_BODY, 7, "unknown state name 'd'"),
        (HEADER + "start include: a x\n" + GOOD_BODY, 7, "unknown state name 'x'"),
        (
            HEADER + "start: 0.5 0.5\n" + GOOD_BODY,
            7,
            "wrong number of entries for the start distribution: expected 3, got 2",
        ),
        (HEADER + "start: 0.5 0.4 0.0\n" + GOOD_BODY, 7, "start distribution sums to 0.9"),
        (
            HEADER + GOOD_BODY + "T: go : a\n 0.5 0.5\n",
            9,
            "wrong number of entries for a row of T (3 states): expected 3, got 2",
        ),
        (
            HEADER + GOOD_BODY + "O: go\n1 0\n0 1\n",
            9,
            "wrong number of entries for a 3 x 2 O matrix: expected 6, got 4",
        ),
        (
            HEADER + GOOD_BODY + "T: go : a : b-1 0.9\n",
            9,
            "row of T for action 'go' state 'a' sums to 1.9, not 1",
        ),
        (
            HEADER + GOOD_BODY + "O: stay : c : 0 0.2\n",
            9,
            "row of O for action 'stay' next state 'c' sums to 0.7, not 1",
        ),
        (HEADER + GOOD_BODY + "T: go : a : a 1.5\n", 9, "probability 1.5 is outside [0, 1]"),
        (HEADER + GOOD_BODY + "T: walk : a : a 1\n", 9, "unknown action name 'walk'"),
        (HEADER + GOOD_BODY + "O: go : a : 2 1\n", 9, "observation index 2 out of range"),
        (HEADER + GOOD_BODY + "R: go : a : * : * %\n", 9, "unexpected text '%'"),
        (
            HEADER + GOOD_BODY + "R: go : a : * : * 1 2\n",
            9,
            "wrong number of entries for R: a : s : s' : o (one value): expected 1, got 2",
        ),
        (HEADER + GOOD_BODY + "R: go 1\n", 9, "R entry needs at least an action and a state"),
        (HEADER + GOOD_BODY + "T: go : a\n", 9, "T entry has no values"),
        (HEADER + GOOD_BODY + "T: go reset\n", 9, "reset needs an action and a state"),
        (
            HEADER.replace("discount: 0.9", "discount: 1.5") + GOOD_BODY,
            6,
            "discount 1.5 is outside [0, 1]",
        ),
        (HEADER + GOOD_BODY + "states: 4\n", 9, "'states' must come before start:"),
        (HEADER + GOOD_BODY + "start: a\n", 9, "start must come before the T/O/R entries"),
        ("states 3\n", 1, "expected ':' after 'states'"),
        ("states: a b a\n", 1, "state name 'a' is declared twice"),
        ("actions: reset\n", 1, "action name 'reset' is a reserved word"),
        ("states: 2\nactions: 2\nT: * identity\n", 3, "observations: must be declared before 'T'"),
        ("junk here\n" + HEADER, 1, "expected a statement"),
        (HEADER + "junk here\n", 6, "discount: needs exactly one number"),  # values run on
        (HEADER + "T: * identity\n", 7, "row of O for action 'go' next state 'a' sums to 0, not 1"),
        (
            HEADER + "T: go identity\nO: * uniform\n\n",
            8,  # never written: the last line
            "row of T for action 'stay' state 'a' sums to 0, not 1",
        ),
    ],
)
def test_errors_name_file_line_and_problem(tmp_path, text, line, problem):
    path = write(tmp_path, text, "broken.pomdp")
    with pytest.raises(PomdpFormatError) as caught:
        load_pomdp(path)
    error = caught.value
    assert isinstance(error, ValueError)
    assert (error.line, error.source) == (line, "broken.pomdp")
    assert problem in error.problem
    assert str(error).startswith(f"broken.pomdp, line {line}: ")


def test_multiline_matrix_error_points_at_the_bad_value():
    text = HEADER + "O: * uniform\nT: go\n1 0 0\n0 1 0\n0 0 x\n"
    with pytest.raises(PomdpFormatError, match=r"line 11: expected a number, found 'x'"):
        parse_pomdp(text)


# --- probabilities rounded to six decimals ------------------------------------------------------

#: Tiger with a third, uninformative observation, written the way the public collections print
#: probabilities: to six decimals, so the start, a T row and O rows sum to 1 only within ~1e-5.
ROUNDED_TIGER = """\
discount: 0.95
values: reward
states: tiger-left tiger-right
actions: listen open-left open-right
observations: obs-left obs-right obs-none
start: 0.500005 0.5
T: listen identity
T: listen : tiger-left
0.999993 0.000012
T: open-left : * reset
T: open-right : * reset
O: listen
0.85 0.15 0.0
0.15 0.85 0.0
O: open-left
0.333333 0.333333 0.333334
0.333334 0.333334 0.333333
O: open-right : * : obs-left 0.333334
O: open-right : * : obs-right 0.333334
O: open-right : * : obs-none 0.333334
R: listen : * : * : * -1
R: open-left : tiger-left : * : * -100
R: open-left : tiger-right : * : * 10
R: open-right : tiger-left : * : * 10
R: open-right : tiger-right : * : * -100
"""
#: The lines of ROUNDED_TIGER that the warnings must name.
START_LINE, T_ROW_LINE, O_ROW_LINE, O_ENTRY_LINE = 6, 8, 15, 20


def rounding_warnings(record) -> list[str]:
    return [str(w.message) for w in record if issubclass(w.category, PomdpRoundingWarning)]


def test_rounded_probabilities_are_renormalised_with_a_warning_naming_the_line(tmp_path):
    path = write(tmp_path, ROUNDED_TIGER, "tiger6.pomdp")
    with pytest.warns(PomdpRoundingWarning) as record:
        model = load_pomdp(path)
    messages = rounding_warnings(record)
    assert len(messages) == 3  # start, T, O: one warning each
    start, T_row, O_row = messages
    assert start.startswith(
        f"tiger6.pomdp, line {START_LINE}: start distribution sums to 1.000005; renormalised to 1"
    )
    assert T_row.startswith(
        f"tiger6.pomdp, line {T_ROW_LINE}: row of T for action 'listen' "
        f"state 'tiger-left' sums to 1.000005; renormalised to 1"
    )
    # Three O rows are off (open-left's second, both of open-right's): the first is named.
    assert O_row.startswith(
        f"tiger6.pomdp, line {O_ROW_LINE}: row of O for action 'open-left' "
        f"next state 'tiger-right' sums to 1.000001; renormalised to 1, as "
        f"were 2 more rows of O"
    )
    assert all("\n" not in m and "0.0001" in m for m in messages)

    # Renormalised means divided by the row's sum: the ratios are the file's.
    np.testing.assert_allclose(model.start, np.array([0.500005, 0.5]) / 1.000005, rtol=1e-15)
    np.testing.assert_allclose(
        model.transition(0, 0), np.array([0.999993, 0.000012]) / 1.000005, rtol=1e-15
    )
    np.testing.assert_allclose(
        model.observation(1, 1), np.array([0.333334, 0.333334, 0.333333]) / 1.000001, rtol=1e-15
    )
    np.testing.assert_allclose(model.observation(2, 0), np.full(3, 1 / 3), rtol=1e-15)
    # The reset rows hold the renormalised start, and every row now sums to 1 tightly.
    np.testing.assert_array_equal(model.transition(0, 1), model.start)
    assert abs(model.start.sum() - 1.0) < 1e-12
    for a in range(model.num_actions):
        np.testing.assert_allclose(model.dense_transitions()[a].sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(model.O.sum(axis=-1), 1.0, atol=1e-12)
    # Rows already within the model's tolerance are kept exactly as written.
    np.testing.assert_array_equal(model.observation(0, 0), [0.85, 0.15, 0.0])
    np.testing.assert_array_equal(model.observation(1, 0), [0.333333, 0.333333, 0.333334])


def test_a_rounded_file_runs_as_an_env(tmp_path):
    path = write(tmp_path, ROUNDED_TIGER, "tiger6.pomdp")
    with pytest.warns(PomdpRoundingWarning):
        env = envs.make(str(path), belief=True)
    _, info = env.reset(seed=0)
    assert info["belief"].sum() == pytest.approx(1.0, abs=1e-12)


def test_files_that_sum_to_one_load_without_a_warning(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parse_pomdp(
            ROUNDED_TIGER.replace("0.500005", "0.5")
            .replace("0.999993", "0.999988")
            .replace("0.333334\n0.333334 0.333334 0.333333", "0.333334\n0.333334 0.333333 0.333333")
            .replace("O: open-right : * : obs-left 0.333334", "O: open-right uniform")
            .replace("O: open-right : * : obs-right 0.333334\n", "")
            .replace("O: open-right : * : obs-none 0.333334\n", "")
        )
        if REFERENCE.is_dir():
            for name in ("tiger", "4x3", "heavenhell_3"):
                reference.__wrapped__(name)


@pytest.mark.parametrize(
    "old, new, line, problem",
    [
        (
            "start: 0.500005 0.5",
            "start: 0.5002 0.5",
            START_LINE,
            "start distribution sums to 1.0002, not 1",
        ),
        (
            "start: 0.500005 0.5",
            "start: 0.4998 0.5",
            START_LINE,
            "start distribution sums to 0.9998, not 1",
        ),
        (
            "0.999993 0.000012",
            "0.999993 0.000212",
            T_ROW_LINE,
            "row of T for action 'listen' state 'tiger-left' sums to 1.000205, not 1",
        ),
        (
            "0.333334 0.333334 0.333333",
            "0.333434 0.333334 0.333333",
            O_ROW_LINE,
            "row of O for action 'open-left' next state 'tiger-right' sums to 1.000101, not 1",
        ),
        (
            "obs-none 0.333334",
            "obs-none 0.333434",
            O_ENTRY_LINE,
            "row of O for action 'open-right' next state 'tiger-left' sums to 1.000102, not 1",
        ),
    ],
)
def test_sums_beyond_the_tolerance_are_still_refused_without_a_warning(
    tmp_path, old, new, line, problem
):
    assert ROUNDED_TIGER.count(old) == 1
    path = write(tmp_path, ROUNDED_TIGER.replace(old, new), "tiger6.pomdp")
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        with pytest.raises(PomdpFormatError) as caught:
            load_pomdp(path)
    assert str(caught.value) == f"tiger6.pomdp, line {line}: {problem}"
    assert caught.value.line == line
    # The other rounded rows would load, but a refused file warns about none of them.
    assert rounding_warnings(record) == []


def test_the_tolerance_is_documented_and_looser_than_the_models():
    assert ROUNDING_TOL == 1e-4 and ROW_SUM_TOL == 1e-6
    assert "ROUNDING_TOL" in pomdp_file.__doc__ and "1e-4" in pomdp_file.__doc__
    # The model itself keeps the tight check: it is not handed unnormalised rows.
    with pytest.raises(ValueError, match="start must be a probability vector"):
        TabularModel([np.eye(2)], np.ones((1, 2, 1)), np.zeros((1, 2, 2, 1)), [0.500005, 0.5])
