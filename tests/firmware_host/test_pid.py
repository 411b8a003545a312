"""The PID baseline (issue 13, item 4): its law (derivative on the measurement, anti-windup),
its plunger mapping for the pair and for three actuators, the relay tuning on the in-process
emulator, a closed-loop run with the tuned gains, and the refusals."""

import dataclasses
import json
import math

import pytest

from bellowpair.firmware_host.analysis.segments import error_statistics
from bellowpair.firmware_host.config import (EMULATED_CONFIG, EMULATED_THREE_CONFIG,
                                             load_config)
from bellowpair.firmware_host.controllers import ControlInput
from bellowpair.firmware_host.emulator.rigs import EmulatedRig
from bellowpair.firmware_host.pid import (PIDController, PIDGains, PIDTuning, PlungerMapping,
                                          rig_fingerprint)
from bellowpair.firmware_host.pid_tuning import (DEFAULT_RULE, RULES, RelayController,
                                                 RelayFailed, analyse_relay, gains_from_rule,
                                                 tune)
from bellowpair.firmware_host.runlog import read_log
from bellowpair.firmware_host.schedule import SetpointSchedule
from bellowpair.model.errors import ParameterError


@pytest.fixture(scope="module")
def pair():
    return load_config(EMULATED_CONFIG)


@pytest.fixture(scope="module")
def three():
    return load_config(EMULATED_THREE_CONFIG)


def _inp(config, t, dt, x, xdot, x_star, targets):
    n = config.n_actuators
    return ControlInput(t, dt, x, xdot, P_pa=(0.0,) * n, x_star_m=x_star,
                        plunger_m=tuple(targets), plunger_target_m=tuple(targets))


def _start(config):
    return (config.syringe.start_steps / config.steps_per_m,) * config.n_actuators


def _run(pid, config, x_of_k, x_star_of_k, n, *, xdot=0.0):
    """Drive ``pid`` by hand for ``n`` cycles, feeding its targets back; the outputs."""
    targets = _start(config)
    dt = config.sample_period_s
    pid.reset(_inp(config, 0.0, 0.0, x_of_k(0), xdot, x_star_of_k(0), targets))
    outs = []
    for k in range(n):
        inp = _inp(config, k * dt, 0.0 if k == 0 else dt, x_of_k(k), xdot, x_star_of_k(k),
                   targets)
        out = pid.step(inp)
        targets = out.plunger_target_m
        outs.append((out, pid.log_values(k * dt), pid.integral_m))
    return outs


# ---------------------------------------------------------------------------- the mapping


def test_the_pair_fills_actuator_2_and_empties_actuator_1_for_plus_x(pair):
    m = PlungerMapping(pair)
    start = _start(pair)
    m.start(0.0, start)
    assert m.signs() == (-1, 1) == m.signs(0.5e-3) == m.signs(-0.5e-3)
    up, down = m.targets(0.1e-3), m.targets(-0.1e-3)
    assert up[0] < start[0] < down[0] and down[1] < start[1] < up[1]
    # along the consistent path: each plunger by its actuator's volume change
    V0 = m._eval(0.0)[0]
    V = m._eval(0.1e-3)[0]
    for j in range(2):
        assert up[j] - start[j] == pytest.approx((V[j] - V0[j]) / pair.syringe_area_m2,
                                                 rel=1e-12)
    assert m.u_min_m < 0 < m.u_max_m


def test_three_actuators_move_with_the_signs_of_their_areas(three):
    m = PlungerMapping(three)
    assert three.actuator_names == ("AAA", "BBB", "CCC")
    start = _start(three)
    m.start(0.0, start)
    assert m.signs() == (1, 1, -1)  # AAA and BBB push +x, CCC pulls towards -x
    up = m.targets(0.2e-3)
    assert up[0] > start[0] and up[1] > start[1] and up[2] < start[2]
    # linear volumes: every plunger by A_j du / S, the bores' ratio
    moves = [p - s for p, s in zip(up, start)]
    assert moves[1] / moves[0] == pytest.approx((16 / 12) ** 2, rel=1e-9)
    assert moves[2] / moves[0] == pytest.approx(-(20 / 12) ** 2, rel=1e-9)


