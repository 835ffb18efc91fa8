"""Conventional PID baselines: the controller, its classical tuning rules, and plant experiments.

The experiments (open-loop step test, relay test) are those an engineer runs on site to tune it.

See ``docs/baselines.md``.
"""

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
from pidplus.evaluation.baselines._pid import PID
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
    "FOPDT",
    "PID",
    "RULES",
    "Plant",
    "RelayTest",
    "RelayTestError",
    "StepTest",
    "TuneResult",
    "Tuning",
    "chr_load",
    "chr_setpoint",
    "fopdt_from_step",
    "relay_test",
    "step_test",
    "tune",
    "tuning_rule",
    "zn_step",
    "zn_ultimate",
]
