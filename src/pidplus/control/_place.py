"""SDP-PID+/pole-placement design (paper Section 3.3.2, Eqs. 31-36).

For n >= 2 the gains come from the characteristic equation (Eqs. 32, 35)

    Delta K_u(w) A(w) + K+(w) B(w) = prod_i (1 - p_i w),      w = z^-1,

which is linear in the n + m + delta - 1 unknowns k_1..k_(n+1), k_u1..k_u(M-1) (a Sylvester-type
system, solvable when A and Delta*B... are coprime, i.e. when the NMSS is controllable).  For the
n = 1 forms the eigenvalues of F - g k are assigned directly (Ackermann's formula), since the
restored PID+ form of Eqs. (20-22) has a filtered difference state outside Eq. (31).
"""

from __future__ import annotations

import numpy as np
from numpy.polynomial import polynomial as Pw
from numpy.typing import ArrayLike, NDArray

from pidplus.control._controllability import controllable
from pidplus.control._gains import from_incremental
from pidplus.control._nmss import nmss

__all__ = ["place", "desired_polynomial", "acker"]


def desired_polynomial(poles: ArrayLike) -> NDArray[np.float64]:
    """Ascending coefficients in w = z^-1 of prod (1 - p_i w) (Eq. 35); poles must be conjugate-closed."""
    p = np.atleast_1d(np.asarray(poles, dtype=complex))
    c = np.array([1.0 + 0j])
    for pi in p:
        c = Pw.polymul(c, [1.0, -pi])
    if np.max(np.abs(c.imag)) > 1e-9 * max(1.0, np.max(np.abs(c.real))):
        raise ValueError("complex poles must come in conjugate pairs")
    return c.real


def acker(F: ArrayLike, g: ArrayLike, poles: ArrayLike) -> NDArray[np.float64]:
    """Ackermann's formula: k with eig(F - g k) = poles, for a single-input pair (F, g)."""
    F = np.asarray(F, dtype=float)
    g = np.asarray(g, dtype=float).reshape(-1)
    N = F.shape[0]
    C = np.empty((N, N))
    v = g.copy()
    for i in range(N):
        C[:, i] = v
        v = F @ v
    phi = np.zeros_like(F)
    for c in desired_polynomial(poles):  # ascending in w == descending in z: z^N + c1 z^(N-1) ..
        phi = phi @ F + c * np.eye(N)
    eN = np.zeros(N)
    eN[-1] = 1.0
    k: NDArray[np.float64] = np.linalg.solve(C.T, eN) @ phi
    return k


def place(
    a: ArrayLike, b: ArrayLike, poles: ArrayLike, form: str | None = None, *, check: bool = True
) -> NDArray[np.float64]:
    """SDP-PID+ state-feedback vector k (u = -k x, Eq. 24) placing the closed-loop poles.

    Parameters
    ----------
    a, b : array_like
        a_1..a_n and b_1..b_(m+delta-1) (leading zeros) at the frozen or current sample.
    poles : array_like
        Desired closed-loop poles, one per NMSS state (n + m + delta - 1 for n >= 2, m + delta for
        PI+, m + delta + 1 for the n = 1 PID+ form); complex ones in conjugate pairs.
    form : {"pid+", "pi+"}, optional
        NMSS form for n = 1 (see :func:`pidplus.control._nmss.nmss`).
    check : bool
        Raise ``ValueError`` when the NMSS is not controllable at this sample (Section 3.2).
    """
    s = nmss(a, b, form)
    p = np.atleast_1d(np.asarray(poles, dtype=complex))
    if p.size != s.order:
        raise ValueError(f"need {s.order} poles for the {s.order}-state NMSS {list(s.states)}, got {p.size}")
    if check and not controllable(s_a := np.asarray(a, float), np.asarray(b, float), form=s.form):
        raise ValueError(f"the NMSS is not controllable at a = {s_a}, b = {np.asarray(b, float)}")
    if s.n == 1:
        return acker(s.F, s.g, p)
    a = np.atleast_1d(np.asarray(a, dtype=float))
    b = np.atleast_1d(np.asarray(b, dtype=float))
    n, M = a.size, b.size
    A = np.concatenate(([1.0], a))
    B = np.concatenate(([0.0], b))
    dA = Pw.polymul([1.0, -1.0], A)  # Delta A
    N = n + M
    cols = []
    for i in range(n + 1):  # K+(w) = sum c_i w^i
        cols.append(np.pad(Pw.polymul(np.eye(1, i + 1, i)[0], B), (0, N + 1))[: N + 1])
    for j in range(1, M):  # k_uj w^j Delta A
        cols.append(np.pad(Pw.polymul(np.eye(1, j + 1, j)[0], dA), (0, N + 1))[: N + 1])
    S = np.array(cols).T[1:]  # the w^0 coefficient is 1 = 1 on both sides
    rhs = (np.pad(desired_polynomial(p), (0, N + 1))[: N + 1] - np.pad(dA, (0, N + 1))[: N + 1])[1:]
    sol = np.linalg.solve(S, rhs)
    c, ku = sol[: n + 1], sol[n + 1 :]
    coeffs = {"k1": c[0], "k2": -c[1]}
    coeffs.update({f"k{i}": c[i - 1] for i in range(3, n + 2)})
    coeffs.update({f"k_u{j}": ku[j - 1] for j in range(1, M)})
    return from_incremental(coeffs, s.states, n)
