"""Continual World metrics (Wołczyk et al. 2021): average performance, forgetting, forward
transfer, computed from a run directory's ``metrics.csv`` and ``summary.json``.

Notation. ``p_i(t)`` is the score of task ``i`` at the evaluation at step ``t`` (the
``success_task_<i>`` column by default, ``return_task_<i>`` with ``quantity="return"``). There are
``T`` tasks with boundaries ``b_0 < b_1 < ... < b_{T-1}`` (the first step of each task, from
``summary.json``) and ``b_T = total_steps``. Task ``i`` is trained on steps ``[b_i, b_{i+1})``.

Which evaluations belong to task ``i``. The evaluation logged at step ``t`` sees the agent after
``t`` training steps, so the evaluation at exactly ``b_i`` comes *before* any training on task
``i``: it is the last point of task ``i-1``. Task ``i``'s training window is therefore the set of
evaluations with::

    W_i = { t : b_i < t <= b_{i+1} }

which are exactly the rows whose ``current_task`` is ``i`` (Continual World's ``train/active_env``
rows). An evaluation at step 0, if any, belongs to no window.

End points (Continual World averages the last ``w = 5`` evaluations, ``tail(5)``)::

    end_i(task)  = mean of p_i over the last w evaluations of W_i          (end of task i)
    end_i(run)   = mean of p_i over the last w evaluations of W_{T-1}      (end of the run)

End points never reach back across a task boundary: a task window with fewer than ``w``
evaluations uses all of them (at least one is required, otherwise a ``ConfigError``). When every
window holds at least ``w`` evaluations (Continual World: 50 per task), ``end_i(run)`` is simply the
mean of the run's last ``w`` evaluations, as in Continual World. A consequence of the rule is that
the last task's forgetting is exactly 0 for any ``w``. For a multi-task run (no boundaries) the end
of the run is the last ``w`` evaluations overall and only ``P`` is defined.

Metrics::

    P    = (1/T) sum_i end_i(run)                                  average performance
    F_i  = end_i(task) - end_i(run)                                forgetting of task i
    F    = (1/T) sum_{i=0}^{T-1} F_i                               all T tasks, the last one
                                                                   (F_{T-1} = 0) included, as in
                                                                   Continual World
    AUC_i   = (1/|W_i|) sum_{t in W_i} p_i(t)                      plain mean over the window
    AUC_i^b = the same for task i in the reference (Independent) run, with ITS boundaries and ITS
              total_steps
    FT_i = (AUC_i - AUC_i^b) / (1 - AUC_i^b)                       NaN when AUC_i^b == 1
    FT   = nanmean_i FT_i                                          NaN when every FT_i is NaN

``AUC_i`` is the plain mean of the evaluations in ``W_i`` (what Continual World's code does:
``groupby(active_env).mean()``). With evaluations every ``e`` steps this is a right Riemann sum of
the learning curve over the window, normalised by its length; no trapezoid, and the value at the
window start (the evaluation at ``b_i``, before training on ``i``) is not used. The reference run
may use another step budget or evaluation frequency: only the normalised mean is compared.

Forward transfer needs scores in ``[0, 1]`` (the ``1 - AUC^b`` normalisation), so it is refused
for ``quantity="return"``.
"""

from __future__ import annotations

import itertools
import json
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from tacrl.errors import ConfigError, RunDirectoryError
from tacrl.io import write_json

QUANTITIES = ("success", "return")
RESULT_NAME = "cw_metrics.json"
DEFAULT_WINDOW = 5

Reference = tuple[pd.DataFrame, list[int], int]


