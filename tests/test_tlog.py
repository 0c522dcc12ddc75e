"""tlog reading (adapters/tlog.py): round trips, pymavlink compatibility, corrupt and foreign files."""

from __future__ import annotations

import dataclasses
import logging
import os
import random
import struct
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from adapters import tlog
from adapters.mav import mavlink, mavutil
from adapters.recording import TlogWriter
from adapters.tlog import PacketDecoder, TlogReader, TlogRecord
from gcs.counters import Counters
from gcs.errors import LogFileError

T0 = 1_700_000_000.0
WANTED = frozenset({0, 33, 246})
Rec = tuple[float, bytes]  # (time_s, packet)


def message(i: int, rng: random.Random) -> Any:
    """A pymavlink message of a type that varies with ``i``, as a real log carries."""
    kind = i % 6
    if kind == 0:
        return mavlink.MAVLink_heartbeat_message(2, 3, 81, 4, 3, 3)
    if kind in (1, 2):
        return mavlink.MAVLink_global_position_int_message(
            i, 473_977_000 + rng.randint(-9999, 9999), 85_455_000 + rng.randint(-9999, 9999), 500_000, 20_000,
            rng.randint(-500, 500), rng.randint(-500, 500), rng.randint(-100, 100), 65535)
    if kind == 3:
        return mavlink.MAVLink_adsb_vehicle_message(
            0xA00000 + rng.randint(0, 99), 473_977_000, 85_455_000, 1, 1_500_000, rng.randint(0, 35999),
            rng.randint(0, 9000), rng.randint(-500, 500), b"TEST%d" % (i % 100), 14, 1, 0x1FF, 0)
    if kind == 4:
        return mavlink.MAVLink_attitude_message(i, rng.random(), rng.random(), rng.random(), 0.0, 0.0, 0.0)
    return mavlink.MAVLink_sys_status_message(1, 1, 1, 500, 12000, 100, 50, 0, 0, 0, 0, 0, 0)


def records(n: int, seed: int = 1, v1: bool = False, signed: bool = False) -> list[Rec]:
    """``n`` (time, packet) records from 5 senders, 10 ms apart."""
    rng = random.Random(seed)
    senders = [mavlink.MAVLink(None, srcSystem=s, srcComponent=1) for s in range(1, 6)]
    if signed:
        for mav in senders:
            mav.signing.secret_key = bytes(range(32))
            mav.signing.sign_outgoing = True
            mav.signing.timestamp = 1
    out = []
    for i in range(n):
        mav = senders[i % len(senders)]
        out.append((T0 + 0.01 * i, bytes(message(i, rng).pack(mav, force_mavlink1=v1))))
    return out


def record_bytes(t_s: float, packet: bytes) -> bytes:
    return struct.pack(">Q", round(t_s * 1e6)) + packet


def write(path: Path, recs: Sequence[Rec]) -> Path:
    with TlogWriter(path) as w:
        for t, p in recs:
            w.write(t, p)
    return path


def write_raw(path: Path, *parts: bytes | Sequence[Rec]) -> Path:
    """A file of raw byte strings and record lists, in order."""
    with open(path, "wb") as fh:
        for part in parts:
            fh.write(part if isinstance(part, bytes) else b"".join(record_bytes(t, p) for t, p in part))
    return path


def read(path: Path, want: Any = None) -> tuple[list[TlogRecord], Counters]:
    counters = Counters()
    with TlogReader(path, counters, want_ids=want) as reader:
        return list(reader), counters


def msg_of(rec: TlogRecord) -> Any:
    assert rec.msg is not None
    return rec.msg


def pairs(recs: Sequence[TlogRecord]) -> list[Rec]:
    return [(r.time_s, r.packet) for r in recs]


def same_records(got: Sequence[TlogRecord], want: Sequence[Rec]) -> None:
    assert len(got) == len(want)
    assert pairs(got) == [(round(t * 1e6) / 1e6, p) for t, p in want]


@pytest.fixture
def caplog_warn(caplog: pytest.LogCaptureFixture) -> Iterator[pytest.LogCaptureFixture]:
    with caplog.at_level(logging.WARNING):
        yield caplog


def logged(caplog: pytest.LogCaptureFixture, kind: str, *texts: str) -> None:
    msgs = [r.getMessage() for r in caplog.records if f"[{kind}]" in r.getMessage()]
    assert msgs, caplog.text
    assert any(all(t in m for t in texts) for m in msgs), msgs


