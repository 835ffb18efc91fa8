"""Figures in the style of the paper's Figures 7 and 12 (output with setpoint and band; input)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["plot_closed_loop", "save_figure", "time_axis"]


def save_figure(fig: Any, path: str | Path, dpi: int = 110) -> Path:
    """Save a matplotlib figure as a PNG (creating the folder) and close it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def time_axis(t: np.ndarray) -> tuple[np.ndarray, str]:
    """Return a time axis in s, min or h (whichever reads best for the span) and its label.

    Parameters
    ----------
    t : ndarray
        Sample times in seconds.

    Returns
    -------
    (ndarray, str)
        The scaled times and the axis label (``"time (h)"``...).
    """
    t = np.asarray(t, dtype=float)
    span = float(t[-1] - t[0]) if t.size else 0.0
    if span > 3 * 3600:
        return t / 3600.0, "time (h)"
    if span > 600:
        return t / 60.0, "time (min)"
    return t, "time (s)"


_time_axis = time_axis  # the former private name


def plot_closed_loop(
    runs: Mapping[str, Any],
    path: str | Path,
    *,
    band: float | None = 0.05,
    y_label: str = "y",
    u_label: str = "u",
    title: str | None = None,
    limits: Mapping[str, float] | None = None,
) -> Path:
    """Plot one or more closed-loop runs (``{label: SimResult}``) and save a PNG.

    The top panel shows the process outputs with the setpoint and its +/- ``band`` tolerance (as in
    Figure 7); the bottom panel the control inputs.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    first = next(iter(runs.values()))
    t, xlabel = time_axis(first.t)
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True, height_ratios=[3, 2])
    ax1.plot(t, first.r, "k--", lw=1.2, label="setpoint")
    if band:
        ax1.fill_between(t, first.r * (1 - band), first.r * (1 + band), color="0.85",
                         label=f"±{band * 100:g} % band")
    for label, res in runs.items():
        ax1.plot(t, res.y, lw=1.4, label=label)
        ax2.step(t, res.u, where="post", lw=1.2, label=label)
    for name, value in (limits or {}).items():
        lo, hi = ax1.get_ylim()
        if lo - 0.2 * (hi - lo) <= value <= hi + 0.2 * (hi - lo):
            ax1.axhline(value, color="r", lw=0.8, ls=":", label=name.replace("_", " "))
    if first.u_limits is not None:
        for v in first.u_limits:
            if np.isfinite(v):
                ax2.axhline(v, color="0.5", lw=0.8, ls=":")
    ax1.set_ylabel(y_label)
    ax2.set_ylabel(u_label)
    ax2.set_xlabel(xlabel)
    ax1.legend(loc="best", fontsize=8)
    if len(runs) > 1:
        ax2.legend(loc="best", fontsize=8)
    ax1.grid(alpha=0.3)
    ax2.grid(alpha=0.3)
    if title:
        ax1.set_title(title)
    fig.tight_layout()
    return save_figure(fig, path)
