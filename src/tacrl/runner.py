"""The training loop: one loop for continual and multi-task runs.

Per environment step: if the scenario starts a new task at this step, the running episode (if
any) is cut and the strategy is told, exactly once per switch (:meth:`Runner._switch_task`);
then the agent acts (uniformly random during warm-up), the strategy stores the transition and,
after the burn-in, draws a batch for one SAC update. Every ``eval.every`` steps the evaluator runs
deterministic episodes on every task; results go to the run directory (see :mod:`tacrl.io`).

Reliability: every ``checkpoint_every`` steps, and when SIGTERM/SIGINT arrives, the whole run
state is checkpointed (networks, optimiser, buffers, every RNG, the scenario position and the
running episode). ``Runner(..., resume=True)`` continues from it and produces exactly the metrics
of an uninterrupted run: the running episode is restored by resetting its env from the saved RNG
state and replaying the episode's actions, which works for any deterministic env without
serialising env internals. A non-finite loss, Q-value or parameter stops the run with status
``diverged``; any other exception during training stops it with status ``failed``, its error
and traceback in ``summary.json``. In both cases the last good checkpoint is kept.
"""

from __future__ import annotations

import random
import shutil
import signal
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from tqdm.auto import tqdm

from tacrl import __version__
from tacrl.agents.sac import SAC, Padding
from tacrl.allocator import keep_freed_memory
from tacrl.batch import Batch
from tacrl.buffers import ReplayDraws, Transition
from tacrl.checkpoint import CHECKPOINT_NAME, load_checkpoint, save_checkpoint
from tacrl.config import RunConfig
from tacrl.diagnostics import TrainingDiagnostics, parameter_counts, summarise_training
from tacrl.envs.base import Benchmark, env_rng_state, set_env_rng_state
from tacrl.envs.factory import make_benchmark
from tacrl.errors import CheckpointError, ConfigError, DivergenceError, RunDirectoryError
from tacrl.evaluation import Evaluator, aggregate
from tacrl.health import training_health
from tacrl.io import atomic_write_text, prepare_run_dir, write_csv, write_json
from tacrl.loggers import Loggers, check_loggers
from tacrl.models.history import RollingHistory
from tacrl.models.networks import ModelSpec
from tacrl.plotting import plot_run
from tacrl.registry import resolve
from tacrl.scenarios import make_scenario
from tacrl.strategies import STRATEGIES

# Config fields that may differ between a checkpoint and the run resuming it: they do not change
# what is computed on CPU.
RESUMABLE_CHANGES = ("device", "torch_threads", "checkpoint_every", "loggers")
SNAPSHOT_DIR = "snapshots"


@dataclass
class _Episode:
    """The running training episode (``start_rng``: env RNG state before its reset, or None
    when the reset was the env's first, seeded one)."""

    task: int
    index: int
    obs: torch.Tensor
    prev_action: torch.Tensor
    start_rng: dict[str, Any] | None
    step: int = 0
    ret: float = 0.0
    prev_reward: float = 0.0
    max_state_norm: float = 0.0  # largest L2 norm of an observation so far (health signal)
    actions: list[torch.Tensor] = field(default_factory=list)


ActRequest = tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]
"""What an agent acts on: ``(obs [1, O], task [1] or None, window [1, h, D] or None)``."""


EnvOutcome = tuple[np.ndarray, float, bool, bool]
"""``(next_obs, reward, terminated, truncated)`` of one env step."""


@dataclass
class RunResult:
    """What a run returns (and writes to ``summary.json``)."""

    summary: dict[str, Any]
    metrics: pd.DataFrame
    train: pd.DataFrame = field(default_factory=pd.DataFrame)


def select_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device: 'cuda' was asked for but no CUDA device is available")
    return torch.device(name)


