"""``pidplus codegen``: writes each target for both demonstrators; mistakes end as one line."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from pidplus.cli import app
from pidplus.codegen._build import compiler

runner = CliRunner()


@pytest.mark.parametrize("demo", ["reeling", "bitumen"])
def test_codegen_c_and_st_for_both_demonstrators(demo, tmp_path):
    for target, ext in (("c", (".c", ".h")), ("st", (".st",))):
        args = ["codegen", demo, "--target", target, "--out", str(tmp_path / target), "--json"]
        res = runner.invoke(app, args)
        assert res.exit_code == 0, res.output
        files = json.loads(res.stdout)["files"]
        assert sorted(f.rsplit(".", 1)[1] for f in files) == sorted(e[1:] for e in ext)
        assert all((tmp_path / target / f"{demo}{e}").exists() for e in ext)


@pytest.mark.parametrize("demo", ["reeling", "bitumen"])
def test_codegen_fixed_point_c_and_verilog(demo, tmp_path):
    res = runner.invoke(app, ["codegen", demo, "-t", "verilog", "-o", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert "module " + demo in (tmp_path / f"{demo}.v").read_text()
    res = runner.invoke(app, ["codegen", demo, "-t", "c", "-w", "16", "-o", str(tmp_path / "fx")])
    assert res.exit_code == 0, res.output
    assert "int32_t" in (tmp_path / "fx" / f"{demo}.c").read_text()


@pytest.mark.skipif(compiler() is None, reason="no C compiler for the FMU binary")
def test_codegen_fmu(tmp_path):
    res = runner.invoke(app, ["codegen", "reeling", "-t", "fmu", "-o", str(tmp_path), "--name", "reel"])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "reel.fmu").stat().st_size > 1000


def test_codegen_mistakes_are_one_line(tmp_path):
    res = runner.invoke(app, ["codegen", "reeling", "-t", "st", "-w", "16", "-o", str(tmp_path)])
    assert res.exit_code == 2 and "--word-length applies" in res.output
    res = runner.invoke(app, ["codegen", str(tmp_path / "nope.toml"), "-t", "c", "-o", str(tmp_path)])
    assert res.exit_code == 2 and "neither a built-in" in res.output
    res = runner.invoke(app, ["codegen", "reeling", "-t", "c", "-o", str(tmp_path), "--name", "9bad"])
    assert res.exit_code == 1 and "not a valid C/ST identifier" in res.output
    assert not any(tmp_path.iterdir())  # nothing written


def test_codegen_controller_file(tmp_path):
    """A controller file goes through pidplus.runtime.load_controller when it exists; until then
    the command says so in one line (the lead wires the loader at merge)."""
    f = tmp_path / "ctl.toml"
    f.write_text("# placeholder\n")
    res = runner.invoke(app, ["codegen", str(f), "-t", "c", "-o", str(tmp_path / "out")])
    try:
        from pidplus.runtime import load_controller  # noqa: F401
    except ImportError:
        assert res.exit_code == 2 and "load_controller" in res.output
    else:  # the loader exists: a placeholder file is not a controller, one-line error
        assert res.exit_code in (1, 2) and "Traceback" not in res.output


@pytest.mark.skipif(compiler() is None, reason="no C compiler (cc/gcc) on this machine")
def test_codegen_fixed_point_from_a_designed_controller_file(tmp_path):
    """Issue 19 item 6: `pidplus codegen controller.toml --target c -w 16` on a user's design; the
    formats come from the model's identified bounds and the controller's limits, the generated C is
    bit-identical to FixedController and within the quantisation bound of the Python law."""
    import ctypes

    import numpy as np
    import tomli_w

    from pidplus.codegen._build import build_shared
    from pidplus.codegen._fixed import FixedController, quant_bound, with_y_range
    from pidplus.runtime import load_controller
    from pidplus.sim.plants import bitumen_tank

    demo = bitumen_tank()
    data = demo.controller().model.to_dict()
    data["model"]["bounds"] = {"y": [125.0, 165.0], "u": [0.0, 100.0]}  # as identified from data
    (tmp_path / "model.toml").write_text(tomli_w.dumps(data))
    ctl = tmp_path / "controller.toml"
    res = runner.invoke(app, ["design", str(tmp_path / "model.toml"), "--lq", "--frozen", "y=140",
                              "--u-min", "0", "--u-max", "100", "--u0", "26.67", "--y0", "140",
                              "--out", str(ctl)])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["codegen", str(ctl), "--target", "c", "-w", "16", "-o", str(tmp_path / "fx")])
    assert res.exit_code == 0, res.output
    assert "outside [125, 165] are rejected" in " ".join(res.output.split())
    lib = ctypes.CDLL(str(build_shared([tmp_path / "fx" / "controller.c"], tmp_path / "libfx.so")))
    lib.controller_state_size.restype = ctypes.c_ulong
    buf = ctypes.create_string_buffer(int(lib.controller_state_size()))
    s = ctypes.cast(buf, ctypes.c_void_p)
    lib.controller_init.argtypes = [ctypes.c_void_p]
    lib.controller_step.restype = ctypes.c_int32
    lib.controller_step.argtypes = [ctypes.c_void_p, ctypes.c_int32, ctypes.c_int32]
    lib.controller_init(s)
    c = load_controller(ctl)
    fx = FixedController(c, 16)
    assert fx.y_range == (125.0, 165.0) and fx.f["u"] == 16 - 1 - 7  # |u| <= 100 < 2^7
    py = with_y_range(c, fx.y_range)
    ym = demo.run(py, seed=3, noise_std=0.1).ym.copy()
    py.reset()
    ym[100] = 5780.0  # a wild reading: rejected by all three
    fy = fx.f["y"]
    u_c, u_fx, u_py = [], [], []
    for rk, yk in zip(demo.r, ym, strict=True):
        rq, yq = fx.q(rk, fy), fx.q(yk, fy)
        u_c.append(int(lib.controller_step(s, rq, yq)))
        u_fx.append(fx.step_q(rq, yq))
        u_py.append(py.step(rk, yk))
    assert u_c == u_fx
    assert fx.n_implausible == py.n_implausible == 1
    assert np.max(np.abs(np.array(u_fx) / 2.0 ** fx.f["u"] - np.array(u_py))) <= quant_bound(fx)
    assert len(set(u_fx)) > 20
