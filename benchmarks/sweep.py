"""Sweep throughput: ``tacrl sweep`` against the same runs trained one after another.

One invocation samples ``--samples`` configurations of a built-in spec (default
``paper-synthetic-laptop``, steps capped by ``--max-steps``) and trains them

- one after another as single runs (``Runner``, one torch thread): the baseline;
- as a sweep on the local backend with 1 worker (isolates what grouping into populations and
  the sweep's own bookkeeping gain or cost on one core) and with one worker per core;
- as a sweep on a local Ray instance with one CPU per core (``--ray``).

Reported: wall time, runs per hour and member-steps per second of each, and each as a ratio
to the baseline measured in the same invocation; also how the runs were grouped.

    .venv/bin/python benchmarks/sweep.py                      # the recorded figures (~10 min)
    .venv/bin/python benchmarks/sweep.py --samples 4 --max-steps 200   # smoke run
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from tacrl.config import RunConfig
from tacrl.io import write_json
from tacrl.runner import Runner
from tacrl.sweep.execute import SweepOptions, plan_units, start_sweep
from tacrl.sweep.spec import load_spec


def time_sequential(spec: str, samples: int, seed: int, max_steps: int, out: Path) -> float:
    """Seconds to train the sweep's runs as single runs, one after another."""
    torch.set_num_threads(1)
    started = time.perf_counter()
    for sample in load_spec(spec).sample(samples, seed, max_steps=max_steps):
        Runner(RunConfig.from_dict(sample.config), out / f"r{sample.index}", progress=False).run()
    return time.perf_counter() - started


def time_sweep(
    spec: str, samples: int, seed: int, max_steps: int, out: Path, options: SweepOptions
) -> tuple[float, dict[str, Any]]:
    manifest, _ = start_sweep(spec, samples, out, seed, max_steps, options, dry_run=True)
    units = plan_units(out, manifest, options)
    started = time.perf_counter()  # sampling and the manifest included, as a user waits
    manifest, outcome = start_sweep(spec, samples, out, seed, max_steps, options)
    seconds = time.perf_counter() - started
    assert outcome is not None and outcome.counts["done"] == samples, outcome
    sizes = [len(u.run_ids) for u in units]
    return seconds, {
        "populations": len(units),
        "largest": max(sizes),
        "mean": sum(sizes) / len(sizes),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--spec", default="paper-synthetic-laptop")
    parser.add_argument("--samples", type=int, default=24)
    parser.add_argument("--max-steps", type=int, default=1500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--ray", action="store_true", help="also time the Ray backend")
    parser.add_argument("--out", type=Path, help="write the results as JSON here")
    args = parser.parse_args()
    cores = os.cpu_count() or 1
    samples = load_spec(args.spec).sample(args.samples, args.seed, max_steps=args.max_steps)
    member_steps = sum(int(s.config["total_steps"]) for s in samples)
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        baseline = time_sequential(args.spec, args.samples, args.seed, args.max_steps, root / "seq")
        rows.append({"how": "single runs, one after another", "seconds": baseline})
        variants = [("sweep, local, 1 worker", SweepOptions(workers=1, progress=False))]
        variants.append(
            (f"sweep, local, {cores} workers", SweepOptions(workers=cores, progress=False))
        )
        if args.ray:
            variants.append(
                (
                    f"sweep, Ray (local instance, {cores} CPUs)",
                    SweepOptions(backend="ray", ray_num_cpus=cores, progress=False),
                )
            )
        for i, (name, options) in enumerate(variants):
            seconds, grouping = time_sweep(
                args.spec, args.samples, args.seed, args.max_steps, root / f"s{i}", options
            )
            rows.append({"how": name, "seconds": seconds, **grouping})
    for row in rows:
        row["runs_per_hour"] = round(args.samples / row["seconds"] * 3600, 1)
        row["member_steps_per_s"] = round(member_steps / row["seconds"], 1)
        row["x_baseline"] = round(baseline / row["seconds"], 2)
        row["seconds"] = round(row["seconds"], 1)
    print(
        f"{args.samples} runs of {args.spec} (seed {args.seed}, max-steps {args.max_steps}), "
        f"{member_steps:,} member-steps, {cores} cores"
    )
    header = ("how", "seconds", "runs_per_hour", "member_steps_per_s", "x_baseline")
    print(" | ".join(header) + " | populations (largest, mean)")
    for row in rows:
        grouping = (
            f"{row['populations']} ({row['largest']}, {row['mean']:.1f})"
            if "populations" in row
            else ""
        )
        print(" | ".join(str(row[h]) for h in header) + f" | {grouping}")
    if args.out:
        write_json(args.out, {"args": vars(args) | {"out": str(args.out)}, "rows": rows})


if __name__ == "__main__":
    main()
