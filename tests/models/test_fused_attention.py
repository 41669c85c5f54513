"""The transformer encoder's fused front (``tacrl.models.fused_attention``).

The C++ kernel is ``kernels/attention.cpp``.

Guarantees checked: the kernel computes what the written-out torch ops compute (context and
every parameter's gradient, to rounding), for every option variant, padded windows, batches that
are not whole units of 64 windows, and with dropout, whose masks are the torch ops' own (the same
seeds drop the same elements); a population's member gets its single run's bits; the bits do not
depend on the thread count or on the window's memory layout; NaN propagates; the kernel choice
(``model.tx_kernel``) and its fallbacks.
"""

from __future__ import annotations

import pytest
import torch
from torch.func import functional_call, grad, stack_module_state, vmap

from tacrl.models import fused_gru
from tacrl.models.dropout import DropoutSeeds
from tacrl.models.encoders import TransformerEncoder
from tacrl.models.layers import batch_members_exactly

D, HIST = 9, 8


def _windows(batch: int, gen: torch.Generator, h: int = HIST) -> torch.Tensor:
    """Left zero-padded windows ``[batch, h, D]`` with 1 to h valid steps (every count)."""
    window = torch.randn(batch, h, D, generator=gen)
    for i in range(batch):
        window[i, : h - 1 - i % h] = 0.0
    return window


def _pair(**options: object) -> tuple[TransformerEncoder, TransformerEncoder]:
    """The same encoder twice: through the kernel and through the torch ops."""
    fused = TransformerEncoder(D, context_size=12, history_length=HIST, kernel="fused", **options)
    python = TransformerEncoder(D, context_size=12, history_length=HIST, kernel="python", **options)
    python.load_state_dict(fused.state_dict())
    assert (fused.kernel_used, python.kernel_used) == ("fused", "python")
    return fused, python


def _loss_and_grads(
    encoder: TransformerEncoder, window: torch.Tensor, seed: int | None
) -> tuple[torch.Tensor, list[torch.Tensor]]:
    encoder.dropout_seeds = None if seed is None else DropoutSeeds(torch.tensor(seed))
    z = encoder(None, window)
    weights = torch.linspace(-1.0, 1.0, z.shape[-1])
    grads = torch.autograd.grad((z * weights).sum() + z.square().sum(), list(encoder.parameters()))
    return z, list(grads)


@pytest.mark.parametrize("positional", ["learned", "sinusoidal"])
@pytest.mark.parametrize(
    ("token", "hidden", "heads"),
    [("learned", 16, 1), ("learned", 8, 2), ("none", 16, 1), ("none", 16, 2)],
)
@pytest.mark.parametrize("dropout", [0.0, 0.3])
@pytest.mark.parametrize("batch", [1, 70, 130])
def test_the_kernel_computes_what_the_torch_ops_compute(
    positional: str, token: str, hidden: int, heads: int, dropout: float, batch: int
) -> None:
    torch.manual_seed(batch)
    fused, python = _pair(
        positional=positional,
        token_embedding=token,
        hidden_size=hidden,
        num_heads=heads,
        dropout=dropout,
    )
    window = _windows(batch, torch.Generator().manual_seed(batch + 1))
    z_fused, g_fused = _loss_and_grads(fused, window, seed=11)
    z_python, g_python = _loss_and_grads(python, window, seed=11)
    torch.testing.assert_close(z_fused, z_python, atol=2e-6, rtol=1e-5)
    # Gradients sum hundreds of products in another order: rounding to the gradient's scale.
    for (name, _), a, b in zip(fused.named_parameters(), g_fused, g_python, strict=True):
        scale = float(b.abs().max())
        torch.testing.assert_close(a, b, atol=2e-6 * scale + 1e-6, rtol=1e-4, msg=name)


def test_the_seeds_decide_the_dropout_masks() -> None:
    """Guards the test above: its dropout really drops (another seed, another context), and
    without gradients (acting, targets) the kernel is deterministic and equal to eval mode."""
    torch.manual_seed(0)
    fused, _ = _pair(dropout=0.5)
    window = _windows(64, torch.Generator().manual_seed(3))
    first, _ = _loss_and_grads(fused, window, seed=1)
    again, _ = _loss_and_grads(fused, window, seed=1)
    other, _ = _loss_and_grads(fused, window, seed=2)
    assert torch.equal(first, again) and not torch.allclose(first, other)
    with torch.no_grad():
        acting = fused(None, window)
    assert torch.equal(acting, fused.eval()(None, window))
    assert not torch.allclose(acting, first)


