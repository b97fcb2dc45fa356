"""Closed-loop evaluation of a checkpoint in LIBERO or Meta-World, at several inference step counts.

    cfg = EvalConfig(tasks=[0, 1], episodes_per_task=10, steps=[1, 2, 4, 10], out_dir="eval/flow_inn")
    evaluate("outputs/libero_flow_inn/checkpoints/step-003000/policy", "libero_object", cfg)
    rows = summarize("eval/flow_inn"); write_tables(rows, "eval/flow_inn")   # vla_adapter.results

Protocol (the constants live in ``envs/libero.py`` and ``envs/metaworld.py``):

- LIBERO: episode i starts from the benchmark's init state i (``LiberoEnv.reset`` runs the 10 no-op
  settling steps), at most ``SUITE_MAX_STEPS[suite]`` policy steps after them, success = the benchmark's
  ``_check_success()`` (returned by the env's step as ``done``).
- Meta-World (``metaworld:<task>[,<task>...]``): episode i uses the MT1 benchmark's positions i mod 50
  drawn with ``seed``, at most 500 steps (``max_path_length``), success = ``info["success"]``.
  IMPORTANT: the generator draws its positions the same way (attempt k -> positions k mod 50, with the
  policy's seed), so with the same seed the evaluation positions overlap the training ones.
- Every episode: ``policy.reset()``, then ``policy.select_action(obs, num_steps=N)`` every step (the heads' noise
  from a generator seeded with ``episode_seed(seed, episode)``), so
  ``n_action_steps`` actions of each predicted chunk are executed; it stops at success or max steps.
  ``max_steps`` overrides the suite's limit (for tests and quick runs); it is recorded per episode.

The observation the policy sees is built as the training data stored it, by ``policy_observation``: the
wrappers' images (same rotation/flip) at ``resolution`` (IMPORTANT: the *dataset's* camera resolution, not
``PolicyConfig.image_size``, which the processor resizes to; a checkpoint the recipes trained records it in
``config.json``'s ``training_data`` and that is the default), and the robot state with the privileged
``observation.environment_state`` appended when the checkpoint was trained that way, which is read from its
``state_dim`` (8 -> robot state only, 8 + 20 -> appended; Meta-World 39). Cameras are rendered only on the
steps whose observation the policy reads (chunk boundaries), unless a video is recorded.

Output: ``out_dir/episodes.jsonl``, one JSON line per episode (appended and fsynced line by line); a rerun
with the same ``out_dir`` skips the episodes already there. An exception inside an episode (simulator
instability, a non-finite action) records the episode as a failure with the error, and the run goes on.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vla_adapter import files
from vla_adapter.envs import episode_seed, parse_suite, rollout
from vla_adapter.fields import at_least_one, checked, non_negative, validate

EPISODES_FILE = "episodes.jsonl"
SETTINGS_FILE = "eval_settings.json"  # what every episode of an output folder shares: checkpoint digest, settings


# ---------------------------------------------------------------- the shared observation transform
def state_layout(suite_kind: str, state_dim: int) -> bool:
    """Whether the checkpoint's state is robot state + object state (True) or robot state only (False)."""
    from vla_adapter.envs import libero, metaworld

    if suite_kind == "libero":
        sizes = {libero.STATE_DIM: False, libero.STATE_DIM + len(libero.ENVIRONMENT_STATE_NAMES): True}
    else:
        sizes = {metaworld.STATE_DIM: False}
    if state_dim not in sizes:
        old = suite_kind == "libero" and state_dim == libero.STATE_DIM + 14
        raise ValueError(
            f"checkpoint state_dim {state_dim} matches no {suite_kind} state layout (expected one of {sorted(sizes)})"
            + ("; 8 + 14 is the object state before it gained hand-relative positions: retrain" if old else "")
        )
    return sizes[state_dim]


def policy_observation(obs: dict, env, image_keys: list[str], append_object_state: bool) -> dict:
    """A wrapper's observation (numpy, the dataset's keys) -> the policy's batch of one:
    images uint8 (1, H, W, 3), ``observation.state`` (1, S) float32, ``task`` [str]."""
    import torch

    from vla_adapter.data.chunking import OBJECT_STATE, state_keys

    parts = {**obs, OBJECT_STATE: env.environment_state()} if append_object_state else obs
    state = np.concatenate([parts[k] for k in state_keys(append_object_state)])  # as training stacks it
    batch = {k: torch.from_numpy(np.ascontiguousarray(obs[k]))[None] for k in image_keys}
    batch["observation.state"] = torch.from_numpy(state.astype(np.float32))[None]
    batch["task"] = [obs["task"]]
    return batch


