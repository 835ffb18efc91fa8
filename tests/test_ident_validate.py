"""One validation figure (issue 17 item 3): ``pidplus.ident.validate`` everywhere.

The figure is the free run from the first K measured outputs (K = the model's longest lag),
scored over samples K..T-1.  The documented user one-liner
``np.sqrt(np.mean((y[K:] - model.simulate(u, y0=y[:K])[K:]) ** 2))`` must reproduce what fit(),
search() and the command line report, to 1e-9 relative, for linear and SDP models with and without
an offset; and the linear figure must agree with an independent simulation (scipy's lfilter).
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from scipy.signal import lfilter, lfiltic
from signals import random_levels
from typer.testing import CliRunner

from pidplus import SDPModel
from pidplus.cli import app
from pidplus.ident import fit, sdp, search, sriv, validate


def one_liner(model: SDPModel, u, y) -> float:
    K = max(max(model.lags), 1)
    return float(np.sqrt(np.mean((y[K:] - model.simulate(u, y0=y[:K])[K:]) ** 2)))


def _plant(offset: float, seed: int, N: int = 700):
    rng = np.random.default_rng(seed)
    true = SDPModel(a=["-0.6 + 0.05*y[k-1]", 0.05], b=[0.4, 0.2], delay=2, offset=offset)
    u = random_levels(2 * N, 0.0, 2.0, (4, 20), rng)
    y = true.simulate(u, y0=[0.0, 0.0]) + 0.02 * rng.standard_normal(2 * N)
    return u[:N], y[:N], u[N:], y[N:]


def test_validate_matches_lfilter_for_a_linear_model():
    """Independent route: lfilter with the initial conditions of the first K samples."""
    rng = np.random.default_rng(3)
    u = rng.standard_normal(400)
    a, b = [-1.3, 0.42], [0.0, 0.0, 0.5, 0.3]  # delay 2: b2, b3
    y = lfilter(b, np.r_[1.0, a], u) + 0.01 * rng.standard_normal(400)
    model = SDPModel(a=a, b=[0.5, 0.3], delay=2)
    v = validate(model, u, y)
    K = v.K
    assert K == 3 and v.n == 400 - K
    # lfilter from sample K on, its state built from the measured y[K-1], y[K-2] and u[K-1..K-3]
    zi = lfiltic(b, np.r_[1.0, a], y[K - 1 :: -1][:2], u[K - 1 :: -1][:3])
    ys = lfilter(b, np.r_[1.0, a], u[K:], zi=zi)[0]
    ref = float(np.sqrt(np.mean((y[K:] - ys) ** 2)))
    assert v.rms == pytest.approx(ref, rel=1e-9)
    assert v.rms == one_liner(model, u, y)


@pytest.mark.parametrize("offset", [0.0, 1.5])
def test_fit_reports_the_one_liner(offset):
    ue, ye, uv, yv = _plant(offset, 11)
    res = sdp(ue, ye, (2, 2, 2), states={"a1": "y[k-1]"}, offset=offset != 0.0)
    for forms in ({"a1": "poly2"}, {"a1": "const"}, None):
        model = fit(res, forms=forms, validate=(uv, yv))
        ident = model.meta["identification"]
        assert ident["rms_val"] == pytest.approx(one_liner(model, uv, yv), rel=1e-9)
        assert ident["rms"] == pytest.approx(one_liner(model, ue, ye), rel=1e-9)
        assert ident["y0_val"] == list(yv[: ident["K"]])


@pytest.mark.parametrize("offset", [False, True])
def test_search_sim_column_is_the_validation_figure(offset):
    ue, ye, uv, yv = _plant(2.0 if offset else 0.0, 12)
    df = search(ue, ye, n=[1, 2], m=[1, 2], delay=[2], criterion="sim", validate=(uv, yv), n_jobs=1,
                offset=offset)
    for _, row in df.iterrows():
        res = sriv(ue, ye, int(row.n), int(row.m), int(row.delay), offset=offset, warn=False)
        assert row.sim == pytest.approx(one_liner(res.to_model(), uv, yv), rel=1e-9)


@pytest.mark.parametrize("sdp_spec", [None, "a1=y[k-1],a2=const,b2=const,b3=const"])
def test_cli_json_and_written_model_reproduce_the_figure(tmp_path, sdp_spec):
    ue, ye, uv, yv = _plant(1.0, 13)
    pd.DataFrame({"u": ue, "y": ye}).to_csv(tmp_path / "est.csv", index=False)
    pd.DataFrame({"u": uv, "y": yv}).to_csv(tmp_path / "val.csv", index=False)
    out = tmp_path / "m.toml"
    args = ["identify", str(tmp_path / "est.csv"), "--u", "u", "--y", "y", "--validate",
            str(tmp_path / "val.csv"), "--out", str(out), "--json"]
    args += ["--sdp", sdp_spec] if sdp_spec else ["--search", "n=2,m=2,delay=2"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.stderr
    summary = json.loads(res.stdout)
    model = SDPModel.load(out)
    # the CSV round trip is exact for the data; the figure is of the model as written
    dv = pd.read_csv(tmp_path / "val.csv")
    ref = one_liner(model, dv["u"].to_numpy(float), dv["y"].to_numpy(float))
    assert summary["rms_val"] == pytest.approx(ref, rel=1e-9)
    assert summary["validation"]["K"] == max(model.lags)
    assert f"validation RMS {summary['rms_val']:.4g}" in res.stderr


def test_diverged_run_is_inf():
    model = SDPModel(a=[-1.5], b=[1.0], delay=1)
    u = np.ones(300)
    y = np.ones(300)
    v = validate(model, u, y)
    assert v.diverged and v.rms == np.inf and "diverged" in v.summary()
