"""``pidplus design``, ``pidplus run``, ``pidplus serve-plant``, ``pidplus plot-log``.

Built-in plant names (``reeling``, ``bitumen``) are resolved here: ``pidplus.sim.plants`` lies in a
layer above ``pidplus.runtime``, so the runtime receives them through a resolver.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, Any

import typer

from pidplus.cli._app import app, command, console, err_console
from pidplus.errors import ConfigError, UsageError

BUILTIN = ("reeling", "bitumen", "ph")


def _builtin(name: str) -> Any:
    from pidplus.sim.plants import bitumen_tank, ph_neutralisation, reeling_machine

    if name == "reeling":
        return reeling_machine()
    if name == "bitumen":
        return bitumen_tank()
    if name == "ph":  # the first-principles pH CSTR (an ODEPlant: the served plant steps its ODE)
        return ph_neutralisation()
    raise UsageError(f"unknown built-in plant {name!r}; choose one of {list(BUILTIN)} or give a model file")


def _numbers(text: str, what: str) -> list[float]:
    try:
        return [float(v) for v in text.replace(";", ",").split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"{what} {text!r}: expected comma-separated numbers, e.g. 1,1,20000,1,1") from None


def _frozen(items: list[str] | None, what: str = "--frozen") -> dict[str, float] | None:
    if not items:
        return None
    out: dict[str, float] = {}
    for item in items:
        for part in item.split(","):
            if "=" not in part:
                raise UsageError(f"{what} {part!r}: expected name=value, e.g. y=30 or u[k-2]=0")
            name, value = part.split("=", 1)
            try:
                out[name.strip()] = float(value)
            except ValueError:
                raise UsageError(f"{what} {part!r}: {value!r} is not a number") from None
    return out


def _poles(text: str) -> list[complex]:
    try:
        return [complex(v.strip().replace("i", "j")) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"--poles {text!r}: expected comma-separated numbers, complex as 0.6+0.1j") from None


@app.command()
@command
def design(
    model: Annotated[str, typer.Argument(help="model file (.toml) or built-in plant: reeling | bitumen")],
    out: Annotated[Path, typer.Option("--out", "-o", help="controller file to write")],
    lq: Annotated[bool, typer.Option("--lq", help="SDP-PID+/LQ design (Section 3.3.1)")] = False,
    q: Annotated[
        str | None, typer.Option("--q", help="LQ state weights: one number, or one per state")
    ] = None,
    r: Annotated[float | None, typer.Option("--r", help="LQ input weight R")] = None,
    poles: Annotated[
        str | None, typer.Option("--poles", help="pole placement: comma-separated poles")
    ] = None,
    frozen: Annotated[list[str] | None, typer.Option("--frozen", help="operating point, e.g. y=30")] = None,
    fixed: Annotated[bool, typer.Option("--fixed", help="linear PID+: gains frozen, not scheduled")] = False,
    u_min: Annotated[float | None, typer.Option("--u-min", help="actuator lower limit")] = None,
    u_max: Annotated[float | None, typer.Option("--u-max", help="actuator upper limit")] = None,
    du_max: Annotated[float | None, typer.Option("--du-max", help="rate limit per sample")] = None,
    u0: Annotated[float | None, typer.Option("--u0", help="operating-point input")] = None,
    y0: Annotated[float | None, typer.Option("--y0", help="operating-point output")] = None,
    local: Annotated[
        str, typer.Option("--local", help="design on the local linearisation: auto (when the frozen model "
                          "is not the local dynamics), on, off (the frozen model as identified)")
    ] = "auto",
    max_ms: Annotated[
        float | None,
        typer.Option("--max-ms", help="margin-scheduled LQ: at each frozen point (the operating point and "
                     "equilibria across the range) the input weight R is set so that Ms equals this target, "
                     "and R is scheduled with the measurement between them (e.g. 1.6)"),
    ] = None,
    reference_tau: Annotated[
        float | None,
        typer.Option("--reference-tau", help="two degrees of freedom: the setpoint drives a reference "
                     "trajectory with this time constant (s; 0 = as fast as the model and the actuator "
                     "allow) shaped on the model, its model input is applied and the feedback acts on what "
                     "the model got wrong (Eqs. R1-R4); the margins are the feedback's"),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print the result as JSON")] = False,
    v0: Annotated[
        list[str] | None,
        typer.Option("--v0", help="a model with measured inputs: their levels at the operating point, "
                     "e.g. T_in=20 (the feedforward's bumpless start)"),
    ] = None,
) -> None:
    """Design an SDP-PID+ and write the controller file read by `run`, `compare` and code generation.

    A model with measured inputs (``identify --v``) gets the feedforward from the same LQ design (their
    past values are NMSS states); ``--v0 NAME=LEVEL`` gives each one's level at the operating point.

    For a state-dependent model file the design point is --frozen (default: the middle of the
    model's identified output range) and the frozen model there is compared with the model's local
    linearisation, at that point and across the range; when they differ the design is made on the
    local linearisation in deviation variables (--local auto; docs/conventions.md).
    """
    from pidplus.control._specs import LQ, Poles
    from pidplus.model._model import SDPModel
    from pidplus.runtime import SDPPIDPlus, save_controller

    if lq and poles is not None:
        raise UsageError("give either --lq (with --q/--r) or --poles, not both")
    if max_ms is not None:
        if poles is not None:
            raise UsageError("--max-ms sets the LQ input weight at each operating point; it does not go with "
                             "--poles (use --lq --max-ms)")
        if r is not None:
            raise UsageError(f"--max-ms {max_ms:g} chooses R at each operating point: leave out --r {r:g}")
        if not (math.isfinite(max_ms) and max_ms > 1.0):
            raise UsageError(f"--max-ms {max_ms:g}: Ms is at least 1 for any loop; give a target > 1 "
                             "(1.6 is usual, 1.4 more robust)")
    if local not in ("auto", "on", "off"):
        raise UsageError(f"--local {local!r}: choose auto, on or off")
    if reference_tau is not None and not (math.isfinite(reference_tau) and 0.0 <= reference_tau <= 1e9):
        raise UsageError(f"--reference-tau {reference_tau:g}: give the reference's time constant in seconds, "
                         ">= 0 (0 = as fast as the model and the actuator allow)")
    if fixed and poles is not None:
        raise UsageError("--fixed goes with an LQ design (the frozen point's gain held); pole placement "
                         "on an SDP model is placed per sample: use --lq --fixed for a held gain")
    demo = _builtin(model) if model in BUILTIN else None
    if demo is None:
        try:
            mdl = SDPModel.load(model)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    else:
        mdl = demo.model
    lo = u_min if u_min is not None else (demo.u_min if demo is not None else None)
    hi = u_max if u_max is not None else (demo.u_max if demo is not None else None)
    if lo is None or hi is None:
        raise UsageError("--u-min and --u-max are required: a controller file states the actuator range")
    fz = _frozen(frozen)
    fz_poles = fz  # pole placement without --frozen is placed per sample (no design point needed)
    plan: dict[str, Any] | None = None
    if demo is None and not mdl.is_linear:
        plan = _design_point(mdl, fz, u0, y0, scheduled=not fixed and not (poles is not None and fz),
                             local=local, limits=(lo, hi))
        if plan["local"] is not None:
            mdl = plan["local"].model
            fz_poles = plan["frozen"] if fz else None
        fz = plan["frozen"]
    if poles is not None:
        spec: Any = Poles(poles=_poles(poles), frozen=fz_poles)
    elif lq or q is not None or r is not None or demo is None:
        Q: Any = 1.0
        if q is not None:
            vals = _numbers(q, "--q")
            Q = vals[0] if len(vals) == 1 else vals
        spec = LQ(Q=Q, R=1.0 if r is None else r, frozen=fz, scheduled=not fixed)
        if max_ms is not None and demo is not None:
            raise UsageError("--max-ms designs from a model file (a built-in plant's design is the paper's)")
    else:  # the paper's design of the built-in plant
        spec = (
            demo.design
            if fz is None
            else LQ(Q=demo.design.Q, R=demo.design.R, frozen=fz, scheduled=not fixed)
        )
    kw: dict[str, Any] = {"u_min": lo, "u_max": hi, "du_max": du_max}
    if reference_tau is not None:
        kw["reference_tau"] = reference_tau
    levels = _frozen(v0, "--v0") or {}
    names = tuple(getattr(mdl, "inputs", ()) or ())
    if names or levels:
        unknown = [n for n in levels if n not in names]
        if unknown:
            raise UsageError(f"--v0 {unknown[0]}=...: the model has no measured input {unknown[0]!r} "
                             f"(its measured inputs: {list(names) or 'none'})")
        missing = [n for n in names if n not in levels]
        if missing:
            raise UsageError(f"the model has the measured input(s) {missing}: give their levels at the "
                             f"operating point, e.g. --v0 {missing[0]}=20 (the feedforward starts bumpless "
                             "there)")
        kw["v0"] = {n: levels[n] for n in names}
    lm = plan["local"] if plan is not None else None
    start = plan["point"] if plan is not None and lm is not None else None  # the local design's equilibrium
    kw["u0"] = u0 if u0 is not None else (
        demo.u0 if demo is not None else (start[0] if start else min(max(0.0, lo), hi)))
    kw["y0"] = y0 if y0 is not None else (demo.y0 if demo is not None else (start[1] if start else 0.0))
    if lm is not None and not lo <= kw["u0"] <= hi:
        raise UsageError(
            f"the equilibrium input u = {kw['u0']:.6g} at the design point y = {kw['y0']:.6g} is outside "
            f"--u-min {lo:g} .. --u-max {hi:g}: widen the limits or pass --frozen y=<a level the actuator "
            "can hold>")
    if lm is not None and lm.scheduled:
        kw["law"] = "velocity"  # deviation variables: the scheduled gain never meets the offset
    msched = None
    if max_ms is not None:
        pt = (plan["point"] if plan is not None and all(map(math.isfinite, plan["point"]))
              else (kw["u0"], kw["y0"]))
        spec, msched = _margin_design(mdl, spec, max_ms, *pt, identified=plan["model"] if plan else None)
    try:
        ctrl = SDPPIDPlus(mdl, spec, **kw)
    except ValueError as exc:
        from pidplus.errors import DesignError

        raise DesignError(f"the design cannot be computed: {_cli_words(str(exc))}") from None
    if demo is None:
        _warn_off_steady_state(plan["model"] if plan is not None else mdl,
                               kw["u0"], kw["y0"], given=(u0 is not None, y0 is not None))
    save_controller(ctrl, out)
    gains = {k: float(v) for k, v in ctrl.named_gains().items()}
    if as_json:
        info: dict[str, Any] = {"controller": str(out), "states": list(ctrl.states), "k": ctrl.k.tolist(),
                                "gains": gains, "law": ctrl.law}
        if plan is not None:
            info["design_point"] = {"u": plan["point"][0], "y": plan["point"][1]}
            info["relevance"] = plan["relevance"].to_dict()
            info["design_model"] = "local linearisation" if lm is not None else "frozen model"
        if reference_tau is not None:
            info["reference_tau"] = reference_tau
            trusted = ctrl.reference_trusted_u
            info["reference_trusted_u"] = None if trusted is None else list(trusted)
        if msched is not None:
            info["margin"] = {"max_ms": max_ms, "signal": msched.signal, "knots": msched.knots.tolist(),
                              "R": msched.R.tolist(), "ms": msched.ms.tolist(), "met": msched.met.tolist()}
        typer.echo(json.dumps(info))
    else:
        console.print(f"controller file: {out}")
        console.print("gains at the start: " + ", ".join(f"{k}={v:.4g}" for k, v in gains.items()))
        if msched is not None:
            console.print(_margin_line(msched, max_ms), soft_wrap=True)  # type: ignore[arg-type]
        if reference_tau is not None:
            from pidplus.runtime._reference import TRUST

            trusted = ctrl.reference_trusted_u
            where = ("" if trusted is None else
                     f"; the model's inverse trusted for u in [{trusted[0]:.4g}, {trusted[1]:.4g}], the "
                     f"record's range widened by {100 * (TRUST or 0.0):g} % of its span on each side "
                     "(Eq. R5; the actuator limits for a setpoint whose steady input lies beyond)")
            console.print(f"reference: tau = {reference_tau:g} s on the model (two degrees of freedom: the "
                          f"margins above are the feedback's, which the reference does not change){where}",
                          soft_wrap=True)
    if msched is not None and not msched.met.all():
        err_console.print(_margin_unmet(msched, max_ms), soft_wrap=True)  # type: ignore[arg-type]
    slack = _margin_slack(msched, max_ms) if msched is not None else None  # type: ignore[arg-type]
    if slack is not None:
        err_console.print(slack, soft_wrap=True)
    idle = _margin_idle(msched, max_ms) if msched is not None else None  # type: ignore[arg-type]
    if idle is not None:
        err_console.print(idle, soft_wrap=True)
    if msched is None and demo is None:
        _note_margin(ctrl)


#: the modulus margin above which ``design`` (without ``--max-ms``) points to the margin-scheduled design:
#: Ms <= 1.6 is the robustness limit of the tuning studies the project follows (Grimholt and Skogestad)
MS_NOTE = 1.6


def _note_margin(ctrl: Any) -> None:
    """One line when the design's Ms at its model's frozen points exceeds :data:`MS_NOTE` (issue 26)."""
    import numpy as np

    from pidplus.control import frozen_points, modulus_margin

    try:
        ms = modulus_margin(ctrl, frozen_points(ctrl.model, ctrl.u0, ctrl.y0))
    except (ValueError, ArithmeticError, np.linalg.LinAlgError):
        return
    if ms > MS_NOTE:
        what = ("the design is unstable at a frozen point" if not math.isfinite(ms)
                else f"the design's largest Ms is {ms:.3g} at the frozen points")
        err_console.print(f"note: {what} of its model (the operating point and equilibria "
                          f"across its range; a robust loop keeps Ms <= {MS_NOTE:g}): "
                          f"--max-ms {MS_NOTE:g} sets the design's speed at every operating point to hold "
                          "that margin", soft_wrap=True)


def _margin_design(model: Any, spec: Any, max_ms: float, u0: float, y0: float, *,
                   identified: Any = None) -> tuple[Any, Any]:
    """Return the margin-scheduled LQ spec (``--max-ms``) and its :class:`MarginSchedule`.

    The frozen points are the operating point and the equilibria across the design model's range
    (``frozen_points``); at each the input weight is set so Ms equals the target
    (``margin_schedule``, Eq. M2), scheduled with the measurement between them (Eq. M3).  A held
    gain (``--fixed``, or a design model with one gain: the tangent model of an SDP model) is judged
    at the identified SDP model's local linearisations across its range: the worst point binds.
    """
    from dataclasses import replace

    import numpy as np

    from pidplus.control import frozen_points, margin_schedule

    held = None
    loops = None
    if not spec.scheduled or model.is_linear:
        held = dict(spec.frozen) if spec.frozen else {"y": y0, "u": u0}
    if held is not None and identified is not None and not identified.is_linear:
        pts = _held_points(identified, u0, y0)
        loops = []
        for u, y in pts:
            lin = identified.linearise(u, y)
            loops.append(np.concatenate([np.asarray(lin.a, float), np.asarray(lin.b, float)]))
    else:
        pts = frozen_points(model, u0, y0) if not model.is_linear else [(u0, y0)]
    if held is not None and loops is None and model.is_linear:
        err_console.print(
            f"note: the design model is linear (one gain across its range): Ms <= {max_ms:g} holds on the "
            "model's word only; a plant whose gain is larger somewhere is not covered (an SDP model "
            "states how the gain varies)", soft_wrap=True)
    try:
        ms = margin_schedule(model, max_ms, pts, Q=spec.Q, form=None, held=held, loops=loops)
    except ValueError as exc:
        from pidplus.errors import DesignError

        raise DesignError(f"the margin-scheduled design cannot be computed: {exc}") from None
    ws = ms.weights(max_ms)
    s0 = y0 if ws is None or ws.which == "y" else u0
    return replace(spec, R=ms.r_at(s0), R_schedule=ws, max_ms=float(max_ms)), ms


def _record_levels(model: Any) -> list[float] | None:
    """Return the output levels the identification record settled at (``identification.levels``), or None.

    Written by ``pidplus identify`` (:func:`pidplus.ident.settled_levels`); a model file is the
    user's, so the entry is checked: a list of at most ``MAX_LEVELS`` finite numbers.
    """
    from pidplus.errors import ModelError
    from pidplus.ident._checks import MAX_LEVELS

    raw = ((getattr(model, "meta", None) or {}).get("identification") or {}).get("levels")
    if raw is None:
        return None
    ok = isinstance(raw, (list, tuple)) and len(raw) <= MAX_LEVELS and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in raw)
    if not ok:
        raise ModelError(
            f"identification.levels in the model file must be a list of at most {MAX_LEVELS} finite numbers "
            "(the output levels the record settled at, written by pidplus identify); remove the entry to "
            "judge the margin at equilibria across the model's range")
    return [float(v) for v in raw]


def _held_points(identified: Any, u0: float, y0: float) -> list[tuple[float, float]]:
    """Return the points at which a held gain's margin is judged: the design point, the record's levels.

    The equilibria of the identified model at the output levels its record settled at (where the
    data pin the static map and the dynamics around it), inside its range; with fewer than two of
    them (a record without holds, a model written by hand) the equilibria across the range
    (``frozen_points``).  Between the levels a fitted SDP model's local dynamics are interpolated:
    on three pH records they had a local pole of 0.96-0.97 and 3-8x the plant's gain where the
    record has no level, and one weight set there left the loop idle (docs/evaluation.md).
    """
    from pidplus.control import frozen_points
    from pidplus.errors import ModelError

    levels = _record_levels(identified)
    yb = (identified.bounds or {}).get("y")
    pts: list[tuple[float, float]] = []
    if levels and yb is not None:
        tol = 1e-9 * max(1.0, abs(yb[1] - yb[0]))
        for lv in levels:
            if not yb[0] - tol <= lv <= yb[1] + tol:
                continue
            try:
                u, y = identified.steady_state(y=lv, guess=u0)
            except (ModelError, ValueError, ArithmeticError):
                continue
            if math.isfinite(u) and math.isfinite(y):
                pts.append((float(u), float(y)))
    if len(pts) < 2:
        return frozen_points(identified, u0, y0)
    return [(float(u0), float(y0)), *pts]


def _margin_line(ms: Any, max_ms: float) -> str:
    """One line: the Ms reached at each frozen point (and R there)."""
    var = "y" if ms.signal is None or ms.signal[0] == "y" else "u"
    parts = [f"{var}={k:.4g}: {m:.3g} (R={r:.3g})" for k, m, r in zip(ms.knots, ms.ms, ms.R, strict=True)]
    return f"Ms at the frozen points (target {max_ms:g}): " + ", ".join(parts)


def _margin_unmet(ms: Any, max_ms: float) -> str:
    """One line: where the target cannot be met, and the least Ms reached there."""
    var = "y" if ms.signal is None or ms.signal[0] == "y" else "u"
    bad = [f"{var}={k:.4g} (least Ms {m:.3g})"
           for k, m, ok in zip(ms.knots, ms.ms, ms.met, strict=True) if not ok]
    return (f"note: Ms <= {max_ms:g} cannot be met at {len(bad)} of {ms.knots.size} frozen point(s): "
            + ", ".join(bad) + "; the fastest weight within 1 % of the least Ms is used there (no loop of "
            "these weights reaches the target; try other --q, or a larger --max-ms)")


def _margin_slack(ms: Any, max_ms: float) -> str | None:
    """One line when the target binds nowhere: the loop is the search's fastest (issue 26), else None.

    A frozen point whose Ms at the fastest weight of the search is more than 1 % under the target
    does not bind (``_bisect_weight`` returns that weight).  When none binds, the design is the
    fastest loop of the search, whose margin rests on the model's fast dynamics, the part an
    identification experiment tests least: on the coupled tanks (docs/evaluation.md) such a loop
    had Ms 1.18-1.49 on its model and 1.71 on the plant.
    """
    import numpy as np

    m = np.asarray(ms.ms, dtype=float)
    if not (np.all(np.asarray(ms.met, bool)) and m.size and np.all(m < 0.99 * max_ms)):
        return None
    r = float(np.min(ms.R))
    return (f"note: Ms <= {max_ms:g} binds at none of the {m.size} frozen point(s) (at most "
            f"{float(m.max()):.3g}): the loop is the fastest the weight search allows (R = {r:.3g}), and its "
            "margin rests on the model's fast dynamics, which a step experiment tests least; a loop that "
            "keeps a margin for them: a smaller --max-ms, or the LQ design without it (--lq)")


#: Ms under which a frozen loop barely acts (|S| <= 1.02 at every frequency: the feedback changes
#: the plant's response by at most 2 %)
MS_IDLE = 1.02


def _margin_idle(ms: Any, max_ms: float) -> str | None:
    """One line when the target binds at a few points and leaves the loop idle at most others, else None.

    With one weight for the whole range (a held gain: the model's local dynamics could not be
    scheduled) the steepest point sets it, and where the model is flatter the loop barely acts
    (Ms < :data:`MS_IDLE`).  Measured on two pH records other than the bench's (docs/evaluation.md,
    "The pH path on records it was not chosen on"): such loops had 14.7x and 14.9x the IAE of the PI
    tuned on the plant.
    """
    import numpy as np

    m, R = np.asarray(ms.ms, dtype=float), np.asarray(ms.R, dtype=float)
    idle = m < MS_IDLE
    if m.size < 3 or 2 * int(idle.sum()) < m.size or not np.any(m >= 0.99 * max_ms):
        return None
    var = "y" if ms.signal is None or ms.signal[0] == "y" else "u"
    binds = ", ".join(f"{var}={k:.4g}" for k, v in zip(ms.knots, m, strict=True) if v >= 0.99 * max_ms)
    one = bool(np.ptp(R) == 0.0)
    return (f"note: the loop barely acts at {int(idle.sum())} of {m.size} frozen points (Ms < {MS_IDLE:g}): "
            f"Ms <= {max_ms:g} binds at {binds}"
            + (f", and one weight (R = {float(R[0]):.3g}) holds for the whole range, the model's local "
               "dynamics not scheduled" if one else "")
            + "; such a loop leaves the setpoint to the model (a reference) and the disturbances "
            "uncorrected: a larger --max-ms, or an identification whose local dynamics vary smoothly "
            "(a record with more levels where the gain changes)")


def _cli_words(msg: str) -> str:
    """Rewrite the library's Python-call hints of a design error into ``pidplus design`` options."""
    return msg.replace("SDPPIDPlus(..., y0=..., u0=...) or reset(u0=..., y0=...)", "--u0 ... --y0 ...")


