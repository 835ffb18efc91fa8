"""Tests for pidplus.model.SDPModel (Eqs. 1-4 of the paper)."""

from __future__ import annotations

import math
import pickle
import tomllib

import control
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import lfilter, lfiltic

from pidplus.model import Param, SDPModel
from pidplus.model.expr import ExprError

EQ37_A1 = "1e-5*y[k-3]**2 - 0.00135*y[k-3] - 0.995"
EQ42_A1 = "0.0675*u[k-3] - 0.0564*u[k-2] + 0.2836"


@pytest.fixture
def bitumen() -> SDPModel:
    """Eq. (37): bitumen tank, triad {1, 1, 3}, dt = 240 s."""
    return SDPModel(a=[EQ37_A1], b=[0.063], delay=3, dt=240.0, name="bitumen tank")


@pytest.fixture
def reeling() -> SDPModel:
    """Eqs. (42)-(43): reeling/packing machine, triad {1, 1, 3}, dt = 0.5 s."""
    return SDPModel(a=[EQ42_A1], b=[192.0957], delay=3, dt=0.5, name="reeling machine")


# ----------------------------------------------------------------------------- structure
def test_bitumen_structure(bitumen):
    m = bitumen
    assert (m.n, m.m, m.delay, m.nb, m.dt) == (1, 1, 3, 3, 240.0)
    assert m.lags == (3, 3)  # a1 uses y[k-3]; B has order 3
    assert list(m.params) == ["a1", "b3"]
    assert isinstance(m.params["a1"], Param)
    assert m.params["a1"].kind == "expression"
    assert m.params["b3"].constant and m.params["b3"].value == 0.063
    assert not m.is_linear
    assert m.name == "bitumen tank"


def test_reeling_structure(reeling):
    assert reeling.lags == (1, 3)
    assert reeling.params["a1"].u_lags == (2, 3)
    assert not reeling.is_linear


def test_param_names_follow_delay():
    m = SDPModel(a=[0.1, 0.2], b=[1.0, 2.0, 3.0], delay=2)
    assert list(m.params) == ["a1", "a2", "b2", "b3", "b4"]
    assert m.nb == 4
    assert m.lags == (2, 4)
    assert m.is_linear


def test_expression_lags_extend_history():
    m = SDPModel(a=["0.5 + 0.001*y[k-5]"], b=["1 + 0.1*u[k-7]"], delay=1)
    assert m.lags == (5, 7)


def test_lags_override_for_callables():
    m = SDPModel(a=[lambda Y, U: 0.5 + 0.0 * Y[4]], b=[1.0], lags=(4, 2))
    assert m.lags == (4, 2)
    assert SDPModel(a=[lambda Y, U: 0.5], b=[1.0]).lags == (1, 1)


# ----------------------------------------------------------------------------- evaluation
def test_output_and_coefficients_by_hand(bitumen):
    Y = [math.nan, 40.0, 35.0, 30.0]
    U = [math.nan, 10.0, 20.0, 50.0]
    a1 = 1e-5 * 30.0**2 - 0.00135 * 30.0 - 0.995
    assert bitumen.output(Y, U) == pytest.approx(-a1 * 40.0 + 0.063 * 50.0, rel=1e-14)
    a, b = bitumen.coefficients(Y, U)
    np.testing.assert_allclose(a, [a1], rtol=1e-15)
    np.testing.assert_array_equal(b, [0.0, 0.0, 0.063])
    assert a.shape == (1,) and b.shape == (3,)


def test_batch_coefficients_and_output(reeling):
    rng = np.random.default_rng(1)
    Y = rng.uniform(0, 100, size=(2, 6))
    U = rng.uniform(0, 10, size=(4, 6))
    a, b = reeling.coefficients(Y, U)
    assert a.shape == (1, 6) and b.shape == (3, 6)
    np.testing.assert_allclose(a[0], 0.0675 * U[3] - 0.0564 * U[2] + 0.2836, rtol=1e-14)
    np.testing.assert_array_equal(b[:2], 0.0)
    np.testing.assert_array_equal(b[2], 192.0957)
    out = reeling.output(Y, U)
    assert out.shape == (6,)
    for i in range(6):
        assert out[i] == pytest.approx(reeling.output(Y[:, i].tolist(), U[:, i].tolist()), rel=1e-13)


