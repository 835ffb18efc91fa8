"""``pidplus compare`` and ``pidplus robustness``: evaluation against PIDs and Monte Carlo robustness."""

from __future__ import annotations

import json
import math
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.markup import escape
from rich.table import Table

from pidplus.cli._app import app, console


class Reading(StrEnum):
    corrected = "corrected"
    as_printed = "as-printed"


class LoopController(StrEnum):
    sdp = "sdp"
    linear = "linear"


def _clean(v: Any) -> Any:
    """NaN/inf -> None, numpy scalars -> Python, recursively (strict JSON)."""
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    if hasattr(v, "item") and not isinstance(v, str):
        try:
            v = v.item()
        except (TypeError, ValueError):
            return str(v)
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


_TARGET_HELP = "reeling, bitumen, or a model file (TOML) from `pidplus identify`"
#: short column headers for the terminal
_SHORT = {"iae": "IAE", "ise": "ISE", "overshoot_pct": "OS %", "settling_time": "Ts (s)",
          "inside_band_pct": "band %", "tv_u": "TV(u)", "saturated_pct": "sat %"}


def _fail(exc: Exception) -> None:
    console.print(f"[red]error:[/red] {escape(str(exc))}")
    raise typer.Exit(code=1)


@app.command("compare")
def compare_cmd(
    target: Annotated[str, typer.Argument(help=_TARGET_HELP, metavar="MODEL_OR_PLANT")],
    html: Annotated[Path | None, typer.Option("--html", help="write a self-contained HTML report")] = None,
    png: Annotated[Path | None, typer.Option("--png", help="write the comparison figure (PNG)")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print metrics, tunings, findings as JSON")] = False,
    seed: Annotated[int, typer.Option(help="noise seed (the same sequence for every controller)")] = 0,
    noise: Annotated[float | None, typer.Option(help="measurement noise std (default: scenario's)")] = None,
    pi: Annotated[bool, typer.Option("--pi", help="also tune PI controllers with every rule")] = False,
    tune_at: Annotated[float | None, typer.Option(
        help="output level of the tuning experiments (default: middle of the setpoint range)")] = None,
    experiment_noise: Annotated[bool, typer.Option(
        help="run the step/relay tuning experiments with the scenario's noise")] = False,
    reading: Annotated[Reading, typer.Option(help="bitumen: reading of Eq. (37)(ii)")] = Reading.corrected,
) -> None:
    """Compare SDP-PID+, the linear PID+ and ZN/CHR-tuned PIDs on the same scenario."""
    from pidplus.evaluation._comparison import METRIC_LABELS, METRICS, compare
    from pidplus.evaluation._report import fmt

    try:
        types = ("PID", "PI") if pi else ("PID",)
        c = compare(target, seed=seed, noise_std=noise, controller_types=types, tune_at=tune_at,
                    experiment_noise=experiment_noise, reading=reading.value)
    except (ValueError, TypeError, OSError) as exc:
        _fail(exc)
    if png is not None:
        c.plot(png)
    if html is not None:
        c.to_html(html)
    if as_json:
        out = c.to_dict()
        out["files"] = {"png": None if png is None else str(png), "html": None if html is None else str(html)}
        typer.echo(json.dumps(_clean(out), indent=2))
        return
    title = f"{c.name}: {c.demonstrator.plant.name or ''} (seed {c.seed}, noise σ {c.noise_std:g})"
    legend = ", ".join(f"{_SHORT[m]} = {METRIC_LABELS[m]}" for m in METRICS if _SHORT[m] != METRIC_LABELS[m])
    table = Table(title=escape(title), caption=escape(legend))
    table.add_column("controller", no_wrap=True)
    for m in METRICS:
        table.add_column(_SHORT[m], justify="right")
    table.add_column("status")
    for label, row in c.table.iterrows():
        table.add_row(escape(str(label)), *(fmt(row[m]) for m in METRICS), str(row["status"]))
    console.print(table)
    tt = Table(title="PID tuning (simulated on-site experiments)")
    for col in ("PID", "experiment", "K", "Ti", "Td"):
        tt.add_column(col, justify="left" if col in ("PID", "experiment") else "right")
    for label, tp in c.tunings.items():
        e = tp.experiment
        if "Ku" in e:
            exp = f"relay Ku={fmt(e['Ku'])} Pu={fmt(e['Pu'])}"
        elif "K" in e:
            exp = f"step K={fmt(e['K'])} T={fmt(e['T'])} L={fmt(e['L'])}"
        else:
            exp = tp.error or "-"
        t = tp.tuning
        tt.add_row(escape(label), escape(exp), *(fmt(getattr(t, k)) if t else "-" for k in ("K", "Ti", "Td")))
    console.print(tt)
    console.print("[bold]Findings[/bold]")
    for s in c.findings():
        console.print(f" • {s}", markup=False, highlight=False)
    for kind, path in (("figure", png), ("report", html)):
        if path is not None:
            console.print(f"{kind}: {path}")


@app.command("robustness")
def robustness_cmd(
    target: Annotated[str, typer.Argument(help=_TARGET_HELP, metavar="MODEL_OR_PLANT")],
    draws: Annotated[int, typer.Option(min=1, help="number of Monte Carlo draws")] = 10000,
    ranges: Annotated[str | None, typer.Option(
        help="uniform ranges, e.g. 'b3=150:230,a1=±10%,a1.c0=±5%' (default: the model's covariance, "
             "else ±5 % on every parameter)")] = None,
    scheduler: Annotated[str | None, typer.Option(
        help="serial, processes, dask (local cluster) or a Dask scheduler address tcp://host:port "
             "(default: processes for large runs, else serial)")] = None,
    workers: Annotated[int | None, typer.Option(min=1, help="local processes / local Dask workers")] = None,
    chunk: Annotated[int, typer.Option(min=1, help="draws per chunk (one vectorised simulation)")] = 1000,
    seed: Annotated[int, typer.Option(help="root seed (results do not depend on the backend)")] = 0,
    samples: Annotated[int | None, typer.Option(min=2, help="stretch the scenario to N samples")] = None,
    controller: Annotated[LoopController, typer.Option(
        help="sdp: the SDP-PID+ design; linear: the same design with the gains held")] = LoopController.sdp,
    png: Annotated[Path | None, typer.Option("--png", help="write the envelopes/histograms (PNG)")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print the summary as JSON")] = False,
    progress: Annotated[bool | None, typer.Option("--progress/--no-progress", help="progress bar")] = None,
    reading: Annotated[Reading, typer.Option(help="bitumen: reading of Eq. (37)(ii)")] = Reading.corrected,
) -> None:
    """Monte Carlo robustness of the nominal controller against plant-parameter uncertainty."""
    from pidplus.evaluation._montecarlo import RangeError, robustness
    from pidplus.evaluation._report import fmt

    sched: Any = scheduler
    if scheduler is None and workers is not None:
        sched = "serial" if workers == 1 else "processes"
    try:
        rr = robustness(target, draws=draws, ranges=ranges, seed=seed, chunk=chunk, scheduler=sched,
                        progress=progress, workers=workers, samples=samples,
                        controller="SDP-PID+" if controller is LoopController.sdp else "PID+ (linear)",
                        reading=reading.value)
    except RangeError as exc:
        raise typer.BadParameter(str(exc), param_hint="--ranges") from None
    except (ValueError, TypeError, OSError) as exc:
        _fail(exc)
    if png is not None:
        rr.plot(png)
    s = rr.to_dict()
    if as_json:
        out = {**s, "run": {"backend": rr.backend, "workers": rr.workers, "elapsed_s": rr.elapsed},
               "figure": None if png is None else str(png)}
        typer.echo(json.dumps(_clean(out), indent=2))
        return
    console.print(f"{s['target']}: {s['controller']}, {s['draws']} draws x {s['samples']} samples "
                  f"({rr.backend}, {rr.workers} worker(s), {rr.elapsed:.1f} s)", markup=False)
    for line in s["perturbation"]:
        console.print(f"  perturbed: {line}", markup=False, highlight=False)
    table = Table(title=f"stable {100 * s['stable_fraction']:.2f} %  ·  "
                        f"in band {100 * s['in_band_fraction']:.2f} %")
    for col in ("metric", "nominal", "mean", "p5", "p50", "p95", "max"):
        table.add_column(col, justify="left" if col == "metric" else "right")
    rows = (("iae", "IAE"), ("overshoot_pct", "overshoot (%)"), ("inside_band_pct", "inside band (%)"),
            ("tv_u", "TV(u)"), ("settling_time", "settling time (s)"))
    for key, lab in rows:
        st = s[key]
        nominal = s["nominal"].get(key)
        table.add_row(lab, fmt(nominal), *(fmt(st[k]) for k in ("mean", "p5", "p50", "p95", "max")))
    console.print(table)
    w = s["worst_draw"]
    state = "stable" if w["stable"] else "UNSTABLE"
    console.print(f"worst draw #{w['index']} ({state}, IAE {fmt(w['iae'])}); its drawn columns "
                  "(values, or relative changes for ±% ranges, as listed under 'perturbed'): "
                  + ", ".join(f"{k}: {v:.6g}" for k, v in w["params"].items()), markup=False)
    if png is not None:
        console.print(f"figure: {png}")
