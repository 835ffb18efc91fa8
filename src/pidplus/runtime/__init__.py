"""The runtime layer: the per-sample SDP-PID+ controller (scalar and batch)."""

from pidplus.runtime._controller import BatchSDPPIDPlus, GainPlan, SDPPIDPlus

__all__ = ["BatchSDPPIDPlus", "GainPlan", "SDPPIDPlus"]
