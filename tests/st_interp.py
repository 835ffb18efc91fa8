"""A small, type-faithful executor of the IEC 61131-3 Structured Text subset pidplus generates.

API (everything a test needs)::

    from st_interp import load_st, st_function, STError

    fb = load_st(text, "reeling")          # an instance of FUNCTION_BLOCK reeling (fresh state)
    out = fb.step(r=600.0, y=300.0)        # set VAR_INPUTs by name, run ONE call of the block
    out["u"], out["status"]                # the VAR_OUTPUTs after the call (a dict)
    fb["K"]                                # any variable of the instance (arrays as lists)
    f = st_function(text, "reeling_TANH")  # a FUNCTION of the text as a Python callable
    f(0.5)

* Inputs not passed keep their previous value, as an FB instance's inputs do on a PLC (so pass
  ``reset=False`` after a ``reset=True`` call).  Names are case-insensitive (IEC 61131-3), values
  are converted to the declared type on entry (a float64 reading into a REAL input is rounded once).
* Values are numpy scalars of the declared type: **LREAL = numpy.float64, REAL = numpy.float32**,
  integers are Python ints (range-checked on assignment), BOOL Python/numpy bools.  Every REAL
  operation is done in float32 (numpy rounds each +, -, *, / to single precision), REAL literals
  are rounded directly from their decimal text to the nearest float32 (no double rounding), and
  REAL and LREAL never mix silently: an expression that combines them, or an integer variable
  with a real one, is an :class:`STError` at load time (IEC needs an explicit ``REAL_TO_LREAL``).
  Untyped literals take the type of the other operand or of the assignment target.
* A literal out of its type's range (e.g. ``1.0E+150`` in a REAL block) is an :class:`STError`
  naming the literal; ``load_st(..., overflow="inf")`` instead rounds it to +/-inf (what an IEEE
  conversion would do) to run such text anyway.
* Array indices are bounds-checked at run time (an :class:`STError` naming the array and index),
  like a PLC runtime's bounds check.

Supported subset (exactly what ``pidplus.codegen._st`` writes, plus a few obvious neighbours):
FUNCTION (with a return type) and FUNCTION_BLOCK; VAR_INPUT, VAR_OUTPUT, VAR (and VAR_TEMP);
elementary types REAL, LREAL, BOOL, SINT, INT, DINT, LINT, USINT, UINT, UDINT, ULINT;
``ARRAY[lo..hi] OF <elementary>`` with ``[a, b, ...]`` initialisers; statements ``:=``,
IF/ELSIF/ELSE, FOR .. TO .. BY .. DO, RETURN; operators ``**`` (EXPT), unary -, NOT, * / MOD,
+ -, comparisons, = <>, AND/&, XOR, OR with the IEC precedence; standard functions ABS, SQRT,
EXP, LN, LOG, EXPT, SIN, COS, TAN, ASIN, ACOS, ATAN, MIN, MAX, LIMIT and ``<A>_TO_<B>``
conversions; user FUNCTIONs called with positional arguments.  Anything else (WHILE, CASE,
pointers, strings, typed literals ``T#``/``16#``...) is an :class:`STError` at load time.

Why hand-written and not blark: blark's Earley parser (the project's ST *syntax* check, see
tests/test_codegen_st.py) takes 5-15 s per generated block on this machine; executing dozens of
cases needs a parse in milliseconds.  The text is translated once into Python source (fully
parenthesised, so Python's precedence never matters) and compiled; a call then costs tens of
microseconds.  The input is bounded: at most 2 MB of text and expressions nested at most 200 deep.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any

import numpy as np

__all__ = ["STError", "load_st", "st_function", "parse_st", "FunctionBlock", "Program"]

MAX_TEXT = 2_000_000
MAX_DEPTH = 200


class STError(ValueError):
    """The text is outside the supported subset, ill-typed, or a run-time check failed."""


# ----------------------------------------------------------------------------- types
REALS = {"REAL": np.float32, "LREAL": np.float64}
INTS = {"SINT": (-2**7, 2**7 - 1), "INT": (-2**15, 2**15 - 1), "DINT": (-2**31, 2**31 - 1),
        "LINT": (-2**63, 2**63 - 1), "USINT": (0, 2**8 - 1), "UINT": (0, 2**16 - 1),
        "UDINT": (0, 2**32 - 1), "ULINT": (0, 2**64 - 1)}
ELEMENTARY = {*REALS, *INTS, "BOOL"}
LIT_R, LIT_I = "#REAL", "#INT"  # untyped literals (ANY_REAL, ANY_INT)


def _cat(t: str) -> str:
    """Expression category: REAL, LREAL, BOOL, INT (all integer types), or an untyped literal."""
    return "INT" if t in INTS else t


def _unify(a: str, b: str, what: str) -> str:
    a, b = _cat(a), _cat(b)
    if a == b:
        return a
    pair = {a, b}
    if pair == {LIT_R, LIT_I}:
        return LIT_R
    for lit, ok in ((LIT_R, set(REALS)), (LIT_I, {*REALS, "INT"})):
        if lit in pair:
            other = (pair - {lit}).pop()
            if other in ok:
                return other
    raise STError(f"type mismatch in {what}: {a} and {b} do not mix without a conversion "
                  "(IEC 61131-3 is strictly typed: use e.g. REAL_TO_LREAL)")


def _float32_of(text: str) -> np.float32:
    """The float32 nearest to the decimal ``text`` (ties to even), rounded once from the exact
    value -- not through float64, which could round twice."""
    exact = Fraction(text.replace("_", ""))
    with np.errstate(over="ignore"):
        c = np.float32(float(exact))
    if not np.isfinite(c):
        return c
    cands = [np.nextafter(c, np.float32(-np.inf)), c, np.nextafter(c, np.float32(np.inf))]
    best = None
    for v in cands:
        if not np.isfinite(v):
            continue
        d = abs(Fraction(float(v)) - exact)
        even = int(np.frombuffer(np.float32(v).tobytes(), np.uint32)[0]) % 2 == 0
        key = (d, not even)
        if best is None or key < best[0]:
            best = (key, v)
    assert best is not None
    return np.float32(best[1])


# ----------------------------------------------------------------------------- lexer
_TOKEN = re.compile(r"""
  (?P<ws>\s+)
