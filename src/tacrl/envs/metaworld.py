"""Meta-World benchmarks (Continual World CW10/CW20, MW20, MT10) on the ``metaworld`` 3.x package.

Meta-World 3 ships only its v3 environments (MuJoCo 3, gymnasium API); the 3RL paper used v2, so
numbers obtained here are on v3 and not directly comparable with the paper's.

Every task is one Meta-World env, e.g. ``push-v3``: observation 39-d (18-d state, the previous
18-d state, the 3-d goal), action 4-d in ``[-1, 1]``, and ``info["success"]`` (a float, 0.0 or
1.0) at every step. Each task has 50 goal/object variations, Meta-World's own
``metaworld.MT1(task, seed=task_seed).train_tasks``; the env picks one of them at every reset.

Reproducibility. Meta-World draws new goals from the GLOBAL numpy RNG and ignores
``reset(seed=...)``. Here the goal variations are drawn once, by ``MT1`` under a fixed seed (it
seeds the global RNG for the draw and restores its state afterwards), and which variation an
episode uses is drawn from the env's own generator ``env.unwrapped.np_random``, which
``reset(seed=...)`` seeds. As the MuJoCo simulation itself is deterministic, an env is a
deterministic function of that generator's state and of the actions, whatever the global numpy
RNG does: saving ``env.unwrapped.np_random.bit_generator.state`` before a reset and restoring it
into a fresh env reproduces the episode exactly (tacrl's checkpoint resume relies on it).

Construction speed. Compiling a task's MuJoCo XML takes ~0.15 s; the compiled model is cached per
process and copied for each new env (~0.015 s per env), which matters for evaluation, which
builds ``tasks * episodes`` envs. The 50 goal variations of a task cost ~1 s to draw (50 resets),
once per task and process.
"""

from __future__ import annotations

import copy
import difflib
import functools
import re
import types
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import TimeLimit

from tacrl.envs.base import Benchmark, TaskSpec, to_standard_spaces
from tacrl.errors import ConfigError

OBS_DIM = 39
"""Length of a Meta-World observation: hand and objects now and one step before, goal."""

ACT_DIM = 4
"""Length of a Meta-World action: hand displacement (x, y, z) and gripper effort."""

NUM_GOAL_VARIATIONS = 50
"""Goal/object variations per task, as Meta-World's MT1 draws them."""

METAWORLD_MAX_PATH_LENGTH = 500
"""Meta-World's own horizon; its envs raise when stepped past it (here: past the episode length)."""

CW10: tuple[str, ...] = (
    "hammer-v3",
    "push-wall-v3",
    "faucet-close-v3",
    "push-back-v3",
    "stick-pull-v3",
    "handle-press-side-v3",
    "push-v3",
    "shelf-place-v3",
    "window-close-v3",
    "peg-unplug-side-v3",
)
"""Continual World's ten tasks, in Continual World's order."""

CW20: tuple[str, ...] = CW10 + CW10
"""CW10 twice in a row."""

MW20: tuple[str, ...] = (
    "assembly-v3",
    "basketball-v3",
    "bin-picking-v3",
    "box-close-v3",
    "button-press-topdown-v3",
    "button-press-topdown-wall-v3",
    "button-press-v3",
    "button-press-wall-v3",
    "coffee-button-v3",
    "coffee-pull-v3",
    "coffee-push-v3",
    "dial-turn-v3",
    "disassemble-v3",
    "door-close-v3",
    "door-lock-v3",
    "door-open-v3",
    "door-unlock-v3",
    "hand-insert-v3",
    "drawer-close-v3",
    "drawer-open-v3",
)
"""The first 20 MT50 tasks in Meta-World's order (the order of ``metaworld.MT50``)."""

MT10: tuple[str, ...] = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "window-close-v3",
)
"""Meta-World's MT10, in Meta-World's order."""

BENCHMARK_TASKS: dict[str, tuple[str, ...]] = {
    "cw10": CW10,
    "cw20": CW20,
    "mw20": MW20,
    "mt10": MT10,
}
"""The task sequence of each named Meta-World benchmark."""

DEFAULT_EPISODE_LENGTH: dict[str, int] = {
    "cw10": 200,
    "cw20": 200,
    "mw20": 500,
    "mt10": 500,
    "metaworld": METAWORLD_MAX_PATH_LENGTH,
}
"""Episode length of each benchmark (``metaworld``: a custom task list)."""

