"""Live MAVLink links over real loopback sockets (and a pty), real pymavlink on the other side."""

from __future__ import annotations

import contextlib
import logging
import os
import select
import socket
import threading
import time
import tty
from collections.abc import Callable, Iterator
from itertools import pairwise
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from adapters.framing import MavlinkFramer
from adapters.links import LinkAddress, LinkPacket, LinkSet, MavlinkLink, parse_link_url
from adapters.mav import mavlink, mavutil
from gcs.clock import ManualClock
from gcs.counters import Counters
from gcs.errors import LinkError
from tests import simproc

T0 = 1_700_000_000.0  # the injected clock: every timestamp must come from it
WAIT_S = 10.0  # generous: how long to wait for something that must happen
CMD = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
GPI, ADSB = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink.MAVLINK_MSG_ID_ADSB_VEHICLE
TARGET = mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT


# --------------------------------------------------------------------------- packets

def vehicle(sysid: int = 1) -> Any:
    return mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)


def heartbeat(mav: Any) -> bytes:
    return bytes(mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                      0, 0, mavlink.MAV_STATE_ACTIVE).pack(mav))


def position(mav: Any, n: int, **kw: Any) -> bytes:
    """GLOBAL_POSITION_INT numbered by its time_boot_ms."""
    msg = mav.global_position_int_encode(n, 473977000 + n, 85456000, 500000, 20000, 100, -200, 0, 9000)
    return bytes(msg.pack(mav, **kw))


def is_position(n: int) -> Callable[[LinkPacket], bool]:
    return lambda p: p.msg.get_type() == "GLOBAL_POSITION_INT" and p.msg.time_boot_ms == n


def wait_until(cond: Callable[[], bool], what: str, timeout_s: float = WAIT_S) -> None:
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


class Inbox(simproc.Inbox):
    """A link's sink: keeps every packet delivered."""

    def wait_for(self, pred: Callable[[LinkPacket], bool], what: str) -> LinkPacket:
        found: list[LinkPacket] = []

        def seen() -> bool:
            with self._lock:
                found[:] = [p for p in self.packets if pred(p)]
            return bool(found)

        wait_until(seen, what)
        return found[0]


# --------------------------------------------------------------------------- the other side

class Peer:
    """The vehicle's end of a link: real pymavlink packing and parsing."""

    def __init__(self, fileno: int, read: Callable[[], bytes], write: Callable[[bytes], Any]) -> None:
        self._fileno, self._read, self.send = fileno, read, write
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self.received: list[Any] = []

    def collect(self, done: Callable[[list[Any]], bool], what: str, timeout_s: float = WAIT_S) -> list[Any]:
        """Read until ``done(all messages so far)``."""
        end = time.monotonic() + timeout_s
        while not done(self.received):
            if time.monotonic() > end:
                raise AssertionError(f"peer timed out waiting for {what}; got "
                                     f"{[m.get_type() for m in self.received]}")
            if select.select([self._fileno], [], [], 0.05)[0]:
                msgs = self._parser.parse_buffer(self._read()) or []
                self.received += [m for m in msgs if m.get_type() != "BAD_DATA"]
        return self.received


def mavutil_peer(conn: Any) -> Peer:
    return Peer(conn.port.fileno(), lambda: bytes(conn.recv() or b""), conn.write)


def socket_peer(sock: socket.socket) -> Peer:
    return Peer(sock.fileno(), lambda: sock.recv(65536), sock.sendall)


def stream_requests(msgs: list[Any], msgid: int | None = None) -> list[Any]:
    return [m for m in msgs if m.get_type() == "COMMAND_LONG" and m.command == CMD
            and (msgid is None or m.param1 == msgid)]


def gcs_heartbeats(msgs: list[Any]) -> list[Any]:
    return [m for m in msgs if m.get_type() == "HEARTBEAT" and m.type == mavlink.MAV_TYPE_GCS]


def asked_for_streams(msgs: list[Any]) -> bool:
    return bool(all(stream_requests(msgs, msgid) for msgid in (GPI, ADSB, TARGET)) and gcs_heartbeats(msgs))


