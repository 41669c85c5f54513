"""The method registry: every paper method by name, compositions, refusals, defaults."""

from __future__ import annotations

import pytest

from tacrl.config import RunConfig
from tacrl.errors import ConfigError
from tacrl.registry import METHODS, resolve

PAPER_METHODS = {
    "finetuning", "finetuning-mh", "er", "er-taskid", "er-mh", "er-tamh", "er-tx", "3rl",
    "3rl-mh", "mtl", "mtl-taskid", "mtl-mh", "mtl-tamh", "mtl-rnn", "mtl-tx", "independent",
    "independent-rnn",
}  # fmt: skip


# Beyond the paper: its ER and 3RL without task boundaries (recency oversampling).
BOUNDARY_FREE_METHODS = {"er-ta", "3rl-ta"}


def test_every_paper_method_is_registered() -> None:
    assert set(METHODS) == PAPER_METHODS | BOUNDARY_FREE_METHODS


@pytest.mark.parametrize(
    ("name", "aware", "setting"),
    [
        ("3rl", False, "CL"),
        ("er-tamh", False, "CL"),
        ("er-mh", True, "CL"),
        ("3rl-mh", True, "CL"),
        ("mtl-tx", False, "MTL"),
        ("mtl-taskid", True, "MTL"),
        ("independent", True, "CL"),
    ],
)
def test_task_awareness_and_setting(name: str, aware: bool, setting: str) -> None:
    assert METHODS[name].task_aware is aware
    assert METHODS[name].setting == setting


@pytest.mark.parametrize(
    ("method", "clip", "entropy"),
    [
        ("er", 1.0, True),
        ("er-mh", 10.0, True),
        ("finetuning-mh", 10.0, True),
        ("mtl", 1.0, False),
        ("mtl-mh", 10.0, False),
        ("independent", 0.0, True),
        ("independent-rnn", 0.0, True),
    ],
)
@pytest.mark.parametrize("benchmark", ["cw10", "cw20", "mw20", "mt10"])
def test_metaworld_defaults_follow_the_paper_table(
    method: str, clip: float, entropy: bool, benchmark: str
) -> None:
    cfg = RunConfig(method=method)
    cfg.benchmark.name = benchmark
    resolved = resolve(cfg)
    assert resolved.sac.max_grad_norm == clip
    assert resolved.sac.auto_entropy is entropy
    # The paper's code starts automatic tuning at log_alpha = 0; its fixed alpha is 0.2.
    assert resolved.sac.alpha == (1.0 if entropy else 0.2)


@pytest.mark.parametrize("method", ["er", "er-mh", "mtl", "independent", "3rl", "er-ta"])
def test_quadratic_and_gym_defaults_follow_the_ablation(method: str) -> None:
    quadratic = resolve(RunConfig(method=method)).sac
    assert (quadratic.auto_entropy, quadratic.alpha, quadratic.max_grad_norm) == (False, 0.2, 0.0)
    cfg = RunConfig(method=method)
    cfg.benchmark.name, cfg.benchmark.env_ids = "gym", ["Pendulum-v1"]
    gym = resolve(cfg).sac  # Stable-Baselines3's recipe
    assert (gym.auto_entropy, gym.alpha, gym.max_grad_norm) == (True, 1.0, 0.0)


def test_user_values_override_method_defaults() -> None:
    cfg = RunConfig(method="mtl-mh")
    cfg.sac.max_grad_norm, cfg.sac.auto_entropy = 3.0, True
    resolved = resolve(cfg)
    assert resolved.sac.max_grad_norm == 3.0 and resolved.sac.auto_entropy is True


def test_strategy_and_model_compose_new_methods() -> None:
    cfg = RunConfig(method="er")
    cfg.model.encoder = "tx"
    cfg.strategy.name = "mtl"
    resolved = resolve(cfg)
    assert (resolved.strategy.name, resolved.model.encoder, resolved.model.head) == (
        "mtl",
        "tx",
        "single",
    )


def test_task_aware_model_is_refused_in_a_task_agnostic_run() -> None:
    for method in ("er-mh", "er-taskid", "independent", "3rl-mh"):
        cfg = RunConfig(method=method, task_info="agnostic")
        with pytest.raises(ConfigError, match=r"^task_info:"):
            resolve(cfg)
    resolve(RunConfig(method="er-tamh", task_info="agnostic"))  # TAMH is task-agnostic


def test_head_counts() -> None:
    cfg = RunConfig(method="er-mh")
    cfg.benchmark.num_tasks = 5
    assert resolve(cfg).model.num_heads == 5
    cfg.model.num_heads = 3
    with pytest.raises(ConfigError, match=r"^model\.num_heads: a multi-head model needs"):
        resolve(cfg)
    tamh = RunConfig(method="er-tamh")
    tamh.model.num_heads = 2  # TAMH may use fewer heads than tasks
    assert resolve(tamh).model.num_heads == 2
    single = RunConfig(method="er")
    single.model.num_heads = 2
    with pytest.raises(ConfigError, match=r"^model\.num_heads: only multi and tamh"):
        resolve(single)


def test_transformer_head_divisibility() -> None:
    cfg = RunConfig(method="er-tx")
    cfg.model.tx_hidden_size, cfg.model.tx_heads = 10, 4
    with pytest.raises(ConfigError, match=r"^model\.tx_heads"):
        resolve(cfg)


def test_step_budget_from_steps_per_task() -> None:
    cfg = RunConfig(method="er", steps_per_task=500)
    cfg.benchmark.num_tasks = 4
    assert resolve(cfg).total_steps == 2000
    cfg.total_steps = 1999
    with pytest.raises(ConfigError, match=r"^steps_per_task"):
        resolve(cfg)
    assert resolve(RunConfig(method="er")).total_steps == 20_000
    cw = RunConfig(method="3rl")
    cw.benchmark.name = "cw10"
    resolved = resolve(cw)
    assert resolved.total_steps == 10_000_000 and resolved.benchmark.episode_length == 200
    assert resolved.benchmark.num_tasks == 10
