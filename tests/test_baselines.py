"""Tests for pidplus.evaluation.baselines: PID, step/relay experiments, ZN/CHR tuning rules.

Independent references: hand-computed table values, exact ZOH discretisations, and
python-control (closed loops via ``feedback``, ultimate gain/period via ``margin``).
"""

from __future__ import annotations

import math
import warnings

import control
import numpy as np
import pytest

from pidplus.evaluation.baselines import (
    FOPDT,
    PID,
    RULES,
    RelayTestError,
    Tuning,
    chr_load,
    chr_setpoint,
    fopdt_from_step,
    relay_test,
    step_test,
    tune,
    tuning_rule,
    zn_step,
    zn_ultimate,
)
from pidplus.evaluation.baselines._experiments import _run_loop
from pidplus.model import SDPModel

# ---------------------------------------------------------------------------- plants


def fopdt_plant(K: float, T: float, d: int, h: float) -> SDPModel:
    """Exact ZOH discretisation of K e^{-d h s}/(T s + 1): y_k = a y_{k-1} + K(1-a) u_{k-1-d}."""
    a = math.exp(-h / T)
    return SDPModel(a=[-a], b=[K * (1.0 - a)], delay=d + 1, dt=h)


def zoh_plant(G: control.TransferFunction, h: float) -> tuple[SDPModel, control.TransferFunction]:
    """SDPModel of the ZOH discretisation of a strictly proper continuous G (delay 1)."""
    Gd = control.c2d(G, h, "zoh")
    num = np.asarray(Gd.num[0][0], float)
    den = np.asarray(Gd.den[0][0], float)
    num = np.concatenate([np.zeros(den.size - num.size), num]) / den[0]
    den = den / den[0]
    assert abs(num[0]) < 1e-12
    return SDPModel(a=list(den[1:]), b=list(num[1:]), delay=1, dt=h), Gd


def lag3(h: float = 0.01, tau: float = 1.0, K: float = 1.0):
    s = control.tf("s")
    return zoh_plant(K / (tau * s + 1) ** 3, h)


