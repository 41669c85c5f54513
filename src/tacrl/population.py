"""Population training: many runs in lockstep in one process.

A population is ``K`` ordinary runs (:class:`~tacrl.runner.Runner`, each with its own config,
benchmark tasks, strategy, buffers, evaluator, generators and run directory) whose per-step
network work is done as one batched computation:

- every member keeps its own bookkeeping (task switches, episodes, replay, evaluation,
  checkpoints) through the runner's step phases (``begin_step``, ``finish_step``,
  ``training_draws``, ``record_update``, ``end_step``), the same code a single run executes;
- the training agents' state lives in one :class:`~tacrl.agents.sac.AgentTable` of ``K`` rows
  (each member agent's modules are views of its row), and :class:`PopulationLearner` computes
  the members' actions and SAC losses with ``torch.func.vmap`` over the rows of the same loss
  (:meth:`~tacrl.agents.sac.SACNetworks.forward`), their gradients by autograd through that
  vmapped pass, and applies the table's row-wise Adam step:
  per-member learning rates, clipping norms, tau, gamma and entropy settings are tensors.

Members may differ in everything a sweep varies except the shapes of the networks: seed, task
seed, learning rate, tau, gamma, entropy settings, warm-up and burn-in, clipping, buffer size,
replay cap and strategy, total steps, and also batch size and hidden sizes: a smaller batch is
padded with zero-weight samples, narrower layers are zero-padded units that start and stay
exactly zero (:class:`~tacrl.agents.sac.SAC` ``pad_to``). Transformer members may also differ
in their history length: shorter windows get zero steps in front, which attention masks (as
it masks the zeros in front of a window that starts before its episode), and the rows of the
longer position table that only those steps see start and stay zero. Members of a TaskID or MH
model may differ in their number of tasks (and heads): their one-hot columns and heads beyond
their own tasks are padding that no sample reaches. What must be shared (the benchmark's
observation and action sizes, the encoder and its sizes, the GRU's history length, the head
and TAMH's number of heads, the number of hidden layers, the update order, the device,
``sac.compile``) is checked by :func:`check_compatible` with an error naming the field.
Finished and diverged members leave the batch.

Equivalence with single runs: every random draw of a member comes from its own generators and
every member computes the loss of a single run, so a member gives the same numbers as the same
config run alone. On CPU they are bit-identical for members whose batch, hidden sizes and
history length are the population's (seen with MKL on AVX-512 and AVX2 CPUs): the ensemble
(critic) layers that torch's ``vmap`` would compute with other BLAS kernels (a one-unit
output; a table row's transposed weight copied into another layout) are found by a probe and
fold the members into one ``baddbmm``, forward and backward
(:func:`~tacrl.models.layers.fold_where_vmap_rounds_differently`), the linear layers' batched
backward pass uses a single run's formulas (:func:`~tacrl.models.layers.batch_members_exactly`:
autograd of the batched matmul would compute a weight gradient in another layout, which BLAS
rounds differently at some sizes), and acting is batched only
where a probe finds it exact (:meth:`PopulationLearner.act`; ``docs/population.md``). Members
with a smaller batch or narrower layers are bit-identical too where the kernels run with
masked vector registers (AVX, AVX-512: padding adds zeros at the end of every sum, and a
row's last entries are computed as in a full register); members with a shorter transformer
window (and, elsewhere, narrower layers) differ by float rounding (softmax and attention sums
run over the padding), which is tested to stay within a stated tolerance over a short run.
The transformer's dropout masks come from each member's own generator too (one base seed per
update, :meth:`~tacrl.agents.sac.SAC.draw_dropout_seed`, and a hashed
counter: :mod:`tacrl.models.dropout`), so TX members with ``tx_dropout > 0`` are bit-identical
to their single runs as well. With
``sac.compile`` (every member or none) the population compiles ``vmap(grad(loss))``:
deterministic, but rounded differently from the eager loss and from a compiled single run, so
members then agree with single runs to float rounding, not bit for bit.

Each member writes its own run directory and checkpoints exactly like a single run, so
``tacrl metrics`` and every analysis work unchanged, and a population resumes after a kill from
its members' checkpoints (members may have checkpointed at different steps; each continues from
its own).
"""

from __future__ import annotations

import copy
import json
import time
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import pandas as pd
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.func import grad, vmap
from tqdm.auto import tqdm

from tacrl.agents.sac import (
    SAC,
    AgentTable,
    Padding,
    batch_fields,
    compiled,
    first_nonfinite,
    functional_loss,
    own_norms,
    summarise,
)
from tacrl.batch import Batch
from tacrl.buffers import ReplayDraws, gather_members
from tacrl.config import RunConfig
from tacrl.envs.quadratic import QuadraticTask, sample_quadratic_tasks
from tacrl.envs.quadratic_batched import BatchedQuadratic
from tacrl.errors import ConfigError, DivergenceError
from tacrl.models.functional import Rebinding, members_vmap
from tacrl.models.layers import batch_members_exactly, fold_where_vmap_rounds_differently
from tacrl.registry import resolve
from tacrl.runner import ActRequest, Runner, RunResult, install_stop_handlers, restore_handlers

