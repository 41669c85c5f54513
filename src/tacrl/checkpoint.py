"""Checkpoint files: safe to load, checked before use, written atomically.

Layout: a 16-byte magic string, the SHA-256 of the payload (32 bytes), then the payload written
by ``torch.save``. Loading checks the magic (a foreign file is named as such), then the hash (a
truncated or corrupted file is refused before any unpickling), then unpickles with
``torch.load(weights_only=True)``, which admits tensors and plain Python containers only: a
checkpoint can never execute code.
"""

from __future__ import annotations

import hashlib
import io
import pickle
from pathlib import Path
from typing import Any

import torch

from tacrl.errors import CheckpointError
from tacrl.io import atomic_write_bytes

MAGIC = b"TACRL-CKPT-v1\x00\x00\x00"
CHECKPOINT_NAME = "checkpoint.pt"


def save_checkpoint(path: Path, state: dict[str, Any]) -> int:
    """Write ``state`` atomically to ``path``; returns the file size in bytes."""
    buffer = io.BytesIO()
    torch.save(state, buffer)
    payload = buffer.getvalue()
    data = MAGIC + hashlib.sha256(payload).digest() + payload
    atomic_write_bytes(path, data)
    return len(data)


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Read and verify a checkpoint; every failure is a one-line :class:`CheckpointError`."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint: no checkpoint file at {path}")
    data = path.read_bytes()
    if len(data) < len(MAGIC) + 32 or not data.startswith(MAGIC):
        raise CheckpointError(f"checkpoint: {path} is not a tacrl checkpoint")
    digest, payload = data[len(MAGIC) : len(MAGIC) + 32], data[len(MAGIC) + 32 :]
    if hashlib.sha256(payload).digest() != digest:
        raise CheckpointError(f"checkpoint: {path} is truncated or corrupted (checksum mismatch)")
    try:
        state = torch.load(io.BytesIO(payload), map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError) as exc:
        raise CheckpointError(
            f"checkpoint: {path} cannot be read ({exc.__class__.__name__})"
        ) from None
    if not isinstance(state, dict) or "tacrl_version" not in state:
        raise CheckpointError(f"checkpoint: {path} does not hold a tacrl run state")
    return state
