"""Compiled batch kernel: many SDP-TF plants closed by SDP-PID+ controllers, in one numba loop.

The fast path of :func:`pidplus.simulate_batch` (and of the Monte Carlo studies) when the plant is
an :class:`~pidplus.model._model.SDPModel` (or a per-run perturbed copy of one, see
:class:`pidplus.evaluation._montecarlo.PerturbedPlant`) and the controller is an
:class:`~pidplus.runtime._controller.SDPPIDPlus` with a fixed gain or the affine gain of Eq. (30),
k = c0 + sum_p theta_p c_p.  Anything else (callable parameters, per-sample Riccati, pole placement,
the incremental law, manual mode, ``on_nonfinite="raise"``, per-sample controllability checks with
m >= 2, structures other than ``"unity"``, ``y_range``/``dy_max``) runs the numpy path:
:func:`plan` returns ``(None, reason)``.

Why hand-written (numba): the loop carries a data-dependent recursion per run (the plant output
feeds the controller, whose output and back-calculated integral state feed the next sample), so it
cannot be vectorised over time; vectorised over runs (the numpy path) it pays ~70 us of
interpreter overhead per sample, which dominates below ~10^4 runs.

Parameter expressions are evaluated *inside* the kernel: each expression tree (``Expr.tree``, the
contract format of ``pidplus.model.expr``) is lowered to a flat postfix program (opcode, integer
operand and float operand arrays) that :func:`_exec` interprets with a small stack.  This is a
compiled form of the one interpreter (same node types, same numpy semantics: NaN-propagating
min/max/clip, IEEE division and powers), not a second parser.  :func:`lower` is a post-order fold
over the public iterative :func:`pidplus.model.expr.walk` (no recursion: a left-deep chain of
``MAX_TERMS`` operands lowers in linear time); the Monte Carlo literal index is the order of
:func:`pidplus.model.expr.literals`.  (``terms`` is not used for the fused chains: it flattens
``a - (b - c)`` into ``a - b + c``, a different rounding from the tree's.)

The controller follows the output contract of docs/conventions.md ("Output contract", issue 13)
step by step, as :meth:`SDPPIDPlus.step` and :class:`BatchSDPPIDPlus` do: a reading or setpoint
with |value| >= ``SIGNAL_MAX`` (NaN, inf, 1e308) is rejected (the last output held, the state
untouched, ``n_nonfinite``); the e/y pushes are tentative; the gains at chi_(k+1) (histories Y[i] =
y_(k+1-i), U[j] = u_(k+1-j) with u_k replaced by u_(k-1)) are used only when the parameters are
finite, controllable there (m = 1: ``|b_delta| > tol * b_ref``) and every ``|k_i| <= k_max``, else the
last gain is held (``n_uncontrollable``); u_raw = -(k_0 x_0) - k_1 x_1 - .. (Eq. 24, state order);
:func:`_guard` (rate limit, then the actuator limits); back-calculation by division; the commit
check ``isfinite(z' + u_raw)`` before anything is committed.  The controller is read through its
public configuration, its :class:`~pidplus.control.GainSchedule` and
:func:`pidplus.runtime.initial_state`.  tests/test_kernel.py checks the kernel against the numpy
path and :meth:`SDPPIDPlus.step` on fault cases (+/-1e308, inf, NaN, spikes, a diverging plant).

One difference by design: the numpy path first tests the sum over *all* runs of z' + u_raw and
checks run by run only when that sum is not finite; the kernel checks each run.  They differ only
if two runs' overflows cancel exactly in the sum, which needs |z'| ~ 1e308: with |signals| <
SIGNAL_MAX and |k_i| <= k_max, z' stays many orders of magnitude below that for any practical run
length unless k_z is below ~1e-140 (the tests found no admissible design reaching the commit check).

Layout: the loops run in blocks of up to 1 024 runs side by side (state arrays (rows, runs)); the
programs are interpreted once per sample for the whole block and the per-run law is a loop over
the block's runs, which are independent, so the CPU overlaps them.  The blocks run on a pool of
threads (the kernel releases the GIL; ``PIDPLUS_THREADS`` or ``workers=`` sets their number), with
the same results whatever the number.  Only the gains a parameter moves (a non-zero column of C)
are recomputed, selected and committed per sample; the others are c0 throughout.

Batches of :data:`SPECIALISE_MIN_STEPS` loop-samples or more run the same steps as a kernel
written for the plan's structure (:mod:`pidplus.sim._kernel_src`): one run at a time with every
state in a local, the programs as straight-line arithmetic, traces run-major.  Its results are
bit-identical to :func:`_block`'s (tests/test_kernel_src.py); it compiles once per structure (a
few seconds, then numba's disk cache) and runs ~2x faster.  ``PIDPLUS_KERNEL`` chooses
(``auto``, ``generic``, ``specialised``).

Memory: the state of a block is reused for the next one; traces are written only when
asked for (all runs, a subsample, or none) and the closed-loop metrics of
:func:`pidplus.sim._simulation.metrics` can be accumulated inside the loop, so a metrics-only run
needs O(runs) memory whatever the number of samples.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pidplus.errors import UsageError
from pidplus.model.expr import compile_tree, has_signal, literals, powi_exponent, walk
from pidplus.sim._kernel_ops import (
    A_FINITE,
    A_FIRST,
    A_IAE,
    A_ISE,
    A_LAST,
    A_MASKOK,
    A_MAXABS,
    A_NINB,
    A_NINBSET,
    A_NSAT,
    A_NSET,
    A_OV,
    A_SEGMAX,
    A_ST,
    A_TV,
    A_UPREV,
    NACC,
    OP_ABS,
    OP_ADD,
    OP_ADDC,
    OP_CLIP,
    OP_CMULU,
    OP_CMULY,
    OP_CONST,
    OP_DIV,
    OP_DIVC,
    OP_EXP,
    OP_LIN,
    OP_LOG,
    OP_MAX,
    OP_MIN,
    OP_MUL,
    OP_MULC,
    OP_NEG,
    OP_PCONST,
    OP_POW,
    OP_POWI,
    OP_RDIVC,
    OP_RSUBC,
    OP_SQRT,
    OP_STORE,
    OP_SUB,
    OP_SUBC,
    OP_TANH,
    OP_U,
    OP_Y,
    T_CONST,
    T_U,
    T_Y,
    KernelPlan,
)

try:  # numba is a dependency of the core today; keep the numpy path if it ever becomes optional
    from numba import njit

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only without numba
    HAVE_NUMBA = False

#: a parse tree in the format of :attr:`pidplus.model.expr.Expr.tree`
Tree = tuple[Any, ...]

__all__ = ["KernelPlan", "NACC", "lower", "plan", "replay", "run"]

# ---------------------------------------------------------------------------------------------
# lowering: expression tree -> postfix program
# ---------------------------------------------------------------------------------------------
# the opcodes (and KernelPlan) live in pidplus.sim._kernel_ops, which _kernel_src reads too
_BIN = {"+": OP_ADD, "-": OP_SUB, "*": OP_MUL, "/": OP_DIV, "**": OP_POW}
_RIGHT_C = {"+": OP_ADDC, "-": OP_SUBC, "*": OP_MULC, "/": OP_DIVC}
_LEFT_C = {"+": OP_ADDC, "-": OP_RSUBC, "*": OP_MULC, "/": OP_RDIVC}  # + and * commute exactly
_CALL = {"sqrt": OP_SQRT, "exp": OP_EXP, "log": OP_LOG, "abs": OP_ABS, "tanh": OP_TANH,
         "min": OP_MIN, "max": OP_MAX, "clip": OP_CLIP}


class Unsupported(Exception):
    """Raised while planning when the kernel cannot run a case (the numpy path is used)."""


@dataclass
class Program:
    """Flat postfix programs of several parameters under construction.

    A parameter is either a constant (shared, or per run: a slot of ``K``), set once per run, or a
    program ending with ``OP_STORE q`` that writes its value to ``out[q]`` at every sample.
    """

    code: list[int] = field(default_factory=list)
    iop: list[int] = field(default_factory=list)
    fop: list[float] = field(default_factory=list)
    slots: list[NDArray[np.float64]] = field(default_factory=list)  # per-run constants (N,)
    ckind: list[int] = field(default_factory=list)  # per parameter: 0 program, 1 constant, 2 slot
    cval: list[float] = field(default_factory=list)
    cslot: list[int] = field(default_factory=list)

    def emit(self, op: int, i: int = 0, f: float = 0.0) -> None:
        self.code.append(op)
        self.iop.append(int(i))
        self.fop.append(float(f))

    def slot(self, values: Any) -> int:
        self.slots.append(np.asarray(values, dtype=float))
        return len(self.slots) - 1

    def end(self) -> int:
        """Close the current parameter's program (emits its store); returns its index."""
        q = len(self.ckind)
        self.emit(OP_STORE, q)
        self.ckind.append(0)
        self.cval.append(0.0)
        self.cslot.append(0)
        return q

    def constant(self, value: float | None = None, slot: int | None = None) -> int:
        """Add a constant parameter (``value``) or a per-run one (``slot``); returns its index."""
        q = len(self.ckind)
        self.ckind.append(1 if slot is None else 2)
        self.cval.append(0.0 if value is None else float(value))
        self.cslot.append(0 if slot is None else int(slot))
        return q

    def arrays(self, N: int) -> tuple:
        K = np.empty((len(self.slots), N)) if self.slots else np.zeros((1, 1))
        for i, s in enumerate(self.slots):
            K[i] = np.broadcast_to(s, (N,))
        return (np.array(self.code, np.int64), np.array(self.iop, np.int64), np.array(self.fop, np.float64),
                K, np.array(self.ckind or [0], np.int64), np.array(self.cval or [0.0], np.float64),
                np.array(self.cslot or [0], np.int64))


