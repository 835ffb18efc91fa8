"""Self-contained HTML evaluation reports and the plain-language findings they contain.

:func:`write_html` renders one or more :class:`~pidplus.evaluation._comparison.Comparison` (and optionally
:class:`RobustnessResult`) into a single HTML file that needs nothing else: the
figures are embedded as base64 PNG (``data:image/png;base64,...``), the style sheet is inline, and
there are no scripts and no external links.

:func:`findings` turns a comparison's table into sentences.  Every sentence is computed from the
numbers of that run (with fixed tolerances: 5 % relative on IAE/ISE/settling time/TV(u), 0.5
percentage points on overshoot, band and saturation); nothing is asserted that the table does not
show.  The "why" offered is limited to what the run also measured: the step test's normalised dead
time tau = L/(L+T), the relay's samples per period, the spread of the scheduled SDP gains, and the
re-run of an oscillating PID without its derivative action (``Comparison.diagnostics``).
"""

from __future__ import annotations

import base64
import html
import io
import math
from collections.abc import Mapping, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "json_clean", "findings", "render_html", "write_html", "fmt", "SDP", "LINEAR", "METRICS",
    "METRIC_LABELS",
]

#: display names of the two SDP-PID+ variants in tables and findings
SDP = "SDP-PID+"
LINEAR = "PID+ (linear)"
#: metric columns of the comparison table (keys of :func:`pidplus.sim._simulation.metrics`)
METRICS: tuple[str, ...] = (
    "iae", "ise", "overshoot_pct", "settling_time", "inside_band_pct", "tv_u", "saturated_pct",
)
#: human-readable metric names
METRIC_LABELS: dict[str, str] = {
    "iae": "IAE",
    "ise": "ISE",
    "overshoot_pct": "overshoot (%)",
    "settling_time": "settling time (s)",
    "inside_band_pct": "inside band (%)",
    "tv_u": "TV(u)",
    "saturated_pct": "saturated (%)",
}


