"""The real training entry point with tiny budgets: outputs, determinism, resume, bad input."""

import importlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
import torch

import agents
from agents.a2c import Learner
from agents.checkpoint import save as save_checkpoint
from agents.config import AGENTS, ConfigError, TrainConfig, resolve
from agents.train import Counters, entropy_weight, take_due_milestones
from gradvar.cli import main

TIMING = ["wall_time", "steps_per_second"]


def tiny(env="heavenhell-3", agent="asym-ac", **kw) -> TrainConfig:
    small = dict(
        steps=600,
        episodes_per_update=4,
        hidden_size=16,
        embed_size=8,
        head_sizes=(32,),
        ais_hidden=16,
        max_episode_steps=50,
        checkpoint_every=2,
        eval_episodes=4,
        seed=3,
    )
    small.update(kw)
    return resolve(env, agent, small)


def metrics(run: Path) -> pd.DataFrame:
    return pd.read_parquet(run / "metrics.parquet").drop(columns=TIMING)


@pytest.mark.parametrize("agent", AGENTS)
def test_every_agent_trains_and_writes_its_outputs(tmp_path, agent):
    run = agents.train(tiny(agent=agent, shadow_critic=True), tmp_path / agent)
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["agent"] == agent and cfg["seed"] == 3 and "package_version" in cfg
    assert "source_commit" in cfg
    frame = pd.read_parquet(run / "metrics.parquet")
    train_rows = frame[frame.kind == "train"]
    assert train_rows["env_steps"].is_monotonic_increasing
    assert train_rows["env_steps"].iloc[-1] >= 600
    for col in (
        "update",
        "episodes",
        "return_mean",
        "length_mean",
        "actor_loss",
        "critic_loss",
        "shadow_loss",
        "entropy",
        "actor_grad_norm",
        "entropy_weight",
        "critic_explained_variance",
        "shadow_explained_variance",
        "steps_per_second",
    ):
        assert train_rows[col].notna().all(), col
    assert (train_rows["critic_explained_variance"] <= 1.0).all()
    if agent.endswith("-ais"):
        assert train_rows["ais_loss_total"].notna().all()
    assert (frame.kind == "eval").sum() >= 1
    assert {"eval_return_greedy", "eval_return_sampled"} <= set(frame.columns)
    assert (run / "DONE").exists()
    kept = agents.list_checkpoints(run)
    assert kept[0][0] == 0 and len(kept) >= 3
    loaded = agents.load(run)
    assert loaded.config.agent == agent
    batch = loaded.sample(5, seed=0)
    logp, _ = loaded.agent.log_probs(batch)
    assert logp.shape == batch.actions.shape and torch.all(logp <= 0)
    assert loaded.agent.values(batch).shape == batch.obs.shape[:2]


def test_same_seed_same_run(tmp_path):
    a = agents.train(tiny(), tmp_path / "a")
    b = agents.train(tiny(), tmp_path / "b")
    pd.testing.assert_frame_equal(metrics(a), metrics(b))
    wa, wb = agents.load(a).agent.state_dict(), agents.load(b).agent.state_dict()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    c = agents.train(tiny(seed=4), tmp_path / "c")
    assert not metrics(a)["return_mean"].equals(metrics(c)["return_mean"])


def test_one_step_episodes_give_no_nan(tmp_path):
    # Shopping with the item at the start cell ends after one buy; force length-1 cuts too
    run = agents.train(
        tiny(
            "shopping-5",
            "asym-ac-ais",
            max_episode_steps=1,
            bootstrap_truncation=True,
            detach_ais_targets=False,
        ),
        tmp_path / "r",
    )
    frame = metrics(run)
    numeric = frame[frame.kind == "train"].select_dtypes("number")
    numeric = numeric[[c for c in numeric.columns if not c.startswith("eval_")]]
    assert numeric.notna().all().all()
    assert (frame.kind == "eval").sum() == 1 and frame["eval_return_greedy"].notna().sum() == 1


