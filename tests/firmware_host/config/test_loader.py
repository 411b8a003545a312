"""firmware_host.config.loader: one TOML file per rig, validated with errors that name the file,
the key, the value and what is allowed; overrides; the tuning check."""

import dataclasses
import math
import re
import tomllib
from pathlib import Path

import pytest

from bellowpair.firmware_host.config import (EMULATED_CONFIG, FirmwareConfig, RigConfig,
                                             SyringeConfig, TuningRefused, load_config,
                                             parse_override)
from bellowpair.firmware_host.schedule import SetpointSchedule
from bellowpair.model import GAIN_PRESETS
from bellowpair.model.errors import ParameterError
from bellowpair.model.modelfile import load_model
from bellowpair.model.params import ModelParams

EXAMPLE = Path(__file__).resolve().parents[3] / "firmware_host" / "rig_example.toml"

MINIMAL = """\
[[pumps]]
key = "LHS"
port = "/dev/ttyACM0"
side = 1

[[pumps]]
key = "RHS"
port = "auto"
side = 2

[syringe]
inner_diameter_mm = 27
steps_per_mm = 100
max_steps = 4000

[control]
gains = "experiment"

[position]
source = "emulator"
"""


@pytest.fixture
def rig(tmp_path):
    """Write a rig file (MINIMAL by default, or MINIMAL with replacements / additions)."""

    def write(text=MINIMAL, *, replace=(), append=""):
        for old, new in replace:
            assert old in text, old
            text = text.replace(old, new)
        path = tmp_path / "rig.toml"
        path.write_text(text + append)
        return path

    return write


def _raises(path_or_override, key, rest):
    """A regex for a ParameterError message: '<file or override>: <key> = ... <rest>'."""
    return re.escape(str(path_or_override)) + ": " + re.escape(key) + r" = .*" + rest


# ---------------------------------------------------------------------- good files

def test_the_example_file_loads_with_si_values():
    cfg = load_config(EXAMPLE)
    assert tomllib.loads(EXAMPLE.read_text())  # plain TOML
    assert [p.key for p in cfg.pumps] == ["LHS", "RHS"] and cfg.pump(2).key == "RHS"
    assert cfg.syringe_area_m2 == pytest.approx(math.pi * 0.0135 ** 2, rel=1e-15)
    assert cfg.syringe_area_m2 == pytest.approx(5.72555e-4, rel=1e-5)
    assert cfg.steps_per_m == 400_000.0
    assert cfg.sample_period_s == pytest.approx(1 / 20.84)
    assert cfg.pressure_limit_abs_pa == 300_000.0  # below the 16-bit field's 3276.7 mbar
    assert cfg.syringe.max_steps == 2526  # the newer firmware's maxSteps
    # The example shows the defaults (the tick rounded to 20.8333 Hz).
    assert cfg.firmware.tick_hz == pytest.approx(125 / 6, rel=2e-6)
    assert dataclasses.replace(cfg.firmware, tick_hz=125 / 6) == FirmwareConfig()
    assert cfg.as_dict()["firmware"]["steps_per_tick"] == 62
    assert cfg.control.gains == GAIN_PRESETS["experiment"]
    assert cfg.control.stepper_mapping == "gain" and cfg.control.k_U == 6.0
    assert cfg.filters.velocity_cutoff_hz == 2.0 and cfg.filters.pressure_cutoff_hz is None
    assert cfg.position.marker_ids == (1, 2) and cfg.position.axis is None
    assert cfg.setpoint.schedule == SetpointSchedule.parse("0:0.001,30:-0.001,60:0")
    assert cfg.setpoint.stroke_margin_m == 0.0005
    assert cfg.tuning.holds
    assert cfg.as_dict()["control"]["tuning_verified"] is True