class Runner:
    """Builds everything a run needs from its config, then trains with :meth:`run`."""

    def __init__(
        self,
        config: RunConfig,
        out_dir: str | Path | None = None,
        *,
        overwrite: bool = False,
        resume: bool = False,
        progress: bool = True,
        benchmark: Benchmark | None = None,
        pad_to: Padding | None = None,
    ) -> None:
        self.config = cfg = resolve(config)
        self.pad_to = pad_to  # set by a population of mixed widths or history lengths
        check_loggers(cfg.loggers)  # a missing package is refused before anything is written
        self.device = select_device(cfg.device)
        self.benchmark = benchmark if benchmark is not None else make_benchmark(cfg.benchmark)
        if resume:
            if out_dir is None or not (Path(out_dir) / "config.yaml").is_file():
                raise RunDirectoryError(f"resume: {out_dir} is not a tacrl run directory")
            self.out_dir: Path | None = Path(out_dir)
        else:
            self.out_dir = None if out_dir is None else prepare_run_dir(Path(out_dir), overwrite)
        self.progress = progress
        if cfg.torch_threads:
            torch.set_num_threads(cfg.torch_threads)
        keep_freed_memory()  # before training allocates: freed blocks stay in the process

        # Independent streams for every source of randomness, all derived from the run seed.
        torch_seed, action_seed, env_seed, eval_seed, sample_seed, policy_seed = (
            int(s) for s in np.random.SeedSequence(cfg.seed).generate_state(6)
        )
        # The global RNG only initialises the networks (and seeds the dropout of the training
        # diagnostics' per-sample gradients); every draw during training (transformer dropout
        # too) comes from the run's own generators, so that the run computes
        # the same numbers alone and as a member of a population.
        torch.manual_seed(torch_seed)
        random.seed(torch_seed)
        self.action_rng = np.random.default_rng(action_seed)
        self.env_seed = env_seed
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(sample_seed)
        self.policy_generator = torch.Generator(device=self.device)
        self.policy_generator.manual_seed(policy_seed)

        bench = self.benchmark
        self.model_spec = ModelSpec.from_config(cfg.model)
        self.scenario = make_scenario(cfg.strategy.name, bench, cfg.total_steps)
        self.strategy = STRATEGIES[cfg.strategy.name](
            cfg.strategy,
            self._make_agent,
            bench.num_tasks,
            bench.obs_dim,
            bench.act_dim,
            self.device,
            self.generator,
        )
        self.evaluator = Evaluator(bench, cfg.eval.episodes, eval_seed, self.device)
        self.train_envs: dict[int, Any] = {}
        self.history = (
            RollingHistory(1, cfg.model.history_length, bench.obs_dim, bench.act_dim, self.device)
            if self.strategy.agent.uses_history
            else None
        )

        # Loop state (all of it is in the checkpoint).
        self.step = 0
        self.episodes_started = 0
        self.episode: _Episode | None = None
        self.live_task = 0  # the task of the latest training step ("current" in evaluations)
        self.agent_step = 0  # steps since the training agent started (warm-up, burn-in)
        self.pending_action = torch.zeros(bench.act_dim, device=self.device)
        self.task_switches: list[int] = []  # steps at which the strategy was told of a switch
        self.metrics_rows: list[dict[str, Any]] = []
        self.train_rows: list[dict[str, Any]] = []
        self.episode_rows: list[dict[str, Any]] = []
        own_counts = parameter_counts(
            self.model_spec, bench.obs_dim, bench.act_dim, bench.num_tasks
        )
        self.diagnostics = TrainingDiagnostics(cfg.diagnostics_every, own_counts)
        self._stop_signal: int | None = None

        if self.out_dir is not None and cfg.checkpoint_every:
            self._check_disk_space()
        self.loggers = Loggers(cfg.loggers, self.out_dir, cfg.to_dict())
        if resume and self.out_dir is not None and (self.out_dir / CHECKPOINT_NAME).is_file():
            self._restore(load_checkpoint(self.out_dir / CHECKPOINT_NAME))

    def _make_agent(self) -> SAC:
        bench = self.benchmark
        return SAC(
            bench.obs_dim,
            bench.act_dim,
            self.model_spec,
            self.config.sac,
            bench.num_tasks,
            self.device,
            self.policy_generator,
            self.pad_to,
        )

    # --- the loop ----------------------------------------------------------------------------

    def run(self, on_steps: Callable[[int], None] | None = None) -> RunResult:
        """Train until ``total_steps``; write and return the results.

        Raises :class:`DivergenceError` (after writing the outputs, with status ``diverged``)
        if training becomes non-finite; any other exception is re-raised after the outputs are
        written with status ``failed`` (:meth:`crash`). On SIGTERM/SIGINT it checkpoints and
        returns with status ``interrupted``. ``on_steps(n)`` is told of every ``n`` steps done
        (a sweep's progress).
        """
        cfg = self.config
        self.write_start()
        previous_handlers = self._install_signal_handlers()
        started = time.perf_counter()
        start_step = self.step
        bar = tqdm(
            total=cfg.total_steps,
            initial=self.step,
            disable=not self.progress,
            unit="step",
            dynamic_ncols=True,
        )
        try:
            while self.step < cfg.total_steps:
                self.train_step()
                interrupted = self.end_step(self._stop_signal is not None)
                bar.update(1)
                if on_steps is not None:
                    on_steps(1)
                if self.metrics_rows and self.metrics_rows[-1]["step"] == self.step:
                    bar.set_postfix(global_return=f"{self.metrics_rows[-1]['global_return']:.1f}")
                if interrupted:
                    return self.stop("interrupted", time.perf_counter() - started, start_step)
        except DivergenceError as exc:
            self.fail(exc, time.perf_counter() - started, start_step)
            raise
        except Exception as exc:
            self.crash(exc, time.perf_counter() - started, start_step)
            raise
        finally:
            bar.close()
            restore_handlers(previous_handlers)
        return self.finish(time.perf_counter() - started, start_step)

    def train_step(self) -> None:
        """One environment step and (after the burn-in) one update, as the phases below that a
        population (:mod:`tacrl.population`) runs for many runs at once."""
        request = self.begin_step()
        action = self.pending_action
        if request is not None:
            obs, task, window = request
            action = self.strategy.agent.act(obs, task, window)[0]
        self.finish_step(action)
        batch = self.training_batch()
        if batch is not None:
            agent = self.strategy.agent
            self.record_update(agent.update(batch, diagnostics=self.logs_update()))

    # --- the phases of a training step (called in this order) --------------------------------

    def begin_step(self) -> ActRequest | None:
        """Switch task if the scenario says so, start an episode if none runs, and say what the
        agent must act on: ``(obs [1, O], task [1] or None, window [1, h, D] or None)``, or None
        during the warm-up, when :attr:`pending_action` already holds a uniform random action."""
        step = self.step
        new_task = self.scenario.switch_at(step)
        if new_task is not None:
            self._switch_task(new_task, step)
        episode = self.episode
        if episode is None:
            episode = self._start_episode(
                self.scenario.task_for_new_episode(step, self.episodes_started)
            )
        self.live_task = episode.task
        agent = self.strategy.agent
        self.agent_step = step - self.strategy.agent_started_at
        if self.agent_step < self.config.sac.warmup_steps:
            self.pending_action = torch.as_tensor(
                self.action_rng.uniform(-1.0, 1.0, self.benchmark.act_dim),
                dtype=torch.float32,
                device=self.device,
            )
            return None
        task_t = torch.tensor([episode.task], device=self.device) if agent.uses_task_id else None
        window = None if self.history is None else self.history.window
        return episode.obs.unsqueeze(0), task_t, window

    def finish_step(self, action: torch.Tensor, outcome: EnvOutcome | None = None) -> None:
        """Execute ``action`` ([A]) in the running episode and store the transition.

        ``outcome``: what the env returned, when the caller stepped it (a population's batched
        env, :mod:`tacrl.envs.quadratic_batched`); by default the run's env is stepped here."""
        device, step = self.device, self.step
        episode = self.episode
        assert episode is not None
        if outcome is None:
            next_obs, reward, terminated, truncated, _ = self.train_envs[episode.task].step(
                action.cpu().numpy()
            )
        else:
            next_obs, reward, terminated, truncated = outcome
        next_obs_t = torch.as_tensor(next_obs, dtype=torch.float32, device=device)
        episode.max_state_norm = max(episode.max_state_norm, float(np.linalg.norm(next_obs)))
        reward = float(reward)
        self.strategy.store(
            Transition(
                obs=episode.obs,
                action=action,
                reward=reward,
                next_obs=next_obs_t,
                terminated=bool(terminated),
                task=episode.task if self.strategy.receives_task else None,
                episode=episode.index,
                step=episode.step,
                prev_action=episode.prev_action,
                prev_reward=episode.prev_reward,
            )
        )
        if self.history is not None:
            reward_t = torch.tensor([reward], device=device)
            self.history.push(next_obs_t.unsqueeze(0), action.unsqueeze(0), reward_t)
        episode.actions.append(action)
        episode.ret += reward
        episode.step += 1
        episode.prev_action, episode.prev_reward = action, reward
        episode.obs = next_obs_t
        if terminated or truncated:
            self.episode_rows.append(_episode_row(episode, step + 1, cut_by_task_switch=False))
            self.episode = None

    def training_batch(self, collect: bool = True) -> Batch | None:
        """The batch of this step's update, or None before the burn-in has passed.
        ``collect=False``: :meth:`record_update` will be given the update's movement (see
        :meth:`~tacrl.diagnostics.TrainingDiagnostics.before_update`)."""
        draws = self.training_draws(collect)
        return None if draws is None else draws.batch()

    def training_draws(self, collect: bool = True) -> ReplayDraws | None:
        """The rows of this step's update, not yet gathered (a population gathers all its
        members' at once), or None before the burn-in has passed; as :meth:`training_batch`."""
        if self.agent_step < self.config.sac.burnin_steps:
            return None
        draws = self.strategy.draw_rows(self.config.sac.batch_size)
        self.diagnostics.before_update(self.strategy.agent, draws, self.step + 1, collect)
        return draws

    def logs_update(self) -> bool:
        """Whether :meth:`record_update` writes this step's row (every ``log_every`` steps and
        at the diagnostics steps): a single run computes an update's diagnostics only then."""
        step, every = self.step + 1, self.diagnostics.every
        return step % self.config.log_every == 0 or bool(every and step % every == 0)

    def record_update(
        self, diagnostics: dict[str, torch.Tensor], moved: torch.Tensor | None = None
    ) -> None:
        """Log an update's diagnostics every ``log_every`` steps (and check the parameters),
        with the gradient-conflict and parameter-entropy columns every ``diagnostics_every``
        (``moved``: see :meth:`training_batch`)."""
        extra = self.diagnostics.after_update(self.strategy.agent, moved)
        if (self.step + 1) % self.config.log_every == 0 or extra:
            self.strategy.agent.check_parameters()
            values = {**diagnostics, **extra}
            self.train_rows.append(
                {"step": self.step + 1, **{k: float(v) for k, v in values.items()}}
            )
            self.loggers.log("train", self.train_rows[-1])

    def end_step(self, stop_requested: bool) -> bool:
        """Count the step; evaluate and checkpoint when due. With ``stop_requested`` (a
        signal), checkpoint and return True: the caller stops with status ``interrupted``."""
        cfg = self.config
        self.step += 1
        if self.step % cfg.eval.every == 0 or self.step == cfg.total_steps:
            self._evaluate()
        if cfg.snapshot_every and (
            self.step % cfg.snapshot_every == 0 or self.step == cfg.total_steps
        ):
            self._save_snapshot()
        if self.step < cfg.total_steps and self.out_dir is not None:
            if stop_requested:
                self._save_checkpoint()
                return True
            if cfg.checkpoint_every and self.step % cfg.checkpoint_every == 0:
                self._save_checkpoint()
        return False

    def fail(self, exc: DivergenceError, elapsed: float, start_step: int) -> RunResult:
        """Stop with status ``diverged``: name the quantity and the step, write the outputs."""
        exc.step = self.step
        exc.args = (f"diverged: {exc.quantity} became non-finite at step {self.step}",)
        return self.stop("diverged", elapsed, start_step, divergence=exc)

    def crash(self, exc: BaseException, elapsed: float, start_step: int) -> RunResult:
        """Stop with status ``failed`` after an unexpected exception: its type, message, step
        and traceback go to ``summary.json`` (the checkpoint stays, so a retry resumes)."""
        error = {
            "type": type(exc).__name__,
            "message": str(exc),
            "step": self.step,
            "traceback": "".join(traceback.format_exception(exc)),
        }
        return self.stop("failed", elapsed, start_step, error=error)

    def _switch_task(self, task: int, step: int) -> None:
        """Task ``task`` starts at ``step``: cut the running episode, if one runs across the
        boundary (it ends truncated, so it is bootstrapped), and tell the strategy. Called for
        every switch, whether or not an episode ended right before it; the next episode (and
        with it the history window) starts fresh on the new task."""
        if self.episode is not None:
            self.episode_rows.append(_episode_row(self.episode, step, cut_by_task_switch=True))
            self.episode = None
        if self.strategy.uses_boundaries:  # a boundary-free strategy is never told
            self.strategy.on_task_start(task, step)
            self.task_switches.append(step)

    def _start_episode(self, task: int) -> _Episode:
        if task in self.train_envs:
            env = self.train_envs[task]
            start_rng: dict[str, Any] | None = env_rng_state(env)
            obs, _ = env.reset()
        else:
            env = self.train_envs[task] = self.benchmark.tasks[task].make_env()
            start_rng = None
            obs, _ = env.reset(seed=self.env_seed + task)
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        if self.history is not None:
            self.history.start_episodes(slice(None), obs_t.unsqueeze(0))
        episode = _Episode(
            task=task,
            index=self.episodes_started,
            obs=obs_t,
            prev_action=torch.zeros(self.benchmark.act_dim, device=self.device),
            start_rng=start_rng,
            max_state_norm=float(np.linalg.norm(obs)),
        )
        self.episodes_started += 1
        self.episode = episode
        return episode

    def _evaluate(self) -> dict[str, Any]:
        current = self.live_task
        strategy = self.strategy
        # A strategy that is not told tasks is not asked which agent to use for one either.
        results = self.evaluator.evaluate(
            strategy.agent_for_task if strategy.uses_boundaries else lambda task: strategy.agent
        )
        row = {"step": self.step, "current_task": current, **aggregate(results, current)}
        self.metrics_rows.append(row)
        self.loggers.log("eval", row)
        self._write_tables()
        return row

    # --- checkpoints -------------------------------------------------------------------------

    def _state(self) -> dict[str, Any]:
        ep = self.episode
        episode_state = None
        if ep is not None:
            episode_state = {
                "task": ep.task,
                "index": ep.index,
                "obs": ep.obs.cpu(),
                "prev_action": ep.prev_action.cpu(),
                "start_rng": ep.start_rng,
                "step": ep.step,
                "ret": ep.ret,
                "prev_reward": ep.prev_reward,
                "max_state_norm": ep.max_state_norm,
                "actions": torch.stack(ep.actions).cpu(),
            }
        return {
            "tacrl_version": __version__,
            "config": self.config.to_dict(),
            "step": self.step,
            "episodes_started": self.episodes_started,
            "live_task": self.live_task,
            "task_switches": self.task_switches,
            "episode": episode_state,
            # A copy: the window changes in place at the next step.
            "history": None if self.history is None else self.history.window.cpu().clone(),
            "strategy": self.strategy.state_dict(),
            "rng": {
                "torch": torch.get_rng_state(),
                "sampling": self.generator.get_state(),
                "policy": self.policy_generator.get_state(),
                "actions": self.action_rng.bit_generator.state,
                "python": random.getstate(),
            },
            "train_envs": {task: env_rng_state(env) for task, env in self.train_envs.items()},
            "evaluator": self.evaluator.state_dict(),
            "metrics_rows": self.metrics_rows,
            "train_rows": self.train_rows,
            "episode_rows": self.episode_rows,
            "diagnostics": self.diagnostics.state_dict(self.strategy.agent),
        }

    def _save_snapshot(self) -> None:
        """Keep the actor(s) at this step in ``snapshots/step_<n>.pt`` (``snapshot_every``):
        what :mod:`tacrl.analysis.representations` reads. Checksummed like checkpoints; a
        completed run keeps them."""
        if self.out_dir is None:
            return
        strategy = self.strategy
        tasks = range(self.benchmark.num_tasks)
        agents = [
            strategy.agent_for_task(t) if strategy.uses_boundaries else strategy.agent
            for t in tasks
        ]
        unique: list[SAC] = []
        for agent in agents:
            if all(agent is not other for other in unique):
                unique.append(agent)
        state = {
            "tacrl_version": __version__,
            "step": self.step,
            "live_task": self.live_task,
            "actors": [a.actor_state() for a in unique],  # in their own shapes
            "actor_of_task": [next(i for i, u in enumerate(unique) if u is a) for a in agents],
        }
        (self.out_dir / SNAPSHOT_DIR).mkdir(exist_ok=True)
        save_checkpoint(self.out_dir / SNAPSHOT_DIR / f"step_{self.step:09d}.pt", state)

    def _save_checkpoint(self) -> None:
        assert self.out_dir is not None
        save_checkpoint(self.out_dir / CHECKPOINT_NAME, self._state())

    def _restore(self, state: dict[str, Any]) -> None:
        path = self.out_dir / CHECKPOINT_NAME if self.out_dir else "checkpoint"
        if state["tacrl_version"] != __version__:
            raise CheckpointError(
                f"checkpoint: {path} was written by tacrl {state['tacrl_version']}, "
                f"this is {__version__}; exact resumption is only guaranteed within one version"
            )
        _check_same_config(state["config"], self.config.to_dict())
        self.step = int(state["step"])
        self.episodes_started = int(state["episodes_started"])
        self.live_task = int(state["live_task"])
        self.task_switches = [int(s) for s in state["task_switches"]]
        self.strategy.load_state_dict(state["strategy"])
        for task, rng_state in state["train_envs"].items():
            env = self.train_envs[int(task)] = self.benchmark.tasks[int(task)].make_env()
            set_env_rng_state(env, rng_state)
        if state["episode"] is not None:
            self.episode = self._replay_episode(state["episode"])
        if self.history is not None:
            self.history.window = state["history"].to(self.device)
        self.evaluator.load_state_dict(state["evaluator"])
        self.metrics_rows = list(state["metrics_rows"])
        self.train_rows = list(state["train_rows"])
        self.episode_rows = list(state["episode_rows"])
        self.diagnostics.load_state_dict(state["diagnostics"], self.device, self.strategy.agent)
        rng = state["rng"]
        torch.set_rng_state(rng["torch"])
        self.generator.set_state(rng["sampling"])
        self.policy_generator.set_state(rng["policy"])
        self.action_rng.bit_generator.state = rng["actions"]
        random.setstate(rng["python"])

    def _replay_episode(self, saved: dict[str, Any]) -> _Episode:
        """Bring the running episode's env back to where it was: reset it from its saved RNG
        state and replay the episode's actions; then check the observation matches."""
        task = int(saved["task"])
        env = self.train_envs[task]
        current_rng = env_rng_state(env)
        if saved["start_rng"] is None:
            obs, _ = env.reset(seed=self.env_seed + task)
        else:
            set_env_rng_state(env, saved["start_rng"])
            obs, _ = env.reset()
        actions = saved["actions"]
        for action in actions:
            obs, *_ = env.step(action.numpy())
        set_env_rng_state(env, current_rng)
        if not np.array_equal(np.asarray(obs, dtype=np.float32), saved["obs"].numpy()):
            raise CheckpointError(
                f"checkpoint: replaying the running episode of task {task} did not reproduce "
                "its state (the environment is not deterministic), so it cannot resume exactly"
            )
        return _Episode(
            task=task,
            index=int(saved["index"]),
            obs=saved["obs"].to(self.device),
            prev_action=saved["prev_action"].to(self.device),
            start_rng=saved["start_rng"],
            step=int(saved["step"]),
            ret=float(saved["ret"]),
            prev_reward=float(saved["prev_reward"]),
            max_state_norm=float(saved["max_state_norm"]),
            actions=[a.to(self.device) for a in actions],
        )

    def _check_disk_space(self) -> None:
        assert self.out_dir is not None
        needed = 2 * self.strategy.checkpoint_bytes() + (64 << 20)  # new + previous + slack
        free = shutil.disk_usage(self.out_dir).free
        if free < needed:
            raise RunDirectoryError(
                f"out: not enough free disk space in {self.out_dir} for checkpoints of the "
                f"configured buffers: need about {needed / 2**20:.0f} MiB, "
                f"{free / 2**20:.0f} MiB free (lower strategy.buffer_size or checkpoint_every=0)"
            )

    # --- signals -----------------------------------------------------------------------------

    def _install_signal_handlers(self) -> dict[int, Any]:
        if self.out_dir is None:
            return {}

        def request_stop(signum: int) -> None:
            self._stop_signal = signum

        return install_stop_handlers(request_stop)

    # --- outputs -----------------------------------------------------------------------------

    def write_start(self) -> None:
        if self.out_dir is None:
            return
        atomic_write_text(self.out_dir / "config.yaml", self.config.to_yaml())
        write_json(self.out_dir / "summary.json", self._summary_base("running"))
        if self.config.snapshot_every and self.step == 0:
            self._save_snapshot()  # the initial actor

    def _summary_base(self, status: str) -> dict[str, Any]:
        cfg = self.config
        return {
            "status": status,
            "tacrl_version": __version__,
            "method": cfg.method,
            "strategy": cfg.strategy.name,
            "encoder": cfg.model.encoder,
            "head": cfg.model.head,
            "benchmark": self.benchmark.name,
            "tasks": [t.name for t in self.benchmark.tasks],
            "task_boundaries": self.scenario.boundaries,
            # Steps at which the strategy was actually told of a switch: equal to
            # task_boundaries[1:] in a continual run that got that far, empty for multi-task
            # runs and for strategies that use no boundaries (er-ta).
            "task_switches": list(self.task_switches),
            "total_steps": cfg.total_steps,
            "steps_done": self.step,
            "seed": cfg.seed,
        }

    def _write_tables(self) -> None:
        if self.out_dir is None:
            return
        write_csv(self.out_dir / "metrics.csv", self.metrics_rows)
        write_csv(self.out_dir / "train.csv", self.train_rows)
        write_csv(self.out_dir / "episodes.csv", self.episode_rows)

    def stop(
        self,
        status: str,
        elapsed: float,
        start_step: int,
        divergence: DivergenceError | None = None,
        error: dict[str, Any] | None = None,
    ) -> RunResult:
        summary = self._summary_base(status)
        summary.update(_timing(self.step - start_step, elapsed))
        if divergence is not None:
            summary["divergence"] = {"quantity": divergence.quantity, "step": divergence.step}
        if error is not None:
            summary["error"] = error
        if self.out_dir is not None:
            self._write_tables()
            write_json(self.out_dir / "summary.json", summary)
        self.loggers.close()
        return RunResult(summary, pd.DataFrame(self.metrics_rows), pd.DataFrame(self.train_rows))

    def finish(self, elapsed: float, start_step: int) -> RunResult:
        metrics = pd.DataFrame(self.metrics_rows)
        last = metrics.iloc[-1]
        summary = self._summary_base("completed")
        summary.update(
            final_global_return=float(last["global_return"]),
            final_current_return=float(last["current_return"]),
            mean_global_return=float(metrics["global_return"].mean()),
            **summarise_training(self.train_rows),
            **_timing(self.step - start_step, elapsed),
        )
        if "global_success" in metrics:
            summary["final_global_success"] = float(last["global_success"])
        summary["health"] = training_health(
            self.episode_rows, self.train_rows, self.config.sac.warmup_steps, self.metrics_rows
        )
        if self.out_dir is not None:
            self._write_tables()
            title = f"{self.config.method} on {self.benchmark.name} (seed {self.config.seed})"
            plot_run(metrics, self.scenario.boundaries, self.out_dir / "curves.png", title)
            write_json(self.out_dir / "summary.json", summary)
            (self.out_dir / CHECKPOINT_NAME).unlink(missing_ok=True)
        self.loggers.close()
        return RunResult(summary=summary, metrics=metrics, train=pd.DataFrame(self.train_rows))


