"""SDP back-fitting (pidplus.ident._sdp) on data simulated from the paper's two SDP models."""

from __future__ import annotations

import numpy as np
import pytest
from signals import random_levels

from pidplus.ident._sdp import sdp
from pidplus.ident._validate import IdentInputError
from pidplus.model import SDPModel

# ---------------------------------------------------------------------------------------------- data

A1_BITUMEN = "1e-5*y[k-3]**2 - 0.00135*y[k-3] - 0.995"  # Eq. (37), corrected reading of 0.1e-5


def a1_bitumen(s):
    return 1e-5 * s**2 - 0.00135 * s - 0.995


def a1_reeling(s):  # Eq. (40 ii)
    return -0.0564 * s + 0.2836


def b3_reeling(s):  # Eq. (40 iii)
    return -0.0675 * s + 192.0957


def bitumen_data(N=3000, noise=0.05, seed=0, y0=140.0):
    """Eq. (37) driven by random valve levels 40..90 % held 30..120 samples (2..8 h at 240 s).

    Started at 140 C the temperature stays in the stable region (-a1 < 1 above ~131 C); started at
    110 C the record includes the heat-up through the open-loop unstable region."""
    rng = np.random.default_rng(seed)
    u = random_levels(N, 40.0, 90.0, (30, 120), rng)
    model = SDPModel(a=[A1_BITUMEN], b=[0.063], delay=3, dt=240.0)
    y = model.simulate(u, y0=[y0] * 3)
    return u, y + noise * np.std(y) * rng.normal(size=N), y


def reeling_data(N=2000, noise=0.05, seed=0):
    """Eq. (40) driven by random levels 0..10 V held 1..4 samples.

    Short holds matter: with u[k-2] == u[k-3] (long holds) the term -0.0675*y[k-1]*u[k-3] of
    b3(y[k-1]) u[k-3] is indistinguishable from a1 depending on u[k-2] (the paper's own Eq. 41-42
    rewrite), and the two SDPs are not separately identifiable."""
    rng = np.random.default_rng(seed)
    u = random_levels(N, 0.0, 10.0, (1, 4), rng)
    model = SDPModel(a=["-0.0564*u[k-2] + 0.2836"], b=["-0.0675*y[k-1] + 192.0957"], delay=3, dt=0.5)
    y = model.simulate(u, y0=[0.0] * 3)
    return u, y + noise * np.std(y) * rng.normal(size=N), y


def central(p, q=0.05):
    """Mask of the sorted points inside the central (1 - 2q) quantile range of the state."""
    lo, hi = np.quantile(p.state_values, [q, 1 - q])
    return (p.state_values >= lo) & (p.state_values <= hi)


def within_2se(p, truth):
    m = central(p)
    z = np.abs(p.estimate - truth(p.state_values)) / p.se
    return float(np.mean(z[m] < 2.0)), float(np.max(np.abs(p.estimate - truth(p.state_values))[m]))


# ---------------------------------------------------------------------------------------------- tests


@pytest.mark.parametrize("seed", [0, 1])
def test_reeling_machine_shapes_within_two_se(seed):
    u, y, _ = reeling_data(seed=seed)
    res = sdp(u, y, (1, 1, 3), states={"a1": "u[k-2]", "b3": "y[k-1]"})
    assert res.converged and res.rt2 > 0.99 and res.rt2_sim > 0.99
    for name, truth in (("a1", a1_reeling), ("b3", b3_reeling)):
        p = res[name]
        assert p.state == {"a1": "u[k-2]", "b3": "y[k-1]"}[name]
        frac, maxerr = within_2se(p, truth)
        span = np.ptp(truth(p.state_values[central(p)]))
        assert frac >= 0.9, (name, frac)
        assert maxerr < 0.06 * span, (name, maxerr, span)
        # sorted order, ready to plot (Figure 10)
        assert np.all(np.diff(p.state_values) >= 0)
        assert p.state_values.shape == p.estimate.shape == p.se.shape


@pytest.mark.parametrize("seed", [0, 1])
def test_bitumen_shape_within_two_se(seed):
    u, y, ytrue = bitumen_data(seed=seed)
    assert 139.0 < ytrue.min() and ytrue.max() < 160.0  # a sensible operating range
    res = sdp(u, y, (1, 1, 3), states={"a1": "y[k-3]"})
    assert res["b3"].constant and res["b3"].nvr == 0.0
    b3 = float(res["b3"].series[-1])
    assert b3 == pytest.approx(0.063, rel=0.02)
    frac, maxerr = within_2se(res["a1"], a1_bitumen)
    # the SE bands are conditional on b3 (back-fitting), so a 1 % error in b3 shifts a1 by a few
    # SE: require 80 % coverage and a small absolute error instead of 95 %
    assert frac >= 0.8, frac
    assert maxerr < 0.04 * np.ptp(a1_bitumen(res["a1"].state_values))
    assert res.rt2 > 0.99 and res.rt2_sim > 0.99


