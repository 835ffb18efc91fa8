"""The controller file: one TOML artefact holding the model, the design and the limits.

``pidplus run``, ``pidplus compare`` and code generation all read this one file, so the controller
that is commissioned is exactly the one that was designed and evaluated.  Layout (``format = 1``)::

    format = 1                      # version of this layout (required)

    [model]                         # the SDP-TF model, in SDPModel's own model-file form
    name = "reeling machine"
    delay = 3
    dt = 0.5
    [parameters]
    a1 = "0.0675*u[k-3] - 0.0564*u[k-2] + 0.2836"
    b3 = 192.0957

    [design]                        # kind = "lq" (Section 3.3.1) or "poles" (Section 3.3.2)
    kind = "lq"
    Q = [1.0, 1.0, 1.0, 1.0, 1.0]   # number, diagonal, matrix or {state name = weight}
    R = 1.0
    frozen = { "u[k-2]" = 0.0, "u[k-3]" = 0.0 }
    scheduled = true                # optional (default true: gains follow Eq. 30)
    per_sample = false              # optional (Riccati at every sample, Eq. 28)
    # optional: the margin-scheduled input weight (design --max-ms; Eq. M3 of docs/conventions.md)
    # R_schedule = { signal = "y[k-1]", knots = [6.0, 7.0, 8.0], R = [0.5, 2.0, 9.0], max_ms = 1.6 }
    # max_ms = 1.6               # the Ms target of design --max-ms (also of a held weight); tune keeps it
    # kind = "poles"; poles = [0.5, [0.6, 0.1], [0.6, -0.1]]   ([re, im] for a complex pole)

    [controller]
    u_min = 0.0                     # required: actuator limits (no silent default)
    u_max = 10.0
    du_max = 1.0                    # optional rate limit per sample
    anti_windup = "back-calculation"  # the one mechanism (see SDPPIDPlus); optional
    form = "pid+"                   # optional ("pid+" or "pi+", n = 1 models only)
    law = "state"                   # optional ("state" Eq. 24, "incremental" Eq. 36, "velocity")
    u0 = 0.0                        # optional operating point (default 0)
    y0 = 0.0
    # optional, for controllers that support them: structure, y_range = [lo, hi], dy_max
    # reference_tau = 30.0          # optional: the model reference (two degrees of freedom, Eqs. R1-R4)

Any further top-level table (e.g. ``[identification]``) is model metadata, as in a model file.
A model with measured inputs carries its ``[inputs.NAME]`` tables (the MISO model file) and
``[controller] v0 = { NAME = level }`` (the measured inputs at the operating point).
Validation is strict (pydantic, unknown keys refused) and every wrong field is named in one
message.

A multivariable controller (:class:`pidplus.runtime.MIMOSDPPIDPlus`) has the MIMO model file's
tables and a ``mimo-lq`` design (``format = 1`` still: the ``[mimo]`` table tells them apart, and
files without it load as before)::

    format = 1
    [mimo]                          # the MIMOModel (pidplus.model): outputs, inputs, name
    outputs = ["xd", "xb"]
    inputs = ["R", "S"]
    [xd.model] ...                  # one MISO model per output
    [xb.model] ...

    [design]
    kind = "mimo-lq"                # pidplus.control.mimo_design
    q_z = [1.0, 2.0]                # per output: number, list, or {output = weight}; also q_e, q_de,
    r = { R = 1.0, S = 0.5 }        #   q_lag; per input q_u and r; q_v (number); Q = {state = w}
    frozen = { xd = { y = 96.0, u = 1.95 }, xb = { y = 0.5, u = 1.71 } }   # design point
    scheduled = true                # optional: gains follow the parameters (Eq. 30 with matrices)
    per_sample = false              # optional: Riccati at every sample

    [controller]
    u_min = [0.0, 0.0]              # required, per input (or one number for all)
    u_max = [5.0, 5.0]
    du_max = [0.2, 0.2]             # optional
    u0 = [1.95, 1.71]               # optional operating point (inputs, outputs, measured inputs)
    y0 = [96.0, 0.5]
    v0 = [2.45]
    # optional: structure = "unity" | "feedback" | "forward", on_nonfinite = "hold" | "raise"
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal, overload

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from pidplus.control._specs import LQ, Poles, WeightSchedule
from pidplus.errors import ConfigError
from pidplus.model._model import SDPModel
from pidplus.runtime._controller import SDPPIDPlus
from pidplus.runtime._mimo import MIMOSDPPIDPlus

__all__ = [
    "FORMAT",
    "save_controller",
    "load_controller",
    "controller_to_dict",
    "controller_from_dict",
    "pydantic_message",
]

#: version of the controller-file layout written by :func:`save_controller`
FORMAT = 1

#: constructor options that newer controllers accept; written only when set, passed only when present
_OPTIONAL = ("structure", "y_range", "dy_max", "reference_tau")

#: at most this many channels (outputs, inputs, measured inputs) in a controller file
MAX_CHANNELS = 64
#: at most this many NMSS states in a multivariable controller file (the design solves a Riccati
#: equation of that order: scipy's solve_discrete_are took 3 s at 200 states, 229 s at 1000, on this
#: project's machine at load 5; the single-loop models' MAX_ORDER is 200 as well)
MAX_STATES = 200


def pydantic_message(exc: ValidationError, source: str) -> str:
    """One line naming every wrong field of a pydantic validation error."""
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"] if not str(p).startswith("function-"))
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown key (check the spelling; see docs/runtime.md)"
        elif err["type"] == "missing":
            msg = "missing (required, no default)"
        elif err["type"] in ("value_error", "assertion_error"):
            # our validators' own one-line message, without pydantic's "Value error, " prefix
            msg = str(err.get("ctx", {}).get("error", msg.partition(", ")[2] or msg))
        parts.append(f"{loc or '<top>'}: {msg}")
    return f"{source}: " + "; ".join(parts)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


_Finite = Annotated[float, Field(allow_inf_nan=False)]
_Weights = _Finite | list[_Finite] | list[list[_Finite]] | dict[str, _Finite]
_Pole = _Finite | Annotated[list[_Finite], Field(min_length=2, max_length=2)]


_Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]


class WeightScheduleTable(_Strict):
    signal: Annotated[str, Field(max_length=32)]
    knots: Annotated[list[_Finite], Field(min_length=1, max_length=1024)]
    R: Annotated[list[_Positive], Field(min_length=1, max_length=1024)]
    max_ms: Annotated[float, Field(gt=1, allow_inf_nan=False)] | None = None

    @model_validator(mode="after")
    def _valid(self) -> WeightScheduleTable:
        self.spec()  # one knot per weight, increasing knots, one lagged signal: named by WeightSchedule
        return self

    def spec(self) -> WeightSchedule:
        return WeightSchedule(self.signal, tuple(self.knots), tuple(self.R), self.max_ms)


class LQDesign(_Strict):
    kind: Literal["lq"]
    Q: _Weights = 1.0
    R: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 1.0
    frozen: dict[str, _Finite] | None = None
    scheduled: bool = True
    per_sample: bool = False
    max_iter: Annotated[int, Field(gt=0)] = 200
    tol: Annotated[float, Field(gt=0)] = 1e-10
    R_schedule: WeightScheduleTable | None = None
    max_ms: Annotated[float, Field(gt=1, allow_inf_nan=False)] | None = None

    @model_validator(mode="after")
    def _combo(self) -> LQDesign:
        if self.per_sample and not self.scheduled:
            raise ValueError("per_sample = true needs scheduled = true")
        if self.R_schedule is not None and self.per_sample:
            raise ValueError("R_schedule (the weight per sample) needs per_sample = false")
        return self

    def spec(self) -> LQ:
        Q = self.Q if not isinstance(self.Q, list) else np.asarray(self.Q, dtype=float)
        return LQ(
            Q=Q,
            R=self.R,
            frozen=self.frozen,
            scheduled=self.scheduled,
            per_sample=self.per_sample,
            max_iter=self.max_iter,
            tol=self.tol,
            R_schedule=None if self.R_schedule is None else self.R_schedule.spec(),
            max_ms=self.max_ms,
        )


class PolesDesign(_Strict):
    kind: Literal["poles"]
    poles: Annotated[list[_Pole], Field(min_length=1)]
    frozen: dict[str, _Finite] | None = None

    @field_validator("poles")
    @classmethod
    def _inside(cls, v: list[Any]) -> list[Any]:
        for p in v:
            z = complex(*p) if isinstance(p, list) else complex(p)
            if abs(z) >= 1:
                raise ValueError(f"pole {z} is not inside the unit circle")
        return v

    def spec(self) -> Poles:
        return Poles(
            poles=[complex(*p) if isinstance(p, list) else p for p in self.poles], frozen=self.frozen
        )


class ControllerSection(_Strict):
    u_min: _Finite
    u_max: _Finite
    du_max: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None
    anti_windup: Literal["back-calculation"] = "back-calculation"
    form: Literal["pid+", "pi+"] | None = None
    law: Literal["state", "incremental", "velocity"] = "state"
    on_nonfinite: Literal["hold", "raise"] = "hold"
    u0: _Finite = 0.0
    y0: _Finite = 0.0
    structure: str | None = None
    y_range: Annotated[list[_Finite], Field(min_length=2, max_length=2)] | None = None
    dy_max: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None
    v0: Annotated[dict[str, _Finite], Field(max_length=MAX_CHANNELS)] | None = None
    reference_tau: Annotated[float, Field(ge=0, le=1e9, allow_inf_nan=False)] | None = None

    @model_validator(mode="after")
    def _limits(self) -> ControllerSection:
        if not self.u_min < self.u_max:
            raise ValueError(f"u_min = {self.u_min} must be below u_max = {self.u_max}")
        if not self.u_min <= self.u0 <= self.u_max:
            raise ValueError(f"u0 = {self.u0} must lie within [u_min, u_max] = [{self.u_min}, {self.u_max}]")
        if self.y_range is not None and not self.y_range[0] < self.y_range[1]:
            raise ValueError(f"y_range = {self.y_range} must be [low, high] with low < high")
        return self


class ControllerFile(_Strict):
    format: Literal[1]
    design: Annotated[LQDesign | PolesDesign, Field(discriminator="kind")]
    controller: ControllerSection


_Names = Annotated[list[str], Field(max_length=MAX_CHANNELS)]
_Channel = _Finite | Annotated[list[_Finite], Field(min_length=1, max_length=MAX_CHANNELS)]
_ChannelWeight = _Channel | Annotated[dict[str, _Finite], Field(max_length=MAX_CHANNELS)]
_Point = dict[str, _Finite | dict[str, _Finite]]


class MIMODesign(_Strict):
    kind: Literal["mimo-lq"]
    q_z: _ChannelWeight = 1.0
    q_e: _ChannelWeight = 1.0
    q_de: _ChannelWeight = 1.0
    q_lag: _ChannelWeight = 1.0
    q_u: _ChannelWeight = 1.0
    q_v: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 0.0
    r: _ChannelWeight = 1.0
    Q: Annotated[dict[str, _Finite], Field(max_length=4096)] | None = None
    form: (Literal["pid+", "pi+"] | Annotated[list[Literal["pid+", "pi+"]], Field(max_length=MAX_CHANNELS)]
           | None) = None
    frozen: Annotated[_Point, Field(max_length=4096)] | None = None
    scheduled: bool = True
    per_sample: bool = False
    max_iter: Annotated[int, Field(gt=0, le=100_000)] = 200
    tol: Annotated[float, Field(gt=0)] = 1e-10

    @model_validator(mode="after")
    def _combo(self) -> MIMODesign:
        if self.per_sample and not self.scheduled:
            raise ValueError("per_sample = true needs scheduled = true")
        return self

    def options(self) -> dict[str, Any]:
        """Return the design as :meth:`MIMOSDPPIDPlus.from_model` takes it."""
        d = self.model_dump(exclude={"kind"}, exclude_none=True)
        if not d.get("per_sample"):
            d.pop("max_iter", None)
            d.pop("tol", None)
        return d


class MIMOControllerSection(_Strict):
    u_min: _Channel
    u_max: _Channel
    du_max: Annotated[float, Field(gt=0, allow_inf_nan=False)] | Annotated[
        list[Annotated[float, Field(gt=0, allow_inf_nan=False)]], Field(min_length=1, max_length=MAX_CHANNELS)
    ] | None = None
    anti_windup: Literal["back-calculation"] = "back-calculation"
    on_nonfinite: Literal["hold", "raise"] = "hold"
    structure: Literal["unity", "feedback", "forward"] = "unity"
    u0: _Channel = 0.0
    y0: _Channel = 0.0
    v0: _Channel = 0.0


class MIMOControllerFile(_Strict):
    format: Literal[1]
    design: MIMODesign
    controller: MIMOControllerSection


def _toml(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _toml(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return _toml(value.tolist())
    if isinstance(value, list | tuple):
        return [_toml(v) for v in value]
    if isinstance(value, complex | np.complexfloating):
        z = complex(value)
        return float(z.real) if z.imag == 0 else [float(z.real), float(z.imag)]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _channels(v: Any) -> Any:
    """Per-channel values for the file: one number when all are equal, else the list."""
    a = np.atleast_1d(np.asarray(v, dtype=float))
    return float(a[0]) if np.all(a == a[0]) else a.tolist()


def mimo_controller_to_dict(ctrl: MIMOSDPPIDPlus) -> dict[str, Any]:
    """Return a multivariable controller as the nested dict of the ``[mimo]`` layout (docstring)."""
    model = ctrl.model
    if model is None or not hasattr(model, "to_dict") or not isinstance(ctrl.design, Mapping):
        raise ConfigError("cannot save a MIMO controller built from a bare gain matrix: a controller file "
                          "holds the model and the design; build it with MIMOSDPPIDPlus.from_model")
    lo, hi = ctrl.u_min, ctrl.u_max
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ConfigError(f"cannot save a controller with infinite actuator limits [{lo.tolist()}, "
                          f"{hi.tolist()}]: a controller file must state the real actuator ranges; pass "
                          "u_min=, u_max=")
    try:  # the design as the file holds it (defaults filled in), checked before anything is written
        spec = MIMODesign.model_validate({"kind": "mimo-lq", **_toml(dict(ctrl.design))})
    except ValidationError as exc:
        raise ConfigError(pydantic_message(exc, "cannot save the MIMO design")) from None
    design: dict[str, Any] = {"kind": "mimo-lq", **spec.options()}
    c: dict[str, Any] = {"u_min": _channels(lo), "u_max": _channels(hi)}
    if ctrl.du_max is not None:
        du = ctrl.du_max
        if not np.all(np.isfinite(du)):
            raise ConfigError(f"du_max = {du.tolist()}: a rate limit on some channels only cannot be saved; "
                              "give every channel one")
        c["du_max"] = _channels(du)
    c.update(anti_windup="back-calculation", on_nonfinite=ctrl.on_nonfinite, structure=ctrl.structure,
             u0=_channels(ctrl.u0), y0=_channels(ctrl.y0))
    if ctrl.R:
        c["v0"] = _channels(ctrl.v0)
    try:
        out = model.to_dict()
    except ValueError as exc:
        raise ConfigError(f"cannot save the controller's model: {exc}") from None
    clash = [k for k in ("format", "design", "controller") if k in out]
    if clash:
        raise ConfigError(f"the model uses reserved table name(s) {clash} (an output's name); rename them")
    return {"format": FORMAT, **out, "design": design, "controller": c}


def controller_to_dict(ctrl: SDPPIDPlus | MIMOSDPPIDPlus) -> dict[str, Any]:
    """Return the controller as the nested dict of the controller-file layout (module docstring)."""
    if isinstance(ctrl, MIMOSDPPIDPlus):
        return mimo_controller_to_dict(ctrl)
    d = ctrl.design
    if isinstance(d, LQ):
        Q = d.Q
        if isinstance(Q, np.ndarray | list | tuple):
            Qa = np.asarray(Q, dtype=float)
            if Qa.ndim == 2 and np.array_equal(Qa, np.diag(np.diag(Qa))):
                Q = np.diag(Qa)  # a diagonal matrix is written as its diagonal (same LQ weights)
        design: dict[str, Any] = {"kind": "lq", "Q": _toml(Q), "R": float(d.R)}
        if d.frozen is not None:
            design["frozen"] = _toml(dict(d.frozen))
        design.update(scheduled=bool(d.scheduled), per_sample=bool(d.per_sample))
        if d.per_sample:
            design.update(max_iter=int(d.max_iter), tol=float(d.tol))
        ws = d.R_schedule
        if ws is not None:  # floats written by repr: the loaded schedule is the same numbers
            design["R_schedule"] = {"signal": ws.signal, "knots": list(ws.knots), "R": list(ws.R),
                                    **({"max_ms": float(ws.max_ms)} if ws.max_ms is not None else {})}
        if d.max_ms is not None:
            design["max_ms"] = float(d.max_ms)
    elif isinstance(d, Poles):
        design = {"kind": "poles", "poles": _toml(np.atleast_1d(np.asarray(d.poles, dtype=complex)))}
        if d.frozen is not None:
            design["frozen"] = _toml(dict(d.frozen))
    else:
        raise ConfigError(f"cannot save design {d!r}: expected LQ(...) or Poles(...)")
    c: dict[str, Any] = {"u_min": float(ctrl.u_min), "u_max": float(ctrl.u_max)}
    if not (math.isfinite(c["u_min"]) and math.isfinite(c["u_max"])):
        raise ConfigError(
            f"cannot save a controller with infinite actuator limits [{ctrl.u_min}, {ctrl.u_max}]: "
            "a controller "
            "file must state the real actuator range; pass u_min=, u_max= to SDPPIDPlus"
        )
    if ctrl.du_max is not None:
        c["du_max"] = float(ctrl.du_max)
    c.update(
        anti_windup="back-calculation",
        form=ctrl.form,
        law=ctrl.law,
        on_nonfinite=ctrl.on_nonfinite,
        u0=float(ctrl.u0),
        y0=float(ctrl.y0),
    )
    for key in _OPTIONAL:
        value = getattr(ctrl, key, None)
        if value is not None:
            c[key] = _toml(value)
    names = tuple(getattr(ctrl, "inputs", None) or ())
    if names:  # a model with measured inputs: their levels at the operating point, by name
        c["v0"] = {n: float(x) for n, x in zip(names, ctrl.v0, strict=True)}
    try:
        out = ctrl.model.to_dict()
    except ValueError as exc:
        raise ConfigError(f"cannot save the controller's model: {exc}") from None
    clash = [k for k in ("format", "design", "controller") if k in out]
    if clash:
        raise ConfigError(f"the model's metadata uses reserved table name(s) {clash}; rename them")
    return {"format": FORMAT, **out, "design": design, "controller": c}


def save_controller(ctrl: SDPPIDPlus | MIMOSDPPIDPlus, path: str | Path) -> Path:
    """Write ``ctrl`` (model, design, limits, operating point) to a controller file (TOML).

    Nothing is written if the controller cannot be represented (e.g. a callable model parameter).
    """
    import tomli_w

    data = controller_to_dict(ctrl)
    path = Path(path)
    header = "# pidplus controller file (format 1): model, design and limits; see docs/runtime.md\n"
    text = header + tomli_w.dumps(data)
    controller_from_dict(tomllib.loads(text), source=str(path), allow_mimo=True)  # round trip before writing
    path.write_text(text, encoding="utf-8")
    return path


def _mimo_order(model: Any) -> int:
    """Return the number of NMSS states of a MIMOModel's design (pidplus.control.mimo_nmss)."""
    outs, ins = list(model.outputs), list(model.inputs)
    mods = [model.models[o] for o in outs]
    n = sum(max(m.n + 1, 3) for m in mods)  # z, e, de, e[k-2]..e[k-(n-1)] (the PID+ forms)
    lengths: dict[str, int] = {}
    for i, m in enumerate(mods):
        lengths[ins[i]] = max(lengths.get(ins[i], 1), m.delay + m.m - 1)
        for mi in m.measured:
            lengths[mi.name] = max(lengths.get(mi.name, 1), mi.nb)
    return n + sum(lengths[u] - 1 for u in ins if u in lengths) + sum(
        v for k, v in lengths.items() if k not in ins)