@contextlib.contextmanager
def linked(kind: str, counters: Counters | None = None, **kw: Any) -> Iterator[tuple[MavlinkLink, Inbox, Peer]]:
    """A started link of ``kind`` and the vehicle's end of it."""
    inbox = Inbox()
    counters = counters or Counters()

    def make(url: str) -> MavlinkLink:
        return stack.enter_context(MavlinkLink(url, inbox.put, ManualClock(T0), counters, **kw))

    with contextlib.ExitStack() as stack:
        if kind == "udpin":
            link = make("udpin:127.0.0.1:0")
            assert link.local_address is not None
            conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{link.local_address[1]}",
                                              source_system=1, source_component=1)
            stack.callback(conn.close)
            peer = mavutil_peer(conn)
        elif kind == "udpout":
            conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=1, source_component=1)
            stack.callback(conn.close)
            link = make(f"udpout:localhost:{conn.port.getsockname()[1]}")  # IPv4, as the vehicle
            peer = mavutil_peer(conn)
            peer.collect(lambda ms: bool(gcs_heartbeats(ms)), "the first GCS heartbeat")  # now the vehicle knows where we are
        elif kind == "tcp":
            server = stack.enter_context(socket.create_server(("127.0.0.1", 0)))
            server.settimeout(WAIT_S)
            link = make(f"tcp:127.0.0.1:{server.getsockname()[1]}")
            sock = stack.enter_context(server.accept()[0])
            peer = socket_peer(sock)
        elif kind == "tcpin":
            link = make("tcpin:127.0.0.1:0")
            assert link.local_address is not None
            sock = stack.enter_context(socket.create_connection(link.local_address[:2], timeout=WAIT_S))
            peer = socket_peer(sock)
        elif kind == "serial":
            pytest.importorskip("serial", reason="serial links need pyserial")
            master, slave = os.openpty()
            tty.setraw(slave)
            stack.callback(os.close, master)
            stack.callback(os.close, slave)
            link = make(f"serial:{os.ttyname(slave)}:57600")
            peer = Peer(master, lambda: os.read(master, 65536), lambda data: os.write(master, data))
        else:
            raise ValueError(kind)
        yield link, inbox, peer


# --------------------------------------------------------------------------- URLs

@pytest.mark.parametrize(("url", "expected"), [
    ("udpin:0.0.0.0:14550", LinkAddress("udpin", "0.0.0.0", 14550)),
    ("udp:127.0.0.1:14550", LinkAddress("udpin", "127.0.0.1", 14550)),
    ("udpout:localhost:14551", LinkAddress("udpout", "localhost", 14551)),
    ("tcp:127.0.0.1:5760", LinkAddress("tcp", "127.0.0.1", 5760)),
    ("tcpin:[::1]:5760", LinkAddress("tcpin", "::1", 5760)),
    ("serial:/dev/ttyUSB0:115200", LinkAddress("serial", "/dev/ttyUSB0", 115200)),
    ("serial:/dev/ttyACM0", LinkAddress("serial", "/dev/ttyACM0", 57600)),
    ("/dev/ttyUSB0", LinkAddress("serial", "/dev/ttyUSB0", 57600)),
    ("/dev/ttyUSB0,921600", LinkAddress("serial", "/dev/ttyUSB0", 921600)),
])
def test_link_urls(url: str, expected: LinkAddress) -> None:
    assert parse_link_url(url) == expected


@pytest.mark.parametrize("url", [
    "14550", "127.0.0.1:14550", "udpin:14550", "tcp:127.0.0.1:port", "udpout:host:99999",
    "mcast:239.0.0.1:14550", "flight.tlog", "/tmp/flight.tlog", "ws:localhost:80", "serial:/x/bin/sh",
])
def test_not_a_link(url: str) -> None:
    with pytest.raises(LinkError) as err:
        MavlinkLink(url, lambda p: None, ManualClock(T0), Counters())
    assert url in str(err.value)


def test_an_executable_path_is_refused_not_run(script_under_bin: tuple[Path, Path]) -> None:
    script, marker = script_under_bin
    for url in (str(script), f"serial:{script}"):
        with pytest.raises(LinkError, match=str(script)):
            MavlinkLink(url, lambda p: None, ManualClock(T0), Counters()).start()
    assert not marker.exists()


def test_a_missing_serial_device_is_an_error() -> None:
    pytest.importorskip("serial", reason="serial links need pyserial")
    url = "serial:/dev/gcs-no-such-port:57600"
    with pytest.raises(LinkError, match=url):
        MavlinkLink(url, lambda p: None, ManualClock(T0), Counters()).start()


