"""The training loop: sample whole episodes in parallel, update, log, checkpoint, resume.

A run directory holds ``config.json`` (resolved config, package version), ``metrics.parquet``
(one ``kind="train"`` row per update, ``kind="eval"`` rows at evaluations; rewritten at most
every ``agents.rowlog.WRITE_SECONDS``, the newer rows travel in ``latest.pt``), ``checkpoints/``
(``latest.pt`` and the kept milestones ``step_<env steps>.pt``) and ``DONE`` once finished.
Checkpoints and metrics are written atomically, so a killed run resumes from the last checkpoint
and reproduces exactly what an uninterrupted run with the same seed would have done.
Resuming with a larger ``steps`` continues a run, a finished one too, to the new budget, as if it
had been started with it; milestones of the new budget that the run has already passed get no
checkpoint. Besides ``steps`` only ``device`` may change on a resume (checkpoints hold CPU tensors
and CPU random states, whatever the device).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pandas as pd
import torch
from tqdm.auto import tqdm

import envs
from agents import checkpoint as ckpt
from agents.a2c import Learner, update
from agents.agent import Agent
from agents.config import ConfigError, TrainConfig
from agents.device import resolve_device
from agents.io import atomic_write_text, machine, package_version, source_commit
from agents.rollout import EpisodeBatch, sample_episodes
from agents.rowlog import RowLog
from agents.solved import SolveWatch, solve_threshold
from envs.errors import GradvarError


class RunExistsError(RuntimeError, GradvarError):
    """The output directory already holds a run that this call would overwrite."""


class TrainHook(Protocol):
    """Something that observes every update (e.g. a gradient logger)."""

    def before_update(
        self, learner: Learner, batch: EpisodeBatch, update: int, env_steps: int
    ) -> None:
        """See the batch and the agent just before the update that uses them."""

    def write(self, run_dir: Path, final: bool) -> None:
        """Flush what was collected, atomically, if due or ``final`` (called with every
        checkpoint, before it is saved)."""

    def state(self) -> dict[str, Any]:
        """Plain data saved in every checkpoint, under keys of the hook's own (what
        ``restore`` needs besides the files)."""

    def restore(self, run_dir: Path, update: int, data: dict[str, Any]) -> None:
        """Keep what was collected before ``update``, from the files and ``data`` (the
        checkpoint resumed from)."""


#: Config fields that say where a run runs, not what it computes: a resume may change them.
WHERE_IT_RUNS = ("device", "lockstep")


def env_options(cfg: TrainConfig) -> dict[str, Any]:
    """The env options a config implies."""
    return {"time_in_state": True} if cfg.time_in_state else {}


def make_env(cfg: TrainConfig, num_envs: int, seed: int | None, belief: bool = False):
    """The batched env of a config (its episode cap and options)."""
    return envs.make_batched(
        cfg.env,
        num_envs,
        seed=seed,
        belief=belief,
        max_steps=cfg.max_episode_steps,
        **env_options(cfg),
    )


def build_agent(cfg: TrainConfig) -> Agent:
    """The agent for ``cfg``'s env (networks initialised from torch's current RNG)."""
    probe = envs.make(cfg.env, **env_options(cfg))
    return Agent(cfg, probe.observation_space, probe.action_space, probe.state_space)


def entropy_weight(cfg: TrainConfig, env_steps: int) -> float:
    frac = min(1.0, env_steps / cfg.entropy_steps)
    return cfg.entropy_start + (cfg.entropy_end - cfg.entropy_start) * frac


def stream_seeds(seed: int) -> tuple[int, int, int]:
    """The seeds of a run's env stream, action stream and evaluation stream, from its seed."""
    env_ss, act_ss, eval_ss = np.random.SeedSequence(seed).spawn(3)
    return tuple(
        int(s.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))
        for s in (env_ss, act_ss, eval_ss)
    )  # type: ignore[return-value]