# -- round trips ---------------------------------------------------------------------------

def test_round_trip(tmp_path: Path) -> None:
    recs = records(600)
    got, counters = read(write(tmp_path / "a.tlog", recs))
    same_records(got, recs)
    assert counters.total() == 0
    senders = mavlink.MAVLink(None)
    for r, (_, packet) in zip(got, recs, strict=True):
        ref = senders.decode(bytearray(packet))
        assert r.msg is not None and r.msg.to_dict() == ref.to_dict()
        assert (r.msgid, r.sysid, r.compid) == (ref.get_msgId(), ref.get_srcSystem(), ref.get_srcComponent())


def test_records_are_the_dataclass_s_own(tmp_path: Path) -> None:
    """The reader builds records through the slots' descriptors: the same frozen objects as the constructor's."""
    got, _ = read(write(tmp_path / "a.tlog", records(12)))
    for r in got:
        same = TlogRecord(r.time_s, r.msgid, r.sysid, r.compid, r.packet, r.msg, r.segment)
        assert r == same and repr(r) == repr(same) and type(r) is TlogRecord
        with pytest.raises(dataclasses.FrozenInstanceError):
            r.time_s = 0.0  # type: ignore[misc]


def test_want_ids_decodes_only_those_and_yields_every_packet(tmp_path: Path) -> None:
    recs = records(120)
    got, counters = read(write(tmp_path / "a.tlog", recs), want=WANTED)
    same_records(got, recs)
    assert {r.msgid for r in got} == {0, 1, 30, 33, 246}
    for r in got:
        assert (r.msg is not None) == (r.msgid in WANTED)
        if r.msg is not None:
            assert r.msg.get_msgId() == r.msgid and r.msg.get_srcSystem() == r.sysid
    assert counters.total() == 0


def test_round_trip_across_many_chunks(tmp_path: Path) -> None:
    recs = records(70_000)  # ~3 MB: records straddle the 1 MiB read chunks
    path = write(tmp_path / "big.tlog", recs)
    assert path.stat().st_size > 3 * tlog._CHUNK
    counters = Counters()
    got, biggest = [], 0
    with TlogReader(path, counters, want_ids=WANTED) as reader:
        for r in reader:
            got.append(r)
            biggest = max(biggest, len(reader._buf))
    same_records(got, recs)
    assert biggest <= tlog._CHUNK + tlog._LOOKAHEAD  # streamed, not read whole
    assert counters.total() == 0


def test_pymavlink_reads_what_tlogwriter_writes(tmp_path: Path) -> None:
    recs = records(300)
    path = write(tmp_path / "a.tlog", recs)
    mlog = mavutil.mavlogfile(str(path))
    seen = []
    while (m := mlog.recv_msg()) is not None:
        seen.append((m._timestamp, bytes(m.get_msgbuf())))
    mlog.close()
    assert seen == [(pytest.approx(t, abs=1e-6), p) for t, p in recs]


def test_mavlink1(tmp_path: Path) -> None:
    recs = records(60, v1=True)
    assert all(p[0] == 0xFE for _, p in recs)
    got, counters = read(write(tmp_path / "v1.tlog", recs))
    same_records(got, recs)
    assert [r.sysid for r in got[:5]] == [1, 2, 3, 4, 5]
    assert msg_of(got[1]).get_type() == "GLOBAL_POSITION_INT" and msg_of(got[1]).time_boot_ms == 1
    assert counters.total() == 0


def test_signed_mavlink2(tmp_path: Path) -> None:
    recs = records(30, signed=True)
    assert all(p[2] & 0x01 and len(p) == 12 + p[1] + 13 for _, p in recs)
    got, counters = read(write(tmp_path / "signed.tlog", recs), want=WANTED)
    same_records(got, recs)
    assert msg_of(got[1]).get_type() == "GLOBAL_POSITION_INT" and msg_of(got[1]).time_boot_ms == 1
    assert counters.total() == 0


def test_mixed_versions_and_unknown_ids(tmp_path: Path) -> None:
    unknown = struct.pack("<BBBBBBBHB", 0xFD, 4, 0, 0, 7, 9, 1, 14_000, 0) + b"\x01\x02\x03\x04" + b"\xaa\xbb"
    parts = records(10) + records(10, v1=True) + [(T0 + 1.0, unknown)] + records(10, signed=True)
    parts = [(T0 + 0.001 * i, p) for i, (_, p) in enumerate(parts)]
    got, counters = read(write(tmp_path / "mixed.tlog", parts))
    same_records(got, parts)
    assert got[20].msgid == 14_000 and got[20].sysid == 9 and msg_of(got[20]).get_type() == "UNKNOWN_14000"
    got, counters = read(tmp_path / "mixed.tlog", want=WANTED)
    same_records(got, parts)
    assert got[20].msg is None and counters.total() == 0


