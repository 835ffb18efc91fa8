"""The paper's demonstrators (Sections 4-5) and the Eq. (37)(ii) reading analysis."""

import json

import numpy as np
import pytest
from scipy.optimize import brentq
from typer.testing import CliRunner

from pidplus.cli import app
from pidplus.sim.plants import bitumen_tank, reeling_machine


def pole(demo, y):
    return -demo.plant.frozen(y=y)[0][0]


def steady_valve(demo, y):
    a1 = demo.plant.frozen(y=y)[0][0]
    return y * (1.0 + a1) / 0.063


def test_bitumen_as_printed_reading_cannot_hold_any_temperature():
    d = bitumen_tank("as-printed")
    # the open-loop pole -a_1 exceeds 1 at every temperature above ~4 C ...
    crossing = brentq(lambda y: pole(d, y) - 1.0, 0.1, 50.0)
    assert crossing == pytest.approx(3.71, abs=0.02)
    assert all(pole(d, y) > 1.0 for y in np.linspace(5, 300, 100))
    # ... and holding any such temperature would need a negative (cooling) valve opening
    assert all(steady_valve(d, y) < 0 for y in np.linspace(5, 300, 100))
    res = d.run()
    assert res.info["diverged_at"] is not None or np.nanmax(res.y) > 220.0


def test_bitumen_corrected_reading_matches_the_paper():
    d = bitumen_tank("corrected")
    crossing = brentq(lambda y: pole(d, y) - 1.0, 100.0, 200.0)
    assert crossing == pytest.approx(131.2, abs=0.5)  # stable above ~131 C
    assert steady_valve(d, 150.0) == pytest.approx(65.5, abs=0.5)  # 150 C needs ~65 % valve
    y_full = brentq(lambda y: steady_valve(d, y) - 100.0, 140.0, 200.0)
    assert 154.0 < y_full < 158.0  # the fully open valve holds ~155-157 C
    res = d.run()
    m = res.metrics(band=0.05)
    assert m["overshoot_pct"] == 0.0  # "without overshooting"
    assert m["inside_band_settled_pct"] == 100.0  # "within the +/-5 % permissible range"
    assert np.max(res.y) < d.limits["self_ignition"]
    assert abs(res.y[-1] - 150.0) < 0.1


def test_bitumen_with_sensor_noise_stays_in_band():
    res = bitumen_tank().run(noise_std=0.2, seed=3)
    m = res.metrics()
    assert m["inside_band_settled_pct"] == 100.0 and m["overshoot_pct"] < 5.0


def test_reeling_machine_no_overshoot_no_oscillation():
    d = reeling_machine()
    for noise in (0.0, d.noise_std):
        res = d.run(noise_std=noise, seed=1)
        m = res.metrics()
        assert m["overshoot_pct"] < 1.0
        assert np.all((res.u >= 0) & (res.u <= 10))
        assert np.max(res.y) < 1500
        # no sustained oscillation: the last 10 s of each setpoint segment sit within 1 % of r
        for end in (80, 150, 220):
            seg = res.y[end - 20 : end] - res.r[end - 20 : end]
            assert np.max(np.abs(seg)) < 0.01 * res.r[end - 1]
        assert m["settling_time"] < 10.0


def test_reeling_design_model_equals_the_plant():
    """Eqs. (40) and (41)-(42) describe the same dynamics (the product term moved into a_1)."""
    d = reeling_machine()
    u = np.random.default_rng(2).uniform(0, 10, 300)
    np.testing.assert_allclose(d.model.simulate(u), d.plant.simulate(u), rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("name", ["reeling", "bitumen"])
def test_demo_cli_json_and_figure(tmp_path, name):
    png = tmp_path / f"{name}.png"
    result = CliRunner().invoke(app, ["demo", name, "--json", "--out", str(png)])
    assert result.exit_code == 0, result.output
    out = json.loads(result.output)
    assert png.exists() and png.stat().st_size > 10_000
    m = out["metrics"]
    if name == "reeling":
        assert m["overshoot_pct"] < 1.0
    else:
        assert m["overshoot_pct"] == 0.0 and m["inside_band_settled_pct"] == 100.0


def test_demo_cli_rejects_unknown_demo():
    result = CliRunner().invoke(app, ["demo", "furnace"])
    assert result.exit_code != 0


def test_heatup_scenario_moves_a1_over_its_range_and_respects_the_valve():
    from pidplus.sim import plants

    d = plants.demonstrator("bitumen-heatup")
    assert d.y0 == 30.0 and d.u0 == 0.0 and d.r[-1] == 150.0 and d.tune_at == 150.0
    res = d.run()
    a1 = [d.plant.frozen(y=y)[0][0] for y in (30.0, 150.0)]
    assert -a1[0] > 1.0 > -a1[1]  # open-loop unstable at ambient, stable at the working point
    assert res.u.min() >= 0.0 and res.u.max() <= 100.0
    assert abs(res.y[280] - 150.0) < 0.5 * 0.05 * 150.0  # heated up and settled before the load


def test_full_range_scenario_ramps_across_the_speed_range():
    from pidplus.sim import plants

    d = plants.demonstrator("reeling_fullrange")
    assert d.r.max() == 1300.0 and d.r.min() == 0.0
    assert np.count_nonzero(np.diff(d.r)) > 100  # ramps, not steps
    res = d.run()
    b3 = -0.0675 * res.y + 192.0957  # Eq. (40): the plant gain roughly halves at the top
    assert b3.min() < 110.0 and np.all(np.isfinite(res.y))
    assert res.u.max() <= 10.0
    with pytest.raises(ValueError, match="unknown demonstrator"):
        plants.demonstrator("nope")


def test_plants_importable_as_a_module_path():
    import subprocess
    import sys

    code = ("from pidplus.plants import reeling_machine\n"
            "import pidplus, pidplus.plants, pidplus.sim.plants\n"
            "assert pidplus.plants is pidplus.sim.plants\n"
            "assert reeling_machine is pidplus.sim.plants.reeling_machine\n"
            "print('ok')\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr
    # the attribute spelling, first in a fresh process, gives the same module too
    res = subprocess.run([sys.executable, "-c", "import pidplus, sys\n"
                          "m = pidplus.plants\nimport pidplus.plants as p\nassert m is p\nprint('ok')"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr
