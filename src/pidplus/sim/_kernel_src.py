"""The batch kernel specialised to one plan: numba source written for its structure, run by run.

:func:`pidplus.sim._kernel._block` runs the runs of a block side by side and interprets the
parameter programs once per sample for the whole block; every intermediate is a row of R values,
so each sample streams some forty rows through the cache.  This module writes, for one plan, a
loop over the runs whose body is one run's whole closed loop with every state in a local
variable: the plant's and the controller's programs become straight-line arithmetic (the same
IEEE operations in the same order as :func:`pidplus.sim._kernel._exec`), the law's loops are
unrolled over the plan's dimensions, and the histories shift by renaming.  The results are
bit-identical to ``_block`` (tests/test_kernel_src.py), which stays the reference.

What goes into the source: only the plan's *structure* -- opcodes (each a fixed template below),
lags and slot indices (integers), the dimensions and the flags.  Every number (coefficients, gains,
limits) is read from the plan's arrays at run time, so models of one shape share one compiled
function, and no text of a user's expression ever reaches the source (the expressions arrive as
the postfix programs of :func:`pidplus.sim._kernel.lower`).

Why a generated module: numba compiles a Python function, and the only way to give it a
different body per structure is to write that body.  The source is written to a cache directory
(``PIDPLUS_CACHE`` or ``$XDG_CACHE_HOME/pidplus``) under the hash of its text and imported from
there, so numba's own cache (``cache=True``) keeps the machine code between processes; writing is
atomic (a temporary file renamed), so concurrent processes never import a half-written file.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import os
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pidplus.sim import _kernel_ops as K

__all__ = ["compiled", "source"]

_LOADED: dict[str, Callable[..., Any]] = {}
#: the metric accumulators (the A_* columns of pidplus.sim._kernel_ops), one local each
_ACC = ("iae", "ise", "tv", "ov", "segmax", "st", "last", "ninb", "nset", "ninbset", "first", "nsat",
        "maxabs", "uprev", "finite", "maskok")


def _expr_code(code: np.ndarray, iop: np.ndarray, Y: str, U: str, F: str, KS: str,
               lines: list[str], ind: str, tmp: str) -> dict[int, str]:
    """Translate a postfix program into assignments; returns {parameter index: local of its value}.

    Each operation of :func:`pidplus.sim._kernel._exec` becomes one assignment to a fresh local
    (``tmp`` + counter), so the operations and their order are exactly the interpreter's.  ``Y``
    and ``U`` name the history locals (``Y + str(lag)``), ``F`` the float operands (``F + str(pc)``,
    loaded once), ``KS`` the per-run constants (``KS + str(slot)``).
    """
    stack: list[str] = []
    stores: dict[int, str] = {}
    cnt = 0

    def new(expr: str) -> str:
        nonlocal cnt
        name = f"{tmp}{cnt}"
        cnt += 1
        lines.append(f"{ind}{name} = {expr}")
        return name

    pc = 0
    n = code.shape[0]
    while pc < n:
        op = int(code[pc])
        if op == K.OP_LIN:
            nt = int(iop[pc])
            acc = ""
            for t in range(pc + 1, pc + 1 + nt):
                tk = int(code[t])
                kind = (tk - 100) % 3
                h = f"{Y if kind == 1 else U}{int(iop[t])}"
                c = f"{F}{t}"
                if t == pc + 1:
                    acc = new(c if kind == 0 else f"{c} * {h}")
                elif kind == 0:
                    acc = new(f"{acc} + {c}" if tk < 103 else f"{acc} - {c}")
                else:
                    acc = new(f"{acc} + {c} * {h}" if tk < 103 else f"{acc} - {c} * {h}")
            stack.append(acc)
            pc += nt
        elif op in (K.OP_CMULY, K.OP_CMULU):
            h = f"{Y if op == K.OP_CMULY else U}{int(iop[pc])}"
            stack.append(new(f"{F}{pc} * {h}"))
        elif K.OP_ADDC <= op <= K.OP_RDIVC:
            x = stack.pop()
            c = f"{F}{pc}"
            form = {K.OP_ADDC: f"{x} + {c}", K.OP_SUBC: f"{x} - {c}", K.OP_MULC: f"{x} * {c}",
                    K.OP_DIVC: f"{x} / {c}", K.OP_RSUBC: f"{c} - {x}", K.OP_RDIVC: f"{c} / {x}"}[op]
            stack.append(new(form))
        elif op == K.OP_STORE:
            stores[int(iop[pc])] = stack.pop()
            stack.clear()
        elif op == K.OP_CONST:
            stack.append(new(f"{F}{pc}"))
        elif op == K.OP_PCONST:
            stack.append(new(f"{KS}{int(iop[pc])}"))
        elif op in (K.OP_Y, K.OP_U):
            stack.append(new(f"{Y if op == K.OP_Y else U}{int(iop[pc])}"))
        elif op == K.OP_NEG:
            stack.append(new(f"-{stack.pop()}"))
        elif K.OP_ADD <= op <= K.OP_POW:
            b = stack.pop()
            a = stack.pop()
            form = {K.OP_ADD: f"{a} + {b}", K.OP_SUB: f"{a} - {b}", K.OP_MUL: f"{a} * {b}",
                    K.OP_DIV: f"{a} / {b}", K.OP_POW: f"np.power({a}, {b})"}[op]
            stack.append(new(form))
        elif op == K.OP_POWI:  # the integer-power rule: the products of _kernel._powi
            stack.append(new(f"_powi({stack.pop()}, {int(iop[pc])})"))
        elif K.OP_SQRT <= op <= K.OP_TANH:
            x = stack.pop()
            fn = {K.OP_SQRT: "np.sqrt", K.OP_EXP: "np.exp", K.OP_LOG: "np.log", K.OP_ABS: "abs",
                  K.OP_TANH: "np.tanh"}[op]
            stack.append(new(f"{fn}({x})"))
        elif op in (K.OP_MIN, K.OP_MAX):
            na = int(iop[pc])
            args = stack[len(stack) - na:]
            del stack[len(stack) - na:]
            fn = "_nmin" if op == K.OP_MIN else "_nmax"
            acc = args[0]
            for a in args[1:]:
                acc = new(f"{fn}({acc}, {a})")
            stack.append(acc)
        elif op == K.OP_CLIP:
            hi = stack.pop()
            lo = stack.pop()
            x = stack.pop()
            stack.append(new(f"_nmin(_nmax({x}, {lo}), {hi})"))
        else:  # pragma: no cover - lower() emits only the opcodes above
            raise AssertionError(f"unknown opcode {op}")
        pc += 1
    return stores


def source(kp: K.KernelPlan, *, traced: bool, metrics: bool, noisy: bool, replay: bool, envelope: bool,
           dcol: bool, icol: bool) -> str:
    """Write the numba source of the kernel for this plan's structure and these options."""
    (pcode, piop, _pfop, _pK, pckind, _pcval, pcslot, a_lags, b_lags, has_off, order) = kp.plant
    ccode, ciop = kp.ctrl[0], kp.ctrl[1]
    L = kp.law
    ini = kp.init
    n, nb, nx, has_de = int(L["n"]), int(L["nb"]), int(L["nx"]), bool(L["has_de"])
    kind = int(L["kind"])
    vrows = [int(i) for i in L["vrows"]] if kind == 1 else []
    npar = int(L["C"].shape[0]) if kind == 1 else 0
    ly, lu = int(ini["ly"]), int(ini["lu"])
    lcy, lcu, lce = len(ini["Y"]), len(ini["U"]), len(ini["E"])
    na, nbt = int(a_lags.shape[0]), int(b_lags.shape[0])
    o: list[str] = []
    w = o.append
    w("# generated by pidplus.sim._kernel_src for one plan structure: do not edit")
    # numba's cache checks this file only, not the helpers it inlines: their module's hash is part
    # of the text (and so of the file name), so a changed helper compiles afresh
    w(f"# helpers: pidplus.sim._kernel {_helpers_hash()}")
    w("import math")
    w("import numpy as np")
    w("from numba import njit")
    w("from pidplus.sim._kernel import _nmin, _nmax, _guard, _powi")
    w("")
    w("")
    # PIDPLUS_BOUNDSCHECK=1, a debug mode (the tests set it): numba checks every index and raises
    # IndexError past an array's end; the option is part of the text, so it compiles and caches apart
    bc = ", boundscheck=True" if os.environ.get("PIDPLUS_BOUNDSCHECK", "").strip() == "1" else ""
    w(f"@njit(cache=True, error_model='numpy', nogil=True{bc})")
    w("def kernel(r0, r1, r, dout, din, noise, noise_std, pfop, pK, pcval, cfop, kfix, c0, C, bl_min, k_max,"
      " smax, u_min, u_max, du_max, y0, u0, iY, iU, iE, iZD, iK, CNT, ytr, utr, ymtr, ACC, seg_c, seg_start,"
      " os_on, os_last, step_k, mask, band, settle, dt, sat_lo, sat_hi, n_keep, stride, yenv, uenv, yext):")
    i1, i2, i3, i4 = "    ", "        ", "            ", "                "
    w(f"{i1}T = r.shape[0]")
    # float operands of the programs, once
    for pc in range(pcode.shape[0]):
        w(f"{i1}pf{pc} = pfop[{pc}]")
    for pc in range(ccode.shape[0]):
        w(f"{i1}cf{pc} = cfop[{pc}]")
    # the gains no parameter moves: constants of the call
    for i in range(nx):
        if i not in vrows:
            w(f"{i1}kc{i} = {'kfix' if kind == 0 else 'c0'}[{i}]")
    for i in vrows:
        w(f"{i1}c0_{i} = c0[{i}]")
        for p in range(npar):
            w(f"{i1}C{p}_{i} = C[{p}, {i}]")
    w(f"{i1}for jj in range(r1 - r0):")
    w(f"{i2}g = r0 + jj")
    # ---- per-run start: plant parameters constant over the run, the histories
    slots = sorted({int(piop[pc]) for pc in range(pcode.shape[0]) if int(pcode[pc]) == K.OP_PCONST})
    for s in slots:
        w(f"{i2}ks{s} = pK[{s}, g]")
    for q in range(pckind.shape[0]):
        if int(pckind[q]) == 1:
            w(f"{i2}pv{q} = pcval[{q}]")
        elif int(pckind[q]) == 2:
            w(f"{i2}pv{q} = pK[{int(pcslot[q])}, g]")
    for i in range(ly + 1):
        w(f"{i2}py{i} = y0")
    for m in range(lu + 1):
        w(f"{i2}pu{m} = u0")
    for i in range(lcy):
        w(f"{i2}cy{i} = iY[{i}]")
    for m in range(lcu):
        w(f"{i2}cu{m} = iU[{m}]")
    for i in range(lce):
        w(f"{i2}ce{i} = iE[{i}]")
    w(f"{i2}zd0 = iZD[0]")
    w(f"{i2}zd1 = iZD[1]")
    for i in vrows:
        w(f"{i2}kr{i} = iK[{i}]")
    w(f"{i2}n_nf = 0")
    w(f"{i2}n_unc = 0")
    w(f"{i2}n_lim = 0")
    if metrics:  # the accumulators of one run, as locals
        for a in _ACC:
            w(f"{i2}a_{a} = ACC[jj, {getattr(K, 'A_' + a.upper())}]")
    w(f"{i2}for k in range(T):")
    # ---- plant
    if replay:
        w(f"{i3}yk = yext[k, g]")
    else:
        pstores = _expr_code(pcode, piop, "py", "pu", "pf", "ks", o, i3, "t")
        names = [pstores[q] if int(pckind[q]) == 0 else f"pv{q}" for q in range(pckind.shape[0])]
        if order == 0:
            for i in range(na):
                t = f"{names[i]} * py{int(a_lags[i])}"
                w(f"{i3}sa = {t}" if i == 0 else f"{i3}sa = sa + {t}")
            for m in range(nbt):
                t = f"{names[na + m]} * pu{int(b_lags[m])}"
                w(f"{i3}yk = {t}" if m == 0 else f"{i3}yk = yk + {t}")
            w(f"{i3}yk = {'0.0' if nbt == 0 else 'yk'} - {'0.0' if na == 0 else 'sa'}")
        else:
            w(f"{i3}yk = 0.0")
            for i in range(na):
                w(f"{i3}yk = yk - {names[i]} * py{int(a_lags[i])}")
            for m in range(nbt):
                w(f"{i3}yk = yk + {names[na + m]} * pu{int(b_lags[m])}")
        if has_off:
            w(f"{i3}yk = yk + {names[na + nbt]}")
    w(f"{i3}rk = r[k]")
    w(f"{i3}yo = yk + dout[k, {'g' if dcol else '0'}]")
    w(f"{i3}ym = yo + noise[jj, k] * noise_std" if noisy else f"{i3}ym = yo")
    w(f"{i3}u_prev = cu2")
    w(f"{i3}uo = u_prev")
    w(f"{i3}if -smax < rk < smax and -smax < ym < smax:")
    # ---- steps 1-2: the tentative pushes as new names (committed below only if the sample is)
    w(f"{i4}ne0 = rk - ym")
    for i in range(1, lce):
        w(f"{i4}ne{i} = ce{i - 1}")
    w(f"{i4}ny0 = cy0")
    if lcy > 1:
        w(f"{i4}ny1 = ym")
    for i in range(2, lcy):
        w(f"{i4}ny{i} = cy{i - 1}")
    # ---- step 3: the gains at chi_(k+1)
    if kind == 1:
        vd = _expr_code(ccode, ciop, "ny", "cu", "cf", "kz", o, i4, "v")
        vs = [vd[p] for p in range(npar)]
        conds = [f"abs({v}) < math.inf" for v in vs]
        if L["check_m1"]:
            conds.append(f"abs({vs[int(L['last_var'])]}) > bl_min")
        for i in vrows:
            w(f"{i4}kc{i} = C0_{i} * {vs[0]}")
            for p in range(1, npar):
                w(f"{i4}kc{i} = kc{i} + C{p}_{i} * {vs[p]}")
            w(f"{i4}kc{i} = c0_{i} + kc{i}")
            conds.append(f"abs(kc{i}) <= k_max")
        w(f"{i4}good = " + (" and ".join(conds) or "True"))
        w(f"{i4}if not good:")
        w(f"{i4}    n_unc += 1")
        for i in vrows:
            w(f"{i4}    kc{i} = kr{i}")
    # ---- steps 4-5: the state of Eq. (8) and the law of Eq. (24), in state order
    w(f"{i4}e = ne0")
    if n >= 2:
        w(f"{i4}de = e - ne1")
    elif has_de:
        w(f"{i4}de = 0.5 * (e - ne1 + zd1)")
    else:
        w(f"{i4}de = 0.0")
    w(f"{i4}z = zd0 + e")
    w(f"{i4}u_raw = -(kc0 * z)")
    w(f"{i4}u_raw -= kc1 * e")
    if has_de:
        w(f"{i4}u_raw -= kc2 * de")
    i0 = 3 if has_de else 2
    for i in range(2, n):
        w(f"{i4}u_raw -= kc{i0} * ne{i}")
        i0 += 1
    for m in range(2, nb + 1):
        w(f"{i4}u_raw -= kc{i0} * cu{m}")
        i0 += 1
    # ---- steps 6-8: limits, back-calculation, commit check
    w(f"{i4}u = _guard(u_raw, u_prev, u_min, u_max, du_max)")
    w(f"{i4}lim = u != u_raw")
    w(f"{i4}if lim and kc0 != 0.0:")
    w(f"{i4}    z = z + (u_raw - u) / kc0")
    w(f"{i4}if abs(z + u_raw) < math.inf:")
    c5 = i4 + "    "
    w(f"{c5}uo = u")
    w(f"{c5}if lim:")
    w(f"{c5}    n_lim += 1")
    w(f"{c5}zd0 = z")
    w(f"{c5}zd1 = de")
    for i in range(lce):
        w(f"{c5}ce{i} = ne{i}")
    for i in range(1, lcy):
        w(f"{c5}cy{i} = ny{i}")
    for i in vrows:
        w(f"{c5}kr{i} = kc{i}")
    for m in range(lcu - 1, 2, -1):
        w(f"{c5}cu{m} = cu{m - 1}")
    w(f"{i4}else:")
    w(f"{c5}n_nf += 1")
    w(f"{i3}else:")
    w(f"{i4}n_nf += 1")
    w(f"{i3}cu2 = uo")
    w(f"{i3}cu1 = uo")
    # ---- plant histories and the records
    for i in range(ly, 1, -1):
        w(f"{i3}py{i} = py{i - 1}")
    for m in range(lu, 1, -1):
        w(f"{i3}pu{m} = pu{m - 1}")
    w(f"{i3}py1 = yk")
    w(f"{i3}pu1 = uo + din[k, {'g' if icol else '0'}]")
    if traced:
        w(f"{i3}ytr[g, k] = yo")
        w(f"{i3}utr[g, k] = uo")
        if noisy:
            w(f"{i3}ymtr[g, k] = ym")
    if envelope:
        w(f"{i3}if g < n_keep and k % stride == 0:")
        w(f"{i4}yenv[k // stride, g] = yo")
        w(f"{i4}uenv[k // stride, g] = uo")
    if metrics:
        _metrics(w, i3)
    w(f"{i2}CNT[0, g] += n_nf")
    w(f"{i2}CNT[1, g] += n_unc")
    w(f"{i2}CNT[2, g] += n_lim")
    if metrics:
        for a in _ACC:
            w(f"{i2}ACC[jj, {getattr(K, 'A_' + a.upper())}] = a_{a}")
    return "\n".join(o) + "\n"


