"""The specialised kernel (pidplus.sim._kernel_src) across several blocks of runs, bounds-checked.

The other specialised-vs-generic tests run at most one block (<= 37 runs, the default block has
hundreds): an index that confuses the block-local run ``jj`` with the global run ``g`` agrees
there.  Here the specialised kernel is forced (``PIDPLUS_KERNEL=specialised``), runs blocks of 1,
5 and 8 runs with every per-run input (noise, per-run disturbances, envelope, metrics), and is
compared bit for bit with the generic kernel run as ONE block; and the kernel source is compiled
with numba's bounds checks (``PIDPLUS_BOUNDSCHECK=1``), so a read past an array is an IndexError
instead of a silent read of other memory.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_kernel import _random_case
from test_kernel_src import _identical, _run

from pidplus import simulate_batch
from pidplus.sim import _kernel, _kernel_src
from pidplus.sim.plants import reeling_machine


@pytest.fixture(autouse=True)
def _checked(monkeypatch):
    monkeypatch.setenv("PIDPLUS_BOUNDSCHECK", "1")
    monkeypatch.setenv("PIDPLUS_KERNEL", "specialised")


def _inputs(rng, T, N, seed):
    d_in = np.zeros((T, N))
    d_in[60:] = rng.normal(0, 0.3, N)
    d_out = 0.1 * np.sin(np.arange(T) / 7.0)[:, None] + rng.normal(0, 0.01, (T, N))
    return dict(d_in=d_in, d_out=d_out, noise_std=0.05, seed=seed)


def test_the_debug_switch_writes_bounds_checks(monkeypatch):
    model, ctrl, r, _ = _random_case(0)
    kp, why = _kernel.plan(model, ctrl, 4)
    assert kp is not None, why
    opts = dict(traced=True, metrics=False, noisy=True, replay=False, envelope=False, dcol=False, icol=False)
    assert "boundscheck=True" in _kernel_src.source(kp, **opts)
    monkeypatch.delenv("PIDPLUS_BOUNDSCHECK")
    assert "boundscheck" not in _kernel_src.source(kp, **opts)  # the default kernel is unchanged


@pytest.mark.parametrize("seed", [0, 3])
def test_specialised_in_blocks_equals_generic_in_one_block(seed):
    model, ctrl, r, rng = _random_case(seed)
    N = 37
    kp, why = _kernel.plan(model, ctrl, N)
    assert kp is not None, why
    traced = _inputs(rng, r.size, N, seed)
    ref = _run(kp, ctrl, r, False, block=N, **traced)
    for block in (1, 8):
        _identical(_run(kp, ctrl, r, True, block=block, **traced), ref)
    mask = np.zeros(r.size, bool)
    mask[70:] = True
    summary = dict(traced, seed=seed + 1, traced=False, metrics=True, keep=np.arange(7), stride=3, mask=mask,
                   disturbance_start=60)
    ref = _run(kp, ctrl, r, False, block=N, **summary)
    got = _run(kp, ctrl, r, True, block=5, **summary)  # the envelope's 7 runs span two blocks
    _identical(got, ref)
    assert np.isfinite(ref["metrics"]["iae"]).all()


def test_specialised_block_noise_is_the_stream_of_one_draw():
    """Each run's measurement noise is its row of one (N, T) draw whatever the block size."""
    d = reeling_machine()
    ctrl = d.controller()
    kw = dict(y0=d.y0, u0=d.u0, d_out=d.d_out, noise_std=2.0, seed=21)
    full = simulate_batch(d.plant, ctrl, d.r, 9, engine="numpy", **kw)
    kp, _ = _kernel.plan(d.plant, ctrl, 9)
    for block in (1, 4, 64):
        out = _kernel.run(kp, d.r, d.y0, d.u0, d.d_out[:, None], None, 2.0, 21, traced=True,
                          keep=np.zeros(0, np.int64), stride=1, metrics=False, band=0.05, settle=0.02, dt=0.5,
                          u_limits=(0.0, 10.0), disturbance_start=150, mask=None, block=block)
        np.testing.assert_allclose(out["ym"], full.ym, rtol=1e-12, atol=1e-12 * np.max(np.abs(full.ym)))
        noise = out["ym"] - out["y"]
        draw = np.random.default_rng(21).standard_normal((9, d.r.size)).T * 2.0
        np.testing.assert_allclose(noise, draw, rtol=0, atol=1e-9)


@pytest.mark.parametrize(("old", "new"), [("noise[jj, k]", "noise[g, k]"), ("ACC[jj, ", "ACC[g, ")])
def test_bounds_checks_catch_a_global_index_into_a_block_array(old, new, monkeypatch):
    """The bug class the blocks expose: a block-local array indexed by the global run.  With the
    bounds checks on, the second block raises instead of reading past the array."""
    model, ctrl, r, rng = _random_case(1)
    N = 12
    kp, why = _kernel.plan(model, ctrl, N)
    assert kp is not None, why
    real = _kernel_src.source

    def mutated(*a, **k):
        src = real(*a, **k)
        assert old in src and "boundscheck=True" in src
        return src.replace(old, new)

    monkeypatch.setattr(_kernel_src, "source", mutated)
    kw = dict(noise_std=0.05, seed=2, metrics=True, traced=False, keep=np.arange(0))
    _run(kp, ctrl, r, True, block=N, **kw)  # one block: g == jj, nothing to see
    with pytest.raises(IndexError):
        _run(kp, ctrl, r, True, block=4, **kw)
