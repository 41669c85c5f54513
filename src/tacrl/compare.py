"""Train several methods over several seeds on one task sequence and compare them.

Each (method, seed) is an ordinary run directory under ``out/<method>/seed_<k>``; the comparison
reads them back and writes ``results.csv`` (one row per run), ``summary.csv`` (one row per
method), ``curves.csv`` (all evaluation rows) and ``comparison.png``. Runs execute in parallel
worker processes, each with its share of the CPU threads.
"""

from __future__ import annotations

import copy
import io
import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import pandas as pd
import torch
from tqdm.auto import tqdm

from tacrl.config import RunConfig
from tacrl.envs.base import Benchmark
from tacrl.envs.factory import make_benchmark
from tacrl.evaluation import Evaluator, UniformRandomPolicy
from tacrl.io import atomic_write_text, prepare_run_dir
from tacrl.plotting import plot_comparison
from tacrl.registry import resolve


def _run_one(config: dict[str, Any], out_dir: str) -> dict[str, Any]:
    from tacrl.runner import Runner

    result = Runner(RunConfig.from_dict(config), out_dir, overwrite=True, progress=False).run()
    return result.summary


def compare(
    base: RunConfig,
    methods: list[str],
    seeds: list[int],
    out: Path,
    *,
    workers: int = 0,
    overwrite: bool = False,
    progress: bool = True,
) -> pd.DataFrame:
    """Run every method with every seed; return the per-method summary table."""
    jobs: list[tuple[str, int, RunConfig, Path]] = []
    for method in methods:
        for seed in seeds:
            cfg = copy.deepcopy(base)
            cfg.method, cfg.seed = method, seed
            resolved = resolve(cfg)  # every config is checked before any run starts
            jobs.append((method, seed, resolved, out / method / f"seed_{seed}"))
    benchmark = make_benchmark(jobs[0][2].benchmark)
    for *_, run_dir in jobs:
        prepare_run_dir(run_dir, overwrite)

    cpus = os.cpu_count() or 1
    workers = workers or min(cpus, len(jobs))
    threads = max(1, cpus // workers)
    for _, _, cfg, _ in jobs:
        cfg.torch_threads = threads

    summaries: dict[tuple[str, int], dict[str, Any]] = {}
    bar = tqdm(total=len(jobs), disable=not progress, unit="run", desc="runs")
    if workers == 1:
        for method, seed, cfg, run_dir in jobs:
            summaries[(method, seed)] = _run_one(cfg.to_dict(), str(run_dir))
            bar.update(1)
    else:
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            futures = {
                pool.submit(_run_one, cfg.to_dict(), str(run_dir)): (method, seed)
                for method, seed, cfg, run_dir in jobs
            }
            for future in as_completed(futures):
                summaries[futures[future]] = future.result()
                bar.update(1)
    bar.close()

    curves = []
    for method, seed, _, run_dir in jobs:
        metrics = pd.read_csv(run_dir / "metrics.csv")
        metrics.insert(0, "seed", seed)
        metrics.insert(0, "method", method)
        curves.append(metrics)
    curves_df = pd.concat(curves, ignore_index=True)
    results = pd.DataFrame([_result_row(summaries[(m, k)], m, k, d) for m, k, _, d in jobs])
    numeric = ["final_global_return", "final_current_return", "mean_global_return", "steps_per_s"]
    grouped = results.groupby("method", sort=False)[numeric]
    summary = grouped.mean().add_suffix("_mean").join(grouped.sem().add_suffix("_sem"))
    summary.insert(0, "runs", results.groupby("method", sort=False).size())
    summary["final_global_return_median"] = results.groupby("method", sort=False)[
        "final_global_return"
    ].median()
    summary["runs_with_health_warnings"] = (
        results.assign(warned=results["health_warnings"] > 0)
        .groupby("method", sort=False)["warned"]
        .sum()
    )
    summary = summary.reset_index()
    random_returns = random_policy_returns(jobs[0][2], benchmark)
    random_return = sum(random_returns) / len(random_returns)
    summary["random_policy_return"] = random_return
    summary["random_policy_current_return"] = random_returns[-1]

    out.mkdir(parents=True, exist_ok=True)
    for name, frame in [("results", results), ("summary", summary), ("curves", curves_df)]:
        buffer = io.StringIO()
        frame.to_csv(buffer, index=False)
        atomic_write_text(out / f"{name}.csv", buffer.getvalue())
    total = jobs[0][2].total_steps
    boundaries = [i * total // benchmark.num_tasks for i in range(benchmark.num_tasks)]
    title = f"{benchmark.name}: {benchmark.num_tasks} tasks, {total} steps, {len(seeds)} seeds"
    plot_comparison(curves_df, boundaries, out / "comparison.png", title, random_returns)

    print(format_summary(summary, len(seeds)))
    warned = int(summary["runs_with_health_warnings"].sum())
    if warned:
        print(
            f"{warned} of {len(jobs)} runs reported training-health warnings (state drift in "
            "training or evaluation, Q-value runaway): see 'health' in their summary.json"
        )
    print(f"\nwrote {out}/summary.csv, results.csv, curves.csv and comparison.png")
    return summary


def _result_row(summary: dict[str, Any], method: str, seed: int, run_dir: Path) -> dict[str, Any]:
    """One row of ``results.csv`` from a run's summary."""
    row = {
        "method": method,
        "seed": seed,
        "final_global_return": summary["final_global_return"],
        "final_current_return": summary["final_current_return"],
        "mean_global_return": summary["mean_global_return"],
    }
    if "final_global_success" in summary:
        row["final_global_success"] = summary["final_global_success"]
    row.update(
        steps_per_s=summary["steps_per_s"],
        health_warnings=len(summary["health"]["warnings"]),
        run_dir=str(run_dir),
    )
    return row


def random_policy_returns(config: RunConfig, benchmark: Benchmark) -> list[float]:
    """Return of uniform random actions on each task, with the run's evaluation settings
    (their mean is the random policy's global return)."""
    evaluator = Evaluator(
        benchmark, config.eval.episodes, seed=config.seed, device=torch.device("cpu")
    )
    policy = UniformRandomPolicy(benchmark.act_dim, seed=config.seed)
    return [float(r.return_mean) for r in evaluator.evaluate(lambda task: policy)]


def format_summary(summary: pd.DataFrame, n_seeds: int) -> str:
    """The per-method table as text: mean ± standard error over seeds and the median of the
    final global return, with the uniformly random policy (same evaluation) as the last row."""
    header = (
        f"{'method':<16} {'final global return':>22} {'median':>9} "
        f"{'final current return':>22} {'mean global return':>21} {'steps/s':>8}"
    )
    lines = [f"Results over {n_seeds} seeds (mean ± standard error)", header, "-" * len(header)]
    for _, row in summary.iterrows():

        def cell(name: str, row: pd.Series = row) -> str:
            sem = 0.0 if pd.isna(row[f"{name}_sem"]) else row[f"{name}_sem"]
            return f"{row[f'{name}_mean']:.2f} ± {sem:.2f}"

        lines.append(
            f"{row['method']:<16} {cell('final_global_return'):>22} "
            f"{row['final_global_return_median']:>9.2f} "
            f"{cell('final_current_return'):>22} {cell('mean_global_return'):>21} "
            f"{row['steps_per_s_mean']:>8.0f}"
        )
    first = summary.iloc[0]
    lines.append(
        f"{'random policy':<16} {first['random_policy_return']:>22.2f} "
        f"{first['random_policy_return']:>9.2f} {first['random_policy_current_return']:>22.2f} "
        f"{first['random_policy_return']:>21.2f} {'-':>8}"
    )
    return "\n".join(lines)
