"""SDP-PID+ runtime: the law, the scheduling instant, limits, modes and bad measurements."""

import control
import numpy as np
import pytest

from pidplus import LQ, Poles, SDPModel, SDPPIDPlus, lq, nmss, simulate, simulate_batch
from pidplus.control import incremental_coefficients, lq_gain

REELING_DESIGN_MODEL = SDPModel(
    a=["0.0675*u[k-3] - 0.0564*u[k-2] + 0.2836"], b=[192.0957], delay=3, dt=0.5
)


def closed_loop_tf(a, b, k, states, n, dt):
    """Eq. (31): y/r = K+ B / (Delta K_u A + K+ B), built with python-control (independent route)."""
    c = incremental_coefficients(k, states, n)
    Kp = [c["k1"], -c["k2"]] + [c[f"k{i}"] for i in range(3, n + 2)]
    Ku = [1.0] + [c[f"k_u{j}"] for j in range(1, len(b))]
    w = lambda coeffs: np.asarray(coeffs, float)  # noqa: E731  ascending powers of z^-1
    A, B = w([1.0, *a]), w([0.0, *b])
    num = np.polynomial.polynomial.polymul(Kp, B)
    den = np.polynomial.polynomial.polyadd(
        np.polynomial.polynomial.polymul(np.polynomial.polynomial.polymul([1, -1], Ku), A), num
    )
    L = max(num.size, den.size)
    num, den = np.pad(num, (0, L - num.size)), np.pad(den, (0, L - den.size))
    return control.tf(num, den, dt)  # same coefficients read in descending powers of z


@pytest.mark.parametrize(
    "a,b,delay,form",
    [([-0.8], [0.5], 3, "pi+"), ([-1.2, 0.35], [0.4, 0.2], 1, None), ([-0.7, 0.1, 0.05], [1.0], 2, None)],
)
def test_linear_closed_loop_matches_eq31(a, b, delay, form):
    model = SDPModel(a=a, b=b, delay=delay, dt=1.0)
    ctrl = SDPPIDPlus(model, LQ(Q=1.0, R=1.0), form=form)
    T = 60
    r = np.r_[np.zeros(3), np.ones(T - 3)]
    res = simulate(model, ctrl, r, y0=0.0, u0=0.0)
    af, bf = model.frozen()
    H = closed_loop_tf(af, bf, ctrl.k, ctrl.states, model.n, 1.0)
    y_ref = control.forced_response(H, T=np.arange(T), U=r).outputs
    np.testing.assert_allclose(res.y, y_ref, atol=1e-9)
    assert res.y[-1] == pytest.approx(1.0, abs=1e-6)


def test_gain_is_scheduled_at_chi_k_plus_1():
    """Eq. (43): the gain at k uses a_1(chi_(k+1)) = 0.0675 u_(k-2) - 0.0564 u_(k-1) + 0.2836."""
    model = REELING_DESIGN_MODEL
    ctrl = SDPPIDPlus(model, LQ(Q=np.eye(5), R=1.0, frozen={"u[k-2]": 0, "u[k-3]": 0}), u_min=0, u_max=10)
    F0, g0 = nmss(*model.frozen(u=0.0)).F, nmss(*model.frozen(u=0.0)).g
    P = lq(F0, g0, np.eye(5), 1.0).P
    rng = np.random.default_rng(1)
    us = [0.0, 0.0, 0.0]
    for _ in range(40):
        u = ctrl.step(600.0, rng.uniform(0, 800))
        a1 = 0.0675 * us[-2] - 0.0564 * us[-1] + 0.2836  # u_(k-2), u_(k-1)
        s = nmss([a1], [0, 0, 192.0957])
        np.testing.assert_allclose(ctrl.k, lq_gain(P, s.F, s.g, 1.0), rtol=1e-9)
        us.append(u)


def test_back_calculation_keeps_the_law_consistent_with_the_applied_input():
    model = SDPModel(a=[-0.9], b=[0.1], delay=2)
    ctrl = SDPPIDPlus(model, LQ(Q=[10, 1, 1, 1], R=0.1), u_min=0.0, u_max=2.0, du_max=0.5)
    r = np.r_[np.zeros(5), 5 * np.ones(100), np.zeros(100)]
    res = simulate(model, ctrl, r)
    assert ctrl.n_limited > 0
    assert np.all(res.u >= 0) and np.all(res.u <= 2.0)
    assert np.max(np.abs(np.diff(res.u))) <= 0.5 + 1e-12
    # after each sample the (unlimited) law reproduces the applied input
    ctrl.reset()
    for k in range(r.size):
        u = ctrl.step(r[k], res.y[k])
        assert -np.dot(ctrl.k, ctrl.x) == pytest.approx(u, abs=1e-9)


