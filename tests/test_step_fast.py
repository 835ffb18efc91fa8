"""The flat automatic sample of ``SDPPIDPlus.step`` (issue 11) against the general path, and the
fused expression closures against plain left-to-right float arithmetic: bit for bit."""

from __future__ import annotations

import copy
import math
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pidplus import LQ, SDPModel, SDPPIDPlus
from pidplus.model.expr import parse
from pidplus.sim.plants import bitumen_tank, reeling_machine


def _general(ctrl: SDPPIDPlus) -> SDPPIDPlus:
    """A copy of ``ctrl`` that always runs the general path (the flat sample switched off)."""
    g = copy.copy(ctrl)
    g._lean_cfg = None
    g._bind()
    return g


def _random_controller(seed: int) -> SDPPIDPlus:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 4))
    delay = int(rng.integers(1, 5))
    m = int(rng.integers(1, 3)) if n == 1 else 1
    a = [float(v) for v in np.poly(rng.uniform(0.2, 0.8, n))[1:]]
    sig = ["u[k-1]", "u[k-2]", "y[k-1]", "y[k-2]"][int(rng.integers(0, 4))]
    spec: list = list(a)
    spec[0] = f"{a[0]!r} + 0.002*{sig} - 0.001*{sig}**2"
    b = [float(v) for v in rng.uniform(0.2, 1.0, m)]
    model = SDPModel(a=spec, b=b, delay=delay, dt=1.0)
    kw: dict = {}
    if rng.random() < 0.7:
        kw.update(u_min=-float(rng.uniform(0.3, 2.0)), u_max=float(rng.uniform(0.3, 2.0)))
    if rng.random() < 0.4:
        kw["du_max"] = float(rng.uniform(0.05, 0.5))
    if n == 1 and rng.random() < 0.3:
        kw["form"] = "pi+"
    if rng.random() < 0.3:
        kw["structure"] = "feedback"
    design = LQ(Q=1.0, R=float(rng.uniform(0.5, 5.0)), frozen={"y": 0.0, "u": 0.0})
    if rng.random() < 0.2:  # a linear model: a fixed gain
        design = LQ(Q=1.0, R=2.0)
        model = SDPModel(a=a, b=b, delay=delay, dt=1.0)
    return SDPPIDPlus(model, design, **kw)


def _drive(ctrl: SDPPIDPlus, seed: int, T: int = 160) -> list:
    """Readings with noise, NaN/inf, a NaN setpoint, manual spells, u_applied and moved limits."""
    rng = np.random.default_rng(seed)
    out = []
    y, scale = ctrl.y0, max(abs(ctrl.y0), 1.0)
    for t in range(T):
        r = ctrl.y0 + (0.5 if t < 80 else -0.8) * scale
        yy = y + rng.normal(0.0, 0.01 * scale)
        ua = None
        if t in (20, 21):
            yy = math.nan
        if t == 30:
            yy = math.inf
        if t == 35:
            r = math.nan
        if t == 45:
            ctrl.set_manual(ctrl.u0 + 0.1)
        if t == 55:
            ctrl.set_auto()
        if 60 <= t < 63:
            ua = 0.9 * ctrl.u_history[0]
        if t == 100 and ctrl.u_history[0] > ctrl.u_min:
            ctrl.set_limits(u_max=ctrl.u_history[0])
        if t == 130:
            ctrl.set_limits(u_max=ctrl.u_max + 5.0)
        u = ctrl.step(r, yy, ua) if ua is not None else ctrl.step(r, yy)
        out.append((u, ctrl.k.tolist(), ctrl.x.tolist(), ctrl.components, ctrl.n_limited,
                    ctrl.n_nonfinite, ctrl.n_uncontrollable, ctrl.u_history, ctrl.y_history))
        y = 0.7 * y + 0.3 * (ctrl.y0 + 2.0 * (u - ctrl.u0))  # a crude stable plant
    return out


def _same(a: list, b: list) -> None:
    assert repr(a) == repr(b)  # bit for bit, NaN included


@pytest.mark.parametrize("seed", range(24))
def test_flat_sample_equals_the_general_path_bit_for_bit(seed):
    ctrl = _random_controller(seed)
    general = _general(ctrl)
    assert general._fast is None
    _same(_drive(ctrl, seed), _drive(general, seed))


def test_random_controllers_take_the_flat_sample():
    """The cases above run the flat sample (fixed and affine gains, n 1-3, PI+ and feedback)."""
    flat = [_random_controller(s) for s in range(24)]
    assert sum(c._fast is not None for c in flat) >= 18
    assert {c.schedule.n for c in flat if c._fast is not None} == {1, 2, 3}
    assert {c.schedule.kind for c in flat if c._fast is not None} == {"fixed", "affine"}


@pytest.mark.parametrize("demo", [reeling_machine, bitumen_tank])
@pytest.mark.parametrize("saturating", [False, True])
def test_demonstrators_flat_sample_equals_the_general_path(demo, saturating):
    d = demo()
    ctrl = d.controller()
    assert ctrl._fast is not None
    general = _general(ctrl)
    rng = np.random.default_rng(1)
    r = d.y0 + (1.0 if saturating else 0.05) * max(abs(d.y0), 100.0)
    for y in (d.y0 + rng.normal(0.0, 1.0, 400)).tolist():
        _same([ctrl.step(r, y), ctrl.k.tolist(), ctrl.x.tolist(), ctrl.components],
              [general.step(r, y), general.k.tolist(), general.x.tolist(), general.components])
    assert (ctrl.n_limited > 300) == saturating
    assert ctrl.n_limited == general.n_limited