def test_acceleration_beats_plain_backfitting():
    """The a1/b3 regressors (-y[k-1], u[k-3]) of the bitumen tank are nearly collinear: plain
    back-fitting after 10 passes is far from the fixed point that the accelerated passes reach."""
    u, y, _ = bitumen_data(seed=0)
    fast = sdp(u, y, (1, 1, 3), states={"a1": "y[k-3]"})
    slow = sdp(u, y, (1, 1, 3), states={"a1": "y[k-3]"}, accelerate=False, max_passes=10, tol=0.0)
    assert slow.passes == 10
    assert abs(float(fast["b3"].series[-1]) - 0.063) < 0.002
    assert abs(float(slow["b3"].series[-1]) - 0.063) > 0.01
    assert fast.rt2 > slow.rt2


def test_all_constant_is_ordinary_least_squares():
    u, y, _ = reeling_data(N=600)
    res = sdp(u, y, (2, 2, 1))
    assert res.passes == 1 and res.converged
    X = np.column_stack([-y[1:-1], -y[:-2], u[1:-1], u[:-2]])
    ols = np.linalg.lstsq(X, y[2:], rcond=None)[0]
    got = [float(res[n].series[-1]) for n in ("a1", "a2", "b1", "b2")]
    np.testing.assert_allclose(got, ols, rtol=1e-8)
    assert res.linear == pytest.approx(dict(zip(("a1", "a2", "b1", "b2"), ols, strict=True)), rel=1e-8)


def test_offset_structure_dict_and_state_spacing():
    """An offset, the dict form of the structure, and spacing="state": with a random-level input the
    state u[k-1] has many ties, and in plain rank order the RW/IRW penalty shrinks the slope of
    a1 (the shrinkage is compensated by b1 and the offset, 3-4 % off); with the steps scaled by
    the state increments (IRW = cubic smoothing spline in the state) a linear a1 is not penalised."""
    rng = np.random.default_rng(5)
    N = 1500
    u = random_levels(N, 0.0, 5.0, (1, 5), rng)
    model = SDPModel(a=["-0.8 + 0.02*u[k-1]"], b=[0.5], delay=1, offset=1.5)
    y = model.simulate(u, y0=[7.5]) + 0.02 * rng.normal(size=N)
    res = sdp(u, y, {"n": 1, "m": 1, "delay": 1, "offset": True}, states={"a1": "u[k-1]"}, tvp="IRW",
              spacing="state")
    assert set(res.params) == {"a1", "b1", "offset"}
    assert float(res["offset"].series[-1]) == pytest.approx(1.5, rel=0.02)
    assert float(res["b1"].series[-1]) == pytest.approx(0.5, rel=0.02)
    _, maxerr = within_2se(res["a1"], lambda s: -0.8 + 0.02 * s)
    assert maxerr < 0.02 * 0.1
    # tied states share one value
    p = res["a1"]
    ties = np.flatnonzero(np.diff(p.state_values) == 0)
    np.testing.assert_allclose(p.estimate[ties], p.estimate[ties + 1], atol=1e-10)
    rank = sdp(u, y, (1, 1, 1), states={"a1": "u[k-1]"}, offset=True)
    assert abs(float(rank["b1"].series[-1]) - 0.5) > abs(float(res["b1"].series[-1]) - 0.5)


def test_missing_samples_are_tolerated():
    u, y, _ = reeling_data(seed=3)
    rng = np.random.default_rng(0)
    y = y.copy()
    y[rng.choice(np.arange(10, y.size), 60, replace=False)] = np.nan
    y[500:520] = np.nan
    res = sdp(u, y, (1, 1, 3), states={"a1": "u[k-2]", "b3": "y[k-1]"})
    for name, truth in (("a1", a1_reeling), ("b3", b3_reeling)):
        p = res[name]
        assert np.all(np.isfinite(p.estimate)) and np.all(np.isfinite(p.state_values))
        frac, _ = within_2se(p, truth)
        assert frac >= 0.85, (name, frac)
    # the state y[k-1] is missing where y is: those samples are not in b3's sorted table
    assert res["b3"].state_values.size == np.isfinite(y[2:-1]).sum()
    assert np.isnan(res.rt2_sim) or res.rt2_sim > 0.9


