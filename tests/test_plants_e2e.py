"""The user path on the first-principles plants, run on the plants (issue 26; slow).

``bench/e2e_plants.py`` holds the path (experiment, ``identify``, ``design``, tuning, the plant
scenario, the PI tuned on the plant); docs/evaluation.md records its figures.  These tests run the
design part on each plant and check what the docs claim of it; the full comparison with tuning
(several minutes per plant on this machine) runs with ``-m slow``.
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

_BENCH = Path(__file__).resolve().parents[1] / "bench" / "e2e_plants.py"


def _bench():
    spec = importlib.util.spec_from_file_location("e2e_plants", _BENCH)
    mod = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
@pytest.mark.parametrize("name", ["tank", "hx", "ph"])
def test_user_path_on_the_plant(name, tmp_path):
    e2e = _bench()
    res = e2e.user_path(name, tmp_path)
    pi = res["pi"]
    for who in ("design", "nominal", "tuned"):
        f = res[who]
        assert f["diverged"] == 0.0, who  # every pidplus controller holds the plant
        assert math.isfinite(f["iae"])
    assert math.isfinite(res["tuned_ms"]) and res["tuned_ms"] <= 1.6 + 1e-9  # the margin it states
    assert math.isfinite(pi["iae"])
    if name != "ph":  # the SDP route: design on the local model, in deviation variables
        assert res["identified"] == "SDP" and res["law"] == "velocity"
        assert "not the local dynamics" in res["design_note"]
    assert res["design"]["iae"] <= 1.3 * pi["iae"]  # the default design holds on every plant
    # the tuned controller of the default user path (no robust option: robust="auto", which for a
    # controller file is the worst over the model's range) is never worse on the plant than the
    # untuned design by > 10 %
    assert (res["tuned_spec"].robust, res["tuned_spec"].plants) == ("worst", "range")
    assert res["tuned"]["iae"] <= 1.10 * res["design"]["iae"]
    # the figures of docs/evaluation.md (seeded, deterministic): within 2 % of the recorded ones
    rec = RECORDED[name]
    for who, iae in rec.items():
        assert res[who]["iae"] == pytest.approx(iae, rel=0.02), (who, res[who]["iae"])
    _check_margins_on_the_plant(e2e, name, res)


def _pi_ms_scipy(K, Ti, dt, points):
    from pi_margin_ref import pi_ms_scipy

    return pi_ms_scipy(K, Ti, dt, points)


def _check_margins_on_the_plant(e2e, name, res):
    """The "Ms on the plant" columns (issue 26, night) against recomputation, and the PI whose Ms is
    judged on the plant: it meets Ms <= 1.6 on the plant's own linearisations (the dense grid it was
    tuned on), which the PI judged on the identified model does not on pH."""
    from pidplus.evaluation._plant_margins import ms_on_plant

    pts, dense = e2e.margin_points(name), e2e.margin_points(name, e2e.MARGIN_LEVELS)
    assert [p[1] for p in pts] == res["ms_plant_levels"]
    for who, c in res["_controllers"].items():  # fresh linearisations, the same figure
        assert ms_on_plant(c, pts) == res[f"{who}_ms_plant"], who
        assert ms_on_plant(c, dense) == res[f"{who}_ms_plant_dense"], who
        assert res[f"{who}_ms_plant_dense"] >= res[f"{who}_ms_plant"] * (1 - 1e-6), who  # a superset
    dt = e2e.PLANTS[name]["make"]().dt
    for who in ("pi", "pi_plant"):  # the PIs by an independent route (scipy)
        K, Ti = res[f"{who}_params"]["K"], res[f"{who}_params"]["Ti"]
        for grid, key in ((pts, f"{who}_ms_plant"), (dense, f"{who}_ms_plant_dense")):
            want = _pi_ms_scipy(K, Ti, dt, grid)
            assert res[key] == (pytest.approx(want, rel=1e-8) if math.isfinite(want) else math.inf), key
    assert res["pi_plant_feasible"] and res["pi_plant_ms"] <= 1.6 + 1e-9
    assert res["pi_plant_ms"] == pytest.approx(res["pi_plant_ms_plant_dense"], rel=1e-12)
    assert res["pi_plant"]["diverged"] == 0.0
    for who, ms in MS_PLANT[name].items():  # the recorded figures (docs/evaluation.md, night)
        got = res[f"{who}_ms_plant"]
        assert (math.isinf(got) if math.isinf(ms) else got == pytest.approx(ms, rel=0.02)), (who, got)
    assert res["pi_plant"]["iae"] == pytest.approx(PI_PLANT_IAE[name], rel=0.02)


#: IAE on the plant of docs/evaluation.md ("End to end on first-principles plants"; "tuned" = the
#: default tune, robust="auto", re-measured in wave 2: the same figures as the explicit robust score)
RECORDED: dict[str, dict[str, float]] = {
    "tank": {"design": 468.9, "nominal": 432.6, "tuned": 432.5, "pi": 431.5},
    "hx": {"design": 742.3, "nominal": 758.1, "tuned": 758.3, "pi": 756.7},
    # after issue-26a (identify resolves the pH SDP: rbf8 SDPs; design on its tangent model at pH 7.1);
    # before it, with the linear model: 206.0, 1 844, 224.5, 160.6 (docs/evaluation.md)
    "ph": {"design": 244.5, "nominal": 167.6, "tuned": 218.0, "pi": 260.2},
}
#: the PI tuned on the pH plant with its Ms judged on the linear model (K 4.06, Ti 31.9 s: ``PI_PLANT``
#: of the bench), the reference of the pH bounds below
PH_PLANT_PI = 160.6
#: Ms on the plant (the scenario's setpoints and 5 points across its range) of docs/evaluation.md,
#: "Margins judged on the plant (issue 26, night)", and the IAE of the PI whose Ms is judged there
MS_PLANT: dict[str, dict[str, float]] = {
    # after issue-26a; with the linear model: 3.251, 3.247, inf, 65.92 (docs/evaluation.md)
    "ph": {"design": 2.084, "tuned": 2.651, "nominal": 12.25, "pi": 1.828, "pi_plant": 1.456},
    "tank": {"design": 1.318, "tuned": 1.569, "nominal": 1.569, "pi": 1.563, "pi_plant": 1.600},
    "hx": {"design": 2.665, "tuned": 1.523, "nominal": 1.523, "pi": 1.499, "pi_plant": 1.598},
}
PI_PLANT_IAE = {"ph": 327.0, "tank": 429.5, "hx": 753.1}

#: the one design command of docs/evaluation.md ("One command on five plants"): the margin target on
#: the model below the spec's 1.6, for the model's error (it held <= 1.6 on every plant's own
#: linearisations), and the model reference at its time-optimal move
ONE_COMMAND = "--max-ms 1.3 --reference-tau 0"
#: the PI tuned on the held-back plants with its Ms judged on the plant (docs/evaluation.md)
HELD_BACK_PI_PLANT = {"tank2": 3139.0, "cstr": 755.2}


@pytest.mark.slow  # ~6 min (tank2), ~3 min (cstr) on this machine: structure search, tune, two PI searches
@pytest.mark.parametrize("name", ["tank2", "cstr"])
def test_held_back_plants_user_path_holds_on_the_plant(name, tmp_path):
    """The plants held back from the path's options (docs/evaluation.md: the coupled tanks from the
    structure search and the reference, the exothermic CSTR from the one command): with the SDP
    structure search and the one command, the loop holds Ms <= 1.6 on the plant's own
    linearisations, beats both PIs tuned on the plant, and ``tune`` is not worse on the plant by
    more than 10 %."""
    e2e = _bench()
    res = e2e.user_path(name, tmp_path, design_args=ONE_COMMAND)
    ctrl = res["_controllers"]["design"]
    assert res["identified"] == "SDP" and ctrl.model.n == 2
    assert res["design"]["diverged"] == 0.0 and res["tuned"]["diverged"] == 0.0
    assert res["design"]["iae"] <= res["pi"]["iae"] and res["design"]["iae"] <= res["pi_plant"]["iae"]
    assert res["pi_plant"]["iae"] == pytest.approx(HELD_BACK_PI_PLANT[name], rel=0.02)
    assert res["tuned"]["iae"] <= 1.10 * res["design"]["iae"]
    assert res["design_ms_plant_dense"] <= 1.6  # the spec's margin, on the plant
    assert res["tuned_ms"] <= 1.6 + 1e-9


@pytest.mark.slow  # ~2 min: three identifications, one design each, run on the plants
def test_one_command_holds_the_margin_on_the_three_plants_and_beats_the_plant_tuned_pi():
    """The one command on the tank, the heat exchanger and pH (docs/evaluation.md): IAE on the plant
    at most the PI holding its margin on the plant, Ms <= 1.6 on the plant's own linearisations; on
    pH 0.691x, the 0.7x the issue asks, with the reference trusting the model within its data
    (Eq. R5; 0.891x before it) and the held gain judged at the record's levels (0.697x before:
    recorded, so a change shows)."""
    import tempfile

    e2e = _bench()
    got = {}
    for name in ("tank", "hx", "ph"):
        with tempfile.TemporaryDirectory() as tmp:
            row = e2e.design_variants(name, Path(tmp), [ONE_COMMAND])["rows"][0]
        assert row["ms_plant_dense"] <= 1.6, name
        assert row["iae"] <= PI_PLANT_IAE[name], name
        got[name] = row["iae"]
    assert got["ph"] / PI_PLANT_IAE["ph"] <= 0.70
    assert got["ph"] / PI_PLANT_IAE["ph"] == pytest.approx(0.6905, abs=0.005)


#: pH records the one command was not chosen on (docs/evaluation.md, "The margin of a held gain judged
#: at the record's levels"): levels, noise seed, the IAE on the plant recorded with the levels rule
OTHER_PH_RECORDS = {
    7: ([15.2, 12.0, 10.5, 13.8, 16.0, 17.0, 18.5, 16.4, 14.2, 11.8, 15.2], 7, 329.9),
    11: ([14.8, 12.2, 11.0, 13.0, 15.9, 16.8, 17.5, 16.3, 14.0, 12.5, 14.8], 11, 392.9),
    4: ([15.6, 12.5, 11.2, 13.6, 16.2, 17.1, 17.8, 16.6, 14.1, 11.9, 15.6], 26, 356.7),
}


@pytest.mark.slow  # ~5 min: three structure searches, one design each, run on the plant
def test_the_one_command_on_ph_records_it_was_not_chosen_on():
    """Three other pH records (the structure search keeps {1, 2, 1}, {2, 1, 2}, {2, 1, 1} there): with
    the held gain judged at the record's levels and the held-input reference (R6) the loop acts
    (2.9x, 2.5x, 1.44x the plant-tuned PI before, the loop idle) and holds Ms <= 1.6 on the plant;
    within 1.25x of the PI holding its margin on the plant, not the 0.7x of the bench's record."""
    import tempfile

    e2e = _bench()
    for rec, (levels, seed, iae) in OTHER_PH_RECORDS.items():
        with tempfile.TemporaryDirectory() as tmp:
            row = e2e.design_variants("ph", Path(tmp), [ONE_COMMAND], levels=levels, seed=seed)["rows"][0]
        assert row["ms_plant_dense"] <= 1.6, rec
        assert row["iae"] <= 1.25 * PI_PLANT_IAE["ph"], rec
        assert row["iae"] == pytest.approx(iae, rel=0.02), rec
        assert not any("barely acts" in ln for ln in row["margin_lines"]), rec


