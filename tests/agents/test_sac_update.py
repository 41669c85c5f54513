"""SAC.update options: the update order and the entropy target."""

from __future__ import annotations

import pytest
import torch

from tacrl.agents.sac import SAC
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
    steps = {int(s["step"]) for s in agent.optimizer.state_dict()["state"].values()}
    assert steps == {3}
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
    assert _agent().target_entropy == -2.0
    assert _agent(target_entropy=0.5).target_entropy == 0.5
