"""identify.data: what identification reads from a run log.  One real excitation on the
in-process emulated rig (simulated time) is read as the fit would read it; copies of its log,
each damaged in one way (too short, a saturated or stuck sensor, no excitation, another rig,
a log of before the ``received{j}_s`` columns), are refused with a :class:`LogRefused` that
names what is missing -- also by ``bellowpair identify``, which then writes nothing."""

import csv
import json
import math

import numpy as np
import pytest

from bellowpair.cli import main
from bellowpair.firmware_host.config import EMULATED_CONFIG, EMULATED_THREE_CONFIG, load_config
from bellowpair.firmware_host.emulator.rigs import EmulatedRig
from bellowpair.firmware_host.excitation import SEGMENTS
from bellowpair.firmware_host.protocol import MAX_PRESSURE_DMBAR
from bellowpair.firmware_host.runlog import read_log, sidecar_path
from bellowpair.identify.data import (MIN_CONTROL_S, MIN_PRESSURE_SPAN_PA, MIN_TRAVEL_STEPS,
                                      LogRefused, plunger_path, pressure_spans,
                                      read_experiment)
from bellowpair.identify.pipeline import identify_logs, run_excitation
from bellowpair.model.errors import ParameterError


@pytest.fixture(scope="module")
def config():
    return load_config(EMULATED_CONFIG)


@pytest.fixture(scope="module")
def excited(config, tmp_path_factory):
    """One short excitation (4 s dynamic part, ~29 s of rig time) on the in-process rig."""
    log = tmp_path_factory.mktemp("excite") / "excite.csv"
    return run_excitation(config, EmulatedRig(seed=3), log, dynamic_s=4.0)


@pytest.fixture(scope="module")
def experiment(excited, config):
    return read_experiment(excited.log_path, config)


# ------------------------------------------------------------------- derived (damaged) logs

def _derive(src, tmp_path, name, *, rows=None, meta=None, drop=()):
    """A copy of the log ``src`` (and its sidecar) as ``tmp_path/name``: ``rows(list of
    dicts)`` edits the CSV's rows in place (or returns new ones), ``meta(sidecar dict)`` the
    sidecar, ``drop`` removes columns from both; the sidecar's columns, units, row count and
    CSV name are kept consistent with the copy (read_log checks the columns)."""
    with open(src, newline="") as f:
        reader = csv.DictReader(f)
        header = list(reader.fieldnames)
        body = list(reader)
    if rows is not None:
        body = rows(body) or body
    header = [c for c in header if c not in drop]
    out = tmp_path / name
    with open(out, "w", newline="") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(header)
        for r in body:
            writer.writerow([r[c] for c in header])
    side = json.loads(sidecar_path(src).read_text())
    side["columns"] = header
    side["units"] = {c: u for c, u in side["units"].items() if c in header}
    side["rows"] = len(body)
    side["csv"] = out.name
    if meta is not None:
        meta(side)
    sidecar_path(out).write_text(json.dumps(side, indent=2))
    return out


def _control(body):
    return [r for r in body if r["phase"] == "control"]


def _refused(path, config, *match):
    with pytest.raises(LogRefused) as info:
        read_experiment(path, config)
    text = str(info.value)
    assert "\n" not in text and str(path) in text, text
    for m in match:
        assert m in text, (m, text)
    return text


# ---------------------------------------------------------------------------- the good log

@pytest.mark.slow
def test_the_excitation_completes_and_its_log_is_accepted(excited, experiment, config):
    assert excited.result.status == "completed", excited.result.message
    data = read_log(excited.log_path)
    assert data.end_reason == "completed"
    assert data.metadata["excitation"]["kind"] == "identification excitation"
    # Every part of the schedule is in the log (the segment column), in order.
    seg = data["segment"][np.asarray(data["phase"]) == "control"]
    assert set(seg) == set(range(len(SEGMENTS))) and np.all(np.diff(seg) >= 0)
    e = experiment
    assert isinstance(e.metadata, dict) and e.metadata["model"]["name"] == "paper_bellows"
    assert e.n_actuators == 2 and e.duration_s >= MIN_CONTROL_S
    assert e.t0_s == e.t_s[0] and np.all(np.diff(e.t_s) > 0)
    assert e.steps_per_m == config.steps_per_m
    assert e.n_samples == len(e.t_s) + sum(len(p.tick_s) for p in e.pumps)


