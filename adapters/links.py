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
each vehicle's autopilot it hears for GLOBAL_POSITION_INT and ADSB_VEHICLE (every
``stream_interval_s``), POSITION_TARGET_GLOBAL_INT (its goal, every ``target_interval_s``),
MISSION_CURRENT and EXTENDED_SYS_STATE with MAV_CMD_SET_MESSAGE_INTERVAL on its first HEARTBEAT,
after every reconnect, and again (a bounded number of times) while no GLOBAL_POSITION_INT comes;
and reopens a connection that failed (a TCP link that drops, a serial device unplugged) with
exponential backoff, without ever blocking the caller or another link.

Against a hostile peer (docs/links.md, "What gcs sends"): a message that names a target is sent
only to a system and component that heartbeated on this link as a vehicle's autopilot
(:func:`gcs.vehicles.is_vehicle_heartbeat`), never to a broadcast id (system 0, component 0) or
gcs's own (:meth:`MavlinkLink.refusal`, checked in :meth:`MavlinkLink.send` itself); at most
``max_vehicles`` vehicles per link are asked (the fleet always), each at most
``stream_requests_max`` times without an answer, and all requests together at most
``max_requests_per_s`` datagrams a second (a token bucket).  A ``udpin`` link sends to a sender only
once it has sent valid MAVLink, keeps at most ``max_peers`` (autopilots first), forgets one silent for
``peer_timeout_s``, and sends a packet addressed to a system only to the peers that system was heard
from.  Log lines about peers and requests are rate-limited.
"""

from __future__ import annotations

import contextlib
import errno
import importlib
import logging
import math
import os
import queue
import re
import select
import socket
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any

from adapters import udp_batch
from adapters.framing import MavlinkFramer
from adapters.framing import _tables as framing_tables
from adapters.mav import mavlink
from adapters.signing import sign_outgoing
from adapters.tlog import PacketDecoder
from adapters.udp_batch import DatagramReader
from gcs.clock import Clock
from gcs.counters import Counters
from gcs.errors import LinkError
from gcs.vehicles import LIMIT_PARAMS, autopilot_family, is_vehicle_heartbeat

_log = logging.getLogger("gcs.links")

_READ_SIZE = 65536
_DRAIN_DATAGRAMS = 64  # datagrams read per wake-up, at most (then the link ticks again)
_DRAIN_BATCHES = 16  # with recvmmsg, reads of _DRAIN_DATAGRAMS per wake-up, at most
_GPI_ID = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
# A UDP source that sent _JUNK_RUN datagrams in a row without one valid packet is a junk source: only 1
# of its datagrams in _JUNK_SAMPLE is framed (the rest cost a recvfrom) until one holds a valid packet.
_JUNK_RUN, _JUNK_SAMPLE, _JUNK_SOURCES_MAX = 32, 16, 4096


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
MAVSDK_SYSID, MAVSDK_COMPID = 245, 190  # its MAVSDK instance's (the PX4 uplink)
OWN_SYSTEMS = frozenset({GCS_SYSID, MAVSDK_SYSID})  # systems gcs never addresses: they are gcs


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

    def write(self, data: bytes, target: int | None = None) -> int:
        """Write one packet (to the peers that carry system ``target``, on udpin); the datagrams written."""
        raise NotImplementedError

    def destinations(self, target: int | None) -> int:
        """How many datagrams a packet for ``target`` (None: untargeted) would cost now."""
        return 1 if self.can_send else 0

    def heard(self, sysids: set[int], rank: int, now_s: float) -> tuple[bool, bool]:
        """The last read held valid packets from ``sysids``: (its sender is a peer, it is a new one)."""
        return True, False

    def expire(self, now_s: float, timeout_s: float) -> list[Any]:
        """Forget the peers silent for ``timeout_s``; those forgotten."""
        return []

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _resolve(self, kind: socket.SocketKind) -> tuple[socket.AddressFamily, Any]:
        """IPv4 unless the host is an IPv6 literal, as mavutil: ``localhost`` must not become ::1
        while SITL listens on 127.0.0.1."""
        family = socket.AF_INET6 if ":" in self.addr.host else socket.AF_INET
        return family, socket.getaddrinfo(self.addr.host, self.addr.port, family, kind)[0][4]


@dataclass(slots=True)
class _Peer:
    """A udpin peer: an address that sent at least one valid MAVLink packet."""

    addr: Any
    last_heard_s: float  # time.monotonic()
    rank: int  # PEER_OTHER, PEER_AUTOPILOT or PEER_FLEET: who is kept when the table is full


PEER_OTHER, PEER_AUTOPILOT, PEER_FLEET = 0, 1, 2


class _Udp(_Transport):
    """``udpin`` binds and sends to the peers it has heard valid MAVLink from (at most ``max_peers``,
    each forgotten after ``peer_timeout_s`` of silence); a packet addressed to a system goes only to
    the peers that system was heard from.  ``udpout`` sends to its destination and reads whatever
    comes back."""

    datagrams = True

    def __init__(self, addr: LinkAddress, connect_timeout_s: float, write_timeout_s: float) -> None:
        super().__init__(addr, connect_timeout_s, write_timeout_s)
        self._listen = addr.scheme == "udpin"
        self.max_peers = 16
        self.receive_buffer_bytes = 0  # SO_RCVBUF as the kernel granted it
        self._dest: Any = None  # udpout's destination
        self._peers: dict[Any, _Peer] = {}  # udpin: address -> peer
        self._routes: dict[int, dict[Any, None]] = {}  # udpin: sysid -> the peers it was heard from
        self.source: Any = None  # the sender of the last datagram read

    @property
    def can_send(self) -> bool:
        return self.is_open and (self._dest is not None or bool(self._peers))

    @property
    def sock(self) -> socket.socket:
        assert self._sock is not None
        return self._sock

    @property
    def peers(self) -> list[Any]:
        return [self._dest] if self._dest is not None else list(self._peers)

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
        self.receive_buffer_bytes = _enlarge_receive_buffer(sock)
        self._sock = sock
        self._peers.clear()
        self._routes.clear()
        self._dest = None if self._listen else sockaddr
        self.connections += 1

    def read(self) -> bytes:
        assert self._sock is not None
        try:
            data, self.source = self._sock.recvfrom(_READ_SIZE)
        except (BlockingIOError, ConnectionRefusedError):
            return b""
        return data

    def heard(self, sysids: set[int], rank: int, now_s: float) -> tuple[bool, bool]:
        if not self._listen:
            return True, False
        addr = self.source
        peer = self._peers.get(addr)
        new = peer is None
        if peer is None:
            if len(self._peers) >= self.max_peers:
                # full: a peer that heartbeats as an autopilot (of the fleet) displaces the quietest lesser one
                victim = min(self._peers.values(), key=lambda p: (p.rank, p.last_heard_s))
                if victim.rank >= rank:
                    return False, False
                self._forget(victim.addr)
            peer = self._peers[addr] = _Peer(addr, now_s, rank)
        peer.last_heard_s = now_s
        peer.rank = max(peer.rank, rank)
        for sysid in sysids:
            self._routes.setdefault(sysid, {})[addr] = None
        return True, new

    def expire(self, now_s: float, timeout_s: float) -> list[Any]:
        silent = [p.addr for p in self._peers.values() if now_s - p.last_heard_s > timeout_s]
        for addr in silent:
            self._forget(addr)
        return silent

    def _forget(self, addr: Any) -> None:
        del self._peers[addr]
        for sysid in [s for s, peers in self._routes.items() if addr in peers]:
            del self._routes[sysid][addr]
            if not self._routes[sysid]:
                del self._routes[sysid]

    def _dests(self, target: int | None) -> list[Any]:
        if self._dest is not None:
            return [self._dest]
        if target is None:
            return list(self._peers)
        return list(self._routes.get(target, ()))

    def destinations(self, target: int | None) -> int:
        return len(self._dests(target)) if self.is_open else 0

    def write(self, data: bytes, target: int | None = None) -> int:
        assert self._sock is not None
        dests = self._dests(target)
        for dest in dests:
            self._sock.sendto(data, dest)
        return len(dests)

    def write_to(self, data: bytes, addr: Any) -> int:
        assert self._sock is not None
        self._sock.sendto(data, addr)
        return 1


UDP_RECEIVE_BUFFER_BYTES = 16 << 20  # asked for: a burst of junk, or of a busy airspace while a cycle runs, must fit
# Python's socket module lacks Linux's SO_RCVBUFFORCE (which may pass net.core.rmem_max, given CAP_NET_ADMIN)
_SO_RCVBUFFORCE = 33 if sys.platform.startswith("linux") else None


def _enlarge_receive_buffer(sock: socket.socket) -> int:
    """Ask for a UDP receive buffer of ``UDP_RECEIVE_BUFFER_BYTES`` (SO_RCVBUFFORCE if allowed, else
    SO_RCVBUF, which the kernel caps at net.core.rmem_max); what the kernel granted."""
    for opt in (getattr(socket, "SO_RCVBUFFORCE", _SO_RCVBUFFORCE), socket.SO_RCVBUF):
        if opt is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, UDP_RECEIVE_BUFFER_BYTES)
            break
        except OSError:
            continue
    return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))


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

    def write(self, data: bytes, target: int | None = None) -> int:
        assert self._sock is not None
        self._sock.sendall(data)
        return 1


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

    def write(self, data: bytes, target: int | None = None) -> int:
        assert self._client is not None
        self._client.sendall(data)
        return 1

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

    def write(self, data: bytes, target: int | None = None) -> int:
        self._port.write(data)
        return 1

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
    # the pymavlink message (never BAD_DATA: bad data is counted, not delivered); None for a packet of
    # the link's raw_ids, CRC-checked, left for the run loop to decode in blocks (unsigned MAVLink 2)
    msg: Any
    packet: bytes  # the raw packet, msg.get_msgbuf(), for recording

    @property
    def sysid(self) -> int:
        """The sending system's id."""
        return int(self.msg.get_srcSystem()) if self.msg is not None else self.packet[5]


