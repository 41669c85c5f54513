"""Spearman rank correlations between method attributes and metrics (the paper's Fig. 4)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import scipy.stats

MIN_PAIRS = 3


@dataclass
class CorrelationMatrix:
    """Spearman ``rho`` and its two-sided p-value for every pair of the kept columns.

    ``dropped`` names each requested column left out and why (missing, or constant: a rank
    correlation with a constant is undefined). A pair with fewer than :data:`MIN_PAIRS` runs
    where both are finite gets NaN.
    """

    rho: pd.DataFrame
    p_value: pd.DataFrame
    dropped: dict[str, str] = field(default_factory=dict)


def spearman_matrix(table: pd.DataFrame, columns: Sequence[str]) -> CorrelationMatrix:
    """Spearman correlations (``scipy.stats.spearmanr``) between ``columns`` of ``table``,
    each pair over the rows where both values are finite."""
    kept: list[str] = []
    dropped: dict[str, str] = {}
    for column in columns:
        if column not in table:
            dropped[column] = "not recorded by these runs"
            continue
        values = pd.to_numeric(table[column], errors="coerce").to_numpy(np.float64)
        finite = values[np.isfinite(values)]
        if finite.size == 0:
            dropped[column] = "no finite value"
        elif np.all(finite == finite[0]):
            dropped[column] = f"constant ({finite[0]:g}) across these runs"
        else:
            kept.append(column)
    rho = pd.DataFrame(np.nan, index=kept, columns=kept)
    p_value = pd.DataFrame(np.nan, index=kept, columns=kept)
    data = {c: pd.to_numeric(table[c], errors="coerce").to_numpy(np.float64) for c in kept}
    for i, a in enumerate(kept):
        for b in kept[i:]:
            both = np.isfinite(data[a]) & np.isfinite(data[b])
            x, y = data[a][both], data[b][both]
            if both.sum() < MIN_PAIRS or np.all(x == x[0]) or np.all(y == y[0]):
                continue
            result = scipy.stats.spearmanr(x, y)
            rho.loc[a, b] = rho.loc[b, a] = float(result.statistic)
            p_value.loc[a, b] = p_value.loc[b, a] = float(result.pvalue)
    return CorrelationMatrix(rho, p_value, dropped)
