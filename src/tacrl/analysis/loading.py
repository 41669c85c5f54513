"""Load run directories into one table: a row per run, a column per fact about it.

A run directory is any directory holding ``summary.json`` and ``config.yaml`` (what
:class:`tacrl.runner.Runner` writes); :func:`find_run_dirs` accepts runs, ``tacrl compare``
outputs (``<method>/seed_<k>/``) and sweeps, searching directories recursively.

Columns of :func:`load_runs`:

* ``run`` (the path relative to the common parent of all runs) and ``run_dir``;
* every scalar of ``summary.json`` under its own name (``method``, ``strategy``, ``seed``,
  ``final_global_return``, ...), nested ones dotted (``health.state_norm_growth``), lists joined
  with commas (``tasks``), plus ``num_tasks`` and ``health_warnings`` (how many warnings);
* the resolved configuration, flattened: ``config.sac.lr``, ``config.model.hidden_sizes``, ...;
* the last evaluation row of ``metrics.csv``: ``final_eval.<column>``;
* the mean over the last 10% of the ``train.csv`` rows holding a value of each column:
  ``train_tail.<column>`` (``train_tail.q_std``, and the gradient statistics when a run records
  them, every ``diagnostics_every`` steps); the training-stability measure
  ``q_mean_std_over_training`` (the standard deviation of the mean Q-value over all of
  training, paper Sec. 4.2) comes from ``summary.json``, where a run writes it with the other
  diagnostics summaries (:func:`tacrl.diagnostics.summarise_training`), or is computed by the
  same definition from ``train.csv`` for runs that predate it;
* the method attributes the paper correlates with performance (:data:`ATTRIBUTES`): ``ER``
  (strategy ``er`` or ``er-ta``), ``RNN``, ``TX``, ``TaskID`` (the encoder), ``MH`` (head
  ``multi`` or ``tamh``), ``MTL`` (strategy ``mtl``), as 0/1, ``hidden_size`` (the widest trunk
  layer) and ``num_parameters`` (actor and twin critic; Independent keeps one agent per task);
* the setting the paper standardises within: ``benchmark``, ``tasks``, ``total_steps`` and
  ``dims`` (quadratic only), and ``setting``, a readable label that differs between any two
  such combinations (it names the tasks of ``gym`` and custom ``metaworld`` sequences).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml

from tacrl.errors import RunDirectoryError

RUN_FILES = ("summary.json", "config.yaml")
TRAIN_TAIL_FRACTION = 0.1
ATTRIBUTES = ("ER", "RNN", "TX", "TaskID", "MH", "hidden_size", "num_parameters")


def is_run_dir(path: Path) -> bool:
    """Whether ``path`` holds a run (``summary.json`` and ``config.yaml``)."""
    return all((path / name).is_file() for name in RUN_FILES)


def find_run_dirs(paths: Iterable[str | Path]) -> list[Path]:
    """Every run directory at or under ``paths``, each once, in sorted order.

    Raises:
        RunDirectoryError: a path that does not exist, is not a directory, or holds no run.
    """
    found: dict[Path, None] = {}
    for raw in paths:
        path = Path(raw)
        if not path.exists():
            raise RunDirectoryError(f"runs: {path} does not exist")
        if not path.is_dir():
            raise RunDirectoryError(f"runs: {path} is not a directory")
        runs = [path] if is_run_dir(path) else []
        if not runs:
            runs = sorted(p.parent for p in path.rglob("summary.json") if is_run_dir(p.parent))
        if not runs:
            raise RunDirectoryError(
                f"runs: {path} is not a tacrl run directory and holds none "
                "(a run directory has summary.json and config.yaml)"
            )
        for run in runs:
            found[run.resolve()] = None
    return sorted(found)


def load_runs(paths: Iterable[str | Path]) -> pd.DataFrame:
    """One row per run found at or under ``paths`` (columns: the module docstring).

    A path may also be a sweep's results table (``results.parquet`` or ``results.csv``,
    :mod:`tacrl.sweep.results`): its runs with outputs are taken from it as they are, without
    reading every run directory again.
    """
    paths = [Path(p) for p in paths]
    tables = [p for p in paths if p.is_file() and p.suffix in (".parquet", ".csv")]
    frames = [_results_table(p) for p in tables]
    dirs = [p for p in paths if p not in tables]
    if dirs:
        run_dirs = find_run_dirs(dirs)
        parent = Path(os.path.commonpath(run_dirs)) if len(run_dirs) > 1 else run_dirs[0].parent
        frames.append(pd.DataFrame([run_row(d, parent) for d in run_dirs]))
    runs = pd.concat(frames, ignore_index=True) if len(frames) > 1 else frames[0]
    return runs.drop_duplicates("run_dir", keep="last").reset_index(drop=True)


def _results_table(path: Path) -> pd.DataFrame:
    from tacrl.sweep.results import read_results

    try:
        table = read_results(path)
    except (OSError, ValueError, ImportError) as exc:
        raise RunDirectoryError(f"runs: cannot read the results table {path} ({exc})") from None
    if "run_dir" not in table or "status" not in table:
        raise RunDirectoryError(
            f"runs: {path} is not a sweep's results table (no run_dir and status columns)"
        )
    return table[table["run_dir"].notna()].reset_index(drop=True)


def load_curves(runs: pd.DataFrame) -> pd.DataFrame:
    """Every evaluation row of every run's ``metrics.csv``, with ``run``, ``method`` and
    ``setting`` first (runs without evaluations contribute nothing)."""
    return _concat_files(runs, "metrics.csv")


def load_training(runs: pd.DataFrame) -> pd.DataFrame:
    """Every row of every run's ``train.csv``, with ``run``, ``method`` and ``setting`` first."""
    return _concat_files(runs, "train.csv")