# A raw packet's LinkPacket, built slot by slot, without the frozen dataclass's __init__ (one
# object.__setattr__ per field), which costs twice as much: the same object (tested equal).
_NEW_PACKET = object.__new__
_SET_PACKET = tuple(LinkPacket.__dict__[name].__set__ for name in ("time_s", "link", "msg", "packet"))


@dataclass
class _Streams:
    """What was asked of one autopilot, and whether it answers."""

    compid: int
    fleet: bool
    last_heartbeat_s: float  # time.monotonic()
    requests: int = 0  # rounds of stream requests sent since its last position
    last_request_s: float = 0.0  # time.monotonic()
    last_position_s: float | None = None
    gave_up: bool = False
    due: bool = True  # a round of stream requests waits for the request budget
    limits_due: bool = False  # its limit parameters wait to be read
    autopilot: int = 0  # MAV_AUTOPILOT of its heartbeat


def _is_autopilot(msg: Any) -> bool:
    return is_vehicle_heartbeat(msg.type, msg.autopilot, msg.get_srcComponent())


def target_refusal(sysid: int, compid: int | None, own_systems: frozenset[int] = OWN_SYSTEMS) -> str | None:
    """Why nothing may be addressed to system ``sysid``, component ``compid`` (None: the message names
    no component); None if the ids themselves may be addressed.  The broadcast ids (system 0,
    component 0) reach everyone on a link; ``own_systems`` are gcs's own (its links' and its MAVSDK
    instance's)."""
    if sysid == 0:
        return "system 0 is the broadcast id"
    if compid == 0:
        return "component 0 is the broadcast id"
    if sysid in own_systems:
        return f"system {sysid} is gcs's own"
    return None


