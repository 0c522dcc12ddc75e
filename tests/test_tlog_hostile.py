"""The tlog reader against damaged and crafted logs (issue 7): one bad record costs that record only.

Damaged variants of the canned seed4 log (or of logs written here with TlogWriter and real pymavlink
packets): the valid records read must be exactly the clean file's (bytes and timestamps) for every
mutation that leaves them intact, and the counters must name the damage.
"""

from __future__ import annotations

import io
import json
import random
import struct
from collections.abc import Iterator, Sequence
from functools import cache
from pathlib import Path
from typing import Any

import pytest

from adapters import tlog
from adapters.demo import SEED4_CONFIG, SEED4_TLOG
from adapters.mav import mavlink
from adapters.output import JsonLinesSink
from adapters.runner import replay
from adapters.tlog import TlogReader, TlogRecord
from gcs.config import load_config
from gcs.counters import Counters
from gcs.errors import LogFileError

Rec = tuple[int, bytes]  # (timestamp µs, packet)
HOUR_US = 3_600_000_000
DAY_US = 24 * HOUR_US
YEAR_US = 365 * DAY_US


@cache
def seed4() -> tuple[Rec, ...]:
    """The canned seed4 log's records, as read from the clean file."""
    with TlogReader(SEED4_TLOG, Counters()) as reader:
        return tuple((round(r.time_s * 1e6), r.packet) for r in reader)


def head(n: int) -> list[Rec]:
    return list(seed4()[:n])


def blob(rec: Rec) -> bytes:
    return struct.pack(">Q", rec[0]) + rec[1]


def write_parts(path: Path, parts: Sequence[bytes | Rec]) -> Path:
    path.write_bytes(b"".join(p if isinstance(p, bytes) else blob(p) for p in parts))
    return path


def read(path: Path, want: Any = None) -> tuple[list[TlogRecord], dict[str, int]]:
    counters = Counters()
    with TlogReader(path, counters, want_ids=want) as reader:
        return list(reader), counters.as_dict()


def as_recs(got: Sequence[TlogRecord]) -> list[Rec]:
    return [(round(r.time_s * 1e6), r.packet) for r in got]


def exactly(got: Sequence[TlogRecord], want: Sequence[Rec]) -> None:
    """The records read are ``want``, bytes and timestamps (µs) alike, in order."""
    assert len(got) == len(want)
    assert as_recs(got) == list(want)
    assert all(r.time_s == t / 1e6 for r, (t, _) in zip(got, want, strict=True))


def heartbeat(sysid: int, seq: int = 0) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    mav.seq = seq
    return bytes(mavlink.MAVLink_heartbeat_message(1, 3, 81, 4, 4, 3).pack(mav))


def unknown_v2(msgid: int, payload: bytes, sysid: int = 7) -> bytes:
    """A v2 packet of a message id the dialect does not know (its 2 'CRC' bytes arbitrary)."""
    assert msgid not in mavlink.mavlink_map
    return struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, sysid, 1, msgid & 0xFFFF, msgid >> 16) + payload


def positions(recs: Sequence[Rec]) -> list[Rec]:
    return [r for r in recs if r[1][0] == 0xFD and r[1][7] == 33]  # GLOBAL_POSITION_INT


# -- one bad timestamp ---------------------------------------------------------------------

