"""Training-health signals: say when SAC has run away instead of leaving it to the user to find.

On tasks with an unbounded state (the quadratic benchmark: ``x <- x + a`` with a quadratic
penalty), a policy can drift: it pushes the state ever further in one direction, the penalty
grows quadratically, and the critic has to follow returns thousands below anything seen during
the random warm-up. Three signals, all computed from what every run already records, show it:

- **state drift**: the largest observation norm of each training episode (``episodes.csv``,
  ``max_state_norm``), at the end of training against the warm-up, when actions were uniformly
  random: ``state_norm_growth = median(last 10% of episodes) / median(warm-up episodes)``.
- **evaluation drift**: the same ratio for the final evaluation (``metrics.csv``,
  ``max_state_norm``: per task the median over its episodes of each one's largest norm, worst
  task): ``eval_state_norm_growth``. A continual run can be healthy on the task it trains and
  drift on an earlier one, which only evaluation sees.
- **Q-value runaway**: the scale of the critic's Q-values (``train.csv``, ``q_mean``) still
  growing when training ends: ``q_scale_trend = mean |q_mean|`` over the last quarter of the
  logged updates divided by the same over the quarter before it.

A run whose signal crosses its threshold gets a warning in ``summary.json`` (``health``) and a
warning line at the end of ``tacrl run``. The thresholds were calibrated on the runs of
``benchmarks/sac_ablation.py`` (see ``docs/sac-ablation.md``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

DRIFT_THRESHOLD = 6.0
"""``state_norm_growth`` at or above which a run is flagged as drifting."""

EVAL_DRIFT_THRESHOLD = 2.0
"""``eval_state_norm_growth`` at or above which the final evaluation is flagged as drifting.
Lower than the training threshold: a trained deterministic policy stays near the optimum,
well inside the random walk of the warm-up, while training episodes mix in exploration noise.
Calibrated on the 49 quadratic runs of ``make run`` and ``docs/boundary-knowledge.md``: the 40
runs above the random policy reach at most 1.5, the 7 collapsed ones 2.3 to 11.8."""

Q_TREND_THRESHOLD = 2.0
"""``q_scale_trend`` at or above which the Q-value scale is flagged as still running away."""

Q_TREND_MIN_SCALE = 10.0
"""Q-value scale (mean ``|q_mean|`` over the last quarter) below which no trend is flagged:
early in training every scale grows from zero, which is learning, not a runaway."""


def training_health(
    episode_rows: Sequence[dict[str, Any]],
    train_rows: Sequence[dict[str, Any]],
    warmup_steps: int,
    eval_rows: Sequence[dict[str, Any]] = (),
) -> dict[str, Any]:
    """The health signals of a run from its episode, training and evaluation rows (see the
    module doc).

    Returns a JSON-ready mapping: the signals (None where a run is too short to tell) and
    ``warnings``, a list of one-line messages (empty when healthy).
    """
    health: dict[str, Any] = {
        "state_norm_warmup": None,
        "state_norm_final": None,
        "state_norm_growth": None,
        "eval_state_norm_final": None,
        "eval_state_norm_growth": None,
        "q_scale_final": None,
        "q_scale_trend": None,
        "warnings": [],
    }
    norms = [
        (int(row["end_step"]), float(row["max_state_norm"]))
        for row in episode_rows
        if "max_state_norm" in row
    ]
    if len(norms) >= 2:
        warmup = [n for end, n in norms if end <= warmup_steps] or [norms[0][1]]
        late = [n for _, n in norms[-max(1, len(norms) // 10) :]]
        start, final = float(np.median(warmup)), float(np.median(late))
        health["state_norm_warmup"], health["state_norm_final"] = start, final
        if start > 0:
            growth = final / start
            health["state_norm_growth"] = growth
            if growth >= DRIFT_THRESHOLD:
                health["warnings"].append(
                    f"state drift: the largest state norm per training episode grew {growth:.0f}x "
                    f"over the random warm-up ({start:.3g} -> {final:.3g}); the policy pushes the "
                    "state far from where it started"
                )
        evaluated = [row for row in eval_rows if "max_state_norm" in row]
        if evaluated and start > 0:
            final_eval = float(evaluated[-1]["max_state_norm"])
            growth = final_eval / start
            health["eval_state_norm_final"], health["eval_state_norm_growth"] = final_eval, growth
            if growth >= EVAL_DRIFT_THRESHOLD:
                health["warnings"].append(
                    f"evaluation drift: in the final evaluation the worst task's episodes reach "
                    f"a state norm {growth:.0f}x the random warm-up's ({start:.3g} -> "
                    f"{final_eval:.3g}); the policy pushes the state away on that task"
                )
    q = [abs(float(row["q_mean"])) for row in train_rows if "q_mean" in row]
    q = [v for v in q if math.isfinite(v)]
    if len(q) >= 8:
        quarter = len(q) // 4
        before, last = float(np.mean(q[-2 * quarter : -quarter])), float(np.mean(q[-quarter:]))
        health["q_scale_final"] = last
        if before > 0:
            trend = last / before
            health["q_scale_trend"] = trend
            if trend >= Q_TREND_THRESHOLD and last >= Q_TREND_MIN_SCALE:
                health["warnings"].append(
                    f"Q-value runaway: the mean |Q| still grew {trend:.1f}x over the last quarter "
                    f"of training (to {last:.3g}); the critic is chasing returns it has not seen"
                )
    return health