| (?P<comment>\(\*.*?\*\))
| (?P<line>//[^\n]*)
| (?P<real>\d[\d_]*\.\d[\d_]*(?:[eE][+-]?\d+)?|\d[\d_]*[eE][+-]?\d+)
| (?P<int>\d[\d_]*)
| (?P<name>[A-Za-z_][A-Za-z0-9_]*)
| (?P<op>:=|<=|>=|<>|\*\*|\.\.|[-+*/()\[\],;:=<>&])
""", re.X | re.S)


@dataclass
class Tok:
    kind: str
    text: str
    line: int


def _lex(text: str) -> list[Tok]:
    if len(text) > MAX_TEXT:
        raise STError(f"the text has {len(text)} characters, above the limit {MAX_TEXT}")
    out, pos, line = [], 0, 1
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if m is None:
            raise STError(f"line {line}: unexpected character {text[pos]!r} (outside the supported subset)")
        kind = m.lastgroup or ""
        s = m.group()
        if kind == "name":
            out.append(Tok("name", s.upper(), line))
        elif kind in ("real", "int", "op"):
            out.append(Tok(kind, s, line))
        line += s.count("\n")
        pos = m.end()
    out.append(Tok("eof", "", line))
    return out


# ----------------------------------------------------------------------------- parser
@dataclass
class Var:
    name: str
    section: str  # VAR_INPUT, VAR_OUTPUT, VAR
    type: str  # elementary type name
    array: tuple[int, int] | None = None
    init: Any = None  # expression or list of expressions


@dataclass
class POU:
    kind: str  # FUNCTION or FUNCTION_BLOCK
    name: str
    rettype: str | None
    vars: dict[str, Var] = field(default_factory=dict)
    body: list[Any] = field(default_factory=list)


KEYWORDS = {"IF", "THEN", "ELSIF", "ELSE", "END_IF", "FOR", "TO", "BY", "DO", "END_FOR", "RETURN",
            "AND", "OR", "XOR", "NOT", "MOD", "TRUE", "FALSE", "VAR", "VAR_INPUT", "VAR_OUTPUT",
            "VAR_TEMP", "END_VAR", "FUNCTION", "END_FUNCTION", "FUNCTION_BLOCK",
            "END_FUNCTION_BLOCK", "ARRAY", "OF", "WHILE", "REPEAT", "CASE", "EXIT"}


class _Parser:
    def __init__(self, toks: list[Tok]) -> None:
        self.t, self.i, self.depth = toks, 0, 0

    def peek(self, k: int = 0) -> Tok:
        return self.t[min(self.i + k, len(self.t) - 1)]

    def err(self, msg: str) -> STError:
        tok = self.peek()
        return STError(f"line {tok.line}: {msg} (at {tok.text or 'end of text'!r})")

    def accept(self, text: str) -> bool:
        tok = self.peek()
        if tok.kind in ("name", "op") and tok.text == text:
            self.i += 1
            return True
        return False

    def expect(self, text: str) -> None:
        if not self.accept(text):
            raise self.err(f"expected {text!r}")

    def name(self) -> str:
        tok = self.peek()
        if tok.kind != "name" or tok.text in KEYWORDS:
            raise self.err("expected an identifier")
        self.i += 1
        return tok.text

    # -- program
    def program(self) -> list[POU]:
        pous = []
        while self.peek().kind != "eof":
            if self.accept("FUNCTION_BLOCK"):
                pous.append(self.pou("FUNCTION_BLOCK", self.name(), None))
            elif self.accept("FUNCTION"):
                nm = self.name()
                self.expect(":")
                pous.append(self.pou("FUNCTION", nm, self.elementary()))
            else:
                raise self.err("expected FUNCTION or FUNCTION_BLOCK")
        return pous

    def elementary(self) -> str:
        t = self.name() if self.peek().text not in ELEMENTARY else self.take()
        if t not in ELEMENTARY:
            raise self.err(f"type {t} is not supported")
        return t

    def take(self) -> str:
        tok = self.peek()
        self.i += 1
        return tok.text

    def pou(self, kind: str, name: str, rettype: str | None) -> POU:
        p = POU(kind, name, rettype)
        while self.peek().text in ("VAR_INPUT", "VAR_OUTPUT", "VAR", "VAR_TEMP"):
            sec = self.take()
            sec = "VAR" if sec == "VAR_TEMP" else sec
            while not self.accept("END_VAR"):
                names = [self.name()]
                while self.accept(","):
                    names.append(self.name())
                self.expect(":")
                arr = None
                if self.accept("ARRAY"):
                    self.expect("[")
                    lo = self.int_const()
                    self.expect("..")
                    hi = self.int_const()
                    self.expect("]")
                    self.expect("OF")
                    if hi < lo:
                        raise self.err(f"empty array range {lo}..{hi}")
                    arr = (lo, hi)
                typ = self.elementary()
                init: Any = None
                if self.accept(":="):
                    if arr is not None:
                        self.expect("[")
                        init = [self.expr()]
                        while self.accept(","):
                            init.append(self.expr())
                        self.expect("]")
                    else:
                        init = self.expr()
                self.expect(";")
                for nm in names:
                    if nm in p.vars or nm == p.name:
                        raise self.err(f"{nm} is declared twice (names are case-insensitive)")
                    p.vars[nm] = Var(nm, sec, typ, arr, init)
        end = "END_" + kind
        p.body = self.stmts({end})
        self.expect(end)
        return p

    def int_const(self) -> int:
        neg = self.accept("-")
        tok = self.peek()
        if tok.kind != "int":
            raise self.err("expected an integer constant")
        self.i += 1
        v = int(tok.text.replace("_", ""))
        return -v if neg else v

    # -- statements
    def stmts(self, ends: set[str]) -> list[Any]:
        out: list[Any] = []
        while self.peek().text not in ends:
            if self.peek().kind == "eof":
                raise self.err(f"expected {' or '.join(sorted(ends))}")
            s = self.stmt()
            if s is not None:
                out.append(s)
        return out

    def stmt(self) -> Any:
        tok = self.peek()
        if self.accept(";"):
            return None
        if self.accept("IF"):
            arms = []
            cond = self.expr()
            self.expect("THEN")
            arms.append((cond, self.stmts({"ELSIF", "ELSE", "END_IF"})))
            other: list[Any] = []
            while True:
                if self.accept("ELSIF"):
                    cond = self.expr()
                    self.expect("THEN")
                    arms.append((cond, self.stmts({"ELSIF", "ELSE", "END_IF"})))
                elif self.accept("ELSE"):
                    other = self.stmts({"END_IF"})
                else:
                    break
            self.expect("END_IF")
            self.expect(";")
            return ("if", arms, other, tok.line)
        if self.accept("FOR"):
            v = self.name()
            self.expect(":=")
            a = self.expr()
            self.expect("TO")
            b = self.expr()
            st = self.expr() if self.accept("BY") else None
            self.expect("DO")
            body = self.stmts({"END_FOR"})
            self.expect("END_FOR")
            self.expect(";")
            return ("for", v, a, b, st, body, tok.line)
        if self.accept("RETURN"):
            self.expect(";")
            return ("return", tok.line)
        if tok.kind == "name" and tok.text in KEYWORDS:
            raise self.err(f"statement {tok.text} is not supported")
        target = self.primary()
        if target[0] not in ("var", "idx"):
            raise self.err("expected an assignment target")
        self.expect(":=")
        value = self.expr()
        self.expect(";")
        return ("assign", target, value, tok.line)

    # -- expressions (IEC 61131-3 precedence, lowest first)
    _LEVELS = (("OR",), ("XOR",), ("AND", "&"), ("=", "<>"), ("<", ">", "<=", ">="), ("+", "-"),
               ("*", "/", "MOD"))

    def expr(self, level: int = 0) -> Any:
        self.depth += 1
        if self.depth > MAX_DEPTH:
            raise self.err(f"expression nested deeper than {MAX_DEPTH}")
        try:
            if level == len(self._LEVELS):
                return self.unary()
            node = self.expr(level + 1)
            while self.peek().kind in ("op", "name") and self.peek().text in self._LEVELS[level]:
                op = self.take()
                node = ("bin", "AND" if op == "&" else op, node, self.expr(level + 1))
            return node
        finally:
            self.depth -= 1

    def unary(self) -> Any:
        if self.accept("-"):
            return ("neg", self.unary())
        if self.accept("+"):
            return self.unary()
        if self.accept("NOT"):
            return ("not", self.unary())
        base = self.primary()
        if self.accept("**"):
            return ("call", "EXPT", [base, self.unary()])
        return base

    def primary(self) -> Any:
        tok = self.peek()
        if tok.kind in ("real", "int"):
            self.i += 1
            return ("num", tok.text, tok.kind == "real")
        if self.accept("("):
            e = self.expr()
            self.expect(")")
            return e
        if self.accept("TRUE"):
            return ("bool", True)
        if self.accept("FALSE"):
            return ("bool", False)
        nm = self.name()
        if self.accept("("):
            args = []
            if not self.accept(")"):
                args.append(self.expr())
                while self.accept(","):
                    args.append(self.expr())
                self.expect(")")
            return ("call", nm, args)
        if self.accept("["):
            ix = self.expr()
            self.expect("]")
            return ("idx", nm, ix)
        return ("var", nm)


# ----------------------------------------------------------------------------- translator
_STD_REAL1 = {"SQRT": "np.sqrt", "EXP": "np.exp", "LN": "np.log", "LOG": "np.log10",
              "SIN": "np.sin", "COS": "np.cos", "TAN": "np.tan", "ASIN": "np.arcsin",
              "ACOS": "np.arccos", "ATAN": "np.arctan"}
_CONV = re.compile(r"^([A-Z]+)_TO_([A-Z]+)$")


def _ix(i: int, lo: int, hi: int, name: str) -> int:
    if not lo <= i <= hi:
        raise STError(f"index {i} of {name} is outside [{lo}..{hi}] (bounds check)")
    return i - lo


def _rng(v: int, lo: int, hi: int, name: str) -> int:
    if not lo <= v <= hi:
        raise STError(f"{v} assigned to {name} is outside its type's range [{lo}, {hi}]")
    return v


def _idiv(a: int, b: int) -> int:
    if b == 0:
        raise STError("integer division by zero")
    q = abs(a) // abs(b)
    return q if (a >= 0) == (b >= 0) else -q


def _imod(a: int, b: int) -> int:
    return a - b * _idiv(a, b)


def _to_int(x: Any) -> int:
    return int(np.rint(x))


class _Translator:
    def __init__(self, pous: dict[str, POU], overflow: str) -> None:
        self.pous, self.overflow = pous, overflow
        self.consts: dict[str, Any] = {}
        self.ckey: dict[tuple[str, str], str] = {}

    # -- constants
    def const(self, text: str, t: str, is_real: bool) -> str:
        t = _cat(t)
        if t == "INT":
            if is_real:
                raise STError(f"real literal {text} where an integer is needed")
            return str(int(text.replace("_", "")))
        if t not in REALS:
            raise STError(f"numeric literal {text} where {t} is needed")
        key = (text, t)
        if key not in self.ckey:
            if t == "REAL":
                v: Any = _float32_of(text)
            else:
                v = np.float64(float(Fraction(text.replace("_", ""))))
            if not np.isfinite(v):
                if self.overflow != "inf":
                    raise STError(f"literal {text} is out of the {t} range; the target compiler "
                                  "would reject it (fix the generator, or load_st(..., overflow='inf'))")
            nm = f"_k{len(self.ckey)}"
            self.ckey[key] = nm
            self.consts[nm] = v
        return self.ckey[key]

    # -- typing
    def vtype(self, p: POU, nm: str) -> Var:
        if nm == p.name and p.kind == "FUNCTION":
            assert p.rettype is not None
            return Var(nm, "RET", p.rettype)
        if nm not in p.vars:
            raise STError(f"{p.name}: {nm} is not declared")
        return p.vars[nm]

    def infer(self, p: POU, e: Any) -> str:
        k = e[0]
        if k == "num":
            return LIT_R if e[2] else LIT_I
        if k == "bool":
            return "BOOL"
        if k == "var":
            v = self.vtype(p, e[1])
            if v.array is not None:
                raise STError(f"{p.name}: array {e[1]} used as a value")
            return _cat(v.type)
        if k == "idx":
            v = self.vtype(p, e[1])
            if v.array is None:
                raise STError(f"{p.name}: {e[1]} is not an array")
            return _cat(v.type)
        if k == "neg":
            t = self.infer(p, e[1])
            if t == "BOOL":
                raise STError(f"{p.name}: unary minus on BOOL")
            return t
        if k == "not":
            if self.infer(p, e[1]) != "BOOL":
                raise STError(f"{p.name}: NOT needs a BOOL operand")
            return "BOOL"
        if k == "bin":
            op = e[1]
            ta, tb = self.infer(p, e[2]), self.infer(p, e[3])
            if op in ("AND", "OR", "XOR"):
                if ta != "BOOL" or tb != "BOOL":
                    raise STError(f"{p.name}: {op} needs BOOL operands, got {ta} and {tb}")
                return "BOOL"
            t = _unify(ta, tb, f"{p.name}: operator {op}")
            if op in ("=", "<>", "<", ">", "<=", ">="):
                if t == "BOOL" and op not in ("=", "<>"):
                    raise STError(f"{p.name}: {op} on BOOL")
                return "BOOL"
            if t == "BOOL":
                raise STError(f"{p.name}: arithmetic {op} on BOOL")
            if op == "MOD" and t not in ("INT", LIT_I):
                raise STError(f"{p.name}: MOD needs integers")
            return t
        if k == "call":
            return self.call_type(p, e)
        raise AssertionError(e)

    def call_type(self, p: POU, e: Any) -> str:
        fn, args = e[1], e[2]
        if fn in self.pous:
            f = self.pous[fn]
            if f.kind != "FUNCTION":
                raise STError(f"{p.name}: {fn} is a function block, not a function")
            assert f.rettype is not None
            return _cat(f.rettype)
        m = _CONV.match(fn)
        if m and m.group(1) in ELEMENTARY and m.group(2) in ELEMENTARY:
            self.nargs(fn, args, 1)
            src = _cat(self.infer(p, args[0]))
            if src not in (LIT_R, LIT_I) and src != _cat(m.group(1)):
                raise STError(f"{p.name}: {fn} of a {src} value")
            return _cat(m.group(2))
        ts = [self.infer(p, a) for a in args]
        if fn in _STD_REAL1 or fn in ("ABS",):
            self.nargs(fn, args, 1)
            t = ts[0]
            if fn != "ABS" and t not in (*REALS, LIT_R, LIT_I):
                raise STError(f"{p.name}: {fn} needs a real argument, got {t}")
            return LIT_R if (fn != "ABS" and t == LIT_I) else t
        if fn == "EXPT":
            self.nargs(fn, args, 2)
            t = _unify(ts[0], LIT_R, f"{p.name}: EXPT base")
            if ts[1] not in (*REALS, "INT", LIT_R, LIT_I):
                raise STError(f"{p.name}: EXPT exponent of type {ts[1]}")
            if ts[1] in REALS and t in REALS and ts[1] != t:
                raise STError(f"{p.name}: EXPT mixes {t} and {ts[1]}")
            return t
        if fn in ("MIN", "MAX", "LIMIT"):
            if len(args) < 2 or (fn == "LIMIT" and len(args) != 3):
                raise STError(f"{p.name}: {fn} with {len(args)} arguments")
            t = ts[0]
            for tt in ts[1:]:
                t = _unify(t, tt, f"{p.name}: {fn}")
            return t
        raise STError(f"{p.name}: function {fn} is not declared and not a supported standard function")

    @staticmethod
    def nargs(fn: str, args: list[Any], n: int) -> None:
        if len(args) != n:
            raise STError(f"{fn} takes {n} argument(s), got {len(args)}")

    @staticmethod
    def concrete(t: str) -> str:
        return "LREAL" if t == LIT_R else "INT" if t == LIT_I else t

    # -- emission
    def emit(self, p: POU, e: Any, t: str) -> str:
        """Python code of ``e`` as a value of (concrete) category ``t``."""
        k = e[0]
        if k == "num":
            return self.const(e[1], t, e[2])
        if k == "bool":
            return "True" if e[1] else "False"
        if k == "var":
            return self.ref(p, e[1])
        if k == "idx":
            v = self.vtype(p, e[1])
            assert v.array is not None
            lo, hi = v.array
            ie = e[2]
            if _cat(self.infer(p, ie)) not in ("INT", LIT_I):
                raise STError(f"{p.name}: index of {e[1]} is not an integer")
            if ie[0] == "num":
                i = int(ie[1])
                _ix(i, lo, hi, e[1])
                return f"{self.ref(p, e[1])}[{i - lo}]"
            return f"{self.ref(p, e[1])}[_ix({self.emit(p, ie, 'INT')}, {lo}, {hi}, {e[1]!r})]"
        if k == "neg":
            return f"(-{self.emit(p, e[1], t)})"
        if k == "not":
            return f"(not {self.emit(p, e[1], 'BOOL')})"
        if k == "bin":
            op, a, b = e[1], e[2], e[3]
            if op in ("AND", "OR"):
                return f"({self.emit(p, a, 'BOOL')} {op.lower()} {self.emit(p, b, 'BOOL')})"
            if op == "XOR":
                return f"(bool({self.emit(p, a, 'BOOL')}) != bool({self.emit(p, b, 'BOOL')}))"
            if op in ("=", "<>", "<", ">", "<=", ">="):
                ct = self.concrete(_unify(self.infer(p, a), self.infer(p, b), op))
                py = {"=": "==", "<>": "!="}.get(op, op)
                return f"({self.emit(p, a, ct)} {py} {self.emit(p, b, ct)})"
            if t == "INT" and op == "/":
                return f"_idiv({self.emit(p, a, t)}, {self.emit(p, b, t)})"
            if op == "MOD":
                return f"_imod({self.emit(p, a, t)}, {self.emit(p, b, t)})"
            return f"({self.emit(p, a, t)} {op} {self.emit(p, b, t)})"
        if k == "call":
            return self.emit_call(p, e, t)
        raise AssertionError(e)

    def emit_call(self, p: POU, e: Any, t: str) -> str:
        fn, args = e[1], e[2]
        if fn in self.pous:
            f = self.pous[fn]
            params = [v for v in f.vars.values() if v.section == "VAR_INPUT"]
            if len(params) != len(args):
                raise STError(f"{p.name}: {fn} takes {len(params)} arguments, got {len(args)}")
            codes = []
            for prm, a in zip(params, args, strict=True):
                ta = self.infer(p, a)
                _unify(prm.type, ta, f"{p.name}: argument {prm.name} of {fn}")
                if _cat(ta) not in (LIT_R, LIT_I) and _cat(ta) != _cat(prm.type):
                    raise STError(f"{p.name}: argument {prm.name} of {fn} is {ta}, needs {prm.type}")
                codes.append(self.emit(p, a, _cat(prm.type)))
            return f"f_{fn}({', '.join(codes)})"
        m = _CONV.match(fn)
        if m:
            src, dst = _cat(m.group(1)), _cat(m.group(2))
            inner = self.emit(p, args[0], self.concrete(src) if src != "INT" else "INT")
            if dst in REALS:
                return f"np.{REALS[dst].__name__}({inner})"
            if dst == "INT":
                return f"_to_int({inner})"
            return f"bool({inner})"
        if fn == "ABS":
            return f"abs({self.emit(p, args[0], t)})"
        if fn in _STD_REAL1:
            return f"{_STD_REAL1[fn]}({self.emit(p, args[0], t)})"
        if fn == "EXPT":
            te = _cat(self.infer(p, args[1]))
            te = t if te in (LIT_R,) else ("INT" if te == LIT_I else te)
            return f"np.power({self.emit(p, args[0], t)}, {self.emit(p, args[1], te)})"
        codes = [self.emit(p, a, t) for a in args]
        if fn == "LIMIT":  # LIMIT(MN, IN, MX)
            return f"_limit({', '.join(codes)})"
        return f"{fn.lower()}({', '.join(codes)})"

    def ref(self, p: POU, nm: str) -> str:
        if p.kind == "FUNCTION" and nm == p.name:
            return "_ret"
        self.vtype(p, nm)
        return f"v_{nm}"

    def assign(self, p: POU, target: Any, value: Any, line: int) -> str:
        v = self.vtype(p, target[1])
        if (target[0] == "idx") != (v.array is not None):
            raise STError(f"line {line}: {target[1]} assigned {'without' if v.array else 'with'} an index")
        tt = _cat(v.type)
        tv = self.infer(p, value)
        got = _unify(tt, tv, f"line {line}: assignment to {target[1]}")
        if got != tt:
            raise STError(f"line {line}: {tv} assigned to {target[1]} of type {v.type}")
        code = self.emit(p, value, tt)
        if v.type in INTS:
            lo, hi = INTS[v.type]
            code = f"_rng({code}, {lo}, {hi}, {target[1]!r})"
        lhs = self.emit(p, target, tt)
        return f"{lhs} = {code}"

    def block(self, p: POU, body: list[Any], ind: int, ret: str) -> list[str]:
        pad = "    " * ind
        out: list[str] = []
        for s in body:
            k = s[0]
            if k == "assign":
                out.append(pad + self.assign(p, s[1], s[2], s[3]))
            elif k == "return":
                out.append(pad + ret)
            elif k == "if":
                for j, (cond, arm) in enumerate(s[1]):
                    if self.infer(p, cond) != "BOOL":
                        raise STError(f"line {s[3]}: IF condition is not BOOL")
                    kw = "if" if j == 0 else "elif"
                    out.append(f"{pad}{kw} {self.emit(p, cond, 'BOOL')}:")
                    out += self.block(p, arm, ind + 1, ret) or [pad + "    pass"]
                if s[2]:
                    out.append(pad + "else:")
                    out += self.block(p, s[2], ind + 1, ret)
            elif k == "for":
                _, nm, a, b, st, body2, line = s
                v = self.vtype(p, nm)
                if v.type not in INTS or v.array is not None:
                    raise STError(f"line {line}: FOR variable {nm} must be a scalar integer")
                for x in (a, b, *(() if st is None else (st,))):
                    if _cat(self.infer(p, x)) not in ("INT", LIT_I):
                        raise STError(f"line {line}: FOR bounds must be integers")
                ca, cb = self.emit(p, a, "INT"), self.emit(p, b, "INT")
                if st is None:
                    rng = f"range({ca}, ({cb}) + 1)"
                else:
                    cs = self.emit(p, st, "INT")
                    rng = f"_for({ca}, {cb}, {cs})"
                out.append(f"{pad}for {self.ref(p, nm)} in {rng}:")
                out += self.block(p, body2, ind + 1, ret) or [pad + "    pass"]
            else:
                raise AssertionError(s)
        return out

    def default(self, p: POU, v: Var) -> str:
        t = v.type
        zero = "False" if t == "BOOL" else "0" if t in INTS else self.const("0.0", t, True)
        if v.array is None:
            if v.init is None:
                return zero
            return self.init_value(p, v, v.init)
        n = v.array[1] - v.array[0] + 1
        if v.init is None:
            return f"[{zero}] * {n}"
        if len(v.init) > n:
            raise STError(f"{p.name}: {len(v.init)} initial values for {v.name}[{v.array[0]}..{v.array[1]}]")
        items = [self.init_value(p, v, e) for e in v.init] + [zero] * (n - len(v.init))
        return "[" + ", ".join(items) + "]"

    def init_value(self, p: POU, v: Var, e: Any) -> str:
        def const_only(x: Any) -> bool:
            return x[0] in ("num", "bool") or (x[0] == "neg" and const_only(x[1]))
        if not const_only(e):
            raise STError(f"{p.name}: the initial value of {v.name} must be a literal")
        tv = self.infer(p, e)
        if _unify(v.type, tv, f"initial value of {v.name}") != _cat(v.type):
            raise STError(f"{p.name}: initial value of type {tv} for {v.name} : {v.type}")
        return self.emit(p, e, _cat(v.type))

    def function_src(self, f: POU) -> list[str]:
        params = [v for v in f.vars.values() if v.section == "VAR_INPUT"]
        if any(v.section == "VAR_OUTPUT" for v in f.vars.values()):
            raise STError(f"FUNCTION {f.name}: VAR_OUTPUT in a function is not supported")
        assert f.rettype is not None
        lines = [f"def f_{f.name}({', '.join('a_' + v.name for v in params)}):"]
        for v in f.vars.values():
            if v.section == "VAR_INPUT":
                lines.append(f"    v_{v.name} = a_{v.name}")
            else:
                lines.append(f"    v_{v.name} = {self.default(f, v)}")
        lines.append(f"    _ret = {self.default(f, Var(f.name, 'RET', f.rettype))}")
        lines += self.block(f, f.body, 1, "return _ret")
        lines.append("    return _ret")
        return lines

    def block_src(self, fb: POU) -> list[str]:
        names = list(fb.vars)
        lines = ["def _init(s):"]
        lines += [f"    s.{nm} = {self.default(fb, fb.vars[nm])}" for nm in names] or ["    pass"]
        lines.append("def _call(s):")
        lines += [f"    v_{nm} = s.{nm}" for nm in names]
        scal = [nm for nm in names if fb.vars[nm].array is None]
        body = self.block(fb, fb.body, 2, "return")
        lines.append("    try:")
        lines += body or ["        pass"]
        lines.append("    finally:")
        lines += [f"        s.{nm} = v_{nm}" for nm in scal] or ["        pass"]
        return lines


def _for(a: int, b: int, s: int) -> range:
    if s == 0:
        raise STError("FOR ... BY 0 would not terminate")
    return range(a, b + (1 if s > 0 else -1), s)


def _limit(mn: Any, x: Any, mx: Any) -> Any:
    return mn if x < mn else mx if x > mx else x


@dataclass
class Program:
    """The parsed and translated text: every POU by (upper-case) name, and the compiled module."""

    pous: dict[str, POU]
    namespace: dict[str, Any]
    source: str  # the generated Python (for debugging a failing test)

    def block(self, name: str) -> FunctionBlock:
        nm = name.upper()
        if nm not in self.pous or self.pous[nm].kind != "FUNCTION_BLOCK":
            raise STError(f"no FUNCTION_BLOCK {name} in the text (found {sorted(self.pous)})")
        return FunctionBlock(self, self.pous[nm])

    def function(self, name: str) -> Any:
        nm = name.upper()
        if nm not in self.pous or self.pous[nm].kind != "FUNCTION":
            raise STError(f"no FUNCTION {name} in the text (found {sorted(self.pous)})")
        f = self.pous[nm]
        params = [v for v in f.vars.values() if v.section == "VAR_INPUT"]
        raw = self.namespace[f"f_{nm}"]

        def call(*args: Any) -> Any:
            if len(args) != len(params):
                raise STError(f"{name} takes {len(params)} arguments")
            conv = [_convert(v, a) for v, a in zip(params, args, strict=True)]
            with np.errstate(all="ignore"):
                return raw(*conv)
        return call


def _convert(v: Var, x: Any) -> Any:
    if v.type in REALS:
        with np.errstate(over="ignore"):  # a float64 beyond the REAL range becomes +/-inf
            return REALS[v.type](x)
    if v.type == "BOOL":
        return bool(x)
    return _rng(int(x), *INTS[v.type], v.name)


class _State:
    pass


class FunctionBlock:
    """One instance of a FUNCTION_BLOCK: ``step(**inputs)`` runs one call, returns the outputs."""

    def __init__(self, prog: Program, pou: POU) -> None:
        self.program, self.pou = prog, pou
        self._s = _State()
        ns = prog.namespace
        self._call = ns[f"b_{pou.name}_call"]
        ns[f"b_{pou.name}_init"](self._s)
        self.inputs = {v.name: v for v in pou.vars.values() if v.section == "VAR_INPUT"}
        self.outputs = [v for v in pou.vars.values() if v.section == "VAR_OUTPUT"]
        self._declared = {}
        for v in pou.vars.values():
            self._declared[v.name] = v

    def step(self, **inputs: Any) -> dict[str, Any]:
        for k, x in inputs.items():
            v = self.inputs.get(k.upper())
            if v is None:
                raise STError(f"{self.pou.name} has no VAR_INPUT {k} (inputs: {sorted(self.inputs)})")
            setattr(self._s, v.name, _convert(v, x))
        with np.errstate(all="ignore"):
            self._call(self._s)
        return {v.name.lower(): getattr(self._s, v.name) for v in self.outputs}

    def __getitem__(self, name: str) -> Any:
        nm = name.upper()
        if nm not in self._declared:
            raise KeyError(name)
        val = getattr(self._s, nm)
        return list(val) if isinstance(val, list) else val


def parse_st(text: str, overflow: str = "error") -> Program:
    """Parse and translate every POU of ``text`` (see the module docstring)."""
    if overflow not in ("error", "inf"):
        raise ValueError("overflow must be 'error' or 'inf'")
    pous: dict[str, POU] = {}
    for p in _Parser(_lex(text)).program():
        if p.name in pous:
            raise STError(f"{p.name} is defined twice")
        pous[p.name] = p
    tr = _Translator(pous, overflow)
    lines: list[str] = []
    for p in pous.values():
        if p.kind == "FUNCTION":
            lines += tr.function_src(p)
        else:
            src = tr.block_src(p)
            src[0] = src[0].replace("def _init", f"def b_{p.name}_init")
            j = src.index("def _call(s):")
            src[j] = f"def b_{p.name}_call(s):"
            lines += src
    source = "\n".join(lines) + "\n"
    ns: dict[str, Any] = {"np": np, "_ix": _ix, "_rng": _rng, "_idiv": _idiv, "_imod": _imod,
                          "_for": _for, "_limit": _limit, "_to_int": _to_int, "STError": STError}
    ns.update(tr.consts)
    exec(compile(source, "<structured text>", "exec"), ns)  # our own translation of the text
    return Program(pous, ns, source)


def load_st(text: str, name: str, overflow: str = "error") -> FunctionBlock:
    """A fresh instance of FUNCTION_BLOCK ``name`` of ``text``."""
    return parse_st(text, overflow).block(name)


def st_function(text: str, name: str, overflow: str = "error") -> Any:
    """FUNCTION ``name`` of ``text`` as a Python callable (arguments converted to the declared types)."""
    return parse_st(text, overflow).function(name)
