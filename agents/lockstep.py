"""Several seeds of one config trained in one process, as one seed-stacked agent.

:func:`train_lockstep` trains configs that differ only in ``seed`` together: their agents are
stacked (``agents.stacked``), every iteration samples each seed's episodes with one batched
policy step and updates every seed with one stacked update. Each seed keeps the streams of a run
of its own (env, actions, evaluations, all derived from its seed as ``agents.train`` derives
them), its own budget, evaluation schedule, milestones and solve watch, and writes a run
directory with exactly the layout of a single ``gradvar train`` run; its ``config.json``
records ``lockstep`` (how many seeds shared the process).

A seed's numbers are not bit-identical to a run of it alone: the stacked matmuls round
differently, and a batch is padded to the longest episode of all the seeds in it. Given the same
seeds, a lockstep run is deterministic, and a killed one resumes to exactly what the
uninterrupted one would have done: the seeds checkpoint together (:func:`_commit`, in two
phases), so a resume restarts them all from the same update, with the same seeds in the stack.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from agents import checkpoint as ckpt
from agents.a2c import Learner, update_seeds
from agents.agent import Agent
from agents.config import TrainConfig
from agents.device import resolve_device
from agents.io import atomic_write_text
from agents.rollout import sample_seed_blocks
from agents.rowlog import RowLog
from agents.solved import SolveWatch
from agents.stacked import (
    load_seed_optimiser_states,
    seed_optimiser_state,
    seed_state,
    stack_agents,
    stack_states,
    stacked_policy_step,
)
from agents.train import (
    Counters,
    RunExistsError,
    build_agent,
    check_out_dir,
    check_resume,
    checkpoint_payload,
    done_summary,
    entropy_weight,
    eval_row,
    learner_state,
    milestone_steps,
    skip_missed_milestones,
    solve_watch,
    start_run,
    stored_config,
    take_due_milestones,
    train_row,
    write_run_config,
)

#: A seed's checkpoint written in the first phase of a group checkpoint (see :func:`_commit`).
NEXT = "latest.next.pt"
#: The DONE summary of a seed that finished at a group checkpoint, kept in its latest.pt until
#: DONE is written (a kill in between writes DONE on resume).
SUMMARY_KEY = "lockstep_summary"


@dataclass
class _Seed:
    """One seed's run: its config, directory, streams, rows and schedule."""

    cfg: TrainConfig
    out: Path
    env: Any
    gen: torch.Generator
    counters: Counters
    log: RowLog
    watch: SolveWatch | None
    eval_agent: Agent
    milestone_steps: list[int]
    state: dict[str, Any] | None = None
    """Its learner's state while it is not in the stack (before the stack is built)."""
    summary: dict[str, Any] | None = None
    """Set once it has finished: what DONE says."""
    solved: dict[str, Any] | None = None
    """The evaluation that confirmed a solve (``stop_when_solved``)."""
    steps_at_start: int = 0
    wall_at_start: float = 0.0
    resumed: bool = False


def _same_but_seed(cfgs: Sequence[TrainConfig]) -> None:
    first = {k: v for k, v in cfgs[0].to_dict().items() if k != "seed"}
    for cfg in cfgs[1:]:
        other = {k: v for k, v in cfg.to_dict().items() if k != "seed"}
        diff = sorted(k for k in first if first[k] != other[k])
        if diff:
            raise ValueError(f"lockstep seeds must differ only in seed; these differ: {diff}")
    seeds = [c.seed for c in cfgs]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"lockstep seeds must be distinct, got {seeds}")


