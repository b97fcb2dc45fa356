"""MeanFlow (Geng et al. 2025, "Mean Flows for One-step Generative Modeling"): the network predicts the
average velocity over an interval, so one step lands on the data. One step by default.

In the project's convention (noise x0 at t = 0, data at t = 1) the average velocity from t to r >= t is

    u(x_t, t, r) = 1 / (r - t) * integral_t^r v(x_s, s) ds,   so   x_r = x_t + (r - t) u(x_t, t, r)

and x1 = x0 + u(x0, 0, 1) is one step. Differentiating (r - t) u = integral_t^r v in t (r fixed) gives the
MeanFlow identity

    u(x_t, t, r) = v(x_t, t) + (r - t) du/dt,    du/dt = (d_x u) v + d_t u

Training regresses u on the right-hand side under stop-gradient, with the conditional velocity x1 - x0
standing for v and du/dt computed as one Jacobian-vector product (``torch.func.jvp``, tangent (v, 1)). With
r = t the target is v itself: plain flow matching. N steps chain the intervals [i/N, (i+1)/N].

Choices, against the paper: times t <= r are two draws of the head's ``time_schedule`` (uniform here; the
paper's best is logit-normal(-0.4, 1), in its reversed time), sorted, with r = t on all but an
``interval_fraction`` of the samples (the paper's 25%); the network sees t through its own time embedding
and r through a second one added to its adaptive-norm conditioning (the paper's (t, r) variant, one of
those it found comparable); the loss is a plain masked MSE (the paper also weights it adaptively, power 1;
not done here). The GR00T-style DiT runs with continuous time (``num_time_buckets`` = 0: a floor has no
derivative) and the Pi-style expert with adaptive norms (its pi0 MLP has no conditioning to add r to).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn
from torch.nn.attention import SDPBackend, sdpa_kernel

from vla_adapter.fields import checked
from vla_adapter.heads.base import expand_action_mask, register_head
from vla_adapter.heads.flow import (
    FlowHeadConfig,
    FlowMatchingHead,
    Network,
    TimeSchedule,
    interpolate,
    masked_mse,
    sample_time,
)
from vla_adapter.heads.flow_inn import VELOCITY_NETS, network_config
from vla_adapter.heads.layers import MLP, sinusoidal_embedding


def meanflow_target(u_fn, x_t: torch.Tensor, t: torch.Tensor, r: torch.Tensor, v: torch.Tensor):
    """(u(x_t, t, r), its regression target v + (r - t) du/dt, detached) for ``u_fn(x, t)`` at fixed r.

    x_t, v (B, ...); t, r (B,). du/dt is the total derivative along the flow: one forward-mode JVP of u_fn
    with tangent (v, 1). Attention runs on the math kernel (the fused CPU kernels have no forward AD)."""
    with sdpa_kernel([SDPBackend.MATH]):
        u, du_dt = torch.func.jvp(u_fn, (x_t, t), (v, torch.ones_like(t)))
    gap = (r - t).view(-1, *([1] * (v.dim() - 1))).to(v.dtype)
    return u, (v + gap * du_dt).detach()


@dataclass
class MeanFlowHeadConfig(FlowHeadConfig):
    velocity_net: Network = "groot"  # the network of u: 'groot' (DiT) | 'pi' (action expert, adaptive norms)
    velocity: dict = field(default_factory=dict)  # its architecture options (e.g. {"width": 128, "num_blocks": 4})
    # share of training samples with r > t (the rest: r = t, flow matching)
    interval_fraction: float = checked(0.25, "in [0, 1]", lambda v: 0 <= v <= 1)
    num_steps: int = 1  # default inference steps
    time_schedule: TimeSchedule = "uniform"

    def __post_init__(self):
        super().__post_init__()
        what = type(self).__name__
        if self.zero_noise or not self.time_embedding:
            raise ValueError(f"{what} needs Gaussian noise and the time embedding (zero_noise=False, "
                             "time_embedding=True): its target follows the noise-to-data path in t")  # fmt: skip
        net = self.velocity_config()  # validates the nested options now, with the network's own messages
        if self.velocity_net == "groot" and net.num_time_buckets:
            raise ValueError(f"{what}: the DiT needs continuous time (num_time_buckets=0): a floor has no derivative")
        if self.velocity_net == "pi" and net.time_conditioning != "adanorm":
            raise ValueError(f"{what}: the Pi-style network needs time_conditioning='adanorm' (the second time "
                             "joins its norms)")  # fmt: skip

    def velocity_config(self):
        defaults = {"num_time_buckets": 0} if self.velocity_net == "groot" else {"time_conditioning": "adanorm"}
        return network_config(self.velocity_net, {**defaults, **self.velocity}, self)


@register_head("meanflow")
class MeanFlowHead(FlowMatchingHead):
    config_class = MeanFlowHeadConfig

    def __init__(self, config: MeanFlowHeadConfig):
        super().__init__(config)
        net_config = config.velocity_config()
        _, net_class = VELOCITY_NETS[config.velocity_net]
        self.net = net_class(net_config)
        self.width = net_config.width
        self.end_mlp = MLP(self.width, self.width, self.width)  # the interval's end r -> conditioning
        nn.init.zeros_(self.end_mlp[-1].weight)  # starts as a flow-matching network (r unseen)
        nn.init.zeros_(self.end_mlp[-1].bias)

    def draw_noise_and_time(self, batch_size: int, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        """x0 (B, H, A) and the times (B, 2) = (t, r), t <= r, from the global RNG."""
        cfg = self.config
        x0 = torch.randn(batch_size, cfg.horizon, cfg.action_dim, device=device)
        draws = [
            sample_time(cfg.time_schedule, batch_size, alpha=cfg.time_beta_alpha, beta=cfg.time_beta_beta,
                        s=cfg.time_s, device=device)
            for _ in range(2)
        ]  # fmt: skip
        t, r = torch.minimum(*draws), torch.maximum(*draws)
        r = torch.where(torch.rand(batch_size, device=device) < cfg.interval_fraction, r, t)
        return x0, torch.stack([t, r], dim=1)

    def _u(self, x: torch.Tensor, t: torch.Tensor, r: torch.Tensor, ctx: dict) -> torch.Tensor:
        end = self.end_mlp(sinusoidal_embedding(r, self.width, 2 * torch.pi, 2 * torch.pi * 1e4).to(x.dtype))
        return self.net(x, t, {**ctx, "extra_cond": end})

    def loss_inputs(self, features, actions, state, action_mask, noise, time, what: str):
        """What a two-time loss starts from: (mask, ctx, x1, x0, first time, second time), with ``noise``
        (B, H, A) and ``time`` (B, 2) overriding the random draws (``what`` names the two times in errors)."""
        self.check_inputs(features, state, actions)
        mask = expand_action_mask(action_mask, actions)  # (B, H, A) float
        ctx = self.encode(features, state)
        x1 = actions * mask  # padded entries -> 0 so their values never reach the network
        noise, time = self.training_draws(x1, noise, time, time_shape=(2,), what=what)
        x0, time = noise.to(x1), time.to(x1)
        return mask, ctx, x1, x0, time[:, 0], time[:, 1]

    def compute_loss(self, features, actions, state=None, action_mask=None, noise=None, time=None):
        """``noise`` (B, H, A) and ``time`` (B, 2) = (t, r) override the random draws."""
        mask, ctx, x1, x0, t, r = self.loss_inputs(features, actions, state, action_mask, noise, time, " = (t, r)")
        x_t, v = interpolate(x0, x1, t), x1 - x0
        u, target = meanflow_target(lambda x, tt: self._u(x, tt, r, ctx), x_t, t, r, v)
        loss = masked_mse(u, target, mask)
        return {"loss": loss, "flow_loss": loss.detach()}

    def integrate(self, x0: torch.Tensor, num_steps: int, ctx: dict) -> torch.Tensor:
        """N mean-velocity steps over [i/N, (i+1)/N]: x <- x + (1/N) u(x, i/N, (i+1)/N)."""
        if num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {num_steps}")
        x, dt = x0, 1.0 / num_steps
        for i in range(num_steps):
            t = torch.full((x.shape[0],), i * dt, device=x.device, dtype=x.dtype)  # (B,)
            x = x + dt * self._u(x, t, t + dt, ctx)
        return x
