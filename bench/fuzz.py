"""Seeded fuzz run of hostile and damaged input: tlogs and live links (issue 7).

    python bench/fuzz.py [--packets 1000000] [--seed 0] [--events-per-kind 5] [--only KIND]
                         [--repro-dir DIR] [--findings FILE] [--save-json FILE]
                         [--write [--before FILE]] [--tree LABEL]

The clean base is the canned logs (``adapters/demo/seed4.tlog``, ``sitl_fixtures/logs/busy.tlog``),
read with :class:`adapters.tlog.TlogReader` (``want_ids=None``) into their records.  Each input is
a slice of a base (or a whole base), mutated by one *kind* (``KINDS``), from a ``random.Random``
seeded by ``(seed, kind, input index)``: the same seed gives the same inputs and the same table
(but the times).  ``--packets`` valid packets in all: 80 % for the tlog kinds, 20 % for the live
ones, shared equally.

Two classes of mutation:

* **preserving**: the valid records stay byte for byte intact; only bytes are added around them
  (random bytes, runs of 0xFD/0xFE, near-valid headers with a bad CRC, fake headers of unknown ids
  whose length covers the next record, valid packets of unrelated systems, copies of records and
  records of unknown ids stamped 10 s to 20 years away from their neighbours (also as the first or
  last record), crafted headers that claim 255-byte payloads, cut-off copies, a garbage prefix,
  stray bytes at the end, a garbage run before most records, another log concatenated behind a
  time gap).  Judge: the reader yields exactly the clean records, with the segment numbers it gives
  them in the clean file (*lost*: clean records not so yielded; *misplaced*: valid packets yielded
  where they do not belong; *phantoms*: records made of junk, an unknown id or a CRC-16 that checks
  by chance, counted but no failure), and on the first ``--events-per-kind`` inputs the replay's
  events (all but the summary, :func:`adapters.runner.replay` with the base's config) equal the
  clean file's.
* **destructive**: valid records themselves are damaged (bit flips, dropped bytes, records cut
  short, overwritten bytes, a timestamp bit flipped).  Judge: every record *not* damaged is still
  yielded, and the replay's events equal those of the clean file without the damaged records (one
  bad record costs that record, nothing more).

Live kinds send the same junk (and valid packets of other systems from 64 other sockets, and
forged HEARTBEATs from broadcast ids, gcs's own ids and non-autopilots) as UDP datagrams, and as a
stream cut into random chunks over TCP and over a serial link (a pseudo-terminal), to a real
:class:`adapters.links.MavlinkLink` (``udpin`` / ``tcpin`` on loopback, ``serial:``), paced so that the socket buffers never overflow (the
sender waits for the link to deliver what it has sent; kernel drops of the link's UDP socket are
read from ``/proc/net/udp`` and reported apart).  Judge: every valid packet sent (preserving) or
not damaged (destructive) is delivered, byte for byte; the link's thread is alive at the end and
logged no unexpected error; and a sniffer on the sending sockets finds nothing sent to system 0,
component 0, gcs's own ids, or a (system, component) not heard as an autopilot.

Every input runs in a worker process behind a watchdog: an exception or a dead worker is a
*crash*; a tlog read that takes longer than ``5 s + 2 s/MiB`` (the clean logs read at ~0.15 s/MiB)
or a live input that does not finish in ``30 s`` is a *hang* (the worker is killed and restarted).
With ``--repro-dir`` the first failing input of each kind is saved there (and, for tlogs, a minimal
one: one mutation on a 30-record slice), with a line per failing kind in ``--findings``.
``--write`` replaces docs/fuzz.md with the command, the machine and the table (and, with
``--before``, the failing rows of a run saved with ``--save-json`` on the code before the fixes).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import io
import json
import logging
import math
import multiprocessing
import multiprocessing.connection
import os
import random
import select
import socket
import struct
import sys
import tempfile
import threading
import time
import traceback
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from adapters.clock import WallClock  # noqa: E402
from adapters.demo import SEED4_CONFIG, SEED4_TLOG  # noqa: E402
from adapters.framing import MavlinkFramer  # noqa: E402
from adapters.links import LinkPacket, MavlinkLink  # noqa: E402
from adapters.mav import mavlink  # noqa: E402
from adapters.output import JsonLinesSink  # noqa: E402
from adapters.runner import replay  # noqa: E402
from adapters.tlog import TlogReader  # noqa: E402
from gcs.config import load_config  # noqa: E402
from gcs.counters import Counters  # noqa: E402
from gcs.errors import LogFileError  # noqa: E402
from gcs.vehicles import is_vehicle_heartbeat  # noqa: E402

DOC = ROOT / "docs" / "fuzz.md"
BUSY_TLOG = ROOT / "sitl_fixtures" / "logs" / "busy.tlog"
BUSY_CONFIG = ROOT / "sitl_fixtures" / "scenarios" / "busy.gcs.toml"

_TS = struct.Struct(">Q")
_MIN_US = 946_684_800_000_000  # 2000-01-01: the reader's plausible range
_MAX_US = 4_102_444_800_000_000  # 2100-01-01
_HOUR_US = 3_600_000_000
_YEAR_US = 365 * 86_400_000_000
_KNOWN = sorted(mavlink.mavlink_map)
_UNKNOWN_V1 = [i for i in range(256) if i not in mavlink.mavlink_map]
_FOREIGN_SYSIDS = range(200, 251)  # systems in neither canned log
TLOG_SLACK_S, TLOG_S_PER_MIB = 5.0, 2.0  # a tlog read slower than this is a hang
LIVE_TIMEOUT_S = 30.0
EVENTS_TIMEOUT_S = 300.0
LIVE_SHARE = 0.2  # of --packets, for the live kinds
CLEAN_S_PER_BYTE = 0.0  # the reader's time per byte of a clean log, measured at the start of a run
MAX_RECORDS: int | None = None  # a cap on the records of an input (run(max_records=...), for a quick run)


# --------------------------------------------------------------------------- bases

@dataclass(frozen=True)
class Base:
    """A clean log: its records (8-byte timestamp + packet, as stored) and its gcs config."""

    name: str
    records: tuple[bytes, ...]
    config_text: str


def load_base(name: str, tlog: Path, config: Path) -> Base:
    with TlogReader(tlog, Counters(), want_ids=None) as reader:
        records = tuple(_TS.pack(round(r.time_s * 1e6)) + r.packet for r in reader)
    if b"".join(records) != tlog.read_bytes():
        raise RuntimeError(f"{tlog}: the reader's records do not rebuild the file; not a clean base")
    return Base(name, records, config.read_text())


def load_bases() -> tuple[Base, ...]:
    return (load_base("seed4", SEED4_TLOG, SEED4_CONFIG), load_base("busy", BUSY_TLOG, BUSY_CONFIG))


def ts_of(record: bytes) -> int:
    return int(_TS.unpack_from(record)[0])


def restamp(record: bytes, ts_us: int) -> bytes:
    return _TS.pack(ts_us) + record[8:]


# --------------------------------------------------------------------------- junk generators

def far_ts(rng: random.Random, near_us: int) -> int:
    """A timestamp 10 s .. 20 years away from ``near_us`` (either way), inside 2000..2100."""
    for _ in range(100):
        jump = int(math.exp(rng.uniform(math.log(10e6), math.log(20 * _YEAR_US))))
        ts = near_us + (jump if rng.random() < 0.5 else -jump)
        if _MIN_US < ts < _MAX_US:
            return ts
    return near_us + _HOUR_US


def near_ts(rng: random.Random, near_us: int) -> int:
    return near_us + rng.randint(-50_000, 50_000)


def j_random(rng: random.Random) -> bytes:
    return rng.randbytes(rng.choice((rng.randint(1, 16), rng.randint(1, 512))))


def j_magic(rng: random.Random, lo: int = 16, hi: int = 4096) -> bytes:
    n = rng.randint(lo, hi)
    style = rng.randrange(4)
    if style == 0:
        return b"\xfd" * n
    if style == 1:
        return b"\xfe" * n
    if style == 2:
        return b"\xfd\xfe" * (n // 2)
    return bytes(rng.choice((0xFD, 0xFE)) for _ in range(n))


def j_near_packet(rng: random.Random) -> bytes:
    """A MAVLink packet of a known id with a plausible header and a wrong CRC (or a length that
    runs past its bytes)."""
    msgid = rng.choice(_KNOWN)
    mlen = rng.randint(0, 255) if rng.random() < 0.3 else rng.randint(1, 60)
    body_len = mlen if rng.random() < 0.7 else rng.randint(0, mlen)
    payload = rng.randbytes(body_len)
    crc = rng.randbytes(2)
    if msgid < 256 and rng.random() < 0.3:
        return bytes((0xFE, mlen, rng.randrange(256), rng.randrange(256), rng.randrange(256), msgid)) + payload + crc
    head = bytes((0xFD, mlen, 0, 0, rng.randrange(256), rng.randrange(256), rng.randrange(256),
                  msgid & 0xFF, msgid >> 8 & 0xFF, msgid >> 16))
    packet = head + payload + crc
    if body_len == mlen:  # make sure the CRC is wrong
        extra = bytes((mavlink.mavlink_map[msgid].crc_extra,))
        acc = mavlink.x25crc(packet[1:-2])
        acc.accumulate(extra)
        good = acc.crc.to_bytes(2, "little")
        if packet[-2:] == good:
            packet = packet[:-2] + bytes((good[0] ^ 1, good[1]))
    return packet


def fake_header(rng: random.Random, covered: int) -> bytes:
    """A v2 (or v1, or signed v2) packet header of an unknown message id whose length makes the
    frame end exactly ``covered`` bytes after the header (so that it swallows what follows)."""
    mlen = covered - 2
    if not 0 <= mlen <= 255:
        mlen = rng.randint(0, 255)
    if rng.random() < 0.25:
        return bytes((0xFE, mlen, rng.randrange(256), rng.randrange(256), rng.randrange(256),
                      rng.choice(_UNKNOWN_V1)))
    while True:
        msgid = rng.randrange(1 << 24)
        if msgid not in mavlink.mavlink_map:
            break
    incompat = 0
    if rng.random() < 0.25 and 0 <= covered - 2 - 13 <= 255:  # signed: the 13-byte signature covers more
        incompat, mlen = mavlink.MAVLINK_IFLAG_SIGNED, covered - 2 - 13
    return bytes((0xFD, mlen, incompat, 0, rng.randrange(256), rng.randrange(256), rng.randrange(256),
                  msgid & 0xFF, msgid >> 8 & 0xFF, msgid >> 16))


def unknown_packet(rng: random.Random) -> bytes:
    """A whole, well-formed v2 packet of an unknown message id (no CRC can check it)."""
    while True:
        msgid = rng.randrange(1 << 24)
        if msgid not in mavlink.mavlink_map:
            break
    mlen = rng.randint(0, 40)
    return bytes((0xFD, mlen, 0, 0, rng.randrange(256), rng.randrange(256), rng.randrange(256),
                  msgid & 0xFF, msgid >> 8 & 0xFF, msgid >> 16)) + rng.randbytes(mlen + 2)


def crafted_headers(rng: random.Random, n_bytes: int, ts_us: int | None) -> bytes:
    """Back-to-back headers of known ids claiming the longest payload (each one's CRC must be
    computed over ~265 bytes to refute it), each behind a plausible timestamp for a tlog."""
    units = []
    for _ in range(64):
        msgid = rng.choice(_KNOWN)
        head = (bytes((0xFE, 255, rng.randrange(256), rng.randint(150, 199), 1, msgid)) if msgid < 256 and rng.random() < 0.3 else
                bytes((0xFD, 255, 0, 0, rng.randrange(256), rng.randint(150, 199), 1,
                       msgid & 0xFF, msgid >> 8 & 0xFF, msgid >> 16)))
        units.append(head if ts_us is None else _TS.pack(ts_us + rng.randint(0, 1000)) + head)
    out = bytearray()
    while len(out) < n_bytes:
        out += rng.choice(units)
    return bytes(out)


def sign(packet: bytes, rng: random.Random) -> bytes:
    """``packet`` (MAVLink 2) as a signed one: the incompat flag set, the CRC made again, and a
    13-byte signature block (link id, timestamp, signature: random, as from a key gcs does not
    have; gcs without a key takes them as they are)."""
    if packet[0] != 0xFD:
        return packet
    msgid = packet[7] | packet[8] << 8 | packet[9] << 16
    body = bytearray(packet[:-2])
    body[2] |= mavlink.MAVLINK_IFLAG_SIGNED
    acc = mavlink.x25crc(bytes(body[1:]))
    acc.accumulate(bytes((mavlink.mavlink_map[msgid].crc_extra,)))
    return bytes(body) + acc.crc.to_bytes(2, "little") + rng.randbytes(13)


_V1_MAV = mavlink.MAVLink(None)
_V1_DECODER = mavlink.MAVLink(None)


def as_v1(packet: bytes, rng: random.Random) -> bytes:
    """``packet`` as MAVLink 1 (same ids, sequence and fields), half the time; ids over 255 stay v2."""
    if packet[0] != 0xFD or rng.random() < 0.5:
        return packet
    msgid = packet[7] | packet[8] << 8 | packet[9] << 16
    if msgid > 255:
        return packet
    msg = _V1_DECODER.decode(bytearray(packet))
    _V1_MAV.srcSystem, _V1_MAV.srcComponent, _V1_MAV.seq = packet[5], packet[6], packet[4]
    return bytes(msg.pack(_V1_MAV, force_mavlink1=True))


_FOREIGN_CACHE: list[bytes] = []
_FORGED_CACHE: list[bytes] = []


def forged_heartbeats() -> list[bytes]:
    """Valid HEARTBEATs a hostile peer may send: from the broadcast ids, from gcs's own ids, from
    components that are no autopilot, and of types that are no vehicle (a GCS, an ADS-B receiver)."""
    if not _FORGED_CACHE:
        kinds = ((mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA),
                 (mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_PX4),
                 (mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID),
                 (mavlink.MAV_TYPE_ADSB, mavlink.MAV_AUTOPILOT_INVALID),
                 (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_INVALID))
        for sysid, compid in ((0, 0), (0, 1), (7, 0), (255, 190), (255, 1), (201, 190), (202, 250), (203, 156)):
            mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
            for vtype, autopilot in kinds:
                _FORGED_CACHE.append(bytes(mav.heartbeat_encode(vtype, autopilot, 0, 0, 4).pack(mav)))
    return _FORGED_CACHE
_SENTINEL_MAV = mavlink.MAVLink(None, srcSystem=254, srcComponent=1)
SENTINEL = bytes(_SENTINEL_MAV.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                 .pack(_SENTINEL_MAV))  # ends a TCP input: no frame is left waiting for more bytes


def foreign_packets() -> list[bytes]:
    """Valid packets (HEARTBEAT of an autopilot, GLOBAL_POSITION_INT, ADSB_VEHICLE) of systems in
    neither base log."""
    if not _FOREIGN_CACHE:
        rng = random.Random(7)
        for sysid in _FOREIGN_SYSIDS:
            mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
            lat, lon = rng.randint(-900_000_000, 900_000_000), rng.randint(-1_800_000_000, 1_800_000_000)
            for msg in (mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                             0, 0, mavlink.MAV_STATE_ACTIVE),
                        mav.global_position_int_encode(1000, lat, lon, 100_000, 90_000, 500, 0, 0, 9000),
                        mav.adsb_vehicle_encode(0xA00000 + sysid, lat, lon, 0, 100_000, 9000, 20_000, 0,
                                                b"FUZZ", 0, 1, 0x1F, 0)):
                _FOREIGN_CACHE.append(bytes(msg.pack(mav)))
    return _FOREIGN_CACHE


# --------------------------------------------------------------------------- mutated inputs

@dataclass
class Mutated:
    """One mutated input: a tlog (``data``) or live traffic (``units``)."""

    kind: str
    index: int
    base: str
    config_text: str
    packets: int  # valid records (packets) in the input
    clean: list[bytes]  # what must come out, in order (tlog: whole records; live: packets)
    damaged: int = 0  # records (packets) damaged by a destructive kind
    data: bytes = b""  # tlog
    units: list[tuple[bytes, int]] = field(default_factory=list)  # live: (datagram or chunk, clean packets done)
    sources: list[int] = field(default_factory=list)  # live UDP: the sending socket of each unit (none: all 0)
    valid: set[bytes] = field(default_factory=set)  # every valid packet in the input (clean or not)
    junk_bytes: int = 0

    @property
    def nbytes(self) -> int:
        return len(self.data) if self.data else sum(len(u) for u, _ in self.units)


Gen = Callable[[random.Random, Base, list[bytes], int], tuple[bytes, list[bytes], int]]


def _slice(rng: random.Random, base: Base, lo: int, hi: int | None) -> list[bytes]:
    n = len(base.records)
    if hi is None:
        return list(base.records)
    size = min(n, rng.randint(lo, hi))
    start = rng.randrange(n - size + 1)
    return list(base.records[start:start + size])


def _n_ops(rng: random.Random, n: int, ops: int | None) -> int:
    if ops is not None:
        return ops
    return max(1, int(n * rng.choice((0.0005, 0.005, 0.02, 0.05))))


def _gaps(rng: random.Random, n: int, k: int, inner: bool = False, spaced: bool = False) -> list[int]:
    """``k`` distinct gaps (0 = before the first record, n = after the last), sorted."""
    if spaced:  # far-jump records: never adjacent, never first or last
        slots = range(2, n - 1, 4)
        return sorted(rng.sample(slots, min(k, len(slots)))) if len(slots) else []
    pool = range(1, n) if inner else range(n + 1)
    return sorted(rng.sample(pool, min(k, len(pool))))


def _insert(records: list[bytes], inserts: dict[int, bytes]) -> bytes:
    parts: list[bytes] = []
    for i, rec in enumerate(records):
        junk = inserts.get(i)
        if junk:
            parts.append(junk)
        parts.append(rec)
    tail = inserts.get(len(records))
    if tail:
        parts.append(tail)
    return b"".join(parts)


def _neighbour_ts(records: list[bytes], gap: int) -> int:
    return ts_of(records[min(gap, len(records) - 1)])


def tlog_junk(what: str, rng: random.Random, records: list[bytes], gap: int) -> bytes:
    """Garbage to insert before ``records[gap]`` (timestamps plausible for that place)."""
    t_us = _neighbour_ts(records, gap)
    nxt = records[gap] if gap < len(records) else b""
    if what == "random_bytes":
        return j_random(rng)
    if what == "magic_runs":
        return j_magic(rng)
    if what == "near_headers":
        return _TS.pack(near_ts(rng, t_us)) + j_near_packet(rng)
    if what == "fake_unknown":
        covered = len(nxt) if rng.random() < 0.7 or gap + 1 >= len(records) else len(nxt) + len(records[gap + 1])
        return _TS.pack(near_ts(rng, t_us)) + fake_header(rng, covered)
    if what == "truncated_copy":
        src = records[min(gap, len(records) - 1) if rng.random() < 0.5 else max(gap - 1, 0)]
        return src[:rng.randint(1, len(src) - 1)]
    if what == "foreign_far":
        return _TS.pack(far_ts(rng, t_us)) + rng.choice(foreign_packets())
    if what == "far_copy":
        src = records[gap]
        return restamp(src, far_ts(rng, t_us))
    if what == "unknown_far":
        return _TS.pack(far_ts(rng, t_us)) + unknown_packet(rng)
    if what == "crafted_resync":
        return crafted_headers(rng, rng.randint(64 * 1024, 512 * 1024), t_us)
    raise ValueError(what)


_SIMPLE_JUNK = ("random_bytes", "magic_runs", "near_headers", "fake_unknown", "truncated_copy")


def gen_insert(what: str) -> Gen:
    def gen(rng: random.Random, base: Base, records: list[bytes], ops: int) -> tuple[bytes, list[bytes], int]:
        far = what in ("foreign_far", "far_copy", "unknown_far")
        inserts: dict[int, bytes] = {}
        if what == "crafted_resync":
            ops = min(ops, 4)
        for gap in _gaps(rng, len(records), ops, inner=far, spaced=far):
            inserts[gap] = tlog_junk(rng.choice(_SIMPLE_JUNK) if what == "mixed" else what, rng, records, gap)
        return _insert(records, inserts), records, 0
    return gen


def gen_mixed(rng: random.Random, base: Base, records: list[bytes], ops: int) -> tuple[bytes, list[bytes], int]:
    inserts: dict[int, bytes] = {}
    gaps = _gaps(rng, len(records), ops, inner=True)
    for gap in gaps:
        what = rng.choice((*_SIMPLE_JUNK, "foreign_far", "far_copy", "unknown_far"))
        if what in ("foreign_far", "far_copy", "unknown_far") and (gap - 1 in inserts or gap + 1 in gaps or gap < 2
                                                     or gap > len(records) - 2):
            what = "random_bytes"  # far jumps stay isolated between clean records
        inserts[gap] = tlog_junk(what, rng, records, gap)
    return _insert(records, inserts), records, 0


def gen_far_edge(first: bool) -> Gen:
    def gen(rng: random.Random, base: Base, records: list[bytes], ops: int) -> tuple[bytes, list[bytes], int]:
        edge = records[0] if first else records[-1]
        bad = _TS.pack(far_ts(rng, ts_of(edge))) + rng.choice(foreign_packets())
        return (bad + b"".join(records)) if first else (b"".join(records) + bad), records, 0
    return gen


def gen_dense(rng: random.Random, base: Base, records: list[bytes], ops: int) -> tuple[bytes, list[bytes], int]:
    """1..16 random bytes before many records (a stray byte after every packet, as a bad serial
    link may leave): garbage runs by the ten thousand."""
    share = rng.choice((0.1, 0.5, 1.0, 1.0))
    nb = rng.choice((1, 2, 16))
    parts: list[bytes] = []
    for rec in records:
        if rng.random() < share:
            parts.append(rng.randbytes(rng.randint(1, nb)))
        parts.append(rec)
    return b"".join(parts), records, 0


def gen_prefix(rng: random.Random, base: Base, records: list[bytes], ops: int) -> tuple[bytes, list[bytes], int]:
    n = rng.choice((rng.randint(1, 4096), rng.randint(4096, 65536)))
    junk = rng.randbytes(n) if rng.random() < 0.7 else j_magic(rng, n, n)
    return junk + b"".join(records), records, 0


def gen_stray_tail(rng: random.Random, base: Base, records: list[bytes], ops: int) -> tuple[bytes, list[bytes], int]:
    return b"".join(records) + rng.randbytes(rng.randint(1, 16)), records, 0


def gen_concat(rng: random.Random, base: Base, records: list[bytes], ops: int) -> tuple[bytes, list[bytes], int]:
    """The slice, then a slice of a canned log restamped to start 1 h .. 2 years after (or before)
    the slice's end, with (half the time) garbage at the junction."""
    other = _BASES[rng.randrange(len(_BASES))]
    second = _slice(rng, other, 200, 4000)
    gap_us = int(math.exp(rng.uniform(math.log(_HOUR_US), math.log(2 * _YEAR_US))))
    if rng.random() < 0.5:  # after the slice
        start_us = ts_of(records[-1]) + gap_us
    else:  # wholly before it
        start_us = ts_of(records[0]) - gap_us - (ts_of(second[-1]) - ts_of(second[0]))
    shift = start_us - ts_of(second[0])
    second = [restamp(r, ts_of(r) + shift) for r in second]
    junk = tlog_junk(rng.choice(_SIMPLE_JUNK), rng, second, 0) if rng.random() < 0.5 else b""
    both = records + second
    return b"".join(records) + junk + b"".join(second), both, 0


