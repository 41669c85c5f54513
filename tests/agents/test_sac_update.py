"""SAC.update options: the update order and the entropy target."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from tacrl.agents.sac import SAC, AgentTable, Padding, loss_data, sac_gradients
from tacrl.batch import Batch
from tacrl.config import SACConfig
from tacrl.models import ModelSpec


def _batch(seed: int = 0) -> Batch:
    gen = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.randn(32, 3, generator=gen),
        action=torch.rand(32, 2, generator=gen) * 2 - 1,
        reward=torch.randn(32, generator=gen),
        next_obs=torch.randn(32, 3, generator=gen),
        terminated=torch.zeros(32),
    )


def _agent(**config: object) -> SAC:
    torch.manual_seed(0)
    cfg = SACConfig(**{"auto_entropy": True, "max_grad_norm": 0.0, **config})  # type: ignore[arg-type]
    return SAC(3, 2, ModelSpec("none", "single", (16, 16)), cfg, 1)


def _flat(module: torch.nn.Module) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in module.parameters()]).clone()


@pytest.mark.parametrize("order", ["joint", "sequential"])
def test_update_order_decides_which_critic_the_actor_loss_sees(order: str) -> None:
    agent = _agent(update_order=order)
    seen: list[torch.Tensor] = []
    q_values = agent.critic.q_values

    def spy(*args, **kwargs):  # type: ignore[no-untyped-def]
        seen.append(_flat(agent.critic))
        return q_values(*args, **kwargs)

    agent.critic.q_values = spy  # type: ignore[method-assign]
    before = _flat(agent.critic)
    agent.update(_batch())
    critic_loss_params, actor_loss_params = seen  # two calls: critic loss, then actor loss
    assert torch.equal(critic_loss_params, before)
    if order == "joint":
        assert torch.equal(actor_loss_params, before)  # the pre-update critic
    else:
        assert not torch.equal(actor_loss_params, before)  # already stepped
        assert torch.equal(actor_loss_params, _flat(agent.critic))


@pytest.mark.parametrize("order", ["joint", "sequential"])
def test_every_parameter_takes_one_adam_step_per_update(order: str) -> None:
    agent = _agent(update_order=order, max_grad_norm=1.0)
    for seed in range(3):
        diagnostics = agent.update(_batch(seed))
    assert agent.table.adam_step.tolist() == [3.0]
    assert diagnostics["critic_grad_norm"] > 0 and diagnostics["actor_grad_norm"] > 0


def test_target_entropy_steers_the_entropy_coefficient() -> None:
    alphas = {}
    for target in (-50.0, 50.0):  # far below / above any entropy the policy has
        agent = _agent(target_entropy=target, alpha=0.5)
        for seed in range(20):
            agent.update(_batch(seed))
        alphas[target] = float(agent.log_alpha.detach().exp())
    assert alphas[-50.0] < 0.5 < alphas[50.0]


def test_default_target_entropy_is_minus_the_action_dimension() -> None:
    assert _agent().table.hyper["target_entropy"].tolist() == [-2.0]
    assert _agent(target_entropy=0.5).table.hyper["target_entropy"].tolist() == [0.5]


def test_a_fixed_entropy_coefficient_does_not_move() -> None:
    for alpha in (0.2, 0.0):  # 0: log alpha is -inf, which must not make the loss NaN
        agent = _agent(auto_entropy=False, alpha=alpha)
        before = agent.log_alpha.clone()
        for seed in range(3):
            diagnostics = agent.update(_batch(seed))
        assert torch.equal(agent.log_alpha, before)
        assert torch.isfinite(diagnostics["critic_loss"])


@pytest.mark.parametrize("max_grad_norm", [0.0, 0.5])
def test_the_table_step_is_torch_adam_with_clipping(max_grad_norm: float) -> None:
    """The row-wise Adam and clipping of AgentTable against torch.optim.Adam and
    clip_grad_norm_ fed the same gradients (the SAC loss's, taken by autograd)."""
    agent = _agent(max_grad_norm=max_grad_norm, lr=1e-2)
    reference = copy.deepcopy(agent.nets)
    actor_params = list(reference.actor.parameters())
    critic_params = list(reference.critic.parameters())
    trained = [*actor_params, *critic_params, reference.log_alpha]
    for p in trained:
        p.requires_grad_(True)
    optimizer = torch.optim.Adam(trained, lr=1e-2)
    for seed in range(5):
        batch = _batch(seed)
        state = agent.generator.get_state()
        agent.update(batch)
        generator = torch.Generator().set_state(state)
        noise_next = torch.randn(len(batch), 2, generator=generator)
        noise = torch.randn(len(batch), 2, generator=generator)
        hyper = {k: v[0] for k, v in agent.own_table.hyper.items()}
        loss, _ = reference(
            loss_data(batch, torch.ones(len(batch)), noise_next, noise), hyper, "joint"
        )
        optimizer.zero_grad()
        loss.backward()
        if max_grad_norm:
            torch.nn.utils.clip_grad_norm_(actor_params, max_grad_norm)
            torch.nn.utils.clip_grad_norm_(critic_params, max_grad_norm)
        optimizer.step()
        with torch.no_grad():
            for target, online in zip(
                reference.critic_target.parameters(), critic_params, strict=True
            ):
                target.lerp_(online, 5e-3)
        for (name, p), q in zip(agent.nets.named_parameters(), reference.parameters(), strict=True):
            torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6, msg=name)


