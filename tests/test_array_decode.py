"""Replay's array decode (issue 11) against the per-record path it stands in for.

Blocks of hot records (GLOBAL_POSITION_INT, ADSB_VEHICLE) are framed in compiled code
(:meth:`TlogReader.blocks`), decoded as numpy structured arrays
(:meth:`Translator.translate_block`) and ingested as columns (:meth:`TrackStore.ingest_batch`).
The per-record path (``replay(..., array_decode=False)``) is the reference: on the canned logs, on
inputs of every kind of the fuzz harness (framing damage) and on logs of random payloads (bad
ICAO addresses, unflagged fields, headings out of range, absurd values, lat/lon sentinels, far
reports, garbage callsigns, extension bytes, repeated and backward times, signed packets, gcs's
own packets, new tracks beyond the track limit, an auto origin), the two give the same events,
summary and counters, and a byte-identical re-recording.  Each test also checks that blocks
were taken, so that an array path quietly switched off cannot pass.
"""

from __future__ import annotations

import importlib.util
import io
import random
import struct
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

from adapters.decode import Translator, wire_dtype
from adapters.framing import packet_status
from adapters.mav import mavlink
from adapters.output import JsonLinesSink
from adapters.recording import TlogWriter
from adapters.runner import replay
from adapters.tlog import PacketDecoder, RecordBlock, TlogReader
from gcs.config import InputConfig, StationConfig, load_config
from gcs.counters import Counters
from gcs.model import AltitudeKind, PositionBatch, PositionReport, Source
from gcs.tracks import TrackStore
from sitl_fixtures.airspace import config_toml
from sitl_fixtures.make_logs import CANNED

LOG = {c.name: c for c in CANNED}
HOT = Translator.HOT_IDS
GCS = (255, 190)
T0_US = 1_760_000_000_000_000
LAT0, LON0 = 47.3977, 8.5456  # the busy airspace's station


def _walk(path: Path) -> tuple[list[tuple[Any, ...]], dict[str, int], int]:
    """Every record as blocks() gives it, expanded; the counters; the records that came in blocks."""
    counters = Counters()
    out: list[tuple[Any, ...]] = []
    in_blocks = 0
    with TlogReader(path, counters, want_ids=None) as reader:
        for x in reader.blocks(HOT, GCS):
            if isinstance(x, RecordBlock):
                in_blocks += len(x)
                out.extend((int(x.time_us[k]) / 1e6, int(x.msgid[k]), int(x.sysid[k]), int(x.compid[k]), x.packet(k),
                            x.segment) for k in range(len(x)))
            else:
                out.append((x.time_s, x.msgid, x.sysid, x.compid, x.packet, x.segment))
    return out, counters.as_dict(), in_blocks


def _records(path: Path) -> tuple[list[tuple[Any, ...]], dict[str, int]]:
    counters = Counters()
    with TlogReader(path, counters, want_ids=None) as reader:
        out = [(r.time_s, r.msgid, r.sysid, r.compid, r.packet, r.segment) for r in reader]
    return out, counters.as_dict()


def _replay(path: Path, config_text: str, array_decode: bool, record: Path) -> tuple[str, dict[str, Any],
                                                                                   dict[str, int]]:
    out, counters = io.StringIO(), Counters()
    summary = replay(path, load_config(config_text), counters, [JsonLinesSink(out)], array_decode=array_decode,
                     record=record)
    return out.getvalue(), summary, counters.as_dict()


def _same_replay(path: Path, config_text: str, tmp: Path) -> str:
    """Replay ``path`` both ways; assert the same output, counters and record; the events."""
    a = _replay(path, config_text, False, tmp / "per_record.tlog")
    b = _replay(path, config_text, True, tmp / "blocks.tlog")
    assert b[2] == a[2]  # counters
    assert b[1] == a[1]  # summary
    assert b[0].splitlines() == a[0].splitlines()  # every event of every cycle, in order
    assert (tmp / "blocks.tlog").read_bytes() == (tmp / "per_record.tlog").read_bytes()
    return a[0]


