"""The batched torch Quadratic Optimization env against K gymnasium envs, step by step."""

from __future__ import annotations

import numpy as np
import torch

from tacrl.envs.quadratic import make_quadratic_benchmark, sample_quadratic_tasks
from tacrl.envs.quadratic_batched import BatchedQuadratic


def test_batched_env_matches_gymnasium_envs_step_by_step() -> None:
    members, dims, lengths = 5, 4, [10, 10, 7, 10, 13]
    tasks = [sample_quadratic_tasks(3, dims, seed) for seed in range(members)]
    envs = [
        make_quadratic_benchmark(3, dims, seed, episode_length=lengths[seed])
        .tasks[seed % 3]
        .make_env()
        for seed in range(members)
    ]
    batched = BatchedQuadratic(members, dims, lengths, torch.device("cpu"))
    for k, env in enumerate(envs):
        obs, _ = env.reset(seed=k)
        batched.start(k, tasks[k][k % 3], torch.as_tensor(obs))
    rng = np.random.default_rng(0)
    resets = 0
    for _ in range(60):
        actions = rng.uniform(-1.5, 1.5, (members, dims)).astype(np.float32)  # clipped
        obs, rewards, truncated = batched.step(torch.as_tensor(actions))
        for k, env in enumerate(envs):
            expected_obs, reward, terminated, trunc, _ = env.step(actions[k])
            assert np.array_equal(obs[k].numpy(), expected_obs)  # float32 states: exact
            assert abs(float(rewards[k]) - reward) <= 1e-12 * max(1.0, abs(reward))
            assert not terminated and trunc == bool(truncated[k])
            if trunc:
                start, _ = env.reset()
                batched.start(k, tasks[k][k % 3], torch.as_tensor(start))
                resets += 1
    assert resets >= 20  # every member went through several episodes