def gen_magic_flood(rng: random.Random, base: Base, records: list[bytes], ops: int) -> tuple[bytes, list[bytes], int]:
    gap = rng.randrange(1, len(records))
    run = bytes((rng.choice((0xFD, 0xFE)),)) * rng.randint(256 * 1024, 1024 * 1024)
    return _insert(records, {gap: run}), records, 0


def _damage(what: str, rng: random.Random, rec: bytes, tlog: bool) -> bytes:
    """``rec`` damaged (never left as it was: flips that cancel out are drawn again)."""
    while True:
        out = _damage_once(what, rng, rec, tlog)
        if out != rec:
            return out


def _damage_once(what: str, rng: random.Random, rec: bytes, tlog: bool) -> bytes:
    lo = 8 if tlog else 0
    b = bytearray(rec)
    if what == "bitflip":
        for _ in range(rng.randint(1, 3)):
            i = rng.randrange(lo, len(b))
            b[i] ^= 1 << rng.randrange(8)
    elif what == "byte_drop":
        for _ in range(min(rng.randint(1, 3), len(b) - 1)):
            del b[rng.randrange(len(b))]
    elif what == "truncate":
        del b[rng.randint(1, len(b) - 1):]
    elif what == "overwrite":
        for _ in range(rng.randint(1, 4)):
            i = rng.randrange(lo, len(b))
            b[i] = (b[i] + rng.randint(1, 255)) % 256
    elif what == "ts_flip":
        ts = ts_of(rec) ^ (1 << rng.randint(24, 49))
        b[:8] = _TS.pack(ts)
    else:
        raise ValueError(what)
    return bytes(b)


