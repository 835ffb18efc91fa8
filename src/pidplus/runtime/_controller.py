"""The SDP-PID+ controller runtime: one sample at a time (paper Sections 3.3, 4.2 and 5.2).

At sample k the controller measures y_k, forms the NMSS state x_k of Eq. (8) from measured
signals only (no observer: the point of the NMSS), computes the gain from F_(k+1), g_(k+1) -- the
matrices that carry x_k to x_(k+1), built from the parameters at chi_(k+1), which are known at time
k (Eqs. 38 and 43 use a_1(chi_(k+1))) -- and applies u_k = -k x_k (Eq. 24).  The gain comes from a
:class:`pidplus.control.GainSchedule` (the design layer); this module is the runtime only.

Parameters at chi_(k+1) may reference y_k, y_(k-1).. (measured) and u_(k-1), u_(k-2).. (applied);
a reference to u_k (``u[k-1]`` in the model's own indexing) is not yet known when u_k is computed:
the documented fallback uses the most recent applied input u_(k-1) in its place.

Anti-windup, bumpless transfer and tracking use one mechanism, *integrator back-calculation*:
whenever the applied input differs from the law's output (actuator limits, rate limit, manual mode,
an applied value reported through ``u_applied``), the integral state z_k is recomputed so that the
law reproduces the applied input exactly.  The other NMSS states are measured signals (including
the past *applied* inputs), so after this correction the controller state is consistent with what
the plant received.

The output contract (``docs/conventions.md``, "Output contract"): every returned value is finite
and inside [u_min, u_max]; in automatic mode with ``du_max`` it is within ``du_max`` of the newest
input in the history; the internal states are checked before they are committed and can never
become non-finite.

The per-sample pieces -- the difference state, the state vector, the law, the limits and the
back-calculation -- are written once (:func:`difference`, :func:`state_vector`, :func:`law`,
:func:`limit`, :func:`back_calculate`), on Python floats and on numpy arrays alike: the scalar
controller calls them on floats, the batch controller on arrays of shape (n_runs,).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from pidplus.control._gains import incremental_coefficients, incremental_u, named_gains
from pidplus.control._schedule import K_MAX, GainSchedule
from pidplus.control._specs import LQ, Poles
from pidplus.errors import DesignError
from pidplus.model._history import LagBuffer
from pidplus.runtime._reference import ModelReference

__all__ = [
    "SDPPIDPlus", "BatchSDPPIDPlus", "GainPlan", "LAWS", "SIGNAL_MAX", "STRUCTURES", "back_calculate",
    "difference", "initial_state", "law", "limit", "state_vector",
]

#: A setpoint, reading or applied input with |value| >= SIGNAL_MAX is treated like a non-finite one:
#: with |k_i| <= k_max and a few thousand states no sum or product of such signals can overflow.
SIGNAL_MAX = 1e150
_NEG_SIGNAL_MAX = -SIGNAL_MAX

#: "unity": the paper's form (Fig. 3): every error state uses e = r - y.  "feedback": CAPTAIN's PIP
#: feedback form: the setpoint enters through the integral of error only; the proportional,
#: derivative and compensator states act on -y.  "forward": the forward-path PIP of Taylor et al.:
#: as "feedback", but those states act on -y_hat, the output of an internal copy of the design model
#: driven by the controller's own (applied) inputs; only the integral of error sees the measurement.
STRUCTURES = ("unity", "feedback", "forward")

#: The control laws (see :class:`SDPPIDPlus`, ``law``).
LAWS = ("state", "incremental", "velocity")

#: Compatibility alias: the gain schedule used to live here as ``GainPlan``.
GainPlan = GainSchedule


# -- the law, written once on floats and arrays ---------------------------------------------------
def difference(s: Any, s1: Any, de1: Any, filtered: bool) -> Any:
    """Return the difference state ``s_k - s_(k-1)`` (Eq. 11), or its filtered form (Eq. 20).

    The filtered form ``(s_k - s_(k-1) + de_(k-1)) / 2`` is that of the n = 1 PID+ form.  ``s`` is
    the error e (unity structure) or -y (feedback).
    """
    return 0.5 * (s - s1 + de1) if filtered else s - s1


def state_vector(
    z: Any, s: Any, de: Any, s_lags: Sequence[Any], u_lags: Sequence[Any], has_de: bool,
    v_lags: Sequence[Any] = (),
) -> list[Any]:
    """x_k of Eq. (8): ``[z, s, de, s_(k-2)..s_(k-(n-1)), u_(k-1)..u_(k-(M-1))]`` (no de for PI+).

    With measured inputs their lag states follow (``v_lags``: ``v1_k, v1_(k-1), .., v2_k, ..``,
    docs/conventions.md "Measured inputs").
    """
    x = [z, s, de] if has_de else [z, s]
    x += s_lags
    x += u_lags
    if v_lags:
        x += v_lags
    return x


def law(k: Sequence[Any], x: Sequence[Any]) -> Any:
    """Return u = -k x (Eq. 24) as an explicit dot product in state order.

    k and x are sequences of floats or of arrays: ``u = -k_0 x_0 - k_1 x_1 - ...`` (on arrays the
    accumulation is in place).
    """
    acc = -(k[0] * x[0])
    for i in range(1, len(x)):
        acc -= k[i] * x[i]
    return acc


def _clip_float(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else (hi if v > hi else v)


def limit(u: Any, u_prev: Any, u_min: Any, u_max: Any, du_max: float | None, clip: Callable[..., Any]) -> Any:
    """Rate limit around the newest input ``u_prev`` (if ``du_max``), then the actuator limits.

    The actuator limits come last: they win over the rate limit when the two conflict (limits changed
    while the last input lies outside them).  ``clip`` is :func:`_clip_float` or :func:`numpy.clip`.
    """
    if du_max is not None:
        u = clip(u, u_prev - du_max, u_prev + du_max)
    return clip(u, u_min, u_max)


def back_calculate(z: Any, u_raw: Any, u: Any, kz: Any) -> Any:
    """Integrator back-calculation: z' = z + (u_raw - u) / k_z, so that -k x' = u exactly.

    ``kz`` is the integral gain k_z, or inf where k_z = 0 (no integral state to correct: z' = z).
    """
    return z + (u_raw - u) / kz


def _kz(kz: float) -> float:
    """k_z for :func:`back_calculate` (inf for a zero integral gain)."""
    return kz if kz != 0.0 else math.inf


def _start_z(k: Sequence[float], s0: float, u0: float, has_de: bool, n: int, nb: int) -> float:
    """Bumpless start: the integral state for which -k x = u0 at x = [z, s0, 0, s0.., u0..]."""
    N = len(k)
    rest = sum(k[N - nb + 1 :]) * u0  # the past-input states, all u0
    if s0 != 0.0:  # feedback structure: the error-like states hold -y0
        rest += s0 * (k[1] + sum(k[(3 if has_de else 2) : N - nb + 1]))
    return -(u0 + rest) / k[0] if k[0] != 0.0 else 0.0


def _v_entries(v: Any, names: tuple[str, ...], what: str) -> list[Any]:
    """Return the measured inputs' entries in ``names`` order from a mapping, a sequence or a number."""
    if isinstance(v, Mapping):
        missing = [n for n in names if n not in v]
        unknown = [k for k in v if k not in names]
        if missing or unknown:
            raise ValueError(f"{what} must give exactly the measured inputs {list(names)}; missing "
                             f"{missing}, unknown {unknown}")
        return [v[n] for n in names]
    if isinstance(v, (str, bytes)):
        raise ValueError(f"{what} must be a mapping name -> value or a sequence in {list(names)} order")
    if np.ndim(v) == 0:
        if len(names) != 1:
            raise ValueError(f"{what} = {v!r} is one value for the measured inputs {list(names)}; "
                             "pass a mapping name -> value")
        return [v]
    raw = list(v)
    if len(raw) != len(names):
        raise ValueError(f"{what} has {len(raw)} values for the measured inputs {list(names)}")
    return raw


def _value_numpy(par: Any, Y: Any, U: Any) -> float:
    """Evaluate a parameter whose float evaluator raised: numpy value (inf/nan), nan if it fails."""
    try:
        with np.errstate(all="ignore"):
            return float(par(Y, U))
    except (ArithmeticError, ValueError):
        return math.nan


def _check_limits(u_min: float, u_max: float, du_max: float | None) -> tuple[float, float, float | None]:
    u_min, u_max = float(u_min), float(u_max)
    if math.isnan(u_min) or math.isnan(u_max) or not u_min < u_max:
        raise ValueError(f"u_min must be below u_max, got {u_min} >= {u_max}")
    if du_max is not None:
        du_max = float(du_max)
        if not (du_max > 0 and math.isfinite(du_max)):
            raise ValueError(f"du_max must be positive and finite, got {du_max}")
    return u_min, u_max, du_max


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
        Largest change of u per sample (rate limit), in automatic and in manual mode.
    form : {"pid+", "pi+"}, optional
        NMSS form for n = 1 models (Table 1); default the restored PID+ form.
    structure : {"unity", "feedback", "forward"}
        Where the setpoint enters (see :data:`STRUCTURES`); the gains are the same.  ``"forward"``
        runs an internal copy of ``model`` driven by the controller's input history (it is not
        advanced at rejected samples).
    on_nonfinite : {"hold", "raise"}
        A rejected sample (a NaN/inf or overflowing reading, setpoint or state, or an implausible
        reading) never reaches the actuator: ``"hold"`` returns the last output (clipped into the
        current limits) and leaves the controller state untouched (counted in ``n_nonfinite`` or
        ``n_implausible``); ``"raise"`` raises ``ValueError``, also without changing the state.  In
        manual mode the manual value is applied whatever the reading, and nothing is raised.
    law : {"state", "incremental", "velocity"}
        State-feedback law (Eq. 24, default), the incremental law (Eq. 36; not for the n = 1
        PID+ form, whose difference state is filtered, and only with ``structure="unity"``), or the
        velocity form of Eq. (24) for every form and structure: u_k = u_(k-1) - k_k (x_k - x_(k-1)),
        run as the state law whose integral state is rebased whenever the gain changes
        (z_(k-1) += (k_(k-1) - k_k) x_(k-1) / k_z,k, so that -k_k x_(k-1) = -k_(k-1) x_(k-1)).  Only
        increments of the signals enter, so the law is the same in absolute and in deviation
        variables: a scheduled gain never meets the operating point's offset (docs/conventions.md,
        "Deviation variables").  With a fixed gain it equals the state law exactly.
    u0, y0 : float, optional
        Operating point at start/reset: past inputs are u0, past outputs y0, and the integral
        state is initialised so that at zero error the law returns u0 (bumpless start).  An explicit
        u0 outside [u_min, u_max] raises ``ValueError``; the default u0 is 0 clipped into the limits.
        Both must be finite with |value| < :data:`SIGNAL_MAX`.
    y_range : (float, float), optional
        Physical range of the measurement: a reading outside it is implausible.
    dy_max : float, optional
        Largest plausible change of the reading per sample: a reading further than
        ``dy_max * j`` from the last accepted one, j samples ago, is implausible (so a real step is
        accepted after ``|step| / dy_max`` samples, a single glitch is not).
    k_max : float
        Largest admissible |k_i| (:data:`pidplus.control.K_MAX`): larger gains are held like lost
        controllability at a sample and refused with ``DesignError`` at the design/starting point.
    v0 : mapping or sequence, optional
        Models with measured inputs (MISO): their levels in the past at start/reset (a mapping
        name -> level or a sequence in ``model.inputs`` order; default 0.0 each).  Their lag states
        carry the LQ feedforward gains; :meth:`step` then needs ``v=`` (docs/conventions.md,
        "Multivariable NMSS and measured inputs").
    reference_tau : float, optional
        Two degrees of freedom (issue 26, Eqs. R1-R4, :mod:`pidplus.runtime._reference`): the setpoint
        drives a reference trajectory y_m with time constant ``reference_tau`` (seconds; 0 = as fast
        as the model and the actuator allow) shaped on the model's own one-step map, the model input
        u_ff that follows it is applied, and the law acts on y_m - y.  The loop's margins are the
        feedback's alone.  Only with ``structure="unity"`` and the state or velocity law, not with
        measured inputs; ``None`` (default): the setpoint enters the law directly.

    Attributes
    ----------
    schedule : GainSchedule
        The design (gain schedule) this controller runs.
    k : ndarray
        The gain vector used at the last sample (u = -k x).
    x : ndarray
        The NMSS state at the last sample (after any back-calculation).
    n_uncontrollable, n_nonfinite, n_implausible, n_limited : int
        Samples at which controllability was lost or a gain was not admissible (last valid gains
        held), non-finite or overflowing values were rejected, implausible readings were rejected,
        and the automatic output was limited.
    inputs : tuple of str
        The measured inputs (``()`` without them).
    v_held, n_v_held : tuple of str, int
        The measured inputs whose reading was unusable at the last sample (held at their last good
        value), and the count of such readings since ``reset()``.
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
        structure: str = "unity",
        on_nonfinite: str = "hold",
        law: str = "state",
        u0: float | None = None,
        y0: float = 0.0,
        y_range: tuple[float, float] | None = None,
        dy_max: float | None = None,
        k_max: float = K_MAX,
        v0: Mapping[str, float] | Sequence[float] | float | None = None,
        reference_tau: float | None = None,
    ) -> None:
        self.u_min, self.u_max, self.du_max = _check_limits(u_min, u_max, du_max)
        if on_nonfinite not in ("hold", "raise"):
            raise ValueError(f"on_nonfinite must be 'hold' or 'raise', got {on_nonfinite!r}")
        if law not in LAWS:
            raise ValueError(f"law must be 'state' (Eq. 24), 'incremental' (Eq. 36) or 'velocity' (Eq. 24 in "
                             f"increments), got {law!r}")
        if structure not in STRUCTURES:
            raise ValueError(f"structure must be one of {list(STRUCTURES)}, got {structure!r}")
        if law == "incremental" and structure != "unity":
            raise ValueError("the incremental law (Eq. 36) is written for structure='unity'")
        if y_range is not None:
            lo, hi = (float(v) for v in y_range)
            if not lo < hi:
                raise ValueError(f"y_range must be (lo, hi) with lo < hi, got {y_range!r}")
            y_range = (lo, hi)
        if dy_max is not None and not (float(dy_max) > 0):
            raise ValueError(f"dy_max must be positive, got {dy_max}")
        self.model, self.design = model, design
        self.dt = float(getattr(model, "dt", 1.0))
        self.on_nonfinite, self.law, self.structure = on_nonfinite, law, structure
        self.y_range, self.dy_max = y_range, None if dy_max is None else float(dy_max)
        self.schedule = GainSchedule(model, design, form, k_max=k_max)
        p = self.schedule
        if law == "incremental":
            incremental_coefficients(np.zeros(p.N), p.states, p.n)  # validates the form
        self.states, self.form, self.k_max = p.states, p.form, p.k_max
        self._n, self._nb = p.n, p.nb
        #: measured inputs (feedforward): names, lag-state counts, and the start levels
        self.inputs: tuple[str, ...] = p.inputs
        self._nv = p.nv
        self._v0 = self._check_v0(v0)
        self._has_de = self.form == "pid+"
        self._filtered = p.n == 1 and self._has_de
        self._state_law = law == "state"
        self._velocity = law == "velocity"
        self._feedback = structure != "unity"  # the error-like states act on -y (or -y_hat)
        self._forward = structure == "forward"
        self._plaus = y_range is not None or dy_max is not None
        self.reference_tau = None if reference_tau is None else float(reference_tau)
        self._ref: ModelReference | None = None
        if reference_tau is not None:
            if law == "incremental" or structure != "unity":
                raise ValueError(f"the model reference (reference_tau) is written for the state and velocity "
                                 f"laws with structure 'unity' (its error states act on y_m - y), got "
                                 f"law={law!r}, structure={structure!r}; drop reference_tau or change them")
            from pidplus.control._local import identified_model

            self._ref = ModelReference(identified_model(model), reference_tau, self.dt)
        #: the indices of the input-lag states u[k-1].. in x (the reference's share of them, Eq. R4)
        self._iu = [i for i, name in enumerate(self.schedule.states) if name.startswith("u[")]
        # the hot path reads its configuration in one tuple unpacking
        self._cfg = (p.n, p.nb, self._has_de, self._filtered, self._feedback, self._forward,
                     p.kind not in ("fixed", "affine") or self._aff1_possible(p), law != "incremental")
        ly, lu = model.lags
        self._ly, self._lu = max(int(ly), 1), max(int(lu), p.nb, 2)
        # the varying gains of the single-parameter affine schedule (issue 11: only those change)
        self._setup_fast()
        if u0 is None:
            u0 = _clip_float(0.0, self.u_min, self.u_max)
        self._u0, self._y0 = self._check_point(u0, y0)
        self.reset()

    @staticmethod
    def _aff1_possible(p: GainSchedule) -> bool:
        """Tell whether the kind is affine and the single-parameter fast path does not apply."""
        return p.kind == "affine" and not (p.interval is not None and not p.check_each)

    def _setup_fast(self) -> None:
        """Build the float evaluators of the varying parameters and the single-parameter affine path.

        A parameter is evaluated through ``Param.fn`` (what the model itself evaluates, so any input
        handling ``Param`` adds is inherited); when ``fn`` is the parameter's own expression, its
        compiled float form ``expr.scalar`` is called instead, falling back to ``Param.__call__``
        (numpy semantics) on a domain error.
        """
        p = self.schedule
        self._evals = [
            par.expr.scalar if par.expr is not None and par.fn is par.expr else par.fn for par in p.parameters
        ]
        self._aff1: tuple[Any, ...] | None = None
        if p.kind == "affine" and p.interval is not None and not p.check_each:
            c0, c1 = p.c0.tolist(), p.C[0].tolist()
            idx = [j for j, c in enumerate(c1) if c != 0.0]  # only these gains vary (issue 11)
            self._aff1 = (self._evals[0], p.parameters[0], p.interval[0], p.interval[1], idx, c0, c1)
        # the flat automatic sample of step(): the state law on a fixed or single-parameter affine gain
        self._lean_cfg: tuple[Any, ...] | None = None
        self._lean: tuple[Any, ...] | None = None  # the configuration and the state lists (_bind)
        if (self._state_law and not self._forward and not self._plaus and not p.nv and self._ref is None
                and (p.kind == "fixed" or (self._aff1 is not None and self._aff1[4]))):
            aff = None
            if self._aff1 is not None:  # (with at least one varying gain)
                f, _, lo, hi, idx, c0, c1 = self._aff1
                vary = [(j, c0[j], c1[j]) for j in idx]
                aff = (f, lo, hi, *vary[0], tuple(vary[1:]))
            off = 3 if self._has_de else 2
            s_lags = tuple((off + t, 1 + t) for t in range(max(p.n - 2, 0)))  # s_(k-2).. from eh[1..]
            iu, nu = off + len(s_lags), p.nb - 1  # u_(k-1).. from U[2..]
            u_lags = tuple((iu + t, 2 + t) for t in range(nu))
            # the law's tail: 2 = exactly u_(k-1), u_(k-2) (one expression), else the two loops
            tail: Any = 2 if (nu == 2 and not s_lags) else (s_lags, u_lags)
            self._lean_cfg = (self._feedback, self._filtered, self._has_de, aff, tail, iu)

    def _bind(self) -> None:
        """Bind the flat sample of :meth:`step` to the state lists (after reset, copy, unpickling)."""
        cfg = self._lean_cfg
        self._lean = None if cfg is None else (*cfg, self._eh, self._U, self._Y, self._k)
        self._fast = self._lean if self._manual is None else None

    # -- state ----------------------------------------------------------------------------------
    def _check_point(self, u0: Any, y0: Any) -> tuple[float, float]:
        u0, y0 = float(u0), float(y0)
        for name, v in (("u0", u0), ("y0", y0)):
            if not -SIGNAL_MAX < v < SIGNAL_MAX:
                raise ValueError(f"{name} = {v!r} is not a usable operating point (finite, |{name}| < "
                                 f"{SIGNAL_MAX:g}); pass the plant's steady state")
        if not self.u_min <= u0 <= self.u_max:
            raise ValueError(f"u0 = {u0!r} is outside the actuator limits [{self.u_min}, {self.u_max}]; "
                             "start from an input the actuator can apply")
        return u0, y0

    def _check_v0(self, v0: Any) -> tuple[float, ...]:
        """Validate the measured inputs' start levels (default 0.0 each)."""
        names = self.inputs
        if v0 is None:
            return (0.0,) * len(names)
        if not names:
            raise ValueError(f"v0 = {v0!r} given, but the model has no measured inputs; leave v0 out")
        vals = self._v_values(v0, "v0")
        for name, x in zip(names, vals, strict=True):
            if not -SIGNAL_MAX < x < SIGNAL_MAX:
                raise ValueError(f"v0[{name!r}] = {x!r} is not a usable level (finite, |v| < {SIGNAL_MAX:g})")
        return tuple(vals)

    def _v_values(self, v: Any, what: str) -> list[float]:
        """Return the measured inputs' values from a mapping, a sequence in ``inputs`` order or a number."""
        raw = _v_entries(v, self.inputs, what)
        out = []
        for x in raw:
            try:
                out.append(float(x))
            except (TypeError, ValueError):
                out.append(math.nan)
        return out

    def _read_v(self, v: Any) -> list[float]:
        """Measured inputs at this sample; an unusable value is replaced by the last good one (flagged)."""
        if v is None:
            raise ValueError(f"step() needs v=: the model has measured inputs {list(self.inputs)}; pass "
                             f"v={{{self.inputs[0]!r}: value, ..}} (a missing reading as nan: held)")
        vals = self._v_values(v, "v")
        held = []
        last = self._v_last
        for r, x in enumerate(vals):
            if -SIGNAL_MAX < x < SIGNAL_MAX:
                last[r] = x
            else:
                vals[r] = last[r]
                held.append(self.inputs[r])
        self.v_held: tuple[str, ...] = tuple(held)
        if held:
            self.n_v_held += len(held)
            if self.on_nonfinite == "raise" and self._manual is None:
                raise ValueError(f"non-finite or overflowing measured input(s) {held}; state unchanged")
        return vals

    def _v_flat(self, vh: list[list[float]]) -> list[float]:
        """Return the measured inputs' lag states in state order from the per-input histories."""
        return [x for h in vh for x in h]

    def reset(self, u0: float | None = None, y0: float | None = None, *,
              v0: Mapping[str, float] | Sequence[float] | float | None = None) -> None:
        """Forget the past; start at the operating point (u0, y0) with zero error.

        ``v0`` (models with measured inputs): their levels in the past (default: those given at
        construction, else 0.0); the bumpless start includes their feedforward terms.

        The mode is kept: a controller in manual stays in manual with its output (and rate
        bypass); only :meth:`set_auto` returns it to automatic.  Raises ``ValueError`` (nothing
        changed) when u0/y0 are unusable, and ``DesignError`` when a parameter, the gain or the
        integral state is not finite (or the gain not admissible) there.
        """
        u0, y0 = self._check_point(self._u0 if u0 is None else u0, self._y0 if y0 is None else y0)
        v0t = self._v0 if v0 is None else self._check_v0(v0)
        old = self._u0, self._y0, self._v0
        manual, bypass = getattr(self, "_manual", None), getattr(self, "_bypass", False)  # the mode, kept
        self._u0, self._y0, self._v0 = u0, y0, v0t
        try:
            self._reset()
        except ValueError:
            self._u0, self._y0, self._v0 = old
            raise
        if manual is not None:
            self.manual_u = manual
            self._bypass = bypass

    def _reset(self) -> None:
        p = self.schedule
        st = initial_state(p, self._u0, self._y0, self._feedback, self._ly, self._lu, self._v0)
        # The histories are kept in the form the parameters read them at chi_(k+1) (Y[i] =
        # y_(k+1-i), U[j] = u_(k+1-j)), so the hot path builds no lists: after a step
        # _Y = [nan, y_k, y_(k-1), ..] and _U = [nan, u_k (stand-in for u_(k+1)), u_k, u_(k-1), ..].
        Y, U, kl, P, z, s0 = st["Y"], st["U"], st["k"], st["P"], st["z"], st["s0"]
        # commit
        self._Y: list[float] = Y
        self._U: list[float] = U
        self._Yh = list(Y) if self._forward else []  # the internal model's outputs, as Y
        self._eh = [s0] * (p.n + 1)  # _eh[i] = s_(k-i)
        self._de = 0.0
        self._z = z
        self._k, self._P = kl, P
        # measured inputs: vh[r] = [v_k, v_(k-1), ..] (the lag states), the last good readings
        self._vh: list[list[float]] = [[v] * k for v, k in zip(self._v0, p.nv, strict=True)]
        self._v_last: list[float] = list(self._v0)
        self.v_held = ()
        self.n_v_held = 0
        self._x_list: list[float] | None = state_vector(z, s0, 0.0, self._eh[2 : p.n], U[2 : p.nb + 1],
                                                      self._has_de, self._v_flat(self._vh))
        self._u_raw = self._u0
        self._y_ref: float | None = None  # last accepted reading (dy_max)
        self._dy_n = 1  # samples since then
        self._manual: float | None = None
        self._bypass = False
        self.n_uncontrollable = self.n_nonfinite = self.n_implausible = self.n_limited = 0
        self._duff = 0.0  # the last sample's reference increment (Eq. R4; :attr:`components`)
        if self._ref is not None:
            self._ref.reset(self._u0, self._y0)
        self._bind()

    def set_manual(self, u: float, *, bypass_rate: bool = False) -> None:
        """Switch to manual: ``step`` applies ``u`` (clipped into the limits) whatever the reading.

        The output moves toward ``u`` at most ``du_max`` per sample unless ``bypass_rate=True``.
        The integral state tracks the applied value, so the return to automatic is bumpless.
        """
        u = float(u)
        if not -SIGNAL_MAX < u < SIGNAL_MAX:
            raise ValueError(f"the manual output must be finite, got {u!r}")
        self.manual_u = _clip_float(u, self.u_min, self.u_max)
        self._bypass = bool(bypass_rate)

    def set_auto(self) -> None:
        """Return to automatic control (bumpless: the integral state already tracks the output)."""
        self.manual_u = None
        self._bypass = False

    def set_limits(self, u_min: float | None = None, u_max: float | None = None, *,
                   du_max: float | None | str = "keep") -> None:
        """Change the actuator limits (and with ``du_max=`` the rate limit; ``None`` removes it).

        The next output is inside the new limits even when that breaks the rate limit (limits win).
        """
        lo = self.u_min if u_min is None else u_min
        hi = self.u_max if u_max is None else u_max
        du = self.du_max if du_max == "keep" else du_max
        self.u_min, self.u_max, self.du_max = _check_limits(lo, hi, du)  # type: ignore[arg-type]
        if self._manual is not None:
            self.manual_u = _clip_float(self._manual, self.u_min, self.u_max)

    @property
    def reference_trusted_u(self) -> tuple[float, float] | None:
        """The input range the model reference trusts its model in (Eq. R5), or None.

        None without a reference or for a model without a data range (the actuator limits then).
        """
        return None if self._ref is None else self._ref.trusted

    @property
    def auto(self) -> bool:
        """True in automatic mode."""
        return self._manual is None

    @property
    def manual_u(self) -> float | None:
        """The manual output (``None`` in automatic mode); set it with :meth:`set_manual`."""
        return self._manual

    @manual_u.setter
    def manual_u(self, u: float | None) -> None:
        self._manual = u
        self._fast = self._lean if u is None else None  # step() runs its flat sample in auto only

    def named_gains(self) -> dict[str, float]:
        """Return the current gains by name (Eq. 25, positive-PID sign convention)."""
        return named_gains(self.k, self.states)

    # -- one sample -----------------------------------------------------------------------------
    def _values(self) -> list[Any]:
        """Evaluate the varying parameters at chi_(k+1), through the public ``Param`` callables."""
        Y, U = self._Y, self._U
        try:
            return [f(Y, U) for f in self._evals]
        except (ArithmeticError, ValueError):  # a domain error: numpy semantics (inf/nan), gains held
            out = []
            for par in self.schedule.parameters:
                try:
                    with np.errstate(all="ignore"):
                        out.append(float(par(Y, U)))
                except (ArithmeticError, ValueError):  # a user callable failed
                    out.append(math.nan)
            return out

    def _param_values(self) -> list[Any]:
        """Compatibility name of :meth:`_values` (the compiled batch kernel reads it)."""
        return self._values()

    def _schedule_gain(self) -> tuple[list[float], Any] | None:
        """Gains from F_(k+1), g_(k+1) for the general kinds; ``None`` when not usable (held)."""
        p = self.schedule
        vals = self._values()
        if not all(map(math.isfinite, vals)):
            return None
        if p.kind == "affine":
            kv = p.c0.tolist()
            for v, row in zip(vals, p.C.tolist(), strict=True):
                kv = [ki + v * ci for ki, ci in zip(kv, row, strict=True)]
            ok = p.admissible(kv) and (not p.check_each or p.is_controllable(p.theta(vals)))
            return (kv, self._P) if ok else None
        th = p.theta(vals)
        if not p.is_controllable(th):
            return None
        try:
            s = None if p.signal is None else float(p.signal_value(self._Y, self._U))  # the margin kind
            k, P = p.gain(th, self._P, s=s)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError):
            return None
        kl = np.asarray(k, float).tolist()
        if not p.admissible(kl):
            return None
        return kl, P

    def _x_now(self) -> list[float]:
        """Return x_k of the last sample (kept, or built after a flat sample of :meth:`step`).

        The committed state holds z_k, s_k, de_k and the lags the law read (U shifted by one).
        """
        x = self._x_list
        if x is None:
            n, nb = self._n, self._nb
            eh = self._eh
            x = state_vector(self._z, eh[0], self._de, eh[2:n], self._U[3 : nb + 2], self._has_de,
                             self._v_flat(self._vh))
        return x

    def _track(self, u_applied: Any) -> None:
        """Tracking (external reset feedback): the actuator applied ``u_applied`` at the last sample."""
        self._x_list = self._x_now()  # before the integral state and the history change
        try:
            ua = float(u_applied)
        except (TypeError, ValueError):
            ua = math.nan
        if not -SIGNAL_MAX < ua < SIGNAL_MAX:
            self.n_nonfinite += 1  # ignored: the commanded value is assumed applied
            return
        U = self._U
        if ua != U[2]:
            z = back_calculate(self._z, U[2], ua, _kz(self._k[0]))  # -k_(k-1) x_(k-1) = u_applied
            if math.isfinite(z):
                self._z = z
                U[1] = U[2] = ua
            else:
                self.n_nonfinite += 1

    def _reject(self, r: Any, y: Any, implausible: bool) -> float:
        """Handle a sample whose reading, setpoint or would-be state is unusable (see ``on_nonfinite``)."""
        self._x_list = self._x_now()  # before the integral state and the history change
        if implausible:
            self.n_implausible += 1
        else:
            self.n_nonfinite += 1
        self._dy_n += 1
        U = self._U
        manual = self._manual
        if manual is None:
            if self.on_nonfinite == "raise":
                what = "implausible" if implausible else "non-finite or overflowing"
                raise ValueError(f"{what} measurement or setpoint (r={r}, y={y}); state unchanged")
            u: float = _clip_float(U[2], self.u_min, self.u_max)
            if u != U[2]:  # the limits moved past the held output: it moves with them (tracked)
                self._z = back_calculate(self._z, U[2], u, _kz(self._k[0]))
                U[1] = U[2] = u
            return u
        # manual wins: apply the manual value; the error states are held, the integral tracks u
        du = None if self._bypass else self.du_max
        u = cast(float, limit(manual, U[2], self.u_min, self.u_max, du, _clip_float))
        p = self.schedule
        x = state_vector(self._z, self._eh[0], self._de, self._eh[2 : p.n], U[2 : p.nb + 1], self._has_de,
                         self._v_flat(self._vh))
        u_raw = law(self._k, x)
        z = back_calculate(self._z, u_raw, u, _kz(self._k[0]))
        if math.isfinite(z):
            self._z = x[0] = z
            self._x_list, self._u_raw = x, u_raw
        U[1] = u
        U.insert(1, u)
        U.pop()
        return u

    def step(self, r: float, y: float, u_applied: float | None = None, *,
             v: Mapping[str, float] | Sequence[float] | float | None = None) -> float:
        """One control sample: setpoint r_k and measurement y_k in, u_k out.

        ``v`` (required iff the model has measured inputs): their readings v_k at this sample, a
        mapping name -> value or a sequence in :attr:`inputs` order; they enter the law through their
        lag states (the feedforward, docs/conventions.md "Measured inputs").  A non-finite or
        overflowing reading is replaced by the input's last good value (``v_held`` names them,
        ``n_v_held`` counts them; ``on_nonfinite="raise"`` raises instead, in automatic mode).

        ``u_applied`` (optional): the value the actuator really applied after the previous sample
        (a position read-back, or the value an override or a lower actuator limit let through); it
        replaces the newest input of the history and the integral state is back-calculated to it.
        The phases below follow the output contract of ``docs/conventions.md``.

        The automatic sample of the state law with a fixed or single-parameter affine gain (the
        demonstrators' case) runs here as flat float code (issue 11); every other configuration
        (manual mode, the forward structure, the incremental law, per-sample designs, plausibility
        checks) runs :meth:`_step_general`.  Both perform the same floating-point operations in the
        same order as :func:`difference`, :func:`law`, :func:`limit` and :func:`back_calculate`
        (bit-identical outputs, tests/test_step_fast.py).
        """
        # -- measure: setpoint and reading usable (finite, |.| < SIGNAL_MAX) ----------------------
        if v is not None or self._nv:
            self._v_now = self._read_v(v) if self._nv else self._no_v(v)
        if u_applied is not None:
            self._track(u_applied)
        if not (_NEG_SIGNAL_MAX < y < SIGNAL_MAX and _NEG_SIGNAL_MAX < r < SIGNAL_MAX):
            return self._reject(r, y, False)
        fast = self._fast  # None in manual mode and for the configurations listed above
        if fast is None:
            return self._step_general(r, y)
        feedback, filtered, has_de, aff, tail, iu, eh, U, Y, k = fast
        e = r - y
        s = -y if feedback else e
        de = 0.5 * (s - eh[0] + self._de) if filtered else s - eh[0]  # Eq. (20) or Eq. (11)
        Y.insert(1, y)
        y_last = Y.pop()  # to undo the push if the sample is rejected below
        # -- schedule: the gain at chi_(k+1), only the varying gains (last valid gain held) ------
        if aff is not None:
            f, lo, hi, j, c0j, c1j, more = aff
            try:
                v = f(Y, U)
            except (ArithmeticError, ValueError):  # a domain error: numpy semantics, or a failed callable
                v = _value_numpy(self.schedule.parameters[0], Y, U)
            if lo <= v <= hi:  # finite and every |k_i| <= k_max
                k_old = k[j] if not more else list(k)  # restored if the sample is rejected below
                k[j] = c0j + v * c1j
                if more:
                    for ik, c0i, c1i in more:
                        k[ik] = c0i + v * c1i
            else:
                k_old = None
                self.n_uncontrollable += 1
        # -- law: u = -k x (Eq. 24) over x_k of Eq. (8), in state order, without building x -----
        z = self._z + e  # the integral of the error r - y
        u_raw = -(k[0] * z) - k[1] * s - k[2] * de if has_de else -(k[0] * z) - k[1] * s
        if tail == 2:  # u_(k-1), u_(k-2) (U[j] = u_(k+1-j)): the demonstrators' layout
            u_raw = u_raw - k[iu] * U[2] - k[iu + 1] * U[3]
        else:
            s_lags, u_lags = tail
            for ik, ih in s_lags:  # s_(k-2).. (n >= 3; eh before its push: eh[ih] = s_(k-1-ih))
                u_raw -= k[ik] * eh[ih]
            for ik, ih in u_lags:  # u_(k-1)..
                u_raw -= k[ik] * U[ih]
        # -- limits: rate limit, then the actuator limits ---------------------------------------
        u_min, u_max, du = self.u_min, self.u_max, self.du_max
        u: float
        if du is not None:
            u = limit(u_raw, U[2], u_min, u_max, du, _clip_float)
        else:  # limit() without the calls
            u = u_max if u_raw > u_max else (u_min if u_raw < u_min else u_raw)
        # -- back-calculation: -k x' = u (anti-windup) ------------------------------------------
        if u != u_raw:
            self.n_limited += 1
            if k[0] != 0.0:
                z = z + (u_raw - u) / k[0]  # back_calculate()
        # -- commit: only finite states (check before commit), else reject the sample ----------
        if (z + u_raw) * 0.0 != 0.0:  # z + u_raw is inf or nan (x * 0.0 is +-0.0 for finite x)
            Y.pop(1)
            Y.append(y_last)
            if aff is not None and k_old is not None:
                if more:
                    k[:] = k_old
                else:
                    k[j] = k_old
            self.n_limited -= u != u_raw
            return self._reject(r, y, False)
        self._z, self._de = z, de
        eh.insert(0, s)
        eh.pop()
        U[1] = u
        U.insert(1, u)
        U.pop()
        self._x_list, self._u_raw = None, u_raw  # x_k is built when read (:meth:`_x_now`)
        return u

    def _no_v(self, v: Any) -> list[float]:
        raise ValueError(f"v = {v!r} given, but the model has no measured inputs; leave v out (or "
                         "identify a model with measured inputs)")

    def _step_general(self, r: float, y: float) -> float:
        """Run the sample after the measure phase, for every configuration (see :meth:`step`).

        The forward structure, the incremental law, the general schedules, plausibility checks and
        manual mode; :meth:`step` runs the common automatic case itself.
        """
        if self._plaus and not self._plausible(y):
            return self._reject(r, y, True)
        self._x_list = self._x_now()  # before the histories change
        n, nb, has_de, filtered, feedback, forward, general, state_law = self._cfg
        eh, U, Y = self._eh, self._U, self._Y  # before the update U[2 + j] = u_(k-1-j)
        # -- reference (Eqs. R1-R3): the law follows y_m, the model's input u_ff is added ----------
        ref, duff, ref_next = self._ref, 0.0, None
        if ref is not None and self._manual is None:
            ym, uff, ym_next = ref.propose(r, self.u_min, self.u_max, self.du_max)
            if ym == ym:  # the model could be evaluated (else: r itself, no increment, re-seeded)
                r, ref_next = ym, (uff, ym_next)
        e = r - y
        if forward:  # the internal model: y_hat_k from its own past outputs and the inputs
            Yh = self._Yh
            if self._nv:  # V[name][j] = v_(k-j): this sample's reading, then the committed lags
                V = {nm: [vn, *h] for nm, vn, h in zip(self.inputs, self._v_now, self._vh, strict=True)}
                yh = float(self.model.output(Yh, U[1:], V))
            else:
                yh = float(self.model.output(Yh, U[1:]))
            s = -yh
        else:
            s = -y if feedback else e
        de = difference(s, eh[0], self._de, filtered)  # Eq. (11) or Eq. (20)
        y_last, s_last = Y[-1], eh[-1]  # to undo the pushes if the sample is rejected below
        eh.insert(0, s)
        eh.pop()
        Y.insert(1, y)
        Y.pop()
        # -- schedule: the gain at chi_(k+1) (last valid gain held when not usable) --------------
        k, P = self._k, self._P
        k_old = None
        aff = self._aff1
        if aff is not None:  # one varying parameter, affine gain: only the varying gains change
            f, par, lo, hi, idx, c0, c1 = aff
            try:
                v = f(Y, U)
            except (ArithmeticError, ValueError):  # a domain error: numpy semantics, or a failed callable
                v = _value_numpy(par, Y, U)
            if lo <= v <= hi:  # finite and every |k_i| <= k_max
                k_old = list(k)  # restored if the sample is rejected below
                for j in idx:
                    k[j] = c0[j] + v * c1[j]
            else:
                self.n_uncontrollable += 1
        elif general:
            kn = self._schedule_gain()
            if kn is None:
                self.n_uncontrollable += 1
            else:
                k, P = kn
        # -- velocity form: rebase the integral state on the new gain (see ``law``) ----------------
        z_prev = self._z
        if self._velocity and k[0] != 0.0:
            k_prev = k_old if k_old is not None else (self._k if k is not self._k else None)
            if k_prev is not None:
                xp = self._x_list  # x_(k-1), set above before the histories changed
                z_prev = z_prev + (law(k, xp) - law(k_prev, xp)) / k[0]
        # -- state: x_k of Eq. (8) --------------------------------------------------------------
        z = z_prev + e  # the integral of the error r - y in every structure
        if self._nv:  # the measured inputs' lag states with this sample's readings
            vh = [[v, *h[:-1]] for v, h in zip(self._v_now, self._vh, strict=True)]
            x = state_vector(z, s, de, eh[2:n], U[2 : nb + 1], has_de, self._v_flat(vh))
        else:
            x = state_vector(z, s, de, eh[2:n], U[2 : nb + 1], has_de)
        # -- law: u = -k x (Eq. 24) or the incremental law (Eq. 36) ------------------------------
        if state_law:
            u_law: float = law(k, x)
        else:
            u_law = incremental_u(incremental_coefficients(k, self.states, n), eh, U[1:], n, nb)
        if ref is not None and ref_next is not None:  # (Eq. R4): the law on u - u_ff
            Uf = ref.U  # Uf[j] = u_ff,(k-1-j)
            duff = ref_next[0] - Uf[0]
            for j, i in enumerate(self._iu):
                duff += k[i] * (Uf[j] - Uf[j + 1])
        u_raw = u_law + duff  # (duff = 0 without the reference)
        # -- limits: manual value or rate limit, then the actuator limits ----------------------
        manual = self._manual
        if manual is None:
            du = self.du_max
            if du is None and self.u_min <= u_raw <= self.u_max:
                u = u_raw  # what limit() returns here, without the calls (the unsaturated hot path)
            else:
                u = limit(u_raw, U[2], self.u_min, self.u_max, du, _clip_float)
        else:
            u = limit(manual, U[2], self.u_min, self.u_max, None if self._bypass else self.du_max,
                      _clip_float)
        # -- back-calculation: -k x' = u (anti-windup, bumpless transfer; the reference's increment) -
        limited = manual is None and u != u_raw
        if u != u_law:
            self.n_limited += limited
            if k[0] != 0.0:
                x[0] = z = back_calculate(z, u_law, u, k[0])
        # -- commit: only finite states (check before commit), else reject the sample ----------
        if not -math.inf < z + u_raw < math.inf:  # (a non-finite y_hat lands here too)
            eh.pop(0)
            eh.append(s_last)
            Y.pop(1)
            Y.append(y_last)
            if k_old is not None:
                k[:] = k_old
            if u != u_law:
                self.n_limited -= limited
            return self._reject(r, y, False)
        if k is not self._k:  # a new gain from the general schedules
            self._k = k
            self._P = P
            self._bind()
        self._z, self._de = z, de
        if self._nv:
            self._vh = vh
        if forward:
            Yh.insert(1, yh)
            Yh.pop()
        U[1] = u
        U.insert(1, u)
        U.pop()
        self._x_list, self._u_raw, self._duff = x, u_law, duff
        if ref is not None:
            if ref_next is not None:
                ref.commit(*ref_next)
            else:  # manual mode, or the model failed: the reference restarts at the measurement
                ref.seed(u, y)
        if self._plaus:
            self._y_ref, self._dy_n = y, 1
        return u

    def _plausible(self, y: float) -> bool:
        rg = self.y_range
        if rg is not None and not rg[0] <= y <= rg[1]:
            return False
        ref = self._y_ref
        return self.dy_max is None or ref is None or abs(y - ref) <= self.dy_max * self._dy_n

    # -- views ----------------------------------------------------------------------------------
    @property
    def u0(self) -> float:
        """The operating-point input the controller starts from after ``reset()``."""
        return self._u0

    @property
    def y0(self) -> float:
        """The operating-point output assumed for the past at ``reset()``."""
        return self._y0

    @property
    def v0(self) -> tuple[float, ...]:
        """The measured inputs' levels assumed for the past at ``reset()`` (``()`` without them)."""
        return self._v0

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
        return np.array(self._k)

    @property
    def x(self) -> NDArray[np.float64]:
        """The NMSS state x_k at the last sample (after any back-calculation)."""
        return np.array(self._x_now())

    @property
    def components(self) -> dict[str, float]:
        """The last sample's terms of u = -k x (Eq. 24), before the limits.

        ``I`` (integral), ``P`` (the error/-y state and its lags), ``D`` (difference state),
        ``compensator`` (past inputs); their sum ``u_raw``, the applied ``u`` and
        ``back_calculation`` = u - u_raw.
        """
        k, x = self._k, list(self._x_now())
        u = self._U[2]
        x[0] = back_calculate(x[0], u, self._u_raw, _kz(k[0]))  # z before the back-calculation
        terms = {"I": 0.0, "P": 0.0, "D": 0.0, "compensator": 0.0}
        if self._nv:
            terms["feedforward"] = 0.0
        nx = self.schedule.n_feedback
        for t, (name, ki, xi) in enumerate(zip(self.states, k, x, strict=True)):
            key = ("I" if name == "z" else "D" if name == "de" else "compensator" if name[0] == "u"
                   else "feedforward" if t >= nx else "P")
            terms[key] -= ki * xi
        terms["u_raw"] = self._u_raw
        if self._ref is not None:  # the reference's increment (Eq. R4) joins the law's output
            terms["reference"] = self._duff
            terms["u_raw"] = self._u_raw + self._duff
        terms["u"] = u
        terms["back_calculation"] = u - terms["u_raw"]
        return terms

    def __repr__(self) -> str:
        mode = "auto" if self._manual is None else f"manual {self._manual!r}"
        return (f"SDPPIDPlus(kind={self.schedule.kind!r}, states={list(self.states)}, "
                f"structure={self.structure!r}, law={self.law!r}, u=[{self.u_min}, {self.u_max}], "
                f"du_max={self.du_max}, {mode}, u_last={self._U[2]!r})")

    # -- copies and pickling: the design is shared (immutable), the run-time state is copied ------
    _STATE = ("_Y", "_U", "_Yh", "_eh", "_k", "_x_list")

    def __copy__(self) -> SDPPIDPlus:
        new = object.__new__(type(self))
        new.__dict__.update(self.__dict__)
        for name in self._STATE:
            v = getattr(self, name)
            setattr(new, name, v if v is None else list(v))
        new._vh = [list(h) for h in self._vh]
        new._v_last = list(self._v_last)
        if self._ref is not None:
            new._ref = self._ref.copy()
        if self._P is not None:
            new._P = np.array(self._P)
        new._bind()
        return new

    def __deepcopy__(self, memo: dict[int, Any]) -> SDPPIDPlus:
        return self.__copy__()

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        for name in ("schedule", "_aff1", "_evals", "_lean_cfg", "_lean", "_fast"):  # rebuilt (callables)
            state.pop(name, None)
        state["_form_arg"] = self.form
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        form = state.pop("_form_arg")
        self.__dict__.update(state)
        self.schedule = GainSchedule(self.model, self.design, form, k_max=self.k_max)
        self._setup_fast()
        self._bind()

    @property
    def plan(self) -> GainSchedule:
        """Deprecated name of :attr:`schedule`."""
        return self.schedule

    def batch(self, n_runs: int) -> BatchSDPPIDPlus | ScalarRuns:
        """Return a vectorised controller running ``n_runs`` independent loops at once (same design).

        With the model reference (``reference_tau``), which the batch does not vectorise, the runs
        are copies of this controller stepped one by one (:class:`ScalarRuns`, the same interface).
        """
        if self._ref is not None:
            return ScalarRuns(self, n_runs)
        return BatchSDPPIDPlus(self, n_runs)


