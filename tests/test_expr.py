"""Tests for pidplus.model.expr: the whitelist expression parser/compiler."""

from __future__ import annotations

import math
import pickle
import timeit
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pidplus.model.expr import FUNCTIONS, Expr, ExprError, parse

EQ37 = "1e-5*y[k-3]**2 - 0.00135*y[k-3] - 0.995"
EQ42 = "0.0675*u[k-3] - 0.0564*u[k-2] + 0.2836"


# ----------------------------------------------------------------------------- values
def test_eq37_value_by_hand():
    e = parse(EQ37)
    Y = [float("nan"), 1.0, 2.0, 30.0]
    # 1e-5*900 - 0.00135*30 - 0.995 = 0.009 - 0.0405 - 0.995
    assert e(Y, []) == pytest.approx(-1.0265, abs=1e-15)
    assert e.y_lags == (3,)
    assert e.u_lags == ()
    assert not e.constant
    assert e.text == EQ37


def test_eq42_value_by_hand():
    e = parse(EQ42)
    U = [0.0, 0.0, 2.0, 4.0]
    assert e([], U) == pytest.approx(0.0675 * 4 - 0.0564 * 2 + 0.2836, rel=1e-15)
    assert e.u_lags == (2, 3)
    assert e.y_lags == ()


@pytest.mark.parametrize(
    "text, value",
    [
        ("1", 1.0),
        ("1e-5", 1e-5),
        (".5", 0.5),
        ("5.", 5.0),
        ("2.5E+3", 2500.0),
        ("1 + 2 * 3", 7.0),
        ("(1 + 2) * 3", 9.0),
        ("7 - 2 - 1", 4.0),
        ("8 / 4 / 2", 1.0),
        ("-2**2", -4.0),
        ("(-2)**2", 4.0),
        ("2**-1", 0.5),
        ("2**3**2", 512.0),
        ("-2**-2", -0.25),
        ("--3", 3.0),
        ("+3 - -3", 6.0),
        ("2*-3", -6.0),
        ("sqrt(16)", 4.0),
        ("exp(0)", 1.0),
        ("log(exp(2))", 2.0),
        ("abs(-3)", 3.0),
        ("tanh(0)", 0.0),
        ("min(3, 1, 2)", 1.0),
        ("max(3, 1, 2)", 3.0),
        ("clip(5, 0, 1)", 1.0),
        ("clip(-5, 0, 1)", 0.0),
        ("clip(0.5, 0, 1)", 0.5),
    ],
)
def test_constant_values(text, value):
    e = parse(text)
    assert e.constant
    assert e.value == pytest.approx(value, rel=1e-15)
    assert e([], []) == pytest.approx(value, rel=1e-15)


def test_signals_and_functions_by_hand():
    Y = [None, 2.0, -3.0]
    U = [None, 0.25, 4.0]
    assert parse("y[k-1]*u[k-2] - y[ k - 2 ]")(Y, U) == 2.0 * 4.0 + 3.0
    assert parse("sqrt(u[k-2]) + abs(y[k-2])")(Y, U) == 2.0 + 3.0
    assert parse("min(y[k-1], y[k-2], u[k-1])")(Y, U) == -3.0
    assert parse("max(y[k-1], u[k-2])")(Y, U) == 4.0
    assert parse("clip(y[k-2], -1, 1)")(Y, U) == -1.0
    assert parse("exp(u[k-1])")(Y, U) == pytest.approx(math.exp(0.25))
    assert parse("log(u[k-2])")(Y, U) == pytest.approx(math.log(4.0))
    assert parse("tanh(y[k-1])")(Y, U) == pytest.approx(math.tanh(2.0))
    assert parse("y[k-1]**u[k-2]")(Y, U) == 16.0
    assert parse("u[k-2]**0.5")(Y, U) == 2.0
    assert parse("1/y[k-1] + y[k-1]/4")(Y, U) == 1.0


def test_lag_zero_and_lag_sets():
    e = parse("y[k] + u[k] + y[k-0] + y[k-2]*y[k-2] + u[k-5]")
    assert e.y_lags == (0, 2)
    assert e.u_lags == (0, 5)
    assert e([1.0, 0.0, 3.0], [1.0, 0, 0, 0, 0, 2.0]) == 1 + 1 + 1 + 9 + 2


def test_ieee_semantics_instead_of_exceptions():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        assert math.isnan(parse("sqrt(y[k-1])")([0, -1.0], []))
        assert parse("log(y[k-1])")([0, 0.0], []) == -math.inf
        assert parse("1/y[k-1]")([0, 0.0], []) == math.inf
        assert math.isnan(parse("y[k-1]**(1/3)")([0, -8.0], []))  # never complex
        assert parse("exp(y[k-1])")([0, 1000.0], []) == math.inf
        assert math.isnan(parse("min(y[k-1], 1)")([0, math.nan], []))
        assert math.isnan(parse("max(1, y[k-1])")([0, math.nan], []))
    assert parse("log(0)").value == -math.inf
    assert math.isnan(parse("(-8)**(1/3)").value)