@pytest.mark.slow  # ~1 min on a loaded machine
def test_the_ph_demonstrators_model_tuned_by_default_is_not_worse_on_the_plant():
    """The pH demonstrator's SDP model (``ph_model.toml``) designed and tuned with the defaults: the
    robust set over its range (gains 0.48-2.9x the design point's) let a tuned design win on its worst
    plant while losing on the others (and by 11 % on the pH plant); ``tune`` keeps the untuned design
    then (docs/evaluation.md), so the default path is within 10 % of it on the plant."""
    import tempfile

    e2e = _bench()
    with tempfile.TemporaryDirectory() as tmp:
        res = e2e.ph_demonstrator_model(Path(tmp))
    assert res["tuned"]["iae"] <= 1.10 * res["design"]["iae"]
    assert any("kept the untuned design" in n for n in res["tuned_notes"])
    assert res["tuned"]["iae"] == pytest.approx(231.8, rel=0.02)
    assert res["nominal"]["iae"] == pytest.approx(165.6, rel=0.02)  # the explicit nominal score: 0.71x


#: IAE on the plant of the pH plant's own schedule tuned on the plant (docs/evaluation.md)
ORACLE_IAE = 186.4


def test_time_optimal_bound_on_the_ph_plant_and_its_premise():
    """The lower bound of any time-invariant controller's IAE on the pH scenario (docs/evaluation.md):
    89.5, i.e. 0.56x the plant-tuned PI's 160.6, so 0.7x is not excluded by the actuator alone; the
    bound rests on the plant's monotonicity in its input, checked against random admissible inputs."""
    e2e = _bench()
    b = e2e.time_optimal_bound("ph")
    # the first sample of a move is out of any controller's reach: |step| * dt at least
    assert b["move 7 -> 8.5"] >= 1.5 * 15.0 - 1e-9 and b["move 6 -> 7"] >= 1.0 * 15.0 - 1e-9
    assert b["total"] == pytest.approx(89.50, rel=1e-3)
    assert b["total"] < 0.7 * PH_PLANT_PI
    assert e2e.monotone_check("ph", n=100, horizon=8) <= 1e-9


