"""The learning-results tables from a finished `gradvar sweep`: per run, final and best returns.

Run: python benchmarks/replication.py SWEEP_DIR [--reached 0.9]

The runs come from `gradvar sweep` (sweeps/replication.toml: every agent on every env;
sweeps/heavenhell3.toml: the Heaven-Hell-3 check), which does the running, resuming and
seeding; this script only reads the sweep's metrics dataset (`gradvar.sweep.load_dataset`) and
writes, into SWEEP_DIR:

- ``summary.csv``: per env, agent and seed index the budget, the final sampled and greedy
  evaluation returns, the best sampled evaluation, the best training return (mean over full
  windows of 20 updates) and the env steps at which that mean first reached ``--reached``;
- ``curves.png``: every run's learning curve (training return, mean of 20 updates).

It prints the summary and, per env and agent, the number of seeds that reached the threshold.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from gradvar.sweep import load_dataset, manifest_jobs

WINDOW = 20


def summarise(sweep_dir: Path, reached: float) -> pd.DataFrame:
    """One row per finished job of the sweep."""
    jobs = {job.seed: job for job in manifest_jobs(sweep_dir)}
    metrics = load_dataset(sweep_dir, "metrics")
    rows = []
    for (env, agent, seed), m in metrics.groupby(["env", "agent", "seed"], sort=False):
        job = jobs[int(seed)]
        train = m[m.kind == "train"].sort_values("update")
        evals = m[m.kind == "eval"].sort_values("env_steps")
        # full windows only: one lucky episode in the first update is not "reached 0.9"
        smooth = train.return_mean.rolling(WINDOW, min_periods=WINDOW).mean()
        hit = train.env_steps[(smooth >= reached).to_numpy()]
        rows.append(
            {
                "env": env,
                "agent": agent,
                "seed_index": job.seed_index,
                "seed": int(seed),
                "budget": job.budget,
                "env_steps": int(train.env_steps.max()),
                "final_eval_sampled": evals.eval_return_sampled.iloc[-1],
                "final_eval_greedy": evals.eval_return_greedy.iloc[-1],
                "best_eval_sampled": evals.eval_return_sampled.max(),
                "best_train_return": smooth.max(),
                f"steps_to_{reached}": int(hit.iloc[0]) if len(hit) else None,
            }
        )
    table = pd.DataFrame(rows).sort_values(["env", "agent", "seed_index"], kind="stable")
    return table.astype({f"steps_to_{reached}": "Int64"})


def plot_curves(sweep_dir: Path, path: Path) -> None:
    """Per-seed learning curves (training return, mean over 20 updates), one panel per env."""
    import seaborn as sns

    metrics = load_dataset(sweep_dir, "metrics")
    train = metrics[metrics.kind == "train"].sort_values(["env", "agent", "seed", "update"])
    smooth = train.groupby(["env", "agent", "seed"]).return_mean.transform(
        lambda r: r.rolling(WINDOW, min_periods=1).mean()
    )
    data = pd.DataFrame(
        {
            "env": train.env,
            "agent": train.agent,
            "seed": train.seed.astype(str),
            "env steps": train.env_steps,
            f"return (mean of {WINDOW} updates)": smooth,
        }
    ).iloc[::10]
    one_agent = data.agent.nunique() == 1  # then colour the seeds apart
    grid = sns.relplot(
        data,
        x="env steps",
        y=f"return (mean of {WINDOW} updates)",
        hue="seed" if one_agent else "agent",
        units="seed",
        estimator=None,
        col="env",
        col_wrap=min(3, data.env.nunique()),
        palette="tab10" if one_agent else None,
        kind="line",
        linewidth=0.8,
        facet_kws={"sharey": False},
        height=3.0,
        aspect=1.3,
    )
    grid.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sweep_dir", type=Path, help="a folder written by `gradvar sweep`")
    parser.add_argument(
        "--reached",
        type=float,
        default=0.9,
        help="training-return threshold whose first crossing is reported",
    )
    args = parser.parse_args()
    table = summarise(args.sweep_dir, args.reached)
    if table.empty:
        raise SystemExit(f"{args.sweep_dir}: no finished runs in the sweep's dataset yet")
    table.to_csv(args.sweep_dir / "summary.csv", index=False)
    plot_curves(args.sweep_dir, args.sweep_dir / "curves.png")
    with pd.option_context("display.width", 160):
        print(table.to_string(index=False, float_format=lambda x: f"{x:.3f}"))
        hits = table.groupby(["env", "agent"])[f"steps_to_{args.reached}"].agg(
            reached="count", seeds="size"
        )
        print(f"\nseeds whose training return reached {args.reached}:")
        print(hits.to_string())


if __name__ == "__main__":
    main()
