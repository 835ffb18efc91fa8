"""Monte Carlo: parsers, the vectorised plant, vectorised metrics, and seeded Monte Carlo runs
that give identical summaries serially, in local processes and on a Dask cluster."""

from __future__ import annotations

import json
import types

import numpy as np
import pytest
from typer.testing import CliRunner

from pidplus import SDPModel, simulate, simulate_batch
from pidplus.evaluation._montecarlo import (
    Covariance,
    Perturbation,
    RangeError,
    batch_metrics,
    covariance_from,
    parse_ranges,
    robustness,
)
from pidplus.sim.plants import bitumen_tank, reeling_machine

KW = dict(draws=200, chunk=50, samples=200, seed=11, ranges="b3=150:230,a1=±10%,a1.c0=±5%", progress=False)


# ------------------------------------------------------------------------------ parsers
def test_parse_ranges_forms():
    m = reeling_machine().plant
    rs = parse_ranges("b3=150:230, a1=±10%,a1.c1=+-0.01", m)
    assert [(r.key, r.mode, r.lo, r.hi) for r in rs] == [
        ("a1", "rel", -0.1, 0.1), ("a1.c1", "abs", -0.01, 0.01), ("b3", "uniform", 150.0, 230.0)]
    assert parse_ranges({"b3": (150, 230), "a1": "±10%"}, m) == parse_ranges("b3=150:230,a1=±10%", m)
    assert parse_ranges({"offset": "-1:1e-1"}, m)[0].hi == pytest.approx(0.1)
    assert parse_ranges(None) == [] and parse_ranges("  ") == []


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("b3=230:150", "lo > hi"),
        ("b3=abc", "cannot read the range"),
        ("b3", "needs the form name=range"),
        ("b3=150:230,,a1=±1%", "empty entry"),
        ("x1=±5%", "unknown range key"),
        ("a7=±5%", "has no parameter 'a7'"),
        ("b3=±5%,b3=1:2", "given twice"),
        ("a1=±150%", "below ±100 %"),
        ("b3=1:inf", "cannot read the range"),
        ("b3=__import__('os').system('true')", "cannot read the range"),
        ("a1.c7=±5%", "has 2 numeric literal"),
        ({"b3": (1, 2, 3)}, "must be a pair"),
        ({"b3": ("a", "b")}, "two numbers"),
        ({"b3": 5.0}, "pair or a string"),
    ],
)
def test_parse_ranges_rejects_bad_input(spec, message):
    with pytest.raises(RangeError, match=message):
        parse_ranges(spec, reeling_machine().plant)


def test_range_checks_against_the_model():
    m = SDPModel(a=["-0.9*exp(-0.001*y[k-1])"], b=[0.5], delay=1)
    with pytest.raises(RangeError, match="no constant term"):
        parse_ranges("a1=-0.95:-0.85", m)
    with pytest.raises(RangeError, match="is a constant"):
        parse_ranges("b1.c0=±5%", m)
    assert parse_ranges("a1=±0.01,a1.c0=±5%", m)  # shifting and literals are fine


def test_covariance_validation():
    ok = Covariance.build(["a1", "b3"], [0.1, 2.0], [[1.0, 0.5], [0.5, 1.0]])
    np.testing.assert_allclose(ok.factor @ ok.factor.T, ok.cov, atol=1e-12)
    bad = [
        ([[1.0, 0.5], [0.4, 1.0]], "not symmetric"),
        ([[1.0, 2.0], [2.0, 1.0]], "not positive semi-definite"),
        ([[1.0, 0.0, 0.0]] * 3, "must be 2 x 2"),
        ([[np.nan, 0.0], [0.0, 1.0]], "finite"),
    ]
    for cov, msg in bad:
        with pytest.raises(RangeError, match=msg):
            Covariance.build(["a1", "b3"], [0.1, 2.0], cov)
    with pytest.raises(RangeError, match="duplicate"):
        Covariance.build(["a1", "a1"], [0.1, 2.0], np.eye(2))
    with pytest.raises(RangeError, match="mean of shape"):
        Covariance.build(["a1", "b3"], [0.1], np.eye(2))


