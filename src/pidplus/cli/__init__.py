"""The ``pidplus`` command line: one module per sub-command family, all on one typer app."""

from pidplus.cli import demo, evaluate, identify, run  # noqa: F401  (register the sub-commands)
from pidplus.cli._app import app

__all__ = ["app", "main"]


def main() -> None:  # pragma: no cover
    app()
