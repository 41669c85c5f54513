"""The ``tacrl`` command line: ``run``, ``compare``, ``sweep`` (and ``sweep status``),
``metrics``, ``report``, ``analyze`` and ``list``.

Errors a user can cause (bad flags, impossible configs, an existing run directory) are printed as
one line without a traceback, and the command exits with status 2.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
import textwrap
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tacrl.config import RunConfig, read_yaml_mapping, set_by_path
from tacrl.errors import ConfigError, DivergenceError, RunDirectoryError, TacrlError
from tacrl.registry import METHODS, MODELS, benchmark_table, resolve

# flag -> dotted config path; each flag's value is applied on top of --config.
_FLAG_PATHS = {
    "method": "method",
    "seed": "seed",
    "steps": "total_steps",
    "steps_per_task": "steps_per_task",
    "device": "device",
    "threads": "torch_threads",
    "benchmark": "benchmark.name",
    "dims": "benchmark.dims",
    "task_seed": "benchmark.task_seed",
    "episode_length": "benchmark.episode_length",
    "strategy": "strategy.name",
    "replay_cap": "strategy.replay_cap",
    "buffer_size": "strategy.buffer_size",
    "recent_steps": "strategy.recent_steps",
    "hidden": "model.hidden_sizes",
    "history_length": "model.history_length",
    "context_size": "model.context_size",
    "num_heads": "model.num_heads",
    "tx_hidden_size": "model.tx_hidden_size",
    "tx_heads": "model.tx_heads",
    "tx_positional": "model.tx_positional",
    "tx_token_embedding": "model.tx_token_embedding",
    "tx_dropout": "model.tx_dropout",
    "gru_kernel": "model.gru_kernel",
    "tx_kernel": "model.tx_kernel",
    "trunk_kernel": "model.trunk_kernel",
    "compile": "sac.compile",
    "task_info": "task_info",
    "lr": "sac.lr",
    "batch_size": "sac.batch_size",
    "gamma": "sac.gamma",
    "tau": "sac.tau",
    "warmup_steps": "sac.warmup_steps",
    "burnin_steps": "sac.burnin_steps",
    "max_grad_norm": "sac.max_grad_norm",
    "update_order": "sac.update_order",
    "auto_entropy": "sac.auto_entropy",
    "alpha": "sac.alpha",
    "target_entropy": "sac.target_entropy",
    "eval_every": "eval.every",
    "eval_episodes": "eval.episodes",
    "log_every": "log_every",
    "diagnostics_every": "diagnostics_every",
    "checkpoint_every": "checkpoint_every",
    "snapshot_every": "snapshot_every",
    "loggers": "loggers",
}


def _add_config_flags(p: argparse.ArgumentParser, multi_method: bool) -> None:
    p.add_argument("--config", type=Path, help="YAML file of RunConfig fields (flags override it)")
    p.add_argument(
        "--preset", help="hyperparameter preset under --config and flags: paper-metaworld"
    )
    if not multi_method:
        p.add_argument("--method", help="a method name from `tacrl list` (default: 3rl)")
        p.add_argument("--seed", type=int, help="run seed (default: 0)")
    p.add_argument("--benchmark", help="quadratic | gym | cw10 | cw20 | mw20 | mt10 | metaworld")
    p.add_argument(
        "--tasks",
        help="quadratic: number of tasks; gym/metaworld: comma-separated env ids / task names",
    )
    p.add_argument("--dims", type=int, help="quadratic: observation/action dimension")
    p.add_argument("--task-seed", type=int, help="seed of the task parameters (default: 0)")
    p.add_argument("--episode-length", type=int, help="episode horizon (quadratic default: 100)")
    p.add_argument("--steps", type=int, help="total environment steps over all tasks")
    p.add_argument("--steps-per-task", type=int, help="environment steps per task (or --steps)")
    p.add_argument(
        "--strategy",
        help="override the method's strategy: finetuning | er | er-ta | mtl | independent",
    )
    p.add_argument("--model", choices=sorted(MODELS), help="override the method's model")
    p.add_argument("--replay-cap", type=float, help="ER replay cap beta in [0, 1]")
    p.add_argument("--buffer-size", type=int, help="capacity of each replay store (transitions)")
    p.add_argument("--hidden", help="hidden layer sizes, e.g. 64,64")
    p.add_argument("--history-length", type=int, help="RNN window length h")
    p.add_argument("--context-size", type=int, help="RNN/TX context size")
    p.add_argument("--num-heads", type=int, help="heads of multi/tamh models (default: #tasks)")
    p.add_argument("--tx-hidden-size", type=int, help="transformer width")
    p.add_argument("--tx-heads", type=int, help="transformer attention heads")
    p.add_argument("--tx-positional", help="transformer positions: learned | sinusoidal")
    p.add_argument("--tx-token-embedding", help="transformer token embedding: learned | none")
    p.add_argument("--tx-dropout", type=float, help="transformer dropout (off at evaluation)")
    p.add_argument(
        "--gru-kernel", help="RNN recurrence: auto | fused (C++ kernel) | python (torch ops)"
    )
    p.add_argument(
        "--tx-kernel", help="transformer attention: auto | fused (C++ kernel) | python (torch ops)"
    )
    p.add_argument(
        "--trunk-kernel", help="trunk MLPs: auto | fused (C++ kernel) | python (torch ops)"
    )
    p.add_argument(
        "--compile",
        action="store_const",
        const=True,
        help="torch.compile the SAC loss (single runs; faster small networks, ~10 s to compile)",
    )
    p.add_argument(
        "--task-info",
        help="aware (task ID allowed) | agnostic (boundaries only) | none (neither): refuse "
        "methods that need more",
    )
    p.add_argument(
        "--recent-steps", type=int, help="er-ta: the recency window (latest transitions)"
    )
    p.add_argument("--lr", type=float, help="learning rate")
    p.add_argument("--batch-size", type=int, help="SAC batch size")
    p.add_argument("--gamma", type=float, help="discount")
    p.add_argument("--tau", type=float, help="Polyak coefficient of the target critic")
    p.add_argument("--warmup-steps", type=int, help="steps of uniformly random actions at start")
    p.add_argument("--burnin-steps", type=int, help="steps before the first update")
    p.add_argument("--max-grad-norm", type=float, help="gradient-norm clip (0: off)")
    p.add_argument(
        "--update-order",
        help="joint (all losses from the pre-update networks, one step) | sequential (critic 1st)",
    )
    p.add_argument("--auto-entropy", choices=["on", "off"], help="automatic entropy tuning")
    p.add_argument("--alpha", type=float, help="(initial) entropy coefficient")
    p.add_argument(
        "--target-entropy", type=float, help="entropy target of auto tuning (default: -|A|)"
    )
    p.add_argument("--eval-every", type=int, help="steps between evaluations")
    p.add_argument("--eval-episodes", type=int, help="evaluation episodes per task")
    p.add_argument("--log-every", type=int, help="steps between training-diagnostic rows")
    p.add_argument(
        "--diagnostics-every",
        type=int,
        help="steps between gradient-conflict and parameter-entropy rows (0: off; default 500)",
    )
    p.add_argument("--device", help="cpu | cuda | auto")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="set any config field by dotted path, e.g. --set sac.gamma=0.95 (repeatable)",
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def build_config(args: argparse.Namespace) -> RunConfig:
    """Merge ``--config``, the flags and ``--set`` into a RunConfig (not yet resolved)."""
    return RunConfig.from_dict(_config_data(args))


def _config_data(args: argparse.Namespace) -> dict[str, Any]:
    """:func:`build_config` as a dict (the ``population`` section of ``--config`` left out)."""
    data: dict[str, Any] = {}
    if args.config:
        raw = read_yaml_mapping(args.config)
        raw.pop("population", None)
        data = RunConfig.from_dict(raw).to_dict()
    for flag, path in _FLAG_PATHS.items():
        value = getattr(args, flag, None)
        if value is not None:
            set_by_path(data, path, value)
    if args.tasks is not None:
        bench = data.get("benchmark", {}).get("name", "quadratic")
        if bench in ("gym", "metaworld"):
            set_by_path(data, "benchmark.env_ids", [t for t in args.tasks.split(",") if t])
        else:
            set_by_path(data, "benchmark.num_tasks", args.tasks)
    if getattr(args, "model", None):
        encoder, head = MODELS[args.model]
        set_by_path(data, "model.encoder", encoder)
        set_by_path(data, "model.head", head)
    for item in args.set:
        if "=" not in item:
            raise ConfigError(f"--set: expected KEY=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        set_by_path(data, key.strip(), value.strip())
    if args.preset:
        from tacrl.presets import apply_preset

        num_tasks = resolve(RunConfig.from_dict(data)).benchmark.num_tasks
        data = apply_preset(args.preset, data, num_tasks)
    return data


def _population_members(args: argparse.Namespace) -> list[tuple[str, RunConfig]] | None:
    """The members asked for by ``--seeds`` and the config's ``population`` section, or None
    for a single run."""
    from tacrl.population import expand_members, parse_seeds

    section: dict[str, Any] = {}
    if args.config:
        section = read_yaml_mapping(args.config).get("population") or {}
        if not isinstance(section, dict) or set(section) - {"seeds", "overrides"}:
            raise ConfigError(
                "population: expected a section with 'seeds' (e.g. 0-31) and/or 'overrides' "
                "(dotted path -> list of values, one per member)"
            )
    seeds_text = args.seeds if args.seeds is not None else section.get("seeds")
    overrides = section.get("overrides")
    if seeds_text is None and not overrides:
        return None
    seeds = None if seeds_text is None else parse_seeds(seeds_text, "--seeds")
    if args.seed is not None and seeds is not None:
        raise ConfigError("--seed: give either --seed (one run) or --seeds (a population)")
    return expand_members(_config_data(args), seeds, overrides)


def _default_out(config: RunConfig) -> Path:
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{config.method}-{config.benchmark.name}-seed{config.seed}-{stamp}"


def cmd_run(args: argparse.Namespace) -> int:
    from tacrl.runner import Runner

    if args.resume is not None:
        if (Path(args.resume) / POPULATION_MANIFEST).is_file():
            return _resume_population(args)
        config = _resume_config(args)
        out = args.resume
        status = _run_status(out)
        if status == "completed":
            print(f"run {out} has already completed; nothing to resume")
            return 0
        runner = Runner(config, out, resume=True, progress=not args.no_progress)
    else:
        members = _population_members(args)
        if members is not None:
            return _run_population(args, members)
        if args.batched_env:
            raise ConfigError(
                "--batched-env: only for a population (--seeds or a population section)"
            )
        config = build_config(args)
        out = args.out or _default_out(config)
        runner = Runner(config, out, overwrite=args.overwrite, progress=not args.no_progress)
    if runner.step:
        print(f"resuming {out} at step {runner.step}")
    result = runner.run()
    s = result.summary
    print(f"run directory: {out}")
    if s["status"] == "interrupted":
        print(f"interrupted at step {s['steps_done']}; continue with: tacrl run --resume {out}")
        return 130
    print(
        f"{s['method']}: final global return {s['final_global_return']:.2f}, "
        f"final current return {s['final_current_return']:.2f}, "
        f"{s['steps_per_s']:.0f} steps/s"
    )
    for warning in s["health"]["warnings"]:
        print(f"tacrl: warning: {warning} (health in summary.json)", file=sys.stderr)
    return 0


POPULATION_MANIFEST = "population.json"


def _run_population(args: argparse.Namespace, members: list[tuple[str, RunConfig]]) -> int:
    """Train the members as one population under ``--out``: ``OUT/<member>/`` run directories
    and ``OUT/population.json`` listing them (``tacrl run --resume OUT`` continues it)."""
    from tacrl.io import write_json
    from tacrl.population import Population

    first = members[0][1]
    out = args.out or _default_out(first).with_name(
        _default_out(first).name.replace(f"seed{first.seed}", "population")
    )
    population = Population(
        [cfg for _, cfg in members],
        [out / name for name, _ in members],
        overwrite=args.overwrite,
        progress=not args.no_progress,
        batched_env=args.batched_env,
    )  # every member's config is checked and its directory prepared before anything runs
    write_json(
        out / POPULATION_MANIFEST,
        {"members": [name for name, _ in members], "size": len(members)},
    )
    return _report_population(out, [name for name, _ in members], population.run())


def _resume_population(args: argparse.Namespace) -> int:
    from tacrl.population import Population

    out = Path(args.resume)
    names = json.loads((out / POPULATION_MANIFEST).read_text())["members"]
    configs = []
    for name in names:
        member_args = argparse.Namespace(**{**vars(args), "resume": out / name})
        configs.append(_resume_config(member_args))
    population = Population(
        configs,
        [out / n for n in names],
        resume=True,
        progress=not args.no_progress,
        batched_env=args.batched_env,
    )
    return _report_population(out, names, population.run())


def _report_population(out: Path, names: list[str], results: list[Any]) -> int:
    print(f"population directory: {out} ({len(names)} members)")
    interrupted = False
    for name, result in zip(names, results, strict=True):
        s = result.summary
        if s["status"] == "completed":
            print(
                f"  {name}: final global return {s['final_global_return']:.2f}, "
                f"final current return {s['final_current_return']:.2f}"
            )
        else:
            print(f"  {name}: {s['status']} at step {s['steps_done']}")
            interrupted = interrupted or s["status"] == "interrupted"
    if interrupted:
        print(f"interrupted; continue with: tacrl run --resume {out}")
        return 130
    return 0


_RESUME_FLAGS = (
    "device",
    "threads",
    "checkpoint_every",
    "no_progress",
    "resume",
    "batched_env",
    "loggers",
)


def _resume_config(args: argparse.Namespace) -> RunConfig:
    """The run directory's own config; only device and threads may be changed on resume."""
    defaults = make_parser().parse_args(["run"])
    for name, value in vars(args).items():
        if name not in _RESUME_FLAGS and name != "func" and value != getattr(defaults, name, None):
            flag = "--" + name.replace("_", "-")
            raise ConfigError(
                f"resume: {flag} cannot be combined with --resume (the run keeps its config; "
                "only --device, --threads and --checkpoint-every may change)"
            )
    config_file = Path(args.resume) / "config.yaml"
    if not config_file.is_file():
        raise RunDirectoryError(
            f"resume: {args.resume} is not a tacrl run directory (no config.yaml)"
        )
    config = RunConfig.from_yaml(config_file)
    if args.device is not None:
        config.device = args.device
    if args.threads is not None:
        config.torch_threads = args.threads
    if args.checkpoint_every is not None:
        config.checkpoint_every = args.checkpoint_every
    if args.loggers:
        config.loggers = list(args.loggers)
    return config


