# ruff: noqa: E501  (lines of generated Verilog are kept whole so the template reads like the output)
"""Verilog (synthesisable, ``verilator --lint-only -Wall`` clean) of the fixed-point SDP-PID+ datapath.

Bit-true to :class:`pidplus.codegen._fixed.FixedController` (the tests simulate it with Icarus
Verilog, RTL and the yosys gate-level netlist).

A micro-programmed datapath: a ROM of micro-ops (generated from the controller: the parameter
polynomial, the gains k = c0 + v c1 of Eq. 30, the integral, the products of u = -k x, the limits
and the back-calculation) drives three shared units, so the longest combinational path is one
64-bit carry chain plus a register-file read, whatever the controller:

* a saturating shift-accumulate unit ``T <- add64(clear ? 0 : T, +/-sh(+/-X, s))`` in six
  register stages (select/negate, barrel shift, saturation or round half up, negate, 65-bit add,
  saturation) -- FixedController's ``_sat64(a + _shift(x, s))``;
* one sequential multiplier (shift-add on magnitudes, 32 steps) for every product;
* the sequential restoring divider (64 quotient bits) of the back-calculation
  z += (u_raw - u)/k_z, run only when the output was limited or manual.

``start`` latches ``r_q``, ``y_q`` (and the manual request); ``done`` pulses with ``u_q``.
``rst`` loads the operating point and runs the gains and the bumpless integral state once
(``ready`` rises at the end).  ``manual`` is a level input: while high, ``manual_u`` (clipped to the
limits) is applied and tracked, moving at most du_max per sample unless ``bypass_rate`` is high;
on low the law resumes bumplessly.  ``bad`` marks the sample's reading as unusable (the output
contract's NaN/inf/|y| >= 1e150 test is done where the float arrives, before quantisation), and a
reading or setpoint outside the accepted range ``y_range`` is rejected the same way: in automatic
mode the last output is returned and no state changes; in manual mode the manual value is applied
on the held error states (no gain update) and the integral back-calculated --
``FixedController.reject_q``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from pidplus.codegen._fixed import FixedController

__all__ = ["generate_verilog", "generate_testbench", "cycles_per_sample"]

DIV_CYCLES = 64


def _c(v: int) -> str:
    return f"64'sd{v}" if v >= 0 else f"-64'sd{-v}"


def _c32(v: int) -> str:
    return f"32'sd{v}" if v >= 0 else f"-32'sd{-v}"


# ---- the micro-program ----------------------------------------------------------------------
# op codes of the sequencer (4 bits)
OP_ACC, OP_SAT, OP_MUL, OP_CMP, OP_NEGT, OP_DIV, OP_LIM, OP_PUSH, OP_SETK, OP_BR, OP_COMMIT, OP_ZSET = range(12)
#: cycles of each op (the sequencer's phases); DIV: load, 64 quotient bits, sign
CYCLES = {OP_ACC: 6, OP_SAT: 2, OP_MUL: 34, OP_CMP: 1, OP_NEGT: 1, OP_DIV: 2 + DIV_CYCLES, OP_LIM: 1,
          OP_PUSH: 1, OP_SETK: 1, OP_BR: 1, OP_COMMIT: 1, OP_ZSET: 1}
# sources of OP_ACC (3 bits)
SRC_RF, SRC_IMM, SRC_P, SRC_T, SRC_UACC, SRC_Q = range(6)
# shift modes of OP_ACC (3 bits): none, left by amt (saturating), right by amt + 1 (round half up),
# right by >= 63 (floor: -1 or 0), left by >= 63 (saturation unless 0)
SH_NONE, SH_LEFT, SH_RIGHT, SH_RFLOOR, SH_LSAT = range(5)
# branch conditions of OP_BR
BR_ALWAYS, BR_INIT, BR_LIMITED, BR_K0ZERO, BR_DONE_INIT = range(5)


@dataclass
class _Uop:
    op: int
    ra: int = 0
    rd: int = 0
    src: int = SRC_RF
    imm: int = 0
    s: int = 0
    clear: bool = False
    pre: bool = False
    post: bool = False
    cond: int = 0
    target: str = ""   # label of a branch
    label: str = ""


def _shift_fields(s: int) -> tuple[int, int]:
    """(mode, amount) of x * 2^s as the datapath computes it (FixedController's _shift)."""
    if s == 0:
        return SH_NONE, 0
    if s > 0:
        return (SH_LEFT, s) if s < 63 else (SH_LSAT, 0)
    return (SH_RIGHT, -s - 1) if -s < 63 else (SH_RFLOOR, 0)


class _Prog:
    """The controller as a list of micro-ops over a register file of W-bit values."""

    def __init__(self, fx: FixedController) -> None:
        sp = fx.sp
        self.fx = fx
        self.reg: dict[str, int] = {}
        LY, LU = sp.ly + 2, sp.lu + 3
        nops = len(fx.ops) if sp.kind == "affine" else 0
        for base, count in (("Y", LY), ("U", LU), ("EH", sp.n + 1), ("K", sp.N), ("R", max(nops, 1))):
            for i in range(count):
                self.reg[f"{base}{i}"] = len(self.reg)
        for nm in ("Z", "DE", "E", "DEN", "ZN", "URAW", "UU", "MQ", "TMP", "QS", "RQ", "YQ"):
            self.reg[nm] = len(self.reg)
        self.code: list[_Uop] = []

    def emit(self, u: _Uop) -> None:
        self.code.append(u)

    def acc(self, src: int, s: int = 0, *, ra: str = "", imm: int = 0, clear: bool = False,
            pre: bool = False, post: bool = False, label: str = "") -> None:
        """T <- add64(clear ? 0 : T, ±sh(±X, s)): FixedController's _sat64(a + _shift(x, s))."""
        self.emit(_Uop(OP_ACC, ra=self.reg[ra] if ra else 0, src=src, imm=imm, s=s, clear=clear,
                       pre=pre, post=post, label=label))

    def sat(self, rd: str, *, cond: int = 0) -> None:
        """rf[rd] <- satw(T) (cond 1: only when the gain is admissible)."""
        self.emit(_Uop(OP_SAT, rd=self.reg[rd], cond=cond))

    def mul(self, ra: str, rb: str = "", imm: int | None = None) -> None:
        """P <- rf[ra] * (rf[rb] or imm), exact (|.| < 2^62)."""
        self.emit(_Uop(OP_MUL, ra=self.reg[ra], rd=self.reg[rb] if rb else 0, src=SRC_IMM if imm is not None else SRC_RF,
                       imm=0 if imm is None else imm))

    def br(self, cond: int, target: str) -> None:
        self.emit(_Uop(OP_BR, cond=cond, target=target))

    def resolve(self) -> dict[str, int]:
        return {u.label: i for i, u in enumerate(self.code) if u.label}


def _program(fx: FixedController) -> _Prog:
    """Build the micro-program: gains (shared by reset and step), the law, limits, back-calculation."""
    sp, f = fx.sp, fx.f
    P = _Prog(fx)
    facc = fx.facc
    # -- the step (entry "STEP"): e, de and the pushes, then falls through into the gains --
    P.acc(SRC_RF, 0, ra="RQ", clear=True, label="STEP")
    P.acc(SRC_RF, 0, ra="YQ", post=True)
    P.sat("TMP")                                   # sat(r - y)
    P.acc(SRC_RF, f["e"] - f["y"], ra="TMP", clear=True)
    P.sat("E")                                     # e = sat(sh(sat(r - y), f_e - f_y))
    P.acc(SRC_RF, 0, ra="E", clear=True)
    P.acc(SRC_RF, 0, ra="EH0", post=True)
    P.sat("TMP")                                   # sat(e - e_(k-1))
    P.acc(SRC_RF, f["de"] - f["e"], ra="TMP", clear=True)
    if sp.n == 1:                                  # Eq. (20): (sh(.) + de) / 2, round half up
        P.acc(SRC_RF, 0, ra="DE")
        P.acc(SRC_T, -1, clear=True)
    P.sat("DEN")
    P.emit(_Uop(OP_PUSH))                          # e and y into their histories
    # -- gains at chi_(k+1) (entry "GAIN"; the reset runs it too) --
    first = True
    if sp.kind == "affine":
        for op in fx.ops:
            d = f"R{op.dst}"
            lab = "GAIN" if first else ""
            first = False
            if op.kind == "const":
                P.acc(SRC_IMM, 0, imm=op.val, clear=True, label=lab)
            elif op.kind in ("y", "u"):
                P.acc(SRC_RF, op.sa, ra=f"{op.kind.upper()}{op.val}", clear=True, label=lab)
            elif op.kind == "neg":
                P.acc(SRC_RF, op.sa, ra=f"R{op.a}", clear=True, pre=True, label=lab)
            elif op.kind == "mul":
                P.code.append(_Uop(OP_MUL, ra=P.reg[f"R{op.a}"], rd=P.reg[f"R{op.b}"], label=lab))
                P.acc(SRC_P, op.sa, clear=True)
            else:
                P.acc(SRC_RF, op.sa, ra=f"R{op.a}", clear=True, label=lab)
                P.acc(SRC_RF, op.sb, ra=f"R{op.b}", post=op.kind == "sub")
            P.sat(d)
        v = f"R{len(fx.ops) - 1}"
        lo = max(fx.v_lo, fx.lo)
        hi = min(fx.v_hi, fx.hi)
        P.emit(_Uop(OP_CMP, ra=P.reg[v], imm=((lo & 0xFFFFFFFF) << 32) | (hi & 0xFFFFFFFF)))
        for i in range(sp.N):
            P.mul(v, imm=fx.c1[i])
            P.acc(SRC_IMM, 0, imm=fx.c0[i], clear=True)
            P.acc(SRC_P, fx.fk[i] - fx.fv - fx.fc1[i])
            P.sat(f"K{i}", cond=1)
    else:
        for i in range(sp.N):
            P.emit(_Uop(OP_SETK, rd=P.reg[f"K{i}"], imm=fx.kq[i], label="GAIN" if i == 0 else ""))
    P.br(BR_INIT, "INITZ")
    # -- the integral and the law (entry "LAWZ": the step; "LAW": a rejected manual sample) --
    P.acc(SRC_RF, 0, ra="Z", clear=True, label="LAWZ")
    P.acc(SRC_RF, f["z"] - f["e"], ra="E")
    P.sat("ZN")
    xs = [("ZN", f["z"]), ("E", f["e"])]
    if sp.form == "pid+":
        xs.append(("DEN", f["de"]))
    xs += [(f"EH{i}", f["e"]) for i in range(2, sp.n)]
    xs += [(f"U{j}", f["u"]) for j in range(2, sp.nb + 1)]
    for i, (xe, fxx) in enumerate(xs):
        P.code.append(_Uop(OP_MUL, ra=P.reg[f"K{i}"], rd=P.reg[xe], label="LAW" if i == 0 else ""))
        P.acc(SRC_P, facc - fx.fk[i] - fxx, clear=i == 0)
    P.emit(_Uop(OP_NEGT))  # UACC <- -T: u_raw_acc
    P.acc(SRC_UACC, f["u"] - facc, clear=True)
    P.sat("URAW")
    for k in range(3):  # uu <- manual or u_raw; rate limit; actuator limits
        P.emit(_Uop(OP_LIM, cond=k))
    P.br(BR_LIMITED, "BC")
    P.emit(_Uop(OP_COMMIT))
    # -- back-calculation z += (u_raw_acc - u) / k_z --
    P.acc(SRC_UACC, 0, clear=True, label="BC")
    P.acc(SRC_RF, facc - f["u"], ra="UU", post=True)
    P.acc(SRC_T, f["z"] + fx.fk[0] - facc, clear=True, label="DIVIN")
    P.emit(_Uop(OP_DIV))
    P.acc(SRC_Q, 0, clear=True)
    P.sat("QS")
    P.br(BR_DONE_INIT, "ZINIT")
    P.acc(SRC_RF, 0, ra="ZN", clear=True)
    P.acc(SRC_RF, 0, ra="QS")
    P.sat("ZN")
    P.emit(_Uop(OP_COMMIT))
    P.emit(_Uop(OP_ZSET, label="ZINIT"))  # z <- qs, ready
    # -- reset: the bumpless integral state --
    u0 = fx.q(sp.u0, f["u"])
    P.acc(SRC_IMM, facc - f["u"], imm=u0, clear=True, label="INITZ")
    for i in range(sp.i_u, sp.N):
        P.mul(f"K{i}", imm=u0)
        P.acc(SRC_P, facc - fx.fk[i] - f["u"])
    P.br(BR_K0ZERO, "ZINIT0")
    P.acc(SRC_T, 0, clear=True, pre=True)  # num = -acc
    P.br(BR_ALWAYS, "DIVIN")
    P.emit(_Uop(OP_ZSET, cond=1, label="ZINIT0"))  # k_z = 0: z <- 0
    return P


def generate_verilog(fx: FixedController, name: str) -> str:
    """Generate the Verilog module ``name`` for the fixed-point controller ``fx`` (see the module docstring)."""
    sp, f = fx.sp, fx.f
    if sp.kind not in ("affine", "fixed"):  # FixedController already refuses the others
        raise ValueError(sp.kind)
    P = _program(fx)
    labels = P.resolve()
    R = P.reg
    LY, LU = sp.ly + 2, sp.lu + 3
    NR = len(R)
    PCW = max(4, len(P.code).bit_length())
    RW = max(1, (NR - 1).bit_length())
    L: list[str] = []
    w = L.append
    umin, umax = fx.u_min_q, fx.u_max_q
    w(f"// {name}.v -- fixed-point SDP-PID+ datapath (W = {fx.W}) generated by pidplus.codegen.")
    w(f"// Formats (fractional bits): y, r {f['y']}; u {f['u']}; e {f['e']}; de {f['de']}; z {f['z']}; k {fx.fk}.")
    w("// Bit-true to pidplus.codegen._fixed.FixedController (the tests simulate it with Icarus Verilog).")
    w(f"// A micro-programmed datapath ({len(P.code)} micro-ops): one shared sequential multiplier, one")
    w("// saturating shift-accumulate unit in six register stages, a sequential divider; every register")
    w("// is written with non-blocking assignments in one clocked process (verilator -Wall clean).")
    w(f"module {name} (")
    w("    input wire clk, input wire rst, input wire start,")
    w("    input wire signed [31:0] r_q, input wire signed [31:0] y_q,")
    w("    input wire manual, input wire signed [31:0] manual_u, input wire bypass_rate, input wire bad,")
    w("    output reg signed [31:0] u_q, output reg done, output reg ready")
    w(");")
    w(f"    localparam signed [63:0] HI = {_c(fx.hi)};")
    w(f"    localparam signed [63:0] LO = {_c(fx.lo)};")
    w("    localparam signed [63:0] M64 = 64'sh7FFFFFFFFFFFFFFF;")
    w("    localparam signed [63:0] MIN64 = 64'sh8000000000000000;")
    w("    localparam signed [64:0] M65 = 65'sh07FFFFFFFFFFFFFFF;")
    w(f"    localparam signed [63:0] UMIN = {_c(umin)};")
    w(f"    localparam signed [63:0] UMAX = {_c(umax)};")
    if fx.du_q is not None:
        w(f"    localparam signed [63:0] DU = {_c(fx.du_q)};")
    w(f"    localparam signed [31:0] UMIN32 = {_c32(umin)};")
    w(f"    localparam signed [31:0] UMAX32 = {_c32(umax)};")
    w(f"    localparam signed [31:0] YLO = {_c32(fx.y_lo_q)};")
    w(f"    localparam signed [31:0] YHI = {_c32(fx.y_hi_q)};")
    w(f"    localparam signed [31:0] Y0Q = {_c32(fx.q(sp.y0, f['y']))};")
    w(f"    localparam signed [31:0] U0Q = {_c32(fx.q(sp.u0, f['u']))};")
    w(f"    localparam [{PCW - 1}:0] PC1 = {PCW}'d1;")
    w(f"    localparam [{PCW - 1}:0] PC_GAIN = {PCW}'d{labels['GAIN']};")
    w(f"    localparam [{PCW - 1}:0] PC_LAW = {PCW}'d{labels['LAW']};")
    w(f"    localparam [{PCW - 1}:0] PC_STEP = {PCW}'d{labels['STEP']};")
    w("    // register file (W-bit values in 32-bit words); index map:")
    w("    //   " + ", ".join(f"{k}={v}" for k, v in R.items()))
    w(f"    reg signed [31:0] rf [0:{NR - 1}];")
    w("    reg signed [63:0] T, P, UACC, Q, XS, SH1, SHV, SN, UL;")
    w("    reg signed [64:0] SUM;")
    w("    reg [63:0] ma, acm, dn, dq; reg [31:0] mb, dd, drem; reg mneg, dneg;")
    w("    reg [6:0] cnt; reg [2:0] ph; reg busy, init, kok, is_manual, satlo, sathi;")
    if fx.du_q is not None:
        w("    reg is_bypass;")
    else:  # no rate limit: bypass_rate has no effect (the port stays for one interface); verilator's idiom
        w("    wire unused_bypass_rate = bypass_rate;")
    w(f"    reg [{PCW - 1}:0] pc;")
    w("    integer i;")
    w("    // accepted reading/setpoint range (y_range) in the y format: outside it the sample is rejected")
    w("    wire rej = bad || (y_q < YLO) || (y_q > YHI) || (r_q < YLO) || (r_q > YHI);")
    w("")
    # ROM
    w("    // ---- micro-program ROM: pc -> fields ----")
    w(f"    reg [3:0] op; reg [2:0] src, shm, cond; reg [5:0] amt; reg [{RW - 1}:0] ra, rd; reg signed [63:0] imm;")
    w(f"    reg clr, pre, post; reg [{PCW - 1}:0] tgt;")
    w("    always @* begin")
    w(f"        op = 4'd{OP_COMMIT}; src = 3'd0; shm = 3'd0; amt = 6'd0; ra = {RW}'d0; rd = {RW}'d0; imm = 64'sd0;")
    w(f"        clr = 1'b0; pre = 1'b0; post = 1'b0; cond = 3'd0; tgt = {PCW}'d0;")
    w("        case (pc)")
    for i, u in enumerate(P.code):
        mode, amt = _shift_fields(u.s) if u.op == OP_ACC else (0, 0)
        parts = [f"op = 4'd{u.op};"]
        if u.op == OP_ACC:
            parts += [f"src = 3'd{u.src};", f"shm = 3'd{mode};", f"amt = 6'd{amt};"]
            if u.src == SRC_RF:
                parts.append(f"ra = {RW}'d{u.ra};")
            if u.src == SRC_IMM:
                parts.append(f"imm = {_c(u.imm)};")
            parts += [f"clr = 1'b{int(u.clear)};", f"pre = 1'b{int(u.pre)};", f"post = 1'b{int(u.post)};"]
        elif u.op in (OP_SAT,):
            parts += [f"rd = {RW}'d{u.rd};", f"cond = 3'd{u.cond};"]
        elif u.op == OP_SETK:
            parts += [f"rd = {RW}'d{u.rd};", f"imm = {_c(u.imm)};"]
        elif u.op == OP_MUL:
            parts += [f"ra = {RW}'d{u.ra};", f"rd = {RW}'d{u.rd};", f"src = 3'd{u.src};"]
            if u.src == SRC_IMM:
                parts.append(f"imm = {_c(u.imm)};")
        elif u.op == OP_CMP:
            parts += [f"ra = {RW}'d{u.ra};", f"imm = 64'h{u.imm:016X};"]
        elif u.op in (OP_LIM, OP_ZSET):
            parts.append(f"cond = 3'd{u.cond};")
        elif u.op == OP_BR:
            parts += [f"cond = 3'd{u.cond};", f"tgt = {PCW}'d{labels[u.target]};"]
        w(f"            {PCW}'d{i}: begin {' '.join(parts)} end  // {u.label}")
    w("            default: ;")
    w("        endcase")
    w("    end")
    w("")
    # combinational helpers
    w("    // ---- the shared units' combinational parts ----")
    w("    function signed [31:0] satw(input signed [63:0] x);")
    w("        satw = (x > HI) ? HI[31:0] : ((x < LO) ? LO[31:0] : x[31:0]);")
    w("    endfunction")
    w("    function signed [63:0] sx(input signed [31:0] v);  // sign extension")
    w("        sx = {{32{v[31]}}, v};")
    w("    endfunction")
    w("    wire signed [63:0] xsel = (src == 3'd0) ? sx(rf[ra]) : (src == 3'd1) ? imm : (src == 3'd2) ? P :")
    w("                              (src == 3'd3) ? T : (src == 3'd4) ? UACC : Q;")
    w("    wire signed [63:0] mxa = sx(rf[ra]);")
    w("    wire signed [31:0] mxb = (src == 3'd1) ? imm[31:0] : rf[rd];")
    w("    wire signed [63:0] shl = XS <<< amt;")
    w("    wire signed [63:0] sra = XS >>> amt;")
    w("    wire [63:0] topm = ~(64'h7FFFFFFFFFFFFFFF >> amt);  // the top amt + 1 bits")
    w("    wire [63:0] topx = XS & topm;")
    w("    wire signed [63:0] acc_in = clr ? 64'sd0 : T;")
    w("    wire signed [31:0] cand = (UL < UMIN) ? UMIN32 : ((UL > UMAX) ? UMAX32 : UL[31:0]);")
    w("    wire signed [63:0] u2 = sx(rf[R_U2]);")
    w("    wire signed [31:0] vcmp = rf[ra];")
    w("    wire [32:0] dtry = {drem, dn[63]} - {1'b0, dd};  // restoring step: no borrow = quotient bit 1")
    w("")
    w("    always @(posedge clk) begin")
    w("        if (rst) begin")
    w(f"            for (i = 0; i < {NR}; i = i + 1) rf[i] <= 32'sd0;")
    w(f"            for (i = 1; i < {LY}; i = i + 1) rf[R_Y0 + i] <= Y0Q;")
    w(f"            for (i = 1; i < {LU}; i = i + 1) rf[R_U0 + i] <= U0Q;")
    w("            T <= 64'sd0; P <= 64'sd0; UACC <= 64'sd0; Q <= 64'sd0; XS <= 64'sd0; SH1 <= 64'sd0; SHV <= 64'sd0; SN <= 64'sd0; SUM <= 65'sd0;")
    w("            ma <= 64'd0; acm <= 64'd0; dn <= 64'd0; dq <= 64'd0; mb <= 32'd0; dd <= 32'd0; drem <= 32'd0; mneg <= 1'b0; dneg <= 1'b0;")
    w("            cnt <= 7'd0; ph <= 3'd0; kok <= 1'b1; is_manual <= 1'b0; satlo <= 1'b0; sathi <= 1'b0;" + (" is_bypass <= 1'b0;" if fx.du_q is not None else ""))
    w("            init <= 1'b1; busy <= 1'b1; ready <= 1'b0; done <= 1'b0; u_q <= U0Q; pc <= PC_GAIN;")
    w("        end else if (!busy) begin")
    w("            done <= 1'b0;")
    w("            if (start) begin")
    w("                // ==== GUARD / MANUAL (level-triggered set_manual / set_auto) ====")
    w("                if (manual) begin")
    w("                    rf[R_MQ] <= (manual_u < UMIN32) ? UMIN32 : ((manual_u > UMAX32) ? UMAX32 : manual_u);")
    w("                    is_manual <= 1'b1;")
    w("                end else is_manual <= 1'b0;")
    if fx.du_q is not None:
        w("                is_bypass <= bypass_rate;")
    w("                if (rej && !manual) begin  // rejected, auto: hold the last output, no state change")
    w("                    u_q <= (u2 < UMIN) ? UMIN32 : ((u2 > UMAX) ? UMAX32 : rf[R_U2]);")
    w("                    done <= 1'b1;")
    w("                end else if (rej) begin  // rejected, manual: the held error states, no gain update")
    w("                    rf[R_E] <= rf[R_EH0]; rf[R_DEN] <= rf[R_DE]; rf[R_ZN] <= rf[R_Z];")
    w("                    busy <= 1'b1; pc <= PC_LAW; ph <= 3'd0;")
    w("                end else begin")
    w("                    rf[R_RQ] <= r_q; rf[R_YQ] <= y_q;")
    w("                    busy <= 1'b1; pc <= PC_STEP; ph <= 3'd0;")
    w("                end")
    w("            end")
    w("        end else begin")
    w("            case (op)")
    # ACC
    w(f"            4'd{OP_ACC}: begin  // T <- add64(clear ? 0 : T, ±sh(±X, s)), six register stages")
    w("                case (ph)")
    w("                3'd0: begin XS <= pre ? -xsel : xsel; ph <= 3'd1; end")
    w(f"                3'd1: begin SH1 <= (shm == 3'd{SH_LEFT}) ? shl : ((shm == 3'd{SH_RIGHT}) ? sra : XS); ph <= 3'd2; end")
    w("                3'd2: begin")
    w("                    case (shm)")
    w(f"                    3'd{SH_LEFT}: SHV <= ((topx == 64'd0 || topx == topm) && (SH1 != MIN64)) ? SH1 : ((XS > 64'sd0) ? M64 : -M64);")
    w(f"                    3'd{SH_RIGHT}: SHV <= (SH1 >>> 1) + $signed({{63'd0, SH1[0]}});")
    w(f"                    3'd{SH_RFLOOR}: SHV <= XS[63] ? -64'sd1 : 64'sd0;")
    w(f"                    3'd{SH_LSAT}: SHV <= (XS > 64'sd0) ? M64 : ((XS < 64'sd0) ? -M64 : 64'sd0);")
    w("                    default: SHV <= XS;")
    w("                    endcase")
    w("                    ph <= 3'd3;")
    w("                end")
    w("                3'd3: begin SN <= post ? -SHV : SHV; ph <= 3'd4; end")
    w("                3'd4: begin SUM <= {acc_in[63], acc_in} + {SN[63], SN}; ph <= 3'd5; end")
    w("                default: begin T <= (SUM > M65) ? M64 : ((SUM < -M65) ? -M64 : SUM[63:0]); ph <= 3'd0; pc <= pc + PC1; end")
    w("                endcase")
    w("            end")
    # SAT
    w(f"            4'd{OP_SAT}: begin  // rf[rd] <- satw(T); cond 1: a gain, written only when admissible")
    w("                if (ph == 3'd0) begin sathi <= T > HI; satlo <= T < LO; ph <= 3'd1; end")
    w("                else begin")
    # the write decode lists only the registers a SAT op writes (a smaller write port)
    dsts = sorted({u.rd for u in P.code if u.op == OP_SAT})
    w("                    if (cond == 3'd0 || kok) begin")
    w("                        case (rd)")
    for d in dsts:
        w(f"                        {RW}'d{d}: rf[{d}] <= sathi ? HI[31:0] : (satlo ? LO[31:0] : T[31:0]);")
    w("                        default: ;")
    w("                        endcase")
    w("                    end")
    w("                    ph <= 3'd0; pc <= pc + PC1;")
    w("                end")
    w("            end")
    # MUL
    w(f"            4'd{OP_MUL}: begin  // P <- rf[ra] * rf[rd] (or imm): shift-add on magnitudes, 32 steps")
    w("                if (ph == 3'd0) begin")
    w("                    ma <= mxa[63] ? -mxa : mxa; mb <= mxb[31] ? -mxb : mxb; mneg <= mxa[63] ^ mxb[31];")
    w("                    acm <= 64'd0; cnt <= 7'd32; ph <= 3'd1;")
    w("                end else if (ph == 3'd1) begin")
    w("                    if (mb[0]) acm <= acm + ma;")
    w("                    ma <= {ma[62:0], 1'b0}; mb <= {1'b0, mb[31:1]}; cnt <= cnt - 7'd1;")
    w("                    if (cnt == 7'd1) ph <= 3'd2;")
    w("                end else begin")
    w("                    P <= mneg ? -$signed(acm) : $signed(acm); ph <= 3'd0; pc <= pc + PC1;")
    w("                end")
    w("            end")
    # CMP
    w(f"            4'd{OP_CMP}: begin kok <= (vcmp >= $signed(imm[63:32])) && (vcmp <= $signed(imm[31:0])); pc <= pc + PC1; end")
    w(f"            4'd{OP_NEGT}: begin UACC <= -T; pc <= pc + PC1; end")
    # DIV
    w(f"            4'd{OP_DIV}: begin  // Q <- trunc(T / k_z): restoring division, one quotient bit per clock")
    w("                if (ph == 3'd0) begin")
    w("                    dneg <= T[63] ^ rf[R_K0][31]; dn <= T[63] ? -T : T;")
    w("                    dd <= rf[R_K0][31] ? -rf[R_K0] : rf[R_K0]; dq <= 64'd0; drem <= 32'd0;")
    w(f"                    cnt <= 7'd{DIV_CYCLES}; ph <= 3'd1;")
    w("                end else if (ph == 3'd1) begin")
    w("                    if (!dtry[32]) begin")
    w("                        drem <= dtry[31:0]; dq <= {dq[62:0], 1'b1};")
    w("                    end else begin")
    w("                        drem <= {drem[30:0], dn[63]}; dq <= {dq[62:0], 1'b0};")
    w("                    end")
    w("                    dn <= {dn[62:0], 1'b0}; cnt <= cnt - 7'd1;")
    w("                    if (cnt == 7'd1) ph <= 3'd2;")
    w("                end else begin")
    w("                    Q <= dneg ? -$signed(dq) : $signed(dq); ph <= 3'd0; pc <= pc + PC1;")
    w("                end")
    w("            end")
    # LIM
    w(f"            4'd{OP_LIM}: begin  // ==== GUARD / MANUAL / LIMITS (mirror of SDPPIDPlus.step's output stage) ====")
    w("                case (cond)")
    w("                3'd0: UL <= sx(is_manual ? rf[R_MQ] : rf[R_URAW]);")
    if fx.du_q is not None:
        w("                3'd1: if (!is_manual || !is_bypass) UL <= (UL < u2 - DU) ? (u2 - DU) : ((UL > u2 + DU) ? (u2 + DU) : UL);")
    w("                3'd2: rf[R_UU] <= cand[31:0];  // inside the limits: fits W bits")
    w("                default: ;")
    w("                endcase")
    w("                pc <= pc + PC1;")
    w("            end")
    w(f"            4'd{OP_SETK}: begin rf[rd] <= imm[31:0]; pc <= pc + PC1; end")
    w(f"            4'd{OP_PUSH}: begin  // e and y into their histories")
    w(f"                for (i = {sp.n}; i > 0; i = i - 1) rf[R_EH0 + i] <= rf[R_EH0 + i - 1];")
    w("                rf[R_EH0] <= rf[R_E];")
    w(f"                for (i = {LY - 1}; i > 1; i = i - 1) rf[R_Y0 + i] <= rf[R_Y0 + i - 1];")
    w("                rf[R_Y0 + 1] <= rf[R_YQ]; pc <= pc + PC1;")
    w("            end")
    w(f"            4'd{OP_BR}: begin")
    w("                case (cond)")
    w(f"                3'd{BR_ALWAYS}: pc <= tgt;")
    w(f"                3'd{BR_INIT}: pc <= init ? tgt : pc + PC1;")
    w(f"                3'd{BR_LIMITED}: pc <= (rf[R_UU] != rf[R_URAW] && rf[R_K0] != 32'sd0) ? tgt : pc + PC1;")
    w(f"                3'd{BR_K0ZERO}: pc <= (rf[R_K0] == 32'sd0) ? tgt : pc + PC1;")
    w(f"                3'd{BR_DONE_INIT}: pc <= init ? tgt : pc + PC1;")
    w("                default: pc <= pc + PC1;")
    w("                endcase")
    w("            end")
    w(f"            4'd{OP_ZSET}: begin  // reset done: z <- qs (or 0 when k_z = 0)")
    w("                rf[R_Z] <= (cond == 3'd1) ? 32'sd0 : rf[R_QS]; init <= 1'b0; ready <= 1'b1; busy <= 1'b0;")
    w("            end")
    w("            default: begin  // COMMIT")
    w("                rf[R_Z] <= rf[R_ZN]; rf[R_DE] <= rf[R_DEN];")
    w(f"                for (i = {LU - 1}; i > 2; i = i - 1) rf[R_U0 + i] <= rf[R_U0 + i - 1];")
    w("                rf[R_U2] <= rf[R_UU]; rf[R_U0 + 1] <= rf[R_UU]; u_q <= rf[R_UU]; done <= 1'b1; busy <= 1'b0;")
    w("            end")
    w("            endcase")
    w("        end")
    w("    end")
    w("endmodule")
    # register index parameters
    out = _narrow_rf("\n".join(L) + "\n", fx.W)
    idx = [f"    localparam integer R_{k} = {v};" for k, v in R.items() if re.search(rf"\bR_{k}\b", out)]
    head, sep, rest = out.partition("    // register file")
    return head + "\n".join(idx) + "\n" + sep + rest


def _narrow_rf(text: str, W: int) -> str:
    """Store the register file in W bits (its values are W-bit saturated): reads sign-extend to 32.

    Applied to the generated text: every ``rf[..] <= v`` becomes ``rf[..] <= wb(v)`` and every read
    ``rf[..]`` becomes ``r32(rf[..])``; the sign bit ``rf[..][31]`` is ``rf[..][W-1]``.
    """
    if W == 32:
        return text
    text = text.replace("reg signed [31:0] rf [", f"reg signed [{W - 1}:0] rf [")
    text = re.sub(r"rf\[([^\]]*)\]\[31\]", rf"rf[\1][{W - 1}]", text)
    text = re.sub(r"rf\[([^\]]*)\](?!\s*<=)(?!\[)", r"r32(rf[\1])", text)
    text = re.sub(r"rf\[([^\]]*)\]\s*<=\s*([^;]*);", r"rf[\1] <= wb(\2);", text)
    helpers = (f"    function signed [{W - 1}:0] wb(input signed [31:0] v);  // a W-bit saturated value: its low W bits\n"
               "        reg unused_sign_copies;  // the upper bits repeat the sign (verilator's unused idiom)\n"
               "        begin\n"
               f"            unused_sign_copies = ^v[31:{W}];\n"
               f"            wb = v[{W - 1}:0];\n"
               "        end\n"
               "    endfunction\n"
               f"    function signed [31:0] r32(input signed [{W - 1}:0] v);\n"
               f"        r32 = {{{{{32 - W}{{v[{W - 1}]}}}}, v}};\n"
               "    endfunction\n")
    return text.replace("    function signed [31:0] satw(", helpers + "    function signed [31:0] satw(", 1)


def cycles_per_sample(fx: FixedController) -> tuple[int, int]:
    """(cycles without, with) the back-calculation, start pulse to done (from the micro-program)."""
    P = _program(fx)
    labels = P.resolve()

    def run(start: int, stop_op: int) -> int:
        c, pc = 0, start
        while P.code[pc].op != stop_op:
            u = P.code[pc]
            c += CYCLES[u.op]
            if u.op == OP_BR and u.cond == BR_ALWAYS:
                pc = labels[u.target]
            else:
                pc += 1
        return c + CYCLES[stop_op]

    gain_to_lim = run(labels["STEP"], OP_BR)  # e, de, pushes and the gains up to BR_INIT (not taken)
    law = run(labels["LAWZ"], OP_BR)  # the integral and the law up to BR_LIMITED
    bc = run(labels["BC"], OP_BR) + run(labels["BC"] + len(_bc_head(P, labels)), OP_COMMIT)
    base = 1 + gain_to_lim + law + 1  # IDLE, step and gains, law, COMMIT
    return base, base + bc - 1


def _bc_head(P: _Prog, labels: dict[str, int]) -> list[_Uop]:
    """Return the back-calculation's micro-ops up to its BR_DONE_INIT branch (inclusive)."""
    i = labels["BC"]
    out = []
    while P.code[i].op != OP_BR:
        out.append(P.code[i])
        i += 1
    out.append(P.code[i])
    return out


def generate_testbench(name: str, n_samples: int) -> str:
    """Generate an Icarus testbench for the module ``name``, run on ``n_samples`` samples.

    It reads ``vectors.txt`` (r_q y_q manual manual_u bypass_rate bad per line) and writes ``out.txt``
    (u_q and the cycles of each sample).
    """
    return f"""`timescale 1ns/1ps
module tb;
    reg clk = 0, rst = 1, start = 0, manual = 0, bypass_rate = 0, bad = 0;
    reg signed [31:0] r_q = 0, y_q = 0, manual_u = 0;
    wire signed [31:0] u_q; wire done, ready;
    integer fin, fout, k, cyc, rr, yy, mm, mu, bp, bd, code;
    {name} dut(.clk(clk), .rst(rst), .start(start), .r_q(r_q), .y_q(y_q), .manual(manual),
        .manual_u(manual_u), .bypass_rate(bypass_rate), .bad(bad), .u_q(u_q), .done(done), .ready(ready));
    always #5 clk = ~clk;
    initial begin
        fin = $fopen("vectors.txt", "r"); fout = $fopen("out.txt", "w");
        @(posedge clk); #1 rst = 0;
        cyc = 0; while (!ready && cyc < 10000) begin @(posedge clk); #1 cyc = cyc + 1; end
        for (k = 0; k < {n_samples}; k = k + 1) begin
            code = $fscanf(fin, "%d %d %d %d %d %d\\n", rr, yy, mm, mu, bp, bd);
            r_q = rr; y_q = yy; manual = mm; manual_u = mu; bypass_rate = bp; bad = bd;
            start = 1; @(posedge clk); #1 start = 0; cyc = 1;
            while (!done && cyc < 10000) begin @(posedge clk); #1 cyc = cyc + 1; end
            $fwrite(fout, "%0d %0d\\n", u_q, cyc);
        end
        $fclose(fout); $finish;
    end
endmodule
"""