def _metrics(w: Callable[[str], None], ind: str) -> None:
    """Write the in-loop figures of ``_block`` (its ``acc_on`` section) for one run, in locals."""
    for line in (
        "bnd = band * abs(rk)",
        "st_k = step_k[k]",
        "ast = abs(st_k)",
        "rel_k = float(k - seg_c[k])",
        "u = uo",
        "y = yo",
        "er = rk - y",
        "ae = abs(er)",
        "if not math.isfinite(y):",
        "    a_finite = 0.0",
        "else:",
        "    a_maxabs = max(a_maxabs, abs(y))",
        "a_iae += ae",
        "a_ise += er * er",
        "if k > 0:",
        "    a_tv += abs(u - a_uprev)",
        "a_uprev = u",
        "inb = ae <= bnd",
        "if seg_start[k]:",
        "    a_segmax = 0.0",
        "    a_last = -1.0",
        "    a_first = 0.0",
        "if seg_c[k] < 0:",
        "    settled = True",
        "else:",
        "    if a_first == 0.0 and inb:",
        "        a_first = 1.0",
        "    settled = a_first != 0.0",
        "if inb:",
        "    a_ninb += 1.0",
        "if settled:",
        "    a_nset += 1.0",
        "    if inb:",
        "        a_ninbset += 1.0",
        "if mask[k] and not inb:",
        "    a_maskok = 0.0",
        "if os_on[k]:",
        "    dev = np.sign(st_k) * (y - rk)",
        "    a_segmax = _nmax(a_segmax, dev)",
        "    if ae > settle * ast:",
        "        a_last = rel_k",
        "    if os_last[k]:",
        "        a_ov = _nmax(a_ov, a_segmax / ast * 100.0)",
        "        if a_last < 0.0:",
        "            ts = 0.0",
        "        elif a_last == rel_k:",
        "            ts = math.nan",
        "        else:",
        "            ts = (a_last + 1.0) * dt",
        "        a_st = _nmax(a_st, ts)",
        "if u <= sat_lo or u >= sat_hi:",
        "    a_nsat += 1.0",
    ):
        w(ind + line)


