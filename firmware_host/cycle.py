"""The control cycle in generated C: one call per cycle instead of the Python path's
filters, controller, Remark 2 and step rounding.

:class:`CompiledCycle` drives ``bp_cycle`` (or the law's ``bp_cycle_<law>``), which
``codegen`` generates from :mod:`bellowpair.model.cycle` and the law's own functions.  The
Python objects stay the state's owners: each call reads the velocity filter, the pressure
filters, the controller's observer state and the step accumulators, and writes their new
state back, so the loop and the Python path see one state whichever computed the cycle.

Only the ordinary cycle runs in C.  When the C says it is not ordinary (output ``ok`` 0:
something the law read outside the validity envelope, or an output not finite) or an input
is not finite, :meth:`CompiledCycle.step` changes nothing and returns None, and the loop
runs the Python path on the same state, which raises the fault the loop has always raised,
with its message.  The first control cycle (the controller's ``reset``) also runs in
Python.

The two paths give the same doubles: the generated C performs the Python path's operations
in its order (``tests/firmware_host/test_cycle.py`` compares them on recorded runs); the
only freedom is the sign of a zero.
"""

from __future__ import annotations

from bellowpair.model import EnvelopeError, EvaluationError

from .controllers import EnergyShapingController
from .filters import FilteredDifferentiator, LowPass, Passthrough
from .steps import StepAccumulator

__all__ = ["CompiledCycle", "CycleResult"]

#: Stands in for "no limit on the move per cycle" (an accumulator without
#: ``max_move_steps``): larger than any step count, so the firmware's limits decide.
_UNLIMITED_MOVE = 2.0 ** 52


class CycleResult(tuple):
    """One compiled cycle: ``(xdot, P, F_hat, F_tilde, U, steps, clamped)``, with ``P``,
    ``U`` and ``steps`` tuples of N (Pa, m^3/s, whole steps) and ``clamped`` 0 or 1."""

    __slots__ = ()


