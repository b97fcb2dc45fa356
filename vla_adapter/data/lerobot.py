"""LeRobot datasets, format v2.1 (and v2.0) and v3.0, read and written without the ``lerobot`` package.

    ds = LeRobotDataset("path/to/dataset")             # or a hub id, for users online
    frame = ds[0]   # {"observation.images.image": uint8 (H, W, 3), "observation.state": (S,), "action": (A,),
                    #  "task": str, "episode_index": int, "frame_index": int, ...}

v2.1 keeps one parquet file per episode (``data/chunk-000/episode_000000.parquet``) and JSON-lines
metadata (``meta/episodes.jsonl``, ``meta/tasks.jsonl``); v3.0 concatenates episodes into
``data/chunk-000/file-000.parquet`` with parquet metadata (``meta/episodes/``, ``meta/tasks.parquet``).
Cameras are images in parquet (PNG bytes) or MP4 video (``videos/...``, one frame read by its timestamp with
PyAV: ``data/video.py``).

A ``FeatureMap`` says which dataset keys are the cameras, the state, the action and the task; the
default one detects the LIBERO LeRobot layouts (``observation.images.image`` + ``image2`` or
``wrist_image``, ``observation.state``, ``action``; or openpi's ``image``, ``wrist_image``, ``state``,
``actions``) and renames them to the keys the policy takes. Every check a user's data can fail runs in
the constructor, before any heavy work, with a one-line error naming the episode and frame.
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vla_adapter import files
from vla_adapter.data.video import VideoFrames

VIDEO_FRAMES = VideoFrames()  # this process's open video files (read by timestamp, see data/video.py)

STATE, ACTION, TASK, IMAGE_PREFIX = "observation.state", "action", "task", "observation.images."
V21_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
# Camera aliases of the published LIBERO layouts -> our key (the policy's default image_keys).
CAMERA_ALIASES = {
    "observation.images.image": "observation.images.image",
    "observation.images.image2": "observation.images.wrist_image",
    "observation.images.wrist_image": "observation.images.wrist_image",
    "image": "observation.images.image",
    "wrist_image": "observation.images.wrist_image",
}


@dataclass
class FeatureMap:
    """Which dataset keys play which part. ``cameras`` maps our key -> the dataset's key."""

    cameras: dict[str, str] = field(default_factory=dict)  # {"observation.images.<camera>": dataset key}
    state: str | None = STATE  # the dataset's state key (None: the dataset has no state)
    action: str = ACTION  # the dataset's action key
    task: str = "task_index"  # a task_index column (-> meta/tasks) or a column of instruction strings
    extra: list[str] = field(default_factory=list)  # other numeric keys to pass through as they are

    @classmethod
    def detect(cls, features: dict) -> FeatureMap:
        """The default: every image/video feature is a camera (LIBERO names aliased), usual state/action names."""
        cams = {}
        for key, ft in features.items():
            if ft.get("dtype") in ("image", "video"):
                ours = CAMERA_ALIASES.get(key, key if key.startswith(IMAGE_PREFIX) else IMAGE_PREFIX + key)
                cams[ours] = key
        state = next((k for k in (STATE, "state", "observation.state.joint") if k in features), None)
        action = next((k for k in (ACTION, "actions") if k in features), ACTION)
        task = "task_index" if "task_index" in features else TASK
        index = ("timestamp", "frame_index", "episode_index", "index", "task_index")
        skip = (state, action, *index)
        # other float features (e.g. observation.environment_state) pass through as they are
        extra = [k for k, ft in features.items() if ft.get("dtype", "").startswith("float") and k not in skip]
        return cls(cams, state, action, task, extra)


def _read_json(path: Path):
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: is this a LeRobot dataset folder?")
    return files.read_json(path)


def _read_jsonl(path: Path) -> list[dict]:
    return files.read_jsonl(path)


