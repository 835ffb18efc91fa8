"""The margin-scheduled design (``pidplus design --max-ms``) on the three plants, run ON THE PLANT (issue 26).

For each plant of ``bench/e2e_plants.py`` the same identification experiment and ``pidplus identify``
route as its user path, then ``pidplus design`` with the defaults and with ``--max-ms 1.6``, each
controller run on the plant's scenario (``plant_scenario``), with the Ms reached at each frozen point
of the design model (``modulus_margin`` / ``margin_schedule``).  pH also with the plant's own local
dynamics (``oracle_ph_model``, designed in Python as ``oracle_row`` does: LQ frozen at pH 7, velocity
law) and the pH demonstrator's SDP model (``ph_model.toml``).

    python bench/e2e_margin.py [--plants tank,hx,ph] [--ph-model FILE] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from e2e_plants import (
    PLANTS,
    _on_plant,
    _pidplus,
    experiment,
    first_order_sdp,
    oracle_ph_model,
    plant_scenario,
)

from pidplus.control import LQ, frozen_points, margin_schedule, modulus_margin
from pidplus.runtime import SDPPIDPlus, load_controller

#: the recorded PI tuned on the plant (docs/evaluation.md, issue 26): IAE on the plant
PI_IAE = {"tank": 431.5, "hx": 756.7, "ph": 160.6}
TARGET = 1.6


def _on_plant_ms(ctrl: Any, name: str, n: int = 5) -> list[tuple[float, float]]:
    """(y, Ms) of the controller on the PLANT's own sampled linearisation at each of its equilibria
    across the scenario's range (helper B's ``ms_on_plant``, ``plant_points``, ``range_levels``)."""
    from pidplus.evaluation._plant_margins import ms_on_plant, plant_points, range_levels

    plant = PLANTS[name]["make"]()
    pts = plant_points(plant, range_levels(PLANTS[name]["r"], n))
    return [(y, ms_on_plant(ctrl, [(u, y, lin)])) for u, y, lin in pts]


def _per_point(ctrl: Any) -> list[tuple[float, float]]:
    """(y, Ms) at each frozen point of the controller's design model."""
    pts = frozen_points(ctrl.model, ctrl.u0, ctrl.y0)
    return [(y, modulus_margin(ctrl, [(u, y)])) for u, y in pts]


