# ruff: noqa: E501  (lines of generated ST are kept whole so the template reads like the output)
"""IEC 61131-3 Structured Text FUNCTION_BLOCK (LREAL or REAL) of the SDP-PID+ per-sample law.

The block mirrors the generated C (:mod:`pidplus.codegen._c`) statement by statement: the same
history layout, the parameters at chi_(k+1) from the expression trees, the gain of the plan's kind
and the output contract of ``docs/conventions.md``.  Interface::

    VAR_INPUT  r, y : LREAL; manual : BOOL; u_manual : LREAL; bypass_rate : BOOL; reset : BOOL; END_VAR
    VAR_OUTPUT u : LREAL; status : INT; n_uncontrollable, n_nonfinite, n_limited : DINT; END_VAR

Call the instance once per sample (a cyclic task with the design's sample time).  ``manual`` is
level-triggered: while TRUE the block applies ``u_manual`` clipped to the limits (as
``SDPPIDPlus.set_manual`` every sample), moving at most du_max per sample unless
``bypass_rate``; on FALSE it returns bumplessly to automatic.  ``reset`` TRUE re-initialises at
the operating point (u0, y0); the first call initialises too.  ``status``: 0 ok, 1 rejected sample
(r or y NaN, inf or |.| >= 1e150, or a state that would overflow: the output is held in automatic,
the manual value applied in manual), 3 unusable manual value (ignored), -1 not controllable at the
start point, -2 gain not finite or above k_max at the start point.

Supported gain kinds: ``fixed``, ``affine`` (Eq. 30 fast path) and ``lq`` (Eq. 30), with the m = 1
per-sample controllability check.  The per-sample Riccati design, pole placement and the Sylvester
controllability test (m >= 2 with varying parameters) are generated for C only: the ST generator
refuses them with a message naming the C target (a PLC can call the generated C as an external
function where the vendor supports it).
"""

from __future__ import annotations

import functools
import math
import re

from pidplus.codegen._emit import ST_LREAL, emit
from pidplus.codegen._spec import SIGNAL_MAX, Spec
from pidplus.errors import ConfigError

__all__ = ["generate_st"]

SMAX = f"{SIGNAL_MAX:.1E}"  # 1.0E+150: the output contract's bound on usable signals (LREAL only)
_BIG = 1.7976931348623157e308  # "no limit" in LREAL: ST has no infinity literal; comparisons behave alike
#: the largest REAL (IEC 60559 single, FLT_MAX): "no limit" in REAL code, and the bound every REAL
#: literal must respect (a PLC compiler refuses or saturates a REAL literal beyond it)
FLT_MAX = 3.4028234663852886e38
_NUM = re.compile(r"(?<![\w.])(\d+\.\d*(?:E[+-]?\d+)?|\d+E[+-]?\d+)")


def _lit(v: float, real: str = "double") -> str:
    """Return the ST literal of ``v``: 17 significant digits (LREAL), 10 (REAL: round-trips float32)."""
    if math.isinf(v):
        v = math.copysign(_BIG if real == "double" else FLT_MAX, v)
    if math.isnan(v):
        raise ConfigError("a NaN constant cannot be written in Structured Text")
    if real == "float" and abs(v) > FLT_MAX:
        raise ConfigError(
            f"the constant {v!r} is beyond REAL's range (|v| <= 3.4e38); use --real double (LREAL)"
        )
    s = f"{float(v):.17E}" if real == "double" else f"{float(v):.9E}"
    return f"({s})" if v < 0 else s


def _arr(vals: list[float], real: str = "double") -> str:
    return "[" + ", ".join(_lit(v, real) for v in vals) + "]"


def _check_real_literals(text: str) -> None:
    """Refuse REAL code with a numeric literal beyond REAL's range (comments excluded)."""
    code = re.sub(r"\(\*.*?\*\)", "", text, flags=re.S)
    for m in _NUM.finditer(code):
        if abs(float(m.group(1))) > FLT_MAX:
            raise ConfigError(
                f"the literal {m.group(1)} is beyond REAL's range (3.4e38); use --real double (LREAL)"
            )