@pytest.mark.slow
def test_each_pump_is_on_the_host_clock(experiment, config):
    e = experiment
    tick = 1.0 / config.firmware.tick_hz
    for pump in e.pumps:
        assert len(pump.tick_s) == len(pump.steps) == len(pump.target) == \
            len(pump.pressure_pa) > 100
        assert math.isfinite(pump.clock_offset_s)
        assert np.all(np.isfinite(pump.tick_s)) and np.all(np.diff(pump.tick_s) > 0)
        # Each reply once: the ticks are whole periods apart (a missed cycle skips one).
        gaps = np.diff(pump.tick_s) / pump.tick_period_s
        assert np.allclose(gaps, np.rint(gaps), atol=0.05) and gaps.min() >= 0.95
        assert pump.tick_period_s == pytest.approx(tick, rel=1e-3)
        # From the rest before control (REST_S) to the end of the log.
        assert e.t0_s - 2.0 < pump.tick_s[0] < e.t0_s < pump.tick_s[-1] <= e.t_s[-1] + tick
    # The emulated boards start together: on the host clock their ticks coincide to within
    # a few ms (millis() is whole ms), whatever each board's own clock reads (a cycle that
    # read no new reply of one pump leaves that tick out of it).
    a, b = e.pumps
    nearest = np.clip(np.searchsorted(b.tick_s, a.tick_s), 1, len(b.tick_s) - 1)
    gap = np.minimum(np.abs(a.tick_s - b.tick_s[nearest]),
                     np.abs(a.tick_s - b.tick_s[nearest - 1]))
    assert np.mean(gap < 0.003) > 0.95


@pytest.mark.slow
def test_the_plunger_path_ends_each_move_at_its_target(experiment, excited):
    """Row k's reply answered row k-1's target: the count at the next tick is where the
    firmware's move towards that target got to -- the target itself when the move was over
    before that tick, and no change when there was nothing to do."""
    e = experiment
    for pump in e.pumps:
        t, n, a = pump.tick_s, pump.steps, pump.target
        times, counts = plunger_path(pump, e.max_rate_steps_per_s, e.tick_period_nominal_s)
        assert np.all(np.diff(times) >= 0) and counts[-1] == a[-1]
        reached = 0
        for k in range(len(t) - 1):
            distance = a[k] - n[k]
            if distance == 0:
                assert n[k + 1] == n[k], k
                continue
            rate = min(abs(distance) / e.tick_period_nominal_s, e.max_rate_steps_per_s)
            if t[k] + abs(distance) / rate < t[k + 1]:
                assert n[k + 1] == a[k], k
                i = np.flatnonzero(times == t[k])[0]
                assert counts[i + 1] == a[k] and times[i] < times[i + 1] < t[k + 1]
                reached += 1
        assert reached > 20
        # The excitation moved every plunger and every pressure; it ends where it started.
        assert np.ptp(n) >= MIN_TRAVEL_STEPS and np.ptp(pump.pressure_pa) > MIN_PRESSURE_SPAN_PA
        assert n[-1] == a[-1] == excited.controller.start_steps


@pytest.mark.slow
def test_the_rest_before_control_gives_positive_noise_estimates(experiment):
    e = experiment
    assert e.noise_x_m > 0 and e.noise_p_pa > 0
    assert e.noise_x_m < 1e-3 and e.noise_p_pa < 1e3  # noise, not the excitation
    assert len(e.rest_pressure_pa) == 2 and all(abs(p) < 3000 for p in e.rest_pressure_pa)
    assert abs(e.x0_m) < 1e-3


# ----------------------------------------------------------------------------- refused logs

@pytest.mark.slow
def test_a_log_too_short_is_refused(excited, config, tmp_path):
    def short(body):
        t0 = float(_control(body)[0]["t"])
        return [r for r in body if float(r["t"]) < t0 + 0.5 * MIN_CONTROL_S]

    bad = _derive(excited.log_path, tmp_path, "short.csv", rows=short)
    _refused(bad, config, "s of control", f"at least {MIN_CONTROL_S:g} s")


@pytest.mark.slow
def test_a_log_without_control_rows_is_refused(excited, config, tmp_path):
    def hold(body):
        for r in body:
            r["phase"] = "hold" if r["phase"] == "control" else r["phase"]

    _refused(_derive(excited.log_path, tmp_path, "hold.csv", rows=hold), config,
             "no control rows")


@pytest.mark.slow
@pytest.mark.parametrize("side, raw, shown", [(1, MAX_PRESSURE_DMBAR, "3276.7 mbar"),
                                              (2, 0, "0 mbar")])
def test_a_saturated_or_wrapped_sensor_is_refused(excited, config, tmp_path, side, raw,
                                                  shown):
    def saturate(body):
        control = _control(body)
        for r in control[200:230]:
            r[f"p{side}_raw_dmbar"] = str(raw)

    bad = _derive(excited.log_path, tmp_path, f"sat{side}.csv", rows=saturate)
    _refused(bad, config, f"sensor {side} read {shown}", "saturated or wrapped")


@pytest.mark.slow
def test_a_stuck_sensor_is_refused(excited, config, tmp_path):
    def stuck(body):
        for r in body:
            r["p2_raw_dmbar"] = "10130"

    bad = _derive(excited.log_path, tmp_path, "stuck.csv", rows=stuck)
    _refused(bad, config, "sensor 2 read 1013 mbar in", "stuck")


