"""Run a sweep: plan what is left, hand units to a backend, retry failures, show progress.

The driver keeps no state of its own that matters: what is done, failed or left is read from
the sweep directory (:mod:`tacrl.sweep.plan`) at the start, so re-running the same command
continues a sweep that stopped for any reason (finished runs are skipped, partial ones resume
from their checkpoints, failed ones are retried while they have retries left).

Backends (:class:`Executor`): :class:`LocalExecutor` runs each unit in a worker process on this
machine, ``workers`` at a time; :class:`tacrl.sweep.ray_backend.RayExecutor` runs each unit as
a Ray task with declared CPU/GPU resources, on a local Ray instance or a cluster.

Retries: a run that failed (an exception in its steps, an error of its unit, or its worker
died) is retried up to ``retries`` more times, in this invocation and in later ones; runs whose
unit failed as a whole are retried each in a unit of its own, so one broken run cannot take
the others' retries. A failure never stops the sweep.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import time
from collections import Counter, deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any, Protocol

from tqdm.auto import tqdm

from tacrl.config import RunConfig
from tacrl.errors import ConfigError
from tacrl.runner import install_stop_handlers, restore_handlers
from tacrl.sweep.plan import (
    FINAL_STATUSES,
    INFLIGHT_DIR,
    Manifest,
    PlannedRun,
    RunState,
    Unit,
    append_ledger,
    group_units,
    live_inflight_runs,
    read_ledger,
    run_state,
)
from tacrl.sweep.worker import WorkerSettings, injected_failures, run_unit


@dataclass(frozen=True)
class SweepOptions:
    """How to run a sweep (none of it changes what a run computes)."""

    backend: str = "local"
    workers: int | None = None  # local: worker processes (None: one per core)
    population_size: int = 32  # most runs in one unit
    memory_per_unit_gb: float | None = None  # replay memory of one unit (None: RAM / workers)
    by_width: bool = True  # group by hidden width too (less padding, smaller populations)
    by_steps: bool = False  # group by total steps too (no member finishes early; smaller)
    retries: int = 2  # further attempts of a failed run
    threads_per_unit: int = 1  # torch threads of a unit's process
    # fewest runs trained as one population (None: by model, tacrl.sweep.plan.MIN_POPULATION)
    min_population: int | None = None
    address: str | None = None  # ray: cluster address (None: start a local instance)
    cpus_per_unit: float = 1.0  # ray: resources each unit's task declares
    gpus_per_unit: float = 0.0
    ray_num_cpus: int | None = None  # ray, local instance: CPUs it may use (None: all)
    progress: bool = True

    def check(self) -> None:
        if self.backend not in ("local", "ray"):
            raise ConfigError(f"backend: unknown backend {self.backend!r} (allowed: local, ray)")
        for name in ("population_size", "threads_per_unit"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name.replace('_', '-')}: must be >= 1")
        if self.min_population is not None and self.min_population < 1:
            raise ConfigError(f"min-population: must be >= 1, got {self.min_population}")
        if self.workers is not None and self.workers < 1:
            raise ConfigError(f"workers: must be >= 1, got {self.workers}")
        if self.retries < 0:
            raise ConfigError(f"retries: must be >= 0, got {self.retries}")
        if self.memory_per_unit_gb is not None and self.memory_per_unit_gb <= 0:
            raise ConfigError(f"memory-per-unit: must be > 0 GB, got {self.memory_per_unit_gb}")
        if self.cpus_per_unit <= 0 or self.gpus_per_unit < 0:
            raise ConfigError("cpus-per-unit: must be > 0, and gpus-per-unit >= 0")


@dataclass(frozen=True)
class Event:
    """What a backend reports: ``steps`` member-steps done in ``unit_id``, or its end
    (``done``; ``error``: why its worker died, None when it returned)."""

    unit_id: str
    steps: int = 0
    done: bool = False
    error: str | None = None


class Executor(Protocol):
    """Where units run. ``capacity``: how many may run at once."""

    capacity: int

    def submit(self, unit: Unit, runs: Sequence[PlannedRun]) -> None: ...

    def events(self, timeout: float) -> list[Event]: ...

    def interrupt(self) -> None:
        """Ask every running unit to checkpoint and stop."""

    def close(self) -> None: ...


@dataclass
class SweepOutcome:
    """Counts of the sweep's runs after this invocation (see :func:`count_states`)."""

    counts: dict[str, int]
    interrupted: bool
    elapsed_s: float


