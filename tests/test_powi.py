"""The integer-power rule (pidplus.model.expr.powi): x**n for a constant integer |n| <= POWI_MAX is
the left-to-right product in every evaluator, so they agree bit for bit on every input.

Checked over 10^5 random readings (and the readings where libm's pow and numpy's power disagree,
e.g. 846.111328125**3) for the scalar closures, the numpy evaluator, the numba kernel's postfix
interpreter and the generated C (compiled with gcc, the codegen flags).  The reference is an
independent route: the product folded by functools.reduce / math.prod, not the rule's code.
"""

from __future__ import annotations

import ctypes
import functools
import math
import operator

import numpy as np
import pytest

from pidplus.codegen._build import CFLAGS, compiler
from pidplus.codegen._emit import C_DOUBLE, ST_LREAL, emit
from pidplus.model.expr import POWI_MAX, ExprError, expand_powi, parse, powi, powi_exponent

N = 100_000
#: readings where Python's ** (libm pow) and numpy's power differ in the last bit, and edge values
SPECIAL = [846.111328125, 414.185546875, 605.0, -846.111328125, 0.0, -0.0, 1.0, -1.0, 1e-200, 1e200,
           -1e155, 5e-324, math.inf, -math.inf, math.nan]

EXPRESSIONS = [
    *(f"1.5*y[k-1]**{p} + 0.25" for p in (0, 1, 2, 3, 4, 5, 7, 8, 16, -1, -2, -3)),
    "y[k-1]**3",
    "y[k-1]**(1+2) - u[k-1]**2",  # a folded constant exponent
    "(y[k-1] - 0.5*u[k-1])**3",  # a non-sample base
    "1e-5*y[k-1]**2 - 0.00135*y[k-1] - 0.995",  # Eq. (37)'s shape (the fused closure)
    "0.25 - 3*u[k-1]**2 + y[k-1]",
    "2*y[k-1]**3 + 0.5*y[k-1] - 1",
    "y[k-1]**2*u[k-1]**-2",
]


def _readings() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(23)
    y = rng.uniform(-1e3, 1e3, N)
    u = rng.uniform(-1e3, 1e3, N)
    y[: len(SPECIAL)] = SPECIAL
    u[len(SPECIAL): 2 * len(SPECIAL)] = SPECIAL
    return y, u


