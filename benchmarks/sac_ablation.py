"""Why tacrl's MLP SAC collapsed where Stable-Baselines3's did not: an ablation on the quadratic.

Every tacrl run goes through the library's own command, ``tacrl run`` (``tacrl.cli.main``),
with one flag set per factor, into its own run directory; Stable-Baselines3 SAC runs on the same
gymnasium env (``tacrl/QuadraticOptimization-v0``, same task, same start states) with the same
lr, network, batch, buffer and learning start, and is evaluated by tacrl's own evaluator (same
evaluation envs and seeds as the tacrl run of that seed). Finished runs are skipped, so an
interrupted ablation continues where it stopped.

    .venv/bin/python benchmarks/sac_ablation.py --grid pilot          # dims 4, one task
    .venv/bin/python benchmarks/sac_ablation.py --grid full           # the table in docs/
    .venv/bin/python benchmarks/sac_ablation.py --grid full --report  # tables only

Outputs (``--out``, default ``runs/sac-ablation``): ``results.csv`` (one row per run: setting,
variant, seed, final and mean global return, collapse flags, health signals) and
``ablation.md`` (median, IQM, collapses per variant and setting; the per-seed table of the
issue's setting).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from tacrl.health import training_health
from tacrl.io import atomic_write_text

COLLAPSE = -500.0  # a final global return below this is a collapse (the issue's threshold)


@dataclass(frozen=True)
class Setting:
    """One benchmark setting: a quadratic one (dims, number of tasks, steps per task), or one
    gymnasium env (``gym_env``) trained as a single task."""

    dims: int
    tasks: int
    steps_per_task: int
    gym_env: str | None = None

    @property
    def name(self) -> str:
        if self.gym_env is not None:
            return self.gym_env.split("-")[0].lower()
        return f"d{self.dims}-t{self.tasks}"

    def benchmark_args(self) -> list[str]:
        """The ``tacrl run`` flags that select this setting's benchmark."""
        if self.gym_env is not None:
            return ["--benchmark", "gym", "--tasks", ",".join([self.gym_env] * self.tasks)]
        return [
            "--benchmark", "quadratic", "--task-seed", "0", "--dims", str(self.dims),
            "--tasks", str(self.tasks),
        ]  # fmt: skip


# Factor levels, as ``tacrl run`` flags. "old-default" is what every continual method ran with
# before this study (joint update, automatic entropy tuning from alpha 0.2, gradient clipping at
# 1); "sb3-like" is Stable-Baselines3's SAC (alpha from 1.0, no clipping, critic updated first).
_AUTO, _FIXED = ["--auto-entropy", "on"], ["--auto-entropy", "off"]
_JOINT, _SEQ = ["--update-order", "joint"], ["--update-order", "sequential"]
VARIANTS: dict[str, list[str]] = {
    "old-default": [*_AUTO, "--alpha", "0.2", "--max-grad-norm", "1", *_JOINT],
    "alpha1": [*_AUTO, "--alpha", "1.0", "--max-grad-norm", "1", *_JOINT],
    "clip10": [*_AUTO, "--alpha", "0.2", "--max-grad-norm", "10", *_JOINT],
    "noclip": [*_AUTO, "--alpha", "0.2", "--max-grad-norm", "0", *_JOINT],
    "sequential": [*_AUTO, "--alpha", "0.2", "--max-grad-norm", "1", *_SEQ],
    "alpha1-noclip": [*_AUTO, "--alpha", "1.0", "--max-grad-norm", "0", *_JOINT],
    "sb3-like": [*_AUTO, "--alpha", "1.0", "--max-grad-norm", "0", *_SEQ],
    "alpha1-noclip-h0": [*_AUTO, "--alpha", "1.0", "--max-grad-norm", "0", "--target-entropy", "0"],
    "alpha1-clip10": [*_AUTO, "--alpha", "1.0", "--max-grad-norm", "10", *_JOINT],
    "fixed0.2-noclip": [*_FIXED, "--alpha", "0.2", "--max-grad-norm", "0", *_JOINT],
    "fixed0.2-noclip-seq": [*_FIXED, "--alpha", "0.2", "--max-grad-norm", "0", *_SEQ],
    "fixed0.2-clip1": [*_FIXED, "--alpha", "0.2", "--max-grad-norm", "1", *_JOINT],
    "fixed0.1-noclip": [*_FIXED, "--alpha", "0.1", "--max-grad-norm", "0", *_JOINT],
    "fixed0.05-noclip": [*_FIXED, "--alpha", "0.05", "--max-grad-norm", "0", *_JOINT],
}

