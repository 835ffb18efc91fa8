"""Generated Structured Text *executed* (tests/st_interp.py) against SDPPIDPlus.step, live.

tests/test_codegen_st.py checks that blark parses the text; here every ST-supported case of
tests/test_codegen_cases.py (and both demonstrators) runs in closed loop with its plant through the
type-faithful ST interpreter, with the same scenario as the C tests (saturation, rate limit,
manual/auto switches with and without bypass_rate, NaN / inf / 1e308 readings), and is compared
with the Python controller: LREAL bit for bit for the fixed and affine kinds (the same operations
in the same order), 1e-12 of max|u| for lq (the Eq. 30 sums in another order); REAL (float32 in
every operation) within the float bound of docs/codegen.md (1e-4 of max|u|).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from st_interp import STError, load_st, parse_st, st_function
from test_codegen_cases import N_FAULTS, all_cases, closed_loop, demo_cases

from pidplus.codegen._spec import spec_of
from pidplus.codegen._st import generate_st

#: docs/codegen.md, the float variant: |u_float - u_python| <= 1e-4 x max|u|
FLOAT_BOUND = 1e-4


def _supported(case) -> bool:
    p = case.ctrl.schedule
    m = p.nb - case.ctrl.model.delay + 1
    return p.kind not in ("riccati", "place") and not (p.check_each and m >= 2)


CASES = [c for c in all_cases() + demo_cases() if _supported(c)]
IDS = [c.name for c in CASES]


class STController:
    """The generated FUNCTION_BLOCK behind the SDPPIDPlus calling convention.

    The block's ``manual`` input is level-triggered: ``set_manual`` keeps it TRUE with the value
    until ``set_auto`` (what SDPPIDPlus.set_manual means); ``reset()`` sets ``reset`` for the next
    call only.
    """

    def __init__(self, text: str, name: str = "FB", overflow: str = "error") -> None:
        self.fb = load_st(text, name, overflow)
        self._manual, self._u_manual, self._bypass, self._reset = False, 0.0, False, True
        self.out: dict = {}

    def reset(self) -> None:
        self._reset = True

    def set_manual(self, u: float, *, bypass_rate: bool = False) -> None:
        self._manual, self._u_manual, self._bypass = True, u, bypass_rate

    def set_auto(self) -> None:
        self._manual = self._bypass = False

    def step(self, r: float, y: float) -> float:
        self.out = self.fb.step(r=r, y=y, manual=self._manual, u_manual=self._u_manual,
                                bypass_rate=self._bypass, reset=self._reset)
        self._reset = False
        return float(self.out["u"])

    @property
    def k(self) -> list[float]:
        return [float(v) for v in self.fb["K"]]

    def counters(self) -> tuple[int, int, int]:
        o = self.out
        return o["n_limited"], o["n_nonfinite"], o["n_uncontrollable"]


def _st(case, real: str = "double", overflow: str = "error") -> STController:
    text = generate_st(spec_of(case.ctrl, "FB"), real)["FB.st"]
    return STController(text, "FB", overflow)


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_lreal_st_equals_python(case):
    py = case.ctrl
    stc = _st(case)
    y_py, u_py = closed_loop(case, py)
    y_st, u_st = closed_loop(case, stc)
    assert np.all(np.isfinite(u_py))
    scale = np.max(np.abs(u_py))
    if py.plan.kind in ("fixed", "affine"):
        np.testing.assert_array_equal(u_st, u_py)
    else:
        np.testing.assert_allclose(u_st, u_py, rtol=1e-12, atol=1e-12 * scale)
    np.testing.assert_allclose(y_st, y_py, rtol=1e-12, atol=1e-12 * np.max(np.abs(y_py)))
    np.testing.assert_allclose(stc.k, py.k, rtol=1e-12, atol=1e-12 * np.max(np.abs(py.k)))
    assert stc.counters() == (py.n_limited, py.n_nonfinite, py.n_uncontrollable)
    assert py.n_nonfinite == N_FAULTS and stc.out["status"] == 0
    assert type(stc.out["u"]) is np.float64


def test_the_scenarios_saturate_both_ways_and_rate_limit():
    """The comparison above is only as strong as the scenario: it must reach u_min and u_max in
    automatic mode (the clamp), and cases with a rate limit must be among them."""
    lo = hi = rate = 0
    for case in CASES:
        _, u = closed_loop(case, case.ctrl)
        c = case.ctrl
        lo += int(np.any(u == c.u_min))
        hi += int(np.any(u == c.u_max))
        rate += int(c.du_max is not None and c.n_limited > 0)
    assert lo >= 5 and hi >= 5 and rate >= 3, (lo, hi, rate)


FLOAT_CASES = [c for i, c in enumerate(CASES) if i % 2 == 0 or c.name in ("reeling", "bitumen")]


@pytest.mark.parametrize("case", FLOAT_CASES, ids=[c.name for c in FLOAT_CASES])
def test_real_st_within_the_float_bound(case):
    """``--real float``: every operation in float32.  overflow="inf": a REAL text that carries
    the 1.0E+150 guard bound and the 1.797E+308 "no limit" literals (outside the REAL range, see
    test_real_text_has_out_of_range_literals) runs with them as +/-inf, under which the guard
    still rejects NaN, inf and the 1e200/1e308 readings (they become inf too); a text with
    REAL-range constants is unaffected by the option."""
    py = case.ctrl
    stc = _st(case, "float", overflow="inf")
    _, u_py = closed_loop(case, py)
    _, u_st = closed_loop(case, stc)
    err = np.max(np.abs(u_st - u_py))
    assert err <= FLOAT_BOUND * np.max(np.abs(u_py)), err
    assert err > 0  # it really ran in single precision
    assert type(stc.out["u"]) is np.float32
    assert stc.counters()[1] == py.n_nonfinite == N_FAULTS


def test_real_text_has_out_of_range_literals():
    """Records the state of the REAL target: a strict load names the first literal a PLC compiler
    would refuse.  When the generator writes REAL-range constants this test must be inverted."""
    text = generate_st(spec_of(CASES[0].ctrl, "FB"), "float")["FB.st"]
    try:
        load_st(text, "FB")
    except STError as exc:
        assert "out of the REAL range" in str(exc)
    else:  # the generator was fixed: the strict load works and runs
        assert load_st(text, "FB").step(r=0.0, y=0.0)["status"] == 0


def _reeling():
    return next(c for c in CASES if c.name == "reeling")


def test_manual_nan_and_limits_match_python():
    """Reeling: a NaN reading holds u; manual 25 (above u_max) is clipped to u_max; a NaN manual
    value is refused (status 3, ignored); the return to auto is bumpless like Python's."""
    case = _reeling()
    py, stc = case.ctrl, _st(case)
    py.reset()
    for c in (py, stc):
        for _ in range(30):
            c.step(600.0, 300.0)
    assert stc.step(600.0, float("nan")) == py.step(600.0, float("nan"))
    assert stc.out["status"] == 1
    py.set_manual(25.0)
    stc.set_manual(25.0)
    assert stc.step(600.0, 310.0) == py.step(600.0, 310.0) == py.u_max
    stc.set_manual(float("nan"))
    assert stc.step(600.0, 311.0) == py.step(600.0, 311.0) == py.u_max
    assert stc.out["status"] == 3
    py.set_auto()
    stc.set_auto()
    for yk in (320.0, 330.0, 340.0):
        assert stc.step(600.0, yk) == py.step(600.0, yk)


