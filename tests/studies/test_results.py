"""gradvar.report.results: finding runs, measurements and sweep datasets; the derived tables."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pandas as pd
import pytest

import envs
from agents.io import atomic_write_parquet
from gradvar.report import results as gr


def test_discovery_finds_nested_runs_and_measurements(results_dir, layout):
    found = gr.discover(results_dir)
    assert sorted(r.key for r in found.runs) == sorted(
        (layout.env, a, s) for a in layout.agents for s in layout.seeds
    )
    assert all(r.finished for r in found.runs)
    assert [m.key for m in found.measurements] == [(layout.env, "asym-ac", 0)]
    assert set(found.variants().values()) == set(layout.agents)  # same config: plain names
    metrics = found.metrics()
    assert {"env", "agent", "seed", "variant", "run"} <= set(metrics.columns)
    assert metrics.groupby("run")["kind"].count().size == 4
    grads = found.gradients()
    # binned (training_log.binned): bins with every update's cosine, the reference rows whole
    bins = grads[grads["kind"] == "train"]
    assert grads["run"].nunique() == 4 and bins["cos_hopg_shpg"].notna().all()
    assert grads.groupby("run")["kind"].apply(lambda k: set(k) == {"train", "ref"}).all()
    assert set(found.summary()["critics"]) == {"fitted"}
    with pytest.raises(
        gr.ResultsError,
        match=r"no results for env\(s\) shopping-5 under .*"
        r"heavenhell-3 and agent\(s\) asym-ac, sym-ac",
    ):
        found.select(envs="shopping-5,heavenhell-3")
    only = found.select(agents="sym-ac")
    assert {r.agent for r in only.runs} == {"sym-ac"} and not only.measurements
    # a measurement folder given itself is labelled by its name, not "."
    alone = gr.discover(results_dir / "measure" / "asym-ac-seed0")
    assert set(alone.summary()["measurement"]) == {"asym-ac-seed0"}


def test_runs_of_different_configs_are_never_averaged_as_seeds(results_dir, layout, tmp_path):
    for seed in layout.seeds:
        shutil.copytree(
            results_dir / layout.env / "sym-ac" / f"seed{seed}", tmp_path / f"lr-a{seed}"
        )
        other = tmp_path / f"lr-b{seed}"
        shutil.copytree(results_dir / layout.env / "sym-ac" / f"seed{seed}", other)
        config = json.loads((other / "config.json").read_text())
        (other / "config.json").write_text(json.dumps({**config, "actor_lr": 0.5}))
    found = gr.discover(tmp_path)
    labels = sorted(set(found.variants().values()))
    assert labels == [f"sym-ac (actor_lr={config['actor_lr']})", "sym-ac (actor_lr=0.5)"]
    assert set(gr.final_returns(found.metrics())["runs"]) == {2}


def test_where_a_run_ran_names_no_variant(results_dir, layout, tmp_path):
    """Seeds trained alone and in lockstep, on one device or another, pool as one variant."""
    for i, seed in enumerate(layout.seeds):
        run = tmp_path / f"seed{seed}"
        shutil.copytree(results_dir / layout.env / "sym-ac" / f"seed{seed}", run)
        config = json.loads((run / "config.json").read_text())
        where = {"lockstep": 4, "threads": 2} if i % 2 else {"lockstep": 1, "device": "cuda"}
        (run / "config.json").write_text(json.dumps({**config, **where}))
    found = gr.discover(tmp_path)
    assert sorted(set(found.variants().values())) == ["sym-ac"]


def _sweep_dataset(results_dir, layout, out) -> None:
    """The layout `gradvar sweep` writes, from the real runs' metrics."""
    for agent in layout.agents:
        for seed in layout.seeds:
            frame = pd.read_parquet(
                results_dir / layout.env / agent / f"seed{seed}" / "metrics.parquet"
            )
            frame.insert(0, "job_id", f"{agent}-{seed}")
            part = (
                out
                / "dataset"
                / "metrics"
                / f"env={layout.env}"
                / f"agent={agent}"
                / f"seed={seed}"
                / f"part-{agent}-{seed}.parquet"
            )
            atomic_write_parquet(part, frame)


