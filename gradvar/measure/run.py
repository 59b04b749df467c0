"""The measurement: for frozen checkpoints, every estimator's minibatch gradients against a
reference, the variance decomposition and the verdict.

Per checkpoint:
1. critics: V(h), V(h, s), V(s) fitted afresh on the same on-policy data with the same budget
   (default), or the run's own critic and shadow critic;
2. a reference bank (``ref_episodes``, disjoint from everything else) gives g_ref, the mean of an
   unbiased estimator (``ref_estimator``), and its split-half cosine;
3. a measurement bank (``draws`` x the largest minibatch), sampled with exact beliefs, gets
   oracle values (Monte-Carlo continuations from set states) and critic values;
4. one pass of the batched gradient engine streams per-unit gradients of every estimator into
   minibatch draws for every M and into streaming statistics (no N x P matrix is stored).
The unit is the episode (the i.i.d. unit) or, with ``unit="transitions"``, single transitions
(the paper's formula; g_ref is then the per-transition mean): i.i.d. draws of the policy's
transitions, one from each of ``draws`` x the largest M episodes (:func:`transition_bank`), so
that the draws are independent and every interval over them holds.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterator
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pandas as pd
import torch

import agents
from agents import LoadedAgent
from agents.critics import Critic
from agents.io import atomic_write_parquet, atomic_write_text, package_version, source_commit
from agents.rollout import EpisodeBatch
from gradvar.choices import CHECKPOINT_WORDS, split_list
from gradvar.measure.config import MeasureConfig, MeasureError
from gradvar.measure.critic_fit import fit_critics
from gradvar.measure.estimators import (
    AUXILIARY,
    NOISE_OF,
    WeightInputs,
    needed_critics,
    needs_oracle,
    weights,
)
from gradvar.measure.gradients import mean_gradient, minibatch_estimates, per_episode_gradients
from gradvar.measure.oracle import oracle_values
from gradvar.measure.reference import ReferenceBudget, stream_reference
from gradvar.measure.stats import (
    StreamingEstimates,
    bootstrap_ci,
    paired_difference,
    ratio_of_means,
)
from gradvar.measure.verdict import verdict


def _critic_values(critics: dict[str, Critic], batch: EpisodeBatch) -> dict[str, torch.Tensor]:
    with torch.no_grad():
        return {k: c(batch).double() for k, c in critics.items()}


def _run_critics(loaded: LoadedAgent, kinds: tuple[str, ...]) -> dict[str, Critic]:
    found = {}
    for kind in kinds:
        hit = loaded.agent.critic_of_kind(kind)
        if hit is None:
            raise MeasureError(
                f"the run ({loaded.config.agent}) has no critic of kind {kind!r}; train with "
                "--shadow-critic, drop the estimators that need it, or use critics=fitted"
            )
        which, crit = hit
        shared = crit.history is None and "h" in kind
        found[kind] = _SharedFeatures(loaded.agent, which) if shared else crit
    return found


class _SharedFeatures(torch.nn.Module):
    """A run critic that reads the actor's shared encoder, callable on a batch alone."""

    def __init__(self, agent, which: str):
        super().__init__()
        self.agent, self.which = agent, which

    def forward(self, batch: EpisodeBatch) -> torch.Tensor:
        return self.agent.values(batch, self.which)


#: Tags the transition bank's keep-and-step stream apart from every env's and policy's seed.
_KEEP_STREAM = 0x6B656570


def transition_bank(
    loaded: LoadedAgent, n: int, pool_size: int, seed: int, belief: bool
) -> tuple[EpisodeBatch, np.ndarray]:
    """``n`` episodes and one step of each: i.i.d. draws of the policy's transitions.

    A transition drawn uniformly from all the transitions the policy makes comes from an episode
    of length L with probability proportional to L. So episodes of a pool are kept with
    probability L / (the pool's longest) and one step of each kept one is drawn uniformly: the
    kept steps are i.i.d. from that distribution, and no two share an episode, so minibatches
    of M of them are independent, like episode minibatches (transitions of one episode are
    correlated: drawn several per episode, the draws would share episodes and every interval
    over draws would be too narrow). A pool with too few kept episodes is replaced by a larger
    one with the next seed.
    """
    # its own stream: seeded like the pools' envs (default_rng(seed)), the uniform that keeps
    # an episode would be the one that drew its start state, and keeping would depend on it
    rng = np.random.default_rng(np.random.SeedSequence([seed, _KEEP_STREAM]))
    for attempt in range(20):
        pool = loaded.sample(pool_size, seed=seed + attempt, belief=belief)
        lengths = pool.lengths.numpy()
        kept = np.flatnonzero(rng.random(len(lengths)) * lengths.max() < lengths)
        if len(kept) >= n:
            kept = kept[:n]
            steps = np.minimum((rng.random(n) * lengths[kept]).astype(np.int64), lengths[kept] - 1)
            return pool.select(torch.from_numpy(kept)), steps
        pool_size = int(math.ceil(1.5 * pool_size * n / max(len(kept), 1)))
    raise MeasureError(f"could not draw {n} transitions from pools of up to {pool_size} episodes")