def test_covariance_offset_is_the_output_offset():
    # SRIV convention: params = [a.., b.., c] with y = B/A u + c; the model constant is c A(1)
    m = SDPModel(a=[-1.5, 0.56], b=[0.05, 0.03], delay=2, offset=0.3)
    c_nom = 0.3 / (1 - 1.5 + 0.56)
    fit = types.SimpleNamespace(params=np.array([-1.5, 0.56, 0.05, 0.03, c_nom]),
                                cov=np.diag([1e-4, 1e-4, 1e-6, 1e-6, 1e-2]),
                                param_names=["a1", "a2", "b2", "b3", "offset"], to_model=lambda: m)
    pert = Perturbation(m, covariance=covariance_from(fit))
    assert pert.nominal(1)["offset"][0] == pytest.approx(c_nom)
    np.testing.assert_allclose(pert.plant(pert.nominal(2)).recipes["offset"]["value"], 0.3)
    cols = pert.draw(np.random.default_rng(0), 5)
    plant = pert.plant(cols)
    expected = cols["offset"] * (1 + cols["a1"] + cols["a2"])
    np.testing.assert_allclose(plant.recipes["offset"]["value"], expected)
    # the standard errors written by SRIVResult.to_model: same convention
    m2 = SDPModel(a=[-1.5, 0.56], b=[0.05, 0.03], delay=2, offset=0.3,
                  meta={"identification": {"se": {"a1": 0.01, "offset": 0.1}}})
    assert covariance_from(m2).mean[1] == pytest.approx(c_nom)


def test_covariance_sources():
    m = SDPModel(a=[-0.8], b=[0.4], delay=2, meta={"identification": {"se": {"a1": 0.01, "b2": 0.02}}})
    cv = covariance_from(m)
    assert cv.names == ("a1", "b2") and "standard errors only" in cv.source
    np.testing.assert_allclose(np.diag(cv.cov), [1e-4, 4e-4])
    m2 = SDPModel(a=[-0.8], b=[0.4], delay=2, meta={"identification": {
        "param_names": ["a1", "b2"], "params": [-0.8, 0.4], "cov": [[1e-4, 5e-5], [5e-5, 4e-4]]}})
    assert covariance_from(m2).cov[0, 1] == pytest.approx(5e-5)
    fit = types.SimpleNamespace(params=np.array([-0.8, 0.4]), cov=np.diag([1e-4, 4e-4]),
                                param_names=["a1", "b2"], to_model=lambda: SDPModel([-0.8], [0.4], 2))
    assert covariance_from(fit).names == ("a1", "b2")
    bad = SDPModel(a=[-0.8], b=[0.4], delay=2, meta={"identification": {
        "param_names": ["a1", "b9"], "params": [-0.8, 0.4], "cov": np.eye(2).tolist()}})
    with pytest.raises(RangeError, match="no parameter 'b9'"):
        covariance_from(bad)
    assert covariance_from(SDPModel([-0.8], [0.4], 2)) is None


