"""The fixed-point Verilog datapath, simulated with Icarus Verilog, is bit-identical to the Python
fixed-point model over reeling (and bitumen) closed-loop runs, manual switch included."""

from __future__ import annotations

import shutil
import subprocess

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