def continual_world_metrics(
    metrics: pd.DataFrame,
    boundaries: list[int],
    total_steps: int,
    reference: Reference | None = None,
    quantity: str = "success",
    window: int = DEFAULT_WINDOW,
    *,
    task_names: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Continual World metrics of one run (definitions in the module docstring).

    ``metrics`` is a run's ``metrics.csv`` (a ``step`` column and ``<quantity>_task_<i>``
    columns), ``boundaries`` the first step of each task (``[]`` for a multi-task run: then only
    the average performance is computed), ``total_steps`` the run's step budget.
    ``reference`` is ``(metrics, boundaries, total_steps)`` of an Independent run on the same
    tasks; without it ``forward_transfer`` is None. ``window`` is the number of evaluations
    averaged for end points. ``task_names`` only labels the per-task entries.

    Returns ``{"average_performance", "forgetting", "forward_transfer", "per_task", "quantity",
    "window", "num_tasks"}``; ``per_task`` is a list of ``{"task", "name", "final",
    "end_of_task", "forgetting", "auc", "reference_auc", "forward_transfer"}``. Undefined
    values are None (not computed) or NaN (``FT_i`` with ``AUC_i^b == 1``).
    """
    return _compute(
        metrics,
        boundaries,
        total_steps,
        reference,
        quantity,
        window,
        task_names=task_names,
        source="metrics",
        reference_source="reference metrics",
    )


def _compute(
    metrics: pd.DataFrame,
    boundaries: list[int],
    total_steps: int,
    reference: Reference | None,
    quantity: str,
    window: int,
    *,
    task_names: Sequence[str] | None,
    source: str,
    reference_source: str,
) -> dict[str, Any]:
    if quantity not in QUANTITIES:
        raise ConfigError(f"quantity: must be one of {', '.join(QUANTITIES)}, got {quantity!r}")
    if isinstance(window, bool) or not isinstance(window, int) or window < 1:
        raise ConfigError(f"window: must be an integer >= 1, got {window!r}")
    if reference is not None and quantity != "success":
        raise ConfigError(
            "reference: forward transfer needs success rates in [0, 1] (its 1 - AUC^b "
            f"normalisation); it is not defined for quantity={quantity!r}"
        )
    boundaries = _check_boundaries(boundaries, total_steps, source)
    num_tasks = len(boundaries) if boundaries else _count_task_columns(metrics, quantity)
    if num_tasks == 0:
        raise ConfigError(f"{source}: no {quantity}_task_<i> columns{_hint(quantity)}")
    if task_names is not None and len(task_names) != num_tasks:
        raise ConfigError(
            f"{source}: {num_tasks} tasks but {len(task_names)} task names ({list(task_names)})"
        )
    steps, scores = _curves(metrics, quantity, num_tasks, total_steps, source)

    if boundaries:
        windows = _windows(steps, boundaries, total_steps, source)
        run_end = _tail_mean(scores, windows[-1], window)
        task_end = [float(_tail_mean(scores, windows[i], window)[i]) for i in range(num_tasks)]
        auc = [float(scores[windows[i], i].mean()) for i in range(num_tasks)]
    else:
        if reference is not None:
            raise ConfigError(
                f"{source}: a multi-task run has no task boundaries, so forward transfer "
                "(which compares each task's training window) is not defined"
            )
        run_end = _tail_mean(scores, np.ones(len(steps), dtype=bool), window)
        task_end, auc = [], []

    ref_auc: list[float] = []
    if reference is not None:
        ref_metrics, ref_boundaries, ref_total = reference
        ref_boundaries = _check_boundaries(ref_boundaries, ref_total, reference_source)
        if len(ref_boundaries) != num_tasks:
            raise ConfigError(
                f"{reference_source}: the reference has {len(ref_boundaries)} tasks, "
                f"the run has {num_tasks}; it must be an Independent run on the same tasks"
            )
        ref_steps, ref_scores = _curves(
            ref_metrics, quantity, num_tasks, ref_total, reference_source
        )
        ref_windows = _windows(ref_steps, ref_boundaries, ref_total, reference_source)
        ref_auc = [float(ref_scores[ref_windows[i], i].mean()) for i in range(num_tasks)]

    per_task: list[dict[str, Any]] = []
    for i in range(num_tasks):
        final = float(run_end[i])
        entry: dict[str, Any] = {
            "task": i,
            "name": None if task_names is None else str(task_names[i]),
            "final": final,
            "end_of_task": task_end[i] if boundaries else None,
            "forgetting": task_end[i] - final if boundaries else None,
            "auc": auc[i] if boundaries else None,
            "reference_auc": ref_auc[i] if ref_auc else None,
            "forward_transfer": None,
        }
        if ref_auc:
            base = ref_auc[i]
            entry["forward_transfer"] = math.nan if base >= 1.0 else (auc[i] - base) / (1.0 - base)
        per_task.append(entry)

    forward_transfer: float | None = None
    if ref_auc:
        values = [e["forward_transfer"] for e in per_task if not math.isnan(e["forward_transfer"])]
        forward_transfer = float(np.mean(values)) if values else math.nan
    return {
        "average_performance": float(np.mean(run_end)),
        "forgetting": float(np.mean([e["forgetting"] for e in per_task])) if boundaries else None,
        "forward_transfer": forward_transfer,
        "per_task": per_task,
        "quantity": quantity,
        "window": window,
        "num_tasks": num_tasks,
    }


def _hint(quantity: str) -> str:
    if quantity == "success":
        return (
            " (this benchmark reports no success; use quantity='return', "
            "`--quantity return` on the command line)"
        )
    return ""


def _count_task_columns(metrics: pd.DataFrame, quantity: str) -> int:
    pattern = re.compile(rf"{quantity}_task_(\d+)$")
    return sum(1 for c in metrics.columns if pattern.fullmatch(str(c)))


def _check_boundaries(boundaries: Sequence[int], total_steps: int, source: str) -> list[int]:
    try:
        total = int(total_steps)
        bounds = [int(b) for b in boundaries]
    except (TypeError, ValueError):
        raise ConfigError(f"{source}: task_boundaries and total_steps must be integers") from None
    if total < 1:
        raise ConfigError(f"{source}: total_steps must be >= 1, got {total}")
    if bounds and (
        bounds[0] < 0 or any(b >= c for b, c in itertools.pairwise(bounds)) or bounds[-1] >= total
    ):
        raise ConfigError(
            f"{source}: task_boundaries {bounds} must increase strictly from >= 0 "
            f"and stay below total_steps {total}"
        )
    return bounds


def _curves(
    metrics: pd.DataFrame, quantity: str, num_tasks: int, total_steps: int, source: str
) -> tuple[np.ndarray, np.ndarray]:
    """``steps [n]`` (sorted) and ``scores [n, num_tasks]`` from a metrics table."""
    if "step" not in metrics.columns:
        raise ConfigError(f"{source}: column 'step' is missing")
    if len(metrics) == 0:
        raise ConfigError(f"{source}: has no evaluations")
    columns = [f"{quantity}_task_{i}" for i in range(num_tasks)]
    missing = [c for c in columns if c not in metrics.columns]
    if missing:
        raise ConfigError(
            f"{source}: column{'s' if len(missing) > 1 else ''} {', '.join(missing)} "
            f"missing{_hint(quantity)}"
        )
    extra = _count_task_columns(metrics, quantity) - num_tasks
    if extra > 0:
        raise ConfigError(
            f"{source}: has {num_tasks + extra} {quantity}_task_<i> columns but "
            f"{num_tasks} task boundaries"
        )
    table = metrics.sort_values("step", kind="stable")
    steps = table["step"].to_numpy(dtype=np.int64)
    scores = table[columns].to_numpy(dtype=np.float64)
    if steps.max() > total_steps:
        raise ConfigError(
            f"{source}: has an evaluation at step {steps.max()}, after total_steps {total_steps}"
        )
    if quantity == "success" and ((scores < 0) | (scores > 1)).any():
        raise ConfigError(f"{source}: success rates must lie in [0, 1]")
    return steps, scores


def _windows(
    steps: np.ndarray, boundaries: list[int], total_steps: int, source: str
) -> list[np.ndarray]:
    """Boolean masks of the evaluations in each task's training window ``(b_i, b_{i+1}]``."""
    edges = [*boundaries, total_steps]
    masks = []
    for i in range(len(boundaries)):
        mask = (steps > edges[i]) & (steps <= edges[i + 1])
        if not mask.any():
            raise ConfigError(
                f"{source}: no evaluation inside task {i}'s training window "
                f"(steps {edges[i]} < step <= {edges[i + 1]}); evaluate at least once per task"
            )
        masks.append(mask)
    return masks


