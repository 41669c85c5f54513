"""Actor snapshots and the PCA of the actor's contexts (``tacrl analyze representations``)."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from tacrl.cli import main

RUN = ["run", "--tasks", "2", "--dims", "2", "--steps", "200", "--eval-every", "100"]
RUN += ["--eval-episodes", "1", "--episode-length", "20", "--no-progress"]


def test_snapshots_are_kept_and_analysed(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    run = tmp_path / "run"
    assert main([*RUN, "--method", "3rl", "--snapshot-every", "100", "--out", str(run)]) == 0
    snapshots = sorted(p.name for p in (run / "snapshots").iterdir())
    assert snapshots == ["step_000000000.pt", "step_000000100.pt", "step_000000200.pt"]
    assert main(["analyze", "representations", str(run)]) == 0
    assert "representations.png" in capsys.readouterr().out
    table = pd.read_csv(run / "representations" / "representations.csv")
    assert (run / "representations" / "representations.png").stat().st_size > 10_000
    assert sorted(table["snapshot_step"].unique()) == [0, 100, 200]
    assert sorted(table["task"].unique()) == [0, 1]
    # one 20-step episode per task and snapshot, its first step included
    assert len(table) == 3 * 2 * 20 and set(table["t"]) == set(range(20))
    assert {"pc1", "pc2", "explained"} <= set(table.columns)
    # ... and tacrl report shows them
    assert main(["report", str(run), "--out", str(tmp_path / "report")]) == 0
    index = (tmp_path / "report" / "index.html").read_text()
    assert 'src="representations_0.png"' in index or "representations_0.png" in index
    assert (tmp_path / "report" / "representations_0.png").is_file()


def test_runs_without_snapshots_or_contexts_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    plain = tmp_path / "plain"
    assert main([*RUN, "--method", "3rl", "--out", str(plain)]) == 0
    assert main(["analyze", "representations", str(plain)]) == 2
    assert "--snapshot-every" in capsys.readouterr().err
    mlp = tmp_path / "mlp"
    assert main([*RUN, "--method", "er", "--snapshot-every", "100", "--out", str(mlp)]) == 0
    assert main(["analyze", "representations", str(mlp)]) == 2
    assert "history encoder" in capsys.readouterr().err
