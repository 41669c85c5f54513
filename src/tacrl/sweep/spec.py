"""Sweep specs: a setting grid and random hyperparameter draws, sampled into run configs.

A sweep spec describes a family of runs the way the paper's synthetic study does (a grid of
settings, each run drawing its hyperparameters at random), so that a sweep of any size can be
planned from one YAML file and re-planned identically later. The format::

    name: paper-synthetic            # required
    description: "..."               # optional
    fixed:                           # config values every run gets; dotted paths or nested mappings
      benchmark.name: quadratic
      sac.tau: 0.005
      model.context_size: {value: 30, when: {model.encoder: [taskid, rnn, tx]}}
    grid:                            # the setting grid: Cartesian product of the listed values
      total_steps: [2000, 4000]
      benchmark.num_tasks: [2, 4]
      meta.regime: [cl, mtl]
    search:                          # random draws, applied in the order written
      method:                        # a list: alternatives, the first whose `when` holds applies
        - {choice: [er, 3rl, finetuning], when: {meta.regime: cl}}
        - {choice: [mtl, mtl-rnn], when: {meta.regime: mtl}}
      sac.lr: {log_uniform: [1.0e-5, 0.1]}
      sac.batch_size: {int_uniform: [2, 256]}        # inclusive bounds
      sac.gamma: {uniform: [0.9, 0.999]}
      model.hidden_sizes: {choice: [[8, 8], [16, 16]], weights: [0.5, 0.5]}   # weights normalised
      strategy.replay_cap: {choice: [1.0, 0.8, 0.5], when: {strategy.name: er}}
      model.history_length: {choice: [2, 4, 8], when: {model.encoder: [rnn, tx]}}  # list: any of
      eval.every: {fraction_of: total_steps, fraction: 0.1, min: 10}

Keys are dotted :class:`~tacrl.config.RunConfig` paths (``method``, ``seed``, ``sac.lr``, ...)
or ``meta.<name>`` sweep variables, which are no config field: each run records them, and
``when`` conditions can read them. Each key is set by one section only; ``total_steps`` and
``steps_per_task`` exclude each other. Literal values are checked (and coerced, e.g. ``"1e-3"``
to a float) against their field when the spec loads; a list-valued field's choices and ``when``
values are lists of lists.

Per run, entries apply in this order: the ``fixed`` entries without ``when``, the run's grid
cell, the ``search`` entries in the order written, then the ``fixed`` entries with ``when``
(last, so that their condition can read drawn values such as the method).

- ``choice`` picks one of its values (``weights`` optional, non-negative, normalised);
  ``uniform`` and ``log_uniform`` draw a real number between two bounds (``0 < low`` for
  ``log_uniform``), ``int_uniform`` an integer between two bounds, both included.
  ``fraction_of`` derives an integer from a numeric key set earlier, without randomness:
  ``int(max(min, round(value * fraction)))`` (``min`` defaults to 1).
- A ``when`` maps keys to a value or a list of allowed values; it holds when all of them hold.
  The value of a key is the run's own value if an earlier entry set it, else (for a config
  field) the value the method's defaults give it: the field of
  ``resolve(RunConfig.from_dict(values so far))``, so ``strategy.name``, ``model.encoder`` and
  ``model.head`` follow from ``method``. An entry whose ``when`` fails is skipped (the field
  keeps its default); of a list of alternatives the first that holds applies.
- A condition or ``fraction_of`` may only read keys settled before it: a key that a later entry
  sets, or a default that depends on one (on ``method``, ``benchmark.*``, ``total_steps``,
  ``sac.auto_entropy``, ...), is refused when the spec loads, since it would read a stale value.

:meth:`SweepSpec.sample` turns a spec into ``n`` validated runs (:class:`SampledRun`): run ``i``
takes grid cell ``order[i % C]`` of the ``C`` cells, each pass over the cells in a fresh seeded
permutation, so any ``n`` covers the grid as evenly as possible; its draws come from a generator
of its own, seeded by ``(seed, i)``, so a sweep's first ``m`` runs are those of a sweep of ``m``.
"""

from __future__ import annotations

import bisect
import copy
import dataclasses
import difflib
import functools
import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from importlib import resources
from itertools import accumulate
from pathlib import Path
from typing import Any, get_args, get_type_hints

import numpy as np
import yaml

