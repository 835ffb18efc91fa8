"""The user path on the first-principles plants (issue 26), run on the plants themselves.

For each plant of :mod:`pidplus.sim.plants` (pH CSTR, Torricelli tank, heat exchanger; the coupled
tanks, ``tank2``, added after the path's options were chosen on the other three; and the exothermic
CSTR, ``cstr``, added after the one command ``--max-ms 1.3 --reference-tau 0`` was chosen on the four):

1. an identification experiment: multi-level steps of the input (levels and seeds not those of
   ``bench/ph_identify.py``), 0.2 % measurement noise, written to CSV;
2. ``pidplus identify data.csv --u u --y y --dt DT --search n=1:2,m=1:2,delay=1:2 --sdp
   "a*=y[k-1],b*=y[k-1]"`` (the SDP structure search; on the first three plants it writes the
   models of the issue's route ``--sdp "a1=y[k-1],b1=y[k-1]"``);
3. ``pidplus design model.toml --out c.toml --u-min LO --u-max HI`` (defaults);
4. the tuning of that controller file on the identified model (``pidplus.evaluation.tune``, the
   function behind ``pidplus tune``) to the spec "minimise IAE subject to Ms <= 1.6" with no robust
   option ("tuned": the default ``robust="auto"`` is, for a controller file, the worst of the model's
   local gains across its range, ``Spec(robust="worst", plants="range")``), and the same scored on the
   model alone ("nominal", ``robust="nominal"``: the explicit opt-in), over a scenario of setpoint
   steps inside the model's identified range;
5. each controller run ON THE PLANT across its range (setpoint steps and a disturbance step),
   against a PI tuned on the plant by the same optimiser to the same spec (``tune_pid``), its Ms
   judged on the identified model's linearisations ("pi"), and the same PI search with its Ms
   judged on the plant's own linearisations ("pi_plant", ``tune_pid(margin_on=...)``: the
   plant's equilibria at :data:`MARGIN_LEVELS` points across the scenario's range and its
   setpoints);
6. every controller's Ms ON THE PLANT (``ms_plant``: :func:`pidplus.evaluation.ms_on_plant`, the
   worst over the plant's sampled linearisations at the scenario's setpoints and 5 points across
   the range it crosses; ``ms_plant_dense``: the same over :data:`MARGIN_LEVELS` points, a check
   that nothing between the 5 points is missed).

``--design-args "--max-ms 1.6"`` passes extra options to ``pidplus design`` (the user path with
another design: the integration run of issue 26).  With ``--reference-tau`` among them, the PIs are
also run with the same model reference (``pidplus.evaluation.baselines.ReferencePID``: rows ``pi_ref``,
``pi_plant_ref``), so
the two-degree-of-freedom SDP-PID+ is compared with PIs that have it too.

    python bench/e2e_plants.py [--plants ph,tank,hx] [--json out.json] [--no-pi] [--design-args ARGS]
    python bench/e2e_plants.py --ph-demo     # the rows of the pH demonstrator's own SDP model
    python bench/e2e_plants.py --bounds      # the time-optimal bound on each plant, its premise checked
    python bench/e2e_plants.py --ph-bounds   # pH: the time-optimal bound, the plant's own schedule (issue 26)
    python bench/e2e_plants.py --ph-scheduled-pi   # the best scheduled PI+ law searched on the plant
    python bench/e2e_plants.py --reference-sweep ph --design-args "--max-ms 1.4" --taus none,0,9.3,21.6
                                             # the model reference's TAU: IAE on the plant, robust score
    python bench/e2e_plants.py --designs tank2 --design-list ";--max-ms 1.6" [--identify-args ARGS]
                               [--levels 8,5,11 --seed 7]   # one identification (of another record),
                                             # several designs run on the plant

Prints one row per controller: IAE on the plant, overshoot (% of the largest move), Ms at the frozen
points (of the design model; the PI's of the identified model or of the plant), Ms on the plant.
``tests/test_plants_e2e.py`` runs the same function (slow).
"""

from __future__ import annotations

import argparse
import copy
import json
import shlex
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from pidplus.control import LQ
from pidplus.evaluation._plant_margins import ms_on_plant, plant_points, range_levels
from pidplus.evaluation._tune import Spec, spec_metrics, tune, tune_pid
from pidplus.evaluation.baselines import ReferencePID
from pidplus.runtime import load_controller
from pidplus.sim import simulate
from pidplus.sim.plants import (
    PHCSTR,
    CoupledTanks,
    Demonstrator,
    ExothermicCSTR,
    HeatExchanger,
    TorricelliTank,
)

