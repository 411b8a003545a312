"""The registry of generated functions: names, C symbols, ports, units and envelope bounds.

Plain data, no CasADi: the runtime (:mod:`bellowpair.compiled`) reads the same registry to
check inputs against the envelope and to name outputs, in environments without CasADi.
One naming pattern: function ``NAME`` is the C symbol ``bp_NAME``.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Port", "FunctionSpec", "FUNCTIONS", "registry_for", "by_name", "C_PREFIX",
           "GEN_BASENAME"]

C_PREFIX = "bp_"
GEN_BASENAME = "bellowpair_gen"


@dataclass(frozen=True)
class Port:
    """One input or output of a generated function.

    ``bound`` is an envelope kind (see :meth:`bellowpair.model.Envelope.bound`): ``"x"``,
    ``"pressure"``, ``"finite"``, ``"positive"``, or ``"params"`` for the runtime parameter
    vector (size ``len(PARAM_LAYOUT)``).
    """

    name: str
    unit: str
    bound: str = "finite"
    doc: str = ""


@dataclass(frozen=True)
class FunctionSpec:
    name: str
    doc: str
    inputs: tuple
    outputs: tuple

    @property
    def c_symbol(self) -> str:
        return C_PREFIX + self.name


_PARAMS = Port("params", "mixed (see param_layout)", "params", "runtime parameter vector")


def _each(n, name, unit, bound, doc):
    return tuple(Port(f"{name}{j}", unit, bound, doc.format(j=j)) for j in range(1, n + 1))


def registry_for(n: int) -> tuple:
    """The generated functions of a model of ``n >= 1`` actuators, in registry order.

    Ports named per actuator are numbered from 1 in the model file's order: ``P1 ... Pn``,
    ``U1 ... Un``, ``V1 ... Vn``, ``A1 ... An`` (so the paper's pair, ``n = 2``, keeps its
    names).
    """
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ValueError(f"n = {n!r}: expected an integer number of actuators >= 1")
    pressures = _each(n, "P", "Pa", "pressure", "relative pressure in actuator {j}")
    flows = _each(n, "U", "m^3/s", "finite", "flow rate into actuator {j}")
    plant_state_in = (Port("x", "m", "x", "position"),
                      Port("p", "kg*m/s", "finite", "momentum M xdot")) + pressures
    plant_rates_out = (Port("xdot", "m/s"), Port("pdot", "N")) + tuple(
        Port(f"P{j}dot", "Pa/s") for j in range(1, n + 1))
    controller_in = (
        Port("x", "m", "x", "measured position"),
        Port("xdot", "m/s", "finite", "measured velocity"),
        *pressures,
        Port("F_hat", "N", "finite", "observer state of eq. (9)"),
        Port("x_star", "m", "x", "setpoint"),
        _PARAMS,
    )
    controller_out = tuple(Port(p.name, p.unit, doc=p.doc) for p in flows) + (
        Port("F_hat_dot", "N/s", doc="time derivative of the observer state, eq. (9)"),
        Port("F_tilde", "N", doc="force estimate F_hat + beta"),
    )
    rows = "rows 3-4" if n == 2 else "the pressure rows"
    gain_c = Port("k_c", "1/s", "positive", "decay rate of the null-space coordinates")
    cocontraction_in = controller_in[:-1] + (
        Port("P_c", "Pa", "pressure", "setpoint of the mean pressure (the common mode)"),
        gain_c, _PARAMS)
    floor_in = controller_in[:-1] + (
        Port("P_floor", "Pa", "pressure", "setpoint of the pressures' smooth minimum"),
        gain_c,
        Port("w", "Pa", "positive", "width of the smooth minimum"), _PARAMS)
    return (
        FunctionSpec(
            "controller",
            "Observer (9) and the shipped energy-shaping law: solved from the corrected closed "
            "loop (eq. (13) with the observer feed-forward the verifier requires).",
            controller_in, controller_out,
        ),
        FunctionSpec(
            "controller_matching",
            f"Observer (9) and the law solved from {rows} of the matching equations (17) as "
            "printed (no observer feed-forward).",
            controller_in, controller_out,
        ),
        FunctionSpec(
            "controller_printed",
            "Observer (9) and the control law of eq. (16) exactly as printed (reproduction "
            "only).",
            controller_in, controller_out,
        ),
        FunctionSpec(
            "plant",
            "Port-Hamiltonian plant, eq. (7), with an external force input.",
            plant_state_in + flows + (
                Port("F", "N", "finite", "external force (acts in -x)"),
                _PARAMS,
            ),
            plant_rates_out,
        ),
        FunctionSpec(
            "closed_loop",
            "Plant (7) with the shipped controller and observer (9): the closed-loop vector "
            "field, external force F = F_0 + F_x x + F_t tanh(F_v xdot).",
            plant_state_in + (
                Port("F_hat", "N", "finite", "observer state"),
                Port("x_star", "m", "x", "setpoint"),
                Port("F_0", "N", "finite", "constant force (a hanging mass: m g)"),
                Port("F_x", "N/m", "finite", "spring rate of the force"),
                Port("F_t", "N", "finite", "amplitude of the tanh (friction-like) term"),
                Port("F_v", "s/m", "finite", "velocity scale of the tanh term"),
                _PARAMS,
            ),
            plant_rates_out + (Port("F_hat_dot", "N/s"),),
        ),
        FunctionSpec(
            "geometry",
            "Volumes (3), areas A_j = dV_j/dx and mass (5) at a position.",
            (Port("x", "m", "x", "position"), _PARAMS),
            (Port("M", "kg"),)
            + tuple(Port(f"V{j}", "m^3") for j in range(1, n + 1))
            + tuple(Port(f"A{j}", "m^2") for j in range(1, n + 1)),
        ),
        FunctionSpec(
            "stepper_min_jerk",
            "Remark 2: plunger target whose minimum-jerk trajectory delivers U at time t.",
            (
                Port("U", "m^3/s", "finite", "flow rate"),
                Port("x_s0", "m", "finite", "plunger position now"),
                Port("t", "s", "positive", "time into the trajectory (dt in a digital loop)"),
                Port("T_f", "s", "positive", "trajectory duration (t < T_f)"),
                Port("S", "m^2", "positive", "syringe cross-section"),
            ),
            (Port("x_s_star", "m"),),
        ),
        FunctionSpec(
            "stepper_gain",
            "Section IV-B: x_s* = x_s0 + k_U * (Remark 2 increment for t = dt, T_f = 2 dt).",
            (
                Port("U", "m^3/s", "finite", "flow rate"),
                Port("x_s0", "m", "finite", "plunger position now"),
                Port("k_U", "1", "finite", "dimensionless gain (6 in the experiments)"),
                Port("dt", "s", "positive", "sampling interval"),
                Port("S", "m^2", "positive", "syringe cross-section"),
            ),
            (Port("x_s_star", "m"),),
        ),
        FunctionSpec(
            "controller_cocontraction",
            "Observer (9) and the co-contraction law: the shipped law's force dynamics, and "
            "the pressures' null space driven to a point (the mean pressure to P_c).",
            cocontraction_in, controller_out,
        ),
        FunctionSpec(
            "controller_floor",
            "Observer (9) and the floor law: the shipped law's force dynamics, and the "
            "pressures' smooth minimum driven to P_floor (every pressure above it).",
            floor_in, controller_out,
        ),
    ) + tuple(_cycle_spec(n, law, law_in) for law, law_in in (
        ("shipped", ()), ("matching", ()), ("printed", ()),
        ("cocontraction", cocontraction_in[-3:-1]), ("floor", floor_in[-4:-1])))


def _cycle_spec(n: int, law: str, law_inputs: tuple) -> FunctionSpec:
    """The host loop's whole control cycle for ``law`` (``model/cycle.py``): every input
    only finite (the envelope is checked inside, on what the law reads: output ``ok``)."""
    f = lambda name, unit, doc: Port(name, unit, "finite", doc)  # noqa: E731
    each = lambda fmt, unit, doc: tuple(  # noqa: E731
        f(fmt.format(j=j), unit, doc.format(j=j)) for j in range(1, n + 1))
    inputs = (
        f("x", "m", "the position source's newest sample"),
        f("t_src", "s", "its timestamp (the source's clock)"),
        f("new_sample", "1", "1 if that sample is newer than the last one differentiated"),
        f("d_started", "1", "1 if the differentiator has a previous sample"),
        f("d_t_prev", "s", "the differentiator's previous sample time"),
        f("d_x_prev", "m", "the differentiator's previous sample"),
        f("d_v_prev", "m/s", "the differentiator's last velocity estimate"),
        f("tau_v", "s", "the velocity filter's time constant"),
        *each("P{j}_abs", "Pa", "pump {j}'s latest absolute pressure"),
        *each("P{j}_zero", "Pa", "its zero offset"),
        *each("P{j}_y_prev", "Pa", "pressure filter {j}'s last output"),
        *each("P{j}_u_prev", "Pa", "pressure filter {j}'s last input"),
        f("pf_started", "1", "1 if the pressure filters have a previous sample"),
        f("pf_on", "1", "1 for the low-pass, 0 for no pressure filter"),
        f("tau_p", "s", "the pressure filter's time constant (any value when off)"),
        f("dt", "s", "the measured period since the previous cycle (0: the run's first)"),
        f("F_hat_prev", "N", "the observer's state after the previous cycle"),
        f("F_hat_dot_prev", "N/s", "its derivative computed in the previous cycle"),
        f("x_star", "m", "the setpoint"),
        *(Port(p.name, p.unit, "finite", p.doc) for p in law_inputs),
        *each("steps{j}_prev", "steps", "pump {j}'s last whole-step target"),
        *each("rem{j}_prev", "steps", "its carried remainder"),
        f("gain_form", "1", "1: the experiments' k_U form of Remark 2; 0: minimum jerk, 2 dt"),
        f("k_U", "1", "the k_U form's gain"),
        f("T", "s", "the loop's nominal period (Remark 2's dt)"),
        f("S", "m^2", "syringe cross-section"),
        f("steps_per_m", "steps/m", "plunger steps per metre"),
        f("min_steps", "steps", "the firmware's lowest target"),
        f("max_steps", "steps", "the firmware's highest target"),
        f("max_move", "steps", "the board's largest move per cycle"),
        f("x_lo", "m", "the envelope's position bound (open)"),
        f("x_hi", "m", "the envelope's position bound (open)"),
        f("P_lo", "Pa", "the envelope's pressure bound (closed)"),
        f("P_hi", "Pa", "the envelope's pressure bound (closed)"),
        _PARAMS,
    )
    out = lambda name, unit, doc="": Port(name, unit, "finite", doc)  # noqa: E731
    outputs = (
        out("ok", "1", "1 if every quantity the law read was inside the envelope and every "
                       "output is finite; 0: the caller's reference path decides"),
        out("xdot", "m/s", "the velocity estimate"),
        out("d_t", "s"), out("d_x", "m"),
        *(out(f"P{j}", "Pa", "the pressure the law read") for j in range(1, n + 1)),
        *(out(f"P{j}_y", "Pa") for j in range(1, n + 1)),
        *(out(f"P{j}_u", "Pa") for j in range(1, n + 1)),
        out("F_hat", "N"), out("F_hat_dot", "N/s"), out("F_tilde", "N"),
        *(out(f"U{j}", "m^3/s") for j in range(1, n + 1)),
        *(out(f"target{j}", "m", "Remark 2's unrounded plunger target") for j in range(1, n + 1)),
        *(out(f"steps{j}", "steps") for j in range(1, n + 1)),
        *(out(f"rem{j}", "steps") for j in range(1, n + 1)),
        *(out(f"limit{j}", "1", "0 none, 1 max_move, 2 min_steps, 3 max_steps")
          for j in range(1, n + 1)),
    )
    name = "cycle" if law == "shipped" else f"cycle_{law}"
    return FunctionSpec(
        name, f"The host loop's control cycle with the {law} law: the filtered "
        "differentiator, the pressure filters, the observer over the measured period, the "
        "law, Remark 2 in both forms, whole steps with the remainder carried, the clamps "
        "and the envelope checks (model/cycle.py).", inputs, outputs)


#: The paper's pair's registry (what ``generated/`` holds).
FUNCTIONS = registry_for(2)


def by_name(name: str, functions: tuple = FUNCTIONS) -> FunctionSpec:
    """The spec of a generated function by its short name (``"controller"``, ...) in
    ``functions`` (a :func:`registry_for`; the pair's by default)."""
    for spec in functions:
        if spec.name == name:
            return spec
    raise KeyError(f"generated function {name!r} is not known: expected one of "
                   f"{[s.name for s in functions]}")
