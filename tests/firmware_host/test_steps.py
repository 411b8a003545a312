"""firmware_host.steps: whole step targets without losing the fractional remainder."""

import math

import numpy as np
import pytest

from bellowpair.firmware_host.steps import StepAccumulator, StepCommand
from bellowpair.model.errors import ParameterError

STEPS_PER_M = 400e3  # 400 steps/mm, the newer firmware


def _acc(**kw):
    args = dict(steps_per_m=STEPS_PER_M, min_steps=10, max_steps=16_000, initial_steps=5000)
    args.update(kw)
    return StepAccumulator(args.pop("steps_per_m"), args.pop("min_steps"),
                           args.pop("max_steps"), **args)


def test_a_constant_0_3_step_increment_advances_3_steps_per_10_cycles_without_drift():
    acc = _acc()
    increment_m = 0.3 / STEPS_PER_M
    start = acc.steps
    for cycle in range(1, 10_001):
        cmd = acc.advance(increment_m)
        if cycle % 10 == 0:
            assert cmd.steps - start == 3 * cycle // 10, cycle
        assert -0.5 <= cmd.remainder_steps < 0.5
        assert cmd.steps + cmd.remainder_steps == pytest.approx(start + 0.3 * cycle, abs=1e-6)
    assert acc.steps == start + 3000
    assert not cmd.clamped and acc.clamp_count == 0


def test_negative_increments_carry_the_remainder_too():
    acc = _acc()
    start = acc.steps
    sent = []
    for cycle in range(1, 10_001):
        sent.append(acc.advance(-0.3 / STEPS_PER_M).steps)
        if cycle % 10 == 0:
            assert sent[-1] - start == -3 * cycle // 10
    # the steps come as the sum dictates: 0.3 per cycle is one step every 3 or 4 cycles
    moves = [b - a for a, b in zip([start] + sent, sent)]
    assert set(moves) == {0, -1}
    assert acc.steps == start - 3000


def test_alternating_increments_do_not_drift():
    acc = _acc()
    start = acc.steps
    for _ in range(5000):
        acc.advance(0.7 / STEPS_PER_M)
        acc.advance(-0.7 / STEPS_PER_M)
    assert acc.steps == start
    assert abs(acc.remainder_steps) < 1e-9


def test_increments_smaller_than_the_legacy_deadband_are_delivered():
    remainder, legacy = _acc(), _acc(rounding="legacy")
    start = remainder.steps
    for _ in range(1000):
        remainder.advance(0.05 / STEPS_PER_M)
        legacy.advance(0.05 / STEPS_PER_M)
    assert remainder.steps - start == 50
    assert legacy.steps == start  # dropped, every one


def test_legacy_rounding_rounds_away_from_zero_to_at_least_one_step():
    acc = _acc(rounding="legacy")
    start = acc.steps
    for _ in range(10):
        cmd = acc.advance(0.3 / STEPS_PER_M)
    assert acc.steps - start == 10  # 3.3 times the 3 steps asked for
    assert cmd.remainder_steps == 0.0
    assert acc.advance(-1.2 / STEPS_PER_M).steps == start + 10 - 2
    assert acc.advance(0.1 / STEPS_PER_M).steps == start + 8  # at the deadband: dropped
    assert acc.advance(0.11 / STEPS_PER_M).steps == start + 9


def test_to_target_rounds_the_continuous_target_once():
    acc = _acc(initial_steps=0)
    cmd = acc.to_target(0.01)  # 10 mm
    assert isinstance(cmd, StepCommand)
    assert (cmd.steps, cmd.limit) == (4000, None) and abs(cmd.remainder_steps) < 1e-9
    cmd = acc.to_target(0.0100012)  # 4000.48 steps
    assert cmd.steps == 4000 and cmd.remainder_steps == pytest.approx(0.48)
    assert acc.position_m == pytest.approx(0.0100012, abs=1e-15)
    cmd = acc.to_target(0.0100013)  # 4000.52
    assert cmd.steps == 4001 and cmd.remainder_steps == pytest.approx(-0.48)
    # position_m is the unrounded target: the next Remark 2 step starts from it
    assert acc.position_m == pytest.approx(0.0100013, abs=1e-15)


