"""Side-by-side closed-loop comparison: SDP-PID+ against the linear PID+ and classically tuned PIDs.

:func:`compare` runs one plant through one scenario (setpoint changes, a load disturbance and
measurement noise, the same noise sequence for everybody) with

* ``"SDP-PID+"`` -- the paper's LQ design (Sections 3.3.1, 4.2, 5.2) for a demonstrator; for any other
  model LQ with Q = 1 (identity), R = 1, P frozen at the steady state of the scenario's first setpoint;
* ``"PID+ (linear)"`` -- the same design with ``scheduled=False``: the gain computed once at the frozen
  point and held (what the state dependence buys);
* six conventional PIDs tuned by the experiments an engineer runs on site, through
  :func:`pidplus.evaluation.baselines.tune`: ``"ZN step"`` (open-loop step test, Ziegler-Nichols reaction
  curve), ``"ZN ultimate"`` (relay test, Ziegler-Nichols ultimate gain) and the four
  Chien-Hrones-Reswick rules ``"CHR setpoint 0%"``, ``"CHR setpoint 20%"``, ``"CHR load 0%"`` and
  ``"CHR load 20%"`` (step test).

How the PIDs are tuned (see ``docs/evaluation.md``): the experiments run on the *plant* (the
simulated process, not the design model) at an operating point, by default the steady state at the
middle of the scenario's setpoint range; the step (and relay amplitude) is 5 % of the actuator span
(10 % of the operating input, or 1, for an unbounded actuator); the experiments are noise-free unless
``experiment_noise=True`` (noise-free is the favourable case for the PID: the tangent fit is not
disturbed).  The tuned PID is then commissioned at the scenario's start: integral preloaded with the
starting input, the actuator limits of the loop, derivative filter Td/10, derivative on the
measurement, clamping anti-windup (the defaults of :class:`pidplus.evaluation.baselines.PID`).

Scenario for a model that is not a demonstrator (:func:`auto_scenario`): the actuator range comes
from the model's metadata if present (a table with ``u_min``/``u_max``), the operating input from a
table with ``u`` / ``u0`` / ``u_op`` (default: the middle of a finite actuator range, else 0); the
loop starts at rest at the corresponding steady state y0; after 10 samples the setpoint steps to the
steady state reached with an input 10 % of the actuator span higher (10 % of |u0|, or 1, when
unbounded), so the step is reachable; an input load step of minus half that input change follows;
white measurement noise of 1 % of the setpoint step.  The segment length is twice the open-loop
98 % settling time of that step plus five times (n + delay), between 40 and 4000 samples.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
import pandas as pd

from pidplus.control._gains import named_gains
from pidplus.control._local import identified_model
from pidplus.control._specs import LQ, Poles
from pidplus.evaluation._plotting import time_axis as _time_axis  # old name kept for _montecarlo
from pidplus.evaluation._report import LINEAR, METRIC_LABELS, METRICS, SDP, describe_design, json_clean
from pidplus.evaluation.baselines import (
    RULES,
    RelayTest,
    RelayTestError,
    TuneResult,
    relay_test,
    tune,
    zn_ultimate,
)
from pidplus.evaluation.baselines._pid import PID
from pidplus.evaluation.baselines._tuning import Controller, Rule, Tuning
from pidplus.model._model import SDPModel, steady_state_u, steady_state_y
from pidplus.runtime._controller import SDPPIDPlus
from pidplus.runtime._file import controller_from_dict
from pidplus.sim._simulation import SimResult, simulate
from pidplus.sim.plants import DEMONSTRATORS, Demonstrator, demonstrator

_DEMO_NAMES = {*DEMONSTRATORS, "reeling-machine", "bitumen-tank"}

__all__ = [
    "CONTROLLERS",
    "METRICS",
    "METRIC_LABELS",
    "RULE_LABELS",
    "Comparison",
    "TunedPID",
    "auto_scenario",
    "compare",
    "resolve_target",
    "steady_state_u",
    "steady_state_y",
    "tune_pids",
]

#: display label of every tuning rule of :data:`pidplus.evaluation.baselines.RULES`
RULE_LABELS: dict[str, str] = {
    "zn-step": "ZN step",
    "zn-ultimate": "ZN ultimate",
    "chr-setpoint-0": "CHR setpoint 0%",
    "chr-setpoint-20": "CHR setpoint 20%",
    "chr-load-0": "CHR load 0%",
    "chr-load-20": "CHR load 20%",
}
#: every controller :func:`compare` runs by default, in table order
CONTROLLERS: tuple[str, ...] = (SDP, LINEAR, *(RULE_LABELS[r] for r in RULES))
#: fraction of the actuator span used for the on-site step / relay experiments
EXPERIMENT_STEP = 0.05
#: relay limit cycles with fewer samples per period are refused (see :func:`tune_pids`)
MIN_RELAY_SAMPLES = 4.0


# ---------------------------------------------------------------------------------------------
# steady states
# ---------------------------------------------------------------------------------------------
# the steady states are model properties (pidplus.model); re-exported here for the callers of this module


# ---------------------------------------------------------------------------------------------
# targets and scenarios
# ---------------------------------------------------------------------------------------------
def _meta_value(meta: Mapping[str, Any], keys: Sequence[str]) -> float | None:
    for table in meta.values():
        if isinstance(table, Mapping):
            for k in keys:
                v = table.get(k)
                if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v):
                    return float(v)
    return None


def _settling_samples(model: SDPModel, y0: float, u0: float, du: float, limit: int = 20000) -> int:
    ly, _ = model.lags
    n = 256
    while True:
        u = np.full(n, u0 + du)
        with np.errstate(all="ignore"):
            y = model.simulate(u, y0=[y0] * max(int(ly), 1))
        if not np.all(np.isfinite(y)):
            return limit
        dy = y - y[-1]
        tol = 0.02 * max(abs(y[-1] - y0), 1e-12)
        outside = np.flatnonzero(np.abs(dy) > tol)
        last = int(outside[-1]) + 1 if outside.size else 0
        if last < 0.8 * n or n >= limit:
            return min(last, limit)
        n *= 2


def auto_scenario(
    model: SDPModel,
    *,
    u_limits: tuple[float, float] | None = None,
    u0: float | None = None,
    r: Sequence[float] | None = None,
    noise_std: float | None = None,
    name: str | None = None,
) -> Demonstrator:
    """Build a test scenario and SDP-PID+ design for an arbitrary model (see the module docstring).

    Parameters
    ----------
    model : SDPModel
        The model; it is used both as the simulated plant and as the design model.
    u_limits : (float, float), optional
        Actuator range; default from ``model.meta`` (keys ``u_min``/``u_max`` in any table), else
        unbounded.
    u0 : float, optional
        Operating input (default from ``model.meta`` keys ``u``/``u0``/``u_op``, else the middle of a
        finite actuator range, else 0).
    r : sequence of float, optional
        A setpoint sequence to use instead of the automatic one (the operating point is then the
        steady state at ``r[0]``; no load step unless the scenario is overridden).
    noise_std : float, optional
        Measurement noise (default 1 % of the setpoint step).
    name : str, optional
        Name used in tables and reports.

    Returns
    -------
    Demonstrator
        With ``design = LQ(Q=1.0, R=1.0, frozen={"y": y0, "u": u0})``.
    """
    meta = model.meta if isinstance(getattr(model, "meta", None), Mapping) else {}
    if u_limits is None:
        lo = _meta_value(meta, ("u_min",))
        hi = _meta_value(meta, ("u_max",))
        u_limits = (-math.inf if lo is None else lo, math.inf if hi is None else hi)
    u_min, u_max = (float(v) for v in u_limits)
    if not u_min < u_max:
        raise ValueError(f"actuator range must have u_min < u_max, got {u_limits}")
    finite = math.isfinite(u_min) and math.isfinite(u_max)
    notes = []
    if r is not None:
        r_arr = np.asarray(r, dtype=float)
        if r_arr.ndim != 1 or r_arr.size < 2 or not np.all(np.isfinite(r_arr)):
            raise ValueError("r must be a finite 1-D setpoint sequence with at least two samples")
        y_op = float(r_arr[0])
        u_op = steady_state_u(model, y_op, guess=0.0 if u0 is None else u0)
        T = r_arr.size
        d_in = np.zeros(T)
        step = float(np.ptp(r_arr)) or max(abs(y_op), 1.0)
        notes.append("user setpoint sequence")
    else:
        data_u = model_range_of(model).get("u")
        if u0 is None:
            u0 = _meta_value(meta, ("u_op", "u0", "u"))
        if u0 is None and data_u is not None:  # the middle of the data the model was identified on
            u0 = min(max(0.5 * (data_u[0] + data_u[1]), u_min), u_max)
        if u0 is None:
            u0 = 0.5 * (u_min + u_max) if finite else 0.0
            if not finite and math.isfinite(u_min):
                u0 = u_min
            elif not finite and math.isfinite(u_max):
                u0 = u_max
        u_op = float(u0)
        y_guess = _meta_value(meta, ("y_op", "y0", "y")) or 0.0
        y_op = steady_state_y(model, u_op, guess=y_guess)
        du = 0.1 * (u_max - u_min) if finite else (0.1 * abs(u_op) if u_op != 0.0 else 1.0)
        if data_u is not None and data_u[1] > data_u[0]:  # a step inside the data: 20 % of its input range
            du = min(abs(du), 0.2 * (data_u[1] - data_u[0]))
            if u_op + du > data_u[1]:
                du = -du
        if u_op + du > u_max:
            du = -du
        y1 = steady_state_y(model, u_op + du, guess=y_op)
        ns = _settling_samples(model, y_op, u_op, du)
        seg = int(np.clip(2 * ns + 5 * (model.n + model.delay), 40, 4000))
        T = 10 + 2 * seg
        r_arr = np.full(T, y_op)
        r_arr[10:] = y1
        d_in = np.zeros(T)
        d_in[10 + seg :] = -0.5 * du
        step = abs(y1 - y_op)
        notes.append(
            f"automatic scenario: steady at y = {y_op:.4g} (u = {u_op:.4g}); setpoint {y_op:.4g} -> "
            f"{y1:.4g} at sample 10 (the steady state for u + {du:.3g}); input load {-0.5 * du:.3g} "
            f"at sample {10 + seg}; {T} samples"
        )
    noise = 0.01 * step if noise_std is None else float(noise_std)
    design = LQ(Q=1.0, R=1.0, frozen={"y": y_op, "u": u_op})
    notes.append(
        f"SDP-PID+: LQ with Q = I, R = 1, P frozen at the steady state y = {y_op:.4g}, u = {u_op:.4g}"
    )
    return Demonstrator(
        name=name or model.name or "model", plant=model, model=model, design=design,
        u_min=u_min, u_max=u_max, y_label="y", u_label="u", r=r_arr, y0=y_op,
        u0=min(max(u_op, u_min), u_max), d_out=np.zeros(T), d_in=d_in, noise_std=noise, band=0.05,
        notes="; ".join(notes),
    )


def resolve_target(target: Any, *, reading: str = "corrected") -> Demonstrator:
    """Turn a name, a :class:`Demonstrator`, an :class:`SDPModel` or a path into a :class:`Demonstrator`.

    The result holds the plant, the design and the scenario.

    Parameters
    ----------
    target : str, Path, Demonstrator or SDPModel
        ``"reeling"``, ``"bitumen"`` (the paper's demonstrators), ``"bitumen-heatup"``,
        ``"reeling-fullrange"`` (their scenarios where the state dependence matters), a model file written by
        ``pidplus identify`` / :meth:`SDPModel.save`, a controller file written by ``pidplus design``
        (its model, design, limits and options; see :func:`controller_scenario`), or a model.  An
        object with ``to_model()`` (an identification result) is converted first.
    reading : str
        Bitumen tank: the reading of Eq. (37)(ii) (see :func:`pidplus.sim.plants.bitumen_tank`).

    Returns
    -------
    Demonstrator
    """
    if isinstance(target, Demonstrator):
        return target
    if isinstance(target, str) and target.lower().replace("_", "-") in _DEMO_NAMES:
        return demonstrator(target, reading=reading)
    if isinstance(target, str | Path):
        path = Path(target)
        if not path.exists():
            raise ValueError(
                f"{target!r} is neither a demonstrator ({', '.join(DEMONSTRATORS)}) nor an existing "
                "model file"
            )
        data = _controller_data(path)
        if data is not None:
            return controller_scenario(controller_from_dict(data, source=str(path)), name=path.stem)
        model = SDPModel.load(path)
        return auto_scenario(model, name=model.name or path.stem)
    if isinstance(target, SDPModel):
        return auto_scenario(target)
    if hasattr(target, "to_model"):
        return auto_scenario(target.to_model())
    raise TypeError(
        f"target must be 'reeling', 'bitumen', a Demonstrator, an SDPModel or a model file path, "
        f"got {type(target).__name__}"
    )


#: a run is "outside the data" when it leaves the model's identified range by more than this fraction
#: of the range's width
RANGE_MARGIN = 0.05
#: status of a run that left the range the model was identified on
OUTSIDE = "outside data"


def model_range_of(model: Any) -> dict[str, tuple[float, float]]:
    """Return the range the model was identified on: its ``bounds`` (``{"y": .., "u": ..}``), or {}."""
    b = getattr(model, "bounds", None) or {}
    out = {}
    for key in ("y", "u"):
        v = b.get(key) if isinstance(b, Mapping) else None
        if v is not None and len(v) == 2 and all(math.isfinite(float(x)) for x in v):
            out[key] = (float(v[0]), float(v[1]))
    return out


def _range_text(rng: Mapping[str, tuple[float, float]]) -> str:
    return ", ".join(f"{k} in [{fmt_num(lo)}, {fmt_num(hi)}]" for k, (lo, hi) in rng.items())


def fmt_num(v: float) -> str:
    """Format a number in 4 significant digits (the findings' and errors' format)."""
    return f"{v:.4g}"


def check_scenario_range(d: Demonstrator) -> None:
    """Refuse a scenario whose operating point or setpoints lie outside the model's identified range.

    Raises
    ------
    ValueError
        One line naming the value, the range (the model's bounds) and the fix.
    """
    rng = model_range_of(d.model)
    if not rng:
        return
    for key, vals in (("u", (float(d.u0),)), ("y", (float(d.y0), float(np.min(d.r)), float(np.max(d.r))))):
        if key not in rng:
            continue
        lo, hi = rng[key]
        tol = RANGE_MARGIN * (hi - lo)
        bad = [v for v in vals if not lo - tol <= v <= hi + tol]
        if bad:
            what = "operating point" if key == "u" or bad[0] == float(d.y0) else "setpoint"
            raise ValueError(
                f"the scenario's {what} {key} = {fmt_num(bad[0])} lies outside the range the model was "
                f"identified on ({_range_text(rng)}: its bounds); give an operating point inside it "
                "(--u0/--y0) or actuator limits of the data (--u-min/--u-max)"
            )


def left_range(res: SimResult, rng: Mapping[str, tuple[float, float]]) -> str | None:
    """Describe how a run left the identified range (None when it stayed inside)."""
    parts = []
    for key, arr in (("y", res.y), ("u", res.u)):
        if key not in rng:
            continue
        lo, hi = rng[key]
        tol = RANGE_MARGIN * (hi - lo)
        a = np.asarray(arr, float)
        a = a[np.isfinite(a)]
        if a.size and (a.min() < lo - tol or a.max() > hi + tol):
            parts.append(f"{key} reached [{fmt_num(float(a.min()))}, {fmt_num(float(a.max()))}]")
    return "; ".join(parts) or None


def operating_point(d: Demonstrator) -> dict[str, float]:
    """Return the design's frozen point, or without one the scenario's point ``{y: y0, u: u0}``.

    The point at which the linear PID+ and the searches of ``pidplus tune`` freeze the model (a
    per-sample pole placement, for instance, is designed without a frozen point).
    """
    frozen = getattr(d.design, "frozen", None)
    return dict(frozen) if frozen else {"y": float(d.y0), "u": float(d.u0)}


def linear_controller(d: Demonstrator) -> SDPPIDPlus:
    """Build the linear PID+ of a demonstrator's design: the same design with the gain held.

    LQ: ``scheduled=False`` (the gain of the frozen point, Eq. 29, for every sample).  Pole
    placement: the same poles placed once on the model frozen at the design's operating point
    (``SDPModel.frozen``), so the gain is constant too.  Both freeze at :func:`operating_point`.
    The plant stays the SDP model.
    """
    design = d.design
    point = operating_point(d)
    if isinstance(design, LQ):
        return d.controller(design=dataclasses.replace(design, scheduled=False, frozen=point))
    if not isinstance(design, Poles):
        raise TypeError(f"the linear PID+ needs an LQ or Poles design, got {type(design).__name__}")
    m = d.model
    if not m.offset.constant:
        raise ValueError("the linear PID+ of a pole-placement design is not defined for a "
                         "state-dependent offset; use an LQ design, or leave 'PID+ (linear)' out")
    a, b = m.frozen(**point)
    lin = SDPModel(a.tolist(), b[m.delay - 1:].tolist(), delay=m.delay, dt=m.dt,
                   offset=float(m.offset.value or 0.0), name=f"{m.name or 'model'} (frozen)")
    return d.controller(model=lin, design=Poles(poles=design.poles))


def _controller_data(path: Path) -> dict[str, Any] | None:
    """Return the parsed TOML if ``path`` is a controller file (``format = 1``, [controller]), else None."""
    import tomllib

    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return None  # SDPModel.load reports what is wrong with the file
    return data if "format" in data and "controller" in data else None


def controller_scenario(ctrl: SDPPIDPlus, *, name: str | None = None) -> Demonstrator:
    """Build the automatic scenario of a controller's model, run with that controller's design.

    The design (LQ weights or poles, frozen point), the actuator limits and the controller options
    (rate limit, form, law, structure, plausibility checks) are the controller's; the setpoints,
    disturbances and the starting point come from :func:`auto_scenario` of its model, so the
    controller starts bumplessly at the scenario's operating point (its file's u0/y0 are where a
    plant run starts, not a simulated one).
    """
    d = auto_scenario(ctrl.model, name=name or ctrl.model.name or "controller",
                      u_limits=(float(ctrl.u_min), float(ctrl.u_max)))
    opts: dict[str, Any] = {"du_max": ctrl.du_max, "form": ctrl.form, "law": ctrl.law,
                            "on_nonfinite": ctrl.on_nonfinite}
    for key in ("structure", "y_range", "dy_max", "reference_tau"):
        value = getattr(ctrl, key, None)
        if value is not None:
            opts[key] = value
    notes = [n for n in d.notes.split("; ") if not n.startswith("SDP-PID+:")]
    notes.append(f"SDP-PID+: the controller file's design, {describe_design(ctrl.design, opts)}")
    return dataclasses.replace(d, design=ctrl.design, controller_options=opts, notes="; ".join(notes))



def at_operating_point(d: Demonstrator, *, u0: float | None = None, y0: float | None = None) -> Demonstrator:
    """Rebuild a model or controller file's automatic scenario at the user's operating point.

    ``u0`` (or the steady input at ``y0``) becomes the scenario's operating input; the design and
    the controller options stay the file's (an automatic design is re-frozen at the new point).
    A demonstrator with a plant of its own (not its model) keeps its scenario: ``ValueError``.
    """
    if d.plant is not d.model:
        raise ValueError(f"{d.name} has a scenario of its own; --u0/--y0 set the operating point of a "
                         "model or controller file")
    u_op = u0
    if u_op is None and y0 is not None:
        guess = d.u0 if math.isfinite(d.u0) else 0.0
        u_op = steady_state_u(d.model, float(y0), guess=guess)
    new = auto_scenario(d.model, u_limits=(d.u_min, d.u_max), u0=u_op, name=d.name)
    if not d.controller_options:  # a model file: its automatic design, frozen at the new point
        return new
    return dataclasses.replace(new, design=d.design, controller_options=d.controller_options)


def identified_plant(d: Demonstrator) -> Demonstrator:
    """Simulate the identified model, not the local design model made from it (issue 26).

    A controller designed on the local linearisation (:func:`pidplus.control.local_model`) carries
    the model it was identified from (``identified_model()``); a scenario whose plant is the design
    model runs on that one.  Apply it last: the scenario's operating point and setpoints are built
    on the design model first (it passes through the same equilibria, within its fit).
    """
    if d.plant is not d.model:
        return d
    plant = identified_model(d.model)
    return d if plant is d.model else dataclasses.replace(d, plant=plant)


_SCENARIO_KEYS = ("r", "y0", "u0", "d_out", "d_in", "noise_std", "band", "u_min", "u_max")


def apply_scenario(d: Demonstrator, scenario: Mapping[str, Any] | None) -> Demonstrator:
    """Override scenario fields of a demonstrator.

    Parameters
    ----------
    d : Demonstrator
    scenario : mapping, optional
        Any of ``r``, ``y0``, ``u0``, ``d_out``, ``d_in``, ``noise_std``, ``band``, ``u_min``,
        ``u_max``.  A new ``r`` of another length resets unspecified disturbances to zero; a new
        ``y0`` without ``u0`` takes the steady-state input of the plant at ``y0``.

    Returns
    -------
    Demonstrator
        A modified copy.
    """
    if not scenario:
        return d
    bad = [k for k in scenario if k not in _SCENARIO_KEYS]
    if bad:
        raise ValueError(f"unknown scenario key(s) {bad}; allowed: {', '.join(_SCENARIO_KEYS)}")
    kw: dict[str, Any] = {}
    if "r" in scenario:
        r = np.asarray(scenario["r"], dtype=float)
        if r.ndim != 1 or r.size < 2 or not np.all(np.isfinite(r)):
            raise ValueError("scenario r must be a finite 1-D sequence with at least two samples")
        kw["r"] = r
        if r.size != d.r.size:
            kw["d_out"] = np.zeros(r.size)
            kw["d_in"] = np.zeros(r.size)
    for key in ("d_out", "d_in"):
        if key in scenario:
            T = kw.get("r", d.r).size
            arr = np.asarray(scenario[key], dtype=float)
            kw[key] = np.full(T, float(arr)) if arr.ndim == 0 else arr
            if kw[key].shape != (T,):
                raise ValueError(f"scenario {key} must have {T} samples, got {kw[key].shape}")
    for key in ("y0", "u0", "noise_std", "band", "u_min", "u_max"):
        if key in scenario:
            kw[key] = float(scenario[key])
    if "y0" in kw and "u0" not in kw:
        kw["u0"] = steady_state_u(d.plant, kw["y0"], guess=d.u0)
    return dataclasses.replace(d, **kw)


# ---------------------------------------------------------------------------------------------
# PID tuning by simulated on-site experiments
# ---------------------------------------------------------------------------------------------
@dataclass
class TunedPID:
    """One conventional PID and how it was tuned.

    Attributes
    ----------
    label : str
        ``"ZN step"``, ``"CHR load 20%"``...
    rule : str
        The rule name of :data:`pidplus.evaluation.baselines.RULES`.
    controller_type : str
        ``"PID"``, ``"PI"`` or ``"P"``.
    y_op, u_op, du : float
        Operating point of the experiment and its step size / relay amplitude.
    tuning : Tuning or None
        Standard-form (K, Ti, Td); None when the experiment failed.
    experiment : dict
        What the experiment found: ``K, T, L, tau`` (FOPDT of the step test) or ``Ku, Pu,
        samples_per_period`` (relay test).
    notes : list of str
        Warnings of the experiment and any work-around applied.
    error : str or None
        Why no controller could be tuned.
    pid : PID or None
        The commissioned controller (limits and starting point of the scenario).
    """

    label: str
    rule: str
    controller_type: str
    y_op: float
    u_op: float
    du: float
    tuning: Tuning | None = None
    experiment: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    error: str | None = None
    pid: PID | None = None

    @property
    def gains(self) -> dict[str, float]:
        """Parallel-form gains kp, ki, kd (empty if not tuned)."""
        if self.pid is None:
            return {}
        return {"kp": float(self.pid.kp), "ki": float(self.pid.ki), "kd": float(self.pid.kd)}


def _experiment_point(d: Demonstrator, tune_at: float | None) -> tuple[float, float, float]:
    if tune_at is None:
        tune_at = getattr(d, "tune_at", None)
    y_op = 0.5 * (float(np.min(d.r)) + float(np.max(d.r))) if tune_at is None else float(tune_at)
    u_op = steady_state_u(d.plant, y_op, guess=d.u0)
    if not d.u_min <= u_op <= d.u_max:
        raise ValueError(
            f"the steady input {u_op:.4g} for the tuning point y = {y_op:.4g} is outside the actuator "
            f"range [{d.u_min:g}, {d.u_max:g}]"
        )
    span = d.u_max - d.u_min
    if math.isfinite(span):
        du = EXPERIMENT_STEP * span
    else:
        du = 0.1 * abs(u_op) if u_op != 0.0 else 1.0
    if u_op + du > d.u_max:
        du = -du
    return y_op, u_op, du


def _curve_overshoot(st: Any) -> float:
    """Overshoot of a step test's reaction curve past its final value, in % of the final change."""
    y = np.asarray(st.y[st.n_pre :], dtype=float)
    final = float(np.mean(y[-max(y.size // 10, 1) :]))
    if final == 0.0:
        return 0.0
    return float(max(np.max(y / final) - 1.0, 0.0) * 100.0)


def tune_pids(
    d: Demonstrator,
    *,
    rules: Sequence[str] = RULES,
    controller_type: str = "PID",
    tune_at: float | None = None,
    experiment_noise: bool = False,
    seed: int = 0,
) -> list[TunedPID]:
    """Tune conventional PIDs for a demonstrator by simulated step and relay experiments.

    Parameters
    ----------
    d : Demonstrator
        Plant, actuator range and scenario (the experiments run on ``d.plant``).
    rules : sequence of str
        Rules of :data:`pidplus.evaluation.baselines.RULES`.
    controller_type : {"PID", "PI", "P"}
        Controller structure given to the rules.
    tune_at : float, optional
        Output level of the experiments' operating point (default: middle of the setpoint range).
    experiment_noise : bool
        Add the scenario's measurement noise to the experiments (relay hysteresis 3 sigma).
    seed : int
        Seed of the experiments' noise.

    Returns
    -------
    list of TunedPID
        One per rule; a failed experiment gives ``error`` set and ``pid = None``.

    Notes
    -----
    ``tune(rule="zn-ultimate")`` rejects relay limit cycles with fewer than 8 samples per period as
    set by the sampling.  A process whose phase lag comes mostly from a dead time of ``delta``
    samples oscillates under relay feedback with a period of about ``2 delta`` samples, which *is* its
    phase crossover; for such a process (reeling machine: ``delta = 3``, 6 samples per period) the
    relay test is repeated here with :func:`pidplus.evaluation.baselines.relay_test` accepting down to
    :data:`MIN_RELAY_SAMPLES` samples per period, and the fact is recorded in ``notes``.
    """
    y_op, u_op, du = _experiment_point(d, tune_at)
    ly = max(int(d.plant.lags[0]), 1)
    y0 = [y_op] * ly
    noise = float(d.noise_std) if experiment_noise else 0.0
    y1 = steady_state_y(d.plant, u_op + du, guess=y_op)
    sign = 1.0 if (y1 - y_op) / du >= 0 else -1.0  # sign of the process gain (relay direction)
    relay_amp = min(abs(du), u_op - d.u_min, d.u_max - u_op)
    if relay_amp <= 0:
        relay_amp = abs(du)
    out: list[TunedPID] = []
    for rule in rules:
        if rule not in RULE_LABELS:
            raise ValueError(f"unknown rule {rule!r}; choose from {', '.join(RULES)}")
        label = RULE_LABELS[rule] + ("" if controller_type == "PID" else f" {controller_type}")
        rule_, ctype = cast(Rule, rule), cast(Controller, controller_type)  # checked above / by tune
        amp = relay_amp * sign if rule == "zn-ultimate" else du
        rec = TunedPID(label, rule, controller_type, y_op, u_op, float(amp))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                if rule == "zn-ultimate":
                    try:
                        res = tune(d.plant, rule_, ctype, u0=u_op, du=amp, y0=y0, n_settle=20,
                                   hysteresis=3.0 * noise, noise_std=noise, seed=seed, full_output=True)
                        assert isinstance(res, TuneResult) and isinstance(res.experiment, RelayTest)
                        rt = res.experiment
                        tuning = res.tuning
                    except RelayTestError as exc:
                        if "samples per period" not in str(exc):
                            raise
                        rt = relay_test(d.plant, u_op, amp, hysteresis=3.0 * noise, y0=y0, n_settle=20,
                                        noise_std=noise, seed=seed, min_samples_per_period=MIN_RELAY_SAMPLES)
                        tuning = zn_ultimate(rt.Ku, rt.Pu, ctype)
                        rec.notes.append(
                            f"relay limit cycle of {rt.Pu / d.dt:.1f} samples per period refused by "
                            f"baselines.tune (minimum 8); accepted here (phase crossover of a "
                            f"{d.plant.delay}-sample dead time), Ku and Pu are quantised by the sampling"
                        )
                    rec.experiment = {"Ku": float(rt.Ku), "Pu": float(rt.Pu),
                                      "samples_per_period": float(rt.Pu / d.dt), "amplitude": float(rt.a)}
                else:
                    res = tune(d.plant, rule_, ctype, u0=u_op, du=du, y0=y0, noise_std=noise,
                               seed=seed, full_output=True)
                    assert isinstance(res, TuneResult) and res.model is not None  # a step-test rule
                    tuning = res.tuning
                    m = res.model
                    rec.experiment = {"K": float(m.K), "T": float(m.T), "L": float(m.L), "tau": float(m.tau),
                                      "step_overshoot_pct": _curve_overshoot(res.experiment)}
                rec.tuning = Tuning(float(tuning.K), float(tuning.Ti), float(tuning.Td))
                rec.pid = rec.tuning.pid(d.dt, u_min=d.u_min, u_max=d.u_max, u0=d.u0)
            except (ValueError, RelayTestError, ArithmeticError) as exc:
                rec.error = f"{type(exc).__name__}: {exc}"
        for w in caught:
            msg = str(w.message)
            if msg not in rec.notes:
                rec.notes.append(msg)
        out.append(rec)
    return out


# ---------------------------------------------------------------------------------------------
# the comparison
# ---------------------------------------------------------------------------------------------
class _GainRecorder:
    """Wraps an SDP-PID+ controller and records its gain vector at every sample."""

    def __init__(self, ctrl: SDPPIDPlus) -> None:
        self._ctrl = ctrl
        self.gains: list[list[float]] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self._ctrl, name)

    def reset(self) -> None:
        self._ctrl.reset()
        self.gains = []

    def step(self, r: float, y: float) -> float:
        u = self._ctrl.step(r, y)
        self.gains.append([float(v) for v in self._ctrl.k])
        return u


def _gain_summary(rec: _GainRecorder, ctrl: SDPPIDPlus) -> dict[str, dict[str, float]]:
    ctrl.reset()
    start = named_gains(np.asarray(ctrl.k, float), ctrl.states)
    if rec.gains:
        rows = [named_gains(np.asarray(k, float), ctrl.states) for k in rec.gains]
    else:
        rows = [start]
    out: dict[str, dict[str, float]] = {}
    for name, v0 in start.items():
        vals = np.array([row[name] for row in rows], dtype=float)
        out[name] = {"start": float(v0), "min": float(np.min(vals)), "max": float(np.max(vals))}
    return out


@dataclass
class Comparison:
    """The outcome of :func:`compare`.

    Attributes
    ----------
    demonstrator : Demonstrator
        Plant, design and scenario used.
    results : dict of str to SimResult
        One closed-loop run per controller (same noise sequence).
    table : pandas.DataFrame
        One row per controller (index), columns :data:`METRICS` plus ``diverged`` and ``status``
        (``"ok"``, ``"diverged"``, ``"not tuned"`` or ``"outside data"``: the run left the model's
        identified range, :attr:`model_range`; how is in :attr:`left_range`).
    tunings : dict of str to TunedPID
        How each PID was tuned (including failed experiments).
    sdp_gains : dict
        Named SDP-PID+ gains (Eq. 25 convention): ``{name: {"start", "min", "max"}}`` over the run.
    linear_gains : dict
        The held gains of the linear PID+.
    seed : int
    noise_std : float
    diagnostics : dict
        For every PID that does not settle and oscillates (TV(u) more than 5 x the SDP-PID+'s) and
        has derivative action: the same K and Ti without derivative (``Td = 0``) re-run on the same
        scenario, ``{label: {"pi_iae", "pi_overshoot_pct", "pi_settles"}}`` -- evidence for the
        report's "why".
    """

    demonstrator: Demonstrator
    results: dict[str, SimResult]
    table: pd.DataFrame
    tunings: dict[str, TunedPID]
    sdp_gains: dict[str, dict[str, float]]
    linear_gains: dict[str, float]
    seed: int
    noise_std: float
    diagnostics: dict[str, dict[str, float]] = field(default_factory=dict)
    #: the range the model was identified on (its bounds), and how each run that left it did
    model_range: dict[str, tuple[float, float]] = field(default_factory=dict)
    left_range: dict[str, str] = field(default_factory=dict)

    @property
    def name(self) -> str:
        """The demonstrator's name."""
        return self.demonstrator.name

    def findings(self) -> list[str]:
        """Plain-language findings derived from the table (see ``_report.findings``)."""
        from pidplus.evaluation._report import findings

        return findings(self)

    def figure(self) -> Any:
        """Draw the comparison as a matplotlib ``Figure`` (outputs with setpoint and band; inputs)."""
        return _figure(self)

    def plot(self, path: str | Path | None = None) -> Any:
        """Draw the comparison (outputs with setpoint and band; inputs) as a matplotlib Figure.

        Parameters
        ----------
        path : str or Path, optional
            Also save it there as a PNG.

        Returns
        -------
        matplotlib.figure.Figure
        """
        fig = self.figure()
        if path is not None:
            path = Path(path)
            path.parent.mkdir(parents=True, exist_ok=True)
            fig.savefig(path, dpi=110)
        return fig

    def summary(self) -> str:
        """Return the metrics table and the findings as plain text."""
        from pidplus.evaluation._report import fmt

        cols = [*METRICS, "status"]
        head = ["controller", *(METRIC_LABELS.get(c, c) for c in cols)]
        rows = [[str(label), *(fmt(row[c]) if c != "status" else str(row[c]) for c in cols)]
                for label, row in self.table.iterrows()]
        widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
        lines = [f"{self.name}: seed {self.seed}, noise sigma {self.noise_std:g}"]
        lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in [head, *rows]]
        lines += ["", *(f"- {f}" for f in self.findings())]
        return "\n".join(lines)

    def to_html(self, path: str | Path) -> Path:
        """Write a self-contained HTML report (see :mod:`pidplus.evaluation._report`).

        Parameters
        ----------
        path : str or Path

        Returns
        -------
        Path
        """
        from pidplus.evaluation._report import write_html

        return write_html([self], path)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary: metrics, tunings, SDP gains, findings (NaN as None)."""
        metrics = {
            label: {k: row[k] for k in (*METRICS, "status")} for label, row in self.table.iterrows()
        }
        tun = {
            label: {
                "rule": t.rule, "type": t.controller_type, "y_op": t.y_op, "u_op": t.u_op, "du": t.du,
                "K": None if t.tuning is None else t.tuning.K,
                "Ti": None if t.tuning is None else t.tuning.Ti,
                "Td": None if t.tuning is None else t.tuning.Td,
                **t.gains, "experiment": t.experiment, "notes": t.notes, "error": t.error,
            }
            for label, t in self.tunings.items()
        }
        return json_clean({
            "target": self.name, "seed": self.seed, "noise_std": self.noise_std,
            "scenario": self.demonstrator.notes, "metrics": metrics, "tunings": tun,
            "sdp_gains": self.sdp_gains, "linear_gains": self.linear_gains, "findings": self.findings(),
        })


def _select(controllers: Sequence[str] | Mapping[str, Any] | None) -> tuple[list[str], dict[str, Any]]:
    if controllers is None:
        return list(CONTROLLERS), {}
    if isinstance(controllers, Mapping):
        names = [k for k, v in controllers.items() if v is None or isinstance(v, str)]
        custom = {k: v for k, v in controllers.items() if not (v is None or isinstance(v, str))}
        resolved = [controllers[k] or k for k in names]
        return [str(n) for n in resolved], custom
    if isinstance(controllers, str):
        controllers = [controllers]
    return [str(c) for c in controllers], {}


def compare(
    target: Any,
    controllers: Sequence[str] | Mapping[str, Any] | None = None,
    *,
    scenario: Mapping[str, Any] | None = None,
    seed: int = 0,
    noise_std: float | None = None,
    controller_types: Sequence[str] = ("PID",),
    tune_at: float | None = None,
    experiment_noise: bool = False,
    reading: str = "corrected",
    u0: float | None = None,
    y0: float | None = None,
) -> Comparison:
    """Run SDP-PID+, the linear PID+ and classically tuned PIDs through the same scenario.

    Parameters
    ----------
    target : str, Path, Demonstrator or SDPModel
        ``"reeling"``, ``"bitumen"``, a demonstrator, a model or a model file (see
        :func:`resolve_target`; other models get :func:`auto_scenario`).
    controllers : sequence of str or mapping, optional
        Subset of :data:`CONTROLLERS` (default: all); a mapping ``{label: controller}`` adds
        controllers of your own (anything with ``step(r, y)``; a string value names a built-in one).
    scenario : mapping, optional
        Overrides of the scenario (see :func:`apply_scenario`).
    seed : int
        Seed of the measurement noise (the same sequence for every controller) and of noisy
        experiments.
    noise_std : float, optional
        Measurement noise (default: the scenario's).
    controller_types : sequence of {"PID", "PI", "P"}
        Structures tuned by every rule; ``("PID", "PI")`` adds the PI versions (labels
        ``"ZN step PI"``...).
    tune_at : float, optional
        Output level of the tuning experiments (default: middle of the setpoint range).
    experiment_noise : bool
        Run the tuning experiments with the scenario's noise (default noise-free).
    reading : str
        Bitumen tank: reading of Eq. (37)(ii).
    u0, y0 : float, optional
        The user's operating point (a model or controller file): the automatic scenario is built
        there (:func:`at_operating_point`).  A scenario whose operating point or setpoints leave
        the model's identified range (its ``bounds``) is refused (``ValueError``); a run that
        leaves it gets the status ``"outside data"`` and a finding naming the range.

    Returns
    -------
    Comparison
    """
    d = apply_scenario(resolve_target(target, reading=reading), scenario)
    if u0 is not None or y0 is not None:
        d = at_operating_point(d, u0=u0, y0=y0)
    check_scenario_range(d)
    d = identified_plant(d)  # a local-design controller file runs on its identified model
    rng = model_range_of(d.model)
    noise = d.noise_std if noise_std is None else float(noise_std)
    names, custom = _select(controllers)
    rule_of = {v: k for k, v in RULE_LABELS.items()}
    known = set(CONTROLLERS)
    for ct in controller_types:
        if ct not in ("PID", "PI", "P"):
            raise ValueError(f"controller type must be 'PID', 'PI' or 'P', got {ct!r}")
        known |= {f"{RULE_LABELS[r]} {ct}" for r in RULES}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"unknown controller(s) {unknown}; choose from {', '.join(CONTROLLERS)}")

    def run(ctrl: Any) -> SimResult:
        return simulate(d.plant, ctrl, d.r, y0=d.y0, u0=d.u0, d_out=d.d_out, d_in=d.d_in,
                        noise_std=noise, seed=seed)

    results: dict[str, SimResult] = {}
    status: dict[str, str] = {}
    sdp_gains: dict[str, dict[str, float]] = {}
    linear_gains: dict[str, float] = {}
    sdp_ctrl = d.controller()
    if SDP in names:
        rec = _GainRecorder(sdp_ctrl)
        results[SDP] = run(rec)
        sdp_gains = _gain_summary(rec, sdp_ctrl)
    else:
        sdp_gains = _gain_summary(_GainRecorder(sdp_ctrl), sdp_ctrl)
    if LINEAR in names:
        lin = linear_controller(d)
        results[LINEAR] = run(lin)
        lin.reset()
        linear_gains = {k: float(v) for k, v in lin.named_gains().items()}

    tunings: dict[str, TunedPID] = {}
    for ct in controller_types:
        wanted = []
        for n in names:
            base = n if ct == "PID" else (n[: -len(ct) - 1] if n.endswith(f" {ct}") else None)
            if base in rule_of:
                wanted.append(rule_of[base])
        if ct != "PID" and controllers is None:
            wanted = list(RULES)
        if not wanted:
            continue
        for tp in tune_pids(d, rules=wanted, controller_type=ct, tune_at=tune_at,
                            experiment_noise=experiment_noise, seed=seed):
            tunings[tp.label] = tp
    order = [n for n in CONTROLLERS if n in names or n in tunings]
    order += [t for t in tunings if t not in order]
    for label in order:
        if label in (SDP, LINEAR):
            continue
        tuned = tunings.get(label)
        if tuned is None:
            continue
        if tuned.pid is None:
            status[label] = "not tuned"
            continue
        results[label] = run(tuned.pid)
    tau = getattr(sdp_ctrl, "reference_tau", None)
    if tau is not None:  # the same PIDs given the controller's model reference: the feedback compared alone
        from pidplus.evaluation.baselines import ReferencePID

        for label in [n for n in order if n in results and n in tunings]:
            pid = tunings[label].pid
            if pid is None:  # (a row with results has its PID)
                continue
            rl = f"{label} + reference"
            results[rl] = run(ReferencePID(copy.deepcopy(pid), identified_model(d.model), tau, u0=d.u0,
                                           y0=d.y0))
            order.append(rl)
    for label, ctrl in custom.items():
        results[label] = run(ctrl)
        order.append(label)

    rows = []
    ranges_left: dict[str, str] = {}
    for label in order:
        row: dict[str, float | str]
        if label in results:
            res = results[label]
            m = res.metrics(band=d.band)
            row = {k: float(m.get(k, math.nan)) for k in METRICS}
            row["diverged"] = float(m.get("diverged", 0.0))
            row["status"] = "diverged" if row["diverged"] else "ok"
            outside = left_range(res, rng) if rng else None
            if outside is not None and row["status"] == "ok":
                row["status"] = OUTSIDE
                ranges_left[label] = outside
        elif label in status:
            row = {k: math.nan for k in METRICS}
            row["diverged"] = math.nan
            row["status"] = status[label]
        else:
            continue
        row["controller"] = label
        rows.append(row)
    table = pd.DataFrame(rows).set_index("controller")
    diagnostics: dict[str, dict[str, float]] = {}
    ref_tv = float(table.loc[SDP, "tv_u"]) if SDP in table.index else float(np.nanmin(table["tv_u"]))
    for label, tp in tunings.items():
        if label not in table.index or tp.tuning is None or tp.tuning.Td <= 0:
            continue
        trow = table.loc[label]
        if trow["status"] == "ok" and not math.isfinite(trow["settling_time"]) and trow["tv_u"] > 5 * ref_tv:
            pi = PID.from_standard(tp.tuning.K, tp.tuning.Ti, 0.0, d.dt, u_min=d.u_min, u_max=d.u_max,
                                   u0=d.u0)
            m = run(pi).metrics(band=d.band)
            diagnostics[label] = {"pi_iae": float(m["iae"]), "pi_overshoot_pct": float(m["overshoot_pct"]),
                                  "pi_settles": float(math.isfinite(m["settling_time"])),
                                  "pi_tv_u": float(m["tv_u"])}
    return Comparison(
        demonstrator=d, results=results, table=table, tunings=tunings, sdp_gains=sdp_gains,
        linear_gains=linear_gains, seed=int(seed), noise_std=float(noise), diagnostics=diagnostics,
        model_range=rng, left_range=ranges_left,
    )


# ---------------------------------------------------------------------------------------------
# figure
# ---------------------------------------------------------------------------------------------
def _style(label: str, i: int) -> dict[str, Any]:
    if label == SDP:
        return {"color": "black", "lw": 2.0, "zorder": 10}
    if label == LINEAR:
        return {"color": "0.45", "lw": 1.6, "ls": "--", "zorder": 9}
    import matplotlib

    cmap = matplotlib.colormaps["tab10"]
    return {"color": cmap(i % 10), "lw": 0.9, "alpha": 0.7, "zorder": 5}


def _figure(c: Comparison) -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = c.demonstrator
    runs = c.results
    first = next(iter(runs.values()))
    t, xlabel = _time_axis(first.t)
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(11.5, 7), sharex=True, height_ratios=[3, 2])
    r = first.r
    ax1.plot(t, r, "k:", lw=1.2, label="setpoint", zorder=11)
    if d.band:
        ax1.fill_between(t, r - d.band * np.abs(r), r + d.band * np.abs(r), color="0.88",
                         label=f"±{d.band * 100:g} % band", zorder=0)
    rmin, rmax = float(np.min(r)), float(np.max(r))
    span = max(rmax - rmin, d.band * max(abs(rmin), abs(rmax)), 1e-9)
    lo, hi = rmin - 0.6 * span, rmax + 0.6 * span
    clipped = []
    for i, (label, res) in enumerate(runs.items()):
        st = _style(label, i)
        ax1.plot(t, res.y, label=label, **st)
        ax2.step(t, res.u, where="post", label=label, **st)
        y = res.y[np.isfinite(res.y)]
        if y.size and (np.min(y) < lo or np.max(y) > hi):
            clipped.append(label)
    ax1.set_ylim(lo, hi)
    if clipped:
        ax1.text(0.005, 0.99, "y-axis clipped; off-scale: " + ", ".join(clipped), transform=ax1.transAxes,
                 fontsize=7, color="0.25", va="top", zorder=20,
                 bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "none"})
    if math.isfinite(d.u_min) and math.isfinite(d.u_max):
        pad = 0.05 * (d.u_max - d.u_min)
        ax2.set_ylim(d.u_min - pad, d.u_max + pad)
        for v in (d.u_min, d.u_max):
            ax2.axhline(v, color="0.5", lw=0.8, ls=":")
    ax1.set_ylabel(d.y_label)
    ax2.set_ylabel(d.u_label)
    ax2.set_xlabel(xlabel)
    ax1.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, borderaxespad=0.0)
    ax1.grid(alpha=0.3)
    ax2.grid(alpha=0.3)
    ax1.set_title(
        f"{d.name}: SDP-PID+ vs linear PID+ vs tuned PIDs (seed {c.seed}, noise σ = {c.noise_std:g})"
    )
    fig.tight_layout()
    return fig
