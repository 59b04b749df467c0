"""Oracle critics: Monte-Carlo values of a frozen policy by restarting the simulator.

For a rollout bank sampled with exact beliefs, :func:`oracle_values` estimates, at every real step
t of every episode i and for every candidate state s of the belief b_t = P(. | h_t),

- Qtilde(s, h_t, a_t): put a fresh copy of the env into s (elapsed steps t), take the action a_t
  the bank actually took, then follow the policy, whose GRU memory starts at the bank's
  ``features[i, t]`` (the memory after reading o_t) and from then on reads (a, o', r) exactly as
  during sampling (``policy_step(prev_action, obs, prev_reward, h)``);
- Vtilde(s, h_t): the same, with the first action drawn from pi(. | h_t);

each the mean discounted return of ``num_rollouts`` independent rollouts. The history values are
the belief averages Q(h_t, a_t) = sum_s b_t(s) Qtilde(s, h_t, a_t) and V(h_t) likewise
(docs/measurement.md, "hopg-oracle / shpg-oracle"), computed from the SAME Qtilde samples as the
state values, so a point-mass belief gives Q(h, a) == Qtilde(s, h, a) bit for bit.

Conventions and choices:

- The episode cap is part of the measured problem. A restarted copy starts with ``elapsed = t``
  and is cut by the run's ``max_episode_steps`` exactly where the sampled episode would have been:
  a cut simply ends the return (no bootstrap). So Qtilde and Vtilde are values of the
  time-limited problem, and they depend on t through the cap (the GRU memory carries no clock).
- Only the first episode after ``set_state`` counts: a copy's return stops at its first end
  (terminated or truncated) and whatever the same-step autoreset started is ignored.
- ``horizon`` k (None: none) also stops every rollout after k steps, dropping the discounted
  rest of its return: each value then misses at most R_max (gamma^k + ... + gamma^(n-1)) of
  it, for rewards bounded by R_max and n the steps left before the cap
  (``gradvar.measure.plan.truncation_bias_bound``). A horizon at or above the steps left
  changes nothing, bit for bit.
- Every starting point of the whole bank, times 2 (Q, V) times ``num_rollouts``, is one job. The
  jobs run on one batched env of ``chunk`` copies (the run's env: same cap and options) as a pool:
  a copy whose rollout ends is refilled with the next job before the next step, so no copy idles
  while jobs remain (with fixed chunks every chunk would last as long as its longest rollout).
  Jobs go in order of increasing t (the longest remaining horizons first, which keeps the
  tail short for capped envs). The Python loop runs over env steps only; starting points,
  episodes and copies are handled as arrays, the policy batched over all running copies.
- Candidate states are the rows of ``belief_support(s_t)`` with b_t(s) > 0, plus the true state
  s_t always (found by matching its row against the support rows; it carries its own belief
  weight, which is > 0 for an exact filter). Weights are the bank's beliefs renormalised over
  the support in float64.
- Car-Flag keeps x, v in float64 internally but the bank stores float32 states: a restart is
  from the float32 rounding (a ~1e-8 relative perturbation of the dynamics).
- Standard errors are sample std (ddof=1) / sqrt(num_rollouts) per starting point (NaN when
  num_rollouts == 1), combined over the support as independent errors. ``q_var_state`` from MC
  values is biased upward by the MC noise; ``q_var_state_noise`` = sum_s b(1 - b) se_s^2 is an
  unbiased estimate of that bias (subtract it for an unbiased state-sampling variance).
- Seeded: the env stream and the torch generator come from ``seed``; the same seed, bank, agent
  and ``chunk`` give identical values (``chunk`` changes the order of random draws).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from agents import LoadedAgent
from agents.device import module_device
from agents.rollout import EpisodeBatch, as_tensor
from agents.train import make_env

__all__ = ["OracleValues", "OracleNoise", "OraclePoints", "oracle_values", "rollout_returns"]


@dataclass
class OraclePoints:
    """The starting points (episode, step, candidate state) with their MC values, all (P,).

    ``support_index`` is the candidate's row in ``belief_support(s_t)``, ``weight`` its belief
    b_t(s) (float64), ``is_true`` whether it is the bank's true state s_t.
    """

    episode: torch.Tensor
    step: torch.Tensor
    support_index: torch.Tensor
    weight: torch.Tensor
    is_true: torch.Tensor
    q: torch.Tensor
    q_se: torch.Tensor
    v: torch.Tensor
    v_se: torch.Tensor

    @property
    def num_points(self) -> int:
        return int(self.episode.shape[0])


@dataclass
class OracleNoise:
    """The split-rollout noise tables of an oracle with R >= 2 rollouts: (B, T) float64.

    The R rollouts of every starting point are split into two independent halves of n1 and
    n2 = R - n1 (n1 = R // 2); each table is c (mean of half 1 - mean of half 2) with
    c = sqrt(n1 n2) / R, aggregated like its oracle table (``q_hist`` over the belief,
    ``q_state`` at the true state). Its error has mean 0 and, point by point, the variance
    sigma^2 / R of the full R-rollout mean's error, independent across points; so an estimator
    weighted by these tables (``hopg-oracle-noise``, ``shpg-oracle-noise``) has the covariance
    that the Monte-Carlo noise adds to its oracle estimator, and tr Cov[oracle] - tr Cov[noise]
    estimates the exact-critic estimator's tr Cov without bias (the split-rollout pair form,
    docs/measurement.md).
    """

    q_state: torch.Tensor
    q_hist: torch.Tensor
    v_state: torch.Tensor
    v_hist: torch.Tensor


@dataclass
class OracleValues:
    """Oracle values of a frozen policy on a bank: (B, T) float64 on the bank's device, zero at
    padded steps (the ``points`` are on CPU).

    - ``q_state``  Qtilde(s_t, h_t, a_t) at the bank's true state;
    - ``q_hist``   Q(h_t, a_t) = sum_s b_t(s) Qtilde(s, h_t, a_t);
    - ``v_state``  Vtilde(s_t, h_t);  ``v_hist`` = sum_s b_t(s) Vtilde(s, h_t);
    - ``q_var_state`` = sum_s b_t(s) (Qtilde(s, h_t, a_t) - Q(h_t, a_t))^2, the state-sampling
      variance SHPG adds over HOPG per sample (with MC values; see ``q_var_state_noise``);
    - ``a_var_state`` = sum_s b_t(s) (Atilde(s, h_t, a_t) - A(h_t, a_t))^2 with Atilde = Qtilde -
      Vtilde and A = Q - V: the same for advantage weights (``psi`` form ``advantage``);
    - ``*_se``: Monte-Carlo standard errors; ``q_var_state_noise``: the expected upward bias of
      ``q_var_state`` from MC noise, sum_s b(1 - b) se_s^2 (``a_var_state_noise`` likewise, with
      the Q and V rollouts' errors added); 0 where b(1 - b) = 0, NaN where the error is unknown
      (one rollout) and the belief is not a point mass.
    """

    q_state: torch.Tensor
    q_hist: torch.Tensor
    v_state: torch.Tensor
    v_hist: torch.Tensor
    q_var_state: torch.Tensor
    q_state_se: torch.Tensor
    q_hist_se: torch.Tensor
    v_state_se: torch.Tensor
    v_hist_se: torch.Tensor
    q_var_state_noise: torch.Tensor
    a_var_state: torch.Tensor
    a_var_state_noise: torch.Tensor
    mask: torch.Tensor
    num_rollouts: int
    gamma: float
    points: OraclePoints
    #: Env steps simulated by all rollouts together (the work done; for throughput figures).
    rollout_steps: int
    #: The split-rollout noise tables (None with one rollout, which has no second half).
    noise: OracleNoise | None = None
    #: Steps after which every rollout was stopped (None: at the episode's end only).
    horizon: int | None = None

    def squared_errors(self, values: torch.Tensor, kind: str) -> torch.Tensor:
        """(B, T) per-step (values - V_exact)^2 for V(h) (``kind`` "h") or V(s, h) ("hs"),
        unbiased for the exact values: with R >= 2 rollouts split into independent halves of
        means V1, V2, E[(v - V1)(v - V2)] = (v - V_exact)^2; with one rollout the plain
        (v - V)^2, which the Monte-Carlo noise inflates by its variance."""
        target = self.v_hist if kind == "h" else self.v_state
        err = values.double() - target
        if self.noise is None:
            return err**2
        table = self.noise.v_hist if kind == "h" else self.noise.v_state
        # the table is c (V1 - V2) with c = sqrt(n1 n2) / R, and V = (n1 V1 + n2 V2) / R
        r = self.num_rollouts
        n1 = r // 2
        n2 = r - n1
        gap = table / (math.sqrt(n1 * n2) / r)
        return (err - n2 / r * gap) * (err + n1 / r * gap)

    @property
    def adv_state(self) -> torch.Tensor:
        """Qtilde(s_t, h_t, a_t) - Vtilde(s_t, h_t)."""
        return self.q_state - self.v_state

    @property
    def adv_hist(self) -> torch.Tensor:
        """Q(h_t, a_t) - V(h_t)."""
        return self.q_hist - self.v_hist


#: js (job indices, int64 array) -> (start states, elapsed steps, GRU memories (n, H),
#: first actions (int64, -1 = sample from the policy))
JobInfo = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, torch.Tensor, np.ndarray]]


class _RolloutPool:
    """The env copies of :func:`rollout_returns`: the job each copy runs (-1: free), that job's
    return, discount and steps so far, and the policy's memory and last inputs per copy."""

    def __init__(self, loaded: LoadedAgent, n: int, seed: int):
        self.agent = loaded.agent
        self.device = module_device(self.agent)
        self.env = make_env(loaded.config, n, seed=seed, belief=False)
        obs_np, _ = self.env.reset(seed=seed)
        self.gen = torch.Generator().manual_seed(seed)
        self.n = n
        self.steps = np.zeros(n, dtype=np.int64)
        self.slot_job = np.full(n, -1, dtype=np.int64)
        self.first = np.zeros(n, dtype=bool)
        self.forced = np.full(n, -1, dtype=np.int64)
        self.ret = np.zeros(n)
        self.disc = np.ones(n)
        self.h = self.agent.initial_hidden(n)
        self.prev_a = torch.zeros(n, dtype=torch.long, device=self.device)
        self.prev_r = torch.zeros(n, device=self.device)
        self.obs = as_tensor(obs_np, device=self.device)
        self.actions = np.zeros(n, dtype=np.int64)

    def start(self, take: np.ndarray, jobs: np.ndarray, job_info: JobInfo) -> None:
        """Start ``jobs`` on the free copies ``take``, one each."""
        states, elapsed, memories, first_actions = job_info(jobs)
        self.env.set_state(states, elapsed, idx=take)
        self.slot_job[take] = jobs
        self.first[take] = True
        self.forced[take] = first_actions
        self.ret[take] = 0.0
        self.disc[take] = 1.0
        self.steps[take] = 0
        self.h[torch.from_numpy(take)] = memories.to(self.h.dtype)

    def _sample(self, logits: torch.Tensor) -> np.ndarray:
        # on CPU, where the generator is: the same random stream whatever the policy's device
        probs = torch.softmax(logits, -1).cpu()
        return torch.multinomial(probs, 1, generator=self.gen)[:, 0].numpy()

    def choose_actions(self, active: np.ndarray) -> None:
        """Set every active copy's action: a starting job's forced first action, or one
        sampled from the policy (0 on free copies)."""
        actions, h = self.actions, self.h
        actions[:] = 0
        # First step of a job: its memory already holds o_t, so no GRU step; pi(. | h_t) directly.
        starting = np.flatnonzero(self.first)
        chosen = self.forced[starting]
        actions[starting] = chosen
        to_sample = starting[chosen < 0]
        if to_sample.size:
            actions[to_sample] = self._sample(self.agent.policy(h[torch.from_numpy(to_sample)]))
        running = np.flatnonzero(active & ~self.first)
        if running.size == self.n:  # the common case: every copy mid-rollout, no gathers needed
            logits, self.h = self.agent.policy_step(self.prev_a, self.obs, self.prev_r, h)
            actions[:] = self._sample(logits)
        elif running.size:
            idx = torch.from_numpy(running)
            logits, h_next = self.agent.policy_step(
                self.prev_a[idx], self.obs[idx], self.prev_r[idx], h[idx]
            )
            h[idx] = h_next
            actions[running] = self._sample(logits)

    def step(self, active: np.ndarray, gamma: float, horizon: int | None) -> np.ndarray:
        """One env step of every copy with the chosen actions; the active copies whose job
        ended (terminated, truncated, or at ``horizon`` steps), with their jobs still set."""
        obs_np, rewards, terminated, truncated, _ = self.env.step(self.actions)
        self.ret[active] += self.disc[active] * rewards[active]
        self.disc[active] *= gamma
        self.steps[active] += 1
        ended = active & (terminated | truncated)
        if horizon is not None:
            ended |= active & (self.steps >= horizon)
        self.first[:] = False
        self.prev_a = torch.from_numpy(self.actions.copy()).to(self.device)
        self.prev_r = torch.from_numpy(rewards.astype(np.float32)).to(self.device)
        self.obs = as_tensor(obs_np, device=self.device)
        return ended


@torch.no_grad()
def rollout_returns(
    loaded: LoadedAgent,
    num_jobs: int,
    job_info: JobInfo,
    gamma: float,
    seed: int,
    chunk: int = 4096,
    horizon: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Discounted return and length of the first episode of every job, both (num_jobs,).

    Each job restarts an env copy in its state after its elapsed steps, takes its first action
    (or samples it from the policy head on its memory), then follows the policy. Copies run as
    a refilled pool of ``min(chunk, num_jobs)``; jobs are started in index order. ``horizon``
    (None: none) ends a job's return after that many steps. ``progress`` is called after every
    env step with the steps simulated so far (all copies together).
    """
    if num_jobs == 0:
        return np.zeros(0), np.zeros(0, dtype=np.int64)
    pool = _RolloutPool(loaded, int(min(chunk, num_jobs)), seed)
    out = np.full(num_jobs, np.nan)
    lengths = np.zeros(num_jobs, dtype=np.int64)
    next_job = 0
    done_steps = 0
    while True:
        free = np.flatnonzero(pool.slot_job < 0)
        if free.size and next_job < num_jobs:
            take = free[: num_jobs - next_job]
            jobs = np.arange(next_job, next_job + take.size)
            next_job += take.size
            pool.start(take, jobs, job_info)
        active = pool.slot_job >= 0
        if not active.any():
            break
        pool.choose_actions(active)
        ended = pool.step(active, gamma, horizon)
        if progress is not None:
            done_steps += int(active.sum())
            progress(done_steps)
        out[pool.slot_job[ended]] = pool.ret[ended]
        lengths[pool.slot_job[ended]] = pool.steps[ended]
        pool.slot_job[ended] = -1
    return out, lengths


def _starting_points(env, batch: EpisodeBatch) -> dict[str, np.ndarray]:
    """Every (episode, step < T_i, candidate state) of the bank, ordered by step, then episode."""
    if batch.beliefs is None:
        raise ValueError("oracle_values needs a bank sampled with belief=True")
    states = batch.states.cpu().numpy()
    beliefs = batch.beliefs.double().cpu().numpy()
    steps = np.arange(batch.horizon)
    valid = steps[None, :] < batch.lengths.cpu().numpy()[:, None]
    ep, st = np.nonzero(valid)
    order = np.lexsort((ep, st))
    ep, st = ep[order], st[order]
    cols: dict[str, list] = {
        k: [] for k in ("episode", "step", "support_index", "weight", "is_true", "state")
    }
    # Preprocessing only: one belief_support call per (episode, step); the rollouts are batched.
    for i, t in zip(ep.tolist(), st.tolist()):
        state = states[i, t]
        support = np.asarray(env.belief_support(state))
        b = beliefs[i, t]
        if support.shape[0] != b.shape[0]:
            raise ValueError(
                f"belief has {b.shape[0]} entries but belief_support gives "
                f"{support.shape[0]} states (episode {i}, step {t})"
            )
        match = (support.reshape(len(support), -1) == state.reshape(1, -1)).all(axis=1)
        if match.sum() != 1:
            raise ValueError(
                f"the true state matches {int(match.sum())} rows of its belief "
                f"support (episode {i}, step {t})"
            )
        keep = np.flatnonzero((b > 0) | match)
        total = b.sum()
        cols["episode"].append(np.full(keep.size, i))
        cols["step"].append(np.full(keep.size, t))
        cols["support_index"].append(keep)
        cols["weight"].append(b[keep] / total)
        cols["is_true"].append(match[keep])
        cols["state"].append(support[keep])
    if not cols["episode"]:
        shape = (0,) + tuple(env.single_state_space.shape)
        return {
            "episode": np.zeros(0, np.int64),
            "step": np.zeros(0, np.int64),
            "support_index": np.zeros(0, np.int64),
            "weight": np.zeros(0),
            "is_true": np.zeros(0, bool),
            "state": np.zeros(shape, states.dtype),
        }
    return {k: np.concatenate(v) for k, v in cols.items()}


def _mean_se(returns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row means and standard errors of (P, R) returns."""
    R = returns.shape[1]
    mean = returns.mean(axis=1)
    if R < 2:
        return mean, np.full(mean.shape, np.nan)
    return mean, returns.std(axis=1, ddof=1) / math.sqrt(R)


@dataclass
class _BankTables:
    """Turns per-point values into (B, T) tables of the bank: summed over a step's candidate
    states, or taken at its true state (zero at padded steps)."""

    flat: np.ndarray  # (P,) the point's step as episode * T + step
    is_true: np.ndarray  # (P,) bool
    shape: tuple[int, int]
    device: torch.device

    def summed(self, values: np.ndarray) -> np.ndarray:
        """(B * T,) per step, the sum of ``values`` over its candidate states."""
        out = np.zeros(self.shape[0] * self.shape[1])
        np.add.at(out, self.flat, values)
        return out

    def at_true(self, values: np.ndarray) -> np.ndarray:
        """(B * T,) per step, ``values`` at its true state."""
        out = np.zeros(self.shape[0] * self.shape[1])
        out[self.flat[self.is_true]] = values[self.is_true]
        return out

    def table(self, x: np.ndarray) -> torch.Tensor:
        """(B, T) on the bank's device, as the weights need it."""
        return torch.from_numpy(x.reshape(self.shape)).to(self.device)


def _point_returns(
    loaded: LoadedAgent,
    batch: EpisodeBatch,
    pts: dict[str, np.ndarray],
    num_rollouts: int,
    gamma: float,
    seed: int,
    chunk: int,
    horizon: int | None,
    progress: Callable[[int], None] | None,
) -> tuple[np.ndarray, np.ndarray]:
    """(P, 2, R) returns, Q (forced a_t) then V (sampled first action), and every job's length."""
    R = num_rollouts
    features = loaded.agent.features(batch)  # (B, T+1, H): memory of h_t after reading o_t
    memories = features[torch.from_numpy(pts["episode"]), torch.from_numpy(pts["step"])]
    taken = batch.actions.cpu().numpy()[pts["episode"], pts["step"]].astype(np.int64)

    # Job j: point j // (2R), kind (j // R) % 2 (0 = Q: forced a_t, 1 = V: sampled), copy j % R.
    def job_info(jobs: np.ndarray):
        p = jobs // (2 * R)
        is_v = (jobs // R) % 2 == 1
        first_actions = np.where(is_v, -1, taken[p])
        return pts["state"][p], pts["step"][p], memories[torch.from_numpy(p)], first_actions

    P = pts["episode"].shape[0]
    returns, lengths = rollout_returns(
        loaded, P * 2 * R, job_info, gamma, seed, chunk, horizon, progress
    )
    return returns.reshape(P, 2, R), lengths


def _split_noise(returns: np.ndarray, w: np.ndarray, tables: _BankTables) -> OracleNoise | None:
    """The split-rollout noise tables of (P, 2, R) returns (None with one rollout)."""
    R = returns.shape[2]
    if R < 2:
        return None
    n1 = R // 2
    c = math.sqrt(n1 * (R - n1)) / R
    q_half = c * (returns[:, 0, :n1].mean(axis=1) - returns[:, 0, n1:].mean(axis=1))
    v_half = c * (returns[:, 1, :n1].mean(axis=1) - returns[:, 1, n1:].mean(axis=1))
    return OracleNoise(
        q_state=tables.table(tables.at_true(q_half)),
        q_hist=tables.table(tables.summed(w * q_half)),
        v_state=tables.table(tables.at_true(v_half)),
        v_hist=tables.table(tables.summed(w * v_half)),
    )


@torch.no_grad()
def oracle_values(
    loaded: LoadedAgent,
    batch: EpisodeBatch,
    num_rollouts: int,
    seed: int,
    gamma: float | None = None,
    chunk: int = 4096,
    horizon: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> OracleValues:
    """Monte-Carlo oracle values Qtilde, Vtilde, Q, V of the frozen policy on ``batch``.

    ``batch`` must come from ``loaded``'s policy, sampled with ``belief=True`` (see the module
    docstring for the conventions). ``gamma`` defaults to the run's training discount.
    ``horizon`` (None: none) stops every rollout after that many steps; ``progress`` is called
    with the rollout steps simulated so far (see :func:`rollout_returns`).
    """
    if num_rollouts < 1:
        raise ValueError(f"num_rollouts must be >= 1, got {num_rollouts}")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    if horizon is not None and horizon < 1:
        raise ValueError(f"horizon must be >= 1 or None, got {horizon}")
    gamma = float(loaded.config.gamma if gamma is None else gamma)
    R = int(num_rollouts)
    probe = make_env(loaded.config, 1, seed=0, belief=False)
    pts = _starting_points(probe, batch)
    returns, lengths = _point_returns(loaded, batch, pts, R, gamma, seed, chunk, horizon, progress)
    q, q_se = _mean_se(returns[:, 0])
    v, v_se = _mean_se(returns[:, 1])

    ep, st, w = pts["episode"], pts["step"], pts["weight"]
    T = batch.horizon
    flat = ep * T + st
    tables = _BankTables(flat, pts["is_true"], (batch.batch_size, T), batch.lengths.device)
    q_hist = tables.summed(w * q)
    v_hist = tables.summed(w * v)
    q_var = tables.summed(w * (q - q_hist[flat]) ** 2)
    q_hist_se = np.sqrt(tables.summed(w**2 * q_se**2))
    v_hist_se = np.sqrt(tables.summed(w**2 * v_se**2))
    a_var = tables.summed(w * ((q - v) - (q_hist - v_hist)[flat]) ** 2)
    spread = w * (1.0 - w)

    def noise_of(se_sq: np.ndarray) -> np.ndarray:  # 0 * an unknown error is 0, not NaN
        return tables.summed(np.where(spread > 0, spread * se_sq, 0.0))

    table = tables.table
    points = OraclePoints(
        episode=torch.from_numpy(ep.astype(np.int64)),
        step=torch.from_numpy(st.astype(np.int64)),
        support_index=torch.from_numpy(pts["support_index"].astype(np.int64)),
        weight=torch.from_numpy(w),
        is_true=torch.from_numpy(pts["is_true"]),
        q=torch.from_numpy(q),
        q_se=torch.from_numpy(q_se),
        v=torch.from_numpy(v),
        v_se=torch.from_numpy(v_se),
    )
    return OracleValues(
        q_state=table(tables.at_true(q)),
        q_hist=table(q_hist),
        v_state=table(tables.at_true(v)),
        v_hist=table(v_hist),
        q_var_state=table(q_var),
        q_state_se=table(tables.at_true(q_se)),
        q_hist_se=table(q_hist_se),
        v_state_se=table(tables.at_true(v_se)),
        v_hist_se=table(v_hist_se),
        q_var_state_noise=table(noise_of(q_se**2)),
        a_var_state=table(a_var),
        a_var_state_noise=table(noise_of(q_se**2 + v_se**2)),
        mask=batch.mask.double(),
        num_rollouts=R,
        gamma=gamma,
        points=points,
        rollout_steps=int(lengths.sum()),
        noise=_split_noise(returns, w, tables),
        horizon=horizon,
    )
