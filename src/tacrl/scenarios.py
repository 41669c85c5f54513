"""Task sequences: which task is live at each step, and the one place that says when it changes.

- :class:`ContinualScenario`: the tasks in order, the step budget split equally, never revisited.
  :meth:`Scenario.switch_at` names the task that starts at a boundary step; the runner cuts the
  running episode there (if one is running) and tells the strategy, whether or not an episode
  ends on the boundary. Whether the agent is told the task is the model's business.
- :class:`MultiTaskScenario`: every task available all the time; episodes cycle round-robin
  over the tasks (one episode each), a stationary mixture. It never switches.
"""

from __future__ import annotations

import bisect

from tacrl.envs.base import Benchmark


class Scenario:
    """Base class. :meth:`switch_at` says whether a new task starts at a step (the only source
    of task switches); :meth:`task_for_new_episode` picks the task of an episode that starts."""

    continual = False

    def __init__(self, benchmark: Benchmark, total_steps: int) -> None:
        self.benchmark = benchmark
        self.total_steps = total_steps
        self.num_tasks = benchmark.num_tasks

    def switch_at(self, step: int) -> int | None:
        """The task that starts at ``step`` if a task switch happens there, else None.

        Never a switch at step 0 (the first task starts without one) nor in a multi-task run.
        """
        return None

    def task_for_new_episode(self, step: int, episode_index: int) -> int:
        """The task of the episode number ``episode_index`` starting at ``step``."""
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
        # total_steps >= num_tasks makes the starts strictly increasing: one task per start.
        self._switches = {start: task for task, start in enumerate(self._starts) if task > 0}

    @property
    def boundaries(self) -> list[int]:
        return list(self._starts)

    def task_of_step(self, step: int) -> int:
        return bisect.bisect_right(self._starts, step) - 1

    def switch_at(self, step: int) -> int | None:
        return self._switches.get(step)

    def task_for_new_episode(self, step: int, episode_index: int) -> int:
        return self.task_of_step(step)


class MultiTaskScenario(Scenario):
    """Episode ``k`` runs on task ``k mod K``; the task never changes within an episode."""

    def task_for_new_episode(self, step: int, episode_index: int) -> int:
        return episode_index % self.num_tasks


def make_scenario(strategy: str, benchmark: Benchmark, total_steps: int) -> Scenario:
    """Multi-task strategies train on the stationary mixture; all others on the sequence."""
    if strategy == "mtl":
        return MultiTaskScenario(benchmark, total_steps)
    return ContinualScenario(benchmark, total_steps)
