"""Helpers shared by the tests that talk to an emulated pump through a real pty."""

import re
import time


def read_until(port, pattern, timeout_s=3.0):
    """Read from a pyserial ``port`` until ``pattern`` (a regex on bytes) is in what was read;
    return it all, or fail after ``timeout_s``."""
    data = b""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        data += port.read(port.in_waiting or 1)
        if re.search(pattern, data):
            return data
    raise AssertionError(f"{pattern!r} not seen within {timeout_s} s: got {data!r}")
