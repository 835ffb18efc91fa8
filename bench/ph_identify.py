"""Identify the pH demonstrator's SDP-TF from a simulated experiment on the pH CSTR; write the model file.

Regenerates ``src/pidplus/sim/ph_model.toml`` (package data, read by
:func:`pidplus.sim.plants.ph_neutralisation` so the demonstrator does not re-identify at import):

    python bench/ph_identify.py [--out PATH]

The experiment (``experiment()``): the base flow q3 held at 14 levels spanning pH 4.2-9.8, each for
80 samples (20 min at dt = 15 s) with a +/-0.15 ml/s random dither held 4 samples; 0.002 pH
measurement noise (seed 19).

The factorisation (control-relevant, docs/evaluation.md "pH demonstrator"):

    y_k = -a1 y_(k-1) + b1(y_(k-1)) u_(k-1) + c(y_(k-1))

* a1 and b1(pH) from :func:`pidplus.ident.sdp` on the *increments* (Delta y_k = -a1 Delta y_(k-1) +
  b1(y_(k-1)) Delta u_(k-1), scheduled on the pH level as an external state), using only the dither
  samples (the first 20 samples after each level change are marked missing): so b1(pH) is the local
  (tangent) gain of the titration curve times (1 + a1), and a1 the CSTR's residence-time pole.
* b1(pH) = exp(poly6(pH)), a weighted least-squares fit of log b1 to the nonparametric estimate.
* c(pH) = (1 + a1) pH - b1(pH) u_ss(pH) with u_ss(pH) a polynomial fit to the 14 plateaus, so the
  model's equilibria are the plant's titration curve; the frozen model (a1, b1(y*)) is then the
  local linearisation of the model at its equilibrium y* up to the fit error of u_ss' = (1+a1)/b1
  (which ``tests/test_ph_demonstrator.py`` measures).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from pidplus.ident import sdp
from pidplus.model import SDPModel
from pidplus.sim.plants import PHCSTR

LEVELS = (15.6, 13.0, 11.0, 12.0, 14.0, 16.0, 16.5, 17.0, 17.5, 18.5, 16.8, 15.0, 10.5, 15.6)
HOLD, SKIP, DITHER, NOISE, SEED = 80, 20, 0.15, 0.002, 19


def experiment(seed: int = SEED) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (u, y, dither mask) of the multi-level experiment on the pH CSTR."""
    rng = np.random.default_rng(seed)
    plant = PHCSTR()
    u, mask = [], []
    for level in LEVELS:
        u.append(level + np.repeat(rng.choice([-1.0, 1.0], HOLD // 4), 4) * DITHER)
        m = np.ones(HOLD, bool)
        m[:SKIP] = False
        mask.append(m)
    ua = np.concatenate(u)
    y = plant.simulate(ua) + rng.normal(0.0, NOISE, ua.size)
    return ua, y, np.concatenate(mask)


def _poly_expr(c: np.ndarray, var: str = "y[k-1]") -> str:
    """Horner form of numpy polyfit coefficients (highest power first) as an expression."""
    expr = repr(float(c[0]))
    for ci in c[1:]:
        expr = f"({expr})*{var} + {float(ci)!r}"
    return expr


def identify(seed: int = SEED) -> SDPModel:
    """Run the experiment and the identification; return the demonstrator's model."""
    u, y, mask = experiment(seed)
    du, dy = np.diff(u), np.diff(y)
    dy[~mask[1:]] = np.nan
    res = sdp(du, dy, (1, 1, 1), states={"b1": y[:-1].copy()}, tvp="IRW")
    s_a1 = res.params["a1"].series
    a1 = float(np.nanmean(s_a1))  # a constant parameter: the same value at every sample
    b = res.params["b1"]
    x, e, se = b.state_values, b.estimate, b.se
    ok = np.isfinite(x) & np.isfinite(e) & (e > 0)
    cb = np.polyfit(x[ok], np.log(e[ok]), 6, w=e[ok] / np.maximum(se[ok], 1e-6))
    # the plateaus: mean input and output over the last half of every level
    ends = np.cumsum([HOLD] * len(LEVELS))
    yl = np.array([y[k - HOLD // 2:k].mean() for k in ends])
    ul = np.array([u[k - HOLD // 2:k].mean() for k in ends])
    cu = np.polyfit(yl, ul, 5)
    b1 = f"exp({_poly_expr(cb)})"
    off = f"{1.0 + a1!r}*y[k-1] - ({b1})*({_poly_expr(cu)})"
    lo, hi = float(np.nanmin(y)), float(np.nanmax(y))
    meta = {"identification": {
        "route": "bench/ph_identify.py: pidplus.ident.sdp on the increments, b1 = exp(poly6)",
        "R2T": float(res.rt2), "levels": list(LEVELS), "seed": seed, "noise_std": NOISE,
        "u_range": [float(u.min()), float(u.max())]}}
    return SDPModel(a=[a1], b=[b1], delay=1, dt=PHCSTR().dt, offset=off, name="pH CSTR (identified SDP-TF)",
                    meta=meta, bounds={"y": (lo, hi)})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path,
                    default=Path(__file__).resolve().parents[1] / "src/pidplus/sim/ph_model.toml")
    args = ap.parse_args()
    m = identify()
    m.save(args.out)
    print(f"wrote {args.out}: a1 = {m.a_params[0].value:.4f}, pH range {m.bounds}")


if __name__ == "__main__":
    main()
