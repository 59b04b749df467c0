"""Seeds trained in lockstep (agents.train_lockstep): layout, determinism, resume."""

import json
import sys
from pathlib import Path

import pandas as pd
import pytest
import torch

import agents
from agents import lockstep, stacked
from agents.config import resolve
from agents.rollout import sample_episodes, sample_seed_blocks
from agents.train import build_agent, make_env

TIMING = ["wall_time", "steps_per_second"]


def tiny(seed=3, **kw):
    small = dict(
        steps=1500,
        episodes_per_update=2,
        hidden_size=16,
        embed_size=8,
        head_sizes=(32,),
        ais_hidden=16,
        max_episode_steps=50,
        checkpoint_every=3,
        eval_every=500,
        eval_episodes=4,
        shadow_critic=True,
        seed=seed,
    )
    small.update(kw)
    return resolve("heavenhell-3", kw.pop("agent", "asym-ac-ais"), small)


def metrics(run: Path) -> pd.DataFrame:
    return pd.read_parquet(run / "metrics.parquet").drop(columns=TIMING)


def weights(run: Path) -> dict[str, torch.Tensor]:
    return agents.load(run).agent.state_dict()


def assert_same_runs(a: Path, b: Path) -> None:
    pd.testing.assert_frame_equal(metrics(a), metrics(b))
    wa, wb = weights(a), weights(b)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert json.loads((a / "DONE").read_text()) == json.loads((b / "DONE").read_text())


def lockstep_runs(tmp_path: Path, name: str, seeds=(3, 4, 5), **kw) -> list[Path]:
    return agents.train_lockstep(
        [tiny(seed=s) for s in seeds], [tmp_path / name / f"seed{s}" for s in seeds], **kw
    )


def test_each_seeds_episodes_come_from_its_own_streams():
    """Sampled together, each seed's episodes are those its own env and generator give it
    alone with its own policy (its env steps only while its own episodes run)."""
    cfg = tiny()
    seed_agents = []
    for seed in range(3):
        torch.manual_seed(seed)
        seed_agents.append(build_agent(cfg))
    big = stacked.stack_agents(seed_agents)
    E = 2
    batch = sample_seed_blocks(
        [make_env(cfg, E, seed=10 + k) for k in range(3)],
        stacked.stacked_policy_step(big),
        big.initial_hidden(3 * E),
        [torch.Generator().manual_seed(20 + k) for k in range(3)],
    )
    assert batch.seeds == 3 and len(set(batch.lengths.tolist())) > 1
    for k, agent in enumerate(seed_agents):
        own = sample_episodes(
            make_env(cfg, E, seed=10 + k),
            agent.frozen_policy_step(),
            agent.initial_hidden(E),
            torch.Generator().manual_seed(20 + k),
        )
        rows = slice(k * E, (k + 1) * E)
        assert torch.equal(batch.lengths[rows], own.lengths)
        T = own.horizon
        assert torch.equal(batch.actions[rows, :T], own.actions)
        assert torch.equal(batch.rewards[rows, :T], own.rewards)
        assert torch.equal(batch.obs[rows, : T + 1], own.obs)


def test_layout_determinism_and_the_first_update_of_a_single_run(tmp_path):
    runs = lockstep_runs(tmp_path, "a")
    again = lockstep_runs(tmp_path, "b")
    single = agents.train(tiny(seed=3), tmp_path / "single")
    for run, other in zip(runs, again):
        assert_same_runs(run, other)
    updates = set()
    for run in runs:
        config = json.loads((run / "config.json").read_text())
        assert config["lockstep"] == 3
        assert (run / "DONE").exists() and (run / "checkpoints" / "latest.pt").exists()
        assert not (run / "checkpoints" / lockstep.NEXT).exists()
        assert list(metrics(run).columns) == list(metrics(single).columns)
        steps = [s for s, _ in agents.list_checkpoints(run)]
        assert steps[0] == 0 and steps[-1] >= 1500
        for _, path in agents.list_checkpoints(run):
            torch.load(path, weights_only=True)
            agents.load_file(path)
        frame = metrics(run)
        train_rows = frame[frame["kind"] == "train"]
        evals = frame[frame["kind"] == "eval"]
        assert train_rows["env_steps"].iloc[-2] < 1500 <= train_rows["env_steps"].iloc[-1]
        assert len(evals) == 4  # at 500, 1000, 1500 and the final one
        updates.add(int(train_rows["update"].iloc[-1]))
    assert len(updates) > 1, "the seeds should stop at different updates"
    # the first update of seed 3 is that of its own run, to rounding (same weights, episodes)
    first, own = metrics(runs[0]).iloc[0], metrics(single).iloc[0]
    for key in own.index:
        if isinstance(own[key], float):
            assert first[key] == pytest.approx(own[key], rel=1e-4, abs=1e-6, nan_ok=True), key
    # a lockstep seed is an ordinary run: gradvar train --resume may continue it alone
    agents.train(tiny(seed=3, steps=2000), runs[0], resume=True)
    assert json.loads((runs[0] / "DONE").read_text())["env_steps"] >= 2000


class Killed(Exception):
    pass


