"""End-to-end tests of the ``tacrl`` command line on tiny runs."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from tacrl.cli import main
from tacrl.registry import METHODS

TINY = [
    "--benchmark", "quadratic", "--tasks", "2", "--dims", "2", "--steps", "240",
    "--eval-every", "120", "--eval-episodes", "2", "--warmup-steps", "20",
    "--burnin-steps", "20", "--batch-size", "16", "--hidden", "16,16",
    "--history-length", "3", "--log-every", "20", "--no-progress",
]  # fmt: skip


@pytest.mark.parametrize("method", sorted(METHODS))
def test_every_method_runs_end_to_end(method: str, tmp_path: Path) -> None:
    out = tmp_path / method
    assert main(["run", "--method", method, "--out", str(out), *TINY]) == 0
    for name in ("config.yaml", "metrics.csv", "train.csv", "episodes.csv", "summary.json"):
        assert (out / name).is_file(), name
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    metrics = pd.read_csv(out / "metrics.csv")
    assert list(metrics["step"]) == [120, 240]
    assert {"global_return", "current_return", "return_task_0", "return_task_1"} <= set(metrics)
    # global return is the mean over all tasks, current the live task's
    per_task = metrics[["return_task_0", "return_task_1"]].mean(axis=1)
    assert metrics["global_return"].to_numpy() == pytest.approx(per_task.to_numpy())
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed"
    assert summary["method"] == method
    train = pd.read_csv(out / "train.csv")
    assert {"critic_loss", "actor_loss", "alpha", "q_mean"} <= set(train)
    assert train["step"].iloc[-1] == 240


def test_continual_run_switches_task_and_cuts_the_episode(tmp_path: Path) -> None:
    out = tmp_path / "run"
    # 250 steps over 2 tasks: the switch at step 125 falls inside the second 100-step episode.
    args = [*TINY, "--steps", "250", "--eval-every", "125"]
    assert main(["run", "--method", "er", "--out", str(out), *args]) == 0
    metrics = pd.read_csv(out / "metrics.csv")
    assert list(metrics["current_task"]) == [0, 1]
    episodes = pd.read_csv(out / "episodes.csv")
    cut = episodes[episodes["cut_by_task_switch"]]
    assert len(cut) == 1 and cut.iloc[0]["task"] == 0 and cut.iloc[0]["length"] == 25
    assert set(episodes[episodes["end_step"] > 125]["task"]) == {1}


def test_yaml_config_and_flags(tmp_path: Path) -> None:
    config = tmp_path / "run.yaml"
    config.write_text("method: er\nstrategy:\n  replay_cap: 0.5\nsac:\n  gamma: 0.9\n")
    out = tmp_path / "run"
    assert main(["run", "--config", str(config), "--lr", "0.001", "--out", str(out), *TINY]) == 0
    text = (out / "config.yaml").read_text()
    assert "replay_cap: 0.5" in text and "gamma: 0.9" in text and "lr: 0.001" in text


def test_list_shows_every_method(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    header = out.splitlines()[0].split()
    assert header[:5] == ["method", "setting", "task", "ID", "boundaries"]
    for name, spec in METHODS.items():
        line = next(line for line in out.splitlines() if line.startswith(name + " ")).split()
        assert line[1] == spec.setting
        assert line[2] == ("uses" if spec.task_aware else "-"), name
        assert line[3] == ("uses" if spec.uses_boundaries else "-"), name


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--method", "4rl"], "method: unknown method '4rl'"),
        (["--benchmark", "atari"], "benchmark.name: unknown value 'atari'"),
        (["--steps", "1", "--tasks", "2"], "total_steps"),
        (["--replay-cap", "1.5"], "strategy.replay_cap"),
        (["--history-length", "0"], "model.history_length"),
        (["--buffer-size", "-5"], "strategy.buffer_size"),
        (["--set", "sac.gama=0.9"], "did you mean 'sac.gamma'"),
        (["--benchmark", "gym", "--tasks", "NoSuchEnv-v0"], "tasks"),
        (["--alpha", "0", "--auto-entropy", "on"], "sac.alpha: the initial entropy coefficient"),
        (["--alpha", "0", "--benchmark", "gym", "--tasks", "Pendulum-v1"], "sac.alpha"),
        (["--method", "3rl", "--gru-kernel", "cuda"], "model.gru_kernel"),
        (["--method", "er-tx", "--tx-kernel", "cuda"], "model.tx_kernel"),
        (["--trunk-kernel", "cuda"], "model.trunk_kernel"),
        (["--method", "3rl", "--compile", "--seeds", "0,1"], "sac.compile: a population"),
    ],
)
def test_bad_input_is_one_line_error_before_work(
    args: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "never"
    assert main(["run", *TINY, *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err
    assert len(err.splitlines()) == 1
    assert not out.exists()


def test_fixed_alpha_zero_is_plain_actor_critic(tmp_path: Path) -> None:
    out = tmp_path / "alpha0"
    args = ["run", *TINY, "--alpha", "0", "--auto-entropy", "off", "--out", str(out)]
    assert main(args) == 0
    train = pd.read_csv(out / "train.csv")
    assert (train["alpha"] == 0.0).all() and train["critic_loss"].notna().all()


def test_list_benchmarks_shows_tasks_episode_length_and_steps(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from tacrl.envs.metaworld import CW10

    assert main(["list", "benchmarks"]) == 0
    out = capsys.readouterr().out
    assert "method" not in out.splitlines()[0]
    cw10 = next(line for line in out.splitlines() if line.startswith("cw10 "))
    assert " 200 " in cw10 and "1,000,000/task" in cw10
    text = " ".join(out.split())
    assert ", ".join(CW10) in text  # in Continual World's order
    quadratic = next(line for line in out.splitlines() if line.startswith("quadratic "))
    assert " 100 " in quadratic and "5,000/task" in quadratic
    for name in ("gym", "cw20", "mw20", "mt10", "metaworld"):
        assert any(line.startswith(name + " ") for line in out.splitlines()), name


def test_import_tacrl_registers_the_quadratic_env() -> None:
    import subprocess
    import sys

    code = (
        "import gymnasium as gym, tacrl; "
        "env = gym.make('tacrl/QuadraticOptimization-v0'); "
        "print(env.reset(seed=0)[0].shape)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "(2,)"


def test_existing_run_directory_is_not_overwritten(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    assert main(["run", *TINY, "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert (out / "keep.txt").read_text() == "precious"


def test_compare_writes_table_and_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cmp"
    args = ["compare", "--methods", "er,finetuning", "--seeds", "0,1", "--workers", "1"]
    assert main([*args, "--out", str(out), *TINY]) == 0
    summary = pd.read_csv(out / "summary.csv")
    assert list(summary["method"]) == ["er", "finetuning"]
    assert list(summary["runs"]) == [2, 2]
    results = pd.read_csv(out / "results.csv")
    assert len(results) == 4
    assert (out / "comparison.png").is_file()
    assert "final global return" in capsys.readouterr().out


def test_list_sweeps_shows_the_built_in_specs(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["list", "sweeps"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("sweep spec")
    names = {line.split()[0] for line in lines[1:]}
    assert {"paper-synthetic", "paper-synthetic-laptop"} <= names


def test_gru_kernel_choice_through_the_cli(tmp_path: Path) -> None:
    """3RL with the fused kernel (the default) and with the written-out recurrence: the choice
    is recorded in the run's config and both train to the same numbers, rounding apart."""
    returns = {}
    for kernel in ("fused", "python"):
        out = tmp_path / kernel
        assert (
            main(["run", *TINY, "--method", "3rl", "--gru-kernel", kernel, "--out", str(out)]) == 0
        )
        assert f"gru_kernel: {kernel}" in (out / "config.yaml").read_text()
        returns[kernel] = pd.read_csv(out / "metrics.csv")["global_return"].to_numpy()
    assert len(returns["fused"]) > 1
    assert abs(returns["fused"] - returns["python"]).max() <= 1e-4 * abs(returns["python"]).max()


