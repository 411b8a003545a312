"""Independent emulator runs, in this process or on a process pool: the one place the
analyses (:mod:`.experiments`, :mod:`.sampled_check`) fan their runs out."""

from __future__ import annotations

import concurrent.futures
import os

from bellowpair.model.validate import integer

__all__ = ["default_workers", "run_jobs"]


def default_workers() -> int:
    """2 processes, or 1 on a one-core machine."""
    return min(2, os.cpu_count() or 1)


def run_jobs(fn, jobs, *, workers: int, on_done=None) -> list:
    """``[fn(job) for job in jobs]``, in order: in this process for ``workers == 1``, else
    on a pool of ``workers`` processes (``fn`` and the jobs must pickle).  ``on_done`` is
    called with each result as it arrives, in order."""
    workers = integer("workers", workers, lambda v: v >= 1, "an integer >= 1")
    results = []
    if workers == 1:
        for job in jobs:
            results.append(fn(job))
            if on_done is not None:
                on_done(results[-1])
        return results
    with concurrent.futures.ProcessPoolExecutor(max_workers=workers) as pool:
        for done in pool.map(fn, jobs):
            results.append(done)
            if on_done is not None:
                on_done(done)
    return results
