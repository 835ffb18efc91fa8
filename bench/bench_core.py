"""Core speed benchmarks, each a ratio against a fairly written peer measured in the same run.

1. ``SDPPIDPlus.step`` (reeling and bitumen controllers) against simple-pid's ``PID.__call__``:
   plain Python float inputs for both (a numpy-scalar row for reference), the same warm-up and the
   same number of interleaved repeats, a non-saturating and a saturating setpoint.
2. Batch closed loops: ``simulate_batch`` of N reeling loops x 1 000 samples (compiled kernel with
   traces, compiled kernel metrics-only, numpy path) against python-control's
   ``input_output_response`` of the same loop as a discrete-time ``nlsys`` written with the same
   folded gain (k = c0 + a_1(chi_(k+1)) c_1, Eq. 30; plain floats), one loop per call, and a second
   python-control peer running all N loops at once (one ``nlsys`` with 7 N states, numpy inside),
   and the floor: a hand-written numba loop of the same reeling plant and law with every constant
   folded (:func:`reeling_numba_peer`; one run at a time, all state in registers, traces kept).
   Ratios are controller-steps per second.  Every side: one warm-up, then ``--repeat`` interleaved
   rounds (best of), so all sides see the same machine load.
3. Peak memory of the metrics-only batch (tracemalloc) against 2 x (loops x NMSS states x 8 B).

Run: ``python bench/bench_core.py`` (``--quick``: 10^3 loops only; ``--repeat 5``).  The machine's
load (``os.getloadavg``) is printed before and after: on a shared machine, compare ratios.
"""

from __future__ import annotations

import argparse
import math
import os
import time
import tracemalloc

import control
import numpy as np
from numba import njit
from simple_pid import PID

from pidplus import simulate_batch
from pidplus.runtime import SIGNAL_MAX, initial_state
from pidplus.sim.plants import bitumen_tank, reeling_machine


def load() -> str:
    a, b, c = os.getloadavg()
    return f"load average {a:.2f}, {b:.2f}, {c:.2f} ({os.cpu_count()} CPUs)"


def best(fn, repeat: int) -> float:
    fn()  # warm-up (imports, numba cache, first-touch memory)
    out = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out = min(out, time.perf_counter() - t0)
    return out


# ----------------------------------------------------------------------------- 1. one step
def bench_step(
    which: str, setpoint: float, floats: bool, saturating: bool, n: int = 4000, repeat: int = 7
) -> dict[str, float]:
    d = reeling_machine() if which == "reeling" else bitumen_tank()
    ctrl = d.controller()
    lo, hi = d.u_min, d.u_max
    rng = np.random.default_rng(0)
    # tracking: readings scattered around the setpoint; saturating: far below it (u at u_max)
    centre = setpoint if saturating is False else d.y0 + 0.2 * (setpoint - d.y0)
    ys_np = centre + rng.normal(0.0, 0.002 * max(abs(setpoint), 1.0), n)
    ys = ys_np.tolist() if floats else list(ys_np)  # plain floats, or numpy.float64 scalars
    r = float(setpoint) if floats else np.float64(setpoint)
    pid = PID(0.004, 0.003, 0.0, setpoint=r, sample_time=None, output_limits=(lo, hi))
    dt = d.dt

    def run_sdp() -> None:
        ctrl.reset()
        step = ctrl.step
        for y in ys:
            step(r, y)

    def run_pid() -> None:
        pid.reset()
        for y in ys:
            pid(y, dt=dt)

    run_sdp()
    run_pid()  # the same warm-up for both
    t_sdp, t_pid = math.inf, math.inf
    for _ in range(repeat):  # interleaved, so both see the same machine load
        t0 = time.perf_counter()
        run_sdp()
        t1 = time.perf_counter()
        run_pid()
        t2 = time.perf_counter()
        t_sdp, t_pid = min(t_sdp, t1 - t0), min(t_pid, t2 - t1)
    ctrl.reset()
    for y in ys:
        ctrl.step(r, y)
    return {"sdp_us": t_sdp / n * 1e6, "pid_us": t_pid / n * 1e6, "ratio": t_sdp / t_pid,
            "limited_pct": 100.0 * ctrl.n_limited / n}


