"""``pidplus demo``: the paper's demonstrators in closed loop."""

from __future__ import annotations

import json
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from pidplus.cli._app import Reading, app, command, console, jsonable, print_table


class DemoName(StrEnum):
    """The paper's demonstrators and the pH neutralisation CSTR."""

    reeling = "reeling"
    bitumen = "bitumen"
    ph = "ph"


@app.command()
@command
def demo(
    name: Annotated[DemoName, typer.Argument(
        help="reeling (Section 5), bitumen (Section 4) or ph (pH neutralisation, docs/plants.md)")],
    out: Annotated[Path | None, typer.Option("--out", "-o", help="PNG path")] = None,
    reading: Annotated[Reading, typer.Option(help="bitumen: reading of Eq. (37)(ii)")] = Reading.corrected,
    noise: Annotated[float | None, typer.Option(help="measurement noise std (default: scenario's)")] = None,
    seed: Annotated[int, typer.Option(help="noise seed")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="print the metrics as JSON")] = False,
) -> None:
    """Run a demonstrator closed loop with a setpoint change and a load disturbance; save a figure."""
    from pidplus.errors import UsageError, require
    from pidplus.evaluation._plotting import plot_closed_loop
    from pidplus.sim.plants import bitumen_tank, ph_neutralisation, reeling_machine

    if noise is not None and not noise >= 0.0:
        raise UsageError(f"--noise {noise:g} is not a standard deviation; give a value >= 0")
    if out is not None and out.is_dir():
        raise UsageError(f"--out {out} is a directory; give a PNG file name, e.g. {out / 'demo.png'}")
    require("matplotlib", "plot", "pidplus demo")
    if name is DemoName.ph:
        d = ph_neutralisation()
    else:
        d = reeling_machine() if name is DemoName.reeling else bitumen_tank(reading.value)
    res = d.run(seed=seed, noise_std=noise)
    m = res.metrics(band=d.band)
    m.update({k: float(v) for k, v in res.info.items() if k.startswith("n_")})
    out = out or Path(f"pidplus-{d.name}.png")
    title = f"SDP-PID+/LQ: {d.plant.name}"
    if res.info.get("diverged_at") is not None:
        title += f" -- DIVERGED at sample {res.info['diverged_at']}"
    plot_closed_loop({"SDP-PID+": res}, out, band=d.band, y_label=d.y_label, u_label=d.u_label,
                     title=title, limits=d.limits)
    if as_json:
        typer.echo(json.dumps(jsonable({"demo": d.name, "figure": str(out), "metrics": m,
                                        "diverged_at": res.info.get("diverged_at")}), indent=2))
    else:
        print_table(f"{d.name}: {d.notes or d.plant.name}", ["metric", "value"],
                    [[k, f"{v:.4g}"] for k, v in m.items()])
        console.print(f"figure: {out}")
