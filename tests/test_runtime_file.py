"""The controller file (save_controller / load_controller) and `pidplus design`."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest
from typer.testing import CliRunner

from pidplus.cli import app
from pidplus.control import LQ, Poles
from pidplus.errors import ConfigError
from pidplus.model import SDPModel
from pidplus.runtime import SDPPIDPlus, controller_to_dict, load_controller, save_controller
from pidplus.sim import plants, simulate


@pytest.mark.parametrize("name", ["reeling", "bitumen"])
def test_round_trip_reproduces_the_closed_loop(tmp_path, name):
    d = plants.reeling_machine() if name == "reeling" else plants.bitumen_tank()
    ctrl = d.controller(du_max=3.0)
    path = save_controller(ctrl, tmp_path / "c.toml")
    back = load_controller(path)
    assert back.u_min == ctrl.u_min and back.u_max == ctrl.u_max and back.du_max == 3.0
    assert back.u0 == ctrl.u0 and back.y0 == ctrl.y0 and back.form == ctrl.form
    a = simulate(d.plant, ctrl, d.r, y0=d.y0, u0=d.u0, d_out=d.d_out, d_in=d.d_in, noise_std=1.0, seed=3)
    b = simulate(d.plant, back, d.r, y0=d.y0, u0=d.u0, d_out=d.d_out, d_in=d.d_in, noise_std=1.0, seed=3)
    np.testing.assert_array_equal(a.u, b.u)  # the same controller, sample for sample


def test_poles_design_with_complex_poles_round_trips(tmp_path):
    model = SDPModel(a=[-0.8], b=[0.5], delay=1, dt=1.0)
    poles = [0.5, complex(0.6, 0.2), complex(0.6, -0.2)]
    ctrl = SDPPIDPlus(model, Poles(poles=poles), u_min=-5.0, u_max=5.0)
    save_controller(ctrl, tmp_path / "p.toml")
    back = load_controller(tmp_path / "p.toml")
    np.testing.assert_allclose(back.k, ctrl.k, rtol=1e-12)
    # the closed-loop poles of the reloaded gains are the requested ones (independent route: eig)
    from pidplus.control import nmss

    s = nmss(*model.frozen(), form=back.form)
    eig = np.linalg.eigvals(s.F - np.outer(s.g, back.k))
    np.testing.assert_allclose(np.sort_complex(eig), np.sort_complex(np.array(poles)), atol=1e-8)


def test_file_is_the_model_file_plus_design_and_controller(tmp_path):
    d = plants.bitumen_tank()
    save_controller(d.controller(), tmp_path / "c.toml")
    data = tomllib.loads((tmp_path / "c.toml").read_text())
    assert data["format"] == 1 and data["design"]["kind"] == "lq"
    assert data["design"]["Q"] == [5.0, 1.0, 20000.0, 1.0, 1.0]  # a diagonal Q is written as its diagonal
    model = SDPModel.from_dict({k: v for k, v in data.items() if k in ("model", "parameters")})
    assert model.describe() == d.plant.describe()


def _write(tmp_path, text):
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


BASE = """format = 1
[model]
delay = 1
dt = 1.0
[parameters]
a1 = -0.8
b1 = 0.5
[design]
kind = "lq"
R = 1.0
[controller]
u_min = 0.0
u_max = 10.0
"""


def test_every_wrong_field_is_named_in_one_message(tmp_path):
    text = BASE.replace("R = 1.0", "R = -1.0\nQq = 3").replace("u_max = 10.0", "u_max = 10.0\ndu_max = 0.0")
    with pytest.raises(ConfigError) as exc:
        load_controller(_write(tmp_path, text))
    msg = str(exc.value)
    assert "\n" not in msg
    for field in ("design.lq.R", "design.lq.Qq", "controller.du_max"):
        assert field in msg, msg
    assert "unknown key" in msg


def test_limits_are_required_and_checked(tmp_path):
    with pytest.raises(ConfigError, match=r"controller.u_max: missing"):
        load_controller(_write(tmp_path, BASE.replace("u_max = 10.0\n", "")))
    with pytest.raises(ConfigError, match="must be below"):
        load_controller(_write(tmp_path, BASE.replace("u_max = 10.0", "u_max = -1.0")))
    with pytest.raises(ConfigError, match="format = 1"):
        load_controller(_write(tmp_path, BASE.replace("format = 1\n", "")))
    with pytest.raises(ConfigError, match="format"):
        load_controller(_write(tmp_path, BASE.replace("format = 1", "format = 2")))
    with pytest.raises(ConfigError, match="not a valid TOML"):
        load_controller(_write(tmp_path, "format = = 1"))


def test_optional_controller_options_need_a_controller_that_has_them(tmp_path):
    import inspect

    text = BASE.replace("u_max = 10.0", "u_max = 10.0\ny_range = [0.0, 100.0]")
    if "y_range" in inspect.signature(SDPPIDPlus.__init__).parameters:
        assert load_controller(_write(tmp_path, text)) is not None
    else:
        with pytest.raises(ConfigError, match="y_range"):
            load_controller(_write(tmp_path, text))


def test_infinite_limits_are_refused_and_nothing_is_written(tmp_path):
    model = SDPModel(a=[-0.8], b=[0.5], delay=1)
    with pytest.raises(ConfigError, match="infinite actuator limits"):
        save_controller(SDPPIDPlus(model, LQ()), tmp_path / "x.toml")
    assert not (tmp_path / "x.toml").exists()


def test_uncontrollable_design_in_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot be computed"):
        load_controller(_write(tmp_path, BASE.replace("b1 = 0.5", "b1 = 0.0")))


runner = CliRunner()


def test_cli_design_builtin_matches_the_paper_design(tmp_path):
    out = tmp_path / "r.toml"
    res = runner.invoke(app, ["design", "reeling", "--out", str(out), "--du-max", "2"])
    assert res.exit_code == 0, res.output
    ctrl = load_controller(out)
    ref = plants.reeling_machine().controller()
    np.testing.assert_allclose(ctrl.k, ref.k, rtol=1e-12)
    assert ctrl.du_max == 2.0


def test_cli_design_model_file_lq_and_poles(tmp_path):
    model = SDPModel(a=["-0.8 + 0.001*y[k-1]"], b=[0.5], delay=1, dt=2.0)
    model.save(tmp_path / "m.toml")
    out = tmp_path / "c.toml"
    args = [
        "design",
        str(tmp_path / "m.toml"),
        "--out",
        str(out),
        "--lq",
        "--q",
        "1,2,3",
        "--r",
        "4",
        "--frozen",
        "y=10",
        "--u-min",
        "0",
        "--u-max",
        "100",
    ]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    ref = SDPPIDPlus(model, LQ(Q=[1.0, 2.0, 3.0], R=4.0, frozen={"y": 10.0}), u_min=0.0, u_max=100.0)
    np.testing.assert_allclose(load_controller(out).k, ref.k, rtol=1e-12)
    res = runner.invoke(
        app,
        [
            "design",
            str(tmp_path / "m.toml"),
            "--out",
            str(out),
            "--poles",
            "0.5,0.6,0.7",
            "--frozen",
            "y=10",
            "--u-min",
            "0",
            "--u-max",
            "100",
        ],
    )
    assert res.exit_code == 0, res.output
    assert controller_to_dict(load_controller(out))["design"]["kind"] == "poles"


def test_cli_design_errors_are_one_line(tmp_path):
    model = SDPModel(a=[-0.8], b=[0.5], delay=1)
    model.save(tmp_path / "m.toml")
    res = runner.invoke(app, ["design", str(tmp_path / "m.toml"), "--out", str(tmp_path / "c.toml")])
    assert res.exit_code == 2 and "--u-min and --u-max are required" in res.output
    res = runner.invoke(app, ["design", "reeling", "--out", str(tmp_path / "c.toml"), "--poles", "0.5,0.5"])
    assert res.exit_code == 1 and "need 5 poles" in res.output
    assert not (tmp_path / "c.toml").exists()
    res = runner.invoke(app, ["design", "reeling", "--out", str(tmp_path / "c.toml"), "--poles",
                              "0.5,0.5,0.5,0.5,0.5", "--fixed"])
    assert res.exit_code == 2 and "--fixed goes with an LQ design" in res.output
    assert not (tmp_path / "c.toml").exists()


def test_cli_design_says_when_the_start_is_not_a_steady_state(tmp_path):
    """A model with an offset designed at the default (u0, y0) = (0, 0): the note names the steady
    state; at a steady state there is no note."""
    model = SDPModel(a=[-0.8], b=[0.5], delay=1, offset=1.0)  # y_ss = (0.5 u + 1) / 0.2
    model.save(tmp_path / "m.toml")
    base = ["design", str(tmp_path / "m.toml"), "--u-min", "0", "--u-max", "10", "--lq"]
    res = runner.invoke(app, [*base, "--out", str(tmp_path / "c.toml")])
    assert res.exit_code == 0, res.output
    assert "not a steady state" in res.stderr and "--y0 5" in res.stderr  # y_ss(0) = 5
    res = runner.invoke(app, [*base, "--out", str(tmp_path / "c2.toml"), "--u0", "2", "--y0", "10"])
    assert res.exit_code == 0 and "steady state" not in res.stderr  # y_ss(2) = 10


def test_cli_run_says_when_the_controller_file_does_not_start_at_a_steady_state(tmp_path):
    """`pidplus run` repeats design's note for the controller file it runs (then runs as before)."""
    model = SDPModel(a=[-0.8], b=[0.5], delay=1, offset=1.0, dt=1.0)  # y_ss = (0.5 u + 1) / 0.2
    model.save(tmp_path / "m.toml")
    base = ["design", str(tmp_path / "m.toml"), "--u-min", "0", "--u-max", "10", "--lq"]
    for name, extra in (("off.toml", []), ("on.toml", ["--u0", "2", "--y0", "10"])):
        assert runner.invoke(app, [*base, "--out", str(tmp_path / name), *extra]).exit_code == 0
        (tmp_path / f"run-{name}").write_text(
            f'[controller]\nfile = "{name}"\n[loop]\ndt = 1.0\nsafe_output = 0.0\nsetpoint = 8.0\n'
            'samples = 3\ntime_scale = 1e6\nstatus = false\n[io]\nbackend = "sim"\nplant = "m.toml"\n'
            '[safety]\ny_range = [-100.0, 100.0]\nreaction = "hold"\n'
        )
        res = runner.invoke(app, ["run", str(tmp_path / f"run-{name}")])
        assert res.exit_code == 0, res.output
        assert ("not a steady state" in res.stderr) == (name == "off.toml"), res.stderr
    assert "to pidplus design --out" in runner.invoke(app, ["run", str(tmp_path / "run-off.toml")]).stderr


@pytest.mark.parametrize("argv", [["compare"], ["codegen", "--target", "c", "--out", "gen"]])
def test_crossed_limits_read_as_our_own_line_in_every_command(tmp_path, argv, monkeypatch):
    # the validator's message, without the validation library's "Value error, " prefix, and the
    # same exit code (1: a file that cannot be used) whichever command reads the file
    path = _write(tmp_path, BASE.replace("u_max = 10.0", "u_max = -1.0"))
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(app, [argv[0], str(path), *argv[1:]])
    assert res.exit_code == 1, res.output
    line = res.stderr.strip()
    assert "\n" not in line and "Value error" not in line
    assert line.endswith("controller: u_min = 0.0 must be below u_max = -1.0"), line
