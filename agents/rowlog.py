"""Per-update rows in a parquet file that a training run can checkpoint cheaply.

A parquet file cannot be appended to, so each write costs O(rows): done with every checkpoint
that is O(rows^2) over a run, a third of the training time at the 50k rows of a 3M-step
Heaven-Hell-3 run (benchmarks/checkpoint.py). A :class:`RowLog` rewrites its file at most every
:data:`WRITE_SECONDS`; the rows since then (its tail) travel in the latest checkpoint as plain
data (so ``torch.load(weights_only=True)`` still reads it), and a resume takes the prefix of the
file that checkpoint names plus its tail. ``metrics.parquet`` and ``gradients.parquet`` are
both kept this way.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pandas as pd

from agents import checkpoint as ckpt
from agents.io import atomic_write_parquet

__all__ = ["WRITE_SECONDS", "RowLog"]

#: The most often a :class:`RowLog` rewrites its file (seconds), forced writes aside.
WRITE_SECONDS = 30.0


class RowLog:
    """A file's rows: those already written to it and the newer ``tail``.

    ``name`` keys its entries in a checkpoint (``<name>_rows``, ``<name>_tail``); ``empty`` is
    the frame :meth:`frame` gives while there are no rows (columns and dtypes of the file).
    """

    def __init__(self, name: str, empty: pd.DataFrame | None = None):
        self.name = name
        self.empty = empty if empty is not None else pd.DataFrame()
        self.written = self.empty
        self.tail: list[dict[str, Any]] = []
        self._next_write = 0.0  # the first checkpoint writes the file

    def append(self, row: dict[str, Any]) -> None:
        self.tail.append(row)

    def frame(self) -> pd.DataFrame:
        """Every row, written or not."""
        if not self.tail:
            return self.written
        new = pd.DataFrame(self.tail)
        return new if self.written.empty else pd.concat([self.written, new], ignore_index=True)

    def write(self, path: Path, force: bool = False) -> None:
        """Rewrite ``path`` with every row, if forced or due (and there is a new row)."""
        now = time.monotonic()
        if not (force or now >= self._next_write) or not self.tail:
            return
        frame = self.frame()
        atomic_write_parquet(path, frame)
        self.written, self.tail = frame, []
        self._next_write = now + WRITE_SECONDS

    def state(self) -> dict[str, Any]:
        """What a checkpoint needs to restore the rows up to it."""
        return {f"{self.name}_rows": len(self.written), f"{self.name}_tail": list(self.tail)}

    def restore(
        self,
        path: Path,
        data: dict[str, Any] | None,
        legacy: Callable[[pd.DataFrame], pd.DataFrame],
    ) -> None:
        """Take the rows up to checkpoint ``data``: a prefix of ``path`` and the tail it carries.

        A checkpoint without this log's entries (``None``, or one written before the tail
        existed, when the file was rewritten with every checkpoint) keeps ``legacy(file)``.
        """
        path = Path(path)
        frame = pd.read_parquet(path) if path.exists() else self.empty
        key = f"{self.name}_rows"
        if data is None or key not in data:
            kept, tail = (legacy(frame) if len(frame) else self.empty), []
        else:
            n = data[key]
            if len(frame) < n:
                raise ckpt.CheckpointError(
                    f"{path} has {len(frame)} rows, fewer than the "
                    f"{n} its latest checkpoint was written after"
                )
            kept, tail = (frame.iloc[:n] if n else self.empty), list(data[f"{self.name}_tail"])
        self.written, self.tail = kept.reset_index(drop=True), tail
        self._next_write = 0.0
