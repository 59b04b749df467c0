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


def train_row(
    counters: Counters,
    return_mean: float,
    length_mean: float,
    weight: float,
    metrics: dict[str, float],
    steps_at_start: int,
    elapsed: float,
) -> dict[str, Any]:
    """The ``kind="train"`` row of the update just counted in ``counters``: its batch's mean
    return and length, its entropy weight and update ``metrics``, and the rate of this attempt
    (``steps_at_start`` env steps, ``elapsed`` seconds ago)."""
    return {
        "kind": "train",
        "env_steps": counters.env_steps,
        "update": counters.update,
        "episodes": counters.episodes,
        "return_mean": return_mean,
        "length_mean": length_mean,
        "entropy_weight": weight,
        **metrics,
        "wall_time": counters.wall_seconds,
        # the rate of this attempt alone
        "steps_per_second": (counters.env_steps - steps_at_start) / max(elapsed, 1e-9),
    }


def eval_row(agent: Agent, cfg: TrainConfig, counters: Counters, scheduled: bool) -> dict:
    """Evaluate ``agent`` now: the ``kind="eval"`` row. An evaluation off the schedule (the
    final one) does not count as one of it."""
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
    return row


def milestone_steps(cfg: TrainConfig) -> list[int]:
    """The env steps of ``cfg``'s milestones (fractions of its budget), in order."""
    return sorted({int(round(m * cfg.steps)) for m in cfg.milestones})


def take_due_milestones(
    milestone_steps: list[int], counters: Counters, steps: int, final: bool
) -> bool:
    """Mark the milestones now due as done; whether any was (a checkpoint
    ``step_<env steps>.pt`` is kept then). ``final``: the run ends now, below its budget
    (a solve) or at it, so the milestones up to ``steps`` are due."""
    due = [
        m
        for m in milestone_steps
        if (counters.env_steps >= m or (final and m >= steps)) and m not in counters.milestones_done
    ]
    counters.milestones_done += due
    return bool(due)


def done_summary(
    cfg: TrainConfig,
    counters: Counters,
    final: dict[str, Any],
    solved: dict[str, Any] | None,
) -> dict[str, Any]:
    """What ``DONE`` says of a run that ended with the evaluation ``final`` (``solved``: the
    evaluation that confirmed a solve, if one did)."""
    summary = {
        "env_steps": counters.env_steps,
        "updates": counters.update,
        "final_eval_return_greedy": final["eval_return_greedy"],
        "final_eval_return_sampled": final["eval_return_sampled"],
    }
    if cfg.stop_when_solved:
        summary["solved_at"] = solved["env_steps"] if solved is not None else None
    return summary


@dataclass(frozen=True)
class Resumption:
    """What a run directory gives a starting run."""

    data: dict[str, Any] | None
    """The checkpoint to continue from (``None``: a fresh start)."""
    extending: bool
    """Whether the run is a finished one continued to a larger budget."""


def find_resumption(out: Path, cfg: TrainConfig, resume: bool) -> Resumption | None:
    """Where a run of ``cfg`` in ``out`` starts from; ``None`` when ``resume`` finds it already
    finished at ``cfg.steps`` (there is nothing to do)."""
    latest = out / "checkpoints" / "latest.pt"
    data = ckpt.load(latest) if resume and latest.exists() else None
    stored = ckpt.config_of(data) if data is not None else None
    if data is not None:
        check_resume(out, stored, cfg, json.loads(data["counters"])["env_steps"])
    if not (resume and (out / "DONE").exists()):
        return Resumption(data, extending=False)
    if (stored if stored is not None else stored_config(out)).get("steps") == cfg.steps:
        return None
    if data is None:
        raise RunExistsError(
            f"{out} holds a finished run without checkpoints/latest.pt: "
            "there is nothing to continue to a larger --steps from"
        )
    # DONE goes (and config.json changes) only with the first checkpoint at the new budget:
    # until then the finished run stays as it was
    return Resumption(data, extending=True)