class _TokenBucket:
    """At most ``rate_per_s`` on average, in bursts of at most ``rate_per_s`` (one second's worth)."""

    def __init__(self, rate_per_s: float) -> None:
        self.rate_per_s = rate_per_s
        self.capacity = max(1.0, rate_per_s)
        self._tokens = self.capacity
        self._at_s: float | None = None

    def take(self, cost: float, now_s: float) -> bool:
        """Spend ``cost`` if it is there (or the bucket is full: one burst may overdraw it)."""
        if self._at_s is not None:
            self._tokens = min(self.capacity, self._tokens + (now_s - self._at_s) * self.rate_per_s)
        self._at_s = now_s
        if self._tokens < cost and self._tokens < self.capacity:
            return False
        self._tokens -= cost
        return True

    def wait_s(self, cost: float) -> float:
        """How long until ``cost`` (capped at a full bucket) will be there."""
        return max(0.0, (min(cost, self.capacity) - self._tokens) / self.rate_per_s)


class _LogLimiter:
    """A log line per event, at most ``burst`` per ``window_s``; beyond that, one summary line per window."""

    def __init__(self, logger: logging.Logger, level: int, what: str, burst: int = 5, window_s: float = 10.0) -> None:
        self._logger, self._level, self._what = logger, level, what
        self._burst, self._window_s = burst, window_s
        self._window_end_s = -math.inf
        self._logged = 0
        self.suppressed = 0  # in the current window
        self.total = 0

    def __call__(self, now_s: float, fmt: str, *args: Any) -> None:
        self.flush(now_s)
        self.total += 1
        if self._logged < self._burst:
            self._logged += 1
            self._logger.log(self._level, fmt, *args)
        else:
            self.suppressed += 1

    def flush(self, now_s: float) -> None:
        """Close the window if it is over: the summary of the lines it did not log."""
        if now_s < self._window_end_s:
            return
        if self.suppressed:
            self._logger.log(self._level, "%s: %d more in the last %.0f s, not logged (%d in all)", self._what,
                             self.suppressed, self._window_s, self.total)
        self._window_end_s = now_s + self._window_s
        self._logged = self.suppressed = 0


