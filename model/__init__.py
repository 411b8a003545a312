"""The symbolic model of the paper: plant (eqs. 1-7), observer and controller (eqs. 8-17),
stepper mapping (Remark 2), parameters and validity envelope.

The model is a symbolic container: it never generates code.  Each equation is a function of
its inputs and of a backend (:mod:`.backend`), so it evaluates on CasADi and sympy symbols.
"""

from .envelope import Bound, Envelope
from .errors import EnvelopeError, EvaluationError, ModelError, ParameterError, SimulationError
from .params import GAIN_PRESETS, PARAM_LAYOUT, Gains, PhysicalParams, param_vector

__all__ = [
    "Bound",
    "Envelope",
    "EnvelopeError",
    "EvaluationError",
    "ModelError",
    "ParameterError",
    "SimulationError",
    "GAIN_PRESETS",
    "PARAM_LAYOUT",
    "Gains",
    "PhysicalParams",
    "param_vector",
]
