"""The command line: ``gradvar train | measure | sweep | study | report``.

Errors a user can fix (unknown env, bad config, existing results, corrupt checkpoint) print one
clear line and exit with status 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import agents
import envs
from agents.config import AGENTS, Q_ESTIMATORS, ConfigError, parse_override, resolve
from agents.device import DEVICES, resolve_device
from envs.errors import GradvarError
from gradvar.choices import (
    CHECKPOINT_WORDS,
    CRITIC_SOURCES,
    FORM_CHOICES,
    UNITS,
    split_ints,
    split_list,
)

if TYPE_CHECKING:  # the sweep package is imported when a sweep command runs
    from gradvar.sweep.executors import ExecutorOptions
    from gradvar.sweep.export import Export


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train an agent on an env",
        description="Train one agent; writes config.json, metrics.parquet, "
        "checkpoints/ and DONE into --out.",
    )
    p.add_argument(
        "--env", required=True, help=f"one of {', '.join(envs.names())}, or a .pomdp path"
    )
    p.add_argument("--agent", required=True, choices=AGENTS)
    p.add_argument("--steps", type=int, help="env steps (default: the env's shipped config)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, type=Path, help="run directory")
    p.add_argument("--config", help="JSON file of TrainConfig fields")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a TrainConfig field (JSON value), repeatable",
    )
    p.add_argument(
        "--reference",
        action="store_true",
        help="run as the reference implementation's code does: its "
        "hyper-parameters (not the per-env config's; the episode cap is kept) "
        "and its quirks",
    )
    p.add_argument("--shadow-critic", action="store_true", help="also train the other critic")
    p.add_argument(
        "--stop-when-solved",
        action="store_true",
        help="end at the first evaluation that confirms a solve (docs/training.md; "
        "needs eval_every and eval_episodes >= 100)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted run in --out, or a finished one to a larger --steps",
    )
    p.add_argument("--force", action="store_true", help="overwrite an existing run in --out")
    p.add_argument("--threads", type=int, help="torch threads")
    p.add_argument(
        "--device", choices=DEVICES, help="where the networks and updates run (default cpu)"
    )
    p.add_argument("--tensorboard", action="store_true", help="also log to <out>/tb")
    p.add_argument(
        "--log-gradients",
        action="store_true",
        help="log the HOPG and SHPG estimates of every update into "
        "<out>/gradients.parquet (implies --shadow-critic)",
    )
    p.add_argument(
        "--log-gradients-every",
        type=int,
        metavar="K",
        help="with --log-gradients: every K updates also the cosines to a "
        "Monte-Carlo reference gradient (log_gradients_ref_every)",
    )


def _train(args: argparse.Namespace) -> int:
    overrides = dict(parse_override(s) for s in args.set)
    for key, value in (
        ("steps", args.steps),
        ("seed", args.seed),
        ("threads", args.threads),
        ("device", args.device),
    ):
        if value is not None:
            overrides[key] = value
    if args.shadow_critic:
        overrides["shadow_critic"] = True
    if args.tensorboard:
        overrides["tensorboard"] = True
    if args.stop_when_solved:
        overrides["stop_when_solved"] = True
    if args.log_gradients:
        overrides["log_gradients"] = True
        overrides["shadow_critic"] = True
    if args.log_gradients_every is not None:
        overrides["log_gradients_ref_every"] = args.log_gradients_every
    cfg = resolve(args.env, args.agent, overrides, args.config, reference=args.reference)
    if args.log_gradients_every is not None and not cfg.log_gradients:
        raise ConfigError("--log-gradients-every needs --log-gradients")
    from gradvar.measure.training_log import training_hooks

    out = agents.train(
        cfg, args.out, resume=args.resume, force=args.force, hooks=training_hooks(cfg)
    )
    print(f"run written to {out}")
    return 0


def _ints(text: str) -> tuple[int, ...]:
    try:
        return split_ints(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _add_measure(sub: argparse._SubParsersAction) -> None:
    from gradvar.measure.estimators import ESTIMATORS

    p = sub.add_parser(
        "measure",
        help="measure HOPG vs SHPG gradient estimates",
        description="Measure every estimator's minibatch gradients on frozen "
        "checkpoints; without --run/--checkpoint, first train a "
        "short asym-ac policy on --env with the shipped config.",
    )
    p.add_argument(
        "--env",
        help=f"one of {', '.join(envs.names())}, or a .pomdp path "
        "(needed without --run/--checkpoint)",
    )
    p.add_argument("--run", type=Path, help="a run directory of `gradvar train`")
    p.add_argument("--checkpoint", type=Path, help="one checkpoint file")
    p.add_argument(
        "--checkpoints",
        default="final",
        help=f"with --run: {', '.join(CHECKPOINT_WORDS)} or env steps, comma-separated",
    )
    p.add_argument("--out", type=Path, help="results directory (default results/measure-<env>)")
    p.add_argument("--batch-sizes", type=_ints, help="minibatch sizes, e.g. 1,2,4,8,16")
    p.add_argument("--draws", type=int, help="minibatch draws at the largest size")
    _add_measure_reference(p)
    p.add_argument("--unit", choices=UNITS, help="minibatch unit")
    p.add_argument("--estimators", type=split_list, help=f"subset of {', '.join(ESTIMATORS)}")
    _add_measure_critics(p)
    _add_measure_oracle(p)
    p.add_argument("--train-steps", type=int, help="budget of the default training run")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--threads",
        type=int,
        default=min(os.cpu_count() or 1, 4),
        help="torch threads (default: the machine's cores, at most 4; recorded in config.json)",
    )
    p.add_argument(
        "--device",
        choices=DEVICES,
        help="where the agent, critic fits, oracle rollouts and gradients run, and the "
        "default training run (default cpu)",
    )
    p.add_argument("--force", action="store_true", help="overwrite finished results in --out")


def _add_measure_reference(p: argparse.ArgumentParser) -> None:
    """measure's flags of the reference gradient g_ref."""
    p.add_argument("--ref-episodes", type=int, help="episodes of the reference bank")
    p.add_argument(
        "--ref-estimator",
        help="unbiased estimator for g_ref (default mc-baseline; mc, hopg-oracle, ...)",
    )
    p.add_argument(
        "--ref-target",
        type=float,
        help="stream the reference until its split-half cosine reaches this (default 0.99, "
        "within --ref-max-episodes and --ref-max-seconds)",
    )
    p.add_argument(
        "--fixed-reference",
        action="store_true",
        help="a reference of exactly --ref-episodes episodes instead of the streamed one",
    )
    p.add_argument("--ref-max-episodes", type=int, help="streaming reference: episode budget")
    p.add_argument(
        "--ref-max-seconds",
        type=float,
        help="streaming reference: time budget in seconds (default 1800)",
    )


