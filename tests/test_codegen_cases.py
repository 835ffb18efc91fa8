"""Shared cases for the code-generation equivalence tests (random models for every Table-1 case).

``CASES`` covers n 1-4, m 1-3 and delay 1-4 for every gain kind (fixed, affine with and without
the per-sample controllability check, lq, per-sample Riccati, pole placement), both n = 1 forms,
the incremental law, SDPs in y and u, saturation, a rate limit, manual/auto switches and NaN/inf
readings.  ``drive`` runs the Python controller and a generated one side by side, live.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from pidplus import LQ, Poles, SDPModel, SDPPIDPlus
from pidplus.sim.plants import bitumen_tank, reeling_machine

KINDS = ("fixed", "affine", "affine_b", "lq", "riccati", "place", "incremental", "pi+", "functions",
         "feedback")


@dataclass
class Case:
    name: str
    ctrl: SDPPIDPlus
    plant: SDPModel
    r: np.ndarray
    y0: float
    u0: float


def _stable_a(rng: np.random.Generator, n: int) -> list[float]:
    poles = rng.uniform(-0.3, 0.85, n)
    return np.poly(poles)[1:].tolist()


def _model(rng: np.random.Generator, n: int, m: int, delay: int, kind: str) -> tuple[SDPModel, dict]:
    a = _stable_a(rng, n)
    b = rng.uniform(0.2, 1.0, m).tolist()
    b[0] = abs(b[0]) + 0.3
    a = [float(v) for v in a]
    a_s: list[object] = list(a)
    b_s: list[object] = [float(v) for v in b]
    if kind == "functions":
        a_s[0] = (f"{a[0]!r} + 0.004*sqrt(abs(y[k-1]) + 1) + 0.002*log(1 + abs(u[k-2]))"
                  f" - 0.003*max(min(y[k-{max(1, n)}]/10, 1), -1)**2 + 0.002*exp(-abs(y[k-1])/10)"
                  f" + 0.001*clip(u[k-1], -2, 2) + 0.001*tanh(y[k-2] - u[k-3])")
    elif kind in ("affine_b", "lq", "place"):
        a_s[0] = f"{a[0]!r} + 0.01*tanh(y[k-1]/5)"
        j = 0 if kind in ("lq", "place") else m - 1
        b_s[j] = f"{b[j]!r}*(1 + 0.1*tanh(y[k-1]/5 - u[k-2]))"
    else:
        a_s[0] = f"{a[0]!r} + 0.01*tanh(y[k-1]/5) - 0.005*tanh(u[k-2])"
        if n >= 2:
            a_s[-1] = f"{a[-1]!r} + 0.005*tanh(u[k-1])"
    model = SDPModel(a=a_s, b=b_s, delay=delay, dt=1.0)
    return model, {"y": 0.0, "u": 0.0}


def make_case(seed: int, n: int, m: int, delay: int, kind: str) -> Case:
    rng = np.random.default_rng(seed)
    model, fz = _model(rng, n, m, delay, kind)
    form = "pi+" if kind in ("pi+", "incremental") and n == 1 else None
    law = "incremental" if kind == "incremental" else "state"
    nb = model.nb
    if kind == "place":
        N = (n + nb) if n >= 2 else (nb + (1 if form == "pi+" else 2))
        design = Poles(poles=np.linspace(0.1, 0.5, N).tolist())
    elif kind == "riccati":
        design = LQ(Q=1.0, R=1.0, frozen=fz, per_sample=True, max_iter=30)
    elif kind == "fixed":
        design = LQ(Q=1.0, R=1.0, frozen=fz, scheduled=False)
    else:
        design = LQ(Q=1.0, R=0.5, frozen=fz)
    dc = float(np.sum(model.frozen(**fz)[1]) / (1 + np.sum(model.frozen(**fz)[0])))
    T = 90
    r = np.zeros(T)
    r[5:] = 2.0
    r[50:] = -1.5
    u_lim = 0.8 * 2.0 / abs(dc)  # the steady input for r = 2 is 1/0.8 of the limit: saturation
    du = 0.4 * u_lim if seed % 2 else None
    structure = "feedback" if kind == "feedback" else "unity"
    # the feedback structure starts away from zero so that s0 = -y0 enters the bumpless start
    y0 = 0.5 if kind == "feedback" else 0.0
    u0 = y0 / dc if kind == "feedback" else None
    ctrl = SDPPIDPlus(model, design, u_min=-u_lim, u_max=u_lim, du_max=du, form=form, law=law,
                      structure=structure, u0=u0, y0=y0)
    return Case(f"{kind}-n{n}m{m}d{delay}", ctrl, model, r, y0, 0.0 if u0 is None else u0)


def _grid(kind: str, k: int) -> list[tuple[int, int, int]]:
    """k (n, m, delay) combinations covering every value of each (a Latin-style walk)."""
    out = []
    for i in range(k):
        n = 1 + i % 4
        m = 1 + (i // 4 + i) % 3
        d = 1 + (i * 3 + i // 3) % 4
        if kind in ("lq", "place") and kind == "lq":
            d = 1  # b_1 varies: the input vector g varies (the plain Eq. 30 kind)
        out.append((n, m, d))
    return out


def all_cases() -> list[Case]:
    cases = []
    for ki, kind in enumerate(KINDS):
        combos = _grid(kind, 6 if kind not in ("riccati",) else 4)
        if kind in ("pi+",):
            combos = [(1, m, d) for m, d in ((1, 1), (2, 3), (3, 2), (1, 4))]
        if kind == "incremental":
            combos = [(1, 1, 2), (2, 2, 1), (3, 1, 3), (4, 3, 4), (2, 3, 2)]
        if kind == "feedback":
            combos = [(1, 1, 1), (2, 2, 1), (3, 1, 2), (4, 2, 3)]
        for ci, (n, m, d) in enumerate(combos):
            cases.append(make_case(1000 * ki + ci, n, m, d, kind))
    return cases


def demo_cases() -> list[Case]:
    out = []
    for demo in (reeling_machine(), bitumen_tank()):
        c = demo.controller()
        out.append(Case(demo.name, c, demo.plant, demo.r, demo.y0, demo.u0))
    return out


def scenario(case: Case, seed: int = 0) -> tuple[np.ndarray, np.ndarray, dict[int, float], dict[int, object]]:
    """Setpoints, measurement noise, faults {sample: bad reading} and operator events
    {sample: manual value or "auto"} for a closed-loop run."""
    T = case.r.size
    noise = np.random.default_rng(seed).normal(0.0, 0.01 * max(1.0, float(np.max(np.abs(case.r)))), T)
    # issue 13: NaN, inf, overflowing readings (|y| >= SIGNAL_MAX), also while in manual mode
    faults = {T // 5: math.nan, T // 5 + 1: math.nan, 2 * T // 3: math.inf, 2 * T // 3 + 3: -math.inf,
              T // 2: 1e308, T // 2 + 1: -1e308, T // 3 + 2: math.nan, 3 * T // 4 + 1: 1e200}
    c = case.ctrl
    u_mid = 0.5 * (max(c.u_min, -1e6) + min(c.u_max, 1e6))
    # manual values move at most du_max per sample (rate-limited) unless bypass_rate
    events: dict[int, object] = {T // 3: u_mid, T // 3 + 6: "auto", 3 * T // 4: c.u_max + 1.0,
                                 3 * T // 4 + 3: "auto", 5 * T // 6: ("bypass", c.u_max),
                                 5 * T // 6 + 2: "auto"}
    return case.r, noise, faults, events


def closed_loop(case: Case, ctrl, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``ctrl`` (Python or generated, freshly reset) in closed loop with the case's plant, with
    measurement noise, the faults and the operator events of :func:`scenario`; returns (y, u)."""
    r, noise, faults, events = scenario(case, seed)
    plant = case.plant
    ctrl.reset()
    ly, lu = plant.lags
    L = max(ly, lu) + 1
    T = r.size
    yp = np.full(T + L, case.y0)
    up = np.full(T + L, case.u0)
    y, u = np.empty(T), np.empty(T)
    for k in range(T):
        i = k + L
        yp[i] = float(plant.output(yp[i : i - ly - 1 : -1], up[i : i - lu - 1 : -1]))
        y[k] = yp[i]
        ym = faults.get(k, yp[i] + noise[k])
        ev = events.get(k)
        if ev == "auto":
            ctrl.set_auto()
        elif isinstance(ev, tuple):
            ctrl.set_manual(ev[1], bypass_rate=True)
        elif ev is not None:
            ctrl.set_manual(ev)
        u[k] = ctrl.step(r[k], ym)
        up[i] = u[k]
    return y, u