def _recover_commit(outs: list[Path]) -> None:
    """Finish or undo a group checkpoint that a kill interrupted.

    Phase one writes every seed's ``latest.next.pt``, phase two renames them over
    ``latest.pt``. If every unfinished seed has its new checkpoint (as ``.next`` or already
    renamed), phase one was complete: finish the renames. Otherwise undo it.
    """
    nexts = {out: out / "checkpoints" / NEXT for out in outs}
    nexts = {out: path for out, path in nexts.items() if path.exists()}
    if not nexts:
        return

    def update_of(path: Path) -> int:
        return json.loads(ckpt.load(path)["counters"])["update"]

    target = max(update_of(p) for p in nexts.values())
    complete = True
    for out in outs:
        if (out / "DONE").exists():
            continue
        latest = out / "checkpoints" / "latest.pt"
        if out in nexts:
            complete &= update_of(nexts[out]) == target
        else:
            complete &= latest.exists() and update_of(latest) == target
    for out, path in nexts.items():
        if complete:
            os.replace(path, out / "checkpoints" / "latest.pt")
        else:
            path.unlink()


def resumable_together(out_dirs: Sequence[str | Path]) -> bool:
    """Whether :func:`train_lockstep` can take up these run directories together: their
    unfinished runs are all fresh or all at the same update (as a lockstep run leaves them).

    Finishes or undoes an interrupted group checkpoint first, as a resume would.
    """
    outs = [Path(o) for o in out_dirs]
    _recover_commit(outs)
    updates = set()
    for out in outs:
        latest = out / "checkpoints" / "latest.pt"
        if (out / "DONE").exists():
            continue
        updates.add(json.loads(ckpt.load(latest)["counters"])["update"] if latest.exists() else 0)
    return len(updates) <= 1


def _stacked_learner(cfg: TrainConfig, states: list[dict[str, Any]], device) -> Learner:
    """One learner of every seed's learner state (``agents.train.learner_state``'s format)."""
    # templates only: their weights are replaced by the states below
    big = stack_agents([build_agent(cfg) for _ in states]).to(device)
    big.load_state_dict(stack_states([s["agent"] for s in states]))
    learner = Learner.build(big, cfg)
    learner.target.load_state_dict(stack_states([s["target"] for s in states]))
    if learner.target_shadow is not None:
        learner.target_shadow.load_state_dict(stack_states([s["target_shadow"] for s in states]))
    if learner.target_encoder is not None:
        learner.target_encoder.load_state_dict(stack_states([s["target_encoder"] for s in states]))
    for name, opt in learner.optimisers().items():
        load_seed_optimiser_states(opt, [s["optimisers"][name] for s in states])
    return learner


def _seed_learner_state(learner: Learner, k: int) -> dict[str, Any]:
    """Seed ``k``'s learner state out of a stacked learner, as a single run's."""
    return {
        "agent": seed_state(learner.agent.state_dict(), k),
        "target": seed_state(learner.target.state_dict(), k),
        "target_shadow": (
            seed_state(learner.target_shadow.state_dict(), k) if learner.target_shadow else None
        ),
        "target_encoder": (
            seed_state(learner.target_encoder.state_dict(), k)
            if learner.target_encoder is not None
            else None
        ),
        "optimisers": {n: seed_optimiser_state(o, k) for n, o in learner.optimisers().items()},
    }


@torch.no_grad()
def _sync_seed_targets(learner: Learner, ks: list[int]) -> None:
    """``Learner.sync_targets`` for the seeds ``ks`` of a stacked learner only."""
    agent = learner.agent
    pairs = [
        (learner.target, agent.critic),
        (learner.target_shadow, agent.shadow),
        (learner.target_encoder, agent.actor_encoder),
    ]
    idx = torch.tensor(ks, device=next(agent.parameters()).device)
    for target, online in pairs:
        if target is None:
            continue
        source = online.state_dict()
        for name, value in target.state_dict().items():  # views of the target's parameters
            value[idx] = source[name][idx]


