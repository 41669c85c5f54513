"""The report's figures (PNG, matplotlib Agg). Each function draws one figure from tables that
:mod:`tacrl.analysis.report` computed, so what is drawn is exactly what the CSV files hold."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib
import matplotlib.patches

matplotlib.use("Agg")  # files only; never needs a display
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from tacrl.plotting import _mark_boundaries, _save, _symlog_if_spread

BAND_SE = 2.0  # curves: mean ± 2 standard errors over runs


def _colors(methods: Sequence[str]) -> dict[str, tuple[float, ...]]:
    cmap = plt.get_cmap("tab10" if len(methods) <= 10 else "tab20")
    return {m: cmap(i % cmap.N) for i, m in enumerate(methods)}


def plot_curves_by_method(
    curves: pd.DataFrame,
    columns: Sequence[str],
    titles: Sequence[str],
    boundaries: list[int],
    path: Path,
    suptitle: str,
    ylabel: str,
) -> None:
    """One panel per column: per method the mean over runs against ``step``, with a band of
    ± 2 standard errors (runs with the same step), and the task switches as dotted lines."""
    methods = list(dict.fromkeys(curves["method"]))
    colors = _colors(methods)
    ncols = min(4, len(columns))
    nrows = -(-len(columns) // ncols)
    fig, axes = plt.subplots(
        nrows, ncols, figsize=(4.2 * ncols, 3.3 * nrows), sharex=True, squeeze=False
    )
    for ax, column, title in zip(axes.flat, columns, titles, strict=False):
        values: list[float] = []
        for method, group in curves.groupby("method", sort=False):
            stats = group.groupby("step")[column].agg(["mean", "sem"]).reset_index()
            half = BAND_SE * stats["sem"].fillna(0.0)
            color = colors[str(method)]
            ax.plot(stats["step"], stats["mean"], color=color, linewidth=1.8, label=str(method))
            ax.fill_between(
                stats["step"], stats["mean"] - half, stats["mean"] + half, color=color, alpha=0.2
            )
            values.extend([*(stats["mean"] - half), *(stats["mean"] + half)])
        linear = _symlog_if_spread(ax, values, None)
        _mark_boundaries(ax, boundaries)
        ax.set_title(title, fontsize=10)
        ax.set_ylabel(ylabel if linear is None else f"{ylabel} (log beyond ±{linear:,.0f})")
        ax.grid(alpha=0.3)
    for ax in axes.flat[len(columns) :]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("environment steps")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(
        handles,
        labels,
        loc="upper center",
        ncol=min(6, len(labels)),
        fontsize=9,
        bbox_to_anchor=(0.5, 1.0),
    )
    fig.suptitle(suptitle, y=1.04)
    fig.tight_layout()
    _save(fig, path)


def plot_intervals(
    table: pd.DataFrame, statistics: Sequence[tuple[str, str]], path: Path, xlabel: str
) -> None:
    """rliable-style interval estimates: per statistic a panel, per method a bar spanning the
    confidence interval and a tick at the point estimate. ``table`` has columns ``method,
    statistic, estimate, low, high``; ``statistics`` is ``[(name, panel title)]``."""
    methods = list(dict.fromkeys(table["method"]))
    colors = _colors(methods)
    fig, axes = plt.subplots(
        1,
        len(statistics),
        figsize=(4.5 * len(statistics), 0.5 * len(methods) + 1.6),
        squeeze=False,
    )
    for ax, (name, title) in zip(axes[0], statistics, strict=True):
        rows = table[table["statistic"] == name].set_index("method")
        for y, method in enumerate(methods):
            r = rows.loc[method]
            ax.barh(
                y, r["high"] - r["low"], left=r["low"], height=0.6, color=colors[method], alpha=0.45
            )
            ax.plot([r["estimate"]] * 2, [y - 0.3, y + 0.3], color="black", linewidth=2)
        ax.set_yticks(range(len(methods)), methods if ax is axes[0][0] else [""] * len(methods))
        ax.invert_yaxis()
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(xlabel)
        ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    _save(fig, path)


def plot_probability_of_improvement(table: pd.DataFrame, path: Path) -> None:
    """P(X > Y) with its interval, one row per pair; 0.5 (no difference) marked."""
    fig, ax = plt.subplots(figsize=(6.5, 0.45 * len(table) + 1.4))
    labels = [f"P({x} > {y})" for x, y in zip(table["x"], table["y"], strict=True)]
    for i, (_, r) in enumerate(table.iterrows()):
        ax.barh(i, r["high"] - r["low"], left=r["low"], height=0.6, color="tab:blue", alpha=0.4)
        ax.plot([r["estimate"]] * 2, [i - 0.3, i + 0.3], color="black", linewidth=2)
    ax.axvline(0.5, color="grey", linestyle="--", linewidth=1)
    ax.set_yticks(range(len(labels)), labels)
    ax.invert_yaxis()
    ax.set_xlim(0, 1)
    ax.set_xlabel("probability of improvement")
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    _save(fig, path)


def plot_performance_profiles(profiles: pd.DataFrame, path: Path, xlabel: str) -> None:
    """Fraction of runs above each threshold, per method, with its interval band."""
    methods = list(dict.fromkeys(profiles["method"]))
    colors = _colors(methods)
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for method, group in profiles.groupby("method", sort=False):
        color = colors[str(method)]
        ax.plot(group["tau"], group["fraction"], color=color, linewidth=1.8, label=str(method))
        ax.fill_between(group["tau"], group["low"], group["high"], color=color, alpha=0.2)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("fraction of runs with score > τ")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def plot_against_variable(table: pd.DataFrame, variable: str, path: Path, ylabel: str) -> None:
    """Per statistic (IQM, top-10% mean) a panel: per method the estimate against the values of
    ``variable`` with its interval as error bars. ``table``: ``method, value, statistic,
    estimate, low, high``."""
    methods = list(dict.fromkeys(table["method"]))
    colors = _colors(methods)
    names = [("iqm", "IQM"), ("top10_mean", "mean of the top 10%")]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharex=True)
    values = sorted(table["value"].unique())
    positions = {v: i for i, v in enumerate(values)}
    offsets = np.linspace(-0.15, 0.15, len(methods)) if len(methods) > 1 else [0.0]
    for ax, (name, title) in zip(axes, names, strict=True):
        for offset, method in zip(offsets, methods, strict=True):
            rows = table[(table["method"] == method) & (table["statistic"] == name)]
            rows = rows.sort_values("value")
            xs = [positions[v] + offset for v in rows["value"]]
            err = [rows["estimate"] - rows["low"], rows["high"] - rows["estimate"]]
            ax.errorbar(
                xs,
                rows["estimate"],
                yerr=err,
                color=colors[method],
                marker="o",
                capsize=3,
                linewidth=1.5,
                label=method,
            )
        ax.set_xticks(range(len(values)), [f"{v:,g}" for v in values])
        ax.set_xlabel(variable.replace("_", " "))
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def plot_cl_vs_mtl(table: pd.DataFrame, path: Path, ylabel: str) -> None:
    """Per model, the IQM (with interval) of each continual method and of its multi-task
    analog side by side. ``table``: ``model, method, setting_kind (CL/MTL), estimate, low,
    high``."""
    styles = {"CL": {"color": "tab:blue"}, "MTL": {"color": "tab:orange", "hatch": "//"}}
    fig, ax = plt.subplots(figsize=(max(5.0, 1.1 * len(table) + 2), 4))
    x, ticks, tick_labels = 0.0, [], []
    for model, rows in table.groupby("model", sort=False):
        for _, r in rows.iterrows():
            ax.bar(x, r["estimate"], width=0.8, alpha=0.75, **styles[r["setting_kind"]])
            err = [[r["estimate"] - r["low"]], [r["high"] - r["estimate"]]]
            ax.errorbar(x, r["estimate"], yerr=err, color="black", capsize=3)
            ticks.append(x)
            tick_labels.append(f"{r['method']}\n[{model}]")
            x += 1.0
        x += 0.6
    ax.set_xticks(ticks, tick_labels, fontsize=8)
    ax.set_xlabel("method [model: encoder / head]")
    ax.set_ylabel(ylabel)
    ax.axhline(0.0, color="grey", linewidth=0.8)
    handles = [
        matplotlib.patches.Patch(alpha=0.75, label=label, **styles[kind])
        for kind, label in (("CL", "continual (CL)"), ("MTL", "multi-task (MTL)"))
    ]
    ax.legend(handles=handles, fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    _save(fig, path)


def plot_correlation_matrix(rho: pd.DataFrame, p_value: pd.DataFrame, path: Path) -> None:
    """Heat map of Spearman's rho; each cell shows rho, starred where p < 0.05."""
    n = len(rho)
    fig, ax = plt.subplots(figsize=(0.75 * n + 3, 0.65 * n + 2))
    image = ax.imshow(rho.to_numpy(np.float64), cmap="coolwarm", vmin=-1, vmax=1)
    for i in range(n):
        for j in range(n):
            r, p = rho.iat[i, j], p_value.iat[i, j]
            text = "" if np.isnan(r) else f"{r:.2f}" + ("*" if p < 0.05 else "")
            ax.text(j, i, text, ha="center", va="center", fontsize=8)
    ax.set_xticks(range(n), rho.columns, rotation=45, ha="right")
    ax.set_yticks(range(n), rho.index)
    fig.colorbar(image, ax=ax, label="Spearman ρ")
    fig.tight_layout()
    _save(fig, path)


