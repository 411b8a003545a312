"""analysis.sampled_check: the sampled-loop prediction against the emulated rig, on three
points (the full grid is `make sampled-check`): k_U = 0.7 (settles, a real mode), 15/16
(lightly damped, 0.16 Hz) and 6 (diverges) at 20.84 Hz with 50 g, in simulated time."""

from __future__ import annotations

import json

import pytest

from bellowpair.firmware_host.analysis.sampled_check import (GridPoint, measure_log,
                                                             run_validation)
from bellowpair.model import ParameterError

POINTS = (GridPoint("kU0.7", 0.7), GridPoint("kU0.9375", 15 / 16), GridPoint("kU6", 6.0))


@pytest.fixture(scope="module")
def validation(tmp_path_factory):
    out = tmp_path_factory.mktemp("sampled")
    return out, run_validation(out, points=POINTS, duration_s=30.0, workers=1)


@pytest.mark.slow
def test_the_prediction_agrees_with_the_emulator(validation):
    out, summary = validation
    rows = {r["point"]["name"]: r for r in summary["points"]}
    assert summary["n_points"] == 3 and summary["agree"] == 3
    assert summary["noise"] is False and summary["mismatch"] is True
    for name, stable in (("kU0.7", True), ("kU0.9375", True), ("kU6", False)):
        r = rows[name]
        assert r["status"] == "completed"
        assert r["measured"]["stable"] is stable is r["predicted"]["stable"]
        assert r["agree"]
    # the measured decay within the tolerance of the prediction at the run's tick phase
    m, p = rows["kU0.7"]["measured"], rows["kU0.7"]["predicted_at_phase"]
    assert m["decay_rate_per_s"] == pytest.approx(p["decay_rate_per_s"], rel=0.25)
    assert m["frequency_hz"] == 0  # a real mode: no zero crossings
    m, p = rows["kU0.9375"]["measured"], rows["kU0.9375"]["predicted_at_phase"]
    assert m["frequency_hz"] == pytest.approx(p["frequency_hz"], rel=0.2)
    # k_U = 6 does not settle: a sustained oscillation of millimetres (the board's limit)
    assert rows["kU6"]["measured"]["envelope_end_m"] > 1e-3
    assert 0.005 < rows["kU0.7"]["tick_phase_s"] < 0.04


@pytest.mark.slow
def test_it_writes_the_json_and_the_table(validation):
    out, summary = validation
    data = json.loads((out / "validation.json").read_text())
    assert data["agree"] == summary["agree"] and len(data["points"]) == 3
    table = (out / "validation.md").read_text()
    assert table.count("| kU") == 3 and "3 of 3 points agree" in table
    assert all((out / "logs" / f"{p.name}.csv").is_file() for p in POINTS)


@pytest.mark.slow
def test_the_measurement_is_recomputed_from_the_log(validation):
    out, summary = validation
    row = summary["points"][0]
    assert measure_log(row["log"]).as_dict() == row["measured"]


def test_a_bad_point_is_refused_before_anything_runs(tmp_path):
    with pytest.raises(ParameterError, match="sample_rate_hz"):
        run_validation(tmp_path, points=(GridPoint("bad", 0.7, sample_rate_hz=-1.0),),
                       workers=1)
    assert not (tmp_path / "logs").exists()


@pytest.mark.slow
def test_with_noise_a_point_is_measured_on_several_seeds(tmp_path):
    """Noise and slipped ticks on, two seeds a point: two logs each, the decay of their mean
    error (the noise averaged out), the verdict stable only if every run is, per-seed
    decays recorded."""
    points = (GridPoint("kU0.7", k_U=0.7), GridPoint("kU1.2", k_U=1.2))
    summary = run_validation(tmp_path, points=points, duration_s=30.0, workers=1,
                             noise=True, slips=True, seeds=2)
    assert summary["seeds"] == 2 and summary["noise"] and summary["slips"]
    assert sorted(p.name for p in (tmp_path / "logs").glob("*.csv")) == [
        "kU0.7.csv", "kU0.7_seed1.csv", "kU1.2.csv", "kU1.2_seed1.csv"]
    stable, unstable = summary["points"]
    assert stable["measured"]["stable"] and not unstable["measured"]["stable"]
    assert len(stable["measured"]["per_seed_decay_rate_per_s"]) == 2
    mean = measure_log([stable["log"], str(tmp_path / "logs" / "kU0.7_seed1.csv")])
    assert mean.decay_rate_per_s == stable["measured"]["decay_rate_per_s"]
    assert stable["agree"] and unstable["agree"]
    assert "measured on the mean error of 2 noise seeds" in (tmp_path / "validation.md"
                                                            ).read_text()