def train_lockstep(
    cfgs: Sequence[TrainConfig],
    out_dirs: Sequence[str | Path],
    *,
    resume: bool = False,
    force: bool = False,
    progress: bool | None = None,
    after_update: Callable[[int], None] | None = None,
) -> list[Path]:
    """Train ``cfgs`` (differing only in ``seed``) together into ``out_dirs``, one run
    directory each; returns them.

    ``resume`` and ``force`` are ``agents.train``'s, per directory. ``after_update(update)`` is
    called after every update of the stack, its checkpoint included (tests kill the run there).
    A finished run is not continued to a larger ``steps`` here: ``gradvar train --resume``
    continues a seed alone.
    """
    if len(cfgs) != len(out_dirs) or not cfgs:
        raise ValueError(f"{len(cfgs)} configs for {len(out_dirs)} run directories")
    outs = [Path(o) for o in out_dirs]
    if len(set(outs)) != len(outs):
        raise ValueError("every lockstep seed needs its own run directory")
    cfgs = [c.replace(lockstep=1).validate() for c in cfgs]
    _same_but_seed(cfgs)
    if cfgs[0].log_gradients or cfgs[0].tensorboard:
        raise ValueError("log_gradients and tensorboard need a run of its own: use agents.train")
    K = len(cfgs)
    cfgs = [c.replace(lockstep=K) for c in cfgs]
    base = cfgs[0]
    device = resolve_device(base.device)  # before anything is written
    for out in outs:
        check_out_dir(out, resume, force)
    if resume:
        _recover_commit(outs)
    torch.set_num_threads(base.threads)

    seeds = [_open_seed(cfg, out, resume, device) for cfg, out in zip(cfgs, outs)]
    live = _unfinished([s for s in seeds if s is not None])
    if not live:
        return outs
    for s in live:
        _begin(s)
    learner = _stacked_learner(base, [s.state for s in live], device)
    for s in live:
        s.state = None

    bar = tqdm(
        total=sum(s.cfg.steps for s in live),
        initial=sum(min(s.counters.env_steps, s.cfg.steps) for s in live),
        unit="step",
        disable=not (sys.stderr.isatty() if progress is None else progress),
        desc=f"{base.agent} {base.env} x{len(live)}",
    )
    start = time.perf_counter()
    updates_made = 0
    while live:
        finishing = _update_stack(live, learner, base, start, bar)
        updates_made = live[0].counters.update
        for k in finishing:
            _finish(live[k], learner, k)
        # every seed has made the same number of updates: their checkpoints fall due together
        if finishing or live[0].counters.update % base.checkpoint_every == 0:
            _commit(live, learner)
        for k in finishing:
            atomic_write_text(live[k].out / "DONE", json.dumps(live[k].summary, indent=2))
        if finishing:
            live, learner = _without(live, learner, finishing, base, device)
            bar.set_description(f"{base.agent} {base.env} x{len(live)}")
        if after_update is not None:
            after_update(updates_made)
    bar.close()
    return outs


def _unfinished(seeds: list[_Seed]) -> list[_Seed]:
    """The seeds still to train. Those that finished at the last group checkpoint, before
    their DONE, get it now; the others must be at one update, as a lockstep run leaves them."""
    for s in seeds:
        if s.summary is not None:
            atomic_write_text(s.out / "DONE", json.dumps(s.summary, indent=2))
    live = [s for s in seeds if s.summary is None]
    if len({s.counters.update for s in live}) > 1:
        raise RunExistsError(
            "the unfinished seeds' checkpoints are at different updates "
            f"({ {str(s.out): s.counters.update for s in live} }): they do not come from one "
            "lockstep run; resume them one by one with gradvar train --resume"
        )
    return live


