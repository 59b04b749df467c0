"""The approximate-information-state (AIS) predictor and its MMD losses (Sinha & Mahajan).

With the kernel k(x, y) = -||x - y||^2, the prediction-dependent part of MMD^2 between a point
prediction p and a target y is 2||p||^2 - 4<p, y> (the seed paper's eq. 29), which is what the
losses below compute. Undetached targets make the state loss unbounded below when phi_s is learned,
hence ``detach`` (on by default).
"""

from __future__ import annotations

import torch
from torch import nn

from agents.networks import apply_to_parts, on_positions, output_linear, trunk
from agents.rollout import seed_means


class AISPredictor(nn.Module):
    """Predicts r_t and Z_{t+1} from (s_t, Z_t, a_t) and, if asymmetric, phi_s(s_t) from Z_t
    alone."""

    def __init__(
        self,
        z_size: int,
        action_size: int,
        state_size: int | None,
        hidden: int,
        state_fixed: bool = False,
    ):
        super().__init__()
        self.asymmetric = state_size is not None
        self.state_fixed = state_fixed  # phi_s has no parameters: no gradient through it
        in_size = z_size + action_size + (state_size or 0)
        self.u = trunk(in_size, (hidden, hidden))
        self.r_hat = output_linear(hidden, 1)
        self.z_hat = output_linear(hidden, z_size)
        if self.asymmetric:
            self.v = trunk(z_size, (hidden, hidden))
            self.s_hat = output_linear(hidden, state_size)

    def losses(
        self,
        z: torch.Tensor,
        phi_a: torch.Tensor,
        phi_s: torch.Tensor | None,
        rewards: torch.Tensor,
        lengths: torch.Tensor,
        detach: bool,
        weight_z: float = 1.0,
        weight_s: float = 1.0,
        seeds: int = 1,
    ) -> dict[str, torch.Tensor]:
        """Per-episode-mean losses, averaged over each seed's episodes: (seeds,) each.

        z (B, T+1, H): Z_t; phi_a (B, T, da): phi_a(a_t); phi_s (B, T+1, ds): phi_s(s_t);
        rewards (B, T); ``seeds`` > 1 for the seed blocks of a stacked agent (whose heads then
        run on every position). Returns ``reward``, ``next_z``, ``state`` and ``total``.
        """
        T = rewards.shape[1]
        z_t = z[:, :T]
        steps = torch.arange(T, device=rewards.device)[None, :]
        mask = (steps < lengths[:, None]).float()
        where = mask.bool() if seeds == 1 and bool((lengths < T).any()) else None
        if phi_s is None or not self.asymmetric:
            parts, constant = [z_t, phi_a], [False, False]
        else:
            parts, constant = [phi_s[:, :T], z_t, phi_a], [self.state_fixed, False, False]
        u = on_positions(lambda rows: apply_to_parts(self.u, rows, constant), parts, where)
        per_ep = lengths.clamp(min=1).float()
        loss_r = (((rewards - self.r_hat(u).squeeze(-1)) ** 2) * mask).sum(1) / per_ep

        # Z_{t+1} for t < T_b - 1 only; an episode of one step has no next-Z term (not NaN)
        z_next = z[:, 1 : T + 1]
        if detach:
            z_next = z_next.detach()
        z_pred = self.z_hat(u)
        mmd_z = 2 * (z_pred**2).sum(-1) - 4 * (z_pred * z_next).sum(-1)
        mask_z = (steps < (lengths[:, None] - 1)).float()
        loss_z = (mmd_z * mask_z).sum(1) / (lengths - 1).clamp(min=1).float()

        if self.asymmetric and phi_s is not None:
            target = phi_s[:, :T].detach() if detach else phi_s[:, :T]
            s_pred = on_positions(lambda rows: self.s_hat(self.v(rows[0])), [z_t], where)
            mmd_s = 2 * (s_pred**2).sum(-1) - 4 * (s_pred * target).sum(-1)
            loss_s = (mmd_s * mask).sum(1) / per_ep
        else:
            loss_s = torch.zeros_like(loss_r)
        total = loss_r + weight_z * loss_z + weight_s * loss_s
        return {
            "reward": seed_means(loss_r, seeds),
            "next_z": seed_means(loss_z, seeds),
            "state": seed_means(loss_s, seeds),
            "total": seed_means(total, seeds),
        }