@pytest.mark.parametrize("part", ["joint", "critic", "actor"])
def test_a_table_row_steps_the_same_whatever_rows_share_its_optimiser_call(part: str) -> None:
    """Rows with the same learning rate and step count take one Adam call (``joint``): each
    must move bit for bit as in a one-row table, also with other rates, step counts and
    inactive rows beside it."""
    layout = _agent().layout
    lrs, steps = [1e-3, 1e-3, 1e-3, 3e-4, 1e-3, 1e-3], [4.0, 4.0, 4.0, 4.0, 4.0, 7.0]
    generator = torch.Generator().manual_seed(0)
    shared = AgentTable(layout, len(lrs), torch.device("cpu"))
    for name in ("params", "target", "adam_m"):
        getattr(shared, name).copy_(torch.randn(getattr(shared, name).shape, generator=generator))
    shared.adam_v.copy_(torch.rand(shared.adam_v.shape, generator=generator))
    alone = []
    for row, (lr, step) in enumerate(zip(lrs, steps, strict=True)):
        shared.set_hyper(row, {"lr": lr, "tau": 0.01, "max_grad_norm": 0.0})
        state = {**shared.row_state(row), "adam_step": torch.tensor(step)}
        shared.load_row(row, state)
        table = AgentTable(layout, 1, torch.device("cpu"))
        table.load_row(0, state)
        table.set_hyper(0, shared.row_hyper(row))
        alone.append(table)
    active = torch.tensor([True, True, False, True, True, True])
    for update in range(3):
        grads = torch.randn(len(lrs), layout.size, generator=generator)
        shared.step(grads.clone(), part, None if update == 0 else active)
        for row, table in enumerate(alone):
            if update == 0 or active[row]:
                table.step(grads[row : row + 1].clone(), part, None)
    for row, table in enumerate(alone):
        for name, value in table.row_state(0).items():
            assert torch.equal(shared.row_state(row)[name], value), (row, name)
    assert shared.step_values == [float(v) for v in shared.adam_step]


def test_joint_gradients_give_each_network_only_its_own_loss() -> None:
    agent = _agent()
    data = loss_data(_batch(), torch.ones(32), torch.randn(32, 2), torch.randn(32, 2))
    hyper = {k: v[0] for k, v in agent.table.hyper.items()}
    params = {name: agent.nets.get_parameter(name) for name in agent.layout.names}
    joint, _ = sac_gradients(agent.nets, params, data, hyper, "joint")
    critic, _ = sac_gradients(agent.nets, params, data, hyper, "critic")
    actor, _ = sac_gradients(agent.nets, params, data, hyper, "actor")
    for name, g in joint.items():
        alone = critic[name] if name.startswith("critic.") else actor[name]
        torch.testing.assert_close(g, alone, rtol=1e-6, atol=1e-7, msg=name)