def _run_status(run_dir: Path) -> str | None:
    summary = Path(run_dir) / "summary.json"
    try:
        return json.loads(summary.read_text()).get("status")
    except (OSError, ValueError):
        return None


def cmd_compare(args: argparse.Namespace) -> int:
    from tacrl.compare import compare

    base = build_config(args)
    methods = [m for m in args.methods.split(",") if m]
    seeds = [int(s) for s in args.seeds.split(",") if s]
    compare(
        base,
        methods,
        seeds,
        Path(args.out),
        workers=args.workers,
        overwrite=args.overwrite,
        progress=not args.no_progress,
    )
    return 0


def cmd_metrics(args: argparse.Namespace) -> int:
    from tacrl.metrics import format_metrics, run_metrics

    result = run_metrics(args.run_dir, args.reference, quantity=args.quantity, window=args.window)
    print(format_metrics(result))
    print(f"wrote {args.run_dir / 'cw_metrics.json'}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from tacrl.analysis.report import write_report

    report = write_report(args.runs, args.out, reps=args.bootstrap_reps, seed=args.seed)
    for what, why in report.skipped:
        print(f"skipped {what}: {why}")
    print(f"{report.num_runs} runs; {len(report.files)} figures and tables")
    print(f"report: {report.index}")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from tacrl.sweep.execute import SweepOptions, plan_units, start_sweep

    options = SweepOptions(
        backend=args.backend,
        workers=args.workers,
        population_size=args.population_size,
        memory_per_unit_gb=args.memory_per_unit,
        by_width=not args.no_width_grouping,
        by_steps=args.step_grouping,
        retries=args.retries,
        threads_per_unit=args.threads_per_unit,
        min_population=args.min_population,
        address=args.address,
        cpus_per_unit=args.cpus_per_unit,
        gpus_per_unit=args.gpus_per_unit,
        ray_num_cpus=args.ray_num_cpus,
    )
    if args.address and args.backend != "ray":
        raise ConfigError("address: only with --backend ray")
    manifest, outcome = start_sweep(
        args.spec, args.samples, args.out, args.seed, args.max_steps, options, args.dry_run
    )
    if outcome is None:
        units = plan_units(args.out, manifest, options)
        sizes = [len(u.run_ids) for u in units]
        print(f"manifest: {args.out / 'manifest.json'} ({manifest.samples} runs)")
        print(
            f"plan: {sum(sizes)} runs to train in {len(units)} populations "
            f"(mean size {sum(sizes) / max(len(sizes), 1):.1f}, "
            f"{sum(u.total_steps for u in units):,} member-steps)"
        )
        return 0
    counts = outcome.counts
    print(
        f"sweep {manifest.name}: done {counts['done']} (diverged {counts['diverged']}), "
        f"failed {counts['failed']}, left {counts['left']}; {outcome.elapsed_s:.0f} s"
    )
    print(f"results: {args.out / 'results.csv'} (report: tacrl report {args.out} --out REPORT)")
    if outcome.interrupted:
        print("tacrl: interrupted; run the same command again to continue", file=sys.stderr)
        return 130
    if counts["failed"]:
        print("tacrl: some runs failed (tacrl sweep status DIR shows why)", file=sys.stderr)
        return 1
    return 0


def cmd_sweep_status(args: argparse.Namespace) -> int:
    from tacrl.sweep.plan import Manifest
    from tacrl.sweep.results import status_text, write_results

    manifest = Manifest.read(args.dir)
    print(status_text(args.dir, manifest))
    if args.write_results:
        for path in write_results(args.dir, manifest):
            print(f"wrote {path}")
    return 0


def cmd_analyze(args: argparse.Namespace) -> int:
    from tacrl.analysis.representations import analyze_representations

    figure = analyze_representations(args.run, args.out)
    print(f"representations: {figure} (table: {figure.with_suffix('.csv')})")
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    if args.what in ("all", "methods"):
        print(
            f"{'method':<16} {'setting':<8} {'task ID':<8} {'boundaries':<11} {'strategy':<12} "
            f"{'model':<14} about"
        )
        for m in METHODS.values():
            task_id = "uses" if m.task_aware else "-"
            boundaries = "uses" if m.uses_boundaries else "-"
            model = f"{m.encoder}/{m.head}"
            print(
                f"{m.name:<16} {m.setting:<8} {task_id:<8} {boundaries:<11} {m.strategy:<12} "
                f"{model:<14} {m.description}"
            )
        print(
            "task ID: the networks (or Independent's choice of network) use it; boundaries: the"
            " strategy is told of task switches.\n--task-info aware | agnostic | none allows "
            "both | boundaries only | neither."
        )
    if args.what == "all":
        print()
    if args.what in ("all", "benchmarks"):
        print(f"{'benchmark':<10} {'episode':>8} {'default steps':>16}  about; tasks in order")
        for b in benchmark_table():
            length = "env's" if b.episode_length is None else str(b.episode_length)
            steps = (
                f"{b.total_steps:,} total"
                if b.steps_per_task is None
                else f"{b.steps_per_task:,}/task"
            )
            print(f"{b.name:<10} {length:>8} {steps:>16}  {b.description}")
            if b.tasks is None:
                continue
            unique = list(dict.fromkeys(b.tasks))
            repeat = f" (these {len(unique)}, {len(b.tasks) // len(unique)} times)"
            head = f"{len(b.tasks)} tasks{repeat if len(unique) < len(b.tasks) else ''}:"
            print(
                textwrap.fill(
                    f"{head} {', '.join(unique)}",
                    width=100,
                    initial_indent=" " * 4,
                    subsequent_indent=" " * 6,
                    break_on_hyphens=False,
                )
            )
        print("(quadratic: 4 tasks unless --tasks; --steps / --steps-per-task override the budget)")
    if args.what in ("all", "sweeps"):
        from tacrl.sweep.spec import builtin_specs

        if args.what == "all":
            print()
        print(f"{'sweep spec':<24} about (tacrl sweep SPEC --samples N --out DIR)")
        for name, description in builtin_specs().items():
            print(f"{name:<24} {description}")
    return 0


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tacrl", description="Task-agnostic continual RL: SAC, 3RL and baselines."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="train one method on one task sequence")
    _add_config_flags(run, multi_method=False)
    run.add_argument("--out", type=Path, help="run directory (default: runs/<method>-...-<time>)")
    run.add_argument("--overwrite", action="store_true", help="replace an existing run directory")
    run.add_argument(
        "--resume", type=Path, metavar="RUN_DIR", help="continue a stopped run from its checkpoint"
    )
    run.add_argument("--checkpoint-every", type=int, help="steps between checkpoints (0: off)")
    run.add_argument(
        "--snapshot-every",
        type=int,
        help="keep the actor every N steps in RUN_DIR/snapshots (for tacrl analyze; 0: off)",
    )
    run.add_argument(
        "--seeds",
        help="train a population, one member per seed, in lockstep in one process: 0-31 or "
        "0,3,7 (members in OUT/seed_<s>/)",
    )
    run.add_argument(
        "--logger",
        action="append",
        dest="loggers",
        choices=["tensorboard", "wandb"],
        help="also stream scalars to TensorBoard (RUN/tensorboard) or Weights & Biases "
        "(offline, RUN/wandb); repeatable; the CSV files are written either way",
    )
    run.add_argument(
        "--batched-env",
        action="store_true",
        help="with --seeds on the quadratic benchmark: step the members' envs as one tensor op",
    )
    run.set_defaults(func=cmd_run)

    comp = sub.add_parser("compare", help="train several methods x seeds and compare them")
    _add_config_flags(comp, multi_method=True)
    comp.add_argument("--methods", required=True, help="comma-separated method names")
    comp.add_argument("--seeds", default="0,1,2", help="comma-separated seeds (default: 0,1,2)")
    comp.add_argument("--out", required=True, help="output directory")
    comp.add_argument("--workers", type=int, default=0, help="parallel runs (default: CPU count)")
    comp.add_argument("--overwrite", action="store_true", help="replace existing run directories")
    comp.set_defaults(func=cmd_compare)

    met = sub.add_parser(
        "metrics", help="Continual World metrics (performance, forgetting, forward transfer)"
    )
    met.add_argument("run_dir", type=Path, help="a completed run directory")
    met.add_argument(
        "--reference", type=Path, help="an Independent run directory (for forward transfer)"
    )
    met.add_argument(
        "--quantity", choices=["success", "return"], help="default: success if the env reports it"
    )
    met.add_argument("--window", type=int, default=5, help="evaluations averaged for end points")
    met.set_defaults(func=cmd_metrics)

    rep = sub.add_parser(
        "report", help="figures, tables and an index.html from run directories (any number)"
    )
    rep.add_argument(
        "runs",
        nargs="+",
        type=Path,
        help="run directories, directories holding runs (a sweep), or a sweep's results table",
    )
    rep.add_argument("--out", type=Path, required=True, help="report directory")
    rep.add_argument(
        "--bootstrap-reps", type=int, default=2000, help="bootstrap replicates per interval"
    )
    rep.add_argument("--seed", type=int, default=0, help="seed of the bootstrap")
    rep.set_defaults(func=cmd_report)

    swp = sub.add_parser(
        "sweep",
        help="a random search of runs, trained as populations, locally or on Ray "
        "(`tacrl sweep status DIR`: where it stands)",
    )
    swp.add_argument("spec", help="a sweep spec (YAML file) or a built-in one (tacrl list sweeps)")
    swp.add_argument("--samples", type=int, required=True, help="configurations to sample")
    swp.add_argument("--out", type=Path, required=True, help="sweep directory")
    swp.add_argument("--seed", type=int, default=0, help="sampling seed (default: 0)")
    swp.add_argument(
        "--max-steps", type=int, help="cap every run's total steps (recorded in the manifest)"
    )
    swp.add_argument("--backend", choices=["local", "ray"], default="local", help="default: local")
    swp.add_argument("--address", help="ray: address of a running cluster (default: start one)")
    swp.add_argument("--workers", type=int, help="local: worker processes (default: cores)")
    swp.add_argument(
        "--population-size", type=int, default=32, help="most runs per population (default: 32)"
    )
    swp.add_argument(
        "--min-population",
        type=int,
        help="fewest runs trained as one population; smaller units train their runs one after "
        "another (default: by model, 4 for MLP models and the GRU, 3 for the transformer)",
    )
    swp.add_argument(
        "--memory-per-unit",
        type=float,
        help="GB of replay memory per population (default: 80%% of RAM / workers)",
    )
    swp.add_argument(
        "--no-width-grouping",
        action="store_true",
        help="let runs of different hidden widths share a population (padded to the widest)",
    )
    swp.add_argument(
        "--step-grouping",
        action="store_true",
        help="only runs of the same total steps share a population (default: a finished "
        "member leaves the batch, and populations are larger)",
    )
    swp.add_argument(
        "--retries", type=int, default=2, help="further attempts of a failed run (default: 2)"
    )
    swp.add_argument("--threads-per-unit", type=int, default=1, help="torch threads per population")
    swp.add_argument(
        "--cpus-per-unit", type=float, default=1.0, help="ray: CPUs each population declares"
    )
    swp.add_argument(
        "--gpus-per-unit", type=float, default=0.0, help="ray: GPUs each population declares"
    )
    swp.add_argument(
        "--ray-num-cpus", type=int, help="ray without --address: CPUs of the local instance"
    )
    swp.add_argument(
        "--dry-run", action="store_true", help="write the manifest and print the plan only"
    )
    swp.set_defaults(func=cmd_sweep)

    sst = sub.add_parser("sweep-status", help=argparse.SUPPRESS, prog="tacrl sweep status")
    sst.add_argument("dir", type=Path, help="a sweep directory")
    sst.add_argument(
        "--write-results",
        action="store_true",
        help="also (re)write DIR/results.csv|parquet and evals.csv|parquet",
    )
    sst.set_defaults(func=cmd_sweep_status)

    ana = sub.add_parser("analyze", help="analyses of one run (representations: RNN contexts)")
    ana.add_argument(
        "what",
        choices=["representations"],
        help="representations: PCA of the actor's contexts, one episode per task, at every "
        "snapshot (the paper's Figure 1; needs --snapshot-every)",
    )
    ana.add_argument("run", type=Path, help="a run directory")
    ana.add_argument("--out", type=Path, help="output directory (default: RUN/representations)")
    ana.set_defaults(func=cmd_analyze)

    lst = sub.add_parser("list", help="list the methods, the benchmarks and the sweep specs")
    lst.add_argument(
        "what",
        nargs="?",
        default="all",
        choices=["all", "methods", "benchmarks", "sweeps"],
        help="what to list (default: all)",
    )
    lst.set_defaults(func=cmd_list)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = make_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:2] == ["sweep", "status"]:  # `tacrl sweep status DIR`
        argv = ["sweep-status", *argv[2:]]
    args = parser.parse_args(argv)
    try:
        if args.command == "compare" or (args.command == "run" and args.resume is None):
            resolve_check(args)
        return int(args.func(args))
    except DivergenceError as exc:
        print(
            f"tacrl: {exc} (status 'diverged' in summary.json; last checkpoint kept)",
            file=sys.stderr,
        )
        return 3
    except TacrlError as exc:
        print(f"tacrl: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("tacrl: interrupted", file=sys.stderr)
        return 130


def resolve_check(args: argparse.Namespace) -> None:
    """Validate the config of ``run``/``compare`` up front, so errors come before any work."""
    config = build_config(args)
    if args.command == "compare":
        for method in [m for m in args.methods.split(",") if m]:
            config.method = method
            resolve(config)
    else:
        resolve(config)


if __name__ == "__main__":
    sys.exit(main())
