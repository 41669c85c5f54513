"""The GRU encoder (written-out recurrence and fused kernel) against ``nn.GRU``."""

from __future__ import annotations

import pytest
import torch
from torch.func import functional_call, grad, vmap

from tacrl.models import fused_gru
from tacrl.models.encoders import GRUEncoder


def _population_gradients(
    members: list[GRUEncoder], windows: torch.Tensor
) -> dict[str, torch.Tensor]:
    """Each member's gradients of the squared context on its windows, as a population computes
    them: ``vmap(grad(...))`` over the members' stacked parameters."""
    stacked = {
        name: torch.stack([dict(m.named_parameters())[name] for m in members])
        for name, _ in members[0].named_parameters()
    }

    def loss(params: dict[str, torch.Tensor], window: torch.Tensor) -> torch.Tensor:
        return functional_call(members[0], params, (None, window)).square().sum()

    return vmap(grad(loss))(stacked, windows)


def _random_layer(
    g: torch.Generator, members: int, batch: int, steps: int, inputs: int, units: int = 30
) -> tuple[torch.Tensor, ...]:
    """Windows ``[M, B, T, D]`` and a GRU layer's weights and biases ``[M, ...]``, drawn from
    ``g`` in that order, for the kernel's own entry points."""
    x = torch.randn(members, batch, steps, inputs, generator=g)
    w_ih = torch.randn(members, 3 * units, inputs, generator=g) * 0.3
    w_hh = torch.randn(members, 3 * units, units, generator=g) * 0.3
    b_ih, b_hh = (torch.randn(members, 3 * units, generator=g) * 0.1 for _ in range(2))
    return x, w_ih, w_hh, b_ih, b_hh


@pytest.mark.parametrize("layers", [1, 2])
def test_gru_encoder_matches_nn_gru_outputs_and_gradients(layers: int) -> None:
    torch.manual_seed(0)
    encoder = GRUEncoder(tuple_dim=7, context_size=12, num_layers=layers, kernel="python")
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


@pytest.mark.parametrize("kernel", ["python", "fused"])
def test_gru_encoder_under_vmap_gives_each_members_numbers(kernel: str) -> None:
    """What a population computes for member k equals what member k computes alone (the fused
    kernel runs all members with M = K weight sets, each alone with M = 1)."""
    torch.manual_seed(0)
    members = [GRUEncoder(7, 12, kernel=kernel) for _ in range(3)]
    windows = torch.randn(3, 16, 5, 7)
    batched = _population_gradients(members, windows)
    for k, member in enumerate(members):
        alone = torch.autograd.grad(
            member(None, windows[k]).square().sum(), list(member.parameters())
        )
        for (name, _), g in zip(member.named_parameters(), alone, strict=True):
            assert torch.equal(batched[name][k], g), name


# --- the fused kernel (tacrl.models.fused_gru) ------------------------------------------------


def test_the_fused_kernel_builds_here() -> None:
    """CI machines have a C++ compiler: the default ``auto`` must take the kernel there."""
    ok, why = fused_gru.available()
    assert ok, why
    assert GRUEncoder(7, 12).kernel_used == "fused"


@pytest.mark.parametrize("batch", [128, 1024])
def test_fused_kernel_leaves_the_thread_count_as_it_found_it(batch: int) -> None:
    """A small layer runs the kernel's matmuls on one thread (a larger one on all): either way
    the process's thread count is back after the forward and the backward pass, and the
    numbers are nn.GRU's."""
    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        torch.manual_seed(2)
        encoder = GRUEncoder(tuple_dim=5, context_size=30, kernel="fused")
        window = torch.randn(batch, 8, 5)
        ours = encoder(None, window)
        assert torch.get_num_threads() == 2
        grads = torch.autograd.grad(ours.sum(), list(encoder.parameters()))
        assert torch.get_num_threads() == 2
        reference = encoder.gru(window)[1][-1]
        torch.testing.assert_close(ours, reference, rtol=1e-5, atol=1e-5)
        ref_grads = torch.autograd.grad(reference.sum(), list(encoder.parameters()))
        for mine, theirs in zip(grads, ref_grads, strict=True):
            torch.testing.assert_close(mine, theirs, rtol=1e-4, atol=1e-4)
    finally:
        torch.set_num_threads(previous)


@pytest.mark.skipif(not fused_gru._openmp_flags(), reason="the kernel is built without OpenMP here")
def test_fused_kernel_runs_on_the_threads_torch_has() -> None:
    """The kernel's parallel_for is compiled into it (OpenMP): built without OpenMP it would
    run every member and column chunk on one thread, whatever torch's thread count."""
    previous = torch.get_num_threads()
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            assert fused_gru._kernel().parallel_threads(8) == threads
    finally:
        torch.set_num_threads(previous)


