"""The study notebooks executed through `gradvar study run` on a tiny real results folder.

Each study must run to the end, show its figures, and write tables whose numbers are exactly
those of the results files (recomputed here straight from the parquet and JSON files); bad
input must stop with one clear line before papermill starts (CLI) or in the first cell (a
notebook run directly).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import papermill as pm
import pytest
from papermill.exceptions import PapermillExecutionError

from gradvar.cli import main
from gradvar.report import studies


def outputs(notebook: Path) -> list[dict]:
    nb = json.loads(notebook.read_text())
    return [o for c in nb["cells"] if c["cell_type"] == "code" for o in c.get("outputs", [])]


def images(notebook: Path) -> int:
    return sum("image/png" in o.get("data", {}) for o in outputs(notebook))


def assert_ran_cleanly(out: Path, name: str, min_images: int) -> None:
    nb = out / f"{name}.ipynb"
    assert not [o for o in outputs(nb) if o["output_type"] == "error"]
    assert images(nb) >= min_images
    assert studies.executed_parameters(nb)["output_dir"] == "."
    assert not list(out.parent.glob(f".{name}.*"))  # no temporary folder left behind


def test_list_shows_every_study_with_its_parameters(layout, capsys):
    assert main(["study", "list"]) == 0
    printed = capsys.readouterr().out
    for name in layout.studies:
        assert f"{name}:" in printed
    assert "band = 'sd'" in printed and "checkpoints = ''" in printed
    assert "results_dir" not in printed  # set by `study run` itself


def test_learning_curves_table_is_the_runs_final_returns(results_dir, executed, layout):
    out = executed["learning_curves"]
    assert_ran_cleanly(out, "learning_curves", 1)
    table = pd.read_csv(out / "tables" / "final_returns.csv")
    assert sorted(table["variant"]) == sorted(layout.agents)
    for agent in layout.agents:
        greedy, sampled, steps = [], [], []
        for seed in layout.seeds:
            m = pd.read_parquet(
                results_dir / layout.env / agent / f"seed{seed}" / "metrics.parquet"
            )
            last = m[m["kind"] == "eval"].iloc[-1]
            greedy.append(last["eval_return_greedy"])
            sampled.append(last["eval_return_sampled"])
            steps.append(m["env_steps"].max())
        row = table[table["variant"] == agent].iloc[0]
        assert row["env"] == layout.env and row["runs"] == len(layout.seeds)
        assert row["optimal"] == 1.0
        assert row["env_steps"] == min(steps)
        assert row["final_greedy_mean"] == pytest.approx(np.mean(greedy))
        assert row["final_sampled_mean"] == pytest.approx(np.mean(sampled))
        assert row["final_sampled_sd"] == pytest.approx(np.std(sampled, ddof=1), nan_ok=True)


def test_agent_comparison_tables_are_the_export_s_solve_figures(tmp_path, executed):
    assert_ran_cleanly(executed["agent_comparison"], "agent_comparison", 0)
    # an export of 3 seeds of two agents, with known solve figures
    folder = tmp_path / "export"
    folder.mkdir()
    steps = {"asym-ac": [100.0, 200.0, 300.0], "sym-ac": [400.0, 500.0, None]}
    final = {"asym-ac": [1.0, 0.9, 0.8], "sym-ac": [0.7, 0.6, 0.2]}
    rows, curves = [], []
    for agent in steps:
        for i in range(3):
            keys = {
                "job_id": f"{agent}{i}",
                "env": "heavenhell-3",
                "agent": agent,
                "seed_index": i,
                "seed": 10 * i,
            }
            rows.append(
                {
                    **keys,
                    "threshold": 0.9,
                    "steps": steps[agent][i],
                    "window_first": steps[agent][i],
                    "largest_drop": 0.1 * i,
                    "final_window": final[agent][i],
                    "budget": 1000,
                }
            )
            curves.append(
                {
                    **keys,
                    "kind": "train",
                    "env_steps": 1000,
                    "episodes": 100,
                    "bin_episodes": 100,
                    "return_mean": final[agent][i],
                }
            )
    pd.DataFrame(rows).to_csv(folder / "solves.csv", index=False)
    pd.DataFrame(rows).iloc[:, :5].to_csv(folder / "runs.csv", index=False)
    pd.DataFrame(curves).to_parquet(folder / "curves.parquet", index=False)
    assert main(["study", "run", "agent_comparison", "--results", str(folder)]) == 0
    tables = folder / "studies" / "agent_comparison" / "tables"
    summary = pd.read_csv(tables / "solve_summary.csv").set_index("agent")
    assert summary.loc["asym-ac", "solved"] == 3 and summary.loc["sym-ac", "solved"] == 2
    half = 4.302652729911275 * 100.0 / np.sqrt(3)  # t(0.975, 2) s / sqrt(3), s = 100
    assert summary.loc["asym-ac", "steps_mean"] == pytest.approx(200.0)
    assert summary.loc["asym-ac", "steps_hi"] == pytest.approx(200.0 + half)
    assert np.isnan(summary.loc["sym-ac", "steps_mean"])  # one seed never solved
    assert summary.loc["sym-ac", "steps_median"] == 500.0  # of 400, 500, inf
    table = pd.read_csv(tables / "comparison.csv").set_index("figure")
    assert set(table["other"]) == {"sym-ac"}
    returns = table.loc["final windowed return"]
    assert returns["mean_diff"] == pytest.approx(0.5 - 0.9)
    solved = table.loc["env steps to a confirmed solve"]
    assert solved["mean_diff"] == pytest.approx(450.0 - 200.0)
    assert (solved["reached_a"], solved["reached_b"]) == (3, 2)
    # every sym-ac run ranks after every asym-ac run: p = 2 / C(6, 3) = 0.1, not resolved alone
    assert solved["mann_whitney_p"] == pytest.approx(0.1)
    # the Welch interval of the solved runs excludes 0, but a sym-ac run never solved: that
    # interval covers a subset selected by success, so it does not decide
    assert solved["mean_diff_lo"] > 0 and not solved["interval_decides"]
    assert pd.isna(solved["higher"])
    # so Sec. 3.3's claim is not resolved on these 3 seeds; no asym-ac-ais runs: no Figure 2
    # claim
    claims = pd.read_csv(tables / "claims.csv")
    assert list(claims["claim"]) == ["Sec. 3.3: asym-ac learns faster and more stably than sym-ac"]
    assert list(claims["holds"]) == ["not resolved"]
    assert list(claims["parts"]) == [
        "sym-ac solves later: not resolved; sym-ac drops further: not resolved"
    ]


def test_gradient_variance_tables_are_the_measurement(results_dir, executed):
    out = executed["gradient_variance"]
    # minibatch scaling, bias/noise, decomposition, and HOPG vs SHPG over training
    assert_ran_cleanly(out, "gradient_variance", 4)
    measured = results_dir / "measure" / "asym-ac-seed0"
    verdict = json.loads((measured / "verdict.json").read_text())["checkpoints"]
    table = pd.read_csv(out / "tables" / "verdict.csv").sort_values(
        ["checkpoint_steps", "form"], kind="stable"
    )
    # one row per checkpoint and weight form (Q and advantage by default)
    per_form = sorted(
        ((c["checkpoint_steps"], f, v) for c in verdict for f, v in c["forms"].items()),
        key=lambda x: x[:2],
    )
    assert list(zip(table["checkpoint_steps"], table["form"])) == [x[:2] for x in per_form]
    for row, (_, _, v) in zip(table.itertuples(), per_form):
        for which in ("learned", "oracle"):
            assert getattr(row, f"{which}_variance_ratio") == pytest.approx(
                v[which]["variance_ratio_shpg_over_hopg"]
            )
            assert getattr(row, f"{which}_variance_ratio_lo") == pytest.approx(
                v[which]["variance_ratio_lo"]
            )
            assert getattr(row, f"{which}_lower_variance") == v[which]["lower_variance"]
        assert row.statement == v["statement"]
    summary = pd.read_csv(out / "tables" / "summary.csv")
    truth = pd.read_parquet(measured / "summary.parquet")
    key = ["checkpoint_steps", "form", "estimator", "batch_size"]
    merged = truth.merge(summary, on=key, suffixes=("", "_csv"))
    assert len(merged) == len(truth) == len(summary)
    for col in (
        "per_episode_variance",
        "trace_cov",
        "cos_ref_mean",
        "noise_scale",
        "bias_sq",
        "mse",
    ):
        np.testing.assert_allclose(merged[f"{col}_csv"], merged[col], rtol=1e-12)
    decomposition = pd.read_csv(out / "tables" / "decomposition.csv")
    truth = pd.read_parquet(measured / "decomposition.parquet")
    np.testing.assert_allclose(decomposition["value"], truth["value"], rtol=1e-12)


def test_gradient_variance_pools_the_figures_when_there_are_many_measurements(
    results_dir, executed, tmp_path
):
    # the default (at most 6 measurements) draws the measurement's own three figures beside
    # the three pooled ones and the training-gradients one; with 0 only the pooled ones
    assert images(executed["gradient_variance"] / "gradient_variance.ipynb") == 7
    out = tmp_path / "pooled"
    args = ["study", "run", "gradient_variance", "--results", str(results_dir), "--out", str(out)]
    assert main([*args, "-p", "figures_per_measurement", "0"]) == 0
    nb = out / "gradient_variance.ipynb"
    assert_ran_cleanly(out, "gradient_variance", 4)
    assert images(nb) == 4
    printed = "".join("".join(o.get("text", "")) for o in outputs(nb))
    assert "The minibatch-scaling figures of each of the 1 measurements: not drawn" in printed
    html = "".join("".join(o.get("data", {}).get("text/html", "")) for o in outputs(nb))
    assert "<details><summary>the verdict table: 4 measured checkpoint(s)" in html
    # the tables are written all the same
    for name in ("verdict", "summary", "decomposition"):
        assert (
            pd.read_csv(out / "tables" / f"{name}.csv").shape
            == pd.read_csv(executed["gradient_variance"] / "tables" / f"{name}.csv").shape
        )


def test_critic_learning_table_is_the_decomposition(results_dir, executed):
    out = executed["critic_learning"]
    assert_ran_cleanly(out, "critic_learning", 2)  # oracle errors and TD losses
    table = pd.read_csv(out / "tables" / "critic_errors.csv")
    truth = pd.read_parquet(results_dir / "measure" / "asym-ac-seed0" / "decomposition.parquet")
    for kind, label in (("h", "V(h)"), ("hs", "V(h,s)")):
        want = truth[truth["term"] == f"critic_value_mse_{kind}"].sort_values("checkpoint_steps")
        got = table[table["critic"] == label].sort_values("checkpoint_steps")
        assert got["checkpoint_steps"].tolist() == want["checkpoint_steps"].tolist()
        np.testing.assert_allclose(got["mse"], want["value"], rtol=1e-12)
        np.testing.assert_allclose(got["hi"], want["hi"], rtol=1e-12)


def test_bad_input_gives_one_clear_line(results_dir, executed, layout, tmp_path, capsys):
    def err(*args: str) -> str:
        assert main(list(args)) == 2
        return capsys.readouterr().err

    empty = tmp_path / "empty"
    empty.mkdir()
    assert "no results under" in err("study", "run", "learning_curves", "--results", str(empty))
    msg = err(
        "study", "run", "learning_curves", "--results", str(results_dir), "-p", "envs", "cleaner"
    )
    assert "no results for env(s) cleaner" in msg and "heavenhell-3" in msg
    runs_only = tmp_path / "runs"
    shutil.copytree(results_dir / layout.env, runs_only / layout.env)
    assert "no critic errors" in err("study", "run", "critic_learning", "--results", str(runs_only))
    msg = err(
        "study", "run", "gradient_variance", "--results", str(results_dir), "-p", "checkpoints", "7"
    )
    assert "no measured checkpoint(s) at env steps 7; measured: 0," in msg
    msg = err("study", "run", "figure2", "--results", str(results_dir))
    assert (
        "unknown study 'figure2'; valid: learning_curves, agent_comparison, gradient_variance"
        in msg
    )
    msg = err(
        "study", "run", "learning_curves", "--results", str(results_dir), "-p", "colour", "red"
    )
    assert "has no parameter 'colour'; valid: envs, agents, source, band" in msg
    assert "set by `gradvar study run` itself" in err(
        "study", "run", "learning_curves", "--results", str(results_dir), "-p", "output_dir", "x"
    )
    assert "takes an integer, got 'many'" in err(
        "study", "run", "learning_curves", "--results", str(results_dir), "-p", "points", "many"
    )
    assert "must be one of train, eval_greedy, eval_sampled" in err(
        "study", "run", "learning_curves", "--results", str(results_dir), "-p", "source", "x"
    )
    before = (executed["learning_curves"] / "learning_curves.ipynb").stat().st_mtime_ns
    assert "already holds an executed learning_curves study" in err(
        "study", "run", "learning_curves", "--results", str(results_dir)
    )
    assert (executed["learning_curves"] / "learning_curves.ipynb").stat().st_mtime_ns == before


def test_a_notebook_run_directly_stops_in_its_first_cell_with_the_message(results_dir, tmp_path):
    with pytest.raises(PapermillExecutionError) as caught:
        pm.execute_notebook(
            str(studies.STUDIES_DIR / "learning_curves.ipynb"),
            str(tmp_path / "out.ipynb"),
            kernel_name=studies.KERNEL,
            parameters={"results_dir": str(results_dir), "envs": "car-flag"},
            progress_bar=False,
            cwd=str(tmp_path),
        )
    err = caught.value
    assert err.ename == "ResultsError" and "no results for env(s) car-flag" in err.evalue
    # the short traceback mode: the message alone, no frames of gradvar's code
    assert len(err.traceback) == 1 and "results.py" not in "".join(err.traceback)


def test_gradient_variance_runs_on_gradient_logs_without_measurements(
    results_dir, executed, tmp_path
):
    # runs trained with --log-gradients and never measured: the measurement cells say so in
    # a line each and the training-gradients figure is still drawn
    runs = tmp_path / "runs"
    shutil.copytree(results_dir, runs, ignore=shutil.ignore_patterns("measure", "studies"))
    out = tmp_path / "out"
    args = ["study", "run", "gradient_variance", "--results", str(runs), "--out", str(out)]
    assert main(args) == 0
    assert_ran_cleanly(out, "gradient_variance", 1)
    printed = "".join("".join(o.get("text", "")) for o in outputs(out / "gradient_variance.ipynb"))
    assert "no measurements (`gradvar measure`) among these results" in printed
