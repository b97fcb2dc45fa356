"""LeRobot reader on v2.1 (images in parquet, MP4 video) and v3.0 trees written here; stats; chunking."""

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from vla_adapter.data import ChunkedDataset, LeRobotDataset, LeRobotWriter, Normalizer, collate, compute_stats
from vla_adapter.data.stats import RunningStats, load_stats, save_stats
from vla_adapter.data.video import encode_video

FPS, RES = 10, 16
LENGTHS = [5, 3]  # two episodes
TASKS = ["pick up the milk", "open the drawer"]
IMG = {"dtype": "image", "shape": [RES, RES, 3], "names": ["height", "width", "channel"]}
FEATURES = {
    "observation.images.image": IMG,
    "observation.images.wrist_image": dict(IMG),
    "observation.state": {"dtype": "float32", "shape": [8], "names": None},
    "action": {"dtype": "float32", "shape": [7], "names": None},
}


def episode(e: int, t: int) -> dict:
    """Frames whose values encode (episode, frame), so every read can be checked exactly."""
    frame = np.arange(t)
    img = np.zeros((t, RES, RES, 3), np.uint8)
    img[..., 0] = 40 * e + 20 * frame[:, None, None]  # red encodes episode and frame (survives video coding)
    img[:, : RES // 2, :, 1] = 255  # top half green: the orientation survives the round trip
    return {
        "observation.images.image": img,
        "observation.images.wrist_image": img[:, ::-1].copy(),
        "observation.state": np.stack([np.full(8, 100 * e + f, np.float32) for f in frame]),
        "action": np.stack([np.arange(7, dtype=np.float32) + 100 * e + f for f in frame]),
    }


def write_v21(root, video=False):
    w = LeRobotWriter(root, fps=FPS, features=FEATURES, robot_type="test", video=video)
    for e, t in enumerate(LENGTHS):
        w.add_episode(episode(e, t), TASKS[e], extra={"success": True})
    return root


def write_v30(root, video=False):
    """A v3.0 tree as LeRobot 0.4 writes it: episodes concatenated in one file, parquet metadata."""
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    eps = [episode(e, t) for e, t in enumerate(LENGTHS)]
    cams = [k for k in FEATURES if "images" in k]
    cols = {}
    for key in ("observation.state", "action"):
        cols[key] = pa.array(
            list(np.concatenate([ep[key] for ep in eps])), pa.list_(pa.float32(), 7 if key == "action" else 8)
        )
    n = sum(LENGTHS)
    cols["timestamp"] = pa.array(np.concatenate([np.arange(t) / FPS for t in LENGTHS]).astype(np.float32))
    cols["frame_index"] = pa.array(np.concatenate([np.arange(t) for t in LENGTHS]))
    cols["episode_index"] = pa.array(np.concatenate([np.full(t, e) for e, t in enumerate(LENGTHS)]))
    cols["index"] = pa.array(np.arange(n))
    cols["task_index"] = pa.array(np.concatenate([np.full(t, e) for e, t in enumerate(LENGTHS)]))
    features = json.loads(json.dumps(FEATURES))
    ep_rows = [{"episode_index": e, "tasks": [TASKS[e]], "length": t, "data/chunk_index": 0, "data/file_index": 0,
                "dataset_from_index": sum(LENGTHS[:e]), "dataset_to_index": sum(LENGTHS[: e + 1])}
               for e, t in enumerate(LENGTHS)]  # fmt: skip
    for key in cams:
        if video:
            features[key]["dtype"] = "video"
            path = root / "videos" / key / "chunk-000" / "file-000.mp4"
            path.parent.mkdir(parents=True)
            encode_video(np.concatenate([ep[key] for ep in eps]), path, FPS, gop=4)  # reads seek within groups
            for e, row in enumerate(ep_rows):
                row.update({f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": 0,
                            f"videos/{key}/from_timestamp": sum(LENGTHS[:e]) / FPS,
                            f"videos/{key}/to_timestamp": sum(LENGTHS[: e + 1]) / FPS})  # fmt: skip
        else:
            from vla_adapter.data.writer import _png

            imgs = [{"bytes": _png(im), "path": None} for ep in eps for im in ep[key]]
            cols[key] = pa.array(imgs, pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
    pq.write_table(pa.table(cols), root / "data" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.Table.from_pylist(ep_rows), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.table({"task_index": [0, 1], "__index_level_0__": TASKS}).rename_columns(["task_index", "task"]),
                   root / "meta" / "tasks.parquet")  # fmt: skip
    info = {"codebase_version": "v3.0", "fps": FPS, "chunks_size": 1000, "total_episodes": len(LENGTHS),
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "features": {**features, "timestamp": {"dtype": "float32", "shape": [1]},
                         "frame_index": {"dtype": "int64", "shape": [1]},
                         "episode_index": {"dtype": "int64", "shape": [1]}, "index": {"dtype": "int64", "shape": [1]},
                         "task_index": {"dtype": "int64", "shape": [1]}}}  # fmt: skip
    (root / "meta" / "info.json").write_text(json.dumps(info))
    return root


def check_frames(ds: LeRobotDataset, lossy: bool):
    assert len(ds) == sum(LENGTHS) and ds.num_episodes == 2 and ds.fps == FPS
    for row in (0, 4, 5, 7):
        e, f = (0, row) if row < 5 else (1, row - 5)
        fr = ds[row]
        assert fr["episode_index"] == e and fr["frame_index"] == f and fr["task"] == TASKS[e]
        np.testing.assert_array_equal(fr["action"], np.arange(7) + 100 * e + f)
        np.testing.assert_array_equal(fr["observation.state"], np.full(8, 100 * e + f))
        img = fr["observation.images.image"]
        assert img.shape == (RES, RES, 3) and img.dtype == np.uint8
        tol = 6 if lossy else 0  # H.264 (yuv420p) is lossy; parquet PNG is exact
        assert abs(int(img[3 * RES // 4, RES // 2, 0]) - (40 * e + 20 * f)) <= tol
        assert img[1, 1, 1] > 200 and img[-2, 1, 1] < 50  # top half green: not flipped
        wrist = fr["observation.images.wrist_image"]
        assert wrist[1, 1, 1] < 50 and wrist[-2, 1, 1] > 200


@pytest.mark.parametrize("video", [False, True], ids=["parquet-images", "mp4"])
def test_v21_round_trip(tmp_path, video):
    ds = LeRobotDataset(write_v21(tmp_path / "ds", video=video))
    assert ds.version == "v2.1"
    check_frames(ds, lossy=video)
    info = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 2 and info["total_frames"] == 8 and info["total_tasks"] == 2
    assert ds.episodes[0]["success"] is True


@pytest.mark.parametrize("video", [False, True], ids=["parquet-images", "mp4"])
def test_v30_reader(tmp_path, video):
    ds = LeRobotDataset(write_v30(tmp_path / "ds", video=video))
    assert ds.version == "v3.0"
    check_frames(ds, lossy=video)


def test_openpi_libero_layout_is_renamed(tmp_path):
    """openpi's LIBERO layout (image, wrist_image, state, actions) maps to the policy's keys by default."""
    feats = {"image": IMG, "wrist_image": dict(IMG), "state": FEATURES["observation.state"],
             "actions": FEATURES["action"]}  # fmt: skip
    w = LeRobotWriter(tmp_path / "ds", fps=FPS, features=feats)
    ep = episode(0, 4)
    w.add_episode({"image": ep["observation.images.image"], "wrist_image": ep["observation.images.wrist_image"],
                   "state": ep["observation.state"], "actions": ep["action"]}, "t")  # fmt: skip
    ds = LeRobotDataset(tmp_path / "ds")
    assert set(ds[0]) >= {"observation.images.image", "observation.images.wrist_image", "observation.state", "action"}


def test_stats_streaming_matches_numpy(tmp_path):
    ds = LeRobotDataset(write_v21(tmp_path / "ds"))
    stats, binary = compute_stats(ds, batch_frames=3)  # several batches
    a = ds.action.astype(np.float64)
    np.testing.assert_allclose(stats["action"]["mean"], a.mean(0), rtol=1e-6)
    np.testing.assert_allclose(stats["action"]["std"], a.std(0), rtol=1e-6)
    np.testing.assert_allclose(stats["action"]["q01"], np.quantile(a, 0.01, axis=0), rtol=1e-6)
    np.testing.assert_allclose(stats["observation.state"]["max"], ds.state.max(0))
    assert binary == {"action": [], "observation.state": []}
    save_stats(stats, ds.root)
    assert load_stats(ds.root) == stats
    norm = Normalizer(load_stats(ds.root), {"action": "quantile", "observation.state": "mean_std"})
    assert norm.normalize("action", torch.tensor(a[:1], dtype=torch.float32)).shape == (1, 7)


def test_running_stats_reservoir_and_binary_dims():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(2.0, 3.0, (20_000, 1)), rng.choice([-1.0, 1.0], (20_000, 1))], axis=1)
    r = RunningStats(reservoir=5_000)
    for i in range(0, len(x), 777):
        r.update(x[i : i + 777])
    out = r.result()
    np.testing.assert_allclose(out["mean"], x.mean(0), atol=1e-9)
    np.testing.assert_allclose(out["std"], x.std(0), rtol=1e-9)
    assert abs(out["q99"][0] - np.quantile(x[:, 0], 0.99)) < 0.3  # a 5k sample of 20k frames
    assert r.binary_dims() == [1] and out["count"] == [20_000.0]


def test_chunks_pad_at_episode_end_and_feed_the_policy_keys(tmp_path):
    ds = LeRobotDataset(write_v21(tmp_path / "ds"))
    chunks = ChunkedDataset(ds, horizon=4)
    item = chunks[3]  # episode 0 (length 5), frame 3: actions of frames 3, 4, then padding
    np.testing.assert_array_equal(item["action_is_pad"].numpy(), [False, False, True, True])
    np.testing.assert_array_equal(item["action"][:, 0].numpy(), [3, 4, 4, 4])  # last action repeated
    item = chunks[5]  # episode 1 frame 0: never reaches into episode 0 or beyond its own end
    np.testing.assert_array_equal(item["action"][:, 0].numpy(), [100, 101, 102, 102])
    loader = torch.utils.data.DataLoader(chunks, batch_size=3, shuffle=True, collate_fn=collate)
    batch = next(iter(loader))
    assert set(batch) == {"observation.images.image", "observation.images.wrist_image", "observation.state", "task",
                          "action", "action_is_pad"}  # fmt: skip
    assert (
        batch["observation.images.image"].shape == (3, RES, RES, 3)
        and batch["observation.images.image"].dtype == torch.uint8
    )
    assert batch["observation.state"].shape == (3, 8) and batch["action"].shape == (3, 4, 7)
    assert batch["action_is_pad"].dtype == torch.bool and batch["action_is_pad"].shape == (3, 4)
    assert isinstance(batch["task"], list) and all(t in TASKS for t in batch["task"])


def test_chunked_batch_trains_a_policy(tmp_path):
    from vla_adapter import PolicyConfig, VLAPolicy

    ds = LeRobotDataset(write_v21(tmp_path / "ds"))
    stats, _ = compute_stats(ds)
    cfg = PolicyConfig(head="flow_inn", horizon=4, n_action_steps=2, image_size=32,
                       head_options={"velocity": {"width": 32, "num_blocks": 2, "num_context_layers": 1},
                                     "inn_hidden": 32})  # fmt: skip
    policy = VLAPolicy(cfg, stats=stats)
    batch = collate([ChunkedDataset(ds, horizon=4)[i] for i in (0, 3, 6)])
    loss = policy(batch)["loss"]
    assert torch.isfinite(loss)
    loss.backward()
