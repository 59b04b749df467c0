"""The command line: ``gradvar train | measure``.

Errors a user can fix (unknown env, bad config, existing results, corrupt checkpoint) print one
clear line and exit with status 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import agents
import envs
from agents.config import AGENTS, ConfigError, parse_override, resolve
from gradvar.measure import MeasureError


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train an agent on an env",
                       description="Train one agent; writes config.json, metrics.parquet, "
                                   "checkpoints/ and DONE into --out.")
    p.add_argument("--env", required=True, help=f"one of {', '.join(envs.names())}, or a .pomdp path")
    p.add_argument("--agent", required=True, choices=AGENTS)
    p.add_argument("--steps", type=int, help="env steps (default: the env's shipped config)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, type=Path, help="run directory")
    p.add_argument("--config", help="JSON file of TrainConfig fields")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a TrainConfig field (JSON value), repeatable")
    p.add_argument("--reference", action="store_true",
                   help="reproduce the reference implementation's quirks exactly")
    p.add_argument("--shadow-critic", action="store_true", help="also train the other critic")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")
    p.add_argument("--force", action="store_true", help="overwrite an existing run in --out")
    p.add_argument("--threads", type=int, help="torch threads")
    p.add_argument("--tensorboard", action="store_true", help="also log to <out>/tb")
    p.add_argument("--log-gradients", action="store_true",
                   help="log the HOPG and SHPG estimates of every update into "
                        "<out>/gradients.parquet (implies --shadow-critic)")
    p.add_argument("--log-gradients-every", type=int, metavar="K",
                   help="with --log-gradients: every K updates also the cosines to a "
                        "Monte-Carlo reference gradient (log_gradients_ref_every)")


def _train(args: argparse.Namespace) -> int:
    overrides = dict(parse_override(s) for s in args.set)
    for key, value in (("steps", args.steps), ("seed", args.seed), ("threads", args.threads)):
        if value is not None:
            overrides[key] = value
    if args.shadow_critic:
        overrides["shadow_critic"] = True
    if args.tensorboard:
        overrides["tensorboard"] = True
    if args.log_gradients:
        overrides["log_gradients"] = True
        overrides["shadow_critic"] = True
    if args.log_gradients_every is not None:
        overrides["log_gradients_ref_every"] = args.log_gradients_every
    cfg = resolve(args.env, args.agent, overrides, args.config)
    if args.reference:
        cfg = cfg.reference_quirks()
    if args.log_gradients_every is not None and not cfg.log_gradients:
        raise ConfigError("--log-gradients-every needs --log-gradients")
    hooks = ()
    if cfg.log_gradients:  # the flag, or log_gradients=true from --set / --config
        from gradvar.training_log import GradientLogger

        hooks = (GradientLogger(cfg),)
    out = agents.train(cfg, args.out, resume=args.resume, force=args.force, hooks=hooks)
    print(f"run written to {out}")
    return 0


def _ints(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}")


def _names(text: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in text.split(",") if x.strip())


def _add_measure(sub: argparse._SubParsersAction) -> None:
    from gradvar.estimators import ESTIMATORS

    p = sub.add_parser("measure", help="measure HOPG vs SHPG gradient estimates",
                       description="Measure every estimator's minibatch gradients on frozen "
                                   "checkpoints; without --run/--checkpoint, first train a "
                                   "short asym-ac policy on --env with the shipped config.")
    p.add_argument("--env", help=f"one of {', '.join(envs.names())}, or a .pomdp path "
                                 "(needed without --run/--checkpoint)")
    p.add_argument("--run", type=Path, help="a run directory of `gradvar train`")
    p.add_argument("--checkpoint", type=Path, help="one checkpoint file")
    p.add_argument("--checkpoints", default="final",
                   help="with --run: start, early, mid, final or env steps, comma-separated")
    p.add_argument("--out", type=Path, help="results directory (default results/measure-<env>)")
    p.add_argument("--batch-sizes", type=_ints, help="minibatch sizes, e.g. 1,2,4,8,16")
    p.add_argument("--draws", type=int, help="minibatch draws at the largest size")
    p.add_argument("--ref-episodes", type=int, help="episodes of the reference bank")
    p.add_argument("--ref-estimator", help="unbiased estimator for g_ref (mc, hopg-oracle, ...)")
    p.add_argument("--unit", choices=("episodes", "transitions"), help="minibatch unit")
    p.add_argument("--estimators", type=_names, help=f"subset of {', '.join(ESTIMATORS)}")
    p.add_argument("--form", choices=("q", "advantage"), help="psi: Q (paper) or advantage (A2C)")
    p.add_argument("--q-estimator", choices=("td0", "mc", "td-n", "td-lambda"),
                   help="Q estimator of the learned critics' weights (default: the run's)")
    p.add_argument("--critics", choices=("fitted", "run"),
                   help="fresh critics with equal budgets (default) or the run's own")
    p.add_argument("--fit-updates", type=int, help="gradient steps of each fitted critic")
    p.add_argument("--oracle-rollouts", type=int, help="MC rollouts per oracle value")
    p.add_argument("--train-steps", type=int, help="budget of the default training run")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--force", action="store_true", help="overwrite finished results in --out")


def _measure(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from gradvar.measure import check_out, checkpoint_paths, defaults_for, measure
    from gradvar.table import print_table

    import torch

    torch.set_num_threads(args.threads)
    if args.checkpoint is not None:
        paths = [args.checkpoint]
        env = agents.load_file(args.checkpoint).config.env
    elif args.run is not None:
        paths = checkpoint_paths(args.run, args.checkpoints)
        env = agents.load_file(paths[0]).config.env
    else:
        if args.env is None:
            raise ConfigError("give --env (to train a short asym-ac policy first), --run or "
                              "--checkpoint")
        env = args.env
    out = args.out or Path("results") / f"measure-{Path(env).stem}"
    check_out(out, args.force)
    mc, train_steps = defaults_for(env)
    changes = {k: v for k, v in (
        ("batch_sizes", args.batch_sizes), ("draws", args.draws),
        ("ref_episodes", args.ref_episodes), ("ref_estimator", args.ref_estimator),
        ("unit", args.unit), ("estimators", args.estimators), ("form", args.form),
        ("q_estimator", args.q_estimator), ("critics", args.critics),
        ("oracle_rollouts", args.oracle_rollouts), ("seed", args.seed)) if v is not None}
    mc = replace(mc, **changes)
    if args.fit_updates is not None:
        mc = replace(mc, fit=replace(mc.fit, updates=args.fit_updates))
    mc.validate()
    extra = {}
    if args.checkpoint is None and args.run is None:
        cfg = resolve(env, "asym-ac", {"steps": args.train_steps or train_steps,
                                       "seed": args.seed, "shadow_critic": True})
        run_dir = out / "train"
        print(f"training asym-ac on {env} for {cfg.steps} env steps into {run_dir} ...")
        agents.train(cfg, run_dir, resume=True)
        paths = checkpoint_paths(run_dir, args.checkpoints)
        extra["trained_here"] = str(run_dir)
    print(f"measuring {len(paths)} checkpoint(s) of {env} ...")
    results = measure(paths, mc, out, force=args.force, extra_config=extra)
    print_table(results)
    print(f"results written to {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gradvar", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    _add_train(sub)
    _add_measure(sub)
    return parser


_COMMANDS = {"train": _train, "measure": _measure}
_USER_ERRORS = (MeasureError, ConfigError, envs.UnknownEnvError, envs.PomdpFormatError, agents.CheckpointError,
                agents.RunExistsError, FileNotFoundError)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _COMMANDS[args.command](args)
    except _USER_ERRORS as err:
        print(f"gradvar {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
