"""Population training: members compute what the same configs compute alone.

Every test runs whole runs through :class:`tacrl.population.Population` (or the CLI) and
:class:`tacrl.runner.Runner`, with tiny configs (3 quadratic tasks, a few hundred steps).
"""

from __future__ import annotations

import copy
import json
import os
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
import torch

from tacrl import buffers
from tacrl.agents.sac import SAC
from tacrl.analysis.representations import collect_contexts
from tacrl.batch import Batch
from tacrl.cli import main
from tacrl.config import RunConfig
from tacrl.errors import ConfigError, DivergenceError
from tacrl.models.encoders import ONE_HOT_MAX_TASKS
from tacrl.models.layers import MLP, EnsembleMLP
from tacrl.population import (
    Population,
    PopulationLearner,
    expand_members,
    parse_seeds,
    run_population,
)
from tacrl.registry import METHODS as METHOD_TABLE
from tacrl.runner import Runner

STEPS = 240


def _config(method: str, seed: int = 0, **changes: Any) -> RunConfig:
    cfg = RunConfig(method=method, total_steps=STEPS, seed=seed)
    cfg.benchmark.num_tasks, cfg.benchmark.dims = 3, 2
    cfg.benchmark.episode_length = 30  # boundaries (every 80 steps) cut episodes
    cfg.eval.every, cfg.eval.episodes = 80, 1
    cfg.sac.warmup_steps, cfg.sac.burnin_steps = 30, 40
    cfg.sac.batch_size = 32
    cfg.model.hidden_sizes = [16, 16]
    cfg.model.history_length = 3
    cfg.log_every = 20
    cfg.checkpoint_every = 0
    for path, value in changes.items():
        section, name = path.split("__")
        setattr(getattr(cfg, section), name, value)
    return cfg


def _solo(cfg: RunConfig) -> tuple[pd.DataFrame, pd.DataFrame]:
    result = Runner(cfg, progress=False).run()
    return result.metrics, result.train


def _assert_same(a: pd.DataFrame, b: pd.DataFrame, atol: float = 0.0, rtol: float = 1e-7) -> None:
    assert list(a.columns) == list(b.columns)
    if atol == 0.0:
        pd.testing.assert_frame_equal(a, b, check_exact=True)
    else:
        np.testing.assert_allclose(
            a.select_dtypes("number").to_numpy(),
            b.select_dtypes("number").to_numpy(),
            rtol=rtol,
            atol=atol,
        )


def _kernels_mask_lanes(agent: SAC) -> bool:
    """Whether ``agent``'s trunks run the kernels, built with masked vector registers (AVX,
    AVX-512): then a padded layer's entries get the bits of the unpadded one's."""
    trunks = [m for m in agent.nets.modules() if isinstance(m, MLP | EnsembleMLP)]
    capability = torch.backends.cpu.get_cpu_capability()
    return all(m.fused for m in trunks) and capability in ("AVX2", "AVX512")


def _run_padded(configs: list[RunConfig], exact: int) -> Population:
    """Run ``configs`` as one population: member ``exact`` (the population's shapes) gives its
    single run's numbers bit for bit, the padded others to float rounding (sums over the
    padding associate differently)."""
    population = Population(configs, progress=False)
    results = population.run()
    for index, cfg in enumerate(configs):
        metrics, train = _solo(cfg)
        tolerance = 0.0 if index == exact else 1e-2
        _assert_same(results[index].metrics, metrics, atol=tolerance)
        _assert_same(results[index].train, train, atol=tolerance)
    return population


def _run_recording_acting(configs: list[RunConfig]) -> tuple[list[Any], list[bool | None]]:
    """The members' results, and after every lockstep act whether the learner acts batched
    (None: not yet decided, before every member acts)."""
    decisions: list[bool | None] = []
    original = PopulationLearner.act

    def act(learner: PopulationLearner, requests: dict[int, Any]) -> dict[int, torch.Tensor]:
        actions = original(learner, requests)
        decisions.append(learner._batched_acting)
        return actions

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(PopulationLearner, "act", act)
        results = run_population(configs, progress=False)
    return results, decisions


METHODS = [
    "er",
    "3rl",
    "finetuning",
    "mtl",
    "independent",
    "er-mh",
    "er-tamh",
    "er-tx",
    "er-taskid",
    "mtl-rnn",
]


