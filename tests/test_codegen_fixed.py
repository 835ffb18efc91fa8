"""Fixed point: the generated int32 C is bit-identical to the bit-true Python model, and the
fixed-point closed loops keep the paper's claims at the word lengths tabulated in docs/codegen.md."""

from __future__ import annotations

import ctypes

import numpy as np
import pytest

from pidplus import LQ, Poles, SDPModel, SDPPIDPlus
from pidplus.codegen._build import build_shared, compiler
from pidplus.codegen._fixed import FixedController, envelope_of, generate_c_fixed, smallest_word_length
from pidplus.errors import ConfigError
from pidplus.sim.plants import bitumen_tank, reeling_machine

DEMOS = {"reeling": reeling_machine, "bitumen": bitumen_tank}


def _envelope(demo):
    c = demo.controller()
    runs = [(r.r, r.ym) for r in (demo.run(c, seed=s, noise_std=demo.noise_std or 0.1) for s in range(3))]
    runs.append((demo.r, demo.run(c).ym))
    return c, envelope_of(c, runs)


@pytest.fixture(scope="module")
def envelopes():
    return {name: _envelope(make()) for name, make in DEMOS.items()}


def _claims(name, demo, fx) -> bool:
    m = demo.run(fx).metrics(band=demo.band)
    if name == "bitumen":  # "within the +/-5 % permissible range ... without overshooting"
        return m["overshoot_pct"] == 0.0 and m["inside_band_settled_pct"] == 100.0
    return m["overshoot_pct"] < 1.0  # reeling: no overshoot (the package's threshold, test_plants)


#: smallest word lengths keeping the claims (docs/codegen.md); recomputed live below
SMALLEST = {"reeling": 10, "bitumen": 8}


@pytest.mark.parametrize("name", list(DEMOS))
def test_fixed_point_closed_loop_keeps_the_claims(envelopes, name):
    demo = DEMOS[name]()
    c, env = envelopes[name]
    W = smallest_word_length(lambda w: _claims(name, demo, FixedController(c, w, env)), lo=8, hi=32)
    assert W == SMALLEST[name]
    assert all(_claims(name, demo, FixedController(c, w, env)) for w in (W, 20, 24, 32))
    # the fixed-point loop converges to the double one as W grows
    u_d = demo.run(c).u
    errs = [np.max(np.abs(demo.run(FixedController(c, w, env)).u - u_d)) for w in (16, 24, 32)]
    assert errs[0] > errs[1] > errs[2] and errs[2] < 1e-4 * (c.u_max - c.u_min)


class _CFixed:
    def __init__(self, lib, name):
        self.lib, self.name = lib, name
        lib[f"{name}_state_size"].restype = ctypes.c_ulong
        self.buf = ctypes.create_string_buffer(int(lib[f"{name}_state_size"]()))
        self.s = ctypes.cast(self.buf, ctypes.c_void_p)
        lib[f"{name}_step"].restype = ctypes.c_int32
        lib[f"{name}_step"].argtypes = [ctypes.c_void_p, ctypes.c_int32, ctypes.c_int32]
        lib[f"{name}_set_manual"].argtypes = [ctypes.c_void_p, ctypes.c_int32, ctypes.c_int]
        lib[f"{name}_reject"].restype = ctypes.c_int32
        lib[f"{name}_reject"].argtypes = [ctypes.c_void_p]
        for f in ("init", "set_auto"):
            lib[f"{name}_{f}"].argtypes = [ctypes.c_void_p]
        lib[f"{name}_init"](self.s)

    def step_q(self, r, y):
        return int(self.lib[f"{self.name}_step"](self.s, r, y))

    def reject_q(self):
        return int(self.lib[f"{self.name}_reject"](self.s))


@pytest.mark.skipif(compiler() is None, reason="no C compiler (cc/gcc) on this machine")
def test_generated_fixed_c_is_bit_identical_to_the_model(envelopes, tmp_path):
    models, srcs = {}, []
    for name in DEMOS:
        c, env = envelopes[name]
        for W in (12, 16, 24, 32):
            fx = FixedController(c, W, env)
            ident = f"fx_{name}_{W}"
            for fname, text in generate_c_fixed(fx, ident).items():
                (tmp_path / fname).write_text(text)
            srcs.append(tmp_path / f"{ident}.c")
            models[ident] = (name, fx)
    lib = ctypes.CDLL(str(build_shared(srcs, tmp_path / "libfixed.so")))
    for ident, (name, fx) in models.items():
        demo = DEMOS[name]()
        ym = demo.run(fx, seed=1, noise_std=demo.noise_std or 0.1).ym  # a fixed-point closed loop
        fx.reset()
        cf = _CFixed(lib, ident)
        fy = fx.f["y"]
        T = ym.size
        out_py, out_c = [], []
        for k in range(T):
            if k in (T // 3, T // 2):  # manual (beyond the limit: clipped; rate-limited or not)
                ctl = demo.controller()
                uq = fx.q(ctl.u_max * 1.5 if k == T // 3 else ctl.u_min, fx.f["u"])
                fx.set_manual_q(uq, k == T // 2)
                lib[f"{ident}_set_manual"](cf.s, uq, int(k == T // 2))
            elif k in (T // 3 + 5, T // 2 + 4):
                fx.set_auto()
                lib[f"{ident}_set_auto"](cf.s)
            if k in (T // 4, T // 3 + 2, T // 2 + 1):  # unusable readings (auto, manual): rejected
                out_py.append(fx.reject_q())
                out_c.append(cf.reject_q())
                continue
            rq, yq = fx.q(demo.r[k], fy), fx.q(ym[k], fy)
            out_py.append(fx.step_q(rq, yq))
            out_c.append(cf.step_q(rq, yq))
        assert out_c == out_py, ident
        assert fx.n_nonfinite == 3
        assert fx.n_limited > 0 and len(set(out_py)) > 10


def test_fixed_point_refuses_what_it_cannot_represent():
    m = SDPModel(a=["-0.5 + 0.1*tanh(y[k-1])"], b=[1.0], delay=1)
    c = SDPPIDPlus(m, LQ(Q=1.0, R=1.0, frozen={"y": 0.0}), u_min=-1, u_max=1)
    env = {"y": 1, "u": 1, "e": 1, "de": 1, "z": 1, "r": 1, "k": [1] * 3, "nodes": [1] * 6}
    with pytest.raises(ConfigError, match="polynomial"):
        FixedController(c, 16, env)
    p = SDPPIDPlus(SDPModel(a=["-0.5 + 0.1*y[k-1]"], b=[1.0], delay=1), Poles([0.3, 0.4, 0.5]),
                   u_min=-1, u_max=1)
    with pytest.raises(ConfigError, match="gain kinds"):
        FixedController(p, 16, env)
    with pytest.raises(ConfigError, match="word length"):
        FixedController(c, 40, env)