def test_packet_decoder_matches_pymavlink_on_every_message_type() -> None:
    """PacketDecoder gives what MAVLink.decode gives, for every type of the dialect, v1/v2/signed."""
    rng = random.Random(7)
    decoder, ref = PacketDecoder(), mavlink.MAVLink(None)
    checked = 0
    for msgid, mtype in sorted(mavlink.mavlink_map.items()):
        for variant in ("v2", "v2-zeros", "v1", "signed"):
            if variant == "v1" and msgid > 255:
                continue
            msg = random_message(mtype, rng, zeros=variant == "v2-zeros")
            mav = mavlink.MAVLink(None, srcSystem=rng.randint(1, 254), srcComponent=rng.randint(1, 254))
            mav.seq = rng.randint(0, 255)
            if variant == "signed":
                mav.signing.secret_key, mav.signing.sign_outgoing = bytes(32), True
            packet = bytes(msg.pack(mav, force_mavlink1=variant == "v1"))
            a, b = decoder.decode(packet, msgid), ref.decode(bytearray(packet))
            assert type(a) is type(b)
            assert a.to_dict() == b.to_dict(), (mtype.__name__, variant)
            assert vars(a._header) == vars(b._header)
            assert (a.get_msgbuf(), a.get_payload(), a.get_crc(), a.get_signed()) == (
                b.get_msgbuf(), b.get_payload(), b.get_crc(), b.get_signed())
            checked += 1
    assert checked > 4 * 200


def random_message(mtype: Any, rng: random.Random, zeros: bool) -> Any:
    """An instance of ``mtype`` with random field values (trailing ones zero if ``zeros``)."""
    ranges = {"int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-32768, 32767), "uint16_t": (0, 65535),
              "int32_t": (-2**31, 2**31 - 1), "uint32_t": (0, 2**32 - 1), "int64_t": (-2**63, 2**63 - 1),
              "uint64_t": (0, 2**64 - 1), "uint8_t_mavlink_version": (0, 255)}

    def value(ftype: str, zero: bool) -> Any:
        if ftype == "char":
            return b""
        if zero:
            return 0
        if ftype in ("float", "double"):
            return float(rng.randint(-1000, 1000)) / 8
        return rng.randint(*ranges[ftype])

    args: list[Any] = []
    n = len(mtype.fieldnames)
    wire_order = list(mtype.ordered_fieldnames)
    for k, (name, ftype) in enumerate(zip(mtype.fieldnames, mtype.fieldtypes, strict=True)):
        alen = mtype.array_lengths[wire_order.index(name)]
        zero = zeros and k >= n // 2
        if ftype == "char":
            args.append(bytes(rng.choice(b"ABCXYZ0189 ") for _ in range(rng.randint(0, alen or 1))))
        elif alen:
            args.append([value(ftype, zero) for _ in range(alen)])
        else:
            args.append(value(ftype, zero))
    return mtype(*args)


# -- corrupt tlogs -------------------------------------------------------------------------

@pytest.mark.parametrize("cut", [1, 2, 5, 10, 20, 30])
def test_truncated_last_record(tmp_path: Path, caplog_warn: pytest.LogCaptureFixture, cut: int) -> None:
    recs = records(12)
    path = write(tmp_path / "cut.tlog", recs)
    size = path.stat().st_size
    last_len = 8 + len(recs[-1][1])
    assert cut < last_len
    os.truncate(path, size - cut)
    got, counters = read(path)
    same_records(got, recs[:-1])
    assert counters.as_dict() == {"tlog_truncated": 1}
    logged(caplog_warn, "tlog_truncated", str(path), "cut off", f"offset {size - last_len}")


def test_cut_inside_the_timestamp(tmp_path: Path) -> None:
    recs = records(5)
    path = write_raw(tmp_path / "cut.tlog", recs, record_bytes(*recs[0])[:5])
    got, counters = read(path)
    same_records(got, recs)
    assert counters.as_dict() == {"tlog_truncated": 1}