class _Frag:
    """The lowering of one sub-tree (see :func:`lower`): its postfix code, or what a parent may fuse.

    ``lit``: a literal not replaced per run (its value in ``const``); ``const``: that value, or the
    negated literal; ``sig``: a signal (``"y"``/``"u"``, lag); ``term``: a chain term (code, lag,
    coefficient) -- c, -c, signal, c*signal, signal*c; ``chain``: the terms of a left-deep +/- chain.
    ``code`` is the general form (a list of (op, i, f) built lazily by :func:`_code`).
    """

    __slots__ = ("code", "lit", "const", "sig", "term", "chain")

    def __init__(self, code: list[tuple[int, int, float]] | None = None, *, lit: bool = False,
                 const: float | None = None, sig: tuple[str, int] | None = None,
                 term: tuple[int, int, float] | None = None,
                 chain: list[tuple[int, int, float]] | None = None) -> None:
        self.code, self.lit, self.const, self.sig, self.term, self.chain = code, lit, const, sig, term, chain


def _code(f: _Frag) -> list[tuple[int, int, float]]:
    """Return the postfix code of a fragment (the fragment is consumed: its list may be reused)."""
    if f.code is not None:
        return f.code
    if f.chain is not None:
        return [(OP_LIN, len(f.chain), 0.0), *f.chain]
    if f.const is not None:
        return [(OP_CONST, 0, f.const)]
    if f.sig is not None:
        return [(OP_Y if f.sig[0] == "y" else OP_U, f.sig[1], 0.0)]
    raise AssertionError("empty fragment")  # pragma: no cover - every node sets one form


def _signal_term(sig: tuple[str, int], c: float) -> tuple[int, int, float]:
    return (T_Y if sig[0] == "y" else T_U, sig[1], c)


def _powi_of(exponent: Tree, R: _Frag, nlit: int, lits: dict[int, Any] | None) -> int | None:
    """Return n when ``x**exponent`` follows the integer-power rule, as :class:`Expr` decides it.

    The exponent is constant when it is signal-free and none of its literals (the last ones
    counted, ``nlit`` so far) is a per-run Monte Carlo value; its value is folded as ``Expr``
    folds it (``compile_tree``, numpy float64).
    """
    if R.const is not None:
        return powi_exponent(R.const)
    if has_signal(exponent):
        return None
    m = len(literals(exponent))
    if lits and any(i in lits for i in range(nlit - m, nlit)):
        return None
    with np.errstate(all="ignore"):
        return powi_exponent(float(compile_tree(exponent)(None, None)))


def lower(tree: Tree, prog: Program, lits: dict[int, Any] | None = None) -> None:
    """Append the postfix program of an expression tree (``Expr.tree`` format) to ``prog``.

    ``lits`` maps the index of a numeric literal (the order of :func:`pidplus.model.expr.literals`,
    text order, sign excluded: what the Monte Carlo literal ranges count) to per-run values (N,)
    that replace it.  The operations are those of the tree, in its order (fused forms only merge a
    constant operand into its operation, or run a left-deep +/- chain of simple terms as one
    instruction), so the values agree with ``Expr`` to rounding of the math functions.

    Iterative: a post-order fold over :func:`pidplus.model.expr.walk` with a stack of fragments, so
    a left-deep chain of ``MAX_TERMS`` operands lowers without deep recursion.
    """
    stack: list[_Frag] = []
    nlit = 0
    for node in walk(tree):
        kind = node[0]
        if kind == "num":
            i = nlit
            nlit += 1
            if lits and i in lits:
                stack.append(_Frag([(OP_PCONST, prog.slot(lits[i]), 0.0)]))
            else:
                c = float(node[1])
                stack.append(_Frag(lit=True, const=c, term=(T_CONST, 0, c)))
        elif kind in ("y", "u"):
            sig = (kind, int(node[1]))
            stack.append(_Frag(sig=sig, term=_signal_term(sig, 1.0)))  # 1.0 * x == x exactly
        elif kind == "neg":
            x = stack.pop()
            if x.lit and x.const is not None:  # -literal, folded as Expr folds it
                c = -x.const
                stack.append(_Frag(const=c, term=(T_CONST, 0, c)))
            else:
                code = _code(x)
                code.append((OP_NEG, 0, 0.0))
                stack.append(_Frag(code))
        elif kind == "bin":
            op = node[1]
            R = stack.pop()
            L = stack.pop()
            t = R.term
            if op in ("+", "-") and t is not None and (L.chain is not None or L.term is not None):
                chain: list[tuple[int, int, float]] = []
                if L.chain is not None:
                    chain = L.chain  # extended in place: a long chain lowers in linear time
                elif L.term is not None:
                    chain = [L.term]
                chain.append((t[0] + (3 if op == "-" else 0), t[1], t[2]))
                stack.append(_Frag(chain=chain))
                continue
            if op == "**":
                n = _powi_of(node[3], R, nlit, lits)
                code = _code(L)
                if n is not None:  # the integer-power rule (pidplus.model.expr.powi): products
                    code.append((OP_POWI, n, 0.0))
                else:
                    code += _code(R)
                    code.append((OP_POW, 0, 0.0))
                stack.append(_Frag(code))
                continue
            if op == "*" and L.const is not None and R.sig is not None:  # c * signal
                stack.append(_Frag([(OP_CMULY if R.sig[0] == "y" else OP_CMULU, R.sig[1], L.const)],
                                   term=_signal_term(R.sig, L.const)))
            elif L.const is not None:  # c op x
                code = _code(R)
                code.append((_LEFT_C[op], 0, L.const))
                stack.append(_Frag(code))
            elif op == "*" and L.sig is not None and R.const is not None:  # signal * c
                stack.append(_Frag([(OP_CMULY if L.sig[0] == "y" else OP_CMULU, L.sig[1], R.const)],
                                   term=_signal_term(L.sig, R.const)))
            elif R.const is not None:  # x op c
                code = _code(L)
                code.append((_RIGHT_C[op], 0, R.const))
                stack.append(_Frag(code))
            else:
                code = _code(L)
                code += _code(R)
                code.append((_BIN[op], 0, 0.0))
                stack.append(_Frag(code))
        else:  # call
            na = len(node[2])
            args = stack[len(stack) - na:]
            del stack[len(stack) - na:]
            code = _code(args[0])
            for a in args[1:]:
                code += _code(a)
            fop = _CALL[node[1]]
            code.append((fop, na if fop in (OP_MIN, OP_MAX) else 0, 0.0))
            stack.append(_Frag(code))
    for op, i, f in _code(stack.pop()):
        prog.emit(op, i, f)


