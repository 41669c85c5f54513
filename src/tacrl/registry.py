"""The method table: every named method of the paper as a (strategy, encoder, head) triple.

``resolve`` turns a user's :class:`~tacrl.config.RunConfig` into a concrete one: fields left at
``None`` take the method's defaults, every value is range-checked and impossible combinations are
refused, all before any work starts.

Per-method defaults follow the paper's Meta-World table: gradient-norm clipping 1 in continual and
multi-task runs (10 with multi-head models) and none for Independent; automatic entropy tuning on
in continual runs and off in multi-task runs. Explicit user values always win.
"""

from __future__ import annotations

import copy
import difflib
from dataclasses import dataclass

from tacrl.config import RunConfig, check_fields
from tacrl.errors import ConfigError


@dataclass(frozen=True)
class MethodSpec:
    """One named method: which strategy trains which model."""

    name: str
    strategy: str
    encoder: str
    head: str
    description: str

    @property
    def task_aware(self) -> bool:
        """True when the method observes the task ID (TaskID input or task-selected heads)."""
        return self.encoder == "taskid" or self.head == "multi"

    @property
    def setting(self) -> str:
        """``MTL`` for multi-task training, ``CL`` for a task sequence."""
        return "MTL" if self.strategy == "mtl" else "CL"


METHODS: dict[str, MethodSpec] = {
    m.name: m
    for m in [
        MethodSpec(
            "finetuning", "finetuning", "none", "single", "SAC fine-tuned on each task in turn"
        ),
        MethodSpec("er", "er", "none", "single", "experience replay with a replay cap"),
        MethodSpec("er-taskid", "er", "taskid", "single", "ER with the one-hot task ID as input"),
        MethodSpec(
            "3rl", "er", "rnn", "single", "replay-based recurrent RL: ER + GRU history encoder"
        ),
        MethodSpec("mtl", "mtl", "none", "single", "multi-task SAC, tasks round-robin"),
        MethodSpec("mtl-taskid", "mtl", "taskid", "single", "multi-task SAC with the task ID"),
        MethodSpec("mtl-rnn", "mtl", "rnn", "single", "multi-task SAC with a GRU history encoder"),
    ]
}


# ``--model`` shorthands: the (encoder, head) pair each names.
MODELS: dict[str, tuple[str, str]] = {
    "mlp": ("none", "single"),
    "taskid": ("taskid", "single"),
    "rnn": ("rnn", "single"),
}


def get_method(name: str) -> MethodSpec:
    """The registry row for ``name``, or a ConfigError listing the valid names."""
    if name not in METHODS:
        close = difflib.get_close_matches(name, list(METHODS), n=1)
        hint = f"; did you mean '{close[0]}'?" if close else ""
        raise ConfigError(f"method: unknown method {name!r}{hint} (valid: {', '.join(METHODS)})")
    return METHODS[name]


def is_task_aware(encoder: str, head: str) -> bool:
    """Whether a model with this encoder and head observes the task ID."""
    return encoder == "taskid" or head == "multi"


def resolve(config: RunConfig) -> RunConfig:
    """Return a validated copy of ``config`` with every method default filled in."""
    check_fields(config)
    method = get_method(config.method)
    cfg = copy.deepcopy(config)
    cfg.strategy.name = cfg.strategy.name or method.strategy
    cfg.model.encoder = cfg.model.encoder or method.encoder
    cfg.model.head = cfg.model.head or method.head
    if cfg.sac.auto_entropy is None:
        cfg.sac.auto_entropy = cfg.strategy.name != "mtl"
    if cfg.sac.max_grad_norm is None:
        cfg.sac.max_grad_norm = 10.0 if cfg.model.head == "multi" else 1.0

    bench = cfg.benchmark
    if bench.name == "gym":
        if not bench.env_ids:
            raise ConfigError(
                "benchmark.env_ids: the gym benchmark needs env ids (--tasks ID1,ID2,...)"
            )
        bench.num_tasks = len(bench.env_ids)
    elif bench.env_ids:
        raise ConfigError(
            f"benchmark.env_ids: only the gym benchmark takes env ids, not {bench.name!r}"
        )
    if bench.name == "quadratic" and bench.episode_length is None:
        bench.episode_length = 100
    if cfg.total_steps < bench.num_tasks:
        raise ConfigError(
            f"total_steps: {cfg.total_steps} steps cannot be split over {bench.num_tasks} tasks "
            "(need total_steps >= number of tasks)"
        )
    if not cfg.model.hidden_sizes or any(h < 1 for h in cfg.model.hidden_sizes):
        raise ConfigError(
            "model.hidden_sizes: need one or more positive layer widths, "
            f"got {cfg.model.hidden_sizes}"
        )
    check_fields(cfg)
    return cfg