def test_the_plant_tuned_pi_is_not_robust_on_the_plants_own_local_dynamics():
    """Why the 0.7x target compares with a loop that has no margin: the PI tuned on the plant (the
    recorded K = 4.06, Ti = 31.9 s) on the plant's own first-order local dynamics has Ms 1.27 at pH 7,
    is unstable at pH 8.0-8.35 and has Ms > 10 at its setpoint 8.5 (python-control's route to Ms in
    tests/test_margins.py checks the functions used)."""
    from pidplus.control import loop_tf, sensitivity_peak, stable_tf

    e2e = _bench()
    m = e2e.oracle_ph_model()
    pp = np.polynomial.polynomial
    K, Ti, dt = 4.060766658729409, 31.937193406158926, 15.0
    dd = np.array([dt, 0.0])  # the PID's backward-Euler PI over (1 - z^-1) dt
    den = pp.polymul([1.0, -1.0], dd)
    num = pp.polyadd(K * den, K / Ti * dt * dd)

    def ms(y):
        a, b = (np.asarray(v, float) for v in m.frozen(y=y))
        return sensitivity_peak(loop_tf(a, b, num, den)) if stable_tf(a, b, num, den) else math.inf

    assert ms(7.0) < 1.4 and ms(6.0) < 1.4
    assert ms(8.0) == math.inf and ms(8.35) == math.inf and ms(8.5) > 10.0


