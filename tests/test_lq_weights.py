"""LQ gains with R != 1 and scaled weights, in every gain kind, against python-control / scipy.

R = 1 hides a squared (or dropped) R: R * R == R.  Here the input weight takes several values
(0.05 .. 50) and (Q, R) several joint scalings, and each gain kind of the schedule is checked
against an independent route at a non-design point:

* ``fixed``: the design gain equals ``control.dlqr(F0, g0, Q, R)``;
* ``affine`` / ``lq`` (Eq. 30 with the frozen P): ``k = (g'Pg + R)^-1 g'P F`` with P from
  ``scipy.linalg.solve_discrete_are`` at the design point, F, g at the other point;
* ``riccati`` (per sample): the recursion converges to dlqr at the other point;
* the whole LQ problem is invariant under (Q, R) -> (cQ, cR): the same gain for every c.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from pidplus import LQ, SDPModel
from pidplus.control import GainSchedule

control = pytest.importorskip("control")

R_VALUES = [0.05, 0.5, 4.0, 50.0]


def _model(g_varies: bool) -> SDPModel:
    a = ["-1.1 + 0.2*tanh(y[k-1]/3)", 0.3]
    b = ["0.5*(1 + 0.3*tanh(y[k-1]/3))" if g_varies else 0.5, 0.2]
    return SDPModel(a=a, b=b, delay=1, dt=1.0)


def _point(p: GainSchedule, y: float, u: float) -> np.ndarray:
    Y, U = [np.nan] + [y] * 4, [np.nan] + [u] * 5
    return p.theta([float(par(Y, U)) for par in p.parameters])


def _dlqr(F, g, Q, R) -> np.ndarray:
    K, _S, _E = control.dlqr(F, g.reshape(-1, 1), Q, R)
    return np.asarray(K).ravel()


def _q(N: int) -> np.ndarray:
    return np.diag(np.linspace(0.5, 3.0, N))


@pytest.mark.parametrize("R", R_VALUES)
def test_fixed_gain_is_dlqr_at_the_design_point(R):
    m = _model(False)
    p0 = GainSchedule(m, LQ(Q=1.0, R=1.0, frozen={"y": 1.0}, scheduled=False))
    Q = _q(p0.N)
    p = GainSchedule(m, LQ(Q=Q, R=R, frozen={"y": 1.0}, scheduled=False))
    assert p.kind == "fixed"
    F, g = p.matrices(_point(p, 1.0, 0.0))
    np.testing.assert_allclose(p.k_design, _dlqr(F, g, Q, R), rtol=1e-7, atol=1e-10)
    th = _point(p, -2.0, 0.0)  # elsewhere: the same (fixed) gain
    np.testing.assert_array_equal(p.gain(th, None)[0], p.k_design)


@pytest.mark.parametrize("R", R_VALUES)
@pytest.mark.parametrize("g_varies", [False, True], ids=["affine", "lq"])
def test_scheduled_gain_is_eq30_with_the_frozen_riccati_solution(R, g_varies):
    m = _model(g_varies)
    N = GainSchedule(m, LQ(Q=1.0, R=1.0, frozen={"y": 1.0})).N
    Q = _q(N)
    p = GainSchedule(m, LQ(Q=Q, R=R, frozen={"y": 1.0}))
    assert p.kind == ("lq" if g_varies else "affine")
    F0, g0 = p.matrices(_point(p, 1.0, 0.0))
    P = scipy.linalg.solve_discrete_are(F0, g0.reshape(-1, 1), Q, np.array([[R]]))
    np.testing.assert_allclose(p.gain(_point(p, 1.0, 0.0), None)[0], _dlqr(F0, g0, Q, R), rtol=1e-7,
                               atol=1e-10)
    for y in (-4.0, 2.5):
        F, g = p.matrices(_point(p, y, 0.0))
        want = (g @ P @ F) / (g @ P @ g + R)  # Eq. (30)
        np.testing.assert_allclose(p.gain(_point(p, y, 0.0), None)[0], want, rtol=1e-8, atol=1e-11)


@pytest.mark.parametrize("R", [0.05, 4.0])
def test_per_sample_riccati_converges_to_dlqr_at_the_point(R):
    m = _model(True)
    N = GainSchedule(m, LQ(Q=1.0, R=1.0, frozen={"y": 1.0})).N
    Q = _q(N)
    p = GainSchedule(m, LQ(Q=Q, R=R, frozen={"y": 1.0}, per_sample=True, max_iter=20000, tol=1e-14))
    assert p.kind == "riccati"
    th = _point(p, -3.0, 0.0)
    F, g = p.matrices(th)
    k, _P = p.gain(th, None)
    np.testing.assert_allclose(k, _dlqr(F, g, Q, R), rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("per_sample", [False, True])
def test_joint_scaling_of_the_weights_leaves_every_gain_unchanged(per_sample):
    """J = sum x'Qx + R u^2 and c J have the same minimiser: (cQ, cR) gives the same gains."""
    m = _model(True)
    N = GainSchedule(m, LQ(Q=1.0, R=1.0, frozen={"y": 1.0})).N
    Q, R = _q(N), 2.0
    kw = dict(frozen={"y": 1.0}, per_sample=per_sample, max_iter=5000, tol=1e-14)
    ref = GainSchedule(m, LQ(Q=Q, R=R, **kw))
    pts = [_point(ref, y, 0.0) for y in (1.0, -3.0, 2.0)]
    k_ref = [ref.gain(th, None)[0] for th in pts]
    for c in (0.01, 7.0, 300.0):
        p = GainSchedule(m, LQ(Q=c * Q, R=c * R, **kw))
        for th, kr in zip(pts, k_ref, strict=True):
            np.testing.assert_allclose(p.gain(th, None)[0], kr, rtol=1e-7, atol=1e-10)
    # and R alone does matter (the test can fail): a larger R gives a smaller gain
    p = GainSchedule(m, LQ(Q=Q, R=10 * R, **kw))
    assert np.linalg.norm(p.gain(pts[1], None)[0]) < np.linalg.norm(k_ref[1])
