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
    assert set(doc["not_measured"]) == {"simulation", "batch", "host_loop"}
    assert "controller step: raw generated C" in proc.stdout


def test_harness_source_calls_the_shipped_controller():
    assert "bp_controller(arg, res, iw, w, 0)" in HARNESS_C