from tacrl.config import RunConfig, check_fields, set_by_path
from tacrl.errors import ConfigError
from tacrl.registry import get_method, resolve

SECTIONS = ("name", "description", "fixed", "grid", "search")
DISTRIBUTIONS = ("choice", "uniform", "log_uniform", "int_uniform", "fraction_of")
_OPTIONS = {"choice": ("weights",), "fraction_of": ("fraction", "min")}

# The fields resolve() reads to fill the defaults of others (method -> strategy/encoder/head,
# benchmark -> task count and SAC family, head -> head count, ...; see tacrl.registry.resolve).
# A default a `when` reads depends on these only, so they key the cache of resolutions, and a
# spec must set them before a condition reads a default.
_RESOLVE_INPUTS = frozenset(
    {
        "method",
        "task_info",
        "total_steps",
        "steps_per_task",
        "benchmark.name",
        "benchmark.num_tasks",
        "benchmark.env_ids",
        "strategy.name",
        "model.encoder",
        "model.head",
        "model.num_heads",
        "sac.auto_entropy",
        "sac.alpha",
        "sac.max_grad_norm",
    }
)


def _leaf_types(cls: type, prefix: str = "") -> dict[str, Any]:
    """Every leaf field of the dataclass ``cls`` as dotted path -> its type without ``None``."""
    out: dict[str, Any] = {}
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint):
            out.update(_leaf_types(hint, f"{prefix}{f.name}."))
            continue
        args = get_args(hint)
        if type(None) in args:
            hint = next(a for a in args if a is not type(None))
        out[f"{prefix}{f.name}"] = hint
    return out


_FIELD_TYPES = _leaf_types(RunConfig)
_GROUPS = frozenset(path.split(".")[0] for path in _FIELD_TYPES if "." in path) | {"meta"}


@dataclass(frozen=True)
class SampledRun:
    """One run of a sweep: its index, its config (nested, for ``RunConfig.from_dict``) and its
    ``meta.*`` sweep variables (keys without the prefix). Contents are JSON-serialisable."""

    index: int
    config: dict[str, Any]
    meta: dict[str, Any]


# A condition: (key, allowed values) pairs, all of which must hold.
_When = tuple[tuple[str, tuple[Any, ...]], ...]


@dataclass(frozen=True)
class _Draw:
    """One way of giving a key its value: a constant (``value``, from ``fixed``), a random
    draw (``choice``, ``uniform``, ``log_uniform``, ``int_uniform``) or ``fraction_of``."""

    kind: str
    values: tuple[Any, ...] = ()  # value: (the value,); choice: the options
    weights: tuple[float, ...] | None = None
    bounds: tuple[float, float] = (0.0, 0.0)
    source: str = ""  # fraction_of: the key read
    fraction: float = 0.0
    minimum: float = 1
    when: _When = ()

    def holds(self, value_of: Callable[[str], Any]) -> bool:
        """Whether every condition of ``when`` holds for the run's values."""
        return all(value_of(key) in allowed for key, allowed in self.when)

    def draw(self, rng: np.random.Generator, value_of: Callable[[str], Any]) -> Any:
        """This entry's value for one run; only the random kinds consume ``rng``."""
        low, high = self.bounds
        if self.kind == "value":
            return self.values[0]
        if self.kind == "choice":
            if self.weights is None:
                return self.values[int(rng.integers(len(self.values)))]
            cumulative = list(accumulate(self.weights))
            index = bisect.bisect_right(cumulative, rng.random() * cumulative[-1])
            return self.values[min(index, len(self.values) - 1)]
        if self.kind == "uniform":
            return float(rng.uniform(low, high))
        if self.kind == "log_uniform":
            return float(math.exp(rng.uniform(math.log(low), math.log(high))))
        if self.kind == "int_uniform":
            return int(rng.integers(int(low), int(high) + 1))
        value = value_of(self.source)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"fraction_of {self.source} needs a number, got {value!r}")
        return int(max(self.minimum, round(value * self.fraction)))

    def to_dict(self) -> Any:
        """The canonical YAML/JSON form of this entry (a plain value for a fixed one)."""
        when = {key: [copy.deepcopy(v) for v in allowed] for key, allowed in self.when}
        if self.kind == "value":
            value = copy.deepcopy(self.values[0])
            return {"value": value, "when": when} if when else value
        if self.kind == "choice":
            out: dict[str, Any] = {"choice": copy.deepcopy(list(self.values))}
            if self.weights is not None:
                out["weights"] = list(self.weights)
        elif self.kind == "fraction_of":
            out = {"fraction_of": self.source, "fraction": self.fraction, "min": self.minimum}
        else:
            out = {self.kind: list(self.bounds)}
        if when:
            out["when"] = when
        return out


