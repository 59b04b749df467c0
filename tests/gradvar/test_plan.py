"""The plan of a measurement and the oracle horizon (gradvar.measure.plan): truncated rollouts
against a closed form, the auto rule, the planned rollout steps, the plan and progress lines of
the stages, the long-episode defaults and a 2-state model without terminal states at the
1000-step cap."""

from __future__ import annotations

import json
import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

import agents
import envs
from agents.config import resolve
from agents.train import build_agent
from gradvar.cli import main
from gradvar.measure import MeasureConfig, MeasureError, defaults_for, measure_checkpoint
from gradvar.measure.critic_fit import CriticFit, fit_critic_sets
from gradvar.measure.estimators import needed_critics
from gradvar.measure.oracle import oracle_values
from gradvar.measure.plan import (
    LONG_EPISODE,
    ORACLE_STEP_BUDGET,
    ORACLE_TOLERANCE,
    REFERENCE_STEP_BUDGET,
    EpisodeWork,
    Planner,
    Progress,
    auto_horizon,
    episode_cap,
    episode_work,
    format_seconds,
    long_episode_defaults,
    oracle_horizon,
    parse_horizon,
    planned_rollout_steps,
    truncation_bias_bound,
)
from gradvar.measure.reference import ReferenceBudget, stream_reference

# Every step pays 1 and nothing ends an episode: the return of a rollout of m steps is
# 1 + gamma + ... + gamma^(m - 1) exactly, whatever the policy. Uniform T and O keep the belief
# at (1/2, 1/2): two candidate states at every step.
CONSTANT = """\
states: 2
actions: 2
observations: 2
start: uniform
T: * uniform
O: * uniform
R: * : * : * : * 1
"""

# Two states that drift, observed through noise, with a reward for acting on the right one; no
# terminal state, so every episode runs to the cap.
TWO_STATES = """\
discount: 0.99
values: reward
states: 2
actions: 2
observations: 2
start: uniform
T: 0
  0.9 0.1
  0.1 0.9
T: 1
  0.5 0.5
  0.5 0.5
O: * : 0 : 0 0.8
O: * : 0 : 1 0.2
O: * : 1 : 0 0.2
O: * : 1 : 1 0.8
R: 0 : 0 : * : * 1
R: 0 : 1 : * : * -1
R: 1 : * : * : * 0
"""

TINY_NET = dict(hidden_size=16, embed_size=8, head_sizes=(32,))
#: A measurement small enough for a unit test (a fixed reference: no seconds budget).
TINY = dict(
    batch_sizes=(1, 2),
    draws=8,
    ref_episodes=20,
    ref_target=None,
    fit=CriticFit(updates=2),
    refits=1,
    n_boot=20,
)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Small batches on a shared machine: one intra-op thread is faster and steadier."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def tiny_agent(env: str, cap: int | None, seed: int = 0, **overrides) -> agents.LoadedAgent:
    cfg = resolve(env, "asym-ac", dict(**TINY_NET, max_episode_steps=cap, seed=seed, **overrides))
    torch.manual_seed(seed)
    agent = build_agent(cfg)
    agent.eval()
    for p in agent.parameters():
        p.requires_grad_(False)
    return agents.LoadedAgent(agent, cfg, 0, Path("."))


def write(tmp_path: Path, text: str, name: str) -> str:
    path = tmp_path / name
    path.write_text(text)
    return str(path)


# --- the horizon against a closed form -----------------------------------------------------------


