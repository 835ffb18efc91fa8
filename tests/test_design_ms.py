"""The margin-scheduled SDP-PID+ design (``design --max-ms``, issue 26): Ms at the target at every point.

The Ms of each frozen loop is recomputed independently of ``pidplus.control._margins`` with
scipy.signal's discrete state-space frequency response of the closed loop's sensitivity.
"""

from __future__ import annotations

import copy
import functools
import math

import numpy as np
import pytest
import scipy.signal
from typer.testing import CliRunner

import pidplus
from pidplus.cli import app
from pidplus.control import LQ, WeightSchedule, frozen_points, margin_schedule, modulus_margin
from pidplus.runtime import SDPPIDPlus, load_controller

runner = CliRunner()


def _model(**kw: object) -> pidplus.SDPModel:
    """A first-order plant whose gain grows 6x across its range (0..10), pole 0.9 (0.8 at the top)."""
    return pidplus.SDPModel(a=["-0.9 + 0.01*y[k-1]"], b=["0.1*(1 + 0.5*y[k-1])"], dt=1.0,
                            bounds={"y": (0.0, 10.0)}, **kw)  # type: ignore[arg-type]


def _ms_scipy(F: np.ndarray, g: np.ndarray, k: np.ndarray) -> float:
    """Ms = max |S| on a dense grid: S(z) = 1 - k (zI - (F - g k))^-1 g (the sensitivity at the input)."""
    Fc = F - np.outer(g, k)
    sys = scipy.signal.dlti(Fc, g.reshape(-1, 1), -k.reshape(1, -1), np.ones((1, 1)), dt=1.0)
    w = np.concatenate([np.logspace(-5, math.log10(math.pi), 20000), [math.pi]])
    _, H = sys.freqresp(w)
    return float(np.max(np.abs(H)))


@functools.lru_cache(maxsize=8)
def _schedule(target: float, y0: float) -> tuple[list, object]:
    m = _model()
    u0, y0 = m.steady_state(y=y0)
    pts = frozen_points(m, u0, y0)
    return pts, margin_schedule(m, target, pts)


def _ctrl(m: pidplus.SDPModel, target: float, y0: float = 4.0) -> tuple[SDPPIDPlus, list, object]:
    pts, ms = _schedule(target, y0)
    u0, y0 = m.steady_state(y=y0)
    spec = LQ(frozen={"y": y0}, R=ms.r_at(y0), R_schedule=ms.weights(target))
    return SDPPIDPlus(m, spec, u_min=0.0, u_max=20.0, u0=u0, y0=y0, law="velocity"), pts, ms


@pytest.mark.parametrize("target", [1.4, 1.6, 2.0])
def test_ms_is_the_target_at_every_frozen_point(target: float) -> None:
    m = _model()
    ctrl, pts, ms = _ctrl(m, target)
    assert ctrl.schedule.kind == "margin"
    assert ms.met.all() and ms.knots.size == 6  # the operating point and 5 equilibria
    p = ctrl.schedule
    for u, y in pts:
        a, b = m.frozen(y=y, u=u)
        th = np.concatenate([a, b])
        F, g = p.matrices(th)
        k, _ = p.gain(th, None, s=y)
        assert abs(_ms_scipy(F, g, np.asarray(k)) - target) <= 2e-3 * target, (y, target)
    # the schedule's weights differ across the range (the plant's gain varies 6x): not one design
    assert ms.R.max() / ms.R.min() > 3.0
    assert modulus_margin(ctrl, pts) == pytest.approx(target, rel=2e-3)