@pytest.mark.slow  # ~5 min on a loaded machine: a tune on the ODE plant itself
def test_the_plants_own_schedule_tuned_on_the_plant_stays_above_0_7x_the_pi():
    """The LQ route with a perfect schedule (issue 26 item 2): the scheduled SDP-PID+ whose model is the
    pH plant's own local gain and residence time (not identified), its LQ weights tuned on the plant
    itself by the same optimiser with no margin, does not reach 0.7x the PI tuned on the plant (the
    structure does, with gains searched directly: test_a_scheduled_pi_plus_law_reaches_0_7x...)."""
    e2e = _bench()
    m = e2e.oracle_ph_model()
    p = e2e.PHCSTR()
    for y in (6.0, 7.0, 8.5):  # the schedule is the plant's: frozen gain = slope of the titration curve
        a, b = m.frozen(y=y)
        u = p.steady_input(y)
        slope = (float(p.steady_output(u + 1e-3)) - float(p.steady_output(u - 1e-3))) / 2e-3
        assert float(b[0]) / (1.0 + float(a[0])) == pytest.approx(slope, rel=0.05)
    row = e2e.oracle_row()
    assert row["tuned"]["diverged"] == 0.0
    assert row["tuned"]["iae"] > 0.7 * PH_PLANT_PI
    assert row["tuned"]["iae"] == pytest.approx(ORACLE_IAE, rel=0.02)


def test_plant_scenarios_start_at_the_plants_steady_state():
    e2e = _bench()
    for name in ("tank", "hx", "ph"):
        d = e2e.plant_scenario(name)
        assert float(d.plant.steady_output(d.u0)) == pytest.approx(d.y0, abs=1e-6)
        assert d.u_min < d.u0 < d.u_max
        assert np.unique(d.r).size == 3  # steps across the range and back


#: the best scheduled PI found by CMA-ES directly on the pH plant (``bench/e2e_plants.py``
#: ``scheduled_pi_search``: 5 knots, 330 generations, then 11 knots, 650 generations; docs/evaluation.md)
SCHEDULED_PI = {"K": [374.3551457557907, 5.528986480856714, 1.7572344853788453, 4.024688177899948,
                      42.192630975508, 0.8224795424981066, 0.6940585877949143, 0.5381567342407487,
                      0.4162134609493073, 2.2232715023918126, 12.975926173771512],
                "Ti": [28.49957145624218, 48.45951654210911, 60.04067462081868, 59.75201268332814,
                       19.12443108929095, 18.859383500302165, 76.74188198480803, 43.01176526098737,
                       23.846032675600558, 9.823125932927562, 23.68930713044015],
                "knots": (5.5, 6.0, 6.5, 7.0, 7.25, 7.5, 7.75, 8.0, 8.25, 8.5, 9.0), "iae": 110.90}


