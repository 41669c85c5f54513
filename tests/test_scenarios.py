"""Scenarios: the continual sequence and the multi-task round-robin."""

from __future__ import annotations

import itertools

import pytest

from tacrl.envs import make_quadratic_benchmark
from tacrl.scenarios import ContinualScenario, MultiTaskScenario, make_scenario


def _bench(num_tasks: int):
    return make_quadratic_benchmark(num_tasks, 1, seed=0, episode_length=5)


@pytest.mark.parametrize(
    ("total", "tasks"), [(100, 4), (10, 4), (7, 7), (1000, 3), (13, 5), (1, 1)]
)
def test_continual_splits_steps_equally(total: int, tasks: int) -> None:
    scenario = ContinualScenario(_bench(tasks), total)
    starts = scenario.boundaries
    assert len(starts) == tasks and starts[0] == 0
    lengths = [b - a for a, b in zip(starts, [*starts[1:], total], strict=True)]
    assert sum(lengths) == total
    assert all(n >= 1 for n in lengths)
    assert max(lengths) - min(lengths) <= 1  # as equal as integers allow
    if total % tasks == 0:
        assert starts == [i * (total // tasks) for i in range(tasks)]
    for i, start in enumerate(starts):
        assert scenario.task_of_step(start) == i
        if start > 0:
            assert scenario.task_of_step(start - 1) == i - 1
    assert scenario.task_of_step(total - 1) == tasks - 1
    assert scenario.boundaries is not scenario.boundaries  # callers get a copy


@pytest.mark.parametrize(("total", "tasks"), [(50, 4), (23, 6), (9, 9)])
def test_continual_task_at_is_non_decreasing_and_never_revisits(total: int, tasks: int) -> None:
    scenario = ContinualScenario(_bench(tasks), total)
    assert scenario.continual
    # Replay the runner's calls: episodes of 5 steps, the running episode's task as `current`.
    seq, current, episode = [], None, 0
    for step in range(total):
        task = scenario.task_at(step, episode, current)
        if current is not None and task != current:
            current = None  # a switch cuts the episode
        if current is None:
            task = scenario.task_at(step, episode, None)
            episode += 1
        current = task
        seq.append(task)
        if (step + 1) % 5 == 0:
            current = None
    assert seq == sorted(seq)
    assert all(b - a in (0, 1) for a, b in itertools.pairwise(seq))
    runs = [t for i, t in enumerate(seq) if i == 0 or seq[i - 1] != t]
    assert runs == list(range(tasks))  # every task once, in order, never revisited


def test_continual_needs_at_least_one_step_per_task() -> None:
    with pytest.raises(ValueError, match="total_steps"):
        ContinualScenario(_bench(5), 4)


def test_multitask_round_robin_by_episode_never_switching_within_one() -> None:
    tasks, ep_len = 3, 5
    scenario = MultiTaskScenario(_bench(tasks), 200)
    assert not scenario.continual
    assert scenario.boundaries == []
    episode_tasks: list[int] = []
    current = None
    episodes_started = 0
    for step in range(ep_len * 11):
        task = scenario.task_at(step, episodes_started, current)
        if current is not None:
            assert task == current  # never switches within an episode
        else:
            episode_tasks.append(task)
            episodes_started += 1
        current = task
        if (step + 1) % ep_len == 0:
            current = None
    assert episode_tasks == [k % tasks for k in range(11)]
    # The task of an episode depends only on its index, not on the step.
    assert scenario.task_at(7, 4, None) == scenario.task_at(190, 4, None) == 1


def test_make_scenario_picks_by_strategy() -> None:
    bench = _bench(3)
    assert isinstance(make_scenario("mtl", bench, 30), MultiTaskScenario)
    for name in ("er", "finetuning"):
        scenario = make_scenario(name, bench, 30)
        assert isinstance(scenario, ContinualScenario)
        assert scenario.boundaries == [0, 10, 20]
