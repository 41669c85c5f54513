"""Sweeps: many runs planned from one spec (:mod:`tacrl.sweep.spec`)."""

from tacrl.sweep.spec import SampledRun, SweepSpec, builtin_specs, load_spec

__all__ = ["SampledRun", "SweepSpec", "builtin_specs", "load_spec"]