def test_a_sweep_dataset_is_read_once(results_dir, layout, tmp_path):
    both = tmp_path / "both"
    shutil.copytree(results_dir / layout.env, both / "jobs" / layout.env)
    _sweep_dataset(results_dir, layout, both)
    found = gr.discover(both)
    assert len(found.runs) == 4 and found.dataset_metrics is None  # run dirs win: no duplicates
    alone = tmp_path / "alone"
    _sweep_dataset(results_dir, layout, alone)
    found = gr.discover(alone)
    assert sorted(r.key for r in found.runs) == sorted(
        (layout.env, a, s) for a in layout.agents for s in layout.seeds
    )
    metrics = found.metrics()
    direct = pd.read_parquet(results_dir / layout.env / "asym-ac" / "seed1" / "metrics.parquet")
    mine = metrics[metrics["run"] == "dataset:asym-ac-1"]
    np.testing.assert_array_equal(mine["return_mean"].to_numpy(), direct["return_mean"].to_numpy())
    assert set(gr.final_returns(metrics)["runs"]) == {2}


def test_seed_curves_average_runs_on_their_common_range():
    rows = pd.DataFrame(
        {
            "g": "x",
            "run": ["a"] * 3 + ["b"] * 3,
            "env_steps": [0, 10, 20, 5, 15, 30],
            "y": [1.0, 1.0, 1.0, 3.0, 3.0, 3.0],
        }
    )
    curves = gr.seed_curves(rows, "y", ["g"], points=5, smooth=0.0)
    assert curves["env_steps"].tolist() == [5, 8.75, 12.5, 16.25, 20]
    assert np.allclose(curves["mean"], 2.0) and np.allclose(curves["sd"], np.sqrt(2))
    assert (curves["n"] == 2).all()
    half = 12.706204736174707 * np.sqrt(2) / np.sqrt(2)  # t(0.975, 1) sd / sqrt(n)
    assert np.allclose(curves["ci_hi"] - curves["mean"], half)


def test_trailing_window_mean():
    x = np.array([0.0, 1.0, 2.0, 3.0])
    y = np.array([0.0, 2.0, 4.0, 6.0])
    assert gr.window_mean(x, y, 1.5).tolist() == [0.0, 1.0, 3.0, 5.0]
    assert gr.window_mean(x, y, 0).tolist() == y.tolist()


def test_optimal_returns():
    assert envs.optimal_return("heavenhell-3") == 1.0
    assert envs.optimal_return("shopping-5") == 4.0 and envs.optimal_return("cleaner") == 71.0
    assert envs.optimal_return("tiger") is None
    assert set(envs.OPTIMAL_RETURNS) == set(envs.names())


def test_verdicts_know_the_training_stage(results_dir):
    verdicts = gr.discover(results_dir).verdicts()
    # the fixture measures the start and final checkpoints, each in the Q and advantage forms
    assert len(verdicts) == 4 and sorted(verdicts["form"]) == ["advantage"] * 2 + ["q"] * 2
    assert (verdicts["budget_steps"] == 600).all()
    # the last update may overshoot the budget by up to one batch of 4 episodes of <= 30 steps
    stages = sorted(verdicts["stage"])
    assert stages == [0.0, 0.0, pytest.approx(1.1, abs=0.1), pytest.approx(1.1, abs=0.1)]
    assert verdicts["policy_return"].between(-1, 1).all()


