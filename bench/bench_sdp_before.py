"""``sdp`` now against an earlier tree's ``_sdp`` module, in one process (issue 11, item 3).

The earlier ``src/pidplus/ident/_sdp.py`` (default: commit c2aadf4, before the lean inner sweeps)
is taken with ``git show`` and imported under another name (it uses today's ``_kalman``, whose
``dlr`` is unchanged), so both run on the same data in the same interpreter.  The data are
bench_sdp.py's: the reeling machine of Eq. (40) with an offset, three SDPs on 10^4 samples
(``a1(u[k-2])``, ``b3(y[k-1])``, ``offset(y[k-1])``), plus two smaller cases (state spacing; two
SDPs).  First the estimates are compared (series, standard errors, edf, R_T^2: the largest
difference is printed; the goal is 1e-8), then best of 5 interleaved repeats after one warm-up each.

    python bench/bench_sdp_before.py [--rev c2aadf4] [--n 10000]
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
from bench_sdp import reeling

STATES = {"a1": "u[k-2]", "b3": "y[k-1]", "offset": "y[k-1]"}


def load_old(rev: str, folder: str):
    return load_module(rev, "src/pidplus/ident/_sdp.py", "sdp_before", folder)


def largest_difference(a, b) -> float:
    worst = abs(a.rt2 - b.rt2)
    for nm, pa in a.params.items():
        pb = b.params[nm]
        worst = max(worst, float(np.nanmax(np.abs(np.asarray(pa.series) - np.asarray(pb.series)))))
        if pa.se is not None:
            worst = max(worst, float(np.nanmax(np.abs(np.asarray(pa.se) - np.asarray(pb.se)))))
        worst = max(worst, abs(pa.edf - pb.edf))
    return worst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rev", default="c2aadf4")
    ap.add_argument("--n", type=int, default=10_000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    from pidplus.ident._sdp import sdp as new_sdp

    print(f"start: load average {os.getloadavg()} ({os.cpu_count()} CPUs)")
    with tempfile.TemporaryDirectory() as tmp:
        old_sdp = load_old(args.rev, tmp).sdp
        cases = [
            ("3 SDPs (bench_sdp.py)", reeling(args.n), dict(states=STATES, offset=True)),
            ("2 SDPs, state spacing, 3 000 samples", reeling(3000, 1),
             dict(states={"a1": "u[k-2]", "b3": "y[k-1]"}, offset=True, spacing="state")),
            ("1 SDP, 2 000 samples", reeling(2000, 2), dict(states={"a1": "y[k-1]"})),
        ]
        for name, (u, y), kw in cases:
            a, b = old_sdp(u, y, (1, 1, 3), **kw), new_sdp(u, y, (1, 1, 3), **kw)
            print(f"{name}: largest |difference| of the estimates, standard errors, edf and R_T^2: "
                  f"{largest_difference(a, b):.1e}; passes {a.passes} / {b.passes}")
        (u, y), kw = cases[0][1], cases[0][2]
        t_old = t_new = float("inf")
        for _ in range(args.repeat):  # interleaved: both see the same machine load
            t0 = time.perf_counter()
            old_sdp(u, y, (1, 1, 3), **kw)
            t1 = time.perf_counter()
            new_sdp(u, y, (1, 1, 3), **kw)
            t2 = time.perf_counter()
            t_old, t_new = min(t_old, t1 - t0), min(t_new, t2 - t1)
    print(f"\nsdp, {cases[0][0]}, N = {args.n}, best of {args.repeat}: before ({args.rev}) {t_old:.3f} s, "
          f"now {t_new:.3f} s: {t_old / t_new:.2f}x faster (goal >= 2x)")
    print(f"end: load average {os.getloadavg()}")


if __name__ == "__main__":
    main()