class ScalarRuns:
    """Copies of scalar :class:`SDPPIDPlus` controllers with the batch interface, stepped one by one.

    For what :class:`BatchSDPPIDPlus` does not vectorise (the model reference, the incremental law):
    each run is a copy of its controller, so its outputs are the scalar's by construction, at the
    cost of one Python call per run and sample.  ``ctrl`` is one controller (``n_runs`` copies of
    it) or a population of candidates (``n_runs`` copies of each, candidate-major: ``tune``'s).
    The configuration attributes are the first controller's.
    """

    _COUNTERS = ("n_uncontrollable", "n_nonfinite", "n_implausible", "n_limited")

    def __init__(self, ctrl: SDPPIDPlus | Sequence[SDPPIDPlus], n_runs: int = 1) -> None:
        n_runs = int(n_runs)
        if n_runs < 1:
            raise ValueError(f"n_runs must be at least 1, got {n_runs}")
        ctrls = [ctrl] if isinstance(ctrl, SDPPIDPlus) else list(ctrl)
        if not ctrls:
            raise ValueError("ScalarRuns needs at least one controller")
        self.runs = [copy.copy(c) for c in ctrls for _ in range(n_runs)]
        self.N = len(self.runs)
        c0 = ctrls[0]
        for name in ("schedule", "model", "design", "u_min", "u_max", "du_max", "dt", "law", "structure",
                     "states", "inputs", "on_nonfinite", "y_range", "dy_max", "k_max", "reference_tau"):
            setattr(self, name, getattr(c0, name))
        self.reset()

    def reset(self, u0: float | None = None, y0: float | None = None, *,
              v0: Sequence[float] | None = None) -> None:
        """Every run back to the operating point (u0, y0) with zero error (see ``SDPPIDPlus.reset``)."""
        for c in self.runs:
            c.reset(u0, y0, v0=v0)

    @property
    def u0(self) -> float:
        return self.runs[0].u0

    @property
    def y0(self) -> float:
        return self.runs[0].y0

    def step(self, r: NDArray[np.float64] | float, y: NDArray[np.float64],
             u_applied: NDArray[np.float64] | None = None, *, v: Any = None) -> NDArray[np.float64]:
        """One sample of every run: arrays of shape (n_runs,) in and out (``r`` may be a scalar)."""
        if v is not None:
            raise ValueError("the model reference is written for models without measured inputs")
        ra = np.broadcast_to(np.asarray(r, dtype=float), (self.N,))
        ya = np.asarray(y, dtype=float).reshape(self.N)
        ua = None if u_applied is None else np.broadcast_to(np.asarray(u_applied, dtype=float), (self.N,))
        return np.array([c.step(float(ra[i]), float(ya[i]), None if ua is None else float(ua[i]))
                         for i, c in enumerate(self.runs)])

    def __getattr__(self, name: str) -> Any:
        if name in ScalarRuns._COUNTERS:
            return np.array([getattr(c, name) for c in self.__dict__["runs"]], dtype=int)
        raise AttributeError(name)


