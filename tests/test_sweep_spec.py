"""Sweep specs: loading and validation, the draws' distributions, seeding, grid coverage,
conditions, the step cap, and the one-line errors for bad specs."""

from __future__ import annotations

import collections
import copy
import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import pytest

from tacrl.config import RunConfig
from tacrl.errors import ConfigError
from tacrl.registry import METHODS, resolve
from tacrl.sweep import SampledRun, SweepSpec, builtin_specs, load_spec
from tacrl.sweep.spec import _FIELD_TYPES, _RESOLVE_INPUTS

CL_METHODS = {"er", "er-taskid", "er-mh", "er-tamh", "er-tx", "3rl", "3rl-mh"}
CL_METHODS |= {"finetuning", "finetuning-mh"}
MTL_METHODS = {"mtl", "mtl-taskid", "mtl-mh", "mtl-rnn", "mtl-tx"}
TX_FIELDS = ("tx_hidden_size", "tx_heads", "tx_positional", "tx_token_embedding")


def _spec(**sections: Any) -> SweepSpec:
    return SweepSpec.from_dict({"name": "t", **sections})


def _resolved(run: SampledRun) -> RunConfig:
    return resolve(RunConfig.from_dict(run.config))


# --- built-in specs ------------------------------------------------------------------------


def test_paper_methods_exist_in_the_registry() -> None:
    assert set(METHODS) >= CL_METHODS | MTL_METHODS


@pytest.mark.parametrize("name", sorted(builtin_specs()))
def test_builtin_spec_loads_and_samples_valid_configs(name: str) -> None:
    spec = load_spec(name)
    assert spec.name == name and spec.description == builtin_specs()[name]
    runs = spec.sample(200, seed=0)
    assert [r.index for r in runs] == list(range(200))
    for run in runs:
        json.dumps([run.config, run.meta])
        cfg = _resolved(run)
        assert cfg.seed == run.index and cfg.benchmark.name == "quadratic"
        assert cfg.benchmark.episode_length == 100 and cfg.sac.tau == 0.005
        assert cfg.eval.every == max(1, round(cfg.total_steps * 0.1))
    assert SweepSpec.from_dict(json.loads(json.dumps(spec.to_dict()))) == spec


def test_paper_spec_is_the_papers_grid() -> None:
    spec = load_spec("paper-synthetic")
    grid = dict(spec.grid)
    assert grid["total_steps"] == tuple(2000 * 2**k for k in range(10))
    assert grid["benchmark.num_tasks"] == tuple(2**k for k in range(1, 9))
    assert grid["benchmark.dims"] == (2, 4, 8, 16, 32)
    assert spec.num_cells == 800
    assert load_spec("paper-synthetic-laptop").num_cells == 54


def test_paper_spec_conditions() -> None:
    for run in load_spec("paper-synthetic-laptop").sample(300, seed=1):
        cfg = _resolved(run)
        model, strategy = run.config.get("model", {}), run.config.get("strategy", {})
        assert run.config["method"] in (CL_METHODS if run.meta["regime"] == "cl" else MTL_METHODS)
        is_tx, is_er = cfg.model.encoder == "tx", cfg.strategy.name == "er"
        assert all((f in model) == is_tx for f in TX_FIELDS)
        assert ("history_length" in model) == (cfg.model.encoder in ("rnn", "tx"))
        assert ("context_size" in model) == (cfg.model.encoder != "none")
        assert ("replay_cap" in strategy) == is_er and ("buffer_size" in strategy) == is_er
        assert len(set(model["hidden_sizes"])) == 1 and model["hidden_sizes"][0] <= 64


# --- draws -----------------------------------------------------------------------------------