@torch.no_grad()
def evaluate(agent: Agent, cfg: TrainConfig, index: int) -> dict[str, float]:
    """Mean undiscounted return of ``eval_episodes`` greedy and sampled episodes.

    Uses its own env and generator seeded by (seed, index) so evaluating never changes training.
    """
    eval_seed = stream_seeds(cfg.seed)[2] + index
    out = {}
    policy = agent.frozen_policy_step()
    for mode in ("greedy", "sampled"):
        env = make_env(cfg, cfg.eval_episodes, seed=eval_seed)
        gen = torch.Generator().manual_seed(eval_seed)
        batch = sample_episodes(
            env, policy, agent.initial_hidden(cfg.eval_episodes), gen, greedy=(mode == "greedy")
        )
        out[f"eval_return_{mode}"] = float(batch.returns().mean())
        out[f"eval_length_{mode}"] = float(batch.lengths.float().mean())
    return out


@dataclass
class Counters:
    env_steps: int = 0
    update: int = 0
    episodes: int = 0
    last_target_sync: int | None = None
    evals_done: int = 0
    milestones_done: list[int] = field(default_factory=list)
    wall_seconds: float = 0.0
    """Wall-clock seconds of training up to the last update, summed over the run's attempts
    (a resume continues from its checkpoint's value; checkpoints before 0.5.2 lack it: 0)."""


def learner_state(learner: Learner) -> dict[str, Any]:
    """What a checkpoint holds of a learner: its agent's, target critics' and optimisers'
    states."""
    return {
        "agent": learner.agent.state_dict(),
        "target": learner.target.state_dict(),
        "target_shadow": learner.target_shadow.state_dict() if learner.target_shadow else None,
        "target_encoder": (
            learner.target_encoder.state_dict() if learner.target_encoder is not None else None
        ),
        "optimisers": {k: v.state_dict() for k, v in learner.optimisers().items()},
    }


def checkpoint_payload(
    cfg: TrainConfig,
    learner: dict[str, Any],
    gen: torch.Generator,
    env,
    counters: Counters,
) -> dict[str, Any]:
    """A checkpoint's contents: ``learner`` is :func:`learner_state`'s, the random states and
    counters those of the run."""
    return {
        "config": json.dumps(cfg.to_dict()),
        "package_version": package_version(),
        **learner,
        "action_rng": gen.get_state(),
        "env_rng": json.dumps(env.rng.bit_generator.state),
        "counters": json.dumps(counters.__dict__),
    }


def restore_checkpoint(
    data: dict[str, Any], learner: Learner, gen: torch.Generator, env
) -> Counters:
    """Load checkpoint ``data`` into a learner, generator and env; returns its counters."""
    learner.agent.load_state_dict(data["agent"])
    learner.target.load_state_dict(data["target"])
    if learner.target_shadow is not None:
        learner.target_shadow.load_state_dict(data["target_shadow"])
    if learner.target_encoder is not None:
        # checkpoints from before the target had its own encoder: the encoder at the checkpoint
        learner.target_encoder.load_state_dict(
            data.get("target_encoder") or learner.agent.actor_encoder.state_dict()
        )
    for name, opt in learner.optimisers().items():
        opt.load_state_dict(data["optimisers"][name])
    gen.set_state(data["action_rng"])
    env.rng.bit_generator.state = json.loads(data["env_rng"])
    return Counters(**json.loads(data["counters"]))


def check_out_dir(out: Path, resume: bool, force: bool) -> None:
    """Refuse to overwrite a run in ``out`` unless resuming or forced."""
    done, latest = out / "DONE", out / "checkpoints" / "latest.pt"
    if force or resume:
        return
    if done.exists():
        raise RunExistsError(f"{out} holds a finished run; choose another --out or pass --force")
    if latest.exists():
        raise RunExistsError(
            f"{out} holds an unfinished run; pass --resume to continue it or --force to start over"
        )


def stored_config(out: Path) -> dict[str, Any]:
    """The config.json of the run in ``out`` ({} when there is none)."""
    path = out / "config.json"
    return json.loads(path.read_text()) if path.exists() else {}


