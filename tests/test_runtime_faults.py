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


@pytest.mark.parametrize("fault, reaction", [("malformed", "hold"), ("oversized", "safe")])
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
    down = np.flatnonzero(lost)  # the 4 failed reads, and the late samples before a reconnection
    assert len(log) == 30 and down[0] == 10 and 4 <= down.size <= 8, log[["k", "mode", "flags"]]
    np.testing.assert_array_equal(down, np.arange(10, 10 + down.size))
    assert np.isnan(log.u[lost]).all() and (log["mode"][~lost] == "auto").all()
    assert np.diff(log.wall.to_numpy()).max() <= 2 * TIMEOUT
    hbs = [hb for _, _, hb in srv.writes]
    assert hbs == list(range(1, 31 - down.size))  # one write per sample with an answer, consecutive
    # no write while the reads failed: between the 10th write and the 11th, >= 4 failed reads
    times = [w[0] for w in srv.writes]
    assert times[10] - times[9] >= 4 * (TIMEOUT if fault == "trickle" else 0.0) + 3 * PERIOD * 0.5
    ev = read_events(tmp_path / "run.events.jsonl")
    disc = [e for e in ev if e["event"] == "disconnected"]
    assert len(disc) == 4 and disc[0]["k"] == 10
    why = "no complete answer within io.timeout" if fault == "trickle" else "expected"
    assert all(why in e["reason"] for e in disc), disc
    assert srv.connections == 5


# ------------------------------------------------------------------------------- storage faults
def sim_config(tmp: Path, log: str, *, samples: int, extra_log: str = "", events: Path | None = None) -> Path:
    """The reeling machine simulated in-process (no network), 1 ms period, the log at ``log``."""
    ev = f'events = "{events}"\n' if events is not None else ""
    text = f"""[controller]
builtin = "reeling"
[loop]
dt = 0.5
time_scale = 500.0
samples = {samples}
safe_output = 0.0
status = false
[io]
backend = "sim"
plant = "reeling"
scenario = true
[safety]
y_range = [-100.0, 1500.0]
reaction = "hold"
[log]
path = "{log}"
{ev}chunk = 20
{extra_log}
"""
    path = tmp / "run.toml"
    path.write_text(text)
    return path


def in_tmpfs(
    mount: Path, size: str, cmd: list[str], cwd: Path, ro: bool = False
) -> subprocess.CompletedProcess:
    """Run ``cmd`` with a tiny tmpfs at ``mount`` (a private mount namespace: ``unshare -rm``)."""
    import shlex
    import shutil

    if shutil.which("unshare") is None:
        pytest.skip("no unshare(1): cannot mount a private tmpfs here")
    mount.mkdir(exist_ok=True)
    opts = f"size={size}" + (",ro" if ro else "")
    script = f"mount -t tmpfs -o {opts} tmpfs {shlex.quote(str(mount))} || exit 97; exec {shlex.join(cmd)}"
    out = subprocess.run(
        ["unshare", "-rm", "sh", "-c", script], cwd=cwd, env=ENV, capture_output=True, text=True, timeout=120
    )
    if out.returncode == 97 or "unshare:" in out.stderr:
        pytest.skip(f"cannot mount a tmpfs in a user namespace here: {out.stderr.strip()}")
    return out


def covered(written: list[int], events: list[dict]) -> list[int]:
    """Every sample k, once: the rows written plus the ranges the loss events count."""
    ks = list(written)
    for e in events:
        if e["event"] in ("log_rows_dropped", "log_rows_lost"):
            assert e["last_k"] - e["first_k"] + 1 == e["rows"]
            ks += range(e["first_k"], e["last_k"] + 1)
    return sorted(ks)