GARBAGE = {
    "one byte": b"\x00",
    "seven random": bytes(random.Random(1).randrange(256) for _ in range(7)),
    "random 100": random.Random(2).randbytes(100),
    "random 5000": random.Random(3).randbytes(5000),
    "magics": b"\xfd" * 40 + b"\xfe" * 40 + b"\xfd\xfe" * 20,
    "raw packet, no timestamp": records(3)[1][1],
    "zeros": bytes(300),
    "text": b"hello, this is not mavlink\n" * 10,
}


@pytest.mark.parametrize("garbage", list(GARBAGE.values()), ids=list(GARBAGE))
def test_garbage_between_records(tmp_path: Path, caplog_warn: pytest.LogCaptureFixture, garbage: bytes) -> None:
    recs = records(20)
    path = write_raw(tmp_path / "g.tlog", recs[:10], garbage, recs[10:])
    got, counters = read(path, want=WANTED)
    same_records(got, recs)
    assert counters.as_dict() == {"tlog_garbage": 1}
    offset = sum(8 + len(p) for _, p in recs[:10])
    logged(caplog_warn, "tlog_garbage", str(path), f"{len(garbage)} bytes", f"offset {offset}")


@pytest.mark.parametrize("garbage", [
    struct.pack(">Q", round(T0 * 1e6)) + b"\xfd\x09\x00\x00\x00\x01\x01\x00\x00\x00" + b"\x00" * 5,
    record_bytes(T0, records(3)[1][1][:-3] + b"\x00\x00\x00"),
], ids=["fake header", "timestamp + corrupt packet"])
def test_garbage_that_reads_as_a_record_with_a_bad_crc(tmp_path: Path, caplog_warn: pytest.LogCaptureFixture,
                                                       garbage: bytes) -> None:
    recs = records(20)
    path = write_raw(tmp_path / "g.tlog", recs[:10], garbage, recs[10:])
    got, counters = read(path, want=WANTED)
    same_records(got, recs)
    assert counters.as_dict() == {"bad_crc": 1}
    logged(caplog_warn, "bad_crc", f"offset {sum(8 + len(p) for _, p in recs[:10])}")


def test_garbage_runs_are_counted_once_each(tmp_path: Path) -> None:
    recs = records(40)
    rng = random.Random(9)
    path = write_raw(tmp_path / "g.tlog", recs[:10], rng.randbytes(50), recs[10:20], rng.randbytes(3000),
                     recs[20:30], b"\xfd" * 9, recs[30:])
    got, counters = read(path)
    same_records(got, recs)
    assert counters.as_dict() == {"tlog_garbage": 3}


def test_garbage_bigger_than_a_read_chunk(tmp_path: Path) -> None:
    recs = records(20)
    garbage = random.Random(5).randbytes(2 * tlog._CHUNK + 123)
    got, counters = read(write_raw(tmp_path / "g.tlog", recs[:10], garbage, recs[10:]))
    same_records(got, recs)
    assert counters.as_dict() == {"tlog_garbage": 1}


def test_garbage_at_start_and_end(tmp_path: Path, caplog_warn: pytest.LogCaptureFixture) -> None:
    recs = records(20)
    path = write_raw(tmp_path / "g.tlog", random.Random(4).randbytes(1000), recs, b"\x01\x02\x03" * 50)
    got, counters = read(path)
    same_records(got, recs)
    assert counters.as_dict() == {"tlog_garbage": 2}
    logged(caplog_warn, "tlog_garbage", "1000 bytes", "offset 0")
    logged(caplog_warn, "tlog_garbage", "150 bytes", "up to the end of the file")


def flip(path: Path, offset: int, mask: int = 0xFF) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= mask
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("want", [None, WANTED], ids=["decode all", "want_ids"])
@pytest.mark.parametrize(("index", "where"), [(7, "payload"), (7, "crc"), (9, "payload"), (10, "crc"),
                                              (9, "length")])
def test_bad_crc_in_the_middle(tmp_path: Path, caplog_warn: pytest.LogCaptureFixture, want: Any, index: int,
                               where: str) -> None:
    """Records 7 (GLOBAL_POSITION_INT), 9 (ADSB_VEHICLE) and 10 (SYS_STATUS, not wanted)."""
    recs = records(20)
    path = write(tmp_path / "crc.tlog", recs)
    start = sum(8 + len(p) for _, p in recs[:index])
    packet = recs[index][1]
    flip(path, start + 8 + {"payload": 12, "crc": len(packet) - 1, "length": 1}[where],
         0x04 if where == "length" else 0xFF)
    got, counters = read(path, want=want)
    same_records(got, recs[:index] + recs[index + 1:])
    assert counters["bad_crc"] == 1, counters.as_dict()
    logged(caplog_warn, "bad_crc", str(path), f"offset {start}", f"msgid {recs[index][1][7]}")
    assert set(counters.as_dict()) <= {"bad_crc", "tlog_garbage"}


