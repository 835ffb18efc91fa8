"""Monte Carlo robustness of a nominal controller against plant-parameter uncertainty.

The *nominal* controller (designed from the nominal model) runs, unchanged, against many plants
whose parameters are drawn at random; every draw sees the scenario of the demonstrator (setpoints,
load disturbance, measurement noise).  Parameters are drawn

* **from a covariance** (multivariate normal on the parameter vector): from an identification
  result with ``.params`` / ``.cov`` (and optionally ``.param_names``, as
  :class:`pidplus.ident.SRIVResult`), or from a model file / :class:`~pidplus.model._model.SDPModel` whose
  ``meta`` has a table with ``cov`` (matrix), ``param_names`` and ``params``; a table with only the
  standard errors ``se = {name: value}`` (what :meth:`SRIVResult.to_model` writes) gives a diagonal
  covariance (correlations ignored, stated in the summary);
* **from ranges** (uniform, independent per entry), e.g. ``{"b3": (150, 230), "a1": "±10%"}`` or the
  string ``"b3=150:230,a1=±10%"`` (parsed with regular expressions, never ``eval``).

What is perturbed (:class:`Perturbation`):

=====================  ======================  ===================================================
entry                  constant parameter      expression (state-dependent) parameter
=====================  ======================  ===================================================
``name=lo:hi``         value ~ U(lo, hi)       its constant (intercept) term ~ U(lo, hi): the whole
                                               expression is shifted (error if it has none)
``name=±x``            value + U(-x, x)        expression + U(-x, x) (shift)
``name=±x%``           value (1 + U(-x, x)%)   expression (1 + U(-x, x)%) (scale)
``name.cI=...``        --                      the I-th numeric literal of the expression (0-based,
                                               in text order, without its sign), same three forms
covariance draw        value = draw            expression + (draw - mean) (shift)
=====================  ======================  ===================================================

``offset`` may be perturbed like a parameter.  In a *covariance* the row ``offset`` is, as in
:mod:`pidplus.ident` (``SRIVResult.params``, the ``se`` table of ``to_model``), the output offset c of
y = B/A u + c, not the equation constant of Eq. (3); each draw's model constant is c A(1) =
c (1 + a_1 + .. + a_n) computed with that draw's a_i (so the a parameters must be constants).
Without ranges and without a covariance every ``a``/``b`` parameter is scaled by ``±5%``
(:data:`DEFAULT_RANGE`).

The perturbed plant is a *vectorised plant* (:class:`PerturbedPlant`): its parameters are arrays of
shape (N,), and ``output(Y, U)`` works on (L, N) histories, as :func:`pidplus.simulate_batch` expects.

Scale-out: the draws are split into chunks of ``chunk`` draws; chunk i takes its random numbers
(parameters and noise) from ``np.random.SeedSequence(seed).spawn(n_chunks)[i]``, so the result is the
same whatever runs the chunks: serially, in local processes (:class:`concurrent.futures.
ProcessPoolExecutor`) or on a Dask cluster (``dask.distributed.Client``).

Per draw: IAE, ISE, overshoot, settling time, % inside the band, TV(u), % saturated (as
:func:`pidplus.sim._simulation.metrics`), *stable* = finite and max |y| <= 10 max(|r|, |y0|, range of r),
*in band* = stable and |y - r| <= band |r| over the last 10 % of every constant-setpoint segment
(the loop has settled inside the band before every setpoint change and at the end); segments whose
setpoint is within 1 % of max |r| of zero are not checked (a band relative to zero is empty).  With a
saturating actuator a loop that loses stability usually ends in a bounded limit cycle: it then counts
as *stable* (bounded) but not *in band*; ``settled_fraction`` in the summary tells them apart.
"""

from __future__ import annotations

import concurrent.futures as cf
import copy
import math
import multiprocessing
import os
import re
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pidplus.model._model import Param, SDPModel
from pidplus.model.expr import compile_tree, constant_term, literals, substitute_literals, to_text
from pidplus.sim._simulation import SimResult, metrics, setpoint_changes, simulate, simulate_batch

__all__ = [
    "DEFAULT_RANGE",
    "Covariance",
    "Perturbation",
    "PerturbedPlant",
    "Range",
    "RangeError",
    "RobustnessResult",
    "batch_metrics",
    "covariance_from",
    "parse_ranges",
    "robustness",
]

#: perturbation used when neither ranges nor a covariance are available
DEFAULT_RANGE = "±5%"
#: draws x samples above which ``scheduler=None`` runs in local processes
AUTO_PROCESSES = 5_000_000
#: at most this many time points are kept per draw for the envelope plot
ENVELOPE_POINTS = 500
#: at most about this many draws keep their (thinned) traces for the envelope plot; the metrics of
#: every draw are accumulated inside the simulation loop (O(draws) memory)
ENVELOPE_DRAWS = 2000

FloatArray = NDArray[np.float64]


class RangeError(ValueError):
    """A range or covariance specification that cannot be used (the message says why)."""


# ---------------------------------------------------------------------------------------------
# ranges
# ---------------------------------------------------------------------------------------------
_NUM = r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?"
_UNUM = r"(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?"
_RANGE_RE = re.compile(rf"^\s*({_NUM})\s*:\s*({_NUM})\s*$")
_PM_RE = re.compile(rf"^\s*(?:±|\+-|\+/-)\s*({_UNUM})\s*(%?)\s*$")
_KEY_RE = re.compile(r"^\s*(offset|[ab][1-9]\d*)(?:\.c(\d+))?\s*$")


@dataclass(frozen=True)
class Range:
    """One entry of a range specification (see the module docstring).

    Attributes
    ----------
    key : str
        As written: ``"b3"``, ``"a1.c0"``, ``"offset"``.
    param : str
        The parameter: ``"b3"``.
    coef : int or None
        Index of the perturbed numeric literal of an expression, None for the whole parameter.
    mode : {"uniform", "abs", "rel"}
        ``lo:hi`` (absolute bounds), ``±x`` (absolute half-width) or ``±x%`` (relative).
    lo, hi : float
        Bounds (``uniform``) or -x, +x (``abs``; ``rel`` as a fraction, 10 % -> -0.1, 0.1).
    """

    key: str
    param: str
    coef: int | None
    mode: str
    lo: float
    hi: float

    def text(self) -> str:
        """Return the entry in the string syntax."""
        if self.mode == "uniform":
            return f"{self.key}={self.lo:g}:{self.hi:g}"
        if self.mode == "abs":
            return f"{self.key}=±{self.hi:g}"
        return f"{self.key}=±{100 * self.hi:g}%"


