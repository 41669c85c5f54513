"""The method table: every named method of the paper as a (strategy, encoder, head) triple.

``resolve`` turns a user's :class:`~tacrl.config.RunConfig` into a concrete one: fields left at
``None`` take the method's defaults, every value is range-checked and impossible combinations are
refused, all before any work starts.

SAC defaults depend on the benchmark family (:func:`sac_defaults`), from the evidence in
``docs/sac-ablation.md``: on the quadratic benchmark a fixed entropy coefficient of 0.2 without
gradient clipping; on gymnasium envs Stable-Baselines3's recipe (automatic entropy tuning from
alpha = 1, no clipping); on Meta-World the paper's table (clipping 1, 10 with multi-head models,
none for Independent; automatic tuning on in continual runs, off in multi-task runs). Explicit
user values always win.
"""

from __future__ import annotations

import copy
import difflib
from dataclasses import dataclass

from tacrl.config import BENCHMARKS, RunConfig, check_fields
from tacrl.envs.metaworld import BENCHMARK_TASKS as METAWORLD_TASKS
from tacrl.envs.metaworld import DEFAULT_EPISODE_LENGTH as METAWORLD_EPISODE_LENGTH
from tacrl.envs.metaworld import DEFAULT_STEPS_PER_TASK as METAWORLD_STEPS_PER_TASK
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
        """True when the method uses the task ID: as input, to pick a head, or (Independent)
        to pick the network."""
        return is_task_aware(self.strategy, self.encoder, self.head)

    @property
    def uses_boundaries(self) -> bool:
        """True when the strategy is told of task switches (FineTuning, ER, Independent)."""
        return uses_boundaries(self.strategy)

    @property
    def task_info(self) -> str:
        """The least task information the method needs: ``aware`` (task ID), ``agnostic``
        (task boundaries only) or ``none``."""
        return task_info_needed(self.strategy, self.encoder, self.head)

    @property
    def setting(self) -> str:
        """``MTL`` for multi-task training, ``CL`` for a task sequence (Independent included)."""
        return "MTL" if self.strategy == "mtl" else "CL"


METHODS: dict[str, MethodSpec] = {
    m.name: m
    for m in [
        MethodSpec(
            "finetuning", "finetuning", "none", "single", "SAC fine-tuned on each task in turn"
        ),
        MethodSpec(
            "finetuning-mh", "finetuning", "none", "multi", "FineTuning with one head per task"
        ),
        MethodSpec("er", "er", "none", "single", "experience replay with a replay cap"),
        MethodSpec("er-taskid", "er", "taskid", "single", "ER with the one-hot task ID as input"),
        MethodSpec("er-mh", "er", "none", "multi", "ER with one output head per task"),
        MethodSpec("er-tamh", "er", "none", "tamh", "ER, heads chosen without the task ID"),
        MethodSpec("er-tx", "er", "tx", "single", "ER with a transformer history encoder"),
        MethodSpec(
            "3rl", "er", "rnn", "single", "replay-based recurrent RL: ER + GRU history encoder"
        ),
        MethodSpec("3rl-mh", "er", "rnn", "multi", "3RL with one output head per task"),
        MethodSpec("mtl", "mtl", "none", "single", "multi-task SAC, tasks round-robin"),
        MethodSpec("mtl-taskid", "mtl", "taskid", "single", "multi-task SAC with the task ID"),
        MethodSpec("mtl-mh", "mtl", "none", "multi", "multi-task SAC with one head per task"),
        MethodSpec(
            "mtl-tamh", "mtl", "none", "tamh", "multi-task SAC, heads chosen task-agnostically"
        ),
        MethodSpec("mtl-rnn", "mtl", "rnn", "single", "multi-task SAC with a GRU history encoder"),
        MethodSpec("mtl-tx", "mtl", "tx", "single", "multi-task SAC with a transformer encoder"),
        MethodSpec("independent", "independent", "none", "single", "a fresh SAC agent per task"),
        MethodSpec("independent-rnn", "independent", "rnn", "single", "Independent with a GRU"),
        MethodSpec(
            "er-ta", "er-ta", "none", "single", "ER without boundaries: recency oversampling"
        ),
        MethodSpec("3rl-ta", "er-ta", "rnn", "single", "3RL without boundaries (ER-TA + GRU)"),
    ]
}

# ``--model`` shorthands: the (encoder, head) pair each names.
MODELS: dict[str, tuple[str, str]] = {
    "mlp": ("none", "single"),
    "taskid": ("taskid", "single"),
    "mh": ("none", "multi"),
    "tamh": ("none", "tamh"),
    "rnn": ("rnn", "single"),
    "rnn-mh": ("rnn", "multi"),
    "tx": ("tx", "single"),
}


