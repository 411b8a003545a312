"""Serve the live page of a run log (:mod:`.page`) over HTTP, with the standard library.

:func:`serve` binds to loopback by default (``127.0.0.1``): the page is read-only, but a
run's log is nobody else's business; another address is the caller's explicit choice.
What the browser loads comes from the package (``static/``: the page's script and uPlot):
nothing is fetched from the internet.  The requests: ``/`` (the page, with a new
session), ``/static/NAME`` (the files), ``/events?session=ID`` (that page's news as
server-sent events, JSON: :meth:`.page.PageSession.poll`, sent only when there is
something new) and ``/session`` (a new session, for a page whose stream broke: it draws
the log again from its start).  A session whose stream has not opened within
:data:`SESSION_IDLE_S` is forgotten, and one whose stream has ended.
"""

from __future__ import annotations

import json
import logging
import os
import secrets
import socket
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import integer

from .page import (BAND_MM, PAGE_RATE_HZ, UPDATE_PERIOD_MS, WINDOW_ROWS, PageSession,
                   page_html)

__all__ = ["DEFAULT_PORT", "LOOPBACK", "PageServer", "serve", "start_server", "WatchProcess"]

#: The page's port unless told (the one the page has always had).
DEFAULT_PORT = 5006
LOOPBACK = "127.0.0.1"
#: A session whose page has not opened its stream for this long is forgotten [s].
SESSION_IDLE_S = 60.0
#: With nothing new, a stream says it is still there this often [s] (a page that has gone
#: is noticed when the write fails).
HEARTBEAT_S = 10.0
#: The most pages served at once (the oldest is forgotten first).
MAX_SESSIONS = 32

_STATIC = Path(__file__).resolve().parent / "static"
_TYPES = {".js": "text/javascript; charset=utf-8", ".css": "text/css; charset=utf-8"}


class PageServer(ThreadingHTTPServer):
    """The page's HTTP server (one thread per request); :attr:`port` is the bound port.
    The caller runs :meth:`serve_forever` and ends it with :meth:`stop`."""

    daemon_threads = True
    allow_reuse_address = False  # a port in use is an error, not shared

    def __init__(self, log_path, host: str, port: int, *, band_mm: float, replay_speed,
                 window_rows: int, update_ms: int, page_rate_hz):
        self.log_path = Path(log_path)
        self.options = {"band_mm": band_mm, "replay_speed": replay_speed,
                        "page_rate_hz": page_rate_hz}
        self.page_options = {"band_mm": band_mm, "window_rows": window_rows,
                             "update_ms": update_ms}
        self.sessions: dict = {}
        self._streaming: set = set()
        self._lock = threading.Lock()
        #: Set by :meth:`stop`: every stream ends.
        self.stopping = threading.Event()
        if ":" in host:  # an IPv6 address (``::1``)
            self.address_family = socket.AF_INET6
        super().__init__((host, port), _Handler)
        self.address, self.port = host, self.server_address[1]

    def new_session(self) -> str:
        """A new page's session id (the page's stream claims it)."""
        sid = secrets.token_hex(8)
        with self._lock:
            self._forget_idle()
            while len(self.sessions) >= MAX_SESSIONS:
                oldest = min(self.sessions, key=lambda k: self.sessions[k].last_seen)
                del self.sessions[oldest]
            self.sessions[sid] = PageSession(self.log_path, **self.options)
        return sid

    def claim(self, sid: str) -> PageSession | None:
        """The session ``sid`` for its page's stream; None if this server does not know it
        or another stream has it (one stream per session)."""
        with self._lock:
            self._forget_idle()
            session = self.sessions.get(sid)
            if session is None or sid in self._streaming:
                return None
            self._streaming.add(sid)
            return session

    def release(self, sid: str) -> None:
        """The stream of ``sid`` has ended: forget the session (a page that comes back
        takes a new one and draws the log again from its start)."""
        with self._lock:
            self._streaming.discard(sid)
            self.sessions.pop(sid, None)

    def _forget_idle(self) -> None:
        now = time.monotonic()
        for sid in [k for k, s in self.sessions.items()
                    if k not in self._streaming and now - s.last_seen > SESSION_IDLE_S]:
            del self.sessions[sid]

    def stop(self) -> None:
        """End the pages' streams and :meth:`serve_forever` (if running); close the
        socket."""
        self.stopping.set()
        if getattr(self, "_serving", False):
            self.shutdown()
        self.server_close()

    def serve_forever(self, poll_interval: float = 0.5) -> None:
        self._serving = True
        try:
            super().serve_forever(poll_interval)
        finally:
            self._serving = False


