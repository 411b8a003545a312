"""firmware_host.excitation: the identification experiment as a host-loop controller.  Its
options refused before anything moves; its pilot (fed hand-made measurements) scaling the
pushes to the measured stiffness, or refusing a rig whose pressures do not respond; a
pressure beyond the bound stopping it; and two runs on the in-process emulated rig
(simulated time): one with a tiny bound that completes with small pushes, one whose pushes
ignore the pilot and are stopped at the bound with the pumps' stops confirmed.  Also
``parse_mismatch``, the emulated truth's ``--mismatch``."""

import math

import numpy as np
import pytest

from bellowpair.cli import main
from bellowpair.firmware_host.config import (EMULATED_CONFIG, EMULATED_PER_ACTUATOR_CONFIG,
                                            load_config)
from bellowpair.firmware_host.controllers import ControlInput, ControlOutput
from bellowpair.firmware_host.emulator.rigs import EmulatedRig
from bellowpair.firmware_host.excitation import (DEFAULT_PRESSURE_BOUND_PA, SEGMENTS,
                                                 ExcitationController, check_excitation)
from bellowpair.firmware_host.runlog import read_log
from bellowpair.identify.pipeline import parse_mismatch, run_excitation, truth_parameters
from bellowpair.model.errors import ParameterError

DESIGN = dict(pressure_bound_pa=DEFAULT_PRESSURE_BOUND_PA, dynamic_s=16.0, hold_s=1.5,
              position_m=0.002)


@pytest.fixture(scope="module")
def config():
    return load_config(EMULATED_CONFIG)


def _one_line(exc_info, *names):
    text = str(exc_info.value)
    assert "\n" not in text, text
    for name in names:
        assert name in text, (name, text)
    return text


# ------------------------------------------------------------------- options, refused first

# rig_emulated.toml: safety.pressure_limit_abs_mbar = 3000, atmosphere 1013.25 mbar: the
# bound may be at most (300000 - 101325) / 1.2 = 165562.5 Pa; the half stroke is 3.75 mm.
LIMIT_PA = (300000.0 - 101325.0) / 1.2


@pytest.mark.parametrize("option, value, names", [
    ("pressure_bound_pa", 0.0, ("excite pressure_bound_pa", "> 0 Pa")),
    ("pressure_bound_pa", -1e3, ("excite pressure_bound_pa", "> 0 Pa")),
    ("pressure_bound_pa", math.nan, ("excite pressure_bound_pa",)),
    ("pressure_bound_pa", LIMIT_PA * 1.001, ("excite pressure_bound_pa",
                                             "safety.pressure_limit_abs_mbar = 3000 mbar")),
    ("dynamic_s", 1.99, ("excite dynamic_s", "in [2, 600] s")),
    ("dynamic_s", 600.5, ("excite dynamic_s", "in [2, 600] s")),
    ("hold_s", 0.49, ("excite hold_s", "in [0.5, 60] s")),
    ("hold_s", 61.0, ("excite hold_s", "in [0.5, 60] s")),
    ("position_m", 0.0031, ("excite position_m", "80 % of the half stroke")),
    ("position_m", 0.0, ("excite position_m", "80 % of the half stroke")),
    ("position_m", -0.001, ("excite position_m",)),
])
def test_check_excitation_and_the_controller_refuse_a_bad_option(config, option, value,
                                                                 names):
    design = dict(DESIGN, **{option: value})
    with pytest.raises(ParameterError) as info:
        check_excitation(config, **design)
    _one_line(info, *names)
    with pytest.raises(ParameterError) as info:
        ExcitationController(config, **design)
    _one_line(info, *names)


@pytest.mark.parametrize("seed", [-1, 1.5, True])
def test_the_controller_refuses_a_bad_seed(config, seed):
    with pytest.raises(ParameterError) as info:
        ExcitationController(config, seed=seed)
    _one_line(info, "excite seed")


