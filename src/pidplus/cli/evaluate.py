"""``pidplus compare`` and ``pidplus robustness``: evaluation against PIDs and Monte Carlo robustness."""

from __future__ import annotations

import json
import sys
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer

from pidplus.cli._app import Reading, app, command, console, err_console, jsonable, print_table
from pidplus.errors import DataError, PidplusError, UsageError, require


class LoopController(StrEnum):
    """The controller whose robustness is evaluated."""

    sdp = "sdp"
    linear = "linear"


_TARGET_HELP = ("reeling, bitumen, ph (pH neutralisation), wood-berry / quad-tank / quad-tank-p- "
                "(multivariable), a model file (TOML) from `pidplus identify`, or a controller file from "
                "`pidplus design`")
#: the multivariable demonstrators (pidplus.evaluation._mimo)
_MIMO_TARGETS = ("wood-berry", "quad-tank", "quad-tank-p-")
_DEMONSTRATORS = ("reeling", "reeling_machine", "reeling-machine", "bitumen", "bitumen_tank", "bitumen-tank",
                  "bitumen-heatup", "reeling-fullrange", "ph", "ph-neutralisation")
#: short column headers for the terminal
_SHORT = {"iae": "IAE", "ise": "ISE", "overshoot_pct": "OS %", "settling_time": "Ts (s)",
          "inside_band_pct": "band %", "tv_u": "TV(u)", "saturated_pct": "sat %"}


def _check_target(target: str) -> None:
    """Reject a target that is neither a demonstrator nor an existing file, before any work."""
    if target.lower() in _DEMONSTRATORS:
        return
    path = Path(target)
    if not path.exists():
        raise UsageError(f"{target!r} is neither a demonstrator ('reeling', 'bitumen', 'ph') nor an existing "
                         "model or controller file; give one of those, or write a model with "
                         "`pidplus identify`")
    if path.is_dir():
        raise UsageError(f"{target!r} is a directory; give a model file (TOML) from `pidplus identify`")


def _check_outputs(command: str, **paths: Path | None) -> None:
    """Reject output paths that are directories; figures and reports need the ``plot`` extra."""
    for opt, path in paths.items():
        if path is not None and path.is_dir():
            raise UsageError(f"--{opt} {path} is a directory; give a file name, e.g. {path / ('out.' + opt)}")
    if any(p is not None for p in paths.values()):
        require("matplotlib", "plot", f"pidplus {command} --{'/--'.join(paths)}")


def _data_error(target: str, exc: Exception) -> PidplusError:
    """Wrap a plain ValueError/TypeError/OSError of the evaluation layer as a one-line DataError."""
    if isinstance(exc, PidplusError):
        return exc
    return DataError(f"{target}: {exc}")


