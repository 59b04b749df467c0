"""The device helper: the names it takes, and the one-line error for CUDA without a GPU."""

import pytest
import torch

from agents.config import ConfigError, TrainConfig
from agents.device import DeviceError, resolve_device
from envs.errors import GradvarError
from gradvar.measure import MeasureConfig, MeasureError


def test_cpu_resolves_to_the_cpu_device():
    assert resolve_device("cpu") == torch.device("cpu")


@pytest.mark.parametrize("name", ["tpu", "cuda:0", "CPU", ""])
def test_other_names_are_refused_with_the_valid_choices(name):
    with pytest.raises(DeviceError) as info:
        resolve_device(name)
    assert str(info.value) == f"unknown device {name!r}; valid: cpu, cuda"
    assert isinstance(info.value, GradvarError) and isinstance(info.value, ValueError)
    with pytest.raises(ConfigError, match=r"unknown device .*; valid: cpu, cuda"):
        TrainConfig(device=name).validate()
    with pytest.raises(MeasureError, match=r"unknown device .*; valid: cpu, cuda"):
        MeasureConfig(device=name).validate()


def test_cuda_without_a_gpu_is_refused(monkeypatch):
    # patched, so that it holds on a machine with a GPU too
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(DeviceError) as info:
        resolve_device("cuda")
    assert str(info.value) == "cuda requested but no GPU is visible"
