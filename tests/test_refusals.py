"""Issue 12 #10: bad arguments and damaged files get one line (exit 2) before any heavy work, and leave nothing
behind. Real files throughout; no GPU here, so `--device cuda` is refused for real."""

import json

import pytest
import torch

from tests.train_tiny import make_policy
from vla_adapter import VLAPolicy
from vla_adapter.cli import main as cli_main
from vla_adapter.train import TrainConfig


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--steps", "0"], "--steps must be comma-separated positive integers"),
        (["--steps", "one"], "--steps must be comma-separated positive integers"),
        (["--repeats", "0"], "--repeats must be >= 1"),
        (["--batch", "-2"], "--batch must be >= 1"),
        (["--warmup", "-1"], "--warmup must be >= 0"),
        (["--device", "tpu9"], "unknown device 'tpu9'"),
    ]
    + ([] if torch.cuda.is_available() else [(["--device", "cuda"], "this machine has no CUDA GPU")]),
)
def test_bench_arguments(argv, message, capsys):
    assert cli_main(["bench", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("flag, value", [("--noise", "-0.1"), ("--max-attempts", "-1")])
def test_generate_refuses_before_writing(flag, value, tmp_path, capsys):
    out = tmp_path / "d"
    argv = ["generate", "--suite", "metaworld:reach-v3", "--episodes-per-task", "1", "--out", str(out), flag, value]
    assert cli_main(argv) == 2
    assert f"{flag} must be" in capsys.readouterr().err and not out.exists()  # no empty meta/ left behind


def test_train_config_refuses_a_negative_learning_rate_schedule():
    with pytest.raises(ValueError, match="min_lr_ratio must be in"):
        TrainConfig(min_lr_ratio=-1)


def test_damaged_checkpoints_are_one_line(tmp_path, capsys):
    ckpt = make_policy("pi", action_dim=4, state_dim=39, image_keys=["observation.images.image"]).save_pretrained(
        tmp_path / "p"
    )
    weights = ckpt / "model.safetensors"
    good = weights.read_bytes()
    weights.write_bytes(good[: len(good) // 2])  # a copy cut short
    with pytest.raises(ValueError, match="model.safetensors cannot be read .*damaged"):
        VLAPolicy.from_pretrained(ckpt)
    argv = ["eval", "--checkpoint", str(ckpt), "--suite", "metaworld:reach-v3", "--episodes-per-task", "1",
            "--out", str(tmp_path / "o")]  # fmt: skip
    assert cli_main(argv) == 2 and "damaged" in capsys.readouterr().err
    weights.write_bytes(good)
    meta = json.loads((ckpt / "config.json").read_text())
    meta["policy"]["horizon"] = meta["policy"]["n_action_steps"] = 3  # sizes of another run
    (ckpt / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="model.safetensors does not fit .*config.json"):
        VLAPolicy.from_pretrained(ckpt)
    if not torch.cuda.is_available():
        assert cli_main([*argv, "--device", "cuda"]) == 2 and "no CUDA GPU" in capsys.readouterr().err


def test_damaged_json_names_its_file(tmp_path, capsys):
    ckpt = make_policy("pi", action_dim=4, state_dim=39, image_keys=["observation.images.image"]).save_pretrained(
        tmp_path / "p"
    )
    argv = ["eval", "--checkpoint", str(ckpt), "--suite", "metaworld:reach-v3", "--episodes-per-task", "1",
            "--out", str(tmp_path / "o")]  # fmt: skip
    for name in ("config.json", "normalization.json"):
        good = (ckpt / name).read_text()
        (ckpt / name).write_text(good[:-5])  # cut short
        assert cli_main(argv) == 2
        err = capsys.readouterr().err
        assert f"{ckpt / name} is not valid JSON" in err and len(err.strip().splitlines()) == 1
        (ckpt / name).write_text(good)
    from vla_adapter.data.lerobot import LeRobotDataset

    (tmp_path / "ds" / "meta").mkdir(parents=True)
    (tmp_path / "ds" / "meta" / "info.json").write_text("{oops")
    with pytest.raises(ValueError, match=r"info.json is not valid JSON"):
        LeRobotDataset(tmp_path / "ds")


def test_a_file_given_as_output_folder_is_refused_at_once(tmp_path, capsys):
    """(A read-only folder takes the same path; as root here, it cannot be made read-only to test.)"""
    from vla_adapter.train import TrainingError, prepare_output_dir

    taken = tmp_path / "notes.txt"
    taken.write_text("mine")
    ckpt = make_policy("pi", action_dim=4, state_dim=39, image_keys=["observation.images.image"]).save_pretrained(
        tmp_path / "p"
    )
    argv = ["eval", "--checkpoint", str(ckpt), "--suite", "metaworld:reach-v3", "--episodes-per-task", "1"]
    assert cli_main([*argv, "--out", str(taken)]) == 2
    assert f"--out {taken} is a file; give a folder" in capsys.readouterr().err
    with pytest.raises(TrainingError, match="--output-dir .* is a file"):
        prepare_output_dir(TrainConfig(output_dir=str(taken)), is_main=True)
    gen = ["generate", "--suite", "metaworld:reach-v3", "--episodes-per-task", "1", "--out", str(taken)]
    assert cli_main(gen) == 2 and "is a file" in capsys.readouterr().err
    assert taken.read_text() == "mine"


def test_an_uncached_hub_backbone_is_one_line(tmp_path, capsys):
    """(Offline, as the tests run: HF_HUB_OFFLINE=1; the hub itself cannot be reached from here.)"""
    ckpt = make_policy("pi", action_dim=4, state_dim=39, image_keys=["observation.images.image"]).save_pretrained(
        tmp_path / "p"
    )
    meta = json.loads((ckpt / "config.json").read_text())
    meta["policy"]["backbone"] = "no-such-org/no-such-vlm"
    (ckpt / "config.json").write_text(json.dumps(meta))
    argv = ["eval", "--checkpoint", str(ckpt), "--suite", "metaworld:reach-v3", "--episodes-per-task", "1",
            "--out", str(tmp_path / "o")]  # fmt: skip
    assert cli_main(argv) == 2
    err = capsys.readouterr().err
    assert "cannot reach hub id 'no-such-org/no-such-vlm' offline" in err and len(err.strip().splitlines()) == 1


def _configs():
    """Every config class with the arguments it needs (the heads' sizes)."""
    from vla_adapter.config import PolicyConfig
    from vla_adapter.heads import HEADS
    from vla_adapter.heads.groot import GrootHeadConfig
    from vla_adapter.heads.pi import PiHeadConfig
    from vla_adapter.recipes import DataConfig

    sizes = {"action_dim": 4, "horizon": 4, "feature_dim": 32}
    heads = [(cls.config_class, sizes) for cls in HEADS.values()] + [(GrootHeadConfig, sizes), (PiHeadConfig, sizes)]
    return [(PolicyConfig, {}), (TrainConfig, {}), (DataConfig, {}), *heads]


def test_every_field_rule_and_choice_of_every_config_is_enforced_with_the_fields_name():
    """fields.validate runs for every config (a subclass that redefines a default keeps its base's rule; one
    that forgot super().__post_init__() would fail here): each Literal field refuses a value outside its
    choices, each checked field a value its rule excludes, in one line naming the class and the field."""
    import dataclasses

    from vla_adapter.fields import _rule, choices

    tried = 0
    for cls, needed in _configs():
        for f in dataclasses.fields(cls):
            rule = _rule(cls, f.name)
            bad = next((v for v in (-1, 2, 0) if rule is not None and not rule["ok"](v)), None)
            if choices(cls, f.name):
                bad = "not-a-choice"
            if bad is None:
                continue
            with pytest.raises(ValueError, match=rf"^{cls.__name__}\.{f.name} must be "):
                cls(**{**needed, f.name: bad})
            tried += 1
    assert tried > 60  # ~8 config classes' rules, not a loop that checked nothing


def test_the_choices_name_what_exists():
    """The Literal choices and the things they name are one list: networks, feature-cache dtypes."""
    from typing import get_args

    from vla_adapter.data import feature_cache
    from vla_adapter.fields import choices
    from vla_adapter.heads.flow import Network
    from vla_adapter.heads.flow_inn import VELOCITY_NETS

    assert set(get_args(Network)) == set(VELOCITY_NETS)
    assert set(choices(TrainConfig, "feature_cache_dtype")) == set(feature_cache.DTYPES)
