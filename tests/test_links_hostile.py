"""A live link against a hostile peer: forged HEARTBEATs, spoofed senders, junk.

Everything is real: a real :class:`MavlinkLink` on loopback, real pymavlink packets, and real UDP
sockets on the other side that record every datagram gcs sends them (the sniffer).  The hostile
peer claims broadcast ids, gcs's own ids, components and types that are not autopilots, every
system id there is, and sends from thousands of source ports; a real vehicle (a pymavlink peer
that heartbeats as an ArduCopter, or the bundled simulator as its own process) shares the link.
No timing in assertions: counts and bounds, waiting on conditions with generous timeouts.
"""

from __future__ import annotations

import contextlib
import logging
import selectors
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from adapters.links import GCS_COMPID, GCS_SYSID, MAVSDK_COMPID, MAVSDK_SYSID, MavlinkLink
from adapters.mav import mavlink
from gcs.clock import ManualClock
from gcs.counters import Counters
from gcs.errors import LinkError
from gcs.vehicles import is_vehicle_heartbeat
from tests import simproc

T0 = 1_700_000_000.0
WAIT_S = 20.0  # generous: how long to wait for something that must happen
ROOT = Path(__file__).resolve().parent.parent
HEADON = ROOT / "sitl_fixtures" / "scenarios" / "headon.toml"
CMD = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
REQUESTS_PER_ROUND = 5  # GLOBAL_POSITION_INT, ADSB_VEHICLE, POSITION_TARGET_GLOBAL_INT, MISSION_CURRENT, EXTENDED_SYS_STATE
QUAD, ARDU, PX4 = mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink.MAV_AUTOPILOT_PX4


def wait_until(cond: Callable[[], bool], what: str, timeout_s: float = WAIT_S) -> None:
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def heartbeat(sysid: int, compid: int, vehicle_type: int = QUAD, autopilot: int = ARDU) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return bytes(mav.heartbeat_encode(vehicle_type, autopilot, 0, 0, mavlink.MAV_STATE_ACTIVE).pack(mav))


def position(sysid: int, n: int) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    msg = mav.global_position_int_encode(n, 473977000 + n, 85456000, 500000, 20000, 100, -200, 0, 9000)
    return bytes(msg.pack(mav))


def text(sysid: int, compid: int) -> bytes:
    """A valid packet that is not a heartbeat."""
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return bytes(mav.statustext_encode(mavlink.MAV_SEVERITY_INFO, b"hello").pack(mav))


@dataclass(frozen=True)
class Heard:
    """One message gcs sent, as one socket of the other side received it."""

    sock: int  # index into the Wire's sockets
    msg: Any

    @property
    def target(self) -> tuple[int, int | None] | None:
        if not hasattr(self.msg, "target_system"):
            return None
        return self.msg.target_system, getattr(self.msg, "target_component", None)


class Wire:
    """The other side of the link: real UDP sockets on loopback, each recording every datagram
    gcs sends it (the sniffer).  Sockets can be added while it runs (a sender per source port)."""

    def __init__(self) -> None:
        self.socks: list[socket.socket] = []
        self.datagrams: list[tuple[int, bytes]] = []
        self._heard: list[Heard] = []  # decoded so far
        self._heard_of: list[int] = []  # the datagrams decoded so far
        self._sel = selectors.DefaultSelector()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def add(self) -> int:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        sock.setblocking(False)
        with self._lock:
            self.socks.append(sock)
            index = len(self.socks) - 1
            self._sel.register(sock, selectors.EVENT_READ, index)
        return index

    def send(self, index: int, data: bytes, dest: Any) -> None:
        self.socks[index].sendto(data, dest)

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                events = self._sel.select(timeout=0) if self.socks else []
            if not events:
                time.sleep(0.002)
                continue
            for key, _ in events:
                with contextlib.suppress(BlockingIOError):
                    while True:
                        data = key.fileobj.recv(65536)  # type: ignore[union-attr]
                        with self._lock:
                            self.datagrams.append((key.data, data))

    def heard(self) -> list[Heard]:
        """Every message received so far, decoded (each datagram on its own)."""
        with self._lock:
            datagrams = self.datagrams[len(self._heard_of):]
        for index, data in datagrams:
            parser = mavlink.MAVLink(None)
            parser.robust_parsing = True
            self._heard += [Heard(index, m) for m in parser.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]
            self._heard_of.append(index)
        return list(self._heard)

    def count(self) -> int:
        with self._lock:
            return len(self.datagrams)

    def __enter__(self) -> Wire:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self._sel.close()
        for sock in self.socks:
            sock.close()


