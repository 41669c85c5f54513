"""Training diagnostics (:mod:`tacrl.diagnostics`): per-sample gradient statistics against a
brute-force loop over the batch, the entropy metric on hand-made gradients, the gradient read
back from Adam's moment, and a tiny run whose outputs carry the columns and summary keys."""

from __future__ import annotations

import json
import math
import signal
from pathlib import Path

import pandas as pd
import pytest
import torch

from tacrl.agents.sac import SAC, Padding, loss_data, sac_gradients
from tacrl.batch import Batch
from tacrl.config import RunConfig, SACConfig
from tacrl.diagnostics import (
    gradient_std,
    movement_entropy,
    parameter_counts,
    peek_update_noise,
    q_mean_std_over_training,
    summarise_training,
    tail_mean,
)
from tacrl.models import ModelSpec
from tacrl.models.history import tuple_dim
from tacrl.runner import Runner

OBS, ACT, HISTORY, B = 3, 2, 4, 12

MODELS = {
    "mlp": ModelSpec("none", "single", (8, 8)),
    "gru": ModelSpec("rnn", "single", (8, 8), context_size=5, history_length=HISTORY),  # 3rl
}


def _agent(model: str, pad_to: Padding | None = None, **config: object) -> SAC:
    torch.manual_seed(0)
    cfg = SACConfig(**{"auto_entropy": True, "max_grad_norm": 0.0, **config})  # type: ignore[arg-type]
    generator = torch.Generator().manual_seed(1)
    return SAC(OBS, ACT, MODELS[model], cfg, 1, generator=generator, pad_to=pad_to)


def _batch(model: str, seed: int = 0) -> Batch:
    gen = torch.Generator().manual_seed(seed)
    history = MODELS[model].needs_history
    d = tuple_dim(OBS, ACT)
    return Batch(
        obs=torch.randn(B, OBS, generator=gen),
        action=torch.rand(B, ACT, generator=gen) * 2 - 1,
        reward=torch.randn(B, generator=gen),
        next_obs=torch.randn(B, OBS, generator=gen),
        terminated=(torch.rand(B, generator=gen) < 0.3).float(),
        history=torch.randn(B, HISTORY, d, generator=gen) if history else None,
        next_history=torch.randn(B, HISTORY, d, generator=gen) if history else None,
    )


def _brute_force_std(agent: SAC, batch: Batch, noise: tuple[torch.Tensor, torch.Tensor]) -> dict:
    """Autograd of the update's loss on each sample alone, then the std over the batch."""
    hyper = {name: value[0] for name, value in agent.table.hyper.items()}
    trained = {n: p for n, p in agent.nets.named_parameters() if not n.startswith("critic_t")}
    per_part: dict[str, list[torch.Tensor]] = {"actor": [], "critic": []}
    for i in range(len(batch)):
        one = Batch(**{k: None if v is None else v[i : i + 1] for k, v in vars(batch).items()})
        data = loss_data(one, torch.ones(1), noise[0][i : i + 1], noise[1][i : i + 1])
        for part in per_part:
            grads, _ = sac_gradients(agent.nets, trained, data, hyper, part)
            own = [g.flatten() for n, g in grads.items() if n.startswith(f"{part}.")]
            per_part[part].append(torch.cat(own))
    return {
        f"{part}_grad_std": torch.stack(rows).double().std(dim=0).mean().item()
        for part, rows in per_part.items()
    }


@pytest.mark.parametrize("model", ["mlp", "gru"])
def test_gradient_std_matches_a_loop_over_the_batch(model: str) -> None:
    agent, batch = _agent(model), _batch(model)
    noise = peek_update_noise(agent, B)
    expected = _brute_force_std(agent, batch, noise)
    got = gradient_std(agent, batch)  # draws the same noise itself
    assert set(got) == {"actor_grad_std", "critic_grad_std"}
    for key, value in expected.items():
        assert value > 0
        assert got[key].item() == pytest.approx(value, rel=1e-4)
    if model == "gru":  # the GRU's parameters are among those measured
        names = [n for n in agent.layout.names if "gru" in n]
        assert names and all(n.startswith(("actor.", "critic.")) for n in names)


def test_gradient_std_in_chunks_and_batch_of_one(monkeypatch: pytest.MonkeyPatch) -> None:
    agent, batch = _agent("gru"), _batch("gru")
    whole = gradient_std(agent, batch)
    monkeypatch.setattr("tacrl.diagnostics.PER_SAMPLE_FLOATS", 1)  # one sample per chunk
    for key, value in gradient_std(agent, batch).items():
        assert value.item() == pytest.approx(whole[key].item(), rel=1e-5)
    one = Batch(**{k: None if v is None else v[:1] for k, v in vars(batch).items()})
    assert all(math.isnan(v.item()) for v in gradient_std(agent, one).values())