def _design_point(model: Any, fz: dict[str, float] | None, u0: float | None, y0: float | None, *,
                  scheduled: bool, local: str, limits: tuple[float, float]) -> dict[str, Any]:
    """Return the design point of a state-dependent model file, the relevance check and the local model.

    The point: --frozen (as given), else --y0, else the equilibrium of --u0, else the middle of the
    model's identified output range (its bounds); an equilibrium (u, y) of the model is found
    there.  Prints the relevance line on stderr when the frozen model is not the local dynamics.
    """
    from pidplus.control import local_model, relevance
    from pidplus.errors import DesignError, ModelError

    bounds = model.bounds or {}
    mid = {k: 0.5 * (lo + hi) for k, (lo, hi) in bounds.items()}
    point: tuple[float, float] | None = None
    if fz is None:
        if y0 is not None:
            fz = {"y": float(y0)}
        elif u0 is not None:
            point = model.steady_state(u=float(u0), guess=y0)
            fz = {"y": point[1]}
        elif "y" in mid:
            fz = {"y": mid["y"]}
        else:
            raise UsageError(
                "this state-dependent model needs a design point and has no identified range (bounds) to "
                "take one from: pass --frozen y=<level> (or --y0 <level>), e.g. --frozen y=7"
            )
        needs_u = any(p.u_lags for p in (*model.a_params, *model.b_params) if not p.constant and p.u_lags)
        if needs_u and "u" not in fz:
            if point is None:
                try:
                    point = model.steady_state(y=fz["y"], guess=u0 if u0 is not None else mid.get("u"))
                except ModelError:
                    point = None
            if point is not None:
                fz["u"] = point[0]
    try:
        model.frozen(**fz)
    except ValueError as exc:
        hint = ", ".join(f"{k}={v:.6g}" for k, v in mid.items()) or "y=<level>"
        raise UsageError(
            f"--frozen {' '.join(f'{k}={v:g}' for k, v in fz.items())} does not fix every signal the model's "
            f"parameters read ({str(exc).split(': ', 1)[-1].split(' (pass')[0]}): add e.g. --frozen "
            f"{hint.replace(', ', ' --frozen ')} (the middle of the identified range)"
        ) from None
    if point is None:
        try:
            if "y" in fz:
                guess = fz.get("u", u0 if u0 is not None else mid.get("u"))
                point = model.steady_state(y=fz["y"], guess=guess)
            elif "u" in fz:
                point = model.steady_state(u=fz["u"], guess=y0 if y0 is not None else mid.get("y"))
        except ModelError:
            point = None
    if point is None:  # a design point given by lags only, or a static map without a root there
        if local == "on":
            raise DesignError("no equilibrium of the model at the design point; --local on needs one: pass "
                              "--frozen y=<level> inside the identified range")
        return {"frozen": fz, "point": (math.nan, math.nan), "relevance": None, "local": None, "model": model}
    rel = relevance(model, point[0], point[1])
    use = local == "on" or (local == "auto" and not rel.agrees)
    outside = not limits[0] <= point[0] <= limits[1]
    if use and outside and local == "auto":  # a frozen instant (e.g. a cold start), not an equilibrium
        err_console.print(f"note: {rel.message()}; the equilibrium at the design point needs u = "
                          f"{point[0]:.6g}, outside --u-min {limits[0]:g} .. --u-max {limits[1]:g}: "
                          "designing on the frozen model as identified (--local on to insist)",
                          soft_wrap=True)
        return {"frozen": fz, "point": point, "relevance": rel, "local": None, "model": model}
    lm = None
    if use:
        try:
            lm = local_model(model, point[0], point[1], scheduled=scheduled)
        except DesignError:
            if not scheduled:
                raise
            lm = local_model(model, point[0], point[1], scheduled=False)
    if not rel.agrees:
        action = (f"designing on {lm.describe()}" if lm is not None
                  else "designing on the frozen model as asked (--local off)")
        err_console.print(f"note: {rel.message()}; {action}", soft_wrap=True)
    fz_out = dict(lm.frozen) if lm is not None else fz
    return {"frozen": fz_out or None, "point": point, "relevance": rel, "local": lm, "model": model}