def test_the_limits_themselves_are_allowed(config):
    for design in (dict(DESIGN, pressure_bound_pa=LIMIT_PA * 0.999),
                   dict(DESIGN, dynamic_s=2.0, hold_s=0.5),
                   dict(DESIGN, dynamic_s=600.0, hold_s=60.0),
                   dict(DESIGN, position_m=0.003)):
        check_excitation(config, **design)
        ExcitationController(config, **design)
    ExcitationController(config, seed=0)


def test_a_bound_beyond_the_models_envelope_is_refused():
    # pressure_ratio * Gamma0 = 0.1 * 1e6 = 1e5 Pa, below the safety limit's bound.
    narrow = load_config(EMULATED_CONFIG, {"model.pressure_ratio": 0.1})
    check_excitation(narrow, **dict(DESIGN, pressure_bound_pa=0.99e5))
    with pytest.raises(ParameterError) as info:
        check_excitation(narrow, **dict(DESIGN, pressure_bound_pa=1.01e5))
    _one_line(info, "excite pressure_bound_pa", "model.pressure_ratio * Gamma0")


def test_run_excitation_refuses_before_the_rig_is_opened(config, tmp_path):
    opened = []

    def rig(cfg):
        opened.append(cfg)
        raise AssertionError("the rig was opened")

    log = tmp_path / "excite.csv"
    with pytest.raises(ParameterError, match="excite hold_s"):
        run_excitation(config, rig, log, hold_s=0.1)
    assert opened == [] and not log.exists()


