"""cli.progress: a bar on a terminal, nothing otherwise; the long commands draw it under a
real pseudo-terminal and keep a piped run's output clean."""

import fcntl
import io
import os
import pty
import struct
import subprocess
import sys
import termios
from pathlib import Path

from bellowpair.cli.progress import Progress

EXE = Path(sys.executable).parent / "bellowpair"


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_no_terminal_no_bar(capsys):
    stream = io.StringIO()
    with Progress("experiments", "run", stream=stream) as bar:
        bar(0, 3)
        bar(3, 3)
        bar.write("a run: completed")
    assert stream.getvalue() == ""
    assert capsys.readouterr().out == "a run: completed\n"


def test_a_terminal_gets_the_bar_with_its_counts():
    stream = _Terminal()
    with Progress("experiments", "run", stream=stream) as bar:
        bar(0, 4)
        bar(4, 4)  # the last one is always drawn
    text = stream.getvalue()
    assert "experiments:" in text and "4/4" in text and "100%" in text


def _run_on_a_terminal(args):
    """``args`` with stderr on a real pty (80 columns); ``(exit status, what the pty got,
    stdout)``."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=slave)
    os.close(slave)
    seen = b""
    while True:
        try:
            chunk = os.read(master, 4096)
        except OSError:  # EIO: the child closed its side
            break
        if not chunk:
            break
        seen += chunk
    out = proc.stdout.read()
    proc.wait()
    os.close(master)
    return proc.returncode, seen.decode(errors="replace"), out.decode()


def test_calibrate_draws_a_bar_on_a_terminal_and_none_into_a_pipe(tmp_path):
    args = [str(EXE), "calibrate", "--out", str(tmp_path / "table.json"), "--overwrite"]
    status, terminal, out = _run_on_a_terminal(args)
    assert status == 0, terminal
    assert "calibrate:" in terminal and "%|" in terminal and "/85.0" in terminal
    assert "wrote" in out and "%|" not in out  # the results on stdout, the bar apart
    piped = subprocess.run(args, capture_output=True, text=True)
    assert piped.returncode == 0
    assert "%|" not in piped.stderr and "calibrate:" not in piped.stderr
