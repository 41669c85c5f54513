"""Continual-learning strategies: what each keeps, and what each batch is made of."""

from __future__ import annotations

import math

import pytest
import torch

from tacrl.agents.sac import SAC
from tacrl.buffers import Transition
from tacrl.config import SACConfig, StrategyConfig
from tacrl.models.networks import ModelSpec
from tacrl.strategies import STRATEGIES, ExperienceReplay, Strategy

OBS, ACT, TASKS = 2, 2, 5
CPU = torch.device("cpu")


def _make_agent_factory(encoder: str = "taskid", history_length: int = 1):
    spec = ModelSpec(encoder, "single", (8,), context_size=4, history_length=history_length)
    config = SACConfig(auto_entropy=True, max_grad_norm=1.0)

    def make_agent() -> SAC:
        return SAC(OBS, ACT, spec, config, TASKS, CPU)

    return make_agent


def _strategy(
    name: str,
    replay_cap: float = 0.8,
    buffer_size: int = 10_000,
    encoder: str = "taskid",
    seed: int = 0,
) -> Strategy:
    torch.manual_seed(seed)
    return STRATEGIES[name](
        StrategyConfig(name=name, replay_cap=replay_cap, buffer_size=buffer_size),
        _make_agent_factory(encoder, history_length=3),
        TASKS,
        OBS,
        ACT,
        CPU,
        torch.Generator().manual_seed(seed),
    )


class Collector:
    """Feeds whole episodes into a strategy as the runner does (unique episode ids)."""

    def __init__(self, seed: int = 0) -> None:
        self.gen = torch.Generator().manual_seed(seed)
        self.next_episode = 0

    def episodes(self, strategy: Strategy, task: int, count: int, length: int = 10) -> None:
        for _ in range(count):
            prev_a, prev_r = torch.zeros(ACT), 0.0
            for t in range(length):
                action = torch.rand(ACT, generator=self.gen) * 2 - 1
                reward = float(torch.randn((), generator=self.gen))
                strategy.store(
                    Transition(
                        obs=torch.randn(OBS, generator=self.gen),
                        action=action,
                        reward=reward,
                        next_obs=torch.randn(OBS, generator=self.gen),
                        terminated=False,
                        task=task,
                        episode=self.next_episode,
                        step=t,
                        prev_action=prev_a,
                        prev_reward=prev_r,
                    )
                )
                prev_a, prev_r = action, reward
            self.next_episode += 1


def _continual(strategy: Strategy, tasks: int, episodes_per_task: int = 5) -> None:
    collector = Collector()
    for task in range(tasks):
        if task > 0:
            strategy.on_task_start(task, step=0)
        collector.episodes(strategy, task, episodes_per_task)


def test_registry_names() -> None:
    assert set(STRATEGIES) == {"finetuning", "er", "mtl", "independent", "er-ta"}
    for name, cls in STRATEGIES.items():
        assert cls.name == name


def test_finetuning_empties_its_buffer_at_each_task_start() -> None:
    strategy = _strategy("finetuning")
    collector = Collector()
    collector.episodes(strategy, 0, 3)
    assert strategy.num_stored() == 30
    strategy.on_task_start(1, step=0)
    assert strategy.num_stored() == 0
    collector.episodes(strategy, 1, 2)
    assert strategy.num_stored() == 20
    batch = strategy.sample_batch(256)
    assert batch.task is not None and torch.all(batch.task == 1)


@pytest.mark.parametrize("beta", [1.0, 0.8, 0.5])
@pytest.mark.parametrize("n", [2, 3, 5])
@pytest.mark.parametrize("batch_size", [7, 64])
def test_er_old_share_is_min_of_task_fraction_and_cap(beta: float, n: int, batch_size: int) -> None:
    strategy = _strategy("er", replay_cap=beta, seed=n)
    assert isinstance(strategy, ExperienceReplay)
    _continual(strategy, n)
    share = min((n - 1) / n, beta)
    assert strategy.old_share() == pytest.approx(share)
    expected = batch_size * share
    draws = 500 if batch_size == 7 else 50
    old_counts = []
    for _ in range(draws):
        batch = strategy.sample_batch(batch_size)
        assert len(batch) == batch_size and batch.task is not None
        old = batch.task < n - 1
        old_counts.append(int(old.sum()))
        # Stochastic rounding: always floor or ceil of the expected count.
        assert math.floor(expected) <= old_counts[-1] <= math.ceil(expected)
    mean = sum(old_counts) / draws
    frac = expected - math.floor(expected)
    # Standard error of the mean of a Bernoulli(frac) rounding, plus a floor for frac = 0.
    tolerance = 5 * math.sqrt(frac * (1 - frac) / draws) + 1e-9
    assert abs(mean - expected) <= tolerance, (mean, expected)


