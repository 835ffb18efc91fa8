"""Speed of the SDP back-fitting (pidplus.ident._sdp.sdp), NVR optimisation included.

Model: the reeling machine of Eq. (40) with an offset, three SDPs on 10^4 samples:
``a1(u[k-2])``, ``b3(y[k-1])``, ``offset(y[k-1])`` (RW in sort order, ML NVRs in every pass).
Goal: < 5 s.

Peers in the same run:

* plain Young back-fitting (``accelerate=False``), 10 passes, same NVR optimisation - the
  textbook algorithm without the Anderson-accelerated inner passes;
* statsmodels: ML estimation of *one* NVR of the same kind (a random-walk regression of the
  sorted partial residual on -y[k-1], parameters sigma^2 and the state variance, ``MLEModel.fit``)
  against ``pidplus.ident._kalman.dlropt`` on the same data - the unit of work that ``sdp`` repeats
  once per parameter and pass.

Run: ``python bench/bench_sdp.py [--n 10000]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from statsmodels.tsa.statespace.mlemodel import MLEModel

from pidplus.ident._kalman import dlropt
from pidplus.ident._sdp import sdp
from pidplus.model import SDPModel


def reeling(N: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    u = np.empty(N)
    k = 0
    while k < N:
        h = int(rng.integers(1, 5))
        u[k : k + h] = rng.uniform(0.0, 10.0)
        k += h
    model = SDPModel(a=["-0.0564*u[k-2] + 0.2836"], b=["-0.0675*y[k-1] + 192.0957"], delay=3)
    y = model.simulate(u, y0=[0.0] * 3)
    return u, y + 0.05 * np.std(y) * rng.normal(size=N)


class _RWMLE(MLEModel):
    """Random-walk regression y_t = x_t theta_t + e_t with free sigma^2 and state variance."""

    def __init__(self, y, x):
        super().__init__(y, k_states=1, k_posdef=1, initialization="approximate_diffuse")
        self["design"] = x[None, None, :]
        self["transition"] = np.eye(1)
        self["selection"] = np.eye(1)

    @property
    def start_params(self):
        return np.array([np.nanvar(self.endog), 1e-4 * np.nanvar(self.endog)])

    @property
    def param_names(self):
        return ["sigma2", "q"]

    def transform_params(self, unconstrained):
        return unconstrained**2

    def untransform_params(self, constrained):
        return constrained**0.5

    def update(self, params, **kwargs):
        params = super().update(params, **kwargs)
        self["obs_cov", 0, 0] = params[0]
        self["state_cov", 0, 0] = params[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10_000)
    args = ap.parse_args()
    u, y = reeling(args.n)
    states = {"a1": "u[k-2]", "b3": "y[k-1]", "offset": "y[k-1]"}
    sdp(u[:500], y[:500], (1, 1, 3), states=states, offset=True)  # compile / load numba caches

    t = time.perf_counter()
    fast = sdp(u, y, (1, 1, 3), states=states, offset=True)
    t_fast = time.perf_counter() - t
    t = time.perf_counter()
    plain = sdp(u, y, (1, 1, 3), states=states, offset=True, accelerate=False, max_passes=10, tol=0.0)
    t_plain = time.perf_counter() - t

    # one NVR estimation on the sorted partial residual of a1 (final estimates of the others)
    p = fast["a1"]
    order = p.order
    other = fast["b3"].series * u[np.clip(np.arange(u.size) - 3, 0, None)] + fast["offset"].series
    r = (y - other)[order]
    x = -y[order - 1]
    dlropt(x, r)
    t = time.perf_counter()
    for _ in range(3):
        nvr = dlropt(x, r)[0]
    t_ours = (time.perf_counter() - t) / 3
    mod = _RWMLE(r, x)
    t = time.perf_counter()
    sm = mod.fit(disp=False)
    t_sm = time.perf_counter() - t
    nvr_sm = sm.params[1] / sm.params[0]  # both NVRs are "constant" (near the 1e-10 floor)

    print(f"SDP back-fitting, 3 SDPs (a1(u[k-2]), b3(y[k-1]), offset(y[k-1])), N = {args.n}")
    print(f"{'run':<44}{'time':>9}{'passes':>8}{'R_T^2':>10}")
    print(f"{'sdp (accelerated, ML NVRs every pass)':<44}{t_fast:>8.2f}s{fast.passes:>8}{fast.rt2:>10.5f}")
    print(f"{'sdp plain back-fitting, 10 passes':<44}{t_plain:>8.2f}s{plain.passes:>8}{plain.rt2:>10.5f}")
    print(f"goal (< 5 s): {'met' if t_fast < 5 else 'NOT met'};  "
          f"accelerated / plain time: {t_fast / t_plain:.2f}")
    print()
    print(f"one ML NVR estimation (RW regression, {r.size} samples)")
    print(f"{'pidplus dlropt (concentrated, grid + Brent)':<44}{t_ours * 1e3:>8.1f}ms  NVR {nvr:.3g}")
    print(f"{'statsmodels MLEModel.fit (sigma^2, q; BFGS)':<44}{t_sm * 1e3:>8.1f}ms  NVR {nvr_sm:.3g}")
    print(f"ratio statsmodels / ours: {t_sm / t_ours:.1f}x")


if __name__ == "__main__":
    main()