def _same_bits(a: np.ndarray, b: np.ndarray) -> int:
    """Number of entries whose bits differ (NaN equals NaN, -0.0 differs from 0.0)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    nan = np.isnan(a) & np.isnan(b)
    return int(np.sum((a.view(np.int64) != b.view(np.int64)) & ~nan))


def _histories(y: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    Y = np.vstack([np.zeros_like(y), y])
    U = np.vstack([np.zeros_like(u), u])
    return Y, U


@pytest.mark.parametrize("text", EXPRESSIONS)
def test_scalar_and_numpy_evaluators_agree_bit_for_bit_on_integer_powers(text):
    e = parse(text)
    y, u = _readings()
    Y, U = _histories(y, u)
    with np.errstate(all="ignore"):
        arr = np.broadcast_to(np.asarray(e(Y, U), float), (N,))
        scal = np.array([e([0.0, a], [0.0, b]) for a, b in zip(y.tolist(), u.tolist(), strict=True)])
    assert _same_bits(scal, arr) == 0, text


@pytest.mark.parametrize("p", [2, 3, 4, 5, 6, 7, 11, 16])
def test_the_rule_is_the_left_to_right_product(p):
    """powi against math.prod (scalar) and functools.reduce (arrays), both left to right."""
    y, _ = _readings()
    e = parse(f"y[k-1]**{p}")
    with np.errstate(all="ignore"):
        ref_arr = functools.reduce(operator.mul, [y] * p)
        assert _same_bits(e.array(*_histories(y, y)), ref_arr) == 0
        assert _same_bits(1.0 / ref_arr, parse(f"y[k-1]**-{p}").array(*_histories(y, y))) == 0
    ref = [math.prod([v] * p) for v in y[len(SPECIAL):2000].tolist()]
    assert [powi(v, p) for v in y[len(SPECIAL):2000].tolist()] == ref
    # the case of the issue: libm's pow and numpy's power differ here, the rule does not
    assert powi(846.111328125, 3) == 846.111328125 * 846.111328125 * 846.111328125


def test_which_exponents_the_rule_covers():
    covered = (2, 2.0, -3.0, 0, 16, -16, np.float64(4.0))
    assert [powi_exponent(v) for v in covered] == [2, 2, -3, 0, 16, -16, 4]
    assert [powi_exponent(v) for v in (0.5, POWI_MAX + 1, -17.0, math.inf, math.nan, True)] == [None] * 6
    assert powi(math.nan, 0) == 1.0 and powi(0.0, 0) == 1.0  # as pow
    # beyond the rule: pow (no bit identity claimed between evaluators), same value to rounding
    e = parse("y[k-1]**17 + y[k-1]**0.5")
    assert e([0.0, 1.5], [0.0]) == pytest.approx(1.5**17 + 1.5**0.5, rel=1e-15)


def test_postfix_kernel_agrees_bit_for_bit_on_integer_powers():
    from pidplus.sim import _kernel

    y, u = _readings()
    Y, U = _histories(y, u)
    for text in EXPRESSIONS:
        e = parse(text)
        prog = _kernel.Program()
        _kernel.lower(e.tree, prog)
        prog.end()
        code, iop, fop, K = prog.arrays(1)[:4]
        assert _kernel.OP_POW not in code.tolist(), text  # every power here follows the rule
        stack, out = np.empty((code.size + 2, N)), np.empty((1, N))
        with np.errstate(all="ignore"):
            _kernel._exec(code, iop, fop, K, 0, np.ascontiguousarray(Y), np.ascontiguousarray(U), stack, out)
            ref = np.broadcast_to(np.asarray(e.array(Y, U), float), (N,))
        assert _same_bits(out[0], ref) == 0, text


@pytest.mark.skipif(compiler() is None, reason="no C compiler (cc/gcc) on this machine")
def test_generated_c_agrees_bit_for_bit_on_integer_powers(tmp_path):
    """Each expression as the C target emits it, compiled with the codegen flags, over the readings."""
    import subprocess

    y, u = _readings()
    Y, U = _histories(y, u)
    funcs = []
    for i, text in enumerate(EXPRESSIONS):
        c = emit(parse(text), C_DOUBLE("t_"))
        assert "pow(" not in c, c
        funcs.append(
            f"void f{i}(const double *y, const double *u, double *out, long n) {{\n"
            "  struct { double Y[2]; double U[2]; } st = {{0.0, 0.0}, {0.0, 0.0}}, *s = &st;\n"
            f"  long i;\n  for (i = 0; i < n; ++i) {{ s->Y[1] = y[i]; s->U[1] = u[i]; out[i] = {c}; }}\n}}\n"
        )
    src = tmp_path / "powers.c"
    src.write_text("#include <math.h>\n" + "\n".join(funcs))
    lib = tmp_path / "libpowers.so"
    subprocess.run([compiler(), *CFLAGS, "-shared", "-o", str(lib), str(src), "-lm"], check=True, timeout=120)
    L = ctypes.CDLL(str(lib))
    dp = ctypes.POINTER(ctypes.c_double)
    yc, uc = np.ascontiguousarray(y), np.ascontiguousarray(u)
    for i, text in enumerate(EXPRESSIONS):
        out = np.empty(N)
        f = L[f"f{i}"]
        f.argtypes = [dp, dp, dp, ctypes.c_long]
        f(yc.ctypes.data_as(dp), uc.ctypes.data_as(dp), out.ctypes.data_as(dp), N)
        with np.errstate(all="ignore"):
            ref = np.broadcast_to(np.asarray(parse(text).array(Y, U), float), (N,))
        assert _same_bits(out, ref) == 0, text


def test_structured_text_writes_integer_powers_as_products():
    """No EXPT(x, 2.0) for a square (issue 21); a non-integer power stays EXPT."""
    st = emit(parse("1e-5*y[k-3]**2 - 0.00135*y[k-3] - 0.995"), ST_LREAL())
    assert "EXPT" not in st and "(YH[3] * YH[3])" in st
    assert emit(parse("y[k-1]**-2"), ST_LREAL()) == "(1.00000000000000000E+00 / (YH[1] * YH[1]))"
    assert "EXPT(UH[1], 5.00000000000000000E-01)" in emit(parse("u[k-1]**0.5"), ST_LREAL())


def test_expand_powi_is_bounded():
    t = expand_powi(parse("(y[k-1] + u[k-1])**3").tree)
    b = ("bin", "+", ("y", 1), ("u", 1))
    assert t == ("bin", "*", ("bin", "*", b, b), b)
    with pytest.raises(ExprError, match="expand to more than"):
        expand_powi(parse("((((y[k-1]**16)**16)**16)**16)").tree)


@pytest.mark.parametrize("n", range(1, 9))
def test_fixed_point_target_expands_powers_by_the_same_rule(n):
    """The fixed-point C/Verilog expand x**n (1..8) themselves: the same products, same order."""
    from pidplus.codegen._emit import fold_constants
    from pidplus.codegen._fixed import _poly_tree

    tree = parse(f"0.5*y[k-1]**{n} - 2*(u[k-2] + 1)**{n}").tree
    assert _poly_tree(tree) == expand_powi(fold_constants(tree))


def test_specialised_kernel_computes_integer_powers_as_the_generic_one():
    """The generated numba source calls the same products (_powi): traces equal bit for bit."""
    from test_kernel_src import _identical, _run

    from pidplus import LQ, SDPModel, SDPPIDPlus
    from pidplus.sim import _kernel

    model = SDPModel(a=["-0.7 + 1e-3*y[k-1]**3 - 2e-4*u[k-2]**4 + 1e-4*y[k-1]**(1+1)"],
                     b=["0.5 + 1e-3*(1 + 0.1*u[k-1]**2)**-1"], delay=2, dt=1.0)
    ctrl = SDPPIDPlus(model, LQ(Q=1.0, R=2.0, frozen={"y": 0.0, "u": 0.0}), u_min=-3.0, u_max=3.0)
    kp, why = _kernel.plan(model, ctrl, 9)
    assert kp is not None, why
    assert _kernel.OP_POWI in kp.plant[0].tolist()
    r = np.r_[np.zeros(5), np.full(55, 1.5)]
    kw = dict(noise_std=0.05, seed=3)
    _identical(_run(kp, ctrl, r, False, **kw), _run(kp, ctrl, r, True, **kw))
