"""The training loop: one loop for continual and multi-task runs.

Per environment step: the scenario says which task is live (a switch cuts the episode), the agent
acts (uniformly random during warm-up), the strategy stores the transition and, after the
burn-in, draws a batch for one SAC update. Every ``eval.every`` steps the evaluator runs
deterministic episodes on every task; results go to the run directory (see :mod:`tacrl.io`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from tqdm.auto import tqdm

from tacrl import __version__
from tacrl.agents.sac import SAC
from tacrl.buffers import Transition
from tacrl.config import RunConfig
from tacrl.envs.base import Benchmark
from tacrl.envs.factory import make_benchmark
from tacrl.evaluation import Evaluator, aggregate
from tacrl.io import atomic_write_text, prepare_run_dir, write_csv, write_json
from tacrl.models.history import RollingHistory
from tacrl.models.networks import ModelSpec
from tacrl.plotting import plot_run
from tacrl.registry import resolve
from tacrl.scenarios import make_scenario
from tacrl.strategies import STRATEGIES


@dataclass
class _Episode:
    """The running training episode."""

    task: int
    index: int
    obs: np.ndarray
    step: int = 0
    ret: float = 0.0
    prev_action: torch.Tensor | None = None
    prev_reward: float = 0.0


@dataclass
class RunResult:
    """What a finished run returns (and writes to ``summary.json``)."""

    summary: dict[str, Any]
    metrics: pd.DataFrame
    train: pd.DataFrame = field(default_factory=pd.DataFrame)


def select_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        from tacrl.errors import ConfigError

        raise ConfigError("device: 'cuda' was asked for but no CUDA device is available")
    return torch.device(name)


class Runner:
    """Builds everything a run needs from its config, then trains with :meth:`run`."""

    def __init__(
        self,
        config: RunConfig,
        out_dir: str | Path | None = None,
        *,
        overwrite: bool = False,
        progress: bool = True,
        benchmark: Benchmark | None = None,
    ) -> None:
        self.config = cfg = resolve(config)
        self.device = select_device(cfg.device)
        self.benchmark = benchmark if benchmark is not None else make_benchmark(cfg.benchmark)
        self.out_dir = None if out_dir is None else prepare_run_dir(Path(out_dir), overwrite)
        self.progress = progress
        if cfg.torch_threads:
            torch.set_num_threads(cfg.torch_threads)

        # Independent streams for every source of randomness, all derived from the run seed.
        torch_seed, action_seed, env_seed, eval_seed, sample_seed = (
            int(s) for s in np.random.SeedSequence(cfg.seed).generate_state(5)
        )
        torch.manual_seed(torch_seed)
        self.action_rng = np.random.default_rng(action_seed)
        self.env_seed = env_seed
        generator = torch.Generator(device=self.device)
        generator.manual_seed(sample_seed)

        bench = self.benchmark
        self.model_spec = ModelSpec(
            encoder=cfg.model.encoder,
            head=cfg.model.head,
            hidden_sizes=tuple(cfg.model.hidden_sizes),
            context_size=cfg.model.context_size,
            history_length=cfg.model.history_length,
        )
        self.scenario = make_scenario(cfg.strategy.name, bench, cfg.total_steps)
        self.strategy = STRATEGIES[cfg.strategy.name](
            cfg.strategy, self._make_agent, bench.obs_dim, bench.act_dim, self.device, generator
        )
        self.evaluator = Evaluator(bench, cfg.eval.episodes, eval_seed, self.device)
        self.train_envs: dict[int, Any] = {}

    def _make_agent(self) -> SAC:
        cfg = self.config
        return SAC(
            self.benchmark.obs_dim,
            self.benchmark.act_dim,
            self.model_spec,
            cfg.sac,
            self.benchmark.num_tasks,
            self.device,
        )

    def _start_episode(self, task: int, index: int) -> _Episode:
        if task not in self.train_envs:
            env = self.benchmark.tasks[task].make_env()
            obs, _ = env.reset(seed=self.env_seed + task)
            self.train_envs[task] = env
        else:
            obs, _ = self.train_envs[task].reset()
        return _Episode(task=task, index=index, obs=obs)

    def run(self) -> RunResult:
        """Train for ``total_steps`` steps; write and return the results."""
        cfg = self.config
        sac_cfg = cfg.sac
        device = self.device
        act_dim = self.benchmark.act_dim
        uses_history = self.strategy.agent.uses_history
        history = (
            RollingHistory(1, cfg.model.history_length, self.benchmark.obs_dim, act_dim, device)
            if uses_history
            else None
        )
        metrics_rows: list[dict[str, Any]] = []
        train_rows: list[dict[str, Any]] = []
        episode_rows: list[dict[str, Any]] = []
        self._write_start()

        episode: _Episode | None = None
        episodes_started = 0
        diagnostics: dict[str, torch.Tensor] = {}
        started = time.perf_counter()
        bar = tqdm(
            total=cfg.total_steps, disable=not self.progress, unit="step", dynamic_ncols=True
        )
        for step in range(cfg.total_steps):
            live_task = self.scenario.task_at(
                step, episodes_started, None if episode is None else episode.task
            )
            if episode is not None and live_task != episode.task:
                # A task switch truncates the running episode.
                episode_rows.append(_episode_row(episode, step, truncated_by_switch=True))
                self.strategy.on_task_start(live_task)
                episode = None
            if episode is None:
                live_task = self.scenario.task_at(step, episodes_started, None)
                episode = self._start_episode(live_task, episodes_started)
                episodes_started += 1
                episode.prev_action = torch.zeros(act_dim, device=device)
                obs_t = torch.as_tensor(episode.obs, dtype=torch.float32, device=device)
                if history is not None:
                    history.start_episodes(slice(None), obs_t.unsqueeze(0))
            agent = self.strategy.agent

            if step < sac_cfg.warmup_steps:
                action = torch.as_tensor(
                    self.action_rng.uniform(-1.0, 1.0, act_dim), dtype=torch.float32, device=device
                )
            else:
                task_t = torch.tensor([episode.task], device=device) if agent.uses_task_id else None
                action = agent.act(
                    obs_t.unsqueeze(0), task_t, None if history is None else history.window
                )[0]
            next_obs, reward, terminated, truncated, _ = self.train_envs[episode.task].step(
                action.cpu().numpy()
            )
            next_obs_t = torch.as_tensor(next_obs, dtype=torch.float32, device=device)
            reward = float(reward)
            self.strategy.store(
                Transition(
                    obs=obs_t,
                    action=action,
                    reward=reward,
                    next_obs=next_obs_t,
                    terminated=bool(terminated),
                    task=episode.task,
                    episode=episode.index,
                    step=episode.step,
                    prev_action=episode.prev_action,
                    prev_reward=episode.prev_reward,
                )
            )
            if history is not None:
                history.push(
                    next_obs_t.unsqueeze(0),
                    action.unsqueeze(0),
                    torch.tensor([reward], device=device),
                )
            episode.ret += reward
            episode.step += 1
            episode.prev_action, episode.prev_reward = action, reward
            obs_t = next_obs_t
            if terminated or truncated:
                episode_rows.append(_episode_row(episode, step + 1, truncated_by_switch=False))
                episode = None

            if step >= sac_cfg.burnin_steps:
                batch = self.strategy.sample_batch(sac_cfg.batch_size)
                diagnostics = agent.update(batch)

            done = step + 1
            if done % cfg.log_every == 0 and diagnostics:
                train_rows.append({"step": done, **{k: float(v) for k, v in diagnostics.items()}})
            if done % cfg.eval.every == 0 or done == cfg.total_steps:
                current = self.scenario.task_at(
                    step, episodes_started, None if episode is None else episode.task
                )
                results = self.evaluator.evaluate(self.strategy.agent_for_task)
                row = {"step": done, "current_task": current, **aggregate(results, current)}
                metrics_rows.append(row)
                self._write_tables(metrics_rows, train_rows, episode_rows)
                bar.set_postfix(global_return=f"{row['global_return']:.1f}")
            bar.update(1)
        bar.close()
        elapsed = time.perf_counter() - started
        return self._finish(metrics_rows, train_rows, episode_rows, elapsed)

    # --- outputs -----------------------------------------------------------------------------

    def _write_start(self) -> None:
        if self.out_dir is None:
            return
        atomic_write_text(self.out_dir / "config.yaml", self.config.to_yaml())
        write_json(self.out_dir / "summary.json", self._summary_base("running"))

    def _summary_base(self, status: str) -> dict[str, Any]:
        cfg = self.config
        return {
            "status": status,
            "tacrl_version": __version__,
            "method": cfg.method,
            "strategy": cfg.strategy.name,
            "encoder": cfg.model.encoder,
            "head": cfg.model.head,
            "benchmark": self.benchmark.name,
            "tasks": [t.name for t in self.benchmark.tasks],
            "task_boundaries": self.scenario.boundaries,
            "total_steps": cfg.total_steps,
            "seed": cfg.seed,
        }

    def _write_tables(
        self,
        metrics_rows: list[dict[str, Any]],
        train_rows: list[dict[str, Any]],
        episode_rows: list[dict[str, Any]],
    ) -> None:
        if self.out_dir is None:
            return
        write_csv(self.out_dir / "metrics.csv", metrics_rows)
        write_csv(self.out_dir / "train.csv", train_rows)
        write_csv(self.out_dir / "episodes.csv", episode_rows)

    def _finish(
        self,
        metrics_rows: list[dict[str, Any]],
        train_rows: list[dict[str, Any]],
        episode_rows: list[dict[str, Any]],
        elapsed: float,
    ) -> RunResult:
        metrics = pd.DataFrame(metrics_rows)
        last = metrics.iloc[-1]
        summary = self._summary_base("completed")
        summary.update(
            final_global_return=float(last["global_return"]),
            final_current_return=float(last["current_return"]),
            mean_global_return=float(metrics["global_return"].mean()),
            wall_time_s=round(elapsed, 3),
            steps_per_s=round(self.config.total_steps / elapsed, 2),
        )
        if "global_success" in metrics:
            summary["final_global_success"] = float(last["global_success"])
        if self.out_dir is not None:
            self._write_tables(metrics_rows, train_rows, episode_rows)
            title = f"{self.config.method} on {self.benchmark.name} (seed {self.config.seed})"
            plot_run(metrics, self.scenario.boundaries, self.out_dir / "curves.png", title)
            write_json(self.out_dir / "summary.json", summary)
        return RunResult(summary=summary, metrics=metrics, train=pd.DataFrame(train_rows))


def _episode_row(episode: _Episode, end_step: int, truncated_by_switch: bool) -> dict[str, Any]:
    return {
        "end_step": end_step,
        "task": episode.task,
        "episode": episode.index,
        "return": episode.ret,
        "length": episode.step,
        "cut_by_task_switch": truncated_by_switch,
    }
