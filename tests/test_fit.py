"""Parameterisation and output-error refinement of SDP estimates (pidplus.ident._fit)."""

from __future__ import annotations

import numpy as np
import pytest
from signals import random_levels

from pidplus.ident._fit import _poly_raw, fit
from pidplus.ident._sdp import sdp
from pidplus.ident._validate import IdentInputError
from pidplus.model import SDPModel
from pidplus.model.expr import parse

A1_BITUMEN = "1e-5*y[k-3]**2 - 0.00135*y[k-3] - 0.995"  # Eq. (37), corrected reading


def bitumen_data(N=3000, noise=0.05, seed=0, y0=110.0):
    """Eq. (37), valve 40..90 % in random levels held 30..120 samples.  Started at 110 C the record
    contains the heat-up through 110..131 C (where -a1 > 1) before settling at 140..157 C: the wider
    temperature range is what makes the tiny quadratic term of a1 identifiable."""
    rng = np.random.default_rng(seed)
    u = random_levels(N, 40.0, 90.0, (30, 120), rng)
    model = SDPModel(a=[A1_BITUMEN], b=[0.063], delay=3, dt=240.0)
    y = model.simulate(u, y0=[y0] * 3)
    return u, y + noise * np.std(y) * rng.normal(size=N)


def reeling_data(N=2000, noise=0.05, seed=0):
    """Eq. (40), random levels 0..10 V held 1..4 samples (see tests/test_sdp.py)."""
    rng = np.random.default_rng(seed)
    u = random_levels(N, 0.0, 10.0, (1, 4), rng)
    model = SDPModel(a=["-0.0564*u[k-2] + 0.2836"], b=["-0.0675*y[k-1] + 192.0957"], delay=3, dt=0.5)
    y = model.simulate(u, y0=[0.0] * 3)
    return u, y + noise * np.std(y) * rng.normal(size=N)


def model_rt2(model, u, y, y0):
    """R_T^2 and RMS of the free run from the initial outputs ``y0`` that fit() estimated."""
    L = len(y0)
    ys = model.simulate(u, y0=y0)
    e = y[L:] - ys[L:]
    return 1.0 - np.var(e) / np.var(y[L:]), float(np.sqrt(np.mean(e**2)))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_reeling_coefficients_within_ten_percent(seed, tmp_path):
    u, y = reeling_data(seed=seed)
    uv, yv = reeling_data(N=1000, seed=100 + seed)
    res = sdp(u, y, (1, 1, 3), states={"a1": "u[k-2]", "b3": "y[k-1]"})
    model = fit(res, forms={"a1": "linear", "b3": "linear"}, validate=(uv, yv), dt=0.5)
    ident = model.meta["identification"]
    c0, c1 = ident["coefficients"]["a1"]
    d0, d1 = ident["coefficients"]["b3"]
    assert c0 == pytest.approx(0.2836, rel=0.10) and c1 == pytest.approx(-0.0564, rel=0.10)
    assert d0 == pytest.approx(192.0957, rel=0.10) and d1 == pytest.approx(-0.0675, rel=0.10)
    # in fact much closer than 10 %: the model is well excited
    assert c1 == pytest.approx(-0.0564, rel=0.03) and d1 == pytest.approx(-0.0675, rel=0.03)
    assert ident["rt2"] >= 0.95 and ident["rt2_val"] >= 0.95
    # the expressions are what the model simulates: SDPModel.simulate reproduces the reported fit
    r2v, rmsv = model_rt2(model, uv, yv, ident["y0_val"])
    assert r2v == pytest.approx(ident["rt2_val"], abs=1e-9)
    assert rmsv == pytest.approx(ident["rms_val"], rel=1e-9)
    assert model.delay == 3 and model.dt == 0.5 and model.params["a1"].u_lags == (2,)
    # TOML round trip keeps the expressions and the identification table
    back = SDPModel.load(model.save(tmp_path / "reeling.toml"))
    assert back.params["b3"].text() == model.params["b3"].text()
    assert back.meta["identification"]["coefficients"]["a1"] == pytest.approx([c0, c1])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bitumen_coefficients_within_ten_percent(seed):
    u, y = bitumen_data(seed=seed)
    uv, yv = bitumen_data(N=1500, seed=100 + seed)
    res = sdp(u, y, (1, 1, 3), states={"a1": "y[k-3]"})
    model = fit(res, forms={"a1": "poly2"}, validate=(uv, yv), dt=240.0)
    ident = model.meta["identification"]
    k0, k1, k2 = ident["coefficients"]["a1"]
    (b3,) = ident["coefficients"]["b3"]
    assert k2 == pytest.approx(1e-5, rel=0.10)
    assert k1 == pytest.approx(-0.00135, rel=0.10)
    assert k0 == pytest.approx(-0.995, rel=0.10)
    assert b3 == pytest.approx(0.063, rel=0.10)
    assert ident["refined"] and ident["rt2"] >= 0.95 and ident["rt2_val"] >= 0.95
    # the refinement on the response error removes most of the equation-error bias
    assert ident["rt2"] >= ident["rt2_wls"]
    assert model_rt2(model, uv, yv, ident["y0_val"])[0] == pytest.approx(ident["rt2_val"], abs=1e-9)
    # what the data pin down best: a1 over the operated range and the open-loop pole crossing
    s = np.linspace(135.0, 155.0, 21)
    a1_fit = k2 * s**2 + k1 * s + k0
    np.testing.assert_allclose(a1_fit, 1e-5 * s**2 - 0.00135 * s - 0.995, atol=2e-3)


