"""comparison / report / ``pidplus compare``: every controller and metric, the same
noise for everybody, self-contained HTML, findings that follow the numbers, generic model files."""

from __future__ import annotations

import dataclasses
import json
import math
import re

import numpy as np
import pytest
from typer.testing import CliRunner

from pidplus import SDPModel
from pidplus.evaluation._comparison import (
    CONTROLLERS,
    METRICS,
    auto_scenario,
    compare,
    resolve_target,
    steady_state_u,
    steady_state_y,
    tune_pids,
)
from pidplus.evaluation._report import findings, render_html


@pytest.fixture(scope="module")
def reeling():
    return compare("reeling")


@pytest.fixture(scope="module")
def bitumen():
    return compare("bitumen")


@pytest.mark.parametrize("name", ["reeling", "bitumen"])
def test_table_has_every_controller_and_metric(name, reeling, bitumen):
    c = reeling if name == "reeling" else bitumen
    assert list(c.table.index) == list(CONTROLLERS)
    for m in METRICS:
        assert m in c.table.columns
    assert set(c.results) == set(CONTROLLERS)
    assert (c.table["status"] == "ok").all()
    # the SDP-PID+ row reproduces the demonstrator's own run (the paper's design)
    d = c.demonstrator
    ref = d.run(seed=c.seed).metrics(band=d.band)
    assert c.table.loc["SDP-PID+", "iae"] == pytest.approx(ref["iae"], rel=1e-12)
    for label, tp in c.tunings.items():
        assert tp.tuning is not None and tp.pid is not None, label
        assert tp.tuning.K > 0 and tp.tuning.Ti > 0


@pytest.mark.parametrize("name", ["reeling", "bitumen"])
def test_same_scenario_and_noise_for_every_controller(name, reeling, bitumen):
    c = reeling if name == "reeling" else bitumen
    runs = list(c.results.values())
    first = runs[0]
    for res in runs[1:]:
        np.testing.assert_array_equal(res.r, first.r)
        np.testing.assert_array_equal(res.d_out, first.d_out)
        np.testing.assert_array_equal(res.d_in, first.d_in)
        np.testing.assert_allclose(res.ym - res.y, first.ym - first.y, atol=1e-9)


def test_linear_pid_plus_holds_the_frozen_gain(reeling):
    lin = reeling.linear_gains
    sdp = reeling.sdp_gains
    assert set(lin) == set(sdp)
    # the reeling gains are scheduled on u: k_P1 varies over the run, the linear one is held
    assert sdp["k_P1"]["max"] > sdp["k_P1"]["min"]
    assert lin["k_P1"] == pytest.approx(sdp["k_P1"]["start"], rel=1e-9)


def test_relay_fallback_on_the_reeling_machine(reeling):
    tp = reeling.tunings["ZN ultimate"]
    assert tp.experiment["samples_per_period"] < 8
    assert any("refused by baselines.tune" in n for n in tp.notes)


def test_html_is_self_contained(tmp_path, bitumen):
    path = bitumen.to_html(tmp_path / "r.html")
    text = path.read_text(encoding="utf-8")
    assert "data:image/png;base64," in text
    assert not re.search(r"https?://|<script|<link|@import|url\(", text, re.I)
    assert re.findall(r'src="([^"]+)"', text) and all(
        s.startswith("data:image/png;base64,") for s in re.findall(r'src="([^"]+)"', text)
    )
    for label in CONTROLLERS:
        assert label in text
    assert "k_P1" in text and "Ti (s)" in text  # SDP gains and the tuning parameters
    for sentence in bitumen.findings():
        assert sentence.split(":")[0].replace("&", "&amp;") in text


def test_report_for_both_demonstrators(tmp_path, reeling, bitumen):
    html = render_html([reeling, bitumen])
    assert html.count("data:image/png;base64,") == 2
    assert "reeling" in html and "bitumen" in html


