"""Task switches through the whole runner: every strategy learns of every switch exactly once.

Each run is a real ``Runner`` on a 3-task quadratic sequence with 10-step episodes, in two
alignments: ``aligned`` (40 steps per task: every task ends exactly at an episode end, as in the
default budgets) and ``cut`` (45 steps per task: each switch cuts a running episode). The
strategy's state is checked after the run and, through spies that only *observe* (they wrap
the replay stores' ``gather`` and the evaluator), during it. No hook is called by hand.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pandas as pd
import pytest
import torch

from tacrl.config import RunConfig
from tacrl.runner import Runner
from tacrl.strategies import ExperienceReplay, FineTuning, Independent

TASKS, EPISODE = 3, 10
STEPS_PER_TASK = {"aligned": 40, "cut": 45}
BURNIN = 12


def _config(method: str, alignment: str, **sac: float) -> RunConfig:
    per_task = STEPS_PER_TASK[alignment]
    cfg = RunConfig(method=method, total_steps=TASKS * per_task, seed=1, torch_threads=1)
    cfg.benchmark.num_tasks, cfg.benchmark.dims = TASKS, 2
    cfg.benchmark.episode_length = EPISODE
    cfg.model.hidden_sizes, cfg.model.history_length, cfg.model.context_size = [16, 16], 3, 4
    cfg.sac.batch_size, cfg.sac.warmup_steps, cfg.sac.burnin_steps = 16, 10, BURNIN
    for key, value in sac.items():
        setattr(cfg.sac, key, value)
    # An evaluation at every boundary lets the evaluator spy see each task's end state.
    cfg.eval.every, cfg.eval.episodes = per_task, 1
    cfg.log_every = 10
    cfg.checkpoint_every = 0
    return cfg


def _task_of(step: int, per_task: int) -> int:
    return step // per_task


class BatchSpy:
    """Records, for every gathered batch, the step, the store it came from and its row tasks."""

    def __init__(self, runner: Runner) -> None:
        self.rows: list[tuple[int, str, list[int]]] = []
        strategy = runner.strategy
        stores = {"current": strategy.store_}
        if isinstance(strategy, ExperienceReplay):
            stores["old"] = strategy.old_store
        for name, store in stores.items():
            original = store.gather

            def gather(rows, history_length, with_task, _o=original, _n=name, _s=store):  # type: ignore[no-untyped-def]
                self.rows.append((runner.step, _n, _s.task[rows].tolist()))
                return _o(rows, history_length, with_task)

            store.gather = gather  # type: ignore[method-assign]


def _flat_parameters(agent) -> torch.Tensor:  # type: ignore[no-untyped-def]
    params = [*agent.actor.parameters(), *agent.critic.parameters()]
    return torch.cat([p.detach().flatten() for p in params]).clone()


class EvalSpy:
    """Snapshots every agent's parameters at each evaluation (each task's last step here)."""

    def __init__(self, runner: Runner) -> None:
        strategy = runner.strategy
        self.initial = [_flat_parameters(strategy.agent_for_task(t)) for t in range(TASKS)]
        self.snapshots: list[list[torch.Tensor]] = []
        original = runner.evaluator.evaluate

        def evaluate(agent_for_task):  # type: ignore[no-untyped-def]
            self.snapshots.append(
                [_flat_parameters(strategy.agent_for_task(t)) for t in range(TASKS)]
            )
            return original(agent_for_task)

        runner.evaluator.evaluate = evaluate  # type: ignore[method-assign]


def _check_switch_outputs(runner: Runner, summary: dict, alignment: str) -> None:
    per_task = STEPS_PER_TASK[alignment]
    boundaries = [k * per_task for k in range(TASKS)]
    assert summary["task_boundaries"] == boundaries
    assert summary["task_switches"] == boundaries[1:]  # told once, at each boundary step
    cut = [row for row in runner.episode_rows if row["cut_by_task_switch"]]
    if alignment == "aligned":
        assert cut == []
    else:
        assert [row["end_step"] for row in cut] == boundaries[1:]
    # Every training episode ran on the task live at its steps.
    for row in runner.episode_rows:
        first_step = row["end_step"] - row["length"]
        assert _task_of(first_step, per_task) == row["task"]
        assert _task_of(row["end_step"] - 1, per_task) == row["task"]


def _check_replay(spy: BatchSpy, alignment: str, replay_cap: float) -> None:
    """During task k: current-store rows are task k; old-store rows are older tasks; the old
    share of the rows drawn during task k is min(k / (k + 1), beta)."""
    per_task = STEPS_PER_TASK[alignment]
    old_rows: Counter[int] = Counter()
    all_rows: Counter[int] = Counter()
    for step, store, tasks in spy.rows:
        k = _task_of(step, per_task)
        all_rows[k] += len(tasks)
        if store == "current":
            assert set(tasks) == {k}, (step, tasks)
        else:
            old_rows[k] += len(tasks)
            assert set(tasks) <= set(range(k)), (step, tasks)
    assert old_rows[0] == 0
    for k in range(1, TASKS):
        expected = min(k / (k + 1), replay_cap)
        assert old_rows[k] / all_rows[k] == pytest.approx(expected, abs=0.04), k


ER_METHODS = ["er", "er-mh", "er-tamh", "3rl"]


@pytest.mark.parametrize("alignment", ["aligned", "cut"])
@pytest.mark.parametrize("method", ER_METHODS)
def test_er_switches_stores_at_every_boundary(method: str, alignment: str) -> None:
    runner = Runner(_config(method, alignment), progress=False)
    spy = BatchSpy(runner)
    summary = runner.run().summary
    strategy = runner.strategy
    assert isinstance(strategy, ExperienceReplay)
    per_task = STEPS_PER_TASK[alignment]
    assert strategy.tasks_seen == TASKS
    old = strategy.old_store.task[: len(strategy.old_store)].tolist()
    assert Counter(old) == {k: per_task for k in range(TASKS - 1)}
    current = strategy.store_.task[: len(strategy.store_)].tolist()
    assert Counter(current) == {TASKS - 1: per_task}
    _check_replay(spy, alignment, runner.config.strategy.replay_cap)
    _check_switch_outputs(runner, summary, alignment)


@pytest.mark.parametrize("alignment", ["aligned", "cut"])
@pytest.mark.parametrize("method", ["finetuning", "finetuning-mh"])
def test_finetuning_empties_its_buffer_at_every_boundary(method: str, alignment: str) -> None:
    runner = Runner(_config(method, alignment), progress=False)
    spy = BatchSpy(runner)
    summary = runner.run().summary
    strategy = runner.strategy
    assert isinstance(strategy, FineTuning)
    stored = strategy.store_.task[: len(strategy.store_)].tolist()
    assert Counter(stored) == {TASKS - 1: STEPS_PER_TASK[alignment]}
    _check_replay(spy, alignment, replay_cap=0.0)  # no old store: every row is the current task
    _check_switch_outputs(runner, summary, alignment)


def _check_independent(runner: Runner, spy: EvalSpy, alignment: str) -> None:
    """Between two boundaries only the agent of the task that ran there changed; each agent
    made exactly its own task's updates; the buffer holds the last task only."""
    strategy = runner.strategy
    assert isinstance(strategy, Independent)
    states = [spy.initial, *spy.snapshots]  # before the run, then at the end of each task
    assert len(states) == TASKS + 1
    for k in range(TASKS):
        for t in range(TASKS):
            changed = not torch.equal(states[k][t], states[k + 1][t])
            assert changed == (t == k), f"agent {t} during task {k}"
    per_task = STEPS_PER_TASK[alignment]
    for t, agent in enumerate(strategy.agents):
        steps = agent.table.adam_step[agent.row].item()
        assert steps == per_task - BURNIN, t  # burn-in counted from the agent's task start
    assert strategy.store_.task[: len(strategy.store_)].tolist() == [TASKS - 1] * per_task


