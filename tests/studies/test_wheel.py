"""An installed wheel (not the source tree) runs `gradvar study list`, `gradvar study run` and
`gradvar report`: the notebooks and the report template ship as package data."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """The project built into a wheel and installed (without dependencies) into a folder."""
    work = tmp_path_factory.mktemp("wheel")
    # a clean copy of the sources: a build/ folder left in the checkout would leak into the wheel
    source = work / "source"
    shutil.copytree(
        ROOT,
        source,
        ignore=shutil.ignore_patterns(
            ".git", ".venv", "build", "dist", "*.egg-info", "runs", "results", "__pycache__"
        ),
    )
    build = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            str(source),
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(work / "dist"),
        ],
        capture_output=True,
        text=True,
        cwd=work,
    )
    if build.returncode != 0:
        pytest.fail(f"building the wheel failed:\n{build.stderr[-2000:]}")
    wheel = next((work / "dist").glob("gradvar-*.whl"))
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--no-deps",
            "-q",
            "--target",
            str(work / "site"),
            str(wheel),
        ],
        check=True,
        capture_output=True,
    )
    return work / "site"


def run(site: Path, cwd: Path, *args: str) -> subprocess.CompletedProcess:
    # the installed copy first on the path, and a folder outside the source tree as cwd
    env = {**os.environ, "PYTHONPATH": str(site)}
    return subprocess.run(
        [sys.executable, *args], capture_output=True, text=True, cwd=cwd, env=env, timeout=600
    )


def test_the_installed_wheel_runs_studies_and_the_report(site, results_dir, tmp_path):
    where = run(
        site,
        tmp_path,
        "-c",
        "import gradvar, studies, envs, agents; "
        "print(gradvar.__file__, studies.__file__, envs.__file__, agents.__file__)",
    )
    assert where.returncode == 0, where.stderr
    assert all(path.startswith(str(site)) for path in where.stdout.split()), where.stdout
    assert sorted(p.name for p in (site / "studies").glob("*.ipynb")) == sorted(
        p.name for p in (ROOT / "studies").glob("*.ipynb")
    )

    listed = run(site, tmp_path, "-m", "gradvar.cli", "study", "list")
    assert listed.returncode == 0, listed.stderr
    assert "learning_curves" in listed.stdout and "gradient_variance" in listed.stdout

    results = tmp_path / "results"
    shutil.copytree(results_dir, results, ignore=shutil.ignore_patterns("studies"))
    ran = run(
        site,
        tmp_path,
        "-m",
        "gradvar.cli",
        "study",
        "run",
        "learning_curves",
        "--results",
        str(results),
    )
    assert ran.returncode == 0, ran.stderr[-3000:]
    assert (results / "studies" / "learning_curves" / "learning_curves.ipynb").is_file()

    page = tmp_path / "report.html"
    made = run(
        site,
        tmp_path,
        "-m",
        "gradvar.cli",
        "report",
        str(results),
        "-o",
        str(page),
        "--study",
        "learning_curves",
    )
    assert made.returncode == 0, made.stderr[-3000:]
    assert "gradvar report" in page.read_text()