def _concat_files(runs: pd.DataFrame, name: str) -> pd.DataFrame:
    frames = []
    for _, row in runs.iterrows():
        table = read_csv_or_none(Path(row["run_dir"]) / name)
        if table is None or table.empty:
            continue
        for position, column in enumerate(("run", "method", "setting")):
            table.insert(position, column, row[column])
        frames.append(table)
    if not frames:
        return pd.DataFrame(columns=["run", "method", "setting", "step"])
    return pd.concat(frames, ignore_index=True)


def read_csv_or_none(path: Path) -> pd.DataFrame | None:
    """The table in ``path``, or None when it is missing or empty (a run that stopped early)."""
    try:
        return pd.read_csv(path)
    except (FileNotFoundError, pd.errors.EmptyDataError):
        return None


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise RunDirectoryError(f"runs: cannot read {path} ({exc})") from None
    if not isinstance(data, dict):
        raise RunDirectoryError(f"runs: {path} is not a JSON object")
    return data


def _read_yaml(path: Path) -> dict[str, Any]:
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise RunDirectoryError(f"runs: cannot read {path} ({exc.__class__.__name__})") from None
    if not isinstance(data, dict):
        raise RunDirectoryError(f"runs: {path} is not a YAML mapping")
    return data


def flatten(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dicts as dotted keys; lists as comma-joined strings (one value per cell)."""
    flat: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(flatten(value, prefix=f"{name}."))
        elif isinstance(value, list | tuple):
            flat[name] = ",".join(str(v) for v in value)
        else:
            flat[name] = value
    return flat


def run_row(run_dir: Path, parent: Path) -> dict[str, Any]:
    summary = _read_json(run_dir / "summary.json")
    config = _read_yaml(run_dir / "config.yaml")
    row: dict[str, Any] = {"run": str(run_dir.relative_to(parent)), "run_dir": str(run_dir)}
    health = summary.get("health", {})
    row.update(flatten(summary))
    row["num_tasks"] = len(summary.get("tasks", []))
    row["health_warnings"] = len(health.get("warnings", [])) if isinstance(health, dict) else 0
    row.pop("health.warnings", None)  # the text lives in summary.json; the count is the column
    row.update(flatten(config, prefix="config."))

    metrics = read_csv_or_none(run_dir / "metrics.csv")
    if metrics is not None and not metrics.empty:
        last = metrics.sort_values("step", kind="stable").iloc[-1]
        row.update({f"final_eval.{k}": v for k, v in last.items()})
    train = read_csv_or_none(run_dir / "train.csv")
    if train is not None and not train.empty:
        row.update(train_tail_means(train))
        if "q_mean_std_over_training" not in row and "q_mean" in train:
            from tacrl.diagnostics import q_mean_std_over_training

            row["q_mean_std_over_training"] = q_mean_std_over_training(train["q_mean"])

    row.update(method_attributes(config))
    row.update(setting_of(summary, config))
    return row


def train_tail_means(
    train: pd.DataFrame, fraction: float = TRAIN_TAIL_FRACTION
) -> dict[str, float]:
    """``train_tail.<column>``: the mean of each numeric column (but ``step``) over the last
    ``fraction`` of the rows holding a value in it (at least one row;
    :func:`tacrl.diagnostics.tail_mean`): the diagnostics columns, recorded every
    ``diagnostics_every`` steps, are empty in the other rows."""
    from tacrl.diagnostics import tail_mean

    ordered = train.sort_values("step", kind="stable") if "step" in train else train
    numeric = ordered.drop(columns=["step"], errors="ignore").select_dtypes("number")
    return {f"train_tail.{k}": tail_mean(numeric[k], fraction) for k in numeric}


def method_attributes(config: dict[str, Any]) -> dict[str, Any]:
    """The paper's method attributes (0/1 flags, hidden size, parameter count) of a config."""
    strategy = config.get("strategy", {}).get("name")
    model = config.get("model", {})
    encoder, head = model.get("encoder"), model.get("head")
    hidden = [int(h) for h in model.get("hidden_sizes", [])]
    return {
        "ER": int(strategy in ("er", "er-ta")),
        "RNN": int(encoder == "rnn"),
        "TX": int(encoder == "tx"),
        "TaskID": int(encoder == "taskid"),
        "MH": int(head in ("multi", "tamh")),
        "MTL": int(strategy == "mtl"),
        "hidden_size": max(hidden) if hidden else np.nan,
        "num_parameters": count_parameters(config),
    }


_BENCHMARK_SHAPES: dict[str, tuple[int, int, int]] = {}


def count_parameters(config: dict[str, Any]) -> float:
    """Parameters of the agent(s) a run trains: actor plus twin critic, times the number of tasks
    for Independent (one agent per task). NaN when the benchmark cannot be built here."""
    import torch

    from tacrl.config import RunConfig
    from tacrl.envs.factory import make_benchmark
    from tacrl.errors import TacrlError
    from tacrl.models.networks import ModelSpec, build_actor_critic

    try:
        cfg = RunConfig.from_dict(config)
        key = repr(cfg.benchmark)
        if key not in _BENCHMARK_SHAPES:
            bench = make_benchmark(cfg.benchmark)
            _BENCHMARK_SHAPES[key] = (bench.obs_dim, bench.act_dim, bench.num_tasks)
        obs_dim, act_dim, num_tasks = _BENCHMARK_SHAPES[key]
        spec = ModelSpec.from_config(cfg.model)
        with torch.random.fork_rng():
            actor, critic = build_actor_critic(spec, obs_dim, act_dim, num_tasks)
    except (TacrlError, ValueError, TypeError, ImportError):
        return np.nan
    agents = num_tasks if cfg.strategy.name == "independent" else 1
    count = sum(p.numel() for net in (actor, critic) for p in net.parameters())
    return float(agents * count)


def setting_of(summary: dict[str, Any], config: dict[str, Any]) -> dict[str, Any]:
    """The (benchmark, tasks, timesteps, dims) combination of a run and a readable label."""
    benchmark = summary.get("benchmark", config.get("benchmark", {}).get("name"))
    tasks = [str(t) for t in summary.get("tasks", [])]
    total_steps = summary.get("total_steps", config.get("total_steps"))
    dims = config.get("benchmark", {}).get("dims") if benchmark == "quadratic" else np.nan
    label = f"{benchmark}, {len(tasks)} tasks"
    if benchmark in ("gym", "metaworld"):  # sequences of any tasks: name them
        label = f"{benchmark} ({', '.join(tasks)})"
    if benchmark == "quadratic":
        label += f", {dims} dims"
    label += f", {total_steps:,} steps" if isinstance(total_steps, int) else ""
    return {
        "benchmark": benchmark,
        "tasks": ",".join(tasks),
        "total_steps": total_steps,
        "dims": dims,
        "setting": label,
    }


def strata(runs: pd.DataFrame, column: str, by: str = "setting") -> dict[str, list[np.ndarray]]:
    """Per method, the finite values of ``column`` in each stratum (one array per distinct value
    of the ``by`` column, in the same order for every method; empty where a method has no run)."""
    keys = sorted(runs[by].astype(str).unique())
    out: dict[str, list[np.ndarray]] = {}
    for method, group in runs.groupby("method", sort=False):
        labels = group[by].astype(str)
        values = [group.loc[labels == key, column].to_numpy(np.float64) for key in keys]
        out[str(method)] = [v[np.isfinite(v)] for v in values]
    return out
