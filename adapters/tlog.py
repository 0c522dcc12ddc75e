"""Telemetry logs (.tlog): each MAVLink packet preceded by an 8-byte big-endian
microsecond UNIX timestamp, as MAVProxy, QGroundControl and pymavlink write them.

:class:`TlogReader` streams them back, robustly (:class:`adapters.recording.TlogWriter` writes them).

The reader opens the file itself: ``mavutil.mavlink_connection`` is never used for
files, because it takes a missing path for a serial port and *executes* a path that
contains ``/bin/``.  Nor does it feed a bare ``MAVLink`` parser, which raises on a bad
CRC and loses what it had already decoded in that call: it frames each record from its
header (the packet with :func:`adapters.framing.packet_status`, the one MAVLink framer)
and decodes one packet at a time, so that one bad byte costs one record at most.

A record is an 8-byte big-endian µs timestamp (2000..2100) and one packet::

    v2: 0xFD len incompat compat seq sys comp msgid(3, LE) payload crc(2) [signature(13) if incompat & 1]
    v1: 0xFE len seq sys comp msgid payload crc(2)

Bad input is counted through :meth:`Counters.problem` and never costs a valid record:

- ``tlog_garbage``: bytes between records, one count per run (with its size).  The
  reader resynchronises on the next position where a plausible timestamp is followed
  by a packet of a known id with a good CRC (candidates found with
  :func:`adapters.framing.header_candidates`, vectorised: linear whatever the bytes).
  A record of an unknown id (no CRC to check) is trusted only where it is expected,
  when a record header follows it, and never when a valid record of a known id starts
  inside it: then it is garbage, and the valid record is read.  Likewise a signed record
  whose 13-byte signature (not covered by the CRC) holds the start of a valid record:
  its signature was cut off, and it is garbage.  After garbage, reading
  resumes at a record of a known id (a lone unknown one cannot be told from noise);
- ``bad_crc`` / ``bad_packet``: a framed packet that does not check out (skipped);
- ``tlog_truncated``: a cut-off last record;
- ``tlog_bad_timestamp``: a record whose time jumps (more than 1 s ahead, or more than
  1 s back) from the latest time so far in its segment, where fewer than 5 of the next 8
  records follow it (are closer to its time than to that latest time): skipped.  Near the end of the
  file, missing records count as not following, so a jump needs 5 records after it, with
  one exception: a forward pause of under 5 s that every remaining record follows is kept
  (a slow link's last few records).  The
  first record (no previous one) is skipped when most of the next 8 disagree with it:
  the i-th more than 1 s before it, or i s or more after it;
- ``tlog_time_gap``: a jump that 5 of the next 8 records follow: a real gap (e.g. two
  logs concatenated), kept.  Forward gaps are reported from 60 s (a shorter pause is
  normal, and silent); a backward gap starts a new *segment* (``TlogRecord.segment``
  + 1), so that a consumer can restart its clock there rather than find the rest stale;
- ``tlog_time_backwards``: a timestamp before the previous one, by up to 1 s behind the
  latest time (the clocks of two threads of the recorder): kept; the consumer's clock
  must not follow it back, and the latest time stays the reference;
- ``tlog_read_error``: the file could not be read further (taken as its end).
"""

from __future__ import annotations

import operator
import os
import stat
import struct
from collections.abc import Callable, Collection, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO

import numpy as np

from adapters.framing import (
    BAD_CRC,
    NOT_A_HEADER,
    OK,
    SHORT,
    UNKNOWN_ID,
    crc_ok,
    format_items,
    header_candidates,
    packet_status,
)
from adapters.framing import _tables as framing_tables
from adapters.mav import mavlink
from gcs.counters import Counters
from gcs.errors import LogFileError

_TS = struct.Struct(">Q")