def test_defaults_of_a_minimal_file(rig):
    path = rig()
    cfg = load_config(path)
    assert cfg.source == str(path)
    # Each pump's key is its actuator's name in the model (the paper's: LHS, RHS).
    assert [(p.side, p.key, p.auto) for p in cfg.pumps] == [(1, "LHS", False),
                                                            (2, "RHS", True)]
    assert cfg.model.name == "paper_bellows" and cfg.actuator_names == ("LHS", "RHS")
    assert cfg.syringe == SyringeConfig(inner_diameter_mm=27.0, steps_per_mm=100.0,
                                        max_steps=4000, min_steps=10)
    assert cfg.syringe.stroke_m == pytest.approx(0.0399)
    assert cfg.control.sample_rate_hz == 20.84
    assert cfg.safety.pressure_limit_abs_mbar == 3000.0
    assert cfg.safety.watchdog_s == 0.75 and cfg.safety.step_follow_tolerance_steps == 200
    assert cfg.safety.max_pressure_rate_mbar_per_s == 10000.0
    fw = cfg.firmware  # the newer firmware, as measured
    assert (fw.tick_hz, fw.steps_per_tick, fw.quiet_after_key_s) == (125 / 6, 62, 1.0)
    # One tick's worth per cycle at the paper's rate; more when a cycle spans more ticks.
    assert fw.max_move_steps(1 / 20.84) == 62 and fw.max_move_steps(0.192) == 62 * 4
    # 1 s discard + 4000 steps at 41.7 steps/s + 4 s stable, +25 % and 5 s:
    assert cfg.calibration_timeout_s == pytest.approx(1.25 * (1 + 4000 / 41.7 + 4) + 5)
    assert cfg.position.stale_after_s == 0.1 and cfg.position.sign == 1
    assert cfg.setpoint is None
    assert cfg.envelope.x.low == -0.00375


def test_a_gains_table(rig):
    cfg = load_config(rig(replace=[('gains = "experiment"', "")],
                          append="\n[control.gains]\nk_p = 3\nk_m = 4\nk_i = 10\nalpha = 10\n"))
    assert (cfg.control.gains.k_p, cfg.control.gains_preset) == (3.0, None)
    cfg = load_config(rig(replace=[('gains = "experiment"', "")],
                          append='\n[control.gains]\npreset = "simulation"\nk_i = 5\n'))
    g = cfg.control.gains
    assert (g.k_p, g.k_m, g.k_i, g.alpha) == (1.0, 2.0, 5.0, 10.0)
    assert cfg.control.gains_preset == "simulation"


def test_natnet_position(rig):
    natnet = ('source = "natnet"\nserver_address = "192.168.1.10"\n'
              'local_address = "192.168.1.20"\nrigid_body_id = 3\naxis = "z"\nsign = -1\n'
              'zero_offset_mm = 12.5\n')
    cfg = load_config(rig(replace=[('source = "emulator"\n', natnet)]))
    p = cfg.position
    assert (p.source, p.rigid_body_id, p.axis, p.sign) == ("natnet", 3, "z", -1)
    assert p.zero_offset_m == pytest.approx(0.0125)


# ---------------------------------------------------------------------- refused files

def test_unknown_keys_are_named_with_the_file(rig):
    path = rig(replace=[("max_steps = 4000", "max_steps = 4000\nmax_step = 4000")])
    with pytest.raises(ParameterError, match=_raises(path, "syringe.max_step",
                                                     r"unknown key 'max_step'")):
        load_config(path)
    path = rig(append="\n[sensors]\nrate = 1\n")
    with pytest.raises(ParameterError, match=_raises(path, "sensors", r"one of the sections "
                                                     r".*unknown key 'sensors'")):
        load_config(path)
    path = rig(replace=[('port = "auto"', 'port = "auto"\nbaud = 9600')])
    with pytest.raises(ParameterError, match=_raises(path, "pumps[2].baud",
                                                     r"unknown key 'baud'")):
        load_config(path)
    path = rig(replace=[('gains = "experiment"', "")],
               append="\n[control.gains]\npreset = \"experiment\"\nkp = 3\n")
    with pytest.raises(ParameterError, match=_raises(path, "control.gains.kp",
                                                     r"unknown key 'kp'")):
        load_config(path)