def check_resume(out: Path, stored: dict[str, Any], cfg: TrainConfig, taken: int) -> None:
    """A resumed run must have the stored config; only ``steps`` may change, upwards of the
    env steps already taken (continuing to a larger budget, a finished run too), and the
    device and lockstep."""
    wanted = json.loads(json.dumps(cfg.to_dict()))
    # the device and the lockstep group are where a run runs, not what it computes (and runs
    # from before the fields do not store them)
    diff = {
        k: (stored.get(k), v)
        for k, v in wanted.items()
        if stored.get(k) != v and k not in WHERE_IT_RUNS
    }
    if set(diff) - {"steps"}:
        raise RunExistsError(
            f"--resume with a different config than the run's in {out} "
            f"(stored, given): { {k: d for k, d in diff.items() if k != 'steps'} }; "
            "only --steps may change"
        )
    if "steps" in diff and cfg.steps <= taken:
        raise RunExistsError(
            f"--resume --steps {cfg.steps}: the run in {out} has already taken "
            f"{taken} env steps; give a larger budget"
        )


def skip_missed_milestones(out: Path, milestone_steps: list[int], counters: Counters) -> None:
    """On a resume: a raised budget moves the milestones, and those already behind the run are
    marked done without a checkpoint (saying so on stderr)."""
    missed = [
        m for m in milestone_steps if m <= counters.env_steps and m not in counters.milestones_done
    ]
    if missed:
        print(
            f"{out}: the milestones at {missed} env steps of the new budget are behind "
            "the run; no checkpoint is kept for them",
            file=sys.stderr,
        )
    counters.milestones_done += missed


def write_run_config(out: Path, cfg: TrainConfig) -> None:
    """Write a run's ``config.json``: the resolved config with the package version, the
    source commit and the machine that trained it (atomically)."""
    atomic_write_text(
        out / "config.json",
        json.dumps(
            {
                **cfg.to_dict(),
                "package_version": package_version(),
                "source_commit": source_commit(),
                "machine": machine(),
            },
            indent=2,
        ),
    )


def start_run(
    cfg: TrainConfig, device: torch.device, out: Path, data: dict[str, Any] | None
) -> tuple[Agent, Learner, Any, torch.Generator, RowLog, Counters]:
    """A run's agent, learner, env, action generator, metrics log and counters: seeded from
    ``cfg.seed`` for a fresh run, or restored from the checkpoint ``data`` (with the rows of
    ``out/metrics.parquet`` up to it)."""
    env_seed, act_seed, _ = stream_seeds(cfg.seed)
    if cfg.seed_before_init:
        torch.manual_seed(cfg.seed)
    agent = build_agent(cfg)
    if not cfg.seed_before_init:  # the reference quirk: init first, seed afterwards
        torch.manual_seed(cfg.seed)
    # initialised on CPU and then moved, so a seed gives the same initial weights on any device
    agent.to(device)
    learner = Learner.build(agent, cfg)
    env = make_env(cfg, cfg.episodes_per_update, seed=env_seed)
    gen = torch.Generator().manual_seed(act_seed)
    log = RowLog("metrics")
    counters = Counters()
    if data is not None:
        counters = restore_checkpoint(data, learner, gen, env)
        log.restore(
            out / "metrics.parquet",
            data,
            legacy=lambda frame: frame[frame["update"] <= counters.update],
        )
    return agent, learner, env, gen, log, counters


