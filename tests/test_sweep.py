"""Sweeps end to end: grouping into populations, a local sweep with an injected failure,
resume after a killed sweep and a killed worker, the Ray backend, status and results."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tacrl.cli import main
from tacrl.config import RunConfig
from tacrl.errors import ConfigError
from tacrl.population import check_compatible
from tacrl.registry import resolve
from tacrl.runner import Runner
from tacrl.sweep import worker
from tacrl.sweep.execute import SweepOptions, plan_units
from tacrl.sweep.plan import (
    MIN_POPULATION,
    Manifest,
    PlannedRun,
    group_units,
    model_family,
    read_ledger,
    run_state,
)

SPEC = """
name: tiny
fixed:
  benchmark.name: quadratic
  benchmark.dims: 2
  benchmark.num_tasks: 2
  total_steps: 240
  checkpoint_every: 60
  eval.episodes: 1
  sac.warmup_steps: 20
  sac.burnin_steps: 20
grid:
  method: [er, 3rl]
search:
  sac.lr: {log_uniform: [1.0e-4, 1.0e-2]}
  sac.batch_size: {int_uniform: [8, 32]}
  model.hidden_sizes: {choice: [[16, 16]]}
  eval.every: {fraction_of: total_steps, fraction: 0.5, min: 10}
