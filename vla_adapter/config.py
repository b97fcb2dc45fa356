"""Typed configuration of a policy. Every field has a default that works offline."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Literal

from vla_adapter.data.normalize import NORM_MODES
from vla_adapter.fields import checked, non_negative, positive, validate


@dataclass
class PolicyConfig:
    head: str = "flow_inn"  # registered head name: 'pi' | 'groot' | 'flow_inn'
    head_options: dict = field(default_factory=dict)  # the head's own config fields (see vla_adapter.heads)
    action_dim: int = checked(7, "> 0", positive)  # A: LIBERO's 6 end-effector deltas + gripper
    # S: LIBERO's eef position (3), axis-angle (3), gripper joints (2); 0 = no state
    state_dim: int = checked(8, ">= 0", non_negative)
    horizon: int = checked(8, "> 0", positive)  # H: actions predicted per chunk
    # actions executed from each chunk before predicting again (<= horizon)
    n_action_steps: int = checked(8, "> 0", positive)
    backbone: str = "tiny-qwen3-vl"  # a tiny random-init name (see backbones.TINY_BUILDERS) or a hub id / local folder
    backbone_options: dict = field(
        default_factory=dict
    )  # tiny builder overrides (e.g. num_hidden_layers) or from_pretrained kwargs (e.g. trust_remote_code)
    # tapped backbone layers, negative from the end
    layers: list[int] = checked(rule="a non-empty list", factory=lambda: [-3, -2, -1])
    image_keys: list[str] = checked(
        rule="a non-empty list", factory=lambda: ["observation.images.image", "observation.images.wrist_image"]
    )  # cameras, in the order the backbone sees them
    image_size: int = checked(128, "> 0", positive)  # each camera is resized to image_size² pixels by the processor
    state_key: str = "observation.state"  # batch / observation key of the robot state
    action_key: str = "action"  # batch key of the action chunk (B, H, A)
    task_key: str = "task"  # batch / observation key of the instructions (list of B strings)
    # 'full' (train backbone and head) | 'frozen' (backbone without grad) | 'lora'
    finetune: Literal["full", "frozen", "lora"] = "full"
    lora_targets: list[str] = field(default_factory=list)  # LoRA module-name suffixes; [] = the family's defaults
    lora_rank: int = checked(8, "> 0", positive)  # LoRA rank r
    lora_alpha: float = checked(16.0, "> 0", positive)  # LoRA scale numerator (update scaled by alpha / r)
    lora_vision: bool = False  # also adapt the vision tower's matching modules
    head_lr: float = checked(1e-4, "> 0", positive)  # learning rate of the head's parameter group (get_optim_params)
    # learning rate of the backbone's trainable parameters (full weights or adapters)
    backbone_lr: float = checked(1e-5, "> 0", positive)
    gradient_checkpointing: bool = False  # recompute backbone activations in backward (train mode, lora / full)
    # backbone weights: 'auto' = bf16 on a CUDA GPU that has it unless fully fine-tuned; fp32
    dtype: Literal["auto", "float32", "bfloat16", "float16"] = "auto"
    attn_implementation: str | None = None  # e.g. 'sdpa' | 'eager' | 'flash_attention_2'; None = transformers' default
    normalization: dict = field(
        default_factory=lambda: {"observation.state": "mean_std", "action": "mean_std"}
    )  # mode per key: 'mean_std' | 'min_max' | 'quantile' | 'identity'
    raw_dims: dict = field(default_factory=dict)  # dims per key left in robot units, e.g. {"action": [6]}
    # action dims that take a few values in the data (a gripper command: {"6": [-1.0, 1.0]}): a predicted value
    # snaps to the nearest of them (the recipes fill it from the data, see data.stats.discrete_values)
    action_values: dict = field(default_factory=dict)
    seed: int = 0  # seed of the random-init weights

    def __post_init__(self):
        validate(self)  # the field rules above; the cross-field ones follow
        if self.n_action_steps > self.horizon:
            raise ValueError(f"PolicyConfig.n_action_steps ({self.n_action_steps}) must be <= horizon ({self.horizon})")
        if self.gradient_checkpointing and self.finetune == "frozen":
            raise ValueError("PolicyConfig.gradient_checkpointing needs finetune 'lora' or 'full', got 'frozen'")
        self.lora_targets = list(self.lora_targets)
        if self.finetune != "lora" and (self.lora_targets or self.lora_vision):
            raise ValueError(f"PolicyConfig.lora_targets / lora_vision need finetune='lora', got {self.finetune!r}")
        self.layers = [int(i) for i in self.layers]
        self.image_keys = list(self.image_keys)
        self.action_values = {str(d): sorted(float(v) for v in vals) for d, vals in self.action_values.items()}
        bad = [d for d, vals in self.action_values.items() if not d.isdigit() or int(d) >= self.action_dim or not vals]
        if bad:
            raise ValueError(
                f"PolicyConfig.action_values: dims {bad} are not action dims 0..{self.action_dim - 1} with values"
            )
        for key, mode in self.normalization.items():
            if mode not in NORM_MODES:
                raise ValueError(f"PolicyConfig.normalization[{key!r}] must be one of {NORM_MODES}, got {mode!r}")

    def torch_dtype(self):
        """The backbone's torch dtype, with 'auto' resolved on this machine.

        IMPORTANT: 'auto' stores weights in bfloat16 only where they are not trained (frozen, or the LoRA
        base: peft keeps adapters in float32). Fully fine-tuned weights stay float32 and the trainer computes
        in bf16 under autocast; AdamW on bf16 weights would drop updates smaller than their bf16 spacing.
        """
        import torch

        if self.dtype == "auto":
            cuda_bf16 = torch.cuda.is_available() and torch.cuda.is_bf16_supported()
            return torch.bfloat16 if cuda_bf16 and self.finetune != "full" else torch.float32
        return getattr(torch, self.dtype)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict, where: str = "PolicyConfig") -> PolicyConfig:
        """From ``to_dict``'s JSON; every field's type is checked (``"horizon": "8"`` is a one-line error)."""
        fields = {f.name: f.type for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(fields))
        if unknown:
            raise ValueError(f"unknown {where} field(s) {unknown}")
        return cls(**{k: coerce(v, fields[k], f"{where} field {k!r}") for k, v in d.items()})


def coerce(value, field_type: str, where: str):
    """``value`` (parsed from a ``key=value`` override or read from a config file) checked against the field's
    annotation, e.g. 'bool', 'int | None', 'list[int]', 'tuple[float, float]': a wrong type is a one-line
    ValueError naming ``where``, never stored (a string 'False' for a bool would be truthy)."""
    kinds = [k.strip() for k in field_type.split("|")]
    if value is None and "None" in kinds:
        return None
    kind = next(k for k in kinds if k != "None")

    def bad(expected: str):
        return ValueError(f"override {where} must be {expected}, got {value!r}")

    if kind == "str":
        if isinstance(value, (dict, list)):
            raise bad("a string")
        return value if isinstance(value, str) else json.dumps(value)  # e.g. output_dir=2024 stays a path
    if kind == "bool":
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad("an integer")
        return value
    if kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad("a number")
        return float(value)
    if kind == "dict":
        if not isinstance(value, dict):
            raise bad('a JSON object, e.g. {"width": 128}')
        return value
    if kind.startswith(("list[", "tuple[")):
        inner = [k.strip() for k in kind[kind.index("[") + 1 : -1].split(",")]
        if not isinstance(value, list) or (kind.startswith("tuple[") and len(value) != len(inner)):
            size = f"{len(inner)} " if kind.startswith("tuple[") else ""
            raise bad(f"a JSON list of {size}{inner[0]}s, e.g. [{', '.join(['1'] * max(len(inner), 1))}]")
        return [coerce(v, inner[min(i, len(inner) - 1)], f"{where}[{i}]") for i, v in enumerate(value)]
    return value  # an annotation this function does not know: the part's own validation decides
