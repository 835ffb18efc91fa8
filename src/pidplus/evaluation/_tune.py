"""Design to a specification: search LQ weights, closed-loop poles or PID gains by simulation.

The paper chooses Q and R "by trial and error".  :func:`tune` replaces the trial and error by a
search: a population of candidate designs (log-scaled diagonal or CAPTAIN-grouped LQ weights, or a
real-pole radius and spread) is simulated *at once* on the nonlinear SDP plant over the user's
scenario (one batch simulation per generation, :func:`pidplus.sim.simulate_batch`), every candidate is
scored by a closed-loop criterion (IAE by default; ISE, ITAE or IAE + w TV(u)) and checked against a
specification (:class:`Spec`: overshoot, settling time, band after the rise, TV(u), input rate, time
at the actuator limits, optionally the worst or p95 case over actuator-gain draws), and CMA-ES
(:mod:`cma`) or scipy's differential evolution moves the population.  :func:`tune_pid` searches a
discrete PID or PI (K, Ti, Td, derivative filter) with the same optimiser, specification, plant and
scenario: the fair baseline.  :func:`compare_designs` tunes SDP-PID+, the linear PID+ (gains frozen
at one point), the optimised PID and PI, and runs the rule-tuned PIDs, all scored on one table.

Constraint handling (why it is written here): both optimisers only compare candidates, so a
candidate that violates the specification is ranked after every feasible one, by its total
normalised violation (Deb's feasibility rule); no penalty weight has to be tuned.

The measurement noise is one sequence shared by every candidate (common random numbers), the one
:func:`pidplus.sim.simulate` draws for ``seed``: the returned design re-simulated with ``simulate``
reproduces the figures it was selected on.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, model_validator

from pidplus.control._local import identified_model
from pidplus.control._margins import frozen_points, loop_tf, modulus_margin, sensitivity_peak, stable_tf
from pidplus.control._nmss import state_names
from pidplus.control._specs import LQ, Poles
from pidplus.errors import DesignError
from pidplus.evaluation._report import json_clean
from pidplus.evaluation.baselines._pid import PID
from pidplus.runtime._controller import ScalarRuns, SDPPIDPlus
from pidplus.sim._simulation import _first_change, setpoint_changes, simulate, simulate_batch
from pidplus.sim.plants import Demonstrator

__all__ = [
    "CRITERIA",
    "SEARCHES",
    "DesignComparison",
    "DesignResult",
    "InfeasibleSpecError",
    "Spec",
    "compare_designs",
    "resolve_robust",
    "spec_metrics",
    "tune",
    "tune_pid",
]

#: closed-loop criteria a :class:`Spec` may minimise
CRITERIA = ("iae", "ise", "itae", "iae+tv")
#: what :func:`tune` searches
SEARCHES = ("lq", "lq-grouped", "poles")
_BIG = 1e12  # violation of a diverged or undesignable candidate


# ---------------------------------------------------------------------------------------------
# the specification
# ---------------------------------------------------------------------------------------------
class Spec(BaseModel):
    """What a tuned loop must achieve and what it minimises (from TOML or keyword arguments).

    Every limit is optional (``None`` = not constrained).  The figures are those of
    :func:`spec_metrics` over the scenario; a setpoint ramp counts as one move.

    Parameters
    ----------
    criterion : {"iae", "ise", "itae", "iae+tv"}
        Minimised: IAE = sum |e| dt (default), ISE, ITAE (time since the last setpoint move or
        load change times |e|), or IAE + ``tv_weight`` TV(u).
    tv_weight : float
        Weight of TV(u) in ``"iae+tv"`` (units of IAE per unit of input movement).
    max_overshoot_pct : float, optional
        Largest excursion past a new setpoint, in % of the move.
    max_settling_time : float, optional
        Seconds from the end of each move until |e| stays within ``settle`` x |move|.
    min_band_after_rise_pct : float, optional
        % of the samples inside the +/-``band`` |r| band after the first entry into it following
        each move (the rise excluded), up to the next move or the load change.
    max_tv_u, max_du : float, optional
        Total variation of u, largest |u_k - u_(k-1)|.
    max_saturated_pct : float, optional
        % of the time at an actuator limit.
    max_ms : float, optional
        Largest modulus margin Ms = max |1/(1 + L)| of the loop at the frozen points (the design's
        operating point and 5 equilibria across the model's range; :func:`pidplus.control.modulus_margin`),
        e.g. 1.6 (Grimholt & Skogestad's robust PI/PID trade-off).  The figure ``ms`` is computed
        and reported for every search; ``max_ms`` constrains it.
    robust : {"auto", "nominal", "worst", "p95"}
        Score the nominal plant, or the worst / 95th-percentile value (of the criterion and of
        every constrained figure) over ``n_draws`` plants whose actuator gain is drawn uniformly in
        ``gain_range`` (the endpoints and 1 always included).  ``"auto"`` (default,
        :func:`resolve_robust`): ``"worst"`` over the model's range (``plants="range"``) when the
        scenario's plant is the design model itself (a model or controller file: the model's word
        is all there is, issue 26), ``"nominal"`` when the scenario has a plant of its own (a
        demonstrator).  ``"nominal"`` given explicitly trusts the model; the result says what that
        risks.
    plants : {"gain", "range"}
        The plant set of a robust score: actuator gains drawn in ``gain_range`` (default), or the
        model's own local gains across its identified range (the static gains of the local
        linearisations at the frozen points of ``max_ms``, relative to the operating point's),
        applied as actuator gains to the scenario's plant: a design tuned at one operating point
        then holds where the model says the process gain is different.
    """

    model_config = ConfigDict(extra="forbid")

    criterion: Literal["iae", "ise", "itae", "iae+tv"] = "iae"
    tv_weight: float = Field(0.0, ge=0.0)
    max_overshoot_pct: float | None = Field(None, ge=0.0)
    max_settling_time: float | None = Field(None, gt=0.0)
    min_band_after_rise_pct: float | None = Field(None, ge=0.0, le=100.0)
    max_tv_u: float | None = Field(None, gt=0.0)
    max_du: float | None = Field(None, gt=0.0)
    max_saturated_pct: float | None = Field(None, ge=0.0, le=100.0)
    max_ms: float | None = Field(None, ge=1.0)
    band: float = Field(0.05, gt=0.0)
    settle: float = Field(0.02, gt=0.0)
    robust: Literal["auto", "nominal", "worst", "p95"] = "auto"
    gain_range: tuple[float, float] = (0.8, 1.25)
    plants: Literal["gain", "range"] = "gain"
    n_draws: int = Field(5, ge=3, le=200)
    #: True when ``robust`` was resolved from ``"auto"`` to a robust score (:func:`resolve_robust`)
    _auto: bool = PrivateAttr(False)

    @model_validator(mode="after")
    def _check(self) -> Spec:
        lo, hi = self.gain_range
        if not 0.0 < lo <= 1.0 <= hi:
            raise ValueError(f"gain_range must satisfy 0 < lo <= 1 <= hi, got {self.gain_range}")
        return self

    @classmethod
    def no_overshoot(cls, overshoot_pct: float = 0.5, **kw: Any) -> Spec:
        """Return the issue's spec: "no overshoot, inside the +/-5 % band after the rise".

        ``overshoot_pct`` is the tolerance that stands for "no overshoot" (default 0.5 % of the move:
        the paper's reeling design, overshoot-free without noise, shows 0.49 % with its 2 rpm noise).
        """
        return cls(max_overshoot_pct=overshoot_pct, min_band_after_rise_pct=100.0, **kw)

    @classmethod
    def from_toml(cls, path: str | Path) -> Spec:
        """Read a spec from a TOML file (the keys of this model, top level or under ``[spec]``)."""
        import tomllib

        try:
            data = tomllib.loads(Path(path).read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ValueError(f"cannot read the spec file {path}: {exc}") from exc
        return cls(**data.get("spec", data))

    def constraints(self) -> list[tuple[str, str, float]]:
        """Return the active constraints as ``(field, figure, limit)``.

        ``figure`` is a key of :func:`spec_metrics` (a ``min_`` field is a lower limit).
        """
        table = (
            ("max_overshoot_pct", "overshoot_pct"), ("max_settling_time", "settling_time"),
            ("min_band_after_rise_pct", "band_after_rise_pct"), ("max_tv_u", "tv_u"),
            ("max_du", "max_du"), ("max_saturated_pct", "saturated_pct"), ("max_ms", "ms"),
        )
        return [(f, m, float(getattr(self, f))) for f, m in table if getattr(self, f) is not None]


def resolve_robust(spec: Spec, d: Demonstrator, *, stated_plant: bool = False) -> Spec:
    """Return ``spec`` with ``robust="auto"`` resolved for the scenario ``d`` (issue 26).

    When the scenario's plant is the design model (or the identified model a local design model was
    made from: a model or controller file), the tuning has only the model's word for the plant, and a
    nominal score lets the search spend the design's margin on the model's error (measured: the linear
    pH path 8.95x worse on the plant than the untuned design).  ``"auto"`` then scores the worst over
    the model's own local gains across its range (``plants="range"`` unless ``plants`` was given);
    a model with one gain keeps the untuned design's margin (:func:`tune`).  A scenario with a plant
    of its own (a demonstrator's simulated plant, or ``stated_plant``: a demonstrator, whose plant is
    the stated truth even when it is its design model, as the paper's bitumen tank) is scored
    nominally: that plant is the judge.  Any other ``robust`` is returned unchanged.
    """
    if spec.robust != "auto":
        return spec
    src = identified_model(d.model)
    plant: Any = d.plant
    on_model = plant is d.model or (src is not d.model and type(plant) is type(src)
                                    and plant.to_dict() == src.to_dict())
    if stated_plant or not on_model:
        return spec.model_copy(update={"robust": "nominal"})
    upd: dict[str, Any] = {"robust": "worst"}
    if "plants" not in spec.model_fields_set:
        upd["plants"] = "range"
    out = spec.model_copy(update=upd)
    out._auto = True
    return out


def _stated_plant(target: Any, scenario: Any) -> bool:
    """Whether the scenario comes from a demonstrator (its plant is stated, not a model's word)."""
    from pidplus.evaluation._comparison import _DEMO_NAMES

    def demo(x: Any) -> bool:
        return isinstance(x, Demonstrator) or (isinstance(x, str)
                                               and x.lower().replace("_", "-") in _DEMO_NAMES)

    return demo(scenario) or demo(target)


# ---------------------------------------------------------------------------------------------
# figures
# ---------------------------------------------------------------------------------------------
def _moves(r: NDArray[np.float64]) -> list[tuple[int, int]]:
    """Setpoint moves as (first change, last change): consecutive changes (a ramp) are one move."""
    ch = setpoint_changes(r)
    out: list[tuple[int, int]] = []
    for c in ch:
        if out and c - out[-1][1] <= 1:
            out[-1] = (out[-1][0], c)
        else:
            out.append((c, c))
    return out


def spec_metrics(
    t: NDArray[np.float64], r: NDArray[np.float64], y: NDArray[np.float64], u: NDArray[np.float64],
    *, band: float = 0.05, settle: float = 0.02, disturbance_start: int | None = None,
    u_limits: tuple[float, float] | None = None, tv_weight: float = 0.0,
) -> dict[str, NDArray[np.float64]]:
    """Compute the figures a :class:`Spec` reads, for runs ``y``, ``u`` of shape (T, N).

    Like :func:`pidplus.sim.metrics` (whose ``iae``, ``ise``, ``tv_u``, ``saturated_pct`` these are)
    but a setpoint ramp is one move from its start level to its end level: ``overshoot_pct`` is the
    largest excursion past the move's final value in % of the move, ``settling_time`` runs from the
    end of the ramp, ``band_after_rise_pct`` counts the samples inside the band after the first
    entry following the move's end, up to the next move or the load change.  ``itae`` weights |e| by
    the time since the last move or load change; ``max_du`` is the largest input change per sample;
    ``iae+tv`` = IAE + ``tv_weight`` TV(u).  Diverged runs (non-finite y) get NaN and
    ``diverged = 1``.

    Returns
    -------
    dict of str to ndarray, shape (N,)
    """
    t, r = np.asarray(t, float), np.asarray(r, float)
    y, u = np.asarray(y, float), np.asarray(u, float)
    if y.ndim == 1:
        y, u = y[:, None], u[:, None]
    T, N = y.shape
    dt = float(t[1] - t[0]) if t.size > 1 else 1.0
    finite = np.all(np.isfinite(y), axis=0)
    moves = _moves(r)
    events = sorted({0, *(c for c, _ in moves), *([disturbance_start] if disturbance_start else [])})
    since = np.zeros(T)
    for a, b in zip(events, [*events[1:], T], strict=True):
        since[a:b] = np.arange(b - a) * dt
    with np.errstate(all="ignore"):
        e = r[:, None] - y
        ae = np.abs(e)
        du = np.abs(np.diff(u, axis=0))
        out: dict[str, Any] = {
            "iae": ae.sum(axis=0) * dt, "ise": (e**2).sum(axis=0) * dt,
            "itae": (since[:, None] * ae).sum(axis=0) * dt, "tv_u": du.sum(axis=0),
            "max_du": du.max(axis=0, initial=0.0),
        }
        out["iae+tv"] = out["iae"] + tv_weight * out["tv_u"]
        ov, st = np.zeros(N), np.zeros(N)
        n_in, n_all = np.zeros(N), np.zeros(N)
        starts = [c for c, _ in moves]
        for (c0, c1), nxt in zip(moves, [*starts[1:], T], strict=True):
            end = disturbance_start if disturbance_start is not None and c1 < disturbance_start < nxt else nxt
            target, step = r[c1], r[c1] - r[c0 - 1]
            if step == 0.0 or end <= c1:
                continue
            dev = np.sign(step) * (y[c0:end] - target)
            ov = np.maximum(ov, dev.max(axis=0, initial=0.0) / abs(step) * 100.0)
            outside = ae[c1:end] > settle * abs(step)
            S = end - c1
            last = S - 1 - np.argmax(outside[::-1], axis=0)
            ts = np.where(~outside.any(axis=0), 0.0, np.where(last == S - 1, np.nan, (last + 1) * dt))
            st = np.maximum(st, ts)
            inb = ae[c1:end] <= band * np.abs(r[c1:end])[:, None]
            first = np.where(inb.any(axis=0), np.argmax(inb, axis=0), S)
            after = np.arange(S)[:, None] >= first[None, :]
            n_in += (inb & after).sum(axis=0)
            n_all += np.where(first < S, after.sum(axis=0), S)  # never entered: all samples count out
        out["overshoot_pct"], out["settling_time"] = ov, st
        out["band_after_rise_pct"] = np.where(n_all > 0, n_in / np.maximum(n_all, 1) * 100.0, 100.0)
        if u_limits is not None and all(map(math.isfinite, u_limits)):
            lo, hi = u_limits
            span = max(hi - lo, 1e-300)
            at = (u <= lo + 1e-9 * span) | (u >= hi - 1e-9 * span)
            out["saturated_pct"] = at.mean(axis=0) * 100.0
        else:
            out["saturated_pct"] = np.zeros(N)
    for k in out:
        out[k] = np.where(finite, out[k], np.nan)
    out["diverged"] = (~finite).astype(float)
    return out


# ---------------------------------------------------------------------------------------------
# a population of SDP-PID+ designs in one batch controller
# ---------------------------------------------------------------------------------------------
class _Population:
    """Many SDP-PID+ designs of one model advanced together (numpy, vectorised over the runs).

    Why it is written here: the runtime's :class:`~pidplus.runtime.BatchSDPPIDPlus` advances *one*
    design over many runs; a design search needs one design per run.  This class runs the same
    per-sample law as :meth:`SDPPIDPlus.step` with the defaults a search uses (state-feedback law
    of Eq. 24, gains at chi_(k+1), actuator and rate limits, integrator back-calculation, the
    bumpless start) and takes from each candidate only its public configuration and gain schedule
    (``k``, ``states``, ``plan.kind``, ``plan.theta``, ``plan.gain``).  The gain is vectorised for the
    ``fixed`` kind (linear PID+) and the ``affine`` kind (frozen-P LQ, Eq. 30: k = c0 + sum v_p C_p,
    the tables probed from ``plan.gain``); other kinds (per-sample Riccati, SDP pole assignment,
    varying g) call each run's own ``plan.gain``.  ``tests/test_tune.py`` checks sample-by-sample
    agreement with one-by-one ``simulate`` of every candidate, so a change of the runtime law shows
    up there.  Runs are candidate-major: run ``i * repeat + j`` is candidate i, copy j.
    """

    def __init__(self, ctrls: Sequence[SDPPIDPlus], repeat: int = 1) -> None:
        c0 = ctrls[0]
        kinds = {c.plan.kind for c in ctrls}
        if len(kinds) != 1:
            raise ValueError(f"a population needs designs of one kind, got {sorted(kinds)}")
        if getattr(c0, "law", "state") not in ("state", "velocity"):
            raise ValueError("a population runs the state-feedback law (Eq. 24) and its velocity form")
        self.velocity = getattr(c0, "law", "state") == "velocity" and c0.plan.kind != "fixed"
        self.ctrls, self.repeat = list(ctrls), int(repeat)
        self.N = len(self.ctrls) * self.repeat
        self.kind = c0.plan.kind
        self.model, self.states = c0.model, tuple(c0.states)
        self.u_min, self.u_max, self.du_max, self.dt = c0.u_min, c0.u_max, c0.du_max, c0.dt
        self.u0, self.y0 = float(c0.u0), float(c0.y0)
        self.feedback = getattr(c0, "structure", "unity") == "feedback"
        s = self.states
        self.n = int(self.model.n)
        self.nx = len(s)
        self.has_de = "de" in s
        self.filtered = self.n == 1 and self.has_de  # Eq. (20)
        self.i_elag = [s.index(f"e[k-{i}]") for i in range(2, self.n)]
        self.i_u = [i for i, name in enumerate(s) if name.startswith("u[")]
        self.varying = [par for par in self.model.params.values() if not par.constant]
        # array evaluators of the parameters (the whitelist interpreter's numpy form when there is one)
        self._fast = [getattr(getattr(par, "expr", None), "array", None) or par for par in self.varying]
        ly, lu = self.model.lags
        self.ly, self.lu = max(int(ly), 1), max(int(lu), len(self.i_u) + 1, 2)
        self._tables()
        self.reset()

    def _per_run(self, a: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.repeat(np.asarray(a, dtype=float), self.repeat, axis=0)

    def _tables(self) -> None:
        """Per-run gain tables: k0 (N, nx) for ``fixed``; c0 (N, nx) and C (N, P, nx) for ``affine``."""
        plans = [c.plan for c in self.ctrls]
        if self.kind == "affine":
            P = len(self.varying)
            c0s, Cs = [], []
            for p in plans:
                base, _ = p.gain(p.theta(np.zeros(P)), None)
                rows = []
                for q in range(P):
                    v = np.zeros(P)
                    v[q] = 1.0
                    kq, _ = p.gain(p.theta(v), None)
                    rows.append(np.asarray(kq, float) - base)
                c0s.append(np.asarray(base, float))
                Cs.append(np.array(rows).reshape(P, self.nx))
            self.c0, self.C = self._per_run(np.array(c0s)), self._per_run(np.array(Cs))
        self.plans = [p for p in plans for _ in range(self.repeat)]

    def reset(self) -> None:
        """Every run at the operating point (u0, y0) with zero error (bumpless start)."""
        N = self.N
        self.Y = np.full((self.ly + 2, N), self.y0)  # Y[i] = y_(k+1-i) after a push
        self.U = np.full((self.lu + 2, N), self.u0)  # U[j] = u_(k+1-j); U[1] = stand-in for u_(k+1)
        self.Y[0] = self.U[0] = np.nan
        s0 = -self.y0 if self.feedback else 0.0
        self.S = np.full((max(self.n, 1) + 1, N), s0)  # S[i] = s_(k-i): e (unity) or -y (feedback)
        self.de = np.zeros(N)
        k0 = []
        for c in self.ctrls:
            c.reset()
            k0.append(np.asarray(c.k, float))
        self.k = self._per_run(np.array(k0))
        self.vals = None
        self.P: list[NDArray[np.float64] | None] = [None] * N
        x = self._x(np.zeros(N), self.S[0], self.de)
        kz = self.k[:, 0]
        rest = np.einsum("nj,jn->n", self.k[:, 1:], x[1:])
        with np.errstate(divide="ignore", invalid="ignore"):
            self.z = np.where(kz != 0.0, -(self.u0 + rest) / kz, 0.0)
        self.n_uncontrollable = np.zeros(N, dtype=int)

    def _x(self, z: NDArray[np.float64], s: NDArray[np.float64],
           de: NDArray[np.float64]) -> NDArray[np.float64]:
        X = np.empty((self.nx, self.N))
        X[0], X[1] = z, s
        if self.has_de:
            X[2] = de
        for q, i in enumerate(self.i_elag):  # e[k-2].. = S[2]..
            X[i] = self.S[q + 2]
        for q, i in enumerate(self.i_u):  # u[k-1].. = U[2]..
            X[i] = self.U[q + 2]
        return X

    def _gain(self) -> None:
        if self.kind == "fixed":
            return
        N = self.N
        vals = np.empty((len(self.varying), N))
        for q, f in enumerate(self._fast):
            v = f(self.Y, self.U)
            vals[q] = v
        ok: NDArray[np.bool_] = np.asarray(np.isfinite(vals).all(axis=0))
        if self.kind == "affine":
            knew = self.c0 + np.einsum("pn,npj->nj", vals, self.C)
        else:
            knew = self.k.copy()
            sig: dict[str, NDArray[np.float64]] = {}  # the margin kind's signal per run (Eq. M3), by text
            for i in np.flatnonzero(ok):
                p = self.plans[i]
                th = p.theta(vals[:, i])
                try:
                    if not p.is_controllable(th):
                        ok[i] = False
                        continue
                    s_i = None
                    if p.signal is not None:
                        key = str(p.signal.source)
                        if key not in sig:
                            sig[key] = np.broadcast_to(np.asarray(p.signal(self.Y, self.U), float), (N,))
                        s_i = float(sig[key][i])
                    knew[i], self.P[i] = p.gain(th, self.P[i], s=s_i)
                except (ValueError, np.linalg.LinAlgError, ArithmeticError):
                    ok[i] = False
        if not ok.all() or not np.isfinite(knew).all():
            ok &= np.isfinite(knew).all(axis=1)
            knew = np.where(ok[:, None], knew, self.k)  # the last valid gains are held
            self.n_uncontrollable += ~ok
        self.k = knew

    def step(self, r: Any, y: NDArray[np.float64]) -> NDArray[np.float64]:
        """One sample of every run (``r`` scalar or (N,), ``y`` (N,)); returns u (N,)."""
        y = np.asarray(y, dtype=float)
        e = r - y
        s = -y if self.feedback else e
        S, Y, U = self.S, self.Y, self.U
        if self.velocity:  # x_(k-1) before the histories move: S[i] = s_(k-1-i), U[j] = u_(k+1-j)
            Xp = self._x(self.z, S[0], self.de)
            for q, i in enumerate(self.i_u):
                Xp[i] = U[q + 3]
            k_prev = self.k
        if self.n >= 2:
            de = s - S[0]  # Eq. (11)
        else:
            de = 0.5 * (s - S[0] + self.de)  # Eq. (20)
        S[1:] = S[:-1]  # shifts in place (no allocation)
        S[0] = s
        Y[2:] = Y[1:-1]
        Y[1] = y
        self._gain()
        z = self.z + e
        if self.velocity:  # rebase the integral state on the new gain (SDPPIDPlus, law="velocity")
            kz = self.k[:, 0]
            with np.errstate(all="ignore"):
                dz = np.einsum("nj,jn->n", k_prev - self.k, Xp) / np.where(kz != 0.0, kz, np.inf)
            z = z + np.where(np.isfinite(dz), dz, 0.0)
        X = self._x(z, s, de)
        u_raw = -np.einsum("nj,jn->n", self.k, X)
        lo, hi = self.u_min, self.u_max
        if self.du_max is not None:
            lo, hi = np.maximum(U[2] - self.du_max, lo), np.minimum(U[2] + self.du_max, hi)
        u = np.minimum(np.maximum(u_raw, lo), hi)
        lim = u != u_raw
        if lim.any():  # back-calculation of the integral state: -k x' = u
            kz = self.k[:, 0]
            okz = lim & (kz != 0.0) & np.isfinite(u_raw)
            z = np.where(okz, z + (u_raw - u) / np.where(okz, kz, 1.0), z)
        self.z, self.de = z, de
        U[3:] = U[2:-1]
        U[1] = u
        U[2] = u
        return u


class _Measured:
    """A controller that sees ``y + noise[k]``: one noise sequence shared by every run."""

    def __init__(self, inner: Any, noise: NDArray[np.float64] | None) -> None:
        self.inner, self.noise, self.i = inner, noise, 0

    def __getattr__(self, name: str) -> Any:
        if name in ("inner", "noise", "i"):
            raise AttributeError(name)
        return getattr(self.inner, name)

    def reset(self) -> None:
        self.inner.reset()
        self.i = 0

    def step(self, r: Any, y: Any) -> Any:
        if self.noise is not None:
            y = y + self.noise[self.i]
        self.i += 1
        return self.inner.step(r, y)


class _GainScaled:
    """The plant with its actuator gain scaled per run (the robustness draws)."""

    def __init__(self, plant: Any, scale: NDArray[np.float64] | float) -> None:
        self.plant, self.scale = plant, scale
        self.lags, self.dt = plant.lags, plant.dt

    def output(self, Y: Any, U: Any) -> Any:
        return self.plant.output(Y, U * self.scale)

    @property
    def disturbance_start(self) -> int | None:  # the plant's own disturbance stream (an ODEPlant's)
        return getattr(self.plant, "disturbance_start", None)

    def reset(self) -> None:  # a stateful (first-principles) plant starts afresh each simulation
        fn = getattr(self.plant, "reset", None)
        if callable(fn):
            fn()


# ---------------------------------------------------------------------------------------------
# search spaces
# ---------------------------------------------------------------------------------------------
@dataclass
class _Space:
    kind: str
    names: list[str]
    lo: NDArray[np.float64]
    hi: NDArray[np.float64]
    x0: NDArray[np.float64]
    build: Callable[[NDArray[np.float64]], Any]
    describe: Callable[[NDArray[np.float64]], dict[str, Any]]


def _frozen_of(d: Demonstrator) -> Mapping[str, float] | None:
    from pidplus.evaluation._comparison import operating_point

    return operating_point(d)


def _sdp_space(d: Demonstrator, search: str, scheduled: bool, form: str | None,
               structure: str | None = None) -> _Space:
    model = d.model
    n, nb = int(model.n), int(model.nb)
    # the scenario's controller options (e.g. the pH demonstrator's incremental PI+ law, a controller
    # file's options) are kept; an explicit ``form`` overrides the scenario's
    base = dict(d.controller_options)
    form = form if form is not None else base.pop("form", None)
    states = list(state_names(n, nb, form))
    frozen = _frozen_of(d)
    opts: dict[str, Any] = {**base, "u_min": d.u_min, "u_max": d.u_max, "u0": d.u0, "y0": d.y0, "form": form}
    if structure is not None:  # SDPPIDPlus(structure=...): "unity" (the paper's) or "feedback" (CAPTAIN's)
        opts["structure"] = structure
    if search == "lq":
        q0 = np.zeros(len(states))
        Qd = getattr(d.design, "Q", None)
        if Qd is not None and np.ndim(Qd) == 2 and np.allclose(Qd, np.diag(np.diag(Qd))):
            q0 = np.log10(np.maximum(np.diag(np.asarray(Qd, float)), 1e-4))

        def build(x: NDArray[np.float64]) -> SDPPIDPlus:
            design = LQ(Q=np.diag(10.0 ** x), R=1.0, frozen=frozen, scheduled=scheduled)
            return SDPPIDPlus(model, design, **opts)

        return _Space("lq", [f"log10 q[{s}]" for s in states], np.full(len(states), -4.0),
                      np.full(len(states), 6.0), q0, build,
                      lambda x: {"Q_diag": {s: float(10.0 ** v) for s, v in zip(states, x, strict=True)},
                                 "R": 1.0})
    if search == "lq-grouped":

        def buildg(x: NDArray[np.float64]) -> SDPPIDPlus:
            o, i, z = 10.0 ** x
            design = LQ.grouped(model, output=o, input=i, integral=z, R=1.0, form=form, frozen=frozen,
                                scheduled=scheduled)
            return SDPPIDPlus(model, design, **opts)

        return _Space("lq-grouped", ["log10 output", "log10 input", "log10 integral"], np.full(3, -4.0),
                      np.full(3, 6.0), np.zeros(3), buildg,
                      lambda x: {"groups": dict(zip(("output", "input", "integral"),
                                                    (float(v) for v in 10.0 ** x), strict=True)),
                                 "R": 1.0})
    if search == "poles":
        N = len(states)

        def poles_of(x: NDArray[np.float64]) -> list[float]:
            rho, spread = float(x[0]), float(x[1])
            return [rho * (1.0 - spread * i / max(N - 1, 1)) for i in range(N)]

        def buildp(x: NDArray[np.float64]) -> SDPPIDPlus:
            design = Poles(poles_of(x), frozen=None if scheduled else frozen)
            return SDPPIDPlus(model, design, **opts)

        return _Space("poles", ["radius", "spread"], np.array([0.05, 0.0]), np.array([0.98, 0.95]),
                      np.array([0.7, 0.5]), buildp, lambda x: {"poles": poles_of(x)})
    raise ValueError(f"unknown search {search!r}; choose from {', '.join(SEARCHES)}")


def _pid_starts(d: Demonstrator, structure: str) -> tuple[list[NDArray[np.float64]], float]:
    """Candidate starts of a PID search: every rule whose simulated step or relay test tuned."""
    from pidplus.evaluation._comparison import tune_pids

    starts, sign = [], 1.0
    for tp in tune_pids(d, rules=["chr-setpoint-0", "zn-step", "zn-ultimate", "chr-load-0",
                                  "chr-setpoint-20"], controller_type=structure.upper()):
        if tp.tuning is None:
            continue
        K, Ti, Td = tp.tuning.K, tp.tuning.Ti, tp.tuning.Td
        x = [math.log10(abs(K)), math.log10(Ti)]
        if structure == "pid":
            x += [math.log10(max(Td, d.dt / 10)), 1.0]
        starts.append(np.array(x))
        sign = math.copysign(1.0, K)
    simc = _simc_start(d, structure)
    if simc is not None:
        if not starts:
            sign = simc[1]
        if simc[1] == sign:
            starts.append(simc[0])
    if not starts:
        raise DesignError(f"no rule could start the {structure.upper()} search on {d.name}: every "
                          "step/relay test failed and the model has no usable linearisation; give x0")
    return starts, sign


def _simc_start(d: Demonstrator, structure: str) -> tuple[NDArray[np.float64], float] | None:
    """SIMC PI(D) settings (Skogestad 2003, tau_c = theta) of the design model's linearisation.

    The model's local linearisation at the scenario's operating point, read as a first-order plus
    dead-time process: gain K = B(1)/A(1), time constant tau = -dt / ln(p) of the dominant pole p,
    dead time theta = (delay - 1/2) dt (the half sample of the hold).  The start of the PID search
    when the simulated step and relay tests cannot tune (a first-order plant without delay has no
    reaction-curve dead time and a relay cycle set by the sampling).
    """
    try:
        lin = d.model.linearise(d.u0, d.y0)
    except (ValueError, ArithmeticError, AttributeError):
        return None
    K = lin.gain
    pole = _dominant_real(lin.poles)
    if not (math.isfinite(K) and K != 0.0 and 0.0 < pole < 1.0):
        return None
    tau = -d.dt / math.log(pole)
    theta = (lin.delay - 0.5) * d.dt
    Kc = tau / (abs(K) * 2.0 * theta)
    Ti = min(tau, 8.0 * theta)
    x = [math.log10(Kc), math.log10(Ti)]
    if structure == "pid":
        x += [math.log10(d.dt / 10), 1.0]
    return np.array(x), math.copysign(1.0, K)


def _dominant_real(poles: NDArray[np.complex128]) -> float:
    p = np.asarray(poles, dtype=complex)
    return float(p[int(np.argmax(np.abs(p)))].real) if p.size else math.nan


def _pid_space(d: Demonstrator, structure: str) -> tuple[_Space, float]:
    if structure not in ("pid", "pi"):
        raise ValueError(f"structure must be 'pid' or 'pi', got {structure!r}")
    starts, sign = _pid_starts(d, structure)
    x0 = starts[0]
    T = d.r.size * d.dt
    lo = [x0[0] - 3.0, math.log10(d.dt / 100)]
    hi = [x0[0] + 2.0, math.log10(10 * T)]
    names = ["log10 K", "log10 Ti"]
    if structure == "pid":
        lo += [math.log10(d.dt / 10), math.log10(2.0)]
        hi += [math.log10(T / 4), math.log10(50.0)]
        names += ["log10 Td", "log10 N"]
    lo_a, hi_a = np.array(lo), np.array(hi)

    def params(X: NDArray[np.float64]) -> dict[str, NDArray[np.float64]]:
        X = np.atleast_2d(X)
        K, Ti = sign * 10.0 ** X[:, 0], 10.0 ** X[:, 1]
        if structure == "pid":
            Td, Nf = 10.0 ** X[:, 2], 10.0 ** X[:, 3]
        else:
            Td, Nf = np.zeros(len(X)), np.full(len(X), 10.0)
        return {"K": K, "Ti": Ti, "Td": Td, "N": Nf}

    def build(X: NDArray[np.float64]) -> PID:
        p: dict[str, Any] = params(X)
        if np.ndim(X) == 1:  # one design: a scalar PID (step returns floats)
            p = {k: float(v[0]) for k, v in p.items()}
        # the same anti-windup as SDP-PID+ (exact back-calculation): tracking with tt = dt/100
        pid = PID.from_standard(p["K"], p["Ti"], p["Td"], d.dt, tf=p["Td"] / p["N"], u_min=d.u_min,
                                u_max=d.u_max, u0=d.u0, anti_windup="backcalc", tt=d.dt / 100)
        return pid

    def describe(x: NDArray[np.float64]) -> dict[str, Any]:
        p = params(x)
        return {k: float(v[0]) for k, v in p.items()}

    space = _Space(structure, names, lo_a, hi_a, np.clip(x0, lo_a, hi_a), build, describe)
    space.starts = [np.clip(x, lo_a, hi_a) for x in starts]  # type: ignore[attr-defined]
    return space, sign


# ---------------------------------------------------------------------------------------------
# evaluation of a population
# ---------------------------------------------------------------------------------------------
class _Evaluator:
    def __init__(self, d: Demonstrator, spec: Spec, space: _Space, seed: int, pid: bool) -> None:
        self.d, self.spec, self.space, self.seed, self.pid = d, spec, space, int(seed), pid
        T = d.r.size
        self.noise = (np.random.default_rng(seed).normal(0.0, 1.0, T) * float(d.noise_std)
                      if d.noise_std else None)
        try:  # the frozen points of the robustness margin (the operating point and the model's range)
            self.points = frozen_points(d.model, d.u0, d.y0)
        except (ValueError, ArithmeticError):
            self.points = []
        if spec.robust in ("nominal", "auto"):  # "auto" is resolved by the entry points (resolve_robust)
            self.draws = np.ones(1)
        elif spec.plants == "range":
            self.draws = self._range_gains()
        else:
            lo, hi = spec.gain_range
            extra = np.random.default_rng(seed + 7919).uniform(lo, hi, max(spec.n_draws - 3, 0))
            self.draws = np.concatenate([[1.0, lo, hi], extra])
        self.cons = spec.constraints()
        self.n_evals = 0
        self.elapsed = 0.0

    def _range_gains(self) -> NDArray[np.float64]:
        """Local static gains across the model's range relative to the operating point's (1 first)."""
        gains = []
        plant = identified_model(self.d.model)  # a local design model's own Jacobian is not the plant's
        for u, y in self.points:
            try:
                g = plant.linearise(u, y).gain
            except (ValueError, ArithmeticError):
                continue
            if math.isfinite(g) and g != 0.0:
                gains.append(g)
        if len(gains) < 2 or gains[0] == 0.0:
            return np.ones(1)
        ratio = np.array(gains[1:]) / gains[0]
        ratio = np.clip(ratio[ratio > 0], 0.05, 20.0)  # a sign change is not a gain perturbation
        ratio = ratio[np.abs(ratio - 1.0) > 1e-6]  # one gain across the range (a linear model): one plant
        return np.concatenate([[1.0], ratio])

    def ms(self, ctrl: Any, X: NDArray[np.float64]) -> NDArray[np.float64]:
        """Modulus margin of every candidate at the frozen points (SDP-PID+: ``ctrl`` a list)."""
        if not self.points:
            return np.full(len(X), np.nan)
        if not self.pid:
            return np.array([modulus_margin(c, self.points) for c in ctrl])
        D = self.draws.size
        p = ctrl._p
        out = np.ones(len(X))
        plant = identified_model(self.d.model)
        for u, y in self.points:
            try:
                lin = plant.linearise(u, y)
            except (ValueError, ArithmeticError):
                return np.full(len(X), np.inf)
            pp = np.polynomial.polynomial
            dt = self.d.dt
            for i in range(len(X)):
                kp, ki, kd, tf = (float(np.ravel(p[n])[i * D]) for n in ("kp", "ki", "kd", "tf"))
                # C(z^-1) of the PID's backward-Euler law (feedback from y): kp + ki dt/(1 - z^-1)
                # + kd (1 - z^-1)/((tf + dt) - tf z^-1) over the common denominator
                dd = np.array([tf + dt, -tf])
                den = pp.polymul([1.0, -1.0], dd)
                num = pp.polyadd(pp.polyadd(kp * den, ki * dt * dd), kd * np.array([1.0, -2.0, 1.0]))
                with np.errstate(all="ignore"):
                    if not stable_tf(lin.a, lin.b, num, den):
                        out[i] = math.inf
                    elif math.isfinite(out[i]):
                        out[i] = max(out[i], sensitivity_peak(loop_tf(lin.a, lin.b, num, den)))
        return out

    def simulate(self, X: NDArray[np.float64]) -> tuple[dict[str, NDArray[np.float64]], NDArray[np.bool_]]:
        """Figures of every candidate (aggregated over the draws) and which could be designed."""
        t0 = time.perf_counter()
        P, D = len(X), self.draws.size
        ok = np.ones(P, dtype=bool)
        d = self.d
        if self.pid:
            ctrl: Any = self.space.build(np.repeat(X, D, axis=0))
        else:
            ctrls = []
            for i, x in enumerate(X):
                try:
                    with np.errstate(all="ignore"):
                        ctrls.append(self.space.build(x))
                except (ValueError, ArithmeticError, np.linalg.LinAlgError):
                    ok[i] = False
            ctrl = None
            if ctrls:
                # the incremental law and the model reference run in copies of each candidate (ScalarRuns)
                vectorised = (getattr(ctrls[0], "law", "state") in ("state", "velocity")
                              and getattr(ctrls[0], "reference_tau", None) is None)
                ctrl = _Population(ctrls, D) if vectorised else ScalarRuns(ctrls, D)
        figs = {k: np.full(P, np.nan) for k in (*CRITERIA, "overshoot_pct", "settling_time",
                                               "band_after_rise_pct", "tv_u", "max_du", "saturated_pct",
                                               "diverged", "ms")}
        if ctrl is not None:
            if self.pid:
                figs["ms"] = self.ms(ctrl, X)
            else:
                figs["ms"][ok] = self.ms(ctrls, X[ok])
        if ctrl is not None:
            n_ok = int(ok.sum())
            plant = d.plant if D == 1 else _GainScaled(d.plant, np.tile(self.draws, n_ok))
            with np.errstate(all="ignore"):
                res = simulate_batch(plant, _Measured(ctrl, self.noise), d.r, n_ok * D, y0=d.y0, u0=d.u0,
                                     d_out=d.d_out, d_in=d.d_in)
            m = spec_metrics(res.t, res.r, res.y, res.u, band=self.spec.band, settle=self.spec.settle,
                             disturbance_start=res.disturbance_start, u_limits=(d.u_min, d.u_max),
                             tv_weight=self.spec.tv_weight)
            for k, v in m.items():
                v = v.reshape(n_ok, D)
                if k == "band_after_rise_pct":
                    agg = np.min(v, axis=1) if self.spec.robust == "worst" else np.percentile(v, 5, axis=1)
                elif k == "diverged":
                    agg = np.max(v, axis=1)
                else:
                    agg = np.max(v, axis=1) if self.spec.robust == "worst" else np.percentile(v, 95, axis=1)
                if D == 1:
                    agg = v[:, 0]
                if k == "diverged":
                    agg = np.where(np.isnan(v).any(axis=1), 1.0, agg)
                figs[k][ok] = agg
        figs["diverged"][~ok] = 1.0
        self.n_evals += P
        self.elapsed += time.perf_counter() - t0
        return figs, ok

    def violations(self, figs: Mapping[str, NDArray[np.float64]]) -> NDArray[np.float64]:
        """Total normalised violation of every candidate (0 = meets the spec)."""
        return constraint_violation(self.cons, figs)

    def fitness(self, X: NDArray[np.float64]) -> tuple[NDArray[np.float64], dict, NDArray[np.float64]]:
        figs, _ = self.simulate(X)
        viol = self.violations(figs)
        return deb_fitness(figs[self.spec.criterion], viol), figs, viol


def constraint_violation(cons: Sequence[tuple[str, str, float]],
                         figs: Mapping[str, NDArray[np.float64]]) -> NDArray[np.float64]:
    """Total normalised violation of every candidate (0 = meets every constraint).

    ``cons`` as :meth:`Spec.constraints` (``(field, figure, limit)``, a ``min_`` field a lower
    limit); ``figs`` maps each figure (and ``"diverged"``) to one value per candidate.  Each gap is
    scaled by ``max(|limit|, 1)``; a NaN figure (diverged run, or a settling time never reached)
    counts ``_BIG`` (1 for a settling time); a diverged candidate violates by ``_BIG``.  Shared by
    the SISO and the multivariable searches (:func:`pidplus.evaluation._mimo.tune_mimo_weights`).
    """
    v = np.zeros(len(np.atleast_1d(figs["diverged"])))
    for f, m, lim in cons:
        val = figs[m]
        scale = max(abs(lim), 1.0)
        with np.errstate(invalid="ignore"):
            gap = (lim - val) / scale if f.startswith("min_") else (val - lim) / scale
        gap = np.where(np.isnan(gap), _BIG if not m.startswith("settling_time") else 1.0, gap)
        v += np.maximum(gap, 0.0)
    return np.where(np.asarray(figs["diverged"]) > 0, _BIG, v)


def deb_fitness(cost: NDArray[np.float64], viol: NDArray[np.float64]) -> NDArray[np.float64]:
    """Deb's rule as one scalar: feasible candidates by cost, then every infeasible one by violation."""
    f = np.where(viol > 0, 1e30 * (1.0 + np.minimum(viol, 1e6)), cost)
    return np.where(np.isfinite(f), f, 1e300)


def _margins(spec: Spec, figs: Mapping[str, float]) -> dict[str, dict[str, float]]:
    out = {}
    for f, m, lim in spec.constraints():
        val = float(figs[m])
        margin = (val - lim) if f.startswith("min_") else (lim - val)
        out[f] = {"value": val, "limit": lim, "margin": margin if math.isfinite(margin) else -math.inf}
    return out


# ---------------------------------------------------------------------------------------------
# results
# ---------------------------------------------------------------------------------------------
@dataclass
class DesignResult:
    """The outcome of :func:`tune` / :func:`tune_pid`.

    Attributes
    ----------
    controller : SDPPIDPlus or PID
        The best design found, ready to run (scenario's actuator limits and operating point).
    search : str
        ``"lq"``, ``"lq-grouped"``, ``"poles"``, ``"pid"`` or ``"pi"``.
    params : dict
        The design in its own terms (Q diagonal and R, group weights, poles, or K/Ti/Td/N).
    x : list of float
        The optimiser's coordinates (names in ``names``).
    cost : float
        The criterion of the best design (re-simulated with :func:`pidplus.sim.simulate`).
    figures : dict
        Every :func:`spec_metrics` figure of the best design (robust aggregate if ``spec.robust``).
    margins : dict
        Per constraint: value, limit and margin (>= 0 met, < 0 violated).
    feasible : bool
    binding : str or None
        The constraint with the smallest margin (the one that binds, or is violated most).
    n_evals, n_generations : int
    elapsed_s, sim_s : float
        Wall time of the search and of its simulations.
    history : list of dict
        Best cost and feasibility after every generation.
    """

    controller: Any
    search: str
    params: dict[str, Any]
    x: list[float]
    names: list[str]
    cost: float
    criterion: str
    figures: dict[str, float]
    margins: dict[str, dict[str, float]]
    feasible: bool
    binding: str | None
    spec: Spec
    scenario: str
    seed: int
    optimizer: str
    n_evals: int
    n_generations: int
    elapsed_s: float
    sim_s: float
    history: list[dict[str, Any]] = field(default_factory=list)
    demonstrator: Demonstrator | None = None
    #: the untuned design (the target's own) on the same robust set: ``cost``, ``ms``, ``feasible``
    untuned: dict[str, Any] | None = None
    #: True when the untuned design ranked first (Deb's rule on the same robust set) and was kept
    kept_untuned: bool = False
    #: what the search found against the untuned design, the robust set and the forms searched
    notes: list[str] = field(default_factory=list)

    @property
    def evals_per_s(self) -> float:
        """Candidate evaluations (closed-loop simulations of the scenario) per second of search."""
        return self.n_evals / self.elapsed_s if self.elapsed_s > 0 else math.nan

    def summary(self) -> str:
        """Describe the best design, its cost, the constraint margins and the search statistics as text."""
        lines = [f"{self.search} design on {self.scenario} ({self.optimizer}, seed {self.seed}): "
                 f"{'meets the spec' if self.feasible else 'INFEASIBLE'}"]
        for k, v in self.params.items():
            lines.append(f"  {k}: {_fmt_param(v)}")
        lines.append(f"  {self.criterion.upper()} = {self.cost:.6g}")
        ms = self.figures.get("ms", math.nan)
        if math.isfinite(ms):
            lines.append(f"  modulus margin Ms = {ms:.3g} at the frozen points (Ms <= 1.6 is robust)")
        for name, m in self.margins.items():
            flag = "ok" if m["margin"] >= 0 else "VIOLATED"
            bind = "  (binding)" if name == self.binding else ""
            lines.append(f"  {name}: {m['value']:.4g} vs {m['limit']:.4g}, margin {m['margin']:.4g} "
                         f"{flag}{bind}")
        for note in self.notes:
            lines.append(f"  note: {note}")
        lines.append(f"  {self.n_evals} evaluations in {self.n_generations} generations, "
                     f"{self.elapsed_s:.2f} s ({self.evals_per_s:.0f} evaluations/s)")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary (NaN as None)."""
        return json_clean({
            "search": self.search, "scenario": self.scenario, "params": self.params, "x": self.x,
            "names": self.names, "criterion": self.criterion, "cost": self.cost, "feasible": self.feasible,
            "binding": self.binding, "margins": self.margins, "figures": self.figures,
            "spec": self.spec.model_dump(), "seed": self.seed, "optimizer": self.optimizer,
            "n_evals": self.n_evals, "n_generations": self.n_generations, "elapsed_s": self.elapsed_s,
            "evals_per_s": self.evals_per_s, "history": self.history, "untuned": self.untuned,
            "kept_untuned": self.kept_untuned, "notes": self.notes,
        })

    def simulate(self) -> Any:
        """Re-simulate the best design on the nominal scenario (:func:`pidplus.sim.simulate`)."""
        if self.demonstrator is None:
            raise ValueError("this result carries no scenario")
        return _run(self.demonstrator, self.controller, self.seed)

    def plot(self) -> Any:
        """Output with setpoint and band, and input, of the re-simulated best design (a Figure)."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from pidplus.evaluation._plotting import time_axis

        res = self.simulate()
        d = self.demonstrator
        t, xl = time_axis(res.t)
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
        a1.plot(t, res.r, "k:", label="setpoint")
        a1.fill_between(t, res.r * (1 - self.spec.band), res.r * (1 + self.spec.band), color="0.9")
        a1.plot(t, res.y, label=self.search)
        a2.step(t, res.u, where="post")
        a1.set_ylabel(d.y_label if d else "y")
        a2.set_ylabel(d.u_label if d else "u")
        a2.set_xlabel(xl)
        a1.legend()
        a1.set_title(f"{self.scenario}: tuned {self.search}, {self.criterion.upper()} {self.cost:.4g}")
        fig.tight_layout()
        return fig


def _fmt_param(v: Any) -> str:
    if isinstance(v, Mapping):
        return ", ".join(f"{k}={_fmt_param(x)}" for k, x in v.items())
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_fmt_param(x) for x in v) + "]"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


class InfeasibleSpecError(DesignError):
    """No design met the specification; ``result`` holds the closest one.

    ``result.binding`` names the constraint that binds.
    """

    def __init__(self, message: str, result: DesignResult) -> None:
        super().__init__(message)
        self.result = result


# ---------------------------------------------------------------------------------------------
# the search
# ---------------------------------------------------------------------------------------------
def _run(d: Demonstrator, ctrl: Any, seed: int, scale: float = 1.0) -> Any:
    plant = d.plant if scale == 1.0 else _GainScaled(d.plant, scale)
    with np.errstate(all="ignore"):
        return simulate(plant, ctrl, d.r, y0=d.y0, u0=d.u0, d_out=d.d_out, d_in=d.d_in,
                        noise_std=d.noise_std, seed=seed)


def _resolve(model: Any, scenario: Any, reading: str) -> Demonstrator:
    from pidplus.evaluation._comparison import apply_scenario, identified_plant, resolve_target

    if isinstance(scenario, Demonstrator):
        d = scenario
        if model is not None and not isinstance(model, str | Demonstrator):
            d = dataclasses.replace(d, model=model)
        return d
    d = resolve_target(model, reading=reading)
    if isinstance(scenario, str):
        d2 = resolve_target(scenario, reading=reading)
        d = dataclasses.replace(d2, model=d.model) if not isinstance(model, str) else d2
    elif isinstance(scenario, Mapping):
        d = apply_scenario(d, scenario)
    return identified_plant(d)


def _blas_single_thread() -> Any:
    """Return a context that limits BLAS to one thread for the search.

    Thousands of 5 x 5 Riccati solves and small products run ~10 x slower with a threaded BLAS on a
    loaded machine (measured: 42 ms vs 3.9 ms per DARE).
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional (the "tune" extra): the search is then just slower
        import contextlib

        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def _optimise(
    ev: _Evaluator, space: _Space, *, optimizer: str, popsize: int | None, max_iter: int, seed: int,
    progress: Callable[[dict[str, Any]], None] | None, x0: NDArray[np.float64] | None,
) -> tuple[NDArray[np.float64], list[dict[str, Any]], int]:
    lo, hi = space.lo, space.hi
    span = hi - lo
    start = np.clip(space.x0 if x0 is None else np.asarray(x0, float), lo, hi)
    best: dict[str, Any] = {"f": math.inf, "x": start, "viol": math.inf, "cost": math.nan}
    history: list[dict[str, Any]] = []
    gen = 0

    def evaluate(S: NDArray[np.float64]) -> NDArray[np.float64]:
        nonlocal gen
        X = lo + np.clip(S, 0.0, 1.0) * span
        f, figs, viol = ev.fitness(X)
        i = int(np.argmin(f))
        if f[i] < best["f"]:
            best.update(f=float(f[i]), x=X[i].copy(), viol=float(viol[i]),
                        cost=float(figs[ev.spec.criterion][i]))
        gen += 1
        rec = {"generation": gen, "n_evals": ev.n_evals, "best_cost": best["cost"],
               "feasible": best["viol"] == 0.0, "violation": best["viol"]}
        history.append(rec)
        if progress is not None:
            progress(rec)
        return f

    s0 = (start - lo) / np.where(span > 0, span, 1.0)
    with _blas_single_thread():
        _search(evaluate, s0, optimizer, popsize, max_iter, seed, len(lo))
    return best["x"], history, gen


def _search(evaluate: Callable[[NDArray[np.float64]], NDArray[np.float64]], s0: NDArray[np.float64],
            optimizer: str, popsize: int | None, max_iter: int, seed: int, dim: int) -> None:
    if optimizer == "cma":
        import cma

        opts = {"seed": int(seed) + 1, "bounds": [0.0, 1.0], "maxiter": int(max_iter), "verbose": -9,
                "tolx": 1e-4, "tolfun": 1e-9, "tolflatfitness": 20}
        if popsize:
            opts["popsize"] = int(popsize)
        es = cma.CMAEvolutionStrategy(s0.tolist(), 0.2, opts)
        # the start point itself is evaluated first (a good prior design is never lost)
        evaluate(s0[None])
        while not es.stop():
            S = np.asarray(es.ask())
            es.tell(list(S), evaluate(S).tolist())
    elif optimizer == "de":
        from scipy.optimize import differential_evolution

        evaluate(s0[None])
        differential_evolution(
            lambda S: evaluate(np.asarray(S).T), [(0.0, 1.0)] * dim, seed=int(seed),
            popsize=int(popsize or 8), maxiter=int(max_iter), vectorized=True, updating="deferred",
            polish=False, init="latinhypercube", tol=1e-6,
        )
    else:
        raise ValueError(f"optimizer must be 'cma' or 'de', got {optimizer!r}")


def _finish(
    ev: _Evaluator, space: _Space, x: NDArray[np.float64], history: list[dict[str, Any]], gens: int,
    d: Demonstrator, spec: Spec, seed: int, optimizer: str, t0: float, raise_infeasible: bool,
) -> DesignResult:
    ctrl = space.build(x)
    figs_nom = spec_metrics(*_arr4(_run(d, ctrl, seed)), band=spec.band, settle=spec.settle,
                            disturbance_start=_dstart(d), u_limits=(d.u_min, d.u_max),
                            tv_weight=spec.tv_weight)
    if ev.draws.size > 1:  # the robust aggregate, re-simulated one draw at a time
        figs_b, _ = ev.simulate(x[None])
        figs = {k: float(v[0]) for k, v in figs_b.items()}
    else:
        figs = {k: float(v[0]) for k, v in figs_nom.items()}
    if "ms" not in figs or not math.isfinite(figs.get("ms", math.nan)):
        ms = ev.ms(ctrl if ev.pid else [ctrl], np.atleast_2d(x))
        figs["ms"] = float(ms[0])
    margins = _margins(spec, figs)
    feasible = all(m["margin"] >= 0 for m in margins.values()) and not figs["diverged"]
    binding = min(margins, key=lambda k: margins[k]["margin"] / max(abs(margins[k]["limit"]), 1.0),
                  default=None)
    res = DesignResult(
        controller=ctrl, search=space.kind, params=space.describe(x), x=[float(v) for v in x],
        names=list(space.names), cost=figs[spec.criterion], criterion=spec.criterion, figures=figs,
        margins=margins, feasible=bool(feasible), binding=binding, spec=spec, scenario=d.name,
        seed=int(seed), optimizer=optimizer, n_evals=ev.n_evals, n_generations=gens,
        elapsed_s=time.perf_counter() - t0, sim_s=ev.elapsed, history=history, demonstrator=d,
    )
    if not feasible and raise_infeasible:
        m = margins.get(binding or "", {})
        what = (f"{binding} = {m.get('value', math.nan):.4g} against {m.get('limit', math.nan):.4g}"
                if binding else "the closed loop diverges")
        raise InfeasibleSpecError(
            f"spec infeasible on {d.name}: the closest {space.kind} design ({_fmt_param(res.params)}) "
            f"misses {what}; relax that limit or change the search", res)
    return res


def _arr4(res: Any) -> tuple[Any, Any, Any, Any]:
    return res.t, res.r, res.y, res.u


def _dstart(d: Demonstrator) -> int | None:
    starts = [s for s in (_first_change(d.d_out), _first_change(d.d_in),
                          getattr(d.plant, "disturbance_start", None)) if s is not None]
    return min(starts) if starts else None


def _printer(label: str) -> Callable[[dict[str, Any]], None]:
    def show(rec: dict[str, Any]) -> None:
        state = "feasible" if rec["feasible"] else f"violation {rec['violation']:.3g}"
        print(f"{label} gen {rec['generation']:3d}  evals {rec['n_evals']:5d}  best {rec['best_cost']:.6g}  "
              f"{state}", file=sys.stderr)

    return show


def tune(
    model: Any,
    spec: Spec | Mapping[str, Any] | None = None,
    *,
    scenario: Any = None,
    search: str = "lq",
    scheduled: bool = True,
    form: str | None = None,
    structure: str | None = None,
    optimizer: str = "cma",
    popsize: int | None = None,
    max_iter: int = 40,
    seed: int = 0,
    x0: Sequence[float] | None = None,
    verbose: bool = False,
    progress: Callable[[dict[str, Any]], None] | None = None,
    raise_infeasible: bool = True,
    reading: str = "corrected",
) -> tuple[SDPPIDPlus, DesignResult]:
    """Tune an SDP-PID+ design to a specification by batch simulation of the nonlinear plant.

    Parameters
    ----------
    model : SDPModel, Demonstrator, str or Path
        The design model, a demonstrator (``"reeling"``, ``"bitumen"``, ``"bitumen-heatup"``,
        ``"reeling-fullrange"``) or a model file; a bare model gets the automatic scenario of
        :func:`pidplus.evaluation._comparison.auto_scenario`.
    spec : Spec or mapping, optional
        The specification (default: IAE, no constraints).
    scenario : Demonstrator, str or mapping, optional
        The scenario (plant, setpoints, loads, noise, actuator range), a demonstrator name whose
        scenario is used with ``model``, or overrides
        (:func:`~pidplus.evaluation._comparison.apply_scenario`).
    search : {"lq", "lq-grouped", "poles"}
        Log-scaled diagonal Q (one weight per NMSS state, R = 1: only the ratio Q/R matters),
        CAPTAIN-grouped weights (output, input, integral; :meth:`pidplus.LQ.grouped`) or real closed-loop
        poles ``radius * (1 - spread * i / (N - 1))``, i = 0..N-1.
    scheduled : bool
        SDP gains (default) or the linear PID+ (gains frozen at the design's operating point).
    form : {"pid+", "pi+"}, optional
        NMSS form for n = 1.
    structure : {"unity", "feedback"}, optional
        Passed to :class:`SDPPIDPlus` (the paper's unity form, or CAPTAIN's feedback form with the
        setpoint through the integral only); default: the controller's default.
    optimizer : {"cma", "de"}
        CMA-ES (:mod:`cma`) or :func:`scipy.optimize.differential_evolution` (vectorised).
    popsize, max_iter : int
        Population size (default CMA-ES's 4 + 3 ln(dim)) and largest number of generations.
    seed : int
        Seed of the optimiser and of the scenario's measurement noise: the result is reproducible.
    x0 : sequence of float, optional
        Start in the search coordinates (default: the demonstrator's own design, else Q = I).
    verbose : bool
        Print one progress line per generation to stderr.
    progress : callable, optional
        Called with a dict per generation (``generation``, ``n_evals``, ``best_cost``, ``feasible``).
    raise_infeasible : bool
        Raise :class:`InfeasibleSpecError` (carrying the closest design) when no design meets the
        spec; ``False`` returns it with ``feasible = False``.

    Returns
    -------
    (SDPPIDPlus, DesignResult)

    Notes
    -----
    Never worse than the untuned design (issue 26): the target's own design (a controller file's,
    a demonstrator's, a model's automatic LQ) is scored on the same robust set and frozen points as
    the candidates, and the search starts from it (its Q diagonal).  The better of the two by Deb's
    rule (meeting the spec first, then the criterion) is handed back: the untuned design when nothing
    beat it (``kept_untuned``), else the tuned one with the untuned figures and what meeting the spec
    cost against them (``untuned``, ``notes``; a warning when a constraint the untuned design misses
    costs more than :data:`MAX_LOSS`, 10 %, of its criterion).  With ``max_ms`` and a first-order
    model the PI+ form is searched as well as the PID+ form when ``form`` is not given (the
    derivative state's high-frequency gain; see :func:`_other_forms`).  When a robust score is asked
    but the model gives one plant (one gain across its range: a linear model), the untuned design's
    Ms becomes the margin limit if it is tighter than ``max_ms``: the model cannot say how wrong it
    is, and the tuned loop gives up none of the robustness the untuned design had.  Likewise a
    margin-scheduled design (``design --max-ms``) whose target is tighter than ``max_ms`` keeps its
    target unless ``robust="nominal"``: the designer's room for the model's error, which no score on
    the model sees (on the coupled tanks a tune to 1.6 on the model of a 1.3 design was unstable on
    the plant's own linearisations; docs/evaluation.md).  The default
    ``spec.robust = "auto"`` (:func:`resolve_robust`) scores a scenario whose plant is the model
    itself (a model or controller file) over the model's range, not on the model alone; a tuned
    design that wins on a robust set but is worse than the untuned one on the nominal model by more
    than :data:`MAX_LOSS` is not handed back when the untuned design meets the spec (the set then
    overstates the model's error).
    """
    t0 = time.perf_counter()
    spec = spec if isinstance(spec, Spec) else Spec(**dict(spec or {}))
    d = _resolve(model, scenario, reading)
    spec = resolve_robust(spec, d, stated_plant=_stated_plant(model, scenario))
    kept_target = None
    target_ms = getattr(d.design, "max_ms", None) or getattr(getattr(d.design, "R_schedule", None), "max_ms",
                                                                   None)
    if target_ms is not None and spec.robust != "nominal" and (spec.max_ms is None
                                                               or target_ms < spec.max_ms):
        # a margin-scheduled design (design --max-ms) whose target is tighter than the spec's: that
        # target is the room its designer left for the model's error, which a score on the model cannot
        # see; the tuned loop keeps it (docs/evaluation.md, "One command on five plants")
        was = "no margin" if spec.max_ms is None else f"Ms <= {spec.max_ms:.3g}"
        kept_target = (f"the design holds Ms <= {target_ms:.3g} at its frozen points (design --max-ms), "
                       f"tighter than the spec's {was}: the tuned loop keeps it, the room left for the "
                       "model's error; --robust nominal trusts the model and uses the spec's")
        spec = spec.model_copy(update={"max_ms": float(target_ms)})
    space = _sdp_space(d, search, scheduled, form, structure)
    ev = _Evaluator(d, spec, space, seed, pid=False)
    base = _untuned(d, ev, space, scheduled)
    notes: list[str] = []
    if spec._auto and spec.robust != "nominal":
        notes.append(f"scored on the model alone, so robust by default: worst over {ev.draws.size} "
                     "plant(s), the model's local gains over its range; robust='nominal' trusts the model")
    if kept_target is not None:
        notes.append(kept_target)
    if base is not None and spec.robust != "nominal" and ev.draws.size == 1:
        # the robust set is the nominal plant alone (a model with one gain across its range): the model
        # cannot say how wrong it is, so the tuned loop keeps at least the untuned design's margin
        ms0 = base[1].get("ms", math.nan)
        if math.isfinite(ms0) and (spec.max_ms is None or ms0 < spec.max_ms):
            notes.append(f"the model has one gain across its range, so the robust set is the nominal plant: "
                         f"the tuned loop keeps the untuned design's modulus margin (Ms <= {ms0:.3g})")
            spec = spec.model_copy(update={"max_ms": max(float(ms0), 1.0)})
            ev = _Evaluator(d, spec, space, seed, pid=False)
            base = _untuned(d, ev, space, scheduled)
    prog = progress if progress is not None else (_printer(search) if verbose else None)
    start = None if x0 is None else np.asarray(x0, float)
    best: DesignResult | None = None
    for sp_ in [space, *_other_forms(d, search, scheduled, form, structure, spec)]:
        e_ = ev if sp_ is space else _Evaluator(d, spec, sp_, seed, pid=False)
        x, hist, gens = _optimise(e_, sp_, optimizer=optimizer, popsize=popsize, max_iter=max_iter, seed=seed,
                                  progress=prog, x0=start if sp_ is space else None)
        res = _finish(e_, sp_, x, hist, gens, d, spec, seed, optimizer, t0, False)
        if best is None or _better(res, best):
            if best is not None:
                notes.append(f"the {_form_of(res)} form meets the spec better than the {_form_of(best)} form "
                             f"({spec.criterion.upper()} {res.cost:.4g} against {best.cost:.4g})")
            best = res
    assert best is not None
    best = _against_untuned(best, base, d, space, ev, spec, seed, optimizer, t0, notes)
    if base is not None and spec.robust == "nominal" and not best.kept_untuned:
        ms0, ms1 = base[1].get("ms", math.nan), best.figures.get("ms", math.nan)
        if math.isfinite(ms0) and ms1 > ms0 + 0.05 and ev._range_gains().size == 1:
            best.notes.append(
                f"scored on the model alone (robust='nominal'), one gain at its frozen points (a linear "
                f"model, or no range): the tuned loop spends the untuned design's margin (Ms {ms0:.3g} -> "
                f"{ms1:.3g}) on the model's word; the default (robust='auto': --robust worst --plants range) "
                "keeps it")
    if not best.feasible and raise_infeasible:
        _raise_infeasible(best, d)
    return best.controller, best


#: increase of the criterion over the untuned design (on the same robust set) beyond which the result
#: of :func:`tune` warns that meeting the spec (a constraint the untuned design misses) cost that much
MAX_LOSS = 0.10


def _untuned(d: Demonstrator, ev: _Evaluator, space: _Space,
             scheduled: bool) -> tuple[SDPPIDPlus, dict[str, float]] | None:
    """Score the target's own design (a controller file's, a demonstrator's, a model's automatic one).

    ``ev`` scores it on the same robust set and frozen points as the search; None when the design
    cannot be built with the search's options (e.g. a pole design for the linear PID+).
    """
    design = d.design
    if not scheduled:
        if not isinstance(design, LQ):
            return None
        design = dataclasses.replace(design, scheduled=False, frozen=design.frozen or _frozen_of(d))
    try:
        with np.errstate(all="ignore"):
            probe = space.build(space.x0)
            opts = {k: getattr(probe, k) for k in ("u_min", "u_max", "du_max", "u0", "y0", "form", "law",
                                                   "structure", "on_nonfinite", "reference_tau")
                    if hasattr(probe, k)}
            opts.update({k: v for k, v in d.controller_options.items() if k not in opts})
            ctrl = SDPPIDPlus(d.model, design, **opts)
    except (ValueError, ArithmeticError, np.linalg.LinAlgError, TypeError):
        return None
    one = dataclasses.replace(space, build=lambda x: copy.deepcopy(ctrl))
    saved = ev.space
    ev.space = one
    try:
        figs, ok = ev.simulate(space.x0[None])
    finally:
        ev.space = saved
    if not ok[0]:
        return None
    out = {k: float(v[0]) for k, v in figs.items()}
    out["violation"] = float(ev.violations(figs)[0])
    return ctrl, out


def _other_forms(d: Demonstrator, search: str, scheduled: bool, form: str | None, structure: str | None,
                 spec: Spec) -> list[_Space]:
    """Further search spaces when a robustness margin is asked of a first-order model (n = 1).

    The PID+ form's filtered-derivative state (Eq. 20) adds high-frequency gain that diagonal LQ
    weights cannot remove without slowing the loop (measured on the heat exchanger of issue 26: Ms 1.6
    at IAE 1 759 against 404 with the PI+ form); the PI+ form is searched too, and the better kept.
    """
    if form is not None or spec.max_ms is None or search not in ("lq", "lq-grouped") or int(d.model.n) != 1:
        return []
    own = d.controller_options.get("form") or "pid+"
    other = "pi+" if own == "pid+" else "pid+"
    try:
        return [_sdp_space(d, search, scheduled, other, structure)]
    except (ValueError, ArithmeticError):
        return []


def _form_of(res: DesignResult) -> str:
    f = getattr(res.controller, "form", None) or "pid+"
    return {"pid+": "PID+", "pi+": "PI+"}.get(f, str(f))


def _better(a: DesignResult, b: DesignResult) -> bool:
    """Deb's rule on two finished results: feasible before infeasible, then cost (or the violation)."""
    if a.feasible != b.feasible:
        return a.feasible
    if a.feasible:
        return a.cost < b.cost
    va = sum(max(-m["margin"], 0.0) / max(abs(m["limit"]), 1.0) for m in a.margins.values())
    vb = sum(max(-m["margin"], 0.0) / max(abs(m["limit"]), 1.0) for m in b.margins.values())
    return (va, a.cost) < (vb, b.cost)


def _against_untuned(best: DesignResult, base: tuple[SDPPIDPlus, dict[str, float]] | None, d: Demonstrator,
                     space: _Space, ev: _Evaluator, spec: Spec, seed: int, optimizer: str, t0: float,
                     notes: list[str]) -> DesignResult:
    """Hand back the better of the tuned and the untuned design, and say what the tuning cost.

    Both are scored on the same robust set (the worst or p95 over the plant set of ``spec``) and
    ranked by Deb's rule (meeting the spec first, then the criterion): the untuned design is kept
    when it ranks first (``kept_untuned``).  A tuned design that meets the spec the untuned one
    misses, at a criterion more than :data:`MAX_LOSS` above the untuned one's, is handed back with a
    note that says so (the constraint is the user's; the price is stated).
    """
    best.notes = notes
    if base is None:
        return best
    ctrl0, f0 = base
    c0, ms0 = f0.get(spec.criterion, math.nan), f0.get("ms", math.nan)
    feas0 = bool(f0["violation"] == 0.0 and not f0["diverged"] and math.isfinite(c0))
    best.untuned = {"cost": c0, "ms": ms0, "feasible": feas0}
    crit = spec.criterion.upper()
    if not math.isfinite(c0) or f0["diverged"]:
        return best
    ms1 = best.figures.get("ms", math.nan)
    loss = best.cost / c0 - 1.0 if math.isfinite(best.cost) else math.inf
    than = (f"{crit} {best.cost:.4g} against {c0:.4g} of the untuned design ({loss * 100:+.1f} %; "
            f"Ms {ms1:.3g} against {ms0:.3g})")
    v0 = f0["violation"]
    v1 = sum(max(-m["margin"], 0.0) / max(abs(m["limit"]), 1.0) for m in best.margins.values())
    untuned_first = (feas0 and not best.feasible) or (feas0 and best.feasible and c0 < best.cost) or (
        not feas0 and not best.feasible and (v0, c0) < (v1, best.cost))
    if not untuned_first and feas0 and ev.draws.size > 1:
        # the worst case of a robust set is one plant of it: a tuned design that wins there but loses to
        # the untuned one on another plant of the set (the nominal model included) trades a loss where the
        # model is most likely right for a gain where it is least; it is not handed back (measured on the
        # pH demonstrator's model: -21 % on the worst plant, +0.7 % on the model, +11 % on the pH plant)
        g1, g0 = (_plant_costs(d, c, spec, seed, ev.draws) for c in (best.controller, ctrl0))
        lost = [(g, a, b) for g, a, b in zip(ev.draws, g1, g0, strict=True)
                if math.isfinite(b) and not a <= b]
        if lost:
            untuned_first = True
            g, a, b = max(lost, key=lambda t: t[1] / t[2])
            than += (f"; but worse on {len(lost)} of the {ev.draws.size} plants of the robust set (actuator "
                     f"gain {g:.3g}: {crit} {a:.4g} against {b:.4g})")
    if not untuned_first:
        if loss > MAX_LOSS and not feas0:
            notes.append(f"{than}: the tuned design is worse than the untuned one by more than "
                         f"{MAX_LOSS:.0%}, the price of meeting the spec the untuned design misses "
                         f"({_missed(spec, f0)})")
        else:
            notes.append(than)
        return best
    one = dataclasses.replace(space, build=lambda x: copy.deepcopy(ctrl0),
                              describe=lambda x: {"design": "untuned (the target's own design)"})
    saved, ev.space = ev.space, one  # the robust re-simulation in _finish builds from ev.space
    try:
        kept = _finish(ev, one, space.x0, best.history, best.n_generations, d, spec, seed, optimizer, t0,
                       False)
    finally:
        ev.space = saved
    kept.controller, kept.x, kept.names = ctrl0, [], []
    kept.kept_untuned, kept.untuned = True, best.untuned
    notes.append(f"no tuned design did better than the untuned one on every plant of the robust set "
                 f"({than}): kept the untuned design")
    kept.notes = notes
    return kept


def _plant_costs(d: Demonstrator, ctrl: Any, spec: Spec, seed: int,
                 draws: NDArray[np.float64]) -> list[float]:
    """Return the criterion of ``ctrl`` on each plant of the robust set (actuator gain ``draws``)."""
    out = []
    for g in draws:
        c = copy.deepcopy(ctrl)
        with np.errstate(all="ignore"):
            f = spec_metrics(*_arr4(_run(d, c, seed, float(g))), band=spec.band, settle=spec.settle,
                             disturbance_start=_dstart(d), u_limits=(d.u_min, d.u_max),
                             tv_weight=spec.tv_weight)
        out.append(math.inf if f["diverged"][0] else float(f[spec.criterion][0]))
    return out


def _missed(spec: Spec, figs: Mapping[str, float]) -> str:
    m = _margins(spec, figs)
    bad = [f"{k} {v['value']:.4g} against {v['limit']:.4g}" for k, v in m.items() if v["margin"] < 0]
    return ", ".join(bad) or "it diverges"


def _raise_infeasible(res: DesignResult, d: Demonstrator) -> None:
    m = res.margins.get(res.binding or "", {})
    what = (f"{res.binding} = {m.get('value', math.nan):.4g} against {m.get('limit', math.nan):.4g}"
            if res.binding else "the closed loop diverges")
    extra = f" ({res.notes[-1]})" if res.notes else ""
    raise InfeasibleSpecError(
        f"spec infeasible on {d.name}: the closest {res.search} design ({_fmt_param(res.params)}) "
        f"misses {what}{extra}; relax that limit or change the search", res)


#: the search's Ms of a loop unstable on a given linearisation: this times the closed loop's spectral
#: radius (Deb's rule then ranks unstable candidates by how unstable they are, below every stable
#: one, inside deb_fitness's clip of the violation at 1e6; reported as inf)
_UNSTABLE_MS = 1e5


class _PlantMarginEvaluator(_Evaluator):
    """The PID evaluator whose Ms is judged on given plant linearisations (``tune_pid(margin_on=)``)."""

    def __init__(self, *args: Any, margin_on: Sequence[Any], **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.margin_on = list(margin_on)

    def ms(self, ctrl: Any, X: NDArray[np.float64]) -> NDArray[np.float64]:
        """Modulus margin of every PID candidate on the plant's own linearisations (the worst)."""
        from pidplus.control._margins import closed_loop, pid_controller, plant_margin

        D = self.draws.size
        p = ctrl._p
        out = np.ones(len(X))
        for i in range(len(X)):
            kp, ki, kd, tf = (float(np.ravel(p[n])[i * D]) for n in ("kp", "ki", "kd", "tf"))
            k = pid_controller(kp, ki, kd, tf, self.d.dt)
            rho = 0.0  # the largest spectral radius of the loops that are unstable
            for _, _, lin in self.margin_on:
                ms = plant_margin(lin, k)
                if math.isfinite(ms):
                    out[i] = max(out[i], ms)
                    continue
                with np.errstate(all="ignore"):
                    eig = np.abs(np.linalg.eigvals(closed_loop(lin, k)))
                rho = max(rho, float(np.max(eig)) if np.all(np.isfinite(eig)) else 1e6)
            if rho > 0.0:
                out[i] = _UNSTABLE_MS * max(rho, 1.0)
        return out


def tune_pid(
    target: Any,
    spec: Spec | Mapping[str, Any] | None = None,
    *,
    structure: str = "pid",
    scenario: Any = None,
    optimizer: str = "cma",
    popsize: int | None = None,
    max_iter: int = 40,
    seed: int = 0,
    x0: Sequence[float] | None = None,
    verbose: bool = False,
    progress: Callable[[dict[str, Any]], None] | None = None,
    raise_infeasible: bool = True,
    reading: str = "corrected",
    margin_on: Sequence[Any] | None = None,
) -> tuple[PID, DesignResult]:
    """Tune a discrete PID or PI to the same specification, plant and scenario as :func:`tune`.

    The search runs over log10 K, log10 Ti (and log10 Td, log10 N with tf = Td/N for a PID), starting
    from the best of the ZN/CHR rules tuned by simulated step and relay tests; the controller is
    :class:`pidplus.evaluation.baselines.PID` with the scenario's actuator limits, derivative on the
    measurement and back-calculation anti-windup with tt = dt/100 (the near-exact tracking of
    SDP-PID+'s integrator back-calculation).  All the population runs in one vectorised PID.

    Parameters
    ----------
    target : Demonstrator, str, SDPModel or Path
        As ``model`` of :func:`tune` (the plant is the scenario's).
    structure : {"pid", "pi"}
        A PID or a PI.
    margin_on : sequence of (u, y, (A, B, C, D)), optional
        Judge the modulus margin (the figure ``ms`` and the constraint ``max_ms``) on these
        linearisations instead of the scenario model's: e.g. the plant's own at its equilibria
        (:func:`pidplus.evaluation._plant_margins.plant_points`, ``ODEPlant.sampled_linearisation``),
        so that a PI tuned on a plant whose model is wrong holds its margin on the plant (issue 26).
        Ms is the worst over them, inf where a loop is unstable (:func:`pidplus.control.plant_margin`);
        the result's notes say so.

    Other Parameters
    ----------------
    spec, scenario, optimizer, popsize, max_iter, seed, x0, verbose, progress, raise_infeasible, reading
        As :func:`tune` (``x0`` defaults to the best of the rule tunings, as above).

    Returns
    -------
    (PID, DesignResult)
    """
    t0 = time.perf_counter()
    spec = spec if isinstance(spec, Spec) else Spec(**dict(spec or {}))
    d = _resolve(target, scenario, reading)
    spec = resolve_robust(spec, d, stated_plant=_stated_plant(target, scenario))
    space, _ = _pid_space(d, structure)
    ev = (_Evaluator(d, spec, space, seed, pid=True) if margin_on is None
          else _PlantMarginEvaluator(d, spec, space, seed, pid=True, margin_on=margin_on))
    if x0 is None:  # start from the best of the rule tunings (feasible and cheapest, else least violating)
        starts = np.array(space.starts)  # type: ignore[attr-defined]
        f, _, _ = ev.fitness(starts)
        x0 = starts[int(np.argmin(f))]
    prog = progress if progress is not None else (_printer(structure) if verbose else None)
    x, hist, gens = _optimise(ev, space, optimizer=optimizer, popsize=popsize, max_iter=max_iter, seed=seed,
                              progress=prog, x0=None if x0 is None else np.asarray(x0, float))
    res = _finish(ev, space, x, hist, gens, d, spec, seed, optimizer, t0,
                  raise_infeasible and margin_on is None)
    if margin_on is not None:
        if res.figures.get("ms", 0.0) >= _UNSTABLE_MS:  # the search's ranking value: report it as inf
            res.figures["ms"] = math.inf
            if "max_ms" in res.margins:
                res.margins["max_ms"].update(value=math.inf, margin=-math.inf)
        ys = ", ".join(f"{float(pt[1]):.4g}" for pt in margin_on)
        res.notes.append(f"Ms judged on the given linearisations (the plant's own), {len(margin_on)} "
                         f"equilibria at y = {ys}")
        if raise_infeasible and not res.feasible:
            _raise_infeasible(res, d)
    return res.controller, res


# ---------------------------------------------------------------------------------------------
# the fair comparison
# ---------------------------------------------------------------------------------------------
TUNED_SDP = "SDP-PID+ (tuned)"
#: the tuned SDP-PID+ run with its gains frozen at its design point (not re-tuned)
FROZEN_SDP = "SDP-PID+ (tuned, gains frozen)"


def _with_design(c: SDPPIDPlus, design: Any) -> SDPPIDPlus:
    """Return the same controller (model, limits, options) with another design."""
    opts = {k: getattr(c, k) for k in ("u_min", "u_max", "du_max", "u0", "y0", "form", "law", "structure",
                                       "reference_tau") if hasattr(c, k)}
    return SDPPIDPlus(c.model, design, **opts)


def _point_text(point: Mapping[str, float] | None) -> str:
    return ", ".join(f"{k} = {v:.4g}" for k, v in (point or {}).items()) or "the model's constants"
TUNED_LINEAR = "PID+ linear (tuned)"
OPT_PID = "PID (optimised)"
OPT_PI = "PI (optimised)"


@dataclass
class DesignComparison:
    """SDP-PID+ vs linear PID+ vs optimised PID/PI vs rule-tuned PID/PI, one spec, one scenario.

    Attributes
    ----------
    scenario : str
    spec : Spec
    table : list of dict
        One row per controller: ``controller``, ``how`` (tuned / rule), the criterion ``cost``,
        every :func:`spec_metrics` figure, ``meets_spec`` and the worst constraint ``binding``.
    results : dict of str to DesignResult
        The searches.
    best : str or None
        The controller that meets the spec with the lowest cost.
    """

    scenario: str
    spec: Spec
    table: list[dict[str, Any]]
    results: dict[str, DesignResult]
    runs: dict[str, Any]
    best: str | None
    demonstrator: Demonstrator

    def summary(self) -> str:
        """Format the table and the verdict as text."""
        cols = ["cost", "overshoot_pct", "band_after_rise_pct", "settling_time", "tv_u", "saturated_pct"]
        head = ["controller", self.spec.criterion.upper(), "OS %", "band %", "Ts (s)", "TV(u)", "sat %",
                "spec"]
        rows = [[r["controller"], *(f"{r[c]:.4g}" if r[c] is not None and math.isfinite(r[c]) else "n/a"
                                    for c in cols), "meets" if r["meets_spec"] else f"misses {r['binding']}"]
                for r in self.table]
        w = [max(len(x[i]) for x in [head, *rows]) for i in range(len(head))]
        out = [f"{self.scenario}: {_spec_text(self.spec)}"]
        out += ["  ".join(c.ljust(n) for c, n in zip(row, w, strict=True)) for row in [head, *rows]]
        out += ["", self.verdict()]
        return "\n".join(out)

    def verdict(self) -> str:
        """Which controller meets the spec best, and what the state dependence buys here."""
        rows = {r["controller"]: r for r in self.table}
        if self.best is None:
            return "No controller meets the spec on this scenario."
        crit = self.spec.criterion.upper()
        s = f"Best meeting the spec: {self.best} ({crit} {rows[self.best]['cost']:.4g})."
        a, b = rows.get(TUNED_SDP), rows.get(TUNED_LINEAR)
        if a and b and a["meets_spec"] and b["meets_spec"]:
            gain = (b["cost"] - a["cost"]) / b["cost"] * 100.0
            word = "pays" if gain > 5.0 else ("pays little" if gain > 1.0 else "does not pay")
            s += (f" Scheduling {word} here: the tuned SDP-PID+ is {abs(gain):.1f} % "
                  f"{'better' if gain >= 0 else 'worse'} than the tuned linear PID+ (the same search).")
        elif a and b and a["meets_spec"] and not b["meets_spec"]:
            s += " Scheduling pays here: only the SDP-PID+ (not the linear PID+) meets the spec."
        return s

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary."""
        return json_clean({"scenario": self.scenario, "spec": self.spec.model_dump(), "table": self.table,
                           "best": self.best, "verdict": self.verdict(),
                           "searches": {k: v.to_dict() for k, v in self.results.items()}})

    def plot(self) -> Any:
        """Plot the outputs and inputs of every controller (a matplotlib Figure)."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from pidplus.evaluation._plotting import time_axis

        d = self.demonstrator
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(11, 7), sharex=True, height_ratios=[3, 2])
        first = next(iter(self.runs.values()))
        t, xl = time_axis(first.t)
        a1.plot(t, first.r, "k:", label="setpoint")
        for label, res in self.runs.items():
            lw = 2.0 if label == TUNED_SDP else 1.0
            a1.plot(t, res.y, lw=lw, label=label)
            a2.step(t, res.u, where="post", lw=lw)
        a1.set_ylabel(d.y_label)
        a2.set_ylabel(d.u_label)
        a2.set_xlabel(xl)
        a1.legend(fontsize=7, loc="best")
        a1.set_title(f"{self.scenario}: all controllers tuned to one spec")
        fig.tight_layout()
        return fig


def _spec_text(spec: Spec) -> str:
    parts = [f"minimise {spec.criterion.upper()}"]
    parts += [f"{f} {lim:g}" for f, _, lim in spec.constraints()]
    if spec.robust != "nominal" and spec.plants == "range":
        parts.append(f"{spec.robust} over the model's local gains across its range")
    elif spec.robust != "nominal":
        parts.append(f"{spec.robust} over {spec.n_draws} actuator gains in {spec.gain_range}")
    return ", ".join(parts)


def compare_designs(
    target: Any,
    spec: Spec | Mapping[str, Any] | None = None,
    *,
    search: str = "lq",
    structure: str | None = None,
    pid: bool = True,
    rules: Sequence[str] = ("zn-step", "zn-ultimate", "chr-setpoint-0", "chr-setpoint-20", "chr-load-0"),
    optimizer: str = "cma",
    popsize: int | None = None,
    max_iter: int = 40,
    seed: int = 0,
    verbose: bool = False,
    reading: str = "corrected",
) -> DesignComparison:
    """Tune SDP-PID+, the linear PID+, a PID and a PI to one spec; score them with rule-tuned PIDs.

    The four tuned controllers are scored with the rule-tuned PIDs and PIs on one scenario.

    Every controller is simulated with :func:`pidplus.sim.simulate` on the scenario's plant, with the
    same noise sequence, and scored with :func:`spec_metrics`.  The linear PID+ is the same search
    with ``scheduled=False`` (gains frozen at the design's operating point); ``structure`` is passed
    to both SDP-PID+ searches (``"feedback"``: CAPTAIN's form).

    Returns
    -------
    DesignComparison
    """
    from pidplus.evaluation._comparison import tune_pids

    spec = spec if isinstance(spec, Spec) else Spec(**dict(spec or {}))
    d = _resolve(target, None, reading)
    spec = resolve_robust(spec, d, stated_plant=_stated_plant(target, None))
    kw: dict[str, Any] = {"optimizer": optimizer, "popsize": popsize, "max_iter": max_iter, "seed": seed,
                          "verbose": verbose, "raise_infeasible": False}
    results: dict[str, DesignResult] = {}
    ctrls: dict[str, Any] = {}
    how: dict[str, str] = {}
    frozen_sdp: Any = None
    frozen_how = ""
    for label, sched in ((TUNED_SDP, True), (TUNED_LINEAR, False)):
        c: Any
        c, r = tune(d, spec, search=search, scheduled=sched, structure=structure, **kw)
        results[label], ctrls[label], how[label] = r, c, f"{search} search"
        if sched and isinstance(getattr(c, "design", None), LQ):
            # the same tuned SDP-PID+ with its gains frozen at the design point: what the scheduling buys
            frozen_sdp = _with_design(c, dataclasses.replace(c.design, scheduled=False))
            frozen_how = f"{TUNED_SDP}, gains frozen at {_point_text(c.design.frozen)}"
    if pid:
        for label, st in ((OPT_PID, "pid"), (OPT_PI, "pi")):
            c, r = tune_pid(d, spec, structure=st, **kw)
            results[label], ctrls[label], how[label] = r, c, f"{st} search"
    if frozen_sdp is not None:
        ctrls[FROZEN_SDP], how[FROZEN_SDP] = frozen_sdp, frozen_how
    for ct in ("PID", "PI"):
        for tp in tune_pids(d, rules=list(rules), controller_type=ct):
            if tp.pid is not None:
                label = tp.label if ct == "PI" else f"{tp.label} PID"
                ctrls[label], how[label] = tp.pid, "rule"
    table: list[dict[str, Any]] = []
    runs: dict[str, Any] = {}
    for label, c in ctrls.items():
        res = _run(d, c, seed)
        runs[label] = res
        f = spec_metrics(res.t, res.r, res.y, res.u, band=spec.band, settle=spec.settle,
                         disturbance_start=_dstart(d), u_limits=(d.u_min, d.u_max), tv_weight=spec.tv_weight)
        figs = {k: float(v[0]) for k, v in f.items()}
        if label in results and spec.robust != "nominal":
            figs = dict(results[label].figures)
        mg = _margins(spec, figs)
        meets = all(m["margin"] >= 0 for m in mg.values()) and not figs["diverged"]
        worst = min(mg, key=lambda k: mg[k]["margin"] / max(abs(mg[k]["limit"]), 1.0), default=None)
        table.append({"controller": label, "how": how[label], "cost": figs[spec.criterion], **figs,
                      "meets_spec": bool(meets), "binding": worst})
    feas = [r for r in table if r["meets_spec"] and math.isfinite(r["cost"])]
    best = min(feas, key=lambda r: r["cost"])["controller"] if feas else None
    return DesignComparison(d.name, spec, table, results, runs, best, d)
