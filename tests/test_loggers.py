"""``--logger``: scalars streamed to TensorBoard / Weights & Biases as the CSV files get them."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pandas as pd
import pytest

from tacrl.cli import main

RUN = ["run", "--method", "er", "--tasks", "2", "--dims", "2", "--steps", "200"]
RUN += ["--eval-every", "100", "--eval-episodes", "1", "--log-every", "50", "--no-progress"]


def test_tensorboard_gets_the_rows_of_metrics_and_train_csv(tmp_path: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = tmp_path / "run"
    assert main([*RUN, "--logger", "tensorboard", "--out", str(run)]) == 0
    events = EventAccumulator(str(run / "tensorboard"))
    events.Reload()
    metrics = pd.read_csv(run / "metrics.csv")
    logged = {e.step: e.value for e in events.Scalars("eval/global_return")}
    assert logged == pytest.approx(
        dict(zip(metrics["step"], metrics["global_return"], strict=True))
    )
    train = pd.read_csv(run / "train.csv")
    critic = [e.value for e in events.Scalars("train/critic_loss")]
    assert critic == pytest.approx(train["critic_loss"].tolist())


def test_wandb_is_offline_or_refused_with_the_extra_to_install(
    tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    run = tmp_path / "run"
    if importlib.util.find_spec("wandb") is None:
        assert main([*RUN, "--logger", "wandb", "--out", str(run)]) == 2
        assert "pip install 'tacrl[wandb]'" in capsys.readouterr().err
        assert not run.exists()  # refused before anything was written
    else:
        monkeypatch.delenv("WANDB_MODE", raising=False)
        assert main([*RUN, "--logger", "wandb", "--out", str(run)]) == 0
        assert any((run / "wandb").glob("offline-run-*"))
