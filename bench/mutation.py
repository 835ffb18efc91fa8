# ruff: noqa: E501  (the mutant table keeps each replacement on one line, as it reads in the source)
"""Hand-made mutation run: plausible one-line bugs, each run against its area's fast tests.

Each mutant is a ``(file, old, new)`` text replacement (``nth`` picks the occurrence when ``old``
is not unique; ``alt`` holds other spellings of the same bug for code that was rewritten).  The run copies ``src/``, ``tests/`` and ``pyproject.toml`` of this checkout to a
temporary directory once (``__pycache__`` included, modification times kept, so numba's caches stay
valid), checks that every area's tests pass on the unmutated copy (the baseline), then for each
mutant: writes the mutated file *in the copy* (never in the real tree), runs
``python -m pytest -x -q -n 0 -m "not slow" <area files>`` with ``PYTHONPATH`` = the copy's
``src`` and a bounded time, and restores the file (text, modification time and numba's cache files
of that module, so the next mutant does not recompile the original).  A mutant is *killed* when
the tests fail (or cannot even be collected), *survives* when they pass, *timeout* when the bound
is hit (counted as killed: a hanging test is a detected change, but listed apart).

The list is the issue-25 hand list (28 bugs across control, controller, model, identification,
kernel, code generation and I/O -- including the three the first run missed: the kernel's global
noise index, the ST output clamp, the historian's chunk flush) plus the blind spots of its item 4
(the one-state smoother gain, the unity start state, a squared R, the controllability tolerance's
scale).  Run it when the core changes; the recorded score and survivors are in bench/README.md.

Usage::

    python bench/mutation.py                   # the whole run (sequential; ~20-40 min here)
    python bench/mutation.py --check           # only check that every mutant still applies
    python bench/mutation.py --only K1,G1      # some mutants
    python bench/mutation.py --json out.json   # also write the results as JSON
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: the fast test files of each area, the likeliest to fail first listed first (-x stops there)
AREAS: dict[str, list[str]] = {
    "control": ["tests/test_lq_weights.py", "tests/test_controllability.py", "tests/test_nmss.py",
                "tests/test_design.py"],
    "controller": ["tests/test_bumpless_start.py", "tests/test_controller.py", "tests/test_step_fast.py",
                   "tests/test_structures.py"],
    "model": ["tests/test_model.py", "tests/test_model_clip.py", "tests/test_expr.py"],
    "ident": ["tests/test_kalman_one_state.py", "tests/test_kalman.py", "tests/test_sriv.py",
              "tests/test_sdp.py"],
    "kernel": ["tests/test_kernel_blocks.py", "tests/test_kernel.py", "tests/test_kernel_src.py"],
    "codegen": ["tests/test_st_executed.py", "tests/test_codegen_c.py"],
    "io": ["tests/test_historian.py", "tests/test_safety_limit.py", "tests/test_runtime_loop.py",
           "tests/test_runtime_file.py"],
}


@dataclass(frozen=True)
class Mutant:
    id: str
    area: str
    file: str
    old: str
    new: str
    what: str
    nth: int = 1
    #: other spellings of the same bug, tried in order when ``old`` no longer occurs (code rewritten)
    alt: tuple[tuple[str, str], ...] = ()


S = "src/pidplus/"
MUTANTS: list[Mutant] = [
    # ---- control (NMSS, LQ, controllability, pole placement, gains)
    Mutant("C1", "control", S + "control/_nmss.py", "row[i_e] = -(a[0] + a[1])", "row[i_e] = -(a[0] - a[1])",
           "NMSS e-row: sign of a_2"),
    Mutant("C2", "control", S + "control/_nmss.py", "F[0, 0] += 1.0", "F[0, 0] -= 1.0",
           "NMSS z-row: the integrator's 1"),
    Mutant("C3", "control", S + "control/_nmss.py", "F[i_de], g[i_de] = de_row / 2.0, g_e / 2.0",
           "F[i_de], g[i_de] = de_row / 2.0, g_e", "n = 1 PID+: g of the filtered difference not halved"),
    Mutant("C4", "control", S + "control/_lq.py", "(gv @ w + R)", "(gv @ w + R * R)",
           "Eq. 30 with a squared R (item 4)"),
    Mutant("C5", "control", S + "control/_lq.py", "Pn = F.T @ P @ (F - np.outer(g, k))",
           "Pn = F.T @ P @ (F + np.outer(g, k))", "Riccati step: sign of g k"),
    Mutant("C6", "control", S + "control/_schedule.py", "s = float(self.gc @ w + self.R)",
           "s = float(self.gc @ w + self.R * self.R)", "affine schedule with a squared R (item 4)"),
    Mutant("C7", "control", S + "control/_controllability.py",
           "S = sylvester(aw / np.linalg.norm(aw), bw / np.linalg.norm(bw))", "S = sylvester(aw, bw)",
           "Sylvester matrix not normalised: tolerance depends on the scale of B (item 4)"),
    Mutant("C8", "control", S + "control/_controllability.py", "if abs(b.sum()) <= tol * np.max(np.abs(b)):",
           "if abs(b.sum()) <= tol:", "B(1) = 0 test absolute (item 4)"),
    Mutant("C9", "control", S + "control/_place.py", "dA = Pw.polymul([1.0, -1.0], A)",
           "dA = Pw.polymul([1.0, 1.0], A)", "pole placement: Delta = 1 + w"),
    Mutant("C10", "control", S + "control/_gains.py", 'return 1.0 if state.startswith("u[") else -1.0',
           'return -1.0 if state.startswith("u[") else 1.0', "named gains (Eq. 25): sign convention"),
    # ---- controller (runtime/_controller.py)
    Mutant("R1", "controller", S + "runtime/_controller.py", "s0 = -y0 if feedback else 0.0", "s0 = -y0",
           "unity structure starts with s0 = -y0 (item 4)"),
    Mutant("R2", "controller", S + "runtime/_controller.py", "rest = sum(k[N - nb + 1 :]) * u0",
           "rest = sum(k[N - nb :]) * u0", "bumpless start: one gain too many in the input sum"),
    Mutant("R3", "controller", S + "runtime/_controller.py", "z = z + (u_raw - u) / k[0]  # back_calculate()",
           "z = z + (u - u_raw) / k[0]  # back_calculate()", "fast path back-calculation sign"),
    Mutant("R4", "controller", S + "runtime/_controller.py",
           "u = u_max if u_raw > u_max else (u_min if u_raw < u_min else u_raw)",
           "u = u_max if u_raw > u_max else (u_max if u_raw < u_min else u_raw)", "fast path lower clamp"),
    Mutant("R5", "controller", S + "runtime/_controller.py", "return z + (u_raw - u) / kz",
           "return z + (u_raw + u) / kz", "back_calculate()"),
    Mutant("R6", "controller", S + "runtime/_controller.py", "de = difference(s, eh[0], self._de, filtered)",
           "de = difference(s, eh[1], self._de, filtered)", "general path: difference against s_(k-2)"),
    Mutant("R7", "controller", S + "runtime/_controller.py", "return 0.5 * (s - s1 + de1) if filtered else s - s1",
           "return 0.5 * (s - s1 - de1) if filtered else s - s1", "Eq. 20 filtered difference"),
    # ---- model
    Mutant("M1", "model", S + "model/_model.py", "acc = acc - sa", "acc = acc + sa", "Eq. 3: sign of the a-terms"),
    Mutant("M2", "model", S + "model/_model.py", "t = f(Y, U) * U[j]", "t = f(Y, U) * U[j - 1]",
           "Eq. 3: input lag off by one"),
    Mutant("M3", "model", S + "model/_model.py",
           'built.append(("call", "clip", (n, ("num", float(b[0])), ("num", float(b[1])))))',
           'built.append(("call", "clip", (n, ("num", float(b[1])), ("num", float(b[0])))))',
           "SDP clip bounds swapped"),
    # ---- identification
    Mutant("I1", "ident", S + "ident/_kalman.py", "A = P_filt[t] * T[t + 1] / P_pred[t + 1]  # (FIS1)",
           "A = P_filt[t] * T[t + 1] / P_pred[t]  # (FIS1)", "one-state smoother gain (item 4)"),
    Mutant("I2", "ident", S + "ident/_kalman.py", "ft = 1.0 + z_t * P * z_t", "ft = z_t * P * z_t",
           "one-state innovation variance without the noise"),
    Mutant("I3", "ident", S + "ident/_kalman.py", "P = T_t * P * T_t + Q_t  # (KF2)", "P = T_t * P * T_t  # (KF2)",
           "one-state prediction without the state noise"),
    Mutant("I4", "ident", S + "ident/_kalman.py", "s2 = ssq / n if sigma2 is None else float(sigma2)  # (L1)",
           "s2 = ssq / (n - 1) if sigma2 is None else float(sigma2)  # (L1)", "concentrated sigma^2 (L1)"),
    Mutant("I5", "ident", S + "ident/_sriv.py", "return np.linalg.solve(gs, rhs / rs) / cs, False",
           "return np.linalg.solve(gs, rhs / rs) * cs, False", "IV normal equations: column scaling undone wrongly"),
    Mutant("I6", "ident", S + "ident/_sdp.py", 'orders[i] = fin[np.argsort(S[fin, i], kind="stable")]',
           "orders[i] = fin", "SDP back-fitting without sorting by the state"),
    # ---- kernel
    Mutant("K1", "kernel", S + "sim/_kernel_src.py", "noise[jj, k] * noise_std", "noise[g, k] * noise_std",
           "specialised kernel reads the noise with the global run index (missed by the first run)"),
    Mutant("K2", "kernel", S + "sim/_kernel.py", "u = _clip(u, u_prev - du_max, u_prev + du_max)",
           "u = _clip(u, u_prev - du_max, u_prev + 2.0 * du_max)", "kernel rate limit upwards"),
    Mutant("K3", "kernel", S + "sim/_kernel_src.py", 'w(f"{i4}    z = z + (u_raw - u) / kc0")',
           'w(f"{i4}    z = z + (u - u_raw) / kc0")', "specialised kernel back-calculation sign"),
    Mutant("K4", "kernel", S + "sim/_kernel_src.py", 'w(f"{i4}de = 0.5 * (e - ne1 + zd1)")',
           'w(f"{i4}de = 0.5 * (e - ne1 - zd1)")', "specialised kernel Eq. 20"),
    # ---- code generation
    Mutant("G1", "codegen", S + "codegen/_st.py",
           'w("    IF UU < U_MIN THEN UU := U_MIN; ELSIF UU > U_MAX THEN UU := U_MAX; END_IF;")',
           'w("    IF UU < U_MIN THEN UU := U_MIN; ELSIF UU > U_MAX THEN UU := U_MIN; END_IF;")',
           "ST output clamp swapped (missed by the first run)"),
    Mutant("G2", "codegen", S + "codegen/_c.py", 'c("s->z = s->k[0] != 0 ? -(s->u0 + rest) / s->k[0] : 0;")',
           'c("s->z = s->k[0] != 0 ? (s->u0 + rest) / s->k[0] : 0;")', "C bumpless start sign"),
    Mutant("G3", "codegen", S + "codegen/_st.py", "THEN ZN := ZN + (U_RAW - UU) / KN[0]; END_IF;",
           "THEN ZN := ZN + (UU - U_RAW) / KN[0]; END_IF;", "ST back-calculation sign"),
    Mutant("G4", "codegen", S + "codegen/_c.py", 'c(f"        u = {P}clip(u, s->U[2] - s->du_max, s->U[2] + s->du_max);")',
           'c(f"        u = {P}clip(u, s->U[2] - s->du_max, s->U[2] + s->du_max + s->du_max);")',
           "C manual rate limit upwards"),
    # ---- I/O (historian, safety layer, Modbus)
    Mutant("O1", "io", S + "runtime/_log.py", "if len(self._rows) >= self.chunk:", "if len(self._rows) > self.chunk:",
           "historian chunk flush one row late (missed by the first run)",
           alt=(("if len(self._rows) % self.chunk == 0:", "if len(self._rows) % (self.chunk + 1) == 0:"),)),
    Mutant("O2", "io", S + "runtime/_safety.py", "u = min(max(u, u_prev - self.du_max), u_prev + self.du_max)",
           "u = max(u, u_prev - self.du_max)", "safety layer: rate limit upwards dropped"),
    Mutant("O3", "io", S + "runtime/_io.py", "value = raw * scale + offset", "value = raw * scale - offset",
           "Modbus engineering value offset sign"),
]


def _copy_tree(dst: Path) -> None:
    for name in ("src", "tests"):
        shutil.copytree(ROOT / name, dst / name, ignore=shutil.ignore_patterns(".pytest_cache", "*.tmp"))
    shutil.copy2(ROOT / "pyproject.toml", dst / "pyproject.toml")


def _kernel_cache() -> Path | None:
    env = os.environ.get("PIDPLUS_CACHE", "").strip()
    if env:
        return Path(env).expanduser() / "kernels"
    base = os.environ.get("XDG_CACHE_HOME", "").strip() or str(Path.home() / ".cache")
    d = Path(base) / "pidplus" / "kernels"
    return d if d.is_dir() else None


def _pytest(copy: Path, files: list[str], timeout: float, env: dict[str, str]) -> tuple[str, float, str]:
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-n", "0", "-p", "no:cacheprovider", "-m", "not slow",
           *files]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=copy, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)  # the run's own process group only
        out, _ = proc.communicate()
        return "timeout", time.monotonic() - t0, out
    dt = time.monotonic() - t0
    return ("survived" if proc.returncode == 0 else "killed"), dt, out


def _first_failure(out: str) -> str:
    for line in out.splitlines():
        if line.startswith(("FAILED ", "ERROR ")):
            return line.split(" - ")[0].split(" ", 1)[1]
    return ""


def _numba_files(path: Path) -> list[Path]:
    pyc = path.parent / "__pycache__"
    return [f for f in pyc.glob(f"{path.stem}.*") if f.suffix in (".nbi", ".nbc")] if pyc.is_dir() else []


def apply(m: Mutant, text: str) -> str:
    """The mutated text (ValueError when no spelling occurs ``nth`` times: a stale mutant)."""
    for old, new in ((m.old, m.new), *m.alt):
        at = -1
        for _ in range(m.nth):
            at = text.find(old, at + 1)
            if at < 0:
                break
        else:
            return text[:at] + new + text[at + len(old):]
    raise ValueError(f"{m.id}: {m.old!r} does not occur {m.nth} time(s) in {m.file}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", default="", help="comma-separated mutant ids")
    ap.add_argument("--timeout", type=float, default=480.0, help="seconds per mutant (default 480)")
    ap.add_argument("--check", action="store_true", help="only check that the mutants apply")
    ap.add_argument("--json", default="", help="write the results to this JSON file")
    args = ap.parse_args()
    todo = [m for m in MUTANTS if not args.only or m.id in args.only.split(",")]
    stale = []
    for m in todo:
        try:
            apply(m, (ROOT / m.file).read_text())
        except ValueError as exc:
            stale.append(str(exc))
    for s in stale:
        print("stale:", s)
    if args.check:
        print(f"{len(todo) - len(stale)} of {len(todo)} mutants apply")
        return 1 if stale else 0
    with tempfile.TemporaryDirectory(prefix="pidplus-mutation-") as tmp:
        copy = Path(tmp)
        _copy_tree(copy)
        env = dict(os.environ)
        env["PYTHONPATH"] = str(copy / "src")
        cache = copy / "cache"
        (cache / "kernels").mkdir(parents=True)
        user = _kernel_cache()
        if user is not None and user.is_dir():  # warm specialised kernels (numba's cache kept valid)
            shutil.copytree(user, cache / "kernels", dirs_exist_ok=True)
        env["PIDPLUS_CACHE"] = str(cache)
        areas = sorted({m.area for m in todo})
        results: list[dict[str, object]] = []
        for a in areas:
            status, dt, out = _pytest(copy, AREAS[a], 3 * args.timeout, env)
            print(f"baseline {a}: {status} in {dt:.0f} s", flush=True)
            if status != "survived":
                print(out[-3000:])
                print(f"the unmutated tests of {a} do not pass: fix that first")
                return 2
        for m in todo:
            path = copy / m.file
            text = path.read_text()
            try:
                mutated = apply(m, text)
            except ValueError:
                results.append({"id": m.id, "area": m.area, "what": m.what, "status": "stale"})
                continue
            st = path.stat()
            saved = {f: f.read_bytes() for f in _numba_files(path)}
            path.write_text(mutated)
            os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))  # a stamp of its own
            try:
                status, dt, out = _pytest(copy, AREAS[m.area], args.timeout, env)
            finally:
                path.write_text(text)
                os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
                for f in _numba_files(path):
                    f.unlink()
                for f, data in saved.items():
                    f.write_bytes(data)
            test = _first_failure(out) if status == "killed" else ""
            results.append({"id": m.id, "area": m.area, "what": m.what, "status": status,
                            "seconds": round(dt, 1), "caught_by": test})
            print(f"{m.id:4s} {m.area:10s} {status:8s} {dt:6.0f} s  {test or m.what}", flush=True)
    done = [r for r in results if r["status"] != "stale"]
    killed = [r for r in done if r["status"] in ("killed", "timeout")]
    print(f"\nscore: {len(killed)} of {len(done)} killed"
          f" ({sum(r['status'] == 'timeout' for r in done)} by timeout); stale: {len(results) - len(done)}")
    for r in done:
        if r["status"] == "survived":
            print(f"survivor {r['id']}: {r['what']}")
    if args.json:
        Path(args.json).write_text(json.dumps({"results": results, "load": os.getloadavg()}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
