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

3. **Smoothed SDPs** (``select="sim"``, the ``"auto"`` parameters): rbf forms with
   :data:`SMOOTH_CENTRES` centres fitted by the *penalised* output error

       J(c) = sum_k (y_k - y_sim,k)^2 + lambda n s_y^2 sum_p sum_j (Delta^2 d_p,j / t_p)^2      (F.1)

   (Delta^2 d_p,j the second differences of parameter p's centre weights, t_p its magnitude at the
   start, n the scored samples, s_y the output's spread): the output-error analogue of the
   back-fitting's IRW prior, whose smoothing level the NVR sets.  Each level lambda of
   :data:`SMOOTH_LAMBDAS` is one candidate of the selection by simulation error, so the smoothing
   level is chosen by the free-run error, not the one-step likelihood (needed when the one-step ML
   NVRs cannot resolve the SDPs: docs/identification-sdp.md section 11).  Such a candidate must also
   have stable local dynamics across the output range (:func:`_local_ok`).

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
    sens_available,
    simulate_specs,
    simulate_specs_sens,
)
from pidplus.ident._validate import IdentInputError, check_io
from pidplus.model._model import SDPModel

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
    #: scheduling range of a plain-lag state (the simulation clips the state to it)
    lo: float = -math.inf
    hi: float = math.inf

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
        """Return the SDP as an expression string of :mod:`pidplus.model.expr`."""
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
    """Write a coefficient as the shortest text that reads back to the same double (``repr``).

    The model file then simulates exactly what was fitted.  Rounding is not harmless here: near-unit-root
    models such as Eq. (37) depend on 1 + a1, a small difference of large terms.
    """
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


def _fit_param(p: Any, form: str, clip: bool = False) -> ParamFit:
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
    lo, hi = -math.inf, math.inf
    if clip and re.fullmatch(r"[yu]\[k-\d+\]", str(p.state)):
        lo, hi = float(np.min(s)), float(np.max(s))
    return ParamFit(p.name, canon, kind, np.asarray(coef, float), np.asarray(knots, float), shift,
                    scale, float(width), p.state, bic, lo, hi)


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
        sf.slo[p] = f.lo  # type: ignore[index]
        sf.shi[p] = f.hi  # type: ignore[index]
    return sf


def simulate_fit(specs: list[_Spec], fits: list[ParamFit], u: NDArray, y_init: NDArray,
                 k0: int, v: Mapping[str, NDArray] | None = None) -> NDArray[np.float64]:
    """Free-run simulation of the parameterised model (compiled kernel of :mod:`.sdp`).

    ``v``: the measured inputs' records (name -> array like u) of a MISO model.
    """
    return simulate_specs(specs, _sim_forms(fits), u, y_init, k0, v=v)


def _vcut(v: Mapping[str, NDArray] | None, a: int | None, b: int | None) -> dict[str, NDArray] | None:
    """Cut the measured inputs' records to samples a..b-1 (as u[a:b]); None for a SISO model."""
    return {k: x[a:b] for k, x in v.items()} if v else None


def _metrics(y: NDArray, ysim: NDArray, k0: int) -> tuple[float, float]:
    e = y[k0:] - ysim[k0:]
    ok = np.isfinite(e)
    rms = float(np.sqrt(np.mean(e[ok] ** 2))) if ok.any() else float("nan")
    return rt2(y[k0:], ysim[k0:]), rms


# --------------------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------------------


#: forms tried jointly for the "auto" parameters when they are chosen by simulation error
SIM_CANDIDATES = ("const", "linear", "poly2", "poly3", "pwl2")
#: the SDP model must beat the linear one on the hold-out by this fraction of its RMS
LINEAR_MARGIN = 0.02
#: centres of the smoothed SDPs (rbf forms fitted by the penalised output error of Eq. (F.1)),
#: tried with the other forms chosen by simulation error (at most one per 25 sorted samples, >= 3)
SMOOTH_CENTRES = 8
#: the smoothing levels lambda of Eq. (F.1) tried (per scored sample, in units of the output's
#: spread and of each parameter's magnitude); each is a candidate of the same selection
SMOOTH_LAMBDAS = (1e-4, 1e-3, 1e-2, 1e-1)


def _smooth_key(form: str, lam: float) -> str:
    """Candidate label of a smoothed form: ``"rbf8~0.001"`` (form ~ smoothing level)."""
    return f"{form}~{lam:g}"


def _split_key(key: str) -> tuple[str, float]:
    """(form, lambda) of a candidate label (lambda 0: an unpenalised form)."""
    form, _, lam = key.partition("~")
    return form, float(lam) if lam else 0.0


#: labels of the linear candidates in notes and tables
_LIN_LABEL = {"sriv": "SRIV", "oe": "output-error refined from SRIV"}


def _linear_start(res: SDPResult, segment: tuple[int, int] | None = None) -> dict[str, float] | None:
    """Equation-form constants of the linear SRIV model of the same structure.

    Fitted on ``res.u[a:b], res.y[a:b]`` for ``segment = (a, b)`` (default: the whole record); the
    linear route's model (:func:`pidplus.ident._sriv.sriv`), also a refinement start.
    """
    import warnings

    from pidplus.ident._sriv import sriv

    n, m, d, off = res.structure
    a, b = segment if segment is not None else (0, res.y.size)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            lin = sriv(res.u[a:b], res.y[a:b], n, m, d, offset=off, warn=False,
                       v=_vcut(res.v, a, b), inputs=dict(res.inputs) or None)
    except (ValueError, ArithmeticError, RuntimeError, np.linalg.LinAlgError):
        return None
    out = {f"a{i}": float(v) for i, v in enumerate(lin.a, 1)}
    out.update({f"b{d + j}": float(v) for j, v in enumerate(lin.b)})
    for k, (_, dr) in res.inputs.items():  # MISO SRIV: the measured inputs' numerators
        out.update({f"{k}.b{dr + j}": float(v) for j, v in enumerate(lin.bv[k])})
    # SRIV's offset is an output level c (y = B/A u + c); Eq. (3)'s offset is c * A(1)
    out["offset"] = float(lin.offset) * (1.0 + float(np.sum(lin.a))) if off else 0.0
    if not all(math.isfinite(v) for v in out.values()):
        return None
    return out


def _linear_fits(names: list[str], lin: Mapping[str, float]) -> list[ParamFit]:
    """Every parameter constant at the linear model's value (the SRIV model as a candidate)."""
    return [ParamFit(nm, "const", FORM_POLY, np.array([float(lin.get(nm, 0.0))]), np.zeros(0), 0.0, 1.0,
                     1.0, "const") for nm in names]