@pytest.mark.parametrize("index", [0, 1, 57, 118, 119], ids=["first", "second", "middle", "before last", "last"])
def test_every_flipped_timestamp_bit_costs_that_record_at_most(tmp_path: Path, index: int) -> None:
    """Any one of the 64 bits of one record's timestamp flipped: every other record is read, exactly."""
    recs = head(120)
    for bit in range(64):
        damaged = list(recs)
        damaged[index] = (recs[index][0] ^ (1 << bit), recs[index][1])
        got, counters = read(write_parts(tmp_path / f"bit{bit}.tlog", damaged))
        others = [r for r in as_recs(got) if r != damaged[index]]
        assert others == recs[:index] + recs[index + 1:], (bit, counters)
        assert len(got) - len(others) <= 1
        assert sum(counters.values()) <= 1 and set(counters) <= {
            "tlog_bad_timestamp", "tlog_garbage", "tlog_time_backwards"}, (bit, counters)
        jump_us = damaged[index][0] - recs[index - 1][0]
        tail_pause = index == len(recs) - 1 and 0 < jump_us < 5_000_000  # the last record, a short pause: kept
        if abs(damaged[index][0] - recs[index][0]) > 1_100_000 and index and not tail_pause:  # judged and skipped
            assert len(got) == len(recs) - 1 and counters in ({"tlog_bad_timestamp": 1}, {"tlog_garbage": 1}), (
                bit, counters)
        assert {r.segment for r in got} == {0}


@pytest.mark.parametrize("index", [1, 60, 118])
@pytest.mark.parametrize("back_us", [300_000, 950_000, 999_999])
def test_a_record_damaged_a_little_back_does_not_make_the_next_a_jump(tmp_path: Path, index: int,
                                                                      back_us: int) -> None:
    """Kept (within a step back), it is not the reference: the latest time is, so the sound records after
    it (more than 1 s after the damaged one, near the end of the file too) are read."""
    recs = head(120)
    damaged = list(recs)
    damaged[index] = (recs[index][0] - back_us, recs[index][1])
    got, counters = read(write_parts(tmp_path / "back.tlog", damaged))
    exactly(got, damaged)
    assert set(counters) <= {"tlog_time_backwards"}


