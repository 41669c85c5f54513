"""Independent: one agent per task, each evaluated on its own task with its own network."""

from __future__ import annotations

import torch

from tacrl.config import RunConfig
from tacrl.runner import Runner


def _config() -> RunConfig:
    cfg = RunConfig(method="independent", total_steps=240, seed=0, torch_threads=1)
    cfg.benchmark.num_tasks = 3
    cfg.model.hidden_sizes = [16, 16]
    cfg.sac.batch_size, cfg.sac.warmup_steps, cfg.sac.burnin_steps = 16, 10, 10
    cfg.eval.every, cfg.eval.episodes = 80, 2
    return cfg


def test_each_task_has_its_own_agent_and_old_agents_stay_frozen() -> None:
    runner = Runner(_config(), progress=False)
    strategy = runner.strategy
    agents = [strategy.agent_for_task(t) for t in range(3)]
    assert len({id(a) for a in agents}) == 3
    snapshots = []
    original = runner.train_step

    def step_and_snapshot() -> None:
        original()
        if runner.step + 1 in (80, 160, 240):  # the last step of each task
            snapshots.append(
                [
                    [p.detach().clone() for p in a.actor.parameters()]
                    for a in (strategy.agent_for_task(t) for t in range(3))
                ]
            )

    runner.train_step = step_and_snapshot  # type: ignore[method-assign]
    result = runner.run()
    assert result.summary["status"] == "completed"

    def same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
        return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))

    after_t0, after_t1, after_t2 = snapshots
    # task 0's agent does not change once task 1 starts, nor task 1's once task 2 starts
    assert same(after_t0[0], after_t1[0]) and same(after_t1[0], after_t2[0])
    assert same(after_t1[1], after_t2[1])
    # a task's agent is untouched before its task, and trained during it
    assert same(after_t0[2], after_t1[2]) and not same(after_t1[2], after_t2[2])
    assert not same(after_t0[1], after_t1[1])


def test_independent_defaults_follow_the_paper() -> None:
    from tacrl.registry import resolve

    cfg = _config()
    cfg.benchmark.name = "cw10"
    resolved = resolve(cfg)
    assert resolved.sac.max_grad_norm == 0.0  # no clipping for Independent
    assert resolved.sac.auto_entropy is True
    assert resolved.task_info == "aware"
