"""Design-search speed: ``pidplus.tune`` on the bitumen scenario (450 samples, 5 LQ weights).

1. Tuning to convergence (CMA-ES stopping rules, at most 150 generations) with the spec "no
   overshoot, inside the +/-5 % band after the rise".  Goal: under 60 s.
2. Evaluations per second of the batch population (one ``simulate_batch`` per generation, every
   candidate a run) against evaluating the *same candidates* one by one with ``simulate`` (design,
   simulate, score), measured in the same run.

Run: ``python bench/bench_tune.py`` (``--quick``: 30 generations).
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

from pidplus.evaluation._tune import Spec, _blas_single_thread, _Evaluator, _sdp_space, spec_metrics, tune
from pidplus.sim import plants, simulate


def bench(max_iter: int) -> dict[str, float]:
    spec = Spec.no_overshoot()
    t0 = time.perf_counter()
    _, res = tune("bitumen", spec, max_iter=max_iter, seed=0)
    total = time.perf_counter() - t0
    d = plants.bitumen_tank()
    space = _sdp_space(d, "lq", True, None)
    X = space.lo + np.random.default_rng(1).uniform(0, 1, (48, 5)) * (space.hi - space.lo)
    ev = _Evaluator(d, spec, space, 0, pid=False)
    with _blas_single_thread():
        ev.fitness(X[:4])  # warm-up
        t1 = time.perf_counter()
        for S in np.split(X, 6):  # generations of 8, as CMA-ES's default population for 5 weights
            ev.fitness(S)
        batch = (time.perf_counter() - t1) / len(X)
        t1 = time.perf_counter()
        for S in np.split(X, 2):  # generations of 24
            ev.fitness(S)
        batch24 = (time.perf_counter() - t1) / len(X)
        t2 = time.perf_counter()
        iae_one = []
        for x in X:
            try:
                c = space.build(x)
            except ValueError:
                iae_one.append(np.nan)
                continue
            r = simulate(d.plant, c, d.r, y0=d.y0, u0=d.u0, d_out=d.d_out, d_in=d.d_in, seed=0)
            iae_one.append(spec_metrics(r.t, r.r, r.y, r.u, disturbance_start=240)["iae"][0])
        one = (time.perf_counter() - t2) / len(X)
    figs, _ = ev.simulate(X)
    agree = np.nanmax(np.abs(figs["iae"] - np.array(iae_one)) / np.array(iae_one))
    return {"total_s": total, "n_evals": res.n_evals, "generations": res.n_generations,
            "search_s": res.elapsed_s, "evals_per_s_search": res.evals_per_s,
            "batch_eval_ms": batch * 1e3, "batch24_eval_ms": batch24 * 1e3, "one_eval_ms": one * 1e3,
            "ratio": one / batch, "ratio24": one / batch24,
            "iae": res.cost, "feasible": res.feasible, "iae_rel_agreement": float(agree)}


if __name__ == "__main__":
    quick = "--quick" in sys.argv
    print(f"load: {os.getloadavg()}")
    out = bench(30 if quick else 150)
    for k, v in out.items():
        print(f"{k:22s} {v:.6g}" if isinstance(v, float) else f"{k:22s} {v}")
