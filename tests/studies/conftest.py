"""A tiny real results folder, made once per session by the real entry points.

``gradvar train --log-gradients`` for 2 agents x 2 seeds on Heaven-Hell-3 (a few hundred env
steps, small networks), laid out as DIR/<env>/<agent>/seed<k>/, and ``gradvar measure`` of the
first run's start and final checkpoints into DIR/measure/asym-ac-seed0: about 10 s on 2 cores.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from gradvar.cli import main

torch.set_num_threads(1)

ENV = "heavenhell-3"
AGENTS = ("asym-ac", "sym-ac")
SEEDS = (0, 1)
STUDIES = ("learning_curves", "agent_comparison", "gradient_variance", "critic_learning")
TRAIN = {
    "episodes_per_update": 4,
    "hidden_size": 16,
    "embed_size": 8,
    "head_sizes": [32],
    "max_episode_steps": 30,
    "checkpoint_every": 4,
    "eval_episodes": 4,
    "eval_every": 200,
    "log_gradients_ref_episodes": 8,
}
MEASURE = [
    "--checkpoints",
    "start,final",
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


def train_args(agent: str, seed: int, out: Path, steps: int = 600) -> list[str]:
    args = [
        "train",
        "--env",
        ENV,
        "--agent",
        agent,
        "--seed",
        str(seed),
        "--steps",
        str(steps),
        "--out",
        str(out),
        "--log-gradients",
        "--log-gradients-every",
        "2",
    ]
    for key, value in TRAIN.items():
        args += ["--set", f"{key}={json.dumps(value)}"]
    return args


@pytest.fixture(scope="session")
def results_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("results")
    for agent in AGENTS:
        for seed in SEEDS:
            assert main(train_args(agent, seed, root / ENV / agent / f"seed{seed}")) == 0
    run = root / ENV / "asym-ac" / "seed0"
    assert (
        main(
            [
                "measure",
                "--run",
                str(run),
                "--out",
                str(root / "measure" / "asym-ac-seed0"),
                *MEASURE,
            ]
        )
        == 0
    )
    return root


@pytest.fixture(scope="session")
def executed(results_dir) -> dict[str, Path]:
    """Every study run once through `gradvar study run` into DIR/studies/<name>/."""
    out = {}
    for name in STUDIES:
        assert main(["study", "run", name, "--results", str(results_dir)]) == 0
        out[name] = results_dir / "studies" / name
    return out


@pytest.fixture(scope="session")
def layout() -> SimpleNamespace:
    """What the results folder holds: env, agents, seeds, and the studies to run on it."""
    return SimpleNamespace(env=ENV, agents=AGENTS, seeds=SEEDS, studies=STUDIES)
