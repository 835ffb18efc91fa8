"""The pH demonstrator: its identified model against the first-principles CSTR, its closed loop, its CLI."""

from __future__ import annotations

import numpy as np
import pytest

from pidplus.sim.plants import PHCSTR, demonstrator, ph_model


def _tangent(plant: PHCSTR, pH: float) -> tuple[float, float]:
    """(a1, b1) of the plant's local linearisation at pH: residence-time pole, titration slope."""
    q = plant.steady_input(pH)
    h = 1e-5
    K = (plant.steady_output(q + h) - plant.steady_output(q - h)) / (2 * h)
    phi = np.exp(-plant.dt / plant.residence_time(q))
    return -phi, (1.0 - phi) * K


@pytest.mark.parametrize("pH", [5.0, 6.0, 6.5, 7.0, 8.0, 9.0])
def test_frozen_model_is_the_plants_local_linearisation(pH):
    m, plant = ph_model(), PHCSTR()
    a, b = m.frozen(y=pH)
    a1, b1 = _tangent(plant, pH)
    assert a[0] == pytest.approx(a1, abs=0.04)  # the residence-time pole (0.844 nominal)
    assert b[0] == pytest.approx(b1, rel=0.15)  # the local gain of the titration curve


def test_model_gain_changes_many_fold_and_equilibria_follow_the_titration_curve():
    m, plant = ph_model(), PHCSTR()
    gains = [m.frozen(y=v)[1][0] for v in (6.5, 8.0)]
    assert gains[1] / gains[0] > 5.0
    a1 = m.frozen(y=7.0)[0][0]
    for pH in (5.0, 7.0, 9.0):  # the model's equilibrium input at pH: ((1 + a1) y - c(y)) / b1(y)
        Y = np.full(3, pH)
        c = float(m.output(Y, np.zeros(3))) + a1 * pH
        b1 = float(m.output(Y, np.ones(3))) + a1 * pH - c
        assert ((1 + a1) * pH - c) / b1 == pytest.approx(plant.steady_input(pH), abs=0.3)


def test_ph_demonstrator_runs_across_the_curve():
    d = demonstrator("ph")
    res = d.run()
    assert np.all(np.isfinite(res.y))
    for k0, k1, level in ((100, 120, 9.0), (220, 240, 5.0), (340, 360, 7.0)):
        assert np.max(np.abs(res.y[k0:k1] - level)) < 0.1  # each setpoint reached before the next move
    assert res.y[-1] == pytest.approx(7.0, abs=0.1)  # the buffer step rejected
    assert d.u_min <= res.u.min() and res.u.max() <= d.u_max
