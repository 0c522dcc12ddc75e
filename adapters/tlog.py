"""Telemetry logs (.tlog): each MAVLink packet preceded by an 8-byte big-endian
microsecond UNIX timestamp, as MAVProxy, QGroundControl and pymavlink write them.

:class:`TlogReader` streams them back, robustly (:class:`adapters.recording.TlogWriter` writes them).

The reader opens the file itself: ``mavutil.mavlink_connection`` is never used for
files, because it takes a missing path for a serial port and *executes* a path that
contains ``/bin/``.  Nor does it feed a bare ``MAVLink`` parser, which raises on a bad
CRC and loses what it had already decoded in that call: it frames each record from its
header and decodes one packet at a time, so that one bad byte costs one record at most.

A record is an 8-byte big-endian µs timestamp and one packet::

    v2: 0xFD len incompat compat seq sys comp msgid(3, LE) payload crc(2) [signature(13) if incompat & 1]
    v1: 0xFE len seq sys comp msgid payload crc(2)

Bad input is counted through :meth:`Counters.problem` and never costs a valid record:

- ``tlog_garbage``: bytes between records, one count per run (with its size).  The
  reader resynchronises on the next position where a plausible timestamp (within a day
  of the last good one; 2000..2100 for the first) is followed by a packet with a good
  CRC, or by a packet with a good CRC chained to another one;
- ``bad_crc`` / ``bad_packet``: a framed packet that does not check out (skipped);
- ``tlog_truncated``: a cut-off last record;
- ``tlog_time_backwards``: a timestamp earlier than the previous one (the record is
  kept; the consumer's clock must not follow it back);
- ``tlog_read_error``: the file could not be read further (taken as its end).
"""

from __future__ import annotations

import operator
import os
import re
import stat
import struct
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO

from adapters.mav import mavlink
from gcs.counters import Counters
from gcs.errors import LogFileError

_TS = struct.Struct(">Q")


_V1 = mavlink.PROTOCOL_MARKER_V1  # 0xFE
_V2 = mavlink.PROTOCOL_MARKER_V2  # 0xFD
_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED
_SIG_LEN = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN
_MAX_RECORD = 8 + 10 + 255 + 2 + _SIG_LEN  # timestamp + the longest (signed v2) packet
_LOOKAHEAD = 2 * _MAX_RECORD  # a record and its successor, for resynchronisation
_MIN_US = 946_684_800_000_000  # 2000-01-01T00:00Z
_MAX_US = 4_102_444_800_000_000  # 2100-01-01T00:00Z
_DAY_US = 86_400_000_000
_CHUNK = 1 << 20
_SNIFF = 4096  # "not a tlog" = no valid record starting in the first _SNIFF bytes

_OK, _BAD, _BAD_CRC, _SHORT = range(4)
_Frame = tuple[int, int, int, int, int, int]  # status, timestamp µs, record length, msgid, sysid, compid
_NOT_A_RECORD: _Frame = (_BAD, 0, 0, 0, 0, 0)
_CUT_OFF: _Frame = (_SHORT, 0, 0, 0, 0, 0)



def _crc16_python(data: bytes, initial: int | None = None) -> int:
    acc = mavlink.x25crc()
    acc.crc = 0xFFFF if initial is None else initial
    acc.accumulate(data)
    return int(acc.crc)


# CRC-16/MCRF4XX (MAVLink's X.25): fastcrc's, as pymavlink uses it when installed.
_crc16: Callable[[bytes, int | None], int] = mavlink.mcrf4xx or _crc16_python
# The CRC_EXTRA byte of every message id of the dialect (a constant table, as the dialect's own).
_CRC_EXTRA: dict[int, bytes] = {msgid: bytes((mtype.crc_extra,)) for msgid, mtype in mavlink.mavlink_map.items()}


