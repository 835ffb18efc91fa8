"""Generated C step of the reeling controller against ``SDPPIDPlus.step``, in the same run.

The generated double C (``pidplus.codegen``) is compiled with the test flags plus ``-O2`` into a
small harness that times ``reeling_step`` in a C loop (``clock_gettime``, no ctypes in the timed
loop) over the same measurement sequence that the Python controller steps through.  Goal:
<= 100 ns per step.  The two outputs are compared, so the timed code is the verified code.

Run: ``python bench/bench_codegen.py`` (``--kinds``: also the per-kind table -- the generated C step
of one case of each gain kind of tests/test_codegen_cases.py, n = 2, m = 1 or 2, timed the same way
in a C loop over one closed-loop reading sequence; ``--write`` records it in bench/README.md).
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
from pidplus.sim.plants import bitumen_tank, reeling_machine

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


KIND_HARNESS = HARNESS.replace("reeling", "NAME").replace("600.0", "0.5")

#: one case per gain kind (tests/test_codegen_cases.py): (label, make_case arguments)
KIND_CASES = [
    ("fixed (frozen P)", (11, 2, 1, 1, "fixed")),
    ("affine, one polynomial parameter (Eq. 30 fast path): the reeling demonstrator", "reeling"),
    ("affine, one polynomial parameter: the bitumen demonstrator", "bitumen"),
    ("affine, two tanh parameters", (12, 2, 1, 1, "affine")),
    ("lq (Eq. 30, g varies)", (13, 2, 1, 1, "lq")),
    ("riccati (per-sample Eq. 28)", (14, 2, 1, 1, "riccati")),
    ("place (Eqs. 31-35, per sample)", (15, 2, 1, 1, "place")),
    ("affine, m = 2 (per-sample Sylvester check)", (16, 2, 2, 1, "affine")),
]
BEGIN, END = "<!-- bench_codegen_kinds:begin -->", "<!-- bench_codegen_kinds:end -->"


def per_kind(n: int = 50_000, repeat: int = 5) -> list[dict]:
    """Generated double C step per gain kind, ns (best of ``repeat`` x ``n`` steps)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_codegen_cases import make_case

    cc = compiler()
    if cc is None:
        sys.exit("no C compiler")
    rows = []
    k = np.arange(n)
    ys = 0.5 + 0.3 * np.sin(k / 37.0) + 0.05 * np.sin(k * 1.3)  # a moving reading: the gains move
    for label, args in KIND_CASES:
        if isinstance(args, str):  # a demonstrator: its own operating range for the readings
            demo = reeling_machine() if args == "reeling" else bitumen_tank()
            ctrl, cname = demo.controller(), args
            lo, hi = (0.0, 900.0) if args == "reeling" else (140.0, 150.0)
            yk = lo + (hi - lo) * (0.5 + 0.4 * np.sin(k / 37.0))
        else:
            case = make_case(*args)
            ctrl, cname, yk = case.ctrl, case.name, ys
        with tempfile.TemporaryDirectory() as tmp:
            d = Path(tmp)
            generate(ctrl, "c", d, name="kc")
            (d / "main.c").write_text(KIND_HARNESS.replace("NAME", "kc"))
            yk.tofile(d / "y.bin")
            obj, exe = d / "kc.o", d / "bench"
            subprocess.run([cc, *[f for f in CFLAGS if f != "-fPIC"], "-c", "-o", str(obj), str(d / "kc.c")],
                           check=True)
            subprocess.run([cc, "-O2", "-o", str(exe), str(d / "main.c"), str(obj), "-I", str(d), "-lm"],
                           check=True)
            out = subprocess.run([str(exe), str(n), str(repeat), str(d / "y.bin")], check=True,
                                 capture_output=True, text=True).stdout.split()
        ctrl.reset(0.0, 0.0)
        for y in yk.tolist():
            last = ctrl.step(0.5, y)
        c_last = float(out[1])
        rel = abs(last - c_last) / max(abs(last), 1e-300)
        assert rel <= 1e-9, (label, last, c_last)  # the timed C computes what Python computes
        rows.append({"kind": label, "plan": ctrl.schedule.kind, "case": cname, "c_ns": float(out[0]),
                     "n_uncontrollable": ctrl.n_uncontrollable})
    return rows


def kinds_table(rows: list[dict]) -> str:
    load = os.getloadavg()
    lines = [BEGIN, "", f"Per gain kind (one case each of tests/test_codegen_cases.py, n = 2; {len(rows)} "
             f"builds, best of 5 x 50 000 steps; load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f} "
             "on 2 cores):", "",
             "| gain kind | case | generated C step |", "|---|---|---:|"]
    for r in rows:
        ns = r["c_ns"]
        lines.append(f"| {r['kind']} | {r['case']} | {ns:,.0f} ns |" if ns >= 100 else
                     f"| {r['kind']} | {r['case']} | {ns:.1f} ns |")
    lines += ["", END]
    return "\n".join(lines)


if __name__ == "__main__":
    if "--kinds" in sys.argv:
        text = kinds_table(per_kind())
        print(text)
        if "--write" in sys.argv:
            readme = Path(__file__).with_name("README.md")
            s = readme.read_text()
            if BEGIN in s:
                s = s[:s.index(BEGIN)] + text + s[s.index(END) + len(END):]
            else:
                anchor = "### Verilog datapath"
                s = s.replace(anchor, text + "\n\n" + anchor, 1)
            readme.write_text(s)
        sys.exit(0)
    res = main()
    load = os.getloadavg()
    print(f"generated C step: {res['c_ns']:.1f} ns; SDPPIDPlus.step: {res['python_ns']:.0f} ns; "
          f"C is {res['ratio']:.0f}x faster (goal <= 100 ns); load {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}")
