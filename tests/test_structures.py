"""Where the setpoint enters: the paper's unity form, CAPTAIN's PIP feedback form and the forward-path
PIP (issue 12 item 1).

Rogers' example (CAPTAIN): A = 1 - 1.2 z^-1 + 0.35 z^-2, B = z^-1 + 0.5 z^-2 (pidplus: a = [-1.2, 0.35],
b = [1, 0.5], delay 1), poles 0.6 0.5 0.3 0.2.  The closed loops are rebuilt independently with
python-control from the plant transfer function and the controller's polynomials.
"""

from __future__ import annotations

import control
import numpy as np
import pytest

from pidplus import Poles, SDPModel, SDPPIDPlus, simulate, simulate_batch

ROGERS = SDPModel(a=[-1.2, 0.35], b=[1.0, 0.5], delay=1)
POLES = [0.6, 0.5, 0.3, 0.2]


def _ztf(q_coeffs, dt=1.0):
    """A polynomial in q = z^-1 (ascending) as a python-control transfer function in z."""
    c = np.asarray(q_coeffs, float)
    return control.tf(c, np.r_[1.0, np.zeros(c.size - 1)], dt)


def closed_loop(a, b, k, states, structure):
    """y/r and the loop's characteristic transfer function feedback(G, C) from python-control.

    u = -k x with x = [z, s, de, s_(k-2).., u_(k-1)..], z = e / (1 - q), s = e (unity) or -y
    (feedback), de = (1 - q) s: (1 + Ku(q)) u = -k_z/(1 - q) e - Ks(q) s.
    """
    k = dict(zip(states, k, strict=True))
    G = _ztf(np.r_[0.0, b]) / _ztf(np.r_[1.0, a])
    n = len(a)
    ks = np.zeros(max(n, 2))
    ks[0] = k["e"] + k.get("de", 0.0)
    ks[1] -= k.get("de", 0.0)
    for i in range(2, n):
        ks[i] += k[f"e[k-{i}]"]
    ku = np.r_[1.0, [k[f"u[k-{j}]"] for j in range(1, len(b))]]
    D = 1 / _ztf(ku)  # 1 / (1 + Ku)
    I = control.tf([1.0, 0.0], [1.0, -1.0], 1.0)
    C = -D * (k["z"] * I + _ztf(ks))  # u = C (r - y) in the unity form
    Cr = C if structure == "unity" else -D * k["z"] * I
    loop = control.feedback(G, C)
    return loop * Cr, loop


@pytest.mark.parametrize("structure", ["unity", "feedback"])
def test_structures_keep_the_gains_and_the_designed_poles(structure):
    c = SDPPIDPlus(ROGERS, Poles(POLES), structure=structure)
    ref = SDPPIDPlus(ROGERS, Poles(POLES))
    np.testing.assert_array_equal(c.k, ref.k)  # the structure does not change the design
    T, loop = closed_loop([-1.2, 0.35], [1.0, 0.5], c.k, c.states, structure)
    p = control.poles(control.minreal(loop, tol=1e-9, verbose=False))
    p = np.sort_complex(p[np.abs(p) > 1e-7])
    np.testing.assert_allclose(np.sort(p.real), sorted(POLES), atol=1e-7)
    assert np.all(np.abs(p.imag) < 1e-7)
    # pidplus's closed loop equals python-control's, sample by sample
    N = 60
    r = np.r_[np.zeros(5), np.ones(N - 5)]
    res = simulate(ROGERS, c, r, y0=0.0, u0=0.0)
    y_pc = control.forced_response(T, T=np.arange(N), U=r).outputs
    np.testing.assert_allclose(res.y, y_pc, atol=1e-9)


def test_feedback_form_does_not_overshoot_where_the_unity_form_does():
    r = np.r_[np.zeros(5), np.ones(60)]
    ov = {}
    for st in ("unity", "feedback"):
        res = simulate(ROGERS, SDPPIDPlus(ROGERS, Poles(POLES), structure=st), r, y0=0.0, u0=0.0)
        ov[st] = res.metrics()["overshoot_pct"]
        assert res.y[-1] == pytest.approx(1.0, abs=1e-6)
    assert ov["unity"] == pytest.approx(3.96, abs=0.05)  # issue 12: "overshoots 4.0 %"
    assert ov["feedback"] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("structure", ["unity", "feedback", "forward"])
