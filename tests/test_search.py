"""Tests of pidplus.ident._search: triad identification by YIC / R_T^2 (Section 2.2 of the paper)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy.signal import lfilter

from pidplus.ident import IdentInputError, search
from pidplus.ident._search import COLUMNS, CRITERIA


def _prbs(rng: np.random.Generator, n_obs: int, hold: int) -> np.ndarray:
    return np.repeat(rng.choice([-1.0, 1.0], n_obs // hold + 1), hold)[:n_obs]


def _random_levels(rng: np.random.Generator, n_obs: int, lo: float, hi: float) -> np.ndarray:
    """Random levels held for a random 3..10 samples (no spectral nulls)."""
    holds = rng.integers(3, 11, n_obs)
    return np.repeat(rng.uniform(lo, hi, n_obs), holds)[:n_obs]


def _best(df: pd.DataFrame) -> tuple[int, int, int]:
    row = df.iloc[0]
    return int(row["n"]), int(row["m"]), int(row["delay"])


@pytest.mark.parametrize("noise", [0.05, 0.10])
def test_bitumen_linear_model_ranked_first(noise: float) -> None:
    """Linear TF of the bitumen tank (Eq. 37 at an operating point, {1, 1, 3})."""
    rng = np.random.default_rng(37)
    n_obs = 1500
    u = 40.0 + 20.0 * _prbs(rng, n_obs, 8)  # valve opening (%)
    x = lfilter([0, 0, 0, 0.063], [1.0, -0.9], u)
    y = 90.0 + x + noise * x.std() * rng.standard_normal(n_obs)  # temperature with a DC level
    df = search(u, y, offset=True, n_jobs=1)
    assert list(df.columns) == COLUMNS
    assert len(df) == 3 * 3 * 6
    assert _best(df) == (1, 1, 3)
    assert df.iloc[0]["ok"] and df.iloc[0]["rt2"] > 0.95
    assert df.attrs["criterion"] == "yic" and df.attrs["nobs"] == n_obs


@pytest.mark.parametrize("noise", [0.05, 0.10])
def test_reeling_linear_model_ranked_first(noise: float) -> None:
    """Linear TF of the reeling machine (Eq. 40 constant terms: a1 = 0.2836, b3 = 192.0957)."""
    rng = np.random.default_rng(40)
    n_obs = 1500
    u = _random_levels(rng, n_obs, 0.0, 10.0)  # motor voltage 0-10 V
    x = lfilter([0, 0, 0, 192.0957], [1.0, 0.2836], u)
    y = x + noise * x.std() * rng.standard_normal(n_obs)
    df = search(u, y, offset=True, n_jobs=1)
    assert _best(df) == (1, 1, 3)
    # R_T^2 alone cannot tell: over-parametrised triads fit as well, YIC penalises them
    true_rt2 = df.loc[(df.n == 1) & (df.m == 1) & (df.delay == 3), "rt2"].item()
    assert df["rt2"].max() - true_rt2 < 1e-3


def test_serial_and_parallel_identical() -> None:
    """Bit-identical tables; N > 10^4 so that a multi-threaded BLAS would split the dot products."""
    rng = np.random.default_rng(1)
    u = _prbs(rng, 30_000, 5)
    x = lfilter([0, 0, 0.5, 0.3], [1.0, -1.2, 0.5], u)
    y = x + 0.1 * x.std() * rng.standard_normal(u.size)
    kw = dict(n=[1, 2, 3], m=[1, 2], delay=[1, 2, 3])
    serial = search(u, y, n_jobs=1, criterion="bic", **kw)
    parallel = search(u, y, n_jobs=2, criterion="bic", **kw)
    pd.testing.assert_frame_equal(serial, parallel, check_exact=True)
    assert _best(serial) == (2, 2, 2)


@pytest.mark.parametrize("criterion", sorted(CRITERIA))
def test_sorting_by_criterion_and_flagged_rows_last(criterion: str) -> None:
    rng = np.random.default_rng(2)
    u = _prbs(rng, 30, 3)  # short: the largest triads cannot be fitted
    x = lfilter([0, 0.8], [1.0, -0.6], u)
    y = x + 0.05 * rng.standard_normal(u.size)
    df = search(u, y, n=range(1, 6), m=range(1, 6), delay=[1, 8], criterion=criterion, n_jobs=1)
    ok = df["ok"].to_numpy()
    assert ok.any() and (~ok).any()
    # good fits first, then the flagged ones
    assert not np.any(np.diff(ok.astype(int)) > 0)
    vals = df.loc[ok, criterion].to_numpy()
    ordered = vals[:-1] >= vals[1:] if criterion == "rt2" else vals[:-1] <= vals[1:]
    assert np.all(ordered)
    failed = df[df["message"].str.startswith("failed")]
    assert len(failed) > 0 and failed["yic"].isna().all()
    assert failed["message"].str.contains("too few samples").all()
    assert (df.index[df["message"].str.startswith("failed")] >= ok.sum()).all()


def test_non_converged_fits_are_flagged() -> None:
    rng = np.random.default_rng(3)
    u = rng.standard_normal(800)
    x = lfilter([0, 1.0, 0.5], [1.0, -1.5, 0.7], u)
    y = x + 0.5 * x.std() * rng.standard_normal(u.size)
    df = search(u, y, n=[2], m=[2], delay=[1], max_iter=1, n_jobs=1)
    row = df.iloc[0]
    assert not row["converged"] and not row["ok"]
    assert "did not converge" in row["message"]


def test_progress_bar_and_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    rng = np.random.default_rng(4)
    u = _prbs(rng, 400, 4)
    y = lfilter([0, 0.5], [1.0, -0.5], u) + 0.01 * rng.standard_normal(u.size)
    df = search(u, y, n=1, m=[1, 2], delay=range(1, 3), n_jobs=1, progress=True)
    assert len(df) == 4
    assert "SRIV search" in capsys.readouterr().err
    with pytest.raises(ValueError, match="criterion"):
        search(u, y, criterion="r2")
    with pytest.raises(IdentInputError, match="empty"):
        search(u, y, n=[])
    with pytest.raises(IdentInputError, match="different lengths"):
        search(u, y[:-1])
    with pytest.raises(TypeError, match="iterable"):
        search(u, y, m=1.5)