class Inbox(simproc.Inbox):
    def positions(self, sysid: int) -> list[int]:
        with self._lock:
            return [p.msg.time_boot_ms for p in self.packets
                    if p.msg.get_type() == "GLOBAL_POSITION_INT" and p.msg.get_srcSystem() == sysid]


@contextlib.contextmanager
def udpin(counters: Counters | None = None, **kw: Any) -> Iterator[tuple[MavlinkLink, Inbox, Wire]]:
    inbox = Inbox()
    link = MavlinkLink("udpin:127.0.0.1:0", inbox.put, ManualClock(T0), counters or Counters(), **kw)
    with link, Wire() as wire:
        yield link, inbox, wire


def stream_requests(heard: list[Heard]) -> list[Heard]:
    return [h for h in heard if h.msg.get_type() == "COMMAND_LONG" and h.msg.command == CMD]


def targeted(heard: list[Heard]) -> list[Heard]:
    return [h for h in heard if h.target is not None]


# The forged HEARTBEATs: (sysid, compid, type, autopilot) and whether gcs may address them.
FORGED_NEVER = [
    (0, 0, QUAD, ARDU), (0, 1, QUAD, ARDU), (7, 0, QUAD, ARDU),  # broadcast ids
    (GCS_SYSID, GCS_COMPID, QUAD, ARDU), (GCS_SYSID, 1, QUAD, ARDU),  # gcs's own ids
    (MAVSDK_SYSID, MAVSDK_COMPID, QUAD, ARDU), (MAVSDK_SYSID, 1, QUAD, PX4),  # its MAVSDK instance's
    (8, 1, mavlink.MAV_TYPE_GCS, ARDU), (9, 1, mavlink.MAV_TYPE_GIMBAL, ARDU),  # not vehicle types
    (10, 1, mavlink.MAV_TYPE_ADSB, ARDU), (11, 1, mavlink.MAV_TYPE_ONBOARD_CONTROLLER, PX4),
    (12, 1, QUAD, mavlink.MAV_AUTOPILOT_INVALID),  # not an autopilot
    (13, mavlink.MAV_COMP_ID_GIMBAL, QUAD, ARDU), (14, mavlink.MAV_COMP_ID_CAMERA, QUAD, ARDU),  # not autopilot components
    (15, mavlink.MAV_COMP_ID_MISSIONPLANNER, QUAD, ARDU), (16, mavlink.MAV_COMP_ID_UDP_BRIDGE, QUAD, ARDU),
]


def check_policy(heard: list[Heard], autopilots: dict[int, set[int]], vehicle_socks: dict[int, set[int]]) -> None:
    """Nothing targeted goes to a broadcast or own id, or to anything but an autopilot that heartbeated
    (``autopilots``: sysid -> the components that did), and only to a socket that system was heard from."""
    for h in targeted(heard):
        sysid, compid = h.target  # type: ignore[misc]
        assert sysid != 0 and compid != 0, h.msg
        assert sysid not in (GCS_SYSID, MAVSDK_SYSID), h.msg
        assert compid is None or compid in autopilots.get(sysid, set()), h.msg
        assert h.sock in vehicle_socks.get(sysid, set()), (h.msg, h.sock)


# --------------------------------------------------------------------------- forged heartbeats