def test_the_scheduled_pi_law_with_fixed_gains_is_the_plant_tuned_pi():
    """The velocity-form scheduled PI of the bound (bench ``ScheduledPI``) with one gain pair at every
    knot is the PI tuned on the plant: its IAE on the pH scenario equals that of the baseline ``PID``
    class (back-calculation anti-windup, an independent implementation) with the same K, Ti."""
    from pidplus.evaluation._tune import spec_metrics
    from pidplus.evaluation.baselines import PID
    from pidplus.sim import simulate

    e2e = _bench()
    K, Ti = e2e.PI_PLANT
    n = len(e2e.PI_KNOTS)
    iae = float(e2e.scheduled_pi_iae(np.full((1, n), K), np.full((1, n), Ti))[0])
    d = e2e.plant_scenario("ph")
    pid = PID(K, K / Ti, 0.0, d.dt, u_min=d.u_min, u_max=d.u_max, beta=1.0, anti_windup="backcalc",
              tt=d.dt / 100, u0=d.u0)
    run = simulate(d.plant, pid, d.r, y0=d.y0, u0=d.u0)
    ref = float(spec_metrics(run.t, run.r, run.y, run.u)["iae"][0])
    assert iae == pytest.approx(ref, rel=5e-3)
    assert iae == pytest.approx(PH_PLANT_PI, rel=2e-3)


def test_a_scheduled_pi_plus_law_reaches_0_7x_the_plant_tuned_pi():
    """What scheduling can buy on the pH plant (issue 26, "<= 0.7x the PI"): the best scheduled PI
    (the PI+ velocity law of a first-order SDP-PID+, gains piecewise linear in pH at 11 knots) found
    by CMA-ES on the plant itself is 0.69x the plant-tuned PI: the SDP-PID+ structure can reach the
    target on this scenario (no design route from an identified model does yet)."""
    e2e = _bench()
    K, Ti = np.array([SCHEDULED_PI["K"]]), np.array([SCHEDULED_PI["Ti"]])
    iae = float(e2e.scheduled_pi_iae(K, Ti, knots=SCHEDULED_PI["knots"])[0])
    assert iae == pytest.approx(SCHEDULED_PI["iae"], rel=1e-3)
    assert iae <= 0.7 * PH_PLANT_PI
    assert e2e.time_optimal_bound("ph")["total"] < iae  # above the bound of any time-invariant controller


def test_the_scheduled_pi_is_the_pi_plus_velocity_law_of_sdp_pid_plus():
    """The premise of the scheduled-PI search: with one gain pair, ``ScheduledPI`` is the SDP-PID+ of
    a first-order model in the PI+ form with the velocity law (state ``[z, e]``, ``u = -k x`` in
    increments, unity structure): K = -k_e, Ti = K dt / (-k_z); the same u at every sample for random
    setpoints and measurements, saturation included."""
    from pidplus import LQ, SDPModel, SDPPIDPlus

    e2e = _bench()
    m = SDPModel(a=[-0.88], b=[0.0736], offset=-0.25, dt=15.0, bounds={"y": (4.6, 9.6), "u": (10.8, 18.0)})
    u0, y0 = m.steady_state(y=7.0)
    c = SDPPIDPlus(m, LQ(), form="pi+", law="velocity", u_min=4.0, u_max=40.0, u0=u0, y0=y0)
    assert tuple(c.schedule.states) == ("z", "e") and c.structure == "unity"
    kz, ke = -np.asarray(c.k, float)
    n = len(e2e.PI_KNOTS)
    s = e2e.ScheduledPI(np.full((1, n), ke), np.full((1, n), ke * 15.0 / kz), 15.0, (4.0, 40.0), u0)
    c.reset(u0=u0, y0=y0)
    rng = np.random.default_rng(0)
    r, sat = 7.0, 0
    for k in range(300):
        if k % 30 == 0:
            r = float(rng.uniform(5.0, 9.0))
        y = float(rng.uniform(4.0, 10.0))
        a, b = float(c.step(r, y)), float(s.step(r, y)[0])
        assert a == pytest.approx(b, rel=1e-9, abs=1e-9), k
        sat += a in (4.0, 40.0)
    assert sat > 10  # the limits were hit
