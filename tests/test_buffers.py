"""ReplayStore: ring storage, sampling, state round-trip and balanced FIFO ``absorb``."""

from __future__ import annotations

import random

import pytest
import torch

from tacrl import buffers
from tacrl.buffers import ReplayDraws, ReplayStore, Transition, _balanced_fifo_keep

OBS, ACT = 2, 1
CPU = torch.device("cpu")


def _transition(task: int, episode: int, step: int, gen: torch.Generator) -> Transition:
    return Transition(
        obs=torch.randn(OBS, generator=gen),
        action=torch.rand(ACT, generator=gen) * 2 - 1,
        reward=float(torch.randn((), generator=gen)),
        next_obs=torch.randn(OBS, generator=gen),
        terminated=False,
        task=task,
        episode=episode,
        step=step,
        prev_action=torch.zeros(ACT) if step == 0 else torch.rand(ACT, generator=gen),
        prev_reward=0.0 if step == 0 else float(torch.randn((), generator=gen)),
    )


def _fill(store: ReplayStore, episodes: list[tuple[int, int, int]], seed: int = 0) -> None:
    """Add whole episodes ``(task, episode_id, length)`` in order."""
    gen = torch.Generator().manual_seed(seed)
    for task, ep, length in episodes:
        for t in range(length):
            store.add(_transition(task, ep, t, gen))


def _rows(store: ReplayStore) -> list[tuple[int, int, int]]:
    """``(task, episode, step)`` of the stored rows, oldest first."""
    rows = store.chronological_rows()
    return list(
        zip(
            store.task[rows].tolist(),
            store.episode[rows].tolist(),
            store.step[rows].tolist(),
            strict=True,
        )
    )


def _episodes(store: ReplayStore) -> dict[int, list[int]]:
    """Episode id -> kept steps, in stored order."""
    out: dict[int, list[int]] = {}
    for _, ep, step in _rows(store):
        out.setdefault(ep, []).append(step)
    return out


def _count_by_task(store: ReplayStore) -> dict[int, int]:
    out: dict[int, int] = {}
    for task, _, _ in _rows(store):
        out[task] = out.get(task, 0) + 1
    return out


def _assert_compact_chronological(store: ReplayStore) -> None:
    n = len(store)
    assert n <= store.capacity
    assert store.pos == n % store.capacity
    # Compact: rows 0..n-1 in physical order are the chronological order.
    assert store.chronological_rows().tolist() == list(range(n))
    keys = [(ep, step) for _, ep, step in _rows(store)]
    assert keys == sorted(keys), "rows are not in (episode, step) order"
    assert torch.all(store.episode[n:] == -1), "rows past the end must be marked unused"


# --- add / sample / clear / order -----------------------------------------------------------


def test_full_ring_evicts_the_oldest_episode_whole() -> None:
    store = ReplayStore(5, OBS, ACT, CPU)
    _fill(store, [(0, 0, 3)])
    assert len(store) == 3 and store.pos == 3
    assert _rows(store) == [(0, 0, 0), (0, 0, 1), (0, 0, 2)]
    _fill(store, [(1, 1, 4)], seed=1)
    # Row 6 found the ring full: episode 0 went as a whole (not just its first two rows), so
    # no kept row lost part of its history window. Order is still oldest first.
    assert len(store) == 4 and store.pos == 2 and store.tail == 3
    assert _rows(store) == [(1, 1, 0), (1, 1, 1), (1, 1, 2), (1, 1, 3)]
    assert store.chronological_rows().tolist() == [3, 4, 0, 1]
    assert torch.all(store.episode[2] == -1)  # the freed row no longer claims episode 0
    rows = store.sample_rows(4000, torch.Generator().manual_seed(0))
    assert set(rows.tolist()) == {3, 4, 0, 1}  # only stored rows are sampled


def test_an_episode_longer_than_the_ring_keeps_its_newest_rows() -> None:
    store = ReplayStore(4, OBS, ACT, CPU)
    _fill(store, [(0, 0, 6)])
    assert len(store) == 4
    assert _rows(store) == [(0, 0, 2), (0, 0, 3), (0, 0, 4), (0, 0, 5)]


