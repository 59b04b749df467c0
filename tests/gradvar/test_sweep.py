"""`gradvar sweep` end to end with tiny budgets: every executor, SIGKILL and rerun, failures, specs.

One 2 envs x 2 agents x 2 seeds sweep, run once uninterrupted with the local executor, is the
reference: the killed-and-rerun sweep, the Ray sweep and the submitit sweep must each end with
the same dataset rows (timing columns aside), one file per job.
"""

import json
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

from agents.config import ConfigError
from agents.io import machine
from envs import UnknownEnvError
from gradvar.cli import main
from gradvar.sweep import (
    ExecutorOptions,
    SweepError,
    attempts,
    expand,
    is_running,
    job_dir,
    job_lock,
    load_dataset,
    load_spec,
    lockstep_groups,
    manifest_jobs,
    prepare,
    run_job,
    sweep_status,
)

ROOT = Path(__file__).resolve().parents[2]
TIMING = ["wall_time", "steps_per_second"]
TINY = [
    "--set",
    "episodes_per_update=2",
    "--set",
    "hidden_size=16",
    "--set",
    "embed_size=8",
    "--set",
    "head_sizes=[32]",
    "--set",
    "max_episode_steps=20",
    "--set",
    "checkpoint_every=1",
    "--set",
    "eval_episodes=2",
]
GRID = [
    "--envs",
    "heavenhell-3,cleaner",
    "--agents",
    "asym-ac,sym-ac",
    "--seeds",
    "2",
    "--steps",
    "400",
    *TINY,
]


def sweep_args(out: Path, *extra: str) -> list[str]:
    return ["sweep", *GRID, "--out", str(out), *extra]


def rows(out: Path) -> pd.DataFrame:
    return load_dataset(out, "metrics").drop(columns=TIMING)


def check_complete(out: Path) -> None:
    """Every job done, its run finished once, one dataset file per job, no duplicated row."""
    jobs = manifest_jobs(out)
    assert len(jobs) == 8
    assert [s.state for s in sweep_status(out)] == ["done"] * 8
    for job in jobs:
        events = [a["event"] for a in attempts(job_dir(out, job.id))]
        assert events.count("finished") == 1, (job.label, events)
        run = pd.read_parquet(job_dir(out, job.id) / "run" / "metrics.parquet")
        train = run[run.kind == "train"]
        assert list(train["update"]) == list(range(1, len(train) + 1))
        assert train.env_steps.is_monotonic_increasing and train.env_steps.iloc[-1] >= 400
    parts = sorted((out / "dataset" / "metrics").rglob("*.parquet"))
    assert sorted(p.stem for p in parts) == sorted(f"part-{j.id}" for j in jobs)
    data = load_dataset(out)
    assert not data.duplicated(["job_id", "kind", "update"]).any()
    assert set(data.job_id) == {j.id for j in jobs}


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("reference") / "sweep"
    assert main(sweep_args(out, "--workers", "2")) == 0
    return out


@pytest.mark.timeout(300)
def test_local_sweep_layout_and_dataset(reference, capsys):
    check_complete(reference)
    manifest = json.loads((reference / "manifest.json").read_text())
    assert manifest["spec"]["envs"] == ["heavenhell-3", "cleaner"] and len(manifest["jobs"]) == 8
    job = manifest_jobs(reference)[0]
    run = job_dir(reference, job.id) / "run"
    assert {"config.json", "metrics.parquet", "DONE"} <= {p.name for p in run.iterdir()}
    assert json.loads((run / "config.json").read_text())["seed"] == job.seed
    # the studies read the folder directly: the partition columns come back
    direct = pd.read_parquet(reference / "dataset" / "metrics")
    assert {"env", "agent", "seed", "job_id", "kind", "update"} <= set(direct.columns)
    assert len(direct) == len(load_dataset(reference))
    assert set(load_dataset(reference).seed) == {j.seed for j in manifest_jobs(reference)}
    # a rerun finds everything done and runs nothing
    assert main(sweep_args(reference)) == 0
    out = capsys.readouterr().out
    assert "8 done" in out and "\ndone " not in out
    assert main(["sweep", "status", str(reference)]) == 0
    assert "8 done, 0 running, 0 failed, 0 pending" in capsys.readouterr().out