class Flood:
    """A hostile peer sending forged HEARTBEATs from one socket, over and over, on its own thread."""

    def __init__(self, wire: Wire, dest: Any, forged: list[tuple[int, int, int, int]]) -> None:
        self.sock = wire.add()
        self._wire, self._dest = wire, dest
        self._packets = [heartbeat(*f) for f in forged]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.passes = 0

    def _run(self) -> None:
        while not self._stop.is_set():
            for packet in self._packets:
                with contextlib.suppress(BlockingIOError):
                    self._wire.send(self.sock, packet, self._dest)
            self.passes += 1
            time.sleep(0.01)

    def __enter__(self) -> Flood:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def autopilot_ids(forged: list[tuple[int, int, int, int]]) -> dict[int, set[int]]:
    out: dict[int, set[int]] = {}
    for sysid, compid, vtype, ap in forged:
        if is_vehicle_heartbeat(vtype, ap, compid):
            out.setdefault(sysid, set()).add(compid)
    return out


# the never-addressable ids, then every system id with several components (only the first is its autopilot)
FORGED = FORGED_NEVER + [(s, c, QUAD, ARDU) for s in range(2, 256) for c in (1, 2, 0, 200)]
FORGED_SYSIDS = set(range(2, 255)) - {MAVSDK_SYSID}  # the systems gcs may ask (one autopilot component each)


def test_forged_heartbeats_cost_a_bounded_number_of_requests_and_never_reach_broadcast_or_own_ids() -> None:
    max_vehicles, tries = 6, 2
    counters = Counters()
    with udpin(counters, limits_for=frozenset({1}), max_vehicles=max_vehicles, stream_requests_max=tries,
               heartbeat_period_s=0.02, stream_retry_s=0.05, max_requests_per_s=10_000.0,
               peer_timeout_s=3600.0) as (link, inbox, wire):
        assert link.local_address is not None
        dest = link.local_address
        vehicle = wire.add()
        wire.send(vehicle, heartbeat(1, 1), dest)  # a fleet ArduCopter, before the flood
        wait_until(lambda: link.vehicles == {1: 1}, "the fleet vehicle admitted")
        most = 0
        with Flood(wire, dest, FORGED) as flood:
            def all_asked() -> bool:
                nonlocal most
                most = max(most, len(link.vehicles))
                asked = Counter(h.target for h in stream_requests(wire.heard()) if h.sock == flood.sock)
                return {t[0] for t in asked} >= FORGED_SYSIDS and all(
                    n >= tries * REQUESTS_PER_ROUND for n in asked.values())
            # the forged vehicles take turns: each is asked `tries` times, given up on, replaced, ignored
            wait_until(all_asked, "every forged vehicle asked as often as allowed", timeout_s=60.0)
            def answered() -> bool:  # (a datagram may be lost beside the flood: it answers until heard)
                wire.send(vehicle, heartbeat(1, 1) + position(1, 1), dest)
                return bool(inbox.positions(1))

            wait_until(answered, "the vehicle's position")
            before = len([h for h in targeted(wire.heard()) if h.sock == flood.sock])
            passes = flood.passes
            wait_until(lambda: flood.passes >= passes + 3, "the flood again, three times")
        heartbeats_now = sum(h.msg.get_type() == "HEARTBEAT" for h in wire.heard())
        wait_until(lambda: sum(h.msg.get_type() == "HEARTBEAT" for h in wire.heard()) >= heartbeats_now + 20,
                   "20 more heartbeat periods")  # many retry periods later
        heard = wire.heard()
        forger = flood.sock

    autopilots = autopilot_ids(FORGED) | {1: {1}}
    check_policy(heard, autopilots, {**{s: {forger} for s in autopilots}, 1: {vehicle}})
    per_target = Counter(h.target for h in stream_requests(heard))
    forged_targets = set(per_target) - {(1, 1)}
    assert sorted(t[0] for t in forged_targets) == sorted(FORGED_SYSIDS)  # one component per system, never a refused id
    assert all(per_target[t] == tries * REQUESTS_PER_ROUND for t in forged_targets)  # bounded per system
    assert most <= max_vehicles + 1  # and at once per link ([links] max_vehicles, and the fleet vehicle)
    assert len([h for h in targeted(heard) if h.sock == forger]) == before  # the same flood again costs nothing more
    # the fleet vehicle, admitted whatever the table held, got its requests and its parameter reads
    assert per_target[(1, 1)] >= REQUESTS_PER_ROUND
    assert {h.msg.get_type() for h in targeted(heard) if h.sock == vehicle} == {"COMMAND_LONG", "PARAM_REQUEST_READ"}
    assert counters["link_heartbeat_refused"] > 0 and counters["link_second_autopilot"] > 0
    assert counters["link_vehicles_full"] > 0
    # nothing but gcs's heartbeats and requests went out; every datagram of the forger's bounded
    assert {h.msg.get_type() for h in heard} == {"HEARTBEAT", "COMMAND_LONG", "PARAM_REQUEST_READ"}
    assert all(h.target is None for h in heard if h.msg.get_type() == "HEARTBEAT")


