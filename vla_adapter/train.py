"""The trainer, on accelerate: one process or several (DDP; FSDP / DeepSpeed through accelerate configs).

    launch:  accelerate launch recipes/libero_flow_inn.py [--max-steps N] [key=value ...]

Reproducibility is built on one rule: the randomness of a training sample (its flow noise and time) is a
function of the run's seed and the sample's position in the global data order, and that order is a fixed
permutation per epoch. A run therefore gives the same result however its global batch is split over
processes or accumulation steps, and a resumed run continues exactly where the checkpoint stopped.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch
from tqdm.auto import tqdm

from vla_adapter import checkpoint as ckpt
from vla_adapter import files
from vla_adapter.data import feature_cache
from vla_adapter.fields import checked, non_negative, positive, validate
from vla_adapter.policy import VLAPolicy


@dataclass
class TrainConfig:
    output_dir: str = "outputs/run"  # checkpoints/ and logs/ go here
    max_steps: int = checked(300, "> 0", positive)  # optimizer steps
    batch_size: int = checked(8, "> 0", positive)  # samples per process per micro-step
    # micro-steps per optimizer step (global batch = batch_size * grad_accum * processes)
    grad_accum: int = checked(1, "> 0", positive)
    # AdamW weight decay (learning rates come from the policy's parameter groups)
    weight_decay: float = checked(0.01, ">= 0", non_negative)
    betas: tuple[float, float] = (0.9, 0.95)  # AdamW betas
    warmup_steps: int = checked(20, ">= 0", non_negative)  # linear warmup, then cosine decay to min_lr_ratio * lr
    min_lr_ratio: float = checked(0.1, "in [0, 1]", lambda v: 0 <= v <= 1)
    grad_clip: float = checked(1.0, ">= 0", non_negative)  # max global gradient norm (0 = no clipping)
    # EMA of the trainable weights (0 = off); when on, checkpoints' policy/ holds EMA
    ema_decay: float = checked(0.0, "in [0, 1)", lambda v: 0 <= v < 1)
    save_every: int = checked(100, "> 0", positive)  # checkpoint every N optimizer steps (and at the end)
    keep_last: int = checked(2, "> 0", positive)  # checkpoints kept
    log_every: int = checked(10, "> 0", positive)  # tracker logging period in steps
    seed: int = 0  # data order, training noise and initial weights
    # 'auto' = bf16 on GPUs that support it, fp32 on CPU; no fp16: its loss scaler would need saving for exact resumes
    mixed_precision: Literal["auto", "no", "bf16"] = "auto"
    tracker: Literal["tensorboard", "wandb", "none"] = "tensorboard"  # wandb when installed
    num_workers: int = 0  # DataLoader workers
    resume: bool = False  # continue from the latest checkpoint in output_dir
    overwrite: bool = False  # delete another run's checkpoints in output_dir and start over
    feature_cache: bool = True  # finetune='frozen' only: train on backbone features computed once per frame
    feature_cache_dir: str = ""  # where feature caches live ("" = <output_dir>/feature_cache); keyed, safe to share
    feature_cache_dtype: Literal["float16", "float32"] = "float16"  # storage of cached hidden states

    def __post_init__(self):
        validate(self)  # the field rules above; the cross-field one follows
        if self.resume and self.overwrite:
            raise ValueError("choose one of --resume and --overwrite")
        self.betas = tuple(self.betas)


class TrainingError(RuntimeError):
    """A run that cannot start or must stop; the message is one line for the user."""


class NonFiniteLoss(TrainingError):
    """The loss went NaN/inf: the run stopped without saving (a failed run, exit status 1, not a bad set-up)."""


class FolderInUseError(TrainingError, ValueError):
    """Another live process holds the folder's lock (a set-up error: one line, exit status 2)."""


class GlobalOrder:
    """Sample ``position`` -> dataset index: epoch e = position // n uses a fixed permutation drawn from (seed, e)."""

    def __init__(self, n: int, seed: int):
        self.n, self.seed, self._perms = n, seed, {}

    def index(self, position: int) -> int:
        epoch, offset = divmod(position, self.n)
        if epoch not in self._perms:
            self._perms = {
                epoch: torch.randperm(self.n, generator=torch.Generator().manual_seed(self.seed * 7919 + epoch))
            }
        return int(self._perms[epoch][offset])


