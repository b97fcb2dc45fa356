"""ManiFlow-style consistency flow (Yan et al., CoRL 2025, "ManiFlow: A General Robot Manipulation Policy via
Consistency Flow Training"): flow matching plus a consistency objective, so one or two steps suffice. One step
by default.

The network sees the step it is asked to take, v(x_t, t, dt), and sampling moves x_{t+dt} = x_t + dt v.
Training mixes two kinds of samples (noise x0 at t = 0, data x1 at t = 1):

- flow (dt = 0): x_t = (1 - t) x0 + t x1, target x1 - x0, the instantaneous velocity;
- consistency (dt > 0): from the same pair, the point t' = min(t + dt, 1) further on the same straight path;
  the network, without gradient, jumps from there to the end, x1_hat = x_t' + (1 - t') v(x_t', t', dt); the
  target at t is the velocity that reaches the same end, (x1_hat - x_t) / (1 - t). Predictions from two points
  of one trajectory must agree on where it ends.

N steps at inference: Euler over [i/N, (i+1)/N] with dt = 1/N.

Copied from ManiFlow's published code (``ManiFlow_Policy``, ``maniflow_image_policy.py``): the flow /
consistency split 0.75 / 0.25; flow times from its beta schedule (s * Beta(1, 1.5), s = 0.999, which is the
project's ``openpi_beta``); consistency times t on the grid {0, 1/10, ..., 9/10} (its ``denoise_timesteps`` =
10, the ``discrete`` mode) with dt ~ U(0, 1), the same dt for both points, t + dt clipped at 1; the step size
(its ``relative`` target time) as the network's second time input; plain MSE. Changed: the split is drawn per
sample (Bernoulli(0.25)) instead of slicing the batch, so a sample's loss does not depend on its place in the
batch or on how a batch is split over processes; the consistency target comes from the online network under
stop-gradient instead of ManiFlow's EMA copy (the trainer's ``train.ema_decay`` keeps an EMA for evaluation, not
inside the loss; improved consistency training, Song & Dhariwal 2023, drops the EMA teacher too); the loss is
one masked mean over all samples instead of ManiFlow's mean of each part summed (so a consistency sample weighs
as much as a flow sample here, three times as much there); the no-gradient jump runs on the whole batch (the
flow rows' results are discarded: one extra forward without backward); the default is 1 inference step (its
configs use 10). The network is the flow + INN head's (GR00T-style DiT by default, Pi-style expert as an
option), with dt entering its adaptive norms as MeanFlow's interval end does.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from vla_adapter.fields import at_least_one, checked
from vla_adapter.heads.base import register_head
from vla_adapter.heads.flow import TimeSchedule, interpolate, masked_mse, sample_time
from vla_adapter.heads.meanflow import MeanFlowHead, MeanFlowHeadConfig


@dataclass
class ManiFlowHeadConfig(MeanFlowHeadConfig):
    # share of training samples with the consistency target (ManiFlow's)
    consistency_fraction: float = checked(0.25, "in [0, 1]", lambda v: 0 <= v <= 1)
    denoise_timesteps: int = checked(10, ">= 1", at_least_one)  # consistency times t on the grid {0, 1/K, ..., (K-1)/K}
    time_schedule: TimeSchedule = "openpi_beta"  # flow samples' times: s * Beta(1, 1.5), ManiFlow's beta schedule
    interval_fraction: float = 0.0  # MeanFlow's; not used here (the consistency share is consistency_fraction)

    def __post_init__(self):
        super().__post_init__()
        if self.interval_fraction:
            raise ValueError("ManiFlowHeadConfig has no interval_fraction (MeanFlow's); set consistency_fraction")


def consistency_target(jump, x0, x1, t, dt):
    """The consistency sample's input x_t and target (x1_hat - x_t) / (1 - t), x1_hat = x_t' + (1 - t') jump
    from t' = min(t + dt, 1); ``jump(x, t', dt)`` is the network's velocity, evaluated without gradient.
    x0, x1 (B, ...); t < 1, dt (B,)."""
    t_next = (t + dt).clamp(max=1.0)
    x_t, x_next = interpolate(x0, x1, t), interpolate(x0, x1, t_next)
    with torch.no_grad():
        end = x_next + _col(1.0 - t_next, x1) * jump(x_next, t_next, dt)
    return x_t, (end - x_t) / _col(1.0 - t, x1)


def _col(t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return t.view(-1, *([1] * (like.dim() - 1))).to(like.dtype)


@register_head("maniflow")
class ManiFlowHead(MeanFlowHead):
    """MeanFlow's network, conditioned on (t, dt) instead of (t, r), trained with ManiFlow's two targets."""

    config_class = ManiFlowHeadConfig

    def draw_noise_and_time(self, batch_size: int, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        """x0 (B, H, A) and the times (B, 2) = (t, dt): dt = 0 on flow samples, dt ~ U(0, 1) with t on the
        grid on consistency samples; from the global RNG."""
        cfg = self.config
        x0 = torch.randn(batch_size, cfg.horizon, cfg.action_dim, device=device)
        t_flow = sample_time(cfg.time_schedule, batch_size, alpha=cfg.time_beta_alpha, beta=cfg.time_beta_beta,
                             s=cfg.time_s, device=device)  # fmt: skip
        t_grid = torch.randint(0, cfg.denoise_timesteps, (batch_size,), device=device) / cfg.denoise_timesteps
        dt = torch.rand(batch_size, device=device).clamp_min(1e-6)  # > 0 marks a consistency sample
        consistency = torch.rand(batch_size, device=device) < cfg.consistency_fraction
        t = torch.where(consistency, t_grid, t_flow)
        return x0, torch.stack([t, torch.where(consistency, dt, torch.zeros_like(dt))], dim=1)

    def step_velocity(self, x: torch.Tensor, t: torch.Tensor, dt: torch.Tensor, ctx: dict) -> torch.Tensor:
        """v(x, t, dt): the velocity of a step of size dt from t (dt = 0: the instantaneous velocity)."""
        return self._u(x, t, dt, ctx)  # MeanFlow's second time input carries dt here

    def compute_loss(self, features, actions, state=None, action_mask=None, noise=None, time=None):
        """``noise`` (B, H, A) and ``time`` (B, 2) = (t, dt) override the random draws (dt = 0: a flow sample)."""
        mask, ctx, x1, x0, t, dt = self.loss_inputs(features, actions, state, action_mask, noise, time, " = (t, dt)")
        if not (bool(((t >= 0) & (t < 1)).all()) and bool(((dt >= 0) & (dt <= 1)).all())):
            raise ValueError("maniflow time = (t, dt) needs 0 <= t < 1 and 0 <= dt <= 1")
        consistency = dt > 0
        x_flow = interpolate(x0, x1, t)
        t_ct = torch.where(consistency, t, torch.zeros_like(t))  # flow rows: any finite stand-in, discarded below
        x_ct, target_ct = consistency_target(lambda x, tt, d: self.step_velocity(x, tt, d, ctx), x0, x1, t_ct, dt)
        pick = _col(consistency.to(x1.dtype), x1)  # (B, 1, 1): 1 on consistency samples
        x_in = pick * x_ct + (1 - pick) * x_flow
        target = pick * target_ct + (1 - pick) * (x1 - x0)
        v = self.step_velocity(x_in, t, dt, ctx)
        loss = masked_mse(v, target, mask)
        parts = {}
        for name, rows in (("flow_loss", ~consistency), ("consistency_loss", consistency)):
            m = mask * _col(rows.to(x1.dtype), x1)
            parts[name] = masked_mse(v.detach(), target, m)
        return {"loss": loss, **parts}

    def integrate(self, x0: torch.Tensor, num_steps: int, ctx: dict) -> torch.Tensor:
        """N steps of size dt = 1/N: x <- x + dt v(x, i dt, dt)."""
        if num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {num_steps}")
        x, dt = x0, 1.0 / num_steps
        for i in range(num_steps):
            t = torch.full((x.shape[0],), i * dt, device=x.device, dtype=x.dtype)  # (B,)
            x = x + dt * self.step_velocity(x, t, torch.full_like(t, dt), ctx)
        return x
