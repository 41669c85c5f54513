"""Build the benchmark named by a :class:`~tacrl.config.BenchmarkConfig`."""

from __future__ import annotations

from tacrl.config import BenchmarkConfig
from tacrl.envs.base import Benchmark
from tacrl.envs.gym_tasks import make_gym_benchmark
from tacrl.envs.metaworld import BENCHMARK_NAMES as METAWORLD_BENCHMARKS
from tacrl.envs.metaworld import make_metaworld_benchmark
from tacrl.envs.quadratic import make_quadratic_benchmark


def make_benchmark(config: BenchmarkConfig) -> Benchmark:
    """The task sequence of ``config``: quadratic, gym, or a Meta-World benchmark."""
    if config.name == "quadratic":
        return make_quadratic_benchmark(
            config.num_tasks, config.dims, config.task_seed, config.episode_length or 100
        )
    if config.name == "gym":
        return make_gym_benchmark(config.env_ids, config.episode_length)
    if config.name in METAWORLD_BENCHMARKS:
        return make_metaworld_benchmark(
            config.name, config.env_ids or None, config.episode_length, config.task_seed
        )
    raise ValueError(f"benchmark.name: unknown benchmark {config.name!r}")
