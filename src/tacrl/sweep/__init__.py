"""Sweeps: the paper's random search, run as populations on this machine or on Ray.

:mod:`tacrl.sweep.spec` parses sweep specs and samples configurations,
:mod:`tacrl.sweep.plan` keeps a sweep's manifest and run states on disk and groups runs into
populations, :mod:`tacrl.sweep.worker` trains one population, :mod:`tacrl.sweep.execute`
drives a sweep (local processes; :mod:`tacrl.sweep.ray_backend` for Ray), and
:mod:`tacrl.sweep.results` writes its results tables. ``docs/sweeps.md`` is the guide.
"""

from tacrl.sweep.execute import SweepOptions, SweepOutcome, run_sweep, start_sweep
from tacrl.sweep.plan import Manifest, group_units
from tacrl.sweep.results import collect_results, write_results
from tacrl.sweep.spec import SampledRun, SweepSpec, builtin_specs, load_spec

__all__ = [
    "Manifest",
    "SampledRun",
    "SweepOptions",
    "SweepOutcome",
    "SweepSpec",
    "builtin_specs",
    "collect_results",
    "group_units",
    "load_spec",
    "run_sweep",
    "start_sweep",
    "write_results",
]
