"""Random-access frame reads from one many-episode MP4, as LeRobot v3.0 packs them (printed, not asserted).

    .venv/bin/python eval/video_decode.py [--episodes 20] [--frames 150] [--size 128] [--gop 2] [--reads 200]

Writes a synthetic file (``--episodes`` x ``--frames`` frames of ``--size``² at 20 fps, H.264 with a keyframe
every ``--gop`` frames, LeRobot's default group), then times: a whole-file decode (what the reader did before
for every file it had not cached, holding all the frames in memory), random single-frame reads by timestamp
(``VideoFrames``: seek to the keyframe, decode forward), and a sequential pass over one episode.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from vla_adapter.data.video import VideoFrames, decode_video, encode_video  # noqa: E402

FPS = 20


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--frames", type=int, default=150, help="frames per episode")
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--gop", type=int, default=2, help="frames per keyframe")
    p.add_argument("--reads", type=int, default=200, help="random single-frame reads")
    args = p.parse_args()
    n = args.episodes * args.frames
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "file-000.mp4"
        frames = rng.integers(0, 256, (n, args.size // 8, args.size // 8, 3), dtype=np.uint8)
        frames = frames.repeat(8, 1).repeat(8, 2)  # blocks: a picture the codec keeps some detail of
        t0 = time.perf_counter()
        encode_video(frames, path, FPS, gop=args.gop)
        print(f"file: {args.episodes} episodes x {args.frames} frames of {args.size}² (gop {args.gop}), "
              f"{path.stat().st_size / 1e6:.1f} MB, written in {time.perf_counter() - t0:.1f} s")  # fmt: skip
        t0 = time.perf_counter()
        full, _ = decode_video(path)
        whole = time.perf_counter() - t0
        print(f"whole-file decode: {whole:.2f} s ({n / whole:.0f} frames/s), {full.nbytes / 1e6:.0f} MB of frames held")
        reader = VideoFrames()
        picks = rng.integers(0, n, args.reads)
        reader.frame_at(path, 0.0, tolerance=0.5 / FPS)  # open the file
        t0 = time.perf_counter()
        for i in picks:
            got = reader.frame_at(path, i / FPS, tolerance=0.5 / FPS)
            assert np.array_equal(got, full[i]), i
        rand = time.perf_counter() - t0
        print(
            f"random reads (seek + decode forward): {args.reads / rand:.0f} frames/s, "
            f"{rand / args.reads * 1e3:.1f} ms each"
        )
        start = int(rng.integers(0, args.episodes)) * args.frames
        t0 = time.perf_counter()
        for i in range(start, start + args.frames):
            reader.frame_at(path, i / FPS, tolerance=0.5 / FPS)
        seq = time.perf_counter() - t0
        print(f"sequential pass over one episode: {args.frames / seq:.0f} frames/s")
        print(f"one random read costs {rand / args.reads / whole:.4f} of a whole-file decode")
        reader.close()


if __name__ == "__main__":
    main()