# ---------------------------------------------------------------- suites and envs
def parse_eval_suite(suite: str, tasks: list[int] | None) -> tuple[str, list]:
    """('libero', [task ids]) or ('metaworld', [task names]); one-line errors before any heavy work."""
    return parse_suite(suite, tasks)


def _make_env(kind: str, suite: str, task, resolution: int, seed: int, fast_render: bool, cameras: list[str]):
    if kind == "libero":  # renders only the cameras the policy reads
        from vla_adapter.envs.libero import LiberoEnv

        return LiberoEnv(suite, task, resolution, fast_render=fast_render, cameras=cameras)
    from vla_adapter.envs.metaworld import MetaWorldEnv

    return MetaWorldEnv(task, seed=seed, resolution=resolution or None, fast_render=fast_render)


def _as_trained(
    data: dict, kind: str, tasks: list, resolution, fast_render, episodes: range, seed: int = 0
) -> tuple[int, bool]:
    """The camera resolution and render mode to evaluate with: the training data's (as the checkpoint records
    them) where not given (64 px, fast render when unrecorded); a one-line warning where a given one differs,
    and where an episode starts where the training data did (not held out). Meta-World positions come from
    the MT1 benchmark of a seed: demonstrations generated with another seed than ``seed`` share none."""
    for name, given in (("resolution", resolution), ("fast_render", fast_render)):
        if given is not None and name in data and given != data[name]:
            print(f"warning: the checkpoint was trained on data with {name}={data[name]!r}; evaluating with "
                  f"{given!r}", file=sys.stderr)  # fmt: skip
    resolution = data.get("resolution", 64) if resolution is None else resolution
    fast_render = data.get("fast_render", True) if fast_render is None else fast_render
    other_positions = kind == "metaworld" and data.get("generator_seed", 0) != seed
    for task in [] if other_positions else tasks:
        used = set(data.get("train_starts", {}).get(str(task), []))
        seen = [i for i in episodes if (i % 50 if kind == "metaworld" else i) in used]
        if seen:
            print(f"warning: episodes {seen} of task {task} start where the training data did: not held out (pass "
                  f"--first-episode past {max(used)})", file=sys.stderr)  # fmt: skip
    return resolution, fast_render


# ---------------------------------------------------------------- records
def portable_path(path: str | Path) -> str:
    """The checkpoint as recorded: relative to the working folder when inside it (results files get committed
    and shared; no machine's absolute path in them), else absolute."""
    path = Path(path).resolve()
    rel = os.path.relpath(path, Path.cwd().resolve())
    return str(path) if rel.startswith("..") else rel


def _key(rec: dict) -> tuple:
    """One episode of an output folder (whose checkpoint and settings are fixed by its eval_settings.json)."""
    return rec["suite"], str(rec["task"]), rec["episode"], rec["num_steps"], rec["seed"]


def checkpoint_digest(ckpt: str | Path) -> str:
    """The checkpoint's identity: sha256 (first 16 hex digits) of its files' relative names and bytes, so a
    folder's results name what was evaluated wherever the checkpoint lies and whatever it is called."""
    root, h = Path(ckpt), hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        h.update(path.relative_to(root).as_posix().encode() + b"\0")
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 22), b""):
                h.update(block)
    return h.hexdigest()[:16]


def settings_diff(old: dict, new: dict) -> str:
    """The settings of ``new`` that ``old`` records otherwise, as "k old here, new now; ..." ("" when none)."""
    return "; ".join(f"{k} {old.get(k)!r} here, {v!r} now" for k, v in new.items() if old.get(k) != v)


def check_settings(out: Path, settings: dict) -> None:
    """One-line refusal when ``out`` holds episodes of another checkpoint or other settings (nothing written);
    else records the settings (first use of the folder)."""
    path = out / SETTINGS_FILE
    if path.is_file():
        diff = settings_diff(files.read_json(path), settings)
        if diff:
            raise ValueError(f"{out} holds episodes of other settings ({diff}); pass another --out, or delete it")
        return
    if (out / EPISODES_FILE).is_file() and (out / EPISODES_FILE).stat().st_size:
        raise ValueError(
            f"{out} holds episodes without {SETTINGS_FILE} (an older vla_adapter): their checkpoint and settings "
            "are unknown; pass another --out, or delete it"
        )
    out.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(settings, indent=2) + "\n")
    os.replace(tmp, path)


