"""The compiled controller, plant and stepper mapping: plain floats in, tuples of floats out.

Thin Python over the extension ``bellowpair._bellowpair``, which is built from the committed
C in ``generated/`` and needs no CasADi.  Each object binds its parameter vector and its
input bounds (the validity envelope) once; the hot path is the bound method ``eval``::

    ctl = Controller(PhysicalParams(), Gains.preset("simulation"))
    U1, U2, F_hat_dot, F_tilde = ctl.eval(x, xdot, P1, P2, F_hat, x_star)

A model file other than the paper's (``model=load_model(path)``, N actuators) runs on its own
extension, built on demand by :func:`bellowpair.extensions.extension_for` (the first time:
CasADi and a C compiler; then neither)::

    ctl = Controller(model=load_model("model/examples/three_on_one_axis.toml"))
    U1, U2, U3, F_hat_dot, F_tilde = ctl.eval(x, xdot, P1, P2, P3, F_hat, x_star)

Inputs outside the envelope or not finite raise :class:`~bellowpair.model.EnvelopeError`
(a ``ValueError``) naming the input, its value and the allowed range.
"""

from __future__ import annotations

import math
import warnings

from bellowpair import _bellowpair
from .extensions import extension_for
from bellowpair.codegen.fingerprint import model_source_hash
from bellowpair.codegen.registry import FUNCTIONS, by_name, registry_for
from bellowpair.model import (GAIN_PRESETS, Envelope, EnvelopeError, EvaluationError, Gains,
                    PhysicalParams, param_vector)
from bellowpair.model.controller import LAWS
from bellowpair.model.errors import ParameterError
from bellowpair.model.params import ModelParams

__all__ = ["CompiledFunction", "Controller", "Cycle", "Plant", "Geometry", "Stepper",
           "StaleExtensionWarning", "MODEL_HASH", "CASADI_VERSION", "resolve_model",
           "extension_for"]

MODEL_HASH = _bellowpair.MODEL_HASH
CASADI_VERSION = _bellowpair.CASADI_VERSION


class StaleExtensionWarning(UserWarning):
    """The extension was generated from a model source other than the installed one."""


if MODEL_HASH != model_source_hash():
    warnings.warn(
        "bellowpair's compiled extension was generated from a different model/codegen source "
        f"(hash {MODEL_HASH[:12]}) than the one installed ({model_source_hash()[:12]}): run "
        "`make generate` and reinstall (`make install`)", StaleExtensionWarning, stacklevel=2)


def resolve_model(phys, model):
    """``(phys, model)`` made consistent: ``model`` ``None`` takes a :class:`ModelParams`'
    own model; default ``phys``: ``PhysicalParams()`` for the paper's pair (``model`` None),
    else ``ModelParams(model)``.

    Raises
    ------
    ParameterError
        ``phys`` a :class:`ModelParams` of another model file than ``model``.
    """
    if model is None and isinstance(phys, ModelParams):
        model = phys.model
    if phys is None:
        phys = PhysicalParams() if model is None else ModelParams(model)
    elif (model is not None and isinstance(phys, ModelParams)
          and phys.model.sha256 != model.sha256):
        raise ParameterError("phys", phys, f"the parameters of model {model.name!r} "
                             f"({model.source}), not of {phys.model.name!r} "
                             f"({phys.model.source})")
    return phys, model