def test_distributions_are_respected() -> None:
    spec = _spec(
        search={
            "sac.lr": {"log_uniform": [1.0e-5, 0.1]},
            "sac.batch_size": {"int_uniform": [2, 5]},
            "sac.gamma": {"uniform": [0.9, 0.999]},
            "model.hidden_sizes": {"choice": [[8, 8], [16, 16]], "weights": [4, 1]},
        }
    )
    runs = spec.sample(2000, seed=0)
    lrs = [r.config["sac"]["lr"] for r in runs]
    assert all(1e-5 <= lr <= 0.1 for lr in lrs)
    decades = collections.Counter(math.floor(math.log10(lr)) for lr in lrs)
    assert set(decades) == {-5, -4, -3, -2}
    assert all(400 < count < 600 for count in decades.values())  # 500 expected per decade
    assert {r.config["sac"]["batch_size"] for r in runs} == {2, 3, 4, 5}
    assert all(0.9 <= r.config["sac"]["gamma"] <= 0.999 for r in runs)
    narrow = sum(r.config["model"]["hidden_sizes"] == [8, 8] for r in runs) / len(runs)
    assert narrow == pytest.approx(0.8, abs=0.04)
    assert all(type(r.config["sac"]["batch_size"]) is int for r in runs)


def test_zero_weight_is_never_drawn() -> None:
    spec = _spec(search={"meta.x": {"choice": ["a", "b", "c"], "weights": [0, 1, 0]}})
    assert {r.meta["x"] for r in spec.sample(100, seed=0)} == {"b"}


def test_same_seed_same_samples_other_seed_other_samples() -> None:
    spec = load_spec("paper-synthetic-laptop")
    assert spec.sample(30, seed=5) == spec.sample(30, seed=5)
    assert spec.sample(30, seed=5) != spec.sample(30, seed=6)


def test_samples_are_prefix_stable() -> None:
    spec = load_spec("paper-synthetic-laptop")  # 54 cells: the prefix ends mid-pass
    assert spec.sample(100, seed=2)[:40] == spec.sample(40, seed=2)


def test_grid_is_covered_evenly() -> None:
    spec = _spec(grid={"benchmark.dims": [2, 3, 4], "meta.regime": ["cl", "mtl"]})
    assert spec.num_cells == 6

    def cells(n: int) -> collections.Counter:
        runs = spec.sample(n, seed=3)
        return collections.Counter((r.config["benchmark"]["dims"], r.meta["regime"]) for r in runs)

    assert set(cells(6).values()) == {1} and len(cells(6)) == 6
    assert set(cells(12).values()) == {2} and len(cells(12)) == 6
    assert set(cells(9).values()) == {1, 2}
    assert _spec().num_cells == 1 and len(_spec().sample(3, seed=0)) == 3


def test_seed_is_the_index_unless_the_spec_sets_it() -> None:
    assert [r.config["seed"] for r in _spec().sample(3, seed=9)] == [0, 1, 2]
    assert {r.config["seed"] for r in _spec(fixed={"seed": 7}).sample(3, seed=9)} == {7}


def test_fixed_accepts_nested_mappings_and_conditions() -> None:
    nested = _spec(fixed={"benchmark": {"name": "quadratic", "dims": 3}})
    assert nested == _spec(fixed={"benchmark.name": "quadratic", "benchmark.dims": 3})
    spec = _spec(
        fixed={"model.context_size": {"value": 12, "when": {"model.encoder": ["rnn", "tx"]}}},
        search={"method": {"choice": ["er", "3rl"]}},
    )
    for run in spec.sample(40, seed=0):
        is_rnn = run.config["method"] == "3rl"
        assert run.config.get("model", {}).get("context_size") == (12 if is_rnn else None)


def test_alternatives_take_the_first_that_holds() -> None:
    spec = _spec(
        grid={"benchmark.num_tasks": [2, 8]},
        search={
            "meta.size": [
                {"choice": ["small"], "when": {"benchmark.num_tasks": 2}},
                {"choice": ["large"]},
            ]
        },
    )
    for run in spec.sample(10, seed=0):
        assert run.meta["size"] == (
            "small" if run.config["benchmark"]["num_tasks"] == 2 else "large"
        )