#: plant name -> (factory(disturbance), experiment levels, hold samples, u range, scenario levels on the
#: plant (output), disturbance (before, after), y label)
PLANTS: dict[str, dict[str, Any]] = {
    "ph": {"make": lambda d=None: PHCSTR(disturbance=d), "levels": [15.6, 12.5, 10.8, 13.5, 16.2, 17.2, 18.0,
                                                                     16.6, 14.5, 11.5, 15.6],
           "hold": 80, "u": (4.0, 40.0), "r": [7.0, 8.5, 6.0, 7.0], "dist": (0.55, 1.1)},
    "tank": {"make": lambda d=None: TorricelliTank(disturbance=d), "levels": [10.0, 6.0, 13.0, 8.0, 15.0, 4.5,
                                                                             11.5, 10.0],
             "hold": 120, "u": (0.0, 20.0), "r": [10.0, 18.0, 5.0, 10.0], "dist": (0.0, 1.5)},
    "hx": {"make": lambda d=None: HeatExchanger(disturbance=d), "levels": [0.3, 0.15, 0.5, 0.22, 0.65, 0.12,
                                                                        0.4, 0.3],
           "hold": 150, "u": (0.05, 0.8), "r": [60.0, 75.0, 48.0, 60.0], "dist": (20.0, 25.0)},
    # held back: added after the issue-26 defaults were chosen on the three above, to check them
    "tank2": {"make": lambda d=None: CoupledTanks(disturbance=d), "levels": [8.0, 5.0, 11.0, 6.5, 13.5, 4.5,
                                                                            10.0, 15.0, 8.0],
              "hold": 150, "u": (0.0, 20.0), "r": [12.0, 25.0, 8.0, 12.0], "dist": (0.0, 1.0)},
    # held back: added after the one-command options were chosen on the four above (2026-12-21,
    # levels and scenario written by analogy to tank2 before any run): the Henson-Seborg CSTR
    "cstr": {"make": lambda d=None: ExothermicCSTR(disturbance=d),
             "levels": [292.0, 286.0, 297.0, 289.0, 300.0, 283.0, 295.0, 301.0, 292.0],
             "hold": 150, "u": (280.0, 302.0), "r": [315.0, 326.0, 308.0, 315.0], "dist": (350.0, 355.0)},
}
#: the identification of the user path: the SDP structure search, every a_i and b_j on y[k-1] (on the
#: tank, the heat exchanger and pH it writes the same models as ``--sdp a1=y[k-1],b1=y[k-1]``, the
#: path's route before the coupled tanks; there that route kept a linear first-order model)
IDENTIFY = ["--search", "n=1:2,m=1:2,delay=1:2", "--sdp", "a*=y[k-1],b*=y[k-1]"]
#: the spec of the PI tuned on the plant (the plant is known exactly: nominal)
SPEC = Spec(criterion="iae", max_ms=1.6)
#: the default robust score of a controller file (``robust="auto"`` resolved): the worst over the model's
#: own local gains across its range (for a linear model: the nominal plant, the untuned margin kept)
ROBUST = Spec(criterion="iae", max_ms=1.6, robust="worst", plants="range")
#: the model trusted: the explicit opt-in of a nominal score on the identified model
NOMINAL = Spec(criterion="iae", max_ms=1.6, robust="nominal")
#: points across the scenario's range of the "Ms on the plant" column (the brief: 5), and of the
#: denser check and of the margin model of the PI tuned with its Ms judged on the plant
MS_LEVELS, MARGIN_LEVELS = 5, 21


def margin_points(name: str, n: int = MS_LEVELS) -> list[Any]:
    """The plant's linearisations at the scenario's setpoints and ``n`` points across their range."""
    return plant_points(PLANTS[name]["make"](), range_levels(PLANTS[name]["r"], n))


def _pidplus(*args: str) -> Any:
    """Run a ``pidplus`` command in this process (typer's runner); its result (stdout, stderr)."""
    from typer.testing import CliRunner

    from pidplus.cli import app

    r = CliRunner().invoke(app, list(args))
    if r.exit_code != 0:
        raise RuntimeError(f"pidplus {' '.join(args)} failed ({r.exit_code}): {r.output.strip()}")
    return r


def experiment(name: str, folder: Path, seed: int = 26, levels: list[float] | None = None) -> Path:
    """Write the identification experiment of plant ``name`` (multi-level steps) to CSV.

    ``levels`` and ``seed`` replace the plant's own (another record of the same plant: the pH path on
    records it was not chosen on, docs/evaluation.md).
    """
    import pandas as pd

    cfg = PLANTS[name]
    plant = cfg["make"]()
    u = np.concatenate([np.full(cfg["hold"], v) for v in (cfg["levels"] if levels is None else levels)])
    y = plant.simulate(u)
    y = y + np.random.default_rng(seed).normal(0.0, 0.002 * float(np.ptp(y)), y.size)
    path = folder / f"{name}.csv"
    pd.DataFrame({"u": u, "y": y}).to_csv(path, index=False)
    return path


