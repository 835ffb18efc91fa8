"""The model reference of a two-degree-of-freedom SDP-PID+ (issue 26, Eqs. R1-R4, runtime/_reference.py).

Checked against closed forms: on a plant that is the model itself the output follows the first-order
reference r + (y0 - r) p^k exactly and the applied input is the model's inverse of it, so the feedback
adds nothing (Eq. R4); with the actuator limit binding the output is the model's own saturated
trajectory; on a plant the model gets wrong the integral still brings the output to the setpoint.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

import pidplus
from pidplus.cli import app
from pidplus.control import LQ
from pidplus.runtime import SDPPIDPlus, load_controller, save_controller
from pidplus.sim import simulate, simulate_batch

runner = CliRunner()


def _sdp() -> pidplus.SDPModel:
    """A first-order plant whose gain grows 6x across its range (0..10), pole 0.9 (0.8 at the top)."""
    return pidplus.SDPModel(a=["-0.9 + 0.01*y[k-1]"], b=["0.1*(1 + 0.5*y[k-1])"], dt=1.0,
                            bounds={"y": (0.0, 10.0)})


def _eq(m: pidplus.SDPModel, y: float) -> float:
    """The model's equilibrium input at output y."""
    return float(m.steady_state(y=y)[0])


def _tau(p: float) -> float:
    """The reference time constant (dt = 1) of pole p (Eq. R1)."""
    return 0.0 if p == 0.0 else -1.0 / math.log(p)


@settings(max_examples=40, deadline=None)
@given(a=st.floats(0.3, 0.95), b=st.floats(0.2, 2.0), p=st.floats(0.0, 0.9), r=st.floats(-2.0, 2.0),
       which=st.sampled_from(["SDP-PID+", "PID"]))
def test_on_its_own_model_the_loop_follows_the_first_order_reference_exactly(a: float, b: float, p: float,
                                                                            r: float, which: str) -> None:
    """y_k = r + (y0 - r) p^k (Eq. R1) and u_k = (y*_(k+1) - a y_k) / b: the model's inverse (Eq. R2).

    For the SDP-PID+ and for a PID given the same reference (``ReferencePID``): the feedback's
    error stays 0, so the input is the reference's alone.
    """
    from pidplus.evaluation.baselines import PID, ReferencePID

    m = pidplus.SDPModel(a=[-a], b=[b], dt=1.0)
    c: object
    if which == "PID":
        pid = PID(kp=0.3, ki=0.1, kd=0.0, dt=1.0, u_min=-1e6, u_max=1e6)
        c = ReferencePID(pid, m, _tau(p), u0=0.0, y0=0.0)
    else:
        c = SDPPIDPlus(m, LQ(), u_min=-1e6, u_max=1e6, u0=0.0, y0=0.0, reference_tau=_tau(p))
    T = 40
    res = simulate(m, c, np.full(T, r), y0=0.0, u0=0.0)
    k = np.arange(T)
    y_ref = r + (0.0 - r) * p ** k
    assert np.allclose(res.y, y_ref, atol=1e-9 * (1 + abs(r)))
    u_ref = (r + (0.0 - r) * p ** (k + 1) - a * y_ref) / b
    assert np.allclose(res.u, u_ref, atol=1e-8 * (1 + abs(r)) / b)
    if isinstance(c, SDPPIDPlus):  # the feedback's share: only the reference's increments move the input
        assert c.components["reference"] == pytest.approx(res.u[-1] - res.u[-2], abs=1e-9)


@settings(max_examples=30, deadline=None)
@given(delay=st.integers(1, 3), p=st.floats(0.0, 0.8), r=st.floats(-2.0, 2.0),
       a2=st.floats(-0.2, 0.2), b2=st.floats(0.0, 0.45))