def _warn_off_steady_state(model: Any, u0: float, y0: float, given: tuple[bool, bool],
                           where: str = "") -> None:
    """Say so when (u0, y0) is not a steady state of the model (no bumpless start from there).

    ``where``: words after the suggested flags (``pidplus run`` points at ``pidplus design``).
    """
    from pidplus.cli._app import err_console
    from pidplus.model import steady_state_y

    try:
        y_ss = steady_state_y(model, u0, guess=y0)
    except (ValueError, ArithmeticError):
        return  # no steady state near y0 to compare with; the design itself was checked
    if abs(y_ss - y0) <= 1e-6 * max(1.0, abs(y_ss)):
        return
    which = " and ".join(o for o, g in zip(("--u0", "--y0"), given, strict=True) if not g) or "--u0/--y0"
    err_console.print(
        f"note: (u0, y0) = ({u0:g}, {y0:g}) is not a steady state of the model (at u = {u0:g} it "
        f"settles at y = {y_ss:.6g}); the controller starts bumplessly only from one: give {which} "
        f"(e.g. --u0 {u0:g} --y0 {y_ss:.6g}){where}",
        soft_wrap=True,  # one line, whatever the terminal width (a note can be grepped)
    )


@app.command()
@command
def run(
    config: Annotated[Path, typer.Argument(help="run configuration (TOML, see docs/runtime.md)")],
    check: Annotated[
        bool, typer.Option("--check", help="validate, connect, read every tag once, exit")
    ] = False,
    as_json: Annotated[bool, typer.Option("--json", help="print the summary as JSON")] = False,
    log: Annotated[
        Path | None,
        typer.Option("--log", help="the sample log (.parquet or .csv) instead of the configuration's"),
    ] = None,
) -> None:
    """Run the controller on a plant (OPC UA, Modbus TCP, simulated, CSV replay) at a fixed rate.

    The log goes to ``--log``, else to the configuration's ``log.path`` relative to the current
    directory; an existing log is never overwritten: the next free numbered name is used.
    """
    from pidplus.runtime import check as check_fn
    from pidplus.runtime import load_config
    from pidplus.runtime import run as run_fn
    from pidplus.runtime._config import LogConfig
    from pidplus.runtime._log import free_log_path

    cfg = load_config(config)
    _trust_warnings(cfg)
    if log is not None:
        if log.suffix not in (".parquet", ".csv"):
            raise UsageError(f"--log {log}: use a .parquet or .csv name")
        if cfg.log is None:
            cfg.log = LogConfig(path=str(log))
        else:
            cfg.log.path = str(log)
    if cfg.controller.file is not None:  # the first sample starts from the file's (u0, y0)
        from pidplus.runtime import load_controller

        ctrl = load_controller(cfg.controller.file)
        _warn_off_steady_state(ctrl.model, ctrl.u0, ctrl.y0, given=(False, False),
                               where=f" to pidplus design --out {cfg.controller.file}")
    if check:
        info = check_fn(cfg, resolve=_builtin)
        if as_json:
            typer.echo(json.dumps(info))
        else:
            console.print(f"configuration OK; {info['backend']} connected; tags read: {info['values']}")
        return
    if cfg.log is not None:
        free = free_log_path(cfg.log.path)
        if str(free) != str(Path(cfg.log.path)):
            note = f"note: log {cfg.log.path} exists; writing {free} (a log is never overwritten)"
            err_console.print(note, soft_wrap=True)
            cfg.log.path = str(free)
    res = run_fn(cfg, resolve=_builtin)
    summary = {
        "samples": res.samples,
        "overruns": res.overruns,
        "missed": res.missed,
        "lost": res.lost,
        "events": res.events,
        "reason": res.reason,
        "last_u": res.last_u,
        "ok": res.problem is None,
        "problem": res.problem,
        **{k: v for k, v in res.info.items() if k.startswith(("log_", "events_"))},
    }
    if as_json:
        typer.echo(json.dumps(summary))
    else:
        dropped = res.info.get("log_rows_dropped") or 0
        unwritten = res.info.get("events_unwritten") or 0
        extra = (f", {dropped} log rows not written (counted in the events)" if dropped else "") + (
            f", {unwritten} events not written" if unwritten else ""
        )
        line = (
            f"stopped ({res.reason}): {res.samples} samples, {res.lost} without the plant, "
            f"{res.overruns} overruns, {res.missed} missed deadlines{extra}"
        )
        if res.problem is None:
            err_console.print(line, soft_wrap=True)
    if res.problem is not None:  # one line; exit 1: the run did not control the plant as asked
        from pidplus.cli._app import fail

        fail(f"{res.problem} ({res.samples} samples, reason: {res.reason})", code=1, as_json=as_json,
             kind="RunFailed")