@pytest.mark.parametrize("scheme", ["udpin", "tcpin"])
def test_a_port_in_use_is_an_error(scheme: str) -> None:
    with MavlinkLink(f"{scheme}:127.0.0.1:0", lambda p: None, ManualClock(T0), Counters()) as first:
        assert first.local_address is not None
        url = f"{scheme}:127.0.0.1:{first.local_address[1]}"
        with pytest.raises(LinkError, match=url):
            MavlinkLink(url, lambda p: None, ManualClock(T0), Counters()).start()


# --------------------------------------------------------------------------- one link

@pytest.mark.parametrize("kind", ["udpin", "udpout", "tcp", "tcpin", "serial"])
def test_link_delivers_and_asks_for_streams(kind: str) -> None:
    veh = vehicle(sysid=7)
    with linked(kind, stream_interval_s=0.25, target_interval_s=2.0) as (link, inbox, peer):
        peer.send(heartbeat(veh) + position(veh, 1))
        hb = inbox.wait_for(lambda p: p.msg.get_type() == "HEARTBEAT", "the vehicle's heartbeat")
        pos = inbox.wait_for(is_position(1), "the vehicle's position")
        for pkt in (hb, pos):
            assert (pkt.time_s, pkt.link) == (T0, link.name)
            assert pkt.packet == bytes(pkt.msg.get_msgbuf())
            assert pkt.msg.get_srcSystem() == 7
        assert link.vehicles == {7: 1}
        assert link.connected

        msgs = peer.collect(asked_for_streams, "stream requests and a GCS heartbeat")
        for msgid, interval_us in ((GPI, 250_000.0), (ADSB, 250_000.0), (TARGET, 2_000_000.0)):
            req = stream_requests(msgs, msgid)[0]
            assert (req.target_system, req.target_component) == (7, 1)
            assert req.param2 == interval_us
            assert (req.get_srcSystem(), req.get_srcComponent()) == (255, 190)
        hb_out = gcs_heartbeats(msgs)[0]
        assert hb_out.autopilot == mavlink.MAV_AUTOPILOT_INVALID
        assert (hb_out.get_srcSystem(), hb_out.get_srcComponent()) == (255, 190)


def test_stream_requests_are_repeated_while_no_position_comes_but_bounded(
        caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="gcs.links")
    veh = vehicle(sysid=3)
    with linked("udpin", heartbeat_period_s=0.02, stream_retry_s=0.05, stream_requests_max=3,
                source_system=250, source_component=191) as (_link, _inbox, peer):
        peer.send(heartbeat(veh))  # and never a position
        wait_until(lambda: "sent no GLOBAL_POSITION_INT after 3 requests" in caplog.text, "giving up")
        peer.send(heartbeat(veh))  # a heartbeat later must not start it over
        msgs = peer.collect(lambda ms: len(gcs_heartbeats(ms)) >= 20, "more heartbeats")
        assert len(stream_requests(msgs, GPI)) == 3
        assert len(stream_requests(msgs, ADSB)) == 3
        assert len(stream_requests(msgs, TARGET)) == 3
        assert {m.param2 for m in stream_requests(msgs, TARGET)} == {1_000_000.0}  # goals: 1 Hz by default
        assert {(m.get_srcSystem(), m.get_srcComponent()) for m in msgs} == {(250, 191)}

        peer.send(position(veh, 1))  # it answers at last, then falls silent: ask again
        msgs = peer.collect(lambda ms: len(stream_requests(ms, GPI)) >= 4, "a new request")
        assert stream_requests(msgs, GPI)[-1].target_system == 3


