"""Opcodes of the kernel's postfix programs and the plan container, shared by the two kernels.

:mod:`pidplus.sim._kernel` (the planner, the lowering and the generic interpreter ``_exec``) and
:mod:`pidplus.sim._kernel_src` (the writer of a kernel specialised to a plan's structure) both
read these; neither imports the other's module at import time through this one, so the module
graph has no cycle (``_kernel`` -> ``_kernel_src`` -> ``_kernel_ops`` <- ``_kernel``;
tests/test_layers.py checks it).  Plain Python: no numba here, so numba's per-file cache of the
compiled helpers (in ``_kernel``) is unaffected by this module.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ["NACC", "KernelPlan"]

OP_CONST, OP_PCONST, OP_Y, OP_U, OP_NEG = 0, 1, 2, 3, 4
OP_ADD, OP_SUB, OP_MUL, OP_DIV, OP_POW = 5, 6, 7, 8, 9
OP_SQRT, OP_EXP, OP_LOG, OP_ABS, OP_TANH, OP_MIN, OP_MAX, OP_CLIP = 10, 11, 12, 13, 14, 15, 16, 17
# fused forms of the commonest shapes (same IEEE operations, fewer dispatches): store a result,
# c * signal, and a binary operation with a constant right (x op c) or left (c op x) operand
OP_STORE, OP_CMULY, OP_CMULU = 18, 19, 20
OP_ADDC, OP_SUBC, OP_MULC, OP_DIVC, OP_RSUBC, OP_RDIVC = 21, 22, 23, 24, 25, 26
# a left-deep chain t1 +- t2 +- .. of terms c, c*signal, signal (the usual affine SDP parameter):
# OP_LIN (iop = number of terms) followed by one entry per term (the same operations, in order)
OP_LIN = 27
# x**n by the integer-power rule of pidplus.model.expr (iop = n, |n| <= POWI_MAX): products
OP_POWI = 28
T_CONST, T_Y, T_U = 100, 101, 102  # term entries; +3: subtracted

#: accumulator columns of the in-loop metrics
A_IAE, A_ISE, A_TV, A_OV, A_SEGMAX, A_ST, A_LAST, A_NINB, A_NSET, A_NINBSET = range(10)
A_FIRST, A_NSAT, A_FINITE, A_MAXABS, A_MASKOK, A_UPREV = range(10, 16)
NACC = 16


@dataclass
class KernelPlan:
    """Everything the kernel needs, prepared once per batch (arrays of the plant and the law)."""

    N: int
    plant: tuple
    ctrl: tuple
    law: dict[str, Any]
    init: dict[str, Any]
    why_not: str = ""
