"""OptiTrack Motive's NatNet stream as a position source.

The paper's experiments took ``x`` from OptiTrack at 120 Hz as the distance between two
markers minus a zero offset.  :class:`NatNetPosition` does that, or takes one rigid body's
coordinate along an axis, and satisfies :class:`~.position.PositionSource`::

    source = NatNetPosition(config.position)      # connects, starts the receiver thread
    sample = source.read()                        # the latest frame, never waits
    source.close()                                # stops the thread, closes the sockets

``x = sign * (measured - zero_offset)`` in metres (Motive streams metres; the offset is
configured in mm).  :meth:`NatNetPosition.read` raises :class:`~.position.PositionUnavailable`
before the first frame, when the wanted rigid body or markers are missing, untracked or
occluded in the *latest* frame (an earlier frame's value is never reused), and
:class:`PositionStale` when the latest frame arrived more than ``stale_after_s`` ago on the
loop's clock.

How the ``natnet`` package (0.3.0, ``NatNetClient``) is used
---------------------------------------------------------------
- :meth:`NatNetClient.connect` does the handshake and opens the sockets: it sends
  ``NAT_CONNECT`` ("Ping") to the server's command port (1510 by default) and waits for
  ``NAT_SERVERINFO``, whose NatNet version selects the frame layout.  Unicast: the command
  socket is bound to ``local_address`` on an ephemeral port and the server streams frames
  to it (the client's data socket is bound to an ephemeral port nobody is told about);
  multicast: the data socket is bound to the group and data port (1511 by default) and
  joined on ``local_address``.  The client does not request the model definitions and
  neither does this module (frames carry ids; names are not needed).
- Frames are parsed by the package's :meth:`natnet.DataFrame.read_from_buffer`.
- The package's own receive path is *not* used: ``run_async`` starts two threads that let
  any exception out of the parser end the thread silently (a truncated datagram is a
  ``struct.error``; upstream pull request TimSchneider42/python-natnet-client#5 reports the
  same), and ``update_sync`` drops unknown message ids without a trace, parses packets
  whose header size disagrees with the datagram after a ``print`` to stdout, and sends one
  keep-alive per socket read.  Instead one thread of this module waits on the client's two
  sockets with :func:`select.select`, checks the 4-byte header, hands frames of data to
  the package's parser, and counts every packet it cannot use (:attr:`malformed_count`,
  :attr:`last_malformed`).  The sockets are the client's private attributes
  (``natnet==0.3.0`` is pinned); unicast keep-alives go out with the client's
  :meth:`~natnet.NatNetClient.send_request` every :data:`KEEPALIVE_PERIOD_S`.
- NatNet 3.x and 4.x only.  natnet 0.3.0 reads a pre-3.0 frame suffix without its
  software-latency field, so every timestamp of such a stream would be wrong; a server
  announcing NatNet < 3.0 (Motive < 2.0) is refused at connect.  (For 4.x it also skips the
  precision timestamp, so ``FrameSuffix.param`` is wrong there; it is not used here.)
- The package builds a struct format of ``n`` characters to read ``n`` floats; a corrupt
  count (a force plate or device channel, up to 2**32 - 1) would allocate gigabytes
  before failing, so such arrays are checked against the packet's length first.
"""

from __future__ import annotations

import ipaddress
import math
import select
import threading
import time
from dataclasses import dataclass

from natnet import DataFrame, NatNetClient
from natnet.exceptions import NatNetNetworkError
from natnet.packet_buffer import PacketBuffer

from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import flag, port, real

from .clock import MonotonicClock
from bellowpair.firmware_host.config import AXES, PositionConfig
from .position import PositionError, PositionSample, PositionUnavailable

__all__ = ["NatNetPosition", "PositionStale", "NATNET_COMMAND_PORT", "NATNET_DATA_PORT",
           "NATNET_MULTICAST_ADDRESS", "SUPPORTED_NATNET_MAJOR", "KEEPALIVE_PERIOD_S"]

