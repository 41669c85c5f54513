"""Tests of benchmarks built from registered gymnasium envs (tacrl.envs.gym_tasks)."""

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from tacrl.envs import make_gym_benchmark, to_standard_spaces
from tacrl.errors import ConfigError


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "MountainCarContinuous-v0"])
def test_builds_standard_envs(env_id: str) -> None:
    bench = make_gym_benchmark([env_id, env_id])
    assert bench.num_tasks == 2 and [t.name for t in bench.tasks] == [env_id, env_id]
    assert not bench.has_success
    spec = gym.spec(env_id)
    assert bench.tasks[0].max_episode_steps == spec.max_episode_steps
    env = bench.tasks[0].make_env()
    assert isinstance(env.action_space, gym.spaces.Box)
    np.testing.assert_array_equal(env.action_space.low, -1.0)
    np.testing.assert_array_equal(env.action_space.high, 1.0)
    assert env.action_space.shape == (bench.act_dim,)
    assert env.observation_space.shape == (bench.obs_dim,)
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (bench.obs_dim,)
    obs, *_ = env.step(env.action_space.sample())
    assert obs.dtype == np.float32
    env.close()


def test_pendulum_actions_are_rescaled_to_the_native_range() -> None:
    env = make_gym_benchmark(["Pendulum-v1"]).tasks[0].make_env()
    env.reset(seed=0)
    env.step(np.array([1.0], dtype=np.float32))
    # Pendulum stores the last (native, [-2, 2]) torque it applied.
    assert env.unwrapped.last_u == pytest.approx(2.0)


def test_episode_length_overrides_the_spec() -> None:
    bench = make_gym_benchmark(["Pendulum-v1"], episode_length=5)
    assert bench.tasks[0].max_episode_steps == 5
    env = bench.tasks[0].make_env()
    env.reset(seed=0)
    flags = [env.step(env.action_space.sample())[2:4] for _ in range(5)]
    assert flags == [(False, False)] * 4 + [(False, True)]


@pytest.mark.parametrize(
    ("env_ids", "message"),
    [
        (["Pendulum-v9"], "Pendulum-v1"),  # unknown id, with a close match suggested
        (["CartPole-v1"], "continuous"),  # discrete actions
        (["Pendulum-v1", "MountainCarContinuous-v0"], "shapes"),
        ([], "at least one"),
    ],
)
def test_invalid_task_lists_raise_config_error(env_ids: list[str], message: str) -> None:
    with pytest.raises(ConfigError, match="tasks") as excinfo:
        make_gym_benchmark(env_ids)
    assert message in str(excinfo.value)
    assert "\n" not in str(excinfo.value)


class _OddSpacesEnv(gym.Env[np.ndarray, np.ndarray]):
    """A float64-observation env with actions in [0, 4]: both need standardizing."""

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float64)
        self.action_space = gym.spaces.Box(0.0, 4.0, (2,), np.float32)
        self.last_action = np.zeros(2)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        return np.zeros(2), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.last_action = np.asarray(action)
        return np.zeros(2), 0.0, False, False, {}


def test_to_standard_spaces_casts_and_rescales() -> None:
    env = to_standard_spaces(_OddSpacesEnv())
    assert env.observation_space.dtype == np.float32
    np.testing.assert_array_equal(env.action_space.low, -1.0)
    np.testing.assert_array_equal(env.action_space.high, 1.0)
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float32
    env.step(np.array([-1.0, 1.0], dtype=np.float32))
    np.testing.assert_allclose(env.unwrapped.last_action, [0.0, 4.0])


def test_to_standard_spaces_refuses_unbounded_actions() -> None:
    env = _OddSpacesEnv()
    env.action_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
    with pytest.raises(ValueError, match="finite"):
        to_standard_spaces(env)


def test_env_without_episode_limit_needs_episode_length() -> None:
    env_id = "tacrl-test/NoLimit-v0"
    if env_id not in gym.envs.registry:
        gym.register(id=env_id, entry_point=_OddSpacesEnv)
    with pytest.raises(ConfigError, match="tasks"):
        make_gym_benchmark([env_id])
    bench = make_gym_benchmark([env_id], episode_length=3)
    env = bench.tasks[0].make_env()
    env.reset(seed=0)
    assert [env.step(env.action_space.sample())[3] for _ in range(3)] == [False, False, True]