@pytest.mark.parametrize("seed", range(6))
def test_every_kept_row_has_the_window_acting_saw(seed: int) -> None:
    """Whole-episode eviction (ring and absorb): each stored row's training window equals the
    window built at acting time from the full episode, whatever was evicted."""
    from tacrl.models.history import make_tuples

    rng = random.Random(seed)
    h = 4
    ring = ReplayStore(rng.randint(12, 30), OBS, ACT, CPU)
    old = ReplayStore(rng.randint(12, 30), OBS, ACT, CPU)
    log: dict[tuple[int, int], Transition] = {}

    def check(store: ReplayStore) -> None:
        rows = store.chronological_rows()
        history = store.gather(rows, h, with_task=False).history
        assert history is not None
        for j, row in enumerate(rows.tolist()):
            e, k = int(store.episode[row]), int(store.step[row])
            expected = torch.zeros(h, OBS + ACT + 1)
            for pos in range(h):
                if k - (h - 1 - pos) >= 0:
                    tr = log[(e, k - (h - 1 - pos))]
                    reward = torch.tensor([tr.prev_reward])
                    expected[pos] = make_tuples(tr.obs[None], tr.prev_action[None], reward)[0]
            torch.testing.assert_close(history[j], expected, rtol=0, atol=0)

    gen = torch.Generator().manual_seed(seed)
    ep = 0
    for task in range(3):
        for _ in range(rng.randint(2, 6)):
            for t in range(rng.randint(1, 9)):
                log[(ep, t)] = _transition(task, ep, t, gen)
                ring.add(log[(ep, t)])
            ep += 1
        check(ring)
        old.absorb(ring)
        ring.clear()
        check(old)


def test_add_stores_every_field() -> None:
    store = ReplayStore(4, OBS, ACT, CPU)
    gen = torch.Generator().manual_seed(3)
    t = _transition(2, 7, 5, gen)
    t.terminated = True
    store.add(t)
    torch.testing.assert_close(store.obs[0], t.obs)
    torch.testing.assert_close(store.action[0], t.action)
    assert store.reward[0].item() == pytest.approx(t.reward)
    assert bool(store.terminated[0])
    assert (store.task[0].item(), store.episode[0].item(), store.step[0].item()) == (2, 7, 5)
    # next_obs and the previous action/reward come back through gather (the newest row keeps
    # them in its slot).
    batch = store.gather(torch.tensor([0]), 1, with_task=True)
    assert batch.history is not None and batch.task is not None
    torch.testing.assert_close(batch.next_obs[0], t.next_obs, rtol=0, atol=0)
    torch.testing.assert_close(batch.history[0, 0, OBS:-1], t.prev_action, rtol=0, atol=0)
    assert batch.history[0, 0, -1].item() == pytest.approx(t.prev_reward)
    assert batch.terminated[0].item() == 1.0 and batch.task.dtype == torch.long


def _bits_of(x: torch.Tensor | None) -> torch.Tensor:
    assert x is not None
    return x.reshape(-1).view(torch.int32) if x.is_floating_point() else x.reshape(-1)