def test_higher_orders_and_delays_follow_the_reference_after_the_delay(delay: int, p: float, r: float,
                                                                       a2: float, b2: float) -> None:
    """n = 2, m = 2, delay d: y_k = r + (y0 - r) p^max(k - d + 1, 0) (Eq. R1 d samples on, R2 exact)."""
    m = pidplus.SDPModel(a=[-1.1, 0.3 + a2], b=[0.5, b2], delay=delay, dt=1.0)
    c = SDPPIDPlus(m, LQ(), u_min=-1e6, u_max=1e6, u0=0.0, y0=0.0, reference_tau=_tau(p))
    T = 30
    res = simulate(m, c, np.full(T, r), y0=0.0, u0=0.0)
    k = np.arange(T)
    assert np.allclose(res.y, r + (0.0 - r) * p ** np.maximum(k - delay + 1, 0), atol=1e-7 * (1 + abs(r)))


@settings(max_examples=25, deadline=None)
@given(a=st.floats(0.3, 0.95), b1=st.floats(0.1, 1.0), ratio=st.floats(1.05, 3.0), r=st.floats(-2.0, 2.0),
       which=st.sampled_from(["SDP-PID+", "PID"]))
def test_a_nonminimum_phase_numerator_gets_the_held_inverse(a: float, b1: float, ratio: float, r: float,
                                                             which: str) -> None:
    """(R6) b2 > b1: the zero at -b2/b1 lies outside the unit circle, so the one-move inverse rings.

    The reference then holds its input over the numerator's span: u_k = c with the model's output two
    samples on, under u_k = u_(k+1) = c, at the target (tau = 0: r), computed here by hand,
    c = (r - a^2 y_k - a b2 u_(k-1)) / (a b1 + b1 + b2).  On the model itself the loop applies exactly
    that input and settles at r; the one-move inverse (``HOLD = False``) grows until the limits.
    """
    import pidplus.runtime._reference as reference
    from pidplus.evaluation.baselines import PID, ReferencePID

    b2 = ratio * b1
    m = pidplus.SDPModel(a=[-a], b=[b1, b2], dt=1.0)

    def loop() -> object:
        if which == "PID":
            return ReferencePID(PID(kp=0.3, ki=0.1, kd=0.0, dt=1.0, u_min=-1e6, u_max=1e6), m, 0.0,
                                u0=0.0, y0=0.0)
        return SDPPIDPlus(m, LQ(), u_min=-1e6, u_max=1e6, u0=0.0, y0=0.0, reference_tau=0.0)

    T = 40
    res = simulate(m, loop(), np.full(T, r), y0=0.0, u0=0.0)
    y, u_prev, us = 0.0, 0.0, []
    for _ in range(T):
        c = (r - a * a * y - a * b2 * u_prev) / (a * b1 + b1 + b2)
        us.append(c)
        y, u_prev = a * y + b1 * c + b2 * u_prev, c
    assert np.allclose(res.u, us, atol=1e-8 * (1 + abs(r)) / b1)
    assert abs(res.y[-1] - r) <= 1e-6 * (1 + abs(r))
    if abs(r) > 0.1 and ratio >= 1.2:  # the one-move inverse alone: u_k = -(b2/b1) u_(k-1) + ...
        saved = reference.HOLD
        reference.HOLD = False
        try:
            ring = simulate(m, loop(), np.full(T, r), y0=0.0, u0=0.0)
        finally:
            reference.HOLD = saved
        assert np.max(np.abs(ring.u)) > 10 * np.max(np.abs(res.u))