class CompiledFunction:
    """One generated function with bound parameters and envelope-checked inputs.

    Parameters
    ----------
    name : str
        Short name in the registry (``"controller"``, ``"plant"``, ...).
    phys : PhysicalParams or ModelParams, optional
        Physical parameters (SI): by default the paper's (``PhysicalParams()``), or the model
        file's (``ModelParams(model)``) when ``model`` is given.
    gains : Gains, optional
        Tuning gains (the simulation preset by default).
    envelope : Envelope, optional
        Bounds for the inputs (``Envelope.from_params(phys)`` by default).
    model : ModelFile, optional, keyword only
        The model file (:func:`~bellowpair.model.modelfile.load_model`); ``None``: the
        paper's pair (or the model of ``phys`` if that is a :class:`ModelParams`).  Another
        model's extension is built on demand (:func:`bellowpair.extensions.extension_for`).

    Attributes
    ----------
    extension : module
        The compiled extension evaluating it (``bellowpair._bellowpair`` for the paper's).
    model : ModelFile or None
    functions : tuple of FunctionSpec
        The registry of the model (``registry_for(N)``).
    """

    def __init__(self, name: str, phys: PhysicalParams | ModelParams | None = None,
                 gains: Gains | None = None, envelope: Envelope | None = None, *,
                 model=None):
        self.phys, self.model = resolve_model(phys, model)
        self.gains = gains if gains is not None else GAIN_PRESETS["simulation"]
        self.envelope = envelope if envelope is not None else Envelope.from_params(self.phys)
        self.functions = FUNCTIONS if self.model is None else registry_for(
            self.model.n_actuators)
        self.spec = by_name(name, self.functions)
        self.extension = extension_for(self.model)
        bounds = []
        has_params = False
        for port in self.spec.inputs:
            if port.bound == "params":
                has_params = True
                continue
            b = self.envelope.bound(port.bound, port.unit)
            bounds.append((port.name, port.unit, b.low, b.high, b.low_closed, b.high_closed))
        params = param_vector(self.phys, self.gains, self.model) if has_params else None
        self._f = self.extension.Function(name, params, bounds, EnvelopeError, EvaluationError)
        #: The hot path: ``eval(*inputs) -> tuple`` of outputs, in registry order.
        self.eval = self._f.eval
        self.input_names = tuple(p.name for p in self.spec.inputs if p.bound != "params")
        self.output_names = tuple(p.name for p in self.spec.outputs)

    def __call__(self, *inputs) -> tuple:
        return self._f.eval(*inputs)

    def named(self, *inputs, **kw_inputs) -> dict:
        """Evaluate with inputs by position or by name; outputs as ``{name: value}``."""
        if kw_inputs:
            missing = [n for n in self.input_names[len(inputs):] if n not in kw_inputs]
            if missing:
                raise TypeError(f"{self.spec.name}: missing inputs {missing}")
            inputs = inputs + tuple(kw_inputs[n] for n in self.input_names[len(inputs):])
        return dict(zip(self.output_names, self._f.eval(*inputs)))

    @property
    def params(self):
        """The bound runtime parameter vector (``None`` if the function takes none)."""
        return self._f.params


class Controller(CompiledFunction):
    """Observer (9) and control law: ``eval(x, xdot, P1, ..., PN, F_hat, x_star)``
    -> ``(U1, ..., UN, F_hat_dot, F_tilde)`` in m^3/s, N/s, N (the pair: ``N = 2``).

    ``law`` is one of :data:`~bellowpair.model.controller.LAWS`: ``"shipped"`` (default,
    the corrected law that ``make verify`` proves), ``"matching"`` (rows 3-4 of eq. (17) as
    printed), ``"printed"`` (eq. (16) exactly as printed, for reproducing the paper), or a
    co-contraction law, whose ``eval`` takes the null-space target after ``x_star``:
    ``"cocontraction"`` ``(..., x_star, P_c, k_c)`` (the mean pressure to ``P_c`` [Pa] at
    the rate ``k_c`` [1/s]) and ``"floor"`` ``(..., x_star, P_floor, k_c, w)`` (the smooth
    minimum of width ``w`` [Pa] to ``P_floor`` [Pa]).
    """

    FUNCTION_OF_LAW = {"shipped": "controller", "matching": "controller_matching",
                       "printed": "controller_printed",
                       "cocontraction": "controller_cocontraction",
                       "floor": "controller_floor"}

    def __init__(self, phys=None, gains=None, law: str = "shipped", envelope=None, *,
                 model=None):
        _of_law(self, law, phys, gains, envelope, model)
        #: The law's inputs after ``x_star`` (``()``; ``("P_c", "k_c")`` for
        #: ``"cocontraction"``; ``("P_floor", "k_c", "w")`` for ``"floor"``).
        self.law_input_names = self.input_names[self.input_names.index("x_star") + 1:]