def initial_state(
    schedule: GainSchedule, u0: float, y0: float, feedback: bool, ly: int, lu: int,
    v0: Sequence[float] = (),
) -> dict[str, Any]:
    """Build the controller state at the operating point (u0, y0) with zero error, checked finite.

    One implementation for the scalar and the batch controller: the histories in the layout of
    the parameters at chi_(k+1), the varying parameter values, the gain (admissible), the integral
    state of the bumpless start, and the start value s0 of the error states (0, or -y0 for the
    feedback structure).  Raises ``DesignError`` naming the parameter and the point.
    """
    p = schedule
    Y = [math.nan] + [y0] * (ly + 1)
    U = [math.nan, u0] + [u0] * (lu + 1)
    vals = []
    for par in p.parameters:
        why = ""
        with np.errstate(all="ignore"):
            try:
                v = par(Y, U)
            except (ArithmeticError, ValueError) as exc:
                v, why = math.nan, f" ({exc})"
        if not np.all(np.isfinite(v)):
            raise DesignError(
                f"parameter {par.name} = {par.text()} is {v} at the starting point (y0 = {y0!r}, "
                f"u0 = {u0!r}){why}; start from an operating point where it is finite "
                "(SDPPIDPlus(..., y0=..., u0=...) or reset(u0=..., y0=...))"
            )
        vals.append(float(v))
    th = p.theta(vals)
    where = f"the starting point (y0 = {y0!r}, u0 = {u0!r})"
    if not p.is_controllable(th):
        raise DesignError(f"the NMSS is not controllable at {where}")
    try:
        s = None if p.signal is None else float(p.signal_value(Y, U))  # the margin kind's R(s), Eq. M3
        k, P = p.gain(th, None, s=s)
    except (ValueError, ArithmeticError) as exc:
        raise DesignError(f"no margin-scheduled gain at {where}: {exc}") from None
    kl = p._check_design_gain(k, where).tolist()
    s0 = -y0 if feedback else 0.0
    has_de = p.form == "pid+"
    if p.nv:  # the measured inputs' states hold v0: their feedforward terms join the bumpless start
        nx = p.n_feedback
        z = _start_z(kl[:nx], s0, u0, has_de, p.n, p.nb)
        vrest = sum(kl[nx + t] * x for t, x in enumerate(x for v, k in zip(v0, p.nv, strict=True)
                                                          for x in [v] * k))
        if kl[0] != 0.0:
            z -= vrest / kl[0]
    else:
        z = _start_z(kl, s0, u0, has_de, p.n, p.nb)
    if not math.isfinite(z):
        raise DesignError(f"the integral state is not finite at {where} (k[z] = {kl[0]!r})")
    return {"Y": Y, "U": U, "vals": vals, "k": kl, "P": P, "z": z, "s0": s0}