@dataclass(frozen=True)
class BenchmarkInfo:
    """What ``tacrl list benchmarks`` shows of one benchmark: its tasks in order and the
    defaults a run of it takes (episode length, steps per task), as :func:`resolve` fills them."""

    name: str
    tasks: tuple[str, ...] | None  # None: the user names the tasks (gym, metaworld)
    episode_length: int | None  # None: each env's registered limit (gym)
    steps_per_task: int | None  # None: the default is a total over however many tasks are named
    total_steps: int
    description: str


def benchmark_table() -> list[BenchmarkInfo]:
    """Every benchmark with the defaults a run of it gets (read back from :func:`resolve`)."""
    rows = []
    about = {
        "quadratic": "Quadratic Optimization (--tasks K --dims D --task-seed S)",
        "gym": "any gymnasium envs with matching spaces (--tasks Pendulum-v1,...)",
        "cw10": "Continual World, Meta-World v3",
        "cw20": "Continual World: CW10 twice",
        "mw20": "the paper's MW20: first 20 MT50 tasks",
        "mt10": "Meta-World MT10 (multi-task)",
        "metaworld": "any Meta-World v3 task sequence (--tasks hammer,push,...)",
    }
    for name in BENCHMARKS:
        cfg = RunConfig(method="er")
        cfg.benchmark.name = name
        if name == "gym":
            cfg.benchmark.env_ids = ["Pendulum-v1"]
        elif name == "metaworld":
            cfg.benchmark.env_ids = ["reach"]
        resolved = resolve(cfg)
        bench, total = resolved.benchmark, int(resolved.total_steps or 0)
        tasks: tuple[str, ...] | None = METAWORLD_TASKS.get(name)
        if name == "quadratic":
            tasks = tuple(f"quadratic-{i}" for i in range(bench.num_tasks))
        per_task = None if tasks is None else total // len(tasks)
        rows.append(BenchmarkInfo(name, tasks, bench.episode_length, per_task, total, about[name]))
    return rows


@dataclass(frozen=True)
class SACDefaults:
    """The SAC settings a benchmark family gives a method unless the user sets them."""

    auto_entropy: bool
    max_grad_norm: float  # 0: no clipping


def sac_defaults(benchmark: str, strategy: str, head: str) -> SACDefaults:
    """Automatic entropy tuning and gradient clipping for ``strategy`` on ``benchmark``.

    - ``quadratic``: a fixed alpha = 0.2 and no clipping, for every method. In the ablation of
      ``docs/sac-ablation.md`` (2, 4, 8 dims; one task and a 3-task sequence; 10 seeds;
      FineTuning, ER and 3RL) it was the only setting without collapses where SB3 has none,
      while automatic tuning (it lets the policy's entropy collapse) and clipping at 1 (it
      shrinks the critic's steps by orders of magnitude once returns fall) made MLP SAC
      collapse on half the seeds. It
      is also one of the paper's code's own quadratic settings (``use_auto_entropy False``,
      ``alpha 0.2``, no ``grad_clip``).
    - ``gym``: Stable-Baselines3's recipe (automatic tuning from alpha = 1, no clipping), the
      SAC users of single gymnasium envs compare against; checked on Pendulum-v1 in the same
      document.
    - Meta-World (``cw10``, ``cw20``, ``mw20``, ``mt10``, ``metaworld``): the paper's table,
      not re-measured here (CPU-only machines): clipping 1, 10 with multi-head models, none for
      Independent; automatic tuning on except in multi-task runs.
    """
    if benchmark == "quadratic":
        return SACDefaults(auto_entropy=False, max_grad_norm=0.0)
    if benchmark == "gym":
        return SACDefaults(auto_entropy=True, max_grad_norm=0.0)
    clip = 0.0 if strategy == "independent" else 10.0 if head == "multi" else 1.0
    return SACDefaults(auto_entropy=strategy != "mtl", max_grad_norm=clip)


def get_method(name: str) -> MethodSpec:
    """The registry row for ``name``, or a ConfigError listing the valid names."""
    if name not in METHODS:
        close = difflib.get_close_matches(name, list(METHODS), n=1)
        hint = f"; did you mean '{close[0]}'?" if close else ""
        raise ConfigError(f"method: unknown method {name!r}{hint} (valid: {', '.join(METHODS)})")
    return METHODS[name]


def is_task_aware(strategy: str, encoder: str, head: str) -> bool:
    """Whether this (strategy, encoder, head) combination needs the task ID."""
    return strategy == "independent" or encoder == "taskid" or head == "multi"


def uses_boundaries(strategy: str) -> bool:
    """Whether the strategy must be told of task switches (see :mod:`tacrl.strategies`)."""
    from tacrl.strategies import STRATEGIES

    return STRATEGIES[strategy].uses_boundaries


def task_info_needed(strategy: str, encoder: str, head: str) -> str:
    """``aware`` if the method uses the task ID, else ``agnostic`` if it uses task
    boundaries, else ``none``."""
    if is_task_aware(strategy, encoder, head):
        return "aware"
    return "agnostic" if uses_boundaries(strategy) else "none"


