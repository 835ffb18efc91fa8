"""Conventional discrete PID controller (the baseline the paper compares against).

The controller is the textbook parallel ("ideal" with independent gains) PID with setpoint
weights, a first-order derivative filter and anti-windup::

    u = kp*(beta*r - y) + ki * integral(r - y) dt + kd * d/dt (gamma*r - y) / (1 + tf*s)

discretised by **backward Euler** (``s -> (1 - z^-1)/dt``) for both the integral and the
filtered derivative, so that, with ``e = r - y`` and ``e_d = gamma*r - y``::

    P_k = kp * (beta*r_k - y_k)
    I_k = I_{k-1} + ki*dt*e_k                         (+ anti-windup correction)
    D_k = (tf*D_{k-1} + kd*(e_d,k - e_d,k-1)) / (tf + dt)
    u_k = sat(P_k + I_k + D_k, u_min, u_max)

References
----------
K. J. Åström and T. Hägglund, *PID Controllers: Theory, Design, and Tuning*, 2nd ed.,
ISA, 1995, Ch. 3 (setpoint weighting, derivative filter, anti-windup, bumpless transfer).
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["PID"]

ArrayOrFloat = float | NDArray[np.float64]
AntiWindup = Literal["clamping", "backcalc", "none"]
_ANTI_WINDUP = ("clamping", "backcalc", "none")


def _arr(name: str, value: ArrayLike) -> NDArray[np.float64]:
    """Convert a parameter to a float array and reject NaN."""
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a real number or an array of them, got {value!r}") from exc
    if np.any(np.isnan(a)):
        raise ValueError(f"{name} must not be NaN, got {value!r}")
    if a.ndim > 1:
        raise ValueError(f"{name} must be a scalar or a 1-D array, got shape {a.shape}")
    return a


def _out(a: NDArray[np.float64]) -> ArrayOrFloat:
    """Return a Python float for 0-d results, the array otherwise."""
    return float(a) if a.ndim == 0 else a


class PID:
    """Discrete parallel-form PID controller with derivative filter and anti-windup.

    The control law (continuous prototype, parallel form)::

        u = kp*(beta*r - y) + ki*∫(r - y)dt + kd * s/(1 + tf*s) * (gamma*r - y)

    is discretised by backward Euler, ``s = (1 - z^-1)/dt``; see the module docstring for
    the difference equations.  The output is saturated to ``[u_min, u_max]``.

    Every signal and parameter may be a float or a 1-D numpy array of shape ``(N,)``; all
    operations are elementwise, so one instance can run ``N`` independent loops at once
    (batch simulation, Monte Carlo).  With scalar inputs :meth:`step` returns a float.

    Parameters
    ----------
    kp, ki, kd : float or array_like
        Proportional gain, integral gain (``kp/Ti``) and derivative gain (``kp*Td``).
        Negative gains are allowed (reverse-acting loops).
    dt : float
        Sampling period, ``> 0``.
    u_min, u_max : float or array_like, optional
        Actuator limits, ``u_min < u_max``.  Default: unbounded.
    tf : float or array_like, optional
        Derivative filter time constant, ``>= 0`` (``0`` = unfiltered backward difference).
        Default ``Td/N`` with ``Td = |kd/kp|`` and ``N = 10``; must be given explicitly when
        ``kp == 0`` and ``kd != 0``.
    beta, gamma : float or array_like, optional
        Setpoint weights of the proportional and derivative actions.  Defaults ``1`` and
        ``0`` (derivative on measurement: no derivative kick on setpoint steps).
    anti_windup : {"clamping", "backcalc", "none"}, optional
        ``"clamping"`` (default): conditional integration - the integral is frozen while the
        unsaturated output is beyond a limit and the error would drive it further.
        ``"backcalc"``: back-calculation (tracking), ``dI/dt = ki*e + (u - v)/tt``, also
        discretised by backward Euler (solved exactly for the current sample).
        ``"none"``: no protection (for comparisons only).
    tt : float or array_like, optional
        Tracking time constant for ``"backcalc"``, ``> 0``.  Default ``sqrt(Ti*Td)`` for a
        PID and ``Ti`` when ``kd == 0`` (Åström & Hägglund 1995, Sec. 3.5).
    u0 : float or array_like, optional
        Initial value of the integral state, i.e. the output bias at start-up (the manual
        reset of a P/PD controller, the operating point for a bumpless start).

    Attributes
    ----------
    kp, ki, kd, tf, beta, gamma, tt, u_min, u_max : float or ndarray
        The parameters (after defaults are resolved).
    dt : float
        Sampling period.
    anti_windup : str
        The anti-windup scheme.

    Notes
    -----
    * On the first call after construction or :meth:`reset` the previous derivative input is
      taken equal to the current one, so the derivative term starts at zero (no start-up
      kick).
    * Bumpless transfer: :meth:`set_manual` / :meth:`set_auto` switch modes; in manual mode
      the integral tracks the manual output so returning to automatic does not bump the
      actuator.  :meth:`set_output` sets the manual output, or, in automatic mode, preloads
      the integral so the controller continues from the given output.

    Examples
    --------
    >>> pid = PID(kp=2.0, ki=0.5, kd=0.1, dt=0.1, u_min=0.0, u_max=10.0)
    >>> u = pid.step(1.0, 0.0)
    """

    def __init__(
        self,
        kp: ArrayLike,
        ki: ArrayLike,
        kd: ArrayLike,
        dt: float,
        *,
        u_min: ArrayLike = -math.inf,
        u_max: ArrayLike = math.inf,
        tf: ArrayLike | None = None,
        beta: ArrayLike = 1.0,
        gamma: ArrayLike = 0.0,
        anti_windup: AntiWindup = "clamping",
        tt: ArrayLike | None = None,
        u0: ArrayLike = 0.0,
    ) -> None:
        try:
            dt_f = float(dt)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"dt must be a positive real number, got {dt!r}") from exc
        if not (math.isfinite(dt_f) and dt_f > 0.0):
            raise ValueError(f"dt must be a positive finite sampling period, got {dt!r}")
        self.dt: float = dt_f

        kp_a, ki_a, kd_a = _arr("kp", kp), _arr("ki", ki), _arr("kd", kd)
        for name, a in (("kp", kp_a), ("ki", ki_a), ("kd", kd_a)):
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name} must be finite, got {a!r}")

        umin_a, umax_a = _arr("u_min", u_min), _arr("u_max", u_max)
        if not np.all(umin_a < umax_a):
            raise ValueError(f"u_min must be smaller than u_max, got u_min={u_min!r}, u_max={u_max!r}")

        if tf is None:
            if np.any((kp_a == 0.0) & (kd_a != 0.0)):
                raise ValueError(
                    "tf must be given explicitly when kp == 0 and kd != 0 (Td = kd/kp undefined)"
                )
            with np.errstate(divide="ignore", invalid="ignore"):
                tf_a = np.where(kp_a != 0.0, np.abs(kd_a / np.where(kp_a != 0.0, kp_a, 1.0)) / 10.0, 0.0)
        else:
            tf_a = _arr("tf", tf)
            if np.any(tf_a < 0.0) or not np.all(np.isfinite(tf_a)):
                raise ValueError(f"tf (derivative filter time constant) must be finite and >= 0, got {tf!r}")

        beta_a, gamma_a = _arr("beta", beta), _arr("gamma", gamma)
        for name, a in (("beta", beta_a), ("gamma", gamma_a)):
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name} must be finite, got {a!r}")

        if anti_windup not in _ANTI_WINDUP:
            raise ValueError(f"anti_windup must be one of {_ANTI_WINDUP}, got {anti_windup!r}")
        self.anti_windup: str = anti_windup

        if tt is None:
            # Åström & Hägglund: Tt = sqrt(Ti*Td) for PID, Tt = Ti for PI; dt when Ti == 0
            # (pure integral controller), inf (never used) without integral action.
            with np.errstate(divide="ignore", invalid="ignore"):
                ti = np.where(ki_a != 0.0, np.abs(kp_a / np.where(ki_a != 0.0, ki_a, 1.0)), np.inf)
                td = np.where(kp_a != 0.0, np.abs(kd_a / np.where(kp_a != 0.0, kp_a, 1.0)), 0.0)
                tt_a = np.where(td > 0.0, np.sqrt(ti * td), ti)
            tt_a = np.where(tt_a > 0.0, tt_a, dt_f)
        else:
            tt_a = _arr("tt", tt)
            if np.any(tt_a <= 0.0):
                raise ValueError(f"tt (tracking time constant) must be > 0, got {tt!r}")

        u0_a = _arr("u0", u0)
        if not np.all(np.isfinite(u0_a)):
            raise ValueError(f"u0 must be finite, got {u0!r}")

        # broadcast check (fail now rather than at the first step)
        try:
            np.broadcast_shapes(*(a.shape for a in (kp_a, ki_a, kd_a, umin_a, umax_a, tf_a,
                                                    beta_a, gamma_a, tt_a, u0_a)))
        except ValueError as exc:
            raise ValueError(f"PID parameters have incompatible shapes: {exc}") from exc

        self.kp, self.ki, self.kd = _out(kp_a), _out(ki_a), _out(kd_a)
        self.u_min, self.u_max = _out(umin_a), _out(umax_a)
        self.tf, self.beta, self.gamma = _out(tf_a), _out(beta_a), _out(gamma_a)
        self.tt, self.u0 = _out(tt_a), _out(u0_a)
        self._p = dict(kp=kp_a, ki=ki_a, kd=kd_a, u_min=umin_a, u_max=umax_a, tf=tf_a,
                       beta=beta_a, gamma=gamma_a, tt=tt_a, u0=u0_a)
        self.reset()

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_standard(
        cls,
        K: ArrayLike,
        Ti: ArrayLike,
        Td: ArrayLike,
        dt: float,
        *,
        N: float = 10.0,
        tf: ArrayLike | None = None,
        **kwargs,
    ) -> PID:
        """Build a PID from the standard (ISA, non-interacting) form.

        ``u = K*(e + 1/Ti ∫e dt + Td de/dt)``, i.e. ``kp = K``, ``ki = K/Ti``,
        ``kd = K*Td``.

        Parameters
        ----------
        K : float or array_like
            Controller gain.
        Ti : float or array_like
            Integral time, ``> 0``; ``inf`` (or ``None``) for no integral action.
        Td : float or array_like
            Derivative time, ``>= 0`` (``0`` or ``None`` for no derivative action).
        dt : float
            Sampling period.
        N : float, optional
            Derivative filter divisor, ``tf = Td/N`` (default 10) unless ``tf`` is given.
        tf : float or array_like, optional
            Explicit derivative filter time constant.
        **kwargs
            Passed to :class:`PID` (``u_min``, ``u_max``, ``beta``, ``gamma``,
            ``anti_windup``, ``tt``, ``u0``).

        Returns
        -------
        PID
        """
        K_a = _arr("K", K)
        Ti_a = _arr("Ti", np.inf if Ti is None else Ti)
        Td_a = _arr("Td", 0.0 if Td is None else Td)
        if np.any(Ti_a <= 0.0):
            raise ValueError(f"Ti must be > 0 (inf for no integral action), got {Ti!r}")
        if np.any(Td_a < 0.0) or not np.all(np.isfinite(Td_a)):
            raise ValueError(f"Td must be finite and >= 0, got {Td!r}")
        if not N > 0:
            raise ValueError(f"N must be > 0, got {N!r}")
        ki = K_a / Ti_a  # inf -> 0
        kd = K_a * Td_a
        if tf is None:
            tf = Td_a / N
        return cls(_out(K_a), _out(ki), _out(kd), dt, tf=_out(_arr("tf", tf)), **kwargs)

    @property
    def standard(self) -> tuple[ArrayOrFloat, ArrayOrFloat, ArrayOrFloat]:
        """The standard-form parameters ``(K, Ti, Td)`` (``Ti = inf`` without integral action)."""
        p = self._p
        with np.errstate(divide="ignore", invalid="ignore"):
            ti = np.where(p["ki"] != 0.0, p["kp"] / np.where(p["ki"] != 0.0, p["ki"], 1.0), np.inf)
            td = np.where(p["kp"] != 0.0, p["kd"] / np.where(p["kp"] != 0.0, p["kp"], 1.0), np.nan)
        return _out(p["kp"]), _out(ti), _out(td)

    def __repr__(self) -> str:
        return (f"PID(kp={self.kp!r}, ki={self.ki!r}, kd={self.kd!r}, dt={self.dt!r}, "
                f"u_min={self.u_min!r}, u_max={self.u_max!r}, tf={self.tf!r}, beta={self.beta!r}, "
                f"gamma={self.gamma!r}, anti_windup={self.anti_windup!r})")

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Return to the initial state: integral ``u0``, derivative zero, automatic mode."""
        self._i: NDArray[np.float64] = np.array(self._p["u0"], dtype=float)
        self._d: NDArray[np.float64] = np.zeros_like(self._i)
        self._ed_prev: NDArray[np.float64] | None = None
        self._last_pd: NDArray[np.float64] | None = None  # P + D of the last sample
        self._u: NDArray[np.float64] | None = None
        self._manual = False
        self._u_man: NDArray[np.float64] | None = None

    @property
    def integral(self) -> ArrayOrFloat:
        """Current integral state ``I_k``."""
        return _out(self._i.copy())

    @property
    def derivative(self) -> ArrayOrFloat:
        """Current (filtered) derivative term ``D_k``."""
        return _out(self._d.copy())

    @property
    def output(self) -> ArrayOrFloat | None:
        """Last output returned by :meth:`step` (``None`` before the first step)."""
        return None if self._u is None else _out(self._u.copy())

    @property
    def manual(self) -> bool:
        """``True`` in manual mode."""
        return self._manual

    def set_manual(self, u: ArrayLike | None = None) -> None:
        """Switch to manual mode, holding the output at ``u``.

        Parameters
        ----------
        u : float or array_like, optional
            Manual output; default the last automatic output (or ``u0`` before any step).
        """
        if u is None:
            u = self._u if self._u is not None else self._p["u0"]
        self._manual = True
        self._u_man = np.clip(_arr("u", u), self._p["u_min"], self._p["u_max"])

    def set_auto(self) -> None:
        """Return to automatic mode (bumpless: the integral has tracked the manual output)."""
        self._manual = False

    def set_output(self, u: ArrayLike) -> None:
        """Set the controller output for a bumpless transfer.

        In manual mode this is the new manual output.  In automatic mode the integral state
        is preloaded so that the last computed output equals ``u`` (``I = u - P - D`` of the
        last sample, or ``I = u`` before the first step); the next :meth:`step` then
        continues from ``u`` without a jump.

        Parameters
        ----------
        u : float or array_like
            Output value (clipped to the limits).
        """
        u_a = np.clip(_arr("u", u), self._p["u_min"], self._p["u_max"])
        if not np.all(np.isfinite(u_a)):
            raise ValueError(f"u must be finite, got {u!r}")
        if self._manual:
            self._u_man = u_a
            return
        pd = 0.0 if self._last_pd is None else self._last_pd
        self._i = np.asarray(u_a - pd, dtype=float)
        self._u = np.asarray(u_a, dtype=float)

    # ------------------------------------------------------------------ control law
    def step(self, r: ArrayLike, y: ArrayLike) -> ArrayOrFloat:
        """Compute one control sample.

        Parameters
        ----------
        r : float or array_like, shape (N,)
            Setpoint ``r_k``.
        y : float or array_like, shape (N,)
            Measurement ``y_k``.

        Returns
        -------
        float or ndarray
            Control signal ``u_k`` (saturated); a float when every input and parameter is
            scalar.
        """
        p = self._p
        r_a = np.asarray(r, dtype=float)
        y_a = np.asarray(y, dtype=float)
        dt = self.dt

        e = r_a - y_a
        ed = p["gamma"] * r_a - y_a
        if self._ed_prev is None:
            self._ed_prev = ed
        prop = p["kp"] * (p["beta"] * r_a - y_a)
        tf = p["tf"]
        d = (tf * self._d + p["kd"] * (ed - self._ed_prev)) / (tf + dt)
        pd = prop + d
        umin, umax = p["u_min"], p["u_max"]

        if self._manual:
            u_man = self._u_man
            assert u_man is not None  # set_manual() sets it with the mode
            u = np.broadcast_to(u_man, np.broadcast(pd, u_man).shape).astype(float)
            i_new = u - pd  # integral tracks the manual output
        else:
            i_try = self._i + p["ki"] * dt * e
            v_try = pd + i_try
            if self.anti_windup == "clamping":
                ke = p["ki"] * e
                freeze = ((v_try > umax) & (ke > 0.0)) | ((v_try < umin) & (ke < 0.0))
                i_new = np.where(freeze, self._i, i_try)
            elif self.anti_windup == "backcalc":
                c = dt / p["tt"]
                excess = np.where(v_try > umax, umax - v_try, np.where(v_try < umin, umin - v_try, 0.0))
                with np.errstate(invalid="ignore"):
                    corr = np.where(excess != 0.0, c * excess / (1.0 + c), 0.0)
                i_new = i_try + corr
            else:
                i_new = i_try
            u = np.clip(pd + i_new, umin, umax)

        self._i = np.asarray(i_new, dtype=float)
        self._d = np.asarray(d, dtype=float)
        self._ed_prev = ed
        self._last_pd = np.asarray(pd, dtype=float)
        self._u = np.asarray(u, dtype=float)
        return _out(self._u.copy())


