"""``pidplus identify``: from a CSV of input/output data to an SDP-TF model file (Section 2).

With measured inputs (``--u base --v acid [--v temp ...]``) the linear MISO TF with a common
denominator (Eq. 3') is identified by MISO SRIV and the coordinate-wise structure search
(:func:`pidplus.ident.search_miso`); with ``--sdp`` the SDP route estimates the measured inputs'
numerators alongside the SDPs (docs/identification-sdp.md, section 10); the written model file
holds the measured inputs.

Everything a user can get wrong (the file, its columns and rows, the options, the state and form
names) is checked before any estimation runs and ends as one line naming the value, the cause and
the fix (:class:`~pidplus.errors.UsageError`, exit 2, for options; :class:`~pidplus.errors.DataError`,
exit 1, for data that cannot be identified).  Files (model, figures) are written only once the
model has passed its checks (:mod:`pidplus.ident._checks`), so a failed run leaves nothing behind.
"""

from __future__ import annotations

import json
import math
import re
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from pidplus.cli._app import app, command, console, err_console
from pidplus.errors import DataError, UsageError

_RANGE = re.compile(r"^\s*(n|m|delay)\s*=\s*(\d+)\s*(?::\s*(\d+))?\s*$")
_PARAM = re.compile(r"^(a|b)([1-9]\d*)$")
#: a measured input's numerator parameter "<input>.b<j>" (Eq. 3', the model file's names)
_VPARAM = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)\.b([1-9]\d*)$")
#: R_T^2 below this on the best candidate: no structure explains the data
RT2_NONE = 0.05


def parse_search(text: str) -> dict[str, list[int]]:
    """``"n=1:3,m=1:3,delay=1:6"`` -> ``{"n": [1, 2, 3], ...}`` (inclusive ranges; unset keys default)."""
    out = {"n": [1, 2, 3], "m": [1, 2, 3], "delay": [1, 2, 3, 4, 5, 6]}
    for part in filter(None, (p.strip() for p in text.split(","))):
        mt = _RANGE.match(part)
        if not mt:
            raise UsageError(f"--search: cannot read {part!r}; write e.g. n=1:3,m=1:3,delay=1:6")
        key, lo, hi = mt.group(1), int(mt.group(2)), int(mt.group(3) or mt.group(2))
        if hi < lo:
            raise UsageError(f"--search: empty range {part!r} (stop below start); write e.g. {key}={hi}:{lo}")
        if key == "delay" and lo < 1:
            raise UsageError(
                f"--search: {part!r} includes delay 0, but an SDP-PID+ model needs a delay of at least "
                f"one sample (Eq. 3); write delay=1:{max(hi, 1)}"
            )
        if key == "m" and lo < 1:
            raise UsageError(
                f"--search: {part!r} includes m = 0; the model needs m >= 1, write m=1:{max(hi, 1)}"
            )
        if key == "n" and lo < 1:
            raise UsageError(
                f"--search: {part!r} includes n = 0; the model needs n >= 1, write n=1:{max(hi, 1)}"
            )
        out[key] = list(range(lo, hi + 1))
    return out


def _split_top(text: str) -> list[str]:
    """Split on commas outside brackets and parentheses."""
    parts: list[str] = []
    cur: list[str] = []
    depth = 0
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
            raise UsageError(f"{option}: {part!r} is not name=value; write e.g. a1=y[k-1],b1=const")
        if name in ("a*", "b*") and option == "--sdp":
            pass  # every a_i / b_j of each structure the search tries (expand_wildcards)
        elif not _PARAM.match(name) and name != "offset" and not _VPARAM.match(name):
            raise UsageError(
                f"{option}: unknown parameter name {name!r}; use a1..an, b<delay>..b<delay+m-1>, offset "
                "or a measured input's <input>.b<j> (e.g. acid.b2)"
            )
        if name in out:
            raise UsageError(f"{option}: {name} given twice; give each parameter once")
        out[name] = value
    if not out:
        raise UsageError(f"{option}: nothing to read; write e.g. a1=y[k-1],b1=const")
    return out


def structure_from_names(names: list[str]) -> tuple[int, int, int]:
    """(n, m, delay) implied by parameter names a1..an and b_delta..b_(delta+m-1) (both contiguous)."""
    a = sorted(int(n[1:]) for n in names if n.startswith("a"))
    b = sorted(int(n[1:]) for n in names if n.startswith("b"))
    if not a or a != list(range(1, len(a) + 1)):
        raise UsageError(
            f"--sdp: the a parameters must be a1..an without gaps, got {a}; add the missing "
            "ones as a<i>=const"
        )
    if not b or b != list(range(b[0], b[-1] + 1)):
        raise UsageError(
            f"--sdp: the b parameters must be contiguous b<delay>..b<delay+m-1>, got {b}; "
            "add the missing ones as b<j>=const"
        )
    return len(a), len(b), b[0]


#: the most structures the SDP structure search (``--sdp "a*=...,b*=..."`` with ``--search``) fits:
#: each is a whole SDP route (KF/FIS back-fitting, forms by cross-validation; 2-60 s on this machine)
SDP_SEARCH_MAX = 8


def expand_wildcards(states: dict[str, str], n: int, m: int, d: int) -> dict[str, str]:
    """Return the --sdp states of structure {n, m, d}: ``a*``/``b*`` on every a_i/b_j, named ones override.

    A named a_i or b_j outside the structure is dropped (the structure does not have it); ``a*`` or
    ``b*`` absent means those parameters are constant.
    """
    out = {f"a{i}": states.get("a*", "const") for i in range(1, n + 1)}
    out.update({f"b{j}": states.get("b*", "const") for j in range(d, d + m)})
    for k, v in states.items():
        if k in ("a*", "b*"):
            continue
        if k == "offset" or k in out:
            out[k] = v
    return out


def input_structures_from_names(names: list[str], vnames: list[str]) -> dict[str, tuple[int, int]]:
    """Measured inputs' (m_r, delay_r) implied by ``<input>.b<j>`` names (contiguous j per input).

    Only the inputs named; the others' structures are searched.  A name of an input not given by
    ``--v`` is a usage error naming the fix.
    """
    per: dict[str, list[int]] = {}
    for nm in names:
        mt = _VPARAM.match(nm)
        if mt is None:
            continue
        if mt.group(1) not in vnames:
            raise UsageError(
                f"--sdp {nm}: {mt.group(1)!r} is not a measured input (--v gives "
                f"{', '.join(map(repr, vnames)) or 'none'}); add --v {mt.group(1)} or drop {nm}"
            )
        per.setdefault(mt.group(1), []).append(int(mt.group(2)))
    out = {}
    for k, js in per.items():
        js = sorted(js)
        if js != list(range(js[0], js[-1] + 1)):
            raise UsageError(
                f"--sdp: {k}'s parameters must be contiguous {k}.b<delay>..{k}.b<delay+m-1>, got "
                f"{', '.join(f'{k}.b{j}' for j in js)}; add the missing ones as {k}.b<j>=const"
            )
        out[k] = (len(js), js[0])
    return out