@pytest.mark.parametrize(
    "method",
    [
        *METHODS,
        "er-tx+dropout",
        "er-tamh+many-heads",
        "er-mh+many-heads",
        "er-taskid+many-tasks",
        "er+python-trunk",
    ],
)
def test_members_are_bit_identical_to_single_runs(method: str) -> None:
    """Members differing in seed, learning rate, tau, gamma, entropy settings, warm-up,
    clipping and replay cap give exactly the numbers of the same configs run alone, acting
    through one vmap of their actors once every member acts (the products of one action are
    each member's own matmul: ``layers._members_matmul``). Transformers without dropout and
    with it (the default 0.1: each member's masks seeded from its own generator); MH and TAMH
    with more heads than ``layers.COMPUTE_ALL_MAX_HEADS`` too (the chosen heads gathered by the
    kernel, every member in one call); TaskID with more tasks than
    ``encoders.ONE_HOT_MAX_TASKS`` (the task's weights gathered). The trunks run the fused
    kernel (one call for every member) by default; with ``model.trunk_kernel: python``,
    torch's batched matmuls (``layers._BatchedLinear``, and folded where they round
    otherwise)."""
    method, _, variant = method.partition("+")
    model: dict[str, Any] = {}
    if variant == "python-trunk":
        model["model__trunk_kernel"] = "python"
    if method.endswith("tx") and variant != "dropout":
        model["model__tx_dropout"] = 0.0
    if variant == "many-heads":
        model["model__num_heads"] = 40
    if variant == "many-tasks":  # the trunks add the task's weights instead of a one-hot's product
        model["benchmark__num_tasks"] = ONE_HOT_MAX_TASKS + 4
    configs = [
        _config(method, 0, **model),
        _config(method, 1, sac__lr=3e-4, sac__tau=0.01, sac__max_grad_norm=1.0, **model),
        _config(method, 2, sac__gamma=0.9, sac__auto_entropy=True, sac__warmup_steps=50, **model),
    ]
    if method == "er":
        configs.append(
            _config(method, 3, strategy__replay_cap=0.5, strategy__buffer_size=100, **model)
        )
    results, decisions = _run_recording_acting(configs)
    assert decisions.count(True) > 0 and False not in decisions  # decided, and batched
    for cfg, result in zip(configs, results, strict=True):
        metrics, train = _solo(cfg)
        _assert_same(result.metrics, metrics)
        _assert_same(result.train, train)
        assert result.summary["status"] == "completed"


@pytest.mark.parametrize("method", ["er", "3rl"])
def test_smaller_batches_and_narrower_layers_run_exactly_inside_the_population(
    method: str,
) -> None:
    """Members with a smaller batch (zero-weight samples) or narrower layers (zero-padded
    units) give their single runs' numbers bit for bit, and the padded units stay exactly
    zero. Padding adds zeros at the end of every sum, and the kernels' matmul computes an
    entry alike wherever it sits in a row: in a full vector register or, fewer than a register
    at a row's end, in a masked one (AVX, AVX-512). Without masked registers (the kernels'
    scalar tail, or the torch ops) a narrower layer's products round otherwise, which
    training amplifies, most at kinks (a Q-value minimum that picks the other critic, a ReLU's
    edge): then the first five logged updates agree to 1e-5 (a padding error would show at the
    first), later ones to 2%, the returns (about 80) to 0.1."""
    wide = _config(method, 0, model__hidden_sizes=[32, 16])
    small_batch = _config(method, 1, sac__batch_size=8)
    narrow = _config(method, 2, model__hidden_sizes=[8, 16])
    population = Population([wide, small_batch, narrow], progress=False)
    results = population.run()
    exact = _kernels_mask_lanes(population.runners[0].strategy.agent)
    for index, cfg in ((1, small_batch), (2, narrow)):
        metrics, train = _solo(cfg)
        if exact:
            _assert_same(results[index].metrics, metrics)
            _assert_same(results[index].train, train)
            continue
        _assert_same(results[index].metrics, metrics, atol=1e-2, rtol=1e-3)
        _assert_same(results[index].train[:5], train[:5], atol=1e-6, rtol=1e-5)
        _assert_same(results[index].train, train, atol=1e-2, rtol=2e-2)
    # The padded units of the narrow member are still exactly zero after training.
    agent = population.runners[2].strategy.agent
    first_layer = agent.actor.trunk[0].weight  # [32, in]: units 8.. are padding
    assert first_layer.shape[0] == 32 and torch.count_nonzero(first_layer[8:]) == 0
    assert torch.count_nonzero(agent.actor.trunk[2].weight[:, 8:]) == 0


