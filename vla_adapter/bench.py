"""Per-chunk latency of each head at each step count, behind the same backbone, in one run.

    make bench                      # = vla-adapter bench: the tiny Qwen3-VL on this machine's CPU
    vla-adapter bench --steps 1,2,4,10 --repeats 30 --out bench.json

A chunk costs one backbone forward (the features are computed once, whatever the step count) plus the
head's sampling at N steps. Both are timed in the same run, on the same observation, so the ratios
(e.g. flow_inn@1 against pi@10 and groot@4) compare like with like. Times are medians (and p95) over
``repeats`` after ``warmup`` calls; on a shared machine, trust the ratios more than the absolute numbers.
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

import torch

INSTRUCTION = "pick up the alphabet soup and place it in the basket, then move the arm back to where it started"


def _timed(fn, repeats: int, warmup: int, sync) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        sync()
        t0 = time.perf_counter()
        fn()
        sync()
        out.append((time.perf_counter() - t0) * 1e3)  # ms
    return out


def _p95(xs: list[float]) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, round(0.95 * (len(xs) - 1)))]


@torch.no_grad()
def run_bench(
    heads=None,
    steps=(1, 2, 4, 10),
    repeats: int = 20,
    warmup: int = 3,
    batch: int = 1,
    image_size: int = 128,
    device: str = "cpu",
    backbone=None,
    head_options: dict | None = None,
    head_dtype: torch.dtype = torch.float32,
) -> dict:
    """Returns {"backbone_ms": {...}, "rows": [{head, num_steps, head_ms, chunk_ms, p95 ..., head_share}], ...}.
    ``heads``: None = every registered head; one whose steps do not matter (l1) is timed at one step only."""
    from vla_adapter.backbones import build_tiny_qwen3_vl
    from vla_adapter.backbones.vlm import VLMBackbone
    from vla_adapter.heads import HEADS, make_head

    if backbone is None:
        model, processor = build_tiny_qwen3_vl(seed=0, image_size=image_size)
        backbone = VLMBackbone(model, processor, layers=(-3, -2, -1))
    backbone = backbone.to(device).eval()
    sync = torch.cuda.synchronize if str(device).startswith("cuda") else (lambda: None)
    g = torch.Generator().manual_seed(0)
    images = [
        [torch.randint(0, 256, (image_size, image_size, 3), dtype=torch.uint8, generator=g) for _ in range(2)]
        for _ in range(batch)
    ]  # two cameras per sample
    inputs = backbone.prepare(images, [INSTRUCTION] * batch)
    features = backbone(inputs)
    features = type(features)(features.hidden.to(head_dtype), features.mask)  # as the policy feeds its head
    state = torch.randn(batch, 8, generator=g).to(device)
    backbone_ms = _timed(lambda: backbone(inputs), repeats, warmup, sync)
    bb = statistics.median(backbone_ms)
    rows = []
    for name in sorted(HEADS) if heads is None else heads:
        head = make_head(
            name, action_dim=7, horizon=8, feature_dim=backbone.hidden_size, state_dim=8,
            num_taps=len(backbone.layers), **(head_options or {}).get(name, {}),
        ).to(device=device, dtype=head_dtype).eval()  # fmt: skip
        params = sum(p.numel() for p in head.parameters())
        for n in steps if head.steps_matter else [head.config.num_steps]:
            ms = _timed(lambda head=head, n=n: head.sample_actions(features, state, num_steps=n), repeats, warmup, sync)
            med = statistics.median(ms)
            rows.append({
                "head": name, "num_steps": n, "default_steps": head.config.num_steps, "head_params": params,
                "head_ms": med, "head_p95_ms": _p95(ms), "chunk_ms": bb + med, "head_share": med / (bb + med),
            })  # fmt: skip
    parts = _flow_inn_parts(heads, features, state, repeats, warmup, sync, device, head_dtype, backbone, head_options)
    return {
        "device": torch.cuda.get_device_name() if str(device).startswith("cuda") else "cpu",
        "threads": torch.get_num_threads(),
        "batch": batch,
        "tokens": int(features.hidden.shape[2]),
        "backbone_ms": {"median": bb, "p95": _p95(backbone_ms)},
        "rows": rows,
        "ratios": ratios(rows),
        "flow_inn_parts": parts,
    }


def _flow_inn_parts(heads, features, state, repeats, warmup, sync, device, dtype, backbone, head_options):
    """flow_inn@1's head time taken apart, timed here: its velocity network's context (once per chunk), one
    velocity step, and the INN adapter with its sphere projection. None when flow_inn is not benchmarked."""
    from vla_adapter.heads import make_head

    if heads is not None and "flow_inn" not in heads:
        return None
    head = make_head(
        "flow_inn", action_dim=7, horizon=8, feature_dim=backbone.hidden_size, state_dim=8,
        num_taps=len(backbone.layers), **(head_options or {}).get("flow_inn", {}),
    ).to(device=device, dtype=dtype).eval()  # fmt: skip
    ctx = head.encode(features, state)
    x = torch.randn(features.hidden.shape[0], 8, 7, generator=torch.Generator().manual_seed(1)).to(features.hidden)
    t = torch.zeros(x.shape[0], device=x.device, dtype=x.dtype)

    def median(fn):
        return statistics.median(_timed(fn, repeats, warmup, sync))

    return {
        "encode_ms": median(lambda: head.encode(features, state)),
        "step_ms": median(lambda: head.velocity(x, t, ctx)),
        "adapter_ms": median(lambda: head.finish(x, ctx)),
    }


def ratios(rows: list[dict]) -> dict:
    """Chunk latency of flow_inn@1 against every other head at its default step count (lower is faster)."""
    at = {(r["head"], r["num_steps"]): r["chunk_ms"] for r in rows}
    defaults = {r["head"]: r["default_steps"] for r in rows if r["head"] != "flow_inn"}
    out = {}
    if ("flow_inn", 1) in at:
        for other, n in defaults.items():
            if (other, n) in at:
                out[f"flow_inn@1 / {other}@{n}"] = at[("flow_inn", 1)] / at[(other, n)]
    return out


def format_table(result: dict) -> str:
    lines = [
        f"device {result['device']} ({result['threads']} threads), batch {result['batch']}, "
        f"{result['tokens']} backbone tokens; backbone {result['backbone_ms']['median']:.1f} ms "
        f"(p95 {result['backbone_ms']['p95']:.1f}) once per chunk",
        "| head | steps | head ms (p95) | head / pi@10 | chunk ms | head share |",
        "|---|---|---|---|---|---|",
    ]
    pi10 = next((r["head_ms"] for r in result["rows"] if (r["head"], r["num_steps"]) == ("pi", 10)), None)
    for r in result["rows"]:
        mark = " (default)" if r["num_steps"] == r["default_steps"] else ""
        vs_pi = f"{r['head_ms'] / pi10:.2f}x" if pi10 else "-"
        lines.append(
            f"| {r['head']} | {r['num_steps']}{mark} | {r['head_ms']:.1f} ({r['head_p95_ms']:.1f}) | {vs_pi} | "
            f"{r['chunk_ms']:.1f} | {100 * r['head_share']:.0f}% |"
        )
    for k, v in result["ratios"].items():
        lines.append(f"{k}: {v:.2f}x the chunk latency")
    parts = result.get("flow_inn_parts")
    one = next((r["head_ms"] for r in result["rows"] if (r["head"], r["num_steps"]) == ("flow_inn", 1)), None)
    if parts and one is not None:
        total = parts["encode_ms"] + parts["step_ms"] + parts["adapter_ms"]
        lines.append(
            f"flow_inn@1 head {one:.1f} ms against its parts timed alone: velocity network context "
            f"{parts['encode_ms']:.1f} + one step {parts['step_ms']:.1f} + INN adapter {parts['adapter_ms']:.1f} "
            f"= {total:.1f} ms"
        )
    return "\n".join(lines)


def check_device(device: str) -> None:
    """One line for a device this machine does not have (before any model is built)."""
    import torch

    try:
        dev = torch.device(device)
    except RuntimeError:
        raise ValueError(f"unknown device {device!r}; use cpu or cuda[:N]") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} asked for, but this machine has no CUDA GPU (torch sees none)")


def main(args) -> int:
    """``vla-adapter bench``: bad arguments are one line on stderr (exit 2) before anything is built."""
    import sys

    try:
        try:
            steps = [int(s) for s in args.steps.split(",") if s.strip()]
        except ValueError:
            steps = []
        if not steps or min(steps) < 1:
            raise ValueError(f"--steps must be comma-separated positive integers, got {args.steps!r}")
        for name in ("repeats", "batch"):
            if getattr(args, name) < 1:
                raise ValueError(f"--{name} must be >= 1, got {getattr(args, name)}")
        if args.warmup < 0:
            raise ValueError(f"--warmup must be >= 0, got {args.warmup}")
        check_device(args.device)
        if args.out and Path(args.out).is_dir():
            raise ValueError(f"--out {args.out} is a folder; give a file name, e.g. {Path(args.out) / 'bench.json'}")
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    result = run_bench(steps=steps, repeats=args.repeats, warmup=args.warmup, batch=args.batch, device=args.device)
    print(format_table(result))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=2))
        print(f"wrote {args.out}")
    return 0
