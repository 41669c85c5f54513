"""The fused trunk kernel against torch's ops: a critic trunk's forward and backward pass.

Times ``layers.fused_trunk`` (``kernels/trunk.cpp``) and the torch ops a population's critic
trunk runs without it (per layer a ``baddbmm`` over the members' ensembles and a ReLU, the
input shared by the ensemble), forward alone (without gradients, as the target critic runs)
and forward with the backward pass of every weight and bias (the critic loss), on random
inputs and weights, alternately in one process. By default at the sizes of the population
benchmark, and at a few others: members x 2 critics x 128 samples, 16 inputs (dims 8:
observation and action), hidden [64, 64]. Then the twin critic's Q-value layer: after the
trunk kernel as its own torch ops, or as the kernel's last layer (``relu_last=False``, what
``EnsembleMLP.forward_with_output`` runs). Then trunks whose widths are not a multiple of a
vector register, with the input's gradient too. The minimum over rounds of one call each::

    .venv/bin/python benchmarks/trunk_kernel.py
    .venv/bin/python benchmarks/trunk_kernel.py --threads 1
"""

from __future__ import annotations

import argparse
import itertools
import time
from collections.abc import Callable

import torch
from torch import Tensor

from tacrl.models import fused_gru
from tacrl.models.layers import fused_trunk

# (members, ensemble, samples, [inputs, hidden...]): a population of 32 ER members, a single
# run, a population's actors, a population of 128, wider layers.
CASES = [
    (32, 2, 128, [16, 64, 64]),
    (1, 2, 128, [16, 64, 64]),
    (32, 1, 128, [8, 64, 64]),
    (128, 2, 128, [16, 64, 64]),
    (32, 2, 128, [40, 128, 128]),
]


def torch_trunk(x: Tensor, weights: list[Tensor], biases: list[Tensor]) -> Tensor:
    """The torch ops: ``x: [M, 1, B, in]`` shared by the ensemble, ``weights[l]: [M, E, in,
    out]``, ``biases[l]: [M, E, out]``."""
    members, ensemble = weights[0].shape[:2]
    a = x.expand(-1, ensemble, -1, -1).reshape(members * ensemble, *x.shape[2:])
    for w, b in zip(weights, biases, strict=True):
        flat_bias = b.reshape(members * ensemble, 1, -1)
        a = torch.relu(torch.baddbmm(flat_bias, a, w.reshape(members * ensemble, *w.shape[2:])))
    return a.view(members, ensemble, *a.shape[1:])


def best_ms(call: Callable[[], object], rounds: int) -> float:
    best = float("inf")
    for _ in range(rounds):
        start = time.perf_counter()
        call()
        best = min(best, time.perf_counter() - start)
    return best * 1e3


def prepare(description: str) -> argparse.Namespace:
    """A kernel benchmark's arguments (``--threads``, ``--rounds``), its torch threads set and
    the kernels built (or the reason they do not build, as the exit message)."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    parser.add_argument("--rounds", type=int, default=40, help="rounds, the minimum kept (40)")
    args = parser.parse_args()
    available, why = fused_gru.available()
    if not available:
        raise SystemExit(f"the kernels do not build here: {why}")
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch threads: {torch.get_num_threads()}; ms, the minimum of {args.rounds} rounds")
    return args


def main() -> None:
    args = prepare(__doc__.splitlines()[0])
    print("members  E  samples  sizes            forward torch / kernel    fwd+bwd torch / kernel")
    generator = torch.Generator().manual_seed(0)
    print_rows([torch_trunk, fused_trunk], CASES, args.rounds, generator)
    print()
    print("with the critic's Q-value layer: the trunk kernel then the layer's torch ops /")
    print("the layer in the kernel (relu_last=False)")
    print(
        "members  E  samples  sizes            forward separate / in it  fwd+bwd separate / in it"
    )
    print_rows([separate_output, output_in_kernel], OUTPUT_CASES, args.rounds, generator)
    print()
    print("widths off the vector register, with the input's gradient: torch / kernel")
    print("members  E  samples  sizes            forward torch / kernel    fwd+bwd torch / kernel")
    print_rows(
        [torch_trunk, fused_trunk], REMAINDER_CASES, args.rounds, generator, input_gradient=True
    )


def print_rows(
    trunks: list[Callable[..., Tensor]],
    cases: list[tuple[int, int, int, list[int]]],
    rounds: int,
    generator: torch.Generator,
    input_gradient: bool = False,
) -> None:
    """One row of :func:`time_case`'s times and ratios for each case of a table."""
    for members, ensemble, samples, sizes in cases:
        times = time_case(
            trunks, members, ensemble, samples, sizes, rounds, generator, input_gradient
        )
        print(
            f"{members:7d} {ensemble:2d} {samples:8d}  {sizes!s:15s}  "
            f"{times[0]:7.3f} / {times[1]:7.3f} ({times[0] / times[1]:.2f}x)  "
            f"{times[2]:7.3f} / {times[3]:7.3f} ({times[2] / times[3]:.2f}x)"
        )


