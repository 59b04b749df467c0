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


def _train(args: argparse.Namespace) -> int:
    overrides = dict(parse_override(s) for s in args.set)
    for key, value in (("steps", args.steps), ("seed", args.seed), ("threads", args.threads)):
        if value is not None:
            overrides[key] = value
    if args.shadow_critic:
        overrides["shadow_critic"] = True
    if args.tensorboard:
        overrides["tensorboard"] = True
    cfg = resolve(args.env, args.agent, overrides, args.config)
    if args.reference:
        cfg = cfg.reference_quirks()
    out = agents.train(cfg, args.out, resume=args.resume, force=args.force)
    print(f"run written to {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gradvar", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    _add_train(sub)
    return parser


_COMMANDS = {"train": _train}
_USER_ERRORS = (ConfigError, envs.UnknownEnvError, envs.PomdpFormatError, agents.CheckpointError,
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
