"""An SDP model may not invent an inverse response the record does not show (issue 26).

On the coupled tanks (two Torricelli tanks in series, ``CoupledTanks``: second order, no inverse
response) the best-fitting n = 2, m = 2 SDP candidate turned its local b1 negative above 15 cm, a
first-sample dip the free-run fit hardly weighs, and its design was unstable on the plant.
``fit`` now rejects such candidates unless the record's own steps show an inverse response
(``_data_inverse``); a plant that has one keeps it.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pidplus.ident import fit
from pidplus.ident._fit import _data_inverse, _inverse_response
from pidplus.ident._sdp import sdp
from pidplus.sim.plants import CoupledTanks


def _steps(levels, hold):
    return np.concatenate([np.full(hold, v) for v in levels])


def _linear_record(b1, b2, seed, noise=0.01, pole=0.9):
    """y_k = pole y_(k-1) + b1 u_(k-1) + b2 u_(k-2) + noise, under held random steps."""
    rng = np.random.default_rng(seed)
    u = _steps(rng.uniform(0.0, 10.0, 12), 60)
    y = np.zeros(u.size)
    for k in range(2, u.size):
        y[k] = pole * y[k - 1] + b1 * u[k - 1] + b2 * u[k - 2]
    return u, y + rng.normal(0.0, noise * np.ptp(y), y.size)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), lead=st.floats(0.2, 1.0), noise=st.floats(0.001, 0.01))
def test_data_inverse_sees_an_inverse_response_and_only_that(seed, lead, noise):
    """A lead against the gain's sign (a real zero outside the unit circle) is seen; its mirror is not.

    b1 = -lead, b2 = lead + 0.2: gain 0.2 / 0.1 = 2 > 0 and the first response sample -lead per unit
    step (its zero at (lead + 0.2) / lead > 1); the mirror b1 = +lead, b2 = 0.2 - lead has the same
    gain and no inverse response (its zero (lead - 0.2) / lead inside the unit circle).
    """
    u, y = _linear_record(-lead, lead + 0.2, seed, noise)
    assert _data_inverse(u, y, 1)
    u, y = _linear_record(lead, 0.2 - lead, seed, noise)
    assert not _data_inverse(u, y, 1)


def test_data_inverse_is_false_without_steps_or_on_bad_input():
    rng = np.random.default_rng(0)
    assert not _data_inverse(np.zeros(200), rng.normal(size=200), 1)  # no step at all
    assert not _data_inverse(np.ones(5), np.ones(5), 1)  # too short
    assert not _data_inverse(np.r_[np.zeros(100), np.ones(100)], np.full(200, np.nan), 1)
    t = np.arange(500)
    assert not _data_inverse(np.sin(0.01 * t), rng.normal(size=500), 1)  # smooth input: no step at all


def _tanks_record(seed=26):
    plant = CoupledTanks()
    u = _steps([8.0, 5.0, 11.0, 6.5, 13.5, 4.5, 10.0, 15.0, 8.0], 150)
    y = plant.simulate(u)
    return u, y + np.random.default_rng(seed).normal(0.0, 0.002 * np.ptp(y), y.size)


def _local_zeros(model, points=7):
    """The local numerator's zeros at the model's equilibria across its range (numpy roots)."""
    lo, hi = model.bounds["y"]
    out = []
    for yv in np.linspace(lo, hi, points):
        u0, y0 = model.steady_state(y=float(yv))
        b = np.trim_zeros(np.asarray(model.linearise(u0, y0).b, float), "f")
        out.append((float(yv), np.roots(b), float(np.sum(b))))
    return out


@pytest.mark.parametrize("seed", [26, pytest.param(3, marks=pytest.mark.slow)])  # seed 3: ~1 min
def test_coupled_tanks_sdp_route_returns_no_invented_inverse_response(seed, monkeypatch):
    u, y = _tanks_record(seed)
    assert not _data_inverse(u, y, 1)  # the record's steps: no inverse response (the plant has none)
    states = {k: "y[k-1]" for k in ("a1", "a2", "b1", "b2")}
    res = sdp(u, y, (2, 2, 1), states=states, offset=True)
    # without the guard (a record that showed an inverse response would switch it off) the route
    # returns the best-fitting SDP model, and that one has the invented inverse response
    import pidplus.ident._fit as fit_mod

    with monkeypatch.context() as mp:
        mp.setattr(fit_mod, "_data_inverse", lambda *a, **k: True)
        unguarded = fit(res, dt=5.0, folds=2)
    assert not unguarded.is_linear and _inverse_response(unguarded) is not None
    model = fit(res, dt=5.0, folds=2)
    ident = model.meta["identification"]
    # with it every SDP form of this structure has one, so the constant-parameter model is returned
    assert model.is_linear
    zeros = _local_zeros(model, 1)[0][1]  # independently: numpy's roots of the numerator
    if any(abs(z.imag) < 1e-9 and z.real > 1.0 for z in zeros):
        # the constant-parameter fit of this structure has it too: the route says so in one note
        assert ident["inverse_response"] is not None
        assert any("inverse response" in n and "b1=const" in n for n in ident["notes"])
    else:
        assert "inverse_response" not in ident


def test_coupled_tanks_b1_constant_gives_an_sdp_model_without_inverse_response():
    """The remedy the note names: the leading b constant, the other SDPs on y[k-1]."""
    u, y = _tanks_record()
    states = {"a1": "y[k-1]", "a2": "y[k-1]", "b2": "y[k-1]"}
    model = fit(sdp(u, y, (2, 2, 1), states=states, offset=True), dt=5.0, folds=2)
    assert not model.is_linear
    assert "inverse_response" not in model.meta["identification"]
    for yv, zeros, total in _local_zeros(model):
        assert total > 0
        assert not [z for z in zeros if abs(z.imag) < 1e-9 and z.real > 1.0], (yv, zeros)


def test_a_real_inverse_response_is_kept():
    """An SDP plant with an inverse response everywhere: the route keeps a model that has it."""
    rng = np.random.default_rng(4)
    u = _steps(rng.uniform(0.0, 10.0, 16), 60)
    y = np.zeros(u.size)
    for k in range(2, u.size):
        a1 = -0.85 + 0.01 * y[k - 1]  # pole 0.85 - 0.01 y: state dependent
        y[k] = -a1 * y[k - 1] - 0.3 * u[k - 1] + 0.45 * u[k - 2]
    y = y + rng.normal(0.0, 0.003 * np.ptp(y), y.size)
    assert _data_inverse(u, y, 1)
    model = fit(sdp(u, y, (1, 2, 1), states={"a1": "y[k-1]"}, offset=True), dt=1.0, folds=2)
    assert not model.is_linear
    assert _inverse_response(model) is not None
    for _, zeros, total in _local_zeros(model, 5):
        assert total > 0 and any(z.real > 1.0 for z in zeros)


@settings(max_examples=200, deadline=None)
@given(b1=st.floats(-5, 5).filter(lambda v: abs(v) > 1e-3), b2=st.floats(-5, 5))
def test_inverse_lead_of_two_terms_is_a_real_zero_beyond_one(b1, b2):
    """For b1 z + b2 with |b1| >= 10 % of max |b|: an inverse lead iff the zero -b2/b1 is real and > 1
    (numpy's root, an independent route), the sum of b not zero."""
    from pidplus.ident._fit import _inverse_lead

    if abs(b1) < 0.1 * max(abs(b1), abs(b2)) or abs(b1 + b2) < 1e-9:
        return  # the lead is b2 (a delay the fit rounds away), or no static gain
    zero = np.roots([b1, b2])
    beyond = zero.size == 1 and abs(zero[0].imag) < 1e-12 and zero[0].real > 1.0
    assert _inverse_lead([b1, b2]) == beyond