NATNET_COMMAND_PORT = 1510
NATNET_DATA_PORT = 1511
NATNET_MULTICAST_ADDRESS = "239.255.42.99"
SUPPORTED_NATNET_MAJOR = (3, 4)
# Well inside any server time-out for unicast clients (the NatNet SDK sample sends one after
# every packet on the command socket), at ~10 five-byte datagrams a second.
KEEPALIVE_PERIOD_S = 0.1
# Bounds how long close() waits for the receiver thread (it checks its stop flag this often).
_POLL_PERIOD_S = 0.05
# The largest UDP payload; a datagram is never cut short by the read.
_RECV_BUFFER_BYTES = 65536
# At most this many datagrams per socket before the stop flag is looked at again.
_DRAIN_LIMIT = 256
_HEADER_BYTES = 4
# Server-to-client messages that are not frames: legitimate, not needed here.
_OTHER_SERVER_MESSAGES = {
    NatNetClient.NAT_SERVERINFO: "server info",
    NatNetClient.NAT_RESPONSE: "response",
    NatNetClient.NAT_MODELDEF: "model definitions",
    NatNetClient.NAT_MESSAGESTRING: "message string",
    NatNetClient.NAT_UNRECOGNIZED_REQUEST: "unrecognized request",
}
_OCCLUDED = 0x01  # labeled marker param: not seen by the cameras in this frame
_MAX_LISTED_IDS = 10


class PositionStale(PositionError):
    """The latest position frame arrived longer ago than the source's ``stale_after_s``.

    Attributes
    ----------
    age_s : float
        How long ago it arrived, on the loop's clock [s].
    limit_s : float
        The source's ``stale_after_s`` [s].
    """

    def __init__(self, message: str, *, source: str, age_s: float, limit_s: float):
        self.age_s = age_s
        self.limit_s = limit_s
        super().__init__(message, source=source)


class _BoundedPacketBuffer(PacketBuffer):
    """natnet's packet buffer, refusing a float array longer than what is left of the
    packet before the package builds a struct format of that many characters."""

    def read_float32_array(self, count: int):
        left = len(self.data) - self.pointer
        if count * 4 > left:
            raise ValueError(f"a float array of {count} values at byte {self.pointer} needs "
                             f"{4 * count} bytes, the packet has {left} left")
        return super().read_float32_array(count)


@dataclass(frozen=True)
class _Latest:
    """The latest accepted frame: its sample, or why it has none."""

    frame: int
    t_s: float
    received_s: float
    sample: PositionSample | None
    problem: str | None


def _ipv4(name: str, value: str) -> str:
    # PositionConfig accepts any IP address; natnet's sockets are AF_INET only.
    if not isinstance(ipaddress.ip_address(value), ipaddress.IPv4Address):
        raise ParameterError(name, value, "an IPv4 address (NatNet is IPv4 only)")
    return value


def _list_ids(ids) -> str:
    ids = sorted(ids)
    if not ids:
        return "none"
    more = len(ids) - _MAX_LISTED_IDS
    shown = ", ".join(map(str, ids[:_MAX_LISTED_IDS]))
    return f"{shown} and {more} more" if more > 0 else shown