def test_default_values_are_read_when_the_spec_does_not_set_them() -> None:
    spec = _spec(search={"meta.lr_is_default": {"choice": [True], "when": {"sac.lr": 1e-3}}})
    assert spec.sample(1, seed=0)[0].meta == {"lr_is_default": True}


# --- max_steps -------------------------------------------------------------------------------


def test_max_steps_caps_before_fraction_of_and_keeps_other_draws() -> None:
    spec = load_spec("paper-synthetic-laptop")
    derived = ("eval", "checkpoint_every", "diagnostics_every", "total_steps")
    for full, capped in zip(
        spec.sample(60, seed=4), spec.sample(60, seed=4, max_steps=3000), strict=True
    ):
        steps = capped.config["total_steps"]
        assert steps == min(full.config["total_steps"], 3000)
        assert capped.config["eval"]["every"] == max(1, round(steps * 0.1))
        assert capped.config["checkpoint_every"] == max(100, round(steps * 0.25))
        assert capped.config["diagnostics_every"] == max(1, round(steps * 0.05))
        assert capped.meta == full.meta
        same = {k: v for k, v in full.config.items() if k not in derived}
        assert same == {k: v for k, v in capped.config.items() if k not in derived}


def test_max_steps_converts_steps_per_task() -> None:
    spec = _spec(fixed={"steps_per_task": 1000}, grid={"benchmark.num_tasks": [2, 8]})
    for run in spec.sample(4, seed=0, max_steps=4000):
        assert "steps_per_task" not in run.config
        tasks = run.config["benchmark"]["num_tasks"]
        assert run.config["total_steps"] == min(1000 * tasks, 4000)
    assert all(r.config["steps_per_task"] == 1000 for r in spec.sample(4, seed=0))


def test_max_steps_caps_the_default_budget() -> None:
    (run,) = _spec().sample(1, seed=0, max_steps=500)
    assert run.config["total_steps"] == 500  # the default is 20,000


# --- round trip --------------------------------------------------------------------------------


def test_to_dict_round_trips_every_kind() -> None:
    spec = _spec(
        description="all kinds",
        fixed={"sac.lr": "1e-3", "model.context_size": {"value": 9, "when": {"method": "3rl"}}},
        grid={"meta.regime": ["cl", "mtl"]},
        search={
            "method": [
                {"choice": ["er", "3rl"], "when": {"meta.regime": "cl"}},
                {"choice": ["mtl"]},
            ],
            "sac.gamma": {"uniform": [0.9, 0.99]},
            "sac.batch_size": {"int_uniform": [2, 8]},
            "sac.alpha": {"log_uniform": ["1e-3", 1]},
            "model.hidden_sizes": {"choice": [[8, 8]], "weights": [1]},
            "eval.every": {"fraction_of": "total_steps", "fraction": 0.1, "min": 10},
        },
    )
    data = spec.to_dict()
    assert data["fixed"]["sac.lr"] == 0.001  # coerced from the string YAML makes of 1e-3
    assert data["fixed"]["model.context_size"] == {"value": 9, "when": {"method": ["3rl"]}}
    assert SweepSpec.from_dict(json.loads(json.dumps(data))) == spec
    assert SweepSpec.from_dict(data).sample(5, seed=1) == spec.sample(5, seed=1)


def test_load_spec_reads_a_yaml_file(tmp_path: Path) -> None:
    path = tmp_path / "mine.yaml"
    path.write_text("name: mine\ngrid:\n  benchmark.dims: [2, 3]\n")
    assert load_spec(path).sample(2, seed=0)[1].config["benchmark"]["dims"] in (2, 3)
    assert load_spec(str(path)).name == "mine"


