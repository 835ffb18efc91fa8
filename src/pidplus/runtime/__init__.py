"""The runtime layer: the per-sample SDP-PID+ controller (scalar and batch)."""

from pidplus.runtime._controller import (
    SIGNAL_MAX,
    STRUCTURES,
    BatchSDPPIDPlus,
    GainPlan,
    SDPPIDPlus,
    back_calculate,
    difference,
    initial_state,
    law,
    limit,
    state_vector,
)

__all__ = [
    "SIGNAL_MAX",
    "STRUCTURES",
    "BatchSDPPIDPlus",
    "GainPlan",
    "SDPPIDPlus",
    "back_calculate",
    "difference",
    "initial_state",
    "law",
    "limit",
    "state_vector",
]
