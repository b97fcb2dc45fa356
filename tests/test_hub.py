"""Hub checkpoints: a policy loads by hub id from huggingface_hub's cache (offline), and the upload payload.

Nothing here reaches the network: the cache is a folder laid out as huggingface_hub lays it out, and the two
HfApi calls of an upload (create_repo, upload_folder) are replaced by recorders (the hub cannot exist here)."""

import shutil
from pathlib import Path

import pytest
import torch

from tests.train_tiny import make_policy
from vla_adapter import VLAPolicy
from vla_adapter.backbones.vlm import HubUnreachable
from vla_adapter.hub import looks_like_hub_id, model_card, resolve_checkpoint, write_upload

pytestmark = pytest.mark.usefixtures("one_thread")
COMMIT = "0123456789abcdef0123456789abcdef01234567"


@pytest.fixture
def hub_cache(tmp_path, monkeypatch):
    import huggingface_hub.constants

    cache = tmp_path / "hub"
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(cache))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    return cache


def _chunk(policy):
    g = torch.Generator().manual_seed(1)
    obs = {"observation.images.image": torch.randint(0, 256, (1, 32, 32, 3), dtype=torch.uint8, generator=g),
           "observation.state": torch.randn(1, 8, generator=g), "task": ["pick up the soup"]}  # fmt: skip
    return policy.predict_action_chunk(obs, noise=torch.zeros(1, policy.config.horizon, 7))


def test_a_cached_hub_policy_loads_offline_and_acts_as_the_original(tmp_path, hub_cache):
    torch.manual_seed(0)
    policy = make_policy("flow_inn", image_keys=["observation.images.image"], state_dim=8, action_dim=7).eval()
    snapshot = hub_cache / "models--someone--tiny-policy" / "snapshots" / COMMIT
    write_upload(policy, snapshot, "someone/tiny-policy")
    (hub_cache / "models--someone--tiny-policy" / "refs").mkdir()
    (hub_cache / "models--someone--tiny-policy" / "refs" / "main").write_text(COMMIT)

    assert resolve_checkpoint("someone/tiny-policy") == snapshot
    loaded = VLAPolicy.from_pretrained("someone/tiny-policy").eval()
    assert torch.equal(_chunk(loaded), _chunk(policy))

    with pytest.raises(HubUnreachable, match="neither a folder here nor a cached hub policy"):
        VLAPolicy.from_pretrained("someone/other-policy")  # offline: one line, no retries
    with pytest.raises(FileNotFoundError, match="does not exist"):
        VLAPolicy.from_pretrained(str(tmp_path / "no" / "such" / "folder"))


def test_hub_ids_are_told_from_paths():
    assert looks_like_hub_id("lerobot/pi0") and looks_like_hub_id("user/my.policy-v2")
    for path in ("./ckpt", "../a/b", "/abs/path", "a/b/c", "outputs", "a/../b"):
        assert not looks_like_hub_id(path), path


def test_the_upload_is_the_checkpoint_and_a_model_card(tmp_path, monkeypatch):
    from huggingface_hub import HfApi

    policy = make_policy("groot", image_keys=["observation.images.image"], state_dim=8, action_dim=7)
    policy.training_data = {"dataset": "someone/libero_object_demos", "resolution": 64, "train_starts": {"0": [0, 1]}}
    calls = []

    def upload_folder(self, repo_id, folder_path, commit_message):
        calls.append(("upload", repo_id, sorted(p.name for p in Path(folder_path).iterdir())))
        shutil.copytree(folder_path, tmp_path / "uploaded")
        return type("Info", (), {"commit_url": f"https://huggingface.co/{repo_id}/commit/abc"})()

    monkeypatch.setattr(
        HfApi, "create_repo", lambda self, repo_id, private, exist_ok: calls.append(("create", repo_id))
    )
    monkeypatch.setattr(HfApi, "upload_folder", upload_folder)
    (tmp_path / "ev").mkdir()
    (tmp_path / "ev" / "summary.md").write_text(
        "| suite | head | steps | success |\n| libero_object | groot | 4 | 80% |\n"
    )
    url = policy.push_to_hub("someone/groot-libero", eval_dir=tmp_path / "ev")
    assert url == "https://huggingface.co/someone/groot-libero/commit/abc"
    assert calls[0] == ("create", "someone/groot-libero")
    assert calls[1] == ("upload", "someone/groot-libero", ["README.md", "config.json", "model.safetensors",
                                                          "normalization.json"])  # fmt: skip
    card = (tmp_path / "uploaded" / "README.md").read_text()
    assert "action head `groot` (4 inference step(s)" in card and "someone/libero_object_demos" in card
    assert "| libero_object | groot | 4 | 80% |" in card and 'VLAPolicy.from_pretrained("someone/groot-libero")' in card
    reloaded = VLAPolicy.from_pretrained(tmp_path / "uploaded")  # the payload is a checkpoint
    for (name, a), (_, b) in zip(policy.state_dict().items(), reloaded.state_dict().items(), strict=True):
        assert torch.equal(a, b), name

    with pytest.raises(FileNotFoundError, match="summary.md not found"):
        policy.push_to_hub("someone/x", eval_dir=tmp_path / "none")
    with pytest.raises(ValueError, match="user/name"):
        policy.push_to_hub("not a repo")
    assert "No evaluation results" in model_card(policy, "someone/x")
