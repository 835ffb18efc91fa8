"""Code generation: the whole per-sample SDP-PID+ law for embedded targets (issue 10).

``generate(ctrl, target, out_dir, **options)`` writes C99 (double/float), IEC 61131-3 Structured
Text or an FMI 2.0 co-simulation FMU for an :class:`~pidplus.runtime.SDPPIDPlus`; see
``docs/codegen.md``.
"""

from pidplus.codegen._generate import TARGETS, generate

__all__ = ["TARGETS", "generate"]
