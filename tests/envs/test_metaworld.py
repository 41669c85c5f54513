"""Meta-World benchmarks: task lists, horizons, spaces, reproducible goals, exact replay."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

pytest.importorskip("metaworld")

import metaworld

from tacrl.envs.metaworld import (
    BENCHMARK_TASKS,
    CW10,
    CW20,
    DEFAULT_EPISODE_LENGTH,
    DEFAULT_STEPS_PER_TASK,
    MT10,
    MW20,
    NUM_GOAL_VARIATIONS,
    _new_env,
    goal_variations,
    make_metaworld_benchmark,
    make_metaworld_env,
    normalize_task_name,
    v3_task_names,
)
from tacrl.errors import ConfigError

TASK = "push-v3"


def _rollout(env, actions, seed=None):
    """Observations, rewards and successes of one reset then ``actions``."""
    obs, info = env.reset(seed=seed)
    observations, rewards, successes = [obs], [], []
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        observations.append(obs)
        rewards.append(reward)
        successes.append(info["success"])
        if terminated or truncated:
            break
    return np.stack(observations), np.array(rewards), np.array(successes)


def _goals(env, seed, resets):
    """The goal index and observed goal of ``resets`` resets, the first seeded with ``seed``."""
    out = []
    for i in range(resets):
        obs, info = env.reset(seed=seed if i == 0 else None)
        out.append((info["goal_index"], tuple(obs[-3:])))
    return out


def _restore_rng(env, state):
    """Put ``state`` into ``env.unwrapped.np_random`` exactly as tacrl's runner does."""
    rng = np.random.Generator(getattr(np.random, state["bit_generator"])())
    rng.bit_generator.state = state
    env.unwrapped.np_random = rng


