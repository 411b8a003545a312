"""The co-contraction laws on the rig: chosen in the config (``control.law``) or on the command
line, refused before anything moves where they mean nothing or ask for a pressure the rig may
not reach, and measured on the in-process emulated rig (mismatch and noise on) through the
Fig. 6 schedule with 50 g: the common mode held, the position as accurate as the paper's law,
which lets the common mode drift."""

import pytest

from bellowpair.firmware_host.analysis.common_mode import common_mode, common_mode_drift
from bellowpair.firmware_host.analysis.segments import error_statistics
from bellowpair.firmware_host.config import (EMULATED_CONFIG, EMULATED_SINGLE_CONFIG,
                                             load_config)
from bellowpair.firmware_host.controllers import EnergyShapingController
from bellowpair.firmware_host.emulator.rigs import EmulatedRig
from bellowpair.firmware_host.runlog import read_log
from bellowpair.firmware_host.schedule import SetpointSchedule
from bellowpair.model.errors import EnvelopeError, ParameterError

FIG6 = "0:0.001,20:-0.001,40:0"
BAND_M = 0.05e-3


def test_the_law_and_its_inputs_come_from_the_config():
    config = load_config(EMULATED_CONFIG, {"control.law": "cocontraction",
                                           "control.common_mode_pa": 1500.0,
                                           "control.k_c": 2.0})
    assert config.control.law_inputs == (1500.0, 2.0)
    ctl = EnergyShapingController.from_config(config)
    assert ctl.law == "cocontraction" and ctl.law_inputs == (1500.0, 2.0)
    assert ctl.describe() == {"law": "cocontraction", "P_c": 1500.0, "k_c": 2.0}
    floor = load_config(EMULATED_CONFIG, {"control.law": "floor"})
    assert floor.control.law_inputs == (200.0, 1.0, 50.0)  # the defaults
    assert load_config(EMULATED_CONFIG).control.law_inputs == ()  # shipped


@pytest.mark.parametrize("overrides, message", [
    ({"control.law": "pid"}, "control.law = 'pid' is not allowed: expected one of"),
    ({"control.law": "cocontraction", "control.k_c": 0.0}, r"control.k_c = 0.0 .* > 0 1/s"),
    ({"control.law": "floor", "control.floor_width_pa": -5.0},
     r"control.floor_width_pa = -5.0 .* > 0 Pa"),
    # 3000 mbar absolute is the safety limit: 2e5 Pa gauge is above it.
    ({"control.law": "cocontraction", "control.common_mode_pa": 2.5e5},
     r"control.common_mode_pa = 250000.0 .*safety.pressure_limit_abs_mbar"),
    ({"control.law": "floor", "control.pressure_floor_pa": -2e5},
     r"control.pressure_floor_pa = -200000.0 .* envelope"),
])
def test_bad_law_settings_are_refused_with_the_key(overrides, message):
    with pytest.raises(ParameterError, match=message):
        load_config(EMULATED_CONFIG, overrides)


def test_a_co_contraction_law_is_refused_for_one_actuator():
    with pytest.raises(ParameterError, match="control.law = 'cocontraction' .* no null "
                                             "space"):
        load_config(EMULATED_SINGLE_CONFIG, {"control.law": "cocontraction"})


def test_the_controller_checks_its_law_inputs():
    config = load_config(EMULATED_CONFIG)
    with pytest.raises(ParameterError, match=r"law_inputs of law 'cocontraction' .* 2 "
                                             r"values \(P_c, k_c\)"):
        EnergyShapingController(config.phys, config.control.gains, law="cocontraction",
                                law_inputs=(1000.0,), envelope=config.envelope)
    with pytest.raises(EnvelopeError, match="k_c"):
        EnergyShapingController(config.phys, config.control.gains, law="cocontraction",
                                law_inputs=(1000.0, -1.0), envelope=config.envelope)


def _fig6(tmp_path, law, **control):
    overrides = {"control.law": law, **{f"control.{k}": v for k, v in control.items()}}
    config = load_config(EMULATED_CONFIG, overrides)
    path = tmp_path / f"{law}.csv"
    with EmulatedRig(load_g=50.0, seed=0)(config) as rig:
        result = rig.run(path, schedule=SetpointSchedule.parse(FIG6), duration_s=60.0,
                         overwrite=True)
    assert result.status == "completed", result.message
    return read_log(path)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fig6")
    return {"shipped": _fig6(tmp, "shipped"),
            "cocontraction": _fig6(tmp, "cocontraction", common_mode_pa=1000.0),
            "floor": _fig6(tmp, "floor", pressure_floor_pa=300.0, floor_width_pa=50.0)}