@dataclass(frozen=True)
class SweepSpec:
    """A parsed, validated sweep spec (see the module docstring for the format).

    Build one with :func:`load_spec` or :meth:`from_dict`; ``fixed``, ``grid`` and ``search``
    hold the entries in the order written, keys dotted.
    """

    name: str
    description: str
    fixed: tuple[tuple[str, _Draw], ...]
    grid: tuple[tuple[str, tuple[Any, ...]], ...]
    search: tuple[tuple[str, tuple[_Draw, ...]], ...]

    @property
    def num_cells(self) -> int:
        """The number of grid cells (1 for a spec without a grid)."""
        return math.prod(len(values) for _, values in self.grid)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SweepSpec:
        """Parse and validate a spec mapping (as read from YAML, or from :meth:`to_dict`)."""
        return _parse(data, label=None)

    def to_dict(self) -> dict[str, Any]:
        """The canonical, JSON-serialisable form: dotted keys, coerced values, ``when`` values
        as lists; :meth:`from_dict` of it gives an equal spec, so a manifest can store it and
        compare it with the spec a later plan uses."""
        return {
            "name": self.name,
            "description": self.description,
            "fixed": {key: draw.to_dict() for key, draw in self.fixed},
            "grid": {key: copy.deepcopy(list(values)) for key, values in self.grid},
            "search": {
                key: draws[0].to_dict() if len(draws) == 1 else [d.to_dict() for d in draws]
                for key, draws in self.search
            },
        }

    def sample(self, n: int, seed: int, max_steps: int | None = None) -> list[SampledRun]:
        """``n`` validated runs of this sweep, the same for the same ``(n, seed)``; the first
        ``m`` of them are those of ``sample(m, seed)``.

        Run ``i`` gets ``config.seed = i`` unless the spec sets ``seed``. ``max_steps`` caps
        ``total_steps`` (a spec's ``steps_per_task`` becomes ``total_steps = steps_per_task x
        tasks``, capped) as soon as it is set, so later entries such as ``fraction_of`` see the
        capped value; it consumes no randomness, so the other draws are those of the uncapped
        sweep unless a condition reads the step budget. Every config is checked with
        :func:`tacrl.registry.resolve`; the first invalid one raises a ConfigError naming its
        index, its values and the field at fault.
        """
        for arg, value, lowest in (("n", n, 0), ("seed", seed, 0), ("max_steps", max_steps, 1)):
            if value is None and arg == "max_steps":
                continue
            if isinstance(value, bool) or not isinstance(value, int) or value < lowest:
                raise ConfigError(
                    f"sweep spec {self.name}: {arg} must be an integer >= {lowest}, got {value!r}"
                )
        cells = self._cell_order(n, seed)
        steps = self._steps()
        resolved: dict[tuple[tuple[str, Any], ...], RunConfig] = {}
        try:
            return [
                self._sample_one(i, cells[i], seed, max_steps, steps, resolved) for i in range(n)
            ]
        except ConfigError as exc:
            raise ConfigError(f"sweep spec {self.name}: {exc}") from None

    def _steps(self) -> list[tuple[str, str, tuple[_Draw, ...]]]:
        """The entries applied after the fixed values and the grid cell, in order, as
        (where, key, alternatives): the search, then the fixed entries with ``when``."""
        steps = [(f"search.{key}", key, draws) for key, draws in self.search]
        return steps + [(f"fixed.{key}", key, (draw,)) for key, draw in self.fixed if draw.when]

    def _cell_order(self, n: int, seed: int) -> list[int]:
        """The grid cell of each of ``n`` runs: passes over all cells, each in a fresh
        permutation drawn from a stream of its own (so it does not depend on ``n``)."""
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1,)))
        order: list[int] = []
        while len(order) < n:
            order.extend(int(c) for c in rng.permutation(self.num_cells))
        return order[:n]

    def _cell(self, index: int) -> list[tuple[str, Any]]:
        """The (key, value) pairs of grid cell ``index``, in ``itertools.product`` order."""
        pairs = []
        for key, values in reversed(self.grid):
            index, digit = divmod(index, len(values))
            pairs.append((key, values[digit]))
        return pairs[::-1]

    def _sample_one(
        self,
        i: int,
        cell: int,
        seed: int,
        max_steps: int | None,
        steps: list[tuple[str, str, tuple[_Draw, ...]]],
        resolved: dict[tuple[tuple[str, Any], ...], RunConfig],
    ) -> SampledRun:
        """Run ``i``: the fixed values and grid cell ``cell``, then ``steps`` in order, drawn
        from the run's own generator; ``resolved`` caches method defaults across runs, keyed
        by the values they depend on (``_RESOLVE_INPUTS``)."""
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0, i)))
        current: dict[str, Any] = {"seed": i}

        def value_of(key: str) -> Any:
            if key in current:
                return current[key]
            if key.startswith("meta."):
                return None
            inputs = tuple(
                sorted((k, _freeze(v)) for k, v in current.items() if k in _RESOLVE_INPUTS)
            )
            if inputs not in resolved:
                try:
                    resolved[inputs] = resolve(RunConfig.from_dict(_nest(dict(inputs))))
                except ConfigError as exc:
                    raise ConfigError(
                        f"sample {i}: the defaults of {_show(current)} cannot be resolved: {exc}"
                    ) from None
            value = functools.reduce(getattr, key.split("."), resolved[inputs])
            if key == "total_steps" and max_steps is not None:
                value = min(value, max_steps)
            return value

        def cap() -> None:
            # Applied whenever an entry is set: total_steps is capped before anything reads it.
            if max_steps is None:
                return
            if current.get("steps_per_task") is not None:
                per_task = current.pop("steps_per_task")
                current["total_steps"] = per_task * value_of("benchmark.num_tasks")
            if current.get("total_steps") is not None:
                current["total_steps"] = min(current["total_steps"], max_steps)

        current.update((key, draw.values[0]) for key, draw in self.fixed if not draw.when)
        current.update(self._cell(cell))
        cap()
        for where, key, draws in steps:
            for draw in draws:
                if draw.holds(value_of):
                    try:
                        current[key] = draw.draw(rng, value_of)
                    except ConfigError as exc:
                        raise ConfigError(f"sample {i}: {where}: {exc}") from None
                    cap()
                    break
        if max_steps is not None and current.get("total_steps") is None:
            current.pop("total_steps", None)
            current["total_steps"] = value_of("total_steps")  # the default budget, capped
        config = _nest({k: v for k, v in current.items() if not k.startswith("meta.")})
        try:
            resolve(RunConfig.from_dict(config))
        except ConfigError as exc:
            raise ConfigError(f"sample {i} ({_show(current)}) is invalid: {exc}") from None
        meta = {k[5:]: copy.deepcopy(v) for k, v in current.items() if k.startswith("meta.")}
        return SampledRun(index=i, config=config, meta=meta)