def _transition_stream(
    agent, bank: EpisodeBatch, w: torch.Tensor, steps: np.ndarray, block: int = 256
) -> Iterator[torch.Tensor]:
    """Per-transition gradients (E, b, P): step ``steps[i]`` of episode i, in bank order."""
    for start in range(0, len(steps), block):
        ep = torch.arange(start, min(start + block, len(steps)))
        t = torch.from_numpy(steps[start : start + block])
        sub = bank.select(ep)
        one_hot = torch.zeros(w.shape[0], len(ep), sub.horizon)
        one_hot[:, torch.arange(len(ep)), t] = w[:, ep, t]
        yield from per_episode_gradients(agent, sub, one_hot)


def _strip_states(batch: EpisodeBatch) -> EpisodeBatch:
    """The bank without states and beliefs (the score function needs neither)."""
    return replace(batch, states=torch.zeros(batch.states.shape[:2]), beliefs=None)


class Streams(NamedTuple):
    """The seeds of one checkpoint's measurement, one per random stream."""

    fit: int
    """Initialisation and fitting data of the fitted critics."""
    reference: int
    """The reference bank."""
    bank: int
    """The measurement bank."""
    rollouts: int
    """The oracle's Monte-Carlo rollouts."""


def measurement_streams(seed: int, loaded: LoadedAgent) -> Streams:
    """The streams of a measurement with ``seed`` of the checkpoint ``loaded``.

    They derive from the measurement seed, the run's own seed and the checkpoint's env steps,
    so that two runs measured at the same step count (every Cleaner run, whose episodes all
    last 200 steps) are independent replicates: no shared banks, critic initialisations or
    fitting data, and intervals over seeds hold. One checkpoint measured twice with one seed
    gets the same streams.
    """
    entropy = [int(seed), int(loaded.config.seed), int(loaded.env_steps)]
    return Streams(*(int(s) for s in np.random.SeedSequence(entropy).generate_state(4)))


