"""The historian: every sample to Parquet or CSV in chunks, events to JSON lines.

Crash safety: rows are buffered and written ``chunk`` at a time.  A CSV log is appended (and
fsync'ed) chunk by chunk; a Parquet log is a *directory* of complete part files
(``run.parquet/part-000000.parquet`` ...), each written to a temporary name and renamed, because a
single Parquet file is unreadable until its footer is written at close.  Either way a crash loses
at most the rows of the unwritten chunk.  :func:`read_log` reads both forms.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pandas is optional (the cli/ident extras); only the annotation needs it here
    import pandas as pd

__all__ = ["Historian", "EventLog", "read_log", "read_events"]


class Historian:
    """Append per-sample rows (dicts with the same keys) to ``path`` (.parquet dir or .csv)."""

    def __init__(self, path: str | Path, chunk: int = 200) -> None:
        self.path = Path(path)
        self.chunk = int(chunk)
        self.kind = "parquet" if self.path.suffix == ".parquet" else "csv"
        if self.kind == "csv" and self.path.suffix != ".csv":
            raise ValueError(f"log path {self.path}: use a .parquet or .csv name")
        self._rows: list[dict[str, Any]] = []
        self._parts = 0
        self._columns: list[str] | None = None
        self.n_written = 0
        if self.path.exists():
            raise FileExistsError(
                f"log {self.path} exists already; choose a new name (a log is never overwritten)"
            )
        if self.kind == "parquet":
            import pyarrow as pa
            import pyarrow.parquet as pq

            # warm-up: the first write_table initialises pyarrow (~1 s); not inside the control loop
            pq.write_table(pa.table({"k": [0]}), pa.BufferOutputStream())

            self.path.mkdir(parents=True)
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)

    def append(self, row: dict[str, Any]) -> None:
        self._rows.append(row)
        if len(self._rows) >= self.chunk:
            self.flush()

    def flush(self) -> None:
        if not self._rows:
            return
        rows, self._rows = self._rows, []
        if self._columns is None:
            self._columns = list(rows[0])
        if self.kind == "parquet":
            import pyarrow as pa
            import pyarrow.parquet as pq

            table = pa.Table.from_pylist(rows)
            final = self.path / f"part-{self._parts:06d}.parquet"
            tmp = final.with_suffix(".tmp")
            pq.write_table(table, tmp)
            os.replace(tmp, final)
            self._parts += 1
        else:
            import csv

            new = not self.path.exists()
            with self.path.open("a", newline="", encoding="utf-8") as fh:
                w = csv.DictWriter(fh, fieldnames=self._columns)
                if new:
                    w.writeheader()
                w.writerows(rows)
                fh.flush()
                os.fsync(fh.fileno())
        self.n_written += len(rows)

    def close(self) -> None:
        self.flush()


class EventLog:
    """One JSON object per line (time, sample, event, reason, values); each line flushed at once."""

    def __init__(self, path: str | Path | None) -> None:
        self.path = None if path is None else Path(path)
        self._fh = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = self.path.open("a", encoding="utf-8")
        self.events: list[dict[str, Any]] = []  # the most recent ones, for the status line and tests
        self.count = 0

    def emit(self, event: str, k: int, t: float, **values: Any) -> dict[str, Any]:
        clean = {
            key: (None if isinstance(v, float) and not math.isfinite(v) else v) for key, v in values.items()
        }
        rec = {"time": time.time(), "k": k, "t": t, "event": event, **clean}
        self.count += 1
        self.events.append(rec)
        del self.events[:-100]
        if self._fh is not None:
            self._fh.write(json.dumps(rec) + "\n")
            self._fh.flush()
        return rec

    def close(self) -> None:
        if self._fh is not None:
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
