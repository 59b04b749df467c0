"""The real `gradvar measure` entry point with tiny budgets: outputs, verdict, bad input."""

import json
from pathlib import Path

import pandas as pd
import pytest
import torch

import agents
from agents.config import resolve
from gradvar.cli import main
from gradvar.measure.plan import truncation_bias_bound

TINY = [
    "--batch-sizes",
    "1,2",
    "--draws",
    "8",
    "--ref-episodes",
    "40",
    "--ref-max-seconds",
    "1",
    "--oracle-rollouts",
    "8",
    "--fit-updates",
    "3",
]
SUMMARY_COLUMNS = {
    "checkpoint_steps",
    "estimator",
    "batch_size",
    "trace_cov",
    "per_episode_variance",
    "cos_ref_mean",
    "cos_ref_lo",
    "cos_ref_hi",
    "pairwise_cos",
    "rel_error",
    "bias_rel",
    "bias_rel_se",
    "noise_scale",
    "trace_cov_noise",
    "trace_cov_exact",
    "cos_true_mean",
    "cos_true_lo",
    "cos_true_hi",
    "fit",
    "form",
    "bias_sq",
    "bias_sq_se",
    "mse",
}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "hh3"
    cfg = resolve(
        "heavenhell-3",
        "asym-ac",
        dict(
            steps=300,
            episodes_per_update=4,
            hidden_size=16,
            embed_size=8,
            head_sizes=(32,),
            max_episode_steps=30,
            checkpoint_every=2,
            eval_episodes=4,
            shadow_critic=True,
        ),
    )
    return agents.train(cfg, out)


