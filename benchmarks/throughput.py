"""Training throughput of tacrl SAC (MLP) and 3RL against stable-baselines3 SAC.

Every configuration trains on ``Pendulum-v1`` for the same number of environment steps, with one
gradient update per step after the same warm-up ``W``, the same batch size, the same hidden sizes
and the same torch thread count, on the CPU:

- stable-baselines3: ``SAC("MlpPolicy", net_arch=[h, h], batch_size, learning_starts=W,
  train_freq=1, gradient_steps=1, ent_coef="auto", buffer_size=100_000)``, ``model.learn(N)``;
- tacrl: ``RunConfig(method="finetuning")`` (plain SAC with an MLP) and ``method="3rl"`` (SAC with
  a GRU history encoder over the last 8 steps; on one task its experience replay is plain
  replay), ``warmup_steps = burnin_steps = W``, gradient clipping off and automatic entropy
  tuning on as in stable-baselines3, one final evaluation episode, ``Runner(...).run()``.

What is measured: **env steps/s with updates, in steady state**. The training env of both is
wrapped in the same tiny wrapper that timestamps every ``env.step``; the rate is taken over the
steps after the warm-up (so the ``W`` random, update-free steps and all construction are left
out) and then, conservatively, everything the run does after its last step is charged to it:
for tacrl that is its final evaluation (one deterministic 200-step episode) and the building of
its result tables, for stable-baselines3 next to nothing. The reported figure is thus
``(N - W) / ((N - W) / steady_rate + tail_seconds)``.

Fairness and noise: every run is a fresh Python process that first does a short untimed run of
the same configuration (imports, first kernel calls, allocator growth), so no configuration
inherits another's state, and all runs of one invocation import the same snapshot of the tacrl
source (others may edit it meanwhile). Repeats are interleaved (the order of the configurations
rotates at every repeat); the median over repeats is reported, and the ratio is tacrl /
stable-baselines3 at the same hidden size, measured in the same invocation.

Shared machines: while a run goes, the CPU time used by *other* processes is sampled every half
second (Linux ``/proc``). Half-second intervals in which they used more than ``--max-other-cpu``
cores are left out of the steady-state rate (with torch's spinning worker threads, one competing
process can slow a 2-thread run by an order of magnitude); a run with less than
``--min-clean`` of its update phase left is repeated, and one that is heavily disturbed for
10 s is stopped and repeated. Before every run the benchmark waits up to ``--quiet-timeout``
seconds for the machine to fall quiet.

Usage::

    .venv/bin/python benchmarks/throughput.py                      # the recorded figures
    .venv/bin/python benchmarks/throughput.py --quick              # a smoke test
    .venv/bin/python benchmarks/throughput.py --3rl-sizes 64,400 --out throughput.csv
    .venv/bin/python benchmarks/throughput.py --profile --sizes 64  # cProfile of tacrl SAC
"""

from __future__ import annotations

import argparse
import bisect
import cProfile
import dataclasses
import hashlib
import io
import json
import os
import platform
import pstats
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch

ENV_ID = "Pendulum-v1"
BUFFER_SIZE = 100_000  # tacrl's default buffer; stable-baselines3 gets the same capacity

SB3 = "sb3-sac"
TACRL_SAC = "tacrl-sac"
TACRL_3RL = "tacrl-3rl"
TACRL_3RL_PYTHON_GRU = "tacrl-3rl-python-gru"  # 3RL with the written-out recurrence
TACRL_SAC_COMPILED = "tacrl-sac-compiled"  # plain SAC with sac.compile (the compiled loss)
TACRL_3RL_COMPILED = "tacrl-3rl-compiled"  # 3RL with sac.compile
# tacrl method of each implementation
METHODS = {
    TACRL_SAC: "finetuning",
    TACRL_SAC_COMPILED: "finetuning",
    TACRL_3RL: "3rl",
    TACRL_3RL_PYTHON_GRU: "3rl",
    TACRL_3RL_COMPILED: "3rl",
}
COMPILED = {TACRL_SAC_COMPILED, TACRL_3RL_COMPILED}  # implementations run with sac.compile
# model.gru_kernel of each implementation (fused: the C++ kernel; the A/B of its speed-up)
GRU_KERNELS = {TACRL_3RL_PYTHON_GRU: "python", TACRL_3RL: "fused"}

