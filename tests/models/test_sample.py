"""The tanh-Gaussian sample kernel (``kernels/sample.cpp``, ``Actor.sample`` with
``model.trunk_kernel``): the torch ops' action, log-probability and gradients to rounding, with
log-stds beyond the clamp and pre-tanh values far out; each member's bits whatever runs beside
it; NaN through; the torch ops wherever the kernel does not apply."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor, nn
from torch.func import functional_call, grad, vmap

from tacrl.models import fused_gru
from tacrl.models.encoders import NoContext
from tacrl.models.heads import SingleActorHead
from tacrl.models.networks import LOG_STD_MAX, LOG_STD_MIN, Actor

pytestmark = pytest.mark.skipif(not fused_gru.available()[0], reason="the kernels do not build")


def _sample(mean: Tensor, log_std: Tensor, noise: Tensor) -> list[Tensor]:
    return fused_gru._kernel().squashed_sample(mean, log_std, noise, LOG_STD_MIN, LOG_STD_MAX)


def _actors(obs_dim: int, act_dim: int, seed: int) -> tuple[Actor, Actor]:
    """An actor on the kernels and one on torch's ops, with the same parameters."""
    actors = []
    for kernel in ("fused", "python"):
        torch.manual_seed(seed)
        head = SingleActorHead(32, act_dim)
        actors.append(Actor(obs_dim, NoContext(), [32, 32], head, trunk_kernel=kernel))
    return actors[0], actors[1]


@pytest.mark.parametrize(("batch", "act_dim"), [(1, 1), (5, 3), (128, 8), (37, 17)])
def test_the_kernel_computes_the_torch_sample(batch: int, act_dim: int) -> None:
    """Actions, log-probabilities and the gradients of the actor's parameters and input
    through both, to rounding (1e-5 of each tensor's largest entry: a gradient sums paths
    that cancel); the log-std head scaled and shifted so that some log-stds lie beyond the
    clamp at either end (no gradient there) and some actions saturate."""
    fused, plain = _actors(6, act_dim, seed=batch)
    for actor in (fused, plain):
        with torch.no_grad():  # log-std units about +3 (beyond the top), -21 (the bottom), 0
            actor.head.linear.weight.mul_(8.0)
            actor.head.linear.bias[act_dim:] += torch.tensor([3.0, -21.0, 0.0]).repeat(act_dim)[
                :act_dim
            ]
    generator = torch.Generator().manual_seed(3)
    obs = torch.randn(batch, 6, generator=generator)
    noise = torch.randn(batch, act_dim, generator=generator)
    g_action = torch.randn(batch, act_dim, generator=generator)
    g_log_prob = torch.randn(batch, generator=generator)

    def run(actor: Actor) -> tuple[Tensor, ...]:
        x = obs.clone().requires_grad_()
        action, log_prob = actor.sample(x, None, None, noise)
        leaves = [x, *actor.parameters()]
        grads = torch.autograd.grad([action, log_prob], leaves, [g_action, g_log_prob])
        return (action, log_prob, *grads)

    ours, want = run(fused), run(plain)
    _, log_std = plain(obs, None, None)
    for a, b in zip(ours, want, strict=True):  # to rounding, relative to each tensor's scale
        assert (a - b).abs().max() <= 1e-5 * b.abs().max() + 1e-6
    if batch * act_dim > 100:  # the cases reach the clamp and saturate
        raw = plain._gaussian(obs, None, None)[1]
        assert (raw > LOG_STD_MAX).any() and (raw < LOG_STD_MIN).any()
        assert (ours[0].abs() == 1.0).any()
    with torch.no_grad():
        assert torch.equal(fused.sample(obs, None, None, noise)[0], ours[0])
    assert log_std.shape == (batch, act_dim)


@pytest.mark.parametrize("threads", [1, 2])
def test_a_member_computes_the_same_bits_alone_among_members_and_on_any_thread_count(
    threads: int,
) -> None:
    """Member 1 of three against member 1 alone, forward and backward, bit for bit; the
    mean and log-std as the halves of one head output (strided rows), as the actor passes
    them."""
    generator = torch.Generator().manual_seed(5)
    out = (torch.randn(3, 128, 16, generator=generator) * 2).requires_grad_()
    noise = torch.randn(3, 128, 8, generator=generator)
    upstream = [torch.randn(3, 128, 8, generator=generator), torch.randn(3, 128)]

    def run(out: Tensor, noise: Tensor, upstream: list[Tensor]) -> tuple[Tensor, ...]:
        action, log_prob = _sample(*out.chunk(2, dim=-1), noise)
        return (action, log_prob, *torch.autograd.grad([action, log_prob], [out], upstream))

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        together = run(out, noise, upstream)
        alone = run(out[1:2].detach().requires_grad_(), noise[1:2], [u[1:2] for u in upstream])
    finally:
        torch.set_num_threads(before)
    for a, b in zip(together, alone, strict=True):
        assert torch.equal(a[1:2], b)


def test_a_nan_reaches_the_action_and_the_log_probability() -> None:
    mean = torch.tensor([[[float("nan"), 0.3], [0.1, 0.2]]])
    log_std = torch.tensor([[[0.0, 0.0], [float("nan"), 0.0]]])
    action, log_prob = _sample(mean, log_std, torch.ones(1, 2, 2))
    assert torch.isnan(action[0, 0, 0]) and torch.isnan(log_prob).all()
    assert torch.isfinite(action[0, 0, 1])


def test_per_sample_gradients_take_the_torch_ops() -> None:
    """Under ``vmap(grad(...))`` (the gradient-conflict analysis) a fused actor's sample is
    the torch ops', bit for bit."""
    fused, plain = _actors(4, 2, seed=7)
    generator = torch.Generator().manual_seed(8)
    obs, noise = torch.randn(5, 4, generator=generator), torch.randn(5, 2, generator=generator)

    def per_sample(actor: nn.Module) -> dict[str, Tensor]:
        params = dict(actor.named_parameters())

        def loss(p: dict[str, Tensor], o: Tensor, n: Tensor) -> Tensor:
            action, log_prob = functional_call(actor, p, (o[None], None, None, n[None]), {})
            return action.sum() + log_prob.sum()

        def call(p: dict[str, Tensor], o: Tensor, n: Tensor) -> Tensor:
            return loss(p, o, n)

        return vmap(grad(call), in_dims=(None, 0, 0))(params, obs, noise)

    class Sampling(nn.Module):
        def __init__(self, actor: Actor) -> None:
            super().__init__()
            self.actor = actor

        def forward(self, o: Tensor, t: None, h: None, n: Tensor) -> tuple[Tensor, Tensor]:
            return self.actor.sample(o, t, h, n)

    ours, want = per_sample(Sampling(fused)), per_sample(Sampling(plain))
    assert all(torch.equal(ours[name], want[name]) for name in want)
