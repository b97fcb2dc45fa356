"""L1 regression of the whole chunk, after OpenVLA-OFT's action head: no noise, no steps.

The network (the GR00T-style DiT by default, the Pi-style expert as an option: the same networks the flow heads
use for their velocity) reads the features and the state once and decodes all H x A actions in parallel; its
action-token input is zeros and its time input 0, so the only thing it can learn is the chunk as a function of
the observation. Loss: the mean absolute error over real entries (OpenVLA-OFT trains with L1). It is the zero-step
lower bound on a head's latency and the deterministic baseline a one-step generative head must be compared with;
``num_steps`` is accepted for the common interface and changes nothing.

OpenVLA-OFT decodes from the LLM's own hidden states at empty action-token positions through an MLP; here the
backbone only supplies features (the project's contract), so the decoder is a small cross-attending network.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from vla_adapter.heads.base import ActionHead, HeadConfig, expand_action_mask, register_head
from vla_adapter.heads.flow import Network


def _networks() -> dict:
    from vla_adapter.heads.flow_inn import VELOCITY_NETS  # the same two networks

    return VELOCITY_NETS


@dataclass
class L1HeadConfig(HeadConfig):
    network: Network = "groot"  # the decoder: 'groot' (DiT) | 'pi' (action expert)
    network_options: dict = field(default_factory=dict)  # its architecture options (e.g. {"width": 128})
    num_steps: int = 1  # for the common interface only: the chunk is decoded in one pass whatever it is

    def __post_init__(self):
        super().__post_init__()
        self.network_config()  # validates the nested options now, with the network's own messages

    def network_config(self):
        from vla_adapter.heads.flow_inn import network_config

        return network_config(self.network, self.network_options, self, what="network")


@register_head("l1")
class L1Head(ActionHead):
    config_class = L1HeadConfig
    steps_matter = False

    def __init__(self, config: L1HeadConfig):
        super().__init__(config)
        _, net_class = _networks()[config.network]
        self.net = net_class(config.network_config())

    def _decode(self, features, state) -> torch.Tensor:  # (B, H, A)
        cfg = self.config
        b = features.hidden.shape[0]
        ctx = self.net.encode(features, state)
        blank = features.hidden.new_zeros(b, cfg.horizon, cfg.action_dim)  # (B, H, A): no noise, no sample
        return self.net(blank, features.hidden.new_zeros(b), ctx)

    def draw_noise_and_time(self, batch_size: int, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Nothing is random in this head: zeros, so the trainer's per-sample draws work unchanged."""
        cfg = self.config
        return torch.zeros(batch_size, cfg.horizon, cfg.action_dim, device=device), torch.zeros(
            batch_size, device=device
        )

    def compute_loss(self, features, actions, state=None, action_mask=None, noise=None, time=None):
        """``noise`` and ``time`` are accepted for the common interface and unused."""
        self.check_inputs(features, state, actions)
        mask = expand_action_mask(action_mask, actions)  # (B, H, A) float
        err = (self._decode(features, state) - actions * mask).abs() * mask
        loss = err.sum() / mask.sum().clamp_min(1.0)
        return {"loss": loss, "l1_loss": loss.detach()}

    def sample_actions(self, features, state=None, num_steps=None, noise=None, generator=None):
        """The chunk in one pass: no noise, so ``noise`` / ``generator`` change nothing."""
        self.check_inputs(features, state)
        return self._decode(features, state)