@pytest.mark.parametrize(
    ("encoder", "order", "dropout", "passes"),
    [
        ("rnn", "joint", 0.1, 1),  # the actor loss reuses the critic loss's context
        ("rnn", "sequential", 0.1, 2),  # the actor loss sees the updated critic
        ("tx", "joint", 0.1, 2),  # dropout: two passes draw different masks
        ("tx", "joint", 0.0, 1),
    ],
)
def test_the_critic_encodes_the_window_once_when_its_context_can_be_shared(
    encoder: str, order: str, dropout: float, passes: int
) -> None:
    torch.manual_seed(0)
    cfg = SACConfig(update_order=order, max_grad_norm=0.0)
    spec = ModelSpec(encoder, "single", (16, 16), history_length=3, tx_dropout=dropout)
    agent = SAC(3, 2, spec, cfg, 1)
    batch = _batch()
    batch.history = torch.randn(32, 3, 6)
    batch.next_history = torch.randn(32, 3, 6)
    calls: list[int] = []
    agent.critic.encoder.register_forward_hook(lambda *_: calls.append(1))
    agent.update(batch)
    assert len(calls) == passes


@pytest.mark.parametrize("order", ["joint", "sequential"])
def test_the_compiled_loss_steps_like_the_eager_one(order: str) -> None:
    """sac.compile: the same update as the eager loss, to float rounding (inductor fuses and
    reorders the arithmetic, so not bit for bit)."""
    eager, compiled = _agent(update_order=order), _agent(update_order=order, compile=True)
    assert torch.equal(_flat(eager.nets), _flat(compiled.nets))
    for seed in range(3):
        eager.update(_batch(seed))
        compiled.update(_batch(seed))
    torch.testing.assert_close(_flat(compiled.nets), _flat(eager.nets), rtol=1e-5, atol=1e-6)


@pytest.mark.slow  # inductor compiles the transformer's loss for about two minutes
def test_the_compiled_transformer_loss_draws_the_eager_dropout_masks() -> None:
    """sac.compile of a transformer with dropout: the masks come from the agent's generator in
    the traced graph too (the torch ops of the hash, no graph break), so the compiled update
    agrees with the eager one to float rounding."""
    from torch._dynamo.utils import counters

    def agent(compile: bool) -> SAC:
        torch.manual_seed(0)
        cfg = SACConfig(max_grad_norm=0.0, compile=compile)
        spec = ModelSpec("tx", "single", (16, 16), history_length=3, tx_dropout=0.1)
        return SAC(3, 2, spec, cfg, 1)

    eager, compiled = agent(False), agent(True)
    counters.clear()
    losses: dict[str, list[float]] = {"eager": [], "compiled": []}
    for seed in range(2):
        for name, trained in (("eager", eager), ("compiled", compiled)):
            batch = _batch(seed)
            gen = torch.Generator().manual_seed(seed)
            batch.history = torch.randn(32, 3, 6, generator=gen)
            batch.next_history = torch.randn(32, 3, 6, generator=gen)
            out = trained.update(batch)
            losses[name] += [float(out["critic_loss"]), float(out["actor_loss"])]
    assert not counters["graph_break"]
    # Other masks would move the losses by percents; rounding moves them by about 1e-7.
    np.testing.assert_allclose(losses["compiled"], losses["eager"], rtol=1e-5)
    # Adam turns the rounding of near-zero gradients into steps of up to lr: a few elements.
    difference = (_flat(compiled.nets) - _flat(eager.nets)).abs()
    assert float(difference.max()) < 1e-4 and float((difference > 1e-6).float().mean()) < 0.01


