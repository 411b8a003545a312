"""The sections of a rig's configuration: one frozen dataclass per TOML table.

Each validates itself at construction, naming the quantity by its dotted key in the file
(``syringe.max_steps``, ``pumps.LHS.side``) with :mod:`bellowpair.model.validate`.  The fields are
the file's keys and their defaults (the loader, :mod:`.loader`, derives the tables' known
keys, defaults and required keys from them; a field with ``metadata={"file": False}`` is not
a key of the file).
"""

from __future__ import annotations

import math
from dataclasses import InitVar, KW_ONLY, dataclass, field

from bellowpair.firmware_host.protocol import (CLOSE_COMMAND, FIRMWARE_MIN_STEPS,
                                               MAX_NUMBER_DIGITS, MAX_PRESSURE_DMBAR,
                                               LegacyAsciiProtocol, check_key)
from bellowpair.firmware_host.schedule import SetpointSchedule
from bellowpair.model import GAIN_PRESETS, Gains
from bellowpair.model.controller import LAW_INPUT_DEFAULTS, LAW_INPUTS, LAWS
from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import address, choice, flag, integer, is_integer, port, real, string

__all__ = ["PumpConfig", "SyringeConfig", "ControlConfig", "FilterConfig", "SafetyConfig",
           "FirmwareConfig", "PositionConfig", "SetpointConfig", "STEPPER_MAPPINGS",
           "PRESSURE_REFERENCES", "POSITION_SOURCES", "AXES", "TRAVEL_MAX_STEPS",
           "CALIBRATION_STOP_BAND_MBAR", "PRESSURE_CUTOFF_OFF"]

#: How the control cycle is computed (``control.cycle``).
CYCLES = ("compiled", "python")
STEPPER_MAPPINGS = ("gain", "min_jerk_2dt")
#: What the pressures P1 .. PN are relative to (ControlConfig.pressure_reference).
PRESSURE_REFERENCES = ("start", "atmosphere")
POSITION_SOURCES = ("emulator", "natnet")
AXES = ("x", "y", "z")
#: ``filters.pressure_cutoff_hz``'s word for no pressure filter (stored as None).
PRESSURE_CUTOFF_OFF = "off"


@dataclass(frozen=True)
class PumpConfig:
    """One pump.

    Attributes
    ----------
    key : str
        The firmware's three-letter key: the name of the actuator it fills in the rig's
        model file (checked by :class:`~.rig.RigConfig`, which knows the model).
    port : str
        Device path (``/dev/ttyACM0``, a pyserial URL), or ``"auto"``: discovered by key.
    side : int or None
        The actuator it fills, as its 1-based index in the model file's ``[[actuator]]``
        order (``P{side}``, ``U{side}``, ``steps{side}``).  Optional: it is the key's
        actuator's index, which :class:`~.rig.RigConfig` derives when it is left out
        (None) and checks when it is given.
    name : str, keyword only
        What errors call the entry until its key is valid (not stored): ``"pumps"``, or the
        file's ``"pumps[2]"``; then ``pumps.KEY.FIELD``.
    """

    key: str
    port: str
    side: int | None = None
    _: KW_ONLY
    name: InitVar[str] = "pumps"

    def __post_init__(self, name: str):
        try:
            check_key(self.key)
        except (TypeError, ValueError):
            raise ParameterError(f"{name}.key", self.key, "three ASCII letters, e.g. 'LHS'") \
                from None
        string(f"pumps.{self.key}.port", self.port,
               "a serial port path (e.g. '/dev/ttyACM0') or 'auto'")
        if self.side is not None:
            integer(f"pumps.{self.key}.side", self.side, lambda v: v >= 1,
                    ">= 1 (the index of the key's actuator in the model file; or no side: "
                    "it is derived from the key)")

    @property
    def auto(self) -> bool:
        """The port is to be found by handshake key."""
        return self.port == "auto"


