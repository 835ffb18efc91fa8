"""Closed-loop records (issue 17 item 5): recognised, and identified from the setpoint.

An open-loop-unstable plant x_k = 1.05 x_(k-1) + 0.5 u_(k-1), measured y_k = x_k + v_k, under
proportional feedback u_k = 0.9 (r_k - y_k) (closed-loop pole 0.6) with a stepping setpoint.
Without the setpoint the command line warns that the record looks closed-loop; with --setpoint r
the closed-loop IV puts the open-loop pole within 0.03 of 1.05.  A Monte Carlo compares the
closed-loop IV's bias with the open-loop SRIV's on the same records (the independent route).
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from pidplus import SDPModel
from pidplus.cli import app
from pidplus.ident import cliv, closed_loop_check, sriv

POLE = 1.05


def loop(seed: int, N: int = 1500, sigma: float = 0.05):
    rng = np.random.default_rng(seed)
    r = np.repeat(rng.uniform(-1.0, 1.0, N // 50 + 1), 50)[:N]
    x, up = 0.0, 0.0
    y, u = np.zeros(N), np.zeros(N)
    for k in range(N):
        x = POLE * x + 0.5 * up
        y[k] = x + sigma * rng.standard_normal()
        u[k] = 0.9 * (r[k] - y[k])
        up = u[k]
    return u, y, r


def test_monte_carlo_closed_loop_iv_against_open_loop_sriv_bias():
    cl, ol = [], []
    for seed in range(20):
        u, y, r = loop(seed)
        cl.append(float(cliv(u, y, r, 1, 1, 1).poles[0].real))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = sriv(u, y, 1, 1, 1, offset=True, warn=False)
        ol.append(float(np.max(np.abs(res.poles))))
    bias_cl, bias_ol = abs(np.mean(cl) - POLE), abs(np.mean(ol) - POLE)
    assert bias_cl < 0.01 and np.std(cl) < 0.01
    assert bias_ol > 0.05  # the open-loop estimate describes the loop: stable
    assert bias_cl < 0.1 * bias_ol


def test_detection_open_and_closed_loop():
    u, y, r = loop(3)
    assert closed_loop_check(u, y)["closed_loop"]
    # the same plant in open loop (stable version, random levels): not flagged
    rng = np.random.default_rng(4)
    uo = np.repeat(rng.uniform(-1.0, 1.0, 31), 50)[:1500]
    yo = SDPModel(a=[-0.9], b=[0.5], delay=1).simulate(uo) + 0.05 * rng.standard_normal(1500)
    assert not closed_loop_check(uo, yo)["closed_loop"]


def test_no_false_alarm_on_random_open_loop_records():
    from signals import random_levels

    for seed in range(12):
        rng = np.random.default_rng(100 + seed)
        poles = rng.uniform(0.3, 0.95, int(rng.integers(1, 4)))
        b = ["0.5*(1 + 0.4*u[k-1])"] if seed % 2 else [0.5]
        model = SDPModel(a=np.poly(poles)[1:].tolist(), b=b, delay=1, offset=0.3)
        u = random_levels(1500, 0.0, 2.0, (2, 30), rng) if seed % 3 else rng.standard_normal(1500)
        y = model.simulate(u, y0=np.zeros(max(model.lags)))
        y = y + 0.05 * np.std(y) * np.convolve(rng.standard_normal(1500), np.ones(5) / 5, "same")
        assert not closed_loop_check(u, y)["closed_loop"], seed


def _cli(tmp_path, *extra):
    u, y, r = loop(7)
    path = tmp_path / "loop.csv"
    pd.DataFrame({"u": u, "y": y, "r": r}).to_csv(path, index=False)
    out = tmp_path / "m.toml"
    res = CliRunner().invoke(app, ["identify", str(path), "--u", "u", "--y", "y", "--search",
                                   "n=1:2,m=1,delay=1:2", "--out", str(out), "--json", *extra])
    return res, out


def test_cli_warns_without_setpoint(tmp_path):
    res, out = _cli(tmp_path)
    assert "looks closed-loop" in res.stderr and "--setpoint" in res.stderr
    if res.exit_code == 0:  # written or refused: either way the user is told about the feedback
        assert json.loads(res.stdout)["closed_loop"]["detected"]


def test_cli_with_setpoint_identifies_the_unstable_plant(tmp_path):
    res, out = _cli(tmp_path, "--setpoint", "r")
    assert res.exit_code == 0, res.stderr
    assert json.loads(res.stdout)["closed_loop"]["setpoint"] == "r"
    a, _ = SDPModel.load(out).frozen()
    assert abs(np.max(np.abs(np.roots(np.r_[1.0, a]))) - POLE) < 0.03
    assert "closed-loop IV" in res.stderr and "open-loop unstable" in res.stderr


def test_setpoint_needs_search(tmp_path):
    res, _ = _cli(tmp_path, "--setpoint", "r", "--sdp", "a1=y[k-1],b1=const")
    assert res.exit_code == 2 and "--setpoint works with --search" in res.stderr


@pytest.mark.parametrize("seed", [0, 1])
def test_cliv_on_an_open_loop_record_agrees_with_sriv(seed):
    """With the setpoint = the (exogenous) input, CLIV is an ordinary IV: it agrees with SRIV."""
    rng = np.random.default_rng(seed)
    u = np.repeat(rng.uniform(-1.0, 1.0, 61), 25)[:1500]
    y = SDPModel(a=[-1.2, 0.35], b=[0.4], delay=2).simulate(u) + 0.02 * rng.standard_normal(1500)
    c = cliv(u, y, u, 2, 1, 2)
    s = sriv(u, y, 2, 1, 2, offset=True, warn=False)
    np.testing.assert_allclose(np.sort(c.poles.real), np.sort(np.real(s.poles)), atol=0.03)