def _mimo_from_dict(data: Mapping[str, Any], source: str) -> MIMOSDPPIDPlus:
    """Build a multivariable controller from a ``[mimo]`` controller file's dict."""
    from pidplus.model._mimo import MIMOModel

    ours = {k: data[k] for k in ("format", "design", "controller") if k in data}
    if isinstance(ours.get("design"), Mapping) and ours["design"].get("kind") != "mimo-lq":
        raise ConfigError(f"{source}: design.kind = {ours['design'].get('kind')!r} with a [mimo] model; a "
                          "multivariable controller file has kind = 'mimo-lq'")
    try:
        cf = MIMOControllerFile.model_validate(ours)
    except ValidationError as exc:
        raise ConfigError(pydantic_message(exc, source)) from None
    model_part = {k: v for k, v in data.items() if k not in ("format", "design", "controller")}
    head = model_part.get("mimo")
    outs = head.get("outputs") if isinstance(head, Mapping) else None
    if isinstance(outs, list) and len(outs) > MAX_CHANNELS:  # before any model is built
        raise ConfigError(f"{source}: [mimo] outputs lists {len(outs)} outputs, more than MAX_CHANNELS = "
                          f"{MAX_CHANNELS}")
    try:
        model = MIMOModel.from_dict(model_part, source=source)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if len(model.disturbances) > MAX_CHANNELS:
        raise ConfigError(f"{source}: {len(model.disturbances)} measured inputs, more than MAX_CHANNELS = "
                          f"{MAX_CHANNELS}")
    n_states = _mimo_order(model)
    if n_states > MAX_STATES:
        raise ConfigError(f"{source}: the multivariable NMSS would have {n_states} states, more than "
                          f"MAX_STATES = {MAX_STATES}; resample more slowly (shorter delays) or split the "
                          "plant")
    c = cf.controller
    kwargs: dict[str, Any] = {"u_min": c.u_min, "u_max": c.u_max, "du_max": c.du_max,
                              "on_nonfinite": c.on_nonfinite, "structure": c.structure,
                              "u0": c.u0, "y0": c.y0, "v0": c.v0}
    for key in ("u_min", "u_max", "du_max", "u0", "y0", "v0"):
        v, n = kwargs[key], len(model.disturbances) if key == "v0" else len(model.outputs)
        if isinstance(v, list) and len(v) != n:
            raise ConfigError(f"{source}: controller.{key} has {len(v)} values for {n} channels; give one "
                              "per channel (or one number for all)")
    try:
        return MIMOSDPPIDPlus.from_model(model, cf.design.options(), **kwargs)
    except ValueError as exc:
        raise ConfigError(f"{source}: the design cannot be computed: {exc}") from None


