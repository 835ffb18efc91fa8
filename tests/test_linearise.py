"""Model properties: equilibria (steady states) and the local linearisation (issue 26, issue 23 item 4).

The Jacobian of the one-step map is checked against an analytic derivative written independently of
the model code (random polynomial SDPs), the equilibrium against simulating to steady state.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from pidplus.errors import ModelError
from pidplus.model import Linearisation, SDPModel, steady_state_u, steady_state_y


def _random_model(rng: np.random.Generator):
    """A random SDP with quadratic parameters in one signal lag each, and the analytic Jacobian."""
    n, m, delay = int(rng.integers(1, 3)), int(rng.integers(1, 3)), int(rng.integers(1, 3))
    specs = []  # (kind 'a'/'b', lag multiplied, signal, signal lag, coefficients c0, c1, c2)
    texts_a, texts_b = [], []
    for i in range(1, n + 1):
        sig, lag = ("y" if rng.random() < 0.6 else "u"), int(rng.integers(1, 4))
        c = rng.normal(0, [0.3, 0.05, 0.005]).tolist()
        specs.append(("a", i, sig, lag, c))
        texts_a.append(f"{c[0]!r} + {c[1]!r}*{sig}[k-{lag}] + {c[2]!r}*{sig}[k-{lag}]**2")
    for j in range(delay, delay + m):
        sig, lag = ("y" if rng.random() < 0.5 else "u"), int(rng.integers(1, 4))
        c = rng.normal(0, [1.0, 0.05, 0.005]).tolist()
        specs.append(("b", j, sig, lag, c))
        texts_b.append(f"{c[0]!r} + {c[1]!r}*{sig}[k-{lag}] + {c[2]!r}*{sig}[k-{lag}]**2")
    off_lag = int(rng.integers(1, 3))
    oc = rng.normal(0, [1.0, 0.1]).tolist()
    model = SDPModel(a=texts_a, b=texts_b, delay=delay, offset=f"{oc[0]!r} + {oc[1]!r}*u[k-{off_lag}]")

    def jac(Y, U):
        """d y_k / d y_(k-l) and d y_k / d u_(k-l) for l = 1..3, by hand."""
        dY, dU = np.zeros(4), np.zeros(4)
        for kind, lag, sig, slag, c in specs:
            s = (Y if sig == "y" else U)[slag]
            val = c[0] + c[1] * s + c[2] * s * s
            dval = c[1] + 2.0 * c[2] * s
            sign, mult = (-1.0, Y) if kind == "a" else (1.0, U)
            (dY if kind == "a" else dU)[lag] += sign * val  # the coefficient itself
            (dY if sig == "y" else dU)[slag] += sign * dval * mult[lag]  # its dependence
        dU[off_lag] += oc[1]
        return dY, dU

    return model, jac


@pytest.mark.parametrize("seed", range(40))
def test_jacobian_matches_the_analytic_derivative_on_random_sdp_models(seed):
    rng = np.random.default_rng(seed)
    model, jac = _random_model(rng)
    y0, u0 = float(rng.normal(0, 5)), float(rng.normal(0, 5))
    lin = model.linearise(u0, y0)
    ly, lu = model.lags
    dY, dU = jac([math.nan] + [y0] * 3, [math.nan] + [u0] * 3)
    alpha = np.zeros(4)
    alpha[1 : lin.a.size + 1] = lin.a
    beta = np.zeros(4)
    beta[1 : lin.b.size + 1] = lin.b
    scale = 1.0 + np.max(np.abs(np.concatenate([dY, dU])))
    np.testing.assert_allclose(-alpha, dY, rtol=0, atol=1e-8 * scale)
    np.testing.assert_allclose(beta, dU, rtol=0, atol=1e-8 * scale)
    # the tangent model passes through the point: y0 = -sum a y0 + sum b u0 + offset + residual
    f0 = float(model.output([y0] * (ly + 1), [u0] * (lu + 1)))
    assert lin.residual == pytest.approx(f0 - y0, abs=1e-12 * (1 + abs(f0)))
    assert -lin.a.sum() * y0 + lin.b.sum() * u0 + lin.offset == pytest.approx(y0, abs=1e-9 * (1 + abs(y0)))


def test_linear_model_linearisation_is_its_own_coefficients_exactly():
    m = SDPModel(a=[-1.2, 0.35], b=[0.5, 0.25], delay=2, offset=3.0)
    u0, y0 = m.steady_state(u=2.0)
    assert y0 == pytest.approx((0.75 * 2.0 + 3.0) / (1 - 1.2 + 0.35))
    lin = m.linearise(u0, y0)
    assert lin.a.tolist() == [-1.2, 0.35] and lin.b.tolist() == [0.0, 0.5, 0.25]
    assert lin.delay == 2 and lin.residual == pytest.approx(0.0, abs=1e-10)
    assert lin.gain == pytest.approx(0.75 / 0.15)
    assert lin.offset == pytest.approx(3.0)
    np.testing.assert_allclose(sorted(lin.poles.real), sorted(np.roots([1, -1.2, 0.35]).real))


def test_frozen_model_differs_from_linearisation_when_the_factorisation_carries_the_nonlinearity():
    # y = -a1(y) y + b1 u + c with a1 = -0.2 - 0.05 y: the static map is in a1(y) y
    m = SDPModel(a=["-0.2 - 0.05*y[k-1]"], b=[1.0], offset=0.5)
    u0, y0 = m.steady_state(y=4.0)
    a_fr, _ = m.frozen(y=4.0)
    lin = m.linearise(u0, y0)
    # analytic: d/dy of (0.2 + 0.05 y) y = 0.2 + 0.1 y -> alpha = -(0.2 + 0.4) = -0.6; frozen a1 = -0.4
    assert a_fr[0] == pytest.approx(-0.4)
    assert lin.a[0] == pytest.approx(-0.6, abs=1e-10)
    assert lin.gain == pytest.approx(1.0 / 0.4, rel=1e-9)


@pytest.mark.parametrize("seed", range(20))
def test_equilibrium_is_where_the_simulation_settles(seed):
    rng = np.random.default_rng(100 + seed)
    # a stable first/second-order SDP: mild state dependence around a stable linear model
    p = float(rng.uniform(0.2, 0.8))
    m = SDPModel(
        a=[f"{-p!r} + {float(rng.uniform(-0.01, 0.01))!r}*y[k-1]", float(rng.uniform(-0.05, 0.05))],
        b=[f"{float(rng.uniform(0.5, 2.0))!r} + {float(rng.uniform(-0.02, 0.02))!r}*u[k-2]"],
        delay=int(rng.integers(1, 3)),
        offset=float(rng.normal(0, 1)),
    )
    u = float(rng.uniform(-2, 2))
    u0, y0 = m.steady_state(u=u)
    lin = m.linearise(u0, y0)
    assert lin.residual == pytest.approx(0.0, abs=1e-9 * (1 + abs(y0)))
    if not lin.stable:
        pytest.skip("unstable equilibrium drawn")
    ly, _ = m.lags
    y = m.simulate(np.full(3000, u), y0=[0.9 * y0 + 0.1] * ly)
    assert y[-1] == pytest.approx(y0, abs=1e-8 * (1 + abs(y0)))
    # and the other way round: the input that holds y0
    assert m.steady_state(y=y0, guess=0.0)[0] == pytest.approx(u, abs=1e-8 * (1 + abs(u)))


def test_steady_state_functions_and_errors():
    m = SDPModel(a=[-0.5], b=[2.0], offset=1.0, bounds={"y": (0.0, 10.0)})
    assert steady_state_y(m, 1.0) == pytest.approx(6.0)
    assert steady_state_u(m, 6.0) == pytest.approx(1.0)
    with pytest.raises(ModelError, match="exactly one"):
        m.steady_state()
    with pytest.raises(ModelError, match="exactly one"):
        m.steady_state(u=1.0, y=2.0)
    flat = SDPModel(a=[-1.0], b=[0.0], offset=1.0)  # y = y + 1: no steady state anywhere
    with pytest.raises(ModelError, match="no steady state"):
        flat.steady_state(u=1.0)
    with pytest.raises(ModelError, match="finite"):
        m.linearise(math.nan, 1.0)
    assert isinstance(m.linearise(1.0, 6.0), Linearisation)


def test_comparison_and_cli_use_the_model_layer_steady_state():
    from pidplus.evaluation import _comparison

    assert _comparison.steady_state_y is steady_state_y
    assert _comparison.steady_state_u is steady_state_u
