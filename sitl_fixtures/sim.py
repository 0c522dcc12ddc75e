"""The live simulator: several vehicles that speak MAVLink like ArduPilot SITL.

``python -m sitl_fixtures.sim SCENARIO.toml --udpout 127.0.0.1:14550`` (or ``--udpin
PORT``, ``--tcp PORT``, ``--tcp-base PORT``; several may be given).  Once serving it
prints one line on stdout, e.g.::

    READY start_unix_s=1765533600.123456 vehicles=1,2 traffic=1 tcp=5760

``tcp=``/``udpin=`` give the ports listened on (``0`` on the command line picks a free
one), ``udpout=`` the local port it sends from, ``tcp-base=`` one port per vehicle in
scenario order.  ``start_unix_s`` is the wall time of sim time 0: the truth of a live
run is ``truth.scenario_truth(s, ..., start_unix_s=...)`` (at ``--time-scale 1``).

Like ArduPilot:

* each vehicle is its own MAVLink system (sysid from the scenario, component 1) and
  sends HEARTBEAT at 1 Hz on every link that carries it;
* nothing else until asked: COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL (param1 = msgid,
  param2 = interval in µs; 0 = the default rate, -1 = stop) sets the rate of
  GLOBAL_POSITION_INT (default 4 Hz), HEARTBEAT (1 Hz), ADSB_VEHICLE (1 Hz per
  target) or POSITION_TARGET_GLOBAL_INT (1 Hz) on the link it came in on, answered by a COMMAND_ACK from the vehicle,
  addressed to the requester (target_system/target_component); other commands are
  answered MAV_RESULT_UNSUPPORTED.  Rates belong to the link and survive a TCP client
  reconnecting (as ArduPilot's serial channels do);
* POSITION_TARGET_GLOBAL_INT, once asked for, only from a vehicle that has a guided
  position target (:attr:`SimVehicle.goal_m`: the scenario's ``goal_m`` of a GUIDED
  vehicle), as ArduCopter sends it only while its flight mode has a position target;
  the others accept the request and send nothing;
* ADS-B traffic is relayed as ADSB_VEHICLE by the first vehicle (a vehicle with an ADS-B
  receiver forwards what it hears): ON by default at 1 Hz per target, or only once
  asked with ``--adsb-on-request``;
* ``--tcp`` serves one client at a time and waits for the next when it drops;
  ``--tcp-base PORT`` listens on PORT + 10·i for vehicle i alone (several SITL
  instances); ``--udpin`` answers whoever last sent to it.

Sim time runs at ``--time-scale`` times wall time; message rates, time_boot_ms and
positions follow sim time, positions computed analytically at each message's own time.
``--duration-s`` stops after that much sim time; SIGTERM / SIGINT stop cleanly (exit 0).

Seam for guided control (next issue): :meth:`Simulator.handle` dispatches incoming
messages by type (add SET_POSITION_TARGET_LOCAL_NED there) and each
:class:`SimVehicle` owns a mutable :class:`~sitl_fixtures.motion.Motion` and the goal it
reports (``goal_m``; None under velocity control).
"""

from __future__ import annotations

import argparse
import contextlib
import heapq
import itertools
import logging
import selectors
import signal
import socket
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import FrameType

from adapters.mav import mavlink
from gcs.errors import GcsError, LinkError
from sitl_fixtures import wire
from sitl_fixtures.motion import Motion, State
from sitl_fixtures.scenario import Scenario, VehicleSpec, load_scenario

_log = logging.getLogger("sitl_fixtures.sim")

MSG_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
MSG_POSITION = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
MSG_ADSB = mavlink.MAVLINK_MSG_ID_ADSB_VEHICLE
MSG_TARGET = mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT
DEFAULT_RATE_HZ = {MSG_HEARTBEAT: 1.0, MSG_POSITION: 4.0, MSG_ADSB: 1.0, MSG_TARGET: 1.0}
MAX_RATE_HZ = 50.0
TCP_BASE_STEP = 10
_MAX_WAIT_S = 0.1  # the loop wakes at least this often (to notice a stop request)
_TCP_BUFFER_CAP = 1 << 20  # a client that stops reading loses whole packets beyond this


@dataclass
class SimVehicle:
    """A vehicle of the running simulation; its motion may be changed while it flies."""

    spec: VehicleSpec
    motion: Motion
    goal_m: tuple[float, float] | None = None  # the position target it reports (east, north m); None: none

    @property
    def sysid(self) -> int:
        return self.spec.sysid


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
        self.packers = {i: wire.Packer(sim.vehicles[i].sysid) for i in self.vehicles}
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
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
        self.write(self.packers[vehicle_index].pack(msg))

    def received(self, data: bytes) -> None:
        try:
            msgs = self.parser.parse_buffer(data) or []
        except mavlink.MAVError as exc:  # robust_parsing turns most of these into bad_data
            _log.debug("%s: undecodable input: %s", self.kind, exc)
            return
        for msg in msgs:
            self.sim.handle(self, msg)


