"""The MAVLink framer (adapters/framing.py) on real pymavlink packets and on junk of every kind."""

from __future__ import annotations

import random
from collections.abc import Callable
from itertools import pairwise
from typing import Any

import numpy as np
import pytest

from adapters import framing
from adapters.framing import (
    BAD_CRC,
    NOT_A_HEADER,
    OK,
    SHORT,
    UNKNOWN_ID,
    MavlinkFramer,
    crc_ok,
    header_candidates,
    packet_status,
)
from adapters.mav import mavlink
from gcs.counters import Counters

SECRET = bytes(range(32))


# --------------------------------------------------------------------------- real packets

def sender(sysid: int = 3, compid: int = 7, signed: bool = False) -> Any:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if signed:
        mav.signing.secret_key = SECRET
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 1
        mav.signing.timestamp = 1_000_000
    return mav


def one_of_each(rng: random.Random, zero: bool = False) -> list[Any]:
    """A pymavlink message of every type of the dialect, with random (or all-zero) fields."""
    parser = mavlink.MAVLink(None)
    msgs = []
    for msgid, mtype in sorted(mavlink.mavlink_map.items()):
        payload = bytes(mtype.unpacker.size) if zero else rng.randbytes(mtype.unpacker.size)
        header = bytes([len(payload), 0, 0, 0, 3, 7, msgid & 0xFF, msgid >> 8 & 0xFF, msgid >> 16])
        crc = mavlink.x25crc(header + payload + bytes([mtype.crc_extra])).crc
        frame = bytearray(b"\xfd" + header + payload + bytes([crc & 0xFF, crc >> 8]))
        msgs.append(parser.decode(frame))
    return msgs


def packets_of_every_type(seed: int = 1) -> list[tuple[str, bytes]]:
    """``(label, packet)``: every message type packed by pymavlink as MAVLink 2 (trimmed),
    MAVLink 2 signed, MAVLink 1 (ids < 256), and with an all-zero payload (trimmed to 1 byte)."""
    rng = random.Random(seed)
    plain, signed = sender(), sender(signed=True)
    out: list[tuple[str, bytes]] = []
    for msg in one_of_each(rng):
        out.append((f"{msg.get_type()} v2", bytes(msg.pack(plain))))
        out.append((f"{msg.get_type()} v2 signed", bytes(msg.pack(signed))))
        if msg.get_msgId() < 256:
            out.append((f"{msg.get_type()} v1", bytes(msg.pack(plain, force_mavlink1=True))))
    for msg in one_of_each(rng, zero=True):
        out.append((f"{msg.get_type()} v2 zero", bytes(msg.pack(plain))))
    return out


PACKETS = packets_of_every_type()


def position(mav: Any, n: int, v1: bool = False) -> bytes:
    msg = mav.global_position_int_encode(n, 473977000 + n, 85456000, 500000, 20000, 100, -200, 0, 9000)
    return bytes(msg.pack(mav, force_mavlink1=v1))


def same_message(got: Any, packet: bytes) -> bool:
    ref = mavlink.MAVLink(None).decode(bytearray(packet))
    return bool(got.get_type() == ref.get_type() and bytes(got.get_msgbuf()) == packet
                and got.get_payload() == ref.get_payload() and got.get_header().__dict__ == ref.get_header().__dict__
                and repr(got.to_dict()) == repr(ref.to_dict()))


def test_the_packets_cover_every_message_type_in_each_form() -> None:
    labels = [label for label, _ in PACKETS]
    n_types = len(mavlink.mavlink_map)
    assert sum(label.endswith(" v2") for label in labels) == n_types
    assert sum(label.endswith(" v2 signed") for label in labels) == n_types
    assert sum(label.endswith(" v1") for label in labels) == sum(i < 256 for i in mavlink.mavlink_map)
    # trimming: every all-zero payload is one byte long; many random ones are shorter than full
    assert all(p[1] == 1 for label, p in PACKETS if label.endswith("zero"))


# --------------------------------------------------------------------------- one packet

def test_every_real_packet_checks_out_and_decodes_as_pymavlink_decodes_it() -> None:
    for datagram in (False, True):
        framer = MavlinkFramer(Counters().problem)
        for label, packet in PACKETS:
            status, length, msgid, sysid, compid = packet_status(packet, 0)
            assert (status, length, sysid, compid) == (OK, len(packet), 3, 7), label
            got = framer.feed(packet, datagram=datagram)
            assert len(got) == 1 and same_message(got[0], packet), label
            assert got[0].get_msgId() == msgid, label


