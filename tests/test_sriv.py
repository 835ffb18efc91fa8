"""Tests of pidplus.ident._sriv (SRIV / RIVBJ, Section 2.2 of the paper; Young 2011, Chapter 7)."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import lfilter

from pidplus.ident import IdentificationWarning, IdentInputError, SRIVResult, check_io, sriv
from pidplus.ident._validate import check_orders, min_samples_for

_ROOT = Path(__file__).resolve().parents[1]
# ../shared/data from the project root (a worktree one level deeper also finds it)
_CAND = [p / "shared" / "data" for p in (_ROOT.parent, _ROOT.parent.parent)]
DATA = next((p for p in _CAND if p.is_dir()),
            _ROOT.parent / "shared" / "data")


def _random_system(rng: np.random.Generator, n: int, m: int, delay: int) -> tuple[np.ndarray, np.ndarray]:
    """Random stable A (poles of modulus 0.3..0.9) and B with a nonzero leading coefficient."""
    poles: list[complex] = []
    while len(poles) < n:
        r = rng.uniform(0.3, 0.9)
        if n - len(poles) >= 2 and rng.random() < 0.5:
            ang = rng.uniform(0.2, 2.5)
            poles += [r * np.exp(1j * ang), r * np.exp(-1j * ang)]
        else:
            poles.append(r * rng.choice([-1.0, 1.0]))
    a = np.real(np.poly(poles))[1:] if n else np.zeros(0)
    b = rng.uniform(0.5, 1.5, m) * rng.choice([-1.0, 1.0], m)
    return a, b


def _simulate(a: np.ndarray, b: np.ndarray, delay: int, u: np.ndarray) -> np.ndarray:
    return lfilter(np.concatenate((np.zeros(delay), b)), np.concatenate(([1.0], a)), u)


def _prbs(rng: np.random.Generator, n_obs: int, hold: int = 5) -> np.ndarray:
    return np.repeat(rng.choice([-1.0, 1.0], n_obs // hold + 1), hold)[:n_obs]


# ---------------------------------------------------------------------------------------------
# noise-free: exact
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "n, m, delay", [(1, 1, 1), (1, 1, 3), (2, 2, 1), (2, 1, 2), (3, 2, 1), (3, 3, 2), (2, 3, 4), (0, 2, 1)]
)
def test_noise_free_exact(n: int, m: int, delay: int) -> None:
    rng = np.random.default_rng(100 + 10 * n + m + delay)
    a, b = _random_system(rng, n, m, delay)
    u = rng.standard_normal(600)
    y = _simulate(a, b, delay, u)
    res = sriv(u, y, n, m, delay)
    np.testing.assert_allclose(res.a, a, atol=1e-8)
    np.testing.assert_allclose(res.b, b, atol=1e-8)
    assert res.converged and not res.warnings
    assert res.rt2 == pytest.approx(1.0, abs=1e-10)
    np.testing.assert_allclose(res.fitted, y, atol=1e-8)


@pytest.mark.parametrize("n, m, delay", [(1, 1, 3), (2, 2, 1), (3, 2, 2)])
def test_noise_free_exact_with_offset_not_at_rest(n: int, m: int, delay: int) -> None:
    """DC level and a record that does not start at rest: still exact (transient absorbed)."""
    rng = np.random.default_rng(7 + n)
    a, b = _random_system(rng, n, m, delay)
    u_full = 2.0 + rng.standard_normal(900)
    y = _simulate(a, b, delay, u_full)[300:] + 5.0
    u = u_full[300:]
    res = sriv(u, y, n, m, delay, offset=True)
    np.testing.assert_allclose(res.a, a, atol=1e-8)
    np.testing.assert_allclose(res.b, b, atol=1e-8)
    assert res.offset == pytest.approx(5.0, abs=1e-7)
    assert res.rt2 == pytest.approx(1.0, abs=1e-10)
    assert res.param_names[-1] == "offset"


# ---------------------------------------------------------------------------------------------
# noisy data: within a few standard errors
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(6))
def test_white_noise_within_standard_errors(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n, m, delay = int(rng.integers(1, 4)), int(rng.integers(1, 4)), int(rng.integers(1, 4))
    a, b = _random_system(rng, n, m, delay)
    u = rng.standard_normal(3000)
    x = _simulate(a, b, delay, u)
    y = x + 0.3 * x.std() * rng.standard_normal(u.size)
    res = sriv(u, y, n, m, delay)
    assert res.converged
    z = (res.params - np.concatenate((a, b))) / res.bse
    assert np.all(np.abs(z) < 4.5), z


def test_coloured_noise_sriv_consistent_rivbj_within_standard_errors() -> None:
    rng = np.random.default_rng(11)
    a, b = np.array([-1.5, 0.7]), np.array([1.0, 0.5])
    u = rng.standard_normal(4000)
    x = _simulate(a, b, 1, u)
    xi = lfilter([1.0, 0.5], [1.0, -0.85], rng.standard_normal(u.size))  # ARMA(1, 1) noise
    y = x + 0.3 * x.std() / xi.std() * xi
    theta = np.concatenate((a, b))
    rs = sriv(u, y, 2, 2, 1)
    assert rs.converged
    # SRIV stays consistent under coloured noise (IV), only less efficient
    assert np.all(np.abs(rs.params - theta) < 8 * rs.bse)
    np.testing.assert_allclose(rs.params, theta, atol=0.08)
    rb = sriv(u, y, 2, 2, 1, method="rivbj", p=1, q=1)
    assert rb.converged and rb.method == "rivbj"
    assert np.all(np.abs((rb.params - theta) / rb.bse) < 4.5)
    assert rb.noise_ar[1] == pytest.approx(-0.85, abs=0.05)
    assert rb.noise_ma[1] == pytest.approx(0.5, abs=0.1)
    assert rb.bse[0] < rs.bse[0]  # the noise model buys efficiency
    assert "RIVBJ" in rb.summary() and "Noise ARMA" in rb.summary()


def test_covariance_matches_monte_carlo_spread() -> None:
    """The estimated covariance agrees with the empirical spread (within a factor 1.5)."""
    rng = np.random.default_rng(2024)
    a, b, delay = np.array([-1.2, 0.5]), np.array([0.8, 0.4]), 2
    reps, n_obs = 150, 800
    est, var_hat = [], []
    for _ in range(reps):
        u = _prbs(rng, n_obs, 3)
        x = _simulate(a, b, delay, u)
        y = x + 0.25 * rng.standard_normal(n_obs)
        res = sriv(u, y, 2, 2, delay)
        est.append(res.params)
        var_hat.append(np.diag(res.cov))
    est_a = np.array(est)
    emp_var = est_a.var(axis=0, ddof=1)
    mean_var = np.mean(var_hat, axis=0)
    ratio = emp_var / mean_var
    assert np.all((ratio > 1 / 1.5) & (ratio < 1.5)), ratio
    # and unbiased to within the Monte Carlo error
    bias = est_a.mean(axis=0) - np.concatenate((a, b))
    assert np.all(np.abs(bias) < 4 * np.sqrt(emp_var / reps))


def _naive_sriv(u: np.ndarray, y: np.ndarray, n: int, m: int, delay: int, iters: int = 30):
    """Textbook SRIV (Young 2011, Section 7.3) with explicit loops, for cross-checking."""
    lag = max(n, delay + m - 1)

    def regressors(ys: np.ndarray, us: np.ndarray) -> np.ndarray:
        rows = []
        for k in range(lag, len(ys)):
            rows.append([-ys[k - i] for i in range(1, n + 1)] + [us[k - delay - j] for j in range(m)])
        return np.array(rows)

    phi = regressors(y, u)
    theta = np.linalg.lstsq(phi, y[lag:], rcond=None)[0]
    for _ in range(iters):
        den = np.concatenate(([1.0], theta[:n]))
        num = np.concatenate((np.zeros(delay), theta[n:]))
        x = lfilter(num, den, u)
        yf, uf, xf = (lfilter([1.0], den, s) for s in (y, u, x))
        phi_f = regressors(yf, uf)
        z_f = regressors(xf, uf)
        theta = np.linalg.solve(z_f.T @ phi_f, z_f.T @ yf[lag:])
    den = np.concatenate(([1.0], theta[:n]))
    num = np.concatenate((np.zeros(delay), theta[n:]))
    e = y - lfilter(num, den, u)
    sigma2 = e @ e / (len(y) - n - m)
    return theta, sigma2 * np.linalg.inv(z_f.T @ z_f)


def test_agrees_with_textbook_implementation() -> None:
    rng = np.random.default_rng(5)
    a, b, delay = np.array([-0.7]), np.array([0.5, -0.3]), 2
    u = _prbs(rng, 3000, 4)
    x = _simulate(a, b, delay, u)
    y = x + 0.2 * x.std() * rng.standard_normal(u.size)
    res = sriv(u, y, 1, 2, delay, tol=1e-10, max_iter=100)
    theta, cov = _naive_sriv(u, y, 1, 2, delay)
    assert np.all(np.abs(res.params - theta) < 0.05 * res.bse)
    np.testing.assert_allclose(res.cov, cov, rtol=0.02)


def test_criteria_match_direct_computation() -> None:
    rng = np.random.default_rng(9)
    u = _prbs(rng, 2000, 5)
    x = _simulate(np.array([-0.9]), np.array([0.063]), 3, u)
    y = x + 0.07 * x.std() * rng.standard_normal(u.size) + 1.5
    res = sriv(u, y, 1, 1, 3, offset=True)
    e = y - res.fitted
    np.testing.assert_allclose(res.resid, e)
    assert res.rt2 == pytest.approx(1.0 - np.var(e) / np.var(y), rel=1e-12)
    n_p = res.params.size
    assert res.sigma2 == pytest.approx(e @ e / (y.size - n_p), rel=1e-12)
    tf = res.params[:2]
    nevn = np.mean(np.diag(res.cov)[:2] / tf**2)
    assert res.yic == pytest.approx(math.log(np.var(e) / np.var(y)) + math.log(nevn), rel=1e-12)
    assert res.bse == pytest.approx(np.sqrt(np.diag(res.cov)))
    llf = -0.5 * y.size * (math.log(2 * math.pi * np.mean(e**2)) + 1)
    assert res.aic == pytest.approx(-2 * llf + 2 * n_p, rel=1e-12)
    assert res.bic == pytest.approx(-2 * llf + n_p * math.log(y.size), rel=1e-12)
    assert res.y_sim is res.fitted


# ---------------------------------------------------------------------------------------------
# result object, model round trip
# ---------------------------------------------------------------------------------------------


def test_result_api_summary_simulate_and_to_model() -> None:
    rng = np.random.default_rng(3)
    u = 5.0 + _prbs(rng, 1500, 4)
    x = _simulate(np.array([0.2836]), np.array([192.0957]), 3, u)
    y = x + 0.05 * x.std() * rng.standard_normal(u.size) + 20.0
    res = sriv(u, y, 1, 1, 3, offset=True, dt=0.5)
    assert isinstance(res, SRIVResult)
    assert res.triad == (1, 1, 3) and res.param_names == ["a1", "b3", "offset"]
    text = res.summary()
    for token in ("a1", "b3", "offset", "R_T^2", "YIC", "AIC", "BIC", "std err"):
        assert token in text
    assert "SRIVResult" in repr(res)
    assert res.stable and res.poles.shape == (1,)
    # simulate: steady start, measured initial outputs
    sim = res.simulate(u, u0="first")
    assert sim[0] == pytest.approx(res.dcgain * u[0] + res.offset)
    # to_model: SDPModel with the difference-equation offset A(1) c, identical simulation
    from pidplus.model import SDPModel

    mdl = res.to_model()
    assert isinstance(mdl, SDPModel)
    assert (mdl.n, mdl.m, mdl.delay, mdl.dt) == (1, 1, 3, 0.5)
    assert mdl.is_linear
    ly = mdl.lags[0]
    for y0 in (y[:ly], y[:3]):
        np.testing.assert_allclose(mdl.simulate(u, y0=y0), res.simulate(u, y0=y0), rtol=1e-12, atol=1e-9)
    assert mdl.to_dict()["identification"]["triad"] == [1, 1, 3]
    assert res.to_model(dt=2.0).dt == 2.0


def test_simulate_input_errors() -> None:
    rng = np.random.default_rng(0)
    u = rng.standard_normal(300)
    res = sriv(u, _simulate(np.array([-0.5]), np.array([1.0]), 1, u), 1, 1, 1)
    with pytest.raises(IdentInputError):
        res.simulate(np.ones((3, 2)))
    with pytest.raises(IdentInputError):
        res.simulate([1.0, np.nan])
    with pytest.raises(ValueError, match="u0"):
        res.simulate(u, u0="last")
    with pytest.raises(ValueError, match="y0"):
        res.simulate(u, y0=[])


# ---------------------------------------------------------------------------------------------
# warnings: unstable model, non-convergence
# ---------------------------------------------------------------------------------------------


def test_unstable_estimate_is_reflected_and_reported() -> None:
    rng = np.random.default_rng(1)
    u = rng.standard_normal(200)
    y = _simulate(np.array([-1.02]), np.array([1.0]), 1, u)  # an unstable plant (pole 1.02)
    with pytest.warns(IdentificationWarning, match="unit circle"):
        res = sriv(u, y, 1, 1, 1)
    assert any("final denominator estimate is unstable" in w for w in res.warnings)
    assert res.stabilized and res.stable
    assert abs(res.a[0]) < 1.0
    assert any("outside the unit circle" in w for w in res.warnings)


def test_non_convergence_is_reported() -> None:
    rng = np.random.default_rng(2)
    u = rng.standard_normal(1000)
    x = _simulate(np.array([-1.5, 0.7]), np.array([1.0, 0.5]), 1, u)
    y = x + 0.5 * x.std() * rng.standard_normal(u.size)
    with pytest.warns(IdentificationWarning, match="did not converge"):
        res = sriv(u, y, 2, 2, 1, max_iter=1)
    assert not res.converged and res.n_iter == 1
    assert "NOT converged" in res.summary()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        quiet = sriv(u, y, 2, 2, 1, max_iter=1, warn=False)
    assert not quiet.converged and quiet.warnings


# ---------------------------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------------------------


def test_check_io_errors() -> None:
    u = np.arange(20.0) % 3
    y = np.sin(np.arange(20.0))
    with pytest.raises(IdentInputError, match="different lengths"):
        check_io(u, y[:-1])
    with pytest.raises(IdentInputError, match="too few samples"):
        check_io(u, y, min_samples=50, purpose="for n=2, m=2, delay=1")
    with pytest.raises(IdentInputError, match=r"u is constant \(std 0\): the input does not excite"):
        check_io(np.ones(20), y)
    with pytest.raises(IdentInputError, match="y is constant"):
        check_io(u, np.full(20, 3.0))
    y_nan = y.copy()
    y_nan[4] = np.nan
    with pytest.raises(IdentInputError, match="NaN.*index 4"):
        check_io(u, y_nan)
    _, y_ok = check_io(u, y_nan, allow_nan=True)
    assert np.isnan(y_ok[4])
    with pytest.raises(IdentInputError, match="infinite"):
        check_io(u, np.where(np.arange(20) == 3, np.inf, y), allow_nan=True)
    with pytest.raises(IdentInputError, match="1-D"):
        check_io(u.reshape(4, 5), y.reshape(4, 5))
    with pytest.raises(TypeError, match="real numbers"):
        check_io(["a"] * 20, y)
    with pytest.raises(TypeError, match="complex"):
        check_io(u + 1j, y)
    with pytest.raises(TypeError, match="None"):
        check_io(None, y)
    uu, yy = check_io(list(u), list(y))
    assert uu.dtype == np.float64 and yy.flags.c_contiguous


def test_check_orders_and_min_samples() -> None:
    assert check_orders(2, 2.0, np.int64(1)) == (2, 2, 1)
    with pytest.raises(IdentInputError, match="m must be >= 1"):
        check_orders(1, 0, 1)
    with pytest.raises(IdentInputError, match="n must be >= 0"):
        check_orders(-1, 1, 1)
    with pytest.raises(TypeError, match="integer"):
        check_orders(1.5, 1, 1)
    assert min_samples_for(2, 2, 1) == 2 + 4 + 1


def test_sriv_argument_errors() -> None:
    rng = np.random.default_rng(0)
    u = rng.standard_normal(100)
    y = _simulate(np.array([-0.5]), np.array([1.0]), 1, u)
    with pytest.raises(IdentInputError, match="too few samples"):
        sriv(u[:8], y[:8], 3, 3, 2)
    with pytest.raises(IdentInputError, match="u is constant"):
        sriv(np.zeros(100), y, 1, 1, 1)
    with pytest.raises(ValueError, match="method"):
        sriv(u, y, 1, 1, 1, method="ml")
    with pytest.raises(ValueError, match="rivbj"):
        sriv(u, y, 1, 1, 1, p=1)
    with pytest.raises(ValueError, match="tol"):
        sriv(u, y, 1, 1, 1, tol=0)
    with pytest.raises(ValueError, match="max_iter"):
        sriv(u, y, 1, 1, 1, max_iter=0)


# ---------------------------------------------------------------------------------------------
# real data (skipped when /work/shared/data is absent)
# ---------------------------------------------------------------------------------------------


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(e))))


@pytest.mark.skipif(not (DATA / "cascaded_tanks.csv").exists(), reason="shared data absent")
def test_cascaded_tanks_validation_rms() -> None:
    pd = pytest.importorskip("pandas")
    d = pd.read_csv(DATA / "cascaded_tanks.csv")
    ue, ye, uv, yv = (d[c].to_numpy(dtype=float) for c in ("uEst", "yEst", "uVal", "yVal"))
    res = sriv(ue, ye, 2, 1, 1, offset=True, dt=4.0)
    assert res.converged and res.stable and res.rt2 > 0.93
    rms = _rms(yv - res.simulate(uv, y0=yv[: res.n]))  # free run from the measured start
    assert rms < 0.62  # 0.589 V; the literature's best linear approximation: 0.76 V
    first_order = sriv(ue, ye, 1, 1, 5, offset=True, dt=4.0)
    assert _rms(yv - first_order.simulate(uv, y0=yv[:1])) < 0.76


@pytest.mark.skipif(not (DATA / "heat_exchanger.csv").exists(), reason="shared data absent")
def test_heat_exchanger_validation_rms() -> None:
    pd = pytest.importorskip("pandas")
    d = pd.read_csv(DATA / "heat_exchanger.csv")
    u, y = d["q"].to_numpy(dtype=float), d["th"].to_numpy(dtype=float)
    ue, ye, uv, yv = u[:2000], y[:2000], u[-2000:], y[-2000:]
    res = sriv(ue, ye, 2, 1, 0, offset=True)
    assert res.converged and res.stable and res.rt2 > 0.95
    assert res.dcgain < 0  # more flow, lower outlet temperature
    sim = res.simulate(uv, y0=yv[: res.n])
    assert _rms(yv - sim) < 0.6  # 0.544 degC
    assert 1 - np.var(yv - sim) / np.var(yv) > 0.8


def test_statistics_of_a_non_converged_fit_come_from_its_final_estimates():
    """Issue 8 item 5: one IV iteration is not converged, but its estimates are within 1 % of the
    converged ones - so must its standard errors and YIC be (they were 6x too large when taken
    from the least-squares start's prefilter)."""
    import warnings

    from scipy.signal import lfilter

    rng = np.random.default_rng(0)
    u = np.repeat(rng.choice([-1.0, 1.0], 300), 5)
    y = lfilter([0, 0.2, 0.1], [1, -1.5, 0.7], u) + 0.3 * rng.standard_normal(u.size)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = sriv(u, y, 2, 2, 1, warn=False)
        one = sriv(u, y, 2, 2, 1, max_iter=1, warn=False)
        two = sriv(u, y, 2, 2, 1, max_iter=2, warn=False)
    assert ref.converged and not one.converged and not two.converged
    np.testing.assert_allclose(one.params, ref.params, atol=0.02)
    np.testing.assert_allclose(one.bse, ref.bse, rtol=0.1)
    assert one.yic == pytest.approx(ref.yic, abs=0.3)
    # two iterations: the estimates agree to 1e-4, the statistics to 1e-6
    np.testing.assert_allclose(two.bse, ref.bse, rtol=1e-6)
