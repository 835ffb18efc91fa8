"""Classical PID tuning rules: Ziegler-Nichols and Chien-Hrones-Reswick.

All rules return the standard-form parameters ``(K, Ti, Td)`` of
``u = K (e + 1/Ti ∫e dt + Td de/dt)`` as a :class:`Tuning` named tuple (``Ti = inf`` without
integral action, ``Td = 0`` without derivative action); ``Tuning.pid(dt, ...)`` builds the
corresponding :class:`~pidplus.evaluation.baselines._pid.PID` via :meth:`PID.from_standard`.

Reaction-curve rules use the parameters of the step response: the dead time ``L``, the
intercept ``a = K L / T`` of the inflection tangent with the vertical axis (per unit step)
and, for the CHR setpoint rules, the time constant ``T``.  Ultimate-gain rules use the
ultimate gain ``Ku`` and period ``Pu``.

Tables as implemented (Åström & Hägglund 1995)::

    Ziegler-Nichols step response (Table 4.2)     ZN frequency response (Table 4.3)
          K       Ti     Td                             K        Ti       Td
    P     1/a                                     P     0.5 Ku
    PI    0.9/a   3L                              PI    0.4 Ku   0.8 Pu
    PID   1.2/a   2L     L/2                      PID   0.6 Ku   0.5 Pu   0.125 Pu

    CHR load disturbance (Table 4.4)              CHR setpoint (Table 4.5)
          0 % overshoot     20 % overshoot              0 % overshoot     20 % overshoot
          K      Ti   Td    K      Ti   Td              K      Ti   Td    K      Ti   Td
    P     0.3/a             0.7/a                 P     0.3/a             0.7/a
    PI    0.6/a  4L         0.7/a  2.3L           PI    0.35/a 1.2T       0.6/a  T
    PID   0.95/a 2.4L 0.42L 1.2/a  2L   0.42L     PID   0.6/a  T    0.5L  0.95/a 1.4T 0.47L

References
----------
K. J. Åström and T. Hägglund, *PID Controllers: Theory, Design, and Tuning*, 2nd ed.,
Instrument Society of America, 1995, Sec. 4.3, Tables 4.2-4.5.
J. G. Ziegler and N. B. Nichols, "Optimum settings for automatic controllers",
*Trans. ASME* 64, 759-768, 1942.
K. L. Chien, J. A. Hrones and J. B. Reswick, "On the automatic control of generalized
passive systems", *Trans. ASME* 74, 175-185, 1952.
"""

from __future__ import annotations

import math
from typing import Any, Literal, NamedTuple

from pidplus.evaluation.baselines._experiments import (
    FOPDT,
    Plant,
    RelayTest,
    StepTest,
    fopdt_from_step,
    relay_test,
    step_test,
)
from pidplus.evaluation.baselines._pid import PID

__all__ = [
    "RULES",
    "TuneResult",
    "Tuning",
    "chr_load",
    "chr_setpoint",
    "tune",
    "tuning_rule",
    "zn_step",
    "zn_ultimate",
]

Controller = Literal["P", "PI", "PID"]
Rule = Literal["zn-step", "zn-ultimate", "chr-setpoint-0", "chr-setpoint-20", "chr-load-0",
               "chr-load-20"]
#: rule names accepted by :func:`tune` and :func:`tuning_rule`
RULES: tuple[str, ...] = ("zn-step", "zn-ultimate", "chr-setpoint-0", "chr-setpoint-20",
                          "chr-load-0", "chr-load-20")
_INF = math.inf


class Tuning(NamedTuple):
    """Standard-form PID parameters ``(K, Ti, Td)``.

    Attributes
    ----------
    K : float
        Controller gain.
    Ti : float
        Integral time (``inf``: no integral action).
    Td : float
        Derivative time (``0``: no derivative action).
    """

    K: float
    Ti: float
    Td: float

    def pid(self, dt: float, **kwargs: Any) -> PID:
        """Build the corresponding :class:`PID` (``PID.from_standard(K, Ti, Td, dt, **kwargs)``)."""
        return PID.from_standard(self.K, self.Ti, self.Td, dt, **kwargs)


