"""How much does knowing the task boundaries buy? ER / 3RL against their boundary-free twins.

Runs ``tacrl compare`` (the library's own command) for ``3rl, 3rl-ta, er, er-ta`` on

- the quadratic benchmark, 8 dims, 4 tasks, with boundaries *aligned* with episode ends
  (3,000 steps per task, episodes of 100) and *not aligned* (3,025 steps per task: every
  switch cuts an episode);
- a 3-task Meta-World sequence (``--metaworld``: 20,000 steps per task, 3 seeds; about 50
  minutes on 2 CPU cores),

then writes ``boundary-knowledge.md`` beside the runs: per setting and method, the mean final
global return (and success on Meta-World) with a 95% percentile-bootstrap interval over seeds,
and the paired difference each boundary-free method makes against its boundary-aware twin
(same seeds, same tasks). Finished settings are reused (``tacrl compare`` runs are skipped when
their ``summary.csv`` exists); delete a setting's directory to re-run it.

    .venv/bin/python benchmarks/task_agnostic_replay.py                     # quadratic only
    .venv/bin/python benchmarks/task_agnostic_replay.py --metaworld         # and Meta-World
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from tacrl.io import atomic_write_text

METHODS = "3rl,3rl-ta,er,er-ta"
PAIRS = (("3rl-ta", "3rl"), ("er-ta", "er"))

SETTINGS: dict[str, list[str]] = {
    "quadratic-aligned": [
        "--benchmark", "quadratic", "--tasks", "4", "--dims", "8", "--steps", "12000",
    ],
    "quadratic-not-aligned": [
        "--benchmark", "quadratic", "--tasks", "4", "--dims", "8", "--steps", "12100",
    ],
}  # fmt: skip
METAWORLD: dict[str, list[str]] = {
    "metaworld-3": [
        "--benchmark", "metaworld", "--tasks", "reach,window-close,button-press-topdown",
        "--episode-length", "200", "--steps-per-task", "20000", "--eval-every", "5000",
        "--eval-episodes", "5",
    ],
}  # fmt: skip


def bootstrap_interval(
    values: np.ndarray, rng: np.random.Generator, resamples: int = 10_000
) -> tuple[float, float]:
    """95% percentile-bootstrap interval of the mean of ``values``."""
    draws = rng.choice(values, size=(resamples, len(values)), replace=True).mean(axis=1)
    return float(np.percentile(draws, 2.5)), float(np.percentile(draws, 97.5))


def _table(
    name: str,
    results: pd.DataFrame,
    quantity: str,
    rng: np.random.Generator,
    random_policy: float | None = None,
) -> str:
    lines = [
        f"\n#### {name}: {quantity.replace('_', ' ')}\n",
        "| method | mean [95% CI] | median | per seed |",
        "| --- | --- | --- | --- |",
    ]
    digits = 2 if "success" in quantity else 1
    for method, group in results.groupby("method", sort=False):
        values = group.sort_values("seed")[quantity].to_numpy()
        lo, hi = bootstrap_interval(values, rng)
        seeds = ", ".join(f"{v:.{digits}f}" for v in values)
        lines.append(
            f"| {method} | {values.mean():.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}] "
            f"| {np.median(values):.{digits}f} | {seeds} |"
        )
    if random_policy is not None:
        lines.append(f"| uniformly random policy | {random_policy:.1f} | | |")
    lines += [
        "",
        "| boundary-free minus boundary-aware (paired by seed) | mean [95% CI] | median |",
    ]
    lines.append("| --- | --- | --- |")
    for free, aware in PAIRS:
        a = results[results["method"] == free].sort_values("seed")[quantity].to_numpy()
        b = results[results["method"] == aware].sort_values("seed")[quantity].to_numpy()
        if len(a) and len(a) == len(b):
            diff = a - b
            lo, hi = bootstrap_interval(diff, rng)
            lines.append(
                f"| {free} - {aware} | {diff.mean():+.{digits}f} [{lo:+.{digits}f}, "
                f"{hi:+.{digits}f}] | {np.median(diff):+.{digits}f} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from tacrl.cli import main as tacrl

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/boundary-knowledge"))
    parser.add_argument("--seeds", default="0,1,2,3,4")
    parser.add_argument("--metaworld", action="store_true", help="also the Meta-World setting")
    parser.add_argument("--metaworld-seeds", default="0,1,2")
    args = parser.parse_args(argv)
    settings = dict(SETTINGS)
    seeds = {name: args.seeds for name in settings}
    if args.metaworld:
        settings.update(METAWORLD)
        seeds.update({name: args.metaworld_seeds for name in METAWORLD})
    rng = np.random.default_rng(0)
    sections = []
    for name, flags in settings.items():
        out = args.out / name
        if not (out / "summary.csv").is_file():
            code = tacrl(
                [
                    "compare", "--methods", METHODS, "--seeds", seeds[name], "--out", str(out),
                    "--overwrite", "--no-progress", *flags,
                ]
            )  # fmt: skip
            if code != 0:
                return code
        results = pd.read_csv(out / "results.csv")
        random_return = float(pd.read_csv(out / "summary.csv")["random_policy_return"].iloc[0])
        sections.append(_table(name, results, "final_global_return", rng, random_return))
        if "final_global_success" in results:
            sections.append(_table(name, results, "final_global_success", rng))
    text = "\n".join(sections) + "\n"
    atomic_write_text(args.out / "boundary-knowledge.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
