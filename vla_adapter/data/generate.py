"""Scripted demonstrations written as LeRobot v2.1 datasets: ``vla-adapter generate``.

    generate("libero_object", episodes_per_task=50, out="data/libero_object", resolution=128)
    generate("metaworld:pick-place-v3,push-v3", episodes_per_task=50, out="data/mw", noise=0.1)

LIBERO (``libero_object``): the scripted expert of ``envs/libero_expert.py`` from the benchmark's init states,
cycled (attempt k of a task uses init state (seed + k) mod 50), after the 10 no-op settling steps; frames of the
cameras asked for (default both) at ``resolution`` rotated 180 degrees (see ``envs/libero.py``), the 8-d state,
the 7-d action, the instruction, and the privileged ``observation.environment_state`` (target object pos + xyzw
quat, basket pos + quat, object - hand and basket - hand positions: 20-d, ``LiberoEnv.environment_state``);
with ``noise`` > 0 the executed motion is perturbed and the expert's own action recorded (DART-style, see
``rollout_libero``). Meta-World: attempt k of a task uses the MT1 benchmark's goal/object positions k mod 50
(drawn with ``seed``), the benchmark's expert (with ``noise``, DART-style as for LIBERO: the executed action
perturbed, the expert's recorded), the 39-d observation as state, the 4-d action, the ``corner`` camera when
``resolution`` > 0; an episode ends at the first ``info["success"]``. Only successful episodes are kept.

``meta/normalization_stats.json`` gets the statistics of the whole dataset at the end of every run, and
``meta/generation.json`` holds per task: attempts, successes, the expert's success rate, kept episodes
and frames, and the generation time. A rerun with the same arguments continues where an interrupted
one stopped (episodes are written atomically, see ``writer.py``). ``fast_render`` turns off MSAA and
shadows (and LIBERO's reflections): ~2-3x faster on software GL, slightly different pixels; for tests and
CPU benchmarks, not for datasets meant to match the published ones.

LIBERO tasks run in worker processes, one per core (rendering on software GL is single-threaded), one
task per worker with one env for all its attempts; episodes are still written by this process in task
order, so the dataset is the one a single process writes. ``time_s`` in generation.json is per task (their
sum is more than the wall time with several workers). A run interrupted mid-task redoes that task's
attempts that were not written yet.
"""

from __future__ import annotations

import json
import os
import time
from itertools import islice
from pathlib import Path

import numpy as np

from vla_adapter import files
from vla_adapter.data.writer import LeRobotWriter, atomic_write_text
from vla_adapter.envs import episode_seed, rollout
from vla_adapter.envs import parse_suite as envs_parse_suite

LIBERO_EXPERTS = ("libero_object",)  # suites with a scripted expert
GENERATION_FILE = "meta/generation.json"


def parse_suite(suite: str, tasks: list[int] | None) -> tuple[str, list]:
    """``envs.parse_suite``, plus: a LIBERO suite needs a scripted expert here."""
    kind, task_list = envs_parse_suite(suite, tasks)
    if kind == "libero" and suite not in LIBERO_EXPERTS:
        raise ValueError(f"no scripted expert for {suite!r} yet; suites with one: {list(LIBERO_EXPERTS)}")
    return kind, task_list


def _libero_features(resolution: int, cameras: list[str]) -> dict:
    img = {"dtype": "image", "shape": [resolution, resolution, 3], "names": ["height", "width", "channel"]}
    from vla_adapter.envs.libero import ENVIRONMENT_STATE_NAMES

    return {
        **{key: dict(img) for key in cameras},
        "observation.state": {
            "dtype": "float32", "shape": [8],
            "names": ["eef_x", "eef_y", "eef_z", "eef_axis_angle_x", "eef_axis_angle_y", "eef_axis_angle_z",
                      "gripper_qpos_left", "gripper_qpos_right"],
        },
        "action": {"dtype": "float32", "shape": [7], "names": ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]},
        "observation.environment_state": {
            "dtype": "float32", "shape": [len(ENVIRONMENT_STATE_NAMES)], "names": ENVIRONMENT_STATE_NAMES,
        },
    }  # fmt: skip


def _metaworld_features(resolution: int) -> dict:
    feats = {
        "observation.state": {"dtype": "float32", "shape": [39], "names": None},
        "action": {"dtype": "float32", "shape": [4], "names": ["dx", "dy", "dz", "gripper"]},
    }
    if resolution:
        feats["observation.images.image"] = {
            "dtype": "image", "shape": [resolution, resolution, 3], "names": ["height", "width", "channel"]
        }  # fmt: skip
    return feats


