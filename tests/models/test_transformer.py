"""The transformer (TX) history encoder.

Guarantees checked: the context width matches the RNN's; leading padding is invisible (a window
and its valid suffix with less or more zero padding give the same context, because padded keys
are masked and positions count back from the newest step); positions are used; the option
variants are really different models; dropout acts only in training with gradients enabled, so
acting and evaluation are deterministic; SAC trains through it; the written-out layers compute
what ``nn.TransformerEncoder`` computes.
"""

from __future__ import annotations

import pytest
import torch

from tacrl.agents.sac import SAC
from tacrl.batch import Batch
from tacrl.config import SACConfig
from tacrl.models import ModelSpec, build_actor_critic
from tacrl.models.encoders import TransformerEncoder, sinusoidal_positions
from tacrl.models.history import tuple_dim

OBS, ACT, HIST = 3, 2, 8
D = tuple_dim(OBS, ACT)  # 6
VARIANTS = [
    (positional, token, heads)
    for positional in ("learned", "sinusoidal")
    for token in ("learned", "none")
    for heads in (1, 2)
]


def _windows(batch: int, valid: list[int], gen: torch.Generator, h: int = HIST) -> torch.Tensor:
    """Left zero-padded windows ``[batch, h, D]``; row i has its last ``valid[i]`` steps set."""
    window = torch.randn(batch, h, D, generator=gen)
    for i, n in enumerate(valid):
        window[i, : h - n] = 0.0
    return window


def _encoder(**kwargs: object) -> TransformerEncoder:
    options: dict = {"context_size": 30, "history_length": HIST, "dropout": 0.0} | kwargs
    return TransformerEncoder(D, **options)


