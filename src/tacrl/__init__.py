"""tacrl: task-agnostic continual reinforcement learning.

Importing ``tacrl`` registers the gymnasium env ``tacrl/QuadraticOptimization-v0``, as env
packages do: ``import tacrl; gymnasium.make("tacrl/QuadraticOptimization-v0")``.
"""

__version__ = "0.3.0"

from tacrl import envs as _envs  # registers the env (after __version__ on purpose)

del _envs