def test_the_controller_runs_the_design_of_its_weight_at_each_sample() -> None:
    """On a run, the gain at each sample is the LQ design of the frozen model with R(y_k)."""
    m = _model()
    ctrl, _, ms = _ctrl(m, 1.6)
    p = ctrl.schedule
    rng = np.random.default_rng(3)
    y = 5.0
    for _ in range(25):
        y = float(np.clip(y + rng.normal(0, 1.0), 0.0, 10.0))
        ctrl.step(6.0, y)
        a, b = m.frozen(y=y)
        F, g = p.matrices(np.concatenate([a, b]))
        kref = pidplus.control.lq(F, g, 1.0, ms.r_at(y)).K
        np.testing.assert_allclose(ctrl.k, kref, rtol=1e-9, atol=1e-12)


def test_scalar_and_batch_controllers_agree() -> None:
    """The batch controller runs the same margin-scheduled gains as the scalar one, run by run."""
    from pidplus.runtime import BatchSDPPIDPlus

    m = _model()
    ctrl, _, _ = _ctrl(m, 1.6)
    b = BatchSDPPIDPlus(ctrl, 3)
    rng = np.random.default_rng(5)
    ys = np.clip(4.0 + np.cumsum(rng.normal(0, 0.3, (30, 3)), axis=0), 0.0, 10.0)
    singles = [copy.copy(ctrl) for _ in range(3)]
    for k in range(30):
        ub = b.step(6.0, ys[k])
        us = [c.step(6.0, float(ys[k, i])) for i, c in enumerate(singles)]
        np.testing.assert_allclose(ub, us, rtol=1e-12, atol=1e-12)


def test_a_held_gain_is_judged_on_every_loop_given_the_worst_binds() -> None:
    """held= with loops= (the identified model's local linearisations): max Ms over them = the target."""
    lin = pidplus.SDPModel(a=[-0.85], b=[0.3], dt=1.0)  # the tangent model at the design point
    loops = [np.array([-0.85, 0.3]), np.array([-0.95, 0.4]), np.array([-0.7, 0.9]), np.array([-0.9, 0.05])]
    pts = [(1.0, 2.0), (1.0, 1.0), (1.0, 3.0), (1.0, 4.0)]
    r = margin_schedule(lin, 1.6, pts, held={"y": 2.0}, loops=loops)
    assert r.signal is None and np.all(r.R == r.R[0]) and r.met.all()
    s0 = pidplus.control.nmss(np.array([-0.85]), np.array([0.3]))
    k = pidplus.control.lq(s0.F, s0.g, 1.0, float(r.R[0])).K
    ms = []
    for th in loops:
        si = pidplus.control.nmss(th[:1], th[1:])
        ms.append(_ms_scipy(si.F, si.g, k))
    assert max(ms) == pytest.approx(1.6, rel=2e-3)
    assert np.allclose(sorted(ms), sorted(r.ms), rtol=2e-3)
    assert ms[2] == max(ms)  # the largest gain binds


def test_held_gain_of_a_margin_design_is_the_design_points_weight() -> None:
    """scheduled=False (what tune's linear PID+ and compare do to a design): R(s_0) held."""
    import dataclasses

    m = _model()
    ctrl, _, ms = _ctrl(m, 1.6)
    held = SDPPIDPlus(m, dataclasses.replace(ctrl.design, scheduled=False), u_min=0.0, u_max=20.0,
                      u0=ctrl.u0, y0=ctrl.y0)
    assert held.schedule.kind == "fixed"
    a, b = m.frozen(y=4.0)
    F, g = held.schedule.matrices(np.concatenate([a, b]))
    kref = pidplus.control.lq(F, g, 1.0, ms.r_at(4.0)).K
    np.testing.assert_allclose(held.schedule.k_design, kref, rtol=1e-12)
    with pytest.raises(ValueError, match="per_sample"):
        dataclasses.replace(ctrl.design, per_sample=True)


