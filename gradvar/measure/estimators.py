"""The weights psi_t of every gradient estimator (they all share the score function).

Each estimator is g = grad sum_t gamma^t psi_t log pi(a_t | h_t); ``mc`` weighs by the
return-to-go G_t and ``mc-baseline`` by G_t - V(h_t), a fitted history critic as a baseline
(unbiased, and of lower variance where the critic is any good: the reference's default). This
module computes
w_t = gamma^t psi_t (masked) for all of them at once. The measured objective is the return of the
episode as the env ends it (a step cap included), so no value follows an episode's last step.

Besides the estimators, auxiliary weightings give the decomposition terms as squared norms of
their per-unit gradients:
- ``diff-oracle``: psi = psi_shpg-oracle - psi_hopg-oracle, so ||g||^2 = ||g_S - g_H||^2;
  ``diff-oracle-noise`` the same of the noise tables, whose E||g||^2 is the part of
  E||g_S - g_H||^2 that the Monte-Carlo noise adds;
- ``state-sampling``: psi = sqrt(Var_{s ~ P(.|h)} Qtilde(s, h, a)) (in the advantage form, of
  Atilde = Qtilde - Vtilde), so per transition ||g||^2 = ||gamma^t grad log pi||^2 Var_{s|h}
  Qtilde (the term SHPG adds, docs/measurement.md);
- ``state-sampling-noise``: psi = sqrt(sum_s b(1 - b) se_s^2), the Monte-Carlo noise of the
  oracle values that inflates both that term and the measured oracle variance gap;
- ``hopg-critic-error`` / ``shpg-critic-error``: psi_learned - psi_exact, where psi_exact is the
  learned estimator's own form with the oracle's V in place of the learned critic (for td0,
  r_t + gamma V_exact(x_{t+1}) [- V_exact(x_t)]). psi_exact is unbiased, so the mean of this
  weighting's gradient is the learned estimator's bias, and the difference is pure critic error
  (against Q(h, a) it would also hold the TD target's sampling noise);
- ``hopg-oracle-noise`` / ``shpg-oracle-noise``: psi from the split-rollout noise tables
  (:class:`gradvar.measure.oracle.OracleNoise`): mean 0, and the covariance the oracle values'
  Monte-Carlo noise adds to ``hopg-oracle`` / ``shpg-oracle``, so tr Cov[oracle] -
  tr Cov[oracle-noise] is the exact-critic estimator's tr Cov (the pair form).

Refits: ``hopg@2`` is ``hopg`` with the critics of the second independent fit (values keyed
``h@2``); the plain name is the first fit. :data:`REFIT` lists what is repeated per fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from agents.returns import next_values, q_estimates
from agents.rollout import EpisodeBatch
from gradvar.choices import FORMS

ESTIMATORS = ("mc", "mc-baseline", "hopg", "shpg", "hopg-oracle", "shpg-oracle", "state")
AUXILIARY = (
    "diff-oracle",
    "diff-oracle-noise",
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
UNBIASED = ("mc", "mc-baseline", "hopg-oracle", "shpg-oracle")
#: The critic kind each learned estimator reads.
CRITIC_KIND = {"hopg": "h", "shpg": "hs", "state": "s"}
#: Critic kinds read by estimators that stay unbiased whatever the critic (a baseline).
BASELINE_KIND = {"mc-baseline": "h"}
#: The weightings repeated for every independent critic fit after the first (``hopg@2``, ...).
REFIT = ("hopg", "shpg", "hopg-critic-error", "shpg-critic-error")


def with_fit(name: str, fit: int) -> str:
    """The name of ``name`` (an estimator or a critic kind) under critic fit ``fit`` (1-based);
    fit 1 keeps the plain name."""
    return name if fit == 1 else f"{name}@{fit}"


def fit_of(name: str) -> tuple[str, int]:
    """(plain name, fit) of a name written by :func:`with_fit`."""
    base, _, fit = name.partition("@")
    return base, int(fit) if fit else 1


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
    """The critic kinds (with their fit, ``h@2``) that the weightings ``names`` read."""
    kinds = {BASELINE_KIND[n] for n in names if n in BASELINE_KIND}
    for n in names:
        base, fit = fit_of(n)
        base = base.removesuffix("-critic-error")
        if base in CRITIC_KIND:
            kinds.add(with_fit(CRITIC_KIND[base], fit))
    return tuple(sorted(kinds))


def _learned(inputs: WeightInputs, kind: str, form: str) -> torch.Tensor:
    return _own_form(inputs, inputs.values[kind].double(), form)


def _exact(inputs: WeightInputs, kind: str, form: str) -> torch.Tensor:
    """The learned estimator of critic ``kind`` in its own form, with the oracle's exact V."""
    o = inputs.oracle
    if o is None:
        raise ValueError("critic errors need oracle values (gradvar.measure.oracle.oracle_values)")
    v = o.v_hist if kind == "h" else o.v_state
    # (B, T) -> (B, T+1): the value after the last step is never read (no bootstrap at the cap)
    return _own_form(inputs, torch.nn.functional.pad(v.double(), (0, 1)), form)


def _own_form(inputs: WeightInputs, values: torch.Tensor, form: str) -> torch.Tensor:
    b = inputs.batch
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
    if name in ("mc", "mc-baseline"):
        zeros = torch.zeros(b.batch_size, b.horizon, dtype=torch.float64, device=b.rewards.device)
        ret = q_estimates(b.rewards.double(), zeros, b.lengths, inputs.gamma, "mc")
        if name == "mc":
            return ret
        # a baseline of the history alone adds no bias (a_t is drawn given h_t), whatever the
        # fitted critic's error: the critic was fitted on episodes independent of this bank
        return ret - inputs.values[BASELINE_KIND[name]].double()[:, : b.horizon]
    base, fit = fit_of(name)
    if base in CRITIC_KIND:
        return _learned(inputs, with_fit(CRITIC_KIND[base], fit), form)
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
    if name == "diff-oracle-noise":
        return _oracle(inputs, "state", form, noise=True) - _oracle(inputs, "hist", form, True)
    if name in ("state-sampling", "state-sampling-noise"):
        o = inputs.oracle
        var = {
            ("state-sampling", "q"): o.q_var_state,
            ("state-sampling", "advantage"): o.a_var_state,
            ("state-sampling-noise", "q"): o.q_var_state_noise,
            ("state-sampling-noise", "advantage"): o.a_var_state_noise,
        }[name, form]
        return var.clamp(min=0).sqrt()
    if base in ("hopg-critic-error", "shpg-critic-error"):
        kind = CRITIC_KIND[base.removesuffix("-critic-error")]
        return _learned(inputs, with_fit(kind, fit), form) - _exact(inputs, kind, form)
    raise ValueError(f"unknown estimator {name!r}; valid: {', '.join(ESTIMATORS + AUXILIARY)}")


def weights(names: tuple[str, ...], inputs: WeightInputs, form: str = "q") -> torch.Tensor:
    """(E, B, T) float32 weights gamma^t psi_t, zero past each episode's end."""
    b = inputs.batch
    disc = inputs.gamma ** torch.arange(b.horizon, dtype=torch.float64, device=b.rewards.device)
    mask = b.mask.double()
    return torch.stack([psi(n, inputs, form) * disc * mask for n in names]).float()
