"""Frozen-backbone feature cache: the ``BackboneFeatures`` of every frame computed once, stored, trained on.

    cache = build_feature_cache(policy, dataset, collate, root)   # computes, or reuses <root>/<key>/
    data = CachedFeatures(dataset, cache)                          # items without images, with features.*
    batch = CachedCollate(collate)([data[i] for i in range(8)])
    loss = policy(batch)["loss"]                                   # VLAPolicy.forward skips the backbone

With ``finetune="frozen"`` a frame's features are a pure function of the backbone (weights, config, dtype,
attention kernel), the taps, the prompt (template, tokenizer, image processor, image size, cameras) and
the frame's images and instruction. All of that, plus the dataset's fingerprint, goes into the cache's
key; the folder is named by the key's hash, so a change anywhere computes a new cache and a stale one is
never read. Inference and checkpoints are untouched: the policy still runs its backbone on images.

    <root>/<key>/manifest.json   the key (in full), shapes, dtype, time taken; written last
    <root>/<key>/hidden.npy      (N, K, L, D) float16 (or float32), right-padded to L >= the longest prompt
    <root>/<key>/mask.npy        (N, L) bool, True = real token

A cache is written under ``<root>/.tmp-<key>-<pid>/`` and renamed into place when complete, so a run
killed mid-way leaves nothing that reads as a cache (the next build removes the leftover folder).
IMPORTANT: features are computed with the backbone in eval mode; the frozen path trains it in train
mode, which is the same computation only for a backbone without dropout (Qwen3-VL and the tiny models).
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from vla_adapter import files
from vla_adapter.data.chunking import ChunkedDataset

CACHE_VERSION = 1  # bump when what a cache holds, or how it is keyed, changes
FEATURES_HIDDEN, FEATURES_MASK = "features.hidden", "features.mask"  # batch keys of precomputed features
DTYPES = {"float16": np.float16, "float32": np.float32}
MANIFEST, HIDDEN_FILE, MASK_FILE, TMP_PREFIX = "manifest.json", "hidden.npy", "mask.npy", ".tmp-"


# ---------------------------------------------------------------- the key
def weights_fingerprint(module: torch.nn.Module) -> str:
    """blake2b of every state-dict tensor's name, dtype, shape and bytes: exact, ~1 s per GB."""
    h = hashlib.blake2b(digest_size=16)
    for name, t in module.state_dict().items():
        t = t.detach().contiguous().cpu().reshape(-1)
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def _files(root: Path, *patterns: str) -> list:
    """[relative path, size, mtime_ns] of the files under ``root`` that match (symlinks followed)."""
    found = sorted({p for pattern in patterns for p in root.glob(pattern) if p.is_file()})
    return [[str(p.relative_to(root)), p.stat().st_size, p.stat().st_mtime_ns] for p in found]


def dataset_fingerprint(dataset, image_keys: list[str], task_key: str) -> dict:
    """What identifies the frames' images and instructions.

    A dataset with a ``fingerprint()`` method gives its own; a ``ChunkedDataset`` over a LeRobot folder is its
    path, meta/info.json, episodes, tasks, camera map, frame count and its data/video files' sizes and
    modification times (no pixel is read); any other dataset is hashed in full (every image and instruction).
    """
    if callable(getattr(dataset, "fingerprint", None)):
        return {"kind": "custom", "value": dataset.fingerprint(), "frames": len(dataset)}
    if isinstance(dataset, ChunkedDataset):
        ds = dataset.ds
        root = Path(ds.root).resolve()
        return {
            "kind": "lerobot",
            "root": str(root),
            "info": hashlib.sha256(json.dumps(ds.info, sort_keys=True).encode()).hexdigest(),
            "episodes": hashlib.sha256(json.dumps(ds.episodes, sort_keys=True, default=str).encode()).hexdigest(),
            "tasks": ds.tasks,
            "cameras": ds.map.cameras,
            "frames": len(ds),
            "files": _files(root, "data/**/*.parquet", "videos/**/*.mp4"),
        }
    h = hashlib.blake2b(digest_size=16)
    for i in range(len(dataset)):
        item = dataset[i]
        for key in image_keys:
            img = torch.as_tensor(np.asarray(item[key])).contiguous()
            h.update(f"{i}|{key}|{img.dtype}|{tuple(img.shape)}|".encode())
            h.update(img.reshape(-1).view(torch.uint8).numpy().tobytes())
        h.update(f"{i}|task|{item[task_key]}".encode())
    return {"kind": "content", "hash": h.hexdigest(), "frames": len(dataset)}


