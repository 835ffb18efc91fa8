"""SDPModel bounds/clip: the scheduling signals of the SDPs are clipped to the estimation range.

Applied inside each Param's expression (the tree gets ``clip(leaf, lo, hi)``), so the scalar and
array evaluators, ``frozen()``, ``simulate()`` and whatever reads ``param.expr`` (the controller)
all inherit it; saved in the model file; ``clip=False`` extrapolates on purpose.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from pidplus import SDPModel
from pidplus.model.expr import parse

A = "-0.5 + 0.1*y[k-1]"
B = "1 + u[k-1]**2"
BOUNDS = {"y": (0.0, 2.0), "u": (0.0, 1.0)}


def _unclipped_at(y: float, u: float) -> tuple[float, float]:
    """The independent route: the plain expressions evaluated at the clipped point."""
    yc, uc = min(max(y, 0.0), 2.0), min(max(u, 0.0), 1.0)
    return parse(A)([0.0, yc], [0.0, uc]), parse(B)([0.0, yc], [0.0, uc])


@pytest.mark.parametrize("y,u", [(5.0, 3.0), (-1.0, -2.0), (1.0, 0.5)])
def test_frozen_scalar_and_array_evaluation_are_clipped(y, u):
    m = SDPModel(a=[A], b=[B], bounds=BOUNDS)
    a_ref, b_ref = _unclipped_at(y, u)
    a, b = m.frozen(y=y, u=u)
    assert a[0] == pytest.approx(a_ref) and b[0] == pytest.approx(b_ref)
    pa = m.params["a1"]
    assert pa.expr.scalar([0.0, y], [0.0, u]) == pytest.approx(a_ref)  # the controller's fast path
    Y = np.full((2, 4), y)
    U = np.full((2, 4), u)
    np.testing.assert_allclose(m.params["b1"].expr.array(Y, U), b_ref)


def test_simulation_clips_and_clip_false_extrapolates(tmp_path):
    u = np.full(30, 3.0)
    clipped = SDPModel(a=[A], b=[B], bounds=BOUNDS)
    free = SDPModel(a=[A], b=[B], bounds=BOUNDS, clip=False)
    plain = SDPModel(a=[A], b=[B])
    assert free.frozen(y=5.0, u=3.0)[1][0] == pytest.approx(10.0)  # 1 + 3^2: extrapolated
    np.testing.assert_allclose(free.simulate(u), plain.simulate(u))
    ys = clipped.simulate(u)
    # by hand: y_k = -a1(clip y_{k-1}) y_{k-1} + b1(clip u) u
    ref = [0.0]
    for _ in range(29):
        yc = min(max(ref[-1], 0.0), 2.0)
        ref.append((0.5 - 0.1 * yc) * ref[-1] + 2.0 * 3.0)
    np.testing.assert_allclose(ys, ref, rtol=1e-12)
    # the model file keeps bounds and clip; reloading gives the same simulation
    for mdl in (clipped, free):
        back = SDPModel.load(mdl.save(tmp_path / f"m{mdl.clip}.toml"))
        assert back.bounds == BOUNDS and back.clip == mdl.clip
        np.testing.assert_allclose(back.simulate(u), mdl.simulate(u))
        assert back.params["a1"].source == A  # the file holds the unclipped text
        np.testing.assert_allclose(pickle.loads(pickle.dumps(mdl)).simulate(u), mdl.simulate(u))


def test_bad_bounds_are_rejected():
    with pytest.raises(ValueError, match="not a signal"):
        SDPModel(a=[A], b=[B], bounds={"z": (0, 1)})
    with pytest.raises(ValueError, match="lo <= hi"):
        SDPModel(a=[A], b=[B], bounds={"y": (2.0, 1.0)})
    with pytest.raises(ValueError, match="true or false"):
        SDPModel.from_dict({"model": {"clip": "yes", "bounds": {"y": [0.0, 1.0]}},
                            "parameters": {"a1": A, "b1": B}})


def test_clipping_a_long_sum_does_not_recurse_and_survives_pickle():
    """A 2 000-term sum is a left-deep tree 2 000 levels deep: clipping it is iterative, and a
    pickled model rebuilds the clipping from the user's text and the bounds (not twice)."""
    import pickle

    from pidplus.model import SDPModel

    big = " + ".join(f"{i}e-6*y[k-1]" for i in range(2000))
    m = SDPModel(a=[big], b=[1.0], delay=1, bounds={"y": (0.0, 10.0)})
    want = sum(i * 1e-6 * 10.0 for i in range(2000))  # y clipped to 10
    assert abs(m.params["a1"]([100.0, 100.0], [0.0, 0.0]) - want) < 1e-9
    m2 = pickle.loads(pickle.dumps(m))
    assert m2.params["a1"].source == big
    assert m2.params["a1"].expr == m.params["a1"].expr  # clipped once, like the original
    assert m2.params["a1"]([100.0, 100.0], [0.0, 0.0]) == m.params["a1"]([100.0, 100.0], [0.0, 0.0])


