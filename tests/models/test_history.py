"""The history window: acting side (RollingHistory) and training side (ReplayStore.gather) agree.

Episodes are simulated as the runner does it: ``start_episodes`` at an episode start, one
``Transition`` stored per step with ``prev_*`` zero at the start, then ``push(s', a, r)``. The
windows are also checked against a from-first-principles construction of
``tuple_i = (s_i, a_{i-1}, r_{i-1})``, zero-padded before the episode start.
"""

from __future__ import annotations

from dataclasses import dataclass

import pytest
import torch

from tacrl.buffers import ReplayStore, Transition
from tacrl.models.history import RollingHistory, make_tuples, tuple_dim

OBS, ACT = 3, 2
CPU = torch.device("cpu")


@dataclass
class Step:
    episode: int
    step: int
    window: torch.Tensor  # acting window before the step, [h, D]
    next_window: torch.Tensor  # acting window after the step, [h, D]


def _reference_window(
    obs: list[torch.Tensor], actions: list[torch.Tensor], rewards: list[float], t: int, h: int
) -> torch.Tensor:
    """Window ending at step ``t`` built directly from the definition (independent of tacrl)."""
    window = torch.zeros(h, tuple_dim(OBS, ACT))
    for k in range(h):
        i = t - (h - 1 - k)
        if i < 0:
            continue
        a_prev = actions[i - 1] if i > 0 else torch.zeros(ACT)
        r_prev = rewards[i - 1] if i > 0 else 0.0
        window[k] = torch.cat([obs[i], a_prev, torch.tensor([r_prev])])
    return window


def _simulate(
    lengths: list[int], h: int, capacity: int, seed: int
) -> tuple[ReplayStore, list[Step], list[torch.Tensor]]:
    """Run episodes of ``lengths``; returns the store, one record per step (in write order) and
    the first-principles windows at every step (``refs[n]`` is ``[2, h, D]``: before, after)."""
    gen = torch.Generator().manual_seed(seed)
    store = ReplayStore(capacity, OBS, ACT, CPU)
    history = RollingHistory(1, h, OBS, ACT, CPU)
    records: list[Step] = []
    refs: list[torch.Tensor] = []
    for ep, length in enumerate(lengths):
        obs = [torch.randn(OBS, generator=gen)]
        actions: list[torch.Tensor] = []
        rewards: list[float] = []
        history.start_episodes(slice(None), obs[0].unsqueeze(0))
        prev_action, prev_reward = torch.zeros(ACT), 0.0
        for t in range(length):
            before = history.window[0].clone()
            action = torch.rand(ACT, generator=gen) * 2 - 1
            reward = float(torch.randn((), generator=gen))
            next_obs = torch.randn(OBS, generator=gen)
            store.add(
                Transition(
                    obs=obs[t],
                    action=action,
                    reward=reward,
                    next_obs=next_obs,
                    terminated=t == length - 1 and ep % 2 == 0,
                    task=ep % 2,
                    episode=ep,
                    step=t,
                    prev_action=prev_action,
                    prev_reward=prev_reward,
                )
            )
            history.push(next_obs.unsqueeze(0), action.unsqueeze(0), torch.tensor([reward]))
            obs.append(next_obs)
            actions.append(action)
            rewards.append(reward)
            prev_action, prev_reward = action, reward
            records.append(Step(ep, t, before, history.window[0].clone()))
            refs.append(
                torch.stack(
                    [
                        _reference_window(obs, actions, rewards, t, h),
                        _reference_window(obs, actions, rewards, t + 1, h),
                    ]
                )
            )
    return store, records, refs


LENGTHS = [1, 4, 7, 2, 10, 3]


@pytest.mark.parametrize("h", [1, 3, 12])
def test_gathered_windows_equal_acting_windows(h: int) -> None:
    total = sum(LENGTHS)
    store, records, refs = _simulate(LENGTHS, h, capacity=total + 5, seed=h)
    rows = torch.arange(total)
    batch = store.gather(rows, h, with_task=False)
    assert batch.task is None
    assert batch.history is not None and batch.next_history is not None
    assert batch.history.shape == (total, h, tuple_dim(OBS, ACT))
    for n, rec in enumerate(records):
        # The acting side follows the definition...
        torch.testing.assert_close(rec.window, refs[n][0], rtol=0, atol=0)
        torch.testing.assert_close(rec.next_window, refs[n][1], rtol=0, atol=0)
        # ...and the training side sees exactly what the agent saw when acting.
        torch.testing.assert_close(batch.history[n], rec.window, rtol=0, atol=0)
        torch.testing.assert_close(batch.next_history[n], rec.next_window, rtol=0, atol=0)


@pytest.mark.parametrize("h", [3, 12])
def test_windows_are_zero_padded_at_episode_starts(h: int) -> None:
    store, records, _ = _simulate(LENGTHS, h, capacity=100, seed=1)
    batch = store.gather(torch.arange(len(records)), h, with_task=False)
    assert batch.history is not None and batch.next_history is not None
    for n, rec in enumerate(records):
        filled = (batch.history[n] != 0).any(-1)
        # Exactly the last min(t+1, h) positions hold tuples; everything older is padding.
        expected = torch.arange(h) >= h - min(rec.step + 1, h)
        assert torch.equal(filled, expected), (rec.episode, rec.step)
        filled_next = (batch.next_history[n] != 0).any(-1)
        assert torch.equal(filled_next, torch.arange(h) >= h - min(rec.step + 2, h))
        if rec.step == 0:
            # First step: (s_0, a_{-1} = 0, r_{-1} = 0).
            assert torch.all(batch.history[n, -1, OBS:] == 0)


