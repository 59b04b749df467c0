"""Atomic checkpoint files that load with ``torch.load(weights_only=True)``.

A checkpoint holds tensors, numbers, strings and plain containers only (the config and the numpy
RNG state travel as JSON strings), so loading never unpickles code. Its tensors are CPU tensors
whatever device the run used, so it loads on any machine.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import torch

from agents.io import atomic_write, atomic_write_parquet, atomic_write_text  # noqa: F401

# atomic_write_text and atomic_write_parquet were defined here before gradvar 0.3
from envs.errors import GradvarError

FORMAT = "gradvar-checkpoint"
FORMAT_VERSION = 1


class CheckpointError(ValueError, GradvarError):
    """A checkpoint that is missing, corrupt, or not a gradvar checkpoint."""


def save(path: Path, payload: dict[str, Any]) -> None:
    """Save ``payload`` (tensors and plain data) with the format marker, atomically."""
    data = {"format": FORMAT, "format_version": FORMAT_VERSION, **_on_cpu(payload)}
    atomic_write(path, lambda tmp: torch.save(data, tmp))


def _on_cpu(value: Any) -> Any:
    """``value`` with every tensor in it moved to CPU (CPU tensors are kept as they are)."""
    if isinstance(value, torch.Tensor):
        return value.cpu()
    if isinstance(value, dict):
        out = copy.copy(value)  # keeps the type and attributes (a state dict's _metadata)
        for key, item in value.items():
            out[key] = _on_cpu(item)
        return out
    if isinstance(value, list):
        return [_on_cpu(item) for item in value]
    if isinstance(value, tuple):
        return tuple(_on_cpu(item) for item in value)
    return value


def load(path: Path | str) -> dict[str, Any]:
    """Load a checkpoint safely; a missing, corrupt or foreign file raises
    :class:`CheckpointError`."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for truncated or foreign files
        raise CheckpointError(
            f"{path} is not a readable checkpoint ({type(err).__name__}: "
            f"{str(err).splitlines()[0][:200]})"
        ) from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a gradvar checkpoint (no '{FORMAT}' marker)")
    if data.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{path} has checkpoint format {data.get('format_version')}, "
            f"this gradvar reads format {FORMAT_VERSION}"
        )
    return data


def config_of(data: dict[str, Any]) -> dict[str, Any]:
    return json.loads(data["config"])
