"""The training batch passed from the replay strategy to SAC."""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor


@dataclass
class Batch:
    """A mini-batch of ``B`` transitions.

    ``task`` is only set for task-aware models (it is None otherwise, so a task-agnostic model
    cannot see it by accident). ``history``/``next_history`` are the windows ``[B, h, D]`` ending
    at ``obs``/``next_obs``, set only for history models.
    """

    obs: Tensor  # [B, O]
    action: Tensor  # [B, A]
    reward: Tensor  # [B]
    next_obs: Tensor  # [B, O]
    terminated: Tensor  # [B] float: 1.0 where s' is terminal (no bootstrap); 0.0 on truncation
    task: Tensor | None = None  # [B] long
    history: Tensor | None = None  # [B, h, D]
    next_history: Tensor | None = None  # [B, h, D]

    def __len__(self) -> int:
        return self.obs.shape[0]

    @staticmethod
    def cat(parts: list[Batch]) -> Batch:
        """Concatenate batches along the batch dimension (their optional fields must agree)."""
        if len(parts) == 1:
            return parts[0]
        merged = {}
        for f in fields(Batch):
            values = [getattr(p, f.name) for p in parts]
            merged[f.name] = None if values[0] is None else torch.cat(values, dim=0)
        return Batch(**merged)