# Random inputs on which batched acting is compared with the members' own passes (once per
# learner) before it is used.
ACTING_PROBES = 8

# Config fields every member of a population must share (the network shapes and how an update
# is computed), and when each matters; the check names the first that differs.
SHARED_FIELDS: dict[str, str] = {
    "benchmark.name": "always",
    "benchmark.dims": "quadratic",
    "benchmark.env_ids": "gym",
    "model.encoder": "always",
    "model.head": "always",
    # TAMH chooses among all its heads (padded ones would compete); MH heads are picked by the
    # task ID, and members with fewer are padded, as are TaskID one-hots of fewer tasks.
    "model.num_heads": "tamh",
    "model.context_size": "history",
    # The GRU runs over a window's zero padding, the transformer masks it: TX members of
    # different history lengths share a population, their windows padded to the longest.
    "model.history_length": "rnn",
    "model.tx_hidden_size": "tx",
    "model.tx_heads": "tx",
    "model.tx_positional": "tx",
    "model.tx_token_embedding": "tx",
    "model.tx_dropout": "tx",
    "model.gru_kernel": "rnn",
    "model.tx_kernel": "tx",
    "model.trunk_kernel": "always",
    "sac.update_order": "always",
    "sac.compile": "always",
    "device": "always",
}


def shared_field_applies(condition: str, config: RunConfig) -> bool:
    """Whether a :data:`SHARED_FIELDS` condition holds for ``config`` (the field matters)."""
    return {
        "always": True,
        "quadratic": config.benchmark.name == "quadratic",
        "gym": config.benchmark.name == "gym",
        "tamh": config.model.head == "tamh",
        "history": config.model.encoder in ("rnn", "tx"),
        "tx": config.model.encoder == "tx",
        "rnn": config.model.encoder == "rnn",
    }[condition]


def get_field(config: RunConfig, path: str) -> Any:
    """The value of a dotted field (``"sac.lr"``) of ``config``."""
    value: Any = config
    for part in path.split("."):
        value = getattr(value, part)
    return value


def compiles_fused_gru(config: RunConfig) -> bool:
    """Whether ``config`` asks for the compiled loss of a GRU encoder that may take the fused
    kernel (``model.gru_kernel`` other than ``python``), which a population cannot compile.
    Decided from the config alone, so a config is accepted or refused alike on every machine."""
    return (
        config.sac.compile and config.model.encoder == "rnn" and config.model.gru_kernel != "python"
    )


def check_compatible(configs: Sequence[RunConfig]) -> None:
    """Raise :class:`ConfigError` naming the first field that keeps ``configs`` (resolved)
    from sharing a population."""
    if not configs:
        raise ConfigError("population: no member configs given")
    first = configs[0]
    if compiles_fused_gru(first):
        raise ConfigError(
            f"sac.compile: a population compiles torch.func.vmap of its loss, which the fused "
            f"GRU kernel (model.gru_kernel={first.model.gru_kernel!r}) cannot enter (torch.func."
            "grad of a custom op, pytorch#168393); set sac.compile: false (for RNN populations "
            "the eager kernel is the faster choice) or model.gru_kernel: python"
        )
    for index, cfg in enumerate(configs[1:], start=1):
        for path, condition in SHARED_FIELDS.items():
            if shared_field_applies(condition, first) and get_field(cfg, path) != get_field(
                first, path
            ):
                raise ConfigError(
                    f"population: member {index} has {path}={get_field(cfg, path)!r}, member 0 "
                    f"{get_field(first, path)!r}; members must share {path} (run them in separate "
                    "populations)"
                )
        if len(cfg.model.hidden_sizes) != len(first.model.hidden_sizes):
            raise ConfigError(
                f"population: member {index} has model.hidden_sizes={cfg.model.hidden_sizes} "
                f"and member 0 {first.model.hidden_sizes}; members must have the same number "
                "of hidden layers (widths may differ)"
            )


