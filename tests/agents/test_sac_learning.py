"""SAC must learn: on one 2-d quadratic task it clearly beats a uniformly random policy."""

from __future__ import annotations

import numpy as np
import torch

from tacrl.agents.sac import SAC
from tacrl.batch import Batch
from tacrl.config import RunConfig, SACConfig
from tacrl.envs import make_quadratic_benchmark
from tacrl.models import ModelSpec
from tacrl.runner import Runner

# Task seed 6 gives a 2-d task with curvature: a random walk drifts off the optimum and loses
# about 30% of the best return, so "beats random" is a real margin (task seed 0 is nearly flat).
TASK_SEED = 6


def _random_policy_return(episodes: int = 20) -> float:
    env = make_quadratic_benchmark(1, 2, TASK_SEED).tasks[0].make_env()
    rng = np.random.default_rng(0)
    returns = []
    for ep in range(episodes):
        env.reset(seed=ep)
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 2))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return float(np.mean(returns))


def test_sac_beats_random_policy_on_a_quadratic_task() -> None:
    cfg = RunConfig(method="finetuning", total_steps=3000, seed=0)
    cfg.benchmark.num_tasks, cfg.benchmark.dims, cfg.benchmark.task_seed = 1, 2, TASK_SEED
    cfg.eval.every, cfg.eval.episodes = 3000, 10
    result = Runner(cfg, progress=False).run()
    random_return = _random_policy_return()
    learned = result.summary["final_global_return"]
    # The best possible return is about 100; random gets about 68.
    assert random_return < 80.0
    assert learned > random_return + 15.0, (learned, random_return)


def test_update_reduces_critic_loss_on_a_fixed_batch() -> None:
    torch.manual_seed(0)
    agent = SAC(3, 2, ModelSpec("none", "single", (32, 32)), SACConfig(auto_entropy=True), 1)
    batch = Batch(
        obs=torch.randn(64, 3),
        action=torch.rand(64, 2) * 2 - 1,
        reward=torch.randn(64),
        next_obs=torch.randn(64, 3),
        terminated=torch.ones(64),  # no bootstrap: the target is the reward itself
    )
    first = agent.update(batch)["critic_loss"].item()
    for _ in range(200):
        last = agent.update(batch)["critic_loss"].item()
    assert last < 0.5 * first


def test_polyak_moves_target_by_tau() -> None:
    torch.manual_seed(0)
    cfg = SACConfig(tau=0.25, auto_entropy=False, max_grad_norm=0.0)
    agent = SAC(2, 1, ModelSpec("none", "single", (8,)), cfg, 1)
    before_target = [p.detach().clone() for p in agent.critic_target.parameters()]
    batch = Batch(
        torch.randn(8, 2), torch.zeros(8, 1), torch.ones(8), torch.randn(8, 2), torch.zeros(8)
    )
    agent.update(batch)
    for old, target, online in zip(
        before_target, agent.critic_target.parameters(), agent.critic.parameters(), strict=True
    ):
        assert torch.allclose(target, old + 0.25 * (online - old), atol=1e-6)


def test_fixed_alpha_stays_fixed_and_auto_alpha_moves() -> None:
    batch = Batch(
        torch.randn(16, 2), torch.zeros(16, 1), torch.ones(16), torch.randn(16, 2), torch.zeros(16)
    )
    fixed = SAC(2, 1, ModelSpec("none", "single", (8,)), SACConfig(auto_entropy=False), 1)
    tuned = SAC(2, 1, ModelSpec("none", "single", (8,)), SACConfig(auto_entropy=True), 1)
    fixed_before, tuned_before = fixed.log_alpha.item(), tuned.log_alpha.item()
    for _ in range(5):
        fixed.update(batch)
        tuned.update(batch)
    assert fixed.log_alpha.item() == fixed_before
    assert abs(tuned.log_alpha.item() - tuned_before) > 1e-4
