"""The SDP structure search: ``identify --search ... --sdp "a*=...,b*=..."`` (issue 26).

``--sdp a1=y[k-1],b1=y[k-1]`` fixes a first-order structure; on a second-order plant (the coupled
tanks) that route kept a linear first-order model whose design was unstable on the plant.  With
``a*``/``b*`` the SDP route runs at every structure of ``--search`` and keeps the best by its own
selection figure, a later structure (by n, m = n first) only when 5 % better.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from pidplus.cli import app
from pidplus.cli.identify import SDP_SEARCH_MAX, expand_wildcards
from pidplus.ident import fit
from pidplus.ident._sdp import sdp
from pidplus.model import SDPModel
from pidplus.sim.plants import CoupledTanks, TorricelliTank


def _record(plant, levels, hold, path, seed=26):
    u = np.concatenate([np.full(hold, v) for v in levels])
    y = plant.simulate(u)
    y = y + np.random.default_rng(seed).normal(0.0, 0.002 * np.ptp(y), y.size)
    pd.DataFrame({"u": u, "y": y}).to_csv(path, index=False)
    return u, y


def test_expand_wildcards_names_every_parameter_and_lets_named_ones_override():
    st = {"a*": "y[k-1]", "b*": "u[k-1]", "b2": "const", "a3": "y[k-2]", "offset": "const"}
    assert expand_wildcards(st, 2, 2, 2) == {"a1": "y[k-1]", "a2": "y[k-1]", "b2": "const", "b3": "u[k-1]",
                                             "offset": "const"}
    # a3 is outside n = 2 (dropped); without b* the b's are constant
    assert expand_wildcards({"a*": "y[k-1]"}, 1, 2, 1) == {"a1": "y[k-1]", "b1": "const", "b2": "const"}


def _identify(path, *extra):
    return CliRunner().invoke(app, ["identify", str(path), "--u", "u", "--y", "y", "--dt", "5", *extra])


def test_coupled_tanks_search_finds_the_second_order(tmp_path):
    data = tmp_path / "tanks.csv"
    u, y = _record(CoupledTanks(), [8.0, 5.0, 11.0, 6.5, 13.5, 4.5, 10.0, 15.0, 8.0], 150, data)
    out = tmp_path / "m.toml"
    r = _identify(data, "--search", "n=1:2,m=1:2,delay=1:1", "--sdp", "a*=y[k-1],b*=y[k-1]",
                  "--out", str(out), "--json")
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout[r.stdout.index("{"):])
    table = summary["sdp_search"]
    assert [(t["n"], t["m"]) for t in table] == [(1, 1), (1, 2), (2, 2), (2, 1)]  # by n, m = n first
    chosen = [t for t in table if t.get("chosen")]
    assert len(chosen) == 1 and chosen[0]["n"] == 2  # the plant's order
    assert summary["structure"][0] == 2
    model = SDPModel.load(out)
    assert not model.is_linear and model.n == 2
    # a later structure is kept only when 5 % better than every one kept before it
    best = min(t["score"] for t in table[:2])
    assert chosen[0]["score"] < 0.95 * best
    # the table's score is the route's own figure for that structure (recomputed here)
    first = table[0]
    res = sdp(u, y, (1, 1, 1), states={"a1": "y[k-1]", "b1": "y[k-1]"}, offset=True)
    again = fit(res, dt=5.0, folds=2).meta["identification"]["selection"]["final_rms"]
    assert first["score"] == pytest.approx(again, rel=1e-9)


def test_first_order_tank_keeps_the_first_order(tmp_path):
    data = tmp_path / "tank.csv"
    _record(TorricelliTank(), [10.0, 6.0, 13.0, 8.0, 15.0, 4.5, 11.5, 10.0], 120, data)
    out = tmp_path / "m.toml"
    r = _identify(data, "--search", "n=1:2,m=1:1,delay=1:1", "--sdp", "a*=y[k-1],b*=y[k-1]",
                  "--out", str(out))
    assert r.exit_code == 0, r.output
    assert "by the SDP structure search" in r.stderr
    model = SDPModel.load(out)
    assert model.n == 1 and not model.is_linear


@pytest.mark.parametrize("args,needle", [
    (["--sdp", "a*=y[k-1],b*=y[k-1]"], "add --search"),
    (["--search", "n=1:3,m=1:3,delay=1:1", "--sdp", "a*=y[k-1]"], f"at most {SDP_SEARCH_MAX}"),
    (["--search", "n=1:2,m=1:1,delay=1:1", "--sdp", "a*=y[k-1]", "--form", "a1=linear"], "drop --form"),
    (["--search", "n=1:2,m=1:1,delay=1:1", "--sdp", "a*=y[k-1]", "--v", "d"], "with --v"),
    (["--search", "n=1:2,m=1:1,delay=1:1", "--sdp", "c*=y[k-1]"], "unknown parameter name"),
])
def test_wildcard_misuse_is_one_line_and_writes_nothing(tmp_path, args, needle):
    data = tmp_path / "d.csv"
    rng = np.random.default_rng(0)
    pd.DataFrame({"u": rng.normal(size=200), "y": rng.normal(size=200), "d": rng.normal(size=200)}).to_csv(
        data, index=False)
    out = tmp_path / "m.toml"
    r = _identify(data, *args, "--out", str(out))
    assert r.exit_code == 2, r.output
    assert needle in r.output and "Traceback" not in r.output
    assert not out.exists()