def gen_damage(what: str) -> Gen:
    def gen(rng: random.Random, base: Base, records: list[bytes], ops: int) -> tuple[bytes, list[bytes], int]:
        n = len(records)
        if what == "ts_flip":
            hit = set(_gaps(rng, n, ops, spaced=True))
        else:
            hit = set(rng.sample(range(n), min(ops, n)))
        out = [_damage(what, rng, r, True) if i in hit else r for i, r in enumerate(records)]
        clean = [r for i, r in enumerate(records) if i not in hit]
        return b"".join(out), clean, len(hit)
    return gen


# --------------------------------------------------------------------------- live traffic

def live_junk(what: str, rng: random.Random, packets: list[bytes], i: int) -> bytes:
    nxt = packets[i] if i < len(packets) else b""
    if what == "random_bytes":
        return j_random(rng)
    if what == "magic_runs":
        return j_magic(rng, 16, 2048)
    if what == "near_headers":
        return j_near_packet(rng)
    if what == "fake_unknown":
        return fake_header(rng, len(nxt))
    if what == "truncated_copy":
        src = packets[min(i, len(packets) - 1)]
        return src[:rng.randint(1, len(src) - 1)]
    if what == "crafted_headers":
        return crafted_headers(rng, rng.randint(1024, 32 * 1024), None)
    raise ValueError(what)