@pytest.mark.parametrize("alignment", ["aligned", "cut"])
@pytest.mark.parametrize("method", ["independent", "independent-rnn"])
def test_independent_trains_agent_k_on_task_k_only(method: str, alignment: str) -> None:
    runner = Runner(_config(method, alignment), progress=False)
    spy = EvalSpy(runner)
    summary = runner.run().summary
    _check_independent(runner, spy, alignment)
    _check_switch_outputs(runner, summary, alignment)


def test_multitask_runs_never_signal_a_switch() -> None:
    runner = Runner(_config("mtl", "aligned"), progress=False)
    calls: list[tuple[int, int]] = []
    runner.strategy.on_task_start = lambda task, step: calls.append((task, step))  # type: ignore[method-assign]
    summary = runner.run().summary
    assert calls == []
    assert summary["task_switches"] == [] and summary["task_boundaries"] == []
    assert not any(row["cut_by_task_switch"] for row in runner.episode_rows)


class Killed(BaseException):
    """Stands for a SIGKILL right after a checkpoint: nothing else reaches the disk (a
    BaseException, so that the runner's record of a failed run does not catch it)."""


@pytest.mark.parametrize("alignment", ["aligned", "cut"])
@pytest.mark.parametrize("method", ["er", "3rl", "finetuning", "independent"])
def test_kill_right_at_a_boundary_then_resume(method: str, alignment: str, tmp_path: Path) -> None:
    per_task = STEPS_PER_TASK[alignment]
    reference_dir = tmp_path / "reference"
    reference = Runner(_config(method, alignment), reference_dir, progress=False)
    reference.run()

    cfg = _config(method, alignment)
    cfg.checkpoint_every = per_task  # the only checkpoints fall exactly on the boundaries
    out = tmp_path / "killed"
    runner = Runner(cfg, out, progress=False)
    save = runner._save_checkpoint

    def save_then_die() -> None:
        save()
        if runner.step == 2 * per_task:  # the boundary of the last task
            raise Killed

    runner._save_checkpoint = save_then_die  # type: ignore[method-assign]
    with pytest.raises(Killed):
        runner.run()
    assert json.loads((out / "summary.json").read_text())["status"] == "running"

    resumed = Runner(cfg, out, resume=True, progress=False)
    assert resumed.step == 2 * per_task
    eval_spy = EvalSpy(resumed)
    summary = resumed.run().summary
    strategy = resumed.strategy
    if isinstance(strategy, ExperienceReplay):
        assert strategy.tasks_seen == TASKS
        old = strategy.old_store.task[: len(strategy.old_store)].tolist()
        assert Counter(old) == {k: per_task for k in range(TASKS - 1)}
    stored = strategy.store_.task[: len(strategy.store_)].tolist()
    assert Counter(stored) == {TASKS - 1: per_task}
    if isinstance(strategy, Independent):
        assert strategy.agent is strategy.agents[TASKS - 1]
        assert len(eval_spy.snapshots) == 1
        final = [_flat_parameters(a) for a in reference.strategy.agents]
        for t in range(TASKS):
            assert torch.equal(_flat_parameters(strategy.agents[t]), final[t])
    for name in ("metrics.csv", "train.csv", "episodes.csv"):
        pd.testing.assert_frame_equal(
            pd.read_csv(out / name), pd.read_csv(reference_dir / name), check_exact=True
        )
    _check_switch_outputs(resumed, summary, alignment)
    reference_summary = json.loads((reference_dir / "summary.json").read_text())
    assert summary["task_switches"] == reference_summary["task_switches"]