@pytest.mark.parametrize("design", ["place", "lq"])
def test_batch_runs_the_same_structure(structure, design):
    from pidplus import LQ

    model = SDPModel(a=["-1.2 + 0.001*y[k-1]", 0.35, -0.02], b=[1.0, 0.5], delay=2)
    spec = Poles([0.6, 0.5, 0.4, 0.3, 0.2, 0.1]) if design == "place" else LQ(frozen={"y": 2.0})
    c = SDPPIDPlus(model, spec, structure=structure, u_min=-3.0, u_max=3.0, du_max=0.5, y0=2.0, u0=0.5)
    assert c.schedule.kind == ("place" if design == "place" else "affine")
    r = np.r_[np.full(5, 2.0), np.full(60, 3.0)]
    rb = simulate_batch(model, c, r, 2, y0=2.0, u0=0.5)
    rs = simulate(model, c, r, y0=2.0, u0=0.5)
    np.testing.assert_allclose(rb.u[:, 0], rs.u, rtol=1e-10, atol=1e-12)


def test_feedback_structure_starts_bumpless_from_the_operating_point():
    c = SDPPIDPlus(ROGERS, Poles(POLES), structure="feedback", y0=4.0, u0=1.5 * 0.15 / 1.5)
    # at the operating point with r = y0 the first output is u0
    assert c.step(4.0, 4.0) == pytest.approx(c.u0, abs=1e-12)


def test_unknown_structure_is_refused():
    with pytest.raises(ValueError, match="structure"):
        SDPPIDPlus(ROGERS, Poles(POLES), structure="bogus")
    with pytest.raises(ValueError, match="incremental"):
        SDPPIDPlus(ROGERS, Poles(POLES), structure="feedback", law="incremental")


def forward_closed_loop(a_plant, b_plant, a_model, b_model, k, states):
    """y/r of the forward-path PIP with python-control: the proportional, derivative and compensator
    terms act on y_hat = Gm u (internal model), the integral on r - y measured:
    u = D (-k_z I (r - y) + Ks y_hat)  =>  u = H (-k_z I) (r - y),  H = D / (1 - D Ks Gm)."""
    k = dict(zip(states, k, strict=True))
    Gp = _ztf(np.r_[0.0, b_plant]) / _ztf(np.r_[1.0, a_plant])
    Gm = _ztf(np.r_[0.0, b_model]) / _ztf(np.r_[1.0, a_model])
    ks = np.zeros(max(len(a_model), 2))
    ks[0] = k["e"] + k.get("de", 0.0)
    ks[1] -= k.get("de", 0.0)
    D = 1 / _ztf(np.r_[1.0, [k[f"u[k-{j}]"] for j in range(1, len(b_model))]])
    I = control.tf([1.0, 0.0], [1.0, -1.0], 1.0)
    H = control.feedback(D, _ztf(ks) * Gm, sign=1)  # D / (1 - D Ks Gm)
    return control.feedback(Gp * H * (-k["z"]) * I, 1)


def test_forward_path_equals_the_feedback_form_on_the_nominal_model():
    r = np.r_[np.zeros(5), np.ones(60)]
    y = {st: simulate(ROGERS, SDPPIDPlus(ROGERS, Poles(POLES), structure=st), r, y0=0.0, u0=0.0).y
         for st in ("feedback", "forward")}
    np.testing.assert_array_equal(y["forward"], y["feedback"])  # y_hat = y exactly


@pytest.mark.parametrize("plant_ab", [([-1.2, 0.35], [1.0, 0.5]), ([-1.25, 0.38], [0.8, 0.5])],
                         ids=["nominal", "mismatch"])
def test_forward_path_closed_loop_against_python_control(plant_ab):
    a_p, b_p = plant_ab
    plant = SDPModel(a=a_p, b=b_p, delay=1)
    c = SDPPIDPlus(ROGERS, Poles(POLES), structure="forward")
    T = forward_closed_loop(a_p, b_p, [-1.2, 0.35], [1.0, 0.5], c.k, c.states)
    N = 80
    r = np.r_[np.zeros(5), np.ones(N - 5)]
    res = simulate(plant, c, r, y0=0.0, u0=0.0)
    np.testing.assert_allclose(res.y, control.forced_response(T, T=np.arange(N), U=r).outputs, atol=1e-9)
    assert res.y[-1] == pytest.approx(1.0, abs=1e-4)  # integral action on the measured output
    if a_p == [-1.2, 0.35]:  # nominal: the designed poles, plus the internal model's (they cancel)
        p = control.poles(T)
        p = p[np.abs(p) > 1e-6]
        model_poles = np.roots([1.0, -1.2, 0.35]).real  # 0.7, 0.5
        np.testing.assert_allclose(np.sort(p.real), sorted([*POLES, *model_poles]), atol=1e-6)
        pm = control.poles(control.minreal(T, tol=1e-6, verbose=False))
        np.testing.assert_allclose(np.sort(pm.real), sorted(POLES), atol=1e-6)
    rb = simulate_batch(plant, c, r, 2, y0=0.0, u0=0.0)  # (a compiled path must honour the structure)
    np.testing.assert_allclose(rb.y[:, 0], res.y, rtol=1e-10, atol=1e-10)
