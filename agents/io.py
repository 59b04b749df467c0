"""Atomic writes and the provenance every result records (package version, source commit).

The lowest layer that writes files: the training loop, the measurement, sweeps and reports all
use these, so a killed process never leaves a half-written file under a final name.
"""

from __future__ import annotations

import functools
import os
import platform
import shlex
import subprocess
import sys
import tempfile
from collections.abc import Callable
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any

import pandas as pd

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

__all__ = [
    "atomic_write",
    "atomic_write_text",
    "atomic_write_parquet",
    "package_version",
    "source_commit",
]


def atomic_write(path: str | os.PathLike, write: Callable[[str], Any]) -> None:
    """Write through ``write(tmp_path)`` to a temporary file, then rename it over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically (flushed to disk before the rename)."""

    def write(tmp: str) -> None:
        with open(tmp, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())

    atomic_write(path, write)


def atomic_write_parquet(path: str | os.PathLike, frame: pd.DataFrame) -> None:
    """Write ``frame`` to ``path`` as parquet, without its index, atomically."""
    atomic_write(path, lambda tmp: frame.to_parquet(tmp, index=False))


@functools.cache
def package_version() -> str:
    """The gradvar version of the code that runs: that of the source tree's ``pyproject.toml``
    when it runs from a checkout (another checkout than the installed one may be first on
    ``sys.path``), else the installed metadata's; ``0+unknown`` when neither is there.

    Read once per process, like :func:`source_commit`: a long-lived process (a sweep's pool
    worker runs job after job) keeps the code it imported, so it records that code's version
    and commit even when the tree changes under it."""
    declared = _source_version(Path(__file__).resolve().parent.parent / "pyproject.toml")
    if declared is not None:
        return declared
    try:
        return metadata.version("gradvar")
    except metadata.PackageNotFoundError:
        return "0+unknown"


def _source_version(pyproject: Path) -> str | None:
    """The version a gradvar ``pyproject.toml`` declares; None if there is none."""
    try:
        project = tomllib.loads(pyproject.read_text()).get("project", {})
    except (OSError, tomllib.TOMLDecodeError):
        return None
    return project.get("version") if project.get("name") == "gradvar" else None


@functools.cache
def source_commit() -> str | None:
    """The git commit of the source tree this code runs from, with ``-dirty`` when it has
    uncommitted changes; None outside a git checkout (e.g. an installed wheel)."""
    here = Path(__file__).resolve().parent
    try:

        def git(*args: str) -> str:
            return subprocess.run(
                ["git", *args], cwd=here, capture_output=True, text=True, check=True, timeout=10
            ).stdout.strip()

        commit = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return None
    return commit + ("-dirty" if dirty else "")


@functools.cache
def machine() -> str:
    """This machine in words: host, cores, CPU model (what timings are recorded with)."""
    model = platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:  # not Linux
        pass
    return f"{platform.node()}, {os.cpu_count()} cores, {model}"


def write_benchmark_csv(path: str | os.PathLike, frame: pd.DataFrame, script: str) -> str:
    """Write a benchmark's rows to ``path`` atomically, after a first comment line with the
    version, commit, machine, date and the command that ran (``script`` and this process's
    arguments); returns that line."""
    command = shlex.join(["python", script, *sys.argv[1:]])
    header = (
        f"# gradvar {package_version()} at {source_commit()}, {machine()}, "
        f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {command}\n"
    )
    atomic_write_text(path, header + frame.to_csv(index=False, float_format="%.4g"))
    return header
