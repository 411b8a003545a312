"""watch.server: the page's processes below the loop (every thread, inherited by what they
start later); the server on loopback is tested in test_page.py."""

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bellowpair.watch.server import lower_priority

_CHILD = """
import os, sys, threading, time
threading.Thread(target=time.sleep, args=(30,), daemon=True).start()
sys.stdout.write("ready\\n"); sys.stdout.flush()
sys.stdin.readline()
threading.Thread(target=time.sleep, args=(30,), daemon=True).start()
pid = os.fork()
if pid == 0:
    time.sleep(30); os._exit(0)
sys.stdout.write(f"{pid}\\n"); sys.stdout.flush()
time.sleep(30)
"""


def _threads(pid):
    return [int(t.name) for t in Path(f"/proc/{pid}/task").iterdir()]


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="Linux's SCHED_IDLE only")
def test_every_thread_goes_to_sched_idle_and_what_it_starts_later_inherits_it():
    child = subprocess.Popen([sys.executable, "-c", _CHILD], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    grandchild = None
    try:
        assert child.stdout.readline() == "ready\n"
        before = _threads(child.pid)
        assert len(before) == 2
        assert all(os.sched_getscheduler(t) == os.SCHED_OTHER for t in before)
        assert lower_priority(child.pid) == "idle"
        child.stdin.write("go\n")
        child.stdin.flush()
        grandchild = int(child.stdout.readline())
        time.sleep(0.2)
        after = _threads(child.pid) + _threads(grandchild)
        assert len(after) >= 4  # the threads from before, one thread and a process after
        assert all(os.sched_getscheduler(t) == os.SCHED_IDLE for t in after)
    finally:
        for pid in filter(None, (grandchild,)):
            try:
                os.kill(pid, 9)
            except ProcessLookupError:
                pass
        child.kill()
        child.wait()