class Cycle(CompiledFunction):
    """The host loop's whole control cycle with the law ``law`` (``bp_cycle*``: the
    velocity and pressure filters, the observer over the measured period, the law, Remark
    2 in both forms, whole steps with the remainder carried, the clamps and the envelope
    checks; ``bellowpair.model.cycle``).  Its ports are the registry's
    (``codegen/registry.py``); :class:`bellowpair.firmware_host.cycle.CompiledCycle` drives
    it."""

    FUNCTION_OF_LAW = {"shipped": "cycle", "matching": "cycle_matching",
                       "printed": "cycle_printed", "cocontraction": "cycle_cocontraction",
                       "floor": "cycle_floor"}

    def __init__(self, phys=None, gains=None, law: str = "shipped", envelope=None, *,
                 model=None):
        _of_law(self, law, phys, gains, envelope, model)


def _of_law(function, law: str, phys, gains, envelope, model) -> None:
    """Initialise ``function`` (a :class:`Controller` or a :class:`Cycle`) as its class's
    function of ``law`` (``FUNCTION_OF_LAW``); an unknown law is a ValueError naming the
    laws."""
    if law not in LAWS:
        raise ValueError(f"law = {law!r} is not known: expected one of {sorted(LAWS)}")
    function.law = law
    CompiledFunction.__init__(function, type(function).FUNCTION_OF_LAW[law], phys, gains,
                              envelope, model=model)


class Plant(CompiledFunction):
    """Eq. (7): ``eval(x, p, P1, ..., PN, U1, ..., UN, F)``
    -> ``(xdot, pdot, P1dot, ..., PNdot)`` in m/s, N, Pa/s."""

    def __init__(self, phys=None, envelope=None, *, model=None):
        super().__init__("plant", phys, None, envelope, model=model)


class Geometry(CompiledFunction):
    """``eval(x)`` -> ``(M, V1, ..., VN, A1, ..., AN)`` in kg, m^3, m^2."""

    def __init__(self, phys=None, envelope=None, *, model=None):
        super().__init__("geometry", phys, None, envelope, model=model)


class Stepper:
    """Remark 2's mapping from a flow rate to the next plunger target (positions in m)."""

    def __init__(self):
        self._min_jerk = CompiledFunction("stepper_min_jerk")
        self._gain = CompiledFunction("stepper_gain")

    def min_jerk(self, U: float, x_s0: float, t: float, T_f: float, S: float) -> float:
        """Target whose minimum-jerk trajectory (duration ``T_f``) delivers ``U`` at ``t``."""
        # A bad T_f itself is named by the extension; here only the relation t < T_f.
        if math.isfinite(T_f) and T_f > 0 and not t < T_f:
            raise EnvelopeError("t", float(t), 0.0, float(T_f), "s")
        return self._min_jerk.eval(U, x_s0, t, T_f, S)[0]

    def min_jerk_2dt(self, U: float, x_s0: float, dt: float, S: float) -> float:
        """Remark 2's digital form, ``t = dt``, ``T_f = 2 dt``."""
        return self._min_jerk.eval(U, x_s0, dt, 2.0 * dt, S)[0]

    def gain(self, U: float, x_s0: float, k_U: float, dt: float, S: float) -> float:
        """The experiments' form: ``x_s0 + k_U * (Remark 2 increment, T_f = 2 dt)``."""
        return self._gain.eval(U, x_s0, k_U, dt, S)[0]