_MLP_VARIANTS = [
    "old-default", "alpha1", "clip10", "noclip", "sequential", "alpha1-noclip", "sb3-like",
    "fixed0.2-noclip", "fixed0.2-noclip-seq", "fixed0.2-clip1", "fixed0.1-noclip",
]  # fmt: skip
GRIDS: dict[str, dict[str, Any]] = {
    # The issue's setting: one task, 4 dims, 3,000 steps, plain SAC.
    "pilot": {
        "settings": [Setting(4, 1, 3000)],
        "variants": {"finetuning": list(VARIANTS)},
    },
    # 2, 4, 8 dims; one task of 3,000 steps and a 3-task sequence of 2,000 steps per task.
    "full": {
        "settings": [Setting(d, 1, 3000) for d in (2, 4, 8)]
        + [Setting(d, 3, 2000) for d in (2, 4, 8)],
        "variants": {
            "finetuning": _MLP_VARIANTS,
            "er": _MLP_VARIANTS,
            "3rl": ["old-default", "sb3-like", "fixed0.2-noclip"],
        },
        # The gym family's default (automatic entropy from 1, no clipping) against the old
        # default and the quadratic one on a classic control task, on the first 5 seeds.
        "gym": {
            "settings": [Setting(1, 1, 8000, gym_env="Pendulum-v1")],
            "variants": {
                "finetuning": ["old-default", "alpha1-noclip", "sb3-like", "fixed0.2-noclip"]
            },
            "seeds": 5,
        },
    },
}

GYM_SETTINGS = {
    setting.name: setting
    for grid in GRIDS.values()
    if "gym" in grid
    for setting in grid["gym"]["settings"]
}

COMMON = [
    "--lr", "1e-3", "--hidden", "64,64",
    "--batch-size", "128", "--warmup-steps", "100", "--burnin-steps", "100",
    "--eval-every", "1000", "--eval-episodes", "5", "--threads", "1", "--no-progress",
    "--checkpoint-every", "0",
]  # fmt: skip


def _tacrl_job(args: list[str], out: str) -> str:
    from tacrl.cli import main

    code = main(["run", *args, "--out", out, "--overwrite"])
    if code not in (0, 3):  # 3: diverged (recorded in summary.json)
        raise RuntimeError(f"tacrl run exited with {code}: {' '.join(args)}")
    return out


