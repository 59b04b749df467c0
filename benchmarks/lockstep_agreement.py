"""Do seeds trained in lockstep learn like the same seeds trained one process each?

Run: python benchmarks/lockstep_agreement.py SINGLE LOCKSTEP [--out CSV]

SINGLE and LOCKSTEP are two ``gradvar sweep export`` folders (``solves.csv``, ``runs.csv``) of
one sweep spec, run once with one process per seed and once with ``--lockstep K``, e.g.

    gradvar sweep sweeps/heavenhell3.toml --out runs/hh3-single
    gradvar sweep sweeps/heavenhell3.toml --lockstep 5 --out runs/hh3-lockstep
    gradvar sweep export runs/hh3-single --to reports/data/hh3-single
    gradvar sweep export runs/hh3-lockstep --to reports/data/hh3-lockstep

A stacked update equals each seed's own update to rounding only, and the rounding differences
grow over a run, so the two runs of one seed are two realisations of the same random process,
not one: they are compared as two samples. Per figure (the final windowed return, the env
steps at which the windowed return first reaches 90% of the optimum, and the env steps of the
confirmed solve; ``gradvar.report.solve``), it prints both medians, the difference of the
means with a Welch 95% interval, and the exact two-sided Mann-Whitney U p-value; the two paths
are indistinguishable on a figure when the interval holds 0 and p >= 0.05. A run that never
reached a figure ranks after every run that did, sorts last in the medians (inf where half or
more never reached it) and is left out of the means. (The throughput of the two paths is
``benchmarks/sweep_throughput.py``'s.)
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from agents.io import write_benchmark_csv
from gradvar.report.compare import compare_samples

FIGURES = {
    "final_window": "final windowed return",
    "window_first": "env steps to the windowed 90%",
    "steps": "env steps to a confirmed solve",
}


def _load(folder: Path) -> pd.DataFrame:
    """One row per seed index: the solve figures of an export."""
    if not (folder / "solves.csv").is_file():
        raise SystemExit(f"{folder} has no solves.csv: give a `gradvar sweep export` folder")
    return pd.read_csv(folder / "solves.csv").set_index("seed_index").sort_index()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("single", type=Path, help="export of the one-process-per-seed sweep")
    parser.add_argument("lockstep", type=Path, help="export of the --lockstep sweep")
    parser.add_argument(
        "--out", type=Path, help="write the comparison as CSV, after a provenance line"
    )
    args = parser.parse_args()
    single, lockstep = _load(args.single), _load(args.lockstep)
    seeds = single.index.intersection(lockstep.index)
    if len(seeds) < 2:
        raise SystemExit(f"{len(seeds)} seed index(es) in both exports: need at least 2")
    single, lockstep = single.loc[seeds], lockstep.loc[seeds]
    per_seed = pd.concat(
        {"single": single[list(FIGURES)], "lockstep": lockstep[list(FIGURES)]}, axis=1
    )
    print(f"{len(seeds)} seeds in both: per seed index\n{per_seed.to_string()}\n")
    found = {label: compare_samples(single[f], lockstep[f]) for f, label in FIGURES.items()}
    table = pd.DataFrame(
        [
            {
                "figure": label,
                "single_median": c.median_a,
                "lockstep_median": c.median_b,
                "single_reached": c.reached_a,
                "lockstep_reached": c.reached_b,
                "mean_diff": c.mean_diff,
                "mean_diff_lo": c.mean_diff_lo,
                "mean_diff_hi": c.mean_diff_hi,
                "mann_whitney_p": c.mann_whitney_p,
            }
            for label, c in found.items()
        ]
    )
    with pd.option_context("display.width", 200, "display.max_columns", 20):
        print(table.to_string(index=False, float_format=lambda x: f"{x:.4g}"))
    for label, c in found.items():
        print(f"{label}: {'DIFFERENT' if c.differ else 'indistinguishable'}")
    if args.out:
        write_benchmark_csv(args.out, table, "benchmarks/lockstep_agreement.py")


if __name__ == "__main__":
    main()
