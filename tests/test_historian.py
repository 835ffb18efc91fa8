"""The historian's crash safety (runtime/_log.py), read from disk BEFORE close().

Every other log test reads the file after ``close()``, which flushes whatever is buffered; the
promise of the module is stronger: rows are on disk chunk by chunk, so a crash loses at most the
unwritten chunk.  Here the log is read after every append (chunk = 3: after 3 rows, 3 rows on
disk), and a separate process writing rows is killed with SIGKILL (no close, no atexit): the rows
on disk are at least the rows it reported appended minus one chunk, in order, and readable.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pandas as pd
import pytest

from pidplus.runtime import read_log
from pidplus.runtime._log import Historian

pytest.importorskip("pyarrow")


def _on_disk(path: Path) -> pd.DataFrame:
    """What a reader sees now (a CSV log that has no chunk yet does not exist)."""
    if path.suffix == ".csv" and not path.exists():
        return pd.DataFrame()
    return read_log(path)


def _row(i: int) -> dict:
    return {"k": i, "t": 0.5 * i, "y": 1.0 + i / 7.0, "u": -float(i), "status": "ok" if i % 2 else "held"}


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
@pytest.mark.parametrize("chunk", [1, 3])
def test_every_full_chunk_is_on_disk_before_close(tmp_path, suffix, chunk):
    path = tmp_path / f"run{suffix}"
    h = Historian(path, chunk=chunk)
    for i in range(1, 11):
        h.append(_row(i))
        df = _on_disk(path)
        complete = i - i % chunk  # rows of the complete chunks
        assert complete <= len(df) <= i, (i, len(df))
        if len(df):
            assert df["k"].tolist() == list(range(1, len(df) + 1))
            assert df["y"].tolist() == [_row(j)["y"] for j in range(1, len(df) + 1)]
    h.close()
    assert len(read_log(path)) == 10  # close() writes the partial chunk


_WRITER = textwrap.dedent("""
    import sys, time
    from pidplus.runtime._log import Historian
    h = Historian(sys.argv[1], chunk=int(sys.argv[2]))
    t_end = time.monotonic() + 60.0   # bounded: at most 60 s and 100000 rows
    i = 0
    while i < 100000 and time.monotonic() < t_end:
        i += 1
        h.append({"k": i, "t": 0.5 * i, "y": 1.0 + i / 7.0, "u": -float(i), "status": "ok"})
        print(i, flush=True)
        time.sleep(0.002)
""")


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL (POSIX)")
@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_rows_survive_a_kill_9_of_the_writing_process(tmp_path, suffix):
    path = tmp_path / f"run{suffix}"
    chunk = 3
    env = dict(os.environ)
    src = str(Path(__file__).resolve().parents[1] / "src")
    env["PYTHONPATH"] = os.pathsep.join([src, env.get("PYTHONPATH", "")])
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(path), str(chunk)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    reported = 0
    deadline = time.monotonic() + 60.0
    try:
        assert proc.stdout is not None
        while reported < 40 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            reported = int(line)
        os.kill(proc.pid, signal.SIGKILL)  # mid-run: no close(), no flush, no atexit
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    assert reported >= 40, proc.stderr.read() if proc.stderr else ""
    df = _on_disk(path)
    assert len(df) >= reported - chunk, (len(df), reported)
    n = len(df)
    assert df["k"].tolist() == list(range(1, n + 1))  # in order, none torn or doubled
    assert df["y"].tolist() == [1.0 + i / 7.0 for i in range(1, n + 1)]