def test_length_corrupted_to_run_past_the_end(tmp_path: Path) -> None:
    recs = records(10)
    path = write(tmp_path / "len.tlog", recs)
    start = sum(8 + len(p) for _, p in recs[:8])
    flip(path, start + 9, 0xF0)  # record 8 now claims more bytes than the file holds
    got, counters = read(path)
    same_records(got, recs[:8] + recs[9:])
    assert counters.total() >= 1


def test_time_going_back_a_little_is_kept_and_counted(tmp_path: Path, caplog_warn: pytest.LogCaptureFixture) -> None:
    """Up to 1 s back (the clocks of two threads of the recorder): kept, counted."""
    recs = records(10)
    recs[5] = (recs[5][0] - 0.5, recs[5][1])
    got, counters = read(write(tmp_path / "back.tlog", recs))
    same_records(got, recs)
    assert counters.as_dict() == {"tlog_time_backwards": 1}
    logged(caplog_warn, "tlog_time_backwards", "offset 219", "back in time by 0.490000 s")


def test_one_record_far_back_in_time_is_a_bad_timestamp(tmp_path: Path,
                                                        caplog_warn: pytest.LogCaptureFixture) -> None:
    """More than 1 s back, and the next records do not follow it: skipped, counted."""
    recs = records(20)
    recs[5] = (recs[5][0] - 2.5, recs[5][1])
    got, counters = read(write(tmp_path / "back.tlog", recs))
    same_records(got, recs[:5] + recs[6:])
    assert counters.as_dict() == {"tlog_bad_timestamp": 1}
    logged(caplog_warn, "tlog_bad_timestamp", "offset 219", "jumps -2.490000 s", "8 of the 8 records after it stay")
    assert {r.segment for r in got} == {0}


def test_a_jump_of_days_between_sound_records_is_kept(tmp_path: Path, caplog_warn: pytest.LogCaptureFixture) -> None:
    recs = records(20)
    recs[5:] = [(t + 30 * 86400, p) for t, p in recs[5:]]
    got, counters = read(write(tmp_path / "jump.tlog", recs))
    same_records(got, recs)
    assert counters.as_dict() == {"tlog_time_gap": 1}
    logged(caplog_warn, "tlog_time_gap", "offset 219", "jumps ahead 2592000.010000 s", "8 of the 8 records after it",
           "a gap in the log; kept")
    assert {r.segment for r in got} == {0}


def test_resync_onto_a_record_days_away(tmp_path: Path) -> None:
    recs = records(20)
    recs[5:] = [(t + 30 * 86400, p) for t, p in recs[5:]]
    got, counters = read(write_raw(tmp_path / "jump.tlog", recs[:5], random.Random(1).randbytes(77), recs[5:]))
    same_records(got, recs)
    assert counters.as_dict() == {"tlog_garbage": 1, "tlog_time_gap": 1}


def test_single_record_file(tmp_path: Path) -> None:
    recs = records(1)
    got, counters = read(write(tmp_path / "one.tlog", recs))
    same_records(got, recs)
    assert counters.total() == 0


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_random_corruption_loses_no_untouched_record(tmp_path_factory: pytest.TempPathFactory,
                                                     data: st.DataObject) -> None:
    """Random insertions and byte flips: every record none of whose bytes was hit is read back."""
    recs = records(40, seed=data.draw(st.integers(0, 1000)))
    blobs = [bytearray(record_bytes(t, p)) for t, p in recs]
    hit = [False] * len(blobs)
    inserts: dict[int, bytes] = {}
    for _ in range(data.draw(st.integers(1, 6))):
        i = data.draw(st.integers(0, len(blobs) - 1))
        if data.draw(st.booleans()):
            inserts[i] = data.draw(st.binary(min_size=1, max_size=300))
        else:
            k = data.draw(st.integers(0, len(blobs[i]) - 1))
            blobs[i][k] ^= data.draw(st.integers(1, 255))
            hit[i] = True
    path = tmp_path_factory.mktemp("fuzz") / "f.tlog"
    path.write_bytes(b"".join(inserts.get(i, b"") + bytes(b) for i, b in enumerate(blobs)))
    try:
        got, _ = read(path)
    except LogFileError:  # the head of the file was hit so hard that it is no longer a tlog
        assert any(hit[:3]) or 0 in inserts or 1 in inserts
        return
    out = iter(pairs(got))
    for (t, p), was_hit in zip(recs, hit, strict=True):
        if not was_hit:
            assert (round(t * 1e6) / 1e6, p) in out  # in order: consumes the iterator up to it


