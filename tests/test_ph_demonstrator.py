"""The pH demonstrator: its identified model against the first-principles CSTR, its closed loop, its CLI."""

from __future__ import annotations

import socket

import numpy as np
import pytest

from pidplus.sim.plants import PHCSTR, demonstrator, ph_model


def _tangent(plant: PHCSTR, pH: float) -> tuple[float, float]:
    """(a1, b1) of the plant's local linearisation at pH: residence-time pole, titration slope."""
    q = plant.steady_input(pH)
    h = 1e-5
    K = (plant.steady_output(q + h) - plant.steady_output(q - h)) / (2 * h)
    phi = np.exp(-plant.dt / plant.residence_time(q))
    return -phi, (1.0 - phi) * K


@pytest.mark.parametrize("pH", [5.0, 6.0, 6.5, 7.0, 8.0, 9.0])
def test_frozen_model_is_the_plants_local_linearisation(pH):
    m, plant = ph_model(), PHCSTR()
    a, b = m.frozen(y=pH)
    a1, b1 = _tangent(plant, pH)
    assert a[0] == pytest.approx(a1, abs=0.04)  # the residence-time pole (0.844 nominal)
    assert b[0] == pytest.approx(b1, rel=0.15)  # the local gain of the titration curve


def test_model_gain_changes_many_fold_and_equilibria_follow_the_titration_curve():
    m, plant = ph_model(), PHCSTR()
    gains = [m.frozen(y=v)[1][0] for v in (6.5, 8.0)]
    assert gains[1] / gains[0] > 5.0
    a1 = m.frozen(y=7.0)[0][0]
    for pH in (5.0, 7.0, 9.0):  # the model's equilibrium input at pH: ((1 + a1) y - c(y)) / b1(y)
        Y = np.full(3, pH)
        c = float(m.output(Y, np.zeros(3))) + a1 * pH
        b1 = float(m.output(Y, np.ones(3))) + a1 * pH - c
        assert ((1 + a1) * pH - c) / b1 == pytest.approx(plant.steady_input(pH), abs=0.3)


def test_ph_demonstrator_runs_across_the_curve():
    d = demonstrator("ph")
    res = d.run()
    assert np.all(np.isfinite(res.y))
    for k0, k1, level in ((100, 120, 9.0), (240, 260, 5.0), (340, 360, 7.0)):
        assert np.max(np.abs(res.y[k0:k1] - level)) < 0.1  # each setpoint reached before the next move
    assert res.y[-1] == pytest.approx(7.0, abs=0.1)  # the buffer step rejected
    assert d.u_min <= res.u.min() and res.u.max() <= d.u_max


def test_user_path_on_the_identified_ph_model_file_sits_at_the_users_point(tmp_path):
    from pidplus.evaluation._comparison import compare, model_range_of

    path = ph_model().save(tmp_path / "ph.toml")
    c = compare(str(path), controllers=["SDP-PID+", "PID+ (linear)"], y0=7.0)
    d = c.demonstrator
    lo, hi = model_range_of(d.model)["y"]
    assert d.y0 == pytest.approx(7.0, abs=1e-6)
    assert lo <= d.r.min() and d.r.max() <= hi  # the setpoint step stays inside the identified pH range
    assert d.design.frozen["y"] == pytest.approx(7.0, abs=1e-6)
    assert c.table.loc["SDP-PID+", "status"] in ("ok", "outside data")
    with pytest.raises(ValueError, match="outside the range the model was identified on"):
        compare(str(path), controllers=["SDP-PID+"], y0=12.0)


def test_demo_and_serve_plant_ph_cli(tmp_path):
    from typer.testing import CliRunner

    from pidplus.cli import app

    res = CliRunner().invoke(app, ["demo", "ph", "--json", "--out", str(tmp_path / "ph.png")])
    assert res.exit_code == 0, res.output
    log = tmp_path / "srv.csv"
    with socket.socket() as sock:  # a free port on the loopback interface
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    res = CliRunner().invoke(app, ["serve-plant", "ph", "--modbus", f"127.0.0.1:{port}", "--samples", "3",
                                   "--time-scale", "1000", "--log", str(log)])
    assert res.exit_code == 0, res.output
    rows = log.read_text().splitlines()[1:]
    assert len(rows) == 3 and abs(float(rows[0].split(",")[1]) - 7.0) < 1e-6  # steady at pH 7


@pytest.mark.slow
def test_tuned_sdp_pid_plus_beats_the_optimised_pid_and_its_frozen_self():
    """Issue 19's evidence: on the ramps across the titration curve, every controller tuned by the same
    optimiser to the demonstrator's spec, the tuned SDP-PID+ IAE <= 0.7 x the optimised PID's, both
    meeting the spec, and the same tuned SDP-PID+ with its gains frozen at pH 7 >= 1.3 x worse."""
    from pidplus.evaluation._tune import FROZEN_SDP, OPT_PID, TUNED_SDP, Spec, compare_designs

    d = demonstrator("ph")
    dc = compare_designs("ph", Spec(**{**Spec.no_overshoot().model_dump(), **d.spec}), seed=0)
    rows = {r["controller"]: r for r in dc.table}
    sdp, pid, frozen = rows[TUNED_SDP], rows[OPT_PID], rows[FROZEN_SDP]
    assert sdp["meets_spec"] and pid["meets_spec"]
    assert sdp["cost"] <= 0.7 * pid["cost"]
    assert frozen["iae"] >= 1.3 * sdp["iae"]


def test_the_plants_own_disturbance_ends_the_setpoint_metrics():
    from pidplus.sim import metrics

    d = demonstrator("ph")
    assert d.plant.disturbance_start == 360  # the buffer step
    res = d.run()
    got = res.metrics(band=d.band)
    ref = metrics(res.t, res.r, res.y, res.u, band=d.band, disturbance_start=360, u_limits=res.u_limits)
    assert got["overshoot_pct"] == ref["overshoot_pct"]
    assert got["overshoot_pct"] != metrics(res.t, res.r, res.y, res.u, band=d.band)["overshoot_pct"]


@pytest.mark.slow
def test_the_package_model_file_is_what_bench_ph_identify_writes():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "bench" / "ph_identify.py"
    spec = importlib.util.spec_from_file_location("ph_identify", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    new, old = mod.identify(), ph_model()
    for pH in (5.0, 6.0, 7.0, 8.0, 9.0):
        (a_new, b_new), (a_old, b_old) = new.frozen(y=pH), old.frozen(y=pH)
        assert a_new[0] == pytest.approx(a_old[0], rel=1e-6)
        assert b_new[0] == pytest.approx(b_old[0], rel=1e-5)