def prompt_settings(backbone, num_cameras: int) -> dict:
    """Everything between (images, instruction) and the model's inputs: template, tokenizer, image processor."""
    proc = backbone.processor
    template = backbone.prompts([num_cameras], ["{instruction}"])[0]
    tokenizer = getattr(proc, "tokenizer", proc)
    image_proc = getattr(proc, "image_processor", None)
    image_cfg = json.dumps(image_proc.to_dict(), sort_keys=True, default=str) if image_proc is not None else ""
    return {
        "processor": type(proc).__name__,
        "family": str(backbone.family),
        "template": template,
        "template_ids": list(tokenizer(template)["input_ids"]),
        "tokenizer": [getattr(tokenizer, "name_or_path", ""), len(tokenizer)],
        "image_processor": hashlib.sha256(image_cfg.encode()).hexdigest(),
    }


def cache_key(policy, dataset, dtype: str = "float16", device: torch.device | None = None) -> dict:
    """The full key of ``policy``'s frozen features over ``dataset`` (JSON-able)."""
    import transformers

    cfg, backbone = policy.config, policy.backbone
    model_cfg = backbone.base_model.config.to_json_string(use_diff=False)
    key = {
        "version": CACHE_VERSION,
        "dtype": dtype,
        "backbone": cfg.backbone,
        "backbone_options": cfg.backbone_options,
        "model_config": hashlib.sha256(model_cfg.encode()).hexdigest(),
        "weights": weights_fingerprint(backbone),
        "weights_dtype": str(backbone.dtype),
        "attn_implementation": getattr(backbone.base_model.config, "_attn_implementation", None),
        "layers": list(backbone.layers),
        "image_size": cfg.image_size,
        "image_keys": list(cfg.image_keys),
        "prompt": prompt_settings(backbone, len(cfg.image_keys)),
        "dataset": dataset_fingerprint(dataset, list(cfg.image_keys), cfg.task_key),
        "device": (device or backbone.device).type,
        "torch": torch.__version__,
        "transformers": transformers.__version__,
    }
    return json.loads(json.dumps(key, sort_keys=True))  # as the manifest reads back (e.g. int dict keys -> str)


def key_name(key: dict) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]


