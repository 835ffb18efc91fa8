"""Non-minimal state space (NMSS) form of SDP-PID+ (paper Section 3.1, Eqs. 7-22, Table 1).

The regulator form (Eq. 6) sets r = 0, so e_k = -y_k and

    e_k = -sum_i a_i e_(k-i) - sum_j b_j u_(k-j),    j = 1..M,  M = m + delta - 1,

with b_1..b_(delta-1) = 0.  The NMSS of Eq. (7) is

    x_k = F_k x_(k-1) + g_k u_(k-1),      y_k = h x_k,

with the state vector of Eq. (8)

    x_k = [z_k, e_k, de_k, e_(k-2) .. e_(k-(n-1)), u_(k-1) .. u_(k-(M-1))]

(`de_k = e_k - e_(k-1)`, `z_k = z_(k-1) + e_k`).  The matrices below are derived from Eqs. (9-11),
(17) and (20) rather than copied from Eqs. (12-13), (19) and (22), which have misprints; see
``docs/paper-errata.md``.  The derivation is short enough to check by eye:

* e-row (Eq. 9): ``e_(k-2) = e_(k-1) - de_(k-1)`` turns ``-a_2 e_(k-2)`` into
  ``-a_2 e_(k-1) + a_2 de_(k-1)``; the other lags of e are states; the inputs u_(k-2)..u_(k-M) are
  states and u_(k-1) enters through g.
* z-row (Eq. 10) = [1, 0, ...] + e-row;  de-row (Eq. 11) = e-row - [0, 1, 0, ...].
* shift rows: ``e_(k-2) = e_(k-1) - de_(k-1)`` (the row that Eq. 13 leaves out),
  ``e_(k-i) = e_((k-1)-(i-1))`` for i >= 3, ``u_(k-1)`` from g, ``u_(k-j) = u_((k-1)-(j-1))``.
* n = 1, ``form="pi+"`` (Eqs. 17-19): no de state.
* n = 1, ``form="pid+"`` (Eqs. 20-22): a filtered difference
  ``de_k = (e_k - e_(k-1) + de_(k-1)) / 2``, i.e. half the de-row plus one half on de.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pidplus.errors import require

__all__ = ["NMSS", "nmss", "state_names", "resolve_form", "FORMS"]

FORMS = ("pid+", "pi+")


@dataclass(frozen=True)
class NMSS:
    """The NMSS triple of Eq. (7) and its state names (Eq. 8, 18 or 21).

    Attributes
    ----------
    F : ndarray, shape (N, N)
        State transition matrix F_k.
    g : ndarray, shape (N,)
        Input vector g_k (multiplies u_(k-1)).
    h : ndarray, shape (N,)
        Observation vector with ``y_k = h @ x_k`` (Eq. 7; so ``h`` picks ``-e_k``).
    states : tuple of str
        State names: ``"z"``, ``"e"``, ``"de"``, ``"e[k-2]"``.., ``"u[k-1]"``...
    n, nb : int
        Denominator order n and numerator length M = m + delta - 1.
    form : str
        ``"pid+"`` or ``"pi+"``.
    """

    F: NDArray[np.float64]
    g: NDArray[np.float64]
    h: NDArray[np.float64]
    states: tuple[str, ...]
    n: int
    nb: int
    form: str

    @property
    def order(self) -> int:
        """Number of states."""
        return len(self.states)

    def index(self, name: str) -> int:
        """Position of the state called ``name``."""
        try:
            return self.states.index(name)
        except ValueError:
            raise KeyError(f"no state {name!r}; the states are {list(self.states)}") from None

    def to_control(self, dt: float = 1.0) -> Any:
        """Return the python-control ``StateSpace`` of ``x_(k+1) = F x_k + g u_k``, ``y_k = h x_k``.

        Needs the ``control`` extra (``pip install 'pidplus[control]'``).
        """
        control = require("control", "control", "NMSS.to_control()")

        N = self.order
        return control.ss(self.F, self.g.reshape(N, 1), self.h.reshape(1, N), 0.0, dt)


def resolve_form(n: int, form: str | None) -> str:
    """Table 1: ``"pid+"`` for every n (the restored form of Eq. 20-22 when n = 1) unless asked."""
    if form is None:
        return "pid+"
    f = str(form).lower().replace("_", "").replace(" ", "")
    aliases = {"pid+": "pid+", "pidplus": "pid+", "pid": "pid+", "pi+": "pi+", "piplus": "pi+"}
    if f not in aliases:
        raise ValueError(f"unknown NMSS form {form!r}; use 'pid+' or 'pi+'")
    f = aliases[f]
    if f == "pi+" and n != 1:
        raise ValueError(f"form 'pi+' (Eqs. 17-19) exists only for n = 1, got n = {n}")
    return f


def state_names(n: int, nb: int, form: str | None = None) -> tuple[str, ...]:
    """State names of Eq. (8) (n >= 2), Eq. (18) (n = 1, PI+) or Eq. (21) (n = 1, PID+)."""
    form = resolve_form(n, form)
    names = ["z", "e"] + (["de"] if form == "pid+" else [])
    names += [f"e[k-{i}]" for i in range(2, n)]
    names += [f"u[k-{j}]" for j in range(1, nb)]
    return tuple(names)


def _check_ab(a: ArrayLike, b: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    a = np.atleast_1d(np.asarray(a, dtype=float))
    b = np.atleast_1d(np.asarray(b, dtype=float))
    if a.ndim != 1 or b.ndim != 1:
        raise ValueError("a and b must be 1-D: a = [a_1..a_n], b = [b_1..b_(m+delta-1)]")
    if a.size < 1:
        raise ValueError("the model needs n >= 1 denominator parameters a_1..a_n")
    if b.size < 1:
        raise ValueError("b must hold b_1..b_(m+delta-1) (leading zeros for the delay)")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError("a and b must be finite")
    return a, b


def nmss(a: ArrayLike, b: ArrayLike, form: str | None = None) -> NMSS:
    """Build the NMSS/SDP-PID+ matrices for any n, m and delay (Table 1).

    Parameters
    ----------
    a : array_like, shape (n,)
        a_1..a_n at the current sample (Eq. 3).
    b : array_like, shape (m + delta - 1,)
        b_1..b_(m+delta-1) with leading zeros for the delay (Eq. 2: b_1..b_(delta-1) = 0).
        ``b = [0.0]`` alone or ``b_1 != 0`` both mean delta = 1.
    form : {"pid+", "pi+"}, optional
        Only for n = 1: ``"pi+"`` is the SDP-PI+ form of Eqs. (17-19); ``"pid+"`` (default) the
        restored SDP-PID+ of Eqs. (20-22).  For n >= 2 the form is the general SDP-PID+ (Eqs. 12-13)
        which becomes SDP-PID (Eq. 14) when m + delta = 2.

    Returns
    -------
    NMSS
        ``F`` (N x N), ``g`` (N,), ``h`` (N,), ``states``; N = n + m + delta - 1 for n >= 2,
        m + delta for PI+ and m + delta + 1 for the n = 1 PID+ form.
    """
    a, b = _check_ab(a, b)
    n, nb = a.size, b.size
    form = resolve_form(n, form)
    names = state_names(n, nb, form)
    N = len(names)
    has_de = form == "pid+"
    i_e = 1
    i_de = 2 if has_de else None
    i_elag = 3 if has_de else 2  # first of e[k-2]..e[k-(n-1)] (n >= 3 only)
    i_u = i_elag + max(n - 2, 0)  # first of u[k-1]..u[k-(nb-1)]

    # e-row of Eq. (9): coefficients on x_(k-1), and on u_(k-1) (the g entry).
    row = np.zeros(N)
    if n >= 2:
        row[i_e] = -(a[0] + a[1])
        row[i_de] = a[1]
        for i in range(3, n + 1):  # -a_i e_(k-i); e_(k-i) is state e[k-(i-1)] of x_(k-1)
            row[i_elag + (i - 3)] = -a[i - 1]
    else:
        row[i_e] = -a[0]
    for j in range(2, nb + 1):  # -b_j u_(k-j); u_(k-j) is state u[k-(j-1)] of x_(k-1)
        row[i_u + (j - 2)] = -b[j - 1]
    g_e = -b[0]

    F = np.zeros((N, N))
    g = np.zeros(N)
    F[0] = row
    F[0, 0] += 1.0  # z_k = z_(k-1) + e_k      (Eq. 10)
    F[i_e] = row  # e_k                        (Eq. 9)
    g[0] = g[i_e] = g_e
    if has_de:
        de_row = row.copy()
        de_row[i_e] -= 1.0  # e_k - e_(k-1)    (Eq. 11)
        if n >= 2:
            F[i_de], g[i_de] = de_row, g_e
        else:  # filtered difference of Eq. (20): (de_true + de_(k-1)) / 2
            de_row[i_de] += 1.0
            F[i_de], g[i_de] = de_row / 2.0, g_e / 2.0
    if n >= 3:
        F[i_elag, i_e], F[i_elag, i_de] = 1.0, -1.0  # e_(k-2) = e_(k-1) - de_(k-1)
        for r in range(1, n - 2):  # e_(k-i) = e_((k-1)-(i-1)), i >= 3
            F[i_elag + r, i_elag + r - 1] = 1.0
    if nb >= 2:
        g[i_u] = 1.0  # u_(k-1)
        for r in range(1, nb - 1):  # u_(k-j) = u_((k-1)-(j-1)), j >= 2
            F[i_u + r, i_u + r - 1] = 1.0
    h = np.zeros(N)
    h[i_e] = -1.0  # y_k = -e_k (regulator form, Eq. 6)
    return NMSS(F=F, g=g, h=h, states=names, n=n, nb=nb, form=form)
