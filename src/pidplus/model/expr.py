"""Whitelist parser and compiler for state-dependent parameter expressions.

An SDP (Eqs. 1-4 of the paper) is a function of lagged input and output samples, for example the
bitumen-tank parameter of Eq. (37)::

    a1 = "1e-5*y[k-3]**2 - 0.00135*y[k-3] - 0.995"

or the reeling-machine parameter of Eq. (42)::

    a1 = "0.0675*u[k-3] - 0.0564*u[k-2] + 0.2836"

:func:`parse` turns such a string into an :class:`Expr`.  The text is tokenised and parsed by a
small recursive-descent parser that accepts *only* the grammar below; nothing is ever passed to
``eval``, ``exec`` or ``compile``.  The tree is compiled once into closures, so evaluating an
expression costs a fraction of a microsecond on Python floats.  This module is the one
interpreter of the language: other layers (Monte Carlo, code generation) use its public tree
operations (:func:`walk`, :func:`literals`, :func:`substitute_literals`, :func:`to_text`,
:func:`emit`, :func:`compile_tree`); ``docs/expressions.md`` is the user-facing reference.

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
    NUMBER  := 12 | 1.5 | .5 | 5. | 1e-5 | 2.5E+3   (ASCII digits only)
    FUNC    := sqrt | exp | log | abs | tanh      (one argument)
             | min | max                         (two or more arguments, elementwise)
             | clip                              (clip(x, lo, hi))

The precedence is Python's: ``-2**2 == -4`` and ``2**-1 == 0.5``.  ``y[k]`` (lag 0) is accepted by
the parser; :class:`pidplus.model._model.SDPModel` rejects it for model parameters.  Anything else (other
names, attributes, ``^``, comparisons, strings, keyword arguments, ``y[k+1]``, non-integer lags,
wrong numbers of arguments, any non-ASCII character such as a Bengali digit or a superscript...)
raises :class:`ExprError`, whose message names the offending token and its (1-based) column.

Limits
------
Parsing is a total function: every string either gives an :class:`Expr` or raises
:class:`ExprError` (never another exception), in time linear in its length.  The bounds are

* :data:`MAX_LENGTH` characters of text,
* :data:`MAX_DEPTH` nesting levels (each parenthesis, function call, sign and ``**`` is one),
* :data:`MAX_TERMS` operands (numbers and signal samples),
* :data:`MAX_LAG` samples for a lag ``y[k-i]`` (also the bound of model delays and histories).

Long sums and products are compiled into n-ary closures, so an expression that parses evaluates
with a Python stack depth bounded by a small multiple of :data:`MAX_DEPTH`, whatever its length.

Evaluation convention
---------------------
``expr(Y, U)`` follows the signal-history convention of ``docs/architecture.md``: ``Y[i]`` is
y_{k-i} and ``U[j]`` is u_{k-j}.  ``Y`` and ``U`` may be sequences of floats (the result is a
``float``) or numpy arrays whose first axis is the lag; with arrays of shape ``(L, N)`` the result
is an array of shape ``(N,)`` (one value per run).  Domain errors follow IEEE/numpy semantics in
both modes: ``log(0) == -inf``, ``sqrt(-1)`` is ``nan`` (numpy emits its usual RuntimeWarning),
``(-8)**(1/3)`` is ``nan`` (never a complex number).

Tree format
-----------
:attr:`Expr.tree` is a nested tuple (a contract for code generators; it does not change)::

    ("num", value) | ("y", lag) | ("u", lag) | ("neg", x)
    | ("bin", op, left, right)      op in + - * / **
    | ("call", name, (arg, ...))    name in FUNCTIONS

Sums and products are left-deep (``a - b + c`` is ``("bin", "+", ("bin", "-", a, b), c)``), so a
long sum is a deep tuple: walk trees with the iterative functions of this module, not with
recursion.
"""

from __future__ import annotations

import math
import re
import unicodedata
from collections.abc import Callable, Iterator, Sequence
from functools import reduce
from typing import Any

import numpy as np

from pidplus.errors import ModelError

__all__ = [
    "FUNCTIONS",
    "MAX_DEPTH",
    "MAX_LAG",
    "MAX_LENGTH",
    "MAX_TERMS",
    "POWI_MAX",
    "PRECEDENCE",
    "Expr",
    "ExprError",
    "compile_tree",
    "constant_term",
    "emit",
    "expand_powi",
    "has_signal",
    "literals",
    "parse",
    "powi",
    "powi_exponent",
    "substitute_literals",
    "terms",
    "to_text",
    "walk",
]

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

#: Longest expression text accepted by :func:`parse` (characters).
MAX_LENGTH = 50_000
#: Deepest nesting accepted: each '(', function call, unary sign and '**' is one level.
MAX_DEPTH = 32
#: Most operands (numbers and y/u samples) in one expression.
MAX_TERMS = 5_000
#: Largest lag i of ``y[k-i]``/``u[k-j]`` (samples); :class:`~pidplus.model.SDPModel` bounds its
#: delay, orders and ``lags`` by the same number before allocating any history.
MAX_LAG = 10_000

#: Binding strength used by :func:`emit` (``group=``) and :func:`to_text`: Python's precedence.
PRECEDENCE: dict[str, int] = {"+": 1, "-": 1, "*": 2, "/": 2, "neg": 3, "**": 4, "atom": 5}

_SIGNALS = ("y", "u")


def _clip(token: str) -> str:
    """Quote a token for a message, cutting long ones (a message stays one short line)."""
    return token if len(token) <= 24 else token[:20] + "..."


def _excerpt(text: str, column: int | None) -> str:
    """Return the text, or about 60 characters around ``column`` of a long one (messages stay one line)."""
    if len(text) <= 80:
        return text
    c = (column or 1) - 1
    lo, hi = max(0, c - 30), min(len(text), c + 30)
    return ("..." if lo else "") + text[lo:hi] + ("..." if hi < len(text) else "")


