"""Lag-indexed signal histories for many runs at once, with O(N) pushes (no row shifting).

Hand-written because the vectorised simulators push one row per sample and read the history
as a lag-indexed array ``H[i] = x_(k-i)`` (the convention of ``docs/architecture.md``); shifting
all rows every sample (``np.roll`` or ``H[1:] = H[:-1]``) costs ``depth`` row copies per sample,
while a window sliding down a larger buffer costs one, plus an occasional block copy.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["LagBuffer"]


class LagBuffer:
    """A lag-indexed history of ``n_runs`` signals.

    ``view()[i]`` (i >= 1) is the value pushed ``i`` pushes ago; ``view()[0]`` is a placeholder for
    the current, not yet known, sample (it holds a stale value and must not be read).  With
    ``dup=True`` the layout is ``[placeholder, newest, newest, older, ..]``: the controller reads u
    at chi_(k+1) with the unknown u_k replaced by the newest applied input.

    Parameters
    ----------
    depth : int
        Number of past values kept (the largest lag read).
    n_runs : int
        Columns.
    fill : float
        Initial value of the past.
    dup : bool
        Keep the newest value twice (see above).
    head : int, optional
        Rows of the view before the newest value (default 1, or 2 with ``dup``); ``head=2`` without
        ``dup`` gives the layout of ``dup`` with a stale row 1, for readers that never read it.
    spare : int
        Pushes between block copies of the live window.
    """

    def __init__(
        self, depth: int, n_runs: int, fill: float, *, dup: bool = False, head: int | None = None,
        spare: int = 128,
    ) -> None:
        self.head = (2 if dup else 1) if head is None else int(head)  # rows before the newest value
        if dup and self.head != 2:
            raise ValueError("dup=True needs head=2")
        self.dup = dup
        self.rows = int(depth) + self.head
        self.buf = np.full((self.rows + max(int(spare), 1), int(n_runs)), float(fill))
        self.start = self.buf.shape[0] - self.rows  # first row of the view
        self.buf[self.start] = np.nan

    def view(self) -> NDArray[np.float64]:
        """Return the lag-indexed history, shape (depth + 1, n_runs) (depth + 2 with ``dup``)."""
        return self.buf[self.start : self.start + self.rows]

    def push(self, row: NDArray[np.float64] | float) -> None:
        """Make ``row`` the newest value."""
        if self.start == 0:  # move the live window to the top of the buffer (every `spare` pushes)
            top = self.buf.shape[0] - self.rows
            self.buf[top:] = self.buf[: self.rows].copy()
            self.start = top
        self.start -= 1
        s = self.start
        self.buf[s + self.head] = row
        if self.dup:
            self.buf[s + 1] = row

    def unpush(self, cols: NDArray[np.bool_]) -> None:
        """Undo the last push for the columns ``cols`` (a boolean mask): their history shifts back.

        The row that push dropped is still in the buffer, just below the view (a push only writes
        above it, and the block copy leaves the old window intact), so nothing needs saving.
        """
        s, h, R = self.start, self.head, self.rows
        w = self.buf[s : s + R + 1]  # the view and the dropped row
        w[h:R, cols] = w[h + 1 : R + 1, cols]
        if self.dup:
            w[1, cols] = w[2, cols]