def test_a_horizon_cuts_rollouts_to_the_closed_form_within_the_bias_bound(tmp_path):
    cap, k = 40, 7
    loaded = tiny_agent(write(tmp_path, CONSTANT, "constant.pomdp"), cap)
    gamma = loaded.config.gamma
    batch = loaded.sample(3, seed=1, belief=True)
    assert (batch.lengths == cap).all()
    cut = oracle_values(loaded, batch, num_rollouts=2, seed=0, horizon=k)
    full = oracle_values(loaded, batch, num_rollouts=2, seed=0)
    left = cap - np.arange(cap)  # steps left at step t

    def geometric(m: np.ndarray) -> np.ndarray:
        return (1.0 - gamma**m) / (1.0 - gamma)

    for table in ("q_state", "q_hist", "v_state", "v_hist"):
        np.testing.assert_allclose(
            getattr(cut, table).numpy(),
            geometric(np.minimum(left, k))[None].repeat(3, 0),
            rtol=1e-12,
        )
        np.testing.assert_allclose(
            getattr(full, table).numpy(), geometric(left)[None].repeat(3, 0), rtol=1e-12
        )
    # the reported bound holds, and is reached at the episode's start (the longest rest)
    bound = oracle_horizon(loaded.config, k).bias_bound
    assert bound == pytest.approx(truncation_bias_bound(gamma, k, cap, 1.0))
    gap = (full.q_state - cut.q_state).abs()
    assert (gap <= bound + 1e-12).all() and gap[:, 0].max().item() == pytest.approx(bound)
    assert cut.horizon == k and full.horizon is None
    # two candidates x (Q, V) x 2 rollouts, each min(left, k) steps: exactly what the plan says
    assert cut.points.num_points == 2 * batch.num_steps
    assert cut.rollout_steps == 3 * 2 * 2 * 2 * np.minimum(left, k).sum()
    assert planned_rollout_steps(batch, 2, k) == cut.rollout_steps
    assert planned_rollout_steps(batch, 2, None) == full.rollout_steps


