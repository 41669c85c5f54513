"""Figures (PNG) of runs: learning curves with task boundaries, method comparisons."""

from __future__ import annotations

import io
import math
from pathlib import Path

import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")  # files only; never needs a display
import matplotlib.pyplot as plt
import pandas as pd

from tacrl.io import atomic_write_bytes


def _save(fig: plt.Figure, path: Path) -> None:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buffer.getvalue())


def _mark_boundaries(ax: plt.Axes, boundaries: list[int]) -> None:
    for i, b in enumerate(boundaries[1:], start=1):
        ax.axvline(
            b, color="grey", linestyle=":", linewidth=1, label="task switch" if i == 1 else None
        )


def plot_run(metrics: pd.DataFrame, boundaries: list[int], path: Path, title: str) -> None:
    """Global and current return (and success, if any) over training steps."""
    has_success = "global_success" in metrics
    fig, axes = plt.subplots(1, 2 if has_success else 1, figsize=(11 if has_success else 6, 4))
    axes = list(axes) if has_success else [axes]
    for ax, kind in zip(axes, ["return", "success"], strict=False):
        ax.plot(metrics["step"], metrics[f"global_{kind}"], label=f"global {kind}", linewidth=2)
        ax.plot(metrics["step"], metrics[f"current_{kind}"], label=f"current {kind}", alpha=0.8)
        linear = None
        if kind == "return":
            values = [*metrics["global_return"], *metrics["current_return"]]
            linear = _symlog_if_spread(ax, values, None)
        _mark_boundaries(ax, boundaries)
        ax.set_xlabel("environment steps")
        ax.set_ylabel(kind if linear is None else f"{kind} (log scale beyond ±{linear:,.0f})")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    axes[0].set_title(title)
    _save(fig, path)


def plot_comparison(
    curves: pd.DataFrame,
    boundaries: list[int],
    path: Path,
    title: str,
    random_returns: list[float] | None = None,
) -> None:
    """Mean ± 1 standard error over seeds of global and current return, one line per method.

    ``curves`` has columns ``method, seed, step, global_return, current_return``.
    ``random_returns`` (one per task) draws the uniformly random policy under the same
    evaluation: its global return as a line, and on the current-return panel the return of the
    task live at each step. Returns of methods that drift can be orders of magnitude below the
    rest; then the y-axis is symmetric-log, linear over the range of the good returns and the
    reference (so those stay readable) and logarithmic beyond.
    """
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharex=True)
    total = int(curves["step"].max())
    for ax, column in zip(axes, ["global_return", "current_return"], strict=True):
        means = []
        for method, group in curves.groupby("method", sort=False):
            stats = group.groupby("step")[column].agg(["mean", "sem", "count"]).reset_index()
            sem = stats["sem"].fillna(0.0)
            ax.plot(stats["step"], stats["mean"], label=str(method), linewidth=2)
            ax.fill_between(stats["step"], stats["mean"] - sem, stats["mean"] + sem, alpha=0.2)
            means.extend([*(stats["mean"] - sem), *(stats["mean"] + sem)])
        if random_returns is not None:
            if column == "global_return":
                level = sum(random_returns) / len(random_returns)
                ax.axhline(level, color="black", linestyle="--", linewidth=1.2)
                ax.plot([], [], color="black", linestyle="--", label="uniformly random policy")
                means.append(level)
            else:
                # Current task: the random return of the task live at each step.
                xs = [*boundaries, total]
                ys = [*random_returns, random_returns[-1]]
                ax.step(xs, ys, where="post", color="black", linestyle="--", linewidth=1.2)
                means.extend(random_returns)
        linear = _symlog_if_spread(ax, means, random_returns)
        _mark_boundaries(ax, boundaries)
        ax.set_xlabel("environment steps")
        scale = "" if linear is None else f" (log scale beyond ±{linear:,.0f})"
        ax.set_ylabel(column.replace("_", " ") + scale)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    fig.suptitle(title)
    _save(fig, path)


def _symlog_if_spread(
    ax: plt.Axes, values: list[float], reference: list[float] | None
) -> float | None:
    """Symmetric-log y-axis when the lowest values lie far below the range of the others.

    The linear part spans ``±L``, ``L`` the power of ten at or above the largest magnitude of
    the upper half of the values and the reference, and takes as much height as two decades.
    Returns ``L``, or None when the axis stays linear.
    """
    finite = sorted(v for v in values if math.isfinite(v))
    if not finite:
        return None
    top = max(abs(v) for v in finite[len(finite) // 2 :])  # the upper half: the good returns
    if reference:
        top = max(top, *(abs(r) for r in reference))
    linear = 10.0 ** math.ceil(math.log10(max(top, 1e-6)))
    if finite[0] >= -3 * linear:
        return None
    ax.set_yscale("symlog", linthresh=linear, linscale=2.0)
    ticks = [0.0, linear / 2, -linear / 2]
    decade = linear
    while decade <= max(abs(finite[0]), abs(finite[-1])) * 10:
        ticks += [decade, -decade]
        decade *= 10
    lo, hi = ax.get_ylim()
    ax.set_yticks(sorted(t for t in ticks if lo <= t <= hi))
    ax.yaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:,.0f}"))
    return linear