def run_sweep(
    sweep_dir: Path,
    manifest: Manifest,
    options: SweepOptions,
    executor: Executor | None = None,
) -> SweepOutcome:
    """Run every run of ``manifest`` that is not done and has retries left."""
    options.check()
    started = time.perf_counter()
    planned = {r.run_id: r for r in manifest.runs}
    configs = {rid: r.run_config() for rid, r in planned.items()}
    states = {rid: run_state(sweep_dir, rid) for rid in planned}  # the sweep's files, read once
    todo = [rid for rid in planned if _needs_work(states[rid], options.retries)]
    executor = executor if executor is not None else make_executor(options, sweep_dir)
    # Ray: nodes are taken to be like this one (``--memory-per-unit`` says otherwise).
    sharing = executor.capacity if options.backend == "local" else (os.cpu_count() or 1)
    memory = memory_budget(options, sharing)

    def units_of(run_ids: list[str], alone: bool) -> list[Unit]:
        runs = [planned[rid] for rid in run_ids]
        size = 1 if alone else options.population_size
        return group_units(
            runs,
            [configs[r] for r in run_ids],
            size,
            memory,
            options.by_width,
            options.by_steps,
        )

    pending: deque[Unit] = deque(units_of(todo, alone=False))
    # Every run's category, read once here and then kept up to date unit by unit (reading all
    # runs' files after every unit would cost O(runs x units) in a large sweep).
    categories = {rid: state_category(states[rid], False, options.retries) for rid in planned}
    if not pending:
        executor.close()
        return SweepOutcome(count_states(sweep_dir, manifest, options.retries), False, 0.0)
    remaining = sum(configs[rid].total_steps - states[rid].steps_done for rid in todo)
    bar = tqdm(
        total=max(remaining, 0),
        disable=not options.progress,
        unit="step",
        dynamic_ncols=True,
        desc=f"sweep {manifest.name}",
    )
    bar.set_postfix_str(f"{len(todo)} runs in {len(pending)} units")
    stop: list[int] = []
    previous = install_stop_handlers(stop.append)
    running: dict[str, Unit] = {}
    interrupted = False
    try:
        while pending or running:
            if stop and not interrupted:
                interrupted = True
                pending.clear()
                executor.interrupt()
            while pending and len(running) < executor.capacity and not interrupted:
                unit = pending.popleft()
                executor.submit(unit, [planned[rid] for rid in unit.run_ids])
                running[unit.unit_id] = unit
            for event in executor.events(timeout=0.5):
                bar.update(event.steps)
                if not event.done or event.unit_id not in running:
                    continue
                unit = running.pop(event.unit_id)
                if event.error is not None:
                    _record_death(sweep_dir, unit, event.error)
                if interrupted:
                    continue
                retry_alone, retry_together = _retries(sweep_dir, unit, options.retries)
                bar.total += _steps_to_redo(sweep_dir, unit, retry_alone + retry_together, configs)
                pending.extend(units_of(retry_alone, alone=True))
                pending.extend(units_of(retry_together, alone=False))
                for rid in unit.run_ids:  # only this unit's runs changed
                    categories[rid] = state_category(
                        run_state(sweep_dir, rid), False, options.retries
                    )
                counts = tally(categories.values())
                bar.set_postfix_str(
                    ", ".join(f"{k} {v}" for k, v in counts.items() if k != "running")
                )
    finally:
        bar.close()
        restore_handlers(previous)
        executor.close()
    return SweepOutcome(
        count_states(sweep_dir, manifest, options.retries),
        interrupted,
        time.perf_counter() - started,
    )


def _needs_work(state: RunState, retries: int) -> bool:
    if state.status in FINAL_STATUSES:
        return False
    return state.failures <= retries


def _retries(sweep_dir: Path, unit: Unit, retries: int) -> tuple[list[str], list[str]]:
    """The unit's runs to try again: those that failed with retries left, split into the ones
    whose unit failed as a whole (retried one by one) and the rest."""
    alone, together = [], []
    for rid in unit.run_ids:
        state = run_state(sweep_dir, rid)
        if state.status in FINAL_STATUSES or state.failures > retries:
            continue
        ledger = read_ledger(sweep_dir, rid)
        last = ledger[-1] if ledger else {}
        if last.get("outcome") != "failed":
            continue  # interrupted or never ended: left for a later invocation
        (alone if last.get("scope") in ("unit", "worker") else together).append(rid)
    return alone, together