class PopulationLearner:
    """Acts and updates the training agents of ``K`` runs in one batched computation.

    ``agents[k]`` moves into row ``k`` of the learner's table (its modules become views of it);
    :meth:`replace` swaps in another agent of a member (Independent's per-task agents) and
    :meth:`release` moves every agent back into its own table.
    """

    def __init__(self, agents: Sequence[SAC], batch_size: int) -> None:
        self.agents = list(agents)
        first = agents[0]
        self.layout = first.layout
        for k, agent in enumerate(agents):
            if agent.layout.shapes != self.layout.shapes:
                raise ConfigError(
                    f"population: member {k}'s networks have other shapes than member 0's"
                )
        self.device = first.device
        self.batch_size = batch_size  # the population's batch: every member's is padded to it
        # and the population's window: every member's is padded to it in front (TX members of
        # shorter histories; their networks are built for it, see Population)
        self.history_length = max(agent.model.history_length for agent in agents)
        self.table = AgentTable(self.layout, len(agents), self.device)
        for k, agent in enumerate(agents):
            agent.move_to(self.table, k)
        # The loss runs on a copy of the networks whose parameters are the table's rows. Its
        # ensemble layers fold the members into their batch of matrices (a single run's
        # arithmetic exactly, at some cost in Python) where torch's own vmap of them rounds
        # differently on this CPU; not under compile, whose loss rounds differently anyway.
        self.template = copy.deepcopy(first.nets)
        if not first.config.compile:
            fold_where_vmap_rounds_differently(self.template, batch_size)
            batch_members_exactly(self.template)
        self.sequential = first.config.update_order == "sequential"
        # Every random draw of the loss is a member's own and comes in with its data (the
        # noise; the transformer's dropout seeds): vmap refuses any other.
        parts = ("critic", "actor") if self.sequential else ("joint",)

        def vmapped(
            fn: Callable[..., Any], part: str, over: Callable[..., Any] = members_vmap
        ) -> Callable[..., Any]:
            # (params, target, data, hyper, frozen critic): the actor part's frozen critic is
            # each member's own in sequential order, else absent.
            frozen_dim = 0 if part == "actor" and self.sequential else None
            return over(fn, in_dims=(0, 0, 0, 0, frozen_dim), randomness="error")

        # The members' losses as one vmapped forward pass; their gradients by plain autograd
        # through it (the gradient of the sum of the members' losses gives each member's row
        # its own loss's gradient, as no operation mixes members). torch.func's grad transform
        # around the loss instead wraps every op of the forward and backward pass: at small
        # populations that per-op cost is most of an update's time.
        self._losses = {
            part: vmapped(partial(functional_loss, self.template, part), part) for part in parts
        }
        # Compiled (sac.compile): vmap(grad(loss)) as one traced function, forward and backward
        # in one graph. Inductor fuses its elementwise chains over [K, B, width] (memory-bound
        # one op at a time at K 32), and tracing removes torch.func's per-op cost. Compiling
        # the vmapped forward alone and taking autograd through it ran at 0.4-0.5x of this
        # (MLP, K 8 and 32: benchmarks/README.md). A population of another size compiles again.
        self._compiled_gradients = (
            {
                part: compiled(
                    vmapped(
                        grad(partial(functional_loss, self.template, part), has_aux=True),
                        part,
                        vmap,
                    )
                )
                for part in parts
            }
            if first.config.compile
            else None
        )
        acting = Rebinding(_Acting(self.template.actor))
        self._acting = members_vmap(
            lambda views, inputs: acting.call(views, *inputs), in_dims=(0, 0), randomness="error"
        )
        self._actor_views = self.layout.views(
            self.table.params, [n for n in self.layout.names if n.startswith("actor.")]
        )
        # None: not yet checked against the members' own passes (see act). Acting never draws
        # dropout (the transformer's applies only with gradients on), so no model is excluded.
        self._batched_acting: bool | None = None

    def replace(self, k: int, agent: SAC) -> None:
        """Member ``k`` trains ``agent`` from now on (its previous agent leaves the table)."""
        self.agents[k].detach_from_population()
        agent.move_to(self.table, k)
        self.agents[k] = agent

    def release(self) -> None:
        """Move every agent back into its own one-row table."""
        for agent in self.agents:
            agent.detach_from_population()

    @torch.no_grad()
    def act(self, requests: dict[int, ActRequest]) -> dict[int, Tensor]:
        """Stochastic actions ``[A]`` for the members in ``requests`` (member -> what it acts
        on; the others are in their warm-up).

        Each member draws its noise from its own generator, as alone. When every member acts
        (the common case after the warm-up), the actions are one ``vmap`` of the actor over
        the table's rows, if that gives every member exactly the action of its own forward
        pass. The template's layers compute a small product (``in * out < 400`` for a row,
        which torch's batched matmul would compute with a loop of its own) as each member's
        own matmul, from memory aligned as a single run's (``layers._members_matmul``), so it
        does wherever the BLAS rounds a matrix alike in both; that is probed once per learner
        (:meth:`_batched_acting_is_exact`), and where it differs every member acts through its
        own modules, one pass each.
        """
        K = len(self.agents)
        if len(requests) < K or self._batched_acting is False:
            return {k: self.agents[k].act(*request)[0] for k, request in requests.items()}
        inputs = [
            None
            if requests[0][part] is None
            else torch.stack([self._padded(requests[k][part], part == 2) for k in range(K)])
            for part in range(3)
        ]
        if self._batched_acting is None:
            self._batched_acting = self._batched_acting_is_exact(*inputs)
            if not self._batched_acting:
                return self.act(requests)
        noise = torch.stack([agent.draw_noise(1) for agent in self.agents])
        return dict(enumerate(self._act_batched(*inputs, noise)[:, 0].unbind(0)))

    def _act_batched(
        self, obs: Tensor, task: Tensor | None, window: Tensor | None, noise: Tensor
    ) -> Tensor:
        """Every member's actor on its ``[K, 1, ...]`` inputs: ``[K, 1, A]`` actions."""
        return self._acting(self._actor_views, (obs, task, window, noise))

    def _batched_acting_is_exact(
        self, obs: Tensor, task: Tensor | None, window: Tensor | None
    ) -> bool:
        """Whether the batched actor gives every member bit for bit its own pass's action, on
        :data:`ACTING_PROBES` random inputs shaped as the members' (their own tasks), with the
        members' current parameters; drawn from a generator of its own, so the members'
        random streams are untouched. Where the kernels differ, nearly every probe shows it."""
        generator = torch.Generator(device=self.device).manual_seed(0)

        def normal(like: Tensor) -> Tensor:
            return torch.randn(like.shape, generator=generator, device=self.device)

        act_dim = self.agents[0].act_dim
        for _ in range(ACTING_PROBES):
            probe_obs = normal(obs)
            probe_window = None if window is None else normal(window)
            noise = torch.randn(
                len(self.agents), 1, act_dim, generator=generator, device=self.device
            )
            batched = self._act_batched(probe_obs, task, probe_window, noise)
            for k, agent in enumerate(self.agents):
                # Copies: a member's own inputs are tensors of their own (64-byte aligned),
                # not rows of a stack, and MKL can round otherwise from a misaligned operand.
                own = agent.actor.act(
                    probe_obs[k].clone(),
                    None if task is None else task[k].clone(),
                    None if probe_window is None else probe_window[k].clone(),
                    noise[k].clone(),
                )
                if not torch.equal(own, batched[k]):
                    return False
        return True

    def update(
        self,
        batches: dict[int, Batch | ReplayDraws],
        movement: bool = False,
        logging: Collection[int] | None = None,
    ) -> tuple[dict[int, dict[str, Tensor] | DivergenceError], Tensor | None]:
        """One SAC update of every member in ``batches`` (member -> its batch, or the replay
        rows of it: see :meth:`_stack`); the other
        members' rows do not move. Returns each updated member's diagnostics (empty for a
        member not in ``logging``, as a single run's update without ``diagnostics``;
        ``logging`` None: every member), or the :class:`DivergenceError` that refused its step
        (its row is left as it was), and with
        ``movement`` the absolute applied gradient of the update, ``[K, size]`` (what the
        table's optimiser step took in, :attr:`~tacrl.agents.sac.AgentTable.applied`;
        meaningful in the updated rows, and valid until the next update): the
        parameter-movement bookkeeping of every member in one buffer."""
        if not batches:
            return {}, None
        applied = self.table.record_applied() if movement else None
        K, B = len(self.agents), self.batch_size
        data = self._stack(batches, B)
        hyper = self.table.hyper
        target = self.layout.target_views(self.table.target)
        present = torch.zeros(K, dtype=torch.bool, device=self.device)
        present[list(batches)] = True
        results: dict[int, dict[str, Tensor] | DivergenceError] = {}
        merged: dict[str, Tensor] = {}
        parts = ("critic", "actor") if self.sequential else ("joint",)
        for i, part in enumerate(parts):
            # In the actor part, the actor loss sees the critic as just updated.
            frozen = self.layout.critic_views(self.table.params) if part == "actor" else None
            params = self.layout.views(self.table.params)
            grads, aux = self._gradients(part, params, target, data, hyper, frozen)
            flat = self.layout.flatten(grads, K)
            # Divergence guard, the single run's rule: a member's gradient sum plus its loss is
            # finite only if all of them are (or it overflows, at gradients near 1e38).
            finite = torch.isfinite(flat.sum(dim=1) + aux["loss"])
            active = present & finite
            present = active  # a member refused in the critic part takes no actor step
            all_active = bool(active.all())  # one host sync per update, as a single run
            if not all_active:
                for k in batches:
                    if k not in results and not bool(finite[k]):
                        quantity = first_nonfinite(
                            {n: v[k] for n, v in aux.items()}, flat[k], self.layout
                        )
                        results[k] = DivergenceError(quantity)
            norms = self.table.step(flat, part, None if all_active else active, first_part=i == 0)
            merged.update(aux)
            merged.update(own_norms(norms, part))
        # Each logging member's diagnostics as views of the [K] tensors; the others' are empty
        # (a view costs about 3 us, and most steps log nothing).
        logged = summarise(merged, True)
        for k in batches:
            if k not in results:
                if logging is None or k in logging:
                    member = {name: values[k] for name, values in logged.items()}
                    results[k] = summarise(member, self.agents[k].config.auto_entropy)
                else:
                    results[k] = {}
        self.table.applied = None
        return results, applied

    def _gradients(
        self,
        part: str,
        params: dict[str, Tensor],
        target: dict[str, Tensor],
        data: dict[str, Tensor],
        hyper: dict[str, Tensor],
        frozen: dict[str, Tensor] | None,
    ) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """Every member's gradients of its ``part`` loss (``[K, *shape]`` by name; zeros for a
        parameter the loss does not reach) and its diagnostics (``[K, ...]``)."""
        if self._compiled_gradients is not None:
            return self._compiled_gradients[part](params, target, data, hyper, frozen)
        leaves = {name: value.detach().requires_grad_() for name, value in params.items()}
        losses, aux = self._losses[part](leaves, target, data, hyper, frozen)
        grads = torch.autograd.grad(losses.sum(), list(leaves.values()), allow_unused=True)
        return {
            name: torch.zeros_like(p) if g is None else g
            for (name, p), g in zip(leaves.items(), grads, strict=True)
        }, aux

    def _stack(self, batches: dict[int, Batch | ReplayDraws], B: int) -> dict[str, Tensor]:
        """The members' batches as ``[K, B, ...]`` loss data: each padded to ``B`` samples
        with weight 0 (zeros for members without a batch), with its own noise draws.

        Members' replay rows (:class:`~tacrl.buffers.ReplayDraws`, as the population's step
        passes them) are gathered for all members in one call of the compiled gather
        (:func:`~tacrl.buffers.gather_members`), straight into that layout; batches (and
        rows where that gather is not available) are stacked field by field."""
        K = len(self.agents)
        counts = {k: len(b) for k, b in batches.items()}
        fields = None
        if all(isinstance(b, ReplayDraws) for b in batches.values()):
            draws = {k: b for k, b in batches.items() if isinstance(b, ReplayDraws)}
            fields = gather_members(draws, K, B, self.history_length)
        if fields is None:
            fields = self._stack_batches(
                {k: b.batch() if isinstance(b, ReplayDraws) else b for k, b in batches.items()}, B
            )
        # Each member's noise draws in member order, as its single run's update draws them
        # (zeros after its samples and for members without a batch), and the samples' weights.
        act_dim = self.agents[0].act_dim
        noise_next = torch.zeros(K, B, act_dim, device=self.device)
        noise = torch.zeros(K, B, act_dim, device=self.device)
        seeds: list[Tensor | None] = [None] * K
        for k in sorted(counts):
            n, agent = counts[k], self.agents[k]
            noise_next[k, :n] = agent.draw_noise(n)
            noise[k, :n] = agent.draw_noise(n)
            seeds[k] = agent.draw_dropout_seed()
        fields.update(noise_next=noise_next, noise=noise)
        if any(seed is not None for seed in seeds):
            # each member's dropout seed (0 for one without a batch: its row does not move)
            fields["dropout_seed"] = torch.stack(
                [torch.zeros((), dtype=torch.int64) if s is None else s for s in seeds]
            ).to(self.device)
        sizes = torch.tensor([counts.get(k, 0) for k in range(K)], device=self.device)
        fields["weight"] = (torch.arange(B, device=self.device) < sizes.unsqueeze(1)).float()
        return fields

    def _stack_batches(self, batches: dict[int, Batch], B: int) -> dict[str, Tensor]:
        """The members' gathered batches as ``[K, B, ...]`` fields, each padded to ``B``
        samples with zeros (zeros for members without a batch): one ``torch.stack`` per field
        over the members (not a write per member and field: at K 32 that was about 300 small
        copies)."""
        K = len(self.agents)
        columns: dict[str, list[Tensor | None]] = {}
        blank: dict[str, Tensor] | None = None  # a member's zero fields, [B, ...] each
        for k, batch in sorted(batches.items()):
            n = len(batch)
            fields = batch_fields(batch)
            for name in ("history", "next_history"):
                if name in fields:
                    fields[name] = self._padded(fields[name], True)
            if blank is None:
                blank = {
                    name: value.new_zeros(B, *value.shape[1:]) for name, value in fields.items()
                }
            for name, value in fields.items():
                if n < B:
                    value = torch.cat([value, blank[name][n:]])
                columns.setdefault(name, [None] * K)[k] = value
        assert blank is not None, "no member has a batch"
        return {
            name: torch.stack([blank[name] if v is None else v for v in values])
            for name, values in columns.items()
        }

    def _padded(self, value: Tensor, window: bool) -> Tensor:
        """A member's ``window [..., L, D]`` with the population's history length, zero steps
        in front (the older slots, which the transformer masks as it masks the zeros in front
        of a window that starts before its episode); any other input as it is."""
        missing = self.history_length - value.shape[-2] if window else 0
        return value if missing == 0 else F.pad(value, (0, 0, missing, 0))


