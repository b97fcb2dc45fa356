"""The trainer: checkpoints, exact resume after SIGKILL, accumulation and two-process equivalence, bad input."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

sys.path.insert(0, str(Path(__file__).parent))
import train_tiny  # noqa: E402

from vla_adapter import VLAPolicy  # noqa: E402
from vla_adapter import checkpoint as ckpt  # noqa: E402
from vla_adapter.train import NonFiniteLoss, TrainingError  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = str(Path(__file__).parent / "train_tiny.py")


def weights(step_dir: Path) -> dict[str, torch.Tensor]:
    return load_file(str(step_dir / "policy" / "model.safetensors"))


def test_few_steps_write_loadable_checkpoints(tmp_path):
    last = train_tiny.run(
        str(tmp_path), {"max_steps": 4, "save_every": 1, "keep_last": 2, "log_every": 2}, finetune="frozen"
    )
    names = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    rows = (tmp_path / "logs" / "loss.csv").read_text().splitlines()  # the loss curve, beside TensorBoard's logs
    assert rows[0] == "step,loss,lr" and [r.split(",")[0] for r in rows[1:]] == ["2", "4"]
    assert (tmp_path / "logs" / "loss.png").read_bytes()[:4] == b"\x89PNG"
    assert names == ["step-000003", "step-000004"] and last.name == "step-000004"
    state = json.loads((last / "state.json").read_text())
    assert state["step"] == 4 and state["samples_seen"] == 16 and state["global_batch"] == 4
    assert {"optimizer.safetensors", "optimizer.json", "rng_rank0.json", "policy"} <= {p.name for p in last.iterdir()}
    policy = VLAPolicy.from_pretrained(last / "policy")
    assert policy.config.head == "flow_inn"


def test_checkpoints_are_written_from_accelerates_gathered_state_dict(tmp_path, monkeypatch):
    """Under FSDP only accelerate's get_state_dict holds the whole weights: the trainer must save those, not the
    module's own (sharded) tensors. FSDP itself needs GPUs; here the call and what is written from it are checked."""
    import accelerate

    calls, real = [], accelerate.Accelerator.get_state_dict

    def recorded(self, model, unwrap=True):
        state = real(self, model, unwrap)
        calls.append(state)
        return {k: v.clone() for k, v in state.items()}  # separate copies, as a gather returns

    monkeypatch.setattr(accelerate.Accelerator, "get_state_dict", recorded)
    last = train_tiny.run(str(tmp_path), {"max_steps": 2, "save_every": 1}, finetune="full")
    assert len(calls) == 2  # one per checkpoint
    saved = weights(last)
    assert all(torch.equal(saved[k], calls[-1][k]) for k in saved)
    VLAPolicy.from_pretrained(last / "policy")  # strict load: the tied embedding is written once


def test_refuses_another_runs_output_dir_and_mismatched_resume(tmp_path):
    train_tiny.run(str(tmp_path), {"max_steps": 1, "save_every": 1}, finetune="frozen")
    with pytest.raises(TrainingError, match="holds another run's checkpoints.*--resume.*--overwrite"):
        train_tiny.run(str(tmp_path), {"max_steps": 1}, finetune="frozen")
    with pytest.raises(TrainingError, match="trained with head='flow_inn' but this run has 'pi'"):
        train_tiny.run(str(tmp_path), {"max_steps": 2, "resume": True}, head="pi", finetune="frozen")
    with pytest.raises(TrainingError, match="no checkpoint"):
        train_tiny.run(str(tmp_path / "empty"), {"resume": True}, finetune="frozen")
    # issue 12 #9: the restored optimizer would keep the old settings while the new ones were recorded
    for change, what in [({"weight_decay": 0.5}, "weight_decay 0.01 -> 0.5"), ({"warmup_steps": 7}, "warmup_steps"),
                         ({"betas": (0.8, 0.9)}, r"betas \[0.9, 0.95\] -> \(0.8, 0.9\)")]:  # fmt: skip
        with pytest.raises(TrainingError, match=f"other optimizer settings .*{what}"):
            train_tiny.run(str(tmp_path), {"max_steps": 2, "resume": True, **change}, finetune="frozen")
    train_tiny.run(str(tmp_path), {"max_steps": 2, "resume": True}, finetune="frozen")  # more steps: fine
    train_tiny.run(str(tmp_path), {"max_steps": 1, "overwrite": True}, finetune="frozen")  # --overwrite starts over