def read_episodes(out_dir: str | Path) -> list[dict]:
    """The records of ``out_dir/episodes.jsonl``, one per episode (a rerun's record of an episode replaces an
    earlier one, e.g. a retried error); a torn last line (an interrupted write) is dropped."""
    path = Path(out_dir) / EPISODES_FILE
    if not path.is_file():
        return []
    text = path.read_text()
    if text and not text.endswith("\n"):  # interrupted mid-line: cut the torn tail so appends stay valid
        text = text[: text.rfind("\n") + 1]
        # IMPORTANT: truncate in place, never rewrite: a kill during a rewrite would leave an empty file
        with path.open("r+b") as f:
            f.truncate(len(text.encode()))
    latest = {}
    for line in text.splitlines():
        if line.strip():
            rec = json.loads(line)
            latest.pop(_key(rec), None)  # re-inserted: the order is that of each episode's last record
            latest[_key(rec)] = rec
    return list(latest.values())


def _append(path: Path, rec: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(rec) + "\n")  # one write per line
        f.flush()
        os.fsync(f.fileno())


# ---------------------------------------------------------------- one episode
def run_episode(policy, env, episode: int, num_steps: int, max_steps: int, append_object_state: bool,
                video_frames: list | None = None, generator=None) -> dict:  # fmt: skip
    """One closed-loop episode through ``envs.rollout``: {success, env_steps, sim_steps, policy_ms_per_chunk}.
    ``generator``: the heads' noise (the evaluator seeds one per episode; None: the global RNG)."""
    import torch

    cfg = policy.config
    policy.reset()
    chunk_ms: list[float] = []
    backbone_ms: list[float] = []
    batch = None

    def act(obs: dict, step: int) -> np.ndarray:
        nonlocal batch
        if step % cfg.n_action_steps == 0:  # the queue is empty: the policy reads this observation
            batch = policy_observation(obs, env, cfg.image_keys, append_object_state)
            timing: dict = {}
            t0 = time.perf_counter()
            with torch.no_grad():
                action = policy.select_action(batch, num_steps=num_steps, generator=generator, timing=timing)
            chunk_ms.append((time.perf_counter() - t0) * 1e3)
            backbone_ms.append(timing.get("backbone_ms", float("nan")))
        else:
            action = policy.select_action(batch, num_steps=num_steps)  # popped from the queue; batch unused
        action = action[0].float().cpu().numpy()
        if not np.isfinite(action).all():
            raise ValueError(f"policy returned a non-finite action at step {step}: {action.tolist()}")
        return action

    def record(obs: dict, action: np.ndarray) -> None:
        video_frames.append([obs[k] for k in cfg.image_keys])

    # LIBERO: init state `episode` + the settling steps; Meta-World: positions mod 50. Cameras are rendered
    # where the policy reads the observation (chunk boundaries), or every step for a video.
    success, steps = rollout(
        env, act, episode, max_steps, on_step=None if video_frames is None else record,
        render_at=lambda step: video_frames is not None or step % cfg.n_action_steps == 0,
    )  # fmt: skip
    # a detour task: the side it passed the column on, and whether it entered it
    side = {"side": env.passed_side, "entered": bool(env.failed)} if hasattr(env, "passed_side") else {}
    return {
        "success": bool(success),
        **side,
        "env_steps": steps,
        "sim_steps": env.elapsed_steps,
        "policy_ms_per_chunk": [round(ms, 3) for ms in chunk_ms],
        "backbone_ms_per_chunk": [round(ms, 3) for ms in backbone_ms],
    }


