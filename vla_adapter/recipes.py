"""What the scripts in ``recipes/`` share: one config dataclass, named presets, the command line, and
the set-up (data -> statistics -> policy -> train).

    accelerate launch recipes/libero_flow_inn.py                          # the embedded default, offline
    accelerate launch recipes/libero_pi.py --max-steps 50 train.batch_size=4 policy.horizon=4
    accelerate launch recipes/libero_flow_inn.py --preset qwen3vl-4b      # the real setting (GPUs, hub access)

Overrides are ``key=value`` pairs: a dotted path into the config (``train.batch_size=4``,
``policy.head_options={"width":128}``) or a bare field name when only one part has it
(``batch_size=4``). Values are JSON where they parse as JSON, else strings.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import difflib
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from vla_adapter import files
from vla_adapter.config import PolicyConfig, coerce
from vla_adapter.data.chunking import OBJECT_STATE
from vla_adapter.data.chunking import state_keys as policy_state_keys
from vla_adapter.fields import at_least_one, checked, choices, field_rule, non_negative, validate
from vla_adapter.train import NonFiniteLoss, TrainConfig, TrainingError

PROJECT_ROOT = Path(__file__).resolve().parents[1]
# The metaworld preset's tasks, hard to trivial for a learned policy (measured with pi); make eval uses them too.
METAWORLD_TASKS = ["reach-v3", "push-v3", "button-press-topdown-v3", "drawer-close-v3"]


@dataclass
class DataConfig:
    dataset: str = ""  # a LeRobot dataset folder or hub id; "" = the embedded default (generated on first use)
    suite: str = "libero_object"  # embedded default: what to generate ('libero_object' | 'metaworld:<task>,...')
    tasks: list[int] | None = None  # embedded default: task ids (None = every task of the suite)
    episodes_per_task: int = checked(2, ">= 1", at_least_one)  # embedded default: successful scripted episodes per task
    # embedded default: camera images are resolution² (Meta-World: 0 = no camera)
    resolution: int = checked(64, ">= 0", non_negative)
    fast_render: bool = True  # embedded default: render without MSAA/shadows/reflections (~2x faster, pixels differ
    # slightly; the evaluator must render the same way)
    # embedded default: std of noise on the executed actions (LIBERO: on the motion only); the expert's own
    # action is recorded, DART-style, so the data show how to recover from drift
    noise: float = checked(0.0, ">= 0", non_negative)
    multimodal: bool = False  # embedded default: two-strategy experts pick one per episode (generate --multimodal)
    cache_dir: str = ".cache/datasets"  # embedded default: where generated data live (relative = the project's)
    # append the privileged object state to observation.state (see README): True, False, or None = where the
    # data have it (the embedded default's generated data do; a published dataset does not: trained without)
    append_object_state: bool | None = False

    def __post_init__(self):
        validate(self)

    def embedded_path(self, cameras: list[str] | None = None, seed: int = 0) -> Path:
        """The generated demonstrations' folder: every setting that changes them is in its name (``seed``: the
        generator's, the policy seed, so ``--seed 1`` generates its own demonstrations instead of refusing the
        seed-0 ones)."""
        root = Path(self.cache_dir)
        root = root if root.is_absolute() else PROJECT_ROOT / root
        tasks = "all" if self.tasks is None else "-".join(map(str, self.tasks))
        render = "_fast" if self.fast_render else ""
        name = f"{self.suite.replace(':', '_').replace(',', '+')}_t{tasks}_e{self.episodes_per_task}_r{self.resolution}"
        name += render
        if self.noise:
            name += f"_n{self.noise:g}"
        if self.multimodal:
            name += "_mm2"  # each start shown on both sides (_mm: a side per start, drawn by a coin)
        if seed:
            name += f"_g{seed}"
        if self.suite.startswith("libero"):
            from vla_adapter.envs.libero import CAMERAS, ENVIRONMENT_STATE_NAMES

            name += f"_s{len(ENVIRONMENT_STATE_NAMES)}"  # the object state's layout: data of another are not reused
            if cameras is not None and list(cameras) != list(CAMERAS):  # fewer cameras: only those are rendered
                name += "_c-" + "+".join(c.rsplit(".", 1)[-1] for c in cameras)
        return root / name


@dataclass
class RecipeConfig:
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    data: DataConfig = field(default_factory=DataConfig)


# Head sizes of the embedded CPU default: ~1.2-1.4 M parameters each, 15-18 training steps/s at batch 32 here. The
# heads' own defaults (width 256, 6 blocks, GR00T's future tokens and context self-attention) are the GPU
# setting and run ~20x slower here. Every head gets the same width and depth. The DiT heads also feed the state
# into adaLN (state_in_adaln): measured on held-out libero_object starts, flow_inn@1 succeeded 38/50 with it
# and 28/50 without (state-only stand-in features, 3000 steps at batch 32).
_DIT = {"width": 128, "num_blocks": 4, "num_future_tokens": 0, "num_context_layers": 0, "state_in_adaln": True}
CPU_HEAD_OPTIONS = {
    "flow_inn": {"velocity": _DIT, "inn_hidden": 128},
    "groot": _DIT,
    "l1": {"network_options": _DIT},  # the same DiT as a one-pass regressor
    "maniflow": {"velocity": _DIT},  # the same DiT for the step velocity v(x, t, dt)
    "meanflow": {"velocity": _DIT},  # the same DiT for the mean velocity (continuous time: heads/meanflow.py)
    "diffusion": {"network_options": _DIT},  # the same DiT predicting the noise
    # pi0.5's time conditioning (adaptive norms): on a state-only conditional problem pi0's time-into-the-action-
    # tokens MLP left sampled MSE at 0.42 of the target variance after 1500 steps against 0.065 with adanorm
    # (openpi's 4e-3 minimum sinusoid period feeds the tokens near-random features at this scale)
    "pi": {"width": 128, "num_layers": 4, "time_conditioning": "adanorm"},
}


def _preset_default(head: str) -> RecipeConfig:
    """The embedded CPU default: tiny offline Qwen3-VL, frozen (its features computed once and cached), the
    agent-view camera, scripted libero_object demos (10 per task), privileged state on, a small head, EMA weights."""
    return RecipeConfig(
        policy=PolicyConfig(
            head=head, head_options=copy.deepcopy(CPU_HEAD_OPTIONS.get(head, {})), horizon=8, n_action_steps=8,
            image_keys=["observation.images.image"], image_size=64, finetune="frozen", head_lr=1e-3,
        ),
        train=TrainConfig(
            output_dir=f"outputs/libero_{head}", max_steps=3000, batch_size=32, save_every=500, keep_last=6,
            warmup_steps=100, ema_decay=0.999,  # EMA: held-out flow_inn@1 41/50 with it, 35/50 without (same data)
        ),
        data=DataConfig(episodes_per_task=10, append_object_state=None),
    )  # fmt: skip


def _preset_debug(head: str) -> RecipeConfig:
    """Seconds, end to end: one task, one episode, a few steps (tests use it)."""
    cfg = _preset_default(head)
    cfg.policy.image_size = 32
    cfg.train = dataclasses.replace(cfg.train, output_dir=f"outputs/debug_{head}", max_steps=4, batch_size=2,
                                    save_every=2, keep_last=2, warmup_steps=1, ema_decay=0.0)  # fmt: skip
    cfg.data = dataclasses.replace(cfg.data, tasks=[0], episodes_per_task=1, resolution=32)
    return cfg


def _preset_metaworld(head: str) -> RecipeConfig:
    """Meta-World with the benchmark's experts (39-d state with the goal, 4-d action, the corner camera), trained
    as the embedded default is: frozen tiny backbone with cached features, the small CPU heads, EMA weights.

    Measured with pi@10 on 52 held-out episodes (13 per task, positions 25-37): 15 clean demos per task and
    8-action chunks 44/52 (reach 9/13: the hand drifts past the goal, a state no clean demo shows, and stays);
    DART noise 0.2 on the executed actions 45/52 (reach 13/13); with 20 demos per task 47/52; and executing 4 of
    each 8-action chunk before re-planning 50/52 (push 11/13). Then 6000 steps instead of 3000 (every head): with
    3000, flow_inn@1 got 41/52 (make eval of 2026-12-16: reach 9/13, every goal at z >= 0.238 missed, its chunk
    there pointing down); with 6000, 52/52."""
    cfg = _preset_default(head)
    cfg.policy = dataclasses.replace(cfg.policy, action_dim=4, state_dim=39, n_action_steps=4)
    cfg.train = dataclasses.replace(cfg.train, output_dir=f"outputs/metaworld_{head}", max_steps=6000)
    cfg.data = dataclasses.replace(cfg.data, suite="metaworld:" + ",".join(METAWORLD_TASKS), episodes_per_task=20,
                                   noise=0.2, append_object_state=False)  # fmt: skip
    return cfg


def _preset_qwen3vl_4b(head: str) -> RecipeConfig:
    """The real setting, after starVLA's LIBERO recipe: Qwen3-VL-4B, a published LeRobot LIBERO dataset,
    global batch 128 (16 per GPU x 8 GPUs, or raise grad_accum), 30k steps, head lr 1e-4, VLM lr 1e-5,
    chunk 8, two 224² views, bf16. Needs GPUs and hub access (or local copies: --dataset DIR,
    policy.backbone=DIR)."""
    return RecipeConfig(
        policy=PolicyConfig(
            head=head, backbone="Qwen/Qwen3-VL-4B-Instruct", horizon=8, n_action_steps=8, image_size=224,
            image_keys=["observation.images.image", "observation.images.wrist_image"], head_lr=1e-4, backbone_lr=1e-5,
            normalization={"observation.state": "mean_std", "action": "mean_std"},
        ),
        train=TrainConfig(
            output_dir=f"outputs/qwen3vl4b_libero_{head}", max_steps=30_000, batch_size=16, grad_accum=1,
            warmup_steps=1000, save_every=5000, mixed_precision="auto", num_workers=8,
        ),
        data=DataConfig(dataset="HuggingFaceVLA/libero", append_object_state=False),
    )  # fmt: skip


PRESETS = {
    "default": _preset_default,
    "debug": _preset_debug,
    "metaworld": _preset_metaworld,
    "qwen3vl-4b": _preset_qwen3vl_4b,
}


def preset(name: str, head: str) -> RecipeConfig:
    if name not in PRESETS:
        close = difflib.get_close_matches(name, list(PRESETS), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(f"unknown preset {name!r}{hint}; presets: {', '.join(PRESETS)}")
    return PRESETS[name](head)


def _value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def apply_override(cfg: RecipeConfig, key: str, value) -> None:
    """Sets ``part.field`` (or a bare ``field`` owned by exactly one part) and re-validates that part."""
    parts = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    if "." in key:
        part_name, name = key.split(".", 1)
        if part_name not in parts:
            raise ValueError(f"unknown config part {part_name!r} in {key!r}; parts: {', '.join(parts)}")
    else:
        owners = [p for p, obj in parts.items() if name_in(obj, key)]
        if len(owners) != 1:
            known = sorted({f"{p}.{f.name}" for p, obj in parts.items() for f in dataclasses.fields(obj)})
            close = difflib.get_close_matches(key, [k.split(".", 1)[1] for k in known], n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            what = "ambiguous" if owners else "unknown"
            raise ValueError(f"{what} override {key!r}{hint}; use part.field, e.g. {known[0]}")
        part_name, name = owners[0], key
    obj = parts[part_name]
    if not name_in(obj, name):
        names = [f.name for f in dataclasses.fields(obj)]
        close = difflib.get_close_matches(name, names, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(f"unknown field {name!r} of {part_name}{hint}")
    values = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    field_type = next(f.type for f in dataclasses.fields(obj) if f.name == name)
    values[name] = coerce(value, field_type, f"override {part_name}.{name}")
    setattr(cfg, part_name, type(obj)(**values))  # validated by the part's __post_init__


def name_in(obj, name: str) -> bool:
    return any(f.name == name for f in dataclasses.fields(obj))


RESOLVED_CONFIG = "recipe_config.json"  # at the run root: every field of the three parts, as the run used them


def fields_help(head: str) -> str:
    """Every config field with its default-preset value: the recipes' --help epilog."""
    cfg = preset("default", head)
    lines = ["config fields (key=value overrides, or a --config file), with the default preset's values and the"
             " choices or rule of each field that has one:"]  # fmt: skip
    for part in dataclasses.fields(cfg):
        obj = getattr(cfg, part.name)
        for f in dataclasses.fields(obj):
            allowed, rule = choices(type(obj), f.name), field_rule(type(obj), f.name)
            note = f"  ({' | '.join(map(str, allowed))})" if allowed else f"  ({rule})" if rule else ""
            lines.append(f"  {part.name}.{f.name} = {json.dumps(getattr(obj, f.name))}{note}")
    return "\n".join(lines)