def _frame(buf: bytes, pos: int) -> _Frame:
    """Frame the record that would start at ``buf[pos]``, without decoding it.

    Status ``_SHORT``: the buffer ends inside it; ``_BAD``: no record starts here (no
    plausible timestamp, no magic, bad flags); ``_BAD_CRC``: a framed packet of a known
    id whose CRC does not check out (an unknown id has no CRC_EXTRA to check it with).
    """
    left = len(buf) - pos
    if left < 9:
        return _NOT_A_RECORD if left == 8 and not _MIN_US <= _TS.unpack_from(buf, pos)[0] <= _MAX_US else _CUT_OFF
    ts_us = _TS.unpack_from(buf, pos)[0]
    if not _MIN_US <= ts_us <= _MAX_US:
        return _NOT_A_RECORD
    magic = buf[pos + 8]
    if left < 10 and magic in (_V1, _V2):
        return _CUT_OFF
    if magic == _V2:
        if left < 18:
            return _CUT_OFF
        incompat = buf[pos + 10]
        if incompat & ~_SIGNED:
            return _NOT_A_RECORD
        sig = _SIG_LEN if incompat else 0
        length = 20 + buf[pos + 9] + sig
        msgid = buf[pos + 15] | buf[pos + 16] << 8 | buf[pos + 17] << 16
        sysid, compid = buf[pos + 13], buf[pos + 14]
    elif magic == _V1:
        if left < 14:
            return _CUT_OFF
        sig = 0
        length = 16 + buf[pos + 9]
        msgid, sysid, compid = buf[pos + 13], buf[pos + 11], buf[pos + 12]
    else:
        return _NOT_A_RECORD
    if left < length:
        return _CUT_OFF
    extra = _CRC_EXTRA.get(msgid)
    if extra is not None:
        end = pos + length - sig  # just after the CRC
        if _crc16(extra, _crc16(buf[pos + 9:end - 2], None)) != buf[end - 2] | buf[end - 1] << 8:
            return (_BAD_CRC, ts_us, length, msgid, sysid, compid)
    return (_OK, ts_us, length, msgid, sysid, compid)


def _next_magic(buf: bytes, start: int) -> int:
    """Index of the first MAVLink magic byte at or after ``start``, or -1."""
    v2, v1 = buf.find(b"\xfd", start), buf.find(b"\xfe", start)
    return v1 if v2 < 0 else v2 if v1 < 0 else min(v1, v2)


def _looks_like_start(buf: bytes, pos: int, near_us: int) -> bool:
    """A cheap test: could a record start at ``pos`` (timestamp within a day, then a magic)?"""
    if len(buf) - pos < 9:
        return True  # end of data: whatever is left is judged when it is reached
    ts_us = _TS.unpack_from(buf, pos)[0]
    return abs(ts_us - near_us) <= _DAY_US and buf[pos + 8] in (_V1, _V2)


def _valid_at(buf: bytes, pos: int, last_us: int | None, at_eof: bool) -> bool:
    """Resynchronisation test: does a valid record start at ``pos``?

    Valid = a packet of a known id with a good CRC and a timestamp within a day of
    ``last_us`` (any year 2000..2100 if None); or, whatever its id and timestamp (in
    2000..2100), one followed by such a record within a day of it; or the last record of
    the file, of a known id with a good CRC.  A lone record of an unknown id (no CRC
    can be checked) cannot be told from noise and is not accepted.
    """
    status, ts_us, length, msgid, _, _ = _frame(buf, pos)
    if status != _OK:
        return False
    is_known = msgid in mavlink.mavlink_map
    if is_known and (last_us is None or abs(ts_us - last_us) <= _DAY_US):
        return True
    nxt = pos + length
    if at_eof and nxt == len(buf):
        return is_known
    status, ts2_us, _, msgid2, _, _ = _frame(buf, nxt)
    return status == _OK and msgid2 in mavlink.mavlink_map and abs(ts2_us - ts_us) <= _DAY_US