# ----------------------------------------------------------------------------- 2. batch
def reeling_nlsys(ctrl):
    """The reeling loop (Eq. 40 plant, Eq. 42 SDP-PID+/LQ) as one python-control nlsys, written like
    pidplus's fast path: the gain folded to k = c0 + a_1 c_1 once, plain Python floats per step.

    State: [y_(k-1), u_(k-1), u_(k-2), u_(k-3), z_(k-1), e_(k-1), de_(k-1)].
    """
    p = ctrl.plan
    c0 = p.c0.tolist()
    c1 = p.C[0].tolist()
    umin, umax = float(ctrl.u_min), float(ctrl.u_max)

    def control_u(x, r):
        y1, u1, u2, u3, z1, e1, de1 = x.tolist()
        y = -(-0.0564 * u2 + 0.2836) * y1 + (-0.0675 * y1 + 192.0957) * u3  # Eq. 40 at sample k
        e = r - y
        z = z1 + e
        de = 0.5 * (e - e1 + de1)
        a1 = 0.0675 * u2 - 0.0564 * u1 + 0.2836  # a_1(chi_(k+1)) of Eq. 42/43
        k = [ci + a1 * di for ci, di in zip(c0, c1, strict=True)]
        u_raw = -(k[0] * z + k[1] * e + k[2] * de + k[3] * u1 + k[4] * u2)
        u = min(max(u_raw, umin), umax)
        if u != u_raw:
            z += (u_raw - u) / k[0]
        return y, u, z, e, de

    def updfcn(t, x, r, params):
        y, u, z, e, de = control_u(x, float(r[0]))
        return np.array([y, u, x[1], x[2], z, e, de])

    def outfcn(t, x, r, params):
        y, u, *_ = control_u(x, float(r[0]))
        return np.array([y, u])

    return control.nlsys(updfcn, outfcn, states=7, inputs=1, outputs=2, dt=0.5, name="reeling")


def reeling_nlsys_all(ctrl, N: int):
    """The same loop for N runs at once: one nlsys with 7 N states (numpy over the runs)."""
    p = ctrl.plan
    c0, c1 = p.c0[:, None], p.C[0][:, None]
    umin, umax = float(ctrl.u_min), float(ctrl.u_max)

    def control_u(X, r):
        y1, u1, u2, u3, z1, e1, de1 = X.reshape(7, N)
        y = -(-0.0564 * u2 + 0.2836) * y1 + (-0.0675 * y1 + 192.0957) * u3
        e = r - y
        z = z1 + e
        de = 0.5 * (e - e1 + de1)
        a1 = 0.0675 * u2 - 0.0564 * u1 + 0.2836
        k = c0 + a1 * c1
        u_raw = -(k[0] * z + k[1] * e + k[2] * de + k[3] * u1 + k[4] * u2)
        u = np.minimum(np.maximum(u_raw, umin), umax)
        z = np.where(u != u_raw, z + (u_raw - u) / k[0], z)
        return y, u, z, e, de, u1, u2

    def updfcn(t, x, r, params):
        y, u, z, e, de, u1, u2 = control_u(x, r[0])
        return np.concatenate([y, u, u1, u2, z, e, de])

    def outfcn(t, x, r, params):
        y, u, *_ = control_u(x, r[0])
        return np.concatenate([y, u])

    return control.nlsys(updfcn, outfcn, states=7 * N, inputs=1, outputs=2 * N, dt=0.5,
                         name="reeling-all")



@njit(cache=True, error_model="numpy")
def _reeling_loops(r, N, y0, u0, z0, k, c0e, c1e, lo, hi, u_min, u_max, smax, yout, uout):  # pragma: no cover
    """The reeling loop by hand: plant Eq. (40), controller Eq. (42) with k_e = c0_e + a_1 c1_e."""
    kz, kde, ku1, ku2 = k[0], k[2], k[3], k[4]
    for j in range(N):
        yp1, pu1, pu2, pu3 = y0, u0, u0, u0  # plant: y_(k-1), its inputs u_(k-1..k-3)
        z, e1, de, cu1, cu2, ke = z0, 0.0, 0.0, u0, u0, k[1]
        for t in range(r.shape[0]):
            y = (-0.0675 * yp1 + 192.0957) * pu3 - (-0.0564 * pu2 + 0.2836) * yp1
            u = cu1
            rk = r[t]
            if -smax < y < smax and -smax < rk < smax:
                e = rk - y
                d = 0.5 * (e - e1 + de)
                v = 0.0675 * cu2 - 0.0564 * cu1 + 0.2836  # a_1 at chi_(k+1)
                kk = c0e + v * c1e if lo <= v <= hi else ke
                zt = z + e
                u_raw = -(kz * zt) - kk * e - kde * d - ku1 * cu1 - ku2 * cu2
                u = min(max(u_raw, u_min), u_max)
                if u != u_raw:
                    zt += (u_raw - u) / kz
                if math.isfinite(zt + u_raw):
                    z, e1, de, ke, cu2, cu1 = zt, e, d, kk, cu1, u
                else:
                    u = cu1
            yout[j, t] = y
            uout[j, t] = u
            yp1, pu3, pu2, pu1 = y, pu2, pu1, u


