"""The host loop: one fixed-rate cycle of measure -> control -> command -> log, with the
pumps stopped first whenever anything goes wrong.

:class:`HostLoop` is given everything it talks to -- the clock, the pump transports (one per
actuator, already started and calibrated), the position source, the controller and the
run log -- so the same code runs in real time against the rig or the pty emulator
(:class:`~.clock.MonotonicClock`) and faster than real time against an in-process emulator
(a simulated clock).

The rig has one pump per actuator of its model (``N`` of them, in the model file's order:
side ``j`` fills actuator ``j``; the paper's pair is ``N = 2``), and every step below is the
same for each.  A run has three phases, all logged (extra column ``phase``), all under the
same safety checks:

``prefill``
    Calibration leaves every actuator emptied at step 0, and the firmware refuses targets
    below 10 steps: every plunger is ramped to ``syringe.start_steps`` at
    ``syringe.prefill_rate_steps_per_s``, so that the controller can later move fluid both
    ways.
``hold``
    Every plunger holds the start for ``control.start_hold_s``; each sensor's mean reading
    over the second half of the hold becomes its zero offset (the experiments' host
    subtracted each sensor's value at the start position), so ``P1 .. PN`` are relative to
    the start (or to the atmosphere: ``control.pressure_reference``).
``control``
    The controller runs.  Log time ``t`` is 0 at the planned start of control (negative
    before; the first control cycle is within one period of it, later only if an overrun
    re-anchored the grid), and the setpoint schedule's time is the same ``t``.

One cycle (period ``T = 1 / control.sample_rate_hz``, on a grid ``t0 + k T`` of the clock):

1. read the position source (a stale or missing sample is a fault) and update the filtered
   differentiator from the source's own timestamps;
2. take the pressures of the latest step replies, minus their zero offsets, optionally
   low-passed;
3. run the controller (the energy-shaping controller: steps 1-3 in one generated C
   function, :mod:`.cycle`, unless ``control.cycle = "python"``); for flows, map ``U1 .. UN`` to plunger targets with Remark 2
   (``control.stepper_mapping``: the experiments' ``k_U`` form or the minimum-jerk 2 dt form,
   ``x_s0`` the last unrounded target) and round them to whole steps, keeping the remainder
   (:class:`~.steps.StepAccumulator`);
   Each target is at most the board's real move per cycle from the previous one
   (``firmware.steps_per_tick``, ~62 steps per tick); a clamp is logged (``clamped``);
4. send every target, then read every reply (the newer firmware services one line per
   tick and answers ~15 ms after it: 15-63 ms, and a whole tick later when it misses one:
   sending them all first keeps the waits in parallel), each bounded by
   ``safety.watchdog_s``; a reply later than 1.3 ticks is a slip, counted (``slipped``),
   not a fault;
5. check every reply (:mod:`~.safety`): a wrapped 16-bit pressure field (>= 3276.8 mbar),
   the pressure limit, an implausible pressure jump (an aliased reading), a board clock
   that goes back, the newer firmware's limit-switch jump of the step count, a step count
   that stops following its target; write the cycle's row (to the run log's writer
   thread, which writes it at once and fsyncs every ``safety.log_fsync_interval_s``; a
   full queue or a failed write is a fault);
6. sleep until the next grid point.  A cycle that ends after it is an overrun: it is logged
   (column ``overrun`` of the next row), warned about, and the grid is re-anchored half a
   period after the late cycle ended -- the loop never races to catch up.  Why half a
   period: the newer firmware answers on its own 20.83 Hz tick, so a cycle overruns when
   that tick falls late in it; re-anchored, the tick falls mid-cycle, and the two clocks
   (20.84 vs 20.83 Hz) take about a minute to drift back into the bad phase.

Row ``k`` (a :class:`CycleRecord`) is the controller's view and decision: the measurements it
used (``P1 .. PN``, ``steps1 .. stepsN`` and the raw fields come from the replies of the previous
exchange) and the targets it sent. A cycle whose exchange faults still gets its row (its
targets were sent); the faulting reply is described in the end reason. ``compute`` is the
host's own work in the cycle (position, filters, controller, mapping; not the waits for the
pumps or the log's fsync), ``io`` the time spent in the exchange.

Faults (:class:`LoopFault`): a reply missing beyond the watchdog, a malformed or implausible
frame, an ``L`` frame, a pressure beyond the limit, a non-finite estimate, a state outside the
model's validity envelope, a failed position source, a vanished port.  On a fault, and on
Ctrl-C / SIGTERM (:func:`~.shutdown.install_sigterm`), and at the end of the run, every pump
is stopped *before* anything else, and the stop is confirmed, never assumed
(:func:`~.shutdown.stop_all`: ``SClosed`` re-sent until each pump's ``D`` frame, bounded);
then the log is closed with the reason, and :meth:`HostLoop.run` returns a
:class:`LoopResult` that says what happened on which port.  A pump that never confirms is
reported at CRITICAL, in the log's end reason ("STOP NOT CONFIRMED ... cut its power") and
by the exit status 3.

The contracts of the cycle are explicit: the controller is a
:class:`~.controllers.LoopController`, whose hooks (log columns and values, setpoint and start
checks, duration, description) the loop calls directly; the step exchange is the transport's
(:meth:`~.transport.SerialTransport.send_step`, :meth:`~.transport.SerialTransport.receive_step`);
each cycle is one :class:`CycleRecord`, which also says the run log's columns and units.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import statistics
import time
import types
from dataclasses import dataclass, field
from typing import Mapping

from bellowpair.model import EnvelopeError
from bellowpair.model.errors import ParameterError
from bellowpair.stats import percentile
from bellowpair.model.validate import real

from .clock import Clock
from bellowpair.firmware_host.config import RigConfig
from .controllers import ControlInput, ControlOutput, EnergyShapingController, LoopController
from .errors import (EXIT_STOP_UNCONFIRMED, MalformedFrame, PortError, PressureFault,
                     PumpError, PumpFault, PumpTimeout, UnexpectedFrame)
from .filters import FilteredDifferentiator, make_lowpass
from .position import PositionError, PositionSource
from .runlog import RunLog, RunLogWriteError, raw_columns, standard_columns, standard_units
from .safety import PressureGuard, limit_switch_hit
from .schedule import SetpointSchedule
from .shutdown import Terminated, interrupts_deferred, stop_all, unconfirmed_stops
from .steps import StepAccumulator

__all__ = ["HostLoop", "LoopFault", "LoopResult", "CycleRecord", "PHASES"]

log = logging.getLogger(__name__)

#: The loop's phases, in order.
PHASES = ("prefill", "hold", "control")


def _loop_column(unit: str):
    """A :class:`CycleRecord` field that is one of the loop's own columns, with its unit."""
    return field(metadata={"unit": unit})


