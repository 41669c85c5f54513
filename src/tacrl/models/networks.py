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

from tacrl.config import ModelConfig
from tacrl.models import fused_gru
from tacrl.models.encoders import (
    ContextEncoder,
    GRUEncoder,
    NoContext,
    TaskIdEncoder,
    TransformerEncoder,
    concat_context,
)
from tacrl.models.heads import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    ActorHead,
    CriticHead,
    MultiActorHead,
    MultiCriticHead,
    SingleActorHead,
    SingleCriticHead,
    TAMHActorHead,
    TAMHCriticHead,
)
from tacrl.models.history import tuple_dim
from tacrl.models.layers import MLP, EnsembleMLP, kernel_applies, over_members

__all__ = [
    "ENCODERS",
    "HEADS",
    "LOG_STD_MAX",
    "LOG_STD_MIN",
    "Actor",
    "ModelSpec",
    "TwinCritic",
    "activate_task_heads",
    "build_actor_critic",
]

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)

ENCODERS = ("none", "taskid", "rnn", "tx")
HEADS = ("single", "multi", "tamh")


@dataclass(frozen=True)
class ModelSpec:
    """The parts of a model, by name (see :mod:`tacrl.registry` for the named methods).

    ``encoder``: one of :data:`ENCODERS`; ``head``: one of :data:`HEADS`. ``multi`` and ``tamh``
    heads have ``num_heads`` heads, by default one per task (``num_tasks`` of
    :func:`build_actor_critic`); ``multi`` needs at least one per task. The ``tx_*`` fields
    configure the transformer encoder (:class:`~tacrl.models.encoders.TransformerEncoder`) and
    are ignored by the other encoders.
    """

    encoder: str
    head: str
    hidden_sizes: tuple[int, ...]
    context_size: int = 30
    history_length: int = 1
    tx_hidden_size: int = 16
    tx_heads: int = 1
    tx_positional: str = "learned"
    tx_token_embedding: str = "learned"
    tx_dropout: float = 0.1
    tx_layers: int = 1
    num_heads: int | None = None
    gru_kernel: str = "auto"
    tx_kernel: str = "auto"
    trunk_kernel: str = "auto"

    @staticmethod
    def from_config(model: ModelConfig) -> ModelSpec:
        """The spec of a (resolved) ``model`` config section: encoder and head set."""
        assert model.encoder is not None and model.head is not None, "resolve the config first"
        return ModelSpec(
            encoder=model.encoder,
            head=model.head,
            hidden_sizes=tuple(model.hidden_sizes),
            context_size=model.context_size,
            history_length=model.history_length,
            num_heads=model.num_heads,
            tx_hidden_size=model.tx_hidden_size,
            tx_heads=model.tx_heads,
            tx_positional=model.tx_positional,
            tx_token_embedding=model.tx_token_embedding,
            tx_dropout=model.tx_dropout,
            gru_kernel=model.gru_kernel,
            tx_kernel=model.tx_kernel,
            trunk_kernel=model.trunk_kernel,
        )

    @property
    def needs_history(self) -> bool:
        return self.encoder in ("rnn", "tx")

    @property
    def needs_task_id(self) -> bool:
        return self.encoder == "taskid" or self.head == "multi"


