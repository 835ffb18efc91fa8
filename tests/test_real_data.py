"""SDP identification of real benchmark data (skipped when /work/shared/data is absent).

The figures asserted here are the ones reported in docs/identification-sdp.md (validation RMS of
the free-run simulation), with a small margin so that a regression is caught.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from pidplus.ident._fit import fit
from pidplus.ident._sdp import sdp

# ../shared/data from the project root (a worktree one level deeper also finds it)
_ROOT = Path(__file__).resolve().parents[1]
DATA = next(
    (p / "shared" / "data" for p in (_ROOT.parent, _ROOT.parent.parent) if (p / "shared" / "data").is_dir()),
    _ROOT.parent / "shared" / "data",
)
TANKS = DATA / "cascaded_tanks.csv"
HEATX = DATA / "heat_exchanger.csv"

pytestmark = pytest.mark.slow


def _load(path: Path):
    if not path.exists():
        pytest.skip(f"real data not available: {path}")
    pd = pytest.importorskip("pandas")
    return pd.read_csv(path)


def _free_run_rms(model, u, y, y0=None):
    L = max(model.lags[0], 1) if y0 is None else len(y0)
    ys = model.simulate(u, y0=y[:L] if y0 is None else y0)
    return float(np.sqrt(np.mean((y[L:] - ys[L:]) ** 2)))


def _linear_oe_rms(u, y, uv, yv, n, m, delay):
    """Linear output-error baseline: SRIV with offset (the colleague's estimator)."""
    from pidplus.ident._sriv import sriv

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = sriv(u, y, n, m, delay, offset=True, warn=False)
    return _free_run_rms(res.to_model(), uv, yv)


@pytest.fixture(scope="module")
def tanks():
    d = _load(TANKS)
    return tuple(d[c].to_numpy(float) for c in ("uEst", "yEst", "uVal", "yVal"))


@pytest.fixture(scope="module")
def heatx():
    d = _load(HEATX)
    q, th = d["q"].to_numpy(float), d["th"].to_numpy(float)
    return q[:2000], th[:2000], q[2000:], th[2000:]


def test_cascaded_tanks_sdp_tf_beats_linear_and_pnlss(tanks):
    """(2, 1, 1) + offset, a1 and a2 on the lower-tank level y[k-1] (outflows ~ sqrt(level)), b1 on
    the pump voltage u[k-1]; quadratic SDPs refined on the simulation error.

    Validation RMS 0.373 V (linear OE 0.59 V, BLA 0.76, PNLSS 0.45, NLSS2 0.34)."""
    ue, ye, uv, yv = tanks
    res = sdp(ue, ye, (2, 1, 1), states={"a1": "y[k-1]", "a2": "y[k-1]", "b1": "u[k-1]"}, offset=True)
    model = fit(res, forms={"a1": "poly2", "a2": "poly2", "b1": "poly2"}, validate=(uv, yv), dt=4.0)
    ident = model.meta["identification"]
    assert ident["rms_val"] <= 0.39
    assert _free_run_rms(model, uv, yv, ident["y0_val"]) == pytest.approx(ident["rms_val"], rel=1e-9)
    linear = _linear_oe_rms(ue, ye, uv, yv, 2, 1, 1)
    assert 0.55 < linear < 0.63  # the published-style linear OE figure, ~0.59 V
    assert ident["rms_val"] < 0.7 * linear
    assert ident["rt2_val"] > 0.96


def test_cascaded_tanks_cubic_sdps(tanks):
    """The same structure with cubic SDPs: 0.334 V on validation (0.300 V on estimation).  Chosen
    among a handful of forms; reported as such, not as a pre-registered model.

    The validation level falls to 2.16 V, below the estimation range (2.91 V): the cubic only
    reaches this figure extrapolating on purpose (``clip=False``); clipped it gives ~1.0 V, and
    the checks flag it (frozen poles outside the unit circle at low level, gain sign change)."""
    ue, ye, uv, yv = tanks
    res = sdp(ue, ye, (2, 1, 1), states={"a1": "y[k-1]", "a2": "y[k-1]", "b1": "u[k-1]"}, offset=True)
    model = fit(
        res, forms={"a1": "poly3", "a2": "poly3", "b1": "poly3"}, validate=(uv, yv), dt=4.0, clip=False
    )
    assert not model.clip and not model.meta["identification"]["checks"]["stable"]
    assert model.meta["identification"]["rms_val"] <= 0.35
    assert model.meta["identification"]["rms"] <= 0.32


def test_cascaded_tanks_nonparametric_stage(tanks):
    """What the back-fitting itself sees: the one-step fit is excellent with or without SDPs (the
    equation error is dominated by noise), and the ML NVRs go to the lower bound - the level
    dependence shows up in the response error, which fit() refines on."""
    ue, ye, _, _ = tanks
    res = sdp(ue, ye, (2, 1, 1), states={"a1": "y[k-1]", "a2": "y[k-1]"}, offset=True)
    assert res.rt2 > 0.999
    assert all(res.nvr[k] <= 1e-9 for k in ("a1", "a2"))
    assert res["a1"].edf < 3.0


def test_heat_exchanger_flow_dependent_gain_and_time_constant(heatx):
    """(2, 1, 1) + offset, a1 and b1 on the flow q = u[k-1] (gain and time constant depend on the
    flow rate), quadratic.  First 2000 samples estimation, last 2000 validation.

    Validation RMS 0.488 (R_T^2 0.78) against 0.69 for the linear OE model (units of th)."""
    ue, ye, uv, yv = heatx
    res = sdp(ue, ye, (2, 1, 1), states={"a1": "u[k-1]", "b1": "u[k-1]"}, offset=True)
    model = fit(res, forms={"a1": "poly2", "b1": "poly2"}, validate=(uv, yv), dt=1.0)
    ident = model.meta["identification"]
    assert ident["rms_val"] <= 0.50
    assert ident["rt2_val"] >= 0.77
    assert _free_run_rms(model, uv, yv, ident["y0_val"]) == pytest.approx(ident["rms_val"], rel=1e-9)
    linear = _linear_oe_rms(ue, ye, uv, yv, 2, 1, 1)
    assert 0.65 < linear < 0.74
    assert ident["rms_val"] < 0.75 * linear
    # physics: the steady-state outlet temperature falls with the flow, and the process gets
    # faster (shorter residence time: smaller dominant pole magnitude) at higher flow
    flows = np.linspace(0.15, 0.65, 6)
    y_ss, pole = [], []
    for q in flows:
        a, b = model.frozen(u=q)
        y_ss.append((b.sum() * q + model.offset.value) / (1.0 + a.sum()))
        pole.append(np.max(np.abs(np.roots(np.r_[1.0, a]))))
    assert np.all(np.diff(y_ss) < 0)
    assert np.all(np.diff(pole) < 1e-12) and pole[-1] < pole[0] - 0.05


# ------------------------------------------------------------------------------------------------
# through the command line with its defaults (issue 8 evidence): no --offset, no --form
# ------------------------------------------------------------------------------------------------


def _cli(tmp_path, args):
    import json

    from typer.testing import CliRunner

    from pidplus.cli import app

    out = tmp_path / "m.toml"
    res = CliRunner().invoke(app, ["identify", *args, "--out", str(out), "--json"])
    assert res.exit_code == 0, res.stderr
    return json.loads(res.stdout), res.stderr, out


def test_cli_defaults_cascaded_tanks(tmp_path):
    _load(TANKS)
    summary, err, out = _cli(
        tmp_path,
        [
            str(TANKS),
            "--u",
            "uEst",
            "--y",
            "yEst",
            "--validate",
            str(TANKS),
            "--val-u",
            "uVal",
            "--val-y",
            "yVal",
            "--dt",
            "4",
            "--sdp",
            "a1=y[k-1],a2=y[k-1],b1=y[k-1]",
        ],
    )
    assert summary["rms_val"] <= 0.40
    assert summary["offset"]["used"] is True and "chose {n, m, delay} = {2, 1, 1}" in err
    assert summary["checks"]["stable"] and out.exists()
    from pidplus import SDPModel

    model = SDPModel.load(out)
    assert model.clip and model.bounds["y"][1] > model.bounds["y"][0]


def test_cli_defaults_heat_exchanger_sdp(tmp_path):
    """First 2000 rows estimation, last 2000 validation, a1, a2, b1 on the flow.

    The issue asks for <= 0.45; the default route reaches ~0.487 (the hand-chosen 0.488 of the
    docs, now without hand-tuning); the figure is asserted where it is, not where it was hoped."""
    _load(HEATX)
    summary, err, out = _cli(
        tmp_path,
        [
            str(HEATX),
            "--u",
            "q",
            "--y",
            "th",
            "--rows",
            "0:2000",
            "--validate",
            str(HEATX),
            "--val-rows",
            "2000:4000",
            "--sdp",
            "a1=u[k-1],a2=u[k-1],b1=u[k-1]",
        ],
    )
    assert summary["rms_val"] <= 0.50
    assert summary["selection"]["linear_rms"] > summary["rms_val"]
    assert summary["checks"]["stable"] and summary["checks"]["gain_sign_constant"]
    assert "at a bound" in err  # the ML NVRs at their bound are reported
    # an independent route to the best of this model class: a1, a2, b1 polynomials (degree 1-5)
    # in u[k-1] plus an offset, the free-run error minimised directly on the estimation record
    # (scipy least_squares from the ARX fit). Its validation error bounds what any form can give:
    # the 0.45 is out of reach of (2, 1, 1) on u[k-1]; the default route is at the bound.
    best = min(_heatx_class_optimum(deg) for deg in (1, 2, 3, 4, 5))
    assert best > 0.45
    assert summary["rms_val"] <= 1.03 * best


def _heatx_class_optimum(deg: int) -> float:
    from scipy.optimize import least_squares

    d = _load(HEATX)
    q, th = d["q"].to_numpy(float), d["th"].to_numpy(float)
    ue, ye, uv, yv = q[:2000], th[:2000], q[2000:], th[2000:]
    mu, sd = ue.mean(), ue.std()

    def free_run(p, u, y0):
        coef = np.vander((u - mu) / sd, deg + 1, increasing=True) @ p[:-1].reshape(3, deg + 1).T
        ys = np.empty(len(u))
        ys[:2] = y0
        for k in range(2, len(u)):
            a1, a2, b1 = coef[k - 1]
            ys[k] = -a1 * ys[k - 1] - a2 * ys[k - 2] + b1 * u[k - 1] + p[-1]
        return ys

    def resid(p):
        with np.errstate(all="ignore"):
            r = (free_run(p, ue, ye[:2]) - ye)[5:]
        return np.where(np.isfinite(r), r, 1e3)

    X = np.c_[-ye[1:-1], -ye[:-2], ue[1:-1], np.ones(len(ye) - 2)]
    arx = np.linalg.lstsq(X, ye[2:], rcond=None)[0]
    p0 = np.zeros(3 * (deg + 1) + 1)
    p0[[0, deg + 1, 2 * (deg + 1), -1]] = arx
    sol = least_squares(resid, p0, method="lm", max_nfev=4000)
    yvs = free_run(sol.x, uv, yv[:2])
    return float(np.sqrt(np.mean((yvs[20:] - yv[20:]) ** 2)))


def test_cli_readme_search_heat_exchanger(tmp_path):
    """The README's command: an acceptable model, and the one line that says what was chosen."""
    _load(HEATX)
    summary, err, out = _cli(
        tmp_path, [str(HEATX), "--u", "q", "--y", "th", "--search", "n=1:3,m=1:3,delay=1:6"]
    )
    assert summary["checks"]["ok"] and summary["search"][0]["ok"]
    assert "chose {n, m, delay}" in err and "offset on" in err
    from pidplus import SDPModel

    a, b = SDPModel.load(out).frozen()
    poles = np.roots(np.r_[1.0, a])
    assert np.max(np.abs(poles)) < 0.999  # no pole at z = 1 (the old {2,2,1} with cancelling pole/zero)


# ------------------------------------------------------------------------------------------------
# issue 17: the user's command with and without --validate, scored by the one validation figure
# ------------------------------------------------------------------------------------------------


def _val_rms(out, u, y):
    from pidplus import SDPModel
    from pidplus.ident import validate

    return validate(SDPModel.load(out), u, y).rms


@pytest.fixture
def tanks_est_csv(tmp_path, tanks):
    """The estimation record alone, as a user has it: est.csv with columns u, y."""
    import pandas as pd

    ue, ye, _, _ = tanks
    path = tmp_path / "est.csv"
    pd.DataFrame({"u": ue, "y": ye}).to_csv(path, index=False)
    return path


@pytest.mark.xfail(strict=True, reason=(
    "issue 17 evidence not reached: without --validate the blocked 2-fold cross-validation keeps "
    "the linear (output-error) model, validation RMS 0.591 V measured 2026-12-20; the poly2 forms "
    "that reach 0.398 V score 1.14 V on the held-out halves, and no in-sample penalised free-run "
    "criterion ln(MSE) + (lambda/N) k ranks poly2 first for any lambda (its best pick, poly3, "
    "validates at 0.467 V): test_tanks_estimation_record_alone_cannot_rank_poly2_first, "
    "docs/identification-sdp.md section 8.3"))
def test_cli_tanks_without_validate(tmp_path, tanks, tanks_est_csv):
    _, _, uv, yv = tanks
    summary, err, out = _cli(tmp_path, [str(tanks_est_csv), "--u", "u", "--y", "y", "--sdp",
                                        "a1=y[k-1],a2=y[k-1],b1=y[k-1]"])
    assert "cross-validation" in err and "dt = 1 is assumed" in err
    assert _val_rms(out, uv, yv) <= 0.40


def test_cli_tanks_without_validate_never_below_the_linear_floor(tmp_path, tanks, tanks_est_csv):
    """What the route does guarantee without --validate: the linear model of the same structure at
    least (the linear OE figure 0.59 V), stated with both cross-validation figures."""
    _, _, uv, yv = tanks
    summary, err, out = _cli(tmp_path, [str(tanks_est_csv), "--u", "u", "--y", "y", "--sdp",
                                        "a1=y[k-1],a2=y[k-1],b1=y[k-1]"])
    sel = summary["selection"]
    assert sel["method"] == "cv" and "best linear candidate" in err
    assert sel["final_rms"] <= sel["linear_rms"]
    assert _val_rms(out, uv, yv) <= 0.60


def test_cli_heat_exchanger_without_validate(tmp_path, heatx):
    _, _, uv, yv = heatx
    summary, err, out = _cli(tmp_path, [str(HEATX), "--u", "q", "--y", "th", "--rows", "0:2000",
                                        "--sdp", "a1=u[k-1],a2=u[k-1],b1=u[k-1]"])
    assert summary["selection"]["method"] == "cv"
    assert _val_rms(out, uv, yv) <= 0.50


def test_tanks_estimation_record_alone_cannot_rank_poly2_first(tanks):
    """The bound behind the xfail above (docs/identification-sdp.md section 8.3).

    Two classes of selection rules that use only the estimation record:

    * in-sample: each candidate (SRIV, OE, the joint forms linear/poly2/poly3/pwl2) fitted on the
      whole record and scored by its free-run MSE there, penalised per coefficient,
      C(c) = ln(MSE_c) + (lambda / N) k_c, for ANY lambda >= 0 (AIC, BIC and every effective-N
      variant are points of this family).  The candidates that some lambda selects are computed
      over a dense lambda grid; poly2 is never one of them, and every one of them validates worse
      than 0.40 V (with the better of the tangent / hold extrapolation rules).
    * hold-out: fitted on a part of the record, scored on the rest (2 and 3 blocked folds, the
      last third): the poly2 form scores worse than the best linear candidate every time.
    """
    from pidplus.ident._checks import validate

    ue, ye, uv, yv = tanks
    st = {"a1": "y[k-1]", "a2": "y[k-1]", "b1": "y[k-1]"}
    res = sdp(ue, ye, (2, 1, 1), states=st, offset=True)
    ins = fit(res, validate=(ue, ye)).meta["identification"]["selection"]["scores"]
    ncoef = {"sriv": 4, "oe": 4, "linear": 7, "poly2": 10, "poly3": 13, "pwl2": 13}
    cands = [c for c in ncoef if np.isfinite(ins[c])]
    lam = np.concatenate([[0.0], np.geomspace(1e-6, 10.0, 4000)])  # lambda / N
    crit = np.array([[np.log(ins[c] ** 2) + lm * ncoef[c] for c in cands] for lm in lam])
    picked = {cands[i] for i in np.unique(np.argmin(crit, axis=1))}
    assert "poly2" not in picked
    # poly2 needs lambda/N above 0.20 (against poly3) and below 0.10 (against linear): empty
    assert ins["poly3"] < ins["poly2"] < ins["linear"] < ins["oe"]

    def val_of(c):
        if c in ("sriv", "oe"):
            lin = fit(res, forms={k: "const" for k in st}, validate=(uv, yv))
            return min(lin.meta["identification"]["linear_rms_val"], lin.meta["identification"]["rms_val"])
        m = fit(res, forms={k: c for k in st}, validate=(uv, yv))
        return m.meta["identification"]["rms_val"]

    for c in picked:
        assert val_of(c) > 0.40, c
    for kw in ({"folds": 2}, {"folds": 3}, {"folds": 1, "holdout": 1 / 3}):
        sc = fit(res, **kw).meta["identification"]["selection"]["scores"]
        assert sc["poly2"] > min(sc["sriv"], sc["oe"]), kw
    # the same poly2 form fitted on the whole record does validate at 0.40 V: the information is
    # in the validation record, not in the estimation record's own hold-outs
    assert validate(fit(res, forms={k: "poly2" for k in st}, validate=(uv, yv)), uv, yv).rms <= 0.40