class ExprError(ModelError):
    """An expression could not be parsed, or uses something outside the whitelist.

    A :class:`pidplus.errors.ModelError` (hence a ``ValueError``).

    Attributes
    ----------
    text : str
        The whole expression.
    token : str or None
        The offending token.
    column : int or None
        1-based column of the offending token in ``text``.
    reason, hint : str or None
        The cause, and the suggested fix, as put in the message.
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
        shown = _excerpt(text, column).replace("\n", " ").replace("\r", " ")
        if column is not None:
            message = f'{message} at column {column} in "{shown}"'
        elif text:
            message = f'{message} in "{shown}"'
        if hint:
            message = f"{message}; {hint}"
        super().__init__(message)


# --------------------------------------------------------------------------------------------
# Tokenizer
# --------------------------------------------------------------------------------------------

# One scanner for all tokens (linear in the text).  ASCII only: [0-9] rather than \d, which
# would also match Bengali or Arabic-Indic digits; parse() rejects non-ASCII text before this.
_TOKEN = re.compile(
    r"""(?P<space>[ \t\n\r\f\v]+)
      | (?P<num>(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?)(?P<junk>[A-Za-z_0-9.]+)?
      | (?P<name>[A-Za-z_][A-Za-z_0-9]*)
      | (?P<op>\*\*|//|==|!=|<=|>=|[-+*/()\[\],])
      | (?P<bad>.)""",
    re.ASCII | re.VERBOSE | re.DOTALL,
)
_NON_ASCII = re.compile(r"[^\x00-\x7f]")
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
    append = toks.append
    for m in _TOKEN.finditer(text):
        kind = m.lastgroup
        if kind == "space":
            continue
        if kind == "num" and m.group("junk") is not None:
            kind = "badnum"
        append(_Tok(kind, m.group(), m.start() + 1))  # type: ignore[arg-type]
    n = len(text)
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
        self.depth = 0  # current nesting (parentheses, calls, signs, powers)
        self.terms = 0  # operands (numbers and signal samples) so far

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
            return self.error(f"malformed number {_clip(tok.text)!r}", tok)
        if tok.text in _BAD_OPERATOR_REASON:
            return self.error(_BAD_OPERATOR_REASON[tok.text], tok)
        reason = f"unexpected {_clip(tok.text)!r}"
        if expected:
            reason += f" (expected {expected})"
        return self.error(reason, tok)

    def enter(self, tok: _Tok) -> None:
        """One nesting level deeper; bounded so that the recursive descent stays shallow."""
        self.depth += 1
        if self.depth > MAX_DEPTH:
            raise self.error(
                f"nesting deeper than MAX_DEPTH = {MAX_DEPTH} levels (parentheses, function calls, "
                "signs and powers)",
                tok,
                "split the expression or remove redundant parentheses",
            )

    def operand(self, tok: _Tok) -> None:
        self.terms += 1
        if self.terms > MAX_TERMS:
            raise self.error(
                f"more than MAX_TERMS = {MAX_TERMS} operands (numbers and signal samples)", tok,
                "simplify the expression",
            )

    def expect(self, text: str, what: str | None = None) -> _Tok:
        t = self.tok
        if t.kind == "op" and t.text == text:
            return self.advance()
        raise self.unexpected(t, what or repr(text))

    # grammar -----------------------------------------------------------------------------
    def parse(self) -> tuple[Any, ...]:
        if self.tok.kind == "end":
            raise ExprError("empty expression", self.text, "", 1, "write a number or y[k-i], u[k-j]")
        node = self.expr()
        t = self.tok
        if t.kind != "end":
            if t.text == ")":
                raise self.error("unmatched ')'", t)
            raise self.unexpected(t, "an operator or the end of the expression")
        return node

    def expr(self) -> tuple[Any, ...]:
        node = self.term()
        while self.tok.kind == "op" and self.tok.text in ("+", "-"):
            op = self.advance().text
            node = ("bin", op, node, self.term())
        return node

    def term(self) -> tuple[Any, ...]:
        node = self.unary()
        while self.tok.kind == "op" and self.tok.text in ("*", "/"):
            op = self.advance().text
            node = ("bin", op, node, self.unary())
        return node

    def unary(self) -> tuple[Any, ...]:
        t = self.tok
        if t.kind == "op" and t.text in ("+", "-"):
            self.advance()
            self.enter(t)
            operand = self.unary()
            self.depth -= 1
            return ("neg", operand) if t.text == "-" else operand
        return self.power()

    def power(self) -> tuple[Any, ...]:
        base = self.atom()
        if self.tok.kind == "op" and self.tok.text == "**":
            self.enter(self.advance())
            exponent = self.unary()
            self.depth -= 1
            return ("bin", "**", base, exponent)
        return base

    def atom(self) -> tuple[Any, ...]:
        t = self.tok
        if t.kind == "num":
            self.advance()
            self.operand(t)
            value = float(t.text)
            if not math.isfinite(value):
                raise self.error(f"number {_clip(t.text)!r} is not finite", t)
            return ("num", value)
        if t.kind == "op" and t.text == "(":
            self.advance()
            if self.tok.kind == "op" and self.tok.text == ")":
                raise self.error("empty parentheses '()'", self.tok)
            self.enter(t)
            node = self.expr()
            self.depth -= 1
            if not (self.tok.kind == "op" and self.tok.text == ")"):
                if self.tok.kind == "end":
                    raise self.error("unclosed '('", t)
                raise self.unexpected(self.tok, "')'")
            self.advance()
            return node
        if t.kind == "name":
            return self.name()
        raise self.unexpected(t, "a number, y[k-i], u[k-j], a function call or '('")

    def name(self) -> tuple[Any, ...]:
        t = self.advance()
        name = t.text
        nxt = self.tok
        if name not in _SIGNALS and name not in FUNCTIONS and name != "k":
            raise self.error(
                f"unknown name {_clip(name)!r}",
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
            self.operand(t)
            return self.lag(name)
        if name in FUNCTIONS:
            if not (nxt.kind == "op" and nxt.text == "("):
                raise self.error(f"function {name!r} must be called, e.g. {name}(...)", t)
            self.enter(t)
            node = self.call(t)
            self.depth -= 1
            return node
        raise self.error("'k' may only appear inside a lag subscript such as y[k-1]", t)

    def lag(self, signal: str) -> tuple[Any, ...]:
        self.advance()  # '['
        t = self.tok
        if not (t.kind == "name" and t.text == "k"):
            if t.kind == "num":
                raise self.error(
                    f"absolute index {signal}[{_clip(t.text)}] is not allowed; "
                    f"use a lag relative to k, e.g. {signal}[k-{_clip(t.text)}]",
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
                raise self.error(f"non-integer lag {_clip(num.text)!r}", num)
            # compare the digits before int(): a 5000-digit lag must not reach int() (Python's
            # int-string limit) nor anything that allocates a history of that length
            digits = num.text.lstrip("0") or "0"
            if len(digits) > len(str(MAX_LAG)) or int(digits) > MAX_LAG:
                raise self.error(
                    f"lag {_clip(num.text)} is larger than MAX_LAG = {MAX_LAG} samples",
                    num,
                    "SDP models use short histories; use a lag of at most MAX_LAG",
                )
            lag = int(digits)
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

    def call(self, name_tok: _Tok) -> tuple[Any, ...]:
        name = name_tok.text
        open_tok = self.advance()  # '('
        args: list[tuple[Any, ...]] = []
        if self.tok.kind == "op" and self.tok.text == ")":
            self.advance()
        else:
            while True:
                if self.tok.kind == "name" and self.toks[self.pos + 1].text == "=":
                    raise self.error(
                        f"keyword argument {_clip(self.tok.text) + '='!r} is not allowed", self.tok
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
# Tree primitives (iterative: a 2 000-term sum is a 2 000-deep tuple)
# --------------------------------------------------------------------------------------------

_LEAVES = ("num", "y", "u")
#: a parse tree (the format of the module docstring)
Tree = tuple[Any, ...]
_Item = tuple[Any, ...]  # a compiled item


def _kids(node: Any) -> tuple[Any, ...]:
    """Return the sub-trees of ``node`` in text order; ExprError for something that is not a node."""
    try:
        kind = node[0]
        if kind in _LEAVES:
            if len(node) == 2:
                return ()
        elif kind == "neg":
            if len(node) == 2:
                return (node[1],)
        elif kind == "bin":
            if len(node) == 4 and node[1] in ("+", "-", "*", "/", "**"):
                return (node[2], node[3])
        elif kind == "call":
            if len(node) == 3 and node[1] in FUNCTIONS and isinstance(node[2], tuple):
                return node[2]
    except (TypeError, IndexError, KeyError):
        pass
    text = repr(node) if not isinstance(node, tuple) else f"{node[:2]!r}..."
    raise ExprError(f"not an expression tree node: {text[:80]}")


def walk(tree: Tree) -> Iterator[Tree]:
    """Yield every node of ``tree`` in post-order (children left to right, then the node).

    Iterative, so trees of any depth are fine.  The leaves come in text order, hence
    ``[n for n in walk(t) if n[0] == "num"]`` lists the literals as they are written.

    Parameters
    ----------
    tree : tuple
        A tree in the format of :attr:`Expr.tree`.

    Yields
    ------
    tuple
        The nodes.

    Raises
    ------
    ExprError
        If a node is not in the tree format.
    """
    stack: list[tuple[Tree, bool]] = [(tree, False)]
    pop, push = stack.pop, stack.append
    while stack:
        node, expanded = pop()
        if expanded:
            yield node
            continue
        kids = _kids(node)
        if not kids:
            yield node
            continue
        push((node, True))
        for kid in reversed(kids):
            push((kid, False))


def _rebuild(tree: Tree, leaf: Callable[[Tree], Tree]) -> Tree:
    """Copy ``tree`` with every leaf replaced by ``leaf(node)``, built iteratively."""
    out: list[Tree] = []
    for node in walk(tree):
        kind = node[0]
        if kind in _LEAVES:
            out.append(leaf(node))
        elif kind == "neg":
            out[-1] = ("neg", out[-1])
        elif kind == "bin":
            right = out.pop()
            out[-1] = ("bin", node[1], out[-1], right)
        else:
            n = len(node[2])
            args = tuple(out[len(out) - n :])
            del out[len(out) - n :]
            out.append(("call", node[1], args))
    return out[0]


def literals(tree: Tree) -> list[Any]:
    """Return the numeric literals of ``tree`` in text (left-to-right) order.

    ``literals(parse("1e-5*y[k-3]**2 - 0.00135*y[k-3] - 0.995").tree)`` is
    ``[1e-05, 2.0, 0.00135, 0.995]`` (the exponent is a literal too).  Signs are operators, not
    part of a literal.
    """
    return [node[1] for node in walk(tree) if node[0] == "num"]


def substitute_literals(tree: Tree, values: Sequence[Any]) -> Tree:
    """``tree`` with its i-th literal (the order of :func:`literals`) replaced by ``values[i]``.

    Parameters
    ----------
    tree : tuple
        A tree in the format of :attr:`Expr.tree`.
    values : sequence
        One value per literal: floats, or numpy arrays of shape (N,) (one value per run) for
        evaluation with :func:`compile_tree` in array mode.

    Returns
    -------
    tuple
        The new tree (same shape; the input is not modified).

    Raises
    ------
    ValueError
        If ``len(values)`` differs from the number of literals.
    """
    vals = list(values)
    n = sum(1 for node in walk(tree) if node[0] == "num")
    if len(vals) != n:
        raise ValueError(f"the tree has {n} literal(s) but {len(vals)} value(s) were given")
    it = iter(vals)
    return _rebuild(tree, lambda node: ("num", next(it)) if node[0] == "num" else node)


#: most nodes :func:`expand_powi` writes (a nested power multiplies its base's copies)
MAX_EXPANDED = 4 * MAX_TERMS


def expand_powi(tree: Tree) -> Tree:
    """``tree`` with every ``x**n`` under the integer-power rule written as its products.

    The rule (see :func:`powi`): a constant integer exponent n (a literal; fold the constants
    first) with ``|n| <= POWI_MAX`` is ``((x*x)*x)...`` left to right, ``1.0 / (...)`` for n < 0,
    ``1.0`` for n = 0.  For the code generators: a target that evaluates the tree as written
    (no reassociation, no contraction) then computes exactly what the Python evaluators compute.
    The base is repeated (a common subexpression for a C compiler).  Other powers stay ``**``.

    >>> expand_powi(parse("2*y[k-1]**3").tree)
    ('bin', '*', ('num', 2.0), ('bin', '*', ('bin', '*', ('y', 1), ('y', 1)), ('y', 1)))

    Raises
    ------
    ExprError
        If the expansion would exceed :data:`MAX_EXPANDED` nodes (deeply nested powers).
    """
    out: list[tuple[Tree, int]] = []  # (rebuilt node, its number of nodes)
    for node in walk(tree):
        kind = node[0]
        if kind in _LEAVES:
            out.append((node, 1))
            continue
        nk = 1 if kind == "neg" else 2 if kind == "bin" else len(node[2])
        kids = out[len(out) - nk:]
        del out[len(out) - nk:]
        size = 1 + sum(k[1] for k in kids)
        if kind == "neg":
            rebuilt: Tree = ("neg", kids[0][0])
        elif kind == "call":
            rebuilt = ("call", node[1], tuple(k[0] for k in kids))
        else:
            (base, nb), (ex, _) = kids
            n = powi_exponent(ex[1]) if node[1] == "**" and ex[0] == "num" else None
            if n is None:
                rebuilt = ("bin", node[1], base, ex)
            elif n == 0:
                rebuilt, size = ("num", 1.0), 1
            else:
                rebuilt, size = base, nb
                for _ in range(abs(n) - 1):
                    rebuilt, size = ("bin", "*", rebuilt, base), size + nb + 1
                if n < 0:
                    rebuilt, size = ("bin", "/", ("num", 1.0), rebuilt), size + 2
        if size > MAX_EXPANDED:
            raise ExprError(
                f"the integer powers of this expression expand to more than {MAX_EXPANDED} operations "
                "(nested powers); write the power as a product or lower its nesting"
            )
        out.append((rebuilt, size))
    return out[0][0]


def has_signal(tree: Tree) -> bool:
    """Tell whether ``tree`` references ``y[k-i]`` or ``u[k-j]``."""
    return any(node[0] in _SIGNALS for node in walk(tree))


def terms(tree: Tree) -> list[tuple[float, Tree]]:
    """Return the top-level additive terms of ``tree`` as ``(sign, node)`` pairs in text order.

    ``+``, ``-`` and unary minus at the top are flattened: ``a - (b - c)`` gives
    ``[(1, a), (-1, b), (1, c)]``, and ``tree`` equals the signed sum of the terms.
    """
    out: list[tuple[float, Tree]] = []
    stack: list[tuple[Tree, float]] = [(tree, 1.0)]
    while stack:
        node, sign = stack.pop()
        if node[0] == "bin" and node[1] in ("+", "-"):
            stack.append((node[3], sign if node[1] == "+" else -sign))
            stack.append((node[2], sign))
        elif node[0] == "neg":
            stack.append((node[1], -sign))
        else:
            out.append((sign, node))
    return out


def constant_term(tree: Tree) -> float | None:
    """Return the sum of the signal-free top-level terms of ``tree`` (None if there is none).

    ``constant_term(parse("0.0675*u[k-3] - 0.0564*u[k-2] + 0.2836").tree) == 0.2836``; the
    terms are evaluated in text order with IEEE semantics.
    """
    found = False
    total = 0.0
    for sign, node in terms(tree):
        if not has_signal(node):
            found = True
            with np.errstate(all="ignore"):
                total += sign * float(compile_tree(node)(None, None))
    return total if found else None


def _num_text(value: Any) -> str:
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"literal {v!r} cannot be written as expression text (not finite)")
    return repr(v) if math.copysign(1.0, v) > 0 else f"({v!r})"


def emit(
    tree: Tree,
    *,
    num: Callable[[Any], str],
    var: Callable[[str, int], str],
    neg: Callable[[str], str],
    binop: Callable[[str, str, str], str],
    call: Callable[[str, list[str]], str],
    group: Callable[[str], str] | None = None,
) -> str:
    """Translate ``tree`` into target-language text through callbacks (for code generators).

    The tree is visited iteratively in post-order and each node is replaced by the string its
    callback returns for the strings of its children.

    Parameters
    ----------
    tree : tuple
        A tree in the format of :attr:`Expr.tree`.
    num : callable ``num(value) -> str``
        A literal (a float; whatever :func:`substitute_literals` put there).
    var : callable ``var(signal, lag) -> str``
        A sample, ``signal`` in ``{"y", "u"}``, e.g. ``lambda s, i: f"{s.upper()}[{i}]"``.
    neg : callable ``neg(operand) -> str``
        Unary minus.
    binop : callable ``binop(op, left, right) -> str``
        ``op`` in ``+ - * / **`` (a target without ``**`` returns e.g. ``f"pow({l}, {r})"``).
    call : callable ``call(name, args) -> str``
        ``name`` in :data:`FUNCTIONS`, ``args`` the list of argument strings.
    group : callable ``group(text) -> str``, optional
        Parenthesisation.  Without it, operand strings are passed on as returned and the
        callbacks must bracket what their target needs (e.g. ``binop`` returning
        ``f"({l} {op} {r})"``).  With it (e.g. ``lambda s: f"({s})"``), an operand is wrapped
        exactly when Python's precedence (:data:`PRECEDENCE`: ``+ -`` < ``* /`` < unary ``-`` <
        ``**`` < atoms; ``**`` right-associative with an atom as base, the others
        left-associative) needs it to keep the tree's structure -- the minimal text that parses
        back to the same tree.  A target whose precedence differs (e.g. C, where ``**`` is a
        call) is still correct with ``group``, since calls bracket their arguments; a target
        where ``--x`` means something else must return ``"-(" + x + ")"`` or similar from ``neg``.

    Returns
    -------
    str
        The text of the whole tree.

    Examples
    --------
    >>> e = parse("-2*y[k-1]**2 + max(u[k-1], 0)")
    >>> emit(e.tree, num=repr, var=lambda s, i: f"{s}{i}", neg=lambda x: "-" + x,
    ...      binop=lambda op, l, r: f"{l} {op} {r}", call=lambda f, a: f"{f}({', '.join(a)})",
    ...      group=lambda s: f"({s})")
    '-2.0 * y1 ** 2.0 + max(u1, 0.0)'
    """
    atom = PRECEDENCE["atom"]
    out: list[tuple[str, int]] = []
    for node in walk(tree):
        kind = node[0]
        if kind == "num":
            out.append((num(node[1]), atom))
        elif kind in _SIGNALS:
            out.append((var(kind, node[1]), atom))
        elif kind == "neg":
            s, p = out[-1]
            if group is not None and p < PRECEDENCE["neg"]:
                s = group(s)
            out[-1] = (neg(s), PRECEDENCE["neg"])
        elif kind == "bin":
            op = node[1]
            (rs, rp), (ls, lp) = out.pop(), out[-1]
            prec = PRECEDENCE[op]
            if group is not None:
                if op == "**":
                    lneed, rneed = atom, PRECEDENCE["neg"]  # power := atom ['**' unary]
                else:
                    lneed, rneed = prec, prec + 1  # left-associative
                if lp < lneed:
                    ls = group(ls)
                if rp < rneed:
                    rs = group(rs)
            out[-1] = (binop(op, ls, rs), prec)
        else:
            n = len(node[2])
            args = [s for s, _ in out[len(out) - n :]]
            del out[len(out) - n :]
            out.append((call(node[1], args), atom))
    return out[0][0]


def to_text(tree: Tree) -> str:
    """Expression text of ``tree`` that :func:`parse` reads back.

    Minimal parentheses (Python precedence), literals written with ``repr`` (exact round trip
    of floats).  For trees from :func:`parse` the text parses to an equal tree; a negative
    literal (put there by :func:`substitute_literals`) is written ``(-0.5)``, which parses as
    ``("neg", ("num", 0.5))``: the same value.

    Raises
    ------
    ValueError
        If a literal is not a finite number (it cannot be written).
    """
    return emit(
        tree,
        num=_num_text,
        var=lambda s, i: f"{s}[k-{i}]" if i else f"{s}[k]",
        neg=lambda x: "-" + x if not x.startswith("-") else "- " + x,  # no extra nesting level
        binop=lambda op, a, b: f"{a}{op}{b}" if op == "**" else f"{a} {op} {b}",
        call=lambda f, a: f"{f}({', '.join(a)})",
        group=lambda s: f"({s})",
    )


# --------------------------------------------------------------------------------------------
# Compiler: tuple tree -> closures.  Two closure trees are built from one tree: a scalar one
# (math functions, Python floats) and an array one (numpy ufuncs).  Arithmetic is shared.
# Chains of more than _CHAIN binary + - (or * /) are compiled into one n-ary closure that folds
# left to right (bit-identical to the binary tree), so evaluation depth does not grow with the
# length of a sum.  Hand-written (not numexpr/numba): the closures must accept both Python
# floats and (L, N) arrays and cost ~0.2 us per call on floats.
# --------------------------------------------------------------------------------------------

Fn = Callable[[Any, Any], Any]

# --------------------------------------------------------------------------------------------
# The integer-power rule (one rule for every evaluator: these closures, the numpy evaluator, the
# numba kernels of pidplus.sim and the C / Structured Text / fixed-point code generators):
#
#   x**n, n a constant integer (a literal or a signal-free subexpression, folded) with
#   |n| <= POWI_MAX, is the product ((x*x)*x)*...*x of |n| factors, |n| - 1 IEEE multiplications
#   left to right; n < 0 is 1.0 / (that product); n = 0 is 1.0 (also for x = nan, as pow).
#
# Every other power (a non-integer exponent, |n| > POWI_MAX, an exponent that depends on a signal
# or is a per-run Monte Carlo literal) is pow: libm's in the scalar path, numba and C, numpy's
# power in the array path; those agree to rounding only, and no evaluator claims bit identity for
# them.  Why not pow for integers too: libm's pow and numpy's power differ in the last bit
# (846.111328125**3: ...6.4181659 vs ...6.418166), and each C library rounds pow its own way,
# while an IEEE product is the same everywhere.  Relative error of the product: <= (|n|-1) u
# (u = 2**-53), against pow's < 1 ulp; hence the bound on |n|.
# --------------------------------------------------------------------------------------------

#: largest |n| of an integer exponent computed as a product (the integer-power rule above)
POWI_MAX = 16


def powi_exponent(e: Any) -> int | None:
    """Return the integer n of a constant exponent ``e`` the integer-power rule applies to, else None.

    >>> powi_exponent(3.0), powi_exponent(-2), powi_exponent(0.5), powi_exponent(17.0)
    (3, -2, None, None)
    """
    if isinstance(e, bool) or not isinstance(e, int | float | np.floating | np.integer):
        return None
    v = float(e)
    if not v.is_integer() or abs(v) > POWI_MAX:
        return None
    return int(v)


def powi(x: Any, n: int) -> Any:
    """``x**n`` by the integer-power rule: ``((x*x)*x)...`` left to right; ``1.0/`` that for n < 0.

    ``x`` is a float, a numpy scalar or an array (elementwise, the same IEEE operations), so the
    scalar and the numpy evaluators agree bit for bit.

    >>> powi(846.111328125, 3) == 846.111328125 * 846.111328125 * 846.111328125
    True
    >>> powi(2.0, -2), powi(float("nan"), 0)
    (0.25, 1.0)
    """
    m = -n if n < 0 else n
    if m == 0:
        return 1.0
    r = x
    for _ in range(m - 1):
        r = r * x
    return 1.0 / r if n < 0 else r


_CHAIN = 2
_ADD = ("+", "-")
_MUL = ("*", "/")
#: compiled closures may nest this deep (far above what MAX_DEPTH allows parsed text to reach)
_MAX_EVAL_DEPTH = 8 * MAX_DEPTH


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
#   | ("t", (c, on_u, lag)) the scaled sample c*y[k-lag] | ("p", (on_u, lag, e)) y[k-lag]**e, e integral
#   | ("q", (c, on_u, lag, e)) c*y[k-lag]**e
#   | ("s", (g, a, on_u, i, e, minus, b, j)) g = the fused closure of a*x[k-i](**e) -/+ b*x[k-j], one
#     signal x on both sides (e None: no power); a following +/- constant fuses into it


def _fn(item: tuple[Any, ...]) -> Fn:
    kind, v = item
    if kind == "s":
        return v[0]  # type: ignore[no-any-return]
    if kind == "c":
        return lambda Y, U: v
    if kind == "y":
        return lambda Y, U: Y[v]
    if kind == "u":
        return lambda Y, U: U[v]
    if kind == "t":
        c, on_u, i = v
        if on_u:
            return lambda Y, U: c * U[i]
        return lambda Y, U: c * Y[i]
    if kind == "p":  # the integer-power rule (powi), written out for the common squares and cubes
        on_u, i, e = v
        if e == 2:
            return (lambda Y, U: U[i] * U[i]) if on_u else (lambda Y, U: Y[i] * Y[i])
        if e == 3:
            return (lambda Y, U: U[i] * U[i] * U[i]) if on_u else (lambda Y, U: Y[i] * Y[i] * Y[i])
        return (lambda Y, U: powi(U[i], e)) if on_u else (lambda Y, U: powi(Y[i], e))
    if kind == "q":
        c, on_u, i, e = v
        if e == 2:
            return (lambda Y, U: c * (U[i] * U[i])) if on_u else (lambda Y, U: c * (Y[i] * Y[i]))
        return (lambda Y, U: c * powi(U[i], e)) if on_u else (lambda Y, U: c * powi(Y[i], e))
    return v  # type: ignore[no-any-return]


def _fused_sum(minus: bool, L: tuple[Any, ...], R: tuple[Any, ...]) -> Fn | None:
    """One closure for ``L +/- R`` where a side is a scaled sample ``c*y[k-i]`` (a "t" or "q" item).

    The common SDP shapes (``a*u[k-3] - b*u[k-2] + c``, ``a*y[k-3]**2 - b*y[k-3] - c``) then cost
    one Python call per sum instead of three: hand-written fused shapes, because a closure can
    only be specialised by enumerating them (no code generation, see the module docstring), and
    this evaluation is on the controller's per-sample path (issue 11).  Same operations in the
    same order as the unfused closures (``x*c`` is ``c*x`` exactly), so the results are identical.
    """
    lk, lv = L
    rk, rv = R
    if lk == "s" and rk == "c":
        return _fused_sum3(lv, minus, rv)
    if lk == "s":
        L = ("f", lv[0])
        lk, lv = L
    if rk == "s":
        R = ("f", rv[0])
        rk, rv = R
    if lk == "q" and rk == "t" and lv[3] == 2:  # a*y[k-i]**2 +- b*y[k-j], the quadratic SDP's shape
        (a, au, i, _e), (b, bu, j) = lv, rv
        if minus:
            if au:
                if bu:
                    return lambda Y, U: a * (U[i] * U[i]) - b * U[j]
                return lambda Y, U: a * (U[i] * U[i]) - b * Y[j]
            if bu:
                return lambda Y, U: a * (Y[i] * Y[i]) - b * U[j]
            return lambda Y, U: a * (Y[i] * Y[i]) - b * Y[j]
        if au:
            if bu:
                return lambda Y, U: a * (U[i] * U[i]) + b * U[j]
            return lambda Y, U: a * (U[i] * U[i]) + b * Y[j]
        if bu:
            return lambda Y, U: a * (Y[i] * Y[i]) + b * U[j]
        return lambda Y, U: a * (Y[i] * Y[i]) + b * Y[j]
    if lk == "q":
        L = ("f", _fn(L))
        lk, lv = L
    if rk == "q":
        R = ("f", _fn(R))
        rk, rv = R
    if lk == "t" and rk == "t":
        (a, au, i), (b, bu, j) = lv, rv
        if minus:
            if au:
                return (lambda Y, U: a * U[i] - b * U[j]) if bu else (lambda Y, U: a * U[i] - b * Y[j])
            return (lambda Y, U: a * Y[i] - b * U[j]) if bu else (lambda Y, U: a * Y[i] - b * Y[j])
        if au:
            return (lambda Y, U: a * U[i] + b * U[j]) if bu else (lambda Y, U: a * U[i] + b * Y[j])
        return (lambda Y, U: a * Y[i] + b * U[j]) if bu else (lambda Y, U: a * Y[i] + b * Y[j])
    if lk == "t" and rk in ("c", "f"):
        a, au, i = lv
        if rk == "c":
            c = rv
            if minus:
                return (lambda Y, U: a * U[i] - c) if au else (lambda Y, U: a * Y[i] - c)
            return (lambda Y, U: a * U[i] + c) if au else (lambda Y, U: a * Y[i] + c)
        g = rv
        if minus:
            return (lambda Y, U: a * U[i] - g(Y, U)) if au else (lambda Y, U: a * Y[i] - g(Y, U))
        return (lambda Y, U: a * U[i] + g(Y, U)) if au else (lambda Y, U: a * Y[i] + g(Y, U))
    if rk == "t" and lk in ("c", "f"):
        b, bu, j = rv
        if lk == "c":
            c = lv
            if minus:
                return (lambda Y, U: c - b * U[j]) if bu else (lambda Y, U: c - b * Y[j])
            return (lambda Y, U: c + b * U[j]) if bu else (lambda Y, U: c + b * Y[j])
        f = lv
        if minus:
            return (lambda Y, U: f(Y, U) - b * U[j]) if bu else (lambda Y, U: f(Y, U) - b * Y[j])
        return (lambda Y, U: f(Y, U) + b * U[j]) if bu else (lambda Y, U: f(Y, U) + b * Y[j])
    return None


def _fused_sum3(sv: tuple[Any, ...], minus: bool, c: Any) -> Fn:
    """One closure for ``a*x[k-i](**e) -/+ b*x[k-j] -/+ c`` (an "s" item and a constant).

    The affine SDP of the demonstrators (``0.0675*u[k-3] - 0.0564*u[k-2] + 0.2836``) and the
    quadratic one (``1e-5*y[k-3]**2 - 0.00135*y[k-3] - 0.995``): one call instead of two, the same
    operations in the same order (the two-term sum first, then the constant).
    """
    _g, a, on_u, i, e, m1, b, j = sv
    if e is None:
        if on_u:
            if m1:
                return ((lambda Y, U: a * U[i] - b * U[j] - c) if minus
                        else (lambda Y, U: a * U[i] - b * U[j] + c))
            return ((lambda Y, U: a * U[i] + b * U[j] - c) if minus
                    else (lambda Y, U: a * U[i] + b * U[j] + c))
        if m1:
            return ((lambda Y, U: a * Y[i] - b * Y[j] - c) if minus
                    else (lambda Y, U: a * Y[i] - b * Y[j] + c))
        return ((lambda Y, U: a * Y[i] + b * Y[j] - c) if minus
                else (lambda Y, U: a * Y[i] + b * Y[j] + c))
    if on_u:
        if m1:
            return ((lambda Y, U: a * (U[i] * U[i]) - b * U[j] - c) if minus
                    else (lambda Y, U: a * (U[i] * U[i]) - b * U[j] + c))
        return ((lambda Y, U: a * (U[i] * U[i]) + b * U[j] - c) if minus
                else (lambda Y, U: a * (U[i] * U[i]) + b * U[j] + c))
    if m1:
        return ((lambda Y, U: a * (Y[i] * Y[i]) - b * Y[j] - c) if minus
                else (lambda Y, U: a * (Y[i] * Y[i]) - b * Y[j] + c))
    return ((lambda Y, U: a * (Y[i] * Y[i]) + b * Y[j] - c) if minus
            else (lambda Y, U: a * (Y[i] * Y[i]) + b * Y[j] + c))


def _binary(op: str, L: tuple[Any, ...], R: tuple[Any, ...], scalar: bool) -> Fn:
    lk, lv = L
    rk, rv = R
    if op == "**":
        n = powi_exponent(rv) if rk == "c" else None
        if n is not None:  # the integer-power rule: products, the same in every evaluator
            if lk == "y":
                return lambda Y, U: powi(Y[lv], n)
            if lk == "u":
                return lambda Y, U: powi(U[lv], n)
            f = _fn(L)
            if n == 2:
                def sq(Y: Any, U: Any) -> Any:
                    x = f(Y, U)
                    return x * x
                return sq
            return lambda Y, U: powi(f(Y, U), n)
        integral = rk == "c" and isinstance(rv, float | int) and float(rv).is_integer()
        if integral:
            # x ** integer never produces a complex number; use the fast operator (pow)
            f = _fn(L)
            return lambda Y, U: f(Y, U) ** rv
        f, g = _fn(L), _fn(R)
        if scalar:
            pw = math.pow  # raises ValueError instead of returning a complex number
            return lambda Y, U: pw(f(Y, U), g(Y, U))
        return lambda Y, U: f(Y, U) ** g(Y, U)

    if op in _ADD and (lk in ("t", "q", "s") or rk in ("t", "q", "s")):
        fused = _fused_sum(op == "-", L, R)
        if fused is not None:
            return fused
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


def _chain(first: Fn, rest: list[tuple[bool, Fn]], additive: bool) -> Fn:
    """One closure for ``first (op g)...`` folded left to right; the flag says '-' (or '/')."""
    if additive:

        def f(Y: Any, U: Any) -> Any:
            acc = first(Y, U)
            for inverse, g in rest:
                if inverse:
                    acc = acc - g(Y, U)
                else:
                    acc = acc + g(Y, U)
            return acc

        return f

    def h(Y: Any, U: Any) -> Any:
        acc = first(Y, U)
        for inverse, g in rest:
            if inverse:
                acc = acc / g(Y, U)
            else:
                acc = acc * g(Y, U)
        return acc

    return h


def _const(v: Any) -> Any:
    return np.float64(v) if np.ndim(v) == 0 else np.asarray(v, dtype=float)


def _fold(fn: Fn) -> Any:
    """Evaluate a signal-free closure with IEEE semantics (inf/nan instead of exceptions)."""
    with np.errstate(all="ignore"):
        r = fn(None, None)
    return float(r) if np.ndim(r) == 0 else np.asarray(r, dtype=float)


def _expand(node: Tree) -> tuple[tuple[Any, ...], list[str] | None]:
    """Children to compile, and the operators of an n-ary chain (None: an ordinary node)."""
    kind = node[0]
    if kind != "bin" or node[1] == "**":
        return _kids(node), None
    left = node[2]
    if type(left) is not tuple or left[0] != "bin" or left[1] == "**":  # fast path: no chain
        return _kids(node), None
    cls = _ADD if node[1] in _ADD else _MUL
    spine = node
    count = 0
    while spine[0] == "bin" and spine[1] in cls and count <= _CHAIN:
        spine = spine[2]
        count += 1
    if count <= _CHAIN:
        return _kids(node), None
    rights: list[Tree] = []
    ops: list[str] = []
    spine = node
    while spine[0] == "bin" and spine[1] in cls:
        _kids(spine)  # validates
        ops.append(spine[1])
        rights.append(spine[3])
        spine = spine[2]
    rights.append(spine)
    rights.reverse()
    ops.reverse()
    return tuple(rights), ops


def _build(node: Tree, ops: list[str] | None, items: list[tuple[Any, ...]], scalar: bool) -> tuple[Any, ...]:
    kind = node[0]
    if ops is not None:  # n-ary chain; fold the constant prefix first (left to right)
        additive = node[1] in _ADD
        acc = items[0]
        k = 0
        while k < len(ops) and acc[0] == "c" and items[k + 1][0] == "c":
            acc = ("c", _fold(_binary(ops[k], ("c", _const(acc[1])), ("c", _const(items[k + 1][1])), False)))
            k += 1
        if k == len(ops):
            return acc
        inv = "-" if additive else "/"
        rest = [(op == inv, _fn(it)) for op, it in zip(ops[k:], items[k + 1 :], strict=True)]
        return ("f", _chain(_fn(acc), rest, additive))
    if kind == "neg":
        inner = items[0]
        if inner[0] == "c":
            return ("c", -inner[1])
        if inner[0] == "y":
            i = inner[1]
            return ("f", lambda Y, U: -Y[i])
        if inner[0] == "u":
            i = inner[1]
            return ("f", lambda Y, U: -U[i])
        f = _fn(inner)
        return ("f", lambda Y, U: -f(Y, U))
    if kind == "bin":
        op = node[1]
        L, R = items
        if L[0] == "c" and R[0] == "c":
            return ("c", _fold(_binary(op, ("c", _const(L[1])), ("c", _const(R[1])), False)))
        # scaled samples and integral powers of samples become items the sums above fuse
        if op == "*" and L[0] == "c" and R[0] in ("y", "u"):
            return ("t", (L[1], R[0] == "u", R[1]))
        if op == "*" and R[0] == "c" and L[0] in ("y", "u"):
            return ("t", (R[1], L[0] == "u", L[1]))  # x*c is c*x exactly
        if op == "*" and L[0] == "c" and R[0] == "p":
            return ("q", (L[1], *R[1]))
        if op == "**" and L[0] in ("y", "u") and R[0] == "c" and powi_exponent(R[1]) is not None:
            return ("p", (L[0] == "u", L[1], powi_exponent(R[1])))
        if (op in _ADD and (L[0] == "t" or (L[0] == "q" and L[1][3] == 2)) and R[0] == "t"
                and L[1][1] == R[1][1]):  # one signal; the power fused is a square
            g = _binary(op, L, R, scalar)
            a, on_u, i = L[1][:3]
            e = L[1][3] if L[0] == "q" else None
            b, _bu, j = R[1]
            return ("s", (g, a, on_u, i, e, op == "-", b, j))
        return ("f", _binary(op, L, R, scalar))
    # call
    name = node[1]
    if all(it[0] == "c" for it in items):
        vals = [_const(it[1]) for it in items]
        return ("c", _fold(lambda Y, U: _ARRAY_FUNCS[name](*vals)))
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


def _compile(tree: Tree, scalar: bool, lags: tuple[set[int], set[int]] | None = None) -> tuple[Any, ...]:
    """Compile iteratively (explicit stack) into a compiled item; depth-checked.

    With ``lags``, the lags of y and u samples are added to those two sets.
    """
    stack: list[tuple[Tree, tuple[Any, ...] | None, list[str] | None]] = [(tree, None, None)]
    pop, push = stack.pop, stack.append
    out: list[tuple[Any, ...]] = []  # compiled items
    depths: list[int] = []  # closure nesting of each item
    while stack:
        node, kids, ops = pop()
        if kids is None:
            kind = node[0] if type(node) is tuple and node else None
            if kind == "num" and len(node) == 2:
                out.append(("c", node[1]))
                depths.append(0)
                continue
            if (kind == "y" or kind == "u") and len(node) == 2:
                lag = node[1]
                if type(lag) is not int or lag < 0:
                    raise ExprError(f"lag of {node!r} must be an integer >= 0")
                if lags is not None:
                    lags[kind == "u"].add(lag)
                out.append(node)
                depths.append(0)
                continue
            kids, ops = _expand(node)
            push((node, kids, ops))
            for kid in reversed(kids):
                push((kid, None, None))
            continue
        n = len(kids)
        items = out[-n:]
        del out[-n:]
        depth = 1 + max(depths[-n:])
        del depths[-n:]
        if depth > _MAX_EVAL_DEPTH:
            raise ExprError(
                f"expression tree nests {depth} levels deep, more than {_MAX_EVAL_DEPTH} (evaluation "
                "would need a deep Python stack)"
            )
        item = _build(node, ops, items, scalar)
        out.append(item)
        depths.append(depth if item[0] == "f" else 0)
    return out[0]


def compile_tree(tree: Tree, *, array: bool = True) -> Fn:
    """Compile a tree (e.g. from :func:`substitute_literals`) into an evaluator ``f(Y, U)``.

    Parameters
    ----------
    tree : tuple
        A tree in the format of :attr:`Expr.tree`; literals may be floats or, in array mode,
        arrays of shape (N,) (one value per run).
    array : bool, default True
        True: numpy semantics for (L, N) histories (``Y[i]`` of shape (N,)), the same code as
        :attr:`Expr.array`; a signal-free tree returns a float or an (N,) array, broadcast it
        yourself.  False: the float-only evaluator of :attr:`Expr.scalar` (literals must be
        floats; may raise ``ValueError``/``ZeroDivisionError``/``OverflowError``).

    Returns
    -------
    callable
        ``f(Y, U)`` with ``Y[i] = y_(k-i)``, ``U[j] = u_(k-j)``.

    Raises
    ------
    ExprError
        If ``tree`` is not in the tree format, or nests too deeply to evaluate (trees from
        :func:`parse` never do).
    """
    return _fn(_compile(tree, scalar=not array))


# --------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------

_ndarray = np.ndarray
_SCALAR_FAILURES = (TypeError, ValueError, OverflowError, ZeroDivisionError)


def _key(tree: Tree) -> tuple[Any, ...]:
    """Return a flat, hashable description of ``tree`` (post-order; equal iff the trees are equal)."""
    out: list[tuple[Any, ...]] = []
    for node in walk(tree):
        kind = node[0]
        if kind in _LEAVES:
            out.append(node)
        elif kind == "call":
            out.append((kind, node[1], len(node[2])))
        else:
            out.append((kind, node[1] if kind == "bin" else None))
    return tuple(out)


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
    Expressions pickle by their text; equality and hashing compare trees.
    """

    __slots__ = ("text", "y_lags", "u_lags", "constant", "value", "_scalar", "_array", "_tree", "_k")

    def __init__(self, text: str, tree: Tree) -> None:
        ys: set[int] = set()
        us: set[int] = set()
        s = _compile(tree, scalar=True, lags=(ys, us))
        self.text = text
        self._tree = tree
        self._k: tuple[Any, ...] | None = None
        self.y_lags: tuple[int, ...] = tuple(sorted(ys))
        self.u_lags: tuple[int, ...] = tuple(sorted(us))
        self.constant: bool = not ys and not us
        self.value: float | None = float(s[1]) if s[0] == "c" else None
        self._scalar: Fn = _fn(s)
        # the numpy evaluator is compiled on first use (batch runs), halving parse time
        self._array: Fn | None = _fn(s) if s[0] == "c" else None

    @property
    def tree(self) -> Tree:
        """The parse tree (nested tuples; the format of the module docstring, a stable contract).

        Walk it with :func:`walk`/:func:`emit` rather than recursion: sums are left-deep, so
        even ``tree == other.tree`` may hit Python's recursion limit for a sum of ~1 000 terms
        (compare :class:`Expr` objects instead: their equality is iterative).
        """
        return self._tree

    @property
    def scalar(self) -> Fn:
        """The compiled float-only evaluator ``f(Y, U)``, without dispatch or error translation.

        For hot loops on Python floats (the controller's step); it may raise ``ValueError``,
        ``ZeroDivisionError`` or ``OverflowError`` where ``__call__`` would return inf/nan.
        """
        return self._scalar

    @property
    def array(self) -> Fn:
        """The compiled numpy evaluator ``f(Y, U)`` for (L, N) arrays.

        Without dispatch or shape handling: a signal-free part may come back as a scalar; broadcast
        it yourself.
        """
        if self._array is None:
            self._array = _fn(_compile(self._tree, scalar=False))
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
            out = self.array(Ya, Ua)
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

    def _flat(self) -> tuple[Any, ...]:
        if self._k is None:
            self._k = _key(self._tree)
        return self._k

    def __repr__(self) -> str:
        return f"Expr({self.text!r})"

    def __str__(self) -> str:
        return self.text

    def __eq__(self, other: object) -> bool:
        if isinstance(other, Expr):
            return self._flat() == other._flat()
        return NotImplemented

    def __hash__(self) -> int:
        return hash(self._flat())

    def __reduce__(self) -> tuple[Any, ...]:
        return (parse, (self.text,))


def parse(text: str | Expr) -> Expr:
    """Parse and compile a parameter expression.

    Parameters
    ----------
    text : str
        An expression in the whitelist grammar of this module, e.g.
        ``"1e-5*y[k-3]**2 - 0.00135*y[k-3] - 0.995"`` (Eq. 37 of the paper) or
        ``"0.0675*u[k-3] - 0.0564*u[k-2] + 0.2836"`` (Eq. 42).  ASCII only, at most
        :data:`MAX_LENGTH` characters.

    Returns
    -------
    Expr
        The compiled expression, callable as ``expr(Y, U)``.

    Raises
    ------
    ExprError
        For any text outside the grammar or the limits (:data:`MAX_LENGTH`, :data:`MAX_DEPTH`,
        :data:`MAX_TERMS`, :data:`MAX_LAG`); the message names the token, its 1-based column
        and, for a limit, its name and value.
    TypeError
        If ``text`` is not a string.
    """
    if isinstance(text, Expr):
        return text
    if not isinstance(text, str):
        raise TypeError(f"expression must be a string, got {type(text).__name__}")
    if len(text) > MAX_LENGTH:
        raise ExprError(
            f"expression is {len(text)} characters long, more than MAX_LENGTH = {MAX_LENGTH}",
            text,
            text[MAX_LENGTH],
            MAX_LENGTH + 1,
            "simplify the expression",
        )
    bad = _NON_ASCII.search(text)
    if bad is not None:
        c = bad.group()
        name = unicodedata.name(c, "unnamed")
        raise ExprError(
            f"non-ASCII character {c!r} (U+{ord(c):04X} {name}) is not allowed",
            text,
            c,
            bad.start() + 1,
            "expressions are ASCII only: digits 0-9, '**' for powers, plain letters",
        )
    try:
        tree = _Parser(text).parse()
    except RecursionError:  # pragma: no cover - MAX_DEPTH keeps the descent ~200 frames deep
        # only reachable when the caller itself is already near Python's recursion limit
        raise ExprError(
            "not enough Python stack left to parse this expression", text, "", 1,
            "call parse() from a shallower place or raise sys.setrecursionlimit",
        ) from None
    return Expr(text, tree)
