"""HOPG and SHPG estimates of every training update, logged into ``<run>/gradients.parquet``.

:class:`GradientLogger` is the :class:`agents.train.TrainHook` behind ``gradvar train
--log-gradients``. Just before each update it takes the update's own batch and the current
(pre-update) agent and computes the two actor-gradient estimates that update could use:

* HOPG: the gradient of the policy-gradient part of the A2C actor loss (no entropy term),
  mean over episodes of sum_t gamma^t A_t (-log pi(a_t | h_t)), with advantages from the V(h)
  critic;
* SHPG: the same with advantages from the V(h, s) critic.

One of the two critics is the agent's, the other its shadow critic (so ``shadow_critic`` is
required); both use the agent's own Q estimator and advantage form (:func:`agents.a2c.advantages`
with the run's config) and the critics' values before their own steps, as the update does. The
gradients are over the actor's parameters only (``gradvar.measure.gradients.actor_params``: the
actor encoder, shared with the critic under AIS, and the policy head).

Sign: logged vectors are ascent directions, grad_theta of mean_i sum_t w_t log pi, i.e. MINUS the
loss gradient, the convention of :func:`gradvar.measure.gradients.mean_gradient`, so that the
cosines to the Monte-Carlo reference below are positive for an estimate that points uphill.
Norms and ``cos_hopg_shpg`` do not depend on the sign.

Every ``log_gradients_ref_every`` updates (updates 0, K, 2K, ...) the logger also samples a side
bank of ``log_gradients_ref_episodes`` episodes from the current policy, with its own env and
generator seeded from (``seed``, update) by :func:`reference_seed` (never the training streams),
and takes the bank-mean Monte-Carlo REINFORCE gradient as the reference g_ref.

Nothing here touches a parameter's ``.grad``, an optimiser or any RNG the training uses, so a run
with the logger has exactly the metrics and weights of one without it.

Two places where the logged estimate is not bit-for-bit the gradient the update then applies:
with AIS (``asym-ac-ais``, ``sym-ac-ais``) the AIS step, and with a shared encoder the critic
step, move the encoder before the actor step; and with ``advantage_after_critic_step`` the
update's advantages use the critic after its step. The logger always evaluates the pre-update
agent, which is the same policy for both estimates.

``gradients.parquet`` is kept like ``metrics.parquet`` (:class:`agents.rowlog.RowLog`): rewritten
at most every 30 s, the rows since in the latest checkpoint, so a resume keeps every row up to it.

Columns of ``gradients.parquet``, one row per update:

=====================  =========================================================================
``update``             updates done before this one (0 for the first: the ``update`` passed to
                       ``before_update``); ``metrics.parquet`` counts the same update as
                       ``update + 1``
``env_steps``          env steps before this update's batch
``agent_critic``       the critic the agent's actor uses: ``h`` (V(h)) or ``hs`` (V(h, s))
``hopg_norm``          ||g_HOPG|| (L2 over the flattened actor parameters)
``shpg_norm``          ||g_SHPG||
``cos_hopg_shpg``      cos(g_HOPG, g_SHPG)
``cos_hopg_ref``       cos(g_HOPG, g_ref) (NaN on rows without a reference)
``cos_shpg_ref``       cos(g_SHPG, g_ref) (NaN on rows without a reference)
``ref_norm``           ||g_ref|| (NaN on rows without a reference)
``ref_split_half_cos`` cos between the two half-bank means of the reference (NaN likewise)
``ref_episodes``       episodes of the side bank (NaN on rows without a reference)
=====================  =========================================================================
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from agents.a2c import Learner, advantages
from agents.agent import Agent
from agents.config import ConfigError, TrainConfig
from agents.rollout import EpisodeBatch, sample_episodes
from agents.rowlog import RowLog
from agents.train import make_env
from gradvar.measure.estimators import WeightInputs, weights
from gradvar.measure.gradients import actor_requires_grad, mean_gradient, unique_actor_parameters
from gradvar.measure.stats import cosine

__all__ = [
    "BIN_STEPS",
    "COLUMNS",
    "FILE_NAME",
    "GradientLogger",
    "binned",
    "reference_gradient",
    "reference_seed",
    "update_gradients",
]

FILE_NAME = "gradients.parquet"
COLUMNS = (
    "update",
    "env_steps",
    "agent_critic",
    "hopg_norm",
    "shpg_norm",
    "cos_hopg_shpg",
    "cos_hopg_ref",
    "cos_shpg_ref",
    "ref_norm",
    "ref_split_half_cos",
    "ref_episodes",
)
#: Mixed into the side bank's seed so it never coincides with a training or evaluation stream.
_REFERENCE_TAG = 0x67726164  # "grad"
#: Estimator name -> the critic kind its advantages come from.
_KINDS = {"hopg": "h", "shpg": "hs"}
#: The file's columns and dtypes while there are no rows.
_EMPTY = pd.DataFrame(
    {
        c: pd.Series(
            dtype="int64"
            if c in ("update", "env_steps")
            else "object"
            if c == "agent_critic"
            else "float64"
        )
        for c in COLUMNS
    }
)


def update_gradients(
    agent: Agent, batch: EpisodeBatch, cfg: TrainConfig
) -> dict[str, torch.Tensor]:
    """``{"hopg": g_H, "shpg": g_S}``: flat (P,) ascent directions of the update's actor loss.

    g = grad_theta mean_i sum_t gamma^t A_t log pi(a_t | h_t) over the actor parameters
    (:func:`gradvar.measure.gradients.actor_params` order), with A from the V(h) critic for HOPG
    and the V(h, s) critic for SHPG, computed like :func:`agents.a2c.update` computes the
    agent's (same Q estimator, float32, values of the online critics). One forward pass of the
    actor, one backward per estimate through ``torch.autograd.grad``: no ``.grad`` is touched.
    """
    disc = cfg.gamma ** torch.arange(
        batch.horizon, dtype=torch.float32, device=batch.rewards.device
    )
    w = {}
    with torch.no_grad():
        for name, kind in _KINDS.items():
            found = agent.critic_of_kind(kind)
            if found is None:
                raise ValueError(
                    f"the agent has no V({', '.join(kind)}) critic; gradient logging "
                    "needs both V(h) and V(h, s) (shadow_critic=true)"
                )
            values = agent.values(batch, found[0])
            w[name] = disc * advantages(batch, values, cfg)
    mask = batch.mask
    out = {}
    with actor_requires_grad(agent):
        params = unique_actor_parameters(agent)
        logp, _ = agent.log_probs(batch)
        names = list(w)
        for i, name in enumerate(names):
            objective = (w[name] * logp * mask).sum(1).mean()
            grads = torch.autograd.grad(
                objective, params, retain_graph=i + 1 < len(names), allow_unused=True
            )
            out[name] = torch.cat(
                [
                    (torch.zeros_like(p) if g is None else g).reshape(-1)
                    for g, p in zip(grads, params)
                ]
            ).detach()
    return out


def reference_seed(cfg: TrainConfig, update: int) -> int:
    """The side bank's seed for ``update``: a function of (cfg.seed, update) only."""
    ss = np.random.SeedSequence([int(cfg.seed), int(update), _REFERENCE_TAG])
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def reference_gradient(
    agent: Agent, cfg: TrainConfig, update: int
) -> tuple[torch.Tensor, float, EpisodeBatch]:
    """(g_ref, split-half cosine, bank): the mean MC REINFORCE gradient of a fresh side bank.

    The bank is ``cfg.log_gradients_ref_episodes`` episodes of the current policy from an env and
    a generator of their own, both seeded by :func:`reference_seed` (``cfg.seed``, ``update``).
    """
    seed = reference_seed(cfg, update)
    n = cfg.log_gradients_ref_episodes
    env = make_env(cfg, n, seed=seed)
    gen = torch.Generator().manual_seed(seed)
    bank = sample_episodes(env, agent.frozen_policy_step(), agent.initial_hidden(n), gen)
    w = weights(("mc",), WeightInputs(bank, cfg.gamma, {}))
    result = mean_gradient(agent, bank, w)
    return result.mean[0], result.split_half_cosines()[0], bank


