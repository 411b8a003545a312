"""firmware_host.cycle: the control cycle in generated C gives the Python path's doubles on
whole runs of the emulated rig (closed loop: one differing bit would change every row
after it), hands anything out of the ordinary to the Python path, and keeps the state's
owners in step."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bellowpair.firmware_host.config import (EMULATED_CONFIG, EMULATED_SINGLE_CONFIG,
                                             EMULATED_THREE_CONFIG, load_config)
from bellowpair.firmware_host.cycle import CompiledCycle
from bellowpair.firmware_host.emulator.rigs import EmulatedRig
from bellowpair.firmware_host.loop import HostLoop
from bellowpair.firmware_host.runlog import read_log

#: Wall-clock columns: the only ones that may differ between two runs.
WALL_CLOCK = ("compute", "io")


class _Counting:
    """Counts the cycles :class:`CompiledCycle` computed and those it handed back."""

    def __init__(self, monkeypatch):
        self.computed = self.handed_back = 0
        step = CompiledCycle.step
        counter = self

        def counted(cycle, *args):
            out = step(cycle, *args)
            if out is None:
                counter.handed_back += 1
            else:
                counter.computed += 1
            return out

        monkeypatch.setattr(CompiledCycle, "step", counted)


def _run(path, cycle, config_path=EMULATED_CONFIG, overrides=None, *, load_g=50.0,
         duration_s=8.0):
    config = load_config(config_path, {**(overrides or {}), "control.cycle": cycle})
    with EmulatedRig(load_g=load_g, seed=5)(config) as session:
        result = session.run(path, duration_s=duration_s, overwrite=True)
    return read_log(path), result


def _paired(tmp_path, monkeypatch, config_path=EMULATED_CONFIG, overrides=None, **kw):
    counter = _Counting(monkeypatch)
    c, rc = _run(tmp_path / "compiled.csv", "compiled", config_path, overrides, **kw)
    computed, handed_back = counter.computed, counter.handed_back
    p, rp = _run(tmp_path / "python.csv", "python", config_path, overrides, **kw)
    assert counter.computed == computed and counter.handed_back == handed_back  # not used
    return (c, rc), (p, rp), computed, handed_back


def _assert_same_rows(c, p):
    assert list(c.columns) == list(p.columns)
    for name in c.columns:
        if name in WALL_CLOCK:
            continue
        a, b = c.columns[name], p.columns[name]
        assert len(a) == len(b), name
        if isinstance(a[0], str):
            assert list(a) == list(b), name
        else:  # the same doubles (NaN where NaN: before the first reply)
            assert np.array_equal(np.asarray(a, float), np.asarray(b, float),
                                  equal_nan=True), name


@pytest.mark.parametrize("overrides", [
    {},
    {"control.stepper_mapping": "min_jerk_2dt", "filters.pressure_cutoff_hz": "off"},
    {"control.law": "floor"},
    {"control.law": "cocontraction", "control.common_mode_pa": 500.0},
], ids=["shipped-gain-lowpass", "min_jerk-no_filter", "floor", "cocontraction"])
def test_compiled_cycles_give_the_python_paths_run(tmp_path, monkeypatch, overrides):
    (c, rc), (p, rp), computed, handed_back = _paired(tmp_path, monkeypatch,
                                                      overrides=overrides)
    assert rc.status == rp.status == "completed"
    control = sum(1 for ph in c.columns["phase"] if ph == "control")
    # Every control cycle but the first (the controller's reset) ran in C.
    assert computed == control - 1 > 100 and handed_back == 0
    _assert_same_rows(c, p)


def test_clamped_cycles_are_the_same(tmp_path, monkeypatch):
    # A fast loop whose k_U asks for more than the board moves in a cycle: clamps.
    overrides = {"control.sample_rate_hz": 100.0, "control.k_U": 40.0,
                 "setpoint.schedule": "0:0.0, 2:0.003"}
    (c, rc), (p, rp), computed, _ = _paired(tmp_path, monkeypatch, overrides=overrides,
                                            duration_s=4.0)
    assert computed > 50, rc.message  # (the newer firmware answers on its 20.83 Hz tick)
    clamped = [k for k, (ph, cl) in enumerate(zip(c.columns["phase"], c.columns["clamped"]))
               if ph == "control" and int(cl)]
    assert len(clamped) >= 5, "the run should clamp (the test asks for it)"
    _assert_same_rows(c, p)
    assert rc.status == rp.status and rc.message == rp.message


@pytest.mark.parametrize("config_path", [EMULATED_SINGLE_CONFIG, EMULATED_THREE_CONFIG],
                         ids=["one_actuator", "three_actuators"])
def test_other_models_cycles_are_the_same(tmp_path, monkeypatch, config_path):
    (c, rc), (p, rp), computed, _ = _paired(tmp_path, monkeypatch, config_path,
                                            load_g=0.0, duration_s=4.0)
    assert rc.status == rp.status
    assert computed > 50
    _assert_same_rows(c, p)


def test_a_state_outside_the_envelope_is_the_python_paths_fault(tmp_path, monkeypatch):
    # An envelope whose pressures end at 1.2e-3 Gamma0 = 1200 Pa: the load hung when
    # control starts pushes them out a few cycles later.
    overrides = {"model.pressure_ratio": 1.2e-3}
    (c, rc), (p, rp), computed, handed_back = _paired(tmp_path, monkeypatch,
                                                      overrides=overrides)
    assert rc.status == rp.status == "fault"
    assert rc.fault.kind == rp.fault.kind == "envelope"
    assert rc.message == rp.message  # the Python path's own words, cycle and value
    assert handed_back == 1 and computed >= 1  # C ran until the state left the envelope
    _assert_same_rows(c, p)


def test_the_state_goes_back_to_its_owners(tmp_path):
    config = load_config(EMULATED_CONFIG, {"control.cycle": "compiled"})
    loops = []
    original = HostLoop.run

    def run(self):
        loops.append(self)
        return original(self)

    HostLoop.run = run
    try:
        with EmulatedRig(load_g=50.0, seed=5)(config) as session:
            session.run(tmp_path / "run.csv", duration_s=3.0, overwrite=True)
    finally:
        HostLoop.run = original
    loop, = loops
    assert loop.compiled_cycles > 30 and loop.cycle_reason is None
    data = read_log(tmp_path / "run.csv").columns
    # The accumulators hold the last targets sent, the controller its last estimate.
    for j, acc in loop._acc.items():
        assert acc.steps == int(data[f"steps{j}_target"][-1])
        assert -0.5 <= acc.remainder_steps < 0.5
    assert loop.controller.F_hat_n == float(data["F_hat"][-1])
    assert loop._velocity.value == float(data["xdot"][-1])


def test_the_python_path_is_chosen_where_the_c_has_no_cycle():
    from bellowpair.firmware_host.filters import FilteredDifferentiator, LowPass
    from bellowpair.firmware_host.controllers import EnergyShapingController
    from bellowpair.firmware_host.steps import StepAccumulator

    config = load_config(EMULATED_CONFIG)
    ctl = EnergyShapingController.from_config(config)
    vel = FilteredDifferentiator(2.0)
    lp = [LowPass(1.0), LowPass(1.0)]
    acc = [StepAccumulator(4e5, 10, 40000), StepAccumulator(4e5, 10, 40000)]
    assert CompiledCycle.for_loop(config, ctl, vel, lp, acc)[0] is not None
    python = load_config(EMULATED_CONFIG, {"control.cycle": "python"})
    assert CompiledCycle.for_loop(python, ctl, vel, lp, acc) == (
        None, "control.cycle = 'python'")
    legacy = [StepAccumulator(4e5, 10, 40000, rounding="legacy")] * 2
    assert "rounding" in CompiledCycle.for_loop(config, ctl, vel, lp, legacy)[1]
    step_hold = [LowPass(1.0, hold="step")] * 2
    assert "pressure filters" in CompiledCycle.for_loop(config, ctl, vel, step_hold, acc)[1]


def test_the_compiled_cycle_refuses_a_non_finite_input_without_changing_anything():
    from bellowpair.firmware_host.controllers import EnergyShapingController
    from bellowpair.firmware_host.filters import FilteredDifferentiator, LowPass
    from bellowpair.firmware_host.steps import StepAccumulator

    config = load_config(EMULATED_CONFIG)
    ctl = EnergyShapingController.from_config(config)
    vel = FilteredDifferentiator(2.0)
    vel.update(0.0, 0.001)
    lp = [LowPass(1.0), LowPass(1.0)]
    acc = [StepAccumulator(4e5, 10, 40000, initial_steps=4000) for _ in range(2)]
    cycle = CompiledCycle(config, ctl, vel, lp, acc)
    zero = [1.0e5, 1.0e5]
    out = cycle.step(0.00101, 0.05, True, [1.0e5 + 10.0, 1.0e5 - 10.0], zero, 0.048, 0.001)
    assert out is not None and all(math.isfinite(v) for v in out[1])
    state = (vel.value, vel._t, ctl.F_hat_n, [a.steps for a in acc])
    cycle.sync()
    synced = (vel.value, vel._t, ctl.F_hat_n, [a.steps for a in acc])
    assert synced != state  # the cycle's state reached its owners
    for bad in (math.nan, math.inf):
        assert cycle.step(bad, 0.1, True, [1.0e5, 1.0e5], zero, 0.048, 0.001) is None
        assert (vel.value, vel._t, ctl.F_hat_n, [a.steps for a in acc]) == synced