DEFAULT_STEPS_PER_TASK: dict[str, int] = {
    "cw10": 1_000_000,
    "cw20": 1_000_000,
    "mw20": 500_000,
    # MT10 is trained on all tasks together: the paper reports MTL-MH at 58% success after
    # 20M steps in total, i.e. 2M per task.
    "mt10": 2_000_000,
}
"""Training steps per task of each named benchmark (Continual World, the 3RL paper)."""

BENCHMARK_NAMES: tuple[str, ...] = (*BENCHMARK_TASKS, "metaworld")
"""The names :func:`make_metaworld_benchmark` accepts (``metaworld``: a custom task list)."""


def _import_metaworld() -> types.ModuleType:
    """The ``metaworld`` package, or a ConfigError that says how to install it."""
    try:
        import metaworld
    except ImportError as err:
        raise ConfigError(
            f"benchmark.name: Meta-World benchmarks need the metaworld package "
            f"(pip install 'metaworld>=3.0,<4'): {err}"
        ) from err
    return metaworld


def v3_task_names() -> tuple[str, ...]:
    """All Meta-World v3 task names (the 50 MT50 tasks), in Meta-World's order."""
    return tuple(_import_metaworld().env_dict.ALL_V3_ENVIRONMENTS)


def normalize_task_name(name: str) -> str:
    """``name`` as a Meta-World v3 task name: ``push`` and ``push-v3`` both give ``push-v3``.

    Raises:
        ConfigError: (field ``tasks``) not a v3 task; the message suggests close matches.
    """
    known = v3_task_names()
    full = name if name.endswith("-v3") else f"{name}-v3"
    if full in known:
        return full
    # "push-v2" -> look for "push-v3": Meta-World 3 has no other version.
    guess = re.sub(r"-v\d+$", "", name) + "-v3"
    close = difflib.get_close_matches(guess, known, n=3, cutoff=0.6)
    hint = f"; did you mean {', '.join(close)}?" if close else ""
    raise ConfigError(f"tasks: unknown Meta-World v3 task {name!r}{hint}")


# Compiled MuJoCo models by XML path. Only copies are handed out (envs modify their model).
_MODEL_CACHE: dict[str, Any] = {}


def _cached_initialize_simulation(env: Any) -> tuple[Any, Any]:
    """Gymnasium's ``MujocoEnv._initialize_simulation`` with the XML compiled once per process."""
    import mujoco

    model = _MODEL_CACHE.get(env.fullpath)
    if model is None:
        model = mujoco.MjModel.from_xml_path(env.fullpath)
        _MODEL_CACHE[env.fullpath] = model
    model = copy.copy(model)  # mj_copyModel: an independent, identical model
    # As gymnasium does: only grow the offscreen framebuffer.
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, env.width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, env.height)
    return model, mujoco.MjData(model)


def _new_env(task_name: str) -> Any:
    """A new raw Meta-World env of ``task_name``, built from the cached compiled model.

    The instance's ``_initialize_simulation`` is overridden only during ``__init__`` (the class
    stays Meta-World's own); the env is identical to ``cls()``, just ~10 times faster to build.
    """
    cls = _import_metaworld().env_dict.ALL_V3_ENVIRONMENTS[task_name]
    env = cls.__new__(cls)
    env._initialize_simulation = types.MethodType(_cached_initialize_simulation, env)
    try:
        cls.__init__(env)
    finally:
        env.__dict__.pop("_initialize_simulation", None)
    return env


@functools.cache
def goal_variations(task_name: str, task_seed: int) -> tuple[Any, ...]:
    """The 50 goal variations (``metaworld.Task``) of ``task_name`` under ``task_seed``.

    They are ``metaworld.MT1(task_name, seed=task_seed).train_tasks``: MT1 seeds the global numpy
    RNG for the draw and restores its state after, so the result depends on ``task_seed`` only
    and the global RNG is left as it was (not thread-safe against concurrent ``np.random`` use).
    Cached per process. A task's variations do not depend on the other tasks of a benchmark.
    """
    return tuple(_import_metaworld().MT1(task_name, seed=task_seed).train_tasks)


