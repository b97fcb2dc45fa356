"""Forward+backward time and memory of the tiny Qwen3-VL policy per fine-tuning mode (printed, not asserted).

    .venv/bin/python eval/backbone_modes.py [--steps 5] [--layers 4] [--batch 4]

Each mode runs in a fresh child process so that its peak resident memory (``ru_maxrss``: weights, gradients,
AdamW state and activations) is its own. The activation memory of a step is the bytes of the tensors saved
for backward in the forward (``torch.autograd.graph.saved_tensors_hooks``, each storage once, weights left
out), in all and inside the backbone: what gradient checkpointing cuts (it recomputes them in backward).
Forward+backward times (the optimizer step excluded) are medians over ``--steps`` steps after one warm-up,
on one torch thread.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

MODES = [
    ("frozen", False),
    ("lora", False),
    ("lora", True),
    ("full", False),
    ("full", True),
]


def run_one(finetune: str, checkpointing: bool, steps: int, layers: int, batch: int) -> dict:
    import torch

    from vla_adapter import PolicyConfig, VLAPolicy

    torch.set_num_threads(1)
    torch.manual_seed(0)
    config = PolicyConfig(
        head="flow_inn",
        finetune=finetune,
        gradient_checkpointing=checkpointing,
        image_size=128,
        backbone_options={"num_hidden_layers": layers},
    )
    policy = VLAPolicy(config).train()
    optimizer = torch.optim.AdamW(policy.get_optim_params())
    g = torch.Generator().manual_seed(1)
    data = {
        "observation.images.image": torch.randint(0, 256, (batch, 128, 128, 3), dtype=torch.uint8, generator=g),
        "observation.images.wrist_image": torch.randint(0, 256, (batch, 128, 128, 3), dtype=torch.uint8, generator=g),
        "observation.state": torch.randn(batch, 8, generator=g),
        "task": ["pick up the black bowl between the plate and the ramekin and place it on the plate"] * batch,
        "action": torch.randn(batch, 8, 7, generator=g),
    }
    weights = {p.untyped_storage().data_ptr() for p in policy.parameters()}
    saved = {"total": 0, "backbone": 0, "seen": set()}

    def counter(*keys):
        def pack(t):  # each activation storage once; weights saved for backward are not activations
            ptr = t.untyped_storage().data_ptr()
            if ptr not in weights and ptr not in saved["seen"]:
                saved["seen"].add(ptr)
                for key in keys:
                    saved[key] += t.untyped_storage().nbytes()
            return t

        return torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t)

    # the innermost hooks win, so the backbone's count goes to both totals
    inner = {}
    policy.backbone.register_forward_pre_hook(
        lambda *_: inner.setdefault("c", counter("total", "backbone")).__enter__()
    )
    policy.backbone.register_forward_hook(lambda *_: inner.pop("c").__exit__(None, None, None))

    times = []
    for step in range(steps + 1):
        saved.update(total=0, backbone=0, seen=set())
        start = time.perf_counter()
        with counter("total"):
            loss = policy(data)["loss"]
        loss.backward()
        elapsed = time.perf_counter() - start
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        if step:  # the first step is a warm-up
            times.append(elapsed)
    trainable = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    return {
        "step_ms": 1e3 * statistics.median(times),
        "saved_mb": saved["total"] / 2**20,
        "backbone_saved_mb": saved["backbone"] / 2**20,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "trainable_m": trainable / 1e6,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5, help="timed steps per mode (after one warm-up)")
    parser.add_argument("--layers", type=int, default=4, help="decoder layers of the tiny Qwen3-VL")
    parser.add_argument("--batch", type=int, default=4, help="samples per step (two 128x128 cameras each)")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        finetune, checkpointing = args.child.split(":")
        result = run_one(finetune, checkpointing == "1", args.steps, args.layers, args.batch)
        print(json.dumps(result))
        return
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false"}
    print(f"tiny Qwen3-VL ({args.layers} layers, D=128) + flow_inn head, batch {args.batch}, 2 cameras 128x128, CPU")
    header = f"{'mode':<8} {'ckpt':<5} {'fwd+bwd ms':>11} {'saved MB':>9} {'backbone saved MB':>18} {'peak RSS MB':>12}"
    print(f"{header} {'trainable M':>12}")
    for finetune, checkpointing in MODES:
        child = f"{finetune}:{int(checkpointing)}"
        cmd = [sys.executable, __file__, "--child", child, "--steps", str(args.steps), "--layers", str(args.layers)]
        cmd += ["--batch", str(args.batch)]
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]
        r = json.loads(out)
        print(
            f"{finetune:<8} {'yes' if checkpointing else 'no':<5} {r['step_ms']:>11.1f} "
            f"{r['saved_mb']:>9.1f} {r['backbone_saved_mb']:>18.1f} {r['peak_rss_mb']:>12.0f} {r['trainable_m']:>12.2f}"
        )


if __name__ == "__main__":
    main()
