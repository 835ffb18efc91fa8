"""The batch kernel specialised to a plan's structure (pidplus.sim._kernel_src) against the generic
kernel (_kernel._block): bit for bit on random SDP models (traces, noise, per-run disturbances,
metrics, envelopes, recorded readings with faults), on perturbed Monte Carlo plants, and the
source, cache and selection rules."""

from __future__ import annotations

import numpy as np
import pytest
from test_kernel import _fault_readings, _random_case

from pidplus import LQ, SDPModel, SDPPIDPlus, simulate_batch
from pidplus.evaluation._montecarlo import Perturbation, parse_ranges
from pidplus.sim import _kernel, _kernel_src
from pidplus.sim._simulation import setpoint_changes
from pidplus.sim.plants import bitumen_tank, reeling_machine


def _run(kp, ctrl, r, specialised, **kw):
    args = dict(y0=0.0, u0=float(ctrl.u0), d_out=None, d_in=None, noise_std=0.0, seed=None, traced=True,
                keep=np.zeros(0, np.int64), stride=1, metrics=False, band=0.05, settle=0.02, dt=1.0,
                u_limits=(ctrl.u_min, ctrl.u_max), disturbance_start=None, mask=None,
                changes=setpoint_changes(r))
    args.update(kw)
    return _kernel.run(kp, r, args.pop("y0"), args.pop("u0"), args.pop("d_out"), args.pop("d_in"),
                       args.pop("noise_std"), args.pop("seed"), specialised=specialised, **args)


def _identical(a, b):
    assert a.keys() == b.keys()
    for key, va in a.items():
        if isinstance(va, dict):
            _identical(va, b[key])
        else:
            assert np.array_equal(np.asarray(va), np.asarray(b[key]), equal_nan=True), key


@pytest.mark.parametrize("seed", range(6))
def test_specialised_equals_generic_bit_for_bit_on_random_models(seed):
    model, ctrl, r, rng = _random_case(seed)
    N = 37
    kp, why = _kernel.plan(model, ctrl, N)
    assert kp is not None, why
    d_in = np.zeros((r.size, N))
    d_in[60:] = rng.normal(0, 0.3, N)
    d_out = 0.1 * np.sin(np.arange(r.size) / 7.0)[:, None] + rng.normal(0, 0.01, (r.size, N))
    traced = dict(d_in=d_in, d_out=d_out, noise_std=0.05, seed=seed)
    a, b = _run(kp, ctrl, r, False, **traced), _run(kp, ctrl, r, True, **traced)
    _identical(a, b)
    mask = np.zeros(r.size, bool)
    mask[70:] = True
    summary = dict(d_in=d_in[:, 0].copy(), noise_std=0.05, seed=seed + 1, traced=False, metrics=True,
                   keep=np.arange(5), stride=3, mask=mask, disturbance_start=60)
    a, b = _run(kp, ctrl, r, False, **summary), _run(kp, ctrl, r, True, **summary)
    _identical(a, b)
    assert np.isfinite(a["metrics"]["iae"]).all()


def test_random_cases_reach_the_limits():
    """The bit-for-bit cases above exercise the guard: some runs are limited."""
    limited = []
    for seed in range(6):
        model, ctrl, r, _ = _random_case(seed)
        kp, _why = _kernel.plan(model, ctrl, 5)
        limited.append(int(_run(kp, ctrl, r, False, noise_std=0.05, seed=seed)["counters"][:, 2].sum()))
    assert sum(v > 0 for v in limited) >= 2, limited


@pytest.mark.parametrize("seed", [1, 4])
def test_specialised_replay_of_fault_readings_equals_generic(seed, monkeypatch):
    """Recorded readings with NaN, inf, +-1e308 and spikes: the same outputs and counters."""
    model, ctrl, r, rng = _random_case(seed)
    N = 9
    Y = _fault_readings(rng, r.size, N, 0.5)
    got = {}
    for mode in ("generic", "specialised"):
        monkeypatch.setenv("PIDPLUS_KERNEL", mode)
        got[mode] = _kernel.replay(ctrl, r, Y)
    np.testing.assert_array_equal(got["generic"], got["specialised"])
    assert not np.isfinite(Y).all()


