"""Heaven-Hell-n and Shopping-n generators: equal to the reference files, any n."""

from __future__ import annotations

import numpy as np
import pytest
from pomdp_references import reference

from envs.generators import heavenhell, shopping
from envs.tabular import TabularModel


@pytest.mark.parametrize(
    "build, n, name",
    [
        (heavenhell, 3, "heavenhell_3"),
        (heavenhell, 4, "heavenhell_4"),
        (shopping, 5, "shopping_5.v1"),
        (shopping, 6, "shopping_6.v1"),
    ],
)
def test_generator_equals_reference_file(build, n, name):
    generated, parsed = build(n), reference(name)
    assert generated.differences(parsed, atol=0.0) == []
    assert generated.state_names == parsed.state_names
    assert generated.action_names == parsed.action_names
    assert generated.observation_names == parsed.observation_names
    assert generated.discount == parsed.discount
    # The comparison sees single-entry changes (here: one reward made s'-specific).
    R = generated.R
    tweaked = TabularModel(
        generated.T,
        generated.O,
        type(R)(R.base, {(0, 1, 2): R.base[0, 1] + 1.0}),
        generated.start,
        generated.reset,
    )
    assert len(tweaked.differences(parsed)) == 1


@pytest.mark.parametrize("n", [1, 2, 5])
def test_heavenhell_structure_for_any_n(n):
    model = heavenhell(n)
    cells = 4 * n + 2
    sizes = (model.num_states, model.num_actions, model.num_observations)
    assert sizes == (2 * cells, 4, 4 * n + 3)
    assert np.flatnonzero(model.start).tolist() == [0, cells]
    terminals = [2 * n, 3 * n, cells + 2 * n, cells + 3 * n]
    assert np.flatnonzero(model.reset.any(axis=0)).tolist() == terminals
    assert [model.reward(s, 0, 0, 0) for s in terminals] == [1.0, -1.0, -1.0, 1.0]
    priest = 4 * n + 1
    assert model.observation(0, priest).argmax() == priest  # 'left' on side 0
    assert model.observation(0, cells + priest).argmax() == priest + 1  # 'right' on side 1
    assert model.observation_names[priest:] == ["left", "right"]
    # Walk the optimal route on side 0 with the deterministic transitions.
    N, S, E, W = range(4)
    route = [S] + [E] * n + [W] * n + [N] * (n + 1) + [W] * n
    s = 0
    for a in route:
        assert model.reward(s, a, 0, 0) == 0.0 and not model.terminal(s, a)
        s = int(model.transition(s, a).argmax())
    assert s == 2 * n and model.terminal(s, N) and model.reward(s, N, 0, 0) == 1.0
    assert len(route) + 1 == 4 * n + 3


@pytest.mark.parametrize("n", [1, 2, 4, 7])
def test_shopping_structure_for_any_n(n):
    model = shopping(n)
    S = n**4
    assert (model.num_states, model.num_actions, model.num_observations) == (S, 6, 2 * n * n)
    np.testing.assert_allclose(model.start[: n * n], 1.0 / (n * n))
    assert model.start[n * n :].sum() == 0.0
    assert np.flatnonzero(model.reset[5]).tolist() == list(range(0, S, n * n + 1))
    assert not model.reset[:5].any()
    # From agent (0, 0) with the item at (n-1, n-1): right clamps at the wall, up moves y.
    item = (n - 1) * n + (n - 1)
    s = item
    for _ in range(n + 1):
        s = int(model.transition(s, 2).argmax())
    assert s == ((n - 1) * n) * n * n + item  # agent at (n-1, 0)
    assert model.observation(0, s).argmax() == n * n + item  # query shows the item
    assert model.observation(3, s).argmax() == (n - 1) * n  # a move shows the agent
    assert set(model.R.distinct_values().tolist()) == (
        {-5.0, -2.0, -1.0, 10.0} if n > 1 else {-2.0, -1.0, 10.0}
    )


@pytest.mark.parametrize("build", [heavenhell, shopping])
@pytest.mark.parametrize("n", [0, -2, 2.5, "3", True])
def test_generators_reject_bad_sizes(build, n):
    with pytest.raises(ValueError, match=r"needs an integer n >= 1"):
        build(n)
