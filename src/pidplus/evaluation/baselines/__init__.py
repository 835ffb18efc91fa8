"""Conventional PID baselines: the controller, its classical tuning rules, and plant experiments.

For multivariable plants: decentralised PI, paired by the RGA and detuned by BLT (``_blt``).

The experiments (open-loop step test, relay test) are those an engineer runs on site to tune it.

See ``docs/baselines.md``.
"""

from pidplus.evaluation.baselines._blt import (
    BLTResult,
    DecentralisedPI,
    biggest_log_modulus,
    blt,
    rga_pairing,
    ultimate_point,
)
from pidplus.evaluation.baselines._experiments import (
    FOPDT,
    Plant,
    RelayTest,
    RelayTestError,
    StepTest,
    fopdt_from_step,
    relay_test,
    step_test,
)
from pidplus.evaluation.baselines._pid import PID, ReferencePID
from pidplus.evaluation.baselines._tuning import (
    RULES,
    TuneResult,
    Tuning,
    chr_load,
    chr_setpoint,
    tune,
    tuning_rule,
    zn_step,
    zn_ultimate,
)

__all__ = [
    "BLTResult",
    "DecentralisedPI",
    "FOPDT",
    "PID",
    "ReferencePID",
    "RULES",
    "Plant",
    "RelayTest",
    "RelayTestError",
    "StepTest",
    "biggest_log_modulus",
    "blt",
    "TuneResult",
    "Tuning",
    "chr_load",
    "chr_setpoint",
    "fopdt_from_step",
    "relay_test",
    "rga_pairing",
    "step_test",
    "tune",
    "tuning_rule",
    "ultimate_point",
    "zn_step",
    "zn_ultimate",
]