@pytest.mark.parametrize("which", ["reeling", "bitumen"])
def test_specialised_perturbed_plants_equal_generic(which, monkeypatch):
    """Monte Carlo plants (per-run constants, literal ranges): the same traces, counters and figures."""
    d = reeling_machine() if which == "reeling" else bitumen_tank()
    spec = "b3=150:230,a1=±10%,a1.c0=±5%" if which == "reeling" else "a1=±1%,a1.c1=±5%,b3=0.05:0.07"
    pert = Perturbation(d.plant, ranges=parse_ranges(spec, d.plant))
    plant = pert.plant(pert.draw(np.random.default_rng(5), 12))
    ctrl = d.controller()
    kw = dict(y0=d.y0, u0=d.u0, d_out=d.d_out, d_in=d.d_in, noise_std=0.5, seed=3, engine="kernel")
    for traces in (True, 3):
        got = {}
        for mode in ("generic", "specialised"):
            monkeypatch.setenv("PIDPLUS_KERNEL", mode)
            got[mode] = simulate_batch(plant, ctrl, d.r, 12, traces=traces, **kw)
        a, b = got["generic"], got["specialised"]
        np.testing.assert_array_equal(a.y, b.y)
        np.testing.assert_array_equal(a.u, b.u)
        for key in ("n_nonfinite", "n_uncontrollable", "n_limited"):
            np.testing.assert_array_equal(a.info[key], b.info[key])
        if traces is not True:
            for key, val in a.metrics().items():
                np.testing.assert_array_equal(b.metrics()[key], val)


def test_source_holds_the_structure_only():
    """Two models of one shape with other numbers write the same source (one compiled function)."""
    def case(a0, b0, lo):
        m = SDPModel(a=[f"{a0!r} + 0.002*u[k-2] - 0.001*tanh(y[k-1])"], b=[b0], delay=2, dt=1.0)
        c = SDPPIDPlus(m, LQ(Q=1.0, R=2.0, frozen={"y": 0.0, "u": 0.0}), u_min=lo, u_max=-lo)
        kp, why = _kernel.plan(m, c, 4)
        assert kp is not None, why
        return _kernel_src.source(kp, traced=True, metrics=False, noisy=False, replay=False, envelope=False,
                                  dcol=False, icol=False)

    s1, s2 = case(-0.537, 0.4, -1.25), case(-0.61, 0.93, -2.75)
    assert s1 == s2
    for number in ("0.537", "0.61", "0.002", "0.001", "0.93", "1.25", "2.75"):
        assert number not in s1
    assert "tanh" in s1


def test_compiled_kernels_are_cached_under_the_hash_of_their_source(tmp_path, monkeypatch):
    monkeypatch.setenv("PIDPLUS_CACHE", str(tmp_path))
    model, ctrl, r, _ = _random_case(2)
    kp, _why = _kernel.plan(model, ctrl, 3)
    src = _kernel_src.source(kp, traced=True, metrics=False, noisy=False, replay=False, envelope=False,
                             dcol=False, icol=False)
    _kernel_src._LOADED.clear()
    fn = _kernel_src.compiled(src)
    files = list((tmp_path / "kernels").glob("pidplus_kernel_*.py"))
    assert len(files) == 1 and files[0].read_text() == src
    assert not list((tmp_path / "kernels").glob("*.tmp"))  # written whole, then renamed
    assert _kernel_src.compiled(src) is fn


def test_the_cache_keeps_the_newest_kernels(tmp_path):
    import os

    pyc = tmp_path / "__pycache__"
    pyc.mkdir()
    for i in range(5):
        (tmp_path / f"pidplus_kernel_{i}.py").write_text("")
        (pyc / f"pidplus_kernel_{i}.kernel-8.py311.nbi").write_text("")
        os.utime(tmp_path / f"pidplus_kernel_{i}.py", (1000 + i, 1000 + i))
    _kernel_src._prune(tmp_path, keep=2)
    assert sorted(f.name for f in tmp_path.glob("*.py")) == ["pidplus_kernel_3.py", "pidplus_kernel_4.py"]
    assert sorted(f.name.split(".")[0] for f in pyc.iterdir()) == ["pidplus_kernel_3", "pidplus_kernel_4"]


def test_selection_rule_and_bad_setting(monkeypatch):
    monkeypatch.delenv("PIDPLUS_KERNEL", raising=False)
    assert not _kernel.use_specialised(_kernel.SPECIALISE_MIN_STEPS - 1)
    assert _kernel.use_specialised(_kernel.SPECIALISE_MIN_STEPS)
    monkeypatch.setenv("PIDPLUS_KERNEL", "generic")
    assert not _kernel.use_specialised(10**9)
    monkeypatch.setenv("PIDPLUS_KERNEL", "fast")
    model, ctrl, r, _ = _random_case(0)
    with pytest.raises(ValueError, match="PIDPLUS_KERNEL='fast' is not a kernel choice; set auto, generic"):
        simulate_batch(model, ctrl, r, 3)
