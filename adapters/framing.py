"""The one MAVLink framer: cuts bytes into MAVLink packets, checks them, resynchronises.

Used by the live links (:class:`MavlinkFramer`) and, for the packet inside each record,
by the tlog reader.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any

from adapters.mav import mavlink

_V1, _V2 = 0xFE, 0xFD
_MAGIC = re.compile(rb"[\xfd\xfe]")


def _frame_size(buf: bytearray, pos: int) -> int | None:
    """Length of the frame whose magic byte is at ``pos``; None until its header is in."""
    if len(buf) - pos < 3:
        return None
    if buf[pos] == _V1:
        return 6 + buf[pos + 1] + 2
    signature = 13 if buf[pos + 2] & mavlink.MAVLINK_IFLAG_SIGNED else 0
    return 10 + buf[pos + 1] + 2 + signature


class MavlinkFramer:
    """Cuts a byte stream into MAVLink packets and decodes them with pymavlink.

    pymavlink's own parser trusts the length byte of a damaged packet, so a truncated
    packet swallows the start of the next one.  Here a packet that does not check out
    (CRC, length, flags) is retried one byte further on, so every intact packet is
    found.  A frame whose message id the dialect does not know cannot have its CRC
    checked (and is how a cut-off header usually looks), so it is dropped the same
    way.  One run of bad data, from its first bad byte to the next good packet, is
    reported once, under the kind of its first fault: ``bad_crc`` (a damaged packet),
    ``link_garbage`` (bytes that are not MAVLink, or a packet cut off at the end of a
    datagram) or ``link_unknown_message``.
    """

    def __init__(self, report: Callable[[str, str], None]) -> None:
        self._mav = mavlink.MAVLink(None)
        self._report = report
        self._buf = bytearray()
        self._in_bad_run = False

    def feed(self, data: bytes, *, datagram: bool = False) -> list[Any]:
        """Decode what ``data`` completes.  A ``datagram`` holds whole packets (UDP):
        whatever it leaves incomplete is a truncated packet, not the start of one."""
        buf = self._buf
        buf += data
        msgs: list[Any] = []
        pos = 0
        while pos < len(buf):
            if buf[pos] == _V2 or buf[pos] == _V1:
                start = pos  # the usual case: a packet right after the last one
            else:
                found = _MAGIC.search(buf, pos)
                start = len(buf) if found is None else found.start()
            if start > pos:
                self._fault("link_garbage", f"{start - pos} bytes that are not MAVLink")
                pos = start
                continue
            size = _frame_size(buf, pos)
            if size is None or pos + size > len(buf):
                if not datagram:
                    break  # wait for the rest
                self._fault("link_garbage", "a truncated MAVLink packet")
                pos += 1
                continue
            msg = self._decode(buf[pos:pos + size])
            if msg is None:
                pos += 1
                continue
            self._in_bad_run = False
            msgs.append(msg)
            pos += size
        del buf[:pos]
        if datagram:
            self._in_bad_run = False
        return msgs

    def _decode(self, frame: bytearray) -> Any | None:
        if frame[0] == _V2:
            msgid = frame[7] | frame[8] << 8 | frame[9] << 16
            if frame[2] & ~mavlink.MAVLINK_IFLAG_SIGNED:
                self._fault("bad_crc", f"bad MAVLink packet: unknown incompat_flags 0x{frame[2]:02x}")
                return None
        else:
            msgid = frame[5]
        if msgid not in mavlink.mavlink_map:
            self._fault("link_unknown_message",
                        f"MAVLink message id {msgid} is not in the dialect (its CRC cannot be checked)")
            return None
        try:
            return self._mav.decode(frame)
        except Exception as exc:  # untrusted bytes: any failure to decode them is bad data
            self._fault("bad_crc", f"bad MAVLink packet: {exc}")
            return None

    def _fault(self, kind: str, problem: str) -> None:
        if not self._in_bad_run:
            self._in_bad_run = True
            self._report(kind, problem)