def plant_scenario(name: str) -> Demonstrator:
    """The plant's test scenario: setpoint steps across its range, then a disturbance step."""
    cfg = PLANTS[name]
    levels = cfg["r"]
    seg = 150 if name != "ph" else 120
    T = seg * len(levels)
    r = np.concatenate([np.full(seg, v) for v in levels])
    r[:10] = levels[0]
    dist = np.full(T, cfg["dist"][0])
    dist[T - seg // 2:] = cfg["dist"][1]
    plant = cfg["make"](dist)
    y0 = levels[0]
    from pidplus.model import steady_state_u

    u0 = steady_state_u(plant, y0, guess=0.5 * (cfg["u"][0] + cfg["u"][1]))
    zeros = np.zeros(T)
    return Demonstrator(name=f"{name} plant", plant=plant, model=plant, design=LQ(), u_min=cfg["u"][0],
                        u_max=cfg["u"][1], y_label="y", u_label="u", r=r, y0=y0, u0=u0, d_out=zeros,
                        d_in=zeros, noise_std=0.0)


def model_scenario(model: Any, u_lim: tuple[float, float]) -> dict[str, Any]:
    """Setpoint steps inside the identified range: middle -> upper quarter -> lower quarter -> middle."""
    lo, hi = model.bounds["y"]
    mid, q = 0.5 * (lo + hi), 0.25 * (hi - lo)
    levels = [mid, mid + q, mid - q, mid]
    seg = 120
    r = np.concatenate([np.full(seg, v) for v in levels])
    r[:10] = mid
    u0, y0 = model.steady_state(y=mid)
    return {"r": r, "y0": y0, "u0": u0, "noise_std": 0.0, "u_min": u_lim[0], "u_max": u_lim[1]}


def _on_plant(ctrl: Any, d: Demonstrator) -> dict[str, float]:
    ctrl.reset(u0=d.u0, y0=d.y0) if hasattr(ctrl, "schedule") else ctrl.reset()
    res = simulate(d.plant, ctrl, d.r, y0=d.y0, u0=d.u0)
    m = spec_metrics(res.t, res.r, res.y, res.u, u_limits=(d.u_min, d.u_max))
    return {k: float(v[0]) for k, v in m.items()}


def user_path(name: str, folder: Path, *, pi: bool = True, design_args: str = "") -> dict[str, Any]:
    """Run steps 1-6 for plant ``name``; return the figures (see the module docstring)."""
    cfg = PLANTS[name]
    t0 = time.perf_counter()
    data = experiment(name, folder)
    dt = cfg["make"]().dt
    mfile, cfile = folder / f"{name}-model.toml", folder / f"{name}-c.toml"
    _pidplus("identify", str(data), "--u", "u", "--y", "y", "--dt", f"{dt:g}", *IDENTIFY, "--out", str(mfile))
    lo, hi = cfg["u"]
    des = _pidplus("design", str(mfile), "--out", str(cfile), "--u-min", f"{lo:g}", "--u-max", f"{hi:g}",
                   *shlex.split(design_args))
    ctrl = load_controller(cfile)
    from pidplus.control import identified_model

    ident = identified_model(ctrl.model)
    scen = model_scenario(ident, (lo, hi))
    tuned, tres = tune(str(cfile), SPEC, scenario=scen, raise_infeasible=False)  # defaults: robust="auto"
    nominal, nres = tune(str(cfile), NOMINAL, scenario=scen, raise_infeasible=False)
    d = plant_scenario(name)
    out: dict[str, Any] = {"plant": name, "design_note": des.stderr.strip(), "law": ctrl.law,
                           "identified": "linear" if ident.is_linear else "SDP",
                           "design": _on_plant(ctrl, d), "tuned": _on_plant(tuned, d),
                           "tuned_ms": tres.figures.get("ms"), "tuned_feasible": tres.feasible,
                           "tuned_draws": int(tres.figures.get("n_draws", 0)), "tuned_spec": tres.spec,
                           "tuned_kept_untuned": tres.kept_untuned, "tuned_notes": tres.notes,
                           "nominal": _on_plant(nominal, d), "nominal_ms": nres.figures.get("ms")}
    from pidplus.control import frozen_points, modulus_margin

    out["design_ms"] = modulus_margin(ctrl, frozen_points(ctrl.model, ctrl.u0, ctrl.y0))
    pts, dense = margin_points(name), margin_points(name, MARGIN_LEVELS)
    ctrls = {"design": ctrl, "tuned": tuned, "nominal": nominal}
    if pi:
        dp = Demonstrator(**{**d.__dict__, "model": ident})  # Ms of the PI from the identified model
        pic, pres = tune_pid(dp, SPEC, structure="pi", raise_infeasible=False)
        out["pi"] = _on_plant(pic, d)
        out["pi_ms"] = pres.figures.get("ms")
        out["pi_params"] = pres.params
        # the same search, its Ms judged on the plant's own linearisations (the dense grid)
        pp, ppres = tune_pid(dp, SPEC, structure="pi", raise_infeasible=False, margin_on=dense)
        out["pi_plant"] = _on_plant(pp, d)
        out["pi_plant_ms"] = ppres.figures.get("ms")
        out["pi_plant_params"] = ppres.params
        out["pi_plant_feasible"] = ppres.feasible
        ctrls.update(pi=pic, pi_plant=pp)
        if ctrl.reference_tau is not None:  # the same PIs given the controller's model reference
            for who, c in (("pi", pic), ("pi_plant", pp)):
                rc = ReferencePID(copy.deepcopy(c), ident, ctrl.reference_tau, u0=d.u0, y0=d.y0)
                out[f"{who}_ref"] = _on_plant(rc, d)
    for who, c in ctrls.items():
        out[f"{who}_ms_plant"] = ms_on_plant(c, pts)
        out[f"{who}_ms_plant_dense"] = ms_on_plant(c, dense)
    out["ms_plant_levels"] = [float(p[1]) for p in pts]
    out["_controllers"] = ctrls  # for the tests' recomputation (not written to --json)
    out["design_args"] = design_args
    out["elapsed_s"] = time.perf_counter() - t0
    return out


def ph_demonstrator_model(folder: Path) -> dict[str, Any]:
    """The pH rows of the pH demonstrator's SDP model (``ph_model.toml``): design, tune, run on the plant."""
    from importlib.resources import files

    from pidplus.control import identified_model

    src = Path(str(files("pidplus.sim").joinpath("ph_model.toml")))
    cfile = folder / "ph-demo-c.toml"
    _pidplus("design", str(src), "--out", str(cfile), "--u-min", "4", "--u-max", "40")
    ctrl = load_controller(cfile)
    scen = model_scenario(identified_model(ctrl.model), (4.0, 40.0))
    d = plant_scenario("ph")
    out: dict[str, Any] = {"design": _on_plant(ctrl, d)}
    for who, spec in (("nominal", NOMINAL), ("tuned", SPEC)):
        t, res = tune(str(cfile), spec, scenario=scen, raise_infeasible=False)
        out[who], out[f"{who}_ms"] = _on_plant(t, d), res.figures.get("ms")
        out[f"{who}_notes"] = res.notes
    return out


def time_optimal_bound(name: str = "ph") -> dict[str, float]:
    """A lower bound on the IAE of any time-invariant controller on the plant scenario (issue 26).

    At each setpoint move the loop of a time-invariant controller with integral action that has
    settled is at the steady state of the old setpoint; from there no admissible input brings the
    output to the new setpoint faster than the input held at the actuator limit that pushes towards
    it (the plant is monotone in its input: checked by :func:`monotone_check`).  The bound counts
    |r - y| of that trajectory until it reaches the setpoint (zero after), and likewise from the
    disturbance step (whose first sample no controller can act on).  Returns the bound per move and
    its total.
    """
    d = plant_scenario(name)
    p, r, dt = d.plant, d.r, d.dt
    T = r.size
    kd = p.disturbance_start
    moves = [k for k in range(1, T) if r[k] != r[k - 1]]
    out: dict[str, float] = {}

    def run(x: Any, target: float, k0: int, k1: int) -> float:
        best = float("inf")
        for ue in (d.u_min, d.u_max):
            xx, iae = x.copy(), 0.0
            y = float(p.measure(xx))
            side = np.sign(target - y)
            for k in range(k0, k1):
                if np.sign(target - y) != side:
                    break
                iae += abs(target - y) * dt
                xx = p.step_state(xx, ue, p.d_at(k + 1))
                y = float(p.measure(xx))
            best = min(best, iae)
        return best

    for i, k0 in enumerate(moves):
        k1 = min(moves[i + 1] if i + 1 < len(moves) else T, kd if kd is not None else T)
        u_old = p.steady_input(r[k0 - 1], p.d_at(k0 - 1))
        out[f"move {r[k0 - 1]:g} -> {r[k0]:g}"] = run(p.steady_state(u_old, p.d_at(k0 - 1)), r[k0], k0, k1)
    if kd is not None:
        u_ss = p.steady_input(r[kd - 1], p.d_at(kd - 1))
        x = p.step_state(p.steady_state(u_ss, p.d_at(kd - 1)), u_ss, p.d_at(kd))
        out["disturbance"] = run(x, r[kd], kd, T)
    out["total"] = float(sum(out.values()))
    return out


def monotone_check(name: str = "ph", n: int = 200, horizon: int = 12, seed: int = 0) -> float:
    """Largest amount by which a random admissible input beats the limit input (<= 0: the bound holds).

    From the steady state at each level of the scenario, ``n`` random input sequences in the
    actuator range are run for ``horizon`` samples; at every sample the output must lie between the
    outputs under the two limit inputs held (the comparison principle the bound of
    :func:`time_optimal_bound` rests on; either sign of the plant's gain: the heat exchanger's
    temperature falls as its input, the flow, rises).
    """
    d = plant_scenario(name)
    p = d.plant
    rng = np.random.default_rng(seed)
    worst = -float("inf")
    for level in np.unique(d.r):
        x0 = p.steady_state(p.steady_input(level, p.d_at(0)), p.d_at(0))
        ext = {}
        for ue in (d.u_min, d.u_max):
            xx, ys = x0.copy(), []
            for _ in range(horizon):
                xx = p.step_state(xx, ue, p.d_at(0))
                ys.append(float(p.measure(xx)))
            ext[ue] = np.array(ys)
        U = rng.uniform(d.u_min, d.u_max, (horizon, n))
        X = np.repeat(np.asarray(x0, float)[:, None], n, axis=1)
        for k in range(horizon):
            X = p.step_state(X, U[k], p.d_at(0))
            y = np.asarray(p.measure(X), float)
            e0, e1 = ext[d.u_min][k], ext[d.u_max][k]
            hi, lo = np.maximum(e0, e1), np.minimum(e0, e1)
            worst = max(worst, float(np.max(y - hi)), float(np.max(lo - y)))
    return worst


def oracle_ph_model(lo: float = 5.0, hi: float = 10.0) -> Any:
    """The pH plant's own first-order schedule: b1(pH) = K(pH) (1 - p(pH)), a1 = -p(pH).

    K is the slope of the plant's static titration curve at each equilibrium, p = exp(-dt q / (A h))
    its residence-time pole there (both from the first-principles plant, not identified); fitted by
    Chebyshev least squares in pH (log K).  The best schedule a first-order SDP model can give.
    """
    p = PHCSTR()
    us = np.linspace(4.0, 40.0, 2001)
    ys = np.array([float(p.steady_output(u)) for u in us])
    K = np.gradient(ys, us)
    sel = (ys >= lo) & (ys <= hi)
    yy, kk, uu = ys[sel], K[sel], us[sel]
    P = p.p
    qt = P["q1"] + P["q2"] + uu
    h = (qt / p.Cv) ** (1.0 / P["n"]) - P["z"]
    pole = np.exp(-p.dt * qt / (P["A"] * h))
    return first_order_sdp(yy, pole, kk * (1 - pole), lo, hi, dt=p.dt,
                           name="the pH plant's own local gain and residence time")


def first_order_sdp(ys: np.ndarray, pole: np.ndarray, b: np.ndarray, lo: float, hi: float, *, dt: float,
                    deg_pole: int = 6, deg_b: int = 12, name: str = "") -> Any:
    """A first-order SDP model with a1(y) = -pole(y), b1(y) = b(y) > 0 given at the levels ``ys``.

    Chebyshev least squares in y on [lo, hi] (the pole with degree ``deg_pole``, log b with
    ``deg_b``), clipped to the range: the form of :func:`oracle_ph_model`, also used to schedule a
    smoothed fit of an identified model's local linearisations (``bench/e2e_margin.py``).
    """
    from pidplus.model import SDPModel

    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    t = (np.asarray(ys, float) - mid) / half
    cheb = np.polynomial.chebyshev
    cb = cheb.Chebyshev.fit(t, np.log(b), deg_b, domain=[-1, 1])
    cp = cheb.Chebyshev.fit(t, pole, deg_pole, domain=[-1, 1])
    var = f"((y[k-1] - {mid!r})/{half!r})"

    def text(c: Any) -> str:
        return " + ".join(f"({float(v)!r})*{var}**{i}" for i, v in enumerate(cheb.cheb2poly(c.coef)))

    return SDPModel(a=[f"-({text(cp)})"], b=[f"exp({text(cb)})"], dt=dt, bounds={"y": (lo, hi)}, clip=True,
                    name=name)


def oracle_row(max_iter: int = 30) -> dict[str, Any]:
    """The scheduled SDP-PID+ on :func:`oracle_ph_model`, tuned ON THE PLANT (IAE, no margin)."""
    import dataclasses

    d = plant_scenario("ph")
    m = oracle_ph_model()
    dd = dataclasses.replace(d, model=m, design=LQ(frozen={"y": 7.0}), controller_options={"law": "velocity"})
    ctrl, res = tune(dd, Spec(criterion="iae"), raise_infeasible=False, max_iter=max_iter)
    return {"tuned": _on_plant(ctrl, d), "ms": res.figures.get("ms"), "params": res.params,
            "form": ctrl.form, "untuned": res.untuned}


#: the recorded PI tuned on the plant (``tune_pid``, docs/evaluation.md): K, Ti (s)
PI_PLANT = (4.060766658729409, 31.937193406158926)
#: the knots (pH) of the scheduled PI of :func:`scheduled_pi_search`: the scenario's setpoints and the
#: steep part of the titration curve between them
PI_KNOTS = (6.0, 7.0, 7.5, 8.0, 8.5)


class ScheduledPI:
    """A PI in velocity form whose K and Ti are piecewise linear in the measurement, one set per run.

    ``u_k = sat(u_(k-1) + K(y_k) (e_k - e_(k-1)) + K(y_k) dt / Ti(y_k) e_k)`` with ``K``, ``Ti``
    interpolated linearly between ``knots`` (held outside).  This is the law of every SDP-PID+ of a
    first-order model in the PI+ form with the velocity law (state ``[y_k, z_k]``, ``u = -k(y) x``
    in increments; the unity structure puts the proportional term on e): the SDP gains k(y) of any
    design route, LQ or poles, frozen or scheduled, are one such pair of functions of y.  ``K``,
    ``Ti``: arrays (n_runs, n_knots).
    """

    def __init__(self, K: np.ndarray, Ti: np.ndarray, dt: float, u_lim: tuple[float, float],
                 u0: float, knots: tuple[float, ...] = PI_KNOTS) -> None:
        self.K, self.Ti = np.atleast_2d(K), np.atleast_2d(Ti)
        self.dt, self.lo, self.hi, self.u0 = float(dt), *map(float, u_lim), float(u0)
        self.knots = np.asarray(knots, float)
        self.reset()

    def reset(self) -> None:
        n = self.K.shape[0]
        self.u, self.e = np.full(n, self.u0), np.zeros(n)

    def _at(self, table: np.ndarray, y: np.ndarray) -> np.ndarray:
        kn = self.knots
        yy = np.clip(y, kn[0], kn[-1])
        i = np.clip(np.searchsorted(kn, yy) - 1, 0, kn.size - 2)
        w = (yy - kn[i]) / (kn[i + 1] - kn[i])
        rows = np.arange(table.shape[0])
        return (1.0 - w) * table[rows, i] + w * table[rows, i + 1]

    def step(self, r: Any, y: Any) -> np.ndarray:
        y = np.broadcast_to(np.asarray(y, float), self.u.shape)
        e = np.asarray(r, float) - y
        K, Ti = self._at(self.K, y), self._at(self.Ti, y)
        self.u = np.clip(self.u + K * (e - self.e) + K * self.dt / Ti * e, self.lo, self.hi)
        self.e = e
        return self.u.copy()


def scheduled_pi_iae(K: np.ndarray, Ti: np.ndarray, name: str = "ph",
                     knots: tuple[float, ...] = PI_KNOTS) -> np.ndarray:
    """IAE on the plant scenario of the :class:`ScheduledPI` of every row of ``K``, ``Ti``."""
    from pidplus.sim import simulate_batch

    d = plant_scenario(name)
    c = ScheduledPI(K, Ti, d.dt, (d.u_min, d.u_max), d.u0, knots)
    with np.errstate(all="ignore"):
        res = simulate_batch(d.plant, c, d.r, c.K.shape[0], y0=d.y0, u0=d.u0)
    m = spec_metrics(res.t, res.r, res.y, res.u, u_limits=(d.u_min, d.u_max))
    return np.where(m["diverged"] > 0, np.inf, m["iae"])


def scheduled_pi_search(max_iter: int = 60, popsize: int = 16, seed: int = 0,
                        sigma0: float = 0.5, start: dict[str, Any] | None = None,
                        knots: tuple[float, ...] = PI_KNOTS) -> dict[str, Any]:
    """The best scheduled PI (:class:`ScheduledPI`, gains at :data:`PI_KNOTS`) found ON THE PLANT.

    CMA-ES (:mod:`cma`) over log K and log Ti at each knot (10 parameters), IAE on the pH plant
    scenario, no margin, started from the recorded plant-tuned PI at every knot (so it can only
    improve on the PI) with a wide step (``sigma0`` in log10 units, the gains may move 3x either
    way in the first generations), or from ``start`` (a result of this function: a continuation).
    An upper estimate of what any SDP-PID+ route of a first-order
    model in the PI+ form could reach on this scenario with a schedule of this shape.
    """
    import cma

    k = len(knots)
    x0 = np.r_[np.full(k, np.log10(PI_PLANT[0])), np.full(k, np.log10(PI_PLANT[1]))]
    if start is not None:  # a schedule on other knots: interpolated onto these (log gains)
        kn0 = start.get("knots", PI_KNOTS)
        x0 = np.r_[np.interp(knots, kn0, np.log10(start["K"])), np.interp(knots, kn0, np.log10(start["Ti"]))]
    es = cma.CMAEvolutionStrategy(x0, sigma0, {"popsize": popsize, "seed": seed + 1, "maxiter": max_iter,
                                               "verbose": -9, "bounds": [-2.0, 4.0]})
    best = (float(scheduled_pi_iae(10 ** x0[None, :k], 10 ** x0[None, k:], knots=knots)[0]), x0)
    start = best[0]
    while not es.stop():
        X = np.array(es.ask())
        f = scheduled_pi_iae(10 ** X[:, :k], 10 ** X[:, k:], knots=knots)
        es.tell(list(X), [float(v) if np.isfinite(v) else 1e9 for v in f])
        i = int(np.argmin(f))
        if f[i] < best[0]:
            best = (float(f[i]), X[i].copy())
    iae, x = best
    return {"iae": iae, "start_iae": start, "K": (10 ** x[:k]).tolist(), "Ti": (10 ** x[k:]).tolist(),
            "knots": list(knots), "n_generations": int(es.countiter), "n_evals": int(es.countevals)}


def reference_sweep(name: str, folder: Path, design_args: str, taus: list[float | None], *,
                    route: str = "sdp") -> dict[str, Any]:
    """The model reference's TAU on plant ``name``: IAE on the plant and the model's robust score (issue 26).

    Steps 1-3 of :func:`user_path` (``route="linear"``: ``identify --search n=1:1,m=1:1,delay=1:1``
    instead of the SDP route), then for each TAU (``None``: without the reference) the designed
    controller with that ``reference_tau``: its IAE on the plant scenario, its Ms on the plant, and
    the worst IAE over the identified model at its own local gains across its range on
    :func:`model_scenario` (``tune``'s robust set of a controller file: the rule of choosing TAU by
    it was tried and dropped, docs/evaluation.md).  Also the relative gains of that set on the model
    scenario and on the controller file's automatic scenario (another operating point).
    """
    from pidplus.control import identified_model
    from pidplus.evaluation._comparison import apply_scenario, controller_scenario, identified_plant
    from pidplus.evaluation._tune import _Evaluator, _Space, resolve_robust
    from pidplus.runtime._file import controller_from_dict, controller_to_dict

    cfg = PLANTS[name]
    data = experiment(name, folder)
    dt = cfg["make"]().dt
    mfile, cfile = folder / f"{name}-model.toml", folder / f"{name}-c.toml"
    how = IDENTIFY if route == "sdp" else ["--search", "n=1:1,m=1:1,delay=1:1"]
    _pidplus("identify", str(data), "--u", "u", "--y", "y", "--dt", f"{dt:g}", *how, "--out", str(mfile))
    lo, hi = cfg["u"]
    _pidplus("design", str(mfile), "--out", str(cfile), "--u-min", f"{lo:g}", "--u-max", f"{hi:g}",
             *shlex.split(design_args))
    base = load_controller(cfile)
    d = plant_scenario(name)
    dense = margin_points(name, MARGIN_LEVELS)
    ident = identified_model(base.model)
    dm = apply_scenario(identified_plant(controller_scenario(base)), model_scenario(ident, (lo, hi)))
    spec = resolve_robust(Spec(criterion="iae"), dm)
    out: dict[str, Any] = {"plant": name, "route": route, "design_args": design_args, "rows": []}
    for tau in taus:
        dd = controller_to_dict(base)
        dd["controller"].pop("reference_tau", None)
        if tau is not None:
            dd["controller"]["reference_tau"] = tau
        c = controller_from_dict(dd)
        space = _Space("one", ["x"], np.zeros(1), np.ones(1), np.zeros(1), lambda x, c=c: copy.deepcopy(c),
                       lambda x: {})
        ev = _Evaluator(dm, spec, space, 0, False)
        robust = float(ev.simulate(np.zeros((1, 1)))[0]["iae"][0])
        out["rows"].append({"tau": tau, "plant_iae": _on_plant(c, d)["iae"], "robust_model_iae": robust,
                            "ms_plant_dense": ms_on_plant(c, dense)})
        out["gains_model_scenario"] = [float(g) for g in ev.draws]
    auto = identified_plant(controller_scenario(base))
    ev_auto = _Evaluator(auto, resolve_robust(Spec(criterion="iae"), auto), space, 0, False)
    out["gains_auto_scenario"] = [float(g) for g in ev_auto.draws]
    return out


def design_variants(name: str, folder: Path, designs: list[str], identify_args: list[str] | None = None,
                    *, levels: list[float] | None = None, seed: int = 26) -> dict[str, Any]:
    """Identify plant ``name``'s experiment once, then run each ``pidplus design`` option set on the plant.

    ``identify_args`` (default :data:`IDENTIFY`) replace the user path's identification options, e.g.
    the fixed first-order route ``--sdp "a1=y[k-1],b1=y[k-1]"`` the path had before the structure
    search; ``levels`` and ``seed`` another experiment (:func:`experiment`).  Each row: IAE and
    overshoot on the plant scenario, Ms on the plant (dense grid), the Ms line and notes of ``design``
    (docs/evaluation.md, "A plant held back").
    """
    cfg = PLANTS[name]
    data = experiment(name, folder, seed, levels)
    dt = cfg["make"]().dt
    mfile, cfile = folder / f"{name}-model.toml", folder / f"{name}-c.toml"
    how = IDENTIFY if identify_args is None else identify_args
    ident = _pidplus("identify", str(data), "--u", "u", "--y", "y", "--dt", f"{dt:g}", *how,
                     "--out", str(mfile))
    lo, hi = cfg["u"]
    d, dense = plant_scenario(name), margin_points(name, MARGIN_LEVELS)
    rows = []
    for args in designs:
        des = _pidplus("design", str(mfile), "--out", str(cfile), "--u-min", f"{lo:g}", "--u-max", f"{hi:g}",
                       *shlex.split(args))
        c = load_controller(cfile)
        f = _on_plant(c, d)
        lines = [ln for ln in (des.stdout + "\n" + des.stderr).splitlines()
                 if ln.startswith("Ms at the frozen points") or "binds at none" in ln or "barely acts" in ln]
        rows.append({"design_args": args, "iae": f["iae"], "overshoot_pct": f["overshoot_pct"],
                     "ms_plant_dense": ms_on_plant(c, dense), "margin_lines": lines})
    chose = [ln for ln in ident.stderr.splitlines() if ln.startswith("chose")]
    return {"plant": name, "identify_args": how, "chose": chose[0] if chose else "", "rows": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plants", default="ph,tank,hx")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--no-pi", action="store_true", help="skip the PI tuned on the plant (the slow part)")
    ap.add_argument("--design-args", default="",
                    help='extra options of `pidplus design`, e.g. "--max-ms 1.6"')
    ap.add_argument("--ph-demo", action="store_true", help="only the rows of the pH demonstrator's model")
    ap.add_argument("--ph-bounds", action="store_true",
                    help="only the pH bounds: time-optimal IAE; the plant's own schedule tuned on it")
    ap.add_argument("--bounds", action="store_true",
                    help="only the time-optimal bound and its monotonicity check on each of --plants")
    ap.add_argument("--ph-scheduled-pi", action="store_true",
                    help="only the best scheduled PI (the PI+ law of a first-order SDP-PID+) on the plant")
    ap.add_argument("--reference-sweep", metavar="PLANT",
                    help="only the model reference's TAU on PLANT (with --design-args, --taus, --route)")
    ap.add_argument("--taus", default="none,0,5,10,20", help="reference time constants, s (none: without)")
    ap.add_argument("--route", default="sdp", choices=("sdp", "linear"), help="--reference-sweep: the model")
    ap.add_argument("--designs", metavar="PLANT",
                    help="only: identify PLANT once, run each of --design-list on the plant")
    ap.add_argument("--design-list", default=";--max-ms 1.6",
                    help='--designs: option sets of `pidplus design`, ";"-separated ("" = the defaults)')
    ap.add_argument("--identify-args", help="--designs: identification options instead of the user path's")
    ap.add_argument("--levels", help="--designs: the experiment's input levels, comma-separated (a record "
                    "other than the plant's own)")
    ap.add_argument("--trust", type=float, help="the reference's TRUST (Eq. R5: the data's input range "
                    "widened by TRUST x its span; negative: the actuator limits, as before R5)")
    ap.add_argument("--seed", type=int, default=26, help="--designs: the experiment's noise seed")
    args = ap.parse_args()
    if args.trust is not None:  # the model reference's trusted input range (Eq. R5), for a sweep
        import pidplus.runtime._reference as reference

        reference.TRUST = None if args.trust < 0 else args.trust
    if args.designs:
        with tempfile.TemporaryDirectory() as tmp:
            try:
                res = design_variants(args.designs, Path(tmp), args.design_list.split(";"),
                                      None if args.identify_args is None else shlex.split(args.identify_args),
                                      levels=None if args.levels is None else
                                      [float(v) for v in args.levels.split(",")], seed=args.seed)
            except RuntimeError as exc:  # a command refused the record: its one line
                raise SystemExit(str(exc)) from None
        print(f"{res['plant']}: identify {' '.join(res['identify_args'])}: {res['chose']}")
        for row in res["rows"]:
            print(f"  design [{row['design_args']}]: IAE on the plant {row['iae']:.5g}, overshoot "
                  f"{row['overshoot_pct']:.3g} %, Ms on the plant {row['ms_plant_dense']:.3g}")
            for ln in row["margin_lines"]:
                print("    " + ln)
        return
    if args.reference_sweep:
        taus = [None if t == "none" else float(t) for t in args.taus.split(",")]
        with tempfile.TemporaryDirectory() as tmp:
            res = reference_sweep(args.reference_sweep, Path(tmp), args.design_args, taus, route=args.route)
        print(f"{res['plant']} ({res['route']} model), design {res['design_args']}:")
        for row in res["rows"]:
            print(f"  tau {row['tau']}: IAE on the plant {row['plant_iae']:.4g}, Ms on the plant "
                  f"{row['ms_plant_dense']:.3g}, worst IAE over the model's range gains "
                  f"{row['robust_model_iae']:.5g}")
        for which in ("model", "auto"):
            print(f"  range gains, {which} scenario:", np.round(res[f"gains_{which}_scenario"], 2).tolist())
        return
    if args.ph_scheduled_pi:
        t0 = time.perf_counter()
        row = scheduled_pi_search()
        print("scheduled PI searched on the plant:", row, f"{time.perf_counter() - t0:.0f} s")
        return
    if args.bounds:
        for name in args.plants.split(","):
            print(f"{name}: time-optimal lower bound {time_optimal_bound(name)}, monotone check (<= 0 holds) "
                  f"{monotone_check(name):.3g}")
        return
    if args.ph_bounds:
        print("time-optimal lower bound (any time-invariant controller):", time_optimal_bound("ph"))
        print("monotone check (<= 0 holds):", monotone_check("ph"))
        row = oracle_row()
        print(f"oracle schedule tuned on the plant: IAE {row['tuned']['iae']:.4g}, overshoot "
              f"{row['tuned']['overshoot_pct']:.3g} %, Ms {row['ms']}, form {row['form']}, {row['params']}")
        return
    rows = []
    if args.ph_demo:
        with tempfile.TemporaryDirectory() as tmp:
            res = ph_demonstrator_model(Path(tmp))
        for who in ("design", "nominal", "tuned"):
            f = res[who]
            print(f"ph-demo {who:7s} IAE {f['iae']:10.4g}  overshoot {f['overshoot_pct']:6.2f} %  "
                  f"Ms {res.get(f'{who}_ms')}")
        print("notes of the default tune:", res["tuned_notes"])
        return
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.plants.split(","):
            res = user_path(name, Path(tmp), pi=not args.no_pi, design_args=args.design_args)
            rows.append(res)
            pi = res.get("pi", {})
            print(f"{name}: identified {res['identified']} model, design law {res['law']}"
                  + (f", design {args.design_args}" if args.design_args else ""))
            for who in ("design", "nominal", "tuned", "pi", "pi_plant"):
                f = res.get(who)
                if f is None:
                    continue
                ms = res.get(f"{who}_ms")
                ratio = f["iae"] / pi["iae"] if pi else float("nan")
                print(f"{name:5s} {who:8s} IAE {f['iae']:10.4g} ({ratio:5.2f}x PI)  overshoot "
                      f"{f['overshoot_pct']:6.2f} %  Ms {ms if ms is None else f'{ms:.3g}'}  Ms on the plant "
                      f"{res[f'{who}_ms_plant']:.3g} (dense {res[f'{who}_ms_plant_dense']:.3g})")
            for who in ("pi_ref", "pi_plant_ref"):  # the PIs given the same model reference (no Ms change)
                f = res.get(who)
                if f is not None:
                    print(f"{name:5s} {who:12s} IAE {f['iae']:10.4g} ({f['iae'] / pi['iae']:5.2f}x PI)  "
                          f"overshoot {f['overshoot_pct']:6.2f} %  (the feedback of {who[:-4]})")
            print(f"{name}: {res['elapsed_s']:.0f} s; {res['design_note'][:200]}")
            print(f"{name}: default tune scored {res['tuned_spec'].robust} over {res['tuned_spec'].plants}, "
                  f"kept untuned {res['tuned_kept_untuned']}; notes: {res['tuned_notes']}")
    if args.json:
        rows = [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]
        args.json.write_text(json.dumps(rows, indent=1, default=str))


if __name__ == "__main__":
    main()