def test_the_pid_drives_three_plungers_with_the_signs_needed(three):
    pid = PIDController(three, PIDGains(0.5, 0.0, 0.0))
    outs = _run(pid, three, lambda k: 0.0, lambda k: 0.2e-3, 1)
    out = outs[0][0]
    start = _start(three)
    assert [math.copysign(1, p - s) for p, s in zip(out.plunger_target_m, start)] == [1, 1, -1]
    assert pid.n_actuators == 3 and out.n_actuators == 3


# ---------------------------------------------------------------------------- the law


def test_a_setpoint_step_gives_no_derivative_kick(pair):
    pid = PIDController(pair, PIDGains(0.5, 0.0, 0.02))
    outs = _run(pid, pair, lambda k: 0.0, lambda k: 0.0 if k < 5 else 0.5e-3, 8,
                xdot=1e-4)
    D = [values["pid_D_m"] for _, values, _ in outs]
    assert D == [pytest.approx(-0.02 * 1e-4)] * 8  # the same before and after the step
    u = [values["pid_u_m"] for _, values, _ in outs]
    assert u[5] - u[4] == pytest.approx(0.5 * 0.5e-3)  # the step moves P only


def test_the_derivative_acts_on_the_filtered_velocity(pair):
    pid = PIDController(pair, PIDGains(0.5, 0.0, 0.02))
    fast = _run(pid, pair, lambda k: 0.0, lambda k: 0.0, 1, xdot=2e-3)[0][1]
    assert fast["pid_D_m"] == pytest.approx(-0.02 * 2e-3)
    assert fast["pid_P_m"] == 0.0


def test_anti_windup_bounds_the_integral_at_saturation(pair):
    # A setpoint the plungers cannot reach (the payload blocked at 0): without anti-windup
    # the integral would reach k_i e t = 2 * 3 mm * 10 s = 60 mm.
    pid = PIDController(pair, PIDGains(0.2, 2.0, 0.0))
    n = int(10 / pair.sample_period_s)
    outs = _run(pid, pair, lambda k: 0.0, lambda k: 3e-3, n)
    m = pid.mapping
    integrals = [i for _, _, i in outs]
    assert 0 < max(integrals) <= m.u_max_m + 1e-15
    # it stops where P + I meets the plungers' end: conditional integration
    assert integrals[-1] == pytest.approx(m.u_max_m - 0.2 * 3e-3, rel=1e-9)
    assert all(v["pid_u_m"] <= m.u_max_m + 1e-15 for _, v, _ in outs)
    assert sum(v["pid_saturated"] for _, v, _ in outs) > 0.9 * n
    for out, _, _ in outs:
        assert all(m.p_min_m - 1e-15 <= p <= m.p_max_m + 1e-15
                   for p in out.plunger_target_m)
    # one plunger is at an end of its travel
    last = outs[-1][0].plunger_target_m
    assert min(abs(p - m.p_min_m) for p in last) < 1e-9 or \
        min(abs(p - m.p_max_m) for p in last) < 1e-9


def test_the_integral_does_not_wind_up_while_the_flow_limit_holds_the_command(pair):
    # A large step: the first cycles are rate-limited (the board's 62 steps a cycle); the
    # integral does not grow while the error pushes into that limit.
    pid = PIDController(pair, PIDGains(2.0, 10.0, 0.0))
    outs = _run(pid, pair, lambda k: 0.0, lambda k: 1.5e-3, 3)
    assert all(v["pid_saturated"] == 1 for _, v, _ in outs)
    assert all(i == 0.0 for _, _, i in outs)  # P alone is beyond the limit: no integration
    steps = [round(p * pair.steps_per_m) for p in outs[0][0].plunger_target_m]
    assert max(abs(s - pair.syringe.start_steps) for s in steps) <= 62


def test_the_integral_recovers_at_once_when_the_error_changes_sign(pair):
    pid = PIDController(pair, PIDGains(0.2, 2.0, 0.0))
    n = int(5 / pair.sample_period_s)
    outs = _run(pid, pair, lambda k: 0.0, lambda k: 3e-3 if k < n else -0.1e-3, n + 5)
    integrals = [i for _, _, i in outs]
    assert integrals[n - 1] > 0
    u = [v["pid_u_m"] for _, v, _ in outs]
    assert u[n] < u[n - 1]  # the command leaves the plungers' end in the same cycle
    # while the command falls at the flow limit the integral holds (conditional
    # integration, both ways), then it falls: no stored excess to unwind first
    assert integrals[n] <= integrals[n - 1]
    assert integrals[n + 4] < integrals[n - 1]


