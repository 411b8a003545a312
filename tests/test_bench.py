"""bench: `bellowpair bench --quick` runs every path and writes every figure.  No assertion
on timing (that is for `make bench` to report, never for a test to judge)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from bellowpair.bench import HARNESS_C


@pytest.mark.slow
def test_bench_quick_writes_every_figure(tmp_path, repo):
    out = tmp_path / "bench.json"
    exe = Path(sys.executable).parent / "bellowpair"
    proc = subprocess.run([str(exe), "bench", "--quick", "--repo", str(repo), "--out", str(out)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out.read_text())
    step = doc["controller_step"]
    for key in ("extension_ns", "casadi_ns", "python_ns", "raw_c_ns"):
        assert step[key] > 0
    assert set(step["detail"]) == {"extension", "casadi", "python", "raw_c"}
    assert doc["toolchain"]["generate_s"] > 0
    assert {"cpu", "cores", "python", "casadi", "numpy", "compiler"} <= set(doc["machine"])
    sim = doc["simulation"]
    assert sim["fast_s"] > 0 and sim["baseline_s"] > 0 and sim["speedup"] > 0
    # The two paths integrate the same closed loop at the same tolerances.
    assert sim["final_state_diff_max_over_atol"] < 1e3, sim["final_state_diff"]
    batch = doc["batch"]
    assert batch["n"] == 100 and batch["mismatch"] is False
    assert batch["settled_fraction"] == 1.0 and batch["worst_final_error_m"] < 1e-6
    assert batch["mismatch_study"]["mismatch"] is True
    assert set(doc["not_measured"]) == {"host_loop"}
    assert "controller step: raw generated C" in proc.stdout


def test_harness_source_calls_the_shipped_controller():
    assert "bp_controller(arg, res, iw, w, 0)" in HARNESS_C