def test_the_request_budget_puts_the_fleet_first_and_bounds_a_flood_of_vehicles() -> None:
    """With room for every forged vehicle, the token bucket ([links] max_requests_per_s) alone bounds what
    they cost, a round at a time, and the fleet vehicle heard after them is asked next."""
    with udpin(limits_for=frozenset({1}), max_vehicles=255, max_requests_per_s=2.0,
               peer_timeout_s=3600.0) as (link, _inbox, wire):
        assert link.local_address is not None
        forger, vehicle = wire.add(), wire.add()
        for sysid in range(2, 200):
            wire.send(forger, heartbeat(sysid, 1), link.local_address)
        wire.send(vehicle, heartbeat(1, 1), link.local_address)
        wait_until(lambda: any(h.sock == vehicle for h in stream_requests(wire.heard())), "the fleet vehicle asked")
        heard = wire.heard()
        first = next(i for i, h in enumerate(heard) if h.sock == vehicle and h.msg.get_type() == "COMMAND_LONG")
        forged_before = {h.target for h in stream_requests(heard[:first])}
        wait_until(lambda: len({h.target for h in stream_requests(wire.heard()) if h.sock == forger}) >= 2,
                   "the forged vehicles asked in their turn")
    assert len(forged_before) <= 1  # one burst at most went to them before the fleet's turn


@pytest.mark.parametrize("kind", ["udpin", "tcpin"])
def test_send_refuses_broadcast_own_and_unheard_targets(kind: str) -> None:
    counters = Counters()
    link = MavlinkLink(f"{kind}:127.0.0.1:0", lambda p: None, ManualClock(T0), counters)
    with link, contextlib.ExitStack() as stack:
        assert link.local_address is not None
        if kind == "udpin":
            sock = stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_DGRAM))
            sock.sendto(heartbeat(3, 1), link.local_address)
        else:
            sock = stack.enter_context(socket.create_connection(link.local_address[:2], timeout=WAIT_S))
            sock.sendall(heartbeat(3, 1))
        wait_until(lambda: link.vehicles == {3: 1}, "the vehicle's heartbeat")
        mav = link.mav

        def command(sysid: int, compid: int) -> Any:
            return mav.command_long_encode(sysid, compid, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0)

        refused = [command(0, 0), command(0, 1), command(3, 0), command(GCS_SYSID, GCS_COMPID), command(GCS_SYSID, 1),
                   command(MAVSDK_SYSID, MAVSDK_COMPID), command(4, 1), command(3, 2),
                   mav.set_mode_encode(0, 1, 4),  # names a system only
                   mav.set_position_target_local_ned_encode(0, 0, 0, 1, 0xDC7, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0)]
        for msg in refused:
            with pytest.raises(LinkError, match="refused"):
                link.send(msg)
        link.send(command(3, 1))
        link.send(mav.set_mode_encode(3, 1, 4))
        link.send(mav.statustext_encode(mavlink.MAV_SEVERITY_INFO, b"untargeted"))
    assert counters["link_refused_target"] == len(refused)


# --------------------------------------------------------------------------- the udpin peer table