def test_the_tuning_population_runs_the_margin_kind_like_the_controller() -> None:
    """tune's vectorised population (the untuned design's score) = the scalar controller, sample by sample."""
    from pidplus.evaluation._tune import _Population

    m = _model()
    ctrl, _, _ = _ctrl(m, 1.6)
    other, _, _ = _ctrl(m, 2.0)
    pop = _Population([ctrl, other])
    pop.reset()
    singles = [copy.copy(ctrl), copy.copy(other)]
    for c in singles:
        c.reset(u0=ctrl.u0, y0=ctrl.y0)
    rng = np.random.default_rng(11)
    ys = np.clip(4.0 + np.cumsum(rng.normal(0, 0.3, (30, 2)), axis=0), 0.0, 10.0)
    for k in range(30):
        up = pop.step(6.0, ys[k])
        us = [c.step(6.0, float(ys[k, i])) for i, c in enumerate(singles)]
        np.testing.assert_allclose(up, us, rtol=1e-9, atol=1e-9)


def test_weight_schedule_is_monotone_between_knots_and_held_outside() -> None:
    rng = np.random.default_rng(7)
    for _ in range(50):
        kn = np.sort(rng.uniform(-5, 5, 6))
        R = 10.0 ** rng.uniform(-3, 3, 6)
        ws = WeightSchedule("y[k-1]", tuple(kn), tuple(R))
        for i in range(5):
            s = np.linspace(kn[i], kn[i + 1], 23)
            v = np.array([ws.value(x) for x in s])
            d = np.diff(v)
            assert np.all(d >= -1e-12 * v.max()) or np.all(d <= 1e-12 * v.max())  # monotone per interval
            assert v[0] == pytest.approx(R[i], rel=1e-12) and v[-1] == pytest.approx(R[i + 1], rel=1e-12)
            lo, hi = min(R[i], R[i + 1]), max(R[i], R[i + 1])
            assert np.all(v >= lo * (1 - 1e-12)) and np.all(v <= hi * (1 + 1e-12))
        assert ws.value(kn[0] - 100) == pytest.approx(R[0]) and ws.value(kn[-1] + 1) == pytest.approx(R[-1])
    with pytest.raises(ValueError, match="strictly increasing"):
        WeightSchedule("y[k-1]", (1.0, 1.0), (1.0, 2.0))
    with pytest.raises(ValueError, match="one lagged signal"):
        WeightSchedule("y", (1.0,), (1.0,))


def _model_file(tmp_path, m: pidplus.SDPModel) -> str:  # type: ignore[no-untyped-def]
    path = tmp_path / "m.toml"
    m.save(path)
    return str(path)


def _design_margin(tmp_path, *extra: str):  # type: ignore[no-untyped-def]
    """``pidplus design --max-ms 1.6`` of the test model at y = 4 (the frozen model as identified)."""
    mfile = _model_file(tmp_path, _model())
    out = tmp_path / "c.toml"
    r = runner.invoke(app, ["design", mfile, "--out", str(out), "--u-min", "0", "--u-max", "20",
                            "--frozen", "y=4", "--max-ms", "1.6", "--local", "off", *extra])
    assert r.exit_code == 0, r.output
    return out, r


def test_design_max_ms_writes_the_schedule_and_load_reproduces_the_gains(tmp_path) -> None:  # type: ignore[no-untyped-def]
    out, r = _design_margin(tmp_path)
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("Ms at the frozen points")]
    assert len(line) == 1 and line[0].count(": 1.6 (R=") == 6, r.stdout
    text = out.read_text()
    assert "R_schedule" in text and 'signal = "y[k-1]"' in text
    c1 = load_controller(out)
    assert c1.schedule.kind == "margin" and c1.design.R_schedule is not None
    c2 = load_controller(out)
    assert c2.design.R_schedule == c1.design.R_schedule
    # the same file, loaded twice and saved again: the same numbers, the same gains at every sample
    out2 = tmp_path / "c2.toml"
    pidplus.runtime.save_controller(c1, out2)
    assert out2.read_text() == text
    rng = np.random.default_rng(0)
    for _ in range(60):
        y = float(rng.uniform(0, 10))
        u1, u2 = c1.step(6.0, y), c2.step(6.0, y)
        assert u1 == u2 and np.array_equal(c1.k, c2.k)
    assert modulus_margin(c1, frozen_points(c1.model, c1.u0, c1.y0)) == pytest.approx(1.6, rel=2e-3)


