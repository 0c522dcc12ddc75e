"""The live simulator: several vehicles that speak MAVLink like ArduPilot SITL, and fly.

``python -m sitl_fixtures.sim SCENARIO.toml --udpout 127.0.0.1:14550`` (or ``--udpin
PORT``, ``--tcp PORT``, ``--tcp-base PORT``; several may be given).  Once serving it
prints one line on stdout, e.g.::

    READY start_unix_s=1765533600.123456 vehicles=1,2 traffic=1 tcp=5760

``tcp=``/``udpin=`` give the ports listened on (``0`` on the command line picks a free
one), ``udpout=`` the local port it sends from, ``tcp-base=`` one port per vehicle in
scenario order, ``udpout-base=HOST:P0@L0,P1@L1,...`` each vehicle's destination and own port.  ``start_unix_s`` is the wall time of sim time 0.  ``--truth-out PATH``
writes the run's exact truth as JSON lines (:mod:`sitl_fixtures.truthlog`), the input of
the independent referee (:mod:`sitl_fixtures.referee`).

Each vehicle is flown by an autopilot personality (:mod:`sitl_fixtures.autopilot`; the
scenario's ``autopilot`` key, ArduCopter by default: :mod:`sitl_fixtures.ardupilot`), on
fixed physics ticks of 0.05 s sim time with acceleration limits (:mod:`sitl_fixtures.vehicle`).
A vehicle that starts airborne at its cruise velocity flies exactly the scenario's analytic
line until it nears a waypoint or is commanded.

What the simulator does itself, for every personality:

* each vehicle is its own MAVLink system (sysid from the scenario, its autopilot's component)
  and sends HEARTBEAT at 1 Hz on every link that carries it;
* nothing else until asked: COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL (param1 = msgid,
  param2 = interval in µs; 0 = the default rate, -1 = stop) sets the rate of
  GLOBAL_POSITION_INT (default 4 Hz), HEARTBEAT (1 Hz), ADSB_VEHICLE (1 Hz per target),
  POSITION_TARGET_GLOBAL_INT (1 Hz), MISSION_CURRENT (1 Hz) or EXTENDED_SYS_STATE (1 Hz) on
  the link it came in on, answered by a COMMAND_ACK from the vehicle addressed to the
  requester; MAV_CMD_REQUEST_MESSAGE sends one now; REQUEST_DATA_STREAM (MAVProxy's way)
  sets POSITION (GLOBAL_POSITION_INT), EXTENDED_STATUS (MISSION_CURRENT,
  POSITION_TARGET_GLOBAL_INT) or ALL.  Rates belong to the link and survive a TCP client
  reconnecting (as ArduPilot's serial channels do);
* POSITION_TARGET_GLOBAL_INT, once asked for, only while the vehicle's autopilot has a position
  target (ArduCopter: AUTO flying a waypoint, GUIDED with a position target);
* every other message addressed to a vehicle (target_system its sysid or 0, target_component
  its component or 0) goes to its autopilot: commands, setpoints, mission and parameter
  protocols (see :mod:`sitl_fixtures.ardupilot`);
* ADS-B traffic is relayed as ADSB_VEHICLE by the first vehicle (a vehicle with an ADS-B
  receiver forwards what it hears): ON by default at 1 Hz per target, or only once
  asked with ``--adsb-on-request``;
* ``--tcp`` serves one client at a time and waits for the next when it drops;
  ``--tcp-base PORT`` listens on PORT + 10·i for vehicle i alone (several SITL
  instances); ``--udpout-base HOST:PORT``: vehicle i alone sends from its own UDP socket to
  PORT + i (PX4 SITL's 14540 + i, for MAVSDK); ``--mavsdk-udp-base [HOST:]PORT`` does the same for
  the PX4 vehicles alone (``autopilot = "px4"``), the k-th of them to PORT + k, as PX4 SITL
  instance k's onboard link, while their telemetry also goes out on the other links
  (``mavsdk=HOST:P0@L0,...`` on the READY line); ``--udpin`` answers whoever last sent to it;
* scenario faults: ``link_down_s = [t0, t1]``: the vehicle's own TCP port (``--tcp-base``)
  drops its client at t0 and refuses connections until t1; on shared links the vehicle
  neither sends nor receives in [t0, t1) (t1 absent: never back); ``pilot_takeover_s``: at
  that time a pilot switches the vehicle to ``pilot_mode``.

Sim time runs at ``--time-scale`` times wall time; message rates, time_boot_ms and
positions follow sim time.  Messages due between ticks are computed at their own due time
from the tick's exact leg.  ``--duration-s`` stops after that much sim time; SIGTERM / SIGINT
stop cleanly (exit 0), the truth file flushed.
"""

from __future__ import annotations

import argparse
import contextlib
import heapq
import itertools
import logging
import math
import selectors
import signal
import socket
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType

