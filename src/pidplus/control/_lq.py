"""SDP-PID+/LQ design (paper Section 3.3.1, Eqs. 26-30).

Follows python-control's ``dlqr`` conventions: the design functions take matrices and return plain
arrays ``(K, P, E)`` with the control law ``u = -K x``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["LQResult", "lq", "lq_gain", "riccati_step", "weight_matrix"]


class LQResult(NamedTuple):
    """Result of :func:`lq`; unpacks like python-control's ``dlqr``: ``K, P, E = lq(...)``."""

    K: NDArray[np.float64]
    """State-feedback vector, shape (N,), for ``u_k = -K x_k`` (Eq. 24)."""
    P: NDArray[np.float64]
    """Stabilising solution of the algebraic Riccati equation (Eq. 29)."""
    E: NDArray[np.complex128]
    """Closed-loop eigenvalues of ``F - g K``."""


def weight_matrix(
    Q: ArrayLike | Mapping[str, float], states: Sequence[str] | None = None, N: int | None = None
) -> NDArray[np.float64]:
    """Build the state weighting matrix of Eq. (27) from a full matrix, a diagonal or names.

    ``Q`` may be a scalar (times the identity), a 1-D diagonal, a 2-D symmetric matrix, or a mapping
    from state names (``"z"``, ``"e"``, ``"de"``, ``"e[k-2]"``, ``"u[k-1]"``...) to weights; states a
    mapping leaves out keep the unity weight with which the paper starts its trial and error.
    """
    if isinstance(Q, Mapping):
        if states is None:
            raise ValueError("Q given by state name needs the state names (states=...)")
        unknown = [k for k in Q if k not in states]
        if unknown:
            raise ValueError(f"unknown state name(s) {unknown} in Q; the states are {list(states)}")
        d = np.array([float(Q.get(s, 1.0)) for s in states])
        Qm = np.diag(d)
    else:
        Qa = np.asarray(Q, dtype=float)
        size = N if N is not None else (len(states) if states is not None else None)
        if Qa.ndim == 0:
            if size is None:
                raise ValueError("a scalar Q needs the number of states")
            Qm = float(Qa) * np.eye(size)
        elif Qa.ndim == 1:
            Qm = np.diag(Qa)
        elif Qa.ndim == 2:
            Qm = Qa
        else:
            raise ValueError(f"Q must be a scalar, a diagonal or a matrix, got shape {Qa.shape}")
        if size is not None and Qm.shape != (size, size):
            raise ValueError(f"Q has shape {Qm.shape}; the NMSS has {size} states")
    if not np.all(np.isfinite(Qm)):
        raise ValueError("Q must be finite")
    if not np.allclose(Qm, Qm.T):
        raise ValueError("Q must be symmetric")
    if np.min(np.linalg.eigvalsh(Qm)) < -1e-12 * max(1.0, np.abs(Qm).max()):
        raise ValueError("Q must be positive semi-definite")
    return Qm


def _check_R(R: float) -> float:
    R = float(np.asarray(R, dtype=float).reshape(-1)[0]) if np.ndim(R) else float(R)
    if not (np.isfinite(R) and R > 0):
        raise ValueError(f"R must be a positive scalar, got {R}")
    return R


def lq_gain(P: ArrayLike, F: ArrayLike, g: ArrayLike, R: float) -> NDArray[np.float64]:
    """Eq. (30): ``k = (g' P g + R)^-1 g' P F`` for the current (unfrozen) F_k, g_k."""
    Pm: NDArray[np.float64] = np.asarray(P, dtype=float)
    gv: NDArray[np.float64] = np.asarray(g, dtype=float).reshape(-1)
    w: NDArray[np.float64] = Pm @ gv
    k: NDArray[np.float64] = (w @ np.asarray(F, dtype=float)) / (gv @ w + R)
    return k


def riccati_step(
    P: ArrayLike, F: ArrayLike, g: ArrayLike, Q: ArrayLike, R: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """One backward step of the Riccati recursion of Eq. (28): returns ``(P_new, k)``.

    ``k = (g'P g + R)^-1 g'P F`` and ``P_new = F' P (F - g k) + Q``.
    """
    P = np.asarray(P, dtype=float)
    F = np.asarray(F, dtype=float)
    g = np.asarray(g, dtype=float).reshape(-1)
    k = lq_gain(P, F, g, R)
    Pn = F.T @ P @ (F - np.outer(g, k)) + np.asarray(Q, dtype=float)
    return 0.5 * (Pn + Pn.T), k


def lq(
    F: ArrayLike,
    g: ArrayLike,
    Q: ArrayLike | Mapping[str, float],
    R: float,
    *,
    states: Sequence[str] | None = None,
) -> LQResult:
    """Frozen-parameter SDP-PID+/LQ design (Eqs. 26, 29, 30).

    Parameters
    ----------
    F, g : array_like
        NMSS matrices frozen at one operating point ({F'_k, g'_k} of Eq. 29).
    Q : array_like or mapping
        State weights (Eq. 27): scalar, diagonal, matrix or ``{state name: weight}``.
    R : float
        Input weight (Eq. 26), positive.
    states : sequence of str, optional
        State names, needed when ``Q`` is a mapping.

    Returns
    -------
    LQResult
        ``K`` (u = -K x), ``P`` (the steady-state solution of Eq. 29) and the closed-loop eigenvalues.

    Notes
    -----
    Eq. (29) is the discrete algebraic Riccati equation; it is solved with
    :func:`scipy.linalg.solve_discrete_are` rather than by iterating the recursion.
    """
    F = np.asarray(F, dtype=float)
    g = np.asarray(g, dtype=float).reshape(-1)
    N = F.shape[0]
    if F.shape != (N, N) or g.shape != (N,):
        raise ValueError(f"F must be square and g a vector of the same size, got {F.shape}, {g.shape}")
    Qm = weight_matrix(Q, states, N)
    R = _check_R(R)
    import scipy.linalg  # imported here: the control layer loads without scipy (import time)

    try:
        P = scipy.linalg.solve_discrete_are(F, g.reshape(N, 1), Qm, np.array([[R]]))
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ValueError(
            "the Riccati equation has no stabilising solution at this operating point "
            f"(is the NMSS controllable and Q detectable?): {exc}"
        ) from exc
    P = 0.5 * (P + P.T)
    K = lq_gain(P, F, g, R)
    E = np.linalg.eigvals(F - np.outer(g, K))
    return LQResult(K=K, P=P, E=E)
