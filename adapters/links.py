"""Live MAVLink links: UDP, TCP and serial, each read on its own thread.

A :class:`MavlinkLink` owns one connection, named by a pymavlink-style connection
string (``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``udp:`` = ``udpin:``,
``tcp:HOST:PORT``, ``tcpin:HOST:PORT``, ``serial:DEVICE[:BAUD]`` or ``/dev/DEVICE[:BAUD]``).
Anything else is refused: ``mavutil.mavlink_connection`` would open a missing path as
a serial port and *run* a path containing ``/bin/``; files are replayed, not linked.

The sockets and the serial port are this module's own rather than mavutil's
connections: those print to stdout (which carries ``--json``), block the caller
while a TCP link reconnects, and hide an EOF.  Decoding is pymavlink's
(``MAVLink.decode``) behind :class:`MavlinkFramer`, which resynchronises after bad
data so that no intact packet is lost to a damaged one.

Each link, on its own thread: delivers every valid packet to its sink as a
:class:`LinkPacket` stamped with the injected clock; sends the ground station's
HEARTBEAT (MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID) every ``heartbeat_period_s``; asks
each autopilot it hears for GLOBAL_POSITION_INT and ADSB_VEHICLE (every
``stream_interval_s``) and POSITION_TARGET_GLOBAL_INT (its goal, every
``target_interval_s``) with MAV_CMD_SET_MESSAGE_INTERVAL on its first HEARTBEAT, after every reconnect, and again
(a bounded number of times) while no GLOBAL_POSITION_INT comes; and reopens a
connection that failed (a TCP link that drops, a serial device unplugged) with
exponential backoff, without ever blocking the caller or another link.
"""

from __future__ import annotations

import contextlib
import errno
import importlib
import logging
import os
import queue
import re
import select
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any

from adapters.framing import MavlinkFramer
from adapters.mav import mavlink
from adapters.signing import sign_outgoing
from gcs.clock import Clock
from gcs.counters import Counters
from gcs.errors import LinkError
from gcs.vehicles import LIMIT_PARAMS, autopilot_family, is_vehicle_heartbeat

_log = logging.getLogger("gcs.links")

_READ_SIZE = 65536


# --------------------------------------------------------------------------- URLs

@dataclass(frozen=True, slots=True)
class LinkAddress:
    """A parsed connection string."""

    scheme: str  # "udpin", "udpout", "tcp", "tcpin" or "serial"
    host: str  # host name or address; the device path for serial
    port: int  # port; the baud rate for serial


_NET_SCHEMES = {"udpin": "udpin", "udp": "udpin", "udpout": "udpout", "tcp": "tcp", "tcpin": "tcpin"}
_SERIAL_URL = re.compile(r"(?:serial:(?P<dev>[^:,]+)|(?P<path>/dev/[^:,]+))(?:[:,](?P<baud>\d+))?")
_URL_FORMS = ("udpin:HOST:PORT, udpout:HOST:PORT, udp:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT, "
              "serial:DEVICE[:BAUD] or /dev/DEVICE[:BAUD]")


def parse_link_url(url: str, baud: int = 57600) -> LinkAddress:
    """Parse a connection string; :class:`LinkError` naming ``url`` if it is not a link."""
    scheme, _, rest = url.partition(":")
    if scheme in _NET_SCHEMES:
        host, _, port = rest.rpartition(":")
        if host.startswith("[") and host.endswith("]"):
            host = host[1:-1]  # [::1]:14550
        if not host or not port.isdigit() or int(port) > 65535:
            raise LinkError(f"opening link {url}", f"expected {scheme}:HOST:PORT")
        return LinkAddress(_NET_SCHEMES[scheme], host, int(port))
    m = _SERIAL_URL.fullmatch(url)
    if m is None or "/bin/" in url:
        raise LinkError(f"opening link {url}", f"not a link; expected {_URL_FORMS} "
                        "(tlog files are read by 'gcs replay')")
    rate = int(m["baud"]) if m["baud"] else baud
    if rate <= 0:
        raise LinkError(f"opening link {url}", "the baud rate must be positive")
    return LinkAddress("serial", m["dev"] or m["path"], rate)


