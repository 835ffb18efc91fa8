"""The exception hierarchy of pidplus (the lowest layer: every other module may import it).

Every error that pidplus raises on purpose for a user's mistake derives from :class:`PidplusError`,
so that the command line prints it as one line (the value, the cause and the fix) and a program
can catch all of them at once. Each subclass also derives from the built-in exception a user would
expect (``ValueError`` for bad values), so ``except ValueError`` keeps working.
"""

from __future__ import annotations

import importlib
from types import ModuleType

__all__ = [
    "ConfigError",
    "DataError",
    "DesignError",
    "EXTRAS",
    "MissingDependencyError",
    "missing",
    "ModelError",
    "PidplusError",
    "RuntimeIOError",
    "UsageError",
    "require",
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


#: optional top-level package -> the ``pidplus`` extra that installs it (pyproject.toml)
EXTRAS: dict[str, str] = {
    "numba": "ident",
    "pandas": "ident",
    "tqdm": "ident",
    "matplotlib": "plot",
    "typer": "cli",
    "rich": "cli",
    "dask": "dask",
    "distributed": "dask",
    "asyncua": "io",
    "pymodbus": "io",
    "pyarrow": "io",
    "cryptography": "io",
    "cma": "tune",
    "threadpoolctl": "tune",
    "control": "control",
    "fmpy": "codegen",
}


class MissingDependencyError(PidplusError, ImportError):
    """An optional package is not installed; the message names the extra that installs it."""


def require(module: str, extra: str, purpose: str = "") -> ModuleType:
    """Import an optional dependency, or fail with one line naming the extra to install.

    Parameters
    ----------
    module : str
        Dotted module name, e.g. ``"matplotlib.pyplot"``.
    extra : str
        The ``pidplus`` extra that installs it (``ident``, ``plot``, ``cli``, ``dask``, ``io``,
        ``tune``, ``control``, ``codegen``), as declared in ``pyproject.toml``.
    purpose : str, optional
        What needs it, for the message (e.g. ``"SDPModel.to_control()"``).

    Returns
    -------
    module
        The imported module.

    Raises
    ------
    MissingDependencyError
        When the module (or a package it needs) cannot be imported.

    Examples
    --------
    >>> require("math", "core").sqrt(4.0)
    2.0
    >>> require("no_such_module_xyz", "plot", "figures")
    Traceback (most recent call last):
    ...
    pidplus.errors.MissingDependencyError: figures needs no_such_module_xyz, which is not installed: \
pip install 'pidplus[plot]'
    """
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        raise missing(exc.name or module, extra, purpose or None) from None


def missing(module: str, extra: str, purpose: str | None = None) -> MissingDependencyError:
    """Build the error :func:`require` raises, for a ``try: import x`` block of one's own.

    Examples
    --------
    >>> str(missing("typer", "cli"))
    "typer is not installed: pip install 'pidplus[cli]'"
    """
    head = f"{purpose} needs {module}, which is not installed" if purpose else f"{module} is not installed"
    return MissingDependencyError(f"{head}: pip install 'pidplus[{extra}]'", name=module)