def test_resume_after_sigkill_equals_uninterrupted(tmp_path):
    args = [
        "train",
        "--env",
        "heavenhell-3",
        "--agent",
        "asym-ac",
        "--steps",
        "30000",
        "--seed",
        "1",
        "--set",
        "episodes_per_update=4",
        "--set",
        "hidden_size=16",
        "--set",
        "embed_size=8",
        "--set",
        "head_sizes=[32]",
        "--set",
        "max_episode_steps=50",
        "--set",
        "checkpoint_every=5",
    ]
    full = tmp_path / "full"
    assert main(args + ["--out", str(full)]) == 0
    killed = tmp_path / "killed"
    cmd = [sys.executable, "-m", "gradvar.cli", *args, "--out", str(killed)]
    proc = subprocess.Popen(cmd, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    latest = killed / "checkpoints" / "latest.pt"
    deadline = time.time() + 120
    while time.time() < deadline and not latest.exists():
        time.sleep(0.05)
    assert latest.exists(), "the run never checkpointed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (killed / "DONE").exists(), "the run finished before it could be killed"
    assert main(args + ["--out", str(killed), "--resume"]) == 0
    pd.testing.assert_frame_equal(metrics(full), metrics(killed))
    wa = agents.load(full).agent.state_dict()
    wb = agents.load(killed).agent.state_dict()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


@pytest.mark.parametrize("seconds", [0.0, math.inf], ids=["file-every-checkpoint", "file-once"])
def test_resume_reads_the_rows_up_to_its_checkpoint(tmp_path, monkeypatch, seconds, crash_on_write):
    # 0: metrics.parquet is rewritten with every checkpoint, and the kill leaves it ahead of
    # latest.pt; inf: only the first checkpoint writes it, the rows since travel in latest.pt
    monkeypatch.setattr(importlib.import_module("agents.rowlog"), "WRITE_SECONDS", seconds)
    cfg = tiny(steps=3000)
    full = agents.train(cfg, tmp_path / "full")
    assert metrics(full)["update"].max() > 8
    killed = tmp_path / "killed"
    with pytest.raises(KeyboardInterrupt):
        agents.train(cfg, killed, hooks=(crash_on_write(4),))
    on_disk = len(pd.read_parquet(killed / "metrics.parquet"))
    data = agents.load_checkpoint(killed / "checkpoints" / "latest.pt")
    upto = data["metrics_rows"] + len(data["metrics_tail"])
    assert (on_disk > upto) if seconds == 0 else (on_disk < upto and data["metrics_tail"])
    lost = tmp_path / "lost"
    shutil.copytree(killed, lost)
    (lost / "metrics.parquet").unlink()
    with pytest.raises(agents.CheckpointError, match="0 rows, fewer than the [1-9]"):
        agents.train(cfg, lost, resume=True)
    agents.train(cfg, killed, resume=True)
    pd.testing.assert_frame_equal(metrics(full), metrics(killed))
    wa, wb = agents.load(full).agent.state_dict(), agents.load(killed).agent.state_dict()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_resume_to_a_larger_budget_equals_the_longer_run(tmp_path, capsys):
    cfg = dict(eval_every=150)
    short = agents.train(tiny(steps=600, **cfg), tmp_path / "extended")
    before = metrics(short), (short / "DONE").read_text()
    assert agents.train(tiny(steps=600, **cfg), short, resume=True) == short  # finished: no-op
    pd.testing.assert_frame_equal(metrics(short), before[0])
    assert (short / "DONE").read_text() == before[1]
    capsys.readouterr()
    extended = agents.train(tiny(steps=1200, **cfg), short, resume=True)
    # the new budget's 10% milestone (120 steps) lies behind the run: said, and not kept
    assert "milestones at [120] env steps of the new budget are behind" in capsys.readouterr().err
    longer = agents.train(tiny(steps=1200, **cfg), tmp_path / "longer")
    ext, full = metrics(extended), metrics(longer)
    # the one row a longer run lacks: the short run's final evaluation (its last row), kept
    final_of_short = len(before[0]) - 1
    assert ext.kind[final_of_short] == "eval" and (full.kind == "eval").sum() >= 4
    pd.testing.assert_frame_equal(ext.drop(index=final_of_short).reset_index(drop=True), full)
    assert (extended / "DONE").read_text() == (longer / "DONE").read_text()
    wa = agents.load(extended).agent.state_dict()
    wb = agents.load(longer).agent.state_dict()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert json.loads((extended / "config.json").read_text())["steps"] == 1200
    # wall_time sums the attempts: it goes on from the checkpoint's value, never back to 0
    wall = pd.read_parquet(extended / "metrics.parquet").query("kind == 'train'")["wall_time"]
    assert wall.is_monotonic_increasing
    with pytest.raises(agents.RunExistsError, match="actor_lr.*only --steps may change"):
        agents.train(tiny(steps=2400, actor_lr=1e-2, **cfg), extended, resume=True)
    with pytest.raises(agents.RunExistsError, match="already taken"):
        agents.train(tiny(steps=900, **cfg), extended, resume=True)
    (extended / "checkpoints" / "latest.pt").unlink()
    with pytest.raises(agents.RunExistsError, match="nothing to continue"):
        agents.train(tiny(steps=2400, **cfg), extended, resume=True)


def test_refuses_to_overwrite_and_names_the_choices(tmp_path, capsys):
    run = agents.train(tiny(), tmp_path / "r")
    with pytest.raises(agents.RunExistsError, match="finished run"):
        agents.train(tiny(), run)
    assert (
        main(["train", "--env", "heaven", "--agent", "asym-ac", "--out", str(tmp_path / "x")]) == 2
    )
    err = capsys.readouterr().err
    assert "unknown env 'heaven'" in err and "heavenhell-3" in err and "cleaner" in err
    with pytest.raises(ConfigError, match="unknown config key"):
        resolve("cleaner", "asym-ac", {"learning_rate": 1e-3})
    with pytest.raises(ConfigError, match="q_estimator"):
        resolve("cleaner", "asym-ac", {"q_estimator": "gae"})


def test_corrupt_and_foreign_checkpoints_get_clear_errors(tmp_path):
    run = agents.train(tiny(), tmp_path / "r")
    path = agents.list_checkpoints(run)[-1][1]
    data = path.read_bytes()
    bad = tmp_path / "truncated.pt"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(agents.CheckpointError, match="not a readable checkpoint"):
        agents.load_file(bad)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(agents.CheckpointError, match="not a gradvar checkpoint"):
        agents.load_file(foreign)
    with pytest.raises(agents.CheckpointError, match="no checkpoint at 123 steps"):
        agents.load(run, 123)


def test_entropy_weight_and_target_sync_count_the_batch_first(tmp_path, monkeypatch):
    # docs/training.md, the A2C update: count the batch's steps, then the entropy weight and
    # the sync
    cfg = tiny(steps=3000, entropy_steps=2000, target_update_steps=500)
    events = []  # "sync", and the step count after each update's batch, in order

    class Counted:
        def before_update(self, learner, batch, update, env_steps):
            events.append(env_steps + batch.num_steps)

        def write(self, run_dir, final):
            pass

        def state(self):
            return {}

        def restore(self, run_dir, update, data):
            pass

    sync = Learner.sync_targets
    monkeypatch.setattr(Learner, "sync_targets", lambda self: (events.append("sync"), sync(self)))
    run = agents.train(cfg, tmp_path / "run", hooks=(Counted(),))
    rows = pd.read_parquet(run / "metrics.parquet").query("kind == 'train'")
    want = [entropy_weight(cfg, s) for s in rows["env_steps"]]
    assert rows["entropy_weight"].tolist() == pytest.approx(want)
    # a sync before the first update and before each whose batch brings 500 steps since the last
    synced, expected, last = [], [], None
    for i, e in enumerate(events):
        if e == "sync":
            synced.append(events[i + 1])
    for counted in (e for e in events if e != "sync"):
        if last is None or counted - last >= 500:
            expected.append(counted)
            last = counted
    assert synced == expected and len(synced) >= 3


def test_stop_when_solved_ends_on_the_confirming_evaluation(tmp_path, monkeypatch):
    """With a threshold every return reaches, the run ends at the first evaluation after 100
    training episodes (not at ``steps``), and a run resumed from before that point stops at the
    same step with the same rows (tests/studies/test_solve.py: the rule equals solve()'s)."""
    monkeypatch.setattr(sys.modules["agents.train"], "solve_threshold", lambda env: -10.0)
    cfg = dict(steps=20_000, eval_every=100, eval_episodes=100, stop_when_solved=True)
    run = agents.train(tiny(**cfg), tmp_path / "solved")
    m = metrics(run)
    train_rows = m[m.kind == "train"]
    assert train_rows.env_steps.max() < 20_000
    assert m.kind.iloc[-1] == "eval"  # no extra final evaluation after the confirming one
    first = train_rows.index[train_rows.episodes >= 100][0]
    expected = m[(m.kind == "eval") & (m.index > first)].env_steps.iloc[0]
    done = json.loads((run / "DONE").read_text())
    assert done["solved_at"] == expected == m.env_steps.max()
    # a run trained part of the way, then continued: the watch is rebuilt from its rows
    part = agents.train(tiny(**{**cfg, "steps": 300}), tmp_path / "part")
    assert json.loads((part / "DONE").read_text())["solved_at"] is None
    final_of_part = len(metrics(part)) - 1  # its unscheduled final evaluation, kept
    resumed = agents.train(tiny(**cfg), part, resume=True)
    assert json.loads((resumed / "DONE").read_text())["solved_at"] == expected
    got = metrics(resumed).drop(index=final_of_part).reset_index(drop=True)
    pd.testing.assert_frame_equal(got, m)


def test_stop_when_solved_names_what_it_needs():
    with pytest.raises(ConfigError, match="needs eval_every"):
        tiny(stop_when_solved=True, eval_episodes=100).validate()
    with pytest.raises(ConfigError, match="eval_episodes >= 100"):
        tiny(stop_when_solved=True, eval_every=100).validate()


TINY_ARGS = [
    "--env",
    "heavenhell-3",
    "--agent",
    "asym-ac",
    "--steps",
    "600",
    "--seed",
    "3",
    *(
        item
        for field in (
            "episodes_per_update=4",
            "hidden_size=16",
            "embed_size=8",
            "head_sizes=[32]",
            "ais_hidden=16",
            "max_episode_steps=50",
            "checkpoint_every=2",
            "eval_episodes=4",
        )
        for item in ("--set", field)
    ),
]


def test_device_cpu_runs_the_default_path_and_a_resume_may_change_the_device(
    tmp_path, crash_on_write
):
    assert main(["train", *TINY_ARGS, "--device", "cpu", "--out", str(tmp_path / "cpu")]) == 0
    assert json.loads((tmp_path / "cpu" / "config.json").read_text())["device"] == "cpu"
    default = agents.train(tiny(), tmp_path / "default")
    pd.testing.assert_frame_equal(metrics(tmp_path / "cpu"), metrics(default))
    wa = agents.load(tmp_path / "cpu").agent.state_dict()
    wb = agents.load(default).agent.state_dict()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    # a checkpoint written on a GPU, or before the device was recorded, resumes here
    for stored in ("cuda", None):
        killed = tmp_path / f"killed-{stored}"
        with pytest.raises(KeyboardInterrupt):
            agents.train(tiny(), killed, hooks=(crash_on_write(2),))
        latest = killed / "checkpoints" / "latest.pt"
        data = agents.load_checkpoint(latest)
        config = json.loads(data["config"])
        config.pop("device")
        if stored is not None:
            config["device"] = stored
        save_checkpoint(latest, {**data, "config": json.dumps(config)})
        agents.train(tiny(), killed, resume=True)
        pd.testing.assert_frame_equal(metrics(killed), metrics(default))


def test_cuda_without_a_gpu_is_one_line_and_writes_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    out = tmp_path / "run"
    assert main(["train", *TINY_ARGS, "--device", "cuda", "--out", str(out)]) == 2
    assert capsys.readouterr().err == "gradvar train: error: cuda requested but no GPU is visible\n"
    assert not out.exists()


def test_package_version_is_the_running_source_trees(tmp_path, monkeypatch):
    """A checkout run through PYTHONPATH records its own version, not the installed one's."""
    import agents.io as io

    tree = tmp_path / "checkout"
    (tree / "agents").mkdir(parents=True)
    (tree / "pyproject.toml").write_text('[project]\nname = "gradvar"\nversion = "9.8.7"\n')
    monkeypatch.setattr(io, "__file__", str(tree / "agents" / "io.py"))
    io.package_version.cache_clear()
    try:
        assert io.package_version() == "9.8.7"
        # read once per process: a tree changed under a running process is not what it runs
        (tree / "pyproject.toml").write_text('[project]\nname = "gradvar"\nversion = "9.9.9"\n')
        assert io.package_version() == "9.8.7"
        io.package_version.cache_clear()
        (tree / "pyproject.toml").write_text('[project]\nname = "other"\nversion = "1.0"\n')
        assert io.package_version() == importlib.metadata.version("gradvar")
    finally:
        io.package_version.cache_clear()


def test_milestones_fall_due_once_and_all_at_a_solve():
    # milestones at 0, 10%, 50% and 100% of a 1,000-step budget
    steps, milestones = 1000, [0, 100, 500, 1000]
    counters = Counters()
    assert take_due_milestones(milestones, counters, steps, final=False)  # 0 at the start
    assert counters.milestones_done == [0]
    counters.env_steps = 90
    assert not take_due_milestones(milestones, counters, steps, final=False)
    counters.env_steps = 530  # an update crosses 100 and 500 at once: one checkpoint for both
    assert take_due_milestones(milestones, counters, steps, final=False)
    assert counters.milestones_done == [0, 100, 500]
    assert not take_due_milestones(milestones, counters, steps, final=False)  # never twice
    counters.env_steps = 700  # a run that ends on a solve, below its budget: 100% is due
    assert take_due_milestones(milestones, counters, steps, final=True)
    assert counters.milestones_done == [0, 100, 500, 1000]