@pytest.mark.parametrize("old, new, key, rest", [
    ("max_steps = 4000\n", "", "syringe.max_steps", r"required key missing"),
    ('gains = "experiment"\n', "", "control.gains", r"required key missing"),
    ('source = "emulator"\n', "", "position.source", r"required key missing"),
])
def test_missing_required_keys(rig, old, new, key, rest):
    path = rig(replace=[(old, new)])
    with pytest.raises(ParameterError, match=_raises(path, key, rest)):
        load_config(path)


def test_missing_sections(rig):
    path = rig(MINIMAL.split("[syringe]")[1].join(["[syringe]", ""]))
    with pytest.raises(ParameterError, match=_raises(path, "pumps", r"two \[\[pumps\]\]")):
        load_config(path)
    path = rig(MINIMAL.replace("[position]\nsource = \"emulator\"\n", ""))
    with pytest.raises(ParameterError, match=_raises(path, "position",
                                                     r"required; it needs source")):
        load_config(path)


@pytest.mark.parametrize("old, new, key, rest", [
    ("steps_per_mm = 100", 'steps_per_mm = "100"', "syringe.steps_per_mm", r"a real number"),
    ("steps_per_mm = 100", "steps_per_mm = 100000", "syringe.steps_per_mm", r"\(0, 10000\]"),
    ("inner_diameter_mm = 27", "inner_diameter_mm = 0", "syringe.inner_diameter_mm",
     r"in \(0, 100\] mm"),
    ("inner_diameter_mm = 27", "inner_diameter_mm = nan", "syringe.inner_diameter_mm",
     r"in \(0, 100\] mm"),
    ("max_steps = 4000", "max_steps = 4000\nmin_steps = 5", "syringe.min_steps",
     r">= 10 steps \(the firmware clamps"),
    ("max_steps = 4000", "max_steps = 4000.0", "syringe.max_steps", r"an integer"),
    ("max_steps = 4000", "max_steps = 9", "syringe.max_steps", r"\[min_steps = 10,"),
    ("side = 2", "side = 3", "pumps.RHS.side", r"2, the index of actuator RHS in the model "
                                               r"paper_bellows \(1 LHS, 2 RHS\)"),
    ('key = "LHS"', 'key = "L1S"', "pumps[1].key", r"three ASCII letters"),
    ('port = "/dev/ttyACM0"', 'port = ""', "pumps.LHS.port", r"'auto'"),
    ('gains = "experiment"', 'gains = "fast"', "control.gains", r"a preset"),
    ('gains = "experiment"', 'gains = "experiment"\nsample_rate_hz = 0',
     "control.sample_rate_hz", r"in \(0, 1000\] Hz"),
    ('gains = "experiment"', 'gains = "experiment"\nstepper_mapping = "min_jerk"',
     "control.stepper_mapping", r"one of 'gain', 'min_jerk_2dt'"),
    ('gains = "experiment"', 'gains = "experiment"\nk_U = true', "control.k_U", r"a real number"),
    ("side = 2", "side = 2.0", "pumps.RHS.side", r"an integer >= 1"),  # 2.0 is a float
    ('gains = "experiment"', 'gains = "experiment"\nsample_rate_hz = inf',
     "control.sample_rate_hz", r"a finite real number"),
    ('gains = "experiment"', 'gains = "experiment"\nallow_unstable = "yes"',
     "control.allow_unstable", r"true or false"),
    ('source = "emulator"', 'source = "vicon"', "position.source",
     r"one of 'emulator', 'natnet'"),
    ('source = "emulator"', 'source = "emulator"\nmarker_ids = [3, 3]', "position.marker_ids",
     r"two different marker IDs"),
    ('source = "emulator"', 'source = "emulator"\nrigid_body_id = 1', "position.axis",
     r"required with rigid_body_id"),
    ('source = "emulator"', 'source = "emulator"\nmarker_ids = [1, 2]\naxis = "x"',
     "position.axis", r"no axis"),
    ('source = "emulator"', 'source = "natnet"\nrigid_body_id = 1\naxis = "x"',
     "position.server_address", r"required with source = 'natnet'"),
    ('source = "emulator"', 'source = "natnet"\nserver_address = "optitrack.local"',
     "position.server_address", r"not a host name"),
    ('source = "emulator"', 'source = "natnet"\nserver_address = "10.0.0.1"\n'
     'local_address = "10.0.0.2"', "position.rigid_body_id", r"marker_ids"),
    ('source = "emulator"', 'source = "emulator"\nsign = 2', "position.sign", r"1 or -1"),
    ('source = "emulator"', 'source = "emulator"\nstale_after_s = 0', "position.stale_after_s",
     r"in \(0, 10\] s"),
])
def test_wrong_types_and_ranges(rig, old, new, key, rest):
    path = rig(replace=[(old, new)])
    with pytest.raises(ParameterError, match=_raises(path, key, rest)):
        load_config(path)


