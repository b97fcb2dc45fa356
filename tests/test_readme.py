"""The README's head snippet runs as written."""

import re
from pathlib import Path

import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def test_use_a_head_snippet_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    snippet = next(b for b in blocks if "make_head(" in b)
    scope: dict = {}
    exec(compile(snippet, "README.md", "exec"), scope)
    assert tuple(scope["chunk"].shape) == (2, 8, 7)
    assert scope["loss"].dim() == 0


def test_plug_a_head_into_your_vlm_snippet_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the snippet saves a checkpoint into the working folder
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # on a shared 2-core machine two threads run the tiny model 10-20x slower
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    snippet = next(b for b in blocks if "get_optim_params()" in b)
    scope: dict = {}
    try:
        exec(compile(snippet, "README.md", "exec"), scope)
    finally:
        torch.set_num_threads(threads)
    assert tuple(scope["chunk"].shape) == (2, 8, 7)
    assert scope["loss"].dim() == 0
    policy = scope["policy"]
    assert policy.config.finetune == "lora" and policy.backbone.depth == 3  # 4 layers, deepest tap -2
    saved = {p.name for p in (tmp_path / "ckpt-lora").iterdir()}
    assert saved == {"config.json", "model.safetensors", "normalization.json"}