# --------------------------------------------------------------------------- framing

GCS_SYSID, GCS_COMPID = 255, 190  # gcs's own MAVLink ids on its links (MAV_COMP_ID_MISSIONPLANNER)


def tlog_time(time_s: float) -> float:
    """``time_s`` to the microsecond, exactly as a tlog records it and reads it back."""
    return round(time_s * 1e6) / 1e6


# --------------------------------------------------------------------------- transports

class _Transport:
    """One connection.  Only the link's thread opens, reads and closes it; ``write``
    may come from any thread, under the link's send lock."""

    datagrams = False  # each read is one whole datagram
    retry_first_open = False  # a failed first open is retried, not an error (TCP client)

    def __init__(self, addr: LinkAddress, connect_timeout_s: float, write_timeout_s: float) -> None:
        self.addr = addr
        self.connect_timeout_s = connect_timeout_s
        self.write_timeout_s = write_timeout_s
        self.connections = 0  # incremented by each new connection, so the link notices one
        self._sock: socket.socket | None = None

    @property
    def is_open(self) -> bool:
        return self.fileno() is not None

    @property
    def can_send(self) -> bool:
        return self.is_open

    @property
    def local_address(self) -> tuple[Any, ...] | None:
        return None if self._sock is None else self._sock.getsockname()

    def fileno(self) -> int | None:
        return None if self._sock is None else self._sock.fileno()

    def open(self, wait_writable: Callable[[socket.socket, float], bool]) -> None:
        """Open; ``wait_writable`` waits for a connecting socket (False: timed out or stopping)."""
        raise NotImplementedError

    def read(self) -> bytes:
        raise NotImplementedError

    def write(self, data: bytes) -> None:
        raise NotImplementedError

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _resolve(self, kind: socket.SocketKind) -> tuple[socket.AddressFamily, Any]:
        """IPv4 unless the host is an IPv6 literal, as mavutil: ``localhost`` must not become ::1
        while SITL listens on 127.0.0.1."""
        family = socket.AF_INET6 if ":" in self.addr.host else socket.AF_INET
        return family, socket.getaddrinfo(self.addr.host, self.addr.port, family, kind)[0][4]


class _Udp(_Transport):
    """``udpin`` binds and sends to every peer it has heard from; ``udpout`` sends to
    its destination and reads whatever comes back."""

    datagrams = True

    def __init__(self, addr: LinkAddress, connect_timeout_s: float, write_timeout_s: float) -> None:
        super().__init__(addr, connect_timeout_s, write_timeout_s)
        self._listen = addr.scheme == "udpin"
        self._peers: list[Any] = []

    @property
    def can_send(self) -> bool:
        return self.is_open and bool(self._peers)

    def open(self, wait_writable: Callable[[socket.socket, float], bool]) -> None:
        family, sockaddr = self._resolve(socket.SOCK_DGRAM)
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            if self._listen:
                sock.bind(sockaddr)
        except OSError:
            sock.close()
            raise
        sock.setblocking(False)
        self._sock = sock
        self._peers = [] if self._listen else [sockaddr]
        self.connections += 1

    def read(self) -> bytes:
        assert self._sock is not None
        try:
            data, peer = self._sock.recvfrom(_READ_SIZE)
        except (BlockingIOError, ConnectionRefusedError):
            return b""
        if self._listen and peer not in self._peers:
            _log.info("link udpin:%s:%d: new peer %s", self.addr.host, self.addr.port, peer)
            self._peers.append(peer)
            self.connections += 1  # perhaps a vehicle that restarted: greet it, ask it again
        return data

    def write(self, data: bytes) -> None:
        assert self._sock is not None
        for peer in self._peers:
            self._sock.sendto(data, peer)


