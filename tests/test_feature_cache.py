"""The frozen-backbone feature cache: the same loss as the backbone path, a key that catches every input
that changes the features, atomic writes, and a training run on it that resumes exactly."""

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

sys.path.insert(0, str(Path(__file__).parent))
import train_tiny  # noqa: E402
from train_tiny import A, H, S  # noqa: E402

from vla_adapter import VLAPolicy  # noqa: E402
from vla_adapter.data import ChunkedDataset, LeRobotDataset, LeRobotWriter, collate  # noqa: E402
from vla_adapter.data.feature_cache import (  # noqa: E402
    FEATURES_HIDDEN,
    FEATURES_MASK,
    CachedCollate,
    CachedFeatures,
    build_feature_cache,
)
from vla_adapter.train import sample_randomness  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_thread")
ROOT = Path(__file__).resolve().parents[1]
CAMERAS = ("observation.images.image", "observation.images.wrist_image")
# instructions of different token lengths, so prompts are padded differently in every batch
TASKS = ["open it", "put the bowl on the plate", "pick up the alphabet soup and place it in the basket"]


class Frames(torch.utils.data.Dataset):
    """Random pixels per frame and camera, instructions of three lengths, state, actions (last step padded)."""

    def __init__(self, n: int = 10, tasks: list[str] = TASKS, seed: int = 0, fail_at: int | None = None, delay=0.0):
        g = torch.Generator().manual_seed(seed)
        self.images = torch.randint(0, 256, (n, 2, 32, 32, 3), dtype=torch.uint8, generator=g)
        self.state, self.action = torch.randn(n, S, generator=g), torch.rand(n, H, A, generator=g) * 2 - 1
        self.tasks, self.fail_at, self.delay = list(tasks), fail_at, delay

    def __len__(self):
        return len(self.images)

    def __getitem__(self, i):
        if i == self.fail_at:
            raise RuntimeError(f"frame {i} cannot be read")
        time.sleep(self.delay)
        return {
            **{cam: self.images[i, c] for c, cam in enumerate(CAMERAS)},
            "observation.state": self.state[i],
            "task": self.tasks[i % len(self.tasks)],
            "action": self.action[i],
            "action_is_pad": torch.arange(H) >= H - (i % 2),  # odd frames: the last step is padding
        }


@pytest.fixture(scope="module")
def base_config():
    return train_tiny.make_policy(finetune="frozen").config


def frozen(base_config, **changes) -> VLAPolicy:
    return VLAPolicy(dataclasses.replace(base_config, **changes))


def build(policy, dataset, root, **kw):
    return build_feature_cache(policy, dataset, collate, root, batch_size=4, progress=False, **kw)


def cached_batch(dataset, cache, rows):
    items = CachedFeatures(dataset, cache, image_keys=list(CAMERAS))
    return CachedCollate(collate)([items[i] for i in rows])


def test_cached_loss_equals_the_backbone_loss(base_config, tmp_path):
    policy = frozen(base_config).train()
    data = Frames()
    rows = [1, 6, 3, 8]  # not one of the cache's compute batches, three prompt lengths
    batch = collate([data[i] for i in rows])
    noise, t = sample_randomness(policy.head, range(len(rows)), seed=0, device="cpu")
    reference = policy(batch, noise=noise, time=t)["loss"]
    encoded = policy.encode(batch)  # (B, K, L, D): the backbone's own features of these frames

    c32 = build(policy, data, tmp_path, dtype="float32")
    c16 = build(policy, data, tmp_path, dtype="float16")
    assert c32.computed and c16.computed and c32.path != c16.path
    # IMPORTANT: fp16 storage is rounding and nothing else: bit for bit the fp32 features cast to half
    assert np.array_equal(c16.hidden, c32.hidden.astype(np.float16))

    hook = policy.backbone.model.register_forward_pre_hook(lambda *_: pytest.fail("the backbone ran on a cached batch"))
    losses = {}
    for name, cache in (("float32", c32), ("float16", c16)):
        cb = cached_batch(data, cache, rows)
        assert not set(CAMERAS) & set(cb) and cb[FEATURES_HIDDEN].dtype == getattr(torch, name)
        assert cb[FEATURES_HIDDEN].shape == encoded.hidden.shape  # cut to the batch's longest prompt
        assert torch.equal(cb[FEATURES_MASK], encoded.mask)
        losses[name] = policy(cb, noise=noise, time=t)["loss"]
    # the backbone's own features rounded to fp16, through the same cached path: the fp16 loss, exactly
    rounded = {**cached_batch(data, c16, rows), FEATURES_HIDDEN: encoded.hidden.half()}
    rounded_loss = policy(rounded, noise=noise, time=t)["loss"]
    hook.remove()
    # fp32: the same computation in other batch compositions; only float summation order differs
    assert abs(losses["float32"].item() - reference.item()) <= 1e-5 * abs(reference.item())
    # fp16: 11 significant bits, a relative rounding of <= 2^-11 = 4.9e-4 per feature; the head normalizes
    # each tap, so the loss moves by at most about that much (here ~3e-7); 1e-3 = 2x that bound. And the
    # rounding alone explains the difference:
    assert abs(losses["float16"].item() - reference.item()) <= 1e-3 * abs(reference.item())
    assert abs(losses["float16"].item() - rounded_loss.item()) <= 1e-5 * abs(reference.item())

    full = train_tiny.make_policy(finetune="full")
    with pytest.raises(ValueError, match="only valid for finetune='frozen' .*'full'"):
        full(cached_batch(data, c32, rows))
    with pytest.raises(ValueError, match="needs PolicyConfig.finetune='frozen'"):
        build(full, data, tmp_path)