def _add_measure_critics(p: argparse.ArgumentParser) -> None:
    """measure's flags of psi and the learned critics."""
    p.add_argument(
        "--form",
        choices=FORM_CHOICES,
        help="psi: Q (paper), advantage (A2C) or both (default, each reported)",
    )
    p.add_argument(
        "--q-estimator",
        choices=(*Q_ESTIMATORS, "run"),
        help="Q estimator of the learned critics' weights (default td0, the "
        "one-step target r + gamma V; run: the run's own)",
    )
    p.add_argument(
        "--critics",
        choices=CRITIC_SOURCES,
        help="fresh critics with equal budgets (default) or the run's own",
    )
    p.add_argument("--fit-updates", type=int, help="gradient steps of each fitted critic")
    p.add_argument("--refits", type=int, help="independent fits of the learned critics (default 3)")


def _add_measure_oracle(p: argparse.ArgumentParser) -> None:
    """measure's flags of the exact critics' Monte-Carlo oracle."""
    p.add_argument("--oracle-rollouts", type=int, help="MC rollouts per oracle value")
    p.add_argument(
        "--oracle-horizon",
        metavar="N|auto|none",
        help="stop every oracle rollout after N steps (the bound on the bias this adds is "
        "reported); auto (default): where gamma^N <= 0.01, if shorter than the episodes; none",
    )
    p.add_argument(
        "--no-noise-correction",
        dest="noise_correction",
        action="store_false",
        default=None,
        help="keep the oracle's Monte-Carlo noise in the exact-critic numbers (allows 1 rollout)",
    )