def test_spoofed_senders_leave_a_bounded_peer_table_and_junk_makes_no_peer() -> None:
    max_peers, senders, junk_senders = 8, 2000, 500
    counters = Counters()
    with udpin(counters, max_peers=max_peers, peer_timeout_s=3600.0, heartbeat_period_s=0.05) as (link, inbox, wire):
        assert link.local_address is not None
        dest = link.local_address
        vehicle = wire.add()
        wire.send(vehicle, heartbeat(1, 1), dest)
        wait_until(lambda: len(stream_requests(wire.heard())) >= REQUESTS_PER_ROUND, "the vehicle asked")
        wire.send(vehicle, position(1, 1), dest)  # it answers: no more requests unless something disturbs it
        wait_until(lambda: bool(inbox.positions(1)), "the vehicle's position")
        junk = [wire.add() for _ in range(junk_senders)]
        for i in junk:
            wire.send(i, b"\xfe" * 64 + b"\xfd\x09\x00\x00" + bytes(20), dest)
        largest = 0
        spoofed = []
        for n in range(senders):
            i = wire.add()
            spoofed.append(i)
            wire.send(i, text(100 + n % 100, 1), dest)  # valid MAVLink, not an autopilot
            if n % 100 == 0:
                largest = max(largest, len(link.peers))
                wire.send(vehicle, position(1, 2 + n), dest)  # the vehicle keeps talking
        wait_until(lambda: link.received >= senders + 2, "every spoofed sender read")
        wait_until(lambda: counters["link_peers_full"] >= senders - max_peers, "the refused senders counted")
        largest = max(largest, len(link.peers))
        heartbeats = sum(h.msg.get_type() == "HEARTBEAT" for h in wire.heard() if h.sock == vehicle)
        wait_until(lambda: sum(h.msg.get_type() == "HEARTBEAT" for h in wire.heard() if h.sock == vehicle)
                   >= heartbeats + 5, "five more heartbeats to the vehicle")
        heard = wire.heard()
        peers = link.peers
        vehicle_addr = wire.socks[vehicle].getsockname()

    assert largest <= max_peers and len(peers) == max_peers
    assert vehicle_addr in peers  # the vehicle (an autopilot) keeps its place
    receivers = {h.sock for h in heard}
    assert not receivers & set(junk)  # junk never makes a peer
    assert len(receivers) <= max_peers  # gcs talks to at most max_peers addresses (never forgotten here)
    greeted = Counter(h.sock for h in heard if h.msg.get_type() == "HEARTBEAT")
    assert all(greeted[i] >= 1 for i in receivers)
    # new peers got a heartbeat, and the vehicle's stream state was not disturbed by them
    assert len(stream_requests([h for h in heard if h.sock == vehicle])) == REQUESTS_PER_ROUND
    assert all(h.target is None for h in heard if h.sock != vehicle)  # nothing targeted to the spoofed peers


def test_an_autopilot_displaces_a_lesser_peer_and_silent_peers_are_forgotten(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="gcs.links")
    max_peers = 4
    with udpin(max_peers=max_peers, peer_timeout_s=0.5, heartbeat_period_s=0.05) as (link, inbox, wire):
        assert link.local_address is not None
        dest = link.local_address
        chatter = [wire.add() for _ in range(300)]
        for i in chatter:
            wire.send(i, text(200, 1), dest)
        wait_until(lambda: link.received >= 300, "the chatter read")
        assert len(link.peers) == max_peers
        vehicle = wire.add()
        wire.send(vehicle, heartbeat(1, 1), dest)  # the table is full of peers that are not autopilots
        wait_until(lambda: wire.socks[vehicle].getsockname() in link.peers, "the vehicle admitted")
        wait_until(lambda: len(stream_requests([h for h in wire.heard() if h.sock == vehicle])) >= REQUESTS_PER_ROUND,
                   "the vehicle asked for its streams")
        assert len(link.peers) == max_peers

        def only_the_vehicle() -> bool:  # the vehicle keeps talking; the chatter has stopped
            wire.send(vehicle, heartbeat(1, 1) + position(1, 1), dest)
            time.sleep(0.05)
            return link.peers == [wire.socks[vehicle].getsockname()]

        wait_until(only_the_vehicle, "the silent peers forgotten")
        assert inbox.positions(1)
    new_peer_lines = [r for r in caplog.records if "new peer" in r.getMessage()]
    assert 1 <= len(new_peer_lines) <= 10  # rate-limited: not one line per peer


