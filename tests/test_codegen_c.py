"""Generated C99 (double and float) against SDPPIDPlus.step, live, on closed loops of every case.

Each case (tests/test_codegen_cases.py: random models for n 1-4, m 1-3, delay 1-4, every gain
kind, both n = 1 forms, the incremental law, SDPs in y and u, saturation, rate limit, manual/auto
switches, NaN and inf readings; and both demonstrators) runs in closed loop with its plant twice:
once with the Python controller and once with the compiled C one.  All generated sources are
compiled once per module with ``cc -std=c99 -Wall -Wextra -Werror -pedantic``.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_codegen_cases import N_FAULTS, all_cases, closed_loop, demo_cases

from pidplus.codegen._build import CController, build_shared, compiler
from pidplus.codegen._c import generate_c
from pidplus.codegen._spec import spec_of

pytestmark = pytest.mark.skipif(compiler() is None, reason="no C compiler (cc/gcc) on this machine")

CASES = all_cases() + demo_cases()
IDS = [c.name for c in CASES]
#: float variant: |u_float - u_python| <= FLOAT_BOUND * max|u_python| over the run (measured
#: worst case about 1e-5 for the LQ kinds; pole placement is excluded, see docs/codegen.md)
FLOAT_BOUND = 1e-4


def _build(tmp, real: str, cases):
    srcs = []
    for i, case in enumerate(cases):
        nm = f"{real[0]}{i}"
        for fname, text in generate_c(spec_of(case.ctrl, nm), real).items():
            (tmp / fname).write_text(text)
        srcs.append(tmp / f"{nm}.c")
    return build_shared(srcs, tmp / f"libcases_{real}.so")


@pytest.fixture(scope="module")
def lib_double(tmp_path_factory):
    return _build(tmp_path_factory.mktemp("c_double"), "double", CASES)


FLOAT_CASES = [c for c in CASES if c.ctrl.plan.kind != "place"][::3] + demo_cases()


@pytest.fixture(scope="module")
def lib_float(tmp_path_factory):
    return _build(tmp_path_factory.mktemp("c_float"), "float", FLOAT_CASES)


@pytest.mark.parametrize("i", range(len(CASES)), ids=IDS)
def test_double_equals_python(lib_double, i):
    case = CASES[i]
    py = case.ctrl
    cc = CController(lib_double, f"d{i}", "double", py.u0, py.y0)
    y_py, u_py = closed_loop(case, py)
    y_c, u_c = closed_loop(case, cc)
    assert np.all(np.isfinite(u_py))
    scale = np.max(np.abs(u_py))
    if py.plan.kind in ("fixed", "affine"):
        # the same operations in the same order as Python: bit-identical
        np.testing.assert_array_equal(u_c, u_py)
    else:  # numpy/LAPACK sum in their own order (BLAS dot, dgesv): rounding-level agreement
        np.testing.assert_allclose(u_c, u_py, rtol=1e-12, atol=1e-12 * scale)
    np.testing.assert_allclose(y_c, y_py, rtol=1e-12, atol=1e-12 * np.max(np.abs(y_py)))
    np.testing.assert_allclose(cc.k, py.k, rtol=1e-12, atol=1e-12 * np.max(np.abs(py.k)))
    assert (cc.n_limited, cc.n_nonfinite, cc.n_uncontrollable) == (py.n_limited, py.n_nonfinite,
                                                                   py.n_uncontrollable)
    assert py.n_nonfinite == N_FAULTS  # the scenario reached every guard


@pytest.mark.parametrize("i", range(len(FLOAT_CASES)), ids=[c.name for c in FLOAT_CASES])
def test_float_within_bound(lib_float, i):
    case = FLOAT_CASES[i]
    py = case.ctrl
    cc = CController(lib_float, f"f{i}", "float", py.u0, py.y0)
    _, u_py = closed_loop(case, py)
    _, u_c = closed_loop(case, cc)
    err = np.max(np.abs(u_c - u_py))
    assert err <= FLOAT_BOUND * np.max(np.abs(u_py)), err
    assert err > 0  # it really ran in single precision


def test_generated_c_has_no_dynamic_memory_or_globals():
    case = CASES[0]
    files = generate_c(spec_of(case.ctrl, "chk"), "double")
    src = files["chk.c"]
    assert "malloc" not in src and "free(" not in src
    assert [ln for ln in src.splitlines() if ln.startswith("#include")] == ["#include <math.h>",
                                                                             '#include "chk.h"']
    # file-scope declarations are functions only (tables are function-local static const)
    for ln in src.splitlines():
        if ln and not ln[0].isspace() and not ln.startswith(("#", "/*", " *", "}", "typedef")):
            assert "(" in ln, ln


def test_manual_and_nan_semantics_match(lib_double):
    """set_manual clips to the limits, a NaN manual value is refused, NaN readings hold u."""
    i = IDS.index("reeling")
    py = CASES[i].ctrl
    cc = CController(lib_double, f"d{i}", "double", py.u0, py.y0)
    py.reset()
    for c in (py, cc):
        for _ in range(30):
            c.step(600.0, 300.0)
    assert cc.step(600.0, float("nan")) == py.step(600.0, float("nan"))
    with pytest.raises(ValueError):
        cc.set_manual(float("nan"))
    py.set_manual(25.0)
    cc.set_manual(25.0)
    assert cc.step(600.0, 310.0) == py.step(600.0, 310.0) == py.u_max
    py.set_auto()
    cc.set_auto()
    assert cc.step(600.0, 320.0) == py.step(600.0, 320.0)


@pytest.mark.parametrize(("kw", "word"), [({"structure": "forward"}, "structure='forward'"),
                                          ({"dy_max": 1.0}, "dy_max")])
def test_unsupported_options_are_refused_naming_the_option(kw, word, tmp_path):
    from pidplus import LQ, SDPModel, SDPPIDPlus
    from pidplus.codegen import generate
    from pidplus.errors import ConfigError

    m = SDPModel(a=["-0.5 + 0.1*tanh(y[k-1])"], b=[1.0], delay=1)
    c = SDPPIDPlus(m, LQ(Q=1.0, R=1.0, frozen={"y": 0.0}), u_min=-1, u_max=1, **kw)
    with pytest.raises(ConfigError, match=word.replace("(", r"\(")) as exc:  # y_range: generated
        generate(c, "c", tmp_path / "out")
    assert "\n" not in str(exc.value) and not (tmp_path / "out").exists()


def test_folding_keeps_the_python_values():
    """fold_constants (maximal signal-free subtrees through compile_tree) evaluates exactly like
    the controller's compiled expression, domain edges (log of 0, 0/0, overflow) included."""
    from pidplus.codegen._emit import fold_constants
    from pidplus.model.expr import compile_tree, parse, walk

    texts = ["2*3*y[k-1] + sqrt(2)*exp(-1) - u[k-2]/7", "log(0)*0 + y[k-1]", "(1e308*10)*y[k-1]",
             "clip(y[k-1], -sqrt(3), 2**0.5) + max(1, 2, 3)*tanh(u[k-1]) - (0/0)*0",
             "-(-(2.5))*y[k-2]**2 - min(4, abs(-3))"]
    rng = np.random.default_rng(0)
    for t in texts:
        tree = parse(t).tree
        folded = fold_constants(tree)
        assert sum(n[0] == "num" for n in walk(folded)) < sum(n[0] == "num" for n in walk(tree))
        f0, f1 = compile_tree(tree), compile_tree(folded)
        for _ in range(20):
            Y, U = [0.0, *rng.normal(0, 3, 3)], [0.0, *rng.normal(0, 3, 3)]
            with np.errstate(all="ignore"):
                a, b = float(f0(Y, U)), float(f1(Y, U))
            assert a == b or (a != a and b != b), t
