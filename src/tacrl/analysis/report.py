"""``tacrl report``: figures (PNG), tables (CSV) and an ``index.html`` from any set of runs.

Each section is drawn only when the runs allow it; what was left out, and why, is listed in the
HTML, in ``report.json`` and by the command line. Sections:

* **Runs**: the whole table of :func:`tacrl.analysis.loading.load_runs` (``runs.csv``).
* **Learning curves**: per setting, global and per-task return (success where the benchmark
  reports it) over steps, mean ± 2 standard errors over runs per method, task switches marked.
* **Method comparison**: IQM and top-10% mean with stratified-bootstrap intervals, probability of
  improvement, performance profiles (:mod:`tacrl.analysis.stats`). On raw scores when the runs
  share one setting, on standardised scores (z-scores within each setting) when they span several.
* **Synthetic study**: IQM and top-10% of the standardised score against timesteps, dims and
  number of tasks, for each of these the quadratic runs span several values of.
* **CL vs MTL**: each continual replay method (``er``/``er-ta`` strategies) against the
  multi-task run with the same model.
* **Correlations**: Spearman matrices between method attributes and standardised metrics.
* **Gradient conflict and Q stability**, **Parameter-movement entropy**: from ``train.csv``
  columns ``actor_grad_std``/``critic_grad_std`` and ``actor_param_entropy``/
  ``critic_param_entropy`` when the runs record them.
* **Continual World metrics**: average performance, forgetting (and forward transfer against an
  Independent run with success rates) of every continual run, via :mod:`tacrl.metrics`.

Everything is written atomically; the output directory must be new, empty or an earlier report
(``report.json``), whose files this one replaces.
"""

from __future__ import annotations

import html
import io
import itertools
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from tacrl.analysis import figures
from tacrl.analysis.correlation import spearman_matrix
from tacrl.analysis.loading import ATTRIBUTES, load_curves, load_runs, load_training, strata
from tacrl.analysis.representations import (
    collect_contexts,
    plot_representations,
    principal_components,
)
from tacrl.analysis.stats import (
    STATISTICS,
    performance_profile,
    probability_of_improvement_ci,
    standardise,
    stratified_bootstrap_ci,
)
from tacrl.config import RunConfig
from tacrl.errors import ConfigError, RunDirectoryError
from tacrl.io import atomic_write_text
from tacrl.metrics import continual_world_metrics
from tacrl.runner import SNAPSHOT_DIR

MANIFEST = "report.json"
MAX_CURVE_SETTINGS = 8
MAX_REPRESENTATION_RUNS = 3  # runs whose snapshots the report analyses (each replays episodes)
SYNTHETIC_VARIABLES = (("total_steps", "timesteps"), ("dims", "dims"), ("num_tasks", "tasks"))
GRADIENT_COLUMNS = ("train_tail.actor_grad_std", "train_tail.critic_grad_std")
ENTROPY_COLUMNS = ("actor_param_entropy", "critic_param_entropy")
CL_REPLAY_STRATEGIES = ("er", "er-ta")


@dataclass
class Item:
    """A figure (PNG) or table (CSV) of the report and the caption saying what it shows."""

    kind: str
    file: str
    caption: str
    table: pd.DataFrame | None = None  # shown inline in the HTML when small


@dataclass
class Section:
    title: str
    items: list[Item] = field(default_factory=list)


@dataclass
class Report:
    """What :func:`write_report` wrote: sections, skipped parts (``(what, why)``), paths."""

    out_dir: Path
    sections: list[Section]
    skipped: list[tuple[str, str]]
    num_runs: int

    @property
    def index(self) -> Path:
        return self.out_dir / "index.html"

    @property
    def files(self) -> list[str]:
        return [item.file for section in self.sections for item in section.items]