def _freeze(value: Any) -> Any:
    """``value`` with lists as tuples, to key a cache."""
    return tuple(_freeze(v) for v in value) if isinstance(value, (list, tuple)) else value


def _nest(flat: Mapping[str, Any]) -> dict[str, Any]:
    """A nested config mapping from dotted keys (values copied)."""
    nested: dict[str, Any] = {}
    for key, value in flat.items():
        set_by_path(nested, key, copy.deepcopy(value))
    return nested


def _show(current: Mapping[str, Any]) -> str:
    """A run's values so far, on one line, for error messages."""
    return ", ".join(f"{key}={value!r}" for key, value in current.items())


# --- parsing -------------------------------------------------------------------------------


def _parse(data: Any, label: str | None) -> SweepSpec:
    """Validate a spec mapping; every error is one line, prefixed with the spec's name (or
    ``label``, the file, while the name is unknown)."""
    name = data.get("name") if isinstance(data, Mapping) else None
    shown = name if isinstance(name, str) and name else label
    try:
        return _parse_sections(data)
    except ConfigError as exc:
        prefix = f"sweep spec {shown}" if shown else "sweep spec"
        raise ConfigError(f"{prefix}: {exc}") from None


def _parse_sections(data: Any) -> SweepSpec:
    if not isinstance(data, Mapping):
        raise ConfigError(f"must be a mapping of {', '.join(SECTIONS)}, got {type(data).__name__}")
    for key in data:
        if key not in SECTIONS:
            close = difflib.get_close_matches(str(key), SECTIONS, n=1)
            hint = f"; did you mean '{close[0]}'?" if close else ""
            raise ConfigError(f"{key}: unknown section{hint} (valid: {', '.join(SECTIONS)})")
    name, description = data.get("name"), data.get("description", "")
    if not isinstance(name, str) or not name:
        raise ConfigError("name: required, a non-empty string")
    if not isinstance(description, str):
        raise ConfigError(f"description: must be a string, got {description!r}")

    fixed = []
    for key, raw in _flatten("fixed", data.get("fixed")).items():
        where = f"fixed.{key}"
        when: _When = ()
        if isinstance(raw, Mapping):
            if "value" not in raw or set(raw) - {"value", "when"}:
                raise ConfigError(f"{where}: a mapping here must be {{value: X, when: {{...}}}}")
            when = _parse_when(raw.get("when"), where)
            raw = raw["value"]
        fixed.append((key, _Draw("value", values=(_literal(key, raw, where),), when=when)))

    grid = []
    for key, raw in _flatten("grid", data.get("grid")).items():
        if not isinstance(raw, list) or not raw:
            raise ConfigError(f"grid.{key}: needs a non-empty list of values, got {raw!r}")
        grid.append((key, tuple(_literal(key, v, f"grid.{key}") for v in raw)))

    search = []
    for key, raw in _flatten("search", data.get("search")).items():
        where = f"search.{key}"
        alternatives = raw if isinstance(raw, list) else [raw]
        if not alternatives or not all(isinstance(a, Mapping) for a in alternatives):
            raise ConfigError(
                f"{where}: needs a distribution mapping (one of {', '.join(DISTRIBUTIONS)}) "
                "or a non-empty list of them"
            )
        search.append((key, tuple(_parse_draw(key, a, where) for a in alternatives)))

    spec = SweepSpec(name, description, tuple(fixed), tuple(grid), tuple(search))
    _check_order(spec)
    return spec


