"""FPGA figures of the generated Verilog datapath: lint, synthesis, place and route, Fmax (issue 21).

For each demonstrator and word length: ``verilator --lint-only -Wall`` (the warning count), yosys
``synth_ice40`` (cells: SB_LUT4, flip-flops, SB_CARRY, block RAM, DSP), nextpnr-ice40 place and route
on an iCE40 HX8K (ct256) at the stated clock (``--freq``), whose timing analysis gives Fmax, and the
cycles per sample of the micro-program (``cycles_per_sample``).  The Debian packages: ``yosys``,
``nextpnr-ice40``, ``fpga-icestorm`` (chip database), ``verilator``.  No nextpnr for ECP5 is
packaged in Debian 12 (``apt-cache search nextpnr``: generic and ice40 only), so the flow is iCE40's.

Run once (minutes per design on a busy machine); ``--write`` replaces the section between the
``bench_fpga`` markers of bench/README.md with the table and the machine's load (``uptime``)::

    python bench/bench_fpga.py --write
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from pidplus.codegen._fixed import FixedController, envelope_of
from pidplus.codegen._verilog import cycles_per_sample, generate_verilog
from pidplus.sim.plants import bitumen_tank, reeling_machine

CLOCK_MHZ = 12.0  # the stated clock: the 12 MHz oscillator of the iCE40 HX8K boards
DEVICE = ("--hx8k", "--package", "ct256")
BEGIN, END = "<!-- bench_fpga:begin -->", "<!-- bench_fpga:end -->"


def _fx(make, W: int) -> FixedController:
    demo = make()
    c = demo.controller()
    runs = [(r.r, r.ym) for r in (demo.run(c, seed=s, noise_std=demo.noise_std or 0.1) for s in range(3))]
    runs.append((demo.r, demo.run(c).ym))
    return FixedController(c, W, envelope_of(c, runs))


def one(name: str, make, W: int, work: Path) -> dict:
    """Lint, synthesise, place and route one design; return its figures."""
    fx = _fx(make, W)
    v = work / f"{name}.v"
    v.write_text(generate_verilog(fx, name))
    lint = subprocess.run(["verilator", "--lint-only", "-Wall", str(v)], capture_output=True, text=True)
    warnings = len(re.findall(r"%Warning", lint.stderr))
    t0 = time.perf_counter()
    js = work / f"{name}.json"
    subprocess.run(["yosys", "-q", "-p", f"read_verilog {v}; synth_ice40 -top {name} -json {js}"],
                   check=True, capture_output=True, timeout=3600)
    t_syn = time.perf_counter() - t0
    stat = subprocess.run(["yosys", "-p", f"read_json {js}; stat"], capture_output=True, text=True,
                          check=True).stdout
    cells = {m.group(1): int(m.group(2)) for m in re.finditer(r"^\s+(SB_\w+)\s+(\d+)$", stat, flags=re.M)}
    t0 = time.perf_counter()
    rep = work / f"{name}.report.json"
    pnr = subprocess.run(["nextpnr-ice40", *DEVICE, "--json", str(js), "--freq", str(CLOCK_MHZ),
                          "--report", str(rep), "--asc", str(work / f"{name}.asc")],
                         capture_output=True, text=True, timeout=3600)
    t_pnr = time.perf_counter() - t0
    out = {"name": name, "W": W, "lint_warnings": warnings, "cells": cells, "synth_s": round(t_syn, 1),
           "pnr_s": round(t_pnr, 1), "pnr_ok": pnr.returncode == 0, "cycles": cycles_per_sample(fx)}
    if pnr.returncode == 0:
        r = json.loads(rep.read_text())
        out["fmax_mhz"] = min(v["achieved"] for v in r["fmax"].values())
        out["util"] = {k: (u["used"], u["available"]) for k, u in r["utilization"].items() if u["used"]}
    else:
        out["pnr_error"] = (pnr.stderr.strip().splitlines() or ["?"])[-1][:200]
    return out


def table(rows: list[dict], load: str) -> str:
    """The bench/README.md section."""
    lines = [BEGIN, "", "iCE40 HX8K (ct256), yosys `synth_ice40` + nextpnr-ice40 0.4 at the stated "
             f"clock {CLOCK_MHZ:g} MHz; machine load: {load}.  LC = logic cells (a LUT4 with its "
             "flip-flop and carry), FF = flip-flops; no DSP or multiplier block is used (the "
             "products run on the shared sequential multiplier).", "",
             "| controller | W | verilator -Wall warnings | LUT4 | FF | SB_CARRY | BRAM | LC used / 7680 "
             "| Fmax (MHz) | fits 12 MHz | cycles per sample (no limit / divider) "
             "| us per sample at 12 MHz |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|:---:|---:|---:|"]
    for r in rows:
        c = r["cells"]
        ff = sum(v for k, v in c.items() if k.startswith("SB_DFF"))
        fast, slow = r["cycles"]
        if r["pnr_ok"]:
            lc = r["util"].get("ICESTORM_LC", ("?", "?"))[0]
            fm = f"{r['fmax_mhz']:.1f}"
            fits = "yes" if r["fmax_mhz"] >= CLOCK_MHZ else "no"
        else:
            lc, fm, fits = "does not fit", "-", "-"
        lines.append(f"| {r['name']} | {r['W']} | {r['lint_warnings']} | {c.get('SB_LUT4', 0)} | {ff} | "
                     f"{c.get('SB_CARRY', 0)} | {c.get('SB_RAM40_4K', 0)} | {lc} | {fm} | {fits} | "
                     f"{fast} / {slow} | {slow / CLOCK_MHZ:.1f} |")
    lines += ["", END]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", action="store_true", help="update the section of bench/README.md")
    ap.add_argument("--W", type=int, nargs="+", default=[16])
    args = ap.parse_args()
    for tool in ("verilator", "yosys", "nextpnr-ice40"):
        if shutil.which(tool) is None:
            raise SystemExit(f"{tool} is not installed: "
                             "apt-get install -y verilator yosys nextpnr-ice40 fpga-icestorm")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, make in (("reeling", reeling_machine), ("bitumen", bitumen_tank)):
            for W in args.W:
                r = one(name, make, W, Path(tmp))
                print(json.dumps(r))
                rows.append(r)
    load = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    text = table(rows, load)
    print(text)
    if args.write:
        readme = Path(__file__).with_name("README.md")
        s = readme.read_text()
        if BEGIN in s:
            s = s[:s.index(BEGIN)] + text + s[s.index(END) + len(END):]
        else:
            s += "\n" + text + "\n"
        readme.write_text(s)


if __name__ == "__main__":
    main()
