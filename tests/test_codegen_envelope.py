"""One answer inside and outside the envelope (issue 21, item 1): Python, C double, C fixed
(W = 16, 24, 32) and the Verilog datapath driven with the same readings, among them a wild reading
y[187] = 5780, +/-1e6 readings, NaN and a long saturation, agree on every sample: C double exactly,
the fixed point and Verilog within the stated quantisation bound of docs/codegen.md."""

from __future__ import annotations

import ctypes
import math
import shutil
import subprocess

import numpy as np
import pytest

from pidplus.codegen import generate
from pidplus.codegen._build import CController, build_shared, compiler
from pidplus.codegen._fixed import (
    FixedController,
    box_bounds,
    envelope_of,
    generate_c_fixed,
    quant_bound,
    with_y_range,
)
from pidplus.sim.plants import bitumen_tank

needs_cc = pytest.mark.skipif(compiler() is None, reason="no C compiler (cc/gcc) on this machine")


@pytest.fixture(scope="module")
def case():
    demo = bitumen_tank()
    c = demo.controller()
    runs = [(r.r, r.ym) for r in (demo.run(c, seed=s, noise_std=demo.noise_std or 0.1) for s in range(3))]
    runs.append((demo.r, demo.run(c).ym))
    env = envelope_of(c, runs)
    run = demo.run(c, seed=7, noise_std=demo.noise_std or 0.1)
    r, y = np.array(run.r, float), np.array(run.ym, float)
    T = y.size
    assert T > 300
    y[187] = 5780.0                    # the wild reading
    y[200], y[201] = 1e6, -1e6        # far beyond every format
    y[210] = math.nan
    lo = FixedController(c, 16, env).y_range[0]
    y[230:330] = lo + 0.1              # a long low reading inside the range: u saturates at u_max
    return demo, c, env, r, y


def _python(c, fx, r, y):
    py = with_y_range(c, fx.y_range)
    u = np.array([py.step(rk, yk) for rk, yk in zip(r, y, strict=True)])
    return py, u


def test_the_envelope_controller_rejects_what_the_fixed_point_rejects(case):
    demo, c, env, r, y = case
    fx = FixedController(c, 16, env)
    py, u_py = _python(c, fx, r, y)
    u_fx = np.array([fx.step(rk, yk) for rk, yk in zip(r, y, strict=True)])
    assert py.n_implausible == fx.n_implausible == 3  # 5780, +1e6, -1e6
    assert py.n_nonfinite == fx.n_nonfinite == 1
    assert py.n_limited > 50 and fx.n_limited > 50  # the long saturation
    assert np.max(np.abs(u_fx - u_py)) <= quant_bound(fx)
    # without the range the failure is back: the fixed point leaves Python after k = 187
    plain = np.array([c.step(rk, yk) for rk, yk in zip(r, y, strict=True)])
    c.reset()
    assert np.max(np.abs(plain[188:] - u_py[188:])) > 0.1 * (c.u_max - c.u_min)


@needs_cc
def test_c_double_with_y_range_is_bit_identical(case, tmp_path):
    demo, c, env, r, y = case
    fx = FixedController(c, 16, env)
    py, u_py = _python(c, fx, r, y)
    generate(with_y_range(c, fx.y_range), "c", tmp_path, name="env")
    lib = build_shared([tmp_path / "env.c"], tmp_path / "libenv.so")
    cc = CController(lib, "env", "double", c.u0, c.y0)
    u_c = np.array([cc.step(rk, yk) for rk, yk in zip(r, y, strict=True)])
    assert np.array_equal(u_c, u_py)
    counts = (py.n_implausible, py.n_nonfinite, py.n_limited)
    assert (cc.n_implausible, cc.n_nonfinite, cc.n_limited) == counts


