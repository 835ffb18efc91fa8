"""Whitelist parser and compiler for state-dependent parameter expressions.

An SDP (Eqs. 1-4 of the paper) is a function of lagged input and output samples, for example the
bitumen-tank parameter of Eq. (37)::

    a1 = "1e-5*y[k-3]**2 - 0.00135*y[k-3] - 0.995"

or the reeling-machine parameter of Eq. (42)::

    a1 = "0.0675*u[k-3] - 0.0564*u[k-2] + 0.2836"

:func:`parse` turns such a string into an :class:`Expr`.  The text is tokenised and parsed by a
small recursive-descent parser that accepts *only* the grammar below; nothing is ever passed to
``eval``, ``exec`` or ``compile``.  The tree is compiled once into nested closures, so evaluating
an expression costs about a microsecond on Python floats.

Grammar
-------
::

    expr    := term (('+' | '-') term)*
    term    := unary (('*' | '/') unary)*
    unary   := ('+' | '-') unary | power
    power   := atom ['**' unary]               # right-associative, binds tighter than unary
    atom    := NUMBER | signal | call | '(' expr ')'
    signal  := ('y' | 'u') '[' 'k' ['-' INTEGER] ']'
    call    := FUNC '(' expr (',' expr)* ')'
    NUMBER  := 12 | 1.5 | .5 | 5. | 1e-5 | 2.5E+3
    FUNC    := sqrt | exp | log | abs | tanh      (one argument)
             | min | max                         (two or more arguments, elementwise)
             | clip                              (clip(x, lo, hi))

The precedence is Python's: ``-2**2 == -4`` and ``2**-1 == 0.5``.  ``y[k]`` (lag 0) is accepted by
the parser; :class:`pidplus.model._model.SDPModel` rejects it for model parameters.  Anything else (other
names, attributes, ``^``, comparisons, strings, keyword arguments, ``y[k+1]``, non-integer lags,
wrong numbers of arguments...) raises :class:`ExprError`, whose message names the offending token
and its (1-based) column.

Evaluation convention
---------------------
``expr(Y, U)`` follows the signal-history convention of ``docs/architecture.md``: ``Y[i]`` is
y_{k-i} and ``U[j]`` is u_{k-j}.  ``Y`` and ``U`` may be sequences of floats (the result is a
``float``) or numpy arrays whose first axis is the lag; with arrays of shape ``(L, N)`` the result
is an array of shape ``(N,)`` (one value per run).  Domain errors follow IEEE/numpy semantics in
both modes: ``log(0) == -inf``, ``sqrt(-1)`` is ``nan`` (numpy emits its usual RuntimeWarning),
``(-8)**(1/3)`` is ``nan`` (never a complex number).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from functools import reduce
from typing import Any

import numpy as np

__all__ = ["Expr", "ExprError", "parse", "FUNCTIONS"]

#: Allowed function names -> (minimum, maximum) number of arguments (``None`` = unbounded).
FUNCTIONS: dict[str, tuple[int, int | None]] = {
    "sqrt": (1, 1),
    "exp": (1, 1),
    "log": (1, 1),
    "abs": (1, 1),
    "tanh": (1, 1),
    "min": (2, None),
    "max": (2, None),
    "clip": (3, 3),
}

_SIGNALS = ("y", "u")


class ExprError(ValueError):
    """An expression could not be parsed, or uses something outside the whitelist.

    Attributes
    ----------
    text : str
        The whole expression.
    token : str or None
        The offending token.
    column : int or None
        1-based column of the offending token in ``text``.
    """

    def __init__(
        self,
        message: str,
        text: str = "",
        token: str | None = None,
        column: int | None = None,
        hint: str | None = None,
    ) -> None:
        self.text = text
        self.token = token
        self.column = column
        self.reason = message
        self.hint = hint
        if column is not None:
            message = f'{message} at column {column} in "{text}"'
        elif text:
            message = f'{message} in "{text}"'
        if hint:
            message = f"{message}; {hint}"
        super().__init__(message)


# --------------------------------------------------------------------------------------------
# Tokenizer
# --------------------------------------------------------------------------------------------

_NUMBER = re.compile(r"(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_NAME = re.compile(r"[A-Za-z_][A-Za-z_0-9]*")
_JUNK_AFTER_NUMBER = re.compile(r"[A-Za-z_0-9.]+")
# Multi-character operators are listed first so that they win over their prefixes.
_OPERATORS = ("**", "//", "==", "!=", "<=", ">=", "+", "-", "*", "/", "(", ")", "[", "]", ",")
_BAD_CHARS = {
    "^": "'^' is not allowed",
    "%": "the modulo operator '%' is not allowed",
    "&": "bitwise operator '&' is not allowed",
    "|": "bitwise operator '|' is not allowed",
    "~": "bitwise operator '~' is not allowed",
    "@": "matrix-multiplication operator '@' is not allowed",
    "<": "comparison '<' is not allowed",
    ">": "comparison '>' is not allowed",
    "=": "'=' is not allowed (no assignments or keyword arguments)",
    "!": "'!' is not allowed",
    ".": "'.' is not allowed here (attribute access is not allowed)",
    "'": "string literals are not allowed",
    '"': "string literals are not allowed",
    ":": "':' is not allowed (no lambdas, slices or annotations)",
    ";": "';' is not allowed",
    "{": "'{' is not allowed",
    "}": "'}' is not allowed",
    "#": "comments are not allowed",
    "\\": "'\\' is not allowed",
}


class _Tok:
    __slots__ = ("kind", "text", "col")

    def __init__(self, kind: str, text: str, col: int) -> None:
        self.kind = kind  # "num", "name", "op", "end"
        self.text = text
        self.col = col  # 1-based

    def __repr__(self) -> str:  # pragma: no cover - debugging aid
        return f"_Tok({self.kind!r}, {self.text!r}, {self.col})"


def _tokenize(text: str) -> list[_Tok]:
    """Split ``text`` into tokens.

    Characters outside the grammar become ``"bad"`` tokens (their reason is looked up when the
    parser reaches them) so that errors are reported left to right.
    """
    toks: list[_Tok] = []
    i, n = 0, len(text)
    while i < n:
        c = text[i]
        if c.isspace():
            i += 1
            continue
        col = i + 1
        if c.isdigit() or (c == "." and i + 1 < n and text[i + 1].isdigit()):
            m = _NUMBER.match(text, i)
            assert m is not None
            j = m.end()
            junk = _JUNK_AFTER_NUMBER.match(text, j)
            if junk is not None:
                toks.append(_Tok("badnum", text[i : junk.end()], col))
                i = junk.end()
            else:
                toks.append(_Tok("num", m.group(), col))
                i = j
            continue
        if c.isascii() and (c.isalpha() or c == "_"):
            m = _NAME.match(text, i)
            assert m is not None
            toks.append(_Tok("name", m.group(), col))
            i = m.end()
            continue
        for op in _OPERATORS:
            if text.startswith(op, i):
                toks.append(_Tok("op", op, col))
                i += len(op)
                break
        else:
            toks.append(_Tok("bad", c, col))
            i += 1
    toks.append(_Tok("end", "", n + 1))
    return toks


# --------------------------------------------------------------------------------------------
# Parser -> tuple tree
#   ("num", value) | ("y", lag) | ("u", lag) | ("neg", node)
#   | ("bin", op, left, right)  op in + - * / **  | ("call", name, (args...))
# --------------------------------------------------------------------------------------------

_BAD_OPERATOR_REASON = {
    "//": "floor division '//' is not allowed; use '/'",
    "==": "comparison '==' is not allowed",
    "!=": "comparison '!=' is not allowed",
    "<=": "comparison '<=' is not allowed",
    ">=": "comparison '>=' is not allowed",
}


class _Parser:
    def __init__(self, text: str) -> None:
        self.text = text
        self.toks = _tokenize(text)
        self.pos = 0

    # helpers -----------------------------------------------------------------------------
    @property
    def tok(self) -> _Tok:
        return self.toks[self.pos]

    def advance(self) -> _Tok:
        t = self.toks[self.pos]
        self.pos += 1
        return t

    def error(self, reason: str, tok: _Tok, hint: str | None = None) -> ExprError:
        return ExprError(reason, self.text, tok.text, tok.col, hint)

    def unexpected(self, tok: _Tok, expected: str | None = None) -> ExprError:
        if tok.kind == "end":
            reason = "unexpected end of expression"
            if expected:
                reason += f" (expected {expected})"
            return ExprError(reason, self.text, "", tok.col)
        if tok.kind == "bad":
            hint = "use '**' for powers, e.g. y[k-1]**2" if tok.text == "^" else None
            return self.error(_BAD_CHARS.get(tok.text, f"unexpected character {tok.text!r}"), tok, hint)
        if tok.kind == "badnum":
            return self.error(f"malformed number {tok.text!r}", tok)
        if tok.text in _BAD_OPERATOR_REASON:
            return self.error(_BAD_OPERATOR_REASON[tok.text], tok)
        reason = f"unexpected {tok.text!r}"
        if expected:
            reason += f" (expected {expected})"
        return self.error(reason, tok)

    def expect(self, text: str, what: str | None = None) -> _Tok:
        t = self.tok
        if t.kind == "op" and t.text == text:
            return self.advance()
        raise self.unexpected(t, what or repr(text))

    # grammar -----------------------------------------------------------------------------
    def parse(self) -> tuple:
        if self.tok.kind == "end":
            raise ExprError("empty expression", self.text)
        node = self.expr()
        t = self.tok
        if t.kind != "end":
            if t.text == ")":
                raise self.error("unmatched ')'", t)
            raise self.unexpected(t, "an operator or the end of the expression")
        return node

    def expr(self) -> tuple:
        node = self.term()
        while self.tok.kind == "op" and self.tok.text in ("+", "-"):
            op = self.advance().text
            node = ("bin", op, node, self.term())
        return node

    def term(self) -> tuple:
        node = self.unary()
        while self.tok.kind == "op" and self.tok.text in ("*", "/"):
            op = self.advance().text
            node = ("bin", op, node, self.unary())
        return node

    def unary(self) -> tuple:
        t = self.tok
        if t.kind == "op" and t.text in ("+", "-"):
            self.advance()
            operand = self.unary()
            return ("neg", operand) if t.text == "-" else operand
        return self.power()

    def power(self) -> tuple:
        base = self.atom()
        if self.tok.kind == "op" and self.tok.text == "**":
            self.advance()
            return ("bin", "**", base, self.unary())
        return base

    def atom(self) -> tuple:
        t = self.tok
        if t.kind == "num":
            self.advance()
            value = float(t.text)
            if not math.isfinite(value):
                raise self.error(f"number {t.text!r} is not finite", t)
            return ("num", value)
        if t.kind == "op" and t.text == "(":
            self.advance()
            if self.tok.kind == "op" and self.tok.text == ")":
                raise self.error("empty parentheses '()'", self.tok)
            node = self.expr()
            if not (self.tok.kind == "op" and self.tok.text == ")"):
                if self.tok.kind == "end":
                    raise self.error("unclosed '('", t)
                raise self.unexpected(self.tok, "')'")
            self.advance()
            return node
        if t.kind == "name":
            return self.name()
        raise self.unexpected(t, "a number, y[k-i], u[k-j], a function call or '('")

    def name(self) -> tuple:
        t = self.advance()
        name = t.text
        nxt = self.tok
        if name not in _SIGNALS and name not in FUNCTIONS and name != "k":
            raise self.error(
                f"unknown name {name!r}",
                t,
                f"allowed are y[k-i], u[k-j], numbers and the functions {', '.join(FUNCTIONS)}",
            )
        if nxt.kind == "bad":
            raise self.unexpected(nxt)
        if name in _SIGNALS:
            if not (nxt.kind == "op" and nxt.text == "["):
                if nxt.kind == "op" and nxt.text == "(":
                    raise self.error(f"{name!r} is a signal, not a function", t)
                raise self.error(
                    f"signal {name!r} must be indexed with a lag, e.g. {name}[k-1]", t
                )
            return self.lag(name)
        if name in FUNCTIONS:
            if not (nxt.kind == "op" and nxt.text == "("):
                raise self.error(f"function {name!r} must be called, e.g. {name}(...)", t)
            return self.call(t)
        raise self.error("'k' may only appear inside a lag subscript such as y[k-1]", t)

    def lag(self, signal: str) -> tuple:
        self.advance()  # '['
        t = self.tok
        if not (t.kind == "name" and t.text == "k"):
            if t.kind == "num":
                raise self.error(
                    f"absolute index {signal}[{t.text}] is not allowed; "
                    f"use a lag relative to k, e.g. {signal}[k-{t.text}]",
                    t,
                )
            raise self.unexpected(t, f"'k' in the lag subscript, e.g. {signal}[k-1]")
        self.advance()
        t = self.tok
        lag = 0
        if t.kind == "op" and t.text == "-":
            self.advance()
            num = self.tok
            if num.kind != "num":
                raise self.unexpected(num, "an integer lag, e.g. k-1")
            if not num.text.isdigit():
                raise self.error(f"non-integer lag {num.text!r}", num)
            lag = int(num.text)
            self.advance()
        elif t.kind == "op" and t.text == "+":
            raise self.error(
                f"future sample {signal}[k+...] is not allowed (lags must be k-i with i >= 0)",
                t,
            )
        t = self.tok
        if not (t.kind == "op" and t.text == "]"):
            if t.kind == "op" and t.text in ("+", "-", "*", "/", "**"):
                raise self.error(
                    f"lag subscripts must be k-i with an integer literal i; {t.text!r} "
                    "is not allowed",
                    t,
                )
            raise self.unexpected(t, "']'")
        self.advance()
        return (signal, lag)

    def call(self, name_tok: _Tok) -> tuple:
        name = name_tok.text
        open_tok = self.advance()  # '('
        args: list[tuple] = []
        if self.tok.kind == "op" and self.tok.text == ")":
            self.advance()
        else:
            while True:
                if self.tok.kind == "name" and self.toks[self.pos + 1].text == "=":
                    raise self.error(
                        f"keyword argument {self.tok.text + '='!r} is not allowed", self.tok
                    )
                args.append(self.expr())
                t = self.tok
                if t.kind == "op" and t.text == ",":
                    self.advance()
                    continue
                if t.kind == "op" and t.text == ")":
                    self.advance()
                    break
                if t.kind == "end":
                    raise self.error(f"unclosed '(' of {name}(", open_tok)
                raise self.unexpected(t, "',' or ')'")
        lo, hi = FUNCTIONS[name]
        k = len(args)
        if k < lo or (hi is not None and k > hi):
            if hi is None:
                need = f"at least {lo} arguments"
            elif lo == hi:
                need = f"exactly {lo} argument{'s' if lo != 1 else ''}"
            else:  # pragma: no cover - no such function yet
                need = f"{lo} to {hi} arguments"
            raise ExprError(
                f"function {name!r} takes {need}, got {k}", self.text, name, name_tok.col
            )
        return ("call", name, tuple(args))


# --------------------------------------------------------------------------------------------
# Compiler: tuple tree -> closures.  Two closure trees are built from one tree: a scalar one
# (math functions, Python floats) and an array one (numpy ufuncs).  Arithmetic is shared.
# --------------------------------------------------------------------------------------------

Fn = Callable[[Any, Any], Any]


def _smin2(a: float, b: float) -> float:
    # NaN-propagating like numpy.minimum
    if a <= b:
        return a
    if b < a:
        return b
    return math.nan


def _smax2(a: float, b: float) -> float:
    if a >= b:
        return a
    if b > a:
        return b
    return math.nan


def _smin(*args: float) -> float:
    return reduce(_smin2, args)


def _smax(*args: float) -> float:
    return reduce(_smax2, args)


def _sclip(x: float, lo: float, hi: float) -> float:
    return _smin2(_smax2(x, lo), hi)


def _amin(*args: Any) -> Any:
    return reduce(np.minimum, args)


def _amax(*args: Any) -> Any:
    return reduce(np.maximum, args)


def _aclip(x: Any, lo: Any, hi: Any) -> Any:
    return np.minimum(np.maximum(x, lo), hi)


_SCALAR_FUNCS: dict[str, Callable[..., Any]] = {
    "sqrt": math.sqrt,
    "exp": math.exp,
    "log": math.log,
    "abs": abs,
    "tanh": math.tanh,
    "min": _smin,
    "max": _smax,
    "clip": _sclip,
}
_ARRAY_FUNCS: dict[str, Callable[..., Any]] = {
    "sqrt": np.sqrt,
    "exp": np.exp,
    "log": np.log,
    "abs": np.abs,
    "tanh": np.tanh,
    "min": _amin,
    "max": _amax,
    "clip": _aclip,
}

# compiled item: ("c", value) constant | ("y", lag) | ("u", lag) | ("f", closure)


def _fn(item: tuple) -> Fn:
    kind, v = item
    if kind == "c":
        return lambda Y, U: v
    if kind == "y":
        return lambda Y, U: Y[v]
    if kind == "u":
        return lambda Y, U: U[v]
    return v


def _binary(op: str, L: tuple, R: tuple, scalar: bool) -> Fn:  # noqa: C901 - a dispatch table
    lk, lv = L
    rk, rv = R
    if op == "**":
        integral = rk == "c" and float(rv).is_integer()
        if integral:
            # x ** integer never produces a complex number; use the fast operator
            if lk == "y":
                return lambda Y, U: Y[lv] ** rv
            if lk == "u":
                return lambda Y, U: U[lv] ** rv
            f = _fn(L)
            return lambda Y, U: f(Y, U) ** rv
        f, g = _fn(L), _fn(R)
        if scalar:
            pw = math.pow  # raises ValueError instead of returning a complex number
            return lambda Y, U: pw(f(Y, U), g(Y, U))
        return lambda Y, U: f(Y, U) ** g(Y, U)

    # + - * / : specialise the common shapes (constant (x) leaf, leaf (x) constant)
    if lk == "c" and rk in ("y", "u"):
        c, i = lv, rv
        if rk == "y":
            if op == "*":
                return lambda Y, U: c * Y[i]
            if op == "+":
                return lambda Y, U: c + Y[i]
            if op == "-":
                return lambda Y, U: c - Y[i]
            return lambda Y, U: c / Y[i]
        if op == "*":
            return lambda Y, U: c * U[i]
        if op == "+":
            return lambda Y, U: c + U[i]
        if op == "-":
            return lambda Y, U: c - U[i]
        return lambda Y, U: c / U[i]
    if rk == "c" and lk in ("y", "u"):
        i, c = lv, rv
        if lk == "y":
            if op == "*":
                return lambda Y, U: Y[i] * c
            if op == "+":
                return lambda Y, U: Y[i] + c
            if op == "-":
                return lambda Y, U: Y[i] - c
            return lambda Y, U: Y[i] / c
        if op == "*":
            return lambda Y, U: U[i] * c
        if op == "+":
            return lambda Y, U: U[i] + c
        if op == "-":
            return lambda Y, U: U[i] - c
        return lambda Y, U: U[i] / c
    if lk == "c":
        c, g = lv, _fn(R)
        if op == "*":
            return lambda Y, U: c * g(Y, U)
        if op == "+":
            return lambda Y, U: c + g(Y, U)
        if op == "-":
            return lambda Y, U: c - g(Y, U)
        return lambda Y, U: c / g(Y, U)
    if rk == "c":
        f, c = _fn(L), rv
        if op == "*":
            return lambda Y, U: f(Y, U) * c
        if op == "+":
            return lambda Y, U: f(Y, U) + c
        if op == "-":
            return lambda Y, U: f(Y, U) - c
        return lambda Y, U: f(Y, U) / c
    f, g = _fn(L), _fn(R)
    if op == "*":
        return lambda Y, U: f(Y, U) * g(Y, U)
    if op == "+":
        return lambda Y, U: f(Y, U) + g(Y, U)
    if op == "-":
        return lambda Y, U: f(Y, U) - g(Y, U)
    return lambda Y, U: f(Y, U) / g(Y, U)


def _fold(fn: Fn) -> float:
    """Evaluate a signal-free closure with IEEE semantics (inf/nan instead of exceptions)."""
    with np.errstate(all="ignore"):
        return float(fn(None, None))


def _compile(node: tuple, scalar: bool) -> tuple:
    kind = node[0]
    if kind == "num":
        return ("c", node[1])
    if kind in ("y", "u"):
        return (kind, node[1])
    if kind == "neg":
        inner = _compile(node[1], scalar)
        if inner[0] == "c":
            return ("c", -inner[1])
        if inner[0] == "y":
            i = inner[1]
            return ("f", lambda Y, U: -Y[i])
        if inner[0] == "u":
            i = inner[1]
            return ("f", lambda Y, U: -U[i])
        f = inner[1]
        return ("f", lambda Y, U: -f(Y, U))
    if kind == "bin":
        op = node[1]
        L = _compile(node[2], scalar)
        R = _compile(node[3], scalar)
        if L[0] == "c" and R[0] == "c":
            lc, rc = ("c", np.float64(L[1])), ("c", np.float64(R[1]))
            return ("c", _fold(_binary(op, lc, rc, scalar=False)))
        return ("f", _binary(op, L, R, scalar))
    if kind == "call":
        name = node[1]
        items = [_compile(a, scalar) for a in node[2]]
        if all(it[0] == "c" for it in items):
            vals = [np.float64(it[1]) for it in items]
            with np.errstate(all="ignore"):
                return ("c", float(_ARRAY_FUNCS[name](*vals)))
        func = (_SCALAR_FUNCS if scalar else _ARRAY_FUNCS)[name]
        fns = [_fn(it) for it in items]
        if len(fns) == 1:
            (f,) = fns
            if items[0][0] == "y":
                i = items[0][1]
                return ("f", lambda Y, U: func(Y[i]))
            if items[0][0] == "u":
                i = items[0][1]
                return ("f", lambda Y, U: func(U[i]))
            return ("f", lambda Y, U: func(f(Y, U)))
        if len(fns) == 2:
            f, g = fns
            return ("f", lambda Y, U: func(f(Y, U), g(Y, U)))
        return ("f", lambda Y, U: func(*[h(Y, U) for h in fns]))
    raise AssertionError(f"unknown node {node!r}")  # pragma: no cover


def _collect(node: tuple, ys: set[int], us: set[int]) -> None:
    kind = node[0]
    if kind == "y":
        ys.add(node[1])
    elif kind == "u":
        us.add(node[1])
    elif kind == "neg":
        _collect(node[1], ys, us)
    elif kind == "bin":
        _collect(node[2], ys, us)
        _collect(node[3], ys, us)
    elif kind == "call":
        for a in node[2]:
            _collect(a, ys, us)


# --------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------

_ndarray = np.ndarray
_SCALAR_FAILURES = (TypeError, ValueError, OverflowError, ZeroDivisionError)


class Expr:
    """A compiled state-dependent parameter expression (see :func:`parse`).

    Attributes
    ----------
    text : str
        The source text.
    y_lags, u_lags : tuple of int
        Sorted distinct lags i of ``y[k-i]`` and j of ``u[k-j]`` referenced.
    constant : bool
        True when no signal is referenced (the expression is a number).
    value : float or None
        The value of a constant expression, else None.

    Notes
    -----
    ``expr(Y, U)`` evaluates with ``Y[i] = y_{k-i}``, ``U[j] = u_{k-j}`` (``docs/architecture.md``).
    Sequences of numbers give a ``float``; numpy arrays of shape ``(L, N)`` (first axis = lag)
    give an array of shape ``(N,)``; 1-D numpy arrays give a ``float``.
    Expressions pickle by their text.
    """

    __slots__ = ("text", "y_lags", "u_lags", "constant", "value", "_scalar", "_array", "_tree")

    def __init__(self, text: str, tree: tuple) -> None:
        ys: set[int] = set()
        us: set[int] = set()
        _collect(tree, ys, us)
        self.text = text
        self._tree = tree
        self.y_lags: tuple[int, ...] = tuple(sorted(ys))
        self.u_lags: tuple[int, ...] = tuple(sorted(us))
        self.constant: bool = not ys and not us
        s = _compile(tree, scalar=True)
        a = _compile(tree, scalar=False)
        self.value: float | None = float(s[1]) if s[0] == "c" else None
        self._scalar: Fn = _fn(s)
        self._array: Fn = _fn(a)

    @property
    def scalar(self) -> Fn:
        """The compiled float-only evaluator ``f(Y, U)``, without dispatch or error translation.

        For hot loops on Python floats (the controller's step); it may raise ``ValueError``,
        ``ZeroDivisionError`` or ``OverflowError`` where ``__call__`` would return inf/nan.
        """
        return self._scalar

    @property
    def array(self) -> Fn:
        """The compiled numpy evaluator ``f(Y, U)`` for (L, N) arrays, without dispatch or shape
        handling (a signal-free part may come back as a scalar; broadcast it yourself)."""
        return self._array

    def __call__(self, Y: Any, U: Any) -> Any:
        """Evaluate at one sample (or N runs) from the lag-indexed histories ``Y``, ``U``."""
        if type(Y) is _ndarray or type(U) is _ndarray:
            return self._eval_array(Y, U)
        try:
            return self._scalar(Y, U)
        except IndexError:
            raise self._index_error(Y, U) from None
        except _SCALAR_FAILURES:
            # math domain error, overflow, 1/0, or sequences holding arrays: numpy semantics
            return self._eval_array(Y, U)

    def _eval_array(self, Y: Any, U: Any) -> Any:
        Ya = None if Y is None else np.asarray(Y, dtype=float)
        Ua = None if U is None else np.asarray(U, dtype=float)
        try:
            out = self._array(Ya, Ua)
        except (IndexError, TypeError):
            raise self._index_error(Y, U) from None
        shape: tuple[int, ...] = ()
        for arr in (Ya, Ua):
            if arr is not None and arr.ndim > 1:
                shape = arr.shape[1:]
                break
        if shape == ():
            return float(out)
        out = np.asarray(out, dtype=float)
        if out.shape != shape:
            out = np.broadcast_to(out, shape).copy()
        return out

    def _index_error(self, Y: Any, U: Any) -> IndexError:
        def _len(s: Any) -> str:
            try:
                return str(len(s))
            except TypeError:
                return "no"

        need_y = self.y_lags[-1] + 1 if self.y_lags else 0
        need_u = self.u_lags[-1] + 1 if self.u_lags else 0
        return IndexError(
            f"expression {self.text!r} needs Y[0..{need_y - 1}] and U[0..{need_u - 1}] "
            f"(Y[i] = y_(k-i)); got {_len(Y)} y and {_len(U)} u samples"
        )

    def __repr__(self) -> str:
        return f"Expr({self.text!r})"

    def __str__(self) -> str:
        return self.text

    def __eq__(self, other: object) -> bool:
        if isinstance(other, Expr):
            return self._tree == other._tree
        return NotImplemented

    def __hash__(self) -> int:
        return hash(self._tree)

    def __reduce__(self) -> tuple:
        return (parse, (self.text,))


def parse(text: str) -> Expr:
    """Parse and compile a parameter expression.

    Parameters
    ----------
    text : str
        An expression in the whitelist grammar of this module, e.g.
        ``"1e-5*y[k-3]**2 - 0.00135*y[k-3] - 0.995"`` (Eq. 37 of the paper) or
        ``"0.0675*u[k-3] - 0.0564*u[k-2] + 0.2836"`` (Eq. 42).

    Returns
    -------
    Expr
        The compiled expression, callable as ``expr(Y, U)``.

    Raises
    ------
    ExprError
        If the text is not in the grammar; the message names the token and its 1-based column.
    TypeError
        If ``text`` is not a string.
    """
    if isinstance(text, Expr):
        return text
    if not isinstance(text, str):
        raise TypeError(f"expression must be a string, got {type(text).__name__}")
    tree = _Parser(text).parse()
    return Expr(text, tree)
