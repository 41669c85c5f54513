"""Training diagnostics of the paper's Sec. 4.2 and appendices: gradient conflict, Q-value
stability and parameter-movement entropy (definitions also in ``docs/diagnostics.md``).

Every ``diagnostics_every`` steps (:attr:`tacrl.config.RunConfig.diagnostics_every`; 0: off) a
run's ``train.csv`` row gets four columns:

- ``actor_grad_std`` / ``critic_grad_std``, the **gradient conflict**: the per-sample gradients
  of the update's own loss (:meth:`tacrl.agents.sac.SACNetworks.forward` on a batch of one
  sample of weight 1), their standard deviation across the mini-batch per parameter (``ddof
  = 1``), averaged over *all* parameters of the network (trunk, GRU / transformer encoder,
  heads). The actor's from the actor loss with respect to the actor's parameters, the critic's
  from the critic loss with respect to the critic's (:func:`gradient_std`). They are taken on
  the batch, the Gaussian draws and the parameters of the update they precede, so their mean
  over the batch is that update's gradient.
- ``actor_param_entropy`` / ``critic_param_entropy``, the **parameter-movement entropy** of
  the epoch that ends there, an epoch being the updates since the previous diagnostics row
  (the paper's epoch is one 500-step Meta-World episode; ``--diagnostics-every 500`` gives
  exactly that): the absolute gradients of every update summed per parameter, normalised to a
  distribution ``p``, ``H = -sum p log p`` in nats (:func:`movement_entropy`; at most
  ``log n`` for ``n`` parameters, when all move equally; low when few parameters move).

**Q-value stability** needs nothing extra: ``q_mean`` is logged every ``log_every`` steps, and
:func:`summarise_training` reports its standard deviation over training in ``summary.json``
together with the tail mean of the gradient conflict and the mean entropies.

:class:`TrainingDiagnostics` is the state a run keeps for them; the runner calls it from its
step phases (``training_draws`` before the update, ``record_update`` after it), which a
population runs for each member too, so both record the same numbers.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import torch
from torch import Tensor
from torch.func import grad, vmap

from tacrl.agents.sac import SAC, functional_loss, loss_data
from tacrl.batch import Batch
from tacrl.buffers import ReplayDraws
from tacrl.models.networks import ModelSpec, build_actor_critic

GRADIENT_COLUMNS = ("actor_grad_std", "critic_grad_std")
ENTROPY_COLUMNS = ("actor_param_entropy", "critic_param_entropy")
TAIL_FRACTION = 0.1  # summary.json's gradient conflict: the last 10% of the diagnostics rows

# Per-sample gradients held at once (floats): the batch is processed in chunks of at most this
# many samples x parameters, so that large networks and batches (Meta-World: [400, 400],
# batch 1028) stay within a few hundred MiB.
PER_SAMPLE_FLOATS = 1 << 24


def peek_update_noise(agent: SAC, n: int) -> tuple[Tensor, Tensor]:
    """The Gaussian draws ``(noise_next, noise)``, ``[n, A]`` each, that ``agent``'s next update
    of a batch of ``n`` will make, without consuming them (the generator is put back)."""
    state = agent.generator.get_state()
    draws = agent.draw_noise(n), agent.draw_noise(n)
    agent.generator.set_state(state)
    return draws


def parameter_counts(
    model: ModelSpec, obs_dim: int, act_dim: int, num_tasks: int
) -> tuple[int, int]:
    """Parameters of the actor and of the twin critic of ``model`` at its own widths (an agent
    in a population of mixed widths is zero-padded beyond them)."""
    with torch.device("meta"):  # no memory, no random draws
        actor, critic = build_actor_critic(model, obs_dim, act_dim, num_tasks)
    return sum(p.numel() for p in actor.parameters()), sum(p.numel() for p in critic.parameters())


def gradient_std(
    agent: SAC,
    batch: Batch,
    noise: tuple[Tensor, Tensor] | None = None,
    counts: tuple[int, int] | None = None,
) -> dict[str, Tensor]:
    """Gradient conflict of ``agent`` on ``batch``: ``actor_grad_std`` and ``critic_grad_std``
    (0-d tensors, not synchronised).

    Per sample ``i``, the gradient ``g_i`` of the SAC loss on the batch made of sample ``i``
    alone (weight 1) is computed with ``vmap(grad(...))`` over the batch; the result is
    ``mean_j std_i(g_ij)`` over the network's parameters ``j`` (standard deviation with
    ``ddof = 1``, so NaN for a batch of one). ``noise``: the Gaussian draws of the loss; by
    default those the agent's next update will make (:func:`peek_update_noise`). The agent's
    parameters, its random generators and the global RNG are left as they were (transformer
    dropout draws fresh masks per sample here, from a forked global RNG). ``counts``: the
    number of parameters of actor and critic to average over, :func:`parameter_counts` of the
    agent's own model when it is zero-padded to a population's widths (the padding's gradients
    are exactly zero, so only the divisor changes); by default all of the networks'.
    """
    n = len(batch)
    noise_next, noise_now = peek_update_noise(agent, n) if noise is None else noise
    data = loss_data(batch, torch.ones(n, device=agent.device), noise_next, noise_now)
    layout, table, row = agent.layout, agent.table, agent.row
    params = layout.views(table.params[row].detach())
    target = layout.target_views(table.target[row].detach())
    hyper = {name: values[row] for name, values in table.hyper.items()}
    devices = [agent.device] if agent.device.type == "cuda" else []
    sizes = (layout.actor_size, layout.critic_size) if counts is None else counts
    with torch.random.fork_rng(devices=devices):
        return {
            column: _mean_std(
                *_per_sample_gradients(agent, part, params, target, hyper), data, n, count
            )
            for column, part, count in zip(
                GRADIENT_COLUMNS, ("actor", "critic"), sizes, strict=True
            )
        }


PerSample = Callable[[dict[str, Tensor], dict[str, Tensor]], dict[str, Tensor]]


def _per_sample_gradients(
    agent: SAC,
    part: str,
    params: dict[str, Tensor],
    target: dict[str, Tensor],
    hyper: dict[str, Tensor],
) -> tuple[PerSample, dict[str, Tensor]]:
    """``vmap(grad(...))`` of the ``part`` loss of one sample with respect to the ``part``
    network's parameters, and those parameters (the others are held fixed)."""
    trained = {k: v for k, v in params.items() if k.startswith(f"{part}.")}
    fixed = {k: v for k, v in params.items() if k not in trained}

    def sample_loss(diff: dict[str, Tensor], sample: dict[str, Tensor]) -> Tensor:
        one = {k: v.unsqueeze(0) for k, v in sample.items()}  # a batch of one, weight 1
        loss, _ = functional_loss(agent.nets, part, {**fixed, **diff}, target, one, hyper)
        return loss

    return vmap(grad(sample_loss), in_dims=(None, 0), randomness="different"), trained