# ---------------------------------------------------------------------------- refusals


def test_bad_gains_and_options_are_refused(pair):
    for kwargs in ({"k_p_m_per_m": 0.0}, {"k_p_m_per_m": -1.0},
                   {"k_p_m_per_m": 1.0, "k_i_per_s": -1.0},
                   {"k_p_m_per_m": 1.0, "k_d_s": math.nan}):
        with pytest.raises(ParameterError):
            PIDGains(**kwargs)
    with pytest.raises(ParameterError, match="PIDGains"):
        PIDController(pair, {"k_p_m_per_m": 1.0})
    for kwargs in ({"amplitude_m": 0.0}, {"amplitude_m": 0.1},
                   {"hysteresis_m": 0.3e-3}, {"centre_s": 0.0}, {"relay_s": -1.0},
                   {"centre_m": 1.0}, {"centre_gain_per_s": 0.0}):
        with pytest.raises(ParameterError):
            RelayController(pair, **kwargs)
    with pytest.raises(ParameterError, match="rule"):
        gains_from_rule(1.0, 0.1, "by-hand")
    with pytest.raises(ParameterError):
        gains_from_rule(-1.0, 0.1)


def test_the_rules_are_the_published_ones():
    zn = gains_from_rule(2.0, 0.4, "ziegler-nichols")
    assert (zn.k_p_m_per_m, zn.k_i_per_s, zn.k_d_s) == pytest.approx((1.2, 1.2 / 0.2,
                                                                      1.2 * 0.05))
    tl = gains_from_rule(2.2, 1.0, "tyreus-luyben")
    assert (tl.k_p_m_per_m, tl.k_i_per_s, tl.k_d_s) == pytest.approx((1.0, 1 / 2.2, 1 / 6.3))
    assert DEFAULT_RULE in RULES


def test_tune_refuses_bad_input_before_anything_moves(pair, tmp_path):
    def rig(config):  # a factory that must never be entered
        raise AssertionError("the rig was used")
    for kwargs, match in (({"rule": "by-hand"}, "rule"),
                          ({"amplitude_m": -1.0}, "amplitude"),
                          ({"discard_periods": -1}, "discard_periods")):
        with pytest.raises(ParameterError, match=match):
            tune(pair, rig, tmp_path / "pid.json", **kwargs)
    with pytest.raises(ParameterError, match=".json"):
        tune(pair, rig, tmp_path / "pid.txt")
    (tmp_path / "old.json").write_text("{}")
    with pytest.raises(FileExistsError):
        tune(pair, rig, tmp_path / "old.json")


def test_analyse_relay_refuses_a_log_that_is_not_a_relay_run(pair, tmp_path):
    with EmulatedRig(load_g=0.0)(pair) as rig:
        rig.run(tmp_path / "es.csv", schedule=SetpointSchedule.constant(0.0), duration_s=1.0)
    with pytest.raises(ParameterError, match="RelayController"):
        analyse_relay(tmp_path / "es.csv")


# ---------------------------------------------------------------------------- on the emulator


@pytest.fixture(scope="module")
def tuned(pair, tmp_path_factory):
    out = tmp_path_factory.mktemp("pid") / "pid.json"
    return tune(pair, EmulatedRig(load_g=0.0, seed=0), out, centre_s=3.0, relay_s=5.0)


