"""Normalization statistics in one streaming pass, in the Normalizer's JSON format.

    stats = compute_stats(dataset)            # {key: {"mean", "std", "min", "max", "q01", "q99", "count"}}
    save_stats(stats, dataset.root)           # <root>/meta/normalization_stats.json, next to the data
    Normalizer(stats, modes={"action": "quantile", "observation.state": "mean_std"}, raw_dims={"action": [6]})

Mean and std use Chan's parallel update of (count, mean, M2) in float64, so batches of any size give
the same numbers as one big array. Quantiles are exact while a key has at most ``reservoir`` frames
and come from a uniform reservoir sample of that many frames beyond (the default 100 000 frames is
far more than the datasets we generate; q01/q99 of a uniform sample of that size are within ~0.1
percentile). ``binary_dims`` finds dims that take only two values (a gripper command), the usual
candidates for ``raw_dims``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from vla_adapter import files

STATS_FILE = "meta/normalization_stats.json"


class RunningStats:
    """Streaming per-dimension statistics of (N, D) batches."""

    def __init__(self, reservoir: int = 100_000, seed: int = 0):
        self.capacity = reservoir
        self.rng = np.random.default_rng(seed)
        self.count = 0
        self.mean = self.m2 = self.min = self.max = None
        self.sample: np.ndarray | None = None  # (<= capacity, D)

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, dtype=np.float64).reshape(len(x), -1)  # (N, D)
        if not len(x):
            return
        if not np.isfinite(x).all():
            raise ValueError(f"non-finite values in row {int(np.flatnonzero(~np.isfinite(x).all(1))[0])} of a batch")
        n, mean, m2 = len(x), x.mean(0), ((x - x.mean(0)) ** 2).sum(0)
        if self.count == 0:
            self.mean, self.m2, self.min, self.max = mean, m2, x.min(0), x.max(0)
            self.sample = np.empty((0, x.shape[1]))
        else:
            if x.shape[1] != self.mean.shape[0]:
                raise ValueError(f"batch has {x.shape[1]} dims, earlier batches had {self.mean.shape[0]}")
            total = self.count + n
            delta = mean - self.mean
            self.mean = self.mean + delta * n / total
            self.m2 = self.m2 + m2 + delta**2 * self.count * n / total
            self.min, self.max = np.minimum(self.min, x.min(0)), np.maximum(self.max, x.max(0))
        self._reservoir(x)
        self.count += n

    def _reservoir(self, x: np.ndarray) -> None:
        """Algorithm R, vectorised: row i of the stream replaces a random slot with prob capacity / (i + 1)."""
        room = self.capacity - len(self.sample)
        if room > 0:
            self.sample = np.concatenate([self.sample, x[:room]])
            x, first = x[room:], self.count + room
        else:
            first = self.count
        if len(x):
            slots = self.rng.integers(0, first + np.arange(len(x)) + 1)  # uniform in [0, i] for stream index i
            keep = slots < self.capacity
            self.sample[slots[keep]] = x[keep]  # later rows win on a repeated slot, as in the sequential loop

    def result(self) -> dict[str, list[float]]:
        if self.count == 0:
            raise ValueError("no data: statistics need at least one frame")
        q01, q99 = np.quantile(self.sample, [0.01, 0.99], axis=0)
        std = np.sqrt(self.m2 / self.count)
        return {
            "mean": self.mean.tolist(), "std": std.tolist(), "min": self.min.tolist(), "max": self.max.tolist(),
            "q01": q01.tolist(), "q99": q99.tolist(), "count": [float(self.count)],
        }  # fmt: skip

    def binary_dims(self) -> list[int]:
        """Dims whose every value is its min or its max (e.g. a -1/+1 gripper command)."""
        s = self.sample
        two = np.isclose(s, self.min) | np.isclose(s, self.max)
        return [int(d) for d in np.flatnonzero(two.all(0) & (self.max > self.min))]


def compute_stats(dataset, keys: list[str] | None = None, batch_frames: int = 4096, reservoir: int = 100_000):
    """Statistics of the numeric keys (default: action, state and extras) of a LeRobotDataset, one pass.

    Returns ``(stats, binary_dims)``: the Normalizer's JSON dict and {key: [binary dims]}.
    """
    arrays = {"action": dataset.action}
    if dataset.state is not None:
        arrays["observation.state"] = dataset.state
    arrays.update(dataset.extra)
    keys = list(arrays) if keys is None else keys
    unknown = [k for k in keys if k not in arrays]
    if unknown:
        raise KeyError(f"no numeric feature {unknown}; the dataset has {sorted(arrays)}")
    running = {k: RunningStats(reservoir) for k in keys}
    for start in range(0, len(dataset), batch_frames):  # a stream of batches, as from a data loader
        for k in keys:
            running[k].update(arrays[k][start : start + batch_frames])
    return {k: r.result() for k, r in running.items()}, {k: r.binary_dims() for k, r in running.items()}


def discrete_values(x: np.ndarray, max_values: int = 3) -> dict[str, list[float]]:
    """{dim: its values} for the dims of (N, D) ``x`` that take between 2 and ``max_values`` distinct values
    (a scripted gripper command: open/close, or Meta-World's 0 / 0.6 / 1 grab efforts), as
    ``PolicyConfig.action_values`` wants them."""
    out = {}
    for d in range(x.shape[1]):
        vals = np.unique(np.round(np.asarray(x[:, d], dtype=np.float64), 6))
        if 2 <= len(vals) <= max_values:
            out[str(d)] = [float(v) for v in vals]
    return out


def save_stats(stats: dict, root: str | Path) -> Path:
    path = Path(root) / STATS_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(stats, indent=2))
    return path


def load_stats(root: str | Path) -> dict:
    path = Path(root) / STATS_FILE if Path(root).is_dir() else Path(root)
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: compute it with vla_adapter.data.stats.compute_stats")
    return files.read_json(path)