# ------------------------------------------------------------------------------ vectorised plant
@pytest.mark.parametrize("which", ["reeling", "bitumen"])
def test_nominal_draws_reproduce_the_nominal_run(which):
    d = reeling_machine() if which == "reeling" else bitumen_tank()
    spec = "b3=150:230,a1=±10%,a1.c0=±5%" if which == "reeling" else "a1=±1%,a1.c0=±5%,b3=0.05:0.07"
    pert = Perturbation(d.plant, ranges=parse_ranges(spec, d.plant))
    N = 4
    plant = pert.plant(pert.nominal(N))
    ctrl = d.controller()
    kw = dict(y0=d.y0, u0=d.u0, d_out=d.d_out, d_in=d.d_in)
    batch = simulate_batch(plant, ctrl, d.r, N, **kw)
    ref_batch = simulate_batch(d.plant, ctrl, d.r, N, **kw)
    np.testing.assert_array_equal(batch.y, ref_batch.y)  # the vectorised plant is the model, bit for bit
    np.testing.assert_array_equal(batch.u, ref_batch.u)
    nominal = simulate(d.plant, ctrl, d.r, **kw)
    for i in range(N):
        np.testing.assert_allclose(batch.y[:, i], nominal.y, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(batch.u[:, i], nominal.u, rtol=1e-9, atol=1e-9)
    # one draw with noise: the same noise stream as simulate() with the same seed
    one = simulate_batch(pert.plant(pert.nominal(1)), ctrl, d.r, 1, noise_std=2.0, seed=5, **kw)
    ref = simulate(d.plant, ctrl, d.r, noise_std=2.0, seed=5, **kw)
    np.testing.assert_allclose(one.y[:, 0], ref.y, rtol=1e-9, atol=1e-9)


def test_each_draw_is_an_ordinary_model():
    d = reeling_machine()
    pert = Perturbation(d.plant, ranges=parse_ranges("b3=150:230,a1=±10%,a1.c0=±5%", d.plant))
    cols = pert.draw(np.random.default_rng(0), 3)
    plant = pert.plant(cols)
    batch = simulate_batch(plant, d.controller(), d.r, 3, y0=d.y0, u0=d.u0, d_out=d.d_out)
    for i in range(3):
        m = plant.model_for(i)
        one = simulate(m, d.controller(), d.r, y0=d.y0, u0=d.u0, d_out=d.d_out)
        np.testing.assert_allclose(batch.y[:, i], one.y, rtol=1e-9, atol=1e-9)
    assert np.all((cols["b3"] >= 150) & (cols["b3"] <= 230))


def test_batch_metrics_match_simresult_metrics():
    d = reeling_machine()
    pert = Perturbation(d.plant, ranges=parse_ranges("b3=120:260,a1=±20%", d.plant))
    plant = pert.plant(pert.draw(np.random.default_rng(1), 6))
    b = simulate_batch(plant, d.controller(), d.r, 6, y0=d.y0, u0=d.u0, d_out=d.d_out, noise_std=2.0, seed=2)
    m = batch_metrics(b.t, b.r, b.y, b.u, band=d.band, disturbance_start=150, u_limits=b.u_limits)
    for i in range(6):
        run = b.run(i)
        run.d_out = d.d_out
        ref = run.metrics(band=d.band)
        for k, v in m.items():
            np.testing.assert_allclose(v[i], ref[k], rtol=1e-12, err_msg=k)


# ------------------------------------------------------------------------------ Monte Carlo
@pytest.mark.slow  # a process pool and a Dask cluster, ~40 s
def test_summaries_identical_serial_processes_dask():
    serial = robustness("reeling", scheduler="serial", **KW)
    procs = robustness("reeling", scheduler="processes", workers=2, **KW)
    from dask.distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, processes=True, threads_per_worker=1, host="127.0.0.1",
                      dashboard_address=None) as cluster, Client(cluster) as client:
        dask = robustness("reeling", scheduler=client, **KW)
    assert (serial.backend, procs.backend, dask.backend) == ("serial", "processes", "dask")
    assert procs.workers == 2 and dask.workers == 2
    ref = json.dumps(serial.to_dict(), sort_keys=True)
    assert json.dumps(procs.to_dict(), sort_keys=True) == ref
    assert json.dumps(dask.to_dict(), sort_keys=True) == ref
    for k in serial.metrics:
        np.testing.assert_array_equal(serial.metrics[k], dask.metrics[k])
    np.testing.assert_array_equal(serial.y_env, procs.y_env)
    # a different seed draws different plants
    other = robustness("reeling", scheduler="serial", **{**KW, "seed": 12})
    assert not np.array_equal(other.params["b3"], serial.params["b3"])


