"""Figures (PNG) of runs: learning curves with task boundaries, method comparisons."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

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
        _mark_boundaries(ax, boundaries)
        ax.set_xlabel("environment steps")
        ax.set_ylabel(kind)
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    axes[0].set_title(title)
    _save(fig, path)


def plot_comparison(curves: pd.DataFrame, boundaries: list[int], path: Path, title: str) -> None:
    """Mean ± 1 standard error over seeds of global and current return, one line per method.

    ``curves`` has columns ``method, seed, step, global_return, current_return``.
    """
    fig, axes = plt.subplots(1, 2, figsize=(12, 4), sharex=True)
    for ax, column in zip(axes, ["global_return", "current_return"], strict=True):
        for method, group in curves.groupby("method", sort=False):
            stats = group.groupby("step")[column].agg(["mean", "sem", "count"]).reset_index()
            sem = stats["sem"].fillna(0.0)
            ax.plot(stats["step"], stats["mean"], label=str(method), linewidth=2)
            ax.fill_between(stats["step"], stats["mean"] - sem, stats["mean"] + sem, alpha=0.2)
        _mark_boundaries(ax, boundaries)
        ax.set_xlabel("environment steps")
        ax.set_ylabel(column.replace("_", " "))
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    fig.suptitle(title)
    _save(fig, path)
