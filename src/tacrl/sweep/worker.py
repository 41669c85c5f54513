"""Train one unit of a sweep: its runs as one population, in the sweep directory.

The same function serves every backend (a local worker process, a Ray task): it reads
nothing but the sweep directory and the unit it is given, writes every run's outputs into
``DIR/runs/<run_id>/`` and an attempt record into each run's ledger, and never raises for a
failure of its runs:

- a run whose own steps raise is stopped with status ``failed`` by the population (the others
  go on, :meth:`tacrl.population.Population.run`);
- an error of the unit as a whole (building the population, the batched update) is recorded
  as a failure of every run of the unit that had not ended, scope ``unit``, so that the driver
  retries those runs one by one and a single broken run cannot use up the others' retries.

Runs that had started resume from their checkpoints (``resume``), so a killed worker loses at
most the steps since each run's last checkpoint.

A local worker whose driver died (SIGKILL, a lost terminal) notices within a second that its
parent is gone and stops its runs as on SIGTERM: checkpointed, status ``interrupted``.

Fault injection (for testing a deployment's fault tolerance, and this package's tests): the
environment variable ``TACRL_SWEEP_INJECT_FAILURE`` of the *driver* lists ``run_id@step``
entries (comma separated; ``@step`` defaults to 1); the named runs raise ``RuntimeError`` at
that step of every attempt (:func:`injected_failures`, read once by the driver into the
:class:`WorkerSettings` that every backend hands to :func:`run_unit`).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from tacrl.population import Population
from tacrl.runner import Runner
from tacrl.sweep.plan import (
    FINAL_STATUSES,
    MANIFEST,
    MIN_POPULATION,
    PlannedRun,
    Unit,
    append_ledger,
    beat,
    mark_inflight,
    model_family,
    run_dir,
    run_state,
)

INJECT_ENV = "TACRL_SWEEP_INJECT_FAILURE"
PROGRESS_EVERY_S = 1.0


class _Throttle:
    """Accumulates step counts and passes them on at most every :data:`PROGRESS_EVERY_S`
    seconds (with the unit's heartbeat)."""

    def __init__(self, report: Callable[[int], None] | None, inflight: Path) -> None:
        self.report = report
        self.inflight = inflight
        self.pending = 0
        self.last = time.monotonic()
        self.parent = os.getppid()
        self.orphaned = False

    def __call__(self, steps: int) -> None:
        self.pending += steps
        now = time.monotonic()
        if now - self.last >= PROGRESS_EVERY_S:
            self.flush()
            self.last = now
            if not self.orphaned and os.getppid() != self.parent:  # the driver is gone
                self.orphaned = True
                os.kill(os.getpid(), signal.SIGTERM)  # checkpoint and stop, as on SIGTERM

    def flush(self) -> None:
        beat(self.inflight)
        if self.report is not None and self.pending:
            self.report(self.pending)
        self.pending = 0


@dataclass(frozen=True)
class WorkerSettings:
    """What every worker of one sweep is given besides its unit, the same on every backend:
    built once by the driver and sent with each unit (it pickles, for processes and Ray)."""

    sweep_dir: str
    # torch threads of each worker
    threads: int = 1
    # units of fewer runs train them one after another (None: MIN_POPULATION of the family)
    min_population: int | None = None
    # run id -> step of an injected failure (:func:`injected_failures`)
    inject: dict[str, int] = field(default_factory=dict)


def run_unit(
    settings: WorkerSettings,
    unit: Unit,
    runs: Sequence[PlannedRun],
    on_steps: Callable[[int], None] | None = None,
) -> dict[str, str | None]:
    """Train ``runs`` (the unit's, in its order) in ``settings.sweep_dir`` as one population,
    or one after another as single runs if they are fewer than ``settings.min_population``;
    returns each run's status afterwards (``None``: it never started). ``on_steps(n)``:
    progress, every second or so."""
    sweep_dir = Path(settings.sweep_dir)
    if not (sweep_dir / MANIFEST).is_file():
        raise FileNotFoundError(
            f"sweep: {sweep_dir} is not visible on {socket.gethostname()} (no {MANIFEST}); "
            "workers write their runs there, so it must be on storage every node shares"
        )
    torch.set_num_threads(settings.threads)
    inflight = mark_inflight(sweep_dir, unit)
    started = time.time()
    progress = _Throttle(on_steps, inflight)
    error: str | None = None
    start_steps: dict[str, int] = {}
    try:
        _train(sweep_dir, runs, progress, settings.inject, start_steps, settings.min_population)
    except Exception as exc:  # the unit as a whole: recorded below, retried run by run
        error = "".join(traceback.format_exception(exc))
    finally:
        progress.flush()
    statuses: dict[str, str | None] = {}
    for planned in runs:
        state = run_state(sweep_dir, planned.run_id)
        statuses[planned.run_id] = state.status
        if planned.run_id not in start_steps and error is None:
            continue  # not started by this attempt (done before, or the unit was stopped)
        entry: dict[str, Any] = {
            "unit": unit.unit_id,
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "started": started,
            "ended": time.time(),
            "outcome": state.status,
            "start_step": start_steps.get(planned.run_id),
            "steps_done": state.steps_done,
        }
        if state.status == "failed":
            entry["error"] = _summary_error(sweep_dir, planned.run_id)
            entry["scope"] = "run"
        elif error is not None and state.status not in FINAL_STATUSES:
            entry.update(outcome="failed", error=error, scope="unit")
        append_ledger(sweep_dir, planned.run_id, entry)
    inflight.unlink(missing_ok=True)
    return statuses


def _train(
    sweep_dir: Path,
    runs: Sequence[PlannedRun],
    progress: _Throttle,
    injected: dict[str, int],
    start_steps: dict[str, int],
    min_population: int | None,
) -> None:
    """Train ``runs``; ``start_steps`` gets the step each run resumed from (0: from scratch)."""
    configs = [planned.run_config() for planned in runs]
    dirs = [run_dir(sweep_dir, planned.run_id) for planned in runs]
    resume = [(d / "config.yaml").is_file() for d in dirs]
    if min_population is None:
        min_population = MIN_POPULATION[model_family(configs[0])]
    if len(runs) < min_population:
        for planned, config, out, again in zip(runs, configs, dirs, resume, strict=True):
            if run_state(sweep_dir, planned.run_id).status == "completed":
                continue
            runner = Runner(config, out, overwrite=True, resume=again, progress=False)
            start_steps[planned.run_id] = runner.step
            _inject(runner, injected.get(planned.run_id))
            # A divergence or failure is written to its summary.json: nothing more to do here.
            with contextlib.suppress(Exception):
                result = runner.run(on_steps=progress)
                if result.summary["status"] == "interrupted":
                    return  # SIGTERM/SIGINT: the unit stops, the next runs wait for a re-run
        return
    # Members of different total steps finish at different times: once fewer than the minimum
    # are left, they go on alone, one after another.
    population = Population(
        configs, dirs, overwrite=True, resume=resume, progress=False, solo_below=min_population
    )
    for index, runner in population.runners.items():
        start_steps[runs[index].run_id] = runner.step
        _inject(runner, injected.get(runs[index].run_id))
    population.run(on_steps=progress)


def _summary_error(sweep_dir: Path, rid: str) -> str:
    try:
        summary = json.loads((run_dir(sweep_dir, rid) / "summary.json").read_text())
        error = summary.get("error", {})
        return str(error.get("traceback") or error.get("message") or "failed")
    except (OSError, ValueError):
        return "failed"


def injected_failures() -> dict[str, int]:
    """Run id -> step, from ``TACRL_SWEEP_INJECT_FAILURE`` (see the module docstring)."""
    found: dict[str, int] = {}
    for entry in os.environ.get(INJECT_ENV, "").split(","):
        entry = entry.strip()
        if entry:
            rid, _, step = entry.partition("@")
            found[rid] = int(step) if step else 1
    return found


def _inject(runner: Runner, step: int | None) -> None:
    """Make ``runner`` raise at training step ``step`` (see the module docstring)."""
    if step is None:
        return
    finish_step = runner.finish_step

    def failing(*args: Any) -> None:
        if runner.step + 1 >= step:
            raise RuntimeError(f"injected failure ({INJECT_ENV}) at step {runner.step + 1}")
        finish_step(*args)

    runner.finish_step = failing  # type: ignore[method-assign]