@pytest.mark.parametrize("members", [1, 3])
@pytest.mark.parametrize("batch", [64, 129, 200, 256])
def test_fused_kernel_gives_the_same_bits_on_one_thread_and_on_two(
    members: int, batch: int
) -> None:
    """With fewer members than threads the kernel splits each member's windows into column
    chunks on separate threads; a window's arithmetic must not depend on the chunk that holds
    it. At these sizes the kernel's ATen matmuls run on one thread either way, so every output
    and gradient, of the windows too, must be the same bits."""
    g = torch.Generator().manual_seed(batch + members)
    H, T = 30, 8
    x, w_ih, w_hh, b_ih, b_hh = _random_layer(g, members, batch, T, 5, H)
    grad_states = torch.randn(members, H, T, batch, generator=g)
    grad_last = torch.randn(members, batch, H, generator=g)
    kernel = fused_gru._kernel()
    previous = torch.get_num_threads()
    results = []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            states, saved, last = kernel.forward(x, w_ih, w_hh, b_ih, b_hh, True, True)
            grads = kernel.backward(grad_states, grad_last, w_ih, w_hh, states, saved, x, True)
            results.append([states, saved, last, *grads])
    finally:
        torch.set_num_threads(previous)
    for one, two in zip(*results, strict=True):
        assert torch.equal(one, two)


@pytest.mark.parametrize("layers", [1, 2])
def test_fused_kernel_matches_nn_gru_outputs_and_gradients(layers: int) -> None:
    torch.manual_seed(1)
    encoder = GRUEncoder(tuple_dim=7, context_size=12, num_layers=layers, kernel="fused")
    window = torch.randn(16, 5, 7) * 2.0  # pre-activations well into the saturated range
    window[:4, :2] = 0.0
    weights = torch.randn(16, 12)
    params = list(encoder.parameters())
    ours = encoder(None, window)
    reference = encoder.gru(window)[1][-1]
    torch.testing.assert_close(ours, reference, rtol=1e-5, atol=1e-5)
    ours_grads = torch.autograd.grad((ours * weights).sum(), params)
    ref_grads = torch.autograd.grad((reference * weights).sum(), params)
    for mine, theirs in zip(ours_grads, ref_grads, strict=True):
        torch.testing.assert_close(mine, theirs, rtol=1e-5, atol=1e-5)


