"""Reading the project's JSON files: a damaged one is a one-line error that names the file (and the line)."""

from __future__ import annotations

import json
import os
from pathlib import Path


def read_json(path: str | Path):
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON ({e.msg} at line {e.lineno}, column {e.colno})") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path} is not a text file") from None


def read_jsonl(path: str | Path) -> list:
    """One JSON value per non-empty line; [] for a missing file."""
    path = Path(path)
    if not path.is_file():
        return []
    out = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise ValueError(f"{path} line {i} is not valid JSON ({e.msg})") from None
    return out


def check_writable_folder(path: str | Path, flag: str) -> Path:
    """``path`` as a folder this process can write (created if missing), or a one-line ValueError naming
    ``flag``: called before heavy work, so a read-only or file-valued output fails at once, not at the
    first save."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{flag} {path} is a file; give a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".write-test-{os.getpid()}"  # per process: several may check one folder at once
        probe.write_text("")
        probe.unlink(missing_ok=True)
    except OSError as e:
        raise ValueError(f"{flag} {path} is not writable ({e.strerror or e})") from None
    return path
