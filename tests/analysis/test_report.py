"""``tacrl report`` and :func:`tacrl.analysis.load_runs` on tiny real runs."""

from __future__ import annotations

import itertools
import json
import shutil
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tacrl.analysis import load_runs
from tacrl.analysis.loading import method_attributes
from tacrl.cli import build_config, main, make_parser
from tacrl.registry import resolve
from tacrl.runner import Runner

TINY = [
    "--benchmark", "quadratic", "--tasks", "2", "--steps", "160", "--eval-every", "40",
    "--eval-episodes", "2", "--warmup-steps", "20", "--burnin-steps", "20", "--batch-size", "8",
    "--hidden", "8,8", "--log-every", "20", "--no-progress",
]  # fmt: skip


def _compare(out: Path, methods: list[str], dims: int) -> None:
    """Runs laid out as ``tacrl compare`` lays them out (``<method>/seed_<k>``), one torch
    thread each (compare's thread share is slow for networks this small)."""
    for method, seed in itertools.product(methods, (0, 1)):
        args = make_parser().parse_args(["run", "--method", method, "--seed", str(seed), *TINY])
        config = build_config(args)
        config.benchmark.dims, config.torch_threads = dims, 1
        Runner(resolve(config), out / method / f"seed_{seed}", progress=False).run()


@pytest.fixture(scope="module")
def sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two settings (2 and 3 dims) of real tiny runs: a comparison of four methods on 2 dims,
    ER and MTL on 3 dims, each with seeds 0 and 1."""
    root = tmp_path_factory.mktemp("sweep")
    _compare(root / "dims2", ["er", "finetuning", "mtl", "independent"], dims=2)
    _compare(root / "dims3", ["er", "mtl"], dims=3)
    return root


@pytest.fixture(scope="module")
def with_diagnostics(sweep: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The sweep with stand-in gradient-conflict and parameter-entropy columns in train.csv (the
    diagnostics another part of issue 10 adds), so their sections are drawn."""
    root = tmp_path_factory.mktemp("diagnostics") / "runs"
    shutil.copytree(sweep, root)
    rng = np.random.default_rng(0)
    for train_file in root.rglob("train.csv"):
        train = pd.read_csv(train_file)
        n = len(train)
        for column in ("actor_grad_std", "critic_grad_std"):
            train[column] = rng.uniform(0.01, 1.0, n)
        for column in ("actor_param_entropy", "critic_param_entropy"):
            train[column] = np.linspace(5.0, 4.0, n) + rng.normal(0, 0.05, n)
        train.to_csv(train_file, index=False)
    return root


