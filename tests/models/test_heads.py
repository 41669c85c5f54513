"""Multi-head (MH) and task-agnostic multi-head (TAMH) output layers.

Every head is checked against a brute-force loop that applies one head to one sample at a time.
Head counts 4 and 64 exercise both evaluation paths of the stacked layers (all heads in one
GEMM, then pick; or gather each sample's weights), see ``layers.computes_all_heads``.
"""

from __future__ import annotations

import pytest
import torch

from tacrl.agents.sac import SAC
from tacrl.batch import Batch
from tacrl.config import SACConfig
from tacrl.models import ModelSpec, build_actor_critic, fused_gru, layers
from tacrl.models.heads import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    MultiActorHead,
    MultiCriticHead,
    TAMHActorHead,
    TAMHCriticHead,
)
from tacrl.models.layers import MultiLinear, computes_all_heads
from tacrl.models.networks import activate_task_heads

H, A, E, B = 8, 3, 2, 40
HEAD_COUNTS = [4, 64]


def test_head_counts_cover_both_paths() -> None:
    assert computes_all_heads(min(HEAD_COUNTS)) and not computes_all_heads(max(HEAD_COUNTS))


def _tasks(num_heads: int, gen: torch.Generator, present: list[int] | None = None) -> torch.Tensor:
    choices = torch.tensor(present if present is not None else list(range(num_heads)))
    return choices[torch.randint(len(choices), (B,), generator=gen)]


# --- MH ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("num_heads", HEAD_COUNTS)
def test_multi_actor_head_applies_the_task_head_alone(num_heads: int) -> None:
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    head = MultiActorHead(H, A, num_heads)
    x, task = torch.randn(B, H, generator=gen), _tasks(num_heads, gen)
    mean, log_std = head(x, task)
    assert mean.shape == log_std.shape == (B, A)
    w, b = head.linear.weight, head.linear.bias  # [K, H, 2A], [K, 2A]
    for i in range(B):
        expected = x[i] @ w[task[i]] + b[task[i]]
        torch.testing.assert_close(torch.cat([mean[i], log_std[i]]), expected)


@pytest.mark.parametrize("num_heads", HEAD_COUNTS)
def test_multi_critic_head_applies_the_task_head_alone(num_heads: int) -> None:
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    head = MultiCriticHead(E, H, num_heads)
    x, task = torch.randn(E, B, H, generator=gen), _tasks(num_heads, gen)
    q = head(x, task)
    assert q.shape == (E, B)
    w, b = head.linear.weight, head.linear.bias  # [E, K, H], [E, K]
    for e in range(E):
        for i in range(B):
            torch.testing.assert_close(q[e, i], x[e, i] @ w[e, task[i]] + b[e, task[i]])


def test_different_tasks_get_different_outputs() -> None:
    torch.manual_seed(0)
    actor, critic = MultiActorHead(H, A, 4), MultiCriticHead(E, H, 4)
    x = torch.randn(1, H).expand(4, H)
    task = torch.arange(4)
    mean, _ = actor(x, task)
    q = critic(x.unsqueeze(0).expand(E, -1, -1), task)
    for j in range(1, 4):
        assert not torch.allclose(mean[0], mean[j])
        assert not torch.allclose(q[:, 0], q[:, j])


def test_multi_heads_need_the_task_id() -> None:
    assert MultiActorHead.needs_task_id and MultiCriticHead.needs_task_id
    assert not TAMHActorHead.needs_task_id and not TAMHCriticHead.needs_task_id
    with pytest.raises(ValueError, match="task ID"):
        MultiActorHead(H, A, 2)(torch.randn(3, H), None)


@pytest.mark.parametrize("num_heads", HEAD_COUNTS)
def test_gradients_reach_only_the_heads_of_present_tasks(num_heads: int) -> None:
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(2)
    present = [0, 2, num_heads - 1]
    task = _tasks(num_heads, gen, present)
    actor, critic = MultiActorHead(H, A, num_heads), MultiCriticHead(E, H, num_heads)
    mean, log_std = actor(torch.randn(B, H, generator=gen), task)
    q = critic(torch.randn(E, B, H, generator=gen), task)
    (mean.pow(2).sum() + log_std.sum() + q.pow(2).sum()).backward()
    for k in range(num_heads):
        grads = [
            actor.linear.weight.grad[k],
            actor.linear.bias.grad[k],
            critic.linear.weight.grad[:, k],
            critic.linear.bias.grad[:, k],
        ]
        for grad in grads:
            if k in present:
                assert grad.abs().sum() > 0, k
            else:
                assert torch.count_nonzero(grad) == 0, k  # exactly zero, not just small


