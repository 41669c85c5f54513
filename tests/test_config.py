"""RunConfig parsing and validation, and method defaults filled in by ``registry.resolve``."""

from __future__ import annotations

import copy
import re
from pathlib import Path

import pytest

from tacrl.config import RunConfig
from tacrl.errors import ConfigError
from tacrl.registry import METHODS, resolve


def _custom() -> RunConfig:
    cfg = RunConfig()
    cfg.method = "mtl-rnn"
    cfg.seed = 17
    cfg.total_steps = 12_345
    cfg.torch_threads = 2
    cfg.benchmark.num_tasks = 6
    cfg.benchmark.dims = 3
    cfg.benchmark.episode_length = 50
    cfg.model.hidden_sizes = [32, 16, 8]
    cfg.model.history_length = 4
    cfg.strategy.replay_cap = 0.5
    cfg.strategy.buffer_size = 1000
    cfg.sac.lr = 1e-5
    cfg.sac.auto_entropy = False
    cfg.sac.max_grad_norm = 0.0
    cfg.eval.episodes = 2
    return cfg


# --- round trips ---------------------------------------------------------------------------


@pytest.mark.parametrize("make", [RunConfig, _custom, lambda: resolve(_custom())])
def test_yaml_round_trip(tmp_path: Path, make) -> None:
    cfg = make()
    path = tmp_path / "config.yaml"
    path.write_text(cfg.to_yaml())
    loaded = RunConfig.from_yaml(path)
    assert loaded == cfg
    assert type(loaded.sac.lr) is float and type(loaded.seed) is int
    assert RunConfig.from_dict(cfg.to_dict()) == cfg


def test_from_dict_partial_keeps_defaults() -> None:
    cfg = RunConfig.from_dict({"seed": 3, "sac": {"batch_size": 16}})
    expected = RunConfig()
    expected.seed = 3
    expected.sac.batch_size = 16
    assert cfg == expected


def test_from_dict_coerces_strings_as_given_on_the_command_line() -> None:
    cfg = RunConfig.from_dict(
        {
            "seed": "4",
            "sac": {"lr": "3e-4", "auto_entropy": "off"},
            "model": {"hidden_sizes": "64,32"},
        }
    )
    assert cfg.seed == 4 and cfg.sac.lr == pytest.approx(3e-4)
    assert cfg.sac.auto_entropy is False
    assert cfg.model.hidden_sizes == [64, 32]


def test_empty_yaml_is_the_default_config(tmp_path: Path) -> None:
    path = tmp_path / "empty.yaml"
    path.write_text("")
    assert RunConfig.from_yaml(path) == RunConfig()


@pytest.mark.parametrize(
    ("text", "match"),
    [("seed: [1, 2\n", "not valid YAML"), ("- 1\n- 2\n", "mapping")],
)
def test_bad_yaml_files(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match):
        RunConfig.from_yaml(path)


def test_missing_yaml_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        RunConfig.from_yaml(tmp_path / "nope.yaml")


# --- unknown keys and wrong types -------------------------------------------------------------


@pytest.mark.parametrize(
    ("data", "key", "suggestion"),
    [
        ({"stratgy": {}}, "stratgy", "strategy"),
        ({"sac": {"lrr": 0.1}}, "sac.lrr", "sac.lr"),
        ({"model": {"history_lenght": 3}}, "model.history_lenght", "model.history_length"),
        ({"strategy": {"replay_capp": 0.5}}, "strategy.replay_capp", "strategy.replay_cap"),
    ],
)
def test_unknown_keys_name_the_key_and_suggest(data: dict, key: str, suggestion: str) -> None:
    with pytest.raises(ConfigError) as info:
        RunConfig.from_dict(data)
    message = str(info.value)
    assert message.startswith(f"{key}:")
    assert f"did you mean '{suggestion}'" in message


def test_unknown_key_without_close_match_lists_valid_keys() -> None:
    with pytest.raises(ConfigError, match="zzzz: unknown key") as info:
        RunConfig.from_dict({"zzzz": 1})
    assert "did you mean" not in str(info.value)
    assert "strategy" in str(info.value) and "total_steps" in str(info.value)


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"seed": "abc"}, "seed"),
        ({"seed": True}, "seed"),
        ({"seed": 1.5}, "seed"),
        ({"strategy": {"buffer_size": 1.5}}, "strategy.buffer_size"),
        ({"sac": {"lr": "fast"}}, "sac.lr"),
        ({"sac": {"gamma": False}}, "sac.gamma"),
        ({"sac": {"auto_entropy": "maybe"}}, "sac.auto_entropy"),
        ({"strategy": "er"}, "strategy"),
        ({"model": {"hidden_sizes": 64}}, "model.hidden_sizes"),
        ({"model": {"hidden_sizes": [64, "wide"]}}, "model.hidden_sizes"),
        ({"seed": None}, "seed"),
    ],
)
def test_wrong_types_name_the_field(data: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=f"^{re.escape(field)}:"):
        RunConfig.from_dict(data)


def test_large_integers_are_kept_exactly() -> None:
    assert RunConfig.from_dict({"seed": 2**53 + 1}).seed == 2**53 + 1