def _flatten(section: str, data: Any, prefix: str = "") -> dict[str, Any]:
    """The entries of a section as dotted key -> raw entry, from dotted keys or nested
    mappings of groups (``benchmark: {name: quadratic}``); keys are checked as they come."""
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{section}: expected a mapping of keys to entries")
    out: dict[str, Any] = {}
    for key, value in data.items():
        path = f"{prefix}{key}"
        if path in _GROUPS:
            if not isinstance(value, Mapping):
                raise ConfigError(
                    f"{section}.{path}: is a group of fields; give a mapping or dotted keys "
                    f"such as {path}.<field>"
                )
            inner = _flatten(section, value, f"{path}.")
        else:
            _check_key(path, f"{section}.{path}")
            inner = {path: value}
        for k, v in inner.items():
            if k in out:
                raise ConfigError(f"{section}.{k}: given twice")
            out[k] = v
    return out


def _check_key(key: str, where: str) -> None:
    """Refuse a key that is neither a RunConfig field nor ``meta.<name>``, with a suggestion."""
    if key.startswith("meta."):
        if key == "meta." or "." in key[5:]:
            raise ConfigError(f"{where}: a sweep variable is meta.<name>, one word after meta.")
        return
    if key not in _FIELD_TYPES:
        close = difflib.get_close_matches(key, list(_FIELD_TYPES), n=1)
        hint = f"; did you mean '{close[0]}'?" if close else ""
        raise ConfigError(
            f"{where}: unknown key{hint} (keys are RunConfig fields such as sac.lr, or meta.<name>)"
        )


def _literal(key: str, value: Any, where: str) -> Any:
    """``value`` checked (and coerced) as a value of ``key``: a RunConfig field's type and
    range, or for a sweep variable any JSON value but a mapping."""
    if isinstance(value, Mapping):
        raise ConfigError(f"{where}: values are numbers, strings, booleans or lists, not mappings")
    if key.startswith("meta."):
        try:
            json.dumps(value)
        except TypeError:
            raise ConfigError(f"{where}: {value!r} is not a JSON value") from None
        return value
    nested: dict[str, Any] = {}
    set_by_path(nested, key, value)
    try:
        cfg = RunConfig.from_dict(nested)
        check_fields(cfg)
        if key == "method":  # the one field checked by the registry, not by its metadata
            get_method(cfg.method)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {str(exc).removeprefix(key + ': ')}") from None
    return functools.reduce(getattr, key.split("."), cfg)


