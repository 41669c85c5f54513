"""Continual World metrics on hand-made curves with known answers."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from tacrl.errors import ConfigError, RunDirectoryError
from tacrl.metrics import (
    RESULT_NAME,
    continual_world_metrics,
    format_metrics,
    run_metrics,
)

Curve = Callable[[int, int], float]  # (task, step) -> score


def make_metrics(
    steps: list[int],
    curve: Curve,
    num_tasks: int,
    boundaries: list[int] | None = None,
    success: bool = True,
) -> pd.DataFrame:
    """A metrics.csv table as the runner writes it, from ``curve(task, step)``."""
    rows: list[dict[str, Any]] = []
    for step in steps:
        current = 0
        if boundaries:
            current = max([i for i, b in enumerate(boundaries) if b <= step - 1], default=0)
        scores = [curve(i, step) for i in range(num_tasks)]
        row: dict[str, Any] = {
            "step": step,
            "current_task": current,
            "global_return": float(np.mean(scores)) * 100,
            "current_return": scores[current] * 100,
        }
        if success:
            row["global_success"] = float(np.mean(scores))
            row["current_success"] = scores[current]
        for i in range(num_tasks):
            row[f"return_task_{i}"] = scores[i] * 100
        if success:
            for i in range(num_tasks):
                row[f"success_task_{i}"] = scores[i]
        rows.append(row)
    return pd.DataFrame(rows)


# 3 tasks x 100 steps, evaluated every 10 steps: 10 evaluations per task window.
B3 = [0, 100, 200]
TOTAL3 = 300
STEPS3 = list(range(10, 301, 10))


def task_of(step: int, boundaries: list[int] = B3) -> int:
    """Task trained on just before the evaluation at ``step``."""
    return max(i for i, b in enumerate(boundaries) if b < step)


def test_perfect_learning_then_complete_forgetting() -> None:
    # p_i = 1 only while task i is trained (b_i < step <= b_{i+1}), 0 before and after
    metrics = make_metrics(STEPS3, lambda i, s: float(task_of(s) == i), 3, B3)
    result = continual_world_metrics(metrics, B3, TOTAL3)
    assert result["average_performance"] == pytest.approx(1 / 3)  # only the last task
    assert [e["end_of_task"] for e in result["per_task"]] == [1.0, 1.0, 1.0]
    assert [e["final"] for e in result["per_task"]] == [0.0, 0.0, 1.0]
    assert [e["forgetting"] for e in result["per_task"]] == [1.0, 1.0, 0.0]
    # F averages over all T tasks, the last one (F = 0 by construction) included
    assert result["forgetting"] == pytest.approx(2 / 3)
    assert [e["auc"] for e in result["per_task"]] == [1.0, 1.0, 1.0]
    assert result["forward_transfer"] is None
    assert all(e["forward_transfer"] is None for e in result["per_task"])


def test_no_forgetting() -> None:
    # learned during its window and kept afterwards
    metrics = make_metrics(STEPS3, lambda i, s: float(s > B3[i]), 3, B3)
    result = continual_world_metrics(metrics, B3, TOTAL3)
    assert result["average_performance"] == 1.0
    assert result["forgetting"] == 0.0
    assert all(e["forgetting"] == 0.0 for e in result["per_task"])


def test_end_points_average_the_last_five_evaluations() -> None:
    # task 0 inside its window ends ..., 1, 1, 1, 1, 0 (steps 60..100): end of task 0.8 (last 1: 0)
    # and at the end of the run ..., 0.5, 0.5, 0.5, 0.5, 1 (steps 260..300): final 0.6 (last 1: 1)
    def curve(i: int, s: int) -> float:
        if i != 0:
            return 0.0
        if s <= 100:
            return 0.0 if s == 100 else (1.0 if s >= 60 else 0.2)
        if s >= 260:
            return 1.0 if s == 300 else 0.5
        return 0.3

    metrics = make_metrics(STEPS3, curve, 3, B3)
    five = continual_world_metrics(metrics, B3, TOTAL3)["per_task"][0]
    assert five["end_of_task"] == pytest.approx(0.8)
    assert five["final"] == pytest.approx(0.6)
    assert five["forgetting"] == pytest.approx(0.2)
    one = continual_world_metrics(metrics, B3, TOTAL3, window=1)["per_task"][0]
    assert one["end_of_task"] == 0.0 and one["final"] == 1.0
    assert one["forgetting"] == -1.0
    # AUC is the mean over all 10 evaluations of the window, independent of the end-point window
    expected_auc = (5 * 0.2 + 4 * 1.0 + 0.0) / 10
    assert five["auc"] == pytest.approx(expected_auc) and one["auc"] == pytest.approx(expected_auc)


def test_unsorted_rows_are_sorted_by_step() -> None:
    metrics = make_metrics(STEPS3, lambda i, s: s / 300, 3, B3)
    shuffled = metrics.sample(frac=1.0, random_state=0)
    assert continual_world_metrics(shuffled, B3, TOTAL3) == continual_world_metrics(
        metrics, B3, TOTAL3
    )


def test_fewer_evaluations_than_the_window_use_what_exists() -> None:
    # 3 tasks x 10 steps, evaluated every 5 steps: 2 evaluations per task window
    boundaries, total = [0, 10, 20], 30
    steps = [5, 10, 15, 20, 25, 30]
    values = {
        0: {5: 0.2, 10: 0.6, 15: 0.9, 20: 0.9, 25: 0.1, 30: 0.3},
        1: {5: 0.0, 10: 0.7, 15: 0.4, 20: 0.8, 25: 0.5, 30: 0.5},
        2: {5: 0.0, 10: 0.0, 15: 0.0, 20: 0.9, 25: 0.5, 30: 0.7},
    }
    metrics = make_metrics(steps, lambda i, s: values[i][s], 3, boundaries)
    result = continual_world_metrics(metrics, boundaries, total)
    tasks = result["per_task"]
    # end of task i: the 2 evaluations of its own window, never those of the previous task
    assert tasks[0]["end_of_task"] == pytest.approx((0.2 + 0.6) / 2)
    assert tasks[1]["end_of_task"] == pytest.approx((0.4 + 0.8) / 2)  # not 0.7 (task 0's window)
    assert tasks[2]["end_of_task"] == pytest.approx((0.5 + 0.7) / 2)
    # end of run: the last task's 2 evaluations
    assert [e["final"] for e in tasks] == pytest.approx([0.2, 0.5, 0.6])
    assert tasks[2]["forgetting"] == 0.0  # exactly, even with fewer than 5 evaluations
    assert result["average_performance"] == pytest.approx((0.2 + 0.5 + 0.6) / 3)
    assert result["forgetting"] == pytest.approx(((0.4 - 0.2) + (0.6 - 0.5) + 0.0) / 3)


def test_evaluation_at_a_boundary_belongs_to_the_previous_task() -> None:
    # p_1 = 1 only at step 100: that evaluation is the end of task 0, before task 1 is trained
    metrics = make_metrics(STEPS3, lambda i, s: float(i == 1 and s == 100), 3, B3)
    task1 = continual_world_metrics(metrics, B3, TOTAL3)["per_task"][1]
    assert task1["auc"] == 0.0 and task1["end_of_task"] == 0.0
    # with an evaluation at step 0 too (not in any window)
    zero = make_metrics([0, *STEPS3], lambda i, s: float(s == 0), 3, B3)
    result = continual_world_metrics(zero, B3, TOTAL3)
    assert result["per_task"][0]["auc"] == 0.0


# --- forward transfer ---------------------------------------------------------------------


def _window_curve(auc: list[float], boundaries: list[int]) -> Curve:
    """``auc[i]`` inside task i's training window, 0 elsewhere."""

    def curve(i: int, s: int) -> float:
        if task_of(s, boundaries) != i:
            return 0.0
        return auc[i]

    return curve


