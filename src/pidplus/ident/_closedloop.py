"""Closed-loop records: recognising feedback, and a closed-loop instrumental-variable estimate.

A record taken under feedback (u_k computed from y_k, y_(k-1), ...) breaks the assumption of every
open-loop estimator here (SRIV, the SDP back-fitting, the output-error refinement): the input is
correlated with the output disturbance, so the estimate describes the loop rather than the plant
(an unstable plant under feedback is returned stable).

* :func:`feedback_test` - the input's correlation with past output disturbances (Ljung 1999,
  *System Identification*, Section 16.6: in open loop the input's innovations are uncorrelated
  with the output error at every lag >= 0).
* :func:`cliv` - with the setpoint r_k recorded, the two-stage / basic closed-loop IV estimate
  (Van den Hof & Schrama 1993, "An indirect method for transfer function estimation from closed
  loop data", Automatica 29(6); Gilson & Van den Hof 2005, "Instrumental variable methods for
  closed-loop system identification", Automatica 41(2); Young 2011, *Recursive Estimation and
  Time-Series Analysis*, Section 7.7 on closed-loop SRIV): the instruments are lagged setpoints,
  which drive the loop but are uncorrelated with the disturbance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pidplus.ident._validate import IdentInputError, check_io, check_orders
from pidplus.model._model import SDPModel

__all__ = ["CLIVResult", "FEEDBACK_Z", "cliv", "closed_loop_check", "feedback_test"]

#: |normalised cross-correlation| * sqrt(N) above this at some lag 0..J: the record looks closed-loop
FEEDBACK_Z = 4.5


def _ar_whiten(x: NDArray[np.float64], p: int) -> NDArray[np.float64]:
    """Innovations of x under a least-squares AR(p) fit (the prewhitening of Ljung's test)."""
    x = x - x.mean()
    if p <= 0 or x.size <= 4 * p:
        return x
    X = np.column_stack([x[p - i - 1 : x.size - i - 1] for i in range(p)])
    coef = np.linalg.lstsq(X, x[p:], rcond=None)[0]
    return np.asarray(x[p:] - X @ coef, dtype=np.float64)


def feedback_test(u: ArrayLike, e: ArrayLike, lags: int = 20, order: int = 10) -> dict[str, Any]:
    """Test whether the input reacts to past output disturbances (a closed-loop record).

    ``e`` is an output-disturbance estimate (the free-run error y - y_sim of an open-loop model).
    Both signals are prewhitened by their own AR(``order``) fits, and the normalised
    cross-correlation

        r_j = sum_k ut_k et_(k-j) / sqrt(sum ut^2 sum et^2),   j = 1..lags          (CL.1)

    is computed.  In open loop (u independent of the disturbance) sqrt(N) r_j is approximately
    standard normal at every j >= 1; feedback makes u_k depend on e_(k-1), e_(k-2), ... (through
    the controller's memory and the loop's dynamics).  The record is flagged when
    max_j sqrt(N) |r_j| > :data:`FEEDBACK_Z` (4.5: a false alarm probability of about 1e-4 over
    20 lags).  Lag 0 is not tested: a plant that responds within the sample (the heat exchanger
    of docs/identification-sdp.md, sqrt(N) r_0 = -53 in open loop) correlates there too.

    Returns
    -------
    dict
        ``closed_loop`` (bool), ``z`` (the largest sqrt(N) |r_j|), ``lag`` (its j), ``r`` (list).
    """
    ua = np.asarray(u, dtype=float)
    ea = np.asarray(e, dtype=float)
    ut, et = _ar_whiten(ua, order), _ar_whiten(ea, order)
    n = min(ut.size, et.size)
    ut, et = ut[-n:], et[-n:]
    den = math.sqrt(float(ut @ ut) * float(et @ et))
    if den == 0.0 or n < 4 * lags:
        return {"closed_loop": False, "z": 0.0, "lag": 0, "r": []}
    r = [float(ut[j:] @ et[: n - j]) / den for j in range(1, lags + 1)]
    z = [abs(v) * math.sqrt(n - j) for j, v in enumerate(r, 1)]
    j = int(np.argmax(z))
    return {"closed_loop": bool(z[j] > FEEDBACK_Z), "z": float(z[j]), "lag": j + 1, "r": r}


@dataclass
class CLIVResult:
    """Closed-loop IV estimate of A(q) y_k = B(q) u_k + c + xi_k (Eq. 3 with a constant)."""

    n: int
    m: int
    delay: int
    a: NDArray[np.float64]
    b: NDArray[np.float64]
    offset: float  # the equation constant c (Eq. 3's offset)
    sigma2: float
    nobs: int
    instruments: int
    bic: float

    @property
    def poles(self) -> NDArray[Any]:
        """Poles of the plant (roots of A)."""
        return np.roots(np.r_[1.0, self.a])

    @property
    def stable(self) -> bool:
        """Whether every pole lies inside the unit circle."""
        return bool(np.all(np.abs(self.poles) < 1.0))

    def to_model(self, dt: float = 1.0, name: str | None = None) -> SDPModel:
        """Return the plant as a linear :class:`~pidplus.model._model.SDPModel` (may be unstable)."""
        return SDPModel(a=self.a.tolist(), b=self.b.tolist(), delay=self.delay, dt=dt,
                        offset=float(self.offset), name=name)

    def summary(self) -> str:
        """Return a few lines: structure, parameters, poles, instruments."""
        poles = ", ".join(f"{p:.4g}" for p in self.poles)
        return (
            f"closed-loop IV (instruments: setpoint lags 0..{self.instruments - 1}) "
            f"{{n, m, delay}} = {{{self.n}, {self.m}, {self.delay}}}, {self.nobs} samples\n"
            f"  a = {np.array2string(self.a, precision=5)}  b = {np.array2string(self.b, precision=5)}  "
            f"offset = {self.offset:.5g}\n  poles: {poles}"
            + ("" if self.stable else "  (open-loop unstable)")
        )


def cliv(u: ArrayLike, y: ArrayLike, r: ArrayLike, n: int, m: int, delay: int, offset: bool = True,
         instruments: int | None = None) -> CLIVResult:
    """Closed-loop instrumental-variable estimate of the plant from a record taken under feedback.

    The equation-error form of Eq. (3), A(q) y_k = B(q) u_k + c + xi_k with regressor
    phi_k = [-y_(k-1) .. -y_(k-n), u_(k-delta) .. u_(k-delta-m+1), 1], is estimated with the
    instruments zeta_k = [r_k, r_(k-1), .., r_(k-P+1), 1] (P = ``instruments``, default
    max(20, 4 (n + m))) by two-stage least squares (the extended IV estimate with the weighting
    (Z^T Z)^-1):

        stage 1:  Phi_hat = Z (Z^T Z)^-1 Z^T Phi   (the setpoint-driven part of the regressors)
        stage 2:  theta = (Phi_hat^T Phi)^-1 Phi_hat^T y                                 (CL.2)

    **Assumption**: the setpoint r is independent of the disturbance (it is chosen by the operator
    or a schedule, not computed from the output), and excites the loop persistently; the
    controller may be unknown and nonlinear.  Then zeta is uncorrelated with xi at every lag and
    the estimate is consistent whether the plant is stable or not, and whatever the colour of xi
    (unlike SRIV, whose prefilter 1/A needs a stable A, and unlike open-loop estimators, which see
    the loop).  It is the basic closed-loop IV of Gilson & Van den Hof (2005) with the setpoint
    as instrument source; stage 1 is the projection of the two-stage method (Van den Hof &
    Schrama 1993) written as a regression on setpoint lags.

    Parameters
    ----------
    u, y, r : array_like, 1-D
        Plant input, plant output, setpoint (equal lengths).
    n, m, delay : int
        The triad {n, m, delta}.
    offset : bool, default True
        Estimate the constant c.
    instruments : int, optional
        Number of setpoint lags P.

    Returns
    -------
    CLIVResult
    """
    ua, ya = check_io(u, y)
    ra, _ = check_io(r, y)
    n, m, delay = check_orders(n, m, delay)
    if n < 1 or delay < 1:
        raise IdentInputError(f"cliv needs n >= 1 and delay >= 1, got n={n}, delay={delay}")
    P = int(instruments) if instruments is not None else max(20, 4 * (n + m))
    lag = max(n, delay + m - 1, P - 1)
    N = ya.size
    rows = np.arange(lag, N)
    if rows.size < 5 * (P + n + m + 1):
        raise IdentInputError(
            f"too few samples for closed-loop IV: {N} with {P} instruments; give a longer record"
        )
    cols = [-ya[rows - i] for i in range(1, n + 1)] + [ua[rows - delay - j] for j in range(m)]
    zc = [ra[rows - i] for i in range(P)]
    if offset:
        cols.append(np.ones(rows.size))
        zc.append(np.ones(rows.size))
    Phi = np.column_stack(cols)
    Z = np.column_stack(zc)
    target = ya[rows]
    Phi_hat = Z @ np.linalg.lstsq(Z, Phi, rcond=None)[0]
    if np.linalg.matrix_rank(Phi_hat) < Phi.shape[1]:
        raise IdentInputError(
            "the setpoint does not excite the loop enough for closed-loop IV (the instrument matrix "
            "is rank deficient): step or vary the setpoint during the record"
        )
    theta = np.linalg.solve(Phi_hat.T @ Phi, Phi_hat.T @ target)
    res = target - Phi @ theta
    sigma2 = float(res @ res) / max(rows.size - theta.size, 1)
    k = theta.size
    bic = rows.size * math.log(max(sigma2, 1e-300)) + k * math.log(rows.size)
    return CLIVResult(n=n, m=m, delay=delay, a=np.asarray(theta[:n], float),
                      b=np.asarray(theta[n:n + m], float), offset=float(theta[n + m]) if offset else 0.0,
                      sigma2=sigma2, nobs=int(rows.size), instruments=P, bic=float(bic))


def closed_loop_check(u: ArrayLike, y: ArrayLike, order: int = 10) -> dict[str, Any]:
    """:func:`feedback_test` on the residuals of a high-order ARX fit (model-free, one call).

    The output disturbance is estimated by the one-step residual of the least-squares ARX model
    y_k = sum_(i=1..p) alpha_i y_(k-i) + sum_(j=1..p) beta_j u_(k-j) + c with p = ``order``; in
    open loop the input's innovation u_k is uncorrelated with the earlier residuals, under
    feedback it is not (the controller reads y_k, y_(k-1), ...).
    """
    ua, ya = check_io(u, y)
    p = int(order)
    N = ya.size
    if N < 20 * p:
        return {"closed_loop": False, "z": 0.0, "lag": 0, "r": []}
    rows = np.arange(p, N)
    X = np.column_stack([ya[rows - i] for i in range(1, p + 1)] + [ua[rows - j] for j in range(1, p + 1)]
                        + [np.ones(rows.size)])
    coef = np.linalg.lstsq(X, ya[rows], rcond=None)[0]
    e = ya[rows] - X @ coef
    return feedback_test(ua[rows], e, order=p)