@pytest.mark.parametrize("method", ["er-mh", "er-taskid", "er-taskid+many-tasks", "3rl-mh"])
def test_members_of_fewer_tasks_run_inside_the_population(method: str) -> None:
    """MH and TaskID members of fewer tasks than the population's (heads, one-hot columns that
    no sample of theirs reaches) agree with their single runs to float rounding, the member
    with the population's tasks bit for bit, and the padding stays exactly zero. TaskID
    beyond ``ONE_HOT_MAX_TASKS`` tasks too (the trunks add the task's weights: 33-35 tasks)."""
    method, _, variant = method.partition("+")
    base = ONE_HOT_MAX_TASKS + 1 - 2 if variant == "many-tasks" else 0
    configs = [
        _config(method, 0, benchmark__num_tasks=base + 2),  # member 0's networks run the loss
        _config(method, 1, benchmark__num_tasks=base + 4, sac__lr=1e-3),
        _config(method, 2, benchmark__num_tasks=base + 3),
    ]
    population = _run_padded(configs, exact=1)
    for index, cfg in enumerate(configs):
        agent = population.runners[index].strategy.agent
        own, tasks = cfg.benchmark.num_tasks, base + 4
        if method == "er-taskid":
            # the one-hot is the trunks' last input: columns of tasks >= own are padding
            assert agent.actor.encoder.as_rows == (variant == "many-tasks")
            actor_in = agent.actor.trunk[0].weight  # [H, obs + tasks]
            critic_in = agent.critic.trunk[0].weight  # [E, obs + action + tasks, H]
            assert actor_in.shape[1] == 2 + tasks and critic_in.shape[1] == 2 + 2 + tasks
            assert torch.count_nonzero(actor_in[:, 2 + own :]) == 0
            assert torch.count_nonzero(critic_in[:, 4 + own :]) == 0
            assert torch.count_nonzero(actor_in[:, : 2 + own]) == actor_in[:, : 2 + own].numel()
        else:
            actor_heads = agent.actor.head.linear  # weight [heads, H, 2A]
            critic_heads = agent.critic.head.linear  # weight [E, heads, H]
            assert actor_heads.weight.shape[0] == 4 and critic_heads.weight.shape[1] == 4
            for padded in (actor_heads.weight[own:], actor_heads.bias[own:]):
                assert torch.count_nonzero(padded) == 0
            for padded in (critic_heads.weight[:, own:], critic_heads.bias[:, own:]):
                assert torch.count_nonzero(padded) == 0
            assert torch.count_nonzero(actor_heads.weight[:own]) == actor_heads.weight[:own].numel()


def test_a_padded_member_resumes_alone_or_inside_another_padding(tmp_path: Path) -> None:
    """Checkpoints and snapshots hold a member's networks in its own shapes (its single run's;
    the padding is zero), so a sweep may resume a member in a population of other shapes or
    alone: here a narrower 3RL-MH member of fewer tasks resumes as a single run, the member
    that was the widest resumes padded inside a wider population, and both end at their
    single runs' numbers (to float rounding); the snapshots load as a single run's actor."""
    narrow = _config("3rl-mh", 0, model__hidden_sizes=[8, 16], benchmark__num_tasks=2)
    wide = _config("3rl-mh", 1, model__hidden_sizes=[16, 16])
    wider = _config("3rl-mh", 2, model__hidden_sizes=[16, 32], benchmark__num_tasks=4)
    for cfg in (narrow, wide, wider):
        cfg.checkpoint_every, cfg.diagnostics_every, cfg.snapshot_every = 50, 60, 100
    dirs = [tmp_path / name for name in ("narrow", "wide", "wider")]
    population = Population([narrow, wide], dirs[:2], progress=False)
    done = [0]

    def stop_after_130_steps(steps: int) -> None:
        done[0] += steps
        if done[0] == 2 * 130:  # the members stop (and checkpoint) at the end of step 131
            population._request_stop(signal.SIGTERM)

    first = population.run(stop_after_130_steps)
    assert [r.summary["status"] for r in first] == ["interrupted", "interrupted"]
    alone = Runner(narrow, dirs[0], resume=True, progress=False).run()
    regrouped = Population([wide, wider], dirs[1:], progress=False, resume=[True, False]).run()
    for result, cfg in ((alone, narrow), (regrouped[0], wide)):
        metrics, train = _solo(cfg)
        assert result.summary["status"] == "completed"
        _assert_same(result.metrics, metrics, atol=1e-2)
        _assert_same(result.train, train, atol=1e-2)
    assert not collect_contexts(dirs[0]).empty  # builds the actor in the run's own shapes


def test_tamh_members_must_share_their_number_of_heads() -> None:
    """TAMH chooses among all its heads (one per task by default): padded heads would take
    part in the choice, so members of different numbers of tasks are refused by name, and
    members with the same ``model.num_heads`` share a population whatever their tasks."""
    with pytest.raises(ConfigError, match=r"model\.num_heads"):
        Population([_config("er-tamh", 0), _config("er-tamh", 1, benchmark__num_tasks=4)])
    configs = [
        _config("er-tamh", 0, model__num_heads=4),
        _config("er-tamh", 1, benchmark__num_tasks=4, model__num_heads=4),
    ]
    results = Population(configs, progress=False).run()
    for result, cfg in zip(results, configs, strict=True):
        metrics, _ = _solo(cfg)
        _assert_same(result.metrics, metrics)


