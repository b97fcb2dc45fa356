"""VLAPolicy: processor + backbone + head + normalizer, with LeRobot's policy contract.

    policy = VLAPolicy(PolicyConfig(head="flow_inn"), stats=stats)
    loss = policy(batch)["loss"]                      # training
    chunk = policy.predict_action_chunk(obs)          # (B, H, A) in robot units; backbone runs once
    chunk = policy.predict_action_chunk(obs, generator=g, timing=t)   # noise from g; t = {backbone_ms, head_ms}
    action = policy.select_action(obs)                # (B, A), from a queue refilled every n_action_steps
    policy.save_pretrained(d); VLAPolicy.from_pretrained(d)   # or a hub id; policy.push_to_hub("user/repo")
    optimizer = torch.optim.AdamW(policy.get_optim_params())   # backbone_lr and head_lr groups

``config.finetune``: 'full' trains everything and saves everything; 'frozen' runs the backbone without grad;
'lora' wraps the backbone in peft adapters (base weights frozen) and saves only the adapters + the head, which
reload on top of the same base (the same tiny seed, or the same hub checkpoint).

A batch / observation uses the dataset's keys: ``observation.images.<camera>`` (uint8 (B, H, W, 3) or
float (B, 3, H, W) in [0, 1]), ``observation.state`` (B, S), ``task`` (list of B strings), and for
training ``action`` (B, H, A) with optional ``action_is_pad`` (B, H) bool (LeRobot's name).

A training batch of a frozen policy may carry the backbone's features instead of images and instructions
(``features.hidden`` (B, K, L, D), ``features.mask`` (B, L); see ``vla_adapter.data.feature_cache``): the
backbone is then skipped, and everything else (normalization, the head's loss) is the same.
"""

from __future__ import annotations

import json
import time
from collections import deque
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, load_model, save_file, save_model
from torch import nn

from vla_adapter import __version__, files
from vla_adapter.backbones import VLMBackbone, build_backbone
from vla_adapter.backbones.lora import apply_lora
from vla_adapter.config import PolicyConfig
from vla_adapter.data.feature_cache import FEATURES_HIDDEN, FEATURES_MASK
from vla_adapter.data.normalize import Normalizer
from vla_adapter.heads import BackboneFeatures, make_head

FORMAT_VERSION = 1  # bump when a saved checkpoint can no longer be read the same way
CONFIG_FILE, WEIGHTS_FILE, STATS_FILE = "config.json", "model.safetensors", "normalization.json"


def as_tensors(batch: dict) -> dict:
    """``batch`` with its numpy arrays as tensors (an observation straight from a simulator or a robot)."""
    import numpy as np

    return {k: torch.from_numpy(np.ascontiguousarray(v)) if isinstance(v, np.ndarray) else v for k, v in batch.items()}


def snap(chunk: torch.Tensor, action_values: dict) -> torch.Tensor:
    """(..., A) with each dim of ``action_values`` moved to the nearest of its values (a gripper command)."""
    if not action_values:
        return chunk
    chunk = chunk.clone()
    for d, vals in action_values.items():
        v = torch.tensor(vals, dtype=chunk.dtype, device=chunk.device)
        chunk[..., int(d)] = v[(chunk[..., int(d), None] - v).abs().argmin(-1)]
    return chunk


def normalized_dims(config: PolicyConfig) -> dict[str, int]:
    """The size of each key the normalizer handles: the action, and the state where there is one."""
    return {config.action_key: config.action_dim, **({config.state_key: config.state_dim} if config.state_dim else {})}


def _no_clock() -> float:
    return 0.0


