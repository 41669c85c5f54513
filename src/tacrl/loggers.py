"""Streaming a run's scalars to the dashboards users already watch (``--logger``).

The CSV files of the run directory stay the source of truth and are written either way; a
logger receives the same numbers as they are recorded: every evaluation row of ``metrics.csv``
(``eval/<column>``) and every row of ``train.csv`` (``train/<column>``), at the environment
step they belong to.

- ``tensorboard``: event files in ``RUN_DIR/tensorboard`` (``torch.utils.tensorboard``; needs
  the ``tensorboard`` package: ``pip install 'tacrl[tensorboard]'``).
- ``wandb``: a Weights & Biases run, **offline** by default (files in ``RUN_DIR/wandb``, sync
  them later with ``wandb sync``); set ``WANDB_MODE=online`` to stream. Needs ``wandb``:
  ``pip install 'tacrl[wandb]'``.
"""

from __future__ import annotations

import importlib.util
import math
import os
from pathlib import Path
from typing import Any, Protocol

from tacrl.errors import ConfigError

LOGGERS = ("tensorboard", "wandb")
_PACKAGES = {"tensorboard": "tensorboard", "wandb": "wandb"}


class ScalarLogger(Protocol):
    def log(self, scalars: dict[str, float], step: int) -> None: ...

    def close(self) -> None: ...


def check_loggers(names: list[str]) -> None:
    """Refuse unknown loggers and loggers whose package is missing, before any work starts."""
    for name in names:
        if name not in LOGGERS:
            raise ConfigError(f"loggers: unknown logger {name!r} (valid: {', '.join(LOGGERS)})")
        if importlib.util.find_spec(_PACKAGES[name]) is None:
            raise ConfigError(
                f"loggers: {name!r} needs the {_PACKAGES[name]} package: "
                f"pip install 'tacrl[{name}]'"
            )


class TensorBoardLogger:
    """Scalars as TensorBoard event files under ``run_dir/tensorboard``."""

    def __init__(self, run_dir: Path) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=str(run_dir / "tensorboard"))

    def log(self, scalars: dict[str, float], step: int) -> None:
        for key, value in scalars.items():
            self.writer.add_scalar(key, value, global_step=step)
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


class WandbLogger:
    """Scalars as a Weights & Biases run (offline unless ``WANDB_MODE`` says otherwise)."""

    def __init__(self, run_dir: Path, config: dict[str, Any], name: str) -> None:
        import wandb

        self.run = wandb.init(
            project=os.environ.get("WANDB_PROJECT", "tacrl"),
            name=name,
            config=config,
            dir=str(run_dir),
            mode=os.environ.get("WANDB_MODE", "offline"),  # type: ignore[arg-type]
            reinit="create_new",
        )

    def log(self, scalars: dict[str, float], step: int) -> None:
        self.run.log(scalars, step=step)

    def close(self) -> None:
        self.run.finish()


class Loggers:
    """The loggers a run streams to (possibly none)."""

    def __init__(self, names: list[str], run_dir: Path | None, config: dict[str, Any]) -> None:
        check_loggers(names)
        self.loggers: list[ScalarLogger] = []
        if run_dir is None:
            return
        for name in names:
            if name == "tensorboard":
                self.loggers.append(TensorBoardLogger(run_dir))
            else:
                self.loggers.append(WandbLogger(run_dir, config, run_dir.name))

    def log(self, prefix: str, row: dict[str, Any]) -> None:
        """Stream one ``metrics.csv`` / ``train.csv`` row (its ``step`` column is the step)."""
        if not self.loggers:
            return
        scalars = {
            f"{prefix}/{key}": float(value)
            for key, value in row.items()
            if key != "step" and isinstance(value, int | float) and math.isfinite(float(value))
        }
        for logger in self.loggers:
            logger.log(scalars, int(row["step"]))

    def close(self) -> None:
        for logger in self.loggers:
            logger.close()
        self.loggers = []