def test_send_is_recorded_through_on_sent() -> None:
    sent: list[tuple[float, bytes]] = []
    record_lock = threading.Lock()

    def on_sent(t_s: float, packet: bytes) -> None:
        with record_lock:
            sent.append((t_s, packet))

    with linked("udpin", on_sent=on_sent) as (link, _inbox, peer):
        text = link.mav.statustext_encode(mavlink.MAV_SEVERITY_INFO, b"before a peer")
        with pytest.raises(LinkError, match="not connected"):
            link.send(text)  # a udpin link has nobody to send to until it hears someone
        veh = vehicle()
        peer.send(heartbeat(veh))
        wait_until(lambda: link.connected, "the link to hear its peer")

        def blast(worker: int) -> None:
            for i in range(50):
                link.send(link.mav.statustext_encode(mavlink.MAV_SEVERITY_INFO, f"w{worker} {i}".encode()))

        threads = [threading.Thread(target=blast, args=(w,)) for w in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        msgs = peer.collect(lambda ms: sum(m.get_type() == "STATUSTEXT" for m in ms) >= 200
                            and asked_for_streams(ms), "200 texts, stream requests, a heartbeat")

    assert {t for t, _ in sent} == {T0}
    decoded = [mavlink.MAVLink(None).decode(bytearray(p)) for _, p in sent]
    texts = [m.text for m in decoded if m.get_type() == "STATUSTEXT"]
    assert sorted(texts) == sorted(f"w{w} {i}" for w in range(4) for i in range(50))
    assert {"HEARTBEAT", "COMMAND_LONG"} <= {m.get_type() for m in decoded}  # heartbeats, requests too
    seqs = [m.get_seq() for m in decoded]
    assert all((b - a) % 256 == 1 for a, b in pairwise(seqs))  # one sequence, in order
    # the peer received exactly the bytes recorded
    recorded = {p for _, p in sent}
    assert all(bytes(m.get_msgbuf()) in recorded for m in msgs if m.get_type() == "STATUSTEXT")


# --------------------------------------------------------------------------- TCP reconnect

def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_tcp_link_started_before_its_server_retries_then_reconnects(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="gcs.links")
    port = free_port()
    inbox = Inbox()
    veh = vehicle(sysid=2)

    def failed_attempts() -> list[logging.LogRecord]:
        return [r for r in caplog.records if "connection attempt" in r.getMessage()]

    with MavlinkLink(f"tcp:127.0.0.1:{port}", inbox.put, ManualClock(T0), Counters(), name="vehicle2",
                     reconnect_initial_s=0.02, reconnect_max_s=0.08,
                     stream_retry_s=3600.0) as link:  # requests come from (re)connecting alone
        wait_until(lambda: len(failed_attempts()) >= 5, "five refused attempts")
        assert not link.connected
        with pytest.raises(LinkError, match="not connected"):
            link.send(link.mav.heartbeat_encode(6, 8, 0, 0, 0))
        delays = [r.args[3] for r in failed_attempts()[:5]]  # type: ignore[index]
        assert delays == [0.02, 0.04, 0.08, 0.08, 0.08]  # doubling, capped

        with socket.create_server(("127.0.0.1", port)) as server:
            server.settimeout(WAIT_S)
            for session in (1, 2):
                sock, _ = server.accept()
                with sock:
                    peer = socket_peer(sock)
                    peer.send(heartbeat(veh) + position(veh, session))
                    inbox.wait_for(is_position(session), f"a position in session {session}")
                    msgs = peer.collect(asked_for_streams, f"stream requests in session {session}")
                    assert stream_requests(msgs, GPI)[0].target_system == 2
                    assert link.connected
                # the server drops the connection: the link must notice and come back

    drops = [r for r in caplog.records if "reconnecting" in r.getMessage()]
    assert drops and all(r.getMessage().startswith("link vehicle2:") for r in drops)


# --------------------------------------------------------------------------- several links

def test_one_blocked_link_does_not_delay_the_others() -> None:
    counters = Counters()
    with contextlib.ExitStack() as stack:
        # a listener whose backlog is full: a connect to it hangs (SYNs dropped)
        jammed = stack.enter_context(socket.create_server(("127.0.0.1", 0), backlog=0))
        filler = stack.enter_context(socket.create_connection(jammed.getsockname()))
        assert filler
        active = stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_DGRAM))
        active.bind(("127.0.0.1", 0))
        urls = [f"tcp:127.0.0.1:{jammed.getsockname()[1]}",  # blocked in connect
                f"tcp:127.0.0.1:{free_port()}",  # refused, retrying
                "udpin:127.0.0.1:0",  # silent
                f"udpout:127.0.0.1:{active.getsockname()[1]}"]  # the live one
        links = stack.enter_context(LinkSet(urls, ManualClock(T0), counters, connect_timeout_s=60.0,
                                            reconnect_initial_s=0.05))
        live = links.links[3]
        # the vehicle answers the GCS heartbeat that tells it where the link is
        active.settimeout(WAIT_S)
        _, link_addr = active.recvfrom(1024)
        veh = vehicle(sysid=9)
        active.sendto(heartbeat(veh), link_addr)
        for n in range(50):
            active.sendto(position(veh, n), link_addr)
        got: list[int] = []
        end = time.monotonic() + WAIT_S
        while len(got) < 50 and time.monotonic() < end:
            pkt = links.get(0.1)
            if pkt is not None and pkt.msg.get_type() == "GLOBAL_POSITION_INT":
                assert pkt.link == live.name
                got.append(pkt.msg.time_boot_ms)
        assert got == list(range(50))
        assert not links.links[0].connected and not links.links[1].connected
        assert links.link_for(9) is live
    assert counters.total() == 0


