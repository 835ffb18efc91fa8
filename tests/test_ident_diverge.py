"""The SDP route never answers with a model that diverges on its own estimation record (issue 26).

On a pH record (the pH CSTR of :mod:`pidplus.sim.plants`, record 4 of docs/evaluation.md) the
first-order SDP structure's best cross-validated candidate (0.2256) diverged once refitted on the
whole record: the route returned it and ``identify`` refused the record (exit 1), while the
structure search ranked the structure by that score.  Now the refitted candidate's free run is
checked like its stability, the next candidate (here the linear model) answers, and the search
scores a structure by the model the route returns.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from typer.testing import CliRunner

from pidplus.cli import app
from pidplus.ident._fit import fit
from pidplus.ident._sdp import sdp
from pidplus.sim.plants import PHCSTR

LEVELS = [15.6, 12.5, 11.2, 13.6, 16.2, 17.1, 17.8, 16.6, 14.1, 11.9, 15.6]


def _record() -> tuple[np.ndarray, np.ndarray]:
    u = np.concatenate([np.full(80, v) for v in LEVELS])
    y = PHCSTR().simulate(u)
    return u, y + np.random.default_rng(26).normal(0.0, 0.002 * float(np.ptp(y)), y.size)


def _stays_in_range(model, u: np.ndarray, y: np.ndarray) -> bool:
    """Independently of the route's check: the model's free run from the record's start stays finite
    and within the record's range widened by its span."""
    ys = model.simulate(u, y0=y[: max(model.lags[0], 1)])
    lo, hi = float(np.min(y)), float(np.max(y))
    return bool(np.all(np.isfinite(ys)) and np.all((ys >= lo - (hi - lo)) & (ys <= hi + (hi - lo))))


def test_the_route_answers_with_a_model_that_follows_its_own_record():
    u, y = _record()
    model = fit(sdp(u, y, (1, 1, 1), states={"a1": "y[k-1]", "b1": "y[k-1]"}, offset=True), dt=15.0, folds=2)
    ident = model.meta["identification"]
    assert not ident["diverged"]
    assert _stays_in_range(model, u, y)


def test_identify_with_the_first_order_search_writes_a_model(tmp_path):
    u, y = _record()
    data = tmp_path / "ph.csv"
    pd.DataFrame({"u": u, "y": y}).to_csv(data, index=False)
    out = tmp_path / "m.toml"
    r = CliRunner().invoke(app, ["identify", str(data), "--u", "u", "--y", "y", "--dt", "15", "--search",
                                 "n=1:1,m=1:1,delay=1:1", "--sdp", "a*=y[k-1],b*=y[k-1]", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert out.exists()