def test_forward_transfer_positive_negative_zero() -> None:
    run = make_metrics(STEPS3, _window_curve([0.75, 0.5, 0.25], B3), 3, B3)
    # the reference uses another budget and evaluation frequency: its own boundaries count
    ref_b, ref_total = [0, 200, 400], 600
    ref_steps = list(range(50, 601, 50))
    ref = make_metrics(ref_steps, _window_curve([0.5, 0.5, 0.5], ref_b), 3, ref_b)
    result = continual_world_metrics(run, B3, TOTAL3, reference=(ref, ref_b, ref_total))
    tasks = result["per_task"]
    assert [e["reference_auc"] for e in tasks] == [0.5, 0.5, 0.5]
    assert [e["forward_transfer"] for e in tasks] == pytest.approx([0.5, 0.0, -0.5])
    assert result["forward_transfer"] == pytest.approx(0.0)


def test_forward_transfer_on_a_learning_curve() -> None:
    # run learns linearly over each window, the reference stays at 0.2: AUC = mean of k/10
    def run_curve(i: int, s: int) -> float:
        return (s - B3[i]) / 100 if task_of(s) == i else 0.0

    run = make_metrics(STEPS3, run_curve, 3, B3)
    ref = make_metrics(STEPS3, lambda i, s: 0.2, 3, B3)
    result = continual_world_metrics(run, B3, TOTAL3, reference=(ref, B3, TOTAL3))
    auc = np.mean([k / 10 for k in range(1, 11)])  # 0.55: right Riemann sum, no start point
    assert result["per_task"][0]["auc"] == pytest.approx(auc)
    assert result["forward_transfer"] == pytest.approx((auc - 0.2) / 0.8)


