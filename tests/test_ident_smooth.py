"""Smoothed SDPs by penalised output error (Eq. F.1, docs/identification-sdp.md section 11; issue 26).

Truth is known in every case: the penalised objective is checked against an independent optimiser
on a small problem; the recovered local gain curve against the analytic gain of a Wiener plant
(y = g(x), x first order) and, on the first-principles pH CSTR, against the slope of the plant's
own titration curve (finite differences of ``PHCSTR.steady_output``, not the model).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import optimize
from scipy.optimize import brentq
from scipy.signal import lfilter

from pidplus.ident import _fit as F
from pidplus.ident import fit, sdp
from pidplus.ident._checks import validate


# ---------------------------------------------------------------------------------- the penalty
def _fits(res, form):
    """Every SDP of ``res`` in ``form`` (weighted fit to its smoothed estimate), constants as they are."""
    return [F._const_fit(p) if p.constant else F._fit_param(p, form, True) for p in res.params.values()]


def test_smooth_rows_are_second_differences_of_the_rbf_weights():
    res = _wiener_result(0, hold=25, n=12)
    fits = _fits(res, "rbf5")
    D = F._smooth_rows(fits)
    sizes = [len(f.coef) for f in fits]
    assert D.shape == (2 * 3, sum(sizes))  # a1, b1: rbf5 -> 5 weights -> 3 second differences each
    x = np.concatenate([f.coef for f in fits])
    rng = np.random.default_rng(1)
    x = rng.normal(size=x.size)
    i = 0
    want = []
    for f, nc in zip(fits, sizes, strict=True):
        if f.kind == F.FORM_RBF:
            w = x[i + 1: i + nc]
            want.append(np.diff(w, 2))
        i += nc
    np.testing.assert_allclose(D @ x, np.concatenate(want), atol=1e-14)


def _objective(res, fits, lam, x):
    """Eq. (F.1) computed independently: SDPModel-free numpy over the kernel's free run."""
    sizes = [len(f.coef) for f in fits]
    out, i = [], 0
    for f, nc in zip(fits, sizes, strict=True):
        out.append(F.ParamFit(f.name, f.form, f.kind, x[i:i + nc].copy(), f.knots, f.shift, f.scale,
                              f.width, f.state, f.bic, f.lo, f.hi))
        i += nc
    ys = F.simulate_fit(res.specs, out, res.u, res.y, res.k0)
    e = (ys - res.y)[res.k0:]
    typ = np.concatenate([np.full(nc, max(abs(float(v)) for v in f.coef) or 1.0) for f, nc in
                          zip(fits, sizes, strict=True)])
    sy = float(np.std(res.y))
    r = F._smooth_rows(fits) @ (x / typ)
    return float(e @ e) + lam * e.size * sy**2 * float(r @ r)


def test_penalised_refinement_reaches_the_independent_optimum():
    """_refine(smooth=lam) minimises Eq. (F.1): no worse than scipy's BFGS on the same objective."""
    res = _wiener_result(3, hold=25, n=10, N_cap=250)
    fits = _fits(res, "rbf4")
    x0 = np.concatenate([f.coef for f in fits])
    lam = 1e-2
    got, _ = F._refine(res.specs, fits, res.u, res.y, res.k0, res.y.size, [x0], None, smooth=lam)
    xg = np.concatenate([f.coef for f in got])
    # the typ scaling of the penalty is that of the start (fixed), as inside _refine
    obj = lambda x: _objective(res, fits, lam, x)  # noqa: E731
    ref = optimize.minimize(obj, x0, method="BFGS", options={"gtol": 1e-10, "maxiter": 5000})
    assert obj(xg) <= ref.fun * (1 + 1e-3)
    # and the penalty acts: a much larger level flattens the weights' second differences
    big, _ = F._refine(res.specs, fits, res.u, res.y, res.k0, res.y.size, [x0], None, smooth=10.0)
    xb = np.concatenate([f.coef for f in big])
    D = F._smooth_rows(fits)
    assert np.linalg.norm(D @ xb) < 0.2 * np.linalg.norm(D @ xg)