def _measure_config(args: argparse.Namespace, env: str):
    """The measurement config of ``env``'s defaults with the flags given; returns it, the
    changes the flags made (a default they set is not overridden later) and the env's default
    training steps (for the policy trained when only --env is given)."""
    from dataclasses import replace

    from gradvar.measure import defaults_for
    from gradvar.measure.plan import parse_horizon

    mc, train_steps = defaults_for(env)
    changes = {
        k: v
        for k, v in (
            ("batch_sizes", args.batch_sizes),
            ("draws", args.draws),
            ("ref_episodes", args.ref_episodes),
            ("ref_estimator", args.ref_estimator),
            ("ref_target", args.ref_target),
            ("ref_max_episodes", args.ref_max_episodes),
            ("ref_max_seconds", args.ref_max_seconds),
            ("unit", args.unit),
            ("estimators", args.estimators),
            ("form", args.form),
            ("q_estimator", args.q_estimator),
            ("critics", args.critics),
            ("oracle_rollouts", args.oracle_rollouts),
            ("noise_correction", args.noise_correction),
            ("refits", args.refits),
            ("seed", args.seed),
            ("device", args.device),
        )
        if v is not None
    }
    if args.fixed_reference:
        if args.ref_target is not None:
            raise ConfigError("give --ref-target or --fixed-reference, not both")
        changes["ref_target"] = None
    if changes.get("q_estimator") == "run":
        changes["q_estimator"] = None  # MeasureConfig's "the run's own"
    if args.oracle_horizon is not None:
        changes["oracle_horizon"] = parse_horizon(args.oracle_horizon)
    mc = replace(mc, **changes)
    if args.fit_updates is not None:
        mc = replace(mc, fit=replace(mc.fit, updates=args.fit_updates))
    return mc.validate(), changes, train_steps


def _train_to_measure(args: argparse.Namespace, env: str, device: str, out: Path, steps: int):
    """Train (or take up, from an earlier call) the asym-ac policy that ``gradvar measure
    --env`` measures, into ``out/train``; returns its run directory."""
    cfg = resolve(
        env,
        "asym-ac",
        {"steps": steps, "seed": args.seed, "shadow_critic": True, "device": device},
    )
    run_dir = out / "train"
    print(f"training asym-ac on {env} for {cfg.steps} env steps into {run_dir} ...")
    try:
        agents.train(cfg, run_dir, resume=True)
    except agents.RunExistsError as err:  # trained here before, with other settings
        if not args.force:
            raise agents.RunExistsError(f"{err}. Pass --force to train it afresh") from err
        agents.train(cfg, run_dir, force=True)
    return run_dir