def test_anti_windup_recovers_faster_than_a_wound_up_integrator():
    """With back-calculation the output leaves saturation as soon as the error changes sign."""
    model = SDPModel(a=[-0.9], b=[0.1], delay=1)
    ctrl = SDPPIDPlus(model, LQ(Q=[1, 1, 1], R=1.0), u_min=0.0, u_max=1.5)
    r = np.r_[np.zeros(2), 20 * np.ones(60), 12 * np.ones(200)]  # 20 unreachable (max 15)
    res = simulate(model, ctrl, r)
    m = res.metrics()
    seg = res.y[62:]
    assert seg.max() < 15.0 + 1e-9
    # reaches 12 without a wound-up overshoot of the second setpoint
    assert np.max(seg[60:] - 12.0) < 0.5 and m["inside_band_settled_pct"] > 50


def test_bumpless_manual_to_auto():
    model = SDPModel(a=[-0.9], b=[0.1], delay=3)
    ctrl = SDPPIDPlus(model, LQ(Q=1.0, R=1.0), u_min=0, u_max=100)
    T = 200
    y, u = np.zeros(T + 4), np.zeros(T + 4)  # 4 samples of zero past
    ctrl.set_manual(40.0)
    for k in range(4, T + 4):
        if k == 124:
            ctrl.set_auto()
        y[k] = model.output(y[k : k - 2 : -1], u[k : k - 4 : -1])
        u[k] = ctrl.step(40.0 if k < 150 else 30.0, y[k])  # r tracks the manual steady state first
        if k < 124:
            assert u[k] == 40.0
    assert ctrl.auto
    assert abs(u[124] - u[123]) < 0.05  # no bump at the switch (y has settled at 40 by then)
    assert y[-1] == pytest.approx(30.0, abs=1e-2)


def test_nonfinite_measurement_never_reaches_the_actuator():
    model = SDPModel(a=[-0.9], b=[0.1], delay=2)
    design = LQ(Q=1.0, R=1.0)
    c1, c2 = SDPPIDPlus(model, design), SDPPIDPlus(model, design)
    ys = np.linspace(0, 3, 20)
    out1 = [c1.step(5.0, y) for y in ys]
    out2 = []
    for i, y in enumerate(ys):
        if i == 7:
            held = c2.step(5.0, np.nan)
            assert held == out2[-1]
            assert c2.step(5.0, np.inf) == out2[-1]
        out2.append(c2.step(5.0, y))
    np.testing.assert_allclose(out2, out1)  # the bad samples left no trace
    assert c2.n_nonfinite == 2
    c3 = SDPPIDPlus(model, design, on_nonfinite="raise")
    c3.step(5.0, 1.0)
    with pytest.raises(ValueError, match="non-finite"):
        c3.step(5.0, np.nan)


def test_lost_controllability_holds_the_last_gains():
    # b_2 = y[k-1] - 2 vanishes when the measured output is 2
    model = SDPModel(a=[-0.5], b=["y[k-1] - 2.0"], delay=2)
    ctrl = SDPPIDPlus(model, LQ(Q=1.0, R=1.0, frozen={"y": 5.0}))
    ctrl.step(1.0, 4.0)
    k_before = np.array(ctrl.k)
    ctrl.step(1.0, 2.0)  # chi_(k+1) has y_k = 2: B = 0
    assert ctrl.n_uncontrollable == 1
    np.testing.assert_allclose(ctrl.k, k_before)
    ctrl.step(1.0, 3.0)
    assert ctrl.n_uncontrollable == 1 and not np.allclose(ctrl.k, k_before)


def test_per_sample_riccati_solves_the_are_of_the_current_matrices():
    model = REELING_DESIGN_MODEL
    d = LQ(Q=np.eye(5), R=1.0, frozen={"u": 0.0}, per_sample=True)
    ctrl = SDPPIDPlus(model, d, u_min=0, u_max=10)
    for y in (0.0, 100.0, 300.0, 450.0):
        ctrl.step(600.0, y)
    a1 = 0.0675 * ctrl.u_history[2] - 0.0564 * ctrl.u_history[1] + 0.2836  # u_(k-2), u_(k-1)
    s = nmss([a1], [0, 0, 192.0957])
    np.testing.assert_allclose(ctrl.k, lq(s.F, s.g, np.eye(5), 1.0).K, rtol=1e-6)


def test_pole_assignment_at_every_sample():
    model = SDPModel(a=["-0.8 + 0.001*y[k-1]", 0.1], b=[0.5, "0.2 + 0.01*u[k-2]"], delay=1)
    poles = [0.5, 0.6, 0.7, 0.4]
    ctrl = SDPPIDPlus(model, Poles(poles))
    rng = np.random.default_rng(0)
    for _ in range(10):
        y = rng.uniform(0, 50)
        ctrl.step(10.0, y)
        a, b = [-0.8 + 0.001 * y, 0.1], [0.5, 0.2 + 0.01 * ctrl.u_history[1]]
        s = nmss(a, b)
        ev = np.linalg.eigvals(s.F - np.outer(s.g, ctrl.k))
        np.testing.assert_allclose(np.sort(ev.real), sorted(poles), atol=1e-8)