class ReferencePID:
    """A :class:`PID` given the model reference of a two-degree-of-freedom SDP-PID+ (Eqs. R1-R4).

    The PID acts on y_m - y, the reference's input increment u_ff,k - u_ff,(k-1) is added, and the
    PID's integral is preloaded to the applied input (:meth:`PID.set_output`), so the next sample
    continues from it (Eq. R4 for a PID, whose law has no input-lag states).  The reference is
    :class:`pidplus.runtime._reference.ModelReference` (the SDP-PID+'s own), so a comparison of the
    two differs only in the feedback (issue 26: ``compare`` of a controller file with
    ``reference_tau``, ``bench/e2e_plants.py``).  Scalar signals only.

    Parameters
    ----------
    pid : PID
        The feedback (its limits are the loop's).
    model : SDP-TF model
        The identified model the reference is shaped on.
    tau : float
        The reference's time constant (s, >= 0; Eq. R1).
    u0, y0 : float
        The operating point at :meth:`reset` (an equilibrium of the model).
    """

    def __init__(self, pid: PID, model: Any, tau: float, *, u0: float, y0: float) -> None:
        from pidplus.runtime._reference import ModelReference

        self.pid, self.ref = pid, ModelReference(model, tau, pid.dt)
        self.dt = pid.dt
        self.u_min, self.u_max = float(np.min(pid.u_min)), float(np.max(pid.u_max))
        self._u0, self._y0 = float(u0), float(y0)
        self.reset()

    def reset(self) -> None:
        """Start at the operating point: the PID's own reset, the reference at (u0, y0)."""
        self.pid.reset()
        self.ref.reset(self._u0, self._y0)

    def step(self, r: float, y: float) -> float:
        """One sample: the reference's y_m and u_ff (Eqs. R1-R3), the PID on y_m - y, their sum (R4)."""
        ym, uff, ynext = self.ref.propose(float(r), self.u_min, self.u_max, None)
        ok = ym == ym  # the model could be evaluated (else the setpoint itself, the reference re-seeded)
        u = float(self.pid.step(ym if ok else r, y)) + (uff - self.ref.U[0] if ok else 0.0)
        u = min(max(u, self.u_min), self.u_max)
        self.pid.set_output(u)
        if ok:
            self.ref.commit(uff, ynext)
        else:
            self.ref.seed(u, float(y))
        return u