@pytest.mark.parametrize("positional", ["learned", "sinusoidal"])
def test_transformer_members_of_shorter_histories_run_inside_the_population(
    positional: str,
) -> None:
    """TX members with shorter history windows (zero steps in front, which attention masks)
    agree with their single runs to float rounding (softmax and attention sums over the
    padding associate differently), the member with the population's window bit for bit, and
    the rows of a learned position table that only the padding sees stay exactly zero."""
    tx = {"model__tx_dropout": 0.0, "model__tx_positional": positional}
    # Member 0 (whose networks the population's loss runs on) has a shorter window than
    # member 1's, the population's.
    configs = [
        _config("er-tx", 0, model__history_length=2, **tx),
        _config("er-tx", 1, model__history_length=4, sac__lr=1e-3, **tx),
        _config("er-tx", 2, model__history_length=1, **tx),
    ]
    for cfg in configs:
        cfg.total_steps = 160  # two tasks, a task switch and two evaluations
    population = _run_padded(configs, exact=1)
    for index, cfg in enumerate(configs):
        agent = population.runners[index].strategy.agent
        for encoder in (agent.actor.encoder, agent.critic.encoder):
            position = encoder.position
            assert position.shape[0] == 4
            if positional == "learned":
                own = cfg.model.history_length
                assert torch.count_nonzero(position[own:]) == 0
                assert torch.count_nonzero(position[:own]) == position[:own].numel()


def test_the_batched_quadratic_env_gives_the_single_runs_numbers() -> None:
    """Members stepping one batched torch env (float32 states, float64 rewards computed as a
    tensor op) match their single runs: observations exactly, rewards to 1e-15 relative, so
    the float32 replay and every evaluation agree."""
    configs = [_config("er", s, benchmark__task_seed=s) for s in range(3)]
    early = _config("er", 3)
    early.total_steps = 160  # finishes early: the batched env is rebuilt without it
    configs.append(early)
    results = Population(configs, progress=False, batched_env=True).run()
    for cfg, result in zip(configs, results, strict=True):
        metrics, train = _solo(cfg)
        _assert_same(result.metrics, metrics, atol=1e-6)
        _assert_same(result.train, train, atol=1e-6)


def test_members_record_the_training_diagnostics_of_their_single_runs() -> None:
    """Gradient conflict and parameter-movement entropy of a member (computed through the
    same runner phases) equal its single run's."""
    configs = [_config("3rl", s) for s in range(2)]
    for cfg in configs:
        cfg.diagnostics_every = 60
    results = run_population(configs, progress=False)
    for cfg, result in zip(configs, results, strict=True):
        _, train = _solo(cfg)
        assert {"actor_grad_std", "critic_param_entropy"} <= set(train.columns)
        _assert_same(result.train, train)


def test_changing_one_member_changes_only_that_member() -> None:
    base = run_population([_config("er", s) for s in (0, 1, 2)], progress=False)
    changed = run_population(
        [_config("er", 0), _config("er", 7), _config("er", 2, sac__lr=1e-4)], progress=False
    )
    _assert_same(base[0].metrics, changed[0].metrics)
    assert not base[1].metrics.equals(changed[1].metrics)
    assert not base[2].metrics.equals(changed[2].metrics)


@pytest.mark.parametrize("order", ["joint", "sequential"])
@pytest.mark.parametrize(("dims", "hidden"), [(2, 16), (3, 8), (8, 64)])
def test_updates_move_every_member_exactly_as_its_single_run(
    dims: int, hidden: int, order: str
) -> None:
    """Three population updates on a batch give each member's table row bit for bit the row
    its own ``SAC.update`` gives on the same batch: the member-versus-solo tests below rest on
    it, and it names the layer sizes when a CPU's batched matmuls round differently (the
    critic's first layer and Q head on an AVX2 EPYC, before they folded, see
    ``layers._FoldedBaddbmm``)."""
    changes = {
        "benchmark__dims": dims,
        "model__hidden_sizes": [hidden, hidden],
        "sac__update_order": order,
    }
    configs = [_config("er", seed, **changes) for seed in range(3)]
    agents = [Runner(cfg, progress=False).strategy.agent for cfg in configs]
    alone = [Runner(cfg, progress=False).strategy.agent for cfg in configs]
    generator = torch.Generator().manual_seed(0)
    batch = Batch(
        obs=torch.randn(32, dims, generator=generator),
        action=torch.rand(32, dims, generator=generator) * 2 - 1,
        reward=torch.randn(32, generator=generator),
        next_obs=torch.randn(32, dims, generator=generator),
        terminated=torch.zeros(32),
    )
    for agent in alone:
        for _ in range(3):  # past Adam's first step, which hides small gradient differences
            agent.update(batch)
    learner = PopulationLearner(agents, 32)
    for _ in range(3):
        learner.update(dict.fromkeys(range(3), batch))
    layout = learner.layout
    for k, agent in enumerate(alone):
        mine = layout.views(learner.table.params[k : k + 1])
        theirs = layout.views(agent.own_table.params)
        assert [n for n in layout.names if not torch.equal(mine[n], theirs[n])] == []