@app.command("compare")
@command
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
    tuned: Annotated[bool, typer.Option(
        "--tuned", help="tune SDP-PID+, the linear PID+, a PID and a PI to one spec with the same "
                        "optimiser (default spec: no overshoot, inside the +/-5 % band after the rise) "
                        "and score them with the rule-tuned PIDs/PIs")] = False,
    spec_file: Annotated[Path | None, typer.Option(
        "--spec", help="with --tuned: the spec TOML (keys of pidplus Spec, see `pidplus tune`; for "
                       "wood-berry/quad-tank per channel: a number or a table per output/input)")] = None,
    u0: Annotated[float | None, typer.Option(
        "--u0", help="model/controller file: operating-point input of the scenario")] = None,
    y0: Annotated[float | None, typer.Option(
        "--y0", help="model/controller file: operating-point output (the steady input at it)")] = None,
) -> None:
    """Compare SDP-PID+, the linear PID+ and ZN/CHR-tuned PIDs on the same scenario.

    On a model or controller file the scenario is built at the file's operating point (or
    --u0/--y0) with a setpoint step inside the range the model was identified on; a scenario outside
    that range is refused, and a run that leaves it is reported with the status "outside data".
    """
    if target.lower() in _MIMO_TARGETS:
        given = [opt for opt, v in (("--html", html), ("--u0", u0), ("--y0", y0),
                                    ("--tune-at", tune_at)) if v is not None]
        given += [opt for opt, v in (("--pi", pi), ("--experiment-noise", experiment_noise)) if v]
        if given:
            raise UsageError(f"{', '.join(given)} do(es) not apply to the multivariable demonstrator "
                             f"{target!r}; use --tuned [--spec], --json, --png, --seed, --noise")
        if spec_file is not None and not tuned:
            raise UsageError("--spec goes with --tuned (the spec the optimiser tunes to)")
        if noise is not None and not noise >= 0.0:
            raise UsageError(f"--noise {noise:g} is not a standard deviation; give a value >= 0")
        _check_outputs("compare", png=png)
        _compare_mimo(target.lower(), tuned=tuned, png=png, as_json=as_json, seed=seed, noise=noise,
                      spec_file=spec_file)
        return
    _check_target(target)
    _check_outputs("compare", png=png, html=html)
    if spec_file is not None and not tuned:
        raise UsageError("--spec goes with --tuned (the spec the optimiser tunes every controller to)")
    if tuned:
        if u0 is not None or y0 is not None:
            raise UsageError("--u0/--y0 go with the rule-tuned comparison; for --tuned, tune at an operating "
                             "point with `pidplus tune FILE --u0 ...`")
        _compare_tuned(target, spec_file, png=png, html=html, as_json=as_json, seed=seed, reading=reading)
        return
    if noise is not None and not noise >= 0.0:
        raise UsageError(f"--noise {noise:g} is not a standard deviation; give a value >= 0")
    from pidplus.evaluation._comparison import METRIC_LABELS, METRICS, compare
    from pidplus.evaluation._report import fmt

    try:
        types = ("PID", "PI") if pi else ("PID",)
        c = compare(target, seed=seed, noise_std=noise, controller_types=types, tune_at=tune_at,
                    experiment_noise=experiment_noise, reading=reading.value, u0=u0, y0=y0)
    except (ValueError, TypeError, OSError) as exc:
        raise _data_error(target, exc) from exc
    if png is not None:
        c.plot(png)
    if html is not None:
        c.to_html(html)
    if as_json:
        out = c.to_dict()
        out["files"] = {"png": None if png is None else str(png), "html": None if html is None else str(html)}
        typer.echo(json.dumps(jsonable(out), indent=2))
        return
    title = f"{c.name}: {c.demonstrator.plant.name or ''} (seed {c.seed}, noise σ {c.noise_std:g})"
    legend = ", ".join(f"{_SHORT[m]} = {METRIC_LABELS[m]}" for m in METRICS if _SHORT[m] != METRIC_LABELS[m])
    rows = [[str(label), *(fmt(row[m]) for m in METRICS), str(row["status"])]
            for label, row in c.table.iterrows()]
    print_table(title, ["controller", *(_SHORT[m] for m in METRICS), "status"], rows, caption=legend,
                text=(0, len(METRICS) + 1))
    tuning_rows = []
    for label, tp in c.tunings.items():
        e = tp.experiment
        if "Ku" in e:
            exp = f"relay Ku={fmt(e['Ku'])} Pu={fmt(e['Pu'])}"
        elif "K" in e:
            exp = f"step K={fmt(e['K'])} T={fmt(e['T'])} L={fmt(e['L'])}"
        else:
            exp = tp.error or "-"
        t = tp.tuning
        tuning_rows.append([label, exp, *(fmt(getattr(t, k)) if t else "-" for k in ("K", "Ti", "Td"))])
    print_table("PID tuning (simulated on-site experiments)", ["PID", "experiment", "K", "Ti", "Td"],
                tuning_rows, text=(0, 1))
    console.print("Findings", style="bold")
    for finding in c.findings():
        console.print(f" • {finding}")
    for kind, path in (("figure", png), ("report", html)):
        if path is not None:
            console.print(f"{kind}: {path}")


def _compare_mimo(target: str, *, tuned: bool, png: Path | None, as_json: bool, seed: int,
                  noise: float | None, spec_file: Path | None = None) -> None:
    """``pidplus compare wood-berry|quad-tank``: the MIMO SDP-PID+ against decentralised PI (issue 22).

    ``--tuned --spec FILE``: the multivariable spec (:class:`pidplus.evaluation._mimo.MIMOSpec`, the
    keys of ``pidplus tune``'s spec, limits a number or a table per output / input) for the MIMO
    design and the optimised PI alike.
    """
    from pidplus.evaluation._mimo import MIMOSpec, compare_mimo, mimo_scenario, save_figure

    spec = None
    if spec_file is not None:
        from pydantic import ValidationError

        try:
            spec = MIMOSpec.from_toml(spec_file)
            sc = mimo_scenario(target)
            spec.bind(sc.outputs, sc.inputs)  # a channel the plant does not have: a usage error
        except ValidationError as exc:
            errs = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'spec'}: {e['msg']}" for e in exc.errors())
            raise UsageError(f"invalid spec {spec_file}: {errs}") from None
        except ValueError as exc:
            raise UsageError(str(exc)) from None

    if not as_json and sys.stderr.isatty():
        err_console.print(f"compare {target}: running the designs and the optimiser's search "
                          "(Wood-Berry ~10 s, quad-tank ~1-2 min)", markup=False, highlight=False)
    try:
        c = compare_mimo(target, tuned=tuned, seed=seed, noise_std=noise, spec=spec)
    except (ValueError, TypeError, OSError) as exc:
        raise _data_error(target, exc) from exc
    if png is not None:
        save_figure(c.figure(), png)
    if as_json:
        out = c.to_dict()
        out["files"] = {"png": None if png is None else str(png)}
        typer.echo(json.dumps(jsonable(out), indent=2))
        return
    console.print(c.summary(), markup=False, highlight=False, soft_wrap=True)
    if png is not None:
        console.print(f"figure: {png}")


