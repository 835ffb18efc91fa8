"""Compile generated C with the system compiler and drive it through ctypes (tests, bench, FMU).

The build runs ``cc -std=c99 -Wall -Wextra -Werror -pedantic`` (the issue's flags) plus
``-O2 -fPIC -ffp-contract=off`` into a shared library in a directory the caller chooses (a
temporary one in the tests); nothing is written into the source tree.
"""

from __future__ import annotations

import ctypes
import shutil
import subprocess
from pathlib import Path
from typing import Any

from pidplus.errors import ConfigError

__all__ = ["CFLAGS", "compiler", "build_shared", "CController"]

CFLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2", "-fPIC", "-ffp-contract=off"]


def compiler() -> str | None:
    """Return the system C compiler (``cc`` or ``gcc``), or None."""
    return shutil.which("cc") or shutil.which("gcc")


def build_shared(sources: list[Path], out: Path, extra: list[str] | None = None) -> Path:
    """Compile ``sources`` into the shared library ``out`` (raises ConfigError with the compiler log)."""
    cc = compiler()
    if cc is None:
        raise ConfigError("no C compiler found (cc/gcc): install gcc to build generated C")
    cmd = [cc, *CFLAGS, "-shared", "-o", str(out), *map(str, sources), "-lm", *(extra or [])]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    if res.returncode != 0:
        raise ConfigError(f"compiling {[s.name for s in sources]} failed: {res.stderr.strip()[:2000]}")
    return out


class CController:
    """A compiled generated controller with the ``SDPPIDPlus`` calling convention (ctypes).

    ``step(r, y)``, ``reset()``, ``set_manual(u)``, ``set_auto()``, ``k`` and the counters, so
    :func:`pidplus.simulate` and the equivalence tests can drive it like the Python controller.
    """

    def __init__(self, lib_path: Path, name: str, real: str, u0: float, y0: float, dt: float = 1.0) -> None:
        self.lib = ctypes.CDLL(str(lib_path))
        self.name, self.dt = name, dt
        t = ctypes.c_double if real == "double" else ctypes.c_float
        self._t = t
        L = self.lib
        L[f"{name}_state_size"].restype = ctypes.c_ulong
        self._buf = ctypes.create_string_buffer(int(L[f"{name}_state_size"]()) + 16)
        self._s = ctypes.cast(self._buf, ctypes.c_void_p)
        def fn(fname: str, res: Any, args: list[Any]) -> Any:
            f = L[f"{name}_{fname}"]
            f.restype, f.argtypes = res, args
            return f

        vp, ci = ctypes.c_void_p, ctypes.c_int
        self._init = fn("init", ci, [vp, t, t])
        self._reset = fn("reset", ci, [vp])
        self._step = fn("step", t, [vp, t, t])
        self._set_manual = fn("set_manual", ci, [vp, t, ci])
        self._set_auto = fn("set_auto", None, [vp])
        self._gain = fn("gain", t, [vp, ci])
        self._x = fn("x", t, [vp, ci])
        self._counter = fn("counter", ctypes.c_long, [vp, ci])
        self.N = 0
        rc = self._init(self._s, u0, y0)
        if rc != 0:
            raise ConfigError(f"{name}_init returned {rc} at u0 = {u0}, y0 = {y0}")
        while not (v := self._gain(self._s, self.N)) != v:  # NaN past the end
            self.N += 1

    def reset(self) -> None:
        rc = self._reset(self._s)
        if rc != 0:
            raise ConfigError(f"{self.name}_reset returned {rc}")

    def step(self, r: float, y: float) -> float:
        return float(self._step(self._s, r, y))

    def set_manual(self, u: float, *, bypass_rate: bool = False) -> None:
        if self._set_manual(self._s, u, int(bool(bypass_rate))) != 0:
            raise ValueError(f"the manual output must be finite (|u| < 1e150), got {u!r}")

    def set_auto(self) -> None:
        self._set_auto(self._s)

    @property
    def k(self) -> list[float]:
        return [float(self._gain(self._s, i)) for i in range(self.N)]

    @property
    def x(self) -> list[float]:
        return [float(self._x(self._s, i)) for i in range(self.N)]

    @property
    def n_uncontrollable(self) -> int:
        return int(self._counter(self._s, 0))

    @property
    def n_nonfinite(self) -> int:
        return int(self._counter(self._s, 1))

    @property
    def n_limited(self) -> int:
        return int(self._counter(self._s, 2))

    @property
    def n_implausible(self) -> int:
        return int(self._counter(self._s, 3))
