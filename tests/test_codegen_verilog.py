"""The fixed-point Verilog datapath, simulated with Icarus Verilog, is bit-identical to the Python
fixed-point model over reeling (and bitumen) closed-loop runs, manual switch included."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from pidplus.codegen._fixed import FixedController, envelope_of
from pidplus.codegen._verilog import cycles_per_sample, generate_testbench, generate_verilog
from pidplus.sim.plants import bitumen_tank, reeling_machine

pytestmark = pytest.mark.skipif(
    shutil.which("iverilog") is None or shutil.which("vvp") is None,
    reason="Icarus Verilog (Debian package iverilog) is not installed: apt-get install -y iverilog",
)


def _run(demo, W, tmp_path):
    c = demo.controller()
    runs = [(r.r, r.ym) for r in (demo.run(c, seed=s, noise_std=demo.noise_std or 0.1) for s in range(3))]
    fx = FixedController(c, W, envelope_of(c, runs))
    ym = demo.run(fx, seed=1, noise_std=demo.noise_std or 0.1).ym
    fx.reset()
    T, fy = ym.size, fx.f["y"]
    mu_hi = fx.q(c.u_max * 1.5, fx.f["u"])  # a manual value beyond the limit (clipped)
    mu_lo = fx.q(c.u_min, fx.f["u"])
    bad_at = {T // 4, T // 3 + 2, T // 2 + 1}  # unusable readings (NaN, inf, 1e308): auto and manual
    vec, expected, normal = [], [], []
    for k in range(T):
        manual = T // 3 <= k < T // 3 + 6 or T // 2 <= k < T // 2 + 4
        bypass = T // 2 <= k < T // 2 + 4
        mu = mu_lo if bypass else mu_hi
        if manual:
            fx.set_manual_q(mu, bypass)
        else:
            fx.set_auto()
        rq, yq = fx.q(demo.r[k], fy), fx.q(ym[k], fy)
        bad = k in bad_at
        vec.append(f"{rq} {yq} {int(manual)} {mu} {int(bypass)} {int(bad)}")
        expected.append(fx.reject_q() if bad else fx.step_q(rq, yq))
        normal.append(not bad)
    (tmp_path / "vectors.txt").write_text("\n".join(vec) + "\n")
    (tmp_path / "ctl.v").write_text(generate_verilog(fx, "ctl"))
    (tmp_path / "tb.v").write_text(generate_testbench("ctl", T))
    subprocess.run(["iverilog", "-g2005", "-o", "sim", "tb.v", "ctl.v"], cwd=tmp_path, check=True,
                   capture_output=True, timeout=120)
    subprocess.run(["vvp", "-n", "sim"], cwd=tmp_path, check=True, capture_output=True, timeout=300)
    out = [tuple(map(int, ln.split())) for ln in (tmp_path / "out.txt").read_text().splitlines() if ln]
    return fx, expected, out, normal


@pytest.mark.parametrize(("make", "W"), [(reeling_machine, 24), (reeling_machine, 12), (bitumen_tank, 20)],
                         ids=["reeling-W24", "reeling-W12", "bitumen-W20"])
def test_verilog_bit_identical_to_the_fixed_point_model(make, W, tmp_path):
    fx, expected, out, normal = _run(make(), W, tmp_path)
    assert [u for u, _ in out] == expected
    assert fx.n_nonfinite == 3
    assert fx.n_limited > 0  # saturation and manual reached the back-calculation divider
    fast, slow = cycles_per_sample(fx)
    cycles = {cyc for (_, cyc), ok in zip(out, normal, strict=True) if ok}
    assert cycles == {fast, slow}  # both paths taken, as documented


def _gate_tools() -> str | None:
    for tool in ("yosys", "iverilog", "vvp"):
        if shutil.which(tool) is None:
            return f"{tool} is not installed (Debian: apt-get install -y yosys iverilog)"
    if not Path("/usr/share/yosys/simcells.v").exists():
        return "yosys's simcells.v is not at /usr/share/yosys"
    return None


@pytest.mark.slow
@pytest.mark.skipif(_gate_tools() is not None, reason=str(_gate_tools()))
def test_gate_level_netlist_equals_the_rtl(tmp_path):
    """yosys ``synth -flatten`` gate netlist (simcells.v / simlib.v models) simulated with Icarus on
    40 reeling samples (W = 12: a manual phase beyond the limit, one with bypass_rate, an unusable
    reading and one outside y_range): every output equal to the RTL's and to FixedController's."""
    demo = reeling_machine()
    c = demo.controller()
    runs = [(r.r, r.ym) for r in (demo.run(c, seed=s, noise_std=demo.noise_std or 0.1) for s in range(3))]
    fx = FixedController(c, 12, envelope_of(c, runs))
    ym = demo.run(fx, seed=4, noise_std=demo.noise_std or 0.1).ym[:40]
    fx.reset()
    fy = fx.f["y"]
    mu = fx.q(c.u_max * 1.5, fx.f["u"])
    vec, expected = [], []
    for k, yk in enumerate(ym):
        manual, bypass = 10 <= k < 15, 13 <= k < 15
        fx.set_manual_q(mu, bypass) if manual else fx.set_auto()
        rq, yq = fx.q(demo.r[k], fy), fx.q(yk, fy)
        if k == 25:
            yq = fx.y_hi_q + 1  # outside y_range: rejected in the hardware
        bad = k == 20
        vec.append(f"{rq} {yq} {int(manual)} {mu} {int(bypass)} {int(bad)}")
        expected.append(fx.reject_q() if bad else fx.step_q(rq, yq))
    (tmp_path / "vectors.txt").write_text("\n".join(vec) + "\n")
    (tmp_path / "ctl.v").write_text(generate_verilog(fx, "ctl"))
    (tmp_path / "tb.v").write_text(generate_testbench("ctl", len(vec)))
    script = "read_verilog ctl.v; synth -flatten -top ctl; write_verilog -noattr net.v"
    subprocess.run(["yosys", "-q", "-p", script], cwd=tmp_path, check=True, capture_output=True, timeout=1800)
    outs = {}
    for label, srcs in (("rtl", ["ctl.v"]), ("gates", ["net.v", "/usr/share/yosys/simcells.v",
                                                       "/usr/share/yosys/simlib.v"])):
        subprocess.run(["iverilog", "-g2005", "-o", f"sim_{label}", "tb.v", *srcs], cwd=tmp_path, check=True,
                       capture_output=True, timeout=300)
        subprocess.run(["vvp", "-n", f"sim_{label}"], cwd=tmp_path, check=True, capture_output=True,
                       timeout=1800)
        outs[label] = (tmp_path / "out.txt").read_text().split("\n")
    assert outs["gates"] == outs["rtl"]
    assert [int(ln.split()[0]) for ln in outs["rtl"] if ln] == expected
    assert fx.n_implausible == 1 and fx.n_nonfinite == 1


@pytest.mark.skipif(shutil.which("verilator") is None,
                    reason="verilator is not installed: apt-get install -y verilator")
@pytest.mark.parametrize("W", [16, 24, 32])
def test_verilator_lint_is_clean_for_both_demonstrators(W, tmp_path):
    for make, name in ((reeling_machine, "reeling"), (bitumen_tank, "bitumen")):
        demo = make()
        c = demo.controller()
        runs = [(r.r, r.ym) for r in (demo.run(c, seed=s, noise_std=demo.noise_std or 0.1) for s in range(2))]
        v = tmp_path / f"{name}.v"
        v.write_text(generate_verilog(FixedController(c, W, envelope_of(c, runs)), name))
        res = subprocess.run(["verilator", "--lint-only", "-Wall", str(v)], capture_output=True, text=True,
                             timeout=120)
        assert res.returncode == 0 and "%Warning" not in res.stderr, res.stderr[:2000]
        assert "lint_off" not in v.read_text()  # clean without suppressions
