"""Frames read by timestamp (seek + decode forward) equal a whole-file decode's, in any order of reads."""

import numpy as np
import pytest

from vla_adapter.data.video import VideoFrames, decode_video, encode_video

FPS = 10


def _clip(path, n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    frames = np.zeros((n, 32, 32, 3), np.uint8)
    frames[..., 0] = (np.arange(n) * 7 % 256)[:, None, None]  # red: the frame number
    frames[..., 1:] = rng.integers(0, 256, (n, 4, 4, 2)).repeat(8, 1).repeat(8, 2)  # texture the codec must carry
    encode_video(frames, path, FPS, gop=12)  # several frames per keyframe: reads seek, then decode forward


def test_random_sequential_and_backward_reads_equal_the_full_decode(tmp_path):
    path = tmp_path / "many_episodes.mp4"
    _clip(path, 60, 0)
    full, times = decode_video(path)
    assert len(full) == 60 and np.allclose(times, np.arange(60) / FPS)
    reader = VideoFrames()

    def read(order):
        for i in order:
            got = reader.frame_at(path, i / FPS, tolerance=0.5 / FPS)
            np.testing.assert_array_equal(got, full[i], err_msg=f"frame {i}")

    read(np.random.default_rng(1).permutation(60).tolist())
    seeks = reader._open[str(path)].seeks
    read(range(20, 40))  # a sequential pass: one seek, then decoding on
    assert reader._open[str(path)].seeks == seeks + 1
    read([39, 5, 5, 59, 58])  # the same frame again, backwards, far ahead
    with pytest.raises(ValueError, match="no video frame at t=6.000s"):
        reader.frame_at(path, 6.0, tolerance=0.5 / FPS)
    np.testing.assert_array_equal(reader.frame_at(path, 0.0, tolerance=0.5 / FPS), full[0])  # usable after it
    reader.close()


def test_files_beyond_max_open_are_closed_and_reopened(tmp_path):
    paths = [tmp_path / f"{k}.mp4" for k in range(3)]
    for k, p in enumerate(paths):
        _clip(p, 15, k)
    full = [decode_video(p)[0] for p in paths]
    reader = VideoFrames(max_open=2)
    for i in (3, 14, 0, 7):
        for k, p in enumerate(paths):
            np.testing.assert_array_equal(reader.frame_at(p, i / FPS, tolerance=0.05), full[k][i])
    assert len(reader._open) == 2
    reader.close()
    assert not reader._open