@dataclass
class TrainingRun:
    """A run in progress: its config, directory, learner, streams, log and schedule.

    :func:`open_run` makes one, :meth:`train_to_budget` trains it and :meth:`finish` closes it.
    """

    cfg: TrainConfig
    out: Path
    agent: Agent
    learner: Learner
    env: Any
    gen: torch.Generator
    log: RowLog
    counters: Counters
    hooks: tuple[TrainHook, ...]
    watch: SolveWatch | None
    """The solve watch (``stop_when_solved``)."""
    writer: Any
    """The tensorboard writer (``tensorboard``)."""
    milestone_steps: list[int]
    extending: bool
    """A finished run continued to a larger budget, until its first checkpoint at the new
    budget."""

    @property
    def latest(self) -> Path:
        return self.out / "checkpoints" / "latest.pt"

    def save_checkpoint(self, final: bool = False) -> None:
        """Write the metrics, the hooks' files and ``latest.pt``."""
        if self.extending:  # the run is no longer the finished one
            (self.out / "DONE").unlink()
            write_run_config(self.out, self.cfg)
            self.extending = False
        # rows first: a kill between the writes leaves metrics.parquet ahead of the checkpoint,
        # and a resume reads only the prefix the checkpoint names
        self.log.write(self.out / "metrics.parquet", force=final)
        states = {}
        for hook in self.hooks:
            hook.write(self.out, final)
            states.update(hook.state())
        ckpt.save(
            self.latest,
            {
                **checkpoint_payload(
                    self.cfg, learner_state(self.learner), self.gen, self.env, self.counters
                ),
                **self.log.state(),
                **states,
            },
        )

    def keep_milestones(self, final: bool) -> None:
        """Keep a checkpoint ``step_<env steps>.pt`` if a milestone is now due."""
        counters = self.counters
        if take_due_milestones(self.milestone_steps, counters, self.cfg.steps, final):
            ckpt.save(
                self.out / "checkpoints" / f"step_{counters.env_steps:010d}.pt",
                checkpoint_payload(
                    self.cfg, learner_state(self.learner), self.gen, self.env, counters
                ),
            )

    def log_eval(self, scheduled: bool = True) -> dict[str, Any]:
        """Evaluate the agent now and log the row."""
        row = eval_row(self.agent, self.cfg, self.counters, scheduled)
        self.log.append(row)
        return row

    def update_once(self, attempt: Attempt) -> dict[str, Any] | None:
        """Sample a batch, update on it, log, evaluate and checkpoint when due; returns the
        evaluation that confirmed a solve, if this one did."""
        cfg, counters = self.cfg, self.counters
        batch = sample_episodes(
            self.env,
            self.agent.frozen_policy_step(),
            self.agent.initial_hidden(self.env.num_envs),
            self.gen,
        )
        # the A2C update's order (docs/training.md): the batch's steps are counted before the
        # entropy weight and the target sync read the step count
        counted = counters.env_steps + batch.num_steps
        weight = entropy_weight(cfg, counted)
        if (
            counters.last_target_sync is None
            or counted - counters.last_target_sync >= cfg.target_update_steps
        ):
            self.learner.sync_targets()
            counters.last_target_sync = counted
        for hook in self.hooks:
            hook.before_update(self.learner, batch, counters.update, counters.env_steps)
        metrics = update(self.learner, batch, cfg, weight)
        counters.env_steps += batch.num_steps
        counters.update += 1
        counters.episodes += batch.batch_size
        elapsed = time.perf_counter() - attempt.start
        counters.wall_seconds = attempt.wall_at_start + elapsed
        row = train_row(
            counters,
            float(batch.returns().mean()),
            float(batch.lengths.float().mean()),
            weight,
            metrics,
            attempt.steps_at_start,
            elapsed,
        )
        self.log.append(row)
        if self.watch is not None:
            self.watch.add_update(batch.batch_size, row["return_mean"])
        if self.writer is not None:
            for k, v in row.items():
                if isinstance(v, float):
                    self.writer.add_scalar(k, v, counters.env_steps)
        solved = None
        if cfg.eval_every and counters.env_steps >= (counters.evals_done + 1) * cfg.eval_every:
            evaluated = self.log_eval()
            if self.watch is not None and self.watch.confirms(
                evaluated["eval_return_sampled"], cfg.eval_episodes
            ):
                solved = evaluated
        self.keep_milestones(final=False)
        if counters.update % cfg.checkpoint_every == 0:
            self.save_checkpoint()
        attempt.bar.update(min(batch.num_steps, max(cfg.steps - attempt.bar.n, 0)))
        attempt.bar.set_postfix(
            ret=f"{row['return_mean']:.2f}", sps=f"{row['steps_per_second']:.0f}"
        )
        return solved

    def train_to_budget(self, progress: bool | None) -> dict[str, Any] | None:
        """Update until the budget is spent or an evaluation confirms a solve; returns that
        evaluation, if one did."""
        attempt = Attempt(
            start=time.perf_counter(),
            steps_at_start=self.counters.env_steps,
            wall_at_start=self.counters.wall_seconds,
            bar=tqdm(
                total=self.cfg.steps,
                initial=min(self.counters.env_steps, self.cfg.steps),
                unit="step",
                disable=not (sys.stderr.isatty() if progress is None else progress),
                desc=f"{self.cfg.agent} {self.cfg.env}",
            ),
        )
        solved = None
        while self.counters.env_steps < self.cfg.steps and solved is None:
            solved = self.update_once(attempt)
        attempt.bar.close()
        return solved

    def finish(self, solved: dict[str, Any] | None) -> dict[str, Any]:
        """The final evaluation, milestones and checkpoint, then ``DONE``; returns what DONE
        says. ``solved`` is :meth:`train_to_budget`'s."""
        cfg = self.cfg
        # a solved run ends on the evaluation that confirmed it, which is its final one
        final = solved if solved is not None else self.log_eval(scheduled=False)
        if solved is None and self.watch is not None:
            confirmed = self.watch.confirms(final["eval_return_sampled"], cfg.eval_episodes)
            solved = final if confirmed else None
        self.keep_milestones(final=True)
        self.save_checkpoint(final=True)
        if self.writer is not None:
            self.writer.close()
        summary = done_summary(cfg, self.counters, final, solved)
        atomic_write_text(self.out / "DONE", json.dumps(summary, indent=2))
        return summary