def micro_positions(step: int, micro: int, cfg: TrainConfig, rank: int, world: int) -> range:
    """Global positions of the samples that process ``rank`` uses at micro-step ``micro`` of optimizer ``step``."""
    start = step * cfg.batch_size * cfg.grad_accum * world + (micro * world + rank) * cfg.batch_size
    return range(start, start + cfg.batch_size)


class RankBatches(torch.utils.data.Sampler):
    """The dataset indices this process reads, one list per micro-step, from ``start_step`` to the end."""

    def __init__(self, order: GlobalOrder, cfg: TrainConfig, rank: int, world: int, start_step: int):
        self.order, self.cfg, self.rank, self.world, self.start = order, cfg, rank, world, start_step

    def __len__(self) -> int:
        return (self.cfg.max_steps - self.start) * self.cfg.grad_accum

    def __iter__(self):
        for step in range(self.start, self.cfg.max_steps):
            for micro in range(self.cfg.grad_accum):
                yield [self.order.index(p) for p in micro_positions(step, micro, self.cfg, self.rank, self.world)]


def sample_randomness(head, positions: range, seed: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    """Flow noise (B, H, A) and time (B,) of each sample, a function of (seed, position) only.

    The global CPU generator, forked and restored, rather than a torch.Generator passed to the head: the Beta
    time schedules sample through torch.distributions, which take no generator (inference takes one)."""
    noises, times = [], []
    for p in positions:
        with torch.random.fork_rng(devices=[]):  # only the CPU generator is touched, and restored after
            torch.default_generator.manual_seed((seed * 0x9E3779B97F4A7C15 + p) % 2**63)  # no collisions in range
            noise, t = head.draw_noise_and_time(1)
        noises.append(noise)
        times.append(t)
    return torch.cat(noises).to(device), torch.cat(times).to(device)


def fused_adamw(accelerator) -> bool | None:
    """True (AdamW's fused kernel, all tensors in one pass) where the launch keeps plain parameters on CPU or CUDA
    (one process or DDP); else None, torch's own choice (False would force the slowest, per-tensor path).
    Measured with a ~1.2 M-parameter CPU head (116 tensors) at batch 32: a training step of 95-100 ms against
    113-116 ms with torch's default; the weights differ in rounding only. A resumed run keeps the setting its
    checkpoint's optimizer groups record."""
    plain = accelerator.distributed_type.value in ("NO", "MULTI_CPU", "MULTI_GPU")
    return True if plain and accelerator.device.type in ("cpu", "cuda") else None


def lr_lambda(cfg: TrainConfig):
    def f(step: int) -> float:
        if step < cfg.warmup_steps:
            return (step + 1) / cfg.warmup_steps
        progress = (step - cfg.warmup_steps) / max(1, cfg.max_steps - cfg.warmup_steps)
        return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))

    return f


def check_processes(world: int) -> None:
    """One line, before any heavy work, when the launch asks for more processes than the machine has."""
    available = torch.cuda.device_count() if torch.cuda.is_available() else (os.cpu_count() or 1)
    if world > available:
        what = "GPUs" if torch.cuda.is_available() else "CPU cores"
        raise TrainingError(f"accelerate asks for {world} processes but this machine has {available} {what}")


def check_tracker(tracker: str) -> None:
    """One line, before any heavy work, when the tracker's package is missing (accelerate would train without
    logging at all)."""
    import importlib.util

    package = {"tensorboard": "tensorboard", "wandb": "wandb"}.get(tracker)
    if package and importlib.util.find_spec(package) is None:
        raise TrainingError(
            f"train.tracker={tracker} needs the {package} package: pip install {package} "
            "(or train.tracker=tensorboard / none)"
        )


REPLACED = ".replaced"  # in output_dir: the run an --overwrite replaces, kept until the new run's first checkpoint