def _check_controller(controller: str) -> str:
    c = controller.upper()
    if c not in ("P", "PI", "PID"):
        raise ValueError(f"controller must be 'P', 'PI' or 'PID', got {controller!r}")
    return c


def _check_pos(**kw: float) -> None:
    for name, v in kw.items():
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a positive finite number, got {v!r}")


def _check_a(a: float) -> None:
    if not (math.isfinite(a) and a != 0):
        raise ValueError(f"a = K*L/T must be finite and non-zero (L > 0 needed), got {a!r}")


def zn_step(a: float, L: float, controller: Controller = "PID") -> Tuning:
    """Ziegler-Nichols step-response (reaction-curve) rule.

    Åström & Hägglund (1995), Table 4.2: P ``K = 1/a``; PI ``K = 0.9/a, Ti = 3L``;
    PID ``K = 1.2/a, Ti = 2L, Td = L/2``.

    Parameters
    ----------
    a : float
        ``K_p L / T`` of the process (negative for a negative process gain).
    L : float
        Apparent dead time, ``> 0``.
    controller : {"P", "PI", "PID"}
        Controller type.

    Returns
    -------
    Tuning
    """
    c = _check_controller(controller)
    _check_a(a)
    _check_pos(L=L)
    if c == "P":
        return Tuning(1.0 / a, _INF, 0.0)
    if c == "PI":
        return Tuning(0.9 / a, 3.0 * L, 0.0)
    return Tuning(1.2 / a, 2.0 * L, 0.5 * L)


def zn_ultimate(Ku: float, Pu: float, controller: Controller = "PID") -> Tuning:
    """Ziegler-Nichols frequency-response (ultimate-gain) rule.

    Åström & Hägglund (1995), Table 4.3: P ``K = 0.5 Ku``; PI ``K = 0.4 Ku,
    Ti = 0.8 Pu``; PID ``K = 0.6 Ku, Ti = 0.5 Pu, Td = 0.125 Pu``.  (The original 1942
    paper gives ``0.45 Ku, Pu/1.2`` for PI.)

    Parameters
    ----------
    Ku : float
        Ultimate gain (non-zero; negative for a reverse-acting loop).
    Pu : float
        Ultimate period, ``> 0``.
    controller : {"P", "PI", "PID"}
        Controller type.

    Returns
    -------
    Tuning
    """
    c = _check_controller(controller)
    if not (math.isfinite(Ku) and Ku != 0):
        raise ValueError(f"Ku must be finite and non-zero, got {Ku!r}")
    _check_pos(Pu=Pu)
    if c == "P":
        return Tuning(0.5 * Ku, _INF, 0.0)
    if c == "PI":
        return Tuning(0.4 * Ku, 0.8 * Pu, 0.0)
    return Tuning(0.6 * Ku, 0.5 * Pu, 0.125 * Pu)


def chr_load(a: float, L: float, overshoot: int = 0, controller: Controller = "PID") -> Tuning:
    """Chien-Hrones-Reswick rule for load-disturbance (regulator) response.

    Åström & Hägglund (1995), Table 4.4 (after Chien, Hrones & Reswick 1952):

    ========  ====================  =====================
    overshoot 0 %                   20 %
    ========  ====================  =====================
    P         K = 0.3/a             K = 0.7/a
    PI        0.6/a, Ti = 4L        0.7/a, Ti = 2.3L
    PID       0.95/a, 2.4L, 0.42L   1.2/a, 2L, 0.42L
    ========  ====================  =====================

    Parameters
    ----------
    a : float
        ``K_p L / T`` of the process.
    L : float
        Apparent dead time, ``> 0``.
    overshoot : {0, 20}
        Design overshoot in percent.
    controller : {"P", "PI", "PID"}
        Controller type.

    Returns
    -------
    Tuning
    """
    c = _check_controller(controller)
    _check_a(a)
    _check_pos(L=L)
    if overshoot == 0:
        table = {"P": (0.3, _INF, 0.0), "PI": (0.6, 4.0, 0.0), "PID": (0.95, 2.4, 0.42)}
    elif overshoot == 20:
        table = {"P": (0.7, _INF, 0.0), "PI": (0.7, 2.3, 0.0), "PID": (1.2, 2.0, 0.42)}
    else:
        raise ValueError(f"overshoot must be 0 or 20 (percent), got {overshoot!r}")
    k, ti, td = table[c]
    return Tuning(k / a, ti * L, td * L)


