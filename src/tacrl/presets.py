"""Named bundles of hyperparameters (``--preset NAME``), applied under ``--config`` and flags.

``paper-metaworld`` is the paper's Meta-World table (Appendix "Meta-World hyperparameters") with
the reference runs' batch size. The paper's *burn-in period* (10,000 steps of exploration before
learning) maps to ``sac.warmup_steps`` (uniformly random actions); its *minimum buffer size*
(1,500 transitions with 10 tasks, 7,500 with 20) maps to ``sac.burnin_steps`` (no update before
that many steps). Gradient clipping and automatic entropy tuning follow the Meta-World family's
defaults of :func:`tacrl.registry.sac_defaults` (clip 1, 10 for multi-head, none for Independent;
entropy tuning from alpha = 1, off in multi-task runs).
"""

from __future__ import annotations

import copy
import difflib
from typing import Any

from tacrl.errors import ConfigError

PRESETS: dict[str, dict[str, Any]] = {
    "paper-metaworld": {
        "model": {"hidden_sizes": [400, 400], "context_size": 30, "history_length": 15},
        "sac": {"lr": 1e-3, "tau": 5e-3, "batch_size": 1028, "warmup_steps": 10_000},
        "eval": {"episodes": 10},
    },
}

# Minimum buffer size of the paper's table, by number of tasks (applied as sac.burnin_steps).
_PAPER_MIN_BUFFER = {10: 1_500, 20: 7_500}


def apply_preset(name: str, data: dict[str, Any], num_tasks: int) -> dict[str, Any]:
    """``data`` (a config mapping) laid over preset ``name`` for a sequence of ``num_tasks``."""
    if name not in PRESETS:
        close = difflib.get_close_matches(name, list(PRESETS), n=1)
        hint = f"; did you mean '{close[0]}'?" if close else ""
        raise ConfigError(f"preset: unknown preset {name!r}{hint} (valid: {', '.join(PRESETS)})")
    base = copy.deepcopy(PRESETS[name])
    if name == "paper-metaworld":
        # 10 tasks -> 1,500, 20 tasks -> 7,500; other lengths take the nearer of the two.
        nearest = min(_PAPER_MIN_BUFFER, key=lambda n: abs(n - num_tasks))
        base["sac"]["burnin_steps"] = _PAPER_MIN_BUFFER[nearest]
    return _merge(base, data)


def _merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in top.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = value
    return merged