SAMPLE_EVERY_S = 0.5  # CPU accounting interval
ABORT_OTHER_CORES = 0.5  # stop a run when other processes use this many cores ...
ABORT_WINDOW_S = 10.0  # ... on average over this many seconds


@dataclass(frozen=True)
class Case:
    """One configuration: which implementation, at which hidden width (two layers)."""

    impl: str
    hidden: int

    @property
    def label(self) -> str:
        return f"{self.impl} [{self.hidden},{self.hidden}]"


@dataclass(frozen=True)
class Settings:
    """What every configuration shares."""

    steps: int
    warmup: int
    batch_size: int
    threads: int
    seed: int
    history_length: int

    def short(self) -> Settings:
        """The untimed warm-up run: a hundred updates."""
        warmup = min(self.warmup, 50)
        return dataclasses.replace(self, steps=min(self.steps, warmup + 100), warmup=warmup)


# --- one run of one configuration (in the child process) -------------------------------------


class StepClock(gym.Wrapper):
    """Records ``time.perf_counter()`` after every ``step`` (same wrapper for both libraries)."""

    def __init__(self, env: gym.Env, times: list[float]) -> None:
        super().__init__(env)
        self.times = times

    def step(self, action: Any) -> Any:
        out = self.env.step(action)
        self.times.append(time.perf_counter())
        return out


@dataclass
class RunTiming:
    """Clock readings of one run: around ``learn``/``run`` and after every training step."""

    start: float
    end: float
    step_times: list[float]


def sb3_sac(env: gym.Env, hidden: int, s: Settings) -> Any:
    """The stable-baselines3 SAC of the comparison (see the module docstring) on ``env``."""
    from stable_baselines3 import SAC

    return SAC(
        "MlpPolicy",
        env,
        policy_kwargs={"net_arch": [hidden, hidden]},
        buffer_size=BUFFER_SIZE,
        batch_size=s.batch_size,
        learning_starts=s.warmup,
        train_freq=1,
        gradient_steps=1,
        ent_coef="auto",
        device="cpu",
        seed=s.seed,
        verbose=0,
    )


def time_sb3(hidden: int, s: Settings) -> RunTiming:
    """Time ``SAC.learn(steps)`` of stable-baselines3 (construction excluded)."""
    torch.set_num_threads(s.threads)
    times: list[float] = []
    model = sb3_sac(StepClock(gym.make(ENV_ID), times), hidden, s)
    start = time.perf_counter()
    model.learn(total_timesteps=s.steps, progress_bar=False)
    return RunTiming(start, time.perf_counter(), times)


def tacrl_config(
    method: str, hidden: int, s: Settings, gru_kernel: str = "auto", compile: bool = False
) -> Any:
    """The tacrl run config matching the stable-baselines3 one."""
    from tacrl.config import RunConfig

    cfg = RunConfig(method=method, total_steps=s.steps, seed=s.seed, torch_threads=s.threads)
    cfg.model.gru_kernel = gru_kernel
    cfg.sac.compile = compile
    cfg.device = "cpu"
    cfg.benchmark.name = "gym"
    cfg.benchmark.env_ids = [ENV_ID]
    cfg.model.hidden_sizes = [hidden, hidden]
    cfg.model.history_length = s.history_length
    cfg.strategy.buffer_size = BUFFER_SIZE
    cfg.sac.batch_size = s.batch_size
    cfg.sac.warmup_steps = s.warmup  # uniformly random actions before this step
    cfg.sac.burnin_steps = s.warmup  # no updates before this step (SB3: learning_starts)
    cfg.sac.max_grad_norm = 0.0  # no clipping, as in stable-baselines3
    cfg.sac.auto_entropy = True  # stable-baselines3's ent_coef="auto"
    cfg.eval.every = s.steps  # one evaluation, at the end (timed, counted against tacrl)
    cfg.eval.episodes = 1
    # Like for like: stable-baselines3 computes none of the paper's training analyses (the
    # gradient conflict every 500 steps, the parameter-movement bookkeeping every step);
    # benchmarks/diagnostics_overhead.py measures what they cost.
    cfg.diagnostics_every = 0
    return cfg