_V1 = mavlink.PROTOCOL_MARKER_V1  # 0xFE
_V2 = mavlink.PROTOCOL_MARKER_V2  # 0xFD
_SIG_LEN = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN
_MAX_RECORD = 8 + 10 + 255 + 2 + _SIG_LEN  # timestamp + the longest (signed v2) packet
_FOLLOWERS = 8  # records after a time jump that judge it
_LOOKAHEAD = (_FOLLOWERS + 2) * _MAX_RECORD  # a record and its followers, whole in the buffer
_MIN_US = 946_684_800_000_000  # 2000-01-01T00:00Z
_MAX_US = 4_102_444_800_000_000  # 2100-01-01T00:00Z
_TS_HI = (_MIN_US >> 48, _MAX_US >> 48)  # the range of a plausible timestamp's 2nd byte (its 1st is 0)
_DAY_US = 86_400_000_000
_STEP_US = 1_000_000  # a step of more than this (ahead or back) is a jump, judged by the next records
_GAP_REPORT_US = 60_000_000  # confirmed forward gaps from this size on are reported
_TAIL_PAUSE_US = 5_000_000  # the last records after a pause shorter than this, all following it: kept
_CHUNK = 1 << 20
_WINDOW = 1 << 16  # bytes searched for resynchronisation candidates at a time
_DENSE = 16  # more candidates than this in one search: their CRCs are checked all at once
_PROBE, _PROBES = 64, 8  # before a vectorised search: up to 8 magic bytes in its first 64 bytes tried one by one
_SNIFF = _CHUNK  # "not a tlog" = no chained records in the first _SNIFF bytes ...
_SAMPLES, _SAMPLE = 8, 1 << 16  # ... nor in _SAMPLES windows of _SAMPLE bytes across the file (and its tail)
_STRAY = 16  # a valid record followed by fewer stray bytes at the end of the file shows a tlog

_KEEP, _SKIP, _STOP = range(3)  # what the reader does with a record that is not on the fast path


def _record_candidates(buf: bytes, start: int, end: int) -> list[int]:
    """Positions in ``[start, end)``, ascending, where a record may start: a plausible packet
    header 8 bytes on (:func:`header_candidates`) after a plausible timestamp's first two
    bytes; where they are dense, only those whose CRC checks out (:func:`crc_ok`, all at
    once).  Vectorised: a few ns a byte whatever the bytes."""
    cands = header_candidates(buf, start, end, offset=8)
    if not len(cands):
        return []
    arr = np.frombuffer(buf, dtype=np.uint8)
    hi = arr[cands + 1]
    cands = cands[(arr[cands] == 0) & (hi >= _TS_HI[0]) & (hi <= _TS_HI[1])]
    if len(cands) > _DENSE:
        cands = cands[crc_ok(buf, cands + 8)]
    return cands.tolist()


def _valid_at(buf: bytes, pos: int) -> int:
    """Length of the record at ``pos`` if it is valid (timestamp 2000..2100, a known id, a
    good CRC), else 0."""
    if len(buf) - pos < 9 or not _MIN_US <= _TS.unpack_from(buf, pos)[0] <= _MAX_US:
        return 0
    status, length, _, _, _ = packet_status(buf, pos + 8)
    return 8 + length if status == OK else 0


def _next_valid(buf: bytes, start: int, end: int) -> int:
    """The first position in ``[start, end)`` where a valid record starts, or -1.

    Near ``start`` (where the next record usually is, after a short run of garbage) the first
    few magic bytes are tried one by one; then the search is vectorised over windows that
    grow from 1 KiB to _WINDOW, so that its cost follows the distance to the record found,
    whatever the bytes."""
    probe_end = min(end, start + _PROBE)
    m = start + 8
    for _ in range(_PROBES):
        v2, v1 = buf.find(b"\xfd", m, probe_end + 8), buf.find(b"\xfe", m, probe_end + 8)
        m = v1 if v2 < 0 else v2 if v1 < 0 else min(v1, v2)
        if m < 0:
            break
        if _valid_at(buf, m - 8):
            return m - 8
        m += 1
    else:
        probe_end = m - 8  # more magic bytes than probes: the vectorised search takes over from here
    pos, window = probe_end, 1 << 10
    while pos < end:
        stop = min(end, pos + window)
        for cand in _record_candidates(buf, pos, stop):
            if _valid_at(buf, cand):
                return cand
        pos, window = stop, min(window * 4, _WINDOW)
    return -1


