"""Monte Carlo robustness benchmark: serial vs local processes vs a Dask LocalCluster.

Runs :func:`pidplus.evaluation._montecarlo.robustness` on the reeling-machine loop (SDP-PID+, b3 = 150:230 and
a1 = ±10 %, the scenario stretched to ``--samples`` samples) with the same seed on the three
backends, checks that the three summaries are identical, and prints a table of wall time, draws/s
and speed-up over the serial run.

The process run includes starting its pool (forkserver, one import of pidplus); the Dask cluster is
started before the timed run (its start-up time is printed separately), as a cluster would be
running already in practice.

Usage::

    python bench/bench_montecarlo.py                      # 10 000 draws x 1 000 samples
    python bench/bench_montecarlo.py --draws 2000 --repeat 3
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from pidplus.evaluation._montecarlo import robustness

RANGES = "b3=150:230,a1=±10%"


def _run(label: str, repeat: int, **kw) -> tuple[float, dict, object]:
    best = float("inf")
    res = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        res = robustness("reeling", **kw)
        best = min(best, time.perf_counter() - t0)
    print(f"  {label}: {best:.2f} s", flush=True)
    return best, res.summary(), res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=10_000)
    ap.add_argument("--samples", type=int, default=1_000)
    ap.add_argument("--chunk", type=int, default=1_000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=1, help="best of N runs per backend")
    args = ap.parse_args()

    common = dict(draws=args.draws, samples=args.samples, chunk=args.chunk, seed=args.seed, ranges=RANGES,
                  progress=False)
    print(f"pidplus Monte Carlo benchmark: reeling machine, {args.draws} draws x {args.samples} samples, "
          f"chunk {args.chunk}, {args.workers} workers")
    print(f"python {platform.python_version()}, numpy {np.__version__}, {os.cpu_count()} CPUs, "
          f"{platform.processor() or platform.machine()}")
    rows = []
    t_serial, s_serial, r0 = _run("serial", args.repeat, scheduler="serial", **common)
    rows.append(("serial", 1, t_serial, s_serial))
    t_proc, s_proc, _ = _run("processes", args.repeat, scheduler="processes", workers=args.workers, **common)
    rows.append(("processes (ProcessPoolExecutor)", args.workers, t_proc, s_proc))

    from dask.distributed import Client, LocalCluster

    t0 = time.perf_counter()
    with LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster, Client(cluster) as client:
        t_start = time.perf_counter() - t0
        print(f"  (Dask LocalCluster start-up: {t_start:.2f} s, not included below)")
        t_dask, s_dask, _ = _run("dask", args.repeat, scheduler=client, **common)
    rows.append(("Dask LocalCluster", args.workers, t_dask, s_dask))

    same = all(json.dumps(s, sort_keys=True) == json.dumps(s_serial, sort_keys=True) for *_, s in rows)
    print()
    print(f"{'backend':<34}{'workers':>8}{'time (s)':>10}{'draws/s':>10}{'speed-up':>10}")
    for name, w, t, _ in rows:
        print(f"{name:<34}{w:>8}{t:>10.2f}{args.draws / t:>10.0f}{t_serial / t:>10.2f}")
    print()
    print(f"summaries identical across backends: {same}")
    s = s_serial
    print(f"stable {100 * s['stable_fraction']:.2f} %, in band {100 * s['in_band_fraction']:.2f} %, "
          f"IAE p5/p50/p95 {s['iae']['p5']:.0f}/{s['iae']['p50']:.0f}/{s['iae']['p95']:.0f} "
          f"(nominal {s['nominal']['iae']:.0f})")
    if not same:
        raise SystemExit("summaries differ between backends")


if __name__ == "__main__":
    main()
