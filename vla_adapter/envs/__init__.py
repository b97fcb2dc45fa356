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
