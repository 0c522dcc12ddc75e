"""Live ingest at airspace scale (issue 11): many datagrams a call, hot messages decoded in blocks.

The links of the run loop read UDP with one ``recvmmsg`` for many datagrams, frame them in
compiled code (:mod:`adapters.udp_batch`) and deliver GLOBAL_POSITION_INT / ADSB_VEHICLE
undecoded (``raw_ids``); the run loop makes runs of those into blocks by the tlog reader's walk
and takes them as replay does (:class:`adapters.runner._LiveFeed`).  The references are the
paths they stand in for: ``recvfrom`` and the per-datagram framer with pymavlink's decode, and a
replay of the live record.  Real parts: real sockets on loopback, a real sender process.
"""

from __future__ import annotations

import io
import json
import random
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from adapters import udp_batch
from adapters.clock import WallClock
from adapters.decode import Translator
from adapters.framing import MavlinkFramer, _tables
from adapters.links import LinkPacket, MavlinkLink
from adapters.mav import mavlink
from adapters.output import JsonLinesSink
from adapters.runner import Pipeline, replay, run_live
from adapters.tlog import TlogReader
from gcs.config import load_config
from gcs.counters import Counters
from sitl_fixtures.airspace import busy_airspace, config_toml
from sitl_fixtures.record import record_tlog

ROOT = Path(__file__).resolve().parent.parent
HOT = Translator.HOT_IDS
WAIT_S = 30.0

pytestmark = pytest.mark.skipif(not udp_batch.AVAILABLE, reason="recvmmsg is Linux's")


# --------------------------------------------------------------------------- packets

def _mav(sysid: int, compid: int = 1) -> Any:
    return mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)


def _adsb(mav: Any, rng: random.Random, **kw: Any) -> bytes:
    msg = mav.adsb_vehicle_encode(rng.randrange(1, 1 << 24), 473977420 + rng.randrange(-10**6, 10**6),
                                  85455940 + rng.randrange(-10**6, 10**6), rng.choice((0, 1)),
                                  rng.randrange(0, 200_000), rng.randrange(0, 36000), rng.randrange(0, 3000),
                                  rng.randrange(-500, 500), b"ABC%04d" % rng.randrange(10_000), 0, 1,
                                  rng.choice((0x1FF, 0x1F, 0x7)), 0)
    return bytes(msg.pack(mav, **kw))


def _gpi(mav: Any, rng: random.Random, **kw: Any) -> bytes:
    msg = mav.global_position_int_encode(rng.randrange(1 << 31), 473977000 + rng.randrange(10**5), 85456000,
                                         500000, 20000, rng.randrange(-900, 900), rng.randrange(-900, 900), 0, 9000)
    return bytes(msg.pack(mav, **kw))


def _heartbeat(mav: Any) -> bytes:
    return bytes(mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                                      mavlink.MAV_STATE_ACTIVE).pack(mav))


def _attitude(mav: Any) -> bytes:
    return bytes(mav.attitude_encode(1000, 0.1, -0.2, 1.5, 0.0, 0.0, 0.0).pack(mav))


def _signed(rng: random.Random) -> bytes:
    mav = _mav(rng.randrange(1, 200))
    mav.signing.secret_key = bytes(range(32))
    mav.signing.sign_outgoing = True
    mav.signing.link_id = 1
    return _adsb(mav, rng)


def _bad_crc(packet: bytes) -> bytes:
    return packet[:-1] + bytes([packet[-1] ^ 0x5A])


def random_datagram(rng: random.Random) -> bytes:
    """One datagram of a mix: mostly clean hot packets, and every kind of thing that is not clean."""
    mav = _mav(rng.randrange(1, 250))
    kind = rng.randrange(16)
    if kind < 6:
        return _adsb(mav, rng)
    if kind == 6:
        return _gpi(mav, rng)
    if kind == 7:  # several packets, hot and not
        return b"".join(rng.choice((_adsb, _gpi))(mav, rng) if rng.random() < 0.6 else
                        rng.choice((_heartbeat, _attitude))(mav) for _ in range(rng.randrange(2, 6)))
    if kind == 8:
        return _adsb(mav, rng, force_mavlink1=True)
    if kind == 9:
        return _signed(rng)
    if kind == 10:
        return _bad_crc(_adsb(mav, rng))
    if kind == 11:  # a message id no dialect has
        p = _gpi(mav, rng)
        return p[:7] + b"\xaa\xbb\x7f" + p[10:]
    if kind == 12:  # cut off
        p = _adsb(mav, rng)
        return p[:rng.randrange(1, len(p))]
    if kind == 13:
        return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 80)))
    if kind == 14:  # a good packet, then junk
        return _adsb(mav, rng) + b"\x00junk"
    return _heartbeat(mav)