class _Builder:
    """Computes the sections one by one into ``out_dir``."""

    def __init__(self, runs: pd.DataFrame, out_dir: Path, reps: int, seed: int) -> None:
        self.out_dir = out_dir
        self.reps, self.seed = reps, seed
        self.all_runs = runs
        self.sections: list[Section] = []
        self.skipped: list[tuple[str, str]] = []
        final = runs.get("final_global_return", pd.Series(np.nan, index=runs.index))
        finite = pd.to_numeric(final, errors="coerce").notna()
        usable = (runs["status"] == "completed") & finite
        for _, row in runs[~usable].iterrows():
            why = (
                f"status '{row['status']}'"
                if row["status"] != "completed"
                else "no final global return in summary.json"
            )
            self.skip(f"run {row['run']}", f"{why}: left out of every summary")
        self.runs = runs[usable].reset_index(drop=True)
        self.metric = "final_global_return"
        if "final_global_success" in self.runs and self.runs["final_global_success"].notna().all():
            self.metric = "final_global_success"
        self.metrics = [self.metric, self.metric.replace("global", "current")]
        self.metrics = [m for m in self.metrics if m in self.runs]
        self.settings = sorted(self.runs["setting"].unique()) if len(self.runs) else []
        standardised = standardise(self.runs, self._standardised_columns(), ["setting"])
        for column in standardised:
            self.runs[f"z.{column}"] = standardised[column]

    def _standardised_columns(self) -> list[str]:
        extra = [c for c in GRADIENT_COLUMNS if c in self.runs]
        return [*self.metrics, *extra]

    # --- plumbing ------------------------------------------------------------------------------

    def skip(self, what: str, why: str) -> None:
        self.skipped.append((what, why))

    def section(self, title: str) -> Section:
        section = Section(title)
        self.sections.append(section)
        return section

    def table(self, section: Section, name: str, frame: pd.DataFrame, caption: str) -> None:
        buffer = io.StringIO()
        frame.to_csv(buffer, index=False)
        atomic_write_text(self.out_dir / name, buffer.getvalue())
        inline = frame if len(frame) <= 24 and len(frame.columns) <= 14 else None
        section.items.append(Item("table", name, caption, inline))

    def figure(self, section: Section, name: str, caption: str) -> Path:
        section.items.append(Item("figure", name, caption))
        return self.out_dir / name

    @property
    def several_settings(self) -> bool:
        return len(self.settings) > 1

    def score_column(self, metric: str) -> tuple[str, str, str]:
        """The column compared across methods, its name in captions and on an axis: raw within
        one setting, standardised across several."""
        label = metric.replace("_", " ")
        if self.several_settings:
            caption = f"standardised {label} (z-score within each setting)"
            return f"z.{metric}", caption, f"z-score of {label}"
        return metric, label, label

    # --- sections ------------------------------------------------------------------------------

    def runs_section(self) -> None:
        section = self.section("Runs")
        standardised = [c for c in self.runs if c.startswith("z.")]
        table = self.all_runs.merge(self.runs[["run", *standardised]], on="run", how="left")
        self.table(
            section,
            "runs.csv",
            table,
            f"All {len(self.all_runs)} runs, one row each: the summary.json fields, the flattened "
            "configuration (config.*), the last evaluation (final_eval.*), the mean of the last "
            "10% of train.csv (train_tail.*), the method attributes, the setting, and the "
            "scores standardised within each setting (z.*; completed runs only).",
        )
        if self.runs.empty:
            return
        grouped = self.runs.groupby(["setting", "method"], sort=False)
        overview = grouped.size().rename("runs").reset_index()
        for metric in self.metrics:
            stats = grouped[metric].agg(["mean", "sem", "median"]).reset_index(drop=True)
            for name in stats:
                overview[f"{metric}_{name}"] = stats[name].to_numpy()
        self.table(
            section,
            "methods.csv",
            overview,
            "Per setting and method: the number of completed runs and the mean, standard error "
            "and median over them of the final global and current scores.",
        )

    def curves_section(self) -> None:
        section = self.section("Learning curves")
        curves = load_curves(self.runs)
        if curves.empty:
            self.skip("learning curves", "no run has an evaluation in metrics.csv")
            return
        for k, setting in enumerate(self.settings):
            if k == MAX_CURVE_SETTINGS:
                self.skip(
                    f"learning curves of {len(self.settings) - k} more settings",
                    f"at most {MAX_CURVE_SETTINGS} settings are drawn",
                )
                break
            mine = curves[curves["setting"] == setting].dropna(axis=1, how="all")
            kind = "success" if "global_success" in mine else "return"
            tasks = sorted(
                (c for c in mine if c.startswith(f"{kind}_task_")),
                key=lambda c: int(c.rsplit("_", 1)[1]),
            )
            boundaries = self._boundaries(setting)
            columns = [f"global_{kind}", *tasks]
            titles = [f"global {kind} (mean over tasks)"] + [
                f"task {c.rsplit('_', 1)[1]}" for c in tasks
            ]
            name = f"curves_{k}.png"
            figures.plot_curves_by_method(
                mine, columns, titles, boundaries, self.out_dir / name, setting, kind
            )
            counts = mine.groupby("method")["run"].nunique()
            runs_text = ", ".join(f"{m}: {n}" for m, n in counts.items())
            switch = (
                "Dotted lines: task switches of the continual runs."
                if len(boundaries) > 1
                else "No task switch: multi-task runs only, or a single task."
            )
            self.figure(
                section,
                name,
                f"{setting}. Global {kind} (first panel: the mean over all tasks of the "
                f"sequence) and the {kind} on each task, at every evaluation; line: mean over "
                f"runs, band: ± 2 standard errors (runs per method: {runs_text}). {switch}",
            )

    def _boundaries(self, setting: str) -> list[int]:
        continual = self.runs[(self.runs["setting"] == setting) & (self.runs["MTL"] == 0)]
        for text in continual.get("task_boundaries", pd.Series(dtype=object)):
            if isinstance(text, str) and text:
                return [int(b) for b in text.split(",")]
        return []

    def comparison_section(self) -> None:
        section = self.section("Method comparison")
        methods = list(dict.fromkeys(self.runs["method"]))
        if not methods:
            self.skip("method comparison", "no completed run")
            return
        rows = []
        for metric in self.metrics:
            for column in (metric, f"z.{metric}"):
                per_method = strata(self.runs, column)
                for method, name in itertools.product(methods, STATISTICS):
                    interval = self._interval(per_method[method], name)
                    rows.append(
                        {
                            "metric": column,
                            "method": method,
                            "statistic": name,
                            "runs": sum(len(s) for s in per_method[method]),
                            **interval,
                        }
                    )
        aggregates = pd.DataFrame(rows)
        self.table(
            section,
            "aggregates.csv",
            aggregates,
            f"Per metric (z.*: standardised within each setting) and method: IQM, mean of the top "
            f"10% and mean over runs, with {self.reps}-replicate stratified-bootstrap 95% "
            "percentile intervals (runs resampled within each setting).",
        )
        score, label, axis = self.score_column(self.metric)
        chosen = aggregates[aggregates["metric"] == score]
        figures.plot_intervals(
            chosen,
            [("iqm", "IQM"), ("top10_mean", "mean of the top 10%")],
            self.figure(
                section,
                "aggregates.png",
                f"IQM (robustness: the mean of the middle 50% of runs) and mean of the top 10% "
                f"of runs (maximal performance) of the {label}, per method; bar: 95% "
                f"stratified-bootstrap interval, black tick: the estimate. "
                + self._runs_note(methods),
            ),
            axis,
        )
        self._improvement(section, methods, score, label)
        self._profiles(section, methods, score, label, axis)

    def _runs_note(self, methods: Sequence[str]) -> str:
        counts = self.runs.groupby("method", sort=False).size()
        note = "Runs: " + ", ".join(f"{m} {counts[m]}" for m in methods) + "."
        if counts.min() < 4:
            note += (
                " With fewer than 4 runs the IQM trims nothing (it drops floor(n/4) from each "
                "end) and is the plain mean; with fewer than 10 the top 10% is the best run."
            )
        return note

    def _interval(self, values: list[np.ndarray], statistic: str) -> dict[str, float]:
        if not any(len(v) for v in values):
            return {"estimate": math.nan, "low": math.nan, "high": math.nan}
        interval = stratified_bootstrap_ci(
            values, STATISTICS[statistic], reps=self.reps, seed=self.seed
        )
        return {"estimate": interval.estimate, "low": interval.low, "high": interval.high}

    def _improvement(self, section: Section, methods: list[str], score: str, label: str) -> None:
        if len(methods) < 2:
            self.skip("probability of improvement", "needs at least two methods")
            return
        per_method = strata(self.runs, score)
        rows = []
        for x, y in itertools.combinations(methods, 2):
            try:
                interval = probability_of_improvement_ci(
                    per_method[x], per_method[y], reps=self.reps, seed=self.seed
                )
            except ValueError:
                self.skip(f"P({x} > {y})", "the two methods share no setting")
                continue
            rows.append(
                {
                    "x": x,
                    "y": y,
                    "estimate": interval.estimate,
                    "low": interval.low,
                    "high": interval.high,
                }
            )
        if not rows:
            return
        table = pd.DataFrame(rows)
        self.table(
            section,
            "probability_of_improvement.csv",
            table,
            f"P(X > Y) on the {label}: the probability that a run of X beats a run of Y "
            "(Mann-Whitney U / (n_X n_Y), ties counting half) in each setting, averaged over the "
            "settings both have runs in, with a 95% interval (X and Y resampled independently "
            "within each setting). P(Y > X) = 1 - P(X > Y).",
        )
        figures.plot_probability_of_improvement(
            table,
            self.figure(
                section,
                "probability_of_improvement.png",
                f"Probability of improvement of the first method of each pair over the second on "
                f"the {label}, with 95% bootstrap intervals; 0.5 (dashed) is no difference.",
            ),
        )

    def _profiles(
        self, section: Section, methods: list[str], score: str, label: str, axis: str
    ) -> None:
        values = self.runs[score].to_numpy(np.float64)
        values = values[np.isfinite(values)]
        if values.size < 2 or np.all(values == values[0]):
            self.skip("performance profiles", "needs at least two different scores")
            return
        margin = 0.05 * (values.max() - values.min())
        taus = np.linspace(values.min() - margin, values.max() + margin, 101)
        per_method = strata(self.runs, score)
        frames = []
        for method in methods:
            profile = performance_profile(per_method[method], taus, reps=self.reps, seed=self.seed)
            profile.insert(0, "method", method)
            frames.append(profile)
        profiles = pd.concat(frames, ignore_index=True)
        self.table(
            section,
            "performance_profiles.csv",
            profiles,
            f"Performance profiles on the {label}: for each threshold tau the fraction of a "
            "method's runs scoring above it, with 95% stratified-bootstrap intervals.",
        )
        figures.plot_performance_profiles(
            profiles,
            self.figure(
                section,
                "performance_profiles.png",
                f"Performance profiles: the fraction of runs whose {label} exceeds τ, per method "
                "(band: 95% stratified-bootstrap interval). A curve above another everywhere "
                "dominates it stochastically.",
            ),
            f"τ ({axis})",
        )

    def synthetic_section(self) -> None:
        section = self.section("Synthetic study")
        quadratic = self.runs[self.runs["benchmark"] == "quadratic"]
        if quadratic.empty:
            self.skip("synthetic study", "no quadratic run")
            return
        metric = f"z.{self.metric}"
        label = f"standardised {self.metric.replace('_', ' ')}"
        axis = f"z-score of {self.metric.replace('_', ' ')}"
        for variable, name in SYNTHETIC_VARIABLES:
            values = sorted(quadratic[variable].unique())
            if len(values) < 2:
                self.skip(
                    f"synthetic study against {name}",
                    f"the quadratic runs span one value of {name} ({values[0]:,})",
                )
                continue
            rows = []
            for value in values:
                subset = quadratic[quadratic[variable] == value]
                per_method = strata(subset, metric)
                for method, statistic in itertools.product(per_method, ("iqm", "top10_mean")):
                    if any(len(v) for v in per_method[method]):
                        rows.append(
                            {
                                "method": method,
                                "value": value,
                                "statistic": statistic,
                                **self._interval(per_method[method], statistic),
                            }
                        )
            table = pd.DataFrame(rows)
            self.table(
                section,
                f"synthetic_{name}.csv",
                table,
                f"IQM and top-10% mean of the {label} per method and number of {name}, with "
                "95% stratified-bootstrap intervals (the other variables pooled as strata).",
            )
            figures.plot_against_variable(
                table,
                name,
                self.figure(
                    section,
                    f"synthetic_{name}.png",
                    f"The paper's synthetic-study plot against {name}: IQM (left, robustness) "
                    f"and mean of the top 10% (right, maximal performance) of the {label} per "
                    "method; error bars: 95% stratified-bootstrap intervals. Scores are "
                    "z-scores within each (timesteps, dims, tasks) setting, so they rank the "
                    "methods within a setting and do not compare difficulty across settings.",
                ),
                axis,
            )

    def cl_vs_mtl_section(self) -> None:
        section = self.section("CL vs MTL")
        runs = self.runs.assign(
            model=self.runs["config.model.encoder"].astype(str)
            + "/"
            + self.runs["config.model.head"].astype(str)
        )
        strategy = runs["strategy"]
        mtl_models = set(runs.loc[strategy == "mtl", "model"])
        cl_models = set(runs.loc[strategy.isin(CL_REPLAY_STRATEGIES), "model"])
        models = sorted(mtl_models & cl_models)
        if not models:
            why = (
                "needs a multi-task run (strategy mtl) and a continual replay run "
                "(strategy er or er-ta) with the same model"
            )
            self.skip("CL vs MTL", why)
            return
        metric, label, axis = self.score_column(self.metric)
        rows = []
        for model in models:
            mine = runs[runs["model"] == model]
            for kind, chosen in (
                ("CL", mine[mine["strategy"].isin(CL_REPLAY_STRATEGIES)]),
                ("MTL", mine[mine["strategy"] == "mtl"]),
            ):
                per_method = strata(chosen, metric)
                for method, values in per_method.items():
                    rows.append(
                        {
                            "model": model,
                            "method": method,
                            "setting_kind": kind,
                            "runs": sum(len(v) for v in values),
                            **self._interval(values, "iqm"),
                        }
                    )
        table = pd.DataFrame(rows)
        self.table(
            section,
            "cl_vs_mtl.csv",
            table,
            f"IQM of the {label} of each continual replay method and of the multi-task run "
            "with the same model (its soft upper bound), with 95% stratified-bootstrap "
            "intervals.",
        )
        figures.plot_cl_vs_mtl(
            table,
            self.figure(
                section,
                "cl_vs_mtl.png",
                f"Continual (solid) against multi-task (hatched) learning with the same model: "
                f"IQM of the {label}, error bars 95% bootstrap intervals. A continual method "
                "close to its multi-task analog suffers little from the non-stationarity.",
            ),
            f"IQM of {axis}",
        )

    def correlation_section(self) -> None:
        section = self.section("Correlations")
        if len(self.runs) < 3:
            self.skip("Spearman correlations", f"needs at least 3 runs, got {len(self.runs)}")
            return
        metrics = [f"z.{m}" for m in self.metrics]
        metrics += [f"z.{c}" for c in GRADIENT_COLUMNS]
        matrix = spearman_matrix(self.runs, [*ATTRIBUTES, *metrics])
        for column, why in matrix.dropped.items():
            self.skip(f"correlation column {column}", why)
        if len(matrix.rho) < 2:
            self.skip("Spearman correlations", "fewer than two columns vary across the runs")
            return
        rho = matrix.rho.reset_index(names="column")
        self.table(section, "spearman_rho.csv", rho, "Spearman ρ between every pair of columns.")
        p_value = matrix.p_value.reset_index(names="column")
        self.table(section, "spearman_p.csv", p_value, "Two-sided p-values of the ρ above.")
        figures.plot_correlation_matrix(
            matrix.rho,
            matrix.p_value,
            self.figure(
                section,
                "correlation.png",
                f"Spearman correlation matrix over {len(self.runs)} runs between the method "
                "attributes (ER, RNN, TX, TaskID, MH: 0/1; hidden size; number of parameters) "
                "and the metrics (z.*: standardised within each setting; gradient std: mean of "
                "the last 10% of training). * marks p < 0.05. Columns constant across these "
                "runs are left out (listed under Skipped).",
            ),
        )

    def conflict_section(self) -> None:
        section = self.section("Gradient conflict and Q stability")
        available = [c for c in GRADIENT_COLUMNS if c in self.runs]
        if not available:
            self.skip(
                "gradient conflict / Q stability scatter",
                "train.csv has no actor_grad_std or critic_grad_std column in these runs",
            )
            return
        if "q_mean_std_over_training" not in self.runs:
            self.skip("gradient conflict / Q stability scatter", "train.csv has no q_mean column")
            return
        score, label, axis = self.score_column(self.metric)
        columns = ["run", "method", score, *available, "q_mean_std_over_training"]
        table = self.runs[columns]
        notes = []
        for column in [*available, "q_mean_std_over_training"]:
            matrix = spearman_matrix(table, [column, score])
            if len(matrix.rho) == 2:
                rho, p = matrix.rho.iat[0, 1], matrix.p_value.iat[0, 1]
                name = column.removeprefix("train_tail.")
                notes.append(f"Spearman ρ({name}, score) = {rho:.2f} (p = {p:.2g})")
        self.table(
            section,
            "conflict_stability.csv",
            table,
            "Per run: the score, the gradient standard deviations (mean of the last 10% of "
            "train.csv) and the standard deviation of the mean Q-value over training.",
        )
        figures.plot_conflict_stability(
            table,
            available,
            score,
            self.figure(
                section,
                "conflict_stability.png",
                f"{label} against gradient conflict (standard deviation of per-sample gradients "
                "across the mini-batch, last 10% of training); marker size grows with the log of "
                "the Q-value instability (std of the mean Q over training). Transparent: runs; "
                "opaque: method means. " + ("; ".join(notes) + "." if notes else ""),
            ),
            axis,
        )

    def entropy_section(self) -> None:
        section = self.section("Parameter-movement entropy")
        training = load_training(self.runs)
        available = [c for c in ENTROPY_COLUMNS if c in training]
        if not available:
            self.skip(
                "parameter-movement entropy",
                "train.csv has no actor_param_entropy or critic_param_entropy column",
            )
            return
        for k, setting in enumerate(self.settings[:MAX_CURVE_SETTINGS]):
            mine = training[training["setting"] == setting]
            name = f"param_entropy_{k}.png"
            figures.plot_curves_by_method(
                mine,
                available,
                [c.replace("_", " ") for c in available],
                self._boundaries(setting),
                self.out_dir / name,
                setting,
                "entropy (nats)",
            )
            self.figure(
                section,
                name,
                f"{setting}. Entropy of the parameter movement per epoch (summed absolute "
                "gradients per parameter, normalised to a distribution): low means few "
                "parameters move. Mean over runs, band ± 2 standard errors; dotted: task "
                "switches.",
            )

    def representations_section(self) -> None:
        section = self.section("RNN representations")
        candidates = [
            Path(run_dir)
            for run_dir in self.runs["run_dir"]
            if (Path(run_dir) / SNAPSHOT_DIR).is_dir()
            and any((Path(run_dir) / SNAPSHOT_DIR).glob("step_*.pt"))
        ]
        usable = []
        for run_dir in candidates:
            encoder = RunConfig.from_yaml(run_dir / "config.yaml").model.encoder
            if encoder in ("rnn", "tx"):
                usable.append(run_dir)
        if not usable:
            self.skip(
                "RNN representations",
                "no run with a history encoder kept actor snapshots (tacrl run --snapshot-every)",
            )
            return
        for k, run_dir in enumerate(usable[:MAX_REPRESENTATION_RUNS]):
            projected = principal_components(collect_contexts(run_dir))
            name = f"representations_{k}.png"
            self.table(
                section,
                f"representations_{k}.csv",
                projected,
                f"{run_dir.name}: the contexts' projections (snapshot, task, step, PC 1, PC 2).",
            )
            cfg = RunConfig.from_yaml(run_dir / "config.yaml")
            plot_representations(projected, self.out_dir / name, f"{cfg.method} seed {cfg.seed}")
            self.figure(
                section,
                name,
                f"{run_dir.name}: the actor's context on one deterministic episode per task, at "
                "each kept snapshot, on that snapshot's first two principal components (the "
                "paper's Figure 1); a star marks each episode's first step. Separate tracks "
                "mean the context tells the tasks apart.",
            )
        if len(usable) > MAX_REPRESENTATION_RUNS:
            self.skip(
                "RNN representations",
                f"shown for the first {MAX_REPRESENTATION_RUNS} of {len(usable)} runs with "
                "snapshots (tacrl analyze representations RUN for any other)",
            )

    def continual_world_section(self) -> None:
        section = self.section("Continual World metrics")
        continual = self.runs[self.runs["task_boundaries"].fillna("").astype(str) != ""]
        if continual.empty:
            self.skip("Continual World metrics", "no continual run (all are multi-task)")
            return
        references = self.runs[self.runs["strategy"] == "independent"]
        rows = []
        for _, run in continual.iterrows():
            row = self._cw_row(run, references)
            if row is not None:
                rows.append(row)
        if not rows:
            return
        table = pd.DataFrame(rows)
        if table["forward_transfer"].isna().all():
            why = (
                "needs success rates in [0, 1]; this benchmark reports returns only"
                if (table["quantity"] == "return").all()
                else "needs an Independent run of the same setting among the inputs"
            )
            self.skip("forward transfer", why)
        self.table(
            section,
            "cw_metrics.csv",
            table,
            "Continual World metrics per run: average performance P (mean over tasks of the "
            "final score), forgetting F (end-of-task minus final score, averaged over tasks) and "
            "forward transfer FT against the Independent run of the same setting (same seed "
            "where there is one; success rates only); end points average the last 5 "
            "evaluations. See tacrl.metrics for the exact definitions.",
        )
        grouped = table.groupby("method", sort=False)
        numeric = ["average_performance", "forgetting", "forward_transfer"]
        summary = grouped[numeric].mean().add_suffix("_mean")
        summary = summary.join(grouped[numeric].sem().add_suffix("_sem"))
        summary.insert(0, "runs", grouped.size())
        self.table(
            section,
            "cw_summary.csv",
            summary.reset_index(),
            "Continual World metrics per method: mean and standard error over runs.",
        )

    def _cw_row(self, run: pd.Series, references: pd.DataFrame) -> dict[str, Any] | None:
        run_dir = Path(run["run_dir"])
        metrics = pd.read_csv(run_dir / "metrics.csv")
        quantity = "success" if "success_task_0" in metrics else "return"
        boundaries = [int(b) for b in str(run["task_boundaries"]).split(",")]
        reference = None
        same = references[references["setting"] == run["setting"]]
        if quantity == "success" and not same.empty and run["strategy"] != "independent":
            chosen = same[same["seed"] == run["seed"]]
            ref = (chosen if not chosen.empty else same).iloc[0]
            ref_bounds = [int(b) for b in str(ref["task_boundaries"]).split(",")]
            reference = (
                pd.read_csv(Path(ref["run_dir"]) / "metrics.csv"),
                ref_bounds,
                int(ref["total_steps"]),
            )
        try:
            result = continual_world_metrics(
                metrics, boundaries, int(run["total_steps"]), reference, quantity
            )
        except ConfigError as exc:
            self.skip(f"Continual World metrics of {run['run']}", str(exc))
            return None
        forward = result["forward_transfer"]
        return {
            "run": run["run"],
            "method": run["method"],
            "seed": run["seed"],
            "setting": run["setting"],
            "quantity": quantity,
            "average_performance": result["average_performance"],
            "forgetting": result["forgetting"],
            "forward_transfer": math.nan if forward is None else forward,
        }