class NatNetPosition:
    """The payload position from an OptiTrack Motive NatNet stream (NatNet 3.x or 4.x).

    Give either ``config`` or the position keyword arguments (``server_address`` ...
    ``stale_after_s``, checked exactly as :class:`~.config.PositionConfig` checks the
    ``[position]`` section, whose defaults they take).  By default the constructor connects
    and starts the receiver thread; with ``start=False`` call :meth:`start` (or use the
    object as a context manager).

    Parameters
    ----------
    config : PositionConfig, optional
        A ``[position]`` section with ``source = "natnet"``.
    clock : object with ``now() -> float``, optional
        The loop's clock [s] (default :class:`~.clock.MonotonicClock`): ``received_s`` and
        the staleness check.  ``now()`` is called from the receiver thread too.
    server_address, local_address : str
        Motive's IPv4 address and this host's address on that network.
    multicast : bool
        Motive's transmission type: multicast (else unicast, the default).
    rigid_body_id : int, optional
        Use this rigid body's (Motive streaming ID) coordinate along ``axis`` ...
    axis : {"x", "y", "z"}
        ... (with ``rigid_body_id`` only; Motive streams Y up by default) ...
    marker_ids : tuple of two int, optional
        ... or the distance between these two labeled markers.  The id is the stream's
        32-bit marker id: an asset's (e.g. rigid body's) member ``k`` of asset ``m`` is
        ``m * 65536 + k``; a marker with no asset has its point-cloud id.
    sign : {1, -1}
        ``x = sign * (measured - zero_offset)``.
    zero_offset_mm : float
        Subtracted from the measured coordinate or distance [mm].
    stale_after_s : float
        A latest frame older than this is stale [s].
    command_port, data_port : int
        Motive's command port (1510) and, with multicast, the data port (1511).
    multicast_address : str
        The multicast group (Motive's default 239.255.42.99).
    connect_timeout_s : float
        Longest wait for the server's reply to the connect request [s], in (0, 60].
    start : bool
        Connect and start receiving now (default).

    Attributes
    ----------
    name : str
        ``"natnet SERVER unicast"`` or ``"natnet SERVER multicast GROUP:PORT"``.
    config : PositionConfig
        The validated position settings.

    Raises
    ------
    ParameterError
        A setting that is not allowed (named, with the value and what is allowed).
    PositionUnavailable
        (start) No server info reply within ``connect_timeout_s``.
    PositionError
        (start) The sockets cannot be opened, or the server's NatNet version is not 3.x/4.x.
    """

    def __init__(self, config: PositionConfig | None = None, *, clock=None,
                 server_address: str | None = None, local_address: str | None = None,
                 multicast: bool | None = None, rigid_body_id: int | None = None,
                 marker_ids=None, axis: str | None = None, sign: int | None = None,
                 zero_offset_mm: float | None = None, stale_after_s: float | None = None,
                 command_port: int = NATNET_COMMAND_PORT, data_port: int = NATNET_DATA_PORT,
                 multicast_address: str = NATNET_MULTICAST_ADDRESS,
                 connect_timeout_s: float = 5.0, start: bool = True):
        given = {k: v for k, v in dict(
            server_address=server_address, local_address=local_address, multicast=multicast,
            rigid_body_id=rigid_body_id, marker_ids=marker_ids, axis=axis, sign=sign,
            zero_offset_mm=zero_offset_mm, stale_after_s=stale_after_s).items()
            if v is not None}
        if config is not None:
            if not isinstance(config, PositionConfig):
                raise ParameterError("NatNetPosition config", config,
                                     "a PositionConfig (the [position] section) or None")
            if given:
                key = next(iter(given))
                raise ParameterError(f"NatNetPosition {key}", given[key],
                                     "absent when config is given (one or the other)")
            if config.source != "natnet":
                raise ParameterError("position.source", config.source,
                                     "'natnet' for a NatNetPosition")
        else:
            config = PositionConfig(source="natnet", **given)
        _ipv4("position.server_address", config.server_address)
        _ipv4("position.local_address", config.local_address)
        if clock is None:
            clock = MonotonicClock()
        elif not callable(getattr(clock, "now", None)):
            raise ParameterError("NatNetPosition clock", clock,
                                 "an object with now() -> seconds, e.g. MonotonicClock()")
        try:
            group = ipaddress.ip_address(multicast_address)
        except ValueError:
            group = None
        if not (isinstance(group, ipaddress.IPv4Address) and group.is_multicast):
            raise ParameterError("NatNetPosition multicast_address", multicast_address,
                                 "an IPv4 multicast address in 224.0.0.0/4, e.g. "
                                 f"'{NATNET_MULTICAST_ADDRESS}'")
        connect_timeout_s = real("NatNetPosition connect_timeout_s", connect_timeout_s,
                                 lambda t: 0 < t <= 60, "in (0, 60] s")
        flag("NatNetPosition start", start)
        command_port = port("NatNetPosition command_port", command_port)
        data_port = port("NatNetPosition data_port", data_port)

        self.config = config
        self.command_port = command_port
        self.data_port = data_port
        self.multicast_address = multicast_address
        self.connect_timeout_s = float(connect_timeout_s)
        self._clock = clock
        self._axis_index = AXES.index(config.axis) if config.axis is not None else None
        self.name = (f"natnet {config.server_address} multicast "
                     f"{multicast_address}:{self.data_port}" if config.multicast
                     else f"natnet {config.server_address} unicast")

        self._lock = threading.Lock()
        self._start_lock = threading.Lock()  # one connect at a time
        self._stop = threading.Event()
        self._client: NatNetClient | None = None
        self._thread: threading.Thread | None = None
        self._version: object = None
        self._closed = False
        self._connected_s: float | None = None
        self._latest: _Latest | None = None
        self._receiver_error: str | None = None
        self._frames = 0
        self._malformed = 0
        self._last_malformed: str | None = None
        self._out_of_order = 0
        self._last_out_of_order: str | None = None
        if start:
            self.start()

    def __repr__(self) -> str:
        cfg = getattr(self, "config", None)
        if cfg is None:  # the constructor failed
            return "NatNetPosition(<not constructed>)"
        what = (f"rigid_body_id={cfg.rigid_body_id}, axis={cfg.axis!r}"
                if cfg.rigid_body_id is not None else f"marker_ids={cfg.marker_ids}")
        return f"NatNetPosition({self.name!r}, {what}, running={self.running})"

    def __enter__(self) -> NatNetPosition:
        return self.start()

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    # ---------------------------------------------------------------- life cycle

    def start(self) -> NatNetPosition:
        """Connect to the server and start the receiver thread (once; later calls return).

        Returns
        -------
        NatNetPosition
            ``self``.

        Raises
        ------
        PositionUnavailable
            No reply to the connect request within ``connect_timeout_s``.
        PositionError
            The source is closed, the sockets cannot be opened, or the server speaks a
            NatNet version other than 3.x/4.x.  Nothing stays open after an error.
        """
        with self._start_lock:
            with self._lock:
                if self._closed:
                    raise PositionError("closed; make a new NatNetPosition", source=self.name)
                if self._thread is not None:
                    return self
            self._connect_and_start()
        return self

    def _connect_and_start(self) -> None:
        cfg = self.config
        mode = "multicast" if cfg.multicast else "unicast"
        client = NatNetClient(server_ip_address=cfg.server_address,
                              local_ip_address=cfg.local_address,
                              multicast_address=self.multicast_address,
                              command_port=self.command_port, data_port=self.data_port,
                              use_multicast=cfg.multicast)
        try:
            client.connect(timeout=self.connect_timeout_s)
        except TimeoutError:
            client.shutdown()
            raise PositionUnavailable(
                f"no reply to the NatNet connect request sent to "
                f"{cfg.server_address}:{self.command_port} within {self.connect_timeout_s:g} s "
                f"(local address {cfg.local_address}, {mode}): is Motive streaming, with "
                f"transmission type {mode} on that interface?", source=self.name) from None
        except NatNetNetworkError as exc:
            client.shutdown()
            raise PositionError(f"cannot open the NatNet {mode} sockets on local address "
                                f"{cfg.local_address}: {exc.inner_error}",
                                source=self.name) from exc
        except Exception as exc:
            client.shutdown()
            raise PositionError(f"NatNet connect to {cfg.server_address}:{self.command_port} "
                                f"failed: {type(exc).__name__}: {exc}",
                                source=self.name) from exc
        info = client.server_info
        version = client.protocol_version
        if version.major not in SUPPORTED_NATNET_MAJOR:
            client.shutdown()
            raise PositionError(
                f"server {info.application_name!r} {info.server_version} streams NatNet "
                f"{version}, which is not supported: NatNet 3.x or 4.x (Motive 2 or 3) only "
                "(natnet 0.3.0 reads pre-3.0 frames without their software-latency field, so "
                "every timestamp would be wrong)", source=self.name)
        try:
            # natnet 0.3.0 (pinned) keeps its sockets private; its own readers are not used.
            sockets = [s for s in (client._NatNetClient__command_socket,
                                   client._NatNetClient__data_socket) if s is not None]
        except AttributeError as exc:
            client.shutdown()
            raise PositionError(f"the natnet package is not the pinned 0.3.0: {exc}",
                                source=self.name) from exc
        thread = threading.Thread(target=self._receive, args=(client, sockets),
                                  name=f"natnet-position {cfg.server_address}", daemon=True)
        with self._lock:
            self._client = client
            self._version = version
            self._connected_s = self._clock.now()
            self._thread = thread
        thread.start()

    def close(self, timeout_s: float = 1.0) -> None:
        """Stop the receiver thread and close the sockets.  Idempotent.

        Parameters
        ----------
        timeout_s : float
            Longest wait for the thread [s] (it looks at its stop flag every 0.05 s).

        Raises
        ------
        PositionError
            The thread did not end within ``timeout_s`` (its sockets are closed anyway).
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
            thread, client = self._thread, self._client
        self._stop.set()
        if thread is not None:
            thread.join(timeout_s)
        if client is not None:
            client.shutdown()
        if thread is not None and thread.is_alive():
            # With its sockets closed the thread's next select fails and it ends.
            thread.join(_POLL_PERIOD_S * 4)
            if thread.is_alive():
                raise PositionError(f"the receiver thread did not stop within {timeout_s:g} s",
                                    source=self.name)

    # ---------------------------------------------------------------- state

    @property
    def running(self) -> bool:
        """The receiver thread is alive."""
        thread = self._thread
        return thread is not None and thread.is_alive()

    @property
    def server_info(self):
        """The server's :class:`natnet.ServerInfo` (name, versions), None before start."""
        client = self._client
        return client.server_info if client is not None else None

    @property
    def protocol_version(self) -> tuple | None:
        """The NatNet version of the stream, e.g. ``(3, 1, 0, 0)``; None before start."""
        return self._version.components if self._version is not None else None

    @property
    def frames_received(self) -> int:
        """Frames of data accepted (parsed, in order)."""
        return self._frames

    @property
    def malformed_count(self) -> int:
        """Datagrams that could not be used: short, a header size that disagrees with the
        datagram, an id that is no server message, a frame that does not parse."""
        return self._malformed

    @property
    def last_malformed(self) -> str | None:
        """Why the latest malformed datagram was refused (None if there was none)."""
        return self._last_malformed

    @property
    def out_of_order_count(self) -> int:
        """Frames ignored because their timestamp is not after the latest accepted one (a
        duplicate or late datagram, or Motive restarted its clock)."""
        return self._out_of_order

    @property
    def last_out_of_order(self) -> str | None:
        """The latest ignored out-of-order frame (None if there was none)."""
        return self._last_out_of_order

    @property
    def receiver_error(self) -> str | None:
        """Why the receiver thread ended on its own (a socket error), else None."""
        return self._receiver_error

    # ---------------------------------------------------------------- reading

    def read(self) -> PositionSample:
        """The latest frame's position, without waiting.

        Returns
        -------
        PositionSample
            ``t_s``: the frame's NatNet timestamp (Motive's clock) [s]; ``x_m`` [m];
            ``received_s``: when it arrived, on the loop's clock [s]; ``frame``: the
            frame number.

        Raises
        ------
        PositionUnavailable
            Not started or closed; no frame yet; the rigid body or a marker is missing from
            the latest frame, appears twice, is untracked (``tracking_valid`` false) or
            occluded, or its position is not finite.
        PositionStale
            The latest frame arrived more than ``stale_after_s`` ago.
        PositionError
            The receiver thread ended on a socket error.
        """
        now = self._clock.now()
        with self._lock:
            latest, closed, started = self._latest, self._closed, self._thread is not None
            error = self._receiver_error
        if closed:
            raise PositionUnavailable("closed", source=self.name)
        if not started:
            raise PositionUnavailable("not started: call start()", source=self.name)
        if error is not None:
            raise PositionError(f"the receiver thread stopped: {error}", source=self.name)
        if latest is None:
            raise PositionUnavailable(
                f"no frame of data received yet ({now - self._connected_s:.3f} s after the "
                f"connect){self._trouble()}", source=self.name)
        age = now - latest.received_s
        limit = self.config.stale_after_s
        if age > limit:
            raise PositionStale(
                f"stale: the latest frame ({latest.frame}) arrived {age:.3f} s ago, more than "
                f"stale_after_s = {limit:g} s{self._trouble()}",
                source=self.name, age_s=age, limit_s=limit)
        if latest.problem is not None:
            raise PositionUnavailable(latest.problem, source=self.name)
        return latest.sample

    def _trouble(self) -> str:
        parts = []
        with self._lock:
            if self._malformed:
                parts.append(f"{self._malformed} malformed datagram(s), the last: "
                             f"{self._last_malformed}")
            if self._out_of_order:
                parts.append(f"{self._out_of_order} out-of-order frame(s), the last: "
                             f"{self._last_out_of_order}")
        return "".join(f"; {p}" for p in parts)

    # ---------------------------------------------------------------- receiver thread

    def _receive(self, client: NatNetClient, sockets: list) -> None:
        last_keepalive = -math.inf
        try:
            while not self._stop.is_set():
                if not self.config.multicast:
                    t = time.monotonic()  # real time: the server's, not the loop's clock
                    if t - last_keepalive >= KEEPALIVE_PERIOD_S:
                        last_keepalive = t
                        try:
                            client.send_request(NatNetClient.NAT_KEEPALIVE)
                        except OSError:
                            pass  # a lost keep-alive is harmless; a dead link shows as staleness
                ready, _, _ = select.select(sockets, [], [], _POLL_PERIOD_S)
                for sock in ready:
                    for _ in range(_DRAIN_LIMIT):
                        try:
                            data, addr = sock.recvfrom(_RECV_BUFFER_BYTES)
                        except (BlockingIOError, InterruptedError):
                            break
                        self._on_datagram(data, addr, self._clock.now())
        except Exception as exc:  # a socket error ends the thread; read() reports it
            if not self._stop.is_set():
                with self._lock:
                    self._receiver_error = f"{type(exc).__name__}: {exc}"

    def _malformed_packet(self, reason: str) -> None:
        with self._lock:
            self._malformed += 1
            self._last_malformed = reason

    def _on_datagram(self, data: bytes, addr, received_s: float) -> None:
        """One datagram: a frame becomes the latest, anything unusable is counted."""
        source = f"{addr[0]}:{addr[1]}"
        if len(data) < _HEADER_BYTES:
            self._malformed_packet(f"{len(data)} bytes from {source}: shorter than the "
                                   f"{_HEADER_BYTES}-byte NatNet header")
            return
        buffer = _BoundedPacketBuffer(data)
        message_id = buffer.read_uint16()
        size = buffer.read_uint16()
        if size != len(data) - _HEADER_BYTES:
            self._malformed_packet(f"message id {message_id} from {source}: the header says "
                                   f"{size} payload bytes, the datagram has "
                                   f"{len(data) - _HEADER_BYTES}")
            return
        if message_id in _OTHER_SERVER_MESSAGES:
            return
        if message_id != NatNetClient.NAT_FRAMEOFDATA:
            self._malformed_packet(f"message id {message_id} ({len(data)} bytes) from "
                                   f"{source} is not a NatNet server message")
            return
        try:
            frame = DataFrame.read_from_buffer(buffer, self._version)
        except Exception as exc:
            self._malformed_packet(f"a frame of data ({len(data)} bytes) from {source} does "
                                   f"not parse as NatNet {self._version}: "
                                   f"{type(exc).__name__}: {exc}")
            return
        number, t_s = frame.prefix.frame_number, frame.suffix.timestamp
        if not math.isfinite(t_s):
            self._malformed_packet(f"frame {number} from {source}: timestamp {t_s!r} s is "
                                   "not finite")
            return
        try:
            latest = self._evaluate(frame, number, t_s, received_s)
        except Exception as exc:
            self._malformed_packet(f"frame {number} from {source} could not be evaluated: "
                                   f"{type(exc).__name__}: {exc}")
            return
        with self._lock:
            previous = self._latest
            if previous is not None and t_s <= previous.t_s:
                self._out_of_order += 1
                self._last_out_of_order = (f"frame {number} (t = {t_s!r} s) after frame "
                                           f"{previous.frame} (t = {previous.t_s!r} s)")
                return
            self._frames += 1
            self._latest = latest

    def _evaluate(self, frame: DataFrame, number: int, t_s: float,
                  received_s: float) -> _Latest:
        """The frame's position, or why it has none."""
        cfg = self.config
        problem, measured = None, math.nan
        if cfg.rigid_body_id is not None:
            wanted = cfg.rigid_body_id
            bodies = frame.rigid_bodies or ()
            matches = [rb for rb in bodies if rb.id_num == wanted]
            if not matches:
                problem = (f"rigid body {wanted} is not in frame {number} (rigid bodies in "
                           f"it: {_list_ids({rb.id_num for rb in bodies})})")
            elif len(matches) > 1:
                problem = f"rigid body {wanted} appears {len(matches)} times in frame {number}"
            elif matches[0].tracking_valid is False:
                problem = (f"rigid body {wanted} is not tracked in frame {number} "
                           "(tracking_valid false: tracking lost)")
            else:
                measured = matches[0].pos[self._axis_index]
                what = f"rigid body {wanted} {cfg.axis}"
        else:
            markers = frame.labeled_markers or ()
            found = {i: [m for m in markers if m.id_num == i] for i in cfg.marker_ids}
            missing = [i for i, ms in found.items() if not ms]
            twice = [i for i, ms in found.items() if len(ms) > 1]
            hidden = [i for i, ms in found.items()
                      if len(ms) == 1 and ms[0].param is not None and ms[0].param & _OCCLUDED]
            if missing:
                problem = (f"marker{'s' if len(missing) > 1 else ''} "
                           f"{' and '.join(map(str, missing))} "
                           f"{'are' if len(missing) > 1 else 'is'} not in frame {number} "
                           f"(labeled markers in it: {_list_ids({m.id_num for m in markers})})")
            elif twice:
                problem = (f"marker {twice[0]} appears {len(found[twice[0]])} times in frame "
                           f"{number}")
            elif hidden:
                problem = (f"marker {hidden[0]} is occluded in frame {number} (not seen by the "
                           "cameras: its position is not measured)")
            else:
                a, b = (found[i][0].pos for i in cfg.marker_ids)
                measured = math.dist(a, b)
                what = f"distance of markers {cfg.marker_ids[0]} and {cfg.marker_ids[1]}"
        if problem is None and not math.isfinite(measured):
            problem = f"the {what} in frame {number} is not finite ({measured!r} m)"
        if problem is not None:
            return _Latest(number, t_s, received_s, None, problem)
        x_m = cfg.sign * (measured - cfg.zero_offset_m)
        return _Latest(number, t_s, received_s,
                       PositionSample(t_s, x_m, received_s, number), None)
