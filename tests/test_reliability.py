"""Checkpoints, exact resumption after SIGKILL/SIGTERM, determinism, divergence, safe loading."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
import torch

from tacrl.checkpoint import CHECKPOINT_NAME, MAGIC, load_checkpoint, save_checkpoint
from tacrl.cli import main
from tacrl.config import RunConfig
from tacrl.errors import CheckpointError, DivergenceError
from tacrl.runner import Runner

# Two tasks of 150 steps: every kill point lies before or after the task switch at step 150.
ARGS = [
    "--benchmark", "quadratic", "--tasks", "2", "--dims", "2", "--steps", "300",
    "--eval-every", "60", "--eval-episodes", "2", "--warmup-steps", "20",
    "--burnin-steps", "20", "--batch-size", "16", "--hidden", "16,16",
    "--history-length", "3", "--log-every", "10", "--threads", "1", "--no-progress",
    "--checkpoint-every", "25",
]  # fmt: skip
OUTPUTS = ("metrics.csv", "train.csv", "episodes.csv")


def _run_cli(args: list[str]) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "tacrl.cli", "run", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )


def _reference(tmp_path: Path, method: str) -> Path:
    out = tmp_path / f"reference-{method}"
    assert main(["run", *ARGS, "--method", method, "--out", str(out)]) == 0
    return out


def _training_time(run_dir: Path) -> float:
    """Seconds the run's training loop took (summary.json), to scale kill delays to it."""
    return float(json.loads((run_dir / "summary.json").read_text())["wall_time_s"])


def _kill_after_checkpoints(out: Path, proc: subprocess.Popen[bytes], delay: float) -> None:
    """SIGKILL ``proc`` ``delay`` seconds after its first checkpoint appears."""
    deadline = time.monotonic() + 120
    while not (out / CHECKPOINT_NAME).exists() and proc.poll() is None:
        assert time.monotonic() < deadline, "no checkpoint was written"
        time.sleep(0.02)
    time.sleep(delay)
    proc.send_signal(signal.SIGKILL)
    proc.wait()


@pytest.mark.parametrize("method", ["er", "3rl"])
def test_sigkill_at_random_points_then_resume_gives_identical_outputs(
    method: str, tmp_path: Path
) -> None:
    reference = _reference(tmp_path, method)
    # Kill points anywhere in the first half of the training time left after the first
    # checkpoint (step 25 of 300), measured on this machine: random, but never after the end.
    longest = 0.5 * _training_time(reference)
    rng = random.Random(method)
    out = tmp_path / "killed"
    proc = _run_cli([*ARGS, "--method", method, "--out", str(out)])
    kills = 0
    for _ in range(3):  # kill, resume, kill the resumed run, ...
        _kill_after_checkpoints(out, proc, delay=rng.uniform(0.0, longest))
        if proc.returncode != -signal.SIGKILL:
            break  # finished before the kill landed
        kills += 1
        proc = _run_cli(["--resume", str(out), "--no-progress"])
    proc.wait()
    if proc.returncode is not None and proc.returncode != 0:
        assert main(["run", "--resume", str(out), "--no-progress"]) == 0
    assert kills >= 1
    assert json.loads((out / "summary.json").read_text())["status"] == "completed"
    for name in OUTPUTS:
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name


def test_sigterm_checkpoints_and_marks_interrupted(tmp_path: Path) -> None:
    reference = _reference(tmp_path, "3rl")
    out = tmp_path / "terminated"
    proc = _run_cli([*ARGS, "--method", "3rl", "--out", str(out), "--checkpoint-every", "0"])
    deadline = time.monotonic() + 120
    while not (out / "summary.json").exists():
        assert time.monotonic() < deadline
        time.sleep(0.02)
    # summary.json is written as training starts: stop a third of the way through its loop
    # (scaled to this machine; a fixed delay outlasted the whole run once 3RL became faster).
    time.sleep(0.3 * _training_time(reference))
    proc.send_signal(signal.SIGTERM)
    proc.wait()
    assert proc.returncode == 130, proc.stderr.read() if proc.stderr else ""
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted"
    assert 0 < summary["steps_done"] < 300
    assert (out / CHECKPOINT_NAME).is_file()
    assert main(["run", "--resume", str(out), "--no-progress"]) == 0
    for name in OUTPUTS:
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name
    assert not (out / CHECKPOINT_NAME).exists()  # a completed run needs no checkpoint