def train(
    cfg: TrainConfig,
    out_dir: str | Path,
    *,
    resume: bool = False,
    force: bool = False,
    hooks: tuple[TrainHook, ...] = (),
    progress: bool | None = None,
) -> Path:
    """Train ``cfg`` into ``out_dir``; returns the run directory."""
    cfg.validate()
    if cfg.lockstep != 1:
        raise ConfigError(
            f"lockstep={cfg.lockstep}: seeds trained in lockstep run through "
            "agents.train_lockstep (gradvar sweep --lockstep), which sets it"
        )
    device = resolve_device(cfg.device)  # before anything is written
    out = Path(out_dir)
    check_out_dir(out, resume, force)
    if cfg.log_gradients and not hooks:
        raise ValueError(
            "log_gradients needs a gradient-logging hook passed as hooks= "
            "(`gradvar train` passes one)"
        )
    latest = out / "checkpoints" / "latest.pt"
    resuming = resume and latest.exists()
    data = ckpt.load(latest) if resuming else None
    stored = ckpt.config_of(data) if data is not None else None
    if data is not None:
        check_resume(out, stored, cfg, json.loads(data["counters"])["env_steps"])
    done = out / "DONE"
    extending = False
    if resume and done.exists():
        if (stored if stored is not None else stored_config(out)).get("steps") == cfg.steps:
            return out
        if data is None:
            raise RunExistsError(
                f"{out} holds a finished run without checkpoints/latest.pt: "
                "there is nothing to continue to a larger --steps from"
            )
        # DONE goes (and config.json changes) only with the first checkpoint at the new budget:
        # until then the finished run stays as it was
        extending = True
    torch.set_num_threads(cfg.threads)
    agent, learner, env, gen, log, counters = start_run(cfg, device, out, data)
    if data is not None:
        for hook in hooks:
            hook.restore(out, counters.update, data)
    else:
        out.mkdir(parents=True, exist_ok=True)
        for stale in (out / "DONE", out / "metrics.parquet"):
            stale.unlink(missing_ok=True)
    watch = solve_watch(cfg, log.frame()) if cfg.stop_when_solved else None

    if not extending:
        write_run_config(out, cfg)
    writer = _tensorboard(out) if cfg.tensorboard else None
    milestone_steps = sorted({int(round(m * cfg.steps)) for m in cfg.milestones})

    def save_checkpoint(final: bool = False) -> None:
        nonlocal extending
        if extending:  # the run is no longer the finished one
            done.unlink()
            write_run_config(out, cfg)
            extending = False
        # rows first: a kill between the writes leaves metrics.parquet ahead of the checkpoint,
        # and a resume reads only the prefix the checkpoint names
        log.write(out / "metrics.parquet", force=final)
        states = {}
        for hook in hooks:
            hook.write(out, final)
            states.update(hook.state())
        ckpt.save(
            latest,
            {
                **checkpoint_payload(cfg, learner_state(learner), gen, env, counters),
                **log.state(),
                **states,
            },
        )

    def keep_milestones(final: bool) -> None:
        for m in milestone_steps:
            due = counters.env_steps >= m or (final and m >= cfg.steps)
            if due and m not in counters.milestones_done:
                counters.milestones_done.append(m)
                ckpt.save(
                    out / "checkpoints" / f"step_{counters.env_steps:010d}.pt",
                    checkpoint_payload(cfg, learner_state(learner), gen, env, counters),
                )

    def eval_row(scheduled: bool = True) -> dict[str, Any]:
        row = {
            "kind": "eval",
            "env_steps": counters.env_steps,
            "update": counters.update,
            "episodes": counters.episodes,
            **evaluate(agent, cfg, counters.evals_done),
        }
        # the final evaluation is not on the schedule: a run continued to a larger budget
        # then evaluates when, and with the seeds that, a run started with it does
        counters.evals_done += scheduled
        log.append(row)
        return row

    if not resuming:
        keep_milestones(final=False)
    else:
        skip_missed_milestones(out, milestone_steps, counters)
    bar = tqdm(
        total=cfg.steps,
        initial=min(counters.env_steps, cfg.steps),
        unit="step",
        disable=not (sys.stderr.isatty() if progress is None else progress),
        desc=f"{cfg.agent} {cfg.env}",
    )
    start = time.perf_counter()
    steps_at_start, wall_at_start = counters.env_steps, counters.wall_seconds
    solved: dict[str, Any] | None = None  # the evaluation that confirmed a solve
    while counters.env_steps < cfg.steps and solved is None:
        batch = sample_episodes(
            env, agent.frozen_policy_step(), agent.initial_hidden(env.num_envs), gen
        )
        # the A2C update's order (docs/training.md): the batch's steps are counted before the
        # entropy weight and the target sync read the step count
        counted = counters.env_steps + batch.num_steps
        weight = entropy_weight(cfg, counted)
        if (
            counters.last_target_sync is None
            or counted - counters.last_target_sync >= cfg.target_update_steps
        ):
            learner.sync_targets()
            counters.last_target_sync = counted
        for hook in hooks:
            hook.before_update(learner, batch, counters.update, counters.env_steps)
        metrics = update(learner, batch, cfg, weight)
        counters.env_steps += batch.num_steps
        counters.update += 1
        counters.episodes += batch.batch_size
        elapsed = time.perf_counter() - start
        counters.wall_seconds = wall_at_start + elapsed
        row = {
            "kind": "train",
            "env_steps": counters.env_steps,
            "update": counters.update,
            "episodes": counters.episodes,
            "return_mean": float(batch.returns().mean()),
            "length_mean": float(batch.lengths.float().mean()),
            "entropy_weight": weight,
            **metrics,
            "wall_time": counters.wall_seconds,
            # the rate of this attempt alone
            "steps_per_second": (counters.env_steps - steps_at_start) / max(elapsed, 1e-9),
        }
        log.append(row)
        if watch is not None:
            watch.add_update(batch.batch_size, row["return_mean"])
        if writer is not None:
            for k, v in row.items():
                if isinstance(v, float):
                    writer.add_scalar(k, v, counters.env_steps)
        if cfg.eval_every and counters.env_steps >= (counters.evals_done + 1) * cfg.eval_every:
            evaluated = eval_row()
            if watch is not None and watch.confirms(
                evaluated["eval_return_sampled"], cfg.eval_episodes
            ):
                solved = evaluated
        keep_milestones(final=False)
        if counters.update % cfg.checkpoint_every == 0:
            save_checkpoint()
        bar.update(min(batch.num_steps, max(cfg.steps - bar.n, 0)))
        bar.set_postfix(ret=f"{row['return_mean']:.2f}", sps=f"{row['steps_per_second']:.0f}")
    bar.close()
    # a solved run ends on the evaluation that confirmed it, which is its final one
    final = solved if solved is not None else eval_row(scheduled=False)
    if solved is None and watch is not None:
        solved = final if watch.confirms(final["eval_return_sampled"], cfg.eval_episodes) else None
    keep_milestones(final=True)
    save_checkpoint(final=True)
    if writer is not None:
        writer.close()
    summary = {
        "env_steps": counters.env_steps,
        "updates": counters.update,
        "final_eval_return_greedy": final["eval_return_greedy"],
        "final_eval_return_sampled": final["eval_return_sampled"],
    }
    if cfg.stop_when_solved:
        summary["solved_at"] = solved["env_steps"] if solved is not None else None
    atomic_write_text(out / "DONE", json.dumps(summary, indent=2))
    return out


def solve_watch(cfg: TrainConfig, rows: pd.DataFrame) -> SolveWatch:
    """The solve watch of ``cfg``'s run, fed with the training rows it already has (resume)."""
    threshold = solve_threshold(cfg.env)
    assert threshold is not None  # TrainConfig.validate checked it
    watch = SolveWatch(threshold)
    if len(rows):
        train_rows = rows[rows["kind"] == "train"]
        counts = np.concatenate([[0], train_rows["episodes"].to_numpy(dtype=np.int64)])
        for episodes, mean in zip(np.diff(counts), train_rows["return_mean"].to_numpy()):
            watch.add_update(int(episodes), float(mean))
    return watch


def _tensorboard(out: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as err:
        raise RuntimeError("tensorboard=true needs `pip install gradvar[tensorboard]`") from err
    return SummaryWriter(str(out / "tb"))
