"""Build the backbone a :class:`PolicyConfig` names."""

from __future__ import annotations

from vla_adapter.backbones.tiny import build_tiny_qwen3_vl
from vla_adapter.backbones.vlm import VLMBackbone

TINY = "tiny-qwen3-vl"


def build_backbone(config) -> VLMBackbone:
    """``config.backbone``: 'tiny-qwen3-vl' (random init from ``config.seed``, offline) or a hub id / local folder."""
    if config.backbone == TINY:
        model, processor = build_tiny_qwen3_vl(
            seed=config.seed, image_size=config.image_size, **config.backbone_options
        )
        return VLMBackbone(model, processor, layers=config.layers)
    return VLMBackbone.from_pretrained(config.backbone, layers=config.layers, **config.backbone_options)