class UdpLink(Link):
    """UDP: sends to a fixed peer (``--udpout``) or to whoever last sent to it (``--udpin``)."""

    def __init__(self, sim: Simulator, sock: socket.socket, peer: tuple[str, int] | None, kind: str) -> None:
        super().__init__(sim, kind, range(len(sim.vehicles)), relay=True)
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
    """A TCP server serving one client at a time, like SITL's serial0."""

    def __init__(self, sim: Simulator, listener: socket.socket, vehicles: Sequence[int], relay: bool,
                 kind: str) -> None:
        super().__init__(sim, kind, vehicles, relay)
        self.listener = listener
        self.port = listener.getsockname()[1]
        listener.setblocking(False)
        self.client: socket.socket | None = None
        self._out = bytearray()
        sim.selector.register(listener, selectors.EVENT_READ, self._on_accept)

    def _on_accept(self) -> None:
        try:
            client, addr = self.listener.accept()
        except BlockingIOError:
            return
        client.setblocking(False)
        client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.client = client
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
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

    def _drop(self, why: str) -> None:
        if self.client is None:
            return
        _log.info("%s port %d: client dropped (%s); waiting for the next", self.kind, self.port, why)
        self.sim.selector.unregister(self.client)
        self.client.close()
        self.client = None
        self._out.clear()
        self.sim.selector.register(self.listener, selectors.EVENT_READ, self._on_accept)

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
        self._drop("simulator stopping")
        self.sim.selector.unregister(self.listener)
        self.listener.close()