def test_a_population_member_gets_its_single_runs_bits() -> None:
    """A population's loss (vmap over members, autograd outside it) computes every member in one
    kernel call; each member's context and gradients equal its own run's, bit for bit."""
    torch.manual_seed(0)
    members = [
        TransformerEncoder(D, 12, 16, history_length=HIST, dropout=0.1, kernel="fused")
        for _ in range(3)
    ]
    params, buffers = stack_module_state(members)
    leaves = {name: value.detach().requires_grad_() for name, value in params.items()}
    template = TransformerEncoder(D, 12, 16, history_length=HIST, dropout=0.1, kernel="fused")
    batch_members_exactly(template)
    gen = torch.Generator().manual_seed(5)
    windows = torch.stack([_windows(70, gen) for _ in members])
    bases = torch.tensor([7, 100, 7])

    def loss(p: dict, b: dict, window: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
        template.dropout_seeds = DropoutSeeds(base)
        return functional_call(template, (p, b), (None, window)).square().sum()

    losses = vmap(loss)(leaves, buffers, windows, bases)
    batched = torch.autograd.grad(losses.sum(), list(leaves.values()))
    for k, member in enumerate(members):
        member.dropout_seeds = DropoutSeeds(bases[k])
        alone = member(None, windows[k]).square().sum()
        grads = torch.autograd.grad(alone, list(member.parameters()))
        assert torch.equal(losses[k], alone)
        for name, g_batched, g_alone in zip(leaves, batched, grads, strict=True):
            assert torch.equal(g_batched[k], g_alone), name


def test_per_sample_gradients_take_the_torch_ops() -> None:
    """Under torch.func transforms other than a population's vmap (``vmap(grad(...))``: the
    gradient-conflict analysis) the encoder runs the torch ops, to rounding the same gradients."""
    torch.manual_seed(0)
    fused, python = _pair(dropout=0.0)
    window = _windows(6, torch.Generator().manual_seed(8))
    params = dict(fused.named_parameters())

    def loss(p: dict, one: torch.Tensor) -> torch.Tensor:
        return functional_call(fused, p, (None, one[None])).square().sum()

    per_sample = vmap(grad(loss), in_dims=(None, 0))(params, window)
    for i in range(window.shape[0]):
        z = python(None, window[i : i + 1])
        expected = torch.autograd.grad(z.square().sum(), list(python.parameters()))
        for (name, _), g in zip(python.named_parameters(), expected, strict=True):
            torch.testing.assert_close(per_sample[name][i], g, atol=1e-5, rtol=1e-4, msg=name)


@pytest.mark.parametrize("members", [1, 3])
def test_the_bits_do_not_depend_on_threads_or_the_window_layout(members: int) -> None:
    gen = torch.Generator().manual_seed(members)
    M, B, L, W = members, 200, HIST, 16
    stored = torch.randn(M, B, L + 1, D, generator=gen)  # a window and its successor
    stored[:, :50, :4] = 0.0
    window = stored[:, :, 1:]  # strided, as a replay batch's next windows
    operands = [
        torch.randn(M, W, D, generator=gen) * 0.3,
        torch.randn(M, W, generator=gen) * 0.1,
        torch.randn(M, L, W, generator=gen),
        torch.randn(M, 3 * W, W, generator=gen) * 0.3,
        torch.randn(M, 3 * W, generator=gen) * 0.1,
        torch.randint(0, 2**62, (M, 2), generator=gen),
    ]
    grad_token, grad_mixed = torch.randn(2, M, B, W, generator=gen)
    kernel = fused_gru._kernel()
    previous = torch.get_num_threads()
    results = []
    try:
        for threads, x in ((1, window), (2, window), (1, window.contiguous())):
            torch.set_num_threads(threads)
            out = kernel.newest_attention_forward(x, *operands, 0.2, 4.0, 2)
            grads = kernel.newest_attention_backward(
                grad_token, grad_mixed, x, *operands, 0.2, 4.0, 2
            )
            results.append([*out, *grads])
    finally:
        torch.set_num_threads(previous)
    for one, other in zip(results[0], results[1], strict=True):
        assert torch.equal(one, other)
    for one, other in zip(results[0], results[2], strict=True):
        assert torch.equal(one, other)


def test_nan_in_a_window_reaches_its_context_only() -> None:
    torch.manual_seed(0)
    fused, _ = _pair(dropout=0.0)
    window = _windows(8, torch.Generator().manual_seed(9))
    window[3, -2, 0] = float("nan")
    z = fused(None, window)
    assert bool(torch.isnan(z[3]).all())
    assert bool(torch.isfinite(z[torch.arange(8) != 3]).all())


def test_tx_kernel_choice_and_fallback(monkeypatch: pytest.MonkeyPatch) -> None:
    assert TransformerEncoder(D, kernel="python").kernel_used == "python"
    # More layers than one: the torch ops (the kernel is the front of the one layer).
    assert TransformerEncoder(D, num_layers=2, kernel="fused").kernel_used == "python"
    with pytest.raises(ValueError, match=r"model\.tx_kernel"):
        TransformerEncoder(D, kernel="cuda")
    monkeypatch.setattr(fused_gru, "_build", lambda: "CalledProcessError: no compiler (test)")
    with pytest.warns(RuntimeWarning, match=r"model\.tx_kernel auto.*no compiler"):
        assert TransformerEncoder(D, kernel="auto").kernel_used == "python"
    with pytest.raises(RuntimeError, match=r"model\.tx_kernel: fused"):
        TransformerEncoder(D, kernel="fused")
