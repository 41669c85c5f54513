"""Soft Actor-Critic (Haarnoja et al., 2018) over the models of :mod:`tacrl.models`.

``SAC.update`` is the whole algorithm, top to bottom: critic loss, actor loss, entropy
coefficient loss, gradient-norm clipping and the Polyak update of the target critic. The agent
knows nothing about tasks or buffers: it receives a :class:`~tacrl.batch.Batch` and reports
diagnostics as (unsynchronised) tensors, which the runner reads only when it logs.
"""

from __future__ import annotations

import copy
from typing import Any

import torch
from torch import Tensor, nn

from tacrl.batch import Batch
from tacrl.config import SACConfig
from tacrl.errors import DivergenceError
from tacrl.models.networks import ModelSpec, build_actor_critic


class SAC:
    """Twin-critic SAC with a tanh-Gaussian policy and optional automatic entropy tuning."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        model: ModelSpec,
        config: SACConfig,
        num_tasks: int,
        device: torch.device | str = "cpu",
    ) -> None:
        self.config = config
        self.model = model
        self.device = torch.device(device)
        self.actor, self.critic = build_actor_critic(model, obs_dim, act_dim, num_tasks)
        self.actor.to(self.device)
        self.critic.to(self.device)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        # The entropy coefficient is learned in log-space; a fixed alpha is the same tensor, frozen.
        self.log_alpha = torch.tensor(config.initial_alpha(), device=self.device).log()
        self.log_alpha.requires_grad_(bool(config.auto_entropy))
        self.target_entropy = (
            -float(act_dim) if config.target_entropy is None else float(config.target_entropy)
        )
        self._actor_params = list(self.actor.parameters())
        self._critic_params = list(self.critic.parameters())
        self._target_params = list(self.critic_target.parameters())
        trained = self._actor_params + self._critic_params
        if config.auto_entropy:
            trained.append(self.log_alpha)
        # One Adam over all trained parameters: a single fused kernel call per update.
        self.optimizer = torch.optim.Adam(
            trained, lr=config.lr, fused=self.device.type in ("cpu", "cuda")
        )

    @property
    def uses_task_id(self) -> bool:
        return self.model.needs_task_id

    @property
    def uses_history(self) -> bool:
        return self.model.needs_history

    @torch.no_grad()
    def act(
        self,
        obs: Tensor,
        task: Tensor | None = None,
        history: Tensor | None = None,
        deterministic: bool = False,
    ) -> Tensor:
        """Actions ``[N, A]`` in [-1, 1] for ``obs: [N, O]`` (plus task / window if used)."""
        return self.actor.act(obs, task, history, deterministic)

    def update(self, batch: Batch) -> dict[str, Tensor]:
        """One gradient step on critic, actor and entropy coefficient. Returns diagnostics.

        ``update_order`` (see :class:`~tacrl.config.SACConfig`) decides when the critic moves:

        - ``joint``: all three losses are computed from the same pre-update parameters and
          applied in one optimiser step (the original softlearning implementation). Their
          parameter sets are disjoint, so one backward pass over their sum gives each exactly
          its own gradient.
        - ``sequential``: the critic takes its step first and the actor loss is computed on the
          updated critic (the paper's code, Stable-Baselines3, CleanRL, SpinningUp).
        """
        cfg = self.config
        sequential = cfg.update_order == "sequential"
        alpha = self.log_alpha.detach().exp()

        # Critic: regress both Q-networks on the soft Bellman target of the target critic.
        with torch.no_grad():
            next_action, next_log_prob = self.actor.sample(
                batch.next_obs, batch.task, batch.next_history
            )
            next_q = self.critic_target(
                batch.next_obs, next_action, batch.task, batch.next_history
            ).amin(0)
            target_q = batch.reward + cfg.gamma * (1.0 - batch.terminated) * (
                next_q - alpha * next_log_prob
            )
        critic_context = self.critic.encoder(batch.task, batch.history)
        q = self.critic.q_values(batch.obs, batch.action, critic_context, batch.task)  # [2, B]
        critic_loss = 0.5 * (q - target_q).pow(2).mean(1).sum()
        culprits = {"q_values": q, "target_q": target_q, "critic_loss": critic_loss}
        if sequential:
            critic_grad_norm, _ = self._step(critic_loss, culprits, critic=True, actor=False)
            with torch.no_grad():  # the updated critic's context, for the actor loss below
                critic_context = self.critic.encoder(batch.task, batch.history)

        # Actor: maximise the critic's soft value. The critic is frozen here, so the actor loss
        # sends gradients only through the action (none wasted on, or leaked into, critic weights).
        action, log_prob = self.actor.sample(batch.obs, batch.task, batch.history)
        self.critic.requires_grad_(False)
        q_pi = self.critic.q_values(batch.obs, action, _detach(critic_context), batch.task).amin(0)
        self.critic.requires_grad_(True)
        actor_loss = (alpha * log_prob - q_pi).mean()
        loss = actor_loss if sequential else critic_loss + actor_loss

        # Entropy coefficient: move the policy entropy towards the target (default -|A|).
        if cfg.auto_entropy:
            alpha_loss = -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean()
            loss = loss + alpha_loss

        culprits.update(log_prob=log_prob, actor_loss=actor_loss)
        if sequential:
            _, actor_grad_norm = self._step(loss, culprits, critic=False, actor=True)
        else:
            critic_grad_norm, actor_grad_norm = self._step(loss, culprits, critic=True, actor=True)

        # Target critic: Polyak averaging, target <- target + tau * (critic - target).
        with torch.no_grad():
            torch._foreach_lerp_(self._target_params, self._critic_params, cfg.tau)

        diagnostics = {
            "critic_loss": critic_loss.detach(),
            "actor_loss": actor_loss.detach(),
            "alpha": alpha,
            "q_mean": q.detach().mean(),
            "q_std": q.detach().std(),
            "target_q_mean": target_q.mean(),
            "entropy": -log_prob.detach().mean(),
        }
        if cfg.auto_entropy:
            diagnostics["alpha_loss"] = alpha_loss.detach()
        if critic_grad_norm is not None:
            diagnostics["critic_grad_norm"] = critic_grad_norm
            diagnostics["actor_grad_norm"] = actor_grad_norm
        return diagnostics

    def _step(
        self, loss: Tensor, culprits: dict[str, Tensor], *, critic: bool, actor: bool
    ) -> tuple[Tensor | None, Tensor | None]:
        """Backpropagate ``loss``, clip the gradient norms of the networks it trains, check
        for divergence and take the optimiser step (parameters without a gradient are left
        alone by Adam). Returns the critic's and the actor's norms before clipping (None where
        not clipped)."""
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        critic_grad_norm = self._clip(self._critic_params) if critic else None
        actor_grad_norm = self._clip(self._actor_params) if actor else None
        # Divergence guard: refuse the step (parameters stay finite) and name the culprit.
        watched = [loss, *(n for n in (critic_grad_norm, actor_grad_norm) if n is not None)]
        if not bool(torch.isfinite(torch.stack(watched)).all()):
            raise DivergenceError(
                _first_nonfinite(
                    **culprits,
                    critic_gradient=critic_grad_norm,
                    actor_gradient=actor_grad_norm,
                    loss=loss,
                )
            )
        self.optimizer.step()
        return critic_grad_norm, actor_grad_norm

    def check_parameters(self) -> None:
        """Raise :class:`DivergenceError` if any network parameter is non-finite."""
        for name, module in (("actor", self.actor), ("critic", self.critic)):
            norms = torch._foreach_norm(list(module.parameters()))
            if not bool(torch.isfinite(torch.stack(norms)).all()):
                raise DivergenceError(f"{name} parameters")
        # A fixed alpha of 0 is log(alpha) = -inf by design; only a learned one can diverge.
        if self.config.auto_entropy and not bool(torch.isfinite(self.log_alpha)):
            raise DivergenceError("entropy coefficient")

    def _clip(self, params: Any) -> Tensor | None:
        """Clip the gradient norm to ``max_grad_norm`` (0 disables); returns the norm before."""
        max_norm = self.config.max_grad_norm
        if not max_norm:
            return None
        return nn.utils.clip_grad_norm_(params, max_norm, foreach=True)

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue training exactly (networks, optimisers, alpha)."""
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.optimizer.load_state_dict(state["optimizer"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])


def _detach(z: Tensor | None) -> Tensor | None:
    return None if z is None else z.detach()


def _first_nonfinite(**quantities: Tensor | None) -> str:
    """Name of the first quantity (in computation order) holding a non-finite value."""
    for name, value in quantities.items():
        if value is not None and not bool(torch.isfinite(value).all()):
            return name
    return "loss"