def test_bitumen_quadratic_is_poorly_identified_without_heat_up():
    """Operated only at 140..157 C the quadratic and linear terms of a1 trade off (their
    regressors y^2 and y are almost collinear over a 17 C range): the individual coefficients can
    be 10-20 % off while a1 itself over the operated range, and the fit, are still right."""
    u, y = bitumen_data(seed=3, y0=140.0)
    res = sdp(u, y, (1, 1, 3), states={"a1": "y[k-3]"})
    model = fit(res, forms={"a1": "poly2"})
    k0, k1, k2 = model.meta["identification"]["coefficients"]["a1"]
    assert abs(k1 / -0.00135 - 1) > 0.10  # the linear term is off by more than 10 % here ...
    s = np.linspace(142.0, 155.0, 14)
    np.testing.assert_allclose(k2 * s**2 + k1 * s + k0, 1e-5 * s**2 - 0.00135 * s - 0.995, atol=1e-3)
    assert model.meta["identification"]["rt2"] > 0.99  # ... but the model is as good


def test_auto_form_and_constant_parameters():
    u, y = reeling_data(seed=1)
    res = sdp(u, y, (1, 1, 3), states={"a1": "u[k-2]", "b3": "y[k-1]"})
    model = fit(res)  # "auto": polynomial degree 0..3 by BIC on the weighted fit
    ident = model.meta["identification"]
    assert ident["forms"]["a1"] != "const" and ident["forms"]["b3"] != "const"
    assert ident["rt2"] >= 0.95
    # a linear system with states given: auto keeps both parameters constant
    rng = np.random.default_rng(4)
    ul = random_levels(1500, 0.0, 1.0, (1, 5), rng)
    lin = SDPModel(a=[-0.7], b=[0.4], delay=1)
    yl = lin.simulate(ul, y0=[0.0]) + 0.01 * rng.normal(size=ul.size)
    m2 = fit(sdp(ul, yl, (1, 1, 1), states={"a1": "u[k-1]", "b1": "u[k-1]"}))
    assert m2.meta["identification"]["forms"] == {"a1": "const", "b1": "const"}
    assert m2.is_linear
    assert m2.params["a1"].value == pytest.approx(-0.7, abs=0.01)


@pytest.mark.slow  # ~23 s
def test_pwl_and_rbf_forms_write_whitelisted_expressions():
    """A saturating gain b1(u[k-1]) fitted with piecewise-linear and RBF forms."""
    rng = np.random.default_rng(8)
    N = 2000
    u = random_levels(N, 0.0, 4.0, (1, 6), rng)
    true = SDPModel(a=[-0.6], b=["1.0 + 0.8*tanh(2*(u[k-1] - 2))"], delay=1)
    y = true.simulate(u, y0=[0.0]) + 0.01 * rng.normal(size=N)
    res = sdp(u, y, (1, 1, 1), states={"b1": "u[k-1]"}, tvp="IRW")
    for form in ("pwl5", "rbf6", "poly3"):
        model = fit(res, forms={"b1": form})
        text = model.params["b1"].text()
        parse(text)  # the whitelist parser accepts it
        if form.startswith("pwl"):
            assert text.count("max(") == 5
        if form.startswith("rbf"):
            assert text.count("exp(") == 6
        ident = model.meta["identification"]
        assert ident["forms"]["b1"] == form
        assert ident["rt2"] > 0.99, form
        assert model_rt2(model, u, y, ident["y0"])[0] == pytest.approx(ident["rt2"], abs=1e-9)
        if form == "poly3":  # a cubic cannot follow the tanh within 0.1, the fit is still good
            continue
        s = np.linspace(0.5, 3.5, 7)
        fitted = np.array([model.params["b1"]([0.0, 0.0], [0.0, v]) for v in s])
        np.testing.assert_allclose(fitted, 1.0 + 0.8 * np.tanh(2 * (s - 2)), atol=0.1)