# --------------------------------------------------------------------------- random payloads

def _pack(msg: Any, sysid: int, compid: int, rng: random.Random, extend: bool = False) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.seq = rng.randrange(256)
    packet = bytearray(msg.pack(mav))
    if extend:  # a newer dialect's extension bytes after the payload we know (pymavlink cuts them)
        plen = packet[1]
        extra = bytes(rng.randrange(256) for _ in range(rng.randint(1, 6)))
        packet = packet[:10 + plen] + extra
        packet[1] = plen + len(extra)
        crc = mavlink.x25crc(bytes(packet[1:]))
        crc.accumulate(bytes((msg.crc_extra,)))
        packet += struct.pack("<H", crc.crc)
    return bytes(packet)


def _latlon(rng: random.Random) -> tuple[int, int]:
    r = rng.random()
    if r < 0.03:
        return 0, 0  # no fix
    if r < 0.05:
        return 2**31 - 1, 2**31 - 1  # the unknown sentinel
    if r < 0.08:
        return rng.randint(-2**31, 2**31 - 1), rng.randint(-2**31, 2**31 - 1)  # anywhere (out of range)
    spread = 3.0 if r < 0.2 else 0.05  # some beyond the surely-in-range box, some beyond max_range_m
    return round((LAT0 + rng.uniform(-spread, spread)) * 1e7), round((LON0 + rng.uniform(-spread, spread)) * 1e7)


def _adsb(rng: random.Random, icaos: list[int]) -> Any:
    lat, lon = _latlon(rng)
    flags = 0
    for bit in (mavlink.ADSB_FLAGS_VALID_COORDS, mavlink.ADSB_FLAGS_VALID_ALTITUDE, mavlink.ADSB_FLAGS_VALID_HEADING,
                mavlink.ADSB_FLAGS_VALID_VELOCITY, mavlink.ADSB_FLAGS_VALID_CALLSIGN,
                mavlink.ADSB_FLAGS_VERTICAL_VELOCITY_VALID):
        if rng.random() < 0.9:
            flags |= bit
    icao = rng.choice(icaos) if rng.random() < 0.97 else rng.choice((0, 0x1000000, 0xFFFFFFFF))
    heading = rng.randrange(36000) if rng.random() < 0.95 else rng.randrange(36000, 65536)
    hor = rng.randrange(0, 30000) if rng.random() < 0.95 else rng.randrange(30000, 65536)
    ver = rng.randrange(-1500, 1500) if rng.random() < 0.95 else rng.randrange(-32768, 32768)
    alt = rng.randrange(-10_000, 3_000_000) if rng.random() < 0.95 else rng.randrange(-2**31, 2**31)
    callsign = rng.choice((b"", b"DLH4AB", b"SWR12  ", b"EZY\x00XYZ", b"\xff\xfe\x80ab", b"  ", b"N12345678"))
    return mavlink.MAVLink_adsb_vehicle_message(icao, lat, lon, rng.choice((0, 0, 1, 1, 2, 7)), alt, heading, hor, ver,
                                                callsign, rng.randrange(20), rng.randrange(256), flags,
                                                rng.randrange(65536))


def _gpi(rng: random.Random) -> Any:
    lat, lon = _latlon(rng)
    def v() -> int:
        return rng.randrange(-3000, 3000) if rng.random() < 0.97 else rng.randrange(-32768, 32768)
    return mavlink.MAVLink_global_position_int_message(rng.randrange(2**32), lat, lon,
                                                       rng.randrange(0, 2_000_000), rng.randrange(0, 500_000), v(),
                                                       v(), v(), rng.randrange(65536))


