"""CasADi Functions built from the model, one per entry of :data:`.registry.FUNCTIONS`.

Only this module and :mod:`.generate` import CasADi.  The model supplies the expressions;
this module only chooses symbols, substitutes ``p = M(x) xdot`` where an input is a measured
velocity, and wraps the result in ``casadi.Function`` with the registry's port names.
"""

from __future__ import annotations

from bellowpair.model import controller as ctl
from bellowpair.model import plant, stepper
from bellowpair.model.backend import casadi_backend
from bellowpair.model.errors import ModelError
from bellowpair.model.params import param_layout, symbolic_params
from .registry import FUNCTIONS, FunctionSpec, registry_for

__all__ = ["FUNCTION_OPTIONS", "build", "build_all", "functions_of"]

#: Options of every generated Function (pinned: they change the emitted C).
FUNCTION_OPTIONS = {"cse": True}

_LAWS = {"controller": ctl.control_law, "controller_matching": ctl.control_law_matching,
         "controller_printed": ctl.control_law_printed}


def _symbols(spec: FunctionSpec, model):
    import casadi as ca

    syms = {}
    for port in spec.inputs:
        if port.bound == "params":
            syms[port.name] = ca.SX.sym(port.name, len(param_layout(model)))
        else:
            syms[port.name] = ca.SX.sym(port.name)
    return syms


def _pressures(s, n):
    return [s[f"P{j}"] for j in range(1, n + 1)]


def _controller(spec, s, be, model):
    import casadi as ca

    prm = symbolic_params(be, s["params"], model)
    n = plant.n_actuators(prm)
    x, P, F_hat, x_star = s["x"], _pressures(s, n), s["F_hat"], s["x_star"]
    # The model is written in the momentum p; the controller measures the velocity.
    p = be.sym("p")
    U = _LAWS[spec.name](x, p, P, F_hat, x_star, prm, be)
    F_hat_dot = ctl.observer_rate(x, p, P, F_hat, prm, be)
    F_tilde = ctl.force_estimate(F_hat, p, prm)
    outs = ca.substitute([ca.SX(e) for e in (*U, F_hat_dot, F_tilde)], [p],
                         [plant.mass(x, prm, be) * s["xdot"]])
    return list(outs)


def _controller_cocontraction(spec, s, be, model):
    import casadi as ca

    prm = symbolic_params(be, s["params"], model)
    n = plant.n_actuators(prm)
    x, P, F_hat, x_star = s["x"], _pressures(s, n), s["F_hat"], s["x_star"]
    if spec.name == "controller_floor":
        cc = ctl.CoContraction(s["P_floor"], s["k_c"], "floor", s["w"])
    else:
        cc = ctl.CoContraction(s["P_c"], s["k_c"], "mean")
    p = be.sym("p")
    U = ctl.control_law_cocontraction(x, p, P, F_hat, x_star, cc, prm, be)
    F_hat_dot = ctl.observer_rate(x, p, P, F_hat, prm, be)
    F_tilde = ctl.force_estimate(F_hat, p, prm)
    outs = ca.substitute([ca.SX(e) for e in (*U, F_hat_dot, F_tilde)], [p],
                         [plant.mass(x, prm, be) * s["xdot"]])
    return list(outs)


def _plant(spec, s, be, model):
    prm = symbolic_params(be, s["params"], model)
    n = plant.n_actuators(prm)
    U = [s[f"U{j}"] for j in range(1, n + 1)]
    return plant.dynamics(s["x"], s["p"], _pressures(s, n), U, s["F"], prm, be)


def _closed_loop(spec, s, be, model):
    prm = symbolic_params(be, s["params"], model)
    n = plant.n_actuators(prm)
    x, p, P, F_hat = s["x"], s["p"], _pressures(s, n), s["F_hat"]
    U = ctl.control_law(x, p, P, F_hat, s["x_star"], prm, be)
    xdot = p / plant.mass(x, prm, be)
    F = s["F_0"] + s["F_x"] * x + s["F_t"] * be.tanh(s["F_v"] * xdot)
    rates = plant.dynamics(x, p, P, U, F, prm, be)
    return [*rates, ctl.observer_rate(x, p, P, F_hat, prm, be)]


def _geometry(spec, s, be, model):
    prm = symbolic_params(be, s["params"], model)
    x = s["x"]
    return [plant.mass(x, prm, be), *plant.volumes(x, prm, be), *plant.areas(x, prm, be)]


def _stepper_min_jerk(spec, s, be, model):
    return [stepper.stepper_target(s["U"], s["x_s0"], s["t"], s["T_f"], s["S"], be)]


def _stepper_gain(spec, s, be, model):
    return [stepper.stepper_target_gain(s["U"], s["x_s0"], s["k_U"], s["dt"], s["S"], be)]


_BUILDERS = {
    "controller": _controller,
    "controller_matching": _controller,
    "controller_printed": _controller,
    "plant": _plant,
    "closed_loop": _closed_loop,
    "geometry": _geometry,
    "stepper_min_jerk": _stepper_min_jerk,
    "stepper_gain": _stepper_gain,
    "controller_cocontraction": _controller_cocontraction,
    "controller_floor": _controller_cocontraction,
}


def build(spec: FunctionSpec, model=None):
    """The ``casadi.Function`` named ``spec.c_symbol`` with the registry's port names, for
    ``model`` (a :class:`~bellowpair.model.modelfile.ModelFile`; ``None``: the paper's).

    Raises
    ------
    ModelError
        If the model's expressions cannot be built in CasADi (an edit to ``model/`` that
        breaks a derivation, a free symbol, a wrong number of outputs): one line naming the
        function and the cause.
    """
    import casadi as ca

    what = f"building {spec.c_symbol} from model/ in CasADi"
    be = casadi_backend()
    syms = _symbols(spec, model)
    try:
        outs = _BUILDERS[spec.name](spec, syms, be, model)
        if len(outs) != len(spec.outputs):
            raise ModelError(what, f"built {len(outs)} outputs, the registry lists "
                                   f"{len(spec.outputs)}")
        return ca.Function(
            spec.c_symbol,
            [syms[p.name] for p in spec.inputs],
            [ca.SX(o) for o in outs],
            [p.name for p in spec.inputs],
            [p.name for p in spec.outputs],
            dict(FUNCTION_OPTIONS),
        )
    except ModelError:
        raise
    except Exception as exc:
        raise ModelError.wrap(what, exc) from exc


def functions_of(model=None) -> tuple:
    """The registry of ``model``'s generated functions (:func:`.registry.registry_for` of its
    number of actuators; the paper's pair's for ``None``)."""
    return FUNCTIONS if model is None else registry_for(model.n_actuators)


def build_all(model=None):
    """Every registered function of ``model``, in registry order: ``{name: Function}``."""
    return {spec.name: build(spec, model) for spec in functions_of(model)}
