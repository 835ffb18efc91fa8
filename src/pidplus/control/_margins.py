"""Robustness margins of a designed loop: the modulus margin (peak of the sensitivity function).

The sensitivity S = 1/(1 + L) of a loop with loop gain L(z); its peak Ms = max_w |S(e^(jw))| is the
inverse of the shortest distance from the Nyquist curve to -1 (Astrom & Hagglund; Grimholt & Skogestad,
"Optimal PI-control and verification of the SIMC tuning rule", IFAC PID 2012, use Ms <= 1.6 as the
robustness bound of their PI/PID trade-off curves).  For the NMSS state feedback u = -k x with
x_(k+1) = F x_k + g u_k (Eqs. 7, 24) the loop broken at the plant input is L(z) = k (zI - F)^(-1) g;
for a SISO loop the input and output sensitivities are equal.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "N_FREQ", "frozen_points", "loop_ss", "loop_tf", "modulus_margin", "sensitivity_peak", "stable_tf",
    "BREAKS", "SS", "closed_loop", "frozen_controller", "nmss_controller", "pid_controller", "plant_loop",
    "plant_margin", "plant_modulus_margin",
]

#: frequencies on (0, pi] at which |S| is evaluated (log-spaced, plus the Nyquist frequency)
N_FREQ = 400


def _omega(n: int = N_FREQ) -> NDArray[np.float64]:
    return np.concatenate([np.logspace(-4, math.log10(math.pi), n - 1), [math.pi]])


def loop_ss(F: NDArray[np.float64], g: NDArray[np.float64], k: NDArray[np.float64],
            w: NDArray[np.float64] | None = None) -> NDArray[np.complex128]:
    """Return L(e^(jw)) = k (e^(jw) I - F)^(-1) g of the state feedback u = -k x (Eq. 24)."""
    w = _omega() if w is None else w
    z = np.exp(1j * w)
    N = F.shape[0]
    M = z[:, None, None] * np.eye(N)[None] - F[None]
    x = np.linalg.solve(M, np.broadcast_to(g.astype(complex), (w.size, N))[..., None])[..., 0]
    return np.asarray(x @ np.asarray(k, dtype=complex), dtype=complex)


def loop_tf(a: NDArray[np.float64], b: NDArray[np.float64], num: NDArray[np.float64],
            den: NDArray[np.float64], w: NDArray[np.float64] | None = None) -> NDArray[np.complex128]:
    """Return L = C P at z = e^(jw): P = B(z^-1)/A(z^-1) (Eq. 4), C = num(z^-1)/den(z^-1).

    ``a`` = a_1.., ``b`` = b_1.. (leading zeros for the delay); ``num``, ``den`` ascending powers of z^-1.
    """
    w = _omega() if w is None else w
    zi = np.exp(-1j * w)
    P = np.polynomial.polynomial.polyval(zi, np.concatenate([[0.0], b])) / np.polynomial.polynomial.polyval(
        zi, np.concatenate([[1.0], a]))
    C = np.polynomial.polynomial.polyval(zi, num) / np.polynomial.polynomial.polyval(zi, den)
    return np.asarray(C * P, dtype=complex)


def stable_tf(a: NDArray[np.float64], b: NDArray[np.float64], num: NDArray[np.float64],
              den: NDArray[np.float64]) -> bool:
    """Tell whether the loop of :func:`loop_tf` is stable: the roots of A den + B num inside |z| < 1."""
    P = np.polynomial.polynomial
    A, B = np.concatenate([[1.0], a]), np.concatenate([[0.0], b])
    raw: NDArray[np.float64] = P.polyadd(P.polymul(A, den), P.polymul(B, num))
    char: NDArray[np.float64] = np.trim_zeros(np.asarray(raw, dtype=float), "b")
    if char.size <= 1:
        return bool(char.size == 1 and char[0] != 0.0)
    return bool(np.all(np.abs(np.roots(char)) < 1.0))  # char ascending in z^-1 = descending in z


def sensitivity_peak(L: NDArray[np.complex128]) -> float:
    """Return Ms = max |1/(1 + L)| (inf when the Nyquist curve passes through -1).

    Meaningful for a stable closed loop only (check it first: :func:`stable_tf`, or the eigenvalues
    of F - g k); at least 1 when L vanishes at the Nyquist frequency (a strictly proper loop).
    """
    d = np.abs(1.0 + L)
    m = float(np.min(d)) if d.size else math.inf
    return math.inf if not m > 0 else 1.0 / m


def frozen_points(model: Any, u0: float, y0: float, n: int = 5) -> list[tuple[float, float]]:
    """Return the operating point and ``n`` equilibria across the model's range (see ``relevance``)."""
    from pidplus.model._relevance import equilibria

    pts, _ = equilibria(model, float(u0), float(y0), int(n))
    return [(float(u0), float(y0)), *pts]


