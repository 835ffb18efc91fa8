"""The typer application shared by the ``pidplus`` sub-commands, and its one error convention.

Every sub-command is decorated with :func:`command`: a :class:`~pidplus.errors.PidplusError`
(or a file that cannot be opened) becomes **one line on stderr** naming the problem and the fix,
with exit code 2 for a usage mistake (:class:`~pidplus.errors.UsageError`) and 1 for anything
else (data that cannot be identified, a design that cannot be computed...). With ``--json`` the
line is a JSON object ``{"error": ..., "kind": ..., "exit_code": ...}``, still on stderr, so stdout
only ever holds results. ``pidplus --debug CMD`` shows the traceback instead.
"""

from __future__ import annotations

import functools
import json
import sys
from collections.abc import Callable
from typing import Annotated, Any, NoReturn, TypeVar

import typer
from rich.console import Console

from pidplus.errors import PidplusError, UsageError

app = typer.Typer(help="SDP-PID+ control: identify, design, simulate, evaluate.", no_args_is_help=True)
console = Console()
#: diagnostics (notes, warnings, errors): never mixed into stdout results
err_console = Console(stderr=True)


class _State:
    debug: bool = False


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import version

        typer.echo(f"pidplus {version('pidplus')}")
        raise typer.Exit(0)


@app.callback()
def _root(
    debug: Annotated[bool, typer.Option("--debug", help="show the traceback of an error")] = False,
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="print the version and exit")
    ] = False,
) -> None:
    """SDP-PID+ control: identify, design, simulate, evaluate."""
    _State.debug = debug


def fail(message: str, *, code: int = 1, as_json: bool = False, kind: str = "error") -> NoReturn:
    """Print one error line on stderr (plain text or JSON) and exit with ``code``."""
    if as_json:
        sys.stderr.write(json.dumps({"error": message, "kind": kind, "exit_code": code}) + "\n")
    else:
        sys.stderr.write(f"error: {message}\n")
    sys.stderr.flush()
    raise typer.Exit(code)


F = TypeVar("F", bound=Callable[..., Any])


def command(fn: F) -> F:
    """Decorate a sub-command so that user errors end as one line (see the module docstring).

    The wrapped function's ``as_json`` keyword (the ``--json`` option), when present, selects the
    JSON form of the error line.
    """

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        as_json = bool(kwargs.get("as_json", False))
        try:
            return fn(*args, **kwargs)
        except typer.Exit:
            raise
        except PidplusError as exc:
            if _State.debug:
                raise
            code = 2 if isinstance(exc, UsageError) else 1
            fail(str(exc), code=code, as_json=as_json, kind=type(exc).__name__)
        except (FileNotFoundError, IsADirectoryError, PermissionError) as exc:
            if _State.debug:
                raise
            name = getattr(exc, "filename", None) or str(exc)
            fail(f"cannot open {name}: {exc.strerror or exc}; check the path", code=2, as_json=as_json,
                 kind=type(exc).__name__)

    return wrapper  # type: ignore[return-value]
