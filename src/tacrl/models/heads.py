"""Output heads: the last layer of the actor and of the twin critics.

A head maps trunk features to outputs and may use the task ID to pick among several heads (MH)
or choose one task-agnostically (TAMH). The single head is the plain SAC output layer.
"""

from __future__ import annotations

from torch import Tensor, nn

from tacrl.models.layers import EnsembleLinear


class ActorHead(nn.Module):
    """``features: [B, H]`` (and ``task: [B]``) to ``(mean, log_std)``, each ``[B, A]``."""

    needs_task_id: bool = False

    def forward(self, features: Tensor, task: Tensor | None) -> tuple[Tensor, Tensor]:
        raise NotImplementedError


class CriticHead(nn.Module):
    """``features: [E, B, H]`` (and ``task: [B]``) to Q-values ``[E, B]``."""

    needs_task_id: bool = False

    def forward(self, features: Tensor, task: Tensor | None) -> Tensor:
        raise NotImplementedError


class SingleActorHead(ActorHead):
    """One linear layer producing the mean and log-std of the Gaussian before the tanh."""

    def __init__(self, hidden_dim: int, act_dim: int) -> None:
        super().__init__()
        self.linear = nn.Linear(hidden_dim, 2 * act_dim)

    def forward(self, features: Tensor, task: Tensor | None) -> tuple[Tensor, Tensor]:
        mean, log_std = self.linear(features).chunk(2, dim=-1)
        return mean, log_std


class SingleCriticHead(CriticHead):
    """One linear output per ensemble member (twin critic)."""

    def __init__(self, ensemble_size: int, hidden_dim: int) -> None:
        super().__init__()
        self.linear = EnsembleLinear(ensemble_size, hidden_dim, 1)

    def forward(self, features: Tensor, task: Tensor | None) -> Tensor:
        return self.linear(features).squeeze(-1)
