"""firmware_host.config.rig: a RigConfig checks its tuning against the model it carries."""

import pytest

from bellowpair.firmware_host.config import (EXAMPLE_CONFIG, ControlConfig, RigConfig,
                                             TuningRefused, load_config)
from bellowpair.model import GAIN_PRESETS, PhysicalParams


def test_a_rig_config_refuses_an_unstable_tuning_without_a_file():
    cfg = load_config(EXAMPLE_CONFIG)
    with pytest.raises(TuningRefused, match=r"control.gains = .*Binding condition"):
        RigConfig(pumps=cfg.pumps, syringe=cfg.syringe,
                  control=ControlConfig(GAIN_PRESETS["experiment"].replace(alpha=25.0)),
                  position=cfg.position)
    # another model: a heavier payload lowers R/M below alpha = 10
    with pytest.raises(TuningRefused, match=r"alpha < R/M"):
        load_config(EXAMPLE_CONFIG, phys=PhysicalParams(m=0.6))

