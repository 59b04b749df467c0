"""The learning-results table: every agent on every env, several seeds, per-env budgets.

Run: python benchmarks/replication.py --out runs/replication [--seeds 3] [--workers 2]
     [--scale 1.0] [--envs ...] [--agents ...]

Each job is `agents.train` with the shipped per-env config and the budget below (times
``--scale``), one torch thread, ``--workers`` processes at once. Finished runs are skipped and
interrupted ones resumed, so the command can be rerun until the grid is complete. At the end it
writes ``<out>/summary.csv``: per env, agent and seed the budget, the final sampled and greedy
evaluation returns, the best training-batch mean return (over windows of 20 updates) and the
env steps at which that mean first reached 0.9, and
``<out>/curves.png``, every run's learning curve.
"""

from __future__ import annotations

import argparse
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import pandas as pd

#: Env steps per run, chosen so the full grid (6 envs x 5 agents x 3 seeds, 9M steps) takes about
#: two hours on 2 cores at the shipped configs' 1-2 episodes per update (1,000-2,000 steps/s per
#: core, benchmarks/train.py), beside other work.
BUDGETS = {"heavenhell-3": 100_000, "heavenhell-4": 100_000, "shopping-5": 100_000,
           "shopping-6": 100_000, "car-flag": 100_000, "cleaner": 100_000}
#: The training return (mean over 20 updates) whose first crossing the summary reports.
REACHED = 0.9
AGENTS = ("sym-ac", "asym-ac", "state-ac", "asym-ac-ais", "sym-ac-ais")


def run_one(job: tuple[str, str, int, int, str, float]) -> str:
    env, agent, seed, steps, out, entropy_frac = job
    import agents
    from agents.config import resolve

    overrides = {"steps": steps, "seed": seed, "threads": 1, "eval_every": max(steps // 20, 1)}
    if entropy_frac > 0:
        # The shipped schedules decay over 1-2M steps; a shorter budget would never leave the
        # high-entropy phase, so the grid decays over a fixed fraction of each run's budget.
        overrides["entropy_steps"] = int(steps * entropy_frac)
    cfg = resolve(env, agent, overrides)
    agents.train(cfg, out, resume=True, progress=False)
    return out


def summarise(jobs: list[tuple[str, str, int, int, str, float]]) -> pd.DataFrame:
    rows = []
    for env, agent, seed, steps, out, _ in jobs:
        metrics = Path(out) / "metrics.parquet"
        if not (Path(out) / "DONE").exists():
            continue
        m = pd.read_parquet(metrics)
        train, evals = m[m.kind == "train"], m[m.kind == "eval"]
        smooth = train.return_mean.rolling(20, min_periods=1).mean()
        reached = train.env_steps[(smooth >= REACHED).to_numpy()]
        rows.append({"env": env, "agent": agent, "seed": seed, "budget": steps,
                     "env_steps": int(train.env_steps.max()),
                     "final_eval_sampled": evals.eval_return_sampled.iloc[-1],
                     "final_eval_greedy": evals.eval_return_greedy.iloc[-1],
                     "best_eval_sampled": evals.eval_return_sampled.max(),
                     "best_train_return": smooth.max(),
                     f"steps_to_{REACHED}": int(reached.iloc[0]) if len(reached) else None})
    return pd.DataFrame(rows)


def plot_curves(jobs: list[tuple[str, str, int, int, str, float]], path: Path) -> None:
    """Per-seed learning curves (training return, mean over 20 updates), one panel per env."""
    import seaborn as sns

    frames = []
    for env, agent, seed, _, out, _ in jobs:
        metrics = Path(out) / "metrics.parquet"
        if not metrics.exists():
            continue
        train = pd.read_parquet(metrics).query("kind == 'train'")
        frames.append(pd.DataFrame({
            "env": env, "agent": agent, "seed": seed, "env steps": train.env_steps,
            "return (mean of 20 updates)": train.return_mean.rolling(20, min_periods=1).mean(),
        }).iloc[::10])
    if not frames:
        return
    data = pd.concat(frames)
    one_agent = data.agent.nunique() == 1  # then colour the seeds apart
    grid = sns.relplot(data, x="env steps", y="return (mean of 20 updates)",
                       hue="seed" if one_agent else "agent", units="seed", estimator=None,
                       col="env", col_wrap=min(3, data.env.nunique()), palette="tab10"
                       if one_agent else None,
                       kind="line", linewidth=0.8, facet_kws={"sharey": False},
                       height=3.0, aspect=1.3)
    grid.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--scale", type=float, default=1.0, help="multiply every budget")
    parser.add_argument("--steps", type=int, help="one budget for every env (overrides --scale)")
    parser.add_argument("--entropy-frac", type=float, default=0.5,
                        help="entropy decays over this fraction of each budget (0: the config's)")
    parser.add_argument("--envs", default=",".join(BUDGETS))
    parser.add_argument("--agents", default=",".join(AGENTS))
    args = parser.parse_args()
    jobs = [(env, agent, seed, args.steps or max(int(BUDGETS[env] * args.scale), 1),
             str(args.out / env / agent / f"seed{seed}"), args.entropy_frac)
            for env in args.envs.split(",") for agent in args.agents.split(",")
            for seed in range(args.seeds)]
    with ProcessPoolExecutor(args.workers) as pool:
        for out in pool.map(run_one, jobs):
            print("done", out, flush=True)
    table = summarise(jobs)
    table.to_csv(args.out / "summary.csv", index=False)
    plot_curves(jobs, args.out / "curves.png")
    with pd.option_context("display.width", 160):
        print(table.to_string(index=False, float_format=lambda x: f"{x:.3f}"))


if __name__ == "__main__":
    main()
