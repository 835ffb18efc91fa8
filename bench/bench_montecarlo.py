"""Monte Carlo robustness benchmark: serial vs the batch kernel vs local processes vs Dask.

Runs :func:`pidplus.evaluation._montecarlo.robustness` on the reeling-machine loop (SDP-PID+,
b3 = 150:230 and a1 = ±10 %, the scenario stretched to ``--samples`` samples) with the same seed,
and in the same run:

* **batch kernel**: one ``simulate_batch`` (compiled kernel, metrics only) of the perturbed plants
  of all the draws at once -- the floor the serial Monte Carlo is compared with (goal: serial
  <= 2x this time);
* **serial**, **local processes** (``ProcessPoolExecutor``, forkserver) and a **Dask LocalCluster**
  (127.0.0.1), each with its pool start-up measured separately (start the pool, run one study of
  1 000 draws x 1 000 samples on every worker so that the imports and the kernel the timed chunks
  run are loaded from numba's cache) and stated in its row:
  "compute" is the study on the warm pool, "total" adds the start-up.

The summaries of all backends are checked to be identical.  Every timed side runs ``--repeat``
times (best of), after the same warm-up.  The machine's load is printed before and after.

Usage::

    python bench/bench_montecarlo.py                          # 100 000 draws x 1 000 samples
    python bench/bench_montecarlo.py --draws 20000 --repeat 2
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import math
import os
import platform
import time

import numpy as np

from pidplus import simulate_batch
from pidplus.evaluation._montecarlo import (
    Perturbation,
    _mp_context,
    _single_threaded_children,
    _stretch,
    parse_ranges,
    robustness,
)
from pidplus.sim.plants import reeling_machine

RANGES = "b3=150:230,a1=±10%"


def load() -> str:
    a, b, c = os.getloadavg()
    return f"load average {a:.2f}, {b:.2f}, {c:.2f} ({os.cpu_count()} CPUs)"


def _best(fn, repeat: int):
    out, res = math.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        res = fn()
        out = min(out, time.perf_counter() - t0)
    return out, res


def _warm(_: int) -> int:
    # 1 000 draws x 1 000 samples: the chunks of the timed studies run the kernel specialised to this
    # loop (from 10^6 loop-samples on), so the warm-up compiles or loads that one
    robustness("reeling", draws=1000, chunk=1000, samples=1000, ranges=RANGES, scheduler="serial",
               progress=False)
    return os.getpid()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=100_000)
    ap.add_argument("--samples", type=int, default=1_000)
    ap.add_argument("--chunk", type=int, default=10_000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=1, help="best of N runs per side")
    ap.add_argument("--no-dask", action="store_true")
    args = ap.parse_args()
    common = dict(draws=args.draws, samples=args.samples, chunk=args.chunk, seed=args.seed, ranges=RANGES,
                  progress=False)
    print(f"pidplus Monte Carlo benchmark: reeling machine, {args.draws} draws x {args.samples} samples, "
          f"chunk {args.chunk}, {args.workers} workers")
    print(f"python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}")
    print(f"start: {load()}")
    _warm(0)  # the same warm-up for every side: imports and the numba cache of this process

    # the batch kernel on the same loops (all draws' plants in one call, metrics only)
    d = reeling_machine()
    pert = Perturbation(d.plant, ranges=parse_ranges(RANGES, d.plant))
    cols = pert.draw(np.random.default_rng(args.seed), args.draws)
    plant = pert.plant(cols)
    r, d_out, d_in = (_stretch(x, args.samples) for x in (d.r, d.d_out, d.d_in))
    ctrl = d.controller()

    def batch():
        return simulate_batch(plant, ctrl, r, args.draws, y0=d.y0, u0=d.u0, d_out=d_out, d_in=d_in,
                              noise_std=d.noise_std, seed=1, traces=False)

    batch()  # its warm-up: the specialised kernel of this call (metrics only, no envelope)
    t_batch, bres = _best(batch, args.repeat)
    print(f"  batch kernel ({bres.info['engine']}): {t_batch:.2f} s", flush=True)
    rows = [("batch kernel, one simulate_batch, metrics only", 1, 0.0, t_batch, None)]

    t_serial, res = _best(lambda: robustness("reeling", scheduler="serial", **common), args.repeat)
    print(f"  serial: {t_serial:.2f} s (engine {res.engine})", flush=True)
    s_serial = res.to_dict()
    rows.append(("serial robustness()", 1, 0.0, t_serial, s_serial))

    with _single_threaded_children():
        t0 = time.perf_counter()
        ex = cf.ProcessPoolExecutor(max_workers=args.workers, mp_context=_mp_context())
        pids = set(ex.map(_warm, range(4 * args.workers)))
        t_pool = time.perf_counter() - t0
    try:
        print(f"  process pool start-up (forkserver, {len(pids)} worker(s) warmed): {t_pool:.2f} s",
              flush=True)
        t_proc, rp = _best(lambda: robustness("reeling", scheduler=ex, **common), args.repeat)
        print(f"  processes: {t_proc:.2f} s", flush=True)
        rows.append(("local processes (ProcessPoolExecutor)", args.workers, t_pool, t_proc, rp.to_dict()))
    finally:
        ex.shutdown()

    if not args.no_dask:
        from dask.distributed import Client, LocalCluster

        t0 = time.perf_counter()
        with _single_threaded_children():  # as robustness(scheduler="dask") starts its workers
            cluster = LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True,
                                   host="127.0.0.1", dashboard_address=None)
        with cluster, Client(cluster) as client:
            client.run(_warm, 0)
            t_start = time.perf_counter() - t0
            print(f"  Dask LocalCluster start-up (workers warmed): {t_start:.2f} s", flush=True)
            t_dask, rd = _best(lambda: robustness("reeling", scheduler=client, **common), args.repeat)
            print(f"  dask: {t_dask:.2f} s", flush=True)
        rows.append(("Dask LocalCluster (127.0.0.1)", args.workers, t_start, t_dask, rd.to_dict()))

    ref = json.dumps(s_serial, sort_keys=True)
    same = all(s is None or json.dumps(s, sort_keys=True) == ref for *_, s in rows)
    print()
    print("| side | workers | pool start-up | compute | total | draws/s (compute) | vs serial (compute) | "
          "vs serial (total) | vs batch kernel |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name, w, ts, t, _ in rows:
        print(f"| {name} | {w} | {ts:.2f} s | {t:.2f} s | {ts + t:.2f} s | {args.draws / t:.0f} | "
              f"{t_serial / t:.2f}x | {t_serial / (ts + t):.2f}x | {t / t_batch:.2f}x |")
    print()
    print(f"summaries identical across backends: {same}")
    s = s_serial
    print(f"stable {100 * s['stable_fraction']:.2f} %, in band {100 * s['in_band_fraction']:.2f} %, "
          f"IAE p5/p50/p95 {s['iae']['p5']:.0f}/{s['iae']['p50']:.0f}/{s['iae']['p95']:.0f} "
          f"(nominal {s['nominal']['iae']:.0f})")
    print(f"end: {load()}")
    if not same:
        raise SystemExit("summaries differ between backends")


if __name__ == "__main__":
    main()