def _lower_param(prog: Program, p: Any, recipe: dict[str, Any] | None = None) -> int:
    """Lower one plant/controller parameter: a constant, an expression, or a Monte Carlo recipe.

    A recipe has ``value``/``lits``/``shift``/``scale`` as in PerturbedPlant: (base + shift) * scale.
    """
    if p.kind == "callable":
        raise Unsupported(f"parameter {p.name} is a Python callable")
    rec = recipe or {}
    shift, scale = rec.get("shift"), rec.get("scale")
    if rec.get("value") is not None or p.constant:
        if recipe is None:
            return prog.constant(value=float(p.value))
        # the value array exactly as PerturbedPlant builds it
        v = np.asarray(rec["value"], float) if rec.get("value") is not None else float(p.value)
        if shift is not None:
            v = v + shift
        if scale is not None:
            v = v * scale
        return prog.constant(slot=prog.slot(v))
    lower(p.expr.tree, prog, rec.get("lits") or None)
    if shift is not None:
        prog.emit(OP_PCONST, prog.slot(shift))
        prog.emit(OP_ADD)
    if scale is not None:
        prog.emit(OP_PCONST, prog.slot(scale))
        prog.emit(OP_MUL)
    return prog.end()


# ---------------------------------------------------------------------------------------------
# the compiled pieces
# ---------------------------------------------------------------------------------------------
# the accumulator columns of the in-loop metrics (A_*, NACC) live in pidplus.sim._kernel_ops

def _compiler(**options: Any) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """``numba.njit(**options)`` (the identity without numba: the plan then refuses the kernel)."""
    if not HAVE_NUMBA:  # pragma: no cover
        return lambda f: f
    return njit(**options)


_jit = _compiler(cache=True, error_model="numpy", nogil=True)
_jit_inline = _compiler(cache=True, error_model="numpy", nogil=True, inline="always")


@_jit_inline
def _nmin(a, b):  # numpy.minimum: NaN propagates
    if a <= b:
        return a
    if b < a:
        return b
    return math.nan


@_jit_inline
def _nmax(a, b):
    if a >= b:
        return a
    if b > a:
        return b
    return math.nan


@_jit_inline
def _powi(x, n):
    """``x**n`` by the integer-power rule (:func:`pidplus.model.expr.powi`): the same products."""
    m = -n if n < 0 else n
    if m == 0:
        return 1.0
    r = x
    for _ in range(m - 1):
        r = r * x
    if n < 0:
        return 1.0 / r
    return r


@_jit
def _exec(code, iop, fop, K, r0, Y, U, stack, out):
    """Interpret the postfix programs ``code`` for R runs at once.

    The runs are the columns of the (lag, R) histories Y, U; per-run constants are
    ``K[:, r0 + j]``.  Each ``OP_STORE q`` writes one parameter to ``out[q]``.  Every operation
    loops over the runs: the dispatch costs once per sample, and the runs, independent of each
    other, fill the pipeline (SIMD where the loop allows).
    """
    R = Y.shape[1]
    sp = 0
    pc = 0
    while pc < code.shape[0]:
        op = code[pc]
        if op == 27:  # LIN: t1 +- t2 +- .. in order
            nt = iop[pc]
            for t in range(pc + 1, pc + 1 + nt):
                tk = code[t]
                c = fop[t]
                lag = iop[t]
                kind = (tk - 100) % 3
                H = Y if kind == 1 else U
                if t == pc + 1:
                    if kind == 0:
                        for j in range(R):
                            stack[sp, j] = c
                    else:
                        for j in range(R):
                            stack[sp, j] = c * H[lag, j]
                elif kind == 0:
                    if tk < 103:
                        for j in range(R):
                            stack[sp, j] = stack[sp, j] + c
                    else:
                        for j in range(R):
                            stack[sp, j] = stack[sp, j] - c
                elif tk < 103:
                    for j in range(R):
                        stack[sp, j] = stack[sp, j] + c * H[lag, j]
                else:
                    for j in range(R):
                        stack[sp, j] = stack[sp, j] - c * H[lag, j]
            sp += 1
            pc += nt
        elif op == 19 or op == 20:  # c * y[lag], c * u[lag]
            H = Y if op == 19 else U
            c = fop[pc]
            lag = iop[pc]
            for j in range(R):
                stack[sp, j] = c * H[lag, j]
            sp += 1
        elif op >= 21 and op <= 26:  # an operation with a constant operand
            c = fop[pc]
            i = sp - 1
            if op == 21:
                for j in range(R):
                    stack[i, j] = stack[i, j] + c
            elif op == 22:
                for j in range(R):
                    stack[i, j] = stack[i, j] - c
            elif op == 23:
                for j in range(R):
                    stack[i, j] = stack[i, j] * c
            elif op == 24:
                for j in range(R):
                    stack[i, j] = stack[i, j] / c
            elif op == 25:
                for j in range(R):
                    stack[i, j] = c - stack[i, j]
            else:
                for j in range(R):
                    stack[i, j] = c / stack[i, j]
        elif op == 18:  # STORE
            q = iop[pc]
            for j in range(R):
                out[q, j] = stack[sp - 1, j]
            sp = 0
        elif op == 0:
            c = fop[pc]
            for j in range(R):
                stack[sp, j] = c
            sp += 1
        elif op == 1:
            s = iop[pc]
            for j in range(R):
                stack[sp, j] = K[s, r0 + j]
            sp += 1
        elif op == 2 or op == 3:
            H = Y if op == 2 else U
            lag = iop[pc]
            for j in range(R):
                stack[sp, j] = H[lag, j]
            sp += 1
        elif op == 4:
            for j in range(R):
                stack[sp - 1, j] = -stack[sp - 1, j]
        elif op <= 9:
            a = sp - 2
            b = sp - 1
            if op == 5:
                for j in range(R):
                    stack[a, j] = stack[a, j] + stack[b, j]
            elif op == 6:
                for j in range(R):
                    stack[a, j] = stack[a, j] - stack[b, j]
            elif op == 7:
                for j in range(R):
                    stack[a, j] = stack[a, j] * stack[b, j]
            elif op == 8:
                for j in range(R):
                    stack[a, j] = stack[a, j] / stack[b, j]
            else:
                for j in range(R):
                    stack[a, j] = np.power(stack[a, j], stack[b, j])
            sp -= 1
        elif op <= 14:
            i = sp - 1
            if op == 10:
                for j in range(R):
                    stack[i, j] = np.sqrt(stack[i, j])
            elif op == 11:
                for j in range(R):
                    stack[i, j] = np.exp(stack[i, j])
            elif op == 12:
                for j in range(R):
                    stack[i, j] = np.log(stack[i, j])
            elif op == 13:
                for j in range(R):
                    stack[i, j] = abs(stack[i, j])
            else:
                for j in range(R):
                    stack[i, j] = np.tanh(stack[i, j])
        elif op <= 16:
            na = iop[pc]
            base = sp - na
            for m in range(base + 1, sp):
                for j in range(R):
                    if op == 15:
                        stack[base, j] = _nmin(stack[base, j], stack[m, j])
                    else:
                        stack[base, j] = _nmax(stack[base, j], stack[m, j])
            sp = base + 1
        elif op == 28:  # x**n, the integer-power rule
            n = iop[pc]
            i = sp - 1
            for j in range(R):
                stack[i, j] = _powi(stack[i, j], n)
        else:  # 17: clip(x, lo, hi) = minimum(maximum(x, lo), hi)
            x = sp - 3
            for j in range(R):
                stack[x, j] = _nmin(_nmax(stack[x, j], stack[x + 1, j]), stack[x + 2, j])
            sp -= 2
        pc += 1


