"""Transformer pieces shared by the heads: time embedding, attention with precomputed context
key/values, and one pre-norm block that is self-attention, cross-attention or both (joint).

Context key/values (projected from backbone features) are computed once per call with
``Block.context_kv`` and passed to every step; nothing here recomputes them.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def sinusoidal_embedding(t: torch.Tensor, dim: int, min_period: float, max_period: float) -> torch.Tensor:
    """(B,) positions -> (B, dim) sin/cos features with periods spaced geometrically in [min, max]."""
    if dim % 2:
        raise ValueError(f"sinusoidal embedding dim must be even, got {dim}")
    fraction = torch.linspace(0.0, 1.0, dim // 2, device=t.device, dtype=torch.float32)
    period = min_period * (max_period / min_period) ** fraction  # (dim/2,)
    angle = t.float()[:, None] * (2 * math.pi / period)[None, :]  # (B, dim/2)
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1)


def tap_of_layer(layer: int, num_layers: int, num_taps: int) -> int:
    """The backbone tap (0 = shallowest) that head layer ``layer`` of ``num_layers`` reads.

    The first layer reads the shallowest tap and the last layer the deepest. With at least as many layers
    as taps, consecutive layers are grouped over the taps (``layer * K // N``: every tap read, groups
    differ by at most one layer). With fewer layers, they read taps spread from shallowest to deepest
    (``layer * (K - 1) // (N - 1)``; one layer reads the deepest tap), so the deepest is never skipped.
    """
    if not 0 <= layer < num_layers or num_taps < 1:
        got = f"layer={layer}, num_layers={num_layers}, num_taps={num_taps}"
        raise ValueError(f"tap_of_layer needs 0 <= layer < num_layers and num_taps >= 1, got {got}")
    if num_layers >= num_taps:
        return layer * num_taps // num_layers
    if num_layers == 1:
        return num_taps - 1
    return layer * (num_taps - 1) // (num_layers - 1)


class MLP(nn.Sequential):
    def __init__(self, d_in: int, hidden: int, d_out: int):
        super().__init__(nn.Linear(d_in, hidden), nn.SiLU(), nn.Linear(hidden, d_out))


def split_heads(x: torch.Tensor, num_heads: int) -> torch.Tensor:
    b, n, w = x.shape
    return x.view(b, n, num_heads, w // num_heads).transpose(1, 2)  # (B, nh, N, hd)


class AdaNorm(nn.Module):
    """LayerNorm whose scale and shift come from a conditioning vector (adaLN); identity modulation at init."""

    def __init__(self, width: int, cond_dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(width, elementwise_affine=False)
        self.modulation = nn.Linear(cond_dim, 2 * width)
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:  # x (B, N, W), cond (B, C)
        scale, shift = self.modulation(cond).unsqueeze(1).chunk(2, dim=-1)  # (B, 1, W) each
        return self.norm(x) * (1 + scale) + shift


class Block(nn.Module):
    """Pre-norm transformer block.

    - ``self_attn``: tokens attend to themselves (with an optional (B|1, N, N) mask);
    - ``ctx_dim > 0``: tokens also attend to key/values projected from a context of that width
      (read-only: the context is never updated here). Both on = joint attention (openpi's expert).
    - ``cond_dim > 0``: both norms are adaptive on a conditioning vector (e.g. the time embedding).
    """

    def __init__(self, width: int, num_heads: int, mlp_ratio: float, *, self_attn=True, ctx_dim=0, cond_dim=0):
        super().__init__()
        if width % num_heads:
            raise ValueError(f"width {width} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.self_attn = self_attn
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(width, 2 * width) if self_attn else None
        if ctx_dim:
            self.ctx_norm = nn.LayerNorm(ctx_dim)
            self.ctx_kv = nn.Linear(ctx_dim, 2 * width)
        else:
            self.ctx_kv = None
        self.attn_out = nn.Linear(width, width)
        self.norm1 = AdaNorm(width, cond_dim) if cond_dim else nn.LayerNorm(width)
        self.norm2 = AdaNorm(width, cond_dim) if cond_dim else nn.LayerNorm(width)
        self.mlp = MLP(width, int(width * mlp_ratio), width)

    def context_kv(self, ctx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, L, ctx_dim) -> key and value (B, nh, L, hd) each. Call once per sampling call."""
        k, v = self.ctx_kv(self.ctx_norm(ctx)).chunk(2, dim=-1)
        return split_heads(k, self.num_heads), split_heads(v, self.num_heads)

    def _norm(self, norm, x, cond):
        return norm(x, cond) if isinstance(norm, AdaNorm) else norm(x)

    def forward(
        self,
        x: torch.Tensor,  # (B, N, W)
        *,
        cond: torch.Tensor | None = None,  # (B, C)
        ctx_kv: tuple[torch.Tensor, torch.Tensor] | None = None,  # (B, nh, L, hd) x2
        ctx_mask: torch.Tensor | None = None,  # (B, L) bool
        self_mask: torch.Tensor | None = None,  # (B|1, N, N) bool, True = may attend
    ) -> torch.Tensor:
        b, n, _ = x.shape
        h = self._norm(self.norm1, x, cond)
        q = split_heads(self.q(h), self.num_heads)  # (B, nh, N, hd)
        keys, values, masks = [], [], []
        if ctx_kv is not None:
            keys.append(ctx_kv[0])
            values.append(ctx_kv[1])
            length = ctx_kv[0].shape[2]
            m = ctx_mask if ctx_mask is not None else torch.ones(b, length, dtype=torch.bool, device=x.device)
            masks.append(m[:, None, :].expand(b, n, length))  # (B, N, L)
        if self.kv is not None:
            k, v = self.kv(h).chunk(2, dim=-1)
            keys.append(split_heads(k, self.num_heads))
            values.append(split_heads(v, self.num_heads))
            m = self_mask if self_mask is not None else torch.ones(1, n, n, dtype=torch.bool, device=x.device)
            masks.append(m.expand(b, n, n))
        mask = torch.cat(masks, dim=-1)[:, None]  # (B, 1, N, L + N)
        out = F.scaled_dot_product_attention(q, torch.cat(keys, 2), torch.cat(values, 2), attn_mask=mask)
        x = x + self.attn_out(out.transpose(1, 2).reshape(b, n, -1))  # (B, N, W)
        return x + self.mlp(self._norm(self.norm2, x, cond))