@dataclass(frozen=True)
class SyringeConfig:
    """The syringe pumps (all alike).

    Attributes
    ----------
    inner_diameter_mm : float
        Syringe bore [mm], in (0, 100].
    steps_per_mm : float
        Steps per mm of plunger travel, in (0, 10000].
    min_steps, max_steps : int
        Step targets sent: ``FIRMWARE_MIN_STEPS (10) <= min_steps <= max_steps``.
    start_steps : int
        Where both plungers are brought after calibration, before control starts [steps],
        in ``[min_steps, max_steps]``.  Calibration leaves each actuator emptied at step 0,
        and the firmware refuses targets below 10: without a pre-fill, the controller could
        not take fluid out of either actuator.  Default 2000 (5 mm at 400 steps/mm).
    prefill_rate_steps_per_s : float
        Rate of the pre-fill ramp [steps/s], in (0, 1500] (below both firmwares' step-rate
        limits, so the step counts follow their targets).
    """

    inner_diameter_mm: float
    steps_per_mm: float
    max_steps: int
    min_steps: int = FIRMWARE_MIN_STEPS
    start_steps: int = 2000
    prefill_rate_steps_per_s: float = 1000.0

    def __post_init__(self):
        object.__setattr__(self, "inner_diameter_mm", real(
            "syringe.inner_diameter_mm", self.inner_diameter_mm, lambda v: 0 < v <= 100,
            "in (0, 100] mm (the paper's syringes: 27 mm)"))
        object.__setattr__(self, "steps_per_mm", real(
            "syringe.steps_per_mm", self.steps_per_mm, lambda v: 0 < v <= 10_000,
            "in (0, 10000] steps/mm (the legacy firmwares: 100 or 400)"))
        integer("syringe.min_steps", self.min_steps, lambda v: v >= FIRMWARE_MIN_STEPS,
                f">= {FIRMWARE_MIN_STEPS} steps (the firmware clamps lower targets)")
        integer("syringe.max_steps", self.max_steps,
                lambda v: self.min_steps <= v < 10 ** MAX_NUMBER_DIGITS,
                f"in [min_steps = {self.min_steps}, {10 ** MAX_NUMBER_DIGITS - 1}] steps")
        integer("syringe.start_steps", self.start_steps,
                lambda v: self.min_steps <= v <= self.max_steps,
                f"in [min_steps = {self.min_steps}, max_steps = {self.max_steps}] steps")
        object.__setattr__(self, "prefill_rate_steps_per_s", real(
            "syringe.prefill_rate_steps_per_s", self.prefill_rate_steps_per_s,
            lambda v: 0 < v <= 1500, "in (0, 1500] steps/s (below the firmwares' step-rate "
            "limits)"))

    @property
    def inner_diameter_m(self) -> float:
        """Syringe bore [m]."""
        return self.inner_diameter_mm * 1e-3

    @property
    def area_m2(self) -> float:
        """Syringe cross-section ``S = pi d^2 / 4`` [m^2] (Remark 2's ``S``)."""
        return math.pi * self.inner_diameter_m ** 2 / 4.0

    @property
    def steps_per_m(self) -> float:
        """Steps per metre of plunger travel."""
        return self.steps_per_mm * 1e3

    @property
    def stroke_m(self) -> float:
        """Plunger travel between ``min_steps`` and ``max_steps`` [m]."""
        return (self.max_steps - self.min_steps) / self.steps_per_m


