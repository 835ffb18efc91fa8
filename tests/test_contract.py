"""The controller's output contract (issue 13): every output finite and inside the limits, rate
limited in automatic mode, states never non-finite, manual always wins, tracking of the applied
input, plausibility checks, copies, and the design-side guards.  Each item's reproduction from
the issue is turned into an assertion."""

from __future__ import annotations

import copy
import math
import pickle
import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pidplus import LQ, DesignError, Poles, SDPModel, SDPPIDPlus, plants
from pidplus.control import GainSchedule
from pidplus.runtime import GainPlan

REELING = plants.reeling_machine
BITUMEN = plants.bitumen_tank


def _contract(u, lo, hi):
    assert math.isfinite(u) and lo <= u <= hi, (u, lo, hi)


def _states_finite(c):
    assert np.all(np.isfinite(c.x)) and np.all(np.isfinite(c.k)) and np.all(np.isfinite(c.u_history))


# -- item 1: extreme finite readings -------------------------------------------------------------
@pytest.mark.parametrize("bad", [[1.7e308] * 3, [1e308, -1e308], [-1e308, 1e308, 1.7e308]])
@pytest.mark.parametrize("where", ["y", "r"])
def test_extreme_readings_never_poison_the_controller(bad, where):
    ref, c = REELING().controller(), REELING().controller()
    out_ref, out = [], []
    for _ in range(50):
        out_ref.append(ref.step(600.0, 500.0))
        out.append(c.step(600.0, 500.0))
    for v in bad:
        u = c.step(600.0, v) if where == "y" else c.step(v, 500.0)
        _contract(u, 0.0, 10.0)
        assert u == out[-1]  # held
        _states_finite(c)
    assert c.n_nonfinite == len(bad)
    for y in np.linspace(500.0, 620.0, 30):  # normal readings: exactly as if the faults never came
        out_ref.append(ref.step(600.0, float(y)))
        out.append(c.step(600.0, float(y)))
    assert out == out_ref


def test_a_state_that_would_overflow_is_rejected_before_commit():
    # no limits: u_raw itself would overflow for a reading inside SIGNAL_MAX with a huge gain product
    model = SDPModel(a=[-0.9], b=[0.1], delay=1)
    c = SDPPIDPlus(model, LQ(Q=1.0, R=1.0))
    u0 = c.step(1.0, 0.5)
    c._z = 1.7e308  # a state at the edge (as after a long unbounded integration)
    u = c.step(1.0, -1e149)
    assert math.isfinite(u) and u == u0 and c.n_nonfinite == 1
    _states_finite(c)


# -- item 2: starting point validated ------------------------------------------------------------
def test_nonfinite_parameter_at_the_starting_point_is_refused_naming_it():
    model = SDPModel(
        a=["0.0675*u[k-3] - 0.0564*u[k-2] + 0.2836 + 0.001*log(y[k-1])"], b=[192.0957], delay=3, dt=0.5
    )
    design = LQ(Q=np.eye(5), R=1.0, frozen={"u": 0.0, "y": 200.0})
    with pytest.raises(DesignError, match=r"parameter a1 .* -inf at the starting point \(y0 = 0.0"):
        SDPPIDPlus(model, design)
    c = SDPPIDPlus(model, design, y0=200.0)
    assert np.all(np.isfinite(c.k))
    with pytest.raises(DesignError, match="a1"):
        c.reset(y0=0.0)
    assert c.y0 == 200.0  # a refused reset changes nothing
    _contract(c.step(200.0, 199.0), -math.inf, math.inf)


