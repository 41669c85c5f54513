"""Episode-aware replay storage.

A :class:`ReplayStore` is a fixed-capacity ring of transitions held as tensors on the agent's
device. Every row records its episode id (unique over the run), its step within the episode and
its task, so that

- history windows are gathered for any sampled row without crossing an episode start
  (:meth:`ReplayStore.gather`, the training side of :mod:`tacrl.models.history`), and
- whole episodes can be moved and evicted task by task (:meth:`ReplayStore.absorb`, the
  "balanced FIFO" used by experience replay when its old-task store is full).

Eviction always removes whole episodes, both when the ring is full and in ``absorb``: a row is
kept only with every earlier step of its episode that its window could reach, so a training
window is exactly the window the agent saw when it acted. The one exception is an episode
longer than the store itself, which can only be kept in part (its newest rows); the first
``h - 1`` kept rows of such an episode then have windows zero-padded where acting saw data.
"""

from __future__ import annotations

import heapq
from collections import deque
from dataclasses import dataclass

import torch
from torch import Tensor

from tacrl.batch import Batch
from tacrl.models.history import make_tuples

UNKNOWN_TASK = -1
"""The ``task`` column of rows whose task was not given to the strategy."""

_FIELDS = (
    "obs",
    "action",
    "reward",
    "next_obs",
    "terminated",
    "task",
    "episode",
    "step",
    "prev_action",
    "prev_reward",
)


@dataclass
class Transition:
    """One environment step, as stored. ``prev_*`` are a_{t-1}, r_{t-1} (0 at an episode start)."""

    obs: Tensor  # [O]
    action: Tensor  # [A]
    reward: float
    next_obs: Tensor  # [O]
    terminated: bool
    task: int | None  # None: the strategy is not told the task (stored as UNKNOWN_TASK)
    episode: int
    step: int
    prev_action: Tensor  # [A]
    prev_reward: float


