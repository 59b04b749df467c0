"""Fit V(h), V(h, s) and V(s) for a frozen policy on the same data with the same budget.

The run's own critic was trained while the policy moved and only one kind exists per agent, so a
fair comparison of HOPG and SHPG fits every critic kind afresh: the same on-policy batches, the
same number of updates, the same optimiser and the same TD targets as the agent's training
(``agents.a2c.q_hat`` with the run's Q estimator), target networks synced at the same period;
targets of a truncated episode stop at the cap, as the measured objective does.

The budget: every ``check_every`` updates, each critic's TD loss on held-out episodes (sampled
once, apart from the fitting data) is recorded, bootstrapped from the critic itself; fitting
stops for every critic at once when every one of them has stopped falling (no check of the last
``patience`` improved on the best before them by ``tolerance``), or at ``updates``. So all
critics get the same number of updates, and the curve is reported with the results.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass

import torch

from agents import LoadedAgent, sample_episodes
from agents.a2c import critic_loss, q_hat
from agents.critics import Critic, build_critic
from agents.device import module_device
from agents.train import make_env
from gradvar.measure.estimators import fit_of, with_fit


@dataclass
class CriticFit:
    """How the critics of a measurement are fitted (recorded in the measurement's config)."""

    updates: int = 200
    """Gradient steps per critic at most (fewer once every held-out TD loss has stopped
    falling)."""
    episodes_per_update: int = 16
    """Fresh on-policy episodes per step (the same episodes for every critic)."""
    lr: float = 1e-3
    """Adam learning rate (eps as the run's critic)."""
    target_every: int = 20
    """Sync the target critics every this many steps."""
    check_every: int = 10
    """Updates between two held-out TD losses (0: no checks, exactly ``updates`` steps)."""
    held_out_episodes: int = 32
    """Episodes of the held-out bank the TD losses are taken on."""
    patience: int = 3
    """Checks without an improvement after which a critic's loss counts as no longer falling."""
    tolerance: float = 0.01
    """Relative improvement on the best earlier loss that still counts as falling."""

    def validate(self) -> CriticFit:
        """Raise ValueError naming the first setting out of range."""
        for name in ("updates", "check_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"fit.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("episodes_per_update", "target_every", "held_out_episodes", "patience"):
            if getattr(self, name) < 1:
                raise ValueError(f"fit.{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.tolerance < 1.0:
            raise ValueError(f"fit.tolerance must be in [0, 1), got {self.tolerance}")
        return self


@dataclass
class FitRecord:
    """How a set of critics was fitted: the updates taken and the held-out TD loss curves."""

    updates: int
    """Gradient steps every critic took."""
    stopped_by: str
    """``flat`` (every held-out loss had stopped falling), ``budget`` (``updates`` reached)
    or ``fixed`` (no checks)."""
    checks: list[int]
    """Updates done at each check."""
    held_out_loss: dict[str, list[float]]
    """Per critic (``h``, ``hs``, ``h@2``, ...): its held-out TD loss at each check."""

    def to_dict(self) -> dict:
        return {
            "updates": self.updates,
            "stopped_by": self.stopped_by,
            "checks": self.checks,
            "held_out_loss": self.held_out_loss,
        }


class FittedCritics(dict):
    """Critics by name (a dict), with the :class:`FitRecord` of their fit as ``record``."""

    record: FitRecord


def stopped_falling(losses: list[float], patience: int, tolerance: float) -> bool:
    """Whether none of the last ``patience`` losses improved on the best one before them by
    more than the fraction ``tolerance``."""
    if len(losses) <= patience:
        return False
    return min(losses[-patience:]) > (1.0 - tolerance) * min(losses[:-patience])


def fit_critics(
    loaded: LoadedAgent, kinds: tuple[str, ...], fit: CriticFit, seed: int, fits: int = 1
) -> FittedCritics:
    """Fresh critics of each kind in ``kinds`` (h, hs, s) fitted to the frozen policy, ``fits``
    times independently: keys ``h``, ``hs``, ... for the first fit and ``h@2``, ... for the
    others (:func:`gradvar.measure.estimators.with_fit`)."""
    if fits < 1:
        raise ValueError(f"fits must be >= 1, got {fits}")
    return _fit(loaded, [(f, k) for f in range(1, fits + 1) for k in kinds], fit, seed)


def fit_critic_sets(
    loaded: LoadedAgent,
    kinds: tuple[str, ...],
    fit: CriticFit,
    seed: int,
    progress: Callable[[int], None] | None = None,
) -> FittedCritics:
    """Critics for ``kinds`` written with their fit (``h``, ``hs``, ``s``, ``h@2``, ...), all
    fitted in one pass (:func:`fit_critics`); a kind only some fits ask for is fitted in those.
    ``progress`` is called after every update with the updates done."""
    wanted = sorted({fit_of(name)[::-1] for name in kinds})  # (fit, kind), fit 1's first
    if wanted:
        return _fit(loaded, wanted, fit, seed, progress)
    empty = FittedCritics()
    empty.record = FitRecord(0, "fixed", [], {})
    return empty


def _held_out_loss(critic: Critic, batch, cfg) -> float:
    """TD loss of ``critic`` on ``batch``, its targets bootstrapped from itself."""
    with torch.no_grad():
        values = critic(batch)
        return float(critic_loss(values, q_hat(batch, values, cfg), batch))


def _fit(
    loaded: LoadedAgent,
    wanted: list[tuple[int, str]],
    fit: CriticFit,
    seed: int,
    progress: Callable[[int], None] | None = None,
) -> FittedCritics:
    """Fit one critic per (fit, kind) of ``wanted``.

    The fits share one batched sampler, each on its own ``episodes_per_update`` copies, so
    their episodes are distinct and i.i.d. while the per-step cost is paid once; every critic
    has its own initialisation, and every kind of one fit sees the same episodes. The held-out
    bank has its own env and generator, so the checks change nothing of the fit itself: a fit
    stopped after n updates equals a fit of exactly n.
    """
    fit.validate()
    cfg = loaded.config
    per_fit = fit.episodes_per_update
    fits = max(f for f, _ in wanted)
    env = make_env(cfg, per_fit * fits, seed=seed)
    probe = env.single_observation_space, int(env.single_action_space.n), env.single_state_space
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    names = [(with_fit(k, f), k, f) for f, k in wanted]
    # initialised on CPU, then moved to the policy's device: the same critics on any device
    device = module_device(loaded.agent)
    critics = {name: build_critic(k, cfg, *probe).to(device) for name, k, _ in names}
    targets = {k: copy.deepcopy(c).requires_grad_(False) for k, c in critics.items()}
    opts = {
        k: torch.optim.Adam(c.parameters(), lr=fit.lr, eps=cfg.critic_eps, fused=True)
        for k, c in critics.items()
    }
    agent = loaded.agent
    policy = agent.frozen_policy_step()  # the policy is fixed while the critics fit
    # the measured objective is the return up to the episode cap (the estimators, the oracle and
    # mc all stop there), so the critics learn that value: no bootstrap at a truncation
    capped = cfg.replace(bootstrap_truncation=False)
    held_out = None
    if fit.check_every:
        held_env = make_env(cfg, fit.held_out_episodes, seed=seed + 1)
        held_gen = torch.Generator().manual_seed(seed + 1)
        held_out = sample_episodes(
            held_env, policy, agent.initial_hidden(held_env.num_envs), held_gen
        )
    checks: list[int] = []
    curves: dict[str, list[float]] = {name: [] for name, _, _ in names}
    stopped_by = "fixed" if held_out is None else "budget"
    done = 0
    for step in range(fit.updates):
        if held_out is not None and step % fit.check_every == 0:
            checks.append(step)
            for name in critics:
                curves[name].append(_held_out_loss(critics[name], held_out, capped))
            if all(stopped_falling(c, fit.patience, fit.tolerance) for c in curves.values()):
                stopped_by = "flat"
                break
        if step % fit.target_every == 0:
            for name in critics:
                targets[name].load_state_dict(critics[name].state_dict())
        batch = sample_episodes(env, policy, agent.initial_hidden(env.num_envs), gen)
        parts = (
            [batch]
            if fits == 1
            else [batch.select(slice(f * per_fit, (f + 1) * per_fit)) for f in range(fits)]
        )
        for name, _, f in names:
            part = parts[f - 1]
            with torch.no_grad():
                y = q_hat(part, targets[name](part), capped)
            loss = critic_loss(critics[name](part), y, part)
            opts[name].zero_grad(set_to_none=True)
            loss.backward()
            opts[name].step()
        done = step + 1
        if progress is not None:
            progress(done)
    if held_out is not None and stopped_by == "budget":  # the curve's end, at the budget
        checks.append(done)
        for name in critics:
            curves[name].append(_held_out_loss(critics[name], held_out, capped))
    for c in critics.values():
        c.eval().requires_grad_(False)
    out = FittedCritics(critics)
    out.record = FitRecord(done, stopped_by, checks, curves if held_out is not None else {})
    return out
