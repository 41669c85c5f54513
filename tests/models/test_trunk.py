"""The fused trunk kernel (``layers.fused_trunk``, ``kernels/trunk.cpp``): the torch trunks'
numbers to rounding, each member's and sample's bits whatever else runs beside them, and the
torch ops wherever the kernel does not apply."""

from __future__ import annotations

import itertools

import pytest
import torch
from torch import Tensor, nn
from torch.func import functional_call, grad, vmap

from tacrl.models import fused_gru
from tacrl.models.layers import MLP, EnsembleMLP, EnsembleScalarLinear, fused_trunk

pytestmark = pytest.mark.skipif(not fused_gru.available()[0], reason="the kernels do not build")

# (batch, inputs, hidden sizes): an action, a critic's odd first layer, the defaults, three
# layers of widths that are not a multiple of a vector register.
SHAPES = [(1, 3, [8]), (5, 9, [8, 32]), (128, 17, [64, 64]), (37, 5, [24, 48, 16])]


def _pair(kind: str, inputs: int, hidden: list[int], seed: int) -> tuple[nn.Module, nn.Module]:
    """A fused trunk and a torch one with the same parameters."""
    torch.manual_seed(seed)
    if kind == "actor":
        fused: nn.Module = MLP(inputs, hidden, kernel="fused")
        plain: nn.Module = MLP(inputs, hidden, kernel="python")
    else:
        fused, plain = (EnsembleMLP(2, inputs, hidden, kernel=k) for k in ("fused", "python"))
    plain.load_state_dict(fused.state_dict())
    return fused, plain


def _gradients(trunk: nn.Module, x: Tensor, upstream: Tensor) -> tuple[Tensor, ...]:
    x = x.detach().requires_grad_()
    out = trunk(x)
    return (out, *torch.autograd.grad(out, [x, *trunk.parameters()], upstream))