def modulus_margin(ctrl: Any, points: list[tuple[float, float]]) -> float:
    """Return the largest Ms of an SDP-PID+ controller over frozen points (u, y) of its model.

    At each point the gain is the schedule's at the frozen parameters there (the held gain of a
    fixed design), the loop the NMSS of the design model frozen there (for a local design model:
    the plant's local linearisation).  A point where the gain cannot be computed counts as inf.
    """
    p = ctrl.schedule
    worst = 1.0
    for u, y in points:
        try:
            a, b = ctrl.model.frozen(y=y, u=u)
            th = np.concatenate([np.asarray(a, float), np.asarray(b, float)])
            F, g = p.matrices(th)
            s = None if p.weights is None else (y if p.weights.which == "y" else u)
            k, _ = p.gain(th, None, s=s)  # the margin kind: the weight R(s) at this point (Eq. M3)
            kk = np.asarray(k, float)
            with np.errstate(all="ignore"):
                if not float(np.max(np.abs(np.linalg.eigvals(F - np.outer(g, kk))))) < 1.0:
                    return math.inf  # Ms is the margin of a stable loop only
                worst = max(worst, sensitivity_peak(loop_ss(F, g, kk)))
        except (ValueError, ArithmeticError, np.linalg.LinAlgError):
            return math.inf
    return worst


# ---------------------------------------------------------------------------------------------
# margins judged on a plant's own linearisation (issue 26): a controller's linear map closed with
# any plant (A, B, C, D), not only with the design model's NMSS
# ---------------------------------------------------------------------------------------------
#: a discrete state space (A, B, C, D)
SS = tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]
#: where the loop is broken: at the actuator ("input": the controller's memory of the applied input
#: is cut with the plant's input, the NMSS convention of :func:`modulus_margin`) or at the
#: measurement ("output": the classical S = 1/(1 + P K) with K the controller's whole transfer y -> u)
BREAKS = ("input", "output")


def nmss_controller(F: NDArray[np.float64], g: NDArray[np.float64], k: NDArray[np.float64], n: int,
                    form: str, structure: str = "unity") -> SS:
    """Return (Ak, Bk, Ck, Dk) of the SDP-PID+ law u = -k x (Eq. 24) as a controller on a plant.

    Inputs ``[y_k, u_k]`` (the measurement and the applied input, which the NMSS stores), output
    the law's u_k.  The NMSS (Eq. 7) is ``x_k = F x_(k-1) + g u_(k-1)``, its e-row (row 1) the
    design model's prediction of e_k = -y_k (r = 0).  On a plant the controller measures e_k: each
    state's update is its structural part plus ``c_i e_k`` with ``c = [1 (z, Eq. 10), 1 (e), 1 or
    1/2 (de, Eq. 11; Eq. 20 for the n = 1 PID+ form), 0 ..]``, so ``x_k = Ac x_(k-1) + Bu u_(k-1)
    - c y_k`` with ``Ac = F - c F_e``, ``Bu = g - c g_e``.  With ``structure="forward"`` the
    error-like states hold the internal model's -y_hat (the NMSS's own prediction) and only the
    integral sees the measurement (``c`` = 1 at z only); "unity" and "feedback" have the same map
    from y to u (they differ in where r enters).  State ``xi_k = x_k + c y_k`` (x_k before y_k is
    read): ``xi_(k+1) = Ac xi_k - Ac c y_k + Bu u_k``, ``u_k = -k xi_k + (k c) y_k``.

    For a fixed gain this is the law of every ``law`` (state, incremental, velocity); for the
    velocity law with a scheduled gain it is the exact linearisation at an equilibrium (the gain's
    change multiplies an increment, zero there); for the state law with a scheduled gain the
    frozen gain leaves out the term (dk/dy) x_ss dy, as :func:`modulus_margin` does.
    """
    F, g, kk = (np.asarray(v, dtype=float) for v in (F, g, k))
    N = F.shape[0]
    c = np.zeros(N)
    c[0] = 1.0
    if structure != "forward":
        c[1] = 1.0
        if form == "pid+":
            c[2] = 0.5 if int(n) == 1 else 1.0
    Ac = F - np.outer(c, F[1])
    Bu = g - c * g[1]
    return Ac, np.column_stack([-(Ac @ c), Bu]), -kk[None, :], np.array([[float(kk @ c), 0.0]])