from adapters.mav import mavlink
from adapters.signing import load_signing_key, require_signatures
from gcs.errors import GcsError, LinkError
from sitl_fixtures import wire
from sitl_fixtures.autopilot import Autopilot, Send, World, build
from sitl_fixtures.motion import Motion, State
from sitl_fixtures.scenario import Scenario, VehicleSpec, load_scenario
from sitl_fixtures.truthlog import TruthLog
from sitl_fixtures.vehicle import TICK_S, TICKS_PER_S, Track, step

_log = logging.getLogger("sitl_fixtures.sim")

MSG_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
MSG_POSITION = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
MSG_ADSB = mavlink.MAVLINK_MSG_ID_ADSB_VEHICLE
MSG_TARGET = mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT
MSG_MISSION_CURRENT = mavlink.MAVLINK_MSG_ID_MISSION_CURRENT
MSG_SYS_STATE = mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
DEFAULT_RATE_HZ = {MSG_HEARTBEAT: 1.0, MSG_POSITION: 4.0, MSG_ADSB: 1.0, MSG_TARGET: 1.0, MSG_MISSION_CURRENT: 1.0,
                   MSG_SYS_STATE: 1.0}
VEHICLE_STREAMS = (MSG_HEARTBEAT, MSG_POSITION, MSG_TARGET, MSG_MISSION_CURRENT, MSG_SYS_STATE)
DATA_STREAMS = {  # REQUEST_DATA_STREAM stream id -> the messages it carries here (ArduPilot's groups)
    mavlink.MAV_DATA_STREAM_POSITION: (MSG_POSITION,),
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: (MSG_MISSION_CURRENT, MSG_TARGET),
    mavlink.MAV_DATA_STREAM_EXTRA3: (MSG_SYS_STATE,),
}
#: Messages recorded as ``received`` in the truth: everything that commands or changes a vehicle.
COMMAND_TYPES = frozenset({
    "COMMAND_LONG", "COMMAND_INT", "SET_MODE", "SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT",
    "SET_ATTITUDE_TARGET", "MISSION_COUNT", "MISSION_ITEM", "MISSION_ITEM_INT", "MISSION_SET_CURRENT",
    "MISSION_CLEAR_ALL", "PARAM_SET", "MANUAL_CONTROL", "RC_CHANNELS_OVERRIDE", "REQUEST_DATA_STREAM"})
MAX_RATE_HZ = 50.0
TCP_BASE_STEP = 10
_MAX_WAIT_S = 0.1  # the loop wakes at least this often (to notice a stop request)
_TCP_BUFFER_CAP = 1 << 20  # a client that stops reading loses whole packets beyond this


@dataclass
class SimVehicle:
    """A vehicle of the running simulation: its scenario entry, its autopilot, its exact track."""

    spec: VehicleSpec
    autopilot: Autopilot
    track: Track
    down: bool = False  # inside a scenario link outage
    pilot_done: bool = False

    @property
    def sysid(self) -> int:
        return self.spec.sysid

    def state_at(self, t_s: float) -> State:
        return self.track.state_at(t_s)


class _Stream:
    """One periodic message on one link: ``msgid`` of vehicle ``index`` (or traffic ``index``)."""

    __slots__ = ("index", "link", "msgid", "next_t_s", "period_s", "version")

    def __init__(self, link: Link, msgid: int, index: int, period_s: float | None) -> None:
        self.link, self.msgid, self.index = link, msgid, index
        self.period_s = period_s
        self.next_t_s = 0.0
        self.version = 0


