"""The named choices of the measurement, each spelled once, and the parser for comma lists.

The config dataclasses validate against these tuples and the command line offers them as its
``choices``, so the two never disagree. Training's own choices (agents, Q estimators) live in
:mod:`agents.config` (``AGENTS``, ``Q_ESTIMATORS``), the layer that owns them.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Literal, get_args

Form = Literal["q", "advantage"]
"""psi of the estimators: Q (the paper's formula) or the advantage Q - V (what A2C trains with)."""
FORMS: tuple[Form, ...] = get_args(Form)
FormChoice = Literal["both", "q", "advantage"]
"""The forms a measurement reports: both (Q first), or one."""
FORM_CHOICES: tuple[FormChoice, ...] = get_args(FormChoice)

Unit = Literal["episodes", "transitions"]
"""The minibatch unit: whole i.i.d. episodes, or single transitions (the paper's formula)."""
UNITS: tuple[Unit, ...] = get_args(Unit)

CriticSource = Literal["fitted", "run"]
"""Critics fitted afresh with equal budgets, or the run's own critic and shadow critic."""
CRITIC_SOURCES: tuple[CriticSource, ...] = get_args(CriticSource)

CheckpointWord = Literal["start", "early", "mid", "final"]
"""A kept checkpoint by position: the first, the second, the middle one, the last."""
CHECKPOINT_WORDS: tuple[CheckpointWord, ...] = get_args(CheckpointWord)


def split_list(value: str | Iterable[str] | None) -> tuple[str, ...]:
    """``"a, b,c"`` or ``["a", "b "]`` as ``("a", "b", "c")``; blanks dropped, None is ``()``."""
    if value is None:
        return ()
    if isinstance(value, str):
        value = value.split(",")
    return tuple(str(v).strip() for v in value if str(v).strip())


def split_ints(text: str) -> tuple[int, ...]:
    """``"1,2, 4"`` as ``(1, 2, 4)``; raises ValueError naming the text otherwise."""
    try:
        return tuple(int(x) for x in split_list(text))
    except ValueError:
        raise ValueError(f"expected comma-separated integers, got {text!r}") from None


def is_checkpoint_token(token: str) -> bool:
    """Whether ``token`` names a checkpoint: one of :data:`CHECKPOINT_WORDS` or env steps."""
    return token in CHECKPOINT_WORDS or token.isdigit()
