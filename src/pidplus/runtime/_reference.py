"""The model reference of a two-degree-of-freedom SDP-PID+ (issue 26; docs/conventions.md Eqs. R1-R4).

The NMSS law u_k = -k_k x_k (Eq. 24) acts on the error r - y: how fast a setpoint change is
followed and how robust the loop is are set by the same gain.  On a plant whose gain changes
ninefold (the pH CSTR) a gain that keeps its margin where the plant is steep is slow where it is
flat.  The model reference splits the two: the setpoint drives a reference trajectory y_m shaped
on the identified model itself, the input u_ff that makes the **model** follow it is applied
directly, and the feedback acts only on what the model got wrong (y_m - y):

* (R1) target   y*_(k+d)  = p y_m,(k+d-1) + (1 - p) r_k,   p = exp(-dt / tau) (tau = 0: p = 0),
* (R2) inverse  u_ff,k    = the input at which the model's output d samples on is y*_(k+d),
  clipped into the actuator limits (and the rate limit), so y_m is a trajectory the model can
  follow with an admissible input;
* (R3) model    y_m,(k+1) = the model's one-step map of (y_m, u_ff) (Eq. 1 with the SDPs
  evaluated on the reference's own histories);
* (R5) trust    while the setpoint's steady input (the model's static map inverted at r) lies in
  the model's data input range widened by ``TRUST`` times its span on each side, u_ff is also
  clipped into that range: beyond its data the model's inverse is an extrapolation, and a move
  it plans there (the pH model's steep ends) is one the feedback has to undo.  A setpoint whose
  steady input lies beyond it (or that has none) keeps the actuator limits, so the reference
  still reaches r and the loop has no offset.  A model without a data range (no ``bounds``) is
  trusted up to the actuator limits.
* (R4) the law  u_k = u_ff,k - k_k x~_k, x~_k the NMSS state of the deviation from the
  reference (error y_m,k - y_k, input lags u - u_ff), run by :class:`~pidplus.runtime.SDPPIDPlus`
  as its law on the applied histories plus the reference's increment, the integral state
  absorbing it.

With the model exact the plant follows y_m and the feedback term is zero (to rounding; tested);
the loop's margins (Ms, the plant's stability) are those of the feedback alone, which the
reference does not enter.  tau sets how much the reference trusts the model: tau = 0 is as fast
as the model and the actuator allow (the model's time-optimal move), a larger tau leaves the
feedback more of the move.
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["ModelReference"]

#: (R5) the model's input range is trusted this far beyond its data, as a fraction of the data's span
#: on each side (0.5: the smallest of a sweep, on three pH records and the four other plants, at
#: which no plant does worse than with the actuator limits; at 0.25 the Torricelli tank's IAE is
#: 1.18x its PI's; docs/evaluation.md "The reference trusts the model within its data")
TRUST: float | None = 0.5

#: (R6) hold the inverse's input over the numerator's span when the numerator is non-minimum phase
#: (False: the one-move inverse of R2 for any numerator; docs/evaluation.md, the pH record 7)
HOLD = True

#: secant iterations of the inverse (R2); a model affine in its newest input (Eq. 1 with SDPs that
#: do not read that input) is solved by the first step, to rounding
_SECANT_ITER = 12


def _nonminimum_phase(model: Any, levels: int = 9) -> bool:
    """(R6) Whether the model's frozen numerator has a zero with |z| >= 1 at an equilibrium of its range.

    Checked at ``levels`` equilibria across ``bounds["y"]`` (a linear model or one without a range:
    its frozen numerator at the origin); a level without an equilibrium is skipped.
    """
    import numpy as np

    yb = (getattr(model, "bounds", None) or {}).get("y")
    pts: list[tuple[float, float] | None] = [None]
    if yb is not None and not model.is_linear:
        pts = []
        for lv in np.linspace(float(yb[0]), float(yb[1]), levels):
            try:
                pts.append(model.steady_state(y=float(lv)))
            except (ArithmeticError, ValueError):
                continue
    for pt in pts:
        try:
            _, b = model.frozen() if pt is None and model.is_linear else model.frozen(
                **({} if pt is None else {"u": pt[0], "y": pt[1]}))
        except (ArithmeticError, ValueError, TypeError):
            continue
        b = np.trim_zeros(np.asarray(b, dtype=float), "f")
        if b.size > 1 and np.all(np.isfinite(b)) and b[0] != 0.0:
            if float(np.max(np.abs(np.roots(b)))) >= 1.0 - 1e-9:
                return True
    return False


class ModelReference:
    """The reference trajectory y_m and its model input u_ff (Eqs. R1-R3) for one SISO model.

    Parameters
    ----------
    model : SDP-TF model
        The identified model (its ``output(Y, U)`` one-step map, ``lags`` and ``delay``).
    tau : float
        Time constant of the reference (R1), seconds, >= 0.
    dt : float
        Sampling interval of the model.

    The state is two lists: ``Y[i]`` = y_m,(k-i) and ``U[j]`` = u_ff,(k-1-j) at sample k.
    """

    def __init__(self, model: Any, tau: float, dt: float) -> None:
        tau = float(tau)
        if not (math.isfinite(tau) and tau >= 0.0):
            raise ValueError(f"reference tau = {tau!r} must be a finite time constant >= 0 s "
                             "(0: as fast as the model and the actuator allow)")
        if getattr(model, "inputs", ()):
            raise ValueError("the model reference (--reference-tau) is written for models without measured "
                             "inputs; design without it")
        self.model, self.tau, self.dt = model, tau, float(dt)
        self.pole = 0.0 if tau == 0.0 else math.exp(-self.dt / tau)
        self.delay = max(int(getattr(model, "delay", 1)), 1)
        ly, lu = model.lags
        # (R6) the horizon: d (the one-move inverse), or d + m - 1 (the input held over the numerator's
        # span) for a numerator with a zero on or outside the unit circle, whose exact inverse rings
        m = max(len(getattr(model, "b_params", ()) or ()), 1)
        self.held = HOLD and m > 1 and _nonminimum_phase(model)
        self.horizon = self.delay + m - 1 if self.held else self.delay
        self._ny = max(int(ly), 1) + self.horizon + 1
        self._nu = max(int(lu), 1) + self.horizon + 1
        self.Y: list[float] = []
        self.U: list[float] = []
        b = (getattr(model, "bounds", None) or {}).get("u")
        self.trusted: tuple[float, float] | None = None
        if TRUST is not None and b is not None and all(math.isfinite(float(v)) for v in b):
            lo, hi = float(b[0]), float(b[1])
            w = TRUST * (hi - lo)
            self.trusted = (lo - w, hi + w)
        self._r_key: float | None = None  # the setpoint whose (R5) answer is cached
        self._r_in = False

    def reset(self, u0: float, y0: float) -> None:
        """Start at the equilibrium (u0, y0): every past y_m is y0, every past u_ff is u0."""
        self.Y = [float(y0)] * self._ny
        self.U = [float(u0)] * self._nu

    def _out(self, Y: list[float], U: list[float]) -> float:
        """Return the model's y_t from Y = [y_(t-1), ..] and U = [u_t, u_(t-1), ..] (Eq. 1)."""
        return float(self.model.output([math.nan, *Y], U))

    def _trusts(self, r: float) -> bool:
        """(R5) Whether the model's steady input for setpoint r lies in its trusted input range."""
        if self.trusted is None:
            return False
        if r != self._r_key:
            from pidplus.model._model import steady_state_u

            lo, hi = self.trusted
            try:
                us = steady_state_u(self.model, r, guess=min(max(self.U[0], lo), hi))
                tol = 1e-9 * max(1.0, hi - lo)  # a setpoint at the range's end is inside
                self._r_in = bool(lo - tol <= us <= hi + tol)
            except (ArithmeticError, ValueError):  # no steady state near: the actuator limits
                self._r_in = False
            self._r_key = r
        return self._r_in

    def _predict(self, c: float) -> list[float]:
        """y_m,(k+1) .. y_m,(k+h) with u_ff held at c from k on (h = d: later inputs do not reach k + d)."""
        Y, U = list(self.Y), [c, *self.U]  # U = [u_(t-1), ..] for t = k + 1: U[0] = u_ff,k
        out = []
        for _ in range(self.horizon):
            y = self._out(Y, [c, *U])  # u_t itself (c) does not reach y_t
            out.append(y)
            Y.insert(0, y)
            U.insert(0, c)
        return out

    def propose(self, r: float, u_min: float, u_max: float, du_max: float | None) -> tuple[float, float,
                                                                                           float]:
        """Return (y_m,k, u_ff,k, y_m,(k+1)) for setpoint r_k (Eqs. R1-R3), the state unchanged.

        ``nan`` values when the model cannot be evaluated (the caller falls back to r, no increment).
        """
        ym_now = self.Y[0]
        lo, hi = u_min, u_max
        if self._trusts(r):  # (R5) the model's inverse within its data
            lo, hi = max(lo, self.trusted[0]), min(hi, self.trusted[1])  # type: ignore[index]
            if lo > hi:
                lo, hi = u_min, u_max
        if du_max is not None:
            lo, hi = max(lo, self.U[0] - du_max), min(hi, self.U[0] + du_max)
        c_prev = min(max(self.U[0], lo), hi)
        with_nan = (math.nan, math.nan, math.nan)
        try:
            p0 = self._predict(c_prev)
            last = p0[-2] if self.horizon > 1 else ym_now  # y_m,(k+h-1)
            target = self.pole * last + (1.0 - self.pole) * r  # (R1)
            # (R2) the secant iteration on c -> y_m,(k+d) (exact in one step for an affine map);
            # p1 is the prediction of c1, kept so the answer's is not computed again
            c0, f0 = c_prev, p0[-1] - target
            c1 = c0 + max(1.0, abs(c0)) * 1e-3 if hi - c0 > 0 else c0 - max(1.0, abs(c0)) * 1e-3
            p1 = self._predict(c1)
            f1 = p1[-1] - target
            c, pc = c0, p0
            for _ in range(_SECANT_ITER):
                if not (math.isfinite(f0) and math.isfinite(f1)):
                    return with_nan
                if f1 == f0:
                    c, pc = c1, p1
                    break
                c = min(max(c1 - f1 * (c1 - c0) / (f1 - f0), lo), hi)
                if c == c1:
                    pc = p1
                    break
                if abs(c - c1) <= 1e-12 * max(1.0, abs(c)):
                    pc = self._predict(c)
                    break
                c0, f0, c1 = c1, f1, c
                p1 = self._predict(c1)
                f1 = p1[-1] - target
                pc = p1
            y_next = pc[0]  # (R3)
        except (ArithmeticError, ValueError):
            return with_nan
        if not (math.isfinite(y_next) and math.isfinite(c)):
            return with_nan
        return ym_now, c, y_next

    def commit(self, u_ff: float, y_next: float) -> None:
        """Advance the histories: u_ff,k applied to the model, y_m,(k+1) its output."""
        self.U.insert(0, u_ff)
        self.U.pop()
        self.Y.insert(0, y_next)
        self.Y.pop()

    def seed(self, u: float, y: float) -> None:
        """Re-seed at the measurement (manual mode, a re-seed after a model failure): bumpless return."""
        self.reset(u, y)

    def copy(self) -> ModelReference:
        new = object.__new__(ModelReference)
        new.__dict__.update(self.__dict__)
        new.Y, new.U = list(self.Y), list(self.U)
        return new