def _tail_mean(scores: np.ndarray, mask: np.ndarray, window: int) -> np.ndarray:
    """Per-task mean of the last ``window`` evaluations selected by ``mask`` (fewer if fewer)."""
    return scores[mask][-window:].mean(axis=0)


# --- run directories -------------------------------------------------------------------------


def _read_run(run_dir: Path, label: str) -> tuple[pd.DataFrame, dict[str, Any]]:
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunDirectoryError(f"{label}: {run_dir} is not a directory")
    summary_path = run_dir / "summary.json"
    metrics_path = run_dir / "metrics.csv"
    try:
        summary = json.loads(summary_path.read_text())
    except FileNotFoundError:
        raise RunDirectoryError(f"{label}: {summary_path} is missing") from None
    except (OSError, ValueError) as exc:
        raise RunDirectoryError(f"{label}: cannot read {summary_path} ({exc})") from None
    if not isinstance(summary, dict):
        raise RunDirectoryError(f"{label}: {summary_path} is not a JSON object")
    for key in ("task_boundaries", "total_steps", "tasks"):
        if key not in summary:
            raise RunDirectoryError(f"{label}: {summary_path} has no field '{key}'")
    status = summary.get("status", "completed")
    if status != "completed":
        raise RunDirectoryError(
            f"{label}: {summary_path} has status '{status}' (steps_done "
            f"{summary.get('steps_done', '?')} of {summary['total_steps']}); "
            "Continual World metrics need a completed run"
        )
    try:
        metrics = pd.read_csv(metrics_path)
    except FileNotFoundError:
        raise RunDirectoryError(f"{label}: {metrics_path} is missing") from None
    except (OSError, ValueError) as exc:  # pandas' EmptyDataError/ParserError are ValueErrors
        raise RunDirectoryError(f"{label}: cannot read {metrics_path} ({exc})") from None
    return metrics, summary


