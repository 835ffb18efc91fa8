"""Plant-floor faults against `pidplus run` in a separate process on 127.0.0.1 (issue #20).

A misbehaving Modbus server (tests/modbus_fake.py, a thread of this test) answers some reads with
a malformed, wrong-transaction, oversized or trickling reply; the run must treat each as "no
answer" within io.timeout (a deadline per request), run the documented reaction, keep its period
within 2 x timeout and go on.  Timings are short (timeout 0.25 s, period 0.1 s).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pidplus.runtime import Flags, read_events, read_log

pytest.importorskip("pymodbus")
sys.path.insert(0, str(Path(__file__).parent))
from modbus_fake import FakeModbus

SRC = Path(__file__).resolve().parents[1] / "src"
ENV = {**os.environ, "PYTHONPATH": str(SRC) + os.pathsep + os.environ.get("PYTHONPATH", "")}
CLI = [sys.executable, "-c", "import sys; from pidplus.cli import app; sys.argv[0] = 'pidplus'; app()"]
TIMEOUT = 0.25
PERIOD = 0.1


def run_cli(*args: str, cwd: Path, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CLI, *args], cwd=cwd, env=ENV, capture_output=True, text=True, timeout=timeout)


def modbus_config(tmp: Path, port: int, *, samples: int, reaction: str = "hold", extra: str = "") -> Path:
    text = f"""[controller]
builtin = "reeling"
[loop]
dt = 0.5
time_scale = {0.5 / PERIOD}
samples = {samples}
setpoint = 500.0
safe_output = 0.0
status = false
{extra}
[io]
backend = "modbus"
host = "127.0.0.1"
port = {port}
timeout = {TIMEOUT}
reconnect_min = 0.02
reconnect_max = 0.2
[io.tags]
y = {{ table = "holding", address = 0 }}
u = {{ table = "holding", address = 2 }}
heartbeat = {{ table = "holding", address = 4, type = "int16" }}
[safety]
y_range = [-100.0, 1500.0]
reaction = "{reaction}"
[log]
path = "run.parquet"
chunk = 10
"""
    path = tmp / "run.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("fault", ["malformed", "oversized"])
@pytest.mark.parametrize("reaction", ["hold", "safe"])
def test_malformed_reply_is_no_answer_the_reaction_is_written(tmp_path, fault, reaction):
    """``00 01 00 00 00 02 01 03`` (function 3, no byte count): the reaction's output is written with
    the heartbeat on the same connection, every sample is logged, the loop goes on."""
    srv = FakeModbus(fault=fault, faulty=range(10, 20))
    try:
        cfg = modbus_config(tmp_path, srv.port, samples=35, reaction=reaction)
        out = run_cli("run", str(cfg), "--json", cwd=tmp_path)
    finally:
        srv.close()
    assert "Traceback" not in out.stderr and "Exception ignored" not in out.stderr, out.stderr
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["samples"] == 35
    log = read_log(tmp_path / "run.parquet")
    bad = (log["flags"].to_numpy() & Flags.NO_ANSWER) != 0
    assert len(log) == 35 and bad.sum() == 10 and bad[10:20].all()
    assert (log["mode"][bad] == reaction).all() and np.isnan(log.y[bad]).all()
    u = log.u.to_numpy()
    expect = u[9] if reaction == "hold" else 0.0
    assert np.allclose(u[10:20], expect)  # hold: the last output; safe: loop.safe_output
    assert (log["mode"][20:] == "auto").all()
    # every sample wrote u and the heartbeat (the runtime is alive and applies its reaction)
    assert [hb for _, _, hb in srv.writes] == list(range(1, 36))
    assert np.allclose([w[1] for w in srv.writes], u, atol=1e-4 * 1500)  # float32 on the wire
    assert np.diff(log.wall.to_numpy()).max() <= 2 * TIMEOUT
    ev = read_events(tmp_path / "run.events.jsonl")
    na = [e for e in ev if e["event"] == "no_answer"]
    assert len(na) == 1 and na[0]["k"] == 10 and "malformed" in na[0]["reason"]
    assert not [e for e in ev if e["event"] == "disconnected"]


@pytest.mark.parametrize("fault", ["trickle", "wrong_tid"])
def test_trickling_or_wrong_transaction_reply_drops_the_connection_within_the_timeout(tmp_path, fault):
    """Bytes 0.9 x timeout apart (issue #20: 0.9 s with timeout 1.0 blocked a read for 11.8 s), or a
    reply for another transaction: no answer within io.timeout of the request, the stream is out
    of step so the connection is dropped: rows flagged disconnected, nothing written (no
    heartbeat: the PLC watchdog's signal), reconnected, heartbeat resumed where it stopped."""
    srv = FakeModbus(fault=fault, faulty=range(10, 14), gap=0.9 * TIMEOUT)
    try:
        cfg = modbus_config(tmp_path, srv.port, samples=30)
        out = run_cli("run", str(cfg), "--json", cwd=tmp_path)
    finally:
        srv.close()
    assert "Traceback" not in out.stderr, out.stderr
    assert out.returncode == 0, out.stderr
    log = read_log(tmp_path / "run.parquet")
    lost = (log["flags"].to_numpy() & Flags.DISCONNECTED) != 0
    assert len(log) == 30 and lost[10:14].all() and lost.sum() == 4, log[["k", "mode", "flags"]]
    assert np.isnan(log.u[lost]).all() and (log["mode"][~lost] == "auto").all()
    assert np.diff(log.wall.to_numpy()).max() <= 2 * TIMEOUT
    hbs = [hb for _, _, hb in srv.writes]
    assert hbs == list(range(1, 27))  # 26 writes, the heartbeat consecutive across the gap
    # no write while the reads failed: between the 10th write and the 11th, >= 4 failed reads
    times = [w[0] for w in srv.writes]
    assert times[10] - times[9] >= 4 * (TIMEOUT if fault == "trickle" else 0.0) + 3 * PERIOD * 0.5
    ev = read_events(tmp_path / "run.events.jsonl")
    disc = [e for e in ev if e["event"] == "disconnected"]
    assert [e["k"] for e in disc] == [10, 11, 12, 13]
    why = "no complete answer within io.timeout" if fault == "trickle" else "expected"
    assert all(why in e["reason"] for e in disc), disc
    assert srv.connections == 5
