"""firmware_host.natnet_source against a fake Motive on loopback: real UDP sockets, the real
natnet 0.3.0 client (its connect handshake and its frame parser), NatNet packets built
byte for byte here from the NatNet format.

The encoder follows NaturalPoint's own depacketization samples (PacketClient.cpp of NatNet
SDK 3.1 and the SDK 4.x NatNetClient.py), not the natnet package's parser: little-endian;
a 4-byte header (uint16 message id, uint16 payload bytes); a frame of data is the frame
number, then the marker sets, legacy unlabeled markers, rigid bodies, skeletons, assets
(4.1+), labeled markers, force plates and devices, each a count (and from 4.1 a byte size)
and its items, then the suffix: software latency (before 3.0), timecode and sub-frame,
timestamp (double from 2.7), three uint64 hi-res stamps (3.0+), precision timestamp
seconds and fraction (4.x), int16 frame params, and (PacketClient 3.1) an end-of-data tag.
"""

from __future__ import annotations

import collections
import math
import re
import socket
import struct
import threading
import time
from dataclasses import dataclass

import pytest
from natnet import DataFrame, NatNetClient, Version
from natnet.packet_buffer import PacketBuffer

from bellowpair.firmware_host.clock import MonotonicClock
from bellowpair.firmware_host.config import PositionConfig
from bellowpair.firmware_host.natnet_source import (KEEPALIVE_PERIOD_S, NatNetPosition,
                                                    PositionStale)
from bellowpair.firmware_host.position import (PositionError, PositionSource,
                                               PositionUnavailable)
from bellowpair.model.errors import ParameterError

LOOPBACK = "127.0.0.1"
GROUP = "239.255.42.99"
NAT_CONNECT, NAT_SERVERINFO, NAT_FRAMEOFDATA, NAT_KEEPALIVE = 0, 1, 7, 10
WAIT_S = 3.0  # bound on every wait for the receiver; generous, the machine may be loaded
FRESH_S = 10.0  # stale_after_s where staleness is not under test (the largest allowed)


# ------------------------------------------------------------------------ NatNet encoder

@dataclass(frozen=True)
class Body:
    id: int
    pos: tuple
    rot: tuple = (0.0, 0.0, 0.0, 1.0)
    tracking_valid: bool = True


@dataclass(frozen=True)
class Marker:
    id: int
    pos: tuple
    size: float = 0.012
    occluded: bool = False


def f32(value: float) -> float:
    """``value`` as the stream carries it (float32)."""
    return struct.unpack("<f", struct.pack("<f", value))[0]


def _section(version, items: list) -> bytes:
    body = b"".join(items)
    size = struct.pack("<i", len(body)) if version >= (4, 1) else b""
    return struct.pack("<i", len(items)) + size + body


def _body(version, rb: Body) -> bytes:
    out = struct.pack("<i3f4f", rb.id, *rb.pos, *rb.rot)
    if version < (3, 0):
        out += struct.pack("<i", 0)  # its markers (moved to the model definitions in 3.0)
    out += struct.pack("<f", 0.0002)  # mean marker error
    if version >= (2, 6):
        out += struct.pack("<h", 0x01 if rb.tracking_valid else 0x00)
    return out


def _marker(version, m: Marker) -> bytes:
    out = struct.pack("<i3ff", m.id, *m.pos, m.size)
    if version >= (2, 6):
        out += struct.pack("<h", (0x01 if m.occluded else 0x00) | 0x02)  # + point cloud solved
    if version >= (3, 0):
        out += struct.pack("<f", 0.0001)  # residual
    return out