def test_incremental_law_equals_state_law_for_a_linear_model():
    model = SDPModel(a=[-1.1, 0.3], b=[0.3, 0.1], delay=2)
    r = np.r_[np.zeros(3), np.ones(60)]
    y1 = simulate(model, SDPPIDPlus(model, LQ(Q=1.0, R=1.0)), r).u
    y2 = simulate(model, SDPPIDPlus(model, LQ(Q=1.0, R=1.0), law="incremental"), r).u
    np.testing.assert_allclose(y2, y1, atol=1e-9)


def test_batch_controller_equals_scalar_runs():
    model = REELING_DESIGN_MODEL
    plant = SDPModel(a=["-0.0564*u[k-2] + 0.2836"], b=["-0.0675*y[k-1] + 192.0957"], delay=3, dt=0.5)
    ctrl = SDPPIDPlus(model, LQ(Q=np.eye(5), R=1.0, frozen={"u": 0.0}), u_min=0, u_max=10, du_max=2.0)
    r = np.r_[np.zeros(5), 700 * np.ones(80)]
    d = np.zeros((85, 3))
    d[40:, 1] = -50.0
    d[60:, 2] = 30.0
    batch = simulate_batch(plant, ctrl, r, 3, d_out=d)
    for i in range(3):
        single = simulate(plant, ctrl, r, d_out=d[:, i])
        np.testing.assert_allclose(batch.y[:, i], single.y, rtol=1e-10, atol=1e-8)
        np.testing.assert_allclose(batch.u[:, i], single.u, rtol=1e-10, atol=1e-10)


def test_design_errors_are_clear():
    sdp = REELING_DESIGN_MODEL
    with pytest.raises(ValueError, match="operating point"):
        SDPPIDPlus(sdp, LQ(Q=1.0, R=1.0))
    with pytest.raises(ValueError, match="need 5 poles"):
        SDPPIDPlus(sdp, Poles([0.5, 0.5]))
    with pytest.raises(ValueError, match="u_min"):
        SDPPIDPlus(sdp, LQ(frozen={"u": 0}), u_min=1, u_max=0)
    with pytest.raises(ValueError, match="R must be"):
        LQ(R=-1)
    with pytest.raises(ValueError, match="unit circle"):
        Poles([1.2])
    with pytest.raises(ValueError, match="Eq. \\(36\\)"):
        SDPPIDPlus(sdp, LQ(frozen={"u": 0}), law="incremental")  # n = 1 PID+ form
    with pytest.raises(TypeError, match="design"):
        SDPPIDPlus(sdp, {"Q": 1})
    with pytest.raises(ValueError, match="delay"):
        SDPModel(a=[0.5], b=[1.0], delay=0)


@pytest.mark.parametrize(
    "design",
    [
        LQ(Q=1.0, R=1.0, frozen={"y": 1.0, "u": 0.5}),
        LQ(Q=1.0, R=1.0, frozen={"y": 1.0, "u": 0.5}, scheduled=False),
        Poles([0.5, 0.55, 0.6, 0.65, 0.7, 0.3]),
    ],
)
def test_batch_equals_scalar_for_a_higher_order_model_with_nan_samples(design):
    """n = 3, m = 2, delay = 2 (6 states), state-dependent a_1 and b_3; limits, a rate limit, NaNs."""
    model = SDPModel(a=["-1.2 + 0.05*y[k-1]", 0.4, -0.05], b=[0.3, "0.1 + 0.02*u[k-2]"], delay=2)
    ctrl = SDPPIDPlus(model, design, u_min=-2.0, u_max=3.0, du_max=0.8)
    T, N = 60, 3
    r = np.r_[np.zeros(3), np.ones(T - 3)]
    rng = np.random.default_rng(5)
    ys = rng.normal(0.5, 0.3, (T, N))
    ys[10, 1] = np.nan
    ys[11, 2] = np.inf
    b = ctrl.batch(N)
    ub = np.array([b.step(r[k], ys[k]) for k in range(T)])
    for i in range(N):
        ctrl.reset()
        us = [ctrl.step(r[k], ys[k, i]) for k in range(T)]
        np.testing.assert_allclose(ub[:, i], us, rtol=1e-10, atol=1e-12)
    assert list(b.n_nonfinite) == [0, 1, 1]


def test_nonfinite_parameter_holds_gains_in_scalar_and_batch_alike():
    # sqrt of a negative measured output: the parameter is NaN at that sample
    model = SDPModel(a=["-0.9 + 0.01*sqrt(y[k-1])"], b=[0.2], delay=2)
    ctrl = SDPPIDPlus(model, LQ(Q=1.0, R=1.0, frozen={"y": 4.0}), u_min=-5, u_max=5)
    ys = np.array([[0.5, 1.0, -1.0, 2.0, 3.0, -0.5, 1.0, 1.5]] * 2).T
    ys[:, 1] += 0.1
    b = ctrl.batch(2)
    ub = np.array([b.step(2.0, y) for y in ys])
    for i in range(2):
        ctrl.reset()
        us = [ctrl.step(2.0, y) for y in ys[:, i]]
        np.testing.assert_allclose(ub[:, i], us, rtol=1e-12)
        assert ctrl.n_uncontrollable == 2
    assert list(b.n_uncontrollable) == [2, 2]
    assert np.all(np.isfinite(ub))