def install_stop_handlers(request_stop: Callable[[int], None]) -> dict[int, Any]:
    """Call ``request_stop(signum)`` on SIGTERM/SIGINT instead of dying, so that the loop can
    checkpoint and stop; returns the previous handlers (none when not on the main thread,
    where signals cannot be set: they are then left alone)."""
    previous = {}
    try:
        for sig in (signal.SIGTERM, signal.SIGINT):
            previous[sig] = signal.signal(sig, lambda signum, frame: request_stop(signum))
    except ValueError:
        return {}
    return previous


def restore_handlers(previous: dict[int, Any]) -> None:
    """Put back the handlers :func:`install_stop_handlers` replaced."""
    for sig, handler in previous.items():
        signal.signal(sig, handler)


def _timing(steps: int, elapsed: float) -> dict[str, float]:
    return {
        "wall_time_s": round(elapsed, 3),
        "steps_per_s": round(steps / elapsed, 2) if elapsed > 0 else 0.0,
    }


def _check_same_config(saved: dict[str, Any], current: dict[str, Any]) -> None:
    """Refuse to resume with a config that differs in anything but RESUMABLE_CHANGES."""
    old, new = _flatten(saved), _flatten(current)
    for key in sorted(set(old) | set(new)):
        if key not in RESUMABLE_CHANGES and old.get(key) != new.get(key):
            raise CheckpointError(
                f"checkpoint: resuming with a changed config field '{key}' "
                f"({old.get(key)!r} -> {new.get(key)!r}) is not allowed; "
                f"only {', '.join(RESUMABLE_CHANGES)} may change"
            )


def _flatten(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def _episode_row(episode: _Episode, end_step: int, cut_by_task_switch: bool) -> dict[str, Any]:
    return {
        "end_step": end_step,
        "task": episode.task,
        "episode": episode.index,
        "return": episode.ret,
        "length": episode.step,
        "max_state_norm": episode.max_state_norm,
        "cut_by_task_switch": cut_by_task_switch,
    }