"""


@pytest.fixture
def spec_file(tmp_path: Path) -> Path:
    path = tmp_path / "tiny.yaml"
    path.write_text(SPEC)
    return path


def _config(method: str, **fields: object) -> RunConfig:
    config = RunConfig(method=method, total_steps=1000)
    config.benchmark.dims = 4
    for path, value in fields.items():
        group, name = path.split("__")
        setattr(getattr(config, group), name, value)
    return resolve(config)


def _runs(configs: list[RunConfig]) -> list[PlannedRun]:
    return [PlannedRun(f"r{i:06d}", i, {}) for i in range(len(configs))]


def test_units_hold_only_compatible_runs_and_respect_the_limits() -> None:
    configs = [
        _config("er"),
        _config("finetuning", sac__batch_size=64),
        _config("3rl"),
        _config("3rl", model__history_length=4),
        _config("er-tx", model__tx_heads=2),
        _config("er-tx", model__tx_heads=2, model__history_length=4),  # windows padded: shares
        _config("er-taskid", benchmark__num_tasks=4),  # one-hots padded within a task range:
        _config("er-taskid", benchmark__num_tasks=8),  # shares with the 4 tasks
        _config("er-taskid", benchmark__num_tasks=16),  # a larger range: alone
        _config("er-tamh", benchmark__num_tasks=4),  # TAMH heads are never padded: alone
        _config("er-tamh", benchmark__num_tasks=8),
        _config("er", model__hidden_sizes=[32, 32]),
        _config("mtl"),
    ]
    by_width = group_units(_runs(configs), configs, max_size=32)
    members = {u.unit_id: [configs[int(r[1:])] for r in u.run_ids] for u in by_width}
    for unit_configs in members.values():
        check_compatible(unit_configs)  # raises for an incompatible pair
    sizes = sorted(len(u.run_ids) for u in by_width)
    # er + finetuning + mtl share one (MLP, width 64), the two transformers of different
    # history lengths one, the TaskID runs of 4 and 8 tasks one; everything else alone (the
    # GRUs of different history lengths too).
    assert sizes == [1, 1, 1, 1, 1, 1, 2, 2, 3]
    merged = group_units(_runs(configs), configs, max_size=32, by_width=False)
    assert sorted(len(u.run_ids) for u in merged) == [1, 1, 1, 1, 1, 2, 2, 4]
    capped = group_units(_runs(configs), configs, max_size=2, by_width=False)
    assert max(len(u.run_ids) for u in capped) == 2
    assert sum(len(u.run_ids) for u in capped) == len(configs)
    # A replay budget below two members' buffers keeps every member alone.
    tight = group_units(_runs(configs), configs, max_size=32, memory_bytes=1.0)
    assert all(len(u.run_ids) == 1 for u in tight)
    with pytest.raises(ConfigError, match="population-size"):
        group_units(_runs(configs), configs, max_size=0)
    # Compiled runs share populations apart from eager ones; with the fused GRU kernel, which
    # a population cannot compile, they train alone.
    compiled = [_config("er", sac__compile=True) for _ in range(3)] + [_config("er")] * 2
    compiled += [_config("3rl", sac__compile=True) for _ in range(2)]
    units = group_units(_runs(compiled), compiled, max_size=32)
    assert sorted(len(u.run_ids) for u in units) == [1, 1, 2, 3]


def test_mh_runs_share_units_across_task_counts_only_where_their_own_leave_them_short() -> None:
    """MH (and TaskID) runs are cut by their own number of tasks first; only the runs left
    over share a unit with other numbers of tasks of the same range (padded to the largest),
    and every unit is one that a population accepts."""
    tasks = [2, 2, 2, 4, 16, 2, 256]
    configs = [_config("er-mh", benchmark__num_tasks=t) for t in tasks]
    units = group_units(_runs(configs), configs, max_size=2)
    held = sorted(sorted(configs[int(r[1:])].benchmark.num_tasks for r in u.run_ids) for u in units)
    # four runs of 2 tasks fill two units; 4 tasks is left over with no other run of its
    # range left over; 16 and 256 are in other ranges
    assert held == [[2, 2], [2, 2], [4], [16], [256]]
    configs[5].benchmark.num_tasks = 8  # now one run of 2 tasks is left over, with the 4 and 8
    units = group_units(_runs(configs), configs, max_size=2)
    held = sorted(sorted(configs[int(r[1:])].benchmark.num_tasks for r in u.run_ids) for u in units)
    assert held == [[2, 2], [2, 4], [8], [16], [256]]
    for unit in units:
        check_compatible([configs[int(r[1:])] for r in unit.run_ids])


def test_runs_of_different_total_steps_share_units_longest_first() -> None:
    def held(steps: list[int], **options: object) -> list[list[int]]:
        configs = [_config("er") for _ in steps]
        for config, n in zip(configs, steps, strict=True):
            config.total_steps = n
        units = group_units(_runs(configs), configs, **options)  # type: ignore[arg-type]
        assert sum(len(u.run_ids) for u in units) == len(configs)
        return sorted([configs[int(r[1:])].total_steps for r in u.run_ids] for u in units)

    steps = [1000, 4000, 2000, 4000, 1000, 2000, 4000]
    # Longest first, cut in threes: the members of a unit finish close together.
    assert held(steps, max_size=3) == [[1000], [2000, 2000, 1000], [4000] * 3]
    assert held(steps, max_size=3, by_steps=True) == [[1000, 1000], [2000, 2000], [4000] * 3]
    # A unit's longest runs stay with the shorter ones, however few: once those finish, the
    # worker's population trains the rest alone (Population's solo_below).
    assert held([4000, 1000, 1000, 1000, 1000], max_size=32) == [[4000] + [1000] * 4]
    assert held([4000] * 33 + [1000] * 10, max_size=32) == [[4000] + [1000] * 10, [4000] * 32]


def _sweep(args: list[str], env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """``tacrl sweep ...`` in a subprocess, as a user runs it."""
    return subprocess.run(
        [sys.executable, "-m", "tacrl.cli", "sweep", *args],
        capture_output=True,
        text=True,
        env={**os.environ, **(env or {})},
        timeout=600,
    )


def test_local_sweep_records_an_injected_failure_and_finishes_the_others(
    spec_file: Path, tmp_path: Path
) -> None:
    out = tmp_path / "sweep"
    # --min-population 3: the three runs of each method train as a population (by default
    # MLP and GRU units train as populations from 4 runs on).
    args = ["--workers", "2", "--retries", "1", "--min-population", "3"]
    done = _sweep(
        [str(spec_file), "--samples", "6", "--out", str(out), *args],
        env={"TACRL_SWEEP_INJECT_FAILURE": "r000001@100"},
    )
    assert done.returncode == 1, done.stderr  # some runs failed
    manifest = Manifest.read(out)
    states = {r.run_id: run_state(out, r.run_id) for r in manifest.runs}
    assert states["r000001"].status == "failed"
    assert states["r000001"].failures == 2  # the first attempt and one retry
    assert "injected failure" in (states["r000001"].last_error or "")
    assert all(s.status == "completed" for rid, s in states.items() if rid != "r000001")
    summary = json.loads((out / "runs" / "r000001" / "summary.json").read_text())
    assert summary["error"]["type"] == "RuntimeError"
    assert "Traceback" in summary["error"]["traceback"]
    # r000001 failed inside a population (three runs of one method): the others of it
    # completed in that same attempt, unharmed.
    unit = read_ledger(out, "r000001")[0]["unit"]
    partners = [
        rid for rid in states if rid != "r000001" and read_ledger(out, rid)[0]["unit"] == unit
    ]
    assert len(partners) == 2
    assert all(read_ledger(out, rid)[0]["outcome"] == "completed" for rid in partners)

    results = pd.read_csv(out / "results.csv")
    assert list(results["run_id"]) == [r.run_id for r in manifest.runs]
    assert dict(zip(results["run_id"], results["status"], strict=True))["r000001"] == "failed"
    assert results.loc[results["status"] == "completed", "final_global_return"].notna().all()
    evals = pd.read_csv(out / "evals.csv")
    completed = set(results.loc[results["status"] == "completed", "run_id"])
    assert set(evals["run_id"]) == completed  # r000001 failed before its first evaluation

    status = _sweep(["status", str(out)])
    assert "done 5" in status.stdout and "failed 1" in status.stdout, status.stdout
    assert "r000001: 2 failed attempt(s)" in status.stdout


def test_units_under_the_model_familys_minimum_train_their_runs_one_after_another(
    spec_file: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "sweep"
    assert main(["sweep", str(spec_file), "--samples", "6", "--out", str(out), "--dry-run"]) == 0
    manifest = Manifest.read(out)
    units = plan_units(out, manifest, SweepOptions())
    unit = next(u for u in units if manifest.runs[int(u.run_ids[0][1:])].config["method"] == "er")
    runs = [next(r for r in manifest.runs if r.run_id == rid) for rid in unit.run_ids]
    assert len(runs) == 3 and model_family(runs[0].run_config()) == "mlp"
    assert MIN_POPULATION == {"mlp": 4, "rnn": 4, "tx": 3}
    built: list[int] = []

    class CountingPopulation(worker.Population):
        def __init__(self, configs: list[RunConfig], *args: object, **kwargs: object) -> None:
            built.append(len(configs))
            super().__init__(configs, *args, **kwargs)

    monkeypatch.setattr(worker, "Population", CountingPopulation)
    # Three MLP runs: under the default minimum of 4, one after another.
    statuses = worker.run_unit(worker.WorkerSettings(str(out)), unit, runs)
    assert built == [] and set(statuses.values()) == {"completed"}
    # The same unit from scratch with a minimum of 3: one population.
    for run in runs:
        shutil.rmtree(out / "runs" / run.run_id)
        (out / "ledger" / f"{run.run_id}.json").unlink()
    statuses = worker.run_unit(worker.WorkerSettings(str(out), min_population=3), unit, runs)
    assert built == [3] and set(statuses.values()) == {"completed"}
    with pytest.raises(ConfigError, match="min-population"):
        SweepOptions(min_population=0).check()


def test_a_unit_of_runs_of_different_lengths_trains_each_as_alone(
    spec_file: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The default grouping puts runs of different total steps in one population: the short
    ones leave the batch when done, and the long ones, fewer than the minimum population of
    3, go on alone (their own act and update); each gives its single run's numbers (to float
    rounding: the sampled batch sizes differ, and a smaller batch padded to the population's
    largest sums its loss over zero padding, docs/population.md; bit for bit with equal
    batch sizes)."""
    spec = spec_file.read_text().replace("  total_steps: 240\n", "")
    spec = spec.replace("  method: [er, 3rl]", "  method: [er]\n  total_steps: [120, 240]")
    spec_file.write_text(spec)
    out = tmp_path / "sweep"
    assert main(["sweep", str(spec_file), "--samples", "4", "--out", str(out), "--dry-run"]) == 0
    manifest = Manifest.read(out)
    units = plan_units(out, manifest, SweepOptions(min_population=3))
    assert len(units) == 1 and len(units[0].run_ids) == 4
    runs = [next(r for r in manifest.runs if r.run_id == rid) for rid in units[0].run_ids]
    assert sorted(r.run_config().total_steps for r in runs) == [120, 120, 240, 240]
    alone: dict[int, int] = {}  # total steps -> steps trained alone (Runner.train_step)
    original = Runner.train_step

    def counted(self: Runner) -> None:
        alone[self.config.total_steps] = alone.get(self.config.total_steps, 0) + 1
        original(self)

    monkeypatch.setattr(Runner, "train_step", counted)
    settings = worker.WorkerSettings(str(out), min_population=3)
    statuses = worker.run_unit(settings, units[0], runs)
    monkeypatch.undo()
    assert set(statuses.values()) == {"completed"}
    assert alone == {240: 2 * 120}  # both long runs, from step 120 on
    for run in runs:
        single = Runner(run.run_config(), progress=False).run()
        metrics = pd.read_csv(out / "runs" / run.run_id / "metrics.csv")
        assert metrics["step"].max() == run.run_config().total_steps
        np.testing.assert_allclose(
            metrics.select_dtypes("number").to_numpy(),
            single.metrics.select_dtypes("number").to_numpy(),
            rtol=1e-6,
        )