def _trust_warnings(cfg: Any) -> None:
    """Print the explicit trust opt-outs of a run configuration, loudly, at start."""
    io = cfg.io
    sec = getattr(io, "security", None)
    if sec is not None and sec.trust_any_server:
        err_console.print(
            f"WARNING: io.security.trust_any_server = true: the OPC UA server at {io.url} is NOT "
            "authenticated (any server there is trusted; a man in the middle goes unnoticed); pin its "
            "certificate with server_certificate",
            soft_wrap=True,
        )
    plaintext = getattr(io, "allow_plaintext_password", False)
    if getattr(io, "user", None) is not None and sec is None and plaintext:
        err_console.print(
            "WARNING: io.allow_plaintext_password = true: the password of io.user goes over the network "
            "in CLEARTEXT; add [io.security]",
            soft_wrap=True,
        )


@app.command("serve-plant")
@command
def serve_plant(
    plant: Annotated[str, typer.Argument(help="reeling | bitumen | ph | heat-exchanger | model.toml")],
    opcua: Annotated[str | None, typer.Option("--opcua", help="serve OPC UA at this opc.tcp:// URL")] = None,
    modbus: Annotated[str | None, typer.Option("--modbus", help="serve Modbus TCP at host:port")] = None,
    time_scale: Annotated[float, typer.Option("--time-scale", help="speed-up of the plant clock")] = 1.0,
    noise: Annotated[float | None, typer.Option("--noise", help="measurement noise std")] = None,
    seed: Annotated[int, typer.Option("--seed", help="noise seed")] = 0,
    scenario: Annotated[
        bool, typer.Option("--scenario", help="built-in plant: serve its setpoint and disturbance scenario")
    ] = False,
    fault: Annotated[
        list[str] | None,
        typer.Option(
            "--fault",
            help="kind@sample+samples, e.g. nan@40+5 or disconnect@100+20 (kinds: nan frozen spike "
            "range stuck disconnect offset)",
        ),
    ] = None,
    disconnect_samples: Annotated[
        int,
        typer.Option(
            "--disconnect-samples", help="plant samples a disconnect set through the fault tag (6) lasts"
        ),
    ] = 10,
    spike: Annotated[
        float | None, typer.Option("--spike", help="size of a spike fault (default 10 x max(1, |y0|))")
    ] = None,
    offset: Annotated[
        float | None,
        typer.Option("--offset", help="size of an offset fault, a process upset (default 0.1 max(1, |y0|))"),
    ] = None,
    y0: Annotated[float | None, typer.Option("--y0", help="initial output")] = None,
    u0: Annotated[float | None, typer.Option("--u0", help="initial input")] = None,
    samples: Annotated[
        int | None, typer.Option("--samples", help="stop after this many plant samples")
    ] = None,
    log: Annotated[Path | None, typer.Option("--log", help="server-side CSV log of y and u applied")] = None,
    wait_client: Annotated[
        bool, typer.Option("--wait-client", help="start the plant clock at the controller's first write")
    ] = False,
    lockstep: Annotated[
        bool,
        typer.Option("--lockstep", help="advance one plant sample per controller write (exact comparisons)"),
    ] = False,
    allow_remote: Annotated[
        bool, typer.Option("--allow-remote", help="allow binding to a non-loopback address")
    ] = False,
    cert: Annotated[
        Path | None, typer.Option("--cert", help="OPC UA server certificate (enables Basic256Sha256)")
    ] = None,
    key: Annotated[Path | None, typer.Option("--key", help="OPC UA server private key")] = None,
    trust: Annotated[
        list[Path] | None,
        typer.Option("--trust", help="directory of trusted client certificates (.der/.pem)"),
    ] = None,
    trust_any_client: Annotated[
        bool,
        typer.Option("--trust-any-client", help="with --cert: accept any client certificate"),
    ] = False,
    users_file: Annotated[
        Path | None, typer.Option("--users-file", help="OPC UA users: lines 'name:password'")
    ] = None,
    u_range: Annotated[
        str | None,
        typer.Option("--u-range", help="lo,hi: the actuator range; a written u saturates there"),
    ] = None,
    v_schedule: Annotated[
        list[str] | None,
        typer.Option("--v", help="a measured input's schedule NAME=LEVEL[,SAMPLE:LEVEL...], e.g. "
                     "T_in=20,150:25 (heat-exchanger, or a model file with measured inputs)"),
    ] = None,
) -> None:
    """Serve a plant simulator (advancing in real time) over OPC UA or Modbus TCP.

    ``heat-exchanger`` serves the lumped heat exchanger (docs/plants.md, Eq. H1) with its inlet
    temperature T_in a measured input, published as the tag ``T_in`` (OPC UA ``Plant.T_in``, Modbus
    holding 14-15) and following ``--v T_in=...`` (default: 20 C throughout).
    """
    from pidplus.sim._server import PlantSim, parse_fault, serve

    if (opcua is None) == (modbus is None):
        raise UsageError("give exactly one of --opcua opc.tcp://127.0.0.1:4840 or --modbus 127.0.0.1:5020")
    if not time_scale > 0:
        raise UsageError(f"--time-scale must be positive, got {time_scale}")
    if disconnect_samples < 1:
        raise UsageError(f"--disconnect-samples must be at least 1, got {disconnect_samples}")
    host = _host(opcua, modbus)
    if host not in ("127.0.0.1", "localhost", "::1"):
        if not allow_remote:
            raise UsageError(
                f"refusing to bind to {host}: the simulator binds to 127.0.0.1 unless --allow-remote"
            )
        err_console.print(
            f"warning: binding to {host}"
            + (
                ": Modbus has no authentication, anyone on the network can write the actuator"
                if modbus
                else ""
            )
        )
    try:
        faults = [parse_fault(f) for f in fault or []]
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    ur: tuple[float, float] | None = None
    if u_range is not None:
        vals = _numbers(u_range, "--u-range")
        if len(vals) != 2 or not vals[0] < vals[1]:
            raise UsageError(f"--u-range {u_range!r}: expected lo,hi with lo < hi, e.g. 0,10")
        ur = (vals[0], vals[1])
    vs: dict[str, Any] = {}
    model: Any
    if plant == "heat-exchanger":
        from pidplus.sim.plants import HeatExchanger

        if scenario:
            raise UsageError("--scenario: the heat exchanger has no scenario; schedule T_in with --v")
        model = HeatExchanger(measured=True)
        vs = _v_schedules(v_schedule, model.inputs, {model.d_name: model.d_nominal})
        ur = ur or model.u_range
        v0 = float(vs[model.d_name][0])
        try:
            ui = u0 if u0 is not None else (model.steady_input(y0, v0) if y0 is not None else 0.3)
        except ValueError:
            raise UsageError(f"--y0 {y0:g}: no product flow in {model.u_range} holds it at T_in = {v0:g} C; "
                             "give --u0 (the flow, kg/s) or another --y0") from None
        if not model.u_range[0] <= ui <= model.u_range[1]:
            raise UsageError(f"--u0 {ui:g}: the product flow is outside the pump's range {model.u_range} "
                             "kg/s")
        yi, noise_std, scen = float(model.steady_output(ui, v0)), noise or 0.0, {}
    elif plant in BUILTIN:
        d = _builtin(plant)
        ur = ur or (float(d.u_min), float(d.u_max))
        model, yi, ui = d.plant, d.y0, d.u0
        noise_std = d.noise_std if noise is None else noise
        scen = {"r": d.r, "d_out": d.d_out, "d_in": d.d_in} if scenario else {}
    else:
        from pidplus.model._model import SDPModel

        if scenario:
            raise UsageError("--scenario needs a built-in plant (reeling or bitumen)")
        try:
            model = SDPModel.load(plant)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        yi, ui, noise_std, scen = 0.0, 0.0, noise or 0.0, {}
        vs = _v_schedules(v_schedule, model.inputs, {})
    if v_schedule and not vs:
        raise UsageError(f"--v {v_schedule[0]!r}: the plant {plant!r} has no measured inputs")
    yi = yi if y0 is None or plant == "heat-exchanger" else y0
    ui = ui if u0 is None else u0
    if scenario and samples is None:  # the scenario has an end: so has the server, after a grace of
        # a fifth of it (the last setpoint held) for a controller that skipped late deadlines
        samples = int(len(scen["r"])) * 6 // 5 + 2
        err_console.print(
            f"the scenario lasts {len(scen['r'])} samples: the server stops after {samples} "
            "(--samples to serve longer)",
            soft_wrap=True,
        )
    if offset is not None and not math.isfinite(offset):
        raise UsageError(f"--offset {offset}: give a finite size")
    sim = PlantSim(
        model, y0=yi, u0=ui, noise_std=noise_std, seed=seed, faults=faults, spike=spike, u_range=ur,
        offset=offset, v=vs or None, **scen
    )
    security = None
    if cert is not None or key is not None:
        if cert is None or key is None or opcua is None:
            raise UsageError("--cert and --key go together, with --opcua")
        if not trust and not trust_any_client:
            raise UsageError(
                "--cert needs --trust DIR (the trusted client certificates) or, explicitly, "
                "--trust-any-client (then any client certificate is accepted)"
            )
        if trust and trust_any_client:
            raise UsageError("give --trust DIR or --trust-any-client, not both")
        if trust_any_client:
            err_console.print("WARNING: --trust-any-client: any client certificate is accepted")
        security = {
            "certificate": str(cert),
            "private_key": str(key),
            "trusted": [str(p) for p in trust or []],
        }
    users = None
    if users_file is not None and security is None:
        raise UsageError(
            "--users-file needs --cert/--key: without a secured channel the passwords travel in cleartext"
        )
    if users_file is not None:
        users = {}
        for line in users_file.read_text(encoding="utf-8").splitlines():
            if line.strip() and not line.startswith("#"):
                name, _, pw = line.partition(":")
                users[name.strip()] = pw.strip()
    addr = None if modbus is None else (host, _port(modbus))
    err_console.print(f"serving {plant} (dt = {model.dt} s, time scale {time_scale:g}) at {opcua or modbus}")
    if vs:
        from pidplus.sim._server import MODBUS_V0

        tag = [f"holding {MODBUS_V0 + 2 * i}-{MODBUS_V0 + 2 * i + 1}" if modbus else f"Plant.{n}"
               for i, n in enumerate(vs)]
        where_v = [f"{n} ({w}, starting at {float(x[0]):g})"
                   for w, (n, x) in zip(tag, vs.items(), strict=True)]
        err_console.print("measured input(s) published: " + ", ".join(where_v), soft_wrap=True)
    from pidplus.sim._server import WRITABLE

    if modbus:
        where = "every holding register and coil, by any client (Modbus has no access control)"
    else:
        who = "authenticated users only (--users-file)" if users else "any client"
        where = f"the nodes Plant.{{{', '.join(WRITABLE)}}}, by {who}"
    bound = f"u saturates at [{ur[0]:g}, {ur[1]:g}]" if ur else "u unbounded (--u-range lo,hi to bound it)"
    err_console.print(f"writable: {where}; {bound}", soft_wrap=True)

    def ready() -> None:
        err_console.print("ready")

    for d in trust or []:
        if not d.is_dir() or not (any(d.glob("*.der")) or any(d.glob("*.pem"))):
            raise UsageError(f"--trust {d}: expected a directory holding the trusted client certificates")
    try:
        n = serve(
            sim,
            opcua=opcua,
            modbus=addr,
            dt=model.dt,
            time_scale=time_scale,
            setpoint=yi,
            samples=samples,
            log=None if log is None else str(log),
            security=security,
            users=users,
            ready=ready,
            wait_client=wait_client,
            lockstep=lockstep,
            disconnect_samples=disconnect_samples,
        )
    except OSError as exc:
        from pidplus.errors import RuntimeIOError

        raise RuntimeIOError(f"cannot serve at {opcua or modbus}: {exc}; is the port free?") from None
    err_console.print(f"stopped after {n} plant samples")


