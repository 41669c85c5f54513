"""Folded ensemble layers against torch's batching rule, inside a population's vmapped loss.

A population's twin-critic layers are ``baddbmm`` ensembles under ``vmap``. Where a probe
finds torch's batching rule rounding differently from a single run, the layer folds the
members into its batch of matrices instead (``layers._folded_baddbmm`` through
``layers.over_members``). This times both ways for one layer, forward alone and forward plus
backward (autograd through the vmapped pass, as a population takes its gradients), at the
population's sizes: the members' weights are views of table rows, batch 128, one torch
thread; the best of 5 rounds, microseconds per call.

    .venv/bin/python benchmarks/ensemble_fold.py
"""

from __future__ import annotations

import time
from collections.abc import Callable

import torch
from torch import Tensor
from torch.func import vmap

from tacrl.models.layers import ensemble_affine

ENSEMBLE, BATCH = 2, 128
LAYERS = ((64, 64), (16, 64), (64, 1))  # (in, out): a hidden layer, a first layer, a Q head


def best_time(fn: Callable[[], object], calls: int = 40, rounds: int = 5) -> float:
    """The best of ``rounds`` means over ``calls`` calls, in microseconds."""
    for _ in range(20):
        fn()
    best = float("inf")
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - start) / calls * 1e6)
    return best


def time_layer(fold: bool, bias: Tensor, x: Tensor, weight: Tensor) -> tuple[float, float]:
    """Microseconds of the vmapped layer's forward pass, and of forward plus backward."""

    def layer(b: Tensor, x: Tensor, w: Tensor) -> Tensor:
        return torch.relu(ensemble_affine(b, x, w, fold))

    leaves = [t.detach().requires_grad_() for t in (bias, x, weight)]

    def forward_backward() -> None:
        torch.autograd.grad(vmap(layer)(*leaves).sum(), leaves)

    return best_time(lambda: vmap(layer)(bias, x, weight)), best_time(forward_backward)


def main() -> None:
    torch.set_num_threads(1)
    print("K | in | out | rule fwd | folded fwd | rule fwd+bwd | folded fwd+bwd (us)")
    for members in (1, 4, 8, 32):
        for in_dim, out_dim in LAYERS:
            size = ENSEMBLE * in_dim * out_dim
            rows = torch.randn(members, size + ENSEMBLE * out_dim + 16)
            weight = rows[:, :size].view(members, ENSEMBLE, in_dim, out_dim)
            bias = rows[:, size : size + ENSEMBLE * out_dim].view(members, ENSEMBLE, 1, out_dim)
            x = torch.randn(members, ENSEMBLE, BATCH, in_dim)
            rule_f, rule_fb = time_layer(False, bias, x, weight)
            fold_f, fold_fb = time_layer(True, bias, x, weight)
            print(
                f"{members} | {in_dim} | {out_dim} | {rule_f:.0f} | {fold_f:.0f} | "
                f"{rule_fb:.0f} | {fold_fb:.0f}"
            )


if __name__ == "__main__":
    main()
