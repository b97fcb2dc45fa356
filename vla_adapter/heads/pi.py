"""Pi-style head, after openpi's pi0 / pi0.5 action expert.

An expert transformer over [state token, H action tokens]. Each expert layer attends jointly to its own
tokens and to key/values projected from one tapped backbone layer (the read-only prefix; expert layers
are grouped over the K taps, shallow to deep). As in pi0, the state token does not attend to the action
tokens (block-causal suffix). Time enters through a sinusoidal embedding fused with each action token by
an MLP (pi0) or through adaptive norms in every layer (pi0.5). 10 Euler steps by default.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from vla_adapter.fields import checked, positive
from vla_adapter.heads.base import register_head
from vla_adapter.heads.flow import FlowHeadConfig, FlowMatchingHead, TimeSchedule, VelocityNet
from vla_adapter.heads.layers import MLP, Block, sinusoidal_embedding, tap_of_layer


@dataclass
class PiHeadConfig(FlowHeadConfig):
    width: int = checked(256, "> 0", positive)  # expert token width
    num_layers: int = checked(6, "> 0", positive)  # expert layers, grouped over the K taps
    num_heads: int = checked(4, "> 0", positive)  # attention heads (width must divide evenly)
    mlp_ratio: float = checked(4.0, "> 0", positive)  # expert MLP hidden = width * mlp_ratio
    # 'mlp' (pi0: time fused into action tokens) | 'adanorm' (pi0.5)
    time_conditioning: Literal["mlp", "adanorm"] = "mlp"
    time_min_period: float = checked(4e-3, "> 0", positive)  # sinusoidal time embedding periods, openpi's values
    time_max_period: float = checked(4.0, "> 0", positive)
    num_steps: int = 10  # default inference steps
    time_schedule: TimeSchedule = "openpi_beta"  # openpi's Beta(1.5, 1), converted to our time convention

    def __post_init__(self):
        super().__post_init__()
        if self.width % self.num_heads or self.width % 2:
            raise ValueError(
                f"PiHeadConfig.width {self.width} must be even and divisible by num_heads {self.num_heads}"
            )


class PiExpert(VelocityNet):
    def __init__(self, cfg: PiHeadConfig):
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        adanorm = cfg.time_conditioning == "adanorm"
        self.layers = nn.ModuleList(
            Block(
                w, cfg.num_heads, cfg.mlp_ratio, self_attn=True, ctx_dim=cfg.feature_dim, cond_dim=w if adanorm else 0
            )
            for _ in range(cfg.num_layers)
        )
        self.taps = [tap_of_layer(i, cfg.num_layers, cfg.num_taps) for i in range(cfg.num_layers)]
        self.state_in = nn.Linear(cfg.state_dim, w) if cfg.state_dim else None
        self.action_in = nn.Linear(cfg.action_dim, w)
        self.action_pos = nn.Parameter(torch.zeros(cfg.horizon, w))
        if adanorm:
            self.time_mlp = MLP(w, w, w)  # time embedding -> adaptive-norm conditioning
        else:
            self.action_time_mlp = MLP(2 * w, w, w)  # [action token, time embedding] -> token
        self.norm_out = nn.LayerNorm(w)
        self.action_out = nn.Linear(w, cfg.action_dim)
        n_state = 1 if cfg.state_dim else 0
        n = n_state + cfg.horizon
        # Block-causal suffix: the state token sees only itself; action tokens see the state and each other.
        mask = torch.ones(n, n, dtype=torch.bool)
        mask[:n_state, n_state:] = False
        self.register_buffer("suffix_mask", mask[None], persistent=False)  # (1, N, N)

    def encode(self, features, state):
        prefix = [layer.context_kv(features.hidden[:, tap]) for layer, tap in zip(self.layers, self.taps, strict=True)]
        state_tok = self.state_in(state)[:, None] if self.state_in is not None else None  # (B, 1, W)
        return {"prefix_kv": prefix, "prefix_mask": features.mask, "state_tok": state_tok}

    def forward(self, x_t, t, ctx):
        cfg = self.cfg
        temb = sinusoidal_embedding(t, cfg.width, cfg.time_min_period, cfg.time_max_period).to(x_t.dtype)  # (B, W)
        tokens = self.action_in(x_t) + self.action_pos  # (B, H, W)
        if cfg.time_conditioning == "mlp":
            tokens = self.action_time_mlp(torch.cat([tokens, temb[:, None].expand_as(tokens)], dim=-1))
            cond = None
        else:
            cond = self.time_mlp(temb)  # (B, W)
            if ctx.get("extra_cond") is not None:  # a head's own conditioning (MeanFlow: the interval's end)
                cond = cond + ctx["extra_cond"]
        if ctx["state_tok"] is not None:
            tokens = torch.cat([ctx["state_tok"], tokens], dim=1)  # (B, 1 + H, W)
        for layer, kv in zip(self.layers, ctx["prefix_kv"], strict=True):
            tokens = layer(tokens, cond=cond, ctx_kv=kv, ctx_mask=ctx["prefix_mask"], self_mask=self.suffix_mask)
        return self.action_out(self.norm_out(tokens[:, -cfg.horizon :]))  # (B, H, A)


@register_head("pi")
class PiHead(FlowMatchingHead):
    config_class = PiHeadConfig

    def __init__(self, config: PiHeadConfig):
        super().__init__(config)
        self.net = PiExpert(config)
