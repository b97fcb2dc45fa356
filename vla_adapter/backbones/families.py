"""The family-specific part of a VLM backbone, chosen by the model's config class name (never by a path).

A family only says how the prompt is written and where the images go, which modules LoRA adapts by default,
and where the vision tower lives (so LoRA leaves it alone unless asked). Everything else — the processor, the
forward, ``hidden_states`` — is the model's own. A model whose config class is not in :data:`FAMILIES` gets
:data:`GENERIC`: the processor's chat template, the usual attention / MLP projection names, and any module
whose name contains ``vision`` / ``visual`` counted as the vision tower.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import nn

PROMPT_STYLES = ("chat", "prefix")


@dataclass(frozen=True)
class Family:
    name: str  # shown in errors and benchmarks
    prompt: str  # 'chat': the processor's chat template, one image part per camera, then the text;
    # 'prefix': the processor's image token once per camera, then the raw instruction (PaliGemma)
    lora_targets: tuple[str, ...]  # default LoRA target module names (suffixes of module names)
    vision_prefixes: tuple[str, ...]  # module-name prefixes of the vision tower and its projector

    def __post_init__(self):
        if self.prompt not in PROMPT_STYLES:
            raise ValueError(f"Family.prompt must be one of {PROMPT_STYLES}, got {self.prompt!r}")


_DECODER = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")  # Llama-style names

FAMILIES: dict[str, Family] = {
    "Qwen3VLConfig": Family("Qwen3-VL", "chat", _DECODER, ("model.visual",)),
    "Qwen2_5_VLConfig": Family("Qwen2.5-VL", "chat", _DECODER, ("model.visual",)),
    "Qwen2VLConfig": Family("Qwen2-VL", "chat", _DECODER, ("model.visual",)),
    "Idefics3Config": Family("Idefics3", "chat", _DECODER, ("model.vision_model", "model.connector")),
    "SmolVLMConfig": Family("SmolVLM", "chat", _DECODER, ("model.vision_model", "model.connector")),
    "PaliGemmaConfig": Family("PaliGemma", "prefix", _DECODER, ("model.vision_tower", "model.multi_modal_projector")),
}
GENERIC = Family("generic", "chat", _DECODER, ())


def family_of(model: nn.Module) -> Family:
    """The :class:`Family` of a (possibly peft-wrapped) model, keyed by its config class name."""
    return FAMILIES.get(type(model.config).__name__, GENERIC)


def is_vision_module(name: str, family: Family) -> bool:
    """Whether a module name (as in ``model.named_modules()`` of the unwrapped model) is in the vision tower."""
    if family.vision_prefixes:
        return any(name == p or name.startswith(p + ".") for p in family.vision_prefixes)
    return "vision" in name or "visual" in name


def find_decoder(model: nn.Module, num_layers: int) -> tuple[nn.Module, str]:
    """(parent, attribute) of the text decoder's layer list: the ``nn.ModuleList`` of ``num_layers`` blocks
    outside the vision tower (``model.model.language_model.layers`` for Qwen-VL, ``...text_model.layers`` for
    Idefics3)."""
    family = family_of(model)
    found = []
    for name, module in model.named_modules():
        for attr, child in module.named_children():
            full = f"{name}.{attr}" if name else attr
            if isinstance(child, nn.ModuleList) and len(child) == num_layers and not is_vision_module(full, family):
                if attr == "layers":
                    found.append((module, attr, full))
    if len(found) != 1:
        names = [f for _, _, f in found]
        raise RuntimeError(
            f"cannot find the text decoder's layer list in {type(model).__name__} "
            f"(want one nn.ModuleList named 'layers' of {num_layers} blocks, found {names})"
        )
    return found[0][0], found[0][1]