def test_gradient_std_of_a_zero_padded_agent_is_its_own() -> None:
    """A population member of mixed widths is zero-padded: averaged over its own model's
    parameters (``counts``), its gradient conflict is that of the unpadded agent."""
    agent, padded, batch = (
        _agent("gru"),
        _agent("gru", pad_to=Padding((16, 16))),
        _batch("gru"),
    )
    counts = parameter_counts(MODELS["gru"], OBS, ACT, 1)
    assert counts == (agent.layout.actor_size, agent.layout.critic_size)
    assert padded.layout.actor_size > counts[0]
    own = gradient_std(agent, batch)
    for key, value in gradient_std(padded, batch, counts=counts).items():
        assert value.item() == pytest.approx(own[key].item(), rel=1e-5)


def test_gradient_std_changes_nothing_the_update_uses() -> None:
    """Same batch, noise and parameters as the update; computing it leaves the update's
    result, the agent's generator and the global RNG untouched."""
    agent, twin, batch = _agent("gru"), _agent("gru"), _batch("gru")
    global_state = torch.get_rng_state()
    gradient_std(agent, batch)
    assert torch.equal(torch.get_rng_state(), global_state)
    agent.update(batch)
    twin.update(batch)
    assert torch.equal(agent.table.params, twin.table.params)


def test_entropy_of_hand_made_gradients() -> None:
    n = 64
    assert movement_entropy(torch.full((n,), 0.3)).item() == pytest.approx(math.log(n))
    assert movement_entropy(torch.eye(n)[5] * 7.0).item() == pytest.approx(0.0, abs=1e-7)
    two = torch.tensor([1.0, 0.0, 3.0, 0.0])  # p = (1/4, 3/4)
    expected = -(0.25 * math.log(0.25) + 0.75 * math.log(0.75))
    assert movement_entropy(two).item() == pytest.approx(expected, rel=1e-6)
    assert math.isnan(movement_entropy(torch.zeros(n)).item())


@pytest.mark.parametrize("order", ["joint", "sequential"])
def test_the_recorded_movement_is_the_gradient_adam_takes_in(order: str) -> None:
    """What the table's step records (:attr:`AgentTable.applied`, the parameter-movement
    entropy's input) is the absolute gradient autograd gives (clipping off)."""
    agent, batch = _agent("mlp", update_order=order), _batch("mlp")
    agent.update(batch)  # a non-zero moment to start from
    noise_next, noise = peek_update_noise(agent, B)
    data = loss_data(batch, torch.ones(B), noise_next, noise)
    hyper = {name: value[0] for name, value in agent.table.hyper.items()}
    trained = {n: p for n, p in agent.nets.named_parameters() if not n.startswith("critic_t")}
    expected = {}
    for part in ("critic", "actor") if order == "joint" else ("critic",):
        # (in sequential order the actor loss sees the updated critic: not recomputed here)
        grads, _ = sac_gradients(agent.nets, trained, data, hyper, part)
        own = [grads[n].flatten() for n in agent.layout.names if n.startswith(f"{part}.")]
        expected[part] = torch.cat(own).abs()
    agent.table.applied = torch.full((1, agent.layout.size), float("nan"))
    agent.update(batch)
    got = agent.table.applied[0]
    layout = agent.layout
    for part in ("actor", "critic"):  # every column of the parts written (actor: and alpha)
        assert not got[layout.part_slice(part)].isnan().any()
    columns = {"actor": layout.actor_slice, "critic": layout.critic_slice}
    for part, gradient in expected.items():
        torch.testing.assert_close(got[columns[part]], gradient, rtol=1e-5, atol=1e-7)


def test_the_recorded_movement_is_the_clipped_gradient() -> None:
    """With clipping on, the movement is the gradient Adam takes in: the clipped one."""
    agent, batch = _agent("mlp", max_grad_norm=1e-3), _batch("mlp")
    agent.table.applied = torch.empty(1, agent.layout.size)
    diagnostics = agent.update(batch)
    got = agent.table.applied[0]
    for part, columns in (
        ("actor", agent.layout.actor_slice),
        ("critic", agent.layout.critic_slice),
    ):
        assert float(diagnostics[f"{part}_grad_norm"]) > 1e-3  # clipped
        assert float(got[columns].norm()) == pytest.approx(1e-3, rel=1e-4)