@pytest.mark.parametrize("kind", ["actor", "critic"])
@pytest.mark.parametrize(("batch", "inputs", "hidden"), SHAPES)
def test_fused_trunks_compute_the_torch_trunks(
    kind: str, batch: int, inputs: int, hidden: list[int]
) -> None:
    """Outputs and the gradients of the input and of every weight and bias, to rounding (the
    kernel's sums run in their own order); the critic's input is one for both members."""
    fused, plain = _pair(kind, inputs, hidden, seed=batch)
    generator = torch.Generator().manual_seed(1)
    x = torch.randn(batch, inputs, generator=generator)
    out_shape = (batch, hidden[-1]) if kind == "actor" else (2, batch, hidden[-1])
    upstream = torch.randn(out_shape, generator=generator)
    ours, want = _gradients(fused, x, upstream), _gradients(plain, x, upstream)
    assert ours[0].shape == out_shape
    for a, b in zip(ours, want, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    with torch.no_grad():  # acting and targets: the kernel without an autograd node
        assert torch.equal(fused(x), ours[0])


@pytest.mark.parametrize("kind", ["actor", "critic"])
@pytest.mark.parametrize(("batch", "inputs", "hidden"), SHAPES)
def test_fused_output_layers_compute_the_torch_layers(
    kind: str, batch: int, inputs: int, hidden: list[int]
) -> None:
    """A trunk with its head's layer as the node's last one, without a ReLU
    (``forward_with_output``: an actor's mean and log-std, a twin critic's Q-values): outputs
    (negative ones too) and every gradient, to rounding, against the torch trunk and layer."""
    fused, plain = _pair(kind, inputs, hidden, seed=batch + 1)
    torch.manual_seed(batch)
    output = nn.Linear(hidden[-1], 6) if kind == "actor" else EnsembleScalarLinear(2, hidden[-1])
    generator = torch.Generator().manual_seed(7)
    x = torch.randn(batch, inputs, generator=generator)

    def run(trunk: nn.Module) -> tuple[Tensor, ...]:
        leaf = x.clone().requires_grad_()
        args = (False,) if kind == "actor" else ()
        out = trunk.forward_with_output(leaf, None, output, *args)
        leaves = [leaf, *trunk.parameters(), *output.parameters()]
        upstream = torch.randn(out.shape, generator=torch.Generator().manual_seed(8))
        return (out, *torch.autograd.grad(out, leaves, upstream))

    ours, want = run(fused), run(plain)
    assert ours[0].shape == ((batch, 6) if kind == "actor" else (2, batch))
    assert want[0].numel() < 12 or (want[0] < 0).any()  # no ReLU on the output
    for a, b in zip(ours, want, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    with torch.no_grad():
        args = (False,) if kind == "actor" else ()
        assert torch.equal(fused.forward_with_output(x, None, output, *args), ours[0])


def test_a_frozen_critic_passes_the_gradient_of_its_input_alone() -> None:
    """The actor loss's critic (detached parameters): only the action's gradient, the same
    bits as with the parameters trained."""
    fused, _ = _pair("critic", 17, [64, 64], seed=0)
    generator = torch.Generator().manual_seed(2)
    x, upstream = torch.randn(128, 17, generator=generator), torch.randn(2, 128, 64)
    frozen = {name: p.detach() for name, p in fused.named_parameters()}
    leaf = x.clone().requires_grad_()
    (dx,) = torch.autograd.grad(functional_call(fused, frozen, (leaf,)), [leaf], upstream)
    assert torch.equal(dx, _gradients(fused, x, upstream)[1])


def _members(count: int, batch: int, sizes: list[int], seed: int) -> list[Tensor]:
    generator = torch.Generator().manual_seed(seed)
    x = torch.randn(count, 1, batch, sizes[0], generator=generator)
    weights = [
        torch.randn(count, 2, i, o, generator=generator) / i**0.5
        for i, o in itertools.pairwise(sizes)
    ]
    biases = [torch.randn(count, 2, o, generator=generator) for o in sizes[1:]]
    return [t.requires_grad_() for t in (x, *weights, *biases)]


def _kernel_pass(
    leaves: list[Tensor], upstream: Tensor, relu_last: bool = True
) -> tuple[Tensor, ...]:
    layers = (len(leaves) - 1) // 2
    out = fused_trunk(leaves[0], leaves[1 : 1 + layers], leaves[1 + layers :], relu_last)
    return (out, *torch.autograd.grad(out, leaves, upstream))


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize(
    ("sizes", "relu_last"), [([17, 64, 64], True), ([17, 64, 64, 1], False), ([17, 64, 12], False)]
)
def test_a_member_computes_the_same_bits_alone_among_members_and_on_any_thread_count(
    threads: int, sizes: list[int], relu_last: bool
) -> None:
    """Member 1 of three, and member 1 alone, forward and backward: bit for bit, on one
    thread or two (a population's members against their single runs); a trunk, and one
    whose last layer is a linear output (a Q-value, an actor's head)."""
    leaves = _members(3, 128, sizes, seed=3)
    upstream = torch.randn(3, 2, 128, sizes[-1], generator=torch.Generator().manual_seed(4))
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        together = _kernel_pass(leaves, upstream, relu_last)
        alone = _kernel_pass(
            [t[1:2].detach().requires_grad_() for t in leaves], upstream[1:2], relu_last
        )
    finally:
        torch.set_num_threads(before)
    for a, b in zip(together, alone, strict=True):
        assert torch.equal(a[1:2], b)


def _padded(leaves: list[Tensor], sizes: list[int], wide: list[int]) -> list[Tensor]:
    """A trunk's operands embedded in the leading units and inputs of wider layers, zeros
    elsewhere (a narrower member inside a population's padded layers)."""
    layers = len(sizes) - 1
    x = torch.zeros(*leaves[0].shape[:3], wide[0])
    x[..., : sizes[0]] = leaves[0].detach()
    weights, biases = [], []
    for w, i, o, wi, wo in zip(
        leaves[1 : 1 + layers], sizes[:-1], sizes[1:], wide[:-1], wide[1:], strict=True
    ):
        padded = torch.zeros(*w.shape[:2], wi, wo)
        padded[..., :i, :o] = w.detach()
        weights.append(padded)
    for b, o, wo in zip(leaves[1 + layers :], sizes[1:], wide[1:], strict=True):
        padded = torch.zeros(*b.shape[:2], wo)
        padded[..., :o] = b.detach()
        biases.append(padded)
    return [t.requires_grad_() for t in (x, *weights, *biases)]


@pytest.mark.skipif(
    torch.backends.cpu.get_cpu_capability() not in ("AVX2", "AVX512"),
    reason="a row's last entries take masked vector registers with AVX and AVX-512 only",
)
@pytest.mark.parametrize(
    ("sizes", "wide", "relu_last"),
    [
        ([5, 24, 24, 1], [16, 64, 64, 1], False),  # a Q-value of a 24-wide layer (rows_dot)
        ([46, 40, 12], [64, 64, 16], False),  # an actor head, a 3RL critic's 46 inputs
        ([3, 8, 8], [9, 48, 32], True),
    ],
)
def test_a_narrower_trunk_computes_its_bits_inside_zero_padded_layers(
    sizes: list[int], wide: list[int], relu_last: bool
) -> None:
    """A trunk, forward and backward, gives the same bits embedded in wider layers (its units
    and inputs first, zeros after): a population pads a narrower member so. Every sum adds
    the padding's zeros at its end, and an entry in a row's last, partial register is computed
    as in a full one."""
    leaves = _members(2, 37, sizes, seed=5)
    upstream = torch.randn(2, 2, 37, sizes[-1], generator=torch.Generator().manual_seed(6))
    wide_upstream = torch.zeros(2, 2, 37, wide[-1])
    wide_upstream[..., : sizes[-1]] = upstream
    own = _kernel_pass(leaves, upstream, relu_last)
    padded = _kernel_pass(_padded(leaves, sizes, wide), wide_upstream, relu_last)
    layers = len(sizes) - 1
    assert torch.equal(padded[0][..., : sizes[-1]], own[0])
    assert torch.equal(padded[1][..., : sizes[0]], own[1])  # the input's gradient
    for layer in range(layers):
        i, o = sizes[layer], sizes[layer + 1]
        assert torch.equal(padded[2 + layer][..., :i, :o], own[2 + layer])
        assert torch.equal(padded[2 + layers + layer][..., :o], own[2 + layers + layer])


def test_a_nan_reaches_the_output() -> None:
    """The divergence guard reads non-finite outputs: the kernel's ReLU keeps a NaN, as
    ``torch.relu`` does."""
    fused, plain = _pair("actor", 4, [8, 8], seed=0)
    x = torch.ones(3, 4)
    x[1, 2] = float("nan")
    with torch.no_grad():
        assert torch.isnan(fused(x)[1]).all() and torch.isnan(plain(x)[1]).all()
        assert torch.equal(fused(x)[[0, 2]], fused(x[[0, 2]]))


def test_other_transforms_take_the_torch_ops() -> None:
    """Per-sample gradients (``vmap(grad(...))``, the gradient-conflict analysis) run the
    torch ops of a fused trunk: its numbers are the torch trunk's, bit for bit."""
    fused, plain = _pair("actor", 6, [16, 16], seed=5)
    x = torch.randn(4, 6, generator=torch.Generator().manual_seed(6))

    def per_sample(trunk: nn.Module) -> dict[str, Tensor]:
        params = dict(trunk.named_parameters())

        def loss(p: dict[str, Tensor], sample: Tensor) -> Tensor:
            return functional_call(trunk, p, (sample[None],)).square().sum()

        return vmap(grad(loss), in_dims=(None, 0))(params, x)

    ours, want = per_sample(fused), per_sample(plain)
    assert all(torch.equal(ours[name], want[name]) for name in want)


def test_trunk_kernel_choice_and_fallback(monkeypatch: pytest.MonkeyPatch) -> None:
    assert MLP(3, [4], kernel="python").fused is False
    assert EnsembleMLP(2, 3, [4], kernel="fused").fused is True
    with pytest.raises(ValueError, match=r"model\.trunk_kernel"):
        MLP(3, [4], kernel="cuda")
    monkeypatch.setattr(fused_gru, "_build", lambda: "CalledProcessError: no compiler (test)")
    with pytest.warns(RuntimeWarning, match="no compiler"):
        assert MLP(3, [4], kernel="auto").fused is False
    with pytest.raises(RuntimeError, match=r"model\.trunk_kernel: fused"):
        EnsembleMLP(2, 3, [4], kernel="fused")