def _tiny_config(method: str = "3rl") -> RunConfig:
    cfg = RunConfig(method=method, total_steps=200, seed=3, torch_threads=1)
    cfg.benchmark.num_tasks = 2
    cfg.model.hidden_sizes, cfg.model.history_length = [16, 16], 3
    cfg.sac.batch_size, cfg.sac.warmup_steps, cfg.sac.burnin_steps = 16, 20, 20
    cfg.eval.every, cfg.eval.episodes = 50, 2
    cfg.log_every = 10
    return cfg


@pytest.mark.parametrize("method", ["er", "3rl", "mtl", "er-tx"])
def test_same_seed_same_numbers(method: str) -> None:
    first = Runner(_tiny_config(method), progress=False).run()
    second = Runner(_tiny_config(method), progress=False).run()
    pd.testing.assert_frame_equal(first.metrics, second.metrics, check_exact=True)
    pd.testing.assert_frame_equal(first.train, second.train, check_exact=True)
    other = _tiny_config(method)
    other.seed = 4
    third = Runner(other, progress=False).run()
    assert not first.metrics["global_return"].equals(third.metrics["global_return"])


@pytest.mark.parametrize("method", ["3rl", "er-tx"])
def test_in_process_checkpoint_resume_matches(tmp_path: Path, method: str) -> None:
    """Resume from every checkpoint of a run: each continuation matches the reference (the
    transformer's with dropout, whose seeds come from the checkpointed generator)."""
    reference = Runner(_tiny_config(method), tmp_path / "ref", progress=False).run()
    cfg = _tiny_config(method)
    cfg.checkpoint_every = 70
    out = tmp_path / "stepwise"
    runner = Runner(cfg, out, progress=False)
    runner._stop_signal = signal.SIGTERM  # stop right after the first step...
    assert runner.run().summary["status"] == "interrupted"
    while True:
        resumed = Runner(cfg, out, resume=True, progress=False)
        resumed.config.checkpoint_every = 0
        target = resumed.step + 37  # ...then stop again every 37 steps
        original = resumed.train_step

        def step_then_maybe_stop(
            runner: Runner = resumed, target: int = target, original=original
        ) -> None:
            original()
            if runner.step + 1 == target:
                runner._stop_signal = signal.SIGTERM

        resumed.train_step = step_then_maybe_stop  # type: ignore[method-assign]
        result = resumed.run()
        if result.summary["status"] == "completed":
            break
    pd.testing.assert_frame_equal(result.metrics, reference.metrics, check_exact=True)


def test_changed_config_is_refused_on_resume(tmp_path: Path) -> None:
    cfg = _tiny_config()
    out = tmp_path / "run"
    runner = Runner(cfg, out, progress=False)
    runner._stop_signal = signal.SIGTERM
    runner.run()
    changed = _tiny_config()
    changed.sac.lr = 0.01
    with pytest.raises(CheckpointError, match=r"sac\.lr"):
        Runner(changed, out, resume=True, progress=False)
    allowed = _tiny_config()
    allowed.torch_threads = 2
    Runner(allowed, out, resume=True, progress=False)  # threads do not change the numbers


