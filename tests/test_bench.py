"""The latency benchmark: every head at every requested step count, behind one backbone run per chunk."""

import pytest
from batches import SMALL

from vla_adapter.bench import format_table, run_bench

pytestmark = pytest.mark.usefixtures("one_thread")


def test_bench_reports_every_head_and_step_count():
    """Every registered head, at every step count where steps matter (l1 decodes in one pass: timed once)."""
    result = run_bench(steps=(1, 4, 10), repeats=2, warmup=1, image_size=32, head_options=SMALL)
    assert {(r["head"], r["num_steps"]) for r in result["rows"]} == {
        (h, n) for h in ("pi", "groot", "flow_inn", "maniflow", "meanflow", "diffusion") for n in (1, 4, 10)
    } | {("l1", 1)}
    assert all(r["head_ms"] > 0 and 0 < r["head_share"] < 1 for r in result["rows"])
    assert all(abs(r["chunk_ms"] - r["head_ms"] - result["backbone_ms"]["median"]) < 1e-9 for r in result["rows"])
    assert set(result["ratios"]) == {
        "flow_inn@1 / pi@10",
        "flow_inn@1 / groot@4",
        "flow_inn@1 / maniflow@1",
        "flow_inn@1 / meanflow@1",
        "flow_inn@1 / diffusion@10",
        "flow_inn@1 / l1@1",
    }
    table = format_table(result)
    assert "| flow_inn | 1 (default) |" in table and "flow_inn@1 / pi@10" in table
    assert "| pi | 10 (default) |" in table and "| 1.00x |" in table  # pi@10 against itself
    parts = result["flow_inn_parts"]
    assert all(parts[k] > 0 for k in ("encode_ms", "step_ms", "adapter_ms")) and "INN adapter" in table
    assert run_bench(heads=["l1"], steps=(1,), repeats=1, warmup=0, image_size=32)["flow_inn_parts"] is None


@pytest.mark.slow
def test_gpu_latency_script_runs_its_code_path_on_the_tiny_model():
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = subprocess.run(
        [sys.executable, str(root / "eval" / "gpu_latency.py"), "--tiny", "--device", "cpu", "--repeats", "1",
         "--warmup", "0", "--steps", "1,10"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    assert "flow_inn@1 / pi@10" in out.stdout and "| groot | 10 |" in out.stdout
