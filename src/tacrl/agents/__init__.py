"""Agents: Soft Actor-Critic over any model of :mod:`tacrl.models`."""

from tacrl.agents.sac import SAC

__all__ = ["SAC"]