def test_output_clamp_both_limits():
    """Far above / below the setpoint the output sits exactly on u_max / u_min in ST as in
    Python (the clamp ``IF UU < U_MIN ... ELSIF UU > U_MAX ...``)."""
    case = _reeling()
    py, stc = case.ctrl, _st(case)
    py.reset()
    seen = set()
    for k in range(60):
        y = 0.0 if k < 30 else 5000.0  # far below the setpoint, then far above
        a, b = py.step(600.0, y), stc.step(600.0, y)
        assert a == b, k
        seen.add(a)
    assert {py.u_min, py.u_max} <= seen


def test_reset_input_restarts_at_the_operating_point():
    case = _reeling()
    stc = _st(case)
    first = [stc.step(600.0, 100.0 + k) for k in range(5)]
    stc.reset()
    again = [stc.step(600.0, 100.0 + k) for k in range(5)]
    assert first == again


# ----------------------------------------------------------------- the interpreter itself
_ARITH = """
FUNCTION F : {T}
VAR_INPUT a : {T}; b : {T}; END_VAR
    F := ((a * b + a) / b - 0.1) * a;
END_FUNCTION
"""


@settings(max_examples=200, deadline=None)
@given(st.floats(-1e6, 1e6), st.floats(1e-3, 1e6))
def test_real_rounds_every_operation_to_float32(a, b):
    f32 = st_function(_ARITH.format(T="REAL"), "F")
    f64 = st_function(_ARITH.format(T="LREAL"), "F")
    A, B = np.float32(a), np.float32(b)
    want32 = ((A * B + A) / B - np.float32(0.1)) * A  # numpy float32: one rounding per operation
    assert f32(a, b) == want32 and type(f32(a, b)) is np.float32
    assert f64(a, b) == ((a * b + a) / b - 0.1) * a


