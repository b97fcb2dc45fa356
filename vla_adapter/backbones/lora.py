"""LoRA on a :class:`VLMBackbone` via peft: the text decoder by default, the vision tower only when asked."""

from __future__ import annotations

from collections.abc import Sequence

from vla_adapter.backbones.families import is_vision_module


def lora_module_names(model, targets: Sequence[str], include_vision: bool) -> list[str]:
    """Full names of the ``nn.Linear`` modules of ``model`` whose name ends with one of ``targets``."""
    from torch import nn

    from vla_adapter.backbones.families import family_of

    family = family_of(model)
    names = [
        name
        for name, module in model.named_modules()
        if isinstance(module, nn.Linear)
        and any(name == t or name.endswith("." + t) for t in targets)
        and (include_vision or not is_vision_module(name, family))
    ]
    if not names:
        where = "" if include_vision else " outside the vision tower"
        raise ValueError(
            f"LoRA targets {list(targets)} match no linear module of {type(model).__name__}{where}; "
            f"name module suffixes such as 'q_proj' (see model.named_modules())"
        )
    return names


def apply_lora(backbone, targets: Sequence[str], rank: int, alpha: float, include_vision: bool = False) -> list[str]:
    """Wrap ``backbone.model`` in a peft LoRA model in place; returns the adapted module names.

    ``targets``: module-name suffixes (empty = the family's defaults). Base weights are frozen by peft; only
    the ``lora_A`` / ``lora_B`` matrices train.
    """
    from peft import LoraConfig, get_peft_model

    targets = list(targets) or list(backbone.family.lora_targets)
    names = lora_module_names(backbone.model, targets, include_vision)
    config = LoraConfig(r=rank, lora_alpha=alpha, lora_dropout=0.0, target_modules=names, bias="none")
    backbone.model = get_peft_model(backbone.model, config)
    return names
