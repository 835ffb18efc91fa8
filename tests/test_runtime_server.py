"""The served plant's core (no network): faults, the scenario, and `serve-plant` option errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
from typer.testing import CliRunner

from pidplus.cli import app
from pidplus.sim import plants
from pidplus.sim._server import PlantSim, parse_fault


def closed_loop(sim, ctrl, n, r):
    ys, us = [], []
    u = None
    for k in range(n):
        y = sim.tick(u)["y"]
        u = ctrl.step(r[k], y)
        ys.append(y)
        us.append(u)
    return np.array(ys), np.array(us)


def test_served_plant_is_the_simulated_plant():
    d = plants.reeling_machine()
    sim = PlantSim(d.plant, y0=d.y0, u0=d.u0, noise_std=2.0, seed=0, r=d.r, d_out=d.d_out, d_in=d.d_in)
    y, u = closed_loop(sim, d.controller(), d.r.size, d.r)
    ref = d.run(seed=0)
    np.testing.assert_allclose(y, ref.ym, atol=1e-9)
    np.testing.assert_allclose(u, ref.u, atol=1e-9)


def test_fault_schedule():
    d = plants.bitumen_tank()
    faults = [parse_fault(f) for f in ("nan@10+2", "frozen@20+3", "spike@30", "range@40+1", "stuck@50+5")]
    sim = PlantSim(d.plant, y0=d.y0, u0=d.u0, faults=faults, spike=25.0, out_of_range=-999.0)
    pub, true, applied = [], [], []
    for k in range(60):
        out = sim.tick(float(k))  # the controller "writes" u = k
        pub.append(out["y"])
        true.append(sim.core.y_true)
        applied.append(out["u_applied"])
    pub, true = np.array(pub), np.array(true)
    assert np.isnan(pub[10:12]).all() and not np.isnan(pub[[9, 12]]).any()
    assert pub[20] == pub[21] == pub[22] == true[20] and pub[23] == true[23]
    assert pub[30] == true[30] + 25.0 and pub[31] == true[31]
    assert pub[40] == -999.0
    assert applied[50:55] == [50.0] * 5 and applied[55] == 55.0  # the actuator stuck at its last value


def test_fault_code_tag_overrides():
    d = plants.reeling_machine()
    sim = PlantSim(d.plant, y0=d.y0, u0=d.u0)
    assert math.isnan(sim.tick(None, code=1)["y"])
    assert not math.isnan(sim.tick(1.0, code=0)["y"])


@pytest.mark.parametrize("bad", ["nan", "melt@3", "nan@x", "disconnect@+2", "none@4"])
def test_bad_fault_spec(bad):
    with pytest.raises(ValueError, match="kind@start"):
        parse_fault(bad)


def test_disconnect_fault_is_scheduled_and_leaves_the_measurement_alone():
    d = plants.reeling_machine()
    f = parse_fault("disconnect@4+3")
    assert (f.kind, f.start, f.length) == ("disconnect", 4, 3)
    sim = PlantSim(d.plant, y0=d.y0, u0=d.u0, faults=[f])
    ref = PlantSim(d.plant, y0=d.y0, u0=d.u0)
    kinds = [sim.active(k, 0) for k in range(9)]
    assert kinds == ["none"] * 4 + ["disconnect"] * 3 + ["none"] * 2
    for k in range(9):  # the plant keeps running, publishing its true (noisy) output
        assert sim.tick(float(k)) == ref.tick(float(k))


def test_serve_plant_option_errors():
    runner = CliRunner()
    res = runner.invoke(app, ["serve-plant", "reeling"])
    assert res.exit_code == 2 and "exactly one of --opcua" in res.output
    res = runner.invoke(app, ["serve-plant", "reeling", "--modbus", "0.0.0.0:5020"])
    assert res.exit_code == 2 and "--allow-remote" in res.output
    res = runner.invoke(app, ["serve-plant", "reeling", "--opcua", "http://x"])
    assert res.exit_code == 2 and "opc.tcp://host:port" in res.output
    res = runner.invoke(app, ["serve-plant", "reeling", "--modbus", "127.0.0.1:5020", "--fault", "boom@1"])
    assert res.exit_code == 2 and "kind@start" in res.output
    res = runner.invoke(
        app, ["serve-plant", "reeling", "--modbus", "127.0.0.1:5020", "--disconnect-samples", "0"]
    )
    assert res.exit_code == 2 and "--disconnect-samples" in res.output


def test_a_written_u_outside_the_actuator_range_saturates():
    """Issue #20: any client could write the served plant's u, 1e300 accepted. The served actuator
    saturates at its range (built-in plants: their limits; a model file: --u-range)."""
    d = plants.reeling_machine()
    sim = PlantSim(d.plant, y0=d.y0, u0=d.u0, u_range=(d.u_min, d.u_max))
    sim.tick(None)
    assert sim.tick(1e300)["u_applied"] == d.u_max and sim.tick(-1e300)["u_applied"] == d.u_min
    assert sim.tick(4.5)["u_applied"] == 4.5
    res = CliRunner().invoke(
        app, ["serve-plant", "reeling", "--modbus", "127.0.0.1:5999", "--u-range", "3,1"]
    )
    assert res.exit_code == 2 and "--u-range" in res.output
