"""The one-state filter-smoother (p = 1: every SDP back-fitting) against statsmodels and a closed form.

tests/test_kalman.py checks the general kernels against statsmodels with two regressors; the scalar
kernel of one RW parameter (``_kf_fis_scalar``, and the cached-gain path of ``Smoother.params``)
is compared there only with ``dlr`` -- two copies of the same equations.  Here it is checked on
its own against statsmodels' smoother (equal and unequal steps, missing samples, the diffuse
default prior of ``Smoother``) and against the two-sample smoother written out by hand.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_kalman import _TVPReg

from pidplus.ident._kalman import DIFFUSE, Smoother, dlr

pytest.importorskip("statsmodels.tsa.statespace.mlemodel")


def _case(seed: int, N: int = 400, gaps: bool = True):
    rng = np.random.default_rng(seed)
    x = 1.0 + 0.7 * rng.normal(size=N)
    theta = 2.0 + np.cumsum(rng.normal(scale=0.05, size=N))
    y = x * theta + rng.normal(scale=0.2, size=N)
    if gaps:
        y[40:52] = np.nan
        y[rng.choice(np.arange(60, N), 15, replace=False)] = np.nan
    return x, y, rng


def _statsmodels(x, y, nvr, a0, P0, h=None):
    """statsmodels' smoothed state of theta_t = theta_(t-1) + w_t (Var w_t = nvr h_t), y = x theta + e."""
    N = y.size
    mod = _TVPReg(y, x[:, None], np.array([nvr]), 1.0, np.array([a0]), np.array([[P0]]), full_noise=True)
    q = nvr * (np.ones(N) if h is None else h)
    mod.ssm["selection"] = np.eye(1)
    # statsmodels' Q[t] acts on the step t -> t+1, ours on t-1 -> t
    mod.ssm["state_cov"] = np.concatenate([q[1:], q[-1:]])[None, None, :]
    return mod.ssm.smooth()


@pytest.mark.parametrize("gaps", [False, True])
@pytest.mark.parametrize("spaced", [False, True])
def test_one_state_dlr_matches_statsmodels(gaps, spaced):
    x, y, rng = _case(1, gaps=gaps)
    h = rng.exponential(size=y.size) if spaced else None
    if h is not None:
        h[::7] = 0.0  # tied states
    nvr, a0, P0 = 0.03, 0.5, 10.0
    ref = _statsmodels(x, y, nvr, a0, P0, h)
    ours = dlr(x, y, nvr, sigma2=1.0, a0=[a0], P0=P0, spacing=h)
    assert ours.states_smoothed.shape == (y.size, 1)  # one state: the scalar kernel
    np.testing.assert_allclose(ours.states_filtered[:, 0], ref.filtered_state[0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(ours.states_smoothed[:, 0], ref.smoothed_state[0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(ours.cov_smoothed[:, 0, 0], ref.smoothed_state_cov[0, 0], rtol=1e-9)


def test_smoother_params_match_statsmodels_on_repeated_calls():
    """``Smoother.params`` with its default diffuse prior, run on several observation vectors: the
    first call runs the kernel, the next ones reuse its gains (the same missing samples), a call
    with other missing samples runs the kernel again -- each equals statsmodels."""
    x, y, rng = _case(2)
    nvr = 0.02
    sm = Smoother(x, nvr)
    P0 = DIFFUSE / float(np.mean(x * x))
    ys = [y, y + rng.normal(scale=0.3, size=y.size), np.where(np.arange(y.size) % 9 == 0, np.nan, y)]
    ys[1][np.isnan(y)] = np.nan  # the same missing samples as y: the cached-gain path
    for yy in ys:
        got = sm.params(yy)[:, 0]
        ref = _statsmodels(x, yy, nvr, 0.0, P0).smoothed_state[0]
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-7 * np.max(np.abs(ref)))


def test_two_samples_closed_form():
    """N = 2 by hand: filter (KF1-KF5) then one smoother step a_0|1 = a_0 + (P_0/P_1|0)(a_1 - a_1|0)."""
    x = np.array([1.5, -0.8])
    y = np.array([2.0, 0.7])
    q, a0, P0 = 0.4, 0.3, 2.0
    # t = 0: no prediction (the prior is a_0|-1)
    f0 = 1.0 + x[0] * P0 * x[0]
    a_f0 = a0 + P0 * x[0] / f0 * (y[0] - x[0] * a0)
    P_f0 = P0 - P0 * x[0] * x[0] * P0 / f0
    # t = 1
    a_p1, P_p1 = a_f0, P_f0 + q
    f1 = 1.0 + x[1] * P_p1 * x[1]
    a_f1 = a_p1 + P_p1 * x[1] / f1 * (y[1] - x[1] * a_p1)
    P_f1 = P_p1 - P_p1 * x[1] * x[1] * P_p1 / f1
    A = P_f0 / P_p1  # (FIS1) divides by the prediction covariance of the NEXT sample
    a_s0 = a_f0 + A * (a_f1 - a_p1)
    P_s0 = P_f0 + A * (P_f1 - P_p1) * A
    res = dlr(x, y, q, sigma2=1.0, a0=[a0], P0=P0)
    np.testing.assert_allclose(res.states_smoothed[:, 0], [a_s0, a_f1], rtol=1e-14)
    np.testing.assert_allclose(res.cov_smoothed[:, 0, 0], [P_s0, P_f1], rtol=1e-13)
    np.testing.assert_allclose(Smoother(x, q).params(y)[:, 0],
                               dlr(x, y, q, sigma2=1.0).states_smoothed[:, 0], rtol=0, atol=0)