class MavlinkLink:
    """One live MAVLink connection, read on its own thread (see the module docstring).

    Times that schedule the link itself (heartbeats, backoff, stream retries) are on
    ``time.monotonic``; every timestamp handed out (packets received and sent) is from
    the injected ``clock``.  A URL that is not a link raises :class:`LinkError` here.

    What it sends, and to whom, is bounded (see docs/links.md, "What gcs sends"): every message
    that names a target goes only to a system and component that heartbeated as a vehicle's
    autopilot on this link (:meth:`refusal`), never to a broadcast id or gcs's own.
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
                 max_requests_per_s: float = 20.0, raw_ids: frozenset[int] = frozenset(),
                 batch_sink: Callable[[list[LinkPacket]], None] | None = None) -> None:
        self.url = url
        self.name = name or url
        self.address = parse_link_url(url, baud)
        self.mav = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        if signing_key is not None:
            sign_outgoing(self.mav, signing_key, link_id)
        self.vehicles: dict[int, int] = {}  # sysid -> compid of the autopilots heard here (and addressable)
        self.received = 0
        self.sent = 0  # messages sent
        self.datagrams_sent = 0  # writes: a udpin message to several peers is several
        self._sink = sink
        self._clock = clock
        self._counters = counters
        self._on_sent = on_sent
        self._own_systems = OWN_SYSTEMS | {source_system}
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
        self._peer_timeout_s = peer_timeout_s  # a silent udpin peer, or a silent vehicle, is forgotten
        self._max_vehicles = max_vehicles
        self._budget = _TokenBucket(max_requests_per_s)
        self._transport = _TRANSPORTS[self.address.scheme](self.address, connect_timeout_s, write_timeout_s)
        if isinstance(self._transport, _Udp):
            self._transport.max_peers = max_peers
        # raw_ids: unsigned MAVLink 2 packets of these ids are delivered undecoded (LinkPacket.msg None)
        self._framer = MavlinkFramer(self._bad_data, raw_ids)
        self._raw_ids = raw_ids
        # UDP with raw ids (the run loop's links): many datagrams a call, framed at once (adapters.udp_batch)
        self._batch: DatagramReader | None = None
        if raw_ids and udp_batch.AVAILABLE and isinstance(self._transport, _Udp):
            udp_batch.ready()  # compiled (or loaded) before the first datagram
            self._batch = DatagramReader(_DRAIN_DATAGRAMS, _READ_SIZE)
            self._decoder = PacketDecoder()
            tables = framing_tables()
            self._extra = tables.known_extra
            self._crc = tables.crc
        self._batch_sink = batch_sink  # given: the packets of one read in one call, instead of sink per packet
        self._streams: dict[int, _Streams] = {}
        self._reported: set[tuple[str, int]] = set()  # (problem kind, sysid) already logged: at most 3 x 256
        self._junk: dict[Any, int] = {}  # UDP source -> datagrams in a row without a valid packet
        self._junk_logged: dict[Any, bool] = {}  # junk sources reported (to say when they are clear again)
        self._ignored: dict[int, float] = {}  # sysid given up on and replaced -> last heard (time.monotonic())
        self._send_lock = threading.Lock()
        self._stopping = threading.Event()
        self._drop = False  # set by a failed send: the link's thread reopens the connection
        self._connection = 0  # the transport's connection count last seen
        self._next_tick_s = 0.0  # time.monotonic() of the next heartbeat
        self._next_request_s = math.inf  # time.monotonic() when a waiting request may go
        self._thread: threading.Thread | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._log_peers = _LogLimiter(_log, logging.INFO, f"link {self.name}: peer changes")
        self._log_asks = _LogLimiter(_log, logging.INFO, f"link {self.name}: stream requests")
        self._log_quiet = _LogLimiter(_log, logging.WARNING, f"link {self.name}: vehicles that sent no position")

    # ------------------------------------------------------------------ public

    @property
    def connected(self) -> bool:
        """Whether a packet sent now would reach a peer."""
        return self._thread is not None and self._transport.can_send

    @property
    def local_address(self) -> tuple[Any, ...] | None:
        """The local socket address (e.g. the port a ``udpin:HOST:0`` link bound)."""
        return self._transport.local_address

    @property
    def peers(self) -> list[Any]:
        """The addresses a UDP link sends to (udpin: its current peers; udpout: its destination)."""
        return self._transport.peers if isinstance(self._transport, _Udp) else []

    @property
    def receive_buffer_bytes(self) -> int:
        """A UDP link's SO_RCVBUF as the kernel granted it (0: not UDP, or not open)."""
        return self._transport.receive_buffer_bytes if isinstance(self._transport, _Udp) else 0

    def refusal(self, sysid: int, compid: int | None) -> str | None:
        """Why this link must not send a message addressed to ``sysid``/``compid`` (None: it may).
        The one rule for every targeted message sent here: the ids are not broadcast or gcs's own
        (:func:`target_refusal`), and they are an autopilot that heartbeated as a vehicle on this link."""
        why = target_refusal(sysid, compid, self._own_systems)
        if why is not None:
            return why
        known = self.vehicles.get(sysid)
        if known is None:
            return f"system {sysid} has not heartbeated as a vehicle's autopilot on this link"
        if compid is not None and compid != known:
            return f"component {compid} of system {sysid} is not its autopilot (component {known})"
        return None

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
        now_s = time.monotonic() + 3600.0  # every window is over: say what was not logged
        for limiter in (self._log_peers, self._log_asks, self._log_quiet):
            limiter.flush(now_s)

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
        to ``on_sent``.  Thread-safe.  :class:`LinkError` if it cannot be written, or if it names
        a target this link must not address (:meth:`refusal`; counted as ``link_refused_target``)."""
        self._send(msg)

    def _send(self, msg: Any, to: Any = None) -> int:
        """:meth:`send`; ``to``: this one udpin peer only.  The datagrams written."""
        operation = f"sending {msg.get_type()} on link {self.name}"
        target = getattr(msg, "target_system", None)
        if target is not None:
            why = self.refusal(target, getattr(msg, "target_component", None))
            if why is not None:
                self._counters.problem("link_refused_target", f"{self.name}: {msg.get_type()} to system {target} "
                                       f"component {getattr(msg, 'target_component', '-')} not sent: {why}")
                raise LinkError(operation, f"refused: {why}")
        with self._send_lock:
            if not self.connected:
                raise LinkError(operation, "not connected")
            packet = bytes(msg.pack(self.mav))
            self.mav.seq = (self.mav.seq + 1) % 256
            try:
                if to is not None and isinstance(self._transport, _Udp):
                    written = self._transport.write_to(packet, to)
                else:
                    written = self._transport.write(packet, target)
            except OSError as exc:
                self._drop = not self._transport.datagrams
                self._wake()
                raise LinkError(operation, str(exc)) from exc
            if written == 0:
                raise LinkError(operation, f"no peer carries system {target}")
            self.sent += 1
            self.datagrams_sent += written
            if self._on_sent is not None:
                self._on_sent(self._clock.now_s(), packet)
            return written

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
        """One turn of an open link: greet a new connection, tick, send waiting requests, read what came."""
        self._check_connection()
        now_s = time.monotonic()
        if now_s >= self._next_tick_s:
            self._tick(now_s)
            self._next_tick_s = now_s + self._heartbeat_period_s
        if now_s >= self._next_request_s:
            self._send_requests(now_s)
        wake_s = min(self._next_tick_s, self._next_request_s)
        if self._wait(self._transport.fileno(), wake_s - now_s):
            self._read()
        if self._drop:
            self._close("a write failed")

    def _open(self) -> None:
        self._transport.open(self._wait_writable)
        self._drop = False
        if isinstance(self._transport, _Udp):
            got = self._transport.receive_buffer_bytes
            _log.info("link %s: UDP receive buffer %d bytes (asked for %d%s)", self.name, got,
                      UDP_RECEIVE_BUFFER_BYTES, "" if got >= UDP_RECEIVE_BUFFER_BYTES else
                      "; the kernel caps it at net.core.rmem_max")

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
        """What came: on UDP, up to ``_DRAIN_DATAGRAMS`` datagrams that are waiting."""
        packets: list[LinkPacket] = []
        try:
            if self._batch is not None and isinstance(self._transport, _Udp) and self._transport.is_open:
                # Drained while this thread holds the GIL: the run loop may hold it for the next 5 ms
                # (sys.getswitchinterval), in which a busy airspace sends a hundred datagrams or more.
                for _ in range(_DRAIN_BATCHES):
                    if self._read_batch(self._batch, self._transport, packets) < _DRAIN_DATAGRAMS:
                        break
                return
            for _ in range(_DRAIN_DATAGRAMS if self._transport.datagrams else 1):
                try:
                    data = self._transport.read()
                except OSError as exc:
                    self._close(str(exc) or type(exc).__name__)
                    return
                self._check_connection()  # before what the new connection said
                if not data:
                    return
                self._take(data, packets)
        finally:
            self._deliver(packets)

    def _deliver(self, packets: list[LinkPacket]) -> None:
        """Hand what one read brought on: to ``batch_sink`` at once, or to ``sink`` one by one."""
        if not packets:
            return
        if self._batch_sink is not None:
            try:
                self._batch_sink(packets)
            except Exception:  # a bug downstream must not kill the link
                _log.exception("link %s: the packet sink failed", self.name)
            return
        for packet in packets:
            try:
                self._sink(packet)
            except Exception:  # a bug downstream must not kill the link
                _log.exception("link %s: the packet sink failed", self.name)

    def _read_batch(self, batch: DatagramReader, udp: _Udp, packets: list[LinkPacket]) -> int:
        """Up to ``_DRAIN_DATAGRAMS`` waiting datagrams in one call, framed at once
        (:mod:`adapters.udp_batch`); a datagram that is not clean goes to :meth:`_take`, and each
        run of clean ones from one sender to :meth:`_heard` at once.  Returns how many were read."""
        try:
            m = batch.read(udp.sock)
        except OSError as exc:
            self._close(str(exc) or type(exc).__name__)
            return 0
        self._check_connection()
        if not m:
            return 0
        kinds, cols, _ = udp_batch.frame(batch.data, batch.size, batch.lengths, m, self._extra, self._crc)
        kind = kinds.tolist()
        dg, off, length, msgid = cols[0].tolist(), cols[1].tolist(), cols[2].tolist(), cols[3].tolist()
        dg.append(m)  # a sentinel
        view, raw_ids, decode = batch.view, self._raw_ids, self._decoder.decode
        clean, empty = udp_batch.CLEAN, udp_batch.EMPTY
        k = 0  # the next clean packet
        junk = self._junk  # sources of datagrams without a valid packet lately: each datagram judged as before
        for first, end, source in batch.senders(m):
            d = first
            while d < end:
                if kind[d] != clean or source in junk:
                    if kind[d] != empty:
                        udp.source = source
                        self._take(batch.datagram(d), packets)
                    d += 1
                    while dg[k] < d:  # a clean datagram taken that way: its packets were taken with it
                        k += 1
                    continue
                stop = d + 1  # a run of clean datagrams (which cannot make the source junk)
                while stop < end and kind[stop] == clean:
                    stop += 1
                msgs: list[Any] = []
                while dg[k] < stop:
                    packet = bytes(view[off[k]:off[k] + length[k]])
                    if msgid[k] in raw_ids:
                        msgs.append(packet)
                    else:
                        try:
                            msgs.append(decode(packet, msgid[k]))
                        except Exception as exc:  # untrusted bytes (its CRC checked out)
                            self._bad_data("bad_crc", f"bad MAVLink packet: {exc}")
                    k += 1
                if msgs:
                    udp.source = source
                    self._heard(source, msgs, packets, stop - d)
                d = stop
        return m

    def _take(self, data: bytes, packets: list[LinkPacket]) -> None:
        """Frame ``data`` and note what it holds; its packets go on ``packets``."""
        source = getattr(self._transport, "source", None)  # a UDP datagram's sender
        if source is not None and self._skip_junk(source):
            return
        msgs = self._framer.feed(data, datagram=self._transport.datagrams)
        if source is not None:
            self._note_junk(source, bool(msgs))
        if msgs:  # junk makes nobody a peer
            self._heard(source, msgs, packets)

    def _heard(self, source: Any, msgs: list[Any], packets: list[LinkPacket], datagrams: int = 1) -> None:
        """The packets of one read of ``source`` (``datagrams`` of them): its peer noted, and on ``packets``."""
        now_s = time.monotonic()
        rank = PEER_OTHER
        raw = bytes
        for msg in msgs:
            if type(msg) is not raw and msg.get_type() == "HEARTBEAT" and _is_autopilot(msg):
                rank = max(rank, PEER_FLEET if msg.get_srcSystem() in self._limits_for else PEER_AUTOPILOT)
        sysids = {m[5] if type(m) is raw else m.get_srcSystem() for m in msgs}  # a raw packet is MAVLink 2
        with self._send_lock:  # a send on another thread reads the peers and routes
            accepted, new_peer = self._transport.heard(sysids, rank, now_s)
        if new_peer:
            self._log_peers(now_s, "link %s: new peer %s", self.name, source)
            self._greet(source)
        elif not accepted:
            for _ in range(datagrams):
                self._counters.problem("link_peers_full", f"{self.name}: {source} not added as a peer: the "
                                       f"table is full ({len(self.peers)} peers, [links] max_peers)")
        time_s = tlog_time(self._clock.now_s())  # as a recording stores it: a replay sees the same times
        self.received += len(msgs)
        name = self.name
        new_packet, (set_time, set_link, set_msg, set_packet) = _NEW_PACKET, _SET_PACKET
        for msg in msgs:
            if type(msg) is raw:
                if accepted and msg[7] == _GPI_ID and not msg[8] and not msg[9]:
                    self._position_heard(msg[5], now_s)
                pkt = new_packet(LinkPacket)  # LinkPacket(time_s, name, None, msg), slot by slot (see _SET_PACKET)
                set_time(pkt, time_s)
                set_link(pkt, name)
                set_msg(pkt, None)
                set_packet(pkt, msg)
                packets.append(pkt)
            else:
                if accepted:
                    self._note(msg, now_s, new_peer)
                packets.append(LinkPacket(time_s, name, msg, bytes(msg.get_msgbuf())))

    def _skip_junk(self, source: Any) -> bool:
        """Whether to drop this datagram of ``source`` unread: it is a junk source (``_JUNK_RUN`` datagrams
        in a row without a valid packet), and this is not one of the 1 in ``_JUNK_SAMPLE`` still framed."""
        run = self._junk.get(source, 0)
        if run < _JUNK_RUN or run % _JUNK_SAMPLE == 0:
            return False
        self._junk[source] = run + 1
        self._counters.count("link_junk_skipped")
        return True

    def _note_junk(self, source: Any, valid: bool) -> None:
        if valid:
            if self._junk.pop(source, None) is not None and self._junk_logged.pop(source, False):
                _log.info("link %s: %s sends valid MAVLink again: every datagram of it is read", self.name, source)
            return
        if source not in self._junk and len(self._junk) >= _JUNK_SOURCES_MAX:
            oldest = next(iter(self._junk))
            del self._junk[oldest]
            self._junk_logged.pop(oldest, None)
        run = self._junk[source] = self._junk.get(source, 0) + 1
        if run == _JUNK_RUN:
            self._junk_logged[source] = True
            self._counters.problem("link_junk_source", f"{self.name}: {source} sent {run} datagrams in a row "
                                   f"without a valid MAVLink packet; only 1 in {_JUNK_SAMPLE} of its datagrams "
                                   "is read until one holds a valid packet")

    def _greet(self, peer: Any) -> None:
        """Our HEARTBEAT to a new udpin peer alone (mavsdk and MAVProxy wait for it)."""
        try:
            self._send(self._heartbeat(), to=peer)
        except LinkError as exc:
            _log.warning("%s", exc)

    def _heartbeat(self) -> Any:
        return self.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                         mavlink.MAV_STATE_ACTIVE)

    def _bad_data(self, kind: str, problem: str) -> None:
        self._counters.problem(kind, f"{self.name}: {problem}")

    def _check_connection(self) -> None:
        if self._transport.connections != self._connection:
            self._connection = self._transport.connections
            _log.info("link %s: connected", self.name)
            for streams in self._streams.values():  # a new connection may be a rebooted vehicle: ask again
                self._ask_again(streams)
            self._next_tick_s = time.monotonic()  # and greet it now

    def _ask_again(self, streams: _Streams) -> None:
        streams.requests, streams.gave_up, streams.due = 0, False, True
        self._next_request_s = min(self._next_request_s, time.monotonic())

    def _note(self, msg: Any, now_s: float, new_peer: bool) -> None:
        kind = msg.get_type()
        sysid = msg.get_srcSystem()
        if kind == "HEARTBEAT" and _is_autopilot(msg):
            self._autopilot_heartbeat(msg, sysid, msg.get_srcComponent(), now_s, new_peer)
        elif kind == "GLOBAL_POSITION_INT":
            self._position_heard(sysid, now_s)

    def _position_heard(self, sysid: int, now_s: float) -> None:
        self._ignored.pop(sysid, None)  # it answers after all
        streams = self._streams.get(sysid)
        if streams is not None:
            streams.last_position_s = now_s
            streams.requests = 0
            streams.gave_up = False

    def _autopilot_heartbeat(self, msg: Any, sysid: int, compid: int, now_s: float, new_peer: bool) -> None:
        """A vehicle's autopilot heartbeated: admit it and ask it for its streams.  The fleet is always
        admitted; other vehicles while fewer than [links] max_vehicles are known here, or in the place
        of one that never answered (given up on: it is then ignored until it sends a position or falls
        silent for ``peer_timeout_s``).  A system
        has one autopilot: another component that heartbeats as one is ignored."""
        streams = self._streams.get(sysid)
        if streams is not None:
            if streams.compid == compid:
                streams.last_heartbeat_s = now_s
                if new_peer:  # heard from a new address: perhaps it restarted; ask it (and only it) again
                    self._ask_again(streams)
            else:
                self._problem_once("link_second_autopilot", sysid, lambda: f"system {sysid} component {compid} "
                                   f"heartbeats as its autopilot, but component {streams.compid} does; ignored")
            return
        why = target_refusal(sysid, compid, self._own_systems)
        if why is not None:
            self._problem_once("link_heartbeat_refused", sysid, lambda: f"a HEARTBEAT of an autopilot from "
                               f"system {sysid} component {compid}: {why}; gcs will not address it")
            return
        fleet = sysid in self._limits_for
        if not fleet:
            if sysid in self._ignored:
                self._ignored[sysid] = now_s  # ignored until silent for peer_timeout_s (or it sends a position)
                return
            others = [(s, st) for s, st in self._streams.items() if not st.fleet]
            if len(others) >= self._max_vehicles:
                quiet = [(st.last_request_s, s) for s, st in others if st.gave_up]
                if not quiet:
                    self._problem_once("link_vehicles_full", sysid, lambda: f"system {sysid} heartbeats as a "
                                       f"vehicle, but {len(others)} vehicles are known here already ([links] "
                                       "max_vehicles); gcs will not ask it for its streams")
                    return
                _, victim = min(quiet)
                self._forget_vehicle(victim)
                self._ignored[victim] = now_s
                self._counters.count("link_vehicles_replaced")
        self._streams[sysid] = _Streams(compid, fleet, now_s, limits_due=fleet, autopilot=msg.autopilot)
        self.vehicles[sysid] = compid
        self._next_request_s = min(self._next_request_s, now_s)

    def _problem_once(self, kind: str, sysid: int, message: Callable[[], str]) -> None:
        """Count a problem with system ``sysid``'s heartbeats; its message only the first time (a flood
        repeats the same heartbeats: counting them must stay cheap)."""
        if (kind, sysid) in self._reported:
            self._counters.count(kind)
        else:
            self._reported.add((kind, sysid))
            self._counters.problem(kind, f"{self.name}: {message()} (reported once per system)")

    def _forget_vehicle(self, sysid: int) -> None:
        del self._streams[sysid]
        self.vehicles.pop(sysid, None)

    def _tick(self, now_s: float) -> None:
        """Once a heartbeat period: our HEARTBEAT, forget what fell silent, and retry stream requests
        not yet answered."""
        self._send_quietly(self._heartbeat())
        with self._send_lock:
            forgotten = self._transport.expire(now_s, self._peer_timeout_s)
        for addr in forgotten:
            self._log_peers(now_s, "link %s: peer %s silent for %.0f s, forgotten", self.name, addr,
                            self._peer_timeout_s)
        for sysid in [s for s, t_s in self._ignored.items() if now_s - t_s > self._peer_timeout_s]:
            del self._ignored[sysid]
        for sysid in [s for s, st in self._streams.items() if now_s - st.last_heartbeat_s > self._peer_timeout_s]:
            self._forget_vehicle(sysid)
            self._log_peers(now_s, "link %s: vehicle %d silent for %.0f s, forgotten", self.name, sysid,
                            self._peer_timeout_s)
        for sysid, streams in self._streams.items():
            quiet_since_s = max(streams.last_request_s, streams.last_position_s or 0.0)
            if streams.due or now_s - quiet_since_s < self._stream_retry_s or streams.gave_up:
                continue
            if streams.requests < self._stream_requests_max:
                streams.due = True
                self._next_request_s = min(self._next_request_s, now_s)
            else:
                streams.gave_up = True
                self._log_quiet(now_s, "link %s: vehicle %d sent no GLOBAL_POSITION_INT after %d requests",
                                self.name, sysid, streams.requests)
        for limiter in (self._log_peers, self._log_asks, self._log_quiet):
            limiter.flush(now_s)

    def _send_requests(self, now_s: float) -> None:
        """The requests that wait, as far as the budget ([links] max_requests_per_s) allows: the fleet's first,
        then first requests, then retries (a vehicle that does not answer waits behind one not yet asked)."""
        self._next_request_s = math.inf
        waiting = sorted((s for s in self._streams.items() if s[1].due or s[1].limits_due),
                         key=lambda s: (not s[1].fleet, s[1].requests > 0))  # the fleet, then first requests
        for sysid, streams in waiting:
            if not self._transport.can_send:
                self._next_request_s = now_s + self._heartbeat_period_s  # nobody to hear yet
                return
            msgs = (self._stream_requests(sysid, streams) if streams.due else []) + \
                (self._limit_requests(sysid, streams) if streams.limits_due else [])
            cost = len(msgs) * self._transport.destinations(sysid)
            if not self._budget.take(cost, now_s):
                self._next_request_s = now_s + self._budget.wait_s(cost)
                return
            if streams.due:
                streams.due = False
                streams.requests += 1
                streams.last_request_s = now_s
                self._log_asks(now_s, "link %s: asking vehicle %d (component %d) for %s (request %d)", self.name,
                               sysid, streams.compid, ", ".join(
                                   f"{mavlink.mavlink_map[msgid].msgname} every {us:.0f} us"
                                   for msgid, us in self._intervals_us), streams.requests)
            streams.limits_due = False
            for msg in msgs:
                self._send_quietly(msg)

    def _stream_requests(self, sysid: int, streams: _Streams) -> list[Any]:
        return [self.mav.command_long_encode(sysid, streams.compid, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                             msgid, interval_us, 0, 0, 0, 0, 0)
                for msgid, interval_us in self._intervals_us]

    def _limit_requests(self, sysid: int, streams: _Streams) -> list[Any]:
        """PARAM_REQUEST_READ of the parameters that bound what a fleet vehicle can fly."""
        return [self.mav.param_request_read_encode(sysid, streams.compid, name.encode(), -1)
                for name in LIMIT_PARAMS.get(autopilot_family(streams.autopilot), ())]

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
                 wake_only: bool = False, **link_kwargs: Any) -> None:
        self._queue: queue.Queue[LinkPacket] = queue.Queue(max_queued)
        # wake_only: the packets reach only the listeners (the run loop takes them from its recorder), and
        # :meth:`wait` says that some arrived; nothing is queued for :meth:`get`
        self._wake_only = wake_only
        self._arrived = threading.Event()
        self._counters = counters
        self.links = [MavlinkLink(url, self._deliver, clock, counters, link_id=i, batch_sink=self._deliver_batch,
                                  **link_kwargs) for i, url in enumerate(urls)]
        self._by_name = {link.name: link for link in self.links}
        if len(self._by_name) != len(self.links):
            raise LinkError("opening links", f"the same link given twice in {list(urls)}")
        self._last_link: dict[int, MavlinkLink] = {}
        self._listeners: list[Callable[[LinkPacket], None]] = []
        self._batch_listeners: list[Callable[[list[LinkPacket]], None]] = []
        self._injected = mavlink.MAVLink(None)

    def add_listener(self, listener: Callable[[LinkPacket], None]) -> None:
        """Also hand every packet to ``listener``, on the link's own thread (it must be quick)."""
        self._listeners.append(listener)

    def add_batch_listener(self, listener: Callable[[list[LinkPacket]], None]) -> None:
        """Also hand the packets of each read (in order) to ``listener`` at once, on the link's thread,
        before the per-packet listeners."""
        self._batch_listeners.append(listener)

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

    def wait(self, timeout_s: float) -> bool:
        """(``wake_only``) Whether packets arrived since the last call, waiting up to ``timeout_s`` for some."""
        arrived = self._arrived.wait(max(0.0, timeout_s))
        self._arrived.clear()  # a packet delivered after this is in its listeners already: the caller sees it
        return arrived

    def get(self, timeout_s: float) -> LinkPacket | None:
        """The next packet from any link, or None after ``timeout_s``."""
        try:
            return self._queue.get(timeout=max(0.0, timeout_s))
        except queue.Empty:
            return None

    def link_for(self, sysid: int) -> MavlinkLink | None:
        """The link system ``sysid`` was last heard on, among those it heartbeated on as a vehicle's
        autopilot (the only links that will address it)."""
        return self._last_link.get(sysid)

    def _deliver(self, packet: LinkPacket) -> None:  # on the link's own thread
        self._deliver_batch([packet])

    def _deliver_batch(self, packets: list[LinkPacket]) -> None:  # on the link's own thread
        link = self._by_name[packets[0].link]
        vehicles = link.vehicles
        if vehicles:
            for packet in packets:
                sysid = packet.sysid
                if sysid in vehicles:
                    self._last_link[sysid] = link
        for batch_listener in self._batch_listeners:
            try:
                batch_listener(packets)
            except Exception:  # a bug in a listener must not kill the link
                _log.exception("link %s: a packet listener failed", link.name)
        for packet in packets:
            for listener in self._listeners:
                try:
                    listener(packet)
                except Exception:  # a bug in a listener must not kill the link
                    _log.exception("link %s: a packet listener failed", packet.link)
            if not self._wake_only:
                try:
                    self._queue.put_nowait(packet)
                except queue.Full:
                    self._counters.problem("link_queue_full", f"{packet.link}: packet queue full, packet dropped")
        if self._wake_only:
            self._arrived.set()