# ---------------------------------------------------------------- the cache
class FeatureCache:
    """An opened cache: ``hidden`` (N, K, L, D) and ``mask`` (N, L), memory-mapped read-only."""

    def __init__(self, path: Path, computed: bool):
        self.path, self.computed = Path(path), computed  # computed: built by this call (else reused)
        self.manifest = files.read_json(self.path / MANIFEST)
        self.hidden = np.load(self.path / HIDDEN_FILE, mmap_mode="r")
        self.mask = np.load(self.path / MASK_FILE, mmap_mode="r")

    def __len__(self) -> int:
        return len(self.mask)

    def features(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        """hidden (K, L, D) in the stored dtype and mask (L,) bool of frame ``i``."""
        return torch.from_numpy(np.array(self.hidden[i])), torch.from_numpy(np.array(self.mask[i]))


def _is_valid(path: Path, key: dict) -> bool:
    try:
        manifest = files.read_json(path / MANIFEST)
        if manifest.get("key") != key:
            return False
        n, shape = key["dataset"]["frames"], manifest["shape"]
        hidden = np.load(path / HIDDEN_FILE, mmap_mode="r")
        mask = np.load(path / MASK_FILE, mmap_mode="r")
        return list(hidden.shape) == shape and hidden.shape[0] == n and mask.shape == (n, shape[2])
    except (OSError, ValueError, KeyError, TypeError):
        return False


def _remove_leftovers(root: Path) -> None:
    """``.tmp-*`` folders of processes that no longer run (killed while computing)."""
    for tmp in root.glob(f"{TMP_PREFIX}*"):
        try:
            os.kill(int(tmp.name.rsplit("-", 1)[1]), 0)
        except (ValueError, ProcessLookupError):
            shutil.rmtree(tmp, ignore_errors=True)
        except PermissionError:  # alive, another user's
            pass


def build_feature_cache(
    policy,
    dataset,
    collate_fn,
    root: str | Path,
    *,
    dtype: str = "float16",
    batch_size: int = 32,
    num_workers: int = 0,
    autocast=contextlib.nullcontext,
    progress: bool = True,
) -> FeatureCache:
    """Opens the cache of ``policy``'s frozen features over ``dataset`` under ``root``, computing it first
    when no cache with the same key exists. ``collate_fn`` makes policy batches of the dataset's items (the
    training collate, so the features are those the uncached path would compute); ``autocast``: a context
    factory the backbone runs under (the trainer's, e.g. bf16 on GPUs)."""
    if policy.config.finetune != "frozen":
        raise ValueError(f"a feature cache needs PolicyConfig.finetune='frozen', got {policy.config.finetune!r}")
    if dtype not in DTYPES:
        raise ValueError(f"feature cache dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
    if len(dataset) == 0:
        raise ValueError("a feature cache needs a dataset with at least one frame")
    root = Path(root)
    key = cache_key(policy, dataset, dtype, device=policy.device)
    final = root / key_name(key)
    if _is_valid(final, key):
        return FeatureCache(final, computed=False)
    root.mkdir(parents=True, exist_ok=True)
    _remove_leftovers(root)
    tmp = root / f"{TMP_PREFIX}{final.name}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        start = time.perf_counter()
        shape = _compute(policy, dataset, collate_fn, tmp, DTYPES[dtype], batch_size, num_workers, autocast, progress)
        manifest = {"key": key, "shape": shape, "dtype": dtype, "seconds": round(time.perf_counter() - start, 2)}
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2))
        if final.exists():
            if _is_valid(final, key):  # another process finished the same cache first
                return FeatureCache(final, computed=True)
            shutil.rmtree(final)  # an invalid folder under this name: never read it again
        os.replace(tmp, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return FeatureCache(final, computed=True)


def _compute(policy, dataset, collate_fn, tmp: Path, dtype, batch_size, num_workers, autocast, progress) -> list:
    """Features of every frame, in order, into tmp/hidden.npy and tmp/mask.npy; returns hidden's shape.

    L grows (by at least 25%, copying what is written) when a batch holds a longer prompt than any before."""
    n, k, d = len(dataset), len(policy.config.layers), policy.backbone.hidden_size
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, shuffle=False, collate_fn=collate_fn, num_workers=num_workers,
        generator=torch.Generator().manual_seed(0),  # iter() draws nothing from the global RNG
    )  # fmt: skip
    hidden = mask = None
    done, was_training = 0, policy.backbone.training
    policy.backbone.eval()
    bar = tqdm(total=n, desc="feature cache", unit="frame", disable=not progress, dynamic_ncols=True)
    try:
        with torch.no_grad(), torch.random.fork_rng(devices=[]), autocast():
            for batch in loader:
                features = policy.encode(batch)
                with np.errstate(over="ignore"):  # checked just below
                    h = features.hidden.float().cpu().numpy().astype(dtype)  # (b, K, Lb, D)
                m = features.mask.cpu().numpy()  # (b, Lb)
                if not np.isfinite(h).all():
                    worst = float(features.hidden.abs().max())
                    raise ValueError(
                        f"backbone features reach {worst:.3g}, past {np.dtype(dtype).name}'s range; "
                        "set train.feature_cache_dtype=float32"
                    )
                b, length = m.shape
                if hidden is None or length > hidden.shape[2]:
                    new_length = length if hidden is None else max(length, -(-hidden.shape[2] * 5 // 4))
                    hidden, mask = _grow(tmp, hidden, mask, done, (n, k, new_length, d), dtype)
                hidden[done : done + b, :, :length] = h
                mask[done : done + b, :length] = m
                done += b
                bar.update(b)
    finally:
        bar.close()
        policy.backbone.train(was_training)
    if done != n:
        raise RuntimeError(f"the feature cache got {done} frames from a dataset of {n}")
    hidden.flush()
    mask.flush()
    return list(hidden.shape)


def _grow(tmp: Path, hidden, mask, done: int, shape: tuple, dtype):
    """New zero-padded memmaps of ``shape`` (N, K, L, D) holding the first ``done`` rows of the old ones."""
    free = shutil.disk_usage(tmp).free
    need = int(np.prod(shape)) * np.dtype(dtype).itemsize + shape[0] * shape[2]  # hidden + mask bytes
    if need > free:
        raise OSError(f"the feature cache needs {need / 1e9:.1f} GB in {tmp.parent}, {free / 1e9:.1f} GB are free")
    new_hidden = np.lib.format.open_memmap(tmp / f"grow-{HIDDEN_FILE}", mode="w+", dtype=dtype, shape=shape)
    n, _, length, _ = shape
    new_mask = np.lib.format.open_memmap(tmp / f"grow-{MASK_FILE}", mode="w+", dtype=np.bool_, shape=(n, length))
    if hidden is not None:
        old = hidden.shape[2]
        for s in range(0, done, 256):
            new_hidden[s : min(done, s + 256), :, :old] = hidden[s : min(done, s + 256)]
        new_mask[:done, :old] = mask[:done]
        del hidden, mask
    new_hidden.flush()
    new_mask.flush()
    del new_hidden, new_mask
    os.replace(tmp / f"grow-{HIDDEN_FILE}", tmp / HIDDEN_FILE)
    os.replace(tmp / f"grow-{MASK_FILE}", tmp / MASK_FILE)
    return (
        np.lib.format.open_memmap(tmp / HIDDEN_FILE, mode="r+"),
        np.lib.format.open_memmap(tmp / MASK_FILE, mode="r+"),
    )


# ---------------------------------------------------------------- training data
class CachedFeatures(torch.utils.data.Dataset):
    """``dataset``'s items without their camera images, with ``features.hidden`` (K, L, D) and
    ``features.mask`` (L,) from ``cache``. A ``ChunkedDataset`` is read without decoding any image."""

    def __init__(self, dataset, cache: FeatureCache, image_keys: list[str] | None = None):
        if len(dataset) != len(cache):
            raise ValueError(f"the feature cache holds {len(cache)} frames, the dataset {len(dataset)}")
        if isinstance(dataset, ChunkedDataset):
            self.image_keys = list(dataset.image_keys)
            dataset = copy.copy(dataset)
            dataset.image_keys = []  # ChunkedDataset then reads state, task and actions only
        else:
            self.image_keys = list(image_keys or [])
        self.dataset, self.cache = dataset, cache

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i: int) -> dict:
        item = {k: v for k, v in self.dataset[i].items() if k not in self.image_keys}
        item[FEATURES_HIDDEN], item[FEATURES_MASK] = self.cache.features(i)
        return item


class CachedCollate:
    """Wraps a collate function: features are stacked and cut to the batch's longest prompt (as the
    processor pads a batch), everything else goes through ``collate_fn``."""

    def __init__(self, collate_fn):
        self.collate_fn = collate_fn

    def __call__(self, items: list[dict]) -> dict:
        hidden = torch.stack([it[FEATURES_HIDDEN] for it in items])  # (B, K, L, D)
        mask = torch.stack([it[FEATURES_MASK] for it in items])  # (B, L)
        length = int(mask.any(0).nonzero().max()) + 1 if mask.any() else 1
        rest = [{k: v for k, v in it.items() if k not in (FEATURES_HIDDEN, FEATURES_MASK)} for it in items]
        return {**self.collate_fn(rest), FEATURES_HIDDEN: hidden[:, :, :length], FEATURES_MASK: mask[:, :length]}


def training_data(policy, dataset, collate_fn, cfg, accelerator):
    """What the trainer uses with a frozen backbone: (CachedFeatures, CachedCollate). The main process
    computes the cache (or finds it); the others wait, then open it."""
    root = Path(cfg.feature_cache_dir or Path(cfg.output_dir) / "feature_cache")
    with accelerator.main_process_first():
        cache = build_feature_cache(
            policy, dataset, collate_fn, root, dtype=cfg.feature_cache_dtype, batch_size=cfg.batch_size,
            num_workers=cfg.num_workers, autocast=accelerator.autocast, progress=accelerator.is_main_process,
        )  # fmt: skip
    if accelerator.is_main_process:
        what = f"computed in {cache.manifest['seconds']:.1f} s" if cache.computed else "reused"
        print(f"feature cache ({len(cache)} frames, {cache.manifest['dtype']}, {what}): {cache.path}")
    return CachedFeatures(dataset, cache, image_keys=list(policy.config.image_keys)), CachedCollate(collate_fn)
