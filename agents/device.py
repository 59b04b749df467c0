"""Which device the networks and their updates run on (``--device cpu|cuda``).

The envs are numpy, so only tensors move: a batch goes to the device of the networks that read
it as it is built from env arrays, and actions come back with ``.cpu().numpy()``. Sampling
noise is drawn on CPU generators everywhere, so the random streams (and the CPU path, bit for
bit) do not depend on the device.
"""

from __future__ import annotations

import torch
from torch import nn

from envs.errors import GradvarError

#: The devices a run or a measurement can ask for.
DEVICES = ("cpu", "cuda")


class DeviceError(ValueError, GradvarError):
    """A device that is not one of :data:`DEVICES`, or CUDA on a machine without a GPU."""


def resolve_device(name: str) -> torch.device:
    """The torch device for ``name`` (``cpu`` or ``cuda``).

    Raises :class:`DeviceError` for any other name, and for ``cuda`` when torch sees no GPU,
    rather than failing later inside the first tensor op.
    """
    if name not in DEVICES:
        raise DeviceError(f"unknown device {name!r}; valid: {', '.join(DEVICES)}")
    if name == "cuda" and not torch.cuda.is_available():
        raise DeviceError("cuda requested but no GPU is visible")
    return torch.device(name)


def module_device(module: nn.Module) -> torch.device:
    """The device of a module's (first) parameter: where tensors fed to it must be."""
    return next(module.parameters()).device