# --------------------------------------------------------------------------- reading and framing

def test_a_batch_read_gives_each_datagram_and_its_sender_as_recvfrom_does() -> None:
    families = [(socket.AF_INET, "127.0.0.1")]
    if socket.has_ipv6:
        families.append((socket.AF_INET6, "::1"))
    for family, host in families:
        rx_batch, rx_one = (socket.socket(family, socket.SOCK_DGRAM) for _ in range(2))
        senders = [socket.socket(family, socket.SOCK_DGRAM) for _ in range(3)]
        try:
            for s in (rx_batch, rx_one, *senders):
                s.bind((host, 0))
            rx_batch.setblocking(False)
            rx_one.setblocking(False)
            rng = random.Random(4)
            sent = []
            for i in range(150):
                k = rng.choice((0, 0, 0, 1, 2))
                data = b"" if i == 7 else bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
                for rx in (rx_batch, rx_one):
                    senders[k].sendto(data, rx.getsockname())
                sent.append(data)
            time.sleep(0.2)
            reader = udp_batch.DatagramReader(count=64, size=2048)
            got: list[tuple[bytes, Any]] = []
            runs: list[tuple[int, int, Any]] = []
            while (m := reader.read(rx_batch)) > 0:
                got.extend((reader.datagram(i), reader.source(i)) for i in range(m))
                runs.extend((a + len(got) - m, b + len(got) - m, src) for a, b, src in reader.senders(m))
            assert reader.read(rx_batch) == 0  # none waiting
            expected = []
            while True:
                try:
                    expected.append(rx_one.recvfrom(2048))
                except BlockingIOError:
                    break
            assert [d for d, _ in got] == sent
            assert got == expected
            # the runs of one sender tile the datagrams, each run one sender, neighbours different
            assert [i for a, b, _ in runs for i in range(a, b)] == list(range(len(got)))
            assert all(src == got[i][1] for a, b, src in runs for i in range(a, b))
        finally:
            for s in (rx_batch, rx_one, *senders):
                s.close()


def _frame(datagrams: list[bytes]) -> tuple[list[int], list[tuple[int, bytes, int, int, int]]]:
    size = 512
    data = np.zeros(size * len(datagrams), dtype=np.uint8)
    for i, d in enumerate(datagrams):
        data[i * size:i * size + len(d)] = np.frombuffer(d, dtype=np.uint8)
    t = _tables()
    kind, cols, n = udp_batch.frame(data, size, np.array([len(d) for d in datagrams], dtype=np.int64),
                                    len(datagrams), t.known_extra, t.crc)
    packets = [(int(cols[0, k]), data[cols[1, k]:cols[1, k] + cols[2, k]].tobytes(), int(cols[3, k]),
                int(cols[4, k]), int(cols[5, k])) for k in range(n)]
    return kind.tolist(), packets


def test_frame_takes_only_datagrams_of_whole_good_unsigned_mavlink2_packets() -> None:
    rng = random.Random(1)
    v, w = _mav(7), _mav(9, 3)
    a, g, h = _adsb(v, rng), _gpi(w, rng), _heartbeat(v)
    datagrams = [a, g + h + a, _adsb(v, rng, force_mavlink1=True), _signed(rng), _bad_crc(a), a[:20], a + b"\x00",
                 b"", b"\xfd", a[:7] + b"\xaa\xbb\x7f" + a[10:], h]
    kind, packets = _frame(datagrams)
    C, S, E = udp_batch.CLEAN, udp_batch.SLOW, udp_batch.EMPTY
    assert kind == [C, C, S, S, S, S, S, E, S, S, C]
    assert packets == [(0, a, 246, 7, 1), (1, g, 33, 9, 3), (1, h, 0, 7, 1), (1, a, 246, 7, 1), (10, h, 0, 7, 1)]