def test_task_lists_and_order():
    assert CW10 == (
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
    assert CW20 == CW10 + CW10
    # MW20 is the first 20 tasks of Meta-World's own MT50 order; MT10 is Meta-World's MT10.
    assert list(MW20) == list(metaworld.env_dict.MT50_V3)[:20]
    assert MW20[0] == "assembly-v3" and MW20[-1] == "drawer-open-v3"
    assert list(MT10) == list(metaworld.env_dict.MT10_V3)
    known = set(v3_task_names())
    assert len(known) == 50
    for names in BENCHMARK_TASKS.values():
        assert set(names) <= known
    for name, names in BENCHMARK_TASKS.items():
        bench = make_metaworld_benchmark(name)
        assert tuple(t.name for t in bench.tasks) == names
        assert (bench.obs_dim, bench.act_dim, bench.has_success) == (39, 4, True)
    assert DEFAULT_STEPS_PER_TASK["cw10"] == 1_000_000
    assert DEFAULT_STEPS_PER_TASK["mw20"] == 500_000


def test_default_horizons():
    for name, length in [("cw10", 200), ("cw20", 200), ("mw20", 500), ("mt10", 500)]:
        assert DEFAULT_EPISODE_LENGTH[name] == length
        bench = make_metaworld_benchmark(name)
        assert {t.max_episode_steps for t in bench.tasks} == {length}
    bench = make_metaworld_benchmark("metaworld", ["push"], episode_length=50)
    assert bench.tasks[0].max_episode_steps == 50


@pytest.mark.parametrize("length", [200, 500, 600])
def test_time_limit_truncates_at_the_horizon(length):
    env = make_metaworld_env(TASK, length)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    for step in range(1, length + 1):
        _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        assert not terminated
        assert truncated == (step == length)
    # Properly reset: a whole new episode runs, Meta-World's own limit does not raise.
    env.reset()
    for _ in range(3):
        env.step(np.zeros(4, dtype=np.float32))


def test_spaces_and_success_key():
    env = make_metaworld_env(TASK, 200)
    assert env.observation_space.shape == (39,)
    assert env.observation_space.dtype == np.float32
    assert env.action_space.shape == (4,)
    assert env.action_space.dtype == np.float32
    assert np.all(env.action_space.low == -1.0) and np.all(env.action_space.high == 1.0)
    obs, _ = env.reset(seed=1)
    assert obs.shape == (39,) and obs.dtype == np.float32
    # The goal is observed and within the declared goal bounds.
    space = env.observation_space
    assert np.any(obs[-3:] != 0.0)
    assert np.all(space.low[-3:] <= obs[-3:]) and np.all(obs[-3:] <= space.high[-3:])
    obs, reward, _, _, info = env.step(env.action_space.sample())
    assert obs.shape == (39,) and obs.dtype == np.float32
    assert np.isfinite(reward)
    assert "success" in info and info["success"] in (0.0, 1.0)


def test_goal_variations_are_metaworld_mt1_and_leave_global_rng_alone():
    np.random.seed(123)
    before = np.random.get_state()
    variations = goal_variations(TASK, 987)  # a task seed no other test uses: not cached yet
    after = np.random.get_state()
    assert np.array_equal(after[1], before[1]) and after[2:] == before[2:]
    assert len(variations) == NUM_GOAL_VARIATIONS
    assert all(v.env_name == TASK for v in variations)
    assert variations is goal_variations(TASK, 987)  # cached
    # The same as Meta-World's own MT1 under that seed; another seed gives other goals.
    assert [v.data for v in variations] == [
        v.data for v in metaworld.MT1(TASK, seed=987).train_tasks
    ]
    assert variations[0].data != goal_variations(TASK, 0)[0].data


def test_goal_sequence_is_reproducible_and_independent_of_global_rng():
    env_a, env_b = make_metaworld_env(TASK, 200), make_metaworld_env(TASK, 200)
    np.random.seed(0)
    goals_a = _goals(env_a, seed=5, resets=6)
    np.random.seed(999)  # the global RNG must not matter
    np.random.random(17)
    goals_b = _goals(env_b, seed=5, resets=6)
    assert goals_a == goals_b
    goals_c = _goals(env_b, seed=6, resets=6)
    assert [g[0] for g in goals_c] != [g[0] for g in goals_a]
    assert len({g[1] for g in goals_a + goals_c}) > 1  # goals do change between resets
    # Same seed again on a used env: same sequence.
    assert _goals(env_a, seed=5, resets=6) == goals_a


def test_episode_replays_exactly_from_the_saved_env_rng():
    """tacrl's resume: restore ``unwrapped.np_random`` in a fresh env, reset, replay actions."""
    rng = np.random.default_rng(42)
    actions = rng.uniform(-1, 1, (40, 4)).astype(np.float32)
    env = make_metaworld_env(TASK, 200)
    # Some history first: a full episode and one cut short, as a task switch does.
    _rollout(env, rng.uniform(-1, 1, (200, 4)).astype(np.float32), seed=3)
    _rollout(env, rng.uniform(-1, 1, (25, 4)).astype(np.float32))
    state = env.unwrapped.np_random.bit_generator.state
    expected = _rollout(env, actions)

    np.random.seed(7)  # a different global RNG state must not matter
    fresh = make_metaworld_env(TASK, 200)
    _restore_rng(fresh, state)
    replayed = _rollout(fresh, actions)
    for a, b in zip(expected, replayed, strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    # And the generators agree afterwards, so the following episodes match too.
    assert (
        fresh.unwrapped.np_random.bit_generator.state == env.unwrapped.np_random.bit_generator.state
    )


def test_cached_model_env_matches_a_plain_metaworld_env():
    actions = np.random.default_rng(1).uniform(-1, 1, (60, 4)).astype(np.float32)
    variation = goal_variations(TASK, 0)[7]
    outputs = []
    for env in (metaworld.env_dict.ALL_V3_ENVIRONMENTS[TASK](), _new_env(TASK)):
        env.set_task(variation)
        obs, _ = env.reset()
        outputs.append(np.stack([obs] + [env.step(a)[0] for a in actions]))
    assert np.array_equal(outputs[0], outputs[1])


def test_task_names_with_or_without_suffix():
    assert normalize_task_name("push") == "push-v3"
    assert normalize_task_name("push-v3") == "push-v3"
    bench = make_metaworld_benchmark("metaworld", ["push", "reach-v3", "push"])
    assert [t.name for t in bench.tasks] == ["push-v3", "reach-v3", "push-v3"]
    assert bench.name == "metaworld:push-v3,reach-v3,push-v3"
    assert DEFAULT_EPISODE_LENGTH["metaworld"] == 500
    assert bench.tasks[0].max_episode_steps == 500


@pytest.mark.parametrize(
    ("task", "suggestion"), [("psh-v3", "push-v3"), ("push-v2", "push-v3"), ("hamer", "hammer-v3")]
)
def test_unknown_task_name_is_a_one_line_config_error(task, suggestion):
    with pytest.raises(ConfigError) as excinfo:
        make_metaworld_benchmark("metaworld", ["reach", task])
    message = str(excinfo.value)
    assert message.startswith("tasks:")
    assert task in message and suggestion in message
    assert "\n" not in message


def test_invalid_benchmark_arguments():
    with pytest.raises(ConfigError, match=r"^benchmark\.name:.*cw10"):
        make_metaworld_benchmark("cw11")
    with pytest.raises(ConfigError, match=r"^tasks:"):
        make_metaworld_benchmark("metaworld")
    with pytest.raises(ConfigError, match=r"^tasks:"):
        make_metaworld_benchmark("metaworld", "push-v3")
    with pytest.raises(ConfigError, match=r"^tasks:.*fixed"):
        make_metaworld_benchmark("cw10", ["push"])
    with pytest.raises(ConfigError, match="episode_length"):
        make_metaworld_benchmark("cw10", episode_length=0)


def test_task_factories_pickle_and_make_new_envs():
    bench = make_metaworld_benchmark("metaworld", [TASK], episode_length=20)
    make_env = pickle.loads(pickle.dumps(bench.tasks[0].make_env))
    env_a, env_b = make_env(), bench.tasks[0].make_env()
    assert env_a is not env_b and env_a.unwrapped is not env_b.unwrapped
    assert env_a.unwrapped.model is not env_b.unwrapped.model
    obs_a, _ = env_a.reset(seed=0)
    obs_b, _ = env_b.reset(seed=0)
    assert np.array_equal(obs_a, obs_b)


@pytest.mark.slow
@pytest.mark.parametrize("task", sorted(set(CW10 + MW20 + MT10)))
def test_every_benchmark_task_is_standard_and_replays_exactly(task):
    actions = np.random.default_rng(0).uniform(-1, 1, (30, 4)).astype(np.float32)
    env = make_metaworld_env(task, 200)
    assert env.observation_space.shape == (39,) and env.action_space.shape == (4,)
    _rollout(env, actions, seed=11)
    state = env.unwrapped.np_random.bit_generator.state
    expected = _rollout(env, actions)
    fresh = make_metaworld_env(task, 200)
    _restore_rng(fresh, state)
    replayed = _rollout(fresh, actions)
    assert expected[0].dtype == np.float32 and expected[0].shape[1] == 39
    for a, b in zip(expected, replayed, strict=True):
        assert np.array_equal(a, b)


def test_tacrl_evaluator_reports_success_rates():
    torch = pytest.importorskip("torch")
    from tacrl.evaluation import Evaluator, UniformRandomPolicy

    bench = make_metaworld_benchmark("metaworld", [TASK, TASK], episode_length=20)
    evaluator = Evaluator(bench, episodes=2, seed=0, device=torch.device("cpu"))
    policy = UniformRandomPolicy(bench.act_dim)
    results = evaluator.evaluate(lambda task: policy)
    assert len(results) == 2
    assert all(r.success is not None and 0.0 <= r.success <= 1.0 for r in results)
