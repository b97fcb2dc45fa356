"""Training checkpoints: written atomically, the last few kept, resumed exactly.

    <output_dir>/checkpoints/step-000100/
        policy/            config.json + model.safetensors + normalization.json (EMA weights when EMA is on);
                           ``VLAPolicy.from_pretrained`` loads it
        raw.safetensors    the trainable weights as trained (only when EMA is on; otherwise policy/ holds them)
        ema.safetensors    the EMA of the trainable weights (only when EMA is on)
        optimizer.safetensors + optimizer.json   the optimizer's state tensors and its groups (no pickle)
        rng_rank<r>.json   torch / numpy / python RNG states of each process
        state.json         step, samples seen, global batch, scheduler state, the run's config

A checkpoint is written under ``.tmp-step-...`` and renamed when complete, so a run killed at any moment
leaves only complete checkpoints behind.
"""

from __future__ import annotations

import json
import random
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from vla_adapter import files

PREFIX, TMP_PREFIX = "step-", ".tmp-step-"
POLICY_WEIGHTS = "policy/model.safetensors"  # in a checkpoint: the weights VLAPolicy.from_pretrained loads


def checkpoint_dirs(root: Path) -> list[Path]:
    """Complete checkpoints under ``root``, oldest first."""
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if p.is_dir() and p.name.startswith(PREFIX) and (p / "state.json").is_file()]
    return sorted(found, key=lambda p: int(p.name[len(PREFIX) :]))


def damage(step_dir: Path) -> str | None:
    """Why a complete-looking checkpoint cannot be resumed (a file cut short or overwritten after it was
    written), or None: every safetensors file opens with all its tensors' bytes present, every JSON parses."""
    from safetensors import SafetensorError, safe_open

    for path in sorted(step_dir.rglob("*")):
        try:
            if path.suffix == ".safetensors":
                with safe_open(str(path), framework="pt") as f:
                    for key in f.keys():
                        f.get_slice(key)  # the header and the data sizes agree
            elif path.suffix == ".json":
                files.read_json(path)
        except (SafetensorError, ValueError, OSError) as e:
            return f"{path.relative_to(step_dir)}: {str(e).splitlines()[0] if str(e) else type(e).__name__}"
    if not (step_dir / POLICY_WEIGHTS).is_file():
        return f"{POLICY_WEIGHTS} is missing"
    return None


def latest_checkpoint(root: Path) -> Path | None:
    dirs = checkpoint_dirs(root)
    return dirs[-1] if dirs else None


def tmp_dir(root: Path, step: int) -> Path:
    return root / f"{TMP_PREFIX}{step:06d}"


def finalize(root: Path, step: int, keep_last: int) -> Path:
    """Rename the temporary folder into place, then drop all but the last ``keep_last`` checkpoints."""
    final = root / f"{PREFIX}{step:06d}"
    if final.exists():
        shutil.rmtree(final)
    tmp_dir(root, step).rename(final)
    for old in checkpoint_dirs(root)[:-keep_last]:
        shutil.rmtree(old)
    for stale in root.glob(f"{TMP_PREFIX}*"):  # left by a run killed while writing
        shutil.rmtree(stale, ignore_errors=True)
    return final


def trainable_state(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {n: p.detach().contiguous().clone() for n, p in model.named_parameters() if p.requires_grad}


def save_tensors(tensors: dict[str, torch.Tensor], path: Path) -> None:
    save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(path))


def load_tensors(path: Path) -> dict[str, torch.Tensor]:
    return load_file(str(path))


def load_into(model: torch.nn.Module, tensors: dict[str, torch.Tensor]) -> None:
    """Copy ``tensors`` into the model's parameters / buffers of the same names (a subset is fine)."""
    state = model.state_dict()
    unknown = sorted(set(tensors) - set(state))
    if unknown:
        raise ValueError(f"checkpoint holds tensors the model does not have: {unknown[:5]}")
    with torch.no_grad():
        for name, value in tensors.items():
            state[name].copy_(value)


def rng_state() -> dict:
    np_state = np.random.get_state()
    out = {
        "torch": torch.get_rng_state().tolist(),
        "numpy": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])],
        "python": [random.getstate()[0], list(random.getstate()[1]), random.getstate()[2]],
    }
    if torch.cuda.is_available():
        out["cuda"] = [s.tolist() for s in torch.cuda.get_rng_state_all()]
    return out


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(torch.tensor(state["torch"], dtype=torch.uint8))
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, np.array(keys, dtype=np.uint32), pos, has_gauss, cached))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([torch.tensor(s, dtype=torch.uint8) for s in state["cuda"]])


def write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=2))


def read_json(path: Path):
    return files.read_json(path)