@pytest.mark.timeout(300)
def test_seed_indices_run_a_share_of_the_grid_with_the_grid_s_own_jobs(reference, tmp_path, capsys):
    """`--seed-indices 1` runs seed index 1 of every env and agent and leaves the rest pending;
    its jobs are the whole grid's (same ids, same rows), so machines that share a grid export
    runs that merge into one. An index outside the grid is one line naming the valid ones."""
    out = tmp_path / "share"
    assert main(sweep_args(out, "--workers", "2", "--seed-indices", "1")) == 0
    states = {s.job.id: s.state for s in sweep_status(out)}
    share = {j.id for j in manifest_jobs(out) if j.seed_index == 1}
    assert {i for i, st in states.items() if st == "done"} == share and len(share) == 4
    assert set(states) == {j.id for j in manifest_jobs(reference)}
    mine, whole = rows(out), rows(reference)
    whole = whole[whole.job_id.isin(share)]
    keys = ["job_id", "kind", "update"]
    mine, whole = (f.sort_values(keys).reset_index(drop=True) for f in (mine, whole))
    pd.testing.assert_frame_equal(mine, whole[mine.columns], check_dtype=False)
    capsys.readouterr()
    assert main(sweep_args(out, "--seed-indices", "1,2")) == 2
    err = capsys.readouterr().err
    assert "--seed-indices 2 not in the grid; its seed indices: 0, 1" in err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.timeout(300)
