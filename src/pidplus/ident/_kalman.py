"""Time-variable-parameter (TVP) regression: Kalman filter and fixed-interval smoother.

This is the recursive engine of the SDP estimation of Section 2.2 of the paper ("stochastic
time-varying parameter models are estimated using recursive Kalman filtering and fixed interval
smoothing algorithms"), i.e. the dynamic linear regression (``dlr``/``dlropt``) of the CAPTAIN
toolbox, following Young (2011), *Recursive Estimation and Time-Series Analysis*, 2nd ed.,
Springer, Chapter 4 (TVP regression, KF/FIS, ML estimation of the NVR hyper-parameters).

Model (scalar observation, ``k`` regressors)::

    y_t     = x_t' theta_t + e_t,            e_t ~ N(0, sigma^2)                  (M1)
    RW:     theta_it = theta_i,t-1 + w_it,     w_it ~ N(0, NVR_i sigma^2)          (M2)
    IRW:    [theta_it ]   [1 1] [theta_i,t-1 ]   [  0  ]
            [dtheta_it] = [0 1] [dtheta_i,t-1] + [w_it ],  w_it ~ N(0, NVR_i sigma^2)

written as the state-space form ``alpha_t = T alpha_(t-1) + eta_t``, ``y_t = z_t' alpha_t + e_t``
with ``z_t`` carrying ``x_it`` on the level state of parameter i (and 0 on an IRW slope state) and
``Q_r = diag(NVR)`` on the states that receive noise (the RW level, the IRW slope).  With unequal
steps (``spacing``) T and Q_r depend on t (see :func:`state_space`); the equations below then use
T_t, Q_t for the step t-1 -> t.

Everything is computed in *normalised* units, P* = P / sigma^2 and Q_r = Q / sigma^2 (Young 2011,
Ch. 4): the gain and the estimates do not depend on sigma^2, which is concentrated out of the
likelihood. The recursions, numbered as they are implemented in :func:`_kf_fis_kernel`:

Prediction::

    (KF1)  a_t|t-1 = T a_t-1
    (KF2)  P_t|t-1 = T P_t-1 T' + Q_r

Correction (skipped when y_t or x_t is NaN: a missing sample gets the prediction only)::

    (KF3)  eps_t = y_t - z_t' a_t|t-1,            f_t = 1 + z_t' P_t|t-1 z_t
    (KF4)  g_t   = P_t|t-1 z_t / f_t,             a_t = a_t|t-1 + g_t eps_t
    (KF5)  P_t   = P_t|t-1 - g_t z_t' P_t|t-1

Fixed-interval (Rauch-Tung-Striebel) smoother, backwards from a_N|N = a_N, P_N|N = P_N::

    (FIS1) A_t   = P_t T' P_t+1|t^-1                    (solved: P_t+1|t A_t' = T P_t)
    (FIS2) a_t|N = a_t + A_t (a_t+1|N - a_t+1|t)
    (FIS3) P_t|N = P_t + A_t (P_t+1|N - P_t+1|t) A_t'
                 = A_t Q_r T^-T + A_t P_t+1|N A_t'     (the form computed: no cancellation)

Prediction-error decomposition of the likelihood (Schweppe 1965; Young 2011 Ch. 4), with the
one-step prediction errors eps_t and their normalised variances f_t over the n samples that are
observed and not in the diffuse burn-in, concentrated over sigma^2::

    (L1)   sigma^2_hat = (1/n) sum eps_t^2 / f_t
    (L2)   log L = -n/2 log(2 pi) - 1/2 sum log(sigma^2 f_t) - 1/2 sum eps_t^2 / (sigma^2 f_t)
    (L3)   log L_c = -n/2 (log(2 pi) + 1 + log sigma^2_hat) - 1/2 sum log f_t      (L2 at L1)

Public functions: :func:`dlr` (filter + smoother), :func:`loglik` (concentrated likelihood only,
fast), :func:`dlropt` (ML NVRs over log10 NVR).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray
from scipy import optimize

__all__ = ["KFResult", "dlr", "loglik", "dlropt", "state_space", "NVR_BOUNDS"]

#: default bounds on log10 NVR for the ML optimisation
NVR_BOUNDS: tuple[float, float] = (-10.0, 2.0)

#: normalised prior variance of the initial state is DIFFUSE / mean(x_i^2) (a prior worth 1e-6 of an
#: observation); the first ``n_states`` prediction errors are left out of the likelihood (burn-in).
DIFFUSE: float = 1e6

_TVP_CODES = {"RW": 0, "IRW": 1}


# --------------------------------------------------------------------------------------------------
# compiled inner loops
#
# Why numba: the filter is a loop over samples with a data-dependent recursion (each step needs the
# previous covariance), so it cannot be vectorised over time in numpy; in pure Python one pass over
# 10^4 samples costs ~50 ms, and the NVR optimisation inside every back-fitting pass of ``sdp`` runs
# it hundreds of times.  The state dimension is small (1-2 states per parameter), so the kernels
# use plain loops over preallocated arrays (no temporaries per step) and are compiled once
# (``cache=True`` keeps the machine code on disk between sessions).  The small helpers are inlined
# (``inline="always"``): a non-inlined call passing a dozen array arguments costs more per sample
# than the arithmetic of a 2-3 state filter.
# --------------------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def _predict(a: NDArray, P: NDArray, i: int, T: NDArray, Q: NDArray, t: int, a_out: NDArray,
             P_out: NDArray, o: int, tmp: NDArray, rw: bool) -> None:  # pragma: no cover - compiled
    """(KF1)-(KF2) for the step t-1 -> t: a_out[o] = T[t] a[i], P_out[o] = T[t] P[i] T[t]' + Q[t].

    Rows ``i``/``o`` of (rows, p) and (rows, p, p) arrays, indexed directly (no per-step array
    views): the smoother passes its (N, ...) histories (i = t - 1, o = t), the likelihood its
    one-row work arrays (i = o = 0), so that both run this one implementation.  ``tmp`` is a p x p
    work array.  ``rw``: T = I (random walks only), so that (KF1-KF2) reduce to a_t|t-1 = a_t-1 and
    P_t|t-1 = P_t-1 + Q_r.
    """
    p = a.shape[1]
    if rw:
        for r in range(p):
            a_out[o, r] = a[i, r]
            for c in range(p):
                P_out[o, r, c] = P[i, r, c] + Q[t, r, c]
        return
    for r in range(p):
        s = 0.0
        for c in range(p):
            s += T[t, r, c] * a[i, c]
        a_out[o, r] = s
    for r in range(p):  # tmp = T P
        for c in range(p):
            s = 0.0
            for l in range(p):
                s += T[t, r, l] * P[i, l, c]
            tmp[r, c] = s
    for r in range(p):  # P_out = tmp T' + Q
        for c in range(p):
            s = Q[t, r, c]
            for l in range(p):
                s += tmp[r, l] * T[t, c, l]
            P_out[o, r, c] = s


@njit(cache=True, inline="always")
def _correct(a: NDArray, P: NDArray, i: int, y_t: float, Z: NDArray, t: int, a_out: NDArray,
             P_out: NDArray, o: int, Pz: NDArray) -> tuple[float, float]:  # pragma: no cover
    """(KF3)-(KF5): a_out[o], P_out[o] from the prediction a[i], P[i] and the sample (y_t, Z[t]).

    Returns (eps_t, f_t), or (NaN, NaN) with the prediction copied when y_t or a regressor is
    missing.  Rows as in :func:`_predict`; ``Pz`` is a p work array.
    """
    p = a.shape[1]
    missing = np.isnan(y_t)
    for r in range(p):
        if np.isnan(Z[t, r]):
            missing = True
    if missing:
        for r in range(p):
            a_out[o, r] = a[i, r]
            for c in range(p):
                P_out[o, r, c] = P[i, r, c]
        return np.nan, np.nan
    eps = y_t  # (KF3) eps_t = y_t - z_t' a_t|t-1
    for r in range(p):
        eps -= Z[t, r] * a[i, r]
    ft = 1.0  # (KF3) f_t = 1 + z_t' P_t|t-1 z_t
    for r in range(p):
        s = 0.0
        for c in range(p):
            s += P[i, r, c] * Z[t, c]
        Pz[r] = s
        ft += Z[t, r] * s
    for r in range(p):  # (KF4) g_t = P_t|t-1 z_t / f_t ; a_t = a_t|t-1 + g_t eps_t
        a_out[o, r] = a[i, r] + Pz[r] / ft * eps
    for r in range(p):  # (KF5) P_t = P_t|t-1 - g_t (P_t|t-1 z_t)'   (kept symmetric)
        for c in range(r + 1):
            s = P[i, r, c] - Pz[r] / ft * Pz[c]
            P_out[o, r, c] = s
            P_out[o, c, r] = s
    return eps, ft


@njit(cache=True, inline="always")
def _step_scalar(a: float, P: float, T_t: float, Q_t: float, y_t: float, z_t: float,
                 predict: bool) -> tuple[float, float, float, float, float, float]:  # pragma: no cover
    """(KF1)-(KF5) for one state (p = 1) in scalars: the sample step of both scalar kernels.

    Returns (a_t|t-1, P_t|t-1, a_t, P_t, eps_t, f_t); eps_t = f_t = NaN and a_t, P_t = the
    prediction when the sample is missing.  ``predict=False`` at t = 0 (the prior is a_0|-1).
    """
    if predict:
        a = T_t * a  # (KF1)
        P = T_t * P * T_t + Q_t  # (KF2)
    if np.isnan(y_t) or np.isnan(z_t):
        return a, P, a, P, np.nan, np.nan
    eps = y_t - z_t * a  # (KF3)
    ft = 1.0 + z_t * P * z_t
    g = P * z_t / ft  # (KF4)
    return a, P, a + g * eps, P - g * z_t * P, eps, ft  # (KF5)


@njit(cache=True)
def _kf_fis_scalar(y: NDArray, z: NDArray, T: NDArray, Q: NDArray, QTinvT: NDArray, a0: float,
                   P0: float, smooth: bool, a_pred: NDArray, P_pred: NDArray, a_filt: NDArray,
                   P_filt: NDArray, v: NDArray, f: NDArray, a_sm: NDArray,
                   P_sm: NDArray) -> None:  # pragma: no cover - compiled
    """Run :func:`_kf_fis_kernel` for one state (p = 1, every SDP of the back-fitting).

    The same equations written with scalars (about 6x faster than the general loops).  :func:`dlr`
    calls it directly for p = 1, so a first SDP estimation compiles neither general kernel (the
    cold-start cost of ``pidplus identify --sdp``, bench/README.md).
    """
    N = y.shape[0]
    a = a0
    P = P0
    for t in range(N):
        a_pred[t], P_pred[t], a, P, v[t], f[t] = _step_scalar(a, P, T[t], Q[t], y[t], z[t], t > 0)
        a_filt[t] = a
        P_filt[t] = P
    if not smooth:
        return
    a_sm[N - 1] = a_filt[N - 1]
    P_sm[N - 1] = P_filt[N - 1]
    for t in range(N - 2, -1, -1):
        A = P_filt[t] * T[t + 1] / P_pred[t + 1]  # (FIS1)
        a_sm[t] = a_filt[t] + A * (a_sm[t + 1] - a_pred[t + 1])  # (FIS2)
        P_sm[t] = A * QTinvT[t + 1] + A * P_sm[t + 1] * A  # (FIS3)


@njit(cache=True)
def _means_scalar(y: NDArray, z: NDArray, T: NDArray, g: NDArray, A: NDArray, a0: float,
                  a_pred: NDArray, a_filt: NDArray, a_sm: NDArray) -> None:  # pragma: no cover
    """Run the state means of :func:`_kf_fis_scalar` for given gains (issue 11).

    The covariances of the one-state filter and smoother do not depend on y, only on z, T, Q, the
    prior and which samples are missing; with the filter gains g_t = P_t|t-1 z_t / f_t (NaN where
    missing) and the smoother gains A_t of (FIS1) from one full run, the means are these two
    recursions: the same operations in the same order as :func:`_step_scalar` and (FIS2).
    """
    N = y.shape[0]
    a = a0
    for t in range(N):
        if t > 0:
            a = T[t] * a  # (KF1)
        a_pred[t] = a
        if not np.isnan(g[t]):
            a = a + g[t] * (y[t] - z[t] * a)  # (KF3, KF4)
        a_filt[t] = a
    a_sm[N - 1] = a_filt[N - 1]
    for t in range(N - 2, -1, -1):
        a_sm[t] = a_filt[t] + A[t] * (a_sm[t + 1] - a_pred[t + 1])  # (FIS2)


def _make_kf_fis(rw: bool):
    """Compile :func:`_kf_fis_kernel` for random walks only or for a general T.

    With ``rw=True``, T = I and the prediction is P_t-1 + Q_r.  ``rw`` is a compile-time constant
    of the closure; as a run-time flag the untaken general branch alone made the loop four times slower.
    """

    @njit(cache=True)
    def _kf_fis_kernel(y: NDArray, Z: NDArray, T: NDArray, Q: NDArray, QTinvT: NDArray, a0: NDArray,
                       P0: NDArray, smooth: bool, a_pred: NDArray, P_pred: NDArray,
                       a_filt: NDArray, P_filt: NDArray, v: NDArray, f: NDArray, a_sm: NDArray,
                       P_sm: NDArray) -> None:  # pragma: no cover - compiled
        """Kalman filter (KF1-KF5) and RTS fixed-interval smoother (FIS1-FIS3), normalised units.

        y (N,), Z (N, p) observation vectors z_t, T (N, p, p) and Q (N, p, p) the transition and
        normalised state-noise covariance of the step t-1 -> t (broadcast views when time-invariant),
        QTinvT[t] = Q[t] T[t]^-T, a0 (p,), P0 (p, p).  Outputs are written into the preallocated
        arrays: a_pred/P_pred = a_t|t-1, P_t|t-1; a_filt/P_filt = a_t, P_t; v/f = eps_t, f_t (NaN
        where missing); a_sm/P_sm = a_t|N, P_t|N (if smooth).  ``rw`` (compile-time constant of
        the factory): T = I for every t.
        """
        N = y.shape[0]
        p = a0.shape[0]
        tmp = np.empty((p, p))
        Pz = np.empty(p)
        for t in range(N):
            # --- prediction (KF1, KF2); for t = 0 the prior is taken as a_0|-1 = a0, P_0|-1 = P0
            if t == 0:
                for i in range(p):
                    a_pred[0, i] = a0[i]
                    for j in range(p):
                        P_pred[0, i, j] = P0[i, j]
            else:
                _predict(a_filt, P_filt, t - 1, T, Q, t, a_pred, P_pred, t, tmp, rw)
            # --- correction (KF3-KF5) unless the sample is missing
            v[t], f[t] = _correct(a_pred, P_pred, t, y[t], Z, t, a_filt, P_filt, t, Pz)
        if not smooth:
            return
        # --- fixed-interval smoother (FIS1-FIS3), backwards
        B = np.empty((p, p))
        A = np.empty((p, p))
        L = np.empty((p, p))
        da = np.empty(p)
        dP = np.empty((p, p))
        for i in range(p):
            a_sm[N - 1, i] = a_filt[N - 1, i]
            for j in range(p):
                P_sm[N - 1, i, j] = P_filt[N - 1, i, j]
        for t in range(N - 2, -1, -1):
            # (FIS1) A_t = P_t T' P_t+1|t^-1, computed as the solution X = A_t' of
            # P_t+1|t X = T P_t (Gaussian elimination of the SPD P_t+1|t; RW: T = I)
            for i in range(p):
                for j in range(p):
                    L[i, j] = P_pred[t + 1, i, j]
                    if rw:
                        B[i, j] = P_filt[t, i, j]
                    else:
                        c = 0.0
                        for m in range(p):
                            c += T[t + 1, i, m] * P_filt[t, m, j]
                        B[i, j] = c
            for k in range(p):  # forward elimination (no pivoting needed: SPD)
                for i in range(k + 1, p):
                    r = L[i, k] / L[k, k]
                    for j in range(k + 1, p):
                        L[i, j] -= r * L[k, j]
                    for j in range(p):
                        B[i, j] -= r * B[k, j]
            for k in range(p - 1, -1, -1):  # back substitution, A[j, k] = X[k, j]
                for j in range(p):
                    c = B[k, j]
                    for m in range(k + 1, p):
                        c -= L[k, m] * A[j, m]
                    A[j, k] = c / L[k, k]
            for i in range(p):
                da[i] = a_sm[t + 1, i] - a_pred[t + 1, i]
            for i in range(p):  # (FIS2) a_t|N = a_t + A_t (a_t+1|N - a_t+1|t)
                s = a_filt[t, i]
                for j in range(p):
                    s += A[i, j] * da[j]
                a_sm[t, i] = s
            # (FIS3) in the equivalent form P_t|N = A_t Q_r T^-T + A_t P_t+1|N A_t', using
            # P_t - A_t P_t+1|t A_t' = A_t Q_r T^-T (T is invertible for RW/IRW). This avoids the
            # cancellation P_t - A_t P_t+1|t A_t' of two large terms while the prior is still diffuse.
            for i in range(p):  # tmp = A_t P_t+1|N
                for j in range(p):
                    s = 0.0
                    for l in range(p):
                        s += A[i, l] * P_sm[t + 1, l, j]
                    tmp[i, j] = s
            for i in range(p):  # dP = A_t Q_r T^-T   (RW: Q_r T^-T = Q_r, diagonal)
                for j in range(p):
                    if rw:
                        dP[i, j] = A[i, j] * QTinvT[t + 1, j, j]
                        continue
                    s = 0.0
                    for l in range(p):
                        s += A[i, l] * QTinvT[t + 1, l, j]
                    dP[i, j] = s
            for i in range(p):
                for j in range(i + 1):
                    s = 0.5 * (dP[i, j] + dP[j, i])
                    for l in range(p):
                        s += tmp[i, l] * A[j, l]
                    P_sm[t, i, j] = s
                    P_sm[t, j, i] = s

    return _kf_fis_kernel


_kf_fis_rw = _make_kf_fis(True)
_kf_fis_general = _make_kf_fis(False)


@njit(cache=True)
def _edf_kernel(Z: NDArray, P_sm: NDArray, v: NDArray) -> float:  # pragma: no cover - compiled
    """Return the equivalent degrees of freedom sum_t z_t' P*_t|N z_t over the observed samples.

    This is the trace of the smoother's hat matrix: the leverage of y_t on its own smoothed fit.
    """
    N, p = Z.shape
    tot = 0.0
    for t in range(N):
        if np.isnan(v[t]):
            continue
        for i in range(p):
            for j in range(p):
                tot += Z[t, i] * P_sm[t, i, j] * Z[t, j]
    return tot


@njit(cache=True, inline="always")
def _lik_add(eps: float, ft: float, burn: int, seen: int, ssq: float, slogf: float,
             n: int) -> tuple[int, float, float, int]:  # pragma: no cover - compiled
    """Add one prediction error to the sums of (L1)-(L3): skipped if missing (NaN), counted after ``burn``."""
    if np.isnan(eps):
        return seen, ssq, slogf, n
    seen += 1
    if seen > burn:
        return seen, ssq + eps * eps / ft, slogf + np.log(ft), n + 1
    return seen, ssq, slogf, n


@njit(cache=True)
def _loglik_scalar(y: NDArray, z: NDArray, T: NDArray, Q: NDArray, a0: float, P0: float,
                   burn: int) -> tuple[float, float, int]:  # pragma: no cover - compiled
    """Run :func:`_loglik_kernel` for one state (p = 1: the NVR optimisation of every SDP).

    The scalar recursion of :func:`_kf_fis_scalar` without storage; called by :func:`loglik` for
    p = 1 (as :func:`dlr` calls :func:`_kf_fis_scalar`).
    """
    N = y.shape[0]
    ssq = 0.0
    slogf = 0.0
    n = 0
    seen = 0
    a = a0
    P = P0
    for t in range(N):
        _, _, a, P, eps, ft = _step_scalar(a, P, T[t], Q[t], y[t], z[t], t > 0)
        seen, ssq, slogf, n = _lik_add(eps, ft, burn, seen, ssq, slogf, n)
    return ssq, slogf, n


def _make_loglik(rw: bool):
    """Compile :func:`_loglik_kernel` for random walks only or general T (see :func:`_make_kf_fis`)."""

    @njit(cache=True)
    def _loglik_kernel(y: NDArray, Z: NDArray, T: NDArray, Q: NDArray, a0: NDArray, P0: NDArray,
                       burn: int) -> tuple[float, float, int]:  # pragma: no cover - compiled
        """Filter only (KF1-KF5), no storage, for the concentrated likelihood (L1, L3).

        Returns (sum eps^2/f, sum log f, n) after ``burn`` observed samples.
        """
        N = y.shape[0]
        p = a0.shape[0]
        ssq = 0.0
        slogf = 0.0
        n = 0
        seen = 0
        tmp = np.empty((p, p))
        Pz = np.empty(p)
        a = a0.copy().reshape(1, p)  # one-row work arrays: the filtered and the predicted state
        P = P0.copy().reshape(1, p, p)
        ap = a0.copy().reshape(1, p)
        Pp = P0.copy().reshape(1, p, p)
        for t in range(N):
            if t > 0:
                _predict(a, P, 0, T, Q, t, ap, Pp, 0, tmp, rw)
            eps, ft = _correct(ap, Pp, 0, y[t], Z, t, a, P, 0, Pz)
            seen, ssq, slogf, n = _lik_add(eps, ft, burn, seen, ssq, slogf, n)
        return ssq, slogf, n

    return _loglik_kernel


_loglik_rw = _make_loglik(True)
_loglik_general = _make_loglik(False)


# --------------------------------------------------------------------------------------------------
# model assembly
# --------------------------------------------------------------------------------------------------


def _tvp_list(tvp: str | Sequence[str], k: int) -> list[str]:
    if isinstance(tvp, str):
        tvps = [tvp] * k
    else:
        tvps = list(tvp)
    if len(tvps) != k:
        raise ValueError(f"tvp has {len(tvps)} entries but there are {k} regressors")
    out = []
    for t in tvps:
        tu = str(t).upper()
        if tu not in _TVP_CODES:
            raise ValueError(f"unknown tvp model {t!r}: expected 'RW' or 'IRW'")
        out.append(tu)
    return out


def _nvr_array(nvr: float | ArrayLike, k: int) -> NDArray[np.float64]:
    arr = np.broadcast_to(np.asarray(nvr, dtype=np.float64), (k,)).copy()
    if np.any(~np.isfinite(arr)) or np.any(arr < 0):
        raise ValueError(f"NVRs must be finite and >= 0, got {arr}")
    return arr


def state_space(
    X: NDArray[np.float64], nvr: NDArray[np.float64], tvps: list[str],
    spacing: ArrayLike | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], list[int]]:
    """Build ``Z`` (N, p), ``T`` (N, p, p) and ``Q_r`` (N, p, p) for the RW/IRW model (M1-M2).

    ``T[t]``, ``Q[t]`` describe the step t-1 -> t.  Without ``spacing`` they are the same for every
    t (a read-only broadcast view):  RW ``T = 1, Q = NVR``;  IRW ``T = [[1, 1], [0, 1]],
    Q = diag(0, NVR)`` (Young 2011, Ch. 4).  With a step size h_t >= 0 per sample (``spacing``,
    e.g. the increments of a sorted state variable) the processes are sampled continuous ones:
    RW ``Q = NVR h`` (Brownian motion), IRW ``T = [[1, h], [0, 1]],
    Q = NVR [[h^3/3, h^2/2], [h^2/2, h]]`` (integrated Brownian motion, the cubic smoothing spline
    of Wecker & Ansley 1983); h = 0 keeps the parameter unchanged.

    Returns also ``level``: the state index of each parameter's level (theta_i).
    """
    N, k = X.shape
    p = sum(1 if t == "RW" else 2 for t in tvps)
    Z = np.zeros((N, p))
    level = []
    s = 0
    for i, t in enumerate(tvps):
        level.append(s)
        Z[:, s] = X[:, i]
        s += 1 if t == "RW" else 2
    if spacing is None:
        T = np.zeros((p, p))
        Q = np.zeros((p, p))
        for i, (t, s) in enumerate(zip(tvps, level, strict=True)):
            if t == "RW":
                T[s, s] = 1.0
                Q[s, s] = nvr[i]
            else:  # IRW: level <- level + slope, slope <- slope + w
                T[s, s] = T[s, s + 1] = T[s + 1, s + 1] = 1.0
                Q[s + 1, s + 1] = nvr[i]
        return Z, np.broadcast_to(T, (N, p, p)), np.broadcast_to(Q, (N, p, p)), level
    h = np.asarray(spacing, dtype=np.float64)
    if h.shape != (N,) or np.any(~np.isfinite(h)) or np.any(h < 0):
        raise ValueError(f"spacing must be {N} finite values >= 0 (one step size per sample)")
    T = np.zeros((N, p, p))
    Q = np.zeros((N, p, p))
    for i, (t, s) in enumerate(zip(tvps, level, strict=True)):
        if t == "RW":
            T[:, s, s] = 1.0
            Q[:, s, s] = nvr[i] * h
        else:
            T[:, s, s] = T[:, s + 1, s + 1] = 1.0
            T[:, s, s + 1] = h
            Q[:, s, s] = nvr[i] * h**3 / 3.0
            Q[:, s, s + 1] = Q[:, s + 1, s] = nvr[i] * h**2 / 2.0
            Q[:, s + 1, s + 1] = nvr[i] * h
    return Z, T, Q, level


def _q_tinv_t(T: NDArray, Q: NDArray) -> NDArray:
    """Q[t] T[t]^-T for the smoother's (FIS3) form (computed once if time-invariant)."""
    if T.strides[0] == 0 and Q.strides[0] == 0:
        return np.broadcast_to(Q[0] @ np.linalg.inv(T[0]).T, T.shape)
    return np.einsum("tij,tkj->tik", Q, np.linalg.inv(T))