@_jit_inline
def _clip(v, lo, hi):
    """Clip ``v`` as the output contract does: lo if v < lo else (hi if v > hi else v).

    NaN stays NaN, as ``numpy.clip`` and the scalar controller's clip do it.
    """
    if v < lo:
        return lo
    if v > hi:
        return hi
    return v


@_jit_inline
def _guard(u_raw, u_prev, u_min, u_max, du_max):
    """Apply step 6 of the output contract (docs/conventions.md), automatic mode, to ``u_raw``.

    First the rate limit around the newest input ``u_prev`` (if ``du_max`` is finite), then the
    actuator limits, which win.

    The one place of the limits in the kernel, :func:`pidplus.runtime.limit` written for numba.
    """
    u = u_raw
    if du_max < math.inf:
        u = _clip(u, u_prev - du_max, u_prev + du_max)
    return _clip(u, u_min, u_max)


@_jit
def _block(r0, r1, r, dout, din, noise, noise_std,
           pcode, piop, pfop, pK, pckind, pcval, pcslot, a_lags, b_lags, has_off, order,
           ccode, ciop, cfop, cK, kind, kfix, c0, C, vrows, last_var, bl_min, check_m1, k_max, smax,
           n, nb, nx, has_de, u_min, u_max, du_max,
           PY, PU, CY, CU, CE, ZD, KR, CNT,
           traced, ytr, utr, ymtr,
           acc_on, ACC, seg_c, seg_start, os_on, os_last, step_k, mask, band, settle, dt, sat_lo, sat_hi,
           n_keep, stride, yenv, uenv, yext):
    """Run the loops r0..r1-1 over all samples, the runs side by side.

    The state arrays are (rows, R): PY[i] = y_(k-i), PU[j] = u_(k-j) + d_in of the plant; CY, CU, CE
    the controller's histories in its layout (CY[1] = y_k after the push, CU[2] = u_(k-1),
    CE[i] = e_(k-i)); ZD = [z, de]; KR the gains in force; ACC (R, NACC) the metric accumulators,
    run-major; noise (T, R).

    The controller follows the output contract of docs/conventions.md step by step (measure,
    tentative state update, schedule, state, law, limits, back-calculation, commit check; a
    rejected sample holds the last output and leaves the state untouched).

    With a non-empty ``yext`` (T, N) the plant is skipped and the controller reads y = yext (replay
    of recorded measurements, NaN allowed: the test route against BatchSDPPIDPlus).
    """
    T = r.shape[0]
    R = r1 - r0
    na = a_lags.shape[0]
    nbt = b_lags.shape[0]
    npar = C.shape[0] if kind == 1 else 0
    depth = max(pcode.shape[0], ccode.shape[0]) + 2
    stack = np.empty((depth, R))
    pv = np.empty((pckind.shape[0], R))  # plant parameters at this sample
    vnew = np.empty((max(npar, 1), R))
    yk = np.empty(R)
    ym = np.empty(R)
    ok = np.empty(R, np.bool_)
    ce_last = np.empty(R)  # the values the tentative pushes drop (restored on a rejected commit)
    cy_last = np.empty(R)
    good = np.empty(R, np.bool_)  # the new gain is usable
    CM = np.empty(R, np.bool_)  # the sample is committed
    KC = np.empty((nx, R))  # the gains used at this sample
    if kind == 0:
        for i in range(nx):
            for j in range(R):
                KC[i, j] = kfix[i]
    else:  # the gains no parameter moves (C[:, i] = 0) are c0_i at every sample: set once
        for i in range(nx):
            for j in range(R):
                KC[i, j] = c0[i]
    UR = np.empty(R)  # u_raw
    Z = np.empty(R)  # z' (after the back-calculation)
    DE = np.empty(R)
    UO = np.empty(R)  # the output
    SA = np.empty(R)
    ly = PY.shape[0] - 1
    lu = PU.shape[0] - 1
    lcy = CY.shape[0]
    lcu = CU.shape[0]
    lce = CE.shape[0]
    dcol = dout.shape[1] > 1
    icol = din.shape[1] > 1
    has_noise = noise.shape[0] > 0
    replay = yext.shape[0] > 0
    for q in range(pckind.shape[0]):  # constant parameters: once per block
        for j in range(R):
            if pckind[q] == 1:
                pv[q, j] = pcval[q]
            elif pckind[q] == 2:
                pv[q, j] = pK[pcslot[q], r0 + j]
    for k in range(T):
        # ---- plant: Eq. (3) with the parameters at chi_k (row by row over the runs: SIMD)
        if replay:
            for j in range(R):
                yk[j] = yext[k, r0 + j]
        else:
            _exec(pcode, piop, pfop, pK, r0, PY, PU, stack, pv)
            if order == 0:  # SDPModel.output: (sum b_j u) - (sum a_i y) + offset
                for i in range(na):
                    li = a_lags[i]
                    for j in range(R):
                        t = pv[i, j] * PY[li, j]
                        SA[j] = t if i == 0 else SA[j] + t
                for m in range(nbt):
                    lm = b_lags[m]
                    for j in range(R):
                        t = pv[na + m, j] * PU[lm, j]
                        yk[j] = t if m == 0 else yk[j] + t
                for j in range(R):
                    yk[j] = (0.0 if nbt == 0 else yk[j]) - (0.0 if na == 0 else SA[j])
            else:  # PerturbedPlant.output: 0 - a_1 y - .. + b u + ..
                for j in range(R):
                    yk[j] = 0.0
                for i in range(na):
                    li = a_lags[i]
                    for j in range(R):
                        yk[j] = yk[j] - pv[i, j] * PY[li, j]
                for m in range(nbt):
                    lm = b_lags[m]
                    for j in range(R):
                        yk[j] = yk[j] + pv[na + m, j] * PU[lm, j]
            if has_off:
                for j in range(R):
                    yk[j] = yk[j] + pv[na + nbt, j]
        rk = r[k]
        r_ok = -smax < rk < smax
        # ---- contract steps 1-2: measure; tentative pushes of e and y (undone if rejected)
        for j in range(R):
            m_ = yk[j] + dout[k, r0 + j if dcol else 0]
            if has_noise:
                m_ = m_ + noise[k, j] * noise_std
            ym[j] = m_
            ok[j] = r_ok and -smax < m_ < smax  # NaN, inf and overflowing readings fail
            ce_last[j] = CE[lce - 1, j]
            cy_last[j] = CY[lcy - 1, j]
        for i in range(lce - 1, 0, -1):
            for j in range(R):
                CE[i, j] = CE[i - 1, j] if ok[j] else CE[i, j]
        for j in range(R):
            CE[0, j] = rk - ym[j] if ok[j] else CE[0, j]
        for i in range(lcy - 1, 1, -1):
            for j in range(R):
                CY[i, j] = CY[i - 1, j] if ok[j] else CY[i, j]
        for j in range(R):
            CY[1, j] = ym[j] if ok[j] else CY[1, j]
        # ---- step 3: the gains at chi_(k+1); the last valid gain is held (KC: the gains used)
        if kind == 1:
            _exec(ccode, ciop, cfop, cK, 0, CY, CU, stack, vnew)
            for j in range(R):
                good[j] = True
            for p in range(npar):
                for j in range(R):
                    good[j] = good[j] and abs(vnew[p, j]) < math.inf  # NaN fails
            if check_m1:  # m = 1: GainSchedule.is_controllable is |b_delta| > tol b_ref
                for j in range(R):
                    good[j] = good[j] and abs(vnew[last_var, j]) > bl_min
            for i in vrows:  # k = c0 + sum_p v_p c_p (the sum first, as c0 + C.T @ v)
                for j in range(R):
                    KC[i, j] = C[0, i] * vnew[0, j]
                for p in range(1, npar):
                    for j in range(R):
                        KC[i, j] = KC[i, j] + C[p, i] * vnew[p, j]
                for j in range(R):
                    KC[i, j] = c0[i] + KC[i, j]
                    good[j] = good[j] and abs(KC[i, j]) <= k_max  # NaN fails
            for j in range(R):
                CNT[1, r0 + j] += ok[j] and not good[j]
            for i in vrows:
                for j in range(R):
                    KC[i, j] = KC[i, j] if good[j] else KR[i, j]
        # ---- step 4-5: x_k of Eq. (8) = [z', e, de, e_(k-2)..e_(k-(n-1)), u_(k-1)..u_(k-(nb-1))]
        # and u_raw = -(k_0 x_0) - k_1 x_1 - .. in state order (Eq. 24)
        for j in range(R):
            e = CE[0, j]
            if n >= 2:
                de = e - CE[1, j]
            elif has_de:  # the filtered difference of Eq. (20)
                de = 0.5 * (e - CE[1, j] + ZD[1, j])
            else:
                de = 0.0
            z = ZD[0, j] + e
            acc = -(KC[0, j] * z)
            acc -= KC[1, j] * e
            if has_de:
                acc -= KC[2, j] * de
            UR[j] = acc
            Z[j] = z
            DE[j] = de
        i0 = 3 if has_de else 2
        for i in range(2, n):
            for j in range(R):
                UR[j] -= KC[i0, j] * CE[i, j]
            i0 += 1
        for m in range(2, nb + 1):
            for j in range(R):
                UR[j] -= KC[i0, j] * CU[m, j]
            i0 += 1
        # ---- steps 6-8: limits, back-calculation by division, commit check
        undo = False
        for j in range(R):
            u_prev = CU[2, j]
            u_raw = UR[j]
            u = _guard(u_raw, u_prev, u_min, u_max, du_max)
            lim = u != u_raw
            k0 = KC[0, j]
            z = Z[j]
            z = z + (u_raw - u) / k0 if (lim and k0 != 0.0) else z
            fin = abs(z + u_raw) < math.inf
            cm = ok[j] and fin
            undo = undo or (ok[j] and not fin)
            CNT[0, r0 + j] += not cm  # a rejected sample: the last output held, the state untouched
            CNT[2, r0 + j] += cm and lim
            CM[j] = cm
            UO[j] = u if cm else u_prev
            ZD[0, j] = z if cm else ZD[0, j]
            ZD[1, j] = DE[j] if cm else ZD[1, j]
        if undo:  # rejected at the commit check: the pushes of step 2 are undone
            for j in range(R):
                if ok[j] and not CM[j]:
                    for i in range(0, lce - 1):
                        CE[i, j] = CE[i + 1, j]
                    CE[lce - 1, j] = ce_last[j]
                    for i in range(1, lcy - 1):
                        CY[i, j] = CY[i + 1, j]
                    CY[lcy - 1, j] = cy_last[j]
        if kind == 1:
            for i in vrows:
                for j in range(R):
                    KR[i, j] = KC[i, j] if CM[j] else KR[i, j]
        for m in range(lcu - 1, 2, -1):
            for j in range(R):
                CU[m, j] = CU[m - 1, j] if CM[j] else CU[m, j]
        for j in range(R):
            CU[2, j] = UO[j]
            CU[1, j] = UO[j]
        # ---- plant histories (PY[i] = y_(k-i), PU[m] = u_(k-m) + d_in) and the records
        for i in range(ly, 1, -1):
            for j in range(R):
                PY[i, j] = PY[i - 1, j]
        for m in range(lu, 1, -1):
            for j in range(R):
                PU[m, j] = PU[m - 1, j]
        for j in range(R):
            PY[1, j] = yk[j]
            PU[1, j] = UO[j] + din[k, r0 + j if icol else 0]
        if traced:
            for j in range(R):
                ytr[k, r0 + j] = yk[j] + dout[k, r0 + j if dcol else 0]
                utr[k, r0 + j] = UO[j]
                if has_noise:
                    ymtr[k, r0 + j] = ym[j]
        if n_keep > r0 and k % stride == 0:  # the envelope traces of runs 0 .. n_keep-1
            for j in range(min(R, n_keep - r0)):
                yenv[k // stride, r0 + j] = yk[j] + dout[k, r0 + j if dcol else 0]
                uenv[k // stride, r0 + j] = UO[j]
        if acc_on:  # the figures of sim._simulation.metrics, one sample at a time
            # the sample's flags and constants, read once (the stores to ACC below could alias them)
            rk = r[k]
            bnd = band * abs(rk)
            first_k = k > 0
            start_k = seg_start[k]
            free_k = seg_c[k] < 0
            mask_k = mask[k]
            os_k = os_on[k]
            last_k = os_last[k]
            st = step_k[k]
            sgn = np.sign(st)
            ast = abs(st)
            lim_k = settle * ast
            rel_k = float(k - seg_c[k])
            for j in range(R):
                u = UO[j]
                y = yk[j] + dout[k, r0 + j if dcol else 0]
                er = rk - y
                ae = abs(er)
                if not math.isfinite(y):
                    ACC[j, A_FINITE] = 0.0
                else:
                    ACC[j, A_MAXABS] = max(ACC[j, A_MAXABS], abs(y))
                ACC[j, A_IAE] += ae
                ACC[j, A_ISE] += er * er
                if first_k:
                    ACC[j, A_TV] += abs(u - ACC[j, A_UPREV])
                ACC[j, A_UPREV] = u
                inb = ae <= bnd
                if start_k:
                    ACC[j, A_SEGMAX] = 0.0
                    ACC[j, A_LAST] = -1.0
                    ACC[j, A_FIRST] = 0.0
                if free_k:
                    settled = True
                else:
                    if ACC[j, A_FIRST] == 0.0 and inb:
                        ACC[j, A_FIRST] = 1.0
                    settled = ACC[j, A_FIRST] != 0.0
                if inb:
                    ACC[j, A_NINB] += 1.0
                if settled:
                    ACC[j, A_NSET] += 1.0
                    if inb:
                        ACC[j, A_NINBSET] += 1.0
                if mask_k and not inb:
                    ACC[j, A_MASKOK] = 0.0
                if os_k:
                    dev = sgn * (y - rk)
                    ACC[j, A_SEGMAX] = _nmax(ACC[j, A_SEGMAX], dev)
                    if ae > lim_k:
                        ACC[j, A_LAST] = rel_k
                    if last_k:
                        ACC[j, A_OV] = _nmax(ACC[j, A_OV], ACC[j, A_SEGMAX] / ast * 100.0)
                        last = ACC[j, A_LAST]
                        if last < 0.0:
                            ts = 0.0
                        elif last == rel_k:
                            ts = math.nan
                        else:
                            ts = (last + 1.0) * dt
                        ACC[j, A_ST] = _nmax(ACC[j, A_ST], ts)
                if u <= sat_lo or u >= sat_hi:
                    ACC[j, A_NSAT] += 1.0


# ---------------------------------------------------------------------------------------------
# planning
# ---------------------------------------------------------------------------------------------
def _plant_spec(plant: Any, N: int) -> tuple:
    """Programs of a_1..a_n, b_delta.., offset of an SDPModel or a PerturbedPlant."""
    from pidplus.model._model import SDPModel

    spec = getattr(plant, "kernel_recipes", None)
    if isinstance(plant, SDPModel):
        model, recipes, order = plant, {}, 0
        off_zero = plant.offset.constant and plant.offset.value == 0.0
    elif spec is not None:
        model, recipes, order = plant.model, spec(), 1
        off_zero = bool(plant._off_zero)
        if plant.n_runs != N:
            raise Unsupported(f"the perturbed plant has {plant.n_runs} runs, the batch {N}")
    else:
        raise Unsupported(f"the plant {type(plant).__name__} is not an SDPModel")
    if model.inputs:  # the kernel's plant program has no v terms: it would simulate v = 0
        raise Unsupported(f"the plant has measured inputs ({', '.join(model.inputs)}): numpy path")
    prog = Program()
    for p in model.a_params:
        _lower_param(prog, p, recipes.get(p.name) if order else None)
    for p in model.b_params:
        _lower_param(prog, p, recipes.get(p.name) if order else None)
    has_off = not off_zero
    if has_off:
        _lower_param(prog, model.offset, recipes.get("offset") if order else None)
    a_lags = np.arange(1, model.n + 1, dtype=np.int64)
    b_lags = np.arange(model.delay, model.delay + len(model.b_params), dtype=np.int64)
    ly, lu = plant.lags
    return (*prog.arrays(N), a_lags, b_lags, has_off, order), (int(ly), int(lu))


def plan(plant: Any, controller: Any, n_runs: int) -> tuple[KernelPlan | None, str]:
    """Plan the kernel for this plant and controller: ``(plan, "")`` or ``(None, why not)``."""
    try:
        return _plan(plant, controller, int(n_runs)), ""
    except Unsupported as exc:
        return None, str(exc)


def _plan(plant: Any, c: Any, N: int) -> KernelPlan:
    if not HAVE_NUMBA:  # pragma: no cover
        raise Unsupported("numba is not installed")
    # the controller is read through its public configuration (as BatchSDPPIDPlus builds itself)
    # and its GainSchedule; the starting state comes from pidplus.runtime.initial_state
    from pidplus.runtime import SIGNAL_MAX, SDPPIDPlus, initial_state

    if not isinstance(c, SDPPIDPlus):
        raise Unsupported(f"the controller {type(c).__name__} is not an SDPPIDPlus")
    p = c.schedule
    if getattr(p, "nv", ()):
        raise Unsupported("measured inputs (feedforward) are not compiled")
    if c.law != "state":
        raise Unsupported("the incremental law (Eq. 36) runs on the numpy path")
    if c.on_nonfinite != "hold":
        raise Unsupported("on_nonfinite='raise' runs on the numpy path")
    if not c.auto:
        raise Unsupported("manual mode runs on the numpy path")
    if getattr(c, "reference_tau", None) is not None:
        raise Unsupported("the model reference (reference_tau) runs on the scalar path")
    if c.structure != "unity":
        raise Unsupported(f"structure {c.structure!r} runs on the numpy path")
    if c.y_range is not None or c.dy_max is not None:
        raise Unsupported("measurement plausibility checks (y_range, dy_max) run on the numpy path")
    if p.kind not in ("fixed", "affine"):
        raise Unsupported(f"gain kind {p.kind!r} (only fixed and affine gains are compiled)")
    m = p.nb - int(p.model.delay) + 1
    if p.kind == "affine" and p.check_each and m != 1:
        raise Unsupported("per-sample controllability checks with m >= 2 run on the numpy path")
    pspec, (ly, lu) = _plant_spec(plant, N)
    cprog = Program()
    for par in p.parameters if p.kind == "affine" else ():
        if par.expr is None or par.fn is not par.expr:
            raise Unsupported(f"controller parameter {par.name} is a Python callable")
        lower(par.expr.tree, cprog)
        cprog.end()
    ccode, ciop, cfop, cK = cprog.arrays(1)[:4]  # no per-run constants in the controller
    # history lengths: enough for every lag the parameters read and for the u-states of Eq. (8)
    mly, mlu = c.model.lags
    cly, clu = max(int(mly), 1), max(int(mlu), p.nb, 2)
    st = initial_state(p, float(c.u0), float(c.y0), False, cly, clu)
    k0 = np.asarray(st["k"], float)
    last_var, bl_min = -1, 0.0
    if p.kind == "affine":
        c0, C = np.asarray(p.c0, float), np.ascontiguousarray(p.C, float)
        where = np.flatnonzero(p.var_idx == p.n + p.nb - 1)
        if p.check_each:  # m = 1: controllable iff |b_delta| > tol * b_ref (see GainSchedule)
            if not where.size or p.b_ref is None:
                raise Unsupported("per-sample controllability checks without a varying b_delta")
            last_var, bl_min = int(where[0]), float(p.tol) * float(p.b_ref)
    else:
        c0, C = np.zeros(p.N), np.zeros((1, p.N))
    law = dict(kind=1 if p.kind == "affine" else 0, kfix=k0, c0=c0, C=C, last_var=last_var, bl_min=bl_min,
               vrows=np.flatnonzero(np.any(C != 0.0, axis=0)).astype(np.int64),
               check_m1=bool(p.kind == "affine" and p.check_each), k_max=float(p.k_max),
               smax=float(SIGNAL_MAX), n=int(p.n), nb=int(p.nb), nx=int(p.N), has_de=p.form == "pid+",
               u_min=float(c.u_min), u_max=float(c.u_max),
               du_max=math.inf if c.du_max is None else float(c.du_max))
    init = dict(Y=np.asarray(st["Y"], float), U=np.asarray(st["U"], float),
                E=np.full(p.n + 1, float(st["s0"])), ZD=np.array([float(st["z"]), 0.0]), K=k0, ly=ly, lu=lu)
    return KernelPlan(N=N, plant=pspec, ctrl=(ccode, ciop, cfop, cK), law=law, init=init)


# ---------------------------------------------------------------------------------------------
# the driver
# ---------------------------------------------------------------------------------------------
def _segments(r: NDArray[np.float64], disturbance_start: int | None, changes: list[int]) -> tuple:
    """Build the per-sample segment tables for the in-loop metrics.

    The segments are as sim._simulation.metrics splits r at the setpoint changes ``changes``.
    """
    T = r.size
    seg_c = np.full(T, -1, np.int64)
    seg_start = np.zeros(T, np.bool_)
    os_on = np.zeros(T, np.bool_)
    os_last = np.zeros(T, np.bool_)
    step_k = np.zeros(T)
    for c, end in zip(changes, changes[1:] + [T], strict=True):
        end_s = end
        if disturbance_start is not None and c < disturbance_start < end:
            end_s = disturbance_start
        seg_c[c:end] = c
        seg_start[c] = True
        os_on[c:end_s] = True
        os_last[end_s - 1] = True
        step_k[c:end] = r[c] - r[c - 1]
    return seg_c, seg_start, os_on, os_last, step_k


def finish_metrics(
    ACC: NDArray[np.float64], T: int, dt: float, u_limits: tuple[float, float] | None
) -> dict[str, Any]:
    """Return the dict of :func:`pidplus.sim._simulation.metrics` from the in-loop accumulators (NACC, N)."""
    finite = ACC[A_FINITE] != 0.0
    n_set = ACC[A_NSET]
    with np.errstate(all="ignore"):
        out: dict[str, Any] = {
            "iae": ACC[A_IAE] * dt,
            "ise": ACC[A_ISE] * dt,
            "tv_u": ACC[A_TV].copy(),
            "overshoot_pct": ACC[A_OV].copy(),
            "settling_time": ACC[A_ST].copy(),
            "inside_band_pct": ACC[A_NINB] / T * 100.0,
            "inside_band_settled_pct": np.where(n_set > 0, ACC[A_NINBSET] / np.maximum(n_set, 1) * 100.0,
                                                0.0),
        }
        if u_limits is not None:
            out["saturated_pct"] = ACC[A_NSAT] / T * 100.0
    for k in out:
        out[k] = np.where(finite, out[k], np.nan)
    out["diverged"] = (~finite).astype(float)
    return out


def default_workers() -> int:
    """Threads for the kernel's blocks: ``PIDPLUS_THREADS`` if set, else the CPUs this process may use."""
    env = os.environ.get("PIDPLUS_THREADS", "").strip()
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            raise UsageError(f"PIDPLUS_THREADS={env!r} is not a whole number; set e.g. 1 or 4") from None
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not on Linux
        return max(1, os.cpu_count() or 1)


#: batches of at least this many loop-samples run the kernel specialised to the plan's structure
#: (:mod:`pidplus.sim._kernel_src`): its first compilation for a new structure takes a few seconds
#: (then numba's disk cache), which the generic kernel's speed repays from about here
SPECIALISE_MIN_STEPS = 1_000_000


def use_specialised(steps: int) -> bool:
    """Whether a batch of ``steps`` loop-samples runs the specialised kernel.

    ``PIDPLUS_KERNEL``: ``auto`` (default: from :data:`SPECIALISE_MIN_STEPS` steps on),
    ``generic`` (always :func:`_block`) or ``specialised`` (always).
    """
    mode = os.environ.get("PIDPLUS_KERNEL", "").strip().lower() or "auto"
    if mode == "auto":
        return steps >= SPECIALISE_MIN_STEPS
    if mode in ("generic", "specialised"):
        return mode == "specialised"
    # a UsageError (a ValueError too): the CLI exits with the usage code 2, as for a wrong option
    raise UsageError(f"PIDPLUS_KERNEL={mode!r} is not a kernel choice; set auto, generic or specialised")


def run(
    kp: KernelPlan,
    r: NDArray[np.float64],
    y0: float,
    u0: float,
    d_out: NDArray[np.float64] | None,
    d_in: NDArray[np.float64] | None,
    noise_std: float,
    seed: int | None,
    *,
    traced: bool,
    keep: NDArray[np.int64],
    stride: int,
    metrics: bool,
    band: float,
    settle: float,
    dt: float,
    u_limits: tuple[float, float] | None,
    disturbance_start: int | None,
    mask: NDArray[np.bool_] | None,
    block: int | None = None,
    yext: NDArray[np.float64] | None = None,
    changes: list[int] | None = None,
    workers: int | None = None,
    specialised: bool | None = None,
) -> dict[str, Any]:
    """Run the kernel over all loops in blocks of runs, on up to ``workers`` threads.

    The noise of run i is row i of ``default_rng(seed).standard_normal((N, T))`` (drawn block by
    block: the same numbers).  ``workers`` defaults to :func:`default_workers`; the results do not
    depend on it.  ``specialised`` chooses the kernel written for this plan's structure
    (:mod:`pidplus.sim._kernel_src`, bit-identical results) over the generic :func:`_block`;
    default :func:`use_specialised`.
    """
    N, T = kp.N, r.size
    (pcode, piop, pfop, pK, pckind, pcval, pcslot, a_lags, b_lags, has_off, order) = kp.plant
    ccode, ciop, cfop, cK = kp.ctrl
    L = kp.law
    ini = kp.init
    ly, lu = ini["ly"], ini["lu"]
    # loops run in blocks of R runs side by side: the state, noise and accumulator arrays of a
    # block are (rows, R), O(1) memory beyond the outputs; the noise of run i is row i of
    # standard_normal((N, T)), drawn block by block
    nw = max(1, int(workers) if workers is not None else default_workers())
    if block is not None:
        R = int(block)
    else:  # ~16 KB rows; with threads, at least two blocks per thread (balance)
        R = min(max(256, (1 << 21) // max(T, 1)), 1024)
        if nw > 1:
            R = min(R, max(128, -(-N // (2 * nw))))
    R = max(1, min(R, N))

    def col(v: NDArray[np.float64], nr: int) -> NDArray[np.float64]:
        return np.repeat(np.asarray(v, float).reshape(-1, 1), nr, axis=1)

    CNT = np.zeros((3, N), np.int32)  # counter-major: each counter's runs contiguous (SIMD)
    dout = np.zeros((T, 1)) if d_out is None else np.ascontiguousarray(d_out, float).reshape(T, -1)
    din = np.zeros((T, 1)) if d_in is None else np.ascontiguousarray(d_in, float).reshape(T, -1)
    e0 = np.empty((0, 0))
    noisy = bool(noise_std)
    gen = None
    if specialised is None:
        specialised = use_specialised(N * T)
    if specialised:
        from pidplus.sim import _kernel_src  # one direction only: _kernel_src reads _kernel_ops

        src = _kernel_src.source(kp, traced=traced, metrics=metrics, noisy=noisy, replay=yext is not None,
                                 envelope=bool(keep.size), dcol=dout.shape[1] > 1, icol=din.shape[1] > 1)
        gen = _kernel_src.compiled(src)
    # traces: (T, N) for _block (a sample's runs side by side), run-major (N, T) for the specialised
    # kernel (one run's samples together), returned as (T, N) views
    shape = (N, T) if gen is not None else (T, N)
    ytr = np.empty(shape) if traced else e0
    utr = np.empty(shape) if traced else e0
    ymtr = np.empty(shape) if traced and noisy else e0
    if not np.array_equal(keep, np.arange(keep.size)):
        raise ValueError("keep must be the first runs, np.arange(m)")
    Te = (T + stride - 1) // stride
    yenv = np.empty((Te, keep.size)) if keep.size else e0
    uenv = np.empty((Te, keep.size)) if keep.size else e0
    if metrics:
        if changes is None:
            raise ValueError("metrics=True needs the setpoint changes")
        seg = _segments(r, disturbance_start, list(changes))
        res: dict[str, Any] = {}
    else:
        seg = (np.full(T, -1, np.int64), *(np.zeros(T, np.bool_) for _ in range(3)), np.zeros(T))
    mk = np.zeros(T, np.bool_) if mask is None else np.asarray(mask, np.bool_)
    lo, hi = u_limits if u_limits is not None else (-math.inf, math.inf)
    span = max(hi - lo, 1e-300) if math.isfinite(hi - lo) else 1.0
    sat_lo, sat_hi = lo + 1e-9 * span, hi - 1e-9 * span
    rng = np.random.default_rng(seed) if noisy else None
    r = np.ascontiguousarray(r, float)
    yx = e0 if yext is None else yext
    starts = tuple(np.asarray(ini[key], float) for key in ("Y", "U", "E", "ZD", "K"))  # per-run start state

    def one(r0: int, drawn: NDArray[np.float64]) -> None:
        r1 = min(N, r0 + R)
        nr = r1 - r0
        ACC = np.zeros((nr, NACC if metrics else 0))  # run-major: one run's accumulators together
        if metrics:
            ACC[:, A_FINITE] = 1.0
            ACC[:, A_MASKOK] = 1.0
        if gen is not None:
            gen(r0, r1, r, dout, din, drawn, float(noise_std), pfop, pK, pcval, cfop, L["kfix"], L["c0"],
                L["C"], L["bl_min"], L["k_max"], L["smax"], L["u_min"], L["u_max"], L["du_max"], float(y0),
                float(u0), *starts, CNT, ytr, utr, ymtr, ACC, *seg, mk, float(band), float(settle), float(dt),
                sat_lo, sat_hi, int(keep.size), int(stride), yenv, uenv, yx)
        else:
            _one_block(r0, r1, nr, drawn, ACC)
        if metrics:  # finish this block's figures into the (N,) outputs
            acc = ACC.T
            fig = finish_metrics(acc, T, dt, u_limits)
            fig["max_abs_y"] = np.where(acc[A_FINITE] != 0.0, acc[A_MAXABS], np.nan)
            fig["mask_in_band"] = acc[A_MASKOK] != 0.0
            for key, val in fig.items():
                res[key][r0:r1] = val

    def _one_block(r0: int, r1: int, nr: int, drawn: NDArray[np.float64], ACC: NDArray[np.float64]) -> None:
        noise = np.ascontiguousarray(drawn.T) if drawn.size else e0  # (T, R): in the worker thread
        PY, PU = np.full((ly + 1, nr), float(y0)), np.full((lu + 1, nr), float(u0))
        CY, CU, CE, ZD, KR = (col(ini[key], nr) for key in ("Y", "U", "E", "ZD", "K"))
        _block(r0, r1, r, dout, din, noise, float(noise_std),
               pcode, piop, pfop, pK, pckind, pcval, pcslot, a_lags, b_lags, has_off, order,
               ccode, ciop, cfop, cK, L["kind"], L["kfix"], L["c0"], L["C"], L["vrows"], L["last_var"],
               L["bl_min"], L["check_m1"], L["k_max"], L["smax"], L["n"], L["nb"], L["nx"], L["has_de"],
               L["u_min"], L["u_max"], L["du_max"],
               PY, PU, CY, CU, CE, ZD, KR, CNT,
               traced, ytr, utr, ymtr,
               metrics, ACC, *seg, mk, float(band), float(settle), float(dt), sat_lo, sat_hi,
               int(keep.size), int(stride), yenv, uenv, yx)

    if metrics:  # the (N,) outputs, typed from a one-run finish
        with np.errstate(all="ignore"):
            typed = finish_metrics(np.zeros((NACC, 1)), T, dt, u_limits)
        for key, val in typed.items():
            res[key] = np.empty(N, dtype=val.dtype)
        res["max_abs_y"] = np.empty(N)
        res["mask_in_band"] = np.empty(N, dtype=np.bool_)
    # The blocks are independent and _block releases the GIL: they run on up to `workers` threads.
    # The noise is drawn here, block by block in order (the same numbers whatever the threads),
    # and at most `workers` blocks are in flight, so the memory stays O(block).
    nw = min(nw, (N + R - 1) // R)

    def draw(r0: int) -> NDArray[np.float64]:
        nr = min(N, r0 + R) - r0
        return rng.standard_normal((nr, T)) if rng is not None else e0

    if nw == 1:
        for r0 in range(0, N, R):
            one(r0, draw(r0))
    else:
        with ThreadPoolExecutor(max_workers=nw) as pool:
            pending: list[Future[None]] = []
            for r0 in range(0, N, R):
                if len(pending) >= nw:
                    pending.pop(0).result()
                pending.append(pool.submit(one, r0, draw(r0)))
            for fut in pending:
                fut.result()
    out: dict[str, Any] = {"counters": CNT.T}  # (N, 3)
    if traced:
        if gen is not None:
            ytr, utr, ymtr = ytr.T, utr.T, ymtr.T
        out.update(y=ytr, u=utr, ym=ymtr if noisy else ytr)
    if keep.size:
        out.update(y_env=yenv, u_env=uenv)
    if metrics:
        out["max_abs_y"] = res.pop("max_abs_y")
        out["mask_in_band"] = res.pop("mask_in_band")
        out["metrics"] = res
    return out


def replay(controller: Any, r: ArrayLike, y: ArrayLike) -> NDArray[np.float64]:
    """Run the kernel's controller alone on recorded measurements ``y`` (T, N) (NaN allowed): u (T, N).

    The same law and guard as in :func:`run`; for checks against :class:`BatchSDPPIDPlus`.
    """
    Y = np.ascontiguousarray(y, dtype=float)
    if Y.ndim != 2:
        raise ValueError(f"y must have shape (T, N), got {Y.shape}")
    T, N = Y.shape
    r = np.broadcast_to(np.asarray(r, float), (T,)).copy()
    model = controller.model
    kp, why = plan(model, controller, N)
    if kp is None:
        raise ValueError(f"the compiled kernel cannot run this controller: {why}")
    out = run(kp, r, 0.0, 0.0, None, None, 0.0, None, traced=True, keep=np.zeros(0, np.int64), stride=1,
              metrics=False, band=0.05, settle=0.02, dt=1.0, u_limits=None, disturbance_start=None, mask=None,
              yext=Y)
    return out["u"]