def test_fixed_nvr_irw_plot_and_summary(tmp_path):
    u, y, _ = reeling_data(N=800, seed=2)
    res = sdp(u, y, (1, 1, 3), states={"a1": "u[k-2]", "b3": "y[k-1]"}, tvp={"a1": "IRW", "b3": "RW"},
              nvr={"b3": 1e-3})
    assert res["b3"].nvr == 1e-3 and res["a1"].tvp == "IRW" and res.nvr["b3"] == 1e-3
    assert res.rt2 > 0.98
    text = res.summary()
    for word in ("a1", "b3", "u[k-2]", "y[k-1]", "IRW", "R_T^2"):
        assert word in text
    out = tmp_path / "sdp.png"
    res.plot(out, show_constant=True)
    assert out.stat().st_size > 1000
    # a general u-expression as state and an external state array are accepted
    ext = np.convolve(u, [0.5, 0.5])[: u.size]
    res2 = sdp(u, y, (1, 1, 3), states={"a1": "0.5*u[k-2] + 0.5*u[k-3]", "b3": ext})
    assert res2["a1"].state == "0.5*u[k-2] + 0.5*u[k-3]" and res2["b3"].state == "<external>"
    # a general y-expression (simulated step by step)
    res3 = sdp(u, y, (1, 1, 3), states={"b3": "abs(y[k-1])"}, max_passes=2)
    assert np.isfinite(res3.rt2_sim)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"states": {"a2": "y[k-1]"}}, "unknown parameter name"),
        ({"states": {"offset": "y[k-1]"}}, "offset=True"),
        ({"states": {"a1": "y[k]"}}, r"y\[k\]"),
        ({"states": {"a1": "u[k]"}}, r"u\[k\]"),
        ({"states": {"a1": "x[k-1]"}}, "not a valid state"),
        ({"states": {"a1": "y[k-900]"}}, "not available"),
        ({"states": {"a1": "3.0"}}, "references no signal"),
        ({"states": {"a1": np.ones(5)}}, "external state"),
        ({"tvp": "AR"}, "RW"),
        ({"tvp": {"b9": "RW"}}, "unknown parameter name"),
        ({"nvr": {"a1": -1.0}}, "NVR"),
        ({"spacing": "time"}, "spacing"),
    ],
)
def test_bad_states_and_options(kwargs, match):
    u, y, _ = reeling_data(N=400)
    with pytest.raises(IdentInputError, match=match):
        sdp(u, y, (1, 1, 3), **kwargs)


def test_bad_data():
    u, y, _ = reeling_data(N=400)
    with pytest.raises(IdentInputError, match="different lengths"):
        sdp(u[:-1], y, (1, 1, 3))
    with pytest.raises(IdentInputError, match="too few samples"):
        sdp(u[:15], y[:15], (1, 1, 3), states={"a1": "u[k-2]"})
    with pytest.raises(IdentInputError, match="constant"):
        sdp(np.ones_like(u), y, (1, 1, 3))
    bad = y.copy()
    bad[7] = np.inf
    with pytest.raises(IdentInputError, match="infinite"):
        sdp(u, bad, (1, 1, 3))
    with pytest.raises(IdentInputError, match="delay"):
        sdp(u, y, (1, 1, 0))
    with pytest.raises(IdentInputError, match="n must be"):
        sdp(u, y, (0, 1, 1))
    with pytest.raises(TypeError):
        sdp(u, y, 3)


def test_result_convention_llf_aic_bic_to_dict():
    """Issue 7 item 4: llf/aic/bic, summary() text, plot() Figure, to_dict() JSON-ready."""
    import json

    from matplotlib.figure import Figure

    from pidplus.ident import sriv

    rng = np.random.default_rng(0)
    u = random_levels(800, 0.0, 1.0, (5, 20), rng)
    y = np.convolve(u, [0.0, 0.5, 0.2])[:800] + 0.01 * rng.standard_normal(800)
    r = sdp(u, y, (1, 2, 1), states={"a1": "u[k-1]"})
    d = json.loads(json.dumps(r.to_dict()))
    assert d["structure"] == [1, 2, 1] and set(d["params"]) == set(r.params)
    n_obs = int(np.sum(np.isfinite(r.fitted)))
    # llf is the Gaussian likelihood of the one-step residuals: an identity
    assert r.llf == pytest.approx(-0.5 * n_obs * (np.log(2 * np.pi * r.sigma2) + 1.0))
    assert r.bic - r.aic == pytest.approx(sum(p.edf for p in r.params.values()) * (np.log(n_obs) - 2.0))
    assert isinstance(r.summary(), str) and isinstance(r.plot(), Figure)
    s = sriv(u, y, 1, 2, 1, warn=False).to_dict()
    assert json.loads(json.dumps(s))["llf"] == pytest.approx(sriv(u, y, 1, 2, 1, warn=False).llf)


@pytest.mark.parametrize("P", [1, 2, 3, 5, 7, 8, 11])
def test_row_sums_are_numpys_bit_for_bit(P):
    """The column-wise sums of the back-fitting equal np.sum(axis=1) (with a zeroed column)."""
    from pidplus.ident._sdp import _row_sum, _row_sum_without

    rng = np.random.default_rng(P)
    A = rng.normal(size=(3000, P)) * rng.uniform(1e-3, 1e3, P)
    A[rng.random(A.shape) < 0.01] = np.nan
    A[::17, 0] = -0.0
    np.testing.assert_array_equal(_row_sum(A), np.sum(A, axis=1))
    for i in range(P):
        Z = A.copy()
        Z[:, i] = 0.0
        np.testing.assert_array_equal(_row_sum_without(A, i), np.sum(Z, axis=1))