def _task_batch(task_id: int, obs_dim: int, act_dim: int, gen: torch.Generator) -> Batch:
    n = 32
    return Batch(
        obs=torch.randn(n, obs_dim, generator=gen),
        action=torch.rand(n, act_dim, generator=gen) * 2 - 1,
        reward=torch.randn(n, generator=gen),
        next_obs=torch.randn(n, obs_dim, generator=gen),
        terminated=torch.zeros(n),
        task=torch.full((n,), task_id, dtype=torch.long),
    )


def _heads(agent: SAC) -> dict[str, torch.Tensor]:
    return {
        "actor_w": agent.actor.head.linear.weight,
        "actor_b": agent.actor.head.linear.bias,
        "critic_w": agent.critic.head.linear.weight,
        "critic_b": agent.critic.head.linear.bias,
        "target_w": agent.critic_target.head.linear.weight,
        "target_b": agent.critic_target.head.linear.bias,
    }


def _slice(name: str, tensor: torch.Tensor, k: int) -> torch.Tensor:
    return tensor[k] if name.startswith("actor") else tensor[:, k]


def test_sac_updates_on_one_task_leave_other_heads_exactly_unchanged() -> None:
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(3)
    cfg = SACConfig(auto_entropy=True, max_grad_norm=10.0)
    agent = SAC(3, 2, ModelSpec("none", "multi", (16, 16)), cfg, num_tasks=3)
    assert agent.uses_task_id
    before = {name: t.detach().clone() for name, t in _heads(agent).items()}
    for _ in range(5):
        agent.update(_task_batch(0, 3, 2, gen))
    after = _heads(agent)
    for name in before:
        assert not torch.equal(_slice(name, before[name], 0), _slice(name, after[name], 0)), name
        for k in (1, 2):
            assert torch.equal(_slice(name, before[name], k), _slice(name, after[name], k)), name
    # ... and the unused heads' Adam moments are exactly zero: no stale state at first use.
    layout, table = agent.layout, agent.table
    for name, per_head in (("actor.head.linear.weight", 0), ("critic.head.linear.weight", 1)):
        for moment in (table.adam_m, table.adam_v):
            values = layout.views(moment[agent.row], [name])[name]
            unused = values[1:] if per_head == 0 else values[:, 1:]
            assert torch.count_nonzero(unused) == 0


def test_activation_reinitialises_a_new_head_once_and_syncs_the_target() -> None:
    torch.manual_seed(0)
    actor, critic = build_actor_critic(ModelSpec("none", "multi", (8,)), 3, 2, num_tasks=3)
    target = build_actor_critic(ModelSpec("none", "multi", (8,)), 3, 2, num_tasks=3)[1]
    target.load_state_dict(critic.state_dict())
    w_before = actor.head.linear.weight.detach().clone()
    q_before = critic.head.linear.weight.detach().clone()

    assert activate_task_heads(actor, critic, target, 1, torch.Generator().manual_seed(0))
    assert not torch.equal(actor.head.linear.weight[1], w_before[1])
    assert torch.equal(actor.head.linear.weight[[0, 2]], w_before[[0, 2]])
    assert not torch.equal(critic.head.linear.weight[:, 1], q_before[:, 1])
    assert torch.equal(target.head.linear.weight[:, 1], critic.head.linear.weight[:, 1])
    assert torch.equal(target.head.linear.bias[:, 1], critic.head.linear.bias[:, 1])
    assert actor.head.active.tolist() == [False, True, False]
    assert target.head.active.tolist() == [False, True, False]

    # A second appearance of the same task changes nothing.
    w_active = actor.head.linear.weight.detach().clone()
    assert not activate_task_heads(actor, critic, target, 1)
    assert torch.equal(actor.head.linear.weight, w_active)
    with pytest.raises(ValueError, match="out of range"):
        actor.head.activate(3)
    # Single heads have nothing to spawn.
    single_actor, single_critic = build_actor_critic(ModelSpec("none", "single", (8,)), 3, 2, 3)
    assert not activate_task_heads(single_actor, single_critic, single_critic, 0)


def test_reinitialised_head_uses_the_linear_init_range() -> None:
    head = MultiActorHead(16, A, 2)
    with torch.no_grad():
        head.linear.weight.fill_(5.0)
    head.activate(0)
    assert head.linear.weight[0].abs().max() <= 1 / 16**0.5
    assert torch.all(head.linear.weight[1] == 5.0)


# --- TAMH --------------------------------------------------------------------------------------


@torch.no_grad()
def _brute_force_tamh_actor(
    head: TAMHActorHead, x: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
    w, b = head.linear.weight, head.linear.bias
    means, log_stds, chosen = [], [], []
    for i in range(x.shape[0]):
        best, best_entropy = 0, float("inf")
        for k in range(head.num_heads):
            log_std = (x[i] @ w[k] + b[k])[A:]
            entropy = float(log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).sum())
            if entropy < best_entropy:
                best, best_entropy = k, entropy
        out = x[i] @ w[best] + b[best]
        means.append(out[:A])
        log_stds.append(out[A:])
        chosen.append(best)
    return torch.stack(means), torch.stack(log_stds), chosen


