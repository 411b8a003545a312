"""A synthetic but physical run, logged by the real RunLog, for the tests of the run-log
reader, the segment statistics, Fig. 4 and the ``plot`` command: a first-order approach to x*
with a known time constant, plus bounded (uniform) measurement noise, so that the settling
time is bracketed analytically and every statistic can be recomputed independently.

Import the fixtures with the helpers (``from runlog_helpers import _step_run, step_log``)."""

import math
import shutil
import struct

import numpy as np
import pytest

from bellowpair.firmware_host.runlog import RunLog, sidecar_path
from bellowpair.firmware_host.schedule import SetpointSchedule

DT_S = 1 / 20.84        # the paper's sampling period
TAU_S = 3.0             # time constant of the synthetic closed loop
NOISE_M = 0.03e-3       # uniform position noise in [-NOISE_M, NOISE_M] (std NOISE_M / sqrt 3)


# ---------------------------------------------------------------------------- the run


def first_order(t, x_star, x0_m, tau_s):
    """Exact samples of tau * xdot = x* - x with x* held from each sample on."""
    clean = np.empty_like(t)
    clean[0] = x0_m
    for k in range(1, t.size):
        decay = math.exp(-(t[k] - t[k - 1]) / tau_s)
        clean[k] = x_star[k] + (clean[k - 1] - x_star[k]) * decay
    return clean


def make_run(schedule, duration_s, rng, *, tau_s=TAU_S, noise_m=NOISE_M, x0_m=0.0):
    t = np.arange(int(duration_s / DT_S) + 1) * DT_S
    x_star = np.array([schedule.at(float(tk)) for tk in t])
    clean = first_order(t, x_star, x0_m, tau_s)
    x = clean + rng.uniform(-noise_m, noise_m, t.size)
    return t, x, x_star, clean


def log_rows(t, x, x_star, rng):
    """Rows of a plausible rig: pressures of some kPa, a 50 g pull, integer stepper steps."""
    n = t.size
    P1 = 20e3 + 4e6 * (x - x[0]) + rng.normal(0, 30, n)
    P2 = 18e3 - 4e6 * (x - x[0]) + rng.normal(0, 30, n)
    F_tilde = -0.05 * 9.81 * (1 - np.exp(-t / 0.5)) + rng.normal(0, 0.01, n)
    F_hat = F_tilde - 0.002 * np.exp(-t / TAU_S)
    target1 = np.rint(1000 + 6e5 * x_star).astype(int)
    target2 = np.rint(1000 - 6e5 * x_star).astype(int)
    steps1 = np.rint(1000 + 6e5 * x).astype(int)
    steps2 = np.rint(1000 - 6e5 * x).astype(int)
    for k in range(n):
        yield {"t": t[k], "x": x[k], "xdot": 0.0 if k == 0 else (x[k] - x[k - 1]) / DT_S,
               "x_star": x_star[k], "P1": P1[k], "P2": P2[k], "F_hat": F_hat[k],
               "F_tilde": F_tilde[k], "U1": 1e-9, "U2": -1e-9,
               "steps1_target": int(target1[k]), "steps2_target": int(target2[k]),
               "steps1": int(steps1[k]), "steps2": int(steps2[k]), "period": DT_S,
               "compute": 2e-4, "p1_raw_dmbar": int(10132 + P1[k] / 10),
               "p2_raw_dmbar": int(10132 + P2[k] / 10), "millis1_ms": int(1000 * t[k]),
               "millis2_ms": int(1000 * t[k]) + 3}


def write_log(path, t, x, x_star, rng, *, close="completed", metadata=None):
    log = RunLog(path, metadata=metadata or {"rig": "synthetic first-order"})
    for row in log_rows(t, x, x_star, rng):
        log.write(row)
    if close:
        log.close(close)
    return log


@pytest.fixture(scope="module")
def _step_run(tmp_path_factory):
    """A 1 mm step held for 40 s, logged once (fsync per row is the slow part)."""
    rng = np.random.default_rng(20261213)
    t, x, x_star, clean = make_run(SetpointSchedule.constant(1e-3), 40.0, rng)
    path = tmp_path_factory.mktemp("step") / "step.csv"
    write_log(path, t, x, x_star, rng)
    return path, t, x, x_star, clean


@pytest.fixture
def step_log(tmp_path, _step_run):
    """The step run's log and sidecar, copied into this test's own folder."""
    src, *run = _step_run
    path = tmp_path / src.name
    shutil.copyfile(src, path)
    shutil.copyfile(sidecar_path(src), sidecar_path(path))
    return (path, *run)


def png_size(path):
    """``(width, height)`` of a PNG file, from its header (which must be a PNG's)."""
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR"
    return struct.unpack(">II", head[16:24])


def zero_row(log, **values):
    """A row for ``log`` (a RunLog of any number of pumps): every column 0 (integers in the
    step, clock and raw columns: ``steps<j>``, ``steps<j>_target``, ``millis<j>_ms``,
    ``p<j>_raw_dmbar``), then ``values``."""
    row = dict.fromkeys(log.columns, 0.0)
    for c in log.columns:
        if c.startswith(("steps", "millis")) or c.endswith("_raw_dmbar"):
            row[c] = 0
    row.update(values)
    return row
