"""`pidplus serve-plant` and `pidplus run` as separate processes on 127.0.0.1 (Modbus TCP and OPC UA).

Every server is started and stopped by its test (free ports chosen here); every wait is bounded.
The controller runs on its accelerated real-time clock (``time_scale``). For the comparisons with
:func:`pidplus.simulate` the plant advances one sample per controller write (``--lockstep``, a PLC
sampling on command), so the loop is the simulated loop up to float32 rounding on Modbus, unless a
process is descheduled for a whole period on this shared machine; the other tests run the plant on
its own accelerated clock (``--time-scale``, ``--wait-client``: half a period out of phase), where a
late sample shifts one input by one sample.
Tolerance, stated: the IAE and ISE of the measured tracking error within 3 % of the simulation, and
at least 90 % of the written inputs within 1e-3 (relative to the actuator range) of the simulated ones.
"""

from __future__ import annotations

import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pidplus.runtime import read_events, read_log
from pidplus.sim import metrics, plants

# real servers and real-time closed loops, 13-45 s each: CI runs them (pytest -m slow)
pytestmark = pytest.mark.slow

pytest.importorskip("pymodbus")
pytest.importorskip("asyncua")

SRC = Path(__file__).resolve().parents[1] / "src"
ENV = {**os.environ, "PYTHONPATH": str(SRC) + os.pathsep + os.environ.get("PYTHONPATH", "")}
CLI = [sys.executable, "-c", "import sys; from pidplus.cli import app; sys.argv[0] = 'pidplus'; app()"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Proc:
    """A pidplus sub-process whose stderr lines are collected by a reader thread."""

    def __init__(self, *args: str, cwd: Path) -> None:
        self.p = subprocess.Popen(
            [*CLI, *args], cwd=cwd, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.err: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        for line in self.p.stderr:
            self.err.append(line)
            self.lines.put(line)

    def wait_for(self, text: str, timeout: float = 30.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                if text in self.lines.get(timeout=0.2):
                    return
            except queue.Empty:
                if self.p.poll() is not None:
                    break
        raise AssertionError(f"no {text!r} from {self.p.args[3:]}; stderr: {''.join(self.err)}")

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 20.0) -> int:
        if self.p.poll() is None:
            self.p.send_signal(sig)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        self._t.join(5)
        return self.p.returncode

    def finish(self, timeout: float) -> tuple[int, str]:
        try:
            out, _ = self.p.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            out, _ = self.p.communicate(timeout=5)
            raise AssertionError(f"timed out; stderr: {''.join(self.err)}") from None
        self._t.join(5)
        return self.p.returncode, out


def modbus_tags() -> str:
    return """[io.tags]
y = { table = "holding", address = 0 }
u = { table = "holding", address = 2 }
heartbeat = { table = "holding", address = 4, type = "int16" }
setpoint = { table = "holding", address = 6 }
manual_u = { table = "holding", address = 8 }
u_applied = { table = "holding", address = 10 }
auto = { table = "coil", address = 0 }
trip_reset = { table = "coil", address = 1 }
"""


def opcua_tags() -> str:
    names = ("y", "u", "manual_u", "u_applied", "heartbeat", "auto", "trip_reset")
    lines = [f'{n} = {{ node = "ns=2;s=Plant.{n}" }}' for n in names]
    lines.append('setpoint = { path = "0:Objects/2:Plant/2:setpoint" }')  # a browse path, for both forms
    return "[io.tags]\n" + "\n".join(lines) + "\n"


def wait_event(path: Path, name: str, count: int = 1, timeout: float = 30.0) -> None:
    """Wait until the run's event log (flushed line by line) holds ``count`` ``name`` events."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if path.exists() and sum(e["event"] == name for e in read_events(path)) >= count:
            return
        time.sleep(0.05)
    raise AssertionError(f"no {name!r} event in {path} within {timeout} s")


def write_config(
    tmp: Path,
    *,
    plant: str,
    io: str,
    samples: int | None,
    time_scale: float,
    safety: str = "",
    safe_output: float = 0.0,
    name: str = "run",
) -> Path:
    d = plants.reeling_machine() if plant == "reeling" else plants.bitumen_tank()
    y_range = "[-100.0, 1500.0]" if plant == "reeling" else "[0.0, 300.0]"
    text = f"""[controller]
builtin = "{plant}"
[loop]
dt = {d.dt}
time_scale = {time_scale}
{"" if samples is None else f"samples = {samples}"}
safe_output = {safe_output}
status = false
{io}
[safety]
y_range = {y_range}
reaction = "hold"
{safety}
[log]
path = "{name}.parquet"
chunk = 50
"""
    path = tmp / f"{name}.toml"
    path.write_text(text)
    return path


def compare_with_simulation(log: pd.DataFrame, d, n: int) -> None:
    ref = d.run(seed=0)
    t = np.arange(n) * d.dt
    dist = 240 if d.name == "bitumen" else 150
    dist = dist if dist < n else None
    m_run = metrics(
        t, log.r.to_numpy()[:n], log.y.to_numpy()[:n], log.u.to_numpy()[:n], disturbance_start=dist
    )
    m_sim = metrics(t, ref.r[:n], ref.ym[:n], ref.u[:n], disturbance_start=dist)
    for key in ("iae", "ise"):
        assert abs(m_run[key] - m_sim[key]) <= 0.03 * abs(m_sim[key]), (key, m_run[key], m_sim[key])
    close = np.abs(log.u.to_numpy()[:n] - ref.u[:n]) <= 1e-3 * (d.u_max - d.u_min)
    assert close.mean() >= 0.90, f"only {close.mean():.0%} of the inputs match the simulation"


def test_modbus_reeling_closed_loop_matches_simulate(tmp_path):
    d = plants.reeling_machine()
    port = free_port()
    srv = Proc(
        "serve-plant",
        "reeling",
        "--modbus",
        f"127.0.0.1:{port}",
        "--time-scale",
        "8",
        "--scenario",
        "--lockstep",
        "--log",
        "server.csv",
        cwd=tmp_path,
    )
    try:
        srv.wait_for("ready")
        io = f'[io]\nbackend = "modbus"\nhost = "127.0.0.1"\nport = {port}\n' + modbus_tags()
        cfg = write_config(tmp_path, plant="reeling", io=io, samples=160, time_scale=8)
        code, out = Proc("run", str(cfg), "--json", cwd=tmp_path).finish(timeout=90)
        assert code == 0, out
    finally:
        assert srv.stop() == 0
    log = read_log(tmp_path / "run.parquet")
    np.testing.assert_array_equal(log.k.to_numpy(), np.arange(160))
    compare_with_simulation(log, d, 160)
    server = pd.read_csv(tmp_path / "server.csv")
    # what the plant applied is what the controller wrote (float32 on the wire), one sample later
    k = np.arange(1, 150)
    same = np.isclose(server.u_applied.to_numpy()[k + 1], log.u.to_numpy()[k], rtol=1e-6, atol=1e-6)
    assert same.mean() >= 0.9, f"only {same.mean():.0%} of the written inputs reached the plant in step"


def test_opcua_bitumen_closed_loop_matches_simulate(tmp_path):
    d = plants.bitumen_tank()
    port = free_port()
    scale = 240.0 / 0.15  # OPC UA costs a few ms of CPU per sample; this machine is shared (load ~10)
    srv = Proc(
        "serve-plant",
        "bitumen",
        "--opcua",
        f"opc.tcp://127.0.0.1:{port}",
        "--time-scale",
        str(scale),
        "--scenario",
        "--lockstep",
        cwd=tmp_path,
    )
    try:
        srv.wait_for("ready", timeout=60)
        io = f'[io]\nbackend = "opcua"\nurl = "opc.tcp://127.0.0.1:{port}"\n' + opcua_tags()
        cfg = write_config(tmp_path, plant="bitumen", io=io, samples=150, time_scale=scale)
        code, out = Proc("run", str(cfg), "--json", cwd=tmp_path).finish(timeout=120)
        assert code == 0, out
    finally:
        assert srv.stop() == 0
    log = read_log(tmp_path / "run.parquet")
    np.testing.assert_array_equal(log.k.to_numpy(), np.arange(150))
    compare_with_simulation(log, d, 150)  # the setpoint step 140 -> 150 C and its settling


def test_server_killed_and_restarted_mid_run_reconnects_bumplessly(tmp_path):
    port = free_port()
    args = (
        "serve-plant",
        "reeling",
        "--modbus",
        f"127.0.0.1:{port}",
        "--time-scale",
        "20",
        "--y0",
        "600",
        "--u0",
        "4.6",
    )
    srv = Proc(*args, cwd=tmp_path)
    srv.wait_for("ready")
    io = f'[io]\nbackend = "modbus"\nhost = "127.0.0.1"\nport = {port}\n'
    io += "reconnect_min = 0.05\nreconnect_max = 0.2\n"
    io += modbus_tags()
    cfg = write_config(tmp_path, plant="reeling", io=io, samples=None, time_scale=20)
    # the restart takes seconds, most of this short run: not a failed run for this test
    cfg.write_text(cfg.read_text().replace("status = false", "status = false\nmax_lost = 1.0"))
    events = tmp_path / "run.events.jsonl"
    run = Proc("run", str(cfg), "--json", cwd=tmp_path)
    try:
        wait_event(events, "connected")
        time.sleep(1.5)
        srv.stop(signal.SIGKILL)  # the server dies: nothing can be read or written
        wait_event(events, "disconnected")
        time.sleep(0.5)
        srv = Proc(*args, cwd=tmp_path)  # and comes back (a fresh plant at the same operating point)
        srv.wait_for("ready")
        wait_event(events, "connected", count=2)
        time.sleep(1.0)
        assert run.stop(signal.SIGTERM) == 0
    finally:
        run.stop()
        srv.stop()
    log = read_log(tmp_path / "run.parquet")
    n = len(log)
    np.testing.assert_array_equal(log.k.to_numpy(), np.arange(n))  # every sample, outage included
    mode = log["mode"].to_numpy()
    down = np.flatnonzero(mode == "disconnected")
    assert down.size > 5 and np.isnan(log.u.to_numpy()[down]).all()  # nothing written while down
    first, last = down[0], down[-1]
    assert (mode[last + 1 :] == "auto").all()
    u = log.u.to_numpy()
    flags = log["flags"].to_numpy()
    written = ~np.isnan(u)
    assert np.all(flags[~written] & 32), "a sample without a write is flagged disconnected"
    before = u[:first][written[:first]][-1]
    assert u[last + 1] == before, "bumpless: the first output after reconnecting is the last one written"
    events = [e["event"] for e in read_events(tmp_path / "run.events.jsonl")]
    assert "disconnected" in events and events.count("connected") >= 2


def test_sigterm_writes_the_safe_output_flushes_and_exits_0(tmp_path):
    port = free_port()
    srv = Proc(
        "serve-plant",
        "reeling",
        "--modbus",
        f"127.0.0.1:{port}",
        "--time-scale",
        "20",
        "--y0",
        "600",
        "--u0",
        "4.6",
        "--log",
        "server.csv",
        cwd=tmp_path,
    )
    srv.wait_for("ready")
    io = f'[io]\nbackend = "modbus"\nhost = "127.0.0.1"\nport = {port}\n' + modbus_tags()
    cfg = write_config(tmp_path, plant="reeling", io=io, samples=None, time_scale=20, safe_output=1.25)
    (tmp_path / "run.toml").write_text(
        cfg.read_text()
        .replace("[loop]\n", "[loop]\nsetpoint = 600.0\n")
        .replace('setpoint = { table = "holding", address = 6 }\n', "")
    )
    run = Proc("run", str(cfg), cwd=tmp_path)
    try:
        wait_event(tmp_path / "run.events.jsonl", "connected")
        time.sleep(1.5)
        assert run.stop(signal.SIGTERM) == 0
        time.sleep(0.3)
    finally:
        srv.stop()
    log = read_log(tmp_path / "run.parquet")
    n = len(log)
    assert n > 20
    np.testing.assert_array_equal(log.k.to_numpy(), np.arange(n))
    events = read_events(tmp_path / "run.events.jsonl")
    assert [e["event"] for e in events][-2:] == ["safe_output", "stop"] and events[-1]["reason"] == "SIGTERM"
    assert events[-1]["samples"] == n  # the partial last chunk was flushed: nothing lost
    server = pd.read_csv(tmp_path / "server.csv")
    assert server.u_applied.to_numpy()[-1] == 1.25  # the plant ended on the safe output


def test_bitumen_over_temperature_trip_over_modbus(tmp_path):
    """The setpoint rises 140 -> 150 C; with the trip at 145 C the valve closes, stays closed after the
    tank cools, and the operator's reset (coil) returns the loop to automatic control."""
    from pymodbus.client import ModbusTcpClient

    port = free_port()
    scale = 240.0 / 0.03
    srv = Proc(
        "serve-plant",
        "bitumen",
        "--modbus",
        f"127.0.0.1:{port}",
        "--time-scale",
        str(scale),
        "--scenario",
        "--wait-client",
        "--noise",
        "0",
        cwd=tmp_path,
    )
    srv.wait_for("ready")
    io = f'[io]\nbackend = "modbus"\nhost = "127.0.0.1"\nport = {port}\n' + modbus_tags()
    cfg = write_config(
        tmp_path,
        plant="bitumen",
        io=io,
        samples=260,
        time_scale=scale,
        safety="trip_high = 145.0\ntrip_output = 0.0\n",
    )
    run = Proc("run", str(cfg), cwd=tmp_path)
    try:
        wait_event(tmp_path / "run.events.jsonl", "connected")
        time.sleep(0.03 * 200)  # by then the tank has tripped and cooled below 145 C
        c = ModbusTcpClient("127.0.0.1", port=port)
        assert c.connect()
        c.write_coil(1, True, device_id=1)  # the operator's reset
        time.sleep(0.5)
        c.write_coil(1, False, device_id=1)
        c.close()
        code, _ = run.finish(timeout=60)
        assert code == 0
    finally:
        run.stop()
        srv.stop()
    log = read_log(tmp_path / "run.parquet")
    np.testing.assert_array_equal(log.k.to_numpy(), np.arange(260))
    events = read_events(tmp_path / "run.events.jsonl")
    trip = next(e for e in events if e["event"] == "trip")
    reset = next(e for e in events if e["event"] == "trip_reset")
    y, u, mode = log.y.to_numpy(), log.u.to_numpy(), log["mode"].to_numpy()
    assert y[trip["k"]] >= 145.0 and y[trip["k"] - 1] < 145.0
    assert np.all(u[trip["k"] : reset["k"]] == 0.0) and (mode[trip["k"] : reset["k"]] == "trip").all()
    assert np.any(y[trip["k"] : reset["k"]] < 144.0), "cooled below the limit, still closed: latched"
    trips = [e["k"] for e in events if e["event"] == "trip"]
    end = trips[1] if len(trips) > 1 else len(mode)  # heating to 150 C again may trip again: a new event
    assert (mode[reset["k"] : end] == "auto").all()
    if len(trips) > 1:
        assert y[trips[1]] >= 145.0


@pytest.mark.slow
def test_readme_run_against_a_plant_block_works_twice(tmp_path):
    """The README's plant block, twice: serve-plant, run, plot-log (issue #20 item 5).

    The run and plot-log lines run verbatim in a shell (``pidplus`` on PATH, HOME = tmp_path, so
    ``~/pidplus-runs`` is the test's); the server line with a free port and 20x instead of 10x
    (the configuration copied with the same two changes), in its own process. The server ends by
    itself with its scenario; the second run writes the next numbered log, never overwriting.
    """
    import re
    import shlex

    root = Path(__file__).resolve().parents[1]
    text = (root / "README.md").read_text()
    block = re.search(r"## Run against a plant.*?```bash\n(.*?)```", text, re.S).group(1)
    serve_line, run_line, plot_line = block.strip().splitlines()
    serve_cmd = shlex.split(serve_line.removesuffix("&"))
    assert serve_cmd[:2] == ["pidplus", "serve-plant"] and run_line.startswith("pidplus run ")
    assert plot_line.startswith("pidplus plot-log ")
    port = free_port()
    serve_args = [a.replace("4840", str(port)) for a in serve_cmd[1:]]
    serve_args[serve_args.index("--time-scale") + 1] = "20"
    cfg = shlex.split(run_line)[2]
    (tmp_path / cfg).parent.mkdir(parents=True)
    (tmp_path / cfg).write_text(
        (root / cfg).read_text().replace("4840", str(port)).replace("time_scale = 10.0", "time_scale = 20.0")
    )
    env = {**ENV, "HOME": str(tmp_path), "PATH": str(Path(sys.executable).parent) + os.pathsep + ENV["PATH"]}
    runs = tmp_path / "pidplus-runs"
    for i in range(2):
        srv = Proc(*serve_args, cwd=tmp_path)
        try:
            srv.wait_for("ready", timeout=90)
            out = subprocess.run(
                ["bash", "-c", run_line], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120
            )
            assert out.returncode == 0, out.stderr
            assert srv.p.wait(30) == 0  # the scenario is over: the server stopped by itself
        finally:
            srv.stop()
        name = "reeling-run.parquet" if i == 0 else "reeling-run-1.parquet"
        if i == 1:
            assert f"writing {runs / name}" in out.stderr  # the first log is kept
        log = read_log(runs / name)
        # under a heavily loaded machine the plant's own real-time clock can run several samples
        # between two reads at 40x: a jump beyond the configured spike limit is then held (the safety
        # reaction of the example), which is correct behaviour; allow a few such samples, nothing else
        modes = log["mode"].value_counts().to_dict()
        assert len(log) == 220 and set(modes) <= {"auto", "hold"} and modes.get("hold", 0) <= 11, modes
        assert abs(log.y.to_numpy()[-20:].mean() - 900.0) < 0.02 * 900  # 900 rpm after the load step
        out = subprocess.run(
            ["bash", "-c", plot_line], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120
        )
        assert out.returncode == 0, out.stderr
        assert (runs / "reeling-run.png").stat().st_size > 10_000
    assert sorted(p.name for p in runs.iterdir()) == [
        "reeling-run-1.events.jsonl",
        "reeling-run-1.parquet",
        "reeling-run.events.jsonl",
        "reeling-run.parquet",
        "reeling-run.png",
    ]
    assert not list((tmp_path / "docs").rglob("*.parquet"))  # nothing beside the configuration


@pytest.mark.parametrize("proto", ["modbus"])
def test_docs_example_configuration_runs_against_serve_plant(tmp_path, proto):
    """docs/examples/run-reeling-<proto>.toml against the serve-plant line in its header (issue #24
    item 3; the OPC UA example runs in the README test above): a free port and 20x, and the plant
    in --lockstep instead of --wait-client, so that the run is compared with pidplus.simulate of
    the same scenario (the tolerance of compare_with_simulation) whatever the machine's load."""
    import shlex

    root = Path(__file__).resolve().parents[1]
    text = (root / "docs" / "examples" / f"run-reeling-{proto}.toml").read_text()
    serve_line = next(line for line in text.splitlines() if "pidplus serve-plant" in line)
    serve_args = shlex.split(serve_line.lstrip("# "))[1:]
    port = free_port()
    default = "5020" if proto == "modbus" else "4840"
    serve_args = [a.replace(default, str(port)).replace("--wait-client", "--lockstep") for a in serve_args]
    serve_args[serve_args.index("--time-scale") + 1] = "20"
    cfg = tmp_path / "run.toml"
    cfg.write_text(text.replace(default, str(port)).replace("time_scale = 10.0", "time_scale = 20.0"))
    srv = Proc(*serve_args, cwd=tmp_path)
    try:
        srv.wait_for("ready", timeout=90)
        code, out = Proc("run", str(cfg), "--json", cwd=tmp_path).finish(timeout=120)
        assert code == 0, out
    finally:
        srv.stop()
    log = read_log(tmp_path / "reeling-run.parquet")  # in the current directory
    assert len(log) == 220 and (log["mode"] == "auto").all(), log["mode"].value_counts()
    compare_with_simulation(log, plants.reeling_machine(), 220)


def test_sensor_faults_from_the_server_are_held_over_modbus(tmp_path):
    """`--fault nan@60+5 --fault spike@120+2`: the run holds the last output while the reading is bad;
    the plant receives exactly that (server log), and the log holds every sample.

    Robust to scheduling jitter: the plant advances one tick per controller write (``--lockstep``),
    and which plant tick each sample read is found in the server log (the noisy published values
    identify their ticks), so the samples that saw the faults are located exactly, not by the clock.
    The only timing slack left is how many samples read a faulty tick: one per tick, plus one for
    each time the server was descheduled for a whole controller period (the controller re-reads the
    previous tick), minus one if the server ticked between a sample's read and its write.
    """
    port = free_port()
    srv = Proc(
        "serve-plant",
        "reeling",
        "--modbus",
        f"127.0.0.1:{port}",
        "--time-scale",
        "20",
        "--scenario",
        "--lockstep",
        "--fault",
        "nan@60+5",
        "--fault",
        "spike@120+2",
        "--spike",
        "800",
        "--log",
        "server.csv",
        cwd=tmp_path,
    )
    try:
        srv.wait_for("ready")
        io = f'[io]\nbackend = "modbus"\nhost = "127.0.0.1"\nport = {port}\n' + modbus_tags()
        cfg = write_config(
            tmp_path, plant="reeling", io=io, samples=160, time_scale=20, safety="spike = 500.0\n"
        )
        code, out = Proc("run", str(cfg), cwd=tmp_path).finish(timeout=90)
        assert code == 0, out
    finally:
        srv.stop()
    log = read_log(tmp_path / "run.parquet")
    np.testing.assert_array_equal(log.k.to_numpy(), np.arange(160))
    y, u, flags, mode = log.y.to_numpy(), log.u.to_numpy(), log["flags"].to_numpy(), log["mode"].to_numpy()
    server = pd.read_csv(tmp_path / "server.csv")
    np.testing.assert_array_equal(server.k.to_numpy(), np.arange(len(server)))
    # the plant tick each sample read: its published value (float32 on the wire); -1 if NaN or ambiguous
    pub = server.y_published.to_numpy().astype(np.float32).astype(float)
    vals, counts = np.unique(pub[np.isfinite(pub)], return_counts=True)
    unique = set(vals[counts == 1].tolist())
    tick_of = {v: j for j, v in enumerate(pub) if v in unique}
    read = np.array([tick_of.get(v, -1) if np.isfinite(v) else -1 for v in y])
    known = read >= 0
    assert known.mean() > 0.9 and np.all(np.diff(read[known]) >= 0), "samples read the ticks in order"
    nan = np.flatnonzero(flags & 1)
    assert np.array_equal(nan, np.flatnonzero(np.isnan(y))) and np.all(np.diff(nan) == 1)
    k = np.arange(160)
    # the NaN block is exactly the readings of the NaN ticks 60..64: before it every sample read an
    # earlier tick, after it a later one
    assert read[known & (k < nan[0])].max() < 60 and read[known & (k > nan[-1])].min() > 64
    assert 4 <= nan.size <= 7, nan  # 5 ticks (see the docstring for the slack)
    assert np.all(u[nan] == u[nan[0] - 1]) and (mode[nan] == "hold").all()
    spike = np.flatnonzero(flags & 8)
    assert np.all(np.diff(spike) == 1) and 1 <= spike.size <= 4, spike  # 2 ticks
    assert set(read[spike]) <= {120, 121} and np.all(u[spike] == u[spike[0] - 1])
    # exactly the spiking ticks were flagged
    assert read[known & (k < spike[0])].max() < 120 and read[known & (k > spike[-1])].min() > 121
    assert ((mode == "auto") | (mode == "hold")).all() and (mode == "hold").sum() == nan.size + spike.size
    bad_tick = int(server.k[server.y_published.isna()].iloc[0])
    assert bad_tick == 60
    # while the plant publishes NaN, it receives the held output (float32 on the wire)
    np.testing.assert_allclose(
        server.u_applied.to_numpy()[bad_tick + 2 : bad_tick + 5], u[nan[0] - 1], rtol=1e-6
    )


@pytest.mark.parametrize(
    "proto, time_scale, samples, fault",
    [("modbus", 20.0, 200, "disconnect@60+40"), ("opcua", 5.0, 120, "disconnect@40+20")],
)
def test_server_disconnect_fault_reconnects_with_back_off_bumplessly(
    tmp_path, proto, time_scale, samples, fault
):
    """`--fault disconnect@k+n`: the server closes its socket for n plant samples while the plant runs on.

    The documented reaction: a ``disconnected`` event, no write (so no heartbeat) while down, reconnect
    attempts with exponential back-off (``connect_failed`` events, each ``retry_in`` twice the last up
    to ``reconnect_max``), then ``connected`` and a bumpless return to auto; the log holds every sample
    once, outage included.
    """
    port = free_port()
    url = f"opc.tcp://127.0.0.1:{port}" if proto == "opcua" else f"127.0.0.1:{port}"
    srv = Proc(
        "serve-plant",
        "reeling",
        f"--{proto}",
        url,
        "--time-scale",
        str(time_scale),
        "--y0",
        "600",
        "--u0",
        "4.6",
        "--wait-client",
        "--fault",
        fault,
        "--log",
        "server.csv",
        cwd=tmp_path,
    )
    try:
        srv.wait_for("ready", timeout=60)
        if proto == "modbus":
            io = f'[io]\nbackend = "modbus"\nhost = "127.0.0.1"\nport = {port}\n'
        else:
            io = f'[io]\nbackend = "opcua"\nurl = "{url}"\ntimeout = 2.0\n'
        io += "reconnect_min = 0.05\nreconnect_max = 0.4\n"
        io += modbus_tags() if proto == "modbus" else opcua_tags()
        cfg = write_config(tmp_path, plant="reeling", io=io, samples=samples, time_scale=time_scale)
        (tmp_path / "run.toml").write_text(
            cfg.read_text()
            .replace("[loop]\n", "[loop]\nsetpoint = 600.0\n")
            .replace('setpoint = { table = "holding", address = 6 }\n', "")
            .replace('setpoint = { path = "0:Objects/2:Plant/2:setpoint" }\n', "")
        )
        code, out = Proc("run", str(cfg), "--json", cwd=tmp_path).finish(timeout=120)
        assert code == 0, out
    finally:
        assert srv.stop() == 0
    log = read_log(tmp_path / "run.parquet")
    np.testing.assert_array_equal(log.k.to_numpy(), np.arange(samples))  # every sample once, outage included
    events = read_events(tmp_path / "run.events.jsonl")
    names = [e["event"] for e in events]
    assert names.count("disconnected") == 1 and names.count("connected") == 2, names
    i_down, i_up = names.index("disconnected"), len(names) - 1 - names[::-1].index("connected")
    retries = [e["retry_in"] for e in events[i_down:i_up] if e["event"] == "connect_failed"]
    assert len(retries) >= 2, names  # the outage outlasts the first attempts
    assert retries[0] == 0.05
    assert all(b == min(2 * a, 0.4) for a, b in zip(retries, retries[1:], strict=False)), retries
    mode, u, flags = log["mode"].to_numpy(), log.u.to_numpy(), log["flags"].to_numpy()
    hb = log["heartbeat"].to_numpy()
    # the outage: from the failed request (a read, or a write if the server went down between the two:
    # that row keeps its mode) to the sample before the reconnection
    first, last = events[i_down]["k"], events[i_up]["k"] - 1
    down = np.arange(first, last + 1)
    assert down.size >= 10, down  # of the order of n plant samples
    assert np.flatnonzero(mode == "disconnected").tolist() in (down.tolist(), down[1:].tolist())
    assert np.isnan(u[down]).all() and np.all(flags[down] & 32)  # nothing written while down
    assert np.all(hb[down] == hb[first - 1]), "the heartbeat stops while nothing can be written"
    written = ~np.isnan(u)
    assert written.sum() == samples - down.size and not written[down].any()
    assert np.all(np.diff(hb[written]) == 1), "one heartbeat per written sample: none repeated or skipped"
    assert u[last + 1] == u[first - 1], "bumpless: the first output after reconnecting is the last written"
    assert any(e["event"] == "resumed_auto" and e["k"] == last + 1 for e in events)
    assert (mode[last + 1 :] == "auto").all()
    server = pd.read_csv(tmp_path / "server.csv")
    start, length = (int(x) for x in fault.split("@")[1].split("+"))
    np.testing.assert_array_equal(server.k.to_numpy(), np.arange(len(server)))  # the plant kept running
    outage = server.iloc[start + 1 : start + length]  # ticks the controller cannot have reached
    assert (outage.heartbeat == outage.heartbeat.iloc[0]).all(), "the plant saw no heartbeat while down"
    np.testing.assert_allclose(outage.u_applied, u[first - 1], rtol=1e-6)  # on the last u written


def test_a_frozen_opcua_server_costs_bounded_time_per_sample(tmp_path):
    """Issue #20: a frozen (SIGSTOP) OPC UA server held the loop and left deadlines without a row.
    Every request has its deadline io.timeout, the polite disconnect at most io.timeout, a
    reconnection attempt 4 x io.timeout: the gaps between rows stay within that, every sample that
    runs is logged, the deadlines passed meanwhile are counted as missed, and after SIGCONT the run
    reconnects and controls again."""
    port = free_port()
    url = f"opc.tcp://127.0.0.1:{port}"
    srv = Proc(
        "serve-plant",
        "reeling",
        "--opcua",
        url,
        "--time-scale",
        "10",
        "--y0",
        "600",
        "--u0",
        "4.6",
        cwd=tmp_path,
    )
    timeout = 0.5
    try:
        srv.wait_for("ready", timeout=90)
        io = f'[io]\nbackend = "opcua"\nurl = "{url}"\ntimeout = {timeout}\nreconnect_min = 0.1\n'
        io += "reconnect_max = 0.4\n" + opcua_tags()
        cfg = write_config(tmp_path, plant="reeling", io=io, samples=None, time_scale=10)
        cfg.write_text(cfg.read_text().replace("status = false", "status = false\nmax_lost = 1.0"))
        events = tmp_path / "run.events.jsonl"
        run = Proc("run", str(cfg), "--json", cwd=tmp_path)
        try:
            wait_event(events, "connected")
            time.sleep(1.5)
            srv.p.send_signal(signal.SIGSTOP)
            wait_event(events, "disconnected", timeout=20)
            time.sleep(3 * timeout)
            srv.p.send_signal(signal.SIGCONT)
            wait_event(events, "connected", count=2, timeout=30)
            time.sleep(1.0)
            assert run.stop(signal.SIGTERM) == 0
            assert not any("Traceback" in line or "Exception ignored" in line for line in run.err), run.err
        finally:
            run.stop()
    finally:
        srv.p.send_signal(signal.SIGCONT)
        srv.stop()
    log = read_log(tmp_path / "run.parquet")
    np.testing.assert_array_equal(log.k.to_numpy(), np.arange(len(log)))
    gaps = np.diff(log.wall.to_numpy())
    assert gaps.max() <= 4 * timeout + 2 * timeout + 0.5, gaps.max()  # connect + read + disconnect
    assert (log["mode"].to_numpy()[-5:] == "auto").all()
    ticks = log.tick.to_numpy()
    ev = read_events(events)
    assert ev[-1]["event"] == "stop" and ev[-1]["missed"] == int((np.diff(ticks) - 1).sum())