def _prepare_out(out_dir: Path) -> list[str]:
    """Create ``out_dir``; return the files of an earlier report in it (to replace)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise RunDirectoryError(f"out: {out_dir} exists and is not a directory")
    manifest = out_dir / MANIFEST
    if out_dir.is_dir() and any(out_dir.iterdir()) and not manifest.is_file():
        raise RunDirectoryError(
            f"out: {out_dir} is not empty and holds no earlier report ({MANIFEST}); "
            "choose a new or empty directory"
        )
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunDirectoryError(f"out: cannot create {out_dir} ({exc.strerror})") from None
    if not manifest.is_file():
        return []
    try:
        return list(json.loads(manifest.read_text()).get("files", []))
    except (OSError, ValueError, AttributeError):
        return []


def write_report(
    paths: Sequence[str | Path], out_dir: str | Path, *, reps: int = 2000, seed: int = 0
) -> Report:
    """Load every run at or under ``paths`` and write the report into ``out_dir``.

    ``reps`` bootstrap replicates give every interval (seeded by ``seed``: the same runs give
    the same report). Raises :class:`RunDirectoryError` for a path without runs or an unusable
    ``out_dir``.
    """
    if reps < 10:
        raise ConfigError(f"bootstrap-reps: must be >= 10, got {reps}")
    runs = load_runs(paths)
    out_dir = Path(out_dir)
    earlier = _prepare_out(out_dir)
    builder = _Builder(runs, out_dir, reps, seed)
    builder.runs_section()
    if not builder.runs.empty:
        builder.curves_section()
        builder.comparison_section()
        builder.synthetic_section()
        builder.cl_vs_mtl_section()
        builder.correlation_section()
        builder.conflict_section()
        builder.entropy_section()
        builder.continual_world_section()
        builder.representations_section()
    report = Report(out_dir, [s for s in builder.sections if s.items], builder.skipped, len(runs))
    atomic_write_text(out_dir / "index.html", render_html(report, [str(p) for p in paths]))
    for name in set(earlier) - set(report.files) - {"index.html", MANIFEST}:
        stale = out_dir / Path(name).name  # only plain names of this directory
        if stale.is_file():
            stale.unlink()
    manifest = {
        "files": report.files,
        "skipped": [list(s) for s in report.skipped],
        "runs": len(runs),
        "inputs": [str(p) for p in paths],
    }
    atomic_write_text(out_dir / MANIFEST, json.dumps(manifest, indent=2) + "\n")
    return report


_STYLE = """
body { font-family: sans-serif; max-width: 1150px; margin: 2em auto; color: #222; }
figure { margin: 1.5em 0; } img { max-width: 100%; border: 1px solid #ddd; }
figcaption, .caption { font-size: 0.92em; color: #444; margin-top: 0.4em; }
table { border-collapse: collapse; font-size: 0.8em; margin: 0.5em 0; }
td, th { border: 1px solid #ccc; padding: 2px 6px; text-align: right; }
nav a { margin-right: 1em; } .skipped li { margin: 0.2em 0; }
"""


def _inline_table(frame: pd.DataFrame) -> str:
    shown = frame.drop(columns=["run_dir"], errors="ignore")
    return shown.to_html(index=False, float_format=lambda v: f"{v:.4g}", na_rep="", border=0)


def render_html(report: Report, inputs: Sequence[str]) -> str:
    """The report's ``index.html``: every section's figures and tables with their captions,
    then what was skipped and why. Links only to files the report wrote."""
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8"><title>tacrl report</title>',
        f"<style>{_STYLE}</style></head><body>",
        "<h1>tacrl report</h1>",
        f"<p>{report.num_runs} runs from {html.escape(', '.join(inputs))}.</p>",
        "<nav>"
        + "".join(
            f'<a href="#s{i}">{html.escape(s.title)}</a>' for i, s in enumerate(report.sections)
        )
        + '<a href="#skipped">Skipped</a></nav>',
    ]
    for i, section in enumerate(report.sections):
        parts.append(f'<h2 id="s{i}">{html.escape(section.title)}</h2>')
        for item in section.items:
            name, caption = html.escape(item.file), html.escape(item.caption)
            if item.kind == "figure":
                parts.append(
                    f'<figure><a href="{name}"><img src="{name}" alt="{name}"></a>'
                    f"<figcaption>{caption}</figcaption></figure>"
                )
            else:
                parts.append(f'<p class="caption"><a href="{name}">{name}</a>: {caption}</p>')
                if item.table is not None:
                    parts.append(_inline_table(item.table))
    parts.append('<h2 id="skipped">Skipped</h2>')
    if report.skipped:
        parts.append('<ul class="skipped">')
        parts += [
            f"<li><b>{html.escape(what)}</b>: {html.escape(why)}</li>"
            for what, why in report.skipped
        ]
        parts.append("</ul>")
    else:
        parts.append("<p>Nothing: every section applied to these runs.</p>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"
