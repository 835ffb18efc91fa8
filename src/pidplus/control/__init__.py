"""The control layer: from an SDP-TF model to the SDP-PID+ gains.

NMSS form (Table 1), controllability, LQ (Section 3.3.1) and pole placement (Section 3.3.2),
named PID+ gains, the design specifications and the gain schedule; the multivariable NMSS with
measured inputs and its LQ design (``mimo_nmss``, ``mimo_lq``, ``mimo_design``, ``mimo_gain``).
"""

from pidplus.control._controllability import (
    controllable,
    controllable_pair,
    mimo_controllable,
    sylvester,
)
from pidplus.control._gains import (
    from_incremental,
    from_named,
    gain_name,
    incremental_coefficients,
    incremental_u,
    named_gains,
)
from pidplus.control._local import (
    GAIN_TOL,
    POLE_TOL,
    LocalModel,
    Relevance,
    RelevanceRow,
    identified_model,
    local_model,
    relevance,
)
from pidplus.control._lq import LQResult, input_weight, lq, lq_gain, riccati_step, weight_matrix
from pidplus.control._margins import (
    frozen_points,
    loop_ss,
    loop_tf,
    modulus_margin,
    sensitivity_peak,
    stable_tf,
)
from pidplus.control._mimo import (
    K_MAX_MIMO,
    MIMOLQResult,
    mimo_design,
    mimo_gain,
    mimo_lq,
    mimo_weights,
)
from pidplus.control._nmss import FORMS, MIMONMSS, NMSS, mimo_nmss, nmss, resolve_form, state_names
from pidplus.control._place import acker, desired_polynomial, place
from pidplus.control._schedule import K_MAX, KINDS, GainSchedule, MarginSchedule, margin_schedule
from pidplus.control._specs import LQ, Poles, WeightSchedule, grouped_weights

__all__ = [
    "GAIN_TOL",
    "POLE_TOL",
    "LocalModel",
    "Relevance",
    "RelevanceRow",
    "identified_model",
    "local_model",
    "relevance",
    "frozen_points",
    "loop_ss",
    "loop_tf",
    "modulus_margin",
    "sensitivity_peak",
    "stable_tf",
    "K_MAX",
    "KINDS",
    "GainSchedule",
    "MarginSchedule",
    "margin_schedule",
    "WeightSchedule",
    "FORMS",
    "NMSS",
    "controllable",
    "controllable_pair",
    "mimo_controllable",
    "MIMONMSS",
    "mimo_nmss",
    "K_MAX_MIMO",
    "MIMOLQResult",
    "mimo_design",
    "mimo_gain",
    "mimo_lq",
    "mimo_weights",
    "input_weight",
    "nmss",
    "resolve_form",
    "state_names",
    "sylvester",
    "LQ",
    "LQResult",
    "Poles",
    "acker",
    "desired_polynomial",
    "from_incremental",
    "from_named",
    "grouped_weights",
    "gain_name",
    "incremental_coefficients",
    "incremental_u",
    "lq",
    "lq_gain",
    "named_gains",
    "place",
    "riccati_step",
    "weight_matrix",
]
