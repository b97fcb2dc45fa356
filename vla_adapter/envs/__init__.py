"""Simulator wrappers (LIBERO, Meta-World) that build offline and emit the dataset's observation keys.

Importing this package is cheap: each simulator is imported inside its module's functions.
"""

import os
from pathlib import Path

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