def test_link_for_follows_the_link_a_vehicle_was_last_heard_on() -> None:
    with LinkSet(["udpin:127.0.0.1:0", "udp:127.0.0.1:0"], ManualClock(T0), Counters()) as links:
        a, b = links.links
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        with sock:
            v1, v2 = vehicle(1), vehicle(2)
            for link, data in ((a, heartbeat(v1)), (b, heartbeat(v2))):
                assert link.local_address is not None
                sock.sendto(data, link.local_address)
            wait_until(lambda: links.link_for(1) is a and links.link_for(2) is b, "both heartbeats")
            assert a.vehicles == {1: 1} and b.vehicles == {2: 1} and links.link_for(3) is None
            assert b.local_address is not None
            # a position alone does not make b a link that will address vehicle 1: only a heartbeat does
            sock.sendto(position(v1, 5), b.local_address)
            got: list[LinkPacket] = []
            links.add_listener(got.append)
            sock.sendto(position(v1, 6), b.local_address)
            wait_until(lambda: any(p.link == b.name and p.msg.get_type() == "GLOBAL_POSITION_INT" for p in got),
                       "vehicle 1's position on the second link")
            assert links.link_for(1) is a
            sock.sendto(heartbeat(v1), b.local_address)
            wait_until(lambda: links.link_for(1) is b, "vehicle 1 heard on the second link")
            sock.sendto(position(v1, 7), a.local_address)
            wait_until(lambda: links.link_for(1) is a, "vehicle 1 heard on the first link again")


def test_the_same_link_twice_is_an_error() -> None:
    with pytest.raises(LinkError, match="twice"):
        LinkSet(["udpin:127.0.0.1:14550", "udpin:127.0.0.1:14550"], ManualClock(T0), Counters())


# --------------------------------------------------------------------------- bad data

def corrupt_crc(packet: bytes) -> bytes:
    return packet[:-1] + bytes([packet[-1] ^ 0x5A])


def unknown_id(packet: bytes) -> bytes:
    """The same frame with a message id no dialect has."""
    return packet[:7] + b"\xaa\xbb\x7f" + packet[10:]


def bad_traffic() -> tuple[list[bytes], list[int]]:
    """Datagrams mixing good and bad packets, and the positions that must come through."""
    v = vehicle()
    p = [position(v, n) for n in range(10)]
    datagrams = [
        p[0],
        b"\x00 not mavlink at all \x01",
        p[1] + b"junk" + p[2],
        corrupt_crc(p[3]),
        p[4][:15],  # truncated at the end of its datagram
        p[5][:20] + p[6],  # truncated, the next packet right behind it
        unknown_id(p[7]),
        position(v, 8, force_mavlink1=True),  # MAVLink 1 is still MAVLink
        p[9],
    ]
    return datagrams, [0, 1, 2, 6, 8, 9]


def test_garbage_and_bad_crcs_on_a_live_link_are_counted_and_cost_no_valid_packet() -> None:
    counters = Counters()
    datagrams, expected = bad_traffic()
    with linked("udpin", counters=counters) as (link, inbox, _peer):
        assert link.local_address is not None
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            for data in datagrams:
                raw.sendto(data, link.local_address)
        inbox.wait_for(is_position(expected[-1]), "the last valid packet")
        got = [p.msg.time_boot_ms for p in inbox.packets if p.msg.get_type() == "GLOBAL_POSITION_INT"]
    assert got == expected
    assert counters.as_dict() == {"bad_crc": 2, "link_garbage": 3, "link_unknown_message": 1}