def test_findings_follow_the_numbers(bitumen):
    c = bitumen
    f = c.findings()
    s = c.table.loc["SDP-PID+"]
    for label in c.tunings:
        row = c.table.loc[label]
        claims_better = any(x.startswith(f"{label} does as well or better") for x in f)
        oscillates = not math.isfinite(row["settling_time"]) and row["tv_u"] > 5 * s["tv_u"]
        assert claims_better == (row["iae"] <= 1.05 * s["iae"] and not oscillates), label
    # make the best PID worse on paper: its "as well or better" sentence must disappear
    best = min(c.tunings, key=lambda lab: c.table.loc[lab, "iae"])
    table = c.table.copy()
    table.loc[best, "iae"] = 10 * s["iae"]
    f2 = findings(dataclasses.replace(c, table=table))
    assert not any(x.startswith(f"{best} does as well or better") for x in f2)
    others = [lab for lab in c.tunings if lab != best and table.loc[lab, "iae"] <= 1.05 * s["iae"]]
    no_match = [x for x in f2 if x.startswith("No tuned PID matches SDP-PID+ on")]
    assert bool(no_match and "IAE" in no_match[0]) == (not others)


def test_oscillating_pid_is_explained_by_measurements(reeling):
    f = " ".join(reeling.findings())
    # every reaction-curve PID oscillates on the delay-dominated reeling loop; the report says why
    # with the measured tau and the re-run without derivative action
    assert "does not settle" in f
    assert "tau = L/(L+T)" in f
    assert set(reeling.diagnostics) <= set(reeling.tunings)
    for diag in reeling.diagnostics.values():
        assert diag["pi_settles"] in (0.0, 1.0)


def test_scenario_overrides():
    c = compare("bitumen", controllers=["SDP-PID+"], scenario={"y0": 145.0, "noise_std": 0.1}, seed=4)
    d = c.demonstrator
    assert d.y0 == 145.0 and d.u0 == pytest.approx(steady_state_u(d.plant, 145.0))
    assert c.noise_std == 0.1 and c.results["SDP-PID+"].info["seed"] == 4
    with pytest.raises(ValueError, match="unknown scenario key"):
        compare("bitumen", scenario={"setpoint": 1.0})


def test_subset_and_unknown_controllers():
    c = compare("reeling", controllers=["SDP-PID+", "CHR setpoint 0%"])
    assert list(c.table.index) == ["SDP-PID+", "CHR setpoint 0%"]
    with pytest.raises(ValueError, match="unknown controller"):
        compare("reeling", controllers=["magic PID"])
    with pytest.raises(ValueError, match="neither a demonstrator"):
        resolve_target("no-such-file.toml")


def _toy_model(**meta) -> SDPModel:
    return SDPModel(a=[-1.6, 0.64], b=[0.02, 0.015], delay=2, dt=2.0, name="toy", meta=meta or None)


def test_generic_model_file(tmp_path):
    path = _toy_model(actuator={"u_min": 0.0, "u_max": 10.0}).save(tmp_path / "toy.toml")
    c = compare(path, seed=3)
    d = c.demonstrator
    assert list(c.table.index) == list(CONTROLLERS)
    # steady start at the operating point, a reachable setpoint step, an input load step
    assert d.u0 == pytest.approx(5.0) and d.y0 == pytest.approx(steady_state_y(d.plant, 5.0))
    levels = np.unique(d.r)
    assert levels.size == 2 and levels[1] == pytest.approx(steady_state_y(d.plant, 6.0))
    assert np.count_nonzero(np.diff(d.d_in)) == 1 and d.d_in[-1] == pytest.approx(-0.5)
    assert d.design.frozen == {"y": pytest.approx(d.y0), "u": pytest.approx(d.u0)}
    assert d.design.Q == 1.0 and d.design.R == 1.0
    # a linear model: the scheduled and the linear PID+ are the same controller
    np.testing.assert_allclose(c.results["SDP-PID+"].u, c.results["PID+ (linear)"].u)
    assert c.table.loc["SDP-PID+", "status"] == "ok"


def test_auto_scenario_sdp_model_steady_state():
    m = SDPModel(a=["-0.9 + 0.001*y[k-1]"], b=[0.05], delay=2, dt=1.0)
    d = auto_scenario(m, u_limits=(0.0, 20.0))
    ly, lu = m.lags
    assert m.output([d.y0] * (ly + 1), [d.u0] * (lu + 1)) == pytest.approx(d.y0)
    assert steady_state_u(m, d.y0, guess=1.0) == pytest.approx(d.u0)
    c = compare(m, controllers=["SDP-PID+", "PID+ (linear)"])
    assert c.table.loc["SDP-PID+", "status"] == "ok"


