"""The historian: every sample to Parquet or CSV in chunks, events to JSON lines.

Crash safety: rows are buffered and written ``chunk`` at a time.  A CSV log is appended (and
fsync'ed) chunk by chunk; a Parquet log is a *directory* of complete part files
(``run.parquet/part-000000.parquet`` ...), each written to a temporary name and renamed, because a
single Parquet file is unreadable until its footer is written at close.  Either way a crash loses
at most the rows of the unwritten chunk.  :func:`read_log` reads both forms.
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pidplus.errors import ConfigError

if TYPE_CHECKING:  # pandas is optional (the cli/ident extras); only the annotation needs it here
    import pandas as pd

__all__ = ["Historian", "EventLog", "free_log_path", "read_log", "read_events"]


class Historian:
    """Append per-sample rows (dicts with the same keys) to ``path`` (.parquet dir or .csv).

    A failing write (a full disk, a read-only or failing device: any ``OSError``) never reaches
    the control loop: the rows stay in memory and the write is retried when the next chunk is
    due; at most ``max_pending`` rows are kept, the oldest chunk beyond that is dropped.  Each
    such step is reported through ``event(name, **values)``: ``log_write_failed`` (first failure
    of an episode, with the reason), ``log_write_resumed`` (rows written again), ``log_rows_dropped``
    and, at :meth:`close`, ``log_rows_lost`` (with ``rows``, ``first_k``, ``last_k``), so that
    ``n_written + n_dropped`` is always the number of rows appended.
    """

    def __init__(
        self,
        path: str | Path,
        chunk: int = 200,
        *,
        max_pending: int = 20_000,
        event: Callable[..., Any] | None = None,
    ) -> None:
        self.path = Path(path)
        self.chunk = int(chunk)
        self.max_pending = max(int(max_pending), self.chunk)
        self.kind = "parquet" if self.path.suffix == ".parquet" else "csv"
        if self.kind == "csv" and self.path.suffix != ".csv":
            raise ConfigError(f"log path {self.path}: use a .parquet or .csv name")
        self._rows: list[dict[str, Any]] = []
        self._parts = 0
        self._columns: list[str] | None = None
        self._event = event or (lambda name, **values: None)
        self.n_written = 0
        self.n_dropped = 0
        self.error: str | None = None  # the reason of the current write failure, None when writing
        if self.path.exists():
            raise ConfigError(
                f"log {self.path} exists already; choose a new name (a log is never overwritten; "
                f"`pidplus run` writes {free_log_path(self.path)} then)"
            )
        directory = self.path if self.kind == "parquet" else self.path.parent
        check_writable(directory, f"log {self.path}")
        if self.kind == "parquet":
            import pyarrow as pa
            import pyarrow.parquet as pq

            # warm-up: the first write_table initialises pyarrow (~1 s); not inside the control loop
            pq.write_table(pa.table({"k": [0]}), pa.BufferOutputStream())

    def append(self, row: dict[str, Any]) -> None:
        self._rows.append(row)
        if len(self._rows) % self.chunk == 0:  # a chunk is due (or, while failing, a retry)
            self.flush()

    def flush(self) -> None:
        if not self._rows:
            return
        try:
            self._write(self._rows)
        except Exception as exc:  # OSError, pyarrow's ArrowIOError...: storage never stops control
            reason = _reason(exc)
            if self.error is None:
                pending = len(self._rows)
                self._event("log_write_failed", reason=reason, rows_pending=pending, path=str(self.path))
            self.error = reason
            while len(self._rows) > self.max_pending:  # bounded: drop the oldest chunk, counted
                gone, self._rows = self._rows[: self.chunk], self._rows[self.chunk :]
                self._dropped("log_rows_dropped", gone)
            return
        n, self._rows = len(self._rows), []
        self.n_written += n
        if self.error is not None:
            self.error = None
            self._event("log_write_resumed", rows=n, rows_written=self.n_written)

    def _write(self, rows: list[dict[str, Any]]) -> None:
        if self._columns is None:
            self._columns = list(rows[0])
        if self.kind == "parquet":
            import pyarrow as pa
            import pyarrow.parquet as pq

            table = pa.Table.from_pylist(rows)
            final = self.path / f"part-{self._parts:06d}.parquet"
            tmp = final.with_suffix(".tmp")
            try:
                pq.write_table(table, tmp)
                os.replace(tmp, final)
            except BaseException:
                with contextlib.suppress(OSError):
                    tmp.unlink()
                raise
            self._parts += 1
        else:
            import csv

            new = not self.path.exists()
            size = 0 if new else self.path.stat().st_size
            with self.path.open("a", newline="", encoding="utf-8") as fh:
                try:
                    w = csv.DictWriter(fh, fieldnames=self._columns)
                    if new:
                        w.writeheader()
                    w.writerows(rows)
                    fh.flush()
                    os.fsync(fh.fileno())
                except BaseException:  # no half-written rows: back to the last complete chunk
                    with contextlib.suppress(OSError):
                        fh.truncate(size)
                    raise

    def _dropped(self, event: str, rows: list[dict[str, Any]]) -> None:
        self.n_dropped += len(rows)
        self._event(
            event,
            rows=len(rows),
            first_k=rows[0].get("k"),
            last_k=rows[-1].get("k"),
            reason=self.error,
            rows_dropped=self.n_dropped,
        )

    def close(self) -> None:
        self.flush()
        if self._rows:  # the last retry failed too: the rows are lost, and counted
            rows, self._rows = self._rows, []
            self._dropped("log_rows_lost", rows)


def free_log_path(path: str | Path) -> Path:
    """Return ``path``, or the first free numbered name ``stem-1.suffix``, ``stem-2.suffix``...

    A log is never overwritten: a second run with the same configuration writes the next number
    (its default event log ``<stem>.events.jsonl`` follows the log's name).
    """
    path = Path(path)
    n = 0
    candidate = path
    while candidate.exists() or candidate.with_suffix("").with_suffix(".events.jsonl").exists():
        n += 1
        candidate = path.with_name(f"{path.stem}-{n}{path.suffix}")
        if n > 100_000:
            raise ConfigError(f"log {path}: no free numbered name up to {candidate}; clean up the directory")
    return candidate


def check_writable(directory: Path, what: str) -> None:
    """Create ``directory`` if needed and prove it writable (a probe file), else a ConfigError."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
        probe = directory / f".pidplus-probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ConfigError(
            f"{what}: the directory {directory} cannot be written ({_reason(exc)}); choose a writable "
            "place for the log (log.path, or pidplus run --log PATH)"
        ) from None


