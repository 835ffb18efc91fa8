"""What a generator needs from an :class:`~pidplus.runtime.SDPPIDPlus`: plain numbers and trees.

Everything the per-sample law uses is read here, once, through the public attributes of the
controller (:class:`~pidplus.runtime.SDPPIDPlus`) and of its :class:`~pidplus.control.GainSchedule`
(``ctrl.schedule``), so every target (C, ST, fixed point, Verilog) embeds the same constants the
Python controller uses.  Options no target implements yet are refused here with one line naming
the option (``structure="forward"``, ``dy_max``).
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pidplus.control import K_MAX, LQ, GainSchedule
from pidplus.control._controllability import DEFAULT_TOL
from pidplus.control._place import desired_polynomial
from pidplus.errors import ConfigError
from pidplus.runtime import SIGNAL_MAX, SDPPIDPlus

__all__ = ["Spec", "spec_of", "SIGNAL_MAX"]

#: structures the generators implement (the others are refused by :func:`spec_of`)
STRUCTURES = ("unity", "feedback")


@dataclass
class Spec:
    """The controller as numbers (see :func:`spec_of`); the tables of the other gain kinds are empty."""

    name: str
    kind: str                      # fixed | affine | lq | riccati | place
    form: str                      # pid+ | pi+
    law: str                       # state | incremental
    n: int
    nb: int
    m: int
    N: int
    states: tuple[str, ...]
    ly: int                        # controller history lengths (Y has ly + 2, U has lu + 3 entries)
    lu: int
    u0: float
    y0: float
    u_min: float
    u_max: float
    du_max: float | None
    dt: float
    on_nonfinite: str
    theta0: list[float]            # constant parts of theta = [a_1..a_n, b_1..b_nb]
    varying: list[tuple[int, tuple[Any, ...]]]  # (theta index, expression tree), varying params
    check_each: bool
    structure: str = "unity"       # unity | feedback (the error-like states act on e or on -y)
    k_max: float = K_MAX           # admissible |k_i| (GainSchedule.k_max)
    b_ref: float | None = None     # |b| at the design point (vanishing-numerator test)
    aff1: list[int] | None = None  # single-parameter affine path: the gains with c1_i != 0
    interval: tuple[float, float] | None = None  # ... and its admissible interval lo <= v <= hi
    k_frozen: list[float] = field(default_factory=list)
    c0: list[float] = field(default_factory=list)
    C: list[list[float]] = field(default_factory=list)
    P: list[list[float]] = field(default_factory=list)
    Q: list[list[float]] = field(default_factory=list)
    R: float = 1.0
    F0: list[list[float]] = field(default_factory=list)      # F, g with the constant parameters folded in
    g0: list[float] = field(default_factory=list)
    Fp: list[list[list[float]]] = field(default_factory=list)  # d F / d theta_p, varying params only
    gp: list[list[float]] = field(default_factory=list)
    riccati_iter: int = 0
    riccati_tol: float = 0.0
    desired: list[float] = field(default_factory=list)  # prod(1 - p_i w), ascending in w (pole placement)
    ctrl_tol: float = DEFAULT_TOL
    neumaier: bool = field(default_factory=lambda: sys.version_info >= (3, 12))
    y_range: tuple[float, float] | None = None  # accepted readings (SDPPIDPlus.y_range), else None

    @property
    def i_u(self) -> int:
        """Index of the first past-input state u[k-1] in x."""
        return self.N - self.nb + 1

    def state_terms(self, z: str, s: str, de: str, s_lag: Callable[[int], str],
                    u_lag: Callable[[int], str]) -> list[tuple[int, str]]:
        """Return x_k of Eq. (8) as (index, target expression) pairs, in state order.

        ``[z, s, de, s_(k-2)..s_(k-(n-1)), u_(k-1)..u_(k-(M-1))]`` (no de for PI+); ``s_lag(j)`` and
        ``u_lag(j)`` name history slot j (``eh[j]``, ``U[j]``) in the target language.  The one place
        the generators take the state layout from (the controller's ``state_vector``).
        """
        terms = [(0, z), (1, s)]
        i_elag = 2
        if self.form == "pid+":
            terms.append((2, de))
            i_elag = 3
        terms += [(i_elag + j, s_lag(2 + j)) for j in range(self.n - 2)]
        terms += [(self.i_u + j, u_lag(2 + j)) for j in range(self.nb - 1)]
        return terms

    @property
    def feedback(self) -> bool:
        """True when the error-like states act on -y (``structure="feedback"``)."""
        return self.structure == "feedback"


def _tree(par: Any, name: str) -> tuple[Any, ...]:
    expr = getattr(par, "expr", None)
    if expr is None or par.fn is not expr:
        raise ConfigError(
            f"parameter {name} is a Python callable: code generation needs an expression string "
            "(the whitelist grammar of pidplus.model.expr); rewrite it as an expression"
        )
    tree: tuple[Any, ...] = expr.tree
    return tree


def spec_of(ctrl: SDPPIDPlus, name: str = "pidplus", *, riccati_iter: int | None = None) -> Spec:
    """Read a controller's per-sample law as numbers.

    Parameters
    ----------
    ctrl : SDPPIDPlus
        The controller (its current limits, operating point and design are embedded).
    name : str
        C identifier prefix / function-block name.
    riccati_iter : int, optional
        Per-sample Riccati designs (``LQ(per_sample=True)``) run at most ``design.max_iter``
        iterations per sample with the design's stopping tolerance, as the Python controller does;
        the generated code is bounded by that count.  ``riccati_iter`` overrides it (the generated
        code then differs from Python when Python would iterate longer: refused below).
    """
    if not isinstance(ctrl, SDPPIDPlus):
        raise ConfigError(f"generate needs a pidplus.SDPPIDPlus controller, got {type(ctrl).__name__}")
    if not name.isidentifier() or not name.isascii():
        raise ConfigError(f"name {name!r} is not a valid C/ST identifier; use letters, digits and _")
    if ctrl.structure not in STRUCTURES:
        raise ConfigError(
            f"structure={ctrl.structure!r} is not supported by the code generator yet; use "
            f"structure='unity' or 'feedback' (or run the Python controller)"
        )
    if getattr(ctrl, "reference_tau", None) is not None:  # issue 26: the model reference is not emitted
        raise ConfigError(
            "the model reference (design --reference-tau: the model's one-step map run per sample) is not "
            "supported by the code generator yet; run the Python controller, or design without "
            "--reference-tau"
        )
    if ctrl.schedule.kind == "margin":  # issue 26: a Riccati solution per sample with R(y), not emitted
        raise ConfigError(
            "the margin-scheduled weight (design --max-ms: the LQ design of every sample with R(y)) is not "
            "supported by the code generator yet; run the Python controller, or design with --fixed --max-ms "
            "(a held gain)"
        )
    if ctrl.law == "velocity" and ctrl.schedule.kind != "fixed":  # issue 26: not emitted yet
        raise ConfigError(
            "law='velocity' (the scheduled design in deviation variables) is not supported by the code "
            "generator yet; run the Python controller, or design with --fixed (a held gain)"
        )
    if getattr(ctrl.schedule, "nv", ()):
        raise ConfigError(
            f"measured inputs {list(ctrl.schedule.inputs)} (feedforward) are not supported by the code "
            "generator yet; run the Python controller (pidplus run), or design without them"
        )
    if ctrl.dy_max is not None:
        raise ConfigError(
            f"dy_max={ctrl.dy_max!r} (plausibility check) is not supported by the code generator "
            "yet; check the reading before the generated step, or drop dy_max (y_range is supported)"
        )
    p: GainSchedule = ctrl.schedule
    varying = [(int(i), _tree(par, par.name)) for i, par in p.varying]
    m = p.nb - int(p.model.delay) + 1
    ly, lu = p.model.lags  # the controller's history lengths (SDPPIDPlus: max(ly, 1), max(lu, nb, 2))
    sp = Spec(
        # law "velocity" with a fixed gain is the state law exactly (scheduled ones are refused above)
        name=name, kind=p.kind, form=p.form, law="state" if ctrl.law == "velocity" else ctrl.law,
        n=p.n, nb=p.nb, m=m, N=p.N,
        states=tuple(p.states), ly=max(int(ly), 1), lu=max(int(lu), p.nb, 2), u0=ctrl.u0, y0=ctrl.y0,
        u_min=ctrl.u_min, u_max=ctrl.u_max,
        du_max=None if ctrl.du_max is None else float(ctrl.du_max), dt=ctrl.dt,
        on_nonfinite=ctrl.on_nonfinite, theta0=p.theta0.tolist(), varying=varying,
        check_each=bool(p.check_each), structure=ctrl.structure, k_max=float(p.k_max),
        b_ref=None if p.b_ref is None else float(p.b_ref), ctrl_tol=float(p.tol),
        y_range=None if ctrl.y_range is None else (float(ctrl.y_range[0]), float(ctrl.y_range[1])),
    )
    if p.kind == "fixed":
        sp.k_frozen = np.asarray(p.k_design, float).tolist()
    elif p.kind == "affine":
        sp.c0, sp.C = p.c0.tolist(), p.C.tolist()
        if p.interval is not None and not p.check_each:  # SDPPIDPlus's single-parameter path
            sp.interval = (float(p.interval[0]), float(p.interval[1]))
            sp.aff1 = [j for j, c in enumerate(sp.C[0]) if c != 0.0]
    else:
        sp.F0, sp.g0 = p.Fc.tolist(), p.gc.tolist()
        sp.Fp, sp.gp = p.Fv.tolist(), p.gv.tolist()
        if p.kind in ("lq", "riccati"):
            sp.P, sp.R = p.P.tolist(), float(p.R)
        if p.kind == "riccati":
            d = p.design
            assert isinstance(d, LQ)
            sp.Q = p.Q.tolist()
            it = int(d.max_iter) if riccati_iter is None else int(riccati_iter)
            if it < 1 or it > 10000:
                raise ConfigError(
                    f"riccati_iter = {it}: the per-sample Riccati loop needs 1..10000 iterations"
                )
            if riccati_iter is not None and riccati_iter < d.max_iter:
                raise ConfigError(
                    f"riccati_iter = {riccati_iter} is below the design's max_iter = {d.max_iter}: "
                    "the target would stop earlier than SDPPIDPlus.step; set LQ(max_iter=...) instead"
                )
            sp.riccati_iter, sp.riccati_tol = it, float(d.tol)
        if p.kind == "place":
            sp.desired = desired_polynomial(p.poles).tolist()
    return sp