def test_constant_model_batch_shapes():
    m = SDPModel(a=[0.5, -0.1], b=[1.0], delay=2)
    a, b = m.coefficients(np.zeros((3, 4)), np.zeros((3, 4)))
    assert a.shape == (2, 4) and b.shape == (2, 4)
    np.testing.assert_array_equal(b[1], 1.0)


def test_history_too_short_is_clear(bitumen):
    with pytest.raises(ValueError, match="Y must hold"):
        bitumen.output([0.0, 1.0], [0.0] * 4)
    with pytest.raises(ValueError, match="U must hold"):
        bitumen.coefficients([0.0] * 4, [0.0, 1.0])


def test_at_uses_held_history(bitumen):
    y = np.array([30.0, 31.0, 33.0, 36.0, 40.0])
    u = np.array([5.0, 6.0, 7.0, 8.0, 9.0])
    a, b = bitumen.at(y, u, 4)
    ref = 1e-5 * 31.0**2 - 0.00135 * 31.0 - 0.995  # y[k-3] = y[1]
    np.testing.assert_allclose(a, [ref])
    a0, _ = bitumen.at(y, u, 1)  # y[k-3] = y[-2] -> held at y[0]
    np.testing.assert_allclose(a0, [1e-5 * 900 - 0.00135 * 30 - 0.995])
    a5, _ = bitumen.at(y, u, 5)  # k = len: the next sample
    np.testing.assert_allclose(a5, [1e-5 * 33.0**2 - 0.00135 * 33.0 - 0.995])
    with pytest.raises(ValueError, match="outside"):
        bitumen.at(y, u, 7)
    with pytest.raises(ValueError, match="outside"):
        bitumen.at(y, u, -1)


def test_at_reeling(reeling):
    u = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    y = np.zeros(6)
    a, b = reeling.at(y, u, 5)
    np.testing.assert_allclose(a, [0.0675 * 3.0 - 0.0564 * 4.0 + 0.2836])
    np.testing.assert_array_equal(b, [0.0, 0.0, 192.0957])


# ----------------------------------------------------------------------------- frozen
def test_frozen_bitumen_by_hand(bitumen):
    a, b = bitumen.frozen(y=30.0)
    # 1e-5*30^2 - 0.00135*30 - 0.995 = 0.009 - 0.0405 - 0.995 = -1.0265
    np.testing.assert_allclose(a, [-1.0265], rtol=1e-14)
    np.testing.assert_array_equal(b, [0.0, 0.0, 0.063])
    a2, _ = bitumen.frozen(**{"y[k-3]": 30.0})
    np.testing.assert_array_equal(a2, a)
    a3, _ = bitumen.frozen(y=0.0, **{"y[ k - 3 ]": 30.0})  # specific lag wins
    np.testing.assert_array_equal(a3, a)


def test_frozen_reeling_by_hand(reeling):
    a, b = reeling.frozen(u=0.0)
    np.testing.assert_allclose(a, [0.2836])
    np.testing.assert_array_equal(b, [0.0, 0.0, 192.0957])
    a, _ = reeling.frozen(**{"u[k-2]": 1.0, "u[k-3]": 2.0})
    np.testing.assert_allclose(a, [0.0675 * 2.0 - 0.0564 * 1.0 + 0.2836], rtol=1e-14)


