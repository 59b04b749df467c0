"""Config resolution: the shipped per-env configs, and `--reference` (agents.config.resolve)."""

import re
from pathlib import Path

from agents.config import REFERENCE_STEPS, TrainConfig, env_defaults, resolve
from envs import names


def test_reference_runs_the_reference_hyper_parameters_and_quirks():
    shipped = resolve("cleaner", "asym-ac")
    assert shipped.max_grad_norm == 0.5 and shipped.actor_lr == 1e-3  # the tuned config
    ref = resolve("cleaner", "asym-ac", reference=True)
    defaults = TrainConfig(env="cleaner", agent="asym-ac")
    for name in (
        "actor_lr",
        "critic_lr",
        "actor_eps",
        "critic_eps",
        "entropy_start",
        "entropy_end",
        "entropy_steps",
        "q_estimator",
        "max_grad_norm",
        "gamma",
        "target_update_steps",
        "max_episode_steps",
    ):
        assert getattr(ref, name) == getattr(defaults, name), name
    assert ref.steps == REFERENCE_STEPS and ref.max_grad_norm is None
    # the quirks, over explicit overrides too
    assert (ref.bootstrap_truncation, ref.seed_before_init, ref.episodes_per_update) == (
        False,
        False,
        1,
    )
    assert (
        resolve(
            "cleaner", "asym-ac", {"episodes_per_update": 4}, reference=True
        ).episodes_per_update
        == 1
    )
    assert (
        resolve("cleaner", "asym-ac", {"time_in_state": True}, reference=True).time_in_state
        is False
    )
    # nothing of the per-env config is kept: the reference cuts episodes at 1000 steps, not at
    # the shipped 100 (Heaven-Hell), 200 (Car-Flag) or 30 (Shopping-5); overrides still apply
    for env in ("heavenhell-3", "car-flag", "shopping-5"):
        assert resolve(env, "asym-ac").max_episode_steps in (30, 100, 200)
        assert resolve(env, "asym-ac", reference=True).max_episode_steps == 1000, env
    hh = resolve(
        "heavenhell-3",
        "asym-ac-ais",
        {"steps": 1000, "actor_lr": 3e-4, "max_episode_steps": 100},
        reference=True,
    )
    assert hh.max_episode_steps == 100 and hh.steps == 1000 and hh.actor_lr == 3e-4
    assert hh.entropy_end == 0.1 and hh.detach_ais_targets is False  # the AIS script's


def _env_steps(text: str) -> int:
    """'3M' or '300k' (the docs' way of writing env steps) as an int."""
    scale = {"k": 1_000, "M": 1_000_000}[text[-1]]
    return int(float(text[:-1]) * scale)


def test_the_docs_table_of_shipped_configs_states_each_config_s_budget_and_schedule():
    docs = Path(__file__).parents[2] / "docs" / "training.md"
    rows = {}
    for line in docs.read_text().splitlines():
        m = re.match(r"\| `([a-z0-9-]+)` \| (\S+) \| first (\S+) steps", line)
        if m:
            rows[m.group(1)] = (_env_steps(m.group(2)), _env_steps(m.group(3)))
    assert set(rows) == set(names()), "docs/training.md's table lists every built-in env"
    for env, (budget, decay) in rows.items():
        shipped = resolve(env, "asym-ac")
        assert (budget, decay) == (shipped.steps, shipped.entropy_steps), env
        assert env_defaults(env), env  # each row is a shipped file, not TrainConfig's defaults