@pytest.mark.parametrize(("dims", "hidden"), [(2, [16, 16]), (8, [64, 64])])
def test_batched_acting_gives_every_member_its_own_action(dims: int, hidden: list[int]) -> None:
    """The learner's acting (one vmap over the table when its probe finds it exact, else a
    pass per member) gives each member exactly the action of its own ``act``, step after
    step, and draws each member's noise from its own generator only. (Both batch on this
    AVX2 EPYC; until the products of one action were each member's own matmul, the first
    acted member by member.)"""
    configs = [
        _config("er", seed, model__hidden_sizes=hidden, benchmark__dims=dims) for seed in range(3)
    ]
    agents = [Runner(cfg, progress=False).strategy.agent for cfg in configs]
    alone = copy.deepcopy(agents)
    learner = PopulationLearner(agents, 32)
    generator = torch.Generator().manual_seed(1)
    for _ in range(4):
        obs = torch.randn(3, 1, dims, generator=generator)
        actions = learner.act({k: (obs[k], None, None) for k in range(3)})
        for k, agent in enumerate(alone):
            assert torch.equal(actions[k], agent.act(obs[k])[0])
    assert learner._batched_acting is not None  # decided at the first step
    for mine, theirs in zip(agents, alone, strict=True):
        assert torch.equal(mine.generator.get_state(), theirs.generator.get_state())


def test_members_at_the_benchmark_sizes_act_batched_and_match_their_single_runs() -> None:
    """At the benchmark's sizes (dims 8, hidden 64) a population decides once whether to act
    through one vmap (its probe), and its members give their single runs' numbers bit for
    bit (seen on an AVX2 EPYC and an AVX-512 Xeon: acting batched at these sizes)."""
    changes = {"benchmark__dims": 8, "model__hidden_sizes": [64, 64]}
    configs = [_config("er", seed, **changes) for seed in range(2)]
    for cfg in configs:
        cfg.total_steps = 120
    results, decisions = _run_recording_acting(configs)
    assert decisions and decisions[-1] is not None  # decided once every member acted
    for cfg, result in zip(configs, results, strict=True):
        metrics, train = _solo(cfg)
        _assert_same(result.metrics, metrics)
        _assert_same(result.train, train)


