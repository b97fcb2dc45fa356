"""A Hugging Face VLM as a feature extractor: camera images + instruction in, tapped hidden states out.

    backbone = VLMBackbone(model, processor, layers=(-3, -2, -1))
    features = backbone.encode(images, instructions)   # BackboneFeatures: hidden (B, K, L, D), mask (B, L)

Generic over image-text-to-text models: the prompt comes from the processor's own chat template (one image
placeholder per camera, then the instruction), and the model's own forward runs on the processor's outputs.

Tap convention (transformers 5.27, checked for Qwen3-VL): ``output_hidden_states=True`` returns
``num_layers + 1`` states. ``hidden_states[0]`` is the embedding output (the input of decoder layer 0,
images already scattered in); ``hidden_states[i]`` is the output of decoder layer i (1-based), and a tap
indexes that tuple directly. IMPORTANT: the last entry (tap -1, or ``num_layers``) is the last layer's
output *after the final norm* (transformers ties it to ``last_hidden_state``), while every other tap is the
un-normalized residual stream, so taps can differ in scale by orders of magnitude; heads should normalize
each tap.
"""

from __future__ import annotations

import contextlib
import inspect
import os
from collections.abc import Iterator, Sequence

import numpy as np
import torch
from torch import nn

from vla_adapter.backbones.families import Family, family_of, find_decoder
from vla_adapter.heads.base import BackboneFeatures

LOCAL_FOLDER_HINT = (
    "download it where the hub is reachable (huggingface-cli download ID --local-dir DIR) and pass that folder "
    "(PolicyConfig.backbone=DIR)"
)


class HubUnreachable(OSError, ValueError):
    """A hub id neither cached nor downloadable: an OSError, and a ValueError so every command's one-line
    handler reports it (no traceback)."""


MAX_INSTRUCTION_TOKENS = 128  # longer instructions are cut (LIBERO's are under 20 tokens)


def check_taps(layers: Sequence[int], num_layers: int) -> tuple[int, ...]:
    """Validate tap indices into the ``num_layers + 1`` hidden states (0 = embeddings, -1 = last layer)."""
    taps = tuple(layers)
    if not taps:
        raise ValueError("layers must name at least one tap, e.g. (-3, -2, -1)")
    for t in taps:
        if isinstance(t, bool) or not isinstance(t, int | np.integer):
            raise ValueError(f"layer taps must be ints, got {t!r} in {taps}")
        if not -(num_layers + 1) <= t <= num_layers:
            raise ValueError(
                f"layer tap {t} is out of range for a model with {num_layers} decoder layers "
                f"(valid taps: {-(num_layers + 1)}..{num_layers}; 0 = embeddings, -1 = last layer)"
            )
    return tuple(int(t) for t in taps)


def to_uint8_hwc(image) -> np.ndarray:
    """One camera image -> uint8 (H, W, 3) numpy.

    Accepts uint8 (H, W, 3) or (3, H, W), numpy or torch, and float (3, H, W) or (H, W, 3) in [0, 1]
    (floats are rounded to uint8, the precision a camera gives).
    """
    if isinstance(image, torch.Tensor):
        image = image.detach().cpu().numpy()
    image = np.asarray(image)
    if image.ndim != 3 or 3 not in (image.shape[0], image.shape[-1]):
        raise ValueError(f"an image must be (H, W, 3) or (3, H, W), got shape {image.shape}")
    if np.issubdtype(image.dtype, np.floating):
        lo, hi = float(image.min()), float(image.max())
        if lo < -1e-3 or hi > 1 + 1e-3:
            raise ValueError(
                f"float images must be in [0, 1], got values in [{lo:.3g}, {hi:.3g}]; pass uint8 for 0..255"
            )
        if image.shape[0] == 3 and image.shape[-1] != 3:
            image = image.transpose(1, 2, 0)  # (3, H, W) -> (H, W, 3)
        return (image.clip(0.0, 1.0) * 255.0).round().astype(np.uint8)
    if image.dtype != np.uint8:
        raise ValueError(f"images must be uint8 or float in [0, 1], got dtype {image.dtype}")
    if image.shape[-1] != 3:
        image = image.transpose(1, 2, 0)  # (3, H, W) -> (H, W, 3)
    return np.ascontiguousarray(image)


def _accepts(fn, name: str) -> bool:
    try:
        return name in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


