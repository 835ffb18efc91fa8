"""Generated C step of the reeling controller against ``SDPPIDPlus.step``, in the same run.

The generated double C (``pidplus.codegen``) is compiled with the test flags plus ``-O2`` into a
small harness that times ``reeling_step`` in a C loop (``clock_gettime``, no ctypes in the timed
loop) over the same measurement sequence that the Python controller steps through.  Goal:
<= 100 ns per step.  The two outputs are compared, so the timed code is the verified code.

Run: ``python bench/bench_codegen.py``.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import timeit
from pathlib import Path

import numpy as np

from pidplus.codegen import generate
from pidplus.codegen._build import CFLAGS, compiler
from pidplus.sim.plants import reeling_machine

HARNESS = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "reeling.h"
int main(int argc, char **argv) {
    int n = atoi(argv[1]), reps = atoi(argv[2]), i, k;
    double *y = malloc(sizeof(double) * n), best = 1e300, t, chk = 0;
    reeling_state s;
    struct timespec a, b;
    FILE *f = fopen(argv[3], "rb");
    if (!f || fread(y, sizeof(double), n, f) != (size_t)n) return 1;
    fclose(f);
    for (k = 0; k < reps; ++k) {
        reeling_init(&s, 0.0, 0.0);
        clock_gettime(CLOCK_MONOTONIC, &a);
        for (i = 0; i < n; ++i) chk += reeling_step(&s, 600.0, y[i]);
        clock_gettime(CLOCK_MONOTONIC, &b);
        t = (b.tv_sec - a.tv_sec) * 1e9 + (b.tv_nsec - a.tv_nsec);
        if (t < best) best = t;
    }
    reeling_init(&s, 0.0, 0.0);
    for (i = 0; i < n; ++i) chk = reeling_step(&s, 600.0, y[i]);
    printf("%.3f %.17g\n", best / n, chk);
    free(y);
    return 0;
}
"""


def main(n: int = 200_000, repeat: int = 7) -> dict[str, float]:
    cc = compiler()
    if cc is None:
        sys.exit("no C compiler")
    ctrl = reeling_machine().controller()
    ys = np.random.default_rng(0).uniform(0, 900, n)
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        generate(ctrl, "c", d, name="reeling")
        (d / "main.c").write_text(HARNESS)
        ys.tofile(d / "y.bin")
        exe = d / "bench"
        # the generated source with the flags; the harness (stdio, time) separately
        obj = d / "reeling.o"
        subprocess.run([cc, *[f for f in CFLAGS if f != "-fPIC"], "-c", "-o", str(obj), str(d / "reeling.c")],
                       check=True)
        subprocess.run([cc, "-O2", "-o", str(exe), str(d / "main.c"), str(obj), "-I", str(d), "-lm"],
                       check=True)
        out = subprocess.run([str(exe), str(n), str(repeat), str(d / "y.bin")], check=True,
                             capture_output=True, text=True).stdout.split()
    c_ns, c_last = float(out[0]), float(out[1])
    yl = ys.tolist()
    m = min(n, 20_000)

    def run_py() -> None:
        ctrl.reset()
        for y in yl[:m]:
            ctrl.step(600.0, y)

    py_ns = min(timeit.repeat(run_py, number=1, repeat=repeat)) / m * 1e9
    ctrl.reset()
    for y in yl:
        last = ctrl.step(600.0, y)
    assert last == c_last, (last, c_last)  # the timed C computes what Python computes
    return {"c_ns": c_ns, "python_ns": py_ns, "ratio": py_ns / c_ns}


if __name__ == "__main__":
    res = main()
    load = os.getloadavg()
    print(f"generated C step: {res['c_ns']:.1f} ns; SDPPIDPlus.step: {res['python_ns']:.0f} ns; "
          f"C is {res['ratio']:.0f}x faster (goal <= 100 ns); load {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}")
