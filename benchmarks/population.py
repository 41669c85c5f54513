"""Population training throughput: K runs in lockstep against K single runs and SB3.

Measured side by side in one invocation, on the quadratic benchmark at the synthetic study's
sizes (hidden [64, 64], batch 128, history 8, dims 8 and 32), one torch thread:

- tacrl single run (``Runner``), ER (MLP), 3RL (ER + GRU) and ER-TX (ER + transformer, the
  default ``tx_*`` settings, dropout 0.1; dims 8 only), timed again just before every
  population, whose speed-up is taken against that run (the shared machine drifts by up to
  1.6x within minutes; the single run's row is the median of those timings);
- populations of K = 1, 8, 32, 128 members (``Population``, seeds 0..K-1), same configs
  (ER-TX: K = 1, 8, 32, the sizes the study's populations have), and at dims 8 the small
  populations of K = 2, 3, 4 and 6 that most of the study's populations are;
- stable-baselines3 SAC (MLP) on the gymnasium quadratic env, same sizes.

Throughput is member-steps per second (one env step + one update per member) over the
training steps after the burn-in: every training env records a clock reading after each
step and the rate is taken between the reading at the end of the burn-in and the last one, so
construction, warm-up and the final evaluation are excluded alike for every implementation.
Also reported: the update's matmul FLOPs (``torch.utils.flop_counter``) per second against this
machine's measured sgemm peak (same invocation), bytes of state per member, and the projected
cost of the paper's synthetic study from populations that grouping sampled paper configs
produces (``--study``), with the measured slowdown of models whose networks grow with the number
of tasks (``--task-costs``).

    .venv/bin/python benchmarks/population.py            # the tables (about 45 minutes)
    .venv/bin/python benchmarks/population.py --quick    # a smoke run
    # one method's rows again (after a change to it), the others kept; then its projection
    .venv/bin/python benchmarks/population.py --retime er-tx --rows-from OLD.json --out NEW.json
    .venv/bin/python benchmarks/population.py --study-from NEW.json
    # the K = 32 comparison alone: SB3, the ER single run and ER's population of 32 in turn
    .venv/bin/python benchmarks/population.py --against-sb3 3
    # how populations slow with their number of tasks (TaskID, MH, TAMH; or one kind, as
    # --task-costs tamh), the rest kept
    .venv/bin/python benchmarks/population.py --task-costs --rows-from OLD.json --out NEW.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from tacrl.agents.sac import SAC
from tacrl.batch import Batch
from tacrl.config import RunConfig
from tacrl.envs.base import Benchmark
from tacrl.envs.quadratic import ENV_ID, register_quadratic_env
from tacrl.io import write_json
from tacrl.models.networks import ModelSpec
from tacrl.population import Population
from tacrl.registry import resolve
from tacrl.runner import Runner
from tacrl.sweep.execute import SweepOptions, memory_budget
from tacrl.sweep.plan import MIN_POPULATION, PlannedRun, group_units, model_family, run_id
from tacrl.sweep.spec import load_spec
from throughput import StepClock  # the same per-step clock as the SB3 comparison

BURNIN = 100
WIDTH_ROUNDS = 3  # interleaved rounds of the single runs across widths (their median)
RETIME_ROUNDS = 3  # interleaved rounds of --retime's populations (the median ratio)
WIDTHS = (8, 16, 64, 128)  # hidden widths of the single runs that price the study's steps
MODEL_NAMES = {"er": "MLP", "3rl": "RNN", "er-tx": "TX"}  # the measured methods' models
# The projection's groupings (by width, by total steps): tacrl sweep's default first, then
# each with one change (--step-grouping, --no-width-grouping).
GROUPINGS = ((True, False), (True, True), (False, False))
# The study's units by size, for the projection's tallies: (name, smallest size), largest first.
SIZE_BUCKETS = (("32", 32), ("8 to 31", 8), ("3 to 7", 3), ("alone (1 or 2)", 1))


def _clocked(benchmark: Benchmark, times: list[float]) -> Benchmark:
    """``benchmark`` whose training envs record step times (the evaluator's are made already)."""

    def factory(make_env: Callable[[], gym.Env]) -> Callable[[], gym.Env]:
        return lambda: StepClock(make_env(), times)

    tasks = tuple(dataclasses.replace(t, make_env=factory(t.make_env)) for t in benchmark.tasks)
    return dataclasses.replace(benchmark, tasks=tasks)


def config(
    method: str,
    dims: int,
    seed: int,
    steps: int,
    hidden: int = 64,
    compiled: bool = False,
    num_tasks: int = 2,
    num_heads: int | None = None,
) -> RunConfig:
    cfg = RunConfig(method=method, total_steps=steps, seed=seed, torch_threads=1)
    cfg.sac.compile = compiled
    if compiled and method == "3rl":
        cfg.model.gru_kernel = "python"  # a population cannot compile the fused kernel
    cfg.benchmark.num_tasks, cfg.benchmark.dims = num_tasks, dims
    cfg.model.num_heads = num_heads
    cfg.model.hidden_sizes = [hidden, hidden]
    cfg.model.history_length = 8
    cfg.sac.batch_size = 128
    cfg.sac.warmup_steps = cfg.sac.burnin_steps = BURNIN
    cfg.eval.every, cfg.eval.episodes = steps, 1  # one evaluation, at the end (not timed)
    cfg.checkpoint_every = 0
    return cfg


# A compiled loss compiles at its first update (the end of the burn-in): its rate starts later.
COMPILE_STEPS = 20


def lockstep_steps(size: int, steps: int) -> int:
    """Fewer lockstep steps for the largest populations (128 members): their rate is steady."""
    return steps if size < 128 else BURNIN + max(40, (steps - BURNIN) // 3)


def _rate(times: list[float], steps: int, members: int = 1, skip: int = 0) -> float:
    """Member-steps per second between the end of the burn-in (plus ``skip`` steps) and the
    last training step."""
    window = times[BURNIN - 1 + skip :: 1]
    return members * (len(window) - 1) / (window[-1] - window[0])


def time_single(method: str, dims: int, steps: int, hidden: int = 64) -> float:
    times: list[float] = []
    runner = Runner(config(method, dims, 0, steps, hidden), progress=False)
    runner.benchmark = _clocked(runner.benchmark, times)
    runner.run()
    return _rate(times, steps)


def time_population(
    method: str, dims: int, size: int, steps: int, compiled: bool = False, **tasks: int
) -> float:
    """Member-steps/s of a population of ``size`` (``tasks``: ``num_tasks``, ``num_heads``)."""
    configs = [config(method, dims, s, steps, compiled=compiled, **tasks) for s in range(size)]
    population = Population(configs, progress=False)
    clocks: list[list[float]] = []
    for runner in population.runners.values():
        clocks.append([])
        runner.benchmark = _clocked(runner.benchmark, clocks[-1])
    population.run()
    # member 0 steps once per lockstep step
    return _rate(clocks[0], steps, size, COMPILE_STEPS if compiled else 0)


def time_sb3(dims: int, steps: int) -> float:
    from stable_baselines3 import SAC as SB3SAC

    register_quadratic_env()
    torch.set_num_threads(1)
    times: list[float] = []
    env = StepClock(gym.make(ENV_ID, dims=dims, num_tasks=2), times)
    model = SB3SAC(
        "MlpPolicy",
        env,
        policy_kwargs={"net_arch": [64, 64]},
        batch_size=128,
        learning_starts=BURNIN,
        train_freq=1,
        gradient_steps=1,
        device="cpu",
        seed=0,
        verbose=0,
    )
    model.learn(total_timesteps=steps, progress_bar=False)
    return _rate(times, steps)


def update_flops(
    method: str,
    dims: int,
    hidden: tuple[int, ...] = (64, 64),
    batch: int = 128,
    history: int = 8,
    **model: Any,
) -> float:
    """Matmul FLOPs of one SAC update (forward and backward) of one agent. Counted with the
    torch ops of every layer (the written-out GRU, the transformer's attention and the trunks'
    matmuls): the counter sees torch's matmuls, not those inside the compiled kernels, which
    do the same arithmetic. (Until the twenty-third session the transformer's attention front
    was counted through its kernel, i.e. not at all.)"""
    from torch.utils.flop_counter import FlopCounterMode

    cfg = resolve(config(method, dims, 0, 1000))
    spec = ModelSpec(
        encoder=cfg.model.encoder,
        head=cfg.model.head,
        hidden_sizes=hidden,
        history_length=history,
        **{"gru_kernel": "python", "tx_kernel": "python", "trunk_kernel": "python", **model},
    )
    agent = SAC(dims, dims, spec, cfg.sac, 2)
    windows = torch.randn(batch, history, 2 * dims + 1) if spec.needs_history else None
    data = Batch(
        obs=torch.randn(batch, dims),
        action=torch.rand(batch, dims) * 2 - 1,
        reward=torch.randn(batch),
        next_obs=torch.randn(batch, dims),
        terminated=torch.zeros(batch),
        history=windows,
        next_history=windows,
        task=torch.zeros(batch, dtype=torch.long) if spec.needs_task_id else None,
    )
    counter = FlopCounterMode(display=False)
    with counter:
        agent.update(data)
    return float(counter.get_total_flops())


def matmul_peak() -> float:
    torch.set_num_threads(1)
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    for _ in range(3):
        a @ b
    start = time.perf_counter()
    for _ in range(20):
        a @ b
    return 20 * 2 * 1024**3 / (time.perf_counter() - start)


def member_bytes(method: str, dims: int, buffer_size: int) -> dict[str, int]:
    """State bytes of one member: its table row (parameters, target, Adam moments) and its
    replay stores at ``buffer_size``."""
    cfg = config(method, dims, 0, 1000)
    cfg.strategy.buffer_size = buffer_size
    runner = Runner(cfg, progress=False)
    agent = runner.strategy.agent
    table = 3 * agent.layout.size * 4 + agent.layout.critic_size * 4
    stores = runner.strategy.checkpoint_bytes()
    return {"agent": table, "replay": stores, "total": table + stores}


# --- networks that grow with the number of tasks -------------------------------------------

# The models whose networks grow with the number of tasks, by how they grow: the method timed
# and how its count is set. MH and TAMH heads by ``model.num_heads`` on 2 tasks, so that the
# timing is of the networks, not of task switches; a TaskID one-hot by the number of tasks.
TASK_KINDS = {
    "mh": ("er-mh", "num_heads"),
    "tamh": ("er-tamh", "num_heads"),
    "rnn-mh": ("3rl-mh", "num_heads"),
    "taskid": ("er-taskid", "num_tasks"),
}
TASK_COUNTS = (8, 32, 64, 256)
TASK_POPULATION = 16  # about the study's mean population size
TASK_ROUNDS = 3


def task_kind(config: RunConfig) -> str | None:
    """The :data:`TASK_KINDS` entry that prices ``config``'s networks (None: not by tasks)."""
    model = config.model
    if model.encoder == "taskid":
        return "taskid"
    if model.head == "tamh":
        return "tamh"
    if model.head == "multi":
        return "rnn-mh" if model.encoder == "rnn" else "mh"
    return None


def time_task_slowdowns(
    quick: bool = False, kinds: Sequence[str] = tuple(TASK_KINDS)
) -> dict[str, dict[int, float]]:
    """Per :data:`TASK_KINDS` entry, how much slower a population of :data:`TASK_POPULATION`
    members (dims 8) runs with ``T`` tasks (heads) than with 2: its rate at 2 over its rate at
    ``T``, each ``T`` timed right after its own baseline (the machine drifts), the median of
    :data:`TASK_ROUNDS` interleaved rounds (one pair varied by up to 1.5x). A TaskID run gets
    at least 8 steps a task, as the study's shortest runs of 256 tasks do."""
    counts = TASK_COUNTS[:1] if quick else TASK_COUNTS
    size = 4 if quick else TASK_POPULATION
    ratios: dict[str, dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
    for _ in range(1 if quick else TASK_ROUNDS):
        for kind in kinds:
            method, field = TASK_KINDS[kind]
            for count in counts:
                steps = BURNIN + (40 if quick else 300)
                if field == "num_tasks":
                    steps = max(steps, BURNIN + 8 * count)
                base = time_population(method, 8, size, steps)
                rate = time_population(method, 8, size, steps, **{field: count})
                ratios[kind][count].append(base / rate)
                print(f"{kind} ({method}), {count} {field}: {base / rate:.2f}x", flush=True)
    return {
        kind: {2: 1.0, **{t: round(float(np.median(r)), 3) for t, r in by_count.items()}}
        for kind, by_count in ratios.items()
    }


# --- the paper's synthetic study, grouped into populations ----------------------------------


# Update FLOPs by model and shape, counted once per process (each count runs an update).
_UPDATE_FLOPS: dict[tuple, float] = {}


def project_study(
    rates: dict[tuple[str, int], dict[int, float]],
    by_width_rates: dict[str, dict[int, float]],
    runs: int,
    max_size: int,
    seed: int,
    by_width: bool = True,
    spec: str = "paper-synthetic",
    max_steps: int | None = None,
    by_steps: bool = False,
    task_slowdown: dict[str, dict[int, float]] | None = None,
) -> dict[str, Any]:
    """Days of one core of this machine for ``runs`` runs of a sweep spec (the paper's study by
    default): all of them sampled from the spec and grouped into populations as ``tacrl sweep``
    groups them (:func:`tacrl.sweep.plan.group_units`: at most ``max_size`` members, the replay
    memory budget of a sweep with one worker per core of this machine), each costed.

    Cost model, from measurements (``rates``: each population size's member-steps/s, from the
    K sweep at dims 8, keyed by method and dims; ``by_width_rates``: single-run rates at
    hidden widths 8 to 128, batch 128): a single run's step costs ``c0 + c1 * f`` seconds,
    ``f`` its update's matmul FLOPs (``c0``, ``c1`` fitted per family, on the width
    measurements: small networks cost far more than their FLOPs say), and a population's
    speed-up ``speedup(K)`` is its rate over the fitted single run's at the sweep's shape
    (hidden 64): at that shape a population is priced at exactly its measured rate. (Until the
    twenty-second session it was the rate over the single run timed just before it, which
    brought that run's minute-to-minute noise, 1.3-2x on this machine, into the projection a
    second time: the twenty-first and twenty-second sessions' measurements projected 575 and
    616 core-days that way, 542 and 554 this way; ``benchmarks/README.md``.) The
    families are the models without a history (measured with ER), the GRU (3RL) and the
    transformer (ER-TX; a TX step costs about 2.4x a 3RL step, so charging TX runs at the
    GRU's rates, as measurements without ER-TX have to, undercounts them: the returned
    ``tx_costed_as`` says which was used); a population of K members costs
    ``K * (c0 + c1 * f_padded) / speedup(K)`` per lockstep step, ``f_padded`` at its widest
    width, largest batch and longest window and ``speedup(K)`` the family's (interpolated in
    log K between the measured sizes that train as populations, :func:`population_sizes`);
    units under the family's ``MIN_POPULATION`` runs train one after another (speed-up 1).
    Models whose networks grow with the number of tasks (TaskID, MH, TAMH) cost
    ``task_slowdown`` times more at their unit's number of tasks (its largest: fewer are
    padded), interpolated in log tasks (None: measurements from before it was measured;
    every unit is then priced at 2 tasks). An
    estimate: it takes the speed-up to be the same at every width, the task slowdown of a
    population of 16 to hold at every size and alone, and leaves out evaluation (see
    docs/sweeps.md).
    """
    sampled = load_spec(spec).sample(runs, seed, max_steps=max_steps)  # the whole study
    planned = [PlannedRun(run_id(s.index), s.index, s.config, s.meta) for s in sampled]
    configs = {p.run_id: p.run_config() for p in planned}
    memory = memory_budget(SweepOptions(), os.cpu_count() or 1)
    units = group_units(planned, list(configs.values()), max_size, memory, by_width, by_steps)
    step_cost, speedup = {}, {}
    families = {"mlp": "er", "rnn": "3rl", "tx": "er-tx"}
    if "er-tx" not in by_width_rates or ("er-tx", 8) not in rates:
        families["tx"] = "3rl"  # measurements from before ER-TX was measured
    for family, method in families.items():
        widths = sorted(by_width_rates[method])
        flops = [update_flops(method, 8, (h, h), 128, 8) for h in widths]
        c1, c0 = np.polyfit(flops, [1 / by_width_rates[method][h] for h in widths], 1)
        c0, c1 = max(c0, 0.0), max(c1, 0.0)
        step_cost[family] = (c0, c1)
        alone = c0 + c1 * update_flops(method, 8)  # the fitted single run's step at hidden 64
        ratios = {k: rate * alone for k, rate in rates[(method, 8)].items()}
        sizes = population_sizes(ratios, MIN_POPULATION[family])
        speedup[family] = (np.log(sizes), np.array([ratios[k] for k in sizes]))
    total_seconds, padded, useful, longest = 0.0, 0.0, 0.0, 0.0
    family_seconds: dict[str, float] = defaultdict(float)
    by_size: dict[str, list[float]] = {name: [0.0, 0] for name, _ in SIZE_BUCKETS}
    # per method: projected seconds, populations, runs, runs in units too small to train as
    # populations (under MIN_POPULATION of the method's model family)
    by_method: dict[str, list[float]] = defaultdict(lambda: [0.0, 0, 0, 0])
    for unit in units:
        members = [configs[rid] for rid in unit.run_ids]
        first = members[0]
        family = model_family(first)
        hidden = max(c.model.hidden_sizes[0] for c in members)
        batch = max(c.sac.batch_size for c in members)
        history = max(c.model.history_length for c in members)  # TX windows are padded
        model = first.model
        # An update's matmul FLOPs are linear in the batch: count them once at batch 128, for
        # each model (methods of one model have the same update) and shape.
        key = (model.encoder, model.head, first.benchmark.dims, hidden, history)
        key += (model.tx_hidden_size, model.tx_heads)
        if key not in _UPDATE_FLOPS:
            extra = (
                {
                    "tx_hidden_size": model.tx_hidden_size,
                    "tx_heads": model.tx_heads,
                    "tx_dropout": 0.0,
                }
                if model.encoder == "tx"
                else {}
            )
            _UPDATE_FLOPS[key] = update_flops(
                first.method,
                first.benchmark.dims,
                (hidden, hidden),
                128,
                history,
                **extra,
            )
        c0, c1 = step_cost[family]
        member_step = c0 + c1 * _UPDATE_FLOPS[key] * batch / 128
        kind = task_kind(first)
        if task_slowdown is not None and kind is not None:
            tasks = max(c.benchmark.num_tasks for c in members)
            counts = sorted(task_slowdown[kind])
            factor = [task_slowdown[kind][t] for t in counts]
            member_step *= float(np.interp(np.log(tasks), np.log(counts), factor))
        k = len(members)
        if k >= MIN_POPULATION[family]:
            seconds = population_seconds(
                [c.total_steps for c in members],
                member_step,
                speedup[family],
                MIN_POPULATION[family],
            )
        else:  # trained one after another
            seconds = sum(c.total_steps for c in members) * member_step
        total_seconds += seconds
        family_seconds[family] += seconds
        bucket = next(name for name, low in SIZE_BUCKETS if k >= low)
        by_size[bucket][0] += seconds
        by_size[bucket][1] += k
        tally = by_method[first.method]
        tally[0] += seconds
        tally[1] += 1
        tally[2] += k
        tally[3] += k if k < MIN_POPULATION[family] else 0
        longest = max(longest, seconds)
        padded += k * hidden * batch
        useful += sum(c.model.hidden_sizes[0] * c.sac.batch_size for c in members)
    sizes = [len(u.run_ids) for u in units]
    return {
        "spec": spec,
        "runs": runs,
        "max_steps": max_steps,
        "populations": len(units),
        "mean_population_size": float(np.mean(sizes)),
        "share_of_runs_in_populations_of_8_or_more": float(
            sum(s for s in sizes if s >= 8) / sum(sizes)
        ),
        "padding_waste_hidden_x_batch": 1.0 - useful / padded,
        "projected_days": total_seconds / 86400,  # one core
        # The makespan on a cluster with a core for every population: its longest population.
        "longest_population_days": longest / 86400,
        "paper_days": 10260,
        "grouped_by_width": by_width,
        "grouped_by_total_steps": by_steps,
        "cost_model": "K * (c0 + c1 * padded FLOPs) / speedup(K) per lockstep step, K the "
        "members still training",
        "tx_costed_as": families["tx"],
        "tasks_costed": task_slowdown is not None,
        "days_by_family": {f: round(d / 86400, 1) for f, d in family_seconds.items()},
        # Where the days go by population size: days and share of the runs.
        "by_population_size": {
            name: {"days": round(seconds / 86400, 1), "share_of_runs": round(count / runs, 3)}
            for name, (seconds, count) in by_size.items()
        },
        # Where the days go: each method's share, its mean population size and the share of
        # its runs that train alone (in units under MIN_POPULATION of their family).
        "by_method": {
            method: {
                "days": round(seconds / 86400, 1),
                "mean_population_size": round(runs / units, 1),
                "share_of_runs_alone": round(alone / runs, 2),
            }
            for method, (seconds, units, runs, alone) in sorted(
                by_method.items(), key=lambda item: -item[1][0]
            )
        },
    }


def population_seconds(
    total_steps: list[int],
    member_step: float,
    speedup: tuple[np.ndarray, np.ndarray],
    least: int,
) -> float:
    """Seconds of a population whose members train ``total_steps`` each, at ``member_step``
    seconds a member-step alone: in lockstep, each finished member leaving the batch, so a
    stretch of the run with ``j`` members left costs ``j * member_step / speedup(j)`` a step
    (``speedup``: interpolated in log K between the sizes that train as populations); once
    fewer than ``least`` (the family's ``MIN_POPULATION``) are left, they go on alone, one
    after another (``Population(solo_below=...)``, as a sweep trains them): ``j *
    member_step``."""
    steps = [*sorted(total_steps, reverse=True), 0]
    seconds = 0.0
    for j in range(len(total_steps), 0, -1):
        stretch = steps[j - 1] - steps[j]
        gain = float(np.interp(np.log(j), *speedup)) if j >= least else 1.0
        seconds += stretch * j * member_step / gain
    return seconds


def population_sizes(rates: dict[int, float], least: int) -> list[int]:
    """The measured population sizes the projection interpolates the speed-up between: those
    of ``least`` members (the family's ``MIN_POPULATION``) or more, the sizes a sweep trains as
    populations. A population of one (about 0.25x a single run) never trains in a sweep, and
    interpolating from it misprices the small populations. Rates measured before the small
    sizes were (only 1, 8, 32, 128) keep the old interpolation, from K = 1, rather than
    charging every population under 8 at the rate of 8."""
    sizes = sorted(rates)
    if any(least <= k < 8 for k in sizes):
        return [k for k in sizes if k >= least]
    return sizes


def population_row(
    method: str,
    dims: int,
    size: int,
    rate: float,
    single: float,
    sb3: float,
    flops: float,
    peak: float,
    compiled: bool = False,
) -> dict[str, Any]:
    """A population's table row: its rate against the single run and SB3 of the same dims,
    and the update's matmul FLOP/s against the peak."""
    model = MODEL_NAMES[method]
    return {
        "model": f"{model}, compiled" if compiled else model,
        "method": method,
        "dims": dims,
        "K": size,
        **({"compiled": True} if compiled else {}),
        "member_steps_per_s": round(rate, 1),
        "adjacent_single_steps_per_s": round(single, 1),
        "x_tacrl_single": round(rate / single, 2),
        "x_sb3": round(rate / sb3, 2) if method == "er" else None,
        "update_gflops_per_s": round(rate * flops / 1e9, 2),
        "share_of_matmul_peak": round(rate * flops / peak, 3),
    }


def retime(method: str, source: Path, out: Path) -> None:
    """Re-time ``method``'s eager populations at dims 8 (each against the single run timed just
    before it, as :func:`main`; :data:`RETIME_ROUNDS` rounds, the median), its single-run row
    and its single runs across widths, keeping every other measurement of ``source`` (other
    methods, SB3, memory); the saved projection is dropped (``--study-from out`` makes it)."""
    saved = json.loads(source.read_text())
    steps = BURNIN + 300
    flops = update_flops(method, 8)
    sb3 = next(
        r["member_steps_per_s"] for r in saved["rows"] if r["method"] == "sb3" and r["dims"] == 8
    )
    old = [r for r in saved["rows"] if r["method"] == method and r["dims"] == 8]
    sizes = sorted(r["K"] for r in old if isinstance(r["K"], int) and not r.get("compiled"))
    if not sizes:
        raise SystemExit(f"--retime: {source} has no dims-8 populations of {method!r}")
    # Interleaved rounds, each size's population against the single run timed just before it;
    # per size the round of the median ratio (the machine drifts by up to 2x between minutes).
    rounds: dict[int, list[tuple[float, float]]] = defaultdict(list)
    singles = []
    by_width: dict[int, list[float]] = defaultdict(list)
    for _ in range(RETIME_ROUNDS):
        # The single runs across widths too, so that the projection's per-step cost of this
        # method and its population speed-ups are measured together.
        for h in WIDTHS:
            by_width[h].append(time_single(method, 8, steps, h))
        for size in sizes:
            single = time_single(method, 8, steps)
            singles.append(single)
            rate = time_population(method, 8, size, lockstep_steps(size, steps))
            rounds[size].append((rate / single, rate))
            print(f"{method} K {size}: {rate:.1f} member-steps/s, x{rate / single:.2f} its single")
    rows = []
    for size in sizes:
        ratio, rate = sorted(rounds[size])[len(rounds[size]) // 2]
        rows.append(
            population_row(method, 8, size, rate, rate / ratio, sb3, flops, saved["peak_flops"])
        )
    rows.append(
        {
            "model": MODEL_NAMES[method],
            "method": method,
            "dims": 8,
            "K": "single run",
            "member_steps_per_s": round(float(np.median(singles)), 1),
        }
    )
    kept = [
        r
        for r in saved["rows"]
        if not (r["method"] == method and r["dims"] == 8 and not r.get("compiled"))
    ]
    widths = {str(h): float(np.median(r)) for h, r in by_width.items()}
    saved.update(rows=kept + rows, study=None)
    saved["single_by_width"] = {**saved["single_by_width"], method: widths}
    write_json(out, saved)


def add_task_costs(source: Path, out: Path, kinds: Sequence[str]) -> None:
    """Measure :func:`time_task_slowdowns` of ``kinds`` into a copy of ``source``'s
    measurements (its other kinds' kept; the saved projection dropped: ``--study-from out``
    makes it)."""
    unknown = sorted(set(kinds) - set(TASK_KINDS))
    if unknown:
        raise SystemExit(
            f"--task-costs: unknown kind {unknown[0]!r} (valid: {', '.join(TASK_KINDS)})"
        )
    saved = json.loads(source.read_text())
    slowdowns = {**saved.get("task_slowdown", {}), **time_task_slowdowns(kinds=kinds)}
    saved.update(task_slowdown=slowdowns, study=None)
    write_json(out, saved)


def against_sb3(rounds: int, size: int = 32) -> None:
    """Print ``rounds`` interleaved rounds of SB3, the ER single run and an ER population of
    ``size`` (dims 8, each timed right after the other), each round's ratios and their
    medians: the issue's K = 32 comparison without the rest of the tables."""
    steps = BURNIN + 300
    ratios: list[tuple[float, float]] = []
    for r in range(rounds):
        sb3 = time_sb3(8, steps)
        single = time_single("er", 8, steps)
        rate = time_population("er", 8, size, steps)
        ratios.append((rate / sb3, rate / single))
        print(
            f"round {r + 1}: SB3 {sb3:.1f}, single run {single:.1f}, population of {size} "
            f"{rate:.1f} member-steps/s: {rate / sb3:.2f}x SB3, {rate / single:.2f}x the single "
            "run",
            flush=True,
        )
    x_sb3, x_single = (float(np.median(column)) for column in zip(*ratios, strict=True))
    print(f"median: {x_sb3:.2f}x SB3, {x_single:.2f}x the single run")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, for a smoke run")
    parser.add_argument("--out", type=Path, help="write the results as JSON here")
    parser.add_argument(
        "--study-from",
        type=Path,
        help="only project the study, from the measurements of an earlier --out JSON",
    )
    parser.add_argument(
        "--study-spec", default="paper-synthetic", help="the sweep spec to project (--study-from)"
    )
    parser.add_argument(
        "--study-runs", type=int, default=82_160, help="runs to project (--study-from)"
    )
    parser.add_argument("--study-max-steps", type=int, help="step cap, as tacrl sweep's")
    parser.add_argument(
        "--retime",
        metavar="METHOD",
        help="only re-time METHOD's dims-8 rows of the --rows-from JSON (the rest kept), to --out",
    )
    parser.add_argument(
        "--task-costs",
        nargs="?",
        const=",".join(TASK_KINDS),
        metavar="KINDS",
        help="only time how populations slow with their number of tasks (TaskID, MH, TAMH; "
        f"KINDS: some of {','.join(TASK_KINDS)}, default all), into a copy of the --rows-from "
        "JSON, to --out",
    )
    parser.add_argument(
        "--rows-from", type=Path, help="the earlier --out JSON (--retime, --task-costs)"
    )
    parser.add_argument(
        "--against-sb3",
        type=int,
        metavar="ROUNDS",
        help="only ROUNDS interleaved rounds of SB3, the ER single run and ER's population of 32",
    )
    args = parser.parse_args()
    if args.against_sb3 is not None:
        if args.against_sb3 < 1:
            parser.error(f"--against-sb3: must be >= 1 round, got {args.against_sb3}")
        against_sb3(args.against_sb3)
        return
    if args.retime or args.task_costs:
        if args.rows_from is None or args.out is None:
            parser.error("--retime and --task-costs need --rows-from and --out")
        if args.retime:
            retime(args.retime, args.rows_from, args.out)
        else:
            add_task_costs(args.rows_from, args.out, args.task_costs.split(","))
        return
    if args.study_from:
        saved = json.loads(args.study_from.read_text())
        rates: dict[tuple[str, int], dict[int, float]] = defaultdict(dict)
        for row in saved["rows"]:
            if isinstance(row["K"], int) and not row.get("compiled"):  # the eager default's
                rates[(row["method"], row["dims"])][row["K"]] = row["member_steps_per_s"]
        widths = {m: {int(h): r for h, r in v.items()} for m, v in saved["single_by_width"].items()}
        slowdowns = saved.get("task_slowdown")
        if slowdowns is not None:  # JSON keys are strings
            slowdowns = {kind: {int(t): x for t, x in v.items()} for kind, v in slowdowns.items()}
        for by_width, by_steps in GROUPINGS:
            study = project_study(
                rates,
                widths,
                args.study_runs,
                32,
                0,
                by_width,
                args.study_spec,
                args.study_max_steps,
                by_steps,
                slowdowns,
            )
            print(json.dumps(study, indent=2))
        return
    sizes = (1, 8) if args.quick else (1, 8, 32, 128)
    # At dims 8 (the projection's): the small populations most of the study's units are.
    small_sizes = (3,) if args.quick else (2, 3, 4, 6)
    steps = BURNIN + (40 if args.quick else 300)
    dims_list = (8,) if args.quick else (8, 32)

    peak = matmul_peak()
    rows: list[dict[str, Any]] = []
    rates: dict[tuple[str, int], dict[int, float]] = defaultdict(dict)
    for dims in dims_list:
        sb3 = time_sb3(dims, steps)
        for method in ("er", "3rl", "er-tx") if dims == 8 else ("er", "3rl"):
            flops = update_flops(method, dims)
            swept = sorted({*sizes, *(small_sizes if dims == 8 else ())})
            singles = []
            for size in swept if method != "er-tx" else [k for k in swept if k <= 32]:
                # Each population against the single run timed just before it: this shared
                # machine drifts by up to 1.6x within minutes (twelfth session), a single run
                # takes seconds, and the ratio is the table's speed-up.
                single = time_single(method, dims, steps)
                singles.append(single)
                n = lockstep_steps(size, steps)
                rate = time_population(method, dims, size, n)
                rates[(method, dims)][size] = rate
                rows.append(population_row(method, dims, size, rate, single, sb3, flops, peak))
            single = float(np.median(singles))
            rows.append(
                {
                    "model": MODEL_NAMES[method],
                    "method": method,
                    "dims": dims,
                    "K": "single run",
                    "member_steps_per_s": round(single, 1),
                }
            )
            # sac.compile: the population's vmap(grad(loss)) compiled (3RL's with the
            # written-out GRU); against the same eager single run.
            for size in {"er": (8, 32, 128), "3rl": (32,)}.get(method, ()):
                if size not in sizes:
                    continue
                n = lockstep_steps(size, steps)
                rate = time_population(method, dims, size, n + COMPILE_STEPS, compiled=True)
                rows.append(
                    population_row(method, dims, size, rate, single, sb3, flops, peak, True)
                )
        rows.append(
            {
                "model": "MLP",
                "method": "sb3",
                "dims": dims,
                "K": "SB3 single run",
                "member_steps_per_s": round(sb3, 1),
            }
        )

    memory = {
        f"{method} dims 32 buffer 1e5": member_bytes(method, 32, 100_000)
        for method in ("finetuning", "er")
    }
    # Single runs across widths: the per-step cost of small networks (the study's cost model).
    # The median of interleaved rounds: the machine drifts between minutes.
    rounds: dict[str, dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
    for _ in range(1 if args.quick else WIDTH_ROUNDS):
        for method in ("er", "3rl", "er-tx"):
            for h in WIDTHS:
                rounds[method][h].append(time_single(method, 8, steps, h))
    widths = {m: {h: float(np.median(r)) for h, r in by_h.items()} for m, by_h in rounds.items()}
    slowdowns = time_task_slowdowns(args.quick)
    study = (
        None
        if args.quick
        else [
            project_study(rates, widths, 82_160, 32, 0, w, by_steps=t, task_slowdown=slowdowns)
            for w, t in GROUPINGS
        ]
    )

    print(f"sgemm peak (1 thread, 1024^3): {peak / 1e9:.1f} GFLOP/s")
    header = (
        "model",
        "dims",
        "K",
        "member_steps_per_s",
        "x_tacrl_single",
        "x_sb3",
        "update_gflops_per_s",
        "share_of_matmul_peak",
    )
    print(" | ".join(header))
    for row in rows:
        print(" | ".join("" if row.get(h) is None else str(row.get(h)) for h in header))
    for name, sizes_bytes in memory.items():
        total = sizes_bytes["total"]
        print(
            f"memory per member, {name}: {total / 2**20:.1f} MiB "
            f"(agent {sizes_bytes['agent'] / 2**20:.2f} MiB); 128 members: "
            f"{128 * total / 2**30:.2f} GiB"
        )
    if study is not None:
        print("paper's synthetic study:", json.dumps(study, indent=2))
    if args.out:
        write_json(
            args.out,
            {
                "peak_flops": peak,
                "rows": rows,
                "memory": memory,
                "single_by_width": widths,
                "task_slowdown": slowdowns,
                "study": study,
            },
        )


if __name__ == "__main__":
    main()