def _parse_when(raw: Any, where: str) -> _When:
    if raw is None:
        return ()
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{where}.when: needs a mapping of keys to a value or a list of values")
    when = []
    for key, allowed in raw.items():
        at = f"{where}.when.{key}"
        _check_key(str(key), at)
        allowed = allowed if isinstance(allowed, list) else [allowed]
        if not allowed:
            raise ConfigError(f"{at}: needs a value or a non-empty list of values")
        when.append((str(key), tuple(_literal(str(key), v, at) for v in allowed)))
    return tuple(when)


def _number(value: Any) -> float | None:
    """``value`` as a finite number (numeric strings too: YAML reads ``1e-5`` as a string),
    or None."""
    if isinstance(value, bool):
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def _parse_draw(key: str, raw: Mapping[str, Any], where: str) -> _Draw:
    kinds = [k for k in DISTRIBUTIONS if k in raw]
    if len(kinds) != 1:
        raise ConfigError(
            f"{where}: needs exactly one of {', '.join(DISTRIBUTIONS)}, got keys {list(raw)}"
        )
    kind = kinds[0]
    allowed = {kind, "when", *_OPTIONS.get(kind, ())}
    if set(raw) - allowed:
        raise ConfigError(
            f"{where}: unknown option(s) {sorted(map(str, set(raw) - allowed))} for {kind} "
            f"(allowed: {', '.join(sorted(allowed))})"
        )
    when = _parse_when(raw.get("when"), where)
    arg = raw[kind]
    field_type = None if key.startswith("meta.") else _FIELD_TYPES[key]

    if kind == "choice":
        if not isinstance(arg, list) or not arg:
            raise ConfigError(f"{where}: choice needs a non-empty list of values, got {arg!r}")
        values = tuple(_literal(key, v, where) for v in arg)
        weights = raw.get("weights")
        if weights is not None:
            numbers = [_number(w) for w in weights] if isinstance(weights, list) else []
            if (
                len(numbers) != len(values)
                or any(w is None or w < 0 for w in numbers)
                or not any(numbers)
            ):
                raise ConfigError(
                    f"{where}: weights needs {len(values)} non-negative numbers (one per "
                    f"choice, not all 0), got {weights!r}"
                )
            weights = tuple(numbers)
        return _Draw(kind, values=values, weights=weights, when=when)

    if kind == "fraction_of":
        source = str(arg)
        _check_key(source, f"{where}.fraction_of")
        if not source.startswith("meta.") and _FIELD_TYPES[source] not in (int, float):
            raise ConfigError(f"{where}: fraction_of needs a numeric key, {source} is not one")
        fraction, minimum = _number(raw.get("fraction")), raw.get("min", 1)
        if fraction is None or fraction <= 0:
            raise ConfigError(f"{where}: fraction needs a number > 0, got {raw.get('fraction')!r}")
        if isinstance(minimum, bool) or not isinstance(minimum, (int, float)):
            raise ConfigError(f"{where}: min needs a number, got {minimum!r}")
        if field_type not in (None, int, float):
            raise ConfigError(f"{where}: fraction_of gives an integer, {key} is not numeric")
        return _Draw(kind, source=source, fraction=fraction, minimum=minimum, when=when)

    if kind == "int_uniform":
        integers = isinstance(arg, list) and len(arg) == 2
        integers = integers and all(isinstance(b, int) and not isinstance(b, bool) for b in arg)
        if not integers or not arg[0] < arg[1]:
            raise ConfigError(f"{where}: int_uniform needs integers low < high, got {arg!r}")
        low, high = arg
        numeric: tuple[type, ...] = (int, float)
    else:
        pair = isinstance(arg, list) and len(arg) == 2
        low, high = [_number(b) for b in arg] if pair else (None, None)
        ordered = low is not None and high is not None and low < high
        if not ordered or (kind == "log_uniform" and low <= 0):
            need = "0 < low < high" if kind == "log_uniform" else "numbers low < high"
            raise ConfigError(f"{where}: {kind} needs {need}, got {arg!r}")
        numeric = (float,)
    if field_type is not None and field_type not in numeric:
        hint = "; use int_uniform or choice" if field_type is int else ""
        raise ConfigError(
            f"{where}: {kind} draws {'numbers' if kind == 'int_uniform' else 'real numbers'}, "
            f"but {key} takes {getattr(field_type, '__name__', field_type)} values{hint}"
        )
    for bound in (low, high):
        _literal(key, bound, where)
    return _Draw(kind, bounds=(low, high), when=when)