_VRANGE = re.compile(r"^\s*(m|delay)\s*=\s*(\d+)\s*(?::\s*(\d+))?\s*$")


def parse_v_search(text: str | None, delays: list[int]) -> dict[str, list[int]]:
    """``"m=1:2,delay=1:6"`` -> the measured inputs' grid (default m=1:2, delay = u's delay range)."""
    out = {"m": [1, 2], "delay": list(delays)}
    for part in filter(None, (q.strip() for q in (text or "").split(","))):
        mt = _VRANGE.match(part)
        if not mt:
            raise UsageError(f"--v-search: cannot read {part!r}; write e.g. m=1:2,delay=1:6")
        key, lo, hi = mt.group(1), int(mt.group(2)), int(mt.group(3) or mt.group(2))
        if hi < lo:
            raise UsageError(
                f"--v-search: empty range {part!r} (stop below start); write e.g. {key}={hi}:{lo}"
            )
        if lo < 1:
            raise UsageError(
                f"--v-search: {part!r} includes {key} = 0; a measured input needs m >= 1 and a delay of at "
                f"least one sample (Eq. 3'): write {key}=1:{max(hi, 1)}"
            )
        out[key] = list(range(lo, hi + 1))
    return out


def _input_options(u: list[str], v: list[str] | None) -> tuple[str, list[str]]:
    """Return the one manipulated input and the measured inputs of the repeated options."""
    if len(u) != 1:
        raise UsageError(
            f"--u given {len(u)} times ({', '.join(map(repr, u))}): the model has one manipulated input; "
            f"give the others as measured inputs with --v, e.g. --u {u[0]} "
            + " ".join(f"--v {x}" for x in u[1:])
        )
    vs: list[str] = []
    for item in v or []:
        for name in (x.strip() for x in item.split(",")):
            if not name:
                raise UsageError(f"--v {item!r}: an empty column name; write --v acid (repeat --v for more)")
            if name in vs:
                raise UsageError(f"--v {name!r} given twice; give each measured input once")
            vs.append(name)
    return u[0], vs


def _rows(text: str | None, size: int, option: str, path: Path) -> slice:
    """``start:stop`` (Python slice of the data rows, 0 = the first row after the header)."""
    if not text:
        return slice(None)
    mt = re.match(r"^\s*(-?\d*)\s*:\s*(-?\d*)\s*$", text)
    if not mt:
        raise UsageError(f"{option} {text!r}: write a row range as start:stop, e.g. 0:2000")
    lo = int(mt.group(1)) if mt.group(1) else None
    hi = int(mt.group(2)) if mt.group(2) else None
    sl = slice(lo, hi)
    if len(range(size)[sl]) == 0:
        raise UsageError(f"{option} {text!r} selects no rows: {path} has {size} data rows (0..{size - 1})")
    return sl


def _load(
    path: Path, u: str, y: str, rows: str | None, option: str, t: str | None = None, r: str | None = None,
    v: list[str] | None = None,
) -> tuple[np.ndarray, ...]:
    """Read the u, y (time, setpoint, measured-input) columns of a CSV file.

    Every problem is one line naming the file, the column and the row.  The arrays come back in the
    order u, y, [t], [r], then one per measured input ``v``.
    """
    import pandas as pd

    if not path.exists():
        raise UsageError(f"no such file: {path}; check the path")
    if path.is_dir():
        raise UsageError(f"{path} is a folder; give a CSV file")
    if u == y:
        raise UsageError(f"--u and --y are the same column {u!r}; the input and output must differ")
    for name in v or []:
        if name in (u, y):
            what = "--u" if name == u else "--y"
            raise UsageError(
                f"--v {name!r} is also the {what} column; a measured input must be another column"
            )
    try:
        df = pd.read_csv(path, dtype=str, keep_default_na=False)
    except pd.errors.EmptyDataError:
        raise DataError(
            f"{path} is empty; expected a header line with column names and rows of numbers"
        ) from None
    except (pd.errors.ParserError, UnicodeDecodeError) as exc:
        raise DataError(f"{path} is not a readable CSV file ({str(exc).splitlines()[0]})") from None
    cols = (u, y) + ((t,) if t is not None else ()) + ((r,) if r is not None else ()) + tuple(v or ())
    for opt, col in (("--time", t), ("--setpoint", r)):
        if col is not None and col in (u, y, *(v or ())):
            raise UsageError(f"{opt} {col!r} is also the input or output column; give another column")
    if u not in df.columns and "," in u:
        raise UsageError(
            f"--u {u!r}: {path} has no such column; --u takes one column (the manipulated input): "
            "give the others as measured inputs, e.g. --u "
            + u.split(",")[0].strip() + " " + " ".join(f"--v {x.strip()}" for x in u.split(",")[1:])
        )
    for col in cols:
        if col not in df.columns:
            what = ("--time " if col == t else "--setpoint " if col == r
                    else "--v " if col in (v or ()) and col not in (u, y) else "")
            raise UsageError(
                f"{path} has no {what}column {col!r}; columns: {', '.join(map(repr, df.columns))}"
            )
    if len(df) == 0:
        raise DataError(f"{path} has a header but no data rows")
    sub = df[list(cols)]
    blank = sub.apply(lambda c: c.str.strip() == "")
    # columns of different lengths (e.g. Cascaded Tanks' Ts column) leave trailing rows where both
    # signals are blank: drop only those at the end of the file
    both = blank.all(axis=1).to_numpy()
    last = len(both) - int(np.argmax(~both[::-1])) if (~both).any() else 0
    sub, blank = sub.iloc[:last], blank.iloc[:last]
    sl = _rows(rows, len(sub), "--rows" if option == "DATA" else "--val-rows", path)
    sub, blank = sub.iloc[sl], blank.iloc[sl]
    # the first bad row of the file is reported, whichever column it is in (not the first column's)
    first_blank = [(int(np.flatnonzero(blank[c].to_numpy())[0]), c) for c in cols
                   if blank[c].to_numpy().any()]
    if first_blank:
        i, col = min(first_blank)
        raise DataError(
            f"{path} column {col!r}: {int(blank[col].to_numpy().sum())} blank cell(s), the first on line "
            f"{sub.index[i] + 2}; fill them (interpolate) or select complete rows with --rows"
        )
    out = [pd.to_numeric(sub[col].str.strip(), errors="coerce").to_numpy(float) for col in cols]
    first_bad = [(int(np.flatnonzero(~np.isfinite(v))[0]), c) for v, c in zip(out, cols, strict=True)
                 if not np.isfinite(v).all()]
    if first_bad:
        i, col = min(first_bad)
        raise DataError(
            f"{path} column {col!r} line {sub.index[i] + 2}: {sub[col].iloc[i]!r} is not a finite "
            "number; fix or remove that row"
        )
    if out[0].size < 10:
        raise DataError(
            f"{path}: only {out[0].size} row(s) selected; identification needs a record of many samples "
            "(hundreds at least)"
        )
    return tuple(out)


