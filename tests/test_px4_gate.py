"""The PX4 uplink's gate: MAVSDK's raw connection is fleet-only in both directions (real UDP sockets)."""

from __future__ import annotations

import select
import socket
from typing import Any

import pytest

from adapters.mav import mavlink
from adapters.uplink_px4 import _Gate, parse_mavsdk_url, split_frames
from gcs.counters import Counters
from gcs.errors import LinkError


def _pack(msg: Any, sysid: int, compid: int = 1) -> bytes:
    return bytes(msg.pack(mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)))


def _heartbeat(sysid: int) -> bytes:
    return _pack(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 1, 0, 4, 3),
                 sysid)


def _command(target: int) -> bytes:
    return _pack(mavlink.MAVLink_command_long_message(target, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 129, 6, 0, 0, 0, 0, 0),
                 245, 190)


def _vehicle_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.3)
    return s


def _received(s: socket.socket) -> list[str]:
    """Every message type that reached ``s`` (until it has been quiet for 0.3 s)."""
    parser = mavlink.MAVLink(None)
    names: list[str] = []
    while True:
        try:
            data = s.recv(65536)
        except TimeoutError:
            return names
        names += [m.get_type() for m in parser.parse_buffer(data) or []]


def _receive_all(gate: _Gate, s: Any, datagrams: int) -> list[tuple[int, int, int, bytes]]:
    """The fleet frames of the next ``datagrams`` datagrams, through the gate's own receive path."""
    frames: list[tuple[int, int, int, bytes]] = []
    for _ in range(datagrams):
        ready, _, _ = select.select([s.sock], [], [], 2.0)
        assert ready, "no datagram came"
        frames += gate.receive(s)
    return frames


def test_urls() -> None:
    assert parse_mavsdk_url("udpin://0.0.0.0:14540").port == 14540
    assert parse_mavsdk_url("udpout://127.0.0.1:14541").scheme == "udpout"
    legacy = parse_mavsdk_url("udp://:14540")
    assert (legacy.scheme, legacy.host, legacy.port) == ("udpin", "0.0.0.0", 14540)
    for bad in ("tcp://127.0.0.1:5760", "udpin:0.0.0.0:14540", "udpin://0.0.0.0", "serial:///dev/ttyACM0"):
        with pytest.raises(LinkError, match="MAVSDK connection"):
            parse_mavsdk_url(bad)


def test_split_frames_skips_garbage_and_keeps_ids() -> None:
    data = b"\x01\x02" + _heartbeat(7) + b"\xfd" + _heartbeat(9)[:-3]
    frames, junk = split_frames(data)
    assert [(f[0], f[1], f[2]) for f in frames] == [(7, 1, 0)]
    assert junk > 2


def test_gate_routes_fleet_only() -> None:
    """Frames from a non-fleet system never reach MAVSDK; nothing addressed to it, and no broadcast
    command, ever leaves; messages to a fleet vehicle reach only that vehicle's peer."""
    counters = Counters()
    sent: list[int | None] = []
    gate = _Gate(["udpin://127.0.0.1:0"], frozenset({1, 2}), counters, lambda target, _data: sent.append(target))
    gate.open()
    v1, v2, foreign = _vehicle_socket(), _vehicle_socket(), _vehicle_socket()
    try:
        (s,) = gate.fileno_map().values()
        addr = gate.local_addresses()[0]
        for sock, sysid in ((v1, 1), (v2, 2), (foreign, 3)):
            sock.sendto(_heartbeat(sysid), addr)
        kept = [f[0] for f in _receive_all(gate, s, 3)]
        assert sorted(kept) == [1, 2]

        gate.send(_command(1))
        gate.send(_command(3))  # not in the fleet: refused
        gate.send(_command(0))  # a broadcast command: refused
        gate.send(_pack(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3), 245, 190))  # to every fleet peer

        assert _received(v1) == ["COMMAND_LONG", "HEARTBEAT"]
        assert _received(v2) == ["HEARTBEAT"]
        assert _received(foreign) == []
        assert counters["uplink_refused_sysid"] == 1
        assert counters["uplink_px4_broadcast_dropped"] == 1
        assert sent == [1, None]

        gate.silence(1, True)  # LET_GO: nothing more addressed to it
        gate.send(_command(1))
        assert _received(v1) == []
        assert counters["uplink_px4_silenced_drops"] == 1
    finally:
        gate.close()
        for sock in (v1, v2, foreign):
            sock.close()


def test_gate_receive_drops_foreign_frames() -> None:
    counters = Counters()
    gate = _Gate(["udpin://127.0.0.1:0"], frozenset({1}), counters, None)
    gate.open()
    v = _vehicle_socket()
    try:
        (s,) = gate.fileno_map().values()
        v.sendto(_heartbeat(3) + _heartbeat(1), gate.local_addresses()[0])
        frames = _receive_all(gate, s, 1)
        assert [f[0] for f in frames] == [1]
        assert counters["uplink_px4_foreign_frames"] == 1
    finally:
        gate.close()
        v.close()