def random_log(path: Path, seed: int, records: int = 2500) -> None:
    """A log of mostly hot messages with random payloads and timing (see the module docstring)."""
    rng = random.Random(seed)
    icaos = [rng.randrange(1, 0x1000000) for _ in range(rng.choice((5, 40, 300)))]
    t_us = T0_US
    heartbeat = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                  0, 0, 0, 3)
    with TlogWriter(path) as w:
        for _ in range(records):
            r = rng.random()
            step = (0 if r < 0.1 else rng.randrange(1, 1000) if r < 0.3 else rng.randrange(1000, 400_000) if r < 0.97
                    else -rng.randrange(1, 900_000) if r < 0.985 else rng.randrange(1_000_000, 3_000_000))
            t_us += step
            kind = rng.random()
            sysid, compid = rng.choice((1, 1, 2, 3, 7)), 1
            if kind < 0.01:
                sysid, compid = GCS  # gcs's own, read back
            if kind < 0.55:
                msg = _adsb(rng, icaos)
            elif kind < 0.93:
                msg = _gpi(rng)
            else:
                msg = heartbeat
            packet = _pack(msg, sysid, compid, rng, extend=rng.random() < 0.03)
            if rng.random() < 0.01:  # a bad CRC
                packet = packet[:-1] + bytes((packet[-1] ^ 0x55,))
            if rng.random() < 0.01:  # signed (the reader's per-record path takes it)
                packet = bytes((packet[0], packet[1], 1)) + packet[3:] + bytes(13)
            w.write_raw(struct.pack(">Q", t_us) + packet)
            if rng.random() < 0.005:
                w.write_raw(bytes(rng.randrange(256) for _ in range(rng.randint(1, 40))))  # garbage


BUSY_TOML = config_toml() + "\n[input]\nmax_tracks = 100000\n"
TIGHT_TOML = (config_toml() + "\n[input]\nmax_tracks = 60\nmax_range_m = 150000.0\nmax_speed_mps = 150.0\n"
              "max_vertical_speed_mps = 20.0\n")
AUTO_TOML = TIGHT_TOML.replace(f"lat_deg = {LAT0!r}\n", "").replace(f"lon_deg = {LON0!r}\n", "")


def test_the_configs_differ_as_meant() -> None:
    assert load_config(AUTO_TOML).station.lat_deg is None
    assert load_config(TIGHT_TOML).input.max_tracks == 60


# --------------------------------------------------------------------------- the reader

@pytest.mark.parametrize("name", ["seed4", "busy"])
def test_blocks_give_the_records_of_the_canned_logs(name: str) -> None:
    path = LOG[name].tlog_path
    walked, counters, in_blocks = _walk(path)
    assert (walked, counters) == _records(path)
    hot = sum(1 for r in walked if r[1] in HOT)
    assert in_blocks > 0.9 * hot  # nearly every hot record came framed in a block


@pytest.mark.parametrize("seed", range(4))
def test_blocks_give_the_records_of_random_logs(tmp_path: Path, seed: int) -> None:
    path = tmp_path / "random.tlog"
    random_log(path, seed)
    walked, counters, in_blocks = _walk(path)
    want, want_counters = _records(path)
    assert walked == want
    assert counters == want_counters
    assert in_blocks > 0.3 * len(want)
    assert counters.get("bad_crc", 0) > 0 or seed % 2  # the damage is there to be read past


# --------------------------------------------------------------------------- translation

def test_translate_block_gives_what_translate_gives_row_by_row(tmp_path: Path) -> None:
    path = tmp_path / "random.tlog"
    random_log(path, 11, records=4000)
    cfg = load_config(TIGHT_TOML).input
    row_counters, block_counters = Counters(), Counters()
    per_row, block_tr = Translator(cfg, row_counters), Translator(cfg, block_counters)
    decoder = PacketDecoder()
    rows = bad_rows = 0
    with TlogReader(path, Counters(), want_ids=None) as reader:
        for x in reader.blocks(HOT, GCS):
            if not isinstance(x, RecordBlock):
                continue
            batch, slow = block_tr.translate_block(x)
            slow_set = set(slow.tolist())
            b = 0
            for k in range(len(x)):
                rec = x.record(k, decoder)
                want = per_row.translate(rec.msg, rec.time_s)
                if k in slow_set:  # another message, or bad input: translate takes it (and counts a problem)
                    assert want is None or rec.msgid not in HOT
                    block_tr.translate(rec.msg, rec.time_s)
                    bad_rows += rec.msgid in HOT
                else:
                    assert isinstance(want, PositionReport)
                    assert batch.report(b) == want
                    b += 1
                rows += 1
            assert b == len(batch)
    assert rows > 2000 and bad_rows > 50
    assert block_counters.as_dict() == row_counters.as_dict()
    assert row_counters["adsb_field_not_valid"] > 0