def save_optimizer(optimizer, directory: Path) -> None:
    """optimizer.safetensors (state tensors) + optimizer.json (groups, scalar state): no pickle."""
    sd = optimizer.state_dict()
    tensors, scalars = {}, {}
    for index, st in sd["state"].items():
        for name, value in st.items():
            if torch.is_tensor(value):
                tensors[f"{index}.{name}"] = value
            else:
                scalars.setdefault(str(index), {})[name] = value
    save_tensors(tensors, directory / "optimizer.safetensors")
    write_json(directory / "optimizer.json", {"param_groups": sd["param_groups"], "scalars": scalars})


def load_optimizer(optimizer, directory: Path) -> None:
    meta = read_json(directory / "optimizer.json")
    state: dict[int, dict] = {int(i): dict(v) for i, v in meta["scalars"].items()}
    for key, value in load_tensors(directory / "optimizer.safetensors").items():
        index, name = key.split(".", 1)
        state.setdefault(int(index), {})[name] = value
    optimizer.load_state_dict({"state": state, "param_groups": meta["param_groups"]})


@dataclass
class TrainState:
    """What the training loop advances and a checkpoint restores (the weights live in the policy)."""

    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    ema: dict[str, torch.Tensor] | None  # EMA of the trainable weights (fp32), None when EMA is off
    step: int = 0  # optimizer steps taken


def save_training(
    root: Path, step: int, loss: float, *, accelerator, model, state: TrainState, train_config: dict,
    global_batch: int, keep_last: int,
) -> Path:  # fmt: skip
    """Writes ``root/step-<step>`` (the layout in this module's docstring) atomically and keeps the last
    ``keep_last``; every process calls it (each writes its RNG states). Returns the checkpoint's folder."""
    is_main, rank = accelerator.is_main_process, accelerator.process_index
    unwrapped = accelerator.unwrap_model(model)
    tmp = tmp_dir(root, step)
    if is_main:
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
    accelerator.wait_for_everyone()
    write_json(tmp / f"rng_rank{rank}.json", rng_state())
    # Every process takes part: under FSDP this gathers the whole weights on the main one (EMA, refused with
    # FSDP, keeps its own full copy instead).
    weights = accelerator.get_state_dict(model) if state.ema is None else None
    if is_main:
        if state.ema is not None:
            save_tensors(trainable_state(unwrapped), tmp / "raw.safetensors")
            save_tensors(state.ema, tmp / "ema.safetensors")
            with swapped_in(unwrapped, state.ema):
                unwrapped.save_pretrained(tmp / "policy")
        else:
            unwrapped.save_pretrained(tmp / "policy", state_dict=weights)
        save_optimizer(state.optimizer, tmp)
        write_json(
            tmp / "state.json",
            {
                "step": step,
                "samples_seen": step * global_batch,
                "global_batch": global_batch,
                "world_size": accelerator.num_processes,
                "loss": loss,
                "scheduler": state.scheduler.state_dict(),
                "train": train_config,
                "policy": unwrapped.config.to_dict(),
            },
        )
    accelerator.wait_for_everyone()
    return finalize(root, step, keep_last) if is_main else root / f"{PREFIX}{step:06d}"


def restore_training(directory: Path, policy, state: TrainState, saved: dict, rank: int) -> None:
    """Continues the run saved in ``directory`` (``saved``: its state.json): the trainable weights as trained
    into ``policy``, the optimizer, the schedule, the EMA, process ``rank``'s RNG states and the step."""
    load_into(policy, load_tensors(directory / ("raw.safetensors" if state.ema is not None else POLICY_WEIGHTS)))
    load_optimizer(state.optimizer, directory)
    state.scheduler.load_state_dict(saved["scheduler"])
    if state.ema is not None:
        state.ema = {k: v.float() for k, v in load_tensors(directory / "ema.safetensors").items()}
    rng_file = directory / f"rng_rank{rank}.json"
    if rng_file.is_file():
        set_rng_state(read_json(rng_file))
    state.step = saved["step"]


class swapped_in:
    """Temporarily puts ``weights`` (the EMA) into the model's parameters of the same names (for saving)."""

    def __init__(self, model, weights: dict[str, torch.Tensor]):
        self.model, self.weights, self.backup = model, weights, {}

    def __enter__(self):
        params = dict(self.model.named_parameters())
        with torch.no_grad():
            for name, value in self.weights.items():
                self.backup[name] = params[name].detach().clone()
                params[name].copy_(value)

    def __exit__(self, *exc):
        params = dict(self.model.named_parameters())
        with torch.no_grad():
            for name, value in self.backup.items():
                params[name].copy_(value)
        return False
