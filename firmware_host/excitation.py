"""The identification experiment (``bellowpair excite``): a designed plunger schedule that
the host loop runs like any controller, with its logging and safety, so that
:mod:`bellowpair.identify` can fit the model to the log.

What the schedule does, and which parameter each part makes identifiable
---------------------------------------------------------------------------
Every plunger is driven open loop (its target is the schedule's, whatever the measurements),
in whole steps, never more than the board moves in one cycle.  The experiment has these
parts, in order (:data:`SEGMENTS`):

``rest``
    Everything held still: the sensors' levels, and the noise.
``pilot``
    Every plunger ``pilot_steps`` forward, held, and back.  The pressure rise per step
    measured here (the hydraulic stiffness ``Gamma0 S / (V_j steps_per_m)``, unknown before)
    scales the rest of the schedule so that no pressure leaves the excitation's bound
    (``pressure_bound_pa``) -- a stiffer rig gets smaller moves.
``position``
    Every plunger pushed by the same ``A`` steps at ``x_ref`` (a pressure step), held; then,
    still pressurised, the plungers moved along the nominal model's consistent path (each
    fills or empties its actuator by what its volume changes between the positions: the
    payload moves, the pressures stay) to ``x_ref + a`` and ``x_ref - a``; at each level
    half the push released, held, and pushed again, held; back to ``x_ref`` and released.
    The pressure steps where the actuators' volumes differ measure each actuator's
    stiffness ``Gamma0 / V_j(x)`` at three volumes: the dead volume ``V0`` from how it
    changes with ``x``, then ``Gamma0``.  The push also gives the plunger that empties on
    the way to a level room below the start: ``a`` is chosen after the pilot, as large as
    that room allows (up to ``position_m``).  The payload's travel per plunger step
    measures the syringe area; the force balance at rest, where ``A_1 + ... + A_N``
    differs, the sensors' offsets.
``dynamic``
    A seeded pseudo-random binary sequence along the path (``+-d`` steps about ``x_ref``,
    switched after 3 to 10 cycles) with a smaller independent one on each plunger: the
    payload's ringing after each switch measures the moving mass (with the stiffness, the
    hydraulic mode's frequency) and the damping ``R`` (its decay).
``rest``
    Held still again.

Safety: before anything moves :meth:`ExcitationController.check_start` refuses a start
whose plan would leave the plungers' range (``[min_steps, max_steps]`` of the syringe), and
:func:`check_excitation` a bound beyond the rig's safety limit or a duration shorter than
the design; while it runs, a pressure further than the bound from its level at rest stops
the run (a loop fault: every pump stopped first), as does the rig's own pressure limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bellowpair.model.errors import ParameterError
from bellowpair.model.plant import bulk_moduli
from bellowpair.model.validate import integer, real

from .controllers import ControlInput, ControlOutput, LoopController, implied_flow

__all__ = ["ExcitationController", "ExcitationPlan", "check_excitation", "SEGMENTS",
           "DEFAULT_PRESSURE_BOUND_PA", "DEFAULT_DYNAMIC_S", "DEFAULT_POSITION_FRACTION"]

#: The schedule's parts, in order (``segment`` column of the log: the index).
SEGMENTS = ("rest", "pilot", "position", "dynamic", "rest_end")
#: Default bound on every pressure's excursion from its level at rest [Pa].
DEFAULT_PRESSURE_BOUND_PA = 60e3
#: Default length of the dynamic part [s].
DEFAULT_DYNAMIC_S = 16.0
#: Default largest offset of the position levels, a fraction of the half stroke (measured:
#: at 0.75 the pressure steps carried a soft rig's payload to 96 % of the stroke).
DEFAULT_POSITION_FRACTION = 0.5


@dataclass(frozen=True)
class ExcitationPlan:
    """The schedule's timing (in cycles) and sizes, fixed before anything moves.

    Attributes
    ----------
    rest_cycles, hold_cycles, ramp_cycles, dynamic_cycles : int
        A rest, a hold after each move, the cycles each move is spread over, the dynamic
        part.
    pilot_steps : int
        The pilot's push on every plunger [steps].
    position_m : float
        ``a``, the position levels' offset from ``x_ref`` [m].
    pressure_bound_pa : float
        The bound on every pressure's excursion from rest [Pa].
    max_push_steps, max_dynamic_steps : int
        The largest pressure step ``A`` and dynamic amplitude ``d`` the pilot may choose
        [steps] (the ramps' size: the board's move per cycle times ``ramp_cycles``).
    seed : int
        The dynamic sequence's seed.
    """

    rest_cycles: int
    hold_cycles: int
    ramp_cycles: int
    dynamic_cycles: int
    pilot_steps: int
    position_m: float
    pressure_bound_pa: float
    max_push_steps: int
    max_dynamic_steps: int
    seed: int

    @property
    def n_cycles(self) -> int:
        """The whole schedule [cycles]."""
        r, h, m = self.rest_cycles, self.hold_cycles, self.ramp_cycles
        pilot = 2 * (m + h)
        # push at x_ref; at each of the two levels: move, release half, push again; back
        # to x_ref; release.
        position = (m + h) + 2 * (3 * (m + h)) + (m + h) + (m + h)
        return r + pilot + position + self.dynamic_cycles + r


def check_excitation(config, *, pressure_bound_pa: float, dynamic_s: float,
                     hold_s: float, position_m: float) -> None:
    """Refuse, before anything moves, an excitation the rig cannot run safely: a pressure
    bound above what its safety limit allows from the start, a non-positive duration, an
    offset that leaves the stroke."""
    real("excite pressure_bound_pa", pressure_bound_pa, lambda v: v > 0, "> 0 Pa")
    ctl = config.control
    atmosphere_pa = ctl.atmosphere_mbar * 100.0
    limit_pa = config.safety.pressure_limit_abs_pa - atmosphere_pa
    # Calibration leaves the actuators below the atmosphere; the pre-fill brings them about
    # back: the rest level is taken as the atmosphere, with 20 % of the bound as a margin.
    if pressure_bound_pa * 1.2 > limit_pa:
        raise ParameterError("excite pressure_bound_pa", pressure_bound_pa,
                             f"at most {limit_pa / 1.2:.4g} Pa: the safety limit "
                             f"safety.pressure_limit_abs_mbar = "
                             f"{config.safety.pressure_limit_abs_pa / 100:g} mbar is "
                             f"{limit_pa:.4g} Pa above the atmosphere, with a 20 % margin")
    envelope_pa = config.pressure_ratio * min(bulk_moduli(config.phys))
    if pressure_bound_pa > envelope_pa:
        raise ParameterError("excite pressure_bound_pa", pressure_bound_pa,
                             f"at most model.pressure_ratio * Gamma0 = {envelope_pa:.4g} Pa "
                             "(the model's validity envelope)")
    real("excite dynamic_s", dynamic_s, lambda v: 2.0 <= v <= 600.0, "in [2, 600] s")
    real("excite hold_s", hold_s, lambda v: 0.5 <= v <= 60.0, "in [0.5, 60] s")
    from bellowpair.model import Envelope

    stroke = Envelope.from_params(config.phys).x
    half = 0.5 * (stroke.high - stroke.low)
    real("excite position_m", position_m, lambda v: 0 < v <= 0.8 * half,
         f"in (0, {0.8 * half:.4g}] m (80 % of the half stroke)")


class ExcitationController(LoopController):
    """The identification experiment as a :class:`~.controllers.LoopController` (see the
    module's docstring for the schedule and what each part measures).

    Parameters
    ----------
    config : RigConfig
        The rig: its nominal model (the consistent path), syringe, firmware limits and rate.
    pressure_bound_pa : float
        Bound on every pressure's excursion from its level at rest [Pa]
        (:data:`DEFAULT_PRESSURE_BOUND_PA`); the pilot scales the moves to 60 % of it.
    dynamic_s : float
        Length of the dynamic part [s].
    hold_s : float
        Hold after each move [s].
    position_m : float or None
        The largest offset ``a`` of the position levels [m]; default
        :data:`DEFAULT_POSITION_FRACTION` of the half stroke.  The pilot's push decides how much of it the plungers' range allows.
    seed : int
        The dynamic sequence's seed.
    """

    name = "excitation"
    log_columns = (("segment", "index into firmware_host.excitation.SEGMENTS"),)

    def __init__(self, config, *, pressure_bound_pa: float = DEFAULT_PRESSURE_BOUND_PA,
                 dynamic_s: float = DEFAULT_DYNAMIC_S, hold_s: float = 1.5,
                 position_m: float | None = None, seed: int = 0):
        from .sweep import GeometryPath, default_x_ref

        integer("excite seed", seed, lambda v: v >= 0, "an integer >= 0")
        self.config = config
        self.n_actuators = config.n_actuators
        self.period_s = config.control.sample_period_s
        self.S = config.syringe_area_m2
        self.steps_per_m = config.steps_per_m
        syringe = config.syringe
        self.start_steps = int(syringe.start_steps)
        self.min_steps, self.max_steps = int(syringe.min_steps), int(syringe.max_steps)
        per_cycle = config.firmware.max_move_steps(self.period_s)
        self.x_ref = default_x_ref(config.phys)
        self.path = GeometryPath(config.phys, self.S, "position", self.x_ref)
        if position_m is None:
            position_m = DEFAULT_POSITION_FRACTION * 0.5 * (self.path.x_high - self.path.x_low)
        # The payload's excursion that stops the run: 90 % of the way to the nearer stroke
        # end (the pressure steps at a level move it further than the path says, the more
        # so the softer the rig).
        self.x_limit_m = 0.9 * min(self.x_ref - self.path.x_low, self.path.x_high - self.x_ref)
        check_excitation(config, pressure_bound_pa=pressure_bound_pa, dynamic_s=dynamic_s,
                         hold_s=hold_s, position_m=position_m)
        ramp = 12
        self.plan = ExcitationPlan(
            rest_cycles=max(1, round(1.0 / self.period_s)),
            hold_cycles=max(1, round(hold_s / self.period_s)),
            ramp_cycles=ramp, dynamic_cycles=max(1, round(dynamic_s / self.period_s)),
            pilot_steps=8, position_m=float(position_m),
            pressure_bound_pa=float(pressure_bound_pa),
            max_push_steps=ramp * per_cycle, max_dynamic_steps=per_cycle, seed=seed)
        # One period more than the plan: the schedule follows the loop's time (an overrun
        # skips a grid point, not a step of the plan), and its last row must run.
        self.duration_s = (self.plan.n_cycles + 1) * self.period_s
        self.position_used_m = None  # the offset a, chosen after the pilot
        self._schedule = None  # built once the pilot has measured the stiffness
        self._pilot_readings: dict = {"rest": [], "pushed": []}
        self._rest_pressure = None
        self._last = None
        self._cycle = 0
        self._segment = 0
        self.push_steps = None
        self.dynamic_steps = None
        self.level_steps = None
        self._center = None
        self.stiffness_pa_per_step = None

    def __repr__(self) -> str:
        return (f"ExcitationController({self.n_actuators} plungers, "
                f"{self.duration_s:.1f} s, bound {self.plan.pressure_bound_pa:g} Pa)")

    # ------------------------------------------------------------------ the schedule

    def _pilot_part(self) -> list:
        """``(segment, offsets)`` of the rest and the pilot, one per cycle (offsets in steps
        from the start, one per plunger)."""
        p, n = self.plan, self.n_actuators
        rows = [(0, (0,) * n)] * p.rest_cycles
        rows += self._ramp(1, (0,) * n, (p.pilot_steps,) * n)
        rows += [(1, (p.pilot_steps,) * n)] * p.hold_cycles
        rows += self._ramp(1, (p.pilot_steps,) * n, (0,) * n)
        rows += [(1, (0,) * n)] * p.hold_cycles
        return rows

    def _ramp(self, segment: int, a: tuple, b: tuple) -> list:
        m = self.plan.ramp_cycles
        return [(segment, tuple(round(u + (v - u) * (i + 1) / m) for u, v in zip(a, b)))
                for i in range(m)]

    def _level(self, dx: float) -> tuple:
        """The plungers' offsets [steps] that put the payload at ``x_ref + dx`` along the
        path."""
        return tuple(round(q * self.steps_per_m) for q in self.path.solve(dx)[1])

    def _rest_part(self, push: int, dyn: int, a: float, level: int = 0) -> list:
        """The position part, the dynamic part and the last rest, once the pilot has
        chosen the pressure step ``push``, the dynamic amplitude ``dyn`` [steps], the
        levels' offset ``a`` [m] and the level ``level`` [steps on every plunger]."""
        p, n = self.plan, self.n_actuators
        h = p.hold_cycles
        start, base = (0,) * n, (level,) * n
        pushed = tuple(b + push for b in base)
        rows = self._ramp(2, start, pushed) + [(2, pushed)] * h
        here = pushed
        for level in (a, -a):
            at = tuple(q + b + push for q, b in zip(self._level(level), base))
            half = tuple(v - push // 2 for v in at)
            rows += self._ramp(2, here, at) + [(2, at)] * h
            rows += self._ramp(2, at, half) + [(2, half)] * h
            rows += self._ramp(2, half, at) + [(2, at)] * h
            here = at
        rows += self._ramp(2, here, pushed) + [(2, pushed)] * h
        rows += self._ramp(2, pushed, base) + [(2, base)] * h
        rng = np.random.default_rng(p.seed)
        unit = self._unit_direction(dyn)
        sign, left = 1, 0
        own = [0] * n
        own_left = [0] * n
        small = max(1, dyn // 4)
        for _ in range(p.dynamic_cycles):
            if left == 0:
                sign, left = -sign, int(rng.integers(3, 11))
            for j in range(n):
                if own_left[j] == 0:
                    own[j], own_left[j] = int(rng.choice((-small, small))), \
                        int(rng.integers(3, 11))
                own_left[j] -= 1
            left -= 1
            rows.append((3, tuple(sign * u + o + b for u, o, b in zip(unit, own, base))))
        # Back to the start over a ramp; the rest.
        last = rows[-1][1]
        rows += self._ramp(4, last, start)
        rows += [(4, start)] * max(0, p.rest_cycles - p.ramp_cycles)
        return rows

    def _unit_direction(self, dyn: int) -> tuple:
        """The dynamic part's move along the path [steps per plunger], scaled so that the
        largest is ``dyn``."""
        q = self.path.solve(0.25 * self.plan.position_m)[1]
        top = max(abs(v) for v in q) or 1.0
        return tuple(round(dyn * v / top) for v in q)

    def _offset_for(self, push: int) -> float:
        """The largest offset ``a <= position_m`` whose path keeps every plunger, pushed by
        ``push`` and half released, inside its range (10 steps of margin)."""
        low_room = self.start_steps - self.min_steps - 10 + push // 2
        high_room = self.max_steps - self.start_steps - 10 - push

        def fits(dx):
            return all(-low_room <= q <= high_room for q in self._level(dx)) and \
                all(-low_room <= q <= high_room for q in self._level(-dx))

        a = self.plan.position_m
        if fits(a):
            return a
        lo, hi = 0.0, a
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if fits(mid) else (lo, mid)
        return lo

    def _choose(self) -> None:
        """The pilot's measured stiffness -> the pressure step and the dynamic amplitude."""
        rest = np.mean(self._pilot_readings["rest"], axis=0)
        pushed = np.mean(self._pilot_readings["pushed"], axis=0)
        k = (pushed - rest) / self.plan.pilot_steps
        self.stiffness_pa_per_step = tuple(float(v) for v in k)
        worst = float(np.max(np.abs(k)))
        noise = 3.0 * float(np.max(np.std(self._pilot_readings["rest"], axis=0))) + 10.0
        if not (math.isfinite(worst) and worst * self.plan.pilot_steps > noise):
            raise ParameterError(
                "excitation pilot", f"{worst * self.plan.pilot_steps:.4g} Pa for "
                f"{self.plan.pilot_steps} steps on every plunger",
                f"a pressure rise above the sensors' noise ({noise:.3g} Pa): no pressure "
                "responds to the plungers (a sensor, a plunger or a leak)")
        budget = 0.6 * self.plan.pressure_bound_pa
        push = int(min(self.plan.max_push_steps, budget / worst))
        push = max(1, min(push, self.max_steps - self.start_steps - 20))
        # The dynamic part moves along the path: its pressures are the dynamic ones, and
        # the per-plunger pushes (a quarter) compress by k each.
        dyn = int(min(self.plan.max_dynamic_steps, 4 * budget / (worst * 1.5)))
        dyn = max(4, min(dyn, int((self.start_steps - self.min_steps - 10) / 1.25)))
        # Level: after the pilot, every plunger forward until the mean pressure is back at
        # the atmosphere (a rig softer than its pre-fill assumes is left below it, and a
        # common suction is a spring that pushes the payload off; the controller's
        # pre-fill does the same, `identify` says which).
        mean_k = float(np.mean(k))
        level = 0
        if mean_k > 0 and float(np.mean(rest)) < 0:
            level = int(round(-float(np.mean(rest)) / mean_k))
            level = min(level, int(0.9 * self.plan.pressure_bound_pa / worst))
        room = self.max_steps - self.start_steps - 20 - push
        level = max(0, min(level, room // 2))
        self.level_steps = level
        self._center = rest + k * level
        a = self._offset_for(push + level)
        self.push_steps, self.dynamic_steps, self.position_used_m = push, dyn, a
        self._schedule = self._pilot_part() + self._rest_part(push, dyn, a, level)

    # ------------------------------------------------------------------ the hooks

    def check_start(self, plunger_m) -> None:
        """Refuse a start from which the plan cannot run: the pilot and the dynamic part
        need room below the start."""
        need = self.plan.pilot_steps + 14
        if self.start_steps - self.min_steps < need or \
                self.max_steps - self.start_steps < need:
            raise ParameterError(
                "excitation syringe.start_steps", self.start_steps,
                f"at least {need} steps from min_steps = {self.min_steps} and max_steps = "
                f"{self.max_steps} (the pilot and the dynamic part move both ways)")

    def reset(self, first: ControlInput) -> None:
        self._last = tuple(first.plunger_target_m)
        self._t_first = first.t_s
        self._cycle = 0

    def _index(self, t_s: float) -> int:
        """The plan's cycle at ``t_s``: its grid point (a re-anchored grid, half a period
        later after an overrun, still counts whole periods from the first cycle)."""
        return max(0, int(math.floor((t_s - self._t_first) / self.period_s + 0.25)))

    def _offsets(self, inp: ControlInput) -> tuple:
        """This cycle's ``(segment, offsets)`` (the pilot's readings collected)."""
        c = self._cycle = self._index(inp.t_s)
        pilot = self._pilot_part() if self._schedule is None else self._schedule
        p = self.plan
        if self._schedule is None:
            rest_end = p.rest_cycles
            push_end = rest_end + p.ramp_cycles + p.hold_cycles
            half = p.hold_cycles // 2
            if rest_end - half <= c < rest_end:
                self._pilot_readings["rest"].append(inp.P_pa)
            if push_end - half <= c < push_end:
                self._pilot_readings["pushed"].append(inp.P_pa)
            if c >= rest_end and self._rest_pressure is None:
                self._rest_pressure = np.mean(self._pilot_readings["rest"], axis=0)
            if c >= len(pilot):
                self._choose()
                pilot = self._schedule
        if c < len(pilot):
            return pilot[c]
        return (len(SEGMENTS) - 1, (0,) * self.n_actuators)

    def step(self, inp: ControlInput) -> ControlOutput:
        segment, offsets = self._offsets(inp)
        self._segment = segment
        if abs(inp.x_m - self.x_ref) > self.x_limit_m:
            raise ParameterError(
                "excitation x", f"{inp.x_m * 1e3:.4g} mm",
                f"within +-{self.x_limit_m * 1e3:.3g} mm of {self.x_ref * 1e3:.3g} mm (90 % of "
                "the way to the stroke's end): stopped; lower --position-mm")
        if self._rest_pressure is not None:
            bound = self.plan.pressure_bound_pa
            center = self._rest_pressure if self._center is None else self._center
            for j, (P, P0) in enumerate(zip(inp.P_pa, center), 1):
                if abs(P - P0) > bound:
                    raise ParameterError(
                        f"excitation P{j}", f"{P - P0:.4g} Pa from its level at rest",
                        f"within +-{bound:g} Pa (excite's pressure bound): stopped")
        targets = tuple((self.start_steps + o) / self.steps_per_m for o in offsets)
        U = implied_flow(self.S, targets, self._last, inp.dt_s)
        self._last = targets
        return ControlOutput(U_m3ps=U, plunger_target_m=targets)

    def log_values(self, t_s: float) -> dict:
        return {"segment": self._segment}

    def describe(self) -> dict:
        p = self.plan
        return {"kind": "identification excitation", "segments": list(SEGMENTS),
                "pressure_bound_pa": p.pressure_bound_pa, "max_position_m": p.position_m,
                "x_ref_m": self.x_ref, "pilot_steps": p.pilot_steps,
                "hold_s": p.hold_cycles * self.period_s,
                "dynamic_s": p.dynamic_cycles * self.period_s, "seed": p.seed,
                "start_steps": self.start_steps, "duration_s": self.duration_s}
