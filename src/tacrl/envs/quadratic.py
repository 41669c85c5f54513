"""The Quadratic Optimization benchmark of Caccia et al. (3RL paper, Sec. 4).

The agent moves a point ``x`` in R^d by bounded steps ``x <- x + a`` (``a`` in ``[-1, 1]^d``) and is
rewarded by a concave quadratic of the new point, ``x^T A x + b^T x + c``. Each task is one
quadratic; all tasks share the same maximum raw reward (1000), so returns are comparable across
tasks and the best return is about 100 whatever the task. Tasks differ only by where the maximum
lies, which is not observed: a task-agnostic agent has to infer it from rewards.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import TimeLimit

from tacrl.envs.base import Benchmark, TaskSpec
from tacrl.errors import ConfigError

MAX_RAW_REWARD = 1000.0
"""The maximum of every task's raw reward ``x^T A x + b^T x + c``."""

ENV_ID = "tacrl/QuadraticOptimization-v0"
"""The gymnasium id under which :class:`QuadraticOptimizationEnv` is registered."""

DEFAULT_EPISODE_LENGTH = 100


# eq=False: the generated __eq__ would compare arrays with ``==`` and fail on their truth value.
@dataclass(frozen=True, eq=False)
class QuadraticTask:
    """One concave quadratic reward ``x^T A x + b^T x + c`` over R^d.

    Attributes:
        A: ``[d, d]`` symmetric negative definite matrix.
        b: ``[d]`` linear term.
        c: constant, chosen by :func:`sample_quadratic_tasks` so that the maximum is
            :data:`MAX_RAW_REWARD`.

    The arrays are copied and made read-only so that a task cannot change once built.
    """

    A: np.ndarray
    b: np.ndarray
    c: float

    def __post_init__(self) -> None:
        A = np.array(self.A, dtype=np.float64)
        b = np.array(self.b, dtype=np.float64)
        if A.ndim != 2 or A.shape[0] != A.shape[1] or b.shape != (A.shape[0],):
            raise ValueError(f"A must be [d, d] and b [d], got {A.shape} and {b.shape}")
        if not np.allclose(A, A.T):
            raise ValueError("A must be symmetric")
        # Negative definiteness makes the quadratic strictly concave: a unique maximum exists.
        if np.linalg.eigvalsh(A).max() >= 0.0:
            raise ValueError("A must be negative definite")
        A.setflags(write=False)
        b.setflags(write=False)
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "b", b)
        object.__setattr__(self, "c", float(self.c))

    @property
    def dims(self) -> int:
        """The dimension d of the point x."""
        return int(self.b.shape[0])

    def raw_reward(self, x: np.ndarray) -> float:
        """The unscaled reward ``x^T A x + b^T x + c`` at the point ``x`` (shape ``[d]``)."""
        x = np.asarray(x, dtype=np.float64)
        return float(x @ self.A @ x + self.b @ x + self.c)

    def optimum(self) -> np.ndarray:
        """The maximizer ``x* = -A^{-1} b / 2`` (shape ``[d]``), where the gradient 2Ax + b is 0."""
        return -np.linalg.solve(self.A, self.b) / 2.0


def sample_quadratic_tasks(num_tasks: int, dims: int, seed: int) -> list[QuadraticTask]:
    """Draw ``num_tasks`` random quadratic tasks in ``dims`` dimensions, reproducibly from ``seed``.

    Per task, as in the reference code: ``G ~ N(0, 1)^{d x d}``, ``P = G^T G``,
    ``L = cholesky(P)``, ``A = -L^T L``, ``b ~ N(0, I_d)``, and ``c`` such that the maximum raw
    reward is :data:`MAX_RAW_REWARD`. A local generator is used (the reference code uses the
    global numpy RNG), so sampling neither depends on nor disturbs other random draws.
    """
    if num_tasks < 1:
        raise ConfigError(f"num_tasks must be >= 1, got {num_tasks}")
    if dims < 1:
        raise ConfigError(f"dims must be >= 1, got {dims}")
    rng = np.random.default_rng(seed)
    tasks = []
    for _ in range(num_tasks):
        G = rng.standard_normal((dims, dims))
        # G^T G is only positive semi-definite: a tiny jitter keeps cholesky from failing on a
        # (measure-zero, but floating-point possible) singular draw.
        P = G.T @ G + 1e-6 * np.eye(dims)
        L = np.linalg.cholesky(P)
        A = -(L.T @ L)
        # The product is symmetric up to rounding only; symmetrize exactly.
        A = (A + A.T) / 2.0
        b = rng.standard_normal(dims)
        # max_x x^T A x + b^T x = -b^T A^{-1} b / 4, so c lifts that maximum to MAX_RAW_REWARD.
        c = MAX_RAW_REWARD + float(b @ np.linalg.solve(A, b)) / 4.0
        tasks.append(QuadraticTask(A=A, b=b, c=c))
    return tasks