def test_every_real_packet_is_found_at_any_offset_of_a_buffer() -> None:
    buf = b"\x00\x01" + b"".join(p for _, p in PACKETS)
    starts = [2]
    for _, p in PACKETS:
        starts.append(starts[-1] + len(p))
    cands = header_candidates(buf, 0, len(buf))
    assert set(starts[:-1]) <= set(cands.tolist())
    assert cands[crc_ok(buf, cands)].tolist() == starts[:-1]


def test_a_damaged_packet_never_checks_out() -> None:
    rng = random.Random(2)
    for label, packet in PACKETS[::3]:
        for _ in range(3):
            i = rng.randrange(1, len(packet) - (13 if "signed" in label else 0))
            bad = bytearray(packet)
            bad[i] ^= 1 << rng.randrange(8)
            assert packet_status(bad, 0)[0] in (BAD_CRC, NOT_A_HEADER, UNKNOWN_ID, SHORT), (label, i)
            counters = Counters()
            assert MavlinkFramer(counters.problem).feed(bytes(bad), datagram=True) == [], (label, i)
            assert counters.total() == 1


def test_packet_status_of_each_kind_of_start() -> None:
    mav = sender()
    p = position(mav, 1)
    assert packet_status(p, 0)[:3] == (OK, 40, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
    assert packet_status(p[:-1] + bytes([p[-1] ^ 1]), 0)[0] == BAD_CRC
    assert packet_status(p[:20], 0) == (SHORT, 40, 33, 3, 7)
    assert packet_status(p[:5], 0) == (SHORT, 0, 0, 0, 0)
    assert packet_status(b"\xfd\x05\x02" + p[3:], 0)[0] == NOT_A_HEADER  # unknown incompat flag
    assert packet_status(b"\xfd\x00" + p[2:], 0)[0] == NOT_A_HEADER  # v2 never trims to nothing
    assert packet_status(p[:7] + b"\xaa\xbb\x7f" + p[10:], 0)[:3] == (UNKNOWN_ID, 40, 0x7FBBAA)
    assert packet_status(b"\x00" + p, 0)[0] == NOT_A_HEADER
    assert packet_status(b"\x00" + p, 1)[0] == OK
    v1 = position(mav, 2, v1=True)
    assert packet_status(v1, 0)[:2] == (OK, 36)
    assert packet_status(b"\xfe\x1d" + v1[2:], 0)[0] == NOT_A_HEADER  # longer than GLOBAL_POSITION_INT
    assert packet_status(b"\xfe" * 300, 0)[0] == NOT_A_HEADER  # DEBUG (254) has 9 bytes, not 254
    assert packet_status(b"", 0)[0] == SHORT


# --------------------------------------------------------------------------- many positions

def junk_mix(rng: random.Random, n_parts: int) -> bytes:
    mav = sender()
    parts: list[bytes] = []
    for i in range(n_parts):
        k = rng.random()
        if k < 0.25:
            parts.append(position(mav, i, v1=rng.random() < 0.3))
        elif k < 0.35:
            parts.append(rng.choice(PACKETS)[1])
        elif k < 0.5:
            parts.append(bytes([rng.choice((0xFD, 0xFE))]) * rng.randint(1, 300))
        elif k < 0.7:
            parts.append(rng.randbytes(rng.randint(1, 300)))
        elif k < 0.85:
            parts.append(fake_header(rng, rng.randint(1, 255)))
        else:
            parts.append(position(mav, i)[:rng.randint(1, 39)])
    return b"".join(parts)


def fake_header(rng: random.Random, plen: int) -> bytes:
    """A plausible header (known id, allowed length) whose payload and CRC are random."""
    if rng.random() < 0.5:
        msgid = rng.choice([i for i in mavlink.mavlink_map if i < 256 and mavlink.mavlink_map[i].unpacker.size >= 8])
        plen = min(plen, mavlink.mavlink_map[msgid].unpacker.size)
        return bytes([0xFE, plen, 0, 3, 7, msgid]) + rng.randbytes(rng.randint(0, plen + 2))
    msgid = rng.choice(list(mavlink.mavlink_map))
    return (bytes([0xFD, plen, rng.randint(0, 1), 0, 0, 3, 7, msgid & 0xFF, msgid >> 8 & 0xFF, msgid >> 16])
            + rng.randbytes(rng.randint(0, plen + 2)))


@pytest.mark.parametrize("seed", range(6))
def test_candidates_and_crcs_agree_with_packet_status_at_every_position(seed: int) -> None:
    rng = random.Random(seed)
    buf = junk_mix(rng, 60)
    status = [packet_status(buf, p)[0] for p in range(len(buf))]
    for offset in (0, 8):
        cands = header_candidates(buf, 0, len(buf) - offset, offset)
        assert cands.tolist() == [p for p in range(len(buf) - offset) if status[p + offset] in (OK, BAD_CRC, SHORT)]
    cands = header_candidates(bytearray(buf), 0, len(buf))
    ok = cands[crc_ok(buf, cands)].tolist()
    assert ok == [p for p in range(len(buf)) if status[p] == OK]
    assert len(ok) >= 10
    # a window of the buffer: the same positions, restricted
    lo, hi = len(buf) // 3, 2 * len(buf) // 3
    assert header_candidates(buf, lo, hi).tolist() == [p for p in cands.tolist() if lo <= p < hi]


def test_dense_candidates_get_their_crcs_checked_all_at_once_the_same() -> None:
    # crafted headers every few bytes, with valid packets among them: crc_ok takes its
    # vectorised prefix-CRC path, which must agree with packet_status one by one
    rng = random.Random(7)
    mav = sender()
    parts = []
    for i in range(400):
        parts.append(bytes([0xFD, rng.randint(1, 255), 0, 0, 0, 1, 1, 33, 0, 0]))
        if i % 7 == 0:
            parts.append(position(mav, i, v1=i % 2 == 0))
        if i % 11 == 0:
            parts.append(rng.choice(PACKETS)[1])
    buf = b"".join(parts)
    cands = header_candidates(buf, 0, len(buf))
    assert len(cands) * 40 > len(buf)  # dense
    want = [p for p in cands.tolist() if packet_status(buf, p)[0] == OK]
    assert len(want) >= 60
    assert cands[crc_ok(buf, cands)].tolist() == want


# --------------------------------------------------------------------------- the framer under junk

JUNK: dict[str, Callable[[random.Random], bytes]] = {
    "0xFD run": lambda rng: b"\xfd" * rng.randint(1, 3000),
    "0xFE run": lambda rng: b"\xfe" * rng.randint(1, 3000),
    "random": lambda rng: rng.randbytes(rng.randint(1, 3000)),
    "fake header": lambda rng: fake_header(rng, 255)[:10],  # its length covers the next packet(s)
    "fake header, unknown id": lambda rng: bytes([0xFD, 200, 0, 0, 0, 3, 7, 0xAA, 0xBB, 0x7F]),
    "truncated packet": lambda rng: position(sender(), 99)[:rng.randint(1, 39)],
    "near-valid headers": lambda rng: b"".join(fake_header(rng, rng.randint(1, 60)) for _ in range(30)),
}


@pytest.mark.parametrize("kind", JUNK)
@pytest.mark.parametrize("datagram", [False, True], ids=["stream", "datagram"])
def test_every_valid_packet_comes_through_junk(kind: str, datagram: bool) -> None:
    rng = random.Random(kind)
    mav = sender()
    chunks = []
    for n in range(40):
        junk = JUNK[kind](rng)
        packet = position(mav, n, v1=n % 5 == 0)
        # in a datagram the junk goes before, after or around the packet; on a stream between
        chunks.append([junk + packet, packet + junk, junk + packet + junk][n % 3] if datagram else junk + packet)
    counters = Counters()
    framer = MavlinkFramer(counters.problem)
    got = [m.time_boot_ms for c in chunks for m in framer.feed(c, datagram=datagram)]
    if not datagram:  # a false start at the end waits for bytes that a live stream supplies
        got += [m.time_boot_ms for m in framer.feed(position(mav, 40) * 8)]
        assert got[40:] == [40] * 8
        got = got[:40]
    assert got == list(range(40))
    assert 40 <= counters.total() <= (80 if datagram else 40)  # once per bad run


@pytest.mark.parametrize("datagram", [False, True], ids=["stream", "datagram"])
def test_a_fake_header_whose_length_covers_the_next_packet_swallows_nothing(datagram: bool) -> None:
    mav = sender()
    p1, p2 = position(mav, 1), position(mav, 2)
    fakes = [
        p1[:7] + b"\xaa\xbb\x7f",  # an unknown id: its CRC cannot be checked
        bytes([0xFD, 60, 0, 0, 0, 3, 7, 33, 0, 0]),  # GLOBAL_POSITION_INT's id, 60 bytes long
        bytes([0xFE, 28, 0, 3, 7, 33]),  # MAVLink 1, its full length
    ]
    for fake in fakes:
        counters = Counters()
        framer = MavlinkFramer(counters.problem)
        got = framer.feed(p1 + fake + p2 + p2, datagram=datagram)
        assert [m.time_boot_ms for m in got] == [1, 2, 2], fake
        assert counters.total() == 1


def test_fault_counters_move_once_per_bad_run_under_the_kind_of_its_first_fault() -> None:
    mav = sender()
    p = [position(mav, n) for n in range(8)]
    stream = (p[0] + b"\x00\x01\x02" + b"\xfe" * 500 + p[1]  # garbage first: link_garbage
              + p[2][:-1] + b"\x00" + b"\xfd" * 100 + p[3]  # a bad CRC first: bad_crc
              + p[4][:7] + b"\xaa\xbb\x7f" + p[5]  # an unknown id: link_unknown_message
              + p[6] + p[7])
    counters = Counters()
    got = MavlinkFramer(counters.problem).feed(stream)
    assert [m.time_boot_ms for m in got] == [0, 1, 3, 5, 6, 7]
    assert counters.as_dict() == {"link_garbage": 1, "bad_crc": 1, "link_unknown_message": 1}


@pytest.mark.parametrize("byte", [0xFE, 0xFD, 0x00])
def test_a_64_kb_datagram_of_one_byte_yields_nothing_and_one_fault(byte: int) -> None:
    counters = Counters()
    framer = MavlinkFramer(counters.problem)
    assert framer.feed(bytes([byte]) * 65536, datagram=True) == []
    assert counters.total() == 1
    p = position(sender(), 5)
    assert [m.time_boot_ms for m in framer.feed(p, datagram=True)] == [5]  # nothing left over
    assert counters.total() == 1


def test_datagram_junk_before_and_after_a_packet_costs_it_nothing() -> None:
    mav = sender()
    p = position(mav, 7)
    for junk in (b"\xfe" * 1400, b"\xfd" * 1400, random.Random(1).randbytes(1400), p[:30]):
        for data in (junk + p, p + junk, junk + p + junk + p):
            counters = Counters()
            got = MavlinkFramer(counters.problem).feed(data, datagram=True)
            assert [m.time_boot_ms for m in got] == [7] * data.count(p), (junk[:4], len(data))
            assert counters.total() >= 1


@pytest.mark.parametrize("seed", range(4))
def test_a_stream_frames_the_same_however_it_is_cut(seed: int) -> None:
    rng = random.Random(seed)
    mav = sender()
    stream = junk_mix(rng, 50) + b"".join(position(mav, n) for n in range(10))

    def run(chunks: list[bytes]) -> tuple[list[bytes], dict[str, int]]:
        counters = Counters()
        framer = MavlinkFramer(counters.problem)
        return [bytes(m.get_msgbuf()) for c in chunks for m in framer.feed(c)], counters.as_dict()

    whole = run([stream])
    cuts = sorted(rng.sample(range(1, len(stream)), 60))
    assert run([stream[a:b] for a, b in pairwise([0, *cuts, len(stream)])]) == whole
    assert run([stream[i:i + 1] for i in range(len(stream))]) == whole
    expected = [p for p in range(len(stream)) if packet_status(stream, p)[0] == OK]
    assert len(whole[0]) <= len(expected) and len(whole[0]) >= 10


def test_the_tables_are_the_dialects() -> None:
    t = framing._tables()
    assert np.flatnonzero(t.known).tolist() == sorted(mavlink.mavlink_map)
    gpi = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
    assert t.extra[gpi] == mavlink.MAVLink_global_position_int_message.crc_extra
    assert np.flatnonzero(t.v1_len_ok.reshape(256, 256)[gpi]).tolist() == list(range(1, 29))


@pytest.mark.parametrize("size", [0, 1, 2, 15, 16, 17, 1400, 5000, 20_000, 70_000])
def test_the_prefix_crcs_are_the_crcs_of_every_prefix(size: int) -> None:
    data = random.Random(size).randbytes(size)
    prefix = framing._prefix_crc(np.frombuffer(data, dtype=np.uint8))
    assert len(prefix) == size + 1
    ends = sorted({0, size, *random.Random(1).sample(range(size + 1), min(size + 1, 300))})
    assert [int(prefix[i]) for i in ends] == [framing._crc16(data[:i], 0) if i else 0 for i in ends]


def test_candidates_one_in_two_bytes_take_the_vectorised_crc_path_and_agree() -> None:
    # 0xFE 0x01 repeated is a MAVLink 1 SYS_STATUS header at every other byte: the densest
    # plausible headers there are; valid packets among them must be found all the same
    mav = sender()
    buf = b"".join(b"\xfe\x01" * 150 + position(mav, n, v1=n % 2 == 1) for n in range(30))
    cands = header_candidates(buf, 0, len(buf))
    assert len(cands) > 80 + len(buf) // 25  # over crc_ok's threshold for its prefix-CRC path
    want = [p for p in cands.tolist() if packet_status(buf, p)[0] == OK]
    assert len(want) >= 30
    assert cands[crc_ok(buf, cands)].tolist() == want
    counters = Counters()
    got = MavlinkFramer(counters.problem).feed(buf, datagram=True)
    assert [m.time_boot_ms for m in got] == list(range(30))
    assert counters.total() == 30


@pytest.mark.parametrize("kind", JUNK)
def test_split_datagram_keeps_every_packet_behind_and_before_junk(kind: str) -> None:
    rng = random.Random(kind)
    mav = sender()
    p = [position(mav, n, v1=n % 2 == 1) for n in range(3)]
    j = [JUNK[kind](rng) for _ in range(3)]
    data = j[0] + p[0] + p[1] + j[1] + p[2] + j[2]
    packets, junk_bytes = framing.split_datagram(data)
    assert [data[s:s + ln] for s, ln, *_ in packets] == p
    assert [(msgid, sysid, compid) for _, _, msgid, sysid, compid in packets] == [(33, 3, 7)] * 3
    assert junk_bytes == sum(map(len, j))


def test_the_px4_gate_splitter_is_the_framers_a_fake_header_swallows_no_fleet_frame() -> None:
    from adapters.uplink_px4 import split_frames

    mav = sender(sysid=1, compid=1)
    hb = bytes(mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0).pack(mav))
    fake = bytes([0xFD, 200, 0, 0, 0, 1, 1, 0, 0, 0])  # a HEARTBEAT header 200 bytes long: covers the real one
    frames, junk_bytes = split_frames(fake + hb + b"\xfe" * 3000 + hb)
    assert frames == [(1, 1, 0, hb), (1, 1, 0, hb)]
    assert junk_bytes == len(fake) + 3000
    frames, junk_bytes = split_frames(hb[:-1] + bytes([hb[-1] ^ 1]))  # a bad CRC reaches no one
    assert (frames, junk_bytes) == ([], len(hb))


