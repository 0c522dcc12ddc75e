"""Waypoint missions and the MAVLink mission protocol (vehicle side), for the live simulator.

A mission is a list of :class:`MissionItem` s, index = ``seq``.  Items are kept as the wire
has them (MISSION_ITEM_INT's fields) plus, for items with a position, its exact local
position (:attr:`MissionItem.local_m`, east / north m and altitude above MSL) so that a
mission built from a scenario flies exactly the scenario's lines, not their degE7 rounding.

:class:`MissionServer` is one vehicle's side of the protocol, as ArduPilot's
``MissionItemProtocol`` does it (https://mavlink.io/en/services/mission.html):

* upload: MISSION_COUNT → MISSION_REQUEST_INT(seq) to the sender, one at a time → its
  MISSION_ITEM_INT (or MISSION_ITEM) → … → MISSION_ACK(ACCEPTED); a request is re-sent after
  1 s without the item, the upload is cancelled (MISSION_ACK OPERATION_CANCELLED) after 8 s;
  an item out of sequence is answered INVALID_SEQUENCE and the upload goes on; another
  sender's MISSION_COUNT during an upload is DENIED; the same sender's restarts it;
* ``busy_until_s``: before this sim time every MISSION_COUNT is answered NO_SPACE (a vehicle
  just booted, whose mission storage is not ready: clients retry);
* download: MISSION_REQUEST_LIST → MISSION_COUNT to the sender → MISSION_REQUEST_INT (or
  MISSION_REQUEST) → MISSION_ITEM_INT (or MISSION_ITEM); a seq out of range is answered
  MISSION_ACK INVALID_SEQUENCE; the client's closing MISSION_ACK is taken silently;
* MISSION_CLEAR_ALL (or an upload of 0 items) → MISSION_ACK(ACCEPTED), the mission cut back to
  its first ``keep_on_clear`` items (1: ArduPilot's home at seq 0; 0 for an autopilot without);
* only ``mission_type`` MISSION (0): fence and rally transfers are answered UNSUPPORTED.

What an item means (frames, commands) is the vehicle's business: ``check`` validates each
uploaded item (returning a MAV_MISSION_RESULT) and may fill in its local position; ``install``
takes the complete list.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

from adapters.mav import mavlink
from sitl_fixtures import wire

Send = Callable[[mavlink.MAVLink_message], None]

UPLOAD_RESEND_S = 1.0
UPLOAD_TIMEOUT_S = 8.0
ACCEPTED = int(mavlink.MAV_MISSION_ACCEPTED)
#: Frames whose x / y are degE7 latitude / longitude.
GLOBAL_FRAMES = frozenset({
    mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT})


@dataclass(frozen=True, slots=True)
class MissionItem:
    """One mission item: MISSION_ITEM_INT's fields, and its exact local position when it has one."""

    command: int
    frame: int = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0  # latitude degE7 in a global frame
    y: int = 0  # longitude degE7
    z: float = 0.0  # altitude, m, against the frame
    autocontinue: int = 1
    local_m: tuple[float, float, float] | None = None  # east, north, altitude MSL

    def item_int(self, seq: int, current: bool, target_system: int, target_component: int,
                 ) -> mavlink.MAVLink_mission_item_int_message:
        return mavlink.MAVLink_mission_item_int_message(
            target_system, target_component, seq, self.frame, self.command, int(current), self.autocontinue,
            self.param1, self.param2, self.param3, self.param4, self.x, self.y, self.z, 0)

    def item_float(self, seq: int, current: bool, target_system: int, target_component: int,
                   ) -> mavlink.MAVLink_mission_item_message:
        scale = 1e-7 if self.frame in GLOBAL_FRAMES else 1.0
        frame = {mavlink.MAV_FRAME_GLOBAL_INT: mavlink.MAV_FRAME_GLOBAL,
                 mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                 mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT}.get(self.frame,
                                                                                                       self.frame)
        return mavlink.MAVLink_mission_item_message(
            target_system, target_component, seq, frame, self.command, int(current), self.autocontinue,
            self.param1, self.param2, self.param3, self.param4, self.x * scale, self.y * scale, self.z, 0)


def item_from_wire(msg: mavlink.MAVLink_message) -> MissionItem:
    """A MISSION_ITEM_INT or MISSION_ITEM as an item (no local position yet)."""
    if msg.get_type() == "MISSION_ITEM_INT":
        x, y = int(msg.x), int(msg.y)
    elif msg.frame in GLOBAL_FRAMES:
        x, y = round(msg.x * 1e7), round(msg.y * 1e7)
    else:
        x, y = round(msg.x), round(msg.y)
    return MissionItem(int(msg.command), int(msg.frame), float(msg.param1), float(msg.param2), float(msg.param3),
                       float(msg.param4), x, y, float(msg.z), int(msg.autocontinue))


