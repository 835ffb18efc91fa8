"""LQ (Eqs. 26-30) and pole-placement (Eqs. 31-36) design, checked against independent routes."""

import control
import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from pidplus.control import (
    from_incremental,
    from_named,
    incremental_coefficients,
    incremental_u,
    lq,
    lq_gain,
    named_gains,
    place,
    riccati_step,
)
from pidplus.control._nmss import nmss

systems = st.tuples(
    st.integers(1, 4), st.integers(1, 3), st.integers(1, 4), st.integers(0, 2**32 - 1)
)


def random_system(n, m, delay, seed):
    rng = np.random.default_rng(seed)
    a = rng.uniform(-0.6, 0.6, n)
    b = np.r_[np.zeros(delay - 1), rng.uniform(0.2, 1.0, m) * rng.choice([-1, 1])]
    return a, b, rng


@settings(max_examples=60, deadline=None)
@given(systems)
def test_lq_matches_scipy_and_python_control(sys_):
    a, b, rng = random_system(*sys_)
    s = nmss(a, b)
    q = rng.uniform(0.5, 5, s.order)
    R = rng.uniform(0.1, 3)
    K, P, E = lq(s.F, s.g, q, R)
    P_ref = scipy.linalg.solve_discrete_are(s.F, s.g[:, None], np.diag(q), R)
    Kc, Sc, Ec = control.dlqr(s.F, s.g[:, None], np.diag(q), R)
    np.testing.assert_allclose(P, P_ref, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(P, Sc, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(K, np.asarray(Kc).ravel(), rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(np.poly(E), np.poly(Ec), atol=1e-8)  # eigenvalues may repeat
    # Eq. (29) is the fixed point of the recursion of Eq. (28)
    Pn, k = riccati_step(P, s.F, s.g, np.diag(q), R)
    np.testing.assert_allclose(Pn, P, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(k, K, rtol=1e-8, atol=1e-10)
    assert np.all(np.abs(E) < 1)


def test_riccati_recursion_from_Q_converges_to_the_are():
    s = nmss([-0.9], [0, 0, 0.06])
    Q = np.diag([5, 1, 20000, 1, 1.0])
    P = Q.copy()  # the initial value of Eq. (28)
    for _ in range(5000):
        P, _k = riccati_step(P, s.F, s.g, Q, 1.0)
    np.testing.assert_allclose(P, lq(s.F, s.g, Q, 1.0).P, rtol=1e-6)


def test_q_by_state_name():
    s = nmss([-0.9], [0, 0, 0.06])
    K1 = lq(s.F, s.g, {"z": 5, "de": 20000}, 1.0, states=s.states).K
    K2 = lq(s.F, s.g, [5, 1, 20000, 1, 1], 1.0).K
    np.testing.assert_allclose(K1, K2)
    with pytest.raises(ValueError, match="unknown state"):
        lq(s.F, s.g, {"zz": 1}, 1.0, states=s.states)
    with pytest.raises(ValueError, match="R must be"):
        lq(s.F, s.g, 1.0, 0.0)
    with pytest.raises(ValueError, match="states"):
        lq(s.F, s.g, np.eye(3), 1.0)


@settings(max_examples=60, deadline=None)
@given(systems)
def test_place_at_lq_poles_returns_the_lq_gain(sys_):
    a, b, _ = random_system(*sys_)
    if a.size == 1:
        a = np.r_[a, 0.1]  # n >= 2 for the polynomial route; n = 1 is tested below
    s = nmss(a, b)
    K, _P, E = lq(s.F, s.g, np.eye(s.order), 1.0)
    k = place(a, b, E)
    np.testing.assert_allclose(k, K, atol=1e-8 * max(1, np.abs(K).max()))


@settings(max_examples=60, deadline=None)
@given(systems, st.sampled_from(["pid+", "pi+"]))
def test_place_assigns_the_eigenvalues(sys_, form):
    a, b, rng = random_system(*sys_)
    form = form if a.size == 1 else None
    s = nmss(a, b, form)
    poles = rng.uniform(0.1, 0.9, s.order)
    if s.order >= 2:
        r, th = rng.uniform(0.3, 0.8), rng.uniform(0.1, 1.0)
        poles = poles.astype(complex)
        poles[:2] = r * np.exp(1j * th), r * np.exp(-1j * th)
    k = place(a, b, poles, form)
    # the characteristic polynomial (eigenvalues of near-repeated poles are ill-conditioned)
    char = np.poly(s.F - np.outer(s.g, k))
    np.testing.assert_allclose(char, np.real(np.poly(poles)), atol=1e-8)
    # the same vector from the state-space route (python-control's Ackermann)
    k_ref = np.asarray(control.acker(s.F, s.g[:, None], poles)).ravel()
    np.testing.assert_allclose(k, k_ref, rtol=1e-6, atol=1e-8)


def test_named_gain_signs_are_positive_pid_gains():
    """A positive-gain plant gets positive k_I, k_P1 in the sense of Eq. (5)."""
    a, b = [-0.8, 0.1], [0, 0.5, 0.2]
    s = nmss(a, b)
    K = lq(s.F, s.g, np.eye(s.order), 1.0).K
    g = named_gains(K, s.states)
    assert list(g) == ["k_I", "k_P1", "k_D", "k_u1", "k_u2"]
    assert g["k_I"] > 0 and g["k_P1"] > 0
    np.testing.assert_allclose(from_named(g, s.states), K)


def test_incremental_coefficients_eq34():
    states = ("z", "e", "de", "e[k-2]", "e[k-3]", "u[k-1]")
    g = {"k_I": 1.0, "k_P1": 2.0, "k_D": 3.0, "k_P2": 5.0, "k_P3": 7.0, "k_u1": 0.5}
    k = from_named(g, states)
    c = incremental_coefficients(k, states, n=4)
    assert c["k1"] == pytest.approx(2 + 1 + 3)
    assert c["k2"] == pytest.approx(2 + 2 * 3)
    assert c["k3"] == pytest.approx(3 + 5)
    assert c["k4"] == pytest.approx(-5 + 7)
    assert c["k5"] == pytest.approx(-7)
    assert c["k_u1"] == 0.5
    np.testing.assert_allclose(from_incremental(c, states, 4), k)


@pytest.mark.parametrize(
    "n,m,delay,form", [(1, 1, 3, "pi+"), (2, 1, 1, None), (3, 2, 2, None), (4, 1, 3, None)]
)
def test_state_feedback_and_incremental_laws_give_the_same_inputs(n, m, delay, form):
    rng = np.random.default_rng(n * 10 + m)
    a = rng.uniform(-0.5, 0.5, n)
    a[0] = -0.7
    b = np.r_[np.zeros(delay - 1), rng.uniform(0.3, 1.0, m)]
    s = nmss(a, b, form)
    K = lq(s.F, s.g, np.eye(s.order), 1.0).K
    coeffs = incremental_coefficients(K, s.states, n)
    T, nb = 80, b.size
    r = np.where(np.arange(T) > 5, 1.0, 0.0)

    def run(law):
        y, u = np.zeros(T), np.zeros(T)
        z, e = 0.0, np.zeros(T)
        for k in range(T):
            y[k] = -sum(a[i - 1] * y[k - i] for i in range(1, n + 1) if k >= i) + sum(
                b[j - 1] * u[k - j] for j in range(1, nb + 1) if k >= j
            )
            e[k] = r[k] - y[k]
            lag = lambda v, i, k=k: v[k - i] if k - i >= 0 else 0.0  # noqa: E731
            if law == "state":
                z += e[k]
                x = [z, e[k]] + ([e[k] - lag(e, 1)] if "de" in s.states else [])
                x += [lag(e, i) for i in range(2, n)] + [lag(u, j) for j in range(1, nb)]
                u[k] = -K @ np.array(x)
            else:
                ee = [lag(e, i) for i in range(n + 1)]
                uu = [0.0] + [lag(u, j) for j in range(1, nb + 1)]
                u[k] = incremental_u(coeffs, ee, uu, n, nb)
        return y, u

    y1, u1 = run("state")
    y2, u2 = run("incremental")
    np.testing.assert_allclose(u2, u1, atol=1e-9)
    assert abs(y1[-1] - 1.0) < 1e-3  # type-1 servo: no steady-state error


def test_lq_gain_eq30_reduces_to_the_frozen_gain():
    s = nmss([-0.9], [0, 0, 0.06])
    K, P, _ = lq(s.F, s.g, np.eye(5), 1.0)
    np.testing.assert_allclose(lq_gain(P, s.F, s.g, 1.0), K)
    s2 = nmss([-0.95], [0, 0, 0.06])
    k2 = lq_gain(P, s2.F, s2.g, 1.0)
    assert not np.allclose(k2, K)  # the unfrozen F_k changes the gain


def test_place_errors():
    with pytest.raises(ValueError, match="need 5 poles"):
        place([-0.9], [0, 0, 0.06], [0.5, 0.5])
    with pytest.raises(ValueError, match="not controllable"):
        # A = (1 - 0.5 w)(1 + 0.2 w), B = w (1 - 0.5 w): a common factor
        place([-0.3, -0.1], [1.0, -0.5], [0.5] * 4)
    with pytest.raises(ValueError, match="conjugate"):
        place([0.2, 0.1], [1.0], [0.5, 0.5 + 0.1j, 0.3])


# ---------------------------------------------------------------------------------------------
# issue 12: CAPTAIN-style grouped LQ weights and the PIP feedback structure (Rogers example)
# ---------------------------------------------------------------------------------------------
ROGERS = {"a": [-1.2, 0.35], "b": [1.0, 0.5], "delay": 1}  # a = [1 -1.2 0.35], b = [0 1 0.5] in CAPTAIN
ROGERS_POLES = [0.6, 0.5, 0.3, 0.2]


def test_grouped_weights_equal_captain_pip_lq_in_lag_coordinates():
    """CAPTAIN weights [y_k, y_(k-1), u_(k-1), z_k] by groups; pidplus's states are [z, e, de, u[k-1]].
    x_pidplus = T x_captain (e = -y for a regulator, de = -y_k + y_(k-1)), so the optimal gains
    satisfy K_captain = k_pidplus T -- checked against python-control's dlqr in CAPTAIN's coordinates."""
    from pidplus import LQ, SDPModel, SDPPIDPlus

    wy, wu, wz = 2.0, 0.7, 0.1
    m = SDPModel(**ROGERS)
    k = SDPPIDPlus(m, LQ.grouped(m, output=wy, input=wu, integral=wz)).k
    # CAPTAIN's PIP NMSS, regulator (r = 0): y+ = 1.2 y - 0.35 y1 + u + 0.5 u1, z+ = z - y+
    Fy = np.array([1.2, -0.35, 0.5, 0.0])
    Fc = np.array([Fy, [1.0, 0, 0, 0], [0, 0, 0, 0], -Fy + [0, 0, 0, 1.0]])
    gc = np.array([[1.0], [0.0], [1.0], [-1.0]])
    Qc = np.diag([wy / 2, wy / 2, wu, wz])
    Kc, _, _ = control.dlqr(Fc, gc, Qc, 1.0)
    T = np.array([[0, 0, 0, 1.0], [-1.0, 0, 0, 0], [-1.0, 1.0, 0, 0], [0, 0, 1.0, 0]])
    np.testing.assert_allclose(k @ T, Kc.ravel(), rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("n, nb, form", [(1, 3, "pid+"), (1, 3, "pi+"), (3, 2, None), (2, 4, None)])
def test_grouped_weights_shape_and_cost(n, nb, form):
    """Q is PSD, and x'Qx is the group-weighted sum of squares of the output lags, inputs and z."""
    from pidplus.control import grouped_weights
    from pidplus.control._nmss import state_names

    Q = grouped_weights(n, nb, form, output=3.0, input=2.0, integral=0.5)
    states = state_names(n, nb, form)
    assert Q.shape == (len(states),) * 2 and np.allclose(Q, Q.T)
    assert np.min(np.linalg.eigvalsh(Q)) > -1e-12
    x = np.random.default_rng(1).normal(size=len(states))
    i = {s: j for j, s in enumerate(states)}
    us = [x[j] for s, j in i.items() if s.startswith("u[")]
    if n >= 2:
        lags = [x[i["e"]], x[i["e"]] - x[i["de"]]] + [x[i[f"e[k-{q}]"]] for q in range(2, n)]
        out = 3.0 / n * sum(v * v for v in lags)
    elif form == "pid+":
        out = 1.5 * (x[i["e"]] ** 2 + x[i["de"]] ** 2)
    else:
        out = 3.0 * x[i["e"]] ** 2
    expect = 0.5 * x[0] ** 2 + out + 2.0 / len(us) * sum(v * v for v in us)
    assert x @ Q @ x == pytest.approx(expect, rel=1e-12)
    with pytest.raises(ValueError, match="output"):
        grouped_weights(n, nb, form, output=-1.0)


def _rogers_loops(k):
    """Independent closed loops (python-control) of the unity and feedback PIP forms for gains k."""
    kz, ke, kd, ku = k
    z = control.tf([1, 0], [1], 1)
    G = (z + 0.5) / (z**2 - 1.2 * z + 0.35)
    W = z / (z + ku)
    A = -kz * z / (z - 1) * W  # integral of error: u = A (r - y)
    Bp = (ke + kd * (z - 1) / z) * W  # P and D acting on the output (u = +Bp y in the feedback form)
    unity = control.feedback(G * (A - Bp), 1)  # every state on e = r - y (paper, Fig. 3)
    feedback = control.feedback(G, A - Bp) * A  # setpoint through the integral only (CAPTAIN)
    return unity, feedback


def test_rogers_unity_form_poles_and_overshoot_against_python_control():
    from pidplus import Poles, SDPModel, SDPPIDPlus, simulate

    m = SDPModel(**ROGERS)
    c = SDPPIDPlus(m, Poles(ROGERS_POLES))
    unity, feedback = _rogers_loops(c.k)
    for loop in (unity, feedback):  # same loop gain: the same characteristic polynomial
        char = np.poly(ROGERS_POLES)
        Ls = control.minreal(loop, verbose=False)
        assert all(np.min(np.abs(np.roots(char) - p)) < 1e-8 for p in control.poles(Ls))
    r = np.r_[np.zeros(3), np.ones(57)]
    res = simulate(m, c, r, y0=0.0, u0=0.0)
    _, yu = control.step_response(unity, T=np.arange(57))
    np.testing.assert_allclose(res.y[3:], yu, atol=1e-10)  # the same loop, sample by sample
    assert (res.y.max() - 1) * 100 == pytest.approx(3.9556, abs=1e-3)  # the issue's ~4 %
    _, yf = control.step_response(feedback, T=np.arange(60))
    assert yf.max() <= 1.0 + 1e-9  # the feedback form: no overshoot


def test_rogers_feedback_structure_matches_the_independent_loop():
    from pidplus import Poles, SDPModel, SDPPIDPlus, simulate

    m = SDPModel(**ROGERS)
    cu = SDPPIDPlus(m, Poles(ROGERS_POLES))
    cf = SDPPIDPlus(m, Poles(ROGERS_POLES), structure="feedback")
    np.testing.assert_allclose(cf.k, cu.k, rtol=1e-12)  # pole-placement gains unchanged
    _, feedback = _rogers_loops(cu.k)
    r = np.r_[np.zeros(3), np.ones(57)]
    res = simulate(m, cf, r, y0=0.0, u0=0.0)
    _, yf = control.step_response(feedback, T=np.arange(57))
    np.testing.assert_allclose(res.y[3:], yf, atol=1e-10)
    assert res.y.max() <= 1.0 + 1e-9
    ru = simulate(m, cu, r, y0=0.0, u0=0.0)
    assert (ru.y.max() - 1) * 100 == pytest.approx(3.9556, abs=1e-3)