@needs_cc
@pytest.mark.parametrize("W", [16, 24, 32])
def test_c_fixed_within_the_quantisation_bound_on_every_sample(case, W, tmp_path):
    demo, c, env, r, y = case
    fx = FixedController(c, W, env)
    _, u_py = _python(c, fx, r, y)
    for fname, text in generate_c_fixed(fx, "fx").items():
        (tmp_path / fname).write_text(text)
    lib = ctypes.CDLL(str(build_shared([tmp_path / "fx.c"], tmp_path / "libfx.so")))
    lib.fx_state_size.restype = ctypes.c_ulong
    buf = ctypes.create_string_buffer(int(lib.fx_state_size()))
    s = ctypes.cast(buf, ctypes.c_void_p)
    lib.fx_init.argtypes = [ctypes.c_void_p]
    lib.fx_step.restype = lib.fx_reject.restype = ctypes.c_int32
    lib.fx_step.argtypes = [ctypes.c_void_p, ctypes.c_int32, ctypes.c_int32]
    lib.fx_reject.argtypes = [ctypes.c_void_p]
    lib.fx_init(s)
    fy, scale = fx.f["y"], 2.0 ** fx.f["u"]
    u_c = []
    for rk, yk in zip(r, y, strict=True):
        if not (abs(rk) < 1e150 and abs(yk) < 1e150):
            u_c.append(lib.fx_reject(s) / scale)
        else:  # quantised and saturated as an ADC would: the range test is in the generated code
            u_c.append(lib.fx_step(s, fx.q(rk, fy), fx.q(yk, fy)) / scale)
    err = np.abs(np.array(u_c) - u_py)
    assert np.max(err) <= quant_bound(fx), (W, np.max(err), quant_bound(fx))


@pytest.mark.skipif(shutil.which("iverilog") is None or shutil.which("vvp") is None,
                    reason="Icarus Verilog (Debian package iverilog) is not installed: "
                           "apt-get install -y iverilog")
@pytest.mark.parametrize("W", [16, 24])
def test_verilog_within_the_quantisation_bound_on_every_sample(case, W, tmp_path):
    from pidplus.codegen._verilog import generate_testbench, generate_verilog

    demo, c, env, r, y = case
    fx = FixedController(c, W, env)
    _, u_py = _python(c, fx, r, y)
    fy = fx.f["y"]
    vec = []
    for rk, yk in zip(r, y, strict=True):
        bad = not (abs(rk) < 1e150 and abs(yk) < 1e150)
        rq, yq = (0, 0) if bad else (fx.q(rk, fy), fx.q(yk, fy))
        vec.append(f"{rq} {yq} 0 0 0 {int(bad)}")
    (tmp_path / "vectors.txt").write_text("\n".join(vec) + "\n")
    (tmp_path / "ctl.v").write_text(generate_verilog(fx, "ctl"))
    (tmp_path / "tb.v").write_text(generate_testbench("ctl", len(vec)))
    subprocess.run(["iverilog", "-g2005", "-o", "sim", "tb.v", "ctl.v"], cwd=tmp_path, check=True,
                   capture_output=True, timeout=120)
    subprocess.run(["vvp", "-n", "sim"], cwd=tmp_path, check=True, capture_output=True, timeout=300)
    out = [int(ln.split()[0]) for ln in (tmp_path / "out.txt").read_text().splitlines() if ln]
    u_v = np.array(out) / 2.0 ** fx.f["u"]
    assert np.max(np.abs(u_v - u_py)) <= quant_bound(fx)


def test_formats_cover_the_accepted_box(case):
    """Every format holds its signal's worst case over y, r in y_range and u in the limits."""
    demo, c, env, r, y = case
    for W in (16, 24, 32):
        fx = FixedController(c, W, env)
        b = box_bounds(fx.sp, fx.tree, {"y": fx.y_range, "u": (c.u_min, c.u_max)})
        for s in ("y", "e", "de", "z", "u"):
            assert b[s] < 2.0 ** (W - 1 - fx.f[s]), (W, s)
        assert all(kb < 2.0 ** (W - 1 - fk) for kb, fk in zip(b["k"], fx.fk, strict=True))