def numeric_column(table, key: str) -> np.ndarray:
    """A pyarrow column of fixed-length lists (or scalars) -> (N, D) float array."""
    import pyarrow as pa
    import pyarrow.compute as pc

    col = table.column(key).combine_chunks()
    if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type):
        lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False)
        if len(lengths) and (lengths != lengths[0]).any():
            i = int(np.flatnonzero(lengths != lengths[0])[0])
            raise ValueError(f"{key!r} has {lengths[i]} dims at row {i} but {lengths[0]} at row 0")
        flat = pc.list_flatten(col).to_numpy(zero_copy_only=False)
        return flat.astype(np.float64).reshape(len(col), -1)
    return col.to_numpy(zero_copy_only=False).astype(np.float64).reshape(len(col), 1)


def _decode_image(value) -> np.ndarray:
    from PIL import Image

    data = value["bytes"] if isinstance(value, dict) else value
    return np.array(Image.open(io.BytesIO(data)).convert("RGB"))  # (H, W, 3) uint8, writable


def check_schemas(paths: list[str]) -> None:
    """One line naming the first parquet file whose columns or types differ from the first file's (a file of
    another dataset dropped in): read from the footers only, before anything is loaded."""
    import pyarrow.parquet as pq

    def columns(path: str) -> dict:
        try:
            schema = pq.read_schema(path)
        except Exception as e:  # noqa: BLE001 - pyarrow raises several types for a file that is not parquet
            raise ValueError(f"{path} is not a readable parquet file ({e})") from None
        return {f.name: str(f.type) for f in schema}

    first = columns(paths[0])
    for path in paths[1:]:
        cols = columns(path)
        if cols != first:
            extra, lost = sorted(set(cols) - set(first)), sorted(set(first) - set(cols))
            typed = sorted(k for k in set(cols) & set(first) if cols[k] != first[k])
            raise ValueError(
                f"{path} has another schema than {paths[0]} (extra columns {extra}, missing {lost}, other types "
                f"{typed}): is it from another dataset?"
            )


def arrow_cache_dir() -> str | None:
    """Where ``datasets`` keeps its memory-mapped arrow copies: the user's HF_DATASETS_CACHE / HF_HOME when set,
    else the project's cache folder (never the home folder unasked)."""
    if os.environ.get("HF_DATASETS_CACHE") or os.environ.get("HF_HOME"):
        return None  # datasets' own resolution of the user's settings
    from vla_adapter.envs import cache_dir

    return str(cache_dir() / "huggingface" / "datasets")