def test_a_vehicle_that_falls_silent_is_forgotten_and_asked_again_when_it_returns() -> None:
    with udpin(peer_timeout_s=0.3, heartbeat_period_s=0.05, stream_retry_s=3600.0) as (link, _inbox, wire):
        assert link.local_address is not None
        vehicle = wire.add()
        wire.send(vehicle, heartbeat(5, 1), link.local_address)
        wait_until(lambda: link.vehicles == {5: 1}, "the vehicle admitted")
        wait_until(lambda: len(stream_requests(wire.heard())) == REQUESTS_PER_ROUND, "its requests")
        wait_until(lambda: link.vehicles == {} and link.peers == [], "the vehicle and its peer forgotten")
        wire.send(vehicle, heartbeat(5, 1), link.local_address)
        wait_until(lambda: len(stream_requests(wire.heard())) == 2 * REQUESTS_PER_ROUND, "asked again")


def test_log_lines_under_a_flood_are_rate_limited(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="gcs.links")
    with udpin(max_peers=4096, max_vehicles=255, max_requests_per_s=10_000.0, peer_timeout_s=3600.0) as (
            link, _inbox, wire):
        assert link.local_address is not None
        for sysid in range(1, 201):
            wire.send(wire.add(), heartbeat(sysid, 1), link.local_address)
        wait_until(lambda: len({h.target for h in stream_requests(wire.heard())}) == 200, "200 vehicles asked")
    peers = [r for r in caplog.records if "new peer" in r.getMessage()]
    asks = [r for r in caplog.records if "asking vehicle" in r.getMessage()]
    assert 1 <= len(peers) <= 10 and 1 <= len(asks) <= 10
    assert "more in the last" in caplog.text  # and the rest summed up


def test_udp_links_ask_for_a_large_receive_buffer() -> None:
    with MavlinkLink("udpin:127.0.0.1:0", lambda p: None, ManualClock(T0), Counters()) as link:
        got = link.receive_buffer_bytes
    try:
        cap = int(Path("/proc/sys/net/core/rmem_max").read_text())
    except OSError:
        pytest.skip("no /proc/sys/net/core/rmem_max")
    assert got >= min(4 << 20, cap)