@dataclass(frozen=True)
class ControlConfig:
    """Controller and stepper mapping.

    Attributes
    ----------
    gains : Gains
    gains_preset : str or None
        The preset the gains come from (changed by a table, if it has gains of its own).
    stepper_mapping : {"gain", "min_jerk_2dt"}
        ``"gain"``: ``Stepper.gain`` (the experiments: ``k_U`` times Remark 2's increment);
        ``"min_jerk_2dt"``: ``Stepper.min_jerk_2dt`` (Remark 2, ``k_U`` unused).
    k_U : float
        Gain on Remark 2's increment (> 0; the experiments: 6).
    sample_rate_hz : float
        Loop rate [Hz], in (0, 1000] (the paper: 20.84).
    allow_unstable : bool
        Run a tuning that fails the stability conditions.
    start_hold_s : float
        Time the pumps hold the start position before control starts [s], in [0, 600].
    pressure_reference : {"start", "atmosphere"}
        What ``P1 .. PN`` are relative to.  ``"atmosphere"``: the absolute readings minus
        ``atmosphere_mbar`` -- the model's gauge pressures (its forces ``A_j P_j`` push
        against the atmosphere outside the bellows).  ``"start"``: minus each sensor's mean
        reading over the hold (the experiments' host); right only if the start is at
        atmospheric pressure, else the pre-fill's common pressure acts as a spring
        ``(A_1 + A_2) P`` the controller does not see.
    atmosphere_mbar : float
        The atmospheric pressure for ``"atmosphere"`` [mbar absolute], in [800, 1100].
    law : str
        The control law (:data:`bellowpair.model.controller.LAWS`): ``"shipped"`` (the
        paper's, corrected; default), ``"cocontraction"`` (also the mean pressure held at
        ``common_mode_pa``), ``"floor"`` (also every pressure held above
        ``pressure_floor_pa``), or ``"matching"`` / ``"printed"`` (reproduction only).
    common_mode_pa : float
        ``"cocontraction"``: the mean pressure's setpoint ``P_c`` [Pa, relative to
        ``pressure_reference``].
    pressure_floor_pa : float
        ``"floor"``: the floor ``P_floor`` of the pressures' smooth minimum [Pa, relative to
        ``pressure_reference``].
    floor_width_pa : float
        ``"floor"``: the smooth minimum's width ``w`` [Pa], > 0 (the lowest pressure settles
        within ``w log N`` above the floor).
    k_c : float
        The co-contraction laws' decay rate of the null-space coordinates [1/s], > 0.
    cycle : {"compiled", "python"}
        How the energy-shaping controller's control cycle is computed: ``"compiled"`` (the
        default) in one generated C function (``bp_cycle*``: the velocity and pressure
        filters, the observer, the law, Remark 2, whole steps, the clamps and the envelope
        checks; anything out of the ordinary is handed to the Python path, which decides),
        ``"python"`` the reference path, function by function.  The two give the same
        doubles.  Other controllers always run in Python.
    """

    gains: Gains
    gains_preset: str | None = field(default=None, metadata={"file": False})
    stepper_mapping: str = "gain"
    k_U: float = 6.0
    sample_rate_hz: float = 20.84
    allow_unstable: bool = False
    start_hold_s: float = 2.0
    pressure_reference: str = "start"
    atmosphere_mbar: float = 1013.25
    law: str = "shipped"
    common_mode_pa: float = LAW_INPUT_DEFAULTS["P_c"]
    pressure_floor_pa: float = LAW_INPUT_DEFAULTS["P_floor"]
    floor_width_pa: float = LAW_INPUT_DEFAULTS["w"]
    k_c: float = LAW_INPUT_DEFAULTS["k_c"]
    cycle: str = "compiled"

    def __post_init__(self):
        if not isinstance(self.gains, Gains):
            raise ParameterError("control.gains", self.gains, "a bellowpair.model.Gains")
        if self.gains_preset is not None:
            choice("control.gains.preset", self.gains_preset, tuple(sorted(GAIN_PRESETS)))
        choice("control.stepper_mapping", self.stepper_mapping, STEPPER_MAPPINGS)
        object.__setattr__(self, "k_U", real("control.k_U", self.k_U, lambda v: v > 0,
                                             "> 0 (dimensionless; the experiments: 6)"))
        object.__setattr__(self, "sample_rate_hz", real(
            "control.sample_rate_hz", self.sample_rate_hz, lambda v: 0 < v <= 1000,
            "in (0, 1000] Hz (the paper: 20.84)"))
        flag("control.allow_unstable", self.allow_unstable)
        object.__setattr__(self, "start_hold_s", real(
            "control.start_hold_s", self.start_hold_s, lambda v: 0 <= v <= 600,
            "in [0, 600] s"))
        choice("control.pressure_reference", self.pressure_reference, PRESSURE_REFERENCES)
        object.__setattr__(self, "atmosphere_mbar", real(
            "control.atmosphere_mbar", self.atmosphere_mbar, lambda v: 800 <= v <= 1100,
            "in [800, 1100] mbar absolute"))
        choice("control.law", self.law, tuple(LAWS))
        choice("control.cycle", self.cycle, CYCLES)
        for name in ("common_mode_pa", "pressure_floor_pa"):
            object.__setattr__(self, name, real(f"control.{name}", getattr(self, name), None,
                                                "a finite pressure in Pa"))
        object.__setattr__(self, "floor_width_pa", real(
            "control.floor_width_pa", self.floor_width_pa, lambda v: v > 0, "> 0 Pa"))
        object.__setattr__(self, "k_c", real("control.k_c", self.k_c, lambda v: v > 0,
                                             "> 0 1/s"))

    @property
    def sample_period_s(self) -> float:
        """The loop's nominal period [s]."""
        return 1.0 / self.sample_rate_hz

    @property
    def law_inputs(self) -> tuple:
        """``control.law``'s inputs after ``x_star`` (:meth:`inputs_of`)."""
        return self.inputs_of(self.law)

    def inputs_of(self, law: str) -> tuple:
        """The inputs of ``law`` after ``x_star`` (:data:`~bellowpair.model.controller.
        LAW_INPUTS`) from this section: ``()``, ``(P_c, k_c)`` or ``(P_floor, k_c, w)``,
        SI."""
        choice("law", law, tuple(LAWS))
        values = {"P_c": self.common_mode_pa, "P_floor": self.pressure_floor_pa,
                  "k_c": self.k_c, "w": self.floor_width_pa}
        return tuple(values[name] for name, _unit in LAW_INPUTS[law])


