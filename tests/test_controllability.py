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
