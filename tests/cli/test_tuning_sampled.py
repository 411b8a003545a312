"""`bellowpair tuning` with a rig: the sampled loop beside the continuous margin,
--choose-k-u, and one-line refusals (exit 2, nothing written)."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

#: Every test runs the console script (a subprocess): not part of --fast.
pytestmark = pytest.mark.subprocess

EXE = shutil.which("bellowpair", path=str(Path(sys.executable).parent))
REPO = Path(__file__).resolve().parents[2]
EMULATED = str(REPO / "firmware_host" / "rig_emulated.toml")


def run(*args):
    return subprocess.run([EXE, "tuning", *args], capture_output=True, text=True,
                          timeout=300)


def _errors(proc):
    """stderr without the installed extension's staleness warning (another engineer's
    model may be ahead of the build)."""
    return [line for line in proc.stderr.splitlines()
            if line.strip() and "StaleExtensionWarning" not in line
            and not line.startswith("  from bellowpair")]


def test_a_rig_file_prints_the_sampled_loop_beside_the_margin(tmp_path):
    proc = run("--config", EMULATED, "--load-g", "50", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "margin 0.414067" in out  # the continuous check, as before
    assert "sampled loop (rig_emulated.toml): 20.84 Hz, k_U = 0.7 (gain form)" in out
    assert re.search(r"  stable: spectral radius 0\.97\d+ per cycle", out)
    assert "neutral modes (the equilibrium set's 1 direction(s), excluded)" in out
    assert "the sampled loop is stable" in out


def test_an_unstable_sampled_loop_exits_1(tmp_path):
    proc = run("--config", EMULATED, "--k-u", "6", "--out", str(tmp_path))
    assert proc.returncode == 1, proc.stderr
    assert "UNSTABLE: spectral radius" in proc.stdout
    assert "the sampled loop is UNSTABLE" in proc.stdout


def test_choose_k_u(tmp_path):
    proc = run("--config", EMULATED, "--load-g", "50", "--choose-k-u", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    k = float(re.search(r"chosen k_U = ([0-9.]+)", proc.stdout).group(1))
    assert 0.6 < k < 0.97
    assert "set control.k_U" in proc.stdout


def test_stiffen(tmp_path):
    proc = run("--config", EMULATED, "--load-g", "100", "--x-star", "0.0005", "--stiffen",
               "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    m = re.search(r"stiffened: suggested gains k_p = ([0-9.]+), k_m = 4, k_i = 10, alpha = 10 "
                  r"with k_U = ([0-9.]+): predicted decay ([0-9.]+) 1/s", proc.stdout)
    assert m, proc.stdout
    k_p, k_u, decay = map(float, m.groups())
    assert k_p > 64 and 0 < k_u < 1 and decay > 2.0
    assert "stable up to twice that k_p" in proc.stdout
    assert f"set control.gains.k_p = {k_p:g}" in proc.stdout


def test_single_options_without_a_rig_file_and_other_models(tmp_path):
    proc = run("--model", str(REPO / "model" / "examples" / "three_on_one_axis.toml"),
               "--k-u", "0.7", "--rate-hz", "10.42", "--out", str(tmp_path))
    assert proc.returncode in (0, 1), proc.stderr
    assert "10.42 Hz, k_U = 0.7" in proc.stdout
    assert "2 direction(s)" in proc.stdout


def test_no_rig_no_sampled_loop(tmp_path):
    proc = run("--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    assert "sampled loop" not in proc.stdout


@pytest.mark.parametrize("args, named", [
    (["--rate-hz", "25"], "sample_rate_hz"),
    (["--k-u", "-1"], "k_U"),
    (["--k-u", "0"], "k_U"),
    (["--config", EMULATED, "--velocity-cutoff-hz", "11"], "velocity_cutoff_hz"),
    (["--k-u", "1", "--law", "nope"], "law"),
    (["--k-u", "1", "--law-option", "P_c=1000"], "--law-option"),
    (["--k-u", "1", "--load-g", "-5"], "--load-g"),
    (["--config", "no/such/rig.toml"], "rig configuration"),
    (["--config", EMULATED, "--tick-phase-ms", "500"], "tick_phase_s"),
])
def test_bad_values_are_one_line_errors(tmp_path, args, named):
    out = tmp_path / "out"
    proc = run(*args, "--out", str(out))
    assert proc.returncode == 2, proc.stdout + proc.stderr
    errors = _errors(proc)
    assert len(errors) == 1 and errors[0].startswith("bellowpair tuning: "), errors
    assert named in errors[0]
    assert not out.exists()  # nothing written