#: the most step points a ``--v`` schedule may have (a schedule is a handful of steps, not a record)
MAX_V_STEPS = 1000


def _v_schedules(items: list[str] | None, names: Any, defaults: dict[str, float]) -> dict[str, Any]:
    """Parse ``--v NAME=LEVEL[,SAMPLE:LEVEL...]`` into name -> series (one value a sample, the last held)."""
    import numpy as np

    out: dict[str, Any] = {}
    for item in items or []:
        name, sep, rest = item.partition("=")
        name = name.strip()
        parts = [p.strip() for p in rest.split(",") if p.strip()]
        if not sep or not parts or len(parts) > MAX_V_STEPS:
            raise UsageError(f"--v {item!r}: expected NAME=LEVEL[,SAMPLE:LEVEL...] (at most {MAX_V_STEPS} "
                             "steps), e.g. T_in=20,150:25,400:20")
        if name not in names:
            raise UsageError(f"--v {item!r}: {name!r} is not a measured input of the plant ({list(names)})")
        if name in out:
            raise UsageError(f"--v {name!r} given twice: give one schedule per measured input")
        try:
            level = float(parts[0])
            steps = [(int(a), float(b)) for a, _, b in (p.partition(":") for p in parts[1:])]
        except ValueError:
            raise UsageError(f"--v {item!r}: LEVEL and SAMPLE:LEVEL must be numbers (SAMPLE a whole number), "
                             "e.g. T_in=20,150:25") from None
        ks = [k for k, _ in steps]
        finite = all(math.isfinite(x) for x in [level, *(x for _, x in steps)])
        if not finite or any(k < 1 for k in ks) or ks != sorted(set(ks)) or (ks and ks[-1] > 10**7):
            raise UsageError(f"--v {item!r}: levels must be finite and the samples increasing, 1 .. 10^7")
        series = np.full((ks[-1] + 1) if ks else 1, level)
        for k, x in steps:
            series[k:] = x
        out[name] = series
    for name in names:
        if name not in out:
            if name not in defaults:
                raise UsageError(f"the plant has the measured input {name!r}: give its schedule with "
                                 f"--v {name}=LEVEL[,SAMPLE:LEVEL...]")
            out[name] = np.array([defaults[name]])
    return out


