"""The model layer: SDP transfer functions (Eqs. 1-4), parameter expressions and signal histories.

* :mod:`pidplus.model.expr` - the one whitelist interpreter of parameter expressions.
* :class:`SDPModel` / :class:`Param` - the SDP-TF model and its parameters; model files (TOML).
"""

from pidplus.model._history import LagBuffer
from pidplus.model._model import Param, ParamSpec, SDPModel
from pidplus.model.expr import Expr, ExprError, parse

__all__ = ["Expr", "ExprError", "LagBuffer", "Param", "ParamSpec", "SDPModel", "parse"]
