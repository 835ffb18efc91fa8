"""The SDP-PID+ controller runtime: one sample at a time (paper Sections 3.3, 4.2 and 5.2).

At sample k the controller measures y_k, forms the NMSS state x_k of Eq. (8) from measured
signals only (no observer: the point of the NMSS), computes the gain from F_(k+1), g_(k+1) -- the
matrices that carry x_k to x_(k+1), built from the parameters at chi_(k+1), which are known at time
k (Eqs. 38 and 43 use a_1(chi_(k+1))) -- and applies u_k = -k x_k (Eq. 24).

Parameters at chi_(k+1) may reference y_k, y_(k-1).. (measured) and u_(k-1), u_(k-2).. (applied);
a reference to u_k (``u[k-1]`` in the model's own indexing) is not yet known when u_k is computed:
the documented fallback uses the most recent applied input u_(k-1) in its place.

Anti-windup and bumpless transfer use one mechanism, *integrator back-calculation*: whenever the
applied input differs from the law's output (actuator limits, rate limit, manual mode), the integral
state z_k is recomputed so that the law reproduces the applied input exactly.  The other NMSS states
are measured signals (including the past *applied* inputs), so after this correction the controller
state is consistent with what the plant received; the law then leaves saturation as soon as the error
changes sign, like the velocity (incremental) form of Eq. (36), and a switch from manual to automatic
starts from the manual output without a bump.
"""

from __future__ import annotations

import copy
import math
import operator
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pidplus.control._controllability import controllable
from pidplus.control._gains import incremental_coefficients, named_gains
from pidplus.control._lq import lq, lq_gain, riccati_step, weight_matrix
from pidplus.control._nmss import nmss, resolve_form, state_names
from pidplus.control._place import place
from pidplus.control._specs import LQ, Poles
from pidplus.model._history import LagBuffer

__all__ = ["SDPPIDPlus", "BatchSDPPIDPlus", "GainPlan"]


