"""Bumpless start, checked directly for every controller structure (runtime/_controller.py).

Started at a steady state (u0, y0) of the design model, with the setpoint at y0 and the plant
reading y0, the controller's first output is u0 and it stays there: the integral state of the
start (``initial_state``/``_start_z``) makes -k x_0 = u0 with x_0 = [z, s0, 0, s0.., u0..],
s0 = 0 (unity: the error states) or -y0 (CAPTAIN feedback and forward path: the states act on -y
or -y_hat).  The check is against u0 itself, not against another copy of the controller, at
operating points away from zero (so a wrong s0 or a dropped term moves the output), for the
scalar controller (state and incremental laws), the batch controller and the closed loop with
the plant.
"""

from __future__ import annotations

import numpy as np
import pytest

from pidplus import LQ, SDPModel, SDPPIDPlus
from pidplus.runtime._controller import STRUCTURES


def _model(n: int, delay: int, nb: int) -> SDPModel:
    poles = np.linspace(0.35, 0.7, n)
    a = [float(v) for v in np.poly(poles)[1:]]
    a_s: list = list(a)
    a_s[0] = f"{a[0]!r} + 0.03*tanh(y[k-1]/4)"  # state-dependent: the steady state is not linear
    b = [0.6, 0.25, 0.1][:nb]
    b_s: list = list(b)
    b_s[0] = f"{b[0]!r}*(1 + 0.05*tanh(u[k-{delay}]/3))"
    return SDPModel(a=a_s, b=b_s, delay=delay, dt=1.0)


def _steady_y(model: SDPModel, u0: float) -> float:
    """y0 with y0 = output(y0.., u0..): the fixed point of the model at the constant input u0."""
    ly, lu = model.lags
    y = 0.0
    for _ in range(5000):
        y_new = float(model.output(np.full(ly + 1, y), np.full(lu + 1, u0)))
        if y_new == y:
            break
        y = y_new
    assert abs(float(model.output(np.full(ly + 1, y), np.full(lu + 1, u0))) - y) <= 1e-13 * abs(y)
    return y


SHAPES = [(1, 1, 1, "pid+"), (1, 2, 2, "pi+"), (2, 1, 1, None), (2, 3, 2, None), (3, 2, 3, None)]


def _ctrl(shape, structure, law="state", scheduled=True, u0=2.5):
    n, delay, nb, form = shape
    model = _model(n, delay, nb)
    y0 = _steady_y(model, u0)
    design = LQ(Q=1.0, R=0.7, frozen={"y": y0, "u": u0}, scheduled=scheduled)
    c = SDPPIDPlus(model, design, form=form, structure=structure, law=law, u0=u0, y0=y0,
                   u_min=-10.0, u_max=10.0)
    return c, model, y0


def _scale(c: SDPPIDPlus) -> float:
    return float(np.sum(np.abs(np.asarray(c.k) * np.asarray(c.x))))


@pytest.mark.parametrize("structure", STRUCTURES)
@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: f"n{s[0]}d{s[1]}nb{s[2]}{s[3] or ''}")
@pytest.mark.parametrize("scheduled", [True, False])
def test_first_output_is_the_initial_input_at_steady_state(structure, shape, scheduled):
    c, _, y0 = _ctrl(shape, structure, scheduled=scheduled)
    u0 = c.u0
    assert abs(y0) > 1.0 and u0 == 2.5  # away from zero: a wrong start state shows
    tol = 1e-12 * max(_scale(c), 1.0)
    for k in range(8):
        u = c.step(y0, y0)
        assert abs(u - u0) <= tol, (k, u, u0)
    assert c.n_limited == 0 and c.n_nonfinite == 0


@pytest.mark.parametrize("shape", SHAPES[1:4], ids=lambda s: f"n{s[0]}d{s[1]}nb{s[2]}{s[3] or ''}")
def test_incremental_law_starts_bumpless(shape):  # (not the n = 1 PID+ form: Eq. 36 excludes it)
    c, _, y0 = _ctrl(shape, "unity", law="incremental")
    for _ in range(5):
        assert abs(c.step(y0, y0) - c.u0) <= 1e-12 * max(_scale(c), 1.0)


@pytest.mark.parametrize("structure", STRUCTURES)
def test_reset_to_another_operating_point_is_bumpless(structure):
    c, model, _ = _ctrl(SHAPES[3], structure)
    for u1 in (-3.0, 6.0):
        y1 = _steady_y(model, u1)
        c.reset(u0=u1, y0=y1)
        assert abs(c.step(y1, y1) - u1) <= 1e-12 * max(_scale(c), 1.0)


@pytest.mark.parametrize("structure", ["unity", "feedback"])
def test_batch_controller_starts_bumpless(structure):
    c, _, y0 = _ctrl(SHAPES[2], structure)
    b = c.batch(4)
    for _ in range(5):
        u = b.step(np.full(4, y0), np.full(4, y0))
        np.testing.assert_allclose(u, c.u0, rtol=1e-12)


@pytest.mark.parametrize("structure", STRUCTURES)
def test_closed_loop_with_the_plant_stays_at_the_operating_point(structure):
    """The plant (the design model) starts at rest at (u0, y0): nothing moves for 30 samples."""
    c, model, y0 = _ctrl(SHAPES[4], structure)
    ly, lu = model.lags
    Y, U = [y0] * (ly + 1), [c.u0] * (lu + 1)
    for _ in range(30):
        y = float(model.output(np.array(Y), np.array(U)))
        u = c.step(y0, y)
        Y, U = [0.0, y, *Y[1:-1]], [0.0, u, *U[1:-1]]  # Y[i] = y_(k-i), U[j] = u_(k-j) next sample
        assert abs(y - y0) <= 1e-10 * abs(y0) and abs(u - c.u0) <= 1e-10 * abs(c.u0)