def test_full_disk_never_stops_control_and_every_row_is_accounted_for(tmp_path):
    """The historian on a 48 KB tmpfs (issue #20: ENOSPC after 80 samples, a traceback, a chunk
    lost): no traceback, control goes on to the last sample, the failure is an event, rows are
    retried from memory up to log.max_pending and every row is written or counted in an event."""
    mnt = tmp_path / "full"
    events = tmp_path / "events.jsonl"
    cfg = sim_config(
        tmp_path, f"{mnt}/run.parquet", samples=600, events=events, extra_log="max_pending = 100"
    )
    out = in_tmpfs(mnt, "48k", [*CLI, "run", str(cfg), "--json"], cwd=tmp_path)
    assert "Traceback" not in out.stderr, out.stderr
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["samples"] == 600
    ev = read_events(events)
    failed = [e for e in ev if e["event"] == "log_write_failed"]
    assert failed and "ENOSPC" in failed[0]["reason"], [e["event"] for e in ev]
    stop = ev[-1]
    assert stop["event"] == "stop" and stop["reason"] == "samples"
    assert stop["log_rows_written"] + stop["log_rows_dropped"] == 600
    assert 0 < stop["log_rows_written"] < 600  # the disk did fill up
    # the part files are gone with the namespace's tmpfs: the counts in the events are the record;
    # they cover every sample exactly once (the written prefix, then dropped and lost chunks)
    n = stop["log_rows_written"]
    assert covered(list(range(n)), ev) == list(range(600))


FLAKY = """
import errno, json, sys
import pyarrow.parquet as pq
from pidplus.cli.run import _builtin
from pidplus.runtime import run
real, calls = pq.write_table, [0]
def flaky(table, where, *a, **kw):  # call 1 is the historian's warm-up, 2 the first chunk
    calls[0] += 1
    if calls[0] in {fail}:
        raise OSError(errno.{code}, "injected")
    return real(table, where, *a, **kw)
pq.write_table = flaky
res = run(sys.argv[1], resolve=_builtin)
print(json.dumps({{"samples": res.samples, "reason": res.reason, "last_u": res.last_u, **res.info}}))
"""


