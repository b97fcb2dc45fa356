"""The loop can learn at all: one LIBERO demonstration, trained on until its loss is small, is reproduced
closed loop from its own init state (issue 10's overfit check; the replay check is in test_generate_libero).

The head is l1 (a regression: one action per observation), so the check is about the loop (demonstration,
normalisation, training, checkpoint, evaluator, simulator), not a sampler's luck: flow_inn trained the same
way (1500 steps, one demonstration, 2026-12-17) succeeded at 2 steps and failed at 1, 4 and 10, and before
LIBERO rollouts were made independent of the global random state it passed or failed from one process to the
next (the demonstration moved by ~1e-6). The heads' own learning is checked in test_heads."""

import csv

import pytest

from vla_adapter.evaluate import EvalConfig, evaluate
from vla_adapter.recipes import apply_override, preset, run


@pytest.mark.slow
def test_one_demonstration_overfit_succeeds_from_its_init_state(tmp_path):
    cfg = preset("debug", "l1")  # task 0, one demonstration (init state 0), frozen tiny backbone, 32² camera
    for key, value in {"data.cache_dir": str(tmp_path / "data"), "train.output_dir": str(tmp_path / "run"),
                       "train.max_steps": 1500, "train.batch_size": 32, "train.save_every": 1500,
                       "train.warmup_steps": 50, "train.tracker": "none"}.items():  # fmt: skip
        apply_override(cfg, key, value)
    last = run(cfg)
    with open(tmp_path / "run" / "logs" / "loss.csv") as f:
        losses = [float(r["loss"]) for r in csv.DictReader(f)]
    first, final = losses[0], sum(losses[-5:]) / 5  # logged every 10 steps
    print(f"loss {first:.3f} -> {final:.3f}")
    assert final < 0.1 * first
    cfg = EvalConfig(tasks=[0], steps=[1], out_dir=tmp_path / "eval", resolution=32, progress=False, first_episode=0)
    recs = evaluate(last / "policy", "libero_object", cfg)
    assert recs[0]["error"] is None and recs[0]["success"], recs[0]
