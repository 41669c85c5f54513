"""Tests of the Quadratic Optimization benchmark (tacrl.envs.quadratic)."""

import gymnasium as gym
import numpy as np
import pytest

from tacrl.envs import (
    QuadraticOptimizationEnv,
    QuadraticTask,
    make_quadratic_benchmark,
    sample_quadratic_tasks,
)
from tacrl.envs.quadratic import ENV_ID, MAX_RAW_REWARD
from tacrl.errors import ConfigError


@pytest.fixture(scope="module")
def tasks() -> list[QuadraticTask]:
    # Several dimensions, including 1 and a larger one, to cover edge shapes.
    return [t for d in (1, 2, 5, 16) for t in sample_quadratic_tasks(8, d, seed=3)]


def test_a_is_symmetric_negative_definite(tasks: list[QuadraticTask]) -> None:
    for task in tasks:
        np.testing.assert_array_equal(task.A, task.A.T)
        assert np.linalg.eigvalsh(task.A).max() < 0.0


def test_every_task_has_maximum_raw_reward_1000(tasks: list[QuadraticTask]) -> None:
    for task in tasks:
        assert task.raw_reward(task.optimum()) == pytest.approx(MAX_RAW_REWARD, abs=1e-6)


def test_optimum_is_a_maximum(tasks: list[QuadraticTask]) -> None:
    rng = np.random.default_rng(0)
    for task in tasks:
        x_star = task.optimum()
        np.testing.assert_allclose(2 * task.A @ x_star + task.b, 0.0, atol=1e-8)
        for _ in range(20):
            x = x_star + 0.1 * rng.standard_normal(task.dims)
            assert task.raw_reward(x) < MAX_RAW_REWARD


def test_sampling_is_seeded_and_leaves_global_rng_alone() -> None:
    state = np.random.get_state()
    first = sample_quadratic_tasks(4, 3, seed=7)
    again = sample_quadratic_tasks(4, 3, seed=7)
    other = sample_quadratic_tasks(4, 3, seed=8)
    after = np.random.get_state()
    assert state[0] == after[0] and state[2:] == after[2:]
    np.testing.assert_array_equal(state[1], after[1])
    for t1, t2, t3 in zip(first, again, other, strict=True):
        np.testing.assert_array_equal(t1.A, t2.A)
        np.testing.assert_array_equal(t1.b, t2.b)
        assert t1.c == t2.c
        assert not np.array_equal(t1.A, t3.A)
    # Tasks within one draw differ too.
    assert not np.array_equal(first[0].A, first[1].A)


def test_tasks_are_immutable() -> None:
    task = sample_quadratic_tasks(1, 2, seed=0)[0]
    with pytest.raises(ValueError):
        task.A[0, 0] = 0.0


def test_task_rejects_a_non_concave_quadratic() -> None:
    with pytest.raises(ValueError, match="negative definite"):
        QuadraticTask(A=np.eye(2), b=np.zeros(2), c=0.0)


def _walk_to(env: gym.Env, target: np.ndarray, obs: np.ndarray) -> tuple[np.ndarray, float]:
    """Step towards ``target`` until reached (within 100 steps); returns the last obs and reward."""
    reward = float("nan")
    for _ in range(100):
        obs, reward, _, _, _ = env.step(np.clip(target - obs, -1.0, 1.0))
        if np.allclose(obs, target, atol=1e-6):
            break
    return obs, reward


def test_reward_at_optimum_is_one_per_step() -> None:
    task = QuadraticTask(A=-np.eye(2), b=np.array([1.0, -2.0]), c=MAX_RAW_REWARD - 1.25)
    env = QuadraticOptimizationEnv(task=task, episode_length=100)
    obs, _ = env.reset(seed=0)
    obs, reward = _walk_to(env, task.optimum().astype(np.float32), obs)
    np.testing.assert_allclose(obs, task.optimum(), atol=1e-6)
    assert reward == pytest.approx(1.0, abs=1e-6)
    # The scaling divides by the episode length: best return about 100 whatever T.
    env50 = QuadraticOptimizationEnv(task=task, episode_length=50)
    obs, _ = env50.reset(seed=0)
    _, reward = _walk_to(env50, task.optimum().astype(np.float32), obs)
    assert reward == pytest.approx(2.0, abs=1e-6)


def test_reward_matches_raw_reward_of_new_point() -> None:
    env = QuadraticOptimizationEnv(dims=3, num_tasks=2, task_index=1, seed=0)
    env.reset(seed=1)
    new_obs, reward, _, _, _ = env.step(np.full(3, 0.5, dtype=np.float32))
    assert reward == pytest.approx(env.task.raw_reward(new_obs) / MAX_RAW_REWARD * 100 / 100)


def test_transition_adds_clipped_action_and_never_mutates_returned_obs() -> None:
    env = QuadraticOptimizationEnv(dims=3, seed=0)
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (3,) and info == {}
    kept = obs.copy()
    action = np.array([0.3, -5.0, 2.0], dtype=np.float32)
    new_obs, _, terminated, truncated, info = env.step(action)
    np.testing.assert_array_equal(obs, kept)  # reset's array untouched by step
    np.testing.assert_allclose(new_obs, obs + np.array([0.3, -1.0, 1.0]), rtol=0, atol=1e-6)
    assert not terminated and not truncated and info == {}
    kept_new = new_obs.copy()
    env.step(action)
    np.testing.assert_array_equal(new_obs, kept_new)


def test_reset_is_seeded_by_reset_seed() -> None:
    env = QuadraticOptimizationEnv(dims=4)
    a, _ = env.reset(seed=5)
    b, _ = env.reset(seed=5)
    c, _ = env.reset(seed=6)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_benchmark_envs_truncate_at_horizon_and_never_terminate() -> None:
    bench = make_quadratic_benchmark(num_tasks=3, dims=2, seed=0)
    assert bench.num_tasks == 3 and (bench.obs_dim, bench.act_dim) == (2, 2)
    assert not bench.has_success
    assert [t.name for t in bench.tasks] == ["quadratic-0", "quadratic-1", "quadratic-2"]
    env = bench.tasks[1].make_env()
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    assert env.observation_space.dtype == np.float32
    env.reset(seed=0)
    for t in range(1, 101):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        assert not terminated
        assert truncated == (t == 100)


def test_benchmark_envs_are_independent_and_share_the_task() -> None:
    bench = make_quadratic_benchmark(num_tasks=2, dims=2, seed=0)
    e1, e2 = bench.tasks[0].make_env(), bench.tasks[0].make_env()
    assert e1 is not e2
    np.testing.assert_array_equal(e1.unwrapped.task.A, e2.unwrapped.task.A)
    assert not np.array_equal(e1.unwrapped.task.A, bench.tasks[1].make_env().unwrapped.task.A)


def test_registered_env_id() -> None:
    env = gym.make(ENV_ID, dims=4, num_tasks=3, task_index=1, seed=0)
    expected = sample_quadratic_tasks(3, 4, seed=0)[1]
    np.testing.assert_array_equal(env.unwrapped.task.A, expected.A)
    assert env.spec is not None and env.spec.max_episode_steps == 100
    obs, _ = env.reset(seed=0)
    assert obs.shape == (4,) and obs.dtype == np.float32
    env.step(env.action_space.sample())


def test_bad_task_index_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="task_index"):
        QuadraticOptimizationEnv(num_tasks=2, task_index=2)