@settings(max_examples=60, deadline=None)
@given(cuts=st.lists(st.integers(min_value=0, max_value=400), max_size=40))
def test_framing_a_stream_does_not_depend_on_how_it_is_chunked(cuts: list[int]) -> None:
    datagrams, expected = bad_traffic()
    # a false start in bad data waits for as many bytes as its length byte says; the
    # traffic that follows on a live stream supplies them
    v = vehicle()
    stream = b"".join(datagrams) + b"".join(position(v, n) for n in range(10, 20))

    def run(chunks: list[bytes]) -> tuple[list[int], dict[str, int]]:
        counters = Counters()
        framer = MavlinkFramer(counters.problem)
        msgs = [m for c in chunks for m in framer.feed(c)]
        return [m.time_boot_ms for m in msgs], counters.as_dict()

    bounds = sorted({0, len(stream), *(c for c in cuts if c < len(stream))})
    chunked = run([stream[a:b] for a, b in pairwise(bounds)])
    whole = run([stream])
    assert chunked == whole
    # on a stream a truncated packet swallows nothing either: every intact packet but the
    # one whose CRC was corrupted and the one whose id was changed comes through
    assert whole[0] == [*expected, *range(10, 20)]
    assert whole[1] == {"bad_crc": 1, "link_garbage": 2, "link_unknown_message": 1}


def test_a_packet_split_over_datagrams_is_a_truncated_packet() -> None:
    counters = Counters()
    framer = MavlinkFramer(counters.problem)
    p = position(vehicle(), 1)
    assert framer.feed(p[:10], datagram=True) == []
    assert framer.feed(p[10:], datagram=True) == []
    assert [m.time_boot_ms for m in framer.feed(p, datagram=True)] == [1]
    assert counters.as_dict() == {"link_garbage": 2}


# --------------------------------------------------------------------------- failures

def test_a_failing_sink_does_not_end_the_link(caplog: pytest.LogCaptureFixture) -> None:
    inbox = Inbox()

    def sink(packet: LinkPacket) -> None:
        if packet.msg.get_type() == "HEARTBEAT":
            raise RuntimeError("a bug downstream")
        inbox.put(packet)

    with (MavlinkLink("udpin:127.0.0.1:0", sink, ManualClock(T0), Counters()) as link,
          socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw):
        assert link.local_address is not None
        veh = vehicle()
        raw.sendto(heartbeat(veh), link.local_address)
        raw.sendto(position(veh, 1), link.local_address)
        inbox.wait_for(is_position(1), "the position after the failed heartbeat")
    assert "the packet sink failed" in caplog.text


def test_a_serial_device_that_goes_away_is_reopened_with_backoff(caplog: pytest.LogCaptureFixture) -> None:
    pytest.importorskip("serial", reason="serial links need pyserial")
    caplog.set_level(logging.INFO, logger="gcs.links")
    inbox = Inbox()
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        with MavlinkLink(f"{os.ttyname(slave)}:115200", inbox.put, ManualClock(T0), Counters(),
                         reconnect_initial_s=0.02) as link:
            os.write(master, heartbeat(vehicle()))
            inbox.wait_for(lambda p: p.msg.get_type() == "HEARTBEAT", "a heartbeat over the pty")
            os.close(master)  # the device is unplugged
            master = -1
            wait_until(lambda: "connection attempt 2 failed" in caplog.text, "reopen attempts")
            assert not link.connected
    finally:
        for fd in (master, slave):
            if fd >= 0:
                os.close(fd)


def test_the_framer_keeps_the_packet_that_pymavlinks_parser_loses_after_a_truncated_one() -> None:
    v = vehicle()
    stream = position(v, 0) + position(v, 1)[:15] + position(v, 2) + position(v, 3)
    stock = mavlink.MAVLink(None)
    stock.robust_parsing = True
    stock_got = [m.time_boot_ms for m in stock.parse_buffer(stream) or [] if m.get_type() != "BAD_DATA"]
    assert stock_got == [0, 3]  # pymavlink trusts the cut-off packet's length and swallows packet 2
    counters = Counters()
    assert [m.time_boot_ms for m in MavlinkFramer(counters.problem).feed(stream)] == [0, 2, 3]
    assert counters.as_dict() == {"bad_crc": 1}