def _block_sse(specs: list[_Spec], fits: list[ParamFit], u: NDArray, y: NDArray, k0: int,
               block: tuple[int, int], v: Mapping[str, NDArray] | None = None) -> tuple[float, int]:
    """Squared free-run error on ``block`` scored like :func:`pidplus.ident._checks.validate`.

    The run starts from the block's first k0 measured outputs and is scored over the rest of the
    block: (sum of squares, count); (inf, count) when it diverges.
    """
    a, b = block
    ub, yb = u[a:b], y[a:b]
    with np.errstate(all="ignore"):
        ys = simulate_fit(specs, fits, ub, yb, k0, _vcut(v, a, b))
    e = (yb - ys)[k0:]
    ok = np.isfinite(yb[k0:])
    fin = y[np.isfinite(y)]
    if not np.all(np.isfinite(ys)) or np.max(np.abs(ys - fin.mean())) > 100.0 * max(np.ptp(fin), 1e-300):
        return math.inf, int(ok.sum())
    return float(e[ok] @ e[ok]), int(ok.sum())


def _refine(specs: list[_Spec], fits: list[ParamFit], u: NDArray, y: NDArray, k0: int, stop: int,
            starts: list[NDArray], max_nfev: int | None, skip: tuple[int, int] = (0, 0),
            one_start: bool = False, v: Mapping[str, NDArray] | None = None,
            cov: dict[str, Any] | None = None, smooth: float = 0.0) -> tuple[list[ParamFit], float]:
    """Fit by least squares on the free-run error from each start; return the best.

    The error runs over samples k0..stop-1 without ``skip[0]..skip[1]-1`` (a held-out block).
    ``one_start``: only the start with the smallest error is refined (the cross-validation folds:
    half the cost, measured in bench/bench_ident_route.py).  The Jacobian comes from the forward
    sensitivities of :func:`pidplus.ident._sdp.simulate_sens_kernel` (one run instead of one per
    coefficient), finite differences where that kernel does not apply.  ``v``: the measured
    inputs' records of a MISO model.  ``cov``: a dict that receives ``"x"`` (the best
    coefficients), ``"cov"`` (their Gauss-Newton covariance s^2 (J'J)^-1 at it, s^2 the residual
    variance over n - p degrees of freedom; the output-error model's large-sample covariance when
    the simulation error is white) and ``"dof"``.  ``smooth`` > 0: the penalised output error of
    Eq. (F.1) (:func:`_smooth_rows`; the second differences of every rbf form's weights), the
    smoothing level lambda = ``smooth`` per scored sample; no covariance is returned then.
    """
    sizes = [len(f.coef) for f in fits]
    vs = _vcut(v, None, stop)
    ok = np.isfinite(y)
    ok[:k0] = False
    ok[stop:] = False
    ok[skip[0]: skip[1]] = False

    def unpack(x: NDArray) -> list[ParamFit]:
        out, i = [], 0
        for f, nc in zip(fits, sizes, strict=True):
            out.append(ParamFit(f.name, f.form, f.kind, x[i: i + nc].copy(), f.knots, f.shift,
                                f.scale, f.width, f.state, f.bic, f.lo, f.hi))
            i += nc
        return out

    # the kernels' layout of the candidate, built once: only the coefficients change with x (the
    # same numbers as _sim_forms(unpack(x)); a SimForms was rebuilt per evaluation before)
    sf = _sim_forms(fits)

    def forms_of(x: NDArray) -> SimForms:
        i = 0
        for p, nc in enumerate(sizes):
            sf.coef[p, :nc] = x[i: i + nc]
            i += nc
        return sf

    # sse is a pure function of x: each point's free run is computed once (the start is scored
    # for the one_start choice, as the best-so-far and as a candidate: 3 runs before; the same
    # numbers, bench/bench_ident_route.py)
    sse_memo: dict[bytes, float] = {}

    def sse(x: NDArray) -> float:
        key = np.ascontiguousarray(x, dtype=np.float64).tobytes()
        if key in sse_memo:
            return sse_memo[key]
        with np.errstate(all="ignore"):
            e = (simulate_specs(specs, forms_of(x), u[:stop], y[:stop], k0, v=vs) - y[:stop])[ok[:stop]]
        v = float(e @ e) if np.all(np.isfinite(e)) else math.inf
        sse_memo[key] = v
        return v

    # residuals in units of the output's spread: least_squares' absolute gradient tolerance then
    # stops at the same point whatever the units of y (issue 8 item 6)
    fin = y[np.isfinite(y)]
    sy = float(np.std(fin)) if fin.size else 1.0
    sy = sy if sy > 0 and math.isfinite(sy) else 1.0

    # the sensitivity run of the last residual evaluation: least_squares asks for the Jacobian at
    # the point it has just evaluated, so one run serves both (measured: -25 % of the refinement)
    cache: dict[str, NDArray] = {}

    def resid(x: NDArray) -> NDArray:
        with np.errstate(all="ignore"):
            if use_sens:
                ys, S = simulate_specs_sens(specs, forms_of(x), u[:stop], y[:stop], k0, v=vs)  # type: ignore[misc]
                cache["x"], cache["S"] = x.copy(), S
            else:
                ys = simulate_specs(specs, forms_of(x), u[:stop], y[:stop], k0, v=vs)
            e = (ys - y[:stop])[ok[:stop]] / sy
        return np.where(np.isfinite(e), np.clip(e, -1e150, 1e150), 1e150)

    # every coefficient of a parameter shares that parameter's magnitude (the bases use normalised
    # z): optimise xi = x / typ so that the step tolerances mean the same in any units
    typ = np.ones(sum(sizes))
    i = 0
    for nc in sizes:
        mags = [float(np.max(np.abs(x0[i: i + nc]))) for x0 in starts]
        mag = max(mags)
        typ[i: i + nc] = mag if mag > 0 and math.isfinite(mag) else 1.0
        i += nc

    # Eq. (F.1): the penalty rows in the optimisation's scaled coordinates xi = x / typ, weighted
    # so that lambda is per scored sample (the same level on a fold and on the whole record)
    Rx = _smooth_rows(fits) / typ[None, :] if smooth > 0 else np.zeros((0, typ.size))
    Rx = Rx * math.sqrt(smooth * max(int(ok[:stop].sum()), 1)) if Rx.size else Rx

    def pen(x: NDArray) -> float:
        r = Rx @ x
        return float(r @ r) * sy * sy if Rx.size else 0.0

    def obj(x: NDArray) -> float:
        return sse(x) + pen(x)

    def jac_x(x: NDArray) -> NDArray | None:
        """Return d resid / d x from the sensitivity kernel (None: not available for these specs)."""
        if "x" in cache and np.array_equal(cache["x"], x):
            S = cache["S"]
        else:
            with np.errstate(all="ignore"):
                out = simulate_specs_sens(specs, forms_of(x), u[:stop], y[:stop], k0, v=vs)
            if out is None:
                return None
            S = out[1]
        J = S[ok[:stop]] / sy
        J = np.where(np.isfinite(J), J, 0.0)
        return np.vstack([J, Rx]) if Rx.size else J

    def resid_pen(x: NDArray) -> NDArray:
        e = resid(x)
        return np.concatenate([e, Rx @ x]) if Rx.size else e

    # whether the sensitivity kernel applies depends only on the specs and the form kinds (the
    # former probe ran one sensitivity simulation per refinement to learn it)
    use_sens = sens_available(specs, sf)
    best_x, best = starts[0], obj(starts[0])
    if one_start and len(starts) > 1:
        errs = [obj(x0) for x0 in starts]
        starts = [starts[int(np.argmin(errs))]]
    for x0 in starts:
        cands = [x0]
        try:
            jac: Any = (lambda xi: np.asarray(jac_x(xi * typ)) * typ) if use_sens else "2-point"
            if not use_sens and Rx.size:
                jac = "2-point"
            sol = optimize.least_squares(lambda xi: resid_pen(xi * typ), x0 / typ, jac=jac, method="trf",
                                         x_scale="jac", max_nfev=max_nfev or 100 * len(x0))
            cands.append(sol.x * typ)
        except (ValueError, np.linalg.LinAlgError):  # pragma: no cover - defensive
            pass
        for x in cands:
            val = obj(x)
            if val < best:
                best_x, best = x, val
    if cov is not None and not Rx.size:
        cov.update(_gn_cov(best_x, best, jac_x if use_sens else None, resid, sy, int(ok[:stop].sum())))
    return unpack(best_x), best


