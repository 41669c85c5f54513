"""Training-health signals: a run that drifts or whose Q-values run away says so."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from tacrl.cli import main
from tacrl.health import DRIFT_THRESHOLD, EVAL_DRIFT_THRESHOLD, training_health

DRIFT_ENV = "tacrl-test/LinearDrift-v0"


class LinearDriftEnv(gym.Env):
    """``x <- x + a``, reward ``sum(x)``: the reward grows without bound along +1, so a policy
    that learns anything drives the state ever further from where it started."""

    def __init__(self, dims: int = 2) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (dims,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (dims,), np.float32)
        self._x = np.zeros(dims, dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: Any = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._x = self.np_random.standard_normal(self._x.shape).astype(np.float32)
        return self._x.copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self._x = self._x + np.clip(action, -1, 1).astype(np.float32)
        return self._x.copy(), float(self._x.sum()) / 10.0, False, False, {}


if DRIFT_ENV not in gym.envs.registry:
    gym.register(DRIFT_ENV, entry_point=LinearDriftEnv, max_episode_steps=50)


def _episodes(norms: list[float], length: int = 10) -> list[dict[str, Any]]:
    return [{"end_step": (i + 1) * length, "max_state_norm": n} for i, n in enumerate(norms)]


def _train(q: list[float]) -> list[dict[str, Any]]:
    return [{"step": 10 * (i + 1), "q_mean": v} for i, v in enumerate(q)]


def test_drift_is_measured_against_the_random_warmup() -> None:
    health = training_health(_episodes([2, 3, 2, 5, 20, 40, 60, 80, 90, 100]), [], 30)
    assert health["state_norm_warmup"] == 2.0  # median of the 3 warm-up episodes
    assert health["state_norm_final"] == 100.0  # the last 10% of episodes
    assert health["state_norm_growth"] == pytest.approx(50.0)
    assert len(health["warnings"]) == 1 and "state drift" in health["warnings"][0]
    steady = training_health(_episodes([2, 3, 2, 3, 4, 3, 2, 3, 2, 3]), [], 30)
    assert steady["state_norm_growth"] < DRIFT_THRESHOLD and steady["warnings"] == []


def test_evaluation_drift_sees_a_task_that_training_no_longer_visits() -> None:
    steady_training = _episodes([2, 3, 2, 3, 4, 3, 2, 3, 2, 3])
    evals = [{"step": 50, "max_state_norm": 3.0}, {"step": 100, "max_state_norm": 40.0}]
    health = training_health(steady_training, [], 30, evals)
    assert health["state_norm_growth"] < DRIFT_THRESHOLD  # training alone looks healthy
    assert health["eval_state_norm_final"] == 40.0  # the last evaluation, not the worst one
    assert health["eval_state_norm_growth"] == pytest.approx(20.0)
    assert len(health["warnings"]) == 1 and "evaluation drift" in health["warnings"][0]
    recovered = training_health(steady_training, [], 30, evals[::-1])
    assert recovered["warnings"] == []


def test_q_runaway_needs_a_rising_scale_at_the_end() -> None:
    rising = training_health([], _train([1, 2, 3, 4, 5, 6, 7, 8, -20, -40, -80, -160]), 0)
    assert rising["q_scale_trend"] == pytest.approx((40 + 80 + 160) / (7 + 8 + 20))
    assert any("Q-value runaway" in w for w in rising["warnings"])
    flat = training_health([], _train([1, 5, 10, 20, 40, 50, 52, 55, 56, 57, 57, 58]), 0)
    assert flat["warnings"] == []
    small = training_health([], _train([0.1, 0.1, 0.1, 0.1, 0.2, 0.4, 0.8, 1.6]), 0)
    assert small["warnings"] == []  # a growing but small scale is learning, not a runaway


def test_short_runs_give_no_signal() -> None:
    health = training_health(_episodes([1.0]), _train([1, 2]), 100)
    assert health["state_norm_growth"] is None and health["q_scale_trend"] is None
    assert health["warnings"] == []


def _drift_args(out: Path) -> list[str]:
    return [
        "run", "--benchmark", "gym", "--tasks", DRIFT_ENV, "--method", "finetuning",
        "--steps", "1500", "--hidden", "32,32", "--eval-every", "1500", "--eval-episodes", "2",
        "--auto-entropy", "off", "--alpha", "0.05",  # a committed policy, whatever the defaults
        "--no-progress", "--threads", "1", "--out", str(out),
    ]  # fmt: skip


def test_a_run_that_drifts_says_so(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "drift"
    assert main(_drift_args(out)) == 0
    health = json.loads((out / "summary.json").read_text())["health"]
    assert health["state_norm_growth"] >= DRIFT_THRESHOLD, health
    assert any("state drift" in w for w in health["warnings"])
    # The deterministic policy drifts in evaluation as well, and metrics.csv records it.
    assert health["eval_state_norm_growth"] >= EVAL_DRIFT_THRESHOLD, health
    assert any("evaluation drift" in w for w in health["warnings"])
    err = capsys.readouterr().err
    assert "tacrl: warning: state drift" in err
    assert (out / "episodes.csv").read_text().splitlines()[0].count("max_state_norm") == 1
    assert "max_state_norm" in (out / "metrics.csv").read_text().splitlines()[0].split(",")


def test_a_random_policy_raises_no_drift_warning(tmp_path: Path) -> None:
    out = tmp_path / "random"
    assert main([*_drift_args(out), "--warmup-steps", "1500"]) == 0  # random actions only
    health = json.loads((out / "summary.json").read_text())["health"]
    assert health["state_norm_growth"] < 2.0
    assert not any("state drift" in w for w in health["warnings"])