def _has_records(head: bytes, at_eof: bool) -> bool:
    """Does a valid record start in the first _SNIFF bytes, chained to a second one (or
    ending the file)?  The chain tells a tlog from a raw MAVLink stream in which the tail
    of a packet happens to read as a plausible timestamp."""
    for pos in range(min(_SNIFF, len(head))):
        if head[pos + 8:pos + 9] not in (b"\xfd", b"\xfe"):
            continue
        status, ts_us, length, msgid, _, _ = _frame(head, pos)
        if status == _OK and msgid in mavlink.mavlink_map and (
                (at_eof and pos + length == len(head)) or _valid_at(head, pos + length, ts_us, at_eof)):
            return True
    return False


def _describe(head: bytes) -> str:
    """What a file that is not a tlog looks like, for the error message."""
    if head[:1] in (b"\xfd", b"\xfe") and _next_magic(head, 1) > 0:
        return "a MAVLink stream without timestamps?"
    sample = head[:512]
    if all(32 <= b < 127 or b in b"\t\r\n" for b in sample):
        return "looks like a text file"
    return "unrecognised binary data"


_FORMAT_ITEM = re.compile(r"(\d*)([a-zA-Z?])")
_Plan = tuple[Any, struct.Struct, Callable[[tuple[Any, ...]], tuple[Any, ...]], tuple[int, ...]]


class PacketDecoder:
    """Decodes one framed, CRC-checked packet into the pymavlink message object.

    The same object ``MAVLink.decode`` returns (same class, fields, header, ``_msgbuf``,
    ``_payload``, ``_crc``), built from pymavlink's own per-type tables (unpacker, field
    order) without its per-call overhead, which is about half of its time: the CRC is
    already checked by the framing, and the field re-ordering is planned once per type.
    Types with numeric array fields, unknown ids, MAVLink 1 packets and signed packets
    (whose signature state lives in the ``MAVLink`` object) go to ``MAVLink.decode`` itself.
    Equivalence with ``MAVLink.decode`` is tested over every message type of the dialect.
    """

    def __init__(self) -> None:
        self._mav = mavlink.MAVLink(None)
        self._plans: dict[int, _Plan | None] = {}

    @staticmethod
    def _plan(msgid: int) -> _Plan | None:
        mtype = mavlink.mavlink_map.get(msgid)
        if mtype is None or sum(mtype.lengths) != len(mtype.lengths):
            return None  # unknown, or numeric arrays: MAVLink.decode
        items = [kind for count, kind in _FORMAT_ITEM.findall(mtype.unpacker.format[1:])
                 for _ in range(1 if kind == "s" else int(count or 1))]
        if len(items) != len(mtype.orders):
            return None
        strings = tuple(i for i, order in enumerate(mtype.orders) if items[order] == "s")
        getter = operator.itemgetter(*mtype.orders)
        reorder = getter if len(mtype.orders) > 1 else (lambda t: (getter(t),))
        return mtype, mtype.unpacker, reorder, strings

    def decode(self, packet: bytes, msgid: int) -> Any:
        """The message in ``packet`` (whose CRC has been checked), as ``MAVLink.decode`` gives it."""
        try:
            plan = self._plans[msgid]
        except KeyError:
            plan = self._plans[msgid] = self._plan(msgid)
        if plan is None or packet[0] != _V2 or packet[2]:
            return self._mav.decode(bytearray(packet))
        mtype, unpacker, reorder, strings = plan
        mlen = packet[1]
        payload = packet[10:10 + mlen]
        size = unpacker.size
        if mlen != size:  # MAVLink 2 trims trailing zero bytes
            payload = payload + bytes(size - mlen) if mlen < size else payload[:size]
        fields = reorder(unpacker.unpack(payload))
        if strings:
            trimmed = list(fields)
            for i in strings:
                trimmed[i] = trimmed[i].rstrip(b"\x00")
            fields = tuple(trimmed)
        msg = mtype(*fields)
        msgbuf = bytearray(packet)
        msg._signed = False
        msg._msgbuf = msgbuf
        msg._payload = msgbuf[6:-2]  # sic: as MAVLink.decode slices it
        msg._crc = packet[-2] | packet[-1] << 8
        msg._header = mavlink.MAVLink_header(msgid, 0, packet[3], mlen, packet[4], packet[5], packet[6])
        return msg


