"""MP4 camera streams of LeRobot datasets, with PyAV: write, decode whole (tests, benchmarks), and read one frame
by its timestamp (what training does).

``VideoFrames.frame_at(path, t)`` seeks to the keyframe at or before ``t`` and decodes forward to the frame at
``t``; a read just ahead of the previous one in the same file decodes on without seeking (a sequential pass).
A few containers stay open per process (a forked data-loader worker opens its own). LeRobot v3.0 packs many
episodes into one file, so decoding a whole file per frame, as an earlier reader did, mostly waited on the
decoder: measured here, 1.78 s for a 300-frame file against 13 ms for one seek (``eval/video_decode.py``
prints the figures for a many-episode file).
"""

from __future__ import annotations

import collections
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

SEQUENTIAL_S = 1.0  # a read up to this far ahead of the last decoded frame decodes on instead of seeking


def _av():
    try:
        import av
    except ImportError as e:
        raise ImportError(f"the dataset stores video; decoding needs PyAV: pip install av ({e})") from None
    return av


def encode_video(frames: np.ndarray, path: str | Path, fps: int, gop: int = 1) -> None:
    """uint8 (T, H, W, 3) -> an H.264 MP4 (yuv420p, lossy). ``gop``: frames per keyframe (1 = every frame a
    keyframe; published LeRobot sets use longer groups, which the reader seeks within)."""
    av = _av()
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height = frames.shape[2], frames.shape[1]
        stream.pix_fmt = "yuv420p"
        stream.options = {"g": str(gop), "crf": "18", "bf": "0"}
        for img in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")))
        container.mux(stream.encode())


def decode_video(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """All frames of an MP4 file: uint8 (T, H, W, 3) and their times in seconds (T,)."""
    frames, times = [], []
    with _av().open(str(path)) as container:
        for frame in container.decode(container.streams.video[0]):
            frames.append(frame.to_ndarray(format="rgb24"))
            times.append(float(frame.time))
    return np.stack(frames), np.asarray(times)


@dataclass
class _Open:
    container: object
    stream: object
    frames: object = None  # the decoder's frame iterator since the last seek
    last: tuple[float, np.ndarray] | None = None  # the last decoded frame: (time s, uint8 (H, W, 3))
    seeks: int = field(default=0)


class VideoFrames:
    """Frames by timestamp from a few open MP4 files (least recently used closed first)."""

    def __init__(self, max_open: int = 8):
        self.max_open = max_open
        self._open: collections.OrderedDict[str, _Open] = collections.OrderedDict()
        self._pid = os.getpid()

    def _get(self, path: str) -> _Open:
        if os.getpid() != self._pid:  # a forked worker: the parent's decoders are not ours to use
            self._open, self._pid = collections.OrderedDict(), os.getpid()
        if path in self._open:
            self._open.move_to_end(path)
            return self._open[path]
        container = _av().open(path)
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        entry = self._open[path] = _Open(container, stream)
        while len(self._open) > self.max_open:
            self._open.popitem(last=False)[1].container.close()
        return entry

    def frame_at(self, path: str | Path, t: float, tolerance: float) -> np.ndarray:
        """uint8 (H, W, 3): the frame within ``tolerance`` seconds of ``t``; ValueError when there is none."""
        entry = self._get(str(path))
        if entry.last is not None and abs(entry.last[0] - t) <= tolerance:
            return entry.last[1]  # asked again (two cameras of one row share nothing; one camera's rows may)
        if entry.frames is None or entry.last is None or not (entry.last[0] < t <= entry.last[0] + SEQUENTIAL_S):
            offset = int(max(t - tolerance, 0.0) / entry.stream.time_base)
            entry.container.seek(offset, stream=entry.stream, backward=True, any_frame=False)
            entry.frames, entry.last, entry.seeks = entry.container.decode(entry.stream), None, entry.seeks + 1
        for frame in entry.frames:
            ft = float(frame.time)
            if ft < t - tolerance:
                continue  # before the frame we want: decoded and dropped (from the keyframe on)
            if ft > t + tolerance:
                break
            entry.last = (ft, frame.to_ndarray(format="rgb24"))
            return entry.last[1]
        entry.frames = None  # past the end, or beyond t: the next read seeks
        raise ValueError(f"{path}: no video frame at t={t:.3f}s")

    def close(self) -> None:
        while self._open:
            self._open.popitem()[1].container.close()