def prepare_output_dir(cfg: TrainConfig, is_main: bool) -> Path | None:
    """Refuses to mix runs; returns the checkpoint to resume from (or None). Runs before any training.

    ``--overwrite`` moves the old run's checkpoints and logs aside (``<output_dir>/.replaced/``) and the first
    checkpoint of the new run deletes them; a new run that fails or is killed before that gives them back at the
    next start, so a failed overwrite loses nothing."""
    out = Path(cfg.output_dir)
    try:
        files.check_writable_folder(out, "--output-dir")
    except ValueError as e:
        raise TrainingError(str(e)) from None
    root, aside = out / "checkpoints", out / REPLACED
    if is_main and not ckpt.checkpoint_dirs(root) and ckpt.checkpoint_dirs(aside / "checkpoints"):
        for name in ("checkpoints", "logs"):
            if (aside / name).exists():
                shutil.rmtree(out / name, ignore_errors=True)
                os.replace(aside / name, out / name)
        shutil.rmtree(aside, ignore_errors=True)
        print(f"{out}: restored the run that an unfinished --overwrite had moved aside")
    existing = ckpt.checkpoint_dirs(root) or ckpt.checkpoint_dirs(aside / "checkpoints")
    if cfg.resume:
        if not existing:
            raise TrainingError(f"--resume: no checkpoint in {root}; run without --resume to start")
        skipped = []
        for found in reversed(existing):  # the newest intact one (a damaged file is passed over, with a warning)
            why = ckpt.damage(root / found.name)
            if why is None:
                if skipped and is_main:
                    print(f"warning: --resume skipped damaged {'; '.join(skipped)}; resuming {found.name}")
                return root / found.name
            skipped.append(f"{found.name} ({why})")
        raise TrainingError(f"--resume: every checkpoint in {root} is damaged: {'; '.join(skipped)}")
    if existing and not cfg.overwrite:
        raise TrainingError(
            f"{cfg.output_dir} holds another run's checkpoints ({existing[-1].name}); pass --resume to continue it "
            "or --overwrite to start over"
        )
    if existing and is_main:
        shutil.rmtree(aside, ignore_errors=True)
        aside.mkdir(parents=True)
        for name in ("checkpoints", "logs"):
            if (out / name).exists():
                os.replace(out / name, aside / name)
    return None


def drop_replaced(cfg: TrainConfig) -> None:
    """The new run has a checkpoint: the run an --overwrite moved aside goes."""
    shutil.rmtree(Path(cfg.output_dir) / REPLACED, ignore_errors=True)