@pytest.mark.parametrize("with_task", [True, False])
def test_kernel_and_torch_gather_give_the_same_bits(
    with_task: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The compiled replay gather against the torch ops on one store (a wrapped ring, slots,
    episodes of 1-30 steps, negative and NaN values where the mask zeroes them: products, so
    -0.0 and NaN): every field of the batch, bit for bit, without windows and for windows of
    1, 4 and 15 steps, batches of 1 to 300 rows (the larger ones split over threads)."""
    # CI machines have a C++ compiler (tests/models/test_gru.py): the kernel must be there.
    assert buffers._gather_kernel() is not None, "the compiled kernel does not build here"
    gen = torch.Generator().manual_seed(11)
    store = ReplayStore(500, OBS, ACT, CPU)
    episode = 0
    while episode < 60:
        length = int(torch.randint(1, 30, (1,), generator=gen))
        for step in range(length):
            t = _transition(episode % 3, episode, step, gen)
            if episode == 45:  # masked out of episode 46's first windows: NaN * 0 is NaN
                t.obs = torch.full((OBS,), float("nan"))
            store.add(t)
        episode += 1
    assert store.tail != 0 and store.slot_count() > 0  # wrapped, with slots
    nan_seen = False
    for h, n in ((None, 50), (1, 1), (4, 37), (15, 300)):
        rows = store.sample_rows(n, torch.Generator().manual_seed(h or 0))
        fused = store.gather(rows, h, with_task)
        with monkeypatch.context() as patch:
            patch.setattr(buffers, "_gather_kernel", lambda: None)
            plain = store.gather(rows, h, with_task)
        names = ["obs", "action", "reward", "next_obs", "terminated"]
        if h is None:
            assert fused.history is fused.next_history is plain.history is None
        else:
            names += ["history", "next_history"]
            assert fused.history is not None
            nan_seen |= bool(fused.history.isnan().any())
        for name in names:
            got, want = getattr(fused, name), getattr(plain, name)
            assert got.dtype == want.dtype and got.shape == want.shape, name
            assert torch.equal(_bits_of(got), _bits_of(want)), name
        assert (fused.task is None) == (plain.task is None) == (not with_task)
        if with_task:
            assert torch.equal(fused.task, plain.task) and fused.task.dtype == torch.long
    assert nan_seen


def _filled_store(seed: int, capacity: int, episodes: int) -> ReplayStore:
    gen = torch.Generator().manual_seed(seed)
    store = ReplayStore(capacity, OBS, ACT, CPU)
    for episode in range(episodes):
        for step in range(int(torch.randint(1, 30, (1,), generator=gen))):
            store.add(_transition(episode % 3, episode, step, gen))
    return store


@pytest.mark.parametrize(("history", "with_task"), [(None, True), (4, False), (None, False)])
def test_members_gather_is_each_members_own_batch(history: int | None, with_task: bool) -> None:
    """:func:`buffers.gather_members` (a population's replay batches in one call) gives every
    member bit for bit the batch of its own draws (two stores, as ER's, or one), zeros after
    its samples up to the population's batch and for a member without draws, and windows of
    a shorter history (a transformer member's) at the end of the population's, zeros in
    front."""
    assert buffers._gather_kernel() is not None, "the compiled kernel does not build here"
    stores = [_filled_store(seed, 200, 30) for seed in range(3)]
    gen = torch.Generator().manual_seed(3)
    longest = None if history is None else history + 2
    draws = {
        0: ReplayDraws(
            [
                (stores[0], stores[0].sample_rows(20, gen)),
                (stores[1], stores[1].sample_rows(12, gen)),
            ],
            history,
            with_task,
        ),
        2: ReplayDraws([(stores[2], stores[2].sample_rows(9, gen))], longest, with_task),
    }
    fields = buffers.gather_members(draws, 4, 32, longest or 0)
    assert fields is not None
    names = ["obs", "action", "reward", "next_obs", "terminated"]
    names += ["task"] if with_task else []
    names += ["history", "next_history"] if history is not None else []
    assert sorted(fields) == sorted(names)
    for k in range(4):
        own = draws[k].batch() if k in draws else None
        n = 0 if own is None else len(own)
        for name in names:
            got = fields[name][k]
            assert got.shape[0] == 32, name
            assert not got[n:].any(), name  # padding: zeros
            if own is None:
                continue
            want = getattr(own, name)
            if name in ("history", "next_history"):
                missing = got.shape[1] - want.shape[1]
                assert not got[:n, :missing].any(), name
                got = got[:, missing:]
            assert got.dtype == want.dtype and torch.equal(_bits_of(got[:n]), _bits_of(want)), name


def test_kernel_gather_stops_at_a_corrupted_row_index() -> None:
    # CI machines have a C++ compiler (tests/models/test_gru.py): the kernel must be there.
    assert buffers._gather_kernel() is not None, "the compiled kernel does not build here"
    store = ReplayStore(8, OBS, ACT, CPU)
    _fill(store, [(0, 0, 5)])
    store.prev_src[2] = 10**6
    with pytest.raises(RuntimeError, match="row index is outside the store"):
        store.gather(torch.tensor([3]), 4, with_task=False)
    draws = ReplayDraws([(store, torch.tensor([3]))], 4, with_task=False)
    with pytest.raises(RuntimeError, match="row index is outside the store"):
        buffers.gather_members({0: draws}, 2, 4, 4)


def test_slot_rows_grow_and_writes_go_to_the_grown_tensor() -> None:
    """One-step episodes need a slot per row: the slot rows double several times (the row
    tensor is reallocated, and the CPU's numpy views with it), and every transition written
    before and after a growth gathers back exactly."""
    store = ReplayStore(100, OBS, ACT, CPU)
    start = store.rows.shape[0]
    gen = torch.Generator().manual_seed(5)
    log = {}
    for episode in range(100):
        t = _transition(0, episode, 0, gen)
        log[(episode, 0)] = t
        store.add(t)
    assert store.rows.shape[0] > start and store.slot_count() == 100
    _check_against_reference(store, log, 2)
    assert torch.equal(store.gather(torch.arange(100), None, False).next_obs[-1], t.next_obs)


def test_sample_rows_is_uniform_over_stored_rows_and_seeded() -> None:
    store = ReplayStore(50, OBS, ACT, CPU)
    _fill(store, [(0, 0, 10)])
    rows = store.sample_rows(20_000, torch.Generator().manual_seed(0))
    assert rows.min() >= 0 and rows.max() < 10  # never an unwritten row
    counts = torch.bincount(rows, minlength=10).float() / rows.numel()
    assert torch.allclose(counts, torch.full((10,), 0.1), atol=0.01)
    again = store.sample_rows(20_000, torch.Generator().manual_seed(0))
    assert torch.equal(rows, again)
    other = store.sample_rows(20_000, torch.Generator().manual_seed(1))
    assert not torch.equal(rows, other)


def test_sample_from_empty_store_raises() -> None:
    store = ReplayStore(5, OBS, ACT, CPU)
    with pytest.raises(RuntimeError, match="empty"):
        store.sample_rows(3, torch.Generator().manual_seed(0))


def test_clear_empties_and_forgets_episodes() -> None:
    store = ReplayStore(6, OBS, ACT, CPU)
    _fill(store, [(0, 0, 4), (0, 1, 4)])
    store.clear()
    assert len(store) == 0 and store.pos == 0
    assert torch.all(store.episode == -1)
    with pytest.raises(RuntimeError):
        store.sample_rows(1, torch.Generator().manual_seed(0))
    # After a clear, a new episode's window cannot reach stale rows of the old one.
    _fill(store, [(1, 5, 2)], seed=2)
    batch = store.gather(torch.tensor([0, 1]), 4, with_task=False)
    assert batch.history is not None
    assert torch.all(batch.history[0, :3] == 0) and torch.all(batch.history[1, :2] == 0)


def test_state_dict_round_trip_preserves_rows_and_order() -> None:
    store = ReplayStore(7, OBS, ACT, CPU)
    _fill(store, [(0, 0, 5), (1, 1, 6)])  # wraps: 11 rows into 7, episode 0 evicted
    state = store.state_dict()
    assert state["size"] == 6 and state["tail"] == 5
    assert all(
        isinstance(v, torch.Tensor) and v.device.type == "cpu"
        for k, v in state.items()
        if k not in ("size", "pos", "tail")
    )
    restored = ReplayStore(7, OBS, ACT, CPU)
    restored.load_state_dict(state)
    assert len(restored) == 6
    assert _rows(restored) == _rows(store)
    a_rows, b_rows = store.chronological_rows(), restored.chronological_rows()
    for name in ("obs", "action", "reward"):
        a, b = getattr(store, name)[a_rows], getattr(restored, name)[b_rows]
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    a_batch, b_batch = store.gather(a_rows, 1, False), restored.gather(b_rows, 1, False)
    torch.testing.assert_close(a_batch.next_obs, b_batch.next_obs, rtol=0, atol=0)
    torch.testing.assert_close(a_batch.history, b_batch.history, rtol=0, atol=0)
    # The physical layout is kept too (sampling indexes rows physically): same ring position.
    assert restored.pos == store.pos
    for name in ("obs", "episode", "step"):
        torch.testing.assert_close(getattr(store, name), getattr(restored, name), rtol=0, atol=0)
    # Windows are the same too.
    h_a = store.gather(store.chronological_rows(), 4, False).history
    h_b = restored.gather(restored.chronological_rows(), 4, False).history
    torch.testing.assert_close(h_a, h_b, rtol=0, atol=0)
    # Writing continues after the restored rows; once full, the oldest episode goes.
    _fill(restored, [(1, 2, 1)], seed=9)
    assert _rows(restored)[-1] == (1, 2, 0)
    assert _rows(restored)[:6] == _rows(store)
    _fill(restored, [(1, 3, 1)], seed=10)
    assert _rows(restored) == [(1, 2, 0), (1, 3, 0)]


def test_state_dict_of_partly_filled_store() -> None:
    store = ReplayStore(10, OBS, ACT, CPU)
    _fill(store, [(3, 0, 4)])
    restored = ReplayStore(10, OBS, ACT, CPU)
    restored.load_state_dict(store.state_dict())
    assert len(restored) == 4 and restored.pos == 4
    assert _rows(restored) == _rows(store)


# --- absorb: balanced FIFO --------------------------------------------------------------------


def test_absorb_without_overflow_appends_everything() -> None:
    old, new = ReplayStore(20, OBS, ACT, CPU), ReplayStore(20, OBS, ACT, CPU)
    _fill(old, [(0, 0, 3), (0, 1, 4)])
    _fill(new, [(1, 2, 5)], seed=1)
    expected = _rows(old) + _rows(new)
    obs = torch.cat([old.obs[:7], new.obs[:5]])
    old.absorb(new)
    assert _rows(old) == expected
    torch.testing.assert_close(old.obs[:12], obs, rtol=0, atol=0)
    _assert_compact_chronological(old)
    assert len(new) == 5  # absorb copies; the caller clears the source


def test_absorb_evicts_oldest_episode_of_largest_task() -> None:
    old, new = ReplayStore(20, OBS, ACT, CPU), ReplayStore(20, OBS, ACT, CPU)
    # Task 1 holds the oldest episode, but task 0 holds the most rows (15 vs 4).
    _fill(old, [(1, 0, 4), (0, 1, 5), (0, 2, 5), (0, 3, 5)])
    # Task 2 arrives with 11 rows: 30 in total, 10 too many.
    _fill(new, [(2, 4, 5), (2, 5, 6)], seed=1)
    old.absorb(new)
    _assert_compact_chronological(old)
    assert len(old) == 20
    # Task 0 (15) loses its oldest episode 1; then task 2 (11 > 10) loses its oldest, episode 4.
    # Plain FIFO would have dropped episode 0 (task 1) first.
    assert sorted(_episodes(old)) == [0, 2, 3, 5]
    assert _count_by_task(old) == {0: 10, 1: 4, 2: 6}
    assert all(steps == list(range(len(steps))) for steps in _episodes(old).values())


def test_absorb_evicts_from_the_incoming_task_when_it_is_largest() -> None:
    old, new = ReplayStore(12, OBS, ACT, CPU), ReplayStore(12, OBS, ACT, CPU)
    _fill(old, [(0, 0, 3), (1, 1, 3)])
    _fill(new, [(2, 2, 3), (2, 3, 3), (2, 4, 3), (2, 5, 3)], seed=1)  # 12 rows of task 2
    old.absorb(new)  # 18 rows, 6 too many
    _assert_compact_chronological(old)
    assert sorted(_episodes(old)) == [0, 1, 4, 5]
    assert _count_by_task(old) == {0: 3, 1: 3, 2: 6}


def test_absorb_drops_whole_episodes_even_when_that_leaves_room() -> None:
    old, new = ReplayStore(10, OBS, ACT, CPU), ReplayStore(10, OBS, ACT, CPU)
    _fill(old, [(0, 0, 4), (0, 1, 4)])
    _fill(new, [(1, 2, 4)], seed=1)
    old.absorb(new)  # 12 rows, 2 too many, from task 0 (8 rows vs 4): episode 0 goes whole
    _assert_compact_chronological(old)
    assert len(old) == 8
    assert _episodes(old) == {1: [0, 1, 2, 3], 2: [0, 1, 2, 3]}
    # Every kept row still has its full window; no row of another episode leaks in (through
    # the ring: row 0 minus one is row 9).
    batch = old.gather(torch.arange(len(old)), 4, with_task=False)
    assert batch.history is not None
    assert torch.all(batch.history[0, :3] == 0)  # episode 1, step 0
    torch.testing.assert_close(batch.history[3, 0, :OBS], old.obs[0])  # step 3 sees step 0
    assert torch.all(batch.history[4, :3] == 0)  # episode 2, step 0


def test_absorb_of_an_episode_longer_than_capacity_keeps_its_newest_rows() -> None:
    old, new = ReplayStore(10, OBS, ACT, CPU), ReplayStore(20, OBS, ACT, CPU)
    _fill(new, [(0, 0, 14)])
    old.absorb(new)
    assert len(old) == 10 and old.pos == 0
    _assert_compact_chronological(old)
    assert _episodes(old) == {0: list(range(4, 14))}
    # Row j holds step 4 + j; only rows 0..j of it are left, so the window of length 10 holds
    # j + 1 tuples: the ring must not wrap row 0 onto the later steps in rows 9, 8, ...
    batch = old.gather(torch.arange(10), 10, with_task=False)
    assert batch.history is not None
    for j in range(10):
        filled = (batch.history[j] != 0).any(-1)
        assert torch.equal(filled, torch.arange(10) >= 9 - j), j
        torch.testing.assert_close(batch.history[j, 10 - 1 - j :, :OBS], old.obs[: j + 1])


def _naive_balanced_fifo(
    segments: list[tuple[int, int, int]], capacity: int
) -> list[tuple[int, int, int]]:
    """Reference eviction over ``(task, episode, length)`` segments; returns kept
    ``(task, episode, first_kept_step)``. Largest task first, ties to the lowest task id;
    whole episodes, except the last one left, which is trimmed."""
    first = {ep: 0 for _, ep, _ in segments}
    excess = sum(n for *_, n in segments) - capacity
    while excess > 0:
        counts: dict[int, int] = {}
        for task, ep, n in segments:
            counts[task] = counts.get(task, 0) + max(n - first[ep], 0)
        task = min(counts, key=lambda t: (-counts[t], t))
        ep, n = next((e, n) for t, e, n in segments if t == task and first[e] < n)
        left = sum(1 for _, e, m in segments if first[e] < m)
        drop = n - first[ep] if left > 1 else excess
        first[ep] += drop
        excess -= drop
    return [(t, e, first[e]) for t, e, n in segments if first[e] < n]


@pytest.mark.parametrize("seed", range(12))
def test_balanced_fifo_matches_reference_on_random_layouts(seed: int) -> None:
    rng = random.Random(seed)
    segments = [(rng.randrange(4), ep, rng.randint(1, 9)) for ep in range(rng.randint(3, 15))]
    total = sum(n for *_, n in segments)
    capacity = rng.randint(1, total)
    episode = torch.tensor([ep for _, ep, n in segments for _ in range(n)])
    task = torch.tensor([t for t, _, n in segments for _ in range(n)])
    keep = _balanced_fifo_keep(episode, task, capacity)
    longest = max(n for *_, n in segments)
    assert capacity - longest < keep.numel() <= capacity  # short by less than one episode
    assert torch.all(keep[1:] > keep[:-1])  # ascending: chronological order kept
    starts = {}
    pos = 0
    for _, ep, n in segments:
        starts[ep] = pos
        pos += n
    length = {ep: n for _, ep, n in segments}
    got = []
    for ep in dict.fromkeys(episode[keep].tolist()):
        rows = keep[episode[keep] == ep].tolist()
        got.append((int(task[rows[0]]), ep, rows[0] - starts[ep]))
        # A kept episode is a suffix of it: contiguous up to its last row.
        assert rows == list(range(rows[0], starts[ep] + length[ep]))
    assert got == _naive_balanced_fifo(segments, capacity)
    # Whole episodes only: an episode is kept in part only when it is the last one left.
    partial = [first for _, _, first in got if first > 0]
    assert not partial or (len(got) == 1 and keep.numel() == capacity)


def test_repeated_absorbs_stay_balanced_and_within_capacity() -> None:
    """ER's use: the current store moves into the old one at every task switch."""
    capacity, ep_len = 60, 10
    old = ReplayStore(capacity, OBS, ACT, CPU)
    ep = 0
    for task in range(6):
        current = ReplayStore(capacity, OBS, ACT, CPU)
        episodes = []
        for _ in range(4):
            episodes.append((task, ep, ep_len))
            ep += 1
        _fill(current, episodes, seed=task)
        old.absorb(current)
        _assert_compact_chronological(old)
        assert len(old) == min(capacity, 40 * (task + 1))
        counts = _count_by_task(old)
        assert set(counts) == set(range(task + 1)), "a task was evicted entirely"
        assert max(counts.values()) - min(counts.values()) <= ep_len
        for steps in _episodes(old).values():  # whole episodes only (60 = 6 x 10)
            assert steps == list(range(ep_len))


# --- each observation stored once: gather against the transitions as added -------------------


def _reference_batch(
    store: ReplayStore, log: dict[tuple[int, int], Transition], h: int
) -> dict[str, torch.Tensor]:
    """What ``gather`` of every stored row must return, built from the added transitions alone:
    window position ``k`` of a row at step ``s`` holds step ``s - (h-1-k)`` of its episode if
    that step is still stored, else zeros."""
    from tacrl.models.history import make_tuples

    rows = store.chronological_rows()
    keys = list(zip(store.episode[rows].tolist(), store.step[rows].tolist(), strict=True))
    stored = set(keys)

    def tup(obs: torch.Tensor, action: torch.Tensor, reward: float) -> torch.Tensor:
        return make_tuples(obs[None], action[None], torch.tensor([reward]))[0]

    names = ("obs", "next_obs", "history", "next", "valid")
    out: dict[str, list[torch.Tensor]] = {n: [] for n in names}
    for e, s in keys:
        t = log[(e, s)]
        window = torch.zeros(h, OBS + ACT + 1)
        valid = torch.tensor([(e, s - (h - 1 - pos)) in stored for pos in range(h)])
        for pos in range(h):
            if valid[pos]:
                w = log[(e, s - (h - 1 - pos))]
                zero = w.step == 0
                prev_action = torch.zeros(ACT) if zero else w.prev_action
                window[pos] = tup(w.obs, prev_action, 0.0 if zero else w.prev_reward)
        out["obs"].append(t.obs)
        out["next_obs"].append(t.next_obs)
        out["history"].append(window)
        out["next"].append(torch.cat([window[1:], tup(t.next_obs, t.action, t.reward)[None]]))
        out["valid"].append(valid)
    return {n: torch.stack(v) for n, v in out.items()}


def _check_against_reference(
    store: ReplayStore, log: dict[tuple[int, int], Transition], h: int
) -> None:
    if len(store) == 0:
        return
    rows = store.chronological_rows()
    batch = store.gather(rows, h, with_task=True)
    ref = _reference_batch(store, log, h)
    assert batch.history is not None and batch.next_history is not None
    assert batch.task is not None
    for got, name in ((batch.obs, "obs"), (batch.next_obs, "next_obs")):
        assert torch.equal(got.view(torch.int32), ref[name].view(torch.int32)), name
    # Bit for bit where the window holds a tuple; padding is zero (of either sign: it is a
    # product with the mask).
    valid = ref["valid"]
    next_valid = torch.cat([valid[:, 1:], torch.ones_like(valid[:, :1])], dim=1)
    for got, want, mask in (
        (batch.history, ref["history"], valid),
        (batch.next_history, ref["next"], next_valid),
    ):
        assert torch.equal(got[mask].view(torch.int32), want[mask].view(torch.int32))
        assert torch.all(got[~mask] == 0)
    keys = zip(store.episode[rows].tolist(), store.step[rows].tolist(), strict=True)
    expected = [(log[k].task, log[k].terminated, log[k].reward) for k in keys]
    got = list(zip(batch.task.tolist(), batch.terminated.bool().tolist(), strict=True))
    assert got == [(task, term) for task, term, _ in expected]
    rewards = torch.tensor([r for *_, r in expected])
    assert torch.equal(batch.reward, rewards)


@pytest.mark.parametrize("kernel", [True, False], ids=["kernel-gather", "torch-gather"])
@pytest.mark.parametrize("numpy_writes", [True, False], ids=["numpy-writes", "tensor-writes"])
@pytest.mark.parametrize("continuous", [True, False])
@pytest.mark.parametrize("seed", range(12))
def test_gather_matches_the_added_transitions_through_eviction_and_absorb(
    seed: int, continuous: bool, numpy_writes: bool, kernel: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Random episode lengths (some longer than the stores), episodes cut by task switches,
    ring eviction, balanced FIFO absorbs and state round trips: every stored row's obs,
    next_obs, windows, task, reward and terminated are those of the transition as added.
    ``continuous``: each transition starts where the previous one of its episode ended (as in a
    run); otherwise some do not, and the store must keep what the neighbours cannot give.
    ``numpy_writes``: ``add`` writes through numpy views (the CPU's path) or through the
    tensors (any other device's path, taken here on the CPU). ``kernel``: windows gathered by
    the compiled kernel (the CPU's default) or by the torch ops (any other device's path)."""
    if not numpy_writes:
        monkeypatch.setattr(ReplayStore, "_on_host", lambda self: False)
    if not kernel:
        monkeypatch.setattr(buffers, "_gather_kernel", lambda: None)
    else:
        assert buffers._gather_kernel() is not None, "the compiled kernel does not build here"
    rng = random.Random(seed)
    gen = torch.Generator().manual_seed(seed)
    h = rng.choice([1, 3, 6])
    current = ReplayStore(rng.choice([1, 2, 3, rng.randint(5, 40)]), OBS, ACT, CPU)
    old = ReplayStore(rng.choice([1, 2, rng.randint(5, 40)]), OBS, ACT, CPU)
    log: dict[tuple[int, int], Transition] = {}
    episode = 0
    for task in range(rng.randint(2, 5)):
        steps_left = rng.randint(1, 80)
        while steps_left > 0:
            length = rng.choice([1, 2, rng.randint(1, 12), rng.randint(30, 60)])
            obs = torch.randn(OBS, generator=gen)
            prev_action, prev_reward = torch.zeros(ACT), 0.0
            for step in range(length):
                if steps_left == 0:  # the task switch cuts the episode
                    break
                steps_left -= 1
                if not continuous and rng.random() < 0.2:
                    obs = torch.randn(OBS, generator=gen)
                    prev_action = torch.randn(ACT, generator=gen)
                    prev_reward = rng.choice([0.0, -0.0, 1.5])
                t = Transition(
                    obs=obs,
                    action=torch.rand(ACT, generator=gen) * 2 - 1,
                    reward=rng.choice([float(torch.randn((), generator=gen)), 0.0, -0.0]),
                    next_obs=torch.randn(OBS, generator=gen),
                    terminated=step == length - 1 and rng.random() < 0.5,
                    task=task,
                    episode=episode,
                    step=step,
                    prev_action=prev_action,
                    prev_reward=prev_reward,
                )
                log[(episode, step)] = t
                current.add(t)
                obs, prev_action, prev_reward = t.next_obs, t.action, t.reward
                if rng.random() < 0.1:
                    _check_against_reference(current, log, h)
                if rng.random() < 0.05:  # resume mid-episode: adding goes on where it stopped
                    current = _round_trip(current)
            episode += 1
        _check_against_reference(current, log, h)
        if continuous:  # one slot per stored episode (its last row) and at most one more
            episodes = set(current.episode[current.chronological_rows()].tolist())
            assert current.slot_count() <= len(episodes) + 1
        old.absorb(current)
        _check_against_reference(old, log, h)
        old = _round_trip(old)
        _check_against_reference(old, log, h)
        current.clear()


def _round_trip(store: ReplayStore) -> ReplayStore:
    """A new store loaded from the state of ``store``."""
    restored = ReplayStore(store.capacity, OBS, ACT, CPU)
    restored.load_state_dict(store.state_dict())
    return restored
