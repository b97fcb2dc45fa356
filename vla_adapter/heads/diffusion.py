"""DDPM-trained, DDIM-sampled head: the Diffusion Policy baseline (Chi et al. 2023), 10 steps by default.

Training (DDPM, Ho et al. 2020): a step k ~ U{0, ..., K-1} of a K = 100 step squared-cosine schedule
(Nichol & Dhariwal 2021; diffusers' ``squaredcos_cap_v2``, Diffusion Policy's choice),
x_k = sqrt(abar_k) x1 + sqrt(1 - abar_k) eps, and the network's prediction of x1 (``prediction='sample'``)
or of eps (``'epsilon'``) regressed with a masked MSE. Sampling: DDIM (Song et al. 2021) with eta = 0 over N
of the K steps, deterministic given the starting noise. Written here (a few lines) instead of pulling in
diffusers.

Choices, against Diffusion Policy:
- it predicts x1 by default, where DP predicts eps: on the heads' 8-class learning test (400 steps) eps
  prediction left the 10-step sample's error at 0.99 of the target variance and x1 prediction at 0.0004 (an
  error in eps is multiplied by 1 / sqrt(abar) ~ 2000 at the first step);
- the network is one of the flow heads' velocity networks (the GR00T-style DiT by default, the Pi-style expert
  as an option; DP uses a 1-D conditional U-Net or a transformer) reading step k as the time t = 1 - k / K
  (this project's time: data near 1);
- the N sampling steps are spaced "trailing" (k = K-1, K-1-K/N, ..., K/N-1; Lin et al. 2024), so every step
  count starts from pure noise (diffusers' default "leading" spacing would start 1 step at k = 0);
- the estimate of x1 is clipped to +-``clip_sample`` normalized units (DP clips to its [-1, 1] action range;
  actions here are mean/std normalized, so the default 5 keeps every real action).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import torch

from vla_adapter.heads.base import ActionHead, HeadConfig, expand_action_mask, register_head
from vla_adapter.heads.flow import Network, masked_mse


def squared_cosine_alphas_cumprod(num_train_steps: int, max_beta: float = 0.999) -> torch.Tensor:
    """abar_k for k = 0..K-1 (float64): the cosine schedule's betas, capped at ``max_beta`` (squaredcos_cap_v2)."""

    def abar(s: float) -> float:
        return math.cos((s / num_train_steps + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [min(1 - abar(k + 1) / abar(k), max_beta) for k in range(num_train_steps)]
    return torch.cumprod(1 - torch.tensor(betas, dtype=torch.float64), dim=0)


def ddim_timesteps(num_train_steps: int, num_steps: int) -> list[int]:
    """The N steps DDIM visits, "trailing": from K-1 down in strides of K/N (N = 1: [K-1])."""
    if not 1 <= num_steps <= num_train_steps:
        raise ValueError(f"num_steps must be in [1, {num_train_steps}], got {num_steps}")
    return [round(num_train_steps - i * num_train_steps / num_steps) - 1 for i in range(num_steps)]


@dataclass
class DiffusionHeadConfig(HeadConfig):
    network: Network = "groot"  # the noise-prediction network: 'groot' (DiT) | 'pi' (action expert)
    network_options: dict = field(default_factory=dict)  # its architecture options (e.g. {"width": 128})
    num_train_steps: int = 100  # K, Diffusion Policy's
    num_steps: int = 10  # default DDIM steps at inference
    clip_sample: float = 5.0  # |x1 estimate| bound in normalized units (0 = no clipping)
    prediction: Literal["sample", "epsilon"] = "sample"  # what the network predicts: x1 itself | the noise (DP's)

    def __post_init__(self):
        super().__post_init__()
        if self.num_train_steps < 2 or not 1 <= self.num_steps <= self.num_train_steps or self.clip_sample < 0:
            raise ValueError(
                f"DiffusionHeadConfig: need num_train_steps >= 2, 1 <= num_steps <= num_train_steps and "
                f"clip_sample >= 0, got {self.num_train_steps}, {self.num_steps}, {self.clip_sample}"
            )
        self.network_config()  # validates the nested options now, with the network's own messages

    def network_config(self):
        from vla_adapter.heads.flow_inn import network_config

        return network_config(self.network, self.network_options, self, what="network")


@register_head("diffusion")
class DiffusionHead(ActionHead):
    config_class = DiffusionHeadConfig

    def __init__(self, config: DiffusionHeadConfig):
        super().__init__(config)
        from vla_adapter.heads.flow_inn import VELOCITY_NETS

        _, net_class = VELOCITY_NETS[config.network]
        self.net = net_class(config.network_config())
        abar = squared_cosine_alphas_cumprod(config.num_train_steps)
        self.register_buffer("alphas_cumprod", abar.float(), persistent=False)  # (K,), rebuilt from the config

    def _predict(self, x: torch.Tensor, k: torch.Tensor, ctx: dict) -> torch.Tensor:
        """The network's output at x_k: eps or x1 (``prediction``)."""
        t = 1.0 - k.to(x.dtype) / self.config.num_train_steps  # (B,) the network's time: data near 1
        return self.net(x, t, ctx)

    def draw_noise_and_time(self, batch_size: int, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        """eps (B, H, A) and the diffusion step k (B,) as float, from the global RNG."""
        cfg = self.config
        eps = torch.randn(batch_size, cfg.horizon, cfg.action_dim, device=device)
        k = torch.randint(0, cfg.num_train_steps, (batch_size,), device=device).float()
        return eps, k

    def compute_loss(self, features, actions, state=None, action_mask=None, noise=None, time=None):
        """``noise`` (B, H, A) = eps and ``time`` (B,) = the step k override the random draws."""
        self.check_inputs(features, state, actions)
        mask = expand_action_mask(action_mask, actions)  # (B, H, A) float
        ctx = self.net.encode(features, state)
        x1 = actions * mask  # padded entries -> 0 so their values never reach the network
        noise, time = self.training_draws(x1, noise, time)
        eps, k = noise.to(x1), time.to(x1.device).long().clamp(0, self.config.num_train_steps - 1)
        abar = self.alphas_cumprod[k].to(x1.dtype).view(-1, 1, 1)  # (B, 1, 1)
        x_k = abar.sqrt() * x1 + (1 - abar).sqrt() * eps
        target = eps if self.config.prediction == "epsilon" else x1
        loss = masked_mse(self._predict(x_k, k, ctx), target, mask)
        return {"loss": loss, "diffusion_loss": loss.detach()}

    def sample_actions(self, features, state=None, num_steps=None, noise=None, generator=None):
        """DDIM, eta = 0, over ``num_steps`` trailing steps; ``noise`` (B, H, A) is x_{K-1} when given (else drawn
        from ``generator``, or the global RNG)."""
        self.check_inputs(features, state)
        cfg = self.config
        num_steps = cfg.num_steps if num_steps is None else int(num_steps)
        b = features.hidden.shape[0]
        shape = (b, cfg.horizon, cfg.action_dim)
        if noise is not None and tuple(noise.shape) != shape:
            raise ValueError(f"noise must be (B, H, A) = {shape}, got {tuple(noise.shape)}")
        x = torch.randn(shape, generator=generator, device=features.hidden.device) if noise is None else noise
        x = x.to(features.hidden)
        ctx = self.net.encode(features, state)
        steps = ddim_timesteps(cfg.num_train_steps, num_steps)
        for i, k in enumerate(steps):
            abar = self.alphas_cumprod[k].to(x.dtype)
            abar_prev = self.alphas_cumprod[steps[i + 1]].to(x.dtype) if i + 1 < len(steps) else x.new_tensor(1.0)
            out = self._predict(x, torch.full((b,), k, device=x.device), ctx)
            x1 = (x - (1 - abar).sqrt() * out) / abar.sqrt() if cfg.prediction == "epsilon" else out
            if cfg.clip_sample:
                x1 = x1.clamp(-cfg.clip_sample, cfg.clip_sample)
            eps = (x - abar.sqrt() * x1) / (1 - abar).sqrt()  # the noise the (clipped) estimate implies
            x = abar_prev.sqrt() * x1 + (1 - abar_prev).sqrt() * eps
        return x