def test_wire_dtypes_are_the_wire_layout() -> None:
    for msgid in HOT:
        mtype = mavlink.mavlink_map[msgid]
        assert wire_dtype(msgid).itemsize == mtype.unpacker.size
        assert wire_dtype(msgid).names == tuple(mtype.ordered_fieldnames)


# --------------------------------------------------------------------------- the track store

def _store_state(store: TrackStore, now_s: float) -> tuple[Any, ...]:
    snap = store.snapshot(now_s)
    infos = [store.info(t) for t in store._ids]  # every held track, with an altitude or not
    return (snap.ids, snap.pos_m.tolist(), snap.vel_mps.tolist(), snap.alt_m.tolist(), snap.vs_mps.tolist(),
            snap.sources, snap.alt_kinds, dict(snap.callsigns), infos, store.accepted)


@pytest.mark.parametrize("seed", range(3))
def test_ingest_batch_is_ingest_row_by_row(tmp_path: Path, seed: int) -> None:
    path = tmp_path / "random.tlog"
    random_log(path, 100 + seed, records=3000)
    config = load_config(TIGHT_TOML)
    station = StationConfig(lat_deg=LAT0, lon_deg=LON0, alt_m=400.0)
    stores = []
    for bulk in (False, True):
        counters = Counters()
        store = TrackStore(station, 20.0, counters, InputConfig(max_range_m=150_000.0), max_tracks=4)
        tr = Translator(config.input, Counters())
        snaps = []
        with TlogReader(path, Counters(), want_ids=None) as reader:
            for x in reader.blocks(HOT, GCS):
                if not isinstance(x, RecordBlock):
                    continue
                batch, _ = tr.translate_block(x)
                if bulk:
                    store.ingest_batch(batch)
                else:
                    for k in range(len(batch)):
                        store.ingest(batch.report(k))
                if len(snaps) < 40:
                    snaps.append(_store_state(store, float(batch.time_s[-1]) if len(batch) else 0.0))
        stores.append((snaps, counters.as_dict()))
    assert stores[1] == stores[0]
    assert stores[0][1].get("stale_report", 0) > 0 and stores[0][1].get("track_limit", 0) > 0


def test_ingest_batch_takes_repeats_of_a_track_in_order() -> None:
    counters = Counters()
    store = TrackStore(StationConfig(lat_deg=LAT0, lon_deg=LON0, alt_m=400.0), 20.0, counters)
    def batch(times: list[float], cs: list[str | None]) -> PositionBatch:
        n = len(times)
        return PositionBatch(["icao:ABCDEF"] * n, np.array(times), np.full(n, LAT0), np.linspace(LON0, LON0 + 0.01, n),
                             np.full(n, 500.0), np.arange(n, dtype=float), np.ones(n), np.full(n, np.nan),
                             [Source.ADSB] * n, [AltitudeKind.PRESSURE] * n, cs)

    store.ingest(batch([10.0], [None]).report(0))  # the track exists: the rest is the array path
    store.ingest_batch(batch([11.0, 11.0, 12.0, 12.5, 12.5], ["A", None, "B", "C", "D"]))
    info = store.info("icao:ABCDEF")
    assert info.reports == 4  # 10, 11, 12, 12.5 (the repeats at 11 and 12.5 are stale)
    assert info.callsign == "C"  # the last taken report's: 12.5 "C" (the "D" at 12.5 again was not taken)
    assert info.last_report_s == 12.5 and info.alt_kind == AltitudeKind.PRESSURE
    assert counters["stale_report"] == 2
    assert store._vn[0] == 3.0  # the 12.5 row's (index 3), not the stale one's
    assert store._vu[0] == 0.0  # unknown climb