@pytest.mark.parametrize(
    "make,match",
    [
        (lambda: REELING().controller(u0=float("nan")), "u0 = nan"),
        (lambda: BITUMEN().controller(y0=1e200), "y0 = 1e\\+200"),
        (lambda: REELING().controller(y0=float("inf")), "y0 = inf"),
        (lambda: REELING().controller(u0=20.0), r"u0 = 20.0 is outside the actuator limits \[0.0, 10.0\]"),
    ],
)
def test_bad_operating_points_raise_one_line_errors(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_default_u0_is_clipped_into_the_limits():
    model = SDPModel(a=[-0.9], b=[0.1], delay=1)
    c = SDPPIDPlus(model, LQ(), u_min=1.0, u_max=5.0)
    assert c.u0 == 1.0
    _contract(c.step(0.0, math.nan), 1.0, 5.0)


# -- item 3: manual wins ------------------------------------------------------------------------
@pytest.mark.parametrize("policy", ["hold", "raise"])
def test_manual_applies_whatever_the_measurement(policy):
    c = REELING().controller(on_nonfinite=policy)
    for _ in range(10):
        c.step(600.0, 300.0)
    c.set_manual(7.0)
    for y in (math.nan, math.inf, 1.7e308, -1e308, 300.0, math.nan):
        assert c.step(600.0, y) == 7.0
    _states_finite(c)


def test_manual_changes_obey_the_rate_limit_unless_bypassed():
    c = REELING().controller(du_max=0.2)
    for _ in range(5):
        c.step(600.0, 300.0)
    u_prev = c.u_history[0]
    c.set_manual(9.0)
    seq = [c.step(600.0, math.nan if i % 3 else 300.0) for i in range(60)]
    d = np.diff([u_prev, *seq])
    assert np.all(np.abs(d) <= 0.2 + 1e-12) and seq[-1] == 9.0
    c.set_manual(1.0, bypass_rate=True)
    assert c.step(600.0, 300.0) == 1.0  # the operator's explicit jump


def test_return_to_auto_is_bumpless_after_manual_with_a_failed_sensor():
    demo = BITUMEN()
    c = demo.controller(du_max=5.0)
    y, u = demo.y0, demo.u0
    plant, T = demo.plant, 200
    Y, U = [y] * 5, [u] * 5
    out = []
    for k in range(T):
        y = float(plant.output([math.nan, *Y[::-1]], [math.nan, *U[::-1]]))  # Y[i] = y_(k-i)
        Y.append(y)
        meas = math.nan if 40 <= k < 60 else y  # the sensor fails; the operator goes manual
        if k == 40:
            c.set_manual(u)
        if k == 80:
            c.set_auto()
        u = c.step(140.0, meas)
        U.append(u)
        out.append(u)
    assert out[40:80] == [out[39]] * 40  # manual holds the operator's value (the last auto output)
    assert abs(out[80] - out[79]) < 0.5  # bumpless: no jump on return (du_max is 5)


# -- item 4: limits never bypassed ---------------------------------------------------------------
def test_manual_jump_is_rate_limited_and_limits_always_win():
    c = REELING().controller(du_max=0.2)
    c.set_manual(9.0)
    assert c.step(600.0, 0.0) == pytest.approx(0.2)
    c.set_limits(u_max=5.0)
    c.set_manual(50.0)  # clipped into the limits
    assert c.manual_u == 5.0
    c.set_auto()
    c.set_limits(u_min=0.0, u_max=0.1)  # the last output 0.2 is outside: limits win over the rate
    assert c.step(600.0, 0.0) == 0.1


# -- item 8: plausibility ------------------------------------------------------------------------
def test_a_single_temperature_glitch_does_not_slam_the_valve():
    demo = BITUMEN()
    T = 120

    def run(glitch=True, **kw):
        c = demo.controller(**kw)
        Y, U = [demo.y0] * 4, [demo.u0] * 4
        us = []
        for k in range(T):
            y = float(demo.plant.output([math.nan, *Y[::-1]], [math.nan, *U[::-1]]))
            Y.append(y)
            us.append(c.step(150.0, 1000.0 if glitch and k == 30 else y))
            U.append(us[-1])
        return np.array(us), c

    def at_limit(u):
        return int(np.sum((u[28:80] <= 0.0) | (u[28:80] >= 100.0)))

    u_clean, _ = run(glitch=False)
    u_plain, _ = run()
    assert at_limit(u_plain) >= at_limit(u_clean) + 3  # today the glitch slams the valve
    for kw in ({"y_range": (0.0, 300.0)}, {"dy_max": 5.0}):
        u, c = run(**kw)
        assert c.n_implausible == 1 and c.n_nonfinite == 0
        assert u[30] == u[29]  # held, like a non-finite reading
        assert at_limit(u) <= at_limit(u_clean) + 1
        assert np.max(np.abs(u - u_clean)) < 5.0  # one held sample: a small deviation only


def test_dy_max_accepts_a_real_step_after_step_over_dy_samples():
    c = REELING().controller(dy_max=100.0)
    c.step(600.0, 500.0)
    outs = [c.step(600.0, 800.0) for _ in range(4)]  # a real 300 rpm jump
    assert c.n_implausible == 2  # rejected at j = 1, 2; accepted at j = 3 (3 x 100 >= 300)
    assert outs[0] == outs[1]


def test_reeling_spike_no_longer_gives_samples_at_a_limit():
    demo = REELING()
    c = demo.controller(y_range=(-100.0, 2000.0))
    us = []
    for k in range(60):
        us.append(c.step(600.0, 1e9 if k == 30 else 590.0))
    assert us[30] == us[29] and c.n_implausible == 1
    assert not any(u in (0.0, 10.0) for u in us[30:45])


# -- item 9: copies --------------------------------------------------------------------------------
DESIGNS = [
    ("fixed", LQ(Q=np.eye(5), R=1.0, frozen={"u": 0.0}, scheduled=False)),
    ("affine", LQ(Q=np.eye(5), R=1.0, frozen={"u": 0.0})),
    ("riccati", LQ(Q=np.eye(5), R=1.0, frozen={"u": 0.0}, per_sample=True)),
    ("place", Poles([0.6, 0.5, 0.4, 0.3, 0.2])),
    ("fixed", Poles([0.6, 0.5, 0.4, 0.3, 0.2], frozen={"u": 0.0})),
]


@pytest.mark.parametrize("kind,design", DESIGNS)
def test_copy_deepcopy_and_pickle_are_independent_with_identical_futures(kind, design):
    demo = REELING()
    c = SDPPIDPlus(demo.model, design, u_min=0.0, u_max=10.0, du_max=2.0)
    assert c.schedule.kind == kind
    rng = np.random.default_rng(3)
    for y in rng.uniform(0, 800, 20):
        c.step(600.0, float(y))
    twins = [copy.copy(c), copy.deepcopy(c), pickle.loads(pickle.dumps(c))]
    ys = rng.uniform(0, 800, 30).tolist()
    for t in twins:  # stepping a copy leaves the original untouched
        [t.step(700.0, 1.0) for _ in range(5)]
    twins = [copy.copy(c), copy.deepcopy(c), pickle.loads(pickle.dumps(c))]
    ref = [c.step(600.0, y) for y in ys]
    for t in twins:
        assert [t.step(600.0, y) for y in ys] == ref


def test_batch_copies_are_independent():
    b = REELING().controller(du_max=1.0).batch(4)
    rng = np.random.default_rng(1)
    for _ in range(10):
        b.step(600.0, rng.uniform(0, 800, 4))
    twins = [copy.copy(b), copy.deepcopy(b), pickle.loads(pickle.dumps(b))]
    for t in twins:
        t.step(0.0, np.full(4, 900.0))
    twins = [copy.copy(b), copy.deepcopy(b), pickle.loads(pickle.dumps(b))]
    ys = rng.uniform(0, 800, (20, 4))
    ref = np.array([b.step(600.0, y) for y in ys])
    for t in twins:
        np.testing.assert_array_equal(np.array([t.step(600.0, y) for y in ys]), ref)


# -- item 10: near-zero b -----------------------------------------------------------------------
@pytest.mark.parametrize("b", [[1e-300], [1e-300, 5e-301], [1e-13]])
@pytest.mark.parametrize("design", [LQ(), "poles"])
def test_vanishing_numerator_is_refused_at_design(b, design):
    model = SDPModel(a=[-0.9], b=b, delay=1)
    if design == "poles":
        design = Poles([0.5] * (2 + len(b)))
    with pytest.raises(DesignError, match="k_max|not controllable|vanish"):
        SDPPIDPlus(model, design)


def test_numerator_vanishing_relative_to_the_design_point_holds_the_gains():
    # m = 1: b_2 = 1e-12 + 1e-3 y[k-1]; designed at y = 100 (b = 0.1); at y = 0 it is 1e-12
    model = SDPModel(a=[-0.5], b=["1e-12 + 1e-3*y[k-1]"], delay=2)
    c = SDPPIDPlus(model, LQ(Q=1.0, R=1.0, frozen={"y": 100.0}), u_min=-10, u_max=10, y0=100.0)
    c.step(100.0, 90.0)
    k = c.k
    u = c.step(100.0, 0.0)
    assert c.n_uncontrollable == 1 and np.array_equal(c.k, k) and abs(u) <= 10
    assert np.max(np.abs(c.k)) < 1e6


def test_gain_bound_is_refused_like_lost_controllability():
    model = SDPModel(a=[-0.5], b=["0.1 + 1e-3*y[k-1]"], delay=2)
    c = SDPPIDPlus(model, Poles([0.5, 0.4, 0.3, 0.2]), k_max=100.0, y0=0.0)
    c.step(1.0, 0.0)
    k = c.k
    c.step(1.0, -99.999)  # b -> 1e-4: the placed gains exceed k_max
    assert c.n_uncontrollable == 1 and np.array_equal(c.k, k)


# -- item 11: tracking the applied input --------------------------------------------------------
def _reeling_with_weak_actuator(track: bool, cap: float = 4.0, release: int = 120, T: int = 260):
    demo = REELING()
    c = demo.controller()
    Y, Ua = [0.0] * 4, [0.0] * 4  # plant histories (applied inputs)
    ys, u_app = [], 0.0
    for k in range(T):
        y = float(demo.plant.output([math.nan, *Y[::-1]], [math.nan, *Ua[::-1]]))
        Y.append(y)
        ys.append(y)
        u = c.step(600.0, y, u_applied=u_app if track else None)
        u_app = min(u, cap) if k < release else u  # the actuator tops out below u_max, then recovers
        Ua.append(u_app)
    return np.array(ys), c


def test_tracking_removes_the_windup_of_an_actuator_saturating_below_u_max():
    y_free, _ = _reeling_with_weak_actuator(False)
    y_track, c = _reeling_with_weak_actuator(True)
    assert y_free[:120].max() < 600.0 and y_track[:120].max() < 600.0  # 4 V cannot reach 600 rpm
    over_free = y_free[120:].max() - 600.0
    over_track = y_track[120:].max() - 600.0
    assert over_free > 150.0  # the wound-up controller jumps to u_max on release
    assert over_track < 0.1 * over_free
    assert c.n_nonfinite == 0


def test_tracking_back_calculates_the_integral_to_the_applied_value():
    c = REELING().controller()
    c.step(600.0, 100.0)
    u = c.step(600.0, 120.0, u_applied=3.0)
    assert c.u_history[1] == 3.0  # the history holds what the actuator applied
    assert -np.dot(c.k, c.x) == pytest.approx(u, abs=1e-9)
    c.step(600.0, 130.0, u_applied=math.nan)  # an unusable read-back is ignored and counted
    assert c.n_nonfinite == 1


# -- GainSchedule: design separate from runtime --------------------------------------------------
def test_gain_schedule_is_public_and_gainplan_an_alias():
    assert GainPlan is GainSchedule
    demo = REELING()
    s = GainSchedule(demo.model, demo.design)
    assert s.kind == "affine" and s.states == ("z", "e", "de", "u[k-1]", "u[k-2]")
    th = s.theta([0.3])
    k, P = s.gain(th, None)
    c = demo.controller()
    assert c.schedule.kind == s.kind and P is None and np.all(np.isfinite(k))
    assert "GainSchedule" in repr(s) and "SDPPIDPlus" in repr(c) and "BatchSDPPIDPlus" in repr(c.batch(2))


def _schedule_memory(delay):
    model = SDPModel(a=["0.5 + 0.001*y[k-1]"], b=[1.0], delay=delay)
    tracemalloc.start()
    s = GainSchedule(model, LQ(Q=1.0, R=1.0, frozen={"y": 0.0}))
    kept, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return s, kept, peak


def test_schedule_memory_does_not_grow_with_the_delay_beyond_states_squared():
    s1, kept1, peak1 = _schedule_memory(40)
    s2, kept2, peak2 = _schedule_memory(80)
    N = s2.N
    assert N == 82 and s2.Fv.shape == (1, N, N)  # only the varying parameter's F_p is kept
    # kept: the few N x N matrices of the design (P, Q, F_c, F_1), not (n + nb) x N x N, 4.4 MB here
    assert kept2 < 10 * N * N * 8
    # quadratic in the number of states (doubling N: x4), not cubic (x8); the transient peak is the DARE
    assert peak2 / peak1 < 5.0 and kept2 / kept1 < 5.0


def test_components_add_up_to_the_law():
    c = REELING().controller()
    for y in (100.0, 200.0, 900.0, 1200.0):
        u = c.step(600.0, y)
        comp = c.components
        assert comp["I"] + comp["P"] + comp["D"] + comp["compensator"] == pytest.approx(comp["u_raw"])
        assert comp["u"] == u and comp["back_calculation"] == pytest.approx(u - comp["u_raw"])


# -- the property: random fault sequences, scalar and batch ---------------------------------------
EVENTS = ["ok"] * 6 + ["nan", "inf", "-inf", "big", "huge", "spike", "r_bad", "manual", "manual_bypass",
                       "auto", "limits", "rate", "track"]


def _apply(c, ev, v, demo, lo0, hi0):
    """Apply one fault event to controller ``c``; returns (r, y, u_applied)."""
    span = hi0 - lo0
    r, y, ua = demo.r[-1], None, None
    if ev == "nan":
        y = math.nan
    elif ev == "inf":
        y = math.inf
    elif ev == "-inf":
        y = -math.inf
    elif ev == "big":
        y = 1e308 if v > 0.5 else -1e308
    elif ev == "huge":
        y = 1.7e308
    elif ev == "spike":
        y = 1e9 * (1 if v > 0.5 else -1)
    elif ev == "r_bad":
        r = [math.nan, 1e308, -math.inf][int(v * 2.999)]
    elif ev == "manual":
        c.set_manual(lo0 + v * span)
    elif ev == "manual_bypass":
        c.set_manual(lo0 + v * span, bypass_rate=True)
    elif ev == "auto":
        c.set_auto()
    elif ev == "limits":
        a, b = sorted((lo0 + v * span * 0.5, lo0 + span * (0.5 + v * 0.5)))
        c.set_limits(a, b + 1e-3)
    elif ev == "rate":
        c.set_limits(du_max=None if v < 0.3 else span * v * 0.1)
    elif ev == "track":
        ua = lo0 + v * span if v < 0.9 else math.nan
    return r, y, ua


def _check_scalar(c, u, prev, manual_before, bypass):
    _contract(u, c.u_min, c.u_max)
    _states_finite(c)
    if c.du_max is not None and prev is not None and c.u_min <= prev <= c.u_max and not bypass:
        assert abs(u - prev) <= c.du_max * (1 + 1e-12) + 1e-12


@pytest.mark.parametrize("make", [REELING, BITUMEN], ids=["reeling", "bitumen"])
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_output_contract_under_random_faults(make, data):
    demo = make()
    T = 80
    evs = data.draw(st.lists(st.sampled_from(EVENTS), min_size=T, max_size=T))
    vs = data.draw(st.lists(st.floats(0, 1), min_size=T, max_size=T))
    du0 = data.draw(st.sampled_from([None, 0.5, 3.0]))
    structure = data.draw(st.sampled_from(["unity", "feedback", "forward"]))
    lo0, hi0 = demo.u_min, demo.u_max
    c = demo.controller(du_max=du0, structure=structure)
    b = demo.controller(du_max=du0, structure=structure).batch(3)
    Y, U = [demo.y0] * 5, [demo.u0] * 5
    prev, prev_b = None, None
    for k in range(T):
        y_plant = float(demo.plant.output([math.nan, *Y[::-1]], [math.nan, *U[::-1]]))
        if not math.isfinite(y_plant) or abs(y_plant) > 1e6:
            y_plant = demo.y0
        Y.append(y_plant)
        bypass = evs[k] == "manual_bypass" or (c.manual_u is not None and c._bypass)
        r, y, ua = _apply(c, evs[k], vs[k], demo, lo0, hi0)
        _apply(b, evs[k], vs[k], demo, lo0, hi0)
        y = y_plant if y is None else y
        u = c.step(r, y, u_applied=ua)
        _check_scalar(c, u, prev if ua is None else None, None, bypass)
        yb = np.array([y, y_plant, math.nan if k % 7 == 0 else y])
        ub = b.step(r, yb, u_applied=ua)
        assert np.all(np.isfinite(ub)) and np.all(ub >= b.u_min) and np.all(ub <= b.u_max)
        assert np.all(np.isfinite(b.z)) and np.all(np.isfinite(b.k))
        if b.du_max is not None and prev_b is not None and ua is None and not bypass:
            inside = (prev_b >= b.u_min) & (prev_b <= b.u_max)
            assert np.all(~inside | (np.abs(ub - prev_b) <= b.du_max * (1 + 1e-12) + 1e-12))
        assert ub[0] == pytest.approx(u, rel=1e-9, abs=1e-9)  # the batch runs the same law
        prev, prev_b = u, ub
        U.append(u)


# -- the soak: 10^6 samples with random faults, batch, memory flat ---------------------------------
def test_soak_a_million_faulty_samples_memory_flat():
    demo = REELING()
    runs, T = 1000, 1000
    b = demo.controller(du_max=1.0, y_range=(-50.0, 2000.0)).batch(runs)
    rng = np.random.default_rng(7)
    y = np.zeros(runs)
    faults = np.array([np.nan, np.inf, -np.inf, 1e308, -1e308, 1.7e308, 1e9, -1e9])
    tracemalloc.start()
    mem = []
    for k in range(T):
        meas = y + rng.normal(0, 2.0, runs)
        hit = rng.random(runs) < 0.05
        meas[hit] = rng.choice(faults, hit.sum())
        if k == 300:
            b.set_manual(rng.uniform(0, 10, runs))
        if k == 400:
            b.set_auto()
        u = b.step(600.0, meas)
        assert np.all(np.isfinite(u)) and u.min() >= 0.0 and u.max() <= 10.0
        y = 0.7 * y + 40.0 * u  # a simple first-order stand-in plant
        if k in (100, T - 1):
            mem.append(tracemalloc.get_traced_memory()[0])
    tracemalloc.stop()
    assert np.all(np.isfinite(b.z)) and np.all(np.isfinite(b.k))
    assert b.n_nonfinite.sum() + b.n_implausible.sum() > 0.04 * runs * T
    assert mem[1] - mem[0] < 1_000_000  # flat: no growth with the number of samples


def _batch_loop(d, b, R):
    """The demonstrator's closed loop driven by a BatchSDPPIDPlus directly (not simulate_batch, which
    may route SDP plants to a compiled kernel): plant histories Y[i] = y_(k-i), U[j] = u_(k-j)."""
    L, T = 6, len(d.r)
    Y = np.full((T + L, R), d.y0)
    Up = np.full((T + L, R), d.u0)  # plant input u + d_in
    u = np.empty((T, R))
    for k in range(T):
        i = k + L
        Y[i] = d.plant.output(Y[i : i - L : -1], Up[i : i - L : -1])
        u[k] = b.step(float(d.r[k]), Y[i] + d.d_out[k])
        Up[i] = u[k] + d.d_in[k]
    return Y[L:] + d.d_out[:, None], u


@pytest.mark.parametrize("make", [REELING, BITUMEN], ids=["reeling", "bitumen"])
@pytest.mark.parametrize("du_max", [None, 0.3])
def test_scalar_and_batch_are_one_implementation_bit_for_bit(make, du_max):
    from pidplus import simulate

    d = make()
    c = d.controller(du_max=du_max)
    rs = simulate(d.plant, c, d.r, y0=d.y0, u0=d.u0, d_in=d.d_in, d_out=d.d_out)
    yb, ub = _batch_loop(d, c.batch(2), 2)
    np.testing.assert_array_equal(ub[:, 0], rs.u)  # the same functions on floats and on arrays
    np.testing.assert_array_equal(yb[:, 1], rs.y)