def test_summary_contents_and_plot(tmp_path):
    rr = robustness("reeling", scheduler="serial", **KW)
    s = rr.to_dict()
    assert s["draws"] == 200 and s["samples"] == 200 and s["n_chunks"] == 4
    assert 0.0 <= s["in_band_fraction"] <= s["stable_fraction"] <= 1.0
    assert s["iae"]["p5"] <= s["iae"]["p50"] <= s["iae"]["p95"] <= s["iae"]["max"]
    assert len(s["perturbation"]) == 3 and "constant term 192.096" in " ".join(s["perturbation"])
    assert set(s["worst_draw"]["params"]) == {"a1", "a1.c0", "b3"}
    fig = rr.plot(tmp_path / "mc.png")
    assert (tmp_path / "mc.png").stat().st_size > 0 and len(fig.axes) == 4
    text = rr.summary()
    assert isinstance(text, str) and "200 draws x 200 samples" in text and "constant term 192.096" in text
    assert f"stable {100 * s['stable_fraction']:.2f} %" in text
    assert rr.engine == "kernel" and rr.env_draws.size == rr.y_env.shape[0]


def test_zero_covariance_gives_the_nominal_loop():
    m = SDPModel(a=[-1.6, 0.64], b=[0.02, 0.015], delay=2, dt=2.0, name="toy",
                 meta={"actuator": {"u_min": 0.0, "u_max": 10.0}})
    fit = types.SimpleNamespace(params=np.array([-1.6, 0.64, 0.02, 0.015]), cov=np.zeros((4, 4)),
                                param_names=["a1", "a2", "b2", "b3"], to_model=lambda: m)
    rr = robustness(fit, draws=20, chunk=10, noise_std=0.0, scheduler="serial")
    nominal = rr.nominal.metrics(band=rr.band)
    np.testing.assert_allclose(rr.metrics["iae"], nominal["iae"], rtol=1e-9)
    assert rr.to_dict()["stable_fraction"] == 1.0


def test_unstable_draws_are_counted():
    m = SDPModel(a=[-0.9], b=[0.1], delay=1, dt=1.0, name="first order")
    rr = robustness(m, draws=60, chunk=20, ranges="b1=0.05:3.0", scheduler="serial")
    s = rr.to_dict()
    assert 0.0 < s["stable_fraction"] < 1.0
    assert not s["worst_draw"]["stable"]
    # the statistics are over the stable draws only
    assert s["iae"]["max"] == pytest.approx(float(np.nanmax(rr.metrics["iae"][rr.stable])))
    assert not rr.in_band[~rr.stable].any()


def test_default_perturbation_and_errors():
    rr = robustness("bitumen", draws=10, chunk=10, samples=60, scheduler="serial")
    assert all("±5%" in line for line in rr.perturbation)
    with pytest.raises(ValueError, match="draws must be"):
        robustness("reeling", draws=0)
    with pytest.raises(ValueError, match="scheduler must be"):
        robustness("reeling", draws=5, scheduler="cloud")
    with pytest.raises(RangeError):
        robustness("reeling", draws=5, ranges="b3=9:1")


def test_cli_robustness(tmp_path):
    from pidplus.cli import evaluate  # noqa: F401  (registers the commands)
    from pidplus.cli._app import app

    runner = CliRunner()
    res = runner.invoke(app, ["robustness", "reeling", "--draws", "100", "--chunk", "50", "--samples", "120",
                              "--ranges", "b3=150:230,a1=±10%", "--json", "--png", str(tmp_path / "mc.png")])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert out["draws"] == 100 and out["run"]["backend"] == "serial"
    assert (tmp_path / "mc.png").exists()
    res = runner.invoke(app, ["robustness", "reeling", "--draws", "10", "--ranges", "b3=oops"])
    assert res.exit_code == 2 and "cannot read the range" in res.output