def test_er_stochastic_rounding_is_unbiased_for_fractional_counts() -> None:
    """b * share = 7 * 0.5 = 3.5: half the batches take 3 old rows, half take 4."""
    strategy = _strategy("er", replay_cap=0.5, seed=11)
    _continual(strategy, 3)
    counts = [int((strategy.sample_batch(7).task < 2).sum()) for _ in range(1500)]
    assert set(counts) == {3, 4}
    assert sum(counts) / len(counts) == pytest.approx(3.5, abs=0.05)


def test_er_old_rows_cover_every_old_task_uniformly() -> None:
    strategy = _strategy("er", replay_cap=1.0, seed=5)
    _continual(strategy, 4)  # equal data per task: beta = 1 is uniform over all data
    tasks = torch.cat([strategy.sample_batch(128).task for _ in range(200)])
    freq = torch.bincount(tasks, minlength=4).float() / tasks.numel()
    assert torch.allclose(freq, torch.full((4,), 0.25), atol=0.02)


def test_er_with_zero_cap_replays_only_current_data() -> None:
    strategy = _strategy("er", replay_cap=0.0, seed=1)
    _continual(strategy, 3)
    assert len(strategy.old_store) == 100
    for _ in range(50):
        batch = strategy.sample_batch(33)
        assert torch.all(batch.task == 2)


def test_er_first_task_uses_current_store_only() -> None:
    strategy = _strategy("er", replay_cap=0.8)
    Collector().episodes(strategy, 0, 2)
    assert strategy.old_share() == 0.0
    assert torch.all(strategy.sample_batch(50).task == 0)


def test_er_right_after_a_switch_samples_old_data() -> None:
    strategy = _strategy("er", replay_cap=0.8)
    collector = Collector()
    collector.episodes(strategy, 0, 2)
    strategy.on_task_start(1, step=0)
    assert len(strategy.store_) == 0 and len(strategy.old_store) == 20
    batch = strategy.sample_batch(16)
    assert len(batch) == 16 and torch.all(batch.task == 0)


def test_er_keeps_old_data_within_buffer_size_and_balanced() -> None:
    strategy = _strategy("er", replay_cap=1.0, buffer_size=60)
    assert isinstance(strategy, ExperienceReplay)
    collector = Collector()
    for task in range(5):
        if task > 0:
            strategy.on_task_start(task, step=0)
        collector.episodes(strategy, task, 4)  # 40 rows per task
        assert len(strategy.store_) <= 60 and len(strategy.old_store) <= 60
    old_tasks = strategy.old_store.task[: len(strategy.old_store)]
    counts = torch.bincount(old_tasks, minlength=4)
    assert len(strategy.old_store) == 60
    assert torch.all(counts > 0), "an old task was evicted entirely"
    assert int(counts.max() - counts.min()) <= 10  # one episode of slack
    assert strategy.num_stored() == 100


def test_er_batches_carry_history_windows_for_history_models() -> None:
    strategy = _strategy("er", replay_cap=0.8, encoder="rnn", seed=2)
    _continual(strategy, 2)
    batch = strategy.sample_batch(32)
    assert batch.task is None  # a task-agnostic model never sees the task ID
    assert batch.history is not None and batch.history.shape == (32, 3, OBS + ACT + 1)
    assert batch.next_history is not None
    strategy.agent.update(batch)  # the batch is what SAC consumes


def test_er_state_dict_round_trip() -> None:
    strategy = _strategy("er", replay_cap=0.8, seed=3)
    _continual(strategy, 3)
    restored = _strategy("er", replay_cap=0.8, seed=3)
    restored.load_state_dict(strategy.state_dict())
    assert restored.tasks_seen == 3 and restored.old_share() == strategy.old_share()
    assert len(restored.old_store) == len(strategy.old_store)
    assert len(restored.store_) == len(strategy.store_)
    restored.generator.manual_seed(9)
    strategy.generator.manual_seed(9)
    a, b = strategy.sample_batch(40), restored.sample_batch(40)
    torch.testing.assert_close(a.obs, b.obs, rtol=0, atol=0)


def test_mtl_single_buffer_sampled_uniformly() -> None:
    strategy = _strategy("mtl", seed=4)
    assert not hasattr(strategy, "old_store")
    collector = Collector()
    for k in range(9):  # round-robin episodes over 3 tasks, unequal lengths per task
        task = k % 3
        collector.episodes(strategy, task, 1, length=(5, 10, 15)[task])
    assert strategy.num_stored() == 90
    tasks = torch.cat([strategy.sample_batch(128).task for _ in range(200)])
    freq = torch.bincount(tasks, minlength=3).float() / tasks.numel()
    assert torch.allclose(freq, torch.tensor([1 / 6, 2 / 6, 3 / 6]), atol=0.02)


def test_sampling_is_seeded() -> None:
    first, second = _strategy("er", seed=7), _strategy("er", seed=7)
    _continual(first, 3)
    _continual(second, 3)
    for _ in range(5):
        a, b = first.sample_batch(17), second.sample_batch(17)
        torch.testing.assert_close(a.obs, b.obs, rtol=0, atol=0)
        assert torch.equal(a.task, b.task)
