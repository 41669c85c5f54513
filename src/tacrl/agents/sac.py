"""Soft Actor-Critic (Haarnoja et al., 2018) over the models of :mod:`tacrl.models`.

One implementation serves a single run and a population of runs trained in lockstep:

- :meth:`SACNetworks.forward` is the whole loss, top to bottom: the critic's soft Bellman
  regression, the actor's soft value, the entropy coefficient's loss. It is a pure function of
  the parameters it is called with (``torch.func.functional_call``): autograd of it gives one
  agent's gradients, and autograd through its ``vmap`` over stacked parameters those of ``K``
  agents at once.
- :class:`AgentTable` holds the trained state of ``N`` agents as rows of flat tensors
  (parameters, target critic, Adam moments, step counts and every per-agent hyperparameter).
  :meth:`AgentTable.step` is the rest of an update for any set of rows: gradient-norm clipping,
  the divergence guard, Adam and the Polyak update of the target critic, all as row-wise tensor
  ops, so per-agent learning rates, clipping norms, tau and entropy settings cost nothing extra.
- :class:`SAC` is one agent: its networks are views of one row of a table (its own table of one
  row, or a population's, see :mod:`tacrl.population`). Its :meth:`SAC.update` is the loss's
  gradient plus the table step; :class:`tacrl.population.PopulationLearner` runs the same two
  for many agents with ``vmap``.

The agent knows nothing about tasks or buffers: it receives a :class:`~tacrl.batch.Batch` and
reports diagnostics as (unsynchronised) tensors, which the runner reads only when it logs. Its
random draws (the policy's Gaussian noise, the base seed of an update's transformer dropout)
come from the run's own generator, never from the global RNG, so an agent computes the same
numbers alone and in a population.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, TypeVar

import torch
from torch import Tensor, nn

from tacrl.batch import Batch
from tacrl.config import SACConfig
from tacrl.errors import DivergenceError
from tacrl.models.dropout import DropoutSeeds
from tacrl.models.functional import Rebinding
from tacrl.models.networks import Actor, ModelSpec, TwinCritic, build_actor_critic

ADAM_BETAS = (0.9, 0.999)
ADAM_EPS = 1e-8
CLIP_EPS = 1e-6  # as torch.nn.utils.clip_grad_norm_: coefficient max_norm / (norm + 1e-6)

ROW_ALIGNMENT = 16  # floats: 64 bytes

# Per-agent hyperparameters held by the table (one float per row each).
HYPER_FIELDS = ("lr", "gamma", "tau", "max_grad_norm", "auto_entropy", "target_entropy")

# Quantities watched by the divergence guard, in computation order (the first non-finite one
# is named in the error).
WATCHED = ("q_values", "target_q", "critic_loss", "log_prob", "actor_loss", "alpha_loss")


class SACNetworks(nn.Module):
    """Actor, twin critic, target critic and ``log_alpha`` of one agent, and the SAC loss.

    Parameter names are the table's layout: ``actor.*``, ``critic.*`` and ``log_alpha`` are
    trained; ``critic_target.*`` follows the critic by Polyak averaging.
    """

    def __init__(self, actor: Actor, critic: TwinCritic, log_alpha: float) -> None:
        super().__init__()
        self.actor = actor
        self.critic = critic
        self.critic_target = copy.deepcopy(critic)
        self.log_alpha = nn.Parameter(torch.tensor(log_alpha))
        # Calls on other parameters: the whole loss on a table's rows (functional_loss) and
        # the actor loss's frozen critic.
        self.rebinding = Rebinding(self)
        self.critic_rebinding = Rebinding(critic)
        # The encoders whose dropout a loss seeds (the transformer's; see forward).
        self.dropout_slots = [m for m in self.modules() if hasattr(m, "dropout_seeds")]

    def forward(
        self,
        data: dict[str, Tensor],
        hyper: dict[str, Tensor],
        part: str,
        frozen_critic: dict[str, Tensor] | None = None,
        diagnostics: bool = True,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """The loss of ``part`` (``"joint"``, ``"critic"`` or ``"actor"``) and diagnostics.

        ``data``: the batch fields (:class:`~tacrl.batch.Batch` names) plus ``weight: [B]``
        (1 for a real sample, 0 for padding: an agent with a smaller batch than its population's
        is padded; absent: all real) and the Gaussian draws ``noise_next``, ``noise: [B, A]``.
        ``hyper``: this agent's :data:`HYPER_FIELDS`, scalars. Every mean is over the real
        samples only.
        ``frozen_critic``: the critic parameters the actor loss sees (the updated critic in
        ``sequential`` order); by default this call's own critic, detached.

        The critic parameters never get a gradient from the actor loss (they are detached), and
        the actor never gets one from the critic loss (the target is computed without
        gradients), so one gradient of the ``joint`` sum gives each network exactly its own.

        ``diagnostics=False``: only ``loss`` and ``alpha`` in the returned dict (a run builds
        the rest only on the steps it logs; the losses and gradients are the same).

        ``data["dropout_seed"]`` (an int64 scalar, the agent's :meth:`SAC.draw_dropout_seed`):
        the base seed of the loss's dropout calls (:class:`~tacrl.models.dropout.DropoutSeeds`,
        shared by the encoders, taken in the order the calls run); absent: each call draws its
        seed from the global generator.
        """
        base = data.get("dropout_seed")
        if base is None or not self.dropout_slots:
            return self._loss(data, hyper, part, frozen_critic, diagnostics)
        seeds = DropoutSeeds(base)
        for encoder in self.dropout_slots:
            encoder.dropout_seeds = seeds
        try:
            return self._loss(data, hyper, part, frozen_critic, diagnostics)
        finally:
            for encoder in self.dropout_slots:
                encoder.dropout_seeds = None

    def _loss(
        self,
        data: dict[str, Tensor],
        hyper: dict[str, Tensor],
        part: str,
        frozen_critic: dict[str, Tensor] | None,
        diagnostics: bool,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """:meth:`forward`'s loss, with the dropout seeds in place."""
        weight = data.get("weight")
        if weight is None:  # every sample is real: sums need no weights (x * 1 is x exactly)
            count: Tensor | float = float(data["reward"].shape[-1])

            def weighted_sum(x: Tensor) -> Tensor:
                return x.sum()
        else:
            count = weight.sum().clamp(min=1.0)  # an agent without data this step: no NaN

            def weighted_sum(x: Tensor) -> Tensor:
                return (x * weight).sum()

        task, history = data.get("task"), data.get("history")
        alpha = self.log_alpha.detach().exp()
        losses: dict[str, Tensor] = {}
        aux: dict[str, Tensor] = {"alpha": alpha}
        critic_context: Tensor | None = None

        if part in ("joint", "critic"):
            # Critic: regress both Q-networks on the soft Bellman target of the target critic.
            with torch.no_grad():
                next_action, next_log_prob = self.actor.sample(
                    data["next_obs"], task, data.get("next_history"), data["noise_next"]
                )
                next_q = self.critic_target(
                    data["next_obs"], next_action, task, data.get("next_history")
                ).amin(0)
                target_q = data["reward"] + hyper["gamma"] * (1.0 - data["terminated"]) * (
                    next_q - alpha * next_log_prob
                )
            critic_context = self.critic.encoder(task, history)
            q = self.critic(data["obs"], data["action"], task, history, critic_context)  # [2, B]
            critic_loss = 0.5 * weighted_sum((q - target_q).pow(2)) / count
            losses["critic"] = critic_loss
            if diagnostics:
                q_mean = weighted_sum(q.detach()) / (2 * count)
                q_var = weighted_sum((q.detach() - q_mean).pow(2)) / (2 * count - 1)
                aux.update(
                    critic_loss=critic_loss.detach(),
                    q_mean=q_mean,
                    q_std=q_var.sqrt(),
                    target_q_mean=weighted_sum(target_q) / count,
                    q_values=q.detach(),
                    target_q=target_q,
                )

        if part in ("joint", "actor"):
            # Actor: maximise the critic's soft value. The critic is frozen here, so the actor
            # loss sends gradients only through the action.
            frozen_context = None
            if frozen_critic is None:
                frozen_critic = {n: p.detach() for n, p in self.critic.named_parameters()}
                # The frozen critic is then this call's own: on the same window its context is
                # the critic loss's, detached (the same numbers without a second encoder pass),
                # unless the encoder draws dropout.
                if critic_context is not None and not self.critic.encoder.stochastic:
                    frozen_context = critic_context.detach()
            action, log_prob = self.actor.sample(data["obs"], task, history, data["noise"])
            q_pi = self.critic_rebinding.call(
                frozen_critic, data["obs"], action, task, history, frozen_context
            ).amin(0)
            actor_loss = weighted_sum(alpha * log_prob - q_pi) / count
            # Entropy coefficient: move the policy entropy towards the target (default -|A|).
            # An agent with a fixed coefficient has a zero loss here, hence a zero gradient and
            # no Adam movement; ``where`` keeps a fixed alpha of 0 (log -inf) from making a NaN.
            alpha_term = -(self.log_alpha * (log_prob.detach() + hyper["target_entropy"]))
            alpha_loss = torch.where(
                hyper["auto_entropy"] > 0, weighted_sum(alpha_term) / count, 0.0
            )
            losses["actor"] = actor_loss
            losses["alpha"] = alpha_loss
            if diagnostics:
                aux.update(
                    actor_loss=actor_loss.detach(),
                    alpha_loss=alpha_loss.detach(),
                    entropy=-weighted_sum(log_prob.detach()) / count,
                    log_prob=log_prob.detach(),
                )
        total = sum(losses.values())
        assert isinstance(total, Tensor)
        aux["loss"] = total.detach()
        return total, aux