@pytest.mark.slow
def test_a_log_without_excitation_is_refused(excited, config, tmp_path):
    def still(body):  # plunger 1 never moves
        for r in body:
            r["steps1"] = r["steps1_target"] = "200"

    def flat(body):  # pressure 1 varies by less than the least span (not a stuck sensor)
        for i, r in enumerate(body):
            r["p1_raw_dmbar"] = str(10130 + i % 30)

    _refused(_derive(excited.log_path, tmp_path, "still.csv", rows=still), config,
             "plunger 1 moved 0 steps", f"at least {MIN_TRAVEL_STEPS} steps")
    _refused(_derive(excited.log_path, tmp_path, "flat.csv", rows=flat), config,
             "pressure 1 changed 290 Pa", f"at least {MIN_PRESSURE_SPAN_PA:g} Pa")


def _model(key, value):
    def edit(side):
        side["metadata"]["model"][key] = value
    return edit


def _syringe(key, value):
    def edit(side):
        side["metadata"]["config"]["syringe"][key] = value
    return edit


@pytest.mark.slow
@pytest.mark.parametrize("edit, match", [
    (_model("name", "another_pair"), "model another_pair (actuators LHS, RHS)"),
    (_model("actuators", ["LHS", "XYZ"]), "model paper_bellows (actuators LHS, XYZ)"),
    (_syringe("inner_diameter_mm", 20.0), "syringe.inner_diameter_mm = 20.0"),
    (_syringe("steps_per_mm", 200.0), "syringe.steps_per_mm = 200.0"),
], ids=["model-name", "actuators", "bore", "steps-per-mm"])
def test_a_log_of_another_rig_is_refused(excited, config, tmp_path, edit, match):
    bad = _derive(excited.log_path, tmp_path, "other.csv", meta=edit)
    text = _refused(bad, config, match, "another rig")
    assert "this rig's" in text


@pytest.mark.slow
def test_a_log_of_two_pumps_is_refused_for_the_three_pump_rig(excited):
    three = load_config(EMULATED_THREE_CONFIG)
    _refused(excited.log_path, three, "2 pumps", "this rig's 3 pumps")


@pytest.mark.slow
def test_a_log_without_the_received_columns_is_refused(excited, config, tmp_path):
    bad = _derive(excited.log_path, tmp_path, "old.csv", drop=("received1_s",))
    assert "received1_s" not in read_log(bad) and "received2_s" in read_log(bad)
    _refused(bad, config, "no column received1_s", "records when it read each reply")


def test_an_unreadable_log_is_refused(config, tmp_path):
    missing = tmp_path / "none.csv"
    _refused(missing, config, "unreadable")
    garbage = tmp_path / "garbage.csv"
    garbage.write_text("not,a\nrun,log\n")
    text = _refused(garbage, config, "unreadable", "missing required column")
    assert isinstance(LogRefused("a", 1, "b"), ParameterError)
    assert "garbage.csv" in text


# ------------------------------------------------------------------------------ the command

@pytest.mark.slow
@pytest.mark.parametrize("damage, match", [
    ("saturated", "sensor 1 read 3276.7 mbar"),
    ("old", "no column received1_s"),
    ("other", "model another_pair"),
])
def test_identify_refuses_a_bad_log_with_one_line_and_writes_nothing(excited, tmp_path,
                                                                     capsys, damage, match):
    def saturate(body):
        for r in _control(body)[200:230]:
            r["p1_raw_dmbar"] = str(MAX_PRESSURE_DMBAR)

    make = {"saturated": dict(rows=saturate), "old": dict(drop=("received1_s",)),
            "other": dict(meta=_model("name", "another_pair"))}[damage]
    bad = _derive(excited.log_path, tmp_path, "bad.csv", **make)
    out = tmp_path / "fit" / "X.toml"
    capsys.readouterr()
    code = main(["identify", str(bad), "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 2, captured
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("bellowpair identify: "), captured.err
    assert match in lines[0] and str(bad) in lines[0]
    assert not out.exists() and not out.with_suffix(".json").exists()
    assert not out.with_suffix(".png").exists()
    assert not out.parent.exists()  # not even its folder


def test_a_log_without_its_sidecar_is_refused(excited, config, tmp_path):
    bad = _derive(excited.log_path, tmp_path, "lonely.csv")
    sidecar_path(bad).unlink()
    _refused(bad, config, "no sidecar", "lonely.json")


@pytest.mark.slow
def test_a_log_without_pressure_excitation_serves_only_beside_one_with_it(excited, config,
                                                                          tmp_path):
    """A calibration sweep moves along the consistent path: its pressures hardly change.
    Alone it is refused; beside a log that excites the pressures it is read (the fit then
    uses both; two such logs are refused together, naming their spans)."""
    def flat(body):
        for i, r in enumerate(body):
            for j in (1, 2):
                r[f"p{j}_raw_dmbar"] = str(10130 + i % 30)
    quiet = [_derive(excited.log_path, tmp_path, f"quiet{k}.csv", rows=flat) for k in (1, 2)]
    _refused(quiet[0], config, "pressure 1 changed", f"{MIN_PRESSURE_SPAN_PA:g} Pa")
    experiment = read_experiment(quiet[0], config, pressure_span=False)
    assert max(pressure_spans(experiment)) < MIN_PRESSURE_SPAN_PA
    with pytest.raises(LogRefused) as info:
        identify_logs(quiet, config)
    assert "at least one log in which every pressure spans" in str(info.value)