def _smooth_rows(fits: list[ParamFit]) -> NDArray[np.float64]:
    """Rows D of the smoothness penalty of Eq. (F.1) on the stacked coefficients of ``fits``.

    For every rbf form with K >= 3 centres, the second differences of its centre weights
    d_(j-1) - 2 d_j + d_(j+1), j = 2..K-1 (the discrete analogue of the IRW prior of the
    back-fitting, whose smoothing level the NVR sets: a large lambda drives the weights to a
    straight line in the centre index); other forms are not penalised.
    """
    sizes = [len(f.coef) for f in fits]
    P = sum(sizes)
    rows = []
    i = 0
    for f, nc in zip(fits, sizes, strict=True):
        if f.kind == FORM_RBF and nc - 1 >= 3:
            for j in range(1, nc - 2):  # weights are coef[1:]
                r = np.zeros(P)
                r[i + j: i + j + 3] = (1.0, -2.0, 1.0)
                rows.append(r)
        i += nc
    return np.array(rows) if rows else np.zeros((0, P))


def _gn_cov(x: NDArray, sse: float, jac: Any, resid: Any, sy: float, n_obs: int) -> dict[str, Any]:
    """Gauss-Newton covariance s^2 (J'J)^+ of least-squares coefficients x (J = d sim / d x).

    ``jac`` gives d resid / d x (residuals in units of ``sy``), or None: central differences of
    ``resid``.  s^2 = SSE / (n_obs - p).
    """
    p = x.size
    J = jac(x) if jac is not None else None
    if J is None:
        J = np.empty((resid(x).size, p))
        for j in range(p):
            h = 1e-6 * max(abs(float(x[j])), 1e-3)
            xp, xm = x.copy(), x.copy()
            xp[j] += h
            xm[j] -= h
            J[:, j] = (resid(xp) - resid(xm)) / (2 * h)
    J = np.asarray(J) * sy  # d sim / d x in units of y
    dof = max(n_obs - p, 1)
    s2 = sse / dof if math.isfinite(sse) else math.nan
    with np.errstate(all="ignore"):
        c = np.linalg.pinv(J.T @ J) * s2
    return {"x": np.asarray(x, float).copy(), "cov": c, "dof": dof}


def _to_model(res: SDPResult, fits: list[ParamFit], dt: float, name: str | None,
              bounds: dict[str, tuple[float, float]], clip: bool | str) -> SDPModel:
    by_name = {f.name: (f.text() if f.kind != FORM_POLY or len(f.coef) > 1 else float(f.coef[0]))
               for f in fits}
    n, m, d, off = res.structure
    a = [by_name[f"a{i}"] for i in range(1, n + 1)]
    b = [by_name[f"b{d + j}"] for j in range(m)]
    inputs = {k: {"b": [by_name[f"{k}.b{dr + j}"] for j in range(mr)], "delay": dr}
              for k, (mr, dr) in res.inputs.items()}
    return SDPModel(a=a, b=b, delay=d, dt=dt, offset=by_name["offset"] if off else 0.0, name=name,
                    bounds=bounds, clip=clip, inputs=inputs or None)


def fit(
    sdp_result: SDPResult,
    forms: Mapping[str, str] | None = None,
    validate: tuple[ArrayLike, ...] | None = None,
    refine: bool = True,
    *,
    dt: float = 1.0,
    name: str | None = None,
    max_nfev: int | None = None,
    select: str = "sim",
    holdout: float = 0.25,
    folds: int = 2,
    margin: float = LINEAR_MARGIN,
    clip: bool | str = True,
) -> SDPModel:
    """Parameterise the SDPs of an :func:`~pidplus.ident._sdp.sdp` result and build an SDPModel.

    Section 2.3 of the paper; see the module docstring for the forms and the refinement.

    Parameters
    ----------
    sdp_result : SDPResult
        Nonparametric estimates from :func:`pidplus.ident._sdp.sdp`.
    forms : dict, optional
        Form per parameter name (``{"a1": "poly2", "b3": "const"}``); parameters not listed get
        ``"auto"`` (constant parameters of the SDP estimation stay ``"const"``).
    validate : (u_val, y_val) or (u_val, y_val, v_val), optional
        Validation record (with the measured inputs' records ``v_val``, name -> array, when the
        estimate has measured inputs): the forms are chosen by the validation figure on it
        (:func:`pidplus.ident._checks.validate`: free run from its first K measured outputs,
        RMS over samples K..T-1) and ``rt2_val`` / ``rms_val`` / ``diverged_val`` are stored.
    refine : bool, default True
        Refine all coefficients together on the simulation error (nonlinear least squares),
        from the weighted fit to the smoothed SDPs and from the linear SRIV model; the better
        start wins.
    dt : float, default 1.0
        Sample time of the model.
    name : str, optional
        Model name.
    max_nfev : int, optional
        Cap on model simulations per refinement (default 100 per coefficient).
    select : {"sim", "bic"}, default "sim"
        How ``"auto"`` chooses: ``"sim"`` scores the linear candidates, the forms
        :data:`SIM_CANDIDATES` and the smoothed rbf forms of Eq. (F.1) at each level of
        :data:`SMOOTH_LAMBDAS` (tried jointly for the auto parameters) by simulation error - on
        ``validate`` when given, else by blocked cross-validation (``folds``); ``"bic"`` is the
        weighted fit's BIC of the module docstring (fast, but blind to the response error).
    holdout : float, default 0.25
        Fraction of the estimation record held out when ``folds=1``.
    folds : int, default 2
        Without ``validate``: ``>= 2`` is blocked cross-validation over ``folds`` contiguous
        blocks of equal length; each block is held out in turn, every candidate refitted on the
        samples outside it (the SRIV start from the longest contiguous training segment, the
        output-error refinement on all training samples) and scored by the free run over the block
        from its first k0 measured outputs; the score is the RMS over all held-out samples.
        ``1``: only the last ``holdout`` part is held out (the behaviour before 0.x).
    margin : float, default 0.02
        The SDP model must beat the best linear candidate's score by this fraction.  The linear
        candidates are the linear route's model of the same structure (SRIV) and its output-error
        refinement started from SRIV; "kept the linear model" writes the better of the two on the
        selection data, so the model returned is never worse there than the best linear
        candidate.  ``meta["identification"]["selection"]`` gives every score.
    clip : bool, "tangent" or "hold", default True
        The rule beyond the scheduling range of the estimation data (``SDPModel(bounds=, clip=)``;
        the bounds are recorded either way).  ``True``: each SDP is continued by its tangent at
        the range end (value and slope continuous), unless holding it at the boundary value is
        better on ``validate`` (``meta["identification"]["extrapolation"]`` gives both figures);
        ``"tangent"`` / ``"hold"``: that rule; ``False``: the polynomials themselves (no guard).
        During the selection and refinement the simulation holds the states at the range (inside
        the estimation record the rules coincide).

    Returns
    -------
    pidplus.model._model.SDPModel
        With ``meta["identification"]``: ``rt2``/``rms`` (the validation figure on the
        estimation data), ``K`` (its initial-condition length), ``rt2_onestep``,
        ``rt2_val``/``rms_val``/``diverged_val``/``y0_val`` (if validated), ``forms``,
        ``states``, ``nvr``, ``nvr_at_bound``, ``coefficients``, ``refined``, ``selection``,
        ``checks`` (:func:`pidplus.ident._checks.check_model`) and ``notes``.

    Raises
    ------
    IdentInputError
        Unknown parameter names or forms, a non-constant form for a parameter without a state,
        an external (array) state that a model file cannot express, bad validation data.
    """
    from pidplus.ident._search import _single_thread_blas

    # the refinements' least-squares steps (SVDs of 3 000 x p Jacobians) run single-threaded: on a
    # shared 2-core machine a multi-threaded BLAS made them 3.7x slower (bench/bench_ident_route.py)
    with _single_thread_blas():
        return _fit(sdp_result, forms, validate, refine, dt=dt, name=name, max_nfev=max_nfev,
                    select=select, holdout=holdout, folds=folds, margin=margin, clip=clip)