# ---------------------------------------------------------------- the evaluator
@dataclass
class EvalConfig:
    """What an evaluation runs, besides the policy and the suite (``vla-adapter eval``'s flags)."""

    tasks: list[int] | None = None  # LIBERO task ids, or indices into the Meta-World list; None = all
    episodes_per_task: int = checked(1, ">= 1", at_least_one)  # per task and step count
    # inference step counts (a repeated one runs once)
    steps: list[int] = checked(rule="positive integers", ok=lambda v: bool(v) and min(v) >= 1,
                               factory=lambda: [1, 2, 4, 10])  # fmt: skip
    out_dir: str = "eval/out"  # episodes.jsonl (appended; a rerun skips the episodes already there)
    seed: int = 0  # the heads' noise per episode (episode_seed); Meta-World's benchmark positions
    # episodes first_episode.. (LIBERO init states / Meta-World positions): past the training set's = held out
    first_episode: int = checked(0, ">= 0", non_negative)
    max_steps: int | None = checked(None, ">= 1", lambda v: v is None or v >= 1)  # None = the suite's limit
    # the dataset's camera resolution and render mode; None = what the checkpoint records of its training data
    # (64 and fast where it records nothing); a value that differs gets a warning
    resolution: int | None = checked(None, ">= 0 (0 = no camera, Meta-World)", lambda v: v is None or v >= 0)
    fast_render: bool | None = None
    # also out_dir/videos/<task>_s<N>_e<i>_<success|failure>_<steps>steps.mp4 (H.264 at the env's control rate)
    # of the policy's cameras side by side, every step rendered (the policy still reads only the chunk
    # boundaries' observations, so its actions are the same)
    video: bool = False
    device: str = "cpu"  # the policy's (a served policy's is the server's)
    trust_remote_code: bool = False  # see VLAPolicy.from_pretrained (never taken from the checkpoint's files)
    progress: bool = True  # a progress bar

    def __post_init__(self):
        self.steps = list(dict.fromkeys(int(s) for s in self.steps))
        validate(self)


