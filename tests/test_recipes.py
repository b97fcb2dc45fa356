"""The recipes: presets, overrides, a few-step run of each script on a tiny generated dataset, bad input."""

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from vla_adapter.recipes import apply_override, parse_args, preset

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"


def run_script(args: list[str], launcher: list[str] | None = None, env_extra: dict | None = None):
    env = {**os.environ, "PYTHONPATH": str(ROOT), **(env_extra or {})}
    cmd = (launcher or [sys.executable]) + args
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)


def test_presets_and_overrides():
    # overrides before, between and after the flags
    cfg = parse_args(["train.grad_accum=2", "--max-steps", "7", "batch_size=3", 'policy.head_options={"width": 64}',
                      "--seed", "5"], "pi")  # fmt: skip
    assert cfg.train.grad_accum == 2
    assert cfg.train.max_steps == 7 and cfg.train.batch_size == 3 and cfg.policy.head == "pi"
    assert cfg.policy.head_options == {"width": 64} and cfg.train.seed == 5 and cfg.policy.seed == 5
    assert cfg.data.append_object_state is None  # the embedded default: where the data have it ...
    real = preset("qwen3vl-4b", "flow_inn")
    assert real.data.append_object_state is False  # ... off for the real preset
    assert real.policy.backbone == "Qwen/Qwen3-VL-4B-Instruct" and real.policy.horizon == 8
    assert (real.policy.head_lr, real.policy.backbone_lr, real.train.max_steps) == (1e-4, 1e-5, 30_000)
    with pytest.raises(ValueError, match=r"unknown preset 'qwen3-vl-4b' \(did you mean 'qwen3vl-4b'\?\)"):
        preset("qwen3-vl-4b", "pi")
    with pytest.raises(ValueError, match=r"unknown override 'batchsize' \(did you mean 'batch_size'\?\)"):
        parse_args(["batchsize=3"], "pi")
    with pytest.raises(ValueError, match="ambiguous override 'seed'"):
        parse_args(["seed=3"], "pi")
    with pytest.raises(ValueError, match="batch_size must be > 0"):
        parse_args(["train.batch_size=0"], "pi")
    cfg = preset("default", "groot")
    apply_override(cfg, "data.tasks", [0, 2])
    assert cfg.data.tasks == [0, 2] and "t0-2" in cfg.data.embedded_path().name
    assert "_g1" in cfg.data.embedded_path(seed=1).name and "_g" not in cfg.data.embedded_path().name  # --seed 1


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    """One real LIBERO episode and one real Meta-World episode, generated once for the module."""
    from vla_adapter.data.generate import generate

    root = tmp_path_factory.mktemp("data")
    generate("libero_object", 1, root / "libero", tasks=[0], resolution=32, fast_render=True, progress=False)
    generate("metaworld:reach-v3", 1, root / "mw", resolution=32, fast_render=True, progress=False)
    return root


@pytest.mark.slow
@pytest.mark.parametrize("script", ["libero_flow_inn.py", "libero_pi.py", "libero_groot.py", "metaworld_flow_inn.py"])
def test_each_recipe_runs_a_few_steps(script, datasets, tmp_path):
    from vla_adapter import VLAPolicy

    if script == "metaworld_flow_inn.py":  # its own embedded data (generating imports the metaworld package)
        mw = ["data.suite=metaworld:reach-v3", "data.episodes_per_task=1", "data.resolution=32"]
        extra = [*mw, f"data.cache_dir={tmp_path / 'cache'}"]
    else:
        extra = ["--preset", "debug", "--dataset", str(datasets / "libero")]
    args = [
        str(RECIPES / script),
        *extra,
        "--output-dir",
        str(tmp_path / "out"),
        "--max-steps",
        "3",
        "train.batch_size=2",
        "policy.image_size=32",
    ]
    if script == "metaworld_flow_inn.py":
        args += ["train.save_every=3"]
    launcher = None
    if script == "libero_flow_inn.py":  # the README's main-job command
        launcher = [str(Path(sys.executable).parent / "accelerate"), "launch", "--num_processes", "1", "--cpu"]
    out = run_script(args, launcher)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "final loss" in out.stdout and "checkpoint:" in out.stdout
    policy = VLAPolicy.from_pretrained(tmp_path / "out" / "checkpoints" / "step-000003" / "policy")
    if script == "metaworld_flow_inn.py":
        assert (policy.config.action_dim, policy.config.state_dim) == (4, 39)
    else:  # 8-d robot state + 20-d privileged object state (append_object_state in the debug preset)
        assert (policy.config.action_dim, policy.config.state_dim) == (7, 28)
        assert "privileged object state appended" in out.stdout
        assert policy.config.action_values == {"6": [-1.0, 1.0]}  # the gripper command: predictions snap to it
        data = policy.training_data  # what the evaluator defaults to and warns against
        assert (data["resolution"], data["train_starts"], data["append_object_state"]) == (32, {"0": [0]}, True)


