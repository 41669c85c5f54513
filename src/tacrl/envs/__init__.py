"""Benchmarks for tacrl: task sequences of standardized gymnasium envs.

Importing this package registers ``tacrl/QuadraticOptimization-v0`` with gymnasium.
"""

from tacrl.envs.base import Benchmark, TaskSpec, to_standard_spaces
from tacrl.envs.gym_tasks import make_gym_benchmark
from tacrl.envs.quadratic import (
    MAX_RAW_REWARD,
    QuadraticOptimizationEnv,
    QuadraticTask,
    make_quadratic_benchmark,
    register_quadratic_env,
    sample_quadratic_tasks,
)

register_quadratic_env()

__all__ = [
    "MAX_RAW_REWARD",
    "Benchmark",
    "QuadraticOptimizationEnv",
    "QuadraticTask",
    "TaskSpec",
    "make_gym_benchmark",
    "make_quadratic_benchmark",
    "sample_quadratic_tasks",
    "to_standard_spaces",
]