@dataclass
class Attempt:
    """One process's stretch of a run (a resume starts another): its clock and progress bar."""

    start: float
    """``time.perf_counter()`` when it started."""
    steps_at_start: int
    wall_at_start: float
    bar: Any


def open_run(
    cfg: TrainConfig,
    device: torch.device,
    out: Path,
    found: Resumption,
    hooks: tuple[TrainHook, ...],
) -> TrainingRun:
    """Build (fresh) or restore (``found.data``) the run of ``cfg`` in ``out`` and write what a
    started run has: its directory, ``config.json`` (unless extending: that waits for the
    first checkpoint at the new budget) and its first milestone."""
    agent, learner, env, gen, log, counters = start_run(cfg, device, out, found.data)
    if found.data is not None:
        for hook in hooks:
            hook.restore(out, counters.update, found.data)
    else:
        out.mkdir(parents=True, exist_ok=True)
        for stale in (out / "DONE", out / "metrics.parquet"):
            stale.unlink(missing_ok=True)
    watch = solve_watch(cfg, log.frame()) if cfg.stop_when_solved else None
    if not found.extending:
        write_run_config(out, cfg)
    run = TrainingRun(
        cfg=cfg,
        out=out,
        agent=agent,
        learner=learner,
        env=env,
        gen=gen,
        log=log,
        counters=counters,
        hooks=hooks,
        watch=watch,
        writer=_tensorboard(out) if cfg.tensorboard else None,
        milestone_steps=milestone_steps(cfg),
        extending=found.extending,
    )
    if found.data is None:
        run.keep_milestones(final=False)
    else:
        skip_missed_milestones(out, run.milestone_steps, counters)
    return run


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
    found = find_resumption(out, cfg, resume)
    if found is None:
        return out
    torch.set_num_threads(cfg.threads)
    run = open_run(cfg, device, out, found, hooks)
    run.finish(run.train_to_budget(progress))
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