class OutputLock:
    """``<output_dir>/.lock`` (the owner's pid) for the main process: a second training (or evaluation, ``job``)
    on the same folder is refused in one line; a lock left by a dead process is taken over."""

    def __init__(self, output_dir: str | Path, job: str = "training", option: str = "--output-dir"):
        self.path = Path(output_dir) / ".lock"
        self.job, self.option = job, option  # named in the refusal

    def __enter__(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                try:
                    pid = int(self.path.read_text().strip() or 0)
                except (OSError, ValueError):
                    pid = 0
                if pid and _alive(pid):
                    raise FolderInUseError(
                        f"{self.path.parent} is in use by another {self.job} (pid {pid}); wait for it or use another "
                        f"{self.option}"
                    ) from None
                self.path.unlink(missing_ok=True)  # stale: its process is gone
                continue
            with os.fdopen(fd, "w") as f:
                f.write(str(os.getpid()))
            return self
        raise TrainingError(f"could not take {self.path}; remove it if no {self.job} uses {self.path.parent}")

    def __exit__(self, *exc):
        self.path.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


RESUME_FIXED = ("head_lr", "backbone_lr", "weight_decay", "betas", "warmup_steps", "min_lr_ratio", "grad_clip",
                "ema_decay")  # fmt: skip


def check_resume_compatible(
    resume_from: Path, pcfg, cfg: TrainConfig, world: int, names=("action_dim", "state_dim", "horizon", "head")
) -> dict:
    """One-line TrainingError where ``resume_from`` cannot be continued with these settings (``pcfg``: the
    PolicyConfig; the recipes call it with ``names`` the data do not set before anything is built)."""
    state = ckpt.read_json(resume_from / "state.json")
    saved = state["policy"]
    for name in names:
        ours = getattr(pcfg, name)
        if saved[name] != ours:
            raise TrainingError(f"{resume_from} was trained with {name}={saved[name]!r} but this run has {ours!r}")
    global_batch = cfg.batch_size * cfg.grad_accum * world
    if state["global_batch"] != global_batch:
        raise TrainingError(f"{resume_from} used global batch {state['global_batch']}, this run {global_batch}")
    if bool(state["train"]["ema_decay"]) != bool(cfg.ema_decay):
        raise TrainingError(
            f"{resume_from} was trained with ema_decay={state['train']['ema_decay']}; resume with EMA "
            f"{'on' if state['train']['ema_decay'] else 'off'} as well"
        )
    # The optimizer and scheduler states carry these (a resumed AdamW keeps its groups' learning rates): a changed
    # value would be recorded but not applied. max_steps may change (the cosine schedule then stretches).
    ours = {**dataclasses.asdict(cfg), "head_lr": pcfg.head_lr, "backbone_lr": pcfg.backbone_lr}
    theirs = {**state["train"], "head_lr": saved.get("head_lr"), "backbone_lr": saved.get("backbone_lr")}
    changed = [
        f"{k} {theirs[k]!r} -> {ours[k]!r}"
        for k in RESUME_FIXED
        if k in theirs and json.loads(json.dumps(theirs[k])) != json.loads(json.dumps(ours[k]))
    ]
    if changed:
        raise TrainingError(
            f"{resume_from} was trained with other optimizer settings ({', '.join(changed)}); resume with the "
            "run's own, or start a new --output-dir"
        )
    return state


def make_accelerator(cfg: TrainConfig, policy: VLAPolicy):
    """The run's Accelerator: CPU without CUDA, bf16 where ``mixed_precision='auto'`` finds it, the tracker."""
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs

    mp = cfg.mixed_precision
    if mp == "auto":
        mp = "bf16" if torch.cuda.is_available() and torch.cuda.is_bf16_supported() else "no"
    return Accelerator(
        cpu=not torch.cuda.is_available(),
        mixed_precision=mp,
        log_with=None if cfg.tracker == "none" else cfg.tracker,
        project_dir=str(Path(cfg.output_dir) / "logs"),
        # A trained backbone has parameters off the loss path (an untied LM head, layers past the deepest
        # tap): DDP must not wait for their gradients.
        kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=policy.config.finetune != "frozen")],
    )


def init_state(policy: VLAPolicy, cfg: TrainConfig, accelerator, resume_from: Path | None, saved: dict | None):
    """AdamW over the policy's parameter groups, the warmup + cosine schedule and the EMA copy of the trainable
    weights; from ``resume_from`` (its ``state.json`` read as ``saved``) all of them, the weights and this
    process's RNG states are restored, so the run continues exactly."""
    optimizer = torch.optim.AdamW(
        policy.get_optim_params(), betas=cfg.betas, weight_decay=cfg.weight_decay, fused=fused_adamw(accelerator)
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda(cfg))
    trained = [(n, p) for n, p in policy.named_parameters() if p.requires_grad]
    ema = {n: p.detach().clone().float() for n, p in trained} if cfg.ema_decay else None
    state = ckpt.TrainState(optimizer, scheduler, ema)
    if resume_from is not None:
        ckpt.restore_training(resume_from, policy, state, saved, accelerator.process_index)
    return state


