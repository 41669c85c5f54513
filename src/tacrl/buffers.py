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
0). A row where a neighbour cannot give them exactly has a *slot* that holds its
``(next_obs, prev_action, prev_reward)``: the newest row (its successor is not known yet), the
last stored row of every episode (terminated, truncated, or cut by a task switch), a row whose
successor or predecessor in the ring is not its next or previous step, and the first kept row
of a partly evicted episode. Whether a neighbour gives the value is decided when the row's
successor arrives, by comparing bits (the successor's ``obs`` with the row's ``next_obs``, its
``prev_action`` / ``prev_reward`` with the row's ``action`` / ``reward``), so
:meth:`ReplayStore.gather` returns exactly the numbers of the transitions as added, whatever the
caller passes; the only rule imposed is that the previous action and reward of a step-0
transition are zero (as :mod:`tacrl.models.history` defines them). There are about as many
slots as stored episodes; their rows double when all are taken and never shrink.

Layout, for cheap sampling: ``obs``, ``action`` and ``reward`` of a row are one float32 row of
:attr:`ReplayStore.rows`, and the slots are further rows of the same tensor (after one row of
zeros, the previous action and reward of every step 0), so a row's values are one gather and
each derived value one more, through the row's :attr:`~ReplayStore.next_src` /
:attr:`~ReplayStore.prev_src` (the row that holds it: a neighbour, the zero row or the slot).
On the CPU, ``add`` writes through numpy views of the same memory (a row write well under a
microsecond, against about 1.5 for a tensor's): 10 us per transition instead of 42, and a
batch of 128 in 17-18 us instead of 39 (104-109 instead of 194 with windows of 8; ``O`` =
``A`` = 8).

Bytes per row (``O``/``A``: observation/action dims): ``4 * (2 * O + 2 * A + 3) + 24`` in the
first store (obs, next_obs, action, prev_action, three float32 and three int64 scalars) and
``4 * (O + A) + 25`` now (float32 reward, one-byte ``terminated``, int32 ``task``, ``episode``,
``step``, ``next_src`` and ``prev_src``) plus ``4 * (O + A + 1)`` per allocated slot. At
``O = A = 32`` that is 548 bytes before and 281 now, about 284 with the slots of 100-step
episodes; only one-step episodes (a slot for every row) would bring it back near the old size.
Episode ids, steps and row indices fit int32: all are bounded by the environment steps of one
run, orders of magnitude below 2**31 (2.1e9).
"""

from __future__ import annotations

import functools
import heapq
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from tacrl.batch import Batch
from tacrl.models import fused_gru
from tacrl.models.history import make_tuples

UNKNOWN_TASK = -1
"""The ``task`` column of rows whose task was not given to the strategy."""

_COLUMNS = ("obs", "action", "reward", "terminated", "task", "episode", "step")
"""The per-row values as added (a checkpoint's columns; the slots are kept apart)."""

_DERIVED = ("next_obs", "prev_action", "prev_reward")
"""Per-row values taken from a neighbouring row or from the row's slot."""

_TENSORS = ("rows", "terminated", "task", "episode", "step", "next_src", "prev_src")
"""Every tensor a store holds (what ``add`` writes through, what ``nbytes`` counts)."""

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


def _bits(x: Tensor) -> Tensor:
    """The float32 bit patterns of ``x`` (so -0.0 != 0.0 and a NaN equals itself)."""
    return x.view(torch.int32)


def _same_bits(a: Tensor | np.ndarray, b: Tensor | np.ndarray) -> bool:
    """Whether two float32 arrays hold the same bits (numpy views on the CPU: no torch op)."""
    if isinstance(a, np.ndarray):
        return a.tobytes() == b.tobytes()  # type: ignore[union-attr]
    return torch.equal(_bits(a), _bits(b))  # type: ignore[arg-type]


def _host(x: Tensor) -> np.ndarray:
    return x.detach().cpu().numpy()


def _same(x: Tensor) -> Tensor:
    return x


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


# The store tensors the compiled gather reads, in its argument order.
_KERNEL_COLUMNS = ("rows", "next_src", "prev_src", "episode", "step", "terminated", "task")


@functools.cache
def _gather_kernel() -> Any:
    """The compiled replay gathers (the module built with the fused GRU kernel, on first use:
    ``replay_gather``, ``replay_gather_members``), or None where it cannot be built (then the
    torch ops gather the same numbers)."""
    ok, _ = fused_gru.available()
    return fused_gru._kernel() if ok else None


@dataclass(eq=False)
class ReplayDraws:
    """The rows one training batch is made of: ``parts`` of ``(store, physical rows)`` in batch
    order, as a strategy drew them, and what the batch holds (windows of ``history_length``
    steps, or None; the task ids when ``with_task``). :meth:`batch` gathers it (once); a
    population gathers all its members' draws in one call (:func:`gather_members`). Drawing
    and gathering apart: the draws are each run's own (its generator's), the copies are not."""

    parts: list[tuple[ReplayStore, Tensor]]
    history_length: int | None
    with_task: bool
    _batch: Batch | None = None

    def __len__(self) -> int:
        return sum(rows.shape[0] for _, rows in self.parts)

    def batch(self) -> Batch:
        """The batch of these rows (the parts' gathers concatenated), gathered once."""
        if self._batch is None:
            self._batch = Batch.cat(
                [
                    store.gather(rows, self.history_length, self.with_task)
                    for store, rows in self.parts
                ]
            )
        return self._batch


def gather_members(
    draws: Mapping[int, ReplayDraws], members: int, batch_size: int, window_length: int
) -> dict[str, Tensor] | None:
    """The batches of a population's members as ``[members, batch_size, ...]`` loss fields
    (``obs``, ``action``, ``reward``, ``next_obs``, ``terminated``, and ``task``, ``history``,
    ``next_history`` where the draws have them): member ``k``'s batch from ``draws[k]``, its
    samples first and zeros after them (members without draws: zeros), its windows at the end
    of ``window_length`` steps (zero steps in front of a shorter history). One call of the
    compiled gather for every part of every member, with each sample the same bits as
    :meth:`ReplayStore.gather` gives it; None where that kernel cannot be built or a store is
    not on the CPU (the caller then gathers each member's :meth:`ReplayDraws.batch`).

    Why: one gather call and one ``Batch`` per store part of each member, their concatenation
    and the stacking of the members' fields cost about 130 us a member per update, a tenth
    of a 32-member MLP population's step; this call and the members' noise draws about 45."""
    kernel = _gather_kernel()
    first = next(iter(draws.values()))
    stores = [store for d in draws.values() for store, _ in d.parts]
    if kernel is None or not all(store.rows.is_cpu for store in stores):
        return None
    columns: dict[str, list[Tensor]] = {name: [] for name in _KERNEL_COLUMNS}
    sampled, member, offset, history = [], [], [], []
    for k, d in draws.items():
        start = 0
        for store, rows in d.parts:
            for name in _KERNEL_COLUMNS:
                columns[name].append(getattr(store, name))
            sampled.append(rows.long().contiguous())
            member.append(k)
            offset.append(start)
            history.append(d.history_length or 0)
            start += rows.shape[0]
    layout = stores[0]  # every store of a population has the same columns
    packed, next_obs, terminated, task, history_out, next_history = kernel.replay_gather_members(
        *(columns[name] for name in _KERNEL_COLUMNS),
        sampled,
        member,
        offset,
        history,
        members,
        batch_size,
        window_length if first.history_length is not None else 0,
        layout.obs_dim,
        first.with_task,
    )
    fields = {
        "obs": packed[..., layout._obs],
        "action": packed[..., layout._act],
        "reward": packed[..., layout._rew],
        "next_obs": next_obs,
        "terminated": terminated,
    }
    if first.with_task:
        fields["task"] = task
    if first.history_length is not None:
        fields["history"], fields["next_history"] = history_out, next_history
    return fields


def _take(values: Tensor, index: Tensor) -> Tensor:
    """``values[index]`` for an index tensor of any shape, by ``index_select`` (about half the
    cost of advanced indexing at replay-batch sizes)."""
    if index.dim() == 1:
        return values.index_select(0, index)
    return values.index_select(0, index.reshape(-1)).view(*index.shape, *values.shape[1:])


class ReplayStore:
    """A ring buffer of at most ``capacity`` transitions that evicts whole episodes, oldest first.

    The stored rows are the ring positions ``tail, tail + 1, ..., pos - 1`` (mod ``capacity``),
    ``size`` of them. When a row arrives at a full store, the oldest *episode* is dropped as a
    whole (its rows become free), so between ``capacity - L + 1`` and ``capacity`` rows are
    kept with episodes of length ``L``.

    Layout: one float32 tensor :attr:`rows` of ``[obs | action | reward]`` per row, so that a
    sample is one gather. Rows ``[0, capacity)`` are the ring; row ``capacity`` is all zeros
    (the previous action and reward of a step 0); the rows after it are the slots, holding
    ``[next_obs | prev_action | prev_reward]`` in the same columns. Per ring row,
    :attr:`next_src` is the row whose observation is its next one (``j + 1``, or its slot) and
    :attr:`prev_src` the row whose action and reward are its previous ones (``j - 1``, the zero
    row, or its slot): every derived value is one more gather, whichever way it is held.
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, device: torch.device) -> None:
        self.capacity = capacity
        self.device = device
        self.obs_dim, self.act_dim = obs_dim, act_dim
        # The columns of a row of ``rows``.
        self._obs = slice(0, obs_dim)
        self._act = slice(obs_dim, obs_dim + act_dim)
        self._rew = obs_dim + act_dim
        self._after_obs = slice(obs_dim, None)  # [action | reward], or a slot's previous ones
        self._zero_row = capacity
        self.rows = torch.zeros(capacity + 1 + _MIN_SLOTS, obs_dim + act_dim + 1, device=device)
        self.terminated = torch.zeros(capacity, dtype=torch.bool, device=device)
        self.task = torch.zeros(capacity, dtype=torch.int32, device=device)
        # -1 marks rows never written, so they never match a real episode in a window.
        self.episode = torch.full((capacity,), -1, dtype=torch.int32, device=device)
        self.step = torch.zeros(capacity, dtype=torch.int32, device=device)
        self.next_src = torch.zeros(capacity, dtype=torch.int32, device=device)
        self.prev_src = torch.zeros(capacity, dtype=torch.int32, device=device)
        self._free: list[int] = []
        self._reset_slots(0)
        self._newest: _Newest | None = None
        self.size = 0
        self.pos = 0  # next row to write
        self.tail = 0  # oldest stored row
        self._offsets: dict[int, Tensor] = {}

    def __len__(self) -> int:
        return self.size

    # --- columns and slots -----------------------------------------------------------------

    @property
    def obs(self) -> Tensor:
        """``[capacity, O]`` view of the ring's observations."""
        return self.rows[: self.capacity, self._obs]

    @property
    def action(self) -> Tensor:
        """``[capacity, A]`` view of the ring's actions."""
        return self.rows[: self.capacity, self._act]

    @property
    def reward(self) -> Tensor:
        """``[capacity]`` view of the ring's rewards."""
        return self.rows[: self.capacity, self._rew]

    def _on_host(self) -> bool:
        return self.device.type == "cpu"

    def _refresh_views(self) -> None:
        """What ``add`` writes through: numpy views of the tensors on the CPU (a row write is
        then well under a microsecond, against 1.5-2 for a tensor's), else the tensors."""
        tensors = {name: getattr(self, name) for name in _TENSORS}
        if self._on_host():
            self._write: dict[str, Any] = {name: t.numpy() for name, t in tensors.items()}
            self._convert: Callable[[Tensor], Any] = _host  # a transition's tensors, to numpy
        else:
            self._write = tensors
            self._convert = _same

    def _slot_row(self, slot: int) -> int:
        return self.capacity + 1 + slot

    def _slots(self) -> int:
        return int(self.rows.shape[0]) - self.capacity - 1

    def _reset_slots(self, used: int) -> None:
        """Mark slots ``[0, used)`` taken and all others free (grows to hold ``used``)."""
        while self._slots() < used:
            self._grow_slots()
        self._free = list(range(self._slots() - 1, used - 1, -1))  # pop() hands out low first
        self._refresh_views()

    def _alloc_slot(self) -> int:
        if not self._free:
            self._grow_slots()
            self._refresh_views()
        return self._free.pop()

    def _grow_slots(self) -> None:
        """Double the slot rows (the whole tensor is copied: rare, about log2 of the stored
        episodes' count times over a run)."""
        n = self._slots()
        self.rows = torch.cat([self.rows, self.rows.new_zeros(n, self.rows.shape[1])])
        self._free.extend(range(2 * n - 1, n - 1, -1))

    def slot_count(self) -> int:
        """Ring rows that hold a slot (rows whose neighbours cannot give their derived values)."""
        return int((self.next_src > self.capacity).sum())

    def _plain_links(self, rows: Tensor) -> None:
        """``rows`` take their derived values from their neighbours (no slot)."""
        cap = self.capacity
        self.next_src[rows] = ((rows + 1) % cap).int()
        self.prev_src[rows] = torch.where(
            self.step[rows] == 0, self._zero_row, (rows - 1) % cap
        ).int()

    # --- writing ----------------------------------------------------------------------------

    def add(self, t: Transition) -> None:
        """Write one transition; a full store first drops its oldest episode.

        The row gets a slot holding ``t.next_obs`` (and ``t``'s previous action and reward);
        the previous row gives its slot back when ``t`` continues it bit for bit."""
        if self.size == self.capacity:
            self._evict_oldest_episode()
        i, cap = self.pos, self.capacity
        slot = self._alloc_slot()
        s = self._slot_row(slot)
        w = self._write
        convert = self._convert
        rows = w["rows"]
        rows[i, self._obs] = convert(t.obs)
        rows[i, self._act] = convert(t.action)
        rows[i, self._rew] = t.reward
        w["terminated"][i] = bool(t.terminated)
        w["task"][i] = UNKNOWN_TASK if t.task is None else t.task
        w["episode"][i] = t.episode
        w["step"][i] = t.step
        rows[s, self._obs] = convert(t.next_obs)
        if t.step == 0:
            rows[s, self._after_obs] = 0.0
        else:
            rows[s, self._act] = convert(t.prev_action)
            rows[s, self._rew] = t.prev_reward
        w["next_src"][i] = s
        w["prev_src"][i] = s
        last = self._newest
        head = t.step != 0
        if last is not None and last.episode == t.episode and last.step == t.step - 1:
            p = (i - 1) % cap
            next_ok = _same_bits(rows[i, self._obs], rows[self._slot_row(last.slot), self._obs])
            prev_ok = _same_bits(rows[s, self._after_obs], rows[p, self._after_obs])
            head = not prev_ok
            if next_ok and not last.head:
                w["next_src"][p] = i
                w["prev_src"][p] = self._zero_row if last.step == 0 else (p - 1) % cap
                self._free.append(last.slot)
        self._newest = _Newest(t.episode, t.step, slot, head)
        self.pos = (i + 1) % cap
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
        cap = self.capacity
        nxt = (row + 1) % cap
        if int(self.next_src[nxt]) <= cap:
            s = self._slot_row(self._alloc_slot())
            self.rows[s, self._obs] = self.rows[(nxt + 1) % cap, self._obs]
            self.rows[s, self._after_obs] = self.rows[row, self._after_obs]
            self.next_src[nxt] = s
            self.prev_src[nxt] = s
        elif self._newest is not None and self.size == 2:  # the successor is the newest row
            self._newest.head = True

    def _release_rows(self, rows: Tensor) -> None:
        """Give back the slots of ``rows``; they hold none afterwards."""
        src = self.next_src[rows]
        self._free.extend((src[src > self.capacity] - self.capacity - 1).tolist())
        self._plain_links(rows)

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
        self.next_src.zero_()  # no slots: every row's sources are data rows
        self.prev_src.zero_()
        self._reset_slots(0)
        self._newest = None
        self.size = 0
        self.pos = 0
        self.tail = 0

    # --- sampling ---------------------------------------------------------------------------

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
        """Next observations of stored ``rows`` (any shape)."""
        return _take(self.rows, _take(self.next_src, rows))[..., self._obs]

    def _prev(self, rows: Tensor) -> Tensor:
        """``[prev_action | prev_reward]`` of stored ``rows`` (any shape)."""
        return _take(self.rows, _take(self.prev_src, rows))[..., self._after_obs]

    def gather(self, rows: Tensor, history_length: int | None, with_task: bool) -> Batch:
        """The batch of ``rows``, with history windows of ``history_length`` when asked.

        Window position ``k`` of row ``j`` holds row ``j - (h-1-k)``, kept only when it holds the
        same episode at step ``step_j - (h-1-k)`` (so never before the episode start), else
        zeros. The next window is the same window shifted by one with ``(s', a, r)`` of row ``j``
        appended.

        On the CPU the batch is one call of the compiled kernel (``kernels/windows.cpp``,
        built with the fused GRU's) where it builds: the same bits as the torch ops below
        (tested), without their calls: thirty-odd with windows (about 170 of a 3RL step's
        4,700 us at [64, 64]), eight without, which cost a population more than one call per
        member and store.
        """
        if rows.is_cpu:
            kernel = _gather_kernel()
            if kernel is not None:
                return self._kernel_gather(kernel, rows, history_length, with_task)
        packed = _take(self.rows, rows)  # [B, O + A + 1]
        next_obs = self._next_obs(rows)
        batch = Batch(
            obs=packed[:, self._obs],
            action=packed[:, self._act],
            reward=packed[:, self._rew],
            next_obs=next_obs,
            terminated=_take(self.terminated, rows).float(),
            task=_take(self.task, rows).long() if with_task else None,
        )
        if history_length is not None:
            offsets = self._offsets.get(history_length)
            if offsets is None:
                offsets = torch.arange(history_length - 1, -1, -1, device=self.device)  # [h]
                self._offsets[history_length] = offsets
            window_rows = (rows.unsqueeze(1) - offsets) % self.capacity  # [B, h]
            # A window row is used only if it holds the same episode at exactly the expected
            # step: an episode id alone is not enough once the ring (or an absorb) has kept
            # only part of an episode longer than the capacity, where row j - k may hold a
            # *later* step of the same episode.
            valid = (_take(self.episode, window_rows) == _take(self.episode, rows).unsqueeze(1)) & (
                _take(self.step, window_rows) == _take(self.step, rows).unsqueeze(1) - offsets
            )
            prev, a = self._prev(window_rows), self.act_dim
            window_obs = _take(self.rows, window_rows)[..., self._obs]
            tuples = make_tuples(window_obs, prev[..., :a], prev[..., a]) * valid.unsqueeze(-1)
            newest = make_tuples(next_obs, batch.action, batch.reward).unsqueeze(1)
            batch.history = tuples
            batch.next_history = torch.cat([tuples[:, 1:], newest], dim=1)
        return batch

    def _kernel_gather(
        self,
        kernel: Any,
        rows: Tensor,
        history_length: int | None,
        with_task: bool,
    ) -> Batch:
        packed, next_obs, terminated, task, history, next_history = kernel.replay_gather(
            *(getattr(self, name) for name in _KERNEL_COLUMNS),
            rows.long().contiguous(),
            history_length or 0,
            self.obs_dim,
            with_task,
        )
        windows = history_length is not None
        return Batch(
            obs=packed[:, self._obs],
            action=packed[:, self._act],
            reward=packed[:, self._rew],
            next_obs=next_obs,
            terminated=terminated,
            task=task if with_task else None,
            history=history if windows else None,
            next_history=next_history if windows else None,
        )

    def chronological_rows(self) -> Tensor:
        """Physical indices of the stored rows, oldest first."""
        return (torch.arange(self.size, device=self.device) + self.tail) % self.capacity

    def _resolved(self, rows: Tensor) -> dict[str, Tensor]:
        """Every column of ``rows``, the derived ones included."""
        packed, prev = self.rows[rows], self._prev(rows)
        return {
            "obs": packed[:, self._obs],
            "action": packed[:, self._act],
            "reward": packed[:, self._rew],
            **{name: getattr(self, name)[rows] for name in _COLUMNS[3:]},  # those beside rows
            "next_obs": self._next_obs(rows),
            "prev_action": prev[:, : self.act_dim],
            "prev_reward": prev[:, self.act_dim],
        }

    # --- moving whole stores ----------------------------------------------------------------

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
        next_ok, prev_ok = _links(kept)
        needs = torch.nonzero(~(next_ok & prev_ok)).flatten()
        self._load_compact(kept, needs, {name: kept[name][needs] for name in _DERIVED})
        self._refresh_newest()

    def _load_compact(
        self, columns: dict[str, Tensor], slot_rows: Tensor, derived: dict[str, Tensor]
    ) -> None:
        """Become the store whose rows ``[0, n)`` hold ``columns`` (chronological from
        ``tail = 0`` unless set afterwards) and whose ``slot_rows`` hold the ``derived``
        values in slots ``0, 1, ...``."""
        n = len(columns["episode"])
        self.clear()
        self.rows[:n, self._obs] = columns["obs"].to(self.device)
        self.rows[:n, self._act] = columns["action"].to(self.device)
        self.rows[:n, self._rew] = columns["reward"].to(self.device)
        for name in _COLUMNS[3:]:
            getattr(self, name)[:n] = columns[name].to(self.device)
        self._plain_links(torch.arange(n, device=self.device))
        m = int(slot_rows.numel())
        self._reset_slots(m)
        slot_index = torch.arange(m, device=self.device) + self._slot_row(0)
        self.rows[slot_index, self._obs] = derived["next_obs"].to(self.device)
        self.rows[slot_index, self._act] = derived["prev_action"].to(self.device)
        self.rows[slot_index, self._rew] = derived["prev_reward"].to(self.device)
        slot_rows = slot_rows.to(self.device)
        self.next_src[slot_rows] = slot_index.int()
        self.prev_src[slot_rows] = slot_index.int()
        self.size = n
        self.pos = n % self.capacity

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
            slot=int(self.next_src[p]) - self._slot_row(0),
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
        # clone: a slice would drag the whole preallocated storage into the file
        state: dict[str, Tensor | int] = {
            name: getattr(self, name)[:written].detach().cpu().clone() for name in _COLUMNS
        }
        slot_rows = torch.nonzero(self.next_src[:written] > self.capacity).flatten()
        resolved = self._resolved(slot_rows)
        state["slot_rows"] = slot_rows.cpu()
        for name in _DERIVED:
            state[name] = resolved[name].detach().cpu().clone()
        state["size"] = self.size
        state["pos"] = self.pos
        state["tail"] = self.tail
        return state

    def load_state_dict(self, state: dict[str, Tensor | int]) -> None:
        columns = {name: state[name] for name in _COLUMNS}
        derived = {name: state[name] for name in _DERIVED}
        self._load_compact(columns, state["slot_rows"], derived)  # type: ignore[arg-type]
        self.size = int(state["size"])
        self.pos = int(state["pos"])
        self.tail = int(state["tail"])
        self._refresh_newest()

    def nbytes(self) -> int:
        """Bytes held by the tensors as allocated now (the upper bound of a checkpoint's share
        until the slots grow, by about one per episode)."""
        return sum(getattr(self, name).nbytes for name in _TENSORS)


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