def _parse_value(key: str, value: Any) -> tuple[str, float, float]:
    if isinstance(value, tuple | list):
        if len(value) != 2:
            raise RangeError(f"range for {key!r} must be a pair (lo, hi), got {value!r}")
        try:
            lo, hi = (float(v) for v in value)
        except (TypeError, ValueError):
            raise RangeError(f"range for {key!r} must hold two numbers, got {value!r}") from None
        mode = "uniform"
    elif isinstance(value, str):
        m = _RANGE_RE.match(value)
        p = _PM_RE.match(value)
        if m:
            lo, hi, mode = float(m.group(1)), float(m.group(2)), "uniform"
        elif p:
            x = float(p.group(1))
            if p.group(2):
                x /= 100.0
                mode = "rel"
            else:
                mode = "abs"
            lo, hi = -x, x
        else:
            raise RangeError(
                f"cannot read the range {value!r} for {key!r}: expected lo:hi (e.g. 150:230), ±x "
                "(e.g. ±0.01) or ±x% (e.g. ±10%); '+-' may replace '±'"
            )
    else:
        raise RangeError(f"range for {key!r} must be a (lo, hi) pair or a string, got {type(value).__name__}")
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise RangeError(f"range for {key!r} must be finite, got {value!r}")
    if lo > hi:
        raise RangeError(f"range for {key!r} has lo > hi ({lo:g} > {hi:g})")
    if mode == "rel" and hi >= 1.0:
        raise RangeError(f"relative range for {key!r} must be below ±100 %, got {value!r}")
    return mode, lo, hi


def parse_ranges(spec: str | Mapping[str, Any] | None, model: SDPModel | None = None) -> list[Range]:
    """Parse a range specification without ``eval``.

    Parameters
    ----------
    spec : str or mapping or None
        ``"b3=150:230,a1=±10%,a1.c0=±5%"`` or ``{"b3": (150, 230), "a1": "±10%"}``.
    model : SDPModel, optional
        If given, every entry is checked against it: the parameter must exist, a literal index must
        exist in an expression parameter, an absolute range on an expression needs a constant term.

    Returns
    -------
    list of Range
        Sorted by key (the order the random numbers are drawn in).

    Raises
    ------
    RangeError
        Malformed text, unknown parameters, duplicate keys, lo > hi, non-finite numbers.
    """
    if spec is None:
        return []
    items: list[tuple[str, Any]] = []
    if isinstance(spec, str):
        if not spec.strip():
            return []
        for part in spec.split(","):
            if not part.strip():
                raise RangeError(f"empty entry in the range specification {spec!r} (stray comma?)")
            if "=" not in part:
                raise RangeError(f"range entry {part.strip()!r} needs the form name=range, e.g. b3=150:230")
            k, v = part.split("=", 1)
            items.append((k.strip(), v.strip()))
    elif isinstance(spec, Mapping):
        items = [(str(k).strip(), v) for k, v in spec.items()]
    else:
        raise RangeError(f"ranges must be a string or a mapping, got {type(spec).__name__}")
    seen: set[str] = set()
    out: list[Range] = []
    params = model.params if model is not None else None
    for key, value in items:
        km = _KEY_RE.match(key)
        if km is None:
            raise RangeError(
                f"unknown range key {key!r}: use a parameter name (a1, b3, offset) or a literal of an "
                "expression parameter (a1.c0)"
            )
        name = km.group(1)
        coef = None if km.group(2) is None else int(km.group(2))
        norm = name if coef is None else f"{name}.c{coef}"
        if norm in seen:
            raise RangeError(f"range for {norm!r} given twice")
        seen.add(norm)
        mode, lo, hi = _parse_value(norm, value)
        rng = Range(norm, name, coef, mode, lo, hi)
        if model is not None:
            _check_range(rng, model, params)
        out.append(rng)
    return sorted(out, key=lambda r: r.key)


def _param(model: SDPModel, name: str, params: Mapping[str, Any] | None = None) -> Any:
    if name == "offset":
        return model.offset
    params = model.params if params is None else params
    if name not in params:
        raise RangeError(
            f"the model has no parameter {name!r}; its parameters are {', '.join(params)}, offset"
        )
    return params[name]


def _check_range(r: Range, model: SDPModel, params: Mapping[str, Any] | None) -> None:
    p = _param(model, r.param, params)
    if p.kind == "callable":
        raise RangeError(f"{r.param} is a Python callable: only numbers and expressions can be perturbed")
    tree = p.expr.tree if p.expr is not None and not p.constant else None
    if r.coef is not None:
        if tree is None:
            raise RangeError(f"{r.key}: {r.param} = {p.text()} is a constant; perturb it as {r.param}=...")
        n = len(literals(tree))
        if r.coef >= n:
            raise RangeError(f"{r.key}: {r.param} = {p.text()!r} has {n} numeric literal(s) (c0..c{n - 1})")
    elif tree is not None and r.mode == "uniform" and constant_term(tree) is None:
        raise RangeError(
            f"{r.param} = {p.text()!r} has no constant term to draw from {r.lo:g}:{r.hi:g}; use ±x% (scales "
            f"the expression), ±x (shifts it) or a literal range such as {r.param}.c0=..."
        )


# ---------------------------------------------------------------------------------------------
# covariance
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Covariance:
    """A multivariate normal on named parameters.

    Attributes
    ----------
    names : tuple of str
    mean : ndarray, shape (p,)
    cov : ndarray, shape (p, p)
    factor : ndarray, shape (p, p)
        ``factor @ factor.T == cov`` (from the symmetric eigendecomposition; computed once, so every
        worker uses the very same factor).
    source : str
        Where it came from (for the summary).
    """

    names: tuple[str, ...]
    mean: FloatArray
    cov: FloatArray
    factor: FloatArray
    source: str

    @classmethod
    def build(cls, names: Sequence[str], mean: Any, cov: Any, source: str = "covariance") -> Covariance:
        """Validate and factor a covariance.

        Raises
        ------
        RangeError
            Shapes that do not match, duplicate names, non-finite, asymmetric or indefinite matrices.
        """
        names = tuple(str(n) for n in names)
        if len(set(names)) != len(names):
            raise RangeError(f"{source}: duplicate parameter names {names}")
        try:
            mu = np.asarray(mean, dtype=float).reshape(-1)
            c = np.asarray(cov, dtype=float)
        except (TypeError, ValueError):
            raise RangeError(f"{source}: the mean and covariance must be numeric arrays") from None
        p = len(names)
        if mu.shape != (p,):
            raise RangeError(f"{source}: {p} parameter names but a mean of shape {mu.shape}")
        if c.shape != (p, p):
            raise RangeError(f"{source}: covariance must be {p} x {p} for {names}, got shape {c.shape}")
        if not (np.all(np.isfinite(mu)) and np.all(np.isfinite(c))):
            raise RangeError(f"{source}: the mean and covariance must be finite")
        scale = max(float(np.max(np.abs(c))), 1e-300)
        if np.max(np.abs(c - c.T)) > 1e-8 * scale:
            raise RangeError(f"{source}: the covariance matrix is not symmetric")
        cs = 0.5 * (c + c.T)
        w, V = np.linalg.eigh(cs)
        if w.min() < -1e-8 * max(w.max(), 1e-300):
            raise RangeError(
                f"{source}: the covariance matrix is not positive semi-definite (smallest eigenvalue "
                f"{w.min():.3g})"
            )
        factor = V * np.sqrt(np.clip(w, 0.0, None))
        return cls(names, mu, cs, factor, source)


def _const(p: Param) -> float:
    """Return the value of a constant parameter (the callers have checked ``p.constant``)."""
    assert p.value is not None  # constant means value is not None (Param.constant)
    return float(p.value)


