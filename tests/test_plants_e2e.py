"""The user path on the first-principles plants, run on the plants (issue 26; slow).

``bench/e2e_plants.py`` holds the path (experiment, ``identify``, ``design``, tuning, the plant
scenario, the PI tuned on the plant); docs/evaluation.md records its figures.  These tests run the
design part on each plant and check what the docs claim of it; the full comparison with tuning
(several minutes per plant on this machine) runs with ``-m slow``.
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

_BENCH = Path(__file__).resolve().parents[1] / "bench" / "e2e_plants.py"


def _bench():
    spec = importlib.util.spec_from_file_location("e2e_plants", _BENCH)
    mod = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
@pytest.mark.parametrize("name", ["tank", "hx", "ph"])
def test_user_path_on_the_plant(name, tmp_path):
    e2e = _bench()
    res = e2e.user_path(name, tmp_path)
    pi = res["pi"]
    for who in ("design", "nominal", "tuned"):
        f = res[who]
        assert f["diverged"] == 0.0, who  # every pidplus controller holds the plant
        assert math.isfinite(f["iae"])
    assert math.isfinite(res["tuned_ms"]) and res["tuned_ms"] <= 1.6 + 1e-9  # the margin it states
    assert math.isfinite(pi["iae"])
    if name != "ph":  # the SDP route: design on the local model, in deviation variables
        assert res["identified"] == "SDP" and res["law"] == "velocity"
        assert "not the local dynamics" in res["design_note"]
    assert res["design"]["iae"] <= 1.3 * pi["iae"]  # the default design holds on every plant
    # the figures of docs/evaluation.md (seeded, deterministic): within 2 % of the recorded ones
    rec = RECORDED[name]
    for who, iae in rec.items():
        assert res[who]["iae"] == pytest.approx(iae, rel=0.02), (who, res[who]["iae"])


#: IAE on the plant of docs/evaluation.md ("End to end on first-principles plants")
RECORDED: dict[str, dict[str, float]] = {
    "tank": {"design": 468.9, "nominal": 432.6, "tuned": 432.7, "pi": 431.5},
    "hx": {"design": 742.3, "nominal": 2456.0, "tuned": 2452.0, "pi": 756.7},
    "ph": {"design": 206.0, "nominal": 1844.0, "tuned": 1844.0, "pi": 160.6},
}

def test_plant_scenarios_start_at_the_plants_steady_state():
    e2e = _bench()
    for name in ("tank", "hx", "ph"):
        d = e2e.plant_scenario(name)
        assert float(d.plant.steady_output(d.u0)) == pytest.approx(d.y0, abs=1e-6)
        assert d.u_min < d.u0 < d.u_max
        assert np.unique(d.r).size == 3  # steps across the range and back
