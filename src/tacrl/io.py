"""Run directories and durable writes.

Every file tacrl writes goes through :func:`atomic_write_bytes`: write a temporary file in the same
directory, fsync it, then rename it over the target. A reader (or a crash) sees either the old
file or the new one, never half of one.

A run directory holds::

    config.yaml     the resolved configuration (every default filled in)
    metrics.csv     one row per evaluation: step, current task, global/current return, per task
    train.csv       training diagnostics every ``log_every`` steps (losses, alpha, Q statistics)
    episodes.csv    one row per training episode (step, task, return, length)
    summary.json    status (running / completed / diverged / failed / interrupted), final
                    numbers, timings; a failed run's error and traceback
    curves.png      global and current return over steps, task boundaries marked
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import pandas as pd

from tacrl.errors import RunDirectoryError


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# mkstemp creates files readable by the owner only; results should get the usual permissions.
_FILE_MODE = 0o666 & ~_current_umask()


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Replace ``path`` with ``data`` atomically (temp file + fsync + rename)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, _FILE_MODE)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def write_json(path: Path, data: Any) -> None:
    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=False) + "\n")


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    buffer = io.StringIO()
    pd.DataFrame(rows).to_csv(buffer, index=False)
    atomic_write_text(path, buffer.getvalue())


def prepare_run_dir(path: Path, overwrite: bool = False) -> Path:
    """Create ``path`` for a new run; refuse a non-empty existing one unless ``overwrite``.

    Also checks, before any training, that the directory is writable.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise RunDirectoryError(f"out: {path} exists and is not a directory")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise RunDirectoryError(
            f"out: run directory {path} already exists and is not empty "
            "(choose another --out, or pass --overwrite to replace it)"
        )
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise RunDirectoryError(f"out: cannot write to {path} ({exc.strerror})") from None
    return path