class QuadraticOptimizationEnv(gym.Env[np.ndarray, np.ndarray]):
    """Move a point ``x`` in R^d by steps ``a`` in ``[-1, 1]^d`` to maximize a quadratic reward.

    Observation: ``x``, float32 ``[d]``, unbounded. Action: float32 ``[d]`` in ``[-1, 1]``
    (clipped). Transition: ``x <- x + clip(a)``. Reward, computed at the new point:
    ``raw_reward(x) / MAX_RAW_REWARD * 100 / episode_length``, so the best per-step reward is 1
    and the best return about 100. There is no terminal state; ``truncated`` is left to a
    ``TimeLimit`` wrapper (``gym.make`` of :data:`ENV_ID` adds one of 100 steps; pass
    ``max_episode_steps`` together with a non-default ``episode_length``). ``info`` is empty.

    Args:
        task: the quadratic to optimize; when None it is
            ``sample_quadratic_tasks(num_tasks, dims, seed)[task_index]``.
        dims, num_tasks, task_index, seed: which sampled task to use when ``task`` is None.
            ``seed`` only picks the task; the start states come from ``reset(seed=...)``.
        episode_length: the horizon T used to scale the reward.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(
        self,
        task: QuadraticTask | None = None,
        *,
        dims: int = 2,
        num_tasks: int = 1,
        task_index: int = 0,
        seed: int = 0,
        episode_length: int = DEFAULT_EPISODE_LENGTH,
    ) -> None:
        if task is None:
            if not 0 <= task_index < num_tasks:
                raise ConfigError(f"task_index must be in [0, {num_tasks}), got {task_index}")
            task = sample_quadratic_tasks(num_tasks, dims, seed)[task_index]
        if episode_length < 1:
            raise ConfigError(f"episode_length must be >= 1, got {episode_length}")
        self.task = task
        self.episode_length = episode_length
        d = task.dims
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (d,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (d,), np.float32)
        # The state is kept in float32 so that the observation is exactly the state.
        self._x: np.ndarray | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start at ``x ~ N(0, I_d)``; returns a copy of ``x`` (float32 ``[d]``) and ``{}``."""
        super().reset(seed=seed)
        self._x = self.np_random.standard_normal(self.task.dims).astype(np.float32)
        # A copy: the caller may keep the observation while the env moves on.
        return self._x.copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply ``x <- x + clip(action, -1, 1)`` (action ``[d]``) and reward the new point."""
        if self._x is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float32)
        if a.shape != (self.task.dims,):
            raise ValueError(f"action must have shape ({self.task.dims},), got {a.shape}")
        # A new array rather than in-place addition: earlier observations stay untouched.
        self._x = self._x + np.clip(a, -1.0, 1.0)
        reward = self.task.raw_reward(self._x) / MAX_RAW_REWARD * 100.0 / self.episode_length
        return self._x.copy(), reward, False, False, {}


def register_quadratic_env() -> None:
    """Register :data:`ENV_ID` with gymnasium (100-step limit); a no-op if already registered."""
    if ENV_ID not in gym.envs.registry:
        gym.register(
            id=ENV_ID,
            entry_point=QuadraticOptimizationEnv,
            max_episode_steps=DEFAULT_EPISODE_LENGTH,
        )


def _make_task_env(task: QuadraticTask, episode_length: int) -> gym.Env:
    """A fresh env of ``task`` cut at ``episode_length`` steps (module level, so picklable)."""
    env = QuadraticOptimizationEnv(task=task, episode_length=episode_length)
    return TimeLimit(env, max_episode_steps=episode_length)


def make_quadratic_benchmark(
    num_tasks: int, dims: int, seed: int, episode_length: int = DEFAULT_EPISODE_LENGTH
) -> Benchmark:
    """The Quadratic Optimization benchmark: ``num_tasks`` tasks ``quadratic-{i}`` in R^``dims``.

    The tasks are sampled once from ``seed``; every env of task i optimizes the same quadratic.
    Observations and actions both have ``dims`` components; there is no success signal.
    """
    if episode_length < 1:
        raise ConfigError(f"episode_length must be >= 1, got {episode_length}")
    tasks = sample_quadratic_tasks(num_tasks, dims, seed)
    specs = tuple(
        TaskSpec(
            name=f"quadratic-{i}",
            make_env=functools.partial(_make_task_env, task, episode_length),
            max_episode_steps=episode_length,
        )
        for i, task in enumerate(tasks)
    )
    return Benchmark(name="quadratic", tasks=specs, obs_dim=dims, act_dim=dims, has_success=False)
