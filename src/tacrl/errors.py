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