@dataclass(frozen=True)
class Layout:
    """Where each trained parameter of an agent lies in a table row: names, shapes, offsets.

    A row is ``[actor parameters | log_alpha | critic parameters]``: what the actor part of an
    update trains (actor and entropy coefficient) and what the critic part trains are two
    contiguous column ranges. The target row holds the target critic in the critic's order.
    """

    names: tuple[str, ...]
    shapes: tuple[torch.Size, ...]
    offsets: tuple[int, ...]
    actor_size: int
    critic_size: int

    @staticmethod
    def of(nets: SACNetworks) -> Layout:
        names: list[str] = []
        shapes: list[torch.Size] = []
        offsets: list[int] = []
        offset = 0
        sizes = {"actor": 0, "critic": 0}

        def add(name: str, shape: torch.Size) -> None:
            nonlocal offset
            names.append(name)
            shapes.append(shape)
            offsets.append(offset)
            offset += shape.numel()

        for name, p in nets.actor.named_parameters():
            add(f"actor.{name}", p.shape)
            sizes["actor"] += p.numel()
        add("log_alpha", torch.Size([]))
        for name, p in nets.critic.named_parameters():
            add(f"critic.{name}", p.shape)
            sizes["critic"] += p.numel()
        return Layout(tuple(names), tuple(shapes), tuple(offsets), sizes["actor"], sizes["critic"])

    @property
    def used(self) -> int:
        """Columns holding parameters."""
        return self.actor_size + 1 + self.critic_size

    @property
    def size(self) -> int:
        """Row length: :attr:`used` rounded up to 16 floats, so that every row of a table
        starts 64-byte aligned, as a lone agent's does: CPU matmul kernels can take other
        paths (and round differently) for misaligned operands."""
        return -(-self.used // ROW_ALIGNMENT) * ROW_ALIGNMENT

    @property
    def actor_slice(self) -> slice:
        """The actor's columns (without log_alpha)."""
        return slice(0, self.actor_size)

    @property
    def critic_slice(self) -> slice:
        return slice(self.actor_size + 1, self.used)

    def part_slice(self, part: str) -> slice:
        """The columns a part of an update trains: everything, the critic, or actor + alpha."""
        return {
            "joint": slice(0, self.size),
            "critic": self.critic_slice,
            "actor": slice(0, self.actor_size + 1),
        }[part]

    def views(self, flat: Tensor, names: Iterable[str] | None = None) -> dict[str, Tensor]:
        """Named views ``[*lead, *shape]`` of ``flat: [*lead, size]`` (no copies)."""
        lead = flat.shape[:-1]
        wanted = set(self.names if names is None else names)
        return {
            name: flat[..., off : off + shape.numel()].view(torch.Size([*lead, *shape]))
            for name, shape, off in zip(self.names, self.shapes, self.offsets, strict=True)
            if name in wanted
        }

    def critic_views(self, flat: Tensor) -> dict[str, Tensor]:
        """The critic's parameters in ``flat: [*lead, size]`` named as the critic module's own
        (without the ``critic.`` prefix): what the actor loss's frozen critic is called with."""
        names = [name for name in self.names if name.startswith("critic.")]
        return {name[len("critic.") :]: view for name, view in self.views(flat, names).items()}

    def target_views(self, flat: Tensor) -> dict[str, Tensor]:
        """Named views of a target row ``[*lead, critic_size]`` as ``critic_target.*``."""
        base = self.critic_slice.start
        return {
            "critic_target" + name[len("critic") :]: flat[
                ..., off - base : off - base + shape.numel()
            ].view(torch.Size([*flat.shape[:-1], *shape]))
            for name, shape, off in zip(self.names, self.shapes, self.offsets, strict=True)
            if name.startswith("critic.")
        }

    def flatten(self, grads: dict[str, Tensor], lead: int) -> Tensor:
        """Gradients by name (``[lead, *shape]`` each) to one ``[lead, size]`` tensor."""
        parts = [grads[name].reshape(lead, -1) for name in self.names]
        if self.size > self.used:
            parts.append(parts[0].new_zeros(lead, self.size - self.used))
        return torch.cat(parts, dim=1)


class AgentTable:
    """The trained state of ``N`` agents sharing one :class:`Layout`, as rows of flat tensors.

    ``params``/``adam_m``/``adam_v``: ``[N, size]``; ``target``: ``[N, critic_size]``;
    ``adam_step``: ``[N]``; one ``[N]`` tensor per hyperparameter in :data:`HYPER_FIELDS`. An
    agent's modules are views of its row, so what the table's step writes is what the agent acts
    with, and reading or saving a row needs no bookkeeping.
    """

    def __init__(self, layout: Layout, rows: int, device: torch.device) -> None:
        self.layout = layout
        self.rows = rows
        self.device = device
        self.params = torch.zeros(rows, layout.size, device=device)
        self.target = torch.zeros(rows, layout.critic_size, device=device)
        self.adam_m = torch.zeros_like(self.params)
        self.adam_v = torch.zeros_like(self.params)
        self.adam_step = torch.zeros(rows, device=device)
        # The step counts as Python floats too: rows that share a learning rate and a step
        # count take one optimiser call, decided without reading the tensor back.
        self.step_values = [0.0] * rows
        self.hyper = {name: torch.zeros(rows, device=device) for name in HYPER_FIELDS}
        # The same values as Python floats: the optimiser groups rows by learning rate and
        # skips clipping when no row clips, without reading tensors back.
        self.hyper_values = {name: [0.0] * rows for name in HYPER_FIELDS}
        # While set (record_applied), a ``[N, size]`` buffer into which :meth:`step` writes the
        # absolute gradient each step applies to its part's columns (the parameter-movement
        # diagnostic's input); None: not recorded.
        self.applied: Tensor | None = None
        self._applied_buffer: Tensor | None = None

    def record_applied(self) -> Tensor:
        """Make the following steps record what they apply into :attr:`applied`, returned
        (``applied = None`` stops it). The buffer is allocated once per table and reused: the
        bookkeeping runs every step, and at [400, 400] fresh parameter-sized tensors cost more
        in allocation (page faults) than in arithmetic. Zeros at first: the rows' alignment
        columns, in no part, are never written."""
        if self._applied_buffer is None:
            self._applied_buffer = torch.zeros_like(self.params)
        self.applied = self._applied_buffer
        return self.applied

    def param_views(self) -> dict[str, Tensor]:
        return self.layout.views(self.params)

    def target_param_views(self) -> dict[str, Tensor]:
        return self.layout.target_views(self.target)

    def set_hyper(self, row: int, values: dict[str, float]) -> None:
        """Set row ``row``'s hyperparameters (:data:`HYPER_FIELDS`)."""
        for name, value in values.items():
            self.hyper[name][row] = value
            self.hyper_values[name][row] = float(value)

    def row_hyper(self, row: int) -> dict[str, float]:
        return {name: values[row] for name, values in self.hyper_values.items()}

    @torch.no_grad()
    def step(
        self, grads: Tensor, part: str, active: Tensor | None, first_part: bool = True
    ) -> dict[str, Tensor]:
        """Apply one optimiser step for ``part`` (``joint``, ``critic`` or ``actor``).

        ``grads: [N, size]``; ``active``: None (every row moves, the common case) or ``[N]``
        bool (the other rows are left exactly as they were). Per row: the actor's and the
        critic's gradient norms are clipped to ``max_grad_norm`` (0: not clipped; the norm is
        reported either way), Adam moves the part's columns with the row's learning rate, and
        after a ``joint`` or ``actor`` part the target critic moves ``tau`` of the way to the
        critic. ``first_part``: the Adam step count advances (once per update, also in
        sequential order). Returns the norms before clipping.

        Adam is torch's fused kernel, called on each row's columns (rows grouped by learning
        rate, one call per distinct rate): one pass over memory per row, and a row's numbers
        do not depend on which other rows share the call, so an agent steps identically alone
        and in a population.
        """
        layout = self.layout
        columns = layout.part_slice(part)
        norms = {
            "actor_grad_norm": grads[:, layout.actor_slice].norm(dim=1),
            "critic_grad_norm": grads[:, layout.critic_slice].norm(dim=1),
        }
        if any(value > 0 for value in self.hyper_values["max_grad_norm"]):
            max_norm = self.hyper["max_grad_norm"]
            clipping = max_norm > 0
            for key, cols in (
                ("actor_grad_norm", layout.actor_slice),
                ("critic_grad_norm", layout.critic_slice),
            ):
                coef = (max_norm / (norms[key] + CLIP_EPS)).clamp(max=1.0)
                grads[:, cols] *= torch.where(clipping, coef, 1.0).unsqueeze(1)

        if self.applied is not None:
            # What Adam takes in (after clipping): the update's applied gradient, exactly.
            torch.abs(grads[:, columns], out=self.applied[:, columns])
        rows = range(self.rows) if active is None else active.nonzero().flatten().tolist()
        if first_part:
            if active is None:
                self.adam_step += 1.0
            else:
                self.adam_step.add_(active.float())
            for row in rows:
                self.step_values[row] += 1.0
        beta1, beta2 = ADAM_BETAS
        for lr, blocks in self._adam_blocks(rows, columns).items():
            torch._fused_adam_(
                [self.params[block] for block in blocks],
                [grads[block] for block in blocks],
                [self.adam_m[block] for block in blocks],
                [self.adam_v[block] for block in blocks],
                [],
                [self.adam_step[block[0].start : block[0].start + 1] for block in blocks],
                lr=lr,
                beta1=beta1,
                beta2=beta2,
                weight_decay=0.0,
                eps=ADAM_EPS,
                amsgrad=False,
                maximize=False,
            )

        if part in ("joint", "actor"):
            # Target critic: Polyak averaging, target <- target + tau * (critic - target).
            tau = self.hyper["tau"] if active is None else self.hyper["tau"] * active.float()
            self.target.lerp_(self.params[:, layout.critic_slice], tau.unsqueeze(1))
        return norms

    def _adam_blocks(
        self, rows: Iterable[int], columns: slice
    ) -> dict[float, list[tuple[slice, slice]]]:
        """The optimiser calls of a step: per learning rate, the (rows, columns) blocks it
        moves, each a contiguous tensor with one step count. When ``columns`` is the whole row
        (a ``joint`` update), consecutive rows with the same learning rate and step count form
        one block; otherwise every row is its own block. The kernel's arithmetic is elementwise
        (rows are 16-float aligned, so no row ends in a vector's tail): a row moves bit for bit
        the same in a block as alone, and one call over a population's rows costs half as much
        as a call with a tensor per row (K 32: 260 against 565 us)."""
        whole = columns.start == 0 and columns.stop == self.layout.size
        lrs, steps = self.hyper_values["lr"], self.step_values
        blocks: dict[float, list[tuple[slice, slice]]] = {}
        start, previous = -1, -2  # no open block
        for row in [*rows, -1]:
            if (
                whole
                and row >= 0
                and row == previous + 1
                and lrs[row] == lrs[start]
                and steps[row] == steps[start]
            ):
                previous = row
                continue
            if start >= 0:
                blocks.setdefault(lrs[start], []).append(
                    (slice(start, previous + 1), slice(None) if whole else columns)
                )
            start = previous = row
        return blocks

    def row_state(self, row: int) -> dict[str, Tensor]:
        """Copies of one row (for checkpoints)."""
        return {
            "params": self.params[row].clone(),
            "target": self.target[row].clone(),
            "adam_m": self.adam_m[row].clone(),
            "adam_v": self.adam_v[row].clone(),
            "adam_step": self.adam_step[row].clone(),
        }

    @torch.no_grad()
    def load_row(self, row: int, state: dict[str, Tensor]) -> None:
        for name in ("params", "target", "adam_m", "adam_v", "adam_step"):
            getattr(self, name)[row].copy_(state[name])
        self.step_values[row] = float(state["adam_step"])


def hyperparameters(config: SACConfig, act_dim: int) -> dict[str, float]:
    """An agent's :data:`HYPER_FIELDS` values from its SAC config."""
    return {
        "lr": config.lr,
        "gamma": config.gamma,
        "tau": config.tau,
        "max_grad_norm": float(config.max_grad_norm or 0.0),
        "auto_entropy": float(bool(config.auto_entropy)),
        "target_entropy": (
            -float(act_dim) if config.target_entropy is None else float(config.target_entropy)
        ),
    }


def batch_fields(batch: Batch) -> dict[str, Tensor]:
    """The batch's fields that :meth:`SACNetworks.forward` reads, by name (None left out)."""
    names = ("obs", "action", "reward", "next_obs", "terminated", "task", "history", "next_history")
    return {name: value for name in names if (value := getattr(batch, name)) is not None}


def loss_data(
    batch: Batch,
    weight: Tensor | None,
    noise_next: Tensor,
    noise: Tensor,
    dropout_seed: Tensor | None = None,
) -> dict[str, Tensor]:
    """The ``data`` argument of :meth:`SACNetworks.forward` (fields that are None left out;
    ``weight`` None: every sample is real; ``dropout_seed`` None: dropout seeded from the
    global generator)."""
    data = batch_fields(batch)
    data.update(noise_next=noise_next, noise=noise)
    if weight is not None:
        data["weight"] = weight
    if dropout_seed is not None:
        data["dropout_seed"] = dropout_seed
    return data


def sac_gradients(
    nets: Callable[..., tuple[Tensor, dict[str, Tensor]]],
    trained: dict[str, Tensor],
    data: dict[str, Tensor],
    hyper: dict[str, Tensor],
    part: str,
    frozen_critic: dict[str, Tensor] | None = None,
    diagnostics: bool = True,
) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
    """One agent's gradients of the ``part`` loss (``nets``: :class:`SACNetworks`, or its
    compiled forward) with respect to the parameters ``trained``
    (the leaves its modules hold, by name; a parameter the loss does not reach gets zeros)
    and the diagnostics, by autograd.

    A population computes the same function by autograd through the ``vmap`` of
    :func:`functional_loss` over stacked parameters
    (:meth:`tacrl.population.PopulationLearner.update`); on CPU both give the same numbers
    (tested), and one agent takes this unbatched path, which saves the batching rules' cost.
    """
    loss, aux = nets(data, hyper, part, frozen_critic, diagnostics)
    grads = torch.autograd.grad(loss, list(trained.values()), allow_unused=True)
    return {
        name: torch.zeros_like(p) if g is None else g
        for (name, p), g in zip(trained.items(), grads, strict=True)
    }, aux


LossFn = TypeVar("LossFn", bound=Callable[..., Any])


def compiled(loss: LossFn) -> LossFn:
    """``loss`` through ``torch.compile`` (``sac.compile``): a lone agent's loss module, or a
    population's ``vmap(grad(...))`` of it. Compiled on first call, once per input shape;
    AOTAutograd compiles the backward pass too."""
    # The GRU encoder keeps its parameters in an nn.GRU (their names are the layout's) but
    # never calls it; dynamo would split the graph at the module unless allowed.
    torch._dynamo.config.allow_rnn = True
    return torch.compile(loss, dynamic=False)  # type: ignore[return-value]


def functional_loss(
    nets: SACNetworks,
    part: str,
    trained: dict[str, Tensor],
    target: dict[str, Tensor],
    data: dict[str, Tensor],
    hyper: dict[str, Tensor],
    frozen_critic: dict[str, Tensor] | None = None,
) -> tuple[Tensor, dict[str, Tensor]]:
    """:meth:`SACNetworks.forward` as a pure function of the parameters (for ``torch.func``)."""
    return nets.rebinding.call((trained, target), data, hyper, part, frozen_critic)


@dataclass(frozen=True)
class Padding:
    """The shapes an agent's networks are built in inside a population of mixed shapes: the
    widest member's hidden sizes; for a transformer, the longest history (None: the model's
    own; a GRU's is never padded, since it runs over the padding); for a TaskID encoder, the
    largest number of tasks (the one-hot's width); for MH heads, the largest number of heads
    (None: the model's own; TAMH's are never padded, since it chooses among all of them)."""

    hidden_sizes: tuple[int, ...]
    history_length: int | None = None
    num_tasks: int | None = None
    num_heads: int | None = None

    def fits(self, model: ModelSpec, num_tasks: int) -> bool:
        """Whether ``model`` (of ``num_tasks`` tasks) already has these shapes (nothing to pad)."""
        return (
            tuple(self.hidden_sizes) == tuple(model.hidden_sizes)
            and self.history_length in (None, model.history_length)
            and self.num_tasks in (None, num_tasks)
            and self.num_heads in (None, model.num_heads or num_tasks)
        )


class SAC:
    """One twin-critic SAC agent with a tanh-Gaussian policy and optional entropy tuning.

    ``generator`` draws the policy's Gaussian noise (acting and updates); by default one seeded
    from the global torch RNG. ``pad_to``: build the networks in these (larger) shapes, the
    extra units and position rows zero (they start and stay exactly zero), initialised exactly
    as the agent's own shapes would be: how a population holds agents of different widths and
    (transformer) history lengths.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        model: ModelSpec,
        config: SACConfig,
        num_tasks: int,
        device: torch.device | str = "cpu",
        generator: torch.Generator | None = None,
        pad_to: Padding | None = None,
    ) -> None:
        self.config = config
        self.model = model
        self.act_dim = act_dim
        self.device = torch.device(device)
        actor, critic = build_actor_critic(model, obs_dim, act_dim, num_tasks)
        alpha = config.initial_alpha()
        log_alpha = math.log(alpha) if alpha > 0 else -math.inf
        # A padded agent's own shapes (its single run's): what its checkpoints and snapshots
        # hold, so that they read like a single run's and resume inside any padding.
        self.own: OwnShapes | None = None
        if pad_to is not None and not pad_to.fits(model, num_tasks):
            self.own = OwnShapes.of(SACNetworks(actor, critic, log_alpha))
            actor, critic = _zero_padded(actor, critic, model, pad_to, obs_dim, act_dim, num_tasks)
        self.nets = SACNetworks(actor, critic, log_alpha).to(self.device)
        # The loss a lone agent's update calls: the module itself, or (sac.compile) its
        # compiled forward, whose backward AOTAutograd compiles too. Compiled on first use.
        self._loss: Callable[..., tuple[Tensor, dict[str, Tensor]]] = self.nets
        if config.compile:
            self._loss = compiled(self.nets)
        if generator is None:
            generator = torch.Generator(device=self.device)
            generator.manual_seed(int(torch.randint(0, 2**62, (1,))))
        self.generator = generator
        self.layout = Layout.of(self.nets)
        # An agent alone owns a table of one row; a population moves it into its own table.
        table = AgentTable(self.layout, 1, self.device)
        with torch.no_grad():
            for name, view in table.param_views().items():
                view[0].copy_(self.nets.get_parameter(name))
            for name, view in table.target_param_views().items():
                view[0].copy_(self.nets.get_parameter(name))
            table.set_hyper(0, hyperparameters(config, act_dim))
        self.own_table = table
        self.attach(table, 0)

    # --- where the parameters live ---------------------------------------------------------

    def attach(self, table: AgentTable, row: int) -> None:
        """Make ``table`` row ``row`` this agent's state: its modules become views of it.

        The row must already hold the agent's values (see :meth:`move_to`)."""
        self.table, self.row = table, row
        views = {
            **table.layout.views(table.params[row]),
            **table.layout.target_views(table.target[row]),
        }
        for name, view in views.items():
            module_name, _, leaf = name.rpartition(".")
            module = self.nets.get_submodule(module_name) if module_name else self.nets
            # Leaves that require grad: a lone agent's update takes gradients by autograd.
            module._parameters[leaf] = nn.Parameter(
                view, requires_grad=not name.startswith("critic_target")
            )
        self._trained = {name: self.nets.get_parameter(name) for name in table.layout.names}
        # Views of the row's hyperparameters (the table's step may change none of them; a
        # population's set_hyper writes through).
        self._hyper = {name: value[row] for name, value in table.hyper.items()}
        self.__dict__.pop("_part_gradients", None)  # built for the old leaves

    def __deepcopy__(self, memo: dict[int, Any]) -> SAC:
        """An independent agent in the same state, training exactly as this one would.

        ``copy.deepcopy`` of a module clones each ``nn.Parameter``'s data, so the copy's
        modules would no longer be views of its (copied) table: its optimiser would move the
        table while its loss kept reading the modules' old values. The copy is therefore
        re-attached to its table, and its loss rebuilt for its own modules (a compiled loss is
        compiled again, at its first call)."""
        clone = object.__new__(type(self))
        memo[id(self)] = clone
        for key, value in self.__dict__.items():
            if key not in ("_loss", "_part_gradients"):  # rebuilt below, for the copy's leaves
                clone.__dict__[key] = copy.deepcopy(value, memo)
        clone._loss = compiled(clone.nets) if clone.config.compile else clone.nets
        clone.attach(clone.table, clone.row)
        return clone

    @torch.no_grad()
    def move_to(self, table: AgentTable, row: int) -> None:
        """Copy this agent's whole state into ``table`` row ``row`` and attach to it."""
        state = self.table.row_state(self.row)
        table.load_row(row, state)
        table.set_hyper(row, self.table.row_hyper(self.row))
        self.attach(table, row)

    def detach_from_population(self) -> None:
        """Move back into the agent's own one-row table (a population drops it)."""
        if self.table is not self.own_table:
            self.move_to(self.own_table, 0)

    @property
    def actor(self) -> Actor:
        return self.nets.actor

    @property
    def critic(self) -> TwinCritic:
        return self.nets.critic

    @property
    def critic_target(self) -> TwinCritic:
        return self.nets.critic_target

    @property
    def log_alpha(self) -> Tensor:
        return self.nets.log_alpha

    @property
    def uses_task_id(self) -> bool:
        return self.model.needs_task_id

    @property
    def uses_history(self) -> bool:
        return self.model.needs_history

    # --- acting and learning -----------------------------------------------------------------

    @torch.no_grad()
    def act(
        self,
        obs: Tensor,
        task: Tensor | None = None,
        history: Tensor | None = None,
        deterministic: bool = False,
    ) -> Tensor:
        """Actions ``[N, A]`` in [-1, 1] for ``obs: [N, O]`` (plus task / window if used)."""
        noise = None if deterministic else self.draw_noise(obs.shape[0])
        return self.actor.act(obs, task, history, noise)

    def draw_noise(self, n: int) -> Tensor:
        """``[n, A]`` standard normal draws from the agent's generator."""
        return torch.randn(n, self.act_dim, generator=self.generator, device=self.device)

    def draw_dropout_seed(self) -> Tensor | None:
        """The base seed of an update's dropout masks (an int64 scalar) from the agent's
        generator, drawn after the update's noise; None for networks without dropout (then
        nothing is drawn, and their random stream is the noise's alone)."""
        if not any(encoder.stochastic for encoder in self.nets.dropout_slots):
            return None
        return torch.randint(
            0, 2**62, (), dtype=torch.int64, generator=self.generator, device=self.device
        )

    def update(self, batch: Batch, diagnostics: bool = True) -> dict[str, Tensor]:
        """One gradient step on critic, actor and entropy coefficient. Returns diagnostics
        (``diagnostics=False``: an empty dict, and none are computed: a run asks for them only
        on the steps it logs; the step itself is the same).

        ``update_order`` (see :class:`~tacrl.config.SACConfig`) decides when the critic moves:

        - ``joint``: all three losses are computed from the same pre-update parameters and
          applied in one optimiser step (the original softlearning implementation).
        - ``sequential``: the critic takes its step first and the actor loss is computed on the
          updated critic (the paper's code, Stable-Baselines3, CleanRL, SpinningUp).
        """
        if self.table is not self.own_table:
            raise RuntimeError(
                "this agent trains in a population: update it through the population"
            )
        n = len(batch)
        noise_next, noise = self.draw_noise(n), self.draw_noise(n)
        data = loss_data(batch, None, noise_next, noise, self.draw_dropout_seed())
        table, layout = self.table, self.layout
        parts = ("joint",) if self.config.update_order == "joint" else ("critic", "actor")
        out: dict[str, Tensor] = {}
        for i, part in enumerate(parts):
            # In the actor part, the actor loss sees the critic as just updated.
            frozen = layout.critic_views(table.params[0]) if part == "actor" else None
            trained, flat, views = self._part_gradients[part]
            grads, aux = sac_gradients(
                self._loss, trained, data, self._hyper, part, frozen, diagnostics
            )
            torch._foreach_copy_(views, list(grads.values()))
            # Divergence guard, one host sync: the sum is finite only if every gradient and the
            # loss are (or it overflows, at gradients near 1e38). A non-finite step is refused.
            if not math.isfinite(float(flat.sum() + aux["loss"])):
                _, aux = self.nets(data, self._hyper, part, frozen)  # every quantity, to name it
                raise DivergenceError(first_nonfinite(aux, flat[0], layout))
            norms = table.step(flat, part, None, first_part=i == 0)
            if diagnostics:
                aux.update({k: v[0] for k, v in own_norms(norms, part).items()})
                out.update(aux)
        return summarise(out, self.config.auto_entropy) if diagnostics else {}

    @functools.cached_property
    def _part_gradients(self) -> dict[str, tuple[dict[str, Tensor], Tensor, list[Tensor]]]:
        """Per update part: the leaves it trains (by name), a ``[1, size]`` gradient buffer
        (zero outside the part's columns) and the views of it the gradients are copied into,
        in the leaves' order. Copying into views replaces a ``cat`` of every gradient."""
        layout = self.layout
        prefixes = {"joint": ("",), "critic": ("critic.",), "actor": ("actor.", "log_alpha")}
        out = {}
        for part, starts in prefixes.items():
            names = [n for n in layout.names if n.startswith(starts)]
            flat = torch.zeros(1, layout.size, device=self.device)
            views = layout.views(flat[0], names)
            out[part] = ({n: self._trained[n] for n in names}, flat, [views[n] for n in names])
        return out

    def check_parameters(self) -> None:
        """Raise :class:`DivergenceError` if any trained parameter is non-finite."""
        row = self.table.params[self.row]
        layout = self.layout
        for name, columns in (
            ("actor", slice(0, layout.actor_size)),
            ("critic", layout.critic_slice),
        ):
            if not bool(torch.isfinite(row[columns]).all()):
                raise DivergenceError(f"{name} parameters")
        # A fixed alpha of 0 is log(alpha) = -inf by design; only a learned one can diverge.
        if self.config.auto_entropy and not bool(torch.isfinite(row[layout.actor_size])):
            raise DivergenceError("entropy coefficient")

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue training exactly (its table row: networks, target,
        Adam moments and step count, and its buffers), in the agent's own shapes: a padded
        agent's state is its single run's (the padding is zero), which an agent of the same
        config loads inside any padding or none."""
        row = self.table.row_state(self.row)
        buffers = dict(self.nets.named_buffers())
        if self.own is not None:
            row = {name: self.own_row(value, name) for name, value in row.items()}
            buffers = {name: _leading(b, self.own.buffers[name]) for name, b in buffers.items()}
        buffers = {name: b.clone() for name, b in buffers.items()}  # compact copies
        return {"row": row, "buffers": buffers, "shapes": "own"}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Load a :meth:`state_dict` (or one of a checkpoint written before states were saved
        in their own shapes: in the shapes the agent is built in)."""
        row, buffers = state["row"], state["buffers"]
        own = self.own is not None and state.get("shapes") == "own"
        if own:
            row = {name: self.padded_row(value, name) for name, value in row.items()}
        self.table.load_row(self.row, row)
        with torch.no_grad():
            for name, b in self.nets.named_buffers():
                # the padding's part of a buffer (a longer position table) stays as built
                saved = buffers[name]
                (_leading(b, saved.shape) if own else b).copy_(saved)

    def own_row(self, flat: Tensor, field: str = "params") -> Tensor:
        """A row of this agent's table (``field``: ``"target"`` for a target row; a row of
        ``adam_step`` passes as it is) in the agent's own layout (itself if not padded)."""
        if self.own is None or field == "adam_step":
            return flat
        return relaid(flat, self.layout, self.own.layout, field == "target")

    def padded_row(self, flat: Tensor, field: str = "params") -> Tensor:
        """The inverse of :meth:`own_row`: an own-layout row in the table's, padding zero."""
        if self.own is None or field == "adam_step":
            return flat
        return relaid(flat, self.own.layout, self.layout, field == "target")

    def actor_state(self) -> dict[str, Tensor]:
        """Copies of the actor's parameters and buffers in the agent's own shapes: the state
        dict of its single run's actor (what snapshots keep)."""
        state = self.actor.state_dict()
        if self.own is None:
            return {name: value.clone() for name, value in state.items()}
        return {name: _leading(v, self.own.actor[name]).clone() for name, v in state.items()}


@dataclass(frozen=True)
class OwnShapes:
    """A padded agent's own shapes (those of its config alone, see :class:`Padding`): the
    table layout, the buffers of its :class:`SACNetworks` and its actor's state dict."""

    layout: Layout
    buffers: dict[str, torch.Size]
    actor: dict[str, torch.Size]

    @staticmethod
    def of(nets: SACNetworks) -> OwnShapes:
        return OwnShapes(
            Layout.of(nets),
            {name: b.shape for name, b in nets.named_buffers()},
            {name: v.shape for name, v in nets.actor.state_dict().items()},
        )


def _leading(tensor: Tensor, shape: torch.Size) -> Tensor:
    """The view of ``tensor``'s leading part of ``shape`` (where padding puts a member's own)."""
    return tensor[tuple(slice(0, n) for n in shape)]


def relaid(flat: Tensor, source: Layout, dest: Layout, target: bool = False) -> Tensor:
    """A table row (``target``: a target row) of ``source``'s layout in ``dest``'s, for layouts
    of the same parameters in other sizes (an agent padded and its own): each parameter's
    leading part in both shapes copied, every other entry zero. Exact both ways between a
    padded agent's layouts, whose padding is zero."""
    views = source.target_views if target else source.views
    out = flat.new_zeros(dest.critic_size if target else dest.size)
    into = (dest.target_views if target else dest.views)(out)
    for name, value in views(flat).items():
        common = torch.Size(map(min, value.shape, into[name].shape))
        _leading(into[name], common).copy_(_leading(value, common))
    return out


def own_norms(step_outputs: dict[str, Tensor], part: str) -> dict[str, Tensor]:
    """The step's outputs without the gradient norm of the network ``part`` does not train
    (in sequential order, the critic's norm comes from the critic part, the actor's from the
    actor part)."""
    dropped = {"critic": "actor_grad_norm", "actor": "critic_grad_norm"}.get(part)
    return {k: v for k, v in step_outputs.items() if k != dropped}


def summarise(aux: dict[str, Tensor], auto_entropy: bool | None) -> dict[str, Tensor]:
    """The diagnostics a run logs, from the loss's and the step's outputs."""
    keys = ["critic_loss", "actor_loss", "alpha", "q_mean", "q_std", "target_q_mean", "entropy"]
    if auto_entropy:
        keys.append("alpha_loss")
    keys += ["critic_grad_norm", "actor_grad_norm"]
    return {key: aux[key] for key in keys}


def first_nonfinite(aux: dict[str, Tensor], grads: Tensor, layout: Layout) -> str:
    """Name of the first quantity (in computation order) holding a non-finite value: one of
    :data:`WATCHED`, then ``critic_gradient`` / ``actor_gradient``, else ``loss``
    (``aux``: one agent's loss outputs; ``grads``: its ``[size]`` gradient row)."""
    for name in WATCHED:
        value = aux.get(name)
        if value is not None and not bool(torch.isfinite(value).all()):
            return name
    for name, columns in (("critic", layout.critic_slice), ("actor", layout.part_slice("actor"))):
        if not bool(torch.isfinite(grads[columns]).all()):
            return f"{name}_gradient"
    return "loss"


def _zero_padded(
    actor: Actor,
    critic: TwinCritic,
    model: ModelSpec,
    pad_to: Padding,
    obs_dim: int,
    act_dim: int,
    num_tasks: int,
) -> tuple[Actor, TwinCritic]:
    """Networks in ``pad_to``'s shapes holding ``actor``/``critic`` (built with the model's
    own, smaller shapes) in their leading units and rows, and zeros elsewhere.

    The extra units stay exactly zero in training: their pre-activations are 0, ReLU passes no
    gradient at 0, and their outgoing weights only ever see zero inputs, so every gradient into
    them is 0 and Adam leaves them at 0. The network computes what the small one does. The
    extra rows of a learned position table (the transformer's, for ages beyond the model's
    history) are added only to the zero padding in front of the model's own window, which
    attention masks out: they get no gradient and stay 0 too. So do the extra task slots of a
    model that reads the task ID: a TaskID one-hot's extra columns (the last of the trunks'
    inputs) are 0 for every task the model has, and an MH head beyond its tasks is selected by
    no sample.
    """
    if len(pad_to.hidden_sizes) != len(model.hidden_sizes) or any(
        big < small for big, small in zip(pad_to.hidden_sizes, model.hidden_sizes, strict=True)
    ):
        raise ValueError(
            f"model.hidden_sizes: {list(model.hidden_sizes)} cannot be padded to "
            f"{list(pad_to.hidden_sizes)} (same number of layers, each at most as wide)"
        )
    history = model.history_length if pad_to.history_length is None else pad_to.history_length
    if history != model.history_length and (
        model.encoder != "tx" or history < model.history_length
    ):
        raise ValueError(
            f"model.history_length: {model.history_length} cannot be padded to {history} "
            "(only a transformer's, to a longer one)"
        )
    tasks = num_tasks if pad_to.num_tasks is None else pad_to.num_tasks
    if tasks < num_tasks:
        raise ValueError(f"benchmark.num_tasks: {num_tasks} cannot be padded to {tasks} (fewer)")
    heads = model.num_heads or num_tasks  # the heads a multi/tamh head has (build_actor_critic)
    padded_heads = heads if pad_to.num_heads is None else pad_to.num_heads
    if padded_heads != heads and (model.head != "multi" or padded_heads < heads):
        raise ValueError(
            f"model.num_heads: {heads} cannot be padded to {padded_heads} (only MH heads, to "
            "more: TAMH chooses among all its heads)"
        )
    padded_spec = dataclasses.replace(
        model,
        hidden_sizes=tuple(pad_to.hidden_sizes),
        history_length=history,
        # explicit, so that padding the tasks (a TaskID one-hot) leaves the head count alone
        num_heads=padded_heads if model.head != "single" else None,
    )
    # Built under a forked RNG: its random draws are discarded, so the global RNG is where a
    # solo run leaves it; its buffers (a sinusoidal position table) are computed in full.
    with torch.random.fork_rng(devices=[]):
        big_actor, big_critic = build_actor_critic(padded_spec, obs_dim, act_dim, tasks)
    for small, big in ((actor, big_actor), (critic, big_critic)):
        with torch.no_grad():
            for p_big, p_small in zip(big.parameters(), small.parameters(), strict=True):
                p_big.zero_()
                _leading(p_big, p_small.shape).copy_(p_small)
            # A buffer's leading part is the small model's own (a longer position table keeps
            # the rows of the ages beyond the small one's history as computed).
            for (_, b_big), (_, b_small) in zip(
                big.named_buffers(), small.named_buffers(), strict=True
            ):
                _leading(b_big, b_small.shape).copy_(b_small)
    return big_actor, big_critic
