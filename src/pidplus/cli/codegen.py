"""``pidplus codegen``: generate the controller for an embedded target (issue 10, docs/codegen.md)."""

from __future__ import annotations

import importlib
import json
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer

from pidplus.cli._app import app, command, console, err_console
from pidplus.errors import UsageError

BUILTIN = ("reeling", "bitumen")


class Target(StrEnum):
    """The code-generation target of ``--target``: C99, Structured Text, an FMI 2.0 FMU or Verilog."""

    c = "c"
    st = "st"
    plcopen = "plcopen"
    fmu = "fmu"
    verilog = "verilog"


class Real(StrEnum):
    """The scalar type of ``--real``: double (ST ``LREAL``) or float (ST ``REAL``)."""

    double = "double"
    float = "float"


def load(controller: str) -> Any:
    """Load a built-in demonstrator's controller by name, or a controller file.

    A controller file is read via ``pidplus.runtime.load_controller`` (imported lazily: it is added by
    another change).

    Parameters
    ----------
    controller : str
        A built-in demonstrator name (``"reeling"`` or ``"bitumen"``) or the path of a controller file.

    Returns
    -------
    Any
        The demonstrator's controller, or the controller that ``load_controller`` reads from the file.

    Raises
    ------
    UsageError
        When ``controller`` is neither a built-in name nor an existing file, or when the installation has
        no ``pidplus.runtime.load_controller`` to read the file with.
    """
    if controller in BUILTIN:
        from pidplus.sim.plants import bitumen_tank, reeling_machine

        return (reeling_machine() if controller == "reeling" else bitumen_tank()).controller()
    path = Path(controller)
    if not path.exists():
        raise UsageError(
            f"controller {controller!r} is neither a built-in ({', '.join(BUILTIN)}) nor an existing file; "
            "give a demonstrator name or the path of a controller file"
        )
    # looked up by name, so this module type-checks with and without the loader (no ignore needed)
    load_controller = getattr(importlib.import_module("pidplus.runtime"), "load_controller", None)
    if load_controller is None:
        raise UsageError(
            f"reading controller files needs pidplus.runtime.load_controller, which this installation "
            f"does not have yet; use a built-in controller ({', '.join(BUILTIN)}) for now"
        )
    return load_controller(path)


@app.command("codegen")
@command
def codegen(
    controller: Annotated[str, typer.Argument(help="built-in name (reeling, bitumen) or a controller file")],
    target: Annotated[Target, typer.Option("--target", "-t", help="c, st, plcopen, fmu or verilog")],
    out: Annotated[Path, typer.Option("--out", "-o", help="output directory (created)")],
    name: Annotated[str | None, typer.Option(help="identifier prefix (default: the controller name)")] = None,
    real: Annotated[Real, typer.Option(help="scalar type: double (LREAL) or float (REAL)")] = Real.double,
    word_length: Annotated[int | None, typer.Option(
        "--word-length", "-w", help="fixed point (c, verilog): word length 8..32 (verilog: 24)")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print the written files as JSON")] = False,
) -> None:
    """Generate the whole per-sample SDP-PID+ law for an embedded target.

    The targets are C99 (double, float or fixed point), Structured Text, an FMI 2.0 FMU or a
    fixed-point Verilog datapath.
    """
    from pidplus.codegen import generate

    fixed = target is Target.verilog or word_length is not None
    if fixed and target not in (Target.c, Target.verilog):
        raise UsageError(f"--word-length applies to --target c or verilog, not {target.value}")
    ctrl = load(controller)
    runs = None
    if fixed and controller in BUILTIN:  # a controller file: the formats from its accepted box
        from pidplus.sim.plants import bitumen_tank, reeling_machine

        demo = reeling_machine() if controller == "reeling" else bitumen_tank()
        runs = [(r.r, r.ym) for r in (demo.run(ctrl, seed=s, noise_std=demo.noise_std or 0.1)
                                      for s in range(3))]
        runs.append((demo.r, demo.run(ctrl).ym))
    ident = name or (controller if controller in BUILTIN else Path(controller).stem.replace("-", "_"))
    files = generate(ctrl, target.value, out, name=ident, real=real.value,
                     word_length=(word_length or 24) if fixed else None, runs=runs)
    if fixed:
        from pidplus.codegen._fixed import FixedController, envelope_of

        fx = FixedController(ctrl, word_length or 24, envelope_of(ctrl, runs) if runs else None)
        lo, hi = fx.y_range
        note = (f"fixed point: readings and setpoints outside [{lo:.6g}, {hi:.6g}] are rejected "
                "(held output); formats (fractional bits) " + ", ".join(f"{k} {v}" for k, v in fx.f.items()))
        if ctrl.y_range is None:
            note += (f"; the Python controller gives the same answer with y_range = [{lo!r}, {hi!r}] "
                     "(controller file: [controller] y_range)")
        err_console.print(note)
    if as_json:
        typer.echo(json.dumps({"target": target.value, "files": [str(f) for f in files]}, indent=2))
    else:
        for f in files:
            console.print(str(f))
        err_console.print(f"{target.value}: {len(files)} file(s) in {out}")