@pytest.mark.parametrize("append, key, rest", [
    ("\n[filters]\npressure_cutoff_hz = \"on\"\n", "filters.pressure_cutoff_hz", r"'off'"),
    ("\n[filters]\nvelocity_cutoff_hz = 11.0\n", "filters.velocity_cutoff_hz",
     r"< 10.42 Hz, the Nyquist frequency of control.sample_rate_hz = 20.84 Hz"),
    ("\n[safety]\npressure_limit_abs_mbar = 900\n", "safety.pressure_limit_abs_mbar",
     r"above the atmosphere"),
    ("\n[safety]\npressure_limit_abs_mbar = 3500\n", "safety.pressure_limit_abs_mbar",
     r"below the firmware's 16-bit pressure field, which wraps at 3276.8 mbar"),
    ("\n[safety]\npressure_limit_abs_mbar = 3276.7\n", "safety.pressure_limit_abs_mbar",
     r"in \(1000, 3276.7\) mbar"),
    ("\n[safety]\nmax_pressure_rate_mbar_per_s = 0\n", "safety.max_pressure_rate_mbar_per_s",
     r"> 0 mbar/s"),
    ("\n[firmware]\nstop_timeout_s = 1.5\n", "firmware.stop_timeout_s",
     r"longer than quiet_after_key_s \+ stop_resend_s \+ the 8 ticks"),
    ("\n[firmware]\nsteps_per_tick = 0\n", "firmware.steps_per_tick", r">= 1 step"),
    ("\n[firmware]\ncalibration_travel_steps = -1\n", "firmware.calibration_travel_steps",
     r"'max_steps'"),
    ("\n[firmware]\nbogus = 1\n", "firmware.bogus", r"unknown key 'bogus'"),
    ("\n[firmware]\nsteps_per_tick = 10\n", "syringe.prefill_rate_steps_per_s",
     r"<= 208.333 steps/s, the board's real step rate"),
    ("\n[safety]\nwatchdog_s = 0.1\n", "safety.watchdog_s",
     r"> 0.12 s, 2.5 ticks at firmware.tick_hz = 20.8333 Hz \(a reply that slips a tick"),
    ("\n[firmware]\ncalibration_rate_steps_per_s = 1e-300\n",
     "firmware.calibration_rate_steps_per_s", r"in \[1, 100000\] steps/s"),
    ("\n[safety]\nwatchdog_s = 0.04\n", "safety.watchdog_s",
     r"> 0.0479846 s, one loop period"),
    ("\n[safety]\nstep_follow_tolerance_steps = 0\n", "safety.step_follow_tolerance_steps",
     r">= 1 step"),
])
def test_section_values_and_cross_checks(rig, append, key, rest):
    path = rig(append=append)
    with pytest.raises(ParameterError, match=_raises(path, key, rest)):
        load_config(path)


@pytest.mark.parametrize("old, new, key, rest", [
    ("side = 1", "side = 2", "pumps.LHS.side", r"1, the index of actuator LHS"),
    ('key = "RHS"', 'key = "LHS"', "pumps.key", r"each actuator's key once \(LHS is given 2 "
                                                r"times"),
    ('port = "auto"', 'port = "/dev/ttyACM0"', "pumps.RHS.port", r"other than pump LHS's"),
])
def test_the_two_pumps_must_differ(rig, old, new, key, rest):
    path = rig(replace=[(old, new)])
    with pytest.raises(ParameterError, match=_raises(path, key, rest)):
        load_config(path)