def test_fused_kernel_gradient_of_the_input_and_of_every_state() -> None:
    """``keep_sequence`` (lower layers of a stack) and the window's own gradient."""
    torch.manual_seed(2)
    gru = torch.nn.GRU(5, 9, batch_first=True)
    params = [gru.weight_ih_l0, gru.weight_hh_l0, gru.bias_ih_l0, gru.bias_hh_l0]
    x = torch.randn(6, 4, 5, requires_grad=True)
    ours = fused_gru.gru_layer(x, *params, keep_sequence=True)
    reference = gru(x)[0]
    torch.testing.assert_close(ours, reference, rtol=1e-5, atol=1e-5)
    weights = torch.randn_like(reference)
    mine = torch.autograd.grad((ours * weights).sum(), [x, *params])
    theirs = torch.autograd.grad((reference * weights).sum(), [x, *params])
    for a, b in zip(mine, theirs, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_fused_kernel_acting_path_equals_the_training_path() -> None:
    """Without autograd the kernel is called directly; the numbers are the same."""
    torch.manual_seed(3)
    encoder = GRUEncoder(7, 12, kernel="fused")
    window = torch.randn(1, 8, 7)
    with torch.no_grad():
        acting = encoder(None, window)
    assert torch.equal(acting, encoder(None, window).detach())


@pytest.mark.parametrize("batch", [1, 129, 1028])
def test_fused_kernel_passes_without_gradients_and_strided_windows_give_the_same_bits(
    batch: int,
) -> None:
    """The kernel reads the windows with any strides (forward and backward), and a pass for no
    backward keeps nothing but the last state: both must give exactly the training pass's
    numbers (the batch of a Meta-World update, 1028, splits into column chunks and 17 backward
    units, the last one of 4 windows)."""
    g = torch.Generator().manual_seed(batch)
    H = 30
    x, w_ih, w_hh, b_ih, b_hh = _random_layer(g, 1, batch, 6, 11, H)
    kernel = fused_gru._kernel()
    states, saved, last = kernel.forward(x, w_ih, w_hh, b_ih, b_hh, True, True)
    grad_last = torch.randn(1, batch, H, generator=g)
    grads = kernel.backward(None, grad_last, w_ih, w_hh, states, saved, x, True)
    time_major = x.transpose(1, 2).contiguous().transpose(1, 2)  # [M, B, T, D], strided
    strided = kernel.forward(time_major, w_ih, w_hh, b_ih, b_hh, True, True)
    for ours, theirs in zip(strided, (states, saved, last), strict=True):
        assert torch.equal(ours, theirs)
    strided_grads = kernel.backward(None, grad_last, w_ih, w_hh, states, saved, time_major, True)
    for ours, theirs in zip(strided_grads, grads, strict=True):
        assert torch.equal(ours, theirs)
    no_grad_states, no_saved, no_grad_last = kernel.forward(x, w_ih, w_hh, b_ih, b_hh, False, True)
    assert torch.equal(no_grad_states, states) and torch.equal(no_grad_last, last)
    assert no_saved.numel() == 0
    states_left_out, _, only_last = kernel.forward(x, w_ih, w_hh, b_ih, b_hh, False, False)
    assert states_left_out.numel() == 0 and torch.equal(only_last, last)


@pytest.mark.parametrize("batch", [16, 32, 48, 80, 112, 21, 45])
def test_fused_kernel_gives_each_sum_the_same_bits_whatever_register_block_holds_it(
    batch: int,
) -> None:
    """The kernel's matmul covers a row's entries in blocks of 4, 3, 2 and 1 vector registers
    and a tail of fewer entries than a register (a masked register with AVX and AVX-512, else
    scalars); an entry's sum is the same whichever block holds it. A window's states and input
    gradient are those it gets among 16 windows (one register's block, or the tail of a batch
    of 21 or 45) and, with masked registers, alone (as when acting); zero features added to the
    windows (the weight gradients' products 32 columns wide, then 48 and 64) leave the other
    weights' gradients exactly as they were. (A scalar tail may contract its multiply-adds
    otherwise.)"""
    g = torch.Generator().manual_seed(batch)
    H, T, D = 30, 5, 11
    x, w_ih, w_hh, b_ih, b_hh = _random_layer(g, 1, batch, T, D, H)
    grad_last = torch.randn(1, batch, H, generator=g)
    kernel = fused_gru._kernel()

    def run(x: torch.Tensor, w_ih: torch.Tensor, grad_last: torch.Tensor) -> tuple:
        states, saved, last = kernel.forward(x, w_ih, w_hh, b_ih, b_hh, True, True)
        return last, kernel.backward(None, grad_last, w_ih, w_hh, states, saved, x, True)

    last, (dx, dw_ih, *rest) = run(x, w_ih, grad_last)
    for b in (0, batch // 2, batch - 1):
        s = min(b, batch - 16)  # the 16 windows from s hold window b
        few_last, (few_dx, *_) = run(x[:, s : s + 16], w_ih, grad_last[:, s : s + 16])
        assert torch.equal(few_last[:, b - s], last[:, b])
        assert torch.equal(few_dx[:, b - s], dx[:, b])
        if torch.backends.cpu.get_cpu_capability() in ("AVX2", "AVX512"):
            alone_last, (alone_dx, *_) = run(x[:, b : b + 1], w_ih, grad_last[:, b : b + 1])
            assert torch.equal(alone_last[:, 0], last[:, b])
            assert torch.equal(alone_dx[:, 0], dx[:, b])
    for extra in (22, 38):  # D + 1 padded to 48, then to 64 columns (32 before)
        wide_x = torch.cat([x, torch.zeros(1, batch, T, extra)], dim=-1)
        wide_w = torch.cat([w_ih, torch.randn(1, 3 * H, extra, generator=g)], dim=-1)
        wide_last, (_, wide_dw_ih, *wide_rest) = run(wide_x, wide_w, grad_last)
        assert torch.equal(wide_last, last)
        assert torch.equal(wide_dw_ih[..., :D], dw_ih)
        for ours, theirs in zip(wide_rest, rest, strict=True):
            assert torch.equal(ours, theirs)


def test_fused_kernel_per_sample_gradients_inside_a_population() -> None:
    """vmap over samples inside vmap over members (the gradient-conflict analysis of a
    population): each sample's gradient equals its gradient computed alone."""
    torch.manual_seed(5)
    encoder = GRUEncoder(4, 6, kernel="fused")
    params = {n: torch.stack([p, p * 0.5]) for n, p in encoder.named_parameters()}
    windows = torch.randn(2, 3, 5, 4)

    def sample_loss(p: dict[str, torch.Tensor], w: torch.Tensor) -> torch.Tensor:
        return functional_call(encoder, p, (None, w[None])).sum()

    per_sample = vmap(lambda p, w: vmap(grad(sample_loss), in_dims=(None, 0))(p, w))(
        params, windows
    )
    for k in range(2):
        member = {n: v[k] for n, v in params.items()}
        for i in range(3):
            alone = grad(sample_loss)(member, windows[k, i])
            for name, g in alone.items():
                torch.testing.assert_close(per_sample[name][k, i], g, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("threads", [1, 2])
def test_fused_kernel_population_backward_matches_nn_gru(threads: int) -> None:
    """A population's backward pass runs member by member, each member's weight gradients
    straight from its recurrence (one thread), or its recurrences split over threads and the
    weight gradients as batched matmuls (two threads, enough members): either way each
    member's gradients are nn.GRU's, with the last state's and every state's gradient."""
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        torch.manual_seed(6)
        members = [GRUEncoder(5, 30, num_layers=2, kernel="fused") for _ in range(8)]
        windows = torch.randn(8, 128, 8, 5)
        batched = _population_gradients(members, windows)
        assert torch.get_num_threads() == threads
        for k, member in enumerate(members):
            reference = member.gru(windows[k])[1][-1].square().sum()
            names = [name for name, _ in member.named_parameters()]
            ref_grads = torch.autograd.grad(reference, list(member.parameters()))
            for name, g in zip(names, ref_grads, strict=True):
                torch.testing.assert_close(batched[name][k], g, rtol=1e-4, atol=1e-5)
    finally:
        torch.set_num_threads(previous)


def test_compiled_two_layer_encoder_matches_eager_and_nn_gru() -> None:
    """Under torch.compile the kernel is a custom op (``sac.compile``): with two layers the
    second layer's input is the first one's states, already in the kernel's layout, which the
    op must not hand back as its own output (custom ops may not alias their inputs)."""
    torch.manual_seed(3)
    encoder = GRUEncoder(tuple_dim=5, context_size=12, num_layers=2, kernel="fused")
    window = torch.randn(16, 6, 5)
    params = list(encoder.parameters())
    eager = torch.autograd.grad(encoder(None, window).square().sum(), params)
    compiled = torch.compile(lambda: encoder(None, window).square().sum())
    with torch._dynamo.config.patch(allow_rnn=True):
        ours = torch.autograd.grad(compiled(), params)
    reference = torch.autograd.grad(encoder.gru(window)[1][-1].square().sum(), params)
    for e, c, r in zip(eager, ours, reference, strict=True):
        torch.testing.assert_close(c, e, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(c, r, rtol=1e-4, atol=1e-5)


def test_fused_kernel_propagates_nan() -> None:
    """The divergence guard relies on NaN reaching the loss: the kernel's vectorised exp and
    its clamps must pass it through."""
    encoder = GRUEncoder(3, 4, kernel="fused")
    window = torch.randn(2, 4, 3)
    window[0, 1, 0] = float("nan")
    out = encoder(None, window)
    assert torch.isnan(out[0]).all() and torch.isfinite(out[1]).all()


@pytest.mark.parametrize("scale", [50.0, 100.0, 1e5, 1e30])
def test_fused_kernel_saturates_like_nn_gru_on_huge_inputs(scale: float) -> None:
    """Pre-activations far beyond exp's range (a diverging run's observations and rewards):
    saturated gates, finite outputs and gradients, as nn.GRU (an overflowing exp gave NaN)."""
    torch.manual_seed(6)
    encoder = GRUEncoder(6, 30, kernel="fused")
    window = (torch.randn(64, 8, 6) * scale).requires_grad_()
    ours = encoder(None, window)
    torch.testing.assert_close(ours, encoder.gru(window)[1][-1], rtol=1e-5, atol=1e-5)
    grads = torch.autograd.grad(ours.sum(), [window, *encoder.parameters()])
    assert all(torch.isfinite(g).all() for g in grads)


def test_gru_kernel_choice_and_fallback(monkeypatch: pytest.MonkeyPatch) -> None:
    assert GRUEncoder(3, 4, kernel="python").kernel_used == "python"
    with pytest.raises(ValueError, match=r"model\.gru_kernel"):
        fused_gru.resolve("cuda")
    monkeypatch.setattr(fused_gru, "_build", lambda: "CalledProcessError: no compiler (test)")
    with pytest.warns(RuntimeWarning, match="no compiler"):
        assert GRUEncoder(3, 4, kernel="auto").kernel_used == "python"
    with pytest.raises(RuntimeError, match=r"model\.gru_kernel: fused"):
        GRUEncoder(3, 4, kernel="fused")
