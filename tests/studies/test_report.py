"""`gradvar report`: one self-contained HTML file, checked as text and in a headless Chromium."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pandas as pd
import pytest

from agents.io import package_version
from gradvar.report import studies
from gradvar.cli import main

CHROMIUM = Path("/usr/bin/chromium")
BROWSER_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--no-first-run"]


@pytest.fixture(scope="module")
def report(results_dir, executed, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("report") / "report.html"
    assert main(["report", str(results_dir), "-o", str(out)]) == 0
    return out


def test_the_report_holds_everything_and_fetches_nothing(report, results_dir, executed):
    page = report.read_text()
    assert 'id="verdict-table"' in page and "Var[SHPG]/Var[HOPG]" in page
    assert page.index('id="verdict-table"') < page.index('id="Learning-curves"')  # verdict first
    assert 'alt="figure: Return against env steps (Learning curves)"' in page
    assert package_version() in page and str(results_dir) in page
    assert not re.search(r"<script[^>]*\bsrc=", page)  # no require.js, MathJax, ...
    assert not re.search(r"(src|href)=[\"']?(https?:)?//", page)
    # figures inline: one PNG per figure of the executed studies
    shown = sum(len(re.findall(r'"image/png"', (d / f"{d.name}.ipynb").read_text()))
                for d in executed.values())
    assert page.count('src="data:image/png;base64,') == shown
    # the table of contents points at ids that exist
    targets = re.findall(r"href=[\"']#([^\"']+)[\"']", page)
    assert len(targets) > 10
    for target in targets:
        assert re.search(rf"id=[\"']{re.escape(target)}[\"']", page), target
    # the config of every run used, collapsed
    for agent in ("asym-ac", "sym-ac"):
        for seed in (0, 1):
            assert f"heavenhell-3/{agent}/seed{seed}" in page
    assert page.count("<details>") >= 2 + 4 + 1
    assert "open_study(" not in page and "plots.setup()" not in page  # code hidden


def test_refusals_and_bad_input(report, results_dir, tmp_path, capsys):
    assert main(["report", str(results_dir), "-o", str(report)]) == 2
    assert "already exists; choose another -o or pass --force" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["report", str(empty), "-o", str(tmp_path / "r.html")]) == 2
    assert "nothing to report under" in capsys.readouterr().err
    assert main(["report", str(results_dir), "-o", str(tmp_path / "r.html"), "-p", "envs",
                 "cleaner"]) == 2
    assert "no results for env(s) cleaner" in capsys.readouterr().err
    assert main(["report", str(results_dir), "-o", str(tmp_path / "r.html"), "-p", "bins",
                 "3"]) == 2
    assert "no chosen study has parameter(s) bins; valid: agents, band" in capsys.readouterr().err


def test_report_runs_missing_studies_and_reruns_changed_ones_only_with_force(
        results_dir, layout, tmp_path, capsys):
    fresh = tmp_path / "fresh"
    shutil.copytree(results_dir / layout.env, fresh / layout.env)  # runs only, no studies
    out = tmp_path / "lc.html"
    assert main(["report", str(fresh), "-o", str(out), "--study", "learning_curves"]) == 0
    assert (fresh / "studies" / "learning_curves" / "learning_curves.ipynb").exists()
    assert "band='sd'" in out.read_text()
    capsys.readouterr()
    other = tmp_path / "lc-ci95.html"
    args = ["report", str(fresh), "-o", str(other), "--study", "learning_curves", "-p", "band",
            "ci95", "-p", "agents", "sym-ac", "-p", "source", "eval_greedy", "-p", "points", "20"]
    assert main(args) == 2
    assert "was executed with other parameters" in capsys.readouterr().err
    assert not other.exists()
    assert main([*args, "--force"]) == 0  # reruns the study with the new parameters
    assert "band='ci95'" in other.read_text()
    executed = fresh / "studies" / "learning_curves"
    params = studies.executed_parameters(executed / "learning_curves.ipynb")
    assert params["points"] == 20 and params["source"] == "eval_greedy"
    table = pd.read_csv(executed / "tables" / "final_returns.csv")
    assert table["variant"].tolist() == ["sym-ac"]
    assert main(["report", str(fresh), "-o", str(tmp_path / "x.html"), "--study",
                 "critic_learning"]) == 2
    assert "study critic_learning: no critic errors" in capsys.readouterr().err


@pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's chromium is not installed "
                                                   "(.ci/run installs it)")
def test_the_report_in_a_headless_browser(report, tmp_path):
    sync_api = pytest.importorskip("playwright.sync_api")
    console, failed, requests = [], [], []
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=BROWSER_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.on("console", lambda m: console.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: console.append(str(e)))
            page.on("requestfailed", lambda r: failed.append(r.url))
            page.on("request", lambda r: requests.append(r.url))
            page.goto(report.as_uri(), wait_until="load")
            decoded = page.eval_on_selector_all(
                "img", "els => els.map(e => e.complete && e.naturalWidth > 0)")
            verdict_rows = page.locator("#verdict-table tbody tr").count()
            heading = page.locator("h1").first.inner_text()
            shot = tmp_path / "report.png"
            page.screenshot(path=str(shot), full_page=True)
        finally:
            browser.close()
    assert console == [] and failed == []
    assert all(url.startswith(("file:", "data:")) for url in requests), requests
    assert decoded and all(decoded)
    assert verdict_rows == 2  # the start and final checkpoints
    assert heading.startswith("gradvar report")
    assert shot.stat().st_size > 50_000
