"""Fuzz the expression parser: every string either parses or raises ExprError (issue 13 item 5).

Bounded in time by ``max_examples`` (no deadline: the machine is shared and a timing is not what
is asserted).  Whatever parses must also evaluate without an exception on a history long enough
for its lags, and its tree must print back (``to_text``) to text that parses to the same tree.
"""

from __future__ import annotations

import warnings

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pidplus.model.expr import MAX_DEPTH, Expr, ExprError, parse, to_text

FUZZ = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])

TOKENS = [
    "y", "u", "k", "[", "]", "(", ")", ",", "+", "-", "*", "/", "**", "^", "//", "%", "=", "==",
    "<", ">", "!", ".", ":", ";", "'", '"', "#", "\\", "{", "}", "@", "&", "|", "~",
    "0", "1", "2", "3", "10", "1.5", ".5", "5.", "1e-5", "2.5E+3", "1e999", "0x10", "1.2.3", "1e",
    "y[k-1]", "u[k-2]", "y[k]", "y[k+1]", "u[k-0.5]", "y[k-10000]", "y[k-10001]", "y[1]",
    "sqrt", "exp", "log", "abs", "tanh", "min", "max", "clip", "x", "pi", "lambda", "__import__",
    "sqrt(", "max(", "clip(", "lo=", " ", "\t", "\n", "\x00", "\x1c", "²", "①", "৪", "٣", "é", "\u00a0",
]
ALPHABET = "yuk[]()+-*/,.0123456789eE sqrtexplogabsminaxcip^%=<>!'\"#:;{}_\t\n"


def _check(text: str) -> None:
    try:
        e = parse(text)
    except ExprError as err:
        assert isinstance(err, ValueError)
        assert err.column is not None and 1 <= err.column <= len(text) + 1
        assert "\n" not in str(err)
        return
    assert isinstance(e, Expr)
    ly = max(e.y_lags, default=0)
    lu = max(e.u_lags, default=0)
    Y = [0.5 + 0.1 * i for i in range(ly + 1)]
    U = [-0.25 + 0.05 * j for j in range(lu + 1)]
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        v = e(Y, U)
        a = e(np.array(Y)[:, None].repeat(2, 1), np.array(U)[:, None].repeat(2, 1))
    assert isinstance(v, float)
    assert a.shape == (2,)
    assert parse(to_text(e.tree)) == e  # Expr equality: iterative (the trees may be 5 000 deep)


@FUZZ
@given(st.text(alphabet=ALPHABET, max_size=60))
def test_random_grammar_characters(text):
    _check(text)


@FUZZ
@given(st.text(max_size=40))
def test_random_unicode_text(text):
    _check(text)


@FUZZ
@given(st.lists(st.sampled_from(TOKENS), max_size=30), st.sampled_from(["", " "]))
def test_random_token_soups(tokens, sep):
    _check(sep.join(tokens))


@settings(max_examples=100, deadline=None)
@given(
    st.integers(0, 3 * MAX_DEPTH),
    st.sampled_from(["(", "-", "sqrt(", "max(1, ", "2**", "+", "-("]),
    st.sampled_from(["y[k-1]", "1", ""]),
    st.booleans(),
)
def test_random_nesting(n, opener, core, close):
    closer = {"(": ")", "sqrt(": ")", "max(1, ": ")", "-(": ")"}.get(opener, "")
    _check(opener * n + core + (closer * n if close else ""))


@settings(max_examples=60, deadline=None)
@given(
    st.integers(1, 6000),
    st.sampled_from([" + ", " - ", "*", "/", ", "]),
    st.sampled_from(["y[k-1]", "2"]),
)
def test_random_long_chains(n, op, operand):
    _check(op.join([operand] * n))