@pytest.mark.parametrize("method", ["er", "3rl"])
def test_the_members_replay_batches_in_one_gather_train_as_their_own_gathers(
    method: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A population gathers its members' replay batches in one call of the compiled gather;
    where that kernel is not available each member's batch is gathered with torch ops and
    stacked: the members train to the same bits either way (ER's two stores, 3RL's windows)."""
    configs = [_config(method, seed) for seed in range(2)]
    gathered = run_population(configs, progress=False)
    monkeypatch.setattr(buffers, "_gather_kernel", lambda: None)
    stacked = run_population(configs, progress=False)
    for one, other in zip(gathered, stacked, strict=True):
        _assert_same(one.metrics, other.metrics)
        _assert_same(one.train, other.train)


def test_members_never_see_each_others_data() -> None:
    """Each member's replay buffer holds exactly what its single run's holds."""
    configs = [_config("er", 0), _config("er", 1, benchmark__task_seed=5)]
    population = Population(configs, progress=False)
    population.run()
    for cfg, runner in zip(configs, population.runners.values(), strict=True):
        alone = Runner(cfg, progress=False)
        alone.run()
        for name in ("store_", "old_store"):
            mine, theirs = getattr(runner.strategy, name), getattr(alone.strategy, name)
            assert len(mine) == len(theirs)
            assert torch.equal(mine.obs[: len(mine)], theirs.obs[: len(theirs)])
            assert torch.equal(mine.reward[: len(mine)], theirs.reward[: len(theirs)])


class _NanRewardAfter(gym.Wrapper):
    """Reports a NaN reward from the ``after``-th step on (a member that must diverge)."""

    def __init__(self, env: gym.Env, after: int) -> None:
        super().__init__(env)
        self.after, self.steps = after, 0

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        return obs, float("nan") if self.steps > self.after else reward, terminated, truncated, info


def _with_member_1_broken(
    method: str, tmp_path: Path, break_it: Callable[[Runner], None]
) -> tuple[list[RunConfig], list[Any]]:
    """Three members of ``method``, member 1 broken by ``break_it``; their configs and
    results."""
    configs = [_config(method, s) for s in range(3)]
    population = Population(configs, [tmp_path / f"m{s}" for s in range(3)], progress=False)
    break_it(population.runners[1])
    return configs, population.run()


def _env_wrapped(wrapper: Callable[[gym.Env], gym.Env]) -> Callable[[Runner], None]:
    def break_it(runner: Runner) -> None:
        runner.train_envs[0] = wrapper(runner.benchmark.tasks[0].make_env())
        runner.train_envs[0].reset(seed=runner.env_seed)

    return break_it


def _assert_others_untouched(configs: list[RunConfig], results: list[Any]) -> None:
    for index in (0, 2):
        _assert_same(results[index].metrics, _solo(configs[index])[0])


def test_a_diverging_member_stops_alone(tmp_path: Path) -> None:
    configs, results = _with_member_1_broken(
        "er", tmp_path, _env_wrapped(lambda env: _NanRewardAfter(env, after=50))
    )
    assert [r.summary["status"] for r in results] == ["completed", "diverged", "completed"]
    summary = json.loads((tmp_path / "m1" / "summary.json").read_text())
    assert summary["status"] == "diverged" and summary["divergence"]["quantity"]
    _assert_others_untouched(configs, results)


def test_a_member_whose_parameter_check_fails_stops_as_diverged(tmp_path: Path) -> None:
    def break_it(runner: Runner) -> None:
        def check() -> None:
            if runner.step >= 100:
                raise DivergenceError("actor parameters")

        runner.strategy.agent.check_parameters = check  # type: ignore[method-assign]

    configs, results = _with_member_1_broken("er", tmp_path, break_it)
    assert [r.summary["status"] for r in results] == ["completed", "diverged", "completed"]
    summary = json.loads((tmp_path / "m1" / "summary.json").read_text())
    assert summary["divergence"]["quantity"] == "actor parameters"  # not a failure
    _assert_others_untouched(configs, results)


class _RaisingAfter(gym.Wrapper):
    """Raises at step ``after`` (an env that breaks mid-run)."""

    def __init__(self, env: gym.Env, after: int) -> None:
        super().__init__(env)
        self.steps, self.after = 0, after

    def step(self, action: Any) -> Any:
        self.steps += 1
        if self.steps == self.after:
            raise RuntimeError("the env broke")
        return self.env.step(action)


def test_a_member_whose_env_raises_fails_alone(tmp_path: Path) -> None:
    configs, results = _with_member_1_broken(
        "3rl", tmp_path, _env_wrapped(lambda env: _RaisingAfter(env, after=60))
    )
    assert [r.summary["status"] for r in results] == ["completed", "failed", "completed"]
    error = json.loads((tmp_path / "m1" / "summary.json").read_text())["error"]
    assert error["type"] == "RuntimeError" and error["message"] == "the env broke"
    assert error["step"] == 59 and "Traceback" in error["traceback"]
    _assert_others_untouched(configs, results)


KILL_SCRIPT = """
import os, signal, sys
from tacrl.runner import Runner
from tacrl import buffers
from tacrl.batch import Batch
from tacrl.cli import main
end_step = Runner.end_step
def end_step_then_maybe_die(self, stop_requested):
    stop = end_step(self, stop_requested)
    if self.config.seed == 1 and self.step == int(sys.argv[1]):
        os.kill(os.getpid(), signal.SIGKILL)
    return stop
Runner.end_step = end_step_then_maybe_die
sys.exit(main(sys.argv[2:]))
"""


def test_a_population_resumes_exactly_after_sigkill(tmp_path: Path) -> None:
    args = [
        "run",
        "--method",
        "3rl",
        "--tasks",
        "3",
        "--dims",
        "2",
        "--steps",
        str(STEPS),
        "--eval-every",
        "80",
        "--eval-episodes",
        "1",
        "--warmup-steps",
        "30",
        "--burnin-steps",
        "40",
        "--batch-size",
        "32",
        "--hidden",
        "16,16",
        "--history-length",
        "3",
        "--episode-length",
        "30",
        "--checkpoint-every",
        "50",
        "--seeds",
        "0-2",
        "--no-progress",
    ]
    reference = tmp_path / "reference"
    assert main([*args, "--out", str(reference)]) == 0
    killed = tmp_path / "killed"
    env = {**os.environ, "PYTHONHASHSEED": "0"}
    proc = subprocess.run(
        [sys.executable, "-c", KILL_SCRIPT, "175", *args, "--out", str(killed)],
        env=env,
        capture_output=True,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]
    assert main(["run", "--resume", str(killed), "--no-progress"]) == 0
    for member in ("seed_0", "seed_1", "seed_2"):
        for name in ("metrics.csv", "train.csv", "episodes.csv"):
            assert (killed / member / name).read_text() == (reference / member / name).read_text()
        summary = json.loads((killed / member / "summary.json").read_text())
        assert summary["status"] == "completed"


def _of_lengths(method: str, lengths: list[int]) -> list[RunConfig]:
    configs = [_config(method, seed) for seed in range(len(lengths))]
    for cfg, steps in zip(configs, lengths, strict=True):
        cfg.total_steps = steps
    return configs


def _counting_solo_steps(monkeypatch: pytest.MonkeyPatch) -> dict[int, int]:
    """Seed -> the steps its runner trained alone (``Runner.train_step``, which a population
    calls only for members that go on alone)."""
    counts: dict[int, int] = {}
    original = Runner.train_step

    def counted(self: Runner) -> None:
        counts[self.config.seed] = counts.get(self.config.seed, 0) + 1
        original(self)

    monkeypatch.setattr(Runner, "train_step", counted)
    return counts


@pytest.mark.parametrize("method", ["er", "independent"])
def test_members_left_under_solo_below_go_on_alone_as_their_single_runs(
    method: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Runs of different total steps in one population: once fewer than ``solo_below`` are
    still training, they go on alone, one after another, and every member gives its single
    run's numbers bit for bit (Independent: the task switch at step 160, inside the tail,
    swaps agents that have left the population's table)."""
    configs = _of_lengths(method, [120, 120, 240, 200])
    counts = _counting_solo_steps(monkeypatch)
    results = Population(configs, progress=False, solo_below=3).run()
    assert counts == {2: 120, 3: 80}  # from step 120, when two of the four are left
    monkeypatch.undo()
    for cfg, result in zip(configs, results, strict=True):
        metrics, train = _solo(cfg)
        _assert_same(result.metrics, metrics)
        _assert_same(result.train, train)
        assert result.summary["status"] == "completed"


def test_a_stop_while_members_go_on_alone_checkpoints_each_and_resumes_exactly(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A SIGTERM while the first of two remaining members trains alone: it finishes its step
    and checkpoints, the one waiting for its turn takes one step and checkpoints too; both
    stop ``interrupted`` and, resumed, end with their single runs' numbers."""
    configs = _of_lengths("er", [120, 120, 240, 200])
    for cfg in configs:
        cfg.checkpoint_every = 50
    dirs = [tmp_path / f"m{k}" for k in range(4)]
    population = Population(configs, dirs, progress=False, solo_below=3)
    original = Runner.train_step

    def stop_at_170(self: Runner) -> None:
        original(self)
        if self.config.seed == 2 and self.step == 169:  # the step that ends at 170
            population._request_stop(signal.SIGTERM)

    monkeypatch.setattr(Runner, "train_step", stop_at_170)
    results = population.run()
    monkeypatch.undo()
    assert [r.summary["status"] for r in results] == [
        "completed",
        "completed",
        "interrupted",
        "interrupted",
    ]
    assert [r.summary["steps_done"] for r in results[2:]] == [170, 121]
    resumed = Population(configs, dirs, progress=False, resume=True, solo_below=3).run()
    for cfg, result in zip(configs, resumed, strict=True):
        metrics, train = _solo(cfg)
        _assert_same(result.metrics, metrics)
        _assert_same(result.train, train)
        assert result.summary["status"] == "completed"


def test_solo_below_with_the_batched_env_is_refused() -> None:
    with pytest.raises(ConfigError, match="solo_below"):
        Population([_config("er")], progress=False, batched_env=True, solo_below=2)


def test_cli_seeds_write_one_run_directory_per_member(tmp_path: Path, capsys: Any) -> None:
    out = tmp_path / "pop"
    common = ["--method", "er", "--tasks", "2", "--dims", "2", "--steps", "120"]
    common += ["--eval-every", "60", "--eval-episodes", "1", "--no-progress"]
    assert main(["run", *common, "--seeds", "0,3", "--out", str(out)]) == 0
    assert json.loads((out / "population.json").read_text())["members"] == ["seed_0", "seed_3"]
    for seed in (0, 3):
        summary = json.loads((out / f"seed_{seed}" / "summary.json").read_text())
        assert summary["seed"] == seed and summary["status"] == "completed"
    assert "seed_3: final global return" in capsys.readouterr().out
    # ... and the member equals the same run made alone.
    alone = tmp_path / "alone"
    assert main(["run", *common, "--seed", "3", "--out", str(alone)]) == 0
    _assert_same(
        pd.read_csv(alone / "metrics.csv"),
        pd.read_csv(out / "seed_3" / "metrics.csv"),
    )


def test_population_section_of_a_config_gives_per_member_overrides(tmp_path: Path) -> None:
    config = tmp_path / "pop.yaml"
    config.write_text(
        "method: er\ntotal_steps: 100\nbenchmark: {num_tasks: 2, dims: 2}\n"
        "eval: {every: 50, episodes: 1}\n"
        "population:\n  seeds: 0-1\n  overrides:\n    sac.lr: [0.001, 0.0003]\n"
    )
    out = tmp_path / "out"
    assert main(["run", "--config", str(config), "--out", str(out), "--no-progress"]) == 0
    members = json.loads((out / "population.json").read_text())["members"]
    assert len(members) == 4
    lrs = [
        RunConfig.from_yaml(out / m / "config.yaml").sac.lr for m in members
    ]  # overrides outer, seeds inner
    assert lrs == [0.001, 0.001, 0.0003, 0.0003]


def test_seed_lists_and_ranges() -> None:
    assert parse_seeds("0-3") == [0, 1, 2, 3]
    assert parse_seeds("0,3,7") == [0, 3, 7]
    assert parse_seeds("0-1,5") == [0, 1, 5]
    for bad in ("", "a", "3-1", "1,1", "-2"):
        with pytest.raises(ConfigError, match="seeds"):
            parse_seeds(bad)
    with pytest.raises(ConfigError, match=r"population.overrides.sac.lr"):
        expand_members({}, [0], {"sac.lr": 0.1})
    with pytest.raises(ConfigError, match="same length"):
        expand_members({}, [0], {"sac.lr": [0.1, 0.2], "sac.tau": [0.1]})


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"model__encoder": "rnn"}, "model.encoder"),
        ({"benchmark__dims": 3}, "benchmark.dims"),
        ({"model__hidden_sizes": [16]}, "model.hidden_sizes"),
        ({"sac__update_order": "sequential"}, "sac.update_order"),
        ({"sac__compile": True}, "sac.compile"),
    ],
)
def test_configs_that_cannot_share_a_population_are_refused_by_name(
    change: dict[str, Any], field: str, tmp_path: Path
) -> None:
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        Population([_config("er", 0), _config("er", 1, **change)], [tmp_path / "a", tmp_path / "b"])
    assert not (tmp_path / "a").exists()  # refused before anything is written