def _a_sum(model: SDPModel) -> float:
    """A(1) = 1 + sum a_i of a model whose a parameters are constants."""
    if not all(p.constant for p in model.a_params):
        raise RangeError("a covariance row 'offset' (output offset c) needs constant a parameters: "
                         "the model constant is c (1 + a_1 + .. + a_n)")
    return 1.0 + sum(_const(p) for p in model.a_params)


def _nominal_value(model: SDPModel, name: str, where: str) -> float:
    """Nominal value of a covariance row (the output offset c for ``offset``)."""
    if name == "offset":
        off = model.offset
        if not off.constant:
            raise RangeError(f"{where}: the model offset is an expression; it cannot carry a covariance")
        a1 = _a_sum(model)
        if a1 == 0.0:
            raise RangeError(f"{where}: A(1) = 0 (integrating model): no output offset c")
        return _const(off) / a1
    p = _param(model, name)
    if not p.constant:
        raise RangeError(f"{where}: {name} is an expression; give its nominal value in params")
    return float(p.value)


def _model_param_names(model: SDPModel) -> list[str]:
    return [p.name for p in (*model.a_params, *model.b_params)]


def covariance_from(obj: Any, model: SDPModel | None = None) -> Covariance | None:
    """Find a parameter covariance in an identification result, a mapping or a model's metadata.

    Parameters
    ----------
    obj : object
        * anything with ``.params`` and ``.cov`` (e.g. :class:`pidplus.ident.SRIVResult`); names from
          ``.param_names`` or the model order a1..an, b.. (+ offset);
        * a mapping ``{"param_names" | "names": [...], "params" | "mean": [...], "cov": [[...]]}``;
        * an :class:`SDPModel`: its ``meta`` tables are searched for such a mapping (key ``cov`` or
          ``covariance``), else for standard errors ``se = {name: value}`` (diagonal covariance).
    model : SDPModel, optional
        The model the names must belong to (default ``obj`` itself if it is a model, or
        ``obj.to_model()``).

    Returns
    -------
    Covariance or None
        None when ``obj`` carries no covariance information.

    Raises
    ------
    RangeError
        Information present but unusable (names not in the model, bad matrix...).
    """
    if model is None:
        if isinstance(obj, SDPModel):
            model = obj
        elif hasattr(obj, "to_model"):
            model = obj.to_model()
    cov: Covariance | None = None
    if hasattr(obj, "params") and hasattr(obj, "cov") and not isinstance(obj, SDPModel):
        params = np.asarray(obj.params, dtype=float).reshape(-1)
        names = list(getattr(obj, "param_names", []) or [])
        if not names:
            if model is None:
                raise RangeError("the covariance source has no param_names and no model to name them")
            names = _model_param_names(model)
            if len(names) + 1 == params.size:
                names.append("offset")
        cov = Covariance.build(names, params, obj.cov, source=type(obj).__name__)
    elif isinstance(obj, Mapping):
        cov = _cov_from_mapping(obj, model, "covariance mapping")
    elif isinstance(obj, SDPModel):
        for tname, table in obj.meta.items():
            if isinstance(table, Mapping) and ("cov" in table or "covariance" in table):
                cov = _cov_from_mapping(table, obj, f"model meta [{tname}]")
                break
        if cov is None:
            for tname, table in obj.meta.items():
                se = table.get("se") if isinstance(table, Mapping) else None
                if isinstance(se, Mapping) and se:
                    names = [str(k) for k in se]
                    means = [_nominal_value(obj, n, f"model meta [{tname}].se") for n in names]
                    sd = np.array([float(se[n]) for n in names])
                    cov = Covariance.build(names, means, np.diag(sd**2),
                                           source=f"model meta [{tname}].se (standard errors only: "
                                                  "correlations ignored)")
                    break
    if cov is not None and model is not None:
        for n in cov.names:
            p = _param(model, n)
            if p.kind == "callable":
                raise RangeError(f"{n} is a Python callable and cannot be perturbed")
        if "offset" in cov.names:
            _nominal_value(model, "offset", cov.source)  # checks the a parameters are constants
    return cov


def _cov_from_mapping(table: Mapping[str, Any], model: SDPModel | None, source: str) -> Covariance:
    c = table.get("cov", table.get("covariance"))
    names = table.get("param_names", table.get("names"))
    params = table.get("params", table.get("mean"))
    if isinstance(params, Mapping):
        if names is None:
            names = list(params)
        params = [params[n] for n in names]
    if names is None:
        if model is None:
            raise RangeError(f"{source}: no param_names and no model to name the covariance rows")
        names = _model_param_names(model)
    names = [str(n) for n in names]
    if params is None:
        if model is None:
            raise RangeError(f"{source}: no params (the mean of the distribution)")
        params = [_nominal_value(model, n, source) for n in names]
    return Covariance.build(names, params, c, source=source)


