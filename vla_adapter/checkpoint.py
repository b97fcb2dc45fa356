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
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from vla_adapter import files

PREFIX, TMP_PREFIX = "step-", ".tmp-step-"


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
    if not (step_dir / "policy" / "model.safetensors").is_file():
        return "policy/model.safetensors is missing"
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
