"""The user-fixable errors of ``envs`` share the base :class:`envs.GradvarError`."""

from __future__ import annotations

import pytest

import envs
from envs.errors import GradvarError
from envs.pomdp_file import parse_pomdp


def test_gradvar_error_is_exported_from_envs():
    assert envs.GradvarError is GradvarError
    assert "GradvarError" in envs.__all__
    assert issubclass(GradvarError, Exception) and not issubclass(GradvarError, ValueError)


@pytest.mark.parametrize("error", [envs.UnknownEnvError, envs.PomdpFormatError])
def test_user_errors_keep_value_error_and_add_gradvar_error(error):
    assert issubclass(error, GradvarError)
    assert issubclass(error, ValueError)  # `except ValueError` callers keep working


@pytest.mark.parametrize(
    "fail, words",
    [
        (lambda: envs.make("nope"), ["unknown env 'nope'", "heavenhell-3", "cleaner", ".pomdp"]),
        (
            lambda: parse_pomdp(
                "states: 2\nactions: 1\nobservations: 1\nstart: 0.5 0.4\n", "m.pomdp"
            ),
            ["m.pomdp, line 4", "start distribution sums to 0.9"],
        ),
    ],
)
def test_raised_errors_are_caught_as_gradvar_errors_on_one_line(fail, words):
    with pytest.raises(GradvarError) as caught:
        fail()
    message = str(caught.value)
    assert "\n" not in message
    for word in words:
        assert word in message
