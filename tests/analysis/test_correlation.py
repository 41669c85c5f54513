"""Spearman matrices on synthetic tables with known correlations."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tacrl.analysis.correlation import spearman_matrix


def _table() -> pd.DataFrame:
    rng = np.random.default_rng(0)
    n = 40
    rnn = np.tile([0, 1], n // 2)
    score = rnn * 2.0 + rng.normal(0, 0.1, n)  # RNN runs score higher
    return pd.DataFrame(
        {
            "RNN": rnn,
            "score": score,
            "monotone": np.exp(score),  # rank-identical to score
            "reversed": -(score**3),  # rank-reversed
            "noise": rng.normal(size=n),
            "constant": 5.0,
        }
    )


def test_shape_symmetry_and_known_correlations() -> None:
    matrix = spearman_matrix(_table(), ["RNN", "score", "monotone", "reversed", "noise"])
    columns = ["RNN", "score", "monotone", "reversed", "noise"]
    assert list(matrix.rho.index) == columns and list(matrix.rho.columns) == columns
    assert matrix.rho.shape == matrix.p_value.shape == (5, 5)
    assert np.allclose(matrix.rho.to_numpy(), matrix.rho.to_numpy().T)
    assert np.allclose(np.diag(matrix.rho.to_numpy()), 1.0)
    assert matrix.rho.loc["score", "monotone"] == pytest.approx(1.0)
    assert matrix.rho.loc["score", "reversed"] == pytest.approx(-1.0)
    # RNN splits the runs into the 20 lowest and 20 highest scores.
    assert matrix.rho.loc["RNN", "score"] == pytest.approx(np.sqrt(3 * 40**2 / (40**2 - 1)) / 2)
    assert matrix.p_value.loc["RNN", "score"] < 1e-6
    assert abs(matrix.rho.loc["noise", "score"]) < 0.4
    assert matrix.p_value.loc["noise", "score"] > 0.01


def test_constant_and_missing_columns_are_dropped_with_a_reason() -> None:
    matrix = spearman_matrix(_table(), ["RNN", "constant", "actor_grad_std", "score"])
    assert list(matrix.rho.index) == ["RNN", "score"]
    assert matrix.dropped == {
        "constant": "constant (5) across these runs",
        "actor_grad_std": "not recorded by these runs",
    }


def test_pairs_use_rows_where_both_are_finite() -> None:
    table = pd.DataFrame(
        {"a": [1, 2, 3, 4, 5.0], "b": [1, 2, np.nan, 4, 5.0], "c": [np.nan] * 4 + [1.0]}
    )
    matrix = spearman_matrix(table, ["a", "b", "c"])
    assert matrix.rho.loc["a", "b"] == pytest.approx(1.0)
    assert "c" in matrix.dropped  # a single finite value is constant
