"""Small building blocks: MLPs, and ensembles of MLPs evaluated in one batched matmul."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn


def mlp(in_dim: int, hidden_sizes: Sequence[int]) -> nn.Sequential:
    """``in_dim -> hidden_sizes[0] -> ... -> hidden_sizes[-1]``, ReLU after every layer."""
    layers: list[nn.Module] = []
    for size in hidden_sizes:
        layers += [nn.Linear(in_dim, size), nn.ReLU()]
        in_dim = size
    return nn.Sequential(*layers)


class EnsembleLinear(nn.Module):
    """``E`` independent linear layers applied at once: ``x: [E, B, in] -> [E, B, out]``.

    The twin critics of SAC are an ensemble of two: one ``baddbmm`` replaces two matmuls and two
    Python calls, which matters on CPU where small networks are dispatch-bound. Initialised like
    ``nn.Linear`` (uniform in ``±1/sqrt(in)``).
    """

    def __init__(self, ensemble_size: int, in_dim: int, out_dim: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_dim)
        self.weight = nn.Parameter(
            torch.empty(ensemble_size, in_dim, out_dim).uniform_(-bound, bound)
        )
        self.bias = nn.Parameter(torch.empty(ensemble_size, 1, out_dim).uniform_(-bound, bound))

    def forward(self, x: Tensor) -> Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


def ensemble_mlp(ensemble_size: int, in_dim: int, hidden_sizes: Sequence[int]) -> nn.Sequential:
    """Ensemble version of :func:`mlp`: ``[E, B, in_dim] -> [E, B, hidden_sizes[-1]]``."""
    layers: list[nn.Module] = []
    for size in hidden_sizes:
        layers += [EnsembleLinear(ensemble_size, in_dim, size), nn.ReLU()]
        in_dim = size
    return nn.Sequential(*layers)