class _Links(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.images: list[str] = []
        self.links: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        values = dict(attrs)
        if tag == "img" and values.get("src"):
            self.images.append(values["src"])
        if tag == "a" and values.get("href") and not values["href"].startswith("#"):
            self.links.append(values["href"])


def _check_report(out: Path, expected: set[str]) -> tuple[dict, str]:
    manifest = json.loads((out / "report.json").read_text())
    files = set(manifest["files"])
    assert expected <= files, sorted(expected - files)
    for name in files:
        path = out / name
        assert path.is_file(), name
        if name.endswith(".png"):
            assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        else:
            pd.read_csv(path)  # every table opens with pandas
    page = (out / "index.html").read_text()
    parser = _Links()
    parser.feed(page)
    referenced = set(parser.images) | set(parser.links)
    assert referenced == files  # every file shown or linked, and nothing else
    assert all((out / name).is_file() for name in referenced)
    assert {n for n in files if n.endswith(".png")} == set(parser.images)
    return manifest, page


SECTION_FILES = {
    "runs.csv", "methods.csv", "curves_0.png", "curves_1.png", "aggregates.csv",
    "aggregates.png", "probability_of_improvement.csv", "probability_of_improvement.png",
    "performance_profiles.csv", "performance_profiles.png", "synthetic_dims.csv",
    "synthetic_dims.png", "cl_vs_mtl.csv", "cl_vs_mtl.png", "spearman_rho.csv",
    "spearman_p.csv", "correlation.png", "cw_metrics.csv", "cw_summary.csv",
}  # fmt: skip
DIAGNOSTIC_FILES = {
    "conflict_stability.csv", "conflict_stability.png", "param_entropy_0.png",
    "param_entropy_1.png",
}  # fmt: skip


def test_report_on_a_sweep(sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "report"
    assert main(["report", str(sweep), "--out", str(out), "--bootstrap-reps", "200"]) == 0
    printed = capsys.readouterr().out
    assert f"report: {out / 'index.html'}" in printed
    manifest, page = _check_report(out, SECTION_FILES)
    assert manifest["runs"] == 12
    skipped = dict(manifest["skipped"])
    assert "the quadratic runs span one value of timesteps (160)" in skipped.values()
    assert "gradient conflict / Q stability scatter" in skipped
    assert "parameter-movement entropy" in skipped
    assert "forward transfer" in skipped  # quadratic: returns, no success rates
    for what in skipped:
        assert f"skipped {what}:" in printed
        assert what in page
    # Standardised scores: within each setting, mean 0.
    runs = pd.read_csv(out / "runs.csv")
    assert len(runs) == 12 and set(runs["dims"]) == {2, 3}
    aggregates = pd.read_csv(out / "aggregates.csv")
    iqm = aggregates[
        (aggregates["metric"] == "z.final_global_return") & (aggregates["statistic"] == "iqm")
    ]
    assert set(iqm["method"]) == {"er", "finetuning", "mtl", "independent"}
    assert (iqm["low"] <= iqm["estimate"] + 1e-12).all() and (
        iqm["estimate"] <= iqm["high"] + 1e-12
    ).all()
    cl_vs_mtl = pd.read_csv(out / "cl_vs_mtl.csv")
    assert set(zip(cl_vs_mtl["method"], cl_vs_mtl["setting_kind"], strict=True)) == {
        ("er", "CL"),
        ("mtl", "MTL"),
    }
    cw = pd.read_csv(out / "cw_metrics.csv")
    assert "mtl" not in set(cw["method"]) and len(cw) == 8


def test_report_with_diagnostics_draws_their_sections(
    with_diagnostics: Path, tmp_path: Path
) -> None:
    out = tmp_path / "report"
    assert main(["report", str(with_diagnostics), "--out", str(out), "--bootstrap-reps", "50"]) == 0
    _check_report(out, SECTION_FILES | DIAGNOSTIC_FILES)
    rho = pd.read_csv(out / "spearman_rho.csv")
    assert {"z.train_tail.actor_grad_std", "z.train_tail.critic_grad_std"} <= set(rho["column"])


def test_report_on_one_run_and_replacing_an_earlier_report(sweep: Path, tmp_path: Path) -> None:
    out = tmp_path / "report"
    assert main(["report", str(sweep), "--out", str(out), "--bootstrap-reps", "50"]) == 0
    assert (out / "synthetic_dims.png").is_file()
    one = sweep / "dims2" / "er" / "seed_0"
    assert main(["report", str(one), "--out", str(out), "--bootstrap-reps", "50"]) == 0
    manifest, _ = _check_report(out, {"runs.csv", "curves_0.png", "aggregates.png"})
    assert not (out / "synthetic_dims.png").exists()  # the earlier report's file is gone
    assert not (out / "curves_1.png").exists()
    skipped = dict(manifest["skipped"])
    assert skipped["probability of improvement"] == "needs at least two methods"
    assert skipped["Spearman correlations"] == "needs at least 3 runs, got 1"


@pytest.mark.parametrize(
    ("target", "message"),
    [
        ("missing", "does not exist"),
        ("empty", "is not a tacrl run directory and holds none"),
        ("file.txt", "is not a directory"),
    ],
)
def test_report_errors_are_one_line(
    target: str, message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "file.txt").write_text("x")
    assert main(["report", str(tmp_path / target), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("tacrl: error: runs: ") and message in err and "\n" not in err


def test_report_refuses_a_foreign_non_empty_out(
    sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "notes.txt").write_text("mine")
    assert main(["report", str(sweep / "dims3"), "--out", str(tmp_path)]) == 2
    assert "holds no earlier report" in capsys.readouterr().err
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_load_runs_columns(sweep: Path) -> None:
    runs = load_runs([sweep / "dims2", sweep / "dims2" / "er"])  # overlapping paths: once each
    assert len(runs) == 8
    row = runs[runs["run"] == "er/seed_0"].iloc[0]
    assert row["method"] == "er" and row["config.sac.batch_size"] == 8
    assert row["config.model.hidden_sizes"] == "8,8" and row["hidden_size"] == 8
    assert row["final_eval.step"] == 160
    assert row["final_eval.global_return"] == pytest.approx(row["final_global_return"])
    train = pd.read_csv(Path(row["run_dir"]) / "train.csv")
    assert row["train_tail.q_std"] == pytest.approx(train["q_std"].tail(1).mean())  # 10% of 8
    assert row["q_mean_std_over_training"] == pytest.approx(train["q_mean"].std(ddof=0))
    assert (row["ER"], row["MTL"], row["RNN"]) == (1, 0, 0)
    assert row["setting"] == "quadratic, 2 tasks, 2 dims, 160 steps"
    by_method = runs.groupby("method")["num_parameters"].first()
    assert by_method["independent"] == 2 * by_method["er"]  # one agent per task


def test_method_attributes_from_configs() -> None:
    def attrs(strategy: str, encoder: str, head: str) -> dict:
        model = {"encoder": encoder, "head": head, "hidden_sizes": [32, 64]}
        config = {"strategy": {"name": strategy}, "model": model}
        return method_attributes(config)

    assert attrs("er", "rnn", "single") | {"num_parameters": 0} == {
        "ER": 1, "RNN": 1, "TX": 0, "TaskID": 0, "MH": 0, "MTL": 0, "hidden_size": 64,
        "num_parameters": 0,
    }  # fmt: skip
    assert attrs("er-ta", "tx", "tamh")["ER"] == 1 and attrs("er-ta", "tx", "tamh")["MH"] == 1
    assert attrs("mtl", "taskid", "multi")["ER"] == 0
    assert attrs("mtl", "taskid", "multi")["TaskID"] == 1
    assert attrs("finetuning", "none", "multi")["MH"] == 1


def test_incomplete_runs_are_listed_and_left_out_of_summaries(sweep: Path, tmp_path: Path) -> None:
    runs_dir = tmp_path / "runs"
    shutil.copytree(sweep / "dims3", runs_dir)
    summary_file = runs_dir / "er" / "seed_1" / "summary.json"
    summary = json.loads(summary_file.read_text())
    summary["status"] = "diverged"
    summary_file.write_text(json.dumps(summary))
    out = tmp_path / "report"
    assert main(["report", str(runs_dir), "--out", str(out), "--bootstrap-reps", "50"]) == 0
    manifest, _ = _check_report(out, {"runs.csv", "aggregates.csv"})
    assert (
        dict(manifest["skipped"])["run er/seed_1"] == "status 'diverged': left out of every summary"
    )
    runs = pd.read_csv(out / "runs.csv")
    assert len(runs) == 4 and runs["z.final_global_return"].isna().sum() == 1
    completed = runs.dropna(subset=["z.final_global_return"])
    assert completed["z.final_global_return"].mean() == pytest.approx(0.0, abs=1e-9)
    assert completed["z.final_global_return"].std(ddof=0) == pytest.approx(1.0)
    aggregates = pd.read_csv(out / "aggregates.csv")
    assert set(aggregates.loc[aggregates["method"] == "er", "runs"]) == {1}