@pytest.mark.parametrize("datagram", [False, True], ids=["stream", "datagram"])
@pytest.mark.parametrize("cut", [1, 7, 13])
def test_a_cut_signature_does_not_swallow_the_next_packet(datagram: bool, cut: int) -> None:
    """A signed packet's signature is not covered by its CRC: cut short, it must not take its missing
    bytes from the packet after it.  The cut one is dropped (one fault), the next is delivered."""
    signed, plain = sender(signed=True), sender()
    cut_packet = position(signed, 1)[:-cut]
    after = [position(plain, n) for n in (2, 3)]
    counters = Counters()
    framer = MavlinkFramer(counters.problem)
    got = [m.time_boot_ms for m in framer.feed(cut_packet + b"".join(after), datagram=datagram)]
    assert got == [2, 3]
    assert counters["link_garbage"] == 1


def test_signed_packets_whose_signature_holds_a_magic_byte_come_through_whole() -> None:
    """Signatures are random bytes: a magic byte inside one is not a packet, on a stream read packet by
    packet too (nothing waits for more)."""
    signed = sender(signed=True)
    packets = [position(signed, n) for n in range(400)]
    with_magic = [p for p in packets if b"\xfd" in p[-13:] or b"\xfe" in p[-13:]]
    assert len(with_magic) >= 10
    framer = MavlinkFramer(Counters().problem)
    got = [m.time_boot_ms for p in packets for m in framer.feed(p)]
    assert got == list(range(400))
