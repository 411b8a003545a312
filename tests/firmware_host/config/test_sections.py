"""firmware_host.config.sections: each section validates itself, without a file, naming its
dotted keys."""

import pytest

from bellowpair.firmware_host.config import ControlConfig, PumpConfig, SyringeConfig
from bellowpair.model import GAIN_PRESETS
from bellowpair.model.errors import ParameterError


def test_the_dataclasses_validate_without_a_file():
    with pytest.raises(ParameterError, match=r"syringe.steps_per_mm = -4 .*in \(0, 10000\] "
                                             r"steps/mm"):
        SyringeConfig(27, -4, 4000)
    with pytest.raises(ParameterError, match=r"pumps.key = 'AB' .*three ASCII letters"):
        PumpConfig("AB", "auto", 1)
    with pytest.raises(ParameterError, match=r"control.k_U = 0 .*> 0"):
        ControlConfig(GAIN_PRESETS["experiment"], k_U=0)


@pytest.mark.parametrize("gap_s", [0, -1, 10.5, True, float("nan")])
def test_the_calibration_frame_gap_is_a_bounded_duration(gap_s):
    from bellowpair.firmware_host.config import FirmwareConfig

    assert FirmwareConfig().calibration_frame_gap_s == 0.5  # the real board's bound
    with pytest.raises(ParameterError, match=r"firmware.calibration_frame_gap_s = "):
        FirmwareConfig(calibration_frame_gap_s=gap_s)
