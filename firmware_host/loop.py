"""The host loop: one fixed-rate cycle of measure -> control -> command -> log, with the
pumps stopped first whenever anything goes wrong.

:class:`HostLoop` is given everything it talks to -- the clock, the pump transports (one per
actuator, already started and calibrated), the position source, the controller and the
run log -- so the same code runs in real time against the rig or the pty emulator
(:class:`~.clock.MonotonicClock`) and faster than real time against an in-process emulator
(a simulated clock).

A run has three phases, all logged (extra column ``phase``), all under the same safety checks:

``prefill``
    Calibration leaves both actuators emptied at step 0, and the firmware refuses targets
    below 10 steps: both plungers are ramped to ``syringe.start_steps`` at
    ``syringe.prefill_rate_steps_per_s``, so that the controller can later move fluid both
    ways.
``hold``
    Both plungers hold the start for ``control.start_hold_s``; each sensor's mean reading
    over the second half of the hold becomes its zero offset (the experiments' host
    subtracted each sensor's value at the start position), so ``P1, P2`` are relative to the
    start.
``control``
    The controller runs.  Log time ``t`` is 0 at the planned start of control (negative
    before; the first control cycle is within one period of it, later only if an overrun
    re-anchored the grid), and the setpoint schedule's time is the same ``t``.

One cycle (period ``T = 1 / control.sample_rate_hz``, on a grid ``t0 + k T`` of the clock):

1. read the position source (a stale or missing sample is a fault) and update the filtered
   differentiator from the source's own timestamps;
2. take the pressures of the latest step replies, minus their zero offsets, optionally
   low-passed;
3. run the controller; for flows, map ``U1, U2`` to plunger targets with Remark 2
   (``control.stepper_mapping``: the experiments' ``k_U`` form or the minimum-jerk 2 dt form,
   ``x_s0`` the last unrounded target) and round them to whole steps, keeping the remainder
   (:class:`~.steps.StepAccumulator`);
   Each target is at most the board's real move per cycle from the previous one
   (``firmware.steps_per_tick``, ~62 steps per tick); a clamp is logged (``clamped``);
4. send both targets, then read both replies (the newer firmware services one line per
   tick and answers ~15 ms after it: 15-63 ms, and a whole tick later when it misses one:
   sending both first keeps the two waits in parallel), each bounded by
   ``safety.watchdog_s``; a reply later than 1.3 ticks is a slip, counted (``slipped``),
   not a fault;
5. check every reply (:mod:`~.safety`): a wrapped 16-bit pressure field (>= 3276.8 mbar),
   the pressure limit, an implausible pressure jump (an aliased reading), a board clock
   that goes back, the newer firmware's limit-switch jump of the step count, a step count
   that stops following its target; write the cycle's row (flushed and fsync'ed);
6. sleep until the next grid point.  A cycle that ends after it is an overrun: it is logged
   (column ``overrun`` of the next row), warned about, and the grid is re-anchored half a
   period after the late cycle ended -- the loop never races to catch up.  Why half a
   period: the newer firmware answers on its own 20.83 Hz tick, so a cycle overruns when
   that tick falls late in it; re-anchored, the tick falls mid-cycle, and the two clocks
   (20.84 vs 20.83 Hz) take about a minute to drift back into the bad phase.

Row ``k`` is the controller's view and decision: the measurements it used (``P1, P2``,
``steps1, steps2`` and the raw fields come from the replies of the previous exchange) and the
targets it sent.  A cycle whose exchange faults still gets its row (its targets were sent);
the faulting reply is described in the end reason.  ``compute`` is the host's own work in the cycle (position, filters,
controller, mapping; not the waits for the pumps or the log's fsync), ``io`` the time spent
in the exchange.

Faults (:class:`LoopFault`): a reply missing beyond the watchdog, a malformed or implausible
frame, an ``L`` frame, a pressure beyond the limit, a non-finite estimate, a state outside the
model's validity envelope, a failed position source, a vanished port.  On a fault, and on
Ctrl-C / SIGTERM (:func:`install_sigterm`), and at the end of the run, every pump is
stopped *before* anything else, and the stop is confirmed, never assumed
(:func:`~.transport.stop_pumps`: ``SClosed`` re-sent until each pump's ``D`` frame, bounded);
then the log is closed with the reason, and :meth:`HostLoop.run` returns a
:class:`LoopResult` that says what happened on which port.  A pump that never confirms is
reported at CRITICAL, in the log's end reason ("STOP NOT CONFIRMED ... cut its power") and
by the exit status 3.
"""