def test_a_junk_only_source_is_read_one_datagram_in_sixteen_and_costs_no_other_source_a_packet() -> None:
    counters = Counters()
    with udpin(counters) as (link, inbox, wire):
        assert link.local_address is not None
        dest = link.local_address
        sprayer, vehicle = wire.add(), wire.add()
        for n in range(200):
            wire.send(sprayer, b"\xfd\x09\x00\x00\x00\x01\x01" + bytes([n]) * 1393, dest)  # near-valid v2 headers
            if n % 10 == 0:
                wire.send(vehicle, position(1, n // 10), dest)
        wait_until(lambda: len(inbox.positions(1)) == 20, "every position of the vehicle")
        wait_until(lambda: counters["link_junk_skipped"] + counters["link_garbage"] + counters["bad_crc"]
                   + counters["link_unknown_message"] >= 32, "the junk read or skipped")
        # the sprayer turns into a vehicle: at most 15 of its datagrams are lost before it is read again
        def heard_from_sprayer() -> bool:
            wire.send(sprayer, position(2, len(sent)), dest)
            sent.append(len(sent))
            return bool(inbox.positions(2))

        sent: list[int] = []
        wait_until(heard_from_sprayer, "the sprayer's first position read")
        for n in range(len(sent), len(sent) + 20):
            wire.send(sprayer, position(2, n), dest)
        wait_until(lambda: len(inbox.positions(2)) >= 21, "the sprayer's positions after that")
    assert inbox.positions(1) == list(range(20))  # no valid packet of another source lost
    assert counters["link_junk_source"] == 1 and counters["link_junk_skipped"] > 0
    got = inbox.positions(2)
    assert got == list(range(got[0], got[0] + len(got))) and got[0] <= 15  # then every one of them


# --------------------------------------------------------------------------- the real simulator

def test_the_simulator_still_gets_its_requests_and_its_positions_arrive_under_a_forged_flood() -> None:
    """The bundled simulator (it streams nothing until asked) as its own process sends to gcs's udpin port,
    after a forged flood filled the link's table of vehicles and while the forger keeps on: the forged
    vehicles never answer, so they are given up on and make room; the real ones answer, and stay."""
    counters = Counters()
    with udpin(counters, max_vehicles=8, stream_requests_max=2, stream_retry_s=0.2, max_requests_per_s=200.0,
               peer_timeout_s=3600.0) as (link, inbox, wire):
        assert link.local_address is not None
        dest = link.local_address
        first = wire.add()
        for sysid, compid, vtype, ap in FORGED:  # the table of vehicles is full before the sim speaks
            if sysid not in (1, 2):  # (a forger that claims a real vehicle's ids: see the docs' limits)
                wire.send(first, heartbeat(sysid, compid, vtype, ap), dest)
        wait_until(lambda: counters["link_vehicles_full"] > 0, "the vehicle table full")
        with Flood(wire, dest, [(s, 1, QUAD, ARDU) for s in range(3, 40)] + FORGED_NEVER) as flood:
            proc = subprocess.Popen([sys.executable, "-m", "sitl_fixtures.sim", str(HEADON), "--udpout",
                                     f"127.0.0.1:{dest[1]}", "--duration-s", "120"], stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True, cwd=ROOT)
            try:
                assert proc.stdout is not None
                line = proc.stdout.readline()
                assert line.startswith("READY"), line
                wait_until(lambda: len(inbox.positions(1)) >= 5 and len(inbox.positions(2)) >= 5,
                           "both vehicles' positions", timeout_s=60.0)
            finally:
                proc.terminate()
                proc.communicate(timeout=10)
        heard = wire.heard()
    assert {1, 2} <= set(link.vehicles)
    assert not any(h.target is not None and (h.target[0] in (0, GCS_SYSID, MAVSDK_SYSID) or h.target[1] == 0)
                   for h in heard)
    assert all(h.target is None for h in heard if h.sock == flood.sock and h.target is not None
               and h.target[0] in (1, 2))


# --------------------------------------------------------------------------- the PX4 uplink's gate

def test_the_px4_gate_sends_nothing_to_a_broadcast_id() -> None:
    """MAVSDK (sysid 245) PINGs 0/0 every 5 s and could address component 0: neither leaves the gate;
    its HEARTBEAT (untargeted) and a command to the fleet vehicle's autopilot do."""
    from adapters.uplink_px4 import _Gate  # the gate that carries MAVSDK's traffic

    counters = Counters()
    gate = _Gate(["udpin://127.0.0.1:0"], frozenset({1}), counters, None)
    gate.open()
    mav = mavlink.MAVLink(None, srcSystem=MAVSDK_SYSID, srcComponent=MAVSDK_COMPID)
    try:
        with Wire() as wire:
            vehicle = wire.add()
            wire.send(vehicle, heartbeat(1, 1, autopilot=PX4), gate.local_addresses()[0])
            (s,) = gate.fileno_map().values()
            wait_until(lambda: bool(gate.receive(s)), "the vehicle's heartbeat at the gate")
            for msg in (mav.ping_encode(0, 1, 0, 0), mav.ping_encode(0, 1, 1, 0),
                        mav.command_long_encode(1, 0, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0),
                        mav.heartbeat_encode(6, 8, 0, 0, 0),
                        mav.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)):
                gate.send(bytes(msg.pack(mav)))
            wait_until(lambda: len(wire.heard()) >= 2, "the heartbeat and the command")
            time.sleep(0.2)  # anything else would have come by now (not asserted on time: on what arrived)
            heard = wire.heard()
    finally:
        gate.close()
    assert [(h.msg.get_type(), h.target) for h in heard] == [("HEARTBEAT", None), ("COMMAND_LONG", (1, 1))]
    assert counters["uplink_px4_broadcast_quiet_drops"] == 2 and counters["uplink_px4_broadcast_dropped"] == 1