def _reason(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.errno is not None:
        return f"{errno.errorcode.get(exc.errno, exc.errno)}: {exc.strerror or exc}"
    return f"{type(exc).__name__}: {exc}"


class EventLog:
    """One JSON object per line (time, sample, event, reason, values); each line flushed at once.

    A failing write of the event file is counted (``failed``) and never raised: the events stay
    available in memory (the last 100) and in the run's summary.
    """

    def __init__(self, path: str | Path | None) -> None:
        self.path = None if path is None else Path(path)
        self._fh = None
        if self.path is not None:
            check_writable(self.path.parent, f"event log {self.path}")
            try:
                self._fh = self.path.open("a", encoding="utf-8")
            except OSError as exc:
                raise ConfigError(f"event log {self.path}: cannot be opened ({_reason(exc)})") from None
        self.events: list[dict[str, Any]] = []  # the most recent ones, for the status line and tests
        self.count = 0
        self.failed = 0

    def emit(self, event: str, k: int, t: float, **values: Any) -> dict[str, Any]:
        clean = {
            key: (None if isinstance(v, float) and not math.isfinite(v) else v) for key, v in values.items()
        }
        rec = {"time": time.time(), "k": k, "t": t, "event": event, **clean}
        self.count += 1
        self.events.append(rec)
        del self.events[:-100]
        if self._fh is not None:
            try:
                self._fh.write(json.dumps(rec) + "\n")
                self._fh.flush()
            except OSError:
                self.failed += 1
        return rec

    def close(self) -> None:
        if self._fh is not None:
            with contextlib.suppress(OSError):
                self._fh.close()
            self._fh = None


def read_log(path: str | Path) -> pd.DataFrame:
    """Read the sample log as a pandas DataFrame (a Parquet directory or file, or a CSV file)."""
    import pandas as pd

    path = Path(path)
    if path.suffix == ".parquet":
        if path.is_dir():
            parts = sorted(path.glob("part-*.parquet"))
            if not parts:
                return pd.DataFrame()
            return pd.concat([pd.read_parquet(p) for p in parts], ignore_index=True)
        return pd.read_parquet(path)
    return pd.read_csv(path)


def read_events(path: str | Path) -> list[dict[str, Any]]:
    """Read the events of a JSON-lines event log."""
    with Path(path).open(encoding="utf-8") as fh:
        return [json.loads(line) for line in fh if line.strip()]