class GoalVariationWrapper(gym.Wrapper):
    """Picks one of a task's goal variations at every reset, from ``env.unwrapped.np_random``.

    ``reset(seed=s)`` seeds ``env.unwrapped.np_random`` with ``s`` (Meta-World ignores the seed);
    ``reset()`` continues that generator. The chosen index is ``info["goal_index"]`` of the reset
    and :attr:`goal_index`. The goal is observed (the last 3 observation components), and the
    observation space's goal bounds are Meta-World's goal space.
    """

    def __init__(self, env: gym.Env, variations: Sequence[Any]) -> None:
        super().__init__(env)
        if not variations:
            raise ValueError("at least one goal variation is required")
        self.variations = tuple(variations)
        self.goal_index: int | None = None
        base = env.unwrapped
        # A first task makes the env usable and goal-observable; Meta-World recomputes its
        # observation space then, but leaves the gymnasium attribute at the goal-hidden one.
        base.set_task(self.variations[0])
        base.observation_space = base.sawyer_observation_space
        self.observation_space = base.observation_space

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        base = self.env.unwrapped
        if seed is not None:
            gym.Env.reset(base, seed=seed)  # seeds base.np_random (and its recorded seed)
        self.goal_index = int(base.np_random.integers(len(self.variations)))
        base.set_task(self.variations[self.goal_index])
        obs, info = self.env.reset(options=options)
        return obs, {**info, "goal_index": self.goal_index}


def make_metaworld_env(task_name: str, episode_length: int, task_seed: int = 0) -> gym.Env:
    """A new standardized env of the Meta-World v3 task ``task_name`` (e.g. ``push-v3``).

    Float32 observations ``[39]``, actions ``[4]`` in ``[-1, 1]``, ``TimeLimit(episode_length)``;
    Meta-World's own horizon is set to the same length so that it never raises first. A goal
    variation of ``goal_variations(task_name, task_seed)`` is drawn at every reset.
    """
    task_name = normalize_task_name(task_name)
    if episode_length < 1:
        raise ConfigError(f"episode_length must be >= 1, got {episode_length}")
    base = _new_env(task_name)
    base.max_path_length = episode_length
    env = GoalVariationWrapper(base, goal_variations(task_name, task_seed))
    return TimeLimit(to_standard_spaces(env), max_episode_steps=episode_length)


def make_metaworld_benchmark(
    name: str,
    task_names: Sequence[str] | None = None,
    episode_length: int | None = None,
    seed: int = 0,
) -> Benchmark:
    """A Meta-World benchmark: ``cw10``, ``cw20``, ``mw20``, ``mt10`` or a custom ``metaworld`` one.

    Args:
        name: one of :data:`BENCHMARK_NAMES`.
        task_names: for ``metaworld`` only, the task sequence (``push`` or ``push-v3``; a task may
            appear more than once). The named benchmarks have fixed sequences.
        episode_length: the horizon; default :data:`DEFAULT_EPISODE_LENGTH` of ``name``.
        seed: the task seed: which 50 goal variations each task has (``MT1`` seed). Which
            variation an episode uses comes from the env's ``reset(seed=...)``.

    The task specs are cheap; the goal variations are drawn when a task's first env is built.

    Raises:
        ConfigError: unknown benchmark (``benchmark.name``); a custom list for a named benchmark,
            no list for ``metaworld`` or an unknown task (``tasks``); a bad ``episode_length``.
    """
    if name not in BENCHMARK_NAMES:
        close = difflib.get_close_matches(name, BENCHMARK_NAMES, n=3, cutoff=0.5)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise ConfigError(
            f"benchmark.name: unknown Meta-World benchmark {name!r} "
            f"(expected one of {', '.join(BENCHMARK_NAMES)}){hint}"
        )
    if isinstance(task_names, str):
        raise ConfigError(f"tasks: expected a list of task names, got the string {task_names!r}")
    if name == "metaworld":
        if not task_names:
            raise ConfigError("tasks: benchmark 'metaworld' needs a list of Meta-World task names")
        names = tuple(normalize_task_name(t) for t in task_names)
        bench_name = "metaworld:" + ",".join(names)
    else:
        if task_names:
            raise ConfigError(
                f"tasks: benchmark {name!r} has a fixed task list; "
                "use benchmark 'metaworld' for a custom one"
            )
        names = BENCHMARK_TASKS[name]
        v3_task_names()  # fails early, with an install hint, when metaworld is missing
        bench_name = name
    length = DEFAULT_EPISODE_LENGTH[name] if episode_length is None else episode_length
    if length < 1:
        raise ConfigError(f"episode_length must be >= 1, got {length}")
    tasks = tuple(
        TaskSpec(
            name=task,
            make_env=functools.partial(make_metaworld_env, task, length, seed),
            max_episode_steps=length,
        )
        for task in names
    )
    return Benchmark(
        name=bench_name, tasks=tasks, obs_dim=OBS_DIM, act_dim=ACT_DIM, has_success=True
    )
