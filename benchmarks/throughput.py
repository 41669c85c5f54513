"""Training throughput of tacrl SAC (MLP) and 3RL against stable-baselines3 SAC.

Every configuration trains on ``Pendulum-v1`` for the same number of environment steps, with one
gradient update per step after the same warm-up, the same batch size, the same hidden sizes and
the same torch thread count, on the CPU. The figure reported is env steps/s *with updates*:

- stable-baselines3: ``SAC("MlpPolicy", net_arch=[h, h], batch_size, learning_starts=W,
  train_freq=1, gradient_steps=1, ent_coef="auto")``; the clock covers ``model.learn(steps)``
  only (the model and its replay buffer are built before it starts).
- tacrl: ``RunConfig(method="finetuning")`` (plain SAC with an MLP) and ``method="3rl"`` (SAC with
  a GRU history encoder; on one task ER is plain replay), with gradient clipping off and automatic
  entropy tuning on, as in stable-baselines3. The clock covers ``Runner.run()`` only, which
  includes tacrl's single final evaluation (one deterministic 200-step Pendulum episode) and the
  building of its result tables: that cost is counted against tacrl, stable-baselines3 pays
  nothing similar.

Both sides also time the ``W`` random warm-up steps, without updates; keep ``W`` small relative
to ``--steps``. Each run is a fresh Python process that first does a short untimed run of the
same configuration (imports, first kernel calls, allocator growth), so no configuration inherits
another's state. Repeats are interleaved (the order of the configurations rotates at every
repeat) and the median over repeats is reported; the ratio is tacrl / stable-baselines3 at the
same hidden size, measured in the same invocation.

Shared machines: the CPU time that *other* processes use during a run is measured (Linux
``/proc``). A run during which they used more than ``--max-other-cpu`` cores on average is
thrown away and repeated (a run is stopped early when they use more than half a core for a few
seconds): with torch's spinning worker threads, one competing process can slow a 2-thread run by
an order of magnitude. Before every run the benchmark waits (up to ``--quiet-timeout`` seconds)
for the machine to fall quiet.

Usage::

    .venv/bin/python benchmarks/throughput.py                      # the recorded figures
    .venv/bin/python benchmarks/throughput.py --quick              # a smoke test
    .venv/bin/python benchmarks/throughput.py --3rl-sizes 64,400 --out throughput.csv
    .venv/bin/python benchmarks/throughput.py --profile --sizes 64  # cProfile of tacrl SAC
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import io
import json
import os
import platform
import pstats
import statistics
import subprocess
import sys
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

ENV_ID = "Pendulum-v1"
BUFFER_SIZE = 100_000  # tacrl's default buffer; stable-baselines3 gets the same capacity

SB3 = "sb3-sac"
TACRL_SAC = "tacrl-sac"
TACRL_3RL = "tacrl-3rl"
IMPLS = (SB3, TACRL_SAC, TACRL_3RL)

ABORT_OTHER_CORES = 0.5  # stop a run early when others use this much ...
ABORT_WINDOW_S = 3.0  # ... on average over this many seconds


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
        """The untimed warm-up run: a few dozen updates."""
        warmup = min(self.warmup, 50)
        return dataclasses.replace(self, steps=min(self.steps, warmup + 100), warmup=warmup)


# --- one run of one configuration ----------------------------------------------------------


def time_sb3(hidden: int, s: Settings) -> float:
    """Wall seconds of ``SAC.learn(steps)`` of stable-baselines3 (construction excluded)."""
    import gymnasium as gym
    from stable_baselines3 import SAC

    torch.set_num_threads(s.threads)
    model = SAC(
        "MlpPolicy",
        gym.make(ENV_ID),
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
    started = time.perf_counter()
    model.learn(total_timesteps=s.steps, progress_bar=False)
    return time.perf_counter() - started


def tacrl_config(method: str, hidden: int, s: Settings) -> Any:
    """The tacrl run config matching the stable-baselines3 one."""
    from tacrl.config import RunConfig

    cfg = RunConfig(method=method, total_steps=s.steps, seed=s.seed, torch_threads=s.threads)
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
    return cfg


def time_tacrl(method: str, hidden: int, s: Settings) -> float:
    """Wall seconds of ``Runner.run()`` (construction excluded, final evaluation included)."""
    from tacrl.runner import Runner

    torch.set_num_threads(s.threads)
    runner = Runner(tacrl_config(method, hidden, s), out_dir=None, progress=False)
    started = time.perf_counter()
    runner.run()
    return time.perf_counter() - started


def time_case(case: Case, s: Settings) -> float:
    if case.impl == SB3:
        return time_sb3(case.hidden, s)
    return time_tacrl("finetuning" if case.impl == TACRL_SAC else "3rl", case.hidden, s)


def child_main(spec: str) -> None:
    """Entry point of one isolated run: warm up untimed, then time; print the result as JSON."""
    data = json.loads(spec)
    case, s = Case(**data["case"]), Settings(**data["settings"])
    time_case(case, s.short())
    print(json.dumps({"wall_s": time_case(case, s)}), flush=True)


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
    """User + system CPU seconds of a live process, all threads (0 when it is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            after_name = f.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return 0.0
    return (int(after_name[11]) + int(after_name[12])) / os.sysconf("SC_CLK_TCK")


def _own_cpu_seconds(child: int | None) -> float:
    """This process, its reaped children, and the live child ``child``."""
    t = os.times()
    live = 0.0 if child is None else _pid_cpu_seconds(child)
    return t.user + t.system + t.children_user + t.children_system + live


@dataclass
class _Sample:
    wall: float
    busy: float
    own: float


class OtherLoad:
    """Cores' worth of CPU used by processes other than this one and ``child``."""

    def __init__(self, child: int | None = None) -> None:
        self.child = child
        self.samples: deque[_Sample] = deque()
        self.first = self.sample()

    def sample(self) -> _Sample | None:
        busy = _busy_cpu_seconds()
        if busy is None:
            return None
        s = _Sample(time.perf_counter(), busy, _own_cpu_seconds(self.child))
        self.samples.append(s)
        return s

    @staticmethod
    def _cores(a: _Sample, b: _Sample) -> float:
        others = (b.busy - a.busy) - (b.own - a.own)
        return max(others, 0.0) / max(b.wall - a.wall, 1e-9)

    def overall(self, child_done: bool = False) -> float | None:
        """Average since the start (``child_done``: the child has been reaped since)."""
        if child_done:
            self.child = None
        last = self.sample()
        return None if last is None or self.first is None else self._cores(self.first, last)

    def recent(self, window_s: float) -> float | None:
        """Average over the last ``window_s`` seconds; None until that much has elapsed."""
        last = self.sample()
        if last is None:
            return None
        while len(self.samples) > 2 and last.wall - self.samples[1].wall >= window_s:
            self.samples.popleft()
        first = self.samples[0]
        return self._cores(first, last) if last.wall - first.wall >= window_s else None


def wait_until_quiet(max_other: float, timeout_s: float) -> float | None:
    """Sample one-second windows until others use at most ``max_other`` cores (or timeout)."""
    deadline = time.perf_counter() + timeout_s
    while True:
        probe = OtherLoad()
        time.sleep(1.0)
        other = probe.overall()
        if other is None or other <= max_other or time.perf_counter() > deadline:
            return other


def run_isolated(case: Case, s: Settings) -> tuple[float | None, float | None]:
    """One run in a fresh process: ``(wall seconds or None if stopped, others' cores)``."""
    spec = json.dumps({"case": dataclasses.asdict(case), "settings": dataclasses.asdict(s)})
    proc = subprocess.Popen(
        [sys.executable, os.path.abspath(__file__), "--child", spec],
        stdout=subprocess.PIPE,
        text=True,
    )
    load = OtherLoad(proc.pid)
    while True:
        try:
            proc.wait(timeout=0.5)
            break
        except subprocess.TimeoutExpired:
            recent = load.recent(ABORT_WINDOW_S)
            if recent is not None and recent > ABORT_OTHER_CORES:
                proc.kill()
                proc.communicate()
                return None, load.overall(child_done=True)
    out, _ = proc.communicate()
    other = load.overall(child_done=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{case.label}: the benchmark process failed (exit {proc.returncode})")
    return float(json.loads(out.strip().splitlines()[-1])["wall_s"]), other


# --- the benchmark --------------------------------------------------------------------------


def make_cases(sizes: Sequence[int], rl3_sizes: Sequence[int]) -> list[Case]:
    cases: list[Case] = []
    for h in sizes:
        cases += [Case(SB3, h), Case(TACRL_SAC, h)]
        if h in rl3_sizes:
            cases.append(Case(TACRL_3RL, h))
    cases += [Case(TACRL_3RL, h) for h in rl3_sizes if h not in sizes]
    return cases


def measure(
    cases: list[Case],
    s: Settings,
    repeats: int,
    max_other: float = 0.15,
    retries: int = 3,
    quiet_timeout_s: float = 120.0,
) -> list[dict]:
    """Interleaved repeats; one row per attempt (``kept`` marks the attempt that counts).

    Before every run the machine gets up to ``quiet_timeout_s`` to fall quiet; a run during which
    other processes used more than ``max_other`` cores on average is repeated, at most
    ``retries`` times; a run is also stopped early when they take more than
    ``ABORT_OTHER_CORES`` for ``ABORT_WINDOW_S``. A completed last attempt is kept whatever it
    saw (and flagged as contended); when every attempt was stopped, that repeat of that
    configuration is missing from the summary.
    """
    rows: list[dict] = []
    for r in range(repeats):
        shift = r % len(cases)
        for case in cases[shift:] + cases[:shift]:
            for attempt in range(retries + 1):
                last = attempt == retries
                wait_until_quiet(max_other, quiet_timeout_s)
                wall, other = run_isolated(case, s)
                clean = wall is not None and (other is None or other <= max_other)
                kept = wall is not None and (clean or last)
                seen = "?" if other is None else f"{other:.2f}"
                if wall is None:
                    print(
                        f"  repeat {r + 1}/{repeats}  {case.label:<22}   stopped: other "
                        f"processes took {seen} cores",
                        flush=True,
                    )
                    rows.append(_row(r, attempt, case, s, None, other, kept=False))
                    continue
                note = "" if clean else ("  contended, kept" if kept else "  contended, rerun")
                print(
                    f"  repeat {r + 1}/{repeats}  {case.label:<22} {s.steps / wall:8.1f} steps/s"
                    f"  (other processes: {seen} cores){note}",
                    flush=True,
                )
                rows.append(_row(r, attempt, case, s, wall, other, kept=kept))
                if kept:
                    break
    return rows


def _row(
    repeat: int,
    attempt: int,
    case: Case,
    s: Settings,
    wall: float | None,
    other: float | None,
    kept: bool,
) -> dict[str, Any]:
    return {
        "repeat": repeat,
        "attempt": attempt,
        "kept": kept,
        "config": case.label,
        "impl": case.impl,
        "hidden": case.hidden,
        "steps": s.steps,
        "warmup": s.warmup,
        "batch_size": s.batch_size,
        "threads": s.threads,
        "wall_s": wall,
        "steps_per_s": None if wall is None else s.steps / wall,
        "other_cores": other,
    }


def summarize(rows: list[dict], cases: list[Case], max_other: float) -> list[dict]:
    """Median and range per case; ratios against stable-baselines3 at the same width.

    ``ratio`` divides the medians; ``paired_ratio`` is the median over repeats of the ratio
    within one repeat (the two runs of a pair ran close in time, so it is less noise-prone).
    """
    by_case: dict[Case, dict[int, float]] = {c: {} for c in cases}
    contended = dict.fromkeys(cases, 0)
    for row in rows:
        if row["kept"]:
            case = Case(row["impl"], row["hidden"])
            by_case[case][row["repeat"]] = row["steps_per_s"]
            other = row["other_cores"]
            contended[case] += other is not None and other > max_other
    table = []
    for case in cases:
        values = by_case[case]
        if not values:
            table.append({"config": case.label, "median": None, "contended": 0})
            continue
        entry: dict[str, Any] = {
            "config": case.label,
            "median": statistics.median(values.values()),
            "min": min(values.values()),
            "max": max(values.values()),
            "ratio": None,
            "paired_ratio": None,
            "contended": contended[case],
        }
        base = by_case.get(Case(SB3, case.hidden))
        if case.impl != SB3 and base and set(base) & set(values):
            entry["ratio"] = entry["median"] / statistics.median(base.values())
            pairs = [v / base[r] for r, v in values.items() if r in base]
            entry["paired_ratio"] = statistics.median(pairs)
        table.append(entry)
    return table


def format_table(table: list[dict]) -> str:
    header = (
        f"{'config':<22} {'steps/s (median)':>16} {'min-max':>15} {'vs SB3':>7} {'paired':>7}"
        f" {'contended':>9}"
    )
    lines = [header, "-" * len(header)]
    for e in table:
        if e["median"] is None:
            lines.append(f"{e['config']:<22} {'n/a (every run was disturbed)':>40}")
            continue
        ratio = "" if e["ratio"] is None else f"{e['ratio']:.2f}x"
        paired = "" if e["paired_ratio"] is None else f"{e['paired_ratio']:.2f}x"
        span = f"{e['min']:.1f}-{e['max']:.1f}"
        lines.append(
            f"{e['config']:<22} {e['median']:>16.1f} {span:>15} {ratio:>7} {paired:>7}"
            f" {e['contended']:>9}"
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
        help="rerun a run during which other processes used more cores than this (0.15)",
    )
    p.add_argument("--retries", type=int, default=6, help="reruns of a contended run (6)")
    p.add_argument(
        "--quiet-timeout",
        type=float,
        default=120.0,
        help="seconds to wait for the machine to fall quiet before each run (120)",
    )
    p.add_argument("--quick", action="store_true", help="tiny run for smoke testing")
    p.add_argument("--out", type=Path, default=None, help="write per-run rows to this CSV")
    p.add_argument(
        "--profile", action="store_true", help="cProfile one tacrl SAC run per size instead"
    )
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.quick:
        args.steps, args.warmup, args.repeats = 300, 50, 1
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

    from tacrl import __version__ as tacrl_version

    cases = make_cases(args.sizes, args.rl3_sizes)
    other = wait_until_quiet(args.max_other_cpu, 0.0)
    print(
        f"{ENV_ID}: {s.steps} steps ({s.warmup} warm-up), batch {s.batch_size}, "
        f"torch threads {s.threads}, {args.repeats} interleaved repeats, seed {s.seed}\n"
        f"torch {torch.__version__}, stable-baselines3 {stable_baselines3.__version__}, "
        f"tacrl {tacrl_version}, python {platform.python_version()}, "
        f"{platform.machine()} with {os.cpu_count()} cores; other processes now use "
        f"{'?' if other is None else f'{other:.2f}'} cores",
        flush=True,
    )
    rows = measure(cases, s, args.repeats, args.max_other_cpu, args.retries, args.quiet_timeout)
    print()
    print(format_table(summarize(rows, cases, args.max_other_cpu)))
    print(
        "\nvs SB3: ratio of the medians; paired: median of the per-repeat ratios; contended: "
        f"kept runs during which other processes used more than {args.max_other_cpu} cores"
    )
    if args.out is not None:
        import pandas as pd

        args.out.parent.mkdir(parents=True, exist_ok=True)
        pd.DataFrame(rows).to_csv(args.out, index=False)
        print(f"per-run rows (every attempt) written to {args.out}")


if __name__ == "__main__":
    main()
