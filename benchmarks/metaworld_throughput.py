"""Meta-World throughput of tacrl with the paper's hyperparameters, and the cost of evaluation.

Measures, on the device given (``--device cpu`` or ``cuda``):

1. training steps/s (one env step + one SAC update per step) of ``er``, ``er-mh`` and ``3rl`` (and
   on the CPU 3RL with the written-out GRU) with the ``paper-metaworld`` preset (hidden [400, 400],
   batch 1028, history 15) on the first CW10 tasks, timed after the warm-up/burn-in in
   interleaved blocks, so that the ratios between them are measured under the same conditions;
2. the wall time of one full evaluation of all tasks (``eval.episodes`` per task) with the
   lockstep evaluator (one policy forward pass per step for every episode of every task) against
   the same episodes run one at a time (one forward pass per env step), in the same process;

and prints the expected wall time of a full CW10 / CW20 / MW20 / MT10 run from those figures.

    .venv/bin/python benchmarks/metaworld_throughput.py --device cpu --steps 300
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from tacrl.config import RunConfig
from tacrl.evaluation import Evaluator
from tacrl.presets import apply_preset
from tacrl.registry import resolve
from tacrl.runner import Runner

FULL_RUNS = {  # benchmark: (tasks, steps per task, episode length)
    "cw10": (10, 1_000_000, 200),
    "cw20": (20, 1_000_000, 200),
    "mw20": (20, 500_000, 500),
    "mt10": (10, 2_000_000, 500),
}


def _config(
    method: str, steps: int, device: str, threads: int, gru_kernel: str = "auto"
) -> RunConfig:
    base = {
        "method": method,
        "device": device,
        "torch_threads": threads,
        "total_steps": 2 * steps,
        "benchmark": {"name": "metaworld", "env_ids": ["hammer", "push-wall"]},
        "eval": {"every": 10**9},
    }
    data = apply_preset("paper-metaworld", base, num_tasks=10)
    # Time the update phase: learning starts right away instead of after 10k random steps.
    data["sac"].update(warmup_steps=50, burnin_steps=50)
    data["eval"]["episodes"] = 1
    data["model"]["gru_kernel"] = gru_kernel
    return RunConfig.from_dict(data)


def training_steps_per_s(
    variants: dict[str, tuple[str, str]], steps: int, device: str, threads: int, rounds: int = 5
) -> dict[str, float]:
    """Training steps/s of each variant (name: (method, model.gru_kernel)), timed after 100
    untimed steps (past warm-up and burn-in, caches warm), all variants built first and timed
    in ``rounds`` interleaved blocks of ``steps / rounds`` steps: a machine whose speed drifts
    (this project's VMs move by 10-15% between minutes) slows every variant alike, so the
    ratios between them hold."""
    runners = {
        name: Runner(_config(method, steps, device, threads, kernel), progress=False)
        for name, (method, kernel) in variants.items()
    }
    for runner in runners.values():
        for _ in range(100):
            runner.train_step()
            runner.step += 1
    seconds = dict.fromkeys(runners, 0.0)
    done = dict.fromkeys(runners, 0)
    for block in range(rounds):
        for name, runner in runners.items():
            n = steps * (block + 1) // rounds - steps * block // rounds
            start = time.perf_counter()
            for _ in range(n):
                runner.train_step()
                runner.step += 1
            if runner.device.type == "cuda":
                torch.cuda.synchronize()
            seconds[name] += time.perf_counter() - start
            done[name] += n
    return {name: done[name] / seconds[name] for name in runners}


def gradient_conflict_seconds(method: str, device: str, threads: int) -> float:
    """Seconds of one gradient-conflict computation (per-sample gradients of a whole batch,
    ``tacrl.diagnostics.gradient_std``), which a run does every ``diagnostics_every`` steps
    (default 500); the first call of a process, which imports ``torch._dynamo``, is not timed."""
    from tacrl.diagnostics import gradient_std

    runner = Runner(_config(method, 10, device, threads), progress=False)
    for _ in range(60):
        runner.train_step()
        runner.step += 1
    agent = runner.strategy.agent
    batch = runner.strategy.sample_batch(runner.config.sac.batch_size)
    gradient_std(agent, batch)
    start = time.perf_counter()
    values = gradient_std(agent, batch)
    float(values["critic_grad_std"])  # wait for the device
    return time.perf_counter() - start


def evaluation_seconds(
    device: str, threads: int, episodes: int, episode_length: int
) -> tuple[float, float, int]:
    """(lockstep seconds, one-env-at-a-time seconds, env steps) for one evaluation of CW10."""
    data = _config("3rl", 10, device, threads).to_dict()
    data["benchmark"] = {"name": "cw10", "episode_length": episode_length}
    data["total_steps"] = 10
    runner = Runner(resolve(RunConfig.from_dict(data)), progress=False)
    agent = runner.strategy.agent
    lockstep = Evaluator(runner.benchmark, episodes, seed=0, device=runner.device)
    start = time.perf_counter()
    lockstep.evaluate(lambda task: agent)
    t_lockstep = time.perf_counter() - start
    single = Evaluator(runner.benchmark, episodes, seed=0, device=runner.device)
    start = time.perf_counter()
    for i in range(len(single.envs)):
        single._run(agent, [i])
    t_single = time.perf_counter() - start
    env_steps = len(single.envs) * runner.benchmark.tasks[0].max_episode_steps
    return t_lockstep, t_single, env_steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=300, help="timed training steps per method")
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--eval-episode-length", type=int, default=200)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    variants = {method: (method, "auto") for method in ("er", "er-mh", "3rl")}
    if args.device == "cpu":  # the fused GRU kernel is a CPU kernel; the A/B of its speed-up
        variants["3rl-python-gru"] = ("3rl", "python")
    measured = training_steps_per_s(variants, args.steps, args.device, args.threads)
    rates = {method: measured[method] for method in ("er", "er-mh", "3rl")}
    for method, rate in rates.items():
        print(f"{method:<6} training: {rate:7.1f} steps/s  ({args.device})", flush=True)
    print(f"3rl / er step time {rates['er'] / rates['3rl']:.2f}x", flush=True)
    if "3rl-python-gru" in measured:
        python_gru = measured["3rl-python-gru"]
        print(
            f"3rl with the written-out GRU (model.gru_kernel python): {python_gru:7.1f} steps/s; "
            f"fused kernel {rates['3rl'] / python_gru:.2f}x; 3rl / er step time "
            f"written-out GRU {rates['er'] / python_gru:.2f}x",
            flush=True,
        )
    every = RunConfig().diagnostics_every
    conflict = {}
    for method in rates:
        conflict[method] = gradient_conflict_seconds(method, args.device, args.threads)
        share = conflict[method] / (every / rates[method])
        print(
            f"{method:<6} gradient conflict: {conflict[method]:6.1f} s per computation, "
            f"+{share:.0%} of training at one per {every} steps (--diagnostics-every 0: none)",
            flush=True,
        )
    t_lock, t_single, env_steps = evaluation_seconds(
        args.device, args.threads, args.eval_episodes, args.eval_episode_length
    )
    print(
        f"CW10 evaluation ({env_steps} env steps): lockstep {t_lock:.1f} s, "
        f"one env at a time {t_single:.1f} s, ratio {t_single / t_lock:.2f}x"
    )
    eval_per_step = t_lock / env_steps
    print(
        "\nexpected wall time of a full run (training + evaluation every 10k steps; "
        f"with the default diagnostics every {every} steps / without):"
    )
    for bench, (tasks, per_task, horizon) in FULL_RUNS.items():
        total = tasks * per_task
        eval_s = (total / 10_000) * tasks * args.eval_episodes * horizon * eval_per_step
        for method, rate in rates.items():
            without = (total / rate + eval_s) / 86_400
            with_diagnostics = without + total / every * conflict[method] / 86_400
            print(f"  {bench:<5} {method:<6} {with_diagnostics:8.1f} / {without:6.1f} days")
    versions = f"numpy {np.__version__}, torch {torch.__version__}"
    print(f"\n(numbers from {args.steps} timed steps; {versions})")


if __name__ == "__main__":
    main()