@dataclass(frozen=True)
class FilterConfig:
    """Filter cut-offs (first-order low-passes, see :mod:`bellowpair.firmware_host.filters`).

    Attributes
    ----------
    velocity_cutoff_hz : float
        -3 dB cut-off of the filtered differentiator [Hz], > 0 (below the loop's Nyquist
        frequency, checked by :class:`~.rig.RigConfig`).  Default 2 Hz: about six times the
        closed loop's natural frequency with the experiment tuning
        (``sqrt(k_p / (k_m M)) = 2 rad/s``, 0.32 Hz) and a fifth of the Nyquist frequency
        at 20.84 Hz.  (The experiments' fixed filter had 0.21 Hz at 20.84 Hz.)
    pressure_cutoff_hz : float or None
        Pressure low-pass cut-off [Hz]; None (or ``"off"``, as the file says it): off (the
        default; the experiments' filter had 0.52 Hz).
    """

    velocity_cutoff_hz: float = 2.0
    pressure_cutoff_hz: float | None = None

    def __post_init__(self):
        object.__setattr__(self, "velocity_cutoff_hz", real(
            "filters.velocity_cutoff_hz", self.velocity_cutoff_hz, lambda v: v > 0, "> 0 Hz"))
        cutoff = self.pressure_cutoff_hz
        if cutoff == PRESSURE_CUTOFF_OFF:
            cutoff = None
        elif cutoff is not None:
            cutoff = real("filters.pressure_cutoff_hz", cutoff, lambda v: v > 0,
                          f"> 0 Hz (a cut-off), or {PRESSURE_CUTOFF_OFF!r}")
        object.__setattr__(self, "pressure_cutoff_hz", cutoff)