def chr_setpoint(
    a: float, L: float, T: float, overshoot: int = 0, controller: Controller = "PID"
) -> Tuning:
    """Chien-Hrones-Reswick rule for setpoint (servo) response.

    Åström & Hägglund (1995), Table 4.5 (after Chien, Hrones & Reswick 1952):

    ========  ====================  =====================
    overshoot 0 %                   20 %
    ========  ====================  =====================
    P         K = 0.3/a             K = 0.7/a
    PI        0.35/a, Ti = 1.2T     0.6/a, Ti = T
    PID       0.6/a, T, 0.5L        0.95/a, 1.4T, 0.47L
    ========  ====================  =====================

    Parameters
    ----------
    a : float
        ``K_p L / T`` of the process.
    L : float
        Apparent dead time, ``> 0``.
    T : float
        Time constant, ``> 0``.
    overshoot : {0, 20}
        Design overshoot in percent.
    controller : {"P", "PI", "PID"}
        Controller type.

    Returns
    -------
    Tuning
    """
    c = _check_controller(controller)
    _check_a(a)
    _check_pos(L=L, T=T)
    if overshoot == 0:
        if c == "P":
            return Tuning(0.3 / a, _INF, 0.0)
        if c == "PI":
            return Tuning(0.35 / a, 1.2 * T, 0.0)
        return Tuning(0.6 / a, T, 0.5 * L)
    if overshoot == 20:
        if c == "P":
            return Tuning(0.7 / a, _INF, 0.0)
        if c == "PI":
            return Tuning(0.6 / a, T, 0.0)
        return Tuning(0.95 / a, 1.4 * T, 0.47 * L)
    raise ValueError(f"overshoot must be 0 or 20 (percent), got {overshoot!r}")


def tuning_rule(
    rule: Rule,
    controller: Controller = "PID",
    *,
    model: FOPDT | tuple[float, float, float] | None = None,
    Ku: float | None = None,
    Pu: float | None = None,
) -> Tuning:
    """Apply a named rule to a FOPDT model ``(K, T, L)`` or to ``(Ku, Pu)``.

    Parameters
    ----------
    rule : str
        One of :data:`RULES`.
    controller : {"P", "PI", "PID"}
        Controller type.
    model : FOPDT or tuple, optional
        Process ``(K, T, L)`` for the reaction-curve rules (``a = K L / T``).
    Ku, Pu : float, optional
        Ultimate gain and period for ``"zn-ultimate"``.

    Returns
    -------
    Tuning
    """
    if rule not in RULES:
        raise ValueError(f"unknown rule {rule!r}; choose one of {RULES}")
    if rule == "zn-ultimate":
        if Ku is None or Pu is None:
            raise ValueError("rule 'zn-ultimate' needs Ku and Pu")
        return zn_ultimate(Ku, Pu, controller)
    if model is None:
        raise ValueError(f"rule {rule!r} needs a FOPDT model (K, T, L)")
    K, T, L = (float(v) for v in model)
    _check_pos(T=T, L=L)
    a = K * L / T
    if rule == "zn-step":
        return zn_step(a, L, controller)
    kind, _, ov = rule.rpartition("-")
    if kind == "chr-load":
        return chr_load(a, L, int(ov), controller)
    return chr_setpoint(a, L, T, int(ov), controller)