def test_integer_inputs_are_fine():
    assert parse("y[k-1]**-1")([0, 2], []) == 0.5
    assert parse("y[k-1]**-1")(np.array([0, 2]), None) == 0.5


# ----------------------------------------------------------------------------- arrays
BATCH_EXPRS = [
    EQ37,
    EQ42,
    "sqrt(abs(y[k-1])) + exp(-u[k-1]) * log(1 + y[k-2]**2)",
    "min(y[k-1], u[k-1], 0.3) - max(y[k-2], -0.1) + clip(u[k-2], -0.5, 0.5)",
    "tanh(y[k-1] * u[k-2]) / (2 + y[k-2])",
    "abs(y[k-1])**u[k-1]",
    "-y[k-1]**2 + 2**-u[k-2]",
]


@pytest.mark.parametrize("text", BATCH_EXPRS)
def test_batch_equals_scalar_loop(text):
    rng = np.random.default_rng(0)
    Y = rng.uniform(0.0, 50.0, size=(4, 37))
    U = rng.uniform(0.0, 10.0, size=(4, 37))
    e = parse(text)
    batch = e(Y, U)
    assert isinstance(batch, np.ndarray)
    assert batch.shape == (37,)
    loop = np.array([e(Y[:, i].tolist(), U[:, i].tolist()) for i in range(37)])
    np.testing.assert_allclose(batch, loop, rtol=1e-13, atol=0)


def test_batch_constant_broadcasts_and_1d_arrays_give_float():
    Y = np.zeros((3, 5))
    out = parse("2 + 3")(Y, None)
    assert out.shape == (5,)
    np.testing.assert_array_equal(out, 5.0)
    out = parse("u[k-1]*0 + 1")(None, np.zeros((2, 4)))
    assert out.shape == (4,)
    v = parse(EQ37)(np.array([0.0, 0.0, 0.0, 30.0]), None)
    assert isinstance(v, float)
    assert v == pytest.approx(-1.0265)


def test_list_of_arrays_works():
    rows = [np.zeros(3), np.array([1.0, 4.0, 9.0])]
    np.testing.assert_allclose(parse("sqrt(y[k-1])")(rows, None), [1.0, 2.0, 3.0])


def test_too_short_history_is_a_clear_error():
    e = parse("y[k-3] + u[k-1]")
    with pytest.raises(IndexError, match=r"Y\[0\.\.3\]"):
        e([0.0, 1.0], [0.0, 1.0])
    with pytest.raises(IndexError, match=r"Y\[0\.\.3\]"):
        e(np.zeros((2, 4)), np.zeros((2, 4)))


# ----------------------------------------------------------------------------- properties
coef = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(
    coefs=st.lists(coef, min_size=1, max_size=8),
    values=st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=9, max_size=9),
)
def test_linear_combination_property(coefs, values):
    text = " + ".join(f"{c!r}*y[k-{i}]" for i, c in enumerate(coefs, 1))
    e = parse(text)
    assert e.y_lags == tuple(range(1, len(coefs) + 1))
    direct = 0.0
    for i, c in enumerate(coefs, 1):
        direct = direct + c * values[i]
    got = e(values, [])
    assert got == pytest.approx(direct, rel=1e-12, abs=1e-9)
    # batch of one run equals the scalar value
    arr = np.array(values)[:, None]
    assert e(arr, None)[0] == pytest.approx(direct, rel=1e-12, abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(a=st.floats(-100, 100), b=st.floats(-100, 100), c=st.floats(0.1, 10))
def test_precedence_matches_python(a, b, c):
    # reference values computed by Python's own arithmetic on the same numbers
    Y = [0.0, a, b, c]
    assert parse("y[k-1] + y[k-2] * y[k-3]")(Y, []) == a + b * c
    assert parse("y[k-1] - y[k-2] - y[k-3]")(Y, []) == (a - b) - c
    assert parse("y[k-1] / y[k-3] / y[k-3]")(Y, []) == (a / c) / c
    assert parse("-y[k-3]**2")(Y, []) == -(c**2)
    assert parse("y[k-3]**-1")(Y, []) == c**-1
    assert parse("(y[k-1] + y[k-2]) * y[k-3]")(Y, []) == (a + b) * c


# ----------------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    "text, token, column",
    [
        ("2 * x", "x", 5),
        ("y[k-1]^2", "^", 7),
        ("y[k+1]", "+", 4),
        ("y[k-1.5]", "1.5", 5),
        ("y[3]", "3", 3),
        ("y[k-i]", "i", 5),
        ("y[k*2]", "*", 4),
        ("y[k-1-1]", "-", 6),
        ("y", "y", 1),
        ("k + 1", "k", 1),
        ("u(1)", "u", 1),
        ("sqrt", "sqrt", 1),
        ("sqrt(1, 2)", "sqrt", 1),
        ("min(1)", "min", 1),
        ("max()", "max", 1),
        ("clip(1, 2)", "clip", 1),
        ("exp(1, 2, 3)", "exp", 1),
        ("y[k-1] < 2", "<", 8),
        ("y[k-1] == 2", "==", 8),
        ("y[k-1] >= 2", ">=", 8),
        ("'abc'", "'", 1),
        ('"abc"', '"', 1),
        ("min(y[k-1], a=2)", "a", 13),
        ("y.__class__", ".", 2),
        ("__import__('os')", "__import__", 1),
        ("(lambda: 1)()", "lambda", 2),
        ("1e", "1e", 1),
        ("2x", "2x", 1),
        ("0x10", "0x10", 1),
        ("1.2.3", "1.2.3", 1),
        ("1 2", "2", 3),
        ("(1 + 2", "(", 1),
        ("1 + 2)", ")", 6),
        ("1 +", "", 4),
        ("()", ")", 2),
        ("y[k-1] // 2", "//", 8),
        ("y[k-1] % 2", "%", 8),
        ("1e999", "1e999", 1),
        ("pi * 2", "pi", 1),
        ("Sqrt(2)", "Sqrt", 1),
        ("math.sqrt(2)", "math", 1),
        ("y[k-1][0]", "[", 7),
        ("x if y else z", "x", 1),
        ("[1, 2]", "[", 1),
        ("y[k-1]; 1", ";", 7),
        ("a = 1", "a", 1),
    ],
)
def test_errors_name_token_and_column(text, token, column):
    with pytest.raises(ExprError) as info:
        parse(text)
    err = info.value
    assert isinstance(err, ValueError)
    assert err.token == token
    assert err.column == column
    msg = str(err)
    assert f"at column {column}" in msg
    assert f'in "{text}"' in msg
    if token:
        assert token in msg


