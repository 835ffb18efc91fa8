"""Margins judged on the plant (issue 26): Ms of a controller on a plant's own linearisations.

:func:`pidplus.control.modulus_margin` judges an SDP-PID+ loop on its design model, and the tuning
of a PI (:func:`pidplus.evaluation.tune_pid`) judges its Ms on the identified model's
linearisations.  Where the model is wrong (the pH CSTR's identified gain is 4x too low near pH 8)
neither says whether the loop holds on the plant.  Here the plant's own sampled linearisation at
each equilibrium (:meth:`pidplus.sim.plants.ODEPlant.sampled_linearisation`: one sample of the plant's own
integration under the zero-order hold) is closed with the controller's linear map there
(:func:`pidplus.control.frozen_controller` for an SDP-PID+ controller, its gain the schedule's at
the measured y; :func:`pidplus.control.pid_controller` for the baseline PID/PI), and Ms = max
|1/(1 + L)| over the unit circle, inf where the closed loop is unstable
(:func:`pidplus.control.plant_margin`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from pidplus.control._margins import SS, pid_controller, plant_margin, plant_modulus_margin

__all__ = ["PlantPoint", "ms_on_plant", "plant_points", "range_levels"]

#: (u, y, (A, B, C, D)) of one equilibrium of a plant
PlantPoint = tuple[float, float, SS]


def range_levels(levels: Sequence[float], n: int = 5) -> list[float]:
    """Return the scenario's setpoints and ``n`` points evenly across the range they span (sorted)."""
    lv = [float(v) for v in levels]
    grid = np.linspace(min(lv), max(lv), int(n)).tolist() if n > 0 else []
    return sorted(set(lv) | {float(v) for v in grid})


def plant_points(plant: Any, ys: Sequence[float], d: Any = None) -> list[PlantPoint]:
    """Return the plant's linearisation at the equilibrium of every output in ``ys`` (unreachable skipped)."""
    return [(u, y, plant.sampled_linearisation(u, d)) for u, y in plant.equilibria(ys, d)]


def _pid_ss(ctrl: Any, i: int = 0) -> SS:
    p = ctrl._p
    kp, ki, kd, tf = (float(np.ravel(p[n])[min(i, np.size(p[n]) - 1)]) for n in ("kp", "ki", "kd", "tf"))
    return pid_controller(kp, ki, kd, tf, float(ctrl.dt))


def ms_on_plant(ctrl: Any, points: Sequence[PlantPoint], at: str = "input") -> float:
    """Return the worst Ms of a controller over a plant's equilibria (inf if any loop is unstable).

    ``ctrl``: an :class:`pidplus.runtime.SDPPIDPlus` (a controller file's, a tuned one) or a
    :class:`pidplus.evaluation.baselines.PID` (one run of it: the first).  ``points`` from
    :func:`plant_points`.  ``at``: where the loop is broken (:data:`pidplus.control.BREAKS`).
    """
    if hasattr(ctrl, "schedule"):
        return plant_modulus_margin(ctrl, list(points), at=at)
    worst = 1.0
    k = _pid_ss(ctrl)
    for _, _, lin in points:
        worst = max(worst, plant_margin(lin, k, at=at))
        if not math.isfinite(worst):
            break
    return worst