def _stack(frames: list[dict]) -> dict[str, np.ndarray]:
    return {k: np.stack([f[k] for f in frames]) for k in frames[0] if k != "task"}


def rollout_libero(
    env, expert, init_index: int, noise: float = 0.0, noise_seed: int = 0
) -> tuple[dict | None, bool, int]:
    """One expert episode through ``envs.rollout``: (frames or None, success, steps).

    ``noise`` > 0 (DART-style): the executed motion (the 6 end-effector deltas) gets Gaussian noise of that std,
    the recorded action is the expert's own; the expert reads the perturbed state at the next step, so the data
    show corrections back to the task from states a slightly imprecise policy reaches."""
    rng = np.random.default_rng(noise_seed)
    frames = []

    def act(obs: dict, step: int) -> np.ndarray | None:
        if step == 0:
            expert.reset(env)
        return None if expert.done else expert.act(env).astype(np.float32)

    def record(obs: dict, action: np.ndarray) -> None:
        frames.append({**obs, "action": action, "observation.environment_state": env.environment_state()})

    def perturb(action: np.ndarray) -> np.ndarray:
        executed = action.copy()
        executed[:6] = np.clip(executed[:6] + rng.normal(0.0, noise, 6), -1.0, 1.0)
        return executed

    # the expert finishes its release: success is the benchmark's check in the final state, not at first contact
    _, steps = rollout(env, act, init_index, env.max_steps, stop_on_success=False, on_step=record,
                       perturb=perturb if noise else None)  # fmt: skip
    success = bool(env.env.env._check_success())
    return (_stack(frames) if frames else None), success, steps


def rollout_metaworld(env, episode: int, noise: float, noise_seed: int = 0, mode: str = "left"):
    """One expert episode on the benchmark's positions ``episode`` (mod 50), a detour task's column passed on
    side ``mode``: (frames or None, success, steps).

    ``noise`` > 0 (DART-style, as LIBERO): the executed action gets Gaussian noise of that std (clipped to
    [-1, 1]) and the expert's own action is recorded, so the data show how to recover, not how to be noisy.
    IMPORTANT: the expert's action is recorded unclipped (the env clips it): a policy that undershoots a
    saturated command by some margin still executes it at full strength. Trained on the clipped actions, the
    metaworld preset's flow_inn@1 fell from 9/13 to 0/13 on push and 13/13 to 7/13 on drawer-close."""
    rng = np.random.default_rng(noise_seed)
    frames = []

    def perturb(action: np.ndarray) -> np.ndarray:
        return np.clip(action + rng.normal(0.0, noise, action.shape), -1.0, 1.0).astype(np.float32)

    success, steps = rollout(env, lambda obs, step: env.expert_action(), episode, env.max_steps,
                             on_step=lambda obs, action: frames.append({**obs, "action": action}),
                             perturb=perturb if noise else None, mode=mode)  # fmt: skip
    return (_stack(frames) if frames else None), success, steps


def _libero_attempts(
    suite: str,
    task: int,
    resolution: int,
    fast_render: bool,
    seed: int,
    first_attempt: int,
    need: int,
    max_attempts: int,
    cameras: list[str] | None = None,
    noise: float = 0.0,
):
    """Expert attempts on one LIBERO task, one env for all of them: yields (meta, frames or None, success, s)."""
    from vla_adapter.envs.libero import LiberoEnv
    from vla_adapter.envs.libero_expert import LiberoObjectExpert

    t0 = time.perf_counter()  # the first attempt's time includes building the env, as before
    env = LiberoEnv(suite, task, resolution, fast_render=fast_render, cameras=cameras)
    expert = LiberoObjectExpert()
    try:
        attempt, kept = first_attempt, 0
        while kept < need and attempt < max_attempts:
            init_index = (seed + attempt) % len(env.task.init_states)
            noise_seed = episode_seed(seed, attempt, task)
            frames, success, _ = rollout_libero(env, expert, init_index, noise=noise, noise_seed=noise_seed)
            meta = {"task_id": task, "attempt": attempt, "init_state_index": init_index}
            if noise:
                meta["noise_seed"] = noise_seed
            yield meta, (frames if success else None), success, time.perf_counter() - t0
            t0 = time.perf_counter()
            attempt, kept = attempt + 1, kept + int(success)
    finally:
        env.close()


def _libero_task_job(*args) -> list:
    """One task in a worker process: all its attempts at once (successful episodes' frames included)."""
    return list(_libero_attempts(*args))