def test_gradient_accumulation_matches_a_bigger_batch(tmp_path):
    a = train_tiny.run(str(tmp_path / "a"), {"max_steps": 3, "batch_size": 8, "grad_accum": 1}, finetune="frozen")
    b = train_tiny.run(str(tmp_path / "b"), {"max_steps": 3, "batch_size": 4, "grad_accum": 2}, finetune="frozen")
    wa, wb = weights(a), weights(b)
    changed = [k for k in wa if k.startswith("head.")]
    assert changed
    worst = max((wa[k] - wb[k]).abs().max().item() for k in changed)
    assert worst < 3e-4, f"accumulated run differs by {worst}"
    c = train_tiny.run(str(tmp_path / "c"), {"max_steps": 3, "batch_size": 4, "grad_accum": 1}, finetune="frozen")
    assert max((wa[k] - weights(c)[k]).abs().max().item() for k in changed) > 1e-3  # a smaller batch does differ


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path):
    with pytest.raises(NonFiniteLoss, match=r"non-finite loss .* at step \d+; stopped without saving"):
        train_tiny.run(str(tmp_path), {"max_steps": 8, "save_every": 1}, poison=5, finetune="frozen")
    for step_dir in (tmp_path / "checkpoints").iterdir():
        assert step_dir.name.startswith("step-")  # no half-written folder
        VLAPolicy.from_pretrained(step_dir / "policy")