def pid_controller(kp: float, ki: float, kd: float, tf: float, dt: float) -> SS:
    """Return (Ak, Bk, Ck, Dk) of the baseline PID's law on a plant (inputs [y, u], r = 0).

    :class:`pidplus.evaluation.baselines.PID`, backward Euler: ``I_k = I_(k-1) - ki dt y_k``,
    ``D_k = (tf D_(k-1) - kd (y_k - y_(k-1))) / (tf + dt)``, ``u_k = -kp y_k + I_k + D_k``; state
    ``[I_(k-1), D_(k-1), y_(k-1)]``; the applied input is not read (its column of Bk is zero).  Its
    transfer function is ``-(kp + ki dt/(1 - z^-1) + kd (1 - z^-1)/((tf + dt) - tf z^-1))``.
    """
    a = float(tf) / (float(tf) + float(dt))
    b = float(kd) / (float(tf) + float(dt))
    Ak = np.array([[1.0, 0.0, 0.0], [0.0, a, b], [0.0, 0.0, 0.0]])
    Bk = np.array([[-float(ki) * float(dt), 0.0], [-b, 0.0], [1.0, 0.0]])
    Ck = np.array([[1.0, a, b]])
    Dk = np.array([[-float(kp) - float(ki) * float(dt) - b, 0.0]])
    return Ak, Bk, Ck, Dk


def _ss(sys: SS) -> SS:
    A, B, C, D = (np.atleast_2d(np.asarray(v, dtype=float)) for v in sys)
    return A, B, C, D


def _freq(sys: SS, z: NDArray[np.complex128]) -> NDArray[np.complex128]:
    """C (zI - A)^(-1) B + D at every z: shape (len(z), n_out, n_in)."""
    A, B, C, D = _ss(sys)
    n = A.shape[0]
    if n == 0:
        return np.broadcast_to(D.astype(complex), (z.size, *D.shape)).copy()
    M = z[:, None, None] * np.eye(n)[None] - A[None]
    X = np.linalg.solve(M, np.broadcast_to(B.astype(complex), (z.size, *B.shape)))
    return np.asarray(C.astype(complex) @ X + D, dtype=complex)


def closed_loop(plant: SS, ctrl: SS) -> NDArray[np.float64]:
    """Return the state matrix of a SISO plant (A, B, C, D) in the loop of a controller ([y, u] -> u).

    State ``[x_plant, xi_controller]``, the applied input the controller's output; the algebraic
    loop of the direct terms is solved (``u = (Ck xi + Dk_y C x) / (1 - Dk_y D)``).
    """
    A, B, C, D = _ss(plant)
    Ak, Bk, Ck, Dk = _ss(ctrl)
    if Dk.shape[1] > 1 and Dk[0, 1] != 0.0:
        raise ValueError("a controller whose output reads its own applied input directly is not causal")
    den = 1.0 - float(Dk[0, 0] * D[0, 0])
    if den == 0.0:
        raise ValueError("the loop of the plant's and the controller's direct terms is singular (Dk D = 1)")
    Ux = np.hstack([Dk[:, :1] @ C, Ck]) / den  # u = Ux [x; xi]
    Yx = np.hstack([C, np.zeros((1, Ak.shape[0]))]) + D @ Ux  # y = Yx [x; xi]
    top = np.hstack([A, np.zeros((A.shape[0], Ak.shape[0]))]) + B @ Ux
    bottom = np.hstack([np.zeros((Ak.shape[0], A.shape[0])), Ak]) + Bk[:, :1] @ Yx
    if Bk.shape[1] > 1:
        bottom = bottom + Bk[:, 1:2] @ Ux
    return np.vstack([top, bottom])