def test_three_pumps_are_refused(rig):
    # The paper's pair has two actuators: a third pump's key is no actuator's name.
    path = rig(append='\n[[pumps]]\nkey = "TOP"\nport = "auto"\nside = 1\n')
    with pytest.raises(ParameterError, match=_raises(path, "pumps[3].key",
                                                     r"an actuator of the model paper_bellows: "
                                                     r"LHS, RHS")):
        load_config(path)


def test_unreadable_files(tmp_path):
    with pytest.raises(ParameterError, match=r"rig configuration = .*nothere.toml.*an existing "
                                             r"TOML file"):
        load_config(tmp_path / "nothere.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[syringe\n")
    with pytest.raises(ParameterError, match=r"rig configuration = .*bad.toml.*valid TOML"):
        load_config(bad)


# ---------------------------------------------------------------------- setpoint

def test_a_setpoint_outside_the_stroke_is_refused_before_anything_moves(rig):
    path = rig(append='\n[setpoint]\nschedule = "0:0.001,30:-0.004"\n')
    with pytest.raises(ParameterError, match=_raises(
            path, "setpoint.schedule, breakpoint 2 (t_s = 30.0 s) x_star_m",
            r"-0.004 .*in \(-0.00375, 0.00375\) m \(the stroke\)")):
        load_config(path)
    path = rig(append='\n[setpoint]\nschedule = "0:0.001,30:0.0034"\nstroke_margin_m = 0.0005\n')
    with pytest.raises(ParameterError, match=r"breakpoint 2 .*less a margin of 0.0005 m"):
        load_config(path)


def test_setpoint_forms_and_syntax_errors(rig):
    cfg = load_config(rig(append="\n[setpoint]\nschedule = 0.002\n"))
    assert cfg.setpoint.schedule.is_constant and cfg.setpoint.schedule.at(5) == 0.002
    cfg = load_config(rig(append="\n[setpoint]\nschedule = [[0, 0.001], [10, 0]]\n"
                                 "ramp_s = 2\n"))
    assert cfg.setpoint.schedule.at(11) == pytest.approx(0.0005)
    path = rig(append='\n[setpoint]\nschedule = "0:0.001;30:0"\n')
    with pytest.raises(ParameterError, match=_raises(path, "setpoint.schedule",
                                                     r"seconds:metres.*item 1")):
        load_config(path)
    path = rig(append='\n[setpoint]\nschedule = "0:0.001,30:0"\nramp_s = 40\n')
    with pytest.raises(ParameterError, match=_raises(path, "setpoint.ramp_s", r"<= 30.0 s")):
        load_config(path)


# ---------------------------------------------------------------------- tuning

