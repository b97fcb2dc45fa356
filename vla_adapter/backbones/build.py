"""Build the backbone a :class:`PolicyConfig` names: dtype, attention implementation, truncation, LoRA."""

from __future__ import annotations

from vla_adapter.backbones.tiny import build_tiny_qwen3_vl
from vla_adapter.backbones.tiny_families import build_tiny_paligemma, build_tiny_qwen2_5_vl, build_tiny_smolvlm
from vla_adapter.backbones.vlm import VLMBackbone

TINY = "tiny-qwen3-vl"
# Random-init models that build offline from ``config.seed`` (``backbone_options`` = the builder's overrides).
TINY_BUILDERS = {
    TINY: build_tiny_qwen3_vl,
    "tiny-qwen2.5-vl": build_tiny_qwen2_5_vl,
    "tiny-smolvlm": build_tiny_smolvlm,
    "tiny-paligemma": build_tiny_paligemma,
}


def build_backbone(config) -> VLMBackbone:
    """``config.backbone``: a name of ``TINY_BUILDERS`` or a hub id / local folder; then ``config.dtype``."""
    attn = {"attn_implementation": config.attn_implementation} if config.attn_implementation else {}
    if config.backbone in TINY_BUILDERS:
        size = {"image_size": config.image_size} if config.backbone == TINY else {}
        model, processor = TINY_BUILDERS[config.backbone](seed=config.seed, **size, **attn, **config.backbone_options)
        backbone = VLMBackbone(model.to(config.torch_dtype()), processor, layers=config.layers)
    else:
        options = {"dtype": config.torch_dtype(), **attn, **config.backbone_options}
        backbone = VLMBackbone.from_pretrained(config.backbone, layers=config.layers, **options)
    if config.attn_implementation:
        got = backbone.model.config._attn_implementation
        if got != config.attn_implementation:
            raise ValueError(f"attn_implementation {config.attn_implementation!r} was asked but the model uses {got!r}")
    return backbone