# What each --task-info level allows, in increasing strictness.
_TASK_INFO_LEVELS = {"aware": 0, "agnostic": 1, "none": 2}


def resolve(config: RunConfig) -> RunConfig:
    """Return a validated copy of ``config`` with every method default filled in."""
    check_fields(config)
    method = get_method(config.method)
    cfg = copy.deepcopy(config)
    cfg.strategy.name = cfg.strategy.name or method.strategy
    cfg.model.encoder = cfg.model.encoder or method.encoder
    cfg.model.head = cfg.model.head or method.head
    family = sac_defaults(cfg.benchmark.name, cfg.strategy.name, cfg.model.head)
    if cfg.sac.auto_entropy is None:
        cfg.sac.auto_entropy = family.auto_entropy
    cfg.sac.alpha = cfg.sac.initial_alpha()
    if cfg.sac.max_grad_norm is None:
        cfg.sac.max_grad_norm = family.max_grad_norm
    if cfg.sac.auto_entropy and cfg.sac.alpha <= 0:
        raise ConfigError(
            f"sac.alpha: the initial entropy coefficient must be > 0 with automatic entropy "
            f"tuning (it is learned as log(alpha)), got {cfg.sac.alpha!r}; "
            "alpha 0 is allowed only with auto_entropy off"
        )
    needed = task_info_needed(cfg.strategy.name, cfg.model.encoder, cfg.model.head)
    if cfg.task_info is None:
        cfg.task_info = needed
    elif _TASK_INFO_LEVELS[needed] < _TASK_INFO_LEVELS[cfg.task_info]:
        if needed == "aware":
            raise ConfigError(
                f"task_info: {cfg.strategy.name} with model {cfg.model.encoder}/{cfg.model.head}"
                f" uses the task ID, which a task_info={cfg.task_info!r} run does not provide "
                "(use a non-independent strategy and a none/rnn/tx encoder with a single or tamh "
                "head, or task_info: aware)"
            )
        raise ConfigError(
            f"task_info: strategy {cfg.strategy.name!r} is told of task boundaries, which a "
            "task_info='none' run does not provide (use strategy er-ta, e.g. method er-ta or "
            "3rl-ta, or mtl; or task_info: agnostic)"
        )

    bench = cfg.benchmark
    if bench.name in ("gym", "metaworld"):
        if not bench.env_ids:
            raise ConfigError(
                f"benchmark.env_ids: the {bench.name} benchmark needs its tasks (--tasks A,B,...)"
            )
        bench.num_tasks = len(bench.env_ids)
    elif bench.env_ids:
        raise ConfigError(
            f"benchmark.env_ids: {bench.name!r} has a fixed task list; only gym and metaworld "
            "take task names"
        )
    if bench.name in METAWORLD_TASKS:
        bench.num_tasks = len(METAWORLD_TASKS[bench.name])
    if bench.episode_length is None:
        if bench.name == "quadratic":
            bench.episode_length = 100
        elif bench.name in METAWORLD_EPISODE_LENGTH:
            bench.episode_length = METAWORLD_EPISODE_LENGTH[bench.name]
    default_per_task = METAWORLD_STEPS_PER_TASK.get(bench.name)
    if cfg.total_steps is None:
        if cfg.steps_per_task is not None:
            cfg.total_steps = cfg.steps_per_task * bench.num_tasks
        elif default_per_task is not None:
            cfg.total_steps = default_per_task * bench.num_tasks
        else:
            cfg.total_steps = 20_000
    elif cfg.steps_per_task is not None and cfg.steps_per_task * bench.num_tasks != cfg.total_steps:
        raise ConfigError(
            f"steps_per_task: {cfg.steps_per_task} x {bench.num_tasks} tasks does not equal "
            f"total_steps={cfg.total_steps}; give one of the two"
        )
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
    if cfg.model.head in ("multi", "tamh"):
        if cfg.model.num_heads is None:
            cfg.model.num_heads = bench.num_tasks
        elif cfg.model.head == "multi" and cfg.model.num_heads < bench.num_tasks:
            raise ConfigError(
                f"model.num_heads: a multi-head model needs one head per task "
                f"({bench.num_tasks} tasks), got {cfg.model.num_heads}"
            )
    elif cfg.model.num_heads is not None:
        raise ConfigError(
            f"model.num_heads: only multi and tamh heads have a head count, not {cfg.model.head!r}"
        )
    if (
        cfg.model.encoder == "tx"
        and cfg.model.tx_token_embedding == "learned"
        and cfg.model.tx_hidden_size % cfg.model.tx_heads
    ):
        raise ConfigError(
            f"model.tx_heads: {cfg.model.tx_heads} attention heads must divide "
            f"model.tx_hidden_size={cfg.model.tx_hidden_size}"
        )
    check_fields(cfg)
    return cfg
