"""The ensemble layers under ``vmap``: a population's members compute what they compute alone."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor, nn
from torch.func import grad, vmap

from tacrl.models.layers import (
    EnsembleLinear,
    EnsembleMLP,
    EnsembleMultiLinear,
    ensemble_affine,
    fold_where_vmap_rounds_differently,
)


def _loss(fold: bool) -> object:
    def loss(bias: Tensor, x: Tensor, weight: Tensor, upstream: Tensor) -> Tensor:
        return (torch.relu(ensemble_affine(bias, x, weight, fold)) * upstream).sum()

    return loss


# (batch, in, out): one-unit heads, a first layer of few inputs, hidden layers, an odd batch.
SHAPES = [(32, 16, 1), (32, 4, 16), (128, 64, 1), (128, 64, 4), (128, 64, 64), (5, 8, 2)]


@pytest.mark.parametrize(
    ("batch", "in_dim", "out_dim", "transposed", "as_table"),
    [(b, i, o, t, table) for (b, i, o) in SHAPES for t in (False, True) for table in (False, True)],
)
def test_folded_members_get_exactly_their_own_outputs_and_gradients(
    batch: int, in_dim: int, out_dim: int, transposed: bool, as_table: bool
) -> None:
    """Under ``vmap(grad(...))`` the folded ``baddbmm`` gives each member bit for bit the
    output and gradients of its own unbatched ``baddbmm`` with autograd, on every CPU (torch's
    own batching rule does not on some: AVX2 MKL, one-unit outputs, and the input gradient of
    a first layer of 4 inputs). ``as_table``: the members' weights and biases are views of the
    rows of a larger table, as in a population (the member dimension then does not merge as a
    view), and the input is one ``[B, in]`` per member broadcast over the ensemble, as a
    critic's first layer reads it."""
    generator = torch.Generator().manual_seed(batch * in_dim + out_dim)
    members, ensemble = 4, 2

    def draw(*shape: int) -> Tensor:
        return torch.randn(members, ensemble, *shape, generator=generator)

    if as_table:
        size = ensemble * in_dim * out_dim
        rows = torch.randn(members, size + ensemble * out_dim + 16, generator=generator)
        shape = (out_dim, in_dim) if transposed else (in_dim, out_dim)
        weight = rows[:, :size].view(members, ensemble, *shape)
        weight = weight.mT if transposed else weight
        bias = rows[:, size : size + ensemble * out_dim].view(members, ensemble, 1, out_dim)
        shared = torch.randn(members, batch, in_dim, generator=generator)
    else:
        weight = draw(out_dim, in_dim).mT if transposed else draw(in_dim, out_dim)
        bias, shared = draw(1, out_dim), None
    x = draw(batch, in_dim) if shared is None else shared
    upstream = draw(batch, out_dim)

    def spread(x: Tensor) -> Tensor:  # a shared input, read by every ensemble member
        return x if x.dim() == 3 else x.unsqueeze(0).expand(ensemble, -1, -1)

    def loss(bias: Tensor, x: Tensor, weight: Tensor, upstream: Tensor) -> Tensor:
        return _loss(True)(bias, spread(x), weight, upstream)

    batched = vmap(grad(loss, argnums=(0, 1, 2)))(bias, x, weight, upstream)
    outputs = vmap(lambda b, x, w: ensemble_affine(b, spread(x), w, True))(bias, x, weight)
    for k in range(members):
        leaves = [t[k].clone().requires_grad_() for t in (bias, x)]
        own_weight = weight[k].detach().clone()
        if transposed:
            own_weight = own_weight.mT.contiguous().mT
        own_weight.requires_grad_()
        out = torch.baddbmm(leaves[0], spread(leaves[1]), own_weight)
        assert torch.equal(out, outputs[k])
        alone = torch.autograd.grad(
            (torch.relu(out) * upstream[k]).sum(), [leaves[0], leaves[1], own_weight]
        )
        for name, mine, theirs in zip(("bias", "x", "weight"), batched, alone, strict=True):
            assert torch.equal(mine[k], theirs), name


def test_a_folded_layer_outside_vmap_is_the_plain_layer() -> None:
    """Folding changes nothing for a direct call (single runs): same outputs and gradients."""
    torch.manual_seed(0)
    plain = nn.Sequential(EnsembleMLP(2, 6, [16, 8]), EnsembleLinear(2, 8, 1))
    folded = nn.Sequential(EnsembleMLP(2, 6, [16, 8]), EnsembleLinear(2, 8, 1))
    folded.load_state_dict(plain.state_dict())
    for layer in folded.modules():
        if isinstance(layer, EnsembleLinear):
            layer.fold_vmapped = True
    x = torch.randn(2, 32, 6)
    out_plain, out_folded = plain(x), folded(x)
    assert torch.equal(out_plain, out_folded)
    out_plain.sum().backward()
    out_folded.sum().backward()
    for (name, p), q in zip(plain.named_parameters(), folded.parameters(), strict=True):
        assert p.grad is not None and q.grad is not None
        assert torch.equal(p.grad, q.grad), name


def test_layers_fold_only_where_the_probe_finds_vmap_inexact() -> None:
    """Every ensemble layer gets a decision, and the count matches the flags."""
    torch.manual_seed(0)
    network = nn.Sequential(
        EnsembleMLP(2, 10, [64, 64]), EnsembleLinear(2, 64, 1), EnsembleMultiLinear(2, 3, 64)
    )
    count = fold_where_vmap_rounds_differently(network, 128)
    flags = [m.fold_vmapped for m in network.modules() if hasattr(m, "fold_vmapped")]
    assert len(flags) == 4 and count == sum(flags)