def _looks_like_start(buf: bytes, pos: int, near_us: int) -> bool:
    """A cheap test: could a record start at ``pos`` (timestamp within a day, then a magic)?"""
    if len(buf) - pos < 9:
        return True  # end of data: whatever is left is judged when it is reached
    ts_us = _TS.unpack_from(buf, pos)[0]
    return abs(ts_us - near_us) <= _DAY_US and buf[pos + 8] in (_V1, _V2)


def _has_records(buf: bytes, at_eof: bool, file_head: bool) -> bool:
    """Does ``buf`` show a tlog: a valid record chained to a second one, or a valid record
    at the start of the file, or one followed by fewer than _STRAY bytes at its end?  The
    chain tells a tlog from a raw MAVLink stream, in which the tail of a packet may read
    as a plausible timestamp, but the next packet's magic byte never can."""
    for pos in _record_candidates(buf, 0, len(buf) - 8):
        length = _valid_at(buf, pos)
        if not length:
            continue
        if (file_head and pos == 0) or (at_eof and len(buf) - pos - length < _STRAY) or _valid_at(buf, pos + length):
            return True
    return False


def _next_magic(buf: bytes, start: int) -> int:
    """Index of the first MAVLink magic byte at or after ``start``, or -1."""
    v2, v1 = buf.find(b"\xfd", start), buf.find(b"\xfe", start)
    return v1 if v2 < 0 else v2 if v1 < 0 else min(v1, v2)