def test_forward_transfer_is_nan_when_the_reference_auc_is_one() -> None:
    run = make_metrics(STEPS3, _window_curve([0.75, 0.5, 1.0], B3), 3, B3)
    ref = make_metrics(STEPS3, _window_curve([0.5, 1.0, 1.0], B3), 3, B3)
    result = continual_world_metrics(run, B3, TOTAL3, reference=(ref, B3, TOTAL3))
    tasks = result["per_task"]
    assert tasks[0]["forward_transfer"] == pytest.approx(0.5)
    assert math.isnan(tasks[1]["forward_transfer"]) and math.isnan(tasks[2]["forward_transfer"])
    assert result["forward_transfer"] == pytest.approx(0.5)  # nanmean
    all_one = make_metrics(STEPS3, lambda i, s: 1.0, 3, B3)
    with np.errstate(all="raise"):
        full = continual_world_metrics(run, B3, TOTAL3, reference=(all_one, B3, TOTAL3))
    assert math.isnan(full["forward_transfer"])
    assert "nan" in format_metrics(full)


def test_reference_with_another_task_count_is_refused() -> None:
    run = make_metrics(STEPS3, lambda i, s: 0.5, 3, B3)
    ref = make_metrics([50, 100], lambda i, s: 0.5, 2, [0, 50])
    with pytest.raises(ConfigError, match="reference has 2 tasks, the run has 3"):
        continual_world_metrics(run, B3, TOTAL3, reference=(ref, [0, 50], 100))


# --- quantities and errors ------------------------------------------------------------------


def test_missing_success_columns_say_to_use_returns() -> None:
    metrics = make_metrics(STEPS3, lambda i, s: float(s > B3[i]), 3, B3, success=False)
    with pytest.raises(ConfigError, match=r"success_task_0.*quantity='return'"):
        continual_world_metrics(metrics, B3, TOTAL3)
    result = continual_world_metrics(metrics, B3, TOTAL3, quantity="return")
    assert result["quantity"] == "return"
    assert result["average_performance"] == 100.0 and result["forgetting"] == 0.0
    assert result["forward_transfer"] is None