class _Acting(nn.Module):
    """An actor's stochastic action as a module's forward, so that ``functional_call`` runs it
    on the table's rows under ``vmap`` (parameter names ``actor.*``, as in the layout)."""

    def __init__(self, actor: nn.Module) -> None:
        super().__init__()
        self.actor = actor

    def forward(
        self, obs: Tensor, task: Tensor | None, history: Tensor | None, noise: Tensor
    ) -> Tensor:
        return self.actor.act(obs, task, history, noise)


@dataclass(eq=False)
class _Member:
    runner: Runner
    started: float
    start_step: int
    result: RunResult | None = None


class Population:
    """``K`` runs trained in lockstep: :meth:`run` returns one :class:`RunResult` per member.

    ``configs`` (one per member) must be able to share a population (:func:`check_compatible`);
    ``out_dirs``: each member's run directory (None: nothing written). Hidden sizes are padded
    to the widest member per layer and batches to the largest batch size.

    ``solo_below``: once fewer members than this are still training (members of different
    total steps finish at different times), they go on as single runs, one after another, each
    with its own update (:meth:`~tacrl.runner.Runner.train_step`): a population of one or two
    is slower than its members alone (``benchmarks/README.md``, "Populations"). Their numbers
    stay their single runs' (a member's steps so far were its single run's too). 0: never (a
    sweep passes its minimum population).
    """

    def __init__(
        self,
        configs: Sequence[RunConfig],
        out_dirs: Sequence[str | Path | None] | None = None,
        *,
        overwrite: bool = False,
        resume: bool | Sequence[bool] = False,
        progress: bool = True,
        batched_env: bool = False,
        solo_below: int = 0,
    ) -> None:
        resolved = [resolve(c) for c in configs]  # every config is checked before any work
        check_compatible(resolved)
        dirs: list[str | Path | None] = (
            list(out_dirs) if out_dirs is not None else [None] * len(resolved)
        )
        if len(dirs) != len(resolved):
            raise ConfigError(
                f"population: {len(resolved)} configs but {len(dirs)} run directories"
            )
        resumes = [resume] * len(resolved) if isinstance(resume, bool) else list(resume)
        if len(resumes) != len(resolved):
            raise ConfigError(f"population: {len(resolved)} configs but {len(resumes)} resumes")
        widths = [c.model.hidden_sizes for c in resolved]
        pad = Padding(
            tuple(max(sizes) for sizes in zip(*widths, strict=True)),
            max(c.model.history_length for c in resolved)
            if resolved[0].model.encoder == "tx"
            else None,
            max(c.benchmark.num_tasks for c in resolved)
            if resolved[0].model.encoder == "taskid"
            else None,
            max(c.model.num_heads or 0 for c in resolved)
            if resolved[0].model.head == "multi"
            else None,
        )
        self.progress = progress
        # A resumed population skips members that had completed (their checkpoint is gone).
        self.completed: dict[int, RunResult] = {}
        self.runners: dict[int, Runner] = {}
        for index, (cfg, out, again) in enumerate(zip(resolved, dirs, resumes, strict=True)):
            if again and out is not None and _status(Path(out)) == "completed":
                self.completed[index] = _completed_result(Path(out))
                continue
            self.runners[index] = Runner(
                cfg, out, overwrite=overwrite, resume=again, progress=False, pad_to=pad
            )
        self.size = len(resolved)
        self.batch_size = max(c.sac.batch_size for c in resolved)
        self._stop_signal: int | None = None
        if batched_env and resolved[0].benchmark.name != "quadratic":
            raise ConfigError(
                f"population: batched_env steps Quadratic Optimization envs only, not "
                f"{resolved[0].benchmark.name!r}"
            )
        self.batched_env = batched_env
        if solo_below < 0:
            raise ConfigError(f"population: solo_below must be >= 0, got {solo_below}")
        if solo_below and batched_env:
            # A member alone steps its own env, whose state the batched env does not keep.
            raise ConfigError("population: solo_below needs the members' own envs, not batched_env")
        self.solo_below = solo_below

    def run(self, on_steps: Callable[[int], None] | None = None) -> list[RunResult]:
        """Train every member to its ``total_steps``; write and return their results.

        A member that diverges is stopped with status ``diverged``, one whose own steps raise
        (its env, replay, evaluation or outputs) with status ``failed`` and the error in its
        ``summary.json`` (:meth:`~tacrl.runner.Runner.crash`); either way its outputs are
        written and the others go on. An error in the batched update itself concerns every
        member and is raised. On SIGTERM/SIGINT every member checkpoints and stops with status
        ``interrupted``. ``on_steps(n)`` is told of every ``n`` member-steps done.
        """
        now = time.perf_counter()
        members = {i: _Member(r, now, r.step) for i, r in self.runners.items()}
        running: list[_Member] = []
        for m in members.values():
            self._guard(m, m.runner.write_start)
            if m.result is None:
                running.append(m)
        if not running:
            return self._results(members)
        total = sum(m.runner.config.total_steps - m.runner.step for m in running)
        bar = tqdm(total=total, disable=not self.progress, unit="member-step", dynamic_ncols=True)
        previous = install_stop_handlers(self._request_stop)
        batched = max(self.solo_below, 1)  # the fewest members trained as a population
        learner = self._learner(running) if len(running) >= batched else None
        envs, envs_tasks = self._batched_env(running)
        try:
            while learner is not None:
                for k, m in enumerate(running):
                    if m.runner.strategy.agent is not learner.agents[k]:
                        learner.replace(k, m.runner.strategy.agent)  # Independent's switch
                requests = {}
                for k, m in enumerate(running):
                    request = self._guard(m, m.runner.begin_step)
                    if request is not None:
                        requests[k] = request
                actions = learner.act(requests)
                chosen = [actions.get(k, m.runner.pending_action) for k, m in enumerate(running)]
                if envs is None:
                    for action, m in zip(chosen, running, strict=True):
                        if m.result is None:
                            self._guard(m, m.runner.finish_step, action)
                else:
                    for k, m in enumerate(running):
                        episode = m.runner.episode
                        if episode is not None and episode.step == 0:  # a new episode
                            envs.start(k, envs_tasks[k][episode.task], episode.obs)
                    next_obs, rewards, truncated = envs.step(torch.stack(chosen))
                    for k, (action, m) in enumerate(zip(chosen, running, strict=True)):
                        outcome = (
                            next_obs[k].numpy(),
                            float(rewards[k]),
                            False,
                            bool(truncated[k]),
                        )
                        if m.result is None:
                            self._guard(m, m.runner.finish_step, action, outcome)
                batches = {}
                for k, m in enumerate(running):
                    # collect=False: the learner collects every member's parameter
                    # movement in one buffer (passed to record_update)
                    batch = (
                        None
                        if m.result is not None
                        else self._guard(m, m.runner.training_draws, False)
                    )
                    if batch is not None:
                        batches[k] = batch
                tracked = any(running[k].runner.diagnostics.every for k in batches)
                logging = {k for k in batches if running[k].runner.logs_update()}
                outcomes, moved = learner.update(batches, movement=tracked, logging=logging)
                for k, outcome in outcomes.items():
                    m = running[k]
                    if isinstance(outcome, DivergenceError):
                        m.result = m.runner.fail(
                            outcome, time.perf_counter() - m.started, m.start_step
                        )
                    else:
                        own = None if moved is None else moved[k]
                        self._guard(m, m.runner.record_update, outcome, own)
                stop = self._stop_signal is not None
                done = 0
                for m in running:
                    if m.result is not None:
                        continue
                    interrupted = self._guard(m, m.runner.end_step, stop)
                    if m.result is not None:
                        continue
                    done += 1
                    if interrupted:
                        m.result = m.runner.stop(
                            "interrupted", time.perf_counter() - m.started, m.start_step
                        )
                    elif m.runner.step >= m.runner.config.total_steps:
                        self._guard(m, self._finish, m)
                bar.update(done)
                if on_steps is not None and done:
                    on_steps(done)
                if any(m.result is not None for m in running):
                    # finished, diverged and failed members leave the batch
                    running = [m for m in running if m.result is None]
                    learner.release()
                    learner = self._learner(running) if len(running) >= batched else None
                    envs, envs_tasks = self._batched_env(running)
            for m in running:  # fewer than solo_below left: each alone, one after another
                self._train_alone(m, bar, on_steps)
        finally:
            bar.close()
            if learner is not None:
                learner.release()
            restore_handlers(previous)
        return self._results(members)

    def _train_alone(self, m: _Member, bar: tqdm, on_steps: Callable[[int], None] | None) -> None:
        """Train member ``m`` to its end as a single run trains (its own act and update). On
        a stop request it finishes its step, checkpoints and stops with status
        ``interrupted``, as a member of the population does (so does every member still
        waiting for its turn)."""
        runner = m.runner
        while m.result is None:
            self._guard(m, runner.train_step)
            if m.result is not None:
                return
            interrupted = self._guard(m, runner.end_step, self._stop_signal is not None)
            if m.result is not None:
                return
            bar.update(1)
            if on_steps is not None:
                on_steps(1)
            if interrupted:
                m.result = runner.stop("interrupted", time.perf_counter() - m.started, m.start_step)
            elif runner.step >= runner.config.total_steps:
                self._guard(m, self._finish, m)

    @staticmethod
    def _finish(m: _Member) -> None:
        m.result = m.runner.finish(time.perf_counter() - m.started, m.start_step)

    @staticmethod
    def _guard(m: _Member, phase: Callable[..., Any], *args: Any) -> Any:
        """``phase(*args)`` of member ``m``; if it raises, ``m`` stops (status ``diverged`` for
        a :class:`DivergenceError`, e.g. the parameter check of ``record_update``, else
        ``failed`` with its error recorded) and None is returned."""
        try:
            return phase(*args)
        except DivergenceError as exc:
            m.result = m.runner.fail(exc, time.perf_counter() - m.started, m.start_step)
        except Exception as exc:
            m.result = m.runner.crash(exc, time.perf_counter() - m.started, m.start_step)
        return None

    def _results(self, members: dict[int, _Member]) -> list[RunResult]:
        """One result per member, in member order."""
        results = []
        for index in range(self.size):
            if index in self.completed:
                results.append(self.completed[index])
            else:
                result = members[index].result
                assert result is not None, f"member {index} has no result"
                results.append(result)
        return results

    def _batched_env(
        self, running: list[_Member]
    ) -> tuple[BatchedQuadratic | None, list[list[QuadraticTask]]]:
        """The running members' training envs as one :class:`BatchedQuadratic` (if asked for),
        with each member's tasks; running episodes carry on where they are."""
        if not self.batched_env or not running:
            return None, []
        configs = [m.runner.config.benchmark for m in running]
        tasks = [sample_quadratic_tasks(b.num_tasks, b.dims, b.task_seed) for b in configs]
        lengths = [m.runner.benchmark.tasks[0].max_episode_steps for m in running]
        envs = BatchedQuadratic(len(running), configs[0].dims, lengths, running[0].runner.device)
        for k, m in enumerate(running):
            episode = m.runner.episode
            if episode is not None:
                envs.start(k, tasks[k][episode.task], episode.obs, episode.step)
        return envs, tasks

    def _learner(self, running: list[_Member]) -> PopulationLearner:
        return PopulationLearner([m.runner.strategy.agent for m in running], self.batch_size)

    def _request_stop(self, signum: int) -> None:
        self._stop_signal = signum