def test_measure_a_run_writes_every_output(run, tmp_path, capsys):
    out = tmp_path / "m"
    assert (
        main(
            ["measure", "--run", str(run), "--checkpoints", "start,final", "--out", str(out), *TINY]
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert "per-unit variance" in printed and "verdict:" in printed
    summary = pd.read_parquet(out / "summary.parquet")
    assert SUMMARY_COLUMNS <= set(summary.columns)
    refits = {"hopg@2", "hopg@3", "shpg@2", "shpg@3"}
    assert set(summary.estimator) == {
        "mc",
        "mc-baseline",
        "hopg",
        "shpg",
        "hopg-oracle",
        "shpg-oracle",
        "state",
        *refits,
    }
    assert set(summary.form) == {"q", "advantage"}
    assert set(summary.batch_size) == {1, 2}
    # bias is 0 for the unbiased estimators and measured (finite) for the learned ones
    unbiased = summary[summary.estimator.isin(["mc", "mc-baseline", "hopg-oracle", "shpg-oracle"])]
    assert (unbiased.bias_sq == 0).all() and (unbiased.mse == unbiased.trace_cov).all()
    learned = summary[summary.estimator.isin(["hopg", "shpg", *refits])]
    assert learned.bias_sq.notna().all()
    assert (learned.mse == learned.trace_cov + learned.bias_sq).all()
    kept = [s for s, _ in agents.list_checkpoints(run)]
    assert set(summary.checkpoint_steps) == {kept[0], kept[-1]}
    estimates = pd.read_parquet(out / "estimates.parquet")
    one = summary[
        (summary.estimator == "mc")
        & (summary.form == "q")
        & (summary.batch_size == 1)
        & (summary.checkpoint_steps == kept[-1])
    ].iloc[0]
    rows = estimates[
        (estimates.estimator == "mc")
        & (estimates.form == "q")
        & (estimates.batch_size == 1)
        & (estimates.checkpoint_steps == kept[-1])
    ]
    assert len(rows) == one["n_draws"] == 16
    assert rows["cos_ref"].mean() == pytest.approx(one["cos_ref_mean"])
    decomposition = pd.read_parquet(out / "decomposition.parquet")
    assert {
        "oracle_variance_gap",
        "state_sampling_term",
        "hopg_critic_error",
        "shpg_critic_error",
        "hopg_bias_sq",
        "shpg_bias_sq@3",
        "critic_value_mse_h",
        "critic_value_mse_hs",
    } <= set(decomposition.term)
    verdict = json.loads((out / "verdict.json").read_text())
    assert len(verdict["checkpoints"]) == 2
    for v in verdict["checkpoints"]:
        assert v["statement"] and v["learned"]["lower_variance"] in {"shpg", "hopg", "tie"}
        assert v["oracle"]["variance_ratio_lo"] <= v["oracle"]["variance_ratio_hi"]
        assert v["oracle"]["noise_corrected"] and not v["learned"]["noise_corrected"]
        assert set(v["forms"]) == {"q", "advantage"} and v["form"] == "q"
        assert v["forms"]["q"]["learned"] == v["learned"]
        assert v["learned"]["refits"] == 3 and len(v["learned"]["variance_ratio_per_fit"]) == 3
        assert v["learned"]["lower_mse"] in {"shpg", "hopg", "tie"}
        assert "Q form" in v["statement"] and "Advantage form" in v["statement"]
        ref = v["reference"]
        assert ref["streamed"] and ref["stopped_by"] in {"target", "episodes", "seconds"}
        assert ref["groups"] == 8 and "grad_sq_norm" in ref
    config = json.loads((out / "config.json").read_text())
    assert config["measure"]["draws"] == 8 and config["runs"][0]["agent"] == "asym-ac"
    assert {"package_version", "source_commit", "machine"} <= set(config)


def test_the_config_records_the_code_that_started_the_measurement(run, tmp_path, monkeypatch):
    """A checkout that moves on while a measurement runs (hours on long episodes) does not
    change the version and commit it records: they are read before the first checkpoint."""
    import gradvar.measure.run as measure_run

    done = {"measured": False}
    real = measure_run.measure_checkpoint

    def measured(*args, **kwargs):
        result = real(*args, **kwargs)
        done["measured"] = True
        return result

    monkeypatch.setattr(measure_run, "measure_checkpoint", measured)
    monkeypatch.setattr(
        measure_run, "package_version", lambda: "9.9" if done["measured"] else "1.0"
    )
    monkeypatch.setattr(
        measure_run, "source_commit", lambda: "moved" if done["measured"] else "start"
    )
    out = tmp_path / "m"
    assert (
        main(["measure", "--run", str(run), "--checkpoints", "final", *TINY, "--out", str(out)])
        == 0
    )
    config = json.loads((out / "config.json").read_text())
    assert (config["package_version"], config["source_commit"]) == ("1.0", "start")


def test_refuses_to_overwrite_and_rejects_bad_requests(run, tmp_path, capsys):
    out = tmp_path / "m"
    assert (
        main(["measure", "--run", str(run), "--out", str(out), *TINY, "--estimators", "mc,hopg"])
        == 0
    )
    capsys.readouterr()
    assert main(["measure", "--run", str(run), "--out", str(out), *TINY]) == 2
    assert "already holds finished measurement results" in capsys.readouterr().err
    assert (
        main(
            [
                "measure",
                "--run",
                str(run),
                "--out",
                str(tmp_path / "x"),
                *TINY,
                "--estimators",
                "mc,gae",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "unknown estimator(s) ['gae']" in err and "shpg-oracle" in err
    assert (
        main(
            [
                "measure",
                "--run",
                str(run),
                "--out",
                str(tmp_path / "y"),
                *TINY,
                "--checkpoints",
                "123",
            ]
        )
        == 2
    )
    assert "no checkpoint at 123 steps" in capsys.readouterr().err
    assert main(["measure", "--out", str(tmp_path / "z")]) == 2
    assert "give --env" in capsys.readouterr().err


def test_transition_units_and_advantage_form(run, tmp_path):
    out = tmp_path / "t"
    assert (
        main(
            [
                "measure",
                "--run",
                str(run),
                "--out",
                str(out),
                *TINY,
                "--unit",
                "transitions",
                "--form",
                "advantage",
                "--critics",
                "run",
                "--estimators",
                "mc,hopg,shpg,hopg-oracle,shpg-oracle",
            ]
        )
        == 0
    )
    summary = pd.read_parquet(out / "summary.parquet")
    assert set(summary.unit) == {"transitions"} and set(summary.form) == {"advantage"}
    assert summary.per_episode_variance.notna().all()


@pytest.mark.parametrize("env", [pytest.param("car-flag", marks=pytest.mark.slow), "tiger"])
def test_measure_trains_a_default_policy_first(tmp_path, env):
    name = env
    if env == "tiger":
        path = Path(__file__).resolve().parents[2].parent / "shared" / "reference" / "pomdps"
        if not (path / "tiger.pomdp").exists():
            pytest.skip(f"reference pomdps not found at {path}")
        name = str(path / "tiger.pomdp")
    out = tmp_path / "m"
    assert main(["measure", "--env", name, "--out", str(out), "--train-steps", "300", *TINY]) == 0
    assert (out / "train" / "DONE").exists() and (out / "verdict.json").exists()


@pytest.mark.slow
def test_the_readme_main_command(tmp_path, monkeypatch, capsys):
    """`gradvar measure --env cleaner` exactly as the README gives it (minutes)."""
    monkeypatch.chdir(tmp_path)
    assert main(["measure", "--env", "cleaner"]) == 0
    assert "verdict:" in capsys.readouterr().out
    verdict = json.loads((tmp_path / "results" / "measure-cleaner" / "verdict.json").read_text())
    oracle = verdict["checkpoints"][0]["oracle"]
    # Cleaner's belief is a point mass: with exact critics HOPG and SHPG coincide
    assert oracle["variance_ratio_shpg_over_hopg"] == pytest.approx(1.0)


@pytest.mark.parametrize("given,stored", [(None, "td0"), ("run", None), ("mc", "mc")])
def test_q_estimator_option_records_what_the_measurement_used(run, tmp_path, given, stored):
    out = tmp_path / "m"
    extra = [] if given is None else ["--q-estimator", given]
    assert (
        main(
            [
                "measure",
                "--run",
                str(run),
                "--checkpoints",
                "final",
                "--out",
                str(out),
                *TINY,
                *extra,
            ]
        )
        == 0
    )
    assert json.loads((out / "config.json").read_text())["measure"]["q_estimator"] == stored


def test_device_cpu_is_the_default_path_and_cuda_without_a_gpu_is_one_line(
    run, tmp_path, monkeypatch, capsys
):
    # a reference stopped by its episodes, not its seconds (which depend on the speed)
    budget = ["--ref-max-seconds", "600", "--ref-max-episodes", "64"]
    args = [*TINY, *budget, "--estimators", "mc,hopg,shpg-oracle"]
    out, default = tmp_path / "cpu", tmp_path / "default"
    assert main(["measure", "--run", str(run), "--out", str(out), *args, "--device", "cpu"]) == 0
    assert main(["measure", "--run", str(run), "--out", str(default), *args]) == 0
    assert json.loads((out / "config.json").read_text())["measure"]["device"] == "cpu"
    for name in ("summary", "estimates", "decomposition"):
        frame = pd.read_parquet(out / f"{name}.parquet")
        pd.testing.assert_frame_equal(frame, pd.read_parquet(default / f"{name}.parquet"))
    capsys.readouterr()
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    bad = tmp_path / "cuda"
    assert main(["measure", "--run", str(run), "--out", str(bad), *TINY, "--device", "cuda"]) == 2
    assert (
        capsys.readouterr().err == "gradvar measure: error: cuda requested but no GPU is visible\n"
    )
    assert not bad.exists()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_train_and_measure_on_cuda(tmp_path):
    """Where a GPU is visible: the default training run and the measurement on it, every
    estimator; checkpoints hold CPU tensors and load without a GPU."""
    out = tmp_path / "m"
    args = ["--env", "heavenhell-3", "--train-steps", "300", "--device", "cuda"]
    assert main(["measure", *args, "--out", str(out), *TINY]) == 0
    assert json.loads((out / "train" / "config.json").read_text())["device"] == "cuda"
    assert json.loads((out / "config.json").read_text())["measure"]["device"] == "cuda"
    assert (out / "verdict.json").exists()
    data = agents.load_checkpoint(out / "train" / "checkpoints" / "latest.pt")
    assert all(v.device.type == "cpu" for v in data["agent"].values())
    assert next(agents.load(out / "train").agent.parameters()).device.type == "cpu"


def test_the_plan_progress_and_oracle_horizon_are_printed_and_recorded(run, tmp_path, capsys):
    out = tmp_path / "h"
    estimators = ["--estimators", "hopg-oracle,shpg-oracle", "--oracle-horizon", "5"]
    assert main(["measure", "--run", str(run), "--out", str(out), *TINY, *estimators]) == 0
    captured = capsys.readouterr()
    assert captured.err.startswith("plan for the checkpoint at ")
    assert "oracle rollout steps; at most about " in captured.err
    for stage in ("critics", "reference", "bank and oracle", "gradients"):
        assert f"\n{stage}: done in " in captured.err
    assert "oracle rollouts stop after 5 steps: each oracle value is within " in captured.out
    assert "time: plan " in captured.out and "gradients " in captured.out
    assert "(planned at most " in captured.out  # the streamed reference's budget
    checkpoint = json.loads((out / "verdict.json").read_text())["checkpoints"][0]
    horizon = checkpoint["oracle_horizon"]
    assert horizon["setting"] == 5 and horizon["horizon"] == 5
    gamma = agents.load_file(checkpoint["checkpoint"]).config.gamma
    bound = truncation_bias_bound(gamma, 5, 30, horizon["reward_bound"])
    assert horizon["bias_bound"] == pytest.approx(bound) and bound > 0
    stages = checkpoint["plan"]["stages"]
    assert list(stages) == ["critics", "reference", "bank and oracle", "gradients"]
    assert all(s["seconds"] == checkpoint["seconds"][name] for name, s in stages.items())
