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

The package: :mod:`.sections` (one dataclass per table, each validating itself),
:mod:`.rig` (:class:`RigConfig`, the sections cross-checked, the tuning check), :mod:`.loader`
(the file, its keys derived from the dataclasses, overrides).
"""

from .loader import EMULATED_CONFIG, EXAMPLE_CONFIG, load_config, parse_override
from .rig import RigConfig, TuningRefused
from .sections import (AXES, CALIBRATION_STOP_BAND_MBAR, POSITION_SOURCES, PRESSURE_REFERENCES,
                       STEPPER_MAPPINGS, TRAVEL_MAX_STEPS, ControlConfig, FilterConfig,
                       FirmwareConfig, PositionConfig, PumpConfig, SafetyConfig, SetpointConfig,
                       SyringeConfig)

__all__ = ["EMULATED_CONFIG", "EXAMPLE_CONFIG", "RigConfig", "PumpConfig", "SyringeConfig",
           "ControlConfig", "FilterConfig", "SafetyConfig", "FirmwareConfig", "PositionConfig",
           "SetpointConfig", "TuningRefused", "load_config", "parse_override",
           "STEPPER_MAPPINGS", "POSITION_SOURCES", "AXES", "PRESSURE_REFERENCES",
           "TRAVEL_MAX_STEPS", "CALIBRATION_STOP_BAND_MBAR"]
