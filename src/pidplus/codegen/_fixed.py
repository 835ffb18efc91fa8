# ruff: noqa: E501  (lines of generated C are kept whole so the template reads like the output)
"""Fixed-point SDP-PID+: word-length analysis, a bit-true Python model and its generated C.

Scope: the ``fixed`` and ``affine`` gain kinds with one varying parameter and no per-sample
controllability check (the Eq. 30 fast path: both demonstrators), the state law, and polynomial
parameter expressions (numbers, signals, + - * and integer powers).  Other designs are refused.

Arithmetic (documented, identical in the model and the C):

* every signal s is a two's-complement integer of W <= 32 bits (held in int32) with f_s
  fractional bits (value = q / 2^f_s); f_s is chosen from the signal's range over the operating
  envelope (a double closed-loop run of the design scenario): the integer bits cover twice the
  largest magnitude seen (one bit of head-room), the rest are fractional bits;
* every result saturates to [-2^(W-1), 2^(W-1) - 1] (no wrap-around);
* a products is formed exactly in int64 and re-scaled by an arithmetic right shift with
  **round half up** (add 2^(s-1), shift; ``>>`` of a negative int64 is arithmetic in gcc/clang and
  in Python), a left shift saturates;
* u_raw = -sum k_i x_i accumulates the exact products aligned to f_u + 8 guard bits in int64;
* the back-calculation z += (u_raw - u) / k_z divides in int64 truncating toward zero (C99 ``/``);
* inputs arrive quantised (``quantize``: round half up, saturate); there is no NaN in integers:
  a reading that is unusable by the output contract (NaN, inf, |.| >= SIGNAL_MAX = 1e150) is
  rejected by the float wrapper, which calls ``reject_q`` (C: ``<name>_reject``) instead of the
  step: in automatic mode the last output is held, in manual mode the manual value is applied
  (rate-limited unless ``bypass_rate``) on the held error states with the integral
  back-calculated, as ``SDPPIDPlus.step`` does.  Saturating integers cannot overflow, so the
  "check before commit" of the contract never fires here;
* the single-parameter gain is held when the parameter leaves the admissible interval of the
  schedule (|k_i| <= k_max), quantised to the parameter's format.

``FixedController.step_q`` is the bit-true model on integers; ``generate_c_fixed`` writes the same
operations as C99 with ``<stdint.h>``; the tests check them bit-identical over closed-loop runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from pidplus.codegen._emit import fold_constants
from pidplus.codegen._spec import SIGNAL_MAX, spec_of
from pidplus.errors import ConfigError
from pidplus.model.expr import to_text, walk

__all__ = ["FixedController", "accepted_range", "box_bounds", "fixed_formats", "generate_c_fixed",
           "quant_bound", "smallest_word_length", "with_y_range"]

GUARD = 8  # extra fractional bits of the u_raw accumulator
I64 = (1 << 63) - 1


def _sat64(x: int) -> int:
    """Saturate to the symmetric int64 range [-(2^63 - 1), 2^63 - 1] (negation stays exact)."""
    return I64 if x > I64 else (-I64 if x < -I64 else x)


def _shift(x: int, s: int) -> int:
    """Return x * 2^s with round half up for s < 0 (int64 semantics, saturating left shift)."""
    if s >= 0:
        return _sat64(x << s) if s < 63 or x == 0 else (I64 if x > 0 else -I64)
    if s <= -63:
        return -1 if x < 0 else 0
    return (x >> (-s)) + ((x >> (-s - 1)) & 1)  # round half up: floor((x + 2^(-s-1)) / 2^-s)


def _intbits(maxabs: float) -> int:
    """Integer bits (above the binary point, sign excluded) covering 2 x maxabs."""
    if not maxabs > 0:
        return -8
    return max(-16, math.ceil(math.log2(2.0 * maxabs)))


@dataclass
class _Op:
    kind: str  # const | y | u | neg | add | sub | mul
    dst: int
    a: int = -1
    b: int = -1
    val: int = 0   # constant value (const) / lag (y, u)
    sa: int = 0    # shift of operand a (add/sub) or of the product (mul)
    sb: int = 0


def _strip_clips(tree: tuple, box: dict[str, tuple[float, float]] | None) -> tuple:
    """Replace ``clip(y[k-i], lo, hi)`` (the model's scheduling bounds) by the leaf where the box is inside.

    The model's bounds clip every signal leaf of an SDP (``SDPModel(bounds=...)``); with the readings
    restricted to ``box["y"]`` (the accepted range) and the inputs to the actuator limits
    ``box["u"]``, such a clip is the identity when the box lies inside ``[lo, hi]``.  Any other clip is
    left in place (and refused by :func:`_poly_tree`).
    """
    if box is None:
        return tree
    built: list[tuple] = []
    for nd in walk(tree):
        tag = nd[0]
        if tag in ("y", "u", "num"):
            built.append(nd)
        elif tag == "neg":
            built.append(("neg", built.pop()))
        elif tag == "bin":
            rt = built.pop()
            built.append(("bin", nd[1], built.pop(), rt))
        else:
            k = len(nd[2])
            args = tuple(built[len(built) - k:])
            del built[len(built) - k:]
            leaf, lo, hi = (args + (None, None, None))[:3]
            if (nd[1] == "clip" and k == 3 and leaf is not None and leaf[0] in box and lo is not None
                    and hi is not None and lo[0] == "num" and hi[0] == "num"
                    and float(lo[1]) <= box[leaf[0]][0] and box[leaf[0]][1] <= float(hi[1])):
                built.append(leaf)
            else:
                built.append(("call", nd[1], args))
    return built[0]


def _poly_tree(tree: tuple, box: dict[str, tuple[float, float]] | None = None) -> tuple:
    """Fold the tree's constants and expand its integer powers into products.

    Refuses (ConfigError) non-polynomial nodes; a scheduling-bounds clip whose range contains the
    accepted ``box`` is the identity and dropped first (:func:`_strip_clips`).
    """
    t = fold_constants(_strip_clips(tree, box))
    stack = [t]
    while stack:
        node = stack.pop()
        k = node[0]
        if k == "call":
            if node[1] == "clip":
                raise ConfigError(
                    "the fixed-point target drops the model's scheduling clip only where the accepted "
                    "reading range y_range and the actuator limits lie inside the model's bounds; "
                    f"narrow y_range or the limits to the bounds (clip {to_text(node)})"
                )
            raise ConfigError(f"the fixed-point target supports polynomial parameters only; {node[1]}() is not")
        if k == "bin":
            if node[1] == "/":
                raise ConfigError("the fixed-point target supports polynomial parameters only; '/' is not")
            if node[1] == "**" and not (node[3][0] == "num" and float(node[3][1]).is_integer() and 1 <= node[3][1] <= 8):
                raise ConfigError("the fixed-point target supports integer powers 1..8 only")
            stack.extend([node[2], node[3]])
        elif k == "neg":
            stack.append(node[1])

    def expand(node: tuple) -> tuple:  # iterative enough for the small polynomial trees of SDPs
        out: list[tuple] = []
        st: list[tuple[tuple, bool]] = [(node, False)]
        while st:
            nd, seen = st.pop()
            if nd[0] in ("num", "y", "u"):
                out.append(nd)
                continue
            kids = [nd[1]] if nd[0] == "neg" else [nd[2]] if nd[1] == "**" else [nd[2], nd[3]]
            if not seen:
                st.append((nd, True))
                st.extend((kd, False) for kd in reversed(kids))
                continue
            args = out[len(out) - len(kids):]
            del out[len(out) - len(kids):]
            if nd[0] == "neg":
                out.append(("neg", args[0]))
            elif nd[1] == "**":
                acc = args[0]
                for _ in range(int(nd[3][1]) - 1):
                    acc = ("bin", "*", acc, args[0])
                out.append(acc)
            else:
                out.append(("bin", nd[1], args[0], args[1]))
        return out[0]

    return expand(t)


#: the default accepted range widens the envelope's reading range by this fraction of its span on
#: each side (readings beyond it are implausible: rejected by the fixed point and, with the same
#: ``y_range``, by ``SDPPIDPlus``)
RANGE_MARGIN = 0.25

#: a box that every clip contains: the envelope's analysis drops every scheduling clip (its nodes
#: are then those of the tree FixedController runs wherever it accepts the clip as the identity)
_BOX_ALL = {"y": (math.inf, -math.inf), "u": (math.inf, -math.inf)}


def accepted_range(ctrl: Any, envelope: dict[str, Any] | None,
                   y_range: tuple[float, float] | None = None) -> tuple[float, float]:
    """Return the reading (and setpoint) range the fixed-point law accepts; see docs/codegen.md.

    In this order: ``y_range`` given; the controller's own ``y_range``; the model's identified
    scheduling bounds of y (``SDPModel.bounds["y"]``); the envelope's readings and setpoints widened
    by :data:`RANGE_MARGIN` of their span on each side.  The operating point y0 must lie inside.
    """
    src = "y_range"
    rng = y_range if y_range is not None else getattr(ctrl, "y_range", None)
    if rng is None:
        b = getattr(ctrl.model, "bounds", None) or {}
        if "y" in b:
            rng, src = b["y"], "the model's bounds of y"
    if rng is None and envelope is not None and "y_lo" in envelope:
        lo, hi = float(envelope["y_lo"]), float(envelope["y_hi"])
        pad = RANGE_MARGIN * max(hi - lo, abs(hi), abs(lo), 1e-12) if hi - lo <= 0 else RANGE_MARGIN * (hi - lo)
        rng, src = (lo - pad, hi + pad), "the envelope"
    if rng is None:
        raise ConfigError(
            "fixed point needs the accepted reading range: set y_range = [lo, hi] on the controller "
            "(controller file: [controller] y_range), or identify the model with bounds of y"
        )
    lo, hi = float(rng[0]), float(rng[1])
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ConfigError(f"accepted reading range {rng!r} ({src}) must be finite with lo < hi")
    y0 = float(ctrl.y0)
    if not lo <= y0 <= hi:
        raise ConfigError(
            f"the operating point y0 = {y0:g} is outside the accepted reading range [{lo:g}, {hi:g}] "
            f"({src}); widen y_range or start inside it"
        )
    return lo, hi


def _interval_nodes(tree: tuple, box: dict[str, tuple[float, float]]) -> list[tuple[float, float]]:
    """Interval of every node in post-order (the op program's order) with the signals in ``box``."""
    out: list[tuple[float, float]] = []
    res: list[tuple[float, float]] = []
    st: list[tuple[tuple, bool]] = [(tree, False)]
    while st:
        nd, seen = st.pop()
        k = nd[0]
        if k in ("num", "y", "u"):
            iv = (float(nd[1]), float(nd[1])) if k == "num" else box[k]
            res.append(iv)
            out.append(iv)
            continue
        kids = [nd[1]] if k == "neg" else [nd[2], nd[3]]
        if not seen:
            st.append((nd, True))
            st.extend((kd, False) for kd in reversed(kids))
            continue
        args = res[len(res) - len(kids):]
        del res[len(res) - len(kids):]
        if k == "neg":
            iv = (-args[0][1], -args[0][0])
        elif nd[1] == "+":
            iv = (args[0][0] + args[1][0], args[0][1] + args[1][1])
        elif nd[1] == "-":
            iv = (args[0][0] - args[1][1], args[0][1] - args[1][0])
        else:
            pr = [a * b for a in args[0] for b in args[1]]
            iv = (min(pr), max(pr))
        res.append(iv)
        out.append(iv)
    return out


def box_bounds(sp: Any, tree: tuple | None, box: dict[str, tuple[float, float]]) -> dict[str, Any]:
    """Worst-case magnitudes of the law's signals over the accepted box, for any input sequence.

    With y, r in ``box["y"] = [a, b]`` and u in the limits ``box["u"]`` (U_max = max |limit|),
    D = b - a: |y| <= max(|a|, |b|), |e| <= D, |de| <= 2 D (Eq. 11; the filtered Eq. 20 keeps it),
    every node of the parameter polynomial by interval arithmetic, |k_i| over the parameter's
    interval (intersected with the admissible one), and the integral state from -k x = u (the law
    is either unlimited, -k x = u_raw in the limits, or back-calculated to -k x = u):
    |z| <= (U_max + sum_(i>=1) K_i X_i) / min |k_z|, doubled plus D for the intermediate z + e and
    the back-calculation's quotient.
    """
    a, b = box["y"]
    ulo, uhi = box["u"]
    if not (math.isfinite(ulo) and math.isfinite(uhi)):
        raise ConfigError(
            f"fixed point needs finite actuator limits, got [{ulo:g}, {uhi:g}]: set u_min and u_max "
            "(the output format covers them)"
        )
    D = b - a
    Umax = max(abs(ulo), abs(uhi))
    out: dict[str, Any] = {"y": max(abs(a), abs(b)), "u": Umax, "e": D, "de": 2.0 * D, "nodes": []}
    if sp.kind == "affine":
        assert tree is not None
        ivs = _interval_nodes(tree, box)
        out["nodes"] = [max(abs(lo), abs(hi)) for lo, hi in ivs]
        vlo, vhi = ivs[-1]
        if sp.interval is not None:
            vlo, vhi = max(vlo, sp.interval[0]), min(vhi, sp.interval[1])
        kiv = [(min(c0 + vlo * c1, c0 + vhi * c1), max(c0 + vlo * c1, c0 + vhi * c1))
               for c0, c1 in zip(sp.c0, sp.C[0], strict=True)]
    else:
        kiv = [(v, v) for v in sp.k_frozen]
    out["k"] = [max(abs(lo), abs(hi)) for lo, hi in kiv]
    kz_lo, kz_hi = kiv[0]
    kz_min = 0.0 if kz_lo <= 0.0 <= kz_hi else min(abs(kz_lo), abs(kz_hi))
    if not kz_min > 0.0:
        raise ConfigError(
            "the integral gain k_z can vanish over the accepted reading range: the integral state has "
            "no bound to size its format; narrow y_range"
        )
    X = [D] + ([2.0 * D] if sp.form == "pid+" else []) + [D] * max(sp.n - 2, 0) + [Umax] * (sp.nb - 1)
    rest = sum(kb * xb for kb, xb in zip(out["k"][1:], X, strict=True))
    out["z"] = 2.0 * (Umax + rest) / kz_min + D
    return out


def _cover(bounds: dict[str, Any], envelope: dict[str, Any] | None) -> dict[str, Any]:
    """Integer bits per signal: the box bound (with 1/1000 head-room), and twice the envelope if given."""

    def bits(v: float) -> int:
        return -8 if not v > 0 else max(-16, math.ceil(math.log2(1.001 * v)))

    out: dict[str, Any] = {s: bits(bounds[s]) for s in ("y", "u", "e", "de", "z")}
    out["k"] = [bits(v) for v in bounds["k"]]
    out["nodes"] = [bits(v) for v in bounds["nodes"]]
    if envelope is not None:
        for s in ("u", "e", "de", "z"):
            out[s] = max(out[s], _intbits(envelope[s]))
        out["y"] = max(out["y"], _intbits(envelope["y"]), _intbits(envelope["r"]))
        out["k"] = [max(o, _intbits(m)) for o, m in zip(out["k"], envelope["k"], strict=True)]
        if envelope.get("nodes"):
            out["nodes"] = [max(o, _intbits(m)) for o, m in zip(out["nodes"], envelope["nodes"], strict=True)]
    return out


def quant_bound(fx: FixedController) -> float:
    """Return the stated quantisation bound of the fixed-point law against Python: 256 output LSBs.

    ``|u_fixed - u_python| <= 2^(8 - f_u)`` on every sample when both run the same law (the same
    ``y_range``) on the same readings.  Not a proven bound (the integral accumulates the readings'
    quantisation between back-calculations): measured at most 93 LSBs on the bitumen and 15 on the
    reeling wild-reading runs at W = 12..32 (docs/codegen.md); tests/test_codegen_envelope.py checks it
    for C fixed (W = 16, 24, 32) and Verilog (W = 16, 24).
    """
    return float(2.0 ** (GUARD - fx.f["u"]))


def with_y_range(ctrl: Any, y_range: tuple[float, float]) -> Any:
    """Return the same controller with ``y_range`` set: the Python law of the fixed-point targets.

    Built through the controller file's dict form (``controller_to_dict`` / ``controller_from_dict``),
    so every setting the file carries is kept.
    """
    from pidplus.runtime import controller_from_dict, controller_to_dict

    data = controller_to_dict(ctrl)
    data["controller"] = {**data["controller"], "y_range": [float(y_range[0]), float(y_range[1])]}
    return controller_from_dict(data, source="with_y_range")


def _eval_float(tree: tuple, Y: Any, U: Any) -> list[float]:
    """Values of every node in post-order (same order as the op program)."""
    vals: list[float] = []
    res: list[float] = []
    st: list[tuple[tuple, bool]] = [(tree, False)]
    while st:
        nd, seen = st.pop()
        k = nd[0]
        if k in ("num", "y", "u"):
            v = float(nd[1]) if k == "num" else float((Y if k == "y" else U)[nd[1]])
            res.append(v)
            vals.append(v)
            continue
        kids = [nd[1]] if k == "neg" else [nd[2], nd[3]]
        if not seen:
            st.append((nd, True))
            st.extend((kd, False) for kd in reversed(kids))
            continue
        args = res[len(res) - len(kids):]
        del res[len(res) - len(kids):]
        v = -args[0] if k == "neg" else {"+": args[0] + args[1], "-": args[0] - args[1], "*": args[0] * args[1]}[nd[1]]
        res.append(v)
        vals.append(v)
    return vals


class FixedController:
    """Bit-true fixed-point model of one SDP-PID+ controller (see the module docstring).

    Parameters
    ----------
    ctrl : SDPPIDPlus
        The (double) controller; its design and limits are quantised.
    W : int
        Word length, 8..32 bits.
    envelope : dict, optional
        ``{signal: max |value|}`` from :func:`envelope_of` (default: the controller's own
        scenario given by ``run``; pass it to share one analysis between word lengths).
    """

    def __init__(self, ctrl: Any, W: int, envelope: dict[str, Any] | None = None, *,
                 y_range: tuple[float, float] | None = None) -> None:
        if not 8 <= int(W) <= 32:
            raise ConfigError(f"word length W = {W}: use 8..32 bits (int32 containers)")
        sp = spec_of(ctrl, "fx")
        if sp.law != "state" or sp.kind not in ("fixed", "affine") or (sp.kind == "affine" and sp.aff1 is None):
            raise ConfigError(
                "the fixed-point target supports the fixed and the affine (one varying parameter, "
                f"no per-sample check) gain kinds with the state law; this design is {sp.kind}/{sp.law}"
            )
        if sp.structure != "unity":
            raise ConfigError(
                f"structure={sp.structure!r} is not supported by the fixed-point target; use "
                "structure='unity' (or the floating-point C target)"
            )
        self.sp, self.W = sp, int(W)
        self.lo, self.hi = -(1 << (self.W - 1)), (1 << (self.W - 1)) - 1
        if sp.kind == "affine":  # non-polynomial parameters are refused before the range is needed
            _poly_tree(sp.varying[0][1], _BOX_ALL)
        self.y_range = accepted_range(ctrl, envelope, y_range)
        box = {"y": self.y_range, "u": (float(sp.u_min), float(sp.u_max))}
        self.tree = _poly_tree(sp.varying[0][1], box) if sp.kind == "affine" else None
        #: worst-case magnitude of every signal over the accepted box (y, r in y_range, u in the
        #: limits, any sequence): the formats cover it, so no signal of the law saturates there
        self.bounds = box_bounds(sp, self.tree, box)
        cover = _cover(self.bounds, envelope)
        W1 = self.W - 1
        f = {s: W1 - cover[s] for s in ("y", "u", "e", "de", "z")}
        self.f = f
        N = sp.N
        self.fk = [W1 - b for b in cover["k"]]
        self.facc = f["u"] + GUARD
        # gain program: k_i = c0_i + v * c1_i (affine) or embedded constants (fixed)
        if sp.kind == "affine":
            self.f_nodes = [W1 - b for b in cover["nodes"]]
            self.fv = self.f_nodes[-1]
            self.c0 = [self.q(v, fk) for v, fk in zip(sp.c0, self.fk, strict=True)]
            self.fc1 = [W1 - _intbits(abs(v)) for v in sp.C[0]]
            self.c1 = [self.q(v, fc) for v, fc in zip(sp.C[0], self.fc1, strict=True)]
            self.ops = self._program()
            assert sp.interval is not None
            self.v_lo, self.v_hi = self.q(sp.interval[0], self.fv), self.q(sp.interval[1], self.fv)
        else:
            self.kq = [self.q(v, fk) for v, fk in zip(sp.k_frozen, self.fk, strict=True)]
        self.fu = f["u"]
        self.u_min_q = self.q(max(sp.u_min, -1e300), self.fu)
        self.u_max_q = self.q(min(sp.u_max, 1e300), self.fu)
        self.du_q = None if sp.du_max is None else self.q(sp.du_max, self.fu)
        # the accepted range in the y format (q is monotone: a float inside gives a q inside)
        self.y_lo_q, self.y_hi_q = self.q(self.y_range[0], f["y"]), self.q(self.y_range[1], f["y"])
        self.N = N
        self.reset()

    # -- arithmetic -----------------------------------------------------------------------------
    def sat(self, x: int) -> int:
        return self.hi if x > self.hi else (self.lo if x < self.lo else x)

    def q(self, v: float, f: int) -> int:
        """Quantise a float: round half up to f fractional bits, saturate to W bits."""
        if not math.isfinite(v):
            return self.hi if v > 0 else self.lo
        return self.sat(math.floor(v * 2.0**f + 0.5))

    def _program(self) -> list[_Op]:
        ops: list[_Op] = []
        fmt: list[int] = []
        assert self.tree is not None
        st: list[tuple[tuple, bool]] = [(self.tree, False)]
        res: list[int] = []
        while st:
            nd, seen = st.pop()
            k = nd[0]
            i = len(ops)
            fo = self.f_nodes[i]
            if k in ("num", "y", "u"):
                if k == "num":
                    ops.append(_Op("const", i, val=self.q(float(nd[1]), fo)))
                else:
                    fs = self.f["y" if k == "y" else "u"]
                    ops.append(_Op(k, i, val=int(nd[1]), sa=fo - fs))
                fmt.append(fo)
                res.append(i)
                continue
            kids = [nd[1]] if k == "neg" else [nd[2], nd[3]]
            if not seen:
                st.append((nd, True))
                st.extend((kd, False) for kd in reversed(kids))
                continue
            args = res[len(res) - len(kids):]
            del res[len(res) - len(kids):]
            if k == "neg":
                ops.append(_Op("neg", i, a=args[0], sa=fo - fmt[args[0]]))
            elif nd[1] == "*":
                ops.append(_Op("mul", i, a=args[0], b=args[1], sa=fo - fmt[args[0]] - fmt[args[1]]))
            else:
                ops.append(_Op("add" if nd[1] == "+" else "sub", i, a=args[0], b=args[1],
                               sa=fo - fmt[args[0]], sb=fo - fmt[args[1]]))
            fmt.append(fo)
            res.append(i)
        return ops

    def _run_program(self) -> int:
        R: list[int] = []
        for op in self.ops:
            if op.kind == "const":
                v = op.val
            elif op.kind == "y":
                v = self.sat(_shift(self.Y[op.val], op.sa))
            elif op.kind == "u":
                v = self.sat(_shift(self.U[op.val], op.sa))
            elif op.kind == "neg":
                v = self.sat(_shift(-R[op.a], op.sa))
            elif op.kind == "mul":
                v = self.sat(_shift(R[op.a] * R[op.b], op.sa))
            elif op.kind == "add":
                v = self.sat(_sat64(_shift(R[op.a], op.sa) + _shift(R[op.b], op.sb)))
            else:
                v = self.sat(_sat64(_shift(R[op.a], op.sa) - _shift(R[op.b], op.sb)))
            R.append(v)
        return R[-1]

    def _gain(self) -> list[int] | None:
        """Return the gain at chi_(k+1), or None when the parameter is outside the admissible interval."""
        if self.sp.kind == "fixed":
            return list(self.kq)
        v = self._run_program()
        if not self.v_lo <= v <= self.v_hi:
            return None
        return [self.sat(_sat64(c0 + _shift(v * c1, fk - self.fv - fc)))
                for c0, c1, fk, fc in zip(self.c0, self.c1, self.fk, self.fc1, strict=True)]

    # -- controller -------------------------------------------------------------------------------
    def reset(self) -> None:
        sp, f = self.sp, self.f
        y0, u0 = self.q(sp.y0, f["y"]), self.q(sp.u0, f["u"])
        self.Y = [0] + [y0] * (sp.ly + 1)
        self.U = [0, u0] + [u0] * (sp.lu + 1)
        self.eh = [0] * (sp.n + 1)
        self.de = 0
        self.manual: int | None = None
        self.bypass_rate = False
        self.n_limited = self.n_nonfinite = self.n_uncontrollable = self.n_implausible = 0
        k = self._gain()
        if k is None:
            raise ConfigError("the fixed-point gain is not admissible at the starting point")
        self.k = k
        # bumpless start: z = -(u0 + sum_j k_uj u0) / k_z
        acc = _shift(u0, self.facc - f["u"])
        for i in range(sp.i_u, sp.N):
            acc = _sat64(acc + _shift(self.k[i] * u0, self.facc - self.fk[i] - f["u"]))
        self.z = self._div(-acc, self.facc) if self.k[0] != 0 else 0
        self.u_last = u0

    def _div(self, num: int, fnum: int) -> int:
        """Return num / k_z in the z format (num has fnum fractional bits); C99 truncation."""
        s = self.f["z"] + self.fk[0] - fnum
        n = _shift(num, s)
        d = self.k[0]
        qt = abs(n) // abs(d)
        return self.sat(qt if (n >= 0) == (d > 0) else -qt)

    def set_manual_q(self, u_q: int, bypass_rate: bool = False) -> None:
        self.manual = min(max(int(u_q), self.u_min_q), self.u_max_q)
        self.bypass_rate = bool(bypass_rate)

    def set_auto(self) -> None:
        self.manual = None
        self.bypass_rate = False

    def _law(self, z: int, e: int, de: int) -> tuple[int, int]:
        """u_raw = -k x (Eq. 24) at x = [z, e, de, eh[2..n-1], U[2..nb]]: (accumulator, u_raw)."""
        sp, f = self.sp, self.f
        x = [(z, f["z"]), (e, f["e"])]
        if sp.form == "pid+":
            x.append((de, f["de"]))
        x += [(self.eh[i], f["e"]) for i in range(2, sp.n)]
        x += [(self.U[j], f["u"]) for j in range(2, sp.nb + 1)]
        acc = 0
        for (xi, fx), ki, fk in zip(x, self.k, self.fk, strict=True):
            acc = _sat64(acc + _shift(ki * xi, self.facc - fk - fx))
        u_raw_acc = -acc
        return u_raw_acc, self.sat(_shift(u_raw_acc, f["u"] - self.facc))

    # ---- GUARD / MANUAL / LIMITS (mirror of the output contract, docs/conventions.md) ----------
    def _clip(self, u: int, lo: int, hi: int) -> int:
        return lo if u < lo else (hi if u > hi else u)

    def _manual_value(self) -> int:
        assert self.manual is not None
        u = self.manual
        if self.du_q is not None and not self.bypass_rate:
            u = self._clip(u, self.U[2] - self.du_q, self.U[2] + self.du_q)
        return self._clip(u, self.u_min_q, self.u_max_q)

    def _output_stage(self, u_raw_acc: int, u_raw: int, z: int) -> tuple[int, int]:
        """(u, z'): manual value or rate limit, then the actuator limits; back-calculation."""
        if self.manual is not None:
            u = self._manual_value()
        else:
            u = u_raw
            if self.du_q is not None:
                u = self._clip(u, self.U[2] - self.du_q, self.U[2] + self.du_q)
            u = self._clip(u, self.u_min_q, self.u_max_q)
        if u != u_raw:
            self.n_limited += self.manual is None
            if self.k[0] != 0:
                z = self.sat(z + self._div(_sat64(u_raw_acc - _shift(u, self.facc - self.f["u"])), self.facc))
        return u, z

    def reject_q(self, implausible: bool = False) -> int:
        """Handle a rejected sample (unusable reading): hold the output or apply the manual value.

        In auto the output is held; in manual the manual value is applied on the held error states,
        the integral back-calculated.  ``implausible``: the reading was outside ``y_range``
        (counted in ``n_implausible``, as ``SDPPIDPlus`` does), else unusable (``n_nonfinite``).
        """
        if implausible:
            self.n_implausible += 1
        else:
            self.n_nonfinite += 1
        if self.manual is None:
            return self._clip(self.U[2], self.u_min_q, self.u_max_q)  # limits fixed: U[2] itself
        u_raw_acc, u_raw = self._law(self.z, self.eh[0], self.de)
        u, self.z = self._output_stage(u_raw_acc, u_raw, self.z)
        self.U = [0, u, u] + self.U[2:-1]
        return u

    def step_q(self, r_q: int, y_q: int) -> int:
        """One sample on quantised inputs (f_y fractional bits); returns u in f_u bits.

        A reading or setpoint outside the accepted range ``[y_lo_q, y_hi_q]`` is rejected
        (:meth:`reject_q`, implausible): inside it no signal of the law can saturate.
        """
        if not (self.y_lo_q <= y_q <= self.y_hi_q and self.y_lo_q <= r_q <= self.y_hi_q):
            return self.reject_q(True)
        sp, f = self.sp, self.f
        # ---- the law: e, de, z, histories, gain at chi_(k+1) ----
        e = self.sat(_shift(self.sat(r_q - y_q), f["e"] - f["y"]))
        if sp.n >= 2:
            de = self.sat(_shift(self.sat(e - self.eh[0]), f["de"] - f["e"]))
        else:  # Eq. (20): (e - e_(k-1) + de) / 2
            de = self.sat(_shift(_sat64(_shift(self.sat(e - self.eh[0]), f["de"] - f["e"]) + self.de), -1))
        self.eh = [e] + self.eh[:-1]
        self.Y = [0, y_q] + self.Y[1:-1]
        k = self._gain()
        if k is None:
            self.n_uncontrollable += 1  # the last valid gain is held
        else:
            self.k = k
        z = self.sat(_sat64(self.z + _shift(e, f["z"] - f["e"])))
        u_raw_acc, u_raw = self._law(z, e, de)
        u, z = self._output_stage(u_raw_acc, u_raw, z)
        self.z, self.de = z, de
        self.U = [0, u, u] + self.U[2:-1]
        return u

    # -- float wrapper (closed loops with a float plant) ------------------------------------------
    def step(self, r: float, y: float) -> float:
        """One sample on floats: the contract's usable test, then the accepted range, then :meth:`step_q`.

        The same order and the same tests as ``SDPPIDPlus(..., y_range=self.y_range).step``: a
        NaN/inf/|.| >= 1e150 reading is non-finite, a reading outside ``y_range`` implausible (both
        rejected); a setpoint outside ``y_range`` is rejected too (the Python controller does not
        check the setpoint: keep it inside the range).
        """
        if not (abs(r) < SIGNAL_MAX and abs(y) < SIGNAL_MAX):  # NaN fails too
            return self.reject_q() / 2.0 ** self.f["u"]
        lo, hi = self.y_range
        if not (lo <= y <= hi and lo <= r <= hi):
            return self.reject_q(True) / 2.0 ** self.f["u"]
        fy = self.f["y"]
        return self.step_q(self.q(r, fy), self.q(y, fy)) / 2.0 ** self.f["u"]

    def set_manual(self, u: float, *, bypass_rate: bool = False) -> None:
        if not abs(u) < SIGNAL_MAX:
            raise ValueError(f"the manual output must be finite (|u| < 1e150), got {u!r}")
        self.set_manual_q(self.q(u, self.f["u"]), bypass_rate)


def envelope_of(ctrl: Any, runs: list[tuple[Any, Any]]) -> dict[str, Any]:
    """Largest magnitudes of every signal of the law over closed-loop runs of the double controller.

    ``runs`` is a list of ``(r, y_measured)`` records; the controller is stepped through each and
    its internal signals are collected (e, de, z, y, r, u, the gains and every node of the
    parameter expression).
    """
    sp = spec_of(ctrl, "fx")
    env: dict[str, Any] = {s: 0.0 for s in ("y", "u", "e", "de", "z", "r")}
    kmax = np.zeros(sp.N)
    tree = _poly_tree(sp.varying[0][1], _BOX_ALL) if sp.kind == "affine" else None
    nodes = None
    env["u"] = max(abs(ctrl.u_min) if math.isfinite(ctrl.u_min) else 0.0,
                   abs(ctrl.u_max) if math.isfinite(ctrl.u_max) else 0.0, abs(ctrl.u0))
    env["y"] = abs(ctrl.y0)
    env["y_lo"] = env["y_hi"] = float(ctrl.y0)
    for r, ym in runs:
        ctrl.reset()
        for rk, yk in zip(r, ym, strict=True):
            if tree is not None:  # the histories at chi_(k+1) as the step will see them
                yh, uh = ctrl.y_history, ctrl.u_history  # newest first (public views)
                Y = [0.0, yk] + yh[:-1]
                U = [0.0, uh[0]] + uh  # U[1]: the stand-in for u_k (conventions.md)
                vals = np.abs(_eval_float(tree, Y, U))
                nodes = vals if nodes is None else np.maximum(nodes, vals)
            u = ctrl.step(rk, yk)
            x = ctrl.x
            env["z"] = max(env["z"], abs(x[0]))
            env["e"] = max(env["e"], abs(x[1]))
            if sp.form == "pid+":
                env["de"] = max(env["de"], abs(x[2]))
            env["y"] = max(env["y"], abs(yk))
            env["r"] = max(env["r"], abs(rk))
            if abs(yk) < SIGNAL_MAX and abs(rk) < SIGNAL_MAX:
                env["y_lo"] = min(env["y_lo"], float(yk), float(rk))
                env["y_hi"] = max(env["y_hi"], float(yk), float(rk))
            env["u"] = max(env["u"], abs(u))
            kmax = np.maximum(kmax, np.abs(ctrl.k))
    env["k"] = kmax.tolist()
    env["nodes"] = [] if nodes is None else nodes.tolist()
    ctrl.reset()
    return env


def fixed_formats(fx: FixedController) -> dict[str, int]:
    """Fractional bits per signal (``Q(W - 1 - f).f``)."""
    out = dict(fx.f)
    out.update({f"k{i}": fk for i, fk in enumerate(fx.fk)})
    return out


def smallest_word_length(ok: Any, lo: int = 8, hi: int = 32) -> int | None:
    """Smallest W in [lo, hi] with ``ok(W)`` true, scanning upward (claims are not monotone in W)."""
    for W in range(lo, hi + 1):
        if ok(W):
            return W
    return None


def generate_c_fixed(fx: FixedController, name: str) -> dict[str, str]:
    """Generate C99 (``<stdint.h>`` only) of the bit-true model ``fx``.

    The functions are ``<name>_init``, ``_step(r_q, y_q)``, ``_set_manual(u_q)``, ``_set_auto``;
    integers in the formats of :func:`fixed_formats`.
    """
    sp, f = fx.sp, fx.f
    N, n, nb = sp.N, sp.n, sp.nb
    LY, LU = sp.ly + 2, sp.lu + 3
    U_ = name.upper()
    h = [f"/* {name}.h -- fixed-point SDP-PID+ (W = {fx.W} bits) generated by pidplus.codegen. */",
         f"#ifndef {U_}_H", f"#define {U_}_H", "#include <stdint.h>",
         f"/* formats (fractional bits): y, r: {f['y']}; u: {f['u']}; e: {f['e']}; de: {f['de']}; z: {f['z']} */",
         f"#define {U_}_FY {f['y']}", f"#define {U_}_FU {f['u']}",
         f"/* accepted reading and setpoint range y_range = [{fx.y_range[0]!r}, {fx.y_range[1]!r}]: outside it",
         f"   {name}_step rejects the sample (n_implausible), as SDPPIDPlus(y_range=...) does */",
         f"#define {U_}_Y_LO_Q {fx.y_lo_q}", f"#define {U_}_Y_HI_Q {fx.y_hi_q}",
         "typedef struct {",
         f"    int32_t Y[{LY}], U[{LU}], eh[{n + 1}], k[{N}];",
         "    int32_t z, de, manual_u; int manual, bypass_rate; long n_limited, n_nonfinite, n_uncontrollable, n_implausible;",
         f"}} {name}_state;",
         f"void {name}_init({name}_state *s);",
         f"int32_t {name}_step({name}_state *s, int32_t r_q, int32_t y_q);",
         f"void {name}_set_manual({name}_state *s, int32_t u_q, int bypass_rate);",
         f"/* call instead of {name}_step when the reading is unusable (NaN, inf, |.| >= 1e150): */",
         f"int32_t {name}_reject({name}_state *s);",
         f"void {name}_set_auto({name}_state *s);",
         f"unsigned long {name}_state_size(void);",
         f"#endif /* {U_}_H */", ""]
    c: list[str] = []
    w = c.append
    w(f"/* {name}.c -- generated by pidplus.codegen (bit-true to pidplus.codegen._fixed.FixedController). */")
    w("#include <stdint.h>")
    w(f'#include "{name}.h"')
    w(f"static int32_t {name}_sat(int64_t x) {{ return x > {fx.hi} ? {fx.hi} : (x < {fx.lo} ? {fx.lo} : (int32_t)x); }}")
    w(f"static int64_t {name}_sat64(int64_t a, int64_t b) {{  /* a + b saturating */")
    w("    if (b > 0 && a > INT64_MAX - b) return INT64_MAX;")
    w("    if (b < 0 && a < -INT64_MAX - b) return -INT64_MAX;")
    w("    return a + b;")
    w("}")
    w("/* x * 2^s: round half up for s < 0 (arithmetic shift), saturating for s > 0 */")
    w(f"static int64_t {name}_sh(int64_t x, int s) {{")
    w("    if (s >= 0) {")
    w("        if (s >= 63) return x > 0 ? INT64_MAX : (x < 0 ? -INT64_MAX : 0);")
    w("        if (x > (INT64_MAX >> s)) return INT64_MAX;")
    w("        if (x < -(INT64_MAX >> s)) return -INT64_MAX;")
    w("        return x * ((int64_t)1 << s);")
    w("    }")
    w("    if (-s >= 63) return x < 0 ? -1 : 0;")
    w("    return (x >> (-s)) + ((x >> (-s - 1)) & 1);  /* round half up without overflow */")
    w("}")
    w(f"static int32_t {name}_div(const {name}_state *s, int64_t num) {{  /* num / k_z into the z format */")
    w(f"    int64_t nn = {name}_sh(num, {f['z'] + fx.fk[0] - fx.facc});")
    w(f"    return {name}_sat(nn / (int64_t)s->k[0]);  /* C99: truncation toward zero */")
    w("}")
    # gain
    w(f"static int {name}_gain({name}_state *s) {{  /* 0: parameter outside the admissible interval, gain held */")
    if sp.kind == "fixed":
        w(f"    static const int32_t kq[{N}] = {{{', '.join(map(str, fx.kq))}}};")
        w("    int i;")
        w(f"    for (i = 0; i < {N}; ++i) s->k[i] = kq[i];")
    else:
        w(f"    int32_t R[{len(fx.ops)}];")
        for op in fx.ops:
            i = op.dst
            if op.kind == "const":
                w(f"    R[{i}] = {op.val};")
            elif op.kind in ("y", "u"):
                w(f"    R[{i}] = {name}_sat({name}_sh(s->{op.kind.upper()}[{op.val}], {op.sa}));")
            elif op.kind == "neg":
                w(f"    R[{i}] = {name}_sat({name}_sh(-(int64_t)R[{op.a}], {op.sa}));")
            elif op.kind == "mul":
                w(f"    R[{i}] = {name}_sat({name}_sh((int64_t)R[{op.a}] * R[{op.b}], {op.sa}));")
            else:
                sign = "+" if op.kind == "add" else "-"
                b = f"{name}_sh(R[{op.b}], {op.sb})"
                b = b if sign == "+" else f"-{b}"
                w(f"    R[{i}] = {name}_sat({name}_sat64({name}_sh(R[{op.a}], {op.sa}), {b}));")
        v = f"R[{len(fx.ops) - 1}]"
        tests = ([f"{fx.v_lo} <= {v}"] if fx.v_lo > fx.lo else []) + ([f"{v} <= {fx.v_hi}"] if fx.v_hi < fx.hi else [])
        if tests:  # the admissible interval, where narrower than the W-bit range
            w(f"    if (!({' && '.join(tests)})) return 0;")
        for i in range(N):
            w(f"    s->k[{i}] = {name}_sat({name}_sat64({fx.c0[i]}, {name}_sh((int64_t){v} * {fx.c1[i]}, {fx.fk[i] - fx.fv - fx.fc1[i]})));")
    w("    return 1;")
    w("}")
    w(f"unsigned long {name}_state_size(void) {{ return (unsigned long)sizeof({name}_state); }}")
    # init
    y0, u0 = fx.q(sp.y0, f["y"]), fx.q(sp.u0, f["u"])
    w(f"void {name}_init({name}_state *s) {{")
    w("    int i; int64_t acc;")
    w("    s->Y[0] = 0;")
    w(f"    for (i = 1; i < {LY}; ++i) s->Y[i] = {y0};")
    w("    s->U[0] = 0;")
    w(f"    for (i = 1; i < {LU}; ++i) s->U[i] = {u0};")
    w(f"    for (i = 0; i <= {n}; ++i) s->eh[i] = 0;")
    w("    s->de = 0; s->manual = 0; s->bypass_rate = 0; s->manual_u = 0;")
    w("    s->n_limited = 0; s->n_nonfinite = 0; s->n_uncontrollable = 0; s->n_implausible = 0;")
    w(f"    (void){name}_gain(s);  /* admissible at the start: checked by the generator */")
    w(f"    acc = {name}_sh({u0}, {fx.facc - f['u']});")
    w(f"    for (i = {sp.i_u}; i < {N}; ++i) {{")
    fk_list = "{" + ", ".join(map(str, fx.fk)) + "}"
    w(f"        static const int fk[{N}] = {fk_list};")
    w(f"        acc = {name}_sat64(acc, {name}_sh((int64_t)s->k[i] * {u0}, {fx.facc} - fk[i] - {f['u']}));")
    w("    }")
    w(f"    s->z = s->k[0] != 0 ? {name}_div(s, -acc) : 0;")
    w("}")
    w(f"void {name}_set_manual({name}_state *s, int32_t u_q, int bypass_rate) {{")
    w(f"    s->manual_u = u_q < {fx.u_min_q} ? {fx.u_min_q} : (u_q > {fx.u_max_q} ? {fx.u_max_q} : u_q);")
    w("    s->manual = 1; s->bypass_rate = bypass_rate != 0;")
    w("}")
    w(f"void {name}_set_auto({name}_state *s) {{ s->manual = 0; s->bypass_rate = 0; }}")
    terms = [("z", f["z"]), ("e", f["e"])]
    if sp.form == "pid+":
        terms.append(("de", f["de"]))
    terms += [(f"s->eh[{i}]", f["e"]) for i in range(2, n)]
    terms += [(f"s->U[{j}]", f["u"]) for j in range(2, nb + 1)]

    def law(zv: str, ev: str, dv: str) -> None:
        """Emit the C lines of u_raw_acc, u_raw = -k x at x = [zv, ev, dv, eh[2..], U[2..]]."""
        w("    acc = 0;")
        for i, (xe, fxx) in enumerate(terms):
            xe = {"z": zv, "e": ev, "de": dv}.get(xe, xe)
            w(f"    acc = {name}_sat64(acc, {name}_sh((int64_t)s->k[{i}] * {xe}, {fx.facc - fx.fk[i] - fxx}));")
        w("    u_raw_acc = -acc;")
        w(f"    u_raw = {name}_sat({name}_sh(u_raw_acc, {f['u'] - fx.facc}));")

    # ==== GUARD / MANUAL / LIMITS: one block (mirror of FixedController._output_stage) ====
    w("/* ==== GUARD / MANUAL / LIMITS (mirror of the output contract, docs/conventions.md) ==== */")
    w(f"static int64_t {name}_clip(int64_t u, int64_t lo, int64_t hi) {{ return u < lo ? lo : (u > hi ? hi : u); }}")
    w(f"static int64_t {name}_output_stage({name}_state *s, int64_t u_raw_acc, int32_t u_raw, int32_t *z) {{")
    w("    int64_t u = u_raw;")
    w("    if (s->manual) {")
    w("        u = s->manual_u;")
    if fx.du_q is not None:
        w(f"        if (!s->bypass_rate) u = {name}_clip(u, (int64_t)s->U[2] - {fx.du_q}, (int64_t)s->U[2] + {fx.du_q});")
    w("    } else {")
    if fx.du_q is not None:
        w(f"        u = {name}_clip(u, (int64_t)s->U[2] - {fx.du_q}, (int64_t)s->U[2] + {fx.du_q});")
    w("    }")
    w(f"    u = {name}_clip(u, {fx.u_min_q}, {fx.u_max_q});")
    w("    if (u != u_raw) {")
    w("        if (!s->manual) s->n_limited++;")
    w(f"        if (s->k[0] != 0) *z = {name}_sat((int64_t)*z + {name}_div(s, {name}_sat64(u_raw_acc, -{name}_sh(u, {fx.facc - f['u']}))));")
    w("    }")
    w("    return u;")
    w("}")
    w(f"static int32_t {name}_reject_as({name}_state *s, int implausible) {{  /* a rejected sample: hold (auto) or manual on the held states */")
    w("    int64_t acc, u_raw_acc, u; int32_t u_raw, z; int i;")
    w("    if (implausible) s->n_implausible++; else s->n_nonfinite++;")
    w(f"    if (!s->manual) return (int32_t){name}_clip(s->U[2], {fx.u_min_q}, {fx.u_max_q});")
    law("s->z", "s->eh[0]", "s->de")
    w("    z = s->z;")
    w(f"    u = {name}_output_stage(s, u_raw_acc, u_raw, &z);")
    w("    s->z = z;")
    w(f"    for (i = {LU - 1}; i > 2; --i) s->U[i] = s->U[i - 1];")
    w("    s->U[2] = (int32_t)u; s->U[1] = (int32_t)u;")
    w("    return (int32_t)u;")
    w("}")
    w(f"int32_t {name}_reject({name}_state *s) {{ return {name}_reject_as(s, 0); }}")
    w("/* ==== end of the guard/limits block ==== */")
    # step
    w(f"int32_t {name}_step({name}_state *s, int32_t r_q, int32_t y_q) {{")
    w("    int32_t e, de, z, u_raw; int64_t acc, u_raw_acc, u; int i;")
    w(f"    if (y_q < {fx.y_lo_q} || y_q > {fx.y_hi_q} || r_q < {fx.y_lo_q} || r_q > {fx.y_hi_q}) return {name}_reject_as(s, 1);  /* outside y_range */")
    w(f"    e = {name}_sat({name}_sh({name}_sat((int64_t)r_q - y_q), {f['e'] - f['y']}));")
    if n >= 2:
        w(f"    de = {name}_sat({name}_sh({name}_sat((int64_t)e - s->eh[0]), {f['de'] - f['e']}));")
    else:
        w(f"    de = {name}_sat({name}_sh({name}_sat64({name}_sh({name}_sat((int64_t)e - s->eh[0]), {f['de'] - f['e']}), s->de), -1));")
    w(f"    for (i = {n}; i > 0; --i) s->eh[i] = s->eh[i - 1];")
    w("    s->eh[0] = e;")
    w(f"    for (i = {LY - 1}; i > 1; --i) s->Y[i] = s->Y[i - 1];")
    w("    s->Y[1] = y_q;")
    w(f"    if (!{name}_gain(s)) s->n_uncontrollable++;")
    w(f"    z = {name}_sat({name}_sat64(s->z, {name}_sh(e, {f['z'] - f['e']})));")
    law("z", "e", "de")
    w(f"    u = {name}_output_stage(s, u_raw_acc, u_raw, &z);")
    w("    s->z = z; s->de = de;")
    w(f"    for (i = {LU - 1}; i > 2; --i) s->U[i] = s->U[i - 1];")
    w("    s->U[2] = (int32_t)u; s->U[1] = (int32_t)u;")
    w("    return (int32_t)u;")
    w("}")
    return {f"{name}.h": "\n".join(h), f"{name}.c": "\n".join(c) + "\n"}