def test_a_change_of_any_input_recomputes_and_no_change_reuses(base_config, tmp_path):
    data = Frames(n=6)
    first = build(frozen(base_config), data, tmp_path, dtype="float32")
    again = build(frozen(base_config), Frames(n=6), tmp_path, dtype="float32")  # new objects, the same inputs
    assert first.computed and not again.computed and again.path == first.path

    nudged = frozen(base_config)
    weight = next(p for n, p in nudged.backbone.named_parameters() if "layers.0." in n and "q_proj" in n)
    with torch.no_grad():
        weight.view(-1)[0] += 1e-3  # one weight of the first decoder layer
    templated = frozen(base_config)
    templated.backbone.processor.chat_template = "<|im_start|>system\nYou are a robot.<|im_end|>\n" + (
        templated.backbone.processor.chat_template
    )
    variants = {
        "weights": (nudged, data),
        "layers": (frozen(base_config, layers=[-2, -1]), data),
        "image size": (frozen(base_config, image_size=64), data),
        "prompt template": (templated, data),
        "instruction": (frozen(base_config), Frames(n=6, tasks=[*TASKS[:2], "pick up the soup"])),
        "pixels": (frozen(base_config), Frames(n=6, seed=1)),
        "frames": (frozen(base_config), Frames(n=5)),
    }
    paths = {first.path}
    for what, (policy, frames) in variants.items():
        cache = build(policy, frames, tmp_path, dtype="float32")
        assert cache.computed and cache.path not in paths, f"a change of {what} reused a cache"
        paths.add(cache.path)
        rows = [0, 2]  # what is stored is what this backbone computes now (never a stale feature)
        stored = cached_batch(frames, cache, rows)
        fresh = policy.encode(collate([frames[i] for i in rows]))
        assert torch.equal(stored[FEATURES_MASK], fresh.mask), what
        assert torch.allclose(stored[FEATURES_HIDDEN], fresh.hidden, rtol=1e-4, atol=1e-5), what
        assert not build(policy, frames, tmp_path, dtype="float32").computed  # and now it is reused


def write_lerobot(root: Path, seed: int, tasks=("pick up the milk", "open the top drawer of the cabinet")):
    cam = {"dtype": "image", "shape": [32, 32, 3], "names": ["height", "width", "channel"]}
    features = {CAMERAS[0]: cam, CAMERAS[1]: dict(cam), "observation.state": {"dtype": "float32", "shape": [S]},
                "action": {"dtype": "float32", "shape": [A]}}  # fmt: skip
    writer = LeRobotWriter(root, fps=10, features=features, robot_type="test")
    rng = np.random.default_rng(seed)
    for e, (length, task) in enumerate(zip((5, 4), tasks, strict=True)):
        frames = {c: rng.integers(0, 256, (length, 32, 32, 3), dtype=np.uint8) for c in CAMERAS}
        frames["observation.state"] = np.full((length, S), e, np.float32)
        frames["action"] = rng.uniform(-1, 1, (length, A)).astype(np.float32)
        writer.add_episode(frames, task)
    return root


def test_a_lerobot_folder_is_keyed_by_its_files_and_read_without_images(base_config, tmp_path):
    policy = frozen(base_config)
    chunked = lambda root: ChunkedDataset(LeRobotDataset(root), horizon=H, image_keys=list(CAMERAS))  # noqa: E731
    data = chunked(write_lerobot(tmp_path / "data", seed=0))
    first = build(policy, data, tmp_path / "cache")
    assert first.computed and not build(policy, chunked(tmp_path / "data"), tmp_path / "cache").computed

    items, expected = CachedFeatures(data, first), data[7]
    data.ds.image = lambda *_: pytest.fail("a cached item decoded an image")
    item = items[7]
    assert set(item) == set(expected) - set(CAMERAS) | {FEATURES_HIDDEN, FEATURES_MASK}
    assert item["task"] == expected["task"] == "open the top drawer of the cabinet"
    assert all(torch.equal(item[k], expected[k]) for k in ("observation.state", "action", "action_is_pad"))

    shutil.rmtree(tmp_path / "data")  # the same path, other pixels
    regenerated = build(policy, chunked(write_lerobot(tmp_path / "data", seed=1)), tmp_path / "cache")
    shutil.rmtree(tmp_path / "data")  # the same pixels, another instruction
    renamed = build(policy, chunked(write_lerobot(tmp_path / "data", 1, ("pick up the milk", "open it"))),
                    tmp_path / "cache")  # fmt: skip
    assert regenerated.computed and renamed.computed
    assert len({first.path, regenerated.path, renamed.path}) == 3


