"""Ms of a discrete PI on a plant's (A, B, C, D), by scipy's transfer functions (a reference for tests).

Independent of ``pidplus.control._margins``' state-space loop: the plant's transfer function from
``scipy.signal.ss2tf``, stability from the roots of the closed loop's characteristic polynomial, and
|S| from ``scipy.signal.freqz`` on the same frequency grid.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.signal as sig

from pidplus.control._margins import _omega


def pi_ms_scipy(K: float, Ti: float, dt: float, points) -> float:  # type: ignore[no-untyped-def]
    """Ms of u = -(K + K dt/Ti / (1 - z^-1)) y over points ``(u, y, (A, B, C, D))``; inf if unstable."""
    worst = 1.0
    for _, _, (A, B, C, D) in points:
        pn, pd = sig.ss2tf(A, B, C, D)
        cn, cd = np.array([K + K / Ti * dt, -K]), np.array([1.0, -1.0])
        char = np.polyadd(np.polymul(pd, cd), np.polymul(pn[0], cn))
        if np.max(np.abs(np.roots(char))) >= 1.0:
            return math.inf
        _, S = sig.freqz(np.polymul(pd, cd), char, worN=_omega())
        worst = max(worst, float(np.max(np.abs(S))))
    return worst
