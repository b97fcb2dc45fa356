"""Write LeRobot v2.1 datasets one episode at a time, atomically and resumably.

    w = LeRobotWriter(root, fps=20, features={...})   # reopens an existing dataset and continues it
    w.add_episode({"observation.state": (T, 8), "action": (T, 7), "observation.images.image": uint8 (T, H, W, 3)},
                  task="pick up the milk and place it in the basket")

Layout: ``data/chunk-000/episode_000000.parquet`` (images as PNG bytes in parquet, or MP4 under ``videos/``
with ``video=True``), ``meta/info.json``, ``meta/episodes.jsonl``, ``meta/episodes_stats.jsonl``,
``meta/tasks.jsonl``. Each file is written to a temporary name and renamed into place, and an episode's
files come before its line in ``meta/``: a crash leaves at most an unlisted episode, which the next
writer deletes, so no half-written episode is ever visible.
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np

from vla_adapter import files
from vla_adapter.data.lerobot import V21_DATA_PATH, V21_VIDEO_PATH
from vla_adapter.data.video import encode_video

CHUNKS_SIZE = 1000
INDEX_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}


def atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _png(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def episode_stats(arr: np.ndarray) -> dict:
    """LeRobot's per-episode statistics of a (T, D) array."""
    a = arr.astype(np.float64)
    return {
        "min": a.min(0).tolist(), "max": a.max(0).tolist(), "mean": a.mean(0).tolist(), "std": a.std(0).tolist(),
        "count": [len(a)],
    }  # fmt: skip


