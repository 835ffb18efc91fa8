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

Any further top-level table (e.g. ``[identification]``) is model metadata, as in a model file.
Validation is strict (pydantic, unknown keys refused) and every wrong field is named in one
message.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from pidplus.control._specs import LQ, Poles
from pidplus.errors import ConfigError
from pidplus.model._model import SDPModel
from pidplus.runtime._controller import SDPPIDPlus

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
_OPTIONAL = ("structure", "y_range", "dy_max")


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


class LQDesign(_Strict):
    kind: Literal["lq"]
    Q: _Weights = 1.0
    R: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 1.0
    frozen: dict[str, _Finite] | None = None
    scheduled: bool = True
    per_sample: bool = False
    max_iter: Annotated[int, Field(gt=0)] = 200
    tol: Annotated[float, Field(gt=0)] = 1e-10

    @model_validator(mode="after")
    def _combo(self) -> LQDesign:
        if self.per_sample and not self.scheduled:
            raise ValueError("per_sample = true needs scheduled = true")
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


def controller_to_dict(ctrl: SDPPIDPlus) -> dict[str, Any]:
    """Return the controller as the nested dict of the controller-file layout (module docstring)."""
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
    try:
        out = ctrl.model.to_dict()
    except ValueError as exc:
        raise ConfigError(f"cannot save the controller's model: {exc}") from None
    clash = [k for k in ("format", "design", "controller") if k in out]
    if clash:
        raise ConfigError(f"the model's metadata uses reserved table name(s) {clash}; rename them")
    return {"format": FORMAT, **out, "design": design, "controller": c}


def save_controller(ctrl: SDPPIDPlus, path: str | Path) -> Path:
    """Write ``ctrl`` (model, design, limits, operating point) to a controller file (TOML).

    Nothing is written if the controller cannot be represented (e.g. a callable model parameter).
    """
    import tomli_w

    data = controller_to_dict(ctrl)
    path = Path(path)
    header = "# pidplus controller file (format 1): model, design and limits; see docs/runtime.md\n"
    text = header + tomli_w.dumps(data)
    controller_from_dict(tomllib.loads(text), source=str(path))  # round-trip check before writing
    path.write_text(text, encoding="utf-8")
    return path


def controller_from_dict(data: Mapping[str, Any], *, source: str = "controller data") -> SDPPIDPlus:
    """Build the controller from the dict form of a controller file (see the module docstring)."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: expected a table, got {type(data).__name__}")
    if "format" not in data:
        raise ConfigError(
            f"{source}: missing 'format = 1' at the top; is this a controller file "
            "(written by `pidplus design`)?"
        )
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
    try:
        return SDPPIDPlus(model, cf.design.spec(), **kwargs)
    except ValueError as exc:
        raise ConfigError(f"{source}: the design cannot be computed: {exc}") from None


def load_controller(path: str | Path) -> SDPPIDPlus:
    """Read a controller file written by :func:`save_controller` or ``pidplus design``.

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
    return controller_from_dict(data, source=str(path))


def _regular_file(path: Path, what: str, suffix: str) -> None:
    """Refuse what is not a regular ``suffix`` file (a device, a FIFO, a directory) in one line."""
    if path.suffix != suffix:
        raise ConfigError(f"{path}: a {what} is a {suffix} file; give the {suffix} file")
    if path.exists() and not path.is_file():
        raise ConfigError(f"{path}: not a regular file (a device, directory or pipe); give the {what}")
