"""Issue 13 item 3 on the emulated rig: the paper's law made fast by tuning it on the sampled
loop (:func:`bellowpair.verify.sampled.stiffen`: the stiffest ``k_p`` whose loop stays stable
at twice it, with its ``k_U``), measured on the Fig. 5b protocol with mismatch and noise on:
settled within 0.05 mm in at most 2 s, a dip of at most 0.5 mm when the load is hung, at most
0.05 mm of error after settling, for 50, 75 and 100 g."""

import pytest

from bellowpair.firmware_host.analysis.segments import error_statistics
from bellowpair.firmware_host.config import EMULATED_CONFIG, load_config
from bellowpair.firmware_host.emulator.physics import G_M_PER_S2
from bellowpair.firmware_host.emulator.rigs import EmulatedRig
from bellowpair.firmware_host.runlog import read_log
from bellowpair.firmware_host.schedule import SetpointSchedule
from bellowpair.verify.sampled import SampledRig, stiffen

X_STAR_M = 0.5e-3
AFTER_S = 15.0


@pytest.fixture(scope="module")
def stiffened():
    config = load_config(EMULATED_CONFIG)
    # Chosen for the heaviest load of the protocol; the margin covers the lighter ones.
    s = stiffen(config.phys, config.control.gains, SampledRig.from_config(config),
                x_star_m=X_STAR_M, load_n=0.1 * G_M_PER_S2)
    return load_config(EMULATED_CONFIG, {"control.gains.k_p": s.gains.k_p,
                                         "control.k_U": s.choice.k_U}), s


@pytest.mark.slow
@pytest.mark.parametrize("load_g", [50.0, 75.0, 100.0])
def test_the_stiffened_law_meets_the_hybrid_s_goals(tmp_path, stiffened, load_g):
    config, s = stiffened
    path = tmp_path / f"fast_{load_g:g}g.csv"
    with EmulatedRig(load_g=load_g, seed=0)(config) as rig:
        result = rig.run(path, schedule=SetpointSchedule.parse(repr(X_STAR_M)),
                         duration_s=30.0, overwrite=True)
    assert result.status == "completed", result.message
    data = read_log(path)
    band = error_statistics(data)
    window = error_statistics(data, after_s=AFTER_S)
    control = data.control_only()
    dip_m = control["x"][0] - control["x"][control["t"] < 5.0].min()
    assert band.settled and band.settling_time_s <= 2.0, band.settling_time_s
    assert dip_m <= 0.5e-3, dip_m
    assert window.max_abs_error_m <= 0.05e-3, window.max_abs_error_m
    # The paper's own tuning on the same run is far slower (the comparison of the issue).
    assert s.gains.k_p > 16 * 4.0
