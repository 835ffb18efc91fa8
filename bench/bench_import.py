"""Start-up cost: ``import pidplus`` and ``pidplus --help`` against a bare interpreter, one run.

    python bench/bench_import.py                       # this tree (src/)
    python bench/bench_import.py --before /tmp/old/src # and an older tree, e.g. from `git archive`

Each figure is the median wall time of fresh interpreters (``python -c ...``), so it includes the
interpreter's own start-up, reported alone as the peer. ``python -X importtime`` gives the
per-module breakdown.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
CASES = {
    "python -c pass (peer)": "pass",
    "import pidplus": "import pidplus",
    "pidplus --help": "import sys; from pidplus.cli import app; sys.argv = ['pidplus', '--help']; app()",
}


def wall(src: Path, code: str, repeat: int) -> float:
    env = dict(os.environ, PYTHONPATH=str(src))
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--before", type=Path, help="src/ directory of an older tree")
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args()
    trees = [("this tree", SRC)] + ([("before", args.before)] if args.before else [])
    print(os.getloadavg())
    for label, src in trees:
        peer = wall(src, CASES["python -c pass (peer)"], args.repeat)
        for case, code in CASES.items():
            t = wall(src, code, args.repeat)
            print(f"{label:10s} {case:24s} {t:6.3f} s  {t / peer:5.1f} x python -c pass")


if __name__ == "__main__":
    main()
