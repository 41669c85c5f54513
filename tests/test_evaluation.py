"""Evaluation: aggregate metrics and the deterministic Evaluator on separate envs."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from tacrl.agents.sac import SAC
from tacrl.config import SACConfig
from tacrl.envs import make_quadratic_benchmark
from tacrl.envs.base import Benchmark, TaskSpec
from tacrl.evaluation import Evaluator, TaskEvaluation, aggregate
from tacrl.models.networks import ModelSpec

CPU = torch.device("cpu")


def _agent(obs_dim: int, act_dim: int, num_tasks: int, encoder: str = "none", seed: int = 0):
    torch.manual_seed(seed)
    spec = ModelSpec(encoder, "single", (16,), context_size=4, history_length=3)
    return SAC(obs_dim, act_dim, spec, SACConfig(auto_entropy=True), num_tasks, CPU)


# --- aggregate ---------------------------------------------------------------------------


def test_aggregate_global_is_mean_over_tasks_and_current_is_that_task() -> None:
    results = [
        TaskEvaluation(task=0, return_mean=10.0, return_std=1.0, success=None, max_state_norm=1.0),
        TaskEvaluation(task=1, return_mean=20.0, return_std=2.0, success=None, max_state_norm=2.0),
        TaskEvaluation(task=2, return_mean=60.0, return_std=0.0, success=None, max_state_norm=3.0),
    ]
    row = aggregate(results, current_task=1)
    assert row["global_return"] == pytest.approx(30.0)
    assert row["current_return"] == 20.0
    assert [row[f"return_task_{t}"] for t in range(3)] == [10.0, 20.0, 60.0]
    assert not any("success" in key for key in row)
    assert row["max_state_norm"] == 3.0  # the worst task's
    assert aggregate(results, current_task=2)["current_return"] == 60.0


def test_aggregate_with_success() -> None:
    results = [
        TaskEvaluation(task=0, return_mean=1.0, return_std=0.0, success=0.0, max_state_norm=1.0),
        TaskEvaluation(task=1, return_mean=2.0, return_std=0.0, success=0.5, max_state_norm=2.0),
        TaskEvaluation(task=2, return_mean=3.0, return_std=0.0, success=1.0, max_state_norm=3.0),
        TaskEvaluation(task=3, return_mean=4.0, return_std=0.0, success=0.1, max_state_norm=4.0),
    ]
    row = aggregate(results, current_task=0)
    assert row["global_success"] == pytest.approx(0.4)
    assert row["current_success"] == 0.0
    assert row["global_return"] == pytest.approx(2.5)
    assert [row[f"success_task_{t}"] for t in range(4)] == [0.0, 0.5, 1.0, 0.1]
    assert all(isinstance(v, float) for v in row.values())


# --- Evaluator ---------------------------------------------------------------------------


class _Counting(gym.Wrapper):
    """Counts resets and steps, and records every instance created."""

    instances: list[_Counting] = []  # noqa: RUF012

    def __init__(self, env: gym.Env, task: int) -> None:
        super().__init__(env)
        self.task = task
        self.resets = 0
        self.steps = 0
        _Counting.instances.append(self)

    def reset(self, **kwargs: Any):  # type: ignore[override]
        self.resets += 1
        return self.env.reset(**kwargs)

    def step(self, action: Any):  # type: ignore[override]
        self.steps += 1
        return self.env.step(action)


def _counting_benchmark(base: Benchmark) -> Benchmark:
    def factory(i: int):
        return lambda: _Counting(base.tasks[i].make_env(), i)

    tasks = tuple(
        TaskSpec(t.name, factory(i), t.max_episode_steps) for i, t in enumerate(base.tasks)
    )
    return Benchmark(base.name, tasks, base.obs_dim, base.act_dim, base.has_success)


def test_evaluator_runs_episodes_per_task_on_separate_envs() -> None:
    _Counting.instances = []
    bench = _counting_benchmark(make_quadratic_benchmark(3, 2, seed=0, episode_length=12))
    evaluator = Evaluator(bench, episodes=4, seed=0, device=CPU)
    assert len(_Counting.instances) == 12  # one env per (task, episode), nothing shared
    assert len({id(e) for e in _Counting.instances}) == 12
    assert sorted(e.task for e in _Counting.instances) == sorted([0, 1, 2] * 4)
    agent = _agent(2, 2, 3)
    for evaluation in range(1, 3):
        results = evaluator.evaluate(lambda t: agent)
        assert [r.task for r in results] == [0, 1, 2]
        for env in _Counting.instances:
            assert env.resets == evaluation  # exactly one episode per env per evaluation
            assert env.steps == 12 * evaluation  # run to the horizon, never past it
        assert all(r.success is None for r in results)  # quadratic reports no success


def test_evaluator_is_deterministic_given_its_seed() -> None:
    bench = make_quadratic_benchmark(3, 2, seed=1, episode_length=20)
    agent = _agent(2, 2, 3, seed=1)

    def run(seed: int) -> list[list[tuple[float, float]]]:
        evaluator = Evaluator(bench, episodes=3, seed=seed, device=CPU)
        return [
            [(r.return_mean, r.return_std) for r in evaluator.evaluate(lambda t: agent)]
            for _ in range(2)
        ]

    first, again, other = run(5), run(5), run(6)
    assert first == again  # same seed: the same numbers, evaluation after evaluation
    assert first != other  # start states do come from the seed
    assert first[0] != first[1]  # a later evaluation continues the env RNGs
    # Deterministic policy: the torch RNG state does not matter.
    torch.manual_seed(123)
    assert run(5) == first
    stds = [std for std_task in first for _, std in std_task]
    assert all(s > 0 for s in stds)  # the episodes of a task start from different states


def test_evaluator_uses_each_tasks_own_agent() -> None:
    bench = make_quadratic_benchmark(2, 2, seed=2, episode_length=10)
    a, b = _agent(2, 2, 2, seed=1), _agent(2, 2, 2, seed=2)

    def run(agent_for_task) -> list[float]:
        evaluator = Evaluator(bench, episodes=2, seed=0, device=CPU)
        return [r.return_mean for r in evaluator.evaluate(agent_for_task)]

    only_a, only_b = run(lambda t: a), run(lambda t: b)
    mixed = run(lambda t: a if t == 0 else b)
    assert abs(only_a[0] - only_b[0]) > 1e-2 and abs(only_a[1] - only_b[1]) > 1e-2
    # Up to float rounding: the policy batch differs (2 envs instead of 4 per forward pass).
    assert mixed == pytest.approx([only_a[0], only_b[1]], rel=1e-6)


def test_evaluator_with_history_and_task_id_models() -> None:
    bench = make_quadratic_benchmark(2, 3, seed=3, episode_length=7)
    for encoder in ("rnn", "taskid"):
        agent = _agent(3, 3, 2, encoder=encoder)
        evaluator = Evaluator(bench, episodes=2, seed=0, device=CPU)
        first = [r.return_mean for r in evaluator.evaluate(lambda t, agent=agent: agent)]
        again = Evaluator(bench, episodes=2, seed=0, device=CPU)
        assert [r.return_mean for r in again.evaluate(lambda t, agent=agent: agent)] == first
        assert all(np.isfinite(first))


class _SuccessEnv(gym.Env):
    """1-D env of 5 steps; ``info["success"]`` is True only at step 2, and only on ``good``."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, good: bool) -> None:
        self.good = good
        self.t = 0

    def reset(self, *, seed: int | None = None, options: Any = None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action: Any):
        self.t += 1
        info = {"success": self.good and self.t == 2}
        return np.zeros(1, np.float32), 1.0, False, self.t == 5, info


def test_evaluator_success_is_true_at_any_step() -> None:
    tasks = (
        TaskSpec("never", lambda: _SuccessEnv(False), 5),
        TaskSpec("mid-episode", lambda: _SuccessEnv(True), 5),
    )
    bench = Benchmark("toy", tasks, obs_dim=1, act_dim=1, has_success=True)
    evaluator = Evaluator(bench, episodes=3, seed=0, device=CPU)
    agent = _agent(1, 1, 2)
    results = evaluator.evaluate(lambda t: agent)
    assert [r.success for r in results] == [0.0, 1.0]
    assert [r.return_mean for r in results] == [5.0, 5.0]
    row = aggregate(results, current_task=1)
    assert row["global_success"] == 0.5 and row["current_success"] == 1.0