@pytest.mark.parametrize(("positional", "token", "heads"), VARIANTS)
def test_context_shape_and_padding_invariance(positional: str, token: str, heads: int) -> None:
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    encoder = _encoder(
        positional=positional, token_embedding=token, num_heads=heads, num_layers=2
    ).eval()
    window = _windows(4, [1, 2, 3, 3], gen)
    z = encoder(None, window)
    assert z.shape == (4, 30) and bool(torch.isfinite(z).all())
    # Same valid suffix, less leading padding: same context (every row has <= 3 valid steps).
    for length in (3, 5):
        torch.testing.assert_close(encoder(None, window[:, -length:]), z, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(
    ("token", "heads", "layers"), [("learned", 1, 1), ("learned", 2, 2), ("none", 2, 2)]
)
def test_the_written_out_layers_compute_what_nn_transformer_encoder_computes(
    token: str, heads: int, layers: int
) -> None:
    """The encoder's own layer forward pass (attention as matmuls, layer norm as plain ops,
    the last layer for the newest token alone) gives ``nn.TransformerEncoder``'s context and
    gradients, on padded windows, to float rounding."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(2)
    encoder = _encoder(token_embedding=token, num_heads=heads, num_layers=layers).eval()
    window = _windows(16, [1, 2, 3, 5, 8, 8, 8, 4] * 2, gen)

    def through_nn(window: torch.Tensor) -> torch.Tensor:
        valid = window.ne(0).any(dim=-1).cumsum(dim=1) > 0
        valid[:, -1] = True
        if encoder.token is not None:
            tokens = encoder.token(window) * encoder.d_model**0.5
        else:
            tokens = torch.nn.functional.pad(window, (0, encoder.d_model - D))
        tokens = tokens + encoder.position[: window.shape[1]].flip(0)
        return encoder.output(encoder.layers(tokens, src_key_padding_mask=~valid)[:, -1])

    mine, theirs = encoder(None, window), through_nn(window)
    torch.testing.assert_close(mine, theirs, atol=1e-6, rtol=1e-5)
    params = list(encoder.parameters())
    grads_mine = torch.autograd.grad(mine.pow(2).sum(), params, allow_unused=True)
    grads_theirs = torch.autograd.grad(theirs.pow(2).sum(), params, allow_unused=True)
    for a, b in zip(grads_mine, grads_theirs, strict=True):
        if a is None or b is None:
            assert a is None and b is None
        else:
            torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)


def test_padding_would_matter_without_the_mask() -> None:
    # Guards the test above: unmasked, the padded tokens (zeros plus positional embeddings) move
    # the context, so the invariance is the mask's doing.
    torch.manual_seed(0)
    encoder = _encoder().eval()
    window = _windows(2, [2, 3], torch.Generator().manual_seed(1))
    tokens = encoder.token(window) * encoder.d_model**0.5 + encoder.position[:HIST].flip(0)
    unmasked = encoder.output(encoder.layers(tokens)[:, -1])
    assert not torch.allclose(unmasked, encoder(None, window), atol=1e-3)


def test_the_newest_step_is_never_masked() -> None:
    encoder = _encoder().eval()
    z = encoder(None, torch.zeros(2, HIST, D))  # all-zero window: only the newest step attends
    assert bool(torch.isfinite(z).all())


def test_a_step_with_one_nonzero_or_nan_element_is_not_padding() -> None:
    # Padding is the all-zero prefix: a tuple with a single nonzero (even a tiny or negative
    # one) counts as a step, -0.0 counts as zero, and a NaN is a step whose NaN reaches the
    # context (not masked away, so a diverged run shows).
    torch.manual_seed(0)
    encoder = _encoder().eval()
    window = _windows(1, [2], torch.Generator().manual_seed(4))
    z = encoder(None, window)
    negative_zero = window.clone()
    negative_zero[0, 0, 3] = -0.0
    torch.testing.assert_close(encoder(None, negative_zero), z, rtol=0, atol=0)
    for value in (1e-30, -2.0):
        marked = window.clone()
        marked[0, 0, 3] = value
        assert not torch.equal(encoder(None, marked), z)
    marked = window.clone()
    marked[0, 0, 3] = float("nan")
    assert bool(torch.isnan(encoder(None, marked)).all())


@pytest.mark.parametrize("positional", ["learned", "sinusoidal"])
def test_positions_are_used(positional: str) -> None:
    torch.manual_seed(0)
    encoder = _encoder(positional=positional).eval()
    window = _windows(1, [HIST], torch.Generator().manual_seed(2))
    swapped = window[:, [1, 0, *range(2, HIST)]]  # swap the two oldest steps
    assert not torch.allclose(encoder(None, window), encoder(None, swapped), atol=1e-4)


def _count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_variants_are_different_models() -> None:
    window = _windows(3, [HIST, 4, 1], torch.Generator().manual_seed(3))
    models = {}
    for positional, token, heads in VARIANTS:
        torch.manual_seed(0)
        models[positional, token, heads] = _encoder(
            positional=positional, token_embedding=token, num_heads=heads, hidden_size=16
        ).eval()
    # Learned positions are parameters [h, d_model]; sinusoidal ones are a fixed table.
    assert _count(models["learned", "learned", 1]) - _count(models["sinusoidal", "learned", 1]) == (
        HIST * 16
    )
    assert "position" not in dict(models["sinusoidal", "learned", 1].named_parameters())
    # Token embedding: d_model = hidden size (learned) or the tuple width D (none).
    assert models["learned", "learned", 1].d_model == 16
    assert models["learned", "none", 1].d_model == D
    assert models["learned", "learned", 1].token is not None
    assert models["learned", "none", 1].token is None
    outputs = [m(None, window) for m in models.values()]
    for i in range(len(outputs)):
        for j in range(i + 1, len(outputs)):
            assert not torch.allclose(outputs[i], outputs[j], atol=1e-4), (i, j)


def test_raw_tokens_are_zero_padded_to_a_multiple_of_the_heads() -> None:
    encoder = TransformerEncoder(5, token_embedding="none", num_heads=2, history_length=4)
    assert encoder.d_model == 6
    assert encoder(None, torch.randn(3, 4, 5)).shape == (3, 30)


def test_invalid_options_are_refused() -> None:
    with pytest.raises(ValueError, match="tx_positional"):
        TransformerEncoder(D, positional="rotary")
    with pytest.raises(ValueError, match="tx_token_embedding"):
        TransformerEncoder(D, token_embedding="conv")
    with pytest.raises(ValueError, match="divisible"):
        TransformerEncoder(D, hidden_size=15, num_heads=2)
    with pytest.raises(ValueError, match="history"):
        TransformerEncoder(D, history_length=4)(None, torch.randn(1, 5, D))


def test_sinusoidal_table() -> None:
    table = sinusoidal_positions(4, 5)
    assert table.shape == (4, 5)
    assert table[0].tolist() == [0.0, 1.0, 0.0, 1.0, 0.0]
    torch.testing.assert_close(table[2, 0], torch.sin(torch.tensor(2.0)))


def test_dropout_only_in_training_with_gradients() -> None:
    torch.manual_seed(0)
    encoder = _encoder(dropout=0.5)
    window = _windows(4, [HIST, 5, 2, 1], torch.Generator().manual_seed(4))
    # Training mode, gradients on (a loss computation): stochastic.
    assert not torch.allclose(encoder(None, window), encoder(None, window))
    # Training mode under no_grad (acting, SAC targets): deterministic, equal to eval mode.
    with torch.no_grad():
        first, second = encoder(None, window), encoder(None, window)
    assert torch.equal(first, second)
    # ... and stochastic again once gradients are back on.
    assert not torch.allclose(encoder(None, window), encoder(None, window))
    encoder.eval()
    evaluated = encoder(None, window)
    assert torch.equal(evaluated, encoder(None, window))
    torch.testing.assert_close(evaluated, first)


def _history_batch(gen: torch.Generator, n: int = 16) -> Batch:
    history = _windows(n, [int(v) for v in torch.randint(1, HIST + 1, (n,), generator=gen)], gen)
    next_history = torch.cat([history[:, 1:], torch.randn(n, 1, D, generator=gen)], dim=1)
    return Batch(
        obs=history[:, -1, :OBS].clone(),
        action=torch.rand(n, ACT, generator=gen) * 2 - 1,
        reward=torch.randn(n, generator=gen),
        next_obs=next_history[:, -1, :OBS].clone(),
        terminated=torch.zeros(n),
        history=history,
        next_history=next_history,
    )


def test_sac_trains_through_the_transformer_and_acts_deterministically() -> None:
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(5)
    spec = ModelSpec("tx", "single", (16, 16), history_length=HIST, tx_hidden_size=8, tx_heads=2)
    assert spec.needs_history and not spec.needs_task_id
    agent = SAC(OBS, ACT, spec, SACConfig(auto_entropy=True), num_tasks=2)
    assert agent.uses_history
    encoders = [agent.actor.encoder, agent.critic.encoder]
    before = [[p.detach().clone() for p in e.parameters()] for e in encoders]
    batch = _history_batch(gen)
    for _ in range(3):
        diagnostics = agent.update(batch)
    assert all(bool(torch.isfinite(v)) for v in diagnostics.values())
    for encoder, old in zip(encoders, before, strict=True):
        assert any(not torch.equal(a, p) for a, p in zip(old, encoder.parameters(), strict=True))
    # Acting (modules still in training mode, dropout 0.1): deterministic actions repeat exactly.
    assert agent.actor.training
    first = agent.act(batch.obs, history=batch.history, deterministic=True)
    assert torch.equal(first, agent.act(batch.obs, history=batch.history, deterministic=True))


def test_build_with_tx_and_multi_heads() -> None:
    spec = ModelSpec("tx", "multi", (8,), history_length=4, tx_positional="sinusoidal")
    assert spec.needs_history and spec.needs_task_id
    actor, critic = build_actor_critic(spec, OBS, ACT, num_tasks=3)
    assert isinstance(actor.encoder, TransformerEncoder)
    assert isinstance(critic.encoder, TransformerEncoder)
    assert actor.encoder is not critic.encoder