class BatchSDPPIDPlus:
    """``n_runs`` independent SDP-PID+ controllers advanced together (numpy, vectorised over runs).

    The same law and the same output contract as :meth:`SDPPIDPlus.step` -- the per-sample pieces
    are the very functions the scalar controller calls, here on arrays of shape (n_runs,) (the tests
    check sample-by-sample agreement).  Built from a scalar controller's public configuration
    (schedule, limits, structure, policies, operating point); it never reads its private state.

    ``r`` and ``y`` are arrays of shape (n_runs,) (``r`` may be a scalar).  Gains of the ``fixed``,
    ``affine`` and ``lq`` kinds are vectorised; per-sample Riccati and pole placement loop over the
    runs.  Manual mode (:meth:`set_manual`) applies to every run; ``u`` may differ per run.
    """

    def __init__(self, ctrl: SDPPIDPlus, n_runs: int) -> None:
        if getattr(ctrl, "reference_tau", None) is not None:
            raise ValueError("BatchSDPPIDPlus does not vectorise the model reference (reference_tau); use "
                             "ctrl.batch(n_runs), which runs copies of the scalar controller (ScalarRuns)")
        if ctrl.law not in ("state", "velocity"):
            raise ValueError("batch mode runs the state-feedback law (Eq. 24) and its velocity form")
        self.law = ctrl.law
        n_runs = int(n_runs)
        if n_runs < 1:
            raise ValueError(f"n_runs must be at least 1, got {n_runs}")
        self.schedule, self.model, self.design = ctrl.schedule, ctrl.model, ctrl.design
        self.N = n_runs
        self.u_min, self.u_max, self.du_max, self.dt = ctrl.u_min, ctrl.u_max, ctrl.du_max, ctrl.dt
        self.on_nonfinite, self.structure, self.states = ctrl.on_nonfinite, ctrl.structure, ctrl.states
        self.y_range, self.dy_max, self.k_max = ctrl.y_range, ctrl.dy_max, ctrl.k_max
        self._u0, self._y0 = ctrl.u0, ctrl.y0
        self.inputs, self._nv, self._v0 = ctrl.inputs, ctrl.schedule.nv, ctrl.v0
        self._evals: list[Any] | None = None
        self._setup()
        self.reset()

    def _setup(self) -> None:
        p = self.schedule
        self._has_de = p.form == "pid+"
        self._filtered = p.n == 1 and self._has_de
        self._feedback = self.structure != "unity"
        self._forward = self.structure == "forward"
        self._plaus = self.y_range is not None or self.dy_max is not None
        ly, lu = self.model.lags
        self._ly, self._lu = max(int(ly), 1), max(int(lu), p.nb, 2)
        # the fallback row U[1] (u_k at chi_(k+1)) is kept only if some parameter may read it
        self._u1 = any(par.u_lags is None or 1 in par.u_lags for par in p.parameters)
        self._reads_y = any(par.y_lags is None or bool(par.y_lags) for par in p.parameters)
        self._aff_rows = list(zip(p.c0.tolist(), p.C[0].tolist(), strict=True)) if p.kind == "affine" else []

    @property
    def plan(self) -> GainSchedule:
        """Deprecated name of :attr:`schedule`."""
        return self.schedule

    @property
    def u0(self) -> float:
        """The operating-point input after ``reset()``."""
        return self._u0

    @property
    def y0(self) -> float:
        """The operating-point output after ``reset()``."""
        return self._y0

    def reset(self, u0: float | None = None, y0: float | None = None, *,
              v0: Sequence[float] | None = None) -> None:
        """Every run back to the operating point (u0, y0) with zero error, the mode kept (see ``reset``).

        ``v0``: the measured inputs' levels in ``inputs`` order (default: the scalar controller's).
        """
        v0t = self._v0 if v0 is None else tuple(float(x) for x in v0)
        if len(v0t) != len(self._nv) or not all(-SIGNAL_MAX < x < SIGNAL_MAX for x in v0t):
            raise ValueError(f"v0 = {v0!r} must give a finite level for each measured input "
                             f"{list(self.inputs)}")
        u0 = self._u0 if u0 is None else float(u0)
        y0 = self._y0 if y0 is None else float(y0)
        for name, v in (("u0", u0), ("y0", y0)):
            if not -SIGNAL_MAX < v < SIGNAL_MAX:
                raise ValueError(f"{name} = {v!r} is not a usable operating point")
        if not self.u_min <= u0 <= self.u_max:
            raise ValueError(f"u0 = {u0!r} is outside the actuator limits [{self.u_min}, {self.u_max}]")
        p, N = self.schedule, self.N
        st = initial_state(p, u0, y0, self._feedback, self._ly, self._lu, v0t)
        manual, bypass = getattr(self, "manual_u", None), getattr(self, "_bypass", False)  # kept
        self._u0, self._y0, self._v0 = u0, y0, v0t
        # measured inputs: per input an array (Mv_r, n_runs) of [v_k, v_(k-1), ..]; last good readings
        self._vh = [np.full((k, N), v) for v, k in zip(v0t, self._nv, strict=True)]
        self._v_last = np.tile(np.asarray(v0t, dtype=float).reshape(-1, 1), (1, N))
        self.v_held = np.zeros((len(self._nv), N), dtype=bool)
        self.n_v_held = np.zeros(N, dtype=int)
        self._Y = LagBuffer(self._ly, N, y0)
        self._U = LagBuffer(self._lu, N, u0, dup=self._u1, head=2)
        self._E = LagBuffer(p.n + 1, N, st["s0"]) if p.n > 2 else None  # E[1 + i] = s_(k-i)
        self._Yh = LagBuffer(self._ly, N, y0) if self._forward else None  # internal model outputs
        self.z = np.full(N, st["z"])
        self.s1 = np.full(N, st["s0"])  # s_(k-1)
        self.de = np.zeros(N)
        self._kf = st["k"]  # the fixed kind's gains, floats
        self.k_rows = np.tile(np.asarray(st["k"], float)[:, None], (1, N))  # (n_states, n_runs)
        self.vals = np.tile(np.asarray(st["vals"], float).reshape(-1, 1), (1, N))
        self.P = [st["P"]] * N
        self.manual_u: NDArray[np.float64] | None = manual
        self._bypass = bypass
        self._y_ref = np.full(N, np.nan)
        self._dy_n = np.ones(N)
        self.n_uncontrollable = np.zeros(N, dtype=int)
        self.n_nonfinite = np.zeros(N, dtype=int)
        self.n_implausible = np.zeros(N, dtype=int)
        self.n_limited = np.zeros(N, dtype=int)

    @property
    def k(self) -> NDArray[np.float64]:
        """Gain vectors of the runs, shape (n_runs, n_states)."""
        return np.array(self._full(self.k_rows).T)

    def _full(self, k: Any) -> NDArray[np.float64]:
        """Gain rows (floats for gains that do not vary, or arrays) as one (n_states, n_runs) array."""
        if isinstance(k, np.ndarray):
            return k
        return np.array([np.broadcast_to(np.asarray(row, dtype=float), (self.N,)) for row in k])

    def set_manual(self, u: Any, *, bypass_rate: bool = False) -> None:
        """Manual mode for every run (``u`` scalar or (n_runs,)), see :meth:`SDPPIDPlus.set_manual`."""
        ua = np.broadcast_to(np.asarray(u, dtype=float), (self.N,))
        if not np.all(np.abs(ua) < SIGNAL_MAX):
            raise ValueError("the manual output must be finite")
        self.manual_u = np.clip(ua, self.u_min, self.u_max)
        self._bypass = bool(bypass_rate)

    def set_auto(self) -> None:
        """Every run back to automatic (bumpless)."""
        self.manual_u = None
        self._bypass = False

    def set_limits(self, u_min: float | None = None, u_max: float | None = None, *,
                   du_max: float | None | str = "keep") -> None:
        """Change the limits of every run (see :meth:`SDPPIDPlus.set_limits`)."""
        lo = self.u_min if u_min is None else u_min
        hi = self.u_max if u_max is None else u_max
        du = self.du_max if du_max == "keep" else du_max
        self.u_min, self.u_max, self.du_max = _check_limits(lo, hi, du)  # type: ignore[arg-type]
        if self.manual_u is not None:
            self.manual_u = np.clip(self.manual_u, self.u_min, self.u_max)

    @property
    def auto(self) -> bool:
        """True in automatic mode."""
        return self.manual_u is None

    # -- one sample -----------------------------------------------------------------------------
    def _rows(self) -> Any:
        return self._kf if self.schedule.kind == "fixed" else self.k_rows

    def _kz(self, k: Any) -> Any:
        """Return the integral gains for :func:`back_calculate` (inf where k_z = 0)."""
        kz = k[0]
        if type(kz) is float:  # an integral gain that does not vary: one number for all runs
            return _kz(kz)
        kz = np.broadcast_to(np.asarray(kz, dtype=float), (self.N,))
        return np.where(kz != 0.0, kz, np.inf)

    def _values(self) -> NDArray[np.float64]:
        """Evaluate the varying parameters at chi_(k+1), shape (n_varying, n_runs) (see ``_evals``)."""
        Y, U, N = self._Y.view(), self._U.view(), self.N
        if self._evals is None:  # built lazily (not pickled): Param.fn, or expr.array when fn is expr
            self._evals = [par.expr.array if par.expr is not None and par.fn is par.expr else par.fn
                           for par in self.schedule.parameters]
        with np.errstate(all="ignore"):  # non-finite values: gains held
            vals = []
            for f, par in zip(self._evals, self.schedule.parameters, strict=True):
                try:
                    v = f(Y, U)
                except (ArithmeticError, ValueError, IndexError, TypeError):
                    try:
                        v = par(Y, U)
                    except (ArithmeticError, ValueError):
                        v = math.nan
                if type(v) is not np.ndarray or v.shape != (N,):
                    v = np.broadcast_to(np.asarray(v, dtype=float), (N,))
                vals.append(v)
        if len(vals) == 1:
            return np.asarray(vals[0], dtype=float)[None]
        return np.array(vals, dtype=float).reshape(len(vals), N)

    def _controllable(self, th: NDArray[np.float64]) -> NDArray[np.bool_]:
        p = self.schedule
        if not p.check_each:
            return np.asarray(np.isfinite(th).all(axis=0), dtype=bool)
        return np.array([p.is_controllable(th[:, i]) for i in range(self.N)], dtype=bool)

    def _schedule_gain(self, counted: NDArray[np.bool_]) -> Any:
        """Gains at chi_(k+1) for every run; runs whose new gain is not usable keep their last one."""
        p = self.schedule
        if p.kind == "fixed":
            return self._kf
        vals = self._values()
        if p.kind == "affine" and p.interval is not None and not p.check_each:
            v = vals[0]  # one varying parameter: finite and admissible iff lo <= v <= hi
            lo, hi = p.interval
            if lo <= float(np.minimum.reduce(v)) and float(np.maximum.reduce(v)) <= hi:
                # only the varying gains are computed (rows with c1 = 0 stay floats)
                return [c0 if c1 == 0.0 else c0 + c1 * v for c0, c1 in self._aff_rows], vals
        th = np.repeat(p.theta0[:, None], self.N, axis=1)
        th[p.var_idx] = vals
        with np.errstate(all="ignore"):
            if p.kind == "affine":
                ok = self._controllable(th)
                knew = p.c0[:, None] + p.C.T @ vals
            elif p.kind == "lq":
                ok = self._controllable(th)
                F = p.Fc[None] + np.einsum("qn,qij->nij", vals, p.Fv)
                g = p.gc[None] + vals.T @ p.gv
                w = g @ p.P  # P symmetric: (P g)' = g' P
                s = np.einsum("ni,ni->n", w, g) + p.R
                knew = (np.einsum("ni,nij->nj", w, F) / s[:, None]).T
            else:
                ok = self._controllable(th)
                knew = self._full(self.k_rows).copy()
                Pn = list(self.P)
                sv = None  # the margin kind's signal, per run
                if p.signal is not None:
                    sv = np.broadcast_to(np.asarray(p.signal_value(self._Y.view(), self._U.view()), float),
                                         (self.N,))
                for i in np.flatnonzero(ok):
                    try:
                        ki, Pn[i] = p.gain(th[:, i], self.P[i], s=None if sv is None else float(sv[i]))
                        knew[:, i] = ki
                    except (ValueError, np.linalg.LinAlgError):
                        ok[i] = False
            ok &= np.all(np.abs(knew) <= p.k_max, axis=0)  # False for NaN
        if not ok.all():
            self.n_uncontrollable += ~ok & counted
            knew = np.where(ok, self._full(knew), self._full(self.k_rows))
            vals = np.where(ok, vals, self.vals)
        if p.kind in ("riccati", "place"):
            self._P_new = [Pn[i] if ok[i] else self.P[i] for i in range(self.N)]
        return knew, vals

    def _read_v(self, v: Any) -> NDArray[np.float64]:
        """Return the readings (R, n_runs) from a mapping or a sequence in ``inputs`` order.

        Entries are scalars or (n_runs,) arrays; unusable values are held at each run's last good
        reading (``v_held``, ``n_v_held``).
        """
        names, N = self.inputs, self.N
        if v is None:
            raise ValueError(f"step() needs v=: the model has measured inputs {list(names)}")
        rows = _v_entries(v, names, "v")
        vals = np.array([np.broadcast_to(np.asarray(x, dtype=float), (N,)) for x in rows])
        with np.errstate(invalid="ignore"):
            ok = np.abs(vals) < SIGNAL_MAX
        self.v_held = ~ok
        if not ok.all():
            self.n_v_held += (~ok).sum(axis=0)
            if self.on_nonfinite == "raise" and self.manual_u is None:
                raise ValueError("non-finite or overflowing measured input in batch step; state unchanged")
            vals = np.where(ok, vals, self._v_last)
        self._v_last = vals
        return vals

    def _v_flat(self, vh: list[NDArray[np.float64]]) -> list[Any]:
        return [row for h in vh for row in h]

    def _track(self, u_applied: Any) -> None:
        ua = np.broadcast_to(np.asarray(u_applied, dtype=float), (self.N,))
        with np.errstate(all="ignore"):
            usable = np.abs(ua) < SIGNAL_MAX
            self.n_nonfinite += ~usable
            Uv = self._U.view()
            ch = usable & (ua != Uv[2])
            if not ch.any():
                return
            z = back_calculate(self.z, Uv[2], np.where(usable, ua, Uv[2]), self._kz(self._rows()))
            ch &= np.isfinite(z)
        self.n_nonfinite += usable & ~np.isfinite(z)
        self.z = np.where(ch, z, self.z)
        Uv[2] = np.where(ch, ua, Uv[2])
        if self._U.dup:
            Uv[1] = Uv[2]

    def step(self, r: NDArray[np.float64] | float, y: NDArray[np.float64],
             u_applied: NDArray[np.float64] | float | None = None, *,
             v: Any = None) -> NDArray[np.float64]:
        """One sample of every run: setpoints ``r`` (scalar or (n_runs,)), measurements ``y``.

        ``u_applied`` (scalar or (n_runs,)): the values the actuators applied after the previous
        sample (tracking, see :meth:`SDPPIDPlus.step`).  ``v``: the measured inputs' readings
        (required iff the model has them): a mapping name -> scalar or (n_runs,), or a sequence in
        ``inputs`` order; an unusable reading is held per run (``v_held`` (R, n_runs), ``n_v_held``).
        The phases and guards are those of :meth:`SDPPIDPlus.step`, per run.
        """
        p, N = self.schedule, self.N
        n, nb = p.n, p.nb
        # -- measure ------------------------------------------------------------------------------
        if self._nv:
            v_now = self._read_v(v)
            vh_new = [np.concatenate([vn[None], h[:-1]]) for vn, h in zip(v_now, self._vh, strict=True)]
        elif v is not None:
            raise ValueError(f"v = {v!r} given, but the model has no measured inputs; leave v out")
        if u_applied is not None:
            self._track(u_applied)
        if type(y) is not np.ndarray or y.shape != (N,) or y.dtype != np.float64:
            y = np.broadcast_to(np.asarray(y, dtype=float), (N,))
        if type(r) is float:
            pass  # a common setpoint: broadcasts in the arithmetic below
        elif type(r) is not np.ndarray or r.shape != (N,) or r.dtype != np.float64:
            r = np.broadcast_to(np.asarray(r, dtype=float), (N,))
        manual = self.manual_u
        # the common case first: two reductions (NaN propagates, so NaN/inf fail the bounds too)
        if type(r) is float:
            r_lo = r_hi = r
        else:
            r_lo, r_hi = float(np.minimum.reduce(r)), float(np.maximum.reduce(r))
        all_in = (-SIGNAL_MAX < float(np.minimum.reduce(y)) and float(np.maximum.reduce(y)) < SIGNAL_MAX
                  and -SIGNAL_MAX < r_lo and r_hi < SIGNAL_MAX)
        if all_in and not self._plaus:
            measured = None  # every run usable
        else:
            with np.errstate(invalid="ignore"):
                good = (np.abs(y) < SIGNAL_MAX) & (np.abs(r) < SIGNAL_MAX)
            measured = good
            if self._plaus:
                pl = self._plausible(y)
                self.n_implausible += good & ~pl
                measured = good & pl
            self.n_nonfinite += ~good
            if measured.all():
                measured = None
            else:
                if self.on_nonfinite == "raise" and manual is None:
                    raise ValueError("non-finite, overflowing or implausible measurement or setpoint in "
                                     "batch step; state unchanged")
                y, r = np.where(measured, y, 0.0), np.where(measured, r, 0.0)  # restored below
                r = np.broadcast_to(r, (N,))
        bufs = [b for b in (self._Y if self._reads_y else None, self._E, self._Yh) if b is not None]
        Uv = self._U.view()
        k_old, vals_old = self._rows(), self.vals
        u_prev = Uv[2]  # a view; still valid after the push (push writes rows 0 and 1 of this view)
        u_lags = list(Uv[2 : nb + 1])
        velocity = self.law == "velocity" and p.kind != "fixed"
        if velocity:  # x_(k-1), before the histories move (E[1 + i] = s_(k-1-i), Uv[j] = u_(k+1-j))
            xp = state_vector(self.z, self.s1, self.de,
                              list(self._E.view()[3 : n + 1]) if self._E is not None else [],
                              list(Uv[3 : nb + 2]), self._has_de, self._v_flat(self._vh) if self._nv else ())
        e = r - y
        if self._forward:  # the internal model, driven by the inputs (see SDPPIDPlus.step)
            with np.errstate(all="ignore"):
                if self._nv:  # V[name][j] = v_(k-j), per run
                    Vb = {nm: np.concatenate([vn[None], h]) for nm, vn, h in
                          zip(self.inputs, v_now, self._vh, strict=True)}
                    yh = self.model.output(cast(LagBuffer, self._Yh).view(), Uv[1:], Vb)
                else:
                    yh = self.model.output(cast(LagBuffer, self._Yh).view(), Uv[1:])
            s = -yh
        else:
            s = -y if self._feedback else e
        de = difference(s, self.s1, self.de, self._filtered)
        for b in bufs:
            b.push(s if b is self._E else (yh if b is self._Yh else y))
        # -- schedule -----------------------------------------------------------------------------
        counted = np.ones(N, dtype=bool) if measured is None else measured
        if p.kind == "fixed":
            k, vals = self._kf, self.vals
        else:
            k, vals = self._schedule_gain(counted)
        # -- state --------------------------------------------------------------------------------
        z = self.z + e
        if velocity:  # rebase the integral state on the new gain (SDPPIDPlus, ``law``)
            kz = np.broadcast_to(np.asarray(k[0], dtype=float), (N,))
            with np.errstate(all="ignore"):
                dz = (law(k, xp) - law(k_old, xp)) / np.where(kz != 0.0, kz, np.inf)
            z = z + np.where(np.isfinite(dz), dz, 0.0)
        s_lags = list(self._E.view()[3 : n + 1]) if self._E is not None else []
        x = state_vector(z, s, de, s_lags, u_lags, self._has_de, self._v_flat(vh_new) if self._nv else ())
        with np.errstate(all="ignore"):
            # -- law ------------------------------------------------------------------------------
            u_raw: NDArray[np.float64] = law(k, x)
            # -- limits ---------------------------------------------------------------------------
            if manual is None:
                if (self.du_max is None and self.u_min <= float(np.minimum.reduce(u_raw))
                        and float(np.maximum.reduce(u_raw)) <= self.u_max):
                    u = u_raw  # what limit() returns here (NaN fails the test above)
                else:
                    u = limit(u_raw, u_prev, self.u_min, self.u_max, self.du_max, np.clip)
            else:
                u = limit(manual, u_prev, self.u_min, self.u_max, None if self._bypass else self.du_max,
                          np.clip)
            # -- back-calculation ---------------------------------------------------------------
            lim = None if u is u_raw else u != u_raw
            if lim is not None:  # where u == u_raw the correction is exactly 0
                z = back_calculate(z, u_raw, u, self._kz(k))
            # -- commit: only finite states (check before commit) ---------------------------------
            t = float(np.add.reduce(z)) + float(np.add.reduce(u_raw))
            fin = None if -math.inf < t < math.inf else np.isfinite(z + u_raw)
        if fin is None:
            good = counted
        else:
            over = counted & ~fin
            good = counted & fin
            self.n_nonfinite += over
            if self.on_nonfinite == "raise" and manual is None and over.any():
                for b in bufs:
                    b.unpush(np.ones(N, dtype=bool))
                raise ValueError("a state would become non-finite in batch step; state unchanged")
        if manual is None and lim is not None:
            self.n_limited += lim & good
        self._U.push(u)
        P_new: Any = getattr(self, "_P_new", None)
        if (measured is None and fin is None) or good.all():
            if p.kind != "fixed":
                self.k_rows, self.vals = k, vals
                if p.kind in ("riccati", "place"):
                    self.P = P_new
            self.z, self.s1, self.de = z, s, de
            if self._nv:
                self._vh = vh_new
            if self._plaus:
                self._y_ref, self._dy_n = np.array(y), np.ones(N)
            return u
        # -- rejected runs: hold (auto) or apply the manual value on the held error states --------
        bad = ~good
        for b in bufs:
            b.unpush(bad)
        if p.kind != "fixed":
            self.k_rows = np.where(good, self._full(k), self._full(k_old))
            self.vals = np.where(good, vals, vals_old)
            if p.kind in ("riccati", "place"):
                self.P = [P_new[i] if good[i] else self.P[i] for i in range(N)]
        if manual is None:
            uh = np.clip(u_prev, self.u_min, self.u_max)
            moved = bad & (uh != u_prev)  # the limits moved past the held output: tracked
            self._U.unpush(bad)  # held runs do not advance (u_prev, a view, moves with it)
            u = np.where(bad, uh, u)
            zb = self.z
            if moved.any():
                zb = np.where(moved, back_calculate(self.z, self._U.view()[2], uh, self._kz(k_old)),
                              self.z)
                Uv = self._U.view()
                Uv[2] = np.where(moved, uh, Uv[2])
                if self._U.dup:
                    Uv[1] = Uv[2]
        else:
            s_held = list(self._E.view()[3 : n + 1]) if self._E is not None else []
            xh = state_vector(self.z, self.s1, self.de, s_held, u_lags, self._has_de,
                              self._v_flat(self._vh) if self._nv else ())
            with np.errstate(all="ignore"):
                zb = back_calculate(self.z, law(k_old, xh), u, self._kz(k_old))
            zb = np.where(np.isfinite(zb), zb, self.z)
        self.z = np.where(good, z, zb)
        if self._nv:
            self._vh = [np.where(good, hn, ho) for hn, ho in zip(vh_new, self._vh, strict=True)]
        self.s1 = np.where(good, s, self.s1)
        self.de = np.where(good, de, self.de)
        if self._plaus:
            self._y_ref = np.where(good, y, self._y_ref)
            self._dy_n = np.where(good, 1.0, self._dy_n + 1.0)
        return u

    def _plausible(self, y: NDArray[np.float64]) -> NDArray[np.bool_]:
        ok = np.ones(self.N, dtype=bool)
        with np.errstate(invalid="ignore"):
            if self.y_range is not None:
                ok &= (y >= self.y_range[0]) & (y <= self.y_range[1])
            if self.dy_max is not None:
                ref = self._y_ref
                ok &= np.isnan(ref) | (np.abs(y - ref) <= self.dy_max * self._dy_n)
        return ok

    # -- copies and pickling ---------------------------------------------------------------------
    def __copy__(self) -> BatchSDPPIDPlus:
        new = object.__new__(type(self))
        for key, v in self.__dict__.items():
            if key in ("schedule", "model", "design", "_evals"):  # immutable, shared
                new.__dict__[key] = v
            else:
                new.__dict__[key] = copy.deepcopy(v)
        return new

    def __deepcopy__(self, memo: dict[int, Any]) -> BatchSDPPIDPlus:
        return self.__copy__()

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state.pop("schedule")
        state["_evals"] = None
        state["_form_arg"] = self.states and ("pi+" if "de" not in self.states else "pid+")
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        form = state.pop("_form_arg")
        self.__dict__.update(state)
        self.schedule = GainSchedule(self.model, self.design, form, k_max=self.k_max)

    def __repr__(self) -> str:
        return (f"BatchSDPPIDPlus(n_runs={self.N}, kind={self.schedule.kind!r}, "
                f"structure={self.structure!r}, u=[{self.u_min}, {self.u_max}], du_max={self.du_max})")
