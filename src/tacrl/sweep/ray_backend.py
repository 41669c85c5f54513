"""The Ray backend: each unit of a sweep is one Ray task.

Every task declares its resources (``cpus_per_unit``, ``gpus_per_unit``), so Ray places units
on whatever nodes have room; the same command runs on a laptop (a local Ray instance) and on a
cluster (``--address``). A unit is a population of runs (:mod:`tacrl.population`), not one
run: Ray's per-task cost (milliseconds) is paid once per population, which is what makes tens
of thousands of tiny runs affordable.

Where results go: workers write every run's files straight into the sweep directory, which must
therefore be on storage every node mounts at the same path (NFS, a cluster file system); a
worker that cannot see the sweep's ``manifest.json`` fails its unit with an error naming the
node. Nothing but progress counts and exit reports travel back to the driver. Every node needs
tacrl installed in the Python environment Ray starts its workers with.

Fault tolerance is the driver's (:mod:`tacrl.sweep.execute`), not Ray's: tasks run with
``max_retries=0``, a task whose worker died is reported as such, and the driver retries its runs
from their checkpoints.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tacrl.errors import ConfigError
from tacrl.sweep.execute import Event, SweepOptions, worker_settings
from tacrl.sweep.plan import PlannedRun, Unit
from tacrl.sweep.worker import WorkerSettings, run_unit


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ConfigError(
            "backend: 'ray' needs Ray, which is not installed; pip install 'tacrl[ray]'"
        ) from None
    return ray


def _unit_task(settings: WorkerSettings, unit: Unit, runs: list[PlannedRun], sink: Any) -> None:
    """A Ray task: train ``unit``, progress to the driver through the ``sink`` actor."""

    def report(steps: int) -> None:
        sink.add.remote(unit.unit_id, steps)

    run_unit(settings, unit, runs, report)


class _ProgressSink:
    """A Ray actor collecting the workers' step counts for the driver's progress bar."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}

    def add(self, unit_id: str, steps: int) -> None:
        self.counts[unit_id] = self.counts.get(unit_id, 0) + steps

    def drain(self) -> dict[str, int]:
        counts, self.counts = self.counts, {}
        return counts


class RayExecutor:
    """Units as Ray tasks; ``capacity`` is what the cluster's CPUs (or GPUs) can hold at once,
    plus a few queued so that no node waits on the driver."""

    def __init__(self, options: SweepOptions, sweep_dir: Path) -> None:
        ray = self.ray = _import_ray()
        self.settings = worker_settings(options, sweep_dir)
        if not ray.is_initialized():
            if options.address:
                ray.init(address=options.address, log_to_driver=False)
            else:
                ray.init(num_cpus=options.ray_num_cpus, log_to_driver=False)
            self._owns_ray = True
        else:
            self._owns_ray = False
        resources = ray.cluster_resources()
        slots = int(resources.get("CPU", 1) // options.cpus_per_unit)
        if options.gpus_per_unit:
            slots = min(slots, int(resources.get("GPU", 0) // options.gpus_per_unit))
            if slots < 1:
                raise ConfigError(
                    f"gpus-per-unit: {options.gpus_per_unit} asked for, but the Ray cluster has "
                    f"{resources.get('GPU', 0)} GPUs"
                )
        self.capacity = max(slots, 1) + 2
        self._task = ray.remote(
            num_cpus=options.cpus_per_unit, num_gpus=options.gpus_per_unit, max_retries=0
        )(_unit_task)
        self._sink = ray.remote(num_cpus=0)(_ProgressSink).remote()
        self._refs: dict[Any, str] = {}

    def submit(self, unit: Unit, runs: Sequence[PlannedRun]) -> None:
        ref = self._task.remote(self.settings, unit, list(runs), self._sink)
        self._refs[ref] = unit.unit_id

    def events(self, timeout: float) -> list[Event]:
        ray = self.ray
        events: list[Event] = []
        if self._refs:
            ready, _ = ray.wait(list(self._refs), num_returns=len(self._refs), timeout=timeout)
        else:
            ready = []
        counts = ray.get(self._sink.drain.remote())
        events += [Event(unit_id, steps=steps) for unit_id, steps in counts.items()]
        for ref in ready:
            unit_id = self._refs.pop(ref)
            error = None
            try:
                ray.get(ref)
            except Exception as exc:  # the worker died, or the unit raised outside its runs
                error = f"worker died: {type(exc).__name__}: {str(exc).splitlines()[0]}"
            events.append(Event(unit_id, done=True, error=error))
        return events

    def interrupt(self) -> None:
        # A KeyboardInterrupt in the worker is what SIGINT gives: its runs checkpoint and stop.
        for ref in self._refs:
            self.ray.cancel(ref, force=False)

    def close(self) -> None:
        if self._owns_ray:
            self.ray.shutdown()
