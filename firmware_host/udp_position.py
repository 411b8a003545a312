"""The emulator's position stream: one UDP datagram per tracker frame, on loopback or a LAN.

``bellowpair emulate`` runs the rig in its own process; the host (``bellowpair rig`` with
``position.source = "emulator"``) reads the payload position from this stream, as it reads
OptiTrack's from NatNet.

Datagram (little-endian, 32 bytes): ``b"BPPS"``, ``uint16`` version (1), ``uint16`` 0,
``uint64`` frame number, ``float64`` timestamp [s] (the emulator's clock), ``float64`` x [m].

:class:`UdpPositionPublisher` sends at a fixed rate from a thread; :class:`UdpPosition` is the
:class:`~.position.PositionSource` that receives it (a thread keeps the latest frame; bad
datagrams are counted, never used; a frame older than ``stale_after_s`` is stale).
"""

from __future__ import annotations

import math
import socket
import struct
import threading
import time

from bellowpair.model.validate import real

from .clock import MonotonicClock
from .position import PositionError, PositionSample, PositionUnavailable

__all__ = ["DATAGRAM", "MAGIC", "DEFAULT_PORT", "encode_position", "decode_position",
           "UdpPositionPublisher", "UdpPosition", "PositionStaleError"]

MAGIC = b"BPPS"
VERSION = 1
DATAGRAM = struct.Struct("<4sHHQdd")
#: The stream's default UDP port (NatNet uses 1510/1511).
DEFAULT_PORT = 1512


class PositionStaleError(PositionError):
    """The latest position frame is older than allowed."""


def encode_position(frame: int, t_s: float, x_m: float) -> bytes:
    """One datagram."""
    if not (math.isfinite(t_s) and math.isfinite(x_m)):
        raise ValueError(f"position datagram t_s = {t_s!r} s, x = {x_m!r} m: expected finite "
                         "numbers")
    return DATAGRAM.pack(MAGIC, VERSION, 0, int(frame), float(t_s), float(x_m))


def decode_position(data: bytes) -> tuple:
    """``(frame, t_s, x_m)`` from one datagram; ValueError saying what is wrong."""
    if len(data) != DATAGRAM.size:
        raise ValueError(f"position datagram of {len(data)} bytes: expected {DATAGRAM.size}")
    magic, version, _, frame, t_s, x_m = DATAGRAM.unpack(data)
    if magic != MAGIC or version != VERSION:
        raise ValueError(f"position datagram starts {data[:6]!r}: expected {MAGIC!r} "
                         f"version {VERSION}")
    if not (math.isfinite(t_s) and math.isfinite(x_m)):
        raise ValueError(f"position datagram with t_s = {t_s!r} s, x = {x_m!r} m: expected "
                         "finite numbers")
    return frame, t_s, x_m


class UdpPositionPublisher:
    """Sends ``read_fn() -> (t_s, x_m)`` as datagrams to ``address:port`` at ``rate_hz``.

    Parameters
    ----------
    read_fn : callable
        The position channel (e.g. :meth:`~.emulator.pty_rig.RigEmulator.position_m`).
    address : str
        Destination IPv4 address (``"127.0.0.1"``).
    port : int
    rate_hz : float
        Frames per second (OptiTrack in the experiments: 120).
    """

    def __init__(self, read_fn, address: str = "127.0.0.1", port: int = DEFAULT_PORT, *,
                 rate_hz: float = 120.0):
        if not (0 < rate_hz <= 10_000):
            raise ValueError(f"rate_hz = {rate_hz!r}: expected in (0, 10000] Hz")
        self._read = read_fn
        self.destination = (str(address), int(port))
        self.period_s = 1.0 / float(rate_hz)
        self.frames = 0
        self.errors = 0
        self._stop = threading.Event()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._thread = threading.Thread(target=self._run, name="position-publisher",
                                        daemon=True)

    def start(self) -> "UdpPositionPublisher":
        self._thread.start()
        return self

    def close(self, timeout_s: float = 1.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)
        self._sock.close()

    def __enter__(self) -> "UdpPositionPublisher":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                t_s, x_m = self._read()
                self._sock.sendto(encode_position(self.frames + 1, t_s, x_m), self.destination)
                self.frames += 1
            except (OSError, ValueError):
                self.errors += 1  # a full socket buffer or a stopped physics: skip a frame
            next_t = max(next_t + self.period_s, time.monotonic())
            self._stop.wait(max(0.0, next_t - time.monotonic()))


class UdpPosition:
    """The emulator's position stream as a :class:`~.position.PositionSource`.

    Parameters
    ----------
    address : str
        Local IPv4 address to bind (``"127.0.0.1"``; ``"0.0.0.0"`` for any).
    port : int
    stale_after_s : float
        A frame received longer ago than this is stale (``read`` raises) [s], > 0.
    clock : Clock
        For ``received_s`` and staleness (default: real time).
    sender : str, optional
        Accept datagrams from this IPv4 address only (the emulator's host); others are
        counted as malformed (a stray second emulator must not steer the loop).

    Attributes
    ----------
    frames, malformed : int
        Frames accepted, datagrams refused.
    last_malformed : str or None
        Why the last datagram was refused.
    """

    def __init__(self, address: str = "127.0.0.1", port: int = DEFAULT_PORT, *,
                 stale_after_s: float = 0.1, clock=None, sender: str | None = None):
        stale_after_s = real("stale_after_s", stale_after_s, lambda s: s > 0, "> 0 s")
        self.clock = clock if clock is not None else MonotonicClock()
        self.stale_after_s = stale_after_s
        self.sender = sender
        self.name = f"emulator stream udp://{address}:{port}"
        self.frames = 0
        self.malformed = 0
        self.last_malformed: str | None = None
        self._latest: PositionSample | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((address, int(port)))
        except OSError as exc:
            self._sock.close()
            raise PositionError(f"cannot bind {address}:{port}: {exc}",
                                source=self.name) from exc
        self._sock.settimeout(0.05)  # the receive thread checks for close() this often
        self._thread = threading.Thread(target=self._run, name="position-receiver",
                                        daemon=True)
        self._thread.start()

    def __repr__(self) -> str:
        return f"UdpPosition({self.name!r}, frames={self.frames})"

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, (host, _) = self._sock.recvfrom(64)
            except TimeoutError:
                continue
            except OSError:
                return  # closed
            if self.sender is not None and host != self.sender:
                self.malformed += 1
                self.last_malformed = f"a datagram from {host}, not from {self.sender}"
                continue
            try:
                frame, t_s, x_m = decode_position(data)
            except ValueError as exc:
                self.malformed += 1
                self.last_malformed = str(exc)
                continue
            sample = PositionSample(t_s, x_m, self.clock.now(), frame)
            with self._lock:
                if self._latest is None or t_s > self._latest.t_s:
                    self._latest = sample
                    self.frames += 1

    def read(self) -> PositionSample:
        with self._lock:
            sample = self._latest
        if sample is None:
            raise PositionUnavailable("no position frame received yet", source=self.name)
        age = self.clock.now() - sample.received_s
        if age > self.stale_after_s:
            raise PositionStaleError(f"the latest frame ({sample.frame}) is {age:.3f} s old "
                                     f"(limit {self.stale_after_s:g} s)", source=self.name)
        return sample

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(1.0)
        self._sock.close()
