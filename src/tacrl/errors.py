"""Exceptions raised by tacrl.

Every error a user can cause is one of these, with a one-line message that names the field (or
file) at fault and what is allowed. The CLI prints them without a traceback and exits with 2.
"""


class TacrlError(Exception):
    """Base class of all errors raised on purpose by tacrl."""


class ConfigError(TacrlError, ValueError):
    """An invalid configuration: unknown key, out-of-range value or impossible combination."""


class RunDirectoryError(TacrlError):
    """A run directory that cannot be used as asked (exists already, missing, not writable)."""


class CheckpointError(TacrlError):
    """A checkpoint that is missing, truncated, corrupted, foreign, or does not match the run."""


class DivergenceError(TacrlError):
    """Training produced a non-finite loss, Q-value or parameter."""

    def __init__(self, quantity: str, step: int | None = None) -> None:
        self.quantity = quantity
        self.step = step
        where = "" if step is None else f" at step {step}"
        super().__init__(f"diverged: {quantity} became non-finite{where}")