def _refuse_mimo(data: Mapping[str, Any], source: str) -> ConfigError:
    head = data.get("mimo")
    outs = head.get("outputs") if isinstance(head, Mapping) else None
    return ConfigError(
        f"{source}: a multivariable controller file ([mimo], outputs {outs}); this runs single-loop "
        "controllers only: running a MIMO controller on the plant (pidplus run) is not yet supported; "
        "simulate it with pidplus.simulate(model, load_controller(path, allow_mimo=True), r)"
    )


@overload
def controller_from_dict(data: Mapping[str, Any], *, source: str = ...,
                         allow_mimo: Literal[False] = ...) -> SDPPIDPlus: ...
@overload
def controller_from_dict(data: Mapping[str, Any], *, source: str = ...,
                         allow_mimo: bool) -> SDPPIDPlus | MIMOSDPPIDPlus: ...
def controller_from_dict(data: Mapping[str, Any], *, source: str = "controller data",
                         allow_mimo: bool = False) -> SDPPIDPlus | MIMOSDPPIDPlus:
    """Build the controller from the dict form of a controller file (see the module docstring).

    A multivariable file (``[mimo]``) gives a :class:`MIMOSDPPIDPlus` with ``allow_mimo=True``;
    without it, it is refused in one line (the single-loop tools cannot run it).
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: expected a table, got {type(data).__name__}")
    if "format" not in data:
        raise ConfigError(
            f"{source}: missing 'format = 1' at the top; is this a controller file "
            "(written by `pidplus design`)?"
        )
    if "mimo" in data:
        if not allow_mimo:
            raise _refuse_mimo(data, source)
        return _mimo_from_dict(data, source)
    ours = {k: data[k] for k in ("format", "design", "controller") if k in data}
    try:
        cf = ControllerFile.model_validate(ours)
    except ValidationError as exc:
        raise ConfigError(pydantic_message(exc, source)) from None
    model_part = {k: v for k, v in data.items() if k not in ("format", "design", "controller")}
    try:
        model = SDPModel.from_dict(model_part, source=source)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    c = cf.controller
    kwargs: dict[str, Any] = {
        "u_min": c.u_min,
        "u_max": c.u_max,
        "du_max": c.du_max,
        "form": c.form,
        "law": c.law,
        "on_nonfinite": c.on_nonfinite,
        "u0": c.u0,
        "y0": c.y0,
    }
    for key in _OPTIONAL:
        value = getattr(c, key)
        if value is None:
            continue
        kwargs[key] = tuple(value) if key == "y_range" else value
    if c.v0 is not None:
        kwargs["v0"] = dict(c.v0)
    try:
        return SDPPIDPlus(model, cf.design.spec(), **kwargs)
    except ValueError as exc:
        raise ConfigError(f"{source}: the design cannot be computed: {exc}") from None


@overload
def load_controller(path: str | Path, *, allow_mimo: Literal[False] = ...) -> SDPPIDPlus: ...
@overload
def load_controller(path: str | Path, *, allow_mimo: bool) -> SDPPIDPlus | MIMOSDPPIDPlus: ...
def load_controller(path: str | Path, *, allow_mimo: bool = False) -> SDPPIDPlus | MIMOSDPPIDPlus:
    """Read a controller file written by :func:`save_controller` or ``pidplus design``.

    ``allow_mimo=True`` also reads a multivariable controller file (a :class:`MIMOSDPPIDPlus`);
    without it such a file is refused in one line naming it.

    Raises
    ------
    ConfigError
        One line naming every wrong field, or why the design cannot be computed.
    FileNotFoundError
        If ``path`` does not exist.
    """
    from pidplus.model._model import read_toml

    path = Path(path)
    _regular_file(path, "controller file", ".toml")
    data = read_toml(path, what="controller file", error=ConfigError)
    return controller_from_dict(data, source=str(path), allow_mimo=allow_mimo)


def _regular_file(path: Path, what: str, suffix: str) -> None:
    """Refuse what is not a regular ``suffix`` file (a device, a FIFO, a directory) in one line."""
    if path.suffix != suffix:
        raise ConfigError(f"{path}: a {what} is a {suffix} file; give the {suffix} file")
    if path.exists() and not path.is_file():
        raise ConfigError(f"{path}: not a regular file (a device, directory or pipe); give the {what}")