def test_with_the_limit_binding_the_output_is_the_models_saturated_trajectory() -> None:
    """tau = 0 and a move the actuator cannot make in one sample: u at the limit, y the model's under it.

    The velocity law: with the state law a scheduled gain moves the input whenever it changes, even
    at zero error (the integral state carries the operating point), with or without the reference.
    """
    m = _sdp()
    y0, r = 2.0, 8.0
    u0 = _eq(m, y0)
    c = SDPPIDPlus(m, LQ(frozen={"y": 5.0}), u_min=0.0, u_max=3.0, u0=u0, y0=y0, reference_tau=0.0,
                   law="velocity")
    res = simulate(m, c, np.full(60, r), y0=y0, u0=u0)
    # independently: the model driven at u_max until one more sample would pass r, then its inverse
    y, ys, us = y0, [], []
    for _ in range(60):
        ys.append(y)
        a1, b1 = -0.9 + 0.01 * y, 0.1 * (1 + 0.5 * y)
        u = min(max((r + a1 * y) / b1, 0.0), 3.0)
        us.append(u)
        y = -a1 * y + b1 * u
    assert np.allclose(res.y, ys, atol=1e-9) and np.allclose(res.u, us, atol=1e-9)
    assert res.u.max() == 3.0 and abs(res.y[-1] - r) < 1e-9


@pytest.mark.parametrize("gain", [0.6, 1.5])
def test_on_a_plant_the_model_gets_wrong_the_integral_reaches_the_setpoint(gain: float) -> None:
    m = _sdp()
    plant = pidplus.SDPModel(a=["-0.9 + 0.01*y[k-1]"], b=[f"{gain}*0.1*(1 + 0.5*y[k-1])"], dt=1.0)
    y0 = 4.0
    u0 = float(plant.steady_state(y=y0)[0])
    c = SDPPIDPlus(m, LQ(frozen={"y": 4.0}), u_min=0.0, u_max=20.0, u0=u0, y0=y0, reference_tau=3.0)
    r = np.r_[np.full(10, 4.0), np.full(150, 6.0), np.full(150, 3.0)]
    res = simulate(plant, c, r, y0=y0, u0=u0)
    assert abs(res.y[159] - 6.0) < 1e-3 and abs(res.y[-1] - 3.0) < 1e-3
    assert np.all(np.isfinite(res.u)) and res.u.min() >= 0.0 and res.u.max() <= 20.0


def test_the_reference_changes_tracking_not_the_loop() -> None:
    """A disturbance at a constant setpoint: the same response with and without the reference (R4)."""
    m = _sdp()
    y0 = 4.0
    u0 = _eq(m, y0)
    kw = dict(u_min=0.0, u_max=20.0, u0=u0, y0=y0)
    a = SDPPIDPlus(m, LQ(frozen={"y": 4.0}), **kw)  # type: ignore[arg-type]
    b = SDPPIDPlus(m, LQ(frozen={"y": 4.0}), reference_tau=5.0, **kw)  # type: ignore[arg-type]
    d = np.r_[np.zeros(20), np.full(80, 0.5)]
    ra = simulate(m, a, np.full(100, y0), y0=y0, u0=u0, d_out=d)
    rb = simulate(m, b, np.full(100, y0), y0=y0, u0=u0, d_out=d)
    assert np.allclose(ra.u, rb.u, atol=1e-12) and np.allclose(ra.y, rb.y, atol=1e-12)


def test_the_file_keeps_the_reference_and_batch_runs_are_the_scalar_runs(tmp_path) -> None:  # type: ignore[no-untyped-def]
    m = _sdp()
    y0 = 4.0
    u0 = _eq(m, y0)
    c = SDPPIDPlus(m, LQ(frozen={"y": 4.0}), u_min=0.0, u_max=20.0, u0=u0, y0=y0, reference_tau=4.0)
    path = save_controller(c, tmp_path / "c.toml")
    assert "reference_tau = 4.0" in path.read_text()
    c2 = load_controller(path)
    assert c2.reference_tau == 4.0
    r = np.r_[np.full(5, 4.0), np.full(40, 7.0)]
    r1, r2 = simulate(m, c, r, y0=y0, u0=u0), simulate(m, c2, r, y0=y0, u0=u0)
    assert np.array_equal(r1.u, r2.u)
    br = simulate_batch(m, c, r, 3, y0=y0, u0=u0)
    for i in range(3):
        assert np.array_equal(br.u[:, i], r1.u)
    # a copy runs on its own histories
    c3 = copy.copy(c)
    c3.step(7.0, 4.0)
    assert c.components["reference"] != c3.components["reference"] or c.u_history != c3.u_history