@pytest.mark.parametrize("num_heads", HEAD_COUNTS)
def test_tamh_actor_picks_the_lowest_entropy_head_per_sample(num_heads: int) -> None:
    torch.manual_seed(0)
    head = TAMHActorHead(H, A, num_heads)
    x = torch.randn(B, H)
    mean, log_std = head(x, None)
    ref_mean, ref_log_std, chosen = _brute_force_tamh_actor(head, x)
    torch.testing.assert_close(mean, ref_mean)
    torch.testing.assert_close(log_std, ref_log_std)
    assert len(set(chosen)) > 1  # a per-sample choice, not one head for the batch


def test_tamh_actor_of_many_heads_has_the_gradients_of_the_all_heads_product() -> None:
    """Beyond :func:`computes_all_heads` the actor gathers the chosen heads: the gradient is
    that of every head's output picked per sample, and no unchosen head gets any."""
    torch.manual_seed(0)
    head = TAMHActorHead(H, A, 64)
    x = torch.randn(B, H, requires_grad=True)
    mean, log_std = head(x, None)
    (mean.sin().sum() + log_std.cos().sum()).backward()
    fast = head.linear.weight.grad.clone(), x.grad.clone()
    head.linear.weight.grad, x.grad = None, None
    every = head.linear.forward_all(x)  # [B, K, 2A]
    chosen = TAMHActorHead.choose(every[..., A:])
    picked = every[torch.arange(B), chosen]
    (picked[:, :A].sin().sum() + picked[:, A:].cos().sum()).backward()
    torch.testing.assert_close(fast[0], head.linear.weight.grad)
    torch.testing.assert_close(fast[1], x.grad)
    unchosen = torch.ones(64, dtype=torch.bool)
    unchosen[chosen] = False
    assert unchosen.any() and torch.count_nonzero(fast[0][unchosen]) == 0


def test_tamh_actor_prefers_confident_heads_on_crafted_weights() -> None:
    # Features are one-hot over K = H heads; head k's log-std is -3 when feature k is on and 0
    # otherwise, and every mean is k. So sample j must be served by head j (the reference's
    # argmax of the mean log-std would pick a head with log-std 0 instead).
    k = H
    head = TAMHActorHead(H, A, k)
    with torch.no_grad():
        head.linear.weight.zero_()
        head.linear.bias.zero_()
        for j in range(k):
            head.linear.weight[j, j, A:] = -3.0
            head.linear.bias[j, :A] = float(j)
    x = torch.eye(H)[torch.tensor([3, 0, 7, 3, 5])]
    mean, log_std = head(x, None)
    assert mean[:, 0].tolist() == [3.0, 0.0, 7.0, 3.0, 5.0]
    assert torch.all(log_std == -3.0)
    # Gradients reach the chosen heads only.
    (mean.sum() + log_std.sum()).backward()
    used = {0, 3, 5, 7}
    for j in range(k):
        assert (head.linear.bias.grad[j].abs().sum() > 0) == (j in used), j


def test_tamh_actor_ranks_on_the_executed_clamped_log_std() -> None:
    head = TAMHActorHead(1, 1, 2)
    with torch.no_grad():
        head.linear.weight.zero_()
        head.linear.bias.copy_(torch.tensor([[0.0, -25.0], [1.0, -30.0]]))
    # Both clamp to LOG_STD_MIN: equal executed entropy, the tie goes to the first head (the raw
    # log-std would pick head 1).
    mean, _ = head(torch.zeros(1, 1), None)
    assert mean.item() == 0.0


@pytest.mark.parametrize("num_heads", HEAD_COUNTS)
def test_tamh_critic_takes_the_most_optimistic_head_per_sample_and_member(num_heads: int) -> None:
    torch.manual_seed(0)
    head = TAMHCriticHead(E, H, num_heads)
    x = torch.randn(E, B, H)
    q = head(x, None)
    w, b = head.linear.weight, head.linear.bias
    chosen = set()
    for e in range(E):
        for i in range(B):
            values = torch.stack([x[e, i] @ w[e, k] + b[e, k] for k in range(num_heads)])
            torch.testing.assert_close(q[e, i], values.max())
            chosen.add(int(values.argmax()))
    assert len(chosen) > 1