def measure_checkpoint(loaded: LoadedAgent, mc: MeasureConfig) -> dict[str, Any]:
    """All results of one frozen policy: summary rows, per-draw rows, decomposition, verdict."""
    mc.validate()
    cfg = loaded.config
    agent = loaded.agent
    names = tuple(mc.estimators)
    if needs_oracle(names):
        names += ("diff-oracle", "state-sampling")
        if mc.oracle_rollouts >= 2:  # one rollout has no error estimate
            names += ("state-sampling-noise",)
            # the split-rollout noise of each oracle estimator (its tr Cov is subtracted)
            names += tuple(NOISE_OF[e] for e in mc.estimators if e in NOISE_OF)
    kinds = needed_critics(names)
    for est in ("hopg", "shpg"):
        if est in mc.estimators and "hopg-oracle" in mc.estimators:
            names += (f"{est}-critic-error",)
    # the reference's own noise is its estimator's per-episode variance: streamed at M = 1 and
    # not reported when it is not among the estimators asked for
    hidden_ref = mc.unit == "episodes" and mc.ref_estimator not in names
    if hidden_ref:
        names += (mc.ref_estimator,)
    fit_seed, ref_seed, bank_seed, roll_seed = measurement_streams(mc.seed, loaded)

    critics = (
        fit_critics(loaded, kinds, mc.fit, fit_seed)
        if mc.critics == "fitted"
        else _run_critics(loaded, kinds)
    )
    q_est = mc.q_estimator or cfg.q_estimator

    def inputs(bank: EpisodeBatch, oracle=None) -> WeightInputs:
        return WeightInputs(
            bank, cfg.gamma, _critic_values(critics, bank), oracle, q_est, cfg.td_n, cfg.td_lambda
        )

    # reference gradient on its own bank, or streamed until it resolves G
    ref_n = mc.ref_episodes or 100 * mc.max_batch
    started = time.perf_counter()
    if mc.ref_target is not None:
        budget = ReferenceBudget(
            target=mc.ref_target,
            max_episodes=mc.ref_max_episodes,
            max_seconds=mc.ref_max_seconds,
            min_episodes=min(ref_n, mc.ref_max_episodes),
        )
        ref_critics = {k: critics[k] for k in needed_critics((mc.ref_estimator,))}

        def weigh(chunk: EpisodeBatch) -> torch.Tensor:
            values = _critic_values(ref_critics, chunk)  # only the critics its weights read
            chunk_inputs = WeightInputs(
                chunk, cfg.gamma, values, None, q_est, cfg.td_n, cfg.td_lambda
            )
            return weights((mc.ref_estimator,), chunk_inputs, mc.form)

        streamed = stream_reference(loaded, weigh, budget, ref_seed)
        ref_n, g_ref, split_half = streamed.episodes, streamed.mean, streamed.split_half_cos
        resolved, to_resolve = streamed.resolved, streamed.episodes_to_resolve(mc.ref_target)
    else:
        ref_bank = loaded.sample(ref_n, seed=ref_seed, belief=needs_oracle((mc.ref_estimator,)))
        ref_oracle = (
            oracle_values(loaded, ref_bank, mc.oracle_rollouts, roll_seed + 1)
            if needs_oracle((mc.ref_estimator,))
            else None
        )
        ref_w = weights((mc.ref_estimator,), inputs(ref_bank, ref_oracle), mc.form)
        ref = mean_gradient(agent, _strip_states(ref_bank), ref_w)
        g_ref = ref.mean[0].double()
        split_half = ref.split_half_cosines()[0]
        resolved, to_resolve = split_half >= 0.99, None
        if mc.unit == "transitions":
            g_ref = g_ref * ref_n / ref_bank.num_steps  # the per-transition mean
    ref_seconds = time.perf_counter() - started

    # measurement bank: draws x max M units
    bank_n = mc.draws * mc.max_batch
    if mc.unit == "episodes":
        bank = loaded.sample(bank_n, seed=bank_seed, belief=needs_oracle(names))
    else:  # a pool big enough that about 1.2 bank_n episodes are kept (see transition_bank)
        longest = int(ref_bank.lengths.max())
        pool = int(math.ceil(1.2 * bank_n * longest * ref_n / max(ref_bank.num_steps, 1))) + 8
        bank, steps_drawn = transition_bank(loaded, bank_n, pool, bank_seed, needs_oracle(names))
    oracle = (
        oracle_values(loaded, bank, mc.oracle_rollouts, roll_seed) if needs_oracle(names) else None
    )
    w = weights(names, inputs(bank, oracle), mc.form)
    bare = _strip_states(bank)
    stream = (
        per_episode_gradients(agent, bare, w)
        if mc.unit == "episodes"
        else _transition_stream(agent, bare, w, steps_drawn)
    )
    sinks = {}
    for e in names:
        for m in mc.batch_sizes:
            if (e in AUXILIARY or (hidden_ref and e == mc.ref_estimator)) and m != 1:
                continue
            sinks[(e, m)] = StreamingEstimates(g_ref, m)
    minibatch_estimates(stream, list(mc.batch_sizes), sinks, estimators=names)
    ref_sink = sinks.pop((mc.ref_estimator, 1)) if hidden_ref else None

    # the reference's own noise tr Cov(g_ref)
    ref_noise = None
    if mc.unit == "episodes":
        # its estimator's per-episode variance on the measurement bank, over ref_n
        sink = ref_sink if ref_sink is not None else sinks[(mc.ref_estimator, 1)]
        ref_noise = sink.trace_cov / ref_n
    elif mc.unit == "transitions":
        # g_ref = sum of ref_n episode gradients / the bank's steps, so tr Cov(g_ref) =
        # ref_n tr Sigma_episode / steps^2; per-transition variances would miss the correlation
        # within episodes. tr Sigma_episode from the half means: E||h1 - h2||^2 = tr Sigma
        # (1/n1 + 1/n2)
        n1 = ref_n // 2
        d = (ref.half1[0] - ref.half2[0]).double()
        tr_sigma = float(d @ d) / (1 / n1 + 1 / (ref_n - n1))
        ref_noise = ref_n * tr_sigma / ref_bank.num_steps**2
    if ref_noise is not None:
        for s in sinks.values():
            s.ref_trace_cov = ref_noise

    steps = loaded.env_steps
    rows, draw_rows = [], []
    for (e, m), s in sinks.items():
        if e in AUXILIARY:
            continue
        summ = s.summary(confidence=mc.confidence, n_boot=mc.n_boot, seed=mc.seed)
        # an oracle estimator's tr Cov with its Monte-Carlo noise removed (the pair form; the
        # noise's per-unit tr Cov over m, as every unit's); NaN without the noise weighting
        noise = sinks.get((NOISE_OF.get(e), 1))
        noise_cov = noise.trace_cov / m if noise is not None else math.nan
        rows.append(
            {
                "checkpoint_steps": steps,
                "estimator": e,
                "batch_size": m,
                "unit": mc.unit,
                "form": mc.form,
                **summ,
                "trace_cov_noise": noise_cov,
                "trace_cov_exact": summ["trace_cov"] - noise_cov,
                "ref_split_half_cos": split_half,
            }
        )
        draw_rows.append(
            pd.DataFrame(
                {
                    "checkpoint_steps": steps,
                    "estimator": e,
                    "batch_size": m,
                    "draw": np.arange(s.n_draws),
                    "sq_norm": s.sq_norms,
                    "cos_ref": s.cos_ref_values,
                    "rel_error": s.rel_error_values,
                }
            )
        )
    summary = pd.DataFrame(rows)
    decomposition = _decomposition(sinks, oracle, critics, bank, inputs(bank, oracle), mc, steps)
    result = {
        "summary": summary,
        "estimates": pd.concat(draw_rows, ignore_index=True),
        "decomposition": decomposition,
        "meta": {
            "checkpoint_steps": steps,
            "checkpoint": str(loaded.path),
            "bank_episodes": bank_n,
            "bank_units": bank_n,
            "ref_episodes": ref_n,
            "ref_split_half_cos": split_half,
            "ref_bank_too_small": not resolved,
            "reference": {
                "episodes": ref_n,
                "seconds": ref_seconds,
                "split_half_cos": split_half,
                "resolved": bool(resolved),
                "episodes_to_resolve": to_resolve,
            },
            # the transition bank keeps long episodes more often: these are the policy's,
            # from i.i.d. episodes
            "mean_episode_length": (
                bank.num_steps / bank_n if mc.unit == "episodes" else ref_bank.num_steps / ref_n
            ),
            "bank_return_mean": float(
                (bank if mc.unit == "episodes" else ref_bank).returns().mean()
            ),
            "oracle_rollout_steps": oracle.rollout_steps if oracle is not None else 0,
        },
    }
    result["verdict"] = verdict(sinks, result["meta"], decomposition, mc)
    return result


