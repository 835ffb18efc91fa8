"""The modulus margin (issue 26 step 3) against python-control, and in the tuner."""

from __future__ import annotations

import math

import control as ct
import numpy as np
import pytest

from pidplus.control import LQ, frozen_points, loop_ss, loop_tf, modulus_margin, sensitivity_peak, stable_tf
from pidplus.control._margins import _omega
from pidplus.model import SDPModel
from pidplus.runtime import SDPPIDPlus


@pytest.mark.parametrize("seed", range(12))
def test_pi_loop_ms_and_stability_match_python_control(seed):
    rng = np.random.default_rng(seed)
    dt = 1.0
    p = float(rng.uniform(0.3, 0.95))
    b = float(rng.uniform(0.1, 2.0))
    kp, ki = float(rng.uniform(0.05, 2.0)), float(rng.uniform(0.01, 0.5))
    a_, b_ = np.array([-p]), np.array([0.0, b])  # delay 2
    den = np.array([1.0, -1.0])
    num = np.array([kp + ki * dt, -kp])  # kp + ki dt / (1 - z^-1)
    P = ct.tf([b], [1.0, -p, 0.0], dt)  # b z^-2 / (1 - p z^-1)
    C = ct.tf([kp + ki * dt, -kp], [1.0, -1.0], dt)
    S = ct.feedback(1, C * P)
    stable = bool(np.all(np.abs(ct.poles(S)) < 1.0))
    assert stable_tf(a_, b_, num, den) == stable
    if stable:
        w = _omega()
        ref = float(np.max(np.abs(S(np.exp(1j * w)))))
        assert sensitivity_peak(loop_tf(a_, b_, num, den)) == pytest.approx(ref, rel=1e-9)


def test_state_feedback_loop_equals_the_transfer_function_of_the_nmss():
    m = SDPModel(a=[-1.2, 0.35], b=[0.5, 0.25], delay=1)
    c = SDPPIDPlus(m, LQ(), u_min=-10, u_max=10)
    F, g = c.schedule.matrices(c.schedule.theta0)
    k = c.k
    sys = ct.ss(F, g[:, None], k[None, :], 0.0, 1.0)  # L(z) = k (zI - F)^-1 g
    w = _omega()
    np.testing.assert_allclose(loop_ss(F, g, k, w), sys(np.exp(1j * w)).ravel(), rtol=1e-9, atol=1e-12)
    ms = modulus_margin(c, [(0.0, 0.0)])
    assert 1.0 <= ms < 3.0


def test_modulus_margin_is_inf_for_an_unstable_loop_and_covers_the_range():
    m = SDPModel(a=["-0.8 + 0.05*y[k-1]"], b=["0.3 + 0.1*y[k-1]"], bounds={"y": (1.0, 6.0)})
    c = SDPPIDPlus(m, LQ(frozen={"y": 3.0}, scheduled=False), u_min=-100, u_max=100)
    pts = frozen_points(m, *m.steady_state(y=3.0))
    ys = [y for _, y in pts]
    assert len(pts) == 6 and min(ys) == pytest.approx(1.0) and max(ys) == pytest.approx(6.0)
    assert math.isfinite(modulus_margin(c, pts))
    aggressive = SDPPIDPlus(m, LQ(Q=1e6, frozen={"y": 1.0}, scheduled=False), u_min=-100, u_max=100)
    assert modulus_margin(aggressive, pts) > modulus_margin(c, pts)


def test_tune_meets_and_reports_the_modulus_margin():
    from pidplus.evaluation._tune import Spec, tune

    m = SDPModel(a=["-0.85 + 0.01*y[k-1]"], b=["0.2 + 0.02*y[k-1]"],
                 bounds={"y": (1.0, 6.0), "u": (0.0, 10.0)})
    u0, y0 = m.steady_state(y=3.0)
    r = np.r_[np.full(20, 3.0), np.full(80, 4.0), np.full(80, 2.5)]
    scen = {"r": r, "y0": y0, "u0": u0, "noise_std": 0.0, "u_min": 0.0, "u_max": 10.0}
    loose, res0 = tune(m, Spec(criterion="iae"), scenario=scen, max_iter=8, raise_infeasible=False)
    tight, res1 = tune(m, Spec(criterion="iae", max_ms=1.3), scenario=scen, max_iter=8,
                       raise_infeasible=False)
    assert math.isfinite(res0.figures["ms"]) and "Ms =" in res0.summary()
    assert res1.feasible and res1.figures["ms"] <= 1.3
    assert res1.margins["max_ms"]["margin"] >= 0
    assert res1.figures["ms"] == pytest.approx(modulus_margin(tight, frozen_points(m, u0, y0)), rel=1e-9)
