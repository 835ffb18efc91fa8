"""`pidplus run` in-process: configuration, the fixed-rate loop, safety reactions and the historian.

The in-process simulated plant (SimBackend) runs in lock-step with the loop, so a run is compared
with `pidplus.simulate` sample for sample; faults are injected by wrapping it.
"""

from __future__ import annotations

import copy
import math
import threading

import numpy as np
import pytest

from pidplus.errors import ConfigError
from pidplus.runtime import (
    Backend,
    Flags,
    SimBackend,
    load_config,
    parse_config,
    read_events,
    read_log,
    run,
    save_controller,
)
from pidplus.sim import plants

REELING = plants.reeling_machine()
BITUMEN = plants.bitumen_tank()


def resolve(name):
    return REELING if name == "reeling" else BITUMEN


def config(tmp_path, *, plant="reeling", samples=220, log="run.parquet", **over):
    d = resolve(plant)
    cfg = {
        "controller": {"builtin": plant},
        "loop": {"dt": d.dt, "time_scale": 1e7, "samples": samples, "safe_output": 0.0, "status": False},
        "io": {"backend": "sim", "plant": plant, "scenario": True, "noise_std": d.noise_std, "seed": 0},
        "safety": {"y_range": [-100.0, 1500.0] if plant == "reeling" else [0.0, 300.0], "reaction": "hold"},
        "log": {"path": str(tmp_path / log), "chunk": 50},
    }
    for key, value in over.items():
        section, _, field = key.partition("__")
        if value is None:
            cfg[section].pop(field, None)
        else:
            cfg[section][field] = value
    return cfg


def go(tmp_path, cfg, backend=None, controller=None):
    res = run(parse_config(cfg), resolve=resolve, backend=backend, controller=controller)
    log = read_log(cfg["log"]["path"])
    events = read_events(str(cfg["log"]["path"]).rsplit(".", 1)[0] + ".events.jsonl")
    return res, log, events


def assert_complete(log, n):
    """Every sample in the log, once, in order."""
    assert len(log) == n
    np.testing.assert_array_equal(log.k.to_numpy(), np.arange(n))


