"""The written-out GRU encoder against torch's ``nn.GRU``: outputs and gradients."""

from __future__ import annotations

import pytest
import torch
from torch.func import functional_call, grad, vmap

from tacrl.models.encoders import GRUEncoder


@pytest.mark.parametrize("layers", [1, 2])
def test_gru_encoder_matches_nn_gru_outputs_and_gradients(layers: int) -> None:
    torch.manual_seed(0)
    encoder = GRUEncoder(tuple_dim=7, context_size=12, num_layers=layers)
    window = torch.randn(16, 5, 7)
    window[:4, :2] = 0.0  # left padding before an episode start
    reference = encoder.gru(window)[1][-1]
    ours = encoder(None, window)
    torch.testing.assert_close(ours, reference, rtol=1e-5, atol=1e-5)
    weights = torch.randn_like(reference)
    params = list(encoder.parameters())
    ours_grads = torch.autograd.grad((ours * weights).sum(), params)
    ref_grads = torch.autograd.grad((encoder.gru(window)[1][-1] * weights).sum(), params)
    for mine, theirs in zip(ours_grads, ref_grads, strict=True):
        torch.testing.assert_close(mine, theirs, rtol=1e-5, atol=1e-5)


def test_gru_encoder_under_vmap_gives_each_members_numbers() -> None:
    """What a population computes for member k equals what member k computes alone."""
    torch.manual_seed(0)
    members = [GRUEncoder(7, 12) for _ in range(3)]
    windows = torch.randn(3, 16, 5, 7)
    stacked = {
        name: torch.stack([dict(m.named_parameters())[name] for m in members])
        for name, _ in members[0].named_parameters()
    }

    def loss(params: dict[str, torch.Tensor], window: torch.Tensor) -> torch.Tensor:
        return functional_call(members[0], params, (None, window)).square().sum()

    batched = vmap(grad(loss))(stacked, windows)
    for k, member in enumerate(members):
        alone = torch.autograd.grad(
            member(None, windows[k]).square().sum(), list(member.parameters())
        )
        for (name, _), g in zip(member.named_parameters(), alone, strict=True):
            assert torch.equal(batched[name][k], g), name