# -- files that are not tlogs --------------------------------------------------------------

def not_a_tlog(path: Path, *texts: str) -> None:
    with pytest.raises(LogFileError) as err:
        TlogReader(path, Counters()).start()
    msg = str(err.value)
    assert msg.startswith(f"opening log {path}: "), msg
    for t in texts:
        assert t in msg


def test_missing_path(tmp_path: Path) -> None:
    not_a_tlog(tmp_path / "nope.tlog", "no such file")


def test_directory(tmp_path: Path) -> None:
    not_a_tlog(tmp_path, "is a directory")


def test_empty_file(tmp_path: Path) -> None:
    path = tmp_path / "empty.tlog"
    path.write_bytes(b"")
    not_a_tlog(path, "empty")


def test_device(tmp_path: Path) -> None:
    not_a_tlog(Path("/dev/null"), "not a regular file")


def test_fifo_is_refused_without_blocking(tmp_path: Path) -> None:
    fifo = tmp_path / "pipe.tlog"
    os.mkfifo(fifo)
    not_a_tlog(fifo, "not a regular file")


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads files whatever their mode")
def test_unreadable(tmp_path: Path) -> None:
    path = write(tmp_path / "secret.tlog", records(3))
    path.chmod(0)
    not_a_tlog(path, "permission denied")


def test_text_file(tmp_path: Path) -> None:
    path = tmp_path / "notes.tlog"
    path.write_text("lat,lon,alt\n47.39,8.54,500\n" * 300)
    not_a_tlog(path, "not a tlog", "text file")


def test_random_bytes(tmp_path: Path) -> None:
    path = tmp_path / "noise.tlog"
    path.write_bytes(random.Random(11).randbytes(20_000))
    not_a_tlog(path, "not a tlog")


def test_raw_mavlink_stream_without_timestamps(tmp_path: Path) -> None:
    path = tmp_path / "raw.bin"
    path.write_bytes(b"".join(p for _, p in records(400)))
    not_a_tlog(path, "not a tlog", "without timestamps")


def test_tlog_behind_more_than_4k_of_garbage_is_read(tmp_path: Path) -> None:
    recs = records(5)
    path = write_raw(tmp_path / "late.tlog", random.Random(3).randbytes(4096 + 10), recs)
    got, counters = read(path)
    same_records(got, recs)
    assert counters.as_dict() == {"tlog_garbage": 1}


def test_path_with_bin_is_never_executed(script_under_bin: tuple[Path, Path]) -> None:
    """mavutil.mavlink_connection would run this; the reader opens it as a file and refuses it."""
    script, marker = script_under_bin
    not_a_tlog(script, "not a tlog", "text file")
    assert "/bin/" in str(script) and not marker.exists()


def test_iterating_before_start_is_an_error(tmp_path: Path) -> None:
    reader = TlogReader(write(tmp_path / "a.tlog", records(2)), Counters())
    with pytest.raises(RuntimeError):
        list(reader)


def test_stop_closes_and_start_reopens(tmp_path: Path) -> None:
    path = write(tmp_path / "a.tlog", records(5))
    reader = TlogReader(path, Counters()).start()
    assert len(list(reader)) == 5
    reader.stop()
    reader.stop()
    assert len(list(reader.start())) == 5
    reader.stop()


def test_read_error_mid_file_keeps_what_was_read(tmp_path: Path, caplog_warn: pytest.LogCaptureFixture) -> None:
    """A real EIO (reading /proc/self/mem at offset 0) after the first chunk: counted, the end of the log."""
    recs = records(70_000)  # more than one chunk
    path = write(tmp_path / "a.tlog", recs)
    counters = Counters()
    with TlogReader(path, counters) as reader, open("/proc/self/mem", "rb") as failing:
        reader._fh.close()  # type: ignore[union-attr]
        reader._fh = failing
        got = list(reader)
    assert 0 < len(got) < len(recs)
    same_records(got, recs[:len(got)])
    assert counters["tlog_read_error"] == 1
    logged(caplog_warn, "tlog_read_error", "read error", "treated as the end of the file")
