"""Task sequences: which task is live at each step.

- :class:`ContinualScenario`: the tasks in order, the step budget split equally, never revisited.
  A task switch cuts the running episode (it ends truncated, and the next one starts on the new
  task). Whether the agent is told the task is the model's business, not the scenario's.
- :class:`MultiTaskScenario`: every task available all the time; episodes cycle round-robin
  over the tasks (one episode each), a stationary mixture.
"""

from __future__ import annotations

import bisect

from tacrl.envs.base import Benchmark


class Scenario:
    """Base class. ``task_for_episode`` picks the task of a new episode; ``switch_at`` says
    whether a task switch happens at ``step`` (cutting the episode)."""

    continual = False

    def __init__(self, benchmark: Benchmark, total_steps: int) -> None:
        self.benchmark = benchmark
        self.total_steps = total_steps
        self.num_tasks = benchmark.num_tasks

    def task_at(self, step: int, episode_index: int, current: int | None) -> int:
        """The task that must be live at ``step`` given the task of the running episode."""
        raise NotImplementedError

    @property
    def boundaries(self) -> list[int]:
        """First step of each task in a continual run (empty for multi-task)."""
        return []


class ContinualScenario(Scenario):
    """Task ``i`` is live for steps ``[boundaries[i], boundaries[i+1])``."""

    continual = True

    def __init__(self, benchmark: Benchmark, total_steps: int) -> None:
        super().__init__(benchmark, total_steps)
        if total_steps < self.num_tasks:
            raise ValueError("total_steps must be >= the number of tasks")
        self._starts = [i * total_steps // self.num_tasks for i in range(self.num_tasks)]

    @property
    def boundaries(self) -> list[int]:
        return list(self._starts)

    def task_of_step(self, step: int) -> int:
        return bisect.bisect_right(self._starts, step) - 1

    def task_at(self, step: int, episode_index: int, current: int | None) -> int:
        return self.task_of_step(step)


class MultiTaskScenario(Scenario):
    """Episode ``k`` runs on task ``k mod K``; the task never changes within an episode."""

    def task_at(self, step: int, episode_index: int, current: int | None) -> int:
        if current is not None:
            return current
        return episode_index % self.num_tasks


def make_scenario(strategy: str, benchmark: Benchmark, total_steps: int) -> Scenario:
    """Multi-task strategies train on the stationary mixture; all others on the sequence."""
    if strategy == "mtl":
        return MultiTaskScenario(benchmark, total_steps)
    return ContinualScenario(benchmark, total_steps)