def test_sigkill_midway_then_rerun_runs_every_job_exactly_once(reference, tmp_path):
    out = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "gradvar.cli", *sweep_args(out, "--workers", "2")]
    proc = subprocess.Popen(
        cmd,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    interrupted = None
    deadline = time.time() + 180
    try:
        while not (out / "manifest.json").exists() and time.time() < deadline:
            time.sleep(0.01)
        dirs = {job_dir(out, j.id): j for j in manifest_jobs(out)}
        # a tiny job trains for well under a second: poll fast, so as to kill one midway
        while time.time() < deadline and interrupted is None and proc.poll() is None:
            time.sleep(0.005)
            if not any((d / "DONE").exists() for d in dirs):
                continue
            midway = [
                j
                for d, j in dirs.items()
                if (d / "run" / "checkpoints" / "latest.pt").exists()
                and not (d / "run" / "DONE").exists()
                and is_running(d)
            ]
            if midway:
                interrupted = midway[0]
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the driver and its workers, all at once
        proc.wait()
    assert interrupted is not None, "the sweep never had a job done and one midway"
    # the workers are not our children: their locks go when the kernel has ended them
    deadline = time.time() + 60
    while any(is_running(job_dir(out, j.id)) for j in manifest_jobs(out)):
        assert time.time() < deadline, "a killed worker still holds its job's lock"
        time.sleep(0.05)
    assert not (job_dir(out, interrupted.id) / "DONE").exists()
    assert main(sweep_args(out, "--workers", "2")) == 0
    check_complete(out)
    starts = [a["event"] for a in attempts(job_dir(out, interrupted.id))].count("start")
    assert starts == 2  # killed once, resumed once
    # resumed runs are bit-exact: the same rows as the uninterrupted sweep
    pd.testing.assert_frame_equal(rows(out), rows(reference))


@pytest.mark.timeout(300)
def test_workers_die_with_a_driver_killed_alone(tmp_path):
    """SIGKILL to the sweep process only (not its group): its pool workers must not go on."""
    out = tmp_path / "sweep"
    cmd = [
        sys.executable,
        "-m",
        "gradvar.cli",
        "sweep",
        "--envs",
        "heavenhell-3",
        "--agents",
        "asym-ac",
        "--seeds",
        "2",
        "--steps",
        "10000000",
        *TINY,
        "--out",
        str(out),
        "--workers",
        "2",
    ]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while not (out / "manifest.json").exists() and time.time() < deadline:
            time.sleep(0.05)
        dirs = [job_dir(out, j.id) for j in manifest_jobs(out)]
        while not all(is_running(d) for d in dirs):
            assert time.time() < deadline and proc.poll() is None, "the jobs never started"
            time.sleep(0.05)
        proc.kill()
        proc.wait()
        deadline = time.time() + 30
        while any(is_running(d) for d in dirs):
            assert time.time() < deadline, "a worker of the killed sweep is still training"
            time.sleep(0.05)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


@pytest.mark.timeout(300)
def test_ray_executor_on_a_local_ray_cluster(reference, tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "sweep"
    assert main(sweep_args(out, "--executor", "ray", "--workers", "2")) == 0
    check_complete(out)
    pd.testing.assert_frame_equal(rows(out), rows(reference))


@pytest.mark.timeout(300)
def test_submitit_local_executor(reference, tmp_path):
    pytest.importorskip("submitit")
    out = tmp_path / "sweep"
    assert (
        main(sweep_args(out, "--executor", "slurm", "--submitit-cluster", "local", "--wait")) == 0
    )
    check_complete(out)
    assert any((out / "slurm").glob("*_log.out"))
    pd.testing.assert_frame_equal(rows(out), rows(reference))


#: Small networks and short episodes: a sweep job of 200 env steps takes seconds.
TINY_OVERRIDES = """
[overrides]
episodes_per_update = 2
hidden_size = 16
embed_size = 8
head_sizes = [32]
max_episode_steps = 20
eval_episodes = 2
"""
#: A measurement of seconds (its settings, after a [measure] table's checkpoints).
TINY_MEASURE = """
batch_sizes = [1, 2]
draws = 8
ref_episodes = 40
ref_max_seconds = 1.0
oracle_rollouts = 2
fit = {{ updates = 3 }}
"""

SPEC = (
    """
envs = ["heavenhell-3", "cleaner"]
agents = ["asym-ac", "sym-ac"]
steps = 200
out = "{out}"
"""
    + TINY_OVERRIDES
    + """
[env_overrides.heavenhell-3]
time_in_state = true           # Cleaner's option: heavenhell-3's runs fail when they start

[agent_overrides.sym-ac]
td_lambda = 2.0                # not a valid config: sym-ac's jobs fail before they start

[measure]
checkpoints = ["mid", "final"]
"""
    + TINY_MEASURE
)


@pytest.mark.timeout(300)
def test_failing_jobs_are_reported_and_do_not_stop_the_others(tmp_path, capsys):
    out = tmp_path / "sweep"
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC.format(out=out))
    assert main(["sweep", str(spec)]) == 1
    printed = capsys.readouterr().out
    assert "1 done, 0 running, 3 failed, 0 pending" in printed
    assert "bad option(s) ['time_in_state'] for env 'heavenhell-3'" in printed
    assert "td_lambda must be in [0, 1]" in printed
    states = {(s.job.env, s.job.agent): s for s in sweep_status(out)}
    ok = states[("cleaner", "asym-ac")]
    assert ok.state == "done"
    broken = states[("heavenhell-3", "asym-ac")]
    assert (
        broken.state == "failed"
        and "Traceback" in (job_dir(out, broken.job.id) / "error.txt").read_text()
    )
    # the measurements of the finished job, one checkpoint column value per measured checkpoint
    measure = load_dataset(out, "measure")
    assert set(measure.job_id) == {ok.job.id} and set(measure.checkpoint) == {"mid", "final"}
    assert (job_dir(out, ok.job.id) / "measure" / "final" / "verdict.json").exists()
    assert main(["sweep", "status", str(spec)]) == 1
    assert "td_lambda must be in [0, 1]" in capsys.readouterr().out
    # a job another process holds is left alone and shows as running; released, it is retried
    with job_lock(job_dir(out, broken.job.id)) as held:
        assert held
        assert main(["sweep", str(spec)]) == 1
        assert "running in another process" in capsys.readouterr().out
        assert {s.job.id: s.state for s in sweep_status(out)}[broken.job.id] == "running"
    assert main(["sweep", str(spec)]) == 1
    capsys.readouterr()
    assert [a["event"] for a in attempts(job_dir(out, broken.job.id))].count("start") == 2


def test_ids_and_seeds_are_deterministic_distinct_and_stable_as_the_grid_grows(tmp_path):
    spec, _, _ = load_spec(
        changes={
            "envs": ["heavenhell-3", "cleaner"],
            "agents": ["asym-ac", "sym-ac"],
            "seeds": 3,
            "steps": 100,
        }
    )
    jobs = expand(spec)
    assert len(jobs) == 12 and expand(spec) == jobs
    assert len({j.id for j in jobs}) == 12 and len({j.seed for j in jobs}) == 12
    assert len({j.measure_seed for j in jobs} | {j.seed for j in jobs}) == 24
    assert all(0 <= j.seed < 2**32 for j in jobs)
    assert all(j.config["seed"] == j.seed for j in jobs)
    more, _, _ = load_spec(changes={**spec.to_dict(), "seeds": 5})
    assert {j.id: j.seed for j in jobs} == {
        j.id: j.seed for j in expand(more) if j.id in {k.id for k in jobs}
    }
    other_root, _, _ = load_spec(changes={**spec.to_dict(), "root_seed": 1})
    assert not {j.seed for j in jobs} & {j.seed for j in expand(other_root)}
    changed, _, _ = load_spec(changes={**spec.to_dict(), "overrides": {"critic_lr": 3e-4}})
    assert not {j.id for j in jobs} & {j.id for j in expand(changed)}
    paper, out, executor = load_spec(ROOT / "sweeps" / "paper.toml")
    grid = expand(paper)
    assert (
        len(grid) == 360 and len({j.seed for j in grid}) == 360 and not any(j.error for j in grid)
    )
    assert out == Path("runs/paper") and executor == {"kind": "local"}


def test_measure_agents_selects_the_runs_that_are_measured():
    base = {"envs": ["cleaner"], "agents": ["sym-ac", "asym-ac"], "seeds": 2}
    every, _, _ = load_spec(changes={**base, "measure": {"checkpoints": ["final"]}})
    some, _, _ = load_spec(
        changes={**base, "measure": {"checkpoints": ["final"], "agents": ["asym-ac"]}}
    )
    measured = {j.agent: j.measure for j in expand(some)}
    assert measured["sym-ac"] is None
    assert measured["asym-ac"] == {"checkpoints": ["final"], "agents": ["asym-ac"]}
    assert all(j.measure == {"checkpoints": ["final"]} for j in expand(every))
    # the spec survives its own round trip (sweep folders store it)
    again, _, _ = load_spec(changes=some.to_dict())
    assert expand(again) == expand(some)
    with pytest.raises(SweepError, match=r"measure agents must be a list of sym-ac.*got \['ac'\]"):
        load_spec(changes={**base, "measure": {"agents": ["ac"]}})


@pytest.mark.timeout(300)
def test_measure_transitions_measures_those_checkpoints_per_transition_too(tmp_path):
    spec = tmp_path / "spec.toml"
    out = tmp_path / "sweep"
    spec.write_text(
        (
            """
envs = ["cleaner"]
agents = ["asym-ac"]
steps = 200
out = "{out}"
"""
            + TINY_OVERRIDES
            + """
[measure]
checkpoints = ["final"]
transitions = ["final"]
"""
            + TINY_MEASURE
        ).format(out=out)
    )
    assert main(["sweep", str(spec)]) == 0
    (job,) = sweep_status(out)
    folders = sorted(p.name for p in (job_dir(out, job.job.id) / "measure").iterdir())
    assert folders == ["final", "final-transitions"]
    rows = load_dataset(out, "measure")
    assert set(rows.checkpoint) == {"final"}
    assert set(rows.unit) == {"episodes", "transitions"}
    config = json.loads(
        (job_dir(out, job.job.id) / "measure" / "final-transitions" / "config.json").read_text()
    )
    assert config["measure"]["unit"] == "transitions"
    # the export keeps both measurements' small files, which the studies read as measurements
    dest = tmp_path / "export"
    assert main(["sweep", "export", str(out), "--to", str(dest)]) == 0
    kept = sorted(p.name for p in (dest / "measure" / job.job.id / "final-transitions").iterdir())
    assert kept == ["config.json", "decomposition.parquet", "summary.parquet", "verdict.json"]
    from gradvar.report.results import discover

    verdicts = discover(dest).verdicts()
    assert sorted(verdicts.setting.str.split(",").str[0].unique()) == ["episodes", "transitions"]
    with pytest.raises(SweepError, match=r"measure transitions must be start, early"):
        load_spec(
            changes={
                "envs": ["cleaner"],
                "agents": ["asym-ac"],
                "measure": {"transitions": ["last"]},
            }
        )


@pytest.mark.parametrize("path", sorted((ROOT / "sweeps").glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_sweep_spec_expands_without_errors(path):
    spec, out, _ = load_spec(path)
    jobs = expand(spec)
    assert jobs and not [j.error for j in jobs if j.error]
    assert out == Path("runs") / path.stem


def test_a_narrower_envs_flag_runs_one_env_of_a_spec_with_per_env_tables(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(
        'envs = ["heavenhell-3", "cleaner"]\nagents = ["sym-ac", "asym-ac"]\n'
        "[env_overrides.cleaner]\nsteps = 7\n[agent_overrides.sym-ac]\nsteps = 9\n"
    )
    whole = expand(load_spec(path)[0])
    spec = load_spec(path, changes={"envs": ["heavenhell-3"], "agents": "asym-ac"})[0]
    jobs = expand(spec)
    assert [(j.env, j.agent) for j in jobs] == [("heavenhell-3", "asym-ac")]
    # the selected job is the very job of the whole grid (same id, same config)
    assert jobs[0].id in {j.id for j in whole}
    on_cleaner = load_spec(path, changes={"envs": "cleaner"})[0]
    assert {j.config["steps"] for j in expand(on_cleaner) if j.agent == "asym-ac"} == {7}
    # a misspelt name in the file is still refused, whatever the selection
    path.write_text(path.read_text().replace("[env_overrides.cleaner]", "[env_overrides.claener]"))
    with pytest.raises(SweepError, match=r"names \['claener'\], which are not in the sweep's envs"):
        load_spec(path, changes={"envs": "heavenhell-3"})


def test_bad_specs_get_clear_errors(tmp_path, capsys):
    base = {"envs": ["heavenhell-3"], "agents": ["asym-ac"]}
    with pytest.raises(UnknownEnvError, match="unknown env 'heaven'.*cleaner"):
        load_spec(changes={**base, "envs": ["heaven"]})
    with pytest.raises(SweepError, match=r"unknown agent\(s\) \['ac'\]; valid: sym-ac"):
        load_spec(changes={**base, "agents": ["ac"]})
    with pytest.raises(
        ConfigError,
        match=r"unknown config key\(s\) \['lr'\] in overrides; "
        r"valid: env, agent",
    ):
        load_spec(changes={**base, "overrides": {"lr": 1e-3}})
    with pytest.raises(SweepError, match="derives every seed from root_seed"):
        load_spec(changes={**base, "overrides": {"seed": 3}})
    with pytest.raises(SweepError, match="not in the sweep's envs"):
        load_spec(changes={**base, "env_overrides": {"cleaner": {"steps": 5}}})
    with pytest.raises(SweepError, match=r"unknown measure key\(s\) \['seed'\]"):
        load_spec(changes={**base, "measure": {"seed": 1}})
    with pytest.raises(ConfigError, match="q_estimator"):  # no job has a valid config
        expand(load_spec(changes={**base, "overrides": {"q_estimator": "gae"}})[0])
    spec = tmp_path / "s.toml"
    spec.write_text('envs = ["cleaner"]\nagents = ["asym-ac"]\nstep = 5\n')
    assert main(["sweep", str(spec), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "unknown sweep key(s) ['step']" in err and "steps" in err and "root_seed" in err
    assert main(["sweep", "--agents", "asym-ac", "--out", str(tmp_path / "x")]) == 2
    assert "a sweep needs envs" in capsys.readouterr().err
    # a folder belongs to one spec, unless --force (which drops the other spec's dataset rows)
    d = tmp_path / "d"
    one = {"envs": ["cleaner"], "agents": ["asym-ac"]}
    prepare(load_spec(changes=one)[0], d)
    stale = (
        d / "dataset" / "metrics" / "env=cleaner" / "agent=asym-ac" / "seed=1" / "part-x.parquet"
    )
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"")
    assert (
        main(["sweep", "--envs", "cleaner", "--agents", "asym-ac", "--steps", "7", "--out", str(d)])
        == 2
    )
    assert "holds a sweep of another spec (differs in: steps)" in capsys.readouterr().err
    prepare(load_spec(changes={**one, "steps": 7})[0], d, force=True)
    assert json.loads((d / "manifest.json").read_text())["spec"]["steps"] == 7
    assert not stale.exists()
    assert main(["sweep", "status", str(tmp_path / "nowhere")]) == 2


def test_compact_metrics_bins_episodes_and_keeps_evaluations():
    from gradvar.sweep.export import compact_metrics

    # updates of 2, 3 and 1 episodes (the running count is logged), then an evaluation
    frame = pd.DataFrame(
        {
            "kind": ["train", "train", "train", "eval"],
            "env_steps": [4, 9, 14, 14],
            "episodes": [2, 5, 6, 6],
            "return_mean": [1.0, 0.0, 3.0, None],
            "critic_grad_norm": [2.0, 4.0, 9.0, None],
            "eval_return_sampled": [None, None, None, 0.5],
        }
    )
    out = compact_metrics(frame, bin_steps=10)
    train = out[out.kind == "train"]
    # bin 1: steps 1-10 holds updates 1-2, 5 episodes with returns summing to 2; bin 2: 1 of 3
    assert train["bin_episodes"].tolist() == [5, 1] and train["episodes"].tolist() == [5, 6]
    assert train["return_mean"].tolist() == pytest.approx([2 / 5, 3.0])
    # a gradient norm is one figure per update: the mean over the bin's updates, not episodes
    assert train["critic_grad_norm"].tolist() == pytest.approx([3.0, 9.0])
    assert train["env_steps"].tolist() == [9, 14]
    assert out[out.kind == "eval"]["eval_return_sampled"].tolist() == [0.5]


def test_training_seconds_sum_the_attempts_of_old_and_new_runs():
    """Since 0.5.2 ``wall_time`` sums a run's attempts; before, it restarted from 0 at each
    resume, and the export adds each attempt's last value."""
    from gradvar.sweep.export import training_seconds

    def frame(wall):
        kinds = ["train"] * len(wall) + ["eval"]
        return pd.DataFrame({"kind": kinds, "wall_time": [*wall, float("nan")]})

    assert training_seconds(frame([1.0, 2.0, 3.0, 5.0])) == 5.0  # one attempt, or cumulative
    assert training_seconds(frame([1.0, 2.0, 7.0, 0.5, 1.5, 4.0])) == 11.0  # 7 + 4
    assert training_seconds(frame([])) == 0.0


def test_export_writes_small_files_and_merges_other_jobs(reference, tmp_path, capsys):
    dest = tmp_path / "kept"
    (dest).mkdir()
    # rows of a job from another machine's sweep: kept through the export
    pd.DataFrame(
        {"job_id": ["elsewhere"], "env": ["x"], "agent": ["y"], "seed_index": [0], "seed": [1]}
    ).to_csv(dest / "runs.csv", index=False)
    assert main(["sweep", "export", str(reference), "--to", str(dest)]) == 0
    assert "exported 8 finished run(s) and 0 measurement(s)" in capsys.readouterr().out
    runs = pd.read_csv(dest / "runs.csv")
    assert len(runs) == 9 and "elsewhere" in set(runs.job_id)
    assert {"package_version", "source_commit", "machine", "wall_seconds"} <= set(runs.columns)
    curves = pd.read_parquet(dest / "curves.parquet")
    assert set(curves.job_id) == {j.id for j in manifest_jobs(reference)}
    solves = pd.read_csv(dest / "solves.csv")
    assert len(solves) == 8 and {"steps", "largest_drop", "threshold"} <= set(solves.columns)
    # exporting again replaces the same jobs' rows: nothing doubles
    assert main(["sweep", "export", str(reference), "--to", str(dest)]) == 0
    assert len(pd.read_csv(dest / "runs.csv")) == 9
    assert len(pd.read_parquet(dest / "curves.parquet")) == len(curves)
    # an export is a results folder: its curves are the jobs' metrics rows, once each, also
    # when the sweep folder it came from is found beside it
    from gradvar.report.results import discover, learning_curves

    found = discover(dest).metrics()
    assert set(found["run"]) == {f"dataset:{j.id}" for j in manifest_jobs(reference)}
    assert len(found) == len(curves) and len(learning_curves(found))
    both = tmp_path / "both"
    shutil.copytree(dest, both / "export")
    shutil.copytree(reference, both / "sweep")
    together = discover(both).metrics()
    assert not together["run"].str.startswith("dataset:").any()  # the run dirs' full rows
    assert len(together) == len(discover(reference).metrics())
    # the solve figures: an export's solves.csv, or computed from the run dirs' full rows
    exported = discover(dest).solves()
    assert len(exported) == 8 and set(exported.job_id) == set(solves.job_id)
    assert set(discover(dest).select(envs="cleaner").solves()["env"]) == {"cleaner"}
    computed = discover(both).solves()
    assert "job_id" not in computed or computed["job_id"].isna().all()
    columns = ["env", "agent", "seed", "threshold", "final_window", "budget"]
    pd.testing.assert_frame_equal(computed[columns], exported[columns], check_dtype=False)


def synthetic_log(updates: int, per_update: int) -> pd.DataFrame:
    """A gradients.parquet as a --log-gradients run writes it: ||g_HOPG|| = 1, ||g_SHPG|| = 2
    on every update, a reference every 10 updates."""
    ref = [u % 10 == 0 for u in range(updates)]
    nan = float("nan")
    return pd.DataFrame(
        {
            "update": range(updates),
            "env_steps": [u * per_update for u in range(updates)],
            "agent_critic": "hs",
            "hopg_norm": 1.0,
            "shpg_norm": 2.0,
            "cos_hopg_shpg": 0.5,
            "cos_hopg_ref": [0.1 if r else nan for r in ref],
            "cos_shpg_ref": [0.2 if r else nan for r in ref],
            "ref_norm": [3.0 if r else nan for r in ref],
            "ref_split_half_cos": [0.9 if r else nan for r in ref],
            "ref_episodes": [256.0 if r else nan for r in ref],
        }
    )


def test_export_keeps_the_gradient_log_binned(reference, tmp_path):
    from gradvar.measure.training_log import binned
    from gradvar.report.results import discover

    sweep = tmp_path / "sweep"
    shutil.copytree(reference, sweep)
    job = manifest_jobs(sweep)[0]
    log = synthetic_log(updates=50, per_update=100)
    log.to_parquet(job_dir(sweep, job.id) / "run" / "gradients.parquet")
    dest = tmp_path / "export"
    assert main(["sweep", "export", str(sweep), "--to", str(dest)]) == 0
    kept = pd.read_parquet(dest / "gradients.parquet")
    assert set(kept["job_id"]) == {job.id}  # only the run that logged
    want = binned(log)
    assert len(kept) == len(want) == 5 + 1  # 5,000 env steps: one bin, and 5 reference rows
    train = kept[kept["kind"] == "train"]
    assert train["updates"].tolist() == [50] and train["shpg_sq"].tolist() == [4.0]
    # what the studies read: the export's bins for an export-only run, the run dir's own log
    # binned alike when the sweep is beside it
    alone = discover(dest).gradients()
    assert set(alone["run"]) == {f"dataset:{job.id}"}
    both = tmp_path / "both"
    shutil.copytree(dest, both / "export")
    shutil.copytree(sweep, both / "sweep")
    found = discover(both)
    together = found.gradients()
    assert not together["run"].str.startswith("dataset:").any() and found.logs_gradients()
    columns = ["kind", "env_steps", "updates", "hopg_sq", "shpg_sq", "cos_shpg_ref"]

    def ordered(frame):
        return frame[columns].sort_values(["kind", "env_steps"]).reset_index(drop=True)

    pd.testing.assert_frame_equal(ordered(alone), ordered(together), check_dtype=False)
    # the run exported again without its log: no stale rows are kept for it
    (job_dir(sweep, job.id) / "run" / "gradients.parquet").unlink()
    assert main(["sweep", "export", str(sweep), "--to", str(dest)]) == 0
    assert not (dest / "gradients.parquet").exists()


def test_the_device_is_where_jobs_run_not_what_they_are(tmp_path, monkeypatch, capsys):
    out = tmp_path / "sweep"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    # the local executor runs the jobs here: refused once, before any job starts
    assert main(sweep_args(out, "--device", "cuda")) == 2
    assert capsys.readouterr().err == "gradvar sweep: error: cuda requested but no GPU is visible\n"
    assert not out.exists()
    # a job gets the device it runs on (cuda, which this process cannot see, then cpu) and keeps
    # its id: nothing of the device is in the spec
    spec = load_spec(changes={"envs": ["heavenhell-3"], "agents": ["asym-ac"], "steps": 200})[0]
    (job,) = prepare(spec, out)
    failed = run_job(out, job, "cuda")
    assert failed["outcome"] == "failed" and "no GPU is visible" in failed["error"]
    assert run_job(out, job, "cpu")["outcome"] == "done"
    assert json.loads((job_dir(out, job.id) / "run" / "config.json").read_text())["device"] == "cpu"
    with pytest.raises(SweepError, match=r"unknown device 'tpu'; valid: cpu, cuda"):
        ExecutorOptions.from_dict({"device": "tpu"})


@pytest.mark.timeout(300)
def test_lockstep_trains_each_seed_group_together_and_keeps_the_ids(reference, tmp_path):
    out = tmp_path / "sweep"
    assert main(sweep_args(out, "--workers", "2", "--lockstep", "2")) == 0
    check_complete(out)
    # where jobs run, not what they are: the same jobs, ids and spec digest
    ours, theirs = (json.loads((d / "manifest.json").read_text()) for d in (out, reference))
    assert ours["spec_digest"] == theirs["spec_digest"]
    assert [j["id"] for j in ours["jobs"]] == [j["id"] for j in theirs["jobs"]]
    for job in manifest_jobs(out):
        config = json.loads((job_dir(out, job.id) / "run" / "config.json").read_text())
        assert config["lockstep"] == 2 and config["seed"] == job.seed
    assert list(rows(out).columns) == list(rows(reference).columns)
    groups = lockstep_groups(manifest_jobs(out), 2)
    assert [len(g) for g in groups] == [2, 2, 2, 2]
    assert all(len({(j.env, j.agent) for j in g}) == 1 for g in groups)
    assert [len(g) for g in lockstep_groups(manifest_jobs(out), 3)] == [2] * 4
    assert ExecutorOptions.from_dict({"lockstep": 4}).lockstep == 4
    with pytest.raises(SweepError, match="lockstep runs with the local executor only, not ray"):
        ExecutorOptions.from_dict({"kind": "ray", "lockstep": 2})
    with pytest.raises(SweepError, match="executor lockstep must be >= 1, got 0"):
        ExecutorOptions.from_dict({"lockstep": 0})


def test_export_leaves_out_a_run_finished_at_another_budget(reference, tmp_path, capsys):
    """A finished run copied into a job's folder to be continued to the job's larger budget is
    not the job's run until the sweep has resumed it: exporting it would file a shorter run
    under the job's budget."""
    sweep = tmp_path / "sweep"
    shutil.copytree(reference, sweep)
    job = manifest_jobs(sweep)[0]
    config_path = job_dir(sweep, job.id) / "run" / "config.json"
    config = json.loads(config_path.read_text())
    config["steps"] = job.budget // 2
    config_path.write_text(json.dumps(config))
    # the machine a run trained on is the one its config records, not the exporting one
    other = manifest_jobs(sweep)[1]
    other_path = job_dir(sweep, other.id) / "run" / "config.json"
    assert json.loads(other_path.read_text())["machine"] == machine()
    other_path.write_text(json.dumps({**json.loads(other_path.read_text()), "machine": "node 7"}))
    dest = tmp_path / "export"
    assert main(["sweep", "export", str(sweep), "--to", str(dest)]) == 0
    out = capsys.readouterr().out
    assert "exported 7 finished run(s)" in out
    assert "not exported: 1 run(s) finished at another budget than their job's" in out
    runs = pd.read_csv(dest / "runs.csv").set_index("job_id")
    assert job.id in out and job.id not in runs.index
    assert runs.loc[other.id, "machine"] == "node 7"


@pytest.mark.parametrize("source", ["sweep", "export"])
def test_a_new_run_of_a_job_replaces_the_measurements_of_its_earlier_run(
    reference, tmp_path, capsys, source
):
    """Exporting a sweep, or merging an export of it, into a folder that holds an earlier run
    of the same job (other final env steps, e.g. a smaller budget) removes that run's
    measurements that are not replaced; the measurements of the same run are kept."""
    sweep = tmp_path / "sweep"
    shutil.copytree(reference, sweep)
    first, second = manifest_jobs(sweep)[:2]
    for job in (first, second):
        mdir = job_dir(sweep, job.id) / "measure" / "early"
        mdir.mkdir(parents=True)
        (mdir / "verdict.json").write_text('{"run": "new"}')
    part = tmp_path / "part"
    assert main(["sweep", "export", str(sweep), "--to", str(part)]) == 0
    dest = tmp_path / "dest"
    shutil.copytree(part, dest)
    runs = pd.read_csv(dest / "runs.csv")
    new_steps = runs.set_index("job_id").loc[first.id, "env_steps"]
    runs.loc[runs.job_id == first.id, "env_steps"] //= 2  # dest holds an earlier, shorter run
    elsewhere = {"job_id": "elsewhere", "env": "x", "agent": "y", "seed_index": 0, "seed": 1}
    pd.concat([runs, pd.DataFrame([elsewhere])]).to_csv(dest / "runs.csv", index=False)
    for job, name in ((first, "early"), (first, "mid"), (second, "mid")):
        mdir = dest / "measure" / job.id / name
        mdir.mkdir(parents=True, exist_ok=True)
        (mdir / "verdict.json").write_text('{"run": "old"}')
    capsys.readouterr()
    assert (
        main(["sweep", "export", str(sweep if source == "sweep" else part), "--to", str(dest)]) == 0
    )
    out = capsys.readouterr().out
    verb = "exported 8 finished run(s)" if source == "sweep" else "merged 8 run(s)"
    assert f"{verb} and 2 measurement(s)" in out and "(1 other run(s) kept)" in out
    assert "removed 1 measurement(s) of earlier runs of the same jobs" in out
    assert {p.name for p in (dest / "measure" / first.id).iterdir()} == {"early"}
    assert (dest / "measure" / first.id / "early" / "verdict.json").read_text() == '{"run": "new"}'
    assert {p.name for p in (dest / "measure" / second.id).iterdir()} == {"early", "mid"}
    merged = pd.read_csv(dest / "runs.csv").set_index("job_id")
    assert len(merged) == 9 and merged.loc[first.id, "env_steps"] == new_steps
    for name in ("curves.parquet", "solves.csv"):
        read = pd.read_parquet if name.endswith(".parquet") else pd.read_csv
        pd.testing.assert_frame_equal(read(dest / name), read(part / name))


def test_merge_refuses_itself_and_bin_steps(reference, tmp_path, capsys):
    part = tmp_path / "part"
    assert main(["sweep", "export", str(reference), "--to", str(part)]) == 0
    capsys.readouterr()
    assert main(["sweep", "export", str(part), "--to", str(part)]) == 2
    assert capsys.readouterr().err.endswith("cannot be merged into itself\n")
    assert (
        main(["sweep", "export", str(part), "--to", str(tmp_path / "x"), "--bin-steps", "5"]) == 2
    )
    assert "--bin-steps applies to a sweep folder" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_export_to_exports_each_job_as_it_finishes(reference, tmp_path, capsys):
    """`--export-to DIR` exports after every job that finishes (and once at the end, for the
    jobs done before), so a machine that goes away has left its finished work in DIR."""
    sweep = tmp_path / "sweep"
    shutil.copytree(reference, sweep)
    job = manifest_jobs(sweep)[0]
    (job_dir(sweep, job.id) / "DONE").unlink()  # the job's run is finished: only its rows remain
    dest = tmp_path / "export"
    capsys.readouterr()
    assert main(sweep_args(sweep, "--export-to", str(dest))) == 0
    out = capsys.readouterr().out
    assert f"done    {job.id}" in out
    assert out.count("exported 8 finished run(s) and 0 measurement(s) to") == 2
    assert set(pd.read_csv(dest / "runs.csv").job_id) == {j.id for j in manifest_jobs(sweep)}
    assert main(sweep_args(sweep, "--export-to", str(sweep))) == 2
    assert "is a sweep folder; give an export folder" in capsys.readouterr().err
