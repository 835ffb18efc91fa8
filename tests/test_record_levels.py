"""The record's settled levels (``identification.levels``), where a held gain's margin is judged (issue 26).

``pidplus.ident._checks.settled_levels`` against the closed-form steady states of a linear plant
driven by held inputs; ``design --max-ms`` of an SDP model whose local dynamics cannot be scheduled
judges its one weight at the design point and those levels (docs/conventions.md, "Where the margin
of a held gain is judged"); a malformed entry is refused in one line.
"""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

import pidplus
from pidplus.cli import app
from pidplus.ident._checks import MIN_HOLD, settled_levels
from pidplus.sim.plants import PHCSTR

runner = CliRunner()


@settings(max_examples=40, deadline=None)
@given(a=st.floats(0.3, 0.8), K=st.floats(0.5, 3.0), hold=st.integers(60, 120),
       levels=st.lists(st.floats(0.0, 10.0), min_size=2, max_size=8).filter(lambda v: max(v) - min(v) > 0.5),
       seed=st.integers(0, 2**16))
def test_levels_are_the_steady_states_of_the_holds(a: float, K: float, hold: int, levels: list[float],
                                                   seed: int) -> None:
    """y_(k+1) = a y_k + (1 - a) K u_k: a hold of u at v settles at K v.

    The last quarter of a hold starts 0.75 hold >= 45 samples after its step: a^45 <= 4.4e-5 of the move.
    """
    u = np.concatenate([np.full(hold, v) for v in levels])
    y = np.zeros(u.size)
    y[0] = K * levels[0]
    for k in range(u.size - 1):
        y[k + 1] = a * y[k] + (1 - a) * K * u[k]
    span = float(np.ptp(y))
    y = y + np.random.default_rng(seed).normal(0.0, 1e-4 * max(span, 1e-9), y.size)
    got = settled_levels(u, y)
    want = sorted(K * v for v in levels)
    # each returned level is one of the holds' steady states, and each hold's is within 2 % of the
    # range of a returned one (the merge rule)
    for g in got:
        assert min(abs(g - w) for w in want) <= 1e-3 * span + 1e-9
    for w in want:
        assert min(abs(g - w) for g in got) <= 0.02 * span + 1e-3 * span
    assert all(b - a_ > 0.02 * span for a_, b in zip(got, got[1:], strict=False))


def test_short_holds_and_unsettled_holds_give_no_level() -> None:
    rng = np.random.default_rng(3)
    u = np.repeat(rng.uniform(0, 1, 60), 3)  # a PRBS-like record: holds of 3 samples
    assert settled_levels(u, np.cumsum(u)) == []
    ramp = np.concatenate([np.zeros(MIN_HOLD), np.ones(200)])
    y = np.linspace(0.0, 50.0, ramp.size)  # the output still moving through the long hold
    assert settled_levels(ramp, y) == []


def _ph_record(tmp_path):  # type: ignore[no-untyped-def]
    """The pH bench's record (bench/e2e_plants.py: levels, 80-sample holds, 0.2 % noise, seed 26)."""
    levels = [15.6, 12.5, 10.8, 13.5, 16.2, 17.2, 18.0, 16.6, 14.5, 11.5, 15.6]
    u = np.concatenate([np.full(80, v) for v in levels])
    y = PHCSTR().simulate(u)
    y = y + np.random.default_rng(26).normal(0.0, 0.002 * float(np.ptp(y)), y.size)
    path = tmp_path / "ph.csv"
    pd.DataFrame({"u": u, "y": y}).to_csv(path, index=False)
    return path, u, y


def test_design_judges_a_held_gain_at_the_records_levels(tmp_path) -> None:  # type: ignore[no-untyped-def]
    data, u, y = _ph_record(tmp_path)
    mfile = tmp_path / "m.toml"
    r = runner.invoke(app, ["identify", str(data), "--u", "u", "--y", "y", "--dt", "15", "--search",
                            "n=1:1,m=1:1,delay=1:1", "--sdp", "a*=y[k-1],b*=y[k-1]", "--out", str(mfile)])
    assert r.exit_code == 0, r.output
    model = pidplus.SDPModel.load(mfile)
    levels = model.meta["identification"]["levels"]
    assert levels == settled_levels(u, y) and len(levels) >= 8
    r = runner.invoke(app, ["design", str(mfile), "--out", str(tmp_path / "c.toml"), "--u-min", "4",
                            "--u-max", "40", "--max-ms", "1.3"])
    assert r.exit_code == 0, r.output
    assert "tangent linear model" in r.output  # the held path: the local dynamics are not scheduled
    line = next(ln for ln in r.output.splitlines() if ln.startswith("Ms at the frozen points"))
    ys = sorted(float(v) for v in re.findall(r"y=([-0-9.e+]+):", line))
    lo, hi = model.bounds["y"]
    inside = [lv for lv in levels if lo <= lv <= hi]
    # the knots: the record's levels (each the model's equilibrium there) and the design point
    for lv in inside:
        assert min(abs(v - lv) for v in ys) <= 5e-4 * max(1.0, abs(lv))
    assert len(ys) in (len(inside), len(inside) + 1)


def test_a_malformed_levels_entry_is_refused_in_one_line(tmp_path) -> None:  # type: ignore[no-untyped-def]
    m = pidplus.SDPModel(a=["-0.9 + 0.01*y[k-1]"], b=["0.1*(1 + 0.5*y[k-1])"], dt=1.0,
                         bounds={"y": (0.0, 10.0), "u": (0.0, 10.0)})
    path = tmp_path / "m.toml"
    m.save(path)
    text = path.read_text() + '\n[identification]\nlevels = ["high", 2.0]\n'
    path.write_text(text)
    out = tmp_path / "c.toml"
    r = runner.invoke(app, ["design", str(path), "--out", str(out), "--u-min", "0", "--u-max", "10",
                            "--max-ms", "1.3", "--fixed"])
    assert r.exit_code != 0
    assert "identification.levels" in r.output and "Traceback" not in r.output
    assert not out.exists()