def test_a_bad_timestamp_is_named_in_the_log(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    recs = head(40)
    damaged = list(recs)
    damaged[20] = (recs[20][0] + (1 << 45), recs[20][1])  # +407 days
    offset = sum(len(blob(r)) for r in recs[:20])
    got, counters = read(write_parts(tmp_path / "a.tlog", damaged))
    exactly(got, recs[:20] + recs[21:])
    assert counters == {"tlog_bad_timestamp": 1}
    msg = next(r.getMessage() for r in caplog.records if "[tlog_bad_timestamp]" in r.getMessage())
    jump_s = (damaged[20][0] - recs[19][0]) / 1e6
    assert f"offset {offset}" in msg and f"jumps {jump_s:+.6f} s" in msg and "8 of the 8" in msg, msg
    assert "goes back in time" not in caplog.text  # the next good record is not blamed


@pytest.mark.parametrize("jump_us", [2_000_000, -2_000_000, 90_000_000, HOUR_US, 23 * HOUR_US, -DAY_US, YEAR_US,
                                     -YEAR_US], ids=lambda j: f"{j / 1e6:+g}s")
@pytest.mark.parametrize("where", ["start", "middle", "end"])
@pytest.mark.parametrize("burst", [1, 2, 3])
def test_stranger_heartbeats_stamped_far_off_are_skipped(tmp_path: Path, jump_us: int, where: str,
                                                         burst: int) -> None:
    """Valid HEARTBEATs of an unrelated system, stamped far ahead or behind, alone or up to 3 in a row."""
    recs = head(100)
    at = {"start": 0, "middle": 50, "end": 100}[where]
    ref = recs[min(at, 99)][0]
    strangers = [(ref + jump_us + 10_000 * k, heartbeat(201, k)) for k in range(burst)]
    got, counters = read(write_parts(tmp_path / "s.tlog", [*recs[:at], *strangers, *recs[at:]]))
    if where == "end" and 0 < jump_us < 5_000_000:
        # The last records after a short pause, every one following it: a slow link's last records (kept),
        # which they cannot be told from (documented).
        exactly(got, recs + strangers)
        assert counters == {}
        return
    if where == "start" and -3_000_000 < jump_us < 0:
        # A few records a couple of seconds before the rest, at the very start: no earlier record to judge
        # them by, they cannot be told from a log whose first records precede a pause (documented).
        assert [r for r in as_recs(got) if r not in strangers] == recs
        return
    exactly(got, recs)
    assert counters == {"tlog_bad_timestamp": burst}


def test_28_bytes_that_read_as_an_unknown_record_23h_ahead(tmp_path: Path) -> None:
    """Garbage that frames as a record of an unknown id (no CRC), stamped 23 h ahead, before every 10th record."""
    recs = head(400)
    rng = random.Random(28)
    parts: list[bytes | Rec] = []
    inserted = 0
    for i, rec in enumerate(recs):
        if i % 10 == 5:
            fake = struct.pack(">Q", rec[0] + 23 * HOUR_US) + unknown_v2(rng.randrange(60_000, 1 << 24),
                                                                         rng.randbytes(8)) + rng.randbytes(2)
            assert len(fake) == 28
            parts.append(fake)
            inserted += 1
        parts.append(rec)
    got, counters = read(write_parts(tmp_path / "u.tlog", parts))
    exactly(got, recs)
    assert counters == {"tlog_bad_timestamp": inserted}


def test_garbage_runs_stamped_far_off_between_records(tmp_path: Path) -> None:
    """Random garbage that starts with a plausible timestamp a day or a year away: resynchronised, no loss."""
    recs = head(200)
    rng = random.Random(5)
    parts: list[bytes | Rec] = []
    for i, rec in enumerate(recs):
        if i % 20 == 10:
            parts.append(struct.pack(">Q", rec[0] + rng.choice([DAY_US, YEAR_US, -YEAR_US])) + rng.randbytes(
                rng.randrange(1, 300)))
        parts.append(rec)
    got, counters = read(write_parts(tmp_path / "g.tlog", parts))
    exactly(got, recs)
    assert set(counters) <= {"tlog_garbage", "tlog_bad_timestamp"} and sum(counters.values()) == 10, counters


# -- real gaps -----------------------------------------------------------------------------

def shifted(recs: Sequence[Rec], by_us: int) -> list[Rec]:
    return [(t + by_us, p) for t, p in recs]


def test_two_logs_concatenated_in_order(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    a, b = head(60), shifted(head(60), 2 * DAY_US)
    got, counters = read(write_parts(tmp_path / "ab.tlog", [*a, *b]))
    exactly(got, a + b)
    assert counters == {"tlog_time_gap": 1}
    assert "a gap in the log; kept" in caplog.text and "8 of the 8 records after it follow it" in caplog.text
    assert {r.segment for r in got} == {0}


def test_two_logs_concatenated_out_of_order_make_two_segments(tmp_path: Path, caplog: pytest.LogCaptureFixture
                                                              ) -> None:
    a, b = shifted(head(60), 2 * DAY_US), head(60)
    got, counters = read(write_parts(tmp_path / "ba.tlog", [*a, *b, *shifted(head(10), 3 * DAY_US)]))
    exactly(got, a + b + shifted(head(10), 3 * DAY_US))
    assert counters == {"tlog_time_gap": 2}
    assert [r.segment for r in got] == [0] * 60 + [1] * 70
    assert "time goes back 172803." in caplog.text and "segment 1 starts here" in caplog.text


def test_concatenated_after_a_cut_off_record(tmp_path: Path) -> None:
    a, b = head(60), shifted(head(60), -HOUR_US)
    got, counters = read(write_parts(tmp_path / "cut.tlog", [*a, blob(a[10])[:-7], *b]))
    exactly(got, a + b)
    assert [r.segment for r in got] == [0] * 60 + [1] * 60
    assert counters["tlog_time_gap"] == 1 and set(counters) <= {"tlog_time_gap", "tlog_garbage", "bad_crc"}


def test_a_pause_under_a_minute_is_silent(tmp_path: Path) -> None:
    a, b = head(30), shifted(head(60)[30:], 30_000_000)
    got, counters = read(write_parts(tmp_path / "pause.tlog", [*a, *b]))
    exactly(got, a + b)
    assert counters == {}


@pytest.mark.parametrize("tail", [1, 2, 5, 6, 7])
def test_a_jump_near_the_end_of_the_file(tmp_path: Path, tail: int) -> None:
    """The documented rule at the end: a jump with no record after it is a bad timestamp; with one or
    more, judged by those."""
    a, b = head(40), shifted(head(40)[:tail], DAY_US)
    got, counters = read(write_parts(tmp_path / "end.tlog", [*a, *b]))
    if tail < 6:  # fewer than 5 records after the jump: the records are taken as bad timestamps
        exactly(got, a)
        assert counters == {"tlog_bad_timestamp": tail}
    else:
        exactly(got, a + b)
        assert counters == {"tlog_time_gap": 1}


@pytest.mark.parametrize("tail", [1, 2, 4])
@pytest.mark.parametrize("pause_us", [1_500_000, 4_000_000])
def test_a_slow_links_last_records_are_kept(tmp_path: Path, tail: int, pause_us: int) -> None:
    """The last few records after a short pause (under 5 s), every one of them following it: kept, not
    taken for bad timestamps (a day on, they are: test_a_jump_near_the_end_of_the_file)."""
    a = head(40)
    b = shifted(head(40)[:tail], a[-1][0] - a[0][0] + pause_us)
    got, counters = read(write_parts(tmp_path / "slow.tlog", [*a, *b]))
    exactly(got, a + b)
    assert counters == {}


def test_small_steps_back_are_kept(tmp_path: Path) -> None:
    """Two recorder threads up to 1 s apart: every record kept, each step back counted."""
    recs = head(100)
    jittered = [(t - 700_000 if i % 7 == 3 else t, p) for i, (t, p) in enumerate(recs)]
    got, counters = read(write_parts(tmp_path / "j.tlog", jittered))
    exactly(got, jittered)
    assert counters == {"tlog_time_backwards": len(range(3, 100, 7))}


# -- an unknown id never hides a valid record -----------------------------------------------

def fake_header(ts_us: int, covers: bytes, msgid: int = 14_000, extra: int = 0) -> bytes:
    """An 18-byte fake record header: a plausible timestamp and a v2 header of an unknown id whose
    length covers ``covers`` (the real record after it, its last 2 bytes taken as the fake's CRC)
    and ``extra`` bytes more."""
    plen = len(covers) - 2 + extra
    assert 0 < plen < 256
    return struct.pack(">Q", ts_us) + struct.pack("<BBBBBBBHB", 0xFD, plen, 0, 0, 0, 9, 1, msgid & 0xFFFF,
                                                  msgid >> 16)


def test_2000_fake_headers_lose_no_position_report(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    recs = head(6000)
    parts: list[bytes | Rec] = []
    fakes = 0
    for rec in recs:
        if rec[1][7] == 33 and rec[1][0] == 0xFD and fakes < 2000:
            parts.append(fake_header(rec[0], blob(rec)))
            fakes += 1
        parts.append(rec)
    assert fakes == 2000
    got, counters = read(write_parts(tmp_path / "fake.tlog", parts))
    exactly(got, recs)
    assert len(positions(as_recs(got))) == len(positions(recs)) >= 2000
    assert counters == {"tlog_garbage": 2000}
    assert "18 bytes of garbage" in caplog.text and "would hide the valid record" in caplog.text


@pytest.mark.parametrize("extra", [0, 1, 10, 40], ids=lambda e: f"+{e}")
@pytest.mark.parametrize("version", ["v2", "v1"])
def test_fake_headers_of_every_shape(tmp_path: Path, extra: int, version: str) -> None:
    """Unknown ids, v1 or v2, whose length ends exactly at the real record's end or beyond it."""
    recs = head(300)
    rng = random.Random(extra)
    parts: list[bytes | Rec] = []
    for i, rec in enumerate(recs):
        if i % 3 == 1:
            body = blob(rec)
            if version == "v2":
                fake = fake_header(rec[0] + rng.choice([0, 5, -5]), body, rng.randrange(60_000, 1 << 24), extra)
            else:
                fake = struct.pack(">Q", rec[0]) + bytes((0xFE, len(body) - 2 + extra, 0, 9, 1,
                                                          rng.choice([3, 8, 52, 68])))
            parts.append(fake)
        parts.append(rec)
    got, counters = read(write_parts(tmp_path / "fake.tlog", parts))
    exactly(got, recs)
    assert set(counters) == {"tlog_garbage"}


def test_a_true_unknown_record_is_still_read(tmp_path: Path) -> None:
    recs = head(20)
    odd = (recs[9][0] + 1000, unknown_v2(14_000, b"\x01\x02\x03\x04") + b"\xaa\xbb")
    got, counters = read(write_parts(tmp_path / "u.tlog", [*recs[:10], odd, *recs[10:]]))
    exactly(got, [*recs[:10], odd, *recs[10:]])
    assert counters == {}


def signed_records(n: int) -> list[Rec]:
    mav = mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
    mav.signing.secret_key, mav.signing.sign_outgoing, mav.signing.timestamp = bytes(range(32)), True, 1
    out = []
    for i in range(n):
        msg = mavlink.MAVLink_global_position_int_message(i, 473977000 + i, 85455000, 500000, 20000, 1, 2, 3, 65535)
        out.append((1_700_000_000_000_000 + 20_000 * i, bytes(msg.pack(mav))))
    return out


@pytest.mark.parametrize("cut", [1, 5, 12, 13])
def test_a_cut_signature_costs_its_record_only(tmp_path: Path, cut: int, caplog: pytest.LogCaptureFixture) -> None:
    """A signed record whose signature lost ``cut`` bytes: the next record, whose start the signature's
    length would swallow, is read (the signature is not covered by the CRC)."""
    recs = signed_records(40)
    assert all(p[2] & 1 for _, p in recs)
    parts: list[bytes | Rec] = [blob(r)[:-cut] if i % 5 == 2 else r for i, r in enumerate(recs)]
    got, counters = read(write_parts(tmp_path / "sig.tlog", parts))
    exactly(got, [r for i, r in enumerate(recs) if i % 5 != 2])
    assert counters == {"tlog_garbage": 8}
    assert "whose signature is cut off" in caplog.text


# -- resynchronisation cost ----------------------------------------------------------------

JUNK = {
    "0xFD": lambda n: b"\xfd" * n,
    "0xFE": lambda n: b"\xfe" * n,
    "0xFD 0xFE": lambda n: b"\xfd\xfe" * (n // 2),
    "zeros": lambda n: bytes(n),
    "random": lambda n: random.Random(1).randbytes(n),
    "headers, bad CRC": lambda n: (b"\x00\x06\x04\x00\x00\x00\x00\x00" + b"\xfd\x01\x00\x00\x00\x01\x01\x00\x00\x00"
                                   + b"\x07\xde\xad") * (n // 21),
    "timestamps + magic": lambda n: (b"\x00\x06\x04\x00\x00\x00\x00\x00\xfe") * (n // 9),
}


@pytest.fixture
def count_packet_checks(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[int]]:
    calls = [0]
    real = tlog.packet_status

    def counting(buf: bytes | bytearray, pos: int) -> tuple[int, int, int, int, int]:
        calls[0] += 1
        return real(buf, pos)

    monkeypatch.setattr(tlog, "packet_status", counting)
    yield calls


@pytest.mark.parametrize("kind", list(JUNK))
def test_resync_over_a_mib_of_crafted_bytes_is_linear(tmp_path: Path, kind: str, count_packet_checks: list[int]
                                                      ) -> None:
    """3 MiB of junk between two halves of a log: every record read, one garbage run, and the packets
    checked (the per-candidate cost) stay few: the search is vectorised, whatever the bytes."""
    recs = head(200)
    junk = JUNK[kind](3 << 20)
    got, counters = read(write_parts(tmp_path / "junk.tlog", [*recs[:100], junk, *recs[100:]]))
    exactly(got, recs)
    assert counters == ({"bad_crc": 1, "tlog_garbage": 1} if kind == "headers, bad CRC" else {"tlog_garbage": 1})
    per_byte = (count_packet_checks[0] - len(recs)) / len(junk)
    limit = 1 / 20 if kind == "headers, bad CRC" else 1e-3  # one check per crafted header at most
    assert per_byte < limit, (kind, count_packet_checks[0])


def before_every_record(kind: str, rec: Rec, rng: random.Random) -> bytes:
    t = rec[0]
    if kind == "unknown record 23 h ahead":
        return struct.pack(">Q", t + 23 * HOUR_US) + unknown_v2(60_001, rng.randbytes(8)) + rng.randbytes(2)
    if kind == "stranger a year ahead":
        return blob((t + YEAR_US, heartbeat(201)))
    if kind == "fake header":
        return fake_header(t, blob(rec))
    if kind == "random bytes stamped 23 h ahead":
        return struct.pack(">Q", t + 23 * HOUR_US) + rng.randbytes(40)
    return b"\xfd" * 100


@pytest.mark.parametrize("kind", ["unknown record 23 h ahead", "stranger a year ahead", "fake header",
                                  "random bytes stamped 23 h ahead", "100 x 0xFD"])
def test_damage_before_every_record_costs_a_bounded_amount_of_work(tmp_path: Path, kind: str,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """Crafted damage before every single record: all read, and the work per record stays bounded (packets
    checked one by one, and bytes searched vectorised, per byte of the file): no search runs far ahead of
    the next record, whatever the bytes."""
    recs = head(3000)
    rng = random.Random(kind)
    # Strangers (valid records, which vote on times) before every third record only: evenly alternating
    # timelines give no majority, and the first record's wins (documented).
    every = 3 if kind == "stranger a year ahead" else 1
    path = write_parts(tmp_path / "every.tlog", [p for i, rec in enumerate(recs) for p in (
        (before_every_record(kind, rec, rng), rec) if i % every == 0 else (rec,))])
    checks, scanned = [0], [0]
    real_status, real_candidates = tlog.packet_status, tlog.header_candidates

    def counting_status(buf: bytes | bytearray, pos: int) -> tuple[int, int, int, int, int]:
        checks[0] += 1
        return real_status(buf, pos)

    def counting_candidates(buf: bytes | bytearray, start: int, end: int, offset: int = 0) -> Any:
        scanned[0] += max(0, end - start)
        return real_candidates(buf, start, end, offset)

    monkeypatch.setattr(tlog, "packet_status", counting_status)
    monkeypatch.setattr(tlog, "header_candidates", counting_candidates)
    got, counters = read(path)
    exactly(got, recs)
    assert sum(counters.values()) >= len(recs) // every - 10
    assert checks[0] / len(recs) < 40, checks[0]
    assert scanned[0] / path.stat().st_size < 16, scanned[0]


# -- is it a tlog? -------------------------------------------------------------------------

@pytest.mark.parametrize("stray", [1, 3, 7, 8, 9, 15, 40])
def test_a_valid_head_followed_by_stray_bytes(tmp_path: Path, stray: int) -> None:
    recs = head(1)
    got, counters = read(write_parts(tmp_path / "one.tlog", [*recs, random.Random(stray).randbytes(stray)]))
    exactly(got, recs)
    assert sum(counters.values()) == 1 and set(counters) <= {"tlog_garbage", "tlog_truncated"}


def test_a_single_record_behind_garbage_with_stray_bytes_at_the_end(tmp_path: Path) -> None:
    recs = head(1)
    got, counters = read(write_parts(tmp_path / "one.tlog", [random.Random(1).randbytes(5000), *recs, b"\x01\x02"]))
    exactly(got, recs)
    assert counters == {"tlog_garbage": 1, "tlog_truncated": 1}  # 2 bytes at the end: a cut-off record


@pytest.mark.parametrize("prefix", [4097, 100_000, (1 << 20) + 5, 5 << 20], ids=lambda n: f"{n}B")
@pytest.mark.parametrize("kind", ["random", "zeros", "0xFD"])
def test_a_valid_log_behind_a_long_garbage_prefix(tmp_path: Path, prefix: int, kind: str) -> None:
    recs = head(20_000)  # ~1 MB: beyond the first MiB, the samples across the file find it
    got, counters = read(write_parts(tmp_path / "late.tlog", [JUNK[kind](prefix), *recs]))
    exactly(got, recs)
    assert counters == {"tlog_garbage": 1}


def not_a_tlog(path: Path, *texts: str) -> None:
    with pytest.raises(LogFileError) as err:
        TlogReader(path, Counters()).start()
    for t in texts:
        assert t in str(err.value), str(err.value)


def test_big_files_that_are_not_tlogs_are_still_refused(tmp_path: Path) -> None:
    raw = b"".join(p for _, p in head(60_000))  # a raw MAVLink stream of ~2 MB, without timestamps
    (tmp_path / "raw.bin").write_bytes(raw)
    not_a_tlog(tmp_path / "raw.bin", "not a tlog", "without timestamps")
    (tmp_path / "noise.bin").write_bytes(random.Random(2).randbytes(3 << 20))
    not_a_tlog(tmp_path / "noise.bin", "not a tlog", "unrecognised binary data")
    (tmp_path / "text.txt").write_text("t,lat,lon\n1,47.39,8.54\n" * 100_000)
    not_a_tlog(tmp_path / "text.txt", "not a tlog", "text file")
    (tmp_path / "fd.bin").write_bytes(b"\xfd" * (3 << 20))
    not_a_tlog(tmp_path / "fd.bin", "not a tlog")


# -- end to end: the replay's conflict events ----------------------------------------------

def replay_events(path: Path) -> tuple[list[dict[str, Any]], dict[str, int]]:
    out = io.StringIO()
    counters = Counters()
    replay(path, load_config(SEED4_CONFIG.read_text()), counters, [JsonLinesSink(out)])
    events = [json.loads(line) for line in out.getvalue().splitlines()]
    return [e for e in events if e["event"] != "summary"], counters.as_dict()


def mutate_seed4(kind: str) -> list[bytes | Rec]:
    recs = list(seed4())
    rng = random.Random(kind)
    parts: list[bytes | Rec] = []
    n_positions = 0
    for i, rec in enumerate(recs):
        is_position = rec[1][0] == 0xFD and rec[1][7] == 33
        n_positions += is_position
        if kind == "stranger a year ahead" and i % 500 == 250:
            parts.append((rec[0] + YEAR_US, heartbeat(201)))
        elif kind == "unknown 23 h ahead" and i % 300 == 150:
            parts.append(struct.pack(">Q", rec[0] + 23 * HOUR_US) + unknown_v2(60_001, rng.randbytes(8))
                         + rng.randbytes(2))
        elif kind == "fake headers" and is_position and n_positions % 4 == 0:
            parts.append(fake_header(rec[0], blob(rec)))
        elif kind == "magic runs" and i % 5000 == 2500:
            parts.append(rng.choice([b"\xfd", b"\xfe"]) * rng.randrange(1000, 100_000))
        parts.append(rec)
    return parts


@pytest.fixture(scope="module")
def clean_events() -> list[dict[str, Any]]:
    events, counters = replay_events(SEED4_TLOG)
    assert counters == {} and any(e["event"] == "conflict" for e in events)
    return events


@pytest.mark.parametrize("kind", ["stranger a year ahead", "unknown 23 h ahead", "fake headers", "magic runs"])
def test_replay_of_a_damaged_log_gives_the_clean_events(tmp_path: Path, kind: str,
                                                        clean_events: list[dict[str, Any]]) -> None:
    path = write_parts(tmp_path / "damaged.tlog", mutate_seed4(kind))
    got, _ = read(path)
    exactly(got, seed4())
    events, counters = replay_events(path)
    assert events == clean_events
    assert set(counters) & {"tlog_bad_timestamp", "tlog_garbage"}, counters