def test_frame_agrees_with_the_framer_on_random_datagrams() -> None:
    """Every clean datagram's packets are what the per-datagram framer finds in it, with no fault."""
    rng = random.Random(2)
    datagrams = [random_datagram(rng) for _ in range(3000)]
    kind, packets = _frame(datagrams)
    assert udp_batch.CLEAN in kind and udp_batch.SLOW in kind
    for d, data in enumerate(datagrams):
        faults: list[str] = []
        msgs = MavlinkFramer(lambda k, p, f=faults: f.append(k)).feed(data, datagram=True)
        if kind[d] == udp_batch.CLEAN:
            assert not faults
            assert [bytes(m.get_msgbuf()) for m in msgs] == [p for i, p, *_ in packets if i == d]
        elif kind[d] == udp_batch.SLOW:
            is_v2_unsigned = bool(msgs) and all(bytes(m.get_msgbuf())[:1] == b"\xfd" and
                                                not bytes(m.get_msgbuf())[2] for m in msgs)
            assert faults or not is_v2_unsigned  # not clean: damage, MAVLink 1, or signed


def test_the_framers_raw_lane_gives_the_packets_and_faults_of_its_decoding_lane() -> None:
    """A stream (TCP) cut at random: with ``raw_ids`` the hot packets come as their bytes (runs of clean packets
    found by a compiled walk), the rest the same: the same packets, in order, and the same faults."""
    rng = random.Random(3)
    stream = b"".join(random_datagram(rng) for _ in range(1500))
    results = []
    by_walk: list[int] = []
    for raw_ids in (frozenset(), HOT):
        faults: list[str] = []
        framer = MavlinkFramer(lambda k, p, f=faults: f.append(k), raw_ids)
        if raw_ids:  # observes how many packets the compiled walk of a stream takes; they are taken for real
            walk = framer._walk[0]

            def walked(*args: Any, walk: Any = walk) -> Any:
                got = walk(*args)
                by_walk.append(got[1])
                return got

            framer._walk = (walked, *framer._walk[1:])
        out: list[bytes] = []
        undecoded = 0
        pos, cut = 0, random.Random(5)
        while pos < len(stream):
            step = cut.randrange(1, 400)
            for m in framer.feed(stream[pos:pos + step]):
                undecoded += isinstance(m, bytes)
                out.append(m if isinstance(m, bytes) else bytes(m.get_msgbuf()))
            pos += step
        results.append((out, faults, undecoded))
    (plain, plain_faults, none), (raw, raw_faults, undecoded) = results
    assert raw == plain and raw_faults == plain_faults
    assert len(plain) > 1000 and len(plain_faults) > 100
    assert none == 0 and undecoded > 500
    assert sum(by_walk) > 300  # the compiled walk took runs of them


# --------------------------------------------------------------------------- a link, both ways

@contextmanager
def _link(raw_ids: frozenset[int], counters: Counters) -> Iterator[tuple[MavlinkLink, list[LinkPacket]]]:
    got: list[LinkPacket] = []
    lock = threading.Lock()

    def many(packets: list[LinkPacket]) -> None:
        with lock:
            got.extend(packets)

    link = MavlinkLink("udpin:127.0.0.1:0", lambda p: many([p]), WallClock(), counters, raw_ids=raw_ids,
                       batch_sink=many, heartbeat_period_s=3600.0)
    with link:
        yield link, got


def _wait(cond: Callable[[], bool], what: str) -> None:
    end = time.monotonic() + WAIT_S
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


def test_a_link_reading_many_datagrams_a_call_delivers_what_one_at_a_time_does() -> None:
    """The same datagrams from five senders (one of them a junk source, sampled) to a link on the batch
    path and to one on the reference path (``recvfrom``, the framer, pymavlink's decode): the same
    packets, in order, from the same systems, and the same counters."""
    rng = random.Random(6)
    plan: list[tuple[int, bytes]] = []
    for i in range(4000):
        if 1000 <= i < 1200:
            plan.append((4, bytes(rng.randrange(256) for _ in range(30))))  # a junk source's run
        else:
            plan.append((rng.choice((0, 0, 0, 1, 2, 3)), random_datagram(rng)))
    plan.append((4, _adsb(_mav(5), rng)))  # the junk source is clean again
    plan.append((0, _heartbeat(_mav(250))))  # the end
    c_batch, c_one = Counters(), Counters()
    sizes: list[int] = []
    with _link(HOT, c_batch) as (batch_link, batch_got), _link(frozenset(), c_one) as (one_link, one_got):
        assert batch_link._batch is not None and one_link._batch is None
        read = batch_link._batch.read

        def seen(sock: socket.socket) -> int:  # observes the batch sizes, reads for real
            m = read(sock)
            sizes.append(m)
            return m

        batch_link._batch.read = seen  # type: ignore[method-assign]
        senders = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(5)]
        try:
            for i, (k, data) in enumerate(plan):
                for link in (batch_link, one_link):
                    assert link.local_address is not None
                    senders[k].sendto(data, link.local_address)
                if i % 40 == 39:  # bursts the kernel's receive buffer holds (it may be small: rmem_max)
                    time.sleep(0.004)

            def ended(got: list[LinkPacket]) -> Callable[[], bool]:
                return lambda: bool(got) and got[-1].sysid == 250

            _wait(ended(batch_got), "the batch link's last packet")
            _wait(ended(one_got), "the other link's last packet")
        finally:
            for s in senders:
                s.close()
    assert max(sizes) > 1  # many datagrams a call
    assert [(p.packet, p.sysid) for p in batch_got] == [(p.packet, p.sysid) for p in one_got]
    assert all(p.msg is not None for p in one_got)
    raw = [p for p in batch_got if p.msg is None]
    assert raw and all(p.packet[7] | p.packet[8] << 8 in HOT and p.packet[0] == 0xFD for p in raw)
    assert all(bytes(p.msg.get_msgbuf()) == p.packet for p in batch_got if p.msg is not None)
    assert c_batch.as_dict() == c_one.as_dict()
    assert {"bad_crc", "link_garbage", "link_unknown_message", "link_junk_skipped"} <= set(c_one.as_dict())
    assert batch_link.received == one_link.received == len(one_got)


