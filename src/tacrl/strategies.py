"""Continual-learning strategies: what is kept, what is replayed, which network acts.

A strategy is a few hooks called by the runner:

- ``on_task_start(task)``: the scenario moved to a new task (continual runs only);
- ``store(transition)``: keep one environment step;
- ``sample_batch(batch_size)``: the training batch for the next SAC update;
- ``agent`` / ``agent_for_task(task)``: the agent that trains now / that is evaluated on a task.

Strategies know about tasks only through what the runner passes them. A strategy with
``uses_boundaries`` is told of every task switch (``on_task_start``) and gets the task index with
each transition (ER's buffers need it to balance old tasks). Any other strategy gets neither:
its hooks are never called, its transitions carry ``task=None``, and it is evaluated through
``agent`` alone; it still gets the task index when its model needs it (a task-aware MTL model).
Whether the *networks* see the task ID is the model's business, enforced by ``include_task``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from tacrl.agents.sac import SAC
from tacrl.batch import Batch
from tacrl.buffers import ReplayDraws, ReplayStore, Transition
from tacrl.config import StrategyConfig


class Strategy:
    """Base class: one agent, one replay store, uniform sampling."""

    name = "base"
    uses_boundaries = False
    """Whether the strategy must be told of task switches (and the task of each transition)."""

    def __init__(
        self,
        config: StrategyConfig,
        make_agent: Callable[[], SAC],
        num_tasks: int,
        obs_dim: int,
        act_dim: int,
        device: torch.device,
        generator: torch.Generator,
    ) -> None:
        self.config = config
        self.make_agent = make_agent
        self.num_tasks = num_tasks
        self.agent = make_agent()
        self.generator = generator
        self.history_length = self.agent.model.history_length if self.agent.uses_history else None
        self.include_task = self.agent.uses_task_id
        self.store_ = ReplayStore(config.buffer_size, obs_dim, act_dim, device)

    # The step at which the training agent started learning: warm-up and burn-in count from it.
    agent_started_at = 0

    @property
    def receives_task(self) -> bool:
        """Whether the runner gives this strategy the task index of its transitions."""
        return self.uses_boundaries or self.include_task

    def on_task_start(self, task: int, step: int) -> None:
        """Called when the scenario switches to ``task`` at ``step`` (not for the first task),
        only if :attr:`uses_boundaries`."""

    def agent_for_task(self, task: int) -> SAC:
        """The agent evaluated on ``task``."""
        return self.agent

    def store(self, transition: Transition) -> None:
        self.store_.add(transition)

    def num_stored(self) -> int:
        return len(self.store_)

    def sample_batch(self, batch_size: int) -> Batch:
        """The next training batch: the rows of :meth:`draw_rows`, gathered."""
        return self.draw_rows(batch_size).batch()

    def draw_rows(self, batch_size: int) -> ReplayDraws:
        """Which stored rows make the next batch of ``batch_size`` (drawn with the strategy's
        generator); uniform over the store here."""
        return self._draws([(self.store_, self.store_.sample_rows(batch_size, self.generator))])

    def _draws(self, parts: list[tuple[ReplayStore, torch.Tensor]]) -> ReplayDraws:
        return ReplayDraws(parts, self.history_length, self.include_task)

    def checkpoint_bytes(self) -> int:
        """Upper bound of the bytes a checkpoint of this strategy's replay data takes."""
        return self.store_.nbytes()

    def state_dict(self) -> dict:
        return {"agent": self.agent.state_dict(), "store": self.store_.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.agent.load_state_dict(state["agent"])
        self.store_.load_state_dict(state["store"])


class FineTuning(Strategy):
    """Trains on the current task only: the buffer is emptied at every task switch."""

    name = "finetuning"
    uses_boundaries = True

    def on_task_start(self, task: int, step: int) -> None:
        self.store_.clear()


class MultiTask(Strategy):
    """All tasks are collected round-robin into one buffer and sampled uniformly (MTL)."""

    name = "mtl"


class ExperienceReplay(Strategy):
    """Experience replay with a replay cap ``beta`` (Algorithm 1 of the paper).

    Two stores: the current task's and the old tasks'. With ``n`` tasks seen so far, each batch
    draws a share ``min((n-1)/n, beta)`` from the old store and the rest from the current one:
    ``beta = 1`` replays uniformly over all data, ``beta = 0.8`` spends at least 20% of every
    batch on the current task. The expected old count ``b * share`` is rounded stochastically so
    the share is exact on average for any batch size. At a task switch the current store moves
    into the old one, which keeps at most ``buffer_size`` rows by balanced FIFO eviction.
    """

    name = "er"
    uses_boundaries = True

    def __init__(self, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        super().__init__(*args, **kwargs)
        self.old_store = ReplayStore(
            self.config.buffer_size,
            self.store_.obs.shape[1],
            self.store_.action.shape[1],
            self.store_.device,
        )
        self.tasks_seen = 1

    def on_task_start(self, task: int, step: int) -> None:
        self.old_store.absorb(self.store_)
        self.store_.clear()
        self.tasks_seen += 1

    def num_stored(self) -> int:
        return len(self.store_) + len(self.old_store)

    def old_share(self) -> float:
        """Fraction of each batch drawn from old tasks: ``min((n-1)/n, beta)``."""
        if len(self.old_store) == 0:
            return 0.0
        n = self.tasks_seen
        return min((n - 1) / n, self.config.replay_cap)

    def draw_rows(self, batch_size: int) -> ReplayDraws:
        expected_old = batch_size * self.old_share()
        n_old = math.floor(expected_old)
        if torch.rand((), generator=self.generator).item() < expected_old - n_old:
            n_old += 1
        if len(self.store_) == 0:  # right after a switch, before the first new step is stored
            n_old = batch_size
        parts = []
        if n_old < batch_size:
            parts.append((self.store_, self.store_.sample_rows(batch_size - n_old, self.generator)))
        if n_old > 0:
            parts.append((self.old_store, self.old_store.sample_rows(n_old, self.generator)))
        return self._draws(parts)

    def checkpoint_bytes(self) -> int:
        return self.store_.nbytes() + self.old_store.nbytes()

    def state_dict(self) -> dict:
        state = super().state_dict()
        state.update(old_store=self.old_store.state_dict(), tasks_seen=self.tasks_seen)
        return state

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.old_store.load_state_dict(state["old_store"])
        self.tasks_seen = int(state["tasks_seen"])


class Independent(Strategy):
    """A separate agent per task, each trained from scratch on its task only (no transfer).

    All agents exist from the start, so every task is evaluated with its own network: before
    its task begins, with its initial parameters; afterwards, with what it learned. Each agent
    gets its own warm-up and burn-in from the start of its task, and its own (emptied) buffer.
    The per-task curves of this strategy are the reference of forward transfer.
    """

    name = "independent"
    uses_boundaries = True

    def __init__(self, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        super().__init__(*args, **kwargs)
        self.agents = [self.agent] + [self.make_agent() for _ in range(self.num_tasks - 1)]
        self.current_task = 0

    def on_task_start(self, task: int, step: int) -> None:
        self.store_.clear()
        self.current_task = task
        self.agent = self.agents[task]
        self.agent_started_at = step

    def agent_for_task(self, task: int) -> SAC:
        return self.agents[task]

    def state_dict(self) -> dict:
        return {
            "agents": [agent.state_dict() for agent in self.agents],
            "store": self.store_.state_dict(),
            "current_task": self.current_task,
            "agent_started_at": self.agent_started_at,
        }

    def load_state_dict(self, state: dict) -> None:
        for agent, agent_state in zip(self.agents, state["agents"], strict=True):
            agent.load_state_dict(agent_state)
        self.store_.load_state_dict(state["store"])
        self.current_task = int(state["current_task"])
        self.agent = self.agents[self.current_task]
        self.agent_started_at = int(state["agent_started_at"])


class TaskAgnosticReplay(Strategy):
    """Experience replay without task boundaries: recency oversampling over one store (ER-TA).

    The paper's ER keeps a current-task and an old-task store, which needs the boundaries. Here
    one store keeps everything (FIFO by whole episodes when full) and each batch draws a share
    ``1 - beta`` from the ``recent_steps`` most recently collected transitions and the rest
    uniformly from all kept data (which holds the recent ones too): so at least ``1 - beta`` of
    every batch is recent, as ER spends at least ``1 - beta`` on the current task. The recent
    count ``b * (1 - beta)`` is rounded stochastically, so the share is exact in expectation for
    any batch size. The window is set in steps, never from the task length, which a
    task-agnostic agent does not know. The runner never tells this strategy of a task switch and
    never gives it the task of a transition (``uses_boundaries`` is False).
    """

    name = "er-ta"

    def draw_rows(self, batch_size: int) -> ReplayDraws:
        expected_recent = batch_size * (1.0 - self.config.replay_cap)
        n_recent = math.floor(expected_recent)
        if torch.rand((), generator=self.generator).item() < expected_recent - n_recent:
            n_recent += 1
        parts = []
        store = self.store_
        if n_recent > 0:
            recent = store.sample_recent_rows(n_recent, self.config.recent_steps, self.generator)
            parts.append((store, recent))
        if n_recent < batch_size:
            parts.append((store, store.sample_rows(batch_size - n_recent, self.generator)))
        return self._draws(parts)


STRATEGIES: dict[str, type[Strategy]] = {
    cls.name: cls
    for cls in (FineTuning, ExperienceReplay, MultiTask, Independent, TaskAgnosticReplay)
}