def _pair(mfile: Path, folder: Path, tag: str, lo: float, hi: float, d: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for who, extra in (("default", []), ("max_ms", ["--max-ms", f"{TARGET:g}"])):
        cfile = folder / f"{tag}-{who}.toml"
        r = _pidplus("design", str(mfile), "--out", str(cfile), "--u-min", f"{lo:g}", "--u-max", f"{hi:g}",
                     *extra)
        ctrl = load_controller(cfile)
        t0 = time.perf_counter()
        out[who] = {"plant": _on_plant(ctrl, d), "ms_points": _per_point(ctrl), "kind": ctrl.schedule.kind,
                    "ms_plant": _on_plant_ms(ctrl, "ph" if tag.startswith("ph") else tag),
                    "law": ctrl.law, "stdout": r.stdout.strip().splitlines()[-1], "stderr": r.stderr.strip(),
                    "run_s": time.perf_counter() - t0}
    return out


def plant_rows(name: str, folder: Path) -> dict[str, Any]:
    """Identify as the user path does, then the two designs run on the plant."""
    cfg = PLANTS[name]
    data = experiment(name, folder)
    dt = cfg["make"]().dt
    mfile = folder / f"{name}-model.toml"
    _pidplus("identify", str(data), "--u", "u", "--y", "y", "--dt", f"{dt:g}", "--sdp", "a1=y[k-1],b1=y[k-1]",
             "--out", str(mfile))
    lo, hi = cfg["u"]
    return _pair(mfile, folder, name, lo, hi, plant_scenario(name))


def ph_oracle_rows() -> dict[str, Any]:
    """pH with the plant's own local gain and pole (``oracle_ph_model``): LQ frozen at pH 7, velocity law."""
    d = plant_scenario("ph")
    m = oracle_ph_model()
    u0, y0 = m.steady_state(y=7.0)
    pts = frozen_points(m, u0, y0)
    base = SDPPIDPlus(m, LQ(frozen={"y": 7.0}), u_min=4.0, u_max=40.0, law="velocity", u0=u0, y0=y0)
    ms = margin_schedule(m, TARGET, pts)
    spec = LQ(frozen={"y": 7.0}, R=ms.r_at(7.0), R_schedule=ms.weights(TARGET))
    c = SDPPIDPlus(m, spec, u_min=4.0, u_max=40.0, law="velocity", u0=u0, y0=y0)
    return {"default": {"plant": _on_plant(base, d), "ms_points": _per_point(base),
                        "ms_plant": _on_plant_ms(base, "ph")},
            "max_ms": {"plant": _on_plant(c, d), "ms_points": _per_point(c), "R": ms.R.tolist(),
                       "knots": ms.knots.tolist(), "ms_plant": _on_plant_ms(c, "ph")}}


def ph_oracle_sweep(targets: tuple[float, ...] = (1.6, 1.5, 1.4), n: int = 9) -> list[dict[str, Any]]:
    """The margin-scheduled design on ``oracle_ph_model`` at several targets and ``n`` equilibria.

    What the SDP-PID+ structure reaches on pH with the plant's own first-order schedule when the
    margin is judged on the plant (the rows of docs/evaluation.md, "Where issue 26 stands"): IAE on the
    plant, overshoot, and Ms on the plant's sampled linearisations across the scenario's range.
    """
    return _margin_rows(oracle_ph_model(), targets, n)


def _margin_rows(m: Any, targets: tuple[float, ...], n: int) -> list[dict[str, Any]]:
    """The margin-scheduled design on ``m`` (LQ frozen at pH 7, velocity law) at each target, on the plant."""
    d = plant_scenario("ph")
    u0, y0 = m.steady_state(y=7.0, guess=15.0)
    pts = frozen_points(m, u0, y0, n=n)
    rows = []
    for target in targets:
        ms = margin_schedule(m, target, pts)
        spec = LQ(frozen={"y": 7.0}, R=ms.r_at(7.0), R_schedule=ms.weights(target))
        c = SDPPIDPlus(m, spec, u_min=4.0, u_max=40.0, law="velocity", u0=u0, y0=y0)
        rows.append({"target": target, "plant": _on_plant(c, d), "ms_plant": _on_plant_ms(c, "ph"),
                     "ms_plant_21": max(v for _, v in _on_plant_ms(c, "ph", 21))})
    return rows


def ph_fit_sweep(folder: Path, inflations: tuple[float, ...] = (1.0, 1.4, 1.8),
                 targets: tuple[float, ...] = (1.6, 1.4), n: int = 9) -> list[dict[str, Any]]:
    """The margin-scheduled design on a smoothed fit of the identified pH model's local linearisations.

    The user path's pH record and ``identify`` route (:func:`plant_rows`), the model's local
    linearisation at 81 equilibria across its range, fitted as :func:`first_order_sdp` (pole degree 6,
    log b degree 12), its gain multiplied by each of ``inflations`` (a design that buys margin against
    the model's gain error), then :func:`_margin_rows` at each target.
    """
    from pidplus.model import SDPModel

    data = experiment("ph", folder)
    mfile = folder / "ph-model.toml"
    _pidplus("identify", str(data), "--u", "u", "--y", "y", "--dt", f"{PLANTS['ph']['make']().dt:g}",
             "--sdp", "a1=y[k-1],b1=y[k-1]", "--out", str(mfile))
    m = SDPModel.load(mfile)
    lo, hi = m.bounds["y"]
    ys, pole, b = [], [], []
    for y in np.linspace(lo, hi, 81):
        u, yy = m.steady_state(y=float(y), guess=15.0)
        lin = m.linearise(u, yy)
        ys.append(yy)
        pole.append(-lin.a[0])
        b.append(lin.b[0])
    rows = []
    for g in inflations:
        fitted = first_order_sdp(np.array(ys), np.array(pole), g * np.array(b), lo, hi, dt=m.dt)
        rows += [{"inflation": g, **row} for row in _margin_rows(fitted, targets, n)]
    return rows


def ph_model_rows(folder: Path, mfile: Path | None = None) -> dict[str, Any]:
    """pH with an SDP model file (default: the pH demonstrator's ``ph_model.toml``)."""
    from importlib.resources import files

    src = mfile or Path(str(files("pidplus.sim").joinpath("ph_model.toml")))
    return _pair(src, folder, "ph-file", 4.0, 40.0, plant_scenario("ph"))


def _print(tag: str, rows: dict[str, Any], pi: float) -> None:
    for who in ("default", "max_ms"):
        r = rows[who]
        iae = r["plant"]["iae"]
        ms = ", ".join(f"{y:.3g}:{m:.3g}" for y, m in r["ms_points"])
        mp = ", ".join(f"{y:.3g}:{m:.3g}" for y, m in r["ms_plant"])
        print(f"{tag:28s} {who:8s} IAE {iae:9.1f}  /PI {iae / pi:5.2f}  overshoot "
              f"{r['plant']['overshoot_pct']:5.1f} %  Ms(y) on the model {ms}; on the plant {mp}")


def _recorded_pi() -> Any:
    """The PI tuned on the pH plant (``PI_PLANT`` of bench/e2e_plants.py) as a baseline PID."""
    from e2e_plants import PI_PLANT

    from pidplus.evaluation.baselines import PID

    K, Ti = PI_PLANT
    return PID(kp=K, ki=K / Ti, kd=0.0, dt=PLANTS["ph"]["make"]().dt, u_min=4.0, u_max=40.0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--plants", default="tank,hx,ph")
    ap.add_argument("--ph-model", type=Path, default=None, help="also a pH SDP model file (e.g. issue-26a's)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--ph-oracle-sweep", action="store_true",
                    help="only the margin-scheduled design on the pH plant's own schedule, targets 1.6-1.4")
    ap.add_argument("--ph-fit-sweep", action="store_true",
                    help="only the margin design on a smoothed fit of the identified pH model, gain inflated")
    a = ap.parse_args()
    if a.ph_fit_sweep:
        with tempfile.TemporaryDirectory() as tmp:
            for row in ph_fit_sweep(Path(tmp)):
                print(f"gain x {row['inflation']:g}, target {row['target']:g}: "
                      f"IAE {row['plant']['iae']:.1f}, "
                      f"Ms on the plant (21 points) {row['ms_plant_21']:.3g}")
        return
    if a.ph_oracle_sweep:
        for row in ph_oracle_sweep():
            mp = ", ".join(f"{y:.3g}:{m:.3g}" for y, m in row["ms_plant"])
            print(f"target {row['target']:g}: IAE {row['plant']['iae']:.1f}, overshoot "
                  f"{row['plant']['overshoot_pct']:.1f} %, Ms on the plant {mp} (21 points: worst "
                  f"{row['ms_plant_21']:.3g})")
        return
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for name in a.plants.split(","):
            t0 = time.perf_counter()
            if name == "ph":
                out["ph-oracle"] = ph_oracle_rows()
                _print("ph (oracle_ph_model)", out["ph-oracle"], PI_IAE["ph"])
                out["ph-demo"] = ph_model_rows(folder)
                _print("ph (ph_model.toml)", out["ph-demo"], PI_IAE["ph"])
                out["ph-ident"] = plant_rows("ph", folder)
                _print("ph (identify default)", out["ph-ident"], PI_IAE["ph"])
                pi = _recorded_pi()
                print(f"{'ph PI tuned on the plant':28s} Ms(y) on the plant "
                      + ", ".join(f"{y:.3g}:{m:.3g}" for y, m in _on_plant_ms(pi, "ph")))
                if a.ph_model is not None:
                    out["ph-file"] = ph_model_rows(folder, a.ph_model)
                    _print(f"ph ({a.ph_model.name})", out["ph-file"], PI_IAE["ph"])
            else:
                out[name] = plant_rows(name, folder)
                _print(name, out[name], PI_IAE[name])
            print(f"  ({name}: {time.perf_counter() - t0:.0f} s)", flush=True)
    if a.json is not None:
        a.json.write_text(json.dumps(out, indent=1, default=str))


if __name__ == "__main__":
    main()