def test_caret_suggests_double_star():
    with pytest.raises(ExprError, match=r"\*\*"):
        parse("y[k-1]^2")


def test_specific_messages():
    with pytest.raises(ExprError, match="unknown name 'x' at column 5"):
        parse("2 * x")
    with pytest.raises(ExprError, match="future sample"):
        parse("u[k+1]")
    with pytest.raises(ExprError, match="non-integer lag"):
        parse("u[k-0.5]")
    with pytest.raises(ExprError, match="keyword argument"):
        parse("clip(y[k-1], lo=0, hi=1)")
    with pytest.raises(ExprError, match="takes exactly 3 arguments, got 2"):
        parse("clip(y[k-1], 0)")
    with pytest.raises(ExprError, match="at least 2 arguments"):
        parse("max(y[k-1])")
    with pytest.raises(ExprError, match="attribute"):
        parse("y.__class__")
    with pytest.raises(ExprError, match="empty expression"):
        parse("   ")


@pytest.mark.parametrize(
    "text",
    [
        "__import__('os')",
        "__import__('os').system('true')",
        "(lambda: 1)()",
        "y.__class__",
        "().__class__.__bases__[0].__subclasses__()",
        "open('/etc/passwd')",
        "eval('1')",
        "exec('1')",
        "globals()",
        "y[k-1].real",
        "[x for x in y]",
        "{1: 2}",
        "f'{1}'",
        "y[k-1] if 1 else 0",
        "not y[k-1]",
        "y[k-1] and 1",
    ],
)
def test_code_injection_rejected(text):
    with pytest.raises(ExprError):
        parse(text)


def test_non_string_rejected():
    with pytest.raises(TypeError):
        parse(1.5)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- object API
def test_expr_object_api():
    e = parse(EQ37)
    assert isinstance(e, Expr)
    assert repr(e) == f"Expr({EQ37!r})"
    assert str(e) == EQ37
    assert parse(e) is e
    e2 = pickle.loads(pickle.dumps(e))
    assert e2.text == EQ37
    assert e2 == e
    assert hash(e2) == hash(e)
    assert e2([0, 0, 0, 30.0], []) == e([0, 0, 0, 30.0], [])
    assert parse("3").constant and parse("3").value == 3.0
    assert not e.constant and e.value is None
    assert set(FUNCTIONS) == {"sqrt", "exp", "log", "abs", "min", "max", "clip", "tanh"}


def test_evaluation_is_fast():
    e = parse(EQ37)
    Y = [0.0, 1.0, 2.0, 30.0]
    U = [0.0]
    n = 20000
    best = min(timeit.repeat(lambda: e(Y, U), number=n, repeat=5)) / n
    # target < 2 us on Python floats; allow headroom for slow/loaded CI machines
    assert best < 6e-6, f"{best * 1e6:.2f} us per evaluation"
