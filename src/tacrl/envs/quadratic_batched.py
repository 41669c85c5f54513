"""The Quadratic Optimization env for K members at once, stepped as one tensor operation.

:class:`BatchedQuadratic` holds one point ``x`` per member, each under its member's current
task, and computes what K :class:`~tacrl.envs.quadratic.QuadraticOptimizationEnv` (in their
``TimeLimit``) compute: ``x <- x + clip(a, -1, 1)`` in float32, the reward of the new point in
float64, truncation at the horizon. Episodes start from points the caller gives (a population
takes them from each member's own gymnasium env reset, so every random draw, checkpoint and
replay stays the single run's); see :mod:`tacrl.population`.
"""

from __future__ import annotations

import torch
from torch import Tensor

from tacrl.envs.quadratic import MAX_RAW_REWARD, QuadraticTask


class BatchedQuadratic:
    """``members`` quadratic envs in ``dims`` dimensions with horizon ``episode_length``.

    ``episode_length`` may differ per member (a list). Before a member's first step, give it a
    task and a start point with :meth:`start`.
    """

    def __init__(
        self, members: int, dims: int, episode_length: int | list[int], device: torch.device
    ) -> None:
        self.members, self.dims, self.device = members, dims, device
        lengths = episode_length if isinstance(episode_length, list) else [episode_length] * members
        if len(lengths) != members:
            raise ValueError(f"episode_length: {len(lengths)} lengths for {members} members")
        self.episode_length = torch.tensor(lengths, dtype=torch.float64, device=device)
        self.horizon = torch.tensor(lengths, dtype=torch.long, device=device)
        self.x = torch.zeros(members, dims, device=device)  # float32, the observation
        self.A = torch.zeros(members, dims, dims, dtype=torch.float64, device=device)
        self.b = torch.zeros(members, dims, dtype=torch.float64, device=device)
        self.c = torch.zeros(members, dtype=torch.float64, device=device)
        self.steps = torch.zeros(members, dtype=torch.long, device=device)

    def start(self, member: int, task: QuadraticTask, x: Tensor, steps: int = 0) -> None:
        """Put ``member`` on ``task`` at the point ``x`` ([d], float32), ``steps`` into its
        episode (0: a new episode)."""
        if task.dims != self.dims:
            raise ValueError(f"task has {task.dims} dims, the batch {self.dims}")
        self.A[member] = torch.from_numpy(task.A.copy())
        self.b[member] = torch.from_numpy(task.b.copy())
        self.c[member] = task.c
        self.x[member] = x
        self.steps[member] = steps

    def step(self, actions: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Step every member with ``actions: [K, d]``: returns the new points ``[K, d]``
        (float32, a copy), rewards ``[K]`` (float64) and ``truncated`` ``[K]`` (bool). There
        is no terminal state."""
        self.x = self.x + actions.to(torch.float32).clamp(-1.0, 1.0)
        x = self.x.to(torch.float64)
        raw = torch.einsum("ki,kij,kj->k", x, self.A, x) + (self.b * x).sum(1) + self.c
        reward = raw / MAX_RAW_REWARD * 100.0 / self.episode_length
        self.steps += 1
        return self.x.clone(), reward, self.steps >= self.horizon