@pytest.mark.parametrize("args, name", [
    (["--pressure-bound-kpa", "500"], "excite pressure_bound_pa"),
    (["--pressure-bound-kpa", "0"], "--pressure-bound-kpa"),
    (["--dynamic-s", "1"], "excite dynamic_s"),
    (["--hold-s", "61"], "excite hold_s"),
    (["--position-mm", "3.5"], "excite position_m"),
    (["--seed", "-1"], "excite seed"),
])
def test_excite_refuses_a_bad_option_in_one_line_before_anything_moves(tmp_path, capsys,
                                                                       args, name):
    log = tmp_path / "excite.csv"
    capsys.readouterr()
    assert main(["excite", "--out", str(log), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("bellowpair excite: ") and name in err[0], err
    assert not log.exists() and not log.with_suffix(".json").exists()


# ------------------------------------------------------------ the plan and the pilot, by hand

def _drive(ctl, plant, cycles):
    """Run ``ctl`` for ``cycles`` cycles on hand-made measurements: ``plant(cycle, offsets)``
    gives the pressures for the plungers' offsets [steps from the start] commanded last
    cycle.  Returns the offsets commanded, one tuple per cycle."""
    period, spm, start = ctl.period_s, ctl.steps_per_m, ctl.start_steps
    targets = (start / spm,) * ctl.n_actuators
    commanded = []
    for k in range(cycles):
        offsets = tuple(round(t * spm) - start for t in targets)
        inp = ControlInput(k * period, 0.0 if k == 0 else period, 0.0, 0.0,
                           P_pa=tuple(plant(k, offsets)), x_star_m=0.0,
                           plunger_m=targets, plunger_target_m=targets)
        if k == 0:
            ctl.reset(inp)
        out = ctl.step(inp)
        assert isinstance(out, ControlOutput) and out.plunger_target_m is not None
        targets = out.plunger_target_m
        commanded.append(tuple(round(t * spm) - start for t in targets))
    return commanded


def _stiff(k_pa_per_step, rest=(150.0, -80.0)):
    """A rig whose every pressure rises ``k`` a step of its plunger."""
    return lambda cycle, offsets: [p + k_pa_per_step * o for p, o in zip(rest, offsets)]


def _pilot_cycles(ctl):
    p = ctl.plan
    return p.rest_cycles + 2 * (p.ramp_cycles + p.hold_cycles)


def test_the_plans_cycles_are_the_controllers_duration(config):
    for design in (DESIGN, dict(DESIGN, dynamic_s=4.0, hold_s=0.5), dict(DESIGN, seed=7)):
        ctl = ExcitationController(config, **design)
        # One period more than the plan: its last row runs whatever the loop's grid does.
        assert ctl.plan.n_cycles + 1 == round(ctl.duration_s / ctl.period_s)
        assert ctl.duration_s == pytest.approx((ctl.plan.n_cycles + 1)
                                               * config.sample_period_s)
        assert ctl.plan.dynamic_cycles == round(design["dynamic_s"] / ctl.period_s)
        # The schedule built after the pilot has exactly the plan's cycles.
        _drive(ctl, _stiff(80.0), _pilot_cycles(ctl) + 1)
        assert len(ctl._schedule) == ctl.plan.n_cycles
        assert [seg for seg, _ in ctl._schedule] == sorted(seg for seg, _ in ctl._schedule)
        assert {seg for seg, _ in ctl._schedule} == set(range(len(SEGMENTS)))
        assert ctl._schedule[-1] == (4, (0, 0))  # back at the start


@pytest.mark.parametrize("k, bound", [(80.0, 5000.0), (160.0, 5000.0), (80.0, 2500.0)])
def test_the_pilot_scales_the_pushes_to_the_bound(config, k, bound):
    ctl = ExcitationController(config, **dict(DESIGN, pressure_bound_pa=bound))
    commanded = _drive(ctl, _stiff(k), _pilot_cycles(ctl) + 1)
    # The pilot: pilot_steps on every plunger, held, and back, before anything else.
    assert max(max(o) for o in commanded[:_pilot_cycles(ctl)]) == ctl.plan.pilot_steps
    assert ctl.stiffness_pa_per_step == pytest.approx((k, k))
    # 60 % of the bound: a stiffer rig, or a smaller bound, gets smaller pushes.
    assert ctl.push_steps == int(0.6 * bound / k)
    assert ctl.push_steps * k <= 0.6 * bound
    assert 4 <= ctl.dynamic_steps <= ctl.plan.max_dynamic_steps
    assert 0 < ctl.position_used_m <= ctl.plan.position_m


@pytest.mark.parametrize("plant", [
    lambda cycle, offsets: [150.0, -80.0],  # nothing responds
    lambda cycle, offsets: [150.0 + 0.5 * offsets[0], -80.0],  # 4 Pa: below the noise
    lambda cycle, offsets: [math.nan, -80.0],
], ids=["constant", "below-noise", "nan"])
def test_a_pilot_whose_pressures_do_not_respond_is_refused(config, plant):
    ctl = ExcitationController(config)
    n = _pilot_cycles(ctl)
    commanded = _drive(ctl, plant, n)  # the pilot itself runs
    assert ctl._schedule is None and commanded[-1] == (0, 0)
    with pytest.raises(ParameterError) as info:
        _drive_on(ctl, plant, n)
    _one_line(info, "excitation pilot", "no pressure responds")
    assert ctl.push_steps is None  # nothing beyond the pilot was commanded


def _drive_on(ctl, plant, cycle):
    """One more cycle of :func:`_drive` (the controller's state carries on)."""
    targets = tuple(ctl._last)
    offsets = tuple(round(t * ctl.steps_per_m) - ctl.start_steps for t in targets)
    inp = ControlInput(cycle * ctl.period_s, ctl.period_s, 0.0, 0.0,
                       P_pa=tuple(plant(cycle, offsets)), x_star_m=0.0, plunger_m=targets,
                       plunger_target_m=targets)
    return ctl.step(inp)


@pytest.mark.parametrize("side, sign", [(1, 1.0), (2, -1.0)])
def test_a_pressure_beyond_the_bound_stops_the_run(config, side, sign):
    bound = 5000.0
    ctl = ExcitationController(config, **dict(DESIGN, pressure_bound_pa=bound))
    rest = (150.0, -80.0)
    at = ctl.plan.rest_cycles + 5  # in the pilot's ramp, after the rest's level is known

    def plant(cycle, offsets, excess=0.0):
        p = [r + 80.0 * o for r, o in zip(rest, offsets)]
        if cycle >= at:
            p[side - 1] = rest[side - 1] + sign * excess
        return p

    # Just inside the bound: it carries on.
    _drive(ctl, lambda c, o: plant(c, o, 0.99 * bound), at + 3)
    with pytest.raises(ParameterError) as info:
        _drive_on(ctl, lambda c, o: plant(c, o, 1.01 * bound), at + 3)
    text = _one_line(info, f"excitation P{side}", f"within +-{bound:g} Pa",
                     "pressure bound", "stopped")
    assert f"{sign * 1.01 * bound:.4g} Pa from its level at rest" in text


# -------------------------------------------------------------------------- on the rig

@pytest.fixture(scope="module")
def tiny(config, tmp_path_factory):
    """The in-process rig with a bound of 2 kPa: the pilot must scale everything down."""
    log = tmp_path_factory.mktemp("tiny") / "tiny.csv"
    return run_excitation(config, EmulatedRig(seed=3), log, pressure_bound_pa=2000.0,
                          dynamic_s=2.0)


def _confirmed(result):
    return (len(result.stopped) == 2 and all(v is not None for v in result.stopped.values())
            and result.unconfirmed == [])


@pytest.mark.slow
def test_a_tiny_bound_completes_with_the_pushes_scaled_down(tiny):
    run, ctl = tiny.result, tiny.controller
    data = read_log(tiny.log_path)
    # This rig (seed 3, ~85-90 Pa a step): the moves fit in the bound, the run completes.
    assert data.end_reason == "completed" and run.status == "completed", data.end_reason
    assert _confirmed(run) and data.metadata["loop"]["unconfirmed_stops"] == []
    worst = max(abs(k) for k in ctl.stiffness_pa_per_step)
    assert 30 < worst < 300
    assert ctl.push_steps == int(0.6 * 2000.0 / worst) < ctl.plan.max_push_steps
    assert ctl.push_steps * worst <= 0.6 * 2000.0
    # Every pressure stayed within the bound of its level at rest.
    control = np.asarray(data["phase"]) == "control"
    seg = data["segment"][control]
    for j in (1, 2):
        P = data[f"P{j}"][control]
        rest = np.mean(P[seg == 0][-10:])
        assert np.max(np.abs(P - rest)) <= 2000.0
        assert np.ptp(data[f"steps{j}"][control]) > ctl.push_steps  # it did move
    assert data.metadata["excitation"]["pressure_bound_pa"] == 2000.0


@pytest.mark.slow
def test_the_plan_runs_to_its_end_whatever_the_overruns(tiny):
    """The schedule follows the loop's time: an overrun skips a grid point (a row of the
    plan), never the plan's end -- the run ends in the last rest, every plunger back at
    its start."""
    data = read_log(tiny.log_path)
    control = np.asarray(data["phase"]) == "control"
    seg = np.asarray(data["segment"])[control].astype(int)
    assert seg[-1] == len(SEGMENTS) - 1 and np.all(np.diff(seg) >= 0)
    for j in (1, 2):
        assert data[f"steps{j}_target"][control][-1] == tiny.controller.start_steps
    assert tiny.result.control_cycles >= tiny.controller.plan.n_cycles - 20


class _IgnoresThePilot(ExcitationController):
    """Pushes as if the rig were 20 times softer than the pilot measured."""

    def _choose(self):
        super()._choose()
        push = min(self.plan.max_push_steps, 20 * self.push_steps)
        self.push_steps = push
        self.position_used_m = a = self._offset_for(push)
        self._schedule = self._pilot_part() + self._rest_part(push, self.dynamic_steps, a)


@pytest.mark.slow
def test_a_pressure_beyond_the_bound_on_the_rig_stops_the_pumps(config, tmp_path):
    ctl = _IgnoresThePilot(config, pressure_bound_pa=2000.0, dynamic_s=2.0)
    log = tmp_path / "over.csv"
    with EmulatedRig(seed=3)(config) as rig:
        result = rig.run(log, controller=ctl, metadata={"excitation": ctl.describe()})
    data = read_log(log)
    assert result.status == "fault" and result.fault.kind == "refused", result.message
    assert _confirmed(result) and result.exit_code == 1
    assert "excite's pressure bound" in data.end_reason and "stopped" in data.end_reason
    assert data.end_reason == result.message
    # It stopped in the position part (the oversize push), before the schedule's end.
    control = np.asarray(data["phase"]) == "control"
    seg = data["segment"][control]
    assert seg[-1] == SEGMENTS.index("position")
    assert result.control_cycles < ctl.plan.n_cycles
    assert data.metadata["loop"]["status"] == "fault"


# ----------------------------------------------------------------------------- --mismatch

@pytest.mark.parametrize("text, factors", [
    ("Gamma0=2,V0=0.7", {"Gamma0": 2.0, "V0": 0.7}),
    (" R = 1.5 , m=0.9", {"R": 1.5, "m": 0.9}),
    ("Gamma0=2e0", {"Gamma0": 2.0}),
    ("", {}),
    (None, {}),
])
def test_parse_mismatch_accepts_name_factor_pairs(text, factors):
    assert parse_mismatch(text) == factors
    assert set(factors) <= set(truth_parameters(load_config(EMULATED_CONFIG).model))


def test_each_actuators_modulus_and_dead_volume_are_a_truths_parameters():
    config = load_config(EMULATED_PER_ACTUATOR_CONFIG)
    assert truth_parameters(config.model) == ("Gamma0_LHS", "Gamma0_RHS", "V0_LHS", "V0_RHS",
                                              "R", "m")
    assert parse_mismatch("Gamma0_LHS=2,V0_RHS=0.7", config.model) == {"Gamma0_LHS": 2.0,
                                                                       "V0_RHS": 0.7}
    with pytest.raises(ParameterError) as info:
        parse_mismatch("Gamma0=2", config.model)
    _one_line(info, "--mismatch", "'Gamma0'",
              "one of Gamma0_LHS, Gamma0_RHS, V0_LHS, V0_RHS, R, m",
              "paper_pair_per_actuator")
    # The emulator's default mismatch puts Gamma0's and V0's factors on every actuator's own.
    from bellowpair.firmware_host.emulator.plant import MISMATCH, default_factors, plant_params

    factors = default_factors(config)
    assert factors == {"Gamma0_LHS": MISMATCH["Gamma0"], "Gamma0_RHS": MISMATCH["Gamma0"],
                       "V0_LHS": MISMATCH["V0"], "V0_RHS": MISMATCH["V0"],
                       "R": MISMATCH["R"]}
    assert default_factors(load_config(EMULATED_CONFIG)) == MISMATCH
    plant = plant_params(config)
    assert plant.Gamma0_RHS == pytest.approx(1e6 * MISMATCH["Gamma0"])


@pytest.mark.parametrize("text, names", [
    ("foo=2", ("--mismatch", "'foo'", "one of Gamma0, V0, R, m")),
    ("Gamma0=2,rho=3", ("--mismatch", "'rho'")),
    ("Gamma0=0", ("--mismatch Gamma0", "a factor > 0")),
    ("V0=-0.5", ("--mismatch V0", "a factor > 0")),
    ("R=abc", ("--mismatch R", "'abc'", "a factor > 0")),
    ("m=inf", ("--mismatch m", "a factor > 0")),
    ("garbage", ("--mismatch", "NAME=FACTOR pairs")),
    ("Gamma0=2,,V0=1", ("--mismatch", "NAME=FACTOR pairs")),
    ("=2", ("--mismatch", "NAME=FACTOR pairs")),
    ("Gamma0=2,Gamma0=3", ("--mismatch Gamma0", "one factor per parameter")),
    ("Gamma0=2,", ("--mismatch", "NAME=FACTOR pairs")),
])
def test_parse_mismatch_refuses_naming_the_key(text, names):
    with pytest.raises(ParameterError) as info:
        parse_mismatch(text)
    _one_line(info, *names)