def frame_payload(version, number: int, timestamp_s: float, *, bodies=(), markers=(),
                  devices: list | None = None) -> bytes:
    """A frame of data's payload (no header) in NatNet ``version`` (a tuple)."""
    v = tuple(version[:2])
    out = struct.pack("<i", number)
    out += _section(v, [b"all\0" + struct.pack("<i", len(markers))
                        + b"".join(struct.pack("<3f", *m.pos) for m in markers)])
    out += _section(v, [])  # legacy unlabeled markers
    out += _section(v, [_body(v, rb) for rb in bodies])
    if v >= (2, 1):
        out += _section(v, [])  # skeletons
    if v >= (4, 1):
        out += _section(v, [])  # assets
    if v >= (2, 3):
        out += _section(v, [_marker(v, m) for m in markers])
    if v >= (2, 9):
        out += _section(v, [])  # force plates
    if v >= (2, 11):
        out += _section(v, devices or [])
    if v < (3, 0):
        out += struct.pack("<f", 0.004)  # software latency
    out += struct.pack("<II", 0x0A0B0C0D, 0)  # timecode, sub-frame
    out += struct.pack("<d" if v >= (2, 7) else "<f", timestamp_s)
    if v >= (3, 0):
        out += struct.pack("<QQQ", 10_000, 10_500, 11_000)  # hi-res stamps
    if v >= (4, 0):
        out += struct.pack("<II", 1_700_000_000, 123_456)  # precision timestamp
    out += struct.pack("<h", 0)  # frame params
    if v < (4, 0):
        out += struct.pack("<i", 0)  # end-of-data tag
    return out


def packet(message_id: int, payload: bytes) -> bytes:
    return struct.pack("<HH", message_id, len(payload)) + payload


def frame(version, number, timestamp_s, **kwargs) -> bytes:
    return packet(NAT_FRAMEOFDATA, frame_payload(version, number, timestamp_s, **kwargs))


def server_info(version, app: str = "Motive") -> bytes:
    return packet(NAT_SERVERINFO, app.encode().ljust(256, b"\0") + bytes((3, 1, 0, 0))
                  + bytes(version))


# ------------------------------------------------------------------------ a fake Motive

class FakeMotive:
    """Motive's two sockets on loopback: answers NAT_CONNECT with NAT_SERVERINFO on the
    command port, counts every request, and sends frames (unicast: to the address the
    client connected from; multicast: to the group and data port)."""

    def __init__(self, version=(3, 1, 0, 0), *, reply: bool = True,
                 multicast_port: int | None = None):
        self.version = tuple(version)
        self.reply = reply
        self.multicast_port = multicast_port
        self.cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.cmd.bind((LOOPBACK, 0))
        self.cmd.settimeout(0.02)
        self.command_port = self.cmd.getsockname()[1]
        self.data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if multicast_port is not None:
            self.data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF,
                                 socket.inet_aton(LOOPBACK))
            self.data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        self.requests = collections.Counter()
        self.client_addr = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="fake-motive", daemon=True)
        self._thread.start()

    def _serve(self):
        while not self._stop.is_set():
            try:
                data, addr = self.cmd.recvfrom(65536)
            except socket.timeout:
                continue
            message_id = struct.unpack_from("<H", data)[0]
            self.requests[message_id] += 1
            if message_id == NAT_CONNECT:
                self.client_addr = addr
                if self.reply:
                    self.cmd.sendto(server_info(self.version), addr)

    def send(self, datagram: bytes) -> None:
        if self.multicast_port is not None:
            self.data.sendto(datagram, (GROUP, self.multicast_port))
        else:
            assert self.client_addr is not None, "no client has connected"
            self.data.sendto(datagram, self.client_addr)

    def close(self):
        self._stop.set()
        self._thread.join(2.0)
        self.cmd.close()
        self.data.close()


class ManualClock:
    """The loop's clock, set by the test (the receiver stamps arrivals with it)."""

    def __init__(self, t_s: float = 0.0):
        self.t_s = t_s

    def now(self) -> float:
        return self.t_s

    def sleep_until(self, t_s: float) -> None:
        self.t_s = max(self.t_s, t_s)


def wait_until(predicate, what: str, timeout_s: float = WAIT_S):
    end = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.001)