def test_forward_transfer_on_returns_is_refused() -> None:
    metrics = make_metrics(STEPS3, lambda i, s: 0.5, 3, B3)
    with pytest.raises(ConfigError, match=r"\[0, 1\]"):
        continual_world_metrics(
            metrics, B3, TOTAL3, reference=(metrics, B3, TOTAL3), quantity="return"
        )


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda m: m.drop(columns=["success_task_2"]), "success_task_2 missing"),
        (lambda m: m.drop(columns=["step"]), "'step' is missing"),
        (lambda m: m.iloc[0:0], "no evaluations"),
        (lambda m: m[m["step"] <= 100], r"no evaluation inside task 1's training window"),
        (lambda m: m.assign(success_task_0=2.0), r"\[0, 1\]"),
        (lambda m: m.assign(step=m["step"] + 10), "after total_steps"),
    ],
)
def test_bad_metrics_tables(change: Callable[[pd.DataFrame], pd.DataFrame], message: str) -> None:
    metrics = change(make_metrics(STEPS3, lambda i, s: 0.5, 3, B3))
    with pytest.raises(ConfigError, match=message):
        continual_world_metrics(metrics, B3, TOTAL3)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"quantity": "reward"}, "quantity"),
        ({"window": 0}, "window"),
        ({"boundaries": [0, 200, 100]}, "task_boundaries"),
        ({"boundaries": [0, 100, 300]}, "task_boundaries"),
        ({"boundaries": [0, 150]}, "3 success_task_<i> columns but 2 task boundaries"),
    ],
)
def test_bad_arguments(kwargs: dict[str, Any], message: str) -> None:
    metrics = make_metrics(STEPS3, lambda i, s: 0.5, 3, B3)
    args: dict[str, Any] = {"boundaries": B3, "total_steps": TOTAL3, **kwargs}
    with pytest.raises(ConfigError, match=message):
        continual_world_metrics(metrics, **args)


def test_multi_task_run_has_only_average_performance() -> None:
    metrics = make_metrics(STEPS3, lambda i, s: 1.0 if s > 250 else 0.0, 3)
    result = continual_world_metrics(metrics, [], TOTAL3)
    assert result["average_performance"] == 1.0  # last 5 evaluations: steps 260..300
    assert result["forgetting"] is None and result["forward_transfer"] is None
    assert continual_world_metrics(metrics, [], TOTAL3, window=6)["average_performance"] == (
        pytest.approx(5 / 6)
    )
    assert "multi-task" in format_metrics(result)


# --- run directories ------------------------------------------------------------------------


TASKS = ["reach-v2", "push-v2", "pick-place-v2"]


def write_run(
    path: Path,
    metrics: pd.DataFrame,
    boundaries: list[int] = B3,
    total: int = TOTAL3,
    tasks: list[str] = TASKS,
    **summary: Any,
) -> Path:
    path.mkdir(parents=True)
    metrics.to_csv(path / "metrics.csv", index=False)
    content = {
        "status": "completed",
        "method": "finetuning",
        "strategy": "finetuning",
        "tasks": tasks,
        "task_boundaries": boundaries,
        "total_steps": total,
        **summary,
    }
    (path / "summary.json").write_text(json.dumps(content))
    return path


def test_run_metrics_reads_a_run_directory_and_writes_cw_metrics(tmp_path: Path) -> None:
    run = write_run(
        tmp_path / "run", make_metrics(STEPS3, lambda i, s: float(task_of(s) == i), 3, B3)
    )
    ref = write_run(
        tmp_path / "ref",
        make_metrics(STEPS3, _window_curve([0.5, 1.0, 0.0], B3), 3, B3),
        method="independent",
        strategy="independent",
    )
    result = run_metrics(run, ref)
    assert result["quantity"] == "success"
    assert result["forgetting"] == pytest.approx(2 / 3)
    assert [e["name"] for e in result["per_task"]] == TASKS
    assert result["per_task"][0]["forward_transfer"] == pytest.approx(1.0)
    assert math.isnan(result["per_task"][1]["forward_transfer"])
    assert result["forward_transfer"] == pytest.approx(1.0)
    text = (run / RESULT_NAME).read_text()
    assert "NaN" not in text  # JSON has no NaN: written as null
    saved = json.loads(text)
    assert saved["per_task"][1]["forward_transfer"] is None
    assert saved["average_performance"] == pytest.approx(1 / 3)
    assert saved["reference_dir"] == str(ref)
    assert list(tmp_path.joinpath("run").glob(".*.tmp")) == []  # atomic write left no temp file
    table = format_metrics(result)
    assert "pick-place-v2" in table and "0.667" in table


