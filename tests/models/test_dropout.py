"""Dropout from a hashed counter: the kernel's masks are the torch ops', the distribution is
``F.dropout``'s, the seed comes from the global generator, and a population's vmap gives each
member a mask of its own."""

from __future__ import annotations

import pytest
import torch
from torch.func import vmap
from torch.nn import functional as F

from tacrl.models import fused_gru
from tacrl.models.dropout import dropout, hash_masks

needs_kernel = pytest.mark.skipif(
    not fused_gru.available()[0], reason="the compiled kernels do not build here"
)


@needs_kernel
@pytest.mark.parametrize("numel", [1, 2, 3, 64, 1001])
# 1 - 1e-11 rounds its threshold to 2^32: every element dropped, on both paths.
@pytest.mark.parametrize("p", [0.1, 0.5, 0.9, 1 - 1e-11])
def test_the_kernel_masks_are_the_torch_ops_masks(numel: int, p: float) -> None:
    seeds = torch.tensor([0, 1, 7, 2**62 - 1, -5], dtype=torch.int64)
    kernel = fused_gru._kernel().dropout_masks(seeds, numel, p)
    assert kernel.shape == (5, numel) and kernel.dtype == torch.float32
    assert torch.equal(kernel, hash_masks(seeds, numel, p))


@pytest.mark.parametrize("p", [0.1, 0.3])
def test_the_masks_drop_a_share_p_and_scale_the_rest_as_f_dropout(p: float) -> None:
    n = 200_000
    mask = hash_masks(torch.tensor([11]), n, p)[0]
    dropped = float((mask == 0).float().mean())
    # five binomial standard deviations
    assert abs(dropped - p) < 5 * (p * (1 - p) / n) ** 0.5
    reference = F.dropout(torch.ones(1000), p, training=True)
    assert set(mask.unique().tolist()) == set(reference.unique().tolist())
    # neighbouring elements (the two halves of one hash word) and words are not correlated
    kept = (mask > 0).float()
    for lag in (1, 2, 3):
        assert abs(float(torch.corrcoef(torch.stack((kept[:-lag], kept[lag:])))[0, 1])) < 0.01


def test_dropout_is_the_identity_off_training_or_at_zero() -> None:
    x = torch.randn(4, 5)
    assert dropout(x, 0.5, False) is x
    assert dropout(x, 0.0, True) is x
    with pytest.raises(ValueError, match=r"not in \[0, 1\)"):
        hash_masks(torch.tensor([1]), 4, 1.0)


def test_the_global_seed_decides_the_mask_and_the_gradient_is_the_mask() -> None:
    x = torch.randn(3, 8, 16, requires_grad=True)
    torch.manual_seed(4)
    first = dropout(x, 0.5, True)
    torch.manual_seed(4)
    again = dropout(x, 0.5, True)
    other = dropout(x, 0.5, True)
    assert torch.equal(first, again) and not torch.equal(first, other)
    first.sum().backward()
    assert x.grad is not None
    assert torch.equal(x.grad, first.detach() / x.detach())  # d(x * m)/dx = m


def test_a_vmap_gives_each_member_a_mask_of_its_own() -> None:
    x = torch.ones(6, 4000)
    torch.manual_seed(0)
    out = vmap(lambda v: dropout(v, 0.5, True), randomness="different")(x)
    dropped = (out == 0).float().mean(dim=1)
    assert bool(((dropped - 0.5).abs() < 0.05).all())
    assert len({tuple(row.tolist()) for row in (out == 0)}) == 6
    # under another transform (grad inside vmap) the torch ops make the masks
    grads = vmap(torch.func.grad(lambda v: dropout(v, 0.5, True).sum()), randomness="different")(x)
    assert set(grads.unique().tolist()) == {0.0, 2.0}