# ---------------------------------------------------------------------------------------------
# the perturbation and the vectorised plant
# ---------------------------------------------------------------------------------------------
@dataclass
class Perturbation:
    """How parameters are drawn and applied (picklable; closures are built in :meth:`plant`).

    Parameters
    ----------
    model : SDPModel
        The nominal plant.
    ranges : list of Range, optional
    covariance : Covariance, optional
        Exactly one of ``ranges`` / ``covariance``.
    """

    model: SDPModel
    ranges: list[Range] = field(default_factory=list)
    covariance: Covariance | None = None

    def __post_init__(self) -> None:
        if self.covariance is not None and self.ranges:
            raise RangeError("give either ranges or a covariance, not both")
        if self.covariance is None and not self.ranges:
            raise RangeError("nothing to perturb: no ranges and no covariance")
        params = self.model.params
        for r in self.ranges:
            _check_range(r, self.model, params)

    @property
    def columns(self) -> list[str]:
        """Names of the drawn quantities (one array per name in :meth:`draw`)."""
        if self.covariance is not None:
            return list(self.covariance.names)
        return [r.key for r in self.ranges]

    def draw(self, rng: np.random.Generator, n: int) -> dict[str, FloatArray]:
        """Draw ``n`` samples of every column (ranges: in key order; covariance: one normal matrix).

        For ranges the column is the drawn quantity itself: the value (``lo:hi``), the offset
        (``±x``) or the relative change (``±x%``).
        """
        if self.covariance is not None:
            cv = self.covariance
            z = rng.standard_normal((n, len(cv.names)))
            x = cv.mean[None, :] + z @ cv.factor.T
            return {name: x[:, i].copy() for i, name in enumerate(cv.names)}
        return {r.key: rng.uniform(r.lo, r.hi, n) if r.hi > r.lo else np.full(n, r.lo) for r in self.ranges}

    def nominal(self, n: int) -> dict[str, FloatArray]:
        """Columns that reproduce the nominal plant exactly (for checks)."""
        if self.covariance is not None:
            cv = self.covariance
            out: dict[str, FloatArray] = {}
            for i, name in enumerate(cv.names):
                p = _param(self.model, name)
                if name == "offset":
                    out[name] = np.full(n, _nominal_value(self.model, name, cv.source))
                else:
                    out[name] = np.full(n, float(p.value) if p.constant else cv.mean[i])
            return out
        cols: dict[str, FloatArray] = {}
        for r in self.ranges:
            p = _param(self.model, r.param)
            if r.mode != "uniform":
                cols[r.key] = np.zeros(n)
            elif r.coef is not None:
                cols[r.key] = np.full(n, literals(p.expr.tree)[r.coef])
            elif p.constant:
                cols[r.key] = np.full(n, float(p.value))
            else:
                cols[r.key] = np.full(n, constant_term(p.expr.tree))
        return cols

    def _recipes(self, cols: Mapping[str, FloatArray]) -> dict[str, dict[str, Any]]:
        """Per parameter: absolute value / literal replacements / shift / scale arrays."""
        rec: dict[str, dict[str, Any]] = {}

        def entry(name: str) -> dict[str, Any]:
            return rec.setdefault(name, {"value": None, "lits": {}, "shift": None, "scale": None})

        def add(e: dict[str, Any], key: str, v: FloatArray, op: str) -> None:
            if e[key] is None:
                e[key] = v
            else:
                e[key] = e[key] + v if op == "+" else e[key] * v

        if self.covariance is not None:
            cv = self.covariance
            for i, name in enumerate(cv.names):
                if name == "offset":
                    continue
                p = _param(self.model, name)
                e = entry(name)
                if p.constant:
                    e["value"] = np.asarray(cols[name], float)
                else:
                    add(e, "shift", np.asarray(cols[name], float) - cv.mean[i], "+")
            if "offset" in cv.names:  # output offset c -> equation constant c A(1) of this draw
                a1: FloatArray | float = 1.0
                for p in self.model.a_params:
                    a1 = a1 + (np.asarray(cols[p.name], float) if p.name in cols else _const(p))
                entry("offset")["value"] = np.asarray(cols["offset"], float) * a1
            return rec
        for r in self.ranges:
            p = _param(self.model, r.param)
            x = np.asarray(cols[r.key], float)
            e = entry(r.param)
            if r.coef is not None:
                nominal = literals(p.expr.tree)[r.coef]
                if r.mode == "uniform":
                    e["lits"][r.coef] = x
                else:
                    e["lits"][r.coef] = nominal + x if r.mode == "abs" else nominal * (1 + x)
            elif r.mode == "rel":
                add(e, "scale", 1.0 + x, "*")
            elif p.constant:
                if r.mode == "uniform":
                    e["value"] = x
                else:
                    add(e, "shift", x, "+")
            elif r.mode == "uniform":
                add(e, "shift", x - constant_term(p.expr.tree), "+")
            else:
                add(e, "shift", x, "+")
        return rec

    def plant(self, cols: Mapping[str, FloatArray]) -> PerturbedPlant:
        """Build the vectorised plant for drawn columns (all of one length N)."""
        n = {np.asarray(v).shape[0] for v in cols.values()}
        if len(n) != 1:
            raise ValueError("all drawn columns must have the same length")
        return PerturbedPlant(self.model, self._recipes(cols), n.pop())

    def describe(self) -> list[str]:
        """One line per perturbed quantity, saying exactly what is changed."""
        lines = []
        if self.covariance is not None:
            cv = self.covariance
            sd = np.sqrt(np.diag(cv.cov))
            lines.append(f"multivariate normal from {cv.source}")
            for i, name in enumerate(cv.names):
                p = _param(self.model, name)
                if name == "offset":
                    what = "output offset c; the model constant is c A(1) with the draw's a_i"
                else:
                    what = "value" if p.constant else f"expression {p.text()!r} shifted by (draw - mean)"
                lines.append(f"{name}: mean {cv.mean[i]:.6g}, sd {sd[i]:.3g} ({what})")
            return lines
        for r in self.ranges:
            p = _param(self.model, r.param)
            if r.coef is not None:
                lit = literals(p.expr.tree)[r.coef]
                lines.append(f"{r.text()}: literal c{r.coef} = {lit:g} of {r.param} = {p.text()!r}")
            elif r.mode == "rel":
                lines.append(f"{r.text()}: {r.param} = {p.text()} scaled by 1 + U({r.lo:+.3g}, {r.hi:+.3g})")
            elif p.constant:
                how = (f"uniform on [{r.lo:g}, {r.hi:g}]" if r.mode == "uniform"
                       else f"+ U({r.lo:g}, {r.hi:g})")
                lines.append(f"{r.text()}: {r.param} = {p.text()} {how}")
            elif r.mode == "uniform":
                c0 = constant_term(p.expr.tree)
                lines.append(f"{r.text()}: constant term {c0:g} of {r.param} = {p.text()!r} drawn uniformly "
                             f"from [{r.lo:g}, {r.hi:g}] (expression shifted)")
            else:
                lines.append(f"{r.text()}: {r.param} = {p.text()!r} shifted by U({r.lo:g}, {r.hi:g})")
        return lines


class PerturbedPlant:
    """An SDP-TF plant whose parameters differ per run: arrays of shape (N,).

    ``output(Y, U)`` evaluates Eq. (3) for (L, N) histories exactly as
    :meth:`pidplus.SDPModel.output` does (same operation order, so nominal draws reproduce the
    nominal model bit for bit), with each parameter computed as ``(base(Y, U) + shift) * scale``;
    ``base`` is the drawn value (constant), the expression with drawn literals, or the nominal
    expression.  Built by :meth:`Perturbation.plant`.

    Attributes
    ----------
    model : SDPModel
        The nominal model.
    n_runs : int
        N.
    lags, dt, delay, n, nb
        As the nominal model.
    """

    def __init__(self, model: SDPModel, recipes: Mapping[str, Mapping[str, Any]], n_runs: int) -> None:
        self.model = model
        self.n_runs = int(n_runs)
        self.recipes = {k: dict(v) for k, v in recipes.items()}
        self.lags = model.lags
        self.dt = model.dt
        self.delay, self.n, self.nb = model.delay, model.n, model.nb
        self.name = model.name
        self._a = tuple((i, self._fn(p)) for i, p in enumerate(model.a_params, 1))
        self._b = tuple((model.delay + j, self._fn(p)) for j, p in enumerate(model.b_params))
        self._off = self._fn(model.offset)
        self._off_zero = "offset" not in self.recipes and model.offset.constant and model.offset.value == 0.0

    def _fn(self, p: Any) -> Callable[[Any, Any], Any]:
        rec = self.recipes.get(p.name)
        if rec is None:
            return p.fn
        shift, scale = rec.get("shift"), rec.get("scale")
        if rec.get("value") is not None or p.constant:
            v = np.asarray(rec["value"], float) if rec.get("value") is not None else float(p.value)
            if shift is not None:
                v = v + shift
            if scale is not None:
                v = v * scale
            v = np.broadcast_to(np.asarray(v, float), (self.n_runs,)).copy()
            return lambda Y, U: v
        if rec.get("lits"):
            nominal = literals(p.expr.tree)
            values = [rec["lits"].get(i, x) for i, x in enumerate(nominal)]
            base = compile_tree(substitute_literals(p.expr.tree, values))
        else:
            base = p.fn
        if shift is None and scale is None:
            return base
        if scale is None:
            return lambda Y, U: base(Y, U) + shift
        if shift is None:
            return lambda Y, U: base(Y, U) * scale
        return lambda Y, U: (base(Y, U) + shift) * scale

    def kernel_recipes(self) -> dict[str, dict[str, Any]]:
        """Return the per-parameter recipes (value, literal replacements, shift and scale arrays).

        From them :mod:`pidplus.sim._kernel` builds the same parameters as :meth:`output` (compiled).
        """
        return self.recipes

    def output(self, Y: Any, U: Any) -> Any:
        """y_k for N runs from (L, N) histories (Eq. 3 with per-run parameters)."""
        acc: Any = 0.0
        for i, f in self._a:
            acc = acc - f(Y, U) * Y[i]
        for j, f in self._b:
            acc = acc + f(Y, U) * U[j]
        if not self._off_zero:
            acc = acc + self._off(Y, U)
        return acc

    def model_for(self, i: int) -> SDPModel:
        """Return the plant of run ``i`` as an ordinary :class:`SDPModel` (to reproduce one draw)."""
        def spec(p: Any) -> Any:
            rec = self.recipes.get(p.name)
            if rec is None:
                return p.expr if p.kind == "expression" else p.source
            shift = None if rec.get("shift") is None else float(np.asarray(rec["shift"])[i])
            scale = None if rec.get("scale") is None else float(np.asarray(rec["scale"])[i])
            if rec.get("value") is not None or p.constant:
                v = float(np.asarray(rec["value"])[i]) if rec.get("value") is not None else float(p.value)
                if shift is not None:
                    v = v + shift
                if scale is not None:
                    v = v * scale
                return v
            if rec.get("lits"):
                nominal = literals(p.expr.tree)
                vals = [float(np.asarray(rec["lits"][j])[i]) if j in rec["lits"] else x
                        for j, x in enumerate(nominal)]
                text = f"({to_text(substitute_literals(p.expr.tree, vals))})"
            else:
                text = f"({p.expr.text})"
            if shift is not None:
                text = f"({text} + ({shift!r}))"
            if scale is not None:
                text = f"({text} * {scale!r})"
            return text

        m = self.model
        return SDPModel([spec(p) for p in m.a_params], [spec(p) for p in m.b_params], m.delay, m.dt,
                        offset=spec(m.offset), name=f"{m.name or 'model'} draw {i}", lags=m.lags)


