"""The critics' fitting budget: held-out TD losses, the stopping rule, and what it records."""

import pytest
import torch

from gradvar.measure import MeasureConfig, MeasureError
from gradvar.measure.critic_fit import CriticFit, fit_critics, stopped_falling


def test_stopped_falling_needs_patience_checks_without_a_real_improvement():
    falling = [10.0, 8.0, 6.0, 5.0, 4.0]
    assert not stopped_falling(falling, patience=2, tolerance=0.01)
    flat = [10.0, 8.0, 6.0, 5.99, 5.98]  # the last two improve on 6.0 by < 1%
    assert stopped_falling(flat, patience=2, tolerance=0.01)
    assert not stopped_falling(flat, patience=2, tolerance=0.001)  # 0.3% still counts
    assert not stopped_falling([10.0, 10.0], patience=2, tolerance=0.01)  # too few checks
    rising = [5.0, 4.0, 4.5, 4.6]
    assert stopped_falling(rising, patience=2, tolerance=0.0)
    assert not stopped_falling([5.0, 4.0, 4.5, 3.0], patience=2, tolerance=0.0)


@pytest.fixture(scope="module")
def loaded(tmp_path_factory):
    from tests.gradvar.test_science import NOISY, frozen

    return frozen(tmp_path_factory.mktemp("fit"), NOISY, "noisy")


def test_a_stopped_fit_equals_a_fit_of_that_many_updates(loaded):
    """The checks use their own episodes: a fit that stopped after n updates holds exactly the
    critics of a fixed fit of n updates, and every critic took the same n."""
    adaptive = CriticFit(
        updates=400, episodes_per_update=8, check_every=5, patience=2, tolerance=0.05
    )
    fitted = fit_critics(loaded, ("h", "hs"), adaptive, seed=3, fits=2)
    record = fitted.record
    assert record.stopped_by == "flat" and 0 < record.updates < 400
    assert record.checks == list(range(0, record.updates + 1, 5))
    assert set(record.held_out_loss) == {"h", "hs", "h@2", "hs@2"}
    for curve in record.held_out_loss.values():
        assert len(curve) == len(record.checks)
    # the rule that stopped it holds for every critic at the last check, and not one check
    # earlier for all of them
    curves = record.held_out_loss.values()
    assert all(stopped_falling(c, 2, 0.05) for c in curves)
    assert not all(stopped_falling(c[:-1], 2, 0.05) for c in curves)
    fixed = fit_critics(
        loaded,
        ("h", "hs"),
        CriticFit(updates=record.updates, episodes_per_update=8, check_every=0),
        seed=3,
        fits=2,
    )
    assert fixed.record.stopped_by == "fixed" and fixed.record.held_out_loss == {}
    for name in fitted:
        for p, q in zip(fitted[name].parameters(), fixed[name].parameters()):
            assert torch.equal(p, q), name
    # a budget reached first is said so, with the curve's last point at the budget
    short = fit_critics(
        loaded, ("h",), CriticFit(updates=7, episodes_per_update=8, check_every=5), seed=3
    )
    assert short.record.stopped_by == "budget" and short.record.checks == [0, 5, 7]
    assert short.record.updates == 7


def test_the_held_out_loss_falls_while_the_critic_learns(loaded):
    fitted = fit_critics(
        loaded, ("h",), CriticFit(updates=60, episodes_per_update=8, check_every=20), seed=1
    )
    curve = fitted.record.held_out_loss["h"]
    assert curve[-1] < curve[0]


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(updates=-1), "fit.updates must be >= 0"),
        (dict(held_out_episodes=0), "fit.held_out_episodes must be >= 1"),
        (dict(patience=0), "fit.patience must be >= 1"),
        (dict(tolerance=1.0), r"fit.tolerance must be in \[0, 1\)"),
    ],
)
def test_bad_fitting_budgets_get_one_clear_line(change, message):
    with pytest.raises(MeasureError, match=message):
        MeasureConfig(fit=CriticFit(**change)).validate()
