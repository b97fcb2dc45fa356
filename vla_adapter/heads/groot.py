"""GR00T-style head, after Isaac-GR00T N1.5's flow-matching action head.

Backbone tokens go through a projection, LayerNorm and a small self-attention stack (once per call).
A DiT then runs over [state token, learned future tokens, action tokens + position embeddings]; its
blocks alternate cross-attention to the backbone tokens (grouped over the K taps) and self-attention,
with adaptive LayerNorm on the time embedding. As in GR00T, time is discretized into buckets before the
sinusoidal embedding, and an MLP decodes the action tokens. 4 Euler steps by default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from vla_adapter.fields import checked, non_negative, positive
from vla_adapter.heads.base import register_head
from vla_adapter.heads.flow import FlowHeadConfig, FlowMatchingHead, TimeSchedule, VelocityNet
from vla_adapter.heads.layers import MLP, AdaNorm, Block, sinusoidal_embedding, tap_of_layer


@dataclass
class GrootHeadConfig(FlowHeadConfig):
    width: int = checked(256, "> 0", positive)  # DiT token width (backbone tokens are projected to it)
    num_blocks: int = checked(6, "> 0", positive)  # DiT blocks, alternating cross- and self-attention (cross first)
    num_heads: int = checked(4, "> 0", positive)  # attention heads
    mlp_ratio: float = checked(4.0, "> 0", positive)  # MLP hidden = width * mlp_ratio
    # self-attention layers over the backbone tokens (GR00T's vl_self_attention)
    num_context_layers: int = checked(2, ">= 0", non_negative)
    # learned tokens between the state and the actions (GR00T: 32)
    num_future_tokens: int = checked(8, ">= 0", non_negative)
    # t is discretized to floor(t * buckets) before embedding, as in GR00T; 0 = t itself
    num_time_buckets: int = checked(1000, ">= 0", non_negative)
    num_steps: int = 4  # default inference steps
    time_schedule: TimeSchedule = "groot_beta"  # GR00T's (s - Beta(1.5, 1)) / s with s = 0.999
    state_in_adaln: bool = False  # also add the state's embedding to the adaLN conditioning (GR00T: token only)

    def __post_init__(self):
        super().__post_init__()
        if self.width % self.num_heads or self.width % 2:
            raise ValueError(
                f"GrootHeadConfig.width {self.width} must be even and divisible by num_heads {self.num_heads}"
            )


class GrootDiT(VelocityNet):
    def __init__(self, cfg: GrootHeadConfig):
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        self.context_in = nn.Linear(cfg.feature_dim, w)
        self.context_norm = nn.LayerNorm(w)
        self.context_layers = nn.ModuleList(
            Block(w, cfg.num_heads, cfg.mlp_ratio, self_attn=True) for _ in range(cfg.num_context_layers)
        )
        # Even blocks cross-attend to the backbone tokens, odd blocks self-attend (GR00T's interleaving).
        self.blocks = nn.ModuleList(
            Block(w, cfg.num_heads, cfg.mlp_ratio, self_attn=i % 2 == 1, ctx_dim=w if i % 2 == 0 else 0, cond_dim=w)
            for i in range(cfg.num_blocks)
        )
        cross = [i for i in range(cfg.num_blocks) if i % 2 == 0]
        self.block_tap = {i: tap_of_layer(j, len(cross), cfg.num_taps) for j, i in enumerate(cross)}
        self.state_in = MLP(cfg.state_dim, w, w) if cfg.state_dim else None
        self.future_tokens = nn.Parameter(torch.randn(cfg.num_future_tokens, w) * 0.02)
        self.action_w1 = nn.Linear(cfg.action_dim, w)
        self.action_w2 = nn.Linear(2 * w, w)
        self.action_w3 = nn.Linear(w, w)
        self.action_pos = nn.Parameter(torch.zeros(cfg.horizon, w))
        self.time_mlp = MLP(w, w, w)  # time embedding -> adaLN conditioning
        self.state_cond = MLP(cfg.state_dim, w, w) if cfg.state_dim and cfg.state_in_adaln else None
        self.norm_out = AdaNorm(w, w)
        self.decoder = MLP(w, w, cfg.action_dim)

    def encode(self, features, state):
        b, k, length, _ = features.hidden.shape
        ctx = self.context_norm(self.context_in(features.hidden)).reshape(b * k, length, -1)  # (B*K, L, W)
        pad = features.mask.repeat_interleave(k, dim=0)  # (B*K, L)
        for layer in self.context_layers:
            ctx = layer(ctx, self_mask=pad[:, None, :])
        ctx = ctx.view(b, k, length, -1)  # (B, K, L, W)
        kv = {i: self.blocks[i].context_kv(ctx[:, tap]) for i, tap in self.block_tap.items()}
        prefix = [self.future_tokens.expand(b, -1, -1)]
        if self.state_in is not None:
            prefix.insert(0, self.state_in(state)[:, None])  # (B, 1, W)
        cond = self.state_cond(state) if self.state_cond is not None else None  # (B, W)
        return {"kv": kv, "mask": features.mask, "prefix": torch.cat(prefix, dim=1), "state_cond": cond}

    def forward(self, x_t, t, ctx):
        cfg = self.cfg
        if cfg.num_time_buckets:
            buckets = torch.floor(t * cfg.num_time_buckets).clamp(max=cfg.num_time_buckets - 1)  # (B,)
        else:  # continuous t (MeanFlow differentiates through the embedding; a floor has no derivative)
            buckets = t
        # GR00T's frequencies exp(-i ln(1e4) / half) as periods 2π .. 2π·1e4 (a period of 1 is constant on integers)
        temb = sinusoidal_embedding(buckets, cfg.width, 2 * math.pi, 2 * math.pi * 1e4).to(x_t.dtype)  # (B, W)
        a = self.action_w1(x_t)  # (B, H, W)
        a = self.action_w2(torch.cat([a, temb[:, None].expand_as(a)], dim=-1))
        a = self.action_w3(nn.functional.silu(a)) + self.action_pos  # (B, H, W)
        tokens = torch.cat([ctx["prefix"], a], dim=1)  # (B, n_prefix + H, W)
        cond = self.time_mlp(temb)  # (B, W)
        if ctx["state_cond"] is not None:
            cond = cond + ctx["state_cond"]
        if ctx.get("extra_cond") is not None:  # a head's own conditioning (MeanFlow: the interval's end)
            cond = cond + ctx["extra_cond"]
        for i, block in enumerate(self.blocks):
            if i in ctx["kv"]:
                tokens = block(tokens, cond=cond, ctx_kv=ctx["kv"][i], ctx_mask=ctx["mask"])
            else:
                tokens = block(tokens, cond=cond)
        return self.decoder(self.norm_out(tokens[:, -cfg.horizon :], cond))  # (B, H, A)


@register_head("groot")
class GrootHead(FlowMatchingHead):
    config_class = GrootHeadConfig

    def __init__(self, config: GrootHeadConfig):
        super().__init__(config)
        self.net = GrootDiT(config)
