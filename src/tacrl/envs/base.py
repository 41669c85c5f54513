"""What a benchmark is for tacrl: a sequence of tasks, each a factory of standardized envs.

Every agent in tacrl sees the same kind of env, whatever the benchmark: a flat float32 ``Box``
observation of shape ``[obs_dim]``, a ``Box`` action space equal to ``[-1, 1]^act_dim`` (the
tanh-Gaussian policy of SAC outputs that range) and a ``TimeLimit`` so that ``truncated`` is True
at the task's horizon. Keeping these guarantees here lets the agents and the continual-learning
loop ignore where a task comes from.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import RescaleAction, TransformObservation


@dataclass(frozen=True)
class TaskSpec:
    """One task of a benchmark: a name and a factory of fresh, independent gymnasium envs.

    ``make_env`` returns a NEW env at each call, so training and evaluation can run on separate
    envs without sharing state. The env is standardized (see the module docstring) and wrapped
    in ``TimeLimit(max_episode_steps)``.
    """

    name: str
    make_env: Callable[[], gym.Env]
    max_episode_steps: int

    def __post_init__(self) -> None:
        if self.max_episode_steps < 1:
            raise ValueError(
                f"task {self.name!r}: max_episode_steps must be >= 1, got {self.max_episode_steps}"
            )


@dataclass(frozen=True)
class Benchmark:
    """A named sequence of tasks that share one observation and one action shape.

    Sharing shapes is what lets a single network be trained on every task in turn. ``obs_dim``
    and ``act_dim`` are the lengths of the flat observation and action vectors;
    ``has_success`` is True when the envs report ``info["success"]`` (as Meta-World does).
    """

    name: str
    tasks: tuple[TaskSpec, ...]
    obs_dim: int
    act_dim: int
    has_success: bool

    def __post_init__(self) -> None:
        if not self.tasks:
            raise ValueError(f"benchmark {self.name!r} has no task")

    @property
    def num_tasks(self) -> int:
        """Number of tasks in the sequence."""
        return len(self.tasks)


def _as_float32(obs: np.ndarray) -> np.ndarray:
    """``obs`` as a float32 array (module level, so that wrapped envs stay picklable)."""
    return np.asarray(obs, dtype=np.float32)


def to_standard_spaces(env: gym.Env) -> gym.Env:
    """Wrap ``env`` so that it has float32 flat Box observations and ``[-1, 1]`` Box actions.

    Observations of another float or integer dtype are cast to float32; actions with other
    finite bounds are rescaled linearly with ``RescaleAction``. The env is returned unwrapped
    when it already complies, so compliant envs pay no wrapper overhead.

    Raises:
        ValueError: the spaces cannot be made standard (non-Box or non-flat observations,
            non-Box, non-flat or unbounded actions). The message says which.
    """
    obs_space, act_space = env.observation_space, env.action_space
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        raise ValueError(f"observation space must be a flat (1-D) Box, got {obs_space}")
    if not isinstance(act_space, gym.spaces.Box) or len(act_space.shape) != 1:
        raise ValueError(f"action space must be a flat (1-D) continuous Box, got {act_space}")
    # A linear rescaling to [-1, 1] needs finite bounds; an unbounded action space would also
    # leave a squashed policy unable to reach most of its actions.
    if not (np.all(np.isfinite(act_space.low)) and np.all(np.isfinite(act_space.high))):
        raise ValueError(f"action space must have finite bounds, got {act_space}")
    if obs_space.dtype != np.float32:
        # The bounds are cast here rather than by DtypeObservation, whose float64 -> float32
        # Box construction warns at every env creation (e.g. for every MuJoCo env).
        float32_space = gym.spaces.Box(
            obs_space.low.astype(np.float32), obs_space.high.astype(np.float32), dtype=np.float32
        )
        env = TransformObservation(env, _as_float32, float32_space)
    if not (np.all(act_space.low == -1.0) and np.all(act_space.high == 1.0)):
        # Bounds of the space's own dtype: float64 scalars would make gymnasium warn about
        # lowering precision when it builds the float32 space.
        unit = np.ones(act_space.shape, dtype=act_space.dtype)
        env = RescaleAction(env, -unit, unit)
    return env


def env_rng_state(env: gym.Env) -> dict[str, Any]:
    """The state of the env's own generator (``env.unwrapped.np_random``), JSON-like."""
    return env.unwrapped.np_random.bit_generator.state


def set_env_rng_state(env: gym.Env, state: dict[str, Any]) -> None:
    """Give the env a generator in ``state``: its next reset continues exactly from there."""
    rng = np.random.Generator(getattr(np.random, state["bit_generator"])())
    rng.bit_generator.state = state
    env.unwrapped.np_random = rng
