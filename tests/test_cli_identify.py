"""``pidplus identify``: CSV in, model file out; the file loads and the demos' loaders accept it."""

import json

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from pidplus import SDPModel
from pidplus.cli import app
from pidplus.cli.identify import parse_assignments, parse_search, structure_from_names
from pidplus.errors import UsageError


def _data(tmp_path, model, T=1500, seed=0, noise=0.02):
    rng = np.random.default_rng(seed)
    u = np.repeat(rng.uniform(0, 10, T // 10 + 1), 10)[:T]
    y = model.simulate(u)
    y = y + noise * np.std(y) * rng.standard_normal(T)
    path = tmp_path / "data.csv"
    pd.DataFrame({"u": u, "y": y}).to_csv(path, index=False)
    return path


def test_search_writes_the_best_linear_model(tmp_path):
    true = SDPModel(a=[-0.8], b=[0.5], delay=3)
    data = _data(tmp_path, true)
    out = tmp_path / "m.toml"
    res = CliRunner().invoke(app, ["identify", str(data), "--u", "u", "--y", "y", "--search",
                                   "n=1:2,m=1:2,delay=1:4", "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["structure"] == [1, 1, 3]
    model = SDPModel.load(out)
    assert (model.n, model.m, model.delay) == (1, 1, 3)
    a, b = model.frozen()
    assert a[0] == pytest.approx(-0.8, abs=0.02) and b[-1] == pytest.approx(0.5, rel=0.05)
    assert (tmp_path / "m-fit.png").exists()


def test_sdp_writes_a_state_dependent_model(tmp_path):
    true = SDPModel(a=["-0.0564*u[k-2] + 0.2836"], b=[192.0957], delay=3, dt=0.5)
    data = _data(tmp_path, true, T=2000, noise=0.01)
    out = tmp_path / "reel.toml"
    res = CliRunner().invoke(app, ["identify", str(data), "--u", "u", "--y", "y", "--sdp",
                                   "a1=u[k-2],b3=const", "--form", "a1=linear", "--dt", "0.5",
                                   "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    model = SDPModel.load(out)
    assert not model.params["a1"].constant and model.params["b3"].constant
    assert model.dt == 0.5
    a_lo, _ = model.frozen(u=0.0)
    a_hi, _ = model.frozen(u=10.0)
    assert a_lo[0] == pytest.approx(0.2836, abs=0.03)
    assert a_hi[0] == pytest.approx(0.2836 - 0.564, abs=0.05)
    assert json.loads(res.stdout)["rt2"] > 0.95


def test_argument_parsers_reject_bad_input():
    assert parse_search("n=1:2, delay=3")["delay"] == [3]
    with pytest.raises(UsageError, match="n=1:3"):
        parse_search("n=1-3")
    assert parse_assignments("a1=y[k-3],b3=const", "--sdp") == {"a1": "y[k-3]", "b3": "const"}
    with pytest.raises(UsageError, match="unknown parameter name"):
        parse_assignments("c1=y[k-1]", "--sdp")
    with pytest.raises(UsageError, match="without gaps"):
        structure_from_names(["a2", "b1"])
    assert structure_from_names(["a1", "a2", "b3", "b4"]) == (2, 2, 3)


def test_missing_column_and_missing_mode(tmp_path):
    data = _data(tmp_path, SDPModel(a=[-0.5], b=[1.0], delay=1), T=200)
    r = CliRunner().invoke(app, ["identify", str(data), "--u", "q", "--y", "y", "--search", "n=1"])
    assert r.exit_code != 0 and "no column 'q'" in r.output
    r = CliRunner().invoke(app, ["identify", str(data), "--u", "u", "--y", "y"])
    assert r.exit_code != 0 and "--search" in r.output


def test_offset_auto_says_what_it_chose(tmp_path):
    """A zero-mean record: auto leaves the offset off and says why; a record with a DC level gets it."""
    rng = np.random.default_rng(5)
    T = 800
    u = np.repeat(rng.choice([-1.0, 1.0], T // 10 + 1), 10)[:T]
    y = SDPModel(a=[-0.7], b=[0.5], delay=2).simulate(u) + 0.01 * rng.standard_normal(T)
    for shift, used, why in ((0.0, False, "no DC level"), (50.0, True, "has a DC level")):
        path = tmp_path / f"d{shift}.csv"
        pd.DataFrame({"u": u, "y": y + shift}).to_csv(path, index=False)
        res = CliRunner().invoke(app, ["identify", str(path), "--u", "u", "--y", "y", "--search",
                                       "n=1:2,m=1,delay=1:3", "--out", str(tmp_path / f"m{shift}.toml"),
                                       "--json"])
        assert res.exit_code == 0, res.stderr
        summary = json.loads(res.stdout)
        assert summary["offset"]["used"] is used and why in summary["offset"]["why"]
        assert summary["structure"] == [1, 1, 2]
        assert f"offset {'on' if used else 'off'}" in res.stderr


def test_dc_level_without_offset_is_flagged_as_an_integrator():
    """SRIV on a large DC level without the offset: the pole goes to z = 1; the search flags it with
    the hint to use the offset (issue 8 item 6)."""
    from pidplus.ident import search

    rng = np.random.default_rng(2)
    T = 1500
    u = np.repeat(rng.choice([0.0, 1.0], T // 30 + 1), 30)[:T]
    y = 1000.0 + SDPModel(a=[-0.9], b=[0.2], delay=1).simulate(u) + 0.05 * rng.standard_normal(T)
    table = search(u, y, n=1, m=[1, 2], delay=1, n_jobs=1, offset=False)
    flagged = table[table["message"].str.contains("pole at z = 1", regex=False)]
    assert not flagged.empty and not flagged["ok"].any()
    assert flagged["message"].str.contains("use the offset", regex=False).all()
    with_offset = search(u, y, n=1, m=1, delay=1, n_jobs=1, offset=True)
    assert bool(with_offset["ok"].iloc[0])


def test_linear_route_refines_sriv_on_the_output_error_where_better(tmp_path):
    """The linear route: SRIV, then its output-error refinement where that is better on the
    selection data (here the validation record); the written model is the one reported."""
    from pidplus.ident import validate

    rng = np.random.default_rng(21)
    T = 1600
    u = np.repeat(rng.uniform(-1.0, 1.0, T // 15 + 1), 15)[:T]
    true = SDPModel(a=[-1.5, 0.6], b=[0.2], delay=1)
    # coloured output noise: SRIV (no noise model) and OE differ
    e = np.convolve(rng.standard_normal(T), np.ones(8) / 8, mode="same") * 0.2
    y = true.simulate(u, y0=[0.0, 0.0]) + e + 3.0
    est, val = tmp_path / "e.csv", tmp_path / "v.csv"
    pd.DataFrame({"u": u[:800], "y": y[:800]}).to_csv(est, index=False)
    pd.DataFrame({"u": u[800:], "y": y[800:]}).to_csv(val, index=False)
    out = tmp_path / "m.toml"
    res = CliRunner().invoke(app, ["identify", str(est), "--u", "u", "--y", "y", "--search",
                                   "n=2,m=1,delay=1", "--validate", str(val), "--out", str(out), "--json"])
    assert res.exit_code == 0, res.stderr
    summary = json.loads(res.stdout)
    lin = summary["linear"]
    assert lin["chosen"] in ("sriv", "oe") and lin["oe"] is not None
    best = min(lin["sriv"], lin["oe"])
    assert lin[lin["chosen"]] == best
    assert summary["rms_val"] == pytest.approx(best, rel=1e-9)
    written = validate(SDPModel.load(out), u[800:], y[800:]).rms
    assert written == pytest.approx(best, rel=1e-9)