def _prior(X: NDArray, tvps: list[str], p: int, a0: ArrayLike | None, P0: ArrayLike | float | None
           ) -> tuple[NDArray, NDArray]:
    a0_ = np.zeros(p)
    if a0 is not None:
        a0_arr = np.asarray(a0, dtype=np.float64)
        if a0_arr.shape == (p,):
            a0_ = a0_arr.copy()
        elif a0_arr.shape == (X.shape[1],):  # one value per parameter: put it on the levels
            s = 0
            for i, t in enumerate(tvps):
                a0_[s] = a0_arr[i]
                s += 1 if t == "RW" else 2
        else:
            raise ValueError(f"a0 must have {X.shape[1]} (parameters) or {p} (states) entries")
    if P0 is None:
        diag = []
        for i, t in enumerate(tvps):
            xi = X[:, i]
            ms = float(np.nanmean(xi * xi)) if np.any(np.isfinite(xi)) else 1.0
            ms = ms if ms > 0 and np.isfinite(ms) else 1.0
            diag += [DIFFUSE / ms] * (1 if t == "RW" else 2)
        P0_ = np.diag(diag)
    else:
        P0_arr = np.asarray(P0, dtype=np.float64)
        if P0_arr.ndim == 0:
            P0_ = np.eye(p) * float(P0_arr)
        elif P0_arr.shape == (p,):
            P0_ = np.diag(P0_arr)
        elif P0_arr.shape == (p, p):
            P0_ = P0_arr.copy()
        else:
            raise ValueError(f"P0 must be a scalar, ({p},) or ({p}, {p})")
    return a0_, P0_