def test_transformer_members_must_share_their_kernel_choice() -> None:
    with pytest.raises(ConfigError, match=r"model\.tx_kernel"):
        Population([_config("er-tx", 0), _config("er-tx", 1, model__tx_kernel="python")])


def test_members_must_share_their_trunk_kernel_choice() -> None:
    with pytest.raises(ConfigError, match=r"model\.trunk_kernel"):
        Population([_config("er", 0), _config("er", 1, model__trunk_kernel="python")])


def test_gru_members_must_share_their_history_length() -> None:
    """The GRU runs over a window's zero padding (the transformer masks it), so padding a
    shorter window would change what the member computes."""
    with pytest.raises(ConfigError, match=r"model\.history_length"):
        Population([_config("3rl", 0), _config("3rl", 1, model__history_length=4)])


@pytest.mark.parametrize("method", sorted(METHOD_TABLE))
def test_every_method_trains_as_a_population_of_mixed_members(method: str) -> None:
    """A sweep groups any method into populations: each must run under vmap (a TaskID
    encoder built on F.one_hot did not), with mixed batch sizes and widths."""
    configs = [
        _config(method, 0, model__hidden_sizes=[8, 8], sac__batch_size=8),
        _config(method, 1, sac__batch_size=12),
    ]
    results = run_population(configs, progress=False)
    assert [r.summary["status"] for r in results] == ["completed", "completed"]