def _mean_std(
    per_sample: PerSample,
    trained: dict[str, Tensor],
    data: dict[str, Tensor],
    n: int,
    count: int,
) -> Tensor:
    """``sum_j std_i / count`` of the per-sample gradients ``per_sample(trained, data)``,
    computed in chunks of samples from float64 sums of ``g`` and ``g**2`` per parameter."""
    size = sum(p.numel() for p in trained.values())
    chunk = max(1, PER_SAMPLE_FLOATS // size)
    total = torch.zeros(size, dtype=torch.float64, device=next(iter(data.values())).device)
    squares = torch.zeros_like(total)
    for start in range(0, n, chunk):
        grads = per_sample(trained, {k: v[start : start + chunk] for k, v in data.items()})
        rows = min(chunk, n - start)
        flat = torch.cat([grads[k].reshape(rows, -1) for k in trained], dim=1).double()
        total += flat.sum(0)
        squares += flat.square().sum(0)
    variance = ((squares - total.square() / n) / (n - 1)).clamp(min=0.0)
    return (variance.sqrt().sum() / count).float()


def movement_entropy(abs_grad_sum: Tensor) -> Tensor:
    """Entropy (nats) of ``p = abs_grad_sum / abs_grad_sum.sum()``: ``-sum p log p``, with
    ``0 log 0 = 0``. ``log n`` when all ``n`` entries are equal, 0 when one holds everything;
    NaN when all are zero (nothing moved)."""
    p = abs_grad_sum / abs_grad_sum.sum()
    return -torch.special.xlogy(p, p).sum()


class TrainingDiagnostics:
    """What one run keeps to record its diagnostics, every ``every`` steps (0: never);
    ``counts``: see :func:`gradient_std`.

    The runner calls :meth:`before_update` with each update's rows before the update and
    :meth:`after_update` after it. Before: at a diagnostics step, the gradient conflict on the
    batch (:func:`gradient_std`); every step, the agent's table is asked to record the
    update's applied gradient (:attr:`~tacrl.agents.sac.AgentTable.applied`: the gradient Adam
    takes in, after clipping). After: it is added, in absolute value, to the epoch's sum per
    parameter. The optimiser step records it, not the loss, so a lone agent and a population
    member (whose update is vmapped over many agents) are recorded alike. The epoch sums start
    afresh when the training agent changes (Independent's next task).
    """

    def __init__(self, every: int, counts: tuple[int, int] | None = None) -> None:
        self.every = every
        self.counts = counts  # see gradient_std
        self.abs_grad_sum: Tensor | None = None
        self._agent: SAC | None = None
        self._tracking = False  # an update is under way whose movement is to be summed
        self._pending: dict[str, Tensor] | None = None

    def before_update(
        self, agent: SAC, draws: ReplayDraws, step: int, collect: bool = True
    ) -> None:
        """Called with the rows of the update of (1-based) step ``step``, before it (gathered
        into the batch here only at a diagnostics step).

        ``collect=False``: the caller collects the update's applied gradient itself and
        passes it to :meth:`after_update` (a population, for all its members in one buffer)."""
        if not self.every:
            return
        if self._agent is not None and agent is not self._agent:
            self.abs_grad_sum = None
        self._agent = agent
        if collect:
            agent.table.record_applied()
        self._tracking = True
        if step % self.every == 0:
            self._pending = gradient_std(agent, draws.batch(), counts=self.counts)

    def after_update(self, agent: SAC, moved: Tensor | None = None) -> dict[str, Tensor]:
        """Called after the update: the diagnostics columns of this step's ``train.csv`` row
        (0-d tensors; empty but at diagnostics steps). ``moved``: the absolute applied
        gradient of the update (``[size]``), when the caller collected it (see
        :meth:`before_update`)."""
        if not self._tracking:
            return {}
        self._tracking = False
        if moved is None:
            applied = agent.table.applied
            assert applied is not None, "before_update(collect=True) starts the recording"
            agent.table.applied = None
            moved = applied[agent.row]
        if self.abs_grad_sum is None:
            self.abs_grad_sum = moved.clone()
        else:
            self.abs_grad_sum += moved
        if self._pending is None:
            return {}
        layout, sums = agent.layout, self.abs_grad_sum
        row = {
            **self._pending,
            "actor_param_entropy": movement_entropy(sums[layout.actor_slice]),
            "critic_param_entropy": movement_entropy(sums[layout.critic_slice]),
        }
        self._pending, self.abs_grad_sum = None, None
        return row

    def state_dict(self, agent: SAC) -> dict[str, Any]:
        """The running epoch's sums (checkpointed, so a resumed run records the same
        entropies), in the own layout of ``agent`` (the run's training agent: a population
        member's sums are its single run's, see :meth:`SAC.state_dict`)."""
        sums = self.abs_grad_sum
        return {
            "abs_grad_sum": None if sums is None else agent.own_row(sums).cpu(),
            "shapes": "own",
        }

    def load_state_dict(self, state: Mapping[str, Any], device: torch.device, agent: SAC) -> None:
        """Load a :meth:`state_dict` (or one written before sums were saved in the agent's own
        layout: in the layout the agent is built in)."""
        sums = state["abs_grad_sum"]
        if sums is not None:
            sums = sums.to(device)
            if state.get("shapes") == "own":
                sums = agent.padded_row(sums)
        self.abs_grad_sum = sums


def tail_mean(values: Iterable[float], fraction: float = TAIL_FRACTION) -> float:
    """Mean of the last ``fraction`` (at least one) of the finite ``values``; NaN if none."""
    finite = [v for v in values if math.isfinite(v)]
    if not finite:
        return math.nan
    count = max(1, math.ceil(fraction * len(finite) - 1e-9))
    tail = finite[-count:]
    return sum(tail) / len(tail)


def q_mean_std_over_training(q_means: Iterable[float]) -> float:
    """Training (in)stability (paper Sec. 4.2): the standard deviation (``ddof = 0``) of the
    logged mean Q-value over all of training; NaN without finite values."""
    finite = [v for v in q_means if math.isfinite(v)]
    if not finite:
        return math.nan
    mean = sum(finite) / len(finite)
    return math.sqrt(sum((v - mean) ** 2 for v in finite) / len(finite))


def summarise_training(rows: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """``summary.json``'s diagnostics from the ``train.csv`` rows (in step order):
    ``q_mean_std_over_training``; ``<actor|critic>_grad_std_tail``, the mean of the last 10%
    of the rows holding it (:func:`tail_mean`, the rule of the report's ``train_tail.*``
    columns); ``<actor|critic>_param_entropy_mean``, the mean over all epochs. A key is left out
    when no row holds a finite value."""

    def column(name: str) -> list[float]:
        return [float(r[name]) for r in rows if name in r]

    summary = {
        "q_mean_std_over_training": q_mean_std_over_training(column("q_mean")),
        **{f"{name}_tail": tail_mean(column(name)) for name in GRADIENT_COLUMNS},
        **{f"{name}_mean": tail_mean(column(name), fraction=1.0) for name in ENTROPY_COLUMNS},
    }
    return {k: v for k, v in summary.items() if math.isfinite(v)}
