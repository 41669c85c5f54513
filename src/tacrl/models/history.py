"""The history window seen by the RNN / transformer encoders.

One definition serves acting and training (pomdp-baselines' discipline): the context at step t of
an episode is computed from the ``h`` most recent tuples ending at t,

    tuple_i = (s_i, a_{i-1}, r_{i-1})     for i = t-h+1 .. t,

with the explicit dummies a_{-1} = 0 and r_{-1} = 0 at the first step of an episode and all-zero
tuples (left padding) for positions before the episode start. A window never crosses an episode
boundary. The window at t+1 (used for the target) is the window at t shifted by one step, with
``(s_{t+1}, a_t, r_t)`` appended: the reward of the transition itself is what lets the encoder infer
the (hidden) task.

``make_tuples`` defines the tuples. :class:`RollingHistory` applies it online while acting and
evaluating; :meth:`tacrl.buffers.ReplayStore.gather` applies it to stored rows, or on the CPU
builds the same bits in one call of a compiled kernel (``models/kernels/windows.cpp``; tested
against the torch ops). Tests check that acting and training give identical windows for every
step of an episode.
"""

from __future__ import annotations

import torch
from torch import Tensor


def tuple_dim(obs_dim: int, act_dim: int) -> int:
    """Width D of one history tuple (s, a_prev, r_prev)."""
    return obs_dim + act_dim + 1


def make_tuples(obs: Tensor, prev_action: Tensor, prev_reward: Tensor) -> Tensor:
    """``obs: [..., O]``, ``prev_action: [..., A]``, ``prev_reward: [...]`` to ``[..., D]``."""
    return torch.cat([obs, prev_action, prev_reward.unsqueeze(-1)], dim=-1)


class RollingHistory:
    """The current window of ``num_envs`` parallel episodes: ``window: [N, h, D]``.

    Slot ``h - 1`` holds the newest tuple; older slots are zero until the episode is long enough.
    """

    def __init__(
        self, num_envs: int, length: int, obs_dim: int, act_dim: int, device: torch.device
    ) -> None:
        self.length = length
        self.obs_dim = obs_dim
        self.act_dim = act_dim
        self.window = torch.zeros(num_envs, length, tuple_dim(obs_dim, act_dim), device=device)

    def start_episodes(self, env_ids: Tensor | slice, obs: Tensor) -> None:
        """Begin new episodes in ``env_ids`` from first observations ``obs: [n, O]``."""
        n = obs.shape[0]
        self.window[env_ids] = 0.0
        dummy_action = obs.new_zeros(n, self.act_dim)
        dummy_reward = obs.new_zeros(n)
        self.window[env_ids, -1] = make_tuples(obs, dummy_action, dummy_reward)

    def push(self, obs: Tensor, prev_action: Tensor, prev_reward: Tensor) -> None:
        """Append ``(s_{t+1}, a_t, r_t)`` for every env (``[N, O]``, ``[N, A]``, ``[N]``).

        The window changes in place. On the CPU it is shifted and written through numpy views
        of its memory: about 8 us a step against 17 for torch's roll, cat and indexed write
        (every step of a recurrent run acts on a window), with the same values: the tuple's
        fields are copied (and cast to float32) into their columns, as ``make_tuples``
        lays them out."""
        window = self.window
        inputs = (obs, prev_action, prev_reward)
        if window.is_cpu and all(t.is_cpu and not t.requires_grad for t in inputs):
            w = window.numpy()
            w[:, :-1] = w[:, 1:]  # numpy copies overlapping slices as if through a buffer
            o, a = self.obs_dim, self.obs_dim + self.act_dim
            w[:, -1, :o] = obs.numpy()
            w[:, -1, o:a] = prev_action.numpy()
            w[:, -1, a] = prev_reward.numpy()
        else:
            window = torch.roll(window, shifts=-1, dims=1)
            window[:, -1] = make_tuples(obs, prev_action, prev_reward)
            self.window = window