def read_config_file(path: str) -> dict:
    """{part: {field: value}} (or flat {"part.field": value}) from a JSON or YAML file, as flat pairs."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"--config {path!r} does not exist")
    if p.suffix in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError:
            raise ValueError(f"--config {path}: reading YAML needs PyYAML (pip install pyyaml), or give JSON") from None
        try:
            data = yaml.safe_load(p.read_text())
        except yaml.YAMLError as e:
            raise ValueError(f"--config {path} is not valid YAML ({str(e).splitlines()[0]})") from None
    else:
        data = files.read_json(p)
    if not isinstance(data, dict):
        raise ValueError(f"--config {path} must hold a mapping of config parts to fields")
    flat = {}
    for key, value in data.items():
        if isinstance(value, dict) and key in {f.name for f in dataclasses.fields(RecipeConfig)}:
            flat.update({f"{key}.{k}": v for k, v in value.items()})
        else:
            flat[key] = value
    return flat


def save_resolved_config(cfg: RecipeConfig, policy_cfg: PolicyConfig) -> Path:
    """``<output_dir>/recipe_config.json``: what the run used (the policy's dims as the data set them); pass it
    back with --config to train the same way."""
    path = Path(cfg.train.output_dir) / RESOLVED_CONFIG
    path.parent.mkdir(parents=True, exist_ok=True)
    resolved = {"policy": policy_cfg.to_dict(), "train": dataclasses.asdict(cfg.train),
                "data": dataclasses.asdict(cfg.data)}  # fmt: skip
    for key in ("resume", "overwrite"):  # how this launch treated the folder, not how to train
        resolved["train"].pop(key, None)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(resolved, indent=2) + "\n")
    os.replace(tmp, path)
    return path


def parse_args(argv: list[str] | None, head: str, description: str = "") -> RecipeConfig:
    p = argparse.ArgumentParser(
        description=description or __doc__.splitlines()[0], epilog=fields_help(head),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    p.add_argument("--preset", default="default", help=f"one of {', '.join(PRESETS)} (default: default)")
    p.add_argument(
        "--config", help="a JSON or YAML file of {policy: {...}, train: {...}, data: {...}} fields applied on the "
        f"preset (flags and key=value apply on top); a run's {RESOLVED_CONFIG} is one",
    )  # fmt: skip
    p.add_argument("--head", default=head, help=f"action head (default: {head})")
    p.add_argument("--max-steps", type=int, help="optimizer steps")
    p.add_argument("--output-dir", help="checkpoints/ and logs/ go here")
    p.add_argument("--dataset", help="a LeRobot dataset folder or hub id (default: the embedded scripted demos)")
    p.add_argument("--save-every", type=int, help="checkpoint every N steps")
    p.add_argument("--seed", type=int, help="data order, training noise and initial weights")
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in --output-dir")
    p.add_argument("--overwrite", action="store_true", help="replace another run's checkpoints in --output-dir")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="any config field, e.g. train.batch_size=4")
    args = p.parse_intermixed_args(argv)  # key=value overrides before and after the flags
    cfg = preset(args.preset, args.head)
    for key, value in (read_config_file(args.config) if args.config else {}).items():
        apply_override(cfg, key, value)
    flags = {
        "train.max_steps": args.max_steps, "train.output_dir": args.output_dir, "data.dataset": args.dataset,
        "train.save_every": args.save_every, "train.seed": args.seed, "policy.seed": args.seed,
        "train.resume": args.resume or None, "train.overwrite": args.overwrite or None,
    }  # fmt: skip
    for key, value in flags.items():
        if value is not None:
            apply_override(cfg, key, value)
    for pair in args.overrides:
        if "=" not in pair:
            raise ValueError(f"override {pair!r} is not key=value")
        key, text = pair.split("=", 1)
        apply_override(cfg, key, _value(text))
    return cfg


def load_data(cfg: RecipeConfig):
    """The training set, its statistics, and the policy config completed from the data's dims.

    Returns (ChunkedDataset, stats, PolicyConfig). The embedded default is generated on first use
    (resumable; the main process generates, the others wait) and reused after.
    """
    from accelerate import PartialState

    from vla_adapter.data.chunking import ChunkedDataset
    from vla_adapter.data.generate import generate
    from vla_adapter.data.lerobot import ACTION, STATE, LeRobotDataset
    from vla_adapter.data.stats import compute_stats, discrete_values, save_stats

    data, pol = cfg.data, cfg.policy
    if data.dataset:
        root = data.dataset
        local = Path(root)
        if not local.exists() and (local.is_absolute() or root.startswith(".") or root.count("/") != 1):
            raise FileNotFoundError(f"dataset {root!r} not found (give a LeRobot dataset folder or a hub id)")
    else:
        cameras = pol.image_keys if data.suite.startswith("libero") else None  # render only what the policy reads
        root = data.embedded_path(cameras, pol.seed)
        with PartialState().main_process_first():
            generate(data.suite, data.episodes_per_task, root, tasks=data.tasks, resolution=data.resolution,
                     seed=pol.seed, fast_render=data.fast_render, progress=PartialState().is_main_process,
                     cameras=cameras, noise=data.noise, multimodal=data.multimodal)  # fmt: skip
    ds = LeRobotDataset(root)
    has_object_state = OBJECT_STATE in ds.features
    if data.append_object_state and not has_object_state:
        raise ValueError(
            f"data.append_object_state=true, but {root} has no {OBJECT_STATE!r} (only the project's generated data "
            "record it); leave it unset or set it to false"
        )
    if data.append_object_state is None:  # where the data have it
        if not has_object_state and PartialState().is_main_process:
            print(f"note: {root} has no {OBJECT_STATE!r}; training without the privileged object state")
        data = dataclasses.replace(data, append_object_state=has_object_state)
        cfg.data = data
    state_keys = policy_state_keys(data.append_object_state)
    stats, binary = compute_stats(ds, keys=[ACTION, *state_keys])
    if isinstance(root, Path) and PartialState().is_main_process:
        save_stats(stats, root)
    if data.append_object_state:  # one state vector: robot state, then the object state
        stats[STATE] = {k: stats[STATE][k] + stats[OBJECT_STATE][k] for k in stats[STATE]}
        del stats[OBJECT_STATE]
    state_dim = len(stats[STATE]["mean"])
    action_dim = len(stats[ACTION]["mean"])
    raw_dims = pol.raw_dims or {ACTION: binary[ACTION]}  # binary dims (a +-1 gripper) stay in robot units
    action_values = pol.action_values or discrete_values(ds.action)  # predictions snap to a gripper's commands
    policy_cfg = dataclasses.replace(
        pol, action_dim=action_dim, state_dim=state_dim, raw_dims=raw_dims, action_values=action_values
    )
    chunked = ChunkedDataset(ds, horizon=pol.horizon, image_keys=pol.image_keys, state_keys=state_keys)
    return chunked, stats, policy_cfg


def describe_data(dataset, cfg: RecipeConfig) -> dict:
    """What a checkpoint records of its training data (``config.json``'s ``training_data``), for the evaluator's
    defaults and warnings: the dataset, the camera resolution and render mode, whether the privileged object
    state was appended, and the starts (LIBERO init states / Meta-World positions) each task's episodes used.
    Unknown items (a published dataset's render mode or starts) are left out."""
    ds = dataset.ds
    root = Path(ds.root)
    out = {"dataset": str(cfg.data.dataset or os.path.relpath(root, PROJECT_ROOT)),
           "append_object_state": bool(cfg.data.append_object_state)}  # fmt: skip
    shapes = [ds.features[k].get("shape") for k in dataset.image_keys if k in ds.features]
    if shapes and shapes[0]:
        out["resolution"] = int(shapes[0][0])
    gen = root / "meta" / "generation.json"
    if gen.is_file():
        args = files.read_json(gen).get("args", {})
        out["suite"] = args.get("suite")
        out["generator_seed"] = int(args.get("seed", 0))  # Meta-World: the MT1 benchmark its positions come from
        if "fast_render" in args:
            out["fast_render"] = bool(args["fast_render"])
        starts: dict[str, list[int]] = {}
        for ep in ds.episodes.values():
            start = ep.get("init_state_index", ep.get("variation"))
            if start is not None:
                starts.setdefault(str(ep["task_id"]), []).append(int(start))
        out["train_starts"] = {t: sorted(set(v)) for t, v in starts.items()}
    return out


def run(cfg: RecipeConfig) -> Path:
    """config -> data -> policy -> train; returns the last checkpoint folder."""
    import torch
    from accelerate import PartialState

    from vla_adapter.data.chunking import collate
    from vla_adapter.heads import head_config
    from vla_adapter.policy import VLAPolicy
    from vla_adapter.train import (
        OutputLock,
        check_processes,
        check_resume_compatible,
        check_tracker,
        prepare_output_dir,
        train,
    )

    # cpu=True where there is no GPU: otherwise a CPU launch of several processes initializes as one.
    state = PartialState(cpu=not torch.cuda.is_available())
    check_processes(state.num_processes)  # refuse bad launches, bad head options and a mixed-up output folder
    check_tracker(cfg.train.tracker)
    pol = cfg.policy  # (dims and feature width are placeholders here: the data and backbone set them later)
    head_config(pol.head, action_dim=pol.action_dim, horizon=pol.horizon, feature_dim=64, state_dim=pol.state_dim,
                num_taps=len(pol.layers), **pol.head_options)  # fmt: skip
    resume_from = prepare_output_dir(cfg.train, is_main=False)  # all before generating or loading anything
    if resume_from is not None:  # what the data do not decide can be checked now (sizes are checked in train)
        check_resume_compatible(resume_from, pol, cfg.train, state.num_processes, names=("horizon", "head"))
    # one training per output folder: a second one is refused here, before any work (the lock is the main process's)
    with OutputLock(cfg.train.output_dir) if state.is_main_process else contextlib.nullcontext():
        start = time.perf_counter()
        dataset, stats, policy_cfg = load_data(cfg)
        policy = VLAPolicy(policy_cfg, stats=stats)
        policy.training_data = describe_data(dataset, cfg)  # saved in every checkpoint's config.json
        if state.is_main_process:
            save_resolved_config(cfg, policy_cfg)
        note = " (privileged object state appended to observation.state)" if cfg.data.append_object_state else ""
        print(f"data: {len(dataset)} frames, action {policy_cfg.action_dim}-d, state {policy_cfg.state_dim}-d{note}")
        last = train(policy, dataset, cfg.train, collate)
        print(f"recipe finished in {time.perf_counter() - start:.0f} s")
    return last


def main(head: str, argv: list[str] | None = None, description: str = "") -> int:
    """Entry point of every recipe: one-line errors, exit status 2 for bad set-ups, 1 for a failed run."""
    try:
        cfg = parse_args(argv, head, description)
        run(cfg)
    except (ValueError, FileNotFoundError, KeyError, TrainingError) as e:
        message = e.args[0] if isinstance(e, KeyError) and e.args else e  # KeyError's str() adds quotes
        print(f"error: {message}", file=sys.stderr)
        return 1 if isinstance(e, NonFiniteLoss) else 2
    return 0
