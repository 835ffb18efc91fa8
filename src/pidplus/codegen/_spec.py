"""What a generator needs from an :class:`~pidplus.runtime.SDPPIDPlus`: plain numbers and trees.

Everything the per-sample law uses is read from the controller's :class:`GainPlan` here, once, so
every target (C, ST, fixed point, Verilog) embeds the same constants the Python controller uses.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pidplus.control._controllability import DEFAULT_TOL
from pidplus.control._place import desired_polynomial
from pidplus.errors import ConfigError
from pidplus.runtime._controller import SDPPIDPlus

__all__ = ["Spec", "spec_of"]


@dataclass
class Spec:
    """The controller as numbers (see :func:`spec_of`)."""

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
    varying: list[tuple[int, tuple]]  # (theta index, expression tree) of the varying parameters
    check_each: bool
    affine1: bool
    k_frozen: list[float] | None = None
    c0: list[float] | None = None
    C: list[list[float]] | None = None
    P: list[list[float]] | None = None
    Q: list[list[float]] | None = None
    R: float = 1.0
    F0: list[list[float]] | None = None
    g0: list[float] | None = None
    Fp: list[list[list[float]]] | None = None
    gp: list[list[float]] | None = None
    riccati_iter: int = 0
    riccati_tol: float = 0.0
    desired: list[float] | None = None  # prod(1 - p_i w), ascending in w (pole placement)
    ctrl_tol: float = DEFAULT_TOL
    neumaier: bool = field(default_factory=lambda: sys.version_info >= (3, 12))

    @property
    def i_u(self) -> int:
        """Index of the first past-input state u[k-1] in x."""
        return self.N - self.nb + 1


def _tree(par: Any, name: str) -> tuple:
    expr = getattr(par, "expr", None)
    if expr is None:
        raise ConfigError(
            f"parameter {name} is a Python callable: code generation needs an expression string "
            "(the whitelist grammar of pidplus.model.expr); rewrite it as an expression"
        )
    tree = getattr(expr, "tree", None)
    return tree if isinstance(tree, tuple) else expr._tree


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
    p = ctrl.plan
    varying = [(int(i), _tree(par, par.name)) for i, par in p.varying]
    m = p.nb - int(p.model.delay) + 1
    sp = Spec(
        name=name, kind=p.kind, form=p.form, law=ctrl.law, n=p.n, nb=p.nb, m=m, N=p.N,
        states=tuple(p.states), ly=ctrl._ly, lu=ctrl._lu, u0=ctrl.u0, y0=ctrl.y0,
        u_min=ctrl.u_min, u_max=ctrl.u_max,
        du_max=None if ctrl.du_max is None else float(ctrl.du_max), dt=ctrl.dt,
        on_nonfinite=ctrl.on_nonfinite, theta0=p.theta0.tolist(), varying=varying,
        check_each=bool(p.check_each), affine1=p.affine1 is not None,
    )
    if p.kind == "fixed":
        sp.k_frozen = np.asarray(p.k_frozen, float).tolist()
    elif p.kind == "affine":
        sp.c0, sp.C = list(p._c0_list), [list(r) for r in p._C_list]
    else:
        sp.F0, sp.g0 = p.F0.tolist(), p.g0.tolist()
        sp.Fp, sp.gp = p.Fp.tolist(), p.gp.tolist()
        if p.kind in ("lq", "riccati"):
            sp.P, sp.R = p.P.tolist(), float(p.R)
        if p.kind == "riccati":
            sp.Q = p.Q.tolist()
            it = int(p.design.max_iter) if riccati_iter is None else int(riccati_iter)
            if it < 1 or it > 10000:
                raise ConfigError(
                    f"riccati_iter = {it}: the per-sample Riccati loop needs 1..10000 iterations"
                )
            if riccati_iter is not None and riccati_iter < p.design.max_iter:
                raise ConfigError(
                    f"riccati_iter = {riccati_iter} is below the design's max_iter = {p.design.max_iter}: "
                    "the target would stop earlier than SDPPIDPlus.step; set LQ(max_iter=...) instead"
                )
            sp.riccati_iter, sp.riccati_tol = it, float(p.design.tol)
        if p.kind == "place":
            sp.desired = desired_polynomial(p.poles).tolist()
    return sp