@pytest.mark.parametrize(
    "method",
    ["er", pytest.param("3rl", marks=pytest.mark.slow)],  # 3RL compiles for ~40 s
)
def test_a_compiled_population(method: str) -> None:
    """``sac.compile`` in a population compiles its vmapped gradients (3RL with the written-out
    GRU): deterministic (the same configs give the same numbers), and the members agree with
    the eager population over the first updates to rounding."""
    changes: dict[str, Any] = {"model__gru_kernel": "python"} if method == "3rl" else {}
    graphs_before = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    runs = {}
    for name, compile_loss in (("eager", False), ("compiled", True), ("again", True)):
        configs = [_config(method, seed, sac__compile=compile_loss, **changes) for seed in (0, 1)]
        runs[name] = run_population(configs, progress=False)
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] > graphs_before
    for k in range(2):
        _assert_same(runs["compiled"][k].metrics, runs["again"][k].metrics)
        first = runs["eager"][k].train["critic_loss"].iloc[0]
        assert abs(runs["compiled"][k].train["critic_loss"].iloc[0] - first) <= 1e-5 * abs(first)


def test_a_population_refuses_to_compile_the_fused_gru_kernel() -> None:
    with pytest.raises(ConfigError, match=r"model\.gru_kernel: python"):
        Population([_config("3rl", seed, sac__compile=True) for seed in (0, 1)])


def test_population_updates_reach_the_members_below_the_vmap_level(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A population's GRU layers run on the members as the fused kernel's weight sets
    (``layers.over_members``), never through the Functions' ``vmap`` rules, whose Python route
    made a small population's update up to 1.65x slower; the members stay exact."""
    from tacrl.models import fused_gru

    calls = []
    members_layer = fused_gru._members_layer

    def counted(*members: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        calls.append(members[0].shape[0])
        return members_layer(*members)

    def refused(*args: Any) -> Any:
        raise AssertionError("a population's GRU layer went through a Function's vmap rule")

    monkeypatch.setattr(fused_gru, "_members_layer", counted)
    monkeypatch.setattr(fused_gru._TransformableForward, "apply", refused)
    # "fused": where the kernel cannot be built the run stops with the reason (never skipped)
    configs = [_config("3rl", seed, model__gru_kernel="fused") for seed in (0, 1)]
    for cfg in configs:  # the per-sample gradients of the diagnostics are vmap(grad(...))
        cfg.diagnostics_every = 0
    results = run_population(configs, progress=False)
    assert calls and set(calls) == {2}  # every call carries both members
    for cfg, result in zip(configs, results, strict=True):
        _assert_same(result.train, _solo(cfg)[1])