def port_is_free(addr: str, port: int) -> bool:
    """Binding without SO_REUSEADDR fails on Linux while any socket holds the port."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.bind((addr, port))
        return True
    except OSError:
        return False
    finally:
        probe.close()


def loopback_multicast_works() -> bool:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rx.bind((GROUP, 0))
        rx.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                      socket.inet_aton(GROUP) + socket.inet_aton(LOOPBACK))
        rx.settimeout(0.5)
        tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(LOOPBACK))
        tx.sendto(b"probe", (GROUP, rx.getsockname()[1]))
        return rx.recvfrom(16)[0] == b"probe"
    except OSError:
        return False
    finally:
        rx.close()
        tx.close()


def free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.fixture
def motive():
    """Make fake Motives; at the end close them, and every source the test left open, and
    check that no receiver thread is left."""
    made = []

    def make(version=(3, 1, 0, 0), **kwargs):
        m = FakeMotive(version, **kwargs)
        made.append(m)
        return m

    yield make
    for m in made:
        m.close()
    leftover = [t for t in threading.enumerate() if t.name.startswith("natnet-position")]
    assert not leftover, f"receiver threads left running: {leftover}"


@pytest.fixture
def sources():
    opened = []

    def make(server: FakeMotive, **kwargs):
        if "config" in kwargs:
            src = NatNetPosition(kwargs.pop("config"), command_port=server.command_port,
                                 **kwargs)
        else:
            kwargs.setdefault("stale_after_s", FRESH_S)
            kwargs.setdefault("server_address", LOOPBACK)
            kwargs.setdefault("local_address", LOOPBACK)
            src = NatNetPosition(command_port=server.command_port, **kwargs)
        opened.append(src)
        return src

    yield make
    for src in opened:
        src.close()


def deliver(server: FakeMotive, src: NatNetPosition, datagram: bytes, *, malformed=False):
    """Send one datagram and wait until the source has taken it in."""
    before = src.malformed_count if malformed else src.frames_received + src.out_of_order_count
    server.send(datagram)
    if malformed:
        wait_until(lambda: src.malformed_count > before, "the malformed datagram")
    else:
        wait_until(lambda: src.frames_received + src.out_of_order_count > before, "the frame")


# ------------------------------------------------------------------------ the two modes

VERSIONS = [(3, 0, 0, 0), (3, 1, 0, 0), (4, 0, 0, 0), (4, 1, 0, 0), (4, 2, 0, 0)]


@pytest.mark.parametrize("version", VERSIONS, ids=lambda v: "natnet%d.%d" % v[:2])
def test_marker_distance_with_sign_and_offset(motive, sources, version):
    server = motive(version)
    clock = ManualClock(50.0)
    src = sources(server, marker_ids=(3, 7), sign=-1, zero_offset_mm=40.0, clock=clock)
    assert isinstance(src, PositionSource)
    assert src.protocol_version == version
    a, b = (0.0102, 0.2003, 0.0301), (0.0131, 0.2446, 0.0297)
    markers = [Marker(5, (1.0, 1.0, 1.0)), Marker(3, a),
               Marker((1 << 16) | 7, (9.0, 9.0, 9.0)),  # member 7 of asset 1: not marker 7
               Marker(7, b)]
    deliver(server, src, frame(version, 4242, 1234.5678901234, markers=markers))
    sample = src.read()
    distance = math.sqrt(sum((f32(p) - f32(q)) ** 2 for p, q in zip(a, b)))
    assert distance == pytest.approx(0.0444, abs=2e-4)  # the geometry above: ~44.4 mm
    # 1e-15 m: math.dist and this sum of squares may round differently (~1e-18 m apart)
    assert sample.x_m == pytest.approx(-(distance - 0.040), abs=1e-15)
    assert sample.t_s == 1234.5678901234
    assert sample.frame == 4242
    assert sample.received_s == 50.0


@pytest.mark.parametrize("axis, index", [("x", 0), ("y", 1), ("z", 2)])
def test_rigid_body_axis_from_config(motive, sources, axis, index):
    server = motive((4, 1, 0, 0))
    config = PositionConfig(source="natnet", server_address=LOOPBACK, local_address=LOOPBACK,
                            rigid_body_id=2, axis=axis, sign=1, zero_offset_mm=-10.0,
                            stale_after_s=FRESH_S)
    src = sources(server, config=config)
    pos = (0.125, -0.0203, 0.3301)
    deliver(server, src, frame((4, 1), 9, 3.25, bodies=[Body(1, (5.0, 6.0, 7.0)),
                                                         Body(2, pos)]))
    sample = src.read()
    assert sample.x_m == pytest.approx(f32(pos[index]) + 0.010, abs=1e-15)
    assert (sample.t_s, sample.frame) == (3.25, 9)


def test_timestamps_and_frame_numbers_pass_through(motive, sources):
    server = motive()
    clock = ManualClock(0.0)
    src = sources(server, rigid_body_id=1, axis="y", clock=clock)
    for n in range(5):
        clock.t_s = 700.0 + 0.013 * n  # the loop's clock, not Motive's
        t_s = 86_400.0 + n / 120.0
        deliver(server, src, frame((3, 1), 100_000 + n, t_s,
                                   bodies=[Body(1, (0.0, 0.001 * n, 0.0))]))
        sample = src.read()
        assert (sample.t_s, sample.frame, sample.received_s) == (t_s, 100_000 + n, clock.t_s)
        assert sample.x_m == f32(0.001 * n)


# ------------------------------------------------------------------------ unavailable

def test_unavailable_before_the_first_frame(motive, sources):
    server = motive()
    src = sources(server, marker_ids=(3, 7))
    assert src.running
    with pytest.raises(PositionUnavailable, match=r"position source natnet 127\.0\.0\.1 "
                       r"unicast: no frame of data received yet \(\d+\.\d{3} s after"):
        src.read()


def test_missing_ids_are_named_and_old_values_not_reused(motive, sources):
    server = motive()
    src = sources(server, marker_ids=(3, 7))
    deliver(server, src, frame((3, 1), 11, 1.0, markers=[Marker(3, (0, 0, 0)),
                                                         Marker(7, (0, 0.05, 0))]))
    assert src.read().frame == 11
    deliver(server, src, frame((3, 1), 12, 1.1, markers=[Marker(5, (0, 0, 0)),
                                                         Marker(3, (0, 0, 0))]))
    with pytest.raises(PositionUnavailable, match=r"marker 7 is not in frame 12 \(labeled "
                       r"markers in it: 3, 5\)"):
        src.read()
    deliver(server, src, frame((3, 1), 13, 1.2))
    with pytest.raises(PositionUnavailable, match=r"markers 3 and 7 are not in frame 13 "
                       r"\(labeled markers in it: none\)"):
        src.read()

    rb = sources(server, rigid_body_id=5, axis="z")
    deliver(server, rb, frame((3, 1), 14, 1.3, bodies=[Body(2, (0, 0, 0)),
                                                        Body(1, (0, 0, 0))]))
    with pytest.raises(PositionUnavailable, match=r"rigid body 5 is not in frame 14 \(rigid "
                       r"bodies in it: 1, 2\)"):
        rb.read()


def test_tracking_lost_occluded_duplicate_and_not_finite(motive, sources):
    server = motive()
    rb = sources(server, rigid_body_id=2, axis="x")
    deliver(server, rb, frame((3, 1), 20, 2.0, bodies=[Body(2, (0.1, 0, 0),
                                                             tracking_valid=False)]))
    with pytest.raises(PositionUnavailable, match=r"rigid body 2 is not tracked in frame 20 "
                       r"\(tracking_valid false: tracking lost\)"):
        rb.read()
    deliver(server, rb, frame((3, 1), 21, 2.1, bodies=[Body(2, (math.nan, 0, 0))]))
    with pytest.raises(PositionUnavailable, match=r"the rigid body 2 x in frame 21 is not "
                       r"finite \(nan m\)"):
        rb.read()
    deliver(server, rb, frame((3, 1), 22, 2.2, bodies=[Body(2, (0.1, 0, 0))] * 2))
    with pytest.raises(PositionUnavailable, match=r"rigid body 2 appears 2 times in frame 22"):
        rb.read()
    deliver(server, rb, frame((3, 1), 23, 2.3, bodies=[Body(2, (0.1, 0, 0))]))
    assert rb.read().x_m == f32(0.1)

    mk = sources(server, marker_ids=(3, 7))
    deliver(server, mk, frame((3, 1), 24, 2.4, markers=[Marker(3, (0, 0, 0)),
                                                         Marker(7, (0, 0, 0), occluded=True)]))
    with pytest.raises(PositionUnavailable, match=r"marker 7 is occluded in frame 24"):
        mk.read()


# ------------------------------------------------------------------------ staleness

def test_stale_after_the_stream_stops(motive, sources):
    """Real time: 120 Hz frames, then none; stale_after_s = 0.05 s."""
    server = motive()
    src = sources(server, rigid_body_id=1, axis="y", stale_after_s=0.05,
                  clock=MonotonicClock())
    stop = threading.Event()
    sent = []

    def stream():
        n = 0
        while not stop.is_set():
            server.send(frame((3, 1), n, n / 120.0, bodies=[Body(1, (0, 0.01, 0))]))
            sent.append(n)
            n += 1
            time.sleep(1 / 120.0)

    streamer = threading.Thread(target=stream, daemon=True)
    streamer.start()
    try:
        good = []

        def fresh_read():
            try:
                good.append(src.read())
            except (PositionStale, PositionUnavailable):  # not yet arrived, or late
                return False
            return True

        wait_until(fresh_read, "a fresh sample while streaming")
        assert good[-1].x_m == f32(0.01)
    finally:
        stop.set()
        streamer.join(2.0)
    wait_until(lambda: src.frames_received == len(sent), "the last frames")
    time.sleep(0.1)
    with pytest.raises(PositionStale, match=rf"stale: the latest frame \({sent[-1]}\) arrived "
                       r"0\.\d{3} s ago, more than stale_after_s = 0\.05 s") as info:
        src.read()
    assert info.value.age_s > 0.05 and info.value.limit_s == 0.05


def test_stale_limit_on_the_loop_clock(motive, sources):
    server = motive()
    clock = ManualClock(8.0)
    src = sources(server, rigid_body_id=1, axis="y", stale_after_s=0.0625, clock=clock)
    deliver(server, src, frame((3, 1), 1, 0.5, bodies=[Body(1, (0, 0.02, 0))]))
    clock.t_s = 8.0625  # exactly the limit (binary-exact values): not older than it
    assert src.read().received_s == 8.0
    clock.t_s = 8.07
    with pytest.raises(PositionStale, match=r"the latest frame \(1\) arrived 0\.070 s ago, "
                       r"more than stale_after_s = 0\.0625 s$"):
        src.read()


# ------------------------------------------------------------------------ malformed input

def test_malformed_datagrams_are_counted_and_the_stream_goes_on(motive, sources):
    server = motive()
    src = sources(server, marker_ids=(3, 7))
    v = (3, 1)
    deliver(server, src, frame(v, 1, 1.0, markers=[Marker(3, (0, 0, 0)),
                                                    Marker(7, (0, 0.01, 0))]))
    good = frame(v, 2, 2.0, markers=[Marker(3, (0, 0, 0)), Marker(7, (0, 0.02, 0))])
    huge = struct.pack("<iii", 1, 1, 50_000_000)  # device 1, 1 channel, 5e7 floats claimed
    cases = [
        (b"\x07", r"^1 bytes from 127\.0\.0\.1:\d+: shorter than the 4-byte NatNet header$"),
        (good[:4] + good[4:-3], r"^message id 7 from .*: the header says \d+ payload bytes, "
                                r"the datagram has \d+$"),
        (packet(0x1234, b"garbage!"), r"^message id 4660 \(12 bytes\) from .* is not a NatNet "
                                      r"server message$"),
        # cut after the marker set: natnet's struct.unpack_from finds no count to read
        (packet(7, good[4:44]), r"^a frame of data \(44 bytes\) from .* does not parse as "
                                r"NatNet 3\.1\.0\.0: error: unpack_from requires a buffer"),
        # cut inside the marker set's positions: the float array check
        (packet(7, good[4:40]), r"^a frame of data \(40 bytes\) from .* does not parse as "
                                r"NatNet 3\.1\.0\.0: ValueError: a float array of 3 values at "
                                r"byte 32 needs 12 bytes, the packet has 8 left$"),
        (frame(v, 3, math.inf), r"^frame 3 from .*: timestamp inf s is not finite$"),
        (frame(v, 4, 2.5, devices=[huge]), r"does not parse as NatNet 3\.1\.0\.0: ValueError: "
                                           r"a float array of 50000000 values at byte \d+ "
                                           r"needs 200000000 bytes, the packet has \d+ left$"),
    ]
    for n, (datagram, reason) in enumerate(cases, 1):
        deliver(server, src, datagram, malformed=True)
        assert src.malformed_count == n
        assert src.last_malformed is not None
        assert re.search(reason, src.last_malformed), src.last_malformed
        assert src.running
        assert src.read().frame == 1  # still the last good frame: none of these replaced it
    deliver(server, src, good)
    sample = src.read()
    assert (sample.frame, sample.x_m) == (2, f32(0.02))
    assert src.frames_received == 2 and src.malformed_count == len(cases)


def test_malformed_datagrams_do_not_make_the_source_fresh(motive, sources):
    server = motive()
    clock = ManualClock(0.0)
    src = sources(server, rigid_body_id=1, axis="y", stale_after_s=0.1, clock=clock)
    deliver(server, src, frame((3, 1), 1, 1.0, bodies=[Body(1, (0, 0.01, 0))]))
    clock.t_s = 0.05
    assert src.read().frame == 1
    clock.t_s = 0.5  # packets keep arriving, none of them a usable frame
    for _ in range(3):
        deliver(server, src, packet(7, b"\x01\x00\x00\x00"), malformed=True)
    with pytest.raises(PositionStale, match=r"arrived 0\.500 s ago, more than stale_after_s = "
                       r"0\.1 s; 3 malformed datagram\(s\), the last: a frame of data \(8 "
                       r"bytes\)"):
        src.read()


def test_out_of_order_and_duplicate_frames_are_ignored(motive, sources):
    server = motive()
    src = sources(server, rigid_body_id=1, axis="y")
    deliver(server, src, frame((3, 1), 10, 5.0, bodies=[Body(1, (0, 0.01, 0))]))
    deliver(server, src, frame((3, 1), 9, 4.99, bodies=[Body(1, (0, 0.09, 0))]))
    deliver(server, src, frame((3, 1), 10, 5.0, bodies=[Body(1, (0, 0.08, 0))]))
    assert src.out_of_order_count == 2 and src.frames_received == 1
    assert src.last_out_of_order == "frame 10 (t = 5.0 s) after frame 10 (t = 5.0 s)"
    sample = src.read()
    assert (sample.frame, sample.t_s, sample.x_m) == (10, 5.0, f32(0.01))


# ------------------------------------------------------------------------ life cycle

def test_close_stops_the_thread_and_frees_the_port(motive, sources):
    server = motive()
    src = sources(server, marker_ids=(3, 7))
    deliver(server, src, frame((3, 1), 1, 1.0, markers=[Marker(3, (0, 0, 0)),
                                                         Marker(7, (0, 0.01, 0))]))
    host, port = server.client_addr  # the client's command socket: the unicast stream's
    assert not port_is_free(host, port)
    src.close()
    assert not src.running
    assert not [t for t in threading.enumerate() if t.name.startswith("natnet-position")]
    assert port_is_free(host, port)
    src.close()  # idempotent
    with pytest.raises(PositionUnavailable, match=r"unicast: closed$"):
        src.read()
    with pytest.raises(PositionError, match=r"closed; make a new NatNetPosition"):
        src.start()


def test_deferred_start_and_context_manager(motive):
    server = motive()
    src = NatNetPosition(server_address=LOOPBACK, local_address=LOOPBACK, rigid_body_id=1,
                         axis="y", command_port=server.command_port, start=False)
    assert server.requests[NAT_CONNECT] == 0 and not src.running
    with pytest.raises(PositionUnavailable, match=r"not started: call start\(\)"):
        src.read()
    with src:
        assert src.running and server.requests[NAT_CONNECT] == 1
        assert src.start() is src and server.requests[NAT_CONNECT] == 1  # once
    assert not src.running


def test_unicast_sends_keepalives(motive, sources):
    server = motive()
    sources(server, rigid_body_id=1, axis="y")
    before = server.requests[NAT_KEEPALIVE]
    time.sleep(4 * KEEPALIVE_PERIOD_S)
    assert server.requests[NAT_KEEPALIVE] - before >= 2


@pytest.mark.skipif(not loopback_multicast_works(),
                    reason="this host does not deliver multicast on the loopback interface")
def test_multicast_stream_and_close_frees_the_data_port(motive, sources):
    data_port = free_port()
    server = motive((4, 1, 0, 0), multicast_port=data_port)
    src = sources(server, multicast=True, data_port=data_port, rigid_body_id=3, axis="z",
                  sign=-1)
    assert src.name == f"natnet 127.0.0.1 multicast {GROUP}:{data_port}"
    deliver(server, src, frame((4, 1), 77, 7.5, bodies=[Body(3, (0, 0, 0.0123))]))
    sample = src.read()
    assert (sample.frame, sample.t_s, sample.x_m) == (77, 7.5, -f32(0.0123))
    assert server.requests[NAT_KEEPALIVE] == 0  # multicast clients send none
    assert not port_is_free(GROUP, data_port)
    src.close()
    assert port_is_free(GROUP, data_port)


def test_connect_timeout_names_the_server_and_closes_the_sockets(motive):
    server = motive(reply=False)
    t0 = time.monotonic()
    with pytest.raises(PositionUnavailable, match=rf"no reply to the NatNet connect request "
                       rf"sent to 127\.0\.0\.1:{server.command_port} within 0\.3 s \(local "
                       r"address 127\.0\.0\.1, unicast\)"):
        NatNetPosition(server_address=LOOPBACK, local_address=LOOPBACK, rigid_body_id=1,
                       axis="y", command_port=server.command_port, connect_timeout_s=0.3)
    assert time.monotonic() - t0 >= 0.3
    assert server.requests[NAT_CONNECT] == 1
    assert port_is_free(*server.client_addr)


def test_a_pre_3_server_is_refused(motive):
    server = motive((2, 10, 0, 0))
    with pytest.raises(PositionError, match=r"server 'Motive' 3\.1\.0\.0 streams NatNet "
                       r"2\.10\.0\.0, which is not supported: NatNet 3\.x or 4\.x"):
        NatNetPosition(server_address=LOOPBACK, local_address=LOOPBACK, marker_ids=(1, 2),
                       command_port=server.command_port)
    assert port_is_free(*server.client_addr)


# ------------------------------------------------------------------------ the package itself

def _parse_with_natnet(datagram: bytes, version: Version) -> DataFrame:
    buffer = PacketBuffer(datagram)
    assert (buffer.read_uint16(), buffer.read_uint16()) == (7, len(datagram) - 4)
    return DataFrame.read_from_buffer(buffer, version)


def test_natnet_misreads_the_timestamp_of_pre_3_frames():
    """Why pre-3.0 servers are refused: natnet 0.3.0 skips the software-latency field of a
    NatNet 2.x frame suffix, so the timestamp comes from the wrong bytes.  (In 4.x it skips
    the precision timestamp, so the frame params it reports are wrong; the timestamp, read
    before, is right.)"""
    ok = _parse_with_natnet(frame((3, 1), 5, 42.5), Version(3, 1, 0, 0))
    assert (ok.prefix.frame_number, ok.suffix.timestamp, ok.suffix.param) == (5, 42.5, 0)
    v4 = _parse_with_natnet(frame((4, 1), 5, 42.5), Version(4, 1, 0, 0))
    assert (v4.prefix.frame_number, v4.suffix.timestamp) == (5, 42.5)
    assert v4.suffix.param != 0  # the encoder sent 0: natnet read precision-timestamp bytes
    old = _parse_with_natnet(frame((2, 10), 5, 42.5), Version(2, 10, 0, 0))
    assert old.prefix.frame_number == 5
    assert old.suffix.timestamp != 42.5


def test_natnet_run_async_thread_dies_on_a_truncated_frame(motive, monkeypatch):
    """Why this module has its own receiver thread: the package's run_async threads let a
    parse error end the thread, and no later frame is delivered."""
    server = motive()
    died = []
    monkeypatch.setattr(threading, "excepthook", lambda args: died.append(args))
    client = NatNetClient(server_ip_address=LOOPBACK, local_ip_address=LOOPBACK,
                          command_port=server.command_port, use_multicast=False)
    frames = []
    client.on_data_frame_received_event.handlers.append(frames.append)
    client.connect(timeout=2.0)
    try:
        client.run_async()
        good = frame((3, 1), 1, 1.0)
        server.send(good)
        wait_until(lambda: len(frames) == 1, "the first frame through run_async")
        server.send(packet(7, good[4:40]))
        wait_until(lambda: died, "the receiver thread's exception")
        assert died[0].exc_type is struct.error
        server.send(frame((3, 1), 2, 2.0))
        time.sleep(0.3)
        assert len(frames) == 1
    finally:
        client.shutdown()


# ------------------------------------------------------------------------ validation

BASE = dict(server_address=LOOPBACK, local_address=LOOPBACK, rigid_body_id=1, axis="y",
            start=False)


@pytest.mark.parametrize("changes, message", [
    (dict(axis=None), r"position\.axis = None is not allowed: expected one of 'x', 'y', 'z' "
                      r"\(required with rigid_body_id\)"),
    (dict(axis="w"), r"position\.axis = 'w' is not allowed"),
    (dict(rigid_body_id=None, axis=None, marker_ids=(3, 3)),
     r"position\.marker_ids = \(3, 3\) is not allowed: expected two different marker IDs"),
    (dict(sign=2), r"position\.sign = 2 is not allowed: expected 1 or -1"),
    (dict(stale_after_s=0), r"position\.stale_after_s = 0 is not allowed: expected in \(0, "
                            r"10\] s"),
    (dict(server_address="::1"), r"position\.server_address = '::1' is not allowed: expected "
                                 r"an IPv4 address \(NatNet is IPv4 only\)"),
    (dict(local_address="motive.local"), r"position\.local_address = 'motive\.local' is not "
                                         r"allowed: expected an IP address"),
    (dict(command_port=0), r"NatNetPosition command_port = 0 is not allowed: expected a "
                           r"port, an integer in \[1, 65535\]"),
    (dict(command_port=1510.0), r"NatNetPosition command_port = 1510.0 is not allowed: "
                                r"expected an integer"),
    (dict(data_port=True), r"NatNetPosition data_port = True is not allowed"),
    (dict(multicast_address="10.0.0.1"), r"NatNetPosition multicast_address = '10\.0\.0\.1' "
                                         r"is not allowed: expected an IPv4 multicast"),
    (dict(connect_timeout_s=0.0), r"NatNetPosition connect_timeout_s = 0\.0 is not allowed: "
                                  r"expected in \(0, 60\] s"),
    (dict(connect_timeout_s=True), r"NatNetPosition connect_timeout_s = True is not allowed: "
                                   r"expected a real number in \(0, 60\] s"),
    (dict(clock=object()), r"NatNetPosition clock = <object object at .*> is not allowed: "
                           r"expected an object with now\(\)"),
])
def test_bad_settings_are_named(changes, message):
    with pytest.raises(ParameterError, match=message):
        NatNetPosition(**{**BASE, **changes})


def test_config_or_keywords_not_both():
    config = PositionConfig(source="natnet", server_address=LOOPBACK, local_address=LOOPBACK,
                            marker_ids=[3, 7])
    with pytest.raises(ParameterError, match=r"NatNetPosition sign = -1 is not allowed: "
                       r"expected absent when config is given"):
        NatNetPosition(config, sign=-1, start=False)
    with pytest.raises(ParameterError, match=r"position\.source = 'emulator' is not allowed: "
                       r"expected 'natnet' for a NatNetPosition"):
        NatNetPosition(PositionConfig(source="emulator"), start=False)
    with pytest.raises(ParameterError, match=r"NatNetPosition config = \{'source': 'natnet'\} "
                       r"is not allowed: expected a PositionConfig"):
        NatNetPosition({"source": "natnet"}, start=False)
    src = NatNetPosition(config, start=False)
    assert src.config.marker_ids == (3, 7) and src.config.stale_after_s == 0.1
    assert repr(src) == ("NatNetPosition('natnet 127.0.0.1 unicast', marker_ids=(3, 7), "
                         "running=False)")
