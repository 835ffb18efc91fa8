"""Design specifications for :class:`pidplus.SDPPIDPlus` (what to design; the numbers come later).

A specification is configuration only (scikit-learn style): the controller turns it into gains for
its model.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

__all__ = ["LQ", "Poles"]


@dataclass(frozen=True)
class LQ:
    """SDP-PID+/LQ (Section 3.3.1).

    Parameters
    ----------
    Q : scalar, diagonal, matrix or mapping {state name: weight}
        State weights (Eq. 27); names as in :func:`pidplus.control._nmss.state_names` (``"z"``, ``"e"``,
        ``"de"``, ``"e[k-2]"``, ``"u[k-1]"``...); names left out weigh 1.
    R : float
        Input weight (Eq. 26).
    frozen : mapping, optional
        Operating point at which {F'_k, g'_k} are frozen to solve Eq. (29) for P, passed to
        :meth:`pidplus.SDPModel.frozen` (e.g. ``{"y": 30.0}`` or ``{"u[k-2]": 0, "u[k-3]": 0}``).
        Not needed for a model with constant parameters.
    per_sample : bool
        Solve the Riccati equation at every sample (Eq. 28) from the current F_k, g_k, warm-started
        from the previous P, instead of freezing P (Eq. 30).
    scheduled : bool
        ``True`` (default): the gain follows the state-dependent F_k, g_k (Eq. 30).  ``False``: the
        gain is computed once at ``frozen`` and held: the *linear* PID+ used to separate what the
        state dependence buys.
    max_iter, tol : int, float
        Riccati iterations per sample and their relative stopping tolerance (``per_sample=True``).
    """

    Q: object = 1.0
    R: float = 1.0
    frozen: Mapping[str, float] | None = None
    per_sample: bool = False
    scheduled: bool = True
    max_iter: int = 200
    tol: float = 1e-10

    def __post_init__(self) -> None:
        if not (np.isfinite(self.R) and self.R > 0):
            raise ValueError(f"R must be a positive scalar, got {self.R}")
        if self.per_sample and not self.scheduled:
            raise ValueError("per_sample=True solves the Riccati equation at every sample; "
                             "it cannot be combined with scheduled=False")


@dataclass(frozen=True)
class Poles:
    """SDP-PID+/pole placement (Section 3.3.2).

    Parameters
    ----------
    poles : sequence of complex
        Closed-loop poles, one per NMSS state; complex ones in conjugate pairs.
    frozen : mapping, optional
        If given, the gains are computed once at this operating point and held (linear PID+);
        otherwise they are recomputed at every sample from the current parameters (SDP pole
        assignment: the closed loop keeps the same poles at every frozen instant).
    """

    poles: Sequence[complex] = field(default_factory=tuple)
    frozen: Mapping[str, float] | None = None

    def __post_init__(self) -> None:
        p = np.atleast_1d(np.asarray(self.poles, dtype=complex))
        if p.size == 0:
            raise ValueError("Poles needs the closed-loop poles, one per NMSS state")
        if np.any(np.abs(p) >= 1):
            raise ValueError(f"closed-loop poles must lie inside the unit circle, got {p}")
