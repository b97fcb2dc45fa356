"""Backbones: a VLM wrapped to return tapped hidden states (:class:`VLMBackbone`), per-family prompt formats
(:mod:`~vla_adapter.backbones.families`), LoRA (:mod:`~vla_adapter.backbones.lora`), and tiny offline
random-init Qwen3-VL, Qwen2.5-VL, SmolVLM (Idefics3) and PaliGemma (``TINY_BUILDERS``).

transformers and peft are imported lazily, inside the functions that need them.
"""

from vla_adapter.backbones.build import TINY, TINY_BUILDERS, build_backbone
from vla_adapter.backbones.families import FAMILIES, Family, family_of
from vla_adapter.backbones.lora import apply_lora
from vla_adapter.backbones.tiny import (
    ACCEPTED_OVERRIDES,
    build_tiny_qwen3_vl,
    load_qwen3_tokenizer,
    tiny_qwen3_vl_config,
    tiny_qwen3_vl_processor,
)
from vla_adapter.backbones.tiny_families import build_tiny_paligemma, build_tiny_qwen2_5_vl, build_tiny_smolvlm
from vla_adapter.backbones.vlm import VLMBackbone, check_taps

__all__ = [
    "ACCEPTED_OVERRIDES",
    "FAMILIES",
    "TINY",
    "TINY_BUILDERS",
    "Family",
    "VLMBackbone",
    "apply_lora",
    "build_backbone",
    "build_tiny_paligemma",
    "build_tiny_qwen2_5_vl",
    "build_tiny_qwen3_vl",
    "build_tiny_smolvlm",
    "check_taps",
    "family_of",
    "load_qwen3_tokenizer",
    "tiny_qwen3_vl_config",
    "tiny_qwen3_vl_processor",
]