def test_an_unstable_tuning_is_refused_with_the_binding_condition(rig):
    path = rig(replace=[('gains = "experiment"', "")],
               append='\n[control.gains]\npreset = "experiment"\nalpha = 30\n')
    with pytest.raises(TuningRefused) as info:
        load_config(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: control.gains = ")
    assert "Binding condition: (R - alpha M) alpha k_m > 1/4" in msg
    assert "alpha < R/M (for all x)" in msg and "FAILS" in msg
    assert "control.allow_unstable = true" in msg
    assert not info.value.report.holds
    assert isinstance(info.value, ParameterError)
    # allowed on purpose:
    cfg = load_config(path, {"control.allow_unstable": True})
    assert not cfg.tuning.holds and cfg.control.gains.alpha == 30.0
    assert cfg.as_dict()["control"]["tuning_verified"] is False


def test_a_marginal_tuning_names_its_binding_condition(rig):
    # (R - alpha M) alpha k_m with k_m = 0.01 is about 0.247 < 1/4: only the Sylvester
    # condition fails
    path = rig()
    with pytest.raises(TuningRefused, match=re.escape(f"{path} with override control.gains.k_m, "
                                                      "control.gains.k_p: control.gains = ")
                       + r".*fails 1: .*Binding condition: \(R - alpha M\) alpha k_m > 1/4"):
        load_config(path, {"control.gains.k_m": 0.01, "control.gains.k_p": 1.0})


def test_a_gain_the_model_refuses(rig):
    path = rig()
    with pytest.raises(ParameterError, match=r"override control.gains.k_p = -1 .*> 0 N/m"):
        load_config(path, {"control.gains.k_p": -1})
    path = rig(replace=[('gains = "experiment"', "")],
               append="\n[control.gains]\nk_p = 3\nk_m = 4\nk_i = 10\n")
    with pytest.raises(ParameterError, match=_raises(path, "control.gains.alpha",
                                                     r"needs all of k_p, k_m, k_i, alpha")):
        load_config(path)


# ---------------------------------------------------------------------- overrides

def test_overrides_apply_before_validation(rig):
    path = rig()
    cfg = load_config(path, {"control.sample_rate_hz": 40, "pumps.RHS.port": "/dev/ttyUSB1",
                             "control.gains.k_p": 5.0, "setpoint.schedule": "0:0.002",
                             "filters.pressure_cutoff_hz": 3.0})
    assert cfg.sample_period_s == 0.025
    assert cfg.pump(2).port == "/dev/ttyUSB1"
    assert cfg.control.gains.k_p == 5.0 and cfg.control.gains.k_m == 4.0
    assert cfg.control.gains_preset == "experiment"
    assert cfg.setpoint.schedule.at(0) == 0.002
    assert cfg.filters.pressure_cutoff_hz == 3.0
    assert load_config(path).control.sample_rate_hz == 20.84  # the file is unchanged


@pytest.mark.parametrize("overrides, message", [
    ({"control.sample_rate_hz": -1}, r"override control.sample_rate_hz = -1 .*\(0, 1000\]"),
    ({"control.rate": 40}, r"override control.rate = 40 .*unknown key 'rate'"),
    ({"contrl.sample_rate_hz": 40}, r"override contrl.sample_rate_hz .*unknown section "
                                    r"'contrl'"),
    ({"pumps.TOP.port": "auto"}, r"override pumps.TOP.port .*pumps: LHS, RHS"),
    ({"pumps.LHS.side": 2}, r"override pumps.LHS.side = 2 .*expected 1, the index of "
                            r"actuator LHS"),
    ({"pumps.LHS.speed": 1}, r"override pumps.LHS.speed .*'pumps.KEY.FIELD'"),
    ({"syringe": 1}, r"override syringe = 1 .*'syringe.KEY'"),
    ({"control.gains.beta": 1}, r"override control.gains.beta .*unknown key 'beta'"),
    ({"pumps.LHS.port": 7}, r"override pumps.LHS.port = 7 .*serial port path"),
    ({"setpoint.schedule": "0:0.01"}, r"override setpoint.schedule, breakpoint 1 "
                                      r"\(t_s = 0.0 s\) x_star_m = 0.01"),
])
def test_bad_overrides_are_named_as_overrides(rig, overrides, message):
    with pytest.raises(ParameterError, match=message):
        load_config(rig(), overrides)


def test_parse_override():
    assert parse_override("control.sample_rate_hz=40") == ("control.sample_rate_hz", 40)
    assert parse_override("control.k_U = 2.5") == ("control.k_U", 2.5)
    assert parse_override("control.allow_unstable=true") == ("control.allow_unstable", True)
    assert parse_override("pumps.LHS.port=/dev/ttyACM0") == ("pumps.LHS.port", "/dev/ttyACM0")
    assert parse_override("filters.pressure_cutoff_hz=off") == ("filters.pressure_cutoff_hz",
                                                                "off")
    assert parse_override('pumps.LHS.port="auto"') == ("pumps.LHS.port", "auto")
    assert parse_override("position.marker_ids=[3, 7]") == ("position.marker_ids", [3, 7])
    assert parse_override("setpoint.schedule=0:0.001,30:0") == ("setpoint.schedule",
                                                                "0:0.001,30:0")
    with pytest.raises(ParameterError, match=r"override = 'control' .*KEY=VALUE"):
        parse_override("control")
    with pytest.raises(ParameterError, match=r"override = 'a..b=1' .*dotted KEY"):
        parse_override("a..b=1")


# ---------------------------------------------------------------------- one gains parser

@pytest.mark.parametrize("table, key, value, allowed", [
    ("k_m = -2.0\n", "k_m", -2.0, "> 0"),
    ("k_p = 'two'\n", "k_p", "two", "a real number > 0 N/m"),
    ("k_i = true\n", "k_i", True, "a real number > 0 1/s"),
    ("alpha = inf\n", "alpha", math.inf, "a finite real number > 0 1/s"),
    ("preset = 'fast'\n", "preset", "fast", "a preset: one of experiment, simulation"),
    ("kp = 1.0\n", "kp", 1.0, "a key of a gains table: preset, k_p, k_m, k_i, alpha "
                              "(unknown key 'kp')"),
])
def test_a_bad_gains_table_is_the_same_error_in_a_rig_file_and_a_gains_file(
        rig, tmp_path, table, key, value, allowed):
    from bellowpair.verify.tuning import gains_from_file

    path = rig(replace=[('gains = "experiment"', "")], append="\n[control.gains]\n" + table)
    with pytest.raises(ParameterError) as in_rig:
        load_config(path)
    gains_file = tmp_path / "gains.toml"
    gains_file.write_text("[gains]\n" + table)
    with pytest.raises(ParameterError) as in_gains_file:
        gains_from_file(gains_file)
    assert in_rig.value.name == f"{path}: control.gains.{key}"
    assert in_gains_file.value.name == f"{gains_file}: [gains].{key}"
    for error in (in_rig.value, in_gains_file.value):
        assert (error.value, error.allowed) == (value, allowed)


def test_the_tables_keys_and_defaults_are_the_dataclasses_fields(rig):
    # A key the dataclass has is a key of the file, with the dataclass's default.
    cfg = load_config(rig())
    for section in ("syringe", "control", "filters", "safety", "firmware", "position"):
        values = cfg.as_dict()[section]
        obj = getattr(cfg, section)
        for f in dataclasses.fields(obj):
            assert f.name in values
            if (f.default is not dataclasses.MISSING and f.name not in MINIMAL
                    and f.metadata.get("file", True)):
                assert getattr(obj, f.name) == f.default, (section, f.name)
    with pytest.raises(ParameterError, match=r"unknown key 'gains_preset'"):
        load_config(rig(), {"control.gains_preset": "experiment"})  # not a key of the file


# ---------------------------------------------------------------------- an identified model

IDENTIFIED = """
[identification]
parameters = ["Gamma0", "V0", "R", "m"]
syringe_inner_diameter_mm = 27.1
"""


def _identified_copy(folder: Path, identification: str = IDENTIFIED) -> Path:
    """The paper's model file as `bellowpair identify` writes it: fitted values in
    [parameters], and an [identification] table."""
    from bellowpair.model.modelfile import PAPER_MODEL

    text = PAPER_MODEL.read_text()
    for old, new in (("Gamma0 = 2e9 ", "Gamma0 = 1.3e6"), ("V0 = 1e-7", "V0 = 1.7e-5")):
        assert old in text, old
        text = text.replace(old, new, 1)
    path = folder / "FIT.toml"
    path.write_text(text + identification)
    return path


@pytest.fixture(scope="module")
def identified(tmp_path_factory):
    """``(path, config)``: the emulated rig loaded with an identified copy of its model (the
    tuning check, seconds for a new model, runs once)."""
    path = _identified_copy(tmp_path_factory.mktemp("identified"))
    return path, load_config(EMULATED_CONFIG, model=path)


@pytest.fixture
def quick_tuning(identified, monkeypatch):
    """The tuning check replaced by the identified config's report: the tests using it are
    about which values the loader takes, decided before the check."""
    monkeypatch.setattr(RigConfig, "_check_tuning", lambda self: identified[1].tuning)


def test_identified_values_supersede_the_rig_files(identified):
    path, cfg = identified
    assert tomllib.loads(EMULATED_CONFIG.read_text())["model"]["Gamma0"] == 1e6
    assert not cfg.is_paper_model and isinstance(cfg.phys, ModelParams)
    assert cfg.phys.Gamma0 == 1.3e6 and cfg.phys.V0 == 1.7e-5
    assert cfg.syringe.inner_diameter_mm == 27.1
    assert cfg.pressure_ratio == 0.2  # not a parameter: the rig file's still
    assert cfg.superseded == (
        f"{EMULATED_CONFIG}: model.Gamma0 = 1000000.0 (identified: 1300000.0 in {path})",
        f"{EMULATED_CONFIG}: model.V0 = 2e-05 (identified: 1.7e-05 in {path})",
        f"{EMULATED_CONFIG}: syringe.inner_diameter_mm = 27.0 (identified: 27.1 in {path})")
    # In the log's metadata: the config's and the model's summaries.
    summary = cfg.model_summary()
    assert summary["superseded"] == list(cfg.superseded)
    assert summary["sha256"] == load_model(path).sha256
    meta = cfg.as_dict()
    assert meta["model_file"]["superseded"] == list(cfg.superseded)
    assert (meta["model"]["Gamma0"], meta["syringe"]["inner_diameter_mm"]) == (1.3e6, 27.1)
    assert cfg.tuning is not None


def test_a_rig_file_naming_the_identified_file_is_superseded_the_same(identified, tmp_path):
    path, cfg = identified
    text = EMULATED_CONFIG.read_text().replace("[model]\n", f'[model]\nfile = "{path}"\n', 1)
    rig = tmp_path / "rig.toml"
    rig.write_text(text)
    loaded = load_config(rig)  # the same model and values: its tuning check is cached
    assert (loaded.phys, loaded.syringe) == (cfg.phys, cfg.syringe)
    assert loaded.superseded == tuple(s.replace(str(EMULATED_CONFIG), str(rig))
                                      for s in cfg.superseded)


def test_an_override_wins_over_the_identified_value(identified, quick_tuning):
    path, _ = identified
    cfg = load_config(EMULATED_CONFIG, {"model.Gamma0": 9e5}, model=path)
    assert cfg.phys.Gamma0 == 9e5 and cfg.phys.V0 == 1.7e-5
    assert [s.split(" = ")[0] for s in cfg.superseded] == [
        f"{EMULATED_CONFIG}: model.V0", f"{EMULATED_CONFIG}: syringe.inner_diameter_mm"]
    cfg = load_config(EMULATED_CONFIG, {"syringe.inner_diameter_mm": 26.5}, model=path)
    assert cfg.syringe.inner_diameter_mm == 26.5 and cfg.phys.Gamma0 == 1.3e6
    assert not any("syringe" in s for s in cfg.superseded)


def test_without_identified_names_the_rig_files_values_stay(tmp_path, quick_tuning):
    path = _identified_copy(tmp_path, '\n[identification]\nnote = "no fit yet"\n')
    cfg = load_config(EMULATED_CONFIG, model=path)
    assert (cfg.phys.Gamma0, cfg.phys.V0) == (1e6, 2e-5)
    assert cfg.syringe.inner_diameter_mm == 27.0
    assert cfg.superseded == () and "superseded" not in cfg.model_summary()


def test_without_identification_nothing_is_superseded(rig, quick_tuning):
    cfg = load_config(rig())
    assert cfg.superseded == () and "superseded" not in cfg.as_dict()["model_file"]


def test_a_bad_identified_bore_is_named_in_the_model_file(tmp_path):
    path = _identified_copy(tmp_path, IDENTIFIED.replace("27.1", "150.0"))
    with pytest.raises(ParameterError, match=_raises(
            path, "identification.syringe_inner_diameter_mm", r"in \(0, 100\] mm")):
        load_config(EMULATED_CONFIG, model=path)
