"""Margins judged on the plant (issue 26): the plant's own sampled linearisation, Ms of a controller
on it, and a PI tuned with its Ms judged on the plant.

Every figure is checked against an independent route: the continuous Jacobian sampled by
scipy's ZOH, the analytic poles of the plants (docs/plants.md), scipy.signal's transfer functions,
the runtime controller stepped sample by sample, and the identity with ``modulus_margin`` on a
plant that is the design model itself.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal as sig

from pidplus.control import (
    LQ,
    frozen_controller,
    modulus_margin,
    pid_controller,
    plant_loop,
    plant_margin,
    plant_modulus_margin,
)
from pidplus.control._margins import _omega
from pidplus.evaluation._plant_margins import ms_on_plant, plant_points, range_levels
from pidplus.evaluation.baselines import PID
from pidplus.model import SDPModel
from pidplus.runtime import SDPPIDPlus
from pidplus.sim.plants import PHCSTR, HeatExchanger, TorricelliTank

PLANTS = [(PHCSTR, (8.0, 15.6, 16.6, 30.0)), (TorricelliTank, (2.0, 7.5, 15.0)),
          (HeatExchanger, (0.1, 0.3, 0.7))]


def _jacobian_zoh(p, u):
    """The continuous Jacobian of rhs (central differences) sampled exactly (ZOH, cont2discrete)."""
    x0 = np.asarray(p.steady_state(u, p.d_nominal), float).ravel()
    n = x0.size
    h = 1e-6 * np.maximum(np.abs(x0), 1e-9)
    d = np.float64(p.d_nominal)
    e, uu = np.eye(n), np.float64(u)
    cols = [(p.rhs(x0 + h[i] * e[i], uu, d) - p.rhs(x0 - h[i] * e[i], uu, d)) / (2 * h[i]) for i in range(n)]
    Ac = np.column_stack(cols)
    hu = 1e-6 * u
    Bc = ((p.rhs(x0, np.float64(u + hu), d) - p.rhs(x0, np.float64(u - hu), d)) / (2 * hu))[:, None]
    Ad, Bd, *_ = sig.cont2discrete((Ac, Bc, np.eye(n), np.zeros((n, 1))), p.dt, "zoh")
    return Ad, Bd


@pytest.mark.parametrize("cls,us", PLANTS)
def test_the_sampled_linearisation_is_the_continuous_jacobian_under_zoh(cls, us):
    p = cls()
    for u in us:
        A, B, C, D = p.sampled_linearisation(u)
        Ad, Bd = _jacobian_zoh(p, u)
        assert np.max(np.abs(A - Ad)) <= 1e-6 * np.max(np.abs(Ad))
        assert np.max(np.abs(B - Bd)) <= 1e-6 * np.max(np.abs(Bd))
        assert np.all(D == 0.0)
        # the static gain C (I - A)^-1 B is the slope of the static curve (its own central difference)
        g = (C @ np.linalg.solve(np.eye(A.shape[0]) - A, B)).item()
        hu = 1e-6 * u
        slope = (p.steady_output(u + hu) - p.steady_output(u - hu)) / (2 * hu)
        assert g == pytest.approx(slope, rel=1e-5)


def test_the_plants_poles_are_the_analytic_ones():
    tank = TorricelliTank()
    for u in (2.0, 7.5, 15.0):
        A, B, C, _ = tank.sampled_linearisation(u)
        h = float(tank.steady_output(u))
        tau = 2 * tank.A * h / u  # Eq. (T3)
        p = math.exp(-tank.dt / tau)
        # the exact ZOH; the plant's RK4 (8 sub-steps) is within about 1e-8 of it
        assert A[0, 0] == pytest.approx(p, rel=1e-6)
        assert B[0, 0] == pytest.approx((1 - p) * tau / tank.A, rel=1e-6)
        assert C[0, 0] == pytest.approx(1.0, rel=1e-10)
    hx = HeatExchanger()
    for w in (0.1, 0.3, 0.7):
        A, B, C, _ = hx.sampled_linearisation(w)
        m = hx.miso_model(w, measured=False)  # Eq. (H4): the exact ZOH sampling
        assert A[0, 0] == pytest.approx(-m.frozen()[0][0], rel=1e-6)
        assert (C @ B).item() == pytest.approx(m.frozen()[1][0], rel=1e-6)
    ph = PHCSTR()
    P = ph.p
    for u in (8.0, 15.6, 30.0):
        A, B, C, _ = ph.sampled_linearisation(u)
        x = ph.steady_state(u)
        q = P["q1"] + P["q2"] + u
        mix = math.exp(-ph.dt * q / (P["A"] * x[2]))  # (P1)-(P2): the residence time, twice
        level = math.exp(-ph.dt * P["n"] * ph.Cv * (x[2] + P["z"]) ** (P["n"] - 1) / P["A"])  # (P3)
        assert np.sort(np.linalg.eigvals(A).real) == pytest.approx(np.sort([mix, mix, level]), rel=1e-6)
        # C: the pH's sensitivity to the invariants through the titration equation (P4), implicitly
        pH = float(ph.measure(x))
        s = ph.titration_slope(pH, x[0], x[1])
        e2, e1 = 10 ** (pH - P["pK2"]), 10 ** (P["pK1"] - pH)
        assert C[0, 0] == pytest.approx(-1.0 / s, rel=1e-6)
        assert C[0, 1] == pytest.approx(-(1 + 2 * e2) / (1 + e1 + e2) / s, rel=1e-6)
        assert abs(C[0, 2]) < 1e-9


def test_the_sampled_linearisation_of_the_multivariable_plant_is_its_analytic_one_under_zoh():
    """General for every ODEPlant: the quadruple tank (2 x 2, 4 states) against its own analytic
    linearisation (``QuadrupleTank.linearise``, Johansson's Eq. 3) sampled by cont2discrete."""
    from pidplus.sim.plants import QuadrupleTank

    q = QuadrupleTank()
    for v in ([3.0, 3.0], [2.0, 4.5]):
        A, B, C = q.linearise(np.array(v))
        Ad, Bd, Cd, _, _ = sig.cont2discrete((A, B, C, np.zeros((2, 2))), q.dt, "zoh")
        a, b, c, d = q.sampled_linearisation(np.array(v))
        assert np.max(np.abs(a - Ad)) <= 1e-6 * np.max(np.abs(Ad))
        assert np.max(np.abs(b - Bd)) <= 1e-6 * np.max(np.abs(Bd))
        assert np.max(np.abs(c - Cd)) <= 1e-9 * np.max(np.abs(Cd))
        assert d.shape == (2, 2) and not d.any()


def test_linearise_leaves_the_running_plant_alone():
    p = PHCSTR()
    y = p.simulate(np.full(5, 15.6))
    before = p.__dict__.get("_last_ph")
    p.sampled_linearisation(20.0)
    assert p.__dict__.get("_last_ph") is before
    assert p.equilibria([7.0, 20.0]) == [(pytest.approx(p.steady_input(7.0)), 7.0)]  # pH 20: unreachable
    assert y.shape == (5,)


def _ss_of(model):
    a, b = model.frozen()
    L = max(a.size, b.size)
    num = np.r_[0.0, b, np.zeros(L - b.size)]
    den = np.r_[1.0, a, np.zeros(L - a.size)]
    return sig.tf2ss(num, den)


@pytest.mark.filterwarnings("ignore::scipy.signal.BadCoefficients")
def test_ms_on_a_plant_that_is_the_design_model_is_modulus_margin():
    """The identity: the plant an SDP-TF (its own minimal realisation), every form, structure, delay."""
    rng = np.random.default_rng(26)
    for case in range(24):
        n = [1, 1, 2, 3][case % 4]
        form = ["pid+", "pi+", None, None][case % 4]
        a = list(np.poly(rng.uniform(-0.5, 1.1, n))[1:])  # unstable poles too
        b = list(rng.uniform(0.1, 1.0, int(rng.integers(1, 3))))
        m = SDPModel(a=a, b=b, delay=int(rng.integers(1, 3)), dt=1.0)
        for structure in ("unity", "feedback", "forward"):
            c = SDPPIDPlus(m, LQ(Q={"z": float(rng.uniform(0.1, 10))}), form=form, structure=structure)
            want = modulus_margin(c, [(0.0, 0.0)])
            got = plant_modulus_margin(c, [(0.0, 0.0, _ss_of(m))])
            if structure == "forward" and np.max(np.abs(np.roots(np.r_[1.0, a]))) >= 1.0:
                # the internal model runs open loop beside the plant: their difference grows with the
                # unstable pole, which the NMSS (model = plant, one state) cannot show
                assert math.isinf(got), case
                continue
            assert got == pytest.approx(want, rel=1e-9, abs=1e-9), (case, structure)


def _simulate_ss(sys, inputs):
    """Step a state space x+ = A x + B v, out = C x + D v over the rows of inputs (independent loop)."""
    A, B, C, D = (np.atleast_2d(v) for v in sys)
    x = np.zeros(A.shape[0])
    out = []
    for v in inputs:
        out.append(float(C @ x + D @ v))
        x = A @ x + B @ v
    return np.array(out)


@pytest.mark.parametrize("n,nb,form,structure", [(1, 1, "pid+", "unity"), (1, 2, "pi+", "feedback"),
                                                 (2, 2, None, "unity"), (1, 1, "pid+", "forward"),
                                                 (3, 3, None, "forward")])
def test_the_controller_map_is_the_runtime_controller_sample_by_sample(n, nb, form, structure):
    """nmss_controller against SDPPIDPlus stepped on a random measurement (r = 0, no limits)."""
    rng = np.random.default_rng(n * 10 + nb)
    a = list(np.poly(rng.uniform(0.3, 0.9, n))[1:])
    m = SDPModel(a=a, b=list(rng.uniform(0.2, 1.0, nb)), delay=1, dt=1.0)
    c = SDPPIDPlus(m, LQ(), form=form, structure=structure, u0=0.0, y0=0.0)
    ys = rng.normal(0.0, 1.0, 40)
    us = np.array([c.step(0.0, y) for y in ys])
    K = frozen_controller(c, 0.0, 0.0)
    # the controller's inputs [y_k, u_k]: its own output is the applied input
    Ak, Bk, Ck, Dk = K
    x = np.zeros(Ak.shape[0])
    mine = []
    for y in ys:
        u = (Ck @ x + Dk[:, 0] * y).item()
        mine.append(u)
        x = Ak @ x + Bk @ np.array([y, u])
    assert np.max(np.abs(np.array(mine) - us)) <= 1e-9 * max(1.0, np.max(np.abs(us)))


@pytest.mark.parametrize("law", ["velocity", "state"])
@pytest.mark.parametrize("form,structure", [("pi+", "unity"), ("pid+", "feedback")])
def test_the_controller_map_is_the_linearisation_of_a_scheduled_controller(law, form, structure):
    """A gain scheduled on y: the runtime controller near an equilibrium (6, 2) away from its design
    point, fed y* + eps w, differs from the linear map by O(eps^2) (relative error falls 10x per
    decade of eps): for the velocity law the frozen gain is exact, for the state law with the gain-slope
    term; without it (exact=False) the state law's error is O(1)."""
    m = SDPModel(a=["-0.8 - 0.02*(y[k-1]-5)"], b=["0.5 + 0.1*(y[k-1]-5)"], dt=1.0)
    u_s, y_s = 2.0, 6.0  # the controller's equilibrium: e = 0, u = u_s (the plant is not needed)
    c = SDPPIDPlus(m, LQ(frozen={"y": 5.0}), law=law, form=form, structure=structure, u0=u_s, y0=y_s)
    assert c.schedule.kind not in ("fixed",)
    w = np.random.default_rng(3).normal(size=40)

    def rel_err(eps, exact=True):
        Ak, Bk, Ck, Dk = frozen_controller(c, u_s, y_s, exact=exact)
        c.reset(u0=u_s, y0=y_s)
        us = np.array([c.step(y_s, y_s + eps * wk) for wk in w]) - u_s
        x, mine = np.zeros(Ak.shape[0]), []
        for wk in w:
            y = eps * wk
            u = (Ck @ x + Dk[:, 0] * y).item()
            mine.append(u)
            x = Ak @ x + Bk @ np.array([y, u])
        return float(np.max(np.abs(us - np.array(mine)))) / float(np.max(np.abs(us)))

    e2, e3 = rel_err(1e-2), rel_err(1e-3)
    assert e3 < 5e-3 and e3 < 0.2 * e2
    if law == "state":
        assert rel_err(1e-3, exact=False) > 0.05  # the frozen gain alone misses the slope term


def test_pi_on_a_first_order_plant_against_scipy_transfer_functions():
    """A PI on y_k = p y_(k-1) + b u_(k-1): S from scipy.signal.freqz, stability from the roots."""
    p, b, dt = 0.9, 0.4, 2.0
    plant = (np.array([[p]]), np.array([[b]]), np.array([[1.0]]), np.array([[0.0]]))
    w = _omega()
    for kp, ti in ((0.5, 10.0), (2.0, 4.0), (8.0, 2.0), (1.0, 1.0)):
        ki = kp / ti
        K = pid_controller(kp, ki, 0.0, 0.0, dt)
        for at in ("input", "output"):
            L, stable = plant_loop(plant, K, w, at=at)
            # C(z) = kp + ki dt / (1 - z^-1) = ((kp + ki dt) z - kp) / (z - 1);  P = b / (z - p)
            cn, cd = np.array([kp + ki * dt, -kp]), np.array([1.0, -1.0])
            pn, pd = np.array([b]), np.array([1.0, -p])
            _, S = sig.freqz(np.polymul(pd, cd), np.polyadd(np.polymul(pd, cd), np.polymul(pn, cn)), worN=w)
            assert np.max(np.abs(1 / (1 + L) - S)) <= 1e-9 * np.max(np.abs(S))
            roots = np.roots(np.polyadd(np.polymul(pd, cd), np.polymul(pn, cn)))
            assert stable == bool(np.max(np.abs(roots)) < 1.0)
            ms = plant_margin(plant, K, at=at)
            assert ms == (pytest.approx(float(np.max(np.abs(S))), rel=1e-9) if stable else math.inf)
    # the evaluation entry point reads the PID object itself
    assert ms_on_plant(PID(2.0, 0.5, 0.0, dt=dt), [(0.0, 0.0, plant)]) == plant_margin(
        plant, pid_controller(2.0, 0.5, 0.0, 0.0, dt))


def test_the_output_break_is_the_classical_sensitivity_of_the_controllers_transfer_function():
    """With past inputs stored (nb = 2) the two breaks differ; "output" is 1/(1 + P K) of K = u/y."""
    m = SDPModel(a=[-0.8], b=[0.5, 0.3], delay=1, dt=1.0)
    c = SDPPIDPlus(m, LQ(), form="pi+")
    plant = sig.tf2ss([0.0, 0.6, 0.1], [1.0, -0.7, 0.0])  # not the model
    w = _omega()
    Ak, Bk, Ck, Dk = frozen_controller(c, 0.0, 0.0)
    # K = u/y with the applied input its own output: (Ak + Bu Ck, By + Bu Dy, Ck, Dy) by scipy
    num, den = sig.ss2tf(Ak + Bk[:, 1:] @ Ck, Bk[:, :1] + Bk[:, 1:] @ Dk[:, :1], Ck, Dk[:, :1])
    _, Kw = sig.freqz(num[0], den, worN=w)
    _, Pw = sig.freqz([0.0, 0.6, 0.1], [1.0, -0.7, 0.0], worN=w)
    L, _ = plant_loop(plant, (Ak, Bk, Ck, Dk), w, at="output")
    assert np.max(np.abs(L + Kw * Pw)) <= 1e-8 * np.max(np.abs(L))
    assert plant_margin(plant, (Ak, Bk, Ck, Dk), at="input") != pytest.approx(
        plant_margin(plant, (Ak, Bk, Ck, Dk), at="output"), rel=1e-3)


def test_the_recorded_ph_pi_has_no_margin_on_the_plant():
    """docs/evaluation.md: the plant-tuned PI (K 4.06, Ti 31.9 s) is unstable at pH 8.0-8.35."""
    p = PHCSTR()
    K, Ti = 4.060766658729409, 31.937193406158926
    k = pid_controller(K, K / Ti, 0.0, 0.0, p.dt)
    ms = {y: plant_margin(lin, k) for _, y, lin in plant_points(p, [7.0, 7.5, 8.0, 8.2, 8.35, 8.5])}
    assert ms[7.0] == pytest.approx(1.27, abs=0.01)
    assert ms[7.5] == pytest.approx(1.92, abs=0.02)
    assert all(math.isinf(ms[y]) for y in (8.0, 8.2, 8.35))
    assert 30 < ms[8.5] < 100
    assert range_levels([7.0, 8.5, 6.0, 7.0], 5) == [6.0, 6.625, 7.0, 7.25, 7.875, 8.5]


def test_an_unstable_loop_on_the_plant_is_inf_and_a_stable_one_is_its_simulated_closed_loop():
    """The closed-loop eigenvalues against a simulation of the plant's ODE with the PI near pH 7."""
    p = PHCSTR()
    u0 = p.steady_input(7.0)
    lin = p.sampled_linearisation(u0)
    for K, Ti, expect_stable in ((1.0, 60.0, True), (40.0, 5.0, False)):
        k = pid_controller(K, K / Ti, 0.0, 0.0, p.dt)
        assert math.isfinite(plant_margin(lin, k)) == expect_stable
        pid = PID(K, K / Ti, 0.0, dt=p.dt, u0=u0, u_min=0.0, u_max=1e3)
        x = p.steady_state(u0)
        x[0] *= 1.0 + 1e-4  # a small kick off the equilibrium
        dev = []
        for _ in range(400):
            y = float(p.measure(x))
            dev.append(abs(y - 7.0))
            x = p.step_state(x, pid.step(7.0, y), p.d_nominal)
        grows = max(dev[-50:]) > 100 * dev[0]
        assert grows != expect_stable


def _tank_scenario(model_gain_factor: float):
    """A short Torricelli-tank scenario whose design model's gain is off by a factor (the model error)."""
    from pidplus.sim.plants import Demonstrator

    tank = TorricelliTank()
    u0 = tank.steady_input(10.0)
    A, B, C, _ = tank.sampled_linearisation(u0)
    p, b = float(A[0, 0]), float((C @ B).item()) * model_gain_factor
    y0 = 10.0
    model = SDPModel(a=[-p], b=[b], offset=y0 * (1 - p) - b * u0, dt=tank.dt, bounds={"y": (5.0, 15.0)})
    T = 90
    r = np.full(T, y0)
    r[10:50], r[50:] = 13.0, 8.0
    z = np.zeros(T)
    return tank, Demonstrator(name="tank (short)", plant=tank, model=model, design=LQ(), u_min=0.0,
                              u_max=20.0,
                              y_label="h", u_label="q", r=r, y0=y0, u0=u0, d_out=z, d_in=z,
                              noise_std=0.0)


def test_tune_pid_judges_the_margin_on_the_plant_when_asked():
    """tune_pid(margin_on=): the PI's Ms constraint judged on the plant's linearisations, recomputed
    by scipy's transfer functions; the same search judged on a model with half the plant's gain
    spends a margin the plant does not give."""
    from pidplus.evaluation._tune import Spec, tune_pid

    tank, d = _tank_scenario(0.5)
    pts = plant_points(tank, [8.0, 10.0, 13.0])
    spec = Spec(criterion="iae", max_ms=1.2)
    kw = dict(structure="pi", max_iter=6, popsize=6, raise_infeasible=False)
    c_plant, r_plant = tune_pid(d, spec, margin_on=pts, **kw)
    c_model, r_model = tune_pid(d, spec, **kw)
    assert any("the plant's own" in n for n in r_plant.notes)

    def ms_scipy(c):  # the PI u = -(K + K dt/Ti / (1 - z^-1)) y on P = C (zI - A)^-1 B, by scipy
        from pi_margin_ref import pi_ms_scipy

        kp, ki = float(c.kp), float(c.ki)
        return pi_ms_scipy(kp, kp / ki, c.dt, pts)

    assert r_plant.figures["ms"] == pytest.approx(ms_scipy(c_plant), rel=1e-9)
    assert r_plant.feasible and ms_scipy(c_plant) <= 1.2 + 1e-9
    assert r_model.feasible and r_model.figures["ms"] <= 1.2 + 1e-9  # on the model ...
    assert ms_scipy(c_model) > 1.25  # ... but not on the plant


def test_tune_pid_with_the_margin_on_the_plant_climbs_out_of_starts_unstable_there():
    """A model with a quarter of the plant's gain: every rule start is unstable on the plant.  The
    search ranks unstable loops by their closed-loop spectral radius (reported as inf), so it
    reaches a PI that meets Ms <= 1.3 on the plant; that the starts are unstable is checked."""
    from pidplus.evaluation._tune import Spec, _pid_space, tune_pid

    tank, d = _tank_scenario(0.25)
    pts = plant_points(tank, [8.0, 10.0, 13.0])
    space, _ = _pid_space(d, "pi")
    starts = [space.build(np.asarray(x)) for x in space.starts]
    assert all(math.isinf(ms_on_plant(c, pts)) for c in starts)
    c, r = tune_pid(d, Spec(criterion="iae", max_ms=1.3), structure="pi", max_iter=6, popsize=6,
                    raise_infeasible=False, margin_on=pts)
    assert r.feasible and ms_on_plant(c, pts) <= 1.3 + 1e-9
    assert r.figures["ms"] == pytest.approx(ms_on_plant(c, pts), rel=1e-12)


def test_tune_pid_with_the_margin_on_the_plant_says_when_it_cannot_meet_it():
    """raise_infeasible=True: one line naming Ms on the plant (inf: unstable) and where it was judged."""
    from pidplus.evaluation._tune import InfeasibleSpecError, Spec, tune_pid

    tank, d = _tank_scenario(0.25)
    pts = plant_points(tank, [8.0, 10.0, 13.0])
    with pytest.raises(InfeasibleSpecError, match=r"max_ms = inf against 1\.3 \(Ms judged on the given "
                                                  r"linearisations \(the plant's own\), 3 equilibria"):
        tune_pid(d, Spec(criterion="iae", max_ms=1.3), structure="pi", max_iter=1, popsize=4, margin_on=pts)