# ------------------------------------------------------------------------------ compiled kernel
@pytest.mark.parametrize("which", ["reeling", "bitumen", "covariance"])
def test_perturbed_plants_on_the_kernel_equal_the_numpy_path(which):
    if which == "covariance":  # a covariance draw with the output offset (value recipes, offset)
        m = SDPModel(a=[-1.5, 0.56], b=[0.05, 0.03], delay=2, offset=0.3)
        c_nom = 0.3 / (1 - 1.5 + 0.56)
        fit = types.SimpleNamespace(params=np.array([-1.5, 0.56, 0.05, 0.03, c_nom]),
                                    cov=np.diag([1e-5, 1e-5, 1e-6, 1e-6, 1e-2]),
                                    param_names=["a1", "a2", "b2", "b3", "offset"], to_model=lambda: m)
        pert = Perturbation(m, covariance=covariance_from(fit))
        from pidplus import LQ, SDPPIDPlus

        ctrl = SDPPIDPlus(m, LQ(Q=1.0, R=1.0), u_min=-5, u_max=5)
        r, kw = np.r_[np.zeros(5), np.ones(60)], {}
    else:
        d = reeling_machine() if which == "reeling" else bitumen_tank()
        spec = "b3=150:230,a1=±10%,a1.c0=±5%" if which == "reeling" else "a1=±1%,a1.c1=±5%,b3=0.05:0.07"
        pert = Perturbation(d.plant, ranges=parse_ranges(spec, d.plant))
        ctrl, r = d.controller(), d.r
        kw = dict(y0=d.y0, u0=d.u0, d_out=d.d_out, d_in=d.d_in)
    plant = pert.plant(pert.draw(np.random.default_rng(5), 12))
    a = simulate_batch(plant, ctrl, r, 12, engine="kernel", noise_std=0.5, seed=3, **kw)
    b = simulate_batch(plant, ctrl, r, 12, engine="numpy", noise_std=0.5, seed=3, **kw)
    scale = max(1.0, float(np.max(np.abs(b.y))))
    np.testing.assert_allclose(a.y, b.y, rtol=1e-12, atol=1e-12 * scale)
    np.testing.assert_allclose(a.u, b.u, rtol=1e-12, atol=1e-12 * max(1.0, float(np.max(np.abs(b.u)))))


def test_chunk_figures_equal_the_traced_numpy_route():
    """One Monte Carlo chunk (kernel, metrics in the loop) against traces + batch_metrics."""
    from pidplus.evaluation._montecarlo import _band_tails, _child, _disturbance_start, _Job, _run_chunk

    d = reeling_machine()
    pert = Perturbation(d.plant, ranges=parse_ranges("b3=60:260,a1=±30%", d.plant))
    job = _Job(plant=d.plant, perturbation=pert, ctrl_model=d.model, ctrl_design=d.design,
               ctrl_kwargs={"u_min": d.u_min, "u_max": d.u_max, "u0": d.u0, "y0": d.y0}, custom=None, r=d.r,
               y0=d.y0, u0=d.u0, d_out=d.d_out, d_in=d.d_in, noise_std=2.0, band=d.band, bound=9000.0,
               stride=2, env_per_chunk=5)
    seq = np.random.SeedSequence(4)
    out = _run_chunk(job, 40, seq)
    assert out["engine"] == "kernel" and out["y"].shape == (5, 110)
    cols = pert.draw(np.random.default_rng(_child(seq, 0)), 40)
    noise_seed = int(_child(seq, 1).generate_state(1, dtype=np.uint32)[0])
    res = simulate_batch(pert.plant(cols), job.controller(), d.r, 40, y0=d.y0, u0=d.u0, d_out=d.d_out,
                         d_in=d.d_in, noise_std=2.0, seed=noise_seed, engine="numpy")
    m = batch_metrics(res.t, res.r, res.y, res.u, band=d.band,
                      disturbance_start=_disturbance_start(d.d_out, d.d_in), u_limits=res.u_limits)
    for k in m:
        np.testing.assert_allclose(out["metrics"][k], m[k], rtol=1e-11, equal_nan=True, err_msg=k)
    finite = np.all(np.isfinite(res.y), axis=0)
    stable = finite & (np.max(np.abs(np.where(finite, res.y, 0.0)), axis=0) <= 9000.0)
    tails = _band_tails(d.r)
    rt = d.r[tails, None]
    in_band = stable & np.all(np.abs(res.y[tails] - rt) <= d.band * np.abs(rt), axis=0)
    np.testing.assert_array_equal(out["stable"], stable)
    np.testing.assert_array_equal(out["in_band"], in_band)
    assert 0 < in_band.sum() < 40  # the wide ranges give both outcomes
    np.testing.assert_allclose(out["y"], res.y[::2, :5].T.astype(np.float32), rtol=1e-6)