def test_tx_kernel_choice_through_the_cli(tmp_path: Path) -> None:
    """ER-TX (dropout on, the default) with the fused attention front (the default) and with
    the torch ops: the choice is recorded in the run's config, and both train to the same
    numbers, rounding apart (the kernel draws the torch ops' dropout masks)."""
    returns = {}
    for kernel in ("fused", "python"):
        out = tmp_path / kernel
        args = ["run", *TINY, "--method", "er-tx", "--tx-kernel", kernel, "--out", str(out)]
        assert main(args) == 0
        assert f"tx_kernel: {kernel}" in (out / "config.yaml").read_text()
        returns[kernel] = pd.read_csv(out / "metrics.csv")["global_return"].to_numpy()
    assert len(returns["fused"]) > 1
    assert abs(returns["fused"] - returns["python"]).max() <= 1e-4 * abs(returns["python"]).max()


@pytest.mark.parametrize("method", ["finetuning", "3rl"])
def test_compiled_loss_through_the_cli(method: str, tmp_path: Path) -> None:
    """``--compile`` (3RL: the fused GRU kernel as a custom op of the compiled graph): recorded
    in the run's config, the same seed gives the same numbers (compiled code is deterministic
    too), and they agree with the eager default to rounding over the first updates (later,
    the rounding apart grows as training does)."""
    metrics, train = {}, {}
    for name, flags in (("eager", []), ("compiled", ["--compile"]), ("again", ["--compile"])):
        out = tmp_path / name
        args = ["run", *TINY, "--method", method, "--threads", "1", *flags]
        assert main([*args, "--out", str(out)]) == 0
        metrics[name] = pd.read_csv(out / "metrics.csv")
        train[name] = pd.read_csv(out / "train.csv")
    assert "compile: true" in (tmp_path / "compiled" / "config.yaml").read_text()
    pd.testing.assert_frame_equal(
        metrics["compiled"].drop(columns="wall_time", errors="ignore"),
        metrics["again"].drop(columns="wall_time", errors="ignore"),
    )
    first = train["eager"]["critic_loss"].iloc[0]
    assert abs(train["compiled"]["critic_loss"].iloc[0] - first) <= 1e-5 * abs(first)
