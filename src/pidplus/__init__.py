"""pidplus: SDP-PID+ control on a non-minimal state space, from data to a running controller.

The pipeline (see ``docs/architecture.md``): data -> :mod:`pidplus.ident` -> :class:`SDPModel` ->
:func:`nmss` -> :mod:`pidplus.control` (:func:`lq`, :func:`place`) -> :class:`SDPPIDPlus` ->
:func:`simulate` / runtime I/O.
"""

from pidplus.control import (
    LQ,
    NMSS,
    LQResult,
    Poles,
    controllable,
    incremental_coefficients,
    incremental_u,
    lq,
    lq_gain,
    named_gains,
    nmss,
    place,
    state_names,
)
from pidplus.errors import DataError, DesignError, ModelError, PidplusError
from pidplus.model import ExprError, SDPModel, parse
from pidplus.runtime import BatchSDPPIDPlus, SDPPIDPlus
from pidplus.sim import BatchResult, SimResult, metrics, plants, simulate, simulate_batch

__version__ = "0.1.0"

# the evaluation layer sits at the end of the pipeline (baselines, dask): imported on first use
_LAZY = {
    "compare": ("evaluation._comparison", "compare"),
    "robustness": ("evaluation._montecarlo", "robustness"),
    "baselines": ("evaluation.baselines", None),
    "ident": ("ident", None),
    "tune": ("evaluation._tune", "tune"),
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        mod = importlib.import_module(f".{module}", __name__)
        return mod if attr is None else getattr(mod, attr)
    raise AttributeError(f"module 'pidplus' has no attribute {name!r}")

__all__ = [
    "LQ",
    "NMSS",
    "BatchResult",
    "BatchSDPPIDPlus",
    "DataError",
    "DesignError",
    "ModelError",
    "PidplusError",
    "ExprError",
    "LQResult",
    "Poles",
    "SDPModel",
    "SDPPIDPlus",
    "SimResult",
    "compare",
    "controllable",
    "incremental_coefficients",
    "incremental_u",
    "lq",
    "lq_gain",
    "metrics",
    "named_gains",
    "nmss",
    "parse",
    "place",
    "plants",
    "robustness",
    "simulate",
    "simulate_batch",
    "state_names",
]
