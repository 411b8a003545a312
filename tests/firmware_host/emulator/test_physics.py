"""firmware_host.emulator.physics: the emulator's plant resolves the hydraulic mode, does
not change when its step is halved, and moves for physical reasons (flows, loads,
sensors)."""

import math

import numpy as np
import pytest

from bellowpair.firmware_host.emulator.physics import Load, RigPhysics, hydraulic_frequency
from bellowpair.model import EnvelopeError, ParameterError, PhysicalParams


def free_oscillation(dt_s, duration_s=0.02, kick=1e-6):
    rig = RigPhysics(dt_s=dt_s, state=[0.0, kick, 0.0, 0.0])
    xs, chunk = [], 2e-5
    for _ in range(int(round(duration_s / chunk))):
        rig.advance(chunk, 0.0, 0.0)
        xs.append(rig.state[0])
    return rig, np.array(xs), chunk


def test_hydraulic_mode_is_where_the_physics_puts_it():
    omega = hydraulic_frequency(PhysicalParams())
    assert 1.0e4 < omega < 2.5e4  # the "about 1e4 rad/s"
    _rig, xs, chunk = free_oscillation(2.5e-6)
    # Zero crossings of x (from a momentum kick at rest): half a period apart.
    signs = np.signbit(xs[1:]) != np.signbit(xs[:-1])
    crossings = np.flatnonzero(signs)
    periods = 2 * np.diff(crossings) * chunk
    measured = 2 * math.pi / np.mean(periods)
    assert measured == pytest.approx(omega, rel=0.02)


def test_result_does_not_change_when_the_step_is_halved():
    a, xa, _ = free_oscillation(5e-6)
    b, xb, _ = free_oscillation(2.5e-6)
    scale = np.max(np.abs(xb))
    assert np.max(np.abs(xa - xb)) < 1e-3 * scale
    for i in (2, 3):  # the pressures too
        assert a.state[i] == pytest.approx(b.state[i], rel=1e-3, abs=1e-3)


def test_plunger_flow_compresses_the_fluid_at_the_bulk_modulus():
    """Eq. (6) integrated by hand: with ``P_j dot = Gamma0 (U_j - A_j xdot)/V_j`` and
    ``A_j = dV_j/dx``, ``P_j = Gamma0 (U_j t - (V_j(x) - V_j(0)))/V_j(0)`` to first order in
    ``dV_j/V_j`` (~1e-6 here): what the syringe pushed in less what the bellows gave way,
    over the column's volume, at the bulk modulus."""
    from bellowpair.compiled import Geometry

    rig = RigPhysics()
    v, t = 1e-5, 1e-3  # 10 um/s into actuator 1 for 1 ms, actuator 2 still
    rig.advance(t, v, 0.0)
    x, _p, P1, P2 = rig.state
    geometry = Geometry(rig.phys)
    _M, V1_0, V2_0, _A1, _A2 = geometry.eval(0.0)
    _M, V1, V2, _A1, _A2 = geometry.eval(x)
    G, injected = rig.phys.Gamma0, rig.syringe_area_m2 * v * t
    assert P1 == pytest.approx(G * (injected - (V1 - V1_0)) / V1_0, rel=1e-4)
    assert P2 == pytest.approx(G * -(V2 - V2_0) / V2_0, rel=1e-4)
    # The payload gave way by about half the injected volume: P1 is near half of what a
    # blocked actuator would reach (a factor of 2 either way is outside the tolerances).
    blocked = G * injected / V1_0
    assert 0.45 * blocked < P1 < 0.55 * blocked and P2 > 0


def test_hanging_mass_pulls_in_minus_x():
    rig = RigPhysics(load=Load.hanging_mass(0.05))
    rig.advance(0.005, 0.0, 0.0)
    assert rig.state[1] < 0  # momentum towards -x
    assert Load.hanging_mass(0.1).F_0 == pytest.approx(0.980665)


def test_leaving_the_envelope_is_an_error_and_the_state_is_kept():
    rig = RigPhysics()
    before = list(rig.state)
    # Filling actuator 1 hard pushes the payload into actuator 2: either pressure may go first.
    with pytest.raises(EnvelopeError, match=r"^P[12] = .* Pa is outside the validity "
                                            r"envelope: allowed \[-100000.0, 1300000.0\] Pa"):
        rig.advance(0.01, 1e-2, 0.0)  # a plunger driven hard into a blocked actuator
    assert rig.state == before


def test_sensor_edges():
    rng = np.random.default_rng(1)
    rig = RigPhysics(state=[0.0, 0.0, 1234.56, -100.0])
    assert rig.pressure_abs_dmbar(1) == round((1234.56 + 1.01325e5) / 10)
    noisy = [rig.pressure_abs_dmbar(2, rng, noise_std_mbar=0.5) for _ in range(2000)]
    assert np.std(noisy) == pytest.approx(5.0, rel=0.1)  # 0.5 mbar = 5 dmbar
    with pytest.raises(ValueError, match="actuator j = 3"):
        rig.pressure_abs_dmbar(3)


def test_a_step_too_coarse_for_the_hydraulic_mode_is_refused():
    with pytest.raises(ParameterError, match=r"RigPhysics.dt_s = 0.0001 .*omega_h dt <= 0.2 with omega_h = 1.5"):
        RigPhysics(dt_s=1e-4)
