"""Analyses of many runs: one table of runs, robust aggregates, correlations, the report.

* :func:`load_runs`: every run directory under the given paths as one pandas table.
* :mod:`tacrl.analysis.stats`: IQM, top-10% mean, stratified-bootstrap intervals, probability of
  improvement, performance profiles (rliable's definitions) and the paper's standardisation.
* :func:`spearman_matrix`: Spearman correlations with p-values between attributes and metrics.
* :func:`write_report`: figures, tables and an ``index.html`` (``tacrl report``).
"""

from tacrl.analysis.correlation import CorrelationMatrix, spearman_matrix
from tacrl.analysis.loading import find_run_dirs, load_curves, load_runs, load_training
from tacrl.analysis.report import Report, write_report
from tacrl.analysis.stats import (
    Interval,
    iqm,
    performance_profile,
    probability_of_improvement,
    probability_of_improvement_ci,
    standardise,
    stratified_bootstrap_ci,
    top_fraction_mean,
)

__all__ = [
    "CorrelationMatrix",
    "Interval",
    "Report",
    "find_run_dirs",
    "iqm",
    "load_curves",
    "load_runs",
    "load_training",
    "performance_profile",
    "probability_of_improvement",
    "probability_of_improvement_ci",
    "spearman_matrix",
    "standardise",
    "stratified_bootstrap_ci",
    "top_fraction_mean",
    "write_report",
]