def _has_success(metrics: pd.DataFrame) -> bool:
    return _count_task_columns(metrics, "success") > 0


def _jsonable(value: Any) -> Any:
    """NaN and infinities become None (JSON has no NaN)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


def run_metrics(
    run_dir: Path,
    reference_dir: Path | None = None,
    quantity: str | None = None,
    window: int = DEFAULT_WINDOW,
) -> dict[str, Any]:
    """Continual World metrics of the run in ``run_dir``; also written to ``cw_metrics.json``.

    Reads ``metrics.csv`` and ``summary.json`` (``task_boundaries``, ``total_steps``, ``tasks``)
    of the run and, if given, of the Independent reference run in ``reference_dir`` (same task
    names in the same order; forward transfer is computed only then). ``quantity`` None picks
    ``"success"`` when the run has ``success_task_<i>`` columns, else ``"return"``.

    The returned dict is :func:`continual_world_metrics`'s plus ``run_dir``, ``reference_dir``,
    ``method`` and ``strategy``; in the JSON file NaN is written as null.
    """
    run_dir = Path(run_dir)
    metrics, summary = _read_run(run_dir, "run")
    metrics_file = str(run_dir / "metrics.csv")
    if quantity is None:
        quantity = "success" if _has_success(metrics) else "return"
    names = [str(t) for t in summary["tasks"]]

    reference: Reference | None = None
    reference_file = "reference metrics"
    if reference_dir is not None:
        reference_dir = Path(reference_dir)
        ref_metrics, ref_summary = _read_run(reference_dir, "reference")
        reference_file = str(reference_dir / "metrics.csv")
        ref_strategy = ref_summary.get("strategy")
        if ref_strategy is not None and ref_strategy != "independent":
            raise ConfigError(
                f"reference: {reference_dir / 'summary.json'} is a '{ref_strategy}' run; "
                "forward transfer is measured against an Independent run (strategy 'independent')"
            )
        ref_names = [str(t) for t in ref_summary["tasks"]]
        if ref_names != names:
            raise ConfigError(
                f"reference: tasks differ: the run has {names}, "
                f"{reference_dir / 'summary.json'} has {ref_names}"
            )
        if quantity == "return" and not _has_success(metrics):
            raise ConfigError(
                f"reference: forward transfer needs success rates in [0, 1], and "
                f"{metrics_file} has no success_task_<i> columns (this benchmark reports no "
                "success); drop the reference to get P and F on returns"
            )
        reference = (ref_metrics, list(ref_summary["task_boundaries"]), ref_summary["total_steps"])

    boundaries = list(summary["task_boundaries"])
    if boundaries and len(names) != len(boundaries):
        raise RunDirectoryError(
            f"run: {run_dir / 'summary.json'} lists {len(names)} tasks "
            f"but {len(boundaries)} task_boundaries"
        )
    result = _compute(
        metrics,
        boundaries,
        summary["total_steps"],
        reference,
        quantity,
        window,
        task_names=names,
        source=metrics_file,
        reference_source=reference_file,
    )
    result.update(
        run_dir=str(run_dir),
        reference_dir=None if reference_dir is None else str(reference_dir),
        method=summary.get("method"),
        strategy=summary.get("strategy"),
    )
    write_json(run_dir / RESULT_NAME, _jsonable(result))
    return result


# --- printing --------------------------------------------------------------------------------


def _fmt(value: float | None, width: int) -> str:
    if value is None:
        return "-".rjust(width)
    if isinstance(value, float) and math.isnan(value):
        return "nan".rjust(width)
    return f"{value:{width}.3f}"


def format_metrics(result: dict[str, Any]) -> str:
    """A readable table of :func:`continual_world_metrics` / :func:`run_metrics` results."""
    quantity = result.get("quantity", "success")
    window = result.get("window", DEFAULT_WINDOW)
    rows = result["per_task"]
    labels = [f"{e['task']} {e['name']}" if e.get("name") else str(e["task"]) for e in rows]
    width = max([len("task"), *(len(label) for label in labels)])
    header = (
        f"{'task':<{width}}  {'final':>7}  {'end task':>8}  {'forget':>7}  "
        f"{'AUC':>7}  {'ref AUC':>7}  {'FT':>7}"
    )
    lines = [
        f"Continual World metrics on {quantity} "
        f"(end points: mean of the last {window} evaluations)",
        header,
        "-" * len(header),
    ]
    for label, e in zip(labels, rows, strict=True):
        lines.append(
            f"{label:<{width}}  {_fmt(e['final'], 7)}  {_fmt(e['end_of_task'], 8)}  "
            f"{_fmt(e['forgetting'], 7)}  {_fmt(e['auc'], 7)}  "
            f"{_fmt(e['reference_auc'], 7)}  {_fmt(e['forward_transfer'], 7)}"
        )
    lines.append("")
    lines.append(f"average performance P : {_fmt(result['average_performance'], 7).strip()}")
    forgetting = result["forgetting"]
    lines.append(
        "forgetting F          : "
        + ("- (multi-task run)" if forgetting is None else _fmt(forgetting, 7).strip())
    )
    ft = result["forward_transfer"]
    if ft is None:
        ft_text = "- (needs an Independent reference run)"
    elif math.isnan(ft):
        ft_text = "nan (the reference solves every task: AUC^b = 1)"
    else:
        ft_text = _fmt(ft, 7).strip()
    lines.append(f"forward transfer FT   : {ft_text}")
    return "\n".join(lines)
