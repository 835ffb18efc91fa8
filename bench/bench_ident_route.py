"""Benchmark: the SDP identification route against the linear route on 3 000 samples (issue 17 item 7).

Run ``python bench/bench_ident_route.py`` (one run; the machine is shared). A simulated SDP plant
(Eq. 3 with a1 depending on y[k-1], {2, 1, 1} with an offset, 3 000 samples, 5 % noise):

* **linear route** - what ``pidplus identify --search n=2,m=1,delay=1`` computes: the structure
  search of that triad ranked by blocked cross-validation (``search(criterion="cv")``: 3 SRIV fits),
  the SRIV model, the frozen-model checks and the validation figure;
* **SDP route** - what ``pidplus identify --sdp "a1=y[k-1],a2=y[k-1],b1=const"`` computes:
  ``sdp()`` (KF/FIS back-fitting with ML NVRs) and ``fit()`` with its defaults (the linear floor,
  the forms by blocked cross-validation, refinement on the simulation error, checks).

Prints both wall times, their ratio and the machine load (``os.getloadavg``); pass ``--profile``
to print the SDP route's 25 most expensive functions (cProfile, cumulative).
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

from pidplus import SDPModel
from pidplus.ident import check_model, data_bounds, fit, sdp, search, sriv, validate

N = 3_000


def record(n_obs: int = N) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(7)
    true = SDPModel(a=["-1.3 + 0.05*y[k-1]", 0.4], b=[0.3], delay=1, offset=0.2)
    u = np.repeat(rng.uniform(0.0, 2.0, n_obs // 20 + 1), 20)[:n_obs]
    y = true.simulate(u, y0=[0.0, 0.0])
    return u, y + 0.05 * np.std(y) * rng.standard_normal(n_obs)


def linear_route(u: np.ndarray, y: np.ndarray) -> float:
    table = search(u, y, n=[2], m=[1], delay=[1], criterion="cv", offset=True, n_jobs=1, progress=False)
    best = table.iloc[0]
    res = sriv(u, y, int(best.n), int(best.m), int(best.delay), offset=True, warn=False)
    model = res.to_model()
    check_model(model, data_bounds(u, y), n_obs=y.size)
    return validate(model, u, y).rms


def sdp_route(u: np.ndarray, y: np.ndarray) -> float:
    res = sdp(u, y, (2, 1, 1), states={"a1": "y[k-1]", "a2": "y[k-1]"}, offset=True)
    model = fit(res)
    return validate(model, u, y).rms


def main() -> None:
    u, y = record()
    sdp_route(u[:400], y[:400])  # numba compilation outside the timing (both routes use it)
    linear_route(u[:400], y[:400])
    print(f"load average before: {os.getloadavg()}")
    t0 = time.perf_counter()
    rms_lin = linear_route(u, y)
    t_lin = time.perf_counter() - t0
    t0 = time.perf_counter()
    rms_sdp = sdp_route(u, y)
    t_sdp = time.perf_counter() - t0
    print(f"load average after: {os.getloadavg()}")
    print(f"linear route: {t_lin:.3f} s (RMS {rms_lin:.4g}); SDP route: {t_sdp:.3f} s (RMS {rms_sdp:.4g})")
    print(f"SDP / linear: {t_sdp / t_lin:.2f}x  (goal <= 5x)")
    if "--profile" in sys.argv:
        import cProfile
        import pstats

        prof = cProfile.Profile()
        prof.enable()
        sdp_route(u, y)
        prof.disable()
        pstats.Stats(prof).sort_stats("cumulative").print_stats(25)


if __name__ == "__main__":
    main()