def _status(run_dir: Path) -> str | None:
    try:
        return json.loads((run_dir / "summary.json").read_text()).get("status")
    except (OSError, ValueError):
        return None


def _completed_result(run_dir: Path) -> RunResult:
    """The result of a member that completed in an earlier invocation, read back."""
    summary = json.loads((run_dir / "summary.json").read_text())
    train = run_dir / "train.csv"
    return RunResult(
        summary,
        pd.read_csv(run_dir / "metrics.csv"),
        pd.read_csv(train) if train.is_file() and train.stat().st_size else pd.DataFrame(),
    )


def parse_seeds(text: str, field: str = "seeds") -> list[int]:
    """Seeds from ``"0-31"``, ``"0,3,7"`` or a mix (``"0-3,8"``); each at most once."""
    seeds: list[int] = []
    for part in str(text).replace(" ", "").split(","):
        if not part:
            continue
        try:
            if "-" in part:
                low, high = (int(x) for x in part.split("-", 1))
                if high < low:
                    raise ValueError
                seeds.extend(range(low, high + 1))
            else:
                seeds.append(int(part))
        except ValueError:
            raise ConfigError(
                f"{field}: {part!r} is not a seed or a range like 0-31 (e.g. 0-31 or 0,3,7)"
            ) from None
    if not seeds:
        raise ConfigError(f"{field}: no seeds given (e.g. 0-31 or 0,3,7)")
    if any(seed < 0 for seed in seeds) or len(set(seeds)) != len(seeds):
        raise ConfigError(f"{field}: seeds must be distinct and >= 0, got {text!r}")
    return seeds


