"""Policies on the Hugging Face hub: ``VLAPolicy.from_pretrained("user/repo")`` and ``policy.push_to_hub(...)``.

A hub id is looked up in huggingface_hub's cache first (``HF_HOME`` / ``HF_HUB_CACHE``; the Makefile points them
into the project), so a policy downloaded once loads offline; the hub is asked only when it is not cached and
``HF_HUB_OFFLINE`` is not set. An upload is the checkpoint's own files (config, safetensors, normalization)
plus a generated model card (``README.md``): head, steps, backbone, training data, and evaluation results
when given.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from pathlib import Path

POLICY_FILES = ("config.json", "model.safetensors", "normalization.json")
CARD_FILE = "README.md"
HUB_ID = re.compile(r"[A-Za-z0-9][\w.-]*/[\w.-]+")


def looks_like_hub_id(name: str) -> bool:
    return bool(HUB_ID.fullmatch(name)) and not name.startswith(".") and ".." not in name


def _offline() -> bool:
    return os.environ.get("HF_HUB_OFFLINE", "0") not in ("", "0", "false", "False")


def resolve_checkpoint(name_or_path: str | Path, revision: str | None = None) -> Path:
    """A local checkpoint folder as given, or the cached (else downloaded) snapshot of hub id ``user/repo``."""
    path = Path(name_or_path)
    if path.is_dir():
        return path
    name = str(name_or_path)
    if not looks_like_hub_id(name):
        raise FileNotFoundError(f"checkpoint directory {name!r} does not exist")
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import LocalEntryNotFoundError

    from vla_adapter.backbones.vlm import HubUnreachable

    get = dict(repo_id=name, revision=revision, allow_patterns=[*POLICY_FILES, CARD_FILE])
    try:
        return Path(snapshot_download(**get, local_files_only=True))
    except LocalEntryNotFoundError:
        if _offline():
            raise HubUnreachable(
                f"{name!r} is neither a folder here nor a cached hub policy (HF_HUB_OFFLINE is set); download it "
                f"where the hub is reachable (huggingface-cli download {name} --local-dir DIR) and pass DIR"
            ) from None
    try:
        return Path(snapshot_download(**get))
    except Exception as e:  # noqa: BLE001 - no network, no such repo, no access: one line either way
        raise HubUnreachable(
            f"{name!r} is not a folder here, and the hub policy could not be downloaded ({type(e).__name__}: "
            f"{str(e).strip().splitlines()[0] if str(e).strip() else ''})"
        ) from None


def model_card(policy, repo_id: str, eval_summary: str | None = None) -> str:
    """The README.md of an uploaded policy: what it is, how to load it, what it trained on, how it scored."""
    from vla_adapter import __version__

    cfg = policy.config
    data = dict(getattr(policy, "training_data", {}) or {})
    lines = [
        "---",
        "library_name: vla_adapter",
        "pipeline_tag: robotics",
        "tags: [robotics, vision-language-action, " + cfg.head + "]",
        "---",
        "",
        f"# {repo_id}",
        "",
        f"A vision-language-action policy trained with vla_adapter {__version__}: backbone `{cfg.backbone}` "
        f"(taps {list(cfg.layers)}, {cfg.finetune}), action head `{cfg.head}` "
        f"({policy.head.config.num_steps} inference step(s) by default), chunks of {cfg.horizon} actions "
        f"(dim {cfg.action_dim}), {cfg.n_action_steps} executed per prediction, state dim {cfg.state_dim}, "
        f"cameras {list(cfg.image_keys)}.",
        "",
        "```python",
        "from vla_adapter import VLAPolicy",
        "",
        f'policy = VLAPolicy.from_pretrained("{repo_id}")',
        "chunk = policy.predict_action_chunk(obs)  # (B, H, A) in robot units",
        "```",
        "",
        f"Serve it to openpi's client: `vla-adapter serve --checkpoint {repo_id}`.",
        "",
        "## Training data",
        "",
    ]
    if data:
        lines += [f"- {k}: `{json.dumps(v)}`" for k, v in data.items() if k != "train_starts"]
        if "train_starts" in data:
            n = sum(len(v) for v in data["train_starts"].values())
            lines.append(f"- starts used by its demonstrations: {n} over {len(data['train_starts'])} task(s)")
    else:
        lines.append("Not recorded in the checkpoint.")
    lines += ["", "## Evaluation", ""]
    lines.append(eval_summary.strip() if eval_summary else "No evaluation results were given with this upload.")
    return "\n".join(lines) + "\n"


def write_upload(policy, folder: str | Path, repo_id: str, eval_summary: str | None = None) -> list[str]:
    """What ``push_to_hub`` uploads, written to ``folder``: the checkpoint's files and the model card."""
    folder = Path(folder)
    policy.save_pretrained(folder)
    (folder / CARD_FILE).write_text(model_card(policy, repo_id, eval_summary))
    return sorted(p.name for p in folder.iterdir() if p.is_file())


def push_to_hub(
    policy,
    repo_id: str,
    *,
    private: bool | None = None,
    token: str | None = None,
    eval_dir: str | Path | None = None,
    commit_message: str = "Upload vla_adapter policy",
) -> str:
    """Creates ``repo_id`` if needed and uploads the policy; returns the commit URL. ``eval_dir``: a
    ``vla-adapter eval --out`` folder whose ``summary.md`` goes into the card."""
    from huggingface_hub import HfApi

    if not looks_like_hub_id(repo_id):
        raise ValueError(f"repo_id must look like 'user/name', got {repo_id!r}")
    summary = None
    if eval_dir is not None:
        path = Path(eval_dir) / "summary.md"
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found: run vla-adapter eval --out {eval_dir} first, or leave it out")
        summary = path.read_text()
    api = HfApi(token=token)
    with tempfile.TemporaryDirectory() as tmp:
        write_upload(policy, tmp, repo_id, summary)
        api.create_repo(repo_id, private=private, exist_ok=True)
        info = api.upload_folder(repo_id=repo_id, folder_path=tmp, commit_message=commit_message)
    return str(getattr(info, "commit_url", info))