def test_corrupted_truncated_and_foreign_checkpoints_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    good = tmp_path / "good.pt"
    save_checkpoint(good, {"tacrl_version": "0", "x": torch.ones(3)})
    assert load_checkpoint(good)["x"].sum() == 3
    data = good.read_bytes()
    cases = {
        "truncated": data[: len(data) // 2],
        "corrupted": data[:-10] + bytes(10),
        "foreign": b"PK\x03\x04 not ours",
        "empty": b"",
    }
    for name, content in cases.items():
        path = tmp_path / f"{name}.pt"
        path.write_bytes(content)
        with pytest.raises(CheckpointError) as info:
            load_checkpoint(path)
        assert str(path) in str(info.value) and "\n" not in str(info.value)
    # a checksummed file that still is not a run state
    odd = tmp_path / "odd.pt"
    save_checkpoint(odd, {"weights": torch.zeros(1)})
    with pytest.raises(CheckpointError, match="does not hold a tacrl run state"):
        load_checkpoint(odd)
    with pytest.raises(CheckpointError, match="no checkpoint file"):
        load_checkpoint(tmp_path / "missing.pt")

    # Through the CLI: a run directory whose checkpoint is damaged.
    out = tmp_path / "run"
    runner = Runner(_tiny_config(), out, progress=False)
    runner._stop_signal = signal.SIGTERM
    runner.run()
    ckpt = out / CHECKPOINT_NAME
    ckpt.write_bytes(ckpt.read_bytes()[:-100])
    assert main(["run", "--resume", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert "truncated or corrupted" in err and len(err.splitlines()) == 1


def test_checkpoint_cannot_execute_code(tmp_path: Path) -> None:
    """weights_only loading: a payload with an arbitrary object is rejected, not run."""
    import hashlib
    import io
    import pickle

    class Evil:
        def __reduce__(self):  # type: ignore[no-untyped-def]
            return (os.system, ("echo pwned > " + str(tmp_path / "pwned"),))

    payload = io.BytesIO()
    torch.save({"tacrl_version": "0", "evil": Evil()}, payload, pickle_module=pickle)
    raw = payload.getvalue()
    path = tmp_path / "evil.pt"
    path.write_bytes(MAGIC + hashlib.sha256(raw).digest() + raw)
    with pytest.raises(CheckpointError, match="cannot be read"):
        load_checkpoint(path)
    assert not (tmp_path / "pwned").exists()


def test_nan_in_a_loss_stops_the_run_as_diverged(tmp_path: Path) -> None:
    cfg = _tiny_config("er")
    cfg.checkpoint_every = 40
    out = tmp_path / "run"
    runner = Runner(cfg, out, progress=False)
    original = runner.strategy.draw_rows

    def poisoned(batch_size: int):  # type: ignore[no-untyped-def]
        draws = original(batch_size)
        if runner.step == 123:
            batch = draws.batch()  # gathered once: the update gets this batch
            batch.reward = batch.reward.clone()
            batch.reward[0] = float("nan")
        return draws

    runner.strategy.draw_rows = poisoned  # type: ignore[method-assign]
    params_before = [p.detach().clone() for p in runner.strategy.agent.actor.parameters()]
    with pytest.raises(DivergenceError, match="target_q became non-finite at step 123"):
        runner.run()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "diverged"
    assert summary["divergence"] == {"quantity": "target_q", "step": 123}
    # the step was refused, parameters stay finite; the last good checkpoint (step 120) is kept
    assert all(torch.isfinite(p).all() for p in runner.strategy.agent.actor.parameters())
    assert any(
        not torch.equal(a, b)
        for a, b in zip(params_before, runner.strategy.agent.actor.parameters(), strict=True)
    )
    assert load_checkpoint(out / CHECKPOINT_NAME)["step"] == 120
    assert pd.read_csv(out / "metrics.csv")["step"].tolist() == [50, 100]


def test_an_exception_in_training_is_recorded_as_failed(tmp_path: Path) -> None:
    cfg = _tiny_config("er")
    cfg.checkpoint_every = 40
    out = tmp_path / "run"
    runner = Runner(cfg, out, progress=False)
    original = runner.strategy.draw_rows

    def broken(batch_size: int):  # type: ignore[no-untyped-def]
        if runner.step == 90:
            raise MemoryError("replay exploded")
        return original(batch_size)

    runner.strategy.draw_rows = broken  # type: ignore[method-assign]
    with pytest.raises(MemoryError):
        runner.run()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed" and summary["steps_done"] == 90
    assert summary["error"]["type"] == "MemoryError"
    assert summary["error"]["message"] == "replay exploded"
    assert "draw_rows" in summary["error"]["traceback"] or "broken" in summary["error"]["traceback"]
    assert load_checkpoint(out / CHECKPOINT_NAME)["step"] == 80  # kept for a retry
    assert pd.read_csv(out / "metrics.csv")["step"].tolist() == [50]


def test_unwritable_output_directory_is_reported_before_training(
    capsys: pytest.CaptureFixture[str],
) -> None:
    # /proc refuses new directories even to root, unlike a chmod-ed folder.
    assert main(["run", *ARGS, "--out", "/proc/tacrl-no-such-run"]) == 2
    err = capsys.readouterr().err
    assert "out: cannot write to /proc/tacrl-no-such-run" in err


def test_too_little_disk_for_buffers_is_reported(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import shutil

    from tacrl.errors import RunDirectoryError

    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(shutil, "disk_usage", lambda _: usage._replace(free=1 << 20))
    with pytest.raises(RunDirectoryError, match="not enough free disk space"):
        Runner(_tiny_config(), tmp_path / "run", progress=False)
