"""Loop overhead of ``pidplus run`` over loopback, as a multiple of the bare ``SDPPIDPlus.step``.

For each backend the full loop (read -> validate -> step -> write, with the Parquet historian) runs
as fast as it can (``time_scale`` so large that every deadline is already due) against a
``pidplus serve-plant reeling`` process on 127.0.0.1; samples per second = samples / wall time.
The peer in the same run is the bare controller step of the same reeling controller; for Modbus
also the backend's per-sample path through pymodbus's sync client calls (``PymodbusPath``, the
implementation before the pre-built frames), measured interleaved with it against the same server.
Goals: OPC UA >= 200 samples/s, Modbus TCP >= 1000 samples/s.

Run: ``python bench/bench_runtime.py`` (``--quick`` for fewer samples).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
import timeit
from pathlib import Path

import numpy as np

from pidplus.runtime import ModbusBackend, SimBackend, parse_config, run
from pidplus.sim.plants import reeling_machine

SRC = Path(__file__).resolve().parents[1] / "src"
CLI = [sys.executable, "-c", "import sys; from pidplus.cli import app; sys.argv[0] = 'pidplus'; app()"]
ENV = {**os.environ, "PYTHONPATH": str(SRC) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bare_step(n: int = 5000) -> float:
    ctrl = reeling_machine().controller()
    ys = list(np.random.default_rng(0).uniform(0, 900, n))

    def go() -> None:
        for y in ys:
            ctrl.step(600.0, y)

    return min(timeit.repeat(go, number=1, repeat=5)) / n


class PymodbusPath(ModbusBackend):
    """The same requests through pymodbus's sync client calls and register converters (the peer)."""

    def read(self) -> dict:
        c = self.client
        fns = {
            "holding": c.read_holding_registers,
            "input": c.read_input_registers,
            "coil": c.read_coils,
            "discrete": c.read_discrete_inputs,
        }
        out = {}
        for table, (lo, hi, members) in self._groups.items():
            rr = fns[table](lo, count=hi - lo, device_id=self.cfg.device_id)
            for name, tag in members:
                if table in ("coil", "discrete"):
                    raw = float(bool(rr.bits[tag.address - lo]))
                else:
                    width = 2 if tag.type == "float32" else 1
                    regs = rr.registers[tag.address - lo : tag.address - lo + width]
                    dt = getattr(c.DATATYPE, tag.type.upper())
                    raw = float(c.convert_from_registers(regs, dt, word_order=tag.word_order))
                value = raw * tag.scale + tag.offset
                out[name] = bool(value) if name in ("auto", "trip_reset") else value
        return out

    def write(self, u: float, heartbeat: int) -> None:
        c = self.client
        tu = self.cfg.tags.u  # u and the heartbeat adjacent (the bench's tags): one request
        regs = c.convert_to_registers(float(u), c.DATATYPE.FLOAT32, word_order=tu.word_order)
        regs += c.convert_to_registers(int(heartbeat % 32768), c.DATATYPE.INT16)
        c.write_registers(tu.address, regs, device_id=self.cfg.device_id)


def base_cfg(tmp: Path, name: str, samples: int, io: dict) -> dict:
    return {
        "controller": {"builtin": "reeling"},
        "loop": {
            "dt": 0.5,
            "time_scale": 1e9,
            "samples": samples,
            "safe_output": 0.0,
            "status": False,
            "setpoint": 600.0,
        },
        "io": io,
        "safety": {"y_range": [-100.0, 1500.0], "reaction": "hold"},
        "log": {"path": str(tmp / f"{name}.parquet"), "chunk": 500},
    }


def timed(cfg: dict, backend=None) -> float:
    d = reeling_machine()
    t0 = time.perf_counter()
    res = run(parse_config(cfg), resolve=lambda name: d, backend=backend)
    return (time.perf_counter() - t0) / res.samples


def served(kind: str, tmp: Path, samples: int) -> dict[str, float]:
    port = free_port()
    url = f"opc.tcp://127.0.0.1:{port}" if kind == "opcua" else f"127.0.0.1:{port}"
    srv = subprocess.Popen(
        [*CLI, "serve-plant", "reeling", f"--{kind}", url], env=ENV, stderr=subprocess.PIPE, text=True
    )
    try:
        end = time.monotonic() + 90
        while time.monotonic() < end:
            line = srv.stderr.readline()
            if "ready" in line:
                break
        if kind == "opcua":
            tags = {
                t: {"node": f"ns=2;s=Plant.{t}"}
                for t in ("y", "u", "heartbeat", "auto", "manual_u", "u_applied")
            }
            io = {"backend": "opcua", "url": url, "tags": tags}
        else:
            tags = {
                "y": {"table": "holding", "address": 0},
                "u": {"table": "holding", "address": 2},
                "manual_u": {"table": "holding", "address": 8},
                "u_applied": {"table": "holding", "address": 10},
                "heartbeat": {"table": "holding", "address": 4, "type": "int16"},
                "auto": {"table": "coil", "address": 0},
            }
            io = {"backend": "modbus", "host": "127.0.0.1", "port": port, "tags": tags}
        if kind == "opcua":
            return {"opcua": min(timed(base_cfg(tmp, f"{kind}{i}", samples, io)) for i in range(3))}
        times: dict[str, list[float]] = {"modbus": [], "modbus, pymodbus calls (peer)": []}
        for i in range(3):  # interleaved: the machine's load changes between runs
            cfg = parse_config(base_cfg(tmp, f"m{i}", samples, io))
            times["modbus"].append(timed(base_cfg(tmp, f"{kind}{i}", samples, io)))
            peer = PymodbusPath(cfg.io)
            times["modbus, pymodbus calls (peer)"].append(timed(base_cfg(tmp, f"p{i}", samples, io), peer))
        return {k: min(v) for k, v in times.items()}
    finally:
        srv.terminate()
        srv.wait(20)


def main() -> None:
    quick = "--quick" in sys.argv
    n = 500 if quick else 2000
    step = bare_step()
    d = reeling_machine()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sim_cfg = base_cfg(tmp, "sim", n * 5, {"backend": "sim", "plant": "reeling"})
        per_sim = min(
            timed(
                {**sim_cfg, "log": {"path": str(tmp / f"sim{i}.parquet"), "chunk": 500}},
                SimBackend(d.plant, y0=0.0, u0=0.0),
            )
            for i in range(3)
        )
        per = {
            "in-process plant": per_sim,
            **served("modbus", tmp, n),
            **served("opcua", tmp, n),
        }
    print(f"load: {os.getloadavg()}")
    print(f"bare SDPPIDPlus.step: {step * 1e6:.1f} us")
    for name, t in per.items():
        print(
            f"{name:>30}: {t * 1e6:8.0f} us/sample = {1 / t:7.0f} samples/s = {t / step:6.0f}x the bare step"
        )


if __name__ == "__main__":
    main()
