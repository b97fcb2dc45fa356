"""Flow-matching math shared by every head, in the project's one convention (the paper's).

    x_t = (1 - t) x0 + t x1        x0 ~ noise at t = 0, x1 = data at t = 1
    target velocity  u = x1 - x0   integrate dx/dt = v(x_t, t) from t = 0 to t = 1

IMPORTANT: openpi puts noise at t = 1 (x_t = t * noise + (1 - t) * actions, velocity noise - actions);
its time is converted here with ``t_ours = 1 - t_openpi``. GR00T N1.5 already uses our convention.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, get_args

import torch
from torch import nn

from vla_adapter.fields import at_least_one, checked, positive
from vla_adapter.heads.base import ActionHead, BackboneFeatures, HeadConfig, expand_action_mask

TimeSchedule = Literal["uniform", "openpi_beta", "groot_beta"]  # training times, see sample_time
TIME_SCHEDULES = get_args(TimeSchedule)
Network = Literal["groot", "pi"]  # the networks a head can run on: the GR00T-style DiT, the Pi-style expert


def sample_time(
    schedule: str,
    batch_size: int,
    *,
    alpha: float = 1.5,
    beta: float = 1.0,
    s: float = 0.999,
    device=None,
) -> torch.Tensor:  # (B,) in [0, 1], our convention
    """Training times.

    - ``uniform``: t ~ U[0, 1] (the paper).
    - ``openpi_beta``: openpi samples t_pi = s * Beta(alpha, beta) + (1 - s) with noise at t_pi = 1, so
      Beta(1.5, 1) leans to the noisy end; in our convention t = 1 - t_pi = s * (1 - Beta).
    - ``groot_beta``: GR00T N1.5 samples t = (s - Beta(alpha, beta)) / s, also leaning to the noisy end
      (t = 0 here); the few values below 0 are clipped.
    """
    if schedule == "uniform":
        return torch.rand(batch_size, device=device)
    if schedule not in TIME_SCHEDULES:
        raise ValueError(f"unknown time schedule {schedule!r}; known: {', '.join(TIME_SCHEDULES)}")
    b = torch.distributions.Beta(torch.tensor(alpha), torch.tensor(beta)).sample((batch_size,)).to(device)
    if schedule == "openpi_beta":
        return s * (1.0 - b)
    return ((s - b) / s).clamp(0.0, 1.0)


def interpolate(x0: torch.Tensor, x1: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """x_t = (1 - t) x0 + t x1, with t (B,) broadcast over (B, ...)."""
    t = t.view(-1, *([1] * (x1.dim() - 1))).to(x1.dtype)
    return (1.0 - t) * x0 + t * x1


def velocity_target(x0: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
    return x1 - x0


def one_step_estimate(x_t: torch.Tensor, v: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """x̂ = x_t + (1 - t) v: where the flow lands at t = 1 if the velocity stays v (the paper, Eq. 8)."""
    t = t.view(-1, *([1] * (x_t.dim() - 1))).to(x_t.dtype)
    return x_t + (1.0 - t) * v


def euler_integrate(
    velocity: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],  # (x (B, ...), t (B,)) -> v
    x0: torch.Tensor,
    num_steps: int,
) -> torch.Tensor:
    """Euler from t = 0 to t = 1 in ``num_steps`` equal steps; returns x at t = 1.

    The last step, from t = (N-1)/N, equals the one-step estimate x̂ there, so a flow head with an
    adapter integrates to t = (N-1)/N and applies ``one_step_estimate`` + adapter: the same arithmetic.
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    x = x0
    dt = 1.0 / num_steps
    for i in range(num_steps):
        t = torch.full((x.shape[0],), i * dt, device=x.device, dtype=x.dtype)  # (B,)
        x = x + dt * velocity(x, t)
    return x


def masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean squared error over the entries where ``mask`` (same shape, float) is 1."""
    err = (pred - target).pow(2) * mask
    return err.sum() / mask.sum().clamp_min(1.0)


# ---------------------------------------------------------------------------------------------------
# The flow-matching head: loss and sampling around a velocity network. Heads differ in the network
# (and, for flow + INN, in what happens after integration), not in this loop.


@dataclass
class FlowHeadConfig(HeadConfig):
    num_steps: int = checked(10, ">= 1", at_least_one)  # default inference steps (sample_actions(num_steps=None))
    time_schedule: TimeSchedule = "uniform"  # training times
    time_beta_alpha: float = checked(1.5, "> 0", positive)  # Beta(alpha, beta) of the beta schedules
    time_beta_beta: float = checked(1.0, "> 0", positive)
    time_s: float = checked(0.999, "in (0, 1]", lambda v: 0 < v <= 1)  # s of the beta schedules (t off the data end)
    time_embedding: bool = True  # False: the network sees t = 0 always (the paper's point-cloud setting)
    zero_noise: bool = False  # True: x0 = 0 instead of Gaussian noise, in training and sampling


class VelocityNet(nn.Module):
    """v(x_t, t | o). ``encode`` runs once per call on the features; ``forward`` once per step."""

    def encode(self, features: BackboneFeatures, state: torch.Tensor | None) -> dict:
        raise NotImplementedError

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, ctx: dict) -> torch.Tensor:  # (B, H, A), (B,) -> (B, H, A)
        raise NotImplementedError


class FlowMatchingHead(ActionHead):
    """Trains v to match x1 - x0 and samples by Euler integration from t = 0 to 1."""

    config: FlowHeadConfig
    net: VelocityNet

    def initial_noise(self, like: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """x0 shaped as ``like``: zeros, or Gaussian from ``generator`` (None: the global RNG)."""
        if self.config.zero_noise:
            return torch.zeros_like(like)
        return torch.randn(like.shape, generator=generator, dtype=like.dtype, device=like.device)

    def velocity(self, x_t: torch.Tensor, t: torch.Tensor, ctx: dict) -> torch.Tensor:
        return self.net(x_t, t if self.config.time_embedding else torch.zeros_like(t), ctx)

    def encode(self, features: BackboneFeatures, state: torch.Tensor | None) -> dict:
        """Everything derived from the features (key/values, pooled conditioning): once per call."""
        return self.net.encode(features, state)

    def draw_noise_and_time(self, batch_size: int, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        """The training randomness of ``batch_size`` samples: x0 (B, H, A) and t (B,), from the global RNG."""
        cfg = self.config
        shape = (batch_size, cfg.horizon, cfg.action_dim)
        x0 = torch.zeros(shape, device=device) if cfg.zero_noise else torch.randn(shape, device=device)
        t = sample_time(
            cfg.time_schedule,
            batch_size,
            alpha=cfg.time_beta_alpha,
            beta=cfg.time_beta_beta,
            s=cfg.time_s,
            device=device,
        )
        return x0, t

    def compute_loss(self, features, actions, state=None, action_mask=None, noise=None, time=None):
        """``noise`` (B, H, A) and ``time`` (B,) override the random draws (e.g. per-sample seeded draws, so a
        result does not depend on how a batch is split over processes or accumulation steps)."""
        self.check_inputs(features, state, actions)
        mask = expand_action_mask(action_mask, actions)  # (B, H, A) float
        ctx = self.encode(features, state)
        x1 = actions * mask  # (B, H, A); padded entries -> 0 so their values never reach the network
        noise, time = self.training_draws(x1, noise, time)
        x0, t = noise.to(x1), time.to(x1)
        x_t = interpolate(x0, x1, t)
        v = self.velocity(x_t, t, ctx)  # (B, H, A)
        flow_loss = masked_mse(v, velocity_target(x0, x1), mask)
        return self.loss_terms(flow_loss, x_t=x_t, t=t, v=v, x1=x1, mask=mask, ctx=ctx)

    def loss_terms(self, flow_loss, **_) -> dict[str, torch.Tensor]:
        return {"loss": flow_loss, "flow_loss": flow_loss.detach()}

    def sample_actions(self, features, state=None, num_steps=None, noise=None, generator=None):
        """``noise`` (B, H, A) is x0 when given (same noise -> same actions); else zeros or Gaussian (from
        ``generator``, or the global RNG)."""
        self.check_inputs(features, state)
        cfg = self.config
        num_steps = cfg.num_steps if num_steps is None else int(num_steps)
        b = features.hidden.shape[0]
        shape = (b, cfg.horizon, cfg.action_dim)
        if noise is None:
            x0 = self.initial_noise(features.hidden.new_empty(shape), generator)
        elif tuple(noise.shape) != shape:
            raise ValueError(f"noise must be (B, H, A) = {shape}, got {tuple(noise.shape)}")
        else:
            x0 = noise.to(features.hidden)  # the features' device and dtype
        ctx = self.encode(features, state)  # once per call, whatever num_steps is
        return self.finish(self.integrate(x0, num_steps, ctx), ctx)

    def integrate(self, x0: torch.Tensor, num_steps: int, ctx: dict) -> torch.Tensor:
        """x0 (B, H, A) at t = 0 -> the chunk at t = 1; Euler on the velocity (MeanFlow steps its mean velocity)."""
        return euler_integrate(lambda x, t: self.velocity(x, t, ctx), x0, num_steps)

    def finish(self, x: torch.Tensor, ctx: dict) -> torch.Tensor:
        """What happens to the integrated chunk; flow + INN applies its adapter here."""
        return x