def reeling_numba_peer(ctrl, r: np.ndarray, N: int) -> tuple[np.ndarray, np.ndarray]:
    """N reeling loops of the hand-written numba loop (y0 = r[0] = 0, u0 = the controller's): y, u of
    shape (T, N) (transposed views of run-major arrays: no copy, no strided writes)."""
    p = ctrl.schedule
    (e_idx,) = np.flatnonzero(p.C[0])  # only k_e varies for the reeling design
    assert e_idx == 1 and p.kind == "affine"
    st = initial_state(p, ctrl.u0, 0.0, False, 1, 3)
    T = r.size
    yout, uout = np.empty((N, T)), np.empty((N, T))  # run by run: each run's trace contiguous
    lo, hi = p.interval
    _reeling_loops(r, N, 0.0, float(ctrl.u0), float(st["z"]), np.asarray(st["k"], float), float(p.c0[1]),
                   float(p.C[0, 1]), lo, hi, ctrl.u_min, ctrl.u_max, SIGNAL_MAX, yout, uout)
    return yout.T, uout.T  # (T, N) views, as simulate_batch returns them


def bench_batch(N: int, T: int = 1000, repeat: int = 3, all_loops_peer: bool = True) -> dict[str, float]:
    d = reeling_machine()
    ctrl = d.controller()
    r = np.r_[np.zeros(10), 700.0 * np.ones(T - 10)]
    t = np.arange(T) * 0.5
    sys1 = reeling_nlsys(ctrl)
    out: dict[str, float] = {"N": N, "T": T}
    resp = None

    def pc_one() -> None:
        nonlocal resp
        resp = control.input_output_response(sys1, t, r, X0=np.zeros(7))

    sides = {"pc_one_s": pc_one}
    if all_loops_peer:
        sysN = reeling_nlsys_all(ctrl, N)
        sides["pc_all_s"] = lambda: control.input_output_response(sysN, t, r, X0=np.zeros(7 * N))
    res = None

    def kernel() -> None:
        nonlocal res
        res = simulate_batch(d.plant, ctrl, r, N)

    sides["kernel_s"] = kernel
    hand = None

    def numba_peer() -> None:
        nonlocal hand
        hand = reeling_numba_peer(ctrl, r, N)

    sides["hand_s"] = numba_peer
    sides["kernel_metrics_s"] = lambda: simulate_batch(d.plant, ctrl, r, N, traces=False)

    def generic() -> None:  # the generic kernel (_block) on the same call, for the specialised one's gain
        old = os.environ.get("PIDPLUS_KERNEL")
        os.environ["PIDPLUS_KERNEL"] = "generic"
        try:
            simulate_batch(d.plant, ctrl, r, N)
        finally:
            if old is None:
                os.environ.pop("PIDPLUS_KERNEL")
            else:
                os.environ["PIDPLUS_KERNEL"] = old

    sides["generic_s"] = generic
    sides["numpy_s"] = lambda: simulate_batch(d.plant, ctrl, r, N, engine="numpy")
    for fn in sides.values():  # the same warm-up for every side
        fn()
    for k in sides:
        out[k] = math.inf
    for _ in range(repeat):  # interleaved rounds: every side sees the same machine load
        for k, fn in sides.items():
            t0 = time.perf_counter()
            fn()
            out[k] = min(out[k], time.perf_counter() - t0)
    out["y_diff"] = float(np.max(np.abs(res.y[:, 0] - np.asarray(resp.outputs)[0])))
    out["hand_diff"] = float(np.max(np.abs(res.y - hand[0])))
    steps = N * T
    out["rate_pc_one"] = T / out["pc_one_s"]
    for k in ("kernel_s", "kernel_metrics_s", "numpy_s", "pc_all_s", "hand_s", "generic_s"):
        if k in out:
            out["rate_" + k[:-2]] = steps / out[k]
    return out