class LeRobotDataset:
    """Frames of a local LeRobot dataset (v2.0, v2.1 or v3.0) in our keys; see the module docstring."""

    def __init__(self, root: str | Path, features: FeatureMap | None = None, check: bool = True):
        root = Path(root)
        if not root.exists() and "/" in str(root) and not str(root).startswith((".", "/")):
            from huggingface_hub import snapshot_download  # a hub id, for users online

            root = Path(snapshot_download(repo_id=str(root), repo_type="dataset"))
        self.root = root
        self.info = _read_json(root / "meta" / "info.json")
        self.version = str(self.info.get("codebase_version", "v2.1"))
        if not self.version.startswith(("v2", "v3")):
            raise ValueError(f"{root}: LeRobot format {self.version!r} is not supported (v2.0, v2.1, v3.0 are)")
        self.fps = int(self.info["fps"])
        self.features = self.info["features"]
        self.map = features or FeatureMap.detect(self.features)
        self._check_keys()
        self._load_meta()
        self._load_data()
        if check:
            self.validate()

    # ------------------------------------------------------------------ metadata
    def _check_keys(self) -> None:
        m = self.map
        wanted = list(m.cameras.values()) + [m.action] + ([m.state] if m.state else []) + list(m.extra)
        if m.task != TASK:
            wanted.append(m.task)
        missing = [k for k in wanted if k not in self.features]
        if missing:
            raise KeyError(f"{self.root}: feature(s) {missing} not in meta/info.json; it has {sorted(self.features)}")

    def _load_meta(self) -> None:
        meta = self.root / "meta"
        if self.version.startswith("v3"):
            import pyarrow.parquet as pq

            tasks = pq.read_table(meta / "tasks.parquet").to_pandas()
            names = tasks["task"] if "task" in tasks.columns else tasks.index
            self.tasks = {int(i): str(t) for i, t in zip(tasks["task_index"], names, strict=True)}
            files = sorted((meta / "episodes").glob("*/*.parquet"))
            rows = [r for f in files for r in pq.read_table(f).to_pylist()]
            self.episodes = {int(r["episode_index"]): r for r in rows}
        else:
            self.tasks = {int(r["task_index"]): r["task"] for r in _read_jsonl(meta / "tasks.jsonl")}
            self.episodes = {int(r["episode_index"]): r for r in _read_jsonl(meta / "episodes.jsonl")}
        if not self.episodes:
            raise ValueError(f"{self.root}: no episodes in meta/")

    def _data_files(self) -> list[Path]:
        if self.version.startswith("v3"):
            files = sorted((self.root / "data").glob("*/*.parquet"))
        else:
            size = int(self.info.get("chunks_size", 1000))
            tmpl = self.info.get("data_path", V21_DATA_PATH)
            files = [self.root / tmpl.format(episode_chunk=e // size, episode_index=e) for e in sorted(self.episodes)]
        missing = [str(f) for f in files if not f.is_file()]
        if missing or not files:
            raise FileNotFoundError(f"{self.root}: data files missing: {missing[:3] or 'data/ is empty'}")
        return files

    def _load_data(self) -> None:
        import datasets

        files = [str(f) for f in self._data_files()]
        check_schemas(files)
        quiet = not datasets.utils.are_progress_bars_disabled()
        if quiet:
            datasets.disable_progress_bars()
        try:
            ds = datasets.load_dataset("parquet", data_files=files, split="train", cache_dir=arrow_cache_dir())
        finally:
            if quiet:
                datasets.enable_progress_bars()
        for key, ft in self.features.items():
            if ft.get("dtype") == "image" and key in ds.column_names:
                ds = ds.cast_column(key, datasets.Image(decode=False))  # we decode the PNG bytes ourselves
        self.hf = ds
        table = ds.data
        self.episode_index = numeric_column(table, "episode_index")[:, 0].astype(np.int64)  # (N,)
        self.frame_index = numeric_column(table, "frame_index")[:, 0].astype(np.int64)  # (N,)
        self.timestamp = numeric_column(table, "timestamp")[:, 0]  # (N,)
        self.action = numeric_column(table, self.map.action).astype(np.float32)  # (N, A)
        self.state = numeric_column(table, self.map.state).astype(np.float32) if self.map.state else None  # (N, S)
        self.extra = {k: numeric_column(table, k).astype(np.float32) for k in self.map.extra}
        if self.map.task in ds.column_names and self.map.task != TASK:
            self.task_index = numeric_column(table, self.map.task)[:, 0].astype(np.int64)
        else:
            self.task_index = None
        # contiguous runs of episode_index: frames [start, end) of each episode
        change = np.flatnonzero(np.diff(self.episode_index)) + 1
        starts = np.concatenate([[0], change])
        ends = np.concatenate([change, [len(self.episode_index)]])
        self.episode_bounds = {int(self.episode_index[s]): (int(s), int(e)) for s, e in zip(starts, ends, strict=True)}
        if len(self.episode_bounds) != len(starts):
            raise ValueError(f"{self.root}: the frames of an episode are not contiguous in data/")

    def _where(self, row: int) -> str:
        return f"episode {int(self.episode_index[row])} frame {int(self.frame_index[row])}"

    # ------------------------------------------------------------------ checks (before heavy work)
    def validate(self) -> None:
        """NaN/inf, shapes against meta/info.json, missing images or videos: one line naming episode and frame."""
        arrays = {self.map.action: self.action, **self.extra}
        if self.map.state:
            arrays[self.map.state] = self.state
        for key, arr in arrays.items():
            want = int(np.prod(self.features[key].get("shape", [arr.shape[1]])))
            if arr.shape[1] != want:
                raise ValueError(
                    f"{self.root}: {key!r} has {arr.shape[1]} dims at {self._where(0)} but meta/info.json says {want}"
                )
            bad = ~np.isfinite(arr).all(axis=1)
            if bad.any():
                r = int(np.flatnonzero(bad)[0])
                raise ValueError(f"{self.root}: {key!r} holds NaN/inf at {self._where(r)} ({int(bad.sum())} frames)")
        for key in self.map.cameras.values():
            if self.features[key]["dtype"] == "video":
                for e in self.episode_bounds:
                    path = self._video_path(key, e)[0]
                    if not path.is_file():
                        raise FileNotFoundError(f"{self.root}: {key!r} video of episode {e} frame 0 missing: {path}")
                continue
            col = self.hf.data.column(key).combine_chunks()
            import pyarrow.compute as pc

            nulls = np.asarray(col.is_null().to_numpy(zero_copy_only=False))
            if col.type.num_fields:  # {bytes, path} struct: a null bytes field is a missing image too
                nulls |= np.asarray(pc.is_null(pc.struct_field(col, "bytes")).to_numpy(zero_copy_only=False))
            if nulls.any():
                r = int(np.flatnonzero(nulls)[0])
                raise ValueError(f"{self.root}: image {key!r} is missing at {self._where(r)}")
            shape = self.features[key].get("shape")
            first = _decode_image(col[0].as_py())
            if shape and list(first.shape) != [int(s) for s in shape]:
                raise ValueError(
                    f"{self.root}: image {key!r} is {list(first.shape)} at {self._where(0)} but meta/info.json "
                    f"says {shape}"
                )
        if self.task_index is not None:
            unknown = sorted(set(np.unique(self.task_index).tolist()) - set(self.tasks))
            if unknown:
                r = int(np.flatnonzero(np.isin(self.task_index, unknown))[0])
                raise ValueError(f"{self.root}: task_index {unknown[0]} at {self._where(r)} is not in meta/tasks")

    # ------------------------------------------------------------------ frames
    def __len__(self) -> int:
        return len(self.episode_index)

    @property
    def num_episodes(self) -> int:
        return len(self.episode_bounds)

    def _video_path(self, key: str, episode: int) -> tuple[Path, float]:
        """The file holding ``episode``'s frames of video ``key`` and the episode's start time in it."""
        if self.version.startswith("v3"):
            ep = self.episodes[episode]
            tmpl = self.info.get("video_path", "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4")
            chunk, file = int(ep[f"videos/{key}/chunk_index"]), int(ep[f"videos/{key}/file_index"])
            path = tmpl.format(video_key=key, chunk_index=chunk, file_index=file)
            return self.root / path, float(ep.get(f"videos/{key}/from_timestamp", 0.0))
        size = int(self.info.get("chunks_size", 1000))
        tmpl = self.info.get("video_path") or V21_VIDEO_PATH
        return self.root / tmpl.format(episode_chunk=episode // size, video_key=key, episode_index=episode), 0.0

    def image(self, row: int, ours: str) -> np.ndarray:
        """uint8 (H, W, 3) of camera ``ours`` at frame ``row``."""
        key = self.map.cameras[ours]
        if self.features[key]["dtype"] == "video":
            path, start = self._video_path(key, int(self.episode_index[row]))
            try:  # the episode's offset in the file (v3.0 packs episodes) + the frame's time in the episode
                return VIDEO_FRAMES.frame_at(path, start + float(self.timestamp[row]), tolerance=0.5 / self.fps)
            except ValueError as e:
                raise ValueError(f"{e} for {self._where(row)}") from None
        try:
            return _decode_image(self.hf.data.column(key)[row].as_py())
        except (OSError, ValueError, TypeError) as e:  # PIL's UnidentifiedImageError is an OSError
            raise ValueError(f"{self.root}: {key} of {self._where(row)} is not a readable image ({e})") from None

    def task(self, row: int) -> str:
        if self.task_index is not None:
            return self.tasks[int(self.task_index[row])]
        return str(self.hf.data.column(TASK)[row].as_py())

    def __getitem__(self, row: int) -> dict:
        if not -len(self) <= row < len(self):
            raise IndexError(f"frame {row} out of range for {len(self)} frames")
        row = row % len(self)
        out = {ours: self.image(row, ours) for ours in self.map.cameras}
        if self.state is not None:
            out[STATE] = self.state[row]
        out[ACTION] = self.action[row]
        out.update({k: v[row] for k, v in self.extra.items()})
        out[TASK] = self.task(row)
        out["episode_index"] = int(self.episode_index[row])
        out["frame_index"] = int(self.frame_index[row])
        out["timestamp"] = float(self.timestamp[row])
        return out
