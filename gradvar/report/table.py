"""The readable tables: what `gradvar measure` prints at the end, and `gradvar report --tables`."""

from __future__ import annotations

import math
import os
from typing import Any

import pandas as pd

from gradvar.measure.plan import OracleHorizon, format_seconds


def print_table(results: dict[str, Any]) -> None:
    """Per checkpoint: per-unit variance and cosine to g_ref by estimator and M, then the
    verdict."""
    for res in results["results"]:
        meta, summ = res["meta"], res["summary"]
        print(
            f"\ncheckpoint at {meta['checkpoint_steps']} env steps: bank "
            f"{meta['bank_episodes']} episodes (mean length {meta['mean_episode_length']:.1f}, "
            f"return {meta['bank_return_mean']:.3f}), reference {meta['ref_episodes']} "
            f"episodes, split-half cosine {meta['ref_split_half_cos']:.3f}"
        )
        if meta.get("oracle_horizon") and meta.get("oracle_rollout_steps"):
            print(OracleHorizon(**meta["oracle_horizon"]).describe())
        # the first critic fit's rows (the verdict pools every fit and names their range)
        summ = summ[~summ["estimator"].str.contains("@")]
        index = ["form", "estimator"] if "form" in summ else ["estimator"]
        with pd.option_context("display.width", 160, "display.max_columns", 20):
            var = summ.pivot(index=index, columns="batch_size", values="per_episode_variance")
            cos = summ.pivot(index=index, columns="batch_size", values="cos_ref_mean")
            print("\nper-unit variance M * tr Cov (rows: estimator, columns: M)")
            print(var.to_string(float_format=lambda x: f"{x:.4g}"))
            if "mse" in summ:
                one = summ[summ["batch_size"] == summ["batch_size"].min()]
                print("\nper unit: tr Cov, squared bias (against exact critics) and MSE")
                print(
                    one.set_index(index)[["trace_cov", "bias_sq", "bias_sq_se", "mse"]].to_string(
                        float_format=lambda x: f"{x:.4g}"
                    )
                )
            print("\nmean cosine to the reference gradient (raw: shrunk by g_ref's own noise)")
            print(cos.to_string(float_format=lambda x: f"{x:.3f}"))
            if "cos_true_mean" in summ and summ["cos_true_mean"].notna().any():
                true = summ.pivot(index=index, columns="batch_size", values="cos_true_mean")
                print("\nnoise-corrected cosine to the true gradient, E cos(g_M, G)")
                print(true.to_string(float_format=lambda x: f"{x:.3f}"))
            if len(res["decomposition"]):
                cols = [
                    c for c in ("form", "term", "value", "lo", "hi") if c in res["decomposition"]
                ]
                print("\nvariance decomposition and critic errors")
                print(
                    res["decomposition"][cols].to_string(
                        index=False, float_format=lambda x: f"{x:.4g}"
                    )
                )
        print("\nverdict: " + res["verdict"]["statement"])
        fitted = meta.get("critic_fit")
        if fitted and fitted["checks"]:
            why = {
                "flat": "every held-out TD loss had stopped falling",
                "budget": "the update budget was reached",
            }[fitted["stopped_by"]]
            print(f"critics: {fitted['updates']} updates each ({why})")
        if meta.get("seconds"):
            planned = meta.get("plan", {}).get("stages", {})
            print(
                "time: "
                + ", ".join(_spent(k, v, planned.get(k)) for k, v in meta["seconds"].items())
            )


def _spent(stage: str, seconds: float, plan: dict[str, Any] | None) -> str:
    """A stage's seconds, and its planned time where it was planned."""
    if plan is None:
        return f"{stage} {seconds:.0f} s"
    bound = "at most " if plan["upper_bound"] else ""
    return f"{stage} {seconds:.0f} s (planned {bound}{format_seconds(plan['planned_seconds'])})"


def markdown(frame: pd.DataFrame) -> str:
    """``frame`` as a Markdown pipe table (without its index; floats to 4 significant digits,
    NaN as an empty cell)."""

    def cell(value: Any) -> str:
        if isinstance(value, float):
            text = "" if math.isnan(value) else f"{value:.4g}"
        else:
            text = "" if value is None else str(value)
        return text.replace("|", "\\|")

    head = "| " + " | ".join(cell(c) for c in frame.columns) + " |"
    rule = "|" + "---|" * len(frame.columns)
    rows = ["| " + " | ".join(cell(v) for v in row) + " |" for row in frame.itertuples(index=False)]
    return "\n".join([head, rule, *rows])


def result_tables(root: str | os.PathLike) -> str:
    """The verdicts of every measurement under ``root`` and their pooling over seeds, as
    Markdown (the tables at the head of ``gradvar report``'s HTML)."""
    # imported here: `gradvar measure` prints with this module and need not load the results
    # discovery (and the sweep package behind it)
    from gradvar.report.results import (
        ResultsError,
        across_seeds,
        across_seeds_table,
        discover,
        verdict_table,
    )

    results = discover(root)
    if not results.measurements:
        raise ResultsError(
            f"no measurements under {results.root} to tabulate; it holds {results.describe()}"
        )
    verdicts = results.verdicts()
    return (
        "## Verdict\n\n"
        + markdown(verdict_table(verdicts))
        + "\n\n## Across seeds\n\n"
        + markdown(across_seeds_table(across_seeds(verdicts)))
        + "\n"
    )