def _check_order(spec: SweepSpec) -> None:
    """Refuse conditions and ``fraction_of`` entries that read keys not settled before them:
    set by a later entry, or a method default depending on a later entry."""
    # Each key's setter: (position, name, always set): fixed entries without `when` and the
    # grid at 0 (they are set together), then the search entries and the fixed entries with
    # `when`, in the order they apply (see SweepSpec._steps).
    setters: dict[str, tuple[int, str, bool]] = {}
    steps: list[tuple[int, str, str, tuple[_Draw, ...]]] = []
    for key, draw in spec.fixed:
        if not draw.when:
            setters[key] = (0, "fixed", True)
    for key, _ in spec.grid:
        if key in setters:
            raise ConfigError(f"grid.{key}: also set in fixed; give each key in one section")
        setters[key] = (0, "grid", True)
    for position, (where, key, draws) in enumerate(spec._steps(), start=1):
        if key in setters:
            raise ConfigError(
                f"{where}: also set in {setters[key][1]}; give each key in one section"
            )
        setters[key] = (position, where, any(not d.when for d in draws))
        steps.append((position, where, key, draws))
    if "total_steps" in setters and "steps_per_task" in setters:
        raise ConfigError("steps_per_task: give total_steps or steps_per_task, not both")

    reads = [(position, where, key, d) for position, where, key, draws in steps for d in draws]
    for position, where, key, draw in reads:
        keys = [k for k, _ in draw.when] + ([draw.source] if draw.source else [])
        for read in keys:
            setter = setters.get(read)
            if setter is not None and setter[0] > position:
                raise ConfigError(f"{where}: reads {read}, which {setter[1]} sets later")
            if read.startswith("meta."):
                if setter is None or read == key:
                    raise ConfigError(f"{where}: reads {read}, which no earlier entry sets")
                continue
            if setter is not None and setter[2] and read != key:
                continue  # always set before: no default is read
            for needed in sorted(_RESOLVE_INPUTS & setters.keys()):
                if setters[needed][0] > position:
                    raise ConfigError(
                        f"{where}: reads {read} from the method's defaults, which depend on "
                        f"{needed}; set it before (it is set later, by {setters[needed][1]})"
                    )
    if "steps_per_task" in setters:
        position = setters["steps_per_task"][0]
        for needed in ("benchmark.name", "benchmark.num_tasks", "benchmark.env_ids"):
            if needed in setters and setters[needed][0] > position:
                raise ConfigError(
                    f"{needed}: set it before steps_per_task (a step cap converts steps_per_task "
                    "to total_steps with the number of tasks)"
                )


# --- loading -------------------------------------------------------------------------------


def _builtin_dir() -> Any:
    return resources.files("tacrl.sweep").joinpath("specs")


def _builtin_names() -> list[str]:
    return sorted(
        p.name[: -len(".yaml")] for p in _builtin_dir().iterdir() if p.name.endswith(".yaml")
    )


def builtin_specs() -> dict[str, str]:
    """The built-in specs (``src/tacrl/sweep/specs``): name -> description."""
    return {name: load_spec(name).description for name in _builtin_names()}


def load_spec(source: str | Path) -> SweepSpec:
    """The spec in YAML file ``source``, or the built-in spec of that name."""
    path = Path(source)
    if path.is_file():
        try:
            data = yaml.safe_load(path.read_text())
        except yaml.YAMLError as exc:
            raise ConfigError(
                f"sweep spec {path}: not valid YAML ({exc.__class__.__name__})"
            ) from None
        return _parse(data, label=str(path))
    names = _builtin_names()
    if str(source) in names:
        text = _builtin_dir().joinpath(f"{source}.yaml").read_text()
        return _parse(yaml.safe_load(text), label=str(source))
    if path.suffix in (".yaml", ".yml") or len(path.parts) > 1:
        raise ConfigError(f"sweep spec {source}: file not found")
    close = difflib.get_close_matches(str(source), names, n=1)
    hint = f"; did you mean '{close[0]}'?" if close else ""
    raise ConfigError(
        f"sweep spec {source}: unknown spec{hint} (built-in: {', '.join(names)}; "
        "or give the path of a YAML file)"
    )
