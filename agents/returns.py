"""The Q estimators of the A2C targets and advantages: td0, mc, td-n and td-lambda.

All work on padded (B, T) batches. ``next_values[b, t]`` is V(x_{t+1}); at an episode's last step
it is the bootstrap value (0 when the episode terminated, or was cut and the cut is treated as
terminal), and it is ignored past the end.
"""

from __future__ import annotations

import functools

import torch


def next_values(
    values: torch.Tensor,
    lengths: torch.Tensor,
    terminated: torch.Tensor,
    bootstrap_truncation: bool,
) -> torch.Tensor:
    """(B, T+1) values V(x_0..x_T) -> (B, T) values of the next step, 0 where nothing follows."""
    nxt = values[:, 1:]
    T = nxt.shape[1]
    t = torch.arange(T, device=values.device)[None, :]
    last = t == (lengths[:, None] - 1)
    zero_last = terminated if bootstrap_truncation else torch.ones_like(terminated)
    keep = (t < lengths[:, None]) & ~(last & zero_last[:, None])
    return torch.where(keep, nxt, torch.zeros_like(nxt))


def lambda_returns(
    rewards: torch.Tensor, next_vals: torch.Tensor, lengths: torch.Tensor, gamma: float, lam: float
) -> torch.Tensor:
    """G_t = r_t + gamma [(1 - lam) V_{t+1} + lam G_{t+1}], with G_{T} = V_T (the bootstrap).

    lam = 0 is td0, lam = 1 is the Monte-Carlo return (plus the bootstrap at a cut).

    Unrolled, G_t = sum_k (gamma lam)^k c_{t+k} with c_t = r_t + gamma (1 - lam) V_{t+1} before
    the last step, c = r + gamma V_T at it and 0 after, so all steps come from one matmul with
    the (T, T) matrix of discounts (in float64), not a Python loop over T.
    """
    B, T = rewards.shape
    t = torch.arange(T, device=rewards.device)
    last = t[None, :] == (lengths[:, None] - 1)
    real = t[None, :] < lengths[:, None]
    # in the rewards' dtype: a float32 factor would round gamma for float64 inputs
    keep = torch.where(last, 1.0, 1.0 - lam).to(rewards.dtype)
    c = torch.where(real, rewards + (gamma * keep) * next_vals, torch.zeros_like(rewards))
    return (c.double() @ _discounts(T, gamma * lam, rewards.device)).to(rewards.dtype)


@functools.lru_cache(maxsize=32)
def _discounts(T: int, factor: float, device: torch.device) -> torch.Tensor:
    """(T, T) float64 on ``device`` with [t', t] = factor^(t' - t) for t' >= t, else 0
    (read-only: cached).

    Cached because every update asks for the same one twice (critic targets, advantages).
    """
    t = torch.arange(T, device=device)
    lag = (t[:, None] - t[None, :]).double()
    return torch.where(lag >= 0, factor ** lag.clamp(min=0), 0.0)


def n_step_returns(
    rewards: torch.Tensor, next_vals: torch.Tensor, lengths: torch.Tensor, gamma: float, n: int
) -> torch.Tensor:
    """sum_{k<m} gamma^k r_{t+k} + gamma^m V_{t+m}, m = min(n, T - t)."""
    B, T = rewards.shape
    t = torch.arange(T, device=rewards.device)[None, :]
    remaining = (lengths[:, None] - t).clamp(min=0)
    m = remaining.clamp(max=n)
    out = torch.zeros_like(rewards)
    for k in range(n):
        shifted = torch.zeros_like(rewards)
        if k < T:
            shifted[:, : T - k] = rewards[:, k:]
        out = out + torch.where(k < m, gamma**k * shifted, torch.zeros_like(shifted))
    boot_idx = (t + m - 1).clamp(min=0, max=T - 1).expand(B, T)
    boot = next_vals.gather(1, boot_idx)
    out = out + torch.where(m > 0, gamma ** m.to(rewards.dtype) * boot, torch.zeros_like(boot))
    return out


def q_estimates(
    rewards: torch.Tensor,
    next_vals: torch.Tensor,
    lengths: torch.Tensor,
    gamma: float,
    estimator: str,
    n: int = 5,
    lam: float = 0.7,
) -> torch.Tensor:
    """Q_hat(h_t, a_t) for every step by the named estimator (td0, mc, td-n, td-lambda)."""
    if estimator == "td0":
        return lambda_returns(rewards, next_vals, lengths, gamma, 0.0)
    if estimator == "mc":
        return lambda_returns(rewards, next_vals, lengths, gamma, 1.0)
    if estimator == "td-lambda":
        return lambda_returns(rewards, next_vals, lengths, gamma, lam)
    if estimator == "td-n":
        return n_step_returns(rewards, next_vals, lengths, gamma, n)
    raise ValueError(f"unknown Q estimator {estimator!r}; valid: td0, mc, td-n, td-lambda")