def _update_stack(
    live: list[_Seed], learner: Learner, base: TrainConfig, start: float, bar
) -> list[int]:
    """One stacked update of the ``live`` seeds and each seed's rows, evaluation and
    milestones after it, as ``agents.train`` does them; returns the seeds (their index in the
    stack) that have finished: their budget spent or a solve confirmed. ``start``: the
    ``time.perf_counter()`` of this attempt's start."""
    E = base.episodes_per_update
    batch = sample_seed_blocks(
        [s.env for s in live],
        stacked_policy_step(learner.agent),
        learner.agent.initial_hidden(len(live) * E),
        [s.gen for s in live],
    )
    blocks = [slice(k * E, (k + 1) * E) for k in range(len(live))]
    steps = [int(batch.lengths[b].sum()) for b in blocks]
    # each seed's order of agents.train: its steps counted before its entropy weight and
    # its target sync read them
    counted = [s.counters.env_steps + n for s, n in zip(live, steps)]
    weights = [entropy_weight(base, c) for c in counted]
    sync = [
        k
        for k, s in enumerate(live)
        if s.counters.last_target_sync is None
        or counted[k] - s.counters.last_target_sync >= base.target_update_steps
    ]
    if sync:
        _sync_seed_targets(learner, sync)
        for k in sync:
            live[k].counters.last_target_sync = counted[k]
    metrics = update_seeds(learner, batch, base, torch.tensor(weights, device=batch.rewards.device))
    returns = batch.returns()
    lengths = batch.lengths.float()
    elapsed = time.perf_counter() - start
    finishing: list[int] = []
    for k, s in enumerate(live):
        c = s.counters
        c.env_steps += steps[k]
        c.update += 1
        c.episodes += E
        c.wall_seconds = s.wall_at_start + elapsed
        row = train_row(
            c,
            float(returns[blocks[k]].mean()),
            float(lengths[blocks[k]].mean()),
            weights[k],
            metrics[k],
            s.steps_at_start,
            elapsed,
        )
        s.log.append(row)
        if s.watch is not None:
            s.watch.add_update(E, row["return_mean"])
        if s.cfg.eval_every and c.env_steps >= (c.evals_done + 1) * s.cfg.eval_every:
            evaluated = _eval_row(s, learner, k)
            if s.watch is not None and s.watch.confirms(
                evaluated["eval_return_sampled"], s.cfg.eval_episodes
            ):
                s.solved = evaluated
        _keep_milestones(s, learner, k, final=False)
        if c.env_steps >= s.cfg.steps or s.solved is not None:
            finishing.append(k)
        bar.update(max(min(c.env_steps, s.cfg.steps) - (c.env_steps - steps[k]), 0))
    return finishing


def _without(
    live: list[_Seed], learner: Learner, finishing: list[int], base: TrainConfig, device
) -> tuple[list[_Seed], Learner]:
    """The stack without its ``finishing`` seeds.

    A finished seed leaves the stack, so it changes nothing of the others' updates (kept in
    it, its episodes and Adam steps would go on being computed for nothing); the others' state
    carries over unchanged."""
    keep = [k for k in range(len(live)) if k not in finishing]
    states = [_seed_learner_state(learner, k) for k in keep]
    live = [live[k] for k in keep]
    return live, (_stacked_learner(base, states, device) if live else learner)


def _open_seed(cfg: TrainConfig, out: Path, resume: bool, device) -> _Seed | None:
    """A seed's run, fresh or from its checkpoint; None when it is finished already."""
    latest = out / "checkpoints" / "latest.pt"
    data = ckpt.load(latest) if resume and latest.exists() else None
    stored = ckpt.config_of(data) if data is not None else stored_config(out)
    if resume and (out / "DONE").exists():
        if stored.get("steps") == cfg.steps:
            return None
        raise RunExistsError(
            f"{out} holds a finished run of {stored.get('steps')} steps; lockstep does not "
            "continue it to another budget: use gradvar train --resume"
        )
    if data is not None:
        check_resume(out, stored, cfg, json.loads(data["counters"])["env_steps"])
    _, learner, env, gen, log, counters = start_run(cfg, device, out, data)
    if data is None:
        out.mkdir(parents=True, exist_ok=True)
        for stale in (out / "DONE", out / "metrics.parquet", out / "checkpoints" / NEXT):
            stale.unlink(missing_ok=True)
    eval_agent = build_agent(cfg).to(device)
    for p in eval_agent.parameters():
        p.requires_grad_(False)
    seed = _Seed(
        cfg=cfg,
        out=out,
        env=env,
        gen=gen,
        counters=counters,
        log=log,
        watch=solve_watch(cfg, log.frame()) if cfg.stop_when_solved else None,
        eval_agent=eval_agent,
        milestone_steps=milestone_steps(cfg),
        state=learner_state(learner),
        steps_at_start=counters.env_steps,
        wall_at_start=counters.wall_seconds,
        resumed=data is not None,
    )
    if data is not None and data.get(SUMMARY_KEY):
        seed.summary = json.loads(data[SUMMARY_KEY])
    return seed