def json_clean(v: Any) -> Any:
    """Make a value strict-JSON ready, recursively (the one cleaner of the package).

    NaN/inf -> None, numpy scalars and arrays -> Python floats/ints/lists, tuples -> lists,
    mapping keys -> str.

    Parameters
    ----------
    v : object

    Returns
    -------
    object

    Examples
    --------
    >>> json_clean({"a": float("nan"), "b": (1, 2.5)})
    {'a': None, 'b': [1, 2.5]}
    """
    if isinstance(v, dict):
        return {str(k): json_clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [json_clean(x) for x in v]
    if isinstance(v, np.ndarray):
        return json_clean(v.tolist())
    if hasattr(v, "item") and not isinstance(v, str):
        try:
            v = v.item()
        except (TypeError, ValueError):
            return str(v)
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


REL_TOL = 0.05
ABS_TOL = 0.5  # percentage points
_LOWER_BETTER = ("iae", "ise", "settling_time", "tv_u", "overshoot_pct", "saturated_pct")
_PCT = ("overshoot_pct", "saturated_pct", "inside_band_pct")


def fmt(v: Any, digits: int = 4) -> str:
    """Format a number with ``digits`` significant digits (``"n/a"`` for NaN/None, thousands grouped)."""
    if v is None:
        return "n/a"
    try:
        x = float(v)
    except (TypeError, ValueError):
        return str(v)
    if not math.isfinite(x):
        return "n/a"
    if x == 0:
        return "0"
    mag = math.floor(math.log10(abs(x)))
    if mag >= digits - 1:
        return f"{x:,.0f}"
    if mag >= -3:
        return f"{x:,.{max(digits - 1 - mag, 0)}f}"
    return f"{x:.{digits - 1}e}"


def _as_good(metric: str, pid: float, ref: float) -> bool:
    """Tell whether ``pid`` is as good as or better than ``ref`` on ``metric`` (within the tolerances)."""
    if not math.isfinite(pid):
        return False
    if not math.isfinite(ref):
        return True  # e.g. SDP-PID+ never settled
    if metric == "inside_band_pct":
        return pid >= ref - ABS_TOL
    if metric in _PCT:
        return pid <= ref + ABS_TOL
    return pid <= ref * (1 + REL_TOL) + 1e-12


def _rel(a: float, b: float) -> str:
    if not (math.isfinite(a) and math.isfinite(b)) or b == 0:
        return ""
    return f", {100 * (a - b) / abs(b):+.0f} %"


def _mval(metric: str, v: float, dt_unit: str = "s") -> str:
    if metric in _PCT:
        return f"{fmt(v, 3)} %" if math.isfinite(v) else "n/a"
    if metric == "settling_time":
        return f"{fmt(v)} {dt_unit}" if math.isfinite(v) else "never (within the window)"
    return fmt(v)


_NAMES = {
    "iae": "IAE", "ise": "ISE", "overshoot_pct": "overshoot", "settling_time": "settling time",
    "inside_band_pct": "time inside the band", "tv_u": "actuator movement TV(u)",
    "saturated_pct": "time at the actuator limits",
}


def _oscillates(row: Any, ref_tv: float) -> bool:
    return (row["status"] == "ok" and not math.isfinite(row["settling_time"])
            and math.isfinite(ref_tv) and row["tv_u"] > 5 * ref_tv)


#: statuses of a run that completed (its figures are reported; "outside data" is flagged separately)
_RAN = ("ok", "outside data")


def findings(c: Any) -> list[str]:
    """Plain-language findings of one comparison, derived from its numbers.

    Parameters
    ----------
    c : Comparison
        A result of :func:`pidplus.evaluation._comparison.compare`.

    Returns
    -------
    list of str
        Sentences: the SDP-PID+ result, what the state dependence bought (vs the linear PID+), each
        PID that fails and the measured reason, each PID that does as well or better on some
        metric and at what price, and the metrics on which no PID matches SDP-PID+.
    """
    t = c.table
    d = c.demonstrator
    out: list[str] = []
    left = getattr(c, "left_range", {}) or {}
    if left:  # first: which figures are extrapolation of the model beyond its data
        rng = ", ".join(f"{k} in [{lo:.4g}, {hi:.4g}]" for k, (lo, hi) in c.model_range.items())
        out.append(
            f"Outside the data: {', '.join(f'{lab} ({how})' for lab, how in left.items())} left the range "
            f"the model was identified on ({rng}); those figures are the model's extrapolation, not a "
            "prediction of the plant (status 'outside data')."
        )
    if SDP not in t.index:
        return [*out, "SDP-PID+ was not part of this comparison; no findings relative to it."]
    s = t.loc[SDP]
    band = f"±{100 * d.band:g} %"
    if s["status"] not in _RAN:
        out.append(
            "SDP-PID+ diverged in this scenario; the other controllers are compared by their own numbers."
        )
    else:
        out.append(
            f"SDP-PID+: IAE {fmt(s['iae'])}, overshoot {fmt(s['overshoot_pct'], 3)} %, settling time "
            f"{_mval('settling_time', s['settling_time'])}, {fmt(s['inside_band_pct'], 3)} % of the samples "
            f"inside the {band} band, TV(u) {fmt(s['tv_u'])}, {fmt(s['saturated_pct'], 3)} % of the time at "
            "an actuator limit."
        )
    # -- what the state dependence buys
    if LINEAR in t.index and s["status"] in _RAN:
        lrow = t.loc[LINEAR]
        spread, worst = 0.0, ""
        for name, g in c.sdp_gains.items():
            ref = max(abs(g["start"]), abs(g["min"]), abs(g["max"]), 1e-300)
            sp = (g["max"] - g["min"]) / ref
            if sp > spread:
                spread, worst = sp, name
        frozen = d.design.frozen or {}
        at = ", ".join(f"{k} = {fmt(v, 3)}" for k, v in frozen.items()) or "the model's constants"
        if lrow["status"] not in _RAN:
            out.append(
                f"The linear PID+ (gains held at {at}) diverges: the scheduling is what keeps this loop "
                "stable."
            )
        else:
            rel = (lrow["iae"] - s["iae"]) / abs(s["iae"]) if s["iae"] else 0.0
            gtxt = (f"the scheduled gains moved by at most {100 * spread:.1f} % over the run ({worst})"
                    if worst else "the gains are constant (a linear model)")
            if abs(rel) < 0.02:
                out.append(
                    f"The linear PID+ (gains held at {at}) is within {fmt(100 * abs(rel), 2)} % of SDP-PID+ "
                    f"on IAE ({fmt(lrow['iae'])} vs {fmt(s['iae'])}); {gtxt}, so in this scenario the state "
                    "dependence changes little."
                )
            elif rel > 0:
                out.append(
                    f"SDP-PID+ lowers IAE by {100 * rel:.1f} % relative to the linear PID+ with gains held "
                    f"at {at} ({fmt(s['iae'])} vs {fmt(lrow['iae'])}); {gtxt}."
                )
            else:
                out.append(
                    f"The linear PID+ with gains held at {at} has a {100 * -rel:.1f} % lower IAE than "
                    f"SDP-PID+ ({fmt(lrow['iae'])} vs {fmt(s['iae'])}, overshoot "
                    f"{fmt(lrow['overshoot_pct'], 3)} % vs {fmt(s['overshoot_pct'], 3)} %); {gtxt}: the "
                    "frozen-point gains happen to be faster here."
                )
    # -- the PIDs
    ref_tv = float(s["tv_u"]) if s["status"] in _RAN else math.nan
    unbounded = not (math.isfinite(d.u_min) or math.isfinite(d.u_max))
    good: dict[str, list[str]] = {}
    pids = [lab for lab in t.index if lab in c.tunings]
    for label in pids:
        row = t.loc[label]
        tp = c.tunings[label]
        exp = tp.experiment
        why: list[str] = []
        if "tau" in exp and exp["tau"] > 0.5:
            why.append(
                f"its step test gives L = {fmt(exp['L'], 3)} s, T = {fmt(exp['T'], 3)} s, normalised dead "
                f"time tau = L/(L+T) = {exp['tau']:.2f} > 0.5: the process is delay-dominated, not the "
                "lag-dominated process the reaction-curve rules were derived for"
            )
        if exp.get("step_overshoot_pct", 0.0) > 5.0:
            why.append(
                "its step-test reaction curve overshoots its final value by "
                f"{exp['step_overshoot_pct']:.0f} %, which the monotone first-order-plus-dead-time model "
                "behind the rule cannot represent"
            )
        if "samples_per_period" in exp and exp["samples_per_period"] < 8:
            why.append(
                f"the relay oscillation has only {exp['samples_per_period']:.1f} samples per period, so the "
                "continuous-time ultimate-gain rule meets a coarsely sampled loop"
            )
        diag = c.diagnostics.get(label)
        if diag is not None:
            if diag["pi_settles"]:
                why.append(
                    "with the same K and Ti but no derivative action the loop settles (IAE "
                    f"{fmt(diag['pi_iae'])}, overshoot {fmt(diag['pi_overshoot_pct'], 3)} %): the derivative "
                    "term (Td = "
                    f"{fmt(tp.tuning.Td, 3)} s for a sample time of {fmt(d.dt, 3)} s) is what destabilises it"
                )
            else:
                why.append("removing the derivative action (same K, Ti) does not make it settle either")
        if row["status"] == "not tuned":
            out.append(f"{label}: no controller, the tuning experiment failed ({tp.error}).")
            continue
        if row["status"] == "diverged":
            out.append(f"{label} diverges (unstable loop)" + ("; " + "; ".join(why) if why else "") + ".")
            continue
        if _oscillates(row, ref_tv):
            out.append(
                f"{label} does not settle: the loop oscillates (TV(u) {fmt(row['tv_u'])}, "
                f"{row['tv_u'] / ref_tv:.0f} x that of SDP-PID+; overshoot {fmt(row['overshoot_pct'], 3)} %; "
                f"{fmt(row['saturated_pct'], 3)} % of the time at an actuator limit)"
                + ("; " + "; ".join(why) if why else "") + "."
            )
            continue
        if s["status"] not in _RAN:
            continue
        metrics = [m for m in _NAMES if not (m == "saturated_pct" and unbounded)]
        better = [m for m in metrics if _as_good(m, float(row[m]), float(s[m]))]
        for m in better:
            good.setdefault(m, []).append(label)
        if "iae" in better:
            parts = [f"{label} does as well or better than SDP-PID+ on IAE ({fmt(row['iae'])} vs "
                     f"{fmt(s['iae'])}{_rel(row['iae'], s['iae'])})"]
            others = [m for m in better if m != "iae"]
            if others:
                parts.append("and on " + ", ".join(_NAMES[m] for m in others))
            worse = [m for m in metrics if m not in better]
            reason: list[str] = []
            if row["overshoot_pct"] > s["overshoot_pct"] + 1.0:
                reason.append(
                    f"it buys its speed with {fmt(row['overshoot_pct'], 3)} % overshoot (SDP-PID+ "
                    f"{fmt(s['overshoot_pct'], 3)} %): a speed/overshoot trade-off, where the design "
                    "makes SDP-PID+ slower and "
                    + ("overshoot-free" if s["overshoot_pct"] < 0.5 else "less overshooting")
                )
            else:
                reason.append(
                    "without more overshoot than SDP-PID+: with these LQ weights the SDP-PID+ loop is "
                    f"simply slower than this PID (settling {_mval('settling_time', s['settling_time'])} vs "
                    f"{_mval('settling_time', row['settling_time'])})"
                )
            if worse:
                reason.append("it is worse on " + ", ".join(
                    f"{_NAMES[m]} ({_mval(m, row[m])} vs {_mval(m, s[m])})" for m in worse))
            out.append(" ".join(parts) + "; " + "; ".join(reason) + ".")
        elif better:
            iae_txt = f"IAE {fmt(row['iae'])} vs {fmt(s['iae'])}{_rel(row['iae'], s['iae'])}"
            out.append(
                f"{label} is worse on IAE ({iae_txt}) but as good or better on "
                + ", ".join(f"{_NAMES[m]} ({_mval(m, row[m])} vs {_mval(m, s[m])})" for m in better) + "."
            )
    if s["status"] in _RAN and pids:
        none = [_NAMES[m] for m in _NAMES if m not in good and not (m == "saturated_pct" and unbounded)]
        if none:
            out.append("No tuned PID matches SDP-PID+ on " + ", ".join(none) + ".")
        else:
            out.append("On every metric at least one tuned PID does as well as SDP-PID+.")
        ok = [lab for lab in pids if t.loc[lab, "status"] == "ok" and math.isfinite(t.loc[lab, "iae"])]
        if ok:
            best = min(ok, key=lambda lab: t.loc[lab, "iae"])
            out.append(
                f"Best PID by IAE: {best} ({fmt(t.loc[best, 'iae'])}, overshoot "
                f"{fmt(t.loc[best, 'overshoot_pct'], 3)} %, TV(u) {fmt(t.loc[best, 'tv_u'])})."
            )
    return out


# ---------------------------------------------------------------------------------------------
# HTML
# ---------------------------------------------------------------------------------------------
_CSS = """
body { font-family: -apple-system, Segoe UI, Helvetica, Arial, sans-serif; margin: 2em auto;
       max-width: 1100px; color: #222; line-height: 1.45; }
h1 { font-size: 1.6em; } h2 { border-bottom: 1px solid #ccc; padding-bottom: .2em; margin-top: 2em; }
table { border-collapse: collapse; margin: .8em 0; font-size: .9em; }
th, td { border: 1px solid #ccc; padding: .25em .6em; text-align: right; }
th { background: #f2f2f2; } td.l, th.l { text-align: left; }
td.best { font-weight: bold; background: #eef7ee; }
img { max-width: 100%; border: 1px solid #ddd; }
.note { color: #555; font-size: .9em; }
"""


def _png(fig: Any) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _esc(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _metrics_table(c: Any) -> str:

    t = c.table
    best: dict[str, float] = {}
    for m in METRICS:
        col = t[m].astype(float)
        col = col[np.isfinite(col)]
        if col.size:
            best[m] = float(col.max() if m == "inside_band_pct" else col.min())
    head = "".join(f"<th>{_esc(METRIC_LABELS[m])}</th>" for m in METRICS)
    rows = []
    for label, row in t.iterrows():
        cells = []
        for m in METRICS:
            v = float(row[m])
            cls = ' class="best"' if m in best and math.isfinite(v) and v == best[m] else ""
            cells.append(f"<td{cls}>{_esc(fmt(v))}</td>")
        rows.append(f'<tr><td class="l">{_esc(label)}</td>{"".join(cells)}'
                    f'<td class="l">{_esc(row["status"])}</td></tr>')
    return (f'<table><tr><th class="l">controller</th>{head}<th class="l">status</th></tr>'
            + "".join(rows) + "</table>")


def _tuning_table(c: Any) -> str:
    rows = []
    for label, tp in c.tunings.items():
        exp = tp.experiment
        if "Ku" in exp:
            e = (f"relay: Ku = {fmt(exp['Ku'])}, Pu = {fmt(exp['Pu'])} s "
                 f"({exp['samples_per_period']:.1f} samples)")
        elif "K" in exp:
            e = (f"step: K = {fmt(exp['K'])}, T = {fmt(exp['T'])} s, L = {fmt(exp['L'])} s, "
                 f"tau = {exp['tau']:.2f}")
        else:
            e = "-"
        tun = tp.tuning
        g = tp.gains
        notes = "; ".join(tp.notes)
        if tp.error:
            notes = (tp.error + ("; " + notes if notes else ""))
        rows.append(
            f'<tr><td class="l">{_esc(label)}</td>'
            f'<td class="l">{_esc(tp.rule)} ({_esc(tp.controller_type)})</td>'
            f"<td>{_esc(fmt(tp.y_op))} / {_esc(fmt(tp.u_op))} / {_esc(fmt(tp.du))}</td>"
            f'<td class="l">{_esc(e)}</td>'
            + "".join(f"<td>{_esc(fmt(getattr(tun, k) if tun else None))}</td>" for k in ("K", "Ti", "Td"))
            + "".join(f"<td>{_esc(fmt(g.get(k)))}</td>" for k in ("kp", "ki", "kd"))
            + f'<td class="l note">{_esc(notes)}</td></tr>'
        )
    if not rows:
        return "<p>No PIDs in this comparison.</p>"
    return ('<table><tr><th class="l">PID</th><th class="l">rule</th><th>y<sub>op</sub> / u<sub>op</sub> / '
            'step</th><th class="l">experiment result</th><th>K</th><th>Ti (s)</th><th>Td (s)</th>'
            '<th>kp</th><th>ki</th><th>kd</th><th class="l">notes</th></tr>' + "".join(rows) + "</table>")


def _gains_table(c: Any) -> str:
    if not c.sdp_gains:
        return ""
    rows = "".join(
        f'<tr><td class="l">{_esc(n)}</td><td>{_esc(fmt(g["start"]))}</td><td>{_esc(fmt(g["min"]))}</td>'
        f'<td>{_esc(fmt(g["max"]))}</td><td>{_esc(fmt(c.linear_gains.get(n)))}</td></tr>'
        for n, g in c.sdp_gains.items()
    )
    return ('<table><tr><th class="l">gain (Eq. 25)</th><th>SDP-PID+ at start</th><th>min over run</th>'
            '<th>max over run</th><th>linear PID+ (held)</th></tr>' + rows + "</table>")


def describe_design(design: Any, options: Mapping[str, Any] | None = None) -> str:
    """Describe a design in one line: LQ weights or poles, the frozen point, scheduling, structure, law.

    The label ``compare`` shows for a controller file (its actual design, not the automatic one).
    """
    opts = dict(options or {})
    from pidplus.control._specs import LQ, Poles

    if isinstance(design, LQ):
        Q = np.asarray(design.Q, dtype=float)
        if Q.ndim == 0:
            qtxt = "Q = I" if float(Q) == 1.0 else f"Q = {float(Q):.4g} I"
        elif Q.ndim == 1 or (Q.ndim == 2 and np.allclose(Q, np.diag(np.diag(Q)))):
            qtxt = "Q = diag(" + ", ".join(f"{v:.4g}" for v in (Q if Q.ndim == 1 else np.diag(Q))) + ")"
        else:
            qtxt = f"Q = {np.array2string(np.atleast_1d(Q), precision=4, separator=', ')}"
        head = f"LQ with {qtxt}, R = {float(np.asarray(design.R, float).reshape(-1)[0]):.4g}"
    elif isinstance(design, Poles):
        head = "pole placement at " + ", ".join(f"{complex(p).real:.4g}" if complex(p).imag == 0
                                                else f"{complex(p):.4g}" for p in design.poles)
    else:
        head = type(design).__name__
    frozen = getattr(design, "frozen", None)
    if frozen:
        head += ", P frozen at " + ", ".join(f"{k} = {float(v):.4g}" for k, v in frozen.items())
    if isinstance(design, LQ) and not design.scheduled:
        head += ", gains held (linear PID+)"
    extra = [f"{k} {opts[k]}" for k in ("form", "structure", "law") if opts.get(k)]
    if opts.get("du_max") is not None:
        extra.append(f"du_max {float(opts['du_max']):.4g}")
    return head + (f" ({', '.join(extra)})" if extra else "")


def _design_text(c: Any) -> str:
    d = c.demonstrator
    return (f"SDP-PID+ design: {describe_design(d.design, d.controller_options)}; actuator "
            f"[{fmt(d.u_min)}, {fmt(d.u_max)}]; sample time {fmt(d.dt)} s.")


def _scenario_text(c: Any) -> str:
    d = c.demonstrator
    r = d.r
    ch = np.flatnonzero(np.diff(r) != 0) + 1
    steps = ", ".join(f"{fmt(r[i - 1])} → {fmt(r[i])} at {fmt(i * d.dt)} s" for i in ch)
    steps = steps or "constant setpoint"
    dist = []
    for name, arr in (("output load", d.d_out), ("input load", d.d_in)):
        idx = np.flatnonzero(np.diff(arr) != 0) + 1
        dist += [f"{name} {fmt(arr[i] - arr[i - 1])} at {fmt(i * d.dt)} s" for i in idx]
    return (f"{r.size} samples ({fmt(r.size * d.dt)} s), start at y = {fmt(d.y0)}, u = {fmt(d.u0)}; setpoint "
            f"{steps}; {', '.join(dist) or 'no load disturbance'}; measurement noise σ = {fmt(c.noise_std)} "
            f"(seed {c.seed}, the same sequence for every controller); band ±{100 * d.band:g} %."
            + (f" {d.notes}." if d.notes else ""))


def _comparison_section(c: Any) -> str:
    fig = _png(c.figure())
    items = "".join(f"<li>{_esc(s)}</li>" for s in c.findings())
    return (
        f"<h2>{_esc(c.name)}: {_esc(c.demonstrator.plant.name or '')}</h2>"
        f"<p>{_esc(_scenario_text(c))}</p><p>{_esc(_design_text(c))}</p>"
        f'<img alt="closed-loop comparison {_esc(c.name)}" src="{fig}">'
        f"<h3>Metrics</h3>{_metrics_table(c)}"
        '<p class="note">IAE = Σ|e|·dt, ISE = Σe²·dt, overshoot past each new setpoint in % of the step, '
        "settling time to within 2 % of the step (n/a: not settled before the next event), TV(u) = Σ|Δu|; "
        "best value of each column in bold.</p>"
        f"<h3>Findings</h3><ul>{items}</ul>"
        f"<h3>PID tuning (simulated on-site experiments)</h3>{_tuning_table(c)}"
        f"<h3>SDP-PID+ gains</h3>{_gains_table(c)}"
    )


def _robustness_section(rr: Any) -> str:
    fig = _png(rr.figure())
    s = rr.to_dict()
    rows = []
    for key, val in s.items():
        if isinstance(val, dict):
            val = ", ".join(f"{k} {fmt(v)}" for k, v in val.items())
        elif isinstance(val, list):
            val = "; ".join(map(str, val))
        elif isinstance(val, float):
            val = fmt(val)
        rows.append(f'<tr><td class="l">{_esc(key)}</td><td class="l">{_esc(val)}</td></tr>')
    return (f"<h2>Monte Carlo robustness: {_esc(s.get('target', ''))}</h2>"
            f'<img alt="Monte Carlo envelopes" src="{fig}"><table>{"".join(rows)}</table>')


def render_html(
    comparisons: Sequence[Any] = (),
    *,
    robustness: Sequence[Any] = (),
    title: str = "pidplus evaluation report",
) -> str:
    """Render the report as one HTML string (figures embedded, no external resources).

    Parameters
    ----------
    comparisons : sequence of Comparison
    robustness : sequence of RobustnessResult, optional
    title : str

    Returns
    -------
    str
    """
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")  # noqa: UP017
    body = "".join(_comparison_section(c) for c in comparisons)
    body += "".join(_robustness_section(r) for r in robustness)
    return (
        f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{_esc(title)}</title>'
        f"<style>{_CSS}</style></head><body><h1>{_esc(title)}</h1>"
        f'<p class="note">Generated by pidplus on {stamp}. Closed-loop simulations of the plant models; '
        "the same setpoints, load disturbances and measurement-noise sequence for every controller.</p>"
        f"{body}</body></html>"
    )


def write_html(
    comparisons: Sequence[Any],
    path: str | Path,
    *,
    robustness: Sequence[Any] = (),
    title: str = "pidplus evaluation report",
) -> Path:
    """Write :func:`render_html` to ``path``.

    Parameters
    ----------
    comparisons : sequence of Comparison
    path : str or Path
    robustness : sequence of RobustnessResult, optional
    title : str

    Returns
    -------
    Path
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(render_html(comparisons, robustness=robustness, title=title), encoding="utf-8")
    return path
