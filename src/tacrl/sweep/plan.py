"""A sweep on disk: its manifest, the state of each of its runs, and their grouping into
populations.

Layout of a sweep directory ``DIR``::

    manifest.json          the spec, seed, sample count, step cap and every sampled run, written
                           (atomically) before anything runs
    runs/<run_id>/         each run's directory, exactly as ``tacrl run`` writes it
    ledger/<run_id>.json   the run's attempts: when, where, and how each ended
    inflight/<unit>.json   the units being trained right now: host, pid, heartbeat
    results.csv|.parquet   one row per run (:mod:`tacrl.sweep.results`)
    evals.csv|.parquet     one row per evaluation of every run

A run's state is read from its own files (``summary.json``, the ledger), never from a
driver's memory, so any process (a re-run of the sweep, ``tacrl sweep status``, a Ray worker
on another node) sees the same truth, and a killed driver loses nothing.

Runs are grouped into *units* (populations, :mod:`tacrl.population`) of shape-compatible runs
(:func:`population_key`); a unit is what one worker trains in lockstep.
"""

from __future__ import annotations

import json
import os
import socket
import time
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from tacrl import __version__
from tacrl.config import RunConfig
from tacrl.errors import ConfigError, RunDirectoryError
from tacrl.io import write_json
from tacrl.population import SHARED_FIELDS, compiles_fused_gru, get_field, shared_field_applies
from tacrl.registry import resolve

MANIFEST = "manifest.json"
RUNS_DIR = "runs"
LEDGER_DIR = "ledger"
INFLIGHT_DIR = "inflight"
# A unit whose heartbeat is older than this is taken for dead (its process was killed).
HEARTBEAT_TIMEOUT_S = 120.0
FINAL_STATUSES = ("completed", "diverged")


@dataclass(frozen=True)
class PlannedRun:
    """One sampled run of a sweep: ``config`` (the sampled values, a nested mapping for
    :meth:`RunConfig.from_dict`) and ``meta`` (the spec's sweep variables)."""

    run_id: str
    index: int
    config: dict[str, Any]
    meta: dict[str, Any] = field(default_factory=dict)

    def run_config(self) -> RunConfig:
        return resolve(RunConfig.from_dict(self.config))


@dataclass
class Manifest:
    """What a sweep is: enough to re-derive every run and to refuse mixing two sweeps."""

    spec: dict[str, Any]
    seed: int
    samples: int
    max_steps: int | None
    runs: list[PlannedRun]
    tacrl_version: str = __version__
    created: float = field(default_factory=time.time)

    @property
    def name(self) -> str:
        return str(self.spec.get("name", "sweep"))

    def write(self, sweep_dir: Path) -> None:
        data = asdict(self)
        write_json(sweep_dir / MANIFEST, data)

    @classmethod
    def read(cls, sweep_dir: Path) -> Manifest:
        path = sweep_dir / MANIFEST
        try:
            data = json.loads(path.read_text())
            runs = [PlannedRun(**r) for r in data.pop("runs")]
            return cls(runs=runs, **data)
        except FileNotFoundError:
            raise RunDirectoryError(
                f"sweep: {sweep_dir} holds no sweep ({MANIFEST} is missing)"
            ) from None
        except (OSError, ValueError, TypeError, KeyError) as exc:
            raise RunDirectoryError(f"sweep: cannot read {path} ({exc})") from None


def run_id(index: int) -> str:
    return f"r{index:06d}"


def run_dir(sweep_dir: Path, rid: str) -> Path:
    return sweep_dir / RUNS_DIR / rid


