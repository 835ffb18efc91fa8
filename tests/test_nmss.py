"""NMSS/SDP-PID+ forms (Eqs. 7-22, Table 1): the defining property and the printed special cases."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pidplus.control._nmss import nmss, state_names


def tf_error(a_seq, b_seq, u):
    """e_k = -y_k of the difference equation (Eq. 3) with per-sample parameters a_seq[k], b_seq[k]."""
    T = len(u)
    e = np.zeros(T)
    for k in range(T):
        a, b = a_seq[k], b_seq[k]
        acc = 0.0
        for i in range(1, len(a) + 1):
            if k - i >= 0:
                acc -= a[i - 1] * e[k - i]
        for j in range(1, len(b) + 1):
            if k - j >= 0:
                acc -= b[j - 1] * u[k - j]
        e[k] = acc
    return e


def nmss_error(a_seq, b_seq, u, form):
    x = np.zeros(nmss(a_seq[0], b_seq[0], form).order)
    out = np.zeros(len(u))
    for k in range(len(u)):
        if k > 0:
            s = nmss(a_seq[k], b_seq[k], form)  # F_k, g_k from the parameters at sample k (Eq. 7)
            x = s.F @ x + s.g * u[k - 1]
            out[k] = -(s.h @ x)  # y = h x and e = -y
        else:
            out[k] = x[1]
    return out


@settings(max_examples=150, deadline=None)
@given(
    n=st.integers(1, 6),
    m=st.integers(1, 4),
    delay=st.integers(1, 6),
    varying=st.booleans(),
    form=st.sampled_from(["pid+", "pi+"]),
    seed=st.integers(0, 2**32 - 1),
)
def test_nmss_reproduces_the_difference_equation(n, m, delay, varying, form, seed):
    rng = np.random.default_rng(seed)
    T = 40
    form = form if n == 1 else None
    u = rng.normal(size=T)
    base_a = rng.uniform(-0.5, 0.5, n)
    base_b = np.r_[np.zeros(delay - 1), rng.normal(size=m)]
    if varying:  # state-dependent: parameters change every sample
        a_seq = [base_a + 0.1 * rng.normal(size=n) for _ in range(T)]
        b_seq = [base_b + np.r_[np.zeros(delay - 1), 0.1 * rng.normal(size=m)] for _ in range(T)]
    else:
        a_seq, b_seq = [base_a] * T, [base_b] * T
    e_tf = tf_error(a_seq, b_seq, u)
    e_ss = nmss_error(a_seq, b_seq, u, form)
    np.testing.assert_allclose(e_ss, e_tf, atol=1e-10, rtol=0)


def test_state_vector_contents_general_form():
    """Every state of Eq. (8) holds what its name says, including e[k-2] (the row Eq. 13 omits)."""
    rng = np.random.default_rng(7)
    n, b = 4, np.r_[0.0, 0.5, -0.2, 0.3]
    a = rng.uniform(-0.4, 0.4, n)
    s = nmss(a, b)
    assert s.states == ("z", "e", "de", "e[k-2]", "e[k-3]", "u[k-1]", "u[k-2]", "u[k-3]")
    T = 30
    u = rng.normal(size=T)
    e = tf_error([a] * T, [b] * T, u)
    x = np.zeros(s.order)
    for k in range(1, T):
        x = s.F @ x + s.g * u[k - 1]
        lag = lambda v, i, k=k: v[k - i] if k - i >= 0 else 0.0  # noqa: E731
        expect = [np.sum(e[: k + 1]), e[k], e[k] - lag(e, 1), lag(e, 2), lag(e, 3)]
        expect += [lag(u, 1), lag(u, 2), lag(u, 3)]
        np.testing.assert_allclose(x, expect, atol=1e-12)


def test_pid_form_matches_eq14():
    a1, a2, b1 = 0.3, -0.2, 0.7
    s = nmss([a1, a2], [b1])
    F = [[1, -(a1 + a2), a2], [0, -(a1 + a2), a2], [0, -(a1 + a2 + 1), a2]]
    np.testing.assert_allclose(s.F, F)
    np.testing.assert_allclose(s.g, [-b1, -b1, -b1])
    np.testing.assert_allclose(s.h, [0, -1, 0])


def test_pi_plus_matches_eq19():
    a1, b = 0.4, [0.5, 0.2, -0.1]
    s = nmss([a1], b, form="pi+")
    assert s.states == ("z", "e", "u[k-1]", "u[k-2]")
    F = [[1, -a1, -0.2, 0.1], [0, -a1, -0.2, 0.1], [0, 0, 0, 0], [0, 0, 1, 0]]
    np.testing.assert_allclose(s.F, F)
    np.testing.assert_allclose(s.g, [-0.5, -0.5, 1, 0])


def test_restored_pid_plus_matches_corrected_eq22_and_eq39():
    """Bitumen tank (Eq. 39): the de row is (-a1-1)/2, 1/2, -b/2; Eq. (22)'s -a1/2 is a misprint."""
    a1, b3 = -0.99, 0.063
    s = nmss([a1], [0.0, 0.0, b3])
    assert s.states == ("z", "e", "de", "u[k-1]", "u[k-2]")
    F = [
        [1, -a1, 0, 0, -b3],
        [0, -a1, 0, 0, -b3],
        [0, (-a1 - 1) / 2, 0.5, 0, -b3 / 2],
        [0, 0, 0, 0, 0],
        [0, 0, 0, 1, 0],
    ]
    np.testing.assert_allclose(s.F, F)
    np.testing.assert_allclose(s.g, [0, 0, 0, 1, 0])
    # with delay 1 the g entries are -b1 on z and e and -b1/2 on the filtered difference
    s1 = nmss([a1], [0.8, 0.1])
    np.testing.assert_allclose(s1.g, [-0.8, -0.8, -0.4, 1.0])


def test_filtered_difference_of_eq20():
    a1, b = -0.5, [0.0, 1.0]
    s = nmss([a1], b)
    rng = np.random.default_rng(0)
    u = rng.normal(size=25)
    e = tf_error([[a1]] * 25, [b] * 25, u)
    x = np.zeros(s.order)
    de = 0.0
    for k in range(1, 25):
        x = s.F @ x + s.g * u[k - 1]
        de = (e[k] - e[k - 1] + de) / 2
        assert x[2] == pytest.approx(de, abs=1e-12)


@pytest.mark.parametrize(
    "n,nb,form,size", [(2, 1, None, 3), (3, 1, None, 4), (1, 1, "pi+", 2), (1, 1, "pid+", 3), (4, 5, None, 9)]
)
def test_orders_of_table1(n, nb, form, size):
    assert len(state_names(n, nb, form)) == size
    assert nmss(np.zeros(n), np.r_[np.zeros(nb - 1), 1.0], form).order == size


def test_bad_input():
    with pytest.raises(ValueError, match="pi\\+"):
        nmss([0.1, 0.2], [1.0], form="pi+")
    with pytest.raises(ValueError, match="form"):
        nmss([0.1], [1.0], form="pd")
    with pytest.raises(ValueError, match="finite"):
        nmss([np.nan], [1.0])
    with pytest.raises(ValueError, match="n >= 1"):
        nmss([], [1.0])
