"""Where a population's lockstep step goes: wall time of each phase, per update.

Times the phases of :class:`tacrl.population.Population` (the runner's step phases of every
member, the learner's acting and update, and inside the update the stacking of the members'
batches, the gradients (the vmapped loss and autograd through it), the flattening of the
gradients and the table's optimiser step, which also records the parameter movement) with
``time.perf_counter`` around each call, so the split is not inflated the way a cProfile's
per-call overhead inflates many small calls. Same configs as ``population.py`` (quadratic
benchmark, 2 tasks, hidden [64, 64], batch 128, history 8, one torch thread). A first
population of the same shapes runs untimed, so a compiled loss is compiled before the timed
one starts.

    .venv/bin/python benchmarks/population_phases.py                    # ER (MLP), K 32, eager
    .venv/bin/python benchmarks/population_phases.py --compile          # compiled loss
    .venv/bin/python benchmarks/population_phases.py --method 3rl --size 8
    .venv/bin/python benchmarks/population_phases.py --method er-mh --size 16 --num-heads 256
    .venv/bin/python benchmarks/population_phases.py --method er-taskid --size 16 --num-tasks 256
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import torch

from population import BURNIN, config
from tacrl.agents.sac import AgentTable, Layout
from tacrl.population import Population, PopulationLearner
from tacrl.runner import Runner

RUNNER_PHASES = ("begin_step", "finish_step", "training_draws", "record_update", "end_step")


@contextmanager
def timed_phases(totals: dict[str, float]) -> Iterator[None]:
    """Accumulate the wall time of every timed phase into ``totals`` while inside."""
    patched: list[tuple[Any, str, Any]] = []

    def wrap(owner: Any, name: str, key: str) -> None:
        original = getattr(owner, name)

        def timed(*args: Any, **kwargs: Any) -> Any:
            start = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                totals[key] += time.perf_counter() - start

        patched.append((owner, name, original))
        setattr(owner, name, timed)

    for name in RUNNER_PHASES:
        wrap(Runner, name, name)
    wrap(PopulationLearner, "act", "act")
    wrap(PopulationLearner, "update", "update")
    wrap(PopulationLearner, "_stack", "  stack the batches")
    wrap(Layout, "flatten", "  flatten the gradients")
    wrap(AgentTable, "step", "  table step (norms, Adam, Polyak)")
    original_init = PopulationLearner.__init__

    def init(self: PopulationLearner, *args: Any, **kwargs: Any) -> None:
        original_init(self, *args, **kwargs)
        self._gradients = _timed_call(self._gradients, totals)  # type: ignore[method-assign]

    patched.append((PopulationLearner, "__init__", original_init))
    PopulationLearner.__init__ = init  # type: ignore[method-assign]
    try:
        yield
    finally:
        for owner, name, original in reversed(patched):
            setattr(owner, name, original)


def _timed_call(fn: Callable[..., Any], totals: dict[str, float]) -> Callable[..., Any]:
    def timed(*args: Any) -> Any:
        start = time.perf_counter()
        try:
            return fn(*args)
        finally:
            totals["  gradients (vmapped loss, autograd)"] += time.perf_counter() - start

    return timed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--method", default="er", help="er (MLP) or 3rl (GRU), default er")
    parser.add_argument("--size", type=int, default=32, help="members K (default 32)")
    parser.add_argument("--dims", type=int, default=8, help="quadratic dims (default 8)")
    parser.add_argument("--steps", type=int, default=400, help="steps per member (400)")
    parser.add_argument("--compile", action="store_true", help="sac.compile: compiled loss")
    parser.add_argument("--num-tasks", type=int, default=2, help="benchmark.num_tasks (default 2)")
    parser.add_argument(
        "--num-heads", type=int, default=None, help="model.num_heads (MH, TAMH; default: tasks)"
    )
    args = parser.parse_args()
    if args.steps <= BURNIN:
        parser.error(f"--steps: must exceed the burn-in of {BURNIN} steps")
    torch.set_num_threads(1)

    def members(first_seed: int) -> list:
        return [
            config(
                args.method,
                args.dims,
                first_seed + s,
                args.steps,
                compiled=args.compile,
                num_tasks=args.num_tasks,
                num_heads=args.num_heads,
            )
            for s in range(args.size)
        ]

    Population(members(1000), progress=False).run()  # untimed: compiles a compiled loss
    totals: dict[str, float] = defaultdict(float)
    with timed_phases(totals):
        start = time.perf_counter()
        Population(members(0), progress=False).run()
        wall = time.perf_counter() - start
    updates = args.steps - BURNIN
    print(
        f"{args.method}, K {args.size}, dims {args.dims}, {'compiled' if args.compile else 'eager'}"
        f": {args.steps} lockstep steps in {wall:.2f} s ({args.size * args.steps / wall:.0f} "
        "member-steps/s, warm-up and final evaluation included)"
    )
    print(f"{'phase':36s} {'total s':>8s} {'ms per update':>14s}")
    for name, seconds in totals.items():
        print(f"{name:36s} {seconds:8.2f} {seconds / updates * 1e3:14.2f}")
    print(
        f"ms per update: a phase's total over the {updates} updated steps (the runner's phases "
        "also run in the warm-up and burn-in, the final evaluation is in end_step)"
    )


if __name__ == "__main__":
    main()
