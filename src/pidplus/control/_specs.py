"""Design specifications for :class:`pidplus.SDPPIDPlus` (what to design; the numbers come later).

A specification is configuration only (scikit-learn style): the controller turns it into gains for
its model.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from pidplus.control._nmss import resolve_form, state_names

__all__ = ["LQ", "Poles", "WeightSchedule", "grouped_weights"]


def grouped_weights(
    n: int, nb: int, form: str | None = None, *, output: float = 1.0, input: float = 1.0,
    integral: float = 1.0,
) -> NDArray[np.float64]:
    """CAPTAIN-style grouped LQ weights as the equivalent full Q of this package's NMSS.

    CAPTAIN's ``pipopt`` weights the PIP state ``[y_k .. y_(k-n+1), u_(k-1) .. u_(k-m+1), z_k]``
    (Taylor et al.) by groups: the output states share the total weight ``output`` equally
    (``output / n`` each), the past inputs share ``input`` (``input / (nb - 1)`` each) and the
    integral-of-error state gets ``integral``.  pidplus's states (Eq. 8) are ``z, e, de,
    e[k-2]..e[k-(n-1)], u[k-1]..``: for a regulator (constant setpoint) the output lags are
    ``e_(k-i)`` up to sign, and ``e_(k-1) = e_k - de_k``, so the diagonal weight on the error lags
    becomes the full block ``T' (output/n) T`` with ``[e_k, e_(k-1), e_(k-2)..] = T x``.  The
    quadratic cost is then *the same number* as CAPTAIN's for every state trajectory, which is why
    the gains agree (tests/test_design.py checks the equivalence against a full Q).

    For n = 1 in the restored PID+ form (Eq. 21) the state ``de`` is the filtered difference of
    Eq. (20), not an output lag: it joins the output group (``output / 2`` on ``e`` and on ``de``);
    in the PI+ form (Eq. 18) ``e`` carries the whole output weight, as in CAPTAIN.

    Parameters
    ----------
    n, nb : int
        Model orders: a_1..a_n and b_1..b_nb (with the delay's leading zeros).
    form : {"pid+", "pi+"}, optional
        NMSS form (n = 1 only).
    output, input, integral : float
        Non-negative group weights.

    Returns
    -------
    ndarray, shape (N, N)
        Symmetric positive semi-definite Q in the state order of :func:`state_names`.
    """
    for name, v in (("output", output), ("input", input), ("integral", integral)):
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"grouped weight {name}={v} must be finite and >= 0")
    form = resolve_form(int(n), form)
    states = state_names(int(n), int(nb), form)
    N = len(states)
    Q = np.zeros((N, N))
    Q[0, 0] = float(integral)
    i_e = 1
    if n >= 2:
        # rows: e_k, e_(k-1), e_(k-2)..e_(k-n+1) in terms of the states e, de, e[k-2]..
        T = np.zeros((n, N))
        T[0, i_e] = 1.0
        T[1, i_e], T[1, i_e + 1] = 1.0, -1.0
        for i in range(2, n):
            T[i, states.index(f"e[k-{i}]")] = 1.0
        Q += T.T @ T * (float(output) / n)
    elif form == "pid+":
        Q[1, 1] = Q[2, 2] = float(output) / 2.0
    else:
        Q[1, 1] = float(output)
    iu = [i for i, s in enumerate(states) if s.startswith("u[")]
    for i in iu:
        Q[i, i] = float(input) / len(iu)
    return Q


@dataclass(frozen=True)
class WeightSchedule:
    """The LQ input weight as a function of one measured signal: the margin schedule (issue 26).

    ``R(s) = exp(interp(s, knots, log R))`` (Eq. M3 of docs/conventions.md, "A design that holds
    the margin"): linear interpolation of log R between the knots, held at the end values outside
    them.  Built by :func:`pidplus.control.margin_schedule`, which sets each knot's R so that the
    loop's modulus margin Ms at that frozen point equals ``max_ms``.

    Parameters
    ----------
    signal : str
        The scheduling signal as the model's parameters read it, ``"y[k-1]"`` or ``"u[k-2]"``...
    knots : sequence of float
        Strictly increasing levels of ``signal`` (the frozen points' outputs or inputs).
    R : sequence of float
        The input weight at each knot (> 0).
    max_ms : float, optional
        The Ms target the weights were set for (informational).
    """

    signal: str
    knots: tuple[float, ...]
    R: tuple[float, ...]
    max_ms: float | None = None

    def __post_init__(self) -> None:
        kn = np.asarray(self.knots, dtype=float).reshape(-1)
        rr = np.asarray(self.R, dtype=float).reshape(-1)
        if kn.size == 0 or kn.size != rr.size:
            raise ValueError(f"R_schedule needs one R per knot, got {kn.size} knots and {rr.size} weights")
        if not (np.all(np.isfinite(kn)) and np.all(np.diff(kn) > 0)):
            raise ValueError(f"R_schedule knots {kn.tolist()} must be finite and strictly increasing")
        if not (np.all(np.isfinite(rr)) and np.all(rr > 0)):
            raise ValueError(f"R_schedule weights {rr.tolist()} must be finite and positive")
        sig = str(self.signal).replace(" ", "")
        if not (len(sig) >= 6 and sig[0] in "yu" and sig[1:4] == "[k-" and sig[-1] == "]"
                and sig[4:-1].isdigit() and int(sig[4:-1]) >= 1):
            raise ValueError(f"R_schedule signal {self.signal!r} must be one lagged signal, e.g. 'y[k-1]'")
        object.__setattr__(self, "signal", sig)
        object.__setattr__(self, "knots", tuple(float(v) for v in kn))
        object.__setattr__(self, "R", tuple(float(v) for v in rr))
        object.__setattr__(self, "_logR", np.log(rr))
        object.__setattr__(self, "_kn", kn)

    @property
    def which(self) -> str:
        """``"y"`` or ``"u"``: the signal the schedule reads."""
        return self.signal[0]

    def value(self, s: float) -> float:
        """Return R(s) of Eq. (M3): log-linear between the knots, the end values outside."""
        if not math.isfinite(s):
            raise ValueError(f"the scheduling signal {self.signal} = {s!r} is not finite")
        if len(self.R) == 1:
            return self.R[0]
        return float(np.exp(np.interp(float(s), self._kn, self._logR)))  # type: ignore[attr-defined]


@dataclass(frozen=True)
class LQ:
    """SDP-PID+/LQ (Section 3.3.1).

    Parameters
    ----------
    Q : scalar, diagonal, matrix or mapping {state name: weight}
        State weights (Eq. 27); names as in :func:`pidplus.control._nmss.state_names` (``"z"``, ``"e"``,
        ``"de"``, ``"e[k-2]"``, ``"u[k-1]"``...); names left out weigh 1.
    R : float
        Input weight (Eq. 26).
    frozen : mapping, optional
        Operating point at which {F'_k, g'_k} are frozen to solve Eq. (29) for P, passed to
        :meth:`pidplus.SDPModel.frozen` (e.g. ``{"y": 30.0}`` or ``{"u[k-2]": 0, "u[k-3]": 0}``).
        Not needed for a model with constant parameters.
    per_sample : bool
        Solve the Riccati equation at every sample (Eq. 28) from the current F_k, g_k, warm-started
        from the previous P, instead of freezing P (Eq. 30).
    scheduled : bool
        ``True`` (default): the gain follows the state-dependent F_k, g_k (Eq. 30).  ``False``: the
        gain is computed once at ``frozen`` and held: the *linear* PID+ used to separate what the
        state dependence buys.
    max_iter, tol : int, float
        Riccati iterations per sample and their relative stopping tolerance (``per_sample=True``).
    R_schedule : WeightSchedule, optional
        The input weight scheduled with a measured signal (the margin-scheduled design of
        :func:`pidplus.control.margin_schedule`): at each sample the gain is the LQ design (Eqs.
        29-30) of the frozen F_k, g_k with R = R(s_k) (Eq. M3); ``R`` is then the weight at the
        design point (informational).  With ``scheduled=False`` the gain of the design point's
        weight R(s_0) is held (the linear PID+ of the same design).
    max_ms : float, optional
        The modulus margin the weights were set for (``design --max-ms``; informational, also for a
        held weight, which has no ``R_schedule``): ``pidplus tune`` keeps it when it is tighter than
        its spec's (:func:`pidplus.tune`).
    """

    Q: object = 1.0
    R: float = 1.0
    frozen: Mapping[str, float] | None = None
    per_sample: bool = False
    scheduled: bool = True
    max_iter: int = 200
    tol: float = 1e-10
    #: the group weights an :meth:`LQ.grouped` design was built from (informational; Q holds them)
    groups: Mapping[str, float] | None = None
    R_schedule: WeightSchedule | None = None
    max_ms: float | None = None

    @classmethod
    def grouped(
        cls, model: object, *, output: float = 1.0, input: float = 1.0, integral: float = 1.0,
        R: float = 1.0, form: str | None = None, **kwargs: object,
    ) -> LQ:
        """Build an LQ design from CAPTAIN-style group weights (see :func:`grouped_weights`).

        Parameters
        ----------
        model : SDPModel
            The design model (its orders n, nb fix the NMSS states).
        output, input, integral : float
            Total weights of the output-lag, past-input and integral-of-error groups.
        R : float
            Input weight (Eq. 26).
        form : {"pid+", "pi+"}, optional
            NMSS form for n = 1 (must match the controller's ``form``).
        **kwargs
            Other :class:`LQ` fields (``frozen``, ``scheduled``, ``per_sample``...).

        Examples
        --------
        >>> import pidplus
        >>> m = pidplus.SDPModel(a=[-1.2, 0.35], b=[1.0, 0.5], delay=1)
        >>> LQ.grouped(m, output=2.0, input=1.0, integral=0.1).Q.shape
        (4, 4)
        """
        n, nb = int(model.n), int(model.nb)  # type: ignore[attr-defined]
        Q = grouped_weights(n, nb, form, output=output, input=input, integral=integral)
        groups = {"output": float(output), "input": float(input), "integral": float(integral)}
        return cls(Q=Q, R=R, groups=groups, **kwargs)  # type: ignore[arg-type]

    def __post_init__(self) -> None:
        if not (np.isfinite(self.R) and self.R > 0):
            raise ValueError(f"R must be a positive scalar, got {self.R}")
        if self.per_sample and not self.scheduled:
            raise ValueError("per_sample=True solves the Riccati equation at every sample; "
                             "it cannot be combined with scheduled=False")
        if self.R_schedule is not None and self.per_sample:
            raise ValueError("R_schedule (the margin-scheduled weight) solves the design at every sample; "
                             "it cannot be combined with per_sample=True")
        if self.max_ms is not None and not (np.isfinite(self.max_ms) and self.max_ms > 1.0):
            raise ValueError(f"max_ms must be a modulus margin > 1, got {self.max_ms}")


@dataclass(frozen=True)
class Poles:
    """SDP-PID+/pole placement (Section 3.3.2).

    Parameters
    ----------
    poles : sequence of complex
        Closed-loop poles, one per NMSS state; complex ones in conjugate pairs.
    frozen : mapping, optional
        If given, the gains are computed once at this operating point and held (linear PID+);
        otherwise they are recomputed at every sample from the current parameters (SDP pole
        assignment: the closed loop keeps the same poles at every frozen instant).
    """

    poles: Sequence[complex] = field(default_factory=tuple)
    frozen: Mapping[str, float] | None = None

    def __post_init__(self) -> None:
        p = np.atleast_1d(np.asarray(self.poles, dtype=complex))
        if p.size == 0:
            raise ValueError("Poles needs the closed-loop poles, one per NMSS state")
        if np.any(np.abs(p) >= 1):
            raise ValueError(f"closed-loop poles must lie inside the unit circle, got {p}")