def test_design_json_states_the_schedule(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import json

    _, r = _design_margin(tmp_path, "--json")
    info = json.loads(r.stdout)["margin"]
    assert info["signal"] == "y[k-1]" and len(info["knots"]) == 6 and all(info["met"])
    assert np.allclose(info["ms"], 1.6, rtol=2e-3) and np.all(np.diff(info["knots"]) > 0)


def test_codegen_refuses_the_margin_kind_in_one_line(tmp_path) -> None:  # type: ignore[no-untyped-def]
    out, r = _design_margin(tmp_path)
    r = runner.invoke(app, ["codegen", str(out), "--target", "c", "--out", str(tmp_path / "gen")])
    assert r.exit_code == 1 and "margin-scheduled" in r.output and len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "gen").exists()


def test_an_unreachable_target_is_said_in_one_line(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """An open-loop unstable plant (pole 1.3): no LQ weight brings Ms to 1.2."""
    mfile = _model_file(tmp_path, pidplus.SDPModel(a=[-1.3], b=[0.5], dt=1.0))
    out = tmp_path / "c.toml"
    r = runner.invoke(app, ["design", mfile, "--out", str(out), "--u-min", "-50", "--u-max", "50",
                            "--max-ms", "1.2"])
    assert r.exit_code == 0, r.output
    notes = [ln for ln in r.stderr.splitlines() if "cannot be met" in ln]
    assert len(notes) == 1 and "least Ms 1.3" in notes[0], r.stderr
    assert out.exists()
    r = runner.invoke(app, ["design", mfile, "--out", str(out), "--u-min", "-50", "--u-max", "50",
                            "--max-ms", "2"])
    assert r.exit_code == 0 and "cannot be met" not in r.stderr
    c = load_controller(out)
    assert modulus_margin(c, [(0.0, 0.0)]) == pytest.approx(2.0, rel=2e-3)


def test_max_ms_usage_errors(tmp_path) -> None:  # type: ignore[no-untyped-def]
    mfile = _model_file(tmp_path, _model())
    base = ["design", mfile, "--out", str(tmp_path / "c.toml"), "--u-min", "0", "--u-max", "20"]
    for extra, word in ((["--max-ms", "1.0"], "target > 1"),
                        (["--max-ms", "1.6", "--r", "2"], "leave out --r"),
                        (["--max-ms", "1.6", "--poles", "0.5,0.5,0.5"], "--poles")):
        r = runner.invoke(app, base + extra)
        assert r.exit_code == 2 and word in r.output, r.output
        assert not (tmp_path / "c.toml").exists()


def _bench_margin():  # type: ignore[no-untyped-def]
    """bench/e2e_margin.py (and the e2e_plants helpers it imports), loaded by path."""
    import importlib.util
    import sys
    from pathlib import Path

    bench = Path(__file__).resolve().parents[1] / "bench"
    if str(bench) not in sys.path:
        sys.path.insert(0, str(bench))
    spec = importlib.util.spec_from_file_location("e2e_margin", bench / "e2e_margin.py")
    mod = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod


@pytest.mark.slow
@pytest.mark.parametrize("name", ["tank", "hx"])
def test_on_the_plant_the_margin_design_meets_the_pi_and_holds_its_margin(name: str, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The user path (experiment, identify, design --max-ms 1.6) run on the first-principles plant:
    IAE within 1 % of the recorded plant-tuned PI, never worse than the default design by more than
    1 %, and Ms on the plant's own linearisations within 1.55..1.65 (docs/evaluation.md, issue 26 night)."""
    e2e = _bench_margin()
    rows = e2e.plant_rows(name, tmp_path)
    iae, iae0 = rows["max_ms"]["plant"]["iae"], rows["default"]["plant"]["iae"]
    assert iae <= 1.01 * e2e.PI_IAE[name] and iae <= 1.01 * iae0, (iae, iae0)
    ms_plant = [m for _, m in rows["max_ms"]["ms_plant"]]
    assert 1.55 <= min(ms_plant) and max(ms_plant) <= 1.65, ms_plant
    assert rows["max_ms"]["kind"] == "margin"


@pytest.mark.parametrize(("a", "b", "noted"), [(-0.954, -4.2, True), (-0.9, 0.05, False)])
def test_design_without_max_ms_says_when_its_margin_is_above_1_6(tmp_path, a, b, noted):
    """The default design names its Ms and the remedy when Ms > 1.6, and only then (issue 26).

    The plant of the first case is the heat exchanger's local linearisation (pole 0.954, gain -91):
    Q = I puts |S|'s peak at the Nyquist frequency.  The Ms is recomputed with scipy.
    """
    m = tmp_path / "m.toml"
    pidplus.SDPModel(a=[a], b=[b], dt=1.0).save(m)
    r = runner.invoke(app, ["design", str(m), "--out", str(tmp_path / "c.toml"), "--u-min", "-10",
                            "--u-max", "10"])
    assert r.exit_code == 0, r.output
    ctrl = load_controller(tmp_path / "c.toml")
    th = np.array([a, b])
    F, g = ctrl.schedule.matrices(th)
    k, _ = ctrl.schedule.gain(th, None)
    ms = _ms_scipy(np.asarray(F, float), np.asarray(g, float), np.asarray(k, float))
    assert (ms > 1.6) == noted
    said = [ln for ln in r.stderr.splitlines() if "--max-ms 1.6" in ln]
    assert len(said) == (1 if noted else 0)
    if noted:
        assert f"largest Ms is {ms:.3g}" in said[0]
    r2 = runner.invoke(app, ["design", str(m), "--out", str(tmp_path / "c2.toml"), "--u-min", "-10",
                             "--u-max", "10", "--max-ms", "1.6"])
    assert r2.exit_code == 0 and "--max-ms 1.6 sets" not in r2.stderr


@pytest.mark.parametrize("target", [1.2, 1.6, 2.5, 4.0])
def test_design_says_when_the_margin_binds_nowhere(tmp_path, target: float) -> None:  # type: ignore[no-untyped-def]
    """The one-line note appears exactly when every frozen point's Ms is > 1 % under the target (the loop
    is then the weight search's fastest); the Ms figures are the JSON's, recomputed by the schedule."""
    import json

    mfile = _model_file(tmp_path, _model())
    out = tmp_path / "c.toml"
    r = runner.invoke(app, ["design", mfile, "--out", str(out), "--u-min", "0", "--u-max", "20",
                            "--frozen", "y=4", "--max-ms", f"{target:g}", "--local", "off", "--json"])
    assert r.exit_code == 0, r.output
    info = json.loads(r.stdout)["margin"]
    slack = all(info["met"]) and all(m < 0.99 * target for m in info["ms"])
    noted = "binds at none" in r.stderr
    assert noted == slack, (info["ms"], r.stderr)
    if noted:
        assert min(info["R"]) == pytest.approx(1e-6, rel=1e-9)  # the fastest weight of the search
        assert len([ln for ln in r.stderr.splitlines() if "binds at none" in ln]) == 1
    if target == 4.0:
        assert noted  # this model's fastest loop has Ms below 4 at every frozen point


def test_tune_keeps_the_tighter_margin_a_design_was_given(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A margin-scheduled design (target 1.3) tuned to a spec of Ms <= 1.6: scored on the model's range
    (the default) the tuned loop keeps 1.3, the room the design left for the model's error, and the
    result says so and states the margin it met; ``robust="nominal"`` trusts the model and uses 1.6."""
    from pidplus.evaluation._tune import Spec, tune
    from pidplus.runtime import save_controller

    m = _model()
    ctrl, _, _ = _ctrl(m, 1.3)
    path = save_controller(ctrl, tmp_path / "c13.toml")
    r = np.r_[np.full(20, 4.0), np.full(80, 6.0), np.full(80, 3.0)]
    scen = {"r": r, "y0": ctrl.y0, "u0": ctrl.u0, "noise_std": 0.0, "u_min": 0.0, "u_max": 20.0}
    kept, res = tune(str(path), Spec(criterion="iae", max_ms=1.6), scenario=scen, max_iter=1, popsize=4,
                     raise_infeasible=False)
    assert res.spec.max_ms == pytest.approx(1.3)
    assert any("tighter than the spec's Ms <= 1.6" in n for n in res.notes)
    assert res.figures["ms"] <= 1.3 * (1 + 1e-6)
    assert modulus_margin(kept, frozen_points(m, ctrl.u0, ctrl.y0)) <= 1.3 * (1 + 1e-3)
    _, nom = tune(str(path), Spec(criterion="iae", max_ms=1.6, robust="nominal"), scenario=scen, max_iter=1,
                  popsize=4, raise_infeasible=False)
    assert nom.spec.max_ms == pytest.approx(1.6)
    assert not any("tighter than the spec" in n for n in nom.notes)
    # a design without a target, or a looser one: the spec's margin
    loose, _, _ = _ctrl(m, 2.0)
    _, lres = tune(str(save_controller(loose, tmp_path / "c20.toml")), Spec(criterion="iae", max_ms=1.6),
                   scenario=scen, max_iter=1, popsize=4,
                   raise_infeasible=False)
    assert lres.spec.max_ms == pytest.approx(1.6)
    # a held weight (no R_schedule: one gain for the range) keeps its target too, through the file
    held = SDPPIDPlus(m, LQ(frozen={"y": ctrl.y0}, R=2.0, scheduled=False, max_ms=1.3), u_min=0.0, u_max=20.0,
                      u0=ctrl.u0, y0=ctrl.y0)
    hpath = save_controller(held, tmp_path / "held.toml")
    assert "max_ms = 1.3" in hpath.read_text() and load_controller(hpath).design.max_ms == 1.3
    _, hres = tune(str(hpath), Spec(criterion="iae", max_ms=1.6), scenario=scen, max_iter=1, popsize=4,
                   raise_infeasible=False)
    assert hres.spec.max_ms == pytest.approx(1.3)


def test_design_says_when_the_margin_leaves_the_loop_idle_at_most_points() -> None:
    """The rule of the note (cli/run.py ``_margin_idle``) on schedules like the measured ones: the
    held gain of two pH records (binds at one point, Ms 1.00-1.01 elsewhere) is named; a schedule
    meeting the target everywhere, or one whose other loops act (Ms 1.1), is not."""
    from types import SimpleNamespace

    from pidplus.cli.run import _margin_idle

    def sched(ms: list[float], R: list[float]) -> SimpleNamespace:
        return SimpleNamespace(knots=np.linspace(4.3, 9.7, len(ms)), ms=np.array(ms), R=np.array(R),
                               met=np.ones(len(ms), bool), signal=None)

    held = _margin_idle(sched([1.01, 1.0, 1.0, 1.3, 1.0], [7.6e4] * 5), 1.3)
    assert held is not None and "4 of 5" in held and "binds at y=8.35" in held and "R = 7.6e+04" in held
    assert _margin_idle(sched([1.3] * 5, [1.0, 2.0, 3.0, 4.0, 5.0]), 1.3) is None
    assert _margin_idle(sched([1.1, 1.1, 1.3, 1.1, 1.09], [7.0] * 5), 1.3) is None
    scheduled = _margin_idle(sched([1.005, 1.01, 1.3, 1.0], [9.0, 3.0, 1.0, 40.0]), 1.3)
    assert scheduled is not None and "one weight" not in scheduled
