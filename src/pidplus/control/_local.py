"""Control relevance of an SDP factorisation: the frozen model against the local linearisation.

An SDP-TF (Eq. 3) factorises a nonlinear one-step map as y_k = -sum a_i(chi) y_(k-i) + sum b_j(chi)
u_(k-j) (+ offset), and that factorisation is not unique: y = -a1(y) y + b1 u + c reproduces the
same data for many splits of the static nonlinearity between a1(y)*y, b1(y)*u and the offset.  The
NMSS design (Eqs. 7-30) uses the *frozen* parameters; the plant's small-signal dynamics around an
equilibrium are its *local linearisation* (the Jacobian, :meth:`pidplus.model.SDPModel.linearise`).
They agree only where the products of the parameters' slopes with the signal levels vanish (e.g.
at y = 0 for a1(y) y).  This module

* compares the two at the design point and across the model's data range
  (:func:`relevance`, one :class:`RelevanceRow` per equilibrium), and
* builds the *local model* the design should use when they differ (:func:`local_model`): at one
  point the tangent linear model; for a scheduled design the refactorised SDP whose frozen
  parameters at each equilibrium of the range are the local linearisation there (alpha_i(s),
  beta_j(s) of the scheduling signal s, fitted by Chebyshev least squares over the equilibria),
  designed in deviation variables: the controller runs the velocity form of the law
  (``SDPPIDPlus(law="velocity")``), whose increments are the same in absolute and deviation
  variables, so the offset and the equilibrium input never distort the scheduled gains.

The rule (docs/conventions.md, "Frozen model and local linearisation"): design on the frozen model
when it agrees with the local linearisation within :data:`POLE_TOL` (dominant pole) and
:data:`GAIN_TOL` (relative static gain) at every checked equilibrium; otherwise on the local model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pidplus.errors import DesignError, ModelError
from pidplus.model._model import SDPModel

__all__ = [
    "GAIN_TOL", "POLE_TOL", "LocalModel", "Relevance", "RelevanceRow", "identified_model", "local_model",
    "relevance",
]

#: largest |difference| of the dominant poles (frozen vs linearised) that counts as agreement
POLE_TOL = 0.05
#: largest relative difference of the static gains that counts as agreement
GAIN_TOL = 0.25
#: equilibria checked across the data range (plus the design point)
RANGE_POINTS = 5
#: equilibria the scheduled local model is fitted on
FIT_POINTS = 41
#: largest polynomial degree of a fitted local parameter, and the fit's relative tolerance
MAX_DEGREE = 10
FIT_TOL = 2e-3


def _dominant(poles: NDArray[np.complex128]) -> complex:
    p = np.asarray(poles, dtype=complex)
    if p.size == 0:
        return 0j
    return complex(p[int(np.argmax(np.abs(p)))])


def _fmt_poles(p: NDArray[np.complex128]) -> str:
    out = []
    for v in p:
        out.append(f"{v.real:.3g}" if abs(v.imag) < 1e-9 else f"{v.real:.3g}{v.imag:+.3g}j")
    return ", ".join(out) if out else "none"


@dataclass(frozen=True)
class RelevanceRow:
    """The frozen model and the local linearisation at one equilibrium (u, y)."""

    u: float
    y: float
    frozen_poles: NDArray[np.complex128]
    frozen_gain: float
    local_poles: NDArray[np.complex128]
    local_gain: float

    @property
    def pole_error(self) -> float:
        """|dominant frozen pole - dominant local pole|."""
        return abs(_dominant(self.frozen_poles) - _dominant(self.local_poles))

    @property
    def gain_error(self) -> float:
        """|frozen gain - local gain| / |local gain| (inf for a zero local gain and a nonzero frozen one)."""
        d = abs(self.frozen_gain - self.local_gain)
        den = abs(self.local_gain)
        if d == 0.0:
            return 0.0
        return d / den if den > 0 and math.isfinite(den) else math.inf

    def agrees(self, pole_tol: float = POLE_TOL, gain_tol: float = GAIN_TOL) -> bool:
        """Tell whether the two agree within the tolerances."""
        return self.pole_error <= pole_tol and self.gain_error <= gain_tol

    def text(self) -> str:
        """Return the row in one line: both sets of numbers."""
        return (f"at y = {self.y:.4g} (u = {self.u:.4g}) the frozen model has pole(s) "
                f"{_fmt_poles(self.frozen_poles)} and gain {self.frozen_gain:.4g}, the local linearisation "
                f"pole(s) {_fmt_poles(self.local_poles)} and gain {self.local_gain:.4g}")


@dataclass(frozen=True)
class Relevance:
    """Result of :func:`relevance`: the design point first, then the range's equilibria."""

    rows: tuple[RelevanceRow, ...]
    pole_tol: float = POLE_TOL
    gain_tol: float = GAIN_TOL
    skipped: tuple[float, ...] = field(default_factory=tuple)

    @property
    def agrees(self) -> bool:
        """True when the frozen model agrees with the linearisation at every checked equilibrium."""
        return all(r.agrees(self.pole_tol, self.gain_tol) for r in self.rows)

    @property
    def worst(self) -> RelevanceRow:
        """The row with the largest disagreement (pole error, then gain error)."""
        def badness(r: RelevanceRow) -> tuple[bool, float]:
            return (not r.agrees(self.pole_tol, self.gain_tol),
                    r.pole_error / self.pole_tol + min(r.gain_error, 1e6) / self.gain_tol)

        return max(self.rows, key=badness)

    def message(self) -> str:
        """Return one line: where and how much the frozen model differs from the local dynamics, or agrees."""
        tol = f"(tolerance: dominant pole within {self.pole_tol:g}, static gain within {self.gain_tol:.0%})"
        if self.agrees:
            return (f"the frozen model agrees with the local linearisation at {len(self.rows)} equilibria "
                    f"{tol}")
        bad = [r for r in self.rows if not r.agrees(self.pole_tol, self.gain_tol)]
        first = self.rows[0]
        n_range = len(self.rows) - 1
        if not n_range:
            where = "at the design point (no identified range to check further)"
        elif not first.agrees(self.pole_tol, self.gain_tol):
            where = f"at the design point and {len(bad) - 1} of {n_range} equilibria of the data range"
        else:
            where = f"at {len(bad)} of {n_range} equilibria of the data range"
        row = first if not first.agrees(self.pole_tol, self.gain_tol) else self.worst
        return f"the frozen model is not the local dynamics {where}: {row.text()} {tol}"

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form."""
        def cx(p: NDArray[np.complex128]) -> list[Any]:
            return [float(v.real) if abs(v.imag) < 1e-12 else [float(v.real), float(v.imag)] for v in p]

        return {
            "agrees": self.agrees, "pole_tol": self.pole_tol, "gain_tol": self.gain_tol,
            "rows": [{"u": r.u, "y": r.y, "frozen_poles": cx(r.frozen_poles), "frozen_gain": r.frozen_gain,
                      "local_poles": cx(r.local_poles), "local_gain": r.local_gain} for r in self.rows],
        }


def _range_levels(model: Any, sig: str, n: int) -> NDArray[np.float64] | None:
    b = (model.bounds or {}).get(sig)
    if b is None or not b[1] > b[0]:
        return None
    return np.linspace(b[0], b[1], n)


def _row(model: Any, u: float, y: float) -> RelevanceRow:
    a, b = model.frozen(y=y, u=u)
    den = 1.0 + float(np.sum(a))
    num = float(np.sum(b))
    fg = num / den if den != 0.0 else math.copysign(math.inf, num)
    fp = np.roots(np.concatenate([[1.0], np.asarray(a, float)]))
    lin = model.linearise(u, y)
    return RelevanceRow(u=float(u), y=float(y), frozen_poles=np.asarray(fp, complex), frozen_gain=fg,
                        local_poles=lin.poles, local_gain=lin.gain)


def _equilibria(model: Any, u0: float, y0: float, n: int) -> tuple[list[tuple[float, float]], list[float]]:
    """Equilibria across the data range (by y if it has bounds, else by u), continuing the guesses."""
    pts: list[tuple[float, float]] = []
    skipped: list[float] = []
    ys = _range_levels(model, "y", n)
    if ys is not None:
        guess = u0
        order = np.argsort(np.abs(ys - y0), kind="stable")  # from the design point outwards
        found: dict[int, tuple[float, float]] = {}
        for i in order:
            try:
                found[int(i)] = model.steady_state(y=float(ys[i]), guess=guess)
            except (ModelError, ValueError, ArithmeticError):
                skipped.append(float(ys[i]))
        pts = [found[i] for i in sorted(found)]
        return pts, skipped
    us = _range_levels(model, "u", n)
    if us is not None:
        guess = y0
        for uv in us:
            try:
                pts.append(model.steady_state(u=float(uv), guess=guess))
                guess = pts[-1][1]
            except (ModelError, ValueError, ArithmeticError):
                skipped.append(float(uv))
    return pts, skipped


def relevance(model: Any, u0: float, y0: float, *, points: int = RANGE_POINTS, pole_tol: float = POLE_TOL,
              gain_tol: float = GAIN_TOL) -> Relevance:
    """Compare the frozen model with the local linearisation at (u0, y0) and across the data range.

    Parameters
    ----------
    model : SDPModel
    u0, y0 : float
        The design's operating point (an equilibrium of the model: :meth:`SDPModel.steady_state`).
    points : int
        Equilibria checked across the model's ``bounds`` (by y, else by u; none without bounds).
    pole_tol, gain_tol : float
        Agreement tolerances: |dominant pole difference| and relative static-gain difference.

    Returns
    -------
    Relevance
        Its :meth:`Relevance.message` is the one line ``pidplus design`` prints.
    """
    rows = [_row(model, float(u0), float(y0))]
    pts, skipped = _equilibria(model, float(u0), float(y0), int(points)) if points > 0 else ([], [])
    for u, y in pts:
        if abs(y - float(y0)) <= 1e-9 * max(1.0, abs(y)) and abs(u - float(u0)) <= 1e-9 * max(1.0, abs(u)):
            continue  # the design point itself
        try:
            rows.append(_row(model, u, y))
        except (ModelError, ValueError, ArithmeticError):
            skipped.append(y)
    return Relevance(rows=tuple(rows), pole_tol=pole_tol, gain_tol=gain_tol, skipped=tuple(skipped))


@dataclass(frozen=True)
class LocalModel:
    """Result of :func:`local_model`: the design model and how it was made."""

    model: Any
    #: ``{"y": y0}`` or ``{"u": u0}``: the LQ/pole-placement operating point on ``model``
    frozen: dict[str, float]
    scheduled: bool
    #: the scheduling signal (``"y[k-1]"``...) or None for the tangent model at one point
    signal: str | None
    #: largest fit error of the scheduled parameters, relative to each parameter's largest |value|
    fit_error: float
    equilibria: int

    def describe(self) -> str:
        """One line for the user."""
        if not self.scheduled:
            return "the tangent linear model at the operating point (deviation variables)"
        return (f"the local linearisation scheduled on {self.signal} over {self.equilibria} equilibria of "
                f"the data range (fit error {self.fit_error:.2g}), in deviation variables (velocity form)")


def _sched_signal(model: Any) -> tuple[str, int] | None:
    """Return the signal and lag the local parameters are scheduled on: y[k-1] if any parameter reads y."""
    ylag = ulag = None
    for p in (*model.a_params, *model.b_params, model.offset):
        if p.constant:
            continue
        if p.y_lags is None:  # a callable: assume it reads the newest output
            return ("y", 1)
        if p.y_lags:
            ylag = 1
        if p.u_lags:
            ulag = min(p.u_lags) if ulag is None else min(ulag, min(p.u_lags))
    if ylag is not None:
        return ("y", 1)
    if ulag is not None:
        return ("u", max(int(ulag), 2))  # u[k-1] at chi_(k+1) is u_k, not known yet: the next lag
    return None


def _poly_text(coef: NDArray[np.float64], var: str) -> str:
    """c0 + c1*t + c2*t**2 .. as an expression string (power basis in the scaled variable t)."""
    terms = [repr(float(coef[0]))]
    for i, c in enumerate(coef[1:], 1):
        if c == 0.0:
            continue
        terms.append(f"{float(c)!r}*{var}" + (f"**{i}" if i > 1 else ""))
    return " + ".join(terms).replace("+ -", "- ")


def _provenance(model: Any, signal: str | None, equilibria: int, fit_error: float) -> dict[str, Any]:
    """Return the ``[design_model]`` table of a local model: how it was made, and the identified model.

    The identified model (its model-file tables) is kept so that a scenario can simulate the
    identified model rather than the design model (``identified_model()``).
    """
    out: dict[str, Any] = {"kind": "local linearisation", "equilibria": int(equilibria),
                           "fit_error": float(fit_error)}
    if signal is not None:
        out["scheduled_on"] = signal
    try:
        ident = model.to_dict()
    except ValueError:  # a callable parameter: not representable in a file
        return out
    out["identified"] = {k: v for k, v in ident.items() if k in ("model", "parameters")}
    return out


def identified_model(model: Any) -> Any:
    """Return the identified model a local design model was made from (``model`` itself otherwise)."""
    src = (getattr(model, "meta", None) or {}).get("design_model", {}).get("identified")
    if not src:
        return model
    return SDPModel.from_dict(src, source="the identified model of the local design model")


def local_model(model: Any, u0: float, y0: float, *, scheduled: bool = True,
                points: int = FIT_POINTS) -> LocalModel:
    """Build the design model on the local dynamics (see the module docstring).

    Parameters
    ----------
    model : SDPModel
        The identified model.
    u0, y0 : float
        The operating point (an equilibrium).
    scheduled : bool
        ``False``, or a model without a data range (``bounds``): the tangent linear model at
        (u0, y0).  ``True``: the refactorised SDP whose frozen parameters at every equilibrium of the
        range are the local linearisation there, scheduled on y[k-1] (or on an input lag for a model
        whose parameters read only u), clipped to the range.

    Returns
    -------
    LocalModel

    Raises
    ------
    DesignError
        No equilibrium near the operating point, or the fitted parameters do not reproduce the
        linearisations within :data:`FIT_TOL`.
    """
    name = f"local linearisation of {model.name}" if model.name else "local linearisation"
    sig = _sched_signal(model)
    rng = None if sig is None else (model.bounds or {}).get(sig[0])
    if not scheduled or sig is None or rng is None or not rng[1] > rng[0]:
        lin = model.linearise(u0, y0)
        lm = lin.model(name=name)
        data = lm.to_dict()
        if model.bounds:  # the identified range, on record (scenarios read it)
            data["model"] = {**data["model"], "bounds": model.bounds}
        lm = SDPModel.from_dict({**data, "design_model": _provenance(model, None, 1, 0.0)})
        return LocalModel(model=lm, frozen={}, scheduled=False, signal=None, fit_error=0.0, equilibria=1)
    which, lag = sig
    levels = np.linspace(rng[0], rng[1], int(points))
    pts: list[tuple[float, float]] = []
    guess = u0 if which == "y" else y0
    order = np.argsort(np.abs(levels - (y0 if which == "y" else u0)), kind="stable")
    found: dict[int, tuple[float, float]] = {}
    for i in order:
        try:
            if which == "y":
                found[int(i)] = model.steady_state(y=float(levels[i]), guess=guess)
            else:
                found[int(i)] = model.steady_state(u=float(levels[i]), guess=guess)
        except (ModelError, ValueError, ArithmeticError):
            continue
    pts = [found[i] for i in sorted(found)]
    if len(pts) < 3:
        raise DesignError(
            f"only {len(pts)} equilibria of the model found across {which} in [{rng[0]:g}, {rng[1]:g}]; the "
            "local model cannot be scheduled there: design with --fixed (the tangent model at the point)"
        )
    lins = [model.linearise(u, y) for u, y in pts]
    s = np.array([y if which == "y" else u for u, y in pts])
    na = max(len(lin.a) for lin in lins)
    nbv = max(len(lin.b) for lin in lins)
    A = np.zeros((len(lins), na))
    B = np.zeros((len(lins), nbv))
    C = np.zeros(len(lins))
    for i, lin in enumerate(lins):
        A[i, : len(lin.a)] = lin.a
        B[i, : len(lin.b)] = lin.b
        C[i] = lin.offset
    nz = np.flatnonzero(np.any(B != 0.0, axis=0))
    delay = int(nz[0]) + 1 if nz.size else int(model.delay)
    mid, half = 0.5 * (rng[0] + rng[1]), 0.5 * (rng[1] - rng[0])
    t = (s - mid) / half
    var = f"(({which}[k-{lag}] - {mid!r})/{half!r})" if mid != 0.0 else f"({which}[k-{lag}]/{half!r})"
    worst = 0.0

    def fit(v: NDArray[np.float64]) -> str:
        nonlocal worst
        scale = float(np.max(np.abs(v)))
        if scale == 0.0 or float(np.ptp(v)) <= 1e-12 * scale:
            return repr(float(np.mean(v)))
        for deg in range(1, min(MAX_DEGREE, len(v) - 1) + 1):
            cheb = np.polynomial.chebyshev.Chebyshev.fit(t, v, deg, domain=[-1.0, 1.0])
            err = float(np.max(np.abs(cheb(t) - v))) / scale
            if err <= FIT_TOL:
                break
        worst = max(worst, err)
        coef = np.polynomial.chebyshev.cheb2poly(cheb.coef)
        return _poly_text(np.asarray(coef, dtype=float), var)

    a_txt = [fit(A[:, i]) for i in range(na)]
    b_txt = [fit(B[:, j]) for j in range(delay - 1, nbv)]
    c_txt = fit(C)
    if worst > 10 * FIT_TOL:
        raise DesignError(
            f"the local linearisation across {which} in [{rng[0]:g}, {rng[1]:g}] is not smooth enough to "
            f"schedule (polynomial fit error {worst:.2g} of the parameters' size); design with --fixed at "
            "the operating point"
        )
    # the identified model's whole range (u as well: scenarios read it), clipped like the schedule
    bounds = {**(model.bounds or {}), which: (float(rng[0]), float(rng[1]))}
    lm = SDPModel(a=a_txt, b=b_txt, delay=delay, dt=model.dt, offset=c_txt, name=name, bounds=bounds,
                  clip=True, meta={"design_model": _provenance(model, f"{which}[k-{lag}]", len(pts), worst)})
    fz = {which: float(y0 if which == "y" else u0)}
    return LocalModel(model=lm, frozen=fz, scheduled=True, signal=f"{which}[k-{lag}]", fit_error=worst,
                      equilibria=len(pts))
