"""CasADi Functions built from the model, one per entry of :data:`.registry.FUNCTIONS`.

Only this module and :mod:`.generate` import CasADi.  The model supplies the expressions;
this module only chooses symbols, substitutes ``p = M(x) xdot`` where an input is a measured
velocity, and wraps the result in ``casadi.Function`` with the registry's port names.
"""

from __future__ import annotations

from bellowpair.model import controller as ctl
from bellowpair.model import cycle, plant, stepper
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


def _generated(name, model):
    """The generated function ``name`` of ``model``, to apply to expressions (inlined): the
    cycle computes the law and Remark 2 with the very graphs of ``bp_controller*`` and
    ``bp_stepper_*``."""
    from .registry import by_name

    return build(by_name(name, functions_of(model)), model)


def _cycle(spec, s, be, model):
    """The host loop's control cycle (:mod:`bellowpair.model.cycle`, in its order)."""
    prm = symbolic_params(be, s["params"], model)
    n = plant.n_actuators(prm)
    law = "shipped" if spec.name == "cycle" else spec.name[len("cycle_"):]
    x, new, started = s["x"], s["new_sample"], s["d_started"]
    # 1. the velocity: a new sample after a previous one updates the estimate
    v_new = cycle.differentiator_step(s["t_src"], x, s["d_t_prev"], s["d_x_prev"], s["d_v_prev"],
                                      s["tau_v"], be)
    xdot = be.if_else(new * started, v_new, s["d_v_prev"])
    d_t = be.if_else(new, s["t_src"], s["d_t_prev"])
    d_x = be.if_else(new, x, s["d_x_prev"])
    # 2. the pressures: relative, low-passed over the measured period (dt > 0)
    dt = s["dt"]
    filtered = dt > 0
    P, P_y, P_u = [], [], []
    for j in range(1, n + 1):
        raw = s[f"P{j}_abs"] - s[f"P{j}_zero"]
        low = be.if_else(s["pf_started"], cycle.lowpass_step(
            raw, s[f"P{j}_y_prev"], s[f"P{j}_u_prev"], dt, s["tau_p"], be), raw)
        y = be.if_else(s["pf_on"], low, raw)
        P.append(be.if_else(filtered, y, raw))
        P_y.append(be.if_else(filtered, y, s[f"P{j}_y_prev"]))
        P_u.append(be.if_else(filtered, raw, s[f"P{j}_u_prev"]))
    # 3. the observer over the measured period, then the law
    F_hat = cycle.observer_step(s["F_hat_prev"], dt, s["F_hat_dot_prev"])
    x_star = s["x_star"]
    law_fn = {"shipped": "controller"}.get(law, f"controller_{law}")
    law_in = [s[name] for name, _unit in ctl.LAW_INPUTS[law]]
    *U, F_hat_dot, F_tilde = _generated(law_fn, model).call(
        [x, xdot, *P, F_hat, x_star, *law_in, s["params"]])
    ok = (cycle.inside(x, s["x_lo"], s["x_hi"], False, be) * cycle.finite(xdot, be)
          * cycle.finite(F_hat, be) * cycle.inside(x_star, s["x_lo"], s["x_hi"], False, be)
          * cycle.finite(F_hat_dot, be) * cycle.finite(F_tilde, be))
    targets, steps, rems, limits = [], [], [], []
    stepper_gain = _generated("stepper_gain", model)  # built once, applied per actuator
    stepper_jerk = _generated("stepper_min_jerk", model)
    for j in range(1, n + 1):
        ok = ok * cycle.inside(P[j - 1], s["P_lo"], s["P_hi"], True, be)
        ok = ok * cycle.finite(U[j - 1], be)
        # 4. Remark 2, in the configured form, from the unrounded commanded position
        last = s[f"steps{j}_prev"]
        x_s0 = (last + s[f"rem{j}_prev"]) / s["steps_per_m"]
        gain, = stepper_gain.call([U[j - 1], x_s0, s["k_U"], s["T"], s["S"]])
        jerk, = stepper_jerk.call([U[j - 1], x_s0, s["T"], 2.0 * s["T"], s["S"]])
        target = be.if_else(s["gain_form"], gain, jerk)
        # 5. whole steps, the remainder carried, the clamps
        new_steps, rem, requested = cycle.round_to_steps(target, last, s["steps_per_m"], be)
        ok = ok * cycle.finite(target, be) * cycle.finite(requested, be)
        out, rem, code = cycle.clamp_steps(new_steps, rem, last, s["min_steps"],
                                           s["max_steps"], s["max_move"], be)
        targets.append(target)
        steps.append(out)
        rems.append(rem)
        limits.append(code)
    return [ok, xdot, d_t, d_x, *P, *P_y, *P_u, F_hat, F_hat_dot, F_tilde, *U, *targets,
            *steps, *rems, *limits]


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
    "cycle": _cycle,
    "cycle_matching": _cycle,
    "cycle_printed": _cycle,
    "cycle_cocontraction": _cycle,
    "cycle_floor": _cycle,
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
