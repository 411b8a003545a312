"""The rig emulator end to end: real ptys, pyserial, the legacy protocol, and the physics
moving the pressures and the payload for physical reasons."""

import re
import threading
import time

import pytest
import serial

from bellowpair.firmware_host.emulator.firmware import SENSOR_MAX_DMBAR
from bellowpair.firmware_host.emulator.physics import RigPhysics
from bellowpair.firmware_host.protocol import BAUDRATE, LegacyAsciiProtocol, wrap_pressure_field
from bellowpair.firmware_host.emulator.pty_rig import RigEmulator
from bellowpair.firmware_host.discovery import discover
from bellowpair.model import PhysicalParams
from serial_helpers import read_until

MAX_STEPS = 16_000
PROTO = LegacyAsciiProtocol(max_steps=MAX_STEPS)
DISCOVERY = dict(reset_wait_s=0.05, resend_interval_s=0.1, handshake_timeout_s=2.0)


# With water's bulk modulus (2e9 Pa) one 2.5 um step into a blocked actuator adds ~18 bar,
# beyond the sensor's range.  These tests move one plunger at a time, so their rig is
# compliant: an effective bulk modulus of 2e7 Pa (tubing, bellows, air), ~0.18 bar a step.
COMPLIANT = PhysicalParams().replace(Gamma0=2e7)
# The newer firmware's calibration moves the plunger until 830 < P < 840 mbar; a step here is
# far more than that band, so the rigs start in it (835 mbar) and calibrate in place.
IN_BAND_PA = 835e2 - 1.01325e5
IN_BAND = [0.0, 0.0, IN_BAND_PA, IN_BAND_PA]
REST = 8350  # the sensors' reading there [0.1 mbar]


@pytest.fixture
def rig():
    emu = RigEmulator(RigPhysics(phys=COMPLIANT, state=list(IN_BAND)), boot_s=0.02,
                      stable_ms=150, max_steps=MAX_STEPS).start()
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
    # At rest in the band both sensors read 835 mbar.
    assert abs(reply.pressure_dmbar - REST) <= 1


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
    assert reply.pressure_abs_pa > (REST + 1) * 10  # (the 16-bit field may have wrapped)
    assert reply.steps == target


def test_position_channel_reports_the_physics(rig):
    t, x = rig.position_m()
    assert t > 0 and x == rig.snapshot()["x"]




def test_water_saturates_the_sensor_and_the_16_bit_field_aliases_it():
    """The same single-sided fill with water: the pressure leaves the sensor's 14 bar range
    (the physics stops at 100 bar), and the frames carry the saturated reading's 16-bit wrap,
    8928: a plausible-looking 892.8 mbar (raw pyserial: what the wire says)."""
    with RigEmulator(RigPhysics(pressure_max_pa=1e7, state=list(IN_BAND)), boot_s=0.02,
                     stable_ms=150, discard_s=0.2, max_steps=MAX_STEPS) as rig:
        ports = {k: serial.Serial(p, BAUDRATE, timeout=0.05) for k, p in rig.ports.items()}
        try:
            time.sleep(0.1)
            for key, port in ports.items():
                port.write(key.encode() + b"\n")
            for key, port in ports.items():
                read_until(port, rb"000000%s,8350," % key.encode())
            ports["LHS"].write(b"S0012\n")
            read_until(ports["LHS"], rb"000000,8350,\d+E")
            time.sleep(0.3)
            ports["LHS"].write(b"S0012\n")
            reply = read_until(ports["LHS"], rb"000012,-?\d+,\d+E")
        finally:
            for port in ports.values():
                port.close()
        snap = rig.snapshot()
    assert snap["P1"] + 1.01325e5 > 14e5 and "P1 = " in snap["fault"]
    field = int(re.search(rb"000012,(-?\d+),", reply).group(1))
    assert field == wrap_pressure_field(SENSOR_MAX_DMBAR) == 8928


def test_the_coupling_refuses_what_it_cannot_couple():
    from bellowpair.firmware_host.emulator.firmware import LegacyFirmware
    from bellowpair.firmware_host.emulator.pty_rig import PlungerCoupling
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
    from bellowpair.firmware_host.emulator.pty_rig import PlungerCoupling

    assert isinstance(rig._coupling, PlungerCoupling)
    assert rig._coupling.pumps == rig.pumps and rig.fault is None
    time.sleep(0.05)
    assert rig.snapshot()["t_s"] > 0.01  # its thread advanced the physics in real time


def test_three_emulated_pumps_on_ptys_are_found_each_by_its_actuators_name():
    """The pty emulator of a model of three actuators: one firmware per actuator, each
    answering its actuator's name; discovery (given the ports in another order) finds all
    three by name, and each one's pressure is its actuator's."""
    from bellowpair.firmware_host.config import EMULATED_THREE_CONFIG, load_config
    from bellowpair.firmware_host.emulator.plant import make_rig_emulator
    from bellowpair.firmware_host.transport import stop_pumps

    config = load_config(EMULATED_THREE_CONFIG)
    emu = make_rig_emulator(config, boot_s=0.02, stable_ms=150).start()
    try:
        assert list(emu.ports) == ["AAA", "BBB", "CCC"] == list(config.actuator_names)
        assert len(set(emu.ports.values())) == 3
        found = discover(list(emu.ports.values())[::-1], config.actuator_names,
                         LegacyAsciiProtocol(config.syringe.max_steps), **DISCOVERY)
        try:
            assert {k: t.port for k, t in found.items()} == emu.ports
            done = {k: t.wait_calibration(5.0) for k, t in found.items()}
            assert {d.key for d in done.values()} == {"AAA", "BBB", "CCC"}
            # Fill actuator 3 (CCC, the -x piston) alone: its pressure rises, the payload
            # goes to -x, and that compresses AAA and BBB (their volumes shrink with x).
            before = {k: t.exchange(10).pressure_dmbar for k, t in found.items()}
            for _ in range(30):
                replies = {k: t.exchange(10 if k != "CCC" else 150) for k, t in found.items()}
            assert replies["CCC"].pressure_dmbar > before["CCC"] + 50
            assert emu.snapshot()["x"] < 0
            assert replies["AAA"].pressure_dmbar > before["AAA"]
            assert replies["BBB"].pressure_dmbar > before["BBB"]
        finally:
            stop_pumps(found.values())
            for t in found.values():
                t.close(check=False)
    finally:
        emu.stop()