class TuneResult(NamedTuple):
    """Everything :func:`tune` did (returned with ``full_output=True``).

    Attributes
    ----------
    pid : PID
        The tuned controller.
    tuning : Tuning
        Its standard-form parameters.
    model : FOPDT or None
        The identified FOPDT model (reaction-curve rules).
    experiment : StepTest or RelayTest
        The simulated plant experiment.
    """

    pid: PID
    tuning: Tuning
    model: FOPDT | None
    experiment: StepTest | RelayTest


def tune(
    plant: Plant,
    rule: Rule = "zn-step",
    controller: Controller = "PID",
    *,
    u0: float = 0.0,
    du: float = 1.0,
    y0: Any = None,
    n_samples: int | None = None,
    fit: Literal["tangent", "two-point", "lsq"] = "tangent",
    hysteresis: float = 0.0,
    n_settle: int = 0,
    noise_std: float = 0.0,
    seed: int | None = None,
    u_min: float = -math.inf,
    u_max: float = math.inf,
    N: float = 10.0,
    beta: float = 1.0,
    gamma: float = 0.0,
    anti_windup: Literal["clamping", "backcalc", "none"] = "clamping",
    tt: float | None = None,
    full_output: bool = False,
) -> PID | TuneResult:
    """Run the on-site experiment for ``rule`` on a (simulated) plant and return the PID.

    Reaction-curve rules (``"zn-step"``, ``"chr-*"``) run an open-loop step test
    (:func:`~pidplus.evaluation.baselines._experiments.step_test`, step ``du`` from ``u0``) and fit a
    FOPDT model with ``fit``; ``"zn-ultimate"`` runs a relay test
    (:func:`~pidplus.evaluation.baselines._experiments.relay_test`, relay amplitude ``du`` about ``u0``).
    The controller is sampled at ``plant.dt`` and starts with its integral at ``u0``.

    Parameters
    ----------
    plant : Plant
        The plant (``SDPModel`` or compatible).
    rule : str
        One of :data:`RULES`.
    controller : {"P", "PI", "PID"}
        Controller type.
    u0 : float
        Operating-point input.
    du : float
        Step size (reaction curve) or relay amplitude (ultimate gain); negative relay
        amplitude for reverse-acting plants.
    y0 : array_like, optional
        Initial output samples of the plant.
    n_samples : int, optional
        Record length (default automatic).
    fit : {"tangent", "two-point", "lsq"}
        FOPDT fitting method for reaction-curve rules.
    hysteresis : float
        Relay hysteresis (ultimate-gain rule).
    n_settle : int
        Samples at ``u0`` before the relay starts.
    noise_std : float
        Measurement noise added in the experiment.
    seed : int, optional
        Noise seed.
    u_min, u_max, N, beta, gamma, anti_windup, tt
        Passed to :meth:`PID.from_standard`.
    full_output : bool
        Return a :class:`TuneResult` instead of the bare PID.

    Returns
    -------
    PID or TuneResult
    """
    if rule not in RULES:
        raise ValueError(f"unknown rule {rule!r}; choose one of {RULES}")
    _check_controller(controller)
    model: FOPDT | None = None
    experiment: StepTest | RelayTest
    if rule == "zn-ultimate":
        experiment = relay_test(plant, u0, du, hysteresis=hysteresis, n_samples=n_samples, y0=y0,
                                n_settle=n_settle, noise_std=noise_std, seed=seed)
        tuning = zn_ultimate(experiment.Ku, experiment.Pu, controller)
    else:
        experiment = step_test(plant, u0, du, n_samples, y0, noise_std=noise_std, seed=seed)
        model = fopdt_from_step(experiment.t, experiment.y, du, method=fit)
        if model.L <= 0:
            raise ValueError(
                f"the identified dead time is zero (model {model}); reaction-curve rules need "
                "L > 0 - the plant is (close to) first order without delay"
            )
        tuning = tuning_rule(rule, controller, model=model)
    pid = tuning.pid(float(plant.dt), N=N, u_min=u_min, u_max=u_max, beta=beta, gamma=gamma,
                     anti_windup=anti_windup, tt=tt, u0=u0)
    if full_output:
        return TuneResult(pid, tuning, model, experiment)
    return pid
