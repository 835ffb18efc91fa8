"""The default SDP route (``sdp`` + ``fit`` without forms) on simulated nonlinear SDP systems.

Issue 8 evidence: on every system the route is never worse than the linear SRIV route on the
validation record by more than 2 % without saying so (a note), never returns a model that diverges
on the validation input, and recovers the SDP shape where the data identify it; on a two-level
input that cannot identify a quadratic gain it does not return a gain that changes sign silently.
The linear route is an independent estimator (SRIV, :mod:`pidplus.ident._sriv`).
"""

from __future__ import annotations

import warnings
import zlib

import numpy as np
import pytest
from signals import random_levels

from pidplus import SDPModel
from pidplus.ident._checks import simulate_checked
from pidplus.ident._fit import fit
from pidplus.ident._sdp import sdp
from pidplus.ident._sriv import sriv

pytestmark = pytest.mark.slow

# name, true model, states, input (lo, hi, hold), noise (fraction of std y), shape identifiable
SYSTEMS = [
    (
        "a1(y) n=1 d=1 5%",
        SDPModel(a=["-0.6 - 0.03*y[k-1]"], b=[0.5], delay=1),
        {"a1": "y[k-1]"},
        (0.0, 2.0, (5, 30)),
        0.05,
        True,
    ),
    (
        "b2(u) quadratic n=1 d=2 10%",
        SDPModel(a=[-0.7], b=["0.2 + 0.3*u[k-2]**2"], delay=2),
        {"b2": "u[k-2]"},
        (0.0, 2.0, (5, 30)),
        0.10,
        True,
    ),
    (
        "a1(u) n=2 d=1 20%",
        SDPModel(a=["-1.2 + 0.25*u[k-1]", 0.4], b=[0.3], delay=1),
        {"a1": "u[k-1]"},
        (0.0, 1.0, (10, 40)),
        0.20,
        True,
    ),
    (
        "a1(y) n=1 d=3 30%",
        SDPModel(a=["-0.9 + 0.05*y[k-3]"], b=[0.2], delay=3),
        {"a1": "y[k-3]"},
        (0.0, 2.0, (10, 50)),
        0.30,
        True,
    ),
    (
        "linear n=2 d=2 10%",
        SDPModel(a=[-1.3, 0.42], b=[0.4], delay=2),
        {"a1": "u[k-2]"},
        (0.0, 1.0, (5, 30)),
        0.10,
        False,
    ),
    (
        "two-level input, quadratic b1(u)",
        SDPModel(a=[-0.8], b=["0.5 + 0.4*(u[k-1] - 1)**2"], delay=1),
        {"b1": "u[k-1]"},
        None,
        0.05,
        False,
    ),
]


def _data(model, inp, T, rng):
    if inp is None:  # two levels only: a quadratic gain is not identifiable from it
        u = np.repeat(rng.choice([0.5, 1.5], T // 25 + 1), 25)[:T]
    else:
        u = random_levels(T, inp[0], inp[1], inp[2], rng)
    L = max(model.lags)
    y = model.simulate(u, y0=np.zeros(L))
    return u, y


@pytest.mark.parametrize("case", SYSTEMS, ids=[c[0] for c in SYSTEMS])
def test_default_sdp_route_never_silently_worse_than_linear(case):
    name, true, states, inp, noise, identifiable = case
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    u, y0 = _data(true, inp, 1500, rng)
    uv, yv0 = _data(true, inp, 1000, rng)
    sd = np.std(y0)
    y = y0 + noise * sd * rng.standard_normal(y0.size)
    yv = yv0 + noise * sd * rng.standard_normal(yv0.size)
    n, m, d = true.n, true.m, true.delay

    res = sdp(u, y, (n, m, d), states=states, offset=True)
    model = fit(res, validate=(uv, yv))
    ident = model.meta["identification"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lin = sriv(u, y, n, m, d, offset=True, warn=False)
    lin_val = simulate_checked(lin.to_model(), uv, yv)
    assert not lin_val["diverged"]

    # never diverges on the validation input, and says so in the metadata
    assert ident["diverged_val"] is False and np.isfinite(ident["rms_val"])
    # never worse than linear by more than 2 % without a note
    if ident["rms_val"] > 1.02 * lin_val["rms"]:
        assert ident["notes"], (ident["rms_val"], lin_val["rms"])
    # the checks are in the metadata
    assert {"stable", "gain_sign_constant", "cancellation"} <= set(ident["checks"])

    p = next(iter(states))
    sig = "u" if states[p].startswith("u") else "y"
    lo, hi = model.bounds[sig]
    grid = np.linspace(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo), 9)
    idx = ("a" + p[1:]) if p.startswith("a") else p

    def param(mdl, v):
        a, b = mdl.frozen(**{sig: float(v)})
        return a[int(idx[1:]) - 1] if idx.startswith("a") else b[int(idx[1:]) - 1]

    est = np.array([param(model, v) for v in grid])
    tru = np.array([param(true, v) for v in grid])
    if identifiable:
        # the SDP shape is recovered over the middle 80 % of the scheduling range
        span = np.ptp(tru)
        assert not ident["selection"]["kept_linear"], ident["selection"]
        assert np.max(np.abs(est - tru)) < 0.35 * span + 0.02 * np.max(np.abs(tru)), (est, tru)
    if inp is None:
        # two levels: the gain may not change sign over the range without a warning
        if not ident["checks"]["gain_sign_constant"]:
            assert any("changes sign" in w for w in ident["notes"])


def test_diverging_validation_is_reported_as_diverged():
    """A model that blows up on a record is 'diverged' with RMS inf, not a finite RMS."""
    unstable = SDPModel(a=["-1.02 - 0.0*u[k-1]"], b=[0.1], delay=1)
    u = np.ones(3000)
    y = np.linspace(0.0, 1.0, 3000)
    r = simulate_checked(unstable, u, y)
    assert r["diverged"] is True and r["rms"] == np.inf