def test_manual_mode_restarts_the_reference_at_the_measurement() -> None:
    """Back to automatic: the reference starts where the plant is, not where it was left.

    With the setpoint at the measurement, the first automatic input is the model's input that holds
    the output there (the reference's move from the manual value, Eq. R2), the feedback adding
    nothing (zero error).
    """
    m = _sdp()
    y0 = 4.0
    u0 = _eq(m, y0)
    c = SDPPIDPlus(m, LQ(frozen={"y": 4.0}), u_min=0.0, u_max=20.0, u0=u0, y0=y0, reference_tau=4.0,
                   law="velocity")
    c.set_manual(u0 + 1.0)
    for _ in range(5):
        c.step(5.0, 5.0)
    c.set_auto()
    u = c.step(5.0, 5.0)
    assert u == pytest.approx(_eq(m, 5.0), abs=1e-9)
    assert c.components["reference"] == pytest.approx(_eq(m, 5.0) - (u0 + 1.0), abs=1e-9)


def test_refusals_name_the_option() -> None:
    m = _sdp()
    for kw in ({"law": "incremental", "form": "pi+"}, {"structure": "forward"}):
        with pytest.raises(ValueError, match="reference_tau"):
            SDPPIDPlus(m, LQ(frozen={"y": 4.0}), u_min=0, u_max=20, reference_tau=1.0, **kw)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=">= 0"):
        SDPPIDPlus(m, LQ(frozen={"y": 4.0}), u_min=0, u_max=20, reference_tau=-1.0)


def test_cli_design_writes_it_and_codegen_refuses_it_in_one_line(tmp_path) -> None:  # type: ignore[no-untyped-def]
    mfile = tmp_path / "m.toml"
    _sdp().save(mfile)
    out = tmp_path / "c.toml"
    base = ["design", str(mfile), "--out", str(out), "--u-min", "0", "--u-max", "20", "--frozen", "y=4"]
    r = runner.invoke(app, [*base, "--reference-tau", "-2"])
    assert r.exit_code == 2 and "--reference-tau" in r.output and not out.exists()
    r = runner.invoke(app, [*base, "--reference-tau", "6"])
    assert r.exit_code == 0, r.output
    assert "reference: tau = 6 s" in r.stdout and "trusted" not in r.stdout  # no data range of u
    assert load_controller(out).reference_tau == 6.0
    assert load_controller(out).reference_trusted_u is None
    m2 = tmp_path / "m2.toml"  # with the record's input range (Eq. R5): named, and in --json
    pidplus.SDPModel(a=["-0.9 + 0.01*y[k-1]"], b=["0.1*(1 + 0.5*y[k-1])"], dt=1.0,
                     bounds={"y": (0.0, 10.0), "u": (2.0, 6.0)}).save(m2)
    r = runner.invoke(app, ["design", str(m2), "--out", str(out), "--u-min", "0", "--u-max", "20", "--frozen",
                            "y=4", "--reference-tau", "0"])
    assert r.exit_code == 0, r.output
    from pidplus.runtime._reference import TRUST

    assert TRUST is not None
    lo, hi = 2.0 - 4.0 * TRUST, 6.0 + 4.0 * TRUST
    assert f"the model's inverse trusted for u in [{lo:.4g}, {hi:.4g}]" in r.stdout
    assert load_controller(out).reference_trusted_u == (lo, hi)
    import json

    r = runner.invoke(app, ["design", str(m2), "--out", str(out), "--u-min", "0", "--u-max", "20", "--frozen",
                            "y=4", "--reference-tau", "0", "--json"])
    assert json.loads(r.stdout)["reference_trusted_u"] == [lo, hi]
    r = runner.invoke(app, [*base, "--reference-tau", "6"])
    r = runner.invoke(app, ["codegen", str(out), "--target", "c", "--out", str(tmp_path / "gen")])
    assert r.exit_code == 1 and "model reference" in r.output and len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "gen").exists()


