"""Output heads: the last layer of the actor and of the twin critics.

A head maps trunk features to outputs and may use the task ID to pick among several heads (MH)
or choose one task-agnostically (TAMH). The single head is the plain SAC output layer.

- :class:`SingleActorHead` / :class:`SingleCriticHead`: plain SAC.
- :class:`MultiActorHead` / :class:`MultiCriticHead` (MH, task-aware): one output layer per task,
  the task ID picks it.
- :class:`TAMHActorHead` / :class:`TAMHCriticHead` (TAMH, task-agnostic): a fixed number of heads;
  per sample the actor uses its most confident head (lowest policy entropy) and the critic its
  most optimistic head (highest Q).

Spawning MH heads
-----------------
The paper's MH "spawns" (attaches and initialises) a head when a new task ID appears. Here all
``num_tasks`` heads are allocated up front and ``activate(task)`` re-initialises a head at its
task's first appearance. The two are equivalent because a head receives exactly zero gradient
until a sample with its task ID reaches it (the task ID selects the head; nothing else reads it),
and Adam without weight decay leaves a parameter with zero gradient and zero moments exactly
unchanged (the update is ``lr * 0 / (0 + eps) = 0``; gradient clipping rescales zero to zero). So
before its task appears a head is still at its initial values with zero Adam moments: a fresh
head, with no stale optimiser state. Calling ``activate`` is therefore optional; it re-draws the
head so the code mirrors the paper, and makes the head fresh whatever touched it before.

One difference from a head created together with its own new optimiser state remains, and the
reference code has it too (one parameter tensor for all heads): Adam's step counter is per
parameter *tensor*, so a head first used at step t gets Adam's bias correction for step t, not
for step 1. Its first updates are therefore larger than a fresh Adam's would be (about 3x lr at
the first step, up to about 6x after ten steps, back to about 1x after a thousand). Resetting
the optimiser at a task change (Continual World's option) removes it, for all parameters.

Multi-head parameters are stacked tensors (:class:`~tacrl.models.layers.MultiLinear`), never a
Python loop over samples or heads, so a population dimension can be added later (``vmap``).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from tacrl.models.layers import (
    EnsembleMultiLinear,
    EnsembleScalarLinear,
    MultiLinear,
    computes_all_heads,
    linear,
)

# Range of the policy's log-std (clamped by the actor); TAMH ranks heads on the clamped values,
# i.e. on the entropy of the policy that would actually be executed.
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


class ActorHead(nn.Module):
    """``features: [B, H]`` (and ``task: [B]``) to ``(mean, log_std)``, each ``[B, A]``."""

    needs_task_id: bool = False

    def forward(self, features: Tensor, task: Tensor | None) -> tuple[Tensor, Tensor]:
        raise NotImplementedError

    def activate(self, task: int, generator: torch.Generator | None = None) -> bool:
        """Prepare the head of ``task`` at its first appearance; True if it was new.

        Only task-specific heads (MH) do anything; see :meth:`MultiActorHead.activate`.
        """
        return False


class CriticHead(nn.Module):
    """``features: [E, B, H]`` (and ``task: [B]``) to Q-values ``[E, B]``."""

    needs_task_id: bool = False

    def forward(self, features: Tensor, task: Tensor | None) -> Tensor:
        raise NotImplementedError

    def activate(self, task: int, generator: torch.Generator | None = None) -> bool:
        """Prepare the head of ``task`` at its first appearance; True if it was new."""
        return False

    def copy_head_from(self, source: CriticHead, task: int) -> None:
        """Copy the head of ``task`` (and its activation flag) from ``source`` (no-op here).

        Used to give the target critic the freshly initialised head of the online critic.
        """


class SingleActorHead(ActorHead):
    """One linear layer producing the mean and log-std of the Gaussian before the tanh."""

    def __init__(self, hidden_dim: int, act_dim: int) -> None:
        super().__init__()
        self.linear = nn.Linear(hidden_dim, 2 * act_dim)
        self.member_batched = False  # see layers.batch_members_exactly

    def forward(self, features: Tensor, task: Tensor | None) -> tuple[Tensor, Tensor]:
        out = linear(features, self.linear.weight, self.linear.bias, self.member_batched)
        mean, log_std = out.chunk(2, dim=-1)
        return mean, log_std


class SingleCriticHead(CriticHead):
    """One linear output per ensemble member (twin critic)."""

    def __init__(self, ensemble_size: int, hidden_dim: int) -> None:
        super().__init__()
        self.linear = EnsembleScalarLinear(ensemble_size, hidden_dim)

    def forward(self, features: Tensor, task: Tensor | None) -> Tensor:
        return self.linear(features)


def _require_task(task: Tensor | None, name: str) -> Tensor:
    if task is None:
        raise ValueError(f"{name} needs the task ID")
    return task


class _TaskHeads:
    """Activation bookkeeping shared by the MH heads (a mixin over ``nn.Module``).

    See "Spawning MH heads" in the module docstring. The ``active`` buffer records which heads
    have been activated (it is saved in checkpoints).
    """

    active: Tensor

    def _activate(
        self,
        layer: MultiLinear | EnsembleMultiLinear,
        task: int,
        generator: torch.Generator | None,
    ) -> bool:
        if not 0 <= task < layer.num_heads:
            raise ValueError(f"task {task} out of range for {layer.num_heads} heads")
        if bool(self.active[task]):
            return False
        layer.reset_head(task, generator=generator)
        self.active[task] = True
        return True


class MultiActorHead(_TaskHeads, ActorHead):
    """MH actor: one linear ``(mean, log_std)`` layer per task, picked by ``task: [B]``.

    ``features: [B, H]`` to ``(mean, log_std)``, each ``[B, A]``; sample ``b`` goes through head
    ``task[b]`` only. See "Spawning MH heads" in the module docstring.
    """

    needs_task_id = True

    def __init__(self, hidden_dim: int, act_dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.linear = MultiLinear(num_heads, hidden_dim, 2 * act_dim)
        self.register_buffer("active", torch.zeros(num_heads, dtype=torch.bool))

    def forward(self, features: Tensor, task: Tensor | None) -> tuple[Tensor, Tensor]:
        out = self.linear.forward_select(features, _require_task(task, "MultiActorHead"))
        mean, log_std = out.chunk(2, dim=-1)
        return mean, log_std

    def activate(self, task: int, generator: torch.Generator | None = None) -> bool:
        """Re-initialise the head of ``task`` if it was never activated; True if it was new."""
        return self._activate(self.linear, task, generator)


class MultiCriticHead(_TaskHeads, CriticHead):
    """MH critic: per ensemble member, one scalar Q output per task, picked by ``task: [B]``.

    ``features: [E, B, H]`` to ``[E, B]``. See "Spawning MH heads" in the module docstring.
    """

    needs_task_id = True

    def __init__(self, ensemble_size: int, hidden_dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.linear = EnsembleMultiLinear(ensemble_size, num_heads, hidden_dim)
        self.register_buffer("active", torch.zeros(num_heads, dtype=torch.bool))

    def forward(self, features: Tensor, task: Tensor | None) -> Tensor:
        return self.linear.forward_select(features, _require_task(task, "MultiCriticHead"))

    def activate(self, task: int, generator: torch.Generator | None = None) -> bool:
        """Re-initialise the head of ``task`` (every member) if new; True if it was new."""
        return self._activate(self.linear, task, generator)

    @torch.no_grad()
    def copy_head_from(self, source: CriticHead, task: int) -> None:
        """Copy head ``task`` and its ``active`` flag from ``source`` (a MultiCriticHead)."""
        if not isinstance(source, MultiCriticHead):
            raise TypeError("copy_head_from needs a MultiCriticHead source")
        self.linear.weight[:, task] = source.linear.weight[:, task]
        self.linear.bias[:, task] = source.linear.bias[:, task]
        self.active[task] = source.active[task]


class TAMHActorHead(ActorHead):
    """TAMH actor: ``K`` heads; each sample uses its most confident head (lowest entropy).

    ``features: [B, H]`` to ``(mean, log_std)``, each ``[B, A]``. All heads are evaluated
    (``[B, K, 2A]``; with more heads than :func:`~tacrl.models.layers.computes_all_heads`
    allows, only their log-stds, without gradient, and the chosen heads gathered); head ``k``
    is chosen for sample ``b`` when its policy has the lowest entropy. The criterion is taken
    on the pre-tanh diagonal Gaussian, whose entropy is ``sum_a log_std + const``: the entropy
    of the tanh-squashed policy has no closed form and its correction depends on the sampled
    action, while the paper's criterion is the confidence of the policy, which the Gaussian's
    spread measures. Ranking uses the clamped log-std (the policy actually executed); ties go
    to the lowest head index. The choice is not differentiated (argmin); the gradient flows
    into the chosen head of each sample only.

    The reference code takes ``argmax`` of the mean log-std, i.e. the *least* confident head,
    against its own comment ("most_confident_heads"); this follows the paper's definition.
    """

    def __init__(self, hidden_dim: int, act_dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads, self.act_dim = num_heads, act_dim
        self.linear = MultiLinear(num_heads, hidden_dim, 2 * act_dim)

    def forward(self, features: Tensor, task: Tensor | None) -> tuple[Tensor, Tensor]:
        if computes_all_heads(self.num_heads):
            mean, log_std = self.linear.forward_all(features).chunk(2, dim=-1)  # [B, K, A] each
            chosen = self.choose(log_std)
            index = chosen.view(-1, 1, 1).expand(-1, 1, self.act_dim)
            return mean.gather(1, index).squeeze(1), log_std.gather(1, index).squeeze(1)
        # Many heads: the choice needs every head's log-std but no gradient, and only the
        # chosen head's outputs are used, so the all-heads matmul is half as wide and has no
        # backward pass, and the chosen heads are gathered: at 256 heads about a quarter of the
        # heads' arithmetic.
        with torch.no_grad():
            log_stds = self.linear.forward_all(features, columns=slice(self.act_dim, None))
        mean, log_std = self.linear.forward_gathered(features, self.choose(log_stds)).chunk(2, -1)
        return mean, log_std

    @staticmethod
    def choose(log_std: Tensor) -> Tensor:
        """Per-sample head of lowest Gaussian entropy: ``log_std: [B, K, A]`` to ``[B]`` (long)."""
        entropy = log_std.detach().clamp(LOG_STD_MIN, LOG_STD_MAX).sum(-1)  # + const, [B, K]
        return entropy.argmin(dim=1)


class TAMHCriticHead(CriticHead):
    """TAMH critic: ``K`` scalar heads per ensemble member; each uses its most optimistic head.

    ``features: [E, B, H]`` to ``[E, B]``: the max over heads of each member's Q-values, chosen
    per sample and per member (as the reference code does for Q1 and Q2 separately; SAC then
    takes the min over members). The max sends the gradient into the arg-max head only.
    """

    def __init__(self, ensemble_size: int, hidden_dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.linear = EnsembleMultiLinear(ensemble_size, num_heads, hidden_dim)

    def forward(self, features: Tensor, task: Tensor | None) -> Tensor:
        # max (not amax): on an exact tie the gradient goes to one head, not split among them.
        return self.linear.forward_all(features).max(dim=-1).values