def make_live(kind: Kind, rng: random.Random, base: Base, records: list[bytes], ops: int,
              udp: bool) -> tuple[list[tuple[bytes, int]], list[int], list[bytes], set[bytes], int, int]:
    """(units, their sources, clean packets, every valid packet, damaged, junk bytes) of one live input.

    UDP: a datagram per packet, junk as datagrams of its own or glued before the packet (a fake
    header always glued: it must cover the packet).  TCP: one stream, cut into chunks of 1..4096
    bytes, then 300 zero bytes and a sentinel HEARTBEAT so that no frame is left waiting."""
    packets = [r[8:] for r in records]
    n = len(packets)
    what = kind.what
    junk_at: dict[int, bytes] = {}
    hit: set[int] = set()
    if kind.preserving:
        for gap in _gaps(rng, n, min(ops, 12) if what in ("magic_flood", "crafted_headers") else ops):
            if what == "magic_flood":
                junk_at[gap] = bytes((rng.choice((0xFD, 0xFE)),)) * 65_000
            elif what == "forged_heartbeats":
                junk_at[gap] = rng.choice(forged_heartbeats())
            elif what == "many_peers":  # a valid packet of another system, or junk, from another socket
                junk_at[gap] = rng.choice(foreign_packets()) if rng.random() < 0.5 else live_junk(
                    rng.choice(_SIMPLE_JUNK), rng, packets, gap)
            else:
                junk_at[gap] = live_junk(rng.choice(_SIMPLE_JUNK) if what == "mixed" else what, rng, packets, gap)
    else:
        hit = set(rng.sample(range(n), min(ops, n)))
    clean = [p for i, p in enumerate(packets) if i not in hit]
    sent = [_damage(rng.choice(("bitflip", "byte_drop", "truncate", "overwrite")), rng, p, False) if i in hit
            else p for i, p in enumerate(packets)]
    junk_bytes = sum(len(j) for j in junk_at.values())
    units: list[tuple[bytes, int]] = []
    sources: list[int] = []
    done = 0
    if udp:
        for i, p in enumerate(sent):
            junk = junk_at.get(i, b"")
            glue = what == "fake_unknown" or (what != "many_peers" and rng.random() < 0.5)
            if junk and not glue:
                units.append((junk, done))
                sources.append(rng.randint(1, 64) if what == "many_peers" else 0)
            done += i not in hit
            units.append(((junk if glue else b"") + p, done))
            sources.append(0)
        if n in junk_at:
            units.append((junk_at[n], done))
            sources.append(rng.randint(1, 64) if what == "many_peers" else 0)
    else:
        stream = bytearray()
        ends: list[int] = []  # stream offset where each clean packet ends
        for i, p in enumerate(sent):
            stream += junk_at.get(i, b"")
            stream += p
            if i not in hit:
                ends.append(len(stream))
        stream += junk_at.get(n, b"")
        stream += bytes(300) + SENTINEL
        pos, k = 0, 0
        while pos < len(stream):
            end = min(len(stream), pos + rng.choice((rng.randint(1, 64), rng.randint(1, 4096))))
            while k < len(ends) and ends[k] <= end - 300:  # decodable whatever junk is pending
                k += 1
            units.append((bytes(stream[pos:end]), k))
            pos = end
        units[-1] = (units[-1][0], len(clean))
    return (units, sources, clean, {*packets, *foreign_packets(), *forged_heartbeats(), SENTINEL}, len(hit),
            junk_bytes)


# --------------------------------------------------------------------------- kinds

@dataclass(frozen=True)
class Kind:
    name: str
    target: str  # "tlog", "udp" or "tcp"
    preserving: bool
    what: str
    doc: str
    sizes: tuple[int, int | None] = (1000, 8000)  # records per input (None: a whole base)
    gen: Gen | None = None
    variant: str = ""  # the base's packets first "signed" (MAVLink 2 signature blocks) or half "v1" (MAVLink 1)


def _tlog_kinds() -> list[Kind]:
    p, d = True, False
    return [
        Kind("random_bytes", "tlog", p, "random_bytes", "runs of 1..512 random bytes between records",
             gen=gen_insert("random_bytes")),
        Kind("magic_runs", "tlog", p, "magic_runs", "runs of 16..4096 bytes of 0xFD / 0xFE between records",
             gen=gen_insert("magic_runs")),
        Kind("near_headers", "tlog", p, "near_headers",
             "a plausible timestamp and a packet of a known id with a bad CRC or cut short",
             gen=gen_insert("near_headers")),
        Kind("fake_unknown", "tlog", p, "fake_unknown",
             "a plausible timestamp and a header of an unknown id whose length covers the next 1-2 records",
             gen=gen_insert("fake_unknown")),
        Kind("truncated_copy", "tlog", p, "truncated_copy", "a cut-off copy of a neighbouring record",
             gen=gen_insert("truncated_copy")),
        Kind("foreign_far", "tlog", p, "foreign_far",
             "a valid packet of an unrelated system stamped 10 s..20 y away from its neighbours (isolated)",
             gen=gen_insert("foreign_far")),
        Kind("far_copy", "tlog", p, "far_copy",
             "a copy of the next record stamped 10 s..20 y away from its neighbours (isolated)",
             gen=gen_insert("far_copy")),
        Kind("unknown_far", "tlog", p, "unknown_far",
             "a whole record of an unknown id stamped 10 s..20 y away from its neighbours (isolated)",
             gen=gen_insert("unknown_far")),
        Kind("far_first", "tlog", p, "far_first",
             "a valid packet of an unrelated system stamped 10 s..20 y away, as the first record", gen=gen_far_edge(True)),
        Kind("far_last", "tlog", p, "far_last",
             "a valid packet of an unrelated system stamped 10 s..20 y away, as the last record", gen=gen_far_edge(False)),
        Kind("crafted_resync", "tlog", p, "crafted_resync",
             "64..512 KiB of plausible timestamps and headers of known ids claiming 255-byte payloads",
             gen=gen_insert("crafted_resync")),
        Kind("dense_junk", "tlog", p, "dense_junk",
             "1..16 random bytes before 10..100 % of the records of a whole log (tens of thousands of runs)",
             sizes=(0, None), gen=gen_dense),
        Kind("mixed", "tlog", p, "mixed", "all of the above, mixed in one file", gen=gen_mixed),
        Kind("signed_mixed", "tlog", p, "mixed", "signed packets (13-byte signature blocks), with the junk of mixed",
             gen=gen_mixed, variant="signed"),
        Kind("v1_mixed", "tlog", p, "mixed", "half the packets as MAVLink 1, with the junk of mixed",
             gen=gen_mixed, variant="v1"),
        Kind("prefix", "tlog", p, "prefix", "1 B..64 KiB of random bytes or magic bytes before the first record",
             gen=gen_prefix),
        Kind("stray_tail", "tlog", p, "stray_tail", "1..16 stray bytes after the last record", gen=gen_stray_tail),
        Kind("short_stray", "tlog", p, "short_stray", "a 1..3-record log followed by 1..16 stray bytes",
             sizes=(1, 3), gen=gen_stray_tail),
        Kind("concat", "tlog", p, "concat",
             "another log appended, 1 h..2 y later or earlier, with garbage at the junction half the time",
             gen=gen_concat),
        Kind("magic_flood", "tlog", p, "magic_flood", "one run of 256 KiB..1 MiB of a single magic byte",
             sizes=(0, None), gen=gen_magic_flood),
        Kind("bitflip", "tlog", d, "bitflip", "1..3 bits flipped in a record's packet", gen=gen_damage("bitflip")),
        Kind("byte_drop", "tlog", d, "byte_drop", "1..3 bytes dropped from a record", gen=gen_damage("byte_drop")),
        Kind("truncate", "tlog", d, "truncate", "a record cut short (the next one follows at once)",
             gen=gen_damage("truncate")),
        Kind("overwrite", "tlog", d, "overwrite", "1..4 bytes of a record's packet overwritten",
             gen=gen_damage("overwrite")),
        Kind("ts_flip", "tlog", d, "ts_flip", "one timestamp bit 24..49 flipped (a jump of 17 s..18 y), isolated",
             gen=gen_damage("ts_flip")),
    ]


def _live_kinds() -> list[Kind]:
    out = []
    for target in ("udp", "tcp", "serial"):
        for what, doc in (("random_bytes", "runs of 1..512 random bytes between packets"),
                          ("magic_runs", "runs of 16..2048 bytes of 0xFD / 0xFE"),
                          ("near_headers", "packets of known ids with a bad CRC or cut short"),
                          ("fake_unknown", "a header of an unknown id whose length covers the next packet"),
                          ("truncated_copy", "a cut-off copy of a neighbouring packet"),
                          ("crafted_headers", "1..32 KiB of headers of known ids claiming 255-byte payloads"),
                          ("mixed", "all of the above, mixed")):
            out.append(Kind(f"{target}_{what}", target, True, what, doc, sizes=(500, 3000)))
        out.append(Kind(f"{target}_signed_mixed", target, True, "mixed", "signed packets, with the junk of mixed",
                        sizes=(500, 3000), variant="signed"))
        out.append(Kind(f"{target}_v1_mixed", target, True, "mixed",
                        "half the packets as MAVLink 1, with the junk of mixed", sizes=(500, 3000), variant="v1"))
        out.append(Kind(f"{target}_forged_heartbeats", target, True, "forged_heartbeats",
                        "valid HEARTBEATs from broadcast ids, gcs's own ids, non-autopilot components and types",
                        sizes=(500, 3000)))
        out.append(Kind(f"{target}_damage", target, False, "damage",
                        "packets damaged: bits flipped, bytes dropped or overwritten, cut short", sizes=(500, 3000)))
    out.append(Kind("udp_magic_flood", "udp", True, "magic_flood", "65,000-byte datagrams of one magic byte",
                    sizes=(500, 2000)))
    out.append(Kind("udp_many_peers", "udp", True, "many_peers",
                    "valid packets of other systems and junk, from 64 other sockets (spoofed peers)", sizes=(500, 3000)))
    return out