from __future__ import annotations

import logging
import math
import statistics
import time
from dataclasses import dataclass, field
from typing import Mapping

from bellowpair.model import EnvelopeError
from bellowpair.model.errors import ParameterError

from .clock import Clock
from .config import RigConfig
from .controllers import ControlInput, ControlOutput, EnergyShapingController, LoopController
from .errors import (EXIT_STOP_UNCONFIRMED, MalformedFrame, PortError, PressureFault,
                     PumpError, PumpFault, PumpTimeout, StopUnconfirmed, UnexpectedFrame)
from .filters import FilteredDifferentiator, make_lowpass
from .interrupts import Terminated, install_sigterm, interrupts_deferred
from .position import PositionError, PositionSource
from .protocol import StepReply
from .runlog import RunLog
from .safety import PressureGuard, limit_switch_hit
from .schedule import SetpointSchedule
from .steps import StepAccumulator
from .transport import Deadline, stop_pumps

__all__ = ["HostLoop", "LoopFault", "LoopResult", "Terminated", "install_sigterm",
           "interrupts_deferred", "stop_all", "unconfirmed_stops",
           "EXTRA_COLUMNS", "PHASES"]

log = logging.getLogger(__name__)

#: The loop's phases, in order.
PHASES = ("prefill", "hold", "control")
#: Columns the loop adds to :data:`~.runlog.COLUMNS`.
EXTRA_COLUMNS = (("phase", "prefill | hold | control"),
                 ("overrun", "1 if the previous cycle ended after this one was due"),
                 ("io", "s (waiting for the step replies)"),
                 ("clamped", "1 if a step target was clamped to the firmware's limits or to "
                             "the move the board makes in one cycle"),
                 ("slipped", "1 if a reply came later than one firmware tick after its "
                             "request (the firmware missed a tick)"))


def stop_all(pumps, timeout_s: float | None = None) -> dict:
    """Stop every pump, confirmed (:func:`~.transport.stop_pumps`: ``SClosed`` to every pump
    first, re-sent until each ``D`` frame, bounded), then close the ports; never raises.
    Returns "KEY on PORT" -> the confirmation frame, or None for a pump that was never
    started or did not confirm (then its ``stop_error`` says so, logged at CRITICAL)."""
    pumps = list(pumps)
    try:
        stop_pumps(pumps, timeout_s=timeout_s)
    except StopUnconfirmed:
        pass  # each one is logged, and kept in its transport's stop_error
    except Exception as exc:  # noqa: BLE001 -- the ports must still be closed
        log.critical("stopping the pumps failed: %s", exc)
    stopped = {}
    for pump in pumps:
        name = f"{pump.key} on {pump.port}"
        try:
            stopped[name] = pump.close(check=False, stop=False)  # tried its bound above
        except Exception as exc:  # noqa: BLE001 -- go on closing the other pumps
            log.critical("stopping pump %s failed: %s", name, exc)
            stopped[name] = None
        if getattr(pump, "stop_error", None) is not None:
            stopped[name] = None
    return stopped


def unconfirmed_stops(pumps) -> list:
    """The :class:`~.errors.StopUnconfirmed` of every pump whose stop was not confirmed."""
    return [p.stop_error for p in pumps if getattr(p, "stop_error", None) is not None]


class LoopFault(RuntimeError):
    """Why the loop stopped the pumps.

    Attributes
    ----------
    kind : str
        ``"watchdog"``, ``"malformed"``, ``"limit_frame"``, ``"limit_switch"``,
        ``"over_pressure"``, ``"pressure_jump"``, ``"step_follow"``, ``"implausible"``,
        ``"unexpected"``, ``"port"``, ``"position"``, ``"non_finite"``, ``"envelope"`` or
        ``"refused"`` (the controller refused the state it was given).
    port, key : str or None
        Where it happened (None for host-side faults).
    detail : str
    cycle : int
        The cycle in which it happened.
    """

    def __init__(self, kind: str, detail: str, *, port: str | None = None,
                 key: str | None = None, cycle: int = -1):
        self.kind, self.detail, self.port, self.key, self.cycle = kind, detail, port, key, cycle
        where = (f"pump {key} on {port}" if key and port else
                 f"pump on {port}" if port else f"pump {key}" if key else "host")
        super().__init__(f"{kind} fault at cycle {cycle} ({where}): {detail}")


