"""What defines a measurement: :class:`MeasureConfig`, its checks, and the per-env defaults of
`gradvar measure`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from agents.config import QEstimator
from agents.device import DEVICES
from envs.errors import GradvarError
from gradvar.choices import (
    CRITIC_SOURCES,
    FORM_CHOICES,
    UNITS,
    CriticSource,
    Form,
    FormChoice,
    Unit,
)
from gradvar.measure.critic_fit import CriticFit
from gradvar.measure.estimators import ESTIMATORS, UNBIASED
from gradvar.measure.reference import ReferenceBudget


class MeasureError(ValueError, GradvarError):
    """A measurement request that cannot be carried out as asked."""


@dataclass
class MeasureConfig:
    """Everything that defines a measurement (written to ``config.json`` beside the results)."""

    batch_sizes: tuple[int, ...] = (1, 2, 4, 8, 16)
    """Minibatch sizes M (units per estimate), a log grid."""
    draws: int = 32
    """Minibatch draws at the largest M (the bank holds draws x max M units)."""
    ref_episodes: int | None = None
    """Episodes of the reference bank; default 100 x the largest minibatch (in episodes)."""
    ref_estimator: str = "mc-baseline"
    """The unbiased estimator whose bank mean is g_ref: ``mc-baseline`` (the return-to-go less
    a fitted V(h), of lower variance) or ``mc``, or an oracle estimator."""
    ref_target: float | None = 0.99
    """Grow the reference by streaming until its split-half cosine reaches this (in (0, 1)),
    within ``ref_max_episodes`` and ``ref_max_seconds``, never below ``ref_episodes``; None:
    a reference of exactly ``ref_episodes`` episodes. Oracle reference estimators always use
    the fixed bank (they need beliefs)."""
    ref_max_episodes: int = 20_000
    """Budget of the streaming reference in episodes (what bounds a default measurement, so
    that a seed fixes its result)."""
    ref_max_seconds: float = 1800.0
    """Budget of the streaming reference in seconds: a cap on machines slower than expected
    (a reference stopped by it depends on the machine's speed; the record says so)."""
    unit: Unit = "episodes"
    """Minibatch unit: episodes (i.i.d.) or transitions (the paper's formula; one step from each
    of as many episodes, so that draws stay independent)."""
    estimators: tuple[str, ...] = ESTIMATORS
    """Estimators to measure (see gradvar.measure.estimators)."""
    form: FormChoice = "both"
    """Weights psi: "q" (the paper's formula), "advantage" (what A2C trains with) or "both"
    (each reported, from one bank and one gradient pass)."""
    q_estimator: QEstimator | None = "td0"
    """Q estimator of the learned critics' weights: td0 (the one-step target r_t + gamma
    V(x_{t+1}), the paper's formula), mc, td-n, td-lambda (n and lambda the run's); None: the
    run's own."""
    critics: CriticSource = "fitted"
    """fitted (fresh V(h), V(h,s), V(s) with equal budgets) or run (the run's critic/shadow)."""
    fit: CriticFit = field(default_factory=CriticFit)
    """Budget of the fitted critics."""
    refits: int = 3
    """Independent fits of the learned critics (initialisation and fitting data): the
    learned-critic ratio's interval covers their spread (fitted critics only)."""
    oracle_rollouts: int = 4
    """Monte-Carlo rollouts per (step, candidate state) for the oracle values."""
    oracle_horizon: int | str | None = "auto"
    """Steps after which every oracle rollout stops (its bias bound is reported); "auto": where
    gamma^k <= 0.01, if below the episode cap (gradvar.measure.plan.auto_horizon); None (or
    "none", as a sweep's TOML writes it): none."""
    noise_correction: bool = True
    """Remove the oracle values' Monte-Carlo noise from the exact-critic numbers by the
    split-rollout pair form (needs oracle_rollouts >= 2)."""
    n_boot: int = 1000
    """Bootstrap resamples per confidence interval."""
    confidence: float = 0.95
    """Level of every confidence interval."""
    seed: int = 0
    """Seeds every bank, rollout, fit and bootstrap."""
    device: str = "cpu"
    """Where the agent, the critic fits, the oracle's policy steps and the gradient engine run:
    cpu or cuda (the envs, the random draws and the statistics stay on CPU)."""

    def validate(self) -> MeasureConfig:
        if self.device not in DEVICES:
            raise MeasureError(f"unknown device {self.device!r}; valid: {', '.join(DEVICES)}")
        known = ESTIMATORS
        bad = [e for e in self.estimators if e not in known]
        if bad:
            raise MeasureError(f"unknown estimator(s) {bad}; valid: {', '.join(known)}")
        if self.ref_estimator not in UNBIASED:
            raise MeasureError(f"ref_estimator must be unbiased: one of {', '.join(UNBIASED)}")
        if self.ref_target is not None:
            try:
                ReferenceBudget(
                    self.ref_target, self.ref_max_episodes, self.ref_max_seconds
                ).validate()
            except ValueError as err:
                raise MeasureError(str(err)) from None
        if self.unit not in UNITS:
            raise MeasureError(f"unknown unit {self.unit!r}; valid: {', '.join(UNITS)}")
        if self.form not in FORM_CHOICES:
            raise MeasureError(f"unknown form {self.form!r}; valid: {', '.join(FORM_CHOICES)}")
        try:
            self.fit.validate()
        except ValueError as err:
            raise MeasureError(str(err)) from None
        if not (isinstance(self.refits, int) and self.refits >= 1):
            raise MeasureError(f"refits must be an integer >= 1, got {self.refits!r}")
        if self.critics not in CRITIC_SOURCES:
            raise MeasureError(
                f"unknown critics {self.critics!r}; valid: {', '.join(CRITIC_SOURCES)}"
            )
        sizes = list(self.batch_sizes)
        if not sizes or any(int(m) < 1 for m in sizes) or len(set(sizes)) != len(sizes):
            raise MeasureError(f"batch sizes must be distinct integers >= 1, got {sizes}")
        if self.draws < 4:
            raise MeasureError(f"draws must be >= 4 (pairs for the CIs), got {self.draws}")
        if self.oracle_rollouts < 1:
            raise MeasureError("oracle_rollouts must be >= 1")
        h = self.oracle_horizon
        if h not in ("auto", "none", None) and (type(h) is not int or h < 1):
            raise MeasureError(
                f"oracle_horizon must be an integer >= 1, 'auto' or 'none', got {h!r}"
            )
        if self.noise_correction and self.oracle_rollouts < 2:
            raise MeasureError(
                f"oracle_rollouts {self.oracle_rollouts} leaves no estimate of the oracle's "
                "Monte-Carlo noise: the split-rollout pair form needs >= 2 "
                "(or turn noise_correction off: --no-noise-correction)"
            )
        return self

    @property
    def streams_reference(self) -> bool:
        """Whether the reference is streamed to ``ref_target`` (else a fixed bank)."""
        return self.ref_target is not None and "oracle" not in self.ref_estimator

    @property
    def forms(self) -> tuple[Form, ...]:
        """The forms measured, the paper's Q form first."""
        return ("q", "advantage") if self.form == "both" else (self.form,)

    @property
    def max_batch(self) -> int:
        return max(self.batch_sizes)


#: Per-env defaults of `gradvar measure` (MeasureConfig changes, and the env steps of the
#: short default training run), sized so the default command finishes in minutes on 2 cores.
_ENV_DEFAULTS: dict[str, tuple[dict[str, Any], int]] = {
    "cleaner": (
        {
            "draws": 16,
            "oracle_rollouts": 2,
            "batch_sizes": (1, 2, 4),
            "fit": CriticFit(updates=40),
            "refits": 2,
            "ref_max_episodes": 512,
        },
        20_000,
    ),
    "car-flag": (
        {"batch_sizes": (1, 2, 4, 8), "oracle_rollouts": 2, "ref_max_episodes": 10_000},
        50_000,
    ),
    "shopping-6": ({"batch_sizes": (1, 2, 4, 8)}, 50_000),
}


def defaults_for(env: str) -> tuple[MeasureConfig, int]:
    """The default measurement config of an env, and its default training budget."""
    changes, steps = _ENV_DEFAULTS.get(env, ({}, 50_000))
    return MeasureConfig(**changes), steps