class Actor(nn.Module):
    """Tanh-Gaussian policy ``pi(a | s, z)``."""

    def __init__(
        self,
        obs_dim: int,
        encoder: ContextEncoder,
        hidden_sizes: Sequence[int],
        head: ActorHead,
        trunk_kernel: str = "python",
    ) -> None:
        super().__init__()
        self.encoder = encoder
        self.trunk = MLP(
            obs_dim + encoder.output_dim, hidden_sizes, _task_inputs(encoder), trunk_kernel
        )
        self.head = head

    def forward(
        self, obs: Tensor, task: Tensor | None, history: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        """``(mean, log_std)`` of the pre-tanh Gaussian, each ``[B, A]``."""
        mean, log_std = self._gaussian(obs, task, history)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def _gaussian(
        self, obs: Tensor, task: Tensor | None, history: Tensor | None
    ) -> tuple[Tensor, Tensor]:
        """:meth:`forward`'s mean and log-std, the log-std not yet clamped."""
        z = self.encoder(task, history)
        x = concat_context(obs, z)
        if isinstance(self.head, SingleActorHead):  # the head's layer in the trunk's kernel
            out = self.trunk.forward_with_output(
                x, task, self.head.linear, self.head.member_batched
            )
            mean, log_std = out.chunk(2, dim=-1)
            return mean, log_std
        return self.head(self.trunk(x, task), task)

    def sample(
        self, obs: Tensor, task: Tensor | None, history: Tensor | None, noise: Tensor
    ) -> tuple[Tensor, Tensor]:
        """A reparameterised action ``[B, A]`` and its log-probability ``[B]``.

        ``noise: [B, A]`` is the standard normal draw; the caller draws it from the run's own
        generator, so that an agent's random stream is the same alone and in a population.
        """
        mean, log_std = self._gaussian(obs, task, history)
        if self.trunk.fused and mean.dim() == 2 and kernel_applies(mean):  # model.trunk_kernel
            action, log_prob = over_members(_squashed_sample, mean, log_std, noise)
            return action, log_prob
        return squashed_sample_ops(mean, log_std, noise)

    def act(
        self, obs: Tensor, task: Tensor | None, history: Tensor | None, noise: Tensor | None
    ) -> Tensor:
        """The action to execute: a sample with ``noise`` (``[B, A]``), or the tanh of the mean
        when ``noise`` is None (deterministic). No log-probability is computed."""
        mean, log_std = self(obs, task, history)
        if noise is None:
            return torch.tanh(mean)
        return torch.tanh(mean + log_std.exp() * noise)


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
        trunk_kernel: str = "python",
    ) -> None:
        super().__init__()
        self.encoder = encoder
        self.ensemble_size = ensemble_size
        self.trunk = EnsembleMLP(
            ensemble_size,
            obs_dim + act_dim + encoder.output_dim,
            hidden_sizes,
            _task_inputs(encoder),
            trunk_kernel,
        )
        self.head = head

    def forward(
        self,
        obs: Tensor,
        action: Tensor,
        task: Tensor | None,
        history: Tensor | None,
        context: Tensor | None = None,
    ) -> Tensor:
        """Q-values ``[E, B]``; ``context``: this critic's ``encoder(task, history)`` when the
        caller already has it (then the encoder is not run again)."""
        z = self.encoder(task, history) if context is None else context
        return self.q_values(obs, action, z, task)

    def q_values(
        self, obs: Tensor, action: Tensor, z: Tensor | None, task: Tensor | None
    ) -> Tensor:
        """Q-values ``[E, B]`` from an already computed context ``z`` (``encoder(task, history)``).

        SAC evaluates the critic on the same windows for the data action and the policy action;
        encoding once and reusing ``z`` saves a recurrent pass.
        """
        # one copy, one input for the whole ensemble
        x = torch.cat([obs, action] if z is None else [obs, action, z], dim=-1)
        if isinstance(self.head, SingleCriticHead):  # the head's layer in the trunk's kernel
            return self.trunk.forward_with_output(x, task, self.head.linear)
        return self.head(self.trunk(x, task), task)


def squashed_sample_ops(mean: Tensor, log_std: Tensor, noise: Tensor) -> tuple[Tensor, Tensor]:
    """:meth:`Actor.sample`'s action and log-probability as torch ops, from the mean and the
    unclamped log-std (without the kernel, or under transforms other than a population's
    ``vmap``)."""
    log_std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
    pre_tanh = mean + log_std.exp() * noise
    action = torch.tanh(pre_tanh)
    gaussian_log_prob = (-0.5 * noise.pow(2) - log_std - _HALF_LOG_2PI).sum(-1)
    # log(1 - tanh(u)^2), written stably: 2 * (log 2 - u - softplus(-2u)).
    squash_correction = (2.0 * (math.log(2.0) - pre_tanh - F.softplus(-2.0 * pre_tanh))).sum(-1)
    return action, gaussian_log_prob - squash_correction


def _squashed_sample(mean: Tensor, log_std: Tensor, noise: Tensor) -> tuple[Tensor, Tensor]:
    """:meth:`Actor.sample`'s action and log-probability from the unclamped log-std, for the
    members in front (``[M, B, A]`` each), as one node of the compiled kernel
    (``kernels/sample.cpp``): one pass over the entries forward and one backward, where the
    torch ops are about twenty elementwise passes each way (32 members' samples forward and
    backward: 0.43 ms against 0.75, ``benchmarks/sample_kernel.py``; ``benchmarks/README.md``,
    twenty-fourth session). It rounds
    otherwise than torch's ops (its own exp, log and tanh: about 1e-7 absolute)."""
    action, log_prob = fused_gru._kernel().squashed_sample(
        mean, log_std, noise, LOG_STD_MIN, LOG_STD_MAX
    )
    return action, log_prob