def test_tamh_critic_gradient_goes_to_the_arg_max_head_only() -> None:
    head = TAMHCriticHead(1, 2, 3)
    with torch.no_grad():
        head.linear.weight.copy_(torch.tensor([[[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]]]))
        head.linear.bias.zero_()
    q = head(torch.tensor([[[2.0, 1.0], [0.0, 3.0]]]), None)  # sample 0: head 0, sample 1: head 1
    assert q.tolist() == [[2.0, 3.0]]
    q.sum().backward()
    assert head.linear.bias.grad.tolist() == [[1.0, 1.0, 0.0]]


def test_tamh_sac_update_runs_without_task_ids() -> None:
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(4)
    agent = SAC(3, 2, ModelSpec("none", "tamh", (16,)), SACConfig(auto_entropy=True), 4)
    assert not agent.uses_task_id
    batch = _task_batch(0, 3, 2, gen)
    batch.task = None
    before = [p.detach().clone() for p in agent.actor.parameters()]
    agent.update(batch)
    assert any(not torch.equal(a, p) for a, p in zip(before, agent.actor.parameters(), strict=True))
    action = agent.act(batch.obs, deterministic=True)
    assert action.shape == (32, 2) and bool(torch.all(action.abs() <= 1))


def test_head_count_defaults_to_the_task_count() -> None:
    actor, critic = build_actor_critic(ModelSpec("none", "tamh", (8,)), 3, 2, num_tasks=5)
    assert actor.head.num_heads == critic.head.num_heads == 5
    actor, _ = build_actor_critic(ModelSpec("none", "tamh", (8,), num_heads=2), 3, 2, 5)
    assert actor.head.num_heads == 2
    with pytest.raises(ValueError, match="one head per task"):
        build_actor_critic(ModelSpec("none", "multi", (8,), num_heads=2), 3, 2, 5)
    with pytest.raises(ValueError, match="unknown head"):
        build_actor_critic(ModelSpec("none", "hydra", (8,)), 3, 2, 5)


# --- the gathered heads' kernel ----------------------------------------------------------------

needs_kernel = pytest.mark.skipif(
    not fused_gru.available()[0], reason="the compiled kernels do not build here"
)


@needs_kernel
def test_the_gathered_heads_kernel_equals_the_torch_ops_and_leaves_unpicked_heads_at_zero(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The kernel against the torch ops it replaces where it does not build."""
    gen = torch.Generator().manual_seed(0)
    layer = MultiLinear(64, H, 2 * A)
    x = torch.randn(B, H, generator=gen, requires_grad=True)
    index = _tasks(64, gen, present=[0, 5, 63])
    assert layers.kernel_applies(x)
    y = layer.forward_gathered(x, index)
    with monkeypatch.context() as patched:
        patched.setattr(layers, "kernel_applies", lambda x: False)
        expected = layer.forward_gathered(x, index)
    torch.testing.assert_close(y, expected)
    g = torch.randn(y.shape, generator=gen)
    got = torch.autograd.grad(y, [x, layer.weight, layer.bias], g)
    want = torch.autograd.grad(expected, [x, layer.weight, layer.bias], g)
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b)
    unpicked = [h for h in range(64) if h not in (0, 5, 63)]
    assert torch.count_nonzero(got[1][unpicked]) == torch.count_nonzero(got[2][unpicked]) == 0


@needs_kernel
def test_the_gathered_heads_kernel_gives_each_weight_set_its_own_numbers() -> None:
    """M weight sets in one call (a population's members, each a strided row of a table) give
    bit for bit what each gives alone: a member's numbers do not depend on the others."""
    gen = torch.Generator().manual_seed(1)
    M, heads, out = 3, 40, 2 * A
    table = torch.randn(M, heads * H * out + heads * out + 7, generator=gen)  # padded rows
    weight = table[:, : heads * H * out].view(M, heads, H, out).requires_grad_()
    bias = table[:, heads * H * out : heads * H * out + heads * out].view(M, heads, out)
    x = torch.randn(M, B, H, generator=gen, requires_grad=True)
    index = torch.randint(heads, (M, B), generator=gen)
    kernel = fused_gru._kernel().gathered_linear
    together = kernel(x, weight, bias, index)
    grads = torch.autograd.grad(together.sum(), [x, weight])
    for m in range(M):
        alone = kernel(x[m : m + 1], weight[m : m + 1], bias[m : m + 1], index[m : m + 1])
        assert torch.equal(alone[0], together[m])
        alone_grads = torch.autograd.grad(alone.sum(), [x, weight])
        assert torch.equal(alone_grads[0][m], grads[0][m])
        assert torch.equal(alone_grads[1][m], grads[1][m])


@needs_kernel
def test_the_gathered_heads_kernel_refuses_an_index_out_of_range() -> None:
    layer = MultiLinear(40, H, 2 * A)
    with pytest.raises(RuntimeError, match="index 40 out of range"):
        layer.forward_gathered(torch.randn(2, H), torch.tensor([0, 40]))
