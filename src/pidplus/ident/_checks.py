"""Checks an identified model must pass before it is written (Sections 2.3 and 3.3 of the paper).

* :func:`data_bounds` - the scheduling range seen in the estimation data (``SDPModel(bounds=)``).
* :func:`check_model` - over that range, on a grid of frozen models (Section 3.3, "frozen
  system"): poles inside the unit circle, a steady-state gain B(1)/A(1) of constant sign, no
  near pole-zero cancellation, no pole at z = 1 (an integrator, usually a DC level fitted
  without an offset).
* :func:`validate` - **the** validation figure of a model on a record (the one the search table,
  the "chose" line, the JSON summary, the figures and docs/ report): the free run from the first K
  measured outputs, K = the model's longest lag, scored over samples K..T-1 (Eq. V below).
* :func:`simulate_checked` - a second, labelled figure: the free run from an initial state fitted
  on the record's first samples (not reported as the validation figure).

Both report a run as *diverged* (RMS = inf) when it leaves any sensible range, never as a finite
RMS over the finite samples.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import optimize

from pidplus.ident._sdp import rt2
from pidplus.ident._sriv import cancel_tol, unit_tol

__all__ = ["check_model", "data_bounds", "simulate_checked", "validate", "Validation", "DIVERGE_FACTOR"]

#: a free run whose deviation from the data mean exceeds this many data ranges has diverged
DIVERGE_FACTOR = 100.0
#: |pole - zero| below this is a near pole-zero cancellation; |pole - 1| below it an integrator
#: (the fixed tolerances; with the record length given, check_model scales them with the sampling:
#: :func:`pidplus.ident._sriv.unit_tol`, :func:`pidplus.ident._sriv.cancel_tol`)
CANCEL_TOL = 1e-2


def data_bounds(u: NDArray[np.float64], y: NDArray[np.float64]) -> dict[str, tuple[float, float]]:
    """``{"y": (min, max), "u": (min, max)}`` over the finite samples of the estimation record."""
    out = {}
    for key, arr in (("y", y), ("u", u)):
        v = np.asarray(arr, float)
        v = v[np.isfinite(v)]
        out[key] = (float(v.min()), float(v.max()))
    return out


#: a hold of the input shorter than this many samples is not a steady level (settled_levels)
MIN_HOLD = 20
#: at most this many levels are kept (the longest holds first; the list is stored in the model file)
MAX_LEVELS = 40


def settled_levels(u: Any, y: Any, *, min_hold: int = MIN_HOLD, rel_tol: float = 0.02) -> list[float]:
    """Return the output levels at which the record settled under a held input (sorted, distinct).

    A hold is a run of at least ``min_hold`` samples of one input value; it settled when the mean of
    its last quarter differs from the mean of the quarter before by at most ``rel_tol`` times the
    record's output range.  The level is that last quarter's mean.  Levels within ``rel_tol`` of the
    range of a kept one are merged (the longer hold's kept), and at most :data:`MAX_LEVELS` are
    returned.  These are the equilibria the record pins (the static map there is measured; between
    them a fitted SDP model's local dynamics are interpolated): ``pidplus design`` judges a held
    gain's margin at them (docs/conventions.md, "Where the margin of a held gain is judged").
    A record without such holds (a PRBS, a ramp) gives [].
    """
    uu, yy = np.asarray(u, float).ravel(), np.asarray(y, float).ravel()
    if uu.size != yy.size or uu.size < min_hold:
        return []
    fin = np.isfinite(yy)
    if not fin.any():
        return []
    span = float(np.ptp(yy[fin]))
    if not span > 0.0:
        return []
    change = np.flatnonzero(np.diff(uu) != 0.0) + 1
    holds: list[tuple[int, float]] = []
    for seg in np.split(np.arange(uu.size), change):
        n = seg.size
        if n < min_hold or not np.isfinite(uu[seg[0]]):
            continue
        q = n // 4
        last, prev = yy[seg[n - q:]], yy[seg[n - 2 * q: n - q]]
        last, prev = last[np.isfinite(last)], prev[np.isfinite(prev)]
        if last.size == 0 or prev.size == 0:
            continue
        if abs(float(last.mean()) - float(prev.mean())) <= rel_tol * span:
            holds.append((n, float(last.mean())))
    kept: list[float] = []
    for _, lv in sorted(holds, key=lambda h: -h[0]):
        if len(kept) >= MAX_LEVELS:
            break
        if all(abs(lv - k) > rel_tol * span for k in kept):
            kept.append(lv)
    return sorted(kept)


def _signals(model: Any) -> set[str]:
    sig: set[str] = set()
    measured = [q for mi in getattr(model, "measured", ()) for q in mi.b]  # state-dependent v numerators too
    for p in (*model.a_params, *model.b_params, *measured):
        if not p.constant:
            if p.y_lags:
                sig.add("y")
            if p.u_lags:
                sig.add("u")
    return sig


def check_model(model: Any, bounds: dict[str, tuple[float, float]], grid: int = 11,
                n_obs: int | None = None) -> dict[str, Any]:
    """Frozen-model checks over the scheduling range (a grid of ``grid`` points per signal).

    ``n_obs`` (the estimation record's length in samples) scales the integrator and cancellation
    tolerances with the sampling (a pole is judged by its continuous-time constant against the
    record length, :func:`pidplus.ident._sriv.unit_tol` / :func:`~pidplus.ident._sriv.cancel_tol`);
    without it the fixed :data:`CANCEL_TOL` applies.

    Returns
    -------
    dict
        ``ok`` (bool: stable, constant gain sign, no cancellation, no integrator), ``stable``,
        ``max_pole`` (largest pole modulus), ``gain_min``/``gain_max``, ``gain_sign_constant``,
        ``cancellation``, ``integrator`` and ``warnings`` (one line each, naming where).
    """
    sig = sorted(_signals(model))
    axes = [np.linspace(bounds[s][0], bounds[s][1], grid) for s in sig]
    points = [dict(zip(sig, map(float, pt), strict=True)) for pt in itertools.product(*axes)] or [{}]
    warnings: list[str] = []
    max_pole, gains, worst_cancel, near_one = 0.0, [], math.inf, math.inf
    worst_dist = math.inf
    utol = unit_tol(n_obs) if n_obs else CANCEL_TOL
    where_unstable = where_cancel = None
    d = model.delay
    miso = bool(getattr(model, "inputs", ()))
    for op in points:
        a, b = model.frozen(**op)
        poles = np.roots(np.r_[1.0, a])
        bb = np.trim_zeros(np.asarray(b[d - 1 :], float), "b")
        zeros = np.roots(bb) if bb.size > 1 and bb[0] != 0 else np.zeros(0)
        if miso and poles.size and zeros.size:
            # a common denominator (Eq. 3'): a pole is cancelled only by zeros of every numerator
            from pidplus.ident._sriv import _cancellation_miso

            hit = _cancellation_miso(np.r_[1.0, a], [b, *model.frozen_inputs(**op).values()], n_obs)
            zeros = np.zeros(0) if hit is None else np.array([hit[1]])
            poles_c = np.array([hit[0]]) if hit is not None else poles
        else:
            poles_c = poles
        pm = float(np.max(np.abs(poles))) if poles.size else 0.0
        if pm > max_pole:
            max_pole = pm
            where_unstable = op
        if poles.size:
            near_one = min(near_one, float(np.min(np.abs(poles - 1.0))) / utol)
        if poles_c.size and zeros.size:
            tol = np.array([cancel_tol(p, n_obs) if n_obs else CANCEL_TOL for p in poles_c])
            rel = np.abs(poles_c[:, None] - zeros[None, :]) / tol[:, None]
            i = int(np.argmin(rel))
            if rel.flat[i] < worst_cancel:
                worst_cancel, where_cancel = float(rel.flat[i]), op
                worst_dist = float(np.abs(poles_c[:, None] - zeros[None, :]).flat[i])
        den = 1.0 + float(np.sum(a))
        gains.append(float(np.sum(b)) / den if den != 0.0 else math.inf)
    g = np.asarray(gains)
    finite = g[np.isfinite(g)]
    gmin = float(finite.min()) if finite.size else math.nan
    gmax = float(finite.max()) if finite.size else math.nan
    sign_ok = bool(finite.size == g.size and (gmin > 0 or gmax < 0))

    def at(op: dict | None) -> str:
        return ", ".join(f"{k} = {v:.4g}" for k, v in (op or {}).items()) or "every operating point"

    stable = max_pole < 1.0
    if not stable:
        warnings.append(f"unstable frozen model: pole modulus {max_pole:.4g} >= 1 at {at(where_unstable)}")
    if not sign_ok:
        i0 = int(np.argmin(g)) if finite.size else 0
        warnings.append(
            f"the steady-state gain changes sign over the data range ({gmin:.4g} .. {gmax:.4g}; "
            f"{gains[i0]:.4g} at {at(points[i0])}): a controller would act the wrong way there"
        )
    cancel = worst_cancel < 1.0
    if cancel:
        warnings.append(f"near pole-zero cancellation (distance {worst_dist:.2g}) at {at(where_cancel)}")
    integrator = near_one < 1.0
    if integrator:
        has_offset = not (model.offset.constant and model.offset.value == 0.0)
        warnings.append(
            "a pole at z = 1 (an integrator)"
            + (
                ""
                if has_offset
                else ": with a DC level in the data this usually means a missing "
                "offset; use --offset on (offset=True)"
            )
        )
    return {
        "ok": bool(stable and sign_ok and not cancel and not integrator),
        "stable": bool(stable),
        "max_pole": max_pole,
        "gain_min": gmin,
        "gain_max": gmax,
        "gain_sign_constant": sign_ok,
        "cancellation": bool(cancel),
        "integrator": bool(integrator),
        "grid": {s: [bounds[s][0], bounds[s][1], grid] for s in sig},
        "warnings": warnings,
    }


def _diverged(ys: NDArray, y: NDArray) -> bool:
    fin = y[np.isfinite(y)]
    span = float(np.ptp(fin)) if fin.size else 1.0
    centre = float(np.mean(fin)) if fin.size else 0.0
    span = span if span > 0 else max(abs(centre), 1.0)
    with np.errstate(invalid="ignore"):
        return bool(not np.all(np.isfinite(ys)) or np.max(np.abs(ys - centre)) > DIVERGE_FACTOR * span)


def simulate_checked(model: Any, u: NDArray, y: NDArray, n_init: int | None = None) -> dict[str, Any]:
    """Free-run simulation of ``model`` on ``(u, y)`` from an estimated initial state.

    The L = max(lags) initial outputs are estimated by least squares on the simulation error of
    the first ``n_init`` samples (default ``min(T, 10 L + 50)``), starting from the measured
    ones, so the figure does not hinge on a few noisy start values.  A run that is non-finite or
    strays more than :data:`DIVERGE_FACTOR` data ranges from the data mean is *diverged*.

    Returns
    -------
    dict
        ``y_sim``, ``y0`` (the initial outputs used), ``rms`` (inf when diverged), ``rt2``
        (Young's R_T^2 of :func:`pidplus.ident._sdp.rt2`; -inf when diverged), ``diverged``.
    """
    u = np.asarray(u, float)
    y = np.asarray(y, float)
    L = max(model.lags[0], 1)
    T = y.size
    W = min(T, n_init or 10 * L + 50)

    def run(y0: NDArray, uu: NDArray) -> NDArray:
        with np.errstate(all="ignore"):
            return model.simulate(uu, y0=y0)

    y0 = y[:L].copy()
    if np.all(np.isfinite(y0)) and W > 2 * L:
        ok = np.isfinite(y[:W])

        def resid(x: NDArray) -> NDArray:
            e = (run(x, u[:W]) - y[:W])[ok]
            return np.where(np.isfinite(e), e, 1e12)

        try:
            sol = optimize.least_squares(resid, y0, method="lm", max_nfev=50 * (L + 1))
            if np.all(np.isfinite(sol.x)) and sol.cost <= 0.5 * float(resid(y0) @ resid(y0)):
                y0 = sol.x
        except (ValueError, np.linalg.LinAlgError):  # pragma: no cover - defensive
            pass
    ys = run(y0, u)
    diverged = _diverged(ys, y)
    e = (y - ys)[L:]
    ok = np.isfinite(y[L:])
    if diverged:
        rms, r2 = math.inf, -math.inf
    else:
        rms = float(np.sqrt(np.mean(e[ok] ** 2)))
        r2 = rt2(y[L:], ys[L:])
    return {"y_sim": ys, "y0": np.asarray(y0, float), "rms": rms, "rt2": r2, "diverged": diverged}


@dataclass(frozen=True)
class Validation:
    """Result of :func:`validate`: the one validation figure of a model on a record.

    Attributes
    ----------
    rms : float
        RMS of the free-run error over samples K..T-1 (finite samples of y); ``inf`` if diverged.
    rt2 : float
        Young's R_T^2 = 1 - var(e) / var(y) over the same samples; ``-inf`` if diverged.
    K : int
        Initial condition length: the model's longest lag max(ly, lu) (at least 1); the run starts
        from the measured y_0..y_(K-1) and every input it reads is measured.
    n : int
        Number of samples scored (finite y over K..T-1).
    diverged : bool
        The run is non-finite or strays beyond :data:`DIVERGE_FACTOR` data ranges of the mean.
    y_sim : ndarray
        The free-run output (``y_sim[:K] = y[:K]``).
    """

    rms: float
    rt2: float
    K: int
    n: int
    diverged: bool
    y_sim: NDArray[np.float64] = field(repr=False)

    def summary(self) -> str:
        """One line: ``free-run RMS ..., R_T^2 ... over samples K..T-1 (from the first K outputs)``."""
        if self.diverged:
            return f"free run diverged (from the first {self.K} measured outputs)"
        return (f"free-run RMS {self.rms:.6g}, R_T^2 {self.rt2:.4f} over {self.n} samples "
                f"(k = {self.K}..{self.y_sim.size - 1}, from the first {self.K} measured outputs)")

    def as_dict(self) -> dict[str, Any]:
        """``rms``, ``rt2``, ``K``, ``n``, ``diverged`` (plain Python values, for JSON)."""
        return {"rms": self.rms, "rt2": self.rt2, "K": self.K, "n": self.n, "diverged": self.diverged}


def validate(model: Any, u: Any, y: Any, v: Any = None) -> Validation:
    """Return the validation figure of ``model`` on the record ``(u, y)`` (one definition for all).

    With K = max(ly, lu) the model's longest lag (:attr:`SDPModel.lags`, at least 1), the free run

        y_sim = model.simulate(u, y0=y[:K])                                              (V.1)

    starts from the first K measured outputs, reads only measured inputs, and is scored over
    samples K..T-1 where y is finite:

        rms  = sqrt(mean_k (y_k - y_sim,k)^2),   R_T^2 = 1 - var(y - y_sim) / var(y)      (V.2)

    So ``np.sqrt(np.mean((y[K:] - model.simulate(u, y0=y[:K])[K:]) ** 2))`` reproduces ``rms``
    exactly (the same arithmetic).  A run that is non-finite or strays more than
    :data:`DIVERGE_FACTOR` data ranges from the data mean is *diverged* (``rms = inf``).

    Parameters
    ----------
    model : SDPModel or SRIVResult
        Anything with ``simulate(u, y0=)`` and ``lags``; an object with ``to_model()`` (an
        :class:`~pidplus.ident.SRIVResult`) is converted first, so linear and SDP models are scored
        by the same simulation.
    u, y : array_like, 1-D
        The record (u must be finite; y may hold NaN after its first K samples).
    v : mapping, optional
        The measured inputs of a MISO model (name -> record like u); K then also covers their
        histories (:attr:`SDPModel.input_lags`).

    Returns
    -------
    Validation
    """
    if not hasattr(model, "lags") and hasattr(model, "to_model"):
        model = model.to_model()
    ua = np.asarray(u, dtype=float).ravel()
    ya = np.asarray(y, dtype=float).ravel()
    if ua.shape != ya.shape:
        raise ValueError(f"u and y have different lengths ({ua.size} and {ya.size})")
    K = max(int(max(model.lags)), 1)
    if v is not None:
        K = max(K, *getattr(model, "input_lags", {}).values())
    if ya.size <= K + 1:
        raise ValueError(f"the record has {ya.size} samples; validation needs more than K + 1 = {K + 1}")
    with np.errstate(all="ignore"):
        try:
            if v is None:
                ys = np.asarray(model.simulate(ua, y0=ya[:K]), dtype=float)
            else:
                ys = np.asarray(model.simulate(ua, y0=ya[:K], v=v), dtype=float)
        except OverflowError:
            ys = np.full(ya.size, np.inf)
    e = ya[K:] - ys[K:]
    ok = np.isfinite(ya[K:])
    n = int(ok.sum())
    diverged = _diverged(ys, ya)
    if diverged:
        return Validation(math.inf, -math.inf, K, n, True, ys)
    rms = float(np.sqrt(np.mean(e[ok] ** 2)))
    return Validation(rms, rt2(ya[K:], ys[K:]), K, n, False, ys)
