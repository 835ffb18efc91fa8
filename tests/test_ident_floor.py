"""The linear model is the floor (issue 17 items 1-2): a property over random plants.

Random stable linear and SDP plants (orders 1-3, delays 1-2, noise 1-10 % of the output's spread,
random offsets) are identified by the default SDP route (``sdp`` + ``fit`` without forms: forms
chosen by blocked cross-validation of the estimation record).  On a hold-out record of the same
plant the model is never worse than the best linear candidate by more than 2 %, and never diverges.

The linear candidates are computed here by an independent route: SRIV, and an output-error fit
by ``scipy.optimize.least_squares`` on the free-run error of a plain numpy simulation started
from SRIV.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.optimize import least_squares
from signals import random_levels

from pidplus import SDPModel
from pidplus.ident import fit, sdp, sriv, validate

pytestmark = pytest.mark.slow


def _oe_rms(ue, ye, uv, yv, n, m, d, offset):
    """Output-error linear fit (numpy simulation, scipy least squares from SRIV): hold-out RMS."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lin = sriv(ue, ye, n, m, d, offset=offset, warn=False)
    K = max(n, d + m - 1)

    def sim(p, u, y):
        a, b, c = p[:n], p[n:n + m], p[n + m] if offset else 0.0
        num = np.r_[np.zeros(d), b]
        # the free run from the first K measured outputs: y = B/A u + c with that initial state
        ys = np.empty(u.size)
        ys[:K] = y[:K]
        for k in range(K, u.size):
            ys[k] = -a @ ys[k - n:k][::-1] + num[1:] @ u[k - len(num) + 1:k][::-1] + c
        return ys

    c0 = float(lin.offset) * (1.0 + float(np.sum(lin.a))) if offset else 0.0
    p0 = np.r_[lin.a, lin.b, [c0] if offset else []]

    def resid(p):
        with np.errstate(all="ignore"):
            e = (sim(p, ue, ye) - ye)[K:]
        return np.where(np.isfinite(e), e, 1e6)

    sol = least_squares(resid, p0, method="trf", max_nfev=200)
    out = []
    for p in (p0, sol.x):
        with np.errstate(all="ignore"):
            e = (sim(p, uv, yv) - yv)[K:]
        out.append(float(np.sqrt(np.mean(e**2))) if np.all(np.isfinite(e)) else np.inf)
    return min(out), lin


@st.composite
def plants(draw):
    n = draw(st.integers(1, 3))
    m = draw(st.integers(1, 2))
    d = draw(st.integers(1, 2))
    poles = [draw(st.floats(0.3, 0.9)) for _ in range(n)]
    a = np.poly(poles)[1:].tolist()
    b = [draw(st.floats(0.2, 1.0)) * (1 - 0.4 * j) for j in range(m)]
    kind = draw(st.sampled_from(["linear", "gain(u)", "pole(u)"]))
    if kind == "pole(u)" and n != 1:
        kind = "gain(u)"
    g = draw(st.floats(-0.3, 0.5))
    bs: list = list(b)
    states = {f"b{d}": f"u[k-{d}]"}
    if kind == "gain(u)":
        bs[0] = f"{b[0]}*(1 + {g}*u[k-{d}])"
    as_: list = list(a)
    if kind == "pole(u)":
        as_[0] = f"-({poles[0]} + {0.15 * g}*u[k-1])"
        states = {"a1": "u[k-1]"}
    offset = draw(st.sampled_from([0.0, 0.7]))
    noise = draw(st.floats(0.01, 0.10))
    seed = draw(st.integers(0, 2**16))
    return SDPModel(a=as_, b=bs, delay=d, offset=offset), states, (n, m, d), offset != 0.0, noise, seed


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(plants())
def test_default_route_never_worse_than_the_best_linear_candidate(case):
    true, states, (n, m, d), off, noise, seed = case
    rng = np.random.default_rng(seed)
    N = 800
    u = random_levels(2 * N, 0.0, 2.0, (3, 25), rng)
    y0 = true.simulate(u, y0=np.zeros(max(true.lags)))
    y = y0 + noise * np.std(y0) * rng.standard_normal(2 * N)
    ue, ye, uv, yv = u[:N], y[:N], u[N:], y[N:]
    res = sdp(ue, ye, (n, m, d), states=states, offset=off)
    model = fit(res)
    v = validate(model, uv, yv)
    assert not v.diverged
    lin_rms, lin = _oe_rms(ue, ye, uv, yv, n, m, d, off)
    lin_rms = min(lin_rms, validate(lin.to_model(), uv, yv).rms)
    sel = model.meta["identification"]["selection"]
    assert v.rms <= 1.02 * lin_rms, (v.rms, lin_rms, sel.get("scores"), sel.get("chosen"))


@pytest.mark.parametrize("seed", [0, 1])
def test_kept_linear_writes_the_linear_candidate_and_validation_never_worse(seed):
    """A linear plant: the route keeps a linear candidate and writes exactly it (the SRIV model's
    coefficients, or its output-error refinement, which then fits the estimation record better);
    with a validation record the final model is never worse there than the best linear one."""
    rng = np.random.default_rng(seed)
    true = SDPModel(a=[-1.2, 0.4], b=[0.3], delay=1, offset=0.5)
    u = random_levels(1600, 0.0, 2.0, (3, 25), rng)
    y = true.simulate(u, y0=[0.0, 0.0]) + 0.03 * rng.standard_normal(1600)
    ue, ye, uv, yv = u[:800], y[:800], u[800:], y[800:]
    res = sdp(ue, ye, (2, 1, 1), states={"a1": "y[k-1]"}, offset=True)
    model = fit(res)
    sel = model.meta["identification"]["selection"]
    assert sel["kept_linear"] and model.is_linear
    lin = sriv(ue, ye, 2, 1, 1, offset=True, warn=False)
    a, b = model.frozen()
    if sel["linear"] == "sriv":
        np.testing.assert_allclose(a, lin.a, rtol=1e-12)
        np.testing.assert_allclose(b[0], lin.b[0], rtol=1e-12)
    else:
        assert sel["linear"] == "oe"
        assert validate(model, ue, ye).rms <= validate(lin.to_model(), ue, ye).rms * (1 + 1e-9)
    with_val = fit(res, validate=(uv, yv))
    ident = with_val.meta["identification"]
    assert ident["rms_val"] <= ident["linear_rms_val"] * (1 + 1e-12)
    assert any("best linear candidate" in n for n in ident["notes"])
