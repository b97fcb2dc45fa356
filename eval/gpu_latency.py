"""Per-chunk latency of the three heads behind a random-init backbone of the published Qwen3-VL-4B shape,
bf16, two 224² cameras and a ~25-token instruction, on CUDA (finishes within a few minutes on one GPU).

    python eval/gpu_latency.py                  # on a CUDA machine; prints the table and the ratios
    python eval/gpu_latency.py --out eval/results/gpu_latency.json
    python eval/gpu_latency.py --tiny --device cpu --repeats 2   # the same code path on the tiny model (CPU check)

Weights are random (nothing is downloaded): latency depends on the shape, not on the values. The shape is
Qwen3-VL-4B-Instruct's public config (see QWEN3_VL_4B).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

# Qwen/Qwen3-VL-4B-Instruct's config.json, in the tiny builder's override names (about 4.4 B parameters).
QWEN3_VL_4B = {
    "hidden_size": 2560, "intermediate_size": 9728, "num_hidden_layers": 36, "num_attention_heads": 32,
    "num_key_value_heads": 8, "head_dim": 128, "rope_theta": 5e6, "mrope_section": [24, 20, 20],
    "vision_depth": 24, "vision_hidden_size": 1024, "vision_intermediate_size": 4096, "vision_num_heads": 16,
    "vision_patch_size": 16, "vision_spatial_merge_size": 2, "vision_temporal_patch_size": 2,
    "vision_num_position_embeddings": 2304, "vision_deepstack_visual_indexes": [5, 11, 17],
}  # fmt: skip


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda")
    p.add_argument("--steps", default="1,2,4,10")
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--tiny", action="store_true", help="the tiny Qwen3-VL instead of the 4B shape (code check)")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print("error: no CUDA device here; use --tiny --device cpu to check the code path", file=sys.stderr)
        return 2
    from transformers import Qwen3VLForConditionalGeneration

    from vla_adapter.backbones.tiny import tiny_qwen3_vl_config, tiny_qwen3_vl_processor
    from vla_adapter.backbones.vlm import VLMBackbone
    from vla_adapter.bench import format_table, run_bench

    dtype = torch.bfloat16 if args.device.startswith("cuda") else torch.float32
    t0 = time.perf_counter()
    config = tiny_qwen3_vl_config(**({} if args.tiny else QWEN3_VL_4B))
    config.tie_word_embeddings = True  # 4B ties its embeddings too
    with torch.device(args.device):
        torch.manual_seed(0)
        model = Qwen3VLForConditionalGeneration._from_config(config, dtype=dtype).eval()
    backbone = VLMBackbone(model, tiny_qwen3_vl_processor(image_size=224), layers=(-3, -2, -1))
    params = sum(p.numel() for p in model.parameters()) / 1e9
    print(f"backbone: {params:.2f} B parameters, {dtype}, built in {time.perf_counter() - t0:.0f} s")
    steps = [int(s) for s in args.steps.split(",")]
    result = run_bench(
        steps=steps, repeats=args.repeats, warmup=args.warmup, image_size=224, device=args.device,
        backbone=backbone, head_dtype=dtype,
    )  # fmt: skip
    result["backbone_params_b"] = params
    print(format_table(result))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