class MissionServer:
    """One vehicle's side of the mission protocol (see the module docstring)."""

    def __init__(self, items: Callable[[], Sequence[MissionItem]], check: Callable[[MissionItem], MissionItem | int],
                 install: Callable[[list[MissionItem], float], None], current: Callable[[], int],
                 busy_until_s: float = 0.0, keep_on_clear: int = 1) -> None:
        self._items, self._check, self._install, self._current = items, check, install, current
        self.busy_until_s = busy_until_s
        self.keep_on_clear = keep_on_clear  # items a clear (or an empty upload) leaves: ArduPilot keeps home
        self.receiving = False
        self._count = 0
        self._next = 0
        self._buffer: list[MissionItem] = []
        self._dest = (0, 0)
        self._reply: Send | None = None
        self._last_rx_s = 0.0
        self._last_req_s = 0.0

    def handle(self, msg: mavlink.MAVLink_message, t_s: float, reply: Send) -> bool | None:
        """Act on a mission-protocol message addressed to this vehicle; returns whether it was taken
        (None: not a mission-protocol message)."""
        kind = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind in ("MISSION_COUNT", "MISSION_REQUEST_LIST", "MISSION_CLEAR_ALL") and msg.mission_type != 0:
            reply(wire.mission_ack(*src, mavlink.MAV_MISSION_UNSUPPORTED, msg.mission_type))
            return False
        if kind == "MISSION_COUNT":
            return self._on_count(msg, t_s, src, reply)
        if kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            return self._on_item(msg, t_s, src, reply)
        if kind == "MISSION_REQUEST_LIST":
            if self.receiving:
                reply(wire.mission_ack(*src, mavlink.MAV_MISSION_DENIED))
                return False
            reply(mavlink.MAVLink_mission_count_message(src[0], src[1], len(self._items()), 0))
            return True
        if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            return self._on_request(msg, src, reply, kind == "MISSION_REQUEST_INT")
        if kind == "MISSION_CLEAR_ALL":
            if self.receiving:
                reply(wire.mission_ack(*src, mavlink.MAV_MISSION_ERROR))
                return False
            self._install(list(self._items()[:self.keep_on_clear]), t_s)
            reply(wire.mission_ack(*src, ACCEPTED))
            return True
        if kind == "MISSION_ACK":
            return True  # the client closing a download
        return None

    def _on_count(self, msg: mavlink.MAVLink_message, t_s: float, src: tuple[int, int], reply: Send) -> bool:
        if t_s < self.busy_until_s:
            reply(wire.mission_ack(*src, mavlink.MAV_MISSION_NO_SPACE))
            return False
        if self.receiving and src != self._dest:
            reply(wire.mission_ack(*src, mavlink.MAV_MISSION_DENIED))
            return False
        if msg.count == 0:
            self.receiving = False
            self._install(list(self._items()[:self.keep_on_clear]), t_s)
            reply(wire.mission_ack(*src, ACCEPTED))
            return True
        self.receiving, self._count, self._next, self._buffer = True, int(msg.count), 0, []
        self._dest, self._reply, self._last_rx_s = src, reply, t_s
        self._request(t_s)
        return True

    def _request(self, t_s: float) -> None:
        assert self._reply is not None
        self._reply(mavlink.MAVLink_mission_request_int_message(self._dest[0], self._dest[1], self._next, 0))
        self._last_req_s = t_s

    def _on_item(self, msg: mavlink.MAVLink_message, t_s: float, src: tuple[int, int], reply: Send) -> bool:
        if not self.receiving:
            return False
        if src != self._dest:
            reply(wire.mission_ack(*src, mavlink.MAV_MISSION_DENIED))
            return False
        if msg.seq != self._next:
            reply(wire.mission_ack(*src, mavlink.MAV_MISSION_INVALID_SEQUENCE))
            return False
        checked = self._check(item_from_wire(msg))
        if isinstance(checked, int):
            reply(wire.mission_ack(*src, checked))
            self.receiving = False
            return False
        self._buffer.append(checked)
        self._next += 1
        self._last_rx_s = t_s
        self._reply = reply
        if self._next < self._count:
            self._request(t_s)
            return True
        self.receiving = False
        self._install(self._buffer, t_s)
        reply(wire.mission_ack(*src, ACCEPTED))
        return True

    def _on_request(self, msg: mavlink.MAVLink_message, src: tuple[int, int], reply: Send, as_int: bool) -> bool:
        if self.receiving:
            reply(wire.mission_ack(*src, mavlink.MAV_MISSION_DENIED))
            return False
        items = self._items()
        if not 0 <= msg.seq < len(items):
            reply(wire.mission_ack(*src, mavlink.MAV_MISSION_INVALID_SEQUENCE))
            return False
        item, current = items[msg.seq], msg.seq == self._current()
        reply(item.item_int(msg.seq, current, *src) if as_int else item.item_float(msg.seq, current, *src))
        return True

    def tick(self, t_s: float) -> None:
        """Re-send an unanswered request; cancel an upload that stalled."""
        if not self.receiving or self._reply is None:
            return
        if t_s - self._last_rx_s > UPLOAD_TIMEOUT_S:
            self.receiving = False
            self._reply(wire.mission_ack(*self._dest, mavlink.MAV_MISSION_OPERATION_CANCELLED))
        elif t_s - self._last_req_s > UPLOAD_RESEND_S:
            self._request(t_s)


def with_local(item: MissionItem, local_m: tuple[float, float, float]) -> MissionItem:
    return replace(item, local_m=local_m)