def evaluate(
    checkpoint_dir: str | Path | None, suite: str, cfg: EvalConfig | None = None, *, policy_server: str | None = None
) -> list[dict]:
    """Runs every (task, num_steps, episode) of ``cfg`` not yet in ``cfg.out_dir/episodes.jsonl``; returns all
    its records. Episodes that start where the training data did get a warning.
    ``policy_server``: instead of ``checkpoint_dir``, a policy served by ``vla-adapter serve`` (``ws://host:port``),
    run through the same loop (its checkpoint digest comes from the server; ``device`` is the server's).
    """
    import torch

    from vla_adapter.policy import VLAPolicy
    from vla_adapter.train import OutputLock

    cfg = cfg or EvalConfig()
    tasks, episodes_per_task, steps, seed, video = cfg.tasks, cfg.episodes_per_task, cfg.steps, cfg.seed, cfg.video
    max_steps, first_episode, out_dir = cfg.max_steps, cfg.first_episode, cfg.out_dir
    from vla_adapter.bench import check_device

    check_device(cfg.device)
    if (checkpoint_dir is None) == (policy_server is None):
        raise ValueError("give one of a checkpoint and a policy server")
    if policy_server is None:
        from vla_adapter.hub import resolve_checkpoint

        checkpoint_dir = resolve_checkpoint(checkpoint_dir)  # a folder, or a hub id's cached snapshot
    kind, task_list = parse_eval_suite(suite, tasks)
    task_list = list(dict.fromkeys(task_list))  # a repeated task is run once
    files.check_writable_folder(out_dir, "--out")  # before the policy loads
    if policy_server is None:
        ckpt = Path(checkpoint_dir)
        policy = VLAPolicy.from_pretrained(ckpt, device=cfg.device, trust_remote_code=cfg.trust_remote_code).eval()
        digest, source = checkpoint_digest(ckpt), portable_path(ckpt)
    else:
        from vla_adapter.serve import RemotePolicy

        policy = RemotePolicy(policy_server)
        digest, source = policy.metadata.get("checkpoint_sha256", "unknown"), policy_server
    policy_cfg = policy.config
    policy_device = "cpu" if policy_server is not None else policy.device
    resolution, fast_render = _as_trained(policy.training_data, kind, task_list, cfg.resolution, cfg.fast_render,
                                          range(first_episode, first_episode + episodes_per_task), seed)  # fmt: skip
    append = state_layout(kind, policy_cfg.state_dim)
    from vla_adapter.envs import libero, metaworld

    env_action_dim = libero.ACTION_DIM if kind == "libero" else metaworld.ACTION_DIM
    if policy_cfg.action_dim != env_action_dim:
        raise ValueError(f"checkpoint action_dim {policy_cfg.action_dim} differs from {suite}'s {env_action_dim}")
    camera_keys = list(libero.CAMERAS) if kind == "libero" else ([metaworld.CAMERA_KEY] if resolution else [])
    missing = [k for k in policy_cfg.image_keys if k not in camera_keys]
    if missing:
        raise ValueError(f"checkpoint reads cameras {missing} that {suite} at resolution {resolution} does not have")

    out = Path(out_dir)
    settings = {"checkpoint_sha256": digest, "head": policy_cfg.head, "seed": seed, "resolution": resolution,
                "fast_render": fast_render, "max_steps": max_steps, "device": str(cfg.device)}  # fmt: skip
    check_settings(out, settings)
    with OutputLock(out, job="evaluation", option="--out"):  # one evaluation per folder at a time
        path = out / EPISODES_FILE
        records = read_episodes(out)
        done = {_key(r) for r in records if r.get("error") is None}  # errored episodes are run again
        base = {"checkpoint": source, "checkpoint_sha256": digest, "suite": suite, "head": policy_cfg.head,
                "seed": seed}  # fmt: skip
        todo = [
            (task, n, i)
            for task in task_list
            for n in steps
            for i in range(first_episode, first_episode + episodes_per_task)
            if _key({**base, "task": task, "episode": i, "num_steps": n}) not in done
        ]
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc=f"eval {policy_cfg.head} {suite}", unit="ep", disable=not cfg.progress)
        env, env_task = None, None
        try:
            for task, n, i in todo:  # task-major, so one env serves all of a task's episodes
                rec = {**base, "task": task, "episode": i, "num_steps": n, "max_steps": None, "resolution": resolution}
                frames: list | None = [] if video else None
                t0 = time.perf_counter()
                try:
                    if env is None or env_task != task:
                        if env is not None:
                            env.close()
                        env, env_task = None, None
                        env = _make_env(kind, suite, task, resolution, seed, fast_render, policy_cfg.image_keys)
                        env_task = task
                    limit = max_steps or env.max_steps
                    rec["max_steps"] = limit
                    # the heads' noise, reproducible per episode (a served policy draws its own)
                    gen = torch.Generator(policy_device).manual_seed(episode_seed(seed, i))
                    rec.update(run_episode(policy, env, i, n, limit, append, frames, gen), error=None)
                except Exception as e:  # noqa: BLE001 - recorded, and the run goes on
                    rec.update(success=False, error=f"{type(e).__name__}: {e}")
                    rec.setdefault("env_steps", None)
                    rec.setdefault("policy_ms_per_chunk", [])
                    if env is not None:  # the simulator may be in a bad state: a fresh one for the next episode
                        try:
                            env.close()
                        except Exception:  # noqa: BLE001
                            pass
                    env, env_task = None, None
                rec["wall_s"] = round(time.perf_counter() - t0, 3)
                if video and frames and frames[0]:  # (a Meta-World policy without cameras has none to show)
                    outcome = "success" if rec["success"] else "failure"
                    name = f"{task}_s{n}_e{i}_{outcome}_{rec.get('env_steps')}steps.mp4"
                    try:
                        rec["video"] = _write_video(frames, out / "videos" / name, env.fps)
                    except Exception as e:  # noqa: BLE001 - the episode still counts
                        rec["video_error"] = f"{type(e).__name__}: {e}"
                _append(path, rec)
                records = [r for r in records if _key(r) != _key(rec)] + [rec]
                bar.update(1)
                bar.set_postfix(task=str(task), steps=n, success=rec["success"])
        finally:
            bar.close()
            if env is not None:
                env.close()
            if policy_server is not None:
                policy.close()
        return records


def _write_video(frames: list[list[np.ndarray]], path: Path, fps: int) -> str:
    """An H.264 MP4 at the env's control rate of what the policy's cameras saw every step (stored orientation),
    the cameras side by side; odd sizes are padded to even (yuv420p)."""
    from vla_adapter.data.video import encode_video

    video = np.stack([np.concatenate(cams, axis=1) for cams in frames])  # (T, H, W * cameras, 3)
    video = np.pad(video, ((0, 0), (0, video.shape[1] % 2), (0, video.shape[2] % 2), (0, 0)))
    path.parent.mkdir(parents=True, exist_ok=True)
    encode_video(video, path, fps, gop=fps)
    return str(path)
