"""Evaluation: deterministic episodes on every task, on environments separate from training.

All evaluation episodes of all tasks run in lockstep: one policy forward pass per step for the
whole ``[tasks * episodes]`` batch (per agent, for strategies that keep one agent per task).
Success is ``info["success"]`` true at any step of the episode, where the env reports it.
Each episode also records the largest observation norm it reached (a training-health signal:
a policy that drifts the state away on some task shows it here even when training looks fine).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor

from tacrl.envs.base import Benchmark, env_rng_state, set_env_rng_state
from tacrl.models.history import RollingHistory
from tacrl.models.networks import ModelSpec


class Policy(Protocol):
    """What evaluation needs of an agent (:class:`tacrl.agents.SAC` is one)."""

    model: ModelSpec
    uses_task_id: bool
    uses_history: bool

    def act(
        self,
        obs: Tensor,
        task: Tensor | None = None,
        history: Tensor | None = None,
        deterministic: bool = False,
    ) -> Tensor: ...


class UniformRandomPolicy:
    """Uniform actions in [-1, 1]: the reference every learning curve should clear."""

    uses_task_id = False
    uses_history = False

    def __init__(self, act_dim: int, seed: int = 0) -> None:
        self.act_dim = act_dim
        self.model = ModelSpec("none", "single", ())
        self.generator = torch.Generator().manual_seed(seed)

    def act(
        self,
        obs: Tensor,
        task: Tensor | None = None,
        history: Tensor | None = None,
        deterministic: bool = False,
    ) -> Tensor:
        noise = torch.rand(obs.shape[0], self.act_dim, generator=self.generator)
        return (2.0 * noise - 1.0).to(obs.device)


@dataclass
class TaskEvaluation:
    """Results on one task: mean and std of the episode return, success rate (or None), and
    the median over its episodes of each episode's largest observation norm."""

    task: int
    return_mean: float
    return_std: float
    success: float | None
    max_state_norm: float


class Evaluator:
    """Holds ``episodes`` evaluation envs per task, seeded once from ``seed``."""

    def __init__(
        self, benchmark: Benchmark, episodes: int, seed: int, device: torch.device
    ) -> None:
        self.benchmark = benchmark
        self.episodes = episodes
        self.device = device
        self.env_task = [t for t in range(benchmark.num_tasks) for _ in range(episodes)]
        self.envs = [benchmark.tasks[t].make_env() for t in self.env_task]
        seeds = np.random.SeedSequence(seed).generate_state(len(self.envs))
        self._reset_seeds: list[int | None] = [int(s) for s in seeds]

    def evaluate(self, agent_for_task: Callable[[int], Policy]) -> list[TaskEvaluation]:
        """Run one episode on every eval env with the deterministic policy of its task's agent."""
        groups: dict[int, tuple[Policy, list[int]]] = {}
        for i, t in enumerate(self.env_task):
            agent = agent_for_task(t)
            groups.setdefault(id(agent), (agent, []))[1].append(i)
        returns = np.zeros(len(self.envs))
        success = np.zeros(len(self.envs), dtype=bool)
        norms = np.zeros(len(self.envs))
        for agent, env_ids in groups.values():
            returns[env_ids], success[env_ids], norms[env_ids] = self._run(agent, env_ids)
        self._reset_seeds = [None] * len(self.envs)  # later evaluations continue the env RNGs
        results = []
        for t in range(self.benchmark.num_tasks):
            mask = np.asarray(self.env_task) == t
            results.append(
                TaskEvaluation(
                    task=t,
                    return_mean=float(returns[mask].mean()),
                    return_std=float(returns[mask].std()),
                    success=float(success[mask].mean()) if self.benchmark.has_success else None,
                    max_state_norm=float(np.median(norms[mask])),
                )
            )
        return results

    def state_dict(self) -> dict[str, Any]:
        """Whether the first (seeded) evaluation happened, and each env's RNG state."""
        seeded = self._reset_seeds[0] is None
        return {
            "seeded": seeded,
            "env_rng": [env_rng_state(env) for env in self.envs] if seeded else [],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if not state["seeded"]:
            return
        for env, rng_state in zip(self.envs, state["env_rng"], strict=True):
            set_env_rng_state(env, rng_state)
        self._reset_seeds = [None] * len(self.envs)

    def _run(self, agent: Policy, env_ids: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Returns, successes and largest observation norms of one episode per env."""
        envs = [self.envs[i] for i in env_ids]
        n = len(envs)
        obs = np.stack(
            [env.reset(seed=self._reset_seeds[i])[0] for i, env in zip(env_ids, envs, strict=True)]
        )
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        task_t = torch.as_tensor([self.env_task[i] for i in env_ids], device=self.device)
        history = None
        if agent.uses_history:
            history = RollingHistory(
                n, agent.model.history_length, obs.shape[1], self.benchmark.act_dim, self.device
            )
            history.start_episodes(slice(None), obs_t)
        returns = np.zeros(n)
        success = np.zeros(n, dtype=bool)
        norms = np.linalg.norm(obs, axis=1)
        active = np.ones(n, dtype=bool)
        while active.any():
            action = agent.act(
                obs_t,
                task_t if agent.uses_task_id else None,
                None if history is None else history.window,
                deterministic=True,
            )
            action_np = action.cpu().numpy()
            rewards = np.zeros(n, dtype=np.float32)
            next_obs = obs.copy()
            for j in np.flatnonzero(active):
                o, r, terminated, truncated, info = envs[j].step(action_np[j])
                next_obs[j] = o
                norms[j] = max(norms[j], float(np.linalg.norm(o)))
                rewards[j] = r
                returns[j] += r
                success[j] |= bool(info.get("success", False))
                if terminated or truncated:
                    active[j] = False
            obs = next_obs
            obs_t = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
            if history is not None:
                history.push(obs_t, action, torch.as_tensor(rewards, device=self.device))
        return returns, success, norms


def aggregate(results: list[TaskEvaluation], current_task: int) -> dict[str, float]:
    """Global (mean over all tasks) and current-task return and success, and the largest state
    norm of the worst task (``max_state_norm``)."""
    row = {
        "global_return": float(np.mean([r.return_mean for r in results])),
        "current_return": results[current_task].return_mean,
        "max_state_norm": float(np.max([r.max_state_norm for r in results])),
    }
    if results[0].success is not None:
        row["global_success"] = float(np.mean([r.success for r in results]))
        row["current_success"] = float(results[current_task].success)
    for r in results:
        row[f"return_task_{r.task}"] = r.return_mean
    for r in results:
        if r.success is not None:
            row[f"success_task_{r.task}"] = r.success
    return row
