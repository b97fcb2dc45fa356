"""Backbones: a VLM wrapped to return tapped hidden states (:class:`VLMBackbone`), and a tiny offline Qwen3-VL.

transformers is imported lazily, inside the functions that need it.
"""

from vla_adapter.backbones.build import TINY, build_backbone
from vla_adapter.backbones.tiny import (
    ACCEPTED_OVERRIDES,
    build_tiny_qwen3_vl,
    load_qwen3_tokenizer,
    tiny_qwen3_vl_config,
    tiny_qwen3_vl_processor,
)
from vla_adapter.backbones.vlm import VLMBackbone, check_taps

__all__ = [
    "ACCEPTED_OVERRIDES",
    "TINY",
    "VLMBackbone",
    "build_backbone",
    "build_tiny_qwen3_vl",
    "check_taps",
    "load_qwen3_tokenizer",
    "tiny_qwen3_vl_config",
    "tiny_qwen3_vl_processor",
]