def _host(opcua: str | None, modbus: str | None) -> str:
    if opcua is not None:
        from urllib.parse import urlparse

        u = urlparse(opcua)
        if u.scheme != "opc.tcp" or not u.hostname or not u.port:
            raise UsageError(
                f"--opcua {opcua!r}: expected opc.tcp://host:port, e.g. opc.tcp://127.0.0.1:4840"
            )
        return u.hostname
    host, sep, _ = (modbus or "").rpartition(":")
    if not sep or not host:
        raise UsageError(f"--modbus {modbus!r}: expected host:port, e.g. 127.0.0.1:5020")
    return host


def _port(modbus: str) -> int:
    try:
        return int(modbus.rpartition(":")[2])
    except ValueError:
        raise UsageError(f"--modbus {modbus!r}: the port must be an integer") from None


@app.command("plot-log")
@command
def plot_log(
    log: Annotated[Path, typer.Argument(help="a run log (.parquet directory/file or .csv)")],
    out: Annotated[Path | None, typer.Option("--out", "-o", help="PNG path")] = None,
    y_label: Annotated[str, typer.Option(help="label of the measurement")] = "y",
    u_label: Annotated[str, typer.Option(help="label of the actuator")] = "u",
) -> None:
    """Draw a run log (setpoint, measurement, written actuator value) in the demos' figure style."""
    import numpy as np

    from pidplus.evaluation._plotting import plot_closed_loop
    from pidplus.runtime import read_log
    from pidplus.sim._simulation import SimResult

    if not log.exists():
        raise UsageError(f"log {log} not found; give the log path of the run configuration")
    frame = read_log(log)
    if frame.empty or not {"t", "r", "y", "u"} <= set(frame.columns):
        raise ConfigError(f"{log}: not a pidplus run log (needs columns t, r, y, u)")
    z = np.zeros(len(frame))
    res = SimResult(
        t=frame.t.to_numpy(float),
        r=frame.r.to_numpy(float),
        y=frame.y.to_numpy(float),
        u=frame.u.to_numpy(float),
        ym=frame.y.to_numpy(float),
        d_out=z,
        d_in=z,
    )
    out = out or log.with_suffix(".png")
    n_bad = int((frame["flags"].to_numpy() != 0).sum()) if "flags" in frame else 0
    title = f"pidplus run: {len(frame)} samples, {n_bad} flagged"
    plot_closed_loop({"SDP-PID+ (run)": res}, out, band=None, y_label=y_label, u_label=u_label, title=title)
    console.print(f"figure: {out}")