_PUMP_ERRORS = ((PressureFault, None), (PumpTimeout, "watchdog"), (MalformedFrame, "malformed"),
                (PumpFault, "limit_frame"), (PortError, "port"),
                (UnexpectedFrame, "unexpected"), (PumpError, "pump"))


def _fault_from(exc: PumpError, cycle: int) -> LoopFault:
    kind = next(k or exc.kind for cls, k in _PUMP_ERRORS if isinstance(exc, cls))
    return LoopFault(kind, exc.detail if hasattr(exc, "detail") else str(exc),
                     port=exc.port, key=exc.key, cycle=cycle)


@dataclass
class LoopResult:
    """How a run ended.

    Attributes
    ----------
    status : {"completed", "fault", "interrupted", "error"}
        ``"error"``: an unexpected exception in the host (re-raised after the stop).
    message : str
        One line: what happened, on which port.
    fault : LoopFault or None
    cycles, control_cycles, overruns : int
    stopped : dict
        ``"KEY on PORT"`` -> the stop confirmation frame (``D``/``L``) or None if none came.
    unconfirmed : list of StopUnconfirmed
        The pumps that did not confirm their stop: their drivers may still be enabled.
    slipped : int
        Cycles in which a reply came later than one firmware tick after its request.
    period_s, compute_s : list of float
        Every cycle's period and compute time (s).
    log_path : str or None
    """

    status: str
    message: str
    fault: LoopFault | None = None
    cycles: int = 0
    control_cycles: int = 0
    overruns: int = 0
    stopped: dict = field(default_factory=dict)
    unconfirmed: list = field(default_factory=list)
    slipped: int = 0
    period_s: list = field(default_factory=list)
    compute_s: list = field(default_factory=list)
    log_path: str | None = None

    @property
    def exit_code(self) -> int:
        """0 completed, 1 fault or host error, 130 interrupted (Ctrl-C / SIGTERM), and
        :data:`~.errors.EXIT_STOP_UNCONFIRMED` (3), whatever the rest, when a pump did not
        confirm its stop."""
        if self.unconfirmed:
            return EXIT_STOP_UNCONFIRMED
        return {"completed": 0, "fault": 1, "error": 1}.get(self.status, 130)


