"""``SDPPIDPlus.step`` now and in an earlier tree, each as a ratio to simple-pid in the same process.

The earlier tree (default: the commit before the issue-7 layout, whose step issue 7 must not be
slower than) is extracted with ``git archive`` into a temporary folder; the two trees are measured
alternately in fresh interpreters, each against simple-pid's ``PID.__call__`` on the same readings
(same protocol on both sides: one warm-up, best of 9 interleaved repeats of 4 000 steps).  Only
the ratios are comparable between the trees (each is measured against its own simple-pid run).

    python bench/bench_step_before.py [--rev REV] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, math, time
import numpy as np
from simple_pid import PID
try:
    from pidplus.sim.plants import bitumen_tank, reeling_machine
except ImportError:  # the flat layout before issue 7
    from pidplus.plants import bitumen_tank, reeling_machine
out = {}
for which, sat in [("reeling", False), ("reeling", True), ("bitumen", False), ("bitumen", True)]:
    d = reeling_machine() if which == "reeling" else bitumen_tank()
    ctrl = d.controller()
    sp = 600.0 if which == "reeling" else 160.0
    centre = sp if not sat else d.y0 + 0.2 * (sp - d.y0)
    ys = (centre + np.random.default_rng(0).normal(0.0, 0.002 * abs(sp), 4000)).tolist()
    pid = PID(0.004, 0.003, 0.0, setpoint=sp, sample_time=None, output_limits=(d.u_min, d.u_max))
    def run_sdp():
        ctrl.reset(); step = ctrl.step
        for y in ys: step(sp, y)
    def run_pid():
        pid.reset()
        for y in ys: pid(y, dt=d.dt)
    run_sdp(); run_pid()
    ts, tp = math.inf, math.inf
    for _ in range(9):
        t0 = time.perf_counter(); run_sdp(); t1 = time.perf_counter(); run_pid(); t2 = time.perf_counter()
        ts, tp = min(ts, t1 - t0), min(tp, t2 - t1)
    out[f"{which} {'saturating' if sat else 'tracking'}"] = [ts / 4000 * 1e6, tp / 4000 * 1e6]
print(json.dumps(out))
"""


def measure(src: Path) -> dict[str, list[float]]:
    env = dict(os.environ, PYTHONPATH=str(src))
    res = subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True, text=True,
                         check=True, cwd=tempfile.gettempdir())
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rev", default="09d7e23~1", help="the earlier tree (default: before issue 7)")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    print(f"start: load average {os.getloadavg()}")
    with tempfile.TemporaryDirectory() as tmp:
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", args.rev, "src"],
                                 capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
        trees = {args.rev: Path(tmp) / "src", "now": ROOT / "src"}
        runs: dict[str, list[dict[str, list[float]]]] = {k: [] for k in trees}
        for _ in range(args.rounds):  # alternate, so both trees see the same machine
            for name, src in trees.items():
                runs[name].append(measure(src))
    print("| case | " + " | ".join(f"{n}: step / simple-pid (ratio)" for n in trees) + " |")
    print("|---|" + "---|" * len(trees))
    for case in runs["now"][0]:
        cells = []
        for name in trees:
            ratios = sorted(r[case][0] / r[case][1] for r in runs[name])
            best = min(runs[name], key=lambda r: r[case][0] / r[case][1])[case]
            cells.append(f"{best[0]:.2f} / {best[1]:.2f} us ({ratios[0]:.2f}-{ratios[-1]:.2f}x)")
        print(f"| {case} | " + " | ".join(cells) + " |")
    print(f"end: load average {os.getloadavg()}")


if __name__ == "__main__":
    main()