class GradientLogger:
    """A :class:`agents.train.TrainHook` writing HOPG/SHPG statistics per update (module doc)."""

    def __init__(self, cfg: TrainConfig):
        if not cfg.shadow_critic:
            raise ConfigError("gradient logging needs shadow_critic=true (both critics are used)")
        if cfg.agent.startswith("state"):
            raise ConfigError(
                "gradient logging compares V(h) and V(h,s): use sym-ac or asym-ac(-ais)"
            )
        if cfg.log_gradients_ref_every < 1:
            raise ConfigError(
                f"log_gradients_ref_every must be >= 1, got {cfg.log_gradients_ref_every}"
            )
        if cfg.log_gradients_ref_episodes < 2:
            raise ConfigError(
                "log_gradients_ref_episodes must be >= 2 (the split-half cosine "
                f"needs two halves), got {cfg.log_gradients_ref_episodes}"
            )
        self.cfg = cfg
        self.log = RowLog("gradients", _EMPTY)

    def row(self, agent: Agent, batch: EpisodeBatch, update: int, env_steps: int) -> dict[str, Any]:
        """The row of one update (computed, not stored)."""
        g = update_gradients(agent, batch, self.cfg)
        nan = math.nan
        row: dict[str, Any] = {
            "update": int(update),
            "env_steps": int(env_steps),
            "agent_critic": agent.critic.kind,
            "hopg_norm": float(torch.linalg.vector_norm(g["hopg"].double())),
            "shpg_norm": float(torch.linalg.vector_norm(g["shpg"].double())),
            "cos_hopg_shpg": cosine(g["hopg"], g["shpg"]),
            "cos_hopg_ref": nan,
            "cos_shpg_ref": nan,
            "ref_norm": nan,
            "ref_split_half_cos": nan,
            "ref_episodes": nan,
        }
        if update % self.cfg.log_gradients_ref_every == 0:
            g_ref, split_half, bank = reference_gradient(agent, self.cfg, update)
            row.update(
                cos_hopg_ref=cosine(g["hopg"], g_ref),
                cos_shpg_ref=cosine(g["shpg"], g_ref),
                ref_norm=float(torch.linalg.vector_norm(g_ref.double())),
                ref_split_half_cos=float(split_half),
                ref_episodes=float(bank.batch_size),
            )
        return row

    # --- the TrainHook protocol ----------------------------------------------------------------

    def before_update(
        self, learner: Learner, batch: EpisodeBatch, update: int, env_steps: int
    ) -> None:
        self.log.append(self.row(learner.agent, batch, update, env_steps))

    def frame(self) -> pd.DataFrame:
        """The rows collected so far (every column present even when there are none)."""
        return self.log.frame()

    def write(self, run_dir: Path, final: bool) -> None:
        self.log.write(Path(run_dir) / FILE_NAME, force=final)

    def state(self) -> dict[str, Any]:
        return self.log.state()

    def restore(self, run_dir: Path, update: int, data: dict[str, Any] | None = None) -> None:
        """Keep the rows of the updates done before the resumed counter ``update``.

        ``agents.train`` resumes with ``counters.update`` = updates done (U) and calls
        ``before_update`` next with U, so the kept rows are those with ``update < U``: the
        prefix and tail checkpoint ``data`` names, or without ``data`` (or from a checkpoint
        older than the tail) those of the file.
        """
        self.log.restore(
            Path(run_dir) / FILE_NAME, data, legacy=lambda frame: frame[frame["update"] < update]
        )


