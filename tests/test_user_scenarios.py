"""The user's own files: scenarios at the user's operating point and inside the model's data, tune's
limit options and stated spec, honest labels of a controller file's design (issue 19 items 2-4)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from pidplus.cli import app
from pidplus.control import LQ, Poles
from pidplus.evaluation._comparison import (
    OUTSIDE,
    at_operating_point,
    check_scenario_range,
    compare,
    describe_design,
    model_range_of,
    resolve_target,
)
from pidplus.model import SDPModel

#: a heat-exchanger model as `pidplus identify` wrote it from the HeatExchanger plant (flow 0.12-0.69 kg/s)
HX = SDPModel(
    a=["0.0017728780887040487*u[k-1]**3 - 0.0056184726299157925*u[k-1]**2 + 0.09700983724917983*u[k-1]"
       " - 0.9798664418742449"],
    b=[1.7485505664071581], delay=1, dt=2.0, offset=2.4013840150690986, name="hx",
    bounds={"y": (45.00175152061576, 62.526798951209386), "u": (0.11653546794584102, 0.6884423198807431)},
)


#: a model whose frozen form has the sign of its local linearisation (an SDP in y only), for tune
TANK = SDPModel(a=[-0.93], b=["-(0.5 + 0.01*y[k-1])"], delay=1, dt=2.0, offset=5.0, name="tank",
                bounds={"y": (58.0, 72.0), "u": (0.1, 0.7)})


@pytest.fixture
def hx_file(tmp_path):
    return HX.save(tmp_path / "hx.toml")


@pytest.fixture
def tank_file(tmp_path):
    return TANK.save(tmp_path / "tank.toml")


def test_model_scenario_sits_inside_the_data():
    d = resolve_target(HX)
    lo, hi = model_range_of(HX)["u"]
    assert lo <= d.u0 <= hi  # the middle of the data, not of an actuator range
    ylo, yhi = model_range_of(HX)["y"]
    assert ylo <= d.r.min() and d.r.max() <= yhi
    check_scenario_range(d)  # no error


def test_operating_point_of_the_user_builds_the_scenario_there():
    d = at_operating_point(resolve_target(HX), u0=0.3)
    assert d.u0 == pytest.approx(0.3)
    assert d.y0 == pytest.approx(float(HX.output([d.y0] * 2, [0.3] * 2)), abs=1e-9)  # steady at u0
    assert d.design.frozen == {"y": pytest.approx(d.y0), "u": pytest.approx(0.3)}
    d2 = at_operating_point(resolve_target(HX), y0=55.0)
    assert d2.y0 == pytest.approx(55.0, abs=1e-6)


def test_scenario_outside_the_data_is_refused_naming_the_range():
    with pytest.raises(ValueError, match=r"u = 50 lies outside the range the model was identified on "
                                          r"\(y in \[45, 62\.53\], u in \[0\.1165, 0\.6884\]"):
        compare(HX, u0=50.0, controllers=["SDP-PID+"])


def test_heat_exchanger_with_limits_0_100_is_flagged_not_ok(hx_file, tmp_path):
    runner = CliRunner()
    ctrl = tmp_path / "controller.toml"
    res = runner.invoke(app, ["design", str(hx_file), "--lq", "--u-min", "0", "--u-max", "100", "--frozen",
                              "u=0.4", "--out", str(ctrl)])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["compare", str(ctrl), "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    statuses = {k: v["status"] for k, v in out["metrics"].items()}
    assert statuses["SDP-PID+"] == OUTSIDE and "ok" not in statuses.values()
    assert any("u in [0.1165, 0.6884]" in f and "outside data" in f for f in out["findings"])
    # the label is the file's design, not the automatic one
    assert "the controller file's design, LQ with Q = I, R = 1, P frozen at u = 0.4" in out["scenario"]


def test_compare_refuses_an_operating_point_outside_the_data_in_one_line(hx_file):
    res = CliRunner().invoke(app, ["compare", str(hx_file), "--u0", "50"])
    assert res.exit_code == 1
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and "u = 50" in lines[0] and "--u0/--y0" in lines[0]


def test_tune_on_a_model_file_needs_limits_before_the_search(hx_file, tmp_path):
    runner = CliRunner()
    res = runner.invoke(app, ["tune", str(hx_file), "--out", str(tmp_path / "t.toml")])
    assert res.exit_code == 2
    assert "gen " not in res.output  # refused before the first generation
    assert len(res.output.strip().splitlines()) == 1 and "--u-min and --u-max" in res.output
    assert not (tmp_path / "t.toml").exists()


def test_tune_on_a_model_file_writes_a_controller_with_the_stated_spec(tank_file, tmp_path):
    out = tmp_path / "t.toml"
    res = CliRunner().invoke(app, ["tune", str(tank_file), "--u-min", "0.1", "--u-max", "0.7", "--du-max",
                                   "0.05", "--max-iter", "3", "--popsize", "6", "-q", "--out", str(out)])
    assert res.exit_code == 0, res.output
    text = " ".join(res.output.split())
    assert "spec: minimise iae subject to max_overshoot_pct <= 0.5, min_band_after_rise_pct >= 100" \
        in text
    from pidplus.runtime import load_controller

    c = load_controller(out)
    assert (c.u_min, c.u_max, c.du_max) == (0.1, 0.7, 0.05)


def test_tune_help_names_the_accepted_files():
    res = CliRunner().invoke(app, ["tune", "--help"])
    assert "controller" in res.output and "model file" in res.output and "--u-min" in res.output


@pytest.mark.parametrize("design,opts,text", [
    (LQ(Q=1.0, R=1.0), {}, "LQ with Q = I, R = 1"),
    (LQ(Q=np.diag([5.0, 1.0]), R=2.0, frozen={"y": 7.0}, scheduled=False), {"form": "pi+"},
     "LQ with Q = diag(5, 1), R = 2, P frozen at y = 7, gains held (linear PID+) (form pi+)"),
    (Poles(poles=[0.5, 0.6]), {"du_max": 1.0}, "pole placement at 0.5, 0.6 (du_max 1)"),
])
def test_describe_design_states_the_actual_design(design, opts, text):
    assert describe_design(design, opts) == text


def test_robustness_runs_at_the_users_operating_point(hx_file):
    """robustness --u0/--y0 builds the scenario there, as compare does (the nominal run starts at u0)."""
    from pidplus.evaluation._montecarlo import robustness

    at = robustness(str(hx_file), draws=4, seed=1, scheduler="serial", u0=0.3)
    d = at_operating_point(resolve_target(str(hx_file)), u0=0.3)
    assert at.to_dict()["draws"] == 4
    assert np.isclose(at.nominal.u[0], d.u0, atol=0.05) and np.isclose(at.nominal.y[0], d.y0, atol=1e-6)
    default = robustness(str(hx_file), draws=4, seed=1, scheduler="serial")
    assert not np.isclose(default.nominal.y[0], d.y0, atol=1e-3)  # the file's own point is elsewhere
    res = CliRunner().invoke(app, ["robustness", str(hx_file), "--draws", "4", "--u0", "50"])
    assert res.exit_code == 1
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and "u = 50" in lines[0] and "--u0/--y0" in lines[0]
    res = CliRunner().invoke(app, ["robustness", "reeling", "--draws", "4", "--u0", "1"])
    assert res.exit_code == 1 and len(res.output.strip().splitlines()) == 1 and "--u0/--y0" in res.output
