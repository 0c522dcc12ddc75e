"""The PX4 command uplink: flies the core's :class:`~gcs.orders.Orders` through MAVSDK's offboard plugin.

One :class:`Px4Uplink` serves every PX4 vehicle of the fleet.  It owns its thread, like
MAVSDK's offboard plugin owns its timer: :meth:`Px4Uplink.apply` only swaps in the new
orders, and the thread, every ``1 / command_rate_hz`` seconds of the injected clock,
acts on them:

* **COMMAND**: take the vehicle over (once) and fly the setpoint in force now.  The
  takeover streams the setpoint first (``Offboard.set_velocity_ned``: MAVSDK then
  re-sends it at 20 Hz by itself) for ``prestream_s`` (PX4 engages OFFBOARD only after
  the stream has lasted more than a second), then asks for OFFBOARD
  (``Offboard.start_async``: DO_SET_MODE main 6) and retries with exponential backoff
  while it is refused.  Each tick sends the setpoint in force (north/east velocity,
  ``vel_down`` 0, yaw = compass course); with none in force (before the first or past
  the last) it holds: zero velocity, the last yaw.  If the vehicle leaves OFFBOARD by
  itself into HOLD or MISSION (PX4's setpoint-loss failsafe, say) it is taken over
  again; into any other mode (a pilot in POSCTL, RTL ...) it is dropped: the stream
  stops, an ``alarm`` is raised and nothing more is sent until the core says otherwise.
* **RELEASE**: hand back in ``restore_mode``.  MISSION (``Mission.start_mission_async``:
  DO_SET_MODE AUTO.MISSION, resuming at the current mission item) or any other mode
  name of :mod:`adapters.modes` (DO_SET_MODE through ``MavlinkDirect``) is asked for while
  a zero-velocity setpoint still streams, and the stream ends only once the vehicle has
  accepted: it is never left in OFFBOARD without setpoints.  HOLD is
  ``Offboard.stop_async`` (the stream stops, DO_SET_MODE AUTO.LOITER).  A vehicle that
  never got into OFFBOARD only has its stream stopped: its mode was never changed.
* **LET_GO**: stop at once, with no mode change: the Offboard plugin is destroyed (that
  ends MAVSDK's stream without a command) and the gate below drops anything MAVSDK
  still has queued for the vehicle (a DO_SET_MODE being retried, say).
* A vehicle that vanishes from the orders while commanded is released.
* :meth:`Px4Uplink.stop` releases every vehicle still commanded (bounded by
  ``stop_timeout_s``), then closes MAVSDK.

**Never blocking.** Every MAVSDK call on the uplink's thread returns at once: setpoints
are plain sends and mode changes are the ``*_async`` variants, whose results (MAVSDK
bounds them: 4 sends 0.5 s apart, then TIMEOUT) come back on MAVSDK's callback thread
and are queued to the uplink's thread.  One thread then serialises everything per
vehicle with no locks around MAVSDK calls and no thread per vehicle, and no vehicle's
pending command can delay another vehicle's setpoints.

**The gate.** MAVSDK's connection is a ``raw://`` one and this module does its UDP:
it binds ``udpin://HOST:PORT`` (PX4 SITL instance i sends to 14540 + i) or sends to
``udpout://HOST:PORT``, passes MAVSDK only what fleet systems send (so MAVSDK never
discovers, and never asks anything of, another system), and routes what MAVSDK sends
by its ``target_system``: to the fleet vehicle's own peer, or, for untargeted
messages (MAVSDK's HEARTBEAT), to every fleet peer.  Anything addressed to
another system, and any broadcast command, is dropped, logged and counted: gcs
never sends a command to a system outside the fleet.  Nothing addressed to a broadcast
id (system 0 or component 0) leaves either: MAVSDK's PING to 0/0 every 5 s is dropped
quietly (counted as ``uplink_px4_broadcast_quiet_drops``).

Telemetry for the core still comes from the vehicle's GCS link (the daemon's
:class:`~adapters.links.MavlinkLink` s); this connection carries commands, plus the
HEARTBEATs the uplink reads the vehicle's mode from.  See ``docs/px4.md``.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import select
import socket
import struct
import threading
import time
from collections.abc import Callable, Collection, Iterable, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from types import TracebackType
from typing import Any

from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.mavlink_direct import MavlinkDirect, MavlinkMessage
from mavsdk.plugins.mission import Mission
from mavsdk.plugins.offboard import Offboard, VelocityNedYaw

from adapters.framing import split_datagram
from adapters.links import LinkAddress, parse_link_url
from adapters.mav import mavlink
from adapters.modes import custom_mode, mode_name
from gcs.clock import Clock
from gcs.counters import Counters
from gcs.errors import LinkError
from gcs.events import AckEvent, AlarmEvent
from gcs.model import vehicle_track_id
from gcs.orders import Autopilot, OrderKind, Orders, Setpoint, VehicleOrder

_log = logging.getLogger("gcs.uplink.px4")

_V2 = 0xFD  # MAVLink 2 magic
_MAV_COMP_ID_AUTOPILOT1 = 1
_MAV_AUTOPILOT_PX4 = 12
_MODE_FLAG_CUSTOM = 1
_MODE_FLAG_ARMED = 128
_MAV_CMD_DO_SET_MODE = 176
_COMMAND_MESSAGES = frozenset({"COMMAND_LONG", "COMMAND_INT"})
_READ_SIZE = 65536

DEFAULT_TAKEOVER_MODES: tuple[str, ...] = ("MISSION", "HOLD", "OFFBOARD")
"""PX4 modes a vehicle may be taken over from (the issue's default): never a manual one."""

RETAKE_MODES: frozenset[str] = frozenset({"HOLD", "MISSION"})
"""Modes a commanded vehicle may fall into by itself and still be taken over again (setpoint-loss failsafe)."""


# --------------------------------------------------------------------------- URLs

def parse_mavsdk_url(url: str) -> LinkAddress:
    """Parse a MAVSDK-style UDP connection URL: ``udpin://HOST:PORT``, ``udpout://HOST:PORT``,
    or the older ``udp://[HOST]:PORT`` (= udpin, HOST defaulting to 0.0.0.0).

    :class:`LinkError` naming ``url`` for anything else (TCP and serial are not served).
    """
    scheme, sep, rest = url.partition("://")
    if not sep or scheme not in ("udpin", "udpout", "udp"):
        raise LinkError(f"opening MAVSDK connection {url}",
                        "expected udpin://HOST:PORT or udpout://HOST:PORT (PX4 SITL: udpin://0.0.0.0:14540+i)")
    if scheme == "udp" and rest.startswith(":"):
        rest = "0.0.0.0" + rest
    try:
        addr = parse_link_url(f"{scheme}:{rest}")
    except LinkError as exc:
        raise LinkError(f"opening MAVSDK connection {url}", f"expected {scheme}://HOST:PORT") from exc
    return addr


# --------------------------------------------------------------------------- framing

def split_frames(data: bytes) -> tuple[list[tuple[int, int, int, bytes]], int]:
    """Cut a datagram into MAVLink frames without decoding them: ``[(sysid, compid, msgid, frame)]``
    and the number of bytes that were not a whole frame.  The one framer's
    (:func:`adapters.framing.split_datagram`): each frame's CRC is checked, and a frame of an id
    the dialect does not know is bad data (its CRC cannot be checked), so a fake or damaged
    header never swallows the fleet frame behind it; junk costs a few ns a byte."""
    packets, junk = split_datagram(data)
    return [(sysid, compid, msgid, data[start:start + length])
            for start, length, msgid, sysid, compid in packets], junk


def _heartbeat_fields(frame: bytes) -> tuple[int, int, int]:
    """``(custom_mode, autopilot, base_mode)`` of a HEARTBEAT frame (MAVLink 2 trims trailing zeros)."""
    start = 10 if frame[0] == _V2 else 6
    payload = bytes(frame[start:start + frame[1]]).ljust(9, b"\0")
    custom, _type, autopilot, base = struct.unpack_from("<IBBB", payload)
    return custom, autopilot, base


# --------------------------------------------------------------------------- the gate

@dataclass
class _Socket:
    url: str
    sock: socket.socket
    remote: Any | None  # udpout: the fixed destination


_MSG_COMMAND_ACK = 77


class _Gate:
    """MAVSDK's raw connection: UDP in and out, fleet-only in both directions (see the module docstring)."""

    def __init__(self, urls: Sequence[str], fleet: frozenset[int], counters: Counters,
                 on_sent: Callable[[int | None, bytes], None] | None) -> None:
        self._fleet = fleet
        self._counters = counters
        self._on_sent = on_sent
        self._addrs = [(url, parse_mavsdk_url(url)) for url in urls]
        self._socks: list[_Socket] = []
        self._peers: dict[int, tuple[socket.socket, Any]] = {}  # sysid -> where it was last heard
        self._silenced: set[int] = set()
        self._lock = threading.Lock()
        self._decoder = mavlink.MAVLink(None)
        self.sent: dict[int, int] = {}  # sysid -> messages sent addressed to it (for tests and stats)

    def open(self) -> None:
        for url, addr in self._addrs:
            family = socket.AF_INET6 if ":" in addr.host else socket.AF_INET
            sockaddr = socket.getaddrinfo(addr.host, addr.port, family, socket.SOCK_DGRAM)[0][4]
            sock = socket.socket(family, socket.SOCK_DGRAM)
            try:
                if addr.scheme == "udpin":
                    sock.bind(sockaddr)
            except OSError as exc:
                sock.close()
                self.close()
                raise LinkError(f"opening MAVSDK connection {url}", str(exc)) from exc
            sock.setblocking(False)
            self._socks.append(_Socket(url, sock, sockaddr if addr.scheme == "udpout" else None))

    def close(self) -> None:
        with self._lock:
            for s in self._socks:
                s.sock.close()
            self._socks = []
            self._peers.clear()

    def local_addresses(self) -> list[Any]:
        return [s.sock.getsockname() for s in self._socks]

    def fileno_map(self) -> dict[int, _Socket]:
        return {s.sock.fileno(): s for s in self._socks}

    def silence(self, sysid: int, on: bool) -> None:
        with self._lock:
            if on:
                self._silenced.add(sysid)
            else:
                self._silenced.discard(sysid)

    def receive(self, s: _Socket) -> list[tuple[int, int, int, bytes]]:
        """Read one datagram; its fleet frames (the others are dropped and counted)."""
        try:
            data, peer = s.sock.recvfrom(_READ_SIZE)
        except (BlockingIOError, ConnectionRefusedError, InterruptedError):
            return []
        except OSError as exc:
            self._counters.problem("uplink_px4_socket", f"MAVSDK connection {s.url}: {exc}")
            return []
        frames, junk = split_frames(data)
        if junk:
            self._counters.problem("uplink_px4_garbage", f"MAVSDK connection {s.url}: {junk} bytes that are not "
                                   "MAVLink frames")
        kept = []
        for frame in frames:
            if frame[0] in self._fleet:
                kept.append(frame)
            else:
                self._counters.count("uplink_px4_foreign_frames")
        if kept:
            with self._lock:
                for sysid, _compid, _msgid, _frame in kept:
                    self._peers[sysid] = (s.sock, peer)
        return kept

    def send(self, data: bytes) -> None:
        """MAVSDK's raw-bytes callback (any MAVSDK thread): route one message or drop it."""
        try:
            with self._lock:
                msg = self._decoder.decode(bytearray(data))
                name = msg.get_type()
                target = getattr(msg, "target_system", None)
                if target == 0 or getattr(msg, "target_component", None) == 0:
                    # addressed to a broadcast id: never sent (MAVSDK's PING to 0/0 every 5 s is dropped quietly)
                    if name in _COMMAND_MESSAGES or name.startswith("SET_"):
                        self._refuse(f"a broadcast {name}", "uplink_px4_broadcast_dropped")
                    else:
                        self._counters.count("uplink_px4_broadcast_quiet_drops")
                    return
                if target is None:  # untargeted (MAVSDK's HEARTBEAT): to every fleet peer
                    dests = {(id(sock), peer): (sock, peer) for sock, peer in self._peers.values()}
                    for s in self._socks:
                        if s.remote is not None:
                            dests[(id(s.sock), s.remote)] = (s.sock, s.remote)
                    for sock, peer in dests.values():
                        self._sendto(sock, data, peer)
                    sent_to: int | None = None
                elif target not in self._fleet:
                    self._refuse(f"{name} to system {target}, which is not in the fleet", "uplink_refused_sysid")
                    return
                elif target in self._silenced:
                    self._counters.count("uplink_px4_silenced_drops")
                    return
                else:
                    route = self._peers.get(target)
                    if route is None:
                        self._counters.count("uplink_px4_no_route")
                        return
                    self._sendto(route[0], data, route[1])
                    self.sent[target] = self.sent.get(target, 0) + 1
                    sent_to = target
        except Exception as exc:  # a message we cannot read is a message we cannot route
            self._counters.problem("uplink_px4_unreadable", f"MAVSDK sent a message gcs cannot decode ({exc}); "
                                   "dropped")
            return
        if self._on_sent is not None:
            self._on_sent(sent_to, data)

    def _refuse(self, what: str, kind: str) -> None:
        _log.error("PX4 uplink: refusing to send %s", what)
        self._counters.problem(kind, f"PX4 uplink: refused to send {what}")

    def _sendto(self, sock: socket.socket, data: bytes, peer: Any) -> None:
        try:
            sock.sendto(data, peer)
        except OSError as exc:
            self._counters.problem("uplink_px4_socket", f"sending to {peer}: {exc}")


# --------------------------------------------------------------------------- vehicles

class Phase(StrEnum):
    """Where the uplink is with one vehicle."""

    IDLE = "idle"  # not under command (never was, handed back, or let go)
    WAITING = "waiting"  # commanded, but MAVSDK has not found it yet or its mode may not be taken over
    PRESTREAM = "prestream"  # streaming setpoints before asking for OFFBOARD
    STARTING = "starting"  # OFFBOARD asked for, waiting for the ACK
    BACKOFF = "backoff"  # OFFBOARD refused or timed out: streaming, asking again at retry_at_s
    ACTIVE = "active"  # in OFFBOARD, flying the setpoints
    RELEASING = "releasing"  # handing back: the restore mode asked for, waiting for the ACK
    DROPPED = "dropped"  # left OFFBOARD into a mode we may not take over from: silent until told otherwise


_STREAMING = frozenset({Phase.PRESTREAM, Phase.STARTING, Phase.BACKOFF, Phase.ACTIVE, Phase.RELEASING})


@dataclass(frozen=True, slots=True)
class Px4VehicleStatus:
    """A snapshot of one vehicle as the uplink sees it (for the daemon's view and for tests)."""

    sysid: int
    phase: Phase
    mode: str | None  # from its HEARTBEAT on the MAVSDK connection (None: not heard)
    armed: bool
    discovered: bool  # MAVSDK has it as a system
    start_attempts: int  # OFFBOARD requests since the takeover began
    takeovers: int  # times OFFBOARD was accepted
    releases: int  # hand-backs completed


@dataclass
class _Vehicle:
    sysid: int
    phase: Phase = Phase.IDLE
    restore_mode: str = "MISSION"
    plan_id: str = ""
    system: Any = None
    offboard: Any = None
    mission: Any = None
    direct: Any = None
    stream_since_s: float = 0.0
    accepted_s: float = 0.0
    attempts: int = 0
    release_attempts: int = 0
    retry_at_s: float = 0.0
    pending: str | None = None  # "start" | "restore" | "stop": an async call whose result is awaited
    token: int = 0  # tags async calls; a result carrying an older token is stale
    yaw_deg: float = 0.0
    mode: str | None = None
    armed: bool = False
    autopilot: int | None = None
    heard_s: float = -math.inf  # clock time of its last HEARTBEAT
    takeovers: int = 0
    releases: int = 0
    alarmed: set[str] = field(default_factory=set)


class Px4Uplink:
    """A :class:`~gcs.orders.CommandSink` for the fleet's PX4 vehicles, through MAVSDK (see the module docstring).

    ``fleet_sysids``: the only systems it acts on (orders for any other are refused, logged,
    counted under ``uplink_refused_sysid``).  ``urls``: MAVSDK connection URLs, e.g.
    ``["udpin://0.0.0.0:14540", "udpin://0.0.0.0:14541"]``.  ``clock``: the daemon's (possibly
    time-scaled) clock; every period here (``command_rate_hz``, ``prestream_s``, backoff) is in
    its seconds.  ``on_event`` receives :class:`~gcs.events.AckEvent` and
    :class:`~gcs.events.AlarmEvent` on the uplink's thread; ``on_sent`` every message put on
    the wire (its target sysid, None when untargeted, and its bytes) on a MAVSDK thread.
    Both must be quick and thread-safe.
    """

    def __init__(self, fleet_sysids: Iterable[int], urls: Sequence[str], clock: Clock, *,
                 command_rate_hz: float = 4.0, counters: Counters | None = None,
                 takeover_modes: Collection[str] = DEFAULT_TAKEOVER_MODES,
                 prestream_s: float = 1.0, retry_base_s: float = 0.5, retry_max_s: float = 8.0,
                 alarm_after_attempts: int = 3, release_attempts: int = 4, mode_grace_s: float = 1.5,
                 stop_timeout_s: float = 8.0, poll_s: float = 0.01,
                 on_event: Callable[[AckEvent | AlarmEvent], None] | None = None,
                 on_sent: Callable[[int | None, bytes], None] | None = None,
                 on_ack: Callable[[bytes], None] | None = None) -> None:
        if not urls:
            raise LinkError("starting the PX4 uplink", "no MAVSDK connection URL")
        if not command_rate_hz > 0:
            raise LinkError("starting the PX4 uplink", f"command_rate_hz must be positive, not {command_rate_hz}")
        self._fleet = frozenset(int(s) for s in fleet_sysids)
        self._clock = clock
        self._period_s = 1.0 / command_rate_hz
        self.counters = counters if counters is not None else Counters()
        self._takeover_modes = frozenset(takeover_modes)
        self._prestream_s = prestream_s
        self._retry_base_s = retry_base_s
        self._retry_max_s = retry_max_s
        self._alarm_after = alarm_after_attempts
        self._release_attempts = release_attempts
        self._grace_s = mode_grace_s
        self._stop_timeout_s = stop_timeout_s
        self._poll_s = poll_s
        self._on_event = on_event
        self._on_ack = on_ack  # each COMMAND_ACK frame from a fleet vehicle, for the daemon's pipeline
        self._gate = _Gate(urls, self._fleet, self.counters, on_sent)
        self._vehicles = {s: _Vehicle(s) for s in self._fleet}
        self._orders: Orders | None = None
        self._orders_lock = threading.Lock()
        self._refused = 0
        self._results: queue.SimpleQueue[tuple[str, int, int, str]] = queue.SimpleQueue()
        self._new_system = threading.Event()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._mavsdk: Any = None
        self._status: dict[int, Px4VehicleStatus] = {}
        self._status_lock = threading.Lock()

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> Px4Uplink:
        """Open the sockets and MAVSDK, start the thread.  :class:`LinkError` if a URL cannot be opened."""
        if self._thread is not None:
            return self
        self._gate.open()
        try:
            cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
            self._mavsdk = Mavsdk(cfg)
            result = self._mavsdk.add_any_connection("raw://")
            if int(result) != 0:  # ConnectionResult.SUCCESS
                raise LinkError("starting the PX4 uplink", f"MAVSDK refused its raw connection ({result!r})")
            self._mavsdk.subscribe_raw_bytes_to_be_sent(self._gate.send)
            self._mavsdk.subscribe_on_new_system(lambda _ud: self._new_system.set())
        except BaseException:
            self._close_mavsdk()
            self._gate.close()
            raise
        self._publish_status()
        self._thread = threading.Thread(target=self._run, name="px4-uplink", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Release every vehicle still commanded (at most ``stop_timeout_s`` of wall time), then close MAVSDK."""
        if self._thread is None:
            return
        self._stopping.set()
        self._thread.join(self._stop_timeout_s + 2.0)
        if self._thread.is_alive():  # never: the thread bounds its own shutdown
            _log.error("PX4 uplink: the uplink thread did not stop")
        self._thread = None

    def __enter__(self) -> Px4Uplink:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    def apply(self, orders: Orders) -> None:
        """Swap in the desired state (never blocks).  Only PX4 orders are this uplink's; one for a
        system outside the fleet is refused (logged as an error, counted under ``uplink_refused_sysid``)."""
        for sysid, order in orders.vehicles.items():
            if order.autopilot is not Autopilot.PX4:
                continue  # another uplink's vehicle
            if sysid not in self._fleet or order.sysid != sysid:
                self._refused += 1
                msg = f"PX4 uplink: refusing an order for system {order.sysid}, which is not in the fleet"
                if self._refused <= 5 or self._refused % 1000 == 0:
                    _log.error(msg)
                self.counters.count("uplink_refused_sysid")
        with self._orders_lock:
            self._orders = orders

    # ------------------------------------------------------------------ introspection

    def status(self, sysid: int) -> Px4VehicleStatus | None:
        """The last snapshot of ``sysid`` (None outside the fleet)."""
        with self._status_lock:
            return self._status.get(sysid)

    def local_addresses(self) -> list[Any]:
        """Where the MAVSDK sockets are bound (for tests that let the OS pick ports)."""
        return self._gate.local_addresses()

    def sent_to(self, sysid: int) -> int:
        """How many messages addressed to ``sysid`` went out."""
        return self._gate.sent.get(sysid, 0)

    # ------------------------------------------------------------------ the thread

    def _run(self) -> None:
        next_tick_s = self._clock.now_s()
        stop_deadline: float | None = None
        try:
            while True:
                self._pump(self._poll_s)
                self._drain_results()
                if self._new_system.is_set():
                    self._new_system.clear()
                    self._refresh_systems()
                if self._stopping.is_set() and stop_deadline is None:
                    stop_deadline = time.monotonic() + self._stop_timeout_s
                now_s = self._clock.now_s()
                if now_s >= next_tick_s or stop_deadline is not None:
                    next_tick_s = max(next_tick_s + self._period_s, now_s)
                    self._tick(now_s, shutting_down=stop_deadline is not None)
                    self._publish_status()
                if stop_deadline is not None:
                    if all(v.phase in (Phase.IDLE, Phase.DROPPED) for v in self._vehicles.values()):
                        break
                    if time.monotonic() >= stop_deadline:
                        for v in self._vehicles.values():
                            if v.phase not in (Phase.IDLE, Phase.DROPPED):
                                self._alarm(v, now_s, "release_unconfirmed",
                                            f"still {v.phase} when the uplink stopped; its setpoint stream ends "
                                            "now and PX4's offboard-loss failsafe takes over after COM_OF_LOSS_T")
                        break
        except Exception:  # a bug here must not leave MAVSDK streaming a stale setpoint
            _log.exception("PX4 uplink: the uplink thread failed; ending every setpoint stream")
            self.counters.count("uplink_px4_thread_failed")
        finally:
            for v in self._vehicles.values():
                self._end_stream(v)
            self._close_mavsdk()
            self._gate.close()
            self._publish_status()

    def _pump(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for datagrams; hand MAVSDK the fleet's frames, read HEARTBEATs."""
        fds = self._gate.fileno_map()
        if not fds:
            time.sleep(timeout_s)
            return
        try:
            readable, _, _ = select.select(list(fds), [], [], timeout_s)
        except (OSError, ValueError):
            return
        for fd in readable:
            s = fds[fd]
            for _ in range(64):  # bounded: a flood on one socket cannot starve the rest
                frames = self._gate.receive(s)
                if not frames:
                    break
                for sysid, compid, msgid, frame in frames:
                    if msgid == 0 and compid == _MAV_COMP_ID_AUTOPILOT1 and len(frame) > 10:
                        self._heartbeat(sysid, frame)
                    elif msgid == _MSG_COMMAND_ACK and self._on_ack is not None:
                        self._on_ack(frame)  # PX4 answers MAVSDK on this link only: the core hears it here
                self._mavsdk.pass_received_raw_bytes(b"".join(f[3] for f in frames))

    def _heartbeat(self, sysid: int, frame: bytes) -> None:
        v = self._vehicles[sysid]
        custom, autopilot, base = _heartbeat_fields(frame)
        if autopilot != _MAV_AUTOPILOT_PX4 and v.autopilot != autopilot:
            self.counters.problem("uplink_px4_not_px4", f"system {sysid} on the MAVSDK connection says its "
                                  f"autopilot is {autopilot}, not PX4 (12): it will not be commanded")
        v.autopilot = autopilot
        v.mode = mode_name(Autopilot.PX4, custom) if base & _MODE_FLAG_CUSTOM else f"UNKNOWN({custom})"
        v.armed = bool(base & _MODE_FLAG_ARMED)
        v.heard_s = self._clock.now_s()

    def _refresh_systems(self) -> None:
        for system in self._mavsdk.get_systems():
            sysid = system.get_system_id()
            v = self._vehicles.get(sysid)
            if v is None:  # never: only fleet frames reach MAVSDK
                self.counters.problem("uplink_refused_sysid", f"MAVSDK found system {sysid}, not in the fleet")
            elif v.system is None:
                v.system = system
                _log.info("PX4 uplink: MAVSDK found system %d", sysid)

    def _drain_results(self) -> None:
        while True:
            try:
                what, sysid, token, result = self._results.get_nowait()
            except queue.Empty:
                return
            v = self._vehicles[sysid]
            if token != v.token or v.pending != what:
                self.counters.count("uplink_px4_stale_results")
                continue
            v.pending = None
            self._on_result(v, what, result, self._clock.now_s())

    def _callback(self, what: str, v: _Vehicle) -> Callable[..., None]:
        """A MAVSDK result callback (runs on MAVSDK's thread): queue the result, tagged, for the uplink's thread."""
        v.token += 1
        token, sysid = v.token, v.sysid
        v.pending = what

        def done(result: Any, *rest: Any) -> None:
            if what == "restore_direct":  # MavlinkDirect: (result, COMMAND_ACK, user_data)
                name = getattr(result, "name", str(result))
                if name == "SUCCESS":
                    try:
                        name = {0: "SUCCESS", 1: "TEMPORARILY_REJECTED", 2: "COMMAND_DENIED", 3: "UNSUPPORTED",
                                4: "FAILED", 5: "IN_PROGRESS", 6: "CANCELLED"}.get(
                                    int(json.loads(rest[0].fields_json)["result"]), "FAILED")
                    except (ValueError, KeyError, TypeError, AttributeError):
                        name = "FAILED"
            else:
                name = getattr(result, "name", str(result))
            self._results.put((what, sysid, token, name))

        return done

    # ------------------------------------------------------------------ the state machine

    def _tick(self, now_s: float, shutting_down: bool) -> None:
        with self._orders_lock:
            orders = self._orders
        for sysid, v in self._vehicles.items():
            order = orders.vehicles.get(sysid) if orders is not None else None
            if order is not None and (order.sysid != sysid or order.autopilot is not Autopilot.PX4):
                order = None  # refused in apply (wrong sysid), or another uplink's vehicle
            if shutting_down:  # hand back whatever is commanded, take nothing new over
                order = None if v.phase in (Phase.IDLE, Phase.DROPPED) else \
                    VehicleOrder(sysid, 1, Autopilot.PX4, OrderKind.RELEASE, v.plan_id, v.restore_mode)
            try:
                self._step(v, order, now_s)
            except Exception as exc:  # MAVSDK refused a call: count it, end this vehicle's stream, carry on
                self.counters.problem("uplink_px4_error", f"PX4 uplink: system {sysid}: {exc!r}")
                self._end_stream(v)
                v.phase, v.pending = Phase.IDLE, None

    def _step(self, v: _Vehicle, order: VehicleOrder | None, now_s: float) -> None:
        kind = order.kind if order is not None else None
        if order is not None and kind is not OrderKind.LET_GO:
            v.restore_mode, v.plan_id = order.restore_mode or v.restore_mode, order.plan_id
        if v.phase is Phase.IDLE:
            if kind is OrderKind.COMMAND:
                self._gate.silence(v.sysid, False)
                v.phase, v.attempts, v.alarmed = Phase.WAITING, 0, set()
            else:
                return
        if v.phase is Phase.DROPPED:
            if kind is not OrderKind.COMMAND:
                v.phase = Phase.IDLE
            return
        if kind is OrderKind.LET_GO:
            self._let_go(v)
            return
        if kind is None or kind is OrderKind.RELEASE:
            if kind is None:
                self.counters.count("uplink_px4_vanished_released")
            self._release(v, now_s)
            return
        assert order is not None
        self._command(v, order, now_s)

    def _command(self, v: _Vehicle, order: VehicleOrder, now_s: float) -> None:
        if v.phase is Phase.RELEASING:  # a new plan while handing back: keep it, take over again
            if v.pending is not None:
                self._stream(v, None, now_s)
                return
            v.phase, v.attempts = Phase.ACTIVE if v.mode == "OFFBOARD" else Phase.PRESTREAM, 0
            v.stream_since_s = now_s
        if v.phase is Phase.WAITING:
            why = self._why_not(v)
            if why is not None:
                if why != "waiting":
                    self._alarm(v, now_s, "not_commandable", why)
                return
            v.offboard = Offboard(v.system)
            v.phase, v.stream_since_s = Phase.PRESTREAM, now_s
        self._stream(v, order, now_s)
        if v.pending is not None:
            return
        if v.phase is Phase.PRESTREAM and now_s - v.stream_since_s >= self._prestream_s:
            self._ask_offboard(v, now_s)
        elif v.phase is Phase.BACKOFF:
            if v.mode == "OFFBOARD" and v.heard_s > v.retry_at_s - self._backoff_s(v.attempts):
                self._accepted(v, now_s)  # the ACK was lost, the mode was not
            elif now_s >= v.retry_at_s:
                self._ask_offboard(v, now_s)
        elif v.phase is Phase.ACTIVE and v.mode != "OFFBOARD" and v.heard_s - v.accepted_s > self._grace_s:
            self._left_offboard(v, now_s)

    def _why_not(self, v: _Vehicle) -> str | None:
        """None if ``v`` may be taken over now; "waiting" if not yet; else why never (an alarm)."""
        if v.system is None or v.mode is None:
            return "waiting"
        if v.autopilot != _MAV_AUTOPILOT_PX4:
            return f"its autopilot is {v.autopilot}, not PX4"
        if not v.armed:
            return "it is not armed"
        if v.mode not in self._takeover_modes:
            return f"it flies {v.mode}, not a mode gcs may take over from ({', '.join(sorted(self._takeover_modes))})"
        return None

    def _stream(self, v: _Vehicle, order: VehicleOrder | None, now_s: float) -> None:
        """Send the setpoint in force (zero velocity, the last yaw, when none is)."""
        if v.offboard is None:
            return
        sp: Setpoint | None = order.setpoint_at(now_s) if order is not None else None
        if sp is not None and all(math.isfinite(x) for x in (sp.vel_north_mps, sp.vel_east_mps, sp.course_deg)):
            v.yaw_deg = sp.course_deg
            v.offboard.set_velocity_ned(VelocityNedYaw(sp.vel_north_mps, sp.vel_east_mps, 0.0, sp.course_deg))
            return
        if sp is not None:
            self.counters.problem("uplink_bad_setpoint", f"PX4 uplink: system {v.sysid}: a setpoint that is not "
                                  f"finite ({sp}); holding instead")
        elif order is not None and v.phase is Phase.PRESTREAM and order.setpoints:
            v.yaw_deg = order.setpoints[0].course_deg  # face where the plan is about to go
        v.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, v.yaw_deg))

    def _ask_offboard(self, v: _Vehicle, now_s: float) -> None:
        v.attempts += 1
        v.phase = Phase.STARTING
        v.offboard.start_async(self._callback("start", v))

    def _backoff_s(self, attempts: int) -> float:
        return min(self._retry_base_s * 2.0 ** max(attempts - 1, 0), self._retry_max_s)

    def _accepted(self, v: _Vehicle, now_s: float) -> None:
        v.phase, v.accepted_s, v.attempts = Phase.ACTIVE, now_s, 0
        v.takeovers += 1
        _log.info("PX4 uplink: system %d is in OFFBOARD (plan %s)", v.sysid, v.plan_id)

    def _left_offboard(self, v: _Vehicle, now_s: float) -> None:
        mode = v.mode or "UNKNOWN"
        self.counters.count("uplink_px4_left_offboard")
        if mode in RETAKE_MODES and mode in self._takeover_modes:
            _log.warning("PX4 uplink: system %d left OFFBOARD for %s (setpoint-loss failsafe?); taking it over "
                         "again", v.sysid, mode)
            v.phase, v.stream_since_s = Phase.PRESTREAM, now_s
            return
        self._alarm(v, now_s, "pilot_took_over", f"it left OFFBOARD for {mode}; gcs stops commanding it")
        self._end_stream(v)
        v.phase = Phase.DROPPED

    def _on_result(self, v: _Vehicle, what: str, result: str, now_s: float) -> None:
        ok = result == "SUCCESS"
        self._emit(AckEvent(now_s, vehicle_track_id(v.sysid), "MAV_CMD_DO_SET_MODE",
                            "ACCEPTED" if ok else result))
        if what == "start":
            if v.phase is not Phase.STARTING:
                return
            if ok:
                self._accepted(v, now_s)
                return
            self.counters.count("uplink_px4_offboard_refused")
            v.phase, v.retry_at_s = Phase.BACKOFF, now_s + self._backoff_s(v.attempts)
            if v.attempts == self._alarm_after:
                self._alarm(v, now_s, "takeover_refused", f"OFFBOARD refused {v.attempts} times (last: {result}); "
                            "still trying")
            return
        # a hand-back step: "restore" / "restore_direct" (the restore mode), "stop" (HOLD)
        if ok:
            self._end_stream(v)
            v.phase, v.releases = Phase.IDLE, v.releases + 1
            _log.info("PX4 uplink: system %d handed back in %s", v.sysid,
                      "HOLD" if what == "stop" else v.restore_mode)
            return
        v.release_attempts += 1
        self.counters.count("uplink_px4_release_refused")
        if what == "stop" or v.release_attempts >= self._release_attempts:
            self._alarm(v, now_s, "release_unconfirmed", f"{'HOLD' if what == 'stop' else v.restore_mode} "
                        f"refused ({result}) {v.release_attempts} times; its setpoint stream ends and PX4's "
                        "offboard-loss failsafe takes over")
            self._end_stream(v)
            v.phase = Phase.IDLE
            return
        v.retry_at_s = now_s + self._backoff_s(v.release_attempts)

    def _release(self, v: _Vehicle, now_s: float) -> None:
        if v.phase is Phase.WAITING:
            v.phase = Phase.IDLE  # nothing was ever sent
            return
        if v.phase is not Phase.RELEASING:
            if v.pending is not None:  # OFFBOARD asked for: see what the vehicle said first
                self._stream(v, None, now_s)
                return
            if v.phase is not Phase.ACTIVE and v.mode != "OFFBOARD":
                self._end_stream(v)  # it never got into OFFBOARD: its own mode still flies it
                v.phase = Phase.IDLE
                return
            v.phase, v.release_attempts, v.retry_at_s = Phase.RELEASING, 0, now_s
        if v.pending != "stop":  # Offboard.stop has ended the stream: streaming again would restart it
            self._stream(v, None, now_s)  # hold while the hand-back is asked for
        if v.pending is not None or now_s < v.retry_at_s:
            return
        mode = v.restore_mode
        if mode == "HOLD":
            v.offboard.stop_async(self._callback("stop", v))
        elif mode == "MISSION":
            if v.mission is None:
                v.mission = Mission(v.system)
            v.mission.start_mission_async(self._callback("restore", v))
        else:
            try:
                number = custom_mode(Autopilot.PX4, mode)
            except KeyError:
                number = None
            if number is None or mode in ("OFFBOARD", "UNKNOWN") or mode.startswith("UNKNOWN("):
                self.counters.problem("uplink_px4_bad_restore_mode", f"PX4 uplink: system {v.sysid}: cannot hand "
                                      f"back in {mode!r}; handing back in HOLD")
                v.offboard.stop_async(self._callback("stop", v))
                return
            if v.direct is None:
                v.direct = MavlinkDirect(v.system)
            base = _MODE_FLAG_CUSTOM | (_MODE_FLAG_ARMED if v.armed else 0)
            fields = {"target_system": v.sysid, "target_component": _MAV_COMP_ID_AUTOPILOT1,
                      "command": _MAV_CMD_DO_SET_MODE, "confirmation": 0, "param1": base,
                      "param2": (number >> 16) & 0xFF, "param3": (number >> 24) & 0xFF,
                      "param4": 0, "param5": 0, "param6": 0, "param7": 0}
            v.direct.send_command_async(MavlinkMessage("COMMAND_LONG", 0, 0, v.sysid, _MAV_COMP_ID_AUTOPILOT1,
                                                       json.dumps(fields)), self._callback("restore_direct", v))

    def _let_go(self, v: _Vehicle) -> None:
        """Stop at once: no mode change, nothing more on the wire."""
        self._gate.silence(v.sysid, True)
        self._end_stream(v)
        v.phase, v.pending = Phase.IDLE, None
        v.token += 1  # whatever was in flight is no longer ours to act on
        self.counters.count("uplink_px4_let_go")

    def _end_stream(self, v: _Vehicle) -> None:
        """End MAVSDK's setpoint stream without a command: destroying the plugin stops its timer."""
        plugin, v.offboard = v.offboard, None
        if plugin is not None:
            try:
                plugin.destroy()
            except Exception as exc:
                self.counters.problem("uplink_px4_error", f"PX4 uplink: system {v.sysid}: ending the stream: {exc!r}")

    # ------------------------------------------------------------------ helpers

    def _alarm(self, v: _Vehicle, now_s: float, reason: str, detail: str) -> None:
        if reason in v.alarmed:
            return
        v.alarmed.add(reason)
        _log.warning("PX4 uplink: system %d: %s: %s", v.sysid, reason, detail)
        self.counters.count(f"uplink_px4_alarm_{reason}")
        self._emit(AlarmEvent(now_s, vehicle_track_id(v.sysid), reason, detail))

    def _emit(self, event: AckEvent | AlarmEvent) -> None:
        if self._on_event is None:
            return
        try:
            self._on_event(event)
        except Exception as exc:
            self.counters.problem("uplink_event_sink", f"PX4 uplink: the event sink failed: {exc!r}")

    def _publish_status(self) -> None:
        snap = {s: Px4VehicleStatus(s, v.phase, v.mode, v.armed, v.system is not None, v.attempts, v.takeovers,
                                    v.releases) for s, v in self._vehicles.items()}
        with self._status_lock:
            self._status = snap

    def _close_mavsdk(self) -> None:
        m, self._mavsdk = self._mavsdk, None
        if m is not None:
            for v in self._vehicles.values():
                v.offboard = v.mission = v.direct = v.system = None
            try:
                m.destroy()
            except Exception as exc:
                self.counters.problem("uplink_px4_error", f"PX4 uplink: closing MAVSDK: {exc!r}")