def _fmt(x: Any) -> Any:
    if isinstance(x, float):
        return None if not math.isfinite(x) else x
    if isinstance(x, dict):
        return {k: _fmt(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_fmt(v) for v in x]
    if isinstance(x, np.generic):
        return _fmt(x.item())
    return x


def _check_states(states: dict[str, str]) -> None:
    """Parse every --sdp state before the estimation (whitelist parser, never eval)."""
    from pidplus.model.expr import ExprError, parse

    for name, text in states.items():
        if text.lower() == "const":
            continue
        try:
            expr = parse(text)
        except ExprError as exc:
            raise UsageError(
                f"--sdp {name}={text!r}: {exc.reason}; write e.g. {name}=y[k-1] or {name}=const"
            ) from None
        if expr.constant:
            raise UsageError(
                f"--sdp {name}={text!r} is a number, not a signal; write {name}=const or a lag such as y[k-1]"
            )
        if 0 in expr.y_lags or 0 in expr.u_lags:
            raise UsageError(
                f"--sdp {name}={text!r} uses lag 0 (y[k] or u[k]); an SDP may only depend on past "
                "samples, e.g. y[k-1]"
            )


def _check_forms(forms: dict[str, str], states: dict[str, str]) -> None:
    from pidplus.ident._fit import _parse_form

    for name, form in forms.items():
        if name not in states:
            raise UsageError(
                f"--form {name}={form}: {name} is not in --sdp ({', '.join(states)}); add it there first"
            )
        try:
            canon = _parse_form(name, form)[0]
        except DataError as exc:
            raise UsageError(
                f"--form {name}={form}: unknown form; use auto, const, linear, poly2, poly3, pwl3, rbf5 ..."
            ) from exc
        if states[name].lower() == "const" and canon not in ("const", "auto"):
            raise UsageError(
                f"--form {name}={form}, but --sdp gives {name}=const; give it a state such as {name}=y[k-1]"
            )


@contextmanager
def _status(text: str, *, off: bool = False) -> Iterator[None]:
    """Show a spinner on stderr while a slow stage runs (on a terminal only, never with ``off``)."""
    if sys.stderr.isatty() and not off:
        with err_console.status(text):
            yield
    else:
        yield


def _dc_level(y: np.ndarray) -> bool:
    """Tell whether the output has a DC level (|mean| beyond a fifth of its standard deviation)."""
    return bool(abs(float(np.mean(y))) > 0.2 * float(np.std(y)))


def _linear_checks(res: Any, bounds: dict) -> dict[str, Any]:
    from pidplus.ident._checks import check_model

    return check_model(res.to_model(), bounds, n_obs=int(res.nobs))


@app.command()
@command
def identify(
    data: Annotated[Path, typer.Argument(help="CSV file with the input and output columns")],
    u_cols: Annotated[list[str], typer.Option("--u", help="input column (one; measured inputs go in --v)")],
    y: Annotated[str, typer.Option("--y", help="output column")],
    out: Annotated[Path, typer.Option("--out", "-o", help="model file to write (TOML)")] = Path("model.toml"),
    search_spec: Annotated[str | None, typer.Option("--search", help="e.g. n=1:3,m=1:3,delay=1:6")] = None,
    sdp_spec: Annotated[str | None, typer.Option(
        "--sdp", help='e.g. "a1=y[k-3],b3=const"; with --search, "a*=y[k-1],b*=y[k-1]" fits the SDP route at '
                      'every structure of the search and keeps the best')] = None,
    form_spec: Annotated[str | None, typer.Option("--form", help="e.g. a1=poly2,b3=linear")] = None,
    criterion: Annotated[
        str,
        typer.Option(
            help="ranking criterion: sim (default: free-run RMS on --validate, else blocked 2-fold "
            "cross-validation of the estimation record), yic, rt2, aic or bic"
        ),
    ] = "sim",
    offset: Annotated[
        str,
        typer.Option(
            help="constant offset: auto (when the data have a DC level or it improves the criterion), on, off"
        ),
    ] = "auto",
    dt: Annotated[
        float | None, typer.Option(help="sampling period (s); default: from --time, else 1 (assumed)")
    ] = None,
    time_col: Annotated[
        str | None, typer.Option("--time", help="time column (s): dt = its median step, irregularity shown")
    ] = None,
    resample: Annotated[
        bool, typer.Option(help="interpolate onto a uniform grid of the median step (needs --time)")
    ] = False,
    decimate: Annotated[
        int, typer.Option(help="anti-aliased decimation by N (scipy.signal.decimate); the model's dt is N dt")
    ] = 1,
    rows: Annotated[str | None, typer.Option(help="estimation rows start:stop")] = None,
    validate: Annotated[Path | None, typer.Option(help="CSV file with validation data")] = None,
    val_u: Annotated[str | None, typer.Option(help="validation input column (default --u)")] = None,
    val_y: Annotated[str | None, typer.Option(help="validation output column (default --y)")] = None,
    val_rows: Annotated[str | None, typer.Option(help="validation rows start:stop")] = None,
    clip: Annotated[bool, typer.Option(help="clip the scheduling signals to the estimation range")] = True,
    plots: Annotated[Path | None, typer.Option(help="folder for the figures (default: beside --out)")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print a JSON summary")] = False,
    setpoint: Annotated[
        str | None,
        typer.Option(help="setpoint column of a closed-loop record: closed-loop IV with instruments from it"),
    ] = None,
    v: Annotated[
        list[str] | None,
        typer.Option("--v", help="measured-input column (repeat for more): a MISO model, Eq. 3'"),
    ] = None,
    v_search: Annotated[
        str | None,
        typer.Option("--v-search",
                     help="measured inputs' grid, e.g. m=1:2,delay=1:6 (default: delay as --search)"),
    ] = None,
) -> None:
    """Identify an SDP-TF model: structure search (SRIV), SDP estimation, parameterisation, checks.

    Without ``--sdp`` the best acceptable linear TF of the search is written. With ``--sdp`` the
    parameter names imply the structure (a1..an, b_delta..b_(delta+m-1)); each is ``const`` or
    the lagged signal it depends on. Without ``--form`` each SDP's form is chosen by the free-run
    error on a hold-out part of the record, and the linear model is kept when the SDP model is
    not better. Nothing is written when identification fails.

    With ``--v COL`` (repeatable) the model gets measured inputs (a MISO TF with a common
    denominator, Eq. 3'): their numerator orders and delays are searched over ``--v-search``
    together with u's triad (coordinate-wise, bounded; docs/identification-sriv.md).  The measured
    inputs' numerators are linear (constant parameters).  With ``--sdp`` and ``--v`` u's structure
    comes from ``--sdp``, each measured input's from its ``<input>.b<j>`` names there or, for the
    inputs not named, from the MISO search over ``--v-search`` with u's triad fixed; their
    numerator parameters are estimated alongside the SDPs (constant unless ``--sdp`` gives them a
    state, e.g. ``acid.b3=y[k-1]``).
    """
    from pidplus.ident import search, sriv
    from pidplus.ident._checks import data_bounds
    from pidplus.ident._validate import min_samples_for

    # ---- every option and the data checked before any estimation
    u, vnames = _input_options(u_cols, v)
    if vnames:
        if setpoint is not None:
            raise UsageError(
                "--setpoint with --v is not supported: the MISO route assumes an open-loop record; "
                "drop --setpoint or --v"
            )
        if search_spec is None and sdp_spec is None:
            raise UsageError("--v needs --search (e.g. n=1:3,m=1:3,delay=1:6): the MISO structure search, "
                             "or --sdp (an SDP model with measured inputs)")
    elif v_search is not None:
        raise UsageError("--v-search needs --v COL (the measured inputs whose structure it searches)")
    if search_spec is None and sdp_spec is None:
        raise UsageError(
            "give --search (linear structure search, e.g. n=1:3,m=1:3,delay=1:6), --sdp "
            "(SDP model, e.g. a1=y[k-1],b1=const), or both"
        )
    criterion = criterion.lower()
    if criterion not in ("yic", "rt2", "aic", "bic", "sim"):
        raise UsageError(f"--criterion {criterion!r}: use sim, yic, rt2, aic or bic")
    offset = offset.lower()
    if offset not in ("auto", "on", "off", "true", "false", "yes", "no"):
        raise UsageError(f"--offset {offset!r}: use auto, on or off")
    offset = {"true": "on", "yes": "on", "false": "off", "no": "off"}.get(offset, offset)
    if dt is not None and not (math.isfinite(dt) and dt > 0):
        raise UsageError(f"--dt {dt}: the sampling period must be a number > 0 (seconds)")
    if dt is not None and time_col is not None:
        raise UsageError(f"--dt {dt} and --time {time_col!r}: the time column sets dt; give one of them")
    if resample and time_col is None:
        raise UsageError("--resample needs --time COL (the sample times to interpolate from)")
    if decimate < 1:
        raise UsageError(f"--decimate {decimate}: give a whole number N >= 1 (1: no decimation)")
    if setpoint is not None and (sdp_spec is not None or search_spec is None):
        raise UsageError(
            "--setpoint works with --search (a linear closed-loop IV model); the SDP route (--sdp) "
            "assumes an open-loop record"
        )
    if setpoint is not None and (decimate > 1 or resample):
        raise UsageError(
            "--setpoint cannot be combined with --decimate or --resample yet; give the record as is"
        )
    if out.suffix.lower() != ".toml":
        raise UsageError(f"--out {out}: the model file must end in .toml")
    ranges = parse_search(search_spec) if search_spec is not None else None
    vgrid = (parse_v_search(v_search, ranges["delay"] if ranges is not None else list(range(1, 7)))
             if vnames else None)
    states: dict[str, str] | None = None
    forms: dict[str, str] | None = None
    v_fixed: dict[str, tuple[int, int]] = {}
    sdp_v_note: str | None = None
    wild: dict[str, str] | None = None
    if sdp_spec is not None:
        states = parse_assignments(sdp_spec, "--sdp")
        _check_states(states)
        if "a*" in states or "b*" in states:
            if ranges is None:
                raise UsageError('--sdp with a*/b* gives the states of every parameter of the orders '
                                 '--search tries: add --search, e.g. --search n=1:2,m=1:2,delay=1:3')
            if vnames:
                raise UsageError("--sdp with a*/b* searches u's orders without measured inputs: name the "
                                 "parameters (e.g. a1=y[k-1],b1=y[k-1]) with --v")
            count = len(ranges["n"]) * len(ranges["m"]) * len(ranges["delay"])
            if count > SDP_SEARCH_MAX:
                raise UsageError(f"--sdp with a*/b*: --search gives {count} structures, each a whole SDP "
                                 f"fit; narrow n, m and delay to at most {SDP_SEARCH_MAX} (e.g. "
                                 "n=1:2,m=1:2,delay=1:2)")
            wild = states
            states = expand_wildcards(wild, 1, 1, 1)  # replaced by the search's structures below
        n, m, d = structure_from_names([k for k in states if k != "offset" and "." not in k])
        v_fixed = input_structures_from_names(list(states), vnames)
        if vnames:
            # u's triad from --sdp; the measured inputs named there fixed, the others searched
            if ranges is not None:
                sdp_v_note = (f"--sdp with --v: u's structure {{{n}, {m}, {d}}} comes from --sdp; --search "
                              "only sets the measured inputs' default delay range")
            ranges = {"n": [n], "m": [m], "delay": [d]}
        forms = parse_assignments(form_spec, "--form") if form_spec else None
        if forms and wild is not None:
            raise UsageError("--form names parameters of one structure; with --sdp a*/b* the structure is "
                             "searched and the forms are chosen by cross-validation: drop --form")
        if forms:
            _check_forms(forms, states)
    elif form_spec is not None:
        raise UsageError("--form needs --sdp (the forms of the state-dependent parameters)")
    from pidplus.ident._validate import check_measured, prepare_sampling

    loaded = _load(data, u, y, rows, "DATA", time_col, setpoint, vnames)
    rr = loaded[2 + int(time_col is not None)] if setpoint is not None else None
    v_raw = dict(zip(vnames, loaded[len(loaded) - len(vnames):], strict=True)) if vnames else {}
    if v_raw:  # a constant or duplicated measured input: one line naming it and the fix
        check_measured(v_raw, loaded[0].size, u=loaded[0])
    uu, yy, sampling = prepare_sampling(
        loaded[0], loaded[1], t=loaded[2] if time_col else None, dt=dt, resample=resample, decimate=decimate
    )
    vv = {k: prepare_sampling(x, loaded[1], t=loaded[2] if time_col else None, dt=dt, resample=resample,
                              decimate=decimate)[0] for k, x in v_raw.items()}
    dt = sampling.dt
    val: tuple[Any, ...] | None = None
    if validate is not None:
        vl = _load(validate, val_u or u, val_y or y, val_rows, "--validate", time_col, v=vnames)
        vu, vy, vs = prepare_sampling(
            vl[0], vl[1], t=vl[2] if time_col else None, dt=None if time_col else dt / decimate,
            resample=resample, decimate=decimate,
        )
        if time_col and abs(vs.dt - dt) > 0.02 * dt:
            raise DataError(
                f"{validate}: the validation record's median step gives dt = {vs.dt:.4g}, but the "
                f"estimation record's is {dt:.4g}; identify and validate at the same sampling"
            )
        val = (vu, vy)
        if vnames:
            vraw_val = dict(zip(vnames, vl[len(vl) - len(vnames):], strict=True))
            check_measured(vraw_val, vl[0].size, u=vl[0])
            val = (vu, vy, {k: prepare_sampling(x, vl[1], t=vl[2] if time_col else None,
                                                dt=None if time_col else dt / decimate, resample=resample,
                                                decimate=decimate)[0] for k, x in vraw_val.items()})
    elif val_u or val_y or val_rows:
        raise UsageError("--val-u/--val-y/--val-rows need --validate FILE (it may be the same file as DATA)")
    # the search's ranking column: the validation figure on --validate, else cross-validation
    rank_by = criterion if criterion != "sim" else ("sim" if val is not None else "cv")
    from pidplus.ident._validate import check_io

    uu, yy = check_io(uu, yy)  # constant input/output etc.: DataError naming the signal
    if vv:
        vv = check_measured(vv, uu.size, u=uu)
    biggest = (max(ranges["n"]), max(ranges["m"]), max(ranges["delay"])) if ranges else (n, m, d)
    need = min_samples_for(*biggest, biggest[0] + biggest[1] + 1) + 20
    if uu.size < need:
        raise DataError(
            f"{data}: {uu.size} samples are too few for the structure {{{biggest[0]}, {biggest[1]}, "
            f"{biggest[2]}}}; give at least {need} rows or smaller orders"
        )
    plots = plots or out.parent
    summary: dict[str, Any] = {"data": str(data), "samples": int(uu.size), "criterion": criterion}
    notes: list[str] = list(sampling.notes)
    if sdp_v_note is not None:
        notes.append(sdp_v_note)
    summary["sampling"] = sampling.as_dict()
    from pidplus.ident._validate import oversampling

    tau_s, dec_hint = oversampling(uu, yy)
    advice_dec = f"--decimate {dec_hint * decimate}, " if dec_hint > 1 else ""
    if dec_hint > 1:
        notes.append(
            f"the record looks over-sampled: the dominant time constant is about {tau_s:.0f} samples; "
            "low orders resolve such slow poles poorly (all near z = 1): try "
            f"--decimate {dec_hint * decimate}"
        )
    if criterion == "sim" and val is None:
        notes.append(
            "no --validate: structures and forms are ranked by blocked 2-fold cross-validation "
            "of the estimation record (each contiguous half fitted, the other scored by its free run)"
        )
    bounds = data_bounds(uu, yy)

    # ---- offset: auto includes it when the output has a DC level, else when it improves the fit
    dc = _dc_level(yy)
    if offset == "auto":
        use_offset = dc
        why = "the output has a DC level" if dc else "the output has no DC level"
    else:
        use_offset = offset == "on"
        why = "--offset " + offset
        if not use_offset and dc:
            notes.append("the output has a DC level but --offset off: expect an integrator-like fit")

    # ---- closed-loop records: recognised, and with --setpoint estimated by closed-loop IV
    from pidplus.ident._closedloop import cliv, closed_loop_check

    fb = closed_loop_check(uu, yy)
    summary["closed_loop"] = {"setpoint": setpoint, "z": fb["z"], "lag": fb["lag"],
                              "detected": fb["closed_loop"]}
    closed_hint = ""
    if setpoint is not None:
        notes.append(
            f"closed-loop record (--setpoint {setpoint}): the plant is estimated by closed-loop IV with "
            "instruments from the setpoint, so an unstable plant is identified as unstable"
        )
    elif fb["closed_loop"]:
        closed_hint = "; the record looks closed-loop: give --setpoint COL if the setpoint was recorded"
        notes.append(
            f"the record looks closed-loop: the input reacts to past output disturbances (correlation "
            f"{fb['z']:.3g} standard errors at lag {fb['lag']}); an open-loop model of it describes "
            "the loop, not the plant (an unstable plant comes out stable): give --setpoint COL"
        )

    table = None
    best = None
    closed_res = None
    miso: dict[bool, Any] = {}  # offset -> the MISO structure search
    if setpoint is not None and ranges is not None:
        assert rr is not None
        cands = []
        for ni in ranges["n"]:
            for mi in ranges["m"]:
                for di in ranges["delay"]:
                    try:
                        cands.append(cliv(uu, yy, rr, ni, mi, di, offset=use_offset))
                    except (DataError, np.linalg.LinAlgError) as exc:
                        last_err = exc
        if not cands:
            raise DataError(f"closed-loop IV failed for every structure: {last_err}")
        closed_res = min(cands, key=lambda c: c.bic)
        ranges = None  # no open-loop search
    if ranges is not None:

        def run_search(off: bool) -> Any:
            if vv:
                from pidplus.ident import search_miso

                assert vgrid is not None
                with _status("MISO structure search (coordinate-wise over u and the measured inputs)",
                             off=as_json):
                    try:
                        gm = {k: [v_fixed[k][0]] if k in v_fixed else vgrid["m"] for k in vv}
                        gd = {k: [v_fixed[k][1]] if k in v_fixed else vgrid["delay"] for k in vv}
                        ms = search_miso(uu, yy, vv, n=ranges["n"], m=ranges["m"], delay=ranges["delay"],
                                         v_m=gm, v_delay=gd, criterion=rank_by,
                                         validate=val, offset=off, dt=dt, n_jobs=None)  # type: ignore[arg-type]
                    except DataError as exc:
                        raise DataError(f"{exc}{closed_hint}") from None
                miso[off] = ms
                return ms.table
            with _status(
                f"SRIV structure search ({len(ranges['n']) * len(ranges['m']) * len(ranges['delay'])} fits)",
                off=as_json,
            ):
                return search(uu, yy, criterion=rank_by, offset=off, dt=dt, validate=val,
                              n=ranges["n"], m=ranges["m"], delay=ranges["delay"])

        table = run_search(use_offset)
        if offset == "auto" and not use_offset:
            alt = run_search(True)
            if alt["ok"].any() and (not table["ok"].any() or _better(alt.iloc[0], table.iloc[0], rank_by)):
                table, use_offset, why = alt, True, f"it improves {rank_by}"
        ok = table[table["ok"]]
        summary["search"] = table.head(10).to_dict(orient="records")
        if not as_json:
            _print_table(table, rank_by)
        if vv:
            ms = miso[use_offset]
            hist = [{**h, "inputs": {k: list(x) for k, x in h["inputs"].items()}} for h in ms.history]
            summary["miso_search"] = {"inputs": {k: list(x) for k, x in ms.inputs.items()},
                                      "n_fits": ms.n_fits, "sweeps": ms.sweeps, "converged": ms.converged,
                                      "history": hist}
            if not as_json:
                console.print(ms.summary(), markup=False, highlight=False, soft_wrap=True)
            if not ms.converged:
                notes.append(
                    f"the MISO structure search did not settle in {ms.sweeps} sweeps; the last structure "
                    "is used (narrow --search / --v-search)"
                )
        if ok.empty:
            reasons = _reason_counts(table)
            raise DataError(
                f"no acceptable structure among {len(table)} candidates ({reasons}); try "
                + advice_dec
                + ("--offset on, " if not use_offset else "")
                + "a shorter delay range, smaller orders, or more (and more exciting) data"
                + closed_hint
            )
        best = ok.iloc[0]
        if float(best["rt2"]) < RT2_NONE:
            raise DataError(
                f"no candidate explains the data: the best R_T^2 is {float(best['rt2']):.3g} (the output "
                f"hardly depends on the input {u!r}); check the columns, the delay range and the excitation"
            )

    if closed_res is not None:
        n, m, d = closed_res.n, closed_res.m, closed_res.delay
        model = closed_res.to_model(dt=dt, name=f"identified from {data.name} (closed-loop IV)")
        from pidplus.ident._checks import check_model

        checks = check_model(model, bounds, n_obs=int(uu.size))
        summary.update({"structure": [n, m, d], "bic": closed_res.bic, "method": "closed-loop IV"})
        if not checks["stable"]:
            notes.append(
                f"the plant is open-loop unstable (largest pole {checks['max_pole']:.4g}): a model for "
                "control design; its free run diverges"
            )
        if not as_json:
            console.print(closed_res.summary(), markup=False, highlight=False, soft_wrap=True)
    elif states is None:
        assert best is not None
        n, m, d = int(best["n"]), int(best["m"]), int(best["delay"])
        vin = miso[use_offset].inputs if vv else None
        res = sriv(uu, yy, n, m, d, offset=use_offset, dt=dt, warn=False, v=vv or None, inputs=vin)
        model = res.to_model(dt=dt)
        checks = _linear_checks(res, bounds)
        summary.update({"structure": [n, m, d], "rt2": res.rt2, "yic": res.yic})
        if vin:
            summary["inputs"] = {k: {"m": mr, "delay": dr} for k, (mr, dr) in vin.items()}
            notes.append(
                "measured inputs " + ", ".join(vin) + ": a linear MISO TF with a common denominator "
                "(MISO SRIV, then its output-error refinement where better); their numerators are "
                "constant parameters (give --sdp for state-dependent ones)"
            )
        if not as_json:
            console.print(res.summary(), markup=False, highlight=False, soft_wrap=True)
        # SRIV, then its output-error refinement where that is better on the selection data (the
        # validation record, else the estimation record: both models have the same parameters)
        oe_model, lin_figs = _oe_refinement(uu, yy, (n, m, d), use_offset, dt, model, val, vv or None, vin)
        summary["linear"] = lin_figs
        if oe_model is not None:
            where = "validation" if val is not None else "estimation"
            notes.append(
                f"output-error refinement of SRIV kept: {where} RMS {lin_figs['oe']:.6g} against "
                f"{lin_figs['sriv']:.6g} for SRIV"
            )
            model = oe_model
            from pidplus.ident._checks import check_model

            checks = check_model(model, bounds, n_obs=int(uu.size))
    else:
        if wild is not None:  # the SDP route over the search's orders, the delay the linear search's
            assert ranges is not None
            n, m, d, states, sdp_table, searched = _sdp_structure_search(
                uu, yy, wild, ranges, use_offset, val, dt, data.name, clip, criterion, as_json)
            summary["sdp_search"] = sdp_table
            notes.append(
                f"SDP structure search ({len(sdp_table)} structures {{n, m, delay}}, by n and m = n first; a "
                f"later one is kept only when it beats the one kept by {100 * SDP_ORDER_MARGIN:g} %): "
                + ", ".join(f"{{{r['n']}, {r['m']}, {r['delay']}}} {r['score']:.4g}"
                            + ("" if r["sdp"] else " (linear)")
                            + (f" ({r['lead_const']} constant)" if "lead_const" in r else "")
                            for r in sdp_table))
        if (
            wild is None
            and ranges is not None
            and best is not None
            and (n, m, d) != (int(best["n"]), int(best["m"]), int(best["delay"]))
        ):
            notes.append(
                f"--sdp implies {{{n}, {m}, {d}}}; the search ranked "
                f"{{{int(best['n'])}, {int(best['m'])}, {int(best['delay'])}}} first"
            )
        if "offset" in states:
            use_offset, why = True, "--sdp gives an offset state"
        st = {k: v for k, v in states.items() if v.lower() != "const"}
        vin = miso[use_offset].inputs if vv else None
        if vin:
            summary["inputs"] = {k: {"m": mr, "delay": dr} for k, (mr, dr) in vin.items()}
            how = ("from --sdp" if set(v_fixed) == set(vin)
                   else f"by the MISO search with u's triad {{{n}, {m}, {d}}} fixed")
            notes.append(
                "measured inputs " + ", ".join(f"{k} {{m={mr}, delay={dr}}}" for k, (mr, dr) in vin.items())
                + f" (structure {how}): their numerators are estimated with the SDPs (constant unless "
                "--sdp gives them a state)"
            )
        result, model = searched if wild is not None else _sdp_route(  # the search fitted it already
            uu, yy, (n, m, d), st, use_offset, val, dt, data.name, clip, criterion, quiet=as_json,
            forms=forms, v=vv or None, inputs=vin or None)
        ident = model.meta["identification"]
        checks = ident["checks"]
        notes.extend(ident.get("notes", []))
        summary["structure"] = [n, m, d]
        summary.update(
            {
                k: ident.get(k)
                for k in ("rt2", "rt2_val", "rms", "rms_val", "diverged_val", "forms", "selection", "se")
            }
        )
        if not as_json:
            console.print(result.summary(), markup=False, highlight=False, soft_wrap=True)
        if ident.get("diverged_val"):
            raise DataError(
                "the identified model diverges on the validation input (its free run leaves the data "
                "range); try --form const or linear, --offset on, or a different state"
            )
        if ident.get("diverged"):
            raise DataError(
                "the identified model diverges on its own estimation input; try --form const or linear"
            )
    if not model.is_linear:
        model = _with_bounds(model, bounds, clip)
    summary["offset"] = {"used": use_offset, "why": why}
    summary["checks"] = checks
    if val is not None:
        # the one validation figure, of the model exactly as written (pidplus.ident.validate)
        from pidplus.ident._checks import validate as validate_fig

        vr = validate_fig(model, *val)
        summary["rms_val"], summary["rt2_val"], summary["diverged_val"] = vr.rms, vr.rt2, vr.diverged
        summary["validation"] = vr.as_dict()
    if not checks["stable"] and closed_res is None:
        raise DataError(
            f"the identified model is not usable: {'; '.join(checks['warnings'])}; try "
            "--offset on, smaller orders or another --sdp state"
        )
    if checks["integrator"] or checks["cancellation"]:
        raise DataError(f"the identified model is not usable: {'; '.join(checks['warnings'])}")
    notes.extend(w for w in checks["warnings"] if w not in notes)
    model.meta.setdefault("identification", {})["checks"] = checks
    model.meta["identification"]["offset"] = {"used": use_offset, "why": why}

    vin_txt = "".join(f", {k} {{m, delay}} = {{{mr}, {dr}}}" for k, (mr, dr) in
                      (miso[use_offset].inputs.items() if vv and use_offset in miso else []))
    choice = (
        f"chose {{n, m, delay}} = {{{n}, {m}, {d}}}{vin_txt}, "
        f"offset {'on' if use_offset else 'off'} ({why}), "
        + (
            "ranked by BIC of the closed-loop IV fits"
            if closed_res is not None
            else (f"ranked by {rank_by}" if states is None
                  else ("by the SDP structure search" if wild is not None else "structure from --sdp"))
        )
    )
    if states is not None:
        fm = model.meta["identification"].get("forms", {})
        choice += ", forms " + ", ".join(f"{k}={v}" for k, v in fm.items() if k != "offset")
    if "rms_val" in summary and summary["rms_val"] is not None:
        choice += (
            f", validation RMS {summary['rms_val']:.4g} (free run from the first "
            f"{summary['validation']['K']} measured outputs)"
        )
    summary["choice"] = choice
    summary["notes"] = notes

    # ---- only now: files
    plots.mkdir(parents=True, exist_ok=True)
    if states is not None:
        sdp_png = plots / f"{out.stem}-sdp.png"
        result.plot(sdp_png)
        summary["sdp_figure"] = str(sdp_png)
    fit_png = plots / f"{out.stem}-fit.png"
    _plot_fit(model, uu, yy, val, fit_png, vv or None)
    summary["fit_figure"] = str(fit_png)
    path = model.save(out)
    summary["model"] = str(path)
    summary["model_text"] = model.describe()
    for note in notes:
        err_console.print(f"note: {note}", markup=False, highlight=False, soft_wrap=True)
    err_console.print(choice, markup=False, highlight=False, soft_wrap=True)
    if as_json:
        typer.echo(json.dumps(_fmt(summary), indent=2, default=float))
    else:
        console.print(model.describe(), markup=False, highlight=False, soft_wrap=True)
        figs = [str(fit_png)] + ([summary["sdp_figure"]] if states is not None else [])
        console.print(
            f"model: {path}\nfigures: {', '.join(figs)}", markup=False, highlight=False, soft_wrap=True
        )


#: relative improvement of the selection RMS that a larger SDP structure needs over every smaller one
SDP_ORDER_MARGIN = 0.05


def _sdp_route(
    uu: np.ndarray, yy: np.ndarray, triad: tuple[int, int, int], states: dict[str, str], offset: bool,
    val: tuple[Any, ...] | None, dt: float, name: str, clip: bool, criterion: str | None, *, quiet: bool,
    forms: dict[str, str] | None = None, v: dict[str, np.ndarray] | None = None,
    inputs: dict[str, tuple[int, int]] | None = None, label: str = "",
) -> tuple[Any, Any]:
    """Run the SDP route at one structure: back-fitting (``sdp``), then forms and refinement (``fit``).

    ``states``: the non-constant ones.  ``label`` prefixes the two spinner texts (the search's
    structure); ``quiet`` (``--json``) shows none.
    """
    from pidplus.ident import fit
    from pidplus.ident._sdp import sdp

    with _status(f"{label}SDP estimation (KF/FIS back-fitting, ML NVRs)", off=quiet):
        result = sdp(uu, yy, triad, states=states, offset=offset, v=v, inputs=inputs)
    with _status(f"{label}SDP parameterisation (forms by hold-out simulation error)", off=quiet):
        model = fit(result, forms=forms, validate=val, dt=dt, name=f"identified from {name}", clip=clip,
                    folds=2 if criterion == "sim" else 1)
    return result, model


def _sdp_structure_search(
    uu: np.ndarray, yy: np.ndarray, wild: dict[str, str], ranges: dict[str, list[int]], use_offset: bool,
    val: tuple[Any, ...] | None, dt: float, name: str, clip: bool, criterion: str | None,
    quiet: bool,
) -> tuple[int, int, int, dict[str, str], list[dict[str, Any]], tuple[Any, Any]]:
    """Fit the SDP route at every structure of ``ranges``: the chosen one, the table, its fit.

    Each structure's states are :func:`expand_wildcards` of ``wild``; its score is the route's own
    selection figure of the model it returns (``final_rms``: the validation RMS with ``--validate``,
    else the blocked 2-fold cross-validation RMS; the same blocks for every structure).  A model the
    route's checks refuse (unstable, an integrator, a near pole-zero cancellation) scores inf.

    With m >= 2, when the route returns the linear model or one whose local linearisation has an
    inverse response the record does not show (:func:`pidplus.ident._fit._inverse_response`), the
    structure is refitted with its leading b constant (the remedy that note names) and that fit is
    used when it is an SDP model.

    The walk: by n, and for each n the numerator order m = n first (a continuous plant of order n
    sampled under a zero-order hold has n numerator terms: its sampling zeros; the coupled tanks'
    m = 1 model fits as well as m = 2 and its margin-scheduled design has Ms 4.87 on the plant
    against 1.6 on the model), then the others by m, then the delay.  A later structure replaces
    the kept one only when its score is below (1 - :data:`SDP_ORDER_MARGIN`) times the kept one's:
    parsimony, as the linear route's margin.  The delay is searched too: the linear search's
    delay is a linear model's (on the heat exchanger it ranks delay 2 first; the SDP route's best
    is delay 1).
    """
    import math

    def one(n: int, m: int, d: int, st: dict[str, str]) -> dict[str, Any]:
        row: dict[str, Any] = {"n": n, "m": m, "delay": d, "score": math.inf, "sdp": False}
        try:
            res, mdl = _sdp_route(uu, yy, (n, m, d), {k: v for k, v in st.items() if v.lower() != "const"},
                                  use_offset or "offset" in st, val, dt, name, clip, criterion, quiet=quiet,
                                  label=f"structure {{{n}, {m}, {d}}}: ")
        except (DataError, ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
            return {**row, "error": str(exc).splitlines()[0][:200]}
        ident = mdl.meta["identification"]
        ck = ident.get("checks", {})
        row["sdp"] = not mdl.is_linear
        if not ck.get("stable", True) or ck.get("integrator") or ck.get("cancellation"):
            return {**row, "error": "; ".join(ck.get("warnings", [])) or "not usable"}
        if ident.get("diverged") or ident.get("diverged_val"):  # the route would refuse it as the answer
            return {**row, "error": "its free run diverges on the " + (
                "validation" if ident.get("diverged_val") else "estimation") + " input"}
        score = float(ident.get("selection", {}).get("final_rms", math.nan))
        if val is not None and ident.get("rms_val") is not None:
            score = float(ident["rms_val"])
        return {**row, "score": score if math.isfinite(score) else math.inf, "forms": ident.get("forms", {}),
                "inverse": ident.get("inverse_response") is not None, "states": st, "_fit": (res, mdl)}

    grid = sorted(((n, m, d) for n in ranges["n"] for m in ranges["m"] for d in ranges["delay"]),
                  key=lambda p: (p[0], p[1] != p[0], p[1], p[2]))
    rows: list[dict[str, Any]] = []
    for n, m, d in grid:
        st = expand_wildcards(wild, n, m, d)
        row = one(n, m, d, st)
        lead = f"b{d}"
        if m >= 2 and st.get(lead, "const").lower() != "const" and (not row["sdp"] or row.get("inverse")):
            alt = one(n, m, d, {**st, lead: "const"})
            if alt["sdp"] and math.isfinite(alt["score"]) and not alt.get("inverse"):
                row = {**alt, "lead_const": lead}
        rows.append(row)
    kept: dict[str, Any] | None = None
    for r in rows:
        better = kept is None or r["score"] < (1.0 - SDP_ORDER_MARGIN) * kept["score"]
        if math.isfinite(r["score"]) and better:
            kept = r
    if kept is None:
        raise DataError(
            "the SDP structure search found no acceptable model at any order of --search ("
            + "; ".join(f"{{{r['n']}, {r['m']}, {r['delay']}}}: {r.get('error', 'no score')}" for r in rows)
            + "); try other states, --offset on, or the linear route (--search without --sdp)")
    kept["chosen"] = True
    fitted, states = kept.pop("_fit"), kept.pop("states")
    for r in rows:
        r.pop("_fit", None)
        r.pop("states", None)
    return int(kept["n"]), int(kept["m"]), int(kept["delay"]), states, rows, fitted


def _oe_refinement(
    u: np.ndarray, y: np.ndarray, triad: tuple[int, int, int], offset: bool, dt: float, sriv_model: Any,
    val: tuple[Any, ...] | None, v: dict[str, np.ndarray] | None = None,
    inputs: dict[str, tuple[int, int]] | None = None,
) -> tuple[Any, dict[str, Any]]:
    """Refine the SRIV model on the output error (``fit`` on a constant-parameter ``sdp``).

    With measured inputs (``v``, ``inputs``) the MISO SRIV model, all numerators refined together.

    Returns (the OE model if it is better than SRIV on the selection data, else None; figures).
    """
    from pidplus.ident._checks import validate as validate_fig
    from pidplus.ident._fit import fit
    from pidplus.ident._sdp import sdp

    sel = val if val is not None else ((u, y, v) if v else (u, y))
    f_sriv = validate_fig(sriv_model, *sel).rms
    try:
        oe = fit(sdp(u, y, triad, states={}, offset=offset, v=v, inputs=inputs), dt=dt, name=sriv_model.name)
    except (DataError, ValueError, ArithmeticError, np.linalg.LinAlgError):
        return None, {"sriv": f_sriv, "oe": None, "chosen": "sriv"}
    f_oe = validate_fig(oe, *sel).rms
    better = bool(np.isfinite(f_oe) and f_oe < f_sriv)
    return (oe if better else None), {"sriv": f_sriv, "oe": f_oe, "chosen": "oe" if better else "sriv"}


_REASONS = (
    ("pole at z = 1", "pole at z = 1 (integrator)"),
    ("zero at z = 1", "zero at z = 1"),
    ("cancellation", "near pole-zero cancellation"),
    ("converge", "not converged"),
    ("unstable", "unstable denominator"),
    ("failed", "fit failed"),
    ("non-finite", "non-finite criteria"),
)


def _reason_counts(table: Any) -> str:
    """Why the candidates failed, as 'reason in k of N' (one line)."""
    counts: dict[str, int] = {}
    for msg, ok in zip(table["message"], table["ok"], strict=True):
        if ok:
            continue
        text = str(msg).lower()
        hit = [label for key, label in _REASONS if key in text] or ["flagged"]
        for label in dict.fromkeys(hit):
            counts[label] = counts.get(label, 0) + 1
    n = len(table)
    return ", ".join(f"{label} in {k} of {n}" for label, k in sorted(counts.items(), key=lambda kv: -kv[1]))


def _better(a: Any, b: Any, criterion: str) -> bool:
    from pidplus.ident._search import CRITERIA

    va, vb = float(a[criterion]), float(b[criterion])
    if criterion in ("sim", "cv"):
        # a free-run error: the extra parameter must earn its place by the linear-floor margin
        from pidplus.ident._fit import LINEAR_MARGIN

        return va < (1.0 - LINEAR_MARGIN) * vb
    return va < vb if CRITERIA[criterion] else va > vb


def _with_bounds(model: Any, bounds: dict, clip: bool) -> Any:
    if model.bounds is not None:
        return model
    from pidplus.model import SDPModel

    d = model.to_dict()
    d["model"]["bounds"] = {k: list(v) for k, v in bounds.items()}
    d["model"]["clip"] = clip
    return SDPModel.from_dict(d)


def _print_table(table: Any, criterion: str) -> None:
    """Print the ranked candidates: acceptable ones first, the others with the reason.

    The last column holds the estimator's remarks: for a rejected fit (ok False) the reason, for an
    accepted one what was noticed on the way (e.g. roots reflected during the iterations).
    """
    import shutil

    cols = ("n", "m", "delay", "yic", "rt2", "aic", "bic", "sim", "cv", "ok")
    head = table.head(10)
    width = shutil.get_terminal_size((100, 20)).columns
    rows = [
        [f"{r[c]:.4g}" if isinstance(r[c], float) else str(r[c]) for c in cols] + [str(r["message"])]
        for _, r in head.iterrows()
    ]
    if width < 100 or not sys.stdout.isatty():
        # plain layout: never truncates a number
        console.print(
            f"structure search, ranked by {criterion} (acceptable fits first)", markup=False, highlight=False
        )
        console.print(
            "  ".join(f"{c:>7}" for c in cols) + "  remarks (why not ok, when ok is False)",
            markup=False, highlight=False, soft_wrap=True,
        )
        for r in rows:
            console.print(
                "  ".join(f"{v:>7}" for v in r[:-1]) + "  " + r[-1],
                markup=False,
                highlight=False,
                soft_wrap=True,
            )
        return
    from rich.markup import escape
    from rich.table import Table

    t = Table(title=f"structure search, ranked by {criterion} (acceptable fits first)")
    for c in cols:
        t.add_column(c, justify="right", no_wrap=True)
    t.add_column("remarks (why not ok, when ok is False)", overflow="fold")
    for r in rows:
        t.add_row(*(escape(v) for v in r))
    console.print(t)


def _plot_fit(model: Any, u: np.ndarray, y: np.ndarray, val: tuple | None, path: Path,
              v: dict[str, np.ndarray] | None = None) -> None:
    """Model output (free-run simulation) against the data, estimation and validation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sets: list[tuple[str, np.ndarray, np.ndarray, Any]] = [("estimation", u, y, v)]
    if val is not None:
        sets.append(("validation", val[0], val[1], val[2] if len(val) > 2 else None))
    fig, axes = plt.subplots(len(sets), 1, figsize=(9, 3.2 * len(sets)), squeeze=False)
    from pidplus.ident._checks import validate as validate_fig

    for ax, (label, uu, yy, vv) in zip(axes[:, 0], sets, strict=True):
        vr = validate_fig(model, uu, yy, vv)
        ys = vr.y_sim
        t = np.arange(yy.size) * model.dt
        ax.plot(t, yy, "k", lw=1.0, label="data")
        lab = f"model (free run from the first {vr.K} outputs), RMS {vr.rms:.4g}"
        ax.plot(t, ys, "C1", lw=1.2, label=lab)
        ax.set_title(label)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