@pytest.mark.parametrize("code", ["EIO", "EROFS"])
def test_failing_writes_are_retried_from_memory(tmp_path, code):
    cfg = sim_config(tmp_path, "run.parquet", samples=200)
    script = FLAKY.format(fail="{3, 4, 5}", code=code)
    out = subprocess.run(
        [sys.executable, "-c", script, str(cfg)],
        cwd=tmp_path,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr
    res = json.loads(out.stdout)
    assert res["samples"] == 200 and res["reason"] == "samples"
    assert res["log_rows_written"] == 200 and res["log_rows_dropped"] == 0
    log = read_log(tmp_path / "run.parquet")
    assert log.k.tolist() == list(range(200))  # every row, once, in order, after three failures
    ev = read_events(tmp_path / "run.events.jsonl")
    names = [e["event"] for e in ev]
    assert names.count("log_write_failed") == 1 and names.count("log_write_resumed") == 1
    fail = ev[names.index("log_write_failed")]
    assert code in fail["reason"] and fail["k"] == 39  # the second chunk (20 rows) was due at k = 39
    assert ev[names.index("log_write_resumed")]["rows"] == 80  # retried at k = 59, 79; written at 99


def test_on_error_stop_writes_the_safe_output_and_counts_the_lost_rows(tmp_path):
    cfg = sim_config(tmp_path, "run.parquet", samples=200, extra_log='on_error = "stop"')
    script = FLAKY.format(fail="set(range(3, 100))", code="ENOSPC")
    out = subprocess.run(
        [sys.executable, "-c", script, str(cfg)],
        cwd=tmp_path,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr
    res = json.loads(out.stdout)
    assert res["reason"] == "log write failed" and res["samples"] == 40 and res["last_u"] == 0.0
    assert res["log_rows_written"] == 20 and res["log_rows_dropped"] == 20
    ev = read_events(tmp_path / "run.events.jsonl")
    names = [e["event"] for e in ev]
    assert "safe_output" in names and names.index("log_write_failed") < names.index("safe_output")
    assert covered(list(range(20)), ev) == list(range(40))


def test_a_log_directory_that_cannot_be_written_is_refused_at_start_in_one_line(tmp_path):
    (tmp_path / "afile").write_text("not a directory")
    cfg = sim_config(tmp_path, "afile/run.parquet", samples=10)
    out = run_cli("run", str(cfg), cwd=tmp_path)
    assert out.returncode != 0 and "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot be written" in lines[0] and "afile" in lines[0], out.stderr
    # a read-only file system (EROFS), where even root cannot write
    mnt = tmp_path / "ro"
    cfg = sim_config(tmp_path, f"{mnt}/run.parquet", samples=10, events=tmp_path / "e.jsonl")
    out = in_tmpfs(mnt, "16k", [*CLI, "run", str(cfg)], cwd=tmp_path, ro=True)
    lines = out.stderr.strip().splitlines()
    assert out.returncode != 0 and len(lines) == 1 and "EROFS" in lines[0], out.stderr


# ------------------------------------------------------------------------------- exit status
def closed_port() -> int:
    import socket

    with socket.socket() as s:  # bound, never listening, closed: connections are refused
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("proto", ["modbus", "opcua"])
def test_a_run_that_never_connected_exits_1_in_one_line(tmp_path, proto):
    """Issue #20: exit 0 and "stopped (samples): 220 samples" against a plant that is not there, and
    over OPC UA a 24-line ``Exception ignored in: BaseEventLoop.__del__`` dump."""
    port = closed_port()
    cfg = modbus_config(tmp_path, port, samples=15)
    if proto == "opcua":
        text = cfg.read_text()
        io = text[text.index("[io]") : text.index("[safety]")]
        opc = f"""[io]
backend = "opcua"
url = "opc.tcp://127.0.0.1:{port}"
timeout = {TIMEOUT}
reconnect_min = 0.02
reconnect_max = 0.2
[io.tags]
y = {{ node = "ns=2;s=Plant.y" }}
u = {{ node = "ns=2;s=Plant.u" }}
"""
        cfg.write_text(text.replace(io, opc))
    out = run_cli("run", str(cfg), cwd=tmp_path)
    assert out.returncode == 1, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr  # no traceback, no "Exception ignored" dump
    assert lines[0].startswith("error: never connected to the plant") and "refused" in lines[0]
    assert "all 15 samples logged as disconnected" in lines[0]
    (tmp_path / "j").mkdir()
    out = run_cli("run", str(cfg), "--json", cwd=tmp_path / "j")
    assert out.returncode == 1 and json.loads(out.stdout)["ok"] is False
    assert json.loads(out.stderr.strip())["kind"] == "RunFailed"


def test_losing_the_plant_for_more_than_max_lost_exits_1(tmp_path):
    srv = FakeModbus(fault="malformed", faulty=range(5, 1000))
    try:
        cfg = modbus_config(tmp_path, srv.port, samples=20, extra="max_lost = 0.5")
        out = run_cli("run", str(cfg), cwd=tmp_path)
    finally:
        srv.close()
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 1 and len(lines) == 1, out.stderr
    assert "lost the plant for 15 of 20 samples (75%, more than loop.max_lost = 0.5)" in lines[0]


FLAKY_CSV = """
import errno, json, os, sys
from pidplus.cli.run import _builtin
from pidplus.runtime import run
real, calls = os.fsync, [0]
def flaky(fd):  # the append has written (part of) the chunk when fsync fails: it must be undone
    calls[0] += 1
    if calls[0] in (2, 3):
        raise OSError(errno.EIO, "injected")
    return real(fd)
os.fsync = flaky
res = run(sys.argv[1], resolve=_builtin)
print(json.dumps({"samples": res.samples, **res.info}))
"""


def test_a_failed_csv_append_is_truncated_and_retried_without_duplicates(tmp_path):
    cfg = sim_config(tmp_path, "run.csv", samples=100)
    out = subprocess.run(
        [sys.executable, "-c", FLAKY_CSV, str(cfg)],
        cwd=tmp_path,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr
    res = json.loads(out.stdout)
    assert res["samples"] == 100 and res["log_rows_written"] == 100
    log = read_log(tmp_path / "run.csv")
    assert log.k.tolist() == list(range(100))  # each row once: the failed appends were truncated


def test_an_event_log_on_a_full_disk_is_counted_not_raised(tmp_path):
    mnt = tmp_path / "full"
    # 1 600 samples: enough failure events after the disk fills that the event log's own appends
    # outgrow the page tmpfs gave it (with 400, whether one event failed depended on the run)
    cfg = sim_config(tmp_path, f"{mnt}/run.parquet", samples=1600, extra_log="max_pending = 60")
    out = in_tmpfs(mnt, "48k", [*CLI, "run", str(cfg), "--json"], cwd=tmp_path)
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr
    summary = json.loads(out.stdout)
    assert summary["samples"] == 1600 and summary["events_unwritten"] > 0
    assert summary["log_rows_written"] + summary["log_rows_dropped"] == 1600