def test_across_seeds_pools_by_stage_with_an_interval_over_seeds():
    def row(seed, stage, learned, side, oracle=1.0):
        return {
            "env": "heavenhell-3",
            "agent": "asym-ac",
            "critics": "fitted",
            "seed": seed,
            "stage": stage,
            "checkpoint_steps": int(stage * 1000) + seed,
            "policy_return": float(seed),
            "learned_variance_ratio": learned,
            "learned_lower_variance": side,
            "oracle_variance_ratio": oracle,
            "oracle_lower_variance": "tie",
        }

    verdicts = pd.DataFrame(
        [
            row(0, 0.5, 2.0, "hopg"),
            row(1, 0.5, 8.0, "hopg"),
            row(2, 0.5, 0.5, "shpg"),
            row(0, 1.0, 1.5, "tie"),
        ]
    )
    # a seed measured twice at one stage counts once, with its later checkpoint
    twice = row(2, 0.5, 100.0, "hopg") | {"checkpoint_steps": 400}
    verdicts = pd.concat([verdicts, pd.DataFrame([twice])], ignore_index=True)
    pooled = gr.across_seeds(verdicts).set_index("stage")
    mid, end = pooled.loc[0.5], pooled.loc[1.0]
    assert mid["seeds"] == 3 and mid["policy_return"] == pytest.approx(1.0)
    assert mid["learned_ratio"] == pytest.approx(2.0)  # (2 * 8 * 0.5) ** (1/3)
    half = 4.302652729911275 * np.log([2.0, 8.0, 0.5]).std(ddof=1) / np.sqrt(3)
    assert (mid["learned_ratio_lo"], mid["learned_ratio_hi"]) == pytest.approx(
        (2.0 * np.exp(-half), 2.0 * np.exp(half))
    )
    assert (mid["learned_shpg_lower"], mid["learned_hopg_lower"], mid["learned_tie"]) == (1, 2, 0)
    assert mid["checkpoint_steps"] == "500-502" and mid["oracle_tie"] == 3
    assert end["seeds"] == 1 and np.isnan(end["learned_ratio_lo"])
    assert gr.across_seeds(pd.DataFrame()).empty  # a folder without verdicts
    # a seed without a ratio (an estimator not measured) is left out of the interval, and said so
    gap = pd.concat([verdicts, pd.DataFrame([row(3, 0.5, np.nan, None)])], ignore_index=True)
    pooled = gr.across_seeds(gap).set_index("stage")
    assert (pooled.loc[0.5, "seeds"], pooled.loc[0.5, "learned_seeds"]) == (4, 3)
    assert pooled.loc[0.5, "learned_ratio"] == pytest.approx(2.0)
    assert (
        gr.across_seeds_table(gr.across_seeds(gap))["learned: Var[SHPG]/Var[HOPG] over seeds"]
        .tolist()[0]
        .endswith("(3 of 4 seeds)")
    )
    table = gr.across_seeds_table(gr.across_seeds(verdicts))
    assert table["learned: Var[SHPG]/Var[HOPG] over seeds"].tolist()[1] == "1.5"
    assert table["stage (of budget)"].tolist() == ["50%", "100%"]


def test_verdict_table_shows_infinite_bounds_and_intervals_without_a_point():
    """A ratio whose denominator cannot be told from 0 has the interval [lo, inf]; one whose
    side is estimated <= 0 has no point estimate but still an interval: both are shown."""
    verdicts = pd.DataFrame(
        [
            {
                "env": "car-flag",
                "agent": "asym-ac",
                "seed": 0,
                "critics": "fitted",
                "form": "advantage",
                "checkpoint_steps": 200,
                "learned_variance_ratio": 0.363,
                "learned_variance_ratio_lo": 0.295,
                "learned_variance_ratio_hi": 0.453,
                "learned_lower_variance": "shpg",
                "learned_mse_ratio": np.nan,
                "learned_mse_ratio_lo": 0.0,
                "learned_mse_ratio_hi": np.inf,
                "oracle_variance_ratio": 12.4,
                "oracle_variance_ratio_lo": 3.63,
                "oracle_variance_ratio_hi": np.inf,
                "oracle_lower_variance": "hopg",
                "sec33_claim_holds": True,
                "sec33_explanation_holds": False,
            }
        ]
    )
    row = gr.verdict_table(verdicts).iloc[0]
    assert row["learned: Var[SHPG]/Var[HOPG]"] == "0.363 [0.295, 0.453]"
    assert row["oracle: Var[SHPG]/Var[HOPG]"] == "12.4 [3.63, inf]"
    assert row["learned: MSE[SHPG]/MSE[HOPG]"] == "– [0, inf]"