class CompiledCycle:
    """The generated control cycle bound to one loop's objects.

    Parameters
    ----------
    config : RigConfig
    controller : EnergyShapingController
    velocity : FilteredDifferentiator
    pressure_filters : sequence of LowPass or Passthrough
        One per actuator, in side order.
    accumulators : sequence of StepAccumulator
        One per actuator, ``rounding="remainder"``.

    Use :meth:`for_loop`, which says why a loop cannot use it.
    """

    def __init__(self, config, controller, velocity, pressure_filters, accumulators):
        from bellowpair.compiled import Cycle

        ctl = controller._controller
        self._f = Cycle(ctl.phys, ctl.gains, controller.law, ctl.envelope,
                        model=ctl.model).eval
        self.controller = controller
        self.velocity = velocity
        self.filters = tuple(pressure_filters)
        self.accumulators = tuple(accumulators)
        n = self.n = len(self.accumulators)
        c = config.control
        env = ctl.envelope
        on = not isinstance(self.filters[0], Passthrough)
        acc = self.accumulators[0]
        move = acc.max_move_steps
        law_inputs = tuple(controller.law_inputs)
        self._filter_on = on
        # The inputs, in the registry's order (codegen/registry.py, _cycle_spec); the
        # state's entries are the previous call's outputs, copied in place.
        self._i_P = slice(8, 8 + n)
        self._i_zero = slice(8 + n, 8 + 2 * n)
        self._i_y = slice(8 + 2 * n, 8 + 3 * n)
        self._i_u = slice(8 + 3 * n, 8 + 4 * n)
        k = 8 + 4 * n
        self._i_pf, self._i_dt, self._i_F, self._i_xs = k, k + 3, k + 4, k + 6
        s0 = k + 7 + len(law_inputs)
        self._i_steps = slice(s0, s0 + n)
        self._i_rem = slice(s0 + n, s0 + 2 * n)
        self._args = [0.0] * (s0 + 2 * n) + [
            1.0 if c.stepper_mapping == "gain" else 0.0, c.k_U, config.sample_period_s,
            config.syringe_area_m2, acc.steps_per_m, float(acc.min_steps),
            float(acc.max_steps), _UNLIMITED_MOVE if move is None else float(move),
            env.x.low, env.x.high, env.pressure.low, env.pressure.high]
        a = self._args
        a[7] = velocity.tau_s
        a[k + 1] = 1.0 if on else 0.0
        a[k + 2] = self.filters[0].tau_s if on else 1.0
        a[k + 7:s0] = law_inputs
        # The outputs.
        self._o_P = slice(4, 4 + n)
        self._o_y = slice(4 + n, 4 + 2 * n)
        self._o_u = slice(4 + 2 * n, 4 + 3 * n)
        k = 4 + 3 * n
        self._o_F = k
        self._o_U = slice(k + 3, k + 3 + n)
        self._o_steps = slice(k + 3 + 2 * n, k + 3 + 3 * n)
        self._o_rem = slice(k + 3 + 3 * n, k + 3 + 4 * n)
        self._o_limit = slice(k + 3 + 4 * n, k + 3 + 5 * n)
        self._clamps = [0] * n
        self._loaded = False  # the arguments hold the Python objects' state
        self._ahead = False   # the arguments hold a state the objects have not seen

    @classmethod
    def for_loop(cls, config, controller, velocity, pressure_filters, accumulators):
        """``(CompiledCycle or None, reason)``: the compiled cycle for a loop's objects, or
        None with why the loop runs the Python path (``control.cycle = "python"``, another
        controller, the legacy rounding, a filter of another kind)."""
        if config.control.cycle != "compiled":
            return None, "control.cycle = 'python'"
        if type(controller) is not EnergyShapingController:
            return None, f"the controller {controller.name} runs in Python"
        if type(velocity) is not FilteredDifferentiator:
            return None, "a velocity filter other than FilteredDifferentiator"
        kinds = {type(f) for f in pressure_filters}
        if len(kinds) != 1 or not (kinds <= {Passthrough} or (
                kinds <= {LowPass} and all(f.hold == "linear" and f._initial is None
                                           for f in pressure_filters))):
            return None, "pressure filters other than one linear-hold LowPass or none"
        if any(type(a) is not StepAccumulator or a.rounding != "remainder"
               for a in accumulators):
            return None, "a rounding other than 'remainder'"
        return cls(config, controller, velocity, pressure_filters, accumulators), None

    def load(self, zero_pa) -> None:
        """Take the state from its Python owners (before the first compiled cycle, and
        after a cycle the Python path computed); ``zero_pa``: each pressure's zero offset
        [Pa], fixed over the control phase."""
        a, vel, n = self._args, self.velocity, self.n
        started = vel._t is not None
        a[3] = 1.0 if started else 0.0
        a[4] = vel._t if started else 0.0
        a[5] = vel._x if started else 0.0
        a[6] = vel.value
        a[self._i_zero] = [float(z) for z in zero_pa]
        pf_started = self._filter_on and self.filters[0].value is not None
        a[self._i_pf] = 1.0 if pf_started else 0.0
        a[self._i_y] = [f.value for f in self.filters] if pf_started else [0.0] * n
        a[self._i_u] = [f._last_input for f in self.filters] if pf_started else [0.0] * n
        a[self._i_F] = self.controller.F_hat_n
        a[self._i_F + 1] = self.controller._F_hat_dot
        a[self._i_steps] = [float(acc.steps) for acc in self.accumulators]
        a[self._i_rem] = [acc.remainder_steps for acc in self.accumulators]
        self._loaded, self._ahead = True, False

    def sync(self) -> None:
        """Give the state back to its Python owners (the velocity filter, the pressure
        filters, the controller's observer, the step accumulators), if the compiled cycles
        moved it on: before the Python path computes a cycle, and at the end of a run."""
        if not self._ahead:
            return
        a, vel = self._args, self.velocity
        if a[3]:
            vel._t, vel._x = a[4], a[5]
        vel.value = a[6]
        if self._filter_on:
            if a[self._i_pf]:
                for f, y, u in zip(self.filters, a[self._i_y], a[self._i_u]):
                    f.value, f._last_input = y, u
        else:
            for f, y in zip(self.filters, self._last_P):
                f.value = y
        self.controller.F_hat_n, self.controller._F_hat_dot = a[self._i_F], a[self._i_F + 1]
        for acc, steps, rem, clamps in zip(self.accumulators, a[self._i_steps],
                                           a[self._i_rem], self._clamps):
            acc.steps, acc.remainder_steps = int(steps), rem
            acc.clamp_count += clamps
        self._clamps = [0] * self.n
        self._ahead = False

    def step(self, x_m: float, t_src_s: float, new_sample: bool, pressures_abs_pa,
             zero_pa, dt_s: float, x_star_m: float):
        """One control cycle (not a run's first), or None: the state as it was, given back
        to its owners (:meth:`sync`), for the Python path to run this cycle.

        Parameters
        ----------
        x_m, t_src_s : float
            The position source's newest sample and its timestamp.
        new_sample : bool
            That sample is newer than the last one differentiated.
        pressures_abs_pa, zero_pa : list of float
            Each pump's latest absolute pressure and its zero offset [Pa].
        dt_s : float
            The measured period since the previous cycle [s].
        x_star_m : float
            The setpoint.

        Returns
        -------
        CycleResult or None
        """
        if not self._loaded:
            self.load(zero_pa)
        a = self._args
        a[0], a[1], a[2] = x_m, t_src_s, 1.0 if new_sample else 0.0
        a[self._i_P] = pressures_abs_pa
        a[self._i_dt], a[self._i_xs] = dt_s, x_star_m
        try:
            out = self._f(*a)
        except (EnvelopeError, EvaluationError):  # an input or output not finite: the
            out = None                            # Python path names it
        if out is None or out[0] != 1.0:
            self.sync()
            self._loaded = False  # the Python path moves the state on: reload after it
            return None
        # The new state, in place of the old.
        if new_sample:
            a[3] = 1.0
        a[4], a[5], a[6] = out[2], out[3], out[1]
        P = out[self._o_P]
        if self._filter_on and dt_s > 0:
            a[self._i_y] = out[self._o_y]
            a[self._i_u] = out[self._o_u]
            a[self._i_pf] = 1.0
        self._last_P = P
        F = self._o_F
        a[self._i_F], a[self._i_F + 1] = out[F], out[F + 1]
        steps = out[self._o_steps]
        a[self._i_steps] = steps
        a[self._i_rem] = out[self._o_rem]
        self._ahead = True
        clamped = 0
        limits = out[self._o_limit]
        if any(limits):
            clamped = 1
            self._clamps = [c + (lim != 0.0) for c, lim in zip(self._clamps, limits)]
        return CycleResult((out[1], P, out[F], out[F + 2], out[self._o_U],
                            tuple(map(int, steps)), clamped))
