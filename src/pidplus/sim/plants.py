"""The paper's two industrial demonstrators (Sections 4 and 5) as ready-to-run closed loops.

Each demonstrator bundles the plant (the identified SDP-TF, used as the simulated process), the
model the controller is designed from, the design of the paper, the actuator range and a test
scenario (setpoint changes, a load disturbance and measurement noise).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from pidplus.control._specs import LQ, Poles
from pidplus.model._model import SDPModel
from pidplus.runtime._controller import SDPPIDPlus
from pidplus.sim._simulation import SimResult, simulate

__all__ = [
    "BITUMEN_READINGS",
    "CoupledTanks",
    "ExothermicCSTR",
    "FOPDTMatrix",
    "HeatExchanger",
    "ODEPlant",
    "PHCSTR",
    "PH_PARAMETERS",
    "QUAD_TANK_PARAMETERS",
    "QUAD_TANK_SETTINGS",
    "QuadrupleTank",
    "TorricelliTank",
    "WOOD_BERRY_G",
    "WOOD_BERRY_GD",
    "WoodBerry",
    "DEMONSTRATORS",
    "Demonstrator",
    "bitumen_a1",
    "bitumen_heatup",
    "bitumen_tank",
    "demonstrator",
    "fopdt_zoh",
    "ph_model",
    "ph_neutralisation",
    "reeling_full_range",
    "reeling_machine",
]

#: The two readings of Eq. (37)(ii): the quadratic coefficient of a_1(y_(k-3)).
BITUMEN_READINGS = {"as-printed": 0.1e-5, "corrected": 0.1e-4}


def bitumen_a1(reading: str = "corrected") -> str:
    """a_1(chi_k) of Eq. (37)(ii) as an expression, for the reading ``"corrected"`` or ``"as-printed"``."""
    if reading not in BITUMEN_READINGS:
        raise ValueError(f"reading must be one of {list(BITUMEN_READINGS)}, got {reading!r}")
    return f"{BITUMEN_READINGS[reading]!r}*y[k-3]**2 - 0.00135*y[k-3] - 0.995"


@dataclass
class Demonstrator:
    """A plant, its design model and design, the actuator range and a test scenario."""

    name: str
    #: the simulated process: an SDP-TF model, or a first-principles :class:`ODEPlant`
    plant: SDPModel | ODEPlant
    model: SDPModel
    design: LQ | Poles
    u_min: float
    u_max: float
    y_label: str
    u_label: str
    r: np.ndarray
    y0: float
    u0: float
    d_out: np.ndarray
    d_in: np.ndarray
    noise_std: float
    band: float = 0.05
    limits: dict[str, float] = field(default_factory=dict)
    notes: str = ""
    #: output level at which on-site PID tuning experiments run (None: middle of the setpoint range)
    tune_at: float | None = None
    #: the scenario's own default spec for ``compare --tuned`` / ``tune`` (keys of
    #: :class:`pidplus.evaluation._tune.Spec`; empty: the issue-12 default "no overshoot, inside the band")
    spec: dict[str, float] = field(default_factory=dict)
    #: further SDPPIDPlus options of the designed controller (du_max, form, law, structure,
    #: y_range, dy_max...), e.g. those of a controller file; :meth:`controller` passes them on
    controller_options: dict[str, Any] = field(default_factory=dict)

    @property
    def dt(self) -> float:
        """Sampling interval of the plant (s)."""
        return self.plant.dt

    def controller(self, **kwargs) -> SDPPIDPlus:
        """Build the SDP-PID+ of this demonstrator (its design and options; keyword overrides, ``model=``).

        The paper's SDP-PID+/LQ for the built-in plants; for a controller file's scenario, that file's.
        """
        opts: dict[str, Any] = {"u_min": self.u_min, "u_max": self.u_max, "u0": self.u0, "y0": self.y0}
        opts.update(self.controller_options)
        opts.update(kwargs)
        design = opts.pop("design", self.design)
        model = opts.pop("model", self.model)
        return SDPPIDPlus(model, design, **opts)

    def run(self, controller=None, *, seed: int | None = 0, noise_std: float | None = None) -> SimResult:
        """Simulate the scenario with ``controller`` (default: the paper's SDP-PID+)."""
        ctrl = self.controller() if controller is None else controller
        return simulate(
            self.plant, ctrl, self.r, y0=self.y0, u0=self.u0, d_out=self.d_out, d_in=self.d_in,
            noise_std=self.noise_std if noise_std is None else noise_std, seed=seed,
        )


def _steps(T: int, levels: list[tuple[int, float]]) -> np.ndarray:
    r = np.empty(T)
    for start, value in levels:
        r[start:] = value
    return r


def _ramps(T: int, points: list[tuple[int, float]]) -> np.ndarray:
    """Piecewise-linear setpoint through (sample, value) points, held after the last one."""
    k, v = zip(*points, strict=True)
    return np.interp(np.arange(T), np.asarray(k, float), np.asarray(v, float))


def reeling_machine() -> Demonstrator:
    """Reeling/packing machine speed loop (Section 5, Eqs. 40-43).

    Plant: Eq. (40), a_1 = -0.0564 u_(k-2) + 0.2836, b_3 = -0.0675 y_(k-1) + 192.0957; the design
    model is Eq. (42), the same dynamics with the product term moved into
    a_1 = 0.0675 u_(k-3) - 0.0564 u_(k-2) + 0.2836 and b_3 = 192.0957 (Eq. 41).  dt = 0.5 s,
    u in [0, 10] V, speed 0-1500 rpm; LQ with Q = I_5, R = 1, P frozen at u_(k-2) = u_(k-3) = 0.
    Scenario: 0 -> 600 rpm at 5 s, 600 -> 900 rpm at 40 s, a -80 rpm output load step at 75 s,
    2 rpm measurement noise; 110 s.
    """
    plant = SDPModel(
        a=["-0.0564*u[k-2] + 0.2836"], b=["-0.0675*y[k-1] + 192.0957"], delay=3, dt=0.5,
        name="reeling machine (Eq. 40)",
    )
    model = SDPModel(
        a=["0.0675*u[k-3] - 0.0564*u[k-2] + 0.2836"], b=[192.0957], delay=3, dt=0.5,
        name="reeling machine (Eq. 42)",
    )
    T = 220
    r = _steps(T, [(0, 0.0), (10, 600.0), (80, 900.0)])
    d_out = _steps(T, [(0, 0.0), (150, -80.0)])
    return Demonstrator(
        name="reeling", plant=plant, model=model,
        design=LQ(Q=np.eye(5), R=1.0, frozen={"u[k-2]": 0.0, "u[k-3]": 0.0}),
        u_min=0.0, u_max=10.0, y_label="drum speed (rpm)", u_label="motor input (V)",
        r=r, y0=0.0, u0=0.0, d_out=d_out, d_in=np.zeros(T), noise_std=2.0, band=0.05,
        limits={"y_max": 1500.0},
    )


def bitumen_tank(reading: str = "corrected") -> Demonstrator:
    """Bitumen tank temperature loop (Section 4, Eqs. 37-39).

    y_k = -a_1(y_(k-3)) y_(k-1) + 0.063 u_(k-3), dt = 240 s, valve u in [0, 100] %.  LQ with
    Q = diag(5, 1, 20000, 1, 1), R = 1, P frozen at y = 30 C.  ``reading`` selects the quadratic
    coefficient of Eq. (37)(ii): ``"corrected"`` (0.1e-4, default; reproduces the paper's claims) or
    ``"as-printed"`` (0.1e-5; the open-loop pole -a_1 exceeds 1 above ~4 C and a heating-only valve
    cannot hold any temperature, see ``docs/bitumen-reading.md``).
    Scenario: steady at 140 C, setpoint 150 C after 2 h, a heat-loss load (-10 % valve equivalent,
    e.g. a cold feed) after 16 h; 30 h.  No measurement noise by default (the paper's claim is about
    the deterministic response: no overshoot); ``run(noise_std=0.1)`` adds PT100-like noise, which
    the loop passes on as ripple of about the noise level.  The self-ignition limit 220 C is in
    ``limits``.
    """
    a1 = bitumen_a1(reading)
    plant = SDPModel(a=[a1], b=[0.063], delay=3, dt=240.0, name=f"bitumen tank (Eq. 37, {reading})")
    y0 = 140.0
    u0 = float(y0 * (1.0 + plant.frozen(y=y0)[0][0]) / 0.063)  # steady valve opening at y0
    T = 450
    r = _steps(T, [(0, y0), (30, 150.0)])
    d_in = _steps(T, [(0, 0.0), (240, -10.0)])
    return Demonstrator(
        name="bitumen", plant=plant, model=plant,
        design=LQ(Q=np.diag([5.0, 1.0, 20000.0, 1.0, 1.0]), R=1.0, frozen={"y": 30.0}),
        u_min=0.0, u_max=100.0, y_label="bitumen temperature (C)", u_label="valve opening (%)",
        r=r, y0=y0, u0=min(max(u0, 0.0), 100.0), d_out=np.zeros(T), d_in=d_in, noise_std=0.0,
        band=0.05, limits={"self_ignition": 220.0}, notes=f"Eq. (37)(ii) reading: {reading}",
    )


def bitumen_heatup(reading: str = "corrected") -> Demonstrator:
    """Bitumen tank heat-up from ambient: 30 C -> 150 C with the valve limits (Section 4).

    The same plant, model and paper design as :func:`bitumen_tank`; the loop starts at 30 C with the
    valve shut and the setpoint steps to 150 C after 20 min, so a_1(y_(k-3)) of Eq. (37)(ii) moves
    over its whole range (the open-loop pole -a_1 goes from 1.027 at 30 C through 1 at 131 C to 0.973
    at 150 C: in the corrected reading the model is open-loop unstable, i.e. self-heating, between
    3.8 C and 131 C, and the heating-only valve cannot slow it down there).  A heat-loss load of -10 %
    valve follows after 20 h; 450 samples (30 h), no measurement noise.
    """
    d = bitumen_tank(reading)
    T = 450
    d.name = "bitumen-heatup"
    d.r = _steps(T, [(0, 30.0), (5, 150.0)])
    d.y0, d.u0 = 30.0, 0.0
    d.d_out, d.d_in = np.zeros(T), _steps(T, [(0, 0.0), (300, -10.0)])
    d.notes = f"heat-up 30 -> 150 C; Eq. (37)(ii) reading: {reading}"
    d.tune_at = 150.0  # experiments at the working temperature (below 131 C no steady state with u >= 0)
    return d


def reeling_full_range() -> Demonstrator:
    """Reeling machine across its full speed range with setpoint ramps (Section 5, Eq. 40).

    The same plant (input-dependent a_1, output-dependent b_3 of Eq. 40: the plant gain b_3 falls
    from 192 at rest to 104 at 1300 rpm, a_1 from 0.28 to -0.24 at full input), design model (Eq. 42)
    and paper design as :func:`reeling_machine`.  Scenario (dt = 0.5 s, 200 s): at rest until 5 s, a
    ramp to 1300 rpm (the top of the range reachable with u <= 10 V) over 30 s, held to 70 s, a ramp
    down to 200 rpm over 30 s, held to 130 s, a step to 700 rpm at 130 s, a -80 rpm output load at
    165 s; 2 rpm measurement noise.
    """
    d = reeling_machine()
    T = 400
    d.name = "reeling-fullrange"
    d.r = _ramps(T, [(0, 0.0), (10, 0.0), (70, 1300.0), (140, 1300.0), (200, 200.0), (259, 200.0),
                     (260, 700.0)])
    d.d_out = _steps(T, [(0, 0.0), (330, -80.0)])
    d.d_in = np.zeros(T)
    d.notes = "full speed range 0 -> 1300 -> 200 -> 700 rpm with ramps"
    return d


# ---------------------------------------------------------------------------------------------
# First-principles plants: continuous-time ODEs sampled under a zero-order hold
# ---------------------------------------------------------------------------------------------

#: classic Runge-Kutta (RK4) sub-steps per sample of the first-principles plants (default; see ODEPlant)
RK4_SUBSTEPS = 8


class ODEPlant:
    """A continuous-time plant dx/dt = f(x, u, d), y = g(x), sampled every ``dt`` under a zero-order hold.

    The interface :func:`pidplus.simulate`, :func:`pidplus.simulate_batch` (numpy path) and
    ``pidplus serve-plant`` step (the SDP-TF's ``output(Y, U)`` / ``lags`` contract):

    * ``output(Y, U)`` advances the state from t_(k-1) to t_k with the plant input held at
      ``U[1]`` = u_(k-1) (plus the input disturbance) and returns y_k = g(x(t_k)).  ``Y`` and ``U``
      may be (L,) or (L, N): N runs at once (the state is then (n_x, N)).  ``Y`` is not read: the
      state carries the past.
    * ``reset()`` forgets the state; the next ``output`` call starts the plant at the steady state
      of its first input ``U[1]`` (the simulation's u0), with the disturbance stream at its value for
      sample 0.  :func:`pidplus.simulate` and :func:`pidplus.simulate_batch` call ``reset()`` at the
      start of every run.
    * ``simulate(u, y0=None)`` is the open-loop response to an input sequence from the steady state
      at ``u[0]`` (the step/relay experiments of :mod:`pidplus.evaluation.baselines`).
    * ``disturbance``: an optional series (one value per sample, the last value held) of the
      plant's own disturbance stream (e.g. the buffer flow of the pH CSTR), read at the sample
      index counted from ``reset()``; ``None`` holds the nominal value.

    Integration: RK4 with ``substeps`` equal sub-steps per sample (default :data:`RK4_SUBSTEPS`; the
    pH CSTR 4: its fastest time constant, the 88 s residence time, is 23 sub-steps of 3.75 s); the
    tests check the sampled trajectories against ``scipy.integrate.solve_ivp`` (DOP853, rtol 1e-11)
    within 1e-7 (measured: 4.5e-8 pH, 2.1e-9 cm, 7.5e-9 C; the tank emptying towards h = 0,
    where sqrt(h) is not smooth, 2e-4 cm).  Hand-written RK4 rather than ``solve_ivp``: the batch
    path advances N runs with different inputs at once, one vectorised step for all of them, where
    ``solve_ivp`` needs one call per run and sample (measured on the pH CSTR, 8 runs, one sample,
    load average 8.5: 8 solve_ivp calls at rtol 1e-8 take 10 x the time of one batch RK4 step).
    """

    name = "ODE plant"
    dt = 1.0
    substeps = RK4_SUBSTEPS
    #: manipulated inputs and outputs (a multivariable plant: ``U[1]`` and y_k are then vectors)
    n_inputs = 1
    n_outputs = 1
    delay = 1
    #: output and input lags read by ``output`` (the simulators size their histories from them)
    lags = (1, 1)
    #: name and nominal value of the plant's own disturbance stream
    d_name = "d"
    d_nominal = 0.0
    #: (low, high) of the output and the input inside which the model is meant to be used
    y_range: tuple[float, float] = (-np.inf, np.inf)
    u_range: tuple[float, float] = (-np.inf, np.inf)

    def __init__(self, disturbance: Any = None, measured: bool = False) -> None:
        self.disturbance = None if disturbance is None else np.asarray(disturbance, dtype=float)
        #: the disturbance stream is a measured input (``inputs``): the simulation passes its series
        #: as ``v=`` and ``output(Y, U, V)`` reads it (``V[name][1]`` = v_(k-1) held over the sample)
        self.measured = bool(measured)
        self._x: np.ndarray | None = None
        self._k = 0

    @property
    def inputs(self) -> tuple[str, ...]:
        """The measured inputs: ``(d_name,)`` when the disturbance stream is measured, else ``()``."""
        return (self.d_name,) if self.measured else ()

    @property
    def input_lags(self) -> dict[str, int]:
        """Past samples of each measured input that :meth:`output` reads (v_(k-1))."""
        return {self.d_name: 1} if self.measured else {}

    # -- to be provided by a plant --------------------------------------------------------------
    def rhs(self, x: np.ndarray, u: np.ndarray, d: np.ndarray) -> np.ndarray:  # pragma: no cover
        """dx/dt for states x (n_x, ...) under input u and disturbance d (broadcast)."""
        raise NotImplementedError

    def measure(self, x: np.ndarray) -> np.ndarray:  # pragma: no cover
        """Return the output y = g(x)."""
        raise NotImplementedError

    def steady_state(self, u: Any, d: Any = None) -> np.ndarray:  # pragma: no cover
        """Return the equilibrium state for a constant input u (and disturbance d, default nominal)."""
        raise NotImplementedError

    # -- shared ---------------------------------------------------------------------------------
    def steady_output(self, u: Any, d: Any = None) -> Any:
        """Return the steady output for a constant input u: g(x_ss(u)) (the static curve)."""
        y = self.measure(self.steady_state(u, d))
        return float(y) if np.ndim(y) == 0 else y

    @property
    def disturbance_start(self) -> int | None:
        """First sample at which the disturbance stream moves (None: it never does).

        The simulators read it like the first change of ``d_in``/``d_out``: the metrics of the
        setpoint response (overshoot, settling) stop there.
        """
        if self.disturbance is None or self.disturbance.size == 0:
            return None
        moved = np.flatnonzero(self.disturbance != self.disturbance[0])
        return int(moved[0]) if moved.size else None

    def steady_input(self, y: float, d: Any = None) -> float:
        """Return the constant input whose steady output is y (brentq on the static curve, ``u_range``)."""
        from scipy.optimize import brentq

        lo, hi = self.u_range
        f = lambda u: float(self.steady_output(u, d)) - float(y)  # noqa: E731
        if not (np.isfinite(lo) and np.isfinite(hi)) or f(lo) * f(hi) > 0:
            raise ValueError(f"output {y:g} is no steady state for an input in {self.u_range} ({self.name})")
        return float(brentq(f, lo, hi, xtol=1e-12, rtol=1e-14))

    def d_at(self, k: int) -> float:
        """Return the disturbance stream at sample k (nominal without a series; the last value held)."""
        if self.disturbance is None or self.disturbance.size == 0:
            return float(self.d_nominal)
        return float(self.disturbance[min(max(k, 0), self.disturbance.size - 1)])

    def reset(self) -> None:
        """Forget the state: the next :meth:`output` starts at the steady state of its input."""
        self._x, self._k = None, 0

    def step_state(self, x: np.ndarray, u: Any, d: Any, dt: float | None = None) -> np.ndarray:
        """Advance states x over ``dt`` (default: one sample) with u and d held (RK4, Eq. ZOH)."""
        n_sub = int(getattr(self, "substeps", RK4_SUBSTEPS))
        h = (self.dt if dt is None else float(dt)) / n_sub
        ushape = np.shape(x)[1:] if self.n_inputs == 1 else (self.n_inputs, *np.shape(x)[1:])
        u = np.broadcast_to(np.asarray(u, dtype=float), ushape)
        d = np.broadcast_to(np.asarray(d, dtype=float), np.shape(x)[1:])
        for _ in range(n_sub):
            k1 = self.rhs(x, u, d)
            k2 = self.rhs(x + 0.5 * h * k1, u, d)
            k3 = self.rhs(x + 0.5 * h * k2, u, d)
            k4 = self.rhs(x + h * k3, u, d)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return x

    # -- the plant's own sampled linearisation (issue 26: margins judged on the plant) -------------
    def sampled_linearisation(self, u: Any, d: Any = None,
                              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Return (A_d, B_d, C_d, D_d): the plant's sampled linearisation at the steady state of ``u``.

        ``x_(k+1) = x_ss + A_d (x_k - x_ss) + B_d (u_k - u)`` and ``y_k = y_ss + C_d (x_k - x_ss)
        + D_d (u_k - u)``, to first order, under the zero-order hold and the plant's own integration
        (:meth:`step_state`, one sample of RK4), i.e. exactly the map the simulations step.  Central
        differences of :meth:`step_state` and :meth:`measure` around :meth:`steady_state` (``d``:
        the disturbance stream, default nominal), step ``cbrt(eps) max(|x_i|, 1e-8)`` per state
        (relative truncation and round-off errors about 1e-10; checked against the continuous
        Jacobian sampled by ``scipy.signal.cont2discrete`` and the analytic poles,
        ``tests/test_plant_margins.py``).  ``measure`` reads only x, so ``D_d`` is zero; it is
        returned for the general (A, B, C, D) contract.  A multivariable plant gives B (n_x, n_u),
        C (n_y, n_x).
        """
        dd = float(self.d_nominal if d is None else d)
        ua = np.atleast_1d(np.asarray(u, dtype=float)).ravel()
        uu: Any = float(ua[0]) if self.n_inputs == 1 else ua
        x0 = np.asarray(self.steady_state(uu, dd), dtype=float).ravel()
        nx, nu = x0.size, ua.size
        saved = self.__dict__.get("_last_ph")  # measure() may keep a warm start: leave it as it was
        rel = float(np.finfo(float).eps) ** (1.0 / 3.0)
        hx = rel * np.maximum(np.abs(x0), 1e-8)
        hu = rel * np.maximum(np.abs(ua), 1e-8)
        X = np.concatenate([x0[:, None] + np.diag(hx), x0[:, None] - np.diag(hx),
                            np.repeat(x0[:, None], 2 * nu, axis=1)], axis=1)
        U = np.concatenate([np.repeat(ua[:, None], 2 * nx, axis=1), ua[:, None] + np.diag(hu),
                            ua[:, None] - np.diag(hu)], axis=1)
        try:
            Xn = np.asarray(self.step_state(X, U[0] if self.n_inputs == 1 else U, dd), dtype=float)
            Y = np.atleast_2d(np.asarray(self.measure(X[:, : 2 * nx]), dtype=float))
        finally:
            if saved is None:
                self.__dict__.pop("_last_ph", None)
            else:
                self.__dict__["_last_ph"] = saved
        A = (Xn[:, :nx] - Xn[:, nx: 2 * nx]) / (2.0 * hx)
        B = (Xn[:, 2 * nx: 2 * nx + nu] - Xn[:, 2 * nx + nu:]) / (2.0 * hu)
        C = (Y[:, :nx] - Y[:, nx:]) / (2.0 * hx)
        return A, B, C, np.zeros((C.shape[0], nu))

    def equilibria(self, ys: Sequence[float], d: Any = None) -> list[tuple[float, float]]:
        """Return the (u, y) equilibria of the outputs ``ys`` (:meth:`steady_input`; unreachable skipped)."""
        out = []
        for y in ys:
            try:
                out.append((self.steady_input(float(y), d), float(y)))
            except ValueError:
                continue
        return out

    def output(self, Y: Any, U: Any, V: Any = None) -> Any:
        """y_k after one sample with the input held at U[1] = u_(k-1) (see the class docstring).

        A plant with a measured disturbance (``measured=True``) takes it from ``V[d_name][1]`` =
        v_(k-1), held over [t_(k-1), t_k] like the input (the ``disturbance`` series is then not read).
        """
        u = np.asarray(U, dtype=float)[1]
        if self.measured:
            if V is None or self.d_name not in V:
                raise ValueError(f"{self.name}: the disturbance {self.d_name!r} is a measured input; pass "
                                 f"its series as v={{'{self.d_name}': ...}}")
            dk: Any = float(np.asarray(V[self.d_name], dtype=float)[1])
        if self._x is None:  # first call after reset: steady at the starting input
            self._x = np.asarray(self.steady_state(u, dk if self.measured else self.d_at(0)), dtype=float)
            self._k = 0
        else:
            self._k += 1
            self._x = self.step_state(self._x, u, dk if self.measured else self.d_at(self._k))
        y = self.measure(self._x)
        return float(y) if np.ndim(y) == 0 else y

    def simulate(self, u: ArrayLike, y0: ArrayLike | None = None) -> np.ndarray:
        """Open-loop response to ``u`` (T,) or (T, N) from the steady state at ``u[0]``.

        A multivariable plant (``n_inputs`` > 1) takes ``u`` of shape (T, n_inputs) and returns
        (T, n_outputs).  A plant whose disturbance is measured needs the closed-loop simulator's
        ``v=`` (or use ``measured=False`` with the ``disturbance`` series).

        y_k is the output at t_k with u_(k-1) applied over [t_(k-1), t_k] (y_0 steady); ``y0`` is
        accepted for the SDP-TF signature and not used (the state starts at the steady state).
        """
        ua = np.asarray(u, dtype=float)
        if ua.ndim not in (1, 2) or ua.shape[0] == 0 or not np.all(np.isfinite(ua)):
            raise ValueError(f"u must be a finite, non-empty array of shape (T,) or (T, N), got {ua.shape}")
        if self.n_inputs > 1 and (ua.ndim != 2 or ua.shape[1] != self.n_inputs):
            raise ValueError(f"u must have shape (T, {self.n_inputs}) for the {self.n_inputs} inputs of "
                             f"{self.name}, got {ua.shape}")
        self.reset()
        y = np.empty((ua.shape[0], self.n_outputs) if self.n_inputs > 1 else ua.shape)
        prev = ua[0]
        for k in range(ua.shape[0]):
            y[k] = self.output(None, np.stack([prev, prev]))
            prev = ua[k]
        self.reset()
        return y


def _newton_increasing(f: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], lo: float, hi: float,
                       x0: np.ndarray, tol: float = 1e-12, max_iter: int = 200) -> np.ndarray:
    """Root of an increasing f on [lo, hi], element-wise: Newton steps safeguarded by bisection.

    ``f(x)`` returns (f, f').  Each iteration narrows the bracket with the sign of f; a Newton step
    that leaves the bracket (or is not finite) is replaced by its midpoint, so the iteration cannot
    diverge and ends within ``tol`` of the root (checked against brentq in tests/test_plants_ode.py).
    Warm-started from the last sample's pH it takes 2-3 steps instead of 48 halvings.
    """
    x = np.clip(np.array(x0, dtype=float), lo, hi)
    a = np.full(x.shape, float(lo))
    b = np.full(x.shape, float(hi))
    for _ in range(max_iter):
        fx, dfx = f(x)
        pos = fx > 0.0
        b = np.where(pos, x, b)
        a = np.where(pos, a, x)
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = x - fx / dfx
        bad = ~np.isfinite(xn) | (xn < a) | (xn > b)
        xn = np.where(bad, 0.5 * (a + b), xn)
        done = np.all(np.abs(xn - x) <= tol) or np.all(b - a <= tol)
        x = xn
        if done:
            break
    return x


#: Henson & Seborg (1994), Table I: the nominal pH neutralisation CSTR (acid HNO3, buffer NaHCO3,
#: base NaOH); flows in ml/s, concentrations in mol/l, lengths in cm
PH_PARAMETERS: dict[str, float] = {
    "A": 207.0, "z": 11.5, "n": 0.607, "pK1": 6.35, "pK2": 10.25, "pKw": 14.0,
    "Wa1": 3.0e-3, "Wa2": -3.0e-2, "Wa3": -3.05e-3, "Wb1": 0.0, "Wb2": 3.0e-2, "Wb3": 5.0e-5,
    "q1": 16.6, "q2": 0.55, "q3": 15.6, "h": 14.0,
}


class PHCSTR(ODEPlant):
    """pH neutralisation CSTR of Hall & Seborg (1989) / Henson & Seborg (1994) (``docs/plants.md``).

    Streams: acid q1 (HNO3), buffer q2 (NaHCO3), base q3 (NaOH with a trace of NaHCO3) into a tank of
    area A whose outflow is q4 = Cv (h + z)^n.  States x = (W_a4, W_b4, h): the reaction invariants
    of the effluent and the level (Eqs. P1-P3 of docs/plants.md):

        A h dW_a4/dt = q1 (W_a1 - W_a4) + q2 (W_a2 - W_a4) + q3 (W_a3 - W_a4)          (P1)
        A h dW_b4/dt = q1 (W_b1 - W_b4) + q2 (W_b2 - W_b4) + q3 (W_b3 - W_b4)          (P2)
        A   dh/dt    = q1 + q2 + q3 - Cv (h + z)^n                                      (P3)

    The output is the pH, the root of the titration equation (P4) at every sample:

        W_a4 + 10^(pH-pKw) + W_b4 (1 + 2*10^(pH-pK2)) / (1 + 10^(pK1-pH) + 10^(pH-pK2)) - 10^(-pH) = 0

    The input u is the base flow q3 (ml/s); the plant's own disturbance stream is the buffer flow
    q2 (``disturbance_stream="q2"``, nominal 0.55 ml/s) or the acid flow q1 (``"q1"``, 16.6 ml/s).
    Cv is set so the nominal flows hold the nominal level h = 14 cm (Cv = 4.586 ml/s/cm^n).  The
    model holds while the level is above the outlet: q1 + q2 + q3 > Cv z^n (q3 > 3.05 ml/s nominal);
    ``u_range`` is (4, 40) ml/s.
    """

    name = "pH neutralisation CSTR (Henson & Seborg 1994)"
    substeps = 4
    #: below q3 = Cv z^n - q1 - q2 = 3.05 ml/s the steady level would fall under the outlet (h < 0)
    u_range = (4.0, 40.0)
    y_range = (3.0, 11.0)

    def __init__(self, dt: float = 15.0, disturbance: Any = None, disturbance_stream: str = "q2",
                 measured: bool = False, **parameters: float) -> None:
        super().__init__(disturbance, measured)
        unknown = set(parameters) - set(PH_PARAMETERS)
        if unknown:
            raise ValueError(f"unknown pH CSTR parameters {sorted(unknown)}; known: {sorted(PH_PARAMETERS)}")
        if disturbance_stream not in ("q1", "q2"):
            raise ValueError(f"disturbance_stream must be 'q1' (acid) or 'q2' (buffer), "
                             f"got {disturbance_stream!r}")
        self.p = dict(PH_PARAMETERS, **parameters)
        self.dt = float(dt)
        self.d_name = disturbance_stream
        self.d_nominal = self.p[disturbance_stream]
        p = self.p
        self.Cv = (p["q1"] + p["q2"] + p["q3"]) / (p["h"] + p["z"]) ** p["n"]

    def _flows(self, u: Any, d: Any) -> tuple[Any, Any]:
        """(q1, q2) with the disturbance stream replaced by d."""
        return (d, self.p["q2"]) if self.d_name == "q1" else (self.p["q1"], d)

    def rhs(self, x: np.ndarray, u: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Eqs. (P1)-(P3)."""
        p = self.p
        q1, q2 = self._flows(u, d)
        q3 = np.maximum(u, 0.0)  # a flow cannot be negative
        wa, wb, h = x[0], x[1], np.maximum(x[2], 1e-6)
        Ah = p["A"] * h
        dwa = (q1 * (p["Wa1"] - wa) + q2 * (p["Wa2"] - wa) + q3 * (p["Wa3"] - wa)) / Ah
        dwb = (q1 * (p["Wb1"] - wb) + q2 * (p["Wb2"] - wb) + q3 * (p["Wb3"] - wb)) / Ah
        dh = (q1 + q2 + q3 - self.Cv * (h + p["z"]) ** p["n"]) / p["A"]
        if np.shape(dwa) == np.shape(dwb) == np.shape(dh):  # the common case (step_state broadcasts u, d)
            return np.array((dwa, dwb, dh))
        return np.stack(np.broadcast_arrays(dwa, dwb, dh))

    def titration(self, pH: Any, wa: Any, wb: Any) -> Any:
        """Left side of the titration equation (P4); increasing in pH, zero at the effluent's pH."""
        p = self.p
        return (wa + 10.0 ** (pH - p["pKw"])
                + wb * (1.0 + 2.0 * 10.0 ** (pH - p["pK2"]))
                / (1.0 + 10.0 ** (p["pK1"] - pH) + 10.0 ** (pH - p["pK2"]))
                - 10.0 ** (-pH))

    def titration_slope(self, pH: Any, wa: Any, wb: Any) -> Any:
        """Return d/dpH of the left side of (P4) (positive: the left side increases with the pH)."""
        p, ln10 = self.p, np.log(10.0)
        e2, e1 = 10.0 ** (pH - p["pK2"]), 10.0 ** (p["pK1"] - pH)
        num, den = 1.0 + 2.0 * e2, 1.0 + e1 + e2
        dnum, dden = 2.0 * ln10 * e2, ln10 * (e2 - e1)
        return ln10 * (10.0 ** (pH - p["pKw"]) + 10.0 ** (-pH)) + wb * (dnum * den - num * dden) / den**2

    def ph(self, wa: Any, wb: Any, guess: Any = 7.0) -> Any:
        """Return the pH of the invariants: the root of (P4) in [-2, 16] (within 1e-12 pH).

        Newton's method safeguarded by bisection (:func:`_newton_increasing`), vectorised over runs
        (scipy's brentq is scalar only); ``guess`` is the start (the last sample's pH in simulation).
        """
        wa, wb = np.broadcast_arrays(np.asarray(wa, dtype=float), np.asarray(wb, dtype=float))
        x0 = np.broadcast_to(np.asarray(guess, dtype=float), wa.shape)

        def f(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return self.titration(v, wa, wb), self.titration_slope(v, wa, wb)

        return _newton_increasing(f, -2.0, 16.0, x0)

    def measure(self, x: np.ndarray) -> np.ndarray:
        """Return the pH of the effluent, Eq. (P4) (warm-started from the last pH computed)."""
        last = getattr(self, "_last_ph", None)
        guess = last if last is not None and np.shape(last) == np.shape(x[0]) else 7.0
        y = self.ph(x[0], x[1], guess)
        self._last_ph = y
        return y

    def steady_state(self, u: Any, d: Any = None) -> np.ndarray:
        """Equilibrium of (P1)-(P3): flow-weighted invariants, level from q4 = q1 + q2 + q3."""
        p = self.p
        q1, q2 = self._flows(u, self.d_nominal if d is None else d)
        q3 = np.maximum(np.asarray(u, dtype=float), 0.0)
        q = q1 + q2 + q3
        wa = (q1 * p["Wa1"] + q2 * p["Wa2"] + q3 * p["Wa3"]) / q
        wb = (q1 * p["Wb1"] + q2 * p["Wb2"] + q3 * p["Wb3"]) / q
        h = (q / self.Cv) ** (1.0 / p["n"]) - p["z"]
        return np.stack(np.broadcast_arrays(wa, wb, h)).astype(float)

    def residence_time(self, u: Any, d: Any = None) -> Any:
        """Return A h / q4 at the steady state of u (s): the time constant of (P1)-(P2)."""
        x = self.steady_state(u, d)
        q1, q2 = self._flows(u, self.d_nominal if d is None else d)
        return self.p["A"] * x[2] / (q1 + q2 + np.maximum(np.asarray(u, float), 0.0))

    def steady_input(self, pH: float, d: Any = None) -> float:
        """Return the base flow q3 whose steady effluent has this pH (inverse titration curve, brentq)."""
        from scipy.optimize import brentq

        lo, hi = 1e-9, 1e4
        f = lambda q3: float(self.steady_output(q3, d)) - pH  # noqa: E731
        if f(lo) > 0 or f(hi) < 0:
            raise ValueError(f"pH {pH} is not reachable with a base flow in [0, {hi:g}] ml/s")
        return float(brentq(f, lo, hi, xtol=1e-12, rtol=1e-14))


class TorricelliTank(ODEPlant):
    """A tank with free (Torricelli) outflow: A dh/dt = q_in - a sqrt(2 g h)   (T1, docs/plants.md).

    Input u = q_in (cm^3/s), output y = h (cm); default area and outlet of the lower tanks of
    Johansson's quadruple tank (A = 28 cm^2, a = 0.071 cm^2, g = 981 cm/s^2).  Steady level
    h = (q / (a sqrt(2 g)))^2 (T2); local time constant 2 A h / q = (A/a) sqrt(2 h / g) (T3).
    """

    name = "Torricelli tank"
    u_range = (0.0, 20.0)
    y_range = (0.0, 40.0)

    def __init__(self, dt: float = 5.0, A: float = 28.0, a: float = 0.071, g: float = 981.0,
                 disturbance: Any = None, measured: bool = False) -> None:
        super().__init__(disturbance, measured)
        self.dt, self.A, self.a, self.g = float(dt), float(A), float(a), float(g)
        self.d_name = "q_leak"  # an extra outflow (cm^3/s), nominal 0

    def rhs(self, x: np.ndarray, u: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Eq. (T1), the disturbance an extra outflow."""
        h = np.maximum(x[0], 0.0)
        return ((np.maximum(u, 0.0) - d - self.a * np.sqrt(2.0 * self.g * h)) / self.A)[None]

    def measure(self, x: np.ndarray) -> np.ndarray:
        """Return the level h (cm)."""
        return np.maximum(x[0], 0.0)

    def steady_state(self, u: Any, d: Any = None) -> np.ndarray:
        """Eq. (T2)."""
        q = np.maximum(np.asarray(u, dtype=float) - (0.0 if d is None else d), 0.0)
        return np.asarray((q / (self.a * np.sqrt(2.0 * self.g))) ** 2, dtype=float)[None]


class CoupledTanks(ODEPlant):
    """Two Torricelli tanks in series: the inflow fills the upper tank, which drains into the lower one.

        A1 dh1/dt = q_in - a1 sqrt(2 g h1)                            (C1)
        A2 dh2/dt = a1 sqrt(2 g h1) - a2 sqrt(2 g h2) - q_leak

    Input u = q_in (cm^3/s), output y = h2, the lower level (cm); the disturbance an extra outflow of
    the lower tank.  Steady levels h_i = ((q - [i = 2] q_leak) / (a_i sqrt(2 g)))^2 (C2); local time
    constants (A_i / a_i) sqrt(2 h_i / g) (C3): a second-order plant whose both poles move with the
    level.  Defaults: tanks 1 and 2 of Johansson's quadruple tank (A1 = 28, A2 = 32 cm^2, a1 =
    0.071, a2 = 0.057 cm^2, g = 981 cm/s^2; K. H. Johansson, IEEE Trans. Control Systems Technology
    8(3), 2000), stacked as the SISO coupled-tank rig; dt = 5 s.  A plant held back from the tuning
    of the issue-26 defaults (docs/evaluation.md).
    """

    name = "coupled tanks"
    u_range = (0.0, 20.0)
    y_range = (0.0, 60.0)

    def __init__(self, dt: float = 5.0, A1: float = 28.0, A2: float = 32.0, a1: float = 0.071,
                 a2: float = 0.057, g: float = 981.0, disturbance: Any = None,
                 measured: bool = False) -> None:
        super().__init__(disturbance, measured)
        self.dt, self.A1, self.A2 = float(dt), float(A1), float(A2)
        self.a1, self.a2, self.g = float(a1), float(a2), float(g)
        self.d_name = "q_leak"  # an extra outflow of the lower tank (cm^3/s), nominal 0

    def rhs(self, x: np.ndarray, u: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Eq. (C1), the disturbance an extra outflow of the lower tank."""
        h1, h2 = np.maximum(x[0], 0.0), np.maximum(x[1], 0.0)
        q12 = self.a1 * np.sqrt(2.0 * self.g * h1)
        return np.stack([(np.maximum(u, 0.0) - q12) / self.A1,
                         (q12 - d - self.a2 * np.sqrt(2.0 * self.g * h2)) / self.A2])

    def measure(self, x: np.ndarray) -> np.ndarray:
        """Return the lower level h2 (cm)."""
        return np.maximum(x[1], 0.0)

    def steady_state(self, u: Any, d: Any = None) -> np.ndarray:
        """Eq. (C2)."""
        q = np.maximum(np.asarray(u, dtype=float), 0.0)
        q2 = np.maximum(q - (0.0 if d is None else d), 0.0)
        r = np.sqrt(2.0 * self.g)
        return np.stack([(q / (self.a1 * r)) ** 2, (q2 / (self.a2 * r)) ** 2]).astype(float)

    def time_constants(self, u: Any) -> np.ndarray:
        """Eq. (C3): the local time constants (s) of the two tanks at the steady state of u."""
        h = self.steady_state(u)
        return np.array([self.A1 / self.a1, self.A2 / self.a2]) * np.sqrt(2.0 * h / self.g)


class ExothermicCSTR(ODEPlant):
    """A jacketed CSTR with a first-order exothermic reaction A -> B, its temperature set by the coolant.

        dC/dt = (q / V) (C_f - C) - k0 exp(-E / (R T)) C                                    (R1)
        dT/dt = (q / V) (T_f - T) + J k0 exp(-E / (R T)) C + beta (T_c - T)

    with J = -dH / (rho c_p) and beta = UA / (V rho c_p).  Input u = T_c, the coolant temperature
    (K); output y = T, the reactor temperature (K); the disturbance stream the feed temperature
    T_f (K).  The steady state solves (R2): C = (q/V) C_f / (q/V + k(T)) and
    T_c = T - ((q/V) (T_f - T) + J k(T) C) / beta, an explicit T_c(T); this class keeps the cold
    (low-conversion) branch, the smallest T whose T_c(T) is the input, which exists up to the
    ignition point, the turning point of T_c(T) (T_c = 303.2 K, T = 336 K with the defaults; above
    it only the ignited branch is left).  Towards it the static gain dT/dT_c grows without bound and
    the slower pole approaches 1: a plant whose gain and speed both move with the operating point,
    and not an SDP-TF.  Defaults: the CSTR benchmark of Henson and Seborg (M. A. Henson and D. E.
    Seborg, *Nonlinear Process Control*, Prentice Hall, 1997, ch. 1; the parameters of Morningred
    et al., Chem. Eng. Sci. 47(4), 1992, with E/R = 8 750 K): q = 100 L/min, V = 100 L,
    C_f = 1 mol/L, T_f = 350 K, k0 = 7.2e10 1/min, dH = -5e4 J/mol, rho = 1 000 g/L,
    c_p = 0.239 J/(g K), UA = 5e4 J/(min K); here in seconds, dt = 5 s.  A plant held back from the
    choice of the issue-26 one-command options (docs/evaluation.md).
    """

    name = "exothermic CSTR"
    u_range = (280.0, 302.0)
    y_range = (290.0, 340.0)

    def __init__(self, dt: float = 5.0, q: float = 100.0, V: float = 100.0, C_f: float = 1.0,
                 T_f: float = 350.0, k0: float = 7.2e10, E_R: float = 8750.0, dH: float = -5e4,
                 rho: float = 1000.0, c_p: float = 0.239, UA: float = 5e4, disturbance: Any = None,
                 measured: bool = False) -> None:
        super().__init__(disturbance, measured)
        self.dt = float(dt)
        # per second (the benchmark's constants are per minute)
        self.qV, self.C_f, self.k0, self.E_R = q / V / 60.0, float(C_f), float(k0) / 60.0, float(E_R)
        self.J, self.beta = -float(dH) / (rho * c_p), float(UA) / (V * rho * c_p) / 60.0
        self.d_name, self.d_nominal = "T_f", float(T_f)

    def rate(self, T: Any) -> Any:
        """k(T) = k0 exp(-E / (R T)) (1/s)."""
        return self.k0 * np.exp(-self.E_R / np.asarray(T, dtype=float))

    def rhs(self, x: np.ndarray, u: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Eq. (R1), the disturbance the feed temperature."""
        C, T = x[0], x[1]
        r = self.rate(T) * C
        return np.stack([self.qV * (self.C_f - C) - r, self.qV * (d - T) + self.J * r + self.beta * (u - T)])

    def measure(self, x: np.ndarray) -> np.ndarray:
        """Return the reactor temperature T (K)."""
        return x[1]

    def coolant_for(self, T: Any, d: Any = None) -> Any:
        """Eq. (R2): the coolant temperature whose steady state is the reactor temperature T."""
        T = np.asarray(T, dtype=float)
        tf = self.d_nominal if d is None else float(d)
        k = self.rate(T)
        C = self.qV * self.C_f / (self.qV + k)
        return T - (self.qV * (tf - T) + self.J * k * C) / self.beta

    def steady_state(self, u: Any, d: Any = None) -> np.ndarray:
        """Eq. (R2) on the cold branch: the smallest T with coolant_for(T) = u (brentq on a grid bracket)."""
        from scipy.optimize import brentq

        grid = np.linspace(250.0, 500.0, 2501)
        g = self.coolant_for(grid, d)
        us = np.atleast_1d(np.asarray(u, dtype=float))
        Ts = np.empty(us.shape)
        for i, uv in np.ndenumerate(us):
            s = g - uv
            j = np.flatnonzero(np.sign(s[:-1]) != np.sign(s[1:]))
            if j.size == 0:
                raise ValueError(f"coolant temperature {uv:g} K has no steady state in T = 250-500 K "
                                 f"({self.name})")
            a, b = grid[j[0]], grid[j[0] + 1]
            Ts[i] = brentq(lambda T, uv=uv: float(self.coolant_for(T, d)) - uv, a, b, xtol=1e-13, rtol=1e-15)
        k = self.rate(Ts)
        C = self.qV * self.C_f / (self.qV + k)
        out = np.stack([C, Ts]).astype(float)
        return out[:, 0] if np.ndim(u) == 0 else out

    def ignition(self, d: Any = None) -> tuple[float, float]:
        """Return the turning point of the cold branch: (T_c, T) above which it no longer exists."""
        grid = np.linspace(250.0, 500.0, 25001)
        g = self.coolant_for(grid, d)
        j = int(np.argmax(np.diff(g) < 0))
        return float(g[j]), float(grid[j])


class HeatExchanger(ODEPlant):
    """A lumped heat exchanger: product flow through a hold-up heated by a hot side (H1, docs/plants.md).

        M c dT/dt = w c (T_in - T) + UA (T_h - T)

    Input u = w, the product flow (kg/s); output y = T, the outlet temperature (C).  Steady state
    T = (w T_in + k T_h) / (w + k) with k = UA / c (H2); time constant M / (w + k) (H3): it
    scales with 1/(flow + k), from 67 s at 0.1 kg/s to 22 s at 0.7 kg/s with the defaults
    (M = 20 kg, c = 4.18 kJ/(kg K), UA = 0.836 kW/K, T_in = 20 C, T_h = 120 C).  The disturbance
    stream is the inlet temperature T_in.
    """

    name = "heat exchanger (lumped)"
    u_range = (0.05, 1.0)
    y_range = (20.0, 120.0)

    def __init__(self, dt: float = 2.0, M: float = 20.0, c: float = 4.18, UA: float = 0.836,
                 T_in: float = 20.0, T_h: float = 120.0, disturbance: Any = None,
                 measured: bool = False) -> None:
        super().__init__(disturbance, measured)
        self.dt, self.M, self.c, self.UA, self.T_h = float(dt), float(M), float(c), float(UA), float(T_h)
        self.d_name, self.d_nominal = "T_in", float(T_in)

    @property
    def k(self) -> float:
        """UA / c (kg/s): the hot side's equivalent flow."""
        return self.UA / self.c

    def rhs(self, x: np.ndarray, u: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Eq. (H1), the disturbance the inlet temperature."""
        w = np.maximum(u, 0.0)
        return ((w * (d - x[0]) + self.k * (self.T_h - x[0])) / self.M)[None]

    def measure(self, x: np.ndarray) -> np.ndarray:
        """Return the outlet temperature (C)."""
        return x[0]

    def steady_state(self, u: Any, d: Any = None) -> np.ndarray:
        """Eq. (H2)."""
        w = np.maximum(np.asarray(u, dtype=float), 0.0)
        t_in = self.d_nominal if d is None else d
        return np.asarray((w * t_in + self.k * self.T_h) / (w + self.k), dtype=float)[None]

    def time_constant(self, u: Any) -> Any:
        """M / (w + k) (s), Eq. (H3)."""
        return self.M / (np.maximum(np.asarray(u, float), 0.0) + self.k)

    def miso_model(self, u: float, *, measured: bool = True, dt: float | None = None) -> SDPModel:
        """Return the linearisation at the equilibrium of flow u, sampled exactly (ZOH), as an SDP-TF (H4).

            T_k = p T_(k-1) + b w_(k-1) + c T_in,(k-1) + offset,   p = e^(-dt (w0 + k) / M),
            b = (1 - p)(T_in0 - T0) / (w0 + k),   c = (1 - p) w0 / (w0 + k),
            offset = (1 - p) T0 - b w0 - c T_in0

        with T_in the measured input ``"T_in"`` (``measured=True``), or folded into the offset at its
        nominal value (``measured=False``: the same model for a design without feedforward).
        """
        ts = self.dt if dt is None else float(dt)
        w0, tin0 = float(u), float(self.d_nominal)
        T0 = float(self.steady_output(w0))
        p = math.exp(-ts * (w0 + self.k) / self.M)
        b = (1.0 - p) * (tin0 - T0) / (w0 + self.k)
        c = (1.0 - p) * w0 / (w0 + self.k)
        off = (1.0 - p) * T0 - b * w0 - c * tin0
        if measured:
            return SDPModel(a=[-p], b=[b], delay=1, dt=ts, offset=off, name=f"heat exchanger at w = {w0:g}",
                            inputs={self.d_name: {"b": [c], "delay": 1}})
        return SDPModel(a=[-p], b=[b], delay=1, dt=ts, offset=off + c * tin0,
                        name=f"heat exchanger at w = {w0:g} (T_in at {tin0:g} C)")


# ---------------------------------------------------------------------------------------------
# Multivariable plants (issue 22): Wood-Berry column, quadruple tank
# ---------------------------------------------------------------------------------------------
def fopdt_zoh(K: float, tau: float, theta: float, dt: float) -> tuple[float, np.ndarray]:
    """Exact zero-order-hold discretisation of K e^(-theta s) / (tau s + 1) (Eq. W2 of docs/plants.md).

    With theta = m dt + eps (m integer, 0 <= eps < dt) and p = e^(-dt/tau) the sampled element is

        y_k = p y_(k-1) + b_(m+1) u_(k-m-1) + b_(m+2) u_(k-m-2),
        b_(m+1) = K (1 - e^(-(dt - eps)/tau)),   b_(m+2) = K (e^(-(dt - eps)/tau) - p)

    (the modified z-transform of a first-order lag; b_(m+2) = 0 for a delay that is a whole number of
    samples).

    Returns
    -------
    p : float
        The pole e^(-dt/tau).
    b : ndarray
        b_1.. b_(m+2) with leading zeros for the delay (the SDP-TF ``b`` convention).
    """
    if not (tau > 0 and dt > 0 and theta >= 0):
        raise ValueError(f"fopdt_zoh needs tau > 0, dt > 0, theta >= 0; got tau={tau!r}, dt={dt!r}, "
                         f"theta={theta!r}")
    m = int(np.floor(theta / dt + 1e-12))
    eps = max(theta - m * dt, 0.0)
    if eps < 1e-12 * dt:
        eps = 0.0
    p = float(np.exp(-dt / tau))
    q = float(np.exp(-(dt - eps) / tau))
    b = np.zeros(m + 2)
    b[m] = K * (1.0 - q)
    b[m + 1] = K * (q - p)
    if b[m + 1] == 0.0:
        b = b[: m + 1]
    return p, b


def _mimo_of(a: Sequence[Any], b: Sequence[Sequence[Any]], dt: float, outputs: Sequence[str],
             inputs: Sequence[str], *, offsets: Sequence[Any] | None = None,
             disturbances: Mapping[str, Sequence[np.ndarray]] | None = None, name: str | None = None) -> Any:
    """Build a :class:`pidplus.model.MIMOModel` from coefficients (``b[i][j]`` b_1.. with leading zeros).

    Output i's primary u is ``inputs[i]``; the other inputs (and the disturbances) are its measured
    inputs, each with its delay (the first non-zero coefficient) and its numerator from there.  A
    coefficient is a number or an expression (a state-dependent parameter).
    """
    from pidplus.model._mimo import MIMOModel

    def zero(c: Any) -> bool:
        return not isinstance(c, str) and float(c) == 0.0

    def split(coef: Any) -> tuple[list[Any], int]:
        cs = list(coef)
        nz = [n for n, c in enumerate(cs) if not zero(c)]
        d = nz[0] + 1 if nz else 1
        return [c if isinstance(c, str) else float(c) for c in cs[d - 1:]] or [0.0], d

    def val(c: Any) -> Any:
        return c if isinstance(c, str) else float(c)

    models = {}
    for i, out in enumerate(outputs):
        bu, du = split(b[i][i])
        meas: dict[str, dict[str, Any]] = {}
        for j, inp in enumerate(inputs):
            if j != i and not all(zero(c) for c in b[i][j]):
                bj, dj = split(b[i][j])
                meas[inp] = {"b": bj, "delay": dj}
        for dname, cols in (disturbances or {}).items():
            bj, dj = split(cols[i])
            meas[dname] = {"b": bj, "delay": dj}
        models[out] = SDPModel(a=[val(v) for v in a[i]], b=bu, delay=du, dt=dt,
                               offset=0.0 if offsets is None else val(offsets[i]), name=f"{name}: {out}",
                               inputs=meas or None)
    return MIMOModel(models, list(inputs), name=name)


class FOPDTMatrix:
    """A multivariable plant of first-order-plus-dead-time elements, sampled exactly under a ZOH.

    y_i(s) = sum_j G_ij(s) u_j(s) + Gd_i(s) d(s),  G_ij = K_ij e^(-theta_ij s) / (tau_ij s + 1)
    (Eq. W1 of docs/plants.md), every element discretised by :func:`fopdt_zoh` (Eq. W2), so the
    sampled outputs equal the continuous model's at the sampling instants for inputs held over each
    sample.  The state is one first-order state per element and a shift register per input
    (:meth:`ss`: x_k = A x_(k-1) + B w_(k-1), y_k = C x_k, w = (u_1..u_q, d)).

    The plant contract of the multivariable simulation (as :class:`ODEPlant`'s, with vectors):
    ``reset()``; ``output(Y, U)`` advances one sample with ``U[1]`` = u_(k-1) (shape (q,)) held and
    returns y_k (shape (p,)); the first call after ``reset()`` starts at the steady state of that
    input; ``disturbance`` is the series of the disturbance input d (the last value held; ``None``:
    0, the model is in deviation variables).
    """

    name = "FOPDT matrix"
    d_name = "d"
    d_nominal = 0.0
    delay = 1
    lags = (1, 1)

    def __init__(self, G: Any, Gd: Any = None, dt: float = 1.0, *, input_names: Any = None,
                 output_names: Any = None, disturbance: Any = None) -> None:
        self.G = [[tuple(float(v) for v in e) for e in row] for row in G]
        p, q = len(self.G), len(self.G[0]) if self.G else 0
        if p == 0 or any(len(row) != q for row in self.G) or any(len(e) != 3 for row in self.G for e in row):
            raise ValueError("G must be a non-empty matrix of (K, tau, theta) elements")
        self.Gd = None if Gd is None else [tuple(float(v) for v in e) for e in Gd]
        if self.Gd is not None and len(self.Gd) != p:
            raise ValueError(f"Gd must have one (K, tau, theta) element per output ({p}), got {len(self.Gd)}")
        self.dt = float(dt)
        self.n_outputs, self.n_inputs = p, q
        self.input_names = tuple(input_names or (f"u{j + 1}" for j in range(q)))
        self.output_names = tuple(output_names or (f"y{i + 1}" for i in range(p)))
        self.disturbance = None if disturbance is None else np.asarray(disturbance, dtype=float)
        self._A, self._B, self._C = self._realise()
        self._x: np.ndarray | None = None
        self._k = 0

    # -- the exact sampled model ----------------------------------------------------------------
    def element(self, i: int, j: int) -> tuple[float, np.ndarray]:
        """(pole, b) of element (i, j) (j = q: the disturbance element), :func:`fopdt_zoh`."""
        e = self.Gd[i] if j == self.n_inputs and self.Gd is not None else self.G[i][j]
        return fopdt_zoh(e[0], e[1], e[2], self.dt)

    def _columns(self) -> int:
        return self.n_inputs + (1 if self.Gd is not None else 0)

    def _realise(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p, nw = self.n_outputs, self._columns()
        elems = {(i, j): self.element(i, j) for i in range(p) for j in range(nw)}
        # shift register of input j: states w_(k-1) .. w_(k-L_j) (L_j = longest b minus one)
        reg = [max(len(elems[i, j][1]) for i in range(p)) - 1 for j in range(nw)]
        n_el = p * nw
        n = n_el + sum(reg)
        A, B, C = np.zeros((n, n)), np.zeros((n, nw)), np.zeros((p, n))
        start = np.cumsum([n_el, *reg])[:-1]
        for j in range(nw):
            s0 = start[j]
            if reg[j]:
                B[s0, j] = 1.0
                for r in range(1, reg[j]):
                    A[s0 + r, s0 + r - 1] = 1.0
        for i in range(p):
            for j in range(nw):
                pole, b = elems[i, j]
                s = i * nw + j
                A[s, s] = pole
                C[i, s] = 1.0
                # s_k = pole s_(k-1) + sum_l b_l w_(k-l): w_(k-1) is the input, w_(k-l) register l-1
                for lag, bl in enumerate(b, start=1):
                    if bl == 0.0:
                        continue
                    if lag == 1:
                        B[s, j] += bl
                    else:
                        A[s, start[j] + lag - 2] += bl
        return A, B, C

    def ss(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return the sampled model as (A, B, C): x_k = A x_(k-1) + B w_(k-1), y_k = C x_k, w = (u, d)."""
        return self._A.copy(), self._B.copy(), self._C.copy()

    def freqresp(self, w: ArrayLike, *, sampled: bool = False) -> np.ndarray:
        """Return the frequency response G(jw) (n, p, q) of u -> y (w in rad per time unit).

        The continuous model K e^(-j w theta) / (j w tau + 1) (``sampled=False``), or the sampled one,
        C (zI - A)^-1 B at z = e^(j w dt) (``sampled=True``: the ZOH and the sample included).
        """
        wa = np.atleast_1d(np.asarray(w, dtype=float))
        if sampled:
            z = np.exp(1j * wa * self.dt)
            n = self._A.shape[0]
            B = self._B[:, : self.n_inputs]
            return np.stack([self._C @ np.linalg.solve(zk * np.eye(n) - self._A, B) for zk in z])
        out = np.empty((wa.size, self.n_outputs, self.n_inputs), dtype=complex)
        for i, row in enumerate(self.G):
            for j, (K, tau, theta) in enumerate(row):
                out[:, i, j] = K * np.exp(-1j * wa * theta) / (1j * wa * tau + 1.0)
        return out

    def static_gain(self) -> np.ndarray:
        """Return the (p, q) steady-state gain matrix K_ij (u -> y)."""
        return np.array([[e[0] for e in row] for row in self.G])

    def design_model(self, disturbance: bool = False) -> tuple[list[np.ndarray], list[list[np.ndarray]]]:
        """Each output as one MISO transfer function over a common denominator (Eq. W3), exactly.

        y_i: A_i(q^-1) = prod_j (1 - p_ij q^-1) over the inputs j (and the disturbance, with
        ``disturbance=True``), numerator of input j = b_ij(q^-1) prod_(l != j) (1 - p_il q^-1).

        Returns
        -------
        a : list of ndarray
            Per output the denominator coefficients a_1..a_n (y_k = -sum a_l y_(k-l) + ...).
        b : list of list of ndarray
            ``b[i][j]``: the numerator of input j in output i, leading zeros for the delay (b_1..).
        """
        nw = self._columns() if disturbance else self.n_inputs
        A_out: list[np.ndarray] = []
        B_out: list[list[np.ndarray]] = []
        for i in range(self.n_outputs):
            el = [self.element(i, j) for j in range(nw)]
            # polynomials in q^-1 as ascending coefficient arrays (np.convolve keeps leading zeros)
            den = np.array([1.0])
            for pole, _ in el:
                den = np.convolve(den, [1.0, -pole])
            row = []
            for j, (_, b) in enumerate(el):
                num = np.concatenate([[0.0], b])  # coefficients of q^0, q^-1, ...
                for l, (pole, _) in enumerate(el):
                    if l != j:
                        num = np.convolve(num, [1.0, -pole])
                row.append(np.trim_zeros(num[1:], "b"))
            A_out.append(den[1:])
            B_out.append(row)
        return A_out, B_out

    def mimo_model(self, disturbance: bool = False) -> Any:
        """Return :meth:`design_model` as a :class:`pidplus.model.MIMOModel` (a model file, RGA, checks).

        Output i's primary input is input i (the diagonal pairing of :class:`MIMOModel`); with
        ``disturbance=True`` the disturbance input is every output's measured input ``d_name``.
        """
        a, b = self.design_model(disturbance)
        dist = {self.d_name: [row[self.n_inputs] for row in b]} if disturbance else None
        return _mimo_of(a, [row[: self.n_inputs] for row in b], self.dt, self.output_names, self.input_names,
                        disturbances=dist, name=self.name)

    # -- the simulation contract ----------------------------------------------------------------
    def d_at(self, k: int) -> float:
        """Return the disturbance input at sample k (0 without a series; the last value held)."""
        if self.disturbance is None or self.disturbance.size == 0:
            return float(self.d_nominal)
        return float(self.disturbance[min(max(k, 0), self.disturbance.size - 1)])

    @property
    def disturbance_start(self) -> int | None:
        """First sample at which the disturbance series moves (None: never)."""
        if self.disturbance is None or self.disturbance.size == 0:
            return None
        moved = np.flatnonzero(self.disturbance != self.disturbance[0])
        return int(moved[0]) if moved.size else None

    def _w(self, u: np.ndarray, d: float) -> np.ndarray:
        return np.concatenate([u, [d]]) if self.Gd is not None else u

    def steady_output(self, u: Any, d: Any = None) -> np.ndarray:
        """Steady outputs for constant inputs u (q,) and disturbance d: K u + Kd d."""
        ua = np.asarray(u, dtype=float).reshape(self.n_inputs)
        y = self.static_gain() @ ua
        if self.Gd is not None:
            y = y + np.array([e[0] for e in self.Gd]) * (self.d_nominal if d is None else float(d))
        return y

    def steady_input(self, y: Any, d: Any = None) -> np.ndarray:
        """Return the constant inputs whose steady outputs are y (square plants): K^-1 (y - Kd d)."""
        ya = np.asarray(y, dtype=float).reshape(self.n_outputs) - self.steady_output(
            np.zeros(self.n_inputs), d)
        return np.linalg.solve(self.static_gain(), ya)

    def reset(self) -> None:
        """Forget the state: the next :meth:`output` starts at the steady state of its input."""
        self._x, self._k = None, 0

    def output(self, Y: Any, U: Any) -> np.ndarray:
        """y_k after one sample with u_(k-1) = ``U[1]`` (shape (q,)) held; ``Y`` is not read."""
        u = np.asarray(U, dtype=float)[1].reshape(self.n_inputs)
        if self._x is None:
            w = self._w(u, self.d_at(0))
            n = self._A.shape[0]
            self._x = np.linalg.solve(np.eye(n) - self._A, self._B @ w)
            self._k = 0
        else:
            self._k += 1
            self._x = self._A @ self._x + self._B @ self._w(u, self.d_at(self._k - 1))
        return self._C @ self._x

    def simulate(self, u: ArrayLike, y0: ArrayLike | None = None) -> np.ndarray:
        """Open-loop response (T, p) to inputs ``u`` (T, q) from the steady state at ``u[0]``."""
        ua = np.asarray(u, dtype=float)
        if ua.ndim != 2 or ua.shape[1] != self.n_inputs or ua.shape[0] == 0 or not np.all(np.isfinite(ua)):
            raise ValueError(f"u must be a finite array of shape (T, {self.n_inputs}), got {ua.shape}")
        self.reset()
        y = np.empty((ua.shape[0], self.n_outputs))
        prev = ua[0]
        for k in range(ua.shape[0]):
            y[k] = self.output(None, np.stack([prev, prev]))
            prev = ua[k]
        self.reset()
        return y


#: Wood & Berry (1973): the methanol-water column's 2x2 model (minutes, mol %, lb/min); elements
#: (K, tau, theta) of x_D, x_B against reflux R and steam S, and of the feed-flow disturbance F
WOOD_BERRY_G = (((12.8, 16.7, 1.0), (-18.9, 21.0, 3.0)),
                ((6.6, 10.9, 7.0), (-19.4, 14.4, 3.0)))
WOOD_BERRY_GD = ((3.8, 14.9, 8.1), (4.9, 13.2, 3.4))


class WoodBerry(FOPDTMatrix):
    """The Wood-Berry binary distillation column (Wood & Berry 1973; docs/plants.md, Eq. W4).

        [x_D]   [12.8 e^-s/(16.7s+1)   -18.9 e^-3s/(21s+1)  ] [R]   [3.8 e^-8.1s/(14.9s+1)]
        [x_B] = [6.6 e^-7s/(10.9s+1)   -19.4 e^-3s/(14.4s+1)] [S] + [4.9 e^-3.4s/(13.2s+1)] F

    Top and bottom methanol compositions x_D, x_B (mol %) against reflux R and steam S (lb/min),
    feed flow F (lb/min) as the disturbance; time in minutes, all deviation variables.  Sampled
    exactly under a zero-order hold (:class:`FOPDTMatrix`), default dt = 1 min.
    """

    name = "Wood-Berry column (Wood & Berry 1973)"
    d_name = "F"

    def __init__(self, dt: float = 1.0, disturbance: Any = None) -> None:
        super().__init__(WOOD_BERRY_G, WOOD_BERRY_GD, dt, input_names=("R", "S"),
                         output_names=("xD", "xB"),
                         disturbance=disturbance)


#: Johansson (2000), Table I: the quadruple tank's areas (cm^2), level sensor gain kc (V/cm) and g (cm/s^2)
QUAD_TANK_PARAMETERS: dict[str, float] = {
    "A1": 28.0, "A2": 32.0, "A3": 28.0, "A4": 32.0,
    "a1": 0.071, "a2": 0.057, "a3": 0.071, "a4": 0.057,
    "kc": 0.50, "g": 981.0,
}
#: Johansson (2000), Table II: the minimum-phase (P-) and non-minimum-phase (P+) operating points;
#: pump gains k (cm^3/(V s)), valve splits gamma, pump voltages v (V) and the tabled levels h (cm)
QUAD_TANK_SETTINGS: dict[str, dict[str, Any]] = {
    "P-": {"k1": 3.33, "k2": 3.35, "gamma1": 0.70, "gamma2": 0.60, "v": (3.00, 3.00),
           "h": (12.4, 12.7, 1.8, 1.4)},
    "P+": {"k1": 3.14, "k2": 3.29, "gamma1": 0.43, "gamma2": 0.34, "v": (3.15, 3.15),
           "h": (12.6, 13.0, 4.8, 4.9)},
}


class QuadrupleTank(ODEPlant):
    """Johansson's quadruple-tank process (IEEE TCST 8(3), 2000; docs/plants.md, Eqs. Q1-Q4).

        dh1/dt = -a1/A1 sqrt(2 g h1) + a3/A1 sqrt(2 g h3) + gamma1 k1/A1 v1 - d/A1
        dh2/dt = -a2/A2 sqrt(2 g h2) + a4/A2 sqrt(2 g h4) + gamma2 k2/A2 v2
        dh3/dt = -a3/A3 sqrt(2 g h3) + (1 - gamma2) k2/A3 v2
        dh4/dt = -a4/A4 sqrt(2 g h4) + (1 - gamma1) k1/A4 v1

    Inputs the pump voltages (v1, v2) (V), outputs the lower levels as measured, y = kc (h1, h2) (V);
    the disturbance stream d is an extra outflow from tank 1 (cm^3/s, nominal 0).  ``setting``
    ``"P-"`` (gamma1 + gamma2 > 1: the multivariable zero in the left half plane) or ``"P+"``
    (gamma1 + gamma2 < 1: a right-half-plane zero, non-minimum phase).
    """

    name = "quadruple tank (Johansson 2000)"
    n_inputs = 2
    n_outputs = 2
    u_range = (0.0, 10.0)
    y_range = (0.0, 10.0)  # kc * 20 cm: the tanks are 20 cm high

    def __init__(self, setting: str = "P-", dt: float = 5.0, disturbance: Any = None,
                 **parameters: float) -> None:
        super().__init__(disturbance)
        if setting not in QUAD_TANK_SETTINGS:
            raise ValueError(f"setting must be one of {list(QUAD_TANK_SETTINGS)} (Johansson's Table II), "
                             f"got {setting!r}")
        known = {*QUAD_TANK_PARAMETERS, "k1", "k2", "gamma1", "gamma2"}
        unknown = set(parameters) - known
        if unknown:
            raise ValueError(f"unknown quadruple-tank parameters {sorted(unknown)}; known: {sorted(known)}")
        st = QUAD_TANK_SETTINGS[setting]
        self.setting = setting
        pumps = {k: st[k] for k in ("k1", "k2", "gamma1", "gamma2")}
        self.p = {**QUAD_TANK_PARAMETERS, **pumps, **parameters}
        self.dt = float(dt)
        self.d_name, self.d_nominal = "q_leak", 0.0
        self.input_names, self.output_names = ("v1", "v2"), ("y1", "y2")
        self.v_op = np.array(st["v"], dtype=float)
        self.name = f"quadruple tank {setting} (Johansson 2000)"

    def rhs(self, x: np.ndarray, u: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Eqs. (Q1)-(Q4)."""
        p = self.p
        if np.ndim(x) == 1 and np.ndim(d) == 0:
            # one run: scalar arithmetic (measured 9 x faster than the array path below, which is
            # numpy-call bound for four states; the closed loop calls this 32 times a sample)
            s2 = math.sqrt(2.0 * p["g"])
            h1, h2, h3, h4 = (max(float(v), 0.0) for v in x)
            v1, v2 = max(float(u[0]), 0.0), max(float(u[1]), 0.0)
            g1, g2, k1, k2 = p["gamma1"], p["gamma2"], p["k1"], p["k2"]
            q1, q2 = p["a1"] * s2 * math.sqrt(h1), p["a2"] * s2 * math.sqrt(h2)
            q3, q4 = p["a3"] * s2 * math.sqrt(h3), p["a4"] * s2 * math.sqrt(h4)
            return np.array([(-q1 + q3 + g1 * k1 * v1 - float(d)) / p["A1"],
                             (-q2 + q4 + g2 * k2 * v2) / p["A2"],
                             (-q3 + (1.0 - g2) * k2 * v2) / p["A3"],
                             (-q4 + (1.0 - g1) * k1 * v1) / p["A4"]])
        s2g = np.sqrt(2.0 * p["g"])
        h = np.maximum(x, 0.0)
        a = np.array([p["a1"], p["a2"], p["a3"], p["a4"]]).reshape((4,) + (1,) * (h.ndim - 1))
        q = s2g * np.sqrt(h) * a
        v1, v2 = np.maximum(u[0], 0.0), np.maximum(u[1], 0.0)
        g1, g2, k1, k2 = p["gamma1"], p["gamma2"], p["k1"], p["k2"]
        return np.stack([
            (-q[0] + q[2] + g1 * k1 * v1 - d) / p["A1"],
            (-q[1] + q[3] + g2 * k2 * v2) / p["A2"],
            (-q[2] + (1.0 - g2) * k2 * v2) / p["A3"],
            (-q[3] + (1.0 - g1) * k1 * v1) / p["A4"],
        ])

    def measure(self, x: np.ndarray) -> np.ndarray:
        """Return the measured outputs y = kc (h1, h2) (V)."""
        return self.p["kc"] * np.maximum(x[:2], 0.0)

    def _flows(self) -> np.ndarray:
        """Return the 2x2 matrix M of the steady flows: (a1 sqrt(2g h1), a2 sqrt(2g h2)) = M v (Eq. Q5)."""
        p = self.p
        g1, g2, k1, k2 = p["gamma1"], p["gamma2"], p["k1"], p["k2"]
        return np.array([[g1 * k1, (1.0 - g2) * k2], [(1.0 - g1) * k1, g2 * k2]])

    def steady_state(self, u: Any, d: Any = None) -> np.ndarray:
        """Return the equilibrium levels for constant pump voltages (Eq. Q5)."""
        p = self.p
        v = np.maximum(np.asarray(u, dtype=float), 0.0)
        dd = self.d_nominal if d is None else d
        s2g = np.sqrt(2.0 * p["g"])
        g1, g2, k1, k2 = p["gamma1"], p["gamma2"], p["k1"], p["k2"]
        q3 = (1.0 - g2) * k2 * v[1]
        q4 = (1.0 - g1) * k1 * v[0]
        q1 = np.maximum(g1 * k1 * v[0] + q3 - dd, 0.0)
        q2 = g2 * k2 * v[1] + q4
        return np.stack([(q1 / (p["a1"] * s2g)) ** 2, (q2 / (p["a2"] * s2g)) ** 2,
                         (q3 / (p["a3"] * s2g)) ** 2, (q4 / (p["a4"] * s2g)) ** 2]).astype(float)

    def steady_input(self, y: Any, d: Any = None) -> np.ndarray:  # type: ignore[override]
        """Return the pump voltages whose equilibrium outputs are y = kc (h1, h2) (Eq. Q5 for v)."""
        p = self.p
        ya = np.asarray(y, dtype=float).reshape(2)
        if np.any(ya <= 0):
            raise ValueError(f"outputs {ya.tolist()} are no equilibrium: the levels must be > 0")
        s2g = np.sqrt(2.0 * p["g"])
        h = ya / p["kc"]
        dd = self.d_nominal if d is None else d
        flows = np.array([p["a1"] * s2g * np.sqrt(h[0]) + dd, p["a2"] * s2g * np.sqrt(h[1])])
        v = np.linalg.solve(self._flows(), flows)
        if np.any(v < 0):
            raise ValueError(f"outputs {ya.tolist()} need negative pump voltages {v.tolist()} in setting "
                             f"{self.setting}: no equilibrium there")
        return v

    def time_constants(self, u: Any = None, *, h: Any = None) -> np.ndarray:
        """T_i = (A_i / a_i) sqrt(2 h_i / g) at the equilibrium of u (default: Table II's v) (Eq. Q6).

        ``h``: at these four levels instead (cm).
        """
        p = self.p
        h = self.steady_state(self.v_op if u is None else u) if h is None else np.asarray(h, dtype=float)
        A = np.array([p["A1"], p["A2"], p["A3"], p["A4"]])
        a = np.array([p["a1"], p["a2"], p["a3"], p["a4"]])
        return A / a * np.sqrt(2.0 * h / p["g"])

    def linearise(self, u: Any = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return the linearisation (A, B, C) at the equilibrium of u (default Table II's v), Eq. (Q7).

        dx/dt = A x + B v, y = C x in deviations from the equilibrium (Johansson's Eq. 3).
        """
        p = self.p
        T = self.time_constants(u)
        g1, g2, k1, k2 = p["gamma1"], p["gamma2"], p["k1"], p["k2"]
        A = np.diag(-1.0 / T)
        A[0, 2] = p["A3"] / (p["A1"] * T[2])
        A[1, 3] = p["A4"] / (p["A2"] * T[3])
        B = np.array([[g1 * k1 / p["A1"], 0.0], [0.0, g2 * k2 / p["A2"]],
                      [0.0, (1.0 - g2) * k2 / p["A3"]], [(1.0 - g1) * k1 / p["A4"], 0.0]])
        C = np.zeros((2, 4))
        C[0, 0] = C[1, 1] = p["kc"]
        return A, B, C

    def freqresp(self, w: ArrayLike, u: Any = None, *, sampled: bool = False) -> np.ndarray:
        """Return the frequency response (n, 2, 2) of the linearisation at u (default Table II's v).

        ``sampled=True``: of its ZOH-sampled model at z = e^(j w dt) (scipy ``cont2discrete``).
        """
        from scipy.signal import cont2discrete

        wa = np.atleast_1d(np.asarray(w, dtype=float))
        A, B, C = self.linearise(u)
        if sampled:
            A, B, C, _, _ = cont2discrete((A, B, C, np.zeros((2, 2))), self.dt, method="zoh")
            s = np.exp(1j * wa * self.dt)
        else:
            s = 1j * wa
        return np.stack([C @ np.linalg.solve(sk * np.eye(4) - A, B) for sk in s])

    def transfer_matrix(self, u: Any = None, *, h: Any = None) -> dict[str, Any]:
        """Johansson's Eq. (4) at the equilibrium of u: gains, time constants T_i and the zeros (Eq. Q9).

        G(s) = [[g11/(1+sT1), g12/((1+sT3)(1+sT1))], [g21/((1+sT4)(1+sT2)), g22/(1+sT2)]] with
        g11 = gamma1 c1, g22 = gamma2 c2, c_i = T_i k_i kc / A_i as printed, and the cross gains
        derived from Eqs. (Q1)-(Q4): g12 = (1-gamma2) T1 k2 kc / A1, g21 = (1-gamma1) T2 k1 kc / A2
        (the paper writes (1-gamma2) c1 and (1-gamma1) c2, i.e. k1 = k2; see docs/plants.md).
        The transmission zeros are the roots of (1+sT3)(1+sT4) - (1-gamma1)(1-gamma2)/(gamma1 gamma2).
        """
        p = self.p
        T = self.time_constants(u, h=h)
        c1 = T[0] * p["k1"] * p["kc"] / p["A1"]
        c2 = T[1] * p["k2"] * p["kc"] / p["A2"]
        g1, g2 = p["gamma1"], p["gamma2"]
        eta = (1.0 - g1) * (1.0 - g2) / (g1 * g2)  # g12 g21 / (g11 g22): the pump gains cancel
        zeros = np.roots(np.polysub(np.polymul([T[2], 1.0], [T[3], 1.0]), [eta]))
        g12 = (1.0 - g2) * T[0] * p["k2"] * p["kc"] / p["A1"]
        g21 = (1.0 - g1) * T[1] * p["k1"] * p["kc"] / p["A2"]
        gains = np.array([[g1 * c1, g12], [g21, g2 * c2]])
        return {"T": T, "c": np.array([c1, c2]), "gains": gains, "zeros": zeros}

    def design_model(self, u: Any = None, dt: float | None = None, *, h: Any = None
                     ) -> tuple[list[np.ndarray], list[list[np.ndarray]], np.ndarray, np.ndarray]:
        """Each output's MISO transfer function of the ZOH-sampled linearisation (Eq. Q8).

        Output i depends on the states (h_i, h_(i+2)) only: its own pump through a first-order lag
        g_ii / (1 + s T_i), the other pump through the upper tank, g_ij / ((1 + s T_i)(1 + s T_(i+2))).
        Sampled exactly under a zero-order hold (dt, default the plant's) over the common denominator
        (1 - p_i q^-1)(1 - p_(i+2) q^-1), p = e^(-dt/T):

            direct:  b = g_ii (1 - p_i) [1, -p_(i+2)]
            cross:   b_1 = g_ij [1 - (T_i p_i - T_j p_j) / (T_i - T_j)],
                     b_2 = g_ij (1 - p_i)(1 - p_j) - b_1          (j = i + 2; the step response at dt)

        (closed form: the state-dependent design evaluates it every sample; the test checks it
        against python-control's ``c2d`` of :meth:`linearise`).  ``h``: the local model at these
        four levels (cm) instead of u's equilibrium.

        Returns
        -------
        a : list of ndarray
            Per output a_1, a_2.
        b : list of list of ndarray
            ``b[i][j]`` of input j in output i (b_1, b_2).
        y0, u0 : ndarray
            The equilibrium the model is linearised at (outputs and inputs, absolute).
        """
        u0 = self.v_op if u is None else np.asarray(u, dtype=float)
        ts = self.dt if dt is None else float(dt)
        tm = self.transfer_matrix(u0, h=h)
        T, g = tm["T"], tm["gains"]
        a_out: list[np.ndarray] = []
        b_out: list[list[np.ndarray]] = []
        for i in range(2):
            Ti, Tj = T[i], T[i + 2]
            pi, pj = np.exp(-ts / Ti), np.exp(-ts / Tj)
            direct = g[i, i] * (1.0 - pi) * np.array([1.0, -pj])
            if abs(Ti - Tj) > 1e-9 * max(Ti, Tj):
                b1 = g[i, 1 - i] * (1.0 - (Ti * pi - Tj * pj) / (Ti - Tj))
            else:  # a double pole: the limit of the step response, K (1 - (1 + dt/T) e^(-dt/T))
                b1 = g[i, 1 - i] * (1.0 - (1.0 + ts / Ti) * pi)
            cross = np.array([b1, g[i, 1 - i] * (1.0 - pi) * (1.0 - pj) - b1])
            a_out.append(np.array([-(pi + pj), pi * pj]))
            b_out.append([direct, cross] if i == 0 else [cross, direct])
        y0 = self.measure(self.steady_state(u0))
        return a_out, b_out, np.asarray(y0, dtype=float), u0

    def sdp_model(self, u: Any = None, dt: float | None = None) -> Any:
        """Return the state-dependent design model: Eq. (Q8) at the measured lower level (Eq. Q10).

        A :class:`pidplus.model.MIMOModel` whose output i has the parameters of :meth:`design_model`
        as expressions of its own output y_i = y[k-1]: the lower tank's time constant
        T_i = (A_i / a_i) sqrt(2 y / (kc g)) and with it the pole p_i = e^(-dt/T_i) and the gains
        g_ii = gamma_i k_i kc T_i / A_i, g_ij = (1 - gamma_j) k_j kc T_i / A_i; the upper tank's T at
        the equilibrium of u (default Table II's v).  The offset offset_i = -y (1 + a_1 + a_2) puts the
        model's equilibria on the plant's: with h = (flows / (a sqrt(2 g)))^2 the output is half its
        local gain times the inputs, y = (g_ii v_i + g_ij v_j) / 2 (tested against
        :meth:`steady_state`).  Levels are floored at 0.05 cm (y >= 0.025 V).
        """
        p = self.p
        ts = self.dt if dt is None else float(dt)
        u0 = self.v_op if u is None else np.asarray(u, dtype=float)
        T_up = self.time_constants(u0)[2:]
        kc, g = p["kc"], p["g"]
        A = [p["A1"], p["A2"]]
        a = [p["a1"], p["a2"]]
        pump = [(p["gamma1"] * p["k1"], (1.0 - p["gamma2"]) * p["k2"]),
                (p["gamma2"] * p["k2"], (1.0 - p["gamma1"]) * p["k1"])]  # (own pump, the other pump)
        a_out: list[list[str]] = []
        b_out: list[list[list[str]]] = []
        offsets: list[str] = []
        for i in range(2):
            Tj = float(T_up[i])
            pj = math.exp(-ts / Tj)
            Ti = f"({A[i] / a[i]!r}*sqrt({2.0 / (kc * g)!r}*max(y[k-1], {0.05 * kc!r})))"
            pi = f"exp(-{ts!r}/{Ti})"
            gii = f"({pump[i][0] * kc / A[i]!r}*{Ti})"
            gij = f"({pump[i][1] * kc / A[i]!r}*{Ti})"
            a1, a2 = f"-({pi} + {pj!r})", f"{pj!r}*{pi}"
            direct = [f"{gii}*(1 - {pi})", f"-{pj!r}*{gii}*(1 - {pi})"]
            b1c = f"{gij}*(1 - ({Ti}*{pi} - {Tj!r}*{pj!r})/({Ti} - {Tj!r}))"
            cross = [b1c, f"{gij}*(1 - {pi})*{1.0 - pj!r} - {b1c}"]
            a_out.append([a1, a2])
            b_out.append([direct, cross] if i == 0 else [cross, direct])
            offsets.append(f"-max(y[k-1], {0.05 * kc!r})*(1 + {a1} + {a2})")
        return _mimo_of(a_out, b_out, ts, self.output_names, self.input_names, offsets=offsets,
                        name=f"{self.name}, state-dependent")

    def mimo_model(self, u: Any = None, dt: float | None = None, *, h: Any = None) -> Any:
        """Return :meth:`design_model` as a :class:`pidplus.model.MIMOModel` in absolute signals.

        Each output's offset puts the equilibrium (y0, u0) on the model:
        offset_i = y0_i (1 + sum a_i) - sum_j b_ij(1) u0_j.  Output i's primary input is v_i.
        """
        a, b, y0, u0 = self.design_model(u, dt, h=h)
        off = [float(y0[i] * (1.0 + np.sum(a[i])) - sum(np.sum(b[i][j]) * u0[j] for j in range(2)))
               for i in range(2)]
        return _mimo_of(a, b, self.dt if dt is None else float(dt), self.output_names, self.input_names,
                        offsets=off, name=self.name)


#: the pH demonstrator's identified model (package data, written by bench/ph_identify.py)
PH_MODEL_FILE = "ph_model.toml"


def ph_model() -> SDPModel:
    """Return the SDP-TF identified from the pH CSTR (``bench/ph_identify.py``; ``docs/evaluation.md``).

    y_k = -a1 y_(k-1) + b1(y_(k-1)) u_(k-1) + c(y_(k-1)): a1 the residence-time pole, b1(pH) the local
    slope of the titration curve times (1 + a1), c(pH) the offset that puts the equilibria on the
    titration curve; pH bounds of the experiment (4.17-9.74), clipped.
    """
    from importlib.resources import files

    return SDPModel.load(Path(str(files("pidplus.sim").joinpath(PH_MODEL_FILE))))


def ph_neutralisation() -> Demonstrator:
    """Return the pH neutralisation demonstrator: across the titration curve, where the SDP matters.

    Plant: the first-principles CSTR :class:`PHCSTR` (Henson & Seborg 1994), dt = 15 s, base flow
    u = q3 in [4, 40] ml/s.  Model: :func:`ph_model`, identified from a simulated multi-level
    experiment.  Design: the SDP-PI+ form (n = 1, Eqs. 17-19) with the incremental law (Eq. 36:
    a gain that moves with the pH does not bump the input), LQ with Q = diag(100, 1) (states z, e of
    Eq. 18), R = 1, P frozen at pH 7.  Scenario (120 min): steady at pH 7;
    setpoint ramps across the titration curve, 7 -> 9 from 2.5 to 12.5 min, held to 30 min,
    9 -> 5 from 30 to 50 min, held to 65 min, 5 -> 7 from 65 to 75 min; the buffer flow q2 steps
    0.55 -> 1.1 ml/s at 90 min; 0.005 pH measurement noise.  The process gain dpH/dq3 is 0.50
    at pH 7, 2.6 at pH 8, 1.0 at pH 9 and 1.4 at pH 5 (docs/plants.md).
    """
    T = 480
    q2 = _steps(T, [(0, 0.55), (360, 1.1)])
    plant = PHCSTR(disturbance=q2)
    model = ph_model()
    y0 = 7.0
    u0 = plant.steady_input(y0)
    # ramps across the titration curve: the scheduling variable (the pH) moves at a rate the loop
    # follows, so the frozen model at the current pH is the loop's local model along the way
    r = _ramps(T, [(0, y0), (10, y0), (50, 9.0), (120, 9.0), (200, 5.0), (260, 5.0), (300, 7.0)])
    return Demonstrator(
        name="ph", plant=plant, model=model,
        design=LQ(Q=np.diag([100.0, 1.0]), R=1.0, frozen={"y": 7.0}),
        u_min=4.0, u_max=40.0, y_label="pH", u_label="base flow q3 (ml/s)",
        r=r, y0=y0, u0=u0, d_out=np.zeros(T), d_in=np.zeros(T), noise_std=0.005, band=0.05,
        notes="setpoint ramps 7 -> 9 -> 5 -> 7 across the titration curve, buffer flow step 0.55 -> 1.1 ml/s",
        tune_at=7.0, controller_options={"form": "pi+", "law": "incremental"},
        # a loop of type 1 that follows a ramp lags it and overshoots where the ramp ends; 2 % of a
        # 2-4 pH move (0.04-0.08 pH) is within a pH electrode's accuracy (docs/evaluation.md)
        spec={"max_overshoot_pct": 2.0, "min_band_after_rise_pct": 95.0},
    )


#: the demonstrators by name (:func:`demonstrator`)
DEMONSTRATORS: dict[str, Callable[..., Demonstrator]] = {
    "reeling": reeling_machine,
    "bitumen": bitumen_tank,
    "bitumen-heatup": bitumen_heatup,
    "reeling-fullrange": reeling_full_range,
    "ph": ph_neutralisation,
}


def demonstrator(name: str, *, reading: str = "corrected") -> Demonstrator:
    """Return a demonstrator by name: one of :data:`DEMONSTRATORS` (``-`` and ``_`` interchangeable).

    Parameters
    ----------
    name : str
        ``"reeling"``, ``"bitumen"``, ``"bitumen-heatup"``, ``"reeling-fullrange"`` or ``"ph"``
        (``"reeling_machine"``, ``"bitumen_tank"`` are accepted too).
    reading : str
        Bitumen tank: reading of Eq. (37)(ii).
    """
    key = str(name).lower().replace("_", "-")
    aliases = {"reeling-machine": "reeling", "bitumen-tank": "bitumen", "ph-neutralisation": "ph"}
    key = aliases.get(key, key)
    if key not in DEMONSTRATORS:
        raise ValueError(f"unknown demonstrator {name!r}; choose from {', '.join(DEMONSTRATORS)}")
    if key.startswith("bitumen"):
        return DEMONSTRATORS[key](reading)
    return DEMONSTRATORS[key]()