@dataclass(frozen=True)
class SafetyConfig:
    """The host's limits (it stops the pumps when one is crossed).

    Attributes
    ----------
    pressure_limit_abs_mbar : float
        Largest absolute pressure allowed on either sensor [mbar], above atmospheric and
        below 3276.7 mbar: the firmware's pressure field is a signed 16-bit number of tenths
        of a mbar, so no frame can show more (a higher pressure wraps to a negative field,
        which is always a fault).  Default 3000.  The newer firmware has no over-pressure
        check of its own, so this is the only protection there.
    watchdog_s : float
        Longest wait for a reply or a position frame [s], longer than one loop period
        (checked by :class:`~.rig.RigConfig`) and at most 60.  Default 0.75 s: the newer
        firmware's replies take up to ~62 ms and now and then slip a tick (~110 ms), and a
        limit switch freezes the board for ~0.43 s, after which its reply shows the hit (a
        watchdog shorter than that would report a limit switch as a silent board).
    step_follow_tolerance_steps : int
        How far a pump's reported step count may lie outside the span from its previous
        count to its target before it is a fault [steps], >= 1.  Default 200 (~3 firmware
        ticks at the newer firmware's real ~62 steps per tick).
    max_pressure_rate_mbar_per_s : float
        Largest plausible change of a pressure reading between consecutive frames [mbar/s,
        over the board's ``millis()``, at least one tick apart], > 0.  A larger jump is a
        fault: readings of 6553.6-9830.3 mbar alias into plausible 0-3276.7 mbar fields.
        Default 10000 mbar/s (480 mbar in one 48 ms tick).
    log_fsync_interval_s : float
        How long a row of the run log may stay off the disk [s], in [0, 10]: the most of a
        run a power loss can lose (a crash or a kill of the host loses no row).  ``> 0``:
        the log's writer thread writes each row at once and fsyncs at this interval, off
        the cycle's critical path (:mod:`~bellowpair.firmware_host.runlog`); a full queue
        or a failed write stops the pumps.  0: every row written and fsync'ed inside its
        cycle.  Default 0.1 s.
    """

    pressure_limit_abs_mbar: float = 3000.0
    watchdog_s: float = 0.75
    step_follow_tolerance_steps: int = 200
    max_pressure_rate_mbar_per_s: float = 10000.0
    log_fsync_interval_s: float = 0.1

    def __post_init__(self):
        max_mbar = MAX_PRESSURE_DMBAR / 10
        object.__setattr__(self, "log_fsync_interval_s", real(
            "safety.log_fsync_interval_s", self.log_fsync_interval_s,
            lambda v: 0 <= v <= 10, "in [0, 10] s (0: every row fsync'ed in the cycle)"))
        object.__setattr__(self, "pressure_limit_abs_mbar", real(
            "safety.pressure_limit_abs_mbar", self.pressure_limit_abs_mbar,
            lambda v: 1000 < v < max_mbar,
            f"in (1000, {max_mbar:g}) mbar absolute (above the atmosphere, below the "
            "firmware's 16-bit pressure field, which wraps at 3276.8 mbar)"))
        object.__setattr__(self, "watchdog_s", real(
            "safety.watchdog_s", self.watchdog_s, lambda v: 0 < v <= 60, "in (0, 60] s"))
        integer("safety.step_follow_tolerance_steps", self.step_follow_tolerance_steps,
                lambda v: v >= 1, ">= 1 step")
        object.__setattr__(self, "max_pressure_rate_mbar_per_s", real(
            "safety.max_pressure_rate_mbar_per_s", self.max_pressure_rate_mbar_per_s,
            lambda v: v > 0, "> 0 mbar/s"))

    @property
    def pressure_limit_abs_pa(self) -> float:
        """The pressure limit, absolute [Pa]."""
        return self.pressure_limit_abs_mbar * 100.0

    @property
    def max_pressure_rate_pa_per_s(self) -> float:
        """The plausible pressure rate [Pa/s]."""
        return self.max_pressure_rate_mbar_per_s * 100.0


