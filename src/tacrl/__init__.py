"""tacrl: task-agnostic continual reinforcement learning."""

__version__ = "0.1.0"