def test_frozen_missing_signal_names_parameter_and_signal(bitumen, reeling):
    with pytest.raises(ValueError, match=r"a1 .*needs y\[k-3\]"):
        bitumen.frozen()
    with pytest.raises(ValueError, match=r"a1 .*needs y\[k-3\]"):
        bitumen.frozen(u=5.0)
    with pytest.raises(ValueError, match=r"needs u\[k-3\]"):
        reeling.frozen(**{"u[k-2]": 0.0})
    with pytest.raises(ValueError, match="unknown operating-point key 'x'"):
        bitumen.frozen(x=1.0)
    with pytest.raises(ValueError, match="not finite"):
        bitumen.frozen(y=math.inf)


def test_frozen_constant_model_needs_nothing():
    a, b = SDPModel(a=[-0.8], b=[0.5, 0.25], delay=2).frozen()
    np.testing.assert_array_equal(a, [-0.8])
    np.testing.assert_array_equal(b, [0.0, 0.5, 0.25])


def test_frozen_callable_without_signal_is_error():
    m = SDPModel(a=[lambda Y, U: -0.5 + 0.01 * Y[1]], b=[1.0])
    with pytest.raises(ValueError, match="a1"):
        m.frozen()
    np.testing.assert_allclose(m.frozen(y=10.0)[0], [-0.4])


# ----------------------------------------------------------------------------- simulation
def hand_bitumen(u, y0):
    T = len(u)
    y = np.empty(T)
    y[:3] = y0
    for k in range(3, T):
        a1 = 1e-5 * y[k - 3] ** 2 - 0.00135 * y[k - 3] - 0.995
        y[k] = -a1 * y[k - 1] + 0.063 * u[max(k - 3, 0)]
    return y


def hand_reeling(u, y0):
    T = len(u)
    y = np.empty(T)
    y[0] = y0
    for k in range(1, T):
        u3, u2 = u[max(k - 3, 0)], u[max(k - 2, 0)]
        a1 = 0.0675 * u3 - 0.0564 * u2 + 0.2836
        y[k] = -a1 * y[k - 1] + 192.0957 * u3
    return y


def test_simulate_bitumen_matches_hand_loop(bitumen):
    rng = np.random.default_rng(2)
    u = np.clip(20 + 10 * rng.standard_normal(300), 0, 100)
    y = bitumen.simulate(u, y0=[30.0, 30.0, 30.0])
    np.testing.assert_allclose(y, hand_bitumen(u, 30.0), rtol=1e-12)
    assert y.shape == (300,)
    assert np.all(np.isfinite(y))


def test_simulate_reeling_matches_hand_loop(reeling):
    rng = np.random.default_rng(3)
    u = rng.uniform(0, 10, 400)
    y = reeling.simulate(u, y0=[100.0])
    np.testing.assert_allclose(y, hand_reeling(u, 100.0), rtol=1e-12)


def test_simulate_longer_y0_and_default(reeling):
    u = np.linspace(0, 5, 50)
    y0 = [10.0, 20.0, 30.0]
    y = reeling.simulate(u, y0=y0)
    np.testing.assert_array_equal(y[:3], y0)
    for k in range(3, 50):
        a1 = 0.0675 * u[max(k - 3, 0)] - 0.0564 * u[max(k - 2, 0)] + 0.2836
        assert y[k] == pytest.approx(-a1 * y[k - 1] + 192.0957 * u[max(k - 3, 0)], rel=1e-13)
    y_default = reeling.simulate(u)
    assert y_default[0] == 0.0


@pytest.mark.parametrize("which", ["bitumen", "reeling"])
def test_batch_simulate_equals_columns(which, request):
    m = request.getfixturevalue(which)
    rng = np.random.default_rng(4)
    T, N = 120, 7
    U = rng.uniform(0, 10, size=(T, N))
    ly = m.lags[0]
    y0 = np.full(ly, 30.0)
    Yb = m.simulate(U, y0=y0)
    assert Yb.shape == (T, N)
    for i in range(N):
        np.testing.assert_allclose(Yb[:, i], m.simulate(U[:, i], y0=y0), rtol=1e-12)
    y0N = rng.uniform(20, 40, size=(ly, N))
    Yb = m.simulate(U, y0=y0N)
    for i in range(N):
        np.testing.assert_allclose(Yb[:, i], m.simulate(U[:, i], y0=y0N[:, i]), rtol=1e-12)


