"""Actor and twin critic: ``context encoder -> trunk MLP -> head``.

Shapes: ``obs: [B, O]``, ``action: [B, A]`` in [-1, 1], ``task: [B]`` (long) for task-aware
models, ``history: [B, h, D]`` for history models (see :mod:`tacrl.models.history`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from tacrl.models.encoders import (
    ContextEncoder,
    GRUEncoder,
    NoContext,
    TaskIdEncoder,
    concat_context,
)
from tacrl.models.heads import ActorHead, CriticHead, SingleActorHead, SingleCriticHead
from tacrl.models.history import tuple_dim
from tacrl.models.layers import ensemble_mlp, mlp

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


@dataclass(frozen=True)
class ModelSpec:
    """The parts of a model, by name (see :mod:`tacrl.registry` for the named methods)."""

    encoder: str
    head: str
    hidden_sizes: tuple[int, ...]
    context_size: int = 30
    history_length: int = 1

    @property
    def needs_history(self) -> bool:
        return self.encoder == "rnn"

    @property
    def needs_task_id(self) -> bool:
        return self.encoder == "taskid" or self.head == "multi"


class Actor(nn.Module):
    """Tanh-Gaussian policy ``pi(a | s, z)``."""

    def __init__(
        self, obs_dim: int, encoder: ContextEncoder, hidden_sizes: Sequence[int], head: ActorHead
    ) -> None:
        super().__init__()
        self.encoder = encoder
        self.trunk = mlp(obs_dim + encoder.output_dim, hidden_sizes)
        self.head = head

    def forward(
        self, obs: Tensor, task: Tensor | None, history: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        """``(mean, log_std)`` of the pre-tanh Gaussian, each ``[B, A]``."""
        z = self.encoder(task, history)
        mean, log_std = self.head(self.trunk(concat_context(obs, z)), task)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def sample(
        self, obs: Tensor, task: Tensor | None, history: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        """A reparameterised action ``[B, A]`` and its log-probability ``[B]``."""
        mean, log_std = self(obs, task, history)
        noise = torch.randn_like(mean)
        pre_tanh = mean + log_std.exp() * noise
        action = torch.tanh(pre_tanh)
        gaussian_log_prob = (-0.5 * noise.pow(2) - log_std - _HALF_LOG_2PI).sum(-1)
        # log(1 - tanh(u)^2), written stably: 2 * (log 2 - u - softplus(-2u)).
        squash_correction = (2.0 * (math.log(2.0) - pre_tanh - F.softplus(-2.0 * pre_tanh))).sum(-1)
        return action, gaussian_log_prob - squash_correction

    def act(
        self, obs: Tensor, task: Tensor | None, history: Tensor | None, deterministic: bool
    ) -> Tensor:
        """The action to execute: the tanh of the mean when deterministic, else a sample."""
        if deterministic:
            mean, _ = self(obs, task, history)
            return torch.tanh(mean)
        return self.sample(obs, task, history)[0]


class TwinCritic(nn.Module):
    """``E`` Q-networks (2 for SAC) sharing one context encoder, evaluated as an ensemble."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        encoder: ContextEncoder,
        hidden_sizes: Sequence[int],
        head: CriticHead,
        ensemble_size: int = 2,
    ) -> None:
        super().__init__()
        self.encoder = encoder
        self.ensemble_size = ensemble_size
        self.trunk = ensemble_mlp(
            ensemble_size, obs_dim + act_dim + encoder.output_dim, hidden_sizes
        )
        self.head = head

    def forward(
        self, obs: Tensor, action: Tensor, task: Tensor | None, history: Tensor | None
    ) -> Tensor:
        """Q-values ``[E, B]``."""
        return self.q_values(obs, action, self.encoder(task, history), task)

    def q_values(
        self, obs: Tensor, action: Tensor, z: Tensor | None, task: Tensor | None
    ) -> Tensor:
        """Q-values ``[E, B]`` from an already computed context ``z`` (``encoder(task, history)``).

        SAC evaluates the critic on the same windows for the data action and the policy action;
        encoding once and reusing ``z`` saves a recurrent pass.
        """
        x = concat_context(torch.cat([obs, action], dim=-1), z)
        features = self.trunk(x.unsqueeze(0).expand(self.ensemble_size, -1, -1))
        return self.head(features, task)


def _make_encoder(spec: ModelSpec, obs_dim: int, act_dim: int, num_tasks: int) -> ContextEncoder:
    if spec.encoder == "none":
        return NoContext()
    if spec.encoder == "taskid":
        return TaskIdEncoder(num_tasks)
    if spec.encoder == "rnn":
        return GRUEncoder(tuple_dim(obs_dim, act_dim), spec.context_size)
    raise ValueError(f"model.encoder: unknown encoder {spec.encoder!r}")


def build_actor_critic(
    spec: ModelSpec, obs_dim: int, act_dim: int, num_tasks: int
) -> tuple[Actor, TwinCritic]:
    """Fresh actor and twin critic, each with its own encoder."""
    if spec.head != "single":
        raise ValueError(f"model.head: unknown head {spec.head!r}")
    hidden = spec.hidden_sizes[-1]
    actor = Actor(
        obs_dim,
        _make_encoder(spec, obs_dim, act_dim, num_tasks),
        spec.hidden_sizes,
        SingleActorHead(hidden, act_dim),
    )
    critic = TwinCritic(
        obs_dim,
        act_dim,
        _make_encoder(spec, obs_dim, act_dim, num_tasks),
        spec.hidden_sizes,
        SingleCriticHead(2, hidden),
    )
    return actor, critic