def _prepare(y: ArrayLike, X: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    y_ = np.ascontiguousarray(np.asarray(y, dtype=np.float64))
    X_ = np.asarray(X, dtype=np.float64)
    if y_.ndim != 1:
        raise ValueError(f"y must be 1-D, got shape {y_.shape}")
    if X_.ndim == 1:
        X_ = X_[:, None]
    if X_.ndim != 2 or X_.shape[0] != y_.shape[0]:
        raise ValueError(f"X must have shape (N, k) with N = len(y) = {y_.shape[0]}, got {X_.shape}")
    if np.any(np.isinf(y_)) or np.any(np.isinf(X_)):
        raise ValueError("y and X must not contain +-inf (NaN marks a missing sample)")
    return y_, np.ascontiguousarray(X_)


# --------------------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------------------


@dataclass
class KFResult:
    """Output of :func:`dlr`. Covariances are in data units (normalised P* times sigma^2).

    Attributes
    ----------
    params_filtered, params_smoothed : ndarray (N, k)
        Filtered theta_t|t and smoothed theta_t|N of each regressor's parameter (level states).
    se_filtered, se_smoothed : ndarray (N, k)
        Their standard errors.
    states_filtered, states_smoothed, states_predicted : ndarray (N, p)
        Full state vectors a_t, a_t|N, a_t|t-1 (with the IRW slopes).
    cov_filtered, cov_smoothed, cov_predicted : ndarray (N, p, p)
        P_t, P_t|N, P_t|t-1 (times sigma^2).
    innovations : ndarray (N,)
        One-step prediction errors eps_t (NaN where missing).
    innovation_var : ndarray (N,)
        Their variances sigma^2 f_t.
    sigma2 : float
        The noise variance used (concentrated ML estimate L1 unless given).
    llf : float
        Log-likelihood (L2) at ``sigma2`` (equal to the concentrated L3 when sigma2 is estimated);
        ``loglik`` is a deprecated alias (the project's result convention is ``llf``, as statsmodels).
    nobs : int
        Observed samples that enter the likelihood (after the burn-in).
    burn : int
        Observed samples left out of the likelihood (diffuse initialisation).
    nvr, tvp : the hyper-parameters used.
    edf : float
        Equivalent degrees of freedom of the smoother, sum_t z_t' P*_t|N z_t (trace of the hat matrix).

    Notes
    -----
    The covariances are stored normalised (``P*``, as the recursions compute them) and scaled by
    sigma^2 when an attribute is first read, so that a caller that needs only the estimates (the
    back-fitting of :func:`pidplus.ident._sdp.sdp`) does not pay for them.
    """

    states_predicted: NDArray[np.float64]
    states_filtered: NDArray[np.float64]
    states_smoothed: NDArray[np.float64] | None
    innovations: NDArray[np.float64]
    sigma2: float
    llf: float
    nobs: int
    burn: int
    nvr: NDArray[np.float64]
    tvp: list[str]
    edf: float
    level: list[int]
    Pn_predicted: NDArray[np.float64]
    Pn_filtered: NDArray[np.float64]
    Pn_smoothed: NDArray[np.float64] | None
    fn: NDArray[np.float64]

    @property
    def loglik(self) -> float:
        """Deprecated alias of :attr:`llf`."""
        return self.llf

    @property
    def _s2(self) -> float:
        return self.sigma2 if np.isfinite(self.sigma2) else 1.0

    @cached_property
    def params_filtered(self) -> NDArray[np.float64]:
        return self.states_filtered[:, self.level]

    @cached_property
    def params_smoothed(self) -> NDArray[np.float64] | None:
        return None if self.states_smoothed is None else self.states_smoothed[:, self.level]

    @cached_property
    def se_filtered(self) -> NDArray[np.float64]:
        lev = self.level
        return np.sqrt(np.maximum(self.Pn_filtered[:, lev, lev], 0.0) * self._s2)

    @cached_property
    def se_smoothed(self) -> NDArray[np.float64] | None:
        if self.Pn_smoothed is None:
            return None
        lev = self.level
        return np.sqrt(np.maximum(self.Pn_smoothed[:, lev, lev], 0.0) * self._s2)

    @cached_property
    def cov_predicted(self) -> NDArray[np.float64]:
        return self.Pn_predicted * self._s2

    @cached_property
    def cov_filtered(self) -> NDArray[np.float64]:
        return self.Pn_filtered * self._s2

    @cached_property
    def cov_smoothed(self) -> NDArray[np.float64] | None:
        return None if self.Pn_smoothed is None else self.Pn_smoothed * self._s2

    @cached_property
    def innovation_var(self) -> NDArray[np.float64]:
        return self.fn * self._s2


@njit(cache=True)
def _lik_sums(v: NDArray, f: NDArray, burn: int) -> tuple[float, float, int]:  # pragma: no cover
    """(sum eps^2/f, sum log f, n) over the observed samples after the first ``burn``."""
    ssq = 0.0
    slogf = 0.0
    n = 0
    seen = 0
    for t in range(v.shape[0]):
        seen, ssq, slogf, n = _lik_add(v[t], f[t], burn, seen, ssq, slogf, n)
    return ssq, slogf, n


def _likelihood(v: NDArray, f: NDArray, burn: int, sigma2: float | None) -> tuple[float, float, int]:
    ssq, slogf, n = _lik_sums(v, f, int(burn))
    if n == 0:
        return float("nan"), float("nan"), 0
    s2 = ssq / n if sigma2 is None else float(sigma2)  # (L1)
    ll = -0.5 * (n * np.log(2 * np.pi) + slogf + n * np.log(s2) + ssq / s2)  # (L2)
    return float(s2), float(ll), n


def dlr(
    X: ArrayLike,
    y: ArrayLike,
    nvr: float | ArrayLike,
    tvp: str | Sequence[str] = "RW",
    *,
    sigma2: float | None = None,
    a0: ArrayLike | None = None,
    P0: ArrayLike | float | None = None,
    burn: int | None = None,
    smooth: bool = True,
    spacing: ArrayLike | None = None,
) -> KFResult:
    """Dynamic linear regression: Kalman filter and fixed-interval smoother of the RW/IRW model.

    Implements (M1)-(M2), (KF1)-(KF5), (FIS1)-(FIS3) and (L1)-(L3) of this module (Young 2011,
    Ch. 4; CAPTAIN ``dlr``).  Used by :func:`pidplus.ident._sdp.sdp` on data sorted by a state
    variable (Section 2.2 of the paper).

    Parameters
    ----------
    y : array_like, shape (N,)
        Observations; NaN marks a missing sample (prediction only).
    X : array_like, shape (N, k) or (N,)
        Regressors x_t (a NaN regressor also makes the sample missing).
    nvr : float or array_like (k,)
        Noise variance ratios Q_r,i = Var(w_i) / sigma^2 (0 gives a constant parameter).
    tvp : {"RW", "IRW"} or sequence of them
        Random walk or integrated random walk, per parameter.
    sigma2 : float, optional
        Known observation noise variance; default: the concentrated ML estimate (L1).
    a0 : array_like, optional
        Initial state (k values for the levels, or one per state); default zeros.
    P0 : float or array_like, optional
        *Normalised* initial covariance P*_0 (times sigma^2 in data units); default diffuse,
        ``1e6 / mean(x_i^2)`` on each state.
    burn : int, optional
        Observed samples left out of the likelihood; default: the number of states when P0 is
        diffuse (default), else 0.
    smooth : bool, default True
        Run the fixed-interval smoother.
    spacing : array_like (N,), optional
        Step size h_t >= 0 from sample t-1 to t (default 1 for every step); the RW/IRW noise is
        then that of a continuous process over h_t (see :func:`state_space`).  Used for data
        sorted by a state variable, where h_t is the state increment and tied states (h = 0)
        share one parameter value.

    Returns
    -------
    KFResult

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> x = rng.normal(size=500); theta = np.cumsum(rng.normal(scale=0.05, size=500))
    >>> res = dlr(x, theta * x + rng.normal(scale=0.1, size=500), nvr=0.25)
    >>> res.params_smoothed.shape
    (500, 1)
    """
    y_, X_ = _prepare(y, X)
    k = X_.shape[1]
    tvps = _tvp_list(tvp, k)
    nvr_ = _nvr_array(nvr, k)
    Z, T, Q, level = state_space(X_, nvr_, tvps, spacing)
    p = Z.shape[1]
    a0_, P0_ = _prior(X_, tvps, p, a0, P0)
    if burn is None:
        burn = p if P0 is None else 0
    N = y_.shape[0]
    a_pred = np.empty((N, p))
    P_pred = np.empty((N, p, p))
    a_filt = np.empty((N, p))
    P_filt = np.empty((N, p, p))
    v = np.empty(N)
    f = np.empty(N)
    a_sm = np.empty((N, p)) if smooth else np.empty((1, p))
    P_sm = np.empty((N, p, p)) if smooth else np.empty((1, p, p))
    QTinvT = _q_tinv_t(T, Q)
    if p == 1:  # the scalar kernel alone (no general kernel compiled on a first SDP run)
        _kf_fis_scalar(y_, Z[:, 0], T[:, 0, 0], Q[:, 0, 0], QTinvT[:, 0, 0], float(a0_[0]),
                       float(P0_[0, 0]), smooth, a_pred[:, 0], P_pred[:, 0, 0], a_filt[:, 0],
                       P_filt[:, 0, 0], v, f, a_sm[:, 0], P_sm[:, 0, 0])
    else:
        kernel = _kf_fis_rw if all(t == "RW" for t in tvps) else _kf_fis_general
        kernel(y_, Z, T, Q, QTinvT, a0_, P0_, smooth, a_pred, P_pred, a_filt, P_filt, v, f, a_sm,
               P_sm)
    s2, ll, n = _likelihood(v, f, burn, sigma2)
    return KFResult(
        states_predicted=a_pred,
        states_filtered=a_filt,
        states_smoothed=a_sm if smooth else None,
        innovations=v,
        sigma2=float(s2),
        llf=ll,
        nobs=n,
        burn=int(burn),
        nvr=nvr_,
        tvp=tvps,
        edf=_edf_kernel(Z, P_sm, v) if smooth else float("nan"),
        level=list(level),
        Pn_predicted=P_pred,
        Pn_filtered=P_filt,
        Pn_smoothed=P_sm if smooth else None,
        fn=f,
    )


class Smoother:
    """The filter-smoother of :func:`dlr` with the regressors, NVRs, tvp and spacing fixed.

    Built once, run on new observations many times: the inner back-fitting sweeps of
    :func:`pidplus.ident._sdp.sdp` (issue 11) change only the partial residual, so the state
    space, the prior and the buffers are set up once per parameter and NVR, and a run returns only
    the smoothed parameters -- no likelihood, standard errors or result object.  The same kernels
    on the same arrays as :func:`dlr`: ``Smoother(X, nvr).params(y)`` equals
    ``dlr(X, y, nvr).params_smoothed`` bit for bit (tests/test_kalman.py).
    """

    def __init__(self, X: ArrayLike, nvr: float | ArrayLike, tvp: str | Sequence[str] = "RW", *,
                 spacing: ArrayLike | None = None) -> None:
        _, X_ = _prepare(np.zeros(np.shape(X)[0]), X)
        k = X_.shape[1]
        self.tvps = _tvp_list(tvp, k)
        self.nvr = _nvr_array(nvr, k)
        Z, T, Q, level = state_space(X_, self.nvr, self.tvps, spacing)
        p = Z.shape[1]
        a0, P0 = _prior(X_, self.tvps, p, None, None)
        N = X_.shape[0]
        self._level = list(level)
        self._args = (Z, T, Q, _q_tinv_t(T, Q), a0, P0)
        self._buf = (np.empty((N, p)), np.empty((N, p, p)), np.empty((N, p)), np.empty((N, p, p)),
                     np.empty(N), np.empty(N), np.empty((N, p)), np.empty((N, p, p)))
        self._gains: tuple[NDArray[np.bool_], NDArray[np.float64], NDArray[np.float64]] | None = None

    def params(self, y: ArrayLike, *, check: bool = True) -> NDArray[np.float64]:
        """Smoothed parameters (N, k) for the observations ``y`` (NaN: missing).

        ``check=False`` skips the +-inf scan of ``y`` (a caller whose data cannot hold inf, such
        as the inner sweeps of ``sdp``, whose outer passes run :func:`dlr` with the check).
        """
        y_ = np.ascontiguousarray(np.asarray(y, dtype=np.float64))
        Z, T, Q, QTinvT, a0, P0 = self._args
        if y_.shape != (Z.shape[0],):
            raise ValueError(f"y must have shape ({Z.shape[0]},), got {y_.shape}")
        if check and np.any(np.isinf(y_)):
            raise ValueError("y must not contain +-inf (NaN marks a missing sample)")
        a_pred, P_pred, a_filt, P_filt, v, f, a_sm, P_sm = self._buf
        if Z.shape[1] == 1:
            missing = np.isnan(y_)
            gains = self._gains
            if gains is not None and np.array_equal(missing, gains[0]):  # the same missing samples
                _means_scalar(y_, Z[:, 0], T[:, 0, 0], gains[1], gains[2], float(a0[0]), a_pred[:, 0],
                              a_filt[:, 0], a_sm[:, 0])
                return a_sm[:, self._level]
            # exactly dlr's call (the same compiled kernel and numbers), and the gains of its run
            _kf_fis_scalar(y_, Z[:, 0], T[:, 0, 0], Q[:, 0, 0], QTinvT[:, 0, 0], float(a0[0]),
                           float(P0[0, 0]), True, a_pred[:, 0], P_pred[:, 0, 0], a_filt[:, 0],
                           P_filt[:, 0, 0], v, f, a_sm[:, 0], P_sm[:, 0, 0])
            Pp, Pf, Tt = P_pred[:, 0, 0], P_filt[:, 0, 0], T[:, 0, 0]
            g = Pp * Z[:, 0] / f  # P_t|t-1 z_t / f_t as _step_scalar computes it; NaN where missing
            A = np.empty_like(g)
            A[:-1] = Pf[:-1] * Tt[1:] / Pp[1:]  # (FIS1)
            self._gains = (missing, g, A)  # (a NaN regressor is a fixed missing sample: in g)
        else:
            kernel = _kf_fis_rw if all(t == "RW" for t in self.tvps) else _kf_fis_general
            kernel(y_, Z, T, Q, QTinvT, a0, P0, True, a_pred, P_pred, a_filt, P_filt, v, f, a_sm, P_sm)
        return a_sm[:, self._level]  # (a copy: list indexing)


def loglik(
    X: ArrayLike,
    y: ArrayLike,
    nvr: float | ArrayLike,
    tvp: str | Sequence[str] = "RW",
    *,
    a0: ArrayLike | None = None,
    P0: ArrayLike | float | None = None,
    burn: int | None = None,
    spacing: ArrayLike | None = None,
) -> float:
    """Concentrated log-likelihood (L3) of the RW/IRW regression; filter only, no storage.

    Same arguments as :func:`dlr`.  This is the objective of :func:`dlropt`.
    """
    y_, X_ = _prepare(y, X)
    return _loglik_prepared(y_, X_, _nvr_array(nvr, X_.shape[1]), _tvp_list(tvp, X_.shape[1]),
                            a0, P0, burn, None if spacing is None else np.asarray(spacing, float))


def _loglik_prepared(y_: NDArray, X_: NDArray, nvr_: NDArray, tvps: list[str], a0, P0, burn,
                     spacing: NDArray | None = None) -> float:
    Z, T, Q, _ = state_space(X_, nvr_, tvps, spacing)
    p = Z.shape[1]
    a0_, P0_ = _prior(X_, tvps, p, a0, P0)
    if burn is None:
        burn = p if P0 is None else 0
    if p == 1:  # the scalar recursion alone (no general kernel compiled on a first SDP run)
        ssq, slogf, n = _loglik_scalar(y_, Z[:, 0], T[:, 0, 0], Q[:, 0, 0], float(a0_[0]),
                                       float(P0_[0, 0]), int(burn))
    else:
        kernel = _loglik_rw if all(t == "RW" for t in tvps) else _loglik_general
        ssq, slogf, n = kernel(y_, Z, T, Q, a0_, P0_, int(burn))
    if n == 0 or ssq <= 0:
        return float("-inf")
    s2 = ssq / n  # (L1)
    return float(-0.5 * (n * (np.log(2 * np.pi) + 1.0 + np.log(s2)) + slogf))  # (L3)


def dlropt(
    X: ArrayLike,
    y: ArrayLike,
    tvp: str | Sequence[str] = "RW",
    *,
    bounds: tuple[float, float] = NVR_BOUNDS,
    fixed: dict[int, float] | None = None,
    a0: ArrayLike | None = None,
    P0: ArrayLike | float | None = None,
    burn: int | None = None,
    spacing: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Maximum-likelihood NVRs of the RW/IRW regression (CAPTAIN ``dlropt``; Young 2011, Ch. 4).

    Maximises the concentrated prediction-error-decomposition likelihood (L3) over log10 NVR,
    each bounded to ``bounds`` (default [-10, 2]).  One parameter: a coarse grid (one point per
    decade) followed by a bounded Brent search around the best grid point (the likelihood can be
    flat or have a local maximum near NVR = 0).  Several parameters: L-BFGS-B from the best of the
    per-parameter grid.

    Parameters
    ----------
    y, X, tvp, a0, P0, burn, spacing
        As in :func:`dlr`.
    bounds : (float, float)
        Bounds on log10 NVR.
    fixed : dict {index: nvr}, optional
        Parameters whose NVR is fixed (not optimised).

    Returns
    -------
    ndarray (k,)
        The NVRs (the bound ``10**bounds[0]`` stands for "constant").
    """
    y_, X_ = _prepare(y, X)
    k = X_.shape[1]
    tvps = _tvp_list(tvp, k)
    h = None if spacing is None else np.asarray(spacing, dtype=np.float64)
    fixed = dict(fixed or {})
    free = [i for i in range(k) if i not in fixed]
    lo, hi = float(bounds[0]), float(bounds[1])
    nvr = np.zeros(k)
    for i, val in fixed.items():
        nvr[i] = float(val)
    if not free:
        return nvr

    def negll(lognvr: NDArray) -> float:
        nv = nvr.copy()
        nv[free] = 10.0 ** np.asarray(lognvr)
        ll = _loglik_prepared(y_, X_, nv, tvps, a0, P0, burn, h)
        return -ll if np.isfinite(ll) else 1e300

    grid = np.arange(np.ceil(lo), np.floor(hi) + 1.0)
    if grid.size == 0 or grid[0] > lo:
        grid = np.concatenate([[lo], grid])
    if grid[-1] < hi:
        grid = np.concatenate([grid, [hi]])
    if len(free) == 1:
        vals = np.array([negll(np.array([g])) for g in grid])
        j = int(np.argmin(vals))
        a = grid[max(j - 1, 0)]
        b = grid[min(j + 1, grid.size - 1)]
        if b > a:
            r = optimize.minimize_scalar(lambda z: negll(np.array([z])), bounds=(a, b),
                                         method="bounded", options={"xatol": 1e-3})
            best = float(r.x) if r.fun <= vals[j] else float(grid[j])
        else:
            best = float(grid[j])
        nvr[free[0]] = 10.0**best
        return nvr
    # several free NVRs: common grid start, then L-BFGS-B
    vals = np.array([negll(np.full(len(free), g)) for g in grid])
    x0 = np.full(len(free), grid[int(np.argmin(vals))])
    r = optimize.minimize(negll, x0, method="L-BFGS-B", bounds=[(lo, hi)] * len(free))
    nvr[free] = 10.0 ** np.clip(r.x, lo, hi)
    return nvr