class GainPlan:
    """How the state-feedback gain of one model and design is computed at each sample.

    ``F`` and ``g`` are affine in theta = [a_1..a_n, b_1..b_M]; the plan keeps that decomposition
    (``F = F0 + sum theta_p F_p``), the varying parameters and, for a frozen-P LQ design with a
    constant input vector, the gain itself as an affine function of theta:
    ``k = c0 + sum theta_p c_p`` (the fast path of Eq. 30).
    """

    def __init__(self, model: Any, design: LQ | Poles, form: str | None = None) -> None:
        if not isinstance(design, (LQ, Poles)):
            raise TypeError(f"design must be pidplus.LQ(...) or pidplus.Poles(...), got {design!r}")
        self.model, self.design = model, design
        n, nb = int(model.n), int(model.nb)
        self.n, self.nb = n, nb
        self.form = resolve_form(n, form)
        self.states = state_names(n, nb, self.form)
        self.N = len(self.states)
        npar = n + nb
        base = nmss(np.zeros(n), np.zeros(nb), self.form)
        self.F0, self.g0 = base.F, base.g
        self.Fp = np.empty((npar, self.N, self.N))
        self.gp = np.empty((npar, self.N))
        for p in range(npar):
            th = np.zeros(npar)
            th[p] = 1.0
            s = nmss(th[:n], th[n:], self.form)
            self.Fp[p], self.gp[p] = s.F - self.F0, s.g - self.g0
        # parameters: constant ones folded into theta0, varying ones evaluated each sample
        self.theta0 = np.zeros(npar)
        self.varying: list[tuple[int, Any]] = []
        for name, par in model.params.items():
            idx = int(name[1:]) - 1 + (n if name[0] == "b" else 0)
            if par.constant:
                self.theta0[idx] = par.value
            else:
                self.varying.append((idx, par))
        self.var_idx = np.array([i for i, _ in self.varying], dtype=int)
        # float-only evaluators for the scalar hot path (user callables are called as they are)
        self.fast = [par.expr.scalar if par.expr is not None else par for _, par in self.varying]
        self.b_varies = any(i >= n for i, _ in self.varying)
        self.g_varies = any(i == n for i, _ in self.varying)  # only b_1 enters g
        # controllability must be checked per sample only if B varies, or if A varies with m >= 2
        m = nb - int(model.delay) + 1
        self.check_each = self.b_varies or (m >= 2 and bool(self.varying))
        self.affine1: tuple | None = None
        self.kind = self._build()

    # -- parameters -----------------------------------------------------------------------------
    def theta(self, values: Any) -> NDArray[np.float64]:
        th = self.theta0.copy()
        if self.varying:
            th[self.var_idx] = values
        return th

    def ab(self, theta: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return theta[: self.n], theta[self.n :]

    def matrices(self, theta: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        F = self.F0 + np.tensordot(theta, self.Fp, axes=1)
        g = self.g0 + theta @ self.gp
        return F, g

    def _frozen_theta(self, frozen: Mapping[str, float] | None, what: str) -> NDArray[np.float64]:
        if frozen is None:
            if self.varying:
                raise ValueError(
                    f"{what} needs an operating point for this state-dependent model, e.g. "
                    f"frozen={{'y': 30.0}} (see SDPModel.frozen)"
                )
            return self.theta0.copy()
        a, b = self.model.frozen(**dict(frozen))
        return np.concatenate([np.asarray(a, float), np.asarray(b, float)])

    # -- construction ---------------------------------------------------------------------------
    def _build(self) -> str:
        d = self.design
        if isinstance(d, LQ):
            self.Q = weight_matrix(d.Q, self.states, self.N)
            self.R = float(d.R)
            th = self._frozen_theta(d.frozen, "LQ")
            F, g = self.matrices(th)
            if not controllable(*self.ab(th), form=self.form):
                raise ValueError(f"the NMSS is not controllable at the frozen point {dict(d.frozen or {})}")
            res = lq(F, g, self.Q, self.R)
            self.P = res.P
            self.k_frozen = res.K
            if not d.scheduled or not self.varying:
                return "fixed"
            if d.per_sample:
                return "riccati"
            if not self.g_varies:  # k = (w'F)/s with w = P g, s = g'Pg + R constant
                w = self.P @ self.g0
                s = float(self.g0 @ w + self.R)
                self.c0 = (w @ (self.F0 + np.tensordot(self.theta0, self.Fp, axes=1))) / s
                self.C = np.array([(w @ self.Fp[i]) / s for i in self.var_idx])
                self._c0_list = self.c0.tolist()
                self._C_list = [row.tolist() for row in self.C]
                if len(self.varying) == 1 and not self.check_each:
                    self.affine1 = (self.fast[0], self._c0_list, self._C_list[0])
                return "affine"
            return "lq"
        poles = np.asarray(d.poles, dtype=complex)
        if poles.size != self.N:
            raise ValueError(f"need {self.N} poles for the NMSS states {list(self.states)}, got {poles.size}")
        self.poles = poles
        if d.frozen is not None or not self.varying:
            th = self._frozen_theta(d.frozen, "Poles")
            self.k_frozen = place(*self.ab(th), poles, self.form)
            return "fixed"
        self.k_frozen = None
        return "place"

    # -- one sample -----------------------------------------------------------------------------
    def is_controllable(self, theta: NDArray[np.float64]) -> bool:
        a, b = self.ab(theta)
        if not self.check_each:
            return True
        m = self.nb - int(self.model.delay) + 1
        if m == 1:
            bd = b[-1]
            return math.isfinite(bd) and bd != 0.0 and bool(np.all(np.isfinite(a)))
        return controllable(a, b, form=self.form)

    def gain(self, theta: NDArray[np.float64], P: NDArray[np.float64] | None = None) -> Any:
        """Gain vector for the parameters theta (full vector); returns (k, P_new)."""
        if self.kind == "fixed":
            return self.k_frozen, P
        if self.kind == "affine":
            return self.c0 + theta[self.var_idx] @ self.C, P
        F, g = self.matrices(theta)
        if self.kind == "lq":
            return lq_gain(self.P, F, g, self.R), P
        if self.kind == "riccati":
            P = self.P if P is None else P
            k = None
            for _ in range(self.design.max_iter):
                Pn, k = riccati_step(P, F, g, self.Q, self.R)
                done = np.max(np.abs(Pn - P)) <= self.design.tol * max(1.0, np.max(np.abs(Pn)))
                P = Pn
                if done:
                    break
            return lq_gain(P, F, g, self.R), P
        return place(*self.ab(theta), self.poles, self.form, check=False), P


class SDPPIDPlus:
    """SDP-PID+ controller (Eqs. 24-30 or 31-36) running one sample at a time.

    Parameters
    ----------
    model : SDPModel
        The SDP-TF model the controller is designed from (Eq. 4).
    design : LQ or Poles
        The design specification.
    u_min, u_max : float
        Actuator limits (anti-windup by integrator back-calculation, see the module docstring).
    du_max : float, optional
        Largest change of u per sample (rate limit).
    form : {"pid+", "pi+"}, optional
        NMSS form for n = 1 models (Table 1); default the restored PID+ form.
    on_nonfinite : {"hold", "raise"}
        A NaN/inf measurement or setpoint never reaches the actuator: ``"hold"`` returns the last
        output and leaves the controller state untouched (the event is counted in
        ``n_nonfinite``); ``"raise"`` raises ``ValueError``, also without changing the state.
    law : {"state", "incremental"}
        State-feedback law (Eq. 24, default) or the incremental law (Eq. 36; not for the n = 1
        PID+ form, whose difference state is filtered).
    u0, y0 : float
        Operating point at start/reset: past inputs are u0, past outputs y0, and the integral
        state is initialised so that at zero error the law returns u0 (bumpless start).

    Attributes
    ----------
    k : ndarray
        The gain vector used at the last sample (u = -k x).
    x : ndarray
        The NMSS state at the last sample.
    n_uncontrollable, n_nonfinite, n_limited : int
        Samples at which controllability was lost (last valid gains held), non-finite
        measurements were rejected, and the input was limited.
    """

    def __init__(
        self,
        model: Any,
        design: LQ | Poles,
        *,
        u_min: float = -math.inf,
        u_max: float = math.inf,
        du_max: float | None = None,
        form: str | None = None,
        on_nonfinite: str = "hold",
        law: str = "state",
        u0: float = 0.0,
        y0: float = 0.0,
    ) -> None:
        if not u_min < u_max:
            raise ValueError(f"u_min must be below u_max, got {u_min} >= {u_max}")
        if du_max is not None and not du_max > 0:
            raise ValueError(f"du_max must be positive, got {du_max}")
        if on_nonfinite not in ("hold", "raise"):
            raise ValueError("on_nonfinite must be 'hold' or 'raise'")
        if law not in ("state", "incremental"):
            raise ValueError("law must be 'state' (Eq. 24) or 'incremental' (Eq. 36)")
        self.model, self.design = model, design
        self.u_min, self.u_max, self.du_max = float(u_min), float(u_max), du_max
        self.dt = float(getattr(model, "dt", 1.0))
        self.on_nonfinite, self.law = on_nonfinite, law
        self.plan = GainPlan(model, design, form)
        if law == "incremental":
            incremental_coefficients(np.zeros(self.plan.N), self.plan.states, self.plan.n)  # validates
        self.states = self.plan.states
        self.form = self.plan.form
        self._has_de = self.form == "pid+"
        self._state_law = law == "state"
        ly, lu = model.lags
        self._ly, self._lu = max(int(ly), 1), max(int(lu), self.plan.nb, 2)
        self._u0, self._y0 = float(u0), float(y0)
        self.reset()

    # -- state ----------------------------------------------------------------------------------
    def reset(self, u0: float | None = None, y0: float | None = None) -> None:
        """Forget the past; start at the operating point (u0, y0) with zero error."""
        if u0 is not None:
            self._u0 = float(u0)
        if y0 is not None:
            self._y0 = float(y0)
        p = self.plan
        # The histories are kept in the form the parameters read them at chi_(k+1) (Y[i] =
        # y_(k+1-i), U[j] = u_(k+1-j)), so the hot path builds no lists: after a step
        # _Y = [nan, y_k, y_(k-1), ..] and _U = [nan, u_k (stand-in for u_(k+1)), u_k, u_(k-1), ..].
        self._Y = [math.nan] + [self._y0] * (self._ly + 1)
        self._U = [math.nan, self._u0] + [self._u0] * (self._lu + 1)
        self._eh = [0.0] * (p.n + 1)  # _eh[i] = e_(k-i)
        self._de = 0.0
        self.manual_u: float | None = None
        self.n_uncontrollable = self.n_nonfinite = self.n_limited = 0
        self._P = None
        th = p.theta(self._param_values())
        if not p.is_controllable(th):
            raise ValueError("the NMSS is not controllable at the initial operating point")
        k, self._P = p.gain(th, self._P)
        self._k_list = np.asarray(k, dtype=float).tolist()
        # bumpless start: z such that -k x = u0 at zero error (x = [z, 0, 0, .., u0, .., u0])
        kz = self._k_list[0]
        rest = sum(self._k_list[p.N - p.nb + 1 :]) * self._u0
        self._z = -(self._u0 + rest) / kz if kz != 0.0 else 0.0
        self._x_list = self._state(self._z, 0.0, 0.0)

    def set_manual(self, u: float) -> None:
        """Switch to manual: ``step`` applies ``u`` and tracks it for a bumpless return."""
        if not math.isfinite(u):
            raise ValueError("the manual output must be finite")
        self.manual_u = min(max(float(u), self.u_min), self.u_max)

    def set_auto(self) -> None:
        """Return to automatic control (bumpless: the integral state already tracks the output)."""
        self.manual_u = None

    @property
    def auto(self) -> bool:
        return self.manual_u is None

    def named_gains(self) -> dict[str, float]:
        """The current gains by name (Eq. 25, positive-PID sign convention)."""
        return named_gains(self.k, self.states)

    # -- one sample -----------------------------------------------------------------------------
    def _param_values(self) -> list[float]:
        # history at chi_(k+1): Y[i] = y_(k+1-i); U[j] = u_(k+1-j), with u_k (unknown) -> u_(k-1)
        # at chi_(k+1) u_k is not yet known: U[1] holds u_(k-1) in its place (documented fallback)
        Y, U = self._Y, self._U
        try:
            return [f(Y, U) for f in self.plan.fast]
        except (ArithmeticError, ValueError):  # a domain error: numpy semantics (inf/nan), gains held
            with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
                return [float(par(Y, U)) for _, par in self.plan.varying]

    def _state(self, z: float, e: float, de: float) -> list[float]:
        p = self.plan
        x = [z, e]
        if p.form == "pid+":
            x.append(de)
        x.extend(self._eh[2 : p.n])
        x.extend(self._U[2 : p.nb + 1])
        return x

    def _schedule(self) -> None:
        """Gains from F_(k+1), g_(k+1) for the numpy kinds; the last valid gains are held on failure."""
        p = self.plan
        th = p.theta(self._param_values())
        ok = p.is_controllable(th)
        if ok:
            try:
                k, P = p.gain(th, self._P)
                ok = bool(np.all(np.isfinite(k)))
            except (ValueError, np.linalg.LinAlgError):
                ok = False
        if ok:
            self._k_list, self._P = np.asarray(k, float).tolist(), P
        else:
            self.n_uncontrollable += 1

    def step(self, r: float, y: float) -> float:
        """One control sample: measurement y_k and setpoint r_k in, u_k out."""
        e = r - y
        if not math.isfinite(e):  # NaN or inf in r or y
            self.n_nonfinite += 1
            if self.on_nonfinite == "raise":
                raise ValueError(f"non-finite measurement or setpoint (r={r}, y={y}); state unchanged")
            return self._U[2]
        p = self.plan
        n, nb = p.n, p.nb
        eh, U, Y = self._eh, self._U, self._Y  # before the update U[2 + j] = u_(k-1-j)
        de = e - eh[0] if n >= 2 else 0.5 * (e - eh[0] + self._de)  # Eq. (11) or Eq. (20)
        eh.insert(0, e)
        eh.pop()
        Y.insert(1, y)
        Y.pop()
        kind = p.kind
        if p.affine1 is not None:  # the hottest path: one varying parameter, no per-sample check
            f, c0, c1 = p.affine1
            try:
                v = f(Y, U)
            except (ArithmeticError, ValueError):
                v = self._param_values()[0]
            if v - v == 0.0:
                self._k_list = [a + v * b for a, b in zip(c0, c1, strict=False)]
            else:
                self.n_uncontrollable += 1
        elif kind == "affine":  # the hot path, inlined: k = c0 + sum theta_p c_p at chi_(k+1)
            try:
                vals = [f(Y, U) for f in p.fast]
            except (ArithmeticError, ValueError):
                vals = self._param_values()
            kv = p._c0_list
            for v, row in zip(vals, p._C_list, strict=False):  # equal lengths by construction
                kv = [ki + v * ci for ki, ci in zip(kv, row, strict=False)]
            if all(map(math.isfinite, vals)) and (not p.check_each or p.is_controllable(p.theta(vals))):
                self._k_list = kv
            else:
                self.n_uncontrollable += 1
        elif kind != "fixed":
            self._schedule()
        k = self._k_list
        z = self._z + e
        # x_k of Eq. (8): [z, e, de, e_(k-2)..e_(k-(n-1)), u_(k-1)..u_(k-(M-1))]
        x = [z, e, de] if self._has_de else [z, e]
        if n > 2:
            x += eh[2:n]
        if nb > 1:
            x += U[2 : nb + 1]
        if self._state_law:
            u_raw = -sum(map(operator.mul, k, x))
        else:
            c = incremental_coefficients(k, p.states, n)
            kp = [c["k1"], -c["k2"]] + [c[f"k{i}"] for i in range(3, n + 2)]
            u_raw = U[2] + sum(ci * eh[i] for i, ci in enumerate(kp))
            u_raw -= sum(c[f"k_u{j}"] * (U[j + 1] - U[j + 2]) for j in range(1, nb))
        manual = self.manual_u
        if manual is not None:
            u = manual
        else:
            u = u_raw
            if self.du_max is not None:
                u = min(max(u, U[2] - self.du_max), U[2] + self.du_max)
            if u > self.u_max:
                u = self.u_max
            elif u < self.u_min:
                u = self.u_min
        if u != u_raw:
            self.n_limited += manual is None
            if k[0] != 0.0:  # back-calculation: -k x' = u with x'[0] = z'
                z += (u_raw - u) / k[0]
                x[0] = z
        self._z, self._de = z, de
        U[1] = u
        U.insert(1, u)
        U.pop()
        self._x_list = x
        return u

    @property
    def u0(self) -> float:
        """The operating-point input the controller starts from after ``reset()``."""
        return self._u0

    @property
    def y0(self) -> float:
        """The operating-point output assumed for the past at ``reset()``."""
        return self._y0

    @property
    def u_history(self) -> list[float]:
        """Applied inputs, newest first: [u_k, u_(k-1), ..] after a step."""
        return self._U[2:]

    @property
    def y_history(self) -> list[float]:
        """Measured outputs, newest first: [y_k, y_(k-1), ..] after a step."""
        return self._Y[1:]

    @property
    def k(self) -> NDArray[np.float64]:
        """The gain vector used at the last sample (u = -k x)."""
        return np.array(self._k_list)

    @property
    def x(self) -> NDArray[np.float64]:
        """The NMSS state x_k at the last sample (after any back-calculation)."""
        return np.array(self._x_list)

    def batch(self, n_runs: int) -> BatchSDPPIDPlus:
        """A vectorised copy running ``n_runs`` independent loops at once (same design)."""
        return BatchSDPPIDPlus(self, n_runs)


class BatchSDPPIDPlus:
    """``n_runs`` independent SDP-PID+ controllers advanced together (numpy, vectorised over runs).

    The same law as :meth:`SDPPIDPlus.step` (the tests check sample-by-sample agreement); ``r`` and
    ``y`` are arrays of shape (n_runs,) (``r`` may be a scalar).  Gains of the ``fixed``, ``affine``
    and ``lq`` kinds are vectorised; per-sample Riccati and pole placement loop over the runs.

    For the ``affine`` kind the gain is never formed: u = -(c0 x + sum_p theta_p C_p x), and
    holding the last valid gain of a run is holding its last valid parameter values.
    """

    def __init__(self, ctrl: SDPPIDPlus, n_runs: int) -> None:
        if ctrl.law != "state":
            raise ValueError("batch mode runs the state-feedback law (Eq. 24)")
        self.ctrl, self.plan, self.N = ctrl, ctrl.plan, int(n_runs)
        self.u_min, self.u_max, self.du_max, self.dt = ctrl.u_min, ctrl.u_max, ctrl.du_max, ctrl.dt
        p = self.plan
        if p.kind == "affine":
            self._negC = -np.vstack([p.c0, p.C])  # u_raw = negC[0] x + sum_p theta_p negC[1+p] x
        self._fast = [par.expr.array if par.expr is not None else par for _, par in p.varying]
        # the fallback row U[1] (u_k at chi_(k+1)) is kept only if some parameter may read it
        self._u1 = any(par.expr is None or 1 in par.expr.u_lags for _, par in p.varying)
        self._reads_y = any(par.expr is None or par.expr.y_lags for _, par in p.varying)
        self.reset()

    def reset(self) -> None:
        c, p, N = copy.copy(self.ctrl), self.plan, self.N
        c.reset()  # a fresh scalar controller gives the initial state (the original is untouched)
        # the scalar controller's layout: Y[i] = y_(k+1-i), U[j] = u_(k+1-j), U[1] = U[2] = u_k
        self._Y = LagBuffer(c._ly, N, c._y0)
        self._U = LagBuffer(c._lu, N, c._u0, dup=self._u1, head=2)
        self._E = LagBuffer(p.n + 1, N, 0.0) if p.n > 2 else None  # E[1 + i] = e_(k-i)
        # x_k of Eq. (8) is kept in one (Nx, N) array: rows z, e, de are the controller state
        self._X = np.zeros((p.N, N))
        self._X[0] = c._z
        self._X[p.N - p.nb + 1 :] = c._u0
        self.k = np.tile(np.asarray(c.k, float), (N, 1))
        self.vals = np.tile(np.asarray(c._param_values(), float).reshape(-1, 1), (1, N))
        self._vals_prev = self.vals
        self.P = [c._P] * N
        self.n_uncontrollable = np.zeros(N, dtype=int)
        self.n_nonfinite = np.zeros(N, dtype=int)

    @property
    def z(self) -> NDArray[np.float64]:
        """Integral-of-error states of the runs."""
        return self._X[0]

    def _param_values(self) -> NDArray[np.float64]:
        Y, U, N = self._Y.view(), self._U.view(), self.N
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):  # non-finite: gains held
            try:
                vals = [f(Y, U) for f in self._fast]
            except (IndexError, TypeError):
                vals = [par(Y, U) for _, par in self.plan.varying]
        if len(vals) == 1 and np.shape(vals[0]) == (N,):
            return np.asarray(vals[0], dtype=float)[None]
        return np.array([np.broadcast_to(v, (N,)) for v in vals], dtype=float)

    def _controllable(self, th: NDArray[np.float64]) -> NDArray[np.bool_]:
        p = self.plan
        if not p.check_each:
            return np.ones(self.N, dtype=bool)
        if p.nb - int(p.model.delay) + 1 == 1:
            return np.isfinite(th).all(axis=0) & (th[-1] != 0.0)
        return np.array([p.is_controllable(th[:, i]) for i in range(self.N)])

    def _thetas(self, vals: NDArray[np.float64]) -> NDArray[np.float64]:
        p = self.plan
        th = np.repeat(p.theta0[:, None], self.N, axis=1)
        th[p.var_idx] = vals
        return th

    def _u_raw(self, X: NDArray[np.float64]) -> NDArray[np.float64]:
        """u_raw = -k x for every run (the gains at chi_(k+1), last valid ones held)."""
        p = self.plan
        if p.kind == "affine":
            vals = self._param_values()
            self._vals_prev = self.vals
            if p.check_each:
                ok = np.isfinite(vals).all(axis=0) & self._controllable(self._thetas(vals))
                if not ok.all():
                    self.n_uncontrollable += ~ok
                    vals = np.where(ok, vals, self.vals)  # hold the last valid gains
            # else non-finite values are caught by the bounds check of u in step (_revalidate)
            self.vals = vals
            S = self._negC @ X
            if vals.shape[0] == 1:
                np.multiply(vals[0], S[1], out=S[1])
                return np.add(S[0], S[1], out=S[0])
            return S[0] + np.einsum("pn,pn->n", vals, S[1:])
        if p.kind != "fixed":
            th = self._thetas(self._param_values())
            ok = self._controllable(th)
            if p.kind == "lq":
                F = p.F0[None] + np.einsum("pn,pij->nij", th, p.Fp)
                g = p.g0[None] + th.T @ p.gp
                w = g @ p.P  # P symmetric: (P g)' = g' P
                s = np.einsum("ni,ni->n", w, g) + p.R
                knew = np.einsum("ni,nij->nj", w, F) / s[:, None]
            else:
                knew = self.k.copy()
                for i in np.flatnonzero(ok):
                    try:
                        knew[i], self.P[i] = p.gain(th[:, i], self.P[i])
                    except (ValueError, np.linalg.LinAlgError):
                        ok[i] = False
            ok &= np.isfinite(knew).all(axis=1)
            self.k = np.where(ok[:, None], knew, self.k)
            self.n_uncontrollable += ~ok
        return -np.einsum("nj,jn->n", self.k, X)

    def _revalidate(self, X: NDArray[np.float64], u_raw: NDArray[np.float64]) -> NDArray[np.float64]:
        """Hold the last valid gains of runs whose parameters came out non-finite (affine kind)."""
        p = self.plan
        if p.kind != "affine" or p.check_each:
            return u_raw
        ok = np.isfinite(self.vals).all(axis=0)
        if ok.all():
            return u_raw
        self.n_uncontrollable += ~ok
        self.vals = np.where(ok, self.vals, self._vals_prev)
        S = self._negC @ X
        return S[0] + np.einsum("pn,pn->n", self.vals, S[1:])

    def _kz(self) -> NDArray[np.float64]:
        """The current integral gains k_z of the runs."""
        if self.plan.kind == "affine":
            c = -self._negC[:, 0]
            return c[0] + c[1:] @ self.vals
        return self.k[:, 0]

    def step(self, r: NDArray[np.float64] | float, y: NDArray[np.float64]) -> NDArray[np.float64]:
        """One sample of every run: setpoints ``r`` (scalar or (n_runs,)), measurements ``y``."""
        p = self.plan
        y = np.asarray(y, dtype=float)
        bad = None
        rs = r if type(r) is float else float(np.add.reduce(r, axis=None))
        if not math.isfinite(float(np.add.reduce(y, axis=None)) + rs):
            bad = ~(np.isfinite(y) & np.isfinite(r))
            if self.ctrl.on_nonfinite == "raise":
                raise ValueError("non-finite measurement or setpoint in batch step")
            self.n_nonfinite += bad
            y, r = np.where(bad, 0.0, y), np.where(bad, 0.0, r)  # these runs are restored below
            bufs = [b for b in (self._Y, self._U, self._E) if b is not None]
            saved = [(b, b.view()[:, bad].copy()) for b in bufs]
            saved_x = (self._X[:, bad].copy(), self.vals[:, bad].copy(), self.k[bad].copy())
        X = self._X
        e = r - y
        if p.n >= 2:  # Eq. (11): de = e_k - e_(k-1)
            np.subtract(e, X[1], out=X[2])
        elif p.form == "pid+":  # Eq. (20): de = (e_k - e_(k-1) + de_(k-1)) / 2
            X[2] += e
            X[2] -= X[1]
            X[2] *= 0.5
        X[1] = e
        X[0] += e
        if self._reads_y:
            self._Y.push(y)
        if p.n > 2:
            self._E.push(e)
            i0 = 3
            X[i0 : i0 + p.n - 2] = self._E.view()[3 : p.n + 1]
        Uv = self._U.view()
        if p.nb > 1:
            X[p.N - p.nb + 1 :] = Uv[2 : p.nb + 1]
        u_raw = self._u_raw(X)
        lo, hi = self.u_min, self.u_max
        if self.du_max is not None:
            lo = np.maximum(Uv[2] - self.du_max, lo)
            hi = np.minimum(Uv[2] + self.du_max, hi)
        mn, mx = float(np.minimum.reduce(u_raw)), float(np.maximum.reduce(u_raw))
        if self.du_max is not None or not (math.isfinite(mn + mx) and lo <= mn and mx <= hi):
            u_raw = self._revalidate(X, u_raw)
            u = np.minimum(np.maximum(u_raw, lo), hi)
            lim = u != u_raw
            if lim.any():  # back-calculation of the integral state: -k x' = u
                kz = np.broadcast_to(self._kz(), u.shape)
                ok = lim & (kz != 0.0)
                X[0] = np.where(ok, X[0] + (u_raw - u) / np.where(ok, kz, 1.0), X[0])
        else:
            u = u_raw
        self._U.push(u)
        if bad is not None and bad.any():  # non-finite samples: hold the last output, keep the state
            for buf, cols in saved:
                buf.view()[:, bad] = cols
            X[:, bad], self.vals[:, bad], self.k[bad] = saved_x
            u = np.where(bad, self._U.view()[2], u)
        return u