def test_h1_window_is_the_current_tuple() -> None:
    store, records, _ = _simulate(LENGTHS, 1, capacity=100, seed=2)
    rows = torch.arange(len(records))
    batch = store.gather(rows, 1, with_task=True)
    assert batch.history is not None and batch.next_history is not None
    # h = 1: the window is the current tuple, the next window the newest one.
    torch.testing.assert_close(batch.history[:, 0], torch.stack([r.window[-1] for r in records]))
    expected_next = make_tuples(batch.next_obs, store.action[rows], store.reward[rows])
    torch.testing.assert_close(batch.next_history[:, 0], expected_next, rtol=0, atol=0)
    torch.testing.assert_close(
        batch.next_history[:, 0], torch.stack([r.next_window[-1] for r in records])
    )
    assert batch.task is not None
    assert batch.task.tolist() == [r.episode % 2 for r in records]


def test_gather_without_history_leaves_windows_unset() -> None:
    store, _, _ = _simulate([3, 2], 4, capacity=10, seed=3)
    batch = store.gather(torch.tensor([0, 4, 2]), None, with_task=False)
    assert batch.history is None and batch.next_history is None
    torch.testing.assert_close(batch.obs, store.obs[[0, 4, 2]])


@pytest.mark.parametrize("lengths", [[4, 10, 2, 6, 3], [4, 2, 6, 3, 10]])
@pytest.mark.parametrize(("capacity", "h"), [(7, 12), (9, 4), (5, 3), (13, 16)])
def test_ring_overwrite_never_mixes_episodes(lengths: list[int], capacity: int, h: int) -> None:
    """After the ring wraps, a window holds the true tuple of its own episode or zeros, never
    a tuple from another episode (nor a newer tuple of the same, longer-than-capacity, one:
    the 10-step episode is longer than some capacities). Whole-episode eviction makes every
    window equal to the acting window, except in an episode longer than the ring."""
    store, records, refs = _simulate(lengths, h, capacity=capacity, seed=capacity)
    total = len(records)
    # Reference eviction: a full ring drops its oldest episode whole, or only the oldest row
    # when that episode is the only one stored.
    kept: list[tuple[int, int]] = []
    for rec in records:
        if len(kept) == capacity:
            oldest = kept[0][0]
            n = sum(1 for e, _ in kept if e == oldest)
            del kept[: 1 if n == len(kept) else n]
        kept.append((rec.episode, rec.step))
    alive = set(kept)
    assert total > capacity and len(store) == len(kept)
    assert {(r.episode, r.step) for r in records} - alive  # the ring did evict
    write_row = {(r.episode, r.step): n % capacity for n, r in enumerate(records)}
    for n, rec in enumerate(records):
        if (rec.episode, rec.step) not in alive:
            continue
        row = torch.tensor([write_row[(rec.episode, rec.step)]])
        batch = store.gather(row, h, with_task=False)
        assert batch.history is not None and batch.next_history is not None
        expected = refs[n][0].clone()
        expected_next = refs[n][1].clone()
        for k in range(h):
            i = rec.step - (h - 1 - k)
            if i >= 0 and (rec.episode, i) not in alive:
                expected[k] = 0.0  # that tuple was evicted: padding, not someone else's data
            j = i + 1  # the next window is shifted by one step
            if 0 <= j <= rec.step and (rec.episode, j) not in alive:
                expected_next[k] = 0.0
        torch.testing.assert_close(batch.history[0], expected, rtol=0, atol=0)
        torch.testing.assert_close(batch.next_history[0], expected_next, rtol=0, atol=0)
        if lengths[rec.episode] <= capacity:
            # Its episode fits in the ring, so it was kept whole: the acting window exactly.
            torch.testing.assert_close(batch.history[0], rec.window, rtol=0, atol=0)
            torch.testing.assert_close(batch.next_history[0], rec.next_window, rtol=0, atol=0)


def test_rolling_history_parallel_envs_restart_independently() -> None:
    gen = torch.Generator().manual_seed(4)
    hist = RollingHistory(2, 3, OBS, ACT, CPU)
    first = torch.randn(2, OBS, generator=gen)
    hist.start_episodes(slice(None), first)
    for _ in range(2):
        hist.push(
            torch.randn(2, OBS, generator=gen),
            torch.randn(2, ACT, generator=gen),
            torch.randn(2, generator=gen),
        )
    kept = hist.window[1].clone()
    restart = torch.randn(1, OBS, generator=gen)
    hist.start_episodes(torch.tensor([0]), restart)
    assert torch.all(hist.window[0, :2] == 0)
    torch.testing.assert_close(hist.window[0, 2, :OBS], restart[0])
    assert torch.all(hist.window[0, 2, OBS:] == 0)
    torch.testing.assert_close(hist.window[1], kept, rtol=0, atol=0)