def test_simulate_offset():
    m = SDPModel(a=[-0.5], b=[1.0], offset=2.0)
    y = m.simulate(np.full(200, 3.0))
    assert y[-1] == pytest.approx((1.0 * 3.0 + 2.0) / (1 - 0.5))
    m2 = SDPModel(a=[-0.5], b=[1.0], offset="1 + 0*y[k-1]")
    ref = SDPModel([-0.5], [1.0], offset=1.0).simulate(np.ones(20))
    np.testing.assert_allclose(m2.simulate(np.ones(20)), ref)


def test_simulate_callable_params_match_hand_loop():
    m = SDPModel(a=[lambda Y, U: -0.5 - 0.001 * Y[2]], b=[lambda Y, U: 1.0 + 0.1 * U[1]], lags=(2, 1))
    u = np.sin(np.arange(60) / 5.0)
    y = m.simulate(u, y0=[0.1, 0.2])
    ref = np.empty(60)
    ref[:2] = [0.1, 0.2]
    for k in range(2, 60):
        ref[k] = (0.5 + 0.001 * ref[k - 2]) * ref[k - 1] + (1.0 + 0.1 * u[k - 1]) * u[k - 1]
    np.testing.assert_allclose(y, ref, rtol=1e-12)
    np.testing.assert_allclose(m.simulate(np.column_stack([u, u]), y0=[0.1, 0.2])[:, 1], ref, rtol=1e-12)