@dataclass(frozen=True, slots=True)
class TlogRecord:
    """One record of a tlog."""

    time_s: float  # the record's timestamp, UNIX s (this is the log clock)
    msgid: int
    sysid: int
    compid: int
    packet: bytes  # the raw MAVLink packet (for re-recording)
    msg: Any | None  # the decoded pymavlink message, or None when msgid is not in want_ids


class TlogReader:
    """Streams the records of a tlog, resynchronising after any corruption.

    ``want_ids``: message ids to decode (``None`` = all).  Every record is yielded, the
    others with ``msg=None`` and their CRC checked without decoding, so that the caller
    can re-record every packet.  The file is read in 1 MiB chunks, never whole;
    ``records`` counts the records yielded so far.  Problems go to ``counters`` (see the
    module docstring); none is raised once :meth:`start` has succeeded.
    """

    def __init__(self, path: str | Path, counters: Counters, want_ids: Collection[int] | None = None) -> None:
        self.path = Path(path)
        self._counters = counters
        self._want: frozenset[int] | None = None if want_ids is None else frozenset(want_ids)
        self._decoder = PacketDecoder()
        self._fh: BinaryIO | None = None
        self._buf = b""
        self._pos = 0  # index in _buf of the next byte to read
        self._base = 0  # file offset of _buf[0]
        self._eof = False
        self._last_us: int | None = None
        self.records = 0

    # -- opening -------------------------------------------------------------------------

    def start(self) -> TlogReader:
        """Open the log; :class:`LogFileError` if it is missing, unreadable, empty or not a tlog."""
        if self._fh is not None:
            return self
        op = f"opening log {self.path}"
        try:
            mode = os.stat(self.path).st_mode  # before open(): opening a FIFO would block
            if stat.S_ISDIR(mode):
                raise LogFileError(op, "is a directory")
            if not stat.S_ISREG(mode):
                raise LogFileError(op, "not a regular file")
            fh = open(self.path, "rb")  # noqa: SIM115 - closed in stop()
        except FileNotFoundError:
            raise LogFileError(op, "no such file") from None
        except PermissionError:
            raise LogFileError(op, "permission denied") from None
        except OSError as exc:
            raise LogFileError(op, exc.strerror or str(exc)) from None
        try:
            head = fh.read(_CHUNK)
            if not head:
                raise LogFileError(op, "empty")
            if not _has_records(head, at_eof=len(head) < _CHUNK):
                raise LogFileError(op, f"not a tlog: no timestamped MAVLink record in the first {_SNIFF} bytes "
                                       f"({_describe(head)})")
        except OSError as exc:
            fh.close()
            raise LogFileError(op, exc.strerror or str(exc)) from None
        except LogFileError:
            fh.close()
            raise
        # the head read is the first buffer: iteration starts at offset 0
        self._fh, self._buf, self._pos, self._base, self._eof = fh, head, 0, 0, False
        self._last_us = None
        return self

    def stop(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None
        self._buf = b""

    def __enter__(self) -> TlogReader:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    # -- reading -------------------------------------------------------------------------

    def _fill(self) -> None:
        """Make at least _LOOKAHEAD bytes available from _pos (unless at end of file)."""
        fh = self._fh
        assert fh is not None
        if self._eof or len(self._buf) - self._pos >= _LOOKAHEAD:
            return
        parts = [self._buf[self._pos:]]
        have = len(parts[0])
        while have < _LOOKAHEAD:
            try:
                chunk = fh.read(_CHUNK)
            except OSError as exc:  # e.g. EIO on a failing disk: what was read so far is still good
                self._counters.problem("tlog_read_error", f"log {self.path}: read error at offset "
                                                          f"{self._base + self._pos + have}: {exc}; "
                                                          "treated as the end of the file")
                chunk = b""
            if not chunk:
                self._eof = True
                break
            parts.append(chunk)
            have += len(chunk)
        self._base += self._pos
        self._buf, self._pos = b"".join(parts), 0

    def __iter__(self) -> Iterator[TlogRecord]:
        if self._fh is None:
            raise RuntimeError("TlogReader iterated before start()")
        want = self._want
        decode = self._decoder.decode
        known = mavlink.mavlink_map
        mav_error = mavlink.MAVError
        while True:
            self._fill()
            buf, pos, end = self._buf, self._pos, len(self._buf)
            if pos >= end:
                return
            # Records that are whole in the buffer, with their successor's header: no refill needed.
            stop_at = end if self._eof else end - _LOOKAHEAD
            while pos <= stop_at and pos < end:
                status, ts_us, length, msgid, sysid, compid = _frame(buf, pos)
                msg = None
                if status == _OK:
                    nxt = pos + length
                    packet = buf[pos + 8:nxt]
                    if msgid not in known and not _looks_like_start(buf, nxt, ts_us):
                        status = _BAD  # an unknown id has no CRC: trust its length only if a record follows
                    elif want is None or msgid in want:
                        try:
                            msg = decode(packet, msgid)
                        except mav_error as exc:
                            self._pos = pos
                            self._bad_packet(str(exc), length, msgid, sysid)
                            break
                if status != _OK:
                    self._pos = pos
                    if status == _BAD_CRC:
                        self._bad_packet("bad CRC", length, msgid, sysid)
                    else:
                        self._resync("garbage" if status == _BAD else "short", 0)
                    break
                last_us = self._last_us
                if last_us is not None and ts_us < last_us:
                    self._counters.problem(
                        "tlog_time_backwards",
                        f"log {self.path}: record at offset {self._base + pos} goes back in time by "
                        f"{(last_us - ts_us) / 1e6:.6f} s; kept")
                self._last_us = ts_us
                self.records += 1
                yield TlogRecord(ts_us / 1e6, msgid, sysid, compid, packet, msg)
                pos = nxt
            else:
                self._pos = pos

    # -- recovery ------------------------------------------------------------------------

    def _bad_packet(self, problem: str, length: int, msgid: int, sysid: int) -> None:
        kind = "bad_crc" if "CRC" in problem else "bad_packet"
        self._counters.problem(kind, f"log {self.path}: record at offset {self._base + self._pos} "
                                     f"(msgid {msgid}, sys {sysid}): {problem}; skipped")
        self._resync("bad_crc", length)

    def _resync(self, reason: str, bad_length: int) -> None:
        """Skip from _pos (where no valid record starts) to the next valid record or the end.

        ``reason``: "garbage" (no record header at _pos), "short" (a header whose record
        runs past the end of the file) or "bad_crc" (a framed record of ``bad_length``
        bytes that did not check out, already reported).
        """
        run_start = self._base + self._pos
        i = self._pos + 1
        found = False
        while True:
            buf = self._buf
            while True:
                j = _next_magic(buf, i + 8)
                if j < 0:
                    i = max(i, len(buf) - 8)
                    break
                cand = j - 8
                if len(buf) - cand < _LOOKAHEAD and not self._eof:
                    i = cand
                    break
                if _valid_at(buf, cand, self._last_us, self._eof):
                    i, found = cand, True
                    break
                i = cand + 1
            if found or self._eof:
                break
            self._pos = i  # the bytes before i are garbage, already accounted for in run_start
            self._fill()
            i = self._pos
        self._pos = i if found else len(self._buf)
        skipped = self._base + self._pos - run_start
        if reason == "bad_crc":
            skipped, run_start = skipped - bad_length, run_start + bad_length
        if skipped <= 0:
            return
        if reason == "short" and not found:
            self._counters.problem("tlog_truncated", f"log {self.path}: last record cut off at offset {run_start} "
                                                     f"({skipped} bytes); ignored")
        else:
            where = f"resynchronised at offset {self._base + self._pos}" if found else "up to the end of the file"
            self._counters.problem("tlog_garbage", f"log {self.path}: {skipped} bytes of garbage at offset "
                                                   f"{run_start} skipped ({where})")