@functools.lru_cache(maxsize=16)
def _per_actuator_names(n: int):
    """The per-actuator column names of ``n`` pumps, by the record's tuple fields
    (``"P"`` -> ``("P1", ..., "Pn")``): built once per ``n``, read-only, read by every
    cycle's row."""
    sides = range(1, n + 1)
    return types.MappingProxyType({
        "P": tuple(f"P{j}" for j in sides),
        "U": tuple(f"U{j}" for j in sides),
        "steps_target": tuple(f"steps{j}_target" for j in sides),
        "steps": tuple(f"steps{j}" for j in sides),
        "p_raw_dmbar": tuple(f"p{j}_raw_dmbar" for j in sides),
        "millis_ms": tuple(f"millis{j}_ms" for j in sides)})


@dataclass(frozen=True)
class CycleRecord:
    """One cycle of the loop, as it is logged: one record, one row of the run log.

    The run log's columns, in file order: the standard ones
    (:func:`~.runlog.standard_columns`, then :func:`~.runlog.raw_columns` for the rig's
    ``N`` pumps; the pair's :data:`~.runlog.COLUMNS`, :data:`~.runlog.RAW_COLUMNS`: the
    record is checked against them), then the loop's own (each with its unit), then the
    controller's own columns (:attr:`~.controllers.LoopController.log_columns`, values in
    :attr:`controller`).  A per-actuator quantity is one tuple field (``P``: ``P1 .. PN``).
    :meth:`extra_columns` and :meth:`standard_units` are what the run log is opened with
    (:meth:`HostLoop.open_log`), :meth:`row` what is written.

    Row ``k`` is the controller's view and decision: the measurements it used (``P1 ..
    PN``, ``steps1 .. stepsN`` and the raw fields come from the replies of the previous
    exchange) and the targets it sent.

    Attributes
    ----------
    t, x, xdot, x_star, F_hat, F_tilde : float
        See :data:`~.runlog.UNITS`.
    P : tuple of float
        ``P1 .. PN`` [Pa], relative to the configured reference (:meth:`standard_units`).
    U : tuple of float
        ``U1 .. UN`` [m^3/s].
    steps_target, steps : tuple of int
        ``steps1_target ..`` and ``steps1 ..`` [steps].
    period, compute : float
    p_raw_dmbar, millis_ms : tuple of int
        The raw fields of the replies the measurements came from (``p1_raw_dmbar ..``,
        ``millis1_ms ..``).
    phase : str
        ``"prefill"``, ``"hold"`` or ``"control"``.
    overrun, clamped, slipped : int
        0 or 1.
    io : float
        Time spent in the exchange [s].
    received : tuple of float
        ``received1_s ..``: when each reply the row's measurements came from was read [s,
        log time; NaN before the first]: with the board's ``millis()``, it places the
        pressure reading and the step count on the host's clock (identification does).
    controller : dict
        The controller's own columns -> values (-1 before control).
    """

    t: float
    x: float
    xdot: float
    x_star: float
    P: tuple
    F_hat: float
    F_tilde: float
    U: tuple
    steps_target: tuple
    steps: tuple
    period: float
    compute: float
    p_raw_dmbar: tuple
    millis_ms: tuple
    phase: str = _loop_column("prefill | hold | control")
    overrun: int = _loop_column("1 if the previous cycle ended after this one was due")
    io: float = _loop_column("s (waiting for the step replies)")
    clamped: int = _loop_column("1 if a step target was clamped to the firmware's limits "
                                "or to the move the board makes in one cycle")
    slipped: int = _loop_column("1 if a reply came later than one firmware tick after its "
                                "request (the firmware missed a tick)")
    received: tuple = ()
    controller: dict = field(default_factory=dict)

    @classmethod
    def columns(cls, controller: LoopController | None = None,
                n_actuators: int = 2) -> tuple:
        """Every column of the run log of ``n_actuators`` pumps, in file order (with
        ``controller``'s own)."""
        return (standard_columns(n_actuators) + raw_columns(n_actuators)
                + tuple(name for name, _ in cls.extra_columns(controller, n_actuators)))

    @classmethod
    def extra_columns(cls, controller: LoopController | None = None,
                      n_actuators: int = 2) -> tuple:
        """The ``(name, unit)`` of the columns after the run log's standard ones for
        ``n_actuators`` pumps: the loop's, ``received1_s .. receivedN_s``, then
        ``controller``'s own (:attr:`~.controllers.LoopController.log_columns`; None: the
        default controller's, none)."""
        own = tuple((f.name, f.metadata["unit"]) for f in dataclasses.fields(cls)
                    if "unit" in f.metadata)
        received = _received_columns(n_actuators)
        return own + received + (tuple(controller.log_columns) if controller is not None
                                 else ())

    @staticmethod
    def standard_units(config: RigConfig) -> dict:
        """The units of the standard columns that the loop makes precise: ``P1 .. PN``
        relative to ``control.pressure_reference`` (the atmosphere, or each sensor's mean
        reading over the start hold)."""
        ctl = config.control
        reference = (f"the atmosphere, control.atmosphere_mbar = {ctl.atmosphere_mbar:g} mbar"
                     if ctl.pressure_reference == "atmosphere" else
                     "each sensor's mean reading over the start hold")
        return {f"P{j}": f"Pa (relative to {reference})" for j in config.sides}

    @classmethod
    def units(cls, config: RigConfig, controller: LoopController | None = None) -> dict:
        """Column -> unit, for every column (:meth:`columns`)."""
        return {**standard_units(config.n_actuators), **cls.standard_units(config),
                **dict(cls.extra_columns(controller, config.n_actuators))}

    def row(self) -> dict:
        """The run log's row: column -> value, in file order.  (Shallow:
        ``dataclasses.asdict`` deep-copies, 20 us a cycle against a few us for this, on the
        loop's hot path.)"""
        values = {"t": self.t, "x": self.x, "xdot": self.xdot, "x_star": self.x_star}
        names = _per_actuator_names(len(self.P))
        values.update(zip(names["P"], self.P))
        values["F_hat"], values["F_tilde"] = self.F_hat, self.F_tilde
        for name in ("U", "steps_target", "steps"):
            values.update(zip(names[name], getattr(self, name)))
        values["period"], values["compute"] = self.period, self.compute
        values.update(zip(names["p_raw_dmbar"], self.p_raw_dmbar))
        values.update(zip(names["millis_ms"], self.millis_ms))
        for name in _LOOP_FIELDS:
            values[name] = getattr(self, name)
        received = self.received or (math.nan,) * len(self.P)
        values.update(zip(_received_names(len(self.P)), received))
        values.update(self.controller)
        return values


