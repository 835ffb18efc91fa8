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
