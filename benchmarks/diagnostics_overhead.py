"""Overhead of the training diagnostics (:mod:`tacrl.diagnostics`) on the default quadratic run.

One run of the default configuration (method ``3rl``: SAC with the GRU history encoder,
quadratic benchmark, 4 tasks, 2 dims, [64, 64], batch 128; ``--threads`` torch threads, no
checkpoints, no evaluations inside the timed steps) trains past its warm-up and burn-in, then
alternates chunks of ``diagnostics_every`` training steps with the diagnostics off and on at the
default interval (off, on, on, off, off, on, ...: ``--repeats`` chunks of each). An "on" chunk
holds exactly what a run with diagnostics pays per interval: one gradient-conflict computation
and the entropy bookkeeping of every update. Alternating chunks of a few seconds in one process
keeps the comparison fair on a machine shared with other jobs, whose load drifts over minutes.
Printed: every chunk's time, the ratio of the median "on" to the median "off" chunk, and the
one-time cost of the first gradient-conflict computation of a process (``torch.func``'s first
backward pass imports ``torch._dynamo``), from which the overhead of a whole default run
(20,000 steps) follows.

    .venv/bin/python benchmarks/diagnostics_overhead.py                  # the recorded figures
    .venv/bin/python benchmarks/diagnostics_overhead.py --repeats 2      # smoke test
"""

from __future__ import annotations

import argparse
import statistics
import time

from tacrl.config import RunConfig
from tacrl.diagnostics import TrainingDiagnostics, gradient_std
from tacrl.registry import resolve
from tacrl.runner import Runner


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=8, help="chunks of each kind")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument(
        "--every", type=int, default=RunConfig().diagnostics_every, help="diagnostics interval"
    )
    args = parser.parse_args()
    every = args.every
    config = RunConfig(torch_threads=args.threads, checkpoint_every=0, diagnostics_every=0)
    config.total_steps = 10**9  # stepped by hand below
    config.eval.every = 10**9
    runner = Runner(config, None, progress=False)
    counts = runner.diagnostics.counts

    def chunk(diagnostics: TrainingDiagnostics) -> float:
        runner.diagnostics = diagnostics
        start = time.perf_counter()
        for _ in range(every):
            runner.train_step()
            runner.end_step(False)
        return time.perf_counter() - start

    while runner.step < every or runner.step % every:  # past warm-up and burn-in, aligned
        runner.train_step()
        runner.end_step(False)
    agent = runner.strategy.agent
    start = time.perf_counter()
    gradient_std(agent, runner.strategy.sample_batch(runner.config.sac.batch_size))
    t_first = time.perf_counter() - start

    times: dict[str, list[float]] = {"off": [], "on": []}
    kinds = ["off", "on", "on", "off"] * (-(-args.repeats // 2))
    for kind in kinds[: 2 * args.repeats]:
        on = kind == "on"
        seconds = chunk(TrainingDiagnostics(every if on else 0, counts))
        times[kind].append(seconds)
        print(
            f"step {runner.step:6d}: {every} steps, diagnostics {kind}: {seconds:.2f} s", flush=True
        )
    off, on = statistics.median(times["off"]), statistics.median(times["on"])
    steps = resolve(RunConfig()).total_steps
    assert steps is not None
    whole = (steps / every * (on - off) + t_first) / (steps / every * off)
    print(
        f"median chunk of {every} steps: off {off:.2f} s, on {on:.2f} s, ratio {on / off:.4f} "
        f"({args.threads} thread(s), {args.repeats} chunks each)"
    )
    print(f"first gradient-conflict computation of a process: {t_first:.2f} s (one-time)")
    print(f"overhead of a default run ({steps} steps) at diagnostics_every={every}: {whole:.2%}")


if __name__ == "__main__":
    main()