class ReplayStore:
    """A ring buffer of at most ``capacity`` transitions that evicts whole episodes, oldest first.

    The stored rows are the ring positions ``tail, tail + 1, ..., pos - 1`` (mod ``capacity``),
    ``size`` of them. When a row arrives at a full store, the oldest *episode* is dropped as a
    whole (its rows become free), so between ``capacity - L + 1`` and ``capacity`` rows are
    kept with episodes of length ``L``.
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, device: torch.device) -> None:
        self.capacity = capacity
        self.device = device
        self.obs = torch.zeros(capacity, obs_dim, device=device)
        self.action = torch.zeros(capacity, act_dim, device=device)
        self.reward = torch.zeros(capacity, device=device)
        self.next_obs = torch.zeros(capacity, obs_dim, device=device)
        self.terminated = torch.zeros(capacity, device=device)
        self.task = torch.zeros(capacity, dtype=torch.long, device=device)
        # -1 marks rows never written, so they never match a real episode in a window.
        self.episode = torch.full((capacity,), -1, dtype=torch.long, device=device)
        self.step = torch.zeros(capacity, dtype=torch.long, device=device)
        self.prev_action = torch.zeros(capacity, act_dim, device=device)
        self.prev_reward = torch.zeros(capacity, device=device)
        self.size = 0
        self.pos = 0  # next row to write
        self.tail = 0  # oldest stored row

    def __len__(self) -> int:
        return self.size

    def add(self, t: Transition) -> None:
        """Write one transition; a full store first drops its oldest episode."""
        if self.size == self.capacity:
            self._evict_oldest_episode()
        i = self.pos
        self.obs[i] = t.obs
        self.action[i] = t.action
        self.reward[i] = t.reward
        self.next_obs[i] = t.next_obs
        self.terminated[i] = float(t.terminated)
        self.task[i] = UNKNOWN_TASK if t.task is None else t.task
        self.episode[i] = t.episode
        self.step[i] = t.step
        self.prev_action[i] = t.prev_action
        self.prev_reward[i] = t.prev_reward
        self.pos = (i + 1) % self.capacity
        self.size += 1

    def _evict_oldest_episode(self) -> None:
        """Free the rows of the oldest stored episode (all of it, see the module docstring);
        if it is the only episode stored (longer than the store), only its oldest row."""
        length = self._oldest_episode_length()
        if length == self.size:
            length = 1
        freed = (self.tail + torch.arange(length, device=self.device)) % self.capacity
        self.episode[freed] = -1
        self.tail = (self.tail + length) % self.capacity
        self.size -= length

    def _oldest_episode_length(self) -> int:
        """Stored rows of the oldest episode (episodes are contiguous in ring order)."""
        oldest = self.episode[self.tail]
        counted, chunk = 0, 1024
        while counted < self.size:
            n = min(chunk, self.size - counted)
            rows = (self.tail + counted + torch.arange(n, device=self.device)) % self.capacity
            other = torch.nonzero(self.episode[rows] != oldest)
            if other.numel():
                return counted + int(other[0])
            counted, chunk = counted + n, chunk * 2
        return self.size

    def clear(self) -> None:
        self.episode.fill_(-1)
        self.size = 0
        self.pos = 0
        self.tail = 0

    def sample_rows(self, n: int, generator: torch.Generator) -> Tensor:
        """``n`` (physical) row indices drawn uniformly, with replacement, from the stored rows."""
        if self.size == 0:
            raise RuntimeError("cannot sample from an empty replay store")
        draw = torch.randint(0, self.size, (n,), generator=generator, device=generator.device)
        draw = draw.to(self.device)
        return draw if self.tail == 0 else (draw + self.tail) % self.capacity

    def sample_recent_rows(self, n: int, recent: int, generator: torch.Generator) -> Tensor:
        """``n`` (physical) row indices drawn uniformly, with replacement, from the ``recent``
        most recently written rows (all stored rows if fewer)."""
        if self.size == 0:
            raise RuntimeError("cannot sample from an empty replay store")
        count = min(recent, self.size)
        draw = torch.randint(0, count, (n,), generator=generator, device=generator.device)
        return (draw.to(self.device) + (self.pos - count)) % self.capacity

    def gather(self, rows: Tensor, history_length: int | None, with_task: bool) -> Batch:
        """The batch of ``rows``, with history windows of ``history_length`` when asked.

        Window position ``k`` of row ``j`` holds row ``j - (h-1-k)``, kept only when it holds the
        same episode at step ``step_j - (h-1-k)`` (so never before the episode start), else
        zeros. The next window is the same window shifted by one with ``(s', a, r)`` of row ``j``
        appended.
        """
        batch = Batch(
            obs=self.obs[rows],
            action=self.action[rows],
            reward=self.reward[rows],
            next_obs=self.next_obs[rows],
            terminated=self.terminated[rows],
            task=self.task[rows] if with_task else None,
        )
        if history_length is not None:
            offsets = torch.arange(history_length - 1, -1, -1, device=self.device)  # [h]
            window_rows = (rows.unsqueeze(1) - offsets) % self.capacity  # [B, h]
            # A window row is used only if it holds the same episode at exactly the expected
            # step: an episode id alone is not enough once the ring (or an absorb) has kept
            # only part of an episode longer than the capacity, where row j - k may hold a
            # *later* step of the same episode.
            valid = (self.episode[window_rows] == self.episode[rows].unsqueeze(1)) & (
                self.step[window_rows] == self.step[rows].unsqueeze(1) - offsets
            )
            tuples = make_tuples(
                self.obs[window_rows], self.prev_action[window_rows], self.prev_reward[window_rows]
            ) * valid.unsqueeze(-1)
            newest = make_tuples(batch.next_obs, batch.action, batch.reward).unsqueeze(1)
            batch.history = tuples
            batch.next_history = torch.cat([tuples[:, 1:], newest], dim=1)
        return batch

    def chronological_rows(self) -> Tensor:
        """Physical indices of the stored rows, oldest first."""
        return (torch.arange(self.size, device=self.device) + self.tail) % self.capacity

    def absorb(self, other: ReplayStore) -> None:
        """Append all rows of ``other`` (oldest first), then evict down to capacity.

        Eviction is balanced FIFO: while over capacity, drop the oldest episode of the task that
        holds the most rows, always whole (so the store may end up to one episode short of
        full), except an episode longer than the capacity, which keeps its newest rows. The
        result is compact and chronological.
        """
        parts = {
            name: torch.cat(
                [
                    getattr(self, name)[self.chronological_rows()],
                    getattr(other, name)[other.chronological_rows()].to(self.device),
                ]
            )
            for name in _FIELDS
        }
        keep = _balanced_fifo_keep(parts["episode"], parts["task"], self.capacity)
        n = int(keep.numel())
        self.clear()
        for name in _FIELDS:
            getattr(self, name)[:n] = parts[name][keep]
        self.size = n
        self.pos = n % self.capacity

    def _written_rows(self) -> int:
        """Physical rows ``[0, n)`` that may hold stored data (all once the ring wrapped)."""
        return self.size if self.tail == 0 and self.pos == self.size else self.capacity

    def state_dict(self) -> dict[str, Tensor | int]:
        """The stored rows in their physical layout (sampling indexes rows physically, so an
        exact resume needs the same layout), the write position and the oldest row."""
        written = self._written_rows()
        state: dict[str, Tensor | int] = {
            # clone: a slice would drag the whole preallocated storage into the file
            name: getattr(self, name)[:written].detach().cpu().clone()
            for name in _FIELDS
        }
        state["size"] = self.size
        state["pos"] = self.pos
        state["tail"] = self.tail
        return state

    def load_state_dict(self, state: dict[str, Tensor | int]) -> None:
        self.clear()
        for name in _FIELDS:
            rows = state[name]
            getattr(self, name)[: len(rows)] = rows.to(self.device)  # type: ignore[union-attr,arg-type]
        self.size = int(state["size"])
        self.pos = int(state["pos"])
        self.tail = int(state["tail"])

    def nbytes(self) -> int:
        """Bytes held by the full-capacity tensors (the upper bound of a checkpoint's share)."""
        return sum(getattr(self, name).nbytes for name in _FIELDS)


def _balanced_fifo_keep(episode: Tensor, task: Tensor, capacity: int) -> Tensor:
    """Indices (ascending) of the rows kept by balanced FIFO eviction down to ``capacity``."""
    total = int(episode.numel())
    if total <= capacity:
        return torch.arange(total, device=episode.device)
    # Episodes are runs of equal ids in chronological order.
    change = torch.nonzero(episode[1:] != episode[:-1]).flatten() + 1
    starts = torch.cat([change.new_zeros(1), change]).tolist()
    ends = [*starts[1:], total]
    seg_task = task[starts].tolist() if starts else []
    queues: dict[int, deque[int]] = {}
    count: dict[int, int] = {}
    for s, (a, b) in enumerate(zip(starts, ends, strict=True)):
        queues.setdefault(seg_task[s], deque()).append(s)
        count[seg_task[s]] = count.get(seg_task[s], 0) + (b - a)
    heap = [(-c, t) for t, c in count.items()]
    heapq.heapify(heap)
    start_cut = list(starts)  # first kept row of each segment
    excess = total - capacity
    segments_left = len(starts)
    while excess > 0:
        neg_count, t = heapq.heappop(heap)
        s = queues[t][0]
        seg_len = ends[s] - start_cut[s]
        # Whole episodes only, but the last one left (longer than the capacity) is trimmed.
        dropped = seg_len if segments_left > 1 else excess
        start_cut[s] += dropped
        if dropped == seg_len:
            queues[t].popleft()
            segments_left -= 1
        excess -= dropped
        heapq.heappush(heap, (neg_count + dropped, t))
    kept = [
        torch.arange(start_cut[s], ends[s]) for s in range(len(starts)) if start_cut[s] < ends[s]
    ]
    return torch.cat(kept).to(episode.device) if kept else torch.zeros(0, dtype=torch.long)
