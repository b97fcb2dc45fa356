"""Simulator wrappers (LIBERO, Meta-World) that build offline and emit the dataset's observation keys, the
contract they share (``Env``) and the one closed loop over it (``rollout``): the generators' experts, the
evaluator's policies and the replay check all run through it.

Importing this package is cheap: each simulator is imported inside its module's functions.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    import numpy as np

_ROOT = Path(__file__).resolve().parents[2]


def cache_dir() -> Path:
    """The project's cache folder (``VLA_ADAPTER_CACHE`` overrides it); never the user's home."""
    return Path(os.environ.get("VLA_ADAPTER_CACHE", _ROOT / ".cache"))


def rendering_defaults() -> None:
    """EGL (software Mesa works) and Mesa's shader cache inside the project, unless the user set them."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("MESA_SHADER_CACHE_DIR", str(cache_dir() / "mesa"))
    os.environ.setdefault("MPLCONFIGDIR", str(cache_dir() / "matplotlib"))  # matplotlib, imported by the simulators


def episode_seed(seed: int, episode: int, task: int = 0) -> int:
    """The seed of one episode's randomness (a generator attempt's action noise, an evaluation episode's head
    noise): a function of the run's seed, the episode and ``task`` only, so a resumed or reordered run draws what
    an uninterrupted one would. The LIBERO generator passes the task id; the Meta-World generator and the
    evaluator leave it at 0 (episode i then has the same noise seed in every task)."""
    return seed * 100_003 + task * 1_009 + episode


def parse_suite(suite: str, tasks: list[int] | None) -> tuple[str, list]:
    """('libero', [task ids]) or ('metaworld', [task names]); one-line errors before any heavy work."""
    if suite.startswith("metaworld:"):
        from vla_adapter.envs.metaworld import check_tasks

        names = check_tasks([t for t in suite.split(":", 1)[1].split(",") if t])
        if not names:
            raise ValueError("metaworld: needs at least one task, e.g. metaworld:pick-place-v3")
        if tasks is not None:
            bad = [t for t in tasks if not 0 <= t < len(names)]
            if bad:
                raise ValueError(f"task ids {bad} are not in {suite} (it has tasks 0..{len(names) - 1})")
            names = [names[t] for t in tasks]
        return "metaworld", names
    from vla_adapter.envs.libero import SUITE_MAX_STEPS, benchmark_suite, check_task_ids

    if suite not in SUITE_MAX_STEPS:
        raise ValueError(
            f"unknown suite {suite!r}; use one of {sorted(SUITE_MAX_STEPS)} or metaworld:<task>[,<task>...]"
        )
    ids = list(range(benchmark_suite(suite).n_tasks)) if tasks is None else check_task_ids(suite, list(tasks))
    return "libero", ids


class Env(Protocol):
    """What ``LiberoEnv`` and ``MetaWorldEnv`` share. Observations are dicts of the dataset's keys (numpy images,
    ``observation.state``, ``task``)."""

    max_steps: int  # the suite's episode limit (policy / expert steps, LIBERO's settling steps not counted)
    fps: int  # control rate (videos, datasets)
    failed: bool  # lost for good this episode (a detour task's column entered); False where that cannot happen

    def reset(self, episode: int) -> dict: ...  # start ``episode`` (LIBERO init state / Meta-World positions)

    def step(self, action: np.ndarray, render: bool = True) -> tuple[dict, float, bool, dict]: ...  # done = success

    def environment_state(self) -> np.ndarray: ...  # privileged state, one implementation each (Meta-World: empty)

    @property
    def elapsed_steps(self) -> int: ...  # simulator steps since reset

    def close(self) -> None: ...


def _always(step: int) -> bool:
    return True


def rollout(
    env: Env,
    act: Callable[[dict, int], np.ndarray | None],
    episode: int,
    max_steps: int,
    *,
    stop_on_success: bool = True,
    render_at: Callable[[int], bool] = _always,
    on_step: Callable[[dict, np.ndarray], None] | None = None,
    perturb: Callable[[np.ndarray], np.ndarray] | None = None,
    **reset_kwargs,
) -> tuple[bool, int]:
    """The one closed loop: ``env.reset(episode, **reset_kwargs)``, then ``act(obs, step)`` every step (an
    expert returns None when it is done) until ``max_steps``, success (unless ``stop_on_success`` is off: the
    LIBERO expert finishes its release and the generator checks success in the final state) or ``env.failed``.
    ``on_step(obs, action)`` sees each observation with the action chosen on it (the generator records the
    frame, the evaluator a video frame); ``perturb(action)`` is what is executed instead (DART noise: the data
    keep the expert's action); ``render_at(step)`` whether the observation after ``step`` steps needs the
    cameras. Returns (the last step's success, steps)."""
    obs, success, step = env.reset(episode, **reset_kwargs), False, 0
    while step < max_steps and not (stop_on_success and success):
        action = act(obs, step)
        if action is None:
            break
        if on_step is not None:
            on_step(obs, action)
        executed = action if perturb is None else perturb(action)
        obs, _, success, _ = env.step(executed, render=render_at(step + 1))
        step += 1
        if env.failed:
            break
    return success, step
