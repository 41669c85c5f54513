"""Networks of the agent: context encoders, trunks and heads, composed into actor and critic."""

from tacrl.models.history import RollingHistory, make_tuples, tuple_dim
from tacrl.models.networks import Actor, ModelSpec, TwinCritic, build_actor_critic

__all__ = [
    "Actor",
    "ModelSpec",
    "RollingHistory",
    "TwinCritic",
    "build_actor_critic",
    "make_tuples",
    "tuple_dim",
]
