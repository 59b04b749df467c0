"""Fixtures shared by every test folder."""

import pytest


class CrashOnWrite:
    """A TrainHook whose n-th ``write`` raises KeyboardInterrupt: a kill inside a checkpoint,
    after metrics.parquet and the hooks before it are written, before latest.pt is."""

    def __init__(self, n: int):
        self.n = n

    def before_update(self, learner, batch, update, env_steps):
        pass

    def write(self, run_dir, final):
        self.n -= 1
        if self.n == 0:
            raise KeyboardInterrupt("simulated kill")

    def state(self):
        return {}

    def restore(self, run_dir, update, data):
        pass


@pytest.fixture
def crash_on_write():
    """``crash_on_write(n)``: a hook that kills the run at its n-th checkpoint."""
    return CrashOnWrite
