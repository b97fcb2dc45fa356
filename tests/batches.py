"""The policy batch the unit tests share: two samples, two cameras of different kinds and sizes, state, task."""

import torch

B, H, A, S = 2, 4, 7, 8
TASKS = ["put the bowl on the plate", "pick up the alphabet soup and place it in the basket"]
# Every registered head at a size the policy tests train in a few steps.
SMALL = {
    "pi": {"width": 32, "num_layers": 3},
    "groot": {"width": 32, "num_blocks": 2, "num_context_layers": 1, "num_future_tokens": 2},
    "flow_inn": {"velocity": {"width": 32, "num_blocks": 2, "num_context_layers": 1}, "inn_hidden": 32},
    "l1": {"network_options": {"width": 32, "num_blocks": 2, "num_context_layers": 1, "num_future_tokens": 2}},
    "maniflow": {"velocity": {"width": 32, "num_blocks": 2, "num_context_layers": 1}},
    "meanflow": {"velocity": {"width": 32, "num_blocks": 2, "num_context_layers": 1}},
    "diffusion": {"network_options": {"width": 32, "num_blocks": 2, "num_context_layers": 1}},
}


def make_batch(b: int = B, with_action: bool = True, pad_last: bool = False) -> dict:
    """``pad_last``: the second sample's last action step is padding (``action_is_pad``)."""
    g = torch.Generator().manual_seed(1)
    batch = {
        "observation.images.image": torch.randint(0, 256, (b, 64, 64, 3), dtype=torch.uint8, generator=g),
        "observation.images.wrist_image": torch.rand(b, 3, 48, 64, generator=g),  # float CHW, another size
        "observation.state": torch.randn(b, S, generator=g),
        "task": TASKS[:b],
    }
    if with_action:
        batch["action"] = torch.randn(b, H, A, generator=g)
        if pad_last:
            batch["action_is_pad"] = torch.tensor([[False] * H, [False] * (H - 1) + [True]])[:b]
    return batch
