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

Each observation is stored once. A row keeps ``obs``, ``action``, ``reward``, ``terminated``,
``task``, ``episode`` and ``step``; its next observation and its previous action and reward are
*derived* from its neighbours in the ring: ``next_obs`` of row ``j`` is ``obs`` of row ``j + 1``
and ``prev_action`` / ``prev_reward`` are ``action`` / ``reward`` of row ``j - 1`` (zero at step
0). A row where a neighbour cannot give them exactly has a *slot* in a small side table that
holds its ``(next_obs, prev_action, prev_reward)``: the newest row (its successor is not known
yet), the last stored row of every episode (terminated, truncated, or cut by a task switch), a
row whose successor or predecessor in the ring is not its next or previous step, and the first
kept row of a partly evicted episode. Whether a neighbour gives the value is decided when the
row's successor arrives, by comparing bits (the successor's ``obs`` with the row's
``next_obs``, its ``prev_action`` / ``prev_reward`` with the row's ``action`` / ``reward``), so
:meth:`ReplayStore.gather` returns exactly the numbers of the transitions as added, whatever the
caller passes; the only rule imposed is that the previous action and reward of a step-0
transition are zero (as :mod:`tacrl.models.history` defines them). The side table holds about
one slot per stored episode; it doubles when full and never shrinks.

Bytes per row (``O``/``A``: observation/action dims): ``4 * (2 * O + 2 * A + 3) + 24`` before
(obs, next_obs, action, prev_action, three float32 and three int64 scalars) and
``4 * (O + A) + 21`` now (float32 reward, one-byte ``terminated``, int32 ``task``, ``episode``,
``step`` and slot index) plus ``4 * (O + A + 1)`` per allocated slot. At ``O = A = 32`` that
is 548 bytes before and 277 now, about 280 with the slots of 100-step episodes; only one-step
episodes (a slot for every row) would bring it back near the old size. Episode ids and steps
fit int32: both are bounded by the environment steps of one run, orders of magnitude below
2**31 (2.1e9).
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

_COLUMNS = ("obs", "action", "reward", "terminated", "task", "episode", "step")
"""The per-row tensors (the side table and the slot column are kept apart)."""

_DERIVED = ("next_obs", "prev_action", "prev_reward")
"""Per-row values taken from a neighbouring row or from the row's slot."""

_MIN_SLOTS = 16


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


@dataclass
class _Newest:
    """Python copy of the newest row's keys, so ``add`` needs no device read to link rows."""

    episode: int
    step: int
    slot: int
    head: bool  # its previous action/reward live in its slot only (no predecessor gives them)


class _SideTable:
    """``(next_obs, prev_action, prev_reward)`` of the rows that cannot derive them, in slots
    handed out from a free list; the tensors double when every slot is taken."""

    def __init__(self, obs_dim: int, act_dim: int, device: torch.device) -> None:
        self.next_obs = torch.zeros(_MIN_SLOTS, obs_dim, device=device)
        self.prev_action = torch.zeros(_MIN_SLOTS, act_dim, device=device)
        self.prev_reward = torch.zeros(_MIN_SLOTS, device=device)
        self.free: list[int] = []
        self.reset(0)

    def __len__(self) -> int:
        return int(self.prev_reward.shape[0])

    def reset(self, used: int) -> None:
        """Mark slots ``[0, used)`` taken and all others free (grows to hold ``used``)."""
        while len(self) < used:
            self._grow()
        self.free = list(range(len(self) - 1, used - 1, -1))  # pop() hands out low slots first

    def alloc(self) -> int:
        if not self.free:
            self._grow()
        return self.free.pop()

    def release(self, slots: list[int]) -> None:
        self.free.extend(slots)

    def _grow(self) -> None:
        n = len(self)
        for name in _DERIVED:
            old = getattr(self, name)
            setattr(self, name, torch.cat([old, torch.zeros_like(old)]))
        self.free.extend(range(2 * n - 1, n - 1, -1))

    def nbytes(self) -> int:
        return sum(getattr(self, name).nbytes for name in _DERIVED)


