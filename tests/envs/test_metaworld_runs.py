"""Short end-to-end Meta-World runs through the CLI, and a slow learning check on reach-v3."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from tacrl.cli import main
from tacrl.config import RunConfig
from tacrl.evaluation import Evaluator, UniformRandomPolicy
from tacrl.runner import Runner

TINY_CW = [
    "--benchmark", "metaworld", "--tasks", "hammer,push-wall", "--episode-length", "200",
    "--steps-per-task", "500", "--eval-every", "500", "--eval-episodes", "2",
    "--warmup-steps", "100", "--burnin-steps", "100", "--batch-size", "32", "--hidden", "32,32",
    "--history-length", "4", "--no-progress",
]  # fmt: skip


@pytest.mark.parametrize("method", ["3rl", "er-mh"])
def test_two_continual_world_tasks_end_to_end(method: str, tmp_path: Path) -> None:
    out = tmp_path / method
    assert main(["run", "--method", method, "--out", str(out), *TINY_CW]) == 0
    metrics = pd.read_csv(out / "metrics.csv")
    assert list(metrics["step"]) == [500, 1000]
    assert {"global_success", "current_success", "success_task_0", "success_task_1"} <= set(metrics)
    assert metrics["global_success"].between(0, 1).all()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["tasks"] == ["hammer-v3", "push-wall-v3"]
    assert summary["task_boundaries"] == [0, 500]
    episodes = pd.read_csv(out / "episodes.csv")
    assert set(episodes["length"]) <= {200, 100}  # 200-step episodes; the switch cuts one at 100
    assert main(["metrics", str(out)]) == 0
    cw = json.loads((out / "cw_metrics.json").read_text())
    assert cw["quantity"] == "success" and len(cw["per_task"]) == 2


def test_paper_preset_sets_the_paper_hyperparameters(tmp_path: Path) -> None:
    from tacrl.cli import build_config, make_parser
    from tacrl.registry import resolve

    args = make_parser().parse_args(
        ["run", "--benchmark", "cw10", "--method", "3rl", "--preset", "paper-metaworld"]
    )
    cfg = resolve(build_config(args))
    assert cfg.model.hidden_sizes == [400, 400] and cfg.model.history_length == 15
    assert cfg.sac.lr == 1e-3 and cfg.sac.batch_size == 1028 and cfg.sac.tau == 5e-3
    assert cfg.sac.warmup_steps == 10_000 and cfg.sac.burnin_steps == 1_500
    assert cfg.sac.max_grad_norm == 1.0 and cfg.sac.auto_entropy is True
    assert cfg.total_steps == 10_000_000 and cfg.benchmark.episode_length == 200
    # flags win over the preset; MW20 (20 tasks) gets the larger minimum buffer
    args = make_parser().parse_args(
        [
            *("run", "--benchmark", "mw20", "--method", "mtl-mh"),
            *("--preset", "paper-metaworld", "--lr", "3e-4"),
        ]
    )
    cfg = resolve(build_config(args))
    assert cfg.sac.lr == 3e-4 and cfg.sac.burnin_steps == 7_500
    assert cfg.sac.max_grad_norm == 10.0 and cfg.sac.auto_entropy is False


def test_unknown_metaworld_task_is_a_clear_error(capsys: pytest.CaptureFixture[str]) -> None:
    args = ["run", "--benchmark", "metaworld", "--tasks", "hammer,pushh", "--no-progress"]
    assert main([*args, "--out", "/tmp/tacrl-never-created"]) == 2
    err = capsys.readouterr().err
    assert "tasks: unknown Meta-World v3 task" in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_sac_learns_reach() -> None:
    """SAC reaches a clear success rate on reach-v3 within a CI-sized budget."""
    cfg = RunConfig(method="finetuning", total_steps=16_000, seed=0)
    cfg.benchmark.name, cfg.benchmark.env_ids = "metaworld", ["reach"]
    cfg.benchmark.episode_length = 200
    cfg.model.hidden_sizes = [128, 128]
    cfg.sac.batch_size, cfg.sac.warmup_steps, cfg.sac.burnin_steps = 128, 2000, 1000
    cfg.eval.every, cfg.eval.episodes = 4000, 10
    runner = Runner(cfg, progress=False)
    result = runner.run()
    evaluator = Evaluator(runner.benchmark, 10, seed=1, device=runner.device)
    random_policy = UniformRandomPolicy(4, seed=0)
    random_success = evaluator.evaluate(lambda task: random_policy)[0].success
    best = result.metrics["global_success"].max()
    assert best >= 0.6 and best >= random_success + 0.4, (best, random_success)