def ultimate(Gd: control.TransferFunction) -> tuple[float, float]:
    """True (Ku, Pu) of a discrete plant from python-control: gain margin at the phase crossover."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gm, _, wcg, _ = control.margin(Gd)
    return float(gm), 2.0 * math.pi / float(wcg)


def _shifted(hist: list[float], new: float) -> list[float]:
    return [math.nan, new] + hist[1:-1]


def loop(plant: SDPModel, ctrl_step, r: np.ndarray, d_in: np.ndarray | None = None):
    """Closed loop y_k = plant.output(Y, U); u_k = ctrl_step(r_k, y_k); plant input u + d_in."""
    ly, lu = plant.lags
    Y = [math.nan] + [0.0] * ly
    U = [math.nan] + [0.0] * lu
    ys, us = np.zeros(r.size), np.zeros(r.size)
    for k in range(r.size):
        yk = float(plant.output(Y, U))
        uk = float(ctrl_step(r[k], yk))
        ys[k], us[k] = yk, uk
        Y = _shifted(Y, yk)
        U = _shifted(U, uk + (0.0 if d_in is None else d_in[k]))
    return ys, us


def pid_tf(pid: PID, h: float) -> tuple[control.TransferFunction, control.TransferFunction]:
    """Backward-Euler PID as discrete TFs: u = Cr r - Cy y."""
    z = control.tf([1, 0], [1], h)
    kp, ki, kd, tf = pid.kp, pid.ki, pid.kd, pid.tf
    integ = ki * h * z / (z - 1)
    deriv = kd * (z - 1) / ((h + tf) * z - tf)
    Cy = kp + integ + deriv
    Cr = kp * pid.beta + integ + pid.gamma * deriv
    return Cr, Cy


# ---------------------------------------------------------------------------- PID
class TestPID:
    @pytest.mark.parametrize("beta,gamma", [(1.0, 0.0), (1.0, 1.0), (0.5, 0.3)])
    def test_closed_loop_matches_python_control(self, beta, gamma):
        h = 0.1
        s = control.tf("s")
        plant, Gd = zoh_plant(1.5 / ((2 * s + 1) * (0.5 * s + 1)), h)
        pid = PID(1.2, 0.6, 0.4, h, beta=beta, gamma=gamma)  # tf = Td/10 by default
        assert pid.tf == pytest.approx(0.4 / 1.2 / 10)
        n = 400
        k = np.arange(n)
        r = np.where(k >= 1, 1.0, 0.0) + 0.3 * np.sin(0.05 * k) * (k >= 1)
        y, u = loop(plant, pid.step, r)
        Cr, Cy = pid_tf(pid, h)
        # u = w - Cy y with w = Cr r; y = G/(1 + G Cy) w.  State space throughout, so the
        # integrator is not cancelled against a zero at z = 1 (TF algebra would).
        t = k * h
        w = control.forced_response(control.ss(Cr), T=t, U=r).outputs
        loop_ss = control.feedback(control.ss(Gd), control.ss(Cy))
        y_ref = control.forced_response(loop_ss, T=t, U=w).outputs
        u_ref = w - control.forced_response(control.ss(Cy), T=t, U=y_ref).outputs
        assert np.max(np.abs(y - y_ref)) < 1e-9
        assert np.max(np.abs(u - u_ref)) < 1e-9

    def test_unfiltered_derivative_and_pure_terms(self):
        h = 0.5
        pid = PID(2.0, 0.5, 1.0, h, tf=0.0, gamma=1.0)
        # e0 = 1: P = 2, I = 0.5*0.5*1, D = 0 (no start-up kick)
        assert pid.step(1.0, 0.0) == pytest.approx(2.0 + 0.25)
        # e1 = 0.5: P = 1, I = 0.25 + 0.125, D = 1*(0.5 - 1)/0.5 = -1
        assert pid.step(1.0, 0.5) == pytest.approx(1.0 + 0.375 - 1.0)

    def test_from_standard(self):
        pid = PID.from_standard(2.0, 4.0, 0.5, 0.1)
        assert (pid.kp, pid.ki, pid.kd) == pytest.approx((2.0, 0.5, 1.0))
        assert pid.tf == pytest.approx(0.05)
        K, Ti, Td = pid.standard
        assert (K, Ti, Td) == pytest.approx((2.0, 4.0, 0.5))
        p = PID.from_standard(3.0, math.inf, 0.0, 0.1, N=5)
        assert p.ki == 0.0 and p.kd == 0.0 and p.tf == 0.0
        p = PID.from_standard(3.0, None, 1.0, 0.1, N=5)
        assert p.tf == pytest.approx(0.2)

    @pytest.mark.parametrize("scheme", ["clamping", "backcalc"])
    def test_anti_windup_reduces_overshoot(self, scheme):
        h = 0.1
        plant = fopdt_plant(1.0, 5.0, 5, h)
        r = np.ones(1500)

        def overshoot(aw):
            pid = PID.from_standard(2.0, 3.0, 0.0, h, u_min=0.0, u_max=1.2, anti_windup=aw)
            y, u = loop(plant, pid.step, r)
            assert u.max() <= 1.2 and u.min() >= 0.0
            assert y[-1] == pytest.approx(1.0, abs=1e-3)
            return y.max() - 1.0

        os_none = overshoot("none")  # measured 0.18
        os_aw = overshoot(scheme)  # measured 0.007 (clamping), 0.037 (backcalc)
        assert os_none > 0.15
        assert os_aw < 0.25 * os_none

    def test_clamping_freezes_integral_in_saturation(self):
        pid = PID(1.0, 1.0, 0.0, 1.0, u_max=1.0)
        for _ in range(20):
            u = pid.step(10.0, 0.0)
        assert u == 1.0
        assert pid.integral == 0.0  # never integrated: every step would have pushed further
        pid_none = PID(1.0, 1.0, 0.0, 1.0, u_max=1.0, anti_windup="none")
        for _ in range(20):
            pid_none.step(10.0, 0.0)
        assert pid_none.integral == pytest.approx(200.0)

    def test_backcalc_exact_backward_euler(self):
        # dI/dt = ki e + (u - v)/tt, backward Euler solved for the current sample
        pid = PID(1.0, 0.5, 0.0, 1.0, u_max=1.0, anti_windup="backcalc", tt=2.0)
        pid.step(3.0, 0.0)
        i = pid.integral
        v = 3.0 + i
        assert i == pytest.approx(1.5 + 0.5 * (1.0 - v))

    def test_array_equals_scalar_loops(self):
        rng = np.random.default_rng(0)
        N, n = 5, 60
        kp = rng.uniform(0.5, 2, N)
        ki = rng.uniform(0.1, 1, N)
        kd = rng.uniform(0.0, 0.5, N)
        umax = rng.uniform(0.5, 2, N)
        r = rng.normal(size=(n, N))
        y = rng.normal(size=(n, N))
        for aw in ("clamping", "backcalc", "none"):
            batch = PID(kp, ki, kd, 0.2, u_min=-umax, u_max=umax, anti_windup=aw, gamma=0.5)
            singles = [PID(kp[i], ki[i], kd[i], 0.2, u_min=-umax[i], u_max=umax[i], anti_windup=aw,
                           gamma=0.5) for i in range(N)]
            for k in range(n):
                ub = batch.step(r[k], y[k])
                us = [c.step(r[k, i], y[k, i]) for i, c in enumerate(singles)]
                assert isinstance(us[0], float)
                assert ub.shape == (N,)
                np.testing.assert_allclose(ub, us, rtol=0, atol=1e-13)
        # scalar gains, array signals
        batch = PID(1.0, 0.5, 0.2, 0.1, u_max=1.0)
        singles = [PID(1.0, 0.5, 0.2, 0.1, u_max=1.0) for _ in range(N)]
        for k in range(n):
            ub = batch.step(r[k], y[k])
            np.testing.assert_allclose(ub, [c.step(r[k, i], y[k, i]) for i, c in enumerate(singles)],
                                       atol=1e-13)

    def test_reset(self):
        pid = PID(1.0, 1.0, 0.5, 0.1, u0=0.3)
        first = [pid.step(1.0, 0.1 * k) for k in range(10)]
        pid.reset()
        assert pid.integral == 0.3
        again = [pid.step(1.0, 0.1 * k) for k in range(10)]
        assert first == again

    def test_bumpless_manual_auto(self):
        pid = PID(2.0, 0.5, 0.3, 0.1, u_min=0.0, u_max=10.0)
        for _ in range(5):
            pid.step(1.0, 0.2)
        pid.set_manual(4.0)
        assert pid.manual
        for k in range(30):
            assert pid.step(1.0, 0.2 + 0.01 * k) == 4.0
        pid.set_auto()
        u = pid.step(1.0, 0.2 + 0.01 * 30)
        # only the increment of one sample: kp*dy + ki*dt*e + derivative change
        assert abs(u - 4.0) < 0.1
        # set_output in automatic mode: continue from the given value
        pid.set_output(7.0)
        assert pid.output == 7.0
        d_old = pid.derivative
        u = pid.step(1.0, 0.2 + 0.01 * 30)  # same measurement: P unchanged, D decays
        d_new = pid.tf / (pid.tf + 0.1) * d_old
        assert u == pytest.approx(7.0 + 0.5 * 0.1 * (1.0 - 0.5) + d_new - d_old, abs=1e-12)
        # set_output in manual mode changes the held output
        pid.set_manual()
        pid.set_output(12.0)  # clipped to u_max
        assert pid.step(1.0, 0.5) == 10.0

    @pytest.mark.parametrize(
        "kwargs,match",
        [
            (dict(dt=0.0), "dt"),
            (dict(dt=-1.0), "dt"),
            (dict(dt=math.nan), "dt"),
            (dict(u_min=1.0, u_max=1.0), "u_min"),
            (dict(u_min=2.0, u_max=1.0), "u_min"),
            (dict(tf=-0.1), "tf"),
            (dict(anti_windup="magic"), "anti_windup"),
            (dict(tt=0.0, anti_windup="backcalc"), "tt"),
            (dict(kp=math.inf), "kp"),
            (dict(kp=0.0), "tf must be given"),
        ],
    )
    def test_bad_arguments(self, kwargs, match):
        args = dict(kp=1.0, ki=0.5, kd=0.2, dt=0.1)
        args.update(kwargs)
        with pytest.raises(ValueError, match=match):
            PID(args.pop("kp"), args.pop("ki"), args.pop("kd"), args.pop("dt"), **args)

    def test_bad_standard_arguments(self):
        with pytest.raises(ValueError, match="Ti"):
            PID.from_standard(1.0, 0.0, 0.0, 0.1)
        with pytest.raises(ValueError, match="Td"):
            PID.from_standard(1.0, 1.0, -1.0, 0.1)
        with pytest.raises(ValueError, match="shapes"):
            PID(np.ones(3), np.ones(2), 0.0, 0.1)


# ---------------------------------------------------------------------------- tuning tables
# Hand-computed for K = 2, T = 10, L = 2 -> a = K L / T = 0.4; Ku = 8, Pu = 4.
HAND = {
    ("zn-step", "P"): (2.5, math.inf, 0.0),
    ("zn-step", "PI"): (2.25, 6.0, 0.0),
    ("zn-step", "PID"): (3.0, 4.0, 1.0),
    ("zn-ultimate", "P"): (4.0, math.inf, 0.0),
    ("zn-ultimate", "PI"): (3.2, 3.2, 0.0),
    ("zn-ultimate", "PID"): (4.8, 2.0, 0.5),
    ("chr-load-0", "P"): (0.75, math.inf, 0.0),
    ("chr-load-0", "PI"): (1.5, 8.0, 0.0),
    ("chr-load-0", "PID"): (2.375, 4.8, 0.84),
    ("chr-load-20", "P"): (1.75, math.inf, 0.0),
    ("chr-load-20", "PI"): (1.75, 4.6, 0.0),
    ("chr-load-20", "PID"): (3.0, 4.0, 0.84),
    ("chr-setpoint-0", "P"): (0.75, math.inf, 0.0),
    ("chr-setpoint-0", "PI"): (0.875, 12.0, 0.0),
    ("chr-setpoint-0", "PID"): (1.5, 10.0, 1.0),
    ("chr-setpoint-20", "P"): (1.75, math.inf, 0.0),
    ("chr-setpoint-20", "PI"): (1.5, 10.0, 0.0),
    ("chr-setpoint-20", "PID"): (2.375, 14.0, 0.94),
}


class TestTuningRules:
    @pytest.mark.parametrize("rule,ctrl", sorted(HAND))
    def test_tables(self, rule, ctrl):
        got = tuning_rule(rule, ctrl, model=(2.0, 10.0, 2.0), Ku=8.0, Pu=4.0)
        assert isinstance(got, Tuning)
        assert got == pytest.approx(HAND[rule, ctrl], rel=1e-12)

    def test_direct_functions(self):
        a, L, T = 0.4, 2.0, 10.0
        assert zn_step(a, L, "PID") == pytest.approx((3.0, 4.0, 1.0))
        assert zn_ultimate(8.0, 4.0, "PI") == pytest.approx((3.2, 3.2, 0.0))
        assert chr_load(a, L, 20, "PI") == pytest.approx((1.75, 4.6, 0.0))
        assert chr_setpoint(a, L, T, 0, "PID") == pytest.approx((1.5, 10.0, 1.0))
        pid = zn_step(a, L).pid(0.1, u_max=5.0)
        assert (pid.kp, pid.ki, pid.kd, pid.u_max) == pytest.approx((3.0, 0.75, 3.0, 5.0))
        assert pid.tf == pytest.approx(0.1)

    def test_negative_process_gain(self):
        t = tuning_rule("zn-step", "PID", model=(-2.0, 10.0, 2.0))
        assert t == pytest.approx((-3.0, 4.0, 1.0))

    def test_bad_rule_arguments(self):
        with pytest.raises(ValueError, match="unknown rule"):
            tuning_rule("cohen-coon", model=(1, 1, 1))
        with pytest.raises(ValueError, match="controller"):
            zn_step(0.4, 2.0, "PD")
        with pytest.raises(ValueError, match="overshoot"):
            chr_load(0.4, 2.0, 10)
        with pytest.raises(ValueError, match="Ku and Pu"):
            tuning_rule("zn-ultimate")
        with pytest.raises(ValueError, match="L"):
            zn_step(0.4, 0.0)

    @pytest.mark.parametrize("rule", [r for r in RULES if r != "zn-ultimate"])
    def test_tune_on_fopdt_reproduces_table(self, rule):
        # exact sampled FOPDT (K=2, T=10, L=2 = 20 samples): the lsq fit is exact, so tune()
        # must return the hand-computed PID
        plant = fopdt_plant(2.0, 10.0, 20, 0.1)
        res = tune(plant, rule, "PID", u0=0.0, du=1.0, fit="lsq", full_output=True)
        K, Ti, Td = HAND[rule, "PID"]
        assert res.model == pytest.approx((2.0, 10.0, 2.0), rel=1e-6)
        assert (res.pid.kp, res.pid.ki, res.pid.kd) == pytest.approx((K, K / Ti, K * Td), rel=1e-6)
        assert res.pid.dt == 0.1

    def test_tune_tangent_close_to_table(self):
        plant = fopdt_plant(2.0, 10.0, 20, 0.1)
        pid = tune(plant, "zn-step", "PI", du=2.0)
        assert pid.kp == pytest.approx(2.25, rel=0.03)
        assert pid.ki == pytest.approx(2.25 / 6.0, rel=0.03)


# ---------------------------------------------------------------------------- step test
class TestStepTest:
    K, T, L, h = 2.0, 10.0, 3.0, 0.2

    @pytest.fixture
    def plant(self):
        return fopdt_plant(self.K, self.T, round(self.L / self.h), self.h)

    def test_reaction_curve_is_continuous_step_response(self, plant):
        st = step_test(plant, 0.0, 1.5, 400)
        post = st.t >= 0
        exact = FOPDT(self.K, self.T, self.L).step_response(st.t[post], 1.5)
        np.testing.assert_allclose(st.y[post], exact, atol=1e-12)
        assert np.all(st.y[~post] == 0.0)
        assert st.t[st.n_pre] == 0.0 and st.u_raw[st.n_pre] == 1.5 and st.u_raw[st.n_pre - 1] == 0.0

    @pytest.mark.parametrize("method,rel", [("tangent", 0.05), ("two-point", 0.02), ("lsq", 1e-6)])
    def test_recovers_fopdt(self, plant, method, rel):
        st = step_test(plant, 0.0, 1.5)  # automatic length
        m = fopdt_from_step(st.t, st.y, st.du, method=method)
        assert m.K == pytest.approx(self.K, rel=max(rel, 1e-3) if method != "lsq" else rel)
        assert m.T == pytest.approx(self.T, rel=rel)
        assert m.L == pytest.approx(self.L, rel=rel)
        assert m.a == pytest.approx(self.K * self.L / self.T, rel=2 * max(rel, 1e-3))

    @pytest.mark.parametrize("method,noise,rel", [
        ("two-point", 0.03, 0.05),
        ("lsq", 0.03, 0.05),
        # the smoothed tangent cannot resolve the FOPDT kink: keep the noise low
        # (at 1 % noise it over-estimates T by ~20 %; use "lsq" there)
        ("tangent", 0.006, 0.10),
    ])
    def test_recovers_fopdt_with_noise(self, plant, method, noise, rel):
        # noise_std relative to the response size 3.0: 1 % and 0.2 %
        st = step_test(plant, 0.0, 1.5, 600, noise_std=noise, seed=3)
        m = st.fopdt(method)
        assert m.K == pytest.approx(self.K, rel=0.02)
        assert m.T == pytest.approx(self.T, rel=rel)
        assert m.L == pytest.approx(self.L, rel=rel)

    def test_noisy_s_curve_tangent(self):
        # smooth inflection (1/(s+1)^3) with 1 % noise: the auto-smoothed tangent stays close
        plant, _ = lag3(0.01)
        st = step_test(plant, 0.0, 1.0, 1500, noise_std=0.01, seed=5)
        m = st.fopdt("tangent")
        s = 2 * math.exp(-2)
        assert m.T == pytest.approx(1 / s, rel=0.10)
        assert m.L == pytest.approx(2 - (1 - 5 * math.exp(-2)) / s, rel=0.15)

    def test_operating_point_and_negative_gain(self):
        plant = fopdt_plant(-1.5, 4.0, 7, 0.1)
        st = step_test(plant, 2.0, -0.5, 600, y0=[-3.0])  # y0 = steady state of u0 = 2
        assert np.allclose(st.y_reference, -3.0)
        m = st.fopdt("two-point")
        assert m == pytest.approx((-1.5, 4.0, 0.7), rel=0.02)
        # not starting at a steady state: the reference run removes the free response
        st2 = step_test(plant, 2.0, -0.5, 600, y0=[5.0])
        np.testing.assert_allclose(st2.y, st.y, atol=1e-12)

    def test_higher_order_tangent(self):
        # 1/(s+1)^3: the ZN tangent gives the well-known apparent L ~ 0.81, T ~ 3.7
        plant, _ = lag3(0.01)
        st = step_test(plant, 0.0, 1.0, 2000)
        m = st.fopdt("tangent")
        assert m.K == pytest.approx(1.0, rel=1e-3)
        # inflection of 1 - e^-t (1 + t + t^2/2) at t = 2, slope 2 e^-2, value 1 - 5 e^-2
        s = 2 * math.exp(-2)
        assert m.T == pytest.approx(1 / s, rel=1e-3)
        assert m.L == pytest.approx(2 - (1 - 5 * math.exp(-2)) / s, rel=1e-2)

    def test_errors(self, plant):
        with pytest.raises(ValueError, match="du"):
            step_test(plant, 0.0, 0.0, 100)
        with pytest.raises(ValueError, match="settle"):
            integ = SDPModel(a=[-1.0], b=[0.1], delay=1, dt=1.0)
            step_test(integ, 0.0, 1.0, max_samples=1024)
        t = np.arange(50.0)
        with pytest.raises(ValueError, match="no significant step response"):
            fopdt_from_step(t, np.zeros(50), 1.0)
        with pytest.raises(ValueError, match="method"):
            fopdt_from_step(t, t, 1.0, method="magic")


# ---------------------------------------------------------------------------- relay test
class TestRelay:
    def test_loop_matches_simulate(self):
        # the package's sample loop uses the same conventions as SDPModel.simulate
        plant, _ = lag3(0.05)
        u = np.sin(0.1 * np.arange(300))
        ys, us, _ = _run_loop(plant, 300, lambda k, yk: u[k], None, u[0])
        np.testing.assert_allclose(ys, plant.simulate(u), atol=1e-14)

    @pytest.mark.parametrize("h", [0.01, 0.02])
    def test_third_order_lag(self, h):
        plant, Gd = lag3(h)
        Ku_true, Pu_true = ultimate(Gd)
        # sanity: continuous 1/(s+1)^3 has Ku = 8, Pu = 2 pi / sqrt(3); ZOH lowers Ku a bit
        assert 7.5 < Ku_true < 8 and abs(Pu_true - 2 * math.pi / math.sqrt(3)) < 0.1
        Ku, Pu = relay_test(plant, 0.0, 1.0)
        assert Ku == pytest.approx(Ku_true, rel=0.05)
        assert Pu == pytest.approx(Pu_true, rel=0.05)

    def test_scaled_plant_operating_point_noise_hysteresis(self):
        # K = 3, tau = 20 s, h = 0.2 s, operating point u0 = 1 (y = 3); noise needs hysteresis
        plant, Gd = lag3(0.2, tau=20.0, K=3.0)
        Ku_true, Pu_true = ultimate(Gd)
        res = relay_test(plant, 1.0, 2.0, hysteresis=0.005, y0=[3.0] * 3, n_settle=50,
                         noise_std=0.0015, seed=1)
        assert res.y_ref == pytest.approx(3.0, abs=0.002)
        assert res.hysteresis / res.a < 0.01  # measured errors: Ku -3.5 %, Pu +1.9 %
        assert res.Ku == pytest.approx(Ku_true, rel=0.05)
        assert res.Pu == pytest.approx(Pu_true, rel=0.05)

    def test_hysteresis_point_off_axis(self):
        # with large hysteresis the oscillation is not at the phase crossover; the describing
        # function still locates the identified point G(i w) = -pi/(4d)(sqrt(a^2-eps^2) + i eps)
        plant, Gd = lag3(0.02)
        Ku_true, _ = ultimate(Gd)
        res = relay_test(plant, 0.0, 1.0, hysteresis=0.02)
        g = complex(Gd(np.exp(1j * res.wu * plant.dt)))
        assert abs(res.g_osc - g) < 0.05 * abs(g)
        assert np.angle(g) > -math.pi + 0.5 * math.asin(0.02 / res.a)  # above the -180 deg line
        assert res.Ku < Ku_true  # the known bias: lower frequency, larger |G|

    def test_reverse_acting(self):
        plant, Gd = lag3(0.02, K=-2.0)
        Ku_true, Pu_true = ultimate(-Gd)
        Ku, Pu = relay_test(plant, 0.0, -1.0)
        assert Ku < 0
        assert abs(Ku) == pytest.approx(Ku_true, rel=0.05)
        assert Pu == pytest.approx(Pu_true, rel=0.05)

    def test_fixed_length(self):
        plant, Gd = lag3(0.02)
        res = relay_test(plant, 0.0, 1.0, n_samples=4000, n_settle=100)
        Ku_true, Pu_true = ultimate(Gd)
        assert res.Pu == pytest.approx(Pu_true, rel=0.05)
        assert res.t.size == res.y.size == res.u.size == 4000
        assert np.all(res.u[:100] == 0.0)

    def test_no_oscillation_errors(self):
        plant, _ = lag3(0.02)
        # wrong sign: positive feedback, the output runs away from the relay level
        with pytest.raises(RelayTestError, match="no sustained oscillation"):
            relay_test(plant, 0.0, -1.0, max_samples=3000)
        with pytest.raises(RelayTestError, match="no sustained oscillation"):
            relay_test(plant, 0.0, 1.0, n_samples=200)
        # first-order lag, one-sample delay: only a sampling-induced chatter
        first = SDPModel(a=[-0.9], b=[0.1], delay=1, dt=1.0)
        with pytest.raises(RelayTestError, match="samples per period"):
            relay_test(first, 0.0, 1.0)
        with pytest.raises(ValueError, match="amplitude"):
            relay_test(plant, 0.0, 0.0)

    def test_coarse_sampling_warns(self):
        plant, _ = lag3(0.25)  # about 15 samples per period
        with pytest.warns(UserWarning, match="samples per period"):
            relay_test(plant, 0.0, 1.0)

    def test_tune_zn_ultimate(self):
        plant, Gd = lag3(0.01)
        Ku_true, Pu_true = ultimate(Gd)
        res = tune(plant, "zn-ultimate", "PID", du=1.0, u_max=5.0, full_output=True)
        K, Ti, Td = zn_ultimate(Ku_true, Pu_true, "PID")
        assert res.pid.kp == pytest.approx(K, rel=0.05)
        assert res.tuning.Ti == pytest.approx(Ti, rel=0.05)
        assert res.tuning.Td == pytest.approx(Td, rel=0.05)
        assert res.pid.u_max == 5.0


# ---------------------------------------------------------------------------- nonlinear SDP plant
def test_tune_on_bitumen_tank_model():
    """Smoke test on the paper's nonlinear SDP bitumen tank (Eq. 37) at y ~ 150."""
    tank = SDPModel(a=["1e-5*y[k-3]**2 - 0.00135*y[k-3] - 0.995"], b=[0.063], delay=3, dt=240.0)
    u0 = 65.5
    y0 = [150.0] * 3
    res = tune(tank, "chr-setpoint-0", "PI", u0=u0, du=5.0, y0=y0, u_min=0.0, u_max=100.0,
               full_output=True)
    assert res.model.K > 0 and res.model.T > 0 and res.model.L > 0
    pid = res.pid
    assert pid.u0 == u0 and pid.dt == 240.0
    # closed loop from the operating point to 151 degrees
    r = np.full(600, 151.0)
    ly, lu = tank.lags
    Y, U = [math.nan] + y0, [math.nan] + [u0] * lu
    for k in range(r.size):
        yk = float(tank.output(Y, U))
        uk = pid.step(r[k], yk)
        Y, U = _shifted(Y, yk), _shifted(U, uk)
    assert yk == pytest.approx(151.0, abs=0.05)