def create_or_extend(
    sweep_dir: Path,
    spec: dict[str, Any],
    samples: list[tuple[int, dict[str, Any], dict[str, Any]]],
    seed: int,
    max_steps: int | None,
) -> Manifest:
    """The manifest of the sweep in ``sweep_dir``: written now for a new sweep; for an existing
    one, checked to be the same sweep (spec, seed, step cap) and extended when more samples are
    asked for (sampling is prefix-stable, so the first runs are the ones already there).

    ``samples``: ``(index, config, meta)`` of every sampled run, in order.
    """
    planned = [PlannedRun(run_id(i), i, config, meta) for i, config, meta in samples]
    if (sweep_dir / MANIFEST).is_file():
        manifest = Manifest.read(sweep_dir)
        for name, ours, theirs in (
            ("spec", spec, manifest.spec),
            ("seed", seed, manifest.seed),
            ("max-steps", max_steps, manifest.max_steps),
        ):
            if ours != theirs:
                shown = theirs if name != "spec" else f"spec {manifest.name!r} as recorded"
                raise ConfigError(
                    f"{name}: {sweep_dir} holds a sweep with {name} {shown} ({MANIFEST}); "
                    "re-run with the same spec, seed and max-steps to continue it, or choose "
                    "another --out"
                )
        if len(planned) < manifest.samples:
            raise ConfigError(
                f"samples: {sweep_dir} holds a sweep of {manifest.samples} samples; ask for "
                f"{manifest.samples} (to continue) or more (to extend it), not {len(planned)}"
            )
        for old, new in zip(manifest.runs, planned, strict=False):
            if old.config != new.config or old.meta != new.meta:
                raise ConfigError(
                    f"spec: sample {old.index} of {sweep_dir} differs from the one sampled now "
                    f"(was the spec's file changed?); choose another --out"
                )
        if len(planned) > manifest.samples:
            manifest.runs = planned
            manifest.samples = len(planned)
            manifest.write(sweep_dir)
        return manifest
    if sweep_dir.exists() and (not sweep_dir.is_dir() or any(sweep_dir.iterdir())):
        raise RunDirectoryError(
            f"out: {sweep_dir} exists and holds no sweep ({MANIFEST}); choose a new or empty "
            "directory"
        )
    sweep_dir.mkdir(parents=True, exist_ok=True)
    for sub in (RUNS_DIR, LEDGER_DIR, INFLIGHT_DIR):
        (sweep_dir / sub).mkdir(exist_ok=True)
    manifest = Manifest(spec, seed, len(planned), max_steps, planned)
    manifest.write(sweep_dir)
    return manifest


# --- the state of a run --------------------------------------------------------------------


@dataclass(frozen=True)
class RunState:
    """Where one run stands: ``status`` from its ``summary.json`` (``None``: never started),
    ``failures`` (attempts that ended in an error or a dead worker) and the last error."""

    status: str | None
    failures: int
    last_error: str | None
    steps_done: int
    last_failed: bool = False  # whether the latest attempt ended in a failure


def read_ledger(sweep_dir: Path, rid: str) -> list[dict[str, Any]]:
    try:
        return list(json.loads((sweep_dir / LEDGER_DIR / f"{rid}.json").read_text()))
    except (OSError, ValueError):
        return []


def append_ledger(sweep_dir: Path, rid: str, entry: dict[str, Any]) -> None:
    """Add one attempt record to a run's ledger (one writer per run at a time: its unit)."""
    entries = read_ledger(sweep_dir, rid)
    entries.append(entry)
    write_json(sweep_dir / LEDGER_DIR / f"{rid}.json", entries)


def run_state(sweep_dir: Path, rid: str) -> RunState:
    try:
        summary = json.loads((run_dir(sweep_dir, rid) / "summary.json").read_text())
    except (OSError, ValueError):
        summary = {}
    ledger = read_ledger(sweep_dir, rid)
    failures = [e for e in ledger if e.get("outcome") == "failed"]
    last = failures[-1].get("error") if failures else None
    last_failed = bool(ledger) and ledger[-1].get("outcome") == "failed"
    steps = int(summary.get("steps_done", 0))
    return RunState(summary.get("status"), len(failures), last, steps, last_failed)


# --- units: shape-compatible runs trained as one population ---------------------------------


# By model family: a unit of fewer runs than this trains them one after another as single runs, and
# a population's members go on alone once fewer than this are left (the worker's
# ``Population(solo_below=...)``), since a small population is slower than its runs alone. Where the
# population starts to pay depends on the model and on the CPU (benchmarks/README.md,
# "Populations"). With the member-batched layers below the vmap level (thirteenth session, AVX2
# EPYC), against the single run timed just before each, populations of 3 / 4 / 6 gave 0.91 / 1.34 /
# 1.48x (MLP), 0.97 / 1.16 / 1.27x (GRU) and 1.09 / 1.29 / 1.66x (transformer; 0.88x at 2). ``tacrl
# sweep --min-population`` overrides it.
MIN_POPULATION = {"mlp": 4, "rnn": 4, "tx": 3}


