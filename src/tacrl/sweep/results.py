"""A sweep's results as tables, and where it stands.

``results`` (one row per sampled run, finished or not): ``run_id``, ``status`` (the run's own,
``pending`` for a run never started), ``attempts`` and ``failures`` (from its ledger), ``error``
(the last failure's first line), the spec's variables as ``meta.<name>``, the sampled values as
``sampled.<path>``, and for every run with outputs all the columns of
:func:`tacrl.analysis.loading.load_runs` (resolved config, final metrics, diagnostics, method
attributes, setting). ``run_dir`` is relative to the sweep directory, so the table travels with
it. ``evals``: every row of every run's ``metrics.csv`` with its ``run_id``.

Both are written as Parquet when pyarrow is installed and always as CSV; ``tacrl report`` reads
either (``tacrl report DIR/results.parquet``) or the sweep directory itself.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import pandas as pd

from tacrl.analysis.loading import flatten, is_run_dir, read_csv_or_none, run_row
from tacrl.io import atomic_write_bytes, atomic_write_text
from tacrl.sweep.execute import count_states
from tacrl.sweep.plan import RUNS_DIR, Manifest, read_ledger, run_dir, run_state

RESULTS = "results"
EVALS = "evals"


def collect_results(sweep_dir: Path, manifest: Manifest) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The ``results`` and ``evals`` tables of the sweep (see the module docstring)."""
    rows: list[dict[str, Any]] = []
    evals: list[pd.DataFrame] = []
    parent = sweep_dir / RUNS_DIR
    for run in manifest.runs:
        path = run_dir(sweep_dir, run.run_id)
        state = run_state(sweep_dir, run.run_id)
        ledger = read_ledger(sweep_dir, run.run_id)
        row: dict[str, Any] = {
            "run_id": run.run_id,
            "status": state.status or "pending",
            "attempts": len(ledger),
            "failures": state.failures,
            "error": state.last_error.strip().splitlines()[-1] if state.last_error else None,
        }
        row.update({f"meta.{k}": v for k, v in run.meta.items()})
        row.update(flatten(run.config, prefix="sampled."))
        if is_run_dir(path):
            details = run_row(path, parent)
            details.pop("status", None)
            details["run_dir"] = str(Path(RUNS_DIR) / run.run_id)
            row.update(details)
            table = read_csv_or_none(path / "metrics.csv")
            if table is not None and not table.empty:
                table.insert(0, "run_id", run.run_id)
                evals.append(table)
        rows.append(row)
    results = pd.DataFrame(rows)
    evals_table = pd.concat(evals, ignore_index=True) if evals else pd.DataFrame(columns=["run_id"])
    return results, evals_table


def write_results(sweep_dir: Path, manifest: Manifest) -> list[Path]:
    """Write ``results`` and ``evals`` (Parquet if pyarrow is there, and CSV); the paths."""
    results, evals = collect_results(sweep_dir, manifest)
    written = []
    for name, table in ((RESULTS, results), (EVALS, evals)):
        atomic_write_text(sweep_dir / f"{name}.csv", table.to_csv(index=False))
        written.append(sweep_dir / f"{name}.csv")
        if _has_pyarrow():
            buffer = io.BytesIO()
            table.to_parquet(buffer, index=False)
            atomic_write_bytes(sweep_dir / f"{name}.parquet", buffer.getvalue())
            written.append(sweep_dir / f"{name}.parquet")
    return written


def _has_pyarrow() -> bool:
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        return False
    return True


def read_results(path: Path) -> pd.DataFrame:
    """A results table (``.parquet`` or ``.csv``), ``run_dir`` made absolute again."""
    table = pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path)
    if "run_dir" in table:
        table["run_dir"] = [
            str((path.parent / d).resolve()) if isinstance(d, str) else d for d in table["run_dir"]
        ]
    return table


def status_text(sweep_dir: Path, manifest: Manifest) -> str:
    """What ``tacrl sweep status`` prints: the counts, then each failed run's last error."""
    counts = count_states(sweep_dir, manifest)
    cap = "" if manifest.max_steps is None else f", max-steps {manifest.max_steps}"
    lines = [
        f"sweep {manifest.name}: {manifest.samples} runs (seed {manifest.seed}{cap})",
        f"  done {counts['done']} (diverged {counts['diverged']})  running {counts['running']}"
        f"  failed {counts['failed']}  left {counts['left']}",
    ]
    for run in manifest.runs:
        state = run_state(sweep_dir, run.run_id)
        if state.failures and state.status not in ("completed", "diverged"):
            last = state.last_error.strip().splitlines()[-1] if state.last_error else "?"
            lines.append(f"  {run.run_id}: {state.failures} failed attempt(s), last: {last}")
    return "\n".join(lines)