def _describe(head: bytes) -> str:
    """What a file that is not a tlog looks like, for the error message."""
    if head[:1] in (b"\xfd", b"\xfe") and _next_magic(head[:4096], 1) > 0:
        return "a MAVLink stream without timestamps?"
    sample = head[:512]
    if all(32 <= b < 127 or b in b"\t\r\n" for b in sample):
        return "looks like a text file"
    return "unrecognised binary data"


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
        items = [kind for count, kind in format_items(mtype)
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
    segment: int = 0  # 0 at the start; +1 at each confirmed backward gap (the log clock restarts there)


@dataclass(frozen=True, eq=False)
class RecordBlock:
    """A run of consecutive records on the reader's fast path, framed and CRC-checked, not yet decoded.

    Row k: ``time_us[k]`` (UNIX µs, never below the row before: the fast path), ``msgid``,
    ``sysid``, ``compid``, its packet at ``raw[start[k]:start[k] + length[k]]`` and, for a hot
    message, its payload, zero-padded to the full wire length, in ``payload[k]``.  ``raw`` is the block's
    bytes exactly as in the log (timestamps and packets), for re-recording.
    """

    raw: bytes
    time_us: np.ndarray
    msgid: np.ndarray
    sysid: np.ndarray
    compid: np.ndarray
    start: np.ndarray  # offset of each packet in raw (after its timestamp)
    length: np.ndarray  # each whole packet's length
    payload: np.ndarray  # (rows, tlog_kernel.PAYLOAD_COLUMNS) uint8
    segment: int
    end: int  # reader's: the buffer position after the block
    lo_us: int  # reader's: the latest time after the block
    want: frozenset[int] | None = None  # the reader's want_ids: the rows :meth:`record` decodes

    def __len__(self) -> int:
        return int(self.time_us.shape[0])

    def packet(self, k: int) -> bytes:
        s = int(self.start[k])
        return self.raw[s:s + int(self.length[k])]

    def record(self, k: int, decoder: PacketDecoder | None = None) -> TlogRecord:
        """Row k as the per-record reader yields it (decoded by ``decoder``, if given, when the reader
        wants its id)."""
        packet = self.packet(k)
        msgid = int(self.msgid[k])
        want = self.want
        msg = None if decoder is None or (want is not None and msgid not in want) else decoder.decode(packet, msgid)
        return TlogRecord(int(self.time_us[k]) / 1e6, msgid, int(self.sysid[k]), int(self.compid[k]), packet, msg,
                          self.segment)

    def rows(self, k0: int, k1: int) -> RecordBlock:
        """Rows ``k0:k1`` as a block (``raw`` cut to them)."""
        if k0 == 0 and k1 == len(self):
            return self
        b0 = int(self.start[k0]) - 8
        b1 = int(self.start[k1 - 1] + self.length[k1 - 1]) if k1 > k0 else b0
        return RecordBlock(self.raw[b0:b1], self.time_us[k0:k1], self.msgid[k0:k1], self.sysid[k0:k1],
                           self.compid[k0:k1], self.start[k0:k1] - b0, self.length[k0:k1], self.payload[k0:k1],
                           self.segment, self.end, self.lo_us, self.want)


class _HotIds:
    """What :func:`adapters.tlog_kernel.scan` needs: every known id's CRC_EXTRA, and the payload
    sizes of the hot ones (the others' payloads are not copied: they are decoded one by one)."""

    def __init__(self, hot_ids: Collection[int], exclude: tuple[int, int], want: frozenset[int] | None) -> None:
        from adapters import tlog_kernel  # numba: loaded only by a reader that walks blocks

        self.ids = frozenset(hot_ids)
        self.known = frozenset(mavlink.mavlink_map)
        self.want = want
        top = max(self.known) + 1
        self.extra = framing_tables().known_extra
        self.size = np.zeros(top, dtype=np.int64)
        for msgid in self.ids:
            t = mavlink.mavlink_map[msgid]
            if t.unpacker.size > tlog_kernel.PAYLOAD_COLUMNS:
                raise ValueError(f"message id {msgid}: a payload of {t.unpacker.size} bytes is too long for a block")
            self.size[msgid] = t.unpacker.size
        self.crc = framing_tables().crc
        self.exclude = exclude
        self._scan = tlog_kernel.scan
        tlog_kernel.ready()

    def scan(self, arr: np.ndarray, buf: bytes, pos: int, stop_at: int, end: int, lo_us: int, prev_us: int,
             segment: int) -> RecordBlock | None:
        m, nxt, lo, _, cols, payload = self._scan(arr, pos, stop_at, end, lo_us, lo_us + _STEP_US, prev_us, _STEP_US,
                                                  self.crc, self.extra, self.size, self.exclude[0], self.exclude[1],
                                                  64)
        if not m:
            return None
        start = cols[0] - pos + 8
        return RecordBlock(buf[pos:nxt], cols[1], cols[2], cols[3], cols[4], start, cols[5] + 12, payload, segment,
                           nxt, int(lo), self.want)


class PacketBlocks:
    """Live packets, each with its time, made into blocks (:class:`RecordBlock`) by the reader's compiled walk
    (:mod:`adapters.tlog_kernel`) over the bytes a record of them holds: the live run loop decodes
    them exactly as a replay of its record does.  ``hot_ids`` and ``exclude`` as for
    :meth:`TlogReader.blocks`."""

    def __init__(self, hot_ids: Collection[int], exclude: tuple[int, int] = (-1, -1)) -> None:
        self._hot = _HotIds(hot_ids, exclude, None)

    def blocks(self, times_us: Sequence[int], packets: Sequence[bytes]) -> Iterator[RecordBlock | int]:
        """The packets, in order: runs on the fast path as blocks, and the index of each packet that
        is not (gcs's own ids, an unknown id, a bad CRC, signed: for the caller to take one by one).
        ``times_us`` never go back."""
        pack = _TS.pack
        raw = b"".join([part for t, p in zip(times_us, packets, strict=True) for part in (pack(t), p)])
        arr = np.frombuffer(raw, dtype=np.uint8)
        end, pos, k = len(raw), 0, 0
        while pos < end:
            t = times_us[k]
            block = self._hot.scan(arr, raw, pos, end, end, t, t, 0)
            if block is None:
                yield k
                pos += 8 + len(packets[k])
                k += 1
                continue
            yield block
            pos = block.end
            k += len(block)


# Building a record on the reader's fast path: the slots set through their descriptors, without the
# frozen dataclass's generated __init__ (one object.__setattr__ call per field), which costs twice as
# much.  The same object (tested equal to the constructor's).
_NEW_RECORD = object.__new__
_SET_RECORD = tuple(TlogRecord.__dict__[name].__set__ for name in TlogRecord.__slots__)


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
        self._last_us: int | None = None  # the timestamp of the last record yielded
        self._hw_us: int | None = None  # the latest timestamp yielded in this segment: the time reference
        self._segment = 0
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
            if not _has_records(head, len(head) < _CHUNK, file_head=True) and not self._sampled(fh, len(head)):
                raise LogFileError(op, f"not a tlog: no timestamped MAVLink record chained to another in the first "
                                       f"{_SNIFF >> 20} MiB nor in {_SAMPLES + 1} samples across the file "
                                       f"({_describe(head)})")
        except OSError as exc:
            fh.close()
            raise LogFileError(op, exc.strerror or str(exc)) from None
        except LogFileError:
            fh.close()
            raise
        # the head read is the first buffer: iteration starts at offset 0
        self._fh, self._buf, self._pos, self._base, self._eof = fh, head, 0, 0, False
        self._last_us, self._hw_us, self._segment = None, None, 0
        return self

    @staticmethod
    def _sampled(fh: BinaryIO, head_len: int) -> bool:
        """Beyond a head without records: do _SAMPLES windows spread over the rest of the file,
        or its tail, show records?  (A log behind a long run of garbage, or zeros.)"""
        size = os.fstat(fh.fileno()).st_size
        if size <= head_len:
            return False
        span = size - head_len
        offsets = sorted({max(head_len, size - _SAMPLE)} | {head_len + k * span // (_SAMPLES + 1)
                                                              for k in range(1, _SAMPLES + 1)})
        try:
            for offset in offsets:
                fh.seek(offset)
                sample = fh.read(_SAMPLE)
                if _has_records(sample, offset + len(sample) >= size, file_head=False):
                    return True
            return False
        finally:
            fh.seek(head_len)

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
        return self._walk(None)  # type: ignore[return-value]

    def blocks(self, hot_ids: Collection[int], exclude: tuple[int, int] = (-1, -1)) -> Iterator[TlogRecord | RecordBlock]:
        """The records as :meth:`__iter__` gives them, except that runs of records on the fast path
        (see :mod:`adapters.tlog_kernel`: unsigned MAVLink 2 of a known id, not from the ``exclude``
        (system, component)) come framed and CRC-checked at once, as :class:`RecordBlock`\\ s,
        undecoded; the payloads of the ``hot_ids`` come with them, zero-padded.  Every other record,
        and every problem, goes the per-record way, so the records, their order and the counters
        are those of :meth:`__iter__`."""
        if self._fh is None:
            raise RuntimeError("TlogReader iterated before start()")
        return self._walk(_HotIds(hot_ids, exclude, self._want))

    def _walk(self, hot: _HotIds | None) -> Iterator[TlogRecord | RecordBlock]:
        want = self._want
        decode = self._decoder.decode
        status_of = packet_status
        unpack_ts = _TS.unpack_from
        mav_error = mavlink.MAVError
        record = TlogRecord
        new_record = _NEW_RECORD
        set_time, set_msgid, set_sysid, set_compid, set_packet, set_msg, set_segment = _SET_RECORD
        step_us = _STEP_US
        while True:
            self._fill()
            buf, pos, end = self._buf, self._pos, len(self._buf)
            if pos >= end:
                return
            segment = self._segment
            hw_us, prev_us = self._hw_us, self._last_us
            lo_us, hi_us = (-1, -1) if hw_us is None else (hw_us, hw_us + step_us)
            prev_us = -1 if prev_us is None else prev_us
            # Records that are whole in the buffer, with their followers: no refill needed.
            stop_at = end if self._eof else end - _LOOKAHEAD
            arr = None if hot is None else np.frombuffer(buf, dtype=np.uint8)
            while pos <= stop_at and pos < end:
                # A run of hot records on the fast path, framed in compiled code (a cheap look at the first one's
                # id first: a log of other messages pays a few comparisons a record for this).
                if (hot is not None and arr is not None and lo_us >= 0 and end - pos >= 18 and buf[pos + 8] == _V2
                        and buf[pos + 15] | buf[pos + 16] << 8 | buf[pos + 17] << 16 in hot.known):
                    block = hot.scan(arr, buf, pos, stop_at, end, lo_us, prev_us, segment)
                    if block is not None:
                        pos = block.end
                        lo_us, prev_us = block.lo_us, int(block.time_us[-1])
                        hi_us = lo_us + step_us
                        self.records += len(block)
                        yield block
                        continue
                if end - pos >= 9:
                    ts_us = unpack_ts(buf, pos)[0]
                    status, length, msgid, sysid, compid = status_of(buf, pos + 8)
                else:
                    ts_us, status, length, msgid, sysid, compid = -1, SHORT, 0, 0, 0, 0
                # the fast path: a known id, a good CRC, unsigned, at most one step after the latest time
                if status != OK or not lo_us <= ts_us <= hi_us or (buf[pos + 10] & 1 and buf[pos + 8] == _V2):
                    self._hw_us, self._last_us = (None, None) if lo_us < 0 else (lo_us, prev_us)
                    action = self._check(buf, pos, ts_us, status, length, msgid, sysid)
                    if action == _STOP:  # resynchronised: _pos is set
                        break
                    if action == _SKIP:
                        pos += 8 + length
                        continue
                    segment = self._segment
                    hw_us = self._hw_us  # a new segment restarts it
                    lo_us, hi_us = (-1, -1) if hw_us is None else (hw_us, hw_us + step_us)
                nxt = pos + 8 + length
                packet = buf[pos + 8:nxt]
                msg = None
                if want is None or msgid in want:
                    try:
                        msg = decode(packet, msgid)
                    except mav_error as exc:
                        self._hw_us, self._last_us = (None, None) if lo_us < 0 else (lo_us, prev_us)
                        self._pos = pos
                        self._bad_packet(str(exc), 8 + length, msgid, sysid)
                        break
                if ts_us > lo_us:
                    lo_us = ts_us
                    hi_us = ts_us + step_us
                prev_us = ts_us
                self.records += 1
                rec = new_record(record)
                set_time(rec, ts_us / 1e6)
                set_msgid(rec, msgid)
                set_sysid(rec, sysid)
                set_compid(rec, compid)
                set_packet(rec, packet)
                set_msg(rec, msg)
                set_segment(rec, segment)
                yield rec
                pos = nxt
            else:
                self._pos = pos
            self._hw_us, self._last_us = (None, None) if lo_us < 0 else (lo_us, prev_us)

    def _check(self, buf: bytes, pos: int, ts_us: int, status: int, length: int, msgid: int, sysid: int) -> int:
        """The slow path, for a record that is not a known, CRC-checked packet one step after
        the last record: _KEEP it (yield it), _SKIP it (counted), or _STOP (not a record:
        counted, and _pos moved to the next valid record)."""
        left = len(buf) - pos
        if left < 9:
            short = left < 8 or _MIN_US <= _TS.unpack_from(buf, pos)[0] <= _MAX_US
            return self._stop(pos, "short" if short else "garbage")
        if not _MIN_US <= ts_us <= _MAX_US or status == NOT_A_HEADER:
            return self._stop(pos, "garbage")
        if status == SHORT:
            return self._stop(pos, "short")
        if status == BAD_CRC:
            self._pos = pos
            self._bad_packet("bad CRC", 8 + length, msgid, sysid)
            return _STOP
        nxt = pos + 8 + length
        if status == UNKNOWN_ID:  # no CRC: its length is trusted only if it hides no valid record, and one follows
            if nxt > len(buf):
                return self._stop(pos, "short")
            inner = pos + 9  # where the magic byte of a record starting inside it would be, at the earliest
            has_magic = buf.find(b"\xfd", inner, nxt + 8) >= 0 or buf.find(b"\xfe", inner, nxt + 8) >= 0
            hidden = _next_valid(buf, pos + 1, nxt) if has_magic else -1
            if hidden >= 0:
                return self._stop(pos, "garbage", f"they read as a record of unknown msgid {msgid} whose length "
                                                  f"would hide the valid record at offset {self._base + hidden}")
            if not _looks_like_start(buf, nxt, ts_us):
                return self._stop(pos, "garbage")
        elif buf[pos + 8] == _V2 and buf[pos + 10] & 1:  # signed: the CRC does not cover the signature
            hidden = _next_valid(buf, nxt - _SIG_LEN, nxt)
            if hidden >= 0:
                return self._stop(pos, "garbage", f"a signed record (msgid {msgid}, sys {sysid}) whose signature is "
                                                  f"cut off: the valid record at offset {self._base + hidden} "
                                                  "starts inside it")
        hw_us = self._hw_us
        if hw_us is None or not hw_us <= ts_us <= hw_us + _STEP_US:
            return _KEEP if self._judge_time(buf, pos, nxt, ts_us, msgid, sysid) else _SKIP
        return _KEEP

    def _stop(self, pos: int, reason: str, why: str = "") -> int:
        self._pos = pos
        self._resync(reason, 0, why)
        return _STOP

    # -- time ----------------------------------------------------------------------------

    def _followers(self, buf: bytes, start: int, limit: int) -> list[int]:
        """The timestamps of the next (up to) _FOLLOWERS valid records from ``start``, found
        within ``buf[start:limit]``: chained (over records of unknown ids, which do not vote,
        when a valid record follows them), then after a resynchronisation (one vectorised
        search of the rest of the window)."""
        out: list[int] = []
        pos, limit = start, min(limit, len(buf))
        while len(out) < _FOLLOWERS and pos < limit:
            length = _valid_at(buf, pos)
            if length:
                out.append(_TS.unpack_from(buf, pos)[0])
                pos += length
                continue
            if len(buf) - pos < 9:
                return out
            status, plen, _, _, _ = packet_status(buf, pos + 8)
            if status != UNKNOWN_ID or not _valid_at(buf, pos + 8 + plen):
                break
            pos += 8 + plen
        if len(out) < _FOLLOWERS and pos < limit:
            for cand in _record_candidates(buf, pos + 1, limit):
                if cand < pos:
                    continue  # inside the last record found
                length = _valid_at(buf, cand)
                if length:
                    out.append(_TS.unpack_from(buf, cand)[0])
                    pos = cand + length
                    if len(out) == _FOLLOWERS:
                        break
        return out

    def _judge_time(self, buf: bytes, pos: int, nxt: int, ts_us: int, msgid: int, sysid: int) -> bool:
        """A record whose time is not within a step after the latest time: keep it or not?

        The reference is the latest time of the segment so far (not the previous record's, which
        may be one a little back, or a damaged one kept within a step)."""
        last_us, hw_us = self._last_us, self._hw_us
        where = f"log {self.path}: record at offset {self._base + pos} (msgid {msgid}, sys {sysid})"
        if hw_us is not None and hw_us - _STEP_US <= ts_us < hw_us:  # two clocks: kept
            if last_us is not None and ts_us < last_us:
                self._counters.problem("tlog_time_backwards",
                                       f"{where} goes back in time by {(last_us - ts_us) / 1e6:.6f} s; kept")
            return True
        last_us = hw_us
        after = self._followers(buf, nxt, pos + _LOOKAHEAD)
        n = len(after)
        if last_us is None:  # the first record: judged by its followers alone, the i-th within i steps after it
            near = sum(1 for i, f in enumerate(after, 1) if ts_us - _STEP_US <= f < ts_us + i * _STEP_US)
            if 2 * (n - near) > n:
                self._counters.problem(
                    "tlog_bad_timestamp",
                    f"{where}, the first: {n - near} of the {n} records after it disagree with its time (more "
                    "than 1 s before it, or the i-th i s or more after it); a bad timestamp, skipped")
                return False
            return True
        jump_s = (ts_us - last_us) / 1e6
        confirm = sum(1 for f in after if abs(f - ts_us) < abs(f - last_us))
        # The last records of the file after a pause: every one left follows, and the pause is short (a stranger
        # far off, or a big flipped bit, still needs a majority of _FOLLOWERS, so it is skipped).
        at_end = self._eof and pos + _LOOKAHEAD >= len(buf)
        tail_pause = at_end and n < _FOLLOWERS and confirm == n and 0 < ts_us - last_us < _TAIL_PAUSE_US
        if 2 * confirm <= _FOLLOWERS and not tail_pause:  # most of the next _FOLLOWERS; missing ones do not follow
            if n == _FOLLOWERS:
                followers = f"{n - confirm} of the {n} records after it stay with that"
            elif n:
                followers = f"only {n} records follow it, {confirm} of them in its time"
            else:
                followers = "no record follows it"
            self._counters.problem(
                "tlog_bad_timestamp",
                f"{where}: its time jumps {jump_s:+.6f} s from the latest so far, and {followers}; "
                "a bad timestamp, skipped")
            return False
        confirmed = f"{confirm} of the {n} records after it follow it"
        if ts_us < last_us:
            self._segment += 1
            self._hw_us = ts_us
            self._counters.problem(
                "tlog_time_gap",
                f"{where}: time goes back {-jump_s:.6f} s, and {confirmed}: a gap (logs concatenated out of "
                f"order?); kept, segment {self._segment} starts here")
        elif ts_us - last_us >= _GAP_REPORT_US:
            self._counters.problem(
                "tlog_time_gap",
                f"{where}: time jumps ahead {jump_s:.6f} s, and {confirmed}: a gap in the log; kept")
        return True

    # -- recovery ------------------------------------------------------------------------

    def _bad_packet(self, problem: str, length: int, msgid: int, sysid: int) -> None:
        kind = "bad_crc" if "CRC" in problem else "bad_packet"
        self._counters.problem(kind, f"log {self.path}: record at offset {self._base + self._pos} "
                                     f"(msgid {msgid}, sys {sysid}): {problem}; skipped")
        self._resync("bad_crc", length)

    def _resync(self, reason: str, bad_length: int, why: str = "") -> None:
        """Skip from _pos (where no valid record starts) to the next valid record or the end.

        ``reason``: "garbage" (no record at _pos; ``why`` says more, if given), "short" (a
        header whose record runs past the end of the file) or "bad_crc" (a framed record of
        ``bad_length`` bytes that did not check out, already reported).  The search starts
        one byte on, so a record inside a damaged one is found again; its candidates are
        found vectorised, _WINDOW bytes at a time: linear whatever the bytes.
        """
        run_start = self._base + self._pos
        i = self._pos + 1
        found = False
        while True:
            buf = self._buf
            horizon = len(buf) - 8 if self._eof else len(buf) - _LOOKAHEAD + 1
            if i < horizon:
                cand = _next_valid(buf, i, horizon)
                if cand >= 0:
                    i, found = cand, True
                else:
                    i = horizon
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
                                                   f"{run_start} skipped ({why + '; ' if why else ''}{where})")
