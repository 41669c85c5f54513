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


@pytest.mark.parametrize(
    ("batch", "in_dim", "out_dim", "transposed"),
    [
        (b, i, o, t)
        for (b, i, o) in [(32, 16, 1), (128, 64, 1), (128, 64, 4), (128, 64, 64), (5, 8, 2)]
        for t in (False, True)
    ],
)
def test_folded_members_get_exactly_their_own_outputs_and_gradients(
    batch: int, in_dim: int, out_dim: int, transposed: bool
) -> None:
    """Under ``vmap(grad(...))`` the folded ``baddbmm`` gives each member bit for bit the
    output and gradients of its own unbatched ``baddbmm`` with autograd, on every CPU (torch's
    own batching rule does not on some: AVX2 MKL, one-unit outputs)."""
    generator = torch.Generator().manual_seed(batch * in_dim + out_dim)
    members, ensemble = 4, 2

    def draw(*shape: int) -> Tensor:
        return torch.randn(members, ensemble, *shape, generator=generator)

    weight = draw(out_dim, in_dim).mT if transposed else draw(in_dim, out_dim)
    bias, x, upstream = draw(1, out_dim), draw(batch, in_dim), draw(batch, out_dim)
    batched = vmap(grad(_loss(True), argnums=(0, 1, 2)))(bias, x, weight, upstream)
    outputs = vmap(lambda b, x, w: ensemble_affine(b, x, w, True))(bias, x, weight)
    for k in range(members):
        leaves = [t[k].clone().requires_grad_() for t in (bias, x)]
        own_weight = weight[k].detach().clone()
        if transposed:
            own_weight = own_weight.mT.contiguous().mT
        own_weight.requires_grad_()
        out = torch.baddbmm(leaves[0], leaves[1], own_weight)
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
