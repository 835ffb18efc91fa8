"""First compilation and cached load of the specialised batch kernel (pidplus.sim._kernel_src).

Each measurement runs in a fresh Python process with ``PIDPLUS_CACHE`` set to a new temporary
directory: the first ``simulate_batch`` there compiles the reeling loop's kernel (traces, and
metrics only), a second process loads the same kernels from numba's cache.  The figure is the
time of that first call less the time of a second call in the same process (the run itself).

Usage::

    python bench/bench_kernel_compile.py
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile

CHILD = r"""
import json, time
import numpy as np
from pidplus import simulate_batch
from pidplus.sim.plants import reeling_machine
d = reeling_machine(); ctrl = d.controller()
r = np.r_[np.zeros(10), 700.0 * np.ones(990)]
out = {}
for name, kw in (("traces", {}), ("metrics", {"traces": False})):
    t0 = time.perf_counter(); res = simulate_batch(d.plant, ctrl, r, 1000, **kw); t1 = time.perf_counter()
    simulate_batch(d.plant, ctrl, r, 1000, **kw); t2 = time.perf_counter()
    out[name] = (t1 - t0) - (t2 - t1)
print(json.dumps(out))
"""


def child(cache: str) -> dict[str, float]:
    env = dict(os.environ, PIDPLUS_CACHE=cache, PIDPLUS_KERNEL="specialised")
    done = subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    print(f"load average {os.getloadavg()[0]:.2f} ({os.cpu_count()} CPUs)")
    with tempfile.TemporaryDirectory() as cache:
        first = child(cache)
        again = child(cache)
    print("| kernel | first compilation | load from numba's cache |")
    print("|---|---|---|")
    for name in first:
        print(f"| reeling, {name} | {first[name]:.2f} s | {again[name] * 1e3:.0f} ms |")


if __name__ == "__main__":
    main()