@pytest.mark.parametrize("plant", ["reeling", "bitumen"])
def test_in_process_loop_reproduces_simulate(tmp_path, plant):
    d = resolve(plant)
    n = d.r.size
    res, log, events = go(tmp_path, config(tmp_path, plant=plant, samples=n, io__noise_std=1.0))
    ref = d.run(seed=0, noise_std=1.0)
    assert res.samples == n and res.reason == "samples"
    assert_complete(log, n)
    np.testing.assert_allclose(log.u.to_numpy(), ref.u, rtol=0, atol=1e-9)
    np.testing.assert_allclose(log.y.to_numpy(), ref.ym, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(log.r.to_numpy(), d.r)
    assert (log["mode"] == "auto").all() and (log["flags"].to_numpy() & ~Flags.OVERRUN == 0).all()
    assert [e["event"] for e in events][:2] == ["start", "connected"] and events[-1]["event"] == "stop"


class Faulty(Backend):
    """The in-process plant with the reading replaced at given samples: {k: value or callable(y)}."""

    def __init__(self, inner, faults, extra=None):
        self.inner, self.faults, self.extra = inner, faults, extra or (lambda k: {})
        self.tags = (*inner.tags, *self.extra(0))
        self.k = -1
        self.written = []

    def read(self):
        out = self.inner.read()
        self.k += 1
        f = self.faults.get(self.k)
        if f is not None:
            out["y"] = f(out["y"]) if callable(f) else f
        out.update(self.extra(self.k))
        return out

    def write(self, u, heartbeat):
        self.written.append((self.k, u, heartbeat))
        self.inner.write(u, heartbeat)


def sim(plant="reeling"):
    d = resolve(plant)
    return SimBackend(
        d.plant, y0=d.y0, u0=d.u0, noise_std=0.0, seed=0, setpoint=d.r, d_out=d.d_out, d_in=d.d_in
    )


@pytest.mark.parametrize(
    ("fault", "value", "flag"),
    [
        ("nan", math.nan, Flags.NONFINITE),
        ("range", 5000.0, Flags.RANGE),
        ("spike", lambda y: y + 800.0, Flags.SPIKE),
    ],
)
def test_invalid_reading_hold_keeps_the_last_output(tmp_path, fault, value, flag):
    bad = range(60, 65)
    be = Faulty(sim(), dict.fromkeys(bad, value))
    cfg = config(tmp_path, io__noise_std=0.0, safety__spike=500.0)
    res, log, events = go(tmp_path, cfg, backend=be)
    assert_complete(log, 220)
    u = log.u.to_numpy()
    assert np.all(u[60:65] == u[59]), "hold: the last output is written while the reading is invalid"
    assert (log["flags"].to_numpy()[60:65] & flag).all() and (log["mode"][60:65] == "hold").all()
    assert abs(u[65] - u[59]) < 1e-12  # bumpless re-entry: the first valid sample tracks the held output
    inv = [e for e in events if e["event"] == "invalid_measurement"]
    assert inv[0]["k"] == 60 and fault in " ".join(inv[0]["flags"]).replace("nonfinite", "nan").replace(
        "out-of-", ""
    )
    assert [e["k"] for e in events if e["event"] == "measurement_valid"] == [65]
    # the loop recovers: the last 50 samples track the setpoint as in the fault-free run
    ref = REELING.run(seed=0, noise_std=0.0)
    assert np.max(np.abs(log.y.to_numpy()[-40:] - ref.ym[-40:])) < 0.05 * 900


def test_out_of_range_with_safe_reaction_writes_the_safe_output(tmp_path):
    be = Faulty(sim(), dict.fromkeys(range(100, 104), -500.0))
    cfg = config(tmp_path, io__noise_std=0.0, safety__reaction="safe", loop__safe_output=1.5)
    res, log, events = go(tmp_path, cfg, backend=be)
    assert_complete(log, 220)
    assert np.all(log.u.to_numpy()[100:104] == 1.5) and (log["mode"][100:104] == "safe").all()
    assert log.u.to_numpy()[104] == 1.5  # bumpless: resumes from the safe output it wrote


def test_frozen_sensor_switches_to_manual_until_the_operator_returns_to_auto(tmp_path):
    frozen_val = {}

    def freeze(y):
        return frozen_val.setdefault("y", y)

    auto = lambda k: {"auto": not (150 <= k < 152), "manual_u": 4.0}  # noqa: E731 - operator toggles at 150
    be = Faulty(sim(), dict.fromkeys(range(100, 120), freeze), extra=auto)
    cfg = config(tmp_path, io__noise_std=2.0, safety__reaction="manual", safety__frozen_samples=5)
    cfg["io"]["noise_std"] = 0.0
    be.inner = SimBackend(REELING.plant, y0=0.0, u0=0.0, noise_std=2.0, seed=1, setpoint=REELING.r)
    res, log, events = go(tmp_path, cfg, backend=be)
    assert_complete(log, 220)
    mode = log["mode"].to_numpy()
    first = int(np.flatnonzero(log["flags"].to_numpy() & Flags.FROZEN)[0])
    assert first == 104  # the 5th unchanged reading
    assert (mode[first:152] == "manual").all(), "manual latched until the operator's auto edge"
    assert np.all(log.u.to_numpy()[first:150] == 4.0)  # the operator's manual output
    assert (mode[152:] == "auto").all()
    assert any(e["event"] == "switched_to_manual" and e["k"] == first for e in events)
    assert any(e["event"] == "manual_released" and e["k"] == 152 for e in events)


def test_manual_auto_is_bumpless_and_limits_are_enforced(tmp_path):
    ops = lambda k: {"auto": not (100 <= k < 130), "manual_u": 50.0 if k < 115 else 6.5}  # noqa: E731
    be = Faulty(sim(), {}, extra=ops)
    d = REELING
    ctrl = d.controller(du_max=0.5)
    cfg = config(tmp_path, io__noise_std=0.0)
    res, log, events = go(tmp_path, cfg, backend=be, controller=ctrl)
    u = log.u.to_numpy()
    assert np.all((u >= 0.0) & (u <= 10.0)) and np.max(np.abs(np.diff(u))) <= 0.5 + 1e-12
    assert (log["mode"][100:130] == "manual").all()
    assert u[114] == 10.0  # manual 50 clamped to u_max (reached under the rate limit)
    assert u[129] == 6.5
    # no bump on the return to auto: the first automatic output continues from the manual one
    # (the change is the law's own increment for the small error left, well inside the rate limit)
    assert abs(u[130] - u[129]) < 0.25


def test_trip_latches_until_operator_reset(tmp_path):
    # bitumen tank heated past the trip limit: y scripted through 205 C; reset at 80 (still hot: refused)
    # and at 120 (cooled: accepted)
    hot = {k: 205.0 for k in range(50, 70)}
    ops = lambda k: {"trip_reset": k in (80, 120)}  # noqa: E731
    be = Faulty(sim("bitumen"), hot, extra=ops)
    for k in range(70, 100):
        be.faults[k] = 201.0 if k < 90 else 150.0
    cfg = config(
        tmp_path,
        plant="bitumen",
        samples=200,
        io__noise_std=0.0,
        safety__trip_high=200.0,
        safety__trip_output=0.0,
    )
    cfg["safety"]["reaction"] = "hold"
    res, log, events = go(tmp_path, cfg, backend=be)
    assert_complete(log, 200)
    u, mode = log.u.to_numpy(), log["mode"].to_numpy()
    assert np.all(u[50:120] == 0.0) and (mode[50:120] == "trip").all(), "valve closed while tripped"
    assert (mode[120:] == "auto").all()
    assert abs(u[120] - 0.0) < 1e-12  # bumpless restart from the closed valve
    names = [(e["event"], e["k"]) for e in events if e["event"].startswith("trip")]
    assert names == [("trip", 50), ("trip_reset_refused", 80), ("trip_reset", 120)]


def test_actuator_read_back_stops_windup(tmp_path):
    # the actuator is stuck at 2 V from sample 20 to 120: with the read-back tag the controller tracks it
    class Stuck(Faulty):
        def write(self, u, hb):
            super().write(u, hb)
            if 20 <= self.k < 120:
                self.inner._u = 2.0

    def extra_for(be):
        return lambda k: {"u_applied": 2.0 if 20 <= k < 120 else (be.written[-1][1] if be.written else 0.0)}

    out = {}
    for tracking in (True, False):
        be = Stuck(sim(), {})
        if tracking:
            be.extra = extra_for(be)
            be.tags = (*be.tags, "u_applied")
        _, log, _ = go(tmp_path, config(tmp_path, io__noise_std=0.0, log=f"t{tracking}.parquet"), backend=be)
        out[tracking] = log
    # without tracking the integral winds up and the computed output sits at u_max; with it, it stays near
    # the applied value, so after the release the overshoot is smaller
    assert out[False].u.to_numpy()[110] == 10.0
    assert out[True].u.to_numpy()[110] < 10.0
    ov = {t: np.max(out[t].y.to_numpy()[120:]) for t in out}
    assert ov[True] < ov[False]


def test_stop_writes_the_safe_output_and_flushes(tmp_path):
    stop = threading.Event()

    class Stopper(Faulty):
        def read(self):
            if self.k == 136:
                stop.set()
            return super().read()

    be = Stopper(sim(), {})
    cfg = config(tmp_path, samples=None, loop__safe_output=0.25)
    res = run(parse_config(cfg), resolve=resolve, backend=be, stop=stop)
    log = read_log(cfg["log"]["path"])
    assert res.reason == "stopped" and res.samples == 138
    assert_complete(log, 138)  # not a multiple of the chunk: the partial chunk is flushed too
    assert be.written[-1][1] == 0.25 and len(be.written) == 139
    events = read_events(str(tmp_path / "run.events.jsonl"))
    assert [e["event"] for e in events][-2:] == ["safe_output", "stop"]


def test_csv_replay_is_open_loop(tmp_path):
    ref = REELING.run(seed=0)
    import pandas as pd

    pd.DataFrame({"speed": ref.ym, "sp": ref.r}).to_csv(tmp_path / "rec.csv", index=False)
    cfg = config(tmp_path, samples=None, log="replay.csv")
    cfg["io"] = {"backend": "csv", "path": str(tmp_path / "rec.csv"), "y": "speed", "setpoint": "sp"}
    res, log, _ = go(tmp_path, cfg)
    assert res.reason == "end of data" and res.samples == ref.r.size
    np.testing.assert_allclose(log.u.to_numpy(), ref.u, atol=1e-9)  # the same inputs: the same decisions


def test_config_file_errors_name_every_field(tmp_path):
    text = """
[controller]
builtin = "reeling"
[loop]
dt = 0.5
safe_output = 0.0
setpoint = 1.0
tme_scale = 2.0
[io]
backend = "modbus"
host = "127.0.0.1"
port = 70000
[io.tags]
u = { table = "holding", address = 2 }
[safety]
reaction = "explode"
"""
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    msg = str(exc.value)
    assert "\n" not in msg
    for part in (
        "loop.tme_scale: unknown key",
        "io.modbus.port",
        "safety.y_range: missing",
        "safety.reaction",
    ):
        assert part in msg, msg
    good = config(tmp_path)
    bad = copy.deepcopy(good)
    bad["loop"]["setpoint"] = 5.0  # the scenario serves the setpoint already
    with pytest.raises(ConfigError, match="setpoint exactly once"):
        parse_config(bad)
    bad = copy.deepcopy(good)
    bad["loop"]["dt"] = 1.0
    with pytest.raises(ConfigError, match="designed for dt = 0.5"):
        run(parse_config(bad), resolve=resolve)


def test_controller_file_in_config_is_relative_to_the_config(tmp_path, monkeypatch):
    """controller.file and the sim plant are relative to the configuration, the log to the current
    directory (never beside the configuration, issue #20 item 5)."""
    monkeypatch.chdir(tmp_path)
    tmp_path = tmp_path.joinpath("cfg")
    tmp_path.mkdir()
    save_controller(REELING.controller(), tmp_path / "ctrl.toml")
    (tmp_path / "run.toml").write_text(
        '[controller]\nfile = "ctrl.toml"\n[loop]\ndt = 0.5\nsafe_output = 0.0\nsetpoint = 600.0\n'
        'samples = 5\ntime_scale = 1e6\nstatus = false\n[io]\nbackend = "sim"\nplant = "plant.toml"\n'
        '[safety]\ny_range = [0.0, 1500.0]\nreaction = "hold"\n[log]\npath = "out.csv"\n'
    )
    REELING.plant.save(tmp_path / "plant.toml")
    res = run(str(tmp_path / "run.toml"))
    assert res.samples == 5 and len(read_log(tmp_path.parent / "out.csv")) == 5
    assert not (tmp_path / "out.csv").exists()
    with pytest.raises(ConfigError, match="out-1.csv"):  # never overwritten; the free name is named
        run(str(tmp_path / "run.toml"))


def _rss() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * 4096


@pytest.mark.slow
@pytest.mark.skipif(
    not __import__("os").path.exists("/proc/self/statm"), reason="needs /proc (Linux) for RSS"
)
def test_soak_flat_memory(tmp_path):
    """10^5 samples, as fast as the loop goes, with the Parquet log: the resident set after the first
    20 % of the run grows by less than 8 MB to the end (keeping one row dict per sample would add
    ~40 MB, one float per sample ~3 MB)."""
    n = 100_000
    cfg = config(tmp_path, samples=n, loop__time_scale=1e12, log="soak.parquet")
    cfg["log"]["chunk"] = 2000
    be = SimBackend(REELING.plant, y0=0.0, u0=0.0, noise_std=2.0, seed=0, setpoint=np.full(n, 600.0))

    class Probe(Backend):
        tags = be.tags

        def __init__(self):
            self.mem = []

        def read(self):
            if be.core.k % 10_000 == 9_999:
                self.mem.append(_rss())
            return be.read()

        def write(self, u, hb):
            be.write(u, hb)

    probe = Probe()
    res = run(parse_config(cfg), resolve=resolve, backend=probe)
    print(f"soak: {res.samples} samples, RSS {[m // 1_000_000 for m in probe.mem]} MB")
    assert res.samples == n
    growth = probe.mem[-1] - probe.mem[1]
    assert growth < 8_000_000, f"memory grew by {growth} bytes over the run: {probe.mem}"
    log = read_log(tmp_path / "soak.parquet")
    assert len(log) == n and log.k.is_monotonic_increasing


@pytest.mark.slow
def test_deadlines_are_kept_at_a_5_ms_period(tmp_path):
    """2000 samples of a 0.5 s loop accelerated 100x (5 ms period): the schedule is start + k dt
    (no drift) and at most 20 % of the deadlines are missed on this shared 2-core machine (the figure
    is printed; on an idle machine it is 0)."""
    n = 2000
    cfg = config(
        tmp_path,
        samples=n,
        loop__time_scale=100.0,
        log="dl.parquet",
        io__scenario=False,
        loop__setpoint=600.0,
    )
    res, log, _ = go(tmp_path, cfg)
    print(f"deadlines: {res.missed} missed, {res.overruns} overruns of {n}")
    assert res.missed <= 0.2 * n
    # drift-free: sample k started no earlier than its deadline, and the run took ~ n periods
    wall = log.wall.to_numpy()
    period = 0.5 / 100.0
    assert np.all(wall >= log.tick.to_numpy() * period - 1e-3)
    assert wall[-1] <= (n + res.missed) * period + 1.0


class _FakeModbusSocket:
    """A Modbus TCP server in a socket's clothes: answers FC 1-4 and 16 from ``regs``/``bits`` and
    hands responses back a few bytes per ``recv`` (responses split over segments)."""

    def __init__(self, regs: dict[int, int], bits: dict[int, bool], refuse: bool = False) -> None:
        self.regs, self.bits, self.refuse = regs, bits, refuse
        self.out = b""
        self.written: list[tuple[int, list[int]]] = []

    def settimeout(self, timeout: float) -> None:
        assert 0 < timeout <= 1.0  # what is left of io.timeout = 1.0 for this request

    def sendall(self, frame: bytes) -> None:
        import struct

        tid, proto, length, unit = struct.unpack(">HHHB", frame[:7])
        assert proto == 0 and length == len(frame) - 6
        pdu = frame[7:]
        fc = pdu[0]
        if self.refuse:
            body = bytes([fc | 0x80, 2])
        elif fc in (1, 2):
            addr, count = struct.unpack(">HH", pdu[1:5])
            data = bytearray((count + 7) // 8)
            for i in range(count):
                data[i // 8] |= int(self.bits.get(addr + i, False)) << (i % 8)
            body = bytes([fc, len(data)]) + bytes(data)
        elif fc in (3, 4):
            addr, count = struct.unpack(">HH", pdu[1:5])
            data = b"".join(struct.pack(">H", self.regs.get(addr + i, 0)) for i in range(count))
            body = bytes([fc, len(data)]) + data
        else:
            assert fc == 16
            addr, count, nbytes = struct.unpack(">HHB", pdu[1:6])
            self.written.append((addr, list(struct.unpack(f">{count}H", pdu[6 : 6 + nbytes]))))
            body = pdu[:5]
        self.out += struct.pack(">HHHB", tid, 0, len(body) + 1, unit) + body

    def recv(self, n: int) -> bytes:
        chunk, self.out = self.out[: min(n, 5)], self.out[min(n, 5) :]
        return chunk


def test_modbus_frames_and_conversions_match_pymodbus():
    """The hand-built frames and conversions of ModbusBackend's per-sample path against pymodbus's own
    register encoders (the independent route): int16/uint16/float32, both word orders, scale and
    offset, coils/discrete bits, the u + heartbeat write, a refused request."""
    from types import SimpleNamespace

    from pymodbus.client import ModbusTcpClient as C

    from pidplus.errors import RuntimeIOError
    from pidplus.runtime import ModbusBackend
    from pidplus.runtime._config import ModbusTag, ModbusTags

    tags = ModbusTags(
        y=ModbusTag(table="input", address=3, word_order="little", scale=2.0, offset=-1.0),
        setpoint=ModbusTag(table="input", address=0, type="int16", scale=0.1),
        manual_u=ModbusTag(table="input", address=1, type="uint16", offset=5.0),
        u_applied=ModbusTag(table="holding", address=20),
        auto=ModbusTag(table="discrete", address=9),
        trip_reset=ModbusTag(table="discrete", address=2),
        u=ModbusTag(table="holding", address=10, word_order="little", scale=0.5),
        heartbeat=ModbusTag(table="holding", address=12, type="int16"),
    )
    regs: dict[int, int] = {}
    for addr, value, typ, order in (
        (3, 123.456, C.DATATYPE.FLOAT32, "little"),
        (0, -1234, C.DATATYPE.INT16, "big"),
        (1, 54321, C.DATATYPE.UINT16, "big"),
        (20, -7.5e-3, C.DATATYPE.FLOAT32, "big"),
    ):
        for i, r in enumerate(C.convert_to_registers(value, typ, word_order=order)):
            regs[addr + i] = r
    b = ModbusBackend(SimpleNamespace(tags=tags, host="127.0.0.1", port=1, timeout=1.0, device_id=7))
    b._sock = fake = _FakeModbusSocket(regs, {9: True, 2: False})
    out = b.read()
    f32 = float(np.float32(123.456))
    assert out == {
        "y": f32 * 2.0 - 1.0,
        "setpoint": -1234 * 0.1,
        "auto": True,
        "manual_u": 54321 + 5.0,
        "trip_reset": False,
        "u_applied": float(np.float32(-7.5e-3)),
    }
    b.write(-3.25, 40000)  # adjacent u (float32) and heartbeat: one request; heartbeat mod 32768
    expect = C.convert_to_registers(-3.25 / 0.5, C.DATATYPE.FLOAT32, word_order="little")
    expect += C.convert_to_registers(40000 % 32768, C.DATATYPE.INT16)
    assert fake.written == [(10, expect)]
    b._sock = _FakeModbusSocket(regs, {}, refuse=True)
    with pytest.raises(RuntimeIOError, match="refused the request"):
        b.read()
    assert b._sock is not None  # a refused request is not a lost connection


@pytest.mark.parametrize("reaction", ["hold", "safe"])
def test_operator_manual_wins_over_a_measurement_fault(tmp_path, reaction):
    """Issue #20: with auto = false, manual_u = 8 and y = NaN, "safe" wrote 0.0 and "hold" kept 8.0
    after the operator changed manual_u to 2.0. The documented precedence: the operator's manual
    output wins (clamped, rate-limited); the controller is not stepped on the bad reading."""
    ops = lambda k: {"auto": not (100 <= k < 140), "manual_u": 8.0 if k < 120 else 2.0}  # noqa: E731
    be = Faulty(sim(), dict.fromkeys(range(110, 130), math.nan), extra=ops)
    cfg = config(tmp_path, io__noise_std=0.0, safety__reaction=reaction)
    res, log, events = go(tmp_path, cfg, backend=be)
    u, mode, flags = log.u.to_numpy(), log["mode"].to_numpy(), log["flags"].to_numpy()
    assert (mode[100:140] == "manual").all() and (flags[110:130] & Flags.NONFINITE).all()
    assert np.all(u[110:120] == 8.0) and np.all(u[122:130] == 2.0)  # the operator's value, NaN or not
    assert np.isfinite(log["x0"].to_numpy()[130:]).all()  # the controller state never saw the NaN
    assert (mode[141:] == "auto").all()


def test_setpoint_faults_are_events_and_the_last_valid_setpoint_is_held(tmp_path):
    """Issue #20: a NaN or 1e300 setpoint was held but the row said auto, flags 0, no event."""
    bad_sp = {100: math.nan, 101: 1e300, 102: -math.inf}
    ops = lambda k: {"setpoint": bad_sp[k]} if k in bad_sp else {}  # noqa: E731
    be = Faulty(sim(), {}, extra=ops)
    be.tags = tuple(dict.fromkeys(be.tags))
    cfg = config(tmp_path, io__noise_std=0.0)
    res, log, events = go(tmp_path, cfg, backend=be)
    r, flags = log.r.to_numpy(), log["flags"].to_numpy()
    assert (flags[100:103] & Flags.SETPOINT).all() and not (flags[:100] & Flags.SETPOINT).any()
    assert np.all(r[100:103] == r[99]) and (log["mode"][100:103] == "auto").all()
    names = [(e["event"], e["k"]) for e in events if "setpoint" in e["event"]]
    assert names == [("invalid_setpoint", 100), ("setpoint_valid", 103)]


def test_a_read_back_outside_the_limits_never_makes_the_output_jump(tmp_path):
    """Issue #20: ``u_applied`` outside the limits made u jump by more than du_max. The written
    value is rate-limited against the last value written, whatever the read-back says."""
    ops = lambda k: {"u_applied": 50.0 if 100 <= k < 120 else (-40.0 if 120 <= k < 125 else 4.6)}  # noqa: E731
    be = Faulty(sim(), {}, extra=ops)
    ctrl = REELING.controller(du_max=0.5)
    cfg = config(tmp_path, io__noise_std=0.0)
    res, log, events = go(tmp_path, cfg, backend=be, controller=ctrl)
    u = log.u.to_numpy()
    assert np.all((u >= 0.0) & (u <= 10.0)) and np.max(np.abs(np.diff(u))) <= 0.5 + 1e-12


def test_reset_keeps_the_mode():
    """Issue #20: ``reset()`` in manual silently returned to auto."""
    from pidplus.runtime import BatchSDPPIDPlus

    ctrl = REELING.controller(du_max=0.5)
    ctrl.set_manual(3.0, bypass_rate=True)
    ctrl.reset()
    assert not ctrl.auto and ctrl.manual_u == 3.0
    assert ctrl.step(600.0, 600.0) == 3.0  # the manual output at once (the bypass kept too)
    ctrl.set_auto()
    ctrl.reset()
    assert ctrl.auto
    batch = BatchSDPPIDPlus(REELING.controller(), 3)
    batch.set_manual(np.array([1.0, 2.0, 3.0]))
    batch.reset()
    np.testing.assert_array_equal(batch.manual_u, [1.0, 2.0, 3.0])