def test_summary_of_rows() -> None:
    rows = [{"step": s, "q_mean": float(s)} for s in range(1, 21)]
    for i, row in enumerate(rows):
        if i % 4 == 3:
            row.update(actor_grad_std=float(i), critic_grad_std=2.0 * i, actor_param_entropy=1.0)
            row["critic_param_entropy"] = float(i)
    summary = summarise_training(rows)
    assert summary["q_mean_std_over_training"] == pytest.approx(pd.Series(range(1, 21)).std(ddof=0))
    assert summary["actor_grad_std_tail"] == 19.0  # 10% of the 5 diagnostics rows: the last
    assert summary["critic_grad_std_tail"] == 38.0
    assert summary["actor_param_entropy_mean"] == 1.0
    assert summary["critic_param_entropy_mean"] == pytest.approx((3 + 7 + 11 + 15 + 19) / 5)
    assert summarise_training([{"q_mean": math.nan}]) == {}
    assert tail_mean([1.0, math.nan, 2.0, 3.0], fraction=0.5) == 2.5
    assert q_mean_std_over_training([2.0, 4.0]) == 1.0


def _tiny_config(diagnostics_every: int) -> RunConfig:
    cfg = RunConfig(method="3rl", total_steps=120, seed=3, torch_threads=1)
    cfg.benchmark.num_tasks, cfg.benchmark.dims, cfg.benchmark.episode_length = 2, 2, 10
    cfg.model.hidden_sizes, cfg.model.history_length, cfg.model.context_size = [8, 8], 3, 4
    cfg.sac.batch_size, cfg.sac.warmup_steps, cfg.sac.burnin_steps = 8, 10, 10
    cfg.eval.every, cfg.eval.episodes = 60, 1
    cfg.log_every, cfg.diagnostics_every, cfg.checkpoint_every = 10, diagnostics_every, 0
    return cfg


def test_a_run_records_the_diagnostics(tmp_path: Path) -> None:
    result = Runner(_tiny_config(20), tmp_path / "on", progress=False).run()
    train = pd.read_csv(tmp_path / "on" / "train.csv")
    columns = ["actor_grad_std", "critic_grad_std", "actor_param_entropy", "critic_param_entropy"]
    recorded = train.dropna(subset=columns)
    assert list(recorded["step"]) == [20, 40, 60, 80, 100, 120]  # every 20 steps, logged rows
    assert (recorded[columns] > 0).all().all()
    assert train["actor_grad_std"].isna().sum() == len(train) - 6  # only there
    summary = json.loads((tmp_path / "on" / "summary.json").read_text())
    assert summary == result.summary
    assert summary["actor_grad_std_tail"] == pytest.approx(recorded["actor_grad_std"].iloc[-1])
    assert summary["critic_param_entropy_mean"] == pytest.approx(
        recorded["critic_param_entropy"].mean()
    )
    assert summary["q_mean_std_over_training"] == pytest.approx(train["q_mean"].std(ddof=0))

    # Off: the same training (diagnostics do not touch the run's random streams), no columns.
    Runner(_tiny_config(0), tmp_path / "off", progress=False).run()
    off = pd.read_csv(tmp_path / "off" / "train.csv")
    assert not set(columns) & set(off.columns)
    pd.testing.assert_frame_equal(off, train.drop(columns=columns))


def test_a_resumed_run_records_the_same_diagnostics(tmp_path: Path) -> None:
    """Interrupted in the middle of an epoch (step 50 of 40-60), then resumed: the epoch's
    sums come back from the checkpoint, so every row matches the uninterrupted run."""
    reference = Runner(_tiny_config(20), tmp_path / "ref", progress=False).run()
    cfg = _tiny_config(20)
    cfg.checkpoint_every = 1000  # on (checkpoints are written at the interruption)
    runner = Runner(cfg, tmp_path / "run", progress=False)
    original = runner.train_step

    def step_then_stop() -> None:
        original()
        if runner.step + 1 == 50:
            runner._stop_signal = signal.SIGTERM

    runner.train_step = step_then_stop  # type: ignore[method-assign]
    assert runner.run().summary["status"] == "interrupted"
    assert runner.diagnostics.abs_grad_sum is not None  # a running epoch was saved
    result = Runner(cfg, tmp_path / "run", resume=True, progress=False).run()
    pd.testing.assert_frame_equal(result.train, reference.train, check_exact=True)