@pytest.mark.slow
def test_sigkill_and_resume_ends_with_the_same_weights(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    common = ["max_steps=6", "save_every=2", "keep_last=3"]
    subprocess.run([sys.executable, SCRIPT, str(tmp_path / "full"), *common], check=True, env=env, capture_output=True)
    proc = subprocess.Popen(
        [sys.executable, SCRIPT, str(tmp_path / "cut"), *common],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 300
    while not (tmp_path / "cut" / "checkpoints" / "step-000002").exists():
        assert proc.poll() is None and time.time() < deadline, "the run ended before its first checkpoint"
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = sorted(p.name for p in (tmp_path / "cut" / "checkpoints").iterdir() if p.name.startswith("step-"))
    assert done and done[-1] != "step-000006", "killed too late to test a resume"
    subprocess.run(
        [sys.executable, SCRIPT, str(tmp_path / "cut"), *common, "resume=true"],
        check=True,
        env=env,
        capture_output=True,
    )
    ref = weights(tmp_path / "full" / "checkpoints" / "step-000006")
    got = weights(tmp_path / "cut" / "checkpoints" / "step-000006")
    assert ref.keys() == got.keys()
    assert all(torch.equal(ref[k], got[k]) for k in ref)


def test_a_restored_train_state_continues_the_run_step_for_step(tmp_path):
    """Resume as units: init_state from step 2 of a 4-step EMA run restores its optimizer, schedule, EMA and
    step; two train_step calls on the run's batches 2 and 3 then give the weights and EMA of its step 4."""
    from vla_adapter.data.chunking import collate
    from vla_adapter.train import GlobalOrder, RankBatches, TrainConfig, init_state, make_accelerator, train_step

    overrides = {"max_steps": 4, "save_every": 2, "keep_last": 2, "ema_decay": 0.9}
    train_tiny.run(str(tmp_path), overrides, finetune="full")
    cfg = TrainConfig(output_dir=str(tmp_path), batch_size=4, tracker="none", warmup_steps=2, **overrides)
    torch.manual_seed(cfg.seed + 1)  # other initial weights: everything must come from the checkpoint
    policy = train_tiny.make_policy("flow_inn", finetune="full")
    accelerator = make_accelerator(cfg, policy)
    step2, step4 = tmp_path / "checkpoints" / "step-000002", tmp_path / "checkpoints" / "step-000004"
    state = init_state(policy, cfg, accelerator, step2, ckpt.read_json(step2 / "state.json"))
    assert state.step == 2 and state.scheduler.last_epoch == 2
    saved_ema = load_file(str(step2 / "ema.safetensors"))
    assert saved_ema.keys() == state.ema.keys() and all(torch.equal(state.ema[k], v) for k, v in saved_ema.items())
    assert state.optimizer.state_dict()["state"], "the optimizer's moments were not restored"

    data = train_tiny.SyntheticFrames()
    sampler = RankBatches(GlobalOrder(len(data), cfg.seed), cfg, 0, 1, state.step)
    loader = torch.utils.data.DataLoader(data, batch_sampler=sampler, collate_fn=collate, generator=torch.Generator())
    batches = iter(loader)  # as train() builds it: iter() draws nothing from the restored global RNG
    policy.train()
    for _ in range(2):
        parts = train_step(policy, batches, state, cfg, accelerator, latest=step2)
        assert torch.isfinite(torch.tensor(parts["loss"])) and "grad_norm" in parts
    assert state.step == 4
    params = dict(policy.named_parameters())
    raw, ema = load_file(str(step4 / "raw.safetensors")), load_file(str(step4 / "ema.safetensors"))
    assert all(torch.equal(params[k], v) for k, v in raw.items())
    assert all(torch.equal(state.ema[k], v) for k, v in ema.items())


@pytest.mark.slow
def test_two_processes_match_one_process_with_the_same_global_batch(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "ACCELERATE_USE_CPU": "1"}
    accelerate = str(Path(sys.executable).parent / "accelerate")
    out = subprocess.run(
        [
            accelerate,
            "launch",
            "--multi_gpu",
            "--num_processes",
            "2",
            "--main_process_port",
            "29517",
            SCRIPT,
            str(tmp_path / "two"),
            "max_steps=3",
            "batch_size=4",
            "finetune=frozen",
        ],
        env=env,
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "2 process(es), global batch 8" in out.stdout
    one = train_tiny.run(str(tmp_path / "one"), {"max_steps": 3, "batch_size": 8}, finetune="frozen")
    wa, wb = weights(one), weights(tmp_path / "two" / "checkpoints" / "step-000003")
    worst = max((wa[k] - wb[k]).abs().max().item() for k in wa if k.startswith("head."))
    # Adam turns float-order differences of near-zero gradients into differences of up to ~lr per step; a
    # different batch moves weights by > 1e-3 here (see the accumulation test).
    assert worst < 3e-4, f"two processes differ from one by {worst}"


@pytest.mark.slow
def test_a_bad_loss_on_one_process_stops_every_process(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "ACCELERATE_USE_CPU": "1"}
    accelerate = str(Path(sys.executable).parent / "accelerate")
    out = subprocess.run(
        [accelerate, "launch", "--multi_gpu", "--num_processes", "2", "--main_process_port", "29521", SCRIPT,
         str(tmp_path), "max_steps=4", "batch_size=4", "save_every=1", "finetune=frozen", "poison=5"],
        env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert out.returncode != 0 and "non-finite loss" in out.stderr
    for step_dir in (tmp_path / "checkpoints").glob("step-*"):  # whatever was saved before is intact
        assert all(torch.isfinite(v).all() for v in weights(step_dir).values())


def test_a_failed_overwrite_loses_nothing_and_a_finished_one_drops_the_old_run(tmp_path):
    from vla_adapter.train import REPLACED

    first = train_tiny.run(str(tmp_path), {"max_steps": 2, "save_every": 2}, finetune="frozen")
    before = weights(first)
    with pytest.raises(TrainingError, match="non-finite"):  # the new run dies before its first checkpoint
        train_tiny.run(str(tmp_path), {"max_steps": 8, "save_every": 100, "overwrite": True}, poison=5,
                       finetune="frozen")  # fmt: skip
    assert not (tmp_path / "checkpoints" / first.name).exists()  # moved aside, not deleted
    assert (tmp_path / REPLACED / "checkpoints" / first.name / "policy").is_dir()
    again = train_tiny.run(str(tmp_path), {"max_steps": 2, "resume": True}, finetune="frozen")  # given back
    assert again == first and not (tmp_path / REPLACED).exists()
    assert all(torch.equal(before[k], v) for k, v in weights(again).items())
    new = train_tiny.run(str(tmp_path), {"max_steps": 1, "save_every": 1, "overwrite": True}, finetune="frozen")
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == [new.name] == ["step-000001"]
    assert not (tmp_path / REPLACED).exists()  # the new run's first checkpoint dropped the old run


def test_one_training_per_output_folder(tmp_path):
    from vla_adapter.train import OutputLock

    with OutputLock(tmp_path):
        with pytest.raises(TrainingError, match=rf"is in use by another training \(pid {os.getpid()}\)"):
            OutputLock(tmp_path).__enter__()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (tmp_path / ".lock").write_text(str(dead.pid))  # left by a process that is gone: taken over
    with OutputLock(tmp_path):
        assert (tmp_path / ".lock").read_text() == str(os.getpid())
    assert not (tmp_path / ".lock").exists()


def test_resume_passes_over_a_damaged_checkpoint(tmp_path, capsys):
    """Issue 12 #10: --resume with the newest checkpoint's weights cut short resumes the one before, with a
    warning; with every checkpoint damaged it is one line."""
    train_tiny.run(str(tmp_path), {"max_steps": 2, "save_every": 1, "keep_last": 2}, finetune="frozen")
    root = tmp_path / "checkpoints"
    weights = root / "step-000002" / "policy" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-100])
    capsys.readouterr()
    last = train_tiny.run(str(tmp_path), {"max_steps": 3, "save_every": 1, "resume": True}, finetune="frozen")
    out = capsys.readouterr().out
    assert "warning: --resume skipped damaged step-000002 (policy/model.safetensors" in out
    assert "resuming step-000001" in out and last.name == "step-000003"
    for step in ckpt.checkpoint_dirs(root):
        (step / "optimizer.json").write_text("{")
    with pytest.raises(TrainingError, match="every checkpoint in .* is damaged"):
        train_tiny.run(str(tmp_path), {"max_steps": 4, "resume": True}, finetune="frozen")