def test_resolve_inputs_are_all_that_fills_defaults() -> None:
    """Perturbing any field outside ``_RESOLVE_INPUTS`` changes no other resolved field, so
    keying the cache of method defaults by those inputs alone is exact."""
    base = RunConfig.from_dict({"method": "er-tx", "benchmark": {"num_tasks": 3}})
    reference = resolve(base).to_dict()
    for path, kind in _FIELD_TYPES.items():
        if path in _RESOLVE_INPUTS:
            continue
        cfg = copy.deepcopy(base)
        *groups, name = path.split(".")
        owner = cfg
        for group in groups:
            owner = getattr(owner, group)
        old = getattr(owner, name)
        meta = next(f.metadata for f in dataclasses.fields(owner) if f.name == name)
        if "choices" in meta:
            new: Any = next(c for c in meta["choices"] if c != old)
        elif kind is int:
            new = (old or 0) + 1
        elif kind is float:
            new = 0.5 if old is None else old / 2
        else:
            new = [7] if path == "model.hidden_sizes" else ["tensorboard"]
        setattr(owner, name, new)
        changed = resolve(cfg).to_dict()
        flat_ref, flat_new = _flat(reference), _flat(changed)
        flat_ref.pop(path), flat_new.pop(path)
        assert flat_ref == flat_new, path