class _Handler(BaseHTTPRequestHandler):
    server: PageServer
    protocol_version = "HTTP/1.1"

    def do_GET(self) -> None:  # noqa: N802 (the standard library's name)
        url = urlsplit(self.path)
        if url.path == "/":
            body = page_html(self.server.log_path, session=self.server.new_session(),
                             **self.server.page_options).encode()
            self._send(200, "text/html; charset=utf-8", body)
        elif url.path == "/session":  # a page whose stream broke: a new session
            body = json.dumps({"session": self.server.new_session()}).encode()
            self._send(200, "application/json", body)
        elif url.path == "/events":
            self._stream(parse_qs(url.query).get("session", [""])[0])
        elif url.path == "/favicon.ico":  # none: said, so the browser does not complain
            self._send(204, "text/plain; charset=utf-8", b"")
        elif url.path.startswith("/static/"):
            name = url.path[len("/static/"):]
            path = _STATIC / name
            if "/" in name or path.suffix not in _TYPES or not path.is_file():
                self._send(404, "text/plain; charset=utf-8", b"not found")
            else:
                self._send(200, _TYPES[path.suffix], path.read_bytes(), cache=True)
        else:
            self._send(404, "text/plain; charset=utf-8", b"not found")

    def _stream(self, sid: str) -> None:
        """The page's news as server-sent events: every :data:`UPDATE_PERIOD_MS` (the
        page's ``update_ms``) the session is asked, and an event goes out only when there
        is something new; a comment line every :data:`HEARTBEAT_S` otherwise, so a page
        that has gone is noticed.  The stream ends when the page goes or the server
        stops."""
        server = self.server
        session = server.claim(sid)
        if session is None:
            self._send(410, "text/plain; charset=utf-8", b"unknown or busy session")
            return
        self.close_connection = True  # the stream has no length: it ends the connection
        try:
            self.send_response(200)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.flush()
            period_s = server.page_options["update_ms"] / 1e3
            last_write = time.monotonic()
            while not server.stopping.is_set():
                news = session.poll()
                if news is not None:
                    data = json.dumps(news, allow_nan=False, separators=(",", ":"))
                    line = b"data: " + data.encode() + b"\n\n"
                elif time.monotonic() - last_write >= HEARTBEAT_S:
                    line = b": still here\n\n"
                else:
                    line = None
                if line is not None:
                    self.wfile.write(line)
                    self.wfile.flush()
                    last_write = time.monotonic()
                server.stopping.wait(period_s)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the page has gone
        finally:
            server.release(sid)

    def _send(self, code: int, ctype: str, body: bytes, *, cache: bool = False) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "max-age=3600" if cache else "no-store")
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, format, *args) -> None:  # noqa: A002 (the standard library's)
        logging.getLogger("bellowpair.watch").debug(format, *args)


def start_server(log_path, *, host: str = LOOPBACK, port: int = DEFAULT_PORT,
                 band_mm: float = BAND_MM, replay_speed: float | None = None,
                 window_rows: int = WINDOW_ROWS, update_ms: int = UPDATE_PERIOD_MS,
                 page_rate_hz: float | None = PAGE_RATE_HZ) -> PageServer:
    """A bound :class:`PageServer` for ``log_path`` (``port`` 0: a free one; its ``port``
    says which).  The caller runs its ``serve_forever``.

    Raises
    ------
    ParameterError
        A port outside 0-65535, or one that cannot be bound (in use), naming it.
    """
    port = integer("watch --port", port, lambda p: 0 <= p <= 65535, "in [0, 65535]")
    try:
        return PageServer(log_path, host, port, band_mm=band_mm, replay_speed=replay_speed,
                          window_rows=window_rows, update_ms=update_ms,
                          page_rate_hz=page_rate_hz)
    except OSError as exc:
        raise ParameterError("watch --port", port, f"a free port on {host} ({exc.strerror})")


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


def serve(log_path, *, host: str = LOOPBACK, port: int = DEFAULT_PORT, out=sys.stdout,
          **options) -> None:
    """Serve the page until Ctrl-C; print its address first (one line, ``watch: URL``).
    The process lowers its own priority first (:func:`lower_priority`): on the rig's
    machine the loop comes first."""
    lower_priority()
    server = start_server(log_path, host=host, port=port, **options)
    print(f"watch: http://{host}:{server.port}/ ({log_path}; read-only; Ctrl-C to stop)",
          file=out, flush=True)
    try:
        server.serve_forever()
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
