"""`gradvar report`: one self-contained HTML file, checked as text and in a headless Chromium."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pandas as pd
import pytest

from agents.io import package_version
from gradvar.cli import main
from gradvar.report import ReportError, studies

CHROMIUM = Path("/usr/bin/chromium")
BROWSER_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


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
    shown = sum(
        len(re.findall(r'"image/png"', (d / f"{d.name}.ipynb").read_text()))
        for d in executed.values()
    )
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
    # each env and agent's shared fields once (two seeds of each agent), the seeds' own beneath
    assert page.count("Shared by all 2:") == 2
    assert "open_study(" not in page and "plots.setup()" not in page  # code hidden


def test_with_several_seeds_the_pooled_verdict_comes_first(results_dir, layout, tmp_path):
    import json

    fresh = tmp_path / "two-seeds"
    shutil.copytree(results_dir / layout.env, fresh / layout.env)
    shutil.copytree(results_dir / "measure", fresh / "measure")
    # the measurement again, as if of another seed: the pooled table has two seeds
    copy = fresh / "measure" / "asym-ac-seed0-again"
    shutil.copytree(results_dir / "measure" / "asym-ac-seed0", copy)
    config = json.loads((copy / "config.json").read_text())
    config["runs"][0]["seed"] += 1
    (copy / "config.json").write_text(json.dumps(config))
    out = tmp_path / "r.html"
    assert main(["report", str(fresh), "-o", str(out), "--study", "learning_curves"]) == 0
    page = out.read_text()
    pooled, per_seed = page.index('id="across-seeds-table"'), page.index('id="verdict-table"')
    assert pooled < per_seed < page.index('id="Learning-curves"')
    folded = page.rindex("<details><summary>Per seed:", 0, per_seed)
    assert "</details>" not in page[folded:per_seed]  # the per-seed rows are folded away
    assert "<th>unit</th>" in page[per_seed:] and "<td>episodes</td>" in page[per_seed:]


def test_refusals_and_bad_input(report, results_dir, tmp_path, capsys):
    assert main(["report", str(results_dir), "-o", str(report)]) == 2
    assert "already exists; choose another -o or pass --force" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["report", str(empty), "-o", str(tmp_path / "r.html")]) == 2
    assert "nothing to report under" in capsys.readouterr().err
    assert (
        main(["report", str(results_dir), "-o", str(tmp_path / "r.html"), "-p", "envs", "cleaner"])
        == 2
    )
    assert "no results for env(s) cleaner" in capsys.readouterr().err
    assert (
        main(["report", str(results_dir), "-o", str(tmp_path / "r.html"), "-p", "bins", "3"]) == 2
    )
    assert "no chosen study has parameter(s) bins; valid: agents, band" in capsys.readouterr().err


def test_tables_print_the_verdicts_as_markdown(results_dir, tmp_path, capsys):
    from gradvar.report.table import markdown

    frame = pd.DataFrame({"a": [1.23456, float("nan")], "b|c": ["x", None]})
    assert markdown(frame) == "| a | b\\|c |\n|---|---|\n| 1.235 | x |\n|  |  |"
    assert main(["report", str(results_dir), "--tables"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("## Verdict\n\n| env | agent | seed |")
    assert "| critics | unit | form |" in out
    assert "\n## Across seeds\n\n| env |" in out and "| heavenhell-3 | asym-ac |" in out
    assert not (Path.cwd() / "report.html").exists()  # no HTML written
    (tmp_path / "empty").mkdir()
    assert main(["report", str(tmp_path / "empty"), "--tables"]) == 2
    assert "no measurements under" in capsys.readouterr().err


def test_report_runs_missing_studies_and_reruns_changed_ones_only_with_force(
    results_dir, layout, tmp_path, capsys
):
    fresh = tmp_path / "fresh"
    shutil.copytree(results_dir / layout.env, fresh / layout.env)  # runs only, no studies
    out = tmp_path / "lc.html"
    assert main(["report", str(fresh), "-o", str(out), "--study", "learning_curves"]) == 0
    assert (fresh / "studies" / "learning_curves" / "learning_curves.ipynb").exists()
    assert "band='sd'" in out.read_text()
    capsys.readouterr()
    other = tmp_path / "lc-ci95.html"
    args = [
        "report",
        str(fresh),
        "-o",
        str(other),
        "--study",
        "learning_curves",
        "-p",
        "band",
        "ci95",
        "-p",
        "agents",
        "sym-ac",
        "-p",
        "source",
        "eval_greedy",
        "-p",
        "points",
        "20",
    ]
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
    assert (
        main(["report", str(fresh), "-o", str(tmp_path / "x.html"), "--study", "critic_learning"])
        == 2
    )
    assert "study critic_learning: no critic errors" in capsys.readouterr().err


#: Tables that pass the window's right edge without a box of their own that scrolls sideways
#: (their parent, fitting in the window): a wide table must not widen the page or its section.
WIDER_THAN_THE_PAGE = """els => {
  const width = document.documentElement.clientWidth;
  const scrolls = e => ['auto', 'scroll'].includes(getComputedStyle(e).overflowX);
  return els.filter(t => t.getBoundingClientRect().right > width + 1 &&
                         !(scrolls(t.parentElement) &&
                           t.parentElement.getBoundingClientRect().right <= width + 1))
            .map(t => t.className || t.parentElement.className).slice(0, 5);
}"""


@pytest.mark.skipif(
    not CHROMIUM.exists(), reason="Debian's chromium is not installed (.ci/run installs it)"
)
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
                "img", "els => els.map(e => e.complete && e.naturalWidth > 0)"
            )
            verdict_rows = page.locator("#verdict-table tbody tr").count()
            heading = page.locator("h1").first.inner_text()
            page_width = page.evaluate("document.documentElement.clientWidth")
            too_wide = page.eval_on_selector_all("table", WIDER_THAN_THE_PAGE)
            scroll_width = page.evaluate("document.documentElement.scrollWidth")
            shot = tmp_path / "report.png"
            page.screenshot(path=str(shot), full_page=True)
        finally:
            browser.close()
    assert console == [] and failed == []
    assert all(url.startswith(("file:", "data:")) for url in requests), requests
    assert decoded and all(decoded)
    assert verdict_rows == 4  # the start and final checkpoints, each in both weight forms
    assert heading.startswith("gradvar report")
    # nothing runs off the right edge of a 1280-px window: wide tables scroll in their own box
    assert scroll_width <= page_width and too_wide == [], too_wide
    assert shot.stat().st_size > 50_000


def test_compacted_figures_keep_their_pixels_within_the_palette_and_shrink(tmp_path):
    import base64
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from PIL import Image

    from gradvar.report.html import MAX_IMAGE_WIDTH, compact_png, refresh_file

    fig, ax = plt.subplots(figsize=(12, 4), dpi=150)  # 1800 px wide: scaled down
    x = np.linspace(0, 10, 400)
    for k in range(6):
        ax.plot(x, np.sin(x + k), label=str(k))
    ax.legend()
    raw = io.BytesIO()
    fig.savefig(raw, format="png")
    plt.close(fig)
    small = compact_png(raw.getvalue())
    before, after = Image.open(raw), Image.open(io.BytesIO(small))
    assert len(small) < len(raw.getvalue()) / 2
    assert after.width == MAX_IMAGE_WIDTH
    assert abs(after.height / after.width - before.height / before.width) < 0.01
    scaled = np.asarray(before.convert("RGB").resize(after.size), dtype=float)
    assert np.abs(np.asarray(after.convert("RGB"), dtype=float) - scaled).mean() < 8

    page = (
        "<html><head><style>.gv-header { old: rule; }</style></head><body><img src="
        f'"data:image/png;base64,{base64.b64encode(raw.getvalue()).decode()}"></body></html>'
    )
    path = tmp_path / "old.html"
    path.write_text(page)
    refresh_file(path)
    text = path.read_text()
    assert "old: rule" not in text and "overflow-x: auto" in text
    assert len(text) < len(page) / 2
    path.write_text("<html><body>not a report</body></html>")
    with pytest.raises(ReportError, match="not a gradvar report"):
        refresh_file(path)


def test_shared_fields_are_those_every_config_has_alike():
    from gradvar.report.html import shared_fields

    configs = [{"a": 1, "b": 2, "c": [1, 2], "d": 0}, {"a": 1, "b": 3, "c": [1, 2]}]
    shared, own = shared_fields(configs)
    assert shared == {"a": 1, "c": [1, 2]}  # "d" is missing from one: not shared
    assert own == [{"b": 2, "d": 0}, {"b": 3}]
    assert shared_fields([]) == ({}, [])