class _TcpClient(_Transport):
    retry_first_open = True

    def open(self, wait_writable: Callable[[socket.socket, float], bool]) -> None:
        family, sockaddr = self._resolve(socket.SOCK_STREAM)
        sock = socket.socket(family, socket.SOCK_STREAM)
        try:
            sock.setblocking(False)  # connect without blocking stop()
            err = sock.connect_ex(sockaddr)
            if err in (errno.EINPROGRESS, errno.EAGAIN):
                if not wait_writable(sock, self.connect_timeout_s):
                    raise TimeoutError("connection timed out")
                err = sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
            if err:
                raise OSError(err, os.strerror(err))
        except OSError:
            sock.close()
            raise
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(self.write_timeout_s)  # reads only follow select(), so this bounds writes
        self._sock = sock
        self.connections += 1

    def read(self) -> bytes:
        assert self._sock is not None
        data = self._sock.recv(_READ_SIZE)
        if not data:
            raise ConnectionError("connection closed by the peer")
        return data

    def write(self, data: bytes) -> None:
        assert self._sock is not None
        self._sock.sendall(data)


class _TcpServer(_Transport):
    """``tcpin``: listens, and serves one client at a time (the next one once it leaves)."""

    def __init__(self, addr: LinkAddress, connect_timeout_s: float, write_timeout_s: float) -> None:
        super().__init__(addr, connect_timeout_s, write_timeout_s)
        self._client: socket.socket | None = None

    @property
    def can_send(self) -> bool:
        return self._client is not None

    def fileno(self) -> int | None:
        return self._client.fileno() if self._client is not None else super().fileno()

    def open(self, wait_writable: Callable[[socket.socket, float], bool]) -> None:
        family, sockaddr = self._resolve(socket.SOCK_STREAM)
        sock = socket.socket(family, socket.SOCK_STREAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind(sockaddr)
            sock.listen(1)
        except OSError:
            sock.close()
            raise
        sock.setblocking(False)
        self._sock = sock

    def read(self) -> bytes:
        assert self._sock is not None
        if self._client is None:
            try:
                client, peer = self._sock.accept()
            except BlockingIOError:
                return b""
            client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            client.settimeout(self.write_timeout_s)
            self._client = client
            self.connections += 1
            _log.info("link tcpin:%s:%d: client %s connected", self.addr.host, self.addr.port, peer)
            return b""
        try:
            data = self._client.recv(_READ_SIZE)
        except OSError as exc:
            data, problem = b"", str(exc)
        else:
            problem = "closed the connection"
        if not data:
            _log.warning("link tcpin:%s:%d: client %s; listening again", self.addr.host, self.addr.port, problem)
            self._drop_client()
        return data

    def write(self, data: bytes) -> None:
        assert self._client is not None
        self._client.sendall(data)

    def _drop_client(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    def close(self) -> None:
        self._drop_client()
        super().close()


class _Serial(_Transport):
    """A serial port through pyserial (imported only when a serial link is opened)."""

    def __init__(self, addr: LinkAddress, connect_timeout_s: float, write_timeout_s: float) -> None:
        super().__init__(addr, connect_timeout_s, write_timeout_s)
        self._port: Any = None

    def fileno(self) -> int | None:
        return None if self._port is None else int(self._port.fileno())

    def open(self, wait_writable: Callable[[socket.socket, float], bool]) -> None:
        try:
            serial = importlib.import_module("serial")
        except ImportError:
            raise OSError("serial links need pyserial (pip install pyserial)") from None
        self._port = serial.Serial(self.addr.host, self.addr.port, timeout=0,
                                   write_timeout=self.write_timeout_s)
        self.connections += 1

    def read(self) -> bytes:
        # after select() said readable: no data at all means the device went away (pyserial raises)
        return bytes(self._port.read(max(1, self._port.in_waiting)))

    def write(self, data: bytes) -> None:
        self._port.write(data)

    def close(self) -> None:
        if self._port is not None:
            self._port.close()
            self._port = None


_TRANSPORTS: dict[str, type[_Transport]] = {"udpin": _Udp, "udpout": _Udp, "tcp": _TcpClient,
                                            "tcpin": _TcpServer, "serial": _Serial}


# --------------------------------------------------------------------------- links

@dataclass(frozen=True, slots=True)
class LinkPacket:
    """One valid packet received on a link."""

    time_s: float  # receipt time from the injected clock, UNIX s
    link: str  # the link's name (its URL unless named)
    msg: Any  # the pymavlink message (never BAD_DATA: bad data is counted, not delivered)
    packet: bytes  # the raw packet, msg.get_msgbuf(), for recording


@dataclass
class _Streams:
    """What was asked of one autopilot, and whether it answers."""

    compid: int
    requests: int = 0
    last_request_s: float = 0.0  # time.monotonic()
    last_position_s: float | None = None
    gave_up: bool = False


def _is_autopilot(msg: Any) -> bool:
    return is_vehicle_heartbeat(msg.type, msg.autopilot, msg.get_srcComponent())


class MavlinkLink:
    """One live MAVLink connection, read on its own thread (see the module docstring).

    Times that schedule the link itself (heartbeats, backoff, stream retries) are on
    ``time.monotonic``; every timestamp handed out (packets received and sent) is from
    the injected ``clock``.  A URL that is not a link raises :class:`LinkError` here.
    """

    def __init__(self, url: str, sink: Callable[[LinkPacket], None], clock: Clock, counters: Counters, *,
                 name: str | None = None, source_system: int = GCS_SYSID, source_component: int = GCS_COMPID,
                 stream_interval_s: float = 0.2, target_interval_s: float = 1.0, baud: int = 57600,
                 reconnect_initial_s: float = 0.5, reconnect_max_s: float = 10.0,
                 on_sent: Callable[[float, bytes], None] | None = None,
                 heartbeat_period_s: float = 1.0, stream_retry_s: float = 3.0, stream_requests_max: int = 5,
                 connect_timeout_s: float = 2.0, write_timeout_s: float = 2.0,
                 state_interval_s: float = 1.0, limits_for: frozenset[int] = frozenset(),
                 signing_key: bytes | None = None, link_id: int = 0,
                 peer_timeout_s: float = 30.0, max_peers: int = 16, max_vehicles: int = 64,
                 max_requests_per_s: float = 20.0) -> None:
        self.url = url
        self.name = name or url
        self.address = parse_link_url(url, baud)
        self.mav = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        if signing_key is not None:
            sign_outgoing(self.mav, signing_key, link_id)
        self.vehicles: dict[int, int] = {}  # sysid -> compid of the autopilots heard here
        self.received = 0
        self.sent = 0
        self._sink = sink
        self._clock = clock
        self._counters = counters
        self._on_sent = on_sent
        stream_us, target_us = float(round(stream_interval_s * 1e6)), float(round(target_interval_s * 1e6))
        self._intervals_us = ((mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, stream_us),
                              (mavlink.MAVLINK_MSG_ID_ADSB_VEHICLE, stream_us),
                              (mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT, target_us),
                              (mavlink.MAVLINK_MSG_ID_MISSION_CURRENT, float(round(state_interval_s * 1e6))),
                              (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, float(round(state_interval_s * 1e6))))
        self._limits_for = limits_for  # fleet sysids whose limits (parameters) we read
        self._backoff = (reconnect_initial_s, reconnect_max_s)
        self._heartbeat_period_s = heartbeat_period_s
        self._stream_retry_s = stream_retry_s
        self._stream_requests_max = stream_requests_max
        self._peer_timeout_s = peer_timeout_s  # TODO(links helper): forget silent udpin peers
        self._max_peers = max_peers
        self._max_vehicles = max_vehicles
        self._max_requests_per_s = max_requests_per_s
        self._transport = _TRANSPORTS[self.address.scheme](self.address, connect_timeout_s, write_timeout_s)
        self._framer = MavlinkFramer(self._bad_data)
        self._streams: dict[int, _Streams] = {}
        self._send_lock = threading.Lock()
        self._stopping = threading.Event()
        self._drop = False  # set by a failed send: the link's thread reopens the connection
        self._connection = 0  # the transport's connection count last seen
        self._next_tick_s = 0.0  # time.monotonic() of the next heartbeat
        self._thread: threading.Thread | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None

    # ------------------------------------------------------------------ public

    @property
    def connected(self) -> bool:
        """Whether a packet sent now would reach a peer."""
        return self._thread is not None and self._transport.can_send

    @property
    def local_address(self) -> tuple[Any, ...] | None:
        """The local socket address (e.g. the port a ``udpin:HOST:0`` link bound)."""
        return self._transport.local_address

    def start(self) -> MavlinkLink:
        if self._thread is not None:
            return self
        self._wake_r, self._wake_w = socket.socketpair()
        self._stopping.clear()
        if not self._transport.retry_first_open:
            try:
                self._open()
            except OSError as exc:
                self._close_wake()
                raise LinkError(f"opening link {self.url}", str(exc)) from exc
        self._thread = threading.Thread(target=self._run, name=f"link {self.name}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        if self._thread is None:
            return
        self._stopping.set()
        self._wake()
        self._thread.join()
        self._thread = None
        with self._send_lock:
            self._transport.close()
        self._close_wake()

    def _close_wake(self) -> None:
        for sock in (self._wake_r, self._wake_w):
            if sock is not None:
                sock.close()
        self._wake_r = self._wake_w = None

    def __enter__(self) -> MavlinkLink:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    def send(self, msg: Any) -> None:
        """Pack ``msg`` with this link's ids and sequence, write it, and hand the packet
        to ``on_sent``.  Thread-safe.  :class:`LinkError` if it cannot be written."""
        operation = f"sending {msg.get_type()} on link {self.name}"
        with self._send_lock:
            if not self.connected:
                raise LinkError(operation, "not connected")
            packet = bytes(msg.pack(self.mav))
            self.mav.seq = (self.mav.seq + 1) % 256
            try:
                self._transport.write(packet)
            except OSError as exc:
                self._drop = not self._transport.datagrams
                self._wake()
                raise LinkError(operation, str(exc)) from exc
            self.sent += 1
            if self._on_sent is not None:
                self._on_sent(self._clock.now_s(), packet)

    # ------------------------------------------------------------------ the link's thread

    def _run(self) -> None:
        initial_s, max_s = self._backoff
        delay_s, attempt = initial_s, 0
        while not self._stopping.is_set():
            if not self._transport.is_open:
                try:
                    self._open()
                except OSError as exc:
                    if self._stopping.is_set():
                        break
                    attempt += 1
                    _log.warning("link %s: connection attempt %d failed (%s); retrying in %.2f s",
                                 self.name, attempt, exc, delay_s)
                    self._wait(None, delay_s)
                    delay_s = min(delay_s * 2.0, max_s)
                    continue
                delay_s, attempt = initial_s, 0
            try:
                self._serve()
            except Exception:  # a bug must not end the link: log it and start the connection over
                _log.exception("link %s: unexpected error", self.name)
                self._close("restarting after an unexpected error")
                self._wait(None, initial_s)

    def _serve(self) -> None:
        """One turn of an open link: greet a new connection, tick, read what came."""
        self._check_connection()
        now_s = time.monotonic()
        if now_s >= self._next_tick_s:
            self._tick(now_s)
            self._next_tick_s = now_s + self._heartbeat_period_s
        if self._wait(self._transport.fileno(), self._next_tick_s - now_s):
            self._read()
        if self._drop:
            self._close("a write failed")

    def _open(self) -> None:
        self._transport.open(self._wait_writable)
        self._drop = False

    def _close(self, why: str) -> None:
        _log.warning("link %s: %s; reconnecting", self.name, why)
        with self._send_lock:
            self._transport.close()

    def _wait(self, fd: int | None, timeout_s: float) -> bool:
        """Wait until ``fd`` is readable (True) or the timeout passes or stop() is called."""
        assert self._wake_r is not None
        fds: list[Any] = [self._wake_r] if fd is None else [self._wake_r, fd]
        ready, _, _ = select.select(fds, [], [], max(0.0, timeout_s))
        if self._wake_r in ready:
            self._wake_r.recv(64)
        return fd is not None and fd in ready

    def _wait_writable(self, sock: socket.socket, timeout_s: float) -> bool:
        assert self._wake_r is not None
        _, writable, _ = select.select([self._wake_r], [sock], [], timeout_s)
        return bool(writable)

    def _wake(self) -> None:
        if self._wake_w is not None:
            with contextlib.suppress(OSError):  # already woken (buffer full) or closing
                self._wake_w.send(b"\0")

    def _read(self) -> None:
        try:
            data = self._transport.read()
        except OSError as exc:
            self._close(str(exc) or type(exc).__name__)
            return
        self._check_connection()  # before what the new peer said
        if not data:
            return
        time_s = tlog_time(self._clock.now_s())  # as a recording stores it: a replay sees the same times
        for msg in self._framer.feed(data, datagram=self._transport.datagrams):
            self.received += 1
            self._note(msg)
            try:
                self._sink(LinkPacket(time_s, self.name, msg, bytes(msg.get_msgbuf())))
            except Exception:  # a bug downstream must not kill the link
                _log.exception("link %s: the packet sink failed", self.name)

    def _bad_data(self, kind: str, problem: str) -> None:
        self._counters.problem(kind, f"{self.name}: {problem}")

    def _check_connection(self) -> None:
        if self._transport.connections != self._connection:
            self._connection = self._transport.connections
            _log.info("link %s: connected", self.name)
            self._streams.clear()  # a new connection may be a rebooted vehicle: ask again
            self._next_tick_s = time.monotonic()  # and greet it now

    def _note(self, msg: Any) -> None:
        kind = msg.get_type()
        sysid = msg.get_srcSystem()
        if kind == "HEARTBEAT" and _is_autopilot(msg):
            compid = msg.get_srcComponent()
            self.vehicles[sysid] = compid
            streams = self._streams.get(sysid)
            if streams is None or streams.compid != compid:
                self._streams[sysid] = streams = _Streams(compid)
                self._request_streams(sysid, streams, time.monotonic())
                if sysid in self._limits_for:
                    self._request_limits(sysid, compid, msg.autopilot)
        elif kind == "GLOBAL_POSITION_INT" and sysid in self._streams:
            streams = self._streams[sysid]
            streams.last_position_s = time.monotonic()
            streams.requests = 0
            streams.gave_up = False

    def _tick(self, now_s: float) -> None:
        """Once a heartbeat period: our HEARTBEAT, and stream requests not yet answered."""
        self._send_quietly(self.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                                     0, 0, mavlink.MAV_STATE_ACTIVE))
        for sysid, streams in self._streams.items():
            quiet_since_s = max(streams.last_request_s, streams.last_position_s or 0.0)
            if now_s - quiet_since_s < self._stream_retry_s or streams.gave_up:
                continue
            if streams.requests < self._stream_requests_max:
                self._request_streams(sysid, streams, now_s)
            else:
                streams.gave_up = True
                _log.warning("link %s: vehicle %d sent no GLOBAL_POSITION_INT after %d requests",
                             self.name, sysid, streams.requests)

    def _request_streams(self, sysid: int, streams: _Streams, now_s: float) -> None:
        streams.requests += 1
        streams.last_request_s = now_s
        _log.info("link %s: asking vehicle %d (component %d) for %s (request %d)", self.name, sysid,
                  streams.compid, ", ".join(f"{mavlink.mavlink_map[msgid].msgname} every {us:.0f} us"
                                            for msgid, us in self._intervals_us), streams.requests)
        for msgid, interval_us in self._intervals_us:
            self._send_quietly(self.mav.command_long_encode(
                sysid, streams.compid, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                msgid, interval_us, 0, 0, 0, 0, 0))

    def _request_limits(self, sysid: int, compid: int, autopilot: int) -> None:
        """PARAM_REQUEST_READ of the parameters that bound what a fleet vehicle can fly."""
        for name in LIMIT_PARAMS.get(autopilot_family(autopilot), ()):
            self._send_quietly(self.mav.param_request_read_encode(sysid, compid, name.encode(), -1))

    def _send_quietly(self, msg: Any) -> None:
        """Send from the link's own thread: nobody to hear yet is not an error."""
        if not self._transport.can_send:
            return
        try:
            self.send(msg)
        except LinkError as exc:
            _log.warning("%s", exc)


# --------------------------------------------------------------------------- several links

class LinkSet:
    """Several links, each read on its own thread, delivering into one shared queue.

    ``link_kwargs`` go to every :class:`MavlinkLink`.  A full queue (``max_queued``
    packets: the consumer has stalled) drops packets, counted as ``link_queue_full``,
    rather than block a link.
    """

    def __init__(self, urls: Sequence[str], clock: Clock, counters: Counters, *, max_queued: int = 100_000,
                 **link_kwargs: Any) -> None:
        self._queue: queue.Queue[LinkPacket] = queue.Queue(max_queued)
        self._counters = counters
        self.links = [MavlinkLink(url, self._deliver, clock, counters, link_id=i, **link_kwargs)
                      for i, url in enumerate(urls)]
        self._by_name = {link.name: link for link in self.links}
        if len(self._by_name) != len(self.links):
            raise LinkError("opening links", f"the same link given twice in {list(urls)}")
        self._last_link: dict[int, MavlinkLink] = {}
        self._listeners: list[Callable[[LinkPacket], None]] = []
        self._injected = mavlink.MAVLink(None)

    def add_listener(self, listener: Callable[[LinkPacket], None]) -> None:
        """Also hand every packet to ``listener``, on the link's own thread (it must be quick)."""
        self._listeners.append(listener)

    def inject(self, frame: bytes, link: str, time_s: float) -> None:
        """Deliver one packet heard elsewhere (a PX4 vehicle's ACK on MAVSDK's link) as if on ``link``:
        it is recorded, translated and ingested like every other.  Thread-safe; bad bytes are counted."""
        try:
            msg = self._injected.decode(bytearray(frame))
        except Exception as exc:  # untrusted bytes
            self._counters.problem("bad_crc", f"{link}: bad MAVLink packet: {exc}")
            return
        try:
            self._queue.put_nowait(LinkPacket(tlog_time(time_s), link, msg, bytes(frame)))
        except queue.Full:
            self._counters.problem("link_queue_full", f"{link}: packet queue full, packet dropped")

    def link_named(self, name: str) -> MavlinkLink | None:
        return self._by_name.get(name)

    def start(self) -> LinkSet:
        try:
            for link in self.links:
                link.start()
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        for link in self.links:
            link.stop()

    def __enter__(self) -> LinkSet:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    def get(self, timeout_s: float) -> LinkPacket | None:
        """The next packet from any link, or None after ``timeout_s``."""
        try:
            return self._queue.get(timeout=max(0.0, timeout_s))
        except queue.Empty:
            return None

    def link_for(self, sysid: int) -> MavlinkLink | None:
        """The link system ``sysid`` was last heard on."""
        return self._last_link.get(sysid)

    def _deliver(self, packet: LinkPacket) -> None:  # on the link's own thread
        self._last_link[packet.msg.get_srcSystem()] = self._by_name[packet.link]
        for listener in self._listeners:
            try:
                listener(packet)
            except Exception:  # a bug in a listener must not kill the link
                _log.exception("link %s: a packet listener failed", packet.link)
        try:
            self._queue.put_nowait(packet)
        except queue.Full:
            self._counters.problem("link_queue_full", f"{packet.link}: packet queue full, packet dropped")