def generate_st(sp: Spec, real: str = "double") -> dict[str, str]:
    """``{"<name>.st": text}`` with the function block and its helper functions."""
    if sp.kind in ("riccati", "place"):
        raise ConfigError(
            f"the Structured Text target does not generate the {sp.kind!r} gain kind "
            "(per-sample Riccati / pole placement); use --target c (or fmu) for this design"
        )
    if sp.check_each and sp.m >= 2:
        raise ConfigError(
            "the Structured Text target does not generate the per-sample Sylvester controllability "
            f"test (m = {sp.m} with varying parameters); use --target c (or fmu)"
        )
    T = "LREAL" if real == "double" else "REAL"
    lit = functools.partial(_lit, real=real)
    arr = functools.partial(_arr, real=real)
    # usable: |v| < 1e150 (LREAL); every finite REAL is below 1e150, so in REAL code the test is
    # finiteness, (v - v) = 0.0 (NaN and +/-inf fail), with no out-of-range literal
    def usable(v: str) -> str:
        return f"ABS({v}) < {SMAX}" if real == "double" else f"({v} - {v}) = 0.0"

    nm = sp.name
    n, nb, N, nv = sp.n, sp.nb, sp.N, len(sp.varying)
    npar = n + nb
    LY, LU = sp.ly + 2, sp.lu + 3
    has_de = sp.form == "pid+"
    i_elag = 3 if has_de else 2
    i_u = sp.i_u
    exprs = [emit(tree, ST_LREAL()) for _, tree in sp.varying]
    vi = [idx for idx, _ in sp.varying]
    L: list[str] = []
    w = L.append

    # helper functions (Python's min/max, the grammar's NaN-propagating min/max, tanh)
    w(f"(* {nm}.st -- SDP-PID+ controller generated by pidplus.codegen (do not edit).")
    w(f"   n = {n}, nb = {nb} (m = {sp.m}), form {sp.form}, law {sp.law}, gain kind {sp.kind};")
    w(f"   states x = [{', '.join(sp.states)}]; sample time {sp.dt!r} s; type {T}. *)")
    for fname, body in (
        ("MIN2", "IF a <= b THEN {f} := a; ELSIF b < a THEN {f} := b; ELSE {f} := a + b; END_IF;"),
        ("MAX2", "IF a >= b THEN {f} := a; ELSIF b > a THEN {f} := b; ELSE {f} := a + b; END_IF;"),
    ):
        f = f"{nm}_{fname}"
        w(f"FUNCTION {f} : {T}")
        w(f"VAR_INPUT a : {T}; b : {T}; END_VAR")
        w("    " + body.format(f=f))
        w("END_FUNCTION")
        w("")
    f = f"{nm}_TANH"
    w(f"FUNCTION {f} : {T}")
    w(f"VAR_INPUT a : {T}; END_VAR")
    w(f"VAR t : {T}; END_VAR")
    w("    t := EXP(-2.0 * ABS(a));")
    w(f"    IF a < 0.0 THEN {f} := -((1.0 - t) / (1.0 + t)); ELSE {f} := (1.0 - t) / (1.0 + t); END_IF;")
    w("END_FUNCTION")
    w("")
    body_exprs = [e.replace("PP_MIN2", f"{nm}_MIN2").replace("PP_MAX2", f"{nm}_MAX2").replace("PP_TANH", f"{nm}_TANH")
                  for e in exprs]

    w(f"FUNCTION_BLOCK {nm}")
    w("VAR_INPUT")
    w(f"    r : {T};          (* setpoint r_k *)")
    w(f"    y : {T};          (* measurement y_k *)")
    w("    manual : BOOL;     (* TRUE: apply u_manual (clipped), tracked for a bumpless return *)")
    w(f"    u_manual : {T};")
    w("    bypass_rate : BOOL; (* TRUE: the manual value is applied without the rate limit *)")
    w("    reset : BOOL;      (* TRUE: restart at the operating point u0, y0 *)")
    w("END_VAR")
    w("VAR_OUTPUT")
    w(f"    u : {T};          (* actuator output u_k *)")
    w("    status : INT;")
    w("    n_uncontrollable : DINT;")
    w("    n_nonfinite : DINT;")
    w("    n_limited : DINT;")
    if sp.y_range is not None:
        w("    n_implausible : DINT;  (* readings outside y_range, rejected (status 2) *)")
    w("END_VAR")
    w("VAR")
    w(f"    u0 : {T} := {lit(sp.u0)};")
    w(f"    y0 : {T} := {lit(sp.y0)};")
    w(f"    U_MIN : {T} := {lit(sp.u_min)};")
    w(f"    U_MAX : {T} := {lit(sp.u_max)};")
    w(f"    DU_MAX : {T} := {lit(sp.du_max if sp.du_max is not None else 1.0)};")
    w(f"    RATE : BOOL := {'TRUE' if sp.du_max is not None else 'FALSE'};")
    w(f"    YH : ARRAY[0..{LY - 1}] OF {T};  (* YH[i] = y_(k+1-i) *)")
    w(f"    UH : ARRAY[0..{LU - 1}] OF {T};  (* UH[j] = u_(k+1-j), UH[1] = UH[2] = u_k *)")
    w(f"    EH : ARRAY[0..{n}] OF {T};       (* EH[i] = s_(k-i), s = e or -y *)")
    w(f"    K : ARRAY[0..{N - 1}] OF {T};")
    w(f"    X : ARRAY[0..{N - 1}] OF {T};")
    w(f"    KN : ARRAY[0..{N - 1}] OF {T};")
    w(f"    KT : ARRAY[0..{N - 1}] OF {T};")
    w(f"    XH : ARRAY[0..{N - 1}] OF {T};")
    w(f"    V : ARRAY[0..{max(nv, 1) - 1}] OF {T};")
    w(f"    TH : ARRAY[0..{npar - 1}] OF {T};")
    w(f"    TH0 : ARRAY[0..{npar - 1}] OF {T} := {arr(sp.theta0)};")
    if sp.kind == "fixed":
        w(f"    KF : ARRAY[0..{N - 1}] OF {T} := {arr(sp.k_frozen)};")
    elif sp.kind == "affine":
        w(f"    C0 : ARRAY[0..{N - 1}] OF {T} := {arr(sp.c0)};")
        w(f"    CV : ARRAY[0..{nv * N - 1}] OF {T} := {arr([v for row in sp.C for v in row])};")
    else:
        w(f"    PF : ARRAY[0..{N * N - 1}] OF {T} := {arr([v for row in sp.P for v in row])};")
        w(f"    F : ARRAY[0..{N * N - 1}] OF {T};")
        w(f"    G : ARRAY[0..{N - 1}] OF {T};")
        w(f"    W : ARRAY[0..{N - 1}] OF {T};")
    w(f"    Z, DE, E, SG, S0, DEN, ZN, U_RAW, UU, ACC, MANUAL_U, S2, KI, KP1, KD, LO, HI, Y_LAST, S_LAST : {T};")
    w(f"    KP : ARRAY[0..{n + 1}] OF {T};")
    w(f"    KPN : ARRAY[0..{n + 1}] OF {T};")
    w("    IS_MANUAL, BYPASS, REJECT, READY, OK, INIT_OK, IMPL : BOOL;")
    w("    I, J, P : INT;")
    w("END_VAR")
    w("")

    def params() -> None:
        for i, ((idx, _), ex) in enumerate(zip(sp.varying, body_exprs, strict=True)):
            w(f"    V[{i}] := {ex};  (* theta[{idx}] *)")
        w(f"    FOR I := 0 TO {npar - 1} DO TH[I] := TH0[I]; END_FOR;")
        for i, (idx, _) in enumerate(sp.varying):
            w(f"    TH[{idx}] := V[{i}];")

    def controllable(target: str) -> None:
        # GainSchedule.is_controllable: theta finite; |b| not vanished; the m = 1 test: b_nb nonzero
        w(f"    {target} := TRUE;")
        w(f"    FOR I := 0 TO {npar - 1} DO IF NOT ((TH[I] - TH[I]) = 0.0) THEN {target} := FALSE; END_IF; END_FOR;")
        if not sp.check_each:
            return
        if sp.b_ref is not None:
            w(f"    ACC := 0.0; FOR I := {n} TO {npar - 1} DO IF ABS(TH[I]) > ACC THEN ACC := ABS(TH[I]); END_IF; END_FOR;")
            w(f"    IF NOT (ACC > {lit(sp.ctrl_tol * sp.b_ref)}) THEN {target} := FALSE; END_IF;")
        w(f"    IF TH[{npar - 1}] = 0.0 THEN {target} := FALSE; END_IF;")

    def admissible(src: str, target: str) -> None:
        # Python's max(map(abs, k)) <= k_max: a NaN first gain fails, later ones compare with >
        w(f"    ACC := ABS({src}[0]); FOR I := 1 TO {N - 1} DO IF ABS({src}[I]) > ACC THEN ACC := ABS({src}[I]); END_IF; END_FOR;")
        w(f"    IF NOT (ACC <= {lit(sp.k_max)}) THEN {target} := FALSE; END_IF;")

    def gain_into(dst: str) -> None:
        if sp.kind == "fixed":
            w(f"    FOR I := 0 TO {N - 1} DO {dst}[I] := KF[I]; END_FOR;")
        elif sp.kind == "affine":
            w(f"    FOR I := 0 TO {N - 1} DO {dst}[I] := C0[I]; END_FOR;")
            w(f"    FOR P := 0 TO {nv - 1} DO FOR I := 0 TO {N - 1} DO {dst}[I] := {dst}[I] + V[P] * CV[P * {N} + I]; END_FOR; END_FOR;")
        else:
            assert sp.F0 is not None and sp.Fp is not None and sp.g0 is not None and sp.gp is not None
            for i in range(N):
                for j in range(N):
                    terms = [(vi[q], sp.Fp[q][i][j]) for q in range(nv) if sp.Fp[q][i][j] != 0.0]
                    rhs = lit(sp.F0[i][j])
                    if terms:
                        rhs += " + (" + " + ".join(f"TH[{p}] * {lit(v)}" for p, v in terms) + ")"
                    w(f"    F[{i * N + j}] := {rhs};")
            for i in range(N):
                terms = [(vi[q], sp.gp[q][i]) for q in range(nv) if sp.gp[q][i] != 0.0]
                rhs = lit(sp.g0[i])
                if terms:
                    rhs += " + (" + " + ".join(f"TH[{p}] * {lit(v)}" for p, v in terms) + ")"
                w(f"    G[{i}] := {rhs};")
            w("    (* Eq. (30): k = (g'Pg + R)^-1 g'P F *)")
            w(f"    FOR I := 0 TO {N - 1} DO W[I] := 0.0; FOR J := 0 TO {N - 1} DO W[I] := W[I] + PF[I * {N} + J] * G[J]; END_FOR; END_FOR;")
            w(f"    ACC := 0.0; FOR I := 0 TO {N - 1} DO ACC := ACC + G[I] * W[I]; END_FOR;")
            w(f"    ACC := ACC + {lit(sp.R)};")
            w(f"    FOR J := 0 TO {N - 1} DO {dst}[J] := 0.0; FOR I := 0 TO {N - 1} DO {dst}[J] := {dst}[J] + W[I] * F[I * {N} + J]; END_FOR; {dst}[J] := {dst}[J] / ACC; END_FOR;")

    def indent(start: int) -> None:
        L[start:] = [("    " + ln) if ln else ln for ln in L[start:]]

    def clip(dst: str, lo: str, hi: str) -> None:  # clip(v, lo, hi) of the output contract
        w(f"IF {dst} < {lo} THEN {dst} := {lo}; ELSIF {dst} > {hi} THEN {dst} := {hi}; END_IF;")

    def manual_value() -> None:
        w("UU := MANUAL_U;")
        w("IF RATE AND NOT BYPASS THEN")
        w("    LO := UH[2] - DU_MAX; HI := UH[2] + DU_MAX;")
        w("    " + "IF UU < LO THEN UU := LO; ELSIF UU > HI THEN UU := HI; END_IF;")
        w("END_IF;")
        clip("UU", "U_MIN", "U_MAX")

    # ------------------------------------------------------------------ reset
    w("(* ---- reset: the operating point (u0, y0), zero error, bumpless start ---- *)")
    w("IF reset OR NOT READY THEN")
    w("    YH[0] := 0.0;")
    w(f"    FOR I := 1 TO {LY - 1} DO YH[I] := y0; END_FOR;")
    w("    UH[0] := 0.0;")
    w(f"    FOR I := 1 TO {LU - 1} DO UH[I] := u0; END_FOR;")
    w(f"    S0 := {'-y0' if sp.feedback else '0.0'};  (* the error-like states at the start *)")
    w(f"    FOR I := 0 TO {n} DO EH[I] := S0; END_FOR;")
    w("    DE := 0.0; IS_MANUAL := FALSE; BYPASS := FALSE; MANUAL_U := u0;")
    w("    n_uncontrollable := 0; n_nonfinite := 0; n_limited := 0; status := 0;" + (" n_implausible := 0;" if sp.y_range is not None else ""))
    params()
    controllable("INIT_OK")
    w("    IF NOT INIT_OK THEN status := -1; END_IF;")
    gain_into("K")
    w(f"    FOR I := 0 TO {N - 1} DO IF NOT ((K[I] - K[I]) = 0.0) THEN status := -2; END_IF; END_FOR;")
    admissible("K", "INIT_OK")
    w("    IF NOT INIT_OK AND status = 0 THEN status := -2; END_IF;")
    w(f"    ACC := 0.0; FOR I := {i_u} TO {N - 1} DO ACC := ACC + K[I]; END_FOR;")
    w("    ACC := ACC * u0;")
    if sp.feedback:
        w(f"    S2 := 0.0; FOR I := {i_elag} TO {i_u - 1} DO S2 := S2 + K[I]; END_FOR;")
        w("    IF S0 <> 0.0 THEN ACC := ACC + S0 * (K[1] + S2); END_IF;")
    w("    IF K[0] <> 0.0 THEN Z := -(u0 + ACC) / K[0]; ELSE Z := 0.0; END_IF;")
    w(f"    FOR I := 0 TO {N - 1} DO X[I] := S0; END_FOR;")
    w("    X[0] := Z;")
    if has_de:
        w("    X[2] := 0.0;")
    w(f"    FOR I := {i_u} TO {N - 1} DO X[I] := u0; END_FOR;")
    w("    u := u0;")
    w("    READY := TRUE;")
    w("END_IF;")
    w("IF status < 0 THEN")
    w("    RETURN;  (* not started: fix the design / operating point *)")
    w("END_IF;")
    w("")
    # ================================================== GUARD / MANUAL / LIMITS block
    w("(* ==================================================================================")
    w("   GUARD AND MANUAL -- output-contract logic, part 1 (docs/conventions.md, \"Output")
    w("   contract\"; mirror of SDPPIDPlus.set_manual/set_auto and of the measure phase):")
    w("   a manual value must be usable (|u| < SIGNAL_MAX = 1e150, NaN fails) and is clipped into")
    w("   the limits; the sample is rejected when r or y is NaN, inf or |.| >= 1e150.")
    w("   ================================================================================== *)")
    w("IF manual THEN")
    w(f"    IF {usable('u_manual')} THEN")
    w("        MANUAL_U := u_manual;")
    w("    " * 2 + "IF MANUAL_U < U_MIN THEN MANUAL_U := U_MIN; ELSIF MANUAL_U > U_MAX THEN MANUAL_U := U_MAX; END_IF;")
    w("        IS_MANUAL := TRUE; BYPASS := bypass_rate;")
    w("        status := 0;")
    w("    ELSE")
    w("        status := 3;  (* an unusable manual value is refused *)")
    w("    END_IF;")
    w("ELSE")
    w("    IS_MANUAL := FALSE; BYPASS := FALSE; status := 0;")
    w("END_IF;")
    w(f"REJECT := NOT ({usable('y')} AND {usable('r')});")
    if sp.y_range is not None:  # then the accepted range (SDPPIDPlus y_range): implausible
        w(f"IMPL := NOT REJECT AND NOT ({lit(sp.y_range[0])} <= y AND y <= {lit(sp.y_range[1])});")
        w("REJECT := REJECT OR IMPL;")
    w("(* ============================ end of part 1 ======================================== *)")
    w("")
    w("IF NOT REJECT THEN")
    start = len(L)
    w("E := r - y;")
    w(f"SG := {'-y' if sp.feedback else 'E'};  (* the error-like signal s *)")
    if n >= 2:
        w("DEN := SG - EH[0];                         (* Eq. (11) *)")
    else:
        w("DEN := 0.5 * (SG - EH[0] + DE);            (* Eq. (20) *)")
    w(f"Y_LAST := YH[{LY - 1}]; S_LAST := EH[{n}];  (* to undo the pushes of a rejected sample *)")
    w(f"FOR I := {n} TO 1 BY -1 DO EH[I] := EH[I - 1]; END_FOR;")
    w("EH[0] := SG;")
    w(f"FOR I := {LY - 1} TO 2 BY -1 DO YH[I] := YH[I - 1]; END_FOR;")
    w("YH[1] := y;")
    w("(* gain at chi_(k+1) into KN; the last valid gain is held when it cannot be used *)")
    w(f"FOR I := 0 TO {N - 1} DO KN[I] := K[I]; END_FOR;")
    if sp.kind != "fixed":
        w("OK := TRUE;")
        params()
        if sp.aff1 is not None:
            assert sp.interval is not None and sp.c0 is not None and sp.C is not None
            w(f"IF {lit(sp.interval[0])} <= V[0] AND V[0] <= {lit(sp.interval[1])} THEN  (* finite, |k_i| <= k_max *)")
            for j in sp.aff1:
                w(f"    KN[{j}] := {lit(sp.c0[j])} + V[0] * {lit(sp.C[0][j])};")
            w("ELSE")
            w("    OK := FALSE;")
            w("END_IF;")
        else:
            w(f"FOR P := 0 TO {max(nv, 1) - 1} DO IF NOT ((V[P] - V[P]) = 0.0) THEN OK := FALSE; END_IF; END_FOR;")
            if sp.kind != "affine":
                w("IF OK THEN")
                controllable("OK")
                w("END_IF;")
            w("IF OK THEN")
            gain_into("KT")
            admissible("KT", "OK")
            w("END_IF;")
            if sp.kind == "affine" and sp.check_each:
                w("IF OK THEN")
                controllable("OK")
                w("END_IF;")
            w(f"IF OK THEN FOR I := 0 TO {N - 1} DO KN[I] := KT[I]; END_FOR; END_IF;")
        w("IF NOT OK THEN n_uncontrollable := n_uncontrollable + 1; END_IF;")
    w("ZN := Z + E;  (* the integral of r - y in every structure *)")
    for i, src in sp.state_terms("ZN", "SG", "DEN", lambda j: f"EH[{j}]", lambda j: f"UH[{j}]"):
        w(f"X[{i}] := {src};")
    if sp.law == "state":
        w(f"ACC := -(KN[0] * X[0]); FOR I := 1 TO {N - 1} DO ACC := ACC - KN[I] * X[I]; END_FOR;")
        w("U_RAW := ACC;                              (* Eq. (24) *)")
    else:
        w("(* incremental law, Eq. (36) with the coefficients of Eq. (34) *)")
        w("KI := -KN[0]; KP1 := -KN[1];")
        w(f"KD := {'-KN[2]' if has_de else '0.0'};")
        w(f"FOR I := 0 TO {n + 1} DO KPN[I] := 0.0; END_FOR;")
        for r_ in range(2, n):
            w(f"KPN[{r_}] := -KN[{i_elag + r_ - 2}];")
        w("KP[0] := KP1 + KI + KD;")
        w("KP[1] := -(KP1 + 2.0 * KD);")
        if n >= 2:
            w("KP[2] := KD + KPN[2];")
            for i in range(4, n + 2):
                w(f"KP[{i - 1}] := -KPN[{i - 2}] + KPN[{i - 1}];")
        w(f"ACC := 0.0; FOR I := 0 TO {n} DO ACC := ACC + KP[I] * EH[I]; END_FOR;")
        w("U_RAW := UH[2] + ACC;")
        if nb > 1:
            w(f"S2 := 0.0; FOR J := 1 TO {nb - 1} DO S2 := S2 + KN[{i_u - 1} + J] * (UH[J + 1] - UH[J + 2]); END_FOR;")
            w("U_RAW := U_RAW - S2;")
    w("")
    w("(* ==================================================================================")
    w("   LIMITS -- output-contract logic, part 2 (steps 6-8 of the contract): auto: rate limit")
    w("   around UH[2] (if DU_MAX), then the actuator limits; manual: the same on the manual value")
    w("   (no rate limit after bypass_rate); u <> u_raw: z back-calculated by a division;")
    w("   then the commit check: z + u_raw must be finite, else the pushes are undone and the")
    w("   sample is rejected (part 3).")
    w("   ================================================================================== *)")
    w("IF IS_MANUAL THEN")
    start2 = len(L)
    manual_value()
    indent(start2)
    w("ELSIF NOT RATE AND U_MIN <= U_RAW AND U_RAW <= U_MAX THEN")
    w("    UU := U_RAW;")
    w("ELSE")
    w("    UU := U_RAW;")
    w("    IF RATE THEN")
    w("        LO := UH[2] - DU_MAX; HI := UH[2] + DU_MAX;")
    w("        IF UU < LO THEN UU := LO; ELSIF UU > HI THEN UU := HI; END_IF;")
    w("    END_IF;")
    w("    IF UU < U_MIN THEN UU := U_MIN; ELSIF UU > U_MAX THEN UU := U_MAX; END_IF;")
    w("END_IF;")
    w("IF UU <> U_RAW THEN")
    w("    IF NOT IS_MANUAL THEN n_limited := n_limited + 1; END_IF;")
    w("    IF KN[0] <> 0.0 THEN ZN := ZN + (U_RAW - UU) / KN[0]; END_IF;")
    w("END_IF;")
    w("ACC := ZN + U_RAW;")
    w("IF NOT ((ACC - ACC) = 0.0) THEN  (* check before commit: undo the pushes, reject *)")
    w(f"    FOR I := 0 TO {n - 1} DO EH[I] := EH[I + 1]; END_FOR;")
    w(f"    EH[{n}] := S_LAST;")
    w(f"    FOR I := 1 TO {LY - 2} DO YH[I] := YH[I + 1]; END_FOR;")
    w(f"    YH[{LY - 1}] := Y_LAST;")
    w("    IF NOT IS_MANUAL AND UU <> U_RAW THEN n_limited := n_limited - 1; END_IF;")
    w("    REJECT := TRUE;")
    w("ELSE  (* commit *)")
    w("    X[0] := ZN;")
    w(f"    FOR I := 0 TO {N - 1} DO K[I] := KN[I]; END_FOR;")
    w("    Z := ZN; DE := DEN;")
    w(f"    FOR I := {LU - 1} TO 3 BY -1 DO UH[I] := UH[I - 1]; END_FOR;")
    w("    UH[1] := UU; UH[2] := UU;")
    w("    u := UU;")
    w("END_IF;")
    indent(start)
    w("END_IF;")
    w("(* ==================================================================================")
    w("   REJECTED SAMPLE -- output-contract logic, part 3: auto holds clip(UH[2], U_MIN, U_MAX)")
    w("   (the limits are constants here: UH[2] itself); manual applies the manual value on the")
    w("   held error states, z back-calculated so that -k x = u (bumpless return to auto).")
    w("   ================================================================================== *)")
    w("IF REJECT THEN")
    start = len(L)
    if sp.y_range is not None:
        w("IF IMPL THEN n_implausible := n_implausible + 1; status := 2; ELSE n_nonfinite := n_nonfinite + 1; status := 1; END_IF;")
    else:
        w("n_nonfinite := n_nonfinite + 1;")
        w("status := 1;")
    w("IF NOT IS_MANUAL THEN")
    w("    UU := UH[2];")
    w("    IF UU < U_MIN THEN UU := U_MIN; ELSIF UU > U_MAX THEN UU := U_MAX; END_IF;")
    w("    IF UU <> UH[2] THEN")
    w("        IF K[0] <> 0.0 THEN Z := Z + (UH[2] - UU) / K[0]; END_IF;")
    w("        UH[1] := UU; UH[2] := UU;")
    w("    END_IF;")
    w("ELSE")
    start2 = len(L)
    manual_value()
    for i, src in sp.state_terms("Z", "EH[0]", "DE", lambda j: f"EH[{j}]", lambda j: f"UH[{j}]"):
        w(f"XH[{i}] := {src};")
    w(f"ACC := -(K[0] * XH[0]); FOR I := 1 TO {N - 1} DO ACC := ACC - K[I] * XH[I]; END_FOR;")
    w("IF K[0] <> 0.0 THEN ZN := Z + (ACC - UU) / K[0]; ELSE ZN := Z; END_IF;")
    w("IF (ZN - ZN) = 0.0 THEN")
    w("    Z := ZN; XH[0] := ZN;")
    w(f"    FOR I := 0 TO {N - 1} DO X[I] := XH[I]; END_FOR;")
    w("END_IF;")
    w(f"FOR I := {LU - 1} TO 3 BY -1 DO UH[I] := UH[I - 1]; END_FOR;")
    w("UH[1] := UU; UH[2] := UU;")
    indent(start2)
    w("END_IF;")
    w("u := UU;")
    indent(start)
    w("END_IF;")
    w("(* ============================ end of the output-contract logic ===================== *)")
    w("END_FUNCTION_BLOCK")
    text = "\n".join(L) + "\n"
    if real == "float":
        text = text.replace("LREAL", "REAL")
        _check_real_literals(text)
    return {f"{nm}.st": text}