def test_a_horizon_at_the_cap_changes_nothing_bit_for_bit():
    loaded = tiny_agent("heavenhell-3", 30, seed=2)
    batch = loaded.sample(8, seed=1, belief=True)
    a = oracle_values(loaded, batch, num_rollouts=2, seed=3)
    b = oracle_values(loaded, batch, num_rollouts=2, seed=3, horizon=30)
    for name in ("q_state", "q_hist", "v_state", "v_hist", "q_var_state", "q_state_se"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert a.rollout_steps == b.rollout_steps


# --- the auto rule and the bias bound ----------------------------------------------------------


def test_auto_horizon_rule():
    k = auto_horizon(0.99, None, 1.0)
    assert 0.99**k <= ORACLE_TOLERANCE < 0.99 ** (k - 1) and k == 459
    assert auto_horizon(0.99, 1000, 1.0) == 459
    assert auto_horizon(0.99, 459, 1.0) is None  # no rollout is longer than the cut
    assert auto_horizon(0.99, 1000, None) is None  # no bound, no silent cut
    assert auto_horizon(1.0, 1000, 1.0) is None
    assert auto_horizon(0.5, None, 2.0, tol=0.25) == 2
    # R_max (gamma^k + ... + gamma^(n-1)), and its limit without a cap
    assert truncation_bias_bound(0.5, 2, 4, 2.0) == pytest.approx(2.0 * (0.25 + 0.125))
    assert truncation_bias_bound(0.5, 2, None, 2.0) == pytest.approx(2.0 * 0.25 / 0.5)
    assert truncation_bias_bound(0.5, 4, 4, None) == 0.0  # no cut: no bias, bound or not
    assert truncation_bias_bound(0.5, 2, 4, None) is None


@pytest.mark.parametrize("env", envs.names())
def test_auto_cuts_no_built_in_env_at_its_shipped_config(env):
    cfg = resolve(env, "asym-ac", {})
    horizon = oracle_horizon(cfg, "auto")
    assert horizon.horizon is None and horizon.bias_bound == 0.0
    assert horizon.reward_bound is not None and horizon.reward_bound > 0
    assert episode_cap(cfg) <= LONG_EPISODE


def test_auto_leaves_a_measurement_identical_to_no_horizon():
    loaded = tiny_agent("heavenhell-3", 30, seed=2)
    mc = MeasureConfig(**TINY)
    auto = measure_checkpoint(loaded, mc)
    none = measure_checkpoint(loaded, replace(mc, oracle_horizon=None))
    pd.testing.assert_frame_equal(auto["summary"], none["summary"])
    pd.testing.assert_frame_equal(auto["estimates"], none["estimates"])
    assert auto["meta"]["oracle_horizon"] == {
        "setting": "auto",
        "horizon": None,
        "bias_bound": 0.0,
        "reward_bound": 1.0,
    }


def test_bad_horizons_get_one_clear_line(capsys, tmp_path):
    for bad in ("0", "-3", "soon", "1.5"):
        with pytest.raises(MeasureError, match="integer >= 1.*auto or none"):
            parse_horizon(bad)
    assert parse_horizon("AUTO") == "auto" and parse_horizon("none") is None
    assert parse_horizon("25") == 25
    for bad in (0, -1, "never", 2.5, True):
        with pytest.raises(MeasureError, match="integer >= 1, 'auto' or 'none'"):
            MeasureConfig(oracle_horizon=bad).validate()
    # a sweep's TOML has no null: "none" says it
    MeasureConfig(oracle_horizon="none").validate()
    out = tmp_path / "m"
    # --threads 1: `gradvar measure` sets torch's threads for the whole process
    argv = ["measure", "--env", "heavenhell-3", "--out", str(out), "--threads", "1"]
    assert main([*argv, "--oracle-horizon", "0"])
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error: oracle horizon must be an integer >= 1" in err
    assert not out.exists()


# --- the plan and the progress lines -----------------------------------------------------------


def test_the_planned_rollout_steps_match_the_oracle():
    # Heaven-Hell ends episodes at heaven or hell: rollouts last about as long as the rest of the
    # sampled episode they stand in for, and two candidates while the priest is unvisited
    loaded = tiny_agent("heavenhell-3", 40, seed=2)
    batch = loaded.sample(32, seed=1, belief=True)
    assert (batch.lengths < 40).any()
    for horizon in (None, 10):
        values = oracle_values(loaded, batch, num_rollouts=2, seed=0, horizon=horizon)
        planned = planned_rollout_steps(batch, 2, horizon)
        assert planned == pytest.approx(values.rollout_steps, rel=0.15)


def test_the_plan_is_logged_before_the_stages_and_recorded_beside_their_times():
    loaded = tiny_agent("heavenhell-3", 30, seed=2)
    mc = MeasureConfig(**{**TINY, "ref_target": 0.99, "ref_max_episodes": 64})
    lines: list[str] = []
    result = measure_checkpoint(loaded, mc, log=lines.append)
    stages = ["critics", "reference", "bank and oracle", "gradients"]
    plan_line = lines[0]
    assert plan_line.startswith("plan for the checkpoint at 0 env steps (episodes of about ")
    assert "oracle rollout steps; at most about " in plan_line  # the streamed reference
    estimates = plan_line.split(";")[1]
    where = [estimates.find(f"{name} ") for name in stages]
    assert -1 not in where and where == sorted(where)
    assert "reference at most " in plan_line
    # each planned stage says when it ends, in the order of the stage times
    assert [line.split(": done in")[0] for line in lines[1:]] == stages
    meta = result["meta"]
    assert list(meta["seconds"]) == ["plan", *stages, "statistics"]
    recorded = meta["plan"]["stages"]
    assert list(recorded) == stages
    for name, stage in recorded.items():
        assert stage["seconds"] == meta["seconds"][name] and stage["planned_seconds"] >= 0
    assert recorded["reference"]["upper_bound"] and recorded["reference"]["episodes"] == 64
    assert recorded["bank and oracle"]["episodes"] == 16
    planned = recorded["bank and oracle"]["rollout_steps"]
    assert planned == pytest.approx(meta["oracle_rollout_steps"], rel=0.3)
    json.dumps(meta)  # verdict.json can hold it


def test_the_planned_reference_is_its_budget_in_whole_rounds():
    loaded = tiny_agent("heavenhell-3", 30, seed=2)
    mc = MeasureConfig(**{**TINY, "ref_target": 0.99, "ref_max_episodes": 100})
    names = ("mc", "hopg", "shpg")
    plan = Planner.make(loaded, replace(mc, estimators=names), names, needed_critics(names))
    # rounds of 8 chunks of 100 // 8 = 12 episodes: 2 rounds reach 100
    assert plan.stages["reference"].episodes == 192 and plan.stages["reference"].upto
    assert "bank and oracle" in plan.stages and plan.stages["bank and oracle"].rollout_steps == 0
    fixed = Planner.make(loaded, replace(mc, ref_target=None), names, ())
    assert fixed.stages["reference"].episodes == 20 and not fixed.stages["reference"].upto
    assert "critics" not in fixed.stages  # no critic to fit


def test_stages_report_their_progress():
    loaded = tiny_agent("heavenhell-3", 30, seed=2)
    updates: list[int] = []
    fit_critic_sets(loaded, ("h", "h@2"), CriticFit(updates=3), 0, progress=updates.append)
    assert updates == [1, 2, 3]
    episodes: list[int] = []
    budget = ReferenceBudget(target=0.999999, max_episodes=40, chunk=10, groups=2)
    weigh = lambda chunk: torch.ones(1, chunk.batch_size, chunk.horizon)  # noqa: E731
    stream_reference(loaded, weigh, budget, seed=0, progress=episodes.append)
    assert episodes == [10, 20, 30, 40]
    steps: list[int] = []
    batch = loaded.sample(4, seed=1, belief=True)
    values = oracle_values(loaded, batch, num_rollouts=2, seed=0, progress=steps.append)
    assert steps == sorted(steps) and steps[-1] == values.rollout_steps


def test_progress_lines_are_throttled():
    now = [0.0]
    lines: list[str] = []
    progress = Progress(
        "bank and oracle", 1000, lines.append, "rollout steps", every=10.0, clock=lambda: now[0]
    )
    for t, done in ((1.0, 10), (9.9, 100), (10.0, 250), (15.0, 300), (20.0, 500), (40.0, 2000)):
        now[0] = t
        progress(done)
    assert lines == [
        "bank and oracle: 25% (250 of about 1,000 rollout steps), 10s elapsed, about 30s left",
        "bank and oracle: 50% (500 of about 1,000 rollout steps), 20s elapsed, about 20s left",
        "bank and oracle: 99% (2,000 of about 1,000 rollout steps), 40s elapsed, about 0s left",
    ]
    now[0], lines[:] = 0.0, []
    budget = Progress("reference", 400, lines.append, "episodes", upto=True, clock=lambda: now[0])
    now[0] = 12.0
    budget(100)
    assert lines == ["reference: 25% (100 of at most 400 episodes), 12s elapsed, at most 36s left"]


# --- long episodes -------------------------------------------------------------------------------


def test_long_episode_defaults_shrink_only_what_was_not_given():
    mc = MeasureConfig()
    # the 2-state model at the 1000-step cap: 2 candidates x 2 x (up to 459 steps) per step
    work = EpisodeWork(1000.0, 1.415e6)
    assert long_episode_defaults(mc, replace(work, mean_length=LONG_EPISODE)) == (mc, None)
    small, note = long_episode_defaults(mc, work)
    small.validate()  # one rollout leaves nothing for the noise correction: it is off
    assert (small.batch_sizes, small.draws, small.oracle_rollouts) == ((1, 2), 8, 1)
    assert not small.noise_correction
    assert small.draws * small.max_batch * work.oracle_steps <= ORACLE_STEP_BUDGET
    assert small.fit.episodes_per_update == 3 and small.fit.updates == mc.fit.updates
    assert small.refits == 2 and small.ref_max_episodes * 1000 == REFERENCE_STEP_BUDGET
    assert "about 1000 steps" in note and "set any of them" in note
    assert "no oracle noise correction" in note and "2 critic fits" in note
    # a cheaper oracle stops earlier on the ladder, with its noise correction
    mid, _ = long_episode_defaults(mc, EpisodeWork(300.0, 1e5))
    assert (mid.batch_sizes, mid.draws, mid.oracle_rollouts) == ((1, 2, 4), 16, 2)
    assert mid.noise_correction
    given = {"draws", "refits", "ref_max_episodes", "oracle_rollouts"}
    kept, _ = long_episode_defaults(
        replace(mc, draws=64, refits=3, oracle_rollouts=2), work, given=given
    )
    assert kept.draws == 64 and kept.batch_sizes == (1, 2) and kept.oracle_rollouts == 2
    assert kept.refits == 3 and kept.ref_max_episodes == mc.ref_max_episodes
    assert kept.noise_correction
    # without oracle estimators only the critics and the reference shrink
    learned, _ = long_episode_defaults(replace(mc, estimators=("mc", "hopg", "shpg")), work)
    assert learned.draws == mc.draws and learned.fit.episodes_per_update == 3
    # Cleaner's episodes last 200 steps: its defaults stay
    cleaner, _ = defaults_for("cleaner")
    assert long_episode_defaults(cleaner, EpisodeWork(200.0, 2e4)) == (cleaner, None)


def test_a_two_state_model_without_ends_at_the_1000_step_cap_is_bounded(tmp_path):
    """The default measurement of `gradvar measure` (with the long-episode defaults) plans
    tens of millions of rollout steps rather than billions, with a reported bias bound, and
    a few million env steps."""
    path = write(tmp_path, TWO_STATES, "two.pomdp")
    loaded = tiny_agent(path, 1000)
    mc, _ = defaults_for(path)
    names = ("mc", "hopg", "shpg", "hopg-oracle", "shpg-oracle", "state")
    kinds = ("h", "hs", "s")
    before = Planner.make(loaded, replace(mc, oracle_horizon=None), names, kinds)
    assert before.stages["bank and oracle"].rollout_steps > 2e9
    work = episode_work(loaded, mc)
    assert work.mean_length == before.mean_length == 1000
    mc, note = long_episode_defaults(mc, work)
    after = Planner.make(loaded, mc, names, kinds)
    assert after.horizon.horizon == 459
    assert after.horizon.bias_bound == pytest.approx(truncation_bias_bound(0.99, 459, 1000, 1.0))
    assert after.horizon.bias_bound < 1.0
    assert after.stages["bank and oracle"].rollout_steps <= ORACLE_STEP_BUDGET
    assert after.stages["reference"].env_steps <= REFERENCE_STEP_BUDGET
    assert sum(p.env_steps for p in after.stages.values()) < 2.5e6
    # the plan's time is what its stages add up to, the reference's an upper bound
    line = after.line(0)
    total = sum(p.seconds for p in after.stages.values())
    assert f"at most about {format_seconds(total)}" in line and "reference at most" in line


def test_a_measurement_with_the_smallest_long_episode_defaults_runs(tmp_path):
    """The 2-state model at the 1000-step cap, measured end to end with the config the
    long-episode defaults give (one rollout, no noise correction), its budgets made tiny."""
    path = write(tmp_path, TWO_STATES, "two.pomdp")
    loaded = tiny_agent(path, 1000)
    mc, _ = defaults_for(path)
    mc, _ = long_episode_defaults(mc, episode_work(loaded, mc))
    assert mc.oracle_rollouts == 1 and not mc.noise_correction
    tiny = dict(draws=4, ref_max_episodes=64, ref_episodes=8, oracle_horizon=20, n_boot=50)
    mc = replace(mc, fit=replace(mc.fit, updates=3), **tiny)
    result = measure_checkpoint(loaded, mc)
    assert result["meta"]["oracle_horizon"]["horizon"] == 20
    assert result["meta"]["oracle_horizon"]["bias_bound"] > 0
    oracle = result["verdict"]["oracle"]
    assert not oracle["noise_corrected"]
    assert math.isfinite(oracle["variance_ratio_shpg_over_hopg"])


@pytest.mark.slow
def test_the_default_command_on_a_two_state_model_at_the_1000_step_cap(tmp_path, capsys):
    """`gradvar measure --env two.pomdp` as a new user runs it: training and measuring take
    minutes, not hours (about 10 on one core)."""
    path = write(tmp_path, TWO_STATES, "two.pomdp")
    out = tmp_path / "m"
    started = time.perf_counter()
    assert main(["measure", "--env", path, "--out", str(out), "--threads", "1"]) == 0
    assert time.perf_counter() - started < 20 * 60
    captured = capsys.readouterr()
    assert "plan for the checkpoint" in captured.err
    assert "episodes last about 1000 steps" in captured.out
    assert "oracle rollouts stop after 459 steps" in captured.out
    checkpoint = json.loads((out / "verdict.json").read_text())["checkpoints"][0]
    assert checkpoint["oracle_horizon"]["horizon"] == 459
