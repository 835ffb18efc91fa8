"""The gain schedule of an SDP-PID+ design: which gain the controller uses at each sample.

Design (this module, the control layer) is kept apart from the runtime (``pidplus.runtime``): a
:class:`GainSchedule` is built once from a model and a design specification and answers one
question per sample, ``gain(theta, P) -> (k, P)``, for the parameters theta = [a_1..a_n,
b_1..b_M] at chi_(k+1) (Eqs. 30, 38, 43).  The controllers (scalar and batch) only evaluate the
model's parameters, ask the schedule for the gain and run the law.

``F`` and ``g`` are affine in theta (Eqs. 9-13).  The schedule keeps that decomposition only for
the *varying* parameters, ``F = F_c + sum_(p varying) theta_p F_p`` with the constant ones folded
into ``F_c``: memory is O((1 + n_varying) N^2), not O((n + M) N^2) (a delay of 1000 samples used to
allocate 8 GB here).  For a frozen-P LQ design with a constant input vector the gain itself is
affine in theta, ``k = c0 + sum_p theta_p c_p`` (the fast path of Eq. 30).

A model with measured inputs (MISO, ``model.measured``) extends theta by each input's coefficients
``c_1..c_Mv`` (leading zeros for its delay) and the NMSS by their nilpotent lag states
``<name>[k]..`` (:func:`pidplus.control.mimo_nmss`, ``docs/conventions.md`` "Measured inputs"):
their gains are the feedforward.  Without measured inputs nothing changes.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from pidplus.control._controllability import DEFAULT_TOL, controllable
from pidplus.control._lq import lq, lq_gain, riccati_step, weight_matrix
from pidplus.control._nmss import mimo_nmss, nmss, resolve_form, state_names
from pidplus.control._place import place
from pidplus.control._specs import LQ, Poles, WeightSchedule
from pidplus.errors import DesignError
from pidplus.model._model import Param

__all__ = ["GainSchedule", "KINDS", "K_MAX", "MarginSchedule", "margin_schedule"]

#: the kinds of schedule: a fixed gain; a gain affine in the varying parameters (frozen-P LQ, Eq. 30,
#: g constant); Eq. (30) with g varying; the per-sample Riccati recursion (Eq. 28); per-sample pole
#: placement (Eqs. 32-35); the LQ design of the frozen F_k, g_k at every sample with the input weight
#: scheduled with a measured signal (``margin``: Eq. M3, :func:`margin_schedule`).
KINDS = ("fixed", "affine", "lq", "riccati", "place", "margin")

#: Default bound on |k_i|: a larger gain is treated like lost controllability (held, counted) at a
#: sample and refused with DesignError at design time.  Gains that large come from a numerator that
#: vanishes relative to the rest of the model (b = 1e-300 gives k ~ 1e299); no actuator can follow them.
K_MAX = 1e12


class GainSchedule:
    """How the state-feedback gain of one model and design is computed at each sample.

    Parameters
    ----------
    model : SDPModel
        The design model (Eq. 4); its parameters are read only through the public ``Param`` objects.
    design : LQ or Poles
        The design specification.
    form : {"pid+", "pi+"}, optional
        NMSS form for n = 1 (Table 1).
    k_max : float
        Largest admissible |k_i| (see :data:`K_MAX`).
    tol : float
        Relative tolerance of the controllability test (also: |b| at a sample below ``tol`` times
        |b| at the design point counts as a vanished numerator).

    Attributes
    ----------
    kind : str
        One of :data:`KINDS`.
    states : tuple of str
        NMSS state names (Eq. 8).
    varying : tuple of (int, Param)
        The signal-dependent parameters with their positions in theta (as ``GainPlan`` had them).
    parameters : tuple of Param
        The same parameters alone, in the order of ``var_idx``.
    theta0 : ndarray
        theta with the constant parameters filled in (zeros at the varying positions).
    k_design : ndarray or None
        The gain at the design point (``None`` for per-sample pole placement without a frozen point).
    P, Q, R : ndarray, ndarray, float
        LQ designs only: the frozen Riccati solution (Eq. 29) and the weights.
    c0, C : ndarray
        ``affine`` kind only: ``k = c0 + values @ C``.
    interval : (float, float) or None
        ``affine`` kind with one varying parameter: the values v with every ``|c0 + v C[0]| <=
        k_max`` (the controllers' one-comparison admissibility test).
    Fc, gc : ndarray
        F and g (Eq. 7) with the constant parameters folded in (zeros at the varying positions).
    Fv, gv : ndarray
        d F / d theta_p and d g / d theta_p of the varying parameters (``varying`` order), so
        ``F = Fc + sum_q values[q] Fv[q]`` (:meth:`matrices`).
    var_idx : ndarray of int
        Positions of the varying parameters in theta (the order of ``parameters``).
    check_each : bool
        Whether controllability can change from sample to sample (tested per sample then).
    b_ref : float or None
        max |b| at the design point (the vanishing-numerator test of :meth:`is_controllable`).
    poles : ndarray
        Pole-placement designs only: the requested closed-loop poles.
    weights : WeightSchedule or None
        ``margin`` kind only: R(s) of Eq. (M3); ``signal`` is its scheduling signal as a ``Param``
        (evaluated on the controller's histories like the model's parameters, :meth:`signal_value`).
    n, nb, N, form, k_max, tol, design, model
        The model orders, the number of states, the NMSS form and the construction arguments.

    These attributes are read-only by contract (the code generators of ``pidplus.codegen`` embed
    them); the schedule is immutable after construction.
    """

    def __init__(
        self, model: Any, design: LQ | Poles, form: str | None = None, *, k_max: float = K_MAX,
        tol: float = DEFAULT_TOL,
    ) -> None:
        if not isinstance(design, (LQ, Poles)):
            raise TypeError(f"design must be pidplus.LQ(...) or pidplus.Poles(...), got {design!r}")
        if not (k_max > 0):
            raise ValueError(f"k_max must be positive, got {k_max}")
        self.model, self.design, self.k_max, self.tol = model, design, float(k_max), float(tol)
        n, nb = int(model.n), int(model.nb)
        self.n, self.nb = n, nb
        self.form = resolve_form(n, form)
        measured = tuple(getattr(model, "measured", ()) or ())
        #: measured inputs: names and their coefficient lengths Mv_r = delay + m - 1 (theta's tail)
        self.inputs: tuple[str, ...] = tuple(mi.name for mi in measured)
        self.nv: tuple[int, ...] = tuple(int(mi.nb) for mi in measured)
        if self.nv:
            self.states = mimo_nmss([np.zeros(n)], [[np.zeros(nb)]], [[np.zeros(k) for k in self.nv]],
                                    form=self.form, measured=self.inputs).states
        else:
            self.states = state_names(n, nb, self.form)
        self.N = len(self.states)
        #: states before the measured inputs' lag states (all of them without measured inputs)
        self.n_feedback = self.N - sum(self.nv)
        npar = n + nb + sum(self.nv)
        self.theta0 = np.zeros(npar)
        v_off = {name: n + nb + sum(self.nv[:r]) for r, name in enumerate(self.inputs)}
        varying: list[tuple[int, Any]] = []
        for name, par in model.params.items():
            if name == "offset":
                continue
            if "." in name:  # "<input>.b<j>": c_j of a measured input
                base, _, bj = name.rpartition(".")
                idx = v_off[base] + int(bj[1:]) - 1
            else:
                idx = int(name[1:]) - 1 + (n if name[0] == "b" else 0)
            if par.constant:
                self.theta0[idx] = par.value
            else:
                varying.append((idx, par))
        self.varying = tuple(varying)  # (position in theta, Param), as GainPlan had it
        self.parameters = tuple(par for _, par in varying)
        self.var_idx = np.array([i for i, _ in varying], dtype=int)
        self.names = tuple(par.name for par in self.parameters)
        self.Fc, self.gc = self._fg(self.theta0)  # F, g with the constant parameters folded in
        zF, zg = self._fg(np.zeros(npar))
        self.Fv = np.empty((len(varying), self.N, self.N))  # only the varying parameters: O(N^2) each
        self.gv = np.empty((len(varying), self.N))
        for q, (idx, _) in enumerate(varying):
            th = np.zeros(npar)
            th[idx] = 1.0
            F1, g1 = self._fg(th)
            self.Fv[q], self.gv[q] = F1 - zF, g1 - zg
        self.b_varies = any(n <= i < n + nb for i, _ in varying)
        self.g_varies = any(i == n for i, _ in varying)  # only b_1 enters g
        # controllability can change from sample to sample only if B varies, or A with m >= 2 (the
        # measured inputs' coefficients never change it)
        m = nb - int(model.delay) + 1
        self.check_each = self.b_varies or (m >= 2 and any(i < n + nb for i, _ in varying))
        self.b_ref: float | None = None
        self.k_design: NDArray[np.float64] | None = None
        self.interval: tuple[float, float] | None = None
        self.weights: WeightSchedule | None = None
        self.signal: Param | None = None
        self.kind = self._build()

    def _fg(self, theta: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """F and g of the NMSS at theta (Eq. 7; with the measured inputs' states if any)."""
        n, nb = self.n, self.nb
        if not self.nv:
            s = nmss(theta[:n], theta[n : n + nb], self.form)
            return s.F, s.g
        V, o = [], n + nb
        for k in self.nv:
            V.append(theta[o : o + k])
            o += k
        m = mimo_nmss([theta[:n]], [[theta[n : n + nb]]], [V], form=self.form, measured=self.inputs)
        return m.F, np.ascontiguousarray(m.G[:, 0])

    def _weights(self, Q: Any) -> NDArray[np.float64]:
        """Return Q of Eq. (27) for this NMSS.

        With measured inputs Q may also be given for the feedback states only (scalar, N_x diagonal
        or N_x x N_x): the measured inputs' states weigh 0 then; in a mapping they weigh 0 unless
        named (their weight does not change the gains).
        """
        if not self.nv:
            return weight_matrix(Q, self.states, self.N)
        Nx, N = self.n_feedback, self.N
        if isinstance(Q, Mapping):
            Qm = weight_matrix(Q, self.states, N)
            for t in range(Nx, N):
                if self.states[t] not in Q:
                    Qm[t, t] = 0.0
            return Qm
        Qa = np.asarray(Q, dtype=float)
        if Qa.ndim == 0 or (Qa.ndim >= 1 and Qa.shape[0] == Nx):
            Qx = weight_matrix(Qa, self.states[:Nx], Nx)
            Qm = np.zeros((N, N))
            Qm[:Nx, :Nx] = Qx
            return Qm
        return weight_matrix(Qa, self.states, N)

    # -- parameters -----------------------------------------------------------------------------
    def theta(self, values: Any) -> NDArray[np.float64]:
        """Return the full theta from the values of the varying parameters (in ``varying`` order)."""
        th = self.theta0.copy()
        if self.varying:
            th[self.var_idx] = values
        return th

    def ab(self, theta: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Split theta into a = [a_1..a_n] and b = [b_1..b_M] (the measured inputs' tail left out)."""
        return theta[: self.n], theta[self.n : self.n + self.nb]

    def matrices(self, theta: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """F(theta), g(theta) of Eq. (7)."""
        v = theta[self.var_idx]
        if not v.size:
            return self.Fc, self.gc
        return self.Fc + np.tensordot(v, self.Fv, axes=1), self.gc + v @ self.gv

    def _frozen_theta(self, frozen: Mapping[str, float] | None, what: str) -> NDArray[np.float64]:
        if frozen is None:
            if self.varying:
                yb = (getattr(self.model, "bounds", None) or {}).get("y")
                lvl = f"{0.5 * (yb[0] + yb[1]):.6g}" if yb is not None else "<level>"
                raise DesignError(
                    f"{what} needs an operating point for this state-dependent model: pass --frozen y={lvl} "
                    f"to pidplus design (in Python {what}(frozen={{'y': {lvl}}}))"
                    + (", the middle of its identified range" if yb is not None else "")
                )
            return self.theta0.copy()
        a, b = self.model.frozen(**dict(frozen))
        parts = [np.asarray(a, float), np.asarray(b, float)]
        if self.nv:
            fv = self.model.frozen_inputs(**dict(frozen))
            parts += [np.asarray(fv[name], float) for name in self.inputs]
        return np.concatenate(parts)

    def _check_design_gain(self, k: NDArray[np.float64], where: str) -> NDArray[np.float64]:
        k = np.asarray(k, dtype=float)
        if not np.all(np.isfinite(k)):
            raise DesignError(f"the design gain at {where} is not finite: k = {k.tolist()}")
        big = np.flatnonzero(np.abs(k) > self.k_max)
        if big.size:
            i = int(big[0])
            raise DesignError(
                f"gain k[{self.states[i]}] = {k[i]:.3g} at {where} exceeds k_max = {self.k_max:g}: the "
                "numerator b is (relatively) vanishing, treated like lost controllability; check b "
                "or raise k_max"
            )
        return k

    # -- construction ---------------------------------------------------------------------------
    def _build(self) -> str:
        d = self.design
        if isinstance(d, LQ):
            self.Q = self._weights(d.Q)
            self.R = float(d.R)  # validated by LQ itself (the only R check)
            th = self._frozen_theta(d.frozen, "LQ")
            where = f"the frozen point {dict(d.frozen or {})}"
            if d.R_schedule is not None:
                self.weights = d.R_schedule
                self.signal = Param("R_schedule", d.R_schedule.signal)
                self.R = d.R_schedule.value(self._frozen_signal(d.frozen, d.R_schedule))
            self._check_controllable_at(th, where)
            F, g = self.matrices(th)
            try:
                with np.errstate(all="ignore"), warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    res = lq(F, g, self.Q, self.R)
            except ValueError as exc:
                raise DesignError(
                    f"no LQ gain at {where} (b = {self.ab(th)[1].tolist()}): {exc}; a numerator that "
                    "vanishes relative to the model is treated like lost controllability"
                ) from None
            rho = float(np.max(np.abs(res.E)))
            if not rho < 1.0 - self.tol:  # a pole on the unit circle: numerically uncontrollable
                raise DesignError(
                    f"the LQ design at {where} is not stabilising: max |eig(F - g k)| = {rho!r} >= 1 - "
                    f"{self.tol:g} (b = {self.ab(th)[1].tolist()} vanishes relative to the model: treated "
                    "like lost controllability)"
                )
            self.P = res.P
            self.k_design = self._check_design_gain(res.K, where)
            if not d.scheduled or not self.varying:
                return "fixed"
            if self.weights is not None:
                return "margin"
            if d.per_sample:
                return "riccati"
            if not self.g_varies:  # k = (w'F)/s with w = P g, s = g'Pg + R constant
                w = self.P @ self.gc
                s = float(self.gc @ w + self.R)
                self.c0 = (w @ self.Fc) / s
                self.C = np.array([(w @ self.Fv[q]) / s for q in range(len(self.varying))])
                if len(self.varying) == 1:
                    self.interval = self._admissible_interval(self.c0, self.C[0])
                return "affine"
            return "lq"
        if self.nv:
            raise DesignError(
                f"pole placement does not design feedforward from the measured inputs {list(self.inputs)} "
                "(their lag states keep their zero eigenvalues); use an LQ design, which gives the "
                "feedforward gains"
            )
        poles = np.asarray(d.poles, dtype=complex)
        if poles.size != self.N:
            raise DesignError(
                f"need {self.N} poles for the NMSS states {list(self.states)}, got {poles.size}"
            )
        self.poles = poles
        if d.frozen is not None or not self.varying:
            th = self._frozen_theta(d.frozen, "Poles")
            where = f"the frozen point {dict(d.frozen or {})}"
            self._check_controllable_at(th, where)
            self.k_design = self._check_design_gain(place(*self.ab(th), poles, self.form), where)
            return "fixed"
        return "place"

    def _frozen_signal(self, frozen: Mapping[str, float] | None, ws: WeightSchedule) -> float:
        """Return the scheduling signal's value at the design point (``frozen``: ``{"y": 7}`` or by lag)."""
        fz = dict(frozen or {})
        for key in (ws.signal, ws.which):
            if key in fz:
                return float(fz[key])
        if len(ws.R) == 1:
            return ws.knots[0]
        raise DesignError(
            f"the margin-scheduled weight reads {ws.signal}, but the design point {fz or 'None'} does not "
            f"fix it: pass frozen={{'{ws.which}': <level>}} (pidplus design --frozen {ws.which}=<level>)"
        )

    def signal_value(self, Y: Any, U: Any) -> Any:
        """Return the ``margin`` kind's scheduling signal at chi_(k+1) from the controller's histories."""
        assert self.signal is not None
        return self.signal(Y, U)

    def _check_controllable_at(self, th: NDArray[np.float64], where: str) -> None:
        a, b = self.ab(th)
        with np.errstate(all="ignore"):
            ok = controllable(a, b, form=self.form, tol=self.tol)
        if not ok:
            raise DesignError(f"the NMSS is not controllable at {where} (a = {a.tolist()}, b = {b.tolist()})")
        self.b_ref = float(np.max(np.abs(b)))

    def _admissible_interval(self, c0: NDArray[np.float64], c1: NDArray[np.float64]) -> tuple[float, float]:
        """Return the interval of v (single varying parameter) with |c0 + v c1| <= k_max for all gains."""
        lo, hi = -math.inf, math.inf
        for a, c in zip(c0.tolist(), c1.tolist(), strict=True):
            if c == 0.0:
                continue
            v1, v2 = (-self.k_max - a) / c, (self.k_max - a) / c
            lo, hi = max(lo, min(v1, v2)), min(hi, max(v1, v2))
        return lo, hi

    # -- one sample -----------------------------------------------------------------------------
    def is_controllable(self, theta: NDArray[np.float64]) -> bool:
        """Whether the NMSS at theta is usable: finite, and controllable where that can change.

        The test is relative (Sylvester matrix with tolerance ``tol``, see
        :func:`pidplus.control.controllable`), and the numerator must not have shrunk below ``tol``
        times its size at the design point (for m = 1 the Sylvester test alone is scale-free).
        """
        if not np.all(np.isfinite(theta)):
            return False
        if not self.check_each:
            return True
        a, b = self.ab(theta)
        if self.b_ref is not None and not float(np.max(np.abs(b))) > self.tol * self.b_ref:
            return False
        return controllable(a, b, form=self.form, tol=self.tol)

    def admissible(self, k: Any) -> bool:
        """Tell whether every gain is finite and |k_i| <= ``k_max``."""
        m = max(map(abs, k)) if len(k) else 0.0
        return m <= self.k_max  # False for NaN

    def gain(
        self, theta: NDArray[np.float64], P: NDArray[np.float64] | None = None, s: float | None = None,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
        """Gain vector for the full parameter vector theta at chi_(k+1); returns ``(k, P_new)``.

        ``P`` is the warm start of the per-sample Riccati recursion (``riccati`` kind; passed through
        unchanged by the other kinds).  ``s``: the ``margin`` kind's scheduling signal at chi_(k+1)
        (:meth:`signal_value`; needed by that kind only).  No admissibility test here: see
        :meth:`is_controllable` and :meth:`admissible`.
        """
        kind = self.kind
        if kind == "margin":
            if s is None:
                raise ValueError(f"the margin-scheduled gain needs its signal {self.signal.source!r} (s=...)"
                                 if self.signal is not None else "the margin-scheduled gain needs s=")
            F, g = self.matrices(theta)
            assert self.weights is not None
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = lq(F, g, self.Q, self.weights.value(float(s)))  # Eqs. 29-30 with R(s) of Eq. M3
            return res.K, res.P
        if kind == "fixed":
            return self.k_design, P  # type: ignore[return-value]
        if kind == "affine":
            return self.c0 + theta[self.var_idx] @ self.C, P
        F, g = self.matrices(theta)
        if kind == "lq":
            return lq_gain(self.P, F, g, self.R), P
        if kind == "riccati":
            d = self.design
            P = self.P if P is None else P
            for _ in range(d.max_iter):  # type: ignore[union-attr]
                Pn, _k = riccati_step(P, F, g, self.Q, self.R)
                done = np.max(np.abs(Pn - P)) <= d.tol * max(1.0, np.max(np.abs(Pn)))  # type: ignore[union-attr]
                P = Pn
                if done:
                    break
            return lq_gain(P, F, g, self.R), P
        return place(*self.ab(theta), self.poles, self.form, check=False), P

    @property
    def k_frozen(self) -> NDArray[np.float64] | None:
        """Compatibility name of :attr:`k_design` (``GainPlan.k_frozen``)."""
        return self.k_design

    def __repr__(self) -> str:
        return (f"GainSchedule(kind={self.kind!r}, states={list(self.states)}, "
                f"varying={list(self.names)}, design={self.design!r})")


# -- the margin-scheduled design (issue 26) -------------------------------------------------------
#: the search range of the input weight, relative to the R given (decades below, above)
R_DECADES = (-6.0, 8.0)
#: relative tolerance on Ms at each frozen point (the bisection stops inside it)
MS_RTOL = 1e-4


class MarginSchedule(NamedTuple):
    """Result of :func:`margin_schedule` (plain arrays, sorted by the scheduling signal)."""

    signal: str | None
    """The scheduling signal (``"y[k-1]"``...), None for one weight (no state dependence, or held)."""
    knots: NDArray[np.float64]
    """The frozen points' levels of the signal (their outputs, or inputs)."""
    R: NDArray[np.float64]
    """The input weight at each knot (Eq. M2)."""
    ms: NDArray[np.float64]
    """Ms reached at each frozen point (of the held gain's loop when ``held``)."""
    met: NDArray[np.bool_]
    """Whether Ms <= the target there (False: the least Ms over the weights searched)."""
    points: NDArray[np.float64]
    """The frozen points (u, y), shape (n, 2), in the order of ``knots``."""

    def weights(self, max_ms: float | None = None) -> WeightSchedule | None:
        """Return the :class:`WeightSchedule` of :class:`LQ` (None for one weight)."""
        if self.signal is None or self.knots.size < 2:
            return None
        return WeightSchedule(self.signal, tuple(self.knots.tolist()), tuple(self.R.tolist()), max_ms)

    def r_at(self, s: float) -> float:
        """R at the level ``s`` of the signal (Eq. M3; the one weight when there is no schedule)."""
        ws = self.weights()
        return float(self.R[0]) if ws is None else ws.value(s)


def _loop_ms(F: NDArray[np.float64], g: NDArray[np.float64], k: NDArray[np.float64]) -> float:
    """Ms of the frozen loop u = -k x (inf when the closed loop is not stable)."""
    from pidplus.control._margins import loop_ss, sensitivity_peak

    with np.errstate(all="ignore"):
        if not float(np.max(np.abs(np.linalg.eigvals(F - np.outer(g, k))))) < 1.0:
            return math.inf
        return sensitivity_peak(loop_ss(F, g, k))


def _bisect_weight(ms_of: Any, target: float, lo: float, hi: float, rtol: float) -> tuple[float, float, bool]:
    """Return (log10 R, Ms, met): the fastest weight on the grid of [lo, hi] with Ms <= target, refined.

    ``ms_of(log10 R)`` is Ms at that weight (inf when unstable).  The grid (decades from the
    fastest, small R, upwards) finds the first weight that meets the target; bisection between it
    and the grid point before it puts Ms at the target within ``rtol`` (Eq. M2).  A target met at
    the fastest weight is not binding (that weight is returned); one met nowhere returns the fastest
    weight within 1 % of the least Ms.
    """
    grid = np.arange(lo, hi + 1e-9, 1.0)
    vals = [ms_of(float(x)) for x in grid]
    if vals[0] <= target:
        return float(grid[0]), vals[0], True
    ok = [i for i, v in enumerate(vals) if v <= target]
    if not ok:  # the fastest weight within 1 % of the least Ms (not the slowest of a flat tail)
        best = float(np.min(vals))
        i = next(j for j, v in enumerate(vals) if v <= 1.01 * best)
        return float(grid[i]), vals[i], False
    a, b = float(grid[ok[0] - 1]), float(grid[ok[0]])  # Ms(a) > target >= Ms(b)
    mb = vals[ok[0]]
    for _ in range(60):
        if abs(mb - target) <= rtol * target or b - a < 1e-12:
            break
        m = 0.5 * (a + b)
        mm = ms_of(m)
        if mm <= target:
            b, mb = m, mm
        else:
            a = m
    return b, mb, True


def margin_schedule(
    model: Any, max_ms: float, points: Any, *, Q: Any = 1.0, R: float = 1.0, form: str | None = None,
    held: Mapping[str, float] | None = None, loops: Any = None, rtol: float = MS_RTOL,
) -> MarginSchedule:
    """Set the LQ input weight at each frozen point so that the loop's Ms there meets ``max_ms``.

    At each frozen point (u_i, y_i) of the design model (e.g. :func:`pidplus.control.frozen_points`:
    the operating point and equilibria across the range) the NMSS F_i, g_i (Eq. 7) is frozen and
    the weight r_i of the LQ design (Q, r) (Eqs. 26-30, u = -k_i(r) x) is chosen by bisection in
    log r such that

        Ms_i(r_i) = max_w |1 / (1 + k_i(r_i) (e^(jw) I - F_i)^(-1) g_i)| = max_ms        (M2)

    the smallest such r (the fastest loop with that margin), or the smallest r of the search when
    the target is not binding there, or, when no r meets it (``met`` False), the smallest r whose
    Ms is within 1 % of the least Ms of the scan.
    Between the points the weight is interpolated in the scheduling signal s (the signal the
    model's parameters read, ``y[k-1]`` for y-dependent parameters),

        log R(s) = interp(s; s_i, log r_i),  held at the end values outside the knots     (M3)

    so the gain at each sample is the LQ design of the frozen F_k, g_k with R(s_k) (the ``margin``
    kind of :class:`GainSchedule`, ``LQ(R_schedule=...)``).  With ``held`` (a design point) the
    gain is instead computed once there and held (the linear PID+): one weight, the largest Ms
    over the points of that held gain at the target.

    Parameters
    ----------
    model : SDPModel
        The design model (for a local design: the local model of :func:`local_model`).
    max_ms : float
        The Ms target (> 1; Grimholt and Skogestad use 1.6).
    points : sequence of (u, y)
        The frozen points.
    Q, R : optional
        The state weights (fixed) and the reference input weight (the search spans R 1e-6 .. 1e8).
    form : {"pid+", "pi+"}, optional
        NMSS form for n = 1.
    held : mapping, optional
        The design point of a held (``scheduled=False``) gain.
    loops : sequence of array_like, optional
        With ``held``: the parameters [a_1..a_n, b_1..b_nb] of the loop to judge at each point
        instead of the design model frozen there, e.g. the identified model's local linearisation
        at each point when the design model is its tangent model at one point (one gain: the
        identified model says how the gain varies across the range).
    rtol : float
        Relative tolerance on Ms at each point.

    Returns
    -------
    MarginSchedule
    """
    from pidplus.control._local import _sched_signal

    if not (math.isfinite(max_ms) and max_ms > 1.0):
        raise ValueError(f"max_ms = {max_ms!r} must be a number > 1 (Ms >= 1 for any loop; 1.6 is usual)")
    pts = [(float(u), float(y)) for u, y in points]
    if not pts:
        raise ValueError("margin_schedule needs at least one frozen point (u, y)")
    base = GainSchedule(model, LQ(Q=Q, R=R, frozen={"y": pts[0][1], "u": pts[0][0]}, scheduled=False), form)
    mats = []
    if loops is not None:
        if held is None or len(loops) != len(pts):
            raise ValueError("loops= goes with held= and one parameter vector per point")
        npar = base.n + base.nb
        for th in loops:
            th = np.asarray(th, dtype=float).reshape(-1)
            a_, b_ = th[: base.n], th[base.n:]
            full = np.zeros(npar)
            full[: base.n] = a_
            full[base.n: base.n + min(b_.size, base.nb)] = b_[: base.nb]
            mats.append(base._fg(full))  # F, g of Eq. 7 at these parameters (matrices() folds constants)
    else:
        for u, y in pts:
            F, g = base.matrices(base._frozen_theta({"y": y, "u": u}, "LQ"))
            mats.append((F, g))
    lo, hi = math.log10(R) + R_DECADES[0], math.log10(R) + R_DECADES[1]

    def k_of(F: NDArray[np.float64], g: NDArray[np.float64], lr: float) -> NDArray[np.float64] | None:
        try:
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                k = lq(F, g, base.Q, 10.0 ** lr).K
        except (ValueError, np.linalg.LinAlgError):
            return None
        return k if np.all(np.isfinite(k)) and float(np.max(np.abs(k))) <= base.k_max else None

    if held is not None:
        Fh, gh = base.matrices(base._frozen_theta(held, "LQ"))

        def worst(lr: float) -> float:
            k = k_of(Fh, gh, lr)
            return math.inf if k is None else max(_loop_ms(F, g, k) for F, g in mats)

        lr, _, ok = _bisect_weight(worst, max_ms, lo, hi, rtol)
        k = k_of(Fh, gh, lr)
        ms = np.array([math.inf if k is None else _loop_ms(F, g, k) for F, g in mats])
        order = [int(i) for i in np.argsort([y for _, y in pts], kind="stable")]
        keep = [i for j, i in enumerate(order)  # the operating point may be one of the equilibria
                if j == 0 or abs(pts[i][1] - pts[order[j - 1]][1]) > 1e-9 * max(1.0, abs(pts[i][1]))]
        return MarginSchedule(None, np.array([pts[i][1] for i in keep]), np.full(len(keep), 10.0 ** lr),
                              ms[keep], ms[keep] <= max_ms * (1 + rtol), np.array(pts)[keep])
    sig = _sched_signal(model) if base.varying else None
    which = "y" if sig is None else sig[0]
    rows = []
    for (u, y), (F, g) in zip(pts, mats, strict=True):
        def ms_of(lr: float, F: NDArray[np.float64] = F, g: NDArray[np.float64] = g) -> float:
            k = k_of(F, g, lr)
            return math.inf if k is None else _loop_ms(F, g, k)

        lr, m, ok = _bisect_weight(ms_of, max_ms, lo, hi, rtol)
        rows.append((y if which == "y" else u, 10.0 ** lr, m, ok, u, y))
    rows.sort(key=lambda r: r[0])
    merged: list[tuple[float, float, float, bool, float, float]] = []
    for r in rows:  # the operating point may be one of the equilibria: one knot, the slower weight
        if merged and abs(r[0] - merged[-1][0]) <= 1e-9 * max(1.0, abs(r[0])):
            if r[1] > merged[-1][1]:
                merged[-1] = r
            continue
        merged.append(r)
    arr = np.array([r[:3] for r in merged], dtype=float)
    signal = None if sig is None else f"{sig[0]}[k-{sig[1]}]"
    return MarginSchedule(signal, arr[:, 0].copy(), arr[:, 1].copy(), arr[:, 2].copy(),
                          np.array([r[3] for r in merged], dtype=bool),
                          np.array([r[4:] for r in merged], dtype=float))