@pytest.mark.slow
def test_bad_input_fails_in_one_line_before_training(datasets, tmp_path):
    missing = run_script([str(RECIPES / "libero_pi.py"), "--dataset", str(tmp_path / "nope")])
    assert missing.returncode == 2 and "not found" in missing.stderr
    assert len(missing.stderr.strip().splitlines()) == 1
    (tmp_path / "notlerobot").mkdir()
    bad = run_script([str(RECIPES / "libero_pi.py"), "--dataset", str(tmp_path / "notlerobot")])
    assert bad.returncode == 2 and "info.json" in bad.stderr
    out = tmp_path / "out"
    common = [
        "--dataset",
        str(datasets / "mw"),
        "--output-dir",
        str(out),
        "--max-steps",
        "1",
        "train.batch_size=2",
        "policy.image_size=32",
    ]
    assert run_script([str(RECIPES / "metaworld_flow_inn.py"), *common]).returncode == 0
    again = run_script([str(RECIPES / "metaworld_flow_inn.py"), *common])
    assert again.returncode == 2 and "holds another run's checkpoints" in again.stderr
    # a dataset without the privileged object state: the embedded default's setting trains without it, saying so;
    # asking for it explicitly is a one-line error before anything is written
    no_state = [str(RECIPES / "libero_pi.py"), "--preset", "debug", "--dataset", str(datasets / "mw"),
                "--max-steps", "1", "train.batch_size=2", "policy.image_size=32"]  # fmt: skip
    plain = run_script([*no_state, "--output-dir", str(tmp_path / "plain")])
    assert plain.returncode == 0 and "training without the privileged object state" in plain.stdout, plain.stderr
    asked = run_script([*no_state, "--output-dir", str(tmp_path / "asked"), "data.append_object_state=true"])
    assert asked.returncode == 2 and "has no 'observation.environment_state'" in asked.stderr
    assert len(asked.stderr.strip().splitlines()) == 1 and not (tmp_path / "asked" / "checkpoints").exists()
    mixed = run_script(
        [
            str(RECIPES / "libero_flow_inn.py"),
            "--preset",
            "debug",
            "--dataset",
            str(datasets / "libero"),
            "--output-dir",
            str(out),
            "--max-steps",
            "2",
            "--resume",
            "train.ema_decay=0.999",  # the Meta-World run's EMA and warmup: else those are refused first
            "train.warmup_steps=100",
        ]
    )
    assert mixed.returncode == 2 and "was trained with action_dim=4 but this run has 7" in mixed.stderr, mixed.stderr
    too_many = os.cpu_count() + 1
    launch = run_script(
        [str(RECIPES / "libero_pi.py"), "--preset", "debug", "--output-dir", str(tmp_path / "many")],
        [
            str(Path(sys.executable).parent / "accelerate"),
            "launch",
            "--multi_gpu",
            "--num_processes",
            str(too_many),
            "--main_process_port",
            "29518",
        ],
        {"ACCELERATE_USE_CPU": "1"},
    )
    assert launch.returncode != 0 and f"asks for {too_many} processes" in launch.stderr
    assert not (tmp_path / "many").exists()


def test_overrides_are_type_checked_before_anything_is_stored():
    cfg = parse_args(["train.overwrite=false", "train.betas=[0.8, 0.9]", "data.tasks=null"], "pi")
    assert cfg.train.overwrite is False and cfg.train.betas == (0.8, 0.9) and cfg.data.tasks is None
    assert parse_args(["train.resume=True"], "pi").train.resume is True  # JSON-invalid 'True' read as a bool
    assert parse_args(["train.grad_clip=2"], "pi").train.grad_clip == 2.0
    for pair, says in [
        ("train.overwrite=maybe", "train.overwrite must be true or false"),  # a string 'maybe' was truthy
        ("batch_size=abc", "train.batch_size must be an integer"),
        ("batch_size=1.5", "train.batch_size must be an integer"),
        ("policy.horizon=eight", "policy.horizon must be an integer"),
        ("train.betas=[0.9]", "train.betas must be a JSON list of 2 floats"),
        ("train.grad_clip=true", "train.grad_clip must be a number"),
        ('data.tasks=[0,"a"]', r"data.tasks\[1\] must be an integer"),
        ("policy.head_options=[1]", "policy.head_options must be a JSON object"),
    ]:
        with pytest.raises(ValueError, match=says):
            parse_args([pair], "pi")