#: ``calibration_travel_steps``'s default: the plunger may start anywhere up to maxSteps.
TRAVEL_MAX_STEPS = "max_steps"
#: The newer firmware's calibration stops moving while 830 < P < 840 mbar absolute
#: (measured); it then counts its stable time while P <= ``calibration_hold_max_mbar``.
CALIBRATION_STOP_BAND_MBAR = (830.0, 840.0)


@dataclass(frozen=True)
class FirmwareConfig:
    """What the pumps' firmware does on the wire, as measured on the running newer firmware
    (``legacy-syringe-protocol.md``, version 2): per-rig settings, the defaults that
    firmware's.

    Attributes
    ----------
    tick_hz : float
        The firmware's service tick [Hz] (125 Hz / 6 = 20.83): one serial line is serviced,
        and one frame sent, per tick.
    steps_per_tick : int
        How many steps the board really makes in one tick (~62: stepping is polled and
        stalls during the pressure reading; the source's 2 kHz is never reached), >= 1.
        The host never plans a larger move per cycle without saying so (column
        ``clamped``).
    quiet_after_key_s : float
        After echoing its key the firmware reads and discards one line, waiting up to 1 s:
        nothing is sent to a pump for this long after its echo [s], in [0, 10].
    stop_timeout_s : float
        Bound on a confirmed stop [s]: ``SClosed`` is re-sent every ``stop_resend_s`` until
        the pump's ``D`` frame comes.  At least ``quiet_after_key_s`` plus one re-send plus
        the 8 ticks that calibration takes to consume ``SClosed\n`` byte by byte.
    stop_resend_s : float
        Interval between re-sent ``SClosed`` [s], in (0, 5].
    calibration_rate_steps_per_s : float
        The plunger's speed in calibration [steps/s] (measured ~41.7: 0.10 mm/s at 400
        steps/mm, whatever the source asks), > 0.
    calibration_stable_s : float
        The stable time calibration waits for [s] (4 s), >= 0.
    calibration_travel_steps : int or "max_steps"
        The longest plunger travel calibration may need [steps]: where the plunger may
        start (``"max_steps"``: anywhere up to the syringe's ``max_steps``).
    calibration_hold_max_mbar : float
        The firmware counts its stable time while the pressure is at most this [mbar
        absolute] (860; it stops moving between 830 and 840): a calibration that ends above
        it is refused.
    calibration_frame_gap_s : float
        The longest silence between two calibration frames before the pump counts as hung
        [s], in (0, 10] (the firmware sends one every ~48 ms; the first comes after the
        quiet window, which the bound is counted from).
    reply_delay_s : float
        From the tick (the pressure reading, and the start of the tick's move) to the step
        reply being written [s], in [0, 0.1]: ~15 ms on the newer firmware, 0 on the
        earlier one (it answers as soon as it reads the line).  Identification places the
        readings on the host's clock with it.
    """

    tick_hz: float = 125.0 / 6.0
    steps_per_tick: int = 62
    # The protocol's defaults (one registry): what the transport does without a config.
    quiet_after_key_s: float = LegacyAsciiProtocol.quiet_after_key_s
    stop_timeout_s: float = LegacyAsciiProtocol.stop_timeout_s
    stop_resend_s: float = LegacyAsciiProtocol.stop_resend_s
    calibration_rate_steps_per_s: float = 41.7
    calibration_stable_s: float = 4.0
    calibration_travel_steps: object = TRAVEL_MAX_STEPS
    calibration_hold_max_mbar: float = 860.0
    calibration_frame_gap_s: float = 0.5
    reply_delay_s: float = 0.015

    def __post_init__(self):
        for name, ok, allowed in (
                ("tick_hz", lambda v: 0 < v <= 1000, "in (0, 1000] Hz"),
                ("quiet_after_key_s", lambda v: 0 <= v <= 10, "in [0, 10] s"),
                ("stop_resend_s", lambda v: 0 < v <= 5, "in (0, 5] s"),
                ("calibration_rate_steps_per_s", lambda v: 1 <= v <= 100_000,
                 "in [1, 100000] steps/s (the newer firmware: 41.7)"),
                ("calibration_stable_s", lambda v: 0 <= v <= 600, "in [0, 600] s"),
                ("calibration_hold_max_mbar", lambda v: 0 < v < MAX_PRESSURE_DMBAR / 10,
                 f"in (0, {MAX_PRESSURE_DMBAR / 10:g}) mbar absolute"),
                ("calibration_frame_gap_s", lambda v: 0 < v <= 10, "in (0, 10] s"),
                ("reply_delay_s", lambda v: 0 <= v <= 0.1, "in [0, 0.1] s")):
            object.__setattr__(self, name, real(f"firmware.{name}", getattr(self, name), ok,
                                                allowed))
        integer("firmware.steps_per_tick", self.steps_per_tick, lambda v: v >= 1, ">= 1 step")
        floor = self.quiet_after_key_s + self.stop_resend_s + len(CLOSE_COMMAND) / self.tick_hz
        object.__setattr__(self, "stop_timeout_s", real(
            "firmware.stop_timeout_s", self.stop_timeout_s, lambda v: floor < v <= 60,
            f"in ({floor:.3g}, 60] s: longer than quiet_after_key_s + stop_resend_s + the "
            f"{len(CLOSE_COMMAND)} ticks calibration takes to read SClosed"))
        if self.calibration_travel_steps != TRAVEL_MAX_STEPS:
            integer("firmware.calibration_travel_steps", self.calibration_travel_steps,
                    lambda v: v >= 0, f">= 0 steps, or {TRAVEL_MAX_STEPS!r}")

    @property
    def max_step_rate_steps_per_s(self) -> float:
        """The board's real step rate [steps/s] (``steps_per_tick * tick_hz``)."""
        return self.steps_per_tick * self.tick_hz

    def max_move_steps(self, period_s: float) -> int:
        """The largest move the board makes between two commands ``period_s`` apart
        [steps]: at least one tick's worth (a command is serviced on a tick)."""
        return int(self.steps_per_tick * max(1.0, period_s * self.tick_hz + 1e-9))

    def calibration_travel(self, max_steps: int) -> int:
        """The longest travel calibration may need [steps] (``calibration_travel_steps``,
        or ``max_steps`` for ``"max_steps"``)."""
        return max_steps if self.calibration_travel_steps == TRAVEL_MAX_STEPS \
            else self.calibration_travel_steps

    def calibration_timeout_s(self, max_steps: int) -> float:
        """The bound on a calibration [s]: the discard, the longest travel at the
        calibration speed, the stable time, with a margin of 25 % and 5 s."""
        nominal = (self.quiet_after_key_s
                   + self.calibration_travel(max_steps) / self.calibration_rate_steps_per_s
                   + self.calibration_stable_s)
        return 1.25 * nominal + 5.0