def _case(which) -> SDPPIDPlus:
    if which == "reeling":
        return reeling_machine().controller()
    if which == "a2":  # a2 state-dependent: two gains vary (k_e, de)
        model = SDPModel(a=[-1.2, "0.35 + 0.01*y[k-1]"], b=[0.4], delay=1)
        return SDPPIDPlus(model, LQ(Q=1.0, R=1.0, frozen={"y": 0.0, "u": 0.0}), u_min=-5.0, u_max=5.0)
    if which == "a3":  # n = 3: the law's looped tail
        model = SDPModel(a=[-0.7, 0.1, "0.05 + 0.01*y[k-1]"], b=[0.4], delay=2)
        return SDPPIDPlus(model, LQ(Q=1.0, R=1.0, frozen={"y": 0.0, "u": 0.0}))
    return _random_controller(int(which))


@pytest.mark.parametrize("which", ["reeling", "a2", "a3", *range(6)])
def test_rejected_sample_after_the_schedule_restores_the_gain(which):
    """A sample whose state would not be finite is held, and the gain written by the schedule undone
    (one and several varying gains, the unrolled and the looped law)."""
    ctrl = _case(which)
    assert ctrl._fast is not None
    general = _general(ctrl)
    r = 600.0 if which == "reeling" else 1.0
    for c in (ctrl, general):
        c.step(r, 0.1 * r)
        c.step(r, 0.2 * r)
        k = c.k.tolist()
        c._z = math.inf  # (a state step() never commits) so that z + u_raw is not finite
        u = c.step(r, 0.3 * r)
        assert u == c.u_history[0] and c.n_nonfinite == 1
        assert c.k.tolist() == k
        c._z = 0.0
        c.step(r, 0.3 * r)
        assert c.k.tolist() != k  # the schedule does move these gains
    assert ctrl.k.tolist() == general.k.tolist()


@pytest.mark.parametrize("which", ["a2", "a3"])
def test_several_varying_gains_and_the_looped_law_equal_the_general_path(which):
    ctrl = _case(which)
    general = _general(ctrl)  # (before ctrl is driven)
    assert ctrl._fast is not None and general._fast is None
    _same(_drive(ctrl, 3), _drive(general, 3))


def test_restore_cases_are_covered():
    """The cases of the test above include several varying gains and the looped law."""
    assert _case("a2")._fast[3][6]  # more than one varying gain
    assert _case("a3")._fast[4] != 2  # the law's looped tail


def test_copies_and_pickles_keep_their_own_flat_sample():
    ctrl = reeling_machine().controller()
    for y in (0.0, 5.0, 9.0):
        ctrl.step(600.0, y)
    twins = [copy.copy(ctrl), copy.deepcopy(ctrl), pickle.loads(pickle.dumps(ctrl))]
    expected = [ctrl.step(600.0, 11.0), ctrl.x.tolist(), ctrl.k.tolist()]
    for twin in twins:
        assert twin._fast is not None
        assert twin._fast[-4] is twin._eh and twin._fast[-1] is twin._k and twin._eh is not ctrl._eh
        _same([twin.step(600.0, 11.0), twin.x.tolist(), twin.k.tolist()], expected)


def test_manual_mode_switches_the_flat_sample_off_and_back():
    ctrl = reeling_machine().controller()
    assert ctrl._fast is not None
    assert ctrl.du_max is None
    ctrl.set_manual(0.5)
    assert ctrl._fast is None and ctrl.manual_u == 0.5
    assert ctrl.step(600.0, 0.0) == 0.5
    ctrl.set_auto()
    assert ctrl._fast is not None


# -- fused expression closures ----------------------------------------------------------------
finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False).filter(lambda v: v != 0.0)
sample = st.tuples(st.sampled_from("yu"), st.integers(1, 4))


@settings(max_examples=300, deadline=None)
@given(a=finite, b=finite, c=finite, s1=sample, s2=sample, ops=st.tuples(st.sampled_from("+-"),
       st.sampled_from("+-")), power=st.sampled_from([None, 2, 3]), order=st.booleans(),
       data=st.lists(st.floats(min_value=-1e3, max_value=1e3), min_size=10, max_size=10))
def test_fused_sums_equal_left_to_right_float_arithmetic(a, b, c, s1, s2, ops, power, order, data):
    (src1, l1), (src2, l2) = s1, s2
    Y, U = [math.nan, *data[:5]], [math.nan, *data[5:]]
    x1 = (Y if src1 == "y" else U)[l1]
    x2 = (Y if src2 == "y" else U)[l2]
    t1 = f"{a!r}*{src1}[k-{l1}]" + (f"**{power}" if power else "")
    t2 = f"{src2}[k-{l2}]*{b!r}" if order else f"{b!r}*{src2}[k-{l2}]"
    text = f"{t1} {ops[0]} {t2} {ops[1]} {c!r}"
    # integer powers are products, left to right (the integer-power rule of pidplus.model.expr)
    p1 = a * ((x1 * x1) if power == 2 else (x1 * x1) * x1) if power else a * x1
    p2 = x2 * b if order else b * x2
    ref = p1 + p2 if ops[0] == "+" else p1 - p2
    ref = ref + c if ops[1] == "+" else ref - c
    e = parse(text)
    got = e.scalar(Y, U)
    assert repr(got) == repr(ref), text
    arr = e(np.array([Y, Y]).T, np.array([U, U]).T)  # the numpy evaluator: same operations
    assert repr(float(arr[0])) == repr(ref)
    # and the same text in the other order of the sum: constant first
    e2 = parse(f"{c!r} {ops[0]} {t2}")
    ref2 = c + p2 if ops[0] == "+" else c - p2
    assert repr(e2.scalar(Y, U)) == repr(ref2)
