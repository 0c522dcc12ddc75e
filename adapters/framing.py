"""The one MAVLink framer: cuts bytes into MAVLink packets, checks them, resynchronises.

Used by the live links (:class:`MavlinkFramer`) and, for the packet inside each record,
by the tlog reader (:func:`packet_status`, :func:`header_candidates`, :func:`crc_ok`).

A packet on the wire::

    v2: 0xFD len incompat compat seq sys comp msgid(3, LE) payload crc(2) [signature(13) if incompat & 1]
    v1: 0xFE len seq sys comp msgid payload crc(2)

A *plausible header* (checked from tables, before any CRC) is one that a sender of this
dialect can produce:

- v2: incompat flags 0 or 1 (signed), a message id of the dialect, a payload of 1..255
  bytes (MAVLink 2 trims trailing zeros down to one byte; a payload longer than the one
  we know is a newer dialect's extension fields, which pymavlink decodes, so it is kept);
- v1: a message id of the dialect and a payload of 1..the message's full length
  (``unpacker.size``; MAVLink 1 carries no extension fields, pymavlink packs them all).

Resynchronisation after bad data is vectorised (numpy over the buffer: candidates are
the plausible headers, and where they are dense their CRCs are computed all at once
from prefix CRCs), so that junk costs a few ns a byte whatever the bytes.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from adapters.mav import mavlink

_V1, _V2 = 0xFE, 0xFD
_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED
_SIG_LEN = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN  # 13
_MAGIC = re.compile(rb"[\xfd\xfe]")

# packet_status statuses
OK = 0  # a whole packet of a known id whose CRC checks out
BAD_CRC = 1  # a whole packet, plausible header, of a known id, whose CRC does not check out
UNKNOWN_ID = 2  # a well-formed header (magic, flags) of a message id the dialect does not know
NOT_A_HEADER = 3  # no magic byte, bad incompat flags, or a length the message cannot have
SHORT = 4  # the buffer ends inside the header or the packet (a plausible header so far)

Status = tuple[int, int, int, int, int]  # (status, length, msgid, sysid, compid)
_NOT_A_HEADER: Status = (NOT_A_HEADER, 0, 0, 0, 0)
_SHORT_HEADER: Status = (SHORT, 0, 0, 0, 0)

_WALK_MIN = 256  # bytes waiting on a stream for a compiled walk to pay (with raw_ids)
_WALK_CAP = 4096  # packets a walk takes at most
_MAX_SPAN = 9 + 255  # bytes covered by a CRC before its CRC_EXTRA byte: header after the magic + payload


def _crc16_python(data: bytes | bytearray | memoryview, initial: int | None = None) -> int:
    acc = mavlink.x25crc()
    acc.crc = 0xFFFF if initial is None else initial
    acc.accumulate(bytes(data))
    return int(acc.crc)


# CRC-16/MCRF4XX (MAVLink's X.25): fastcrc's, as pymavlink uses it when installed.
_crc16: Callable[[Any, int | None], int] = mavlink.mcrf4xx or _crc16_python

# Dialect tables (pure, built at import from pymavlink's own tables).
_EXTRA: dict[int, bytes] = {msgid: bytes((t.crc_extra,)) for msgid, t in mavlink.mavlink_map.items()}
_FULL_LEN: dict[int, int] = {msgid: t.unpacker.size for msgid, t in mavlink.mavlink_map.items()}


@dataclass(frozen=True)
class _Tables:
    """numpy lookup tables of the dialect and of the CRC (int64, so that they index without a cast)."""

    known: npt.NDArray[np.bool_]  # [msgid]
    extra: npt.NDArray[np.int64]  # [msgid] CRC_EXTRA
    v1_len_ok: npt.NDArray[np.bool_]  # [msgid * 256 + payload length], msgid < 256
    crc: npt.NDArray[np.int64]  # [byte]: the CRC register step, (c >> 8) ^ crc[(c ^ byte) & 0xFF]
    crc2: npt.NDArray[np.int64]  # [16 bits]: two bytes at once, crc2[c ^ (b0 | b1 << 8)]
    zlo: npt.NDArray[np.int64]  # [k * 256 + low byte]: k zero bytes through the register
    zhi: npt.NDArray[np.int64]  # [k * 256 + high byte]
    known_extra: npt.NDArray[np.int64]  # [msgid] CRC_EXTRA, -1 for an unknown id (the compiled walks' table)


@functools.cache
def _tables() -> _Tables:
    """Built once per process, on first use."""
    size = max(mavlink.mavlink_map) + 1
    if size > 1 << 16:  # header_candidates takes a v2 id's high byte for 0
        raise RuntimeError(f"the dialect has a message id of {size - 1}, above the 65535 this framer handles")
    known = np.zeros(1 << 16, dtype=bool)
    extra = np.zeros(1 << 16, dtype=np.int64)
    v1_len_ok = np.zeros((256, 256), dtype=bool)
    for msgid, t in mavlink.mavlink_map.items():
        known[msgid] = True
        extra[msgid] = t.crc_extra
        if msgid < 256:
            v1_len_ok[msgid, 1:min(255, t.unpacker.size) + 1] = True
    crc = np.zeros(256, dtype=np.int64)
    for b in range(256):
        c = b
        for _ in range(8):
            c = (c >> 1) ^ 0x8408 if c & 1 else c >> 1
        crc[b] = c
    words = np.arange(1 << 16, dtype=np.int64)
    first = crc[words & 0xFF]
    crc2 = (first >> 8) ^ crc[(first ^ (words >> 8)) & 0xFF]
    zlo = np.empty((_MAX_SPAN + 1, 256), dtype=np.int64)
    zhi = np.empty((_MAX_SPAN + 1, 256), dtype=np.int64)
    zlo[0] = np.arange(256)
    zhi[0] = zlo[0] << 8
    for k in range(_MAX_SPAN):
        zlo[k + 1] = (zlo[k] >> 8) ^ crc[zlo[k] & 0xFF]
        zhi[k + 1] = (zhi[k] >> 8) ^ crc[zhi[k] & 0xFF]
    return _Tables(known, extra, v1_len_ok.reshape(-1), crc, crc2, zlo.reshape(-1), zhi.reshape(-1),
                   np.where(known, extra, -1))


_FORMAT_ITEM = re.compile(r"(\d*)([a-zA-Z?])")


def format_items(mtype: Any) -> list[tuple[str, str]]:
    """(count, struct code) of each item of a message type's wire format (pymavlink's unpacker, after
    its byte-order mark): the one place its layout is read, by the decoders of one message and of many."""
    return _FORMAT_ITEM.findall(mtype.unpacker.format[1:])


# --------------------------------------------------------------------------- one packet

def packet_status(buf: bytes | bytearray, pos: int, *, check_crc: bool = True) -> Status:
    """``(status, length, msgid, sysid, compid)`` of the packet that would start at ``buf[pos]``.

    ``length`` is the whole packet's (header, payload, CRC, signature) once its header is
    in the buffer (0 before, and for NOT_A_HEADER); msgid/sysid/compid likewise.  The
    checks run in this order: magic and flags (NOT_A_HEADER), header cut off (SHORT),
    unknown id (UNKNOWN_ID, whatever the buffer holds after its header), length allowed
    for the id (NOT_A_HEADER), packet cut off (SHORT), CRC (BAD_CRC or OK).  The
    signature of a signed packet is not checked (pymavlink does that, given a key).
    ``check_crc=False`` stops before the CRC (OK for a whole packet): for a caller whose
    decoder checks it anyway, as pymavlink's does.
    """
    left = len(buf) - pos
    if left <= 0:
        return _SHORT_HEADER
    magic = buf[pos]
    if magic == _V2:
        if left < 3:
            return _SHORT_HEADER
        incompat = buf[pos + 2]
        if incompat & ~_SIGNED:
            return _NOT_A_HEADER
        if left < 10:
            return _SHORT_HEADER
        plen = buf[pos + 1]
        sig = _SIG_LEN if incompat else 0
        length = 12 + plen + sig
        msgid = buf[pos + 7] | buf[pos + 8] << 8 | buf[pos + 9] << 16
        sysid, compid = buf[pos + 5], buf[pos + 6]
        extra = _EXTRA.get(msgid)
        if extra is None:
            return (UNKNOWN_ID, length, msgid, sysid, compid)
        if plen == 0:
            return _NOT_A_HEADER
    elif magic == _V1:
        if left < 6:
            return _SHORT_HEADER
        plen = buf[pos + 1]
        sig = 0
        length = 8 + plen
        msgid, sysid, compid = buf[pos + 5], buf[pos + 3], buf[pos + 4]
        extra = _EXTRA.get(msgid)
        if extra is None:
            return (UNKNOWN_ID, length, msgid, sysid, compid)
        if not 1 <= plen <= _FULL_LEN[msgid]:
            return _NOT_A_HEADER
    else:
        return _NOT_A_HEADER
    if left < length:
        return (SHORT, length, msgid, sysid, compid)
    if not check_crc:
        return (OK, length, msgid, sysid, compid)
    end = pos + length - sig  # just after the CRC
    crc = _crc16(extra, _crc16(memoryview(buf)[pos + 1:end - 2], None))
    if crc != buf[end - 2] | buf[end - 1] << 8:
        return (BAD_CRC, length, msgid, sysid, compid)
    return (OK, length, msgid, sysid, compid)


# --------------------------------------------------------------------------- many positions

def header_candidates(buf: bytes | bytearray, start: int, end: int, offset: int = 0) -> npt.NDArray[np.int64]:
    """Positions ``p`` in ``[start, end)``, ascending, where ``buf[p + offset]`` may start a packet.

    Exactly the ``p`` for which ``packet_status(buf, p + offset)`` is OK, BAD_CRC or SHORT:
    a magic byte with a plausible header (see the module docstring), or a magic byte whose
    header the end of ``buf`` cuts off.  No CRC is computed.  ``offset`` = 8 for tlog
    records (an 8-byte timestamp before the packet).  Costs a few ns per byte.
    """
    n = len(buf)
    lo = max(0, start + offset)
    hi = min(n, end + offset)
    if hi <= lo:
        return np.zeros(0, dtype=np.int64)
    t = _tables()
    seg = np.frombuffer(buf, dtype=np.uint8)[lo:min(n, hi + 9)]
    head = seg[:hi - lo]
    m = len(seg)
    found = []
    i1 = (head == _V1).nonzero()[0]
    if len(i1):
        if i1[-1] + 5 >= m:  # headers cut off by the end of the buffer
            found.append(i1[i1 + 5 >= m])
            i1 = i1[i1 + 5 < m]
        found.append(i1[t.v1_len_ok[(seg[i1 + 5].astype(np.int64) << 8) | seg[i1 + 1]]])
    i2 = (head == _V2).nonzero()[0]
    if len(i2):
        if i2[-1] + 9 >= m:
            tail = i2[i2 + 9 >= m]
            found.append(tail[(tail + 2 >= m) | (seg[np.minimum(tail + 2, m - 1)] <= _SIGNED)])
            i2 = i2[i2 + 9 < m]
        i2 = i2[(seg[i2 + 2] <= _SIGNED) & (seg[i2 + 1] != 0) & (seg[i2 + 9] == 0)]  # every id < 65536
        found.append(i2[t.known[(seg[i2 + 8].astype(np.int64) << 8) | seg[i2 + 7]]])
    found = [f for f in found if len(f)]
    if not found:
        return np.zeros(0, dtype=np.int64)
    if len(found) == 1:
        return found[0] + (lo - offset)
    if sum(map(len, found)) * 8 < hi - lo:  # few: sort them
        return np.sort(np.concatenate(found)) + (lo - offset)
    mask = np.zeros(hi - lo, dtype=bool)
    for f in found:
        mask[f] = True
    return mask.nonzero()[0] + (lo - offset)


def _prefix_crc(seg: npt.NDArray[np.uint8]) -> npt.NDArray[np.int64]:
    """``S[i]`` = the CRC register after ``seg[:i]`` from 0 (``S[0]`` = 0), for i in 0..len(seg).

    In blocks: the registers from 0 within every block at once (one numpy step per two
    bytes of a block), then each block's start register (one Python step per block),
    then the two combined (the register is linear: S[b + i] = Z^i(S[b]) ^ local[b, i]),
    and the odd positions one byte on from the even ones.
    """
    t = _tables()
    n = len(seg)
    block = 16 if n < 1 << 11 else 32 if n < 1 << 14 else 64 if n < 1 << 17 else 128
    rows = -(-n // block) or 1
    padded = np.zeros(rows * block, dtype=np.uint8)
    padded[:n] = seg
    words = padded.view("<u2").reshape(rows, block // 2).T.astype(np.int64)  # words[i]: bytes 2i, 2i+1 of each block
    local = np.empty((block // 2, rows), dtype=np.int64)
    c = np.zeros(rows, dtype=np.int64)
    crc2 = t.crc2
    for i in range(block // 2):
        local[i] = c
        c = crc2[c ^ words[i]]
    ends = c.tolist()  # each block's register from 0 over the whole block
    zlo_b = t.zlo[block * 256:(block + 1) * 256].tolist()
    zhi_b = t.zhi[block * 256:(block + 1) * 256].tolist()
    starts = [0] * rows
    g = 0
    for r in range(rows):
        starts[r] = g
        g = zlo_b[g & 0xFF] ^ zhi_b[g >> 8] ^ ends[r]
    st = np.array(starts, dtype=np.int64)
    k = (np.arange(0, block, 2, dtype=np.int64) * 256)[:, None]
    even = (t.zlo[k + (st & 0xFF)] ^ t.zhi[k + (st >> 8)] ^ local).T.reshape(-1)
    out = np.empty(rows * block + 1, dtype=np.int64)
    out[0:-1:2] = even
    out[1::2] = (even >> 8) ^ t.crc[(even ^ padded[0::2]) & 0xFF]
    out[-1] = g
    return out[:n + 1]


_LONGEST = 12 + 255 + _SIG_LEN  # the longest packet


def _lengths(a: npt.NDArray[np.uint8], p: npt.NDArray[np.int64]) -> tuple[Any, Any, Any]:
    """(packet length, CRC span, msgid) of the plausible headers at ``p`` (each with 10 bytes in ``a``)."""
    v2 = a[p] == _V2
    n2 = int(np.count_nonzero(v2))
    if n2 == 0:  # all MAVLink 1 (crafted junk is mostly one kind)
        span = a[p + 1].astype(np.int64) + 5  # the CRC covers a[p + 1:p + 1 + span], then CRC_EXTRA
        return span + 3, span, a[p + 5].astype(np.int64)
    msgid2 = (a[p + 9].astype(np.int64) << 16) | (a[p + 8].astype(np.int64) << 8) | a[p + 7]
    if n2 == len(p):
        span = a[p + 1].astype(np.int64) + 9
        return span + 3 + _SIG_LEN * (a[p + 2] == _SIGNED), span, msgid2
    span = a[p + 1].astype(np.int64) + np.where(v2, 9, 5)
    length = span + np.where(v2 & (a[p + 2] == _SIGNED), 3 + _SIG_LEN, 3)
    return length, span, np.where(v2, msgid2, a[p + 5])


def crc_ok(buf: bytes | bytearray, pos: npt.NDArray[np.int64]) -> npt.NDArray[np.bool_]:
    """For ascending candidate starts ``pos`` (from :func:`header_candidates`, no offset):
    whether the packet there is whole in ``buf`` and its CRC checks out (packet_status OK).

    Where the candidates are dense (crafted junk), all their CRCs come from one prefix-CRC
    pass over the buffer: a few tens of ns per byte whatever the bytes.
    """
    n = len(buf)
    pos = np.asarray(pos, dtype=np.int64)
    result = np.zeros(len(pos), dtype=bool)
    near_end = int(np.searchsorted(pos, n - 10, side="right"))  # pos[:near_end]: 10 header bytes in buf
    for j in range(near_end, len(pos)):
        result[j] = packet_status(buf, int(pos[j]))[0] == OK
    if near_end == 0:
        return result
    a = np.frombuffer(buf, dtype=np.uint8)
    p = pos[:near_end]
    length, span, msgid = _lengths(a, p)
    whole = (p + length <= n).nonzero()[0]
    if len(whole) < len(p):
        p, length, span, msgid = p[whole], length[whole], span[whole], msgid[whole]
    if len(p) == 0:
        return result
    last = p + 1 + span  # where the CRC is
    stored = a[last].astype(np.int64) | a[last + 1].astype(np.int64) << 8
    t = _tables()
    if len(p) < 80 + (int(p[-1]) - int(p[0])) // 25:  # not too dense: one C CRC call each is cheaper
        view, crc16 = memoryview(buf), _crc16
        reg = np.array([crc16(view[q:e], None) for q, e in zip((p + 1).tolist(), last.tolist(), strict=True)],
                       dtype=np.int64)
    else:
        lo = int(p[0])
        s = _prefix_crc(a[lo:int(last.max())])
        init = s[p + 1 - lo] ^ 0xFFFF
        k = span * 256
        reg = t.zlo[k + (init & 0xFF)] ^ t.zhi[k + (init >> 8)] ^ s[last - lo]
    reg = (reg >> 8) ^ t.crc[(reg ^ t.extra[msgid]) & 0xFF]  # then the CRC_EXTRA byte
    result[whole] = reg == stored
    return result


def _cut_off(buf: bytes | bytearray, pos: npt.NDArray[np.int64]) -> npt.NDArray[np.bool_]:
    """Whether the packet at each candidate ``pos`` (ascending) runs past the end of ``buf`` (SHORT)."""
    n = len(buf)
    cut = np.ones(len(pos), dtype=bool)  # a header cut off is SHORT
    near_end = int(np.searchsorted(pos, n - 10, side="right"))
    for j in range(near_end, len(pos)):
        cut[j] = packet_status(buf, int(pos[j]))[0] == SHORT
    if near_end:
        p = pos[:near_end]
        cut[:near_end] = p + _lengths(np.frombuffer(buf, dtype=np.uint8), p)[0] > n
    return cut


def next_packet(buf: bytes | bytearray, start: int, *, datagram: bool) -> int:
    """The first position at or after ``start`` where ``packet_status`` is OK (or, unless
    ``datagram``, SHORT: a stream waits there for the rest), else ``len(buf)``.

    Linear and cheap whatever the bytes: a plain search over the first few bytes, then
    :func:`header_candidates` and :func:`crc_ok` over windows that double in size (so that
    many short runs of junk in a big buffer cost no more than one long one).
    """
    n = len(buf)
    # a few bytes of junk: a plain search is cheaper than setting numpy up
    pos, limit = start, min(n, start + 48)
    for _ in range(4):
        found = _MAGIC.search(buf, pos, limit)
        if found is None:
            pos = limit
            break
        q = found.start()
        status = packet_status(buf, q)[0]
        if status == OK or (status == SHORT and not datagram):
            return q
        pos = q + 1
    width = 256
    while pos < n:
        hi = n if n - pos <= 4096 else min(n, pos + width)
        if hi - pos <= 8192 and buf.count(b"\xfd", pos, hi) + buf.count(b"\xfe", pos, hi) <= 32:
            # few magic bytes (noise): trying each is cheaper than setting numpy up
            for found in _MAGIC.finditer(buf, pos, hi):
                q = found.start()
                status = packet_status(buf, q)[0]
                if status == OK or (status == SHORT and not datagram):
                    return q
            pos = hi
            width *= 2
            continue
        cands = header_candidates(buf, pos, hi)
        if len(cands):
            good = crc_ok(buf, cands)
            if not datagram:
                good |= _cut_off(buf, cands)  # a stream waits at the first one cut off
            hits = good.nonzero()[0]
            if len(hits):
                return int(cands[hits[0]])
        pos = hi
        width *= 2
    return n


def split_datagram(data: bytes | bytearray) -> tuple[list[Status], int]:
    """The packets of a datagram that check out (CRC), without decoding them, and the number
    of bytes in none of them.

    Each item is ``(start, length, msgid, sysid, compid)``: the packet is
    ``data[start:start + length]``.  Bad data is skipped as :class:`MavlinkFramer` skips it
    (a packet of an id the dialect does not know is bad data: its CRC cannot be checked).
    """
    packets: list[Status] = []
    pos, n, junk = 0, len(data), 0
    while pos < n:
        status, length, msgid, sysid, compid = packet_status(data, pos)
        if status == OK:
            inside = _inside_signature(data, pos, length) if data[pos] == _V2 and data[pos + 2] & _SIGNED else 0
            if not inside:  # (a cut signature must not swallow the packet that starts inside it)
                packets.append((pos, length, msgid, sysid, compid))
                pos += length
                continue
            nxt = inside
        else:
            nxt = next_packet(data, pos + 1, datagram=True)
        junk += nxt - pos
        pos = nxt
    return packets, junk


# --------------------------------------------------------------------------- the live framer

def _inside_signature(buf: bytes | bytearray, pos: int, length: int) -> int | None:
    """Where a valid packet starts inside the 13-byte signature of the signed packet at ``pos``
    (of ``length`` bytes), or 0 if none does; None if one might, once more bytes are in (a
    plausible header, whole, of a packet cut off by the end of the buffer).  A header itself cut
    off by the end of the buffer does not make it wait: a signed packet alone in a read is
    delivered at once (a cut signature there costs the packet after it, as it would have)."""
    end = pos + length
    q = pos + length - _SIG_LEN
    while True:
        q = _next_magic(buf, q, end)
        if q < 0:
            return 0
        status, inner = packet_status(buf, q)[:2]
        if status == OK:
            return q
        if status == SHORT and inner:
            return None
        q += 1


def _next_magic(buf: bytes | bytearray, start: int, end: int) -> int:
    v2, v1 = buf.find(b"\xfd", start, end), buf.find(b"\xfe", start, end)
    return v1 if v2 < 0 else v2 if v1 < 0 else min(v1, v2)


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

    The next packet after bad data is the first position whose :func:`packet_status` is
    OK (or, on a stream, SHORT: it waits for the rest): :func:`next_packet`, which costs
    a few ns to a few tens of ns per junk byte, whatever the bytes.
    """

    def __init__(self, report: Callable[[str, str], None], raw_ids: frozenset[int] = frozenset()) -> None:
        self._mav = mavlink.MAVLink(None)
        self._report = report
        self._raw_ids = raw_ids
        self._buf = bytearray()
        self._in_bad_run = False
        self._walk: Any = None  # with raw_ids, a stream's runs of clean packets are walked compiled
        if raw_ids:
            from adapters import udp_batch  # numba: loaded only by the run loop's links

            t = _tables()
            self._walk = (udp_batch.walk, t.known_extra, t.crc)
            udp_batch.ready()

    def feed(self, data: bytes, *, datagram: bool = False) -> list[Any]:
        """Decode what ``data`` completes.  A ``datagram`` holds whole packets (UDP):
        whatever it leaves incomplete is a truncated packet, not the start of one.

        An unsigned MAVLink 2 packet of one of the ``raw_ids`` comes undecoded, as its ``bytes``
        (its CRC checked here): the live run loop decodes those in blocks, as arrays (issue 11).
        Every other packet comes as pymavlink's message."""
        buf = self._buf
        buf += data
        msgs: list[Any] = []
        raw_ids = self._raw_ids
        walk = None if datagram else self._walk
        pos, n = 0, len(buf)
        while pos < n:
            if walk is not None and n - pos >= _WALK_MIN:
                # A run of clean packets (whole, unsigned MAVLink 2, known ids, good CRCs), found by compiled
                # code: each is what the loop below makes of it; it goes on with the first that is not.
                view = np.frombuffer(buf, dtype=np.uint8)
                cols, k, stop = walk[0](view, pos, n, walk[1], walk[2], _WALK_CAP)
                del view  # the buffer is resized below: no view of it may remain
                if k:
                    self._in_bad_run = False
                    for start, length, msgid in zip(cols[0].tolist(), cols[1].tolist(), cols[2].tolist(),
                                                    strict=True):
                        frame = buf[start:start + length]
                        if msgid in raw_ids:
                            msgs.append(bytes(frame))
                            continue
                        msg = self._decode(frame)
                        if msg is None:  # (its CRC was good): the loop below judges it, as ever
                            stop = start
                            break
                        msgs.append(msg)
                    pos = stop
                    continue
            # pymavlink's decode checks the CRC as packet_status would: not twice on the fast path
            status, length, msgid, _sysid, _compid = packet_status(buf, pos, check_crc=False)
            if status == OK and msgid in raw_ids and buf[pos] == _V2 and not buf[pos + 2]:
                status = packet_status(buf, pos)[0]  # the CRC, which no decode checks here
                if status == OK:
                    self._in_bad_run = False
                    msgs.append(bytes(buf[pos:pos + length]))
                    pos += length
                    continue
                self._fault_at(buf, pos, status, length, msgid)
            elif status == OK:
                msg = self._decode(buf[pos:pos + length])
                if msg is not None and buf[pos + 2] & _SIGNED and buf[pos] == _V2:
                    inside = _inside_signature(buf, pos, length)
                    if inside is None and not datagram:
                        break  # a packet may start inside its signature: wait for the rest to tell
                    if inside:  # the signature (no CRC covers it) was cut off: it must not swallow that packet
                        self._fault("link_garbage", f"a signed {msg.get_type()} whose signature is cut off (a "
                                    "valid packet starts inside it); dropped")
                        pos = inside
                        continue
                if msg is not None:
                    self._in_bad_run = False
                    msgs.append(msg)
                    pos += length
                    continue
            elif status == SHORT and not datagram:
                break  # wait for the rest
            else:
                self._fault_at(buf, pos, status, length, msgid)
            pos = next_packet(buf, pos + 1, datagram=datagram)
        del buf[:pos]
        if datagram:
            self._in_bad_run = False
        return msgs

    def _decode(self, frame: bytearray) -> Any | None:
        try:
            return self._mav.decode(frame)
        except Exception as exc:  # untrusted bytes: any failure to decode them is bad data
            self._fault("bad_crc", f"bad MAVLink packet: {exc}")
            return None

    def _fault_at(self, buf: bytearray, pos: int, status: int, length: int, msgid: int) -> None:
        if self._in_bad_run:
            return
        if status == SHORT:
            self._fault("link_garbage", f"a truncated MAVLink packet ({len(buf) - pos} of {length or '?'} bytes)")
        elif status == UNKNOWN_ID:
            self._fault("link_unknown_message",
                        f"MAVLink message id {msgid} is not in the dialect (its CRC cannot be checked)")
        elif status == BAD_CRC:
            name = mavlink.mavlink_map[msgid].msgname
            self._fault("bad_crc", f"bad MAVLink packet: invalid CRC in a {length}-byte {name} (id {msgid})")
        elif buf[pos] in (_V1, _V2):
            if buf[pos] == _V2 and buf[pos + 2] & ~_SIGNED:
                self._fault("bad_crc", f"bad MAVLink packet: unknown incompat_flags 0x{buf[pos + 2]:02x}")
            else:
                msgid = buf[pos + 5] if buf[pos] == _V1 else buf[pos + 7] | buf[pos + 8] << 8 | buf[pos + 9] << 16
                self._fault("bad_crc", f"bad MAVLink packet: a payload of {buf[pos + 1]} bytes, which a "
                                       f"{mavlink.mavlink_map[msgid].msgname} (id {msgid}) cannot have")
        else:
            found = _MAGIC.search(buf, pos)
            run = (len(buf) if found is None else found.start()) - pos
            self._fault("link_garbage", f"{run} bytes that are not MAVLink")

    def _fault(self, kind: str, problem: str) -> None:
        if not self._in_bad_run:
            self._in_bad_run = True
            self._report(kind, problem)
