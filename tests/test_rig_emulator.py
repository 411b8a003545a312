"""The rig emulator end to end: real ptys, pyserial, the legacy protocol, and the physics
moving the pressures and the payload for physical reasons."""

import threading
import time

import pytest

from bellowpair.firmware_host.physics import RigPhysics
from bellowpair.firmware_host.protocol import LegacyAsciiProtocol
from bellowpair.firmware_host.rig_emulator import RigEmulator
from bellowpair.firmware_host.transport import discover
from bellowpair.model import PhysicalParams

MAX_STEPS = 16_000
PROTO = LegacyAsciiProtocol(max_steps=MAX_STEPS)
DISCOVERY = dict(reset_wait_s=0.05, resend_interval_s=0.1, handshake_timeout_s=2.0)


# With water's bulk modulus (2e9 Pa) one 2.5 um step into a blocked actuator adds ~18 bar,
# beyond the sensor's range.  These tests move one plunger at a time, so their rig is
# compliant: an effective bulk modulus of 2e7 Pa (tubing, bellows, air), ~0.18 bar a step.
COMPLIANT = PhysicalParams().replace(Gamma0=2e7)


@pytest.fixture
def rig():
    emu = RigEmulator(RigPhysics(phys=COMPLIANT), boot_s=0.02, stable_ms=150,
                      max_steps=MAX_STEPS).start()
    yield emu
    emu.stop()
    assert not emu.is_alive()
    assert not [t for t in threading.enumerate() if t.name in ("rig-physics",)]


@pytest.fixture
def pumps(rig):
    found = discover(list(rig.ports.values())[::-1], ["LHS", "RHS"], PROTO, **DISCOVERY)
    for pump in found.values():
        pump.wait_calibration(5.0)
    yield found
    for pump in found.values():
        pump.close(timeout_s=0.5, check=False)


def test_pumps_calibrate_against_the_emulated_rest_pressure(rig, pumps):
    assert set(pumps) == {"LHS", "RHS"}
    reply = pumps["LHS"].exchange(10)
    # At rest both sensors read the atmosphere (1013.25 mbar = 10132-10133 dmbar).
    assert abs(reply.pressure_dmbar - 10133) <= 1


def test_filling_actuator_1_raises_P1_and_pushes_the_payload_to_minus_x(rig, pumps):
    start = rig.snapshot()
    target = 10
    for _ in range(6):  # 6 exchanges ~ 0.29 s, 3 steps (7.5 um of plunger) each
        target += 3
        pumps["LHS"].exchange(target, timeout_s=1.0)
        pumps["RHS"].exchange(10, timeout_s=1.0)
    time.sleep(0.2)
    end = rig.snapshot()
    assert end["fault"] is None
    assert end["P1"] > start["P1"] + 100.0        # Pa: actuator 1 was filled
    assert end["x"] < start["x"] - 1e-6           # m: its contraction pulls towards -x
    reply = pumps["LHS"].exchange(target, timeout_s=1.0)
    # The firmware reports the physics' pressure in its frames (absolute, 0.1 mbar).
    assert reply.pressure_dmbar > 10133 + 1
    assert reply.steps == target


def test_position_channel_reports_the_physics(rig):
    t, x = rig.position_m()
    assert t > 0 and x == rig.snapshot()["x"]


def test_water_makes_a_blocked_step_an_over_pressure():
    """The same single-sided fill with water: the pressure leaves the sensor's range, and the
    host's parser refuses the frame rather than using it."""
    from bellowpair.firmware_host.errors import FrameError, PumpError

    with RigEmulator(RigPhysics(pressure_max_pa=1e7), boot_s=0.02, stable_ms=150,
                     max_steps=MAX_STEPS) as rig:
        found = discover(list(rig.ports.values()), ["LHS", "RHS"], PROTO, **DISCOVERY)
        try:
            for pump in found.values():
                pump.wait_calibration(5.0)
            with pytest.raises((FrameError, PumpError), match="implausible pressure|outside"):
                for _ in range(10):
                    found["LHS"].exchange(200, timeout_s=1.0)
                    found["RHS"].exchange(10, timeout_s=1.0)
                    time.sleep(0.05)
        finally:
            for pump in found.values():
                pump.close(timeout_s=0.5, check=False)


def test_the_coupling_refuses_what_it_cannot_couple():
    from bellowpair.firmware_host.legacy_emulator import LegacyFirmware
    from bellowpair.firmware_host.rig_emulator import PlungerCoupling
    from bellowpair.model import ParameterError

    physics = RigPhysics(phys=COMPLIANT)
    pumps = {1: LegacyFirmware("LHS"), 2: LegacyFirmware("RHS")}
    with pytest.raises(TypeError, match=r"physics must be a RigPhysics"):
        PlungerCoupling("water", pumps, steps_per_m=400e3)
    with pytest.raises(ValueError, match=r"pumps must be given for actuators 1 and 2, got \[1\]"):
        PlungerCoupling(physics, {1: pumps[1]}, steps_per_m=400e3)
    with pytest.raises(ParameterError, match=r"noise_std_mbar = -0.1 is not allowed: "
                                             r"expected >= 0 mbar"):
        PlungerCoupling(physics, pumps, steps_per_m=400e3, noise_std_mbar=-0.1)
    coupling = PlungerCoupling(physics, pumps, steps_per_m=400e3)
    with pytest.raises(RuntimeError, match=r"update\(\) before start\(\)"):
        coupling.update(0.001)
    coupling.start(0.0)
    assert coupling.update(0.0) is None  # no time passed: nothing computed
    rest = RigPhysics(phys=COMPLIANT).pressure_abs_dmbar(1)  # the atmosphere, 1013.25 mbar
    assert abs(rest - 10132.5) == 0.5
    assert coupling.update(0.001) == {1: rest, 2: rest}  # nothing active: nothing moved
    assert physics.t_s == pytest.approx(0.001)


def test_the_rig_emulator_is_driven_by_the_shared_coupling(rig):
    """RigEmulator and the in-process rig share one coupling implementation."""
    from bellowpair.firmware_host.rig_emulator import PlungerCoupling

    assert isinstance(rig._coupling, PlungerCoupling)
    assert rig._coupling.pumps == rig.pumps and rig.fault is None
    time.sleep(0.05)
    assert rig.snapshot()["t_s"] > 0.01  # its thread advanced the physics in real time