def test_a_raw_link_packet_built_slot_by_slot_is_the_constructors() -> None:
    from adapters.links import _NEW_PACKET, _SET_PACKET

    pkt = _NEW_PACKET(LinkPacket)
    for setter, value in zip(_SET_PACKET, (1.5, "udpin:x", None, b"\xfd\x01"), strict=True):
        setter(pkt, value)
    ref = LinkPacket(1.5, "udpin:x", None, b"\xfd\x01")
    assert pkt == ref and hash(pkt) == hash(ref) and repr(pkt) == repr(ref)


# --------------------------------------------------------------------------- the run loop

def _events(text: str) -> list[dict[str, Any]]:
    return [e for e in map(json.loads, text.splitlines()) if e["event"] != "summary"]


@pytest.mark.slow
def test_a_busy_live_airspace_is_taken_in_blocks_and_replays_to_its_live_events(tmp_path: Path,
                                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """1,000 ADS-B tracks streamed over UDP by a separate process at 3x into ``run_live`` (its clock
    at 3x too): the loop takes blocks, and a replay of the record, either way, gives its events."""
    tlog = tmp_path / "busy.tlog"
    record_tlog(busy_airspace(1000, seed=3, duration_s=12.0), tlog)
    cfg_text = config_toml() + "\n[input]\nmax_tracks = 100000\n"
    block_rows: list[int] = []
    step_block = Pipeline.step_block

    def observed(self: Pipeline, block: Any, decoder: Any) -> None:  # counts, then takes it for real
        block_rows.append(len(block))
        step_block(self, block, decoder)

    monkeypatch.setattr(Pipeline, "step_block", observed)
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    record = tmp_path / "live.tlog"
    live = io.StringIO()
    start = time.time() + 1.0
    sender = subprocess.Popen([sys.executable, "-m", "sitl_fixtures.stream", str(tlog), f"127.0.0.1:{port}",
                               "--speed", "3", "--start-unix-s", repr(start)], cwd=ROOT, stdout=subprocess.PIPE,
                              text=True)
    stop = threading.Event()
    # stopped while the traffic still flows: a replay cannot know of cycles run after the last packet
    timer = threading.Timer(start - time.time() + 12.0 / 3 - 0.7, stop.set)
    timer.start()
    try:
        counters = Counters()
        summary = run_live([f"udpin:127.0.0.1:{port}"], load_config(cfg_text), counters, [JsonLinesSink(live)],
                           record=record, stop=stop, time_scale=3.0)
    finally:
        timer.cancel()
        out, _ = sender.communicate(timeout=60)
    sent = int(out.strip())
    with TlogReader(record, Counters(), want_ids=()) as reader:
        received = sum(1 for r in reader if (r.sysid, r.compid) != (255, 190))
    assert summary["records"] == received and sent * 0.7 < received < sent  # every packet received taken
    assert sum(block_rows) > received // 2 and max(block_rows) >= 32
    live_events = _events(live.getvalue())
    assert sum(e["event"] == "conflict" for e in live_events) > 100
    monkeypatch.undo()
    for array_decode in (True, False):
        again = io.StringIO()
        replay(record, load_config(cfg_text), Counters(), [JsonLinesSink(again)], array_decode=array_decode)
        assert _events(again.getvalue()) == live_events
