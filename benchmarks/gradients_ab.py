"""A population update's gradients with and without the MLP kernels, alternately in one process.

Whole-population timings on this shared machine drift by 10-15% from one minute to the next
(``benchmarks/README.md``, twenty-fourth session), more than one kernel's gain. This times one
thing, the learner's gradients (``PopulationLearner._gradients``: the members' vmapped loss and
autograd through it) on the same batch, in rounds that alternate between variants of the same
learner, and reports each variant's best time and the median over rounds of its ratio to the
default:

- ``kernels``: the defaults (``model.trunk_kernel: auto``: the trunks with the heads' linear
  layers in their kernel, the actor's sample a kernel);
- ``torch heads and sample``: the trunk kernel, but the heads' layers after it and the
  actor's sample as torch ops (what the twenty-third session ran);
- ``torch MLPs``: the loss's trunks, heads and sample as torch ops (``model.trunk_kernel:
  python`` in the loss's networks).

The batch is the first update's of a real population (same configs as ``population.py``:
quadratic benchmark, 2 tasks, hidden [64, 64], batch 128, history 8, one torch thread)::

    .venv/bin/python benchmarks/gradients_ab.py                     # ER, 32 members, dims 8
    .venv/bin/python benchmarks/gradients_ab.py --method 3rl --size 8
"""

from __future__ import annotations

import argparse
import statistics
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from typing import Any

import torch

from population import BURNIN, config
from tacrl.models import layers, networks
from tacrl.population import Population, PopulationLearner
from trunk_kernel import best_ms


def first_update(method: str, size: int, dims: int) -> tuple[PopulationLearner, tuple[Any, ...]]:
    """A population's learner and the arguments of its first gradient call."""
    captured: list[tuple[PopulationLearner, tuple[Any, ...]]] = []
    original = PopulationLearner._gradients

    def capture(self: PopulationLearner, *args: Any) -> Any:
        if not captured:
            captured.append((self, args))
        return original(self, *args)

    PopulationLearner._gradients = capture  # type: ignore[method-assign]
    try:
        configs = [config(method, dims, seed, BURNIN + 1) for seed in range(size)]
        Population(configs, progress=False).run()
    finally:
        PopulationLearner._gradients = original  # type: ignore[method-assign]
    return captured[0]


@contextmanager
def torch_heads_and_sample() -> Iterator[None]:
    """The heads' layers after the trunk's kernel node and the actor's sample as torch ops."""
    mlp, ensemble = layers.MLP.forward_with_output, layers.EnsembleMLP.forward_with_output
    applies = networks.kernel_applies  # read by Actor.sample alone

    def mlp_separate(self: layers.MLP, x: Any, task: Any, output: Any, batched: bool) -> Any:
        return layers.linear(self(x, task), output.weight, output.bias, batched)

    def ensemble_separate(self: layers.EnsembleMLP, x: Any, task: Any, output: Any) -> Any:
        return output(self(x, task))

    layers.MLP.forward_with_output = mlp_separate  # type: ignore[method-assign]
    layers.EnsembleMLP.forward_with_output = ensemble_separate  # type: ignore[method-assign]
    networks.kernel_applies = lambda x: False
    try:
        yield
    finally:
        layers.MLP.forward_with_output = mlp  # type: ignore[method-assign]
        layers.EnsembleMLP.forward_with_output = ensemble  # type: ignore[method-assign]
        networks.kernel_applies = applies


@contextmanager
def torch_mlps(learner: PopulationLearner) -> Iterator[None]:
    """The loss's trunks (and with them its heads' layers and sample) as torch ops."""
    trunks = [
        m for m in learner.template.modules() if isinstance(m, layers.MLP | layers.EnsembleMLP)
    ]
    fused = [m.fused for m in trunks]
    for m in trunks:
        m.fused = False
    try:
        yield
    finally:
        for m, was in zip(trunks, fused, strict=True):
            m.fused = was


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--method", default="er", help="er (MLP) or 3rl (GRU), default er")
    parser.add_argument("--size", type=int, default=32, help="members K (default 32)")
    parser.add_argument("--dims", type=int, default=8, help="quadratic dims (default 8)")
    parser.add_argument("--rounds", type=int, default=8, help="alternating rounds (8)")
    parser.add_argument("--calls", type=int, default=15, help="calls per variant a round (15)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    learner, call_args = first_update(args.method, args.size, args.dims)
    variants: dict[str, Callable[[], Any]] = {
        "kernels": nullcontext,
        "torch heads and sample": torch_heads_and_sample,
        "torch MLPs": lambda: torch_mlps(learner),
    }
    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(args.rounds):
        for name, variant in variants.items():
            with variant():
                for _ in range(3):  # warm: the variant's first calls allocate
                    learner._gradients(*call_args)
                times[name].append(best_ms(lambda: learner._gradients(*call_args), args.calls))
    print(
        f"{args.method}, K {args.size}, dims {args.dims}: the gradients of one update, ms (the "
        f"best of {args.calls} calls a round, {args.rounds} alternating rounds)"
    )
    print(f"{'variant':24s} {'best':>8s} {'median round':>13s} {'x kernels (median)':>19s}")
    for name, values in times.items():
        ratios = [v / k for v, k in zip(values, times["kernels"], strict=True)]
        print(
            f"{name:24s} {min(values):8.2f} {statistics.median(values):13.2f} "
            f"{statistics.median(ratios):19.2f}"
        )


if __name__ == "__main__":
    main()
