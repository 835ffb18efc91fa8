"""First-principles plants (pH CSTR, Torricelli tank, heat exchanger): checked by independent routes.

Steady states against the algebraic titration curve solved by scipy's brentq (a separately written
titration equation) and the analytic equilibria; the sampled trajectories against
scipy.integrate.solve_ivp (DOP853, rtol = 1e-11); closed loops through pidplus.simulate and
simulate_batch (a stateful plant is reset per run; a batch equals its runs one by one).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from pidplus.evaluation.baselines import PID
from pidplus.sim import simulate, simulate_batch
from pidplus.sim.plants import (
    PH_PARAMETERS,
    PHCSTR,
    CoupledTanks,
    ExothermicCSTR,
    HeatExchanger,
    TorricelliTank,
)


def _ph_reference(q1: float, q2: float, q3: float) -> float:
    """pH of the mixed streams from Henson & Seborg's invariants, written independently of the plant."""
    P = PH_PARAMETERS
    q = q1 + q2 + q3
    wa = (q1 * P["Wa1"] + q2 * P["Wa2"] + q3 * P["Wa3"]) / q
    wb = (q1 * P["Wb1"] + q2 * P["Wb2"] + q3 * P["Wb3"]) / q
    k1, k2, kw = 10 ** -P["pK1"], 10 ** -P["pK2"], 10 ** -P["pKw"]

    def charge(hplus: float) -> float:  # in [H+]: the same equation, multiplied out differently
        frac = (k1 * hplus + 2 * k1 * k2) / (hplus**2 + k1 * hplus + k1 * k2)
        return wa + kw / hplus + wb * frac - hplus

    return -np.log10(brentq(charge, 1e-16, 1e2, xtol=1e-30, rtol=1e-15))


def _ivp_samples(plant, u, x0):
    x, ys = np.asarray(x0, float), [float(plant.measure(x0))]
    for k in range(1, len(u)):
        uk, dk = u[k - 1], plant.d_at(k)
        sol = solve_ivp(lambda t, z, uk=uk, dk=dk: plant.rhs(z, uk, dk), (0.0, plant.dt), x,
                        method="DOP853", rtol=1e-11, atol=1e-14)
        x = sol.y[:, -1]
        ys.append(float(plant.measure(x)))
    return np.array(ys)


@pytest.mark.parametrize("q3", [4.0, 5.0, 11.0, 14.0, 15.6, 16.5, 17.0, 19.0, 30.0])
def test_ph_steady_state_is_the_titration_curve(q3):
    p = PHCSTR()
    assert p.steady_output(q3) == pytest.approx(_ph_reference(16.6, 0.55, q3), abs=1e-9)
    # the steady state is an equilibrium of (P1)-(P3)
    np.testing.assert_allclose(p.rhs(p.steady_state(q3), np.float64(q3), np.float64(0.55)), 0.0, atol=1e-15)


def test_ph_nominal_point_and_buffer_stream():
    p = PHCSTR()
    assert p.steady_output(15.6) == pytest.approx(7.0, abs=0.05)  # Henson & Seborg's nominal pH 7
    assert p.steady_state(15.6)[2] == pytest.approx(14.0, abs=1e-12)  # and level 14 cm
    assert p.steady_input(7.0) == pytest.approx(15.55, abs=0.05)
    more_buffer = PHCSTR().steady_output(15.6, 1.5)
    assert more_buffer == pytest.approx(_ph_reference(16.6, 1.5, 15.6), abs=1e-9)
    acid = PHCSTR(disturbance_stream="q1")
    assert acid.steady_output(15.6, 18.0) == pytest.approx(_ph_reference(18.0, 0.55, 15.6), abs=1e-9)


def test_ph_gain_changes_many_fold_between_ph_6_and_9():
    p = PHCSTR()
    q = np.linspace(p.steady_input(6.0), p.steady_input(9.0), 400)
    g = np.gradient(p.steady_output(q), q)
    assert g.max() / g.min() > 5.0


@pytest.mark.parametrize("make,u0,u1", [(PHCSTR, 15.6, 17.0), (TorricelliTank, 11.0, 15.0),
                                       (HeatExchanger, 0.3, 0.6), (CoupledTanks, 8.0, 13.0),
                                       (ExothermicCSTR, 290.0, 301.0)])
def test_sampled_trajectory_matches_solve_ivp(make, u0, u1):
    plant = make()
    u = np.r_[np.full(3, u0), np.full(30, u1), np.full(20, 0.5 * (u0 + u1))]
    y = plant.simulate(u)
    ref = _ivp_samples(plant, u, plant.steady_state(u0))
    np.testing.assert_allclose(y, ref, atol=1e-7)
    # the step settles at the analytic steady state
    long = plant.simulate(np.r_[u0, np.full(800, u1)])
    assert long[-1] == pytest.approx(plant.steady_output(u1), abs=1e-6)


def test_ph_disturbance_stream_follows_solve_ivp():
    plant = PHCSTR(disturbance=np.r_[np.full(10, 0.55), np.full(30, 1.5)])
    u = np.full(40, 15.6)
    np.testing.assert_allclose(plant.simulate(u), _ivp_samples(plant, u, plant.steady_state(15.6)), atol=1e-7)
    assert plant.simulate(u)[-1] > plant.steady_output(15.6) + 0.1  # more bicarbonate: more alkaline


def test_analytic_equilibria_of_tank_and_exchanger():
    t = TorricelliTank()
    assert t.steady_output(11.0) == pytest.approx((11.0 / (0.071 * np.sqrt(2 * 981))) ** 2)
    hx = HeatExchanger()
    k = hx.UA / hx.c
    assert hx.steady_output(0.4) == pytest.approx((0.4 * 20 + k * 120) / (0.4 + k))
    assert hx.time_constant(0.1) / hx.time_constant(0.7) == pytest.approx((0.7 + k) / (0.1 + k))


