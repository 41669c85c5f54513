"""Rebinding and members_vmap against torch.func's functional_call and vmap."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor, nn
from torch.func import functional_call, vmap

from tacrl.models.functional import Rebinding, members_vmap


class _Net(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.inner = nn.Sequential(nn.Linear(3, 4), nn.ReLU(), nn.Linear(4, 2))
        self.scale = nn.Parameter(torch.tensor(1.5))
        self.register_buffer("offset", torch.tensor([0.25, -0.5]))

    def forward(self, x: Tensor, shift: Tensor | None = None) -> Tensor:
        out = self.inner(x) * self.scale + self.offset
        return out if shift is None else out + shift


def _stacked(net: nn.Module, members: int) -> dict[str, Tensor]:
    generator = torch.Generator().manual_seed(1)
    return {
        name: torch.randn(members, *value.shape, generator=generator)
        for name, value in [*net.named_parameters(), *net.named_buffers()]
    }


def test_rebinding_gives_functional_calls_outputs_and_gradients() -> None:
    torch.manual_seed(0)
    net = _Net()
    own = {name: value.clone() for name, value in net.state_dict().items()}
    tensors = {name: value[0].requires_grad_() for name, value in _stacked(net, 1).items()}
    x = torch.randn(5, 3)
    ours = Rebinding(net).call(tensors, x)
    theirs = functional_call(net, tensors, (x,), tie_weights=False)
    assert torch.equal(ours, theirs)
    grads = torch.autograd.grad(ours.sum(), list(tensors.values()))
    expected = torch.autograd.grad(theirs.sum(), list(tensors.values()))
    assert all(torch.equal(a, b) for a, b in zip(grads, expected, strict=True))
    # The module's own tensors are back, and it computes with them again.
    assert all(torch.equal(value, own[name]) for name, value in net.state_dict().items())
    assert isinstance(net.inner[0].weight, nn.Parameter)


def test_rebinding_takes_several_dicts_and_restores_on_error() -> None:
    net = _Net()
    stacked = {name: value[0] for name, value in _stacked(net, 1).items()}
    inner = {n: v for n, v in stacked.items() if n.startswith("inner.")}
    rest = {n: v for n, v in stacked.items() if not n.startswith("inner.")}
    x = torch.randn(2, 3)
    assert torch.equal(Rebinding(net).call((inner, rest), x), functional_call(net, stacked, (x,)))
    weight = net.inner[0].weight
    with pytest.raises(RuntimeError):
        Rebinding(net).call(inner, torch.randn(2, 7))  # the wrong input width
    assert net.inner[0].weight is weight
    with pytest.raises(KeyError, match=r"inner\.9\.weight"):
        Rebinding(net).call({"inner.9.weight": torch.zeros(1)}, x)
    assert net.inner[0].weight is weight


def test_members_vmap_matches_torch_vmap_on_nested_arguments() -> None:
    net = _Net()
    members = 4
    stacked = _stacked(net, members)
    rebinding = Rebinding(net)

    def fn(params: dict[str, Tensor], inputs: tuple[Tensor, Tensor | None], scale: Tensor):
        out = rebinding.call(params, *inputs)
        return out.sum() * scale, {"out": out, "constant": torch.ones(2)}

    x = torch.randn(members, 5, 3)
    shared_shift = torch.randn(2)
    # A None argument under a batched dimension stays None (torch's needs a None there).
    for inputs, dims, theirs_dims in (
        ((x, None), 0, (0, None)),
        ((x, shared_shift), (0, None), (0, None)),
    ):
        ours = members_vmap(fn, in_dims=(0, dims, None))(stacked, inputs, torch.tensor(2.0))
        theirs_dims = (0, theirs_dims, None)
        theirs = vmap(fn, in_dims=theirs_dims)(stacked, inputs, torch.tensor(2.0))
        assert torch.equal(ours[0], theirs[0])
        assert ours[1].keys() == theirs[1].keys()
        assert all(torch.equal(ours[1][n], theirs[1][n]) for n in ours[1])
        assert ours[1]["constant"].shape == (members, 2)  # unbatched outputs are expanded


def test_members_vmap_batches_random_ops_and_refuses_without_a_batched_argument() -> None:
    def noisy(x: Tensor) -> Tensor:
        return x + torch.rand(3)

    torch.manual_seed(0)
    ours = members_vmap(noisy, in_dims=(0,), randomness="different")(torch.zeros(5, 3))
    torch.manual_seed(0)
    theirs = vmap(noisy, in_dims=(0,), randomness="different")(torch.zeros(5, 3))
    assert torch.equal(ours, theirs)
    assert not torch.equal(ours[0], ours[1])  # each member its own draws
    with pytest.raises(RuntimeError):
        members_vmap(noisy, in_dims=(0,))(torch.zeros(5, 3))  # randomness="error"
    with pytest.raises(ValueError, match="no argument is batched"):
        members_vmap(noisy, in_dims=(None,))(torch.zeros(5, 3))