#: rejected samples of the scenario (every fault of :func:`scenario`)
N_FAULTS = 8


def law_scale(ctrl: SDPPIDPlus) -> float:
    """sum |k_i x_i| of the last sample: the magnitude the law's rounding is relative to."""
    return float(np.sum(np.abs(np.asarray(ctrl.k) * np.asarray(ctrl.x))))


def test_cases_cover_table1():
    cases = all_cases()
    kinds = {c.ctrl.plan.kind for c in cases}
    assert kinds == {"fixed", "affine", "lq", "riccati", "place"}
    ns = {c.ctrl.plan.n for c in cases}
    ms = {c.ctrl.plan.nb - c.ctrl.model.delay + 1 for c in cases}
    ds = {c.ctrl.model.delay for c in cases}
    assert ns == {1, 2, 3, 4} and ms == {1, 2, 3} and ds == {1, 2, 3, 4}
    assert {c.ctrl.form for c in cases} == {"pid+", "pi+"}
    assert {c.ctrl.law for c in cases} == {"state", "incremental"}
    assert {c.ctrl.structure for c in cases} == {"unity", "feedback"}
    assert any(c.ctrl.plan.check_each for c in cases) and any(c.ctrl.du_max for c in cases)


def test_scenarios_exercise_faults_manual_and_limits():
    case = all_cases()[10]
    y, u = closed_loop(case, case.ctrl)
    c = case.ctrl
    assert np.all(np.isfinite(u)) and c.n_nonfinite == N_FAULTS and c.n_limited > 0
    T = u.size
    assert c.du_max is None  # (case 10): the manual value is applied at once
    assert u[T // 3] == pytest.approx(0.5 * (c.u_min + c.u_max))  # the manual value is applied
    assert u[T // 3 + 2] == u[T // 3]  # ... also at a NaN reading
    assert u[3 * T // 4] == u[3 * T // 4 + 1] == c.u_max  # beyond the limit: clipped (also at 1e200)
    assert u[5 * T // 6] == c.u_max


def test_manual_value_is_rate_limited_unless_bypassed():
    case = next(cs for cs in all_cases() if cs.ctrl.du_max is not None)
    y, u = closed_loop(case, case.ctrl)
    c, T = case.ctrl, u.size
    du = np.abs(np.diff(u))
    k = 3 * T // 4
    assert np.all(du[k - 1 : k + 2] <= c.du_max * (1 + 1e-12))  # manual, rate-limited (NaN at k + 1)
    assert u[5 * T // 6] == c.u_max and du[5 * T // 6 - 1] > c.du_max  # bypass_rate=True


if __name__ == "__main__":  # pragma: no cover
    pytest.main([__file__])