def model_family(config: RunConfig) -> str:
    """``"rnn"`` (GRU), ``"tx"`` (transformer) or ``"mlp"`` (no history encoder): the key of
    :data:`MIN_POPULATION`."""
    encoder = config.model.encoder
    return encoder if encoder in ("rnn", "tx") else "mlp"


# TaskID and MH members of fewer tasks than their population's are padded to its number of
# tasks (heads), which costs: a population of 16 ER-MH members ran 1.12x slower with 8 heads
# than with 2, 1.78x with 32, 1.73x with 64 and 2.55x with 256 (benchmarks/README.md,
# eighteenth session). Such runs share a population only within one of these ranges of task
# counts (upper bounds). For the paper's study the choice hardly matters (682 core-days
# projected with these, 685 without padding, 687 with one range for every count).
TASK_BINS = (8, 32, 256)


def pads_task_counts(config: RunConfig) -> bool:
    """Whether members of ``config``'s model may have fewer tasks than their population (a
    TaskID encoder, MH heads: :class:`~tacrl.agents.sac.Padding`)."""
    return config.model.encoder == "taskid" or config.model.head == "multi"


def task_bin(num_tasks: int) -> int:
    """The upper bound of the :data:`TASK_BINS` range of ``num_tasks`` (itself beyond them)."""
    return next((bound for bound in TASK_BINS if num_tasks <= bound), num_tasks)


def population_key(
    config: RunConfig, by_width: bool = True, by_steps: bool = False
) -> tuple[Any, ...]:
    """Runs with equal keys can share a population (:func:`tacrl.population.check_compatible`
    accepts them): the shared fields, the number of hidden layers, TAMH's number of tasks
    and, for TaskID and MH models, its range in :data:`TASK_BINS`. With ``by_width`` the
    hidden widths too: padding narrower members to the widest costs compute, and the paper's
    study projects cheaper grouped by width (``benchmarks/README.md``). With ``by_steps`` the
    total steps too, so that no member finishes before the others; without, a finished member
    leaves the batch and the others go on, and the populations are larger (the paper's study:
    71% of its runs in populations of 32, against 17% by total steps) and cheaper
    (``benchmarks/README.md``, fifteenth session)."""
    key: list[Any] = [
        (path, repr(get_field(config, path)))
        for path, condition in SHARED_FIELDS.items()
        if shared_field_applies(condition, config)
    ]
    key.append(("layers", len(config.model.hidden_sizes)))
    if config.model.head == "tamh":  # its heads, one per task by default, are never padded
        key.append(("num_tasks", config.benchmark.num_tasks))
    elif pads_task_counts(config):
        key.append(("tasks_up_to", task_bin(config.benchmark.num_tasks)))
    if by_steps:
        key.append(("total_steps", config.total_steps))
    if by_width:
        key.append(("hidden_sizes", tuple(config.model.hidden_sizes)))
    return tuple(key)


def replay_bytes(config: RunConfig) -> int:
    """An upper estimate of a run's replay memory: its stores' capacity (experience replay keeps
    a current and an old store) at ``4 * (O + A) + 25`` bytes a row (:mod:`tacrl.buffers`)."""
    dims = config.benchmark.dims if config.benchmark.name == "quadratic" else 64
    stores = 2 if config.strategy.name in ("er", "er-ta") else 1
    return stores * config.strategy.buffer_size * (4 * 2 * dims + 25)


@dataclass(frozen=True)
class Unit:
    """Runs trained together as one population by one worker."""

    unit_id: str
    run_ids: tuple[str, ...]
    total_steps: int  # member-steps of the whole unit, for progress and scheduling