def test_across_seeds_never_pools_two_measurement_settings():
    def row(seed, learned, setting, steps=1000, where="m"):
        return {
            "env": "cleaner",
            "agent": "asym-ac",
            "critics": "fitted",
            "seed": seed,
            "setting": setting,
            "measurement": where,
            "stage": 1.0,
            "checkpoint_steps": steps,
            "policy_return": 0.0,
            "learned_variance_ratio": learned,
            "learned_lower_variance": "hopg",
            "oracle_variance_ratio": 1.0,
            "oracle_lower_variance": "tie",
        }

    episodes, transitions = "episodes, form q", "transitions, form q"
    verdicts = pd.DataFrame(
        [
            row(1, 2.0, episodes),
            row(1, 0.5, transitions),
            row(2, 2.2, episodes),
            row(3, 1.8, episodes),
        ]
    )
    pooled = gr.across_seeds(verdicts).set_index("setting")
    assert pooled.loc[episodes, "seeds"] == 3 and pooled.loc[transitions, "seeds"] == 1
    assert pooled.loc[episodes, "learned_ratio"] == pytest.approx((2.0 * 2.2 * 1.8) ** (1 / 3))
    assert gr.across_seeds_table(gr.across_seeds(verdicts))["measurement"].tolist() == [
        episodes,
        transitions,
    ]
    # one checkpoint measured twice alike (a copied folder) counts once; measured twice with
    # different results, it is refused rather than one of them kept by folder order
    copied = pd.concat([verdicts, pd.DataFrame([row(2, 2.2, episodes, where="copy")])])
    assert gr.across_seeds(copied).set_index("setting").loc[episodes, "seeds"] == 3
    again = pd.concat([verdicts, pd.DataFrame([row(2, 9.0, episodes, where="again")])])
    with pytest.raises(ValueError, match="measured more than once.*m, again"):
        gr.across_seeds(again)


def test_setting_label_names_what_changes_the_estimand():
    base = {"unit": "episodes", "form": "q", "q_estimator": None, "oracle_rollouts": 1}
    labels = {
        gr.setting_label(base | change)
        for change in (
            {},
            {"unit": "transitions"},
            {"form": "advantage"},
            {"q_estimator": "mc"},
            {"oracle_rollouts": 16},
        )
    }
    assert len(labels) == 5
    assert gr.setting_label(base | {"draws": 64, "n_boot": 10}) == gr.setting_label(base)
    # "the run's" estimator is named, with its lambda: runs of other estimators do not pool
    run = {"q_estimator": "td-lambda", "td_lambda": 0.7}
    assert "Q td-lambda 0.7" in gr.setting_label(base, run)
    assert gr.setting_label(base, run) != gr.setting_label(base, run | {"td_lambda": 0.9})
    assert "Q td0" in gr.setting_label(base | {"q_estimator": "td0"}, run)


def test_the_stage_of_an_extended_run_uses_its_largest_budget(tmp_path):
    # checkpoints written before `gradvar train --resume --steps 3000000` hold budget 1.5M
    config = {
        "checkpoints": ["a.pt", "b.pt"],
        "measure": {"critics": "fitted"},
        "runs": [{"steps": 1_500_000}, {"steps": 3_000_000}],
    }
    verdict = {"checkpoints": [{"checkpoint_steps": 150_000}, {"checkpoint_steps": 3_000_000}]}
    found = gr.Results(
        tmp_path,
        [],
        [gr.Measurement(tmp_path / "m", "heavenhell-3", "asym-ac", 0, config, verdict)],
    )
    assert found.verdicts()["stage"].tolist() == [0.05, 1.0]


@pytest.mark.parametrize("same_run", ["sweep_job", "run_folder"])
def test_the_stage_of_an_extended_run_measured_a_checkpoint_at_a_time(tmp_path, same_run):
    """A sweep measures each checkpoint on its own: the budget of a run extended from 1.5M to
    3M env steps is the largest over every measurement of that run, so its 1.5M checkpoint is
    at 50%, not at 100% of the budget its own config records. Another run of the same seed
    (another job, another run folder) keeps its own budget."""

    def measured(name, run, steps, budget):
        ckpt = f"{run}/checkpoints/step_{steps:010d}.pt"
        config = {"checkpoints": [ckpt], "measure": {}, "runs": [{"steps": budget}]}
        if same_run == "sweep_job":
            config["sweep_job"] = run
        verdict = {"checkpoints": [{"checkpoint_steps": steps}]}
        return gr.Measurement(tmp_path / name, "shopping-6", "asym-ac", 0, config, verdict)

    found = gr.Results(
        tmp_path,
        [],
        [
            measured("mid", "job-a", 1_500_000, 1_500_000),
            measured("final", "job-a", 3_000_000, 3_000_000),
            measured("other", "job-b", 1_500_000, 1_500_000),
        ],
    )
    assert found.verdicts()["stage"].tolist() == [0.5, 1.0, 1.0]