def train_step(model, batches, state, cfg: TrainConfig, accelerator, latest: Path | None) -> dict[str, float]:
    """One optimizer step on ``cfg.grad_accum`` micro-batches drawn from ``batches``; advances ``state`` (optimizer,
    schedule, EMA, step) and returns the loss terms averaged over the micro-batches, with the gradient norm.
    Raises NonFiniteLoss / TrainingError (naming ``latest``, the last good checkpoint) before a bad update."""
    step, rank, world = state.step, accelerator.process_index, accelerator.num_processes
    unwrapped: VLAPolicy = accelerator.unwrap_model(model)
    parts: dict[str, float] = {}
    for micro in range(cfg.grad_accum):
        batch = next(batches)
        positions = micro_positions(step, micro, cfg, rank, world)
        noise, t = sample_randomness(unwrapped.head, positions, cfg.seed, accelerator.device)
        sync = micro == cfg.grad_accum - 1
        with accelerator.no_sync(model) if not sync else contextlib.nullcontext(), accelerator.autocast():
            out = model(batch, noise=noise, time=t)
            loss = out["loss"]
            # every rank learns if any rank's loss is bad ("sum": accelerate's reduce knows sum, mean, max)
            bad = accelerator.reduce((~torch.isfinite(loss.detach())).float().reshape(1), "sum")
            if bad.item() > 0:
                raise NonFiniteLoss(
                    f"non-finite loss ({loss.item()}) at step {step}; stopped without saving. "
                    f"Last good checkpoint: {latest if latest else 'none'}"
                )
            accelerator.backward(loss / cfg.grad_accum)
        for k, v in out.items():
            parts[k] = parts.get(k, 0.0) + v.detach().float().item() / cfg.grad_accum
    if cfg.grad_clip > 0:
        norm = accelerator.clip_grad_norm_(model.parameters(), cfg.grad_clip)  # None under DeepSpeed
        if norm is not None:
            parts["grad_norm"] = float(norm)  # the same on every rank (gradients are synchronized)
            if not math.isfinite(parts["grad_norm"]):
                raise TrainingError(
                    f"non-finite gradient norm at step {step}; stopped without saving. "
                    f"Last good checkpoint: {latest if latest else 'none'}"
                )
    state.optimizer.step()
    state.scheduler.step()
    state.optimizer.zero_grad(set_to_none=True)
    if state.ema is not None:
        _ema_update(state.ema, unwrapped, cfg.ema_decay)
    state.step = step + 1
    return parts


def train(policy: VLAPolicy, dataset, cfg: TrainConfig, collate_fn, *, accelerator=None) -> Path:
    """Trains ``policy`` on ``dataset`` (map-style; items collated by ``collate_fn`` into VLAPolicy batches).

    Returns the last checkpoint's folder. Raises TrainingError (one line) on bad set-ups and non-finite losses.
    """
    from accelerate.utils import set_seed

    check_tracker(cfg.tracker)
    accelerator = accelerator or make_accelerator(cfg, policy)
    world, rank, is_main = accelerator.num_processes, accelerator.process_index, accelerator.is_main_process
    check_processes(world)
    if len(dataset) == 0:
        raise TrainingError("the dataset has no samples")
    resume_from = prepare_output_dir(cfg, is_main)
    accelerator.wait_for_everyone()
    root = Path(cfg.output_dir) / "checkpoints"
    set_seed(cfg.seed + rank)

    saved = check_resume_compatible(resume_from, policy.config, cfg, world) if resume_from else None
    if cfg.ema_decay and accelerator.distributed_type.value in ("FSDP", "DEEPSPEED"):
        raise TrainingError("train.ema_decay is supported with DDP and one process, not with FSDP or DeepSpeed")
    state = init_state(policy, cfg, accelerator, resume_from, saved)
    start_step = state.step

    model, state.optimizer = accelerator.prepare(policy, state.optimizer)
    data_rng = torch.Generator().manual_seed(cfg.seed)  # the loader's own: iter() draws nothing from the global RNG
    unwrapped: VLAPolicy = accelerator.unwrap_model(model)
    if unwrapped.config.finetune == "frozen" and cfg.feature_cache:  # the head trains on stored features
        dataset, collate_fn = feature_cache.training_data(unwrapped, dataset, collate_fn, cfg, accelerator)
    order = GlobalOrder(len(dataset), cfg.seed)
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_sampler=RankBatches(order, cfg, rank, world, start_step),
        collate_fn=collate_fn,
        num_workers=cfg.num_workers,
        generator=data_rng,
    )
    global_batch = cfg.batch_size * cfg.grad_accum * world
    if cfg.tracker != "none":
        accelerator.init_trackers(
            "vla_adapter", config=_flat({"train": dataclasses.asdict(cfg), "policy": unwrapped.config.to_dict()})
        )
    if is_main:
        print(
            f"training {unwrapped.config.head} head: {world} process(es), global batch {global_batch} "
            f"({cfg.batch_size} x {cfg.grad_accum} accumulation x {world}), steps {start_step} -> {cfg.max_steps}"
        )

    def save(step: int, last_loss: float) -> Path:
        path = ckpt.save_training(
            root, step, last_loss, accelerator=accelerator, model=model, state=state,
            train_config=dataclasses.asdict(cfg), global_batch=global_batch, keep_last=cfg.keep_last,
        )  # fmt: skip
        if is_main:
            drop_replaced(cfg)
        accelerator.wait_for_everyone()
        return path

    model.train()
    bar = tqdm(total=cfg.max_steps, initial=start_step, disable=not is_main, desc="train", dynamic_ncols=True)
    batches = iter(loader)
    last = latest = resume_from
    t0, loss_value = time.perf_counter(), float("nan")
    while state.step < cfg.max_steps:
        parts = train_step(model, batches, state, cfg, accelerator, latest)
        loss_value = accelerator.reduce(torch.tensor([parts["loss"]], device=accelerator.device), "mean").item()
        done = state.step
        rate = (done - start_step) / (time.perf_counter() - t0)
        lr = state.scheduler.get_last_lr()[-1]
        bar.set_postfix(loss=f"{loss_value:.4f}", lr=f"{lr:.2e}", steps_per_s=f"{rate:.2f}")
        bar.update(1)
        if cfg.tracker != "none" and (done % cfg.log_every == 0 or done == cfg.max_steps):
            accelerator.log(
                {
                    **{f"train/{k}": v for k, v in parts.items()},
                    "train/loss": loss_value,
                    "train/lr": lr,
                    "train/global_batch": global_batch,
                },
                step=done,
            )
        if is_main and (done % cfg.log_every == 0 or done == cfg.max_steps):
            log_loss(Path(cfg.output_dir) / "logs", done, loss_value, lr)
        if done % cfg.save_every == 0 or done == cfg.max_steps:
            latest = last = save(done, loss_value)
    bar.close()
    if is_main and not start_step >= cfg.max_steps:
        plot_loss(Path(cfg.output_dir) / "logs")
    if cfg.tracker != "none":
        accelerator.end_training()
    finished_before = start_step >= cfg.max_steps  # resumed a run that had already reached max_steps
    if is_main:
        done_text = f"already trained to step {start_step}" if finished_before else f"final loss {loss_value:.4f}"
        print(f"{done_text}; checkpoint: {last / 'policy'}; logs: {Path(cfg.output_dir) / 'logs'}")
    return last