KINDS: dict[str, Kind] = {k.name: k for k in (*_tlog_kinds(), *_live_kinds())}
_BASES: tuple[Base, ...] = ()


def ensure_bases() -> tuple[Base, ...]:
    """The clean bases, loaded once per process (the workers inherit them)."""
    global _BASES
    if not _BASES:
        _BASES = load_bases()
    return _BASES


def mutate(kind: Kind, seed: int, index: int, *, size: tuple[int, int | None] | None = None,
           ops: int | None = None, tag: str = "") -> Mutated:
    """Input ``index`` of ``kind``: a deterministic function of (seed, kind, index)."""
    rng = random.Random(f"{seed}:{kind.name}:{index}{tag}")
    base = _BASES[rng.randrange(len(_BASES))]
    lo, hi = size or kind.sizes
    if size is None and MAX_RECORDS is not None:
        lo, hi = min(lo, MAX_RECORDS), MAX_RECORDS if hi is None else min(hi, MAX_RECORDS)
    records = _slice(rng, base, lo, hi)
    if kind.variant == "signed":
        records = [r[:8] + sign(r[8:], rng) for r in records]
    elif kind.variant == "v1":
        records = [r[:8] + as_v1(r[8:], rng) for r in records]
    n_ops = _n_ops(rng, len(records), ops)
    m = Mutated(kind.name, index, base.name, base.config_text, len(records), [])
    if kind.target == "tlog":
        assert kind.gen is not None
        m.data, m.clean, m.damaged = kind.gen(rng, base, records, n_ops)
        m.valid = {r[8:] for r in (*records, *m.clean)} | set(foreign_packets())
        m.packets = len(m.clean) + m.damaged
        m.junk_bytes = len(m.data) - sum(len(r) for r in records) if kind.preserving else 0
        if kind.name == "concat":
            m.junk_bytes = len(m.data) - sum(len(r) for r in m.clean)
    else:
        m.units, m.sources, m.clean, m.valid, m.damaged, m.junk_bytes = make_live(kind, rng, base, records, n_ops,
                                                                       kind.target == "udp")
    return m


# --------------------------------------------------------------------------- judging

@dataclass
class Outcome:
    lost: int = 0  # clean records (packets) not delivered
    extra: int = 0  # tlog: valid packets yielded where they do not belong (a far-stamped record kept)
    phantoms: int = 0  # records (packets) made of junk: an unknown id, or a CRC-16 that checks by chance
    refused: str = ""  # the reader refused the whole file (LogFileError)
    sock_drops: int = 0  # live UDP: datagrams the kernel dropped
    link_errors: int = 0  # live: unexpected errors logged by the link (counted as crashes)
    sent: int = 0  # live: packets the link sent to the sender's sockets
    strangers: int = 0  # live: of them, addressed to a broadcast id, gcs's own ids, or no autopilot heard
    stranger_kinds: dict[tuple[int, int | None, str], int] = field(default_factory=dict)  # (sys, comp, type): n
    problems: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0


def _multiset_diff(want: Sequence[bytes], got: Sequence[bytes]) -> tuple[int, Counter[bytes]]:
    have = Counter(got)
    lost = 0
    for item in want:
        if have[item] > 0:
            have[item] -= 1
        else:
            lost += 1
    return lost, +have


def read_records(path: Path, segments: bool = False) -> tuple[list[bytes], Counters]:
    """The records the reader yields (timestamp + packet), each behind its 2-byte segment number
    if ``segments`` (the reader's count of confirmed backward gaps, where the replay restarts)."""
    counters = Counters()
    with TlogReader(path, counters, want_ids=None) as reader:
        if segments:
            out = [getattr(r, "segment", 0).to_bytes(2, "big") + _TS.pack(round(r.time_s * 1e6)) + r.packet
                   for r in reader]
        else:
            out = [_TS.pack(round(r.time_s * 1e6)) + r.packet for r in reader]
    return out, counters


def judge_tlog(m: Mutated, path: Path) -> Outcome:
    """Read the mutated file; compare with the clean records, segment numbers included (those the
    reader gives the clean records' own file)."""
    path.write_bytes(b"".join(m.clean))
    try:
        want, _ = read_records(path, segments=True)
    except LogFileError:
        want = []
    if [w[2:] for w in want] != m.clean:  # the clean file itself misread: judge the records alone
        want = [bytes(2) + r for r in m.clean]
    path.write_bytes(m.data)
    t0 = time.perf_counter()
    try:
        got, counters = read_records(path, segments=True)
    except LogFileError as exc:
        return Outcome(lost=len(m.clean), refused=str(exc), seconds=time.perf_counter() - t0)
    seconds = time.perf_counter() - t0
    lost, left = _multiset_diff(want, got)
    extra = sum(n for rec, n in left.items() if rec[10:] in m.valid)
    return Outcome(lost=lost, extra=extra, phantoms=sum(left.values()) - extra, problems=counters.as_dict(),
                   seconds=seconds)


def replay_events(path: Path, config_text: str) -> list[dict[str, Any]]:
    out = io.StringIO()
    try:
        replay(path, load_config(config_text), Counters(), [JsonLinesSink(out)])
    except LogFileError as exc:
        return [{"event": "refused", "error": str(exc)}]
    return [e for e in map(json.loads, out.getvalue().splitlines()) if e["event"] != "summary"]


def judge_events(m: Mutated, path: Path, ref_path: Path) -> str:
    """'' if the mutated file's events equal the clean records', else what differs."""
    ref_path.write_bytes(b"".join(m.clean))
    want = replay_events(ref_path, m.config_text)
    path.write_bytes(m.data)
    got = replay_events(path, m.config_text)
    if got == want:
        return ""
    first = next((i for i, (a, b) in enumerate(zip(want, got, strict=False)) if a != b), min(len(want), len(got)))
    return (f"{len(got)} events vs {len(want)} clean; first difference at #{first}: "
            f"{json.dumps(got[first]) if first < len(got) else '-'} vs {json.dumps(want[first]) if first < len(want) else '-'}")