def test_tune_pids_records_failures():
    d = resolve_target("reeling")
    out = tune_pids(d, rules=["zn-step"], controller_type="PI")
    assert out[0].label == "ZN step PI" and out[0].tuning.Td == 0.0
    with pytest.raises(ValueError, match="outside the actuator range"):
        tune_pids(d, tune_at=1e6)


def test_cli_compare_json_and_files(tmp_path):
    from pidplus.cli import evaluate  # noqa: F401  (registers the commands)
    from pidplus.cli._app import app

    res = CliRunner().invoke(app, ["compare", "bitumen", "--json", "--png", str(tmp_path / "f.png"),
                                   "--html", str(tmp_path / "r.html")])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert set(out["metrics"]) == set(CONTROLLERS)
    assert out["findings"] and (tmp_path / "f.png").stat().st_size > 0
    assert "data:image/png;base64," in (tmp_path / "r.html").read_text(encoding="utf-8")
    res = CliRunner().invoke(app, ["compare", "nowhere.toml"])
    assert res.exit_code == 2 and "neither a demonstrator" in res.stderr  # a usage error (issue 8 item 4)


def test_comparison_result_convention(tmp_path, bitumen):
    import matplotlib.figure

    text = bitumen.summary()
    assert isinstance(text, str) and "SDP-PID+" in text and "IAE" in text
    fig = bitumen.plot()
    assert isinstance(fig, matplotlib.figure.Figure)
    fig2 = bitumen.plot(tmp_path / "c.png")
    assert isinstance(fig2, matplotlib.figure.Figure) and (tmp_path / "c.png").stat().st_size > 0
    d = bitumen.to_dict()
    json.dumps(d, allow_nan=False)


def test_one_time_axis_and_one_json_cleaner():
    from pidplus.evaluation import _comparison, _plotting
    from pidplus.evaluation._report import json_clean

    assert _comparison._time_axis is _plotting.time_axis  # kept importable for _montecarlo
    t = np.arange(0.0, 5 * 3600, 60.0)
    assert _plotting.time_axis(t)[1] == "time (h)"
    assert _plotting.time_axis(t[:20])[1] == "time (min)"
    out = json_clean({"a": np.float64("nan"), "b": np.arange(2), 3: (np.int64(1), float("inf"))})
    assert out == {"a": None, "b": [0, 1], "3": [1, None]}
    json.dumps(out, allow_nan=False)


@pytest.mark.parametrize("name", ["bitumen-heatup", "reeling-fullrange"])
def test_nonlinear_scenarios_in_compare(name):
    c = compare(name, controllers=["SDP-PID+", "PID+ (linear)", "CHR setpoint 0%"])
    assert set(c.table.index) == {"SDP-PID+", "PID+ (linear)", "CHR setpoint 0%"}
    assert resolve_target(name).name == name