# ---------------------------------------------------------------------------------------------
# vectorised metrics
# ---------------------------------------------------------------------------------------------
def batch_metrics(
    t: FloatArray,
    r: FloatArray,
    y: FloatArray,
    u: FloatArray,
    *,
    band: float = 0.05,
    settle: float = 0.02,
    disturbance_start: int | None = None,
    u_limits: tuple[float, float] | None = None,
) -> dict[str, FloatArray]:
    """:func:`pidplus.sim._simulation.metrics` for N runs at once (``y``, ``u`` of shape (T, N)).

    Returns
    -------
    dict of str to ndarray (N,)
        The figures of :func:`pidplus.sim._simulation.metrics`; NaN for runs with non-finite outputs.
    """
    return metrics(t, r, np.asarray(y).reshape(len(t), -1), np.asarray(u).reshape(len(t), -1),
                   band=band, settle=settle, disturbance_start=disturbance_start, u_limits=u_limits)


def _disturbance_start(d_out: FloatArray, d_in: FloatArray) -> int | None:
    starts = [int(np.flatnonzero(d != d[0])[0]) for d in (d_out, d_in) if np.any(d != d[0])]
    return min(starts) if starts else None


def _band_tails(r: FloatArray) -> NDArray[np.bool_]:
    """Mask of the samples that must lie inside the band for a draw to count as 'in band'."""
    T = r.size
    mask = np.zeros(T, dtype=bool)
    edges = [0, *setpoint_changes(r), T]
    small = 0.01 * float(np.max(np.abs(r)))
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        if b <= a or abs(r[a]) <= small:  # a band relative to a (near-)zero setpoint is empty
            continue
        mask[b - max(1, (b - a) // 10) : b] = True
    return mask


# ---------------------------------------------------------------------------------------------
# the job run by every chunk
# ---------------------------------------------------------------------------------------------
@dataclass
class _Job:
    plant: SDPModel
    perturbation: Perturbation
    ctrl_model: Any
    ctrl_design: Any
    ctrl_kwargs: dict[str, Any]
    custom: Any
    r: FloatArray
    y0: float
    u0: float
    d_out: FloatArray
    d_in: FloatArray
    noise_std: float
    band: float
    bound: float
    stride: int
    env_per_chunk: int = ENVELOPE_DRAWS

    def controller(self) -> Any:
        if self.custom is not None:
            return copy.deepcopy(self.custom)
        from pidplus.runtime._controller import SDPPIDPlus

        return SDPPIDPlus(self.ctrl_model, self.ctrl_design, **self.ctrl_kwargs)


def _child(seq: np.random.SeedSequence, k: int) -> np.random.SeedSequence:
    """Return the k-th child of ``seq`` without mutating it (pure, so a chunk can be re-run)."""
    return np.random.SeedSequence(entropy=seq.entropy, spawn_key=(*seq.spawn_key, k),
                                  pool_size=seq.pool_size)


def _run_chunk(job: _Job, n: int, seq: np.random.SeedSequence) -> dict[str, Any]:
    """Simulate ``n`` draws whose random numbers all come from ``seq``.

    The metrics, the stability bound and the band check are accumulated inside the simulation loop
    (the compiled kernel for SDP-PID+ controllers; the numpy path otherwise); only the first
    ``job.env_per_chunk`` draws keep their thinned traces (for the envelope plot).
    """
    rng = np.random.default_rng(_child(seq, 0))
    cols = job.perturbation.draw(rng, n)
    noise_seed = int(_child(seq, 1).generate_state(1, dtype=np.uint32)[0])
    plant = job.perturbation.plant(cols)
    ctrl = job.controller()
    keep = min(n, job.env_per_chunk)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        res = simulate_batch(plant, ctrl, job.r, n, y0=job.y0, u0=job.u0, d_out=job.d_out, d_in=job.d_in,
                             noise_std=job.noise_std, seed=noise_seed, traces=keep, stride=job.stride,
                             band=job.band, band_mask=_band_tails(job.r))
        m = res.metrics(band=job.band)
        finite = m["diverged"] == 0.0
        stable = finite & (res.info["max_abs_y"] <= job.bound)
        in_band = stable & res.info["mask_in_band"]
        y_env, u_env = res.y.T.astype(np.float32), res.u.T.astype(np.float32)
    return {"cols": cols, "metrics": m, "stable": stable, "in_band": in_band, "y": y_env, "u": u_env,
            "engine": res.info.get("engine", "numpy")}


# ---------------------------------------------------------------------------------------------
# result
# ---------------------------------------------------------------------------------------------
def _stats(x: FloatArray) -> dict[str, float]:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {k: math.nan for k in ("mean", "std", "p5", "p50", "p95", "max")}
    p5, p50, p95 = np.percentile(x, [5, 50, 95])
    return {"mean": float(np.mean(x)), "std": float(np.std(x)), "p5": float(p5), "p50": float(p50),
            "p95": float(p95), "max": float(np.max(x))}


@dataclass
class RobustnessResult:
    """Distributions of the closed-loop figures over the Monte Carlo draws.

    Attributes
    ----------
    target : str
        Demonstrator / model name.
    controller : str
        Which controller ran (``"SDP-PID+"``, ``"PID+ (linear)"`` or the class name).
    draws, samples, seed, chunk, n_chunks : int
    perturbation : list of str
        What was perturbed and how (:meth:`Perturbation.describe`).
    params : dict of str to ndarray (draws,)
        The drawn columns.
    metrics : dict of str to ndarray (draws,)
        Per-draw figures (see :func:`batch_metrics`).
    stable, in_band : ndarray of bool (draws,)
    t, r : ndarray (samples,)
        Time and setpoint.
    t_env : ndarray
        Time of the thinned envelope samples.
    y_env, u_env : ndarray (len(env_draws), len(t_env)), float32
        Thinned outputs and inputs of a bounded subsample of the draws (:data:`ENVELOPE_DRAWS`):
        the first draws of every chunk, so the subsample does not depend on the backend.
    env_draws : ndarray of int
        Indices of the draws in ``y_env``/``u_env``.
    nominal : SimResult
        The nominal plant with the same controller and scenario (noise seed ``seed``).
    band : float
    backend : str
        ``"serial"``, ``"processes"`` or ``"dask"``; ``workers``, ``engine`` (``"kernel"``: the
        compiled batch kernel, ``"numpy"``) and ``elapsed`` (s) describe the run (not part of
        :meth:`to_dict`, which is identical whatever the backend).
    """

    target: str
    controller: str
    draws: int
    samples: int
    seed: int
    chunk: int
    n_chunks: int
    perturbation: list[str]
    params: dict[str, FloatArray]
    metrics: dict[str, FloatArray]
    stable: NDArray[np.bool_]
    in_band: NDArray[np.bool_]
    t: FloatArray
    r: FloatArray
    t_env: FloatArray
    y_env: NDArray[np.float32]
    u_env: NDArray[np.float32]
    nominal: SimResult
    band: float
    u_limits: tuple[float, float]
    y_label: str = "y"
    u_label: str = "u"
    backend: str = "serial"
    workers: int = 1
    elapsed: float = 0.0
    env_draws: NDArray[np.int64] | None = None
    engine: str = "numpy"

    def summary(self) -> str:
        """Return the summary as text: perturbation, stable/in-band fractions, a table of the figures.

        Returns
        -------
        str
        """
        s = self.to_dict()

        def f(v: float) -> str:
            return "nan" if not math.isfinite(v) else f"{v:.4g}"

        lines = [f"Monte Carlo robustness: {s['target']}, {s['controller']}, {s['draws']} draws x "
                 f"{s['samples']} samples (seed {s['seed']}, {s['n_chunks']} chunk(s) of {s['chunk']})"]
        lines += [f"  perturbed: {p}" for p in s["perturbation"]]
        lines.append(f"stable {100 * s['stable_fraction']:.2f} %, "
                     f"in band {100 * s['in_band_fraction']:.2f} %, "
                     f"settled {100 * s['settled_fraction']:.2f} % of the stable draws")
        lines.append(f"{'metric':<18}{'nominal':>11}{'mean':>11}{'p5':>11}{'p50':>11}{'p95':>11}{'max':>11}")
        for key in ("iae", "overshoot_pct", "inside_band_pct", "tv_u", "settling_time"):
            st = s[key]
            lines.append(f"{key:<18}{f(s['nominal'][key]):>11}" + "".join(
                f"{f(st[k]):>11}" for k in ("mean", "p5", "p50", "p95", "max")))
        w = s["worst_draw"]
        state = "stable" if w["stable"] else "UNSTABLE"
        lines.append(f"worst draw #{w['index']} ({state}, IAE {f(w['iae'])}): "
                     + ", ".join(f"{k} {v:.6g}" for k, v in w["params"].items()))
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """Deterministic summary for JSON (identical for the same seed whatever the backend).

        Returns
        -------
        dict
            ``stable_fraction``, ``in_band_fraction``, statistics (mean, std, p5, p50, p95, max over the
            stable draws) of ``iae``, ``overshoot_pct``, ``inside_band_pct``, ``tv_u``,
            ``settling_time`` (``settled_fraction``: share of stable draws that settle), the nominal
            figures, the worst draw (largest IAE or first unstable) with its parameters, and the
            description of the perturbation.
        """
        nm = self.nominal.metrics(band=self.band)
        ok = self.stable
        out: dict[str, Any] = {
            "target": self.target, "controller": self.controller, "draws": self.draws,
            "samples": self.samples, "seed": self.seed, "chunk": self.chunk, "n_chunks": self.n_chunks,
            "perturbation": list(self.perturbation),
            "stable_fraction": float(np.mean(ok)), "in_band_fraction": float(np.mean(self.in_band)),
            "nominal": {k: float(nm[k]) for k in ("iae", "overshoot_pct", "inside_band_pct", "tv_u",
                                                  "settling_time")},
        }
        for k in ("iae", "overshoot_pct", "inside_band_pct", "tv_u", "settling_time"):
            out[k] = _stats(np.where(ok, self.metrics[k], np.nan))
        st = self.metrics["settling_time"][ok]
        out["settled_fraction"] = float(np.mean(np.isfinite(st))) if st.size else math.nan
        bad = np.flatnonzero(~ok)
        if bad.size:
            worst = int(bad[0])
        else:
            worst = int(np.nanargmax(self.metrics["iae"]))
        out["worst_draw"] = {
            "index": worst, "stable": bool(ok[worst]), "iae": float(self.metrics["iae"][worst]),
            "params": {k: float(v[worst]) for k, v in self.params.items()},
        }
        return out

    def figure(self) -> Any:
        """Draw the envelopes of y and u and the histograms of IAE and overshoot as a ``Figure``.

        The envelopes show the 5-95 % and 25-75 % bands, the median and the nominal run.
        """
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from pidplus.evaluation._comparison import _time_axis

        fig, axes = plt.subplots(2, 2, figsize=(12, 7.5))
        te, xlabel = _time_axis(self.t_env)
        tf, _ = _time_axis(self.t)
        ok = self.stable
        env_ok = ok[self.env_draws] if self.env_draws is not None else ok
        for ax, env, nom, lab in ((axes[0, 0], self.y_env, self.nominal.y, self.y_label),
                                  (axes[0, 1], self.u_env, self.nominal.u, self.u_label)):
            if env_ok.any():
                e = env[env_ok].astype(float)
                p = np.percentile(e, [5, 25, 50, 75, 95], axis=0)
                ax.fill_between(te, p[0], p[4], color="tab:blue", alpha=0.2, label="5-95 %", lw=0)
                ax.fill_between(te, p[1], p[3], color="tab:blue", alpha=0.4, label="25-75 %", lw=0)
                ax.plot(te, p[2], color="tab:blue", lw=1.2, label="median")
            ax.plot(tf, nom, color="k", lw=1.0, ls="--", label="nominal plant")
            if env is self.y_env:
                ax.plot(tf, self.r, color="k", lw=0.8, ls=":", label="setpoint")
                ax.fill_between(tf, self.r - self.band * np.abs(self.r), self.r + self.band * np.abs(self.r),
                                color="0.85", zorder=0, label=f"±{100 * self.band:g} % band")
            ax.set_ylabel(lab)
            ax.set_xlabel(xlabel)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="best")
        if self.env_draws is not None and self.env_draws.size < self.draws:
            axes[0, 0].set_title(f"envelopes of {self.env_draws.size} of the {self.draws} draws", fontsize=8)
        nm = self.nominal.metrics(band=self.band)
        for ax, key, lab in ((axes[1, 0], "iae", "IAE"), (axes[1, 1], "overshoot_pct", "overshoot (%)")):
            x = self.metrics[key][ok]
            x = x[np.isfinite(x)]
            if x.size:
                ax.hist(x, bins=50, color="tab:blue", alpha=0.8)
            ax.axvline(nm[key], color="k", ls="--", lw=1.0, label="nominal")
            ax.set_xlabel(lab)
            ax.set_ylabel("draws")
            ax.legend(fontsize=7)
            ax.grid(alpha=0.3)
        fig.suptitle(
            f"{self.target}: {self.controller}, {self.draws} draws - stable {100 * np.mean(ok):.1f} %, "
            f"in band {100 * np.mean(self.in_band):.1f} %"
        )
        fig.tight_layout()
        return fig

    def plot(self, path: str | Path | None = None) -> Any:
        """Draw the envelopes and histograms as a matplotlib ``Figure`` (see :meth:`figure`).

        Parameters
        ----------
        path : str or Path, optional
            Also save the figure there as a PNG.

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


# ---------------------------------------------------------------------------------------------
# driver
# ---------------------------------------------------------------------------------------------
def _stretch(x: FloatArray, T: int) -> FloatArray:
    idx = np.minimum((np.arange(T) * x.size) // T, x.size - 1)
    return np.asarray(x, float)[idx]


def _is_client(obj: Any) -> bool:
    return hasattr(obj, "submit") and hasattr(obj, "gather") and hasattr(obj, "scheduler_info")


#: set for local worker processes (as Dask's nanny does): one BLAS/OpenMP thread and one kernel
#: thread (``PIDPLUS_THREADS``) per process, so that N workers do not oversubscribe the CPUs with
#: N x (threads per process) busy threads
_SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                      "PIDPLUS_THREADS": "1"}


@contextmanager
def _single_threaded_children() -> Iterator[None]:
    """Start child processes with single-threaded BLAS (user settings of these variables win)."""
    old = {k: os.environ.get(k) for k in _SINGLE_THREAD_ENV}
    for k, v in _SINGLE_THREAD_ENV.items():
        os.environ.setdefault(k, v)
    try:
        yield
    finally:
        for k, prev in old.items():
            if prev is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = prev


def _mp_context() -> Any:
    methods = multiprocessing.get_all_start_methods()
    if "forkserver" in methods:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["pidplus.evaluation._montecarlo", "pidplus.runtime._controller"])
        return ctx
    return multiprocessing.get_context("spawn")


def robustness(
    target: Any,
    draws: int = 10000,
    ranges: str | Mapping[str, Any] | None = None,
    seed: int = 0,
    chunk: int = 1000,
    scheduler: Any = None,
    progress: bool | None = None,
    *,
    workers: int | None = None,
    covariance: Any = None,
    samples: int | None = None,
    controller: Any = "SDP-PID+",
    noise_std: float | None = None,
    reading: str = "corrected",
    u0: float | None = None,
    y0: float | None = None,
) -> RobustnessResult:
    """Monte Carlo robustness of the nominal controller (see the module docstring).

    Parameters
    ----------
    target : str, Path, Demonstrator, SDPModel or identification result
        As for :func:`pidplus.compare`; an object with ``.params``/``.cov``/``.to_model()``
        (e.g. :class:`pidplus.ident.SRIVResult`) also supplies the covariance.
    draws : int
        Number of Monte Carlo draws.
    ranges : str or mapping, optional
        Uniform ranges (:func:`parse_ranges`); take precedence over any covariance.
    seed : int
        Root seed: chunk i uses ``np.random.SeedSequence(seed).spawn(n_chunks)[i]``.
    chunk : int
        Draws per chunk (one vectorised :func:`simulate_batch` call each).
    scheduler : None, "serial", "processes", "dask", str address, Client or Executor
        ``None``: local processes when draws x samples >= :data:`AUTO_PROCESSES` (and there are several
        chunks and CPUs), else serial.  ``"dask"`` starts (and closes) a local Dask cluster; an address
        such as ``"tcp://host:8786"`` connects a ``dask.distributed.Client`` (closed afterwards); a
        ``Client`` or a ``concurrent.futures.Executor`` passed in is used and left open.
    progress : bool, optional
        tqdm progress bar over the draws; default: on for >= 2000 draws when stderr is a terminal.
    workers : int, optional
        Local processes (or local Dask workers); default the number of CPUs.
    covariance : object, optional
        Explicit covariance source (see :func:`covariance_from`).
    samples : int, optional
        Stretch the scenario to this many samples (events keep their relative position, the sample
        time is unchanged).
    controller : "SDP-PID+", "PID+ (linear)" or object
        The nominal controller: the demonstrator's SDP-PID+ (default), its linear PID+, or any
        (picklable) controller accepted by :func:`simulate_batch`.
    noise_std : float, optional
        Measurement noise (default: the scenario's).
    reading : str
        Bitumen tank: reading of Eq. (37)(ii).
    u0, y0 : float, optional
        The user's operating point (a model or controller file): the automatic scenario is built
        there (:func:`pidplus.evaluation._comparison.at_operating_point`, as ``compare`` does); a
        scenario outside the model's identified range is refused (``ValueError``).

    Returns
    -------
    RobustnessResult
    """
    from pidplus.evaluation._comparison import (
        at_operating_point,
        check_scenario_range,
        linear_controller,
        resolve_target,
    )

    t0 = time.perf_counter()
    if not (isinstance(draws, int | np.integer) and draws >= 1):
        raise ValueError(f"draws must be a positive integer, got {draws!r}")
    if not (isinstance(chunk, int | np.integer) and chunk >= 1):
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
    cov_source = covariance
    if cov_source is None and hasattr(target, "cov") and hasattr(target, "params"):
        cov_source = target
    d = resolve_target(target, reading=reading)
    if u0 is not None or y0 is not None:
        d = at_operating_point(d, u0=u0, y0=y0)
        check_scenario_range(d)
    plant = d.plant
    if not isinstance(plant, SDPModel):  # a first-principles plant (the pH CSTR) has no SDP parameters
        raise ValueError(f"{d.name}: the plant is a first-principles {type(plant).__name__}, whose "
                         "parameters are not SDP-TF parameters to perturb; run robustness on its "
                         "identified model file")
    if ranges is not None:
        pert = Perturbation(plant, ranges=parse_ranges(ranges, plant))
    else:
        cv = covariance_from(cov_source if cov_source is not None else plant, plant)
        if cv is not None:
            pert = Perturbation(plant, covariance=cv)
        else:
            default = {p.name: DEFAULT_RANGE for p in (*plant.a_params, *plant.b_params)
                       if p.kind != "callable"}
            pert = Perturbation(plant, ranges=parse_ranges(default, plant))

    r, d_out, d_in = d.r, d.d_out, d.d_in
    if samples is not None:
        if samples < 2:
            raise ValueError(f"samples must be >= 2, got {samples}")
        r, d_out, d_in = (_stretch(x, int(samples)) for x in (r, d_out, d_in))
    T = r.size
    noise = d.noise_std if noise_std is None else float(noise_std)
    ykw = {"u_min": d.u_min, "u_max": d.u_max, "u0": d.u0, "y0": d.y0, **d.controller_options}
    custom = None
    design = d.design
    ctrl_model = d.model
    if isinstance(controller, str):
        if controller in ("SDP-PID+", "sdp", "sdp-pid+"):
            ctrl_name = "SDP-PID+"
        elif controller in ("PID+ (linear)", "linear", "pid+"):
            ctrl_name = "PID+ (linear)"
            lin = linear_controller(d)
            design, ctrl_model = lin.design, lin.model
        else:
            raise ValueError(
                f"controller must be 'SDP-PID+', 'PID+ (linear)' or a controller object, got {controller!r}"
            )
    else:
        custom, ctrl_name = controller, type(controller).__name__
    scale = max(float(np.max(np.abs(r))), abs(d.y0), float(np.ptp(r)), 1e-9)
    job = _Job(plant=plant, perturbation=pert, ctrl_model=ctrl_model, ctrl_design=design, ctrl_kwargs=ykw,
               custom=custom, r=r, y0=d.y0, u0=d.u0, d_out=d_out, d_in=d_in, noise_std=noise, band=d.band,
               bound=10.0 * scale, stride=max(1, math.ceil(T / ENVELOPE_POINTS)))

    n_chunks = math.ceil(draws / chunk)
    sizes = [min(chunk, draws - i * chunk) for i in range(n_chunks)]
    job.env_per_chunk = max(1, math.ceil(ENVELOPE_DRAWS / n_chunks))
    seqs = np.random.SeedSequence(seed).spawn(n_chunks)
    ncpu = os.cpu_count() or 1
    nworkers = int(workers) if workers is not None else ncpu
    if nworkers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")

    own_client = None
    executor = None
    if scheduler is None:
        mode = "processes" if (draws * T >= AUTO_PROCESSES and n_chunks > 1 and nworkers > 1) else "serial"
    elif isinstance(scheduler, str):
        if scheduler in ("serial", "processes"):
            mode = scheduler
        elif scheduler == "dask" or "://" in scheduler:
            mode = "dask"
        else:
            raise ValueError(
                f"scheduler must be 'serial', 'processes', 'dask' or an address, got {scheduler!r}"
            )
    elif _is_client(scheduler):
        mode = "dask"
    elif isinstance(scheduler, cf.Executor):
        mode, executor = "executor", scheduler
    else:
        raise TypeError(f"unsupported scheduler {scheduler!r}")

    show = progress if progress is not None else (draws >= 2000 and sys.stderr.isatty())
    results: list[dict[str, Any] | None] = [None] * n_chunks
    from tqdm.auto import tqdm

    bar = tqdm(total=draws, unit="draw", desc=f"Monte Carlo {d.name}", disable=not show)
    try:
        if mode == "serial":
            for i in range(n_chunks):
                results[i] = _run_chunk(job, sizes[i], seqs[i])
                bar.update(sizes[i])
            used = 1
        elif mode in ("processes", "executor"):
            own = executor is None
            used = min(nworkers, n_chunks) if own else getattr(executor, "_max_workers", 0) or 0
            ex = executor or cf.ProcessPoolExecutor(max_workers=used, mp_context=_mp_context())
            try:
                with _single_threaded_children():  # the workers (and the forkserver) start here
                    futs = {ex.submit(_run_chunk, job, sizes[i], seqs[i]): i for i in range(n_chunks)}
                for f in cf.as_completed(futs):
                    i = futs[f]
                    results[i] = f.result()
                    bar.update(sizes[i])
            finally:
                if own:
                    ex.shutdown(wait=True, cancel_futures=True)
        else:
            from dask.distributed import Client, LocalCluster
            from dask.distributed import as_completed as das_completed

            client = scheduler if _is_client(scheduler) else None
            cluster = None
            if client is None:
                if scheduler == "dask":
                    with _single_threaded_children():  # the worker processes start here
                        cluster = LocalCluster(n_workers=nworkers, threads_per_worker=1, processes=True,
                                               dashboard_address=None)
                    client = Client(cluster)
                else:
                    client = Client(scheduler)
                own_client = (client, cluster)
            used = len(client.scheduler_info().get("workers", {}))
            # hash=False: a fresh key per call (a content-hashed key would collide with the previous
            # call's scattered job while the scheduler is still releasing it)
            job_f = client.scatter(job, broadcast=True, hash=False)
            dfuts = [client.submit(_run_chunk, job_f, sizes[i], seqs[i], pure=False) for i in range(n_chunks)]
            index = {df.key: i for i, df in enumerate(dfuts)}
            for df in das_completed(dfuts):
                i = index[df.key]
                results[i] = df.result()
                bar.update(sizes[i])
            mode = "dask"
    finally:
        bar.close()
        if own_client is not None:
            client, cluster = own_client
            client.close()
            if cluster is not None:
                cluster.close()

    parts = [res for res in results if res is not None]
    cols = {k: np.concatenate([p["cols"][k] for p in parts]) for k in parts[0]["cols"]}
    mets = {k: np.concatenate([p["metrics"][k] for p in parts]) for k in parts[0]["metrics"]}
    stable = np.concatenate([p["stable"] for p in parts])
    in_band = np.concatenate([p["in_band"] for p in parts])
    y_env = np.concatenate([p["y"] for p in parts])
    u_env = np.concatenate([p["u"] for p in parts])
    offsets = np.cumsum([0, *sizes[:-1]])
    env_draws = np.concatenate([o + np.arange(len(p["y"])) for o, p in zip(offsets, parts, strict=True)])
    engines = {p.get("engine", "numpy") for p in parts}
    t = np.arange(T, dtype=np.float64) * d.dt
    nominal_ctrl = job.controller()
    nominal = simulate(plant, nominal_ctrl, r, y0=d.y0, u0=d.u0, d_out=d_out, d_in=d_in, noise_std=noise,
                       seed=seed)
    return RobustnessResult(
        target=d.name, controller=ctrl_name, draws=int(draws), samples=T, seed=int(seed), chunk=int(chunk),
        n_chunks=n_chunks, perturbation=pert.describe(), params=cols, metrics=mets, stable=stable,
        in_band=in_band, t=t, r=r, t_env=t[:: job.stride], y_env=y_env, u_env=u_env, nominal=nominal,
        band=d.band, u_limits=(d.u_min, d.u_max), y_label=d.y_label, u_label=d.u_label, backend=mode,
        workers=int(used), elapsed=time.perf_counter() - t0, env_draws=env_draws.astype(np.int64),
        engine="/".join(sorted(engines)),
    )