@pytest.mark.parametrize("order", ["joint", "sequential"])
def test_a_deep_copy_trains_exactly_as_its_original_and_apart_from_it(order: str) -> None:
    """``copy.deepcopy`` of a trained agent (a snapshot kept per task, say) is an agent of its
    own: updated alike, it stays bit for bit equal to its original over several updates,
    and updating it leaves the original as it was. (A copied ``nn.Parameter`` no longer views
    its table row; before the copy re-attached, its second update read stale parameters.)"""
    agent = _agent(update_order=order)
    agent.update(_batch(0))
    snapshot = copy.deepcopy(agent)
    original_state = _flat(agent.nets)
    for seed in range(1, 4):
        snapshot.update(_batch(seed))
    assert torch.equal(_flat(agent.nets), original_state)  # the copy trained alone
    for seed in range(1, 4):
        agent.update(_batch(seed))
    assert torch.equal(_flat(agent.nets), _flat(snapshot.nets))
    assert torch.equal(agent.table.params, snapshot.table.params)
    assert torch.equal(agent.table.adam_v, snapshot.table.adam_v)
    assert torch.equal(agent.generator.get_state(), snapshot.generator.get_state())


@pytest.mark.parametrize(
    ("encoder", "head", "history"),
    [("taskid", "multi", 1), ("rnn", "multi", 3), ("tx", "single", 3)],
)
def test_a_padded_agent_saves_and_loads_its_single_runs_state(
    encoder: str, head: str, history: int
) -> None:
    """A padded agent's state (checkpoints) and actor state (snapshots) are those of the same
    agent built alone, bit for bit, after updates too; that state loads into an agent of
    other padding, whose own state is then the same again, its padding zero."""
    spec = ModelSpec(encoder, head, (8, 16), history_length=history, tx_dropout=0.0)
    padding = Padding((16, 16), 5 if encoder == "tx" else None, 4, 4 if head == "multi" else None)
    other = Padding((32, 16), 4 if encoder == "tx" else None, 6, 6 if head == "multi" else None)
    agents = []
    for pad in (None, padding, other):
        torch.manual_seed(0)
        agents.append(SAC(3, 2, spec, SACConfig(), 3, pad_to=pad))
    alone, padded, elsewhere = agents
    batch = Batch(
        obs=torch.randn(8, 3),
        action=torch.rand(8, 2) * 2 - 1,
        reward=torch.randn(8),
        next_obs=torch.randn(8, 3),
        terminated=torch.zeros(8),
        task=torch.randint(0, 3, (8,)),
        history=torch.randn(8, history, 3 + 2 + 1) if spec.needs_history else None,
        next_history=torch.randn(8, history, 3 + 2 + 1) if spec.needs_history else None,
    )

    def same(a: dict, b: dict) -> None:
        assert a.keys() == b.keys()
        for key in a:
            if isinstance(a[key], dict):
                same(a[key], b[key])
            elif isinstance(a[key], torch.Tensor):
                assert torch.equal(a[key], b[key]), key
            else:
                assert a[key] == b[key], key

    same(padded.state_dict(), alone.state_dict())
    same(padded.actor_state(), alone.actor.state_dict())
    alone.update(batch)
    if encoder == "tx":  # the population's window: zero steps in front, which attention masks
        front = torch.zeros(8, 2, 3 + 2 + 1)
        assert batch.history is not None and batch.next_history is not None
        batch.history = torch.cat([front, batch.history], dim=1)
        batch.next_history = torch.cat([front, batch.next_history], dim=1)
    padded.update(batch)
    # to float rounding: sums over the padding associate differently (and Adam's first step
    # moves a parameter by up to lr, 3e-4, whatever the size of its gradient)
    rows = padded.state_dict()["row"], alone.state_dict()["row"]
    for a, b in zip(*(row.values() for row in rows), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)
    elsewhere.load_state_dict(padded.state_dict())
    same(elsewhere.state_dict(), padded.state_dict())
    own = elsewhere.own_row(elsewhere.table.params[0])
    assert torch.count_nonzero(elsewhere.table.params[0]) == torch.count_nonzero(own)
