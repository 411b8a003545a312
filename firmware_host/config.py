"""One rig's configuration: one TOML file, validated at start, SI values as properties.

:func:`load_config` reads the file, applies command-line overrides, and builds a frozen
:class:`RigConfig`; everything is checked before anything is opened or moved.  Errors are
:class:`~bellowpair.model.errors.ParameterError` (a ``ValueError``) and name the file (or the
override), the key, the value and what is allowed.  A tuning that fails Proposition 2 /
Remark 3 over the envelope is refused (:class:`TuningRefused`, naming the binding condition)
unless ``control.allow_unstable = true``.

The file (``firmware_host/rig_example.toml`` is a complete, commented example)::

    [[pumps]]                  # exactly two: one per actuator
    key = "LHS"                # the firmware's three-letter key
    port = "auto"              # a device path, or "auto": found by handshake key
    side = 1                   # which actuator it fills: 1 or 2 (P1/U1 or P2/U2)

    [syringe]
    inner_diameter_mm = 27.0   # required (the paper: ID 27 mm)
    steps_per_mm = 400         # required (earlier firmware 100, newer 400)
    min_steps = 10             # >= the firmware's floor of 10
    max_steps = 2526           # required: the firmware's maxSteps (newer: 2526) or less

    [control]
    gains = "experiment"       # required: a preset, or a table (below)
    stepper_mapping = "gain"   # "gain" (the experiments: x_s0 + k_U * Remark 2 increment)
                               # or "min_jerk_2dt" (Remark 2 as written; k_U unused)
    k_U = 6.0
    sample_rate_hz = 20.84
    allow_unstable = false

    [filters]
    velocity_cutoff_hz = 2.0   # the filtered differentiator's -3 dB cut-off
    pressure_cutoff_hz = "off" # or a cut-off in Hz

    [firmware]                 # optional: what the pumps' firmware does (measured)
    tick_hz = 20.8333          # its service tick (125 Hz / 6)
    steps_per_tick = 62        # how far it really moves the plunger in one tick
    quiet_after_key_s = 1.0    # it discards the first line for 1 s after its key echo
    stop_timeout_s = 5.0       # SClosed is re-sent until D, at most this long
    stop_resend_s = 0.5
    calibration_rate_steps_per_s = 41.7
    calibration_stable_s = 4.0
    calibration_travel_steps = "max_steps"   # worst start position (or a number)
    calibration_hold_max_mbar = 860.0

    [safety]
    pressure_limit_abs_mbar = 3000.0   # < 3276.7: the 16-bit field cannot show more
    watchdog_s = 0.75
    step_follow_tolerance_steps = 200
    max_pressure_rate_mbar_per_s = 10000.0

    [position]
    source = "natnet"          # or "emulator"
    server_address = "..."     # natnet: required
    local_address = "..."      # natnet: required
    multicast = false
    rigid_body_id = 1          # either this (with axis) ...
    axis = "y"
    # marker_ids = [3, 7]      # ... or the distance between two markers
    sign = 1                   # +1 or -1: x = sign * (measured - zero_offset)
    zero_offset_mm = 0.0
    stale_after_s = 0.1

    [setpoint]                 # optional (the command line may give it instead)
    schedule = "0:0.001,30:-0.001,60:0"   # or a number [m], or [[t_s, x_star_m], ...]
    ramp_s = 0.0
    stroke_margin_m = 0.0

A gains table: ``[control.gains]`` with ``k_p, k_m, k_i, alpha`` (all four), or with
``preset = "..."`` and any of them as changes to that preset.

Overrides are a flat dict applied to the file's contents before validation, keyed by the
dotted path: ``{"control.sample_rate_hz": 40, "pumps.LHS.port": "/dev/ttyACM0",
"control.gains.k_p": 5.0, "setpoint.schedule": "0:0.002"}``.  Pumps are addressed by
their key.  :func:`parse_override` turns a command-line ``KEY=VALUE`` into one entry.
"""

from __future__ import annotations

import ipaddress
import dataclasses
import math
import operator
import tomllib
from pathlib import Path
from dataclasses import dataclass, field

from bellowpair.model import GAIN_PRESETS, Envelope, Gains, PhysicalParams
from bellowpair.model.errors import ParameterError, check

from .protocol import (CLOSE_COMMAND, FIRMWARE_MIN_STEPS, MAX_NUMBER_DIGITS,
                       MAX_PRESSURE_DMBAR, LegacyAsciiProtocol, check_key)
from .schedule import SetpointSchedule

__all__ = ["EMULATED_CONFIG", "EXAMPLE_CONFIG", "RigConfig", "PumpConfig", "SyringeConfig", "ControlConfig", "FilterConfig",
           "SafetyConfig", "FirmwareConfig", "PositionConfig", "SetpointConfig", "TuningRefused", "load_config",
           "parse_override", "STEPPER_MAPPINGS", "POSITION_SOURCES", "AXES"]

STEPPER_MAPPINGS = ("gain", "min_jerk_2dt")
#: The emulated rig's configuration (``bellowpair emulate``, ``rig-demo``, ``experiments``).
EMULATED_CONFIG = Path(__file__).with_name("rig_emulated.toml")
#: A complete, commented configuration for the paper's rig.
EXAMPLE_CONFIG = Path(__file__).with_name("rig_example.toml")

#: What the pressures P1, P2 are relative to (ControlConfig.pressure_reference).
PRESSURE_REFERENCES = ("start", "atmosphere")
POSITION_SOURCES = ("emulator", "natnet")
AXES = ("x", "y", "z")
_GAIN_NAMES = ("k_p", "k_m", "k_i", "alpha")
_REQUIRED = object()