LOSS_FILE, LOSS_PLOT = "loss.csv", "loss.png"


def log_loss(logs: Path, step: int, loss: float, lr: float) -> None:
    """One line of ``logs/loss.csv`` (step, loss, lr), whatever the tracker; a resumed run appends."""
    logs.mkdir(parents=True, exist_ok=True)
    path = logs / LOSS_FILE
    new = not path.is_file()
    with path.open("a") as f:
        f.write(("step,loss,lr\n" if new else "") + f"{step},{loss:.6g},{lr:.6g}\n")


def plot_loss(logs: Path) -> Path | None:
    """``logs/loss.png`` from ``logs/loss.csv`` (the last value logged for a step wins: a run killed and resumed
    logs its steps after the checkpoint twice)."""
    path = logs / LOSS_FILE
    if not path.is_file():
        return None
    points = {}
    for line in path.read_text().splitlines()[1:]:
        parts = line.split(",")
        if len(parts) == 3:
            points[int(parts[0])] = float(parts[1])
    if not points:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = sorted(points)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(steps, [points[s] for s in steps])
    ax.set(xlabel="optimizer step", ylabel="training loss", yscale="log", title="training loss")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    out = logs / LOSS_PLOT
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


@torch.no_grad()
def _ema_update(ema: dict[str, torch.Tensor], model, decay: float) -> None:
    for name, p in model.named_parameters():
        if name in ema:
            ema[name].mul_(decay).add_(p.detach().float(), alpha=1 - decay)


def _flat(d: dict, prefix: str = "") -> dict:
    """Nested config -> flat {a.b: scalar} for trackers (lists and dicts become strings)."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v and all(isinstance(x, str) for x in v):
            out.update(_flat(v, key + "."))
        elif isinstance(v, (int, float, str, bool)):
            out[key] = v
        else:
            out[key] = str(v)
    return out