def test_a_failed_build_leaves_nothing_and_a_damaged_cache_is_recomputed(base_config, tmp_path):
    policy = frozen(base_config)
    with pytest.raises(RuntimeError, match="frame 6 cannot be read"):
        build(policy, Frames(n=8, fail_at=6), tmp_path)  # fails after a batch was written
    assert list(tmp_path.iterdir()) == []

    path = build(policy, Frames(n=8), tmp_path).path
    np.save(path / "mask.npy", np.load(path / "mask.npy")[:-1])  # a damaged cache under the right name
    repaired = build(policy, Frames(n=8), tmp_path)
    assert repaired.computed and repaired.path == path and len(repaired.mask) == 8


@pytest.mark.slow
def test_a_build_killed_mid_way_leaves_no_cache(base_config, tmp_path):
    """SIGKILL: the temporary folder stays, no cache appears; the next build removes it and computes."""
    script = (
        "import sys; sys.path.insert(0, 'tests'); import test_feature_cache as t, train_tiny as tt;"
        f"t.build(tt.make_policy(finetune='frozen'), t.Frames(n=40, delay=0.2), {str(tmp_path / 'killed')!r})"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, env=env, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while not list((tmp_path / "killed").glob(".tmp-*/hidden.npy")):
        assert proc.poll() is None and time.time() < deadline, "the build ended before it wrote anything"
        time.sleep(0.1)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert [p.name.startswith(".tmp-") for p in (tmp_path / "killed").iterdir()] == [True]
    cache = build(frozen(base_config), Frames(n=40), tmp_path / "killed")
    assert cache.computed and [p.name for p in (tmp_path / "killed").iterdir()] == [cache.path.name]


def test_training_on_the_cache_resumes_exactly_and_saves_the_usual_checkpoint(tmp_path):
    common = {"max_steps": 4, "save_every": 2, "keep_last": 3, "feature_cache_dtype": "float32"}
    cached = train_tiny.run(str(tmp_path / "cached"), common, finetune="frozen")
    (manifest,) = (tmp_path / "cached" / "feature_cache").glob("*/manifest.json")
    assert json.loads(manifest.read_text())["shape"][0] == len(train_tiny.SyntheticFrames())

    # resume from step 2 in a folder without the cache: it is recomputed, and training ends bit for bit the same
    (tmp_path / "resumed" / "checkpoints").mkdir(parents=True)
    shutil.copytree(cached.parent / "step-000002", tmp_path / "resumed" / "checkpoints" / "step-000002")
    resumed = train_tiny.run(str(tmp_path / "resumed"), {**common, "resume": True}, finetune="frozen")
    ref, got = (
        load_file(str(cached / "policy" / "model.safetensors")),
        load_file(str(resumed / "policy" / "model.safetensors")),
    )
    assert ref.keys() == got.keys() and all(torch.equal(ref[k], got[k]) for k in ref)

    plain = train_tiny.run(str(tmp_path / "plain"), {**common, "feature_cache": False}, finetune="frozen")
    assert not (tmp_path / "plain" / "feature_cache").exists()
    head = load_file(str(plain / "policy" / "model.safetensors"))
    worst = max((ref[k] - head[k]).abs().max().item() for k in ref if k.startswith("head."))
    assert worst < 3e-4, f"training on cached features differs from the backbone path by {worst}"

    assert sorted(p.name for p in (cached / "policy").iterdir()) == ["config.json", "model.safetensors",
                                                                     "normalization.json"]  # fmt: skip
    assert "feature_cache" not in (cached / "policy" / "config.json").read_text()
    policy = VLAPolicy.from_pretrained(cached / "policy")  # inference runs the backbone on images, as before
    obs = {k: v for k, v in collate([train_tiny.SyntheticFrames()[0]]).items() if k != "action"}
    assert policy.predict_action_chunk(obs).shape == (1, H, A)

    train_tiny.run(str(tmp_path / "full"), {"max_steps": 1}, finetune="full")  # full fine-tuning: no cache
    assert not (tmp_path / "full" / "feature_cache").exists()