# ------------------------------------------------------------------------- a Wiener plant, known g
def _g(x):
    return 7.0 + 1.0 * np.tanh((x - 4.0) / 1.2) + 1.5 * np.tanh((x - 6.0) / 0.6)


def _dg(x):
    return 1.0 / 1.2 * (1 - np.tanh((x - 4.0) / 1.2) ** 2) + 1.5 / 0.6 * (1 - np.tanh((x - 6.0) / 0.6) ** 2)


def _wiener(seed, hold=25, n=30, p=0.85):
    """x_k = p x_(k-1) + (1 - p) u_(k-1), y = g(x) + noise (0.2 % of the span): an asymmetric two-step
    titration-like curve whose local gain g'(x) varies about 30x over the record."""
    rng = np.random.default_rng(seed)
    u = np.repeat(rng.uniform(2.0, 8.0, n), hold)
    x = lfilter([0.0, 1.0 - p], [1.0, -p], u, zi=[p * u[0]])[0]
    y = _g(x)
    return u, y + rng.normal(0.0, 0.002 * float(np.ptp(y)), y.size)


def _wiener_result(seed, hold=25, n=30, N_cap=None):
    u, y = _wiener(seed, hold, n)
    if N_cap is not None:
        u, y = u[:N_cap], y[:N_cap]
    return sdp(u, y, (1, 1, 1), states={"a1": "y[k-1]", "b1": "y[k-1]"}, offset=True)


def _true_gain(yv):
    """The plant's local static gain at output yv: g'(g^-1(yv)) (x* = u* at equilibrium)."""
    return float(_dg(brentq(lambda x: _g(x) - yv, -5.0, 15.0)))


def _gain_ratios(model, levels, truth):
    out = []
    for yv in levels:
        u0, y0 = model.steady_state(y=float(yv))
        out.append(model.linearise(u0, y0).gain / truth(float(yv)))
    return np.array(out)


@pytest.mark.parametrize("seed", [0, 2])
def test_wiener_plant_gain_curve_is_recovered(seed):
    res = _wiener_result(seed)
    model = fit(res, dt=1.0)
    sel = model.meta["identification"]["selection"]
    assert "~" in sel["chosen"], sel  # a smoothed form, not linear and not a polynomial
    assert sel["scores"][sel["chosen"]] < 0.5 * sel["linear_rms"]
    y = res.y
    levels = np.linspace(np.quantile(y, 0.1), np.quantile(y, 0.9), 7)
    r = _gain_ratios(model, levels, _true_gain)
    true = np.array([_true_gain(float(v)) for v in levels])
    assert true.max() / true.min() > 5  # the curve to recover varies strongly
    assert np.all((r > 1 / 2.5) & (r < 2.5)), r
    assert math.exp(np.mean(np.abs(np.log(r)))) < 1.35, r  # typical error well inside the bound


@pytest.mark.slow
def test_wiener_plant_gain_curve_monte_carlo():
    """Ten records: the route beats the linear model by 2x in CV every time (smoothed forms in 9 of
    10, poly2 in one); the gain curve is
    within a factor 1.5 at >= 70 % of the checked levels over all records (measured 51 of 70, 73 %;
    the misses are spikes where the model's local pole nears 1, docs/identification-sdp.md section 11)."""
    within, total = 0, 0
    for seed in range(10):
        res = _wiener_result(seed)
        model = fit(res, dt=1.0)
        sel = model.meta["identification"]["selection"]
        assert sel["final_rms"] < 0.5 * sel["linear_rms"], (seed, sel)
        levels = np.linspace(np.quantile(res.y, 0.1), np.quantile(res.y, 0.9), 7)
        r = _gain_ratios(model, levels, _true_gain)
        within += int(np.sum((r > 1 / 1.5) & (r < 1.5)))
        total += r.size
    assert within >= 0.70 * total, (within, total)


