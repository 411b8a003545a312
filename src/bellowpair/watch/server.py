"""Serve the live page of a run log (:mod:`.page`) with Bokeh's server.

:func:`serve` binds to loopback by default (``127.0.0.1``): the page is read-only, but a
run's log is nobody else's business; another address is the caller's explicit choice.
BokehJS comes from the installed ``bokeh`` wheel (nothing is fetched from the internet).
"""

from __future__ import annotations

import functools
import logging
import os
import sys
from pathlib import Path

from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import integer

from .page import BAND_MM, PAGE_RATE_HZ, UPDATE_PERIOD_MS, WINDOW_ROWS, make_document

__all__ = ["DEFAULT_PORT", "LOOPBACK", "serve", "start_server", "WatchProcess"]

#: Bokeh's own default port.
DEFAULT_PORT = 5006
LOOPBACK = "127.0.0.1"


def start_server(log_path, *, host: str = LOOPBACK, port: int = DEFAULT_PORT,
                 band_mm: float = BAND_MM, replay_speed: float | None = None,
                 window_rows: int = WINDOW_ROWS, update_ms: int = UPDATE_PERIOD_MS,
                 page_rate_hz: float | None = PAGE_RATE_HZ):
    """A started :class:`bokeh.server.server.Server` for ``log_path`` (``port`` 0: a free
    one; the server's ``port`` says which).  The caller runs its ``io_loop``.

    Raises
    ------
    ParameterError
        A port outside 0-65535, or one that cannot be bound (in use), naming it.
    """
    from bokeh.application import Application
    from bokeh.application.handlers.function import FunctionHandler
    from bokeh.server.server import Server

    port = integer("watch --port", port, lambda p: 0 <= p <= 65535, "in [0, 65535]")
    if port == 0:  # a free one, known before the server is made: its origins name it
        port = _free_port(host)
    app = Application(FunctionHandler(functools.partial(
        make_document, log_path=Path(log_path), band_mm=band_mm, replay_speed=replay_speed,
        window_rows=window_rows, update_ms=update_ms, page_rate_hz=page_rate_hz)))
    try:
        server = Server({"/": app}, address=host, port=port,
                        allow_websocket_origin=[f"{host}:{port}", f"localhost:{port}",
                                                f"{LOOPBACK}:{port}"],
                        num_procs=1)
    except OSError as exc:
        raise ParameterError("watch --port", port, f"a free port on {host} ({exc.strerror})")
    server.start()
    return server


#: How much the page's processes lower their scheduling priority (``nice``) where they
#: cannot be put in ``SCHED_IDLE`` (see :func:`lower_priority`).
NICENESS = 10


def lower_priority(pid: int = 0) -> str:
    """Put every thread of process ``pid`` (0: this one) below the loop: Linux's
    ``SCHED_IDLE`` (the thread runs only when no thread of normal priority wants the CPU,
    and a waking loop preempts it at once; needs no privilege), else ``nice`` +
    :data:`NICENESS`.  Threads and processes started later inherit it.  Returns what it
    did: ``"idle"``, ``"nice"`` or ``"none"`` (not permitted, or not POSIX: the page still
    works)."""
    try:
        tids = [int(t.name) for t in Path(f"/proc/{pid or os.getpid()}/task").iterdir()]
    except (OSError, ValueError):
        tids = [pid]
    done = "none"
    for tid in tids:
        try:
            os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid)
                                                     + NICENESS))
            done = "nice" if done == "none" else done
        except (OSError, AttributeError):
            pass
        try:
            os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))
            done = "idle"
        except (OSError, AttributeError):
            pass
    return done


def _free_port(host: str) -> int:
    import socket

    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def serve(log_path, *, host: str = LOOPBACK, port: int = DEFAULT_PORT, out=sys.stdout,
          **options) -> None:
    """Serve the page until Ctrl-C; print its address first (one line, ``watch: URL``).
    The process lowers its own priority first (:func:`lower_priority`): on the rig's
    machine the loop comes first."""
    lower_priority()
    logging.getLogger("bokeh").setLevel(logging.WARNING)
    logging.getLogger("tornado").setLevel(logging.WARNING)
    server = start_server(log_path, host=host, port=port, **options)
    print(f"watch: http://{host}:{server.port}/ ({log_path}; read-only; Ctrl-C to stop)",
          file=out, flush=True)
    try:
        server.io_loop.start()
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()


class WatchProcess:
    """``bellowpair watch LOG`` in a child process (another interpreter: the page's work
    never runs in the loop's).  :meth:`start` returns the page's address; :meth:`stop`
    ends it (bounded).  ``page_rate_hz``: the page's (None: every row)."""

    def __init__(self, log_path, *, port: int = 0, host: str = LOOPBACK,
                 page_rate_hz: float | None = PAGE_RATE_HZ):
        self.log_path, self.port, self.host = Path(log_path), int(port), host
        self.page_rate_hz = page_rate_hz
        self.proc = None
        self.url: str | None = None

    def start(self) -> str:
        import subprocess

        self.proc = subprocess.Popen(
            [sys.executable, "-m", "bellowpair.cli", "watch", str(self.log_path), "--port",
             str(self.port), "--host", self.host, "--page-rate-hz",
             repr(float(self.page_rate_hz or 0.0))], stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if not line.startswith("watch: "):
            self.stop()
            raise RuntimeError(f"the live page did not start (exit {self.proc.returncode})")
        self.url = line.split()[1]
        return self.url

    def stop(self) -> None:
        import subprocess

        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc.stdout is not None:
            self.proc.stdout.close()
