"""``pidplus.codegen.generate``: one entry point for every target."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pidplus.codegen._c import generate_c
from pidplus.codegen._spec import spec_of
from pidplus.errors import ConfigError

__all__ = ["generate", "TARGETS"]

TARGETS = ("c", "st", "plcopen", "fmu", "verilog")


def generate(ctrl: Any, target: str, out_dir: str | Path, *, name: str = "pidplus",
             real: str = "double", riccati_iter: int | None = None, word_length: int | None = None,
             runs: list | None = None, y_range: tuple[float, float] | None = None) -> list[Path]:
    """Generate code for the controller ``ctrl`` and write it into ``out_dir``.

    Parameters
    ----------
    ctrl : SDPPIDPlus
        The controller; its model, design, limits, rate limit and operating point are embedded.
    target : {"c", "st", "plcopen", "fmu", "verilog"}
        C99 header + source, a Structured Text FUNCTION_BLOCK, the same POUs as PLCopen TC6 XML
        v2.01 (TwinCAT / CODESYS / OpenPLC project exchange), an FMI 2.0 co-simulation FMU
        (built with the system C compiler), or the fixed-point Verilog datapath.
    out_dir : path
        Created if missing; files are written only after every file was generated.
    name : str
        Identifier prefix of the generated functions / the function-block name.
    real : {"double", "float"}
        Scalar type (``LREAL``/``REAL`` in ST).
    riccati_iter : int, optional
        See :func:`pidplus.codegen._spec.spec_of`.
    word_length : int, optional
        Fixed point: with ``target="c"`` the int32 fixed-point C of that word length; required
        for ``"verilog"`` (default 24 there).
    runs : list of (r, y_measured), optional
        Closed-loop records of the operating envelope for the word-length analysis (fixed point
        and Verilog; see :func:`pidplus.codegen._fixed.envelope_of`): the formats then also cover
        twice the envelope.  Without runs the formats come from the accepted box alone.
    y_range : (lo, hi), optional
        Fixed point and Verilog: the accepted reading/setpoint range (default: the controller's
        ``y_range``, else the model's bounds of y, else the envelope of ``runs`` widened); readings
        outside it are rejected, as ``SDPPIDPlus(y_range=...)`` does (docs/codegen.md).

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
    files: dict[str, str | bytes]
    if target == "verilog" or word_length is not None:
        from pidplus.codegen._fixed import FixedController, envelope_of, generate_c_fixed

        fx = FixedController(ctrl, int(word_length or 24), envelope_of(ctrl, runs) if runs else None,
                             y_range=y_range)
        if target == "verilog":
            from pidplus.codegen._verilog import generate_verilog

            files = {f"{name}.v": generate_verilog(fx, name)}
        elif target == "c":
            files = dict(generate_c_fixed(fx, name))
        else:
            raise ConfigError(f"word_length applies to the c and verilog targets, not {target!r}")
    elif target == "c":
        files = dict(generate_c(sp, real))
    elif target == "st":
        from pidplus.codegen._st import generate_st

        files = dict(generate_st(sp, real))
    elif target == "plcopen":
        from pidplus.codegen._plcopen import generate_plcopen

        files = dict(generate_plcopen(sp, real))
    elif target == "fmu":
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