# --- ranges (checked by resolve, before any work starts) -------------------------------------


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"strategy": {"replay_cap": 1.5}}, "strategy.replay_cap"),
        ({"strategy": {"replay_cap": -0.1}}, "strategy.replay_cap"),
        ({"strategy": {"buffer_size": -5}}, "strategy.buffer_size"),
        ({"strategy": {"buffer_size": 0}}, "strategy.buffer_size"),
        ({"model": {"history_length": 0}}, "model.history_length"),
        ({"sac": {"lr": float("nan")}}, "sac.lr"),
        ({"sac": {"gamma": 1.01}}, "sac.gamma"),
        ({"eval": {"episodes": 0}}, "eval.episodes"),
        ({"seed": -1}, "seed"),
        ({"strategy": {"name": "ewc"}}, "strategy.name"),
        ({"device": "tpu"}, "device"),
        ({"model": {"hidden_sizes": []}}, "model.hidden_sizes"),
        ({"model": {"hidden_sizes": [64, 0]}}, "model.hidden_sizes"),
        ({"total_steps": 3, "benchmark": {"num_tasks": 4}}, "total_steps"),
    ],
)
def test_out_of_range_values_name_the_field(data: dict, field: str) -> None:
    cfg = RunConfig.from_dict(data)
    with pytest.raises(ConfigError, match=f"^{re.escape(field)}:"):
        resolve(cfg)


def test_boundary_values_are_accepted() -> None:
    cfg = RunConfig.from_dict(
        {
            "total_steps": 4,
            "benchmark": {"num_tasks": 4},
            "strategy": {"replay_cap": 0.0, "buffer_size": 1},
            "model": {"history_length": 1},
        }
    )
    assert resolve(cfg).strategy.replay_cap == 0.0
    cfg.strategy.replay_cap = 1.0
    assert resolve(cfg).strategy.replay_cap == 1.0


# --- method defaults --------------------------------------------------------------------------


def test_resolve_fills_method_defaults() -> None:
    rl3 = resolve(RunConfig.from_dict({"method": "3rl"}))
    assert (rl3.strategy.name, rl3.model.encoder, rl3.model.head) == ("er", "rnn", "single")
    # Quadratic family (docs/sac-ablation.md): fixed alpha 0.2, no clipping.
    assert (rl3.sac.auto_entropy, rl3.sac.alpha, rl3.sac.max_grad_norm) == (False, 0.2, 0.0)
    assert rl3.sac.update_order == "joint"
    assert rl3.benchmark.episode_length == 100

    mtl = resolve(RunConfig.from_dict({"method": "mtl"}))
    assert (mtl.strategy.name, mtl.model.encoder) == ("mtl", "none")
    assert (mtl.sac.auto_entropy, mtl.sac.max_grad_norm) == (False, 0.0)

    ft = resolve(RunConfig.from_dict({"method": "finetuning"}))
    assert (ft.strategy.name, ft.model.encoder, ft.sac.auto_entropy) == (
        "finetuning",
        "none",
        False,
    )
    er_taskid = resolve(RunConfig.from_dict({"method": "er-taskid"}))
    assert (er_taskid.strategy.name, er_taskid.model.encoder) == ("er", "taskid")


@pytest.mark.parametrize("name", sorted(METHODS))
def test_every_method_resolves_to_concrete_values(name: str) -> None:
    cfg = resolve(RunConfig.from_dict({"method": name}))
    spec = METHODS[name]
    assert (cfg.strategy.name, cfg.model.encoder, cfg.model.head) == (
        spec.strategy,
        spec.encoder,
        spec.head,
    )
    assert cfg.sac.auto_entropy is False and cfg.sac.alpha == 0.2  # the quadratic family
    assert cfg.sac.max_grad_norm == 0.0


def test_user_values_win_over_method_defaults() -> None:
    cfg = RunConfig.from_dict(
        {
            "method": "mtl",
            "strategy": {"name": "er"},
            "model": {"encoder": "rnn"},
            "sac": {"auto_entropy": True, "max_grad_norm": 0.0},
            "benchmark": {"episode_length": 20},
        }
    )
    out = resolve(cfg)
    assert out.strategy.name == "er" and out.model.encoder == "rnn"
    assert out.sac.auto_entropy is True
    assert out.sac.max_grad_norm == 0.0  # explicit 0 (clipping off) is not "unset"
    assert out.benchmark.episode_length == 20
    assert out.sac.alpha == 1.0  # automatic tuning starts from 1 unless alpha is given
    on = resolve(RunConfig.from_dict({"method": "3rl", "sac": {"auto_entropy": True}}))
    assert (on.sac.auto_entropy, on.sac.alpha) == (True, 1.0)
    given = resolve(RunConfig.from_dict({"method": "3rl", "sac": {"alpha": 0.05}}))
    assert (given.sac.auto_entropy, given.sac.alpha) == (False, 0.05)


def test_resolve_does_not_modify_its_input() -> None:
    cfg = RunConfig.from_dict({"method": "3rl"})
    before = copy.deepcopy(cfg)
    resolve(cfg)
    assert cfg == before
    assert cfg.strategy.name is None and cfg.sac.max_grad_norm is None


def test_unknown_method_lists_valid_names() -> None:
    with pytest.raises(ConfigError) as info:
        resolve(RunConfig.from_dict({"method": "3lr"}))
    message = str(info.value)
    assert message.startswith("method:")
    assert "did you mean '3rl'" in message
    for name in METHODS:
        assert name in message


def test_gym_benchmark_needs_env_ids_and_counts_them() -> None:
    with pytest.raises(ConfigError, match=r"^benchmark\.env_ids:"):
        resolve(RunConfig.from_dict({"benchmark": {"name": "gym"}}))
    cfg = resolve(
        RunConfig.from_dict({"benchmark": {"name": "gym", "env_ids": "Pendulum-v1,Pendulum-v1"}})
    )
    assert cfg.benchmark.num_tasks == 2
    with pytest.raises(ConfigError, match=r"^benchmark\.env_ids:"):
        resolve(RunConfig.from_dict({"benchmark": {"env_ids": ["Pendulum-v1"]}}))