@functools.lru_cache(maxsize=16)
def _received_columns(n: int) -> tuple:
    """``(received{j}_s, unit)`` for ``n`` pumps."""
    return tuple((f"received{j}_s", f"s (log time pump {j}'s reply was read)")
                 for j in range(1, n + 1))


@functools.lru_cache(maxsize=16)
def _received_names(n: int) -> tuple:
    return tuple(name for name, _ in _received_columns(n))


#: The record's loop columns (those with a unit of their own), in order.
_LOOP_FIELDS = tuple(f.name for f in dataclasses.fields(CycleRecord) if "unit" in f.metadata)


def _check_record_order() -> None:
    # The row's standard columns are the run log's, in its order, for any N.
    for n in (1, 2, 3):
        probe = CycleRecord(0.0, 0.0, 0.0, 0.0, (0.0,) * n, 0.0, 0.0, (0.0,) * n, (0,) * n,
                            (0,) * n, 0.0, 0.0, (0,) * n, (0,) * n, "control", 0, 0.0, 0, 0)
        assert tuple(probe.row()) == CycleRecord.columns(None, n), \
            "CycleRecord.row() must give the run log's columns in order"


_check_record_order()


class LoopFault(RuntimeError):
    """Why the loop stopped the pumps.

    Attributes
    ----------
    kind : str
        ``"watchdog"``, ``"malformed"``, ``"limit_frame"``, ``"limit_switch"``,
        ``"over_pressure"``, ``"pressure_jump"``, ``"step_follow"``, ``"implausible"``,
        ``"unexpected"``, ``"port"``, ``"position"``, ``"non_finite"``, ``"envelope"``,
        ``"refused"`` (the controller refused the state it was given) or ``"log"`` (the
        run log could not take a row: a disk error, or its writer's queue full).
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
    return LoopFault(kind, exc.detail, port=exc.port, key=exc.key, cycle=cycle)


def _check_controller_type(controller) -> None:
    if controller is not None and not isinstance(controller, LoopController):
        raise TypeError(f"controller must be a LoopController (bellowpair.firmware_host."
                        f"controllers), got {controller!r}")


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
        Actuator side (``1 .. N``, the configuration's :attr:`~.config.RigConfig.sides`) ->
        a started, calibrated pump transport (:class:`~.transport.SerialTransport`, or one of
        the same interface: ``port``, ``key``, ``send_step``, ``receive_step``, ``close``,
        ``stop_error``).
    position : PositionSource
    clock : Clock
        Real or simulated; every wait and timestamp of the loop comes from it.
    log : RunLog
        Opened with the columns of :class:`CycleRecord` for the rig's pumps (see
        :meth:`open_log`); closed by :meth:`run`.
    initial : mapping
        Side -> the last frame each pump sent (its ``CalibrationDone``): the step count and
        pressure before the first exchange.
    controller : LoopController, optional
        Any subclass of :class:`~.controllers.LoopController`.  Default:
        :class:`~.controllers.EnergyShapingController` with the configuration's model
        (:attr:`~.config.RigConfig.compiled_model`), gains and ``control.law``
        (:meth:`~.controllers.EnergyShapingController.from_config`).
    schedule : SetpointSchedule, optional
        Default: the configuration's ``[setpoint]``; validated against the stroke here,
        before anything moves.
    duration_s : float, optional
        Control time [s]; default: the controller's
        :attr:`~.controllers.LoopController.duration_s`, else the schedule's last breakpoint
        plus 10 s (a constant setpoint needs it).
    prefill : bool
        Run the pre-fill and hold phases (False: control starts at once, from the current
        plunger positions, with the first readings as zero offsets).
    on_phase : callable, optional
        Called with the phase's name when a phase starts (e.g. to hang the mass on an
        emulated rig when control starts, as the experiments did).
    on_cycle : callable, optional
        Called after each cycle's row is in the log, with the log time ``t`` [s] and the
        control duration [s] (a progress bar: it must be quick; it runs in the cycle).
    """

    def __init__(self, config: RigConfig, pumps: Mapping[int, object],
                 position: PositionSource, *, clock: Clock, log: RunLog,
                 initial: Mapping[int, object], controller: LoopController | None = None,
                 schedule: SetpointSchedule | None = None, duration_s: float | None = None,
                 prefill: bool = True, on_phase=None, on_cycle=None):
        if not isinstance(config, RigConfig):
            raise TypeError(f"config must be a RigConfig, got {config!r}")
        sides = config.sides
        if sorted(pumps) != list(sides) or sorted(initial) != list(sides):
            raise ValueError(f"pumps and initial must map the sides {', '.join(map(str, sides))} "
                             f"(the model's actuators), got {sorted(pumps)} and "
                             f"{sorted(initial)}")
        self.config = config
        self._sides = sides
        self.pumps = {j: pumps[j] for j in sides}
        self.position = position
        self.clock = clock
        self.log = log
        _check_controller_type(controller)
        missing = [c for c in CycleRecord.columns(controller, config.n_actuators)
                   if c not in log.columns]
        if missing:
            raise ValueError(f"the run log lacks the loop's columns {missing}: open it with "
                             "HostLoop.open_log")
        self.controller = (controller if controller is not None
                           else EnergyShapingController.from_config(config))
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
            duration_s = self.controller.duration_s or schedule.end_s + 10.0
        self.duration_s = real("duration_s", duration_s, lambda v: v > 0, "> 0 s")
        self.prefill = bool(prefill)
        self.on_phase = on_phase
        self.on_cycle = on_cycle
        self._phase = None
        self.period = config.sample_period_s

        syr, fw = config.syringe, config.firmware
        max_move = fw.max_move_steps(self.period)
        self._acc = {j: StepAccumulator(config.steps_per_m, syr.min_steps, syr.max_steps,
                                        initial_steps=int(initial[j].steps),
                                        max_move_steps=max_move)
                     for j in sides}
        # A reply later than this after its request means the firmware missed a tick.
        self._slip_after_s = 1.3 / fw.tick_hz
        self._guard = {j: PressureGuard.for_pump(config, self.pumps[j]) for j in sides}
        for j in sides:
            self._guard[j].check(initial[j], "the calibration's last pressure")
        self._last = {j: initial[j] for j in sides}  # latest frame with steps and pressure
        self._last_received_s = {j: None for j in sides}  # when each of those was read
        self._sent = {j: int(initial[j].steps) for j in sides}  # the firmware's target
        self._millis = {j: initial[j].millis_ms for j in sides}
        # Until the hold has measured the start, pressures are relative to calibration's end.
        self._zero = {j: initial[j].pressure_abs_pa for j in sides}
        self._velocity = FilteredDifferentiator(config.filters.velocity_cutoff_hz)
        self._pfilter = {j: make_lowpass(config.filters.pressure_cutoff_hz) for j in sides}
        self._last_t_source: float | None = None
        # A position sample older than this is a fault (read every cycle: computed once).
        self._stale_limit_s = max(config.position.stale_after_s, config.safety.watchdog_s)
        self._overrun = 0
        self._stepper = None
        self.result: LoopResult | None = None
        from .cycle import CompiledCycle

        #: The generated control cycle (:mod:`.cycle`), or None: the Python path, for
        #: :attr:`cycle_reason`.  :attr:`compiled_cycles` counts the cycles it computed.
        self._compiled, self.cycle_reason = CompiledCycle.for_loop(
            config, self.controller, self._velocity, [self._pfilter[j] for j in sides],
            [self._acc[j] for j in sides])
        self.compiled_cycles = 0

    # ------------------------------------------------------------------ public

    @staticmethod
    def check_controller(config: RigConfig, controller: LoopController,
                         schedule: SetpointSchedule, *, prefill: bool = True) -> None:
        """What a controller can refuse before anything moves: the number of pumps it drives
        (:attr:`~.controllers.LoopController.n_actuators`), the rig's model (an open-loop
        table's, :meth:`~.controllers.LoopController.check_model`), the setpoints (an open-loop
        table's calibrated range) and, with the pre-fill, where it will leave the plungers
        (``syringe.start_steps``, which a table or a sweep is relative to).

        Raises
        ------
        ParameterError
            Naming the quantity, its value and what is allowed.
        """
        n = getattr(controller, "n_actuators", None)
        if n is not None and n != config.n_actuators:
            raise ParameterError(
                f"controller {controller.name} actuators", n,
                f"{config.n_actuators}, the actuators of the rig's model {config.model.name} "
                f"({', '.join(config.actuator_names)})")
        controller.check_model(config.model)
        controller.check_setpoints(schedule)
        if prefill:
            start_m = config.syringe.start_steps / config.steps_per_m
            controller.check_start(tuple(start_m for _ in config.sides))

    @classmethod
    def open_log(cls, path, config: RigConfig, *, controller=None,
                 metadata: dict | None = None, overwrite: bool = False) -> RunLog:
        """A :class:`RunLog` with the columns and units of :class:`CycleRecord` (the
        controller's own ``log_columns`` included) and the configuration as metadata.

        Parameters
        ----------
        path : str or Path
        config : RigConfig
        controller : LoopController, optional
            The controller the loop will run (None: the default, energy shaping).
        metadata : dict, optional
            Merged into the sidecar's metadata.
        overwrite : bool
        """
        _check_controller_type(controller)
        meta = {"config": config.as_dict(), "model": config.model_summary(),
                "controller": (controller.name if controller is not None
                               else EnergyShapingController.name)}
        details = (controller.describe() if controller is not None else
                   EnergyShapingController.details(config.control.law,
                                                   config.control.law_inputs))
        if details is not None:
            meta["controller_details"] = details
        meta.update(metadata or {})
        return RunLog(path, CycleRecord.extra_columns(controller, config.n_actuators),
                      metadata=meta,
                      overwrite=overwrite, units=CycleRecord.standard_units(config),
                      n_actuators=config.n_actuators,
                      fsync_interval_s=config.safety.log_fsync_interval_s)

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
                if self._compiled is not None:  # the state back to its Python owners
                    try:
                        self._compiled.sync()
                    except Exception as exc:  # noqa: BLE001 -- the log must still close
                        log.error("handing the compiled cycle's state back failed: %s", exc)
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
        before any confirmation is awaited (one silent pump must not delay the others'
        stops); bounded, never raises.  Returns "KEY on PORT" -> confirmation frame or None."""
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
        sides = self._sides
        if self.prefill:
            begin = {j: self._acc[j].steps for j in sides}
            ramp_s = max(abs(start_steps - b) for b in begin.values()) / rate
        else:
            ramp_s = hold_s = 0.0
        # Phase changes fall on grid points, so the first control cycle is at t = 0.
        t_hold = now + math.ceil(ramp_s / self.period - 1e-9) * self.period
        t_control = t_hold + math.ceil(hold_s / self.period - 1e-9) * self.period
        readings = {j: [] for j in sides}
        self._t_control = t_control
        while True:
            due, start = self._wait_cycle(r)
            if due >= t_control - 1e-9:
                break
            if due < t_hold - 1e-9:
                phase = "prefill"
                f = min(1.0, (due - now + self.period) / ramp_s) if ramp_s else 1.0
                targets = {j: begin[j] + f * (start_steps - begin[j]) for j in sides}
            else:
                phase = "hold"
                targets = {j: float(start_steps) for j in sides}
                if due >= t_hold + hold_s / 2 - 1e-9:
                    for j in sides:
                        readings[j].append(self._last[j].pressure_abs_pa)
            self._cycle(r, phase, start, targets=targets)
        ctl = self.config.control
        for j in sides:
            if ctl.pressure_reference == "atmosphere":
                self._zero[j] = ctl.atmosphere_mbar * 100.0
            else:
                values = readings[j] or [self._last[j].pressure_abs_pa]
                self._zero[j] = statistics.fmean(values)
            self._pfilter[j].reset()  # the filter starts from the zeroed readings
        log.info("pressure references (%s): %s absolute", ctl.pressure_reference,
                 ", ".join(f"P{j} {self._zero[j]:.1f} Pa" for j in sides))
        self._zero_list = [self._zero[j] for j in sides]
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

    def _read_position(self, cycle: int, now: float):
        """The position source's latest sample, checked fresh; and whether it is newer
        than the last one differentiated."""
        try:
            sample = self.position.read()
        except PositionError as exc:
            raise LoopFault("position", str(exc), cycle=cycle) from exc
        age = now - sample.received_s
        if age > self._stale_limit_s:
            raise LoopFault("position", f"the latest position sample from "
                            f"{self.position.name} is {age:.3f} s old (limit "
                            f"{self._stale_limit_s:g} s)", cycle=cycle)
        return sample, self._last_t_source is None or sample.t_s > self._last_t_source

    def _differentiate(self, sample, new: bool):
        if new:
            xdot = self._velocity.update(sample.t_s, sample.x_m)
            self._last_t_source = sample.t_s
        else:  # the same frame again (a source slower than the loop): keep the estimate
            xdot = self._velocity.value
        return sample.x_m, xdot

    def _pressures(self, dt: float):
        out = {}
        for j in self._sides:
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
        sample, new = self._read_position(cycle, start)
        t_log = start - self._t_control
        sides = self._sides
        fast = None
        if phase == "control" and not first and self._compiled is not None:
            x_star = self.schedule.at(max(0.0, t_log))
            fast = self._compiled.step(
                sample.x_m, sample.t_s, new, [self._last[j].pressure_abs_pa for j in sides],
                self._zero_list, period, x_star)
        if fast is not None:  # the generated cycle (firmware_host.cycle)
            if new:
                self._last_t_source = sample.t_s
            x = sample.x_m
            xdot, P_seq, F_hat, F_tilde, U, steps_seq, clamped = fast
            self.compiled_cycles += 1
        else:
            x, xdot = self._differentiate(sample, new)
            P = self._pressures(period)
            x_star, out, commands = self._control_python(cycle, phase, first, t_log, period,
                                                         x, xdot, P, targets)
            F_hat, F_tilde, U = out.F_hat_n, out.F_tilde_n, out.U_m3ps
            P_seq = tuple(P[j] for j in sides)
            steps_seq = tuple(commands[j].steps for j in sides)
            clamped = int(any(c.clamped for c in commands.values()))
        compute = time.perf_counter() - t0
        steps = dict(zip(sides, steps_seq))

        seen = dict(self._last)
        seen_s = dict(self._last_received_s)
        # The targets in force while the replies below were made: those sent last cycle.
        in_force = dict(self._sent)
        t_io = self.clock.now()
        fault = None
        slipped = 0
        try:
            replies, received_s, latency = self._exchange(cycle, steps)
            self._sent = steps
            slipped = int(latency > self._slip_after_s)
            self._check_replies(cycle, replies, received_s, in_force)
        except LoopFault as exc:
            fault = exc  # the targets were sent: the cycle's row is written, then it stops
        io = self.clock.now() - t_io
        # The controller's own columns (e.g. a sweep's level); -1 before control.
        own = (self.controller.log_values(t_log) if phase == "control"
               else {name: -1 for name, _ in self.controller.log_columns})
        record = CycleRecord(
            t=t_log, x=x, xdot=xdot, x_star=x_star, P=P_seq,
            F_hat=F_hat, F_tilde=F_tilde, U=tuple(U),
            steps_target=steps_seq,
            steps=tuple(seen[j].steps for j in sides), period=period, compute=compute,
            p_raw_dmbar=tuple(seen[j].pressure_dmbar for j in sides),
            millis_ms=tuple(seen[j].millis_ms for j in sides), phase=phase,
            overrun=self._overrun, io=io, clamped=clamped, slipped=slipped,
            received=tuple(math.nan if seen_s[j] is None else seen_s[j] - self._t_control
                           for j in sides), controller=own)
        with interrupts_deferred(reraise=True):  # a row in the log is a row counted
            try:
                self.log.write(record.row())
            except RunLogWriteError as exc:  # the disk: stop the pumps, say why
                raise LoopFault("log", f"{exc} (the row of cycle {cycle} is not in the "
                                f"log)", cycle=cycle) from (fault or exc)
            r.cycles += 1
            r.slipped += slipped
            r.period_s.append(period)
            r.compute_s.append(compute)
        self._overrun = 0
        if fault is not None:
            raise fault
        if self.on_cycle is not None:
            self.on_cycle(t_log, self.duration_s)

    def _control_python(self, cycle: int, phase: str, first: bool, t_log: float,
                        period: float, x: float, xdot: float, P: dict, targets):
        """The cycle's control step on the Python path: ``(x_star, out, commands)``."""
        sides = self._sides
        if phase == "control":
            x_star = self.schedule.at(max(0.0, t_log))
            inp = ControlInput(
                t_s=t_log, dt_s=0.0 if first else period, x_m=x, xdot_mps=xdot,
                P_pa=tuple(P[j] for j in sides), x_star_m=x_star,
                plunger_m=tuple(self._last[j].steps / self.config.steps_per_m for j in sides),
                plunger_target_m=tuple(self._acc[j].position_m for j in sides))
            measured = (("x", x), ("xdot", xdot), *((f"P{j}", P[j]) for j in sides))
            bad = next((f"{n} = {v!r}" for n, v in measured if not math.isfinite(v)), None)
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
            n = len(sides)
            if out.n_actuators != n or (out.plunger_target_m is not None
                                        and len(out.plunger_target_m) != n):
                raise TypeError(f"controller {self.controller!r} returned {out!r}: expected "
                                f"{n} flows (and {n} plunger targets, if any), one per "
                                "actuator of the rig")
            bad = out.non_finite()
            if bad:
                raise LoopFault("non_finite", f"non-finite controller output {bad}",
                                cycle=cycle)
            commands = self._map(out)
        else:
            x_star = self.schedule.at(0.0)
            out = ControlOutput(U_m3ps=tuple(0.0 for _ in sides))
            commands = {j: self._acc[j].to_target(targets[j] / self.config.steps_per_m)
                        for j in sides}
        return x_star, out, commands

    def _map(self, out: ControlOutput) -> dict:
        """Plunger targets -> whole steps (Remark 2 for flows)."""
        if out.plunger_target_m is not None:
            return {j: self._acc[j].to_target(out.plunger_target_m[j - 1])
                    for j in self._sides}
        if self._stepper is None:
            from bellowpair.compiled import Stepper

            self._stepper = Stepper()
        ctl, S, dt = self.config.control, self.config.syringe_area_m2, self.period
        commands = {}
        for j, U in zip(self._sides, out.U_m3ps):
            x_s0 = self._acc[j].position_m
            if ctl.stepper_mapping == "gain":
                target = self._stepper.gain(U, x_s0, ctl.k_U, dt, S)
            else:
                target = self._stepper.min_jerk_2dt(U, x_s0, dt, S)
            commands[j] = self._acc[j].to_target(target)
        return commands

    def _exchange(self, cycle: int, steps: dict) -> tuple:
        """Send every target, then read every reply, each within the watchdog (the
        transport's :meth:`~.transport.SerialTransport.send_step` and
        :meth:`~.transport.SerialTransport.receive_step`).

        Returns
        -------
        replies : dict
            Side -> its :class:`~.protocol.StepReply`.
        received_s : dict
            Side -> when its reply was read [s, on the loop's clock].
        latency_s : float
            The longest time from a request to its reply being read [s].
        """
        watchdog = self.config.safety.watchdog_s
        replies, received_s, latency = {}, {}, 0.0
        try:
            sent = {j: self.pumps[j].send_step(n, watchdog) for j, n in steps.items()}
            for j, pump in self.pumps.items():
                replies[j] = pump.receive_step(sent[j])
                received_s[j] = self.clock.now()
                latency = max(latency, sent[j].deadline.elapsed())
        except PumpError as exc:
            raise _fault_from(exc, cycle) from exc
        return replies, received_s, latency

    def _check_replies(self, cycle: int, replies: dict, received_s: dict,
                       targets: dict) -> None:
        """Check each reply; accept it as the side's latest frame.

        Parameters
        ----------
        cycle : int
        replies, received_s : dict
            As :meth:`_exchange` returns them.
        targets : dict
            Side -> the target in force while the reply was made (the one sent in the
            previous exchange) [steps]: the step count moves from the last reply's towards
            it.
        """
        tol = self.config.safety.step_follow_tolerance_steps
        for j, frame in replies.items():
            pump = self.pumps[j]
            where = dict(port=pump.port, key=pump.key, cycle=cycle)
            if frame.millis_ms < self._millis[j]:
                raise LoopFault("implausible", f"the board's millis() went back from "
                                f"{self._millis[j]} to {frame.millis_ms} ms (did it reset?)",
                                **where)
            before, target = self._last[j].steps, targets[j]
            if limit_switch_hit(before, target, frame.steps, tol):
                detail = (f"probable limit-switch hit: the step count jumped to "
                          f"{frame.steps} from {before} (target {target}, tolerance {tol} "
                          "steps), as the newer firmware's count does when a limit switch "
                          "backs the plunger off 2 mm and disables the driver")
                previous_s = self._last_received_s[j]
                if previous_s is not None:
                    stall = ((received_s[j] - previous_s)
                             - (frame.millis_ms - self._millis[j]) / 1000.0)
                    if stall > 0.2:
                        detail += f"; the board's clock stalled {stall:.2f} s"
                raise LoopFault("limit_switch", detail, **where)
            # (After the limit switch's jump: the 2 mm back-off moves the pressure fast.)
            try:
                self._guard[j].check(frame, f"actuator {j}'s pressure")
            except PressureFault as exc:
                raise _fault_from(exc, cycle) from exc
            lag = abs(frame.steps - target)
            if lag > tol:
                raise LoopFault("step_follow", f"step count {frame.steps} is {lag} steps from "
                                f"its target {target} (tolerance {tol}: "
                                "a limit switch may have stopped the driver)", **where)
            self._millis[j] = frame.millis_ms
            self._last[j] = frame
            self._last_received_s[j] = received_s[j]

    def _summary(self, r: LoopResult) -> dict:
        return {"status": r.status, "cycles": r.cycles, "control_cycles": r.control_cycles,
                "overruns": r.overruns, "slipped_cycles": r.slipped,
                "sample_rate_hz": self.config.control.sample_rate_hz,
                "unconfirmed_stops": [{"key": e.key, "port": e.port} for e in r.unconfirmed],
                "compute_p50_s": percentile(r.compute_s, 50),
                "compute_p99_s": percentile(r.compute_s, 99),
                "zero_offsets_pa": {str(j): self._zero[j] for j in self._sides},
                "controller": self.controller.name,
                "fault": None if r.fault is None else {
                    "kind": r.fault.kind, "port": r.fault.port, "key": r.fault.key,
                    "cycle": r.fault.cycle, "detail": r.fault.detail}}
