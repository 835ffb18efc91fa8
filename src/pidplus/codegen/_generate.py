"""``pidplus.codegen.generate``: one entry point for every target."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pidplus.codegen._c import generate_c
from pidplus.codegen._spec import spec_of
from pidplus.errors import ConfigError

__all__ = ["generate", "TARGETS"]

TARGETS = ("c", "st", "fmu")


def generate(ctrl: Any, target: str, out_dir: str | Path, *, name: str = "pidplus",
             real: str = "double", riccati_iter: int | None = None) -> list[Path]:
    """Generate code for the controller ``ctrl`` and write it into ``out_dir``.

    Parameters
    ----------
    ctrl : SDPPIDPlus
        The controller; its model, design, limits, rate limit and operating point are embedded.
    target : {"c", "st", "fmu"}
        C99 header + source, a Structured Text FUNCTION_BLOCK, or an FMI 2.0 co-simulation FMU
        (built with the system C compiler).
    out_dir : path
        Created if missing; files are written only after every file was generated.
    name : str
        Identifier prefix of the generated functions / the function-block name.
    real : {"double", "float"}
        Scalar type (``LREAL``/``REAL`` in ST).
    riccati_iter : int, optional
        See :func:`pidplus.codegen._spec.spec_of`.

    Returns
    -------
    list of Path
        The files written.
    """
    if target not in TARGETS:
        raise ConfigError(f"unknown target {target!r}; use one of {', '.join(TARGETS)}")
    if real not in ("double", "float"):
        raise ConfigError(f"real must be 'double' or 'float', got {real!r}")
    sp = spec_of(ctrl, name, riccati_iter=riccati_iter)
    out = Path(out_dir)
    if target == "c":
        files: dict[str, str | bytes] = dict(generate_c(sp, real))
    elif target == "st":
        from pidplus.codegen._st import generate_st

        files = dict(generate_st(sp, real))
    else:
        from pidplus.codegen._fmu import build_fmu

        files = {f"{name}.fmu": build_fmu(sp, ctrl)}
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for fname, text in files.items():
        path = out / fname
        if isinstance(text, bytes):
            path.write_bytes(text)
        else:
            path.write_text(text)
        written.append(path)
    return written
