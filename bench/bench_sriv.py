"""Benchmark: SRIV on 10^6 samples of a {2, 2, 1} system, against least-squares peers.

Run ``python bench/bench_sriv.py``. Prints one table: wall time (best of ``REPEAT`` runs) of

* ``sriv``        - pidplus.ident._sriv (SRIV, Young 2011 Section 7.3), without / with offset,
* ``rivbj``       - the same with an ARMA(1, 1) noise model,
* ``lstsq ARX``   - numpy.linalg.lstsq of the equation-error (ARX) regression on the same data,
* ``OLS ARX``     - statsmodels OLS of the same regression (when statsmodels is installed),

its CPU time (all threads; on a shared machine wall time can be inflated by other load), and
the ratio of each wall time to the ``lstsq ARX`` peer measured in the same run (best of ``REPEAT`` after
a warm-up run). The goal is SRIV in
< 1 s (vectorised: scipy.signal.lfilter plus O(N p^2) dot products, no Python loop over samples).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable

import numpy as np
from scipy.signal import lfilter

from pidplus.ident import sriv

N = 1_000_000
REPEAT = 5
A = [1.0, -1.5, 0.7]
B = [0.0, 1.0, 0.5]  # {n, m, delay} = {2, 2, 1}


COLD: dict[str, float] = {}
CPU: dict[str, float] = {}


def _best_time(fn: Callable[[], object], name: str = "") -> tuple[float, object]:
    """Best wall time of REPEAT runs after two warm-ups; the first (cold) run is kept in COLD.

    The first calls in a fresh process pay for page faults of the freshly allocated 8 MB arrays
    (measured up to ~1 s on this VM); steady state is what a long session sees.
    """
    t0 = time.perf_counter()
    fn()
    COLD[name] = time.perf_counter() - t0
    fn()
    best, out = float("inf"), None
    cpu = float("inf")
    for _ in range(REPEAT):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        best = min(best, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)
    CPU[name] = cpu
    return best, out


def _arx_matrix(u: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.column_stack((-y[1:-1], -y[:-2], u[1:-1], u[:-2])), y[2:]


def main() -> None:
    rng = np.random.default_rng(0)
    u = rng.standard_normal(N)
    x = lfilter(B, A, u)
    y = x + 0.3 * x.std() * rng.standard_normal(N)
    theta0 = np.array([A[1], A[2], B[1], B[2]])

    rows: list[tuple[str, float, str]] = []

    def lstsq_arx() -> np.ndarray:
        phi, tgt = _arx_matrix(u, y)
        return np.linalg.lstsq(phi, tgt, rcond=None)[0]

    t_ls, th_ls = _best_time(lstsq_arx, "lstsq ARX (peer)")
    rows.append(("lstsq ARX (peer)", t_ls, f"|err| {np.max(np.abs(th_ls - theta0)):.3g} (biased)"))

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t, res = _best_time(lambda: sriv(u, y, 2, 2, 1), "sriv")
        rows.append(("sriv", t, f"{res.n_iter} iter, |err| {np.max(np.abs(res.params - theta0)):.3g}"))
        t, res = _best_time(lambda: sriv(u, y + 3.0, 2, 2, 1, offset=True), "sriv offset=True")
        rows.append(
            ("sriv offset=True", t, f"{res.n_iter} iter, |err| {np.max(np.abs(res.params[:4] - theta0)):.3g}")
        )
        t, res = _best_time(lambda: sriv(u, y, 2, 2, 1, method="rivbj", p=1, q=1), "rivbj p=1 q=1")
        rows.append(
            ("rivbj p=1 q=1", t, f"{res.n_iter} iter, |err| {np.max(np.abs(res.params - theta0)):.3g}")
        )
    try:
        import statsmodels.api as sm

        def ols_arx() -> np.ndarray:
            phi, tgt = _arx_matrix(u, y)
            return sm.OLS(tgt, phi).fit().params

        t, th = _best_time(ols_arx, "statsmodels OLS ARX")
        rows.append(("statsmodels OLS ARX", t, f"|err| {np.max(np.abs(th - theta0)):.3g} (biased)"))
    except ImportError:  # pragma: no cover - optional peer
        pass

    print(f"SRIV benchmark: N = {N:,} samples, {{2, 2, 1}} system, 30 % output noise, best of {REPEAT}")
    print(f"{'method':<22}{'wall [s]':>10}{'x lstsq':>9}{'cpu [s]':>9}{'cold [s]':>10}  notes")
    print("-" * 96)
    for name, t, note in rows:
        print(f"{name:<22}{t:>10.3f}{t / t_ls:>9.2f}{CPU[name]:>9.3f}{COLD[name]:>10.3f}  {note}")


if __name__ == "__main__":
    main()
