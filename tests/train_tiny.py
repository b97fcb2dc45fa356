"""A tiny training set-up shared by the trainer tests, also runnable as a script (for subprocess and
two-process runs):

    python tests/train_tiny.py OUTPUT_DIR [max_steps=6 batch_size=4 grad_accum=1 save_every=2 resume=true ...]
    ACCELERATE_USE_CPU=1 accelerate launch --multi_gpu --num_processes 2 tests/train_tiny.py OUTPUT_DIR ...

The data are real tensors made in code: 8 "tasks", each with its own image colour, state and action chunk.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HOME", str(Path(__file__).resolve().parents[1] / ".cache" / "huggingface"))
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import torch  # noqa: E402

H, A, S, N_TASKS = 4, 7, 8, 8


class SyntheticFrames(torch.utils.data.Dataset):
    def __init__(self, n: int = 32, poison: int | None = None):
        self.n, self.poison = n, poison
        g = torch.Generator().manual_seed(0)
        self.colour = torch.randint(0, 256, (N_TASKS, 3), generator=g, dtype=torch.uint8)
        self.state = torch.randn(N_TASKS, S, generator=g)
        self.action = torch.rand(N_TASKS, H, A, generator=g) * 2 - 1

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        k = i % N_TASKS
        image = self.colour[k].expand(32, 32, 3).contiguous()  # (32, 32, 3) uint8
        action = self.action[k].clone()
        if i == self.poison:
            action[0, 0] = 1e30  # finite input that makes the loss overflow
        return {
            "observation.images.image": image,
            "observation.images.wrist_image": image.flip(0),
            "observation.state": self.state[k],
            "task": f"task number {k}",
            "action": action,
            "action_is_pad": torch.zeros(H, dtype=torch.bool),
        }


def make_policy(head: str = "flow_inn", **policy_kw):
    from vla_adapter import PolicyConfig, VLAPolicy

    options = {
        "pi": {"width": 32, "num_layers": 3},
        "groot": {"width": 32, "num_blocks": 2, "num_context_layers": 1, "num_future_tokens": 2},
        "flow_inn": {"velocity": {"width": 32, "num_blocks": 2, "num_context_layers": 1}, "inn_hidden": 32},
    }[head]
    cfg = PolicyConfig(
        head=head,
        head_options=options,
        horizon=H,
        n_action_steps=H,
        image_size=32,
        head_lr=1e-3,
        backbone_lr=1e-4,
        **policy_kw,
    )
    return VLAPolicy(cfg)


def run(output_dir: str, overrides: dict, head: str = "flow_inn", poison: int | None = None, finetune: str = "full"):
    from vla_adapter.data.chunking import collate
    from vla_adapter.train import TrainConfig, train

    cfg = TrainConfig(
        output_dir=output_dir,
        **{"max_steps": 6, "batch_size": 4, "save_every": 2, "tracker": "none", "warmup_steps": 2, **overrides},
    )
    torch.manual_seed(cfg.seed)
    policy = make_policy(head, finetune=finetune)
    return train(policy, SyntheticFrames(poison=poison), cfg, collate)


def _parse(value: str):
    try:
        return json.loads(value)
    except json.JSONDecodeError:
        return value


if __name__ == "__main__":
    out, *pairs = sys.argv[1:]
    kw = {k: _parse(v) for k, v in (p.split("=", 1) for p in pairs)}
    run(out, kw, finetune=kw.pop("finetune", "full"), poison=kw.pop("poison", None))