def _bits(x: Tensor) -> Tensor:
    """The float32 bit patterns of ``x`` (so -0.0 != 0.0 and a NaN equals itself)."""
    return x.view(torch.int32)


def _links(rows: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
    """For rows in chronological order (all of :data:`_COLUMNS` and :data:`_DERIVED`):
    ``next_ok[j]``: row ``j + 1`` gives row ``j``'s next observation (same episode, next step,
    same bits); ``prev_ok[j]``: row ``j - 1`` gives row ``j``'s previous action and reward, or
    row ``j`` is a step 0 (whose are zero)."""
    episode, step = rows["episode"], rows["step"]
    if episode.numel() == 0:
        return episode.bool(), episode.bool()
    follows = (episode[1:] == episode[:-1]) & (step[1:] == step[:-1] + 1)
    same_obs = (_bits(rows["obs"][1:]) == _bits(rows["next_obs"][:-1])).all(-1)
    same_action = (_bits(rows["action"][:-1]) == _bits(rows["prev_action"][1:])).all(-1)
    same_reward = _bits(rows["reward"][:-1]) == _bits(rows["prev_reward"][1:])
    none = follows.new_zeros(1)
    next_ok = torch.cat([follows & same_obs, none])
    prev_ok = (step == 0) | torch.cat([none, follows & same_action & same_reward])
    return next_ok, prev_ok


class ReplayStore:
    """A ring buffer of at most ``capacity`` transitions that evicts whole episodes, oldest first.

    The stored rows are the ring positions ``tail, tail + 1, ..., pos - 1`` (mod ``capacity``),
    ``size`` of them. When a row arrives at a full store, the oldest *episode* is dropped as a
    whole (its rows become free), so between ``capacity - L + 1`` and ``capacity`` rows are
    kept with episodes of length ``L``. ``side[j]`` is the slot of row ``j`` in the side table
    (-1: none, its derived values come from rows ``j - 1`` and ``j + 1``).
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, device: torch.device) -> None:
        self.capacity = capacity
        self.device = device
        self.obs = torch.zeros(capacity, obs_dim, device=device)
        self.action = torch.zeros(capacity, act_dim, device=device)
        self.reward = torch.zeros(capacity, device=device)
        self.terminated = torch.zeros(capacity, dtype=torch.bool, device=device)
        self.task = torch.zeros(capacity, dtype=torch.int32, device=device)
        # -1 marks rows never written, so they never match a real episode in a window.
        self.episode = torch.full((capacity,), -1, dtype=torch.int32, device=device)
        self.step = torch.zeros(capacity, dtype=torch.int32, device=device)
        self.side = torch.full((capacity,), -1, dtype=torch.int32, device=device)
        self._table = _SideTable(obs_dim, act_dim, device)
        self._newest: _Newest | None = None
        self.size = 0
        self.pos = 0  # next row to write
        self.tail = 0  # oldest stored row

    def __len__(self) -> int:
        return self.size

    def add(self, t: Transition) -> None:
        """Write one transition; a full store first drops its oldest episode.

        The row gets a slot holding ``t.next_obs`` (and ``t``'s previous action and reward);
        the previous row gives its slot back when ``t`` continues it bit for bit."""
        if self.size == self.capacity:
            self._evict_oldest_episode()
        i = self.pos
        self.obs[i] = t.obs
        self.action[i] = t.action
        self.reward[i] = t.reward
        self.terminated[i] = bool(t.terminated)
        self.task[i] = UNKNOWN_TASK if t.task is None else t.task
        self.episode[i] = t.episode
        self.step[i] = t.step
        slot = self._table.alloc()
        self.side[i] = slot
        table = self._table
        table.next_obs[slot] = t.next_obs
        if t.step == 0:
            table.prev_action[slot] = 0.0
            table.prev_reward[slot] = 0.0
        else:
            table.prev_action[slot] = t.prev_action
            table.prev_reward[slot] = t.prev_reward
        last = self._newest
        head = t.step != 0
        if last is not None and last.episode == t.episode and last.step == t.step - 1:
            p = (i - 1) % self.capacity
            next_ok, prev_ok = torch.stack(
                [
                    (_bits(self.obs[i]) == _bits(table.next_obs[last.slot])).all(),
                    (_bits(table.prev_action[slot]) == _bits(self.action[p])).all()
                    & (_bits(table.prev_reward[slot]) == _bits(self.reward[p])),
                ]
            ).tolist()
            head = not prev_ok
            if next_ok and not last.head:
                self.side[p] = -1
                table.release([last.slot])
        self._newest = _Newest(t.episode, t.step, slot, head)
        self.pos = (i + 1) % self.capacity
        self.size += 1

    def _evict_oldest_episode(self) -> None:
        """Free the rows of the oldest stored episode (all of it, see the module docstring);
        if it is the only episode stored (longer than the store), only its oldest row."""
        length = self._oldest_episode_length()
        partial = length == self.size
        if partial:
            length = 1
        freed = (self.tail + torch.arange(length, device=self.device)) % self.capacity
        if partial and self.size > 1:
            self._keep_prev_of_next(int(freed[0]))
        self._release_rows(freed)
        self.episode[freed] = -1
        self.tail = (self.tail + length) % self.capacity
        self.size -= length
        if self.size == 0:
            self._newest = None

    def _keep_prev_of_next(self, row: int) -> None:
        """``row`` goes but its successor (same episode) stays: the successor's previous action
        and reward must then come from its slot, which it gets if it has none."""
        nxt = (row + 1) % self.capacity
        if int(self.side[nxt]) < 0:
            slot = self._table.alloc()
            self.side[nxt] = slot
            self._table.next_obs[slot] = self.obs[(nxt + 1) % self.capacity]
            self._table.prev_action[slot] = self.action[row]
            self._table.prev_reward[slot] = self.reward[row]
        elif self._newest is not None and self.size == 2:  # the successor is the newest row
            self._newest.head = True

    def _release_rows(self, rows: Tensor) -> None:
        """Give back the slots of ``rows``."""
        slots = self.side[rows]
        self._table.release(slots[slots >= 0].tolist())
        self.side[rows] = -1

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
        self.side.fill_(-1)
        self._table.reset(0)
        self._newest = None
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

    def _next_obs(self, rows: Tensor) -> Tensor:
        """Next observations of stored ``rows`` (any shape): from the slot, else row + 1."""
        slot = self.side[rows].long()
        from_slot = self._table.next_obs[slot.clamp(min=0)]
        from_next = self.obs[(rows + 1) % self.capacity]
        return torch.where((slot >= 0).unsqueeze(-1), from_slot, from_next)

    def _prev(self, rows: Tensor) -> tuple[Tensor, Tensor]:
        """Previous actions and rewards of stored ``rows`` (any shape): from the slot, else zero
        at step 0, else row - 1's action and reward."""
        slot = self.side[rows].long()
        has, idx = slot >= 0, slot.clamp(min=0)
        before = (rows - 1) % self.capacity
        first = self.step[rows] == 0
        action = torch.where(first.unsqueeze(-1), 0.0, self.action[before])
        action = torch.where(has.unsqueeze(-1), self._table.prev_action[idx], action)
        reward = torch.where(first, 0.0, self.reward[before])
        reward = torch.where(has, self._table.prev_reward[idx], reward)
        return action, reward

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
            next_obs=self._next_obs(rows),
            terminated=self.terminated[rows].float(),
            task=self.task[rows].long() if with_task else None,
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
            prev_action, prev_reward = self._prev(window_rows)
            tuples = make_tuples(self.obs[window_rows], prev_action, prev_reward) * valid.unsqueeze(
                -1
            )
            newest = make_tuples(batch.next_obs, batch.action, batch.reward).unsqueeze(1)
            batch.history = tuples
            batch.next_history = torch.cat([tuples[:, 1:], newest], dim=1)
        return batch

    def chronological_rows(self) -> Tensor:
        """Physical indices of the stored rows, oldest first."""
        return (torch.arange(self.size, device=self.device) + self.tail) % self.capacity

    def _resolved(self, rows: Tensor) -> dict[str, Tensor]:
        """Every column of ``rows``, the derived ones included."""
        out = {name: getattr(self, name)[rows] for name in _COLUMNS}
        out["next_obs"] = self._next_obs(rows)
        out["prev_action"], out["prev_reward"] = self._prev(rows)
        return out

    def absorb(self, other: ReplayStore) -> None:
        """Append all rows of ``other`` (oldest first), then evict down to capacity.

        Eviction is balanced FIFO: while over capacity, drop the oldest episode of the task that
        holds the most rows, always whole (so the store may end up to one episode short of
        full), except an episode longer than the capacity, which keeps its newest rows. The
        result is compact and chronological; slots are handed out afresh to the kept rows that
        need one (see the module docstring).
        """
        mine = self._resolved(self.chronological_rows())
        theirs = other._resolved(other.chronological_rows())
        parts = {name: torch.cat([mine[name], theirs[name].to(self.device)]) for name in mine}
        keep = _balanced_fifo_keep(parts["episode"], parts["task"], self.capacity)
        kept = {name: values[keep] for name, values in parts.items()}
        n = int(keep.numel())
        self.clear()
        for name in _COLUMNS:
            getattr(self, name)[:n] = kept[name]
        next_ok, prev_ok = _links(kept)
        needs = torch.nonzero(~(next_ok & prev_ok)).flatten()
        m = int(needs.numel())
        self._table.reset(m)
        self.side[needs] = torch.arange(m, dtype=torch.int32, device=self.device)
        for name in _DERIVED:
            getattr(self._table, name)[:m] = kept[name][needs]
        self.size = n
        self.pos = n % self.capacity
        self._refresh_newest()

    def _refresh_newest(self) -> None:
        """Rebuild :attr:`_newest` from the tensors (after ``absorb`` or a load)."""
        if self.size == 0:
            self._newest = None
            return
        p = (self.pos - 1) % self.capacity
        last_two = self.chronological_rows()[-2:]
        _, prev_ok = _links(self._resolved(last_two))
        self._newest = _Newest(
            episode=int(self.episode[p]),
            step=int(self.step[p]),
            slot=int(self.side[p]),
            head=not bool(prev_ok[-1]),
        )

    def _written_rows(self) -> int:
        """Physical rows ``[0, n)`` that may hold stored data (all once the ring wrapped)."""
        return self.size if self.tail == 0 and self.pos == self.size else self.capacity

    def state_dict(self) -> dict[str, Tensor | int]:
        """The stored rows in their physical layout (sampling indexes rows physically, so an
        exact resume needs the same layout), the rows that have a slot with its values (in row
        order), the write position and the oldest row."""
        written = self._written_rows()
        state: dict[str, Tensor | int] = {
            # clone: a slice would drag the whole preallocated storage into the file
            name: getattr(self, name)[:written].detach().cpu().clone()
            for name in _COLUMNS
        }
        slot_rows = torch.nonzero(self.side[:written] >= 0).flatten()
        slots = self.side[slot_rows].long()
        state["slot_rows"] = slot_rows.cpu()
        for name in _DERIVED:
            state[name] = getattr(self._table, name)[slots].detach().cpu()
        state["size"] = self.size
        state["pos"] = self.pos
        state["tail"] = self.tail
        return state

    def load_state_dict(self, state: dict[str, Tensor | int]) -> None:
        self.clear()
        for name in _COLUMNS:
            rows = state[name]
            getattr(self, name)[: len(rows)] = rows.to(self.device)  # type: ignore[union-attr,arg-type]
        slot_rows = state["slot_rows"].to(self.device)  # type: ignore[union-attr]
        m = int(slot_rows.numel())
        self._table.reset(m)
        self.side[slot_rows] = torch.arange(m, dtype=torch.int32, device=self.device)
        for name in _DERIVED:
            getattr(self._table, name)[:m] = state[name].to(self.device)  # type: ignore[union-attr]
        self.size = int(state["size"])
        self.pos = int(state["pos"])
        self.tail = int(state["tail"])
        self._refresh_newest()

    def nbytes(self) -> int:
        """Bytes held by the row tensors and the side table as allocated now (the upper bound
        of a checkpoint's share until the table grows, by about one slot per episode)."""
        rows = sum(getattr(self, name).nbytes for name in (*_COLUMNS, "side"))
        return rows + self._table.nbytes()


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
