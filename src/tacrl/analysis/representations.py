"""What the RNN's context encodes (the paper's Figure 1, bottom): PCA of the actor's contexts.

For every actor snapshot a run kept (``--snapshot-every``, :data:`tacrl.runner.SNAPSHOT_DIR`),
one deterministic episode per task is played on a fresh env (seeded, the same start states for
every snapshot) and the actor's context ``z_t = encoder(window_t)`` is recorded at each step;
the windows are built as when acting (:class:`~tacrl.models.history.RollingHistory`). Each
snapshot's contexts of all tasks are projected on their own first two principal components, so
the panels show whether, and from how early in an episode, the contexts of different tasks
separate: a task-agnostic agent has to infer the task from the rewards in its window.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import torch

from tacrl.checkpoint import load_checkpoint
from tacrl.config import RunConfig
from tacrl.envs.base import Benchmark
from tacrl.envs.factory import make_benchmark
from tacrl.errors import RunDirectoryError
from tacrl.io import atomic_write_text
from tacrl.models.history import RollingHistory
from tacrl.models.networks import Actor, ModelSpec, build_actor_critic
from tacrl.plotting import _save
from tacrl.registry import resolve
from tacrl.runner import SNAPSHOT_DIR


def collect_contexts(run_dir: Path, seed: int = 0) -> pd.DataFrame:
    """The actor's contexts along one episode per task, at every snapshot of ``run_dir``.

    Rows: ``snapshot_step``, ``task``, ``t`` (step in the episode), ``z_0 .. z_{C-1}``.
    Raises :class:`RunDirectoryError` for a run without snapshots or without a history model.
    """
    run_dir = Path(run_dir)
    if not (run_dir / "config.yaml").is_file():
        raise RunDirectoryError(f"representations: {run_dir} is not a tacrl run directory")
    cfg = resolve(RunConfig.from_yaml(run_dir / "config.yaml"))
    if cfg.model.encoder not in ("rnn", "tx"):
        raise RunDirectoryError(
            f"representations: {run_dir} trained a model without a history encoder "
            f"(model.encoder={cfg.model.encoder!r}); only rnn and tx models have contexts"
        )
    snapshots = sorted((run_dir / SNAPSHOT_DIR).glob("step_*.pt"))
    if not snapshots:
        raise RunDirectoryError(
            f"representations: {run_dir} has no actor snapshots; train it with --snapshot-every N"
        )
    bench = make_benchmark(cfg.benchmark)
    spec = ModelSpec.from_config(cfg.model)
    actor, _ = build_actor_critic(spec, bench.obs_dim, bench.act_dim, bench.num_tasks)
    actor.eval()
    rows: list[dict[str, float]] = []
    for path in snapshots:
        state = load_checkpoint(path)
        for task in range(bench.num_tasks):
            actor.load_state_dict(state["actors"][state["actor_of_task"][task]])
            rows += _episode_contexts(actor, bench, task, seed, spec, int(state["step"]))
    return pd.DataFrame(rows)


@torch.no_grad()
def _episode_contexts(
    actor: Actor, bench: Benchmark, task: int, seed: int, spec: ModelSpec, step: int
) -> list[dict[str, float]]:
    env = bench.tasks[task].make_env()
    obs, _ = env.reset(seed=seed + task)
    history = RollingHistory(
        1, spec.history_length, bench.obs_dim, bench.act_dim, torch.device("cpu")
    )
    obs_t = torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)
    history.start_episodes(slice(None), obs_t)
    task_t = torch.tensor([task]) if spec.needs_task_id else None
    rows, t, done = [], 0, False
    while not done:
        z = actor.encoder(task_t, history.window)[0]
        rows.append(
            {"snapshot_step": step, "task": task, "t": t}
            | {f"z_{i}": float(v) for i, v in enumerate(z)}
        )
        action = actor.act(obs_t, task_t, history.window, None)
        obs, reward, terminated, truncated, _ = env.step(action[0].numpy())
        obs_t = torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)
        history.push(obs_t, action, torch.tensor([float(reward)]))
        done, t = terminated or truncated, t + 1
    return rows


def principal_components(contexts: pd.DataFrame) -> pd.DataFrame:
    """``contexts`` with ``pc1``, ``pc2`` added: each snapshot's contexts on their own first two
    principal components (centred, SVD), and ``explained`` (their share of the variance)."""
    z_columns = [c for c in contexts.columns if c.startswith("z_")]
    parts = []
    for _, group in contexts.groupby("snapshot_step", sort=True):
        z = group[z_columns].to_numpy(dtype=np.float64)
        centred = z - z.mean(axis=0)
        _, singular, vt = np.linalg.svd(centred, full_matrices=False)
        projected = centred @ vt[:2].T
        total = float((singular**2).sum())
        part = group.drop(columns=z_columns).copy()
        part["pc1"] = projected[:, 0]
        part["pc2"] = projected[:, 1] if projected.shape[1] > 1 else 0.0
        part["explained"] = float((singular[:2] ** 2).sum()) / total if total > 0 else 0.0
        parts.append(part)
    return pd.concat(parts, ignore_index=True)


def plot_representations(projected: pd.DataFrame, path: Path, title: str) -> None:
    """One panel per snapshot: the contexts' PCA, coloured by task, start states marked."""
    steps = sorted(projected["snapshot_step"].unique())
    cols = min(4, len(steps))
    rows = -(-len(steps) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.3 * rows), squeeze=False)
    tasks = sorted(projected["task"].unique())
    colours = plt.get_cmap("tab10")
    for ax, step in zip(axes.flat, steps, strict=False):
        panel = projected[projected["snapshot_step"] == step]
        for task in tasks:
            ep = panel[panel["task"] == task].sort_values("t")
            ax.plot(ep["pc1"], ep["pc2"], "-", lw=0.8, alpha=0.6, color=colours(task % 10))
            ax.scatter(ep["pc1"], ep["pc2"], s=6, color=colours(task % 10), label=f"task {task}")
            start = ep.iloc[0]
            ax.scatter(
                start["pc1"],
                start["pc2"],
                marker="*",
                s=120,
                color=colours(task % 10),
                edgecolor="black",
                zorder=3,
            )
        ax.set_title(f"step {step:,} ({panel['explained'].iloc[0]:.0%} var.)", fontsize=9)
        ax.set_xlabel("PC 1", fontsize=8)
        ax.set_ylabel("PC 2", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(steps) :]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7, loc="best")
    fig.suptitle(f"{title}: actor contexts, one episode per task (star: first step)", fontsize=10)
    fig.tight_layout()
    _save(fig, path)


def analyze_representations(run_dir: Path, out_dir: Path | None = None) -> Path:
    """Write ``representations.csv`` and ``representations.png`` for ``run_dir`` (into
    ``out_dir``, default ``run_dir/representations``); returns the figure's path."""
    run_dir = Path(run_dir)
    out_dir = Path(out_dir) if out_dir is not None else run_dir / "representations"
    projected = principal_components(collect_contexts(run_dir))
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / "representations.csv", projected.to_csv(index=False))
    cfg = RunConfig.from_yaml(run_dir / "config.yaml")
    figure = out_dir / "representations.png"
    plot_representations(projected, figure, f"{cfg.method} (seed {cfg.seed})")
    return figure