def _libero_workers(n_tasks: int, episodes: int, resolution: int) -> int:
    """Worker processes for LIBERO generation: rendering is single-threaded on software GL, so one per core.
    Finished tasks wait in memory until written in task order: keep that under ~2 GB (two cameras, PNG-free)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count() or 1
    workers = min(cores, n_tasks)
    per_task = episodes * 300 * 2 * resolution * resolution * 3  # bytes, at most ~300 stored frames an episode
    while workers > 1 and (workers + 1) * per_task > 2e9:
        workers -= 1
    return max(workers, 1)


def generate(
    suite: str,
    episodes_per_task: int,
    out: str | Path,
    tasks: list[int] | None = None,
    resolution: int = 128,
    seed: int = 0,
    noise: float = 0.0,
    max_attempts: int | None = None,
    fast_render: bool = False,
    progress: bool = True,
    cameras: list[str] | None = None,
    multimodal: bool = False,
) -> dict:
    """Writes (or continues) the dataset at ``out``; returns the content of meta/generation.json.

    ``multimodal``: the experts of tasks with two strategies (the detour tasks, ``envs.metaworld.DETOUR_TASKS``)
    show each start both ways (``envs.metaworld.paired_attempt``: attempt k from position k // 2, side k % 2),
    recorded as the episode's ``mode`` (episodes.jsonl) and counted per task in generation.json; without it
    they always take the first."""
    if episodes_per_task < 1:
        raise ValueError(f"--episodes-per-task must be >= 1, got {episodes_per_task}")
    if resolution < 0:
        raise ValueError(f"--resolution must be >= 0, got {resolution}")
    if noise < 0:
        raise ValueError(f"--noise must be >= 0, got {noise}")
    if max_attempts is not None and max_attempts < 1:
        raise ValueError(f"--max-attempts must be >= 1, got {max_attempts}")
    kind, task_list = parse_suite(suite, tasks)  # before any heavy work
    if multimodal:
        from vla_adapter.envs.metaworld import DETOUR_TASKS

        if kind != "metaworld" or not set(task_list) & set(DETOUR_TASKS):
            raise ValueError(f"--multimodal: no task of {suite} has two strategies; those that do: "
                             f"{', '.join('metaworld:' + t for t in DETOUR_TASKS)}")  # fmt: skip
    if kind == "libero" and not resolution:
        raise ValueError("LIBERO datasets need cameras: --resolution must be > 0")
    max_attempts = max_attempts or 3 * episodes_per_task + 5
    out = files.check_writable_folder(out, "--out")
    if kind == "libero":
        from vla_adapter.envs.libero import CONTROL_HZ, check_cameras

        cameras = check_cameras(cameras)
        fps, features, robot = CONTROL_HZ, _libero_features(resolution, cameras), "panda"
    else:
        from vla_adapter.envs.metaworld import FPS

        fps, features, robot = FPS, _metaworld_features(resolution), "sawyer"
    gen_path = out / GENERATION_FILE
    gen = files.read_json(gen_path) if gen_path.is_file() else {}
    args = {"suite": suite, "resolution": resolution, "seed": seed, "noise": noise}
    if kind == "metaworld" and noise:  # older noisy Meta-World datasets recorded the noisy action: refused
        args["noise_recorded"] = "expert"
    if multimodal:  # (datasets without it keep their old args; those of the earlier per-episode coin, True, differ)
        args["multimodal"] = "paired"
    if kind == "libero" and cameras != check_cameras(None):  # (datasets with both cameras keep their old args)
        args["cameras"] = cameras
    old = dict(gen.get("args", {}))
    if gen and "fast_render" not in old:  # written before the render mode was recorded: adopted as given now
        old["fast_render"] = gen["args"]["fast_render"] = fast_render
    args["fast_render"] = fast_render  # the pixels differ between render modes: a dataset keeps one
    if gen and old != args:
        diff = ", ".join(f"{k} {old.get(k)!r} (now {v!r})" for k, v in args.items() if old.get(k) != v)
        raise ValueError(f"{out} was generated with {diff}; rerun with those arguments or use a new --out")
    writer = LeRobotWriter(out, fps=fps, features=features, robot_type=robot)
    gen.setdefault("args", args)
    per_task = gen.setdefault("tasks", {})
    for ep in writer.episode_meta():  # episodes on disk are the truth; generation.json may lag by one
        rec = per_task.setdefault(str(ep["task_id"]), {"attempts": 0, "successes": 0, "time_s": 0.0})
        rec["attempts"] = max(rec["attempts"], ep["attempt"] + 1)
    kept = {str(t): [e for e in writer.episode_meta() if str(e["task_id"]) == str(t)] for t in task_list}
    for key, eps in kept.items():
        if key in per_task:
            per_task[key]["successes"] = max(per_task[key]["successes"], len(eps))

    from tqdm import tqdm

    bar = tqdm(
        total=len(task_list) * episodes_per_task, initial=sum(min(len(v), episodes_per_task) for v in kept.values()),
        desc=f"generate {suite}", unit="ep", disable=not progress,
    )  # fmt: skip

    def record(task, meta: dict, frames: dict | None, success: bool, dt: float) -> None:
        key, rec = str(task), per_task[str(task)]
        if success:
            writer.add_episode(frames, rec["instruction"], extra={**meta, "success": True})
            kept[key].append(meta)
            bar.update(1)
        modes = [e["mode"] for e in writer.episode_meta() if str(e["task_id"]) == key and "mode" in e]
        if modes:  # from the episodes on disk, as the counts below, so a resumed run counts them all
            rec["kept_modes"] = {m: modes.count(m) for m in sorted(set(modes))}
        rec["attempts"] = meta["attempt"] + 1
        rec["successes"] += int(success)
        rec["success_rate"] = rec["successes"] / rec["attempts"]
        rec["kept_episodes"] = len(kept[key])
        rec["kept_frames"] = sum(e["length"] for e in writer.episode_meta() if str(e["task_id"]) == key)
        rec["time_s"] = round(rec["time_s"] + dt, 2)
        gen["total_episodes"], gen["total_frames"] = writer.num_episodes, writer.info["total_frames"]
        gen["time_s"] = round(sum(r["time_s"] for r in per_task.values()), 2)
        atomic_write_text(gen_path, json.dumps(gen, indent=2))
        bar.set_postfix(task=key, success=f"{rec['successes']}/{rec['attempts']}")

    pending = []
    for task in task_list:
        rec = per_task.setdefault(str(task), {"attempts": 0, "successes": 0, "time_s": 0.0})
        if len(kept[str(task)]) < episodes_per_task and rec["attempts"] < max_attempts:
            pending.append(task)
    if kind == "libero":
        from vla_adapter.envs.libero import get_task

        def job(task) -> tuple:
            rec = per_task[str(task)]
            rec["instruction"] = get_task(suite, task).instruction
            need = episodes_per_task - len(kept[str(task)])
            return suite, task, resolution, fast_render, seed, rec["attempts"], need, max_attempts, cameras, noise

        workers = _libero_workers(len(pending), episodes_per_task, resolution)
        if workers == 1:
            for task in pending:
                for result in _libero_attempts(*job(task)):
                    record(task, *result)
        else:  # one task per worker process; episodes are written in task order, as by one process
            from collections import deque
            from concurrent.futures import ProcessPoolExecutor
            from multiprocessing import get_context

            todo = iter(pending)
            with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
                running = deque((t, pool.submit(_libero_task_job, *job(t))) for t in list(islice(todo, workers)))
                while running:
                    task, future = running.popleft()
                    results = future.result()
                    nxt = next(todo, None)
                    if nxt is not None:
                        running.append((nxt, pool.submit(_libero_task_job, *job(nxt))))
                    for result in results:
                        record(task, *result)
    else:
        from vla_adapter.envs.metaworld import DETOUR_TASKS, MetaWorldEnv, instruction, paired_attempt

        for task in pending:
            rec = per_task[str(task)]
            t0 = time.perf_counter()
            env = MetaWorldEnv(task, seed=seed, resolution=resolution or None, fast_render=fast_render)
            paired = multimodal and task in DETOUR_TASKS
            rec["instruction"] = instruction(task)
            while len(kept[str(task)]) < episodes_per_task and rec["attempts"] < max_attempts:
                attempt = rec["attempts"]
                noise_seed = episode_seed(seed, attempt)  # Meta-World tasks are names: task index 0
                position, mode = paired_attempt(attempt) if paired else (attempt, "left")
                frames, success, _ = rollout_metaworld(env, position, noise, noise_seed, mode)
                meta = {"task_id": task, "attempt": attempt, "variation": position % 50, "noise_seed": noise_seed}
                if env.mode is not None:
                    meta["mode"] = env.mode
                record(task, meta, frames, success, time.perf_counter() - t0)
                t0 = time.perf_counter()
            env.close()
    bar.close()
    if writer.num_episodes:  # the normalization statistics next to the data (meta/normalization_stats.json)
        from vla_adapter.data.lerobot import LeRobotDataset
        from vla_adapter.data.stats import compute_stats, save_stats

        save_stats(compute_stats(LeRobotDataset(out))[0], out)
    return gen
