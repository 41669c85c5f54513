"""Run configuration: typed dataclasses, range checks, YAML round-trip.

A run is described by one :class:`RunConfig`. Fields left at ``None`` are filled from the chosen
method's defaults (see :mod:`tacrl.registry`) by :func:`tacrl.registry.resolve`; the resolved
config, with every value concrete, is what a run directory records.

Every field's allowed range or choices live next to its definition (``metadata``), so
validation, the error messages and the docs cannot drift apart.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

import yaml

from tacrl.errors import ConfigError

BENCHMARKS = ("quadratic", "gym", "cw10", "cw20", "mw20", "mt10", "metaworld")
ENCODERS = ("none", "taskid", "rnn", "tx")
GRU_KERNELS = ("auto", "fused", "python")  # model.gru_kernel, model.tx_kernel (fused_gru)
HEADS = ("single", "multi", "tamh")
STRATEGIES = ("finetuning", "er", "mtl", "independent", "er-ta")
TASK_INFO = ("aware", "agnostic", "none")
DEVICES = ("cpu", "cuda", "auto")
UPDATE_ORDERS = ("joint", "sequential")


def _range(lo: float, hi: float = math.inf) -> dict[str, Any]:
    return {"range": (lo, hi)}


def _choices(*values: str) -> dict[str, Any]:
    return {"choices": values}


@dataclass
class BenchmarkConfig:
    """Which tasks, in which order.

    ``num_tasks`` and ``dims`` define a ``quadratic`` sequence; ``env_ids`` lists the gymnasium
    env ids of a ``gym`` sequence or the task names of a custom ``metaworld`` one (``cw10``,
    ``cw20``, ``mw20`` and ``mt10`` have fixed lists). ``episode_length`` defaults to 100 for
    quadratic, 200 for Continual World and 500 for other Meta-World benchmarks.
    """

    name: str = field(default="quadratic", metadata=_choices(*BENCHMARKS))
    num_tasks: int = field(default=4, metadata=_range(1))
    dims: int = field(default=2, metadata=_range(1))
    task_seed: int = field(default=0, metadata=_range(0))
    env_ids: list[str] = field(default_factory=list)
    episode_length: int | None = field(default=None, metadata=_range(1))


@dataclass
class ModelConfig:
    """What the networks see: a context encoder, a trunk MLP and an output head.

    ``num_heads`` is the head count of ``multi``/``tamh`` heads (default: the number of tasks).
    ``tx_*`` configure the transformer encoder. ``gru_kernel`` picks how the RNN encoder's
    recurrence runs (same equations, rounding apart): ``fused``, the C++ kernel of
    :mod:`tacrl.models.fused_gru` (built on first use); ``python``, written-out torch ops;
    ``auto``, fused where it builds, else python with a warning. ``tx_kernel`` likewise for the
    front of the transformer encoder's layer (:mod:`tacrl.models.fused_attention`), and
    ``trunk_kernel`` for the actor's and critics' trunk MLPs
    (:func:`tacrl.models.layers.fused_trunk`; a TaskID trunk of more than
    ``ONE_HOT_MAX_TASKS`` tasks, which adds its task's weights, keeps the torch ops).
    """

    encoder: str | None = field(default=None, metadata=_choices(*ENCODERS))
    head: str | None = field(default=None, metadata=_choices(*HEADS))
    hidden_sizes: list[int] = field(default_factory=lambda: [64, 64])
    context_size: int = field(default=30, metadata=_range(1))
    history_length: int = field(default=8, metadata=_range(1))
    num_heads: int | None = field(default=None, metadata=_range(1))
    tx_hidden_size: int = field(default=16, metadata=_range(1))
    tx_heads: int = field(default=1, metadata=_range(1))
    tx_positional: str = field(default="learned", metadata=_choices("learned", "sinusoidal"))
    tx_token_embedding: str = field(default="learned", metadata=_choices("learned", "none"))
    tx_dropout: float = field(default=0.1, metadata=_range(0.0, 0.99))
    gru_kernel: str = field(default="auto", metadata=_choices(*GRU_KERNELS))
    tx_kernel: str = field(default="auto", metadata=_choices(*GRU_KERNELS))
    trunk_kernel: str = field(default="auto", metadata=_choices(*GRU_KERNELS))


@dataclass
class StrategyConfig:
    """How data is kept and replayed across tasks.

    ``replay_cap`` (beta) bounds the share of each batch that ER draws from old tasks, and that
    ER-TA draws from all kept data rather than the ``recent_steps`` latest transitions.
    """

    name: str | None = field(default=None, metadata=_choices(*STRATEGIES))
    replay_cap: float = field(default=0.8, metadata=_range(0.0, 1.0))
    buffer_size: int = field(default=100_000, metadata=_range(1))
    recent_steps: int = field(default=1_000, metadata=_range(1))


@dataclass
class SACConfig:
    """Soft Actor-Critic. ``auto_entropy``, ``alpha`` and ``max_grad_norm`` at None take the
    defaults of the benchmark family and method (:func:`tacrl.registry.sac_defaults`); with
    automatic tuning ``alpha`` is the initial coefficient (default 1), without it the fixed one
    (default 0.2)."""

    gamma: float = field(default=0.99, metadata=_range(0.0, 1.0))
    tau: float = field(default=5e-3, metadata=_range(0.0, 1.0))
    lr: float = field(default=1e-3, metadata=_range(1e-8, 1.0))
    batch_size: int = field(default=128, metadata=_range(1))
    auto_entropy: bool | None = None
    alpha: float | None = field(default=None, metadata=_range(0.0))
    target_entropy: float | None = None  # None: -|A|, the usual heuristic
    max_grad_norm: float | None = field(default=None, metadata=_range(0.0))
    update_order: str = field(default="joint", metadata=_choices(*UPDATE_ORDERS))
    warmup_steps: int = field(default=100, metadata=_range(0))
    burnin_steps: int = field(default=100, metadata=_range(0))
    # torch.compile the loss (forward and backward): fewer, fused ops for small networks, at a
    # one-off compile of ~10 s per run. Deterministic, but rounds differently from the eager
    # default (see docs/design.md); single runs only (populations take vmap of the eager loss).
    compile: bool = False

    def initial_alpha(self) -> float:
        """``alpha``, or its default: 1 with automatic tuning (the paper's code starts from
        ``log_alpha = 0``, SB3's ``"auto"`` too), else 0.2 (the paper's code's fixed alpha)."""
        if self.alpha is not None:
            return self.alpha
        return 1.0 if self.auto_entropy else 0.2


@dataclass
class EvalConfig:
    """Deterministic evaluation on every task, on separate environments."""

    every: int = field(default=1000, metadata=_range(1))
    episodes: int = field(default=5, metadata=_range(1))


@dataclass
class RunConfig:
    """Everything a run needs. ``method`` names a row of the registry (``tacrl list``).

    The step budget is ``total_steps`` or ``steps_per_task`` times the number of tasks (give
    either; the default is 20,000 in all, or the benchmark's own steps per task for Meta-World).
    """

    method: str = "3rl"
    task_info: str | None = field(default=None, metadata=_choices(*TASK_INFO))
    seed: int = field(default=0, metadata=_range(0))
    total_steps: int | None = field(default=None, metadata=_range(1))
    steps_per_task: int | None = field(default=None, metadata=_range(1))
    device: str = field(default="cpu", metadata=_choices(*DEVICES))
    log_every: int = field(default=100, metadata=_range(1))
    # Steps between gradient-conflict / parameter-entropy rows (0: off); see tacrl.diagnostics.
    diagnostics_every: int = field(default=500, metadata=_range(0))
    checkpoint_every: int = field(default=10_000, metadata=_range(0))
    snapshot_every: int = field(default=0, metadata=_range(0))  # actor snapshots (0: none)
    loggers: list[str] = field(default_factory=list)  # also stream to: tensorboard, wandb
    torch_threads: int | None = field(default=None, metadata=_range(1))
    benchmark: BenchmarkConfig = field(default_factory=BenchmarkConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    strategy: StrategyConfig = field(default_factory=StrategyConfig)
    sac: SACConfig = field(default_factory=SACConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunConfig:
        return _build(cls, data, prefix="")

    @classmethod
    def from_yaml(cls, path: str | Path) -> RunConfig:
        return cls.from_dict(read_yaml_mapping(path))


def read_yaml_mapping(path: str | Path) -> dict[str, Any]:
    """The mapping a YAML config file holds, with one-line errors for a missing file, invalid
    YAML or anything but a mapping."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config: file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"config: {path} is not valid YAML ({exc.__class__.__name__})") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(
            f"config: {path} must hold a mapping of fields, got {type(data).__name__}"
        )
    return data


@functools.cache
def _type_hints(cls: type) -> dict[str, Any]:
    """``get_type_hints(cls)``, computed once per dataclass: evaluating the string annotations
    dominated ``RunConfig.from_dict`` (a sweep validates tens of thousands of configs)."""
    return get_type_hints(cls)


def _build(cls: type, data: dict[str, Any], prefix: str) -> Any:
    """Build dataclass ``cls`` from a mapping, refusing unknown keys with a suggestion."""
    hints = _type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in names:
            close = difflib.get_close_matches(str(key), names, n=1)
            hint = f"; did you mean '{prefix}{close[0]}'?" if close else ""
            raise ConfigError(f"{prefix}{key}: unknown key{hint} (valid: {', '.join(names)})")
        hint_type = hints[key]
        if dataclasses.is_dataclass(hint_type):
            if not isinstance(value, dict):
                raise ConfigError(f"{prefix}{key}: expected a mapping of fields")
            kwargs[key] = _build(hint_type, value, prefix=f"{prefix}{key}.")
        else:
            kwargs[key] = _coerce(value, hint_type, f"{prefix}{key}")
    return cls(**kwargs)


def _coerce(value: Any, hint: Any, name: str) -> Any:
    """Check ``value`` against the annotation ``hint`` (int/float/bool/str/list, optional)."""
    args = get_args(hint)
    if value is None:
        if type(None) in args:
            return None
        raise ConfigError(f"{name}: must not be empty")
    if type(None) in args:
        hint = next(a for a in args if a is not type(None))
    if get_origin(hint) is list:
        if isinstance(value, str):
            value = [v for v in value.split(",") if v]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{name}: expected a list")
        (item,) = get_args(hint)
        return [_coerce(v, item, name) for v in value]
    if hint is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "on", "off", "1", "0"):
            return value.lower() in ("true", "on", "1")
        raise ConfigError(f"{name}: expected true or false, got {value!r}")
    if hint is int:
        if isinstance(value, bool):
            raise ConfigError(f"{name}: expected an integer, got {value!r}")
        if isinstance(value, int):
            return value
        if isinstance(value, str) and value.strip().lstrip("+-").isdigit():
            return int(value)
        try:
            as_float = float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{name}: expected an integer, got {value!r}") from None
        if not as_float.is_integer():
            raise ConfigError(f"{name}: expected an integer, got {value!r}")
        return int(as_float)
    if hint is float:
        if isinstance(value, bool):
            raise ConfigError(f"{name}: expected a number, got {value!r}")
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{name}: expected a number, got {value!r}") from None
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{name}: unsupported value {value!r}")


def check_fields(obj: Any, prefix: str = "") -> None:
    """Check every field of a (nested) config against its declared range or choices."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            check_fields(value, prefix=f"{name}.")
            continue
        if value is None:
            continue
        if "choices" in f.metadata and value not in f.metadata["choices"]:
            raise ConfigError(
                f"{name}: unknown value {value!r} (allowed: {', '.join(f.metadata['choices'])})"
            )
        if "range" in f.metadata:
            lo, hi = f.metadata["range"]
            if not (isinstance(value, (int, float)) and lo <= value <= hi and math.isfinite(value)):
                upper = "" if math.isinf(hi) else f" and <= {hi}"
                raise ConfigError(f"{name}: {value!r} is out of range (must be >= {lo}{upper})")


def set_by_path(data: dict[str, Any], dotted: str, value: Any) -> None:
    """Set ``data["a"]["b"] = value`` for ``dotted = "a.b"`` (used by ``--set a.b=value``)."""
    keys = dotted.split(".")
    node = data
    for key in keys[:-1]:
        node = node.setdefault(key, {})
        if not isinstance(node, dict):
            raise ConfigError(f"{dotted}: '{key}' is not a group of fields")
    node[keys[-1]] = value
