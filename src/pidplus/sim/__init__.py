"""The simulation layer: closed-loop simulation (one loop or a batch), metrics, the paper's plants."""

from pidplus.sim import plants
from pidplus.sim._simulation import BatchResult, SimResult, metrics, simulate, simulate_batch

__all__ = ["BatchResult", "SimResult", "metrics", "plants", "simulate", "simulate_batch"]
