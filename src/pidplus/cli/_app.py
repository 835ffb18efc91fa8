"""The typer application shared by the ``pidplus`` sub-commands, and its one error convention.

Every sub-command is decorated with :func:`command`: a :class:`~pidplus.errors.PidplusError`
(or a file that cannot be opened) becomes **one line on stderr** naming the problem and the fix,
with exit code 2 for a usage mistake (:class:`~pidplus.errors.UsageError`) and 1 for anything
else (data that cannot be identified, a design that cannot be computed...). With ``--json`` the
line is a JSON object ``{"error": ..., "kind": ..., "exit_code": ...}``, still on stderr, so stdout
only ever holds results. ``pidplus --debug CMD`` shows the traceback instead.

Text is shown verbatim: the consoles have rich markup off (``y[k-1]`` is not a markup tag; style
with ``console.print(text, style="yellow")``), ``--help`` is rendered without markup
(``rich_markup_mode=None``), and :func:`print_table` falls back to plain ``name=value`` lines
instead of truncating numbers when a table is wider than the terminal.
"""

from __future__ import annotations

import functools
import json
import sys
from collections.abc import Callable, Collection, Sequence
from enum import StrEnum
from typing import Annotated, Any, NoReturn, TypeVar

from pidplus.errors import EXTRAS, PidplusError, UsageError, missing

try:
    import typer
    from rich.console import Console
    from rich.measure import Measurement
    from rich.table import Table
    from typer.core import TyperGroup
except ModuleNotFoundError as _exc:  # the [cli] extra is not installed: say which one, in one line
    raise missing(_exc.name or "typer", "cli", "the pidplus command line") from None

#: click's base exception as typer uses it (typer >= 0.26 vendors click as typer._click)
_ClickException: type[Exception] = next(
    c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException"
)


class _Group(TyperGroup):
    """The root command group: with ``--json``, option-parsing errors are JSON on stderr too."""

    def main(
        self,
        args: Sequence[str] | None = None,
        prog_name: str | None = None,
        complete_var: str | None = None,
        standalone_mode: bool = True,
        windows_expand_args: bool = True,
        **extra: Any,
    ) -> Any:
        """Run the command line; see :meth:`click.Command.main`."""
        argv = list(sys.argv[1:] if args is None else args)
        if not standalone_mode or "--json" not in argv:
            return super().main(args, prog_name, complete_var, standalone_mode, windows_expand_args, **extra)
        try:  # non-standalone: parse errors propagate here, Exit codes come back as the value
            rv = super().main(argv, prog_name, complete_var, False, windows_expand_args, **extra)
        except _ClickException as exc:  # a wrong option or value, found before the command ran
            code = int(getattr(exc, "exit_code", 2))
            _write_error(exc.format_message(), code, True, type(exc).__name__)  # type: ignore[attr-defined]
            sys.exit(code)
        except typer.Abort:
            _write_error("aborted", 1, True, "Abort")
            sys.exit(1)
        sys.exit(rv if isinstance(rv, int) else 0)


app = typer.Typer(
    cls=_Group,
    help="SDP-PID+ control: identify, design, simulate, evaluate.",
    no_args_is_help=True,
    rich_markup_mode=None,  # help text verbatim: y[k-1] stays y[k-1]
)
#: results (tables, summaries); markup off so square brackets in user text are never swallowed
console = Console(markup=False, highlight=False)
#: diagnostics (notes, warnings, errors): never mixed into stdout results
err_console = Console(stderr=True, markup=False, highlight=False)


class Reading(StrEnum):
    """Bitumen tank: the reading of Eq. (37)(ii) (``docs/bitumen-reading.md``)."""

    corrected = "corrected"
    as_printed = "as-printed"


def jsonable(v: Any) -> Any:
    """Return ``v`` as strict JSON data (NaN/inf -> None, numpy -> Python), recursively.

    The one implementation is :func:`pidplus.evaluation._report.json_clean`; it is imported on use
    so that ``pidplus --help`` does not import numpy.

    Examples
    --------
    >>> jsonable({"a": float("nan"), "b": (1, 2.5)})
    {'a': None, 'b': [1, 2.5]}
    """
    from pidplus.evaluation._report import json_clean

    return json_clean(v)


def print_table(
    title: str,
    columns: Sequence[str],
    rows: Sequence[Sequence[str]],
    *,
    caption: str | None = None,
    text: Collection[int] = (0,),
    out: Console | None = None,
) -> None:
    """Print a table of strings, or plain ``name=value`` lines when it does not fit the terminal.

    Parameters
    ----------
    title : str
        Printed above the table (verbatim, no markup).
    columns : sequence of str
        Column headers.
    rows : sequence of sequences of str
        The cells, already formatted.
    caption : str, optional
        Printed below the table.
    text : collection of int
        Indices of the left-justified text columns; the others are right-justified numbers. The
        first column labels the row in the plain layout.
    out : Console, optional
        The console (default: :data:`console`, stdout).
    """
    out = out or console
    table = Table(title=title, caption=caption)
    for i, col in enumerate(columns):
        table.add_column(col, justify="left" if i in text else "right", no_wrap=i not in text)
    for row in rows:
        table.add_row(*row)
    natural = Measurement.get(out, out.options.update_width(1 << 16), table).maximum  # unwrapped width
    if natural <= out.width:
        out.print(table)
        return
    # too wide: one line per row, nothing truncated (the terminal wraps long lines itself)
    out.print(title, soft_wrap=True)
    for row in rows:
        pairs = "  ".join(f"{c}={v}" for c, v in zip(columns[1:], row[1:], strict=True))
        out.print(f"  {row[0]}: {pairs}", soft_wrap=True)
    if caption:
        out.print(caption, soft_wrap=True)


class _State:
    debug: bool = False


def _version(value: bool) -> None:
    """Print ``pidplus <version>`` and exit (the eager ``--version`` option)."""
    if value:
        from pidplus import __version__  # the one version source (pyproject reads it too)

        typer.echo(f"pidplus {__version__}")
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


def _write_error(message: str, code: int, as_json: bool, kind: str) -> None:
    if as_json:
        sys.stderr.write(json.dumps({"error": message, "kind": kind, "exit_code": code}) + "\n")
    else:
        sys.stderr.write(f"error: {message}\n")
    sys.stderr.flush()


def fail(message: str, *, code: int = 1, as_json: bool = False, kind: str = "error") -> NoReturn:
    """Print one error line on stderr (plain text or JSON) and exit with ``code``."""
    _write_error(message, code, as_json, kind)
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
        except ModuleNotFoundError as exc:
            top = (exc.name or "").partition(".")[0]
            if _State.debug or top not in EXTRAS:
                raise
            fail(str(missing(top, EXTRAS[top], f"pidplus {fn.__name__.removesuffix('_cmd')}")), code=1,
                 as_json=as_json, kind="MissingDependencyError")
        except (FileNotFoundError, IsADirectoryError, PermissionError) as exc:
            if _State.debug:
                raise
            name = getattr(exc, "filename", None) or str(exc)
            fail(f"cannot open {name}: {exc.strerror or exc}; check the path", code=2, as_json=as_json,
                 kind=type(exc).__name__)

    return wrapper  # type: ignore[return-value]