# ------------------------------------------------------------------------------------------------
# clip="tangent": each SDP continued by its tangent beyond the bounds (issue 17 item 6)
# ------------------------------------------------------------------------------------------------

CUBIC = "-0.5 + 0.1*y[k-1] - 0.02*y[k-1]**2 + 0.003*y[k-1]**3"


def test_tangent_is_the_polynomial_inside_and_its_tangent_outside():
    m = SDPModel(a=[CUBIC], b=[B], bounds=BOUNDS, clip="tangent")
    c = [-0.5, 0.1, -0.02, 0.003]  # independent route: numpy's polynomial and its derivative
    p = np.polynomial.Polynomial(c)
    for y in (0.0, 0.7, 2.0):
        assert m.frozen(y=y, u=0.5)[0][0] == pytest.approx(-0.0 + p(y), rel=1e-12, abs=1e-15)
    for y in (2.5, 7.0, -3.0):
        edge = min(max(y, 0.0), 2.0)
        tangent = p(edge) + p.deriv()(edge) * (y - edge)
        assert m.frozen(y=y, u=0.5)[0][0] == pytest.approx(tangent, rel=1e-12)
    # b1 = 1 + u^2: tangent beyond u = 1 is 2 + 2 (u - 1)
    assert m.frozen(y=1.0, u=3.0)[1][0] == pytest.approx(2.0 + 2.0 * 2.0)


def test_tangent_value_and_slope_are_continuous_at_the_bounds():
    m = SDPModel(a=[CUBIC], b=[B], bounds=BOUNDS, clip="tangent")
    h = 1e-6
    for edge in (0.0, 2.0):
        f = [m.frozen(y=edge + d, u=0.5)[0][0] for d in (-h, 0.0, h)]
        assert f[0] == pytest.approx(f[1], abs=1e-5) and f[2] == pytest.approx(f[1], abs=1e-5)
        assert (f[2] - f[1]) / h == pytest.approx((f[1] - f[0]) / h, rel=1e-3)


def test_tangent_in_the_model_file_and_simulation(tmp_path):
    m = SDPModel(a=[CUBIC], b=[B], bounds=BOUNDS, clip="tangent")
    back = SDPModel.load(m.save(tmp_path / "t.toml"))
    assert back.clip == "tangent"
    u = np.linspace(0.0, 3.0, 40)
    np.testing.assert_allclose(back.simulate(u), m.simulate(u), rtol=1e-14)
    assert "tangents" in m.describe()
    # the array evaluator agrees with the scalar one beyond the bounds
    Y = np.array([[0.0, 0.0], [3.0, -1.0]])
    U = np.zeros((2, 2))
    np.testing.assert_allclose(m.params["a1"].expr.array(Y, U),
                               [m.params["a1"]([0.0, v], [0.0, 0.0]) for v in (3.0, -1.0)])
    again = pickle.loads(pickle.dumps(m))
    assert again.frozen(y=3.0, u=0.5)[0][0] == pytest.approx(m.frozen(y=3.0, u=0.5)[0][0])


def test_tangent_falls_back_to_hold_for_non_smooth_expressions():
    pwl = "0.5 + 0.2*max(y[k-1] - 1.0, 0)"
    m = SDPModel(a=[pwl], b=[0.5], bounds=BOUNDS, clip="tangent")
    held = SDPModel(a=[pwl], b=[0.5], bounds=BOUNDS)
    assert m.frozen(y=5.0)[0][0] == held.frozen(y=5.0)[0][0]
    with pytest.raises(ValueError, match="tangent"):
        SDPModel(a=[CUBIC], b=[B], bounds=BOUNDS, clip="spline")
