"""The Q estimators against hand-computed values, including cuts and one-step episodes."""

import pytest
import torch

from agents.returns import lambda_returns, n_step_returns, next_values, q_estimates

G = 0.9


def batch():
    # episode 0: 3 steps, terminated; episode 1: 2 steps, cut by a time limit; episode 2: 1 step
    rewards = torch.tensor([[1.0, 2.0, 3.0], [1.0, 1.0, 0.0], [5.0, 0.0, 0.0]])
    values = torch.tensor([[0.5, 0.6, 0.7, 9.0], [0.1, 0.2, 0.3, 9.0], [0.4, 0.8, 9.0, 9.0]])
    lengths = torch.tensor([3, 2, 1])
    terminated = torch.tensor([True, False, True])
    return rewards, values, lengths, terminated


def test_next_values_bootstrap_and_reference_quirk():
    _, values, lengths, terminated = batch()
    boot = next_values(values, lengths, terminated, bootstrap_truncation=True)
    assert torch.allclose(boot, torch.tensor([[0.6, 0.7, 0.0], [0.2, 0.3, 0.0], [0.0, 0.0, 0.0]]))
    ref = next_values(values, lengths, terminated, bootstrap_truncation=False)
    assert torch.allclose(ref, torch.tensor([[0.6, 0.7, 0.0], [0.2, 0.0, 0.0], [0.0, 0.0, 0.0]]))


def test_td0_and_mc_by_hand():
    r, v, n, term = batch()
    nv = next_values(v, n, term, True)
    td0 = q_estimates(r, nv, n, G, "td0")
    expect = torch.tensor(
        [[1 + G * 0.6, 2 + G * 0.7, 3.0], [1 + G * 0.2, 1 + G * 0.3, 0], [5, 0, 0]]
    )
    assert torch.allclose(td0, expect)
    mc = q_estimates(r, nv, n, G, "mc")
    expect_mc = torch.tensor(
        [
            [1 + G * 2 + G * G * 3, 2 + G * 3, 3],
            [1 + G * 1 + G * G * 0.3, 1 + G * 0.3, 0],  # the cut bootstraps V(x_2) = 0.3
            [5, 0, 0],
        ]
    )
    assert torch.allclose(mc, expect_mc)


def test_td_lambda_matches_the_spec_sum():
    r, v, n, term = batch()
    nv = next_values(v, n, term, True)
    lam = 0.7
    out = q_estimates(r, nv, n, G, "td-lambda", lam=lam)
    # sum_{k>=t} (g l)^(k-t) [r_k + g (1 - l) V_{k+1}] + the bootstrap tail at a cut
    for b in range(3):
        for t in range(int(n[b])):
            total = 0.0
            for k in range(t, int(n[b])):
                total += (G * lam) ** (k - t) * (r[b, k] + G * (1 - lam) * nv[b, k])
            total += (G * lam) ** (int(n[b]) - 1 - t) * G * lam * nv[b, int(n[b]) - 1]
            assert out[b, t].item() == pytest.approx(float(total), rel=1e-5)
    assert torch.all(out[2, 1:] == 0)


def test_td_n_by_hand():
    r, v, n, term = batch()
    nv = next_values(v, n, term, True)
    out = n_step_returns(r, nv, n, G, 2)
    expect = torch.tensor(
        [
            [1 + G * 2 + G * G * 0.7, 2 + G * 3 + 0.0, 3.0],
            [1 + G * 1 + G * G * 0.3, 1 + G * 0.3, 0.0],
            [5.0, 0.0, 0.0],
        ]
    )
    assert torch.allclose(out, expect)
    # n larger than the episode: the Monte-Carlo return; n = 1: td0
    assert torch.allclose(n_step_returns(r, nv, n, G, 10), q_estimates(r, nv, n, G, "mc"))
    assert torch.allclose(n_step_returns(r, nv, n, G, 1), q_estimates(r, nv, n, G, "td0"))


def test_lambda_extremes():
    r, v, n, term = batch()
    nv = next_values(v, n, term, True)
    assert torch.allclose(lambda_returns(r, nv, n, G, 0.0), q_estimates(r, nv, n, G, "td0"))
    assert torch.allclose(lambda_returns(r, nv, n, G, 1.0), q_estimates(r, nv, n, G, "mc"))


def test_unknown_estimator_names_the_valid_ones():
    r, v, n, term = batch()
    with pytest.raises(ValueError, match="td0, mc, td-n, td-lambda"):
        q_estimates(r, v[:, 1:], n, G, "gae")