# Widths that are not a multiple of a vector register (16 floats with AVX-512, 8 with AVX2):
# 3RL's and ER-TX's critic trunk (observation 8, action 8 and a 30-wide context: 46 inputs,
# whose gradient reaches the encoder) and actor trunk (38), and a narrow sweep member (dims 2,
# hidden 24). The kernel's products run a row's last entries in one masked register.
REMAINDER_CASES = [
    (32, 2, 128, [46, 64, 64]),
    (32, 1, 128, [38, 64, 64]),
    (32, 2, 128, [4, 24, 24]),
]


# The twin critic's trunk and Q-value layer (the last size, 1): a population of 32, a single
# run, a population of 128.
OUTPUT_CASES = [
    (32, 2, 128, [16, 64, 64, 1]),
    (1, 2, 128, [16, 64, 64, 1]),
    (128, 2, 128, [16, 64, 64, 1]),
]


def separate_output(x: Tensor, weights: list[Tensor], biases: list[Tensor]) -> Tensor:
    """The trunk kernel, then the one-unit layer as ``EnsembleScalarLinear`` computes it."""
    features = fused_trunk(x, weights[:-1], biases[:-1])
    return (features * weights[-1].mT).sum(-1) + biases[-1]


def output_in_kernel(x: Tensor, weights: list[Tensor], biases: list[Tensor]) -> Tensor:
    return fused_trunk(x, weights, biases, relu_last=False).squeeze(-1)


def operands(
    members: int, ensemble: int, samples: int, sizes: list[int], generator: torch.Generator
) -> tuple[Tensor, list[Tensor], list[Tensor]]:
    """Random inputs ``[M, 1, B, in]`` and weights and biases that train."""
    x = torch.randn(members, 1, samples, sizes[0], generator=generator)
    pairs = list(itertools.pairwise(sizes))
    weights = [
        (torch.randn(members, ensemble, i, o, generator=generator) / i**0.5).requires_grad_()
        for i, o in pairs
    ]
    biases = [
        (torch.randn(members, ensemble, o, generator=generator) * 0.1).requires_grad_()
        for _, o in pairs
    ]
    return x, weights, biases


def alternate(
    trunks: list[Callable[..., Tensor]],
    x: Tensor,
    weights: list[Tensor],
    biases: list[Tensor],
    leaves: list[Tensor],
    upstream: Tensor,
    rounds: int,
) -> list[float]:
    """ms of each of the two ``trunks``' forward pass, then of each with the backward."""

    def forward(trunk: Callable[..., Tensor]) -> Callable[[], object]:
        def call() -> object:
            with torch.no_grad():
                return trunk(x, weights, biases)

        return call

    def backward(trunk: Callable[..., Tensor]) -> Callable[[], object]:
        return lambda: torch.autograd.grad(trunk(x, weights, biases), leaves, upstream)

    calls = [forward(t) for t in trunks] + [backward(t) for t in trunks]
    times = [float("inf")] * 4
    for _ in range(2):  # alternately, twice: the machine drifts
        times = [min(t, best_ms(c, rounds // 2)) for t, c in zip(times, calls, strict=True)]
    return times


def time_case(
    trunks: list[Callable[..., Tensor]],
    members: int,
    ensemble: int,
    samples: int,
    sizes: list[int],
    rounds: int,
    generator: torch.Generator,
    input_gradient: bool = False,
) -> list[float]:
    """ms of the two ``trunks``' forward pass (without gradients, as the target critic runs),
    then of both with the backward pass of every weight and bias (the critic loss), and with
    ``input_gradient`` of the input too (a context's, which reaches the encoder)."""
    x, weights, biases = operands(members, ensemble, samples, sizes, generator)
    leaves = [*weights, *biases]
    if input_gradient:
        x.requires_grad_()
        leaves.append(x)
    with torch.no_grad():
        shape = trunks[0](x, weights, biases).shape
    upstream = torch.randn(shape, generator=generator)
    return alternate(trunks, x, weights, biases, leaves, upstream, rounds)


if __name__ == "__main__":
    main()