def kill_after(n: int):
    def hook(update: int) -> None:
        if update == n:
            raise Killed(f"simulated kill after update {n}")

    return hook


@pytest.mark.parametrize("n", [4, 7, 18])
def test_resume_after_a_kill_equals_the_uninterrupted_run(tmp_path, n):
    """4: between checkpoints; 7: just after one; 18: after the first seed finished."""
    full = lockstep_runs(tmp_path, "full")
    last = [int(metrics(r)["update"].max()) for r in full]
    assert min(last) == 18 < max(last)
    with pytest.raises(Killed):
        lockstep_runs(tmp_path, "killed", after_update=kill_after(n))
    killed = lockstep_runs(tmp_path, "killed", resume=True)
    for a, b in zip(full, killed):
        assert_same_runs(a, b)
        # wall_time sums the attempts: it goes on from the checkpoint's value
        wall = pd.read_parquet(b / "metrics.parquet").query("kind == 'train'")["wall_time"]
        assert wall.is_monotonic_increasing


@pytest.mark.parametrize("at", [1, 2, 3], ids=["first-rename", "second-rename", "last"])
def test_a_kill_inside_a_group_checkpoint_is_finished_or_undone(tmp_path, monkeypatch, at):
    full = lockstep_runs(tmp_path, "full")
    promote, calls = lockstep._promote, []

    def dying(out):
        calls.append(out)
        if len(calls) == 3 + at:  # in the second group checkpoint
            raise Killed("simulated kill between the renames")
        promote(out)

    monkeypatch.setattr(lockstep, "_promote", dying)
    with pytest.raises(Killed):
        lockstep_runs(tmp_path, "killed")
    monkeypatch.setattr(lockstep, "_promote", promote)
    killed = lockstep_runs(tmp_path, "killed", resume=True)
    for a, b in zip(full, killed):
        assert_same_runs(a, b)


def test_refuses_what_it_cannot_train_together(tmp_path):
    with pytest.raises(agents.ConfigError, match="lockstep=2: seeds trained in lockstep run"):
        agents.train(tiny().replace(lockstep=2), tmp_path / "alone")
    with pytest.raises(ValueError, match=r"differ only in seed; these differ: \['actor_lr'\]"):
        agents.train_lockstep(
            [tiny(seed=1), tiny(seed=2, actor_lr=0.0123)], [tmp_path / "a", tmp_path / "b"]
        )
    with pytest.raises(Killed):
        lockstep_runs(tmp_path, "x", seeds=(1, 2), after_update=kill_after(3))
    with pytest.raises(agents.RunExistsError, match="pass --resume"):
        lockstep_runs(tmp_path, "x", seeds=(1, 2))
    with pytest.raises(agents.RunExistsError, match="different updates"):
        # seed 2's checkpoint from update 3 beside a fresh seed 7
        lockstep_runs(tmp_path, "x", seeds=(2, 7), resume=True)


def test_stop_when_solved_stops_each_seed_on_its_own_confirming_evaluation(tmp_path, monkeypatch):
    monkeypatch.setattr(sys.modules["agents.train"], "solve_threshold", lambda env: -10.0)
    cfg = dict(steps=20_000, eval_every=100, eval_episodes=100, stop_when_solved=True)
    runs = agents.train_lockstep(
        [tiny(seed=s, **cfg) for s in (3, 4)], [tmp_path / "3", tmp_path / "4"]
    )
    for run in runs:
        m = metrics(run)
        train_rows = m[m.kind == "train"]
        assert m.kind.iloc[-1] == "eval"
        first = train_rows.index[train_rows.episodes >= 100][0]
        expected = m[(m.kind == "eval") & (m.index > first)].env_steps.iloc[0]
        assert json.loads((run / "DONE").read_text())["solved_at"] == expected


def test_each_seed_follows_its_own_run_update_after_update(tmp_path):
    """Beyond the first update: with the same episodes, every update of a seed in lockstep is
    its own run's (losses, schedules, counters, evaluations) to rounding. The rounding lets
    the two runs part when a sampled action flips, so the rows are compared up to there."""
    seeds, fast = (3, 4, 5), dict(entropy_steps=1000)  # each seed's weight far from the others'
    runs = agents.train_lockstep(
        [tiny(seed=s, **fast) for s in seeds], [tmp_path / f"lockstep{s}" for s in seeds]
    )
    for seed, run in zip(seeds, runs):
        own = metrics(agents.train(tiny(seed=seed, **fast), tmp_path / f"single{seed}"))
        ours = metrics(run)
        same = (ours["env_steps"].to_numpy() == own["env_steps"].to_numpy()).cumprod().sum()
        assert same >= 8, f"seed {seed}: the episodes part after {same} rows"
        for key in own.columns:
            if own[key].dtype.kind == "f":
                got, want = ours[key].iloc[:same], own[key].iloc[:same]
                assert got.to_numpy() == pytest.approx(
                    want.to_numpy(), rel=1e-3, abs=1e-5, nan_ok=True
                ), key
            else:
                assert ours[key].iloc[:same].tolist() == own[key].iloc[:same].tolist(), key
