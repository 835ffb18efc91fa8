"""Input checks shared by the identification functions (Section 2 of the paper).

Every estimator in :mod:`pidplus.ident` (``sriv``, ``search``, ``sdp``, ``fit``) calls
:func:`check_io` first so that bad data fail early with a message that names the problem
instead of surfacing later as a singular matrix or a NaN estimate.

Contract (used by colleagues' modules, keep it stable)
------------------------------------------------------
``check_io(u, y, min_samples=None, allow_nan=False, *, purpose=None) -> (u, y)``
    returns two contiguous 1-D ``float64`` arrays of equal length, or raises
    :class:`IdentInputError` (a ``ValueError``) / ``TypeError``.
``check_orders(n, m, delay) -> (n, m, delay)``
    validates a model triad {n, m, delta} (Eq. 3-4) and returns it as Python ints.
``min_samples_for(n, m, delay, n_params) -> int``
    the smallest record length for which a fit of that triad is determined.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pidplus.errors import DataError

__all__ = [
    "IdentInputError",
    "check_io",
    "check_orders",
    "min_samples_for",
]


class IdentInputError(DataError):
    """Raised when the data or the model orders cannot be used for identification.

    A :class:`pidplus.errors.DataError` (hence a ``ValueError``): the command line prints it as
    one line and exits with code 1.
    """


def _as_signal(x: Any, name: str) -> NDArray[np.float64]:
    """Convert ``x`` to a 1-D float64 array, naming ``name`` in every error."""
    if x is None:
        raise TypeError(f"{name} is None: expected a 1-D sequence of numbers")
    arr = np.asarray(x)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.bool_)):
        raise TypeError(f"{name} has dtype {arr.dtype}: expected real numbers")
    if np.iscomplexobj(arr):
        raise TypeError(f"{name} is complex: expected real numbers")
    if arr.ndim != 1:
        raise IdentInputError(
            f"{name} must be 1-D (one sample per element), got an array of shape {arr.shape}; "
            f"for a single channel pass {name}.ravel()"
        )
    return np.ascontiguousarray(arr, dtype=np.float64)


def check_io(
    u: Any,
    y: Any,
    min_samples: int | None = None,
    allow_nan: bool = False,
    *,
    purpose: str | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Validate an input/output record for identification.

    Parameters
    ----------
    u, y : array_like
        Input and output samples u_k, y_k, k = 0..N-1 (Eq. 3 of the paper). Any 1-D sequence
        of real numbers (list, numpy array, pandas Series).
    min_samples : int, optional
        Smallest acceptable record length (for example from :func:`min_samples_for`). When
        NaNs are allowed the count is of samples where both u and y are finite.
    allow_nan : bool, default False
        Accept NaN (but never +-inf) in u and y. NaN marks a missing sample; only estimators
        that handle missing data (the Kalman filter / fixed-interval smoother of the SDP
        estimation, Section 2.2) should set this.
    purpose : str, optional
        Appended to the too-few-samples message, e.g. ``"for n=2, m=2, delay=1"``.

    Returns
    -------
    u, y : ndarray of float64
        Contiguous 1-D arrays of equal length.

    Raises
    ------
    TypeError
        Non-numeric or complex data, or ``None``.
    IdentInputError
        Not 1-D, lengths differ, too few samples, non-finite values, a constant input
        (which does not excite the system) or a constant output (nothing to identify).
    """
    u_arr = _as_signal(u, "u")
    y_arr = _as_signal(y, "y")
    if u_arr.shape[0] != y_arr.shape[0]:
        raise IdentInputError(
            f"u and y have different lengths (len(u)={u_arr.shape[0]}, len(y)={y_arr.shape[0]}): "
            "each input sample needs its output sample"
        )
    for name, arr in (("u", u_arr), ("y", y_arr)):
        bad_inf = np.isinf(arr)
        if bad_inf.any():
            first = int(np.flatnonzero(bad_inf)[0])
            raise IdentInputError(
                f"{name} contains {int(bad_inf.sum())} infinite value(s) (first at index {first})"
            )
        bad_nan = np.isnan(arr)
        if bad_nan.any() and not allow_nan:
            first = int(np.flatnonzero(bad_nan)[0])
            raise IdentInputError(
                f"{name} contains {int(bad_nan.sum())} NaN value(s) (first at index {first}); "
                "this estimator needs complete data (remove or interpolate the gaps, or use an "
                "estimator that accepts allow_nan=True)"
            )
    finite = np.isfinite(u_arr) & np.isfinite(y_arr)
    n_ok = int(finite.sum())
    if n_ok == 0:
        raise IdentInputError("u and y have no sample where both are finite")
    if min_samples is not None and n_ok < int(min_samples):
        what = " (finite)" if n_ok < u_arr.shape[0] else ""
        tail = f" {purpose}" if purpose else ""
        raise IdentInputError(
            f"too few samples: {n_ok}{what} but at least {int(min_samples)} are needed{tail}"
        )
    for name, arr in (("u", u_arr), ("y", y_arr)):
        vals = arr[np.isfinite(arr)]
        if vals.size < 2 or np.ptp(vals) == 0.0:
            std = float(np.std(vals)) if vals.size else 0.0
            if name == "u":
                raise IdentInputError(f"u is constant (std {std:g}): the input does not excite the system")
            raise IdentInputError(f"y is constant (std {std:g}): the output shows no response to identify")
    return u_arr, y_arr


def check_orders(n: Any, m: Any, delay: Any) -> tuple[int, int, int]:
    """Validate a transfer-function triad {n, m, delta} (Eqs. 3-4 of the paper).

    Parameters
    ----------
    n : int
        Denominator order (number of a_i), ``n >= 0`` (``n = 0`` is an FIR model).
    m : int
        Number of numerator parameters b_delta .. b_(delta+m-1), ``m >= 1``.
    delay : int
        Pure time delay delta in samples, ``delay >= 0``.

    Returns
    -------
    (n, m, delay) : tuple of int
    """
    out = []
    for name, val, lo in (("n", n, 0), ("m", m, 1), ("delay", delay, 0)):
        if isinstance(val, bool) or not isinstance(val, numbers.Integral):
            if isinstance(val, numbers.Real) and float(val).is_integer():
                val = math.trunc(val)  # = int(val); typeshed's numbers.Real has no __int__
            else:
                raise TypeError(f"{name} must be an integer, got {val!r}")
        val = int(val)
        if val < lo:
            raise IdentInputError(f"{name} must be >= {lo}, got {val}")
        out.append(val)
    return out[0], out[1], out[2]


def min_samples_for(n: int, m: int, delay: int, n_params: int | None = None) -> int:
    """Smallest record length for a fit of the triad {n, m, delta}.

    The regression uses samples k >= L = max(n, delta + m - 1) and needs more equations than
    unknowns so that the residual variance is defined: ``N - L > n_params``.

    Parameters
    ----------
    n, m, delay : int
        The triad.
    n_params : int, optional
        Number of estimated parameters (default ``n + m``).
    """
    p = n + m if n_params is None else int(n_params)
    lag = max(n, delay + m - 1)
    return lag + p + 1