def expand_members(
    base: dict[str, Any], seeds: Sequence[int] | None, overrides: dict[str, Any] | None
) -> list[tuple[str, RunConfig]]:
    """The members of a population: ``(name, config)`` for every seed x override set.

    ``base``: a config as a dict; ``overrides``: dotted config path -> list of values, all of
    one length L (member i of the overrides takes the i-th value of each), e.g.
    ``{"sac.lr": [1e-3, 3e-4]}``. Members are named ``seed_<s>`` when only seeds vary, else
    ``member_<i>`` (numbered in order: overrides outer, seeds inner).
    """
    from tacrl.config import set_by_path

    overrides = overrides or {}
    lengths = set()
    for path, values in overrides.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(
                f"population.overrides.{path}: expected a non-empty list of values, one per "
                f"member, got {values!r}"
            )
        lengths.add(len(values))
    if len(lengths) > 1:
        raise ConfigError(
            "population.overrides: every list must have the same length (one value per "
            f"member), got lengths {sorted(lengths)}"
        )
    variants = lengths.pop() if lengths else 1
    seed_list = list(seeds) if seeds is not None else [int(base.get("seed", 0))]
    members = []
    for i in range(variants):
        for seed in seed_list:
            data = copy.deepcopy(base)
            for path, values in overrides.items():
                set_by_path(data, path, values[i])
            set_by_path(data, "seed", seed)
            name = f"seed_{seed}" if not overrides else f"member_{len(members):03d}"
            members.append((name, RunConfig.from_dict(data)))
    return members


def run_population(
    configs: Sequence[RunConfig],
    out_dirs: Sequence[str | Path | None] | None = None,
    **options: Any,
) -> list[RunResult]:
    """Train ``configs`` as one population (see :class:`Population`); one result per member."""
    return Population(configs, out_dirs, **options).run()
