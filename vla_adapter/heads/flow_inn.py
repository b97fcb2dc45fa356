"""Flow matching + INN adapter: the paper's head (Section 2.3), one step by default.

A velocity network v(x_t, t | o) (the GR00T-style DiT by default, the Pi-style expert as an option)
gives the one-step estimate x̂ = x_t + (1 - t) v. An additive-coupling INN g maps it to a latent,
which is projected onto the sphere and mapped back:

    y = g(x̂),  ỹ = r * y / ||y||,  x_pre = g⁻¹(ỹ)   (x_pre is the action chunk; the paper has r = 1)

Loss: ||x_pre - x1||² + ||ỹ - g(x1)||² + alpha * L_FM. The INN acts on the flattened chunk (H * A).
With N > 1 steps, Euler runs to t = (N-1)/N, the one-step estimate from there equals the last Euler
step, and the adapter is applied to the result.

Masking: the data-space and flow terms are masked per entry. The latent term compares whole chunks
(g mixes every entry), so it is averaged over the chunks with no padded step; a batch whose chunks all
have padding has a latent term of 0. Action masks must therefore be per step: (B, H), or (B, H, A) equal
along A. A mask that pads some dims of a step is refused with a ValueError: such a chunk has no latent
target (g would mix its padded dims into its real ones), and at inference the head could not keep its
untrained padded dims out of the adapter either.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch
from torch import nn

from vla_adapter.fields import checked, non_negative, positive
from vla_adapter.heads.base import register_head
from vla_adapter.heads.flow import (
    FlowHeadConfig,
    FlowMatchingHead,
    Network,
    TimeSchedule,
    masked_mse,
    one_step_estimate,
)
from vla_adapter.heads.groot import GrootDiT, GrootHeadConfig
from vla_adapter.heads.inn import AdditiveCouplingINN, Partition
from vla_adapter.heads.pi import PiExpert, PiHeadConfig

VELOCITY_NETS = {"groot": (GrootHeadConfig, GrootDiT), "pi": (PiHeadConfig, PiExpert)}  # the names of flow.Network
# Fields of the velocity network's config that belong to the flow, not to the network: taken from the head's.
_FLOW_FIELDS = {f.name for f in dataclasses.fields(FlowHeadConfig)}


def network_config(name: str, options: dict, head_config, what: str = "velocity"):
    """The config of network ``name`` ('groot' | 'pi') with architecture ``options``; its sizes (and, for a
    flow head, its flow settings) come from ``head_config``. Unknown options: one ValueError naming them."""
    net_config, _ = VELOCITY_NETS[name]
    allowed = {f.name for f in dataclasses.fields(net_config)} - _FLOW_FIELDS
    unknown = sorted(set(options) - allowed)
    if unknown:
        raise ValueError(f"unknown {what} option(s) {unknown} for {name!r}; options: {sorted(allowed)}")
    shared = {f.name: getattr(head_config, f.name) for f in dataclasses.fields(head_config) if f.name in _FLOW_FIELDS}
    return net_config(**shared, **options)


@dataclass
class FlowINNHeadConfig(FlowHeadConfig):
    velocity_net: Network = "groot"  # the velocity network: 'groot' (DiT) | 'pi' (action expert)
    velocity: dict = field(default_factory=dict)  # its architecture options (e.g. {"width": 128, "num_blocks": 4})
    inn_blocks: int = checked(4, "> 0", positive)  # additive coupling blocks
    inn_hidden: int = checked(256, "> 0", positive)  # width of each coupling network
    inn_partition: Partition = "alternate"
    condition_adapter: bool = True  # condition the INN on pooled backbone features (the paper's LIBERO setting)
    adapter_cond_dim: int = checked(64, "> 0", positive)  # size of that conditioning vector
    sphere_radius: float = checked(1.0, "> 0", positive)  # r of the latent sphere (the paper: the unit sphere)
    alpha: float = checked(1.0, ">= 0", non_negative)  # weight of the flow-matching loss
    num_steps: int = 1  # default inference steps
    time_schedule: TimeSchedule = "uniform"  # t ~ U[0, 1], as in the paper

    def __post_init__(self):
        super().__post_init__()
        if self.horizon * self.action_dim < 2:
            raise ValueError("FlowINNHeadConfig needs horizon * action_dim >= 2 for the INN")
        self.velocity_config()  # validates the nested options now, with the network's own messages

    def velocity_config(self):
        return network_config(self.velocity_net, self.velocity, self)


@register_head("flow_inn")
class FlowINNHead(FlowMatchingHead):
    config_class = FlowINNHeadConfig

    def __init__(self, config: FlowINNHeadConfig):
        super().__init__(config)
        _, net_class = VELOCITY_NETS[config.velocity_net]
        self.net = net_class(config.velocity_config())
        dim = config.horizon * config.action_dim
        cond_dim = config.adapter_cond_dim if config.condition_adapter else 0
        self.adapter_cond = nn.Linear(config.feature_dim, cond_dim) if cond_dim else None
        self.inn = AdditiveCouplingINN(
            dim,
            num_blocks=config.inn_blocks,
            hidden=config.inn_hidden,
            cond_dim=cond_dim,
            partition=config.inn_partition,
        )

    def compute_loss(self, features, actions, state=None, action_mask=None, noise=None, time=None):
        if action_mask is not None and action_mask.dim() == 3:
            m = action_mask.bool()  # (B, H, A|1)
            if (m != m[..., :1]).any():
                raise ValueError(
                    "flow_inn needs a per-step action mask ((B, H), or (B, H, A) equal along A): its adapter mixes "
                    "every entry of a chunk, so dims padded within a step have no latent target; pad whole steps"
                )
        return super().compute_loss(features, actions, state, action_mask, noise=noise, time=time)

    def encode(self, features, state):
        ctx = super().encode(features, state)
        ctx["adapter_cond"] = self.adapter_cond(features.pooled(-1)) if self.adapter_cond is not None else None
        return ctx

    def adapt(self, x_hat: torch.Tensor, cond) -> tuple[torch.Tensor, torch.Tensor]:
        """x̂ (B, H, A) -> (x_pre (B, H, A), ỹ (B, H*A))."""
        b = x_hat.shape[0]
        # fp32 with autocast off (a bf16 norm or shift would break the exact round trip); x_pre in x̂'s dtype
        with torch.autocast(device_type=x_hat.device.type, enabled=False):
            x = x_hat.reshape(b, -1).to(torch.promote_types(x_hat.dtype, torch.float32))  # (B, H*A)
            y = self.inn(x, cond)  # (B, H*A)
            y_sphere = self.config.sphere_radius * y / y.norm(dim=-1, keepdim=True).clamp_min(1e-6)
            x_pre = self.inn.inverse(y_sphere, cond)  # (B, H*A)
        return x_pre.view_as(x_hat).to(x_hat.dtype), y_sphere

    def loss_terms(self, flow_loss, *, x_t, t, v, x1, mask, ctx):
        cond = ctx["adapter_cond"]
        # padded entries of the estimate are untrained: give the INN the (zeroed) target there, so they cannot
        # move the sphere projection of the real entries
        x_hat = torch.where(mask > 0, one_step_estimate(x_t, v, t), x1)  # (B, H, A)
        x_pre, y_sphere = self.adapt(x_hat, cond)
        recon = masked_mse(x_pre, x1, mask)
        y1 = self.inn(x1.reshape(x1.shape[0], -1), cond)  # (B, H*A)
        full = (mask.flatten(1).min(dim=1).values > 0).to(y1.dtype)[:, None].expand_as(y1)  # (B, H*A): unpadded chunks
        latent = masked_mse(y_sphere, y1, full)
        loss = recon + latent + self.config.alpha * flow_loss
        return {
            "loss": loss,
            "flow_loss": flow_loss.detach(),
            "recon_loss": recon.detach(),
            "latent_loss": latent.detach(),
        }

    def finish(self, x, ctx):
        return self.adapt(x, ctx["adapter_cond"])[0]
