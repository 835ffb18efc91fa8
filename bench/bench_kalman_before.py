"""``dlr`` and ``loglik`` now against an earlier tree's ``_kalman`` module, in one process.

The earlier ``src/pidplus/ident/_kalman.py`` (default: before the shared forward pass and the
scalar dispatch, commit d77ef5b) is taken with ``git show`` and imported under another name, so
both versions run on the same arrays in the same interpreter: first a bit-identity check over
RW/IRW, k = 1-3, 1 % missing samples and unequal spacing; then best of 5 interleaved repeats
(after one warm-up each) of ``dlr`` and ``loglik`` on 10^5 samples.

    python bench/bench_kalman_before.py [--rev d77ef5b]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _before import load_module


def load_old(rev: str, folder: str):
    return load_module(rev, "src/pidplus/ident/_kalman.py", "kalman_before", folder)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rev", default="d77ef5b")
    args = ap.parse_args()
    from pidplus.ident import _kalman as new

    print(f"start: load average {os.getloadavg()}")
    with tempfile.TemporaryDirectory() as tmp:
        old = load_old(args.rev, tmp)
        rng = np.random.default_rng(1)
        N = 10**5
        worst = 0.0
        for k, tvp in [(1, "RW"), (2, "RW"), (3, "RW"), (1, "IRW"), (2, ["RW", "IRW"])]:
            X = rng.normal(size=(N, k))
            y = (X * np.cumsum(rng.normal(scale=0.01, size=(N, k)), 0)).sum(1) + 0.1 * rng.normal(size=N)
            y[rng.random(N) < 0.01] = np.nan
            h = np.abs(rng.normal(size=N))
            h[::7] = 0.0
            for spacing in (None, h):
                r0, r1 = old.dlr(X, y, 0.01, tvp, spacing=spacing), new.dlr(X, y, 0.01, tvp, spacing=spacing)
                for att in ("states_smoothed", "states_filtered", "Pn_smoothed", "innovations"):
                    a, b = getattr(r0, att), getattr(r1, att)
                    assert np.array_equal(np.isnan(a), np.isnan(b)), att
                    worst = max(worst, float(np.nanmax(np.abs(a - b))))
                l0 = old.loglik(X, y, 0.01, tvp, spacing=spacing)
                l1 = new.loglik(X, y, 0.01, tvp, spacing=spacing)
                worst = max(worst, abs(l0 - l1))
        print(f"max |difference| over every output: {worst:.1e}")
        print("| k | dlr before | dlr now | loglik before | loglik now |")
        print("|---|---|---|---|---|")
        for k in (1, 2, 3):
            X = rng.normal(size=(N, k))
            y = X.sum(1) + rng.normal(size=N)
            t: dict[str, list[tuple[float, float]]] = {"old": [], "new": []}
            for rep in range(6):  # the first round is the warm-up (compile or cache load) of both
                for name, mod in (("old", old), ("new", new)):
                    t0 = time.perf_counter()
                    mod.dlr(X, y, 0.01)
                    t1 = time.perf_counter()
                    mod.loglik(X, y, 0.01)
                    t2 = time.perf_counter()
                    if rep:
                        t[name].append((t1 - t0, t2 - t1))
            o, n = np.min(t["old"], 0) * 1e3, np.min(t["new"], 0) * 1e3
            print(f"| {k} | {o[0]:.2f} ms | {n[0]:.2f} ms | {o[1]:.2f} ms | {n[1]:.2f} ms |")
    print(f"end: load average {os.getloadavg()}")


if __name__ == "__main__":
    main()