def test_coupled_tanks_equilibria_and_local_poles():
    """(C2) in closed form; the sampled linearisation's poles are exp(-dt / T_i) of (C3)."""
    p = CoupledTanks()
    r = np.sqrt(2 * 981)
    for q in (5.0, 9.0, 14.0):
        assert p.steady_output(q) == pytest.approx((q / (0.057 * r)) ** 2)
        assert p.steady_state(q)[0] == pytest.approx((q / (0.071 * r)) ** 2)
        A, _, _, _ = p.sampled_linearisation(q)
        poles = np.sort(np.linalg.eigvals(A).real)
        np.testing.assert_allclose(poles, np.sort(np.exp(-p.dt / p.time_constants(q))), rtol=1e-6)
    # the leak lowers only the lower tank
    assert p.steady_output(9.0, 1.0) == pytest.approx((8.0 / (0.057 * r)) ** 2)
    assert p.steady_state(9.0, 1.0)[0] == pytest.approx(p.steady_state(9.0)[0])


def test_exothermic_cstr_benchmark_point_branch_and_local_dynamics():
    """(R2) at Henson and Seborg's nominal point; the cold branch ends at the turning point of T_c(T);
    the sampled linearisation is expm of the analytic Jacobian of (R1) (written here independently)."""
    from scipy.linalg import expm

    p = ExothermicCSTR()
    C, T = p.steady_state(300.0)
    assert C == pytest.approx(0.8773, abs=1e-4) and T == pytest.approx(324.48, abs=0.01)  # the benchmark's
    np.testing.assert_allclose(p.rhs(p.steady_state(300.0), np.float64(300.0), np.float64(350.0)), 0.0,
                               atol=1e-12)
    tc_ign, t_ign = p.ignition()
    assert 303.0 < tc_ign < 303.5 and 334.0 < t_ign < 337.0
    h = 1e-3
    assert p.coolant_for(t_ign - h) < tc_ign and p.coolant_for(t_ign + h) <= tc_ign + 1e-6  # a maximum
    assert p.steady_output(tc_ign - 0.05) < t_ign + 1.0  # still cold just below it
    assert p.steady_output(tc_ign + 0.05) > 360.0  # only the ignited branch above it
    # the static gain grows towards ignition, the slower pole towards 1
    k0, ER, qV, J, beta = 7.2e10 / 60.0, 8750.0, 1.0 / 60.0, 5e4 / 239.0, 5e4 / 23900.0 / 60.0
    gains, slow = [], []
    for tc in (282.0, 292.0, 301.0):
        C, T = p.steady_state(tc)
        k = k0 * np.exp(-ER / T)
        dk = k * ER / T**2
        Jc = np.array([[-qV - k, -dk * C], [J * k, -qV + J * dk * C - beta]])
        Ad = expm(Jc * p.dt)
        Bd = np.linalg.solve(Jc, (Ad - np.eye(2)) @ np.array([0.0, beta]))
        A, B, Cm, _ = p.sampled_linearisation(tc)
        np.testing.assert_allclose(A, Ad, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(B.ravel(), Bd, rtol=1e-6, atol=1e-9)
        gains.append((Cm @ np.linalg.solve(np.eye(2) - A, B)).item())
        slow.append(np.abs(np.linalg.eigvals(A)).max())
    assert gains[0] < gains[1] < gains[2] and gains[2] / gains[0] > 2.5
    assert slow[0] < slow[2] < 1.0
    with pytest.raises(ValueError, match="no steady state"):
        p.steady_state(100.0)


def test_closed_loop_through_simulate_resets_the_plant_and_batches():
    plant = TorricelliTank()
    y0 = plant.steady_output(11.0)
    r = np.r_[np.full(10, y0), np.full(150, y0 + 5.0)]
    pid = PID(2.0, 0.1, 0.0, plant.dt, u_min=0.0, u_max=20.0, u0=11.0)
    a = simulate(plant, pid, r, y0=y0, u0=11.0)
    b = simulate(plant, pid, r, y0=y0, u0=11.0)  # a second run starts from the steady state again
    np.testing.assert_array_equal(a.y, b.y)
    assert a.y[0] == pytest.approx(y0)
    assert abs(a.y[-1] - r[-1]) < 0.05
    pids = PID(np.array([1.0, 2.0, 4.0]), 0.1, 0.0, plant.dt, u_min=0.0, u_max=20.0, u0=11.0)
    batch = simulate_batch(plant, pids, r, 3, y0=y0, u0=11.0)
    for i, kp in enumerate([1.0, 2.0, 4.0]):
        one = simulate(plant, PID(kp, 0.1, 0.0, plant.dt, u_min=0.0, u_max=20.0, u0=11.0), r, y0=y0, u0=11.0)
        np.testing.assert_allclose(batch.y[:, i], one.y, rtol=1e-12)


def test_ph_solver_matches_brentq_for_random_invariants_and_starts():
    p = PHCSTR()
    rng = np.random.default_rng(5)
    wa = rng.uniform(-3e-3, 3e-3, 200)
    wb = rng.uniform(0.0, 3e-3, 200)
    guess = rng.uniform(-2.0, 16.0, 200)  # any start: the bracket keeps Newton's method safe
    got = p.ph(wa, wb, guess)
    ref = [brentq(lambda v, a=a, b=b: p.titration(v, a, b), -2.0, 16.0, xtol=1e-14)
           for a, b in zip(wa, wb, strict=True)]
    np.testing.assert_allclose(got, ref, atol=1e-10)
