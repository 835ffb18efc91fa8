"""Core speed benchmarks, each measured as a ratio against a peer in the same run.

1. ``SDPPIDPlus.step`` (reeling machine: 5 states, gain recomputed every sample from Eq. 30) against
   simple-pid's ``PID.__call__``.  Goal: <= 3x its time per step.
2. Batch closed loops: ``simulate_batch`` of 10 000 reeling loops x 1 000 samples against
   python-control's ``input_output_response`` of the same loop written as one discrete-time
   ``nlsys`` (one run).  Goal: >= 3 000x more controller-steps per second.

Run: ``python bench/bench_core.py`` (add ``--quick`` for a smaller batch).
"""

from __future__ import annotations

import sys
import time
import timeit

import control
import numpy as np
from simple_pid import PID

from pidplus import simulate_batch
from pidplus.control._nmss import nmss
from pidplus.sim.plants import reeling_machine


def bench_step(n_samples: int = 2000, repeat: int = 7) -> dict[str, float]:
    demo = reeling_machine()
    ctrl = demo.controller()
    ys = list(np.random.default_rng(0).uniform(0, 900, n_samples))
    pid = PID(0.004, 0.003, 0.0, setpoint=600.0, sample_time=None, output_limits=(0.0, 10.0))

    def run_sdp() -> None:
        for y in ys:
            ctrl.step(600.0, y)

    def run_pid() -> None:
        for y in ys:
            pid(y, dt=0.5)

    t_sdp, t_pid = [], []
    for _ in range(repeat):  # interleaved, so both see the same machine load
        t_sdp.append(timeit.timeit(run_sdp, number=1) / n_samples)
        t_pid.append(timeit.timeit(run_pid, number=1) / n_samples)
    a, b = min(t_sdp), min(t_pid)
    return {"sdp_us": a * 1e6, "simple_pid_us": b * 1e6, "ratio": a / b}


def reeling_nlsys(ctrl):
    """The same closed loop (Eq. 40 plant, Eq. 42 SDP-PID+/LQ with frozen P) as a python-control nlsys.

    State: [y_(k-1), u_(k-1), u_(k-2), u_(k-3), z_(k-1), e_(k-1), de_(k-1)].
    """
    plan = ctrl.plan
    P, R = plan.P, plan.R
    umin, umax = ctrl.u_min, ctrl.u_max

    def gain(u1, u2):
        a1 = 0.0675 * u2 - 0.0564 * u1 + 0.2836  # a_1(chi_(k+1)), Eq. 43
        s = nmss([a1], [0.0, 0.0, 192.0957])
        w = P @ s.g
        return (w @ s.F) / (s.g @ w + R)

    def plant_y(x):
        y1, u2, u3 = x[0], x[2], x[3]
        a1 = -0.0564 * u2 + 0.2836  # Eq. 40 at sample k: u_(k-2)
        b3 = -0.0675 * y1 + 192.0957
        return -a1 * y1 + b3 * u3

    def control_u(x, r):
        y = plant_y(x)
        e = r - y
        z = x[4] + e
        de = 0.5 * (e - x[5] + x[6])
        k = gain(x[1], x[2])
        xs = np.array([z, e, de, x[1], x[2]])
        u_raw = -k @ xs
        u = min(max(u_raw, umin), umax)
        if u != u_raw:
            z += (u_raw - u) / k[0]
        return y, u, z, e, de

    def updfcn(t, x, r, params):
        y, u, z, e, de = control_u(x, r[0])
        return np.array([y, u, x[1], x[2], z, e, de])

    def outfcn(t, x, r, params):
        y, u, *_ = control_u(x, r[0])
        return np.array([y, u])

    return control.nlsys(updfcn, outfcn, states=7, inputs=1, outputs=2, dt=0.5, name="reeling")


def bench_batch(n_runs: int = 10_000, n_samples: int = 1_000) -> dict[str, float]:
    demo = reeling_machine()
    ctrl = demo.controller()
    r = np.r_[np.zeros(10), 700.0 * np.ones(n_samples - 10)]
    # python-control: one run of the same loop (best of 3)
    sys_ = reeling_nlsys(ctrl)
    t = np.arange(n_samples) * 0.5
    t_pc = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        resp = control.input_output_response(sys_, t, r, X0=np.zeros(7))
        t_pc = min(t_pc, time.perf_counter() - t0)
    # pidplus: the batch simulator, best of 3 after a warm-up run that touches the memory once
    # (this VM backs fresh pages slowly: the first 80 MB allocation of a process costs ~0.2 s)
    simulate_batch(demo.plant, ctrl, r, n_runs)
    t_pp = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        res = simulate_batch(demo.plant, ctrl, r, n_runs)
        t_pp = min(t_pp, time.perf_counter() - t0)
    y_pc = np.asarray(resp.outputs)[0]
    err = float(np.max(np.abs(res.y[:, 0] - y_pc)))
    rate_pc = n_samples / t_pc
    rate_pp = n_runs * n_samples / t_pp
    return {"python_control_s": t_pc, "pidplus_s": t_pp, "steps_per_s_python_control": rate_pc,
            "steps_per_s_pidplus": rate_pp, "ratio": rate_pp / rate_pc, "max_abs_diff_rpm": err}


def main() -> None:
    quick = "--quick" in sys.argv
    s = bench_step()
    print("| SDPPIDPlus.step | simple-pid PID.__call__ | ratio (goal <= 3) |")
    print("|---|---|---|")
    print(f"| {s['sdp_us']:.2f} us | {s['simple_pid_us']:.2f} us | {s['ratio']:.2f}x |")
    b = bench_batch(1000 if quick else 10_000)
    print()
    print("| python-control nlsys, 1 run | pidplus simulate_batch | steps/s ratio (goal >= 3000) | y diff |")
    print("|---|---|---|---|")
    print(f"| {b['python_control_s']:.3f} s ({b['steps_per_s_python_control']:.3g} steps/s) | "
          f"{b['pidplus_s']:.3f} s ({b['steps_per_s_pidplus']:.3g} steps/s) | {b['ratio']:.0f}x | "
          f"{b['max_abs_diff_rpm']:.2e} rpm |")


if __name__ == "__main__":
    main()