def _fit(
    sdp_result: SDPResult,
    forms: Mapping[str, str] | None = None,
    validate: tuple[ArrayLike, ...] | None = None,
    refine: bool = True,
    *,
    dt: float = 1.0,
    name: str | None = None,
    max_nfev: int | None = None,
    select: str = "sim",
    holdout: float = 0.25,
    folds: int = 2,
    margin: float = LINEAR_MARGIN,
    clip: bool | str = True,
) -> SDPModel:
    """Implement :func:`fit` (same parameters)."""
    from pidplus.ident._checks import check_model, data_bounds
    from pidplus.ident._checks import validate as validate_fig

    if not isinstance(sdp_result, SDPResult):
        raise TypeError(f"sdp_result must be an SDPResult from pidplus.ident.sdp, got {type(sdp_result)}")
    if select not in ("sim", "bic"):
        raise IdentInputError(f"select must be 'sim' or 'bic', got {select!r}")
    res = sdp_result
    names = list(res.params)
    forms = dict(forms or {})
    unknown = [k for k in forms if k not in names]
    if unknown:
        raise IdentInputError(f"unknown parameter name(s) {unknown} in forms; the model has {names}")
    for k, f in forms.items():
        # every form name checked before any estimation
        if _parse_form(k, f)[0] not in ("const", "auto") and res.params[k].constant:
            raise IdentInputError(
                f"forms[{k!r}] = {f!r}, but {k} was estimated as a constant (no state); "
                "give it a state in sdp(..., states=...) first"
            )
    specs = res.specs
    for s in specs:
        if s.state_kind == _ST_PRE and s.external is not None and not s.constant:
            raise IdentInputError(
                f"parameter {s.name} depends on an external state array, which an SDPModel expression "
                "cannot reference; give its state as an expression of y[k-i]/u[k-j]"
            )
    u, y, k0 = res.u, res.y, res.k0
    v = res.v or None  # the measured inputs' records (MISO, Eq. 3'), None for SISO
    feasible = bool(np.all(np.isfinite(u)) and np.all(np.isfinite(y[:k0])))
    if not feasible:
        raise IdentInputError(
            "the estimation record has missing input samples (or missing initial outputs): the model "
            "cannot be simulated on it for the refinement / R_T^2; interpolate u first"
        )
    val_data = None
    if validate is not None:
        try:
            u_val, y_val, *v_rest = validate
        except (TypeError, ValueError):
            raise IdentInputError("validate must be a pair (u_val, y_val)") from None
        if v is not None and len(v_rest) != 1:
            raise IdentInputError(
                f"the model has measured inputs {list(res.inputs)}: give validate=(u_val, y_val, v_val) "
                "with v_val a mapping name -> validation record"
            )
        if v is None and v_rest:
            raise IdentInputError("validate has a third entry (measured inputs), but the estimate has none; "
                                  "give (u_val, y_val)")
        uv, yv = check_io(u_val, y_val, min_samples=k0 + 2, allow_nan=True, purpose="for validation")
        if not np.all(np.isfinite(uv)) or not np.all(np.isfinite(yv[:k0])):
            raise IdentInputError("validation input has missing samples; the model cannot be simulated")
        val_data = (uv, yv)
        if v is not None:
            from pidplus.ident._validate import check_measured

            vv = check_measured(v_rest[0], yv.size, u=uv)
            missing = [k for k in res.inputs if k not in vv]
            if missing:
                raise IdentInputError(f"validate's measured inputs lack {missing}; give one record per input")
            val_data = (uv, yv, {k: vv[k] for k in res.inputs})  # type: ignore[assignment]

    notes: list[str] = []
    at_bound = [k for k in res.nvr_at_bound if not res.params[k].constant]
    if at_bound:
        auto_any = any(not res.params[k].constant and _parse_form(k, forms.get(k, "auto"))[0] == "auto"
                       for k in names)
        notes.append(
            f"the ML NVRs of {', '.join(at_bound)} are at a bound of their range (normalised units): "
            "the one-step fit does not resolve the SDPs"
            + ("; the forms are chosen by simulation error, smoothed rbf SDPs fitted by penalised output "
               "error (the smoothing level chosen by the same score) among them"
               if auto_any and select == "sim" and refine else "")
        )
    lin0 = _linear_start(res)

    def build(form_of: Mapping[str, str]) -> list[ParamFit]:
        out = []
        for nm in names:
            p = res.params[nm]
            form = form_of.get(nm, "auto")
            if p.constant:
                canon = _parse_form(nm, form)[0]
                if canon not in ("const", "auto"):
                    raise IdentInputError(
                        f"forms[{nm!r}] = {form!r}, but {nm} was estimated as a constant (no state); "
                        "give it a state in sdp(..., states=...) first"
                    )
                out.append(_const_fit(p))
            else:
                out.append(_fit_param(p, form, bool(clip)))
        return out

    def starts(fits: list[ParamFit], lin: Mapping[str, float] | None = lin0) -> list[NDArray]:
        xs = [np.concatenate([f.coef for f in fits])]
        if lin is not None:
            xs.append(np.concatenate([np.r_[lin.get(f.name, f.coef[0]), np.zeros(len(f.coef) - 1)]
                                      for f in fits]))
        return xs

    N = y.size
    bounds = data_bounds(u, y)
    # a numerator of one term has no inverse response: the check (7 equilibria per candidate and fold)
    # is run only for m >= 2, and only when the record's steps do not show one themselves
    check_lead = res.structure[1] >= 2 and not _data_inverse(u, y, int(res.structure[2]))

    def stable(fs: list[ParamFit], local: bool = False) -> bool:
        """Tell whether a candidate is acceptable: stable frozen models, a gain of one sign over the data.

        ``local``: also stable local linearisations with a static gain of one sign at its equilibria
        across the output range (:func:`_local_ok`; the smoothed forms, whose factorisation the
        frozen check alone does not judge).
        """
        mdl = _to_model(res, fs, dt, name, bounds, clip)
        c = check_model(mdl, bounds, grid=7, n_obs=N)
        if not (c["stable"] and c["gain_sign_constant"] and (not local or _local_ok(mdl))):
            return False
        # an inverse response the record's own steps do not show is a factorisation of the SDPs
        # within the noise, not the plant (issue 26: the coupled tanks' best-fitting linear-form
        # n=2, m=2 model turns its local b1 negative above 15 cm, and its design was unstable on the
        # plant there)
        return not check_lead or _inverse_response(mdl) is None

    def diverges(fs: list[ParamFit]) -> bool:
        """Tell whether the candidate's free run on the estimation input leaves the data range."""
        rule: bool | str = "tangent" if clip is True else clip
        return bool(validate_fig(_to_model(res, fs, dt, name, bounds, rule), u, y, v).diverged)

    auto = [nm for nm in names if not res.params[nm].constant and
            _parse_form(nm, forms.get(nm, "auto"))[0] == "auto"]
    # the linear model may replace the SDPs only when no form was given explicitly
    all_auto = bool(auto) and all(nm in auto for nm in names if not res.params[nm].constant)

    cov_of: dict[int, dict[str, Any]] = {}  # id(fits) -> the refinement's covariance (whole record)

    def final(form_of: Mapping[str, str], smooth: float = 0.0) -> tuple[list[ParamFit], float, bool]:
        fs = build(form_of)
        r2_w, _ = _metrics(y, simulate_fit(specs, fs, u, y, k0, v), k0)
        done = False
        if refine:
            cv: dict[str, Any] = {}
            cand, _ = _refine(specs, fs, u, y, k0, N, starts(fs), max_nfev, v=v, cov=cv, smooth=smooth)
            r2_ref, _ = _metrics(y, simulate_fit(specs, cand, u, y, k0, v), k0)
            if np.isfinite(r2_ref) and (not np.isfinite(r2_w) or r2_ref > r2_w):
                fs, done = cand, True
                cov_of[id(fs)] = cv
        return fs, r2_w, done

    # ---- the linear floor: the linear route's model of the same structure (SRIV) and its
    # output-error refinement from SRIV (least squares on the free-run error)
    def linear_pair(lin: Mapping[str, float] | None, stop: int, skip: tuple[int, int] = (0, 0),
                    ) -> dict[str, list[ParamFit]]:
        if lin is None:
            return {}
        fs = _linear_fits(names, lin)
        out = {"sriv": fs}
        if refine:
            whole = stop == N and skip == (0, 0)  # the covariance only of the whole-record fit
            cv: dict[str, Any] = {}
            oe, _ = _refine(specs, fs, u, y, k0, stop, starts(fs, None), max_nfev, skip, v=v,
                            cov=cv if whole else None)
            out["oe"] = oe
            if whole:
                cov_of[id(oe)] = cv
        return out

    lin_full = linear_pair(lin0, N)

    def val_score(fs: list[ParamFit], check: bool) -> float:
        assert val_data is not None
        if check and not stable(fs):
            return math.inf
        return validate_fig(_to_model(res, fs, dt, name, bounds, clip), *val_data).rms

    scores: dict[str, float] = {}
    fitted: dict[str, tuple[list[ParamFit], float, bool]] = {}
    where = "selection"
    if val_data is not None:
        selection: dict[str, Any] = {"method": "validation"}
        where = "validation"
    elif not auto or not refine or select == "bic":
        selection = {"method": "given" if not auto else "bic"}
    elif folds >= 2:
        selection = {"method": "cv", "folds": int(folds)}
        where = f"{int(folds)}-fold blocked cross-validation"
    else:
        selection = {"method": "holdout", "holdout_fraction": holdout, "folds": 1}
        where = "hold-out"
    sdp_cands = [c for c in SIM_CANDIDATES if c != "const"]
    # smoothed rbf forms fitted by the penalised output error of Eq. (F.1), one candidate per
    # smoothing level, join the same selection (issue 26): the smoothing level is chosen by the
    # free-run error, which matters where the one-step ML NVRs do not resolve the SDPs (at a bound)
    # but also where they do and the free run disagrees (the Wiener plant of tests/test_ident_smooth.py)
    if auto and select == "sim" and refine:
        M = min(int(np.sum(np.isfinite(res.params[nm].state_values))) for nm in auto)
        K = min(SMOOTH_CENTRES, M // 25)
        if K >= 3:
            sdp_cands += [_smooth_key(f"rbf{K}", lam) for lam in SMOOTH_LAMBDAS]

    def with_cand(key: str) -> dict[str, str]:
        return {**dict(forms or {}), **{nm: _split_key(key)[0] for nm in auto}}

    if selection["method"] == "validation":
        # each candidate fitted on the whole estimation record, scored by the validation figure
        for key, fs in lin_full.items():
            scores[key] = val_score(fs, False)
        for cand in (sdp_cands if auto and select == "sim" and refine else []):
            try:
                fr = final(with_cand(cand), _split_key(cand)[1])
            except IdentInputError:
                continue
            fitted[cand] = fr
            scores[cand] = val_score(fr[0], True) if stable(fr[0], "~" in cand) else math.inf
    elif selection["method"] in ("cv", "holdout"):
        if selection["method"] == "cv":
            edges = np.linspace(0, N, int(folds) + 1).round().astype(int)
            blocks = [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]
        else:
            cut = min(max(int(round(N * (1.0 - holdout))), k0 + 10), N - 10)
            blocks = [(cut, N)]
        selection["blocks"] = blocks
        sse: dict[str, float] = {}
        cnt: dict[str, int] = {}
        for a, b in blocks:
            # training samples: everything outside the block; the SRIV start from the longest
            # contiguous training segment, the output-error refits on all training samples
            seg = (b, N) if N - b > a else (0, a)
            lin_f = _linear_start(res, seg) if seg[1] - seg[0] > 4 * k0 + 20 else None
            stop, skip = (a, (0, 0)) if b == N else (N, (a, b))
            cands = linear_pair(lin_f, stop, skip)
            for cand in sdp_cands:
                try:
                    f0 = build(with_cand(cand))
                except IdentInputError:
                    continue
                fc, _ = _refine(specs, f0, u, y, k0, stop, starts(f0, lin_f), max_nfev, skip,
                                one_start=True, v=v, smooth=_split_key(cand)[1])
                cands[cand] = fc if stable(fc, "~" in cand) else []
            for key, fc in cands.items():
                sq, nk = _block_sse(specs, fc, u, y, k0, (a, b), v) if fc else (math.inf, 1)
                sse[key] = sse.get(key, 0.0) + sq
                cnt[key] = cnt.get(key, 0) + nk
        scores = {k: math.sqrt(sse[k] / cnt[k]) if math.isfinite(sse[k]) and cnt[k] else math.inf
                  for k in sse}

    lin_scores = {k: scores.get(k, math.inf) for k in lin_full}
    best_lin = min(lin_scores, key=lin_scores.__getitem__) if lin_scores else None
    lin_rms = lin_scores[best_lin] if best_lin is not None else math.inf
    if best_lin is not None and not math.isfinite(lin_rms):
        best_lin = "oe" if "oe" in lin_full else "sriv"
    sdp_scores = {k: v for k, v in scores.items() if k not in lin_full and math.isfinite(v)}
    best_sdp = min(sdp_scores, key=sdp_scores.__getitem__) if sdp_scores else None
    sdp_rms = sdp_scores[best_sdp] if best_sdp is not None else math.inf
    chosen: str | None = None
    if selection["method"] in ("validation", "cv", "holdout") and (auto or best_lin is not None):
        if auto and best_sdp is not None and (best_lin is None or sdp_rms < (1.0 - margin) * lin_rms):
            chosen = best_sdp
        elif auto and best_lin is not None and not all_auto:
            chosen = best_sdp
            notes.append(f"the SDP forms given explicitly are kept although the linear model "
                         f"({_LIN_LABEL[best_lin]}) has {where} RMS {lin_rms:.4g}"
                         + (f" against {sdp_rms:.4g}" if best_sdp is not None else ""))
        elif auto and best_lin is not None:
            chosen = best_lin
            if best_sdp is not None:
                notes.append(
                    f"kept the linear model ({_LIN_LABEL[best_lin]}): the best SDP form ({best_sdp}) has "
                    f"{where} RMS {sdp_rms:.4g} against {lin_rms:.4g} for linear, not better by the "
                    f"{100 * margin:g} % margin"
                )
            else:
                notes.append(f"kept the linear model ({_LIN_LABEL[best_lin]}): no SDP form was "
                             f"acceptable (stable, gain of one sign) on the {where}")
        selection.update({"scores": scores, "linear_rms": lin_rms, "linear": best_lin or "",
                          "sdp_rms": sdp_rms, "sdp": best_sdp or "", "margin": margin})
    kept_linear = chosen is not None and chosen in lin_full
    if auto and chosen is not None and not kept_linear and len(sdp_scores) > 1:
        # identification for control (issue 26): among the SDP forms within the margin of the best,
        # prefer the one whose frozen model is its local linearisation
        near = {k: v for k, v in sdp_scores.items() if v <= (1.0 + margin) * sdp_rms}
        if len(near) > 1:
            models = {}
            for k in near:
                try:
                    fitted[k] = fitted.get(k) or final(with_cand(k), _split_key(k)[1])
                except IdentInputError:
                    continue
                models[k] = _to_model(res, fitted[k][0], dt, name, bounds, clip)
            if len(models) > 1:
                chosen, why = prefer_relevant({k: (near[k], m) for k, m in models.items()}, margin, where)
                selection["relevance_choice"] = why
                notes.append(why)
    if auto:
        selection["kept_linear"] = kept_linear
        selection["chosen"] = "const" if kept_linear else chosen

    if kept_linear:
        assert chosen is not None
        fits, r2_wls, refined = lin_full[chosen], math.nan, chosen == "oe"
        forms = {**forms, **{nm: "const" for nm in auto}}
    else:
        # the chosen candidate refitted on the whole record; when that refit is unstable (or changes
        # its gain sign), the next candidate that also beat the linear model by the margin, then linear
        beat = chosen in sdp_scores and (best_lin is None or sdp_rms < (1.0 - margin) * lin_rms)
        order: list[str | None] = [chosen]
        if beat:
            order += sorted((k for k in sdp_scores if k != chosen and (best_lin is None or sdp_scores[k] <
                             (1.0 - margin) * lin_rms)), key=sdp_scores.__getitem__)
        rejected: list[str] = []
        smooth = 0.0
        for ck in order:
            forms_k: dict[str, str] = with_cand(ck) if ck is not None else dict(forms or {})
            smooth = _split_key(ck)[1] if ck is not None else 0.0
            try:
                got = fitted.get(ck) if ck is not None else None
                fr = got if got is not None else final(forms_k, smooth)
            except IdentInputError:
                if ck is None or best_lin is None:
                    raise
                continue
            # a candidate refitted on the whole record must also follow that record's input in its free
            # run: one that leaves the data range there is the next candidate's turn (issue 26: pH
            # record 4's {1, 1, 1} scored 0.2256 by cross-validation and diverged refitted)
            if not (auto and ck is not None and best_lin is not None) or (
                    stable(fr[0], smooth > 0) and not diverges(fr[0])):
                chosen, forms = ck, forms_k
                fits, r2_wls, refined = fr
                break
            rejected.append(str(ck))
        else:
            chosen = None
        fell_back = bool(rejected) and chosen is None
        if rejected:
            notes.append(f"the {', '.join(rejected)} SDP model(s) refitted on the whole record are unstable "
                         "(frozen or local), change their gain sign over the data range, have an "
                         "inverse response the record's steps do not show or diverge on the record's input; "
                         + (f"took the next best, {chosen}" if chosen is not None
                            else f"kept the linear model ({_LIN_LABEL[best_lin]})"))  # type: ignore[index]
        if fell_back:
            assert best_lin is not None
            selection["kept_linear"] = True
            selection["chosen"] = "const"
            fits, r2_wls, refined = lin_full[best_lin], math.nan, best_lin == "oe"
            forms = {**forms, **{nm: "const" for nm in auto}}
            kept_linear = True
            smooth = 0.0
        elif auto and chosen is not None:
            selection["chosen"] = chosen
        if smooth > 0:
            selection["smoothing"] = {"form": _split_key(chosen or "")[0], "lambda": smooth}
            notes.append(
                f"chose the smoothed SDPs {_split_key(chosen or '')[0]} (penalised output error, Eq. F.1, "
                f"smoothing level lambda = {smooth:g} chosen by the {where} among "
                f"{', '.join(f'{lam:g}' for lam in SMOOTH_LAMBDAS)})"
            )
    if selection.get("scores") and best_lin is not None:
        final_key = best_lin if kept_linear else (chosen if chosen is not None else None)
        fig = scores.get(final_key, math.nan) if final_key is not None else math.nan
        selection["final_rms"] = fig
        if final_key is not None and math.isfinite(fig) and val_data is None:
            notes.append(
                f"{where} RMS: final model {fig:.4g}, best linear candidate ({_LIN_LABEL[best_lin]}) "
                f"{lin_rms:.4g}" + (" (the final model is that linear model)" if kept_linear else "")
            )
    # the extrapolation rule beyond the data range (Section 2.3: the SDPs are only identified over
    # it): clip=True continues each SDP by its tangent, or holds it at the boundary value when
    # that is better on the validation record
    rule: bool | str = clip
    extrap: dict[str, Any] = {}
    if clip is True:
        rule = "tangent"
        if val_data is not None and not all(f.kind == FORM_POLY and len(f.coef) == 1 for f in fits):
            figs = {r: validate_fig(_to_model(res, fits, dt, name, bounds, r), *val_data).rms
                    for r in ("tangent", True)}
            rule = True if figs[True] < figs["tangent"] else "tangent"
            extrap = {"rms_val_tangent": figs["tangent"], "rms_val_hold": figs[True]}
    extrap["rule"] = {"tangent": "tangent", True: "hold", False: "none"}[rule]
    model = _to_model(res, fits, dt, name, bounds, rule)
    est = validate_fig(model, u, y, v)
    checks = check_model(model, bounds, n_obs=N)
    ident: dict[str, Any] = {
        "method": "sdp back-fitting + fit",
        "structure": list(res.structure[:3]),
        "rt2": est.rt2,
        "rms": est.rms,
        "diverged": est.diverged,
        "K": est.K,
        "y0": np.asarray(y[: est.K], float).tolist(),
        "rt2_wls": r2_wls,
        "rt2_onestep": res.rt2,
        "refined": refined,
        "forms": {f.name: f.form for f in fits},
        "states": {f.name: f.state for f in fits},
        "nvr": {k: float(v) for k, v in res.nvr.items()},
        "nvr_at_bound": at_bound,
        "coefficients": {f.name: _flat_raw(f) for f in fits},
        "expressions": {f.name: f.text() for f in fits},
        "se": _coef_se(fits, cov_of.get(id(fits))),
        "selection": selection,
        "extrapolation": extrap,
        "initial_state": f"the first K = {est.K} measured outputs (pidplus.ident.validate)",
    }
    if not v:  # the output levels the record settled at under a held input (design judges margins there)
        from pidplus.ident._checks import settled_levels

        ident["levels"] = settled_levels(u, y)
    if val_data is not None:
        vr = validate_fig(model, *val_data)
        ident.update({"rt2_val": vr.rt2, "rms_val": vr.rms, "diverged_val": vr.diverged,
                      "y0_val": np.asarray(val_data[1][: vr.K], float).tolist()})
        if vr.diverged:
            notes.append("the model diverges in its validation run (free run leaves the data range)")
        if lin_full:
            lin_val = {k: scores[k] if k in scores and selection["method"] == "validation"
                       else val_score(fs, False) for k, fs in lin_full.items()}
            kb = min(lin_val, key=lin_val.__getitem__)
            ident["linear_rms_val"] = lin_val[kb]
            notes.append(
                f"validation RMS: final model {vr.rms:.4g}, best linear candidate ({_LIN_LABEL[kb]}) "
                f"{lin_val[kb]:.4g}" + (" (the final model is that linear model)" if kept_linear else "")
            )
            if vr.rms > lin_val[kb] and not kept_linear:
                notes.append(
                    f"the SDP model is WORSE on the validation record than the linear model of the same "
                    f"structure ({_LIN_LABEL[kb]}): RMS {vr.rms:.4g} against {lin_val[kb]:.4g}; "
                    "drop --form to let the route choose, or use the linear model"
                )
    if not model.is_linear and bounds.get("y") is not None:
        ident["relevance"] = relevance_note(model)
        on, fig = ((where, selection["final_rms"]) if math.isfinite(selection.get("final_rms", math.nan))
                   else ("validation", ident["rms_val"]) if "rms_val" in ident
                   else ("free-run (estimation record)", est.rms))
        notes.append(f"fit on the data: {on} RMS {fig:.4g}; fit for control: {ident['relevance']['message']}")
    notes.extend(checks["warnings"])
    ident["checks"] = checks
    at = _inverse_response(model) if check_lead else None
    if at is not None:
        ident["inverse_response"] = at
        notes.append(
            f"the model's local linearisation has an inverse response at y = {at:.4g} (its first input "
            "coefficient against the sign of its gain) that the record's steps do not show: a fit "
            "within the noise, which a design takes for the plant's; "
            f"a smaller numerator order m, or the leading b constant (--sdp b{int(res.structure[2])}=const), "
            "avoids it")
    ident["notes"] = notes
    model.meta["identification"] = ident
    return model


def _local_ok(model: SDPModel, points: int = 7) -> bool:
    """Tell whether the model's equilibria across its output range are stable with one gain sign.

    At ``points`` levels over ``model.bounds["y"]`` the equilibrium (:meth:`SDPModel.steady_state`,
    each guess continued from the previous level) and the local linearisation there
    (:meth:`SDPModel.linearise`): every pole inside the unit circle, the static gains finite and of
    one sign.  A level without an equilibrium fails.  This judges the model's own small-signal
    dynamics, which for an SDP factorisation the frozen parameters need not be (section 9 of
    docs/identification-sdp.md).
    """
    from pidplus.errors import ModelError

    b = (model.bounds or {}).get("y")
    if b is None or not b[1] > b[0]:
        return True
    gains = []
    guess: float | None = None
    for yv in np.linspace(b[0], b[1], points):
        try:
            u0, y0 = model.steady_state(y=float(yv), guess=guess)
            lin = model.linearise(u0, y0)
        except (ModelError, ValueError, ArithmeticError):
            return False
        poles = np.asarray(lin.poles, complex)
        if (poles.size and float(np.max(np.abs(poles))) >= 1.0) or not math.isfinite(lin.gain):
            return False
        gains.append(float(lin.gain))
        guess = u0
    g = np.asarray(gains)
    return bool(np.all(g > 0) or np.all(g < 0))


def _inverse_lead(b: Any, rel: float = 0.1) -> bool:
    """Tell whether numerator coefficients ``b`` (in lag order) start with an inverse response.

    The step response's first sizeable sample is the first b_j with |b_j| >= ``rel`` max |b| (smaller
    leading terms are the fit's rounding); against the static gain's sign, sign(sum b) for a stable
    denominator, an opposite sign is an inverse response (a real zero outside the unit circle).
    """
    bb = np.asarray(b, dtype=float).ravel()
    top = float(np.max(np.abs(bb))) if bb.size else 0.0
    if bb.size < 2 or not top > 0.0 or not np.all(np.isfinite(bb)):
        return False
    lead = float(bb[np.flatnonzero(np.abs(bb) >= rel * top)[0]])
    total = float(np.sum(bb))
    return total != 0.0 and math.copysign(1.0, lead) != math.copysign(1.0, total)


def _data_inverse(u: Any, y: Any, delay: int, *, rel_step: float = 0.1, early: int = 3,
                  k_sigma: float = 3.0) -> bool:
    """Tell whether the record's input steps show an inverse response (issue 26).

    At every input step (|u_k - u_(k-1)| >= ``rel_step`` of u's range) held for ``early`` + 5
    samples, the ``early`` samples from the first one the step can move (``delay``) are compared
    with the level before it, in the direction of the change the hold ends with: an inverse
    response moves against it by more than ``k_sigma`` noise deviations (the noise from the second
    differences of y, median absolute deviation, exact for white noise on a smooth response).
    True when a third of the judged steps (at least one) do.  Records without steps (a PRBS of
    small moves, noise only) give False: nothing contradicts a model there.
    """
    uu = np.asarray(u, dtype=float).ravel()
    yy = np.asarray(y, dtype=float).ravel()
    if uu.size < 10 or not np.all(np.isfinite(uu)) or not np.all(np.isfinite(yy)):
        return False
    span = float(np.ptp(uu))
    if not span > 0.0:
        return False
    d2 = np.diff(yy, 2)
    sigma = 1.4826 * float(np.median(np.abs(d2 - np.median(d2)))) / math.sqrt(6.0)
    steps = np.flatnonzero(np.abs(np.diff(uu)) >= rel_step * span) + 1
    if steps.size == 0:  # a smooth input (a slow sine, a ramp): no step to judge
        return False
    ends = np.r_[steps[1:], uu.size]
    judged = against = 0
    for k, e in zip(steps, ends, strict=True):
        first, last = k - 1 + delay, e - 1
        if last - first < early + 5:
            continue
        before = yy[k - 1]
        direction = math.copysign(1.0, yy[last] - before) if yy[last] != before else 0.0
        if direction == 0.0 or abs(yy[last] - before) <= k_sigma * sigma:
            continue
        judged += 1
        dip = float(np.min(direction * (yy[first:first + early] - before)))
        against += dip < -k_sigma * sigma
    return judged > 0 and 3 * against >= judged


def _inverse_response(model: SDPModel, points: int = 7) -> float | None:
    """Return the first output level where the model's local linearisation has an inverse response.

    At ``points`` levels over ``model.bounds["y"]`` (as :func:`_local_ok`) the local numerator
    beta_j (:meth:`SDPModel.linearise`) is judged by :func:`_inverse_lead`; ``None`` when there is
    none, or no range, or a level has no equilibrium (:func:`_local_ok` judges that).
    """
    from pidplus.errors import ModelError

    b = (model.bounds or {}).get("y")
    if b is None or not b[1] > b[0]:
        return None
    guess: float | None = None
    for yv in np.linspace(b[0], b[1], 1 if model.is_linear else points):
        try:
            u0, y0 = model.steady_state(y=float(yv), guess=guess)
            lin = model.linearise(u0, y0)
        except (ModelError, ValueError, ArithmeticError):
            return None
        if _inverse_lead(lin.b):
            return float(yv)
        guess = u0
    return None


def relevance_note(model: SDPModel) -> dict[str, Any]:
    """Check the model's control relevance at the middle of its data range (``agrees``, ``message``).

    :func:`pidplus.model._relevance.relevance` at the equilibrium at the middle of the output range
    (the default design point of ``pidplus design``) and across the range.
    """
    from pidplus.model._relevance import relevance

    lo, hi = (model.bounds or {})["y"]
    try:
        u0, y0 = model.steady_state(y=0.5 * (lo + hi))
        rel = relevance(model, u0, y0)
    except (ValueError, ArithmeticError) as exc:  # no equilibrium there: nothing to design on
        return {"agrees": False, "message": f"no equilibrium at the middle of the data range ({exc})",
                "pole_error": math.inf, "gain_error": math.inf}
    w = rel.worst
    return {"agrees": rel.agrees, "message": rel.message(), "pole_error": w.pole_error,
            "gain_error": w.gain_error}


def prefer_relevant(cands: Mapping[str, tuple[float, SDPModel]], margin: float,
                    where: str = "selection") -> tuple[str, str]:
    """Choose, among candidates equally good on the selection data, the control-relevant one.

    ``cands`` maps a form to its selection score (RMS, all within ``margin`` of the best) and its
    model.  The candidates whose frozen model agrees with their local linearisation
    (:func:`relevance_note`) come first, then the lowest score; the line returned states both fits
    of the chosen form and of the best-scoring one.

    Returns
    -------
    (str, str)
        The chosen form and the note.
    """
    rel = {k: relevance_note(m) for k, (_, m) in cands.items()}
    best_fit = min(cands, key=lambda k: cands[k][0])
    chosen = min(cands, key=lambda k: (not rel[k]["agrees"], cands[k][0]))
    fits = ", ".join(f"{k} RMS {cands[k][0]:.4g} "
                     f"({'frozen = local' if rel[k]['agrees'] else 'frozen != local'})"
                     for k in sorted(cands, key=lambda k: cands[k][0]))
    if chosen == best_fit:
        why = "the best fit is also the most control-relevant"
        if not rel[chosen]["agrees"]:
            why = "none has a frozen model that is its local dynamics; the best fit is kept"
        return chosen, (f"SDP forms within the {100 * margin:g} % margin on the {where}: {fits}; {why}")
    return chosen, (f"SDP forms within the {100 * margin:g} % margin on the {where}: {fits}; chose {chosen}, "
                    f"whose frozen model is its local linearisation, over the best fit {best_fit} "
                    f"({rel[best_fit]['message']})")


def _coef_se(fits: list[ParamFit], cov: Mapping[str, Any] | None) -> dict[str, list[float]]:
    """Return the standard errors of the refined coefficients in the units of the model file.

    Per parameter, for a polynomial form the standard errors of its coefficients in powers of the
    state, lowest first (as ``coefficients``): the refinement's Gauss-Newton covariance C of the
    internal coefficients c (:func:`_refine`) mapped by the linear map raw = T c of
    :func:`_poly_raw`, cov(raw) = T C T'.  Other forms are left out, and every parameter when the
    model was not refined on the whole record (the SRIV model or the weighted fit kept): ``{}``.
    """
    out: dict[str, list[float]] = {}
    if not cov or not np.array_equal(np.asarray(cov["x"]), np.concatenate([f.coef for f in fits])):
        return out
    C = np.asarray(cov["cov"], float)
    i = 0
    for f in fits:
        nc = len(f.coef)
        if f.kind == FORM_POLY:
            T = np.column_stack([_poly_raw(np.eye(nc)[j], f.shift, f.scale) for j in range(nc)])
            cr = T @ C[i: i + nc, i: i + nc] @ T.T
            out[f.name] = [float(math.sqrt(max(cr[j, j], 0.0))) for j in range(nc)]
        i += nc
    return out


def _flat_raw(f: ParamFit) -> list[float] | dict[str, Any]:
    r = f.raw()
    if "poly" in r:
        return [float(v) for v in r["poly"]]
    return r