def _sq_mean_ci(sink: StreamingEstimates, mc: MeasureConfig) -> tuple[float, float, float]:
    ci = bootstrap_ci(sink.sq_norms, confidence=mc.confidence, seed=mc.seed, n_resamples=mc.n_boot)
    return ci.estimate, ci.lo, ci.hi


def _decomposition(
    sinks, oracle, critics, bank: EpisodeBatch, inputs: WeightInputs, mc: MeasureConfig, steps: int
) -> pd.DataFrame:
    """Var[shpg-oracle] - Var[hopg-oracle] against its terms; critic errors."""
    rows = []

    def row(term: str, est: float, lo: float, hi: float, note: str) -> None:
        rows.append(
            {
                "checkpoint_steps": steps,
                "unit": mc.unit,
                "term": term,
                "value": est,
                "lo": lo,
                "hi": hi,
                "note": note,
            }
        )

    if ("shpg-oracle", 1) in sinks and ("hopg-oracle", 1) in sinks:
        gap = paired_difference(
            sinks[("shpg-oracle", 1)],
            sinks[("hopg-oracle", 1)],
            "trace_cov",
            confidence=mc.confidence,
            seed=mc.seed,
            n_boot=mc.n_boot,
        )
        row(
            "oracle_variance_gap",
            gap["mean"],
            gap["lo"],
            gap["hi"],
            "Var[shpg-oracle] - Var[hopg-oracle] per unit (M = 1)",
        )
        row(
            "shpg_minus_hopg_sq",
            *_sq_mean_ci(sinks[("diff-oracle", 1)], mc),
            "E||g_S - g_H||^2: the gap when the cross term vanishes (transitions)",
        )
        row(
            "state_sampling_term",
            *_sq_mean_ci(sinks[("state-sampling", 1)], mc),
            "E[||gamma^t grad log pi||^2 Var_{s|h} Qtilde] (exact per transition)"
            if mc.unit == "transitions"
            else "E||sum_t gamma^t grad log pi sqrt(Var_{s|h} Qtilde)||^2 (episode units: "
            "not the gap; see shpg_minus_hopg_sq and the cross term)",
        )
        if ("state-sampling-noise", 1) in sinks:
            row(
                "oracle_noise_term",
                *_sq_mean_ci(sinks[("state-sampling-noise", 1)], mc),
                "the Monte-Carlo noise of the oracle values, E[||gamma^t grad log pi||^2 "
                "sum_s b(1-b) se_s^2], expected in both oracle_variance_gap and "
                "state_sampling_term: subtract it for exact-critic values",
            )
        if mc.unit == "episodes":
            d = rows[1]["value"]
            row(
                "cross_term",
                gap["mean"] - d,
                math.nan,
                math.nan,
                "gap - E||g_S - g_H||^2 = 2 Cov(g_H, g_S - g_H): nonzero per episode because "
                "later histories depend on s_t",
            )
    for est in ("hopg", "shpg"):
        key = (f"{est}-critic-error", 1)
        if key in sinks:
            row(
                f"{est}_critic_error",
                *_sq_mean_ci(sinks[key], mc),
                f"E||g_{est} - g_{est}-oracle||^2 per unit (learned critic vs oracle)",
            )
    if oracle is not None:
        mask = bank.mask.bool()
        targets = {"h": oracle.v_hist, "hs": oracle.v_state}
        for kind, target in targets.items():
            if kind in inputs.values:
                err = torch.where(mask, inputs.values[kind][:, : bank.horizon] - target, 0.0)
                # the steps of an episode are correlated: the episodes (their sums of squared
                # errors and their lengths) are what is resampled
                per_episode = np.stack([(err**2).sum(1).numpy(), mask.sum(1).numpy()])
                ci = bootstrap_ci(
                    per_episode.astype(np.float64),
                    ratio_of_means,
                    confidence=mc.confidence,
                    seed=mc.seed,
                    n_resamples=mc.n_boot,
                )
                row(
                    f"critic_value_mse_{kind}",
                    ci.estimate,
                    ci.lo,
                    ci.hi,
                    f"mean (V_{kind} - oracle V)^2 over the bank's steps (CI over episodes)",
                )
    return pd.DataFrame(rows)


