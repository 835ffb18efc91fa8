"""Expression trees -> target code (C99 double/float, IEC 61131-3 Structured Text).

The shared emitter :func:`pidplus.model.expr.emit` (``docs/expressions.md``) writes the text; this
module only supplies each target's spelling (:class:`Dialect`) and the constant folding.

Constant folding mirrors the Python evaluator: every maximal signal-free subtree is folded *in
Python* with :func:`pidplus.model.expr.compile_tree` (numpy float64 semantics, exactly what the
controller evaluates) and emitted as an exact literal (C99 hexadecimal floating constants), so the
target never folds with a different libm or rounding.  Both passes are iterative
(:func:`pidplus.model.expr.walk`), so a deeply nested expression cannot exhaust the Python stack.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from pidplus.model.expr import FUNCTIONS, compile_tree, expand_powi, walk
from pidplus.model.expr import emit as emit_tree

__all__ = ["emit", "fold_constants", "Dialect", "C_DOUBLE", "C_FLOAT", "ST_LREAL", "ST_REAL"]

Tree = tuple[Any, ...]


def _tree_of(expr: object) -> Tree:
    tree = getattr(expr, "tree", None)
    if not isinstance(tree, tuple):
        raise TypeError(f"expected a pidplus Expr (with a tuple tree), got {type(expr).__name__}")
    return tree


def _value(node: Tree) -> Tree:
    """Evaluate a signal-free subtree into one literal, like the Python controller does (numpy)."""
    if node[0] == "num":
        return ("num", float(node[1]))
    with np.errstate(all="ignore"):
        return ("num", float(compile_tree(node)(None, None)))


def fold_constants(tree: Tree) -> Tree:
    """Return the tree with every maximal signal-free subtree replaced by ``("num", value)``."""
    # post-order over the original tree; each entry: (original node, rebuilt node or None if
    # the subtree is signal-free -- folded only when its parent is not, i.e. once per subtree)
    out: list[tuple[Tree, Tree | None]] = []
    for node in walk(tree):
        kind = node[0]
        if kind == "num":
            out.append((node, None))
            continue
        if kind in ("y", "u"):
            out.append((node, node))
            continue
        nk = 1 if kind == "neg" else 2 if kind == "bin" else len(node[2])
        kids = out[len(out) - nk:]
        del out[len(out) - nk:]
        if all(r is None for _, r in kids):
            out.append((node, None))
            continue
        if kind == "call" and node[1] not in FUNCTIONS:  # walk() validates; kept for clarity
            raise ValueError(f"function {node[1]!r} is not in the expression whitelist")
        args = [_value(o) if r is None else r for o, r in kids]
        if kind == "neg":
            out.append((node, ("neg", args[0])))
        elif kind == "bin":
            out.append((node, ("bin", node[1], args[0], args[1])))
        else:
            out.append((node, ("call", node[1], tuple(args))))
    ((orig, rebuilt),) = out
    return _value(orig) if rebuilt is None else rebuilt


class Dialect:
    """How one target spells literals, signals, operators and the whitelist functions."""

    def __init__(self, literal: Callable[[float], str], signal: Callable[[str, int], str],
                 funcs: dict[str, str], power: str, neg: str = "(-{0})") -> None:
        self.literal, self.signal, self.funcs, self.power, self.neg = literal, signal, funcs, power, neg


def _c_literal(suffix: str) -> Callable[[float], str]:
    def lit(v: float) -> str:
        if math.isnan(v):
            return "((real_t)NAN)"
        if math.isinf(v):
            return "((real_t)HUGE_VAL)" if v > 0 else "(-(real_t)HUGE_VAL)"
        # exact: a C99 hexadecimal floating constant (the float variant rounds it once, to nearest)
        s = float(v).hex()
        return f"({s}{suffix})" if v < 0 else f"{s}{suffix}"
    return lit


def _st_literal(v: float) -> str:
    if math.isnan(v) or math.isinf(v):
        raise ValueError(f"the expression folds to {v}: Structured Text has no non-finite literal")
    s = f"{float(v):.17E}"
    return f"({s})" if v < 0 else s


_C_FUNCS = {"sqrt": "sqrt", "exp": "exp", "log": "log", "abs": "fabs", "tanh": "tanh",
            "min": "PP_MIN2", "max": "PP_MAX2"}


def _c_dialect(suffix: str, fsuffix: str, prefix: str) -> Dialect:
    funcs = {k: (v + fsuffix if k in ("sqrt", "exp", "log", "abs", "tanh") else f"{prefix}{k}2")
             for k, v in _C_FUNCS.items()}
    return Dialect(_c_literal(suffix), lambda sig, lag: f"s->{sig.upper()}[{lag}]", funcs,
                   power="pow" + fsuffix)


def C_DOUBLE(prefix: str) -> Dialect:
    return _c_dialect("", "", prefix)


def C_FLOAT(prefix: str) -> Dialect:
    return _c_dialect("f", "f", prefix)


_ST_FUNCS = {"sqrt": "SQRT", "exp": "EXP", "log": "LN", "abs": "ABS", "tanh": "PP_TANH",
             "min": "PP_MIN2", "max": "PP_MAX2"}


def _st_dialect() -> Dialect:
    return Dialect(_st_literal, lambda sig, lag: f"{sig.upper()}H[{lag}]", dict(_ST_FUNCS),
                   power="EXPT")


ST_LREAL = _st_dialect
ST_REAL = _st_dialect


def emit(expr: object, dialect: Dialect) -> str:
    """Target-code text of an expression (an :class:`~pidplus.model.expr.Expr` or its tuple tree).

    Signals ``y[k-i]``, ``u[k-j]`` become the dialect's history reads (``Y[i]``, ``U[j]`` in the
    controller's layout at chi_(k+1)); ``min``/``max`` reduce left to right and ``clip(x, lo, hi)``
    is ``min(max(x, lo), hi)``, NaN-propagating like the Python evaluator; integer powers (the
    rule of :func:`pidplus.model.expr.powi`) are written as their products, other powers as the
    dialect's pow.  Every operation is bracketed by the callbacks, so the target's own precedence
    never matters.
    """
    tree = expr if isinstance(expr, tuple) else _tree_of(expr)
    funcs = dialect.funcs

    def binop(op: str, a: str, b: str) -> str:
        return f"{dialect.power}({a}, {b})" if op == "**" else f"({a} {op} {b})"

    def call(name: str, args: list[str]) -> str:
        if name in ("min", "max"):
            acc = args[0]
            for a in args[1:]:
                acc = f"{funcs[name]}({acc}, {a})"
            return acc
        if name == "clip":
            return f"{funcs['min']}({funcs['max']}({args[0]}, {args[1]}), {args[2]})"
        return f"{funcs[name]}({args[0]})"

    return emit_tree(
        expand_powi(fold_constants(tree)),  # integer powers: the products of the Python evaluators
        num=lambda v: dialect.literal(float(v)),
        var=lambda sig, lag: dialect.signal(sig, int(lag)),
        neg=dialect.neg.format,
        binop=binop,
        call=call,
    )
