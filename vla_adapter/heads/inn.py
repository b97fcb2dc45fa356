"""An additive-coupling invertible network (NICE, Dinh et al. 2014), as the paper's adapter uses.

Each block keeps one part of the vector and shifts the other by a network of the kept part
(and an optional conditioning vector): y_a = x_a, y_b = x_b + f(x_a, c). The inverse subtracts the same
shift, so it is exact, and every Jacobian is unit-triangular: det = 1. The last layer of every f starts
at zero, so the whole network is the identity at initialisation.

Precision: both directions run in (at least) fp32 with autocast off, whatever the caller's autocast, and
return the input's dtype. Under bf16 autocast the shifts would otherwise be bf16 (``index_add`` refuses to
add them to an fp32 vector) and the inverse would no longer undo the forward map to fp32 accuracy.
"""

from __future__ import annotations

from typing import Literal, get_args

import torch
from torch import nn

Partition = Literal["alternate", "permute"]  # which entries each block keeps: every other one, or a random half
PARTITIONS = get_args(Partition)


class AdditiveCouplingINN(nn.Module):
    def __init__(
        self,
        dim: int,
        num_blocks: int = 4,
        hidden: int = 256,
        cond_dim: int = 0,
        partition: str = "alternate",
        seed: int | None = None,
    ):
        """
        dim: size of the vectors it maps (>= 2; odd is fine). num_blocks: coupling blocks.
        hidden: width of each coupling network. cond_dim: size of the conditioning vector (0 = none).
        partition: 'alternate' (even / odd entries, swapped every block) or 'permute' (a fixed random
        split per pair of blocks, swapped within the pair, drawn from ``seed``, or with None from the global RNG,
        which ``VLAPolicy`` seeds with ``PolicyConfig.seed`` before building its head; stored as buffers, so
        saved checkpoints keep it). Either way every entry is shifted at least once per two blocks.
        """
        super().__init__()
        if dim < 2:
            raise ValueError(f"AdditiveCouplingINN needs dim >= 2, got {dim}")
        if num_blocks < 1 or hidden < 1 or cond_dim < 0:
            raise ValueError(
                f"bad AdditiveCouplingINN sizes: num_blocks={num_blocks}, hidden={hidden}, cond_dim={cond_dim}"
            )
        if partition not in PARTITIONS:
            raise ValueError(f"partition must be one of {PARTITIONS}, got {partition!r}")
        self.dim, self.cond_dim = dim, cond_dim
        gen = None if seed is None else torch.Generator().manual_seed(seed)
        self.nets = nn.ModuleList()
        for i in range(num_blocks):
            if partition == "alternate":
                idx = torch.arange(dim)
                keep, shift = (idx[i % 2 :: 2], idx[1 - i % 2 :: 2])
            else:  # a fresh random split every two blocks; the second of the pair swaps its halves
                if i % 2 == 0:
                    perm = torch.randperm(dim, generator=gen)
                a, b = perm[: dim // 2].sort().values, perm[dim // 2 :].sort().values
                keep, shift = (a, b) if i % 2 == 0 else (b, a)
            self.register_buffer(f"keep_{i}", keep.clone(), persistent=True)  # own storage (safetensors)
            self.register_buffer(f"shift_{i}", shift.clone(), persistent=True)
            net = nn.Sequential(
                nn.Linear(len(keep) + cond_dim, hidden),
                nn.SiLU(),
                nn.Linear(hidden, hidden),
                nn.SiLU(),
                nn.Linear(hidden, len(shift)),
            )
            nn.init.zeros_(net[-1].weight)
            nn.init.zeros_(net[-1].bias)
            self.nets.append(net)

    def _parts(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        return getattr(self, f"keep_{i}"), getattr(self, f"shift_{i}")

    def _shift(self, i: int, x: torch.Tensor, cond: torch.Tensor | None) -> torch.Tensor:
        keep, _ = self._parts(i)
        inp = x[:, keep]  # (B, |keep|)
        if self.cond_dim:
            if cond is None or cond.shape != (x.shape[0], self.cond_dim):
                raise ValueError(
                    f"this INN needs cond of shape (B, {self.cond_dim}), "
                    f"got {None if cond is None else tuple(cond.shape)}"
                )
            inp = torch.cat([inp, cond], dim=-1)
        return self.nets[i](inp)  # (B, |shift|)

    def _check(self, x: torch.Tensor) -> None:
        if x.dim() != 2 or x.shape[1] != self.dim:
            raise ValueError(f"AdditiveCouplingINN expects (B, {self.dim}), got {tuple(x.shape)}")

    def _couple(self, x: torch.Tensor, cond: torch.Tensor | None, sign: float) -> torch.Tensor:
        """The blocks in order (sign +1, forward) or in reverse (sign -1, inverse), in fp32 or wider."""
        self._check(x)
        dtype = torch.promote_types(x.dtype, torch.float32)
        with torch.autocast(device_type=x.device.type, enabled=False):
            z = x.to(dtype)  # (B, dim)
            c = None if cond is None else cond.to(dtype)  # (B, cond_dim)
            for i in range(len(self.nets)) if sign > 0 else reversed(range(len(self.nets))):
                _, shift = self._parts(i)
                z = z.index_add(1, shift, sign * self._shift(i, z, c))
        return z.to(x.dtype)

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:  # (B, dim) -> (B, dim)
        return self._couple(x, cond, 1.0)

    def inverse(self, y: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:  # (B, dim) -> (B, dim)
        return self._couple(y, cond, -1.0)
