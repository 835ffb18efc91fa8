"""PLC-safe Structured Text for REAL-only PLCs (issue 21 item 2): with ``--real float`` every literal
lies inside REAL's range (no 1.0E+150 guard, no +/-1.797E+308 "no limit"), no EXPT (integer powers
are products), the text parses with blark and runs on float32 semantics (tests/st_interp.py, strict:
an out-of-range literal would be an error) within the float bound of Python, for both demonstrators
and a model whose scheduling signal goes negative through a squared SDP."""

from __future__ import annotations

import re

import numpy as np
import pytest
from st_interp import load_st

from pidplus import LQ, SDPModel, SDPPIDPlus
from pidplus.codegen._spec import spec_of
from pidplus.codegen._st import FLT_MAX, generate_st
from pidplus.errors import ConfigError
from pidplus.sim.plants import bitumen_tank, reeling_machine

FLOAT_BOUND = 1e-4  # docs/codegen.md: |u_float - u_python| <= 1e-4 max|u|
NUM = re.compile(r"(?<![\w.])(\d+\.\d*(?:E[+-]?\d+)?|\d+E[+-]?\d+)")


def _negative_square():
    """a1 = -0.7 + 0.02 y[k-1]^2: the gain changes with y^2 while y runs from +3 to -4."""
    m = SDPModel(a=["-0.7 + 0.02*y[k-1]**2"], b=[0.4], delay=1)
    return SDPPIDPlus(m, LQ(Q=1.0, R=1.0, frozen={"y": -2.0}), u_min=-20.0, u_max=20.0, y0=0.0)


def _cases():
    k = np.arange(400)
    neg_y = 3.0 * np.cos(k / 40.0) - 1.0 + 0.05 * np.sin(k * 1.7)
    neg_r = np.where(k < 200, -2.0, -3.5)
    out = []
    for name, mk in (("reeling", reeling_machine), ("bitumen", bitumen_tank)):
        d = mk()
        c = d.controller()
        run = d.run(c, seed=2, noise_std=d.noise_std or 0.1)
        out.append((name, c, np.asarray(run.r, float), np.asarray(run.ym, float)))
    out.append(("negsq", _negative_square(), neg_r, neg_y))
    return out


CASES = _cases()


@pytest.mark.parametrize(("name", "ctrl", "r", "y"), CASES, ids=[c[0] for c in CASES])
def test_real_text_is_plc_safe_and_runs_in_float32(name, ctrl, r, y):
    text = generate_st(spec_of(ctrl, "FB"), "float")["FB.st"]
    code = re.sub(r"\(\*.*?\*\)", "", text, flags=re.S)
    assert "LREAL" not in code and "EXPT" not in code.upper()
    lits = [float(m) for m in NUM.findall(code)]
    assert lits and max(abs(v) for v in lits) <= FLT_MAX
    assert "1.0E+150" not in code and "1.79769" not in code
    fb = load_st(text, "FB")  # strict: a literal out of REAL's range is an error here
    ctrl.reset()
    u_py, u_st = [], []
    y = y.copy()
    y[len(y) // 3] = np.nan  # a rejected sample: the finiteness guard of the REAL text
    for i, (rk, yk) in enumerate(zip(r, y, strict=True)):
        u_py.append(ctrl.step(float(rk), float(yk)))
        out = fb.step(r=float(rk), y=float(yk), reset=(i == 0), manual=False, u_manual=0.0, bypass_rate=False)
        assert type(out["u"]) is np.float32
        u_st.append(float(out["u"]))
    u_py, u_st = np.array(u_py), np.array(u_st)
    err = np.max(np.abs(u_st - u_py))
    assert err <= FLOAT_BOUND * np.max(np.abs(u_py)), (name, err)
    assert ctrl.n_nonfinite == int(fb["n_nonfinite"]) == 1
    if name == "negsq":  # the squared SDP of a negative signal really schedules the gain
        assert np.nanmax(y) - np.nanmin(y) > 6 and np.nanmin(y) < -3.5
        assert ctrl.n_uncontrollable == 0


def test_real_refuses_a_constant_beyond_its_range():
    m = SDPModel(a=["-0.5 + 1e-40*y[k-1]*1e80"], b=[1.0], delay=1)  # folds to 1e40
    c = SDPPIDPlus(m, LQ(Q=1.0, R=1.0, frozen={"y": 0.0}), u_min=-1, u_max=1)
    generate_st(spec_of(c, "FB"), "double")
    with pytest.raises(ConfigError, match="REAL's range"):
        generate_st(spec_of(c, "FB"), "float")


@pytest.mark.slow  # blark parses, ~15 s each
def test_real_and_lreal_parse_with_blark():
    blark_parse = pytest.importorskip("blark.parse", reason="blark (PyPI) is needed to parse the ST")
    name, ctrl, _, _ = CASES[2]
    for real in ("float", "double"):
        text = generate_st(spec_of(ctrl, "FB"), real)["FB.st"]
        result = blark_parse.parse_source_code(text)
        items = list(result.items) if hasattr(result, "items") else [result]
        assert items and not [it for it in items if getattr(it, "exception", None)]