def plant_loop(plant: SS, ctrl: SS, w: NDArray[np.float64] | None = None,
               at: str = "input") -> tuple[NDArray[np.complex128], bool]:
    """Return (L(e^(jw)), stable): a controller's loop gain on a plant's sampled linearisation.

    The controller from :func:`nmss_controller` or :func:`pid_controller`, the plant e.g. from
    ``ODEPlant.sampled_linearisation``.

    ``at="input"`` (default, :data:`BREAKS`): broken at the actuator, ``L = -Ck (zI - Ak)^(-1)
    (Bk_y P + Bk_u) - Dk_y P``: the plant and the controller's memory of the applied input are cut
    together, the convention of :func:`modulus_margin` (``k (zI - F)^(-1) g`` on the design model).
    ``at="output"``: ``L = -P K`` with K the controller's transfer y -> u (its memory of u closed
    inside it), the classical output sensitivity.  They are equal for a controller that does not
    store past inputs (a PI, an SDP-PID+ of a model with one numerator coefficient) and have the
    same closed loop always.  ``P = C (zI - A)^(-1) B + D``; ``S = 1/(1 + L)``.  ``stable``: every
    eigenvalue of :func:`closed_loop` inside |z| < 1.
    """
    if at not in BREAKS:
        raise ValueError(f"at must be one of {list(BREAKS)}, got {at!r}")
    w = _omega() if w is None else w
    z = np.exp(1j * w)
    Ak, Bk, Ck, Dk = _ss(ctrl)
    with np.errstate(all="ignore"):
        P = _freq(plant, z)[:, 0, 0]
        if Bk.shape[1] == 1:
            Bk, Dk = np.hstack([Bk, np.zeros_like(Bk)]), np.hstack([Dk, np.zeros((1, 1))])
        if at == "input":
            ky = _freq((Ak, Bk[:, :1], Ck, Dk[:, :1]), z)[:, 0, 0]
            ku = _freq((Ak, Bk[:, 1:2], Ck, Dk[:, 1:2]), z)[:, 0, 0]
            L = -(ky * P + ku)
        else:
            K = _freq((Ak + Bk[:, 1:2] @ Ck, Bk[:, :1] + Bk[:, 1:2] @ Dk[:, :1], Ck, Dk[:, :1]), z)[:, 0, 0]
            L = -K * P
        eig = np.linalg.eigvals(closed_loop(plant, (Ak, Bk, Ck, Dk)))
    return np.asarray(L, dtype=complex), bool(np.all(np.isfinite(eig)) and np.max(np.abs(eig)) < 1.0)


def plant_margin(plant: SS, ctrl: SS, at: str = "input") -> float:
    """Return Ms = max |1/(1 + L)| of a controller on a plant (:func:`plant_loop`); inf if unstable."""
    try:
        L, stable = plant_loop(plant, ctrl, at=at)
    except np.linalg.LinAlgError:
        return math.inf
    return sensitivity_peak(L) if stable else math.inf


def frozen_controller(ctrl: Any, u: float, y: float) -> SS:
    """Return :func:`nmss_controller` of an SDP-PID+ controller frozen at (u, y).

    The gain is the schedule's at the design model's frozen parameters there (as
    :func:`modulus_margin`: the gain a controller that measures y and has applied u computes; a
    margin-scheduled weight at its signal there), the structure the controller's.  Raises
    ``ValueError``/``ArithmeticError`` where the gain cannot be computed.
    """
    p = ctrl.schedule
    a, b = ctrl.model.frozen(y=y, u=u)
    th = np.concatenate([np.asarray(a, float), np.asarray(b, float)])
    F, g = p.matrices(th)
    ws = getattr(p, "weights", None)  # a margin-scheduled weight R(s) (issue 26c): s at this point
    k, _ = p.gain(th, None) if ws is None else p.gain(th, None, s=y if ws.which == "y" else u)
    return nmss_controller(F, g, np.asarray(k, float), p.n, p.form, getattr(ctrl, "structure", "unity"))


def plant_modulus_margin(ctrl: Any, points: list[tuple[float, float, SS]], at: str = "input") -> float:
    """Return the largest Ms of an SDP-PID+ controller on a plant's linearisations.

    ``points``: (u, y, (A, B, C, D)) per equilibrium of the plant (``ODEPlant.sampled_linearisation``); at
    each the controller is frozen at the measured y and the applied u (:func:`frozen_controller`)
    and the loop closed with the plant's own dynamics there.  inf when a loop is unstable or a
    gain cannot be computed.  On a plant that is the design model itself this is
    :func:`modulus_margin` (tested).
    """
    worst = 1.0
    for u, y, lin in points:
        try:
            with np.errstate(all="ignore"):
                worst = max(worst, plant_margin(lin, frozen_controller(ctrl, u, y), at=at))
        except (ValueError, ArithmeticError, np.linalg.LinAlgError):
            return math.inf
    return worst
