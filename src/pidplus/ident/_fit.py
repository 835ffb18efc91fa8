"""Parameterise nonparametric SDP estimates and refine them on the response error (Section 2.3).

"To achieve a more compact representation, these nonlinearities can be parameterized in terms of
their associated dependent variable using functions ... and optimized via deterministic least
squares or statistically efficient methods" (Section 2.3 of the paper; Young 2011, *Recursive
Estimation and Time-Series Analysis*, Ch. 11).  :func:`fit` does this in two steps:

1. **Weighted least squares** of each nonparametric SDP estimate theta_p|N (from
   :func:`pidplus.ident._sdp.sdp`) on a basis in its state variable s, with weights 1 / SE^2 from
   the fixed-interval smoother:

   ``"const"``           theta = c0
   ``"linear"``          theta = c0 + c1 s                     (= ``"poly1"``)
   ``"polyN"``           theta = sum_{i<=N} c_i s^i
   ``"pwlK"``            piecewise linear, K knots kappa_j at the quantiles j/(K+1) of s:
                         theta = c0 + c1 s + sum_j d_j max(s - kappa_j, 0)
   ``"rbfK"``            Gaussian radial basis, K centres mu_j at the quantiles (j-1/2)/K of s and a
                         common width w (the mean centre spacing):
                         theta = c0 + sum_j d_j exp(-((s - mu_j)/w)^2)
   ``"auto"`` (default)  the polynomial degree 0..3 with the smallest BIC of the weighted fit,

       BIC_d = n_eff * ln(WRSS_d / M) + (d + 1) * ln(n_eff),

   where WRSS_d is the weighted residual sum of squares over the M sorted samples and n_eff the
   smoother's equivalent degrees of freedom (:attr:`SDPParam.edf`, the trace of its hat matrix).
   n_eff replaces the sample size M because the M smoothed values are strongly serially
   correlated: they carry only about n_eff independent pieces of information, and with M in
   place of n_eff BIC picks the highest degree almost always.  The lowest degree whose BIC is
   within 2 of the minimum is taken (parsimony; Kass & Raftery 1995), and only degrees with
   d + 1 <= n_eff are considered (an estimate with n_eff ~ 1, e.g. at the lower NVR bound, is a
   constant).  This is a heuristic: the
   smoothed curve has local structure (edge effects, smoothing bias) that can still earn a cubic
   term, so give the form explicitly when the physics suggests one.

   Internally every basis uses z = (s - mean) / std for conditioning; the coefficients are
   converted to powers of s for the model file.

2. **Refinement** (``refine=True``): all coefficients of all parameters together by nonlinear
   least squares (:func:`scipy.optimize.least_squares`) on the *simulation* (response) error
   y_k - y_sim,k of the full model, where y_sim is the free-run output (states that depend on y
   use the simulated output).  This is the output-error criterion of Young's R_T^2; it removes the
   bias that the one-step (equation-error) SDP estimates suffer when the output is noisy.  The
   refined coefficients are kept only if they improve R_T^2.

The result is a :class:`pidplus.model._model.SDPModel` with the fitted SDPs as expression strings, e.g.

    "1.0137117271344856e-05*y[k-3]**2 - 0.0013962993283677338*y[k-3] - 0.9912104982413344"

written with full double precision (pwl/rbf use ``max`` and ``exp``), and
``model.meta["identification"]`` with R_T^2 on the estimation data (simulation) and, with
``validate=(u_val, y_val)``, on validation data, the RMS simulation errors, the forms and the
coefficients.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import optimize
from scipy.special import comb

from pidplus.ident._sdp import (
    _ST_PRE,
    FORM_POLY,
    FORM_PWL,
    FORM_RBF,
    SDPResult,
    SimForms,
    _Spec,
    rt2,
    simulate_specs,
)
from pidplus.ident._validate import IdentInputError, check_io

__all__ = ["fit", "FORMS", "ParamFit", "simulate_fit"]

#: accepted form names (N, K = integers)
FORMS = ("auto", "const", "linear", "polyN", "pwlK", "rbfK")

#: "auto" takes the lowest polynomial degree whose BIC is within this of the minimum
AUTO_DBIC = 2.0

_FORM_RE = re.compile(r"^(const|constant|linear|auto|poly(\d+)|pwl(\d+)|rbf(\d+))$")


@dataclass
class ParamFit:
    """The parameterisation of one SDP (internal coordinates z = (s - shift) / scale)."""

    name: str
    form: str
    kind: int  # FORM_POLY / FORM_PWL / FORM_RBF
    coef: NDArray[np.float64]
    knots: NDArray[np.float64]
    shift: float
    scale: float
    width: float
    state: str
    bic: dict[int, float] | None = None

    def __call__(self, s: ArrayLike) -> NDArray[np.float64]:
        z = (np.asarray(s, dtype=float) - self.shift) / self.scale
        return _basis(self.kind, z, self.knots, self.width, len(self.coef)) @ self.coef

    # ---------------------------------------------------------------- text
    def raw(self) -> dict[str, Any]:
        """Coefficients in the units of the state (what the expression text holds)."""
        if self.kind == FORM_POLY:
            return {"poly": _poly_raw(self.coef, self.shift, self.scale).tolist()}
        if self.kind == FORM_PWL:
            c0, c1 = self.coef[0], self.coef[1]
            return {
                "intercept": float(c0 - c1 * self.shift / self.scale),
                "slope": float(c1 / self.scale),
                "knots": (self.shift + self.scale * self.knots).tolist(),
                "hinges": (self.coef[2:] / self.scale).tolist(),
            }
        return {
            "intercept": float(self.coef[0]),
            "centres": (self.shift + self.scale * self.knots).tolist(),
            "width": float(self.width * self.scale),
            "weights": self.coef[1:].tolist(),
        }

    def text(self) -> str:
        """The SDP as an expression string of :mod:`pidplus.model.expr`."""
        s = self.state if re.fullmatch(r"[yu]\[k-\d+\]", self.state) else f"({self.state})"
        if self.kind == FORM_POLY:
            return _poly_text(_poly_raw(self.coef, self.shift, self.scale), s)
        r = self.raw()
        if self.kind == FORM_PWL:
            terms = [(r["slope"], s), (r["intercept"], "")]
            terms += [(h, f"max({s} {_signed(-kn)}, 0)") for kn, h in zip(r["knots"], r["hinges"],
                                                                           strict=True)]
            return _sum_text(terms)
        terms = [(r["intercept"], "")]
        terms += [(wt, f"exp(-(({s} {_signed(-c)})/{_num(r['width'])})**2)")
                  for c, wt in zip(r["centres"], r["weights"], strict=True)]
        return _sum_text(terms)


# --------------------------------------------------------------------------------------------------
# number / expression formatting
# --------------------------------------------------------------------------------------------------


def _num(x: float) -> str:
    """A coefficient as the shortest text that reads back to the same double (``repr``): the model
    file then simulates exactly what was fitted.  Rounding is not harmless here: near-unit-root
    models such as Eq. (37) depend on 1 + a1, a small difference of large terms."""
    if not math.isfinite(x):
        raise ValueError(f"non-finite coefficient {x}")
    return repr(float(x))


def _signed(x: float) -> str:
    return f"+ {_num(x)}" if x >= 0 else f"- {_num(-x)}"


def _sum_text(terms: list[tuple[float, str]]) -> str:
    """'c1*t1 + c2*t2 - ...' (terms with an empty string are constants)."""
    out = ""
    for c, t in terms:
        mag = _num(abs(c))
        piece = f"{mag}*{t}" if t else mag
        if not out:
            out = piece if c >= 0 else f"-{piece}"
        else:
            out += f" + {piece}" if c >= 0 else f" - {piece}"
    return out or "0"


def _poly_raw(c: NDArray, shift: float, scale: float) -> NDArray[np.float64]:
    """Coefficients of sum_i c_i ((s - shift)/scale)^i in powers of s (lowest first)."""
    d = len(c) - 1
    out = np.zeros(d + 1)
    for i in range(d + 1):
        for j in range(i + 1):
            out[j] += c[i] * comb(i, j) * (-shift) ** (i - j) / scale**i
    return out


def _poly_text(raw: NDArray, s: str) -> str:
    terms = []
    for i in range(len(raw) - 1, -1, -1):
        t = "" if i == 0 else (s if i == 1 else f"{s}**{i}")
        terms.append((float(raw[i]), t))
    return _sum_text(terms)


# --------------------------------------------------------------------------------------------------
# bases and weighted least squares
# --------------------------------------------------------------------------------------------------


def _basis(kind: int, z: NDArray, knots: NDArray, width: float, ncoef: int) -> NDArray[np.float64]:
    if kind == FORM_POLY:
        return np.vander(z, ncoef, increasing=True)
    if kind == FORM_PWL:
        cols = [np.ones_like(z), z] + [np.maximum(z - k, 0.0) for k in knots]
        return np.column_stack(cols)
    cols = [np.ones_like(z)] + [np.exp(-(((z - k) / width) ** 2)) for k in knots]
    return np.column_stack(cols)


def _parse_form(name: str, form: str) -> tuple[str, int, int]:
    """(canonical form, kind, size): size = polynomial degree or number of knots/centres."""
    f = str(form).strip().lower()
    mt = _FORM_RE.match(f)
    if mt is None:
        raise IdentInputError(
            f"forms[{name!r}] = {form!r}: unknown form; use 'auto', 'const', 'linear', 'polyN', "
            "'pwlK' or 'rbfK' (N, K integers, e.g. 'poly2', 'pwl3', 'rbf5')"
        )
    if f in ("const", "constant"):
        return "const", FORM_POLY, 0
    if f == "linear":
        return "linear", FORM_POLY, 1
    if f == "auto":
        return "auto", FORM_POLY, -1
    if mt.group(2) is not None:
        d = int(mt.group(2))
        if d > 8:
            raise IdentInputError(f"forms[{name!r}] = {form!r}: polynomial degree above 8 is not supported")
        return f"poly{d}", FORM_POLY, d
    if mt.group(3) is not None:
        K = int(mt.group(3))
        if K < 1:
            raise IdentInputError(f"forms[{name!r}] = {form!r}: pwl needs at least one knot")
        return f"pwl{K}", FORM_PWL, K
    K = int(mt.group(4))
    if K < 1:
        raise IdentInputError(f"forms[{name!r}] = {form!r}: rbf needs at least one centre")
    return f"rbf{K}", FORM_RBF, K


def _wls(B: NDArray, t: NDArray, w: NDArray) -> tuple[NDArray, float]:
    sw = np.sqrt(w)
    coef = np.linalg.lstsq(B * sw[:, None], t * sw, rcond=None)[0]
    r = (t - B @ coef) * sw
    return coef, float(r @ r)


def _fit_param(p: Any, form: str) -> ParamFit:
    """Weighted least-squares parameterisation of one nonparametric SDP estimate."""
    canon, kind, size = _parse_form(p.name, form)
    s = p.state_values
    t = p.estimate
    se = p.se
    ok = np.isfinite(s) & np.isfinite(t) & np.isfinite(se) & (se > 0)
    s, t, se = s[ok], t[ok], se[ok]
    M = s.size
    if M < 3:
        raise IdentInputError(f"parameter {p.name}: too few finite SDP estimates ({M}) to fit a form")
    w = 1.0 / se**2
    w = w / np.mean(w)
    shift = float(np.mean(s))
    scale = float(np.std(s)) or 1.0
    z = (s - shift) / scale
    knots = np.zeros(0)
    width = 1.0
    bic = None
    if kind == FORM_POLY and size < 0:  # auto: degree 0..3 by BIC with n_eff = smoother EDF
        n_eff = float(max(p.edf, 1.0))
        # a curve with n_eff equivalent degrees of freedom supports at most n_eff coefficients
        d_max = int(min(3, max(0, math.floor(n_eff + 1e-9) - 1)))
        bic = {}
        coefs = {}
        for d in range(d_max + 1):
            if d + 1 >= M:
                break
            coefs[d], wrss = _wls(_basis(FORM_POLY, z, knots, width, d + 1), t, w)
            bic[d] = n_eff * math.log(max(wrss, 1e-300) / M) + (d + 1) * math.log(n_eff)
        # parsimony: the lowest degree within AUTO_DBIC of the minimum (Kass & Raftery 1995: a BIC
        # difference below 2 is "not worth more than a bare mention")
        bmin = min(bic.values())
        d = min(k for k, v in bic.items() if v <= bmin + AUTO_DBIC)
        coef = coefs[d]
        canon = "const" if d == 0 else ("linear" if d == 1 else f"poly{d}")
    elif kind == FORM_POLY:
        if size + 1 >= M:
            raise IdentInputError(f"parameter {p.name}: degree {size} needs more than {size + 1} samples")
        coef, _ = _wls(_basis(FORM_POLY, z, knots, width, size + 1), t, w)
    elif kind == FORM_PWL:
        knots = np.quantile(z, np.arange(1, size + 1) / (size + 1))
        coef, _ = _wls(_basis(FORM_PWL, z, knots, width, size + 2), t, w)
    else:
        knots = np.quantile(z, (np.arange(1, size + 1) - 0.5) / size)
        width = float(np.mean(np.diff(knots))) if size > 1 else float(np.ptp(z)) / 2 or 1.0
        coef, _ = _wls(_basis(FORM_RBF, z, knots, width, size + 1), t, w)
    return ParamFit(p.name, canon, kind, np.asarray(coef, float), np.asarray(knots, float), shift,
                    scale, float(width), p.state, bic)


def _const_fit(p: Any) -> ParamFit:
    val = p.series[np.isfinite(p.series)]
    c = float(val[0]) if val.size else 0.0
    return ParamFit(p.name, "const", FORM_POLY, np.array([c]), np.zeros(0), 0.0, 1.0, 1.0, "const")


# --------------------------------------------------------------------------------------------------
# simulation with parameterised forms
# --------------------------------------------------------------------------------------------------


def _sim_forms(fits: list[ParamFit]) -> SimForms:
    nc = max(len(f.coef) for f in fits)
    nk = max(max(len(f.knots) for f in fits), 1)
    sf = SimForms.empty(len(fits), nc=nc, nk=nk)
    for p, f in enumerate(fits):
        sf.form[p] = f.kind
        sf.coef[p, : len(f.coef)] = f.coef
        sf.ncoef[p] = len(f.coef)
        sf.knots[p, : len(f.knots)] = f.knots
        sf.nknots[p] = len(f.knots)
        sf.shift[p] = f.shift
        sf.scale[p] = f.scale
        sf.width[p] = f.width
    return sf


def simulate_fit(specs: list[_Spec], fits: list[ParamFit], u: NDArray, y_init: NDArray,
                 k0: int) -> NDArray[np.float64]:
    """Free-run simulation of the parameterised model (compiled kernel of :mod:`.sdp`)."""
    return simulate_specs(specs, _sim_forms(fits), u, y_init, k0)


def _metrics(y: NDArray, ysim: NDArray, k0: int) -> tuple[float, float]:
    e = y[k0:] - ysim[k0:]
    ok = np.isfinite(e)
    rms = float(np.sqrt(np.mean(e[ok] ** 2))) if ok.any() else float("nan")
    return rt2(y[k0:], ysim[k0:]), rms


# --------------------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------------------


def fit(
    sdp_result: SDPResult,
    forms: Mapping[str, str] | None = None,
    validate: tuple[ArrayLike, ArrayLike] | None = None,
    refine: bool = True,
    *,
    dt: float = 1.0,
    name: str | None = None,
    max_nfev: int | None = None,
) -> Any:
    """Parameterise the SDPs of an :func:`~pidplus.ident._sdp.sdp` result and build an SDPModel.

    Section 2.3 of the paper; see the module docstring for the forms, the BIC rule of ``"auto"``
    and the refinement.

    Parameters
    ----------
    sdp_result : SDPResult
        Nonparametric estimates from :func:`pidplus.ident._sdp.sdp`.
    forms : dict, optional
        Form per parameter name (``{"a1": "poly2", "b3": "const"}``); parameters not listed get
        ``"auto"`` (constant parameters of the SDP estimation stay ``"const"``).
    validate : (u_val, y_val), optional
        Validation record: the model is simulated from the first samples of ``y_val`` and
        ``rt2_val`` / ``rms_val`` are stored in the metadata.
    refine : bool, default True
        Refine all coefficients together on the simulation error (nonlinear least squares).
    dt : float, default 1.0
        Sample time of the model.
    name : str, optional
        Model name.
    max_nfev : int, optional
        Cap on model simulations in the refinement (default 100 per coefficient).

    Returns
    -------
    pidplus.model._model.SDPModel
        With ``meta["identification"]``: ``rt2`` (simulation, estimation data), ``rms``,
        ``rt2_onestep`` (of the SDP estimation), ``rt2_val``/``rms_val`` (if validated),
        ``forms``, ``states``, ``nvr``, ``coefficients`` (in state units), ``refined``.

    Raises
    ------
    IdentInputError
        Unknown parameter names or forms, a non-constant form for a parameter without a state,
        an external (array) state that a model file cannot express, bad validation data.
    """
    from pidplus.model._model import SDPModel

    if not isinstance(sdp_result, SDPResult):
        raise TypeError(f"sdp_result must be an SDPResult from pidplus.ident.sdp, got {type(sdp_result)}")
    res = sdp_result
    names = list(res.params)
    forms = dict(forms or {})
    unknown = [k for k in forms if k not in names]
    if unknown:
        raise IdentInputError(f"unknown parameter name(s) {unknown} in forms; the model has {names}")
    specs = res.specs
    for s in specs:
        if s.state_kind == _ST_PRE and s.external is not None and not s.constant:
            raise IdentInputError(
                f"parameter {s.name} depends on an external state array, which an SDPModel expression "
                "cannot reference; give its state as an expression of y[k-i]/u[k-j]"
            )
    fits: list[ParamFit] = []
    for nm in names:
        p = res.params[nm]
        form = forms.get(nm, "auto")
        if p.constant:
            canon = _parse_form(nm, form)[0]
            if canon not in ("const", "auto"):
                raise IdentInputError(
                    f"forms[{nm!r}] = {form!r}, but {nm} was estimated as a constant (no state); "
                    "give it a state in sdp(..., states=...) first"
                )
            fits.append(_const_fit(p))
        else:
            fits.append(_fit_param(p, form))

    u, y, k0 = res.u, res.y, res.k0
    feasible = bool(np.all(np.isfinite(u)) and np.all(np.isfinite(y[:k0])))
    if not feasible:
        raise IdentInputError(
            "the estimation record has missing input samples (or missing initial outputs): the model "
            "cannot be simulated on it for the refinement / R_T^2; interpolate u first"
        )
    ysim = simulate_fit(specs, fits, u, y, k0)
    r2_wls, _ = _metrics(y, ysim, k0)
    refined = False
    if refine:
        sizes = [len(f.coef) for f in fits]
        x0 = np.concatenate([f.coef for f in fits])
        ok = np.isfinite(y)
        ok[:k0] = False

        def unpack(x: NDArray) -> list[ParamFit]:
            out = []
            i = 0
            for f, nc in zip(fits, sizes, strict=True):
                out.append(ParamFit(f.name, f.form, f.kind, x[i: i + nc].copy(), f.knots, f.shift,
                                    f.scale, f.width, f.state, f.bic))
                i += nc
            return out

        def resid(x: NDArray) -> NDArray:
            ys = simulate_fit(specs, unpack(x), u, y, k0)
            return (ys - y)[ok]

        try:
            sol = optimize.least_squares(resid, x0, method="trf", x_scale="jac",
                                         max_nfev=max_nfev or 100 * len(x0))
            cand = unpack(sol.x)
            r2_ref, _ = _metrics(y, simulate_fit(specs, cand, u, y, k0), k0)
            if np.isfinite(r2_ref) and (not np.isfinite(r2_wls) or r2_ref > r2_wls):
                fits = cand
                refined = True
        except (ValueError, np.linalg.LinAlgError):  # pragma: no cover - defensive
            refined = False
    ysim = simulate_fit(specs, fits, u, y, k0)
    r2_est, rms_est = _metrics(y, ysim, k0)

    ident: dict[str, Any] = {
        "method": "sdp back-fitting + fit",
        "structure": list(res.structure[:3]),
        "rt2": r2_est,
        "rms": rms_est,
        "rt2_wls": r2_wls,
        "rt2_onestep": res.rt2,
        "refined": refined,
        "forms": {f.name: f.form for f in fits},
        "states": {f.name: f.state for f in fits},
        "nvr": {k: float(v) for k, v in res.nvr.items()},
        "coefficients": {f.name: _flat_raw(f) for f in fits},
        "expressions": {f.name: f.text() for f in fits},
    }
    if validate is not None:
        try:
            u_val, y_val = validate
        except (TypeError, ValueError):
            raise IdentInputError("validate must be a pair (u_val, y_val)") from None
        uv, yv = check_io(u_val, y_val, min_samples=k0 + 2, allow_nan=True, purpose="for validation")
        if not np.all(np.isfinite(uv)) or not np.all(np.isfinite(yv[:k0])):
            raise IdentInputError("validation input has missing samples; the model cannot be simulated")
        ysv = simulate_fit(specs, fits, uv, yv, k0)
        ident["rt2_val"], ident["rms_val"] = _metrics(yv, ysv, k0)

    by_name = {f.name: (f.text() if f.kind != FORM_POLY or len(f.coef) > 1 else float(f.coef[0]))
               for f in fits}
    n, m, d, off = res.structure
    a = [by_name[f"a{i}"] for i in range(1, n + 1)]
    b = [by_name[f"b{d + j}"] for j in range(m)]
    model = SDPModel(a=a, b=b, delay=d, dt=dt, offset=by_name["offset"] if off else 0.0, name=name,
                     meta={"identification": ident})
    return model


def _flat_raw(f: ParamFit) -> list[float] | dict[str, Any]:
    r = f.raw()
    if "poly" in r:
        return [float(v) for v in r["poly"]]
    return r
