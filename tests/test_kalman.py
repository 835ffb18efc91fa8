"""KF/FIS of the RW/IRW regression (pidplus.ident._kalman) against statsmodels' state-space smoother."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pidplus.ident._kalman import dlr, dlropt, loglik

sm_mlemodel = pytest.importorskip("statsmodels.tsa.statespace.mlemodel")


class _TVPReg(sm_mlemodel.MLEModel):
    """The same model (M1-M2) in statsmodels: known initial state, no free parameters."""

    def __init__(self, y, X, nvr, sigma2, a0, P0, tvp="RW", burn=0, full_noise=False):
        k = X.shape[1]
        p = k if tvp == "RW" else 2 * k
        super().__init__(y, k_states=p, k_posdef=p if full_noise else k, loglikelihood_burn=burn)
        self.ssm.initialize_known(np.asarray(a0, float), np.asarray(P0, float) * sigma2)
        Zt = np.zeros((1, p, len(y)))
        T = np.zeros((p, p))
        R = np.zeros((p, k))
        for i in range(k):
            if tvp == "RW":
                Zt[0, i] = X[:, i]
                T[i, i] = 1.0
                R[i, i] = 1.0
            else:
                Zt[0, 2 * i] = X[:, i]
                T[2 * i, 2 * i] = T[2 * i, 2 * i + 1] = T[2 * i + 1, 2 * i + 1] = 1.0
                R[2 * i + 1, i] = 1.0
        self["design"] = Zt
        self["transition"] = T
        self["obs_cov"] = np.array([[sigma2]])
        if full_noise:  # the caller sets a full (time-varying) state_cov
            return
        self["selection"] = R
        self["state_cov"] = np.diag(nvr) * sigma2

    def update(self, params, **kwargs):  # no free parameters
        return params

    @property
    def start_params(self):
        return np.array([])

    @property
    def param_names(self):
        return []


def _data(N=600, k=2, seed=0, gaps=True):
    rng = np.random.default_rng(seed)
    X = np.column_stack([rng.normal(size=N), 1.0 + 0.5 * rng.normal(size=N)][:k])
    theta = np.cumsum(rng.normal(scale=0.05, size=(N, k)), axis=0) + np.arange(1, k + 1)
    y = (X * theta).sum(axis=1) + rng.normal(scale=0.2, size=N)
    if gaps:
        y[50:65] = np.nan  # a block of missing samples
        y[rng.choice(np.arange(100, N), 20, replace=False)] = np.nan  # and scattered ones
    return y, X, theta


@pytest.mark.parametrize("tvp", ["RW", "IRW"])
@pytest.mark.parametrize("gaps", [False, True])
def test_filter_smoother_match_statsmodels(tvp, gaps):
    y, X, _ = _data(gaps=gaps)
    k = X.shape[1]
    p = k if tvp == "RW" else 2 * k
    nvr = np.array([0.05, 0.2]) if tvp == "RW" else np.array([1e-3, 5e-3])
    sigma2 = 0.04
    a0 = np.linspace(0.5, 1.5, p)
    P0 = np.eye(p) * 10.0 + 0.5  # a full (non-diagonal) prior covariance
    ref = _TVPReg(y, X, nvr, sigma2, a0, P0, tvp=tvp).ssm.smooth()
    ours = dlr(X, y, nvr, tvp=tvp, sigma2=sigma2, a0=a0, P0=P0)
    np.testing.assert_allclose(ours.states_filtered, ref.filtered_state.T, rtol=0, atol=1e-8)
    np.testing.assert_allclose(ours.states_smoothed, ref.smoothed_state.T, rtol=0, atol=1e-8)
    np.testing.assert_allclose(ours.cov_smoothed, ref.smoothed_state_cov.transpose(2, 0, 1),
                               rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(ours.cov_predicted[1:], ref.predicted_state_cov.transpose(2, 0, 1)[1:-1],
                               rtol=1e-8, atol=1e-12)
    obs = np.isfinite(y)
    np.testing.assert_allclose(ours.innovations[obs], ref.forecasts_error[0, obs], atol=1e-8)
    np.testing.assert_allclose(ours.innovation_var[obs], ref.forecasts_error_cov[0, 0, obs], rtol=1e-8)
    assert np.all(np.isnan(ours.innovations[~obs]))
    assert ours.llf == pytest.approx(float(ref.llf_obs.sum()), rel=0, abs=1e-8)


def test_concentrated_likelihood_matches_statsmodels_at_sigma2_hat():
    """(L3) equals statsmodels' llf evaluated at the concentrated sigma^2 (L1), with the diffuse
    default prior and the same burn-in."""
    y, X, _ = _data(gaps=True)
    nvr = np.array([0.02, 0.1])
    ours = dlr(X, y, nvr)  # diffuse prior 1e6/mean(x^2), burn = 2 states
    P0_norm = np.diag(1e6 / np.nanmean(X**2, axis=0))
    ref = _TVPReg(y, X, nvr, ours.sigma2, np.zeros(2), P0_norm, burn=2).ssm.smooth()
    assert ours.llf == pytest.approx(float(ref.llf_obs[2:].sum()), abs=1e-7)
    assert loglik(X, y, nvr) == pytest.approx(ours.llf, abs=1e-9)
    np.testing.assert_allclose(ours.states_smoothed, ref.smoothed_state.T, atol=1e-8)
    # sigma2_hat is the ML estimate: statsmodels' llf is lower at any other sigma2
    for fac in (0.9, 1.1):
        other = _TVPReg(y, X, nvr, ours.sigma2 * fac, np.zeros(2), P0_norm, burn=2).ssm.smooth()
        assert float(other.llf_obs[2:].sum()) < ours.llf


def test_missing_samples_get_prediction_only():
    y, X, _ = _data(gaps=True)
    res = dlr(X, y, [0.05, 0.2])
    gap = np.arange(50, 65)
    # RW: the filtered state stays at its last value, its covariance grows by Q each step
    np.testing.assert_allclose(res.states_filtered[gap], np.repeat(res.states_filtered[[49]], 15, 0))
    dP = np.diff(res.cov_filtered[gap][:, [0, 1], [0, 1]], axis=0)
    np.testing.assert_allclose(dP, np.broadcast_to(np.array([0.05, 0.2]) * res.sigma2, dP.shape))
    assert res.nobs == np.isfinite(y).sum() - 2


def test_zero_nvr_is_ordinary_least_squares():
    y, X, _ = _data(gaps=True)
    rng = np.random.default_rng(1)
    y = X @ np.array([0.7, -1.3]) + rng.normal(scale=0.1, size=y.size)
    y[::17] = np.nan
    res = dlr(X, y, 0.0)
    ok = np.isfinite(y)
    ols = np.linalg.lstsq(X[ok], y[ok], rcond=None)[0]
    np.testing.assert_allclose(res.params_smoothed, np.broadcast_to(ols, res.params_smoothed.shape),
                               atol=1e-6)
    cov = np.linalg.inv(X[ok].T @ X[ok]) * res.sigma2
    np.testing.assert_allclose(res.se_smoothed[0], np.sqrt(np.diag(cov)), rtol=1e-4)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), lognvr=st.floats(-6, 1), irw=st.booleans())
def test_property_smoother_is_consistent(seed, lognvr, irw):
    """Smoothed covariances never exceed filtered ones; the last smoothed state is the filtered one;
    the likelihood-only path agrees with the full filter."""
    y, X, _ = _data(N=200, seed=seed, gaps=True)
    tvp = "IRW" if irw else "RW"
    res = dlr(X, y, 10.0**lognvr, tvp=tvp)
    v_f = np.diagonal(res.cov_filtered, axis1=1, axis2=2)
    v_s = np.diagonal(res.cov_smoothed, axis1=1, axis2=2)
    assert np.all(v_s <= v_f * (1 + 1e-9) + 1e-12)
    np.testing.assert_allclose(res.states_smoothed[-1], res.states_filtered[-1])
    assert loglik(X, y, 10.0**lognvr, tvp=tvp) == pytest.approx(res.llf, rel=1e-9, abs=1e-8)


def test_dlropt_recovers_nvr_roughly():
    rng = np.random.default_rng(3)
    N = 3000
    x = 1.0 + rng.normal(size=N)
    sigma = 0.3
    nvr_true = 0.01
    theta = np.cumsum(rng.normal(scale=sigma * np.sqrt(nvr_true), size=N))
    y = theta * x + rng.normal(scale=sigma, size=N)
    nvr = dlropt(x, y)
    assert 0.3 * nvr_true < nvr[0] < 3 * nvr_true
    # a constant parameter: the ML NVR goes to (near) the lower bound
    y2 = 2.0 * x + rng.normal(scale=sigma, size=N)
    assert dlropt(x, y2)[0] < 1e-6
    # several free NVRs at once; a fixed one is kept
    X = np.column_stack([x, rng.normal(size=N)])
    y3 = theta * X[:, 0] + 0.5 * X[:, 1] + rng.normal(scale=sigma, size=N)
    nv = dlropt(X, y3, fixed={1: 0.0})
    assert nv[1] == 0.0 and 0.2 * nvr_true < nv[0] < 5 * nvr_true
    nv2 = dlropt(X, y3)
    assert 0.2 * nvr_true < nv2[0] < 5 * nvr_true and nv2[1] < 1e-4


def test_bad_input_is_rejected():
    y, X, _ = _data()
    with pytest.raises(ValueError, match="shape"):
        dlr(X, y[:-1], 0.1)
    with pytest.raises(ValueError, match="inf"):
        dlr(X, np.where(np.arange(y.size) == 3, np.inf, y), 0.1)
    with pytest.raises(ValueError, match="NVR"):
        dlr(X, y, -1.0)
    with pytest.raises(ValueError, match="tvp"):
        dlr(X, y, 0.1, tvp="AR")


@pytest.mark.slow  # ~35 s of statsmodels fits
def test_time_varying_spacing_matches_statsmodels():
    """Unequal steps (spacing): RW Q = NVR h, IRW T = [[1, h], [0, 1]], Q = NVR [[h^3/3, h^2/2],
    [h^2/2, h]]; statsmodels with the same time-varying matrices; h = 0 freezes the parameter."""
    y, X, _ = _data(gaps=True)
    N = y.size
    rng = np.random.default_rng(7)
    h = rng.exponential(size=N)
    h[rng.choice(N, 100, replace=False)] = 0.0
    nvr = np.array([0.05, 0.2])
    sigma2 = 0.04
    for tvp in ("RW", "IRW"):
        p = 2 if tvp == "RW" else 4
        a0 = np.zeros(p)
        P0 = np.eye(p) * 10.0
        mod = _TVPReg(y, X, nvr, sigma2, a0, P0, tvp=tvp, full_noise=True)
        T = np.zeros((p, p, N))
        Q = np.zeros((p, p, N))
        for i in range(2):
            if tvp == "RW":
                T[i, i] = 1.0
                Q[i, i] = nvr[i] * h
            else:
                s = 2 * i
                T[s, s] = T[s + 1, s + 1] = 1.0
                T[s, s + 1] = h
                Q[s, s] = nvr[i] * h**3 / 3
                Q[s, s + 1] = Q[s + 1, s] = nvr[i] * h**2 / 2
                Q[s + 1, s + 1] = nvr[i] * h
        # statsmodels' T[t], Q[t] act on the step t -> t+1; ours on t-1 -> t
        mod.ssm["transition"] = np.concatenate([T[:, :, 1:], T[:, :, -1:]], axis=2)
        mod.ssm["selection"] = np.eye(p)
        mod.ssm["state_cov"] = np.concatenate([Q[:, :, 1:], Q[:, :, -1:]], axis=2) * sigma2
        ref = mod.ssm.smooth()
        ours = dlr(X, y, nvr, tvp=tvp, sigma2=sigma2, a0=a0, P0=P0, spacing=h)
        np.testing.assert_allclose(ours.states_smoothed, ref.smoothed_state.T, atol=1e-8)
        np.testing.assert_allclose(ours.cov_smoothed, ref.smoothed_state_cov.transpose(2, 0, 1),
                                   rtol=1e-7, atol=1e-11)
        assert ours.llf == pytest.approx(float(ref.llf_obs.sum()), abs=1e-8)
        frozen = np.flatnonzero(h[1:] == 0.0) + 1
        np.testing.assert_allclose(ours.params_smoothed[frozen], ours.params_smoothed[frozen - 1],
                                   atol=1e-10)
        assert loglik(X, y, nvr, tvp=tvp, spacing=h) == pytest.approx(dlr(X, y, nvr, tvp=tvp,
                                                                          spacing=h).llf, abs=1e-9)


@pytest.mark.parametrize("tvp", ["RW", "IRW", ["RW", "IRW"]])
def test_smoother_equals_dlr_bit_for_bit(tvp):
    """The set-up-once smoother of the inner back-fitting sweeps gives dlr's smoothed parameters."""
    from pidplus.ident._kalman import Smoother

    rng = np.random.default_rng(7)
    k = 2 if isinstance(tvp, list) else 1
    N = 800
    X = rng.normal(size=(N, k)).squeeze()
    X[[3, 400]] = np.nan  # a missing regressor is a missing sample too
    h = np.abs(rng.normal(size=N))
    h[::5] = 0.0
    for spacing in (None, h):
        sm = Smoother(X, 0.02, tvp, spacing=spacing)
        gap = rng.random(N) < 0.05
        for i in range(6):  # the same object on new observations: new and repeated missing samples
            y = rng.normal(size=N)
            y[gap if i % 3 else rng.random(N) < 0.05] = np.nan
            ref = dlr(X, y, 0.02, tvp, spacing=spacing).params_smoothed
            np.testing.assert_array_equal(sm.params(y), ref)
            np.testing.assert_array_equal(sm.params(y, check=False), ref)
    with pytest.raises(ValueError, match="inf"):
        sm.params(np.r_[np.inf, np.zeros(N - 1)])
    with pytest.raises(ValueError, match="shape"):
        sm.params(np.zeros(N + 1))
