"""The registry of env facts and the views derived from it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

import envs
from envs.registry import REGISTRY, EnvEntry, lookup

#: The dicts ``envs/__init__.py`` kept before the registry; the views must keep their values.
OLD_GYM_IDS = {
    "heavenhell-3": "gradvar/HeavenHell-3-v0",
    "heavenhell-4": "gradvar/HeavenHell-4-v0",
    "shopping-5": "gradvar/Shopping-5-v0",
    "shopping-6": "gradvar/Shopping-6-v0",
    "car-flag": "gradvar/CarFlag-v0",
    "cleaner": "gradvar/Cleaner-v0",
}
OLD_OPTIMAL_RETURNS = {
    "heavenhell-3": 1.0,
    "heavenhell-4": 1.0,
    "shopping-5": 4.0,
    "shopping-6": 3.0,
    "car-flag": 1.0,
    "cleaner": 71.0,
}
OLD_FAMILIES = {
    "heavenhell-3": "tabular",
    "heavenhell-4": "tabular",
    "shopping-5": "tabular",
    "shopping-6": "tabular",
    "car-flag": "car-flag",
    "cleaner": "cleaner",
}


def test_views_equal_the_old_dicts_in_value_type_and_order():
    assert envs.names() == list(OLD_GYM_IDS)
    assert type(envs.GYM_IDS) is dict and list(envs.GYM_IDS.items()) == list(OLD_GYM_IDS.items())
    assert type(envs.OPTIMAL_RETURNS) is dict
    assert list(envs.OPTIMAL_RETURNS.items()) == list(OLD_OPTIMAL_RETURNS.items())
    assert all(type(v) is float for v in envs.OPTIMAL_RETURNS.values())
    for name, value in OLD_OPTIMAL_RETURNS.items():
        assert envs.optimal_return(name) == value
        assert envs.family(name) == OLD_FAMILIES[name]
    assert envs.optimal_return("tiger") is None
    assert envs.optimal_return("some/model.pomdp") is None


def test_every_builtin_has_a_complete_frozen_entry():
    assert list(REGISTRY) == envs.names() and envs.REGISTRY is REGISTRY
    for name, entry in REGISTRY.items():
        assert isinstance(entry, EnvEntry) and entry.name == name and lookup(name) is entry
        assert entry.gym_id and entry.optimal_return_reason and entry.optimal_return is not None
        assert entry.description and "\n" not in entry.description
        assert entry.family in ("tabular", "car-flag", "cleaner")
    with pytest.raises(dataclasses.FrozenInstanceError):
        REGISTRY["cleaner"].optimal_return = 0.0  # type: ignore[misc]
    with pytest.raises(TypeError):
        REGISTRY["nope"] = REGISTRY["cleaner"]  # type: ignore[index]


@pytest.mark.parametrize("name", envs.names())
def test_entry_caps_and_options_are_what_make_applies(name):
    entry = REGISTRY[name]
    assert envs.make(name).max_steps == entry.max_episode_steps
    assert envs.make_batched(name, 2).max_steps == entry.max_episode_steps
    if entry.options:
        envs.make(name, **{option: True for option in entry.options})


def test_caps_and_horizons_match_the_readme_table():
    # README "Environments": a default cap of 1000 everywhere but Cleaner, whose 200-step end is
    # built in (a termination, not a cap).
    caps = {name: entry.max_episode_steps for name, entry in REGISTRY.items()}
    assert caps == {**{name: 1000 for name in REGISTRY}, "cleaner": None}
    horizons = {name: entry.horizon for name, entry in REGISTRY.items()}
    assert horizons == {**{name: None for name in REGISTRY}, "cleaner": 200}
    assert REGISTRY["cleaner"].options == ("time_in_state",)


def test_a_pomdp_path_gets_an_entry_without_builtin_facts(tmp_path):
    path = tmp_path / "two.pomdp"
    path.write_text("states: 2\nactions: 1\nobservations: 1\nT: * identity\nO: * uniform\n")
    for name in (str(path), Path(path)):
        entry = lookup(name)
        assert (entry.family, entry.gym_id, entry.optimal_return, entry.horizon) == (
            "tabular",
            None,
            None,
            None,
        )
        assert entry.max_episode_steps == 1000 and entry.name == str(path)
        assert envs.family(name) == "tabular"
    assert envs.make(str(path)).max_steps == 1000


@pytest.mark.parametrize(
    "bad, words",
    [
        ("nope", ["unknown env 'nope'", *OLD_GYM_IDS, ".pomdp"]),
        ("missing.pomdp", ["no such .pomdp file: 'missing.pomdp'"]),
        (3, ["env name must be a string or path, got 3"]),
    ],
)
def test_lookup_and_family_refuse_unknown_names(bad, words):
    for call in (lookup, envs.family):
        with pytest.raises(envs.UnknownEnvError) as caught:
            call(bad)
        for word in words:
            assert word in str(caught.value)