def _compare_tuned(target: str, spec_file: Path | None, *, png: Path | None, html: Path | None,
                   as_json: bool, seed: int, reading: Reading) -> None:
    """``pidplus compare --tuned``: the fair comparison of issue 12 (every controller tuned to one spec)."""
    if html is not None:
        raise UsageError("--html is not available with --tuned; use --png or --json")
    from pidplus.cli.tune import _spec
    from pidplus.evaluation._tune import Spec, compare_designs

    spec = Spec.no_overshoot() if spec_file is None else _spec(spec_file, {})
    if spec_file is None and target.lower() in _DEMONSTRATORS:  # a scenario with its own stated spec
        from pidplus.evaluation._comparison import resolve_target

        own = getattr(resolve_target(target, reading=reading.value), "spec", None)
        if own:
            spec = Spec(**{**spec.model_dump(), **own})
    try:
        dc = compare_designs(target, spec, seed=seed, reading=reading.value)
    except (ValueError, TypeError, OSError) as exc:
        raise _data_error(target, exc) from exc
    if png is not None:
        fig = dc.plot()
        png.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(png, dpi=110)
    if as_json:
        out = dc.to_dict()
        out["files"] = {"png": None if png is None else str(png)}
        typer.echo(json.dumps(jsonable(out), indent=2))
        return
    console.print(dc.summary(), markup=False, highlight=False, soft_wrap=True)
    if png is not None:
        console.print(f"figure: {png}")


@app.command("robustness")
@command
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
    u0: Annotated[float | None, typer.Option(
        "--u0", help="model/controller file: operating-point input of the scenario")] = None,
    y0: Annotated[float | None, typer.Option(
        "--y0", help="model/controller file: operating-point output (the steady input at it)")] = None,
) -> None:
    """Monte Carlo robustness of the nominal controller against plant-parameter uncertainty.

    On a model or controller file the scenario is built at the file's operating point (or
    --u0/--y0, as in `compare`); a scenario outside the model's identified range is refused.
    """
    _check_target(target)
    _check_outputs("robustness", png=png)
    if scheduler is not None and scheduler not in ("serial", "processes", "dask") and "://" not in scheduler:
        raise UsageError(f"--scheduler {scheduler!r} is not a scheduler; use serial, processes, dask or a "
                         "Dask address tcp://host:port")
    if scheduler is not None and (scheduler == "dask" or "://" in scheduler):
        require("dask.distributed", "dask", f"pidplus robustness --scheduler {scheduler}")
    from pidplus.evaluation._montecarlo import RangeError, robustness
    from pidplus.evaluation._report import fmt

    if as_json:
        progress = False  # results only, on stdout: no bar on stderr either
    elif progress is None and sys.stderr.isatty():
        # on a terminal the bar is on for any number of draws, and a first line says what the silent
        # start is (process start-up and, on a cold cache, the batch kernel's compilation)
        progress = True
        err_console.print(f"robustness: {draws} draws of {target}; starting the workers (a first run "
                          "also compiles the batch kernel, up to ~30 s)", markup=False, highlight=False)
    sched: Any = scheduler
    if scheduler is None and workers is not None:
        sched = "serial" if workers == 1 else "processes"
    try:
        rr = robustness(target, draws=draws, ranges=ranges, seed=seed, chunk=chunk, scheduler=sched,
                        progress=progress, workers=workers, samples=samples,
                        controller="SDP-PID+" if controller is LoopController.sdp else "PID+ (linear)",
                        reading=reading.value, u0=u0, y0=y0)
    except RangeError as exc:
        raise UsageError(f"--ranges: {exc}") from exc
    except (ValueError, TypeError, OSError) as exc:
        raise _data_error(target, exc) from exc
    if png is not None:
        rr.plot(png)
    s = rr.to_dict()
    if as_json:
        out = {**s, "run": {"backend": rr.backend, "workers": rr.workers, "elapsed_s": rr.elapsed},
               "figure": None if png is None else str(png)}
        typer.echo(json.dumps(jsonable(out), indent=2))
        return
    console.print(f"{s['target']}: {s['controller']}, {s['draws']} draws x {s['samples']} samples "
                  f"({rr.backend}, {rr.workers} worker(s), {rr.elapsed:.1f} s)")
    for line in s["perturbation"]:
        console.print(f"  perturbed: {line}")
    rows = (("iae", "IAE"), ("overshoot_pct", "overshoot (%)"), ("inside_band_pct", "inside band (%)"),
            ("tv_u", "TV(u)"), ("settling_time", "settling time (s)"))
    cells = [[lab, fmt(s["nominal"].get(key)), *(fmt(s[key][k]) for k in ("mean", "p5", "p50", "p95", "max"))]
             for key, lab in rows]
    print_table(f"stable {100 * s['stable_fraction']:.2f} %  ·  in band {100 * s['in_band_fraction']:.2f} %",
                ["metric", "nominal", "mean", "p5", "p50", "p95", "max"], cells)
    w = s["worst_draw"]
    state = "stable" if w["stable"] else "UNSTABLE"
    console.print(f"worst draw #{w['index']} ({state}, IAE {fmt(w['iae'])}); its drawn columns "
                  "(values, or relative changes for ±% ranges, as listed under 'perturbed'): "
                  + ", ".join(f"{k}: {v:.6g}" for k, v in w["params"].items()))
    if png is not None:
        console.print(f"figure: {png}")
