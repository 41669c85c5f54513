"""The transformer encoder's front as one C++ kernel (``kernels/attention.cpp``).

Why: the one-layer transformer encoder of ER-TX and MTL-TX reads a window of ``L`` tuples and
keeps only the newest token's output. Written as torch ops, its front (token embedding,
positions, dropout, the key and value projections of every step, the newest query, the
masked softmax, dropout of the weights, the weighted sum of the values) is about 20 ops forward
and as many backward, each on a ``[members, batch, L, W]`` tensor: in a population of 32 at a
batch of 128, 2 MiB each, and at that size each op waited on memory (``benchmarks/README.md``,
twenty-first session). The kernel computes it in blocks of 64 windows of one member that stay
in the cache and returns only the newest token and the attention output (``[B, W]`` each);
the output projection, residual, norms and feed-forward block run as torch ops on those rows.

What it computes: the torch ops' equations to rounding (tested against the written-out
path, dropout included: the kernel draws the same masks from the same seeds, element for
element). Deterministic: fixed units of 64 windows each sum their own weight gradients, added
in unit order, so the bits do not depend on the thread count, and a population's member gets
its single run's (one call computes every member, below the vmap level:
:func:`~tacrl.models.layers.over_members`). The history window gets no gradient (it is data).

Built with the GRU kernel's module (:mod:`tacrl.models.fused_gru`, same cache, same fallback):
``model.tx_kernel`` picks it (``auto``: where it builds).
"""

from __future__ import annotations

import torch
from torch import Tensor

from tacrl.models import fused_gru
from tacrl.models.layers import over_members

__all__ = ["newest_attention"]


def newest_attention(
    history: Tensor,
    token_weight: Tensor | None,
    token_bias: Tensor | None,
    positions: Tensor,
    in_weight: Tensor,
    in_bias: Tensor,
    seeds: Tensor | None,
    p: float,
    scale: float,
    heads: int,
) -> tuple[Tensor, Tensor]:
    """The newest token and its attention output, ``([B, W], [B, W])``, of windows
    ``history: [B, L, D]``.

    ``token_weight [W, D]``, ``token_bias [W]``: the token embedding (None: the window's
    tuples zero-padded to ``W`` are the tokens), scaled by ``scale``; ``positions [L, W]``: the
    positional rows of the window's slots; ``in_weight [3W, W]``, ``in_bias [3W]``: the
    attention's packed query, key and value projections over ``heads`` heads; ``seeds [2]``
    (int64): the dropout seeds of the tokens and of the attention weights, with probability
    ``p`` (0: no dropout, ``seeds`` unused). Inside a population's vmapped loss every member is
    computed in one call.
    """

    def compute(windows: Tensor, *operands: Tensor | None) -> tuple[Tensor, Tensor]:
        # [members, ...] operands (below the vmap level); an absent one (no token embedding,
        # no dropout) as an empty tensor, which the kernel reads as absent.
        empty = windows.new_empty(0)
        filled = [windows, *(empty if t is None else t for t in operands)]
        kernel = fused_gru._kernel()
        if torch.is_grad_enabled():
            token, mixed = kernel.newest_attention_autograd(*filled, p, scale, heads)
        else:  # acting and targets: no autograd node
            token, mixed = kernel.newest_attention_forward(*filled, p, scale, heads)
        return token, mixed

    return over_members(
        compute, history, token_weight, token_bias, positions, in_weight, in_bias, seeds
    )