def group_units(
    runs: Sequence[PlannedRun],
    configs: Sequence[RunConfig],
    max_size: int,
    memory_bytes: float = float("inf"),
    by_width: bool = True,
    by_steps: bool = False,
) -> list[Unit]:
    """Shape-compatible runs (:func:`population_key`) cut into units of at most ``max_size``
    members and ``memory_bytes`` of replay (:func:`replay_bytes`; a single run over the
    budget is a unit of its own), members sorted by total steps (longest first: members of a
    unit finish close together), then by width and batch, so that padding stays small; the
    largest units first, so the longest work starts first. Once a unit's shorter runs have
    finished, its longest go on alone if fewer than the family's minimum population are left
    (``Population(solo_below=...)``, which the worker passes).

    TaskID and MH runs are cut by their exact number of tasks first; only the runs left over
    (fewer than ``max_size`` of a number of tasks) share units across the numbers of tasks of
    a :data:`TASK_BINS` range, padded to the largest: padding then fills units that would
    otherwise be small, and costs nothing where a number of tasks fills whole units."""
    if max_size < 1:
        raise ConfigError(f"population-size: must be >= 1, got {max_size}")
    groups: dict[tuple, list[tuple[PlannedRun, RunConfig]]] = defaultdict(list)
    for run, config in zip(runs, configs, strict=True):
        groups[population_key(config, by_width, by_steps)].append((run, config))
    units: list[list[tuple[PlannedRun, RunConfig]]] = []
    for members in groups.values():
        # A population cannot compile the fused GRU kernel's loss: such runs are units of one.
        size = 1 if compiles_fused_gru(members[0][1]) else max_size
        if not pads_task_counts(members[0][1]):
            units += _cut(members, size, memory_bytes)
            continue
        by_tasks: dict[int, list[tuple[PlannedRun, RunConfig]]] = defaultdict(list)
        for member in members:
            by_tasks[member[1].benchmark.num_tasks].append(member)
        left_over: list[tuple[PlannedRun, RunConfig]] = []
        for same_tasks in by_tasks.values():
            cut = _cut(same_tasks, size, memory_bytes)
            if len(cut[-1]) < size:
                left_over += cut.pop()
            units += cut
        if left_over:
            units += _cut(left_over, size, memory_bytes)
    made = [_unit(members) for members in units]
    made.sort(key=lambda u: (-u.total_steps, u.unit_id))
    return made


def _cut(
    members: list[tuple[PlannedRun, RunConfig]], size: int, memory_bytes: float
) -> list[list[tuple[PlannedRun, RunConfig]]]:
    """``members`` sorted longest first (then by width and batch) and cut into units of at
    most ``size`` runs and ``memory_bytes`` of replay."""
    members = sorted(
        members,
        key=lambda m: (-m[1].total_steps, m[1].model.hidden_sizes, m[1].sac.batch_size, m[0].index),
    )
    units: list[list[tuple[PlannedRun, RunConfig]]] = []
    current: list[tuple[PlannedRun, RunConfig]] = []
    used = 0
    for member in members:
        cost = replay_bytes(member[1])
        if current and (len(current) >= size or used + cost > memory_bytes):
            units.append(current)
            current, used = [], 0
        current.append(member)
        used += cost
    if current:
        units.append(current)
    return units


def _unit(members: list[tuple[PlannedRun, RunConfig]]) -> Unit:
    ids = tuple(run.run_id for run, _ in members)
    steps = sum(config.total_steps for _, config in members)
    return Unit(f"u{ids[0][1:]}-{len(ids)}", ids, steps)


# --- units in flight -------------------------------------------------------------------------


def mark_inflight(sweep_dir: Path, unit: Unit) -> Path:
    path = sweep_dir / INFLIGHT_DIR / f"{unit.unit_id}.json"
    write_json(
        path,
        {
            "unit": unit.unit_id,
            "runs": list(unit.run_ids),
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "started": time.time(),
            "heartbeat": time.time(),
        },
    )
    return path


def beat(path: Path) -> None:
    """Refresh a unit's heartbeat (its worker is alive)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return
    data["heartbeat"] = time.time()
    write_json(path, data)


def live_inflight_runs(sweep_dir: Path) -> set[str]:
    """Runs of units whose worker is alive: a fresh heartbeat, and on this host a live pid."""
    alive: set[str] = set()
    host = socket.gethostname()
    for path in (sweep_dir / INFLIGHT_DIR).glob("*.json"):
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if time.time() - float(data.get("heartbeat", 0)) > HEARTBEAT_TIMEOUT_S:
            continue
        if data.get("host") == host and not _pid_alive(int(data.get("pid", -1))):
            continue
        alive.update(data.get("runs", []))
    return alive


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
