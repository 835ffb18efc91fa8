"""``pidplus identify``: from a CSV of input/output data to an SDP-TF model file (Section 2)."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from pidplus.cli._app import app, console

_RANGE = re.compile(r"^\s*(n|m|delay)\s*=\s*(\d+)\s*(?::\s*(\d+))?\s*$")
_PARAM = re.compile(r"^(a|b)([1-9]\d*)$")


def parse_search(text: str) -> dict[str, list[int]]:
    """``"n=1:3,m=1:3,delay=1:6"`` -> ``{"n": [1, 2, 3], ...}`` (inclusive ranges; unset keys default)."""
    out = {"n": [1, 2, 3], "m": [1, 2, 3], "delay": [1, 2, 3, 4, 5, 6]}
    for part in filter(None, (p.strip() for p in text.split(","))):
        mt = _RANGE.match(part)
        if not mt:
            raise typer.BadParameter(
                f"cannot read {part!r} in --search; write e.g. n=1:3,m=1:3,delay=1:6", param_hint="--search"
            )
        key, lo, hi = mt.group(1), int(mt.group(2)), int(mt.group(3) or mt.group(2))
        if hi < lo:
            raise typer.BadParameter(f"empty range {part!r}", param_hint="--search")
        out[key] = list(range(lo, hi + 1))
    return out


def _split_top(text: str) -> list[str]:
    """Split on commas outside brackets and parentheses."""
    parts, depth, cur = [], 0, []
    for ch in text:
        if ch in "([":
            depth += 1
        elif ch in ")]":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append("".join(cur))
            cur = []
        else:
            cur.append(ch)
    parts.append("".join(cur))
    return [p.strip() for p in parts if p.strip()]


def parse_assignments(text: str, option: str) -> dict[str, str]:
    """``"a1=y[k-3],b3=const"`` -> ``{"a1": "y[k-3]", "b3": "const"}`` with checked names."""
    out: dict[str, str] = {}
    for part in _split_top(text):
        name, sep, value = part.partition("=")
        name, value = name.strip(), value.strip()
        if not sep or not value:
            raise typer.BadParameter(f"{part!r} is not name=value", param_hint=option)
        if not _PARAM.match(name) and name != "offset":
            raise typer.BadParameter(
                f"unknown parameter name {name!r}: use a1..an, b<delay>..b<delay+m-1> or offset",
                param_hint=option,
            )
        if name in out:
            raise typer.BadParameter(f"{name} given twice", param_hint=option)
        out[name] = value
    if not out:
        raise typer.BadParameter("nothing to read", param_hint=option)
    return out


def structure_from_names(names: list[str]) -> tuple[int, int, int]:
    """(n, m, delay) implied by parameter names a1..an and b_delta..b_(delta+m-1) (both contiguous)."""
    a = sorted(int(n[1:]) for n in names if n.startswith("a"))
    b = sorted(int(n[1:]) for n in names if n.startswith("b"))
    if not a or a != list(range(1, len(a) + 1)):
        raise typer.BadParameter(f"the a parameters must be a1..an without gaps, got {a}", param_hint="--sdp")
    if not b or b != list(range(b[0], b[-1] + 1)):
        raise typer.BadParameter(f"the b parameters must be contiguous b_delta.., got {b}",
                                 param_hint="--sdp")
    return len(a), len(b), b[0]


def _rows(text: str | None, size: int, option: str) -> slice:
    if not text:
        return slice(None)
    mt = re.match(r"^\s*(-?\d*)\s*:\s*(-?\d*)\s*$", text)
    if not mt:
        raise typer.BadParameter(f"write a row range as start:stop, got {text!r}", param_hint=option)
    lo = int(mt.group(1)) if mt.group(1) else None
    hi = int(mt.group(2)) if mt.group(2) else None
    return slice(lo, hi)


def _load(path: Path, u: str, y: str, rows: str | None, option: str) -> tuple[np.ndarray, np.ndarray]:
    import pandas as pd

    if not path.exists():
        raise typer.BadParameter(f"no such file: {path}", param_hint=option)
    df = pd.read_csv(path)
    for col in (u, y):
        if col not in df.columns:
            raise typer.BadParameter(f"{path} has no column {col!r}; columns: {list(df.columns)}",
                                     param_hint=option)
    sl = _rows(rows, len(df), "--rows" if option == "DATA" else "--val-rows")
    sub = df[[u, y]].iloc[sl]
    # columns of different lengths (e.g. Cascaded Tanks' Ts column) leave trailing NaN rows: drop
    # them only where both signals are missing
    sub = sub.dropna(how="all")
    return sub[u].to_numpy(float), sub[y].to_numpy(float)


def _fmt(x: Any) -> Any:
    if isinstance(x, float):
        return None if not math.isfinite(x) else x
    return x


@app.command()
def identify(
    data: Annotated[Path, typer.Argument(help="CSV file with the input and output columns")],
    u: Annotated[str, typer.Option("--u", help="input column")],
    y: Annotated[str, typer.Option("--y", help="output column")],
    out: Annotated[Path, typer.Option("--out", "-o", help="model file to write (TOML)")] = Path("model.toml"),
    search_spec: Annotated[str | None, typer.Option("--search", help="e.g. n=1:3,m=1:3,delay=1:6")] = None,
    sdp_spec: Annotated[str | None, typer.Option("--sdp", help='e.g. "a1=y[k-3],b3=const"')] = None,
    form_spec: Annotated[str | None, typer.Option("--form", help="e.g. a1=poly2,b3=linear")] = None,
    criterion: Annotated[str, typer.Option(help="ranking criterion: yic, rt2, aic, bic")] = "yic",
    offset: Annotated[bool, typer.Option(help="estimate a constant offset (data with a DC level)")] = False,
    dt: Annotated[float, typer.Option(help="sampling period (s)")] = 1.0,
    rows: Annotated[str | None, typer.Option(help="estimation rows start:stop")] = None,
    validate: Annotated[Path | None, typer.Option(help="CSV file with validation data")] = None,
    val_u: Annotated[str | None, typer.Option(help="validation input column (default --u)")] = None,
    val_y: Annotated[str | None, typer.Option(help="validation output column (default --y)")] = None,
    val_rows: Annotated[str | None, typer.Option(help="validation rows start:stop")] = None,
    plots: Annotated[Path | None, typer.Option(help="folder for the figures (default: beside --out)")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print a JSON summary")] = False,
) -> None:
    """Identify an SDP-TF model: structure search (SRIV, YIC/R_T^2), SDP estimation, parameterisation.

    Without ``--sdp`` the best linear TF of the search is written (constant parameters). With
    ``--sdp`` the parameter names imply the structure (a1..an, b_delta..b_(delta+m-1)); each is
    ``const`` or the lagged signal it depends on. Without ``--form`` each function's form is chosen
    automatically: polynomial degree 0..3 by BIC on the weighted fit to the smoothed SDP.
    """
    from pidplus.ident import search, sriv
    from pidplus.ident._fit import fit
    from pidplus.ident._sdp import sdp

    if search_spec is None and sdp_spec is None:
        raise typer.BadParameter("give --search (linear structure search), --sdp (SDP model), or both")
    if criterion not in ("yic", "rt2", "aic", "bic"):
        raise typer.BadParameter("criterion must be yic, rt2, aic or bic", param_hint="--criterion")
    uu, yy = _load(data, u, y, rows, "DATA")
    val = None
    if validate is not None:
        val = _load(validate, val_u or u, val_y or y, val_rows, "--validate")
    plots = plots or out.parent
    summary: dict[str, Any] = {"data": str(data), "samples": int(uu.size)}

    table = None
    if search_spec is not None:
        ranges = parse_search(search_spec)
        table = search(uu, yy, criterion=criterion, offset=offset, dt=dt, **ranges)
        best = table.iloc[0]
        summary["search"] = table.head(10).to_dict(orient="records")
        if not as_json:
            from rich.table import Table

            t = Table(title=f"structure search, ranked by {criterion}")
            for c in ("n", "m", "delay", "yic", "rt2", "aic", "bic"):
                t.add_column(c, justify="right")
            for _, row in table.head(10).iterrows():
                t.add_row(*(f"{row[c]:.4g}" if isinstance(row[c], float) else str(row[c])
                            for c in ("n", "m", "delay", "yic", "rt2", "aic", "bic")))
            console.print(t)

    if sdp_spec is None:
        n, m, d = int(best["n"]), int(best["m"]), int(best["delay"])
        res = sriv(uu, yy, n, m, d, offset=offset, dt=dt)
        model = res.to_model(dt=dt)
        summary.update({"structure": [n, m, d], "rt2": res.rt2, "yic": res.yic})
        if not as_json:
            console.print(res.summary())
    else:
        states = parse_assignments(sdp_spec, "--sdp")
        use_offset = offset or "offset" in states
        n, m, d = structure_from_names([k for k in states if k != "offset"])
        if table is not None and (n, m, d) != (int(best["n"]), int(best["m"]), int(best["delay"])):
            console.print(f"[yellow]note: --sdp implies {{{n}, {m}, {d}}}; the search ranked "
                          f"{{{int(best['n'])}, {int(best['m'])}, {int(best['delay'])}}} first[/yellow]")
        st = {k: v for k, v in states.items() if v.lower() != "const"}
        result = sdp(uu, yy, (n, m, d), states=st, offset=use_offset)
        forms = parse_assignments(form_spec, "--form") if form_spec else None
        model = fit(result, forms=forms, validate=val, dt=dt, name=f"identified from {data.name}")
        ident = model.meta.get("identification", {})
        summary["structure"] = [n, m, d]
        summary.update({k: ident.get(k) for k in ("rt2", "rt2_val", "rms", "rms_val")})
        plots.mkdir(parents=True, exist_ok=True)
        sdp_png = plots / f"{out.stem}-sdp.png"
        result.plot(sdp_png)
        summary["sdp_figure"] = str(sdp_png)
        if not as_json:
            console.print(result.summary())
    if val is not None and "rms_val" not in summary:
        ys = model.simulate(val[0], y0=val[1][: max(model.lags[0], 1)])
        summary["rms_val"] = float(np.sqrt(np.mean((ys - val[1]) ** 2)))
    plots.mkdir(parents=True, exist_ok=True)
    fit_png = plots / f"{out.stem}-fit.png"
    _plot_fit(model, uu, yy, val, fit_png)
    summary["fit_figure"] = str(fit_png)
    path = model.save(out)
    summary["model"] = str(path)
    summary["model_text"] = model.describe()
    if as_json:
        typer.echo(json.dumps({k: _fmt(v) for k, v in summary.items()}, indent=2, default=float))
    else:
        console.print(model.describe())
        figs = [str(fit_png)] + ([summary["sdp_figure"]] if sdp_spec else [])
        console.print(f"model: {path}\nfigures: {', '.join(figs)}")


def _plot_fit(model: Any, u: np.ndarray, y: np.ndarray, val: tuple | None, path: Path) -> None:
    """Model output (free-run simulation) against the data, estimation and validation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sets = [("estimation", u, y)] + ([("validation", *val)] if val is not None else [])
    fig, axes = plt.subplots(len(sets), 1, figsize=(9, 3.2 * len(sets)), squeeze=False)
    L = max(model.lags[0], 1)
    for ax, (label, uu, yy) in zip(axes[:, 0], sets, strict=True):
        ys = model.simulate(uu, y0=yy[:L])
        rms = float(np.sqrt(np.mean((ys - yy) ** 2)))
        t = np.arange(yy.size) * model.dt
        ax.plot(t, yy, "k", lw=1.0, label="data")
        ax.plot(t, ys, "C1", lw=1.2, label=f"model (free run), RMS {rms:.3g}")
        ax.set_title(label)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