class Simulator:
    """The fleet, its links and the emission schedule; :meth:`run` is the event loop."""

    def __init__(self, scenario: Scenario, *, time_scale: float = 1.0, adsb_on_request: bool = False,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        if time_scale <= 0.0:
            raise ValueError("time_scale must be > 0")
        self.scenario = scenario
        self.time_scale = time_scale
        self.adsb_on_request = adsb_on_request
        self.vehicles = [SimVehicle(v, Motion(v.motion.legs()), wire.guided_goal(v)) for v in scenario.vehicles]
        self.traffic = [Motion(t.motion.legs()) for t in scenario.traffic]
        self.frame = wire.station_frame(scenario.station)
        self.heartbeats = [wire.heartbeat(v.mode) for v in scenario.vehicles]
        self.selector = selectors.DefaultSelector()
        self.links: list[Link] = []
        self._monotonic = monotonic
        self._mono0 = monotonic()
        self.start_unix_s = time.time()
        self._heap: list[tuple[float, int, int, _Stream]] = []
        self._order = itertools.count()
        self._stop = False
        self._handlers: dict[str, Callable[[Link, mavlink.MAVLink_message], None]] = {
            "COMMAND_LONG": self._on_command_long,
        }

    # time -----------------------------------------------------------------------
    def now_s(self) -> float:
        """Sim time (s since start)."""
        return (self._monotonic() - self._mono0) * self.time_scale

    # links and streams ------------------------------------------------------------
    def add_link(self, link: Link) -> Link:
        for i in link.vehicles:
            for msgid in (MSG_HEARTBEAT, MSG_POSITION, MSG_TARGET):
                link.streams[(i, msgid)] = [_Stream(link, msgid, i, 1.0 / DEFAULT_RATE_HZ[MSG_HEARTBEAT]
                                                    if msgid == MSG_HEARTBEAT else None)]
        if link.relay and link.vehicles and self.traffic:
            period = None if self.adsb_on_request else 1.0 / DEFAULT_RATE_HZ[MSG_ADSB]
            link.streams[(link.vehicles[0], MSG_ADSB)] = [_Stream(link, MSG_ADSB, j, period)
                                                          for j in range(len(self.traffic))]
        for group in link.streams.values():
            self._restart(group)
        self.links.append(link)
        return link

    def _restart(self, group: list[_Stream]) -> None:
        """(Re)schedule streams from now, spread across their period."""
        now = self.now_s()
        for k, st in enumerate(group):
            st.version += 1
            if st.period_s is not None:
                st.next_t_s = now + st.period_s * k / len(group)
                heapq.heappush(self._heap, (st.next_t_s, next(self._order), st.version, st))

    def set_interval(self, link: Link, vehicle_index: int, msgid: int, interval_us: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL on ``link``; returns the MAV_RESULT."""
        if msgid not in DEFAULT_RATE_HZ:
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
    def handle(self, link: Link, msg: mavlink.MAVLink_message) -> None:
        handler = self._handlers.get(msg.get_type())
        if handler is not None:
            handler(link, msg)

    def _on_command_long(self, link: Link, msg: mavlink.MAVLink_message) -> None:
        if msg.target_component not in (0, wire.COMPONENT_ID):
            return
        for i in link.vehicles:
            if msg.target_system not in (0, self.vehicles[i].sysid):
                continue
            if msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                result = self.set_interval(link, i, int(msg.param1), msg.param2)
            else:
                result = int(mavlink.MAV_RESULT_UNSUPPORTED)
            link.send(i, wire.command_ack(msg.command, result, msg.get_srcSystem(), msg.get_srcComponent()))

    # outgoing -----------------------------------------------------------------------
    def _state(self, st: _Stream) -> State:
        """The local state a positional message of ``st`` encodes, at its due time."""
        if st.msgid == MSG_ADSB:
            return self.traffic[st.index].state_at(st.next_t_s)
        vehicle = self.vehicles[st.index]
        state = vehicle.motion.state_at(st.next_t_s)
        if st.msgid == MSG_TARGET:
            assert vehicle.goal_m is not None
            return wire.goal_state(state, vehicle.goal_m)
        return state

    def _emit(self, due: list[_Stream]) -> None:
        """Send the due messages, each computed at its own due time (one geodesy call for all)."""
        sending = [st for st in due if st.msgid != MSG_TARGET or self.vehicles[st.index].goal_m is not None]
        moving = [st for st in sending if st.msgid != MSG_HEARTBEAT]
        geos = dict(zip(map(id, moving), wire.to_geo(self.frame, [self._state(st) for st in moving]), strict=True))
        for st in sending:
            link = st.link
            if st.msgid == MSG_HEARTBEAT:
                link.send(st.index, self.heartbeats[st.index])
            elif st.msgid == MSG_POSITION:
                link.send(st.index, wire.global_position_int(geos[id(st)], st.next_t_s, self.scenario.station.alt_m))
            elif st.msgid == MSG_TARGET:
                link.send(st.index, wire.position_target_global_int(geos[id(st)], st.next_t_s))
            else:
                link.send(link.vehicles[0], wire.adsb_vehicle(self.scenario.traffic[st.index], geos[id(st)]))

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
            due = self._due(now)
            if due:
                self._emit(due)
                self._reschedule(due, now)
            for link in self.links:
                link.flush()
            wait = _MAX_WAIT_S
            if self._heap:
                wait = min(wait, max(0.0, (self._heap[0][0] - self.now_s()) / self.time_scale))
            for key, _ in self.selector.select(wait):
                key.data()

    def close(self) -> None:
        for link in self.links:
            link.close()
        self.selector.close()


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


def open_links(sim: Simulator, *, bind: str = "127.0.0.1", udpout: Sequence[tuple[str, int]] = (),
               udpin: Sequence[int] = (), tcp: Sequence[int] = (), tcp_base: int | None = None) -> list[str]:
    """Open the requested transports on ``sim``; returns the READY tokens that describe them."""
    tokens: list[str] = []
    for host, port in udpout:
        link = sim.add_link(UdpLink(sim, _udp(bind, 0), (host, port), "udpout"))
        tokens.append(f"udpout={host}:{port}@{link.port}")
    for port in udpin:
        tokens.append(f"udpin={sim.add_link(UdpLink(sim, _udp(bind, port), None, 'udpin')).port}")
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
    ap.add_argument("--bind", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    ap.add_argument("--time-scale", type=float, default=1.0, help="sim seconds per wall second")
    ap.add_argument("--duration-s", type=float, help="stop after this much sim time (default: run until signalled)")
    ap.add_argument("--adsb-on-request", action="store_true",
                    help="relay ADS-B traffic only once asked with SET_MESSAGE_INTERVAL(246)")
    ap.add_argument("--log-level", default="INFO")
    a = ap.parse_args(argv)
    logging.basicConfig(level=a.log_level.upper(), stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s")
    if not (a.udpout or a.udpin or a.tcp or a.tcp_base is not None):
        ap.error("give at least one of --udpout, --udpin, --tcp, --tcp-base")
    if a.time_scale <= 0.0:
        ap.error("--time-scale must be > 0")
    try:
        scenario = load_scenario(a.scenario)
        sim = Simulator(scenario, time_scale=a.time_scale, adsb_on_request=a.adsb_on_request)
        try:
            tokens = open_links(sim, bind=a.bind, udpout=a.udpout, udpin=a.udpin, tcp=a.tcp, tcp_base=a.tcp_base)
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