class VLAPolicy(nn.Module):
    def __init__(
        self, config: PolicyConfig, stats: dict | Normalizer | None = None, backbone: VLMBackbone | None = None
    ):
        """``stats``: normalization statistics (a Normalizer or its JSON dict); None = identity."""
        super().__init__()
        self.config = config
        self.training_data: dict = {}  # what the recipes record of the training data (see recipes.describe_data)
        if stats is None:
            self.normalizer = Normalizer.identity([config.state_key, config.action_key])
        elif isinstance(stats, Normalizer):
            self.normalizer = stats
        else:
            self.normalizer = Normalizer(stats, config.normalization, config.raw_dims)
        self.normalizer.check_dims(normalized_dims(config))  # before the backbone is built
        self.backbone = backbone if backbone is not None else build_backbone(config)
        if self.backbone.layers != tuple(config.layers):
            raise ValueError(f"backbone taps {self.backbone.layers} differ from PolicyConfig.layers {config.layers}")
        # IMPORTANT: the head's (and LoRA's) random init comes from config.seed, not from whatever the global
        # RNG holds, so two runs of one recipe start from the same weights (the tiny backbone seeds itself).
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            self.head = make_head(
                config.head,
                action_dim=config.action_dim,
                horizon=config.horizon,
                feature_dim=self.backbone.hidden_size,
                state_dim=config.state_dim,
                num_taps=len(config.layers),
                **config.head_options,
            )
            if config.finetune == "lora":
                apply_lora(self.backbone, config.lora_targets, config.lora_rank, config.lora_alpha, config.lora_vision)
        if config.finetune == "frozen":
            self.backbone.requires_grad_(False)
        if config.gradient_checkpointing:
            base = self.backbone.base_model
            if not getattr(base, "supports_gradient_checkpointing", False):
                raise ValueError(f"{type(base).__name__} does not support gradient checkpointing")
            # non-reentrant: works when the inputs need no grad (LoRA on a frozen embedding)
            base.activation_checkpointing_enable(activation_checkpointing_kwargs={"use_reentrant": False})
        self._queue: deque[torch.Tensor] = deque()

    def get_optim_params(self) -> list[dict]:
        """Parameter groups for a torch optimizer: the backbone's trainable parameters at ``backbone_lr``
        (none when frozen; only the adapters with LoRA) and the head's at ``head_lr``."""
        backbone = [p for p in self.backbone.parameters() if p.requires_grad]
        groups = [{"name": "head", "params": list(self.head.parameters()), "lr": self.config.head_lr}]
        if backbone:
            groups.insert(0, {"name": "backbone", "params": backbone, "lr": self.config.backbone_lr})
        return groups

    def _saved_state(self, state: dict[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        """What a checkpoint holds with LoRA: the adapters and every non-backbone parameter (the head)."""
        return {
            k: v.detach().contiguous()
            for k, v in (self.state_dict() if state is None else state).items()
            if not k.startswith("backbone.") or ".lora_" in k
        }

    # ---------------------------------------------------------------- inputs
    def _check_batch(self, batch: dict, *, training: bool) -> int:
        cfg = self.config
        cached = training and FEATURES_HIDDEN in batch  # precomputed backbone features instead of images
        needed = [FEATURES_MASK] if cached else list(cfg.image_keys) + [cfg.task_key]
        needed += ([cfg.state_key] if cfg.state_dim else []) + ([cfg.action_key] if training else [])
        missing = [k for k in needed if k not in batch]
        if missing:
            raise ValueError(f"batch is missing {missing}; it has {sorted(batch)}")
        b = self._check_features(batch) if cached else self._check_observation(batch)
        if cfg.state_dim:
            _check_tensor(batch[cfg.state_key], (b, cfg.state_dim), cfg.state_key)
        if training:
            _check_tensor(batch[cfg.action_key], (b, cfg.horizon, cfg.action_dim), cfg.action_key)
        return b

    def _check_features(self, batch: dict) -> int:
        if self.config.finetune != "frozen":
            raise ValueError(
                f"the batch carries cached backbone features, which are only valid for finetune='frozen' "
                f"(this policy has {self.config.finetune!r}); give it images and instructions"
            )
        hidden, mask = batch[FEATURES_HIDDEN], batch[FEATURES_MASK]
        k, d = len(self.config.layers), self.backbone.hidden_size
        if hidden.dim() != 4 or (hidden.shape[1], hidden.shape[3]) != (k, d):
            raise ValueError(f"{FEATURES_HIDDEN} must be (B, K={k}, L, D={d}), got {tuple(hidden.shape)}")
        if tuple(mask.shape) != (hidden.shape[0], hidden.shape[2]):
            raise ValueError(f"{FEATURES_MASK} must be (B, L) = {(hidden.shape[0], hidden.shape[2])}")
        return hidden.shape[0]

    def _check_observation(self, batch: dict) -> int:
        cfg = self.config
        tasks = batch[cfg.task_key]
        if isinstance(tasks, str) or not all(isinstance(t, str) for t in tasks):
            raise ValueError(f"batch[{cfg.task_key!r}] must be a list of instruction strings")
        b = len(tasks)
        if b == 0:
            raise ValueError("the batch is empty: give at least one observation")
        for key in cfg.image_keys:
            img = batch[key]
            if not torch.is_tensor(img):
                raise ValueError(f"{key} must be a tensor or numpy array, got {type(img).__name__}")
            if img.dim() != 4 or img.shape[0] != b or 3 not in (img.shape[1], img.shape[-1]):
                raise ValueError(f"{key} must be (B={b}, H, W, 3) uint8 or (B, 3, H, W) float, got {tuple(img.shape)}")
            if img.is_floating_point() and not torch.isfinite(img).all():
                raise ValueError(f"{key} contains NaN or inf pixels")
        return b

    def encode(self, batch: dict) -> BackboneFeatures:
        """Runs the processor and the backbone once: features of every tapped layer."""
        cfg = self.config
        b = len(batch[cfg.task_key])
        images = [[batch[k][i] for k in cfg.image_keys] for i in range(b)]  # B lists of cameras
        inputs = self.backbone.prepare(images, list(batch[cfg.task_key]))
        inputs = {k: v.to(self.device) if torch.is_tensor(v) else v for k, v in inputs.items()}
        with torch.set_grad_enabled(torch.is_grad_enabled() and cfg.finetune != "frozen"):
            features = self.backbone(inputs)
        head_dtype = next(self.head.parameters()).dtype  # e.g. a bf16 backbone feeding an fp32 head
        return BackboneFeatures(features.hidden.to(head_dtype), features.mask)

    def _state(self, batch: dict) -> torch.Tensor | None:
        cfg = self.config
        if not cfg.state_dim:
            return None
        return self.normalizer.normalize(cfg.state_key, batch[cfg.state_key].to(self.device, torch.float32))

    @property
    def device(self) -> torch.device:
        return next(self.head.parameters()).device

    # ---------------------------------------------------------------- training
    def forward(self, batch: dict, noise=None, time=None) -> dict[str, torch.Tensor]:
        self._check_batch(batch, training=True)
        cfg = self.config
        actions = self.normalizer.normalize(cfg.action_key, batch[cfg.action_key].to(self.device, torch.float32))
        mask = None
        if "action_is_pad" in batch:
            mask = ~batch["action_is_pad"].to(self.device).bool()  # (B, H), True = real
        if FEATURES_HIDDEN in batch:  # a frozen backbone's features, computed once per frame (feature_cache.py)
            head_dtype = next(self.head.parameters()).dtype
            features = BackboneFeatures(
                batch[FEATURES_HIDDEN].to(self.device, head_dtype), batch[FEATURES_MASK].to(self.device)
            )
        else:
            features = self.encode(batch)
        # noise (B, H, A) / time (B,): optional training draws (the trainer seeds them per sample)
        return self.head.compute_loss(features, actions, self._state(batch), mask, noise=noise, time=time)

    # ---------------------------------------------------------------- inference
    @torch.no_grad()
    def predict_action_chunk(
        self,
        obs: dict,
        num_steps: int | None = None,
        noise: torch.Tensor | None = None,  # (B, H, A): the head's initial noise
        generator: torch.Generator | None = None,  # draws it where none is given (on the policy's device; None: global)
        timing: dict | None = None,  # filled with backbone_ms / head_ms (synchronizing a GPU), when given
    ) -> torch.Tensor:
        """(B, H, A) in robot units: preprocess (processor, normalized state) -> backbone once, whatever
        ``num_steps`` is -> head -> unnormalize (and snap discrete dims). Numpy arrays in ``obs`` are taken as
        tensors."""
        obs = as_tensors(obs)
        b = self._check_batch(obs, training=False)
        if noise is not None:
            _check_tensor(noise, (b, self.config.horizon, self.config.action_dim), "noise")
        clock = self._clock if timing is not None else _no_clock
        t0 = clock()
        features = self.encode(obs)
        t1 = clock()
        drawn = {} if generator is None else {"generator": generator}  # (a user's head may not take one)
        chunk = self.head.sample_actions(features, self._state(obs), num_steps, noise=noise, **drawn)
        chunk = snap(self.normalizer.unnormalize(self.config.action_key, chunk), self.config.action_values)
        if timing is not None:
            timing.update(backbone_ms=(t1 - t0) * 1e3, head_ms=(clock() - t1) * 1e3)
        return chunk

    def _clock(self) -> float:
        """perf_counter after the device's queued work (so a CUDA split between backbone and head is real)."""
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    @torch.no_grad()
    def select_action(
        self, obs: dict, num_steps: int | None = None, generator: torch.Generator | None = None,
        timing: dict | None = None,
    ) -> torch.Tensor:  # fmt: skip
        """(B, A): the next action of the current chunk; a new chunk every ``n_action_steps`` calls
        (``generator`` / ``timing``: as ``predict_action_chunk``'s, used when a chunk is predicted)."""
        if not self._queue:
            chunk = self.predict_action_chunk(obs, num_steps=num_steps, generator=generator, timing=timing)
            chunk = chunk[:, : self.config.n_action_steps]
            self._queue.extend(chunk.transpose(0, 1))  # n_action_steps tensors of (B, A)
        return self._queue.popleft()

    def reset(self) -> None:
        """Call at the start of every episode."""
        self._queue.clear()

    # ---------------------------------------------------------------- files
    def save_pretrained(self, directory: str | Path, state_dict: dict[str, torch.Tensor] | None = None) -> Path:
        """config.json + model.safetensors + normalization.json (with LoRA, the weights are adapters + head).

        ``state_dict``: the weights to write instead of the module's own, e.g. ``accelerator.get_state_dict(model)``
        (the trainer's, which gathers a sharded FSDP model's whole weights on the main process)."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        meta = {
            "format_version": FORMAT_VERSION,
            "vla_adapter_version": __version__,
            "policy": self.config.to_dict(),
            **({"training_data": self.training_data} if self.training_data else {}),
        }
        (d / CONFIG_FILE).write_text(json.dumps(meta, indent=2))
        if self.config.finetune == "lora":
            save_file(self._saved_state(state_dict), str(d / WEIGHTS_FILE))
        elif state_dict is None:
            save_model(self, str(d / WEIGHTS_FILE))  # tied weights (shared storage) once
        else:
            save_file(_without_shared(state_dict, _tied_aliases(self)), str(d / WEIGHTS_FILE))
        self.normalizer.save(d / STATS_FILE)
        return d

    def push_to_hub(self, repo_id: str, **kwargs) -> str:
        """Uploads config, safetensors, normalization and a generated model card (``vla_adapter.hub``)."""
        from vla_adapter.hub import push_to_hub

        return push_to_hub(self, repo_id, **kwargs)

    @classmethod
    def from_pretrained(
        cls, directory: str | Path, device: str | torch.device = "cpu", trust_remote_code: bool = False
    ) -> VLAPolicy:
        """``directory``: a checkpoint folder, or a hub id (``user/repo``, from huggingface_hub's cache when there,
        see ``vla_adapter.hub``). ``trust_remote_code``: the user's own permission to run the backbone folder's
        Python; a checkpoint file asking for it is refused without it (a downloaded checkpoint must not run code
        on its say-so)."""
        from vla_adapter.hub import resolve_checkpoint

        d = resolve_checkpoint(directory)
        if not (d / CONFIG_FILE).is_file() and (d / "policy" / CONFIG_FILE).is_file():
            d = d / "policy"  # a training step's folder (checkpoints/step-N): its policy
        missing = [f for f in (CONFIG_FILE, WEIGHTS_FILE, STATS_FILE) if not (d / f).is_file()]
        if missing:
            raise FileNotFoundError(f"checkpoint {str(d)!r} is missing {missing}")
        meta = files.read_json(d / CONFIG_FILE)
        version = meta.get("format_version")
        if version != FORMAT_VERSION:
            raise ValueError(
                f"checkpoint {str(d)!r} has format_version {version!r} (written by vla_adapter "
                f"{meta.get('vla_adapter_version', '?')}); this vla_adapter {__version__} reads "
                f"version {FORMAT_VERSION}"
            )
        config = PolicyConfig.from_dict(meta["policy"], where=f"{d / CONFIG_FILE}: policy")
        if config.backbone_options.get("trust_remote_code") and not trust_remote_code:
            raise ValueError(
                f"{d / CONFIG_FILE} asks for trust_remote_code: loading it would run the Python of backbone "
                f"{config.backbone!r}; read that code, then pass trust_remote_code=True (--trust-remote-code)"
            )
        if not trust_remote_code:
            config.backbone_options.pop("trust_remote_code", None)
        stats = Normalizer.load(d / STATS_FILE)
        stats.check_dims(normalized_dims(config), where=str(d / STATS_FILE))  # named here, before the backbone is built
        policy = cls(config, stats=stats)
        try:
            _load_weights(policy, d, config)
        except SafetensorError as e:  # truncated or not a safetensors file
            raise ValueError(f"{d / WEIGHTS_FILE} cannot be read ({e}); the checkpoint is damaged") from None
        except RuntimeError as e:  # sizes of another config
            first = str(e).strip().splitlines()[0]
            raise ValueError(f"{d / WEIGHTS_FILE} does not fit {d / CONFIG_FILE}: {first}") from None
        policy.training_data = dict(meta.get("training_data") or {})
        return policy.to(device)


def _load_weights(policy: VLAPolicy, d: Path, config: PolicyConfig) -> None:
    if config.finetune == "lora":  # adapters + head on top of the rebuilt base
        saved = load_file(str(d / WEIGHTS_FILE))
        expected = policy._saved_state().keys()
        if saved.keys() != expected:
            diff = sorted(set(saved) ^ set(expected))[:3]
            raise ValueError(f"LoRA checkpoint {str(d)!r} does not match the rebuilt policy (e.g. {diff})")
        policy.load_state_dict(saved, strict=False)
    else:
        load_model(policy, str(d / WEIGHTS_FILE), strict=True)


def _check_tensor(x, shape: tuple, name: str) -> None:
    if not torch.is_tensor(x):
        raise TypeError(f"{name} must be a tensor, got {type(x).__name__}")
    if tuple(x.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(x.shape)}")
    if not torch.isfinite(x).all():
        bad = (~torch.isfinite(x)).nonzero()[0].tolist()
        raise ValueError(f"{name} contains NaN or inf (first at index {bad})")


def _tied_aliases(module: torch.nn.Module) -> set[str]:
    """State-dict names that alias an earlier one (tied weights), read from the module's structure, so no
    collective runs (an FSDP wrapper's own prefixes are dropped from the names)."""
    first: dict[int, str] = {}
    aliases = set()
    named = [*module.named_parameters(remove_duplicate=False), *module.named_buffers(remove_duplicate=False)]
    for name, t in named:
        name = name.replace("_fsdp_wrapped_module.", "").replace("_checkpoint_wrapped_module.", "")
        if id(t) in first:
            aliases.add(name)
        else:
            first[id(t)] = name
    return aliases


def _without_shared(state: dict[str, torch.Tensor], aliases: set[str]) -> dict[str, torch.Tensor]:
    """The tensors of a state dict, each once: tied weights are one tensor under two names (safetensors refuses
    to write shared storage, and ``load_model`` refuses a file holding both names). ``aliases``: the names to
    drop even where a gathered state dict holds them as separate copies."""
    kept, seen = {}, set()
    for name, t in state.items():
        t = t.detach()
        view = (t.untyped_storage().data_ptr(), t.storage_offset(), tuple(t.shape), tuple(t.stride()))
        if name in aliases or (t.numel() and view in seen):
            continue
        seen.add(view)
        kept[name] = t.cpu().contiguous()
    return kept