def test_tune_scores_the_reference_law_it_returns() -> None:
    """tune's evaluator runs the controller with its reference: its IAE is the scalar simulation's."""
    from pidplus.evaluation._tune import Spec, _Evaluator, _Space, spec_metrics
    from pidplus.sim.plants import Demonstrator

    m = _sdp()
    y0 = 4.0
    u0 = _eq(m, y0)
    c = SDPPIDPlus(m, LQ(frozen={"y": 4.0}), u_min=0.0, u_max=20.0, u0=u0, y0=y0, reference_tau=3.0,
                   law="velocity")
    r = np.r_[np.full(5, 4.0), np.full(60, 7.0), np.full(60, 3.0)]
    z = np.zeros(r.size)
    d = Demonstrator(name="t", plant=m, model=m, design=c.design, u_min=0.0, u_max=20.0, y_label="y",
                     u_label="u", r=r, y0=y0, u0=u0, d_out=z, d_in=z, noise_std=0.0)
    space = _Space("one", ["x"], np.zeros(1), np.ones(1), np.zeros(1), lambda x: copy.deepcopy(c),
                   lambda x: {})
    ev = _Evaluator(d, Spec(criterion="iae"), space, 0, False)
    figs, ok = ev.simulate(np.zeros((1, 1)))
    res = simulate(m, copy.deepcopy(c), r, y0=y0, u0=u0)
    iae = spec_metrics(res.t, res.r, res.y, res.u, u_limits=(0.0, 20.0))["iae"]
    assert ok[0] and figs["iae"][0] == pytest.approx(float(np.ravel(iae)[0]), rel=1e-12)
    one_dof = SDPPIDPlus(m, LQ(frozen={"y": 4.0}), u_min=0.0, u_max=20.0, u0=u0, y0=y0, law="velocity")
    res1 = simulate(m, one_dof, r, y0=y0, u0=u0)
    iae1 = float(np.ravel(spec_metrics(res1.t, res1.r, res1.y, res1.u, u_limits=(0.0, 20.0))["iae"])[0])
    assert abs(figs["iae"][0] - iae1) > 0.05 * iae1  # and it is not the 1-DOF law's score


