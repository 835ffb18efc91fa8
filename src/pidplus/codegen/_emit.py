"""Expression trees -> target code (C99 double/float, IEC 61131-3 Structured Text).

Written against the tuple format of ``Expr._tree`` (``docs/architecture.md``, PREAMBLE):
``("num", v)``, ``("y", lag)``, ``("u", lag)``, ``("neg", x)``, ``("bin", op, L, R)`` with op in
``+ - * / **``, ``("call", name, (args...))``.  The walk is iterative (an explicit stack), so a
deeply nested expression cannot exhaust the Python stack.  This is a private emitter until the shared
``pidplus.model.expr.emit`` helper lands; the lead switches the generators to it at merge.

Constant folding mirrors :func:`pidplus.model.expr._compile`: every signal-free subtree is folded
*in Python* (numpy float64 semantics, exactly what the Python controller evaluates) and emitted as
an exact literal, so the target never folds with a different libm or rounding.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

__all__ = ["emit", "fold_constants", "Dialect", "C_DOUBLE", "C_FLOAT", "ST_LREAL", "ST_REAL"]

_FUNCS = ("sqrt", "exp", "log", "abs", "tanh", "min", "max", "clip")


def _tree_of(expr: object) -> tuple:
    tree = getattr(expr, "tree", None)
    if tree is None:
        tree = getattr(expr, "_tree", None)
    if not isinstance(tree, tuple):
        raise TypeError(f"expected a pidplus Expr (with a tuple tree), got {type(expr).__name__}")
    return tree


def _fold_num(kind: str, op: str | None, vals: list[float]) -> float:
    """One folding step with the numpy float64 semantics of ``expr._fold`` / ``_ARRAY_FUNCS``."""
    v = [np.float64(x) for x in vals]
    with np.errstate(all="ignore"):
        if kind == "neg":
            return float(-v[0])
        if kind == "bin":
            a, b = v
            return float({"+": np.add, "-": np.subtract, "*": np.multiply, "/": np.divide,
                          "**": np.power}[op](a, b))
        f = {"sqrt": np.sqrt, "exp": np.exp, "log": np.log, "abs": np.abs, "tanh": np.tanh}
        if op in f:
            return float(f[op](v[0]))
        if op == "min":
            r = v[0]
            for x in v[1:]:
                r = np.minimum(r, x)
            return float(r)
        if op == "max":
            r = v[0]
            for x in v[1:]:
                r = np.maximum(r, x)
            return float(r)
        if op == "clip":
            return float(np.minimum(np.maximum(v[0], v[1]), v[2]))
    raise ValueError(f"unknown expression node {kind} {op}")


def fold_constants(tree: tuple) -> tuple:
    """The tree with every signal-free subtree replaced by ``("num", value)`` (iterative)."""
    # post-order: stack of (node, visited); results on a value stack
    out: list[tuple] = []
    stack: list[tuple[tuple, bool]] = [(tree, False)]
    while stack:
        node, seen = stack.pop()
        kind = node[0]
        if kind in ("num", "y", "u"):
            out.append(node if kind != "num" else ("num", float(node[1])))
            continue
        kids = [node[1]] if kind == "neg" else [node[2], node[3]] if kind == "bin" else list(node[2])
        if not seen:
            stack.append((node, True))
            for kid in reversed(kids):
                stack.append((kid, False))
            continue
        args = out[len(out) - len(kids):]
        del out[len(out) - len(kids):]
        if all(a[0] == "num" for a in args):
            op = None if kind == "neg" else node[1]
            out.append(("num", _fold_num(kind, op, [a[1] for a in args])))
        elif kind == "neg":
            out.append(("neg", args[0]))
        elif kind == "bin":
            out.append(("bin", node[1], args[0], args[1]))
        else:
            if node[1] not in _FUNCS:
                raise ValueError(f"function {node[1]!r} is not in the expression whitelist")
            out.append(("call", node[1], tuple(args)))
    (result,) = out
    return result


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
    is ``min(max(x, lo), hi)``, NaN-propagating like the Python evaluator.
    """
    tree = expr if isinstance(expr, tuple) else _tree_of(expr)
    tree = fold_constants(tree)
    out: list[str] = []
    stack: list[tuple[tuple, bool]] = [(tree, False)]
    while stack:
        node, seen = stack.pop()
        kind = node[0]
        if kind == "num":
            out.append(dialect.literal(node[1]))
            continue
        if kind in ("y", "u"):
            out.append(dialect.signal(kind, int(node[1])))
            continue
        kids = [node[1]] if kind == "neg" else [node[2], node[3]] if kind == "bin" else list(node[2])
        if not seen:
            stack.append((node, True))
            for kid in reversed(kids):
                stack.append((kid, False))
            continue
        args = out[len(out) - len(kids):]
        del out[len(out) - len(kids):]
        if kind == "neg":
            out.append(dialect.neg.format(args[0]))
        elif kind == "bin":
            op = node[1]
            if op == "**":
                out.append(f"{dialect.power}({args[0]}, {args[1]})")
            else:
                out.append(f"({args[0]} {op} {args[1]})")
        else:
            name = node[1]
            if name in ("min", "max"):
                f = dialect.funcs[name]
                acc = args[0]
                for a in args[1:]:
                    acc = f"{f}({acc}, {a})"
                out.append(acc)
            elif name == "clip":
                out.append(f"{dialect.funcs['min']}({dialect.funcs['max']}({args[0]}, {args[1]}), {args[2]})")
            else:
                out.append(f"{dialect.funcs[name]}({args[0]})")
    (text,) = out
    return text