class TuningRefused(ParameterError):
    """The configured gains fail a stability condition of Proposition 2 / Remark 3 over the
    validity envelope, and ``control.allow_unstable`` is not set.

    Attributes
    ----------
    report : bellowpair.verify.tuning.TuningReport
        The verdict: every condition, the margin and the binding condition.
    """

    def __init__(self, name: str, value, allowed: str, report):
        self.report = report
        super().__init__(name, value, allowed)


# ------------------------------------------------------------------------ value checks

def _is_real(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _real(name: str, value, ok, allowed: str) -> float:
    """``value`` as a float if it is a real number (not a bool) and ``ok(value)``."""
    if not _is_real(value):
        raise ParameterError(name, value, f"a number: {allowed}")
    check(name, value, ok(value), allowed)
    return float(value)


def _int(name: str, value, ok, allowed: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ParameterError(name, value, f"an integer: {allowed}")
    if not ok(value):
        raise ParameterError(name, value, allowed)
    return operator.index(value)


def _choice(name: str, value, choices) -> str:
    if value not in choices:
        raise ParameterError(name, value, f"one of {', '.join(map(repr, choices))}")
    return value


def _string(name: str, value, allowed: str = "a non-empty string") -> str:
    if not isinstance(value, str) or not value.strip():
        raise ParameterError(name, value, allowed)
    return value


def _ip(name: str, value) -> str:
    _string(name, value, "an IP address string, e.g. '192.168.1.10'")
    try:
        ipaddress.ip_address(value)
    except ValueError:
        raise ParameterError(name, value, "an IP address, e.g. '192.168.1.10' (the NatNet "
                             "client takes addresses, not host names)") from None
    return value


# ------------------------------------------------------------------------ sections

@dataclass(frozen=True)
class PumpConfig:
    """One pump.

    Attributes
    ----------
    key : str
        The firmware's three-letter key.
    port : str
        Device path (``/dev/ttyACM0``, a pyserial URL), or ``"auto"``: discovered by key.
    side : int
        The actuator it fills: 1 (``P1``, ``U1``) or 2.
    """

    key: str
    port: str
    side: int

    def __post_init__(self):
        try:
            check_key(self.key)
        except ValueError:
            raise ParameterError("pumps.key", self.key, "three ASCII letters, e.g. 'LHS'") \
                from None
        _string(f"pumps.{self.key}.port", self.port,
                "a serial port path (e.g. '/dev/ttyACM0') or 'auto'")
        _int(f"pumps.{self.key}.side", self.side, lambda v: v in (1, 2), "1 or 2 (the actuator)")

    @property
    def auto(self) -> bool:
        """The port is to be found by handshake key."""
        return self.port == "auto"


@dataclass(frozen=True)
class SyringeConfig:
    """The syringe pumps (both alike).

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
        object.__setattr__(self, "inner_diameter_mm", _real(
            "syringe.inner_diameter_mm", self.inner_diameter_mm, lambda v: 0 < v <= 100,
            "in (0, 100] mm (the paper's syringes: 27 mm)"))
        object.__setattr__(self, "steps_per_mm", _real(
            "syringe.steps_per_mm", self.steps_per_mm, lambda v: 0 < v <= 10_000,
            "in (0, 10000] steps/mm (the legacy firmwares: 100 or 400)"))
        _int("syringe.min_steps", self.min_steps, lambda v: v >= FIRMWARE_MIN_STEPS,
             f">= {FIRMWARE_MIN_STEPS} steps (the firmware clamps lower targets)")
        _int("syringe.max_steps", self.max_steps,
             lambda v: self.min_steps <= v < 10 ** MAX_NUMBER_DIGITS,
             f"in [min_steps = {self.min_steps}, {10 ** MAX_NUMBER_DIGITS - 1}] steps")
        _int("syringe.start_steps", self.start_steps,
             lambda v: self.min_steps <= v <= self.max_steps,
             f"in [min_steps = {self.min_steps}, max_steps = {self.max_steps}] steps")
        object.__setattr__(self, "prefill_rate_steps_per_s", _real(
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
        What ``P1, P2`` are relative to.  ``"atmosphere"``: the absolute readings minus
        ``atmosphere_mbar`` -- the model's gauge pressures (its forces ``A_j P_j`` push
        against the atmosphere outside the bellows).  ``"start"``: minus each sensor's mean
        reading over the hold (the experiments' host); right only if the start is at
        atmospheric pressure, else the pre-fill's common pressure acts as a spring
        ``(A_1 + A_2) P`` the controller does not see.
    atmosphere_mbar : float
        The atmospheric pressure for ``"atmosphere"`` [mbar absolute], in [800, 1100].
    """

    gains: Gains
    gains_preset: str | None = None
    stepper_mapping: str = "gain"
    k_U: float = 6.0
    sample_rate_hz: float = 20.84
    allow_unstable: bool = False
    start_hold_s: float = 2.0
    pressure_reference: str = "start"
    atmosphere_mbar: float = 1013.25

    def __post_init__(self):
        if not isinstance(self.gains, Gains):
            raise ParameterError("control.gains", self.gains, "a bellowpair.model.Gains")
        if self.gains_preset is not None:
            _choice("control.gains preset", self.gains_preset, sorted(GAIN_PRESETS))
        _choice("control.stepper_mapping", self.stepper_mapping, STEPPER_MAPPINGS)
        object.__setattr__(self, "k_U", _real("control.k_U", self.k_U, lambda v: v > 0,
                                              "> 0 (dimensionless; the experiments: 6)"))
        object.__setattr__(self, "sample_rate_hz", _real(
            "control.sample_rate_hz", self.sample_rate_hz, lambda v: 0 < v <= 1000,
            "in (0, 1000] Hz (the paper: 20.84)"))
        if not isinstance(self.allow_unstable, bool):
            raise ParameterError("control.allow_unstable", self.allow_unstable,
                                 "true or false")
        object.__setattr__(self, "start_hold_s", _real(
            "control.start_hold_s", self.start_hold_s, lambda v: 0 <= v <= 600,
            "in [0, 600] s"))
        _choice("control.pressure_reference", self.pressure_reference, PRESSURE_REFERENCES)
        object.__setattr__(self, "atmosphere_mbar", _real(
            "control.atmosphere_mbar", self.atmosphere_mbar, lambda v: 800 <= v <= 1100,
            "in [800, 1100] mbar absolute"))

    @property
    def sample_period_s(self) -> float:
        """The loop's nominal period [s]."""
        return 1.0 / self.sample_rate_hz


@dataclass(frozen=True)
class FilterConfig:
    """Filter cut-offs (first-order low-passes, see :mod:`.filters`).

    Attributes
    ----------
    velocity_cutoff_hz : float
        -3 dB cut-off of the filtered differentiator [Hz], > 0 (below the loop's Nyquist
        frequency, checked by :class:`RigConfig`).  Default 2 Hz: about six times the
        closed loop's natural frequency with the experiment tuning
        (``sqrt(k_p / (k_m M)) = 2 rad/s``, 0.32 Hz) and a fifth of the Nyquist frequency
        at 20.84 Hz.  (The experiments' fixed filter had 0.21 Hz at 20.84 Hz.)
    pressure_cutoff_hz : float or None
        Pressure low-pass cut-off [Hz]; None: off (the default; the experiments' filter had
        0.52 Hz).
    """

    velocity_cutoff_hz: float = 2.0
    pressure_cutoff_hz: float | None = None

    def __post_init__(self):
        object.__setattr__(self, "velocity_cutoff_hz", _real(
            "filters.velocity_cutoff_hz", self.velocity_cutoff_hz, lambda v: v > 0, "> 0 Hz"))
        if self.pressure_cutoff_hz is not None:
            object.__setattr__(self, "pressure_cutoff_hz", _real(
                "filters.pressure_cutoff_hz", self.pressure_cutoff_hz, lambda v: v > 0,
                "> 0 Hz, or 'off'"))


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
        (checked by :class:`RigConfig`) and at most 60.  Default 0.75 s: the newer firmware's
        replies take up to ~62 ms and now and then slip a tick (~110 ms), and a limit switch
        freezes the board for ~0.43 s, after which its reply shows the hit (a watchdog
        shorter than that would report a limit switch as a silent board).
    step_follow_tolerance_steps : int
        How far a pump's reported step count may lie outside the span from its previous
        count to its target before it is a fault [steps], >= 1.  Default 200 (~3 firmware
        ticks at the newer firmware's real ~62 steps per tick).
    max_pressure_rate_mbar_per_s : float
        Largest plausible change of a pressure reading between consecutive frames [mbar/s,
        over the board's ``millis()``, at least one tick apart], > 0.  A larger jump is a
        fault: readings of 6553.6-9830.3 mbar alias into plausible 0-3276.7 mbar fields.
        Default 10000 mbar/s (480 mbar in one 48 ms tick).
    """

    pressure_limit_abs_mbar: float = 3000.0
    watchdog_s: float = 0.75
    step_follow_tolerance_steps: int = 200
    max_pressure_rate_mbar_per_s: float = 10000.0

    def __post_init__(self):
        max_mbar = MAX_PRESSURE_DMBAR / 10
        object.__setattr__(self, "pressure_limit_abs_mbar", _real(
            "safety.pressure_limit_abs_mbar", self.pressure_limit_abs_mbar,
            lambda v: 1000 < v < max_mbar,
            f"in (1000, {max_mbar:g}) mbar absolute (above the atmosphere, below the "
            "firmware's 16-bit pressure field, which wraps at 3276.8 mbar)"))
        object.__setattr__(self, "watchdog_s", _real(
            "safety.watchdog_s", self.watchdog_s, lambda v: 0 < v <= 60, "in (0, 60] s"))
        _int("safety.step_follow_tolerance_steps", self.step_follow_tolerance_steps,
             lambda v: v >= 1, ">= 1 step")
        object.__setattr__(self, "max_pressure_rate_mbar_per_s", _real(
            "safety.max_pressure_rate_mbar_per_s", self.max_pressure_rate_mbar_per_s,
            lambda v: 0 < v < math.inf, "a finite rate > 0 mbar/s"))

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

    def __post_init__(self):
        for name, ok, allowed in (
                ("tick_hz", lambda v: 0 < v <= 1000, "in (0, 1000] Hz"),
                ("quiet_after_key_s", lambda v: 0 <= v <= 10, "in [0, 10] s"),
                ("stop_resend_s", lambda v: 0 < v <= 5, "in (0, 5] s"),
                ("calibration_rate_steps_per_s", lambda v: 1 <= v <= 100_000,
                 "in [1, 100000] steps/s (the newer firmware: 41.7)"),
                ("calibration_stable_s", lambda v: 0 <= v <= 600, "in [0, 600] s"),
                ("calibration_hold_max_mbar", lambda v: 0 < v < MAX_PRESSURE_DMBAR / 10,
                 f"in (0, {MAX_PRESSURE_DMBAR / 10:g}) mbar absolute")):
            object.__setattr__(self, name, _real(f"firmware.{name}", getattr(self, name), ok,
                                                 allowed))
        _int("firmware.steps_per_tick", self.steps_per_tick, lambda v: v >= 1, ">= 1 step")
        floor = self.quiet_after_key_s + self.stop_resend_s + len(CLOSE_COMMAND) / self.tick_hz
        object.__setattr__(self, "stop_timeout_s", _real(
            "firmware.stop_timeout_s", self.stop_timeout_s, lambda v: floor < v <= 60,
            f"in ({floor:.3g}, 60] s: longer than quiet_after_key_s + stop_resend_s + the "
            f"{len(CLOSE_COMMAND)} ticks calibration takes to read SClosed"))
        if self.calibration_travel_steps != TRAVEL_MAX_STEPS:
            _int("firmware.calibration_travel_steps", self.calibration_travel_steps,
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
        _choice("position.source", self.source, POSITION_SOURCES)
        _int("position.emulator_port", self.emulator_port, lambda v: 0 < v < 65536,
             "a UDP port in [1, 65535]")
        for name in ("server_address", "local_address"):
            value = getattr(self, name)
            if value is not None:
                _ip(f"position.{name}", value)
            elif self.source == "natnet":
                raise ParameterError(f"position.{name}", value,
                                     "an IP address (required with source = 'natnet')")
        if not isinstance(self.multicast, bool):
            raise ParameterError("position.multicast", self.multicast, "true or false")
        if self.rigid_body_id is not None:
            _int("position.rigid_body_id", self.rigid_body_id, lambda v: v >= 0,
                 ">= 0 (Motive's rigid body ID)")
        if self.marker_ids is not None:
            ids = self.marker_ids
            if (not isinstance(ids, (list, tuple)) or len(ids) != 2
                    or not all(isinstance(i, int) and not isinstance(i, bool) and i >= 0
                               for i in ids) or ids[0] == ids[1]):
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
            _choice("position.axis", self.axis, AXES)
            if self.marker_ids is not None:
                raise ParameterError("position.axis", self.axis,
                                     "absent with marker_ids (the markers' distance has no "
                                     "axis)")
        elif self.rigid_body_id is not None:
            raise ParameterError("position.axis", None,
                                 f"one of {', '.join(map(repr, AXES))} (required with "
                                 "rigid_body_id)")
        _int("position.sign", self.sign, lambda v: v in (1, -1), "1 or -1")
        object.__setattr__(self, "zero_offset_mm", _real(
            "position.zero_offset_mm", self.zero_offset_mm, lambda v: True, "finite, in mm"))
        object.__setattr__(self, "stale_after_s", _real(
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
        envelope by :class:`RigConfig`).
    """

    schedule: SetpointSchedule
    stroke_margin_m: float = 0.0

    def __post_init__(self):
        if not isinstance(self.schedule, SetpointSchedule):
            raise ParameterError("setpoint.schedule", self.schedule, "a SetpointSchedule")
        object.__setattr__(self, "stroke_margin_m", _real(
            "setpoint.stroke_margin_m", self.stroke_margin_m, lambda v: v >= 0, ">= 0 m"))


@dataclass(frozen=True)
class RigConfig:
    """One rig, validated as a whole: every section, the cross-checks between them, the
    setpoint against the stroke, and the tuning against Proposition 2 / Remark 3.

    Attributes
    ----------
    pumps : tuple of PumpConfig
        Two, sides 1 and 2, in side order.
    syringe, control, filters, safety, position : the sections
    setpoint : SetpointConfig or None
    phys : PhysicalParams
        The model the controller uses (the stroke and the tuning check come from it).
    source : str or None
        The file it was read from.
    tuning : TuningReport
        :func:`~bellowpair.verify.tuning.check_tuning` for the gains (computed).
    """

    pumps: tuple
    syringe: SyringeConfig
    control: ControlConfig
    position: PositionConfig
    filters: FilterConfig = field(default_factory=FilterConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    firmware: FirmwareConfig = field(default_factory=FirmwareConfig)
    setpoint: SetpointConfig | None = None
    phys: PhysicalParams = field(default_factory=PhysicalParams)
    pressure_ratio: float = 1e-3
    source: str | None = None
    tuning: object = field(default=None, compare=False, repr=False)

    def __post_init__(self):
        for name, kind in (("syringe", SyringeConfig), ("control", ControlConfig),
                           ("position", PositionConfig), ("filters", FilterConfig),
                           ("safety", SafetyConfig), ("firmware", FirmwareConfig),
                           ("phys", PhysicalParams)):
            if not isinstance(getattr(self, name), kind):
                raise ParameterError(name, getattr(self, name), f"a {kind.__name__}")
        pumps = tuple(self.pumps)
        if len(pumps) != 2 or not all(isinstance(p, PumpConfig) for p in pumps):
            raise ParameterError("pumps", pumps, "exactly two [[pumps]] entries, one per "
                                 "actuator")
        if sorted(p.side for p in pumps) != [1, 2]:
            raise ParameterError("pumps.side", [p.side for p in pumps],
                                 "one pump on side 1 and one on side 2")
        if pumps[0].key == pumps[1].key:
            raise ParameterError("pumps.key", pumps[1].key, "two different keys")
        if not pumps[0].auto and pumps[0].port == pumps[1].port:
            raise ParameterError(f"pumps.{pumps[1].key}.port", pumps[1].port,
                                 f"a port other than pump {pumps[0].key}'s (or 'auto')")
        object.__setattr__(self, "pumps", tuple(sorted(pumps, key=lambda p: p.side)))

        object.__setattr__(self, "pressure_ratio", _real(
            "model.pressure_ratio", self.pressure_ratio, lambda v: 0 < v <= 0.5,
            "in (0, 0.5]: the envelope's largest pressure as a fraction of Gamma0"))
        nyquist = self.control.sample_rate_hz / 2
        for name in ("velocity_cutoff_hz", "pressure_cutoff_hz"):
            value = getattr(self.filters, name)
            if value is not None and not value < nyquist:
                raise ParameterError(f"filters.{name}", value,
                                     f"< {nyquist:g} Hz, the Nyquist frequency of "
                                     f"control.sample_rate_hz = {self.control.sample_rate_hz:g} Hz")
        if not self.safety.watchdog_s > self.control.sample_period_s:
            raise ParameterError("safety.watchdog_s", self.safety.watchdog_s,
                                 f"> {self.control.sample_period_s:.6g} s, one loop period at "
                                 f"control.sample_rate_hz = {self.control.sample_rate_hz:g} Hz")
        slipped = 2.5 / self.firmware.tick_hz
        if not self.safety.watchdog_s > slipped:
            raise ParameterError("safety.watchdog_s", self.safety.watchdog_s,
                                 f"> {slipped:.4g} s, 2.5 ticks at firmware.tick_hz = "
                                 f"{self.firmware.tick_hz:g} Hz (a reply that slips a tick "
                                 "comes ~2.3 ticks after its request)")
        board_rate = self.firmware.max_step_rate_steps_per_s
        if not self.syringe.prefill_rate_steps_per_s <= board_rate:
            raise ParameterError("syringe.prefill_rate_steps_per_s",
                                 self.syringe.prefill_rate_steps_per_s,
                                 f"<= {board_rate:.6g} steps/s, the board's real step rate "
                                 f"(firmware.steps_per_tick x firmware.tick_hz)")
        if self.setpoint is not None:
            if not isinstance(self.setpoint, SetpointConfig):
                raise ParameterError("setpoint", self.setpoint, "a SetpointConfig")
            self.setpoint.schedule.validate(self.envelope, self.setpoint.stroke_margin_m)

        from bellowpair.verify.tuning import check_tuning

        report = check_tuning(self.control.gains, self.phys)
        object.__setattr__(self, "tuning", report)
        if not report.holds and not self.control.allow_unstable:
            g = self.control.gains
            binding = report.condition(report.binding)
            failures = "; ".join(f"{c.source}: {c.describe()}" for c in report.failures)
            raise TuningRefused(
                "control.gains", {n: getattr(g, n) for n in _GAIN_NAMES},
                f"a tuning that satisfies every stability condition over the validity "
                f"envelope; it fails {len(report.failures)}: {failures}. Binding condition: "
                f"{binding.name} (relative slack {binding.relative_slack:.4g}). Refusing to "
                "start; check it with `bellowpair tuning`, or set control.allow_unstable = "
                "true to run anyway", report)

    # -------------------------------------------------------------- SI views

    @property
    def envelope(self) -> Envelope:
        """The model's validity envelope (``envelope.x`` is the stroke, open, in m)."""
        return Envelope.from_params(self.phys, pressure_ratio=self.pressure_ratio)

    @property
    def syringe_area_m2(self) -> float:
        """Syringe cross-section [m^2]."""
        return self.syringe.area_m2

    @property
    def steps_per_m(self) -> float:
        """Steps per metre of plunger travel."""
        return self.syringe.steps_per_m

    @property
    def sample_period_s(self) -> float:
        """The loop's nominal period [s]."""
        return self.control.sample_period_s

    @property
    def pressure_limit_abs_pa(self) -> float:
        """The pressure limit, absolute [Pa]."""
        return self.safety.pressure_limit_abs_pa

    @property
    def calibration_timeout_s(self) -> float:
        """The bound on the pumps' calibration [s] (:meth:`FirmwareConfig.calibration_timeout_s`
        for ``syringe.max_steps``)."""
        return self.firmware.calibration_timeout_s(self.syringe.max_steps)

    def pump(self, side: int) -> PumpConfig:
        """The pump on ``side`` (1 or 2)."""
        for p in self.pumps:
            if p.side == side:
                return p
        raise ParameterError("side", side, "1 or 2")

    def as_dict(self) -> dict:
        """JSON-ready summary (for a run log's metadata)."""
        c, s = self.control, self.syringe
        pos = self.position
        return {
            "source": self.source,
            "model": dict(dataclasses.asdict(self.phys), pressure_ratio=self.pressure_ratio),
            "pumps": [{"key": p.key, "port": p.port, "side": p.side} for p in self.pumps],
            "syringe": {"inner_diameter_mm": s.inner_diameter_mm,
                        "steps_per_mm": s.steps_per_mm, "min_steps": s.min_steps,
                        "max_steps": s.max_steps, "area_m2": s.area_m2,
                        "start_steps": s.start_steps,
                        "prefill_rate_steps_per_s": s.prefill_rate_steps_per_s},
            "control": {"gains": {n: getattr(c.gains, n) for n in _GAIN_NAMES},
                        "gains_preset": c.gains_preset, "stepper_mapping": c.stepper_mapping,
                        "k_U": c.k_U, "sample_rate_hz": c.sample_rate_hz,
                        "allow_unstable": c.allow_unstable,
                        "start_hold_s": c.start_hold_s,
                        "pressure_reference": c.pressure_reference,
                        "atmosphere_mbar": c.atmosphere_mbar,
                        "tuning_verified": bool(self.tuning.holds),
                        "tuning_binding": self.tuning.binding},
            "filters": {"velocity_cutoff_hz": self.filters.velocity_cutoff_hz,
                        "pressure_cutoff_hz": self.filters.pressure_cutoff_hz},
            "safety": dataclasses.asdict(self.safety),
            "firmware": dataclasses.asdict(self.firmware),
            "position": {"source": pos.source, "server_address": pos.server_address,
                         "local_address": pos.local_address, "multicast": pos.multicast,
                         "rigid_body_id": pos.rigid_body_id,
                         "marker_ids": None if pos.marker_ids is None else list(pos.marker_ids),
                         "axis": pos.axis, "sign": pos.sign,
                         "zero_offset_mm": pos.zero_offset_mm,
                         "stale_after_s": pos.stale_after_s,
                         "emulator_port": pos.emulator_port},
            "setpoint": (None if self.setpoint is None else
                         {"schedule": str(self.setpoint.schedule),
                          "ramp_s": self.setpoint.schedule.ramp_s,
                          "stroke_margin_m": self.setpoint.stroke_margin_m}),
        }


# ------------------------------------------------------------------------ the file

#: Every key each section may have, with its default (``_REQUIRED``: no default).
_SCHEMA = {
    "pumps": {"key": _REQUIRED, "port": _REQUIRED, "side": _REQUIRED},
    "syringe": {"inner_diameter_mm": _REQUIRED, "steps_per_mm": _REQUIRED,
                "min_steps": FIRMWARE_MIN_STEPS, "max_steps": _REQUIRED,
                "start_steps": 2000, "prefill_rate_steps_per_s": 1000.0},
    "control": {"gains": _REQUIRED, "stepper_mapping": "gain", "k_U": 6.0,
                "sample_rate_hz": 20.84, "allow_unstable": False, "start_hold_s": 2.0,
                "pressure_reference": "start", "atmosphere_mbar": 1013.25},
    "filters": {"velocity_cutoff_hz": 2.0, "pressure_cutoff_hz": "off"},
    # The dataclasses' defaults: one registry.
    "safety": {f.name: f.default for f in dataclasses.fields(SafetyConfig)},
    "firmware": {f.name: f.default for f in dataclasses.fields(FirmwareConfig)},
    "position": {"source": _REQUIRED, "server_address": None, "local_address": None,
                 "multicast": False, "rigid_body_id": None, "marker_ids": None, "axis": None,
                 "sign": 1, "zero_offset_mm": 0.0, "stale_after_s": 0.1,
                 "emulator_port": 1512},
    "setpoint": {"schedule": _REQUIRED, "ramp_s": 0.0, "stroke_margin_m": 0.0},
}
# [model]: the controller's model, as changes to the paper's parameters (read by
# _Loader.model; the values here are only the keys).
_SCHEMA["model"] = dict({f.name: None for f in dataclasses.fields(PhysicalParams)},
                        pressure_ratio=1e-3)
_OPTIONAL_SECTIONS = ("filters", "safety", "firmware", "setpoint", "model")
_GAINS_TABLE_KEYS = ("preset",) + _GAIN_NAMES


def _known(keys) -> str:
    return ", ".join(keys)


class _Loader:
    """Reads one file's dict; knows which dotted keys came from overrides (for messages)."""

    def __init__(self, path: Path, overrides: dict):
        self.path = path
        self.overridden: set[str] = set()
        self.overrides = dict(overrides)

    def where(self, name: str) -> str:
        if name in self.overridden:
            return f"override {name}"
        within = sorted(o for o in self.overridden if o.startswith(name + "."))
        if within:  # e.g. control.gains, changed by control.gains.k_p
            return f"{self.path} with override {', '.join(within)}: {name}"
        return f"{self.path}: {name}"

    def error(self, name: str, value, allowed: str) -> ParameterError:
        return ParameterError(self.where(name), value, allowed)

    def reraise(self, exc: ParameterError, names=()):
        """Re-raise a section's ParameterError with the file (or override) in front."""
        name = exc.name
        for n in names:  # pumps are named by key in the dataclass, by entry in the file
            name = name.replace(*n)
        cls = type(exc)
        if cls is TuningRefused:
            new = TuningRefused(self.where(name), exc.value, exc.allowed, exc.report)
        else:
            new = ParameterError(self.where(name), exc.value, exc.allowed)
        raise new from exc

    # ---------------------------------------------------------------- overrides

    def apply_overrides(self, data: dict) -> None:
        for dotted, value in self.overrides.items():
            if not isinstance(dotted, str) or not all(dotted.split(".")):
                raise ParameterError("override", dotted, "a dotted key such as "
                                     "'control.sample_rate_hz'")
            parts = dotted.split(".")
            self.overridden.add(dotted)
            section = parts[0]
            if section not in _SCHEMA:
                raise ParameterError(f"override {dotted}", value,
                                     f"a key in one of the sections {_known(_SCHEMA)} "
                                     f"(unknown section {section!r})")
            if section == "pumps":
                self._override_pump(data, dotted, parts, value)
                continue
            if len(parts) == 3 and parts[:2] == ["control", "gains"]:
                self._override_gain(data, dotted, parts[2], value)
                continue
            if len(parts) != 2:
                raise ParameterError(f"override {dotted}", value,
                                     f"'{section}.KEY' with KEY one of "
                                     f"{_known(_SCHEMA[section])}")
            if parts[1] not in _SCHEMA[section]:
                raise ParameterError(f"override {dotted}", value,
                                     f"a key of [{section}]: {_known(_SCHEMA[section])} "
                                     f"(unknown key {parts[1]!r})")
            table = data.setdefault(section, {})
            if not isinstance(table, dict):
                raise self.error(section, table, "a table")
            table[parts[1]] = value

    def _override_pump(self, data, dotted, parts, value):
        if len(parts) != 3 or parts[2] not in _SCHEMA["pumps"]:
            raise ParameterError(f"override {dotted}", value,
                                 f"'pumps.KEY.FIELD' with KEY a pump's key and FIELD one of "
                                 f"{_known(_SCHEMA['pumps'])}")
        pumps = data.get("pumps")
        matches = ([p for p in pumps if isinstance(p, dict) and p.get("key") == parts[1]]
                   if isinstance(pumps, list) else [])
        if not matches:
            keys = [p.get("key") for p in pumps if isinstance(p, dict)] \
                if isinstance(pumps, list) else []
            raise ParameterError(f"override {dotted}", value,
                                 f"the key of a pump in {self.path} (pumps: "
                                 f"{', '.join(map(str, keys)) or 'none'})")
        matches[0][parts[2]] = value
        self.overridden.add(f"pumps.{parts[1]}.{parts[2]}")

    def _override_gain(self, data, dotted, name, value):
        if name not in _GAINS_TABLE_KEYS:
            raise ParameterError(f"override {dotted}", value,
                                 f"a key of control.gains: {_known(_GAINS_TABLE_KEYS)} "
                                 f"(unknown key {name!r})")
        control = data.setdefault("control", {})
        if not isinstance(control, dict):
            raise self.error("control", control, "a table")
        gains = control.get("gains")
        if isinstance(gains, str):
            gains = {"preset": gains}
        elif not isinstance(gains, dict):
            gains = {}
        gains[name] = value
        control["gains"] = gains

    # ---------------------------------------------------------------- sections

    def table(self, data: dict, section: str) -> dict:
        """The section's table with defaults filled in; unknown or missing keys raise."""
        raw = data.get(section)
        if raw is None:
            raw = {}
            if section not in _OPTIONAL_SECTIONS:
                missing = [k for k, v in _SCHEMA[section].items() if v is _REQUIRED]
                raise self.error(section, None, f"a [{section}] table (required; it needs "
                                 f"{_known(missing)})")
        if not isinstance(raw, dict):
            raise self.error(section, raw, f"a [{section}] table")
        return self.fill(raw, _SCHEMA[section], section)

    def fill(self, raw: dict, schema: dict, prefix: str) -> dict:
        for key, value in raw.items():
            if key not in schema:
                raise self.error(f"{prefix}.{key}", value,
                                 f"a key of [{prefix.split('[')[0]}]: {_known(schema)} "
                                 f"(unknown key {key!r})")
        out = {}
        for key, default in schema.items():
            if key in raw:
                out[key] = raw[key]
            elif default is _REQUIRED:
                raise self.error(f"{prefix}.{key}", None, "a value (required key missing)")
            else:
                out[key] = default
        return out

    def gains(self, value) -> tuple:
        name = "control.gains"
        if isinstance(value, str):
            if value not in GAIN_PRESETS:
                raise self.error(name, value, f"a preset ({_known(sorted(GAIN_PRESETS))}) or "
                                 f"a table of {_known(_GAIN_NAMES)}")
            return GAIN_PRESETS[value], value
        if not isinstance(value, dict):
            raise self.error(name, value, f"a preset name ({_known(sorted(GAIN_PRESETS))}) "
                             f"or a table of {_known(_GAIN_NAMES)}")
        for key, v in value.items():
            if key not in _GAINS_TABLE_KEYS:
                raise self.error(f"{name}.{key}", v, f"a key of [control.gains]: "
                                 f"{_known(_GAINS_TABLE_KEYS)} (unknown key {key!r})")
        preset = value.get("preset")
        changes = {}
        for key in _GAIN_NAMES:
            if key in value:
                v = value[key]
                if not _is_real(v):
                    raise self.error(f"{name}.{key}", v, "a number > 0")
                changes[key] = float(v)
        try:
            if preset is not None:
                if preset not in GAIN_PRESETS:
                    raise self.error(f"{name}.preset", preset,
                                     f"one of {_known(sorted(GAIN_PRESETS))}")
                return GAIN_PRESETS[preset].replace(**changes), preset
            missing = [k for k in _GAIN_NAMES if k not in changes]
            if missing:
                raise self.error(f"{name}.{missing[0]}", None,
                                 f"a value: a gains table without 'preset' needs all of "
                                 f"{_known(_GAIN_NAMES)}")
            return Gains(**changes), None
        except ParameterError as exc:
            if exc.name.startswith("Gains."):
                raise self.error(f"{name}.{exc.name[len('Gains.'):]}", exc.value,
                                 exc.allowed) from exc
            raise

    def build(self, data: dict, phys: PhysicalParams) -> RigConfig:
        top_known = list(_SCHEMA)
        for key, value in data.items():
            if key not in _SCHEMA:
                raise self.error(key, value, f"one of the sections {_known(top_known)} "
                                 f"(unknown key {key!r})")

        # pumps: an array of tables
        raw_pumps = data.get("pumps")
        if raw_pumps is None:
            raise self.error("pumps", None, "two [[pumps]] tables (required) with "
                             f"{_known(_SCHEMA['pumps'])}")
        if not isinstance(raw_pumps, list) or not all(isinstance(p, dict) for p in raw_pumps):
            raise self.error("pumps", raw_pumps, "an array of tables: [[pumps]] entries")
        pumps = []
        for n, raw in enumerate(raw_pumps, 1):
            entry = self.fill(raw, _SCHEMA["pumps"], f"pumps[{n}]")
            key = entry["key"]
            # Name the entry by key in messages once the key is valid (as overrides do).
            label = f"pumps.{key}" if isinstance(key, str) and key.isalpha() else f"pumps[{n}]"
            try:
                pumps.append(PumpConfig(**entry))
            except ParameterError as exc:
                self.reraise(exc, [("pumps.key", f"pumps[{n}].key"),
                                   (f"pumps.{key}.", f"{label}.")])

        phys, pressure_ratio = self.model(data.get("model"), phys)
        syr = self.table(data, "syringe")
        ctl = self.table(data, "control")
        fil = self.table(data, "filters")
        saf = self.table(data, "safety")
        fw = self.table(data, "firmware")
        pos = self.table(data, "position")
        gains, preset = self.gains(ctl.pop("gains"))
        if fil["pressure_cutoff_hz"] == "off":
            fil["pressure_cutoff_hz"] = None
        elif isinstance(fil["pressure_cutoff_hz"], str):
            raise self.error("filters.pressure_cutoff_hz", fil["pressure_cutoff_hz"],
                             "a cut-off in Hz (> 0) or 'off'")
        try:
            syringe = SyringeConfig(**syr)
            control = ControlConfig(gains=gains, gains_preset=preset, **ctl)
            filters = FilterConfig(**fil)
            safety = SafetyConfig(**saf)
            firmware = FirmwareConfig(**fw)
            position = PositionConfig(**pos)
            setpoint = None
            if data.get("setpoint") is not None:
                spt = self.table(data, "setpoint")
                try:
                    schedule = SetpointSchedule.from_value(spt["schedule"],
                                                           ramp_s=spt["ramp_s"])
                    setpoint = SetpointConfig(schedule, spt["stroke_margin_m"])
                except ParameterError as exc:
                    self.reraise_setpoint(exc)
            config = RigConfig(pumps=tuple(pumps), syringe=syringe, control=control,
                               position=position, filters=filters, safety=safety,
                               firmware=firmware, setpoint=setpoint, phys=phys, pressure_ratio=pressure_ratio,
                               source=str(self.path))
        except ParameterError as exc:
            if exc.name.startswith(str(self.path)) or exc.name.startswith("override "):
                raise
            if exc.name.startswith("setpoint"):
                self.reraise_setpoint(exc)
            self.reraise(exc)
        return config

    def model(self, raw, phys: PhysicalParams) -> tuple:
        """``[model]``: changes to the controller's model, and the envelope's pressure ratio."""
        if raw is None:
            return phys, 1e-3
        if not isinstance(raw, dict):
            raise self.error("model", raw, "a [model] table")
        fields = [f.name for f in dataclasses.fields(PhysicalParams)]
        allowed = fields + ["pressure_ratio"]
        changes = {}
        for key, value in raw.items():
            if key not in allowed:
                raise self.error(f"model.{key}", value, f"a key of [model]: {_known(allowed)} "
                                 f"(unknown key {key!r})")
            if key != "pressure_ratio":
                changes[key] = _real(f"model.{key}", value, lambda v: True, "a number")
        try:
            phys = phys.replace(**changes)
        except ParameterError as exc:
            name = exc.name.split(".")[-1]
            raise self.error(f"model.{name}", exc.value, exc.allowed) from exc
        ratio = raw.get("pressure_ratio", 1e-3)
        if not _is_real(ratio):
            raise self.error("model.pressure_ratio", ratio, "a number in (0, 0.5]")
        return phys, float(ratio)

    def reraise_setpoint(self, exc: ParameterError):
        """A schedule's own error names (``setpoint breakpoint 2 ...``) as file keys."""
        name, detail = exc.name, ""
        if name.startswith("setpoint breakpoint"):
            name, detail = "setpoint.schedule", ", " + name[len("setpoint "):]
        else:
            name = {"setpoint schedule": "setpoint.schedule",
                    "setpoint breakpoints": "setpoint.schedule",
                    "setpoint ramp_s": "setpoint.ramp_s",
                    "setpoint margin_m": "setpoint.stroke_margin_m"}.get(name, name)
        raise ParameterError(self.where(name) + detail, exc.value, exc.allowed) from exc


def load_config(path, overrides: dict | None = None, *,
                phys: PhysicalParams | None = None) -> RigConfig:
    """Read and validate one rig's TOML file.

    Parameters
    ----------
    path : str or Path
        The file.
    overrides : dict, optional
        ``{"section.key": value}`` (pumps: ``"pumps.KEY.field"``; gains:
        ``"control.gains.k_p"`` etc.), applied to the file's contents before validation.
    phys : PhysicalParams, optional
        The controller's model (default: the paper's); the stroke and the tuning check come
        from it.

    Returns
    -------
    RigConfig

    Raises
    ------
    ParameterError
        Unreadable file, invalid TOML, an unknown section or key (named, with the file), a
        missing required key, a value of the wrong type or out of range, inconsistent
        sections, a setpoint outside the stroke.  The message begins with the file (or
        ``override KEY``) and the dotted key.
    TuningRefused
        The tuning fails a stability condition and ``control.allow_unstable`` is false.
    """
    path = Path(path)
    if overrides is None:
        overrides = {}
    if not isinstance(overrides, dict):
        raise ParameterError("overrides", overrides, "a dict of {'section.key': value}")
    if phys is None:
        phys = PhysicalParams()
    elif not isinstance(phys, PhysicalParams):
        raise ParameterError("phys", phys, "a bellowpair.model.PhysicalParams")
    if not path.is_file():
        raise ParameterError("rig configuration", str(path), "an existing TOML file")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise ParameterError("rig configuration", str(path),
                             f"a readable UTF-8 file ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError("rig configuration", str(path), f"valid TOML ({exc})") from None
    loader = _Loader(path, overrides)
    loader.apply_overrides(data)
    return loader.build(data, phys)


def parse_override(text: str) -> tuple:
    """``"section.key=VALUE"`` (a command-line override) as ``(key, value)``.

    ``VALUE`` is read as a TOML value (``40``, ``2.5``, ``true``, ``"auto"``, ``[3, 7]``);
    anything that is not one is taken as a string (``/dev/ttyACM0``, ``off``,
    ``0:0.001,30:0``).
    """
    if not isinstance(text, str) or "=" not in text:
        raise ParameterError("override", text, "KEY=VALUE, e.g. control.sample_rate_hz=40")
    key, _, raw = text.partition("=")
    key, raw = key.strip(), raw.strip()
    if not key or not all(key.split(".")):
        raise ParameterError("override", text, "KEY=VALUE with a dotted KEY, e.g. "
                             "control.sample_rate_hz=40")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value
