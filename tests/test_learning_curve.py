"""The learning curve: a run's checkpoints found in step order, and its table / CSV / PNG."""

import csv

from vla_adapter.learning_curve import run_checkpoints, write_curve
from vla_adapter.results import wilson_interval


def test_run_checkpoints_in_step_order(tmp_path):
    run = tmp_path / "run"
    for step in (1000, 500, 1500):
        (run / "checkpoints" / f"step-{step:06d}" / "policy").mkdir(parents=True)
    (run / "checkpoints" / "step-000200").mkdir()  # no policy/ inside (e.g. a torn save): skipped
    (run / "checkpoints" / ".tmp-step-000300" / "policy").mkdir(parents=True)  # an unfinished save: skipped
    want = [(500, run / "checkpoints/step-000500/policy"), (1000, run / "checkpoints/step-001000/policy"),
            (1500, run / "checkpoints/step-001500/policy")]  # fmt: skip
    assert run_checkpoints(run) == want == run_checkpoints(run / "checkpoints")
    assert run_checkpoints(tmp_path) == []


def test_curve_tables_and_plot(tmp_path):
    rows = []
    for train_step, k in ((500, 1), (1000, 4), (1500, 9)):
        lo, hi = wilson_interval(k, 10)
        row = {"suite": "libero_object", "head": "flow_inn", "num_steps": 1, "train_step": train_step}
        rows.append({**row, "episodes": 10, "successes": k, "success_rate": k / 10, "ci95_low": lo, "ci95_high": hi})
    md, csv_path, png = write_curve(rows[::-1], tmp_path)  # any order in, training-step order out
    text = md.read_text()
    assert "| libero_object | flow_inn | 1 | 500 | 10% (1/10) |" in text
    assert text.index("| 500 |") < text.index("| 1000 |") < text.index("| 1500 |")
    with csv_path.open() as f:
        got = list(csv.DictReader(f))
    assert [int(r["train_step"]) for r in got] == [500, 1000, 1500] and got[2]["successes"] == "9"
    assert png.stat().st_size > 1000 and png.read_bytes()[:4] == b"\x89PNG"
