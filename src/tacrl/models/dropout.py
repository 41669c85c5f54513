"""Dropout with masks from a counter-based hash instead of torch's Bernoulli draws.

``F.dropout`` on CPU draws every element from torch's Mersenne Twister (``bernoulli_``), about
7 ns an element on one thread: a fifth of a transformer population's loss (its windows make
the dropped tensors ``[members, batch, history, width]``; ``benchmarks/README.md``, seventeenth
session). :func:`dropout` draws one 62-bit seed per call from the global generator, as
``F.dropout`` draws from it, and decides each element by 32 bits of SplitMix64 of a counter
(the kernel ``kernels/dropout.cpp``; :func:`hash_masks` computes the same numbers with torch
ops where it cannot be built and under transforms other than a population's vmap). Element
``i`` is dropped with probability ``round(p * 2**32) / 2**32`` (``p`` to within ``1.2e-10``)
and otherwise scaled by ``1 / (1 - p)``, as ``F.dropout`` scales it.

Seeds: without :class:`DropoutSeeds`, each call draws one seed from the global generator, as
``F.dropout`` draws from it. An SAC update instead draws one base seed from the agent's own
generator (:meth:`~tacrl.agents.sac.SAC.draw_dropout_seed`) and its loss's dropout calls take
``base + 0``, ``base + 1``, ... in the order they run (:meth:`~tacrl.agents.sac.SACNetworks.
forward` hands the encoders one :class:`DropoutSeeds`): a population's member
then draws exactly its single run's masks, and its vmapped loss makes every member's mask in
one kernel call (below the vmap level, :func:`~tacrl.models.layers.over_members`). The same
seed gives the same mask on every machine and path: the hash is integer arithmetic.
"""

from __future__ import annotations

import torch
from torch import Tensor

from tacrl.models import fused_gru
from tacrl.models.layers import kernel_applies, over_members

__all__ = ["DropoutSeeds", "dropout", "hash_masks", "next_seed"]

_GOLDEN = 0x9E3779B97F4A7C15
_MIX = (0xBF58476D1CE4E5B9, 0x94D049BB133111EB)


def _signed(value: int) -> int:
    """A 64-bit unsigned constant as the int64 with the same bits (torch has no uint64 math)."""
    return value - (1 << 64) if value >= 1 << 63 else value


def _shift_right(z: Tensor, bits: int) -> Tensor:
    """The logical right shift of int64 bits (torch's ``>>`` on int64 is arithmetic)."""
    return (z >> bits) & ((1 << (64 - bits)) - 1)


def _mix(z: Tensor) -> Tensor:
    """SplitMix64's finaliser on int64 bits (multiplications wrap as uint64's do)."""
    z = (z ^ _shift_right(z, 30)) * _signed(_MIX[0])
    z = (z ^ _shift_right(z, 27)) * _signed(_MIX[1])
    return z ^ _shift_right(z, 31)


def _threshold_and_scale(p: float) -> tuple[int, Tensor]:
    """The drop threshold of 32 hash bits and the float32 scale ``1 / (1 - p)`` (a tensor:
    reading it as a Python float would break a compiled graph)."""
    if not 0.0 <= p < 1.0:
        raise ValueError(f"dropout probability {p} is not in [0, 1)")
    scale = torch.tensor(1.0, dtype=torch.float32) / torch.tensor(1.0 - p, dtype=torch.float32)
    return round(p * 2.0**32), scale


def hash_masks(seeds: Tensor, numel: int, p: float) -> Tensor:
    """``[M, numel]`` float32 masks of ``seeds: [M]`` (int64): 0 where an element is dropped,
    ``1 / (1 - p)`` elsewhere; the numbers of the kernel, computed with torch ops."""
    threshold, scale = _threshold_and_scale(p)
    key = _mix(seeds)
    words = (numel + 1) // 2
    counter = torch.arange(1, words + 1, dtype=torch.int64, device=seeds.device) * _signed(_GOLDEN)
    z = _mix(key.unsqueeze(-1) + counter)  # [M, words]
    halves = torch.stack((z & 0xFFFFFFFF, _shift_right(z, 32)), dim=-1).flatten(-2)[..., :numel]
    keep = halves >= threshold
    return torch.where(keep, scale.to(seeds.device), 0.0)


def _kernel_masks(seeds: Tensor, numel: int, p: float) -> Tensor:
    return fused_gru._kernel().dropout_masks(seeds, numel, p)


class DropoutSeeds:
    """The seeds of one loss's dropout calls: ``base + i`` for the ``i``-th call (``base``: an
    int64 scalar, one member's inside a population's vmap; the hash decorrelates neighbouring
    seeds)."""

    def __init__(self, base: Tensor) -> None:
        self.base = base
        self.calls = 0

    def next(self) -> Tensor:
        seed = self.base + self.calls
        self.calls += 1
        return seed


def next_seed(seeds: DropoutSeeds | None, like: Tensor) -> Tensor:
    """The seed of the next dropout call: the next of ``seeds``, or (None) one drawn from the
    global generator, on ``like``'s device."""
    if seeds is None:
        return torch.randint(0, 2**62, (), dtype=torch.int64, device=like.device)
    return seeds.next()


def dropout(x: Tensor, p: float, training: bool, seeds: DropoutSeeds | None = None) -> Tensor:
    """``x`` with each element zeroed with probability ``p`` and the others scaled by
    ``1 / (1 - p)`` when ``training`` (else ``x`` itself), its mask decided by the next seed of
    ``seeds`` (None: one seed drawn from the global generator)."""
    if not training or p == 0.0:
        return x
    seed = next_seed(seeds, x)
    numel = x.numel()
    # Compiling: the torch ops, traced into the graph.
    if not kernel_applies(x):
        mask = hash_masks(seed.unsqueeze(0), numel, p).squeeze(0)
    else:
        mask = over_members(lambda seeds: _kernel_masks(seeds, numel, p), seed)
    return x * mask.view(x.shape)