# --------------------------------------------------------------------------------- the pH CSTR
#: bench/e2e_plants.py's pH experiment (levels of the base flow, 80 samples each, dt = 15 s, seed 26)
PH_LEVELS = [15.6, 12.5, 10.8, 13.5, 16.2, 17.2, 18.0, 16.6, 14.5, 11.5, 15.6]


def _ph_record(levels=PH_LEVELS, hold=80, dt=15.0, seed=26):
    from pidplus.sim.plants import PHCSTR

    plant = PHCSTR(dt=dt)
    u = np.concatenate([np.full(hold, v) for v in levels])
    y = plant.simulate(u)
    return u, y + np.random.default_rng(seed).normal(0.0, 0.002 * float(np.ptp(y)), y.size)


def _ph_slope(dt=15.0):
    """The slope dpH/dq3 of the plant's own titration curve (finite differences of its equilibria)."""
    from pidplus.sim.plants import PHCSTR

    p = PHCSTR(dt=dt)
    us = np.linspace(4.0, 40.0, 4001)
    ys = np.array([float(p.steady_output(v)) for v in us])
    K = np.gradient(ys, us)
    return lambda ph: float(np.interp(ph, ys, K))


def test_ph_cstr_route_resolves_the_gain(tmp_path):
    """The issue's record and command: the default route chooses smoothed SDPs, better than linear
    by its own blocked CV, says so in one line, and the written model's local gain follows the
    titration curve within a factor 1.5 over pH 6-8.5."""
    import json

    import pandas as pd
    from typer.testing import CliRunner

    from pidplus.cli import app
    from pidplus.model import SDPModel

    u, y = _ph_record()
    res = sdp(u, y, (1, 1, 1), states={"a1": "y[k-1]", "b1": "y[k-1]"}, offset=True)
    assert "b1" in res.nvr_at_bound  # the one-step ML does not resolve b1(y) here
    data, out = tmp_path / "ph.csv", tmp_path / "m.toml"
    pd.DataFrame({"u": u, "y": y}).to_csv(data, index=False)
    r = CliRunner().invoke(app, ["identify", str(data), "--u", "u", "--y", "y", "--dt", "15", "--sdp",
                                 "a1=y[k-1],b1=y[k-1]", "--out", str(out), "--json"])
    assert r.exit_code == 0, r.stderr
    summary = json.loads(r.stdout)
    sel = summary["selection"]
    assert not sel["kept_linear"] and "~" in sel["chosen"], sel
    assert sel["final_rms"] < (1 - F.LINEAR_MARGIN) * sel["linear_rms"]
    assert sel["final_rms"] < 0.5 * sel["linear_rms"]  # measured 0.134 against 0.464
    assert sum("note: chose the smoothed SDPs rbf8" in line for line in r.stderr.splitlines()) == 1
    model = SDPModel.load(out)
    slope = _ph_slope()
    levels = np.array([6.0, 6.5, 7.0, 7.5, 8.0, 8.5])
    ratio = _gain_ratios(model, levels, slope)
    assert np.all((ratio > 1 / 1.5) & (ratio < 1.5)), ratio
    g = np.array([slope(float(v)) for v in levels]) * ratio
    assert g.max() / g.min() > 6  # the plant's ~8x variation over pH 6-8.5 is captured
    # the free run of the written model on its own record: far better than the linear one
    assert validate(model, u, y).rms < 0.1


def test_ph_cstr_coarse_record_keeps_linear_and_says_so():
    """dt = 30 s, 8 levels (480 samples): no SDP candidate is stable in both folds; the route keeps
    the linear model and says so (the default stays safe)."""
    u, y = _ph_record([15.0, 11.0, 17.0, 13.0, 16.5, 12.2, 18.2, 14.0], hold=60, dt=30.0, seed=11)
    res = sdp(u, y, (1, 1, 1), states={"a1": "y[k-1]", "b1": "y[k-1]"}, offset=True)
    model = fit(res, dt=30.0)
    ident = model.meta["identification"]
    assert ident["selection"]["kept_linear"] and model.is_linear
    assert any(n.startswith("kept the linear model") for n in ident["notes"])
