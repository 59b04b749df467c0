"""Actor-critic learners for POMDPs: sym-ac, asym-ac, state-ac and the AIS variants.

Public API: :class:`TrainConfig`, :func:`train`, :func:`train_lockstep`, :func:`load`,
:func:`list_checkpoints`, and the :class:`Agent` methods ``log_probs``, ``values``,
``policy_step`` used by the measurement harness.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import torch

from agents.agent import Agent
from agents.checkpoint import CheckpointError
from agents.checkpoint import load as load_checkpoint
from agents.config import AGENTS, ConfigError, TrainConfig, resolve
from agents.lockstep import train_lockstep
from agents.rollout import EpisodeBatch, sample_episodes
from agents.train import RunExistsError, build_agent, make_env, train

__all__ = [
    "Agent",
    "TrainConfig",
    "ConfigError",
    "CheckpointError",
    "RunExistsError",
    "AGENTS",
    "EpisodeBatch",
    "LoadedAgent",
    "load",
    "load_file",
    "list_checkpoints",
    "resolve",
    "sample_episodes",
    "train",
    "train_lockstep",
    "make_env",
]


@dataclass
class LoadedAgent:
    """A frozen agent from a checkpoint, with the config it was trained with."""

    agent: Agent
    config: TrainConfig
    env_steps: int
    path: Path

    def sample(
        self, num_episodes: int, seed: int, belief: bool = False, greedy: bool = False
    ) -> EpisodeBatch:
        """``num_episodes`` i.i.d. episodes of the policy, all played at once (on the agent's
        device, with the actions drawn on CPU)."""
        env = make_env(self.config, num_episodes, seed=seed, belief=belief)
        gen = torch.Generator().manual_seed(seed)
        return sample_episodes(
            env,
            self.agent.frozen_policy_step(),
            self.agent.initial_hidden(num_episodes),
            gen,
            greedy=greedy,
        )


def list_checkpoints(run_dir: str | Path) -> list[tuple[int, Path]]:
    """The kept milestone checkpoints of a run as (env steps, path), oldest first."""
    found = []
    for path in sorted((Path(run_dir) / "checkpoints").glob("step_*.pt")):
        match = re.fullmatch(r"step_(\d+)\.pt", path.name)
        if match:
            found.append((int(match.group(1)), path))
    return found


def load_file(path: str | Path, device: torch.device | str = "cpu") -> LoadedAgent:
    """The agent stored in one checkpoint file, on ``device``."""
    data = load_checkpoint(path)
    cfg = TrainConfig.from_dict(json.loads(data["config"]))
    agent = build_agent(cfg)
    try:
        agent.load_state_dict(data["agent"])
    except RuntimeError as err:
        raise CheckpointError(
            f"{path}: weights do not match the config's networks: {str(err).splitlines()[0]}"
        ) from None
    agent.to(device).eval()
    for p in agent.parameters():
        p.requires_grad_(False)
    return LoadedAgent(agent, cfg, int(json.loads(data["counters"])["env_steps"]), Path(path))


def load(run_dir: str | Path, checkpoint: str | int = "final") -> LoadedAgent:
    """Load a run's agent: ``final`` (default), ``latest``, or a milestone's env steps."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise CheckpointError(f"no run directory at {run_dir}")
    if checkpoint == "latest":
        return load_file(run_dir / "checkpoints" / "latest.pt")
    kept = list_checkpoints(run_dir)
    if not kept:
        raise CheckpointError(f"{run_dir} has no milestone checkpoints (checkpoints/step_*.pt)")
    if checkpoint == "final":
        return load_file(kept[-1][1])
    for steps, path in kept:
        if steps == int(checkpoint):
            return load_file(path)
    raise CheckpointError(
        f"{run_dir} has no checkpoint at {checkpoint} steps; kept: "
        f"{', '.join(str(s) for s, _ in kept)}"
    )
