"""The exception hierarchy of pidplus (the lowest layer: every other module may import it).

Every error that pidplus raises on purpose for a user's mistake derives from :class:`PidplusError`,
so that the command line prints it as one line (the value, the cause and the fix) and a program
can catch all of them at once. Each subclass also derives from the built-in exception a user would
expect (``ValueError`` for bad values), so ``except ValueError`` keeps working.
"""

from __future__ import annotations

__all__ = [
    "ConfigError",
    "DataError",
    "DesignError",
    "ModelError",
    "PidplusError",
    "RuntimeIOError",
    "UsageError",
]


class PidplusError(Exception):
    """Base class of every error pidplus raises for a user's mistake or an unusable input."""


class UsageError(PidplusError, ValueError):
    """A command-line option or argument that is wrong as written (the CLI exits with code 2)."""


class DataError(PidplusError, ValueError):
    """Input/output data that cannot be used (empty, non-numeric, too short, constant...)."""


class ModelError(PidplusError, ValueError):
    """A model, a parameter expression or a model file that is invalid."""


class DesignError(PidplusError, ValueError):
    """A controller design that cannot be computed (uncontrollable, bad weights or poles...)."""


class ConfigError(PidplusError, ValueError):
    """A configuration or controller file with a wrong or missing field."""


class RuntimeIOError(PidplusError, OSError):
    """Plant I/O failed (connection refused or lost, a tag that cannot be read or written)."""