def test_clamping_is_reported_and_does_not_wind_up():
    acc = _acc(initial_steps=0, max_steps=400)
    cmd = acc.to_target(0.0)
    assert (cmd.steps, cmd.limit, cmd.clamped) == (10, "min_steps", True)
    assert cmd.requested_steps == 0.0
    cmd = acc.advance(100.4 / STEPS_PER_M)
    assert (cmd.steps, cmd.limit) == (110, None) and not cmd.clamped
    assert cmd.remainder_steps == pytest.approx(0.4)
    cmd = acc.advance(1000 / STEPS_PER_M)
    assert (cmd.steps, cmd.limit) == (400, "max_steps")
    assert cmd.requested_steps == pytest.approx(1110.4)
    assert cmd.remainder_steps == 0.0
    # no windup: the next request back counts from the limit, not from 1110.4
    cmd = acc.advance(-5 / STEPS_PER_M)
    assert (cmd.steps, cmd.limit) == (395, None)
    assert acc.clamp_count == 2


def test_refuses_bad_settings_and_inputs():
    with pytest.raises(ParameterError, match=r"StepAccumulator.steps_per_m = 0 .*> 0 steps/m"):
        StepAccumulator(0, 10, 100)
    with pytest.raises(ParameterError, match=r"StepAccumulator.max_steps = 5 .*>= min_steps"):
        StepAccumulator(1e5, 10, 5)
    with pytest.raises(ParameterError, match=r"StepAccumulator.min_steps = 1.5 .*integer"):
        StepAccumulator(1e5, 1.5, 100)
    with pytest.raises(ParameterError, match=r"StepAccumulator.rounding = 'floor'"):
        StepAccumulator(1e5, 10, 100, rounding="floor")
    with pytest.raises(ParameterError, match=r"StepAccumulator steps = 101 .*\[0, max_steps"):
        StepAccumulator(1e5, 10, 100, initial_steps=101)
    acc = _acc()
    before = (acc.steps, acc.remainder_steps)
    with pytest.raises(ParameterError, match=r"plunger increment_m = nan"):
        acc.advance(math.nan)
    with pytest.raises(ParameterError, match=r"plunger target_m = inf"):
        acc.to_target(math.inf)
    with pytest.raises(ParameterError, match=r"plunger target_m = 1e\+305 .*finite"):
        acc.to_target(1e305)
    assert (acc.steps, acc.remainder_steps) == before


def test_a_move_beyond_what_the_board_makes_in_a_cycle_is_clamped_and_said():
    """The newer firmware really makes ~62 steps per tick: a larger move is clamped to it
    (limit "max_move"), the remainder dropped, so that it does not wind up."""
    acc = StepAccumulator(400e3, 10, 2526, initial_steps=1000, max_move_steps=62)
    cmd = acc.to_target(1100 / 400e3)
    assert (cmd.steps, cmd.limit, cmd.clamped, cmd.remainder_steps) == (1062, "max_move", True,
                                                                        0.0)
    assert acc.position_m == pytest.approx(1062 / 400e3)  # Remark 2's next x_s0
    cmd = acc.to_target(1000 / 400e3)
    assert (cmd.steps, cmd.limit) == (1000, None)  # exactly 62 steps back: allowed
    cmd = acc.to_target(900.4 / 400e3)
    assert (cmd.steps, cmd.limit) == (938, "max_move")
    acc.reset(1000)
    cmd = acc.advance(61.6 / 400e3)
    assert (cmd.steps, cmd.limit) == (1062, None)
    assert acc.clamp_count == 2
    with pytest.raises(ParameterError, match=r"max_move_steps = 0"):
        StepAccumulator(400e3, 10, 2526, max_move_steps=0)


def test_the_settings_follow_the_packages_validators():
    """bellowpair.model.validate: an integer refuses a bool and a float (even 3.0), a real a bool
    and non-finite values."""
    for bad in (True, 3.0):
        with pytest.raises(ParameterError, match=r"StepAccumulator.max_steps = .* integer"):
            StepAccumulator(1e5, 1, bad)
    with pytest.raises(ParameterError, match=r"StepAccumulator.steps_per_m = True"):
        StepAccumulator(True, 1, 100)
    with pytest.raises(ParameterError, match=r"StepAccumulator.steps_per_m = inf"):
        StepAccumulator(math.inf, 1, 100)
    acc = StepAccumulator(1e5, 1, 100, initial_steps=np.int64(5))
    assert acc.steps == 5 and type(acc.steps) is int
    with pytest.raises(ParameterError, match=r"plunger increment_m = False"):
        acc.advance(False)
