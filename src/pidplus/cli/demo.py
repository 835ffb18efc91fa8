"""``pidplus demo``: the paper's demonstrators in closed loop."""

from __future__ import annotations

import json
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from pidplus.cli._app import app, console


class DemoName(StrEnum):
    reeling = "reeling"
    bitumen = "bitumen"


class Reading(StrEnum):
    corrected = "corrected"
    as_printed = "as-printed"


def _print_metrics(title: str, metrics: dict[str, float]) -> None:
    table = Table(title=title)
    table.add_column("metric")
    table.add_column("value", justify="right")
    for k, v in metrics.items():
        table.add_row(k, f"{v:.4g}")
    console.print(table)


@app.command()
def demo(
    name: Annotated[DemoName, typer.Argument(help="reeling (Section 5) or bitumen (Section 4)")],
    out: Annotated[Path | None, typer.Option("--out", "-o", help="PNG path")] = None,
    reading: Annotated[Reading, typer.Option(help="bitumen: reading of Eq. (37)(ii)")] = Reading.corrected,
    noise: Annotated[float | None, typer.Option(help="measurement noise std (default: scenario's)")] = None,
    seed: Annotated[int, typer.Option(help="noise seed")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="print the metrics as JSON")] = False,
) -> None:
    """Run a demonstrator closed loop with a setpoint change and a load disturbance; save a figure."""
    from pidplus.evaluation._plotting import plot_closed_loop
    from pidplus.sim.plants import bitumen_tank, reeling_machine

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
        m = {k: (None if v != v else v) for k, v in m.items()}  # NaN -> null (strict JSON)
        typer.echo(json.dumps({"demo": d.name, "figure": str(out), "metrics": m,
                               "diverged_at": res.info.get("diverged_at")}, indent=2))
    else:
        _print_metrics(f"{d.name}: {d.notes or d.plant.name}", m)
        console.print(f"figure: {out}")
