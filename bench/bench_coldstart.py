"""First ``pidplus identify --sdp`` in a fresh copy of the sources against the warm runs after it.

A fresh install compiles the numba kernels on first use (``cache=True`` keeps them afterwards).
The sources are copied to a temporary folder without any ``__pycache__`` (no numba cache, no
.pyc), then the same ``identify`` runs three times in fresh interpreters: the first pays the
compile, the next two are warm.  With ``--rev`` an earlier tree (``git archive``) is measured the
same way in the same run.  Needs the heat-exchanger record (``../shared/data``).

    python bench/bench_coldstart.py [--rev d77ef5b]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "heat_exchanger.csv"
SPECS = ("a1=u[k-1],a2=const,b1=const", "a1=u[k-1],a2=u[k-1],b1=u[k-1]")
RUN = "import sys; from pidplus.cli import app; sys.argv[0] = 'pidplus'; app()"


def timed(src: Path, spec: str, out: Path) -> float:
    cmd = [sys.executable, "-c", RUN, "identify", str(DATA), "--u", "q", "--y", "th", "--rows",
           "0:2000", "--sdp", spec, "-o", str(out)]
    t0 = time.perf_counter()
    subprocess.run(cmd, env=dict(os.environ, PYTHONPATH=str(src)), check=True,
                   capture_output=True, cwd=out.parent)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rev", help="an earlier tree to measure the same way in the same run")
    args = ap.parse_args()
    if not DATA.exists():
        sys.exit(f"error: {DATA} not found (the shared data folder beside the project)")
    print(f"start: load average {os.getloadavg()}")
    with tempfile.TemporaryDirectory() as tmp:
        trees = {"now": ROOT / "src"}
        if args.rev:
            dst = Path(tmp) / "rev"
            dst.mkdir()
            archive = subprocess.run(["git", "-C", str(ROOT), "archive", args.rev, "src"],
                                     capture_output=True, check=True).stdout
            subprocess.run(["tar", "-x", "-C", str(dst)], input=archive, check=True)
            trees[args.rev] = dst / "src"
        for name, src in trees.items():
            for spec in SPECS:
                fresh = Path(tmp) / f"fresh-{len(os.listdir(tmp))}"
                shutil.copytree(src, fresh / "src", ignore=shutil.ignore_patterns("__pycache__"))
                times = [timed(fresh / "src", spec, fresh / "m.toml") for _ in range(3)]
                warm = min(times[1:])
                print(f"{name:>10}  --sdp {spec:<32} first {times[0]:6.2f} s, warm "
                      f"{times[1]:.2f} / {times[2]:.2f} s: first / warm {times[0] / warm:.2f}x")
    print(f"end: load average {os.getloadavg()}")


if __name__ == "__main__":
    main()