# --------------------------------------------------------------------------- whole replays

@pytest.mark.parametrize("name", ["seed4", "busy"])
def test_canned_logs_replay_the_same_both_ways(tmp_path: Path, name: str) -> None:
    text = LOG[name].config_path.read_text()
    events = _same_replay(LOG[name].tlog_path, text, tmp_path)
    assert '"conflict_confirmed"' in events or '"confirmed": true' in events


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("toml", ["busy", "tight", "auto"])
def test_random_logs_replay_the_same_both_ways(tmp_path: Path, seed: int, toml: str) -> None:
    path = tmp_path / "random.tlog"
    random_log(path, seed)
    text = {"busy": BUSY_TOML, "tight": TIGHT_TOML, "auto": AUTO_TOML}[toml]
    events = _same_replay(path, text, tmp_path)
    assert '"track_new"' in events
    assert _walk(path)[2] > 0  # and blocks were taken


def _load_fuzz() -> ModuleType:
    spec = importlib.util.spec_from_file_location("gcs_bench_fuzz_ad", Path(__file__).resolve().parent.parent
                                                  / "bench" / "fuzz.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_fuzzed_logs_replay_the_same_both_ways(tmp_path: Path) -> None:
    fuzz = _load_fuzz()
    fuzz.ensure_bases()
    fuzz.MAX_RECORDS = 1500
    kinds = [k for k in fuzz.KINDS.values() if k.target == "tlog"]
    assert len(kinds) > 10
    blocks = 0
    for kind in kinds:
        m = fuzz.mutate(kind, 3, 0)
        path = tmp_path / f"{kind.name}.tlog"
        path.write_bytes(m.data)
        try:
            _same_replay(path, m.config_text, tmp_path)
        except Exception as exc:  # the reader may refuse a file whole (not a tlog): both ways alike
            assert type(exc).__name__ == "LogFileError", (kind.name, exc)
            continue
        blocks += _walk(path)[2] > 0
    assert blocks > len(kinds) // 2


def test_packet_status_agrees_that_block_rows_are_whole_good_packets(tmp_path: Path) -> None:
    path = tmp_path / "random.tlog"
    random_log(path, 5)
    with TlogReader(path, Counters(), want_ids=None) as reader:
        for x in reader.blocks(HOT, GCS):
            if isinstance(x, RecordBlock):
                for k in range(len(x)):
                    status, length, msgid, sysid, compid = packet_status(x.packet(k), 0)
                    assert (status, length, msgid) == (0, int(x.length[k]), int(x.msgid[k]))
                    assert (sysid, compid) != GCS


@pytest.mark.parametrize("seed", range(3))
def test_the_id_columns_kept_between_cycles_give_the_events_of_fresh_ones(tmp_path: Path, seed: int,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """The monitor keeps each row's serial, name and foreign flag while the snapshot's rows only grow
    (gcs.monitor._IdColumns); rebuilt every cycle instead, a replay gives the same events."""
    import gcs.monitor

    path = tmp_path / "random.tlog"
    random_log(path, 40 + seed, records=4000)
    kept = _replay(path, TIGHT_TOML, True, tmp_path / "a.tlog")
    update = gcs.monitor._IdColumns.update
    calls = {"kept": 0}

    def fresh(self: Any, ids: tuple[str, ...], lifecycle: Any) -> int:
        calls["kept"] += update(self, ids, lifecycle) > 0  # what the cache would have kept...
        self.ids = ()  # ... rebuilt from nothing instead
        self.serial, self.names, self.foreign = self.serial[:0], self.names[:0], self.foreign[:0]
        return update(self, ids, lifecycle)

    monkeypatch.setattr(gcs.monitor._IdColumns, "update", fresh)
    rebuilt = _replay(path, TIGHT_TOML, True, tmp_path / "b.tlog")
    assert rebuilt == kept
    assert calls["kept"] > 10
    assert '"track_lost"' in kept[0]  # tracks come and go: the rows do not only grow