class LeRobotWriter:
    def __init__(self, root: str | Path, fps: int, features: dict, robot_type: str | None = None, video=False):
        """``features``: {key: {"dtype": "float32" | "image", "shape": [...], "names": ...}} (index keys are added)."""
        self.root = Path(root)
        self.video = video
        self.meta = self.root / "meta"
        self.meta.mkdir(parents=True, exist_ok=True)
        feats = {k: dict(v) for k, v in features.items()}
        for v in feats.values():
            if v["dtype"] in ("image", "video"):
                v["dtype"] = "video" if video else "image"
        feats.update(INDEX_FEATURES)
        info_path = self.meta / "info.json"
        if info_path.is_file():  # resume: the dataset on disk must be the one asked for
            self.info = files.read_json(info_path)
            if self.info["features"] != feats or self.info["fps"] != fps:
                raise ValueError(
                    f"{self.root} holds a dataset with other features or fps ({self.info['fps']}); "
                    "use a new --out folder or delete it"
                )
        else:
            self.info = {
                "codebase_version": "v2.1", "robot_type": robot_type, "total_episodes": 0, "total_frames": 0,
                "total_tasks": 0, "total_videos": 0, "total_chunks": 0, "chunks_size": CHUNKS_SIZE, "fps": fps,
                "splits": {"train": "0:0"}, "data_path": V21_DATA_PATH,
                "video_path": V21_VIDEO_PATH if video else None, "features": feats,
            }  # fmt: skip
        self.episodes = self._read_jsonl("episodes.jsonl")
        self.stats = self._read_jsonl("episodes_stats.jsonl")[: len(self.episodes)]
        self.tasks = {r["task"]: r["task_index"] for r in self._read_jsonl("tasks.jsonl")}
        self._drop_unlisted()

    def _read_jsonl(self, name: str) -> list[dict]:
        path = self.meta / name
        return files.read_jsonl(path)

    def _drop_unlisted(self) -> None:
        """Files of an episode whose meta line was never written (an interrupted run)."""
        n = len(self.episodes)
        for sub in ("data", "videos"):
            for f in (self.root / sub).rglob("episode_*"):
                if ".tmp" in f.name or int(f.name.split("_")[1].split(".")[0]) >= n:
                    f.unlink()

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    def episode_meta(self) -> list[dict]:
        return list(self.episodes)

    def add_episode(self, frames: dict[str, np.ndarray], task: str, extra: dict | None = None) -> int:
        """Writes one episode; ``frames[key]`` is (T, ...) for every feature; ``extra`` goes into its meta line."""
        feats = self.info["features"]
        missing = [k for k in feats if k not in INDEX_FEATURES and k not in frames]
        if missing:
            raise KeyError(f"episode is missing features {missing}; it has {sorted(frames)}")
        t = len(frames[next(iter(frames))])
        e, start = len(self.episodes), self.info["total_frames"]
        if task not in self.tasks:
            self.tasks[task] = len(self.tasks)
        chunk = e // CHUNKS_SIZE
        columns = {}
        for key, ft in feats.items():
            if key in INDEX_FEATURES:
                continue
            arr = np.asarray(frames[key])
            if len(arr) != t or list(arr.shape[1:]) != [int(s) for s in ft["shape"]]:
                raise ValueError(f"episode {e}: {key!r} is {list(arr.shape)}, expected [{t}, *{ft['shape']}]")
            if ft["dtype"] == "image":
                columns[key] = [{"bytes": _png(img), "path": None} for img in arr]
            elif ft["dtype"] == "video":
                path = self.root / V21_VIDEO_PATH.format(episode_chunk=chunk, video_key=key, episode_index=e)
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_name(path.name + ".tmp.mp4")
                encode_video(arr, tmp, self.info["fps"])
                os.replace(tmp, path)
            else:
                if not np.isfinite(arr).all():
                    bad = int(np.flatnonzero(~np.isfinite(arr.reshape(t, -1)).all(1))[0])
                    raise ValueError(f"episode {e} frame {bad}: {key!r} holds NaN/inf")
                columns[key] = arr.astype(np.float32).reshape(t, -1)
        columns["timestamp"] = (np.arange(t) / self.info["fps"]).astype(np.float32)
        columns["frame_index"] = np.arange(t, dtype=np.int64)
        columns["episode_index"] = np.full(t, e, dtype=np.int64)
        columns["index"] = np.arange(start, start + t, dtype=np.int64)
        columns["task_index"] = np.full(t, self.tasks[task], dtype=np.int64)
        self._write_parquet(columns, self.root / V21_DATA_PATH.format(episode_chunk=chunk, episode_index=e))

        # meta after the data: the episode becomes visible only now
        self.episodes.append({"episode_index": e, "tasks": [task], "length": t, **(extra or {})})
        numeric = {k: v for k, v in columns.items() if not isinstance(v, list)}
        self.stats.append(
            {"episode_index": e, "stats": {k: episode_stats(v.reshape(t, -1)) for k, v in numeric.items()}}
        )
        info = self.info
        info["total_episodes"], info["total_frames"] = e + 1, start + t
        info["total_tasks"], info["total_chunks"] = len(self.tasks), chunk + 1
        info["total_videos"] = (e + 1) * sum(ft["dtype"] == "video" for ft in feats.values())
        info["splits"] = {"train": f"0:{e + 1}"}
        lines = lambda rows: "".join(json.dumps(r) + "\n" for r in rows)  # noqa: E731
        atomic_write_text(self.meta / "tasks.jsonl", lines({"task_index": i, "task": k} for k, i in self.tasks.items()))
        atomic_write_text(self.meta / "episodes_stats.jsonl", lines(self.stats))
        atomic_write_text(self.meta / "episodes.jsonl", lines(self.episodes))
        atomic_write_text(self.meta / "info.json", json.dumps(info, indent=2))
        return e

    def _write_parquet(self, columns: dict, path: Path) -> None:
        import datasets
        import pyarrow.parquet as pq

        feats = {}
        for key, value in columns.items():
            ft = self.info["features"][key]
            if ft["dtype"] == "image":
                feats[key] = datasets.Image()
            elif key in INDEX_FEATURES:
                feats[key] = datasets.Value(ft["dtype"])
            else:
                feats[key] = datasets.List(datasets.Value("float32"), length=value.shape[1])
        data = {k: (v if isinstance(v, list) else (v if k in INDEX_FEATURES else list(v))) for k, v in columns.items()}
        ds = datasets.Dataset.from_dict(data, features=datasets.Features(feats))
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        pq.write_table(ds.data.table, str(tmp))  # keeps the "huggingface" features in the schema metadata
        os.replace(tmp, path)