def plot_conflict_stability(
    runs: pd.DataFrame, gradient_columns: Sequence[str], score: str, path: Path, ylabel: str
) -> None:
    """Per gradient column a panel: score against gradient std, marker area growing with
    ``log`` of the Q-value instability (``q_mean_std_over_training``); transparent markers are
    runs, opaque ones the method means."""
    methods = list(dict.fromkeys(runs["method"]))
    colors = _colors(methods)
    fig, axes = plt.subplots(
        1, len(gradient_columns), figsize=(5.5 * len(gradient_columns), 4.2), squeeze=False
    )
    instability = runs["q_mean_std_over_training"].astype(np.float64)
    log_q = np.log10(instability.clip(lower=1e-12))
    span = max(float(log_q.max() - log_q.min()), 1e-9)
    sizes = 20 + 180 * (log_q - log_q.min()) / span
    for ax, column in zip(axes[0], gradient_columns, strict=True):
        for method in methods:
            mine = runs["method"] == method
            ax.scatter(
                runs.loc[mine, column],
                runs.loc[mine, score],
                s=sizes[mine],
                color=colors[method],
                alpha=0.35,
            )
            ax.scatter(
                runs.loc[mine, column].mean(),
                runs.loc[mine, score].mean(),
                s=sizes[mine].mean(),
                color=colors[method],
                edgecolor="black",
                label=method,
            )
        ax.set_xlabel(column.removeprefix("train_tail.").replace("_", " ") + " (last 10%)")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)