def test_real_literals_round_once_from_the_decimal():
    # 1 + 2^-24 + 2^-60: the nearest double is 1 + 2^-24 (a float32 tie, which rounds to even: 1.0),
    # the exact decimal lies above the tie: the nearest float32 is 1 + 2^-23
    x = "1.000000059604644776257986737988403547205962240695953369140625"
    f = st_function(f"FUNCTION F : REAL\nVAR_INPUT a : REAL; END_VAR\nF := a * {x};\nEND_FUNCTION\n", "F")
    assert np.float32(float(x)) == np.float32(1.0)  # the double-rounding trap
    assert f(1.0) == np.nextafter(np.float32(1.0), np.float32(2.0))


@pytest.mark.parametrize(("body", "word"), [
    ("VAR_INPUT a : REAL; b : LREAL; END_VAR\nF := a + b;", "REAL and LREAL"),
    ("VAR_INPUT a : REAL; i : INT; END_VAR\nF := a * i;", "mismatch"),
    ("VAR_INPUT a : REAL; END_VAR\nF := a + 1.0E+50;", "out of the REAL range"),
    ("VAR_INPUT a : REAL; END_VAR\nWHILE a > 0.0 DO a := a - 1.0; END_WHILE;", "not supported"),
    ("VAR_INPUT a : REAL; A2 : REAL; a2 : REAL; END_VAR\nF := a;", "declared twice"),
    ("VAR_INPUT a : REAL; END_VAR\nF := q;", "not declared"),
])
def test_the_interpreter_refuses_what_a_plc_compiler_would(body, word):
    with pytest.raises(STError, match=word):
        parse_st(f"FUNCTION F : REAL\n{body}\nEND_FUNCTION\n")


def test_arrays_are_bounds_checked_at_run_time():
    text = """FUNCTION_BLOCK B
VAR_INPUT i : INT; END_VAR
VAR_OUTPUT v : LREAL; END_VAR
VAR A : ARRAY[1..3] OF LREAL := [1.0, 2.0, 3.0]; END_VAR
v := A[i];
END_FUNCTION_BLOCK
"""
    fb = load_st(text, "B")
    assert [fb.step(i=i)["v"] for i in (1, 2, 3)] == [1.0, 2.0, 3.0]
    for bad in (0, 4):
        with pytest.raises(STError, match="outside"):
            fb.step(i=bad)


def test_helper_functions_follow_the_python_evaluator():
    """MIN2/MAX2 propagate NaN like the expression evaluator's min/max; TANH is tanh to rounding."""
    from pidplus.model.expr import compile_tree, parse

    text = generate_st(spec_of(_reeling().ctrl, "FB"), "double")["FB.st"]
    prog = parse_st(text)
    mn, mx, th = prog.function("FB_MIN2"), prog.function("FB_MAX2"), prog.function("FB_TANH")
    pmin = compile_tree(parse("min(y[k-1], y[k-2])").tree)
    pmax = compile_tree(parse("max(y[k-1], y[k-2])").tree)
    vals = [-2.0, 0.0, 3.5, math.nan, math.inf, -math.inf]
    for a in vals:
        for b in vals:
            for f, pf in ((mn, pmin), (mx, pmax)):
                got, want = float(f(a, b)), float(pf([0.0, a, b], [0.0] * 3))
                assert got == want or (math.isnan(got) and math.isnan(want)), (a, b)
    for a in np.linspace(-20, 20, 81):
        assert abs(float(th(a)) - math.tanh(a)) <= 4e-16 * max(1.0, abs(math.tanh(a)))