def checkpoint_paths(run_dir: Path, which: str) -> list[Path]:
    """Resolve ``final``, ``early,mid,final``, ``start`` or explicit env steps to files."""
    kept = agents.list_checkpoints(run_dir)
    if not kept:
        raise MeasureError(f"{run_dir} has no kept checkpoints (checkpoints/step_*.pt)")
    named = {
        "start": kept[0],
        "early": kept[min(1, len(kept) - 1)],
        "mid": kept[len(kept) // 2],
        "final": kept[-1],
    }
    out = []
    for token in split_list(which):
        if token in named:
            out.append(named[token][1])
        elif token.isdigit():
            match = [p for s, p in kept if s == int(token)]
            if not match:
                raise MeasureError(
                    f"no checkpoint at {token} steps; kept: {', '.join(str(s) for s, _ in kept)}"
                )
            out.append(match[0])
        else:
            raise MeasureError(
                f"unknown checkpoint {token!r}; use {', '.join(CHECKPOINT_WORDS)} or env steps"
            )
    return list(dict.fromkeys(out))


def check_out(out: Path, force: bool) -> None:
    """Refuse to overwrite finished results silently."""
    if (Path(out) / "verdict.json").exists() and not force:
        raise MeasureError(
            f"{out} already holds finished measurement results; choose another "
            "--out or pass --force"
        )


def measure(
    paths: list[Path],
    mc: MeasureConfig,
    out: Path,
    force: bool = False,
    extra_config: dict | None = None,
) -> dict[str, Any]:
    """Measure every checkpoint in ``paths`` and write the results into ``out``."""
    mc.validate()
    out = Path(out)
    check_out(out, force)
    loaded = [agents.load_file(p) for p in paths]
    results = [measure_checkpoint(run, mc) for run in loaded]
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(
        out / "config.json",
        json.dumps(
            {
                "measure": asdict(mc),
                "checkpoints": [str(p) for p in paths],
                "runs": [run.config.to_dict() for run in loaded],
                "package_version": package_version(),
                "source_commit": source_commit(),
                **(extra_config or {}),
            },
            indent=2,
            default=str,
        ),
    )
    for name in ("summary", "estimates", "decomposition"):
        atomic_write_parquet(
            out / f"{name}.parquet", pd.concat([r[name] for r in results], ignore_index=True)
        )
    verdicts = {"checkpoints": [{**r["meta"], **r["verdict"]} for r in results]}
    atomic_write_text(out / "verdict.json", json.dumps(verdicts, indent=2, default=float))
    return {"results": results, "verdict": verdicts}
