"""Issue 13 items 5-7: the expression parser and the model file are bounded, total functions.

Each reproduction of the issue is turned into an assertion: the error is an ExprError/ModelError
(never AssertionError, AttributeError, RecursionError or MemoryError), its message is one line
naming the limit or the character and its column, and nothing large is allocated on the way
(checked with tracemalloc, not with a clock).
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
import tracemalloc

import numpy as np
import pytest

from pidplus import LQ, SDPPIDPlus
from pidplus.errors import ModelError
from pidplus.model import (
    MAX_DEPTH,
    MAX_FILE_BYTES,
    MAX_LAG,
    MAX_LENGTH,
    MAX_ORDER,
    MAX_TERMS,
    MAX_TOML_DEPTH,
    SDPModel,
)
from pidplus.model.expr import Expr, ExprError, parse

#: an error path may allocate at most this much (bytes): the messages, a few tokens
SMALL = 2_000_000


def _raises_small(exc_type, fn, *args, small=SMALL, **kwargs):
    """Call ``fn``, assert it raises ``exc_type`` with a one-line message and a small peak."""
    tracemalloc.start()
    try:
        with pytest.raises(exc_type) as info:
            fn(*args, **kwargs)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < small, f"{peak} bytes allocated on the error path"
    msg = str(info.value)
    assert "\n" not in msg and len(msg) < 600, msg
    return info.value


def _at_depth(frames, fn):
    """Run ``fn`` with ``frames`` extra Python frames on the stack (like a deep caller)."""
    if frames == 0:
        return fn()
    return _at_depth(frames - 1, fn)


# ----------------------------------------------------------------------------- item 5: error types
def test_ExprError_is_a_ModelError_and_a_ValueError():
    assert issubclass(ExprError, ModelError)
    assert issubclass(ExprError, ValueError)


@pytest.mark.parametrize(
    "text, char, column",
    [
        ("y[k-1]**²", "²", 9),  # superscript two: was AssertionError (AttributeError under -O)
        ("①", "①", 1),  # circled digit one: idem
        ("u[k-৪]", "৪", 5),  # Bengali four (looks like 8): was lag 4 (item 7)
        ("1৪", "৪", 2),  # was the number 14 (item 7)
        ("y[k-1] * ٣", "٣", 10),  # Arabic-Indic three
        ("y[k-1]\u00a0+ 1", "\u00a0", 7),  # no-break space
        ("ｙ[k-1]", "ｙ", 1),  # fullwidth y
    ],
)
def test_non_ascii_is_an_error_naming_the_character_and_column(text, char, column):
    err = _raises_small(ExprError, parse, text)
    assert err.column == column and err.token == char
    assert f"at column {column}" in str(err) and "non-ASCII" in str(err)
    assert f"U+{ord(char):04X}" in str(err)


def test_ascii_whitespace_other_than_blanks_is_not_a_separator_surprise():
    # \x1c-\x1f are str.isspace() in Python but not whitespace in the grammar
    err = _raises_small(ExprError, parse, "1 +\x1c2")
    assert err.column == 4


def test_under_python_O_the_errors_are_still_ExprError():
    code = textwrap.dedent(
        """
        from pidplus.model.expr import ExprError, parse
        for text in ("y[k-1]**\\u00b2", "\\u2460", "(" * 200 + "1" + ")" * 200, "1" + " + 1" * 5000):
            try:
                parse(text)
            except ExprError:
                pass
            else:
                raise SystemExit("parsed " + text[:20])
        print("ok")
        """
    )
    out = subprocess.run([sys.executable, "-O", "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def test_200_nested_parentheses_are_an_ExprError_naming_MAX_DEPTH():
    err = _raises_small(ExprError, parse, "(" * 200 + "y[k-1]" + ")" * 200)
    assert "MAX_DEPTH = 32" in str(err) and err.column == MAX_DEPTH + 1


@pytest.mark.parametrize(
    "text",
    [
        "-" * 200 + "1",
        "2" + "**2" * 200,
        "sqrt(" * 200 + "1" + ")" * 200,
        "max(1, " * 200 + "1" + ")" * 200,
        "-(" * 100 + "1" + ")" * 100,
    ],
)
def test_every_kind_of_nesting_counts_toward_MAX_DEPTH(text):
    err = _raises_small(ExprError, parse, text)
    assert "MAX_DEPTH" in str(err)


def test_MAX_DEPTH_itself_is_accepted_and_evaluates():
    e = parse("(" * MAX_DEPTH + "y[k-1] + 1" + ")" * MAX_DEPTH)
    assert e([0.0, 2.0], []) == 3.0
    assert parse("-" * MAX_DEPTH + "2").value == 2.0


def test_a_1000_term_sum_parses_and_equals_the_sum():
    coefs = [((i * 7919) % 1000) / 997.0 for i in range(1000)]
    text = " + ".join(f"{c!r}*y[k-{1 + i % 5}]" for i, c in enumerate(coefs))
    e = parse(text)  # was RecursionError
    Y = [0.0, 1.5, -2.0, 0.25, 3.0, -1.0]
    expected = 0.0
    for i, c in enumerate(coefs):  # the same left-to-right order: bit-identical
        expected = expected + c * Y[1 + i % 5]
    assert e(Y, []) == expected
    assert e.scalar(Y, []) == expected
    batch = e(np.array(Y)[:, None] * np.ones((1, 3)), np.zeros((1, 3)))
    np.testing.assert_array_equal(batch, np.full(3, expected))


def test_more_than_MAX_TERMS_operands_is_an_ExprError():
    # the tokens of a MAX_LENGTH text are the parser's bounded workspace (a few MB)
    err = _raises_small(ExprError, parse, " + ".join(["y[k-1]"] * (MAX_TERMS + 1)), small=40_000_000)
    assert f"MAX_TERMS = {MAX_TERMS}" in str(err)


def test_more_than_MAX_LENGTH_characters_is_an_ExprError_without_echoing_the_text():
    err = _raises_small(ExprError, parse, "1" + " " * MAX_LENGTH)
    assert f"MAX_LENGTH = {MAX_LENGTH}" in str(err) and len(str(err)) < 400


def test_an_850_term_expression_evaluates_150_frames_deep():
    text = " - ".join(f"0.001*y[k-{1 + i % 3}]*u[k-{1 + i % 2}]" for i in range(850))
    e = parse(text)
    Y, U = [0.0, 1.0, 2.0, 3.0], [0.0, 0.5, 0.25]
    want = e(Y, U)
    assert _at_depth(150, lambda: e(Y, U)) == want
    assert _at_depth(150, lambda: e.scalar(Y, U)) == want
    arr = _at_depth(150, lambda: e(np.array(Y)[:, None], np.array(U)[:, None]))
    assert arr[0] == pytest.approx(want, rel=1e-12)


def test_the_controller_steps_with_an_850_term_parameter_150_frames_deep():
    # item 5: an expression that parses made step() raise RecursionError when called deep
    a1 = "-0.8 + " + " + ".join(["1e-6*y[k-1]"] * 849)
    model = SDPModel(a=[a1], b=[0.5], delay=1)
    ctrl = SDPPIDPlus(model, LQ(Q=1.0, R=1.0, frozen={"y": 0.1}), u_min=-10, u_max=10)
    u = _at_depth(150, lambda: [ctrl.step(1.0, 0.1 * k) for k in range(5)])
    assert all(np.isfinite(u))


@pytest.mark.parametrize(
    "text",
    [
        # the deepest shapes the limits allow: MAX_DEPTH levels each holding chains and calls
        "(" * (MAX_DEPTH - 1) + "y[k-1]" + " * 2 - 1)" * (MAX_DEPTH - 1),
        "clip(" * (MAX_DEPTH - 1) + "y[k-1]" + ", -1, 1)*2 - y[k-1]/3" * (MAX_DEPTH - 1),
        "2**" * (MAX_DEPTH - 1) + "y[k-1]",
        "-(" * (MAX_DEPTH // 2) + "y[k-1]*y[k-1]/2" + ")*3 + 1" * (MAX_DEPTH // 2),
    ],
)
def test_the_deepest_allowed_expressions_parse_and_evaluate_150_frames_deep(text):
    e = _at_depth(150, lambda: parse(text))
    with np.errstate(all="ignore"):
        _at_depth(150, lambda: e([0.0, 0.5], []))
        _at_depth(150, lambda: e(np.full((2, 3), 0.5), np.zeros((1, 3))))
    assert _at_depth(150, lambda: parse(e.tree and text)) == e  # equality is iterative too


def test_equality_and_hash_of_long_expressions_do_not_recurse():
    text = " + ".join(["y[k-1]"] * 1500)
    a, b = parse(text), parse(text)
    assert _at_depth(200, lambda: a == b and hash(a) == hash(b))
    assert a != parse(text + " + 1")


# ----------------------------------------------------------------------------- item 6: resources
@pytest.mark.parametrize("text", ["y[k-100000000]", "y[k-1000000000000]", "u[k-" + "9" * 5000 + "]"])
def test_huge_lags_are_refused_at_parse_time(text):
    err = _raises_small(ExprError, parse, text)  # was 46-70 s and 1.6 GB, or never returned
    assert f"MAX_LAG = {MAX_LAG}" in str(err) and err.column == 5


def test_MAX_LAG_itself_is_accepted():
    assert parse(f"y[k-{MAX_LAG}]").y_lags == (MAX_LAG,)


def test_parsing_cost_is_linear_in_the_length():
    # counts work, not time: the tokenizer makes one token per lexeme and the tree one node each
    from pidplus.model import expr as E

    for n in (10, 100, 1000):
        text = " + ".join(["0.5*y[k-1]"] * n)
        toks = E._tokenize(text)
        assert len(toks) == 9 * n - 1 + 1  # 8 tokens per term, n-1 '+', one end token
        assert sum(1 for _ in E.walk(parse(text).tree)) == 4 * n - 1


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(delay=3000), "MAX_ORDER"),  # was MemoryError (delay 1000: 8 GB) in the design
        (dict(delay=10**12), "MAX_ORDER"),
        (dict(lags=(1_000_000_000, 0)), "MAX_LAG"),  # never returned
        (dict(lags=(0, MAX_LAG + 1)), "MAX_LAG"),
    ],
)
def test_model_delay_and_lags_are_bounded_before_allocation(kwargs, match):
    err = _raises_small(ModelError, SDPModel, a=["0.1*y[k-1] - 0.5"], b=[1.0], **kwargs)
    assert match in str(err)


def test_model_orders_are_bounded():
    _raises_small(ModelError, SDPModel, a=[0.01] * (MAX_ORDER + 1), b=[1.0])
    _raises_small(ModelError, SDPModel, a=[0.01], b=[1.0] * MAX_ORDER, delay=2)
    m = SDPModel(a=[0.01], b=[1.0], delay=MAX_ORDER - 1)
    assert m.nb == MAX_ORDER - 1


def _model_file(tmp_path, body, name="m.toml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(body), encoding="utf-8")
    return p


@pytest.mark.parametrize(
    "body, key",
    [
        ('[model]\nlags = [1000000000, 0]\n[parameters]\na1 = -0.5\nb1 = 1.0\n', "lags"),
        ("[model]\ndelay = 3000\n[parameters]\na1 = -0.5\nb3000 = 1.0\n", "delay"),
        ("[model]\ndelay = 3000\n[parameters]\na1 = -0.5\nb1 = 1.0\n", "delay"),
        ("[model]\n[parameters]\na1000000000 = -0.5\nb1 = 1.0\n", "a1000000000"),
        ("[model]\n[parameters]\na1 = -0.5\nb1 = 1.0\nb99999999999999999999 = 1.0\n", "b9999"),
        ('[model]\n[parameters]\na1 = "y[k-100000000]"\nb1 = 1.0\n', "MAX_LAG"),
        ('[model]\n[parameters]\na1 = "0.1*u[k-৪]"\nb1 = 1.0\n', "U+09EA"),
        ('[model]\n[parameters]\na1 = "y[k-1]**²"\nb1 = 1.0\n', "non-ASCII"),
        ('[model]\n[parameters]\n"a১" = -0.5\nb1 = 1.0\n', "a১"),  # Bengali digit in a key
    ],
)
def test_model_file_bounds_are_one_line_errors_naming_file_and_key(tmp_path, body, key):
    path = _model_file(tmp_path, body)
    err = _raises_small(ModelError, SDPModel.load, path)
    assert str(path) in str(err) and key in str(err)


@pytest.mark.parametrize(
    "value",
    ["[" * 100_000 + "]" * 100_000, "{a = " * 5000 + "1" + "}" * 5000, "[" * 17 + "1" + "]" * 17],
)
def test_deeply_nested_toml_is_a_ModelError_not_RecursionError(tmp_path, value):
    body = f"[model]\n[parameters]\na1 = -0.5\nb1 = 1.0\n[identification]\nx = {value}\n"
    path = _model_file(tmp_path, body)
    err = _raises_small(ModelError, SDPModel.load, path)
    assert f"MAX_TOML_DEPTH = {MAX_TOML_DEPTH}" in str(err) and "line 6" in str(err)


def test_brackets_inside_strings_and_comments_do_not_count(tmp_path):
    deep = "[" * 40
    path = _model_file(
        tmp_path,
        f'[model] # {deep}\n[parameters]\na1 = "-0.5 + 0*y[k-1]"\nb1 = 1.0\n'
        f"[identification]\nnote = \"{deep}\\\"{deep}\"\nlit = '{deep}'\n"
        f'ml = """\n{deep}\n"""\nx = [[1, 2], [3]]\n',
    )
    m = SDPModel.load(path)
    assert m.meta["identification"]["note"] == deep + '"' + deep
    assert m.meta["identification"]["x"] == [[1, 2], [3]]


def test_oversized_and_non_utf8_model_files(tmp_path):
    big = tmp_path / "big.toml"
    big.write_bytes(b"[model]\n" + b"#" * (MAX_FILE_BYTES + 10) + b"\n")
    err = _raises_small(ModelError, SDPModel.load, big)
    assert "MAX_FILE_BYTES" in str(err) and str(big) in str(err)
    bad = tmp_path / "latin1.toml"
    bad.write_bytes("[model]\nname = 'Kessel \xfc'\n".encode("latin-1"))
    err = _raises_small(ModelError, SDPModel.load, bad)
    assert "UTF-8" in str(err) and str(bad) in str(err)


def test_invalid_toml_is_one_line_naming_the_file(tmp_path):
    path = _model_file(tmp_path, "[model\n")
    err = _raises_small(ModelError, SDPModel.load, path)
    assert str(path) in str(err) and "TOML" in str(err)


def test_sdp_states_with_non_ascii_raise_a_value_error_not_assertion():
    from pidplus.ident import sdp

    rng = np.random.default_rng(0)
    u = rng.normal(size=200)
    y = np.zeros(200)
    for k in range(1, 200):
        y[k] = 0.5 * y[k - 1] + u[k - 1]
    with pytest.raises(ValueError, match="non-ASCII"):
        sdp(u, y, (1, 1, 1), states={"a1": "y[k-1]**²"})


def test_expr_objects_from_the_old_format_still_work():
    e = parse("1e-5*y[k-3]**2 - 0.00135*y[k-3] - 0.995")
    assert isinstance(e, Expr) and e.tree == (
        "bin",
        "-",
        ("bin", "-", ("bin", "*", ("num", 1e-5), ("bin", "**", ("y", 3), ("num", 2.0))),
         ("bin", "*", ("num", 0.00135), ("y", 3))),
        ("num", 0.995),
    )