def test_simulate_bad_inputs(bitumen):
    with pytest.raises(ValueError, match="at least ly = 3"):
        bitumen.simulate(np.zeros(10), y0=[1.0])
    with pytest.raises(ValueError, match="more than"):
        bitumen.simulate(np.zeros(2), y0=[1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="shape"):
        bitumen.simulate(np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="non-empty"):
        bitumen.simulate([])
    with pytest.raises(ValueError, match="NaN"):
        bitumen.simulate([0.0, math.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="columns"):
        bitumen.simulate(np.zeros((10, 3)), y0=np.zeros((3, 2)))


# ----------------------------------------------------------------------------- linear checks
@st.composite
def linear_models(draw):
    n = draw(st.integers(1, 4))
    m = draw(st.integers(1, 3))
    delay = draw(st.integers(1, 4))
    # sum |a_i| < 0.9 keeps the filter stable so that the comparison is well conditioned
    a = [draw(st.floats(-0.9 / n, 0.9 / n)) for _ in range(n)]
    b = [draw(st.floats(-2.0, 2.0)) for _ in range(m)]
    return SDPModel(a=a, b=b, delay=delay)


@settings(max_examples=40, deadline=None)
@given(model=linear_models(), seed=st.integers(0, 2**32 - 1))
def test_linear_simulate_matches_lfilter(model, seed):
    rng = np.random.default_rng(seed)
    T = 60
    a, b = model.frozen()
    bf = np.concatenate([[0.0], b])
    af = np.concatenate([[1.0], a])
    # zero initial conditions: lfilter assumes zero past, simulate holds u[0] = 0 and y0 = 0
    u = rng.standard_normal(T)
    u[: max(model.lags)] = 0.0
    np.testing.assert_allclose(model.simulate(u), lfilter(bf, af, u), rtol=1e-10, atol=1e-12)
    # random initial outputs and a non-zero u[0] held before k = 0: lfilter with lfiltic state
    u = rng.standard_normal(T)
    L = model.lags[0] + int(rng.integers(0, 3))
    y0 = rng.standard_normal(L)
    y = model.simulate(u, y0=y0)
    held = lambda i: u[max(i, 0)]  # noqa: E731
    zi = lfiltic(bf, af, y=y0[::-1][: model.n], x=[held(L - 1 - j) for j in range(model.nb + 1)])
    rest, _ = lfilter(bf, af, u[L:], zi=zi)
    np.testing.assert_array_equal(y[:L], y0)
    np.testing.assert_allclose(y[L:], rest, rtol=1e-10, atol=1e-10)


def test_to_control_step_matches_simulate():
    m = SDPModel(a=[-1.2, 0.45], b=[0.3, 0.1], delay=2, dt=0.5)
    sys = m.to_control()
    assert isinstance(sys, control.TransferFunction)
    assert sys.dt == 0.5
    T = 80
    u = np.zeros(T)
    u[5:] = 1.0
    t = np.arange(T) * m.dt
    resp = control.forced_response(sys, T=t, U=u)
    np.testing.assert_allclose(np.ravel(resp.outputs), m.simulate(u), rtol=1e-9, atol=1e-12)


def test_to_control_frozen_sdp_model(bitumen, reeling):
    sys = bitumen.to_control(y=30.0)
    num, den = control.tfdata(sys)
    np.testing.assert_allclose(np.trim_zeros(np.ravel(num[0][0]), "f"), [0.063])
    np.testing.assert_allclose(np.ravel(den[0][0]), [1.0, -1.0265, 0.0, 0.0])
    sys = reeling.to_control(u=5.0)
    assert sys.dt == 0.5
    np.testing.assert_allclose(sys.poles(), [-(0.0675 * 5 - 0.0564 * 5 + 0.2836), 0, 0], atol=1e-12)


def test_dc_gain_identity():
    m = SDPModel(a=[-1.2, 0.45], b=[0.3, 0.1], delay=2)
    expected = (0.3 + 0.1) / (1 - 1.2 + 0.45)
    assert m.dc_gain() == pytest.approx(expected)
    assert control.dcgain(m.to_control()) == pytest.approx(expected)
    y = m.simulate(np.ones(400))
    assert y[-1] == pytest.approx(expected, rel=1e-9)


def test_dc_gain_reeling(reeling):
    a1 = 0.0675 * 4 - 0.0564 * 4 + 0.2836
    assert reeling.dc_gain(u=4.0) == pytest.approx(192.0957 / (1 + a1))
    y = reeling.simulate(np.full(200, 4.0))
    assert y[-1] == pytest.approx(4.0 * 192.0957 / (1 + a1), rel=1e-9)


# ----------------------------------------------------------------------------- files
BITUMEN_TOML = """
[model]
name = "bitumen tank"
delay = 3
dt = 240.0

[parameters]
a1 = "1e-5*y[k-3]**2 - 0.00135*y[k-3] - 0.995"
b3 = 0.063

[identification]
R2T = 0.95
YIC = -7.1
triad = [1, 1, 3]
"""


def test_load_handwritten_file(tmp_path):
    path = tmp_path / "bitumen.toml"
    path.write_text(BITUMEN_TOML)
    m = SDPModel.load(path)
    assert (m.n, m.m, m.delay, m.dt, m.name) == (1, 1, 3, 240.0, "bitumen tank")
    assert m.params["a1"].source == EQ37_A1
    assert m.meta == {"identification": {"R2T": 0.95, "YIC": -7.1, "triad": [1, 1, 3]}}
    np.testing.assert_allclose(m.frozen(y=30.0)[0], [-1.0265])


def test_save_load_round_trip(tmp_path, bitumen, reeling):
    for model in (bitumen, reeling):
        model.meta["identification"] = {"R2T": np.float64(0.95), "nvr": np.array([1e-3, 2e-3])}
        path = model.save(tmp_path / "m.toml")
        text = path.read_text()
        assert text.startswith("#")
        tomllib.loads(text)
        back = SDPModel.load(path)
        assert back.to_dict() == model.to_dict()
        assert back.meta == {"identification": {"R2T": 0.95, "nvr": [1e-3, 2e-3]}}
        u = np.linspace(0, 10, 40)
        y0 = np.full(model.lags[0], 30.0)
        np.testing.assert_array_equal(back.simulate(u, y0), model.simulate(u, y0))


def test_round_trip_offset_lags_and_defaults(tmp_path):
    m = SDPModel(a=[0.1, "0.2 + 0.01*u[k-4]"], b=[1.0, "2*y[k-1]"], delay=2, dt=0.1, offset=3.5, lags=(6, 2))
    back = SDPModel.load(m.save(tmp_path / "x.toml"))
    assert back.to_dict() == m.to_dict()
    assert back.lags == (6, 4)
    assert back.offset.value == 3.5
    assert back.name is None
    d = m.to_dict()
    assert d["parameters"] == {
        "a1": 0.1,
        "a2": "0.2 + 0.01*u[k-4]",
        "b2": 1.0,
        "b3": "2*y[k-1]",
        "offset": 3.5,
    }
    assert d["model"] == {"delay": 2, "dt": 0.1, "lags": [6, 2]}
    # defaults: no offset written when zero, delay inferred from the first b, dt = 1
    m2 = SDPModel.from_dict({"model": {}, "parameters": {"a1": -0.5, "b2": 1.0}})
    assert (m2.delay, m2.dt) == (2, 1.0)
    assert "offset" not in m2.to_dict()["parameters"]


def test_save_callable_is_error(tmp_path):
    m = SDPModel(a=[lambda Y, U: 0.5], b=[1.0])
    with pytest.raises(ValueError, match="callable parameter.*a1"):
        m.save(tmp_path / "c.toml")


@pytest.mark.parametrize(
    "text, match",
    [
        ("[model]\ndt = 1.0\n", r"missing the \[parameters\] table"),
        ("[parameters]\na1 = 0.5\nb1 = 1.0\n", r"missing the \[model\] table"),
        ("[model]\ndt = 1.0\ncolour = 'red'\n[parameters]\na1 = 0.5\nb1 = 1.0\n", r"'colour' in \[model\]"),
        ("[model]\n[parameters]\na1 = 0.5\nb1 = 1.0\nc1 = 2.0\n", r"unknown key 'c1' in \[parameters\]"),
        ("[model]\n[parameters]\na0 = 0.5\nb1 = 1.0\n", r"unknown key 'a0'"),
        ("version = 2\n[model]\n[parameters]\na1 = 0.5\nb1 = 1.0\n", "unknown top-level key 'version'"),
        ("[model]\n[parameters]\na1 = 0.5\na3 = 0.1\nb1 = 1.0\n", "missing a2"),
        ("[model]\n[parameters]\na1 = 0.5\nb1 = 1.0\nb3 = 1.0\n", "missing b2"),
        ("[model]\n[parameters]\nb1 = 1.0\n", "no a1"),
        ("[model]\n[parameters]\na1 = 0.5\n", "no b parameter"),
        ("[model]\ndelay = 2\n[parameters]\na1 = 0.5\nb3 = 1.0\n", "delay = 2 .*b3"),
        ("[model]\ndelay = 'x'\n[parameters]\na1 = 0.5\nb3 = 1.0\n", "delay must be an integer"),
        ("[model]\ndt = -1.0\n[parameters]\na1 = 0.5\nb1 = 1.0\n", "dt must be"),
        ("[model]\n[parameters]\na1 = true\nb1 = 1.0\n", "a1 must be a number or an expression"),
        ("[model]\n[parameters]\na1 = [1, 2]\nb1 = 1.0\n", "a1 must be a number or an expression"),
        ("[model]\n[parameters]\na1 = '0.5*x[k-1]'\nb1 = 1.0\n", "unknown name 'x'"),
        ("[model]\n[parameters]\na1 = 'y[k]'\nb1 = 1.0\n", r"y\[k\] \(lag 0\)"),
        ("[model]\nlags = 3\n[parameters]\na1 = 0.5\nb1 = 1.0\n", "lags must be a list"),
        ("[model\n", "not a valid TOML"),
    ],
)
def test_bad_model_files(tmp_path, text, match):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as info:
        SDPModel.load(path)
    assert str(path) in str(info.value)


# ----------------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    "kwargs, exc, match",
    [
        (dict(a=[0.5], b=[1.0], delay=0), ValueError, "delay of at least one sample"),
        (dict(a=[0.5], b=[1.0], delay=-2), ValueError, "delay must be >= 1"),
        (dict(a=[0.5], b=[1.0], delay=1.5), TypeError, "delay must be an integer"),
        (dict(a=[], b=[1.0]), ValueError, r"n >= 1"),
        (dict(a=[0.5], b=[]), ValueError, r"m >= 1"),
        (dict(a=[0.5], b=[1.0], dt=0.0), ValueError, "dt must be"),
        (dict(a=[0.5], b=[1.0], dt=math.inf), ValueError, "dt must be"),
        (dict(a=["y[k] * 0.1"], b=[1.0]), ValueError, r"a1 .*y\[k\] \(lag 0\).*implicit"),
        (dict(a=[0.5], b=["1 + u[k]"]), ValueError, r"b1 .*u\[k\] \(lag 0\)"),
        (dict(a=[math.nan], b=[1.0]), ValueError, "a1 = nan is not a finite"),
        (dict(a=[0.5], b=[math.inf]), ValueError, "b1 = inf is not a finite"),
        (dict(a=["1/0"], b=[1.0]), ValueError, "a1 .*not finite"),
        (dict(a=["0.5*x[k-1]"], b=[1.0]), ExprError, "parameter a1: unknown name 'x' at column 5"),
        (dict(a=[None], b=[1.0]), TypeError, "a1 must be a number"),
        (dict(a=[0.5], b=[1.0], offset="y[k]"), ValueError, "offset .*lag 0"),
        (dict(a=[0.5], b=[1.0], lags=(1,)), ValueError, "lags must be a pair"),
        (dict(a=[0.5], b=[1.0], lags=(-1, 2)), ValueError, "lags must be >= 0"),
        (dict(a=[0.5], b=[1.0], meta={"model": {}}), ValueError, "reserved"),
        (dict(a=None, b=[1.0]), TypeError, "a is None"),
    ],
)
def test_bad_construction(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        SDPModel(**kwargs)


def test_scalars_accepted_as_single_parameter():
    m = SDPModel(a=-0.5, b="0.2 + 0.0*u[k-1]", delay=1)
    assert (m.n, m.m) == (1, 1)


# ----------------------------------------------------------------------------- text, pickle
def test_repr_and_describe(bitumen, reeling):
    r = repr(bitumen)
    assert r.startswith("SDPModel(") and EQ37_A1 in r and "delay=3" in r and "dt=240.0" in r
    text = bitumen.describe()
    assert "y[k] = -a1*y[k-1] + b3*u[k-3]" in text
    assert f"a1 = {EQ37_A1}" in text
    assert "state-dependent on y[k-3]" in text
    assert "b3 = 0.063" in text
    assert "n=1, m=1, delay=3" in text
    assert "u[k-2], u[k-3]" in reeling.describe()
    lin = SDPModel(a=[0.1, 0.2], b=[1.0, 2.0], delay=2, offset=1.0).describe()
    assert "y[k] = -a1*y[k-1] - a2*y[k-2] + b2*u[k-2] + b3*u[k-3] + offset" in lin
    assert "linear" in lin


def test_pickle_round_trip(bitumen):
    back = pickle.loads(pickle.dumps(bitumen))
    assert back.to_dict() == bitumen.to_dict()
    u = np.full(30, 20.0)
    np.testing.assert_array_equal(back.simulate(u, [30.0] * 3), bitumen.simulate(u, [30.0] * 3))
