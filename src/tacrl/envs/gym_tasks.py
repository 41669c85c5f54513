"""Benchmarks made of registered gymnasium environments, one task per env id.

This lets any continuous-control gymnasium env (Pendulum, MuJoCo, ...) serve as a task sequence.
Everything that would make the sequence unusable is checked up front, before any training,
and reported as a one-line :class:`~tacrl.errors.ConfigError` on the field ``tasks``.
"""

from __future__ import annotations

import difflib
import functools
from collections.abc import Sequence

import gymnasium as gym

from tacrl.envs.base import Benchmark, TaskSpec, to_standard_spaces
from tacrl.errors import ConfigError


def _make_gym_env(env_id: str, episode_length: int | None) -> gym.Env:
    """A fresh standardized env of ``env_id`` (module level, so that task factories pickle).

    ``gym.make`` adds the ``TimeLimit`` itself, from ``episode_length`` when given, else from
    the registered spec.
    """
    kwargs = {} if episode_length is None else {"max_episode_steps": episode_length}
    return to_standard_spaces(gym.make(env_id, **kwargs))


def _check_env_id(env_id: str, episode_length: int | None) -> None:
    """Raise ConfigError when ``env_id`` is not registered or has no episode limit."""
    registry = gym.envs.registry
    if env_id not in registry:
        close = difflib.get_close_matches(env_id, list(registry), n=3, cutoff=0.5)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise ConfigError(f"tasks: unknown gymnasium env id {env_id!r}{hint}")
    if episode_length is None and registry[env_id].max_episode_steps is None:
        raise ConfigError(
            f"tasks: {env_id!r} has no registered max_episode_steps; set an episode length"
        )


def make_gym_benchmark(env_ids: Sequence[str], episode_length: int | None = None) -> Benchmark:
    """A benchmark with one task per gymnasium env id, in order (an id may appear twice).

    Each task's env is ``gym.make(env_id)`` cut at ``episode_length`` steps when given, else at
    the spec's ``max_episode_steps``, with float32 observations and actions rescaled to
    ``[-1, 1]``. All tasks must share the observation shape ``[obs_dim]`` and the action shape
    ``[act_dim]``. ``has_success`` is False: gymnasium gives no general success signal.

    Raises:
        ConfigError: (field ``tasks``) no id, an unknown id, an env with no episode limit,
            a discrete or unbounded action space, a non-flat or non-Box observation space,
            or shapes that differ between tasks.
    """
    if isinstance(env_ids, str):
        # A bare string is a sequence of characters: almost surely a caller's mistake.
        raise ConfigError(f"tasks: expected a list of env ids, got the string {env_ids!r}")
    if not env_ids:
        raise ConfigError("tasks: at least one gymnasium env id is required")
    if episode_length is not None and episode_length < 1:
        raise ConfigError(f"episode_length must be >= 1, got {episode_length}")

    # Build one env per distinct id to read its spaces: this catches bad envs before training.
    shapes: dict[str, tuple[tuple[int, ...], tuple[int, ...]]] = {}
    for env_id in env_ids:
        if env_id in shapes:
            continue
        _check_env_id(env_id, episode_length)
        try:
            env = _make_gym_env(env_id, episode_length)
        except ValueError as err:  # raised by to_standard_spaces: unusable spaces
            raise ConfigError(f"tasks: {env_id!r}: {err}") from err
        except (gym.error.Error, ImportError) as err:  # e.g. a missing optional dependency
            raise ConfigError(f"tasks: cannot build {env_id!r}: {err}") from err
        shapes[env_id] = (env.observation_space.shape, env.action_space.shape)
        env.close()

    first_id = env_ids[0]
    for env_id in env_ids:
        if shapes[env_id] != shapes[first_id]:
            (obs_a, act_a), (obs_b, act_b) = shapes[first_id], shapes[env_id]
            raise ConfigError(
                f"tasks: all tasks must share observation and action shapes, but {first_id!r} "
                f"has obs {obs_a} / act {act_a} and {env_id!r} has obs {obs_b} / act {act_b}"
            )

    tasks = tuple(
        TaskSpec(
            name=env_id,
            make_env=functools.partial(_make_gym_env, env_id, episode_length),
            max_episode_steps=(
                episode_length
                if episode_length is not None
                else gym.envs.registry[env_id].max_episode_steps
            ),
        )
        for env_id in env_ids
    )
    obs_shape, act_shape = shapes[first_id]
    return Benchmark(
        name="gym:" + ",".join(env_ids),
        tasks=tasks,
        obs_dim=obs_shape[0],
        act_dim=act_shape[0],
        has_success=False,
    )