class HostLoop:
    """The fixed-rate host loop (see the module docstring).

    Parameters
    ----------
    config : RigConfig
    pumps : mapping
        Actuator side (1, 2) -> a started, calibrated pump transport
        (:class:`~.transport.SerialTransport` or one of the same interface: ``port``,
        ``key``, ``protocol.step_request``, ``send``, ``read_frame``, ``close``).
    position : PositionSource
    clock : Clock
        Real or simulated; every wait and timestamp of the loop comes from it.
    log : RunLog
        Opened with :data:`EXTRA_COLUMNS` (see :meth:`open_log`); closed by :meth:`run`.
    initial : mapping
        Side -> the last frame each pump sent (its ``CalibrationDone``): the step count and
        pressure before the first exchange.
    controller : LoopController, optional
        Default: :class:`~.controllers.EnergyShapingController` with the configuration's
        gains and the shipped law.
    schedule : SetpointSchedule, optional
        Default: the configuration's ``[setpoint]``; validated against the stroke here,
        before anything moves.
    duration_s : float, optional
        Control time [s]; default: the schedule's last breakpoint plus 10 s (a constant
        setpoint needs it).
    prefill : bool
        Run the pre-fill and hold phases (False: control starts at once, from the current
        plunger positions, with the first readings as zero offsets).
    on_phase : callable, optional
        Called with the phase's name when a phase starts (e.g. to hang the mass on an
        emulated rig when control starts, as the experiments did).
    """

    def __init__(self, config: RigConfig, pumps: Mapping[int, object],
                 position: PositionSource, *, clock: Clock, log: RunLog,
                 initial: Mapping[int, object], controller: LoopController | None = None,
                 schedule: SetpointSchedule | None = None, duration_s: float | None = None,
                 prefill: bool = True, on_phase=None):
        if not isinstance(config, RigConfig):
            raise TypeError(f"config must be a RigConfig, got {config!r}")
        if sorted(pumps) != [1, 2] or sorted(initial) != [1, 2]:
            raise ValueError("pumps and initial must map the sides 1 and 2, got "
                             f"{sorted(pumps)} and {sorted(initial)}")
        self.config = config
        self.pumps = {j: pumps[j] for j in (1, 2)}
        self.position = position
        self.clock = clock
        self.log = log
        missing = [c for c, _ in EXTRA_COLUMNS + self._controller_columns(controller)
                   if c not in log.columns]
        if missing:
            raise ValueError(f"the run log lacks the loop's columns {missing}: open it with "
                             "HostLoop.open_log")
        self.controller = controller if controller is not None else EnergyShapingController(
            config.phys, config.control.gains, envelope=config.envelope)
        if schedule is None:
            if config.setpoint is None:
                raise ValueError("no setpoint: give a schedule, or a [setpoint] section in "
                                 f"{config.source}")
            schedule = config.setpoint.schedule
            margin = config.setpoint.stroke_margin_m
        else:
            margin = config.setpoint.stroke_margin_m if config.setpoint else 0.0
        # Refuse before anything moves.
        self.schedule = schedule.validate(config.envelope, margin)
        self.check_controller(config, self.controller, self.schedule, prefill=prefill)
        if duration_s is None:
            duration_s = getattr(self.controller, "duration_s", None) or schedule.end_s + 10.0
        if not (isinstance(duration_s, (int, float)) and 0 < duration_s < math.inf):
            raise ValueError(f"duration_s = {duration_s!r}: expected a finite time > 0 s")
        self.duration_s = float(duration_s)
        self.prefill = bool(prefill)
        self.on_phase = on_phase
        self._phase = None
        self.period = config.sample_period_s

        syr, fw = config.syringe, config.firmware
        max_move = fw.max_move_steps(self.period)
        self._acc = {j: StepAccumulator(config.steps_per_m, syr.min_steps, syr.max_steps,
                                        initial_steps=int(initial[j].steps),
                                        max_move_steps=max_move)
                     for j in (1, 2)}
        # A reply later than this after its request means the firmware missed a tick.
        self._slip_after_s = 1.3 / fw.tick_hz
        self._guard = {j: PressureGuard.for_pump(config, self.pumps[j]) for j in (1, 2)}
        for j in (1, 2):
            self._guard[j].check(initial[j], "the calibration's last pressure")
        self._received_s = {j: None for j in (1, 2)}  # when each latest reply was read
        self._previous_received_s = dict(self._received_s)
        self._last = {j: initial[j] for j in (1, 2)}  # latest frame with steps and pressure
        self._sent = {j: int(initial[j].steps) for j in (1, 2)}  # the firmware's target
        self._millis = {j: initial[j].millis_ms for j in (1, 2)}
        # Until the hold has measured the start, pressures are relative to calibration's end.
        self._zero = {j: initial[j].pressure_abs_pa for j in (1, 2)}
        self._velocity = FilteredDifferentiator(config.filters.velocity_cutoff_hz)
        self._pfilter = {j: make_lowpass(config.filters.pressure_cutoff_hz) for j in (1, 2)}
        self._last_t_source: float | None = None
        self._overrun = 0
        self._stepper = None
        self.result: LoopResult | None = None

    # ------------------------------------------------------------------ public

    @staticmethod
    def check_controller(config: RigConfig, controller, schedule: SetpointSchedule, *,
                         prefill: bool = True) -> None:
        """What a controller can refuse before anything moves: the setpoints (an open-loop
        table's calibrated range) and, with the pre-fill, where it will leave the plungers
        (``syringe.start_steps``, which a table or a sweep is relative to).

        Raises
        ------
        ParameterError
            Naming the quantity, its value and what is allowed.
        """
        check_setpoints = getattr(controller, "check_setpoints", None)
        if callable(check_setpoints):
            check_setpoints(schedule)
        check_start = getattr(controller, "check_start", None)
        if callable(check_start) and prefill:
            start_m = config.syringe.start_steps / config.steps_per_m
            check_start((start_m, start_m))

    @staticmethod
    def _controller_columns(controller) -> tuple:
        return tuple(getattr(controller, "log_columns", ()) or ())

    @classmethod
    def open_log(cls, path, config: RigConfig, *, controller=None,
                 metadata: dict | None = None, overwrite: bool = False) -> RunLog:
        """A :class:`RunLog` with the loop's columns (and the controller's own
        ``log_columns``, if it has them) and the configuration as metadata."""
        meta = {"config": config.as_dict(),
                "controller": getattr(controller, "name", "energy_shaping")}
        ctl = config.control
        reference = (f"the atmosphere, control.atmosphere_mbar = {ctl.atmosphere_mbar:g} mbar"
                     if ctl.pressure_reference == "atmosphere" else
                     "each sensor's mean reading over the start hold")
        units = {name: f"Pa (relative to {reference})" for name in ("P1", "P2")}
        describe = getattr(controller, "describe", None)
        if callable(describe):
            meta["controller_details"] = describe()
        meta.update(metadata or {})
        return RunLog(path, EXTRA_COLUMNS + cls._controller_columns(controller),
                      metadata=meta, overwrite=overwrite, units=units)

    def run(self) -> LoopResult:
        """Run to the end of the schedule (or a fault, or Ctrl-C/SIGTERM); the pumps are
        stopped and the log closed in every case.  Never raises for a rig fault: the result
        says what happened."""
        r = LoopResult("completed", "completed", log_path=str(self.log.path))
        self.result = r
        try:
            self._run(r)
        except LoopFault as fault:
            r.status, r.fault, r.message = "fault", fault, str(fault)
        except KeyboardInterrupt as exc:
            r.status = "interrupted"
            r.message = ("interrupted (SIGTERM)" if isinstance(exc, Terminated)
                         else f"interrupted ({str(exc) or 'Ctrl-C'})")
        except Exception as exc:
            # A bug, not a rig fault: the pumps are stopped and the log says so (below),
            # then it propagates with its traceback.
            r.status = "error"
            r.message = f"host error: {type(exc).__name__}: {exc}"
            raise
        finally:
            # Stop the pumps first (even on an unexpected exception), explain second; a
            # second Ctrl-C meanwhile must not leave a pump running or the log open.
            with interrupts_deferred():
                r.stopped = self.stop_pumps()
                r.unconfirmed = unconfirmed_stops(self.pumps.values())
                try:
                    self.position.close()
                except Exception as exc:  # noqa: BLE001 -- the log must still be closed
                    log.error("closing the position source failed: %s", exc)
                finally:
                    if r.unconfirmed:
                        r.message += "; " + "; ".join(str(e) for e in r.unconfirmed)
                    self.log.close(r.message if r.status != "completed" or r.unconfirmed
                                   else "completed", metadata={"loop": self._summary(r)})
        if r.unconfirmed:
            log.critical("%s", r.message)
        elif r.status == "fault":
            log.error("%s", r.message)
        return r

    def stop_pumps(self) -> dict:
        """Command every pump to stop and close its port: ``SClosed`` goes to every pump
        before any confirmation is awaited (one silent pump must not delay the other's
        stop); bounded, never raises.  Returns "KEY on PORT" -> confirmation frame or None."""
        return stop_all(self.pumps.values())

    # ------------------------------------------------------------------ phases

    def _run(self, r: LoopResult) -> None:
        start_steps = self.config.syringe.start_steps
        rate = self.config.syringe.prefill_rate_steps_per_s
        hold_s = self.config.control.start_hold_s
        self._k = 0
        now = self.clock.now()
        self._grid0 = now
        self._prev_start = None
        if self.prefill:
            begin = {j: self._acc[j].steps for j in (1, 2)}
            ramp_s = max(abs(start_steps - b) for b in begin.values()) / rate
        else:
            ramp_s = hold_s = 0.0
        # Phase changes fall on grid points, so the first control cycle is at t = 0.
        t_hold = now + math.ceil(ramp_s / self.period - 1e-9) * self.period
        t_control = t_hold + math.ceil(hold_s / self.period - 1e-9) * self.period
        readings = {1: [], 2: []}
        self._t_control = t_control
        while True:
            due, start = self._wait_cycle(r)
            if due >= t_control - 1e-9:
                break
            if due < t_hold - 1e-9:
                phase = "prefill"
                f = min(1.0, (due - now + self.period) / ramp_s) if ramp_s else 1.0
                targets = {j: begin[j] + f * (start_steps - begin[j]) for j in (1, 2)}
            else:
                phase = "hold"
                targets = {j: float(start_steps) for j in (1, 2)}
                if due >= t_hold + hold_s / 2 - 1e-9:
                    for j in (1, 2):
                        readings[j].append(self._last[j].pressure_abs_pa)
            self._cycle(r, phase, start, targets=targets)
        ctl = self.config.control
        for j in (1, 2):
            if ctl.pressure_reference == "atmosphere":
                self._zero[j] = ctl.atmosphere_mbar * 100.0
            else:
                values = readings[j] or [self._last[j].pressure_abs_pa]
                self._zero[j] = statistics.fmean(values)
            self._pfilter[j].reset()  # the filter starts from the zeroed readings
        log.info("pressure references (%s): P1 %.1f Pa, P2 %.1f Pa absolute",
                 ctl.pressure_reference, self._zero[1], self._zero[2])
        t_end = t_control + self.duration_s
        first = True
        while True:
            if not first:
                due, start = self._wait_cycle(r)
            if due >= t_end - 1e-9:
                break
            self._cycle(r, "control", start, first=first)
            first = False
            r.control_cycles += 1

    def _wait_cycle(self, r: LoopResult) -> tuple:
        """Sleep until the next grid point; return it and the cycle's actual start time."""
        if self._prev_start is not None:
            due = self._grid0 + self._k * self.period
            now = self.clock.now()
            if now > due:  # overrun: re-anchor the grid half a period from now, say so
                self._grid0 = now + 0.5 * self.period - self._k * self.period
                r.overruns += 1
                self._overrun = 1
                # Every overrun is in the log; the warnings thin out (the first ten, then
                # one in a hundred) so that a loop run too fast does not flood the console.
                if r.overruns <= 10 or r.overruns % 100 == 0:
                    log.warning("cycle %d ended %.4g s after the next cycle was due (period "
                                "%.4g s): the next cycle starts %.4g s from now (%d overruns "
                                "so far%s)", r.cycles - 1, now - due, self.period,
                                0.5 * self.period, r.overruns,
                                "; further ones are warned one in 100"
                                if r.overruns == 10 else "")
        due = self._grid0 + self._k * self.period
        if self._prev_start is not None:
            self.clock.sleep_until(due)
        self._k += 1
        return due, self.clock.now()

    # ------------------------------------------------------------------ one cycle

    def _measure_position(self, cycle: int, now: float):
        try:
            sample = self.position.read()
        except PositionError as exc:
            raise LoopFault("position", str(exc), cycle=cycle) from exc
        age = now - sample.received_s
        stale = self.config.position.stale_after_s
        if age > max(stale, self.config.safety.watchdog_s):
            raise LoopFault("position", f"the latest position sample from "
                            f"{self.position.name} is {age:.3f} s old (limit "
                            f"{max(stale, self.config.safety.watchdog_s):g} s)", cycle=cycle)
        if self._last_t_source is None or sample.t_s > self._last_t_source:
            xdot = self._velocity.update(sample.t_s, sample.x_m)
            self._last_t_source = sample.t_s
        else:  # the same frame again (a source slower than the loop): keep the estimate
            xdot = self._velocity.value
        return sample.x_m, xdot

    def _pressures(self, dt: float):
        out = {}
        for j in (1, 2):
            raw = self._last[j].pressure_abs_pa - self._zero[j]
            out[j] = self._pfilter[j].update(raw, dt) if dt > 0 else raw
        return out

    def _cycle(self, r: LoopResult, phase: str, start: float, *, targets=None,
               first: bool = False) -> None:
        cycle = r.cycles
        if phase != self._phase:
            self._phase = phase
            if self.on_phase is not None:
                self.on_phase(phase)
        period = 0.0 if self._prev_start is None else start - self._prev_start
        self._prev_start = start
        t0 = time.perf_counter()
        x, xdot = self._measure_position(cycle, start)
        P = self._pressures(period)
        t_log = start - self._t_control
        if phase == "control":
            x_star = self.schedule.at(max(0.0, t_log))
            inp = ControlInput(
                t_s=t_log, dt_s=0.0 if first else period, x_m=x, xdot_mps=xdot,
                P1_pa=P[1], P2_pa=P[2], x_star_m=x_star,
                plunger_m=tuple(self._last[j].steps / self.config.steps_per_m for j in (1, 2)),
                plunger_target_m=tuple(self._acc[j].position_m for j in (1, 2)))
            bad = next((f"{n} = {v!r}" for n, v in (("x", x), ("xdot", xdot), ("P1", P[1]),
                                                      ("P2", P[2])) if not math.isfinite(v)),
                       None)
            if bad:
                raise LoopFault("non_finite", f"non-finite measurement {bad}", cycle=cycle)
            try:
                if first:
                    self.controller.reset(inp)
                out = self.controller.step(inp)
            except EnvelopeError as exc:
                raise LoopFault("envelope", f"{exc}", cycle=cycle) from exc
            except ParameterError as exc:  # the controller refuses this state (e.g. a start
                raise LoopFault("refused", f"{exc}", cycle=cycle) from exc  # away from its table's)
            if not isinstance(out, ControlOutput):
                raise TypeError(f"controller {self.controller!r} returned {out!r}, not a "
                                "ControlOutput")
            bad = out.non_finite()
            if bad:
                raise LoopFault("non_finite", f"non-finite controller output {bad}",
                                cycle=cycle)
            commands = self._map(out)
        else:
            x_star = self.schedule.at(0.0)
            out = ControlOutput(0.0, 0.0)
            commands = {j: self._acc[j].to_target(targets[j] / self.config.steps_per_m)
                        for j in (1, 2)}
        clamped = int(any(c.clamped for c in commands.values()))
        compute = time.perf_counter() - t0

        seen = dict(self._last)
        t_io = self.clock.now()
        fault = None
        slipped = 0
        try:
            replies, latency = self._exchange(cycle, {j: c.steps for j, c in commands.items()})
            slipped = int(latency > self._slip_after_s)
            self._check_replies(cycle, replies)
        except LoopFault as exc:
            fault = exc  # the targets were sent: the cycle's row is written, then it stops
        io = self.clock.now() - t_io
        row = {
            "t": t_log, "x": x, "xdot": xdot, "x_star": x_star, "P1": P[1], "P2": P[2],
            "F_hat": out.F_hat_n, "F_tilde": out.F_tilde_n, "U1": out.U1_m3ps,
            "U2": out.U2_m3ps, "steps1_target": commands[1].steps,
            "steps2_target": commands[2].steps, "steps1": seen[1].steps,
            "steps2": seen[2].steps, "period": period, "compute": compute,
            "p1_raw_dmbar": seen[1].pressure_dmbar, "p2_raw_dmbar": seen[2].pressure_dmbar,
            "millis1_ms": seen[1].millis_ms, "millis2_ms": seen[2].millis_ms,
            "phase": phase, "overrun": self._overrun, "io": io, "clamped": clamped,
            "slipped": slipped,
        }
        columns = self._controller_columns(self.controller)
        if columns:
            # The controller's own columns (e.g. a sweep's level); -1 before control.
            row.update(self.controller.log_values(t_log) if phase == "control"
                       else {name: -1 for name, _ in columns})
        with interrupts_deferred(reraise=True):  # a row on disk is a row counted
            self.log.write(row)
            r.cycles += 1
            r.slipped += slipped
            r.period_s.append(period)
            r.compute_s.append(compute)
        self._overrun = 0
        if fault is not None:
            raise fault

    def _map(self, out: ControlOutput) -> dict:
        """Plunger targets -> whole steps (Remark 2 for flows)."""
        if out.plunger_target_m is not None:
            return {j: self._acc[j].to_target(out.plunger_target_m[j - 1]) for j in (1, 2)}
        if self._stepper is None:
            from bellowpair.compiled import Stepper

            self._stepper = Stepper()
        ctl, S, dt = self.config.control, self.config.syringe_area_m2, self.period
        commands = {}
        for j, U in ((1, out.U1_m3ps), (2, out.U2_m3ps)):
            x_s0 = self._acc[j].position_m
            if ctl.stepper_mapping == "gain":
                target = self._stepper.gain(U, x_s0, ctl.k_U, dt, S)
            else:
                target = self._stepper.min_jerk_2dt(U, x_s0, dt, S)
            commands[j] = self._acc[j].to_target(target)
        return commands

    def _exchange(self, cycle: int, steps: dict) -> tuple:
        """Send both targets, then read both replies, each within the watchdog; returns the
        replies and the longest time from a request to its reply being read [s]."""
        watchdog = self.config.safety.watchdog_s
        sent_at = {}
        latency = 0.0
        try:
            for j, n in steps.items():
                pump = self.pumps[j]
                pump.send(pump.protocol.step_request(n))
                sent_at[j] = Deadline(watchdog, clock=self.clock.now)
            replies = {}
            for j, pump in self.pumps.items():
                frame = pump.read_frame(sent_at[j], waited_for=f"step reply to S{steps[j]}")
                self._received_s[j] = self.clock.now()
                latency = max(latency, sent_at[j].elapsed())
                if not isinstance(frame, StepReply):
                    raise UnexpectedFrame(frame, f"the step reply to S{steps[j]}",
                                          port=pump.port, key=pump.key)
                replies[j] = frame
        except PumpError as exc:
            raise _fault_from(exc, cycle) from exc
        previous = dict(self._sent)
        self._sent.update(steps)
        self._previous_targets = previous
        return replies, latency

    def _check_replies(self, cycle: int, replies: dict) -> None:
        tol = self.config.safety.step_follow_tolerance_steps
        for j, frame in replies.items():
            pump = self.pumps[j]
            where = dict(port=pump.port, key=pump.key, cycle=cycle)
            if frame.millis_ms < self._millis[j]:
                raise LoopFault("implausible", f"the board's millis() went back from "
                                f"{self._millis[j]} to {frame.millis_ms} ms (did it reset?)",
                                **where)
            before, target = self._last[j].steps, self._previous_targets[j]
            if limit_switch_hit(before, target, frame.steps, tol):
                detail = (f"probable limit-switch hit: the step count jumped to "
                          f"{frame.steps} from {before} (target {target}, tolerance {tol} "
                          "steps), as the newer firmware's count does when a limit switch "
                          "backs the plunger off 2 mm and disables the driver")
                previous_s = self._previous_received_s[j]
                if previous_s is not None:
                    stall = ((self._received_s[j] - previous_s)
                             - (frame.millis_ms - self._millis[j]) / 1000.0)
                    if stall > 0.2:
                        detail += f"; the board's clock stalled {stall:.2f} s"
                raise LoopFault("limit_switch", detail, **where)
            # (After the limit switch's jump: the 2 mm back-off moves the pressure fast.)
            try:
                self._guard[j].check(frame, f"actuator {j}'s pressure")
            except PressureFault as exc:
                raise _fault_from(exc, cycle) from exc
            lag = abs(frame.steps - self._previous_targets[j])
            if lag > tol:
                raise LoopFault("step_follow", f"step count {frame.steps} is {lag} steps from "
                                f"its target {self._previous_targets[j]} (tolerance {tol}: "
                                "a limit switch may have stopped the driver)", **where)
            self._millis[j] = frame.millis_ms
            self._last[j] = frame
        self._previous_received_s = dict(self._received_s)

    def _summary(self, r: LoopResult) -> dict:
        def pct(values, q):
            if not values:
                return None
            s = sorted(values)
            return s[min(len(s) - 1, int(round(q * (len(s) - 1))))]

        return {"status": r.status, "cycles": r.cycles, "control_cycles": r.control_cycles,
                "overruns": r.overruns, "slipped_cycles": r.slipped,
                "sample_rate_hz": self.config.control.sample_rate_hz,
                "unconfirmed_stops": [{"key": e.key, "port": e.port} for e in r.unconfirmed],
                "compute_p50_s": pct(r.compute_s, 0.5), "compute_p99_s": pct(r.compute_s, 0.99),
                "zero_offsets_pa": {str(j): self._zero[j] for j in (1, 2)},
                "controller": getattr(self.controller, "name", type(self.controller).__name__),
                "fault": None if r.fault is None else {
                    "kind": r.fault.kind, "port": r.fault.port, "key": r.fault.key,
                    "cycle": r.fault.cycle, "detail": r.fault.detail}}
