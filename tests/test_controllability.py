import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.polynomial import polynomial as Pw

from pidplus.control._controllability import controllable


@settings(max_examples=300, deadline=None)
@given(
    n=st.integers(1, 4),
    m=st.integers(1, 4),
    delay=st.integers(1, 4),
    kind=st.sampled_from(["random", "common-root", "zero-at-one", "zero-b"]),
    form=st.sampled_from(["pid+", "pi+"]),
    seed=st.integers(0, 2**32 - 1),
)
def test_polynomial_test_agrees_with_controllability_matrix_rank(n, m, delay, kind, form, seed):
    rng = np.random.default_rng(seed)
    form = form if n == 1 else None
    a = rng.uniform(-0.9, 0.9, n)
    bw = rng.normal(size=m)
    if kind == "common-root" and m >= 2:
        r = rng.uniform(0.3, 0.9) * rng.choice([-1, 1])
        Aw = Pw.polyfromroots([1 / r, *rng.uniform(1.5, 3, n - 1)])
        a = (Aw / Aw[0])[1:]
        bw = Pw.polyfromroots([1 / r, *rng.uniform(1.5, 3, m - 2)]) * rng.uniform(0.5, 2)
    elif kind == "zero-at-one":
        bw = bw - bw.mean()
    elif kind == "zero-b":
        bw = 0 * bw
    b = np.r_[np.zeros(delay - 1), bw]
    expected = controllable(a, b, form=form, method="rank", tol=1e-7)
    assert controllable(a, b, form=form) == expected
    if kind in ("zero-at-one", "zero-b") or (kind == "common-root" and m >= 2):
        assert not expected


def test_paper_demonstrators_are_controllable():
    # the conclusion: a time-invariant numerator satisfies both conditions of Section 3.2
    for a1 in np.linspace(-1.2, 0.9, 50):
        assert controllable([a1], [0, 0, 0.063])
        assert controllable([a1], [0, 0, 192.0957])
    assert not controllable([0.5], [0, 0, 0.0])


def test_common_factor_detected():
    # A = (1 - 0.5 w)(1 + 0.2 w), B = 2 w (1 - 0.5 w)
    A = Pw.polymul([1, -0.5], [1, 0.2])
    B = 2 * np.array([1, -0.5])
    assert not controllable(A[1:], B)
    assert controllable(A[1:], 2 * np.array([1, -0.45]))


# -- the tolerance is relative: the verdict does not depend on the units of u and y (issue 25) --
SCALES = (1e-9, 1e-4, 1e3, 1e8)


@settings(max_examples=150, deadline=None)
@given(
    n=st.integers(1, 4),
    m=st.integers(1, 4),
    delay=st.integers(1, 3),
    kind=st.sampled_from(["random", "common-root", "near-common-root", "zero-at-one", "near-zero-at-one"]),
    seed=st.integers(0, 2**32 - 1),
)
def test_the_verdict_is_invariant_under_scaling_of_b(n, m, delay, kind, seed):
    """B -> c B (another unit of u or y) keeps coprimeness and B(1) != 0: the same verdict for
    every c, also for cases within a few tolerances of the boundary."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(-0.9, 0.9, n)
    bw = rng.normal(size=m)
    if kind in ("common-root", "near-common-root") and m >= 2:
        r = rng.uniform(0.3, 0.9) * rng.choice([-1, 1])
        Aw = Pw.polyfromroots([1 / r, *rng.uniform(1.5, 3, n - 1)])
        a = (Aw / Aw[0])[1:]
        shift = 0.0 if kind == "common-root" else 10.0 ** rng.uniform(-7, -3)
        bw = Pw.polyfromroots([1 / r + shift, *rng.uniform(1.5, 3, m - 2)]) * rng.uniform(0.5, 2)
    elif kind in ("zero-at-one", "near-zero-at-one"):
        bw = bw - bw.mean()
        if kind == "near-zero-at-one":
            bw[0] += 10.0 ** rng.uniform(-9, -5) * np.max(np.abs(bw))
    b = np.r_[np.zeros(delay - 1), bw]
    ref = controllable(a, b)
    for c in SCALES:
        assert controllable(a, c * b) == ref, (c, a, b)
        assert controllable(a, -c * b) == ref


def test_near_boundary_cases_are_decided_by_the_relative_tolerance():
    """A common root moved by d: uncontrollable when d is far below tol, controllable far above,
    at every scale of B (an absolute threshold would flip at small or large B)."""
    A = Pw.polyfromroots([2.0, 3.0])  # roots of A(w) at w = 2, 3
    a = (A / A[0])[1:]
    for d, want in ((1e-13, False), (1e-3, True)):
        B = Pw.polyfromroots([2.0 + d]) * 0.7
        for c in (1.0, *SCALES):
            assert controllable(a, c * B) is want, (d, c)
    bz = np.array([0.4, -0.4 + 1e-13])  # B(1) = 1e-13 relative: cancels the integrator
    bo = np.array([0.4, -0.3])
    for c in (1.0, *SCALES):
        assert not controllable([-0.5], c * bz)
        assert controllable([-0.5], c * bo)


def test_the_schedules_vanishing_numerator_test_is_relative_to_the_design_point():
    """GainSchedule.is_controllable on a model in other units of u (b, R, Q_u times c, c^2, c^2): the
    same verdict along a sweep where b_1(y) takes B(1) = b_1 + b_2 through zero (at y = 1) with
    the per-sample check on."""
    from pidplus import LQ, SDPModel
    from pidplus.control import GainSchedule

    def model(c: float) -> SDPModel:
        return SDPModel(a=["-0.7 + 0.1*tanh(y[k-1])"], b=[f"{c!r}*(0.5 - 0.25*y[k-1])", -0.25 * c], delay=1)

    m1 = model(1.0)
    verdicts = []
    for c in (1.0, 1e-9, 1e6):
        m = model(c)
        states = GainSchedule(m1, LQ(Q=1.0, R=1.0, frozen={"y": 0.0})).states
        # u in other units (u' = u / c): the weights of u and of the past-input states times c^2
        Q = {s: c * c for s in states if s.startswith("u")}
        p = GainSchedule(m, LQ(Q=Q, R=c * c, frozen={"y": 0.0}))
        assert p.check_each
        row = []
        for y in np.linspace(-1.0, 4.0, 41):
            Y, U = [np.nan] + [float(y)] * 3, [np.nan] + [0.0] * 4
            row.append(p.is_controllable(p.theta([float(par(Y, U)) for par in p.parameters])))
        verdicts.append(row)
    assert verdicts[0] == verdicts[1] == verdicts[2]
    assert not all(verdicts[0]) and any(verdicts[0])  # the sweep crosses an uncontrollable point