def _begin(seed: _Seed) -> None:
    """What ``agents.train`` writes before its first update: config.json and, for a fresh
    run, the milestone at 0 steps."""
    cfg, out, counters = seed.cfg, seed.out, seed.counters
    write_run_config(out, cfg)
    if not seed.resumed:
        _keep_milestones(seed, None, 0, final=False)
    else:
        skip_missed_milestones(out, seed.milestone_steps, counters)


def _state_of(seed: _Seed, learner: Learner | None, k: int) -> dict[str, Any]:
    """Seed ``k``'s learner state: from the stack, or its own before the stack exists."""
    return seed.state if learner is None else _seed_learner_state(learner, k)


def _payload(seed: _Seed, learner: Learner | None, k: int) -> dict[str, Any]:
    return checkpoint_payload(
        seed.cfg, _state_of(seed, learner, k), seed.gen, seed.env, seed.counters
    )


def _keep_milestones(seed: _Seed, learner: Learner | None, k: int, final: bool) -> None:
    """``agents.train``'s milestone checkpoints of one seed."""
    c = seed.counters
    if take_due_milestones(seed.milestone_steps, c, seed.cfg.steps, final):
        ckpt.save(
            seed.out / "checkpoints" / f"step_{c.env_steps:010d}.pt", _payload(seed, learner, k)
        )


def _eval_row(seed: _Seed, learner: Learner, k: int, scheduled: bool = True) -> dict[str, Any]:
    """``agents.train``'s evaluation of one seed, with its own agent (its weights out of the
    stack), so it samples exactly as a run of its own with these weights would."""
    seed.eval_agent.load_state_dict(seed_state(learner.agent.state_dict(), k))
    row = eval_row(seed.eval_agent, seed.cfg, seed.counters, scheduled)
    seed.log.append(row)
    return row


def _finish(seed: _Seed, learner: Learner, k: int) -> None:
    """A seed's last steps of ``agents.train``: its final evaluation, milestones, summary."""
    final = seed.solved if seed.solved is not None else _eval_row(seed, learner, k, False)
    if seed.solved is None and seed.watch is not None:
        confirmed = seed.watch.confirms(final["eval_return_sampled"], seed.cfg.eval_episodes)
        seed.solved = final if confirmed else None
    _keep_milestones(seed, learner, k, final=True)
    seed.summary = done_summary(seed.cfg, seed.counters, final, seed.solved)


def _commit(live: list[_Seed], learner: Learner) -> None:
    """Checkpoint every seed of the stack at once, in two phases.

    A kill must never leave the seeds' latest checkpoints at different updates, or a resume
    could not restart them together in the same stack: phase one writes every seed's rows and
    ``latest.next.pt``, phase two renames them over ``latest.pt``; :func:`_recover_commit`
    finishes or undoes an interrupted one.
    """
    for k, s in enumerate(live):
        final = s.summary is not None
        # rows first, as in agents.train: a resume reads the prefix the checkpoint names
        s.log.write(s.out / "metrics.parquet", force=final)
        extra = {SUMMARY_KEY: json.dumps(s.summary)} if final else {}
        ckpt.save(
            s.out / "checkpoints" / NEXT, {**_payload(s, learner, k), **s.log.state(), **extra}
        )
    for s in live:
        _promote(s.out)


def _promote(out: Path) -> None:
    """Phase two of a group checkpoint for one seed."""
    os.replace(out / "checkpoints" / NEXT, out / "checkpoints" / "latest.pt")
