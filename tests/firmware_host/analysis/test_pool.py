"""The one fan-out of independent runs: results in the jobs' order, each reported as it
arrives, in this process or on real worker processes."""

import os

import pytest

from bellowpair.firmware_host.analysis.pool import default_workers, run_jobs
from bellowpair.model.errors import ParameterError


def _square_and_pid(v):
    return v * v, os.getpid()


@pytest.mark.parametrize("workers", [1, pytest.param(2, marks=pytest.mark.subprocess)])
def test_results_in_order_each_reported(workers):
    seen = []
    out = run_jobs(_square_and_pid, range(7), workers=workers, on_done=seen.append)
    assert [r[0] for r in out] == [v * v for v in range(7)] and seen == out
    pids = {r[1] for r in out}
    assert (pids == {os.getpid()}) == (workers == 1)


def test_bad_worker_counts_are_refused():
    for bad in (0, 1.5, "2"):
        with pytest.raises(ParameterError, match="workers"):
            run_jobs(abs, [1], workers=bad)
    assert 1 <= default_workers() <= 2