def _settled_accuracy(data):
    stats = error_statistics(data)
    assert stats.settled, [s.settling_time_s for s in stats.segments]
    return stats.max_abs_error_m


@pytest.mark.slow
def test_the_co_contraction_law_holds_the_common_mode_within_5_percent(runs):
    data = runs["cocontraction"]
    assert data.metadata["controller_details"] == {"law": "cocontraction", "P_c": 1000.0,
                                                   "k_c": 1.0}
    drift = common_mode_drift(data, setpoint_pa=1000.0)
    assert drift["relative_drift"] <= 0.05, drift
    assert all(s["settled"] for s in drift["segments"])
    assert _settled_accuracy(data) <= BAND_M


@pytest.mark.slow
def test_the_paper_s_law_lets_the_common_mode_drift(runs):
    shipped = common_mode_drift(runs["shipped"])
    held = common_mode_drift(runs["cocontraction"], setpoint_pa=1000.0)
    # Measured: ~1000 Pa of drift through the three setpoints, against ~20 Pa held.
    assert shipped["drift_pa"] > 10 * held["drift_pa"]
    assert _settled_accuracy(runs["shipped"]) <= BAND_M


#: One plunger step moves one pressure of the emulated rig by 70-90 Pa (rig_emulated.toml):
#: a floor is held to within a step.
STEP_PA = 90.0


@pytest.mark.slow
def test_the_floor_law_keeps_every_pressure_above_its_floor(runs):
    data = runs["floor"]
    drift = common_mode_drift(data, quantity="smooth_min", setpoint_pa=300.0, width_pa=50.0)
    assert drift["drift_pa"] <= STEP_PA, drift
    lowest = common_mode_drift(data, quantity="min", setpoint_pa=300.0)
    for seg in lowest["segments"]:
        assert seg["settled"] and seg["low_pa"] >= 300.0 - STEP_PA, seg
    # The paper's law takes a pressure into suction on the same schedule.
    shipped = common_mode_drift(runs["shipped"], quantity="min")
    assert min(seg["low_pa"] for seg in shipped["segments"]) < 0.0
    assert _settled_accuracy(data) <= BAND_M


@pytest.mark.slow
def test_the_smooth_minimum_of_a_log_is_below_its_minimum(runs):
    data = runs["shipped"].control_only()
    low = common_mode(data, "smooth_min", 50.0)
    assert (low <= data["P1"] + 1e-9).all() and (low <= data["P2"] + 1e-9).all()
    with pytest.raises(ParameterError, match="quantity = 'median'"):
        common_mode(data, "median")


@pytest.mark.slow
@pytest.mark.subprocess  # the three pistons' extension is built on demand the first time
def test_three_pistons_hold_their_two_null_space_coordinates(tmp_path):
    """N = 3: the mean pressure at P_c and the two same-side pistons at one pressure (eta_2 =
    P1 - P2), through the Fig. 6 schedule with 50 g; the paper's law drifts by kPa."""
    from bellowpair.firmware_host.config import EMULATED_THREE_CONFIG

    runs = {}
    for law in ("cocontraction", "shipped"):
        config = load_config(EMULATED_THREE_CONFIG, {"control.law": law,
                                                     "setpoint.schedule": FIG6})
        path = tmp_path / f"{law}.csv"
        with EmulatedRig(load_g=50.0, seed=0)(config) as rig:
            result = rig.run(path, duration_s=60.0, overwrite=True)
        assert result.status == "completed", result.message
        runs[law] = read_log(path)
    held = common_mode_drift(runs["cocontraction"], setpoint_pa=1000.0)
    assert held["relative_drift"] <= 0.05, held
    assert _settled_accuracy(runs["cocontraction"]) <= BAND_M
    control = runs["cocontraction"].control_only()
    stats = error_statistics(runs["cocontraction"])
    last = control["t"] >= stats.segments[-1].settled_at_s
    difference = control["P1"][last] - control["P2"][last]
    assert abs(difference.mean()) <= STEP_PA  # eta_2: equal within a step
    assert common_mode_drift(runs["shipped"])["drift_pa"] > 20 * held["drift_pa"]