def _steps_to_redo(
    sweep_dir: Path, unit: Unit, retried: list[str], configs: dict[str, RunConfig]
) -> int:
    """How the remaining steps change once ``unit`` ended: a retried run repeats the steps since
    its last checkpoint, a run that is given up on will not do the rest of its steps."""
    change = 0
    for rid in unit.run_ids:
        state = run_state(sweep_dir, rid)
        config = configs[rid]
        if rid in retried:
            every = config.checkpoint_every
            resume_step = (state.steps_done // every) * every if every else 0
            change += state.steps_done - resume_step
        elif state.status not in FINAL_STATUSES:
            change -= config.total_steps - state.steps_done
    return change


def _record_death(sweep_dir: Path, unit: Unit, error: str) -> None:
    """The worker of ``unit`` died (killed, out of memory): a failure of its unfinished runs."""
    for rid in unit.run_ids:
        if run_state(sweep_dir, rid).status not in FINAL_STATUSES:
            append_ledger(
                sweep_dir,
                rid,
                {
                    "unit": unit.unit_id,
                    "ended": time.time(),
                    "outcome": "failed",
                    "error": error,
                    "scope": "worker",
                },
            )
    (sweep_dir / INFLIGHT_DIR / f"{unit.unit_id}.json").unlink(missing_ok=True)


def count_states(sweep_dir: Path, manifest: Manifest, retries: int | None = None) -> dict[str, int]:
    """``done`` (completed or diverged), ``running``, ``failed`` (the latest attempt failed;
    with ``retries`` given, only runs with no retry left), ``left`` (everything else), and
    ``diverged`` (a part of done)."""
    live = live_inflight_runs(sweep_dir)
    states = [
        state_category(run_state(sweep_dir, r.run_id), r.run_id in live, retries)
        for r in manifest.runs
    ]
    return tally(states)


def state_category(state: RunState, live: bool, retries: int | None) -> str:
    """Where a run stands for :func:`count_states`: ``completed``, ``diverged``, ``running``,
    ``failed`` or ``left``."""
    if state.status in FINAL_STATUSES:
        return str(state.status)
    if live:
        return "running"
    if state.last_failed and (retries is None or state.failures > retries):
        return "failed"
    return "left"


def tally(categories: Iterable[str]) -> dict[str, int]:
    """The counts of :func:`count_states` from runs' :func:`state_category`."""
    found = Counter(categories)
    return {
        "done": found["completed"] + found["diverged"],
        "running": found["running"],
        "failed": found["failed"],
        "left": found["left"],
        "diverged": found["diverged"],
    }


def memory_budget(options: SweepOptions, capacity: int) -> float:
    """Bytes of replay one unit may hold: ``memory_per_unit_gb``, else 80 % of this machine's
    RAM shared by ``capacity`` units at once."""
    if options.memory_per_unit_gb is not None:
        return options.memory_per_unit_gb * 2**30
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return float("inf")
    return 0.8 * total / max(capacity, 1)


def make_executor(options: SweepOptions, sweep_dir: Path) -> Executor:
    """The backend ``options`` names, for the sweep in ``sweep_dir``."""
    if options.backend == "ray":
        from tacrl.sweep.ray_backend import RayExecutor

        return RayExecutor(options, sweep_dir)
    workers = options.workers or os.cpu_count() or 1
    return LocalExecutor(worker_settings(options, sweep_dir), workers)


def worker_settings(options: SweepOptions, sweep_dir: Path) -> WorkerSettings:
    """What every worker of this sweep is given, on any backend: the injected failures are
    read from the driver's environment here, once."""
    return WorkerSettings(
        sweep_dir=str(Path(sweep_dir).resolve()),
        threads=options.threads_per_unit,
        min_population=options.min_population,
        inject=injected_failures(),
    )


# --- the local backend ---------------------------------------------------------------------


def _child(
    settings: WorkerSettings, unit: Unit, runs: list[PlannedRun], events: Connection
) -> None:
    """A local worker process: train ``unit``, progress to the driver through ``events``."""

    def report(steps: int) -> None:
        events.send(Event(unit.unit_id, steps=steps))

    run_unit(settings, unit, runs, report)
    events.close()


class LocalExecutor:
    """Each unit in its own worker process (forked from a server that has tacrl imported, so a
    start costs milliseconds), ``workers`` at a time; a worker that dies (SIGKILL, out of
    memory) is reported with its exit signal and the other workers go on. The driver wakes as
    soon as a worker reports or ends (it waits on their pipes and process sentinels)."""

    def __init__(self, settings: WorkerSettings, workers: int) -> None:
        self.settings = settings
        self.capacity = workers
        self._context = multiprocessing.get_context("forkserver")
        self._context.set_forkserver_preload(["tacrl.sweep.worker"])
        self._workers: dict[str, tuple[Any, Connection]] = {}

    def submit(self, unit: Unit, runs: Sequence[PlannedRun]) -> None:
        reader, writer = self._context.Pipe(duplex=False)
        process = self._context.Process(
            target=_child,
            args=(self.settings, unit, list(runs), writer),
            name=f"tacrl-sweep-{unit.unit_id}",
        )
        process.start()
        writer.close()  # the child holds the only writing end: EOF when it ends
        self._workers[unit.unit_id] = (process, reader)

    def events(self, timeout: float) -> list[Event]:
        if not self._workers:
            time.sleep(timeout)
            return []
        handles = [process.sentinel for process, _ in self._workers.values()]
        handles += [reader for _, reader in self._workers.values() if not reader.closed]
        wait(handles, timeout)
        events: list[Event] = []
        for unit_id, (process, reader) in list(self._workers.items()):
            events.extend(_drain(reader))
            if process.is_alive():
                continue
            process.join()
            events.extend(_drain(reader))  # its last progress reports, before its end
            del self._workers[unit_id]
            code = process.exitcode
            error = None if code == 0 else _exit_reason(code)
            events.append(Event(unit_id, done=True, error=error))
        return events

    def interrupt(self) -> None:
        for process, _ in self._workers.values():
            if process.is_alive() and process.pid is not None:
                os.kill(process.pid, signal.SIGTERM)

    def close(self) -> None:
        for process, reader in self._workers.values():
            process.join(timeout=60)
            if process.is_alive():
                process.kill()
            if not reader.closed:
                reader.close()


def _drain(reader: Connection) -> list[Event]:
    """Every event waiting in ``reader``; closes it at EOF (its worker is ending), so that the
    driver does not wake for it again."""
    events = []
    if reader.closed:
        return events
    try:
        while reader.poll():
            events.append(reader.recv())
    except (EOFError, OSError):
        reader.close()
    return events


def _exit_reason(code: int | None) -> str:
    if code is not None and code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"worker died: killed by {name}"
    return f"worker died: exit code {code}"


def plan_units(sweep_dir: Path, manifest: Manifest, options: SweepOptions) -> list[Unit]:
    """The units a run of the sweep would start with now (what ``--dry-run`` shows)."""
    workers = options.workers or os.cpu_count() or 1
    todo = [
        r for r in manifest.runs if _needs_work(run_state(sweep_dir, r.run_id), options.retries)
    ]
    return group_units(
        todo,
        [r.run_config() for r in todo],
        options.population_size,
        memory_budget(options, workers),
        options.by_width,
        options.by_steps,
    )


def start_sweep(
    spec_source: str | Path,
    samples: int,
    out: str | Path,
    seed: int = 0,
    max_steps: int | None = None,
    options: SweepOptions | None = None,
    dry_run: bool = False,
) -> tuple[Manifest, SweepOutcome | None]:
    """``tacrl sweep``: sample ``samples`` configurations of the spec (a file or a built-in
    name) from ``seed``, record them in the sweep's manifest (or check them against the one in
    ``out``), run what is left, and write the results tables. Every sampled config is
    validated before anything is written. ``dry_run``: stop after the manifest."""
    from tacrl.sweep.plan import create_or_extend
    from tacrl.sweep.results import write_results
    from tacrl.sweep.spec import load_spec

    options = options or SweepOptions()
    options.check()
    if samples < 1:
        raise ConfigError(f"samples: must be >= 1, got {samples}")
    if max_steps is not None and max_steps < 1:
        raise ConfigError(f"max-steps: must be >= 1, got {max_steps}")
    spec = load_spec(spec_source)
    sampled = spec.sample(samples, seed, max_steps=max_steps)
    sweep_dir = Path(out)
    manifest = create_or_extend(
        sweep_dir,
        spec.to_dict(),
        [(s.index, s.config, s.meta) for s in sampled],
        seed,
        max_steps,
    )
    if dry_run:
        return manifest, None
    try:
        outcome = run_sweep(sweep_dir, manifest, options)
    finally:
        write_results(sweep_dir, manifest)
    return manifest, outcome