def test_compare_runs_the_pids_with_the_same_reference(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from pidplus import compare

    m = pidplus.SDPModel(a=[-1.5, 0.56], b=[0.1], delay=3, dt=1.0)  # gain 1.667, dead time: the rules apply
    with_ref = SDPPIDPlus(m, LQ(), u_min=0.0, u_max=20.0, u0=3.0, y0=5.0, reference_tau=2.0)
    without = SDPPIDPlus(m, LQ(), u_min=0.0, u_max=20.0, u0=3.0, y0=5.0)
    pa, pb = save_controller(with_ref, tmp_path / "a.toml"), save_controller(without, tmp_path / "b.toml")
    ta, tb = compare(str(pa)).table, compare(str(pb)).table
    refs = [n for n in ta.index if n.endswith(" + reference")]
    assert refs and not [n for n in tb.index if n.endswith(" + reference")]
    for n in refs:  # each is its PID's row with the reference: another run, not a copy
        base = n[: -len(" + reference")]
        assert ta.loc[base, "status"] == "ok" and ta.loc[n, "iae"] != ta.loc[base, "iae"]


def test_scalar_runs_of_a_population_are_candidate_major_copies() -> None:
    """ScalarRuns([a, b], 2) (tune's fallback): runs a, a, b, b, each its controller's own step."""
    from pidplus.runtime._controller import ScalarRuns

    m = _sdp()
    u0 = _eq(m, 4.0)
    a = SDPPIDPlus(m, LQ(frozen={"y": 4.0}), u_min=0.0, u_max=20.0, u0=u0, y0=4.0, law="incremental",
                   form="pi+")
    b = SDPPIDPlus(m, LQ(R=5.0, frozen={"y": 4.0}), u_min=0.0, u_max=20.0, u0=u0, y0=4.0, reference_tau=2.0)
    pop = ScalarRuns([a, b], 2)
    singles = [copy.copy(c) for c in (a, a, b, b)]
    for c in singles:
        c.reset()
    rng = np.random.default_rng(3)
    for _ in range(25):
        y = 4.0 + rng.normal(0.0, 0.5, 4)
        want = [c.step(6.0, float(yi)) for c, yi in zip(singles, y, strict=True)]
        np.testing.assert_array_equal(pop.step(6.0, y), want)
    assert pop.n_limited.shape == (4,)


@pytest.mark.parametrize("which", ["SDP-PID+", "PID"])
@settings(max_examples=25, deadline=None)
@given(lo=st.floats(-1.0, 1.0), span=st.floats(0.5, 3.0), frac=st.floats(0.0, 1.0), y0f=st.floats(0.0, 1.0))
def test_the_reference_trusts_the_model_within_its_data_input_range(which: str, lo: float, span: float,
                                                                    frac: float, y0f: float) -> None:
    """Eq. R5: a setpoint whose steady input lies in the data's input range widened by TRUST x its span
    gets u_ff clipped into that range; on its own model the loop is the model driven by the clipped
    inverse (computed here by hand) and reaches r without offset.  A setpoint beyond keeps the
    actuator limits (its first move is the model's unclipped inverse)."""
    from pidplus.evaluation.baselines import PID, ReferencePID
    from pidplus.runtime._reference import TRUST

    assert TRUST is not None
    hi = lo + span
    tlo, thi = lo - TRUST * span, hi + TRUST * span
    m = pidplus.SDPModel(a=[-0.9], b=[0.1], dt=1.0, bounds={"y": (lo, hi), "u": (lo, hi)})  # steady y = u

    def run(y0: float, r: float) -> object:
        c: object
        if which == "PID":
            pid = PID(kp=0.3, ki=0.1, kd=0.0, dt=1.0, u_min=-1e3, u_max=1e3, u0=y0)
            c = ReferencePID(pid, m, 0.0, u0=y0, y0=y0)
        else:
            c = SDPPIDPlus(m, LQ(), u_min=-1e3, u_max=1e3, u0=y0, y0=y0, reference_tau=0.0)
        return simulate(m, c, np.full(80, r), y0=y0, u0=y0)

    y0 = tlo + y0f * (thi - tlo)
    r = tlo + frac * (thi - tlo)  # inside the trusted range: clipped
    res = run(y0, r)
    y, ys, us = y0, [], []
    for _ in range(80):
        ys.append(y)
        u = min(max((r - 0.9 * y) / 0.1, tlo), thi)
        us.append(u)
        y = 0.9 * y + 0.1 * u
    assert np.allclose(res.y, ys, atol=1e-9) and np.allclose(res.u, us, atol=1e-8)
    assert res.u.min() >= tlo - 1e-12 and res.u.max() <= thi + 1e-12
    r_out = thi + 0.5 + frac  # beyond: the actuator limits, the model's inverse in one move
    res = run(y0, r_out)
    assert res.u[0] == pytest.approx((r_out - 0.9 * y0) / 0.1, rel=1e-9)
    assert res.y[1] == pytest.approx(r_out, abs=1e-9)


def test_a_model_without_a_data_input_range_keeps_the_actuator_limits() -> None:
    """Eq. R5 needs the model's ``bounds["u"]``: without it the first move is the unclipped inverse."""
    m = pidplus.SDPModel(a=[-0.9], b=[0.1], dt=1.0, bounds={"y": (0.0, 1.0)})
    c = SDPPIDPlus(m, LQ(), u_min=-1e3, u_max=1e3, u0=0.0, y0=0.0, reference_tau=0.0)
    res = simulate(m, c, np.full(10, 0.8), y0=0.0, u0=0.0)
    assert res.u[0] == pytest.approx(8.0, rel=1e-9)