def _flat(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


# --- errors ------------------------------------------------------------------------------------


def test_invalid_sample_names_index_values_and_field() -> None:
    spec = _spec(grid={"total_steps": [2, 100]}, fixed={"benchmark.num_tasks": 4})
    with pytest.raises(ConfigError) as err:
        spec.sample(2, seed=0)
    message = str(err.value)
    assert message.startswith("sweep spec t: sample ") and "\n" not in message
    assert "total_steps=2" in message and "total_steps: 2 steps cannot be split" in message


@pytest.mark.parametrize(
    ("sections", "expected"),
    [
        (
            {"search": {"sac.lr": {"log_uniform": [0, 1]}}},
            "sweep spec t: search.sac.lr: log_uniform needs 0 < low < high, got [0, 1]",
        ),
        (
            {"search": {"sac.gamma": {"uniform": [0.99, 0.9]}}},
            "search.sac.gamma: uniform needs numbers low < high",
        ),
        (
            {"search": {"sac.gamma": {"uniform": [0.9]}}},
            "search.sac.gamma: uniform needs numbers low < high",
        ),
        (
            {"search": {"sac.batch_size": {"int_uniform": [2.5, 10]}}},
            "search.sac.batch_size: int_uniform needs integers low < high",
        ),
        (
            {"search": {"sac.batch_size": {"uniform": [2, 10]}}},
            "search.sac.batch_size: uniform draws real numbers, but sac.batch_size takes int",
        ),
        (
            {"search": {"method": {"choice": []}}},
            "search.method: choice needs a non-empty list of values",
        ),
        (
            {"search": {"method": {"choice": ["er", "3rl"], "weights": [1]}}},
            "search.method: weights needs 2 non-negative numbers",
        ),
        (
            {"search": {"method": {"choice": ["er", "3rl"], "weights": [1, -1]}}},
            "search.method: weights needs 2 non-negative numbers",
        ),
        (
            {"search": {"method": {"choice": ["er", "nope"]}}},
            "search.method: unknown method 'nope'",
        ),
        (
            {"search": {"sac.lrr": {"uniform": [0, 1]}}},
            "search.sac.lrr: unknown key; did you mean 'sac.lr'?",
        ),
        (
            {"search": {"eval.every": {"fraction_of": "total_step", "fraction": 0.1}}},
            "search.eval.every.fraction_of: unknown key; did you mean 'total_steps'?",
        ),
        (
            {"search": {"eval.every": {"fraction_of": "method", "fraction": 0.1}}},
            "search.eval.every: fraction_of needs a numeric key, method is not one",
        ),
        (
            {"search": {"eval.every": {"fraction_of": "total_steps", "fraction": 0}}},
            "search.eval.every: fraction needs a number > 0",
        ),
        (
            {"search": {"sac.lr": {"choice": [0.1], "uniform": [0, 1]}}},
            "search.sac.lr: needs exactly one of choice, uniform",
        ),
        (
            {"search": {"sac.lr": {"choice": [0.1], "wieghts": [1]}}},
            "search.sac.lr: unknown option(s) ['wieghts'] for choice",
        ),
        (
            {"grid": {"benchmark.dims": [0, 2]}},
            "grid.benchmark.dims: 0 is out of range (must be >= 1)",
        ),
        ({"grid": {"benchmark.dims": 2}}, "grid.benchmark.dims: needs a non-empty list of values"),
        ({"grid": {"benchmark": [2]}}, "grid.benchmark: is a group of fields"),
        ({"fixed": {"sac.lr": {"valeu": 1}}}, "fixed.sac.lr: a mapping here must be {value: X"),
        ({"fixed": {"sac": {"lr": 1, "when": {}}}}, "fixed.sac.when: unknown key"),
        ({"serch": {}}, "sweep spec t: serch: unknown section; did you mean 'search'?"),
        (
            {"fixed": {"sac.lr": 0.1}, "grid": {"sac.lr": [0.1]}},
            "grid.sac.lr: also set in fixed; give each key in one section",
        ),
        (
            {"fixed": {"total_steps": 100, "steps_per_task": 10}},
            "steps_per_task: give total_steps or steps_per_task, not both",
        ),
        (
            {"search": {"meta.a": {"choice": [1], "when": {"meta.b": 1}}}},
            "search.meta.a: reads meta.b, which no earlier entry sets",
        ),
        (
            {
                "search": {
                    "meta.a": {"choice": [1], "when": {"sac.lr": 1}},
                    "sac.lr": {"choice": [1e-3]},
                }
            },
            "search.meta.a: reads sac.lr, which search.sac.lr sets later",
        ),
        (
            {
                "search": {
                    "sac.lr": {"choice": [1e-3], "when": {"strategy.name": "er"}},
                    "method": {"choice": ["er", "mtl"]},
                }
            },
            "search.sac.lr: reads strategy.name from the method's defaults, which depend on method",
        ),
        (
            {"search": {"sac.lr": {"choice": [1e-3], "when": "er"}}},
            "search.sac.lr.when: needs a mapping of keys",
        ),
    ],
)
def test_bad_specs_give_one_line_errors_naming_the_field(
    sections: dict[str, Any], expected: str
) -> None:
    with pytest.raises(ConfigError) as err:
        _spec(**sections)
    message = str(err.value)
    assert expected in message and "\n" not in message
    assert message.startswith("sweep spec t: ")


def test_missing_name() -> None:
    with pytest.raises(ConfigError, match=r"^sweep spec: name: required"):
        SweepSpec.from_dict({"grid": {}})


def test_load_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"unknown spec; did you mean 'paper-synthetic'\?"):
        load_spec("paper-synthetc")
    with pytest.raises(ConfigError, match=r"nope\.yaml: file not found"):
        load_spec(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [unclosed\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml: not valid YAML"):
        load_spec(bad)
    bad.write_text("- just\n- a list\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml: must be a mapping of name"):
        load_spec(bad)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"n": -1}, "n"), ({"seed": 1.5}, "seed"), ({"max_steps": 0}, "max_steps")],
)
def test_sample_arguments_are_checked(kwargs: dict[str, Any], field: str) -> None:
    args = {"n": 1, "seed": 0, **kwargs}
    with pytest.raises(ConfigError, match=rf"^sweep spec t: {field} must be an integer"):
        _spec().sample(**args)


def test_the_spec_example_of_the_docs_loads_and_samples(tmp_path: Path) -> None:
    text = (Path(__file__).parents[1] / "docs" / "sweeps.md").read_text()
    example = text.split("```yaml\n", 1)[1].split("```", 1)[0]
    path = tmp_path / "example.yaml"
    path.write_text(example)
    runs = load_spec(path).sample(24, 0)
    assert {r.meta["regime"] for r in runs} == {"cl", "mtl"}
    assert all(r.config["eval"]["every"] == r.config["total_steps"] // 10 for r in runs)
