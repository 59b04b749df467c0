"""The package's shape: one error base class for the CLI, the layers' import direction, and the
module paths of 0.2 gone (their aliases were kept for 0.3 only)."""

import subprocess
import sys

import pytest

import agents
import envs
from agents.device import DeviceError
from envs.errors import GradvarError
from gradvar import cli
from gradvar.measure import MeasureError
from gradvar.report import ReportError
from gradvar.report.results import ResultsError
from gradvar.report.studies import StudyError
from gradvar.sweep import SweepError

USER_ERRORS = [
    agents.ConfigError,
    agents.CheckpointError,
    agents.RunExistsError,
    DeviceError,
    envs.UnknownEnvError,
    envs.PomdpFormatError,
    MeasureError,
    SweepError,
    ResultsError,
    StudyError,
    ReportError,
]


@pytest.mark.parametrize("error", USER_ERRORS, ids=lambda e: e.__name__)
def test_every_user_error_derives_from_the_one_base(error):
    assert issubclass(error, GradvarError)


def test_the_cli_prints_any_gradvar_error_as_one_line(monkeypatch, capsys):
    class NewError(ValueError, GradvarError):
        pass

    def fail(args):
        raise NewError("bad input; valid: a, b")

    monkeypatch.setitem(cli._COMMANDS, "report", fail)
    assert cli.main(["report", "results"]) == 2
    err = capsys.readouterr().err
    assert err == "gradvar report: error: bad input; valid: a, b\n"


def test_the_cli_keeps_the_traceback_of_a_bug(monkeypatch):
    def fail(args):
        raise ZeroDivisionError("a bug")

    monkeypatch.setitem(cli._COMMANDS, "report", fail)
    with pytest.raises(ZeroDivisionError):
        cli.main(["report", "results"])


def test_agents_and_envs_never_import_gradvar():
    code = (
        "import sys, agents, agents.train, agents.a2c, agents.checkpoint, envs; "
        "print(sorted(m for m in sys.modules if m.split('.')[0] == 'gradvar'))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_old_module_paths_are_gone():
    for old in ("gradvar.stats", "gradvar.executors", "gradvar.results"):
        sys.modules.pop(old, None)
        with pytest.raises(ModuleNotFoundError):
            __import__(old)
