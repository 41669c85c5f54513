"""The cost of a 3RL step against a plain SAC step, both stepped in one process.

``throughput.py`` runs every configuration in its own process, minutes apart; on a VM whose
speed drifts by 10-25% between minutes the ratio of two such rates moves as much. Here one
runner of each method (the same Pendulum configurations as ``throughput.py``) is built in one
process, both are run past the warm-up, and then stepped in interleaved blocks, so that a
drift slows both alike::

    .venv/bin/python benchmarks/step_ratio.py                  # finetuning and 3rl at [64, 64]
    .venv/bin/python benchmarks/step_ratio.py --hidden 400 --blocks 6

``--source DIR`` imports tacrl (and ``throughput.py``) from another checkout, e.g. a
``git worktree`` of an older commit (give it its own ``TACRL_KERNEL_CACHE``), for a before /
after comparison in alternating processes.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hidden", type=int, default=64, help="trunk width (64)")
    parser.add_argument("--blocks", type=int, default=8, help="interleaved blocks per method (8)")
    parser.add_argument("--block-steps", type=int, default=150, help="steps per block (150)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (2)")
    parser.add_argument("--source", type=Path, help="a checkout to import tacrl from")
    args = parser.parse_args()
    root = (args.source or Path(__file__).resolve().parent.parent).resolve()
    sys.path[:0] = [str(root / "src"), str(root / "benchmarks")]

    import torch

    import tacrl
    import throughput
    from tacrl.runner import Runner

    if not Path(tacrl.__file__).resolve().is_relative_to(root):
        raise SystemExit(f"--source: tacrl was imported from {tacrl.__file__}, not {root}")
    torch.set_num_threads(args.threads)
    steps = 300 + args.blocks * args.block_steps
    settings = throughput.Settings(
        steps=max(5000, steps),
        warmup=100,
        batch_size=128,
        threads=args.threads,
        seed=0,
        history_length=8,
    )
    methods = ("finetuning", "3rl")
    runners = {
        m: Runner(throughput.tacrl_config(m, args.hidden, settings), out_dir=None, progress=False)
        for m in methods
    }
    for runner in runners.values():  # past the warm-up, with a few hundred updates done
        for _ in range(300):
            runner.train_step()
            runner.step += 1
    ms_per_step: dict[str, list[float]] = {m: [] for m in methods}
    for _ in range(args.blocks):
        for method, runner in runners.items():
            start = time.perf_counter()
            for _ in range(args.block_steps):
                runner.train_step()
                runner.step += 1
            ms_per_step[method].append((time.perf_counter() - start) / args.block_steps * 1e3)
    sac, rl3 = (statistics.median(ms_per_step[m]) for m in methods)
    print(
        f"{root.name} [{args.hidden}, {args.hidden}]: SAC {sac:.3f} ms/step, 3RL {rl3:.3f} "
        f"ms/step (medians of {args.blocks} blocks of {args.block_steps}), "
        f"3RL step / SAC step {rl3 / sac:.3f}"
    )


if __name__ == "__main__":
    main()
