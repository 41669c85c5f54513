"""ER-TA / 3RL-TA: replay without task boundaries, and the guarantee that nothing is told."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pandas as pd
import pytest
import torch

from tacrl.buffers import UNKNOWN_TASK, ReplayStore, Transition
from tacrl.cli import main
from tacrl.config import RunConfig, StrategyConfig
from tacrl.errors import ConfigError
from tacrl.registry import METHODS, resolve
from tacrl.runner import Runner
from tacrl.strategies import TaskAgnosticReplay

CPU = torch.device("cpu")


def _config(method: str = "er-ta", model: str | None = None, **strategy: object) -> RunConfig:
    cfg = RunConfig(method=method, total_steps=120, seed=2, torch_threads=1)
    cfg.benchmark.num_tasks, cfg.benchmark.dims, cfg.benchmark.episode_length = 3, 2, 10
    cfg.model.hidden_sizes, cfg.model.history_length, cfg.model.context_size = [16, 16], 3, 4
    if model is not None:
        from tacrl.registry import MODELS

        cfg.model.encoder, cfg.model.head = MODELS[model]
    cfg.sac.batch_size, cfg.sac.warmup_steps, cfg.sac.burnin_steps = 16, 10, 10
    cfg.eval.every, cfg.eval.episodes = 40, 1
    cfg.log_every = 10
    for key, value in strategy.items():
        setattr(cfg.strategy, key, value)
    return cfg


@pytest.mark.parametrize(
    ("method", "model"), [("er-ta", None), ("3rl-ta", None), ("er-ta", "tamh"), ("er-ta", "tx")]
)
def test_no_component_receives_the_task_or_a_switch(method: str, model: str | None) -> None:
    runner = Runner(_config(method, model), progress=False)
    strategy = runner.strategy
    assert isinstance(strategy, TaskAgnosticReplay)
    assert not strategy.uses_boundaries and not strategy.receives_task
    seen_tasks: list[object] = []
    hook_calls: list[str] = []
    batches_with_task: list[bool] = []
    store, draw = strategy.store, strategy.draw_rows

    def spy_store(transition: Transition) -> None:
        seen_tasks.append(transition.task)
        store(transition)

    def spy_draw(batch_size: int):  # type: ignore[no-untyped-def]
        draws = draw(batch_size)
        batches_with_task.append(draws.with_task or draws.batch().task is not None)
        return draws

    strategy.store = spy_store  # type: ignore[method-assign]
    strategy.draw_rows = spy_draw  # type: ignore[method-assign]
    strategy.on_task_start = lambda *a: hook_calls.append("on_task_start")  # type: ignore[method-assign]
    strategy.agent_for_task = lambda *a: hook_calls.append("agent_for_task")  # type: ignore[method-assign]
    summary = runner.run().summary
    assert set(seen_tasks) == {None} and len(seen_tasks) == 120
    assert hook_calls == []
    assert batches_with_task and not any(batches_with_task)
    assert set(strategy.store_.task[: len(strategy.store_)].tolist()) == {UNKNOWN_TASK}
    assert summary["task_switches"] == [] and summary["task_boundaries"] == [0, 40, 80]
    assert runner.config.task_info == "none"
    # The scenario still switches tasks: the runs are evaluated on all three.
    metrics = pd.DataFrame(runner.metrics_rows)
    assert list(metrics["current_task"]) == [0, 1, 2]
    assert {f"return_task_{t}" for t in range(3)} <= set(metrics.columns)


def _filled(capacity: int, episodes: int, length: int) -> TaskAgnosticReplay:
    strategy = TaskAgnosticReplay(
        StrategyConfig(name="er-ta", replay_cap=0.8, buffer_size=capacity, recent_steps=50),
        lambda: Runner(_config(), progress=False).strategy.agent,
        1,
        2,
        2,
        CPU,
        torch.Generator().manual_seed(0),
    )
    gen = torch.Generator().manual_seed(1)
    for ep in range(episodes):
        for t in range(length):
            strategy.store(
                Transition(
                    obs=torch.full((2,), float(ep * length + t)),  # the row's arrival index
                    action=torch.rand(2, generator=gen),
                    reward=0.0,
                    next_obs=torch.zeros(2),
                    terminated=False,
                    task=None,
                    episode=ep,
                    step=t,
                    prev_action=torch.zeros(2),
                    prev_reward=0.0,
                )
            )
    return strategy


def test_share_of_recent_data_matches_the_replay_cap() -> None:
    strategy = _filled(capacity=1000, episodes=40, length=10)  # 400 rows, window of 50
    arrivals = torch.cat([strategy.sample_batch(37).obs[:, 0] for _ in range(400)])
    recent = (arrivals >= 350).float().mean().item()
    # At least 1 - beta from the window, plus the uniform part's own share of it (50 / 400).
    expected = 0.2 + 0.8 * 50 / 400
    n = arrivals.numel()
    assert recent == pytest.approx(expected, abs=4 * (expected * (1 - expected) / n) ** 0.5)


def test_beta_one_is_uniform_replay_and_beta_zero_only_recent() -> None:
    strategy = _filled(capacity=1000, episodes=20, length=10)
    strategy.config.replay_cap = 0.0
    only_recent = torch.cat([strategy.sample_batch(16).obs[:, 0] for _ in range(50)])
    assert only_recent.min() >= 150  # the 50 newest of 200 rows
    strategy.config.replay_cap = 1.0
    uniform = torch.cat([strategy.sample_batch(16).obs[:, 0] for _ in range(200)])
    assert uniform.min() < 20 and (uniform >= 150).float().mean() < 0.35


def test_eviction_keeps_the_configured_capacity_in_whole_episodes() -> None:
    strategy = _filled(capacity=95, episodes=30, length=10)
    store: ReplayStore = strategy.store_
    assert 95 - 10 < len(store) <= 95
    kept = Counter(store.episode[store.chronological_rows()].tolist())
    assert set(kept.values()) == {10}  # every kept episode is whole
    assert max(kept) == 29  # the newest episodes are the ones kept (FIFO)


def test_recent_window_is_in_steps_and_checked() -> None:
    assert resolve(_config()).strategy.recent_steps == 1000
    with pytest.raises(ConfigError, match=r"strategy\.recent_steps"):
        resolve(_config(recent_steps=0))


@pytest.mark.parametrize("method", ["er-ta", "3rl-ta"])
def test_end_to_end_through_the_cli(method: str, tmp_path: Path) -> None:
    out = tmp_path / method
    args = [
        "run", "--method", method, "--tasks", "3", "--dims", "2", "--steps", "150",
        "--episode-length", "10", "--hidden", "16,16", "--history-length", "3",
        "--batch-size", "16", "--warmup-steps", "10", "--burnin-steps", "10",
        "--eval-every", "50", "--eval-episodes", "1", "--recent-steps", "30",
        "--no-progress", "--out", str(out),
    ]  # fmt: skip
    assert main(args) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["task_switches"] == []
    assert "recent_steps: 30" in (out / "config.yaml").read_text()


class Killed(BaseException):
    """Stands for a SIGKILL (a BaseException: a failed run's record does not catch it)."""


@pytest.mark.parametrize("method", ["er-ta", "3rl-ta"])
def test_resume_after_a_kill_gives_identical_outputs(method: str, tmp_path: Path) -> None:
    reference = tmp_path / "reference"
    Runner(_config(method), reference, progress=False).run()
    cfg = _config(method)
    cfg.checkpoint_every = 50  # not a boundary, and an episode is running there
    out = tmp_path / "killed"
    runner = Runner(cfg, out, progress=False)
    save = runner._save_checkpoint

    def save_then_die() -> None:
        save()
        raise Killed

    runner._save_checkpoint = save_then_die  # type: ignore[method-assign]
    with pytest.raises(Killed):
        runner.run()
    Runner(cfg, out, resume=True, progress=False).run()
    for name in ("metrics.csv", "train.csv", "episodes.csv"):
        pd.testing.assert_frame_equal(
            pd.read_csv(out / name), pd.read_csv(reference / name), check_exact=True
        )


@pytest.mark.parametrize(
    ("method", "level", "allowed"),
    [
        ("er-ta", "none", True),
        ("3rl-ta", "none", True),
        ("mtl", "none", True),
        ("er", "none", False),
        ("3rl", "none", False),
        ("finetuning", "none", False),
        ("independent", "none", False),
        ("er-mh", "none", False),
        ("er", "agnostic", True),
        ("er-ta", "agnostic", True),
        ("er-mh", "agnostic", False),
        ("er-mh", "aware", True),
        ("er-ta", "aware", True),
    ],
)
def test_three_task_info_levels(method: str, level: str, allowed: bool) -> None:
    cfg = _config(method)
    cfg.task_info = level
    if allowed:
        assert resolve(cfg).task_info == level
    else:
        with pytest.raises(ConfigError, match="task_info"):
            resolve(cfg)


def test_every_method_records_the_least_task_information_it_needs() -> None:
    for name, spec in METHODS.items():
        resolved = resolve(_config(name))
        assert resolved.task_info == spec.task_info, name
        assert spec.task_info == (
            "aware" if spec.task_aware else "agnostic" if spec.uses_boundaries else "none"
        )
