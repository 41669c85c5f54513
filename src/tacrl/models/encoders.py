"""Context encoders: what a network sees besides the current observation (and action).

Each encoder maps its inputs to a context vector ``z: [B, output_dim]`` that is concatenated to
the actor input ``(s, z)`` and the critic input ``(s, a, z)``. Actor and critic own separate
encoders (the critic's is shared by its twin Q networks).

- :class:`NoContext`: the plain MLP; nothing besides ``s``.
- :class:`TaskIdEncoder`: the one-hot task ID (task-aware).
- :class:`GRUEncoder`: a GRU over the history window (task-agnostic; 3RL's encoder).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F


class ContextEncoder(nn.Module):
    """Base class. Subclasses set the three class attributes and implement ``forward``."""

    output_dim: int = 0
    needs_task_id: bool = False
    needs_history: bool = False

    def forward(self, task: Tensor | None, history: Tensor | None) -> Tensor | None:
        """``task: [B]`` (long) and ``history: [B, h, D]`` to ``z: [B, output_dim]`` (or None)."""
        raise NotImplementedError


class NoContext(ContextEncoder):
    """No context: the network sees the observation only."""

    def forward(self, task: Tensor | None, history: Tensor | None) -> Tensor | None:
        return None


class TaskIdEncoder(ContextEncoder):
    """One-hot encoding of the task ID over ``num_tasks`` slots (the TaskID baseline)."""

    needs_task_id = True

    def __init__(self, num_tasks: int) -> None:
        super().__init__()
        self.num_tasks = num_tasks
        self.output_dim = num_tasks

    def forward(self, task: Tensor | None, history: Tensor | None) -> Tensor:
        if task is None:
            raise ValueError("TaskIdEncoder needs the task ID")
        return F.one_hot(task, self.num_tasks).float()


class GRUEncoder(ContextEncoder):
    """A 1-layer GRU over the window ``[B, h, D]``; the last hidden state is the context.

    As in the reference code, the GRU starts from a zero hidden state at every forward pass (no
    stored hidden states, no burn-in), so the context is a function of the window alone and
    acting and training compute it identically. Padded positions before an episode start are zero
    tuples; for t < h the context therefore also tells how far into the episode the agent is.
    """

    needs_history = True

    def __init__(self, tuple_dim: int, context_size: int = 30, num_layers: int = 1) -> None:
        super().__init__()
        self.output_dim = context_size
        self.gru = nn.GRU(tuple_dim, context_size, num_layers=num_layers, batch_first=True)

    def forward(self, task: Tensor | None, history: Tensor | None) -> Tensor:
        if history is None:
            raise ValueError("GRUEncoder needs the history window")
        _, last_hidden = self.gru(history)  # last_hidden: [num_layers, B, context]
        return last_hidden[-1]


def concat_context(x: Tensor, z: Tensor | None) -> Tensor:
    """``cat([x, z], -1)``, or ``x`` when there is no context."""
    return x if z is None else torch.cat([x, z], dim=-1)