def test_refine_false_and_offset_expression():
    rng = np.random.default_rng(9)
    u = random_levels(1500, 0.0, 5.0, (1, 5), rng)
    true = SDPModel(a=["-0.8 + 0.02*u[k-1]"], b=[0.5], delay=1, offset=1.5)
    y = true.simulate(u, y0=[7.5]) + 0.02 * rng.normal(size=u.size)
    res = sdp(u, y, (1, 1, 1), states={"a1": "u[k-1]", "offset": "u[k-1]"}, offset=True)
    raw = fit(res, forms={"a1": "linear", "offset": "linear"}, refine=False)
    assert raw.meta["identification"]["refined"] is False
    # rt2 is from the estimated initial state, rt2_wls from the measured one: equal up to the start
    assert raw.meta["identification"]["rt2"] == pytest.approx(raw.meta["identification"]["rt2_wls"], abs=1e-6)
    assert raw.offset.kind == "expression" and raw.offset.u_lags == (1,)
    ref = fit(res, forms={"a1": "linear", "offset": "const"})
    ident = ref.meta["identification"]
    assert ident["rt2"] >= raw.meta["identification"]["rt2"] - 1e-9
    assert ref.offset.value == pytest.approx(1.5, rel=0.05)
    assert ident["coefficients"]["a1"] == pytest.approx([-0.8, 0.02], rel=0.05)


def test_polynomial_conversion_is_exact():
    c = np.array([0.3, -1.2, 0.5, 0.07])
    shift, scale = 148.0, 6.5
    raw = _poly_raw(c, shift, scale)
    s = np.linspace(130, 160, 7)
    z = (s - shift) / scale
    np.testing.assert_allclose(np.polyval(raw[::-1], s), np.polyval(c[::-1], z), rtol=1e-10)


def test_bad_input():
    u, y = reeling_data(N=600)
    res = sdp(u, y, (1, 1, 3), states={"a1": "u[k-2]"})
    with pytest.raises(IdentInputError, match="unknown parameter name"):
        fit(res, forms={"a2": "linear"})
    with pytest.raises(IdentInputError, match="unknown form"):
        fit(res, forms={"a1": "spline"})
    with pytest.raises(IdentInputError, match="estimated as a constant"):
        fit(res, forms={"b3": "linear"})
    with pytest.raises(IdentInputError, match="validate"):
        fit(res, validate=u)
    with pytest.raises(IdentInputError, match="different lengths"):
        fit(res, validate=(u, y[:-1]))
    with pytest.raises(TypeError):
        fit({"a1": 1.0})
    ext = sdp(u, y, (1, 1, 3), states={"a1": np.roll(u, 2)})
    with pytest.raises(IdentInputError, match="external state"):
        fit(ext)
    gaps = u.copy()
    gaps[100] = np.nan
    with pytest.raises(IdentInputError, match="missing input"):
        fit(sdp(gaps, y, (1, 1, 3), states={"a1": "u[k-2]"}))


@pytest.mark.parametrize("form", ["poly2", "pwl2", "rbf3"])
def test_sensitivity_kernel_matches_finite_differences(form):
    """The refinement's analytic Jacobian (forward sensitivities, Eq. S.1) against central
    differences of the plain simulation kernel, with y-lag states, y regressors and an offset."""
    from pidplus.ident import _fit as F
    from pidplus.ident._sdp import simulate_specs_sens

    rng = np.random.default_rng(3)
    u = random_levels(1200, 0.0, 2.0, (3, 20), rng)
    true = SDPModel(a=["-1.3 + 0.05*y[k-1]", 0.4], b=[0.3], delay=1, offset=0.2)
    y = true.simulate(u, y0=[0.0, 0.0]) + 0.01 * rng.standard_normal(1200)
    res = sdp(u, y, (2, 1, 1), states={"a1": "y[k-1]", "b1": "u[k-1]"}, offset=True)
    fits = [F._const_fit(res.params[n]) if res.params[n].constant else F._fit_param(res.params[n], form, True)
            for n in res.params]
    sizes = [len(f.coef) for f in fits]
    x = np.concatenate([f.coef for f in fits])

    def unpack(v):
        out, i = [], 0
        for f, nc in zip(fits, sizes, strict=True):
            out.append(F.ParamFit(f.name, f.form, f.kind, v[i:i + nc].copy(), f.knots, f.shift, f.scale,
                                  f.width, f.state, f.bic, f.lo, f.hi))
            i += nc
        return out

    ys, S = simulate_specs_sens(res.specs, F._sim_forms(unpack(x)), u, y, res.k0)
    np.testing.assert_allclose(ys, F.simulate_fit(res.specs, unpack(x), u, y, res.k0), rtol=1e-13)
    fd = np.zeros_like(S)
    for j in range(x.size):
        h = 1e-6 * max(1.0, abs(x[j]))
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] -= h
        fd[:, j] = (F.simulate_fit(res.specs, unpack(xp), u, y, res.k0)
                    - F.simulate_fit(res.specs, unpack(xm), u, y, res.k0)) / (2 * h)
    assert np.max(np.abs(S - fd)) <= 1e-6 * np.max(np.abs(fd))