# ----------------------------------------------------------------------------- 3. memory
def bench_memory(N: int, T: int = 1000) -> dict[str, float]:
    d = reeling_machine()
    ctrl = d.controller()
    r = np.r_[np.zeros(10), 700.0 * np.ones(T - 10)]
    # warm with the same N: the same kernel (the specialised one from 10^6 loop-samples on) is
    # compiled or loaded before the measurement, so its compiler's memory is not counted
    simulate_batch(d.plant, ctrl, r, N, traces=False, noise_std=2.0, seed=0)
    tracemalloc.start()
    simulate_batch(d.plant, ctrl, r, N, traces=False, noise_std=2.0, seed=0)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    nx = ctrl.plan.N
    return {"N": N, "peak_MB": peak / 1e6, "per_loop_B": peak / N, "goal_B": 2 * nx * 8,
            "traced_B": 3 * T * 8}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-step", action="store_true")
    args = ap.parse_args()
    print(f"start: {load()}")
    if not args.no_step:
        print("\n| controller | readings | inputs | SDPPIDPlus.step | simple-pid PID.__call__ | ratio | "
              "limited |")
        print("|---|---|---|---|---|---|---|")
        for which, sp in (("reeling", 600.0), ("bitumen", 150.0)):
            for sat in (False, True):
                for floats in (True, False):
                    s = bench_step(which, sp, floats, sat, repeat=max(args.repeat, 5))
                    kind = "float" if floats else "np.float64"
                    case = "saturating" if sat else "tracking"
                    print(f"| {which} | {case} | {kind} | {s['sdp_us']:.2f} us | {s['pid_us']:.2f} us | "
                          f"{s['ratio']:.2f}x | {s['limited_pct']:.0f} % |", flush=True)
    print("\n| loops x samples | python-control nlsys, 1 loop/call | python-control, all loops in one "
          "nlsys | pidplus kernel (traces) | kernel metrics-only | numpy path | kernel vs 1-loop peer | "
          "kernel vs all-loops peer | kernel vs numpy path | hand-written numba loop | kernel vs hand loop | "
          "generic kernel (traces) | kernel vs generic | y diff (pc, hand) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for N in ((1000,) if args.quick else (100, 1000, 10_000)):
        b = bench_batch(N, repeat=args.repeat)
        print(f"| {N} x {b['T']} | {b['pc_one_s']:.3f} s ({b['rate_pc_one']:.3g} steps/s) | "
              f"{b['pc_all_s']:.2f} s ({b['rate_pc_all']:.3g}) | "
              f"{b['kernel_s']:.3f} s ({b['rate_kernel']:.3g}) | "
              f"{b['kernel_metrics_s']:.3f} s ({b['rate_kernel_metrics']:.3g}) | {b['numpy_s']:.3f} s "
              f"({b['rate_numpy']:.3g}) | **{b['rate_kernel'] / b['rate_pc_one']:.0f}x** "
              f"(metrics-only {b['rate_kernel_metrics'] / b['rate_pc_one']:.0f}x) | "
              f"{b['rate_kernel'] / b['rate_pc_all']:.1f}x | {b['numpy_s'] / b['kernel_s']:.2f}x | "
              f"{b['hand_s']:.3f} s ({b['rate_hand']:.3g}) | {b['hand_s'] / b['kernel_s']:.2f}x | "
              f"{b['generic_s']:.3f} s ({b['rate_generic']:.3g}) | {b['generic_s'] / b['kernel_s']:.2f}x | "
              f"{b['y_diff']:.1e}, {b['hand_diff']:.1e} |", flush=True)
    print("\n| loops | peak memory, metrics only (T = 1000, noise) | per loop | goal 2 x states x 8 B | "
          "traces y, u, ym per loop |")
    print("|---|---|---|---|---|")
    for N in ((10_000,) if args.quick else (10_000, 100_000)):
        m = bench_memory(N)
        print(f"| {N} | {m['peak_MB']:.1f} MB | {m['per_loop_B']:.0f} B | {m['goal_B']} B | "
              f"{m['traced_B']} B |", flush=True)
    print(f"\nend: {load()}")


if __name__ == "__main__":
    main()