class _ClockedFactory:
    """``make_env`` that wraps the envs it makes in a :class:`StepClock` once armed."""

    def __init__(self, make_env: Callable[[], gym.Env], times: list[float]) -> None:
        self.make_env, self.times, self.armed = make_env, times, False

    def __call__(self) -> gym.Env:
        env = self.make_env()
        return StepClock(env, self.times) if self.armed else env


def time_tacrl(
    method: str, hidden: int, s: Settings, gru_kernel: str = "auto", compile: bool = False
) -> RunTiming:
    """Time ``Runner.run()`` (construction excluded, final evaluation included).

    The evaluator's envs are made when the runner is built, the training env at the first step
    of ``run``: arming the factory in between clocks the training env only.
    """
    from tacrl.envs.factory import make_benchmark
    from tacrl.registry import resolve
    from tacrl.runner import Runner

    torch.set_num_threads(s.threads)
    cfg = tacrl_config(method, hidden, s, gru_kernel, compile)
    bench = make_benchmark(resolve(cfg).benchmark)
    times: list[float] = []
    factories = [_ClockedFactory(task.make_env, times) for task in bench.tasks]
    tasks = tuple(
        dataclasses.replace(task, make_env=f)
        for task, f in zip(bench.tasks, factories, strict=True)
    )
    runner = Runner(
        cfg, out_dir=None, progress=False, benchmark=dataclasses.replace(bench, tasks=tasks)
    )
    for f in factories:
        f.armed = True
    start = time.perf_counter()
    runner.run()
    return RunTiming(start, time.perf_counter(), times)


def time_case(case: Case, s: Settings) -> RunTiming:
    if case.impl == SB3:
        return time_sb3(case.hidden, s)
    return time_tacrl(
        METHODS[case.impl],
        case.hidden,
        s,
        GRU_KERNELS.get(case.impl, "auto"),
        compile=case.impl in COMPILED,
    )


def child_main(spec: str) -> None:
    """Entry point of one isolated run: warm up untimed, then time; print the result as JSON."""
    data = json.loads(spec)
    case, s = Case(**data["case"]), Settings(**data["settings"])
    time_case(case, s.short())
    timing = time_case(case, s)
    if len(timing.step_times) != s.steps:
        raise RuntimeError(f"clocked {len(timing.step_times)} env steps, expected {s.steps}")
    import tacrl

    print(json.dumps({**dataclasses.asdict(timing), "tacrl_file": tacrl.__file__}), flush=True)