def _task_inputs(encoder: ContextEncoder) -> int:
    """How many of a trunk's last inputs are a one-hot task ID that it reads as a lookup of
    their weights (TaskID beyond ``ONE_HOT_MAX_TASKS`` tasks: its ``num_tasks``)."""
    return encoder.num_tasks if isinstance(encoder, TaskIdEncoder) and encoder.as_rows else 0


def _make_encoder(spec: ModelSpec, obs_dim: int, act_dim: int, num_tasks: int) -> ContextEncoder:
    if spec.encoder == "none":
        return NoContext()
    if spec.encoder == "taskid":
        return TaskIdEncoder(num_tasks)
    if spec.encoder == "rnn":
        return GRUEncoder(tuple_dim(obs_dim, act_dim), spec.context_size, kernel=spec.gru_kernel)
    if spec.encoder == "tx":
        return TransformerEncoder(
            tuple_dim(obs_dim, act_dim),
            context_size=spec.context_size,
            hidden_size=spec.tx_hidden_size,
            num_heads=spec.tx_heads,
            num_layers=spec.tx_layers,
            positional=spec.tx_positional,
            token_embedding=spec.tx_token_embedding,
            history_length=spec.history_length,
            dropout=spec.tx_dropout,
            kernel=spec.tx_kernel,
        )
    raise ValueError(f"model.encoder: unknown encoder {spec.encoder!r}")


def _make_heads(
    spec: ModelSpec, hidden: int, act_dim: int, num_tasks: int, ensemble_size: int
) -> tuple[ActorHead, CriticHead]:
    if spec.head == "single":
        return SingleActorHead(hidden, act_dim), SingleCriticHead(ensemble_size, hidden)
    num_heads = spec.num_heads or num_tasks
    if spec.head == "multi":
        if num_heads < num_tasks:
            raise ValueError(
                f"model.num_heads: a multi-head model needs one head per task "
                f"({num_heads} < {num_tasks})"
            )
        return (
            MultiActorHead(hidden, act_dim, num_heads),
            MultiCriticHead(ensemble_size, hidden, num_heads),
        )
    if spec.head == "tamh":
        return (
            TAMHActorHead(hidden, act_dim, num_heads),
            TAMHCriticHead(ensemble_size, hidden, num_heads),
        )
    raise ValueError(f"model.head: unknown head {spec.head!r} (valid: {', '.join(HEADS)})")


def build_actor_critic(
    spec: ModelSpec, obs_dim: int, act_dim: int, num_tasks: int
) -> tuple[Actor, TwinCritic]:
    """Fresh actor and twin critic, each with its own encoder (and heads: ``spec.num_heads``, by
    default ``num_tasks``, of them for the ``multi`` and ``tamh`` heads)."""
    ensemble_size = 2
    actor_head, critic_head = _make_heads(
        spec, spec.hidden_sizes[-1], act_dim, num_tasks, ensemble_size
    )
    actor = Actor(
        obs_dim,
        _make_encoder(spec, obs_dim, act_dim, num_tasks),
        spec.hidden_sizes,
        actor_head,
        spec.trunk_kernel,
    )
    critic = TwinCritic(
        obs_dim,
        act_dim,
        _make_encoder(spec, obs_dim, act_dim, num_tasks),
        spec.hidden_sizes,
        critic_head,
        ensemble_size,
        spec.trunk_kernel,
    )
    return actor, critic


def activate_task_heads(
    actor: Actor,
    critic: TwinCritic,
    critic_target: TwinCritic,
    task: int,
    generator: torch.Generator | None = None,
) -> bool:
    """ "Spawn" the heads of ``task`` at its first appearance (MH); a no-op for other heads.

    Re-initialises the actor's and the critic's head of ``task`` if they were never activated,
    and gives the target critic the same fresh head (as the initial deep copy does for the whole
    critic). Returns True if the heads were new. Draws from ``generator`` (default: the global
    torch RNG). See :mod:`tacrl.models.heads` ("Spawning MH heads") for why this is exact.
    """
    fresh_actor = actor.head.activate(task, generator)
    fresh_critic = critic.head.activate(task, generator)
    if fresh_critic:
        critic_target.head.copy_head_from(critic.head, task)
    return fresh_actor or fresh_critic
