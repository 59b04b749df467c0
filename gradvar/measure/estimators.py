"""The weights psi_t of every gradient estimator (they all share the score function).

Each estimator is g = grad sum_t gamma^t psi_t log pi(a_t | h_t); this module computes
w_t = gamma^t psi_t (masked) for all of them at once. The measured objective is the return of the
episode as the env ends it (a step cap included), so no value follows an episode's last step.

Besides the estimators, auxiliary weightings give the decomposition terms as squared norms of
their per-unit gradients:
- ``diff-oracle``: psi = psi_shpg-oracle - psi_hopg-oracle, so ||g||^2 = ||g_S - g_H||^2;
- ``state-sampling``: psi = sqrt(Var_{s ~ P(.|h)} Qtilde(s, h, a)) (in the advantage form, of
  Atilde = Qtilde - Vtilde), so per transition ||g||^2 = ||gamma^t grad log pi||^2 Var_{s|h}
  Qtilde (the term SHPG adds, docs/measurement.md);
- ``state-sampling-noise``: psi = sqrt(sum_s b(1 - b) se_s^2), the Monte-Carlo noise of the
  oracle values that inflates both that term and the measured oracle variance gap;
- ``hopg-critic-error`` / ``shpg-critic-error``: psi_learned - psi_oracle;
- ``hopg-oracle-noise`` / ``shpg-oracle-noise``: psi from the split-rollout noise tables
  (:class:`gradvar.measure.oracle.OracleNoise`): mean 0, and the covariance the oracle values'
  Monte-Carlo noise adds to ``hopg-oracle`` / ``shpg-oracle``, so tr Cov[oracle] -
  tr Cov[oracle-noise] is the exact-critic estimator's tr Cov (the pair form).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from agents.returns import next_values, q_estimates
from agents.rollout import EpisodeBatch
from gradvar.choices import FORMS

ESTIMATORS = ("mc", "hopg", "shpg", "hopg-oracle", "shpg-oracle", "state")
AUXILIARY = (
    "diff-oracle",
    "state-sampling",
    "state-sampling-noise",
    "hopg-critic-error",
    "shpg-critic-error",
    "hopg-oracle-noise",
    "shpg-oracle-noise",
)
#: The noise weighting whose tr Cov corrects each oracle estimator's (the pair form).
NOISE_OF = {"hopg-oracle": "hopg-oracle-noise", "shpg-oracle": "shpg-oracle-noise"}
#: Estimators whose mean is the true policy gradient (the oracle ones up to Monte-Carlo noise
#: in Qtilde, which is independent of the score and so leaves them unbiased).
UNBIASED = ("mc", "hopg-oracle", "shpg-oracle")
#: The critic kind each learned estimator reads.
CRITIC_KIND = {"hopg": "h", "shpg": "hs", "state": "s"}


@dataclass
class WeightInputs:
    """What the weights are computed from, for one bank."""

    batch: EpisodeBatch
    gamma: float
    values: dict[str, torch.Tensor]
    """Learned critic values (B, T+1) by kind: h, hs, s."""
    oracle: object | None = None
    """``gradvar.measure.oracle.OracleValues`` of the bank, for the oracle estimators."""
    q_estimator: str = "td0"
    td_n: int = 5
    td_lambda: float = 0.7


def needs_oracle(names: tuple[str, ...]) -> bool:
    return any(
        "oracle" in n or n in ("state-sampling",) or n.endswith("critic-error") for n in names
    )


def needed_critics(names: tuple[str, ...]) -> tuple[str, ...]:
    kinds = {CRITIC_KIND[n] for n in names if n in CRITIC_KIND}
    kinds |= {CRITIC_KIND[n.split("-")[0]] for n in names if n.endswith("critic-error")}
    return tuple(sorted(kinds))


def _learned(inputs: WeightInputs, kind: str, form: str) -> torch.Tensor:
    b = inputs.batch
    values = inputs.values[kind].double()
    nxt = next_values(values, b.lengths, b.terminated, bootstrap_truncation=False)
    q = q_estimates(
        b.rewards.double(),
        nxt,
        b.lengths,
        inputs.gamma,
        inputs.q_estimator,
        n=inputs.td_n,
        lam=inputs.td_lambda,
    )
    return q - values[:, : b.horizon] if form == "advantage" else q


def _oracle(inputs: WeightInputs, which: str, form: str, noise: bool = False) -> torch.Tensor:
    o = inputs.oracle
    if o is None:
        raise ValueError(
            "oracle estimators need oracle values (gradvar.measure.oracle.oracle_values)"
        )
    if noise:
        if o.noise is None:
            raise ValueError("the oracle noise weightings need at least 2 oracle rollouts")
        o = o.noise
    if which == "state":
        return o.q_state - o.v_state if form == "advantage" else o.q_state
    return o.q_hist - o.v_hist if form == "advantage" else o.q_hist


def psi(name: str, inputs: WeightInputs, form: str = "q") -> torch.Tensor:
    """psi_t (B, T) of one estimator or auxiliary weighting, float64, unmasked."""
    if form not in FORMS:
        raise ValueError(f"unknown weight form {form!r}; valid: {', '.join(FORMS)}")
    b = inputs.batch
    if name == "mc":
        zeros = torch.zeros(b.batch_size, b.horizon, dtype=torch.float64)
        return q_estimates(b.rewards.double(), zeros, b.lengths, inputs.gamma, "mc")
    if name in CRITIC_KIND:
        return _learned(inputs, CRITIC_KIND[name], form)
    if name == "hopg-oracle":
        return _oracle(inputs, "hist", form)
    if name == "shpg-oracle":
        return _oracle(inputs, "state", form)
    if name == "hopg-oracle-noise":
        return _oracle(inputs, "hist", form, noise=True)
    if name == "shpg-oracle-noise":
        return _oracle(inputs, "state", form, noise=True)
    if name == "diff-oracle":
        return _oracle(inputs, "state", form) - _oracle(inputs, "hist", form)
    if name in ("state-sampling", "state-sampling-noise"):
        o = inputs.oracle
        var = {
            ("state-sampling", "q"): o.q_var_state,
            ("state-sampling", "advantage"): o.a_var_state,
            ("state-sampling-noise", "q"): o.q_var_state_noise,
            ("state-sampling-noise", "advantage"): o.a_var_state_noise,
        }[name, form]
        return var.clamp(min=0).sqrt()
    if name in ("hopg-critic-error", "shpg-critic-error"):
        base = name.split("-")[0]
        return psi(base, inputs, form) - psi(f"{base}-oracle", inputs, form)
    raise ValueError(f"unknown estimator {name!r}; valid: {', '.join(ESTIMATORS + AUXILIARY)}")


def weights(names: tuple[str, ...], inputs: WeightInputs, form: str = "q") -> torch.Tensor:
    """(E, B, T) float32 weights gamma^t psi_t, zero past each episode's end."""
    b = inputs.batch
    disc = inputs.gamma ** torch.arange(b.horizon, dtype=torch.float64)
    mask = b.mask.double()
    return torch.stack([psi(n, inputs, form) * disc * mask for n in names]).float()