@pytest.mark.slow  # two tunings, ~13 s
def test_cli_compare_tuned_is_the_fair_comparison():
    """`pidplus compare --tuned`: every controller tuned to one spec by the same optimiser (issue 12
    item 3); the reported best meets the spec with the lowest cost of those that do."""
    from pidplus.cli import app

    res = CliRunner().invoke(app, ["compare", "reeling", "--tuned", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["spec"]["max_overshoot_pct"] is not None  # the default spec is "no overshoot, in band"
    rows = {r["controller"]: r for r in out["table"]}
    assert {"SDP-PID+ (tuned)", "PID+ linear (tuned)"} <= set(rows) and len(rows) >= 6, set(rows)
    meeting = {k: r["cost"] for k, r in rows.items() if r["meets_spec"]}
    assert meeting and out["best"] == min(meeting, key=meeting.get)
    for r in rows.values():  # a row that meets the spec respects it
        assert not r["meets_spec"] or r["overshoot_pct"] <= out["spec"]["max_overshoot_pct"] + 1e-9
    res = CliRunner().invoke(app, ["compare", "reeling", "--spec", "x.toml"])
    assert res.exit_code == 2 and "--spec goes with --tuned" in res.stderr


def test_compare_reads_a_controller_file(tmp_path):
    """`run`, `compare` and codegen read one artefact: a controller file's design, limits and
    options are what compare simulates (not a default design of its model)."""
    from pidplus import LQ
    from pidplus.runtime import SDPPIDPlus, load_controller, save_controller
    from pidplus.sim.plants import reeling_machine

    d0 = reeling_machine()
    ctrl = SDPPIDPlus(d0.model, LQ(Q=[2.0, 1.0, 0.1, 0.5, 0.5], R=5.0, frozen=d0.design.frozen),
                      u_min=0.0, u_max=8.0,
                      du_max=0.4, u0=d0.u0, y0=d0.y0)
    path = save_controller(ctrl, tmp_path / "ctl.toml")
    d = resolve_target(str(path))
    assert (d.u_min, d.u_max) == (0.0, 8.0)
    built = d.controller()
    assert built.du_max == 0.4 and built.design.R == 5.0
    # the file's design: the same gain at the design point (the start gain follows the scenario's
    # operating point, since the gain is scheduled)
    np.testing.assert_array_equal(built.schedule.k_design, load_controller(path).schedule.k_design)
    c = compare(str(path), controllers=["SDP-PID+", "PID+ (linear)"])
    ref = d.run(seed=c.seed).metrics(band=d.band)
    assert c.table.loc["SDP-PID+", "iae"] == pytest.approx(ref["iae"], rel=1e-12)
    assert c.results["SDP-PID+"].u.max() <= 8.0
    assert np.max(np.abs(np.diff(c.results["SDP-PID+"].u))) <= 0.4 + 1e-12  # the file's rate limit
    runner = CliRunner()
    from pidplus.cli import app

    res = runner.invoke(app, ["compare", str(path), "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["metrics"]["SDP-PID+"]["iae"] == pytest.approx(ref["iae"], rel=1e-9)


def test_linear_pid_plus_of_a_pole_placement_controller_file(tmp_path):
    """A Poles design's linear PID+: the same poles placed once on the frozen model (held gain)."""
    from pidplus import Poles
    from pidplus.evaluation._comparison import linear_controller
    from pidplus.runtime import SDPPIDPlus, save_controller
    from pidplus.sim.plants import reeling_machine

    d0 = reeling_machine()
    frozen = dict(d0.design.frozen)
    ctrl = SDPPIDPlus(d0.model, Poles(poles=[0.5, 0.55, 0.6, 0.3, 0.2], frozen=frozen), u_min=0.0,
                      u_max=10.0, u0=d0.u0, y0=d0.y0)
    d = resolve_target(str(save_controller(ctrl, tmp_path / "poles.toml")))
    lin = linear_controller(d)
    a0, b0 = d.model.frozen(**frozen)
    a1, b1 = lin.model.frozen()
    np.testing.assert_array_equal(a1, a0)
    np.testing.assert_array_equal(b1, b0)
    assert lin.schedule.kind == "fixed"
    # its closed-loop poles at the frozen point are the requested ones (python-control-free check:
    # the eigenvalues of F - g k of the NMSS at that point)
    from pidplus.control import nmss

    ss = nmss(a0, b0)
    F, g = ss.F, ss.g
    eig = np.sort_complex(np.linalg.eigvals(F - np.outer(g, lin.schedule.k_design)))
    np.testing.assert_allclose(eig, np.sort_complex(np.array([0.5, 0.55, 0.6, 0.3, 0.2], complex)),
                               atol=1e-8)
    c = compare(str(tmp_path / "poles.toml"), controllers=["SDP-PID+", "PID+ (linear)"])
    assert set(c.results) == {"SDP-PID+", "PID+ (linear)"}
    assert (c.table["status"] == "ok").all()


def test_linear_pid_plus_of_a_per_sample_placement_freezes_at_the_scenario(tmp_path):
    """A Poles design without a frozen point (per-sample placement): the linear PID+ and the tune
    searches freeze the model at the scenario's operating point instead of failing."""
    from pidplus import Poles
    from pidplus.evaluation._comparison import linear_controller, operating_point
    from pidplus.runtime import SDPPIDPlus, save_controller
    from pidplus.sim.plants import reeling_machine

    d0 = reeling_machine()
    ctrl = SDPPIDPlus(d0.model, Poles(poles=[0.5, 0.55, 0.6, 0.3, 0.2]), u_min=0.0, u_max=10.0,
                      u0=d0.u0, y0=d0.y0)
    d = resolve_target(str(save_controller(ctrl, tmp_path / "p.toml")))
    assert operating_point(d) == {"y": d.y0, "u": d.u0}
    lin = linear_controller(d)
    np.testing.assert_array_equal(lin.model.frozen()[0], d.model.frozen(y=d.y0, u=d.u0)[0])
    assert lin.schedule.kind == "fixed" and d.controller().schedule.kind != "fixed"