def test_run_metrics_picks_returns_without_success(tmp_path: Path) -> None:
    metrics = make_metrics(STEPS3, lambda i, s: float(s > B3[i]), 3, B3, success=False)
    run = write_run(tmp_path / "run", metrics)
    result = run_metrics(run)
    assert result["quantity"] == "return" and result["average_performance"] == 100.0
    with pytest.raises(ConfigError, match="quantity='return'"):
        run_metrics(run, quantity="success")
    ref = write_run(tmp_path / "ref", metrics, strategy="independent")
    with pytest.raises(ConfigError, match="no success_task_<i> columns"):
        run_metrics(run, ref)


def test_run_metrics_refuses_a_mismatched_reference(tmp_path: Path) -> None:
    metrics = make_metrics(STEPS3, lambda i, s: 0.5, 3, B3)
    run = write_run(tmp_path / "run", metrics)
    other = write_run(
        tmp_path / "other",
        metrics,
        tasks=["reach-v2", "door-v2", "pick-place-v2"],
        strategy="independent",
    )
    with pytest.raises(ConfigError, match="tasks differ"):
        run_metrics(run, other)
    not_independent = write_run(tmp_path / "ft", metrics)
    with pytest.raises(ConfigError, match="Independent"):
        run_metrics(run, not_independent)


def test_run_metrics_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(RunDirectoryError, match="not a directory"):
        run_metrics(tmp_path / "nowhere")
    metrics = make_metrics(STEPS3, lambda i, s: 0.5, 3, B3)
    run = write_run(tmp_path / "run", metrics)
    (run / "metrics.csv").unlink()
    with pytest.raises(RunDirectoryError, match=r"metrics\.csv is missing"):
        run_metrics(run)
    (run / "metrics.csv").write_text("")
    with pytest.raises(RunDirectoryError, match=r"cannot read .*metrics\.csv"):
        run_metrics(run)
    (run / "summary.json").write_text(json.dumps({"tasks": TASKS, "total_steps": TOTAL3}))
    with pytest.raises(RunDirectoryError, match=r"summary\.json has no field 'task_boundaries'"):
        run_metrics(run)
    (run / "summary.json").write_text("{not json")
    with pytest.raises(RunDirectoryError, match=r"cannot read .*summary\.json"):
        run_metrics(run)
    unfinished = write_run(tmp_path / "unfinished", metrics, status="running", steps_done=150)
    with pytest.raises(RunDirectoryError, match=r"status 'running'.*150 of 300"):
        run_metrics(unfinished)
    missing_col = write_run(tmp_path / "cols", metrics.drop(columns=["success_task_1"]))
    with pytest.raises(ConfigError, match=r"cols/metrics\.csv: column success_task_1"):
        run_metrics(missing_col, quantity="success")


def test_run_metrics_on_a_real_run(tmp_path: Path) -> None:
    from tacrl.config import RunConfig
    from tacrl.runner import Runner

    cfg = RunConfig(method="finetuning", total_steps=120, seed=0, torch_threads=1)
    cfg.benchmark.num_tasks = 3
    cfg.model.hidden_sizes = [16, 16]
    cfg.sac.batch_size, cfg.sac.warmup_steps, cfg.sac.burnin_steps = 16, 10, 10
    cfg.eval.every, cfg.eval.episodes = 20, 1
    Runner(cfg, tmp_path / "run", progress=False).run()
    result = run_metrics(tmp_path / "run")
    assert result["quantity"] == "return"  # the quadratic benchmark reports no success
    assert len(result["per_task"]) == 3
    assert result["per_task"][2]["forgetting"] == 0.0
    metrics = pd.read_csv(tmp_path / "run" / "metrics.csv")
    last = metrics.tail(2)  # the last task's window holds 2 evaluations (steps 100, 120)
    finals = [e["final"] for e in result["per_task"]]
    assert finals == pytest.approx([last[f"return_task_{i}"].mean() for i in range(3)])
    assert (tmp_path / "run" / RESULT_NAME).is_file()
