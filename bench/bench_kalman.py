"""Speed of the TVP-regression Kalman filter + fixed-interval smoother (pidplus.ident._kalman).

Peer, in the same run: statsmodels' state-space smoother (``MLEModel.ssm.smooth()``, compiled
Cython) on the *same* random-walk regression (same data, NVRs, noise variance and initial state;
the two agree to ~1e-14, see tests/test_kalman.py).  Goal: >= 10x faster on 10^5 samples.

Rows: k = 1..3 random-walk parameters (filter + smoother with all covariances), and the
likelihood-only filter used inside the NVR optimisation (statsmodels: ``ssm.loglike()``).

Run: ``python bench/bench_kalman.py [--n 100000]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from statsmodels.tsa.statespace.mlemodel import MLEModel

from pidplus.ident._kalman import dlr, loglik


class _RWReg(MLEModel):
    def __init__(self, y, X, nvr, sigma2, P0):
        k = X.shape[1]
        super().__init__(y, k_states=k, k_posdef=k)
        self.ssm.initialize_known(np.zeros(k), P0 * sigma2)
        self["design"] = X.T[None, :, :]
        self["transition"] = np.eye(k)
        self["selection"] = np.eye(k)
        self["state_cov"] = np.diag(nvr) * sigma2
        self["obs_cov"] = np.array([[sigma2]])

    def update(self, params, **kwargs):
        return params

    @property
    def start_params(self):
        return np.array([])

    @property
    def param_names(self):
        return []


def _best(fn, repeat):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    N = args.n
    rng = np.random.default_rng(0)
    rows = []
    for k in (1, 2, 3):
        X = np.column_stack([1.0 + rng.normal(size=N) for _ in range(k)])
        theta = np.cumsum(rng.normal(scale=0.01, size=(N, k)), axis=0)
        y = (X * theta).sum(axis=1) + 0.1 * rng.normal(size=N)
        y[rng.choice(N, N // 100, replace=False)] = np.nan  # 1 % missing
        nvr = np.full(k, 0.01)
        sigma2 = 0.01
        P0 = np.eye(k) * 1e3
        mod = _RWReg(y, X, nvr, sigma2, P0)
        dlr(X, y, nvr, sigma2=sigma2, P0=P0)  # compile / load the numba cache
        loglik(X, y, nvr, P0=P0)
        t_sm = _best(lambda mod=mod: mod.ssm.smooth(), max(2, args.repeat // 2))
        t_ours = _best(lambda y=y, X=X, nvr=nvr, P0=P0, s2=sigma2: dlr(X, y, nvr, sigma2=s2, P0=P0),
                       args.repeat)
        t_sm_ll = _best(lambda mod=mod: mod.ssm.loglike(), max(2, args.repeat // 2))
        t_ll = _best(lambda y=y, X=X, nvr=nvr, P0=P0: loglik(X, y, nvr, P0=P0), args.repeat)
        ref = mod.ssm.smooth()
        ours = dlr(X, y, nvr, sigma2=sigma2, P0=P0)
        err = float(np.max(np.abs(ours.states_smoothed - ref.smoothed_state.T)))
        rows.append((k, t_ours, t_sm, t_ll, t_sm_ll, err))

    print(f"TVP regression (random walk), N = {N} samples, 1 % missing; best of {args.repeat}")
    print(f"{'k':>2} {'KF+FIS ours':>12} {'statsmodels':>12} {'ratio':>7} {'loglik ours':>12} "
          f"{'statsmodels':>12} {'ratio':>7} {'max |diff|':>11}")
    for k, t_o, t_s, t_l, t_sl, err in rows:
        print(f"{k:>2} {t_o * 1e3:>10.1f}ms {t_s * 1e3:>10.1f}ms {t_s / t_o:>6.1f}x {t_l * 1e3:>10.1f}ms "
              f"{t_sl * 1e3:>10.1f}ms {t_sl / t_l:>6.1f}x {err:>11.1e}")
    ok = all(t_s / t_o >= 10 for _, t_o, t_s, *_ in rows)
    print(f"goal (KF+FIS >= 10x faster than statsmodels for every k): {'met' if ok else 'NOT met'}")


if __name__ == "__main__":
    main()