@pytest.mark.slow
def test_a_relay_experiment_on_the_emulator_finds_the_ultimate_gain_and_period(tuned, pair):
    m = tuned.measurement
    assert math.isfinite(m.K_u_m_per_m) and 0.5 < m.K_u_m_per_m < 3.0
    # the emulated payload follows a plunger move within a cycle: the relay oscillates at
    # the loop's Nyquist frequency, two cycles a period
    assert m.T_u_s == pytest.approx(2 * pair.sample_period_s, rel=0.05)
    assert 0.4 < m.duty < 0.6 and len(m.periods_s) >= 10
    assert m.hysteresis_ratio < 0.5
    g = tuned.tuning.gains
    assert g == gains_from_rule(m.K_u_m_per_m, m.T_u_s, DEFAULT_RULE)
    data = json.loads(tuned.path.read_text())
    assert data["relay"]["K_u_m_per_m"] == m.K_u_m_per_m
    assert data["method"]["rule"] == DEFAULT_RULE
    prov = data["provenance"]
    assert prov["rig_sha256"] == rig_fingerprint(pair)["sha256"]
    assert prov["model"]["sha256"] == pair.model.sha256
    assert data["relay"]["log_sha256"] and prov["config_file_sha256"]
    assert analyse_relay(tuned.log_path) == m  # the figures come from the log


@pytest.mark.slow
def test_the_tuned_pid_holds_half_a_millimetre_under_50_g(tuned, pair, tmp_path):
    pid = PIDController.load(tuned.path, pair)
    assert pid.gains == tuned.tuning.gains
    log = tmp_path / "pid_50g.csv"
    with EmulatedRig(load_g=50.0, seed=0)(pair) as rig:
        result = rig.run(log, controller=pid, schedule=SetpointSchedule.constant(0.5e-3),
                         duration_s=20.0)
    assert result.status == "completed"
    data = read_log(log)
    assert data.metadata["controller"] == "pid"
    assert data.metadata["controller_details"]["gains"] == pid.gains.as_dict()
    for column in ("pid_P_m", "pid_I_m", "pid_D_m", "pid_u_m", "pid_saturated"):
        assert column in data
    stats = error_statistics(data)
    assert stats.settled  # within +-0.05 mm to the end
    late = error_statistics(data, after_s=10.0)
    assert late.max_abs_error_m < 0.06e-3
    assert abs(late.mean_error_m) < 0.01e-3
    assert late.std_error_m < 0.025e-3
    # the integral holds the load: the command exceeds the position by the fluid's give
    ctl = data.control_only()
    assert float(ctl["pid_I_m"][-1]) > 0.5e-3


@pytest.mark.slow
def test_a_tuning_is_refused_on_another_rig_and_a_damaged_file_is_refused(tuned, three,
                                                                         tmp_path):
    with pytest.raises(ParameterError, match="model"):
        PIDController.load(tuned.path, three)
    other = load_config(EMULATED_CONFIG, {"filters.velocity_cutoff_hz": 3.0})
    with pytest.raises(ParameterError, match="velocity_cutoff_hz"):
        PIDController.load(tuned.path, other)
    good = json.loads(tuned.path.read_text())
    cases = {
        "format": dict(good, format="something"),
        "units": dict(good, units={"k_p": "1"}),
        "gains": dict(good, gains=dict(good["gains"], k_i_per_s=-1.0)),
        "unknown": dict(good, extra=1),
        "provenance": {k: v for k, v in good.items() if k != "provenance"},
    }
    for name, data in cases.items():
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(data))
        with pytest.raises(ParameterError):
            PIDTuning.load(path)
    bad = tmp_path / "nan.json"
    bad.write_text(tuned.path.read_text().replace(
        str(good["gains"]["k_d_s"]), "NaN", 1))
    with pytest.raises(ParameterError):
        PIDTuning.load(bad)
    with pytest.raises(ParameterError, match="readable"):
        PIDTuning.load(tmp_path / "missing.json")
    # a saved tuning loads back equal
    t = PIDTuning.load(tuned.path)
    copy = tmp_path / "copy.json"
    t.save(copy)
    assert PIDTuning.load(copy) == t
    assert dataclasses.asdict(t)["gains"] == good["gains"]


@pytest.mark.slow
def test_a_relay_without_a_limit_cycle_gives_no_tuning(pair, tmp_path):
    # A hysteresis nearly as wide as the relay's swing: the relay's amplitude is that of
    # the hysteresis, no describing-function estimate.
    with pytest.raises(RelayFailed, match="hysteresis"):
        tune(pair, EmulatedRig(load_g=0.0), tmp_path / "none.json", amplitude_m=0.05e-3,
             hysteresis_m=0.045e-3, centre_s=2.0, relay_s=2.0)