class VLMBackbone(nn.Module):
    """Wraps a VLM and its processor; ``forward`` returns :class:`BackboneFeatures` at the tapped layers.

    ``layers``: tap indices into the hidden states (see the module docstring): -1 = last layer (after the final
    norm), -2 = the layer before, 0 = embeddings. ``hidden_size`` is D, ``num_layers`` the decoder depth.
    Decoder layers after the deepest tap are not run (``depth`` of them are). The prompt format comes from
    ``family`` (looked up from the model's config class, see :mod:`vla_adapter.backbones.families`).
    """

    def __init__(self, model: nn.Module, processor, layers: Sequence[int] = (-3, -2, -1)):
        super().__init__()
        self.model = model
        self.processor = processor  # not a module: it holds no parameters
        text_config = model.config.get_text_config()
        self.hidden_size: int = text_config.hidden_size
        self.num_layers: int = text_config.num_hidden_layers
        self.layers: tuple[int, ...] = check_taps(layers, self.num_layers)
        # decoder layers that must run: hidden_states[i] is the output of layer i, so the deepest tap decides
        self.depth: int = max(t % (self.num_layers + 1) for t in self.layers)
        self.family: Family = family_of(model)

    @property
    def base_model(self) -> nn.Module:
        """The transformers model, unwrapped from peft if LoRA was applied."""
        return self.model.get_base_model() if hasattr(self.model, "get_base_model") else self.model

    @property
    def num_taps(self) -> int:
        return len(self.layers)

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    @property
    def dtype(self) -> torch.dtype:
        return next(self.model.parameters()).dtype

    def prompts(self, num_cameras: Sequence[int], instructions: Sequence[str]) -> list[str]:
        """Prompt per sample: one image placeholder per camera, then the instruction.

        'chat' families use the processor's chat template (a user turn, then the assistant prefix); 'prefix'
        families (PaliGemma) write the processor's image token once per camera before the raw instruction,
        and the processor adds ``<bos>`` and the trailing newline.
        """
        if self.family.prompt == "prefix":
            token = self.processor.image_token
            return [token * n + instruction for n, instruction in zip(num_cameras, instructions, strict=True)]
        if getattr(self.processor, "chat_template", None) is None:
            raise ValueError(f"{type(self.processor).__name__} has no chat_template; set processor.chat_template")
        texts = []
        for n, instruction in zip(num_cameras, instructions, strict=True):
            content = [{"type": "image"}] * n + [{"type": "text", "text": instruction}]
            messages = [{"role": "user", "content": content}]
            texts.append(self.processor.apply_chat_template(messages, tokenize=False, add_generation_prompt=True))
        return texts

    def capped(self, instruction: str) -> str:
        """The instruction cut to its first ``MAX_INSTRUCTION_TOKENS`` tokens (a runaway prompt would otherwise
        cost memory and time in every layer); shorter ones are returned unchanged."""
        tokenizer = getattr(self.processor, "tokenizer", self.processor)
        ids = tokenizer(instruction, add_special_tokens=False)["input_ids"]
        if len(ids) <= MAX_INSTRUCTION_TOKENS:
            return instruction
        return tokenizer.decode(ids[:MAX_INSTRUCTION_TOKENS])

    def prepare(self, images: Sequence[Sequence], instructions: Sequence[str]) -> dict[str, torch.Tensor]:
        """Run the processor on a batch (CPU tensors, padded on the right).

        images: B lists (one per sample) of camera images, each uint8 (H, W, 3) or float (3, H, W) in [0, 1].
        instructions: B strings. Returns the model's inputs: input_ids (B, L), attention_mask (B, L), plus
        whatever the model's processor adds (for Qwen3-VL: pixel_values (P, C*T*p*p), image_grid_thw (N, 3),
        mm_token_type_ids (B, L)).
        """
        if isinstance(instructions, str):
            raise ValueError("instructions must be a list of B strings, got a single string")
        if len(images) != len(instructions) or not instructions:
            raise ValueError(
                f"need one image list per instruction, got {len(images)} image lists and "
                f"{len(instructions)} instructions (and at least one sample)"
            )
        bad = [type(s).__name__ for s in instructions if not isinstance(s, str)]
        if bad:
            raise ValueError(f"instructions must be strings, got {bad}")
        nested = [[to_uint8_hwc(im) for im in cams] for cams in images]
        texts = self.prompts([len(cams) for cams in nested], [self.capped(t) for t in instructions])
        # Right padding: in a causal decoder the real tokens then never see a pad, so their features do not
        # depend on what else is in the batch.
        inputs = self.processor(
            text=texts,
            images=nested if any(nested) else None,
            padding=True,
            padding_side="right",
            return_tensors="pt",
        )
        inputs = dict(inputs)
        inputs.pop("labels", None)  # PaliGemma's processor adds LM labels; we never want the LM loss
        return inputs

    def forward(self, inputs: dict[str, torch.Tensor]) -> BackboneFeatures:
        """inputs: the dict from :meth:`prepare`. Returns hidden (B, K, L, D) at ``self.layers``, mask (B, L)."""
        device, dtype = self.device, self.dtype
        inputs = {
            k: (v.to(device, dtype) if v.is_floating_point() else v.to(device)) if isinstance(v, torch.Tensor) else v
            for k, v in inputs.items()
        }
        kwargs = {"output_hidden_states": True, "return_dict": True, "use_cache": False}
        if _accepts(self.base_model.forward, "logits_to_keep"):
            kwargs["logits_to_keep"] = 1  # the LM head's logits are not needed: compute one position, not L
        with self._truncated():
            out = self.model(**inputs, **kwargs)
        hidden_states = getattr(out, "hidden_states", None)
        if hidden_states is None:
            raise RuntimeError(
                f"{type(self.model).__name__} returned no hidden_states with output_hidden_states=True; "
                "VLMBackbone needs a model whose forward returns them"
            )
        if len(hidden_states) != self.depth + 1:
            raise RuntimeError(
                f"{type(self.model).__name__} returned {len(hidden_states)} hidden states, "
                f"expected 1 + {self.depth} decoder layers run"
            )
        taps = [t % (self.num_layers + 1) for t in self.layers]  # non-negative, all <= depth
        hidden = torch.stack([hidden_states[t] for t in taps], dim=1)  # (B, K, L, D)
        mask = inputs.get("attention_mask")
        if mask is None:
            mask = torch.ones(hidden.shape[0], hidden.shape[2], dtype=torch.bool, device=hidden.device)
        return BackboneFeatures(hidden=hidden, mask=mask.bool())  # mask (B, L), True = real token

    @contextlib.contextmanager
    def _truncated(self) -> Iterator[None]:
        """Run only the first ``depth`` decoder layers (as GR00T truncates its LLM), restoring the model after.

        The layer list is cut for the duration of the call, and transformers is told not to replace the last
        recorded state by the final-norm output (``tie_last_hidden_states``), so every tap holds exactly what
        the full model would give at that index. Nothing changes when the deepest tap is the last layer.
        """
        if self.depth == self.num_layers:
            yield
            return
        parent, attr = find_decoder(self.base_model, self.num_layers)
        text_config = self.base_model.config.get_text_config()
        full = getattr(parent, attr)
        had_tie = "tie_last_hidden_states" in text_config.__dict__
        old_tie = text_config.__dict__.get("tie_last_hidden_states")
        setattr(parent, attr, nn.ModuleList(list(full)[: self.depth]))
        text_config.tie_last_hidden_states = False
        try:
            yield
        finally:
            setattr(parent, attr, full)
            if had_tie:
                text_config.tie_last_hidden_states = old_tie
            else:
                del text_config.tie_last_hidden_states

    def encode(self, images: Sequence[Sequence], instructions: Sequence[str]) -> BackboneFeatures:
        """``forward(prepare(images, instructions))``."""
        return self(self.prepare(images, instructions))

    @classmethod
    def from_pretrained(
        cls,
        name_or_path: str,
        layers: Sequence[int] = (-3, -2, -1),
        processor=None,
        local_files_only: bool = False,
        **model_kwargs,
    ) -> VLMBackbone:
        """Load a hub id or local folder with ``AutoModelForImageTextToText`` (+ ``AutoProcessor`` unless given).

        A hub id is looked up in the local cache first; the hub is asked only if that fails and
        ``local_files_only`` is False. ``model_kwargs`` go to the model's ``from_pretrained`` (``dtype=...``).
        """
        from transformers import AutoModelForImageTextToText, AutoProcessor

        user_adapter_kwargs = model_kwargs.pop("adapter_kwargs", None) or {}

        def load(local_only: bool):
            # IMPORTANT: transformers 5.27 does not pass local_files_only on to its peft adapter lookup, which
            # then retries the hub for ~25 s offline; pass it there too.
            adapter_kwargs = {"local_files_only": local_only, **user_adapter_kwargs}
            try:
                model = AutoModelForImageTextToText.from_pretrained(
                    name_or_path, local_files_only=local_only, adapter_kwargs=adapter_kwargs, **model_kwargs
                )
            except ValueError as error:
                if "trust_remote_code" in str(error) and not model_kwargs.get("trust_remote_code"):
                    raise ValueError(
                        f"{name_or_path!r} ships its own model code; read it, then pass trust_remote_code=True "
                        "(PolicyConfig.backbone_options) to run it"
                    ) from None
                raise
            proc = (
                processor
                if processor is not None
                else AutoProcessor.from_pretrained(name_or_path, local_files_only=local_only)
            )
            return model, proc

        if os.path.isdir(name_or_path):
            model, proc = load(local_only=True)
        else:
            try:
                model, proc = load(local_only=True)
            except OSError as cached_error:
                if local_files_only or os.environ.get("HF_HUB_OFFLINE", "0") not in ("", "0", "false", "False"):
                    raise HubUnreachable(
                        f"cannot reach hub id {name_or_path!r} offline (not in the local cache); {LOCAL_FOLDER_HINT}"
                    ) from cached_error
                try:
                    model, proc = load(local_only=False)
                except OSError as error:
                    raise HubUnreachable(
                        f"cannot reach hub id {name_or_path!r} offline; {LOCAL_FOLDER_HINT}"
                    ) from error
        if getattr(proc, "image_processor", None) is None:
            raise ValueError(
                f"AutoProcessor loaded a {type(proc).__name__} with no image processor from {name_or_path!r} "
                "(an unregistered processor class falls back to the tokenizer); pass processor=..."
            )
        return cls(model.eval(), proc, layers=layers)