@pytest.mark.slow
@pytest.mark.parametrize("finetune", ["frozen", "full"])
def test_the_main_recipe_trains_under_bf16_autocast(finetune, datasets, tmp_path):
    """Issue 11: `train.mixed_precision=bf16` (what 'auto' picks on a bf16 GPU) trains the flow+INN head on CPU,
    on cached features (frozen) and through the backbone (full): the INN round trip runs in fp32 inside."""
    args = [str(RECIPES / "libero_flow_inn.py"), "--preset", "debug", "--dataset", str(datasets / "libero"),
            "--output-dir", str(tmp_path / "out"), "--max-steps", "3", "train.batch_size=2", "policy.image_size=32",
            "train.mixed_precision=bf16", f"policy.finetune={finetune}"]  # fmt: skip
    out = run_script(args)
    assert out.returncode == 0, out.stderr[-3000:]
    losses = [
        float(line.split("final loss ")[1].split(";")[0]) for line in out.stdout.splitlines() if "final loss" in line
    ]
    assert len(losses) == 1 and math.isfinite(losses[0])


@pytest.mark.slow
def test_resume_settings_are_checked_before_data_and_model(datasets, tmp_path):
    """Issue 12 #11: a --resume that cannot continue the run is refused before the data are read or the policy
    is built (no 'data:' line), in one line."""
    common = ["--preset", "debug", "--dataset", str(datasets / "libero"), "--output-dir", str(tmp_path / "out"),
              "train.batch_size=2", "policy.image_size=32", "train.tracker=none"]  # fmt: skip
    first = run_script([str(RECIPES / "libero_pi.py"), *common, "--max-steps", "1"])
    assert first.returncode == 0, first.stderr[-2000:]
    for script, extra, message in [
        ("libero_groot.py", [], "trained with head='pi' but this run has 'groot'"),
        ("libero_pi.py", ["train.weight_decay=0.5"], "other optimizer settings (weight_decay 0.01 -> 0.5)"),
    ]:
        out = run_script([str(RECIPES / script), *common, "--max-steps", "2", "--resume", *extra])
        assert out.returncode == 2 and message in out.stderr, out.stderr[-2000:]
        assert "data:" not in out.stdout and len(out.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_a_config_file_the_saved_resolved_config_and_vla_adapter_train(datasets, tmp_path, capsys):
    import json

    from vla_adapter.cli import main as cli_main

    (tmp_path / "run.yaml").write_text("train:\n  batch_size: 3\n  warmup_steps: 1\npolicy:\n  image_size: 32\n")
    common = ["--preset", "debug", "--dataset", str(datasets / "libero"), "--max-steps", "2", "train.tracker=none"]
    first = tmp_path / "first"
    assert cli_main(["train", *common, "--config", str(tmp_path / "run.yaml"), "--output-dir", str(first)]) == 0
    resolved = json.loads((first / "recipe_config.json").read_text())
    assert resolved["train"]["batch_size"] == 3 and resolved["policy"]["image_size"] == 32
    assert resolved["policy"]["state_dim"] == 28 and resolved["data"]["append_object_state"] is True  # as trained
    # the saved file trains the same way again; the flags still apply on top
    second = tmp_path / "second"
    assert cli_main(["train", "--config", str(first / "recipe_config.json"), "--output-dir", str(second)]) == 0
    again = json.loads((second / "recipe_config.json").read_text())
    assert {**again["train"], "output_dir": None} == {**resolved["train"], "output_dir": None}
    assert again["policy"] == resolved["policy"] and again["data"] == resolved["data"]
    capsys.readouterr()

    # a tracker whose package is missing stops in one line, before the data are read
    assert cli_main(["train", "--dataset", str(tmp_path / "nope"), "train.tracker=wandb"]) == 2
    assert "train.tracker=wandb needs the wandb package" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text('{"train": {"batch_sise": 3}}')
    assert cli_main(["train", "--config", str(tmp_path / "bad.json")]) == 2
    assert "unknown field 'batch_sise' of train (did you mean 'batch_size'?)" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli_main(["train", "--help"])
    assert "  train.batch_size = 32" in capsys.readouterr().out  # --help lists every field
