"""Issue 8 item 6: SDP estimation and fitting do not depend on the units of u and y.

Hypothesis over scale factors 1e-9..1e9 on u and y: the model identified from (c_u u, c_y y) is
the model identified from (u, y) expressed in the new units - a_i{c_u s} unchanged, b_j scaled
by c_y / c_u, the offset by c_y - and the NVR-at-bound verdict is the same.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, example, given, settings
from hypothesis import strategies as st
from signals import random_levels

from pidplus import SDPModel
from pidplus.ident._fit import fit
from pidplus.ident._sdp import sdp

pytestmark = pytest.mark.slow


def _data():
    rng = np.random.default_rng(4)
    u = random_levels(1200, 0.0, 2.0, (5, 30), rng)
    true = SDPModel(a=["-0.8 + 0.15*u[k-1]"], b=[0.5], delay=1, offset=0.3)
    y = true.simulate(u, y0=[0.0]) + 0.03 * rng.standard_normal(u.size)
    return u, y


U, Y = _data()


def _identify(u, y):
    res = sdp(u, y, (1, 1, 1), states={"a1": "u[k-1]"}, offset=True)
    return res, fit(res, forms={"a1": "linear"})


BASE_RES, BASE = _identify(U, Y)


# each example is a full SDP estimation + fit (~1 s): few examples, no shrinking, reproducible
@settings(max_examples=6, deadline=None, derandomize=True, phases=(Phase.explicit, Phase.generate),
          suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(-9, 9), st.integers(-9, 9))
@example(-9, 9)
@example(9, -9)
@example(5, -4)
def test_rescaling_u_and_y_gives_the_same_model(eu, ey):
    cu, cy = 10.0**eu, 10.0**ey
    res, model = _identify(cu * U, cy * Y)
    assert res.nvr_at_bound == BASE_RES.nvr_at_bound
    # the one-step fit and the smoothed SDP are the same in relative terms
    assert res.rt2 == pytest.approx(BASE_RES.rt2, abs=1e-6)
    np.testing.assert_allclose(res["a1"].estimate, BASE_RES["a1"].estimate, rtol=1e-4, atol=1e-6)
    for s in (0.2, 1.0, 1.8):
        a0, b0 = BASE.frozen(u=s)
        a1, b1 = model.frozen(u=cu * s)
        np.testing.assert_allclose(a1, a0, rtol=1e-4, atol=1e-7)
        np.testing.assert_allclose(b1, b0 * cy / cu, rtol=1e-4)
    assert model.offset.value == pytest.approx(BASE.offset.value * cy, rel=1e-4)
    i0, i1 = BASE.meta["identification"], model.meta["identification"]
    assert i1["rt2"] == pytest.approx(i0["rt2"], abs=1e-6)