def training_hooks(cfg: TrainConfig) -> tuple[GradientLogger, ...]:
    """The hooks a config asks ``agents.train`` for: the gradient logger when ``log_gradients``
    (the CLI flag, ``--set`` or a config file), none otherwise."""
    return (GradientLogger(cfg),) if cfg.log_gradients else ()


#: Env steps per bin of :func:`binned` (the sweep export's and the figures').
BIN_STEPS = 10_000
#: The columns of the reference rows that :func:`binned` keeps whole.
REFERENCE_COLUMNS = (
    "cos_hopg_ref",
    "cos_shpg_ref",
    "ref_norm",
    "ref_split_half_cos",
    "ref_episodes",
)


def binned(rows: pd.DataFrame, bin_steps: int = BIN_STEPS) -> pd.DataFrame:
    """One run's ``gradients.parquet`` rows, compact enough to keep (a run logs one row per
    update: up to hundreds of thousands).

    ``kind`` "train": one row per bin of ``bin_steps`` env steps (by the updates' env steps
    before their batch; bin k is (k·bin_steps, (k+1)·bin_steps], bin 0 also holding 0):
    ``bin`` its index k, ``env_steps`` the bin's last update's, ``updates`` how many it
    holds, ``hopg_sq`` and ``shpg_sq`` the mean over its updates of ||g_HOPG||² and
    ||g_SHPG||², ``cos_hopg_shpg`` the mean cosine. Mean squared norms, not mean norms:
    E||g||² = ||E g||² + tr Cov, so their ratio is the variance ratio of the updates'
    estimates wherever the noise dominates ||E g||² (a cosine to the reference well below 1
    says it does). ``kind`` "ref": the rows with a reference, whole (``update``,
    ``env_steps`` and :data:`REFERENCE_COLUMNS`). Every row has ``agent_critic``.
    """
    if bin_steps < 1:
        raise ValueError(f"bin_steps must be >= 1, got {bin_steps}")
    steps = rows["env_steps"].to_numpy()
    frame = pd.DataFrame(
        {
            "bin": np.maximum(steps - 1, 0) // bin_steps,
            "env_steps": steps,
            "hopg_sq": rows["hopg_norm"].to_numpy(float) ** 2,
            "shpg_sq": rows["shpg_norm"].to_numpy(float) ** 2,
            "cos_hopg_shpg": rows["cos_hopg_shpg"].to_numpy(float),
            "agent_critic": rows["agent_critic"].to_numpy(),
        }
    )
    grouped = frame.groupby("bin", sort=True)
    train = grouped.agg(
        env_steps=("env_steps", "max"),
        updates=("env_steps", "size"),
        hopg_sq=("hopg_sq", "mean"),
        shpg_sq=("shpg_sq", "mean"),
        cos_hopg_shpg=("cos_hopg_shpg", "mean"),
        agent_critic=("agent_critic", "first"),
    )
    train = train.reset_index().assign(kind="train")
    refs = rows[rows["cos_hopg_ref"].notna()]
    refs = refs[["update", "env_steps", "agent_critic", *REFERENCE_COLUMNS]].assign(kind="ref")
    out = pd.concat([train, refs], ignore_index=True)
    return out[["kind", "env_steps", *[c for c in out if c not in ("kind", "env_steps")]]]
