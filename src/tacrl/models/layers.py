"""Small building blocks: MLPs, and ensembles of MLPs evaluated in one batched matmul."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from functools import partial
from typing import Any

import torch
from torch import Tensor, nn
from torch._C._functorch import (
    TransformType,
    _add_batch_dim,
    _unwrap_batched,
    get_interpreter_stack,
)
from torch._functorch.pyfunctorch import coerce_cinterpreter
from torch.func import vmap
from torch.nn import functional as F


class MLP(nn.Module):
    """``in_dim -> hidden_sizes[0] -> ... -> hidden_sizes[-1]``, ReLU after every layer.

    One module whose ``forward`` loops over its own ``nn.Linear`` layers, rather than an
    ``nn.Sequential`` of ``Linear`` and ``ReLU`` modules: on a CPU a small network is
    dispatch-bound, and every module call costs a few microseconds of Python. The layers keep
    ``nn.Sequential``'s names (``0``, ``2``, ...: the ReLUs were ``1``, ``3``, ...) and its
    initialisation order, so parameters, layouts and checkpoints are unchanged.
    """

    def __init__(
        self,
        in_dim: int,
        hidden_sizes: Sequence[int],
        task_inputs: int = 0,
        kernel: str = "python",
    ) -> None:
        super().__init__()
        for i, size in enumerate(hidden_sizes):
            self.add_module(str(2 * i), nn.Linear(in_dim, size))
            in_dim = size
        self.layers = tuple(self._modules.values())
        self.task_inputs = task_inputs  # see forward
        self.member_batched = False  # see batch_members_exactly
        self.fused = resolve_trunk_kernel(kernel)  # see fused_trunk

    def forward(self, x: Tensor, task: Tensor | None = None) -> Tensor:
        """``x: [B, in_dim]``; with ``task_inputs`` (``T``), the last ``T`` inputs are a
        one-hot task ID: ``x`` then holds the other ``in_dim - T`` columns, ``task: [B]``
        (long) the task, and the first layer adds the task's weight column (:func:`task_rows`)
        instead of multiplying the one-hot.

        With the fused kernel (``model.trunk_kernel``), one node of :func:`fused_trunk`."""
        if self._fuses(x):
            return self._fused(x, self.layers, relu_last=True)
        first, *rest = self.layers
        if self.task_inputs:
            weight = first.weight
            dense, columns = weight[:, : -self.task_inputs], weight[:, -self.task_inputs :]
            x = linear(x, dense, first.bias, self.member_batched) + task_rows(columns.t(), task)
        else:
            x = linear(x, first.weight, first.bias, self.member_batched)
        x = torch.relu(x)
        for layer in rest:
            x = torch.relu(linear(x, layer.weight, layer.bias, self.member_batched))
        return x

    def forward_with_output(
        self, x: Tensor, task: Tensor | None, output: nn.Linear, output_batched: bool
    ) -> Tensor:
        """``output(forward(x, task))``: the trunk and a linear output layer (an actor's
        head; ``output_batched``: the head's ``member_batched``). With the fused kernel, the
        output layer is the node's last layer, without a ReLU: its products run on the trunk's
        features while they are in cache, and its backward pass is part of the node's."""
        if self._fuses(x):
            return self._fused(x, (*self.layers, output), relu_last=False)
        return linear(self(x, task), output.weight, output.bias, output_batched)

    def _fuses(self, x: Tensor) -> bool:
        """Whether :func:`fused_trunk` computes this trunk on ``x``."""
        return self.fused and not self.task_inputs and x.dim() == 2 and kernel_applies(x)

    @staticmethod
    def _fused(x: Tensor, layers: Sequence[nn.Linear], relu_last: bool) -> Tensor:
        """``layers`` on ``x`` as one node of :func:`fused_trunk`, every member at once."""
        weights, biases = (la.weight for la in layers), (la.bias for la in layers)
        return over_members(partial(_actor_trunk, relu_last), x, *weights, *biases)

    def __getitem__(self, index: int) -> nn.Module:
        """Layer by its ``nn.Sequential`` index (``trunk[0]``, ``trunk[2]``, ...)."""
        return self.get_submodule(str(index))


def resolve_trunk_kernel(kernel: str) -> bool:
    """Whether ``model.trunk_kernel = kernel`` runs the trunks through :func:`fused_trunk`
    (``auto``: where the kernels build; see :func:`tacrl.models.fused_gru.resolve`)."""
    from tacrl.models import fused_gru  # imports this module

    return fused_gru.resolve(kernel, "model.trunk_kernel")


def fused_trunk(
    x: Tensor, weights: Sequence[Tensor], biases: Sequence[Tensor], relu_last: bool = True
) -> Tensor:
    """``relu(... relu(x @ weights[0] + biases[0]) ...)`` for ``M`` weight sets of ``E``
    ensemble members (``relu_last=False``: no ReLU after the last layer, a linear output layer
    such as a head's), as one autograd node of the compiled kernel (``kernels/trunk.cpp``):
    ``x: [M, 1 or E, B, in]`` (1: one input for the whole ensemble, as a critic's), ``weights[l]:
    [M, E, in, out]`` (any strides: an actor's ``nn.Linear`` weights pass transposed),
    ``biases[l]: [M, E, out]``; returns ``[M, E, B, out]``.

    Why: a trunk's torch ops are, per layer, a matmul, a bias, a ReLU and their backward
    nodes, each a pass over activations that at a population's sizes exceed the cache; the
    kernel runs a unit's layers on activations that stay in it: 1.7-3.0x faster forward and
    forward with backward, one member or 128, on one thread or two
    (``benchmarks/trunk_kernel.py``; ``benchmarks/README.md``, twenty-third session). Each output
    is its own sum in a fixed order, whatever the other members or the threads run: a
    member computes the same bits alone and in a population. It rounds otherwise than torch's
    matmuls (about 1e-7 relative); ``model.trunk_kernel: python`` keeps the torch ops."""
    from tacrl.models import fused_gru  # imports this module

    return fused_gru._kernel().mlp_trunk(x, list(weights), list(biases), relu_last)


def fused_linear(x: Tensor, layer: nn.Linear) -> Tensor:
    """``layer`` on rows ``x: [B, in]`` as the trunk kernel's one linear layer (no ReLU), every
    member of a population at once (:func:`over_members`); for callers that checked
    :func:`kernel_applies`. Why: the transformer's small layers after its fused front (16 x 16
    at its defaults) cost more in torch's per-member matmuls than in the kernel, and the
    kernel computes a member's bits alone as among members (``benchmarks/README.md``,
    twenty-fifth session)."""
    return MLP._fused(x, (layer,), relu_last=False)


def _actor_trunk(relu_last: bool, x: Tensor, *params: Tensor) -> Tensor:
    """:class:`MLP`'s fused forward pass on operands with the members in front: ``x: [M, B,
    in]``, then its ``nn.Linear`` weights ``[M, out, in]`` and biases ``[M, out]``."""
    layers = len(params) // 2
    weights = [w.transpose(-1, -2).unsqueeze(1) for w in params[:layers]]
    biases = [b.unsqueeze(1) for b in params[layers:]]
    return fused_trunk(x.unsqueeze(1), weights, biases, relu_last).squeeze(1)


def _critic_trunk(relu_last: bool, x: Tensor, *params: Tensor) -> Tensor:
    """:class:`EnsembleMLP`'s fused forward pass on operands with the members in front: ``x:
    [M, B, in]`` (one input for the ensemble), then its weights ``[M, E, in, out]`` and biases
    ``[M, E, 1, out]``; ``relu_last=False``: the last layer is a one-unit output layer
    (:class:`EnsembleScalarLinear`), whose ``[M, E, B]`` outputs come back."""
    layers = len(params) // 2
    biases = [b.squeeze(-2) for b in params[layers:]]
    out = fused_trunk(x.unsqueeze(1), params[:layers], biases, relu_last)
    return out if relu_last else out.squeeze(-1)


def linear(x: Tensor, weight: Tensor, bias: Tensor | None, member_batched: bool) -> Tensor:
    """``F.linear(x, weight, bias)``; with ``member_batched``, every member's product at once
    through :class:`_BatchedLinear` (a population's loss, whose gradients autograd takes
    through its vmapped forward pass: the members' gradients are then a single run's)."""
    if member_batched:
        return over_members(_BatchedLinear.apply, x, weight, bias)
    return F.linear(x, weight, bias)


def task_rows(table: Tensor, task: Tensor | None) -> Tensor:
    """Row ``task[b]`` of ``table: [..., T, out]`` for each sample: ``[..., B, out]``, the
    product of a one-hot task ID ``[B, T]`` with the weights of its inputs, without the one-hot.

    Why: the TaskID model's trunks read the one-hot as the last ``T`` inputs of their first
    layer. Multiplied as inputs, they made that layer ``T`` columns wider, forward and in both
    products of its backward pass; at 256 tasks most of a population's gradient time (16
    members: 30 ms an update against 11 ms at 2 tasks, ``benchmarks/README.md``, twentieth
    session). A gather reads the ``B`` rows the samples pick, and its backward pass adds each
    sample's gradient into its task's row alone (``scatter_add``), in the samples' order: the
    rows of tasks no sample has get exact zeros, and a population's ``vmap`` of it computes
    each member's numbers exactly as alone (a gather along a dimension other than the first,
    in both). The sum differs from the one-hot product only in rounding (the task's weight
    is added after the other inputs' products, not inside them)."""
    if task is None:
        raise ValueError("a TaskID trunk needs the task ID")
    index = task.view(*(1,) * (table.dim() - 2), -1, 1)
    return table.gather(-2, index.expand(*table.shape[:-2], -1, table.shape[-1]))


def batch_members_exactly(module: nn.Module) -> int:
    """Make every linear layer of ``module`` (the template network a population's vmapped
    loss runs, its gradients taken by autograd through it) evaluate through
    :class:`_BatchedLinear`, and every :class:`MultiLinear`'s products without gradients
    through :func:`_members_matmul`; returns how many modules changed."""
    changed = 0
    for sub in module.modules():
        if hasattr(sub, "member_batched"):
            sub.member_batched = True
            changed += 1
    return changed


def kernel_applies(x: Tensor) -> bool:
    """Whether a compiled kernel of ``kernels/`` computes a layer on ``x`` (float32, CPU): it
    builds here, and the caller runs under no transform or in a population's vmap (whose
    members it computes in one call), not traced by ``torch.compile`` (tested first, so that
    Dynamo reads no interpreter stack and no cached build, which would break the graph)."""
    if torch.compiler.is_compiling() or x.device.type != "cpu" or x.dtype != torch.float32:
        return False
    from tacrl.models import fused_gru  # imports this module

    return (not get_interpreter_stack() or in_members_vmap()) and fused_gru.available()[0]


def in_members_vmap() -> bool:
    """Whether the caller runs inside exactly one ``vmap`` and no other torch.func transform:
    a population's loss, whose gradients autograd takes from outside (:func:`over_members`)."""
    stack = get_interpreter_stack()
    return stack is not None and len(stack) == 1 and stack[0].key() == TransformType.Vmap


def over_members(compute: Callable[..., Any], *operands: Tensor | None) -> Any:
    """``compute`` of every member's operands at once, inside a population's vmapped loss:
    ``compute`` takes each operand with the members in front (``[K, ...]``; an operand that is
    not vmapped is broadcast) and returns a tensor or a tuple of tensors ``[K, ...]``, which
    come back as the members' own. Called directly (outside ``vmap``): one member.

    Why not an ``autograd.Function`` with a ``vmap`` rule: torch.func reaches such a rule
    through Python (argument binding by ``inspect``, pytrees, two Function applications), about
    0.4 ms per layer call, forward and backward: half of a one-member MLP update
    (``benchmarks/README.md``, thirteenth session). Here the operands are unwrapped
    and ``compute`` runs below the vmap level, as torch.func runs a ``vmap`` rule, with
    autograd recording its ops on the unwrapped tensors (autograd runs outside the ``vmap``).
    The calls are torch.func internals (``torch._C._functorch``), the ones its own helper for
    ``vmap`` rules makes (``custom_function_call_vmap_helper``). Under any other transform
    (``grad``, nested ``vmap``) it refuses: no model calls it there."""
    stack = get_interpreter_stack()
    if not stack:
        out = compute(*(None if t is None else t.unsqueeze(0) for t in operands))
        return tuple(o.squeeze(0) for o in out) if isinstance(out, tuple) else out.squeeze(0)
    if not in_members_vmap():
        raise RuntimeError(
            "a population's member-batched layer runs only inside the population's vmap of its "
            "loss, with autograd outside it (not under grad or a nested vmap)"
        )
    interpreter = coerce_cinterpreter(stack[0])
    level, members = interpreter.level(), interpreter.batch_size()
    leading: list[Tensor | None] = []
    for t in operands:
        if t is None:
            leading.append(None)
            continue
        value, dim = _unwrap_batched(t, level)
        leading.append(
            value.expand(members, *value.shape) if dim is None else value.movedim(dim, 0)
        )
    with interpreter.lower():
        out = compute(*leading)
    if isinstance(out, tuple):
        return tuple(_add_batch_dim(o, 0, level) for o in out)
    return _add_batch_dim(out, 0, level)


# torch's CPU ``bmm``/``baddbmm`` multiplies a batch whose matrices have fewer than this many
# products (rows x contraction x columns) with a loop of its own, and larger ones with the BLAS
# matmul of each matrix, the kernel a single run's ``mm``/``addmm`` calls
# (``bmm_out_or_baddbmm_`` in ATen's LinearAlgebra.cpp).
NAIVE_BMM_BELOW = 400


def _members_matmul(a: Tensor, b: Tensor, bias: Tensor | None = None) -> Tensor:
    """``bias[k] + a[k] @ b[k]`` for every member ``k`` (``a: [K, n, m]``, ``b: [K, m, p]``,
    ``bias: [K, p]`` or None), rounded as each member's own ``addmm`` (``mm``) rounds: one
    ``baddbmm`` (``bmm``) where torch computes it with the BLAS kernel of the single matmul,
    else one ``addmm`` per member. The small case is a policy's action (one row: a
    transformer's 16-wide layers on its newest step multiply ``1 x 16 x 16`` products), which
    a population batches over its members only where that is exact."""
    n, m, p = a.shape[1], a.shape[2], b.shape[2]
    if a.is_cpu and n * m * p < NAIVE_BMM_BELOW:
        if bias is None:
            return torch.stack([torch.mm(a[k], b[k]) for k in range(a.shape[0])])
        return torch.stack([torch.addmm(bias[k], a[k], b[k]) for k in range(a.shape[0])])
    if bias is None:
        return torch.bmm(a, b)
    return torch.baddbmm(bias.unsqueeze(1), a, b)


def _aligned_members(x: Tensor) -> Tensor:
    """``x: [K, n, m]`` with every member's matrix starting 64-byte aligned, as a single run's
    fresh activation starts: ``x`` where it does, else a contiguous copy whose members are
    padded to a multiple of 16 floats apart. MKL can round a small product otherwise from a
    misaligned operand (seen on an AVX2 EPYC: a window of 3 tuples of 17 inputs, whose
    members' rows in the stacked window start 51 floats apart)."""
    members, n, m = x.shape
    if not x.is_cpu or (x.stride(0) % 16 == 0 and x.data_ptr() % 64 == 0):
        return x
    size = -(-n * m // 16) * 16
    return x.new_empty(members, size).as_strided((members, n, m), (size, m, 1)).copy_(x)


class _BatchedLinear(torch.autograd.Function):
    """``K`` members' ``F.linear``: ``x: [K, ..., in]``, ``weight: [K, out, in]``, ``bias:
    [K, out]`` (or None) to ``[K, ..., out]``, as ``vmap`` of ``F.linear`` computes it
    (``baddbmm`` over the members), with each member's backward pass as autograd computes a
    single run's: ``grad @ weight``, ``grad^T @ x`` and the sum of ``grad`` over the samples.

    Why a backward of its own: a population takes its gradients by autograd through the
    vmapped forward pass, so each op's backward is the formula of the batched op, not the
    single run's formula batched. For ``F.linear`` these differ: autograd's ``mm`` backward
    computes the weight gradient as ``grad^T @ x``, the batched ``bmm`` backward as
    ``(x^T @ grad)^T``: the same sums, which BLAS rounds differently at some sizes (a first
    layer of 8 inputs on an AVX2 EPYC). So this gives bit for bit what ``torch.func``'s
    ``vmap`` of the single run's backward gives (tested at sizes where a batched matmul itself
    rounds differently too), and a single run's own numbers wherever the batched matmul rounds
    as the unbatched one (tested at the sizes of the population tests and benchmarks). Not for
    a strided input of more than two dimensions, on which ``F.linear`` multiplies and then adds
    the bias: no model passes one (the transformer copies its newest step). Applied only
    outside torch.func transforms (:func:`over_members`), so in the plain ``ctx`` style."""

    @staticmethod
    def forward(ctx: Any, x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
        ctx.save_for_backward(x, weight)
        flat = _aligned_members(x.reshape(x.shape[0], -1, x.shape[-1]))
        out = _members_matmul(flat, weight.transpose(1, 2), bias)
        return out.view(*x.shape[:-1], weight.shape[1])

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:
        x, weight = ctx.saved_tensors
        need_x, need_weight, need_bias = ctx.needs_input_grad
        flat_grad = grad.reshape(grad.shape[0], -1, grad.shape[-1])  # [K, N, out]
        grad_x = _members_matmul(flat_grad, weight).view(x.shape) if need_x else None
        grad_weight = None
        if need_weight:
            flat_x = x.reshape(x.shape[0], -1, x.shape[-1])
            grad_weight = _members_matmul(flat_grad.transpose(1, 2), flat_x)
        return grad_x, grad_weight, flat_grad.sum(1) if need_bias else None


def _fold_members(t: Tensor) -> Tensor:
    """``t``'s member dimension folded into its batch of matrices: ``[K, N, r, c]`` to
    ``[K * N, r, c]``. A transposed view stays one: merging the member dimension of a table's
    rows copies them, and a copy in the other layout would send the matmul to another BLAS
    kernel than the single run's (see :func:`_folded_baddbmm`)."""
    if t.stride(-2) == 1 and t.stride(-1) != 1:
        return t.transpose(-1, -2).reshape(-1, t.shape[-1], t.shape[-2]).transpose(-1, -2)
    return t.reshape(-1, *t.shape[-2:])


def _folded_baddbmm(bias: Tensor, x: Tensor, weight: Tensor) -> Tensor:
    """``K`` members' ``baddbmm(bias, x, weight)`` of ``E`` matrices each (``[K, E, ...]``
    operands) as one ``baddbmm`` of ``K * E`` matrices, every operand keeping its layout.

    Why: torch's batching rules merge the member dimension into the batch of matrices with a
    ``reshape``, which copies a table row's weights (members are rows of a larger table, so
    the dimensions do not merge as a view) and turns the transposed view of the backward
    pass (``grad @ weight^T``) into a plain matrix; for some sizes (the one-unit Q head, the
    input gradient of a first layer of a few units) the BLAS then takes another kernel than
    the single run's, and on some CPUs (seen with MKL on AVX2, not on AVX-512) rounds
    differently. Here a ``baddbmm`` over more matrices computes each exactly as over fewer
    (tested), and autograd's ``baddbmm`` backward runs on the folded operands, in their
    layouts."""
    members, ensemble = x.shape[:2]
    out = torch.baddbmm(_fold_members(bias), _fold_members(x), _fold_members(weight))
    return out.view(members, ensemble, *out.shape[1:])


def ensemble_affine(bias: Tensor, x: Tensor, weight: Tensor, fold_vmapped: bool) -> Tensor:
    """``baddbmm(bias, x, weight)``; with ``fold_vmapped``, every member's at once through
    :func:`_folded_baddbmm` (a population's loss under ``vmap``: the members compute exactly
    what they compute alone)."""
    if fold_vmapped:
        return over_members(_folded_baddbmm, bias, x, weight)
    return torch.baddbmm(bias, x, weight)


def fold_where_vmap_rounds_differently(module: nn.Module, batch_size: int) -> int:
    """Make each ensemble layer of ``module`` (the template network a population calls under
    ``vmap``) evaluate through :func:`_folded_baddbmm` if torch's own ``vmap`` of its
    ``baddbmm`` does not give every member exactly its unbatched forward pass and gradients
    at ``batch_size`` samples (:func:`vmaps_exactly`). Returns how many layers fold: on an
    AVX-512 Xeon none were needed (with the earlier, contiguous probe); on an AVX2 EPYC the
    multi-head critics' Q layers fold, and at 4 inputs (dims 2) the critics' first layers at
    some batch sizes (the one-unit Q layer, :class:`EnsembleScalarLinear`, is elementwise and
    is not probed)."""
    folded = 0
    for layer in module.modules():
        if isinstance(layer, EnsembleScalarLinear):
            continue  # elementwise: exact under vmap
        if isinstance(layer, EnsembleLinear):
            # the weights it multiplies: a one-hot task ID's rows are gathered, not multiplied
            weight = layer.weight[:, : layer.weight.shape[1] - layer.task_inputs]
        elif isinstance(layer, EnsembleMultiLinear):
            weight = layer.weight.mT
        else:
            continue
        layer.fold_vmapped = not vmaps_exactly(weight, batch_size)
        folded += layer.fold_vmapped
    return folded


def vmaps_exactly(weight: Tensor, batch_size: int, members: int = 3) -> bool:
    """Whether ``vmap`` of ``baddbmm`` with weights shaped (and strided) as ``weight``
    (``[E, in, out]``) gives each of ``members`` members exactly its unbatched output and
    gradients (taken as a population takes them: by autograd through the vmapped pass), at a
    batch of ``batch_size``: probed on random inputs from a generator of its
    own, since which kernel a batched matmul takes depends on sizes, strides and the CPU, not
    on the values (where kernels differ, nearly every probe shows it).

    The probe's members are laid out as a population's: each member's weight and bias are a
    view of its own row of a larger table (so merging the member dimension copies them), and
    the input is one ``[B, in]`` per member, broadcast over the ensemble as a critic's first
    layer reads it, or ``[E, B, in]`` as a hidden layer's."""
    generator = torch.Generator().manual_seed(0)
    ensemble, in_dim, out_dim = weight.shape
    transposed = weight.stride(-2) == 1 and weight.stride(-1) != 1  # a transposed view, as read
    weight_size, bias_size = ensemble * in_dim * out_dim, ensemble * out_dim

    def draw(*shape: int) -> Tensor:
        return torch.randn(members, *shape, generator=generator)

    # One table row per member, a little longer than its weight and bias (as a member's row
    # holds its other parameters too).
    rows = draw(weight_size + bias_size + 16)
    if transposed:
        weights = rows[:, :weight_size].view(members, ensemble, out_dim, in_dim).mT
    else:
        weights = rows[:, :weight_size].view(members, ensemble, in_dim, out_dim)
    bias = rows[:, weight_size : weight_size + bias_size].view(members, ensemble, 1, out_dim)
    upstream = draw(ensemble, batch_size, out_dim)

    def probe_loss(bias: Tensor, x: Tensor, weight: Tensor, upstream: Tensor) -> Tensor:
        if x.dim() == 2:  # one input for the whole ensemble
            x = x.unsqueeze(0).expand(ensemble, -1, -1)
        return (torch.relu(torch.baddbmm(bias, x, weight)) * upstream).sum()

    def own_gradients(bias: Tensor, x: Tensor, weight: Tensor, upstream: Tensor) -> tuple:
        # A single run's: autograd (torch.func.grad here would import torch._dynamo, about
        # 2 s at a population's start).
        leaves = [t.detach().requires_grad_() for t in (bias, x, weight)]
        return torch.autograd.grad(probe_loss(*leaves, upstream), leaves)

    for x in (draw(batch_size, in_dim), draw(ensemble, batch_size, in_dim)):
        inputs = (bias, x, weights, upstream)
        # As a population takes its gradients: by autograd through the vmapped forward pass.
        leaves = [t.detach().requires_grad_() for t in inputs[:3]]
        outputs = vmap(probe_loss)(*leaves, upstream)
        batched = torch.autograd.grad(outputs.sum(), leaves)
        outputs = outputs.detach()
        for k in range(members):
            own = tuple(t[k] for t in inputs)
            if not all(
                torch.equal(a, b[k]) for a, b in zip(own_gradients(*own), batched, strict=True)
            ):
                return False
            if not torch.equal(probe_loss(*own), outputs[k]):
                return False
    return True


class EnsembleLinear(nn.Module):
    """``E`` independent linear layers applied at once: ``x: [E, B, in] -> [E, B, out]``.

    The twin critics of SAC are an ensemble of two: one ``baddbmm`` replaces two matmuls and two
    Python calls, which matters on CPU where small networks are dispatch-bound. Initialised like
    ``nn.Linear`` (uniform in ``±1/sqrt(in)``).
    """

    def __init__(self, ensemble_size: int, in_dim: int, out_dim: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_dim)
        self.weight = nn.Parameter(
            torch.empty(ensemble_size, in_dim, out_dim).uniform_(-bound, bound)
        )
        self.bias = nn.Parameter(torch.empty(ensemble_size, 1, out_dim).uniform_(-bound, bound))
        self.fold_vmapped = False  # see fold_where_vmap_rounds_differently
        # The last inputs that are a one-hot task ID, added as rows (EnsembleMLP.forward)
        self.task_inputs = 0

    def forward(self, x: Tensor) -> Tensor:
        return ensemble_affine(self.bias, x, self.weight, self.fold_vmapped)


class EnsembleScalarLinear(EnsembleLinear):
    """An :class:`EnsembleLinear` with one output unit, ``x: [E, B, in] -> [E, B]``: the twin
    critic's Q-value layer (parameters, names and initialisation as ``EnsembleLinear(E, in,
    1)``, so checkpoints are unchanged).

    Computed as products and a sum over the features, not as a matmul: a matrix times a single
    column has no fast BLAS kernel. ``baddbmm`` of ``[B, 64] x [64, 1]`` and the two products
    of its backward pass ran at 1-2 GFLOP/s, 2% of this CPU's matmul peak, and in a
    population's loss (``[K * E]`` such products) they took 14% of a 32-member update; the
    elementwise form is memory-bound, about 5x faster at either size. Elementwise products
    and a sum over the last dimension round each member's numbers as alone, so this layer
    needs no folding under ``vmap``."""

    def __init__(self, ensemble_size: int, in_dim: int) -> None:
        super().__init__(ensemble_size, in_dim, 1)

    def forward(self, x: Tensor) -> Tensor:
        return (x * self.weight.mT).sum(-1) + self.bias.squeeze(-1)


class EnsembleMLP(nn.Module):
    """Ensemble version of :class:`MLP`: ``[E, B, in_dim] -> [E, B, hidden_sizes[-1]]``, one
    ``baddbmm`` and one ReLU per layer, with ``nn.Sequential``'s parameter names."""

    def __init__(
        self,
        ensemble_size: int,
        in_dim: int,
        hidden_sizes: Sequence[int],
        task_inputs: int = 0,
        kernel: str = "python",
    ) -> None:
        super().__init__()
        self.ensemble_size = ensemble_size
        for i, size in enumerate(hidden_sizes):
            layer = EnsembleLinear(ensemble_size, in_dim, size)
            if i == 0:
                layer.task_inputs = task_inputs
            self.add_module(str(2 * i), layer)
            in_dim = size
        self.layers = tuple(self._modules.values())
        self.fused = resolve_trunk_kernel(kernel)  # see fused_trunk

    @property
    def task_inputs(self) -> int:
        """How many of the last inputs are a one-hot task ID read as a lookup (its first
        layer's, which the fold probe reads too)."""
        return self.layers[0].task_inputs

    def forward(self, x: Tensor, task: Tensor | None = None) -> Tensor:
        """``x: [E, B, in]``, or ``[B, in]``: one input for every member (a critic's ``(s,
        a)``); with ``task_inputs``, as :meth:`MLP.forward`: ``x`` without the one-hot task
        ID's columns, ``task: [B]``. With the fused kernel (``model.trunk_kernel``), one node
        of :func:`fused_trunk`."""
        if x.dim() == 2:
            if self._fuses(x):
                return self._fused(x, self.layers, relu_last=True)
            x = x.unsqueeze(0).expand(self.ensemble_size, -1, -1)
        first, *rest = self.layers
        if first.task_inputs:
            weight = first.weight
            dense, rows = weight[:, : -first.task_inputs], weight[:, -first.task_inputs :]
            x = ensemble_affine(first.bias, x, dense, first.fold_vmapped) + task_rows(rows, task)
        else:
            x = ensemble_affine(first.bias, x, first.weight, first.fold_vmapped)
        x = torch.relu(x)
        for layer in rest:
            x = torch.relu(ensemble_affine(layer.bias, x, layer.weight, layer.fold_vmapped))
        return x

    def forward_with_output(
        self, x: Tensor, task: Tensor | None, output: EnsembleScalarLinear
    ) -> Tensor:
        """``output(forward(x, task))``, ``[E, B]``: the trunk and a one-unit output layer (a
        twin critic's Q-values). With the fused kernel, the output layer is the node's last
        layer, without a ReLU: a dot product per sample on the trunk's features while they are
        in cache, its backward pass part of the node's (32 members' critics forward and
        backward: 1.98 ms against 2.54 with :class:`EnsembleScalarLinear`'s products and sums
        after the trunk's node, ``benchmarks/trunk_kernel.py``; ``benchmarks/README.md``,
        twenty-fourth session)."""
        if x.dim() == 2 and self._fuses(x):
            return self._fused(x, (*self.layers, output), relu_last=False)
        return output(self(x, task))

    def _fuses(self, x: Tensor) -> bool:
        """Whether :func:`fused_trunk` computes this trunk on ``x`` (``[B, in]``)."""
        return self.fused and not self.task_inputs and kernel_applies(x)

    @staticmethod
    def _fused(x: Tensor, layers: Sequence[EnsembleLinear], relu_last: bool) -> Tensor:
        """``layers`` on ``x`` (one input for the ensemble) as one node of
        :func:`fused_trunk`, every member at once."""
        weights, biases = (la.weight for la in layers), (la.bias for la in layers)
        return over_members(partial(_critic_trunk, relu_last), x, *weights, *biases)

    def __getitem__(self, index: int) -> nn.Module:
        """Layer by its ``nn.Sequential`` index (``trunk[0]``, ``trunk[2]``, ...)."""
        return self.get_submodule(str(index))


# Up to this many heads, evaluating every head in one matmul and picking the wanted output is
# faster than gathering per-sample weights with torch ops (measured on CPU, B = 128, hidden
# 64-256: one GEMM against K small ones plus an index_add in the backward); above it the gather
# wins, and the all-heads GEMM grows as K (at K = 256 it is 2-5x slower than the gather).
COMPUTE_ALL_MAX_HEADS = 32
# The same where the compiled kernels build, whose gathered heads (kernels/heads.cpp) make no
# per-sample copies: populations of 16 ER-MH members at 16 and 32 heads ran 1.0-1.6x faster
# gathered, ER-TAMH 1.1-1.25x, single runs alike or faster; at 8 heads the GEMM still won
# (0.9-1.0x; benchmarks/README.md, nineteenth session).
COMPUTE_ALL_MAX_HEADS_WITH_KERNEL = 8


def computes_all_heads(num_heads: int) -> bool:
    """Whether a stacked-heads layer of ``num_heads`` evaluates every head and picks (else it
    gathers each sample's head): up to :data:`COMPUTE_ALL_MAX_HEADS_WITH_KERNEL` heads where the
    compiled kernels build, else (and in a ``torch.compile`` trace) up to
    :data:`COMPUTE_ALL_MAX_HEADS`. A property of the machine, not of the call, so that a single
    run and its population members take the same path."""
    if torch.compiler.is_compiling():
        return num_heads <= COMPUTE_ALL_MAX_HEADS
    from tacrl.models import fused_gru  # imports this module

    with_kernel = fused_gru.available()[0]
    return num_heads <= (
        COMPUTE_ALL_MAX_HEADS_WITH_KERNEL if with_kernel else COMPUTE_ALL_MAX_HEADS
    )


class MultiLinear(nn.Module):
    """``K`` linear layers (heads) on one input: ``weight: [K, in, out]``, ``bias: [K, out]``.

    :meth:`forward_all` evaluates every head (``[B, K, out]``); :meth:`forward_select` evaluates,
    for each sample, only the head ``index[b]`` (``[B, out]``). Both are exact: the selected
    output is the same number either way, and the gradient of a head no sample selects is exactly
    zero in both paths (zeros scattered back by ``gather`` / ``index_select``). Every head is
    initialised like its own ``nn.Linear(in, out)``.
    """

    def __init__(self, num_heads: int, in_dim: int, out_dim: int) -> None:
        super().__init__()
        self.num_heads, self.in_dim, self.out_dim = num_heads, in_dim, out_dim
        self.weight = nn.Parameter(torch.empty(num_heads, in_dim, out_dim))
        self.bias = nn.Parameter(torch.empty(num_heads, out_dim))
        self.member_batched = False  # see batch_members_exactly
        for k in range(num_heads):
            self.reset_head(k)

    @torch.no_grad()
    def reset_head(self, k: int, generator: torch.Generator | None = None) -> None:
        """Re-draw head ``k`` in place with the ``nn.Linear`` init (uniform in ``±1/sqrt(in)``)."""
        bound = 1.0 / math.sqrt(self.in_dim)
        self.weight[k].uniform_(-bound, bound, generator=generator)
        self.bias[k].uniform_(-bound, bound, generator=generator)

    def forward_all(self, x: Tensor, columns: slice | None = None) -> Tensor:
        """``x: [B, in]`` to every head's output ``[B, K, out]`` (one GEMM); ``columns``: only
        those of each head's outputs (``[B, K, len]``)."""
        weight, bias = self.weight, self.bias
        if columns is not None:
            weight, bias = weight[..., columns], bias[..., columns]
        if self.member_batched and not torch.is_grad_enabled():
            # A population's acting and SAC targets: vmap's rule for addmm adds the bias after
            # the product, which at one row (an action) rounds otherwise than this addmm.
            return over_members(self._members_forward_all, x, weight, bias)
        flat_weight = weight.permute(1, 0, 2).reshape(self.in_dim, -1)  # [in, K * out]
        out = torch.addmm(bias.reshape(-1), x, flat_weight)
        return out.view(x.shape[0], self.num_heads, weight.shape[-1])

    def _members_forward_all(self, x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
        """:meth:`forward_all` of every member at once (``x: [M, B, in]``, ``weight: [M, K,
        in, out]``, ``bias: [M, K, out]``), each member's product rounded as its own addmm."""
        members = x.shape[0]
        flat_weight = weight.permute(0, 2, 1, 3).reshape(members, self.in_dim, -1)
        out = _members_matmul(_aligned_members(x), flat_weight, bias.reshape(members, -1))
        return out.view(members, x.shape[1], self.num_heads, weight.shape[-1])

    def forward_select(self, x: Tensor, index: Tensor) -> Tensor:
        """``x: [B, in]``, ``index: [B]`` (long) to ``[B, out]``: head ``index[b]`` on ``x[b]``."""
        if computes_all_heads(self.num_heads):
            gather_index = index.view(-1, 1, 1).expand(-1, 1, self.out_dim)
            return self.forward_all(x).gather(1, gather_index).squeeze(1)
        return self.forward_gathered(x, index)

    def forward_gathered(self, x: Tensor, index: Tensor) -> Tensor:
        """:meth:`forward_select` with each sample reading only its own head: no work for the
        heads no sample picks, forward or backward.

        One node of the compiled kernel (``kernels/heads.cpp``) where it applies (every member
        of a population in one call): the torch ops below materialise each sample's weights
        and their products, ``[B, in, out]`` tensors whose memory traffic made a population of
        16 ER-MH members at 256 heads spend about 10 ms an update on them
        (``benchmarks/README.md``, nineteenth session). Both give each sample's head exactly,
        rounded each its own way: a single run and its population members take the same one.
        """
        if kernel_applies(x):
            from tacrl.models import fused_gru  # imports this module

            return over_members(
                fused_gru._kernel().gathered_linear, x, self.weight, self.bias, index
            )
        weight = self.weight.index_select(0, index)  # [B, in, out]
        return (x.unsqueeze(-1) * weight).sum(1) + self.bias.index_select(0, index)


class EnsembleMultiLinear(nn.Module):
    """``E`` members with ``K`` scalar heads each: ``weight: [E, K, in]``, ``bias: [E, K]``.

    The multi-head output layer of the twin critic (one Q-value per head). Inputs are the
    ensemble's features ``x: [E, B, in]``. As :class:`MultiLinear`, exact in both paths, and a
    head no sample selects gets an exactly zero gradient.
    """

    def __init__(self, ensemble_size: int, num_heads: int, in_dim: int) -> None:
        super().__init__()
        self.ensemble_size, self.num_heads, self.in_dim = ensemble_size, num_heads, in_dim
        self.weight = nn.Parameter(torch.empty(ensemble_size, num_heads, in_dim))
        self.bias = nn.Parameter(torch.empty(ensemble_size, num_heads))
        self.fold_vmapped = False  # see fold_where_vmap_rounds_differently
        for k in range(num_heads):
            self.reset_head(k)

    @torch.no_grad()
    def reset_head(self, k: int, generator: torch.Generator | None = None) -> None:
        """Re-draw head ``k`` of every member with the ``nn.Linear`` init."""
        bound = 1.0 / math.sqrt(self.in_dim)
        self.weight[:, k].uniform_(-bound, bound, generator=generator)
        self.bias[:, k].uniform_(-bound, bound, generator=generator)

    def forward_all(self, x: Tensor) -> Tensor:
        """``x: [E, B, in]`` to every head's output ``[E, B, K]`` (one batched GEMM)."""
        # weight.transpose is a strided view: bmm reads it without a copy.
        return ensemble_affine(
            self.bias.unsqueeze(1), x, self.weight.transpose(1, 2), self.fold_vmapped
        )

    def forward_select(self, x: Tensor, index: Tensor) -> Tensor:
        """``x: [E, B, in]``, ``index: [B]`` (long) to ``[E, B]``: head ``index[b]`` per sample."""
        if computes_all_heads(self.num_heads):
            gather_index = index.view(1, -1, 1).expand(self.ensemble_size, -1, 1)
            return self.forward_all(x).gather(2, gather_index).squeeze(-1)
        weight = self.weight.index_select(1, index)  # [E, B, in]
        return (x * weight).sum(-1) + self.bias.index_select(1, index)
