"""Per-dimension normalization, applied by the policy (never by a head).

Statistics are JSON: ``{key: {"mean": [...], "std": [...], "min": [...], "max": [...], "q01": [...],
"q99": [...]}}``, computed from the training set and saved with every checkpoint. Each key has a mode;
``raw_dims`` lists dims of a key that stay in robot units (e.g. a binary gripper).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch

from vla_adapter import files

NORM_MODES = ("mean_std", "min_max", "quantile", "identity")
_NEEDS = {"mean_std": ("mean", "std"), "min_max": ("min", "max"), "quantile": ("q01", "q99"), "identity": ()}
EPS = 1e-6


class Normalizer:
    def __init__(self, stats: dict, modes: dict[str, str], raw_dims: dict[str, list[int]] | None = None):
        self.stats = {k: {s: [float(x) for x in v] for s, v in d.items()} for k, d in stats.items()}
        self.modes = dict(modes)
        self.raw_dims = {k: [int(i) for i in v] for k, v in (raw_dims or {}).items()}
        for key, mode in self.modes.items():
            if mode not in NORM_MODES:
                raise ValueError(f"normalization mode for {key!r} must be one of {NORM_MODES}, got {mode!r}")
            missing = [s for s in _NEEDS[mode] if s not in self.stats.get(key, {})]
            if missing:
                raise ValueError(
                    f"normalization of {key!r} with {mode!r} needs statistics {missing}; have "
                    f"{sorted(self.stats.get(key, {}))}"
                )
            for s in _NEEDS[mode]:
                bad = [x for x in self.stats[key][s] if not math.isfinite(x)]
                if bad:
                    raise ValueError(f"statistic {key}.{s} holds non-finite values {bad[:3]}")

    def check_dims(self, dims: dict[str, int], where: str = "normalization") -> None:
        """One-line error where a normalized key's statistics do not have that key's size (e.g. a
        normalization.json of another dataset beside a checkpoint)."""
        for key, size in dims.items():
            mode = self.modes.get(key, "identity")
            for s in _NEEDS[mode]:
                n = len(self.stats[key][s])
                if n != size:
                    raise ValueError(f"{where}: statistics {key}.{s} have {n} dims, the policy's {key} has {size}")
        for key, dims_ in self.raw_dims.items():
            bad = [i for i in dims_ if key in dims and not 0 <= i < dims[key]]
            if bad:
                raise ValueError(f"{where}: raw_dims of {key!r} {bad} are outside its {dims[key]} dims")

    @classmethod
    def identity(cls, keys) -> Normalizer:
        return cls({}, {k: "identity" for k in keys})

    def _affine(self, key: str, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Returns (scale, offset) with normalized = (x - offset) / scale, shaped (D,)."""
        mode = self.modes.get(key, "identity")
        if mode == "identity":
            return None
        st = self.stats[key]

        def t(name):
            v = torch.tensor(st[name], dtype=x.dtype, device=x.device)
            if v.shape[0] != x.shape[-1]:
                raise ValueError(f"statistics {key}.{name} have {v.shape[0]} dims but the data has {x.shape[-1]}")
            return v

        if mode == "mean_std":
            scale, offset = t("std") + EPS, t("mean")
        else:
            lo, hi = (t("min"), t("max")) if mode == "min_max" else (t("q01"), t("q99"))
            scale, offset = (hi - lo).clamp_min(EPS) / 2, (hi + lo) / 2  # maps [lo, hi] to [-1, 1]
        raw = self.raw_dims.get(key)
        if raw:
            scale, offset = scale.clone(), offset.clone()
            scale[raw], offset[raw] = 1.0, 0.0
        return scale, offset

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        a = self._affine(key, x)
        return x if a is None else (x - a[1]) / a[0]

    def unnormalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        a = self._affine(key, x)
        return x if a is None else x * a[0] + a[1]

    def to_dict(self) -> dict:
        return {"stats": self.stats, "modes": self.modes, "raw_dims": self.raw_dims}

    @classmethod
    def from_dict(cls, d: dict) -> Normalizer:
        return cls(d["stats"], d["modes"], d.get("raw_dims"))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path: str | Path) -> Normalizer:
        return cls.from_dict(files.read_json(path))
