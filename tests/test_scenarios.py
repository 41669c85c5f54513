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


@pytest.mark.parametrize(("total", "tasks"), [(50, 4), (23, 6), (9, 9), (40, 4)])
@pytest.mark.parametrize("episode_length", [5, 10])
def test_continual_switches_exactly_at_boundaries(
    total: int, tasks: int, episode_length: int
) -> None:
    """Replay the runner's use: a switch (whether or not an episode ends there) cuts the
    running episode; new episodes take the scenario's task. (40, 4) with episodes of 5 and 10
    puts every boundary on an episode end."""
    scenario = ContinualScenario(_bench(tasks), total)
    assert scenario.continual
    assert scenario.switch_at(0) is None
    switches = [(step, scenario.switch_at(step)) for step in range(total)]
    switches = [(step, task) for step, task in switches if task is not None]
    assert switches == [(b, i) for i, b in enumerate(scenario.boundaries) if i > 0]
    seq, current, episode, length = [], None, 0, 0
    for step in range(total):
        if scenario.switch_at(step) is not None:
            current = None
        if current is None:
            current, length = scenario.task_for_new_episode(step, episode), 0
            episode += 1
        seq.append(current)
        length += 1
        if length == episode_length:
            current = None
    assert seq == [scenario.task_of_step(step) for step in range(total)]
    assert all(b - a in (0, 1) for a, b in itertools.pairwise(seq))
    runs = [t for i, t in enumerate(seq) if i == 0 or seq[i - 1] != t]
    assert runs == list(range(tasks))  # every task once, in order, never revisited


def test_continual_needs_at_least_one_step_per_task() -> None:
    with pytest.raises(ValueError, match="total_steps"):
        ContinualScenario(_bench(5), 4)


def test_multitask_round_robin_by_episode_never_switching() -> None:
    tasks = 3
    scenario = MultiTaskScenario(_bench(tasks), 200)
    assert not scenario.continual
    assert scenario.boundaries == []
    assert all(scenario.switch_at(step) is None for step in range(200))
    assert [scenario.task_for_new_episode(5 * k, k) for k in range(11)] == [
        k % tasks for k in range(11)
    ]
    # The task of an episode depends only on its index, not on the step.
    assert scenario.task_for_new_episode(7, 4) == scenario.task_for_new_episode(190, 4) == 1


def test_make_scenario_picks_by_strategy() -> None:
    bench = _bench(3)
    assert isinstance(make_scenario("mtl", bench, 30), MultiTaskScenario)
    for name in ("er", "finetuning"):
        scenario = make_scenario(name, bench, 30)
        assert isinstance(scenario, ContinualScenario)
        assert scenario.boundaries == [0, 10, 20]
