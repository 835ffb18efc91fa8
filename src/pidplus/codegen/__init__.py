"""Code generation: the whole per-sample SDP-PID+ law for embedded targets (issue 10).

``generate(ctrl, target, out_dir, **options)`` writes C99 (double, float, or int32 fixed point
with ``word_length=``), IEC 61131-3 Structured Text, an FMI 2.0 co-simulation FMU or the
fixed-point Verilog datapath for an :class:`~pidplus.runtime.SDPPIDPlus`; every target is checked
against ``SDPPIDPlus.step`` (or the bit-true fixed-point model ``FixedController``) in the tests.
See ``docs/codegen.md``.
"""

from pidplus.codegen._fixed import FixedController, envelope_of
from pidplus.codegen._generate import TARGETS, generate

__all__ = ["TARGETS", "FixedController", "envelope_of", "generate"]