def test_killed_sweep_resumes_without_rerunning_finished_runs(
    spec_file: Path, tmp_path: Path
) -> None:
    out = tmp_path / "sweep"
    args = [str(spec_file), "--samples", "6", "--out", str(out), "--workers", "1"]
    args += ["--population-size", "1"]  # six units, one after the other
    process = subprocess.Popen(
        [sys.executable, "-m", "tacrl.cli", "sweep", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # its own process group: driver and workers die together
    )
    deadline = time.monotonic() + 300
    finished: list[str] = []
    while time.monotonic() < deadline and len(finished) < 2:
        time.sleep(0.2)
        if (out / "manifest.json").is_file():
            runs = Manifest.read(out).runs
            finished = [r.run_id for r in runs if run_state(out, r.run_id).status == "completed"]
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    assert 2 <= len(finished) < 6, "the sweep ended before it could be killed"
    before = {rid: (out / "runs" / rid / "summary.json").stat().st_mtime_ns for rid in finished}
    again = _sweep(args)
    assert again.returncode == 0, again.stderr
    manifest = Manifest.read(out)
    assert all(run_state(out, r.run_id).status == "completed" for r in manifest.runs)
    for rid, mtime in before.items():
        assert (out / "runs" / rid / "summary.json").stat().st_mtime_ns == mtime
        # Trained once: no attempt after the kill (the kill may even have come between the
        # run's completion and its worker's ledger entry).
        assert len(read_ledger(out, rid)) <= 1
    # A changed sweep in the same directory is refused, naming what differs.
    changed = _sweep([*args[:-4], "--seed", "1"])
    assert changed.returncode == 2 and "seed" in changed.stderr


def test_a_killed_worker_costs_only_the_steps_since_its_checkpoint(
    spec_file: Path, tmp_path: Path
) -> None:
    spec = spec_file.read_text().replace("total_steps: 240", "total_steps: 3000")
    spec = spec.replace("checkpoint_every: 60", "checkpoint_every: 300")
    spec_file.write_text(spec)
    out = tmp_path / "sweep"
    out_flags = ["--out", str(out), "--workers", "1"]
    process = subprocess.Popen(
        [sys.executable, "-m", "tacrl.cli", "sweep", str(spec_file), "--samples", "1", *out_flags],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    checkpoint = out / "runs" / "r000000" / "checkpoint.pt"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and not checkpoint.is_file():
        time.sleep(0.1)
    inflight = next((out / "inflight").glob("*.json"))
    os.kill(json.loads(inflight.read_text())["pid"], signal.SIGKILL)
    _, stderr = process.communicate(timeout=600)
    assert process.returncode == 0, stderr
    first, second = read_ledger(out, "r000000")
    assert first["outcome"] == "failed" and "SIGKILL" in first["error"]
    assert second["outcome"] == "completed"
    assert second["start_step"] >= 300 and second["start_step"] % 300 == 0


def test_dry_run_lists_the_manifest_and_trains_nothing(spec_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    code = main(["sweep", str(spec_file), "--samples", "5", "--out", str(out), "--dry-run"])
    assert code == 0
    manifest = Manifest.read(out)
    assert manifest.samples == 5 and len(manifest.runs) == 5
    assert not any((out / "runs").iterdir())
    # The same command samples the same configurations; more samples extend the sweep.
    assert main(["sweep", str(spec_file), "--samples", "5", "--out", str(out), "--dry-run"]) == 0
    assert Manifest.read(out).runs == manifest.runs
    assert main(["sweep", str(spec_file), "--samples", "7", "--out", str(out), "--dry-run"]) == 0
    assert Manifest.read(out).runs[:5] == manifest.runs
    assert main(["sweep", str(spec_file), "--samples", "3", "--out", str(out), "--dry-run"]) == 2


def test_max_steps_caps_runs_and_keeps_a_capped_sweep_apart(
    spec_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sweep"
    args = ["sweep", str(spec_file), "--samples", "2", "--out", str(out), "--dry-run"]
    assert main([*args, "--max-steps", "100"]) == 0
    manifest = Manifest.read(out)
    assert manifest.max_steps == 100
    assert all(r.run_config().total_steps == 100 for r in manifest.runs)
    assert main(args) == 2  # the uncapped sweep does not continue the capped one
    assert "max-steps" in capsys.readouterr().err


def test_bad_sweep_input_is_refused_before_anything_is_written(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    assert main(["sweep", "no-such-spec", "--samples", "2", "--out", str(out)]) == 2
    assert main(["sweep", "paper-synthetic", "--samples", "0", "--out", str(out)]) == 2
    bad_retries = ["--samples", "2", "--out", str(out), "--retries", "-1"]
    assert main(["sweep", "paper-synthetic", *bad_retries]) == 2
    assert not out.exists()
    assert main(["sweep", "status", str(tmp_path / "nothing")]) == 2


def test_ray_backend_runs_a_sweep_on_a_local_instance(spec_file: Path, tmp_path: Path) -> None:
    pytest.importorskip("ray")
    out = tmp_path / "sweep"
    ray_flags = ["--ray-num-cpus", "2", "--max-steps", "120"]
    done = _sweep(
        [str(spec_file), "--samples", "4", "--out", str(out), "--backend", "ray", *ray_flags],
        env={"TACRL_SWEEP_INJECT_FAILURE": "r000002@50"},
    )
    assert done.returncode == 1, done.stderr
    manifest = Manifest.read(out)
    states = {r.run_id: run_state(out, r.run_id).status for r in manifest.runs}
    assert states == {
        "r000000": "completed",
        "r000001": "completed",
        "r000002": "failed",
        "r000003": "completed",
    }
    hosts = {e["pid"] for r in manifest.runs for e in read_ledger(out, r.run_id) if "pid" in e}
    assert os.getpid() not in hosts  # trained by Ray workers, not the driver
    assert (out / "results.parquet").is_file()
    table = pd.read_parquet(out / "results.parquet")
    assert (table["status"] == "completed").sum() == 3


def test_report_reads_a_sweep_results_table(spec_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    done = _sweep([str(spec_file), "--samples", "4", "--out", str(out), "--workers", "2"])
    assert done.returncode == 0, done.stderr
    report = tmp_path / "report"
    assert main(["report", str(out / "results.csv"), "--out", str(report)]) == 0
    assert (report / "index.html").is_file()
    html = (report / "index.html").read_text()
    assert "4 runs" in html or "4</" in html


def test_sigterm_to_the_driver_checkpoints_every_run_and_a_rerun_finishes(
    spec_file: Path, tmp_path: Path
) -> None:
    spec_file.write_text(spec_file.read_text().replace("total_steps: 240", "total_steps: 3000"))
    out = tmp_path / "sweep"
    args = [str(spec_file), "--samples", "2", "--out", str(out), "--workers", "2"]
    process = subprocess.Popen(
        [sys.executable, "-m", "tacrl.cli", "sweep", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and len(list(out.glob("runs/*/checkpoint.pt"))) < 2:
        time.sleep(0.1)
    process.send_signal(signal.SIGTERM)  # the driver only: it stops its workers
    _, stderr = process.communicate(timeout=300)
    assert process.returncode == 130, stderr
    assert "run the same command again" in stderr
    manifest = Manifest.read(out)
    assert {run_state(out, r.run_id).status for r in manifest.runs} == {"interrupted"}
    assert set(pd.read_csv(out / "results.csv")["status"]) == {"interrupted"}
    again = _sweep(args)
    assert again.returncode == 0, again.stderr
    for run in manifest.runs:
        assert run_state(out, run.run_id).status == "completed"
        assert read_ledger(out, run.run_id)[-1]["start_step"] > 0  # resumed, not restarted


def test_the_ray_backend_without_ray_installed_is_refused_in_one_line(
    spec_file: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    out = tmp_path / "sweep"
    code = main(["sweep", str(spec_file), "--samples", "2", "--out", str(out), "--backend", "ray"])
    assert code == 2
    assert "pip install 'tacrl[ray]'" in capsys.readouterr().err