@dataclass(frozen=True)
class PositionConfig:
    """Where ``x`` comes from.

    Attributes
    ----------
    source : {"emulator", "natnet"}
    server_address, local_address : str or None
        NatNet server (Motive) and local interface IP addresses (required for natnet).  With
        ``source = "emulator"``: the stream is received on ``local_address`` (default
        127.0.0.1), and only from ``server_address`` if it is set.
    multicast : bool
        NatNet multicast (else unicast).
    rigid_body_id : int or None
        Use this rigid body's coordinate along ``axis`` ...
    marker_ids : tuple of two int, or None
        ... or the distance between these two markers (the experiments).
    axis : {"x", "y", "z"} or None
        With ``rigid_body_id`` only.
    sign : int
        +1 or -1: ``x = sign * (measured - zero_offset)``.
    zero_offset_mm : float
        Subtracted from the measured coordinate or distance [mm].
    stale_after_s : float
        A position frame older than this is stale (a fault) [s], > 0.
    emulator_port : int
        UDP port of ``bellowpair emulate``'s position stream (source = "emulator"), received
        on ``local_address`` (default 127.0.0.1).
    """

    source: str
    server_address: str | None = None
    local_address: str | None = None
    multicast: bool = False
    rigid_body_id: int | None = None
    marker_ids: tuple | None = None
    axis: str | None = None
    sign: int = 1
    zero_offset_mm: float = 0.0
    stale_after_s: float = 0.1
    emulator_port: int = 1512

    def __post_init__(self):
        choice("position.source", self.source, POSITION_SOURCES)
        port("position.emulator_port", self.emulator_port)
        for name in ("server_address", "local_address"):
            value = getattr(self, name)
            if value is not None:
                address(f"position.{name}", value)
            elif self.source == "natnet":
                raise ParameterError(f"position.{name}", value,
                                     "an IP address (required with source = 'natnet')")
        flag("position.multicast", self.multicast)
        if self.rigid_body_id is not None:
            integer("position.rigid_body_id", self.rigid_body_id, lambda v: v >= 0,
                    ">= 0 (Motive's rigid body ID)")
        if self.marker_ids is not None:
            ids = self.marker_ids
            if (not isinstance(ids, (list, tuple)) or len(ids) != 2
                    or not all(is_integer(i) and i >= 0 for i in ids) or ids[0] == ids[1]):
                raise ParameterError("position.marker_ids", ids,
                                     "two different marker IDs >= 0, e.g. [3, 7]")
            object.__setattr__(self, "marker_ids", tuple(ids))
        if self.rigid_body_id is not None and self.marker_ids is not None:
            raise ParameterError("position.marker_ids", list(self.marker_ids),
                                 "absent when rigid_body_id is given (one or the other)")
        if self.source == "natnet" and self.rigid_body_id is None and self.marker_ids is None:
            raise ParameterError("position.rigid_body_id", None, "a rigid body ID, or "
                                 "marker_ids = [a, b] (required with source = 'natnet')")
        if self.axis is not None:
            choice("position.axis", self.axis, AXES)
            if self.marker_ids is not None:
                raise ParameterError("position.axis", self.axis,
                                     "absent with marker_ids (the markers' distance has no "
                                     "axis)")
        elif self.rigid_body_id is not None:
            raise ParameterError("position.axis", None,
                                 f"one of {', '.join(map(repr, AXES))} (required with "
                                 "rigid_body_id)")
        integer("position.sign", self.sign, lambda v: v in (1, -1), "1 or -1")
        object.__setattr__(self, "zero_offset_mm", real(
            "position.zero_offset_mm", self.zero_offset_mm, allowed="in mm"))
        object.__setattr__(self, "stale_after_s", real(
            "position.stale_after_s", self.stale_after_s, lambda v: 0 < v <= 10,
            "in (0, 10] s"))

    @property
    def zero_offset_m(self) -> float:
        """The zero offset [m]."""
        return self.zero_offset_mm * 1e-3


@dataclass(frozen=True)
class SetpointConfig:
    """The setpoint, if the file gives one.

    Attributes
    ----------
    schedule : SetpointSchedule
    stroke_margin_m : float
        Distance every setpoint keeps from the stroke ends [m], >= 0 (checked against the
        envelope by :class:`~.rig.RigConfig`).
    """

    schedule: SetpointSchedule
    stroke_margin_m: float = 0.0

    def __post_init__(self):
        if not isinstance(self.schedule, SetpointSchedule):
            raise ParameterError("setpoint.schedule", self.schedule, "a SetpointSchedule")
        object.__setattr__(self, "stroke_margin_m", real(
            "setpoint.stroke_margin_m", self.stroke_margin_m, lambda v: v >= 0, ">= 0 m"))


