"""The reference .pomdp models of the shared/ folder next to the repository, for the env tests
(a test that needs one skips where that folder is absent, as on a fresh clone)."""

from __future__ import annotations

from functools import cache
from pathlib import Path

import pytest

from envs.pomdp_file import load_pomdp
from envs.tabular import TabularModel

REFERENCE = Path(__file__).resolve().parents[2] / ".." / "shared" / "reference" / "pomdps"


@cache
def reference(name: str) -> TabularModel:
    """The reference model ``name`` (``REFERENCE/<name>.pomdp``), parsed once."""
    path = REFERENCE / f"{name}.pomdp"
    if not path.is_file():
        pytest.skip(
            f"reference model {path} is not available (the shared/ folder next to the "
            f"repository holds it)"
        )
    return load_pomdp(path)
