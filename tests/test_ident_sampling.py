"""Real sampling (issue 17 item 4): time column, irregular steps, resampling, decimation, fast sampling.

Simulated plants with known truth: a first-order plant with time constant 2 s sampled at 10 ms
(pole exp(-0.01/2) = 0.99501, which the fixed |p - 1| < 0.01 integrator test used to refuse), and
a record with a jittered time column (steps 0.30-0.42 s).
"""

from __future__ import annotations

import json
import re

import numpy as np
import pandas as pd
import pytest
from scipy.signal import lfilter
from typer.testing import CliRunner

from pidplus import SDPModel
from pidplus.cli import app
from pidplus.ident import IdentInputError
from pidplus.ident._sriv import cancel_tol, unit_tol
from pidplus.ident._validate import oversampling, prepare_sampling

TAU, DT, N = 2.0, 0.01, 6000


def _fast_record(seed: int = 1):
    rng = np.random.default_rng(seed)
    p = np.exp(-DT / TAU)
    u = np.repeat(rng.choice([0.0, 1.0], N // 200 + 1), 200)[:N]
    y = lfilter([0.0, 1.0 - p], [1.0, -p], u) + 0.002 * rng.standard_normal(N)
    return np.arange(N) * DT, u, y


def _identify(tmp_path, df, *extra):
    path = tmp_path / "d.csv"
    df.to_csv(path, index=False)
    out = tmp_path / "m.toml"
    res = CliRunner().invoke(app, ["identify", str(path), "--u", "u", "--y", "y", "--out", str(out),
                                   "--json", *extra])
    assert res.exit_code == 0, res.stderr
    return json.loads(res.stdout), res.stderr, SDPModel.load(out)


def _pole(model: SDPModel) -> float:
    a, _ = model.frozen()
    return float(np.max(np.abs(np.roots(np.r_[1.0, a]))))


def test_fast_sampled_first_order_plant_is_identified(tmp_path):
    t, u, y = _fast_record()
    df = pd.DataFrame({"t": t, "u": u, "y": y})
    summary, err, model = _identify(tmp_path, df, "--time", "t", "--search", "n=1,m=1:2,delay=1:2")
    assert model.dt == pytest.approx(DT, rel=1e-9)
    assert abs(_pole(model) - np.exp(-DT / TAU)) < 2e-3
    assert "--decimate" in err  # the over-sampling advice names the option
    # decimated by 10: dt 0.1 s, pole exp(-0.1 / 2)
    summary, err, model = _identify(tmp_path, df, "--time", "t", "--decimate", "10", "--search",
                                    "n=1,m=1:2,delay=1:2")
    assert model.dt == pytest.approx(10 * DT, rel=1e-9)
    assert summary["sampling"]["decimate"] == 10 and summary["samples"] == N // 10
    assert abs(_pole(model) - np.exp(-10 * DT / TAU)) < 2e-3


def test_fixed_integrator_tolerance_scales_with_the_record():
    # a 2 s time constant at 10 ms over 60 s (6000 samples): tau < record, not an integrator
    assert 1.0 - np.exp(-DT / TAU) > unit_tol(N)
    # a pole whose time constant is longer than the record is one
    assert 1.0 - np.exp(-1.0 / (2 * N)) < unit_tol(N)
    assert unit_tol(50) == pytest.approx(1e-2)  # short records keep the fixed tolerance
    # the cancellation test is the same relative s-plane distance at any dt
    for dt in (1e-3, 1e-2):
        p, z = np.exp(-dt / TAU), np.exp(-dt / (1.02 * TAU))  # 2 % apart in continuous time
        assert abs(p - z) < cancel_tol(p, 10**6)
        z_far = np.exp(-dt / (2.0 * TAU))
        assert abs(p - z_far) > cancel_tol(p, 10**6)


def test_oversampling_estimate_against_truth():
    _, u, y = _fast_record(2)
    tau_s, factor = oversampling(u, y)
    assert tau_s == pytest.approx(TAU / DT, rel=0.1) and factor == min(int(tau_s // 10), N // 1000)
    assert oversampling(u[:1500], y[:1500])[1] == 1  # decimating would leave fewer than 1 000 samples
    assert oversampling(u[::40], y[::40])[1] == 1  # 0.4 s steps: 5 samples per time constant


def test_jittered_time_column(tmp_path):
    rng = np.random.default_rng(4)
    M = 1500
    steps = rng.uniform(0.30, 0.42, M - 1)
    t = np.r_[0.0, np.cumsum(steps)]
    u = np.repeat(rng.choice([-1.0, 1.0], M // 15 + 1), 15)[:M]
    y = SDPModel(a=[-0.8], b=[0.4], delay=1).simulate(u) + 0.01 * rng.standard_normal(M)
    df = pd.DataFrame({"t": t, "u": u, "y": y})
    summary, err, model = _identify(tmp_path, df, "--time", "t", "--search", "n=1,m=1,delay=1")
    med = float(np.median(steps))
    assert model.dt == pytest.approx(med, rel=0.02)
    mt = re.search(r"irregular sampling: steps ([\d.]+) \.\. ([\d.]+) s", err)
    assert mt, err
    assert float(mt.group(1)) == pytest.approx(steps.min(), rel=1e-3)
    assert float(mt.group(2)) == pytest.approx(steps.max(), rel=1e-3)
    s = summary["sampling"]
    assert s["source"] == "time column" and s["irregular_share"] > 0.3
    # --resample: a uniform grid over the same span
    summary, err, model = _identify(tmp_path, df, "--time", "t", "--resample", "--search",
                                    "n=1,m=1,delay=1")
    assert summary["sampling"]["resampled"] and "interpolated onto a uniform grid" in err
    assert summary["samples"] == int(np.floor((t[-1] - t[0]) / med)) + 1


def test_no_time_and_no_dt_says_dt_1_is_assumed(tmp_path):
    rng = np.random.default_rng(5)
    u = np.repeat(rng.choice([-1.0, 1.0], 61), 10)[:600]
    y = SDPModel(a=[-0.7], b=[0.5], delay=1).simulate(u) + 0.01 * rng.standard_normal(600)
    summary, err, model = _identify(tmp_path, pd.DataFrame({"u": u, "y": y}), "--search", "n=1,m=1,delay=1")
    assert "dt = 1 is assumed" in err and model.dt == 1.0
    summary, err, model = _identify(tmp_path, pd.DataFrame({"u": u, "y": y}), "--search", "n=1,m=1,delay=1",
                                    "--dt", "0.5")
    assert "assumed" not in err and model.dt == 0.5


def test_prepare_sampling_errors():
    u, y = np.arange(100.0) % 7, np.arange(100.0) % 5
    t = np.arange(100.0)
    t[50] = t[49]
    with pytest.raises(IdentInputError, match="not strictly increasing"):
        prepare_sampling(u, y, t=t)
    with pytest.raises(IdentInputError, match="give one of them"):
        prepare_sampling(u, y, t=np.arange(100.0), dt=1.0)
    with pytest.raises(IdentInputError, match="resample needs a time column"):
        prepare_sampling(u, y, resample=True)
    with pytest.raises(IdentInputError, match="too few to decimate"):
        prepare_sampling(u, y, decimate=10)


def test_cli_time_options_are_usage_errors(tmp_path):
    path = tmp_path / "d.csv"
    pd.DataFrame({"t": np.arange(50.0), "u": np.arange(50.0) % 3, "y": np.arange(50.0) % 4}).to_csv(path,
                                                                                                  index=False)
    for extra, frag in ((["--time", "t", "--dt", "1"], "give one of them"), (["--resample"], "needs --time"),
                        (["--time", "tt"], "no --time column 'tt'"), (["--decimate", "0"], "--decimate 0")):
        res = CliRunner().invoke(app, ["identify", str(path), "--u", "u", "--y", "y", "--search", "n=1",
                                       "--out", str(tmp_path / "m.toml"), *extra])
        assert res.exit_code == 2 and frag in res.stderr, (extra, res.stderr)