def _measure(args: argparse.Namespace) -> int:
    import torch

    from gradvar.measure import check_out, checkpoint_paths, measure
    from gradvar.measure.plan import EpisodeWork, episode_work, long_episode_defaults
    from gradvar.report.table import print_table

    torch.set_num_threads(args.threads)
    if args.checkpoint is not None:
        paths = [args.checkpoint]
        env = agents.load_file(args.checkpoint).config.env
    elif args.run is not None:
        paths = checkpoint_paths(args.run, args.checkpoints)
        env = agents.load_file(paths[0]).config.env
    else:
        if args.env is None:
            raise ConfigError(
                "give --env (to train a short asym-ac policy first), --run or --checkpoint"
            )
        env = args.env
    out = args.out or Path("results") / f"measure-{Path(env).stem}"
    check_out(out, args.force)
    mc, changes, train_steps = _measure_config(args, env)
    resolve_device(mc.device)  # before any training or measuring
    # the thread count can change float rounding, so it is part of what a result depends on
    extra = {"threads": args.threads}
    if args.checkpoint is None and args.run is None:
        run_dir = _train_to_measure(args, env, mc.device, out, args.train_steps or train_steps)
        paths = checkpoint_paths(run_dir, args.checkpoints)
        extra["trained_here"] = str(run_dir)
    works = [episode_work(agents.load_file(p), mc) for p in paths]
    mc, note = long_episode_defaults(mc, functools.reduce(EpisodeWork.most, works), changes)
    if note:
        print(note)
    mc.validate()
    print(f"measuring {len(paths)} checkpoint(s) of {env} ...", flush=True)

    def log(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    results = measure(paths, mc, out, force=args.force, extra_config=extra, log=log)
    print_table(results)
    print(f"results written to {out}")
    return 0


_SWEEP_HELP = """\
Run a grid of envs x agents x seeds of `gradvar train` jobs (each optionally measured) into one
folder, on this machine (local), a Ray cluster (ray) or SLURM (slurm, through submitit).

  gradvar sweep run SPEC.toml [flags]       flags override the spec's fields
  gradvar sweep run --envs a,b --agents x,y --seeds N --steps S --out DIR
  gradvar sweep status SPEC.toml|DIR        done / running / failed / pending, per job
  gradvar sweep export SPEC.toml|DIR --to OUT   finished runs' binned curves, solves,
                                            provenance and measurements, small enough to commit
  gradvar sweep export EXPORT --to OUT      merge one export folder into another

`gradvar sweep SPEC.toml ...` and `gradvar sweep --envs ...` are short for `gradvar sweep run`.
A rerun skips finished jobs, resumes interrupted ones from their checkpoints and retries failed
ones; jobs another process is running are left to it.
"""


def _sweep_shorthand(argv: list[str]) -> list[str]:
    """`gradvar sweep SPEC ...` and `gradvar sweep --envs ...` mean `gradvar sweep run ...`."""
    if (
        len(argv) >= 2
        and argv[0] == "sweep"
        and argv[1]
        not in (
            "run",
            "status",
            "export",
            "-h",
            "--help",
        )
    ):
        return ["sweep", "run", *argv[1:]]
    return argv


def _add_sweep(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep",
        help="run a grid of training (and measurement) jobs",
        description=_SWEEP_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    actions = p.add_subparsers(dest="sweep_command", required=True, metavar="{run,status,export}")
    _add_sweep_run(actions)
    _add_sweep_status(actions)
    _add_sweep_export(actions)


def _add_sweep_run(actions: argparse._SubParsersAction) -> None:
    r = actions.add_parser(
        "run",
        help="run or continue a sweep (the default action)",
        description=_SWEEP_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    r.add_argument("spec", nargs="?", type=Path, help="a sweep TOML file (README: Sweeps)")
    _add_sweep_what(r.add_argument_group("what to run (each overrides the sweep spec's field)"))
    _add_sweep_where(
        r.add_argument_group("where to run it (each overrides the sweep spec's [executor] table)")
    )
    r.add_argument(
        "--force",
        action="store_true",
        help="use --out although its manifest holds another sweep spec",
    )


def _add_sweep_what(what: argparse._ArgumentGroup) -> None:
    """sweep run's flags that change what the sweep runs."""
    what.add_argument(
        "--envs", type=split_list, help=f"comma-separated: {', '.join(envs.names())}, .pomdp paths"
    )
    what.add_argument("--agents", type=split_list, help=f"comma-separated: {', '.join(AGENTS)}")
    what.add_argument("--seeds", type=int, help="seeds per env and agent (default 1)")
    what.add_argument(
        "--seed-indices",
        type=_ints,
        metavar="I,J",
        help="run only these seed indices of the grid (0-based; the others stay pending in "
        "the folder): one grid shared between machines, each exporting what it ran",
    )
    what.add_argument("--steps", type=int, help="env steps per run (default: each env's config)")
    what.add_argument("--root-seed", type=int, help="every job's seeds derive from it (default 0)")
    what.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a TrainConfig field for every job (JSON value), repeatable",
    )
    what.add_argument("--config", help="JSON file of TrainConfig fields for every job")
    what.add_argument(
        "--reference",
        action="store_true",
        default=None,
        help="the reference implementation's quirks, as gradvar train --reference",
    )
    what.add_argument(
        "--measure",
        metavar="CHECKPOINTS",
        help="measure every job's checkpoints: start, early, mid, final or env "
        "steps, comma-separated",
    )
    what.add_argument(
        "--measure-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a MeasureConfig setting (JSON value), e.g. draws=8, "
        "batch_sizes=[1,2], fit.updates=20; repeatable",
    )
    what.add_argument("--out", type=Path, help="the sweep folder (default: the spec's out)")
    what.add_argument(
        "--export-to",
        type=Path,
        metavar="DIR",
        help="after each job that finishes, export the sweep's finished runs into DIR "
        "(as gradvar sweep export): a machine that goes away keeps its finished work there",
    )


def _add_sweep_where(where: argparse._ArgumentGroup) -> None:
    """sweep run's flags that choose where and how its jobs run."""
    from gradvar.sweep.executors import EXECUTORS, SUBMITIT_CLUSTERS

    where.add_argument("--executor", choices=EXECUTORS, help="default local")
    where.add_argument(
        "--workers",
        type=int,
        help="local: processes (default: the cores); ray: CPUs of a Ray instance started here",
    )
    where.add_argument("--address", help="ray: join this cluster (auto, host:port)")
    where.add_argument("--partition", help="slurm: partition")
    where.add_argument(
        "--time",
        type=int,
        metavar="MINUTES",
        help="slurm: time limit per job (default 1440; requeued past it)",
    )
    where.add_argument("--array-parallelism", type=int, help="slurm: array tasks at once")
    where.add_argument("--cpus-per-task", type=int, help="ray, slurm: CPUs per job (default 1)")
    where.add_argument("--mem-gb", type=float, help="slurm: memory per job")
    where.add_argument(
        "--submitit-cluster",
        choices=SUBMITIT_CLUSTERS,
        help="slurm: submitit's cluster (local: run the array as local processes, for testing)",
    )
    where.add_argument(
        "--wait",
        action="store_true",
        default=None,
        help="slurm: wait until every job has ended (local and ray always wait)",
    )
    where.add_argument(
        "--device",
        choices=DEVICES,
        help="where every job trains and measures (ray, slurm: one GPU per job with cuda; "
        "default: the jobs' configs, cpu)",
    )
    where.add_argument(
        "--lockstep",
        type=int,
        metavar="K",
        help="local: train up to K jobs that differ only in their seed in one process, as one "
        "seed-stacked agent (default 1: one process per job)",
    )


def _add_sweep_status(actions: argparse._SubParsersAction) -> None:
    s = actions.add_parser(
        "status",
        help="print the state of every job of a sweep",
        description="Print done / running / failed / pending per job, with "
        "each failed job's error; exit 0 when all are done.",
    )
    s.add_argument("target", type=Path, help="the sweep folder, or its TOML spec")
    s.add_argument(
        "--watch",
        type=float,
        metavar="SECONDS",
        help="show a progress bar, refreshed every SECONDS, until no job is left "
        "pending or running",
    )


def _add_sweep_export(actions: argparse._SubParsersAction) -> None:
    e = actions.add_parser(
        "export",
        help="write finished runs' binned curves, solves and provenance to a folder",
        description="Write the finished runs of a sweep as small files to keep "
        "(curves.parquet, solves.csv, runs.csv, measure/<job>/<checkpoint>/), replacing those "
        "jobs' rows in --to and keeping the rest. Given an export folder instead, merge it "
        "into --to the same way.",
    )
    e.add_argument(
        "target",
        type=Path,
        help="the sweep folder, or its TOML spec, or an export folder to merge into --to",
    )
    e.add_argument("--to", required=True, type=Path, help="destination folder")
    e.add_argument(
        "--bin-steps",
        type=int,
        default=None,
        help="env steps per curve bin (default 10000; a sweep folder only)",
    )


def _sweep(args: argparse.Namespace) -> int:
    if args.sweep_command == "export":
        return _sweep_export(args)
    return _sweep_status(args) if args.sweep_command == "status" else _sweep_run(args)


def _sweep_export(args: argparse.Namespace) -> int:
    from gradvar import sweep
    from gradvar.sweep.export import BIN_STEPS, export, is_export, merge

    if is_export(args.target):
        if args.bin_steps is not None:
            raise sweep.SweepError(
                f"--bin-steps applies to a sweep folder; {args.target} is an export, "
                "whose curves are binned already"
            )
        print(_export_lines(merge(args.target, args.to), merged=args.target))
        return 0
    bin_steps = BIN_STEPS if args.bin_steps is None else args.bin_steps
    if bin_steps < 1:
        raise sweep.SweepError(f"--bin-steps must be >= 1, got {bin_steps}")
    print(_export_lines(export(sweep.resolve_sweep_dir(args.target), args.to, bin_steps)))
    return 0


def _export_lines(done: Export, merged: Path | None = None) -> str:
    """What an export (or, from ``merged``, a merge) wrote: a line, and one for each thing left
    out or removed."""
    head = (
        f"exported {done.runs} finished run(s) and {done.measurements} measurement(s) to"
        if merged is None
        else f"merged {done.runs} run(s) and {done.measurements} measurement(s) of the export "
        f"{merged} into"
    )
    lines = [f"{head} {done.out} ({done.kept} other run(s) kept)"]
    if done.stale:
        lines.append(
            f"removed {done.stale} measurement(s) of earlier runs of the same jobs "
            "(checkpoints that the new runs replace)"
        )
    if done.short:
        lines.append(
            f"not exported: {len(done.short)} run(s) finished at another budget than their "
            f"job's, to be resumed by the sweep: {', '.join(done.short)}"
        )
    return "\n".join(lines)


def _sweep_changes(args: argparse.Namespace) -> dict:
    """The sweep file's settings that ``gradvar sweep run``'s flags change."""
    flags = {
        "envs": args.envs and list(args.envs),
        "agents": args.agents and list(args.agents),
        "seeds": args.seeds,
        "steps": args.steps,
        "root_seed": args.root_seed,
        "config": args.config,
        "reference": args.reference,
    }
    changes = {k: v for k, v in flags.items() if v is not None}
    if args.set:
        changes["overrides"] = dict(parse_override(s) for s in args.set)
    measure: dict = {}
    if args.measure:
        measure["checkpoints"] = args.measure
    for text in args.measure_set:
        key, value = parse_override(text)
        if key.startswith("fit."):
            measure.setdefault("fit", {})[key[len("fit.") :]] = value
        else:
            measure[key] = value
    if measure:
        changes["measure"] = measure
    return changes


def _executor_options(args: argparse.Namespace, executor: dict) -> ExecutorOptions:
    """The sweep file's executor settings with ``gradvar sweep run``'s flags over them."""
    from gradvar.sweep.executors import ExecutorOptions

    where = {
        "kind": args.executor,
        "workers": args.workers,
        "address": args.address,
        "partition": args.partition,
        "time": args.time,
        "array_parallelism": args.array_parallelism,
        "cpus_per_task": args.cpus_per_task,
        "mem_gb": args.mem_gb,
        "cluster": args.submitit_cluster,
        "wait": args.wait,
        "device": args.device,
        "lockstep": args.lockstep,
    }
    return ExecutorOptions.from_dict(
        {**executor, **{k: v for k, v in where.items() if v is not None}}
    )


def _sweep_run(args: argparse.Namespace) -> int:
    from tqdm.auto import tqdm

    from gradvar import sweep
    from gradvar.sweep.export import export

    spec, out, executor = sweep.load_spec(args.spec, _sweep_changes(args))
    out = args.out or out
    if out is None:
        raise sweep.SweepError('give the sweep folder: --out DIR, or out = "DIR" in the sweep file')
    options = _executor_options(args, executor)
    if options.kind == "local" and options.device is not None:
        resolve_device(options.device)  # the jobs run here: fail once, not once per job
    if args.export_to is not None and (args.export_to / sweep.MANIFEST).exists():
        raise sweep.SweepError(
            f"--export-to {args.export_to} is a sweep folder; give an export folder"
        )
    jobs = sweep.prepare(spec, out, force=args.force)
    if args.seed_indices is not None:
        jobs = sweep.select_seed_indices(jobs, args.seed_indices, spec.seeds)
    print(f"sweep of {len(jobs)} job(s) in {out} ({options.kind} executor)", flush=True)
    bar = tqdm(total=len(jobs), unit="job", desc="sweep", disable=not sys.stderr.isatty())

    def report(job: sweep.Job, outcome: dict) -> None:
        bar.update(1)
        if outcome["outcome"] == "skipped":
            return
        line = f"{outcome['outcome']:7s} {job.id}  {job.label}"
        if outcome["outcome"] in ("done", "failed") and outcome["seconds"]:
            line += f"  ({outcome['seconds']:.0f} s)"
        if outcome["outcome"] == "busy":
            line += "  (running in another process: left to it)"
        if outcome["error"]:
            line += f": {outcome['error']}"
        bar.write(line)
        if outcome["outcome"] == "done" and args.export_to is not None:
            bar.write(_export_lines(export(out, args.export_to)))

    sweep.run_jobs(out, jobs, options, report)
    bar.close()
    if args.export_to is not None and any(
        (sweep.job_dir(out, j.id) / "DONE").exists() for j in jobs
    ):
        print(_export_lines(export(out, args.export_to)))  # the jobs done before this run too
    statuses = sweep.sweep_status(out)
    print(sweep.format_status(out, statuses))
    if options.kind == "slurm" and not options.wait:
        print(f"follow it with: gradvar sweep status {out} --watch 60")
        return 0
    ran = {job.id for job in jobs}
    return 0 if all(s.state == "done" for s in statuses if s.job.id in ran) else 1


def _sweep_status(args: argparse.Namespace) -> int:
    import time

    from tqdm.auto import tqdm

    from gradvar import sweep

    out = sweep.resolve_sweep_dir(args.target)
    statuses = sweep.sweep_status(out)
    if args.watch:
        bar = tqdm(
            total=sum(s.job.budget for s in statuses),
            unit="step",
            desc="env steps",
            initial=sum(s.env_steps for s in statuses),
        )
        while True:
            bar.update(sum(s.env_steps for s in statuses) - bar.n)
            bar.set_postfix(sweep.counts(statuses))
            if not any(s.state in ("pending", "running") for s in statuses):
                break
            time.sleep(args.watch)
            statuses = sweep.sweep_status(out)
        bar.close()
    print(sweep.format_status(out, statuses))
    return 0 if all(s.state == "done" for s in statuses) else 1


def _add_params(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "-p",
        "--parameter",
        nargs=2,
        action="append",
        default=[],
        metavar=("NAME", "VALUE"),
        dest="params",
        help="a study parameter (see `gradvar study list`), repeatable",
    )
    p.add_argument(
        "--timeout", type=int, default=600, help="seconds each notebook cell may run (default 600)"
    )


def _add_study(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "study",
        help="list or run the study notebooks",
        description="Run a study notebook (studies/*.ipynb) through papermill on "
        "a results folder, or list the studies and their parameters.",
    )
    actions = p.add_subparsers(dest="action", required=True)
    actions.add_parser("list", help="the studies and their parameters")
    run = actions.add_parser(
        "run",
        help="execute one study on a results folder",
        description="Execute a study; writes <out>/<name>.ipynb and its "
        "tables (CSV) into <out>/tables.",
    )
    run.add_argument("name", help="the study (see `gradvar study list`)")
    run.add_argument(
        "--results", required=True, type=Path, help="results folder: runs, measurements or a sweep"
    )
    run.add_argument("--out", type=Path, help="output folder (default <results>/studies/<name>)")
    run.add_argument("--force", action="store_true", help="replace an executed study in --out")
    _add_params(run)


def _study(args: argparse.Namespace) -> int:
    from gradvar.report import studies

    if args.action == "list":
        for study in studies.list_studies():
            print(f"{study.name}: {study.title}")
            for param in study.user_parameters.values():
                print(f"    {param.name} = {param.default!r}".ljust(32) + f"  {param.help}")
        return 0
    study = studies.get_study(args.name)
    params = studies.check_parameters(study, dict(args.params))
    path = studies.run_study(
        args.name, args.results, params, out=args.out, force=args.force, timeout=args.timeout
    )
    print(f"study written to {path} (tables in {path.parent / 'tables'})")
    return 0


def _add_report(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "report",
        help="one self-contained HTML report of executed studies",
        description="Turn the executed studies of a results folder (running "
        "them first where needed) into one HTML file that opens "
        "from disk: figures inline, code hidden, verdict first.",
    )
    p.add_argument("results", type=Path, help="results folder: runs, measurements or a sweep")
    p.add_argument(
        "-o",
        "--out",
        type=Path,
        default=Path("report.html"),
        help="the HTML file (default report.html)",
    )
    p.add_argument(
        "--study",
        action="append",
        default=[],
        dest="studies",
        metavar="NAME",
        help="include only this study, repeatable (default: every study the results can feed)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="replace an existing report, and rerun studies executed with other parameters",
    )
    p.add_argument("--rerun", action="store_true", help="execute every study afresh")
    p.add_argument(
        "--tables",
        action="store_true",
        help="print the verdict and across-seeds tables as Markdown instead (no HTML, no studies)",
    )
    _add_params(p)


def _report(args: argparse.Namespace) -> int:
    from gradvar.report import build_report

    if args.tables:
        from gradvar.report.table import result_tables

        print(result_tables(args.results), end="")
        return 0
    out = build_report(
        args.results,
        args.out,
        args.studies,
        dict(args.params),
        force=args.force,
        rerun=args.rerun,
        timeout=args.timeout,
    )
    print(f"report written to {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gradvar", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    _add_train(sub)
    _add_measure(sub)
    _add_sweep(sub)
    _add_study(sub)
    _add_report(sub)
    return parser


_COMMANDS = {
    "train": _train,
    "measure": _measure,
    "sweep": _sweep,
    "study": _study,
    "report": _report,
}
#: What a user can fix: every such error of gradvar, agents and envs derives from GradvarError;
#: a path the user named that does not exist raises the built-in FileNotFoundError.
_USER_ERRORS = (GradvarError, FileNotFoundError)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(_sweep_shorthand(sys.argv[1:] if argv is None else argv))
    try:
        return _COMMANDS[args.command](args)
    except _USER_ERRORS as err:
        print(f"gradvar {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
