"""The paper's two industrial demonstrators (Sections 4 and 5) as ready-to-run closed loops.

Each demonstrator bundles the plant (the identified SDP-TF, used as the simulated process), the
model the controller is designed from, the design of the paper, the actuator range and a test
scenario (setpoint changes, a load disturbance and measurement noise).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pidplus.control._specs import LQ, Poles
from pidplus.model._model import SDPModel
from pidplus.runtime._controller import SDPPIDPlus
from pidplus.sim._simulation import SimResult, simulate

__all__ = [
    "BITUMEN_READINGS",
    "DEMONSTRATORS",
    "Demonstrator",
    "bitumen_a1",
    "bitumen_heatup",
    "bitumen_tank",
    "demonstrator",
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
    plant: SDPModel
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


#: the demonstrators by name (:func:`demonstrator`)
DEMONSTRATORS: dict[str, Callable[..., Demonstrator]] = {
    "reeling": reeling_machine,
    "bitumen": bitumen_tank,
    "bitumen-heatup": bitumen_heatup,
    "reeling-fullrange": reeling_full_range,
}


def demonstrator(name: str, *, reading: str = "corrected") -> Demonstrator:
    """Return a demonstrator by name: one of :data:`DEMONSTRATORS` (``-`` and ``_`` interchangeable).

    Parameters
    ----------
    name : str
        ``"reeling"``, ``"bitumen"``, ``"bitumen-heatup"`` or ``"reeling-fullrange"``
        (``"reeling_machine"``, ``"bitumen_tank"`` are accepted too).
    reading : str
        Bitumen tank: reading of Eq. (37)(ii).
    """
    key = str(name).lower().replace("_", "-")
    key = {"reeling-machine": "reeling", "bitumen-tank": "bitumen"}.get(key, key)
    if key not in DEMONSTRATORS:
        raise ValueError(f"unknown demonstrator {name!r}; choose from {', '.join(DEMONSTRATORS)}")
    if key.startswith("bitumen"):
        return DEMONSTRATORS[key](reading)
    return DEMONSTRATORS[key]()