def test_stored_verdicts_are_stated_with_todays_rules(tmp_path):
    # a verdict.json of an earlier version: a tie it called a failed claim
    tie = {
        "variance_ratio_shpg_over_hopg": 0.98,
        "variance_ratio_lo": 0.9,
        "variance_ratio_hi": 1.07,
        "lower_variance": "tie",
    }
    oracle = tie | {
        "variance_ratio_shpg_over_hopg": 1.0,
        "variance_ratio_lo": 1.0,
        "variance_ratio_hi": 1.0,
    }
    old = {
        "checkpoint_steps": 1000,
        "learned": tie,
        "oracle": oracle,
        "ref_bank_too_small": False,
        "ref_split_half_cos": 0.995,
        "sec33_explanation_holds": False,
        "statement": "Sec. 3.3's claim does not hold here: SHPG does not have lower variance",
    }
    config = {"measure": {"critics": "fitted", "unit": "episodes"}, "runs": [{"steps": 1000}]}
    found = gr.Results(
        tmp_path,
        [],
        [gr.Measurement(tmp_path / "m", "cleaner", "asym-ac", 0, config, {"checkpoints": [old]})],
    )
    row = found.verdicts().iloc[0]
    assert row["sec33_claim_holds"] is None and row["sec33_explanation_holds"] is None
    assert "neither supported nor refuted" in row["statement"]
    assert "does not hold" not in row["statement"]


def test_across_seeds_never_pools_two_training_configs_or_budgets():
    def row(seed, learned, training="", budget=1000):
        return {
            "env": "cleaner",
            "agent": "asym-ac",
            "critics": "fitted",
            "seed": seed,
            "setting": "episodes",
            "training": training,
            "budget_steps": budget,
            "stage": 0.5,
            "checkpoint_steps": budget // 2,
            "policy_return": 0.0,
            "learned_variance_ratio": learned,
            "learned_lower_variance": "hopg",
            "oracle_variance_ratio": 1.0,
            "oracle_lower_variance": "tie",
        }

    verdicts = pd.DataFrame(
        [row(1, 2.0), row(2, 2.2), row(3, 0.5, "actor_lr=0.003"), row(4, 0.4, budget=50_000)]
    )
    pooled = gr.across_seeds(verdicts)
    assert sorted(pooled["seeds"]) == [1, 1, 2]
    same = pooled[(pooled["training"] == "") & (pooled["budget_steps"] == 1000)]
    assert same["learned_ratio"].iloc[0] == pytest.approx((2.0 * 2.2) ** 0.5)
    assert "actor_lr=0.003" in gr.across_seeds_table(pooled)["training"].tolist()


def test_training_labels_name_the_fields_in_which_runs_differ():
    base = {"env": "cleaner", "agent": "asym-ac", "seed": 1, "steps": 1000, "actor_lr": 1e-3}
    runs = [
        ("cleaner", "asym-ac", base),
        ("cleaner", "asym-ac", base | {"seed": 2}),
        ("cleaner", "asym-ac", base | {"actor_lr": 3e-3, "steps": 2000}),
        ("cleaner", "sym-ac", base | {"agent": "sym-ac"}),
    ]
    assert gr.differing_fields(runs, ignore={"steps"}) == [
        "actor_lr=0.001",
        "actor_lr=0.001",
        "actor_lr=0.003",
        "",
    ]


def test_setting_label_tells_critic_fitting_budgets_apart():
    fitted = {
        "unit": "episodes",
        "critics": "fitted",
        "fit": {"updates": 200, "episodes_per_update": 16, "lr": 1e-3},
    }
    longer = fitted | {"fit": fitted["fit"] | {"updates": 800}}
    assert "fitted 200 x 16 episodes" in gr.setting_label(fitted)
    assert gr.setting_label(fitted) != gr.setting_label(longer)
    assert "fitted" not in gr.setting_label(fitted | {"critics": "run"})
