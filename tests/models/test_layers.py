"""The ensemble and linear layers under ``vmap``: a population's members compute what they
compute alone."""

from __future__ import annotations

from typing import Any

import pytest
import torch
from torch import Tensor, nn
from torch.func import grad, vmap

from tacrl.models import encoders
from tacrl.models.encoders import ONE_HOT_MAX_TASKS
from tacrl.models.layers import (
    MLP,
    EnsembleLinear,
    EnsembleMLP,
    EnsembleMultiLinear,
    MultiLinear,
    _aligned_members,
    batch_members_exactly,
    ensemble_affine,
    fold_where_vmap_rounds_differently,
    linear,
    task_rows,
)
from tacrl.models.networks import ModelSpec, build_actor_critic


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
    """Under ``vmap``, its gradients by autograd through the vmapped pass (a population's
    update), the folded ``baddbmm`` gives each member bit for bit the output and gradients of
    its own unbatched ``baddbmm`` with autograd, on every CPU (torch's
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

    outputs = vmap(lambda b, x, w: ensemble_affine(b, spread(x), w, True))(bias, x, weight)
    # As a population takes its gradients: autograd through the vmapped forward pass.
    leaves = [t.detach().requires_grad_() for t in (bias, x, weight)]
    through = torch.autograd.grad(vmap(loss)(*leaves, upstream).sum(), leaves)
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
        for name, mine, theirs in zip(("bias", "x", "weight"), through, alone, strict=True):
            assert torch.equal(mine[k], theirs), name


def test_member_batched_layers_refuse_other_transforms() -> None:
    """Under ``grad`` (per-sample gradients, ``vmap(grad(...))``) the member-batched layers
    would unwrap the wrong level: they stop with a message instead."""
    layer = EnsembleLinear(2, 4, 3)
    layer.fold_vmapped = True
    x = torch.randn(5, 2, 6, 4)

    def loss(x: Tensor) -> Tensor:
        return layer(x).sum()

    with pytest.raises(RuntimeError, match="only inside the population's vmap"):
        vmap(grad(loss))(x)
    with pytest.raises(RuntimeError, match="only inside the population's vmap"):
        vmap(vmap(lambda x: linear(x, torch.ones(3, 4), None, True)))(torch.randn(2, 5, 4))


def test_a_folded_layer_outside_vmap_is_the_plain_layer() -> None:
    """Folding changes nothing for a direct call (single runs): same outputs and gradients."""
    torch.manual_seed(0)
    plain = nn.Sequential(EnsembleMLP(2, 6, [16, 8]), EnsembleLinear(2, 8, 1))
    folded = nn.Sequential(EnsembleMLP(2, 6, [16, 8]), EnsembleLinear(2, 8, 1))
    folded.load_state_dict(plain.state_dict())
    for layer in folded.modules():
        if isinstance(layer, EnsembleLinear):
            layer.fold_vmapped = True
    _assert_same_outputs_and_gradients(plain, folded, torch.randn(2, 32, 6))


def _assert_same_outputs_and_gradients(plain: nn.Module, other: nn.Module, x: Tensor) -> None:
    out_plain, out_other = plain(x), other(x)
    assert torch.equal(out_plain, out_other)
    out_plain.sum().backward()
    out_other.sum().backward()
    for (name, p), q in zip(plain.named_parameters(), other.parameters(), strict=True):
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


# (batch, in, out, leading dims of a sample): an actor's first layer of 8 inputs (where the
# batched matmul's own backward rounds its weight gradient differently on an AVX2 EPYC), hidden
# layers, a transformer's [B, L, D] windows; then sizes where on that CPU a batched matmul
# itself rounds differently from the unbatched one, whichever backward formula it serves.
POPULATION_SHAPES = [
    (128, 8, 64, ()),
    (77, 8, 59, ()),
    (128, 64, 64, ()),
    (128, 64, 16, ()),
    (32, 2, 16, ()),
    (128, 17, 16, (8,)),
    (128, 16, 32, (8,)),
    (5, 10, 42, (8,)),
]
OTHER_SHAPES = [(128, 9, 123, ()), (2, 107, 26, ()), (128, 64, 1, (8,))]


def _with_strides(shapes: list[tuple[int, int, int, tuple[int, ...]]]) -> list[tuple[Any, ...]]:
    """Each shape with a contiguous input, and those of two-dimensional samples also with a
    strided one (on a strided input of more dimensions ``F.linear`` takes another path, which
    ``_BatchedLinear`` does not follow and no model takes)."""
    return [(*shape, False) for shape in shapes] + [(*s, True) for s in shapes if not s[3]]


def _fresh(t: Tensor) -> Tensor:
    """A copy of ``t`` with its strides in memory of its own (64-byte aligned, as a single
    run's activations are; in a population a member's rows of a stacked tensor need not be)."""
    return torch.empty_strided(t.shape, t.stride(), dtype=t.dtype).copy_(t)


def _member_linear_case(
    batch: int, in_dim: int, out_dim: int, lead: tuple[int, ...], strided: bool
) -> tuple[list[Tensor], Tensor, tuple[Tensor, ...], Tensor]:
    """Three members' inputs, weights, biases (views of table rows) and upstream gradients;
    the vmapped outputs and the gradients by autograd through them (a population's update)."""
    generator = torch.Generator().manual_seed(batch * in_dim + out_dim)
    members = 3
    rows = torch.randn(members, out_dim * in_dim + out_dim + 16, generator=generator)
    weight = rows[:, : out_dim * in_dim].view(members, out_dim, in_dim)
    bias = rows[:, out_dim * in_dim : out_dim * in_dim + out_dim]
    x = torch.randn(members, batch * (2 if strided else 1), *lead, in_dim, generator=generator)
    x = x[:, ::2] if strided else x
    upstream = torch.randn(members, batch, *lead, out_dim, generator=generator)

    def loss(x: Tensor, weight: Tensor, bias: Tensor, upstream: Tensor) -> Tensor:
        return (torch.relu(linear(x, weight, bias, True)) * upstream).sum()

    leaves = [t.detach().requires_grad_() for t in (x, weight, bias)]
    outputs = vmap(lambda x, w, b: linear(x, w, b, True))(*leaves)
    through = torch.autograd.grad(vmap(loss)(*leaves, upstream).sum(), leaves)
    return leaves, outputs, through, upstream


@pytest.mark.parametrize(
    ("batch", "in_dim", "out_dim", "lead", "strided"), _with_strides(POPULATION_SHAPES)
)
def test_member_linear_layers_give_every_member_its_own_outputs_and_gradients(
    batch: int, in_dim: int, out_dim: int, lead: tuple[int, ...], strided: bool
) -> None:
    """``linear(..., member_batched=True)`` under ``vmap``, its gradients by autograd through
    the vmapped pass (a population's update), gives each member bit for bit the output and
    gradients of its own ``F.linear`` with autograd (a single run's, on its input in memory of
    its own). The members' weights and biases are views of the rows of a larger table;
    ``strided``: the input is every other sample of a larger batch (a strided view, as a
    window's newest step is)."""
    leaves, outputs, through, upstream = _member_linear_case(batch, in_dim, out_dim, lead, strided)
    for k in range(len(outputs)):
        own = [_fresh(leaves[0][k].detach()).requires_grad_()]  # its input, same strides
        own += [t[k].detach().clone().requires_grad_() for t in leaves[1:]]
        out = torch.nn.functional.linear(*own)
        assert torch.equal(outputs[k], out)
        alone = torch.autograd.grad((torch.relu(out) * upstream[k]).sum(), own)
        for name, mine, theirs in zip(("x", "weight", "bias"), through, alone, strict=True):
            assert torch.equal(mine[k], theirs), name


@pytest.mark.parametrize(
    ("batch", "in_dim", "out_dim", "lead", "strided"),
    _with_strides(POPULATION_SHAPES + OTHER_SHAPES),
)
def test_member_linear_layers_backward_is_the_single_runs_formula_batched(
    batch: int, in_dim: int, out_dim: int, lead: tuple[int, ...], strided: bool
) -> None:
    """At every size, also where a batched matmul rounds differently from an unbatched one,
    the population's linear layer gives exactly what ``torch.func`` gives for the single run's
    own backward pass batched over the members (``vmap(grad(...))``)."""
    leaves, outputs, through, upstream = _member_linear_case(batch, in_dim, out_dim, lead, strided)

    def single_loss(x: Tensor, weight: Tensor, bias: Tensor, upstream: Tensor) -> Tensor:
        return (torch.relu(torch.nn.functional.linear(x, weight, bias)) * upstream).sum()

    batched = vmap(grad(single_loss, argnums=(0, 1, 2)))(*(t.detach() for t in leaves), upstream)
    # The forward pass: the batched F.linear from members that start aligned (as a single
    # run's input does; the layer copies misaligned ones).
    x, weight, bias = (t.detach() for t in leaves)
    aligned = _aligned_members(x.reshape(x.shape[0], -1, in_dim)).reshape(x.shape)
    assert torch.equal(outputs, vmap(torch.nn.functional.linear)(aligned, weight, bias))
    for name, mine, theirs in zip(("x", "weight", "bias"), through, batched, strict=True):
        assert torch.equal(mine, theirs), name


# Products of a policy's action (one row, or a window of 3 tuples of 5): fewer multiplications
# than layers.NAIVE_BMM_BELOW, which torch's bmm computes with a loop of its own, and member
# rows of the stacked input that start misaligned (8 or 15 floats apart).
ACTING_SHAPES = [(1, 16, 16), (1, 8, 16), (3, 5, 16), (1, 16, 4), (1, 64, 16), (3, 17, 16)]


def _table_rows(members: int, used: int, generator: torch.Generator) -> Tensor:
    """``members`` parameter rows of at least ``used`` floats, each starting 64-byte aligned
    (as an agent table's rows: ``Layout.size`` rounds up to 16 floats)."""
    return torch.randn(members, -(-used // 16) * 16, generator=generator)


@pytest.mark.parametrize(("rows", "in_dim", "out_dim"), ACTING_SHAPES)
def test_member_linear_layers_act_as_each_members_own_layer(
    rows: int, in_dim: int, out_dim: int
) -> None:
    """Without gradients (a population's acting), the population's linear layer under
    ``vmap`` gives each member bit for bit its own ``F.linear`` of its input as a tensor of
    its own (64-byte aligned, as a single run's fresh activations are), at the sizes where
    torch's batched matmul takes a loop of its own and from member rows that start
    misaligned in the stacked input."""
    generator = torch.Generator().manual_seed(rows * in_dim + out_dim)
    members = 4
    table = _table_rows(members, out_dim * in_dim + out_dim, generator)
    weight = table[:, : out_dim * in_dim].view(members, out_dim, in_dim)
    bias = table[:, out_dim * in_dim : out_dim * in_dim + out_dim]
    x = torch.randn(members, rows, in_dim, generator=generator)
    with torch.no_grad():
        outputs = vmap(lambda x, w, b: linear(x, w, b, True))(x, weight, bias)
        for k in range(members):
            own = torch.nn.functional.linear(x[k].clone(), weight[k], bias[k])
            assert torch.equal(outputs[k], own), k


@pytest.mark.parametrize(("rows", "heads"), [(1, 2), (1, 5), (3, 2)])
def test_member_multi_head_layers_act_as_each_members_own_layer(rows: int, heads: int) -> None:
    """:class:`MultiLinear` (the MH and TAMH actors' heads) in a population's template,
    without gradients under ``vmap``: each member's outputs of every head, bit for bit those
    of its own layer on its own input (``vmap``'s own rule for ``addmm`` adds the bias after
    the product, which at one row rounds otherwise)."""
    generator = torch.Generator().manual_seed(rows * 10 + heads)
    members, in_dim, out_dim = 4, 64, 16
    table = _table_rows(members, heads * (in_dim + 1) * out_dim, generator)
    weight = table[:, : heads * in_dim * out_dim].view(members, heads, in_dim, out_dim)
    bias = table[:, heads * in_dim * out_dim : heads * (in_dim + 1) * out_dim]
    bias = bias.view(members, heads, out_dim)
    template = _ForwardAll(MultiLinear(heads, in_dim, out_dim))
    assert batch_members_exactly(template) == 1
    alone = _ForwardAll(MultiLinear(heads, in_dim, out_dim))
    x = torch.randn(members, rows, in_dim, generator=generator)

    def heads_of(module: nn.Module, w: Tensor, b: Tensor, x: Tensor) -> Tensor:
        return torch.func.functional_call(module, {"layer.weight": w, "layer.bias": b}, (x,))

    with torch.no_grad():
        outputs = vmap(lambda w, b, x: heads_of(template, w, b, x))(weight, bias, x)
        for k in range(members):
            own = heads_of(alone, weight[k], bias[k], x[k].clone())
            assert torch.equal(outputs[k], own), k


class _ForwardAll(nn.Module):
    """A :class:`MultiLinear`'s :meth:`~MultiLinear.forward_all` as a module's forward."""

    def __init__(self, layer: MultiLinear) -> None:
        super().__init__()
        self.layer = layer

    def forward(self, x: Tensor) -> Tensor:
        return self.layer.forward_all(x)


def test_a_member_linear_layer_outside_vmap_is_the_plain_layer() -> None:
    """The population's linear layers called directly: ``F.linear``'s outputs and gradients."""
    torch.manual_seed(0)
    plain = MLP(6, [16, 8])
    batched = MLP(6, [16, 8])
    batched.load_state_dict(plain.state_dict())
    assert batch_members_exactly(batched) == 1
    _assert_same_outputs_and_gradients(plain, batched, torch.randn(32, 6))


@pytest.mark.parametrize("ensemble", [False, True])
def test_a_task_id_trunk_adds_the_tasks_weights_instead_of_multiplying_a_one_hot(
    ensemble: bool,
) -> None:
    """A trunk whose last inputs are a one-hot task ID (``task_inputs``: the TaskID model's
    actor and critic) computes, from the other inputs and the task, what the same layers
    compute on the concatenated one-hot, outputs and gradients to float rounding; the weights
    of tasks no sample has get exactly zero gradients."""
    torch.manual_seed(0)
    obs_dim, tasks, batch = 6, 5, 32
    task = torch.randint(0, 3, (batch,))  # tasks 3 and 4: no sample
    if ensemble:
        trunk: nn.Module = EnsembleMLP(2, obs_dim + tasks, [16, 8], task_inputs=tasks)
        plain: nn.Module = EnsembleMLP(2, obs_dim + tasks, [16, 8])
    else:
        trunk, plain = (
            MLP(obs_dim + tasks, [16, 8], task_inputs=tasks),
            MLP(obs_dim + tasks, [16, 8]),
        )
    plain.load_state_dict(trunk.state_dict())
    x = torch.randn(2, batch, obs_dim) if ensemble else torch.randn(batch, obs_dim)
    one_hot = torch.nn.functional.one_hot(task, tasks).float().expand(*x.shape[:-1], tasks)
    leaves = [x.clone().requires_grad_(), x.clone().requires_grad_()]
    out, want = trunk(leaves[0], task), plain(torch.cat([leaves[1], one_hot], dim=-1))
    torch.testing.assert_close(out, want, rtol=1e-6, atol=1e-6)
    upstream = torch.randn(out.shape)
    (out * upstream).sum().backward()
    (want * upstream).sum().backward()
    torch.testing.assert_close(leaves[0].grad, leaves[1].grad, rtol=1e-5, atol=1e-6)
    for (name, p), q in zip(trunk.named_parameters(), plain.parameters(), strict=True):
        assert p.grad is not None and q.grad is not None
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-5, atol=1e-6, msg=name)
    first = trunk[0].weight.grad  # MLP: [out, in]; EnsembleMLP: [E, in, out]
    unused = first[..., obs_dim + 3 :, :] if ensemble else first[:, obs_dim + 3 :]
    assert unused.numel() > 0 and torch.count_nonzero(unused) == 0


def test_task_rows_give_every_member_its_own_rows_and_gradients() -> None:
    """:func:`task_rows` under ``vmap``, its gradients by autograd through the vmapped pass
    (a population's update), gives each member bit for bit the rows and gradients of its own
    call; each member's tables are views of its row of a larger table, as in a population."""
    generator = torch.Generator().manual_seed(0)
    members, ensemble, tasks, width, batch = 4, 2, 7, 16, 64
    table = _table_rows(members, ensemble * (3 + tasks) * width, generator)
    weights = table[:, : ensemble * (3 + tasks) * width].view(members, ensemble, 3 + tasks, width)
    task = torch.randint(0, tasks, (members, batch), generator=generator)
    upstream = torch.randn(members, ensemble, batch, width, generator=generator)
    leaf = weights.detach().requires_grad_()
    rows = vmap(task_rows)(leaf[:, :, 3:], task)
    (through,) = torch.autograd.grad((rows * upstream).sum(), leaf)
    for k in range(members):
        own = weights[k].detach().clone().requires_grad_()
        alone = task_rows(own[:, 3:], task[k])
        assert torch.equal(rows[k], alone), k
        (own_grad,) = torch.autograd.grad((alone * upstream[k]).sum(), own)
        assert torch.equal(through[k], own_grad), k


@pytest.mark.parametrize("tasks", [ONE_HOT_MAX_TASKS, ONE_HOT_MAX_TASKS + 1])
def test_a_task_id_network_reads_the_one_hot_up_to_the_threshold_and_the_lookup_beyond(
    tasks: int,
) -> None:
    """TaskID actors and critics multiply the one-hot up to ``ONE_HOT_MAX_TASKS`` tasks and
    look up the task's weights beyond; the parameters are the same either way (a checkpoint
    of one loads into the other), and so are the actions and Q-values, to float rounding."""
    spec = ModelSpec("taskid", "single", (16, 16))
    torch.manual_seed(0)
    actor, critic = build_actor_critic(spec, 3, 2, tasks)
    assert actor.encoder.as_rows == (tasks > ONE_HOT_MAX_TASKS)
    expected_inputs = tasks if tasks > ONE_HOT_MAX_TASKS else 0
    assert actor.trunk.task_inputs == critic.trunk.task_inputs == expected_inputs
    with pytest.MonkeyPatch.context() as patch:  # the other path, on the same parameters
        patch.setattr(encoders, "ONE_HOT_MAX_TASKS", 0 if expected_inputs == 0 else 10**6)
        other_actor, other_critic = build_actor_critic(spec, 3, 2, tasks)
    assert other_actor.encoder.as_rows != actor.encoder.as_rows
    other_actor.load_state_dict(actor.state_dict())
    other_critic.load_state_dict(critic.state_dict())
    obs, action = torch.randn(64, 3), torch.rand(64, 2) * 2 - 1
    task = torch.randint(0, tasks, (64,))
    with torch.no_grad():
        torch.testing.assert_close(
            actor(obs, task, None), other_actor(obs, task, None), rtol=1e-5, atol=1e-6
        )
        q, other_q = critic(obs, action, task, None), other_critic(obs, action, task, None)
    torch.testing.assert_close(q, other_q, rtol=1e-5, atol=1e-6)