class Link:
    """One MAVLink link: the vehicles it carries, their sequence numbers, its streams, a parser."""

    def __init__(self, sim: Simulator, kind: str, vehicles: Sequence[int], relay: bool) -> None:
        self.sim, self.kind = sim, kind
        self.vehicles = list(vehicles)  # indices into sim.vehicles
        self.relay = relay
        self.packers = {i: wire.Packer(sim.vehicles[i].sysid, sim.vehicles[i].autopilot.compid)
                        for i in self.vehicles}
        self.parser = sim.new_parser()
        self.streams: dict[tuple[int, int], list[_Stream]] = {}
        self.port = 0

    # transport ------------------------------------------------------------------
    def write(self, data: bytes) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def flush(self) -> None:
        """Push out anything buffered (TCP)."""

    def close(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    # MAVLink --------------------------------------------------------------------
    def send(self, vehicle_index: int, msg: mavlink.MAVLink_message) -> None:
        if self.sim.vehicles[vehicle_index].down:
            return
        self.write(self.packers[vehicle_index].pack(msg))

    def sender(self, vehicle_index: int) -> Send:
        return lambda msg: self.send(vehicle_index, msg)

    def received(self, data: bytes) -> None:
        try:
            msgs = self.parser.parse_buffer(data) or []
        except mavlink.MAVError as exc:  # robust_parsing turns most of these into bad_data
            _log.debug("%s: undecodable input: %s", self.kind, exc)
            return
        for msg in msgs:
            if msg.get_type() == "BAD_DATA" and "signature" in str(getattr(msg, "reason", "")):
                self.sim.refused(self, msg)
                continue
            self.sim.handle(self, msg)


class UdpLink(Link):
    """UDP: sends to a fixed peer (``--udpout``) or to whoever last sent to it (``--udpin``)."""

    def __init__(self, sim: Simulator, sock: socket.socket, peer: tuple[str, int] | None, kind: str,
                 vehicles: Sequence[int] | None = None, relay: bool = True) -> None:
        super().__init__(sim, kind, range(len(sim.vehicles)) if vehicles is None else vehicles, relay=relay)
        self.sock, self.peer, self._fixed = sock, peer, peer is not None
        self.port = sock.getsockname()[1]
        sock.setblocking(False)
        sim.selector.register(sock, selectors.EVENT_READ, self._on_readable)

    def _on_readable(self) -> None:
        try:
            data, addr = self.sock.recvfrom(65535)
        except (BlockingIOError, ConnectionRefusedError):  # refused: ICMP for an earlier send
            return
        if not self._fixed:
            self.peer = addr
        self.received(data)

    def write(self, data: bytes) -> None:
        if self.peer is None:
            return
        with contextlib.suppress(BlockingIOError, ConnectionRefusedError):  # a lost datagram, as on a radio
            self.sock.sendto(data, self.peer)

    def close(self) -> None:
        self.sim.selector.unregister(self.sock)
        self.sock.close()


class TcpLink(Link):
    """A TCP server serving one client at a time, like SITL's serial0.

    :meth:`suspend` closes the client and stops listening (connections are refused, as when the
    vehicle is gone); :meth:`resume` listens on the same port again.
    """

    def __init__(self, sim: Simulator, listener: socket.socket, vehicles: Sequence[int], relay: bool,
                 kind: str) -> None:
        super().__init__(sim, kind, vehicles, relay)
        self.listener: socket.socket | None = listener
        self.bind, self.port = listener.getsockname()[:2]
        listener.setblocking(False)
        self.client: socket.socket | None = None
        self._out = bytearray()
        sim.selector.register(listener, selectors.EVENT_READ, self._on_accept)

    def _on_accept(self) -> None:
        assert self.listener is not None
        try:
            client, addr = self.listener.accept()
        except BlockingIOError:
            return
        client.setblocking(False)
        client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.client = client
        self.parser = self.sim.new_parser()
        self.sim.selector.unregister(self.listener)  # one client at a time; others wait in the backlog
        self.sim.selector.register(client, selectors.EVENT_READ, self._on_readable)
        _log.info("%s port %d: client %s:%d connected", self.kind, self.port, *addr[:2])

    def _on_readable(self) -> None:
        assert self.client is not None
        try:
            data = self.client.recv(65536)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:
            self._drop("closed by the client")
            return
        self.received(data)

    def _drop(self, why: str, listen: bool = True) -> None:
        if self.client is None:
            return
        _log.info("%s port %d: client dropped (%s)", self.kind, self.port, why)
        self.sim.selector.unregister(self.client)
        self.client.close()
        self.client = None
        self._out.clear()
        if listen and self.listener is not None:
            self.sim.selector.register(self.listener, selectors.EVENT_READ, self._on_accept)

    def suspend(self) -> None:
        """The link dies: the client is closed and nobody is accepted until :meth:`resume`."""
        self._drop("link down (scenario)", listen=False)
        if self.listener is not None:
            with contextlib.suppress(KeyError):
                self.sim.selector.unregister(self.listener)
            self.listener.close()
            self.listener = None
        _log.info("%s port %d: down", self.kind, self.port)

    def resume(self) -> bool:
        """Listen again on the same port; False (try later) if it cannot be bound yet."""
        if self.listener is not None:
            return True
        try:
            self.listener = _listen_tcp(self.bind, self.port)
        except LinkError as exc:
            _log.warning("%s port %d: cannot listen again yet: %s", self.kind, self.port, exc)
            return False
        self.listener.setblocking(False)
        self.sim.selector.register(self.listener, selectors.EVENT_READ, self._on_accept)
        _log.info("%s port %d: up again", self.kind, self.port)
        return True

    def write(self, data: bytes) -> None:
        if self.client is None:
            return
        if len(self._out) + len(data) <= _TCP_BUFFER_CAP:
            self._out += data
        self.flush()

    def flush(self) -> None:
        if self.client is None or not self._out:
            return
        try:
            sent = self.client.send(self._out)
        except BlockingIOError:
            return
        except OSError as exc:
            self._drop(str(exc))
            return
        del self._out[:sent]

    def close(self) -> None:
        self._drop("simulator stopping", listen=False)
        if self.listener is not None:
            with contextlib.suppress(KeyError):
                self.sim.selector.unregister(self.listener)
            self.listener.close()
            self.listener = None


class Simulator:
    """The fleet, its links, the physics ticks and the emission schedule; :meth:`run` is the event loop."""

    def __init__(self, scenario: Scenario, *, time_scale: float = 1.0, adsb_on_request: bool = False,
                 monotonic: Callable[[], float] = time.monotonic, truth_out: str | Path | None = None,
                 mission_ready_s: float = 2.0, signing_key: bytes | None = None) -> None:
        self.signing_key = signing_key
        if time_scale <= 0.0:
            raise ValueError("time_scale must be > 0")
        self.scenario = scenario
        self.time_scale = time_scale
        self.adsb_on_request = adsb_on_request
        self.frame = wire.station_frame(scenario.station)
        world = World(self.frame, scenario.station, scenario.duration_s, TICK_S, mission_ready_s)
        self.vehicles: list[SimVehicle] = []
        for spec in scenario.vehicles:
            autopilot = build(spec, world)
            self.vehicles.append(SimVehicle(spec, autopilot, Track(autopilot.initial_leg())))
        self.traffic = [Motion(t.motion.legs()) for t in scenario.traffic]
        self._traffic_breaks = [sorted({leg.t0_s for leg in m.legs}) for m in self.traffic]
        self.selector = selectors.DefaultSelector()
        self.links: list[Link] = []
        self._monotonic = monotonic
        self._mono0 = monotonic()
        self.start_unix_s = time.time()
        self._heap: list[tuple[float, int, int, _Stream]] = []
        self._order = itertools.count()
        self._stop = False
        self.tick_index = -1
        self._broadcasters: dict[int, Send] = {}
        self.truth = TruthLog(truth_out) if truth_out is not None else None
        if self.truth is not None:
            self.truth.header(
                scenario=scenario.name, start_unix_s=self.start_unix_s, tick_s=TICK_S, time_scale=time_scale,
                station={"lat_deg": scenario.station.lat_deg, "lon_deg": scenario.station.lon_deg,
                         "alt_m": scenario.station.alt_m},
                vehicles=[{"id": v.spec.track_id, "sysid": v.sysid, "autopilot": v.spec.autopilot,
                           "mode": v.autopilot.mode, "on_ground": v.spec.on_ground} for v in self.vehicles],
                traffic=[{"id": t.track_id, "icao": f"{t.icao:06X}"} for t in scenario.traffic])
        self.advance(0.0)

    # time -----------------------------------------------------------------------
    def now_s(self) -> float:
        """Sim time (s since start)."""
        return (self._monotonic() - self._mono0) * self.time_scale

    # physics ----------------------------------------------------------------------
    def broadcaster(self, vehicle_index: int) -> Send:
        """Send as vehicle ``vehicle_index`` on every link that carries it."""
        send = self._broadcasters.get(vehicle_index)
        if send is None:
            links = [link for link in self.links if vehicle_index in link.vehicles]

            def send(msg: mavlink.MAVLink_message) -> None:
                for link in links:
                    link.send(vehicle_index, msg)

            self._broadcasters[vehicle_index] = send
        return send

    def advance(self, now_s: float) -> None:
        """Run every physics tick that starts at or before ``now_s``."""
        while (self.tick_index + 1) / TICKS_PER_S <= now_s:
            self.tick_index += 1
            self._tick(self.tick_index / TICKS_PER_S)

    def _tick(self, t: float) -> None:
        for i, v in enumerate(self.vehicles):
            self._faults(i, v, t)
            state = v.track.state_at(t)
            ap = v.autopilot
            desired = ap.tick(t, state, self.broadcaster(i))
            v.track.advance(t, step(state, desired, ap.limits()))
            self._events(v)
        if self.truth is not None:
            for v in self.vehicles:
                self.truth.state(t, v.spec.track_id, v.track.state_at(t), v.autopilot.mode)
            for spec, motion, breaks in zip(self.scenario.traffic, self.traffic, self._traffic_breaks, strict=True):
                for tb in breaks:  # a turn between two ticks gets its own sample: the track stays exact
                    if t - TICK_S < tb < t:
                        self.truth.state(tb, spec.track_id, motion.state_at(tb), None)
                self.truth.state(t, spec.track_id, motion.state_at(t), None)

    def _faults(self, i: int, v: SimVehicle, t: float) -> None:
        spec = v.spec
        if spec.link_down_s is not None:
            t0, t1 = spec.link_down_s
            down = t0 <= t < (math.inf if t1 is None else t1)
            if down != v.down:
                own = [link for link in self.links if isinstance(link, TcpLink) and link.vehicles == [i]]
                if down:
                    for link in own:
                        link.suspend()
                    v.down = True
                elif all(link.resume() for link in own):
                    v.down = False
                if v.down == down and self.truth is not None:
                    self.truth.event("link", t, id=spec.track_id, up=not down)
        if spec.pilot_takeover_s is not None and not v.pilot_done and t >= spec.pilot_takeover_s:
            v.pilot_done = True
            v.autopilot.pilot_takeover(t, v.track.state_at(t), spec.pilot_mode, spec.pilot_velocity_mps)

    def _events(self, v: SimVehicle) -> None:
        for ev in v.autopilot.drain_events():
            if self.truth is not None:
                self.truth.event(ev.kind, ev.t_s, id=v.spec.track_id, **ev.fields)
            if ev.kind == "mode":
                _log.info("sys %d: mode %s (%s) at t = %.2f s", v.sysid, ev.fields.get("mode"), ev.fields.get("by"),
                          ev.t_s)

    # links and streams ------------------------------------------------------------
    def add_link(self, link: Link) -> Link:
        for i in link.vehicles:
            for msgid in VEHICLE_STREAMS:
                link.streams[(i, msgid)] = [_Stream(link, msgid, i, 1.0 / DEFAULT_RATE_HZ[MSG_HEARTBEAT]
                                                    if msgid == MSG_HEARTBEAT else None)]
        if link.relay and link.vehicles and self.traffic:
            period = None if self.adsb_on_request else 1.0 / DEFAULT_RATE_HZ[MSG_ADSB]
            link.streams[(link.vehicles[0], MSG_ADSB)] = [_Stream(link, MSG_ADSB, j, period)
                                                          for j in range(len(self.traffic))]
        for group in link.streams.values():
            self._restart(group)
        self.links.append(link)
        self._broadcasters.clear()
        return link

    def _restart(self, group: list[_Stream]) -> None:
        """(Re)schedule streams from now, spread across their period."""
        now = self.now_s()
        for k, st in enumerate(group):
            st.version += 1
            if st.period_s is not None:
                st.next_t_s = now + st.period_s * k / len(group)
                heapq.heappush(self._heap, (st.next_t_s, next(self._order), st.version, st))

    def _streamable(self, vehicle_index: int, msgid: int) -> bool:
        if msgid in (MSG_HEARTBEAT, MSG_POSITION, MSG_TARGET, MSG_ADSB):
            return True
        return msgid in self.vehicles[vehicle_index].autopilot.extra_streams and msgid in DEFAULT_RATE_HZ

    def set_interval(self, link: Link, vehicle_index: int, msgid: int, interval_us: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL on ``link``; returns the MAV_RESULT."""
        if not self._streamable(vehicle_index, msgid):
            return int(mavlink.MAV_RESULT_UNSUPPORTED)
        if interval_us == -1:
            period: float | None = None
        elif interval_us == 0:
            period = 1.0 / DEFAULT_RATE_HZ[msgid]
        elif interval_us > 0:
            period = max(interval_us * 1e-6, 1.0 / MAX_RATE_HZ)
        else:
            return int(mavlink.MAV_RESULT_DENIED)
        group = link.streams.get((vehicle_index, msgid), [])
        for st in group:
            st.period_s = period
        self._restart(group)
        return int(mavlink.MAV_RESULT_ACCEPTED)

    # incoming -----------------------------------------------------------------------
    def new_parser(self) -> mavlink.MAVLink:
        """A parser for one link; with a signing key it refuses unsigned command-type messages."""
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        if self.signing_key is not None:
            ids = {getattr(mavlink, f"MAVLINK_MSG_ID_{name}") for name in COMMAND_TYPES}
            require_signatures(parser, self.signing_key, ids)
        return parser

    def refused(self, link: Link, msg: mavlink.MAVLink_message) -> None:
        """An unsigned (or badly signed) command: refused, as by a vehicle that enforces signing."""
        buf = bytes(msg.get_msgbuf())
        msgid = buf[7] | buf[8] << 8 | buf[9] << 16 if len(buf) >= 10 and buf[0] == 0xFD else (
            buf[5] if len(buf) >= 6 else -1)
        name = mavlink.mavlink_map[msgid].msgname if msgid in mavlink.mavlink_map else str(msgid)
        src = buf[5] if len(buf) >= 6 and buf[0] == 0xFD else (buf[3] if len(buf) >= 4 else -1)
        _log.warning("%s: refused %s from system %d: %s", link.kind, name, src, getattr(msg, "reason", ""))
        if self.truth is not None:
            self.truth.event("refused", self.now_s(), msg=name, link=link.kind, src_system=src,
                             reason=str(getattr(msg, "reason", "")))

    def handle(self, link: Link, msg: mavlink.MAVLink_message) -> None:
        """Route a message to the vehicles it is addressed to on ``link``; record commands in the truth."""
        kind = msg.get_type()
        target_system = getattr(msg, "target_system", None)
        if target_system is None or kind == "BAD_DATA":
            return
        target_component = getattr(msg, "target_component", 0)
        now = self.now_s()
        self.advance(now)
        accepted = False
        for i in link.vehicles:
            v = self.vehicles[i]
            if target_system not in (0, v.sysid) or target_component not in (0, v.autopilot.compid) or v.down:
                continue
            taken = self._dispatch(link, i, msg, now)
            accepted = accepted or bool(taken)
            self._events(v)
        if self.truth is not None and kind in COMMAND_TYPES:
            command = getattr(msg, "command", None)
            self.truth.event("received", now, msg=kind, link=link.kind, src_system=msg.get_srcSystem(),
                             src_component=msg.get_srcComponent(), target_system=target_system,
                             target_component=target_component, command=command, accepted=accepted)

    def _dispatch(self, link: Link, i: int, msg: mavlink.MAVLink_message, now: float) -> bool | None:
        kind = msg.get_type()
        reply = link.sender(i)
        if kind in ("COMMAND_LONG", "COMMAND_INT") and msg.command in (
                mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_CMD_REQUEST_MESSAGE,
                mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            if msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                result = self.set_interval(link, i, int(msg.param1), msg.param2)
            elif msg.command == mavlink.MAV_CMD_REQUEST_MESSAGE:
                result = self._request_message(link, i, int(msg.param1), now)
            else:
                result = self._request_message(link, i, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, now)
            reply(wire.command_ack(msg.command, result, msg.get_srcSystem(), msg.get_srcComponent()))
            return result == mavlink.MAV_RESULT_ACCEPTED
        if kind == "REQUEST_DATA_STREAM":
            ids = ((MSG_POSITION, MSG_MISSION_CURRENT, MSG_TARGET, MSG_SYS_STATE)
                   if msg.req_stream_id == mavlink.MAV_DATA_STREAM_ALL else DATA_STREAMS.get(msg.req_stream_id, ()))
            rate = msg.req_message_rate if msg.start_stop else 0
            for msgid in ids:
                self.set_interval(link, i, msgid, 1e6 / rate if rate > 0 else -1)
            return bool(ids)
        v = self.vehicles[i]
        return v.autopilot.handle(msg, now, v.state_at(now), reply, self.broadcaster(i))

    def _request_message(self, link: Link, i: int, msgid: int, now: float) -> int:
        """MAV_CMD_REQUEST_MESSAGE: one ``msgid`` now, on ``link``."""
        v = self.vehicles[i]
        ap = v.autopilot
        msg: mavlink.MAVLink_message | None
        if msgid == MSG_HEARTBEAT:
            msg = ap.heartbeat()
        elif msgid == MSG_POSITION:
            (geo,) = wire.to_geo(self.frame, [v.state_at(now)])
            msg = wire.global_position_int(geo, now, self.scenario.station.alt_m)
        elif msgid == MSG_TARGET:
            target = ap.position_target()
            if target is None:
                return int(mavlink.MAV_RESULT_ACCEPTED)  # accepted; nothing to send (as the stream)
            (geo,) = wire.to_geo(self.frame, [State(now, *target, 0.0, 0.0, 0.0)])
            msg = ap.position_target_message(geo, now)
        else:
            msg = ap.message(msgid, now)
        if msg is None:
            return int(mavlink.MAV_RESULT_UNSUPPORTED)
        link.send(i, msg)
        return int(mavlink.MAV_RESULT_ACCEPTED)

    # outgoing -----------------------------------------------------------------------
    def _positional(self, st: _Stream) -> State | None:
        """The local state a positional message of ``st`` encodes at its due time (None: not positional
        or nothing to send)."""
        if st.msgid == MSG_ADSB:
            return self.traffic[st.index].state_at(st.next_t_s)
        if st.msgid == MSG_POSITION:
            return self.vehicles[st.index].state_at(st.next_t_s)
        if st.msgid == MSG_TARGET:
            target = self.vehicles[st.index].autopilot.position_target()
            return None if target is None else State(st.next_t_s, *target, 0.0, 0.0, 0.0)
        return None

    def _emit(self, due: list[_Stream]) -> None:
        """Send the due messages, each computed at its own due time (one geodesy call for all)."""
        positional = [(st, s) for st in due if (s := self._positional(st)) is not None]
        geos = dict(zip([id(st) for st, _ in positional], wire.to_geo(self.frame, [s for _, s in positional]),
                        strict=True))
        for st in due:
            link, t = st.link, st.next_t_s
            if st.msgid == MSG_ADSB:
                link.send(link.vehicles[0], wire.adsb_vehicle(self.scenario.traffic[st.index], geos[id(st)]))
                continue
            ap = self.vehicles[st.index].autopilot
            if st.msgid == MSG_HEARTBEAT:
                link.send(st.index, ap.heartbeat())
            elif st.msgid == MSG_POSITION:
                link.send(st.index, wire.global_position_int(geos[id(st)], t, self.scenario.station.alt_m))
            elif st.msgid == MSG_TARGET:
                if id(st) in geos:
                    link.send(st.index, ap.position_target_message(geos[id(st)], t))
            else:
                msg = ap.message(st.msgid, t)
                if msg is not None:
                    link.send(st.index, msg)

    def _due(self, now: float) -> list[_Stream]:
        due: list[_Stream] = []
        while self._heap and self._heap[0][0] <= now:
            _, _, version, st = heapq.heappop(self._heap)
            if version == st.version and st.period_s is not None:
                due.append(st)
        return due

    def _reschedule(self, due: list[_Stream], now: float) -> None:
        for st in due:
            assert st.period_s is not None
            st.next_t_s += st.period_s
            if st.next_t_s < now - st.period_s:  # fell behind: skip, do not burst
                st.next_t_s = now
            heapq.heappush(self._heap, (st.next_t_s, next(self._order), st.version, st))

    def stop(self, *_: object) -> None:
        self._stop = True

    def run(self, duration_s: float | None = None) -> None:
        """Serve until :meth:`stop` (or a signal handler calling it) or ``duration_s`` of sim time."""
        while not self._stop:
            now = self.now_s()
            if duration_s is not None and now >= duration_s:
                break
            self.advance(now)
            due = self._due(now)
            if due:
                self._emit(due)
                self._reschedule(due, now)
            for link in self.links:
                link.flush()
            next_tick = (self.tick_index + 1) / TICKS_PER_S
            wait = min(_MAX_WAIT_S, max(0.0, (next_tick - self.now_s()) / self.time_scale))
            if self._heap:
                wait = min(wait, max(0.0, (self._heap[0][0] - self.now_s()) / self.time_scale))
            for key, _ in self.selector.select(wait):
                key.data()

    def close(self) -> None:
        for link in self.links:
            link.close()
        self.selector.close()
        if self.truth is not None:
            self.truth.close()


def _listen_tcp(bind: str, port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((bind, port))
    except OSError as exc:
        sock.close()
        raise LinkError(f"listening on tcp {bind}:{port}", str(exc)) from None
    sock.listen(1)
    return sock


def _udp(bind: str, port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((bind, port))
    except OSError as exc:
        sock.close()
        raise LinkError(f"binding udp {bind}:{port}", str(exc)) from None
    return sock


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not host:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


def _mavsdk_base(text: str) -> tuple[str, int]:
    return _host_port(text) if ":" in text else _host_port(f"127.0.0.1:{text}")


def open_links(sim: Simulator, *, bind: str = "127.0.0.1", udpout: Sequence[tuple[str, int]] = (),
               udpin: Sequence[int] = (), tcp: Sequence[int] = (), tcp_base: int | None = None,
               udpout_base: tuple[str, int] | None = None,
               mavsdk_udp_base: tuple[str, int] | None = None) -> list[str]:
    """Open the requested transports on ``sim``; returns the READY tokens that describe them."""
    tokens: list[str] = []
    for host, port in udpout:
        link = sim.add_link(UdpLink(sim, _udp(bind, 0), (host, port), "udpout"))
        tokens.append(f"udpout={host}:{port}@{link.port}")
    for port in udpin:
        tokens.append(f"udpin={sim.add_link(UdpLink(sim, _udp(bind, port), None, 'udpin')).port}")
    if udpout_base is not None:
        host, base = udpout_base
        pairs = []
        for i in range(len(sim.vehicles)):
            link = sim.add_link(UdpLink(sim, _udp(bind, 0), (host, base + i), "udpout-base", [i], relay=i == 0))
            pairs.append(f"{base + i}@{link.port}")
        tokens.append(f"udpout-base={host}:" + ",".join(pairs))
    if mavsdk_udp_base is not None:  # PX4 SITL's onboard link: the k-th PX4 vehicle sends to PORT + k
        host, base = mavsdk_udp_base
        pairs = []
        px4 = [i for i, v in enumerate(sim.vehicles) if v.autopilot.personality == "px4"]
        for k, i in enumerate(px4):
            link = sim.add_link(UdpLink(sim, _udp(bind, 0), (host, base + k), "mavsdk", [i], relay=False))
            pairs.append(f"{base + k}@{link.port}")
        tokens.append(f"mavsdk={host}:" + ",".join(pairs))
    everyone = range(len(sim.vehicles))
    for port in tcp:
        tokens.append(f"tcp={sim.add_link(TcpLink(sim, _listen_tcp(bind, port), everyone, True, 'tcp')).port}")
    if tcp_base is not None:
        ports = []
        for i in range(len(sim.vehicles)):
            port = tcp_base + TCP_BASE_STEP * i if tcp_base else 0  # 0: a free port for each vehicle
            ports.append(sim.add_link(TcpLink(sim, _listen_tcp(bind, port), [i], i == 0, "tcp-base")).port)
        tokens.append("tcp-base=" + ",".join(map(str, ports)))
    return tokens


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sitl_fixtures.sim", description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario", help="scenario TOML file")
    ap.add_argument("--udpout", type=_host_port, action="append", default=[], metavar="HOST:PORT",
                    help="send to a gcs listening there (gcs: udpin:)")
    ap.add_argument("--udpin", type=int, action="append", default=[], metavar="PORT",
                    help="listen on this UDP port, answer the last sender (gcs: udpout:); 0 = pick one")
    ap.add_argument("--tcp", type=int, action="append", default=[], metavar="PORT",
                    help="TCP server, one client at a time, all vehicles; 0 = pick a free port")
    ap.add_argument("--tcp-base", type=int, metavar="PORT",
                    help="one TCP server per vehicle, vehicle i on PORT + 10*i (0 = free ports)")
    ap.add_argument("--udpout-base", type=_host_port, metavar="HOST:PORT",
                    help="one UDP link per vehicle: vehicle i sends from its own socket to HOST:PORT+i "
                         "(PX4 SITL style, e.g. 127.0.0.1:14540 for MAVSDK)")
    ap.add_argument("--mavsdk-udp-base", type=_mavsdk_base, metavar="[HOST:]PORT",
                    help="PX4 vehicles only: the k-th PX4 vehicle also sends from its own socket to HOST:PORT+k "
                         "(PX4 SITL's MAVSDK link, 14540 + k; HOST defaults to 127.0.0.1)")
    ap.add_argument("--bind", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    ap.add_argument("--time-scale", type=float, default=1.0, help="sim seconds per wall second")
    ap.add_argument("--duration-s", type=float, help="stop after this much sim time (default: run until signalled)")
    ap.add_argument("--adsb-on-request", action="store_true",
                    help="relay ADS-B traffic only once asked with SET_MESSAGE_INTERVAL(246)")
    ap.add_argument("--mission-ready-s", type=float, default=2.0, metavar="S",
                    help="mission uploads are refused (MISSION_ACK NO_SPACE) for this much sim time after boot")
    ap.add_argument("--truth-out", metavar="PATH",
                    help="write the run's exact truth as JSON lines (header, per-tick states, events)")
    ap.add_argument("--signing-key-file", metavar="FILE",
                    help="require MAVLink 2 signatures (32-byte key, raw or 64 hex digits) on every command-type "
                         "message; unsigned ones are refused (truth event 'refused')")
    ap.add_argument("--log-level", default="INFO")
    a = ap.parse_args(argv)
    logging.basicConfig(level=a.log_level.upper(), stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s")
    if not (a.udpout or a.udpin or a.tcp or a.tcp_base is not None or a.udpout_base is not None
            or a.mavsdk_udp_base is not None):
        ap.error("give at least one of --udpout, --udpin, --tcp, --tcp-base, --udpout-base, --mavsdk-udp-base")
    if a.time_scale <= 0.0:
        ap.error("--time-scale must be > 0")
    try:
        scenario = load_scenario(a.scenario)
        try:
            sim = Simulator(scenario, time_scale=a.time_scale, adsb_on_request=a.adsb_on_request,
                            truth_out=a.truth_out, mission_ready_s=a.mission_ready_s,
                            signing_key=None if a.signing_key_file is None else load_signing_key(
                                a.signing_key_file, "--signing-key-file"))
        except OSError as exc:
            raise GcsError(f"writing the truth to {a.truth_out}", str(exc)) from None
        try:
            tokens = open_links(sim, bind=a.bind, udpout=a.udpout, udpin=a.udpin, tcp=a.tcp, tcp_base=a.tcp_base,
                                udpout_base=a.udpout_base, mavsdk_udp_base=a.mavsdk_udp_base)
        except GcsError:
            sim.close()
            raise
    except GcsError as exc:
        print(f"sim: {exc}", file=sys.stderr)
        return 2

    def on_signal(signum: int, frame: FrameType | None) -> None:
        sim.stop()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    head = [f"start_unix_s={sim.start_unix_s:.6f}", "vehicles=" + ",".join(str(v.sysid) for v in sim.vehicles),
            f"traffic={len(sim.traffic)}"]
    print("READY " + " ".join(head + tokens), flush=True)
    try:
        sim.run(a.duration_s)
    finally:
        sim.close()
    _log.info("stopped at sim time %.1f s", sim.now_s())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