def snapshot_tacrl() -> tuple[Path, str]:
    """Copy the tacrl package to a temporary folder that every run imports it from.

    The source may change while the benchmark runs (others edit the repository); every run of
    one invocation must time the same code. Returns the folder and a description of the code.
    """
    import tacrl

    package = Path(tacrl.__file__).resolve().parent
    root = Path(tempfile.mkdtemp(prefix="tacrl-throughput-"))
    shutil.copytree(package, root / "tacrl", ignore=shutil.ignore_patterns("__pycache__"))
    digest = hashlib.sha256()
    for path in sorted((root / "tacrl").rglob("*.py")):
        digest.update(path.read_bytes())
    described = f"tacrl {tacrl.__version__} (source sha256 {digest.hexdigest()[:12]}"
    try:
        git = ["git", "-C", str(package)]
        commit = subprocess.run(
            [*git, "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            [*git, "status", "--porcelain", "--", "."], capture_output=True, text=True, check=True
        ).stdout.strip()
        described += f", git {commit}{' + uncommitted changes' if dirty else ''}"
    except (OSError, subprocess.CalledProcessError):
        pass
    return root, described + ")"


# --- CPU accounting: how much of the machine other processes take ---------------------------


def _busy_cpu_seconds() -> float | None:
    """CPU seconds all processes have spent on every core since boot (Linux), else None."""
    try:
        with open("/proc/stat") as f:
            fields = [int(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    # user nice system idle iowait irq softirq steal ...: everything but idle and iowait.
    return (sum(fields[:3]) + sum(fields[5:8])) / os.sysconf("SC_CLK_TCK")


def _pid_cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a live (or unreaped) process, all threads; 0 when gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            after_name = f.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return 0.0
    return (int(after_name[11]) + int(after_name[12])) / os.sysconf("SC_CLK_TCK")


@dataclass
class _Sample:
    wall: float
    busy: float
    own: float


class CpuMonitor:
    """Samples of the CPU time of everything and of this process (plus ``child`` while live)."""

    def __init__(self, child: int | None = None) -> None:
        self.child = child
        self.samples: list[_Sample] = []
        self.sample()

    def sample(self) -> None:
        busy = _busy_cpu_seconds()
        if busy is None:
            return
        t = os.times()
        own = t.user + t.system + t.children_user + t.children_system
        if self.child is not None:
            own += _pid_cpu_seconds(self.child)
        self.samples.append(_Sample(time.perf_counter(), busy, own))

    def child_reaped(self) -> None:
        """The child's CPU time now shows in ``os.times().children_*``: stop reading /proc."""
        self.child = None
        self.sample()

    @staticmethod
    def cores(a: _Sample, b: _Sample) -> float:
        """Cores' worth of CPU that *other* processes used between two samples."""
        others = (b.busy - a.busy) - (b.own - a.own)
        return max(others, 0.0) / max(b.wall - a.wall, 1e-9)

    def overall(self) -> float | None:
        if len(self.samples) < 2:
            return None
        return self.cores(self.samples[0], self.samples[-1])

    def recent(self, window_s: float) -> float | None:
        """Average over at least the last ``window_s`` seconds (None before that much)."""
        if not self.samples:
            return None
        last = self.samples[-1]
        for first in reversed(self.samples[:-1]):
            if last.wall - first.wall >= window_s:
                return self.cores(first, last)
        return None

    def intervals(self) -> list[tuple[float, float, float]]:
        """``(start, end, other cores)`` for every sampling interval."""
        return [
            (a.wall, b.wall, self.cores(a, b))
            for a, b in zip(self.samples, self.samples[1:], strict=False)
        ]


def wait_until_quiet(max_other: float, timeout_s: float) -> float | None:
    """Sample one-second windows until others use at most ``max_other`` cores (or timeout)."""
    deadline = time.perf_counter() + timeout_s
    while True:
        monitor = CpuMonitor()
        time.sleep(1.0)
        monitor.sample()
        other = monitor.overall()
        if other is None or other <= max_other or time.perf_counter() > deadline:
            return other


@dataclass
class RunResult:
    """One completed run, analysed."""

    steps_per_s: float  # steady-state rate with the tail charged: the reported figure
    steady_steps_per_s: float  # update phase, quiet intervals only
    tail_s: float  # after the last env step (tacrl: final evaluation, result tables)
    clean_fraction: float  # share of the update phase that was quiet
    wall_s: float  # the whole learn()/run() call
    full_steps_per_s: float  # steps / wall_s, whatever the machine did meanwhile
    other_cores: float | None  # average use by other processes over the whole child process


def analyse(
    timing: RunTiming, intervals: list[tuple[float, float, float]], warmup: int, max_other: float
) -> RunResult:
    """Steady-state rate over the quiet sampling intervals of the update phase."""
    times = timing.step_times
    lo_all = times[warmup - 1] if warmup > 0 else timing.start
    hi_all = times[-1]
    phase = max(hi_all - lo_all, 1e-9)
    steps = len(times) - warmup
    if not intervals:  # no CPU accounting on this system: take the whole update phase
        intervals = [(lo_all, hi_all, 0.0)]
    clean_time = 0.0
    clean_steps = 0
    for a, b, other in intervals:
        lo, hi = max(a, lo_all), min(b, hi_all)
        if hi <= lo or other > max_other:
            continue
        clean_time += hi - lo
        clean_steps += bisect.bisect_right(times, hi) - bisect.bisect_right(times, lo)
    steady = clean_steps / clean_time if clean_time > 0 else float("nan")
    tail = timing.end - hi_all
    wall = timing.end - timing.start
    return RunResult(
        steps_per_s=steps / (steps / steady + tail) if clean_steps else float("nan"),
        steady_steps_per_s=steady,
        tail_s=tail,
        clean_fraction=clean_time / phase,
        wall_s=wall,
        full_steps_per_s=len(times) / wall,
        other_cores=None,
    )


def run_isolated(
    case: Case, s: Settings, max_other: float, code: Path | None = None
) -> tuple[RunResult | None, float | None]:
    """One run in a fresh process: ``(result, or None when stopped; others' average cores)``.

    ``code``: a folder holding the ``tacrl`` package to import (see :func:`snapshot_tacrl`).
    """
    spec = json.dumps({"case": dataclasses.asdict(case), "settings": dataclasses.asdict(s)})
    env = dict(os.environ)
    if code is not None:
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(code), env.get("PYTHONPATH")) if p)
    proc = subprocess.Popen(
        [sys.executable, os.path.abspath(__file__), "--child", spec],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    monitor = CpuMonitor(proc.pid)
    while True:
        try:
            proc.wait(timeout=SAMPLE_EVERY_S)
            break
        except subprocess.TimeoutExpired:
            monitor.sample()
            recent = monitor.recent(ABORT_WINDOW_S)
            if recent is not None and recent > ABORT_OTHER_CORES:
                proc.kill()
                proc.communicate()
                monitor.child_reaped()
                return None, monitor.overall()
    out, _ = proc.communicate()
    monitor.child_reaped()
    if proc.returncode != 0:
        raise RuntimeError(f"{case.label}: the benchmark process failed (exit {proc.returncode})")
    data = json.loads(out.strip().splitlines()[-1])
    if code is not None and not Path(data.pop("tacrl_file")).resolve().is_relative_to(code):
        raise RuntimeError(f"{case.label}: tacrl was not imported from the snapshot")
    data.pop("tacrl_file", None)
    result = analyse(RunTiming(**data), monitor.intervals(), s.warmup, max_other)
    result.other_cores = monitor.overall()
    return result, result.other_cores


# --- the benchmark --------------------------------------------------------------------------


def fused_gru_status(code: Path) -> str:
    """Build the snapshot's fused GRU kernel in a subprocess (its cache is keyed by content,
    so the timed children load it); what it says about itself."""
    probe = (
        "from tacrl.models import fused_gru; ok, why = fused_gru.available(); "
        "print('built' if ok else 'unavailable, 3RL runs fail: ' + why)"
    )
    env = dict(
        os.environ,
        PYTHONPATH=os.pathsep.join(filter(None, [str(code), os.environ.get("PYTHONPATH")])),
    )
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env)
    return (done.stdout.strip() or done.stderr.strip()[-300:]) or "?"


RL3_IMPLS = (TACRL_3RL, TACRL_3RL_PYTHON_GRU, TACRL_3RL_COMPILED)  # run at every 3RL size


def make_cases(sizes: Sequence[int], rl3_sizes: Sequence[int]) -> list[Case]:
    cases: list[Case] = []
    for h in sizes:
        cases += [Case(SB3, h), Case(TACRL_SAC, h), Case(TACRL_SAC_COMPILED, h)]
        if h in rl3_sizes:
            cases += [Case(impl, h) for impl in RL3_IMPLS]
    for h in rl3_sizes:
        if h not in sizes:
            cases += [Case(impl, h) for impl in RL3_IMPLS]
    return cases


@dataclass(frozen=True)
class NoisePolicy:
    """How the benchmark copes with other processes (see the module docstring)."""

    max_other: float = 0.15
    min_clean: float = 0.5
    retries: int = 4
    quiet_timeout_s: float = 600.0


def measure(
    cases: list[Case],
    s: Settings,
    repeats: int,
    noise: NoisePolicy,
    code: Path | None = None,
) -> list[dict]:
    """Interleaved repeats; one row per attempt (``kept`` marks the attempt that counts).

    An attempt with less than ``min_clean`` of its update phase quiet is repeated, at most
    ``retries`` times; then the attempt with the most quiet time is kept (flagged). When every
    attempt was stopped, that repeat of that configuration is missing from the summary.
    """
    rows: list[dict] = []
    for r in range(repeats):
        shift = r % len(cases)
        for case in cases[shift:] + cases[:shift]:
            attempts: list[dict] = []
            for attempt in range(noise.retries + 1):
                wait_until_quiet(noise.max_other, noise.quiet_timeout_s)
                result, other = run_isolated(case, s, noise.max_other, code)
                row = _row(r, attempt, case, s, result, other)
                attempts.append(row)
                seen = "?" if other is None else f"{other:.2f}"
                prefix = f"  repeat {r + 1}/{repeats}  {case.label:<22}"
                if result is None:
                    print(f"{prefix}   stopped: other processes took {seen} cores", flush=True)
                    continue
                good = result.clean_fraction >= noise.min_clean
                print(
                    f"{prefix} {result.steps_per_s:8.1f} steps/s  (steady "
                    f"{result.steady_steps_per_s:.1f}, tail {result.tail_s:.2f} s, "
                    f"{100 * result.clean_fraction:.0f}% quiet, others {seen} cores)"
                    f"{'' if good else '  too noisy, rerun'}",
                    flush=True,
                )
                if good:
                    break
            completed = [a for a in attempts if a["steps_per_s"] is not None]
            if completed:
                max(completed, key=lambda a: a["clean_fraction"])["kept"] = True
            rows += attempts
    return rows


def _row(
    repeat: int,
    attempt: int,
    case: Case,
    s: Settings,
    result: RunResult | None,
    other: float | None,
) -> dict[str, Any]:
    row: dict[str, Any] = {
        "repeat": repeat,
        "attempt": attempt,
        "kept": False,
        "config": case.label,
        "impl": case.impl,
        "hidden": case.hidden,
        "steps": s.steps,
        "warmup": s.warmup,
        "batch_size": s.batch_size,
        "threads": s.threads,
    }
    fields = [f.name for f in dataclasses.fields(RunResult)]
    row.update(dataclasses.asdict(result) if result else dict.fromkeys(fields))
    row["other_cores"] = other
    return row


def summarize(rows: list[dict], cases: list[Case], min_clean: float) -> list[dict]:
    """Median and range per case; ratios against stable-baselines3 at the same width.

    ``ratio`` divides the medians; ``paired_ratio`` is the median over repeats of the ratio
    within one repeat (the two runs of a pair ran close in time, so it is less noise-prone).
    """
    by_case: dict[Case, dict[int, float]] = {c: {} for c in cases}
    tails: dict[Case, list[float]] = {c: [] for c in cases}
    noisy = dict.fromkeys(cases, 0)
    for row in rows:
        if row["kept"]:
            case = Case(row["impl"], row["hidden"])
            by_case[case][row["repeat"]] = row["steps_per_s"]
            tails[case].append(row["tail_s"])
            noisy[case] += row["clean_fraction"] < min_clean
    table = []
    for case in cases:
        values = by_case[case]
        entry: dict[str, Any] = {"config": case.label, "median": None, "noisy": noisy[case]}
        if values:
            entry.update(
                median=statistics.median(values.values()),
                min=min(values.values()),
                max=max(values.values()),
                tail_s=statistics.median(tails[case]),
                n=len(values),
                ratio=None,
                paired_ratio=None,
            )
        base = by_case.get(Case(SB3, case.hidden))
        if values and case.impl != SB3 and base:
            entry["ratio"] = entry["median"] / statistics.median(base.values())
            pairs = [v / base[r] for r, v in values.items() if r in base]
            entry["paired_ratio"] = statistics.median(pairs) if pairs else None
        table.append(entry)
    return table


def format_table(table: list[dict]) -> str:
    header = (
        f"{'config':<22} {'steps/s (median)':>16} {'min-max':>13} {'vs SB3':>7} {'paired':>7}"
        f" {'tail s':>6} {'runs':>4} {'noisy':>5}"
    )
    lines = [header, "-" * len(header)]
    for e in table:
        if e["median"] is None:
            lines.append(f"{e['config']:<22} {'n/a (every run was stopped)':>37}")
            continue
        ratio = "" if e["ratio"] is None else f"{e['ratio']:.2f}x"
        paired = "" if e["paired_ratio"] is None else f"{e['paired_ratio']:.2f}x"
        span = f"{e['min']:.1f}-{e['max']:.1f}"
        lines.append(
            f"{e['config']:<22} {e['median']:>16.1f} {span:>13} {ratio:>7} {paired:>7}"
            f" {e['tail_s']:>6.2f} {e['n']:>4} {e['noisy']:>5}"
        )
    return "\n".join(lines)


def update_flops(method: str, hidden: int, s: Settings) -> float:
    """Matmul FLOPs (forward and backward) of one tacrl update of this configuration, counted
    by ``torch.utils.flop_counter`` on a real batch after the warm-up. Counted with the
    written-out GRU: the counter sees torch's matmuls, not those inside the fused kernel,
    which does the same arithmetic."""
    from torch.utils.flop_counter import FlopCounterMode

    from tacrl.runner import Runner

    cfg = tacrl_config(method, hidden, s, gru_kernel="python")
    runner = Runner(cfg, out_dir=None, progress=False)
    while runner.step < s.warmup + 1:
        runner.train_step()
        runner.step += 1
    batch = runner.strategy.sample_batch(s.batch_size)
    counter = FlopCounterMode(display=False)
    with counter:
        runner.strategy.agent.update(batch, diagnostics=False)
    return float(counter.get_total_flops())


def sb3_update_flops(hidden: int, s: Settings) -> float:
    """Matmul FLOPs of one stable-baselines3 SAC update (``train(gradient_steps=1)``) of the
    timed configuration, counted the same way after its warm-up. SB3's actor loss
    back-propagates into the critic's weights as well, which tacrl's frozen critic does not."""
    from torch.utils.flop_counter import FlopCounterMode

    model = sb3_sac(gym.make(ENV_ID), hidden, s)
    model.learn(total_timesteps=s.warmup + 1, progress_bar=False)
    counter = FlopCounterMode(display=False)
    with counter:
        model.train(gradient_steps=1, batch_size=s.batch_size)
    return float(counter.get_total_flops())


def sgemm_peak(threads: int) -> float:
    """FLOP/s of a 1024^3 float32 matmul with ``threads`` torch threads (best of 5)."""
    torch.set_num_threads(threads)
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    best = float("inf")
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(10):
            a @ b
        best = min(best, time.perf_counter() - start)
    return 10 * 2 * 1024**3 / best


def format_flops(table: list[dict], cases: list[Case], s: Settings) -> str:
    """Achieved matmul GFLOP/s of each configuration (stable-baselines3's too) at its median
    rate, against the sgemm peak (one update per step, so FLOPs per update x steps/s; the
    step also holds the env step and acting, so this is a lower bound of the update's own
    rate)."""
    peak = sgemm_peak(s.threads)
    lines = [f"sgemm peak ({s.threads} threads): {peak / 1e9:.1f} GFLOP/s"]
    for case, entry in zip(cases, table, strict=True):
        if entry["median"] is None:
            continue
        if case.impl == SB3:
            flops = sb3_update_flops(case.hidden, s)
        else:
            flops = update_flops(METHODS[case.impl], case.hidden, s)
        achieved = flops * entry["median"]
        lines.append(
            f"{case.label:<22} {flops / 1e6:7.1f} MFLOP/update  {achieved / 1e9:6.1f} GFLOP/s"
            f"  {achieved / peak:5.1%} of peak"
        )
    return "\n".join(lines)


def profile_tacrl(method: str, hidden: int, s: Settings, top: int = 30) -> str:
    """cProfile of one tacrl run (after an untimed warm-up run), by internal and total time."""
    from tacrl.runner import Runner

    time_tacrl(method, hidden, s.short())
    runner = Runner(tacrl_config(method, hidden, s), out_dir=None, progress=False)
    profiler = cProfile.Profile()
    started = time.perf_counter()
    profiler.enable()
    runner.run()
    profiler.disable()
    wall = time.perf_counter() - started
    out = io.StringIO()
    out.write(f"{s.steps / wall:.1f} steps/s under the profiler ({wall:.1f} s)\n")
    stats = pstats.Stats(profiler, stream=out)
    stats.sort_stats("tottime").print_stats(top)
    stats.sort_stats("cumulative").print_stats(top)
    return out.getvalue()


# --- command line ---------------------------------------------------------------------------


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _int_list(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v.strip()]


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("--steps", type=int, default=2000, help="env steps per run (default 2000)")
    p.add_argument("--warmup", type=int, default=100, help="random steps before updates (100)")
    p.add_argument("--repeats", type=int, default=3, help="interleaved repeats (default 3)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument("--batch-size", type=int, default=128, help="batch size (default 128)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sizes", type=_int_list, default=[64, 400], help='widths, e.g. "64,400"')
    p.add_argument(
        "--3rl-sizes",
        dest="rl3_sizes",
        type=_int_list,
        default=[64],
        help='widths at which to also run tacrl 3RL (default "64"; "" for none)',
    )
    p.add_argument("--history-length", type=int, default=8, help="3RL history window (8)")
    p.add_argument(
        "--max-other-cpu",
        type=float,
        default=0.15,
        help="half-second intervals in which other processes use more cores are left out (0.15)",
    )
    p.add_argument(
        "--min-clean",
        type=float,
        default=0.5,
        help="rerun a run with less than this share of its update phase quiet (0.5)",
    )
    p.add_argument("--retries", type=int, default=4, help="reruns of a noisy run (4)")
    p.add_argument(
        "--quiet-timeout",
        type=float,
        default=600.0,
        help="seconds to wait for the machine to fall quiet before each run (600)",
    )
    p.add_argument("--quick", action="store_true", help="tiny run for smoke testing")
    p.add_argument("--out", type=Path, default=None, help="write per-run rows to this CSV")
    p.add_argument(
        "--profile", action="store_true", help="cProfile one tacrl SAC run per size instead"
    )
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.quick:
        args.steps, args.warmup, args.repeats = 400, 50, 1
    if args.steps <= args.warmup:
        p.error("--steps must exceed --warmup")
    if args.repeats < 1 or args.retries < 0 or args.threads < 1:
        p.error("--repeats and --threads must be >= 1, --retries >= 0")
    return args


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(argv)
    if args.child is not None:
        child_main(args.child)
        return
    s = Settings(
        steps=args.steps,
        warmup=args.warmup,
        batch_size=args.batch_size,
        threads=args.threads,
        seed=args.seed,
        history_length=args.history_length,
    )
    if args.profile:
        torch.set_num_threads(s.threads)
        for h in args.sizes:
            print(f"=== cProfile: tacrl SAC [{h},{h}], {s.steps} steps ===")
            print(profile_tacrl("finetuning", h, s))
        return

    import stable_baselines3

    cases = make_cases(args.sizes, args.rl3_sizes)
    noise = NoisePolicy(args.max_other_cpu, args.min_clean, args.retries, args.quiet_timeout)
    code, described = snapshot_tacrl()
    if any(case.impl == TACRL_3RL for case in cases):
        # Build (or find) the fused GRU kernel now: a compile inside a timed child would be
        # counted as another process's load.
        gru_kernel = fused_gru_status(code)
    else:
        gru_kernel = "not used"
    other = wait_until_quiet(noise.max_other, 0.0)
    print(
        f"{ENV_ID}: {s.steps} steps ({s.warmup} warm-up), batch {s.batch_size}, "
        f"torch threads {s.threads}, {args.repeats} interleaved repeats, seed {s.seed}\n"
        f"{described}\n"
        f"torch {torch.__version__}, stable-baselines3 {stable_baselines3.__version__}, "
        f"python {platform.python_version()}, {_cpu_name()} ({os.cpu_count()} cores); "
        f"other processes now use {'?' if other is None else f'{other:.2f}'} cores\n"
        f"fused GRU kernel: {gru_kernel}",
        flush=True,
    )
    try:
        rows = measure(cases, s, args.repeats, noise, code)
    finally:
        shutil.rmtree(code, ignore_errors=True)
    print()
    table = summarize(rows, cases, noise.min_clean)
    print(format_table(table))
    print()
    print(format_flops(table, cases, s))
    print(
        "\nsteps/s: env steps/s with one update per step, after the warm-up, over quiet "
        "intervals, with the time after the last step (tail: tacrl's final evaluation) "
        "charged to the run; vs SB3: ratio of the medians; paired: median of the per-repeat "
        f"ratios; noisy: kept runs less than {noise.min_clean:.0%} quiet"
    )
    if args.out is not None:
        import pandas as pd

        args.out.parent.mkdir(parents=True, exist_ok=True)
        pd.DataFrame(rows).to_csv(args.out, index=False)
        print(f"per-run rows (every attempt) written to {args.out}")


if __name__ == "__main__":
    main()
