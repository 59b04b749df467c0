"""The base class of the errors a user can fix.

Every error raised for bad input that the user can correct (an unknown env name, an unreadable
``.pomdp`` file, a bad config, an existing run, a bad measurement or sweep request) derives
from :class:`GradvarError`.
The CLI reports such an error as one line naming the problem and exits with status 2; any other
exception is a bug and keeps its traceback. Each subclass also keeps the built-in base that fits
it (``ValueError`` for bad values), so ``except ValueError`` goes on catching it.
"""

from __future__ import annotations


class GradvarError(Exception):
    """An error in the user's input: the CLI prints its message on one line and exits with 2.

    Subclass it (together with the fitting built-in exception) for every error that a user can
    fix; the message must say what was wrong and, where there is a set of valid choices, name them.
    """