def _sb3_job(dims: int, steps: int, seed: int, out: str) -> str:
    """SB3 SAC on task 0 of the quadratic, evaluated by tacrl's evaluator at the end."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC as SB3SAC

    import tacrl  # noqa: F401  (registers the env)
    from tacrl.envs import make_quadratic_benchmark
    from tacrl.evaluation import Evaluator
    from tacrl.io import write_json
    from tacrl.models.networks import ModelSpec

    torch.set_num_threads(1)
    env = gym.make("tacrl/QuadraticOptimization-v0", dims=dims, num_tasks=1, seed=0)
    model = SB3SAC(
        "MlpPolicy",
        env,
        learning_rate=1e-3,
        buffer_size=100_000,
        learning_starts=100,
        batch_size=128,
        train_freq=1,
        gradient_steps=1,
        ent_coef="auto",
        policy_kwargs={"net_arch": [64, 64]},
        seed=seed,
        device="cpu",
    )
    model.learn(total_timesteps=steps)

    class SB3Policy:
        uses_task_id = False
        uses_history = False
        model_spec = ModelSpec("none", "single", ())

        @property
        def model(self) -> ModelSpec:
            return self.model_spec

        def act(self, obs, task=None, history=None, deterministic=False):  # type: ignore[no-untyped-def]
            action, _ = model.predict(obs.cpu().numpy(), deterministic=True)
            return torch.as_tensor(action, dtype=torch.float32)

    bench = make_quadratic_benchmark(1, dims, seed=0)
    # The evaluation seed a tacrl run of this seed uses (Runner: 4th stream of the seed).
    eval_seed = int(np.random.SeedSequence(seed).generate_state(5)[3])
    evaluator = Evaluator(bench, 5, eval_seed, torch.device("cpu"))
    result = evaluator.evaluate(lambda task: SB3Policy())
    final = float(np.mean([r.return_mean for r in result]))
    Path(out).mkdir(parents=True, exist_ok=True)
    write_json(
        Path(out) / "summary.json",
        {"status": "completed", "final_global_return": final, "mean_global_return": final},
    )
    return out


def _jobs(grid: dict[str, Any], seeds: list[int], root: Path) -> list[dict[str, Any]]:
    jobs = []
    if "gym" in grid:
        jobs = _jobs(grid["gym"], seeds[: grid["gym"]["seeds"]], root)
    for setting in grid["settings"]:
        for method, variants in grid["variants"].items():
            if setting.tasks == 1 and method == "er":
                continue  # ER on one task is FineTuning (one store, never switched)
            for variant in variants:
                for seed in seeds:
                    out = root / setting.name / method / variant / f"seed_{seed}"
                    args = [
                        *COMMON, *setting.benchmark_args(),
                        "--method", method, "--seed", str(seed),
                        "--steps", str(setting.tasks * setting.steps_per_task),
                        *VARIANTS[variant],
                    ]  # fmt: skip
                    jobs.append(
                        {
                            "setting": setting.name,
                            "dims": setting.dims,
                            "tasks": setting.tasks,
                            "method": method,
                            "variant": variant,
                            "seed": seed,
                            "out": out,
                            "tacrl_args": args,
                        }
                    )
        if setting.tasks == 1 and setting.gym_env is None:
            for seed in seeds:
                out = root / setting.name / "sb3" / "sb3-default" / f"seed_{seed}"
                jobs.append(
                    {
                        "setting": setting.name,
                        "dims": setting.dims,
                        "tasks": 1,
                        "method": "sb3-sac",
                        "variant": "sb3-default",
                        "seed": seed,
                        "out": out,
                        "sb3": (setting.dims, setting.steps_per_task, seed),
                    }
                )
    return jobs


def _done(out: Path) -> bool:
    try:
        return json.loads((out / "summary.json").read_text())["status"] in ("completed", "diverged")
    except (OSError, ValueError, KeyError):
        return False


def _row(job: dict[str, Any]) -> dict[str, Any]:
    summary = json.loads((job["out"] / "summary.json").read_text())
    row = {k: job[k] for k in ("setting", "dims", "tasks", "method", "variant", "seed")}
    row["status"] = summary["status"]
    row["final_global_return"] = summary.get("final_global_return", float("nan"))
    row["mean_global_return"] = summary.get("mean_global_return", float("nan"))
    if "tacrl_args" in job:
        # Recomputed with today's thresholds, so that runs made while they were calibrated count
        # the same as the rest (summary.json keeps what the run printed when it ended).
        train = pd.read_csv(job["out"] / "train.csv")
        episodes = pd.read_csv(job["out"] / "episodes.csv")
        evaluations = pd.read_csv(job["out"] / "metrics.csv")  # max_state_norm since 0.2.0
        health = training_health(
            episodes.to_dict("records"),
            train.to_dict("records"),
            warmup_steps=100,
            eval_rows=evaluations.to_dict("records"),
        )
        row["state_norm_growth"] = health["state_norm_growth"]
        row["eval_state_norm_growth"] = health["eval_state_norm_growth"]
        row["q_scale_trend"] = health["q_scale_trend"]
        row["health_warnings"] = len(health["warnings"])
        last_third = train[train["step"] > train["step"].max() * 2 / 3]
        for name in ("alpha", "entropy", "q_mean", "critic_grad_norm", "actor_grad_norm"):
            if name in last_third:
                row[f"{name}_last_third"] = float(last_third[name].median())
    return row


def _iqm(values: pd.Series) -> float:
    v = np.sort(values.dropna().to_numpy())
    n = len(v)
    return float(v[n // 4 : n - n // 4].mean()) if n else float("nan")


def _random_returns(settings: list[str]) -> dict[str, float]:
    """The uniformly random policy's global return per setting (seed 0's evaluation)."""
    from tacrl.compare import random_policy_returns
    from tacrl.config import RunConfig
    from tacrl.envs.factory import make_benchmark
    from tacrl.registry import resolve

    out = {}
    for name in settings:
        cfg = RunConfig(method="finetuning", total_steps=1000)
        if name in GYM_SETTINGS:
            cfg.benchmark.name = "gym"
            cfg.benchmark.env_ids = [GYM_SETTINGS[name].gym_env]
        else:
            dims, tasks = (int(part[1:]) for part in name.split("-"))
            cfg.benchmark.num_tasks, cfg.benchmark.dims = tasks, dims
            cfg.total_steps = 1000 * tasks
        cfg = resolve(cfg)
        returns = random_policy_returns(cfg, make_benchmark(cfg.benchmark))
        out[name] = float(np.mean(returns))
    return out


def report(rows: pd.DataFrame, out: Path) -> str:
    """Markdown: per method, variants x settings (median final global return and collapses),
    the per-seed table of the issue's setting, the mechanism and the health calibration."""
    on_gym = rows["setting"].isin(list(GYM_SETTINGS))
    gym_rows, rows = rows[on_gym], rows[~on_gym].copy()
    rows["collapsed"] = rows["final_global_return"] < COLLAPSE
    settings = list(dict.fromkeys(rows["setting"]))
    randoms = _random_returns(settings + list(dict.fromkeys(gym_rows["setting"])))
    lines = [
        "Cells: median final global return over seeds, and in brackets the number of seeds "
        f"that collapsed (final global return below {COLLAPSE:.0f}) / seeds.",
    ]
    for method in dict.fromkeys(rows["method"]):
        if method == "sb3-sac":
            continue
        shown = [
            x for x in settings if len(rows[(rows["method"] == method) & (rows["setting"] == x)])
        ]
        lines += [f"\n#### {method}\n", "| variant | " + " | ".join(shown) + " |"]
        lines.append("| --- " * (len(shown) + 1) + "|")
        blocks = [rows[rows["method"] == method]]
        if method == "finetuning":
            blocks.append(rows[rows["method"] == "sb3-sac"])
        for block in blocks:
            for variant in dict.fromkeys(block["variant"]):
                cells = []
                for setting in shown:
                    g = block[(block["variant"] == variant) & (block["setting"] == setting)]
                    r = g["final_global_return"]
                    cells.append(
                        f"{r.median():.1f} ({int(g['collapsed'].sum())}/{len(g)})" if len(g) else ""
                    )
                lines.append(f"| {variant} | " + " | ".join(cells) + " |")
        lines.append(
            "| uniformly random | " + " | ".join(f"{randoms[x]:.1f}" for x in shown) + " |"
        )

    issue = rows[(rows["setting"] == "d4-t1") & (rows["method"].isin(["finetuning", "sb3-sac"]))]
    if len(issue):
        table = issue.pivot_table(
            index="variant", columns="seed", values="final_global_return", sort=False
        )
        lines += ["\n#### The issue's setting (d4-t1, one task, 3,000 steps), every seed\n"]
        lines.append("| variant | " + " | ".join(str(c) for c in table.columns) + " | median |")
        lines.append("| --- " * (len(table.columns) + 2) + "|")
        for variant, values in table.iterrows():
            cells = " | ".join(f"{v:,.0f}" for v in values)
            lines.append(f"| {variant} | {cells} | {values.median():,.1f} |")

    tacrl_runs = rows[rows["method"] != "sb3-sac"]
    auto = tacrl_runs[tacrl_runs["variant"].isin(["old-default", "alpha1", "sequential"])]
    if len(auto) and "critic_grad_norm_last_third" in auto:
        lines += [
            "\n#### Mechanism: entropy coefficient and clipped critic steps\n",
            "| runs | n | median alpha (last third) | median entropy | median critic grad norm "
            "before clipping (clip-1 runs) |",
            "| --- | --- | --- | --- | --- |",
        ]
        for label, g in (("collapsed", auto[auto["collapsed"]]), ("not", auto[~auto["collapsed"]])):
            clipped = g[g["variant"].isin(["old-default", "alpha1", "sequential"])]
            lines.append(
                f"| auto-entropy, clip 1, {label} | {len(g)} | "
                f"{g['alpha_last_third'].median():.3f} | {g['entropy_last_third'].median():.2f} | "
                f"{clipped['critic_grad_norm_last_third'].median():.1f} |"
            )
    if "health_warnings" in tacrl_runs:
        warned = tacrl_runs["health_warnings"] > 0
        beats_random = tacrl_runs["final_global_return"] > tacrl_runs["setting"].map(randoms)
        lines += [
            "\n#### Health warnings against outcomes (all tacrl runs)\n",
            "| outcome | runs | with a warning |",
            "| --- | --- | --- |",
        ]
        for label, mask in (
            ("collapsed (< -500)", tacrl_runs["collapsed"]),
            ("between", ~tacrl_runs["collapsed"] & ~beats_random),
            ("above the random policy", beats_random),
        ):
            lines.append(f"| {label} | {int(mask.sum())} | {int((warned & mask).sum())} |")
    for setting in dict.fromkeys(gym_rows["setting"]):
        g = gym_rows[gym_rows["setting"] == setting]
        env = GYM_SETTINGS[setting]
        lines += [
            f"\n#### {env.gym_env}, one task, {env.steps_per_task:,} steps (final return)\n",
            "| variant | seeds | median | worst | best |",
            "| --- | --- | --- | --- | --- |",
        ]
        for variant, v in g.groupby("variant", sort=False)["final_global_return"]:
            lines.append(
                f"| {variant} | {len(v)} | {v.median():.1f} | {v.min():.1f} | {v.max():.1f} |"
            )
        lines.append(f"| uniformly random | | {randoms[setting]:.1f} | | |")
    text = "\n".join(lines) + "\n"
    atomic_write_text(out / "ablation.md", text)
    return text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", choices=sorted(GRIDS), default="pilot")
    parser.add_argument("--seeds", default="0-9", help="e.g. 0-9 or 0,3,4")
    parser.add_argument("--out", type=Path, default=Path("runs/sac-ablation"))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--variants", help="comma-separated subset of the grid's variants")
    parser.add_argument("--methods", help="comma-separated subset of the grid's methods")
    parser.add_argument("--report", action="store_true", help="only build the tables")
    args = parser.parse_args(argv)
    if "-" in args.seeds:
        lo, hi = (int(x) for x in args.seeds.split("-"))
        seeds = list(range(lo, hi + 1))
    else:
        seeds = [int(s) for s in args.seeds.split(",")]
    if args.variants:
        unknown = set(args.variants.split(",")) - set(VARIANTS) - {""}
        if unknown:
            parser.error(f"--variants: unknown {sorted(unknown)} (known: {', '.join(VARIANTS)})")

    def subset(grid: dict[str, Any]) -> dict[str, Any]:
        grid = {**grid, "variants": dict(grid["variants"])}
        if args.methods:
            keep = [m for m in args.methods.split(",") if m]
            grid["variants"] = {m: v for m, v in grid["variants"].items() if m in keep}
        if args.variants:
            chosen = [v for v in args.variants.split(",") if v]
            grid["variants"] = {m: chosen for m in grid["variants"]}
        if "gym" in grid:
            grid["gym"] = subset(grid["gym"])
        return grid

    grid = subset(GRIDS[args.grid])
    jobs = _jobs(grid, seeds, args.out)
    # Cheap runs first, so that most of the table exists early; 3RL (GRU) runs last.
    todo = sorted(
        (job for job in jobs if not _done(job["out"])), key=lambda job: job["method"] == "3rl"
    )
    if not args.report and todo:
        bar = tqdm(total=len(todo), unit="run", desc="ablation")
        with ProcessPoolExecutor(args.workers, mp_context=mp.get_context("spawn")) as pool:
            futures = [
                pool.submit(_sb3_job, *job["sb3"], str(job["out"]))
                if "sb3" in job
                else pool.submit(_tacrl_job, job["tacrl_args"], str(job["out"]))
                for job in todo
            ]
            for future in as_completed(futures):
                future.result()
                bar.update(1)
        bar.close()
    rows = pd.DataFrame([_row(job) for job in jobs if _done(job["out"])])
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "results.csv", rows.to_csv(index=False))
    print(report(rows, args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