class _ErrorCount(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.n = 0

    def emit(self, record: logging.LogRecord) -> None:
        self.n += 1


def _udp_drops(port: int) -> int:
    try:
        lines = Path("/proc/net/udp").read_text().splitlines()[1:]
    except OSError:
        return 0
    for line in lines:
        cols = line.split()
        if cols[1].endswith(f":{port:04X}"):
            return int(cols[-1])
    return 0


class Sniffer:
    """What the link sends back to the sender's sockets, decoded, and judged against the policy:
    a targeted message goes only to a (system, component) that heartbeated as an autopilot on the
    link, never to system 0 or component 0 (broadcast) or to gcs's own ids."""

    def __init__(self, datagrams: bool) -> None:
        self.datagrams = datagrams
        self.framer = MavlinkFramer(lambda kind, problem: None)
        self.sent = 0
        self.targets: Counter[tuple[int, int | None, str]] = Counter()  # (system, component, type) sent to

    def strangers(self, autopilots: set[tuple[int, int]]) -> Counter[tuple[int, int | None, str]]:
        """What was sent to a broadcast id, to gcs's own ids, or to no autopilot heard on the link."""
        heard_sys = {s for s, _ in autopilots}
        return Counter({key: n for key, n in self.targets.items()
                        if key[0] == 0 or key[1] == 0 or key[:2] == (255, 190)
                        or (key[:2] not in autopilots if key[1] is not None else key[0] not in heard_sys)})

    def drain(self, sock: Any) -> None:
        sock.setblocking(False)
        try:
            while True:
                try:
                    data = sock.recv(65536)
                except (BlockingIOError, InterruptedError):
                    return
                except OSError:
                    return
                if not data:
                    return
                for msg in self.framer.feed(data, datagram=self.datagrams):
                    self.sent += 1
                    target = getattr(msg, "target_system", None)
                    if target is None:
                        continue
                    comp = getattr(msg, "target_component", None)
                    self.targets[(int(target), None if comp is None else int(comp), msg.get_type())] += 1
        finally:
            sock.setblocking(True)
            sock.settimeout(5.0)


def _autopilots(packets: Sequence[bytes], parser: Any) -> set[tuple[int, int]]:
    out = set()
    for p in packets:
        if (len(p) > 9 and p[0] == 0xFD and p[7] == p[8] == p[9] == 0) or (len(p) > 5 and p[0] == 0xFE
                                                                             and p[5] == 0):  # a HEARTBEAT
            try:
                msg = parser.decode(bytearray(p))
            except Exception:
                continue
            if is_vehicle_heartbeat(msg.type, msg.autopilot, msg.get_srcComponent()):
                out.add((msg.get_srcSystem(), msg.get_srcComponent()))
    return out


class PtyPort:
    """The far end of a serial link: the master side of a pseudo-terminal, with the few socket
    methods the sender and the sniffer use."""

    def __init__(self) -> None:
        import tty

        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.device = os.ttyname(self._slave)
        self._blocking = True

    def sendall(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            select.select([], [self.master], [], 5.0)
            view = view[os.write(self.master, view):]

    def recv(self, size: int) -> bytes:
        if not self._blocking and not select.select([self.master], [], [], 0)[0]:
            raise BlockingIOError
        return os.read(self.master, size)

    def setblocking(self, flag: bool) -> None:
        self._blocking = flag

    def settimeout(self, timeout_s: float | None) -> None:
        self._blocking = True

    def close(self) -> None:
        """Idempotent (a closed descriptor's number may be reused at once)."""
        for fd in (self.master, self._slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self.master = self._slave = -1

    def __enter__(self) -> PtyPort:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def judge_live(m: Mutated, target: str) -> Outcome:
    delivered: list[bytes] = []
    lock = threading.Lock()

    def sink(pkt: LinkPacket) -> None:
        with lock:
            delivered.append(pkt.packet)

    errors = _ErrorCount()
    links_log = logging.getLogger("gcs.links")
    links_log.addHandler(errors)
    counters = Counters()
    pty = PtyPort() if target == "serial" else None
    url = {"udp": "udpin:127.0.0.1:0", "tcp": "tcpin:127.0.0.1:0"}.get(target) or f"serial:{pty and pty.device}:115200"
    t0 = time.perf_counter()
    link = MavlinkLink(url, sink, WallClock(), counters, heartbeat_period_s=0.5)
    alive = True
    drops = 0
    try:
        link.start()
        addr = link.local_address
        port = 0 if addr is None else int(addr[1])
        peers: dict[int, socket.socket] = {}
        tx: Any
        if pty is not None:
            tx = pty
        elif target == "udp":
            tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            tx.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        else:
            tx = socket.create_connection(("127.0.0.1", port), timeout=5.0)
        sniffer = Sniffer(target == "udp")

        def sniff() -> None:
            for sock in (tx, *peers.values()):
                sniffer.drain(sock)

        with tx, contextlib.ExitStack() as stack:
            pending = 0
            for i, (unit, done) in enumerate(m.units):
                src = m.sources[i] if m.sources else 0
                if src and src not in peers:
                    peers[src] = stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_DGRAM))
                if target == "udp":
                    (peers[src] if src else tx).sendto(unit, ("127.0.0.1", port))
                else:
                    tx.sendall(unit)
                pending += len(unit)
                if pending > 48_000 or i % 32 == 31 or i == len(m.units) - 1:
                    pending = 0
                    _wait_for(lambda done=done: len(delivered) >= done, 2.0)  # type: ignore[misc]
                    sniff()
            _wait_for(lambda: len(delivered) >= len(m.clean), 2.0)
            time.sleep(0.05)
            sniff()
            if target == "udp":
                drops = _udp_drops(port)
    finally:
        thread = link._thread
        alive = thread is not None and thread.is_alive()
        link.stop()
        links_log.removeHandler(errors)
        if pty is not None:
            pty.close()
    seconds = time.perf_counter() - t0
    with lock:
        got = list(delivered)
    lost, _ = _multiset_diff(m.clean, got)
    strangers = sniffer.strangers(_autopilots(got, mavlink.MAVLink(None)))
    return Outcome(lost=lost, phantoms=sum(1 for p in got if p not in m.valid), sock_drops=drops,
                   link_errors=errors.n + (0 if alive else 1), problems=counters.as_dict(), seconds=seconds,
                   sent=sniffer.sent, strangers=sum(strangers.values()), stranger_kinds=dict(strangers.most_common(3)))


def _wait_for(cond: Callable[[], bool], timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            return False
        time.sleep(0.0005)
    return True


# --------------------------------------------------------------------------- worker and watchdog

def _worker(conn: multiprocessing.connection.Connection, seed: int, tmp: str) -> None:
    logging.disable(logging.WARNING)  # the counters' warnings; errors still reach the link's counter
    path, ref = Path(tmp) / f"in{os.getpid()}.tlog", Path(tmp) / f"ref{os.getpid()}.tlog"
    while True:
        job = conn.recv()
        if job is None:
            return
        name, index, events = job
        kind = KINDS[name]
        stage = "mutate"
        try:
            m = mutate(kind, seed, index)
            conn.send(("size", m.nbytes, m.packets, m.damaged, m.junk_bytes))
            stage = "read"
            out = judge_tlog(m, path) if kind.target == "tlog" else judge_live(m, kind.target)
            conn.send(("read", out))
            if events and kind.target == "tlog":
                stage = "events"
                conn.send(("events", judge_events(m, path, ref)))
        except Exception:
            conn.send(("crash", stage, traceback.format_exc()))
        finally:
            with contextlib.suppress(OSError):
                path.unlink()


class Watchdog:
    """A worker process that runs one input at a time; killed and restarted when it hangs."""

    def __init__(self, seed: int, tmp: str) -> None:
        self.seed, self.tmp = seed, tmp
        self._ctx = multiprocessing.get_context("fork")
        self._proc: Any = None
        self._conn: multiprocessing.connection.Connection | None = None

    def _spawn(self) -> None:
        parent, child = self._ctx.Pipe()
        self._proc = self._ctx.Process(target=_worker, args=(child, self.seed, self.tmp), daemon=True)
        self._proc.start()
        child.close()
        self._conn = parent

    def kill(self) -> None:
        if self._proc is not None:
            self._proc.kill()
            self._proc.join()
            self._proc = None
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def stop(self) -> None:
        if self._conn is not None:
            with contextlib.suppress(OSError):
                self._conn.send(None)
            self._proc.join(5)
        self.kill()

    def run(self, kind: Kind, index: int, events: bool) -> Iterator[tuple[Any, ...]]:
        """The worker's messages for one input; ('hang', stage, seconds) or ('crash', ...) ends it."""
        if self._proc is None:
            self._spawn()
        assert self._conn is not None
        self._conn.send((kind.name, index, events))
        stages = ["size", "read"] + (["events"] if events and kind.target == "tlog" else [])
        timeout = 120.0
        for stage in stages:
            t0 = time.perf_counter()
            try:
                ready = self._conn.poll(timeout)
                msg = self._conn.recv() if ready else None
            except (EOFError, OSError):
                self.kill()
                yield ("crash", stage, "the worker process died")
                return
            if msg is None:
                self.kill()
                yield ("hang", stage, time.perf_counter() - t0)
                return
            yield msg
            if msg[0] == "crash":
                return
            if msg[0] == "size":
                timeout = (TLOG_SLACK_S + TLOG_S_PER_MIB * msg[1] / 2**20 if kind.target == "tlog"
                           else LIVE_TIMEOUT_S)
            elif msg[0] == "read":
                timeout = EVENTS_TIMEOUT_S


# --------------------------------------------------------------------------- the run

@dataclass
class Row:
    kind: Kind
    inputs: int = 0
    packets: int = 0
    damaged: int = 0
    junk_bytes: int = 0
    nbytes: int = 0
    crashes: int = 0
    hangs: int = 0
    lost: int = 0
    extra: int = 0
    phantoms: int = 0
    sent: int = 0
    strangers: int = 0
    refused: int = 0
    sock_drops: int = 0
    events_checked: int = 0
    events_differ: int = 0
    seconds: float = 0.0  # reading (tlog) or sending and delivery (live)
    wall_s: float = 0.0  # everything: mutating, reading, replays, the watchdog
    failures: list[str] = field(default_factory=list)

    def junk_us_per_byte(self) -> float | None:
        """Reading time per junk byte, beyond the clean records' (tlog kinds with 64 KiB of junk or more)."""
        if self.kind.target != "tlog" or self.junk_bytes < 65536:
            return None
        clean_s = CLEAN_S_PER_BYTE * (self.nbytes - self.junk_bytes)
        return max(0.0, self.seconds - clean_s) / self.junk_bytes * 1e6

    @property
    def ok(self) -> bool:
        return not (self.crashes or self.hangs or self.lost or self.extra or self.events_differ or self.strangers)


def _budget(packets: int, kinds: Sequence[Kind]) -> dict[str, int]:
    live = [k for k in kinds if k.target != "tlog"]
    tlog = [k for k in kinds if k.target == "tlog"]
    share_live = LIVE_SHARE if live and tlog else (1.0 if live else 0.0)
    out = {k.name: max(1, int(packets * share_live / len(live))) for k in live}
    out.update({k.name: max(1, int(packets * (1 - share_live) / len(tlog))) for k in tlog})
    return out


def run(packets: int, seed: int, events_per_kind: int, only: Sequence[str] = (),
        repro_dir: Path | None = None, findings: Path | None = None,
        progress: Callable[[str], None] | None = None, max_inputs: int = 2000,
        max_records: int | None = None, hang_s_per_mib: float = 2.0) -> list[Row]:
    """Run every kind (or ``only`` those) over about ``packets`` valid packets in all; a row per kind.

    ``max_records`` caps the records of an input; a tlog read slower than ``TLOG_SLACK_S`` +
    ``hang_s_per_mib`` s per MiB is a hang."""
    global CLEAN_S_PER_BYTE, MAX_RECORDS, TLOG_S_PER_MIB
    ensure_bases()
    MAX_RECORDS, TLOG_S_PER_MIB = max_records, hang_s_per_mib
    t0 = time.perf_counter()
    read_records(BUSY_TLOG)
    CLEAN_S_PER_BYTE = (time.perf_counter() - t0) / BUSY_TLOG.stat().st_size
    kinds = [KINDS[n] for n in only] if only else list(KINDS.values())
    budget = _budget(packets, kinds)
    rows: list[Row] = []
    tmp_root = "/dev/shm" if os.path.isdir("/dev/shm") else None
    with tempfile.TemporaryDirectory(prefix="gcs-fuzz-", dir=tmp_root) as tmp:
        dog = Watchdog(seed, tmp)
        try:
            for kind in kinds:
                row = Row(kind)
                rows.append(row)
                index = 0
                t0 = time.perf_counter()
                while row.packets < budget[kind.name] and index < max_inputs:
                    _one(dog, row, kind, seed, index, index < events_per_kind, repro_dir)
                    index += 1
                row.wall_s = time.perf_counter() - t0
                if progress is not None:
                    progress(format_row(row))
        finally:
            dog.stop()
    if repro_dir is not None:
        logging.disable(logging.WARNING)
        try:
            _minimise(rows, seed, repro_dir)
        finally:
            logging.disable(logging.NOTSET)
    if findings is not None:
        write_findings(rows, findings, repro_dir)
    return rows


def _one(dog: Watchdog, row: Row, kind: Kind, seed: int, index: int, events: bool,
         repro_dir: Path | None) -> None:
    row.inputs += 1
    problem = ""
    for msg in dog.run(kind, index, events):
        tag = msg[0]
        if tag == "size":
            row.packets += msg[2]
            row.damaged += msg[3]
            row.junk_bytes += msg[4]
            row.nbytes += msg[1]
        elif tag == "read":
            out: Outcome = msg[1]
            row.seconds += out.seconds
            row.lost += out.lost
            row.extra += out.extra
            row.phantoms += out.phantoms
            row.sent += out.sent
            row.strangers += out.strangers
            row.sock_drops += out.sock_drops
            row.refused += bool(out.refused)
            row.crashes += out.link_errors > 0
            if out.link_errors:
                problem = f"the link logged {out.link_errors} unexpected error(s) or its thread died"
            elif out.lost or out.refused:
                problem = (f"{out.lost} valid records lost" + (f" (refused: {out.refused})" if out.refused else "")
                           + f"; counters {out.problems}")
            elif out.extra:
                problem = f"{out.extra} valid packets yielded where they do not belong; counters {out.problems}"
            elif out.strangers:
                problem = (f"{out.strangers} of {out.sent} packets sent to strangers (system, component, type): "
                           f"{out.stranger_kinds}")
        elif tag == "events":
            row.events_checked += 1
            if msg[1]:
                row.events_differ += 1
                problem = problem or f"events differ from the clean records': {msg[1]}"
        elif tag == "hang":
            row.hangs += 1
            row.seconds += msg[2]
            problem = f"hang in {msg[1]} (killed after {msg[2]:.1f} s)"
        elif tag == "crash":
            row.crashes += 1
            problem = f"crash in {msg[1]}: {msg[2].strip().splitlines()[-1]}"
    if problem:
        row.failures.append(f"input {index}: {problem}")
        if repro_dir is not None and len(row.failures) == 1:
            save_repro(kind, seed, index, repro_dir)


def save_repro(kind: Kind, seed: int, index: int, repro_dir: Path, m: Mutated | None = None,
               suffix: str = "") -> Path:
    """Write the input (a tlog; live: the datagrams or the stream) and its description."""
    repro_dir.mkdir(parents=True, exist_ok=True)
    m = m or mutate(kind, seed, index)
    name = kind.name if kind.name.startswith(kind.target) else f"{kind.target}_{kind.name}"
    stem = f"{name}_s{seed}_i{index}{suffix}"
    if kind.target == "tlog":
        path = repro_dir / f"{stem}.tlog"
        path.write_bytes(m.data)
    elif kind.target == "udp":
        path = repro_dir / f"{stem}.udp"  # each datagram: 4-byte big-endian length, then its bytes
        path.write_bytes(b"".join(struct.pack(">I", len(u)) + u for u, _ in m.units))
    else:
        path = repro_dir / f"{stem}.tcp"  # the stream as sent
        path.write_bytes(b"".join(u for u, _ in m.units))
    (repro_dir / f"{stem}.clean").write_bytes(b"".join(m.clean))  # what must come out
    return path


def _minimise(rows: list[Row], seed: int, repro_dir: Path) -> None:
    """For a tlog kind that lost or added records: one mutation on a 30-record slice that does too."""
    for row in rows:
        kind = row.kind
        if (kind.target != "tlog" or not (row.lost or row.extra) or row.hangs or row.crashes
                or kind.name == "magic_flood"):
            continue
        size = (1, 3) if kind.name == "short_stray" else (30, 30)
        want_lost = row.lost > 0
        for t in range(300):
            m = mutate(kind, seed, t, size=size, ops=1, tag=":min")
            path = repro_dir / "_probe.tlog"
            out = judge_tlog(m, path)
            path.unlink()
            if out.lost if want_lost else out.extra:
                p = save_repro(kind, seed, t, repro_dir, m, suffix="_min")
                row.failures.insert(0, f"minimal: {p.name}: {len(m.clean)} clean records, {m.damaged} damaged, "
                                       f"lost {out.lost}, misplaced {out.extra}, counters {out.problems}")
                break


# --------------------------------------------------------------------------- output

HEADER = ("| kind | class | target | inputs | packets | damaged | crashes | hangs | valid records lost "
          "| misplaced | phantoms | events differ / checked | sent to strangers / sent | junk µs/B | read s | wall s |")


def format_row(r: Row) -> str:
    k = r.kind
    lost = f"{r.lost}" + (f" ({r.refused} files refused)" if r.refused else "") + (
        f" ({r.sock_drops} sock drops)" if r.sock_drops else "")
    ev = f"{r.events_differ} / {r.events_checked}" if k.target == "tlog" else "-"
    sent = "-" if k.target == "tlog" else f"{r.strangers} / {r.sent:,}"
    cost = r.junk_us_per_byte()
    junk = "-" if cost is None else f"{cost:.2f}"
    return (f"| {k.name} | {'preserving' if k.preserving else 'destructive'} | {k.target} | {r.inputs} | "
            f"{r.packets:,} | {r.damaged:,} | {r.crashes} | {r.hangs} | {lost} | {r.extra} | {r.phantoms} | {ev} | {sent} | {junk} | {r.seconds:.1f} "
            f"| {r.wall_s:.1f} |")


def table(rows: Sequence[Row]) -> str:
    lines = [HEADER, "|" + "---|" * 16]
    lines += [format_row(r) for r in rows]
    tot = Row(Kind("**total**", "", True, "", ""))
    for r in rows:
        for f in ("inputs", "packets", "damaged", "crashes", "hangs", "lost", "extra", "phantoms", "sent", "strangers",
                  "refused",
                  "sock_drops",
                  "events_checked", "events_differ", "seconds", "wall_s"):
            setattr(tot, f, getattr(tot, f) + getattr(r, f))
    lines.append(f"| **total** | | | {tot.inputs} | {tot.packets:,} | {tot.damaged:,} | {tot.crashes} | {tot.hangs} "
                 f"| {tot.lost} | {tot.extra} | {tot.phantoms} | {tot.events_differ} / {tot.events_checked} | {tot.strangers} / {tot.sent:,} | | {tot.seconds:.1f} "
                 f"| {tot.wall_s:.1f} |")
    return "\n".join(lines)


_CUT_SIGNATURE = ("Diagnosed: a signed packet whose 13-byte signature block is cut short, followed by another "
                  "packet, still has a good CRC (the CRC does not cover the signature): the framer takes it at its "
                  "full length, its signature made of the next packet's first bytes, and that packet is lost")
# What a failing kind was found to show (bench/fuzz.py's author, on the day), for docs/fuzz.md.
CAUSES = {"udp_signed_mixed": _CUT_SIGNATURE, "tcp_signed_mixed": _CUT_SIGNATURE, "serial_signed_mixed": _CUT_SIGNATURE}


def area(kind: Kind) -> str:
    """Where a failure of ``kind`` points (the code that reads those bytes)."""
    return "adapters/tlog.py (reader)" if kind.target == "tlog" else "adapters/framing.py, adapters/links.py"


def write_findings(rows: Sequence[Row], path: Path, repro_dir: Path | None) -> None:
    lines = [f"# Fuzz findings (bench/fuzz.py, {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC)", ""]
    for r in rows:
        if r.failures:
            lines.append(f"- {r.kind.target} `{r.kind.name}` [{area(r.kind)}] ({r.kind.doc}): {len(r.failures)} of {r.inputs} "
                         f"inputs fail; lost {r.lost}, misplaced {r.extra}, crashes {r.crashes}, hangs {r.hangs}, "
                         f"events differ {r.events_differ}/{r.events_checked}. {r.failures[0]}")
    if len(lines) == 2:
        lines.append("- none: every kind passed")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def kinds_doc() -> str:
    return "\n".join(f"- `{k.name}` ({k.target}, {'preserving' if k.preserving else 'destructive'}): {k.doc}"
                     for k in KINDS.values())


def tree_label() -> str:
    """The commit the harness runs on (and whether the work tree differs from it)."""
    import subprocess

    try:
        rev = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "?"
    return f"commit {rev}" + (" with uncommitted changes" if dirty else "")


_ROW_FIELDS = ("inputs", "packets", "damaged", "junk_bytes", "nbytes", "crashes", "hangs", "lost", "extra",
               "phantoms", "sent", "strangers", "refused", "sock_drops", "events_checked", "events_differ",
               "seconds", "wall_s", "failures")


def save_rows(rows: Sequence[Row], path: Path, tree: str, command: str = "", elapsed_s: float = 0.0,
              load: str = "?") -> None:
    path.write_text(json.dumps({"tree": tree, "command": command, "elapsed_s": elapsed_s, "load": load,
                                "rows": {r.kind.name: {f: getattr(r, f) for f in _ROW_FIELDS} for r in rows}},
                               indent=1))


def load_rows(path: Path) -> tuple[str, list[Row]]:
    data = json.loads(path.read_text())
    rows = []
    for name, fields in data["rows"].items():
        if name in KINDS:
            row = Row(KINDS[name])
            for f, v in fields.items():
                setattr(row, f, v)
            rows.append(row)
    return data["tree"], rows


def write_doc(rows: Sequence[Row], command: str, elapsed_s: float, load: str, tree: str,
              before: tuple[str, list[Row]] | None = None) -> None:
    sys.path.insert(0, str(ROOT / "bench"))
    from benchdoc import machine

    failing = [r for r in rows if r.failures]
    text = f"""# Fuzz run: hostile and damaged input

`bench/fuzz.py` (issue 7) is a seeded fuzz run over tlogs and live links.  How it mutates and how
it judges is in the script's docstring; in short:

- **inputs**: slices (1,000..8,000 records, or whole) of the canned logs `adapters/demo/seed4.tlog`
  and `sitl_fixtures/logs/busy.tlog`, each mutated by one kind from a `random.Random` seeded by
  (seed, kind, input): same seed, same inputs, same table (but the times);
- **preserving** kinds only add bytes around the valid records, which stay byte for byte intact:
  the reader must yield exactly the clean records, with the segment numbers it gives them in the
  clean file, and the replay's events (every event but the summary, `adapters.runner.replay` with
  the log's config) must equal the clean file's, on the first inputs of each kind;
- **destructive** kinds damage records: every record not damaged must still be read, and the
  events must equal those of the clean file without the damaged records;
- **live** kinds send the same junk to a real `MavlinkLink` over loopback UDP (`udpin`, a datagram
  per packet, junk in datagrams of its own or glued before a packet), TCP (`tcpin`, one stream cut
  into chunks of 1..4,096 bytes) and a serial link (`serial:`, pyserial on a pseudo-terminal, the
  same stream), from raw sockets or the terminal's master side, paced so that no buffer overflows:
  every valid packet (preserving) or undamaged one (destructive) must be delivered byte for byte,
  the link's thread must be alive, with no unexpected error logged, and a sniffer on the sending
  sockets must find nothing sent to system 0, component 0, gcs's own ids (255/190) or a (system,
  component) that did not heartbeat as an autopilot on the link.

Columns: *packets*: valid records (packets) in the mutated inputs; *damaged*: records damaged by a
destructive kind; *valid records lost*: clean records not delivered as they should be (for a
destructive kind: records not damaged), with files refused as "not a tlog" and UDP datagrams
dropped by the kernel (`/proc/net/udp`) counted apart; *misplaced*: valid packets delivered where
they do not belong (a far-stamped record kept, a damaged timestamp accepted): a failure;
*phantoms*: records made of junk, of an unknown id (a damaged id, or bytes that frame as one:
yielded with no message, harmless) or whose CRC-16 checks by chance (about 1 in 65,536 framed
candidates, a limit of MAVLink 1/2 without signing, not of the reader): counted, not a failure;
*events differ / checked*: inputs whose replay events differ from the clean file's, of those
compared; *sent to strangers / sent*: packets the link sent to the sender's sockets that break the
policy above, of all it sent there (heartbeats, stream requests); *junk µs/B*: reading time per
byte of junk beyond the clean records' (tlog kinds with 64 KiB of junk or more; the clean logs read
at ~0.15 µs/B); a *crash* is an exception or a dead worker process, a *hang* a tlog read slower
than {TLOG_SLACK_S:.0f} s + {TLOG_S_PER_MIB:.0f} s/MiB or a live input unfinished after {LIVE_TIMEOUT_S:.0f} s (the worker is
killed, the run goes on).

Done when every kind shows 0 crashes, 0 hangs, 0 valid records lost, 0 misplaced, 0 events
differ and 0 sent to strangers.  `tests/test_fuzz.py` runs the same harness on a smaller budget
(seed 1, 40,000 packets, inputs of at most 3,000 records, a hang from 5 s + 20 s/MiB: it judges
correctness on any machine, the bench judges speed) and asserts exactly that for every kind.

## Latest run

    {command}

Machine: {machine("pymavlink")}, shared with other jobs (load {load} at the start).  Date 2026-12-15.
Code: {tree}.  Wall time {elapsed_s:.0f} s.

{table(rows)}

{_before(before)}## Kinds

{kinds_doc()}

## What failed in this run

""" + ("\n".join(f"- `{r.kind.name}` ({r.kind.target}; {area(r.kind)}): " + "; ".join(r.failures[:2])
                   + (f".  {CAUSES[r.kind.name]}." if r.kind.name in CAUSES else "") for r in failing)
       if failing else "Nothing.") + """

Failing inputs are saved with `--repro-dir DIR` (a tlog, or the datagrams / stream sent, and the
clean records beside it as `.clean`), with a minimal one per tlog kind (one mutation on a
30-record slice) and a line per kind in `--findings FILE`.

## What it does not cover

- Timing of the live links under load: the sender waits for the link to deliver what it sent, so
  no loss comes from a full socket buffer here; loss beside 10 MB/s of junk and the framing cost
  per junk byte belong to docs/benchmarks.md (`bench/bench_framing.py`).
- How much gcs sends (heartbeats to spoofed peers, requests per system and in total): the sniffer
  judges only where it sends (the *sent* column shows the amount); the record under SIGKILL and
  SIGHUP, the auto origin, lagging vehicles: their own tests (tests/test_links_hostile.py,
  tests/test_record.py, tests/test_tracks_hostile.py).
- Damage that keeps a valid CRC: a record damaged so that it frames as another valid one (a CRC-16
  that checks by chance) is a phantom, and may carry any values; only MAVLink 2 signing rules it
  out.
- Timestamp policy at the edges of what a reader can tell: jumps under 10 s, and a far jump that
  two or more consecutive records share, are not mutated here (either reading is defensible).
"""
    DOC.write_text(text)


def _before(before: tuple[str, list[Row]] | None) -> str:
    if before is None:
        return ""
    tree, rows = before
    shown = [r for r in rows if not r.ok or r.kind.name in _COST_KINDS]
    return f"""## Before the fixes

The same harness (same seed, same inputs) on {tree}, before this issue's fixes: the kinds that
failed there (every other kind passed), and {", ".join(f"`{k}`" for k in _COST_KINDS)}, which passed
but show what junk cost then (read time; packets the link sent to 64 spoofed peers):

{table(shown)}

"""


_COST_KINDS = ("magic_flood", "udp_magic_flood", "udp_many_peers")


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--packets", type=int, default=1_000_000, help="valid packets in all the mutated inputs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--events-per-kind", type=int, default=5, help="inputs per tlog kind whose events are compared")
    ap.add_argument("--only", action="append", choices=sorted(KINDS), default=[], help="only this kind (repeatable)")
    ap.add_argument("--repro-dir", type=Path, help="save failing inputs here")
    ap.add_argument("--findings", type=Path, help="write a line per failing kind here")
    ap.add_argument("--write", action="store_true", help="replace docs/fuzz.md")
    ap.add_argument("--tree", help="what code the run is on, for docs/fuzz.md (default: git's HEAD here)")
    ap.add_argument("--save-json", type=Path, help="save the rows here (for --before)")
    ap.add_argument("--before", type=Path, help="rows saved (--save-json) from a run before the fixes, for docs/fuzz.md")
    ap.add_argument("--doc-from", type=Path, help="write docs/fuzz.md from rows saved with --save-json (no run)")
    args = ap.parse_args(argv)
    import benchdoc

    if args.doc_from:
        data = json.loads(args.doc_from.read_text())
        tree, rows = load_rows(args.doc_from)
        write_doc(rows, data["command"], data["elapsed_s"], data["load"], tree,
                  load_rows(args.before) if args.before else None)
        return 0
    load = benchdoc.load()
    t0 = time.perf_counter()
    print(HEADER, flush=True)
    rows = run(args.packets, args.seed, args.events_per_kind, args.only, args.repro_dir, args.findings,
               progress=lambda line: print(line, flush=True))
    elapsed = time.perf_counter() - t0
    print()
    print(table(rows))
    for r in rows:
        for f in r.failures[:3]:
            print(f"{r.kind.name}: {f}")
    tree = args.tree or tree_label()
    cmd = f"python bench/fuzz.py --packets {args.packets} --seed {args.seed} --events-per-kind {args.events_per_kind}"
    if args.save_json:
        save_rows(rows, args.save_json, tree, cmd, elapsed, load)
    if args.write:
        write_doc(rows, cmd, elapsed, load, tree, load_rows(args.before) if args.before else None)
    return 0 if all(r.ok for r in rows) else 1


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT / "bench"))
    raise SystemExit(main())