@functools.cache
def _helpers_hash() -> str:
    # the helpers are numba functions of _kernel.py, read as a file: importing _kernel here would
    # close an import cycle (_kernel imports this module to specialise a plan)
    return hashlib.sha256(Path(__file__).with_name("_kernel.py").read_bytes()).hexdigest()[:16]


def _cache_dir() -> Path:
    env = os.environ.get("PIDPLUS_CACHE", "").strip()
    if env:
        return Path(env).expanduser() / "kernels"
    base = os.environ.get("XDG_CACHE_HOME", "").strip() or str(Path.home() / ".cache")
    return Path(base) / "pidplus" / "kernels"


def _writable(d: Path) -> Path:
    try:
        d.mkdir(parents=True, exist_ok=True)
        probe = d / f".probe-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
        return d
    except OSError:  # a read-only home: a per-user temporary directory
        t = Path(tempfile.gettempdir()) / f"pidplus-kernels-{os.getuid() if hasattr(os, 'getuid') else 0}"
        t.mkdir(parents=True, exist_ok=True)
        return t


#: kernels kept in the cache directory (oldest written first out; ~150 KB each with numba's files)
MAX_KERNELS = 256


def _prune(d: Path, keep: int | None = None) -> None:
    """Delete the oldest generated kernels (and numba's files of them) beyond ``keep``.

    By the time a file was written, not by use: touching a source would invalidate numba's cache
    of it.  A process that imported a deleted kernel keeps running it; the next one recompiles.
    """
    keep = MAX_KERNELS if keep is None else keep
    files = sorted(d.glob("pidplus_kernel_*.py"), key=lambda f: f.stat().st_mtime)
    for old in files[: max(len(files) - keep, 0)]:
        for f in (old, *(d / "__pycache__").glob(old.stem + ".*")):
            f.unlink(missing_ok=True)


def compiled(src: str) -> Callable[..., Any]:
    """Import (and compile, or load from numba's cache) the kernel of this source."""
    key = hashlib.sha256(src.encode()).hexdigest()[:20]
    fn = _LOADED.get(key)
    if fn is not None:
        return fn
    d = _writable(_cache_dir())
    path = d / f"pidplus_kernel_{key}.py"
    if not path.exists() or path.read_text() != src:
        fd, tmp = tempfile.mkstemp(dir=d, suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            fh.write(src)
        os.replace(tmp, path)  # atomic: another process sees the old file or the whole new one
        _prune(d)
    name = f"pidplus_kernel_{key}"
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    fn = mod.kernel
    _LOADED[key] = fn
    return fn
