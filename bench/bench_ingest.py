"""Ingest figures: messages per second from a tlog into the track store, beside pymavlink.

    python bench/bench_ingest.py [--records N] [--repeat R] [--write]

Builds a tlog in a temporary directory (GLOBAL_POSITION_INT from 50 vehicles, ADSB_VEHICLE
for 500 aircraft relayed by one receiver, HEARTBEATs, and the ATTITUDE / SYS_STATUS /
VFR_HUD / GPS_RAW_INT a real log is mostly made of), then times on that same file:

- pymavlink's usual tlog loop: ``mavutil.mavlogfile(path)`` and ``recv_msg()`` until None;
- pymavlink's bare ``MAVLink.decode`` per packet, on packets framed beforehand in memory;
- ours: ``TlogReader(want_ids=Translator.WANTED_IDS)`` -> ``Translator.translate`` ->
  ``TrackStore.ingest`` / ``ingest_heartbeat`` (and the reader alone, for its share).

Rates are records of the file per second of CPU time (single-threaded loops; on an idle
machine the same as wall time), best of ``--repeat``.  ``--write`` replaces the
``## Ingest`` section of docs/benchmarks.md (command, machine, date).
"""

from __future__ import annotations

import argparse
import datetime
import math
import random
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from benchdoc import DOC, emit, load, machine

from adapters.decode import Translator
from adapters.mav import mavlink, mavutil
from adapters.recording import TlogWriter
from adapters.tlog import TlogReader
from gcs.config import InputConfig, StationConfig
from gcs.counters import Counters
from gcs.model import HeartbeatReport, PositionReport
from gcs.tracks import TrackStore

LAT0_DEG, LON0_DEG = 47.3977, 8.5455
STATION = StationConfig(lat_deg=LAT0_DEG, lon_deg=LON0_DEG, alt_m=400.0)
T0 = 1_700_000_000.0
SECTION = "## Ingest"

# Share of each message type in the log (a real one is mostly attitude and status).
MIX = (("GLOBAL_POSITION_INT", 0.30), ("ADSB_VEHICLE", 0.25), ("HEARTBEAT", 0.05), ("ATTITUDE", 0.20),
       ("SYS_STATUS", 0.06), ("VFR_HUD", 0.07), ("GPS_RAW_INT", 0.07))


def build_tlog(path: Path, n_records: int, seed: int = 1) -> None:
    """A tlog of ``n_records`` records, 1 ms apart, with the message mix above."""
    rng = random.Random(seed)
    vehicles = [mavlink.MAVLink(None, srcSystem=s, srcComponent=1) for s in range(1, 51)]
    receiver = mavlink.MAVLink(None, srcSystem=200, srcComponent=156)
    names, weights = zip(*MIX, strict=True)
    kinds = rng.choices(names, weights, k=n_records)
    start = {s: (rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1)) for s in range(1, 551)}
    with TlogWriter(path) as out:
        for i, kind in enumerate(kinds):
            t = T0 + 0.001 * i
            sysid = rng.randint(1, 50)
            mav = vehicles[sysid - 1]
            dlat, dlon = start[sysid]
            if kind == "GLOBAL_POSITION_INT":
                msg = mavlink.MAVLink_global_position_int_message(
                    i, round((LAT0_DEG + dlat + 1e-8 * i) * 1e7), round((LON0_DEG + dlon) * 1e7),
                    500_000 + sysid * 1000, 100_000,
                    rng.randint(-1500, 1500), rng.randint(-1500, 1500), rng.randint(-200, 200), 65535)
            elif kind == "ADSB_VEHICLE":
                icao = rng.randint(0, 499)
                dlat, dlon = start[51 + icao]
                flags = 0x1FF if icao % 5 else 0x1F3  # one in five without heading/velocity
                msg = mavlink.MAVLink_adsb_vehicle_message(
                    0xA00000 + icao, round((LAT0_DEG + dlat) * 1e7), round((LON0_DEG + dlon) * 1e7), 1,
                    900_000 + 1000 * icao, rng.randint(0, 35999),
                    rng.randint(2000, 9000), rng.randint(-500, 500), b"TST%03d" % icao, 14, 1, flags, 1200)
                mav = receiver
            elif kind == "HEARTBEAT":
                msg = mavlink.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3)
            elif kind == "ATTITUDE":
                msg = mavlink.MAVLink_attitude_message(i, rng.random(), rng.random(), rng.random(), 0.01, 0.02, 0.03)
            elif kind == "SYS_STATUS":
                msg = mavlink.MAVLink_sys_status_message(1, 1, 1, 500, 12000, 100, 50, 0, 0, 0, 0, 0, 0)
            elif kind == "VFR_HUD":
                msg = mavlink.MAVLink_vfr_hud_message(12.5, 13.0, 90, 45, 100.0, 0.5)
            else:
                msg = mavlink.MAVLink_gps_raw_int_message(i * 1000, 3, 473977000, 85455000, 500000, 80, 90, 1250,
                                                          9000, 14)
            out.write(t, msg.pack(mav))


def frame_packets(path: Path) -> list[bytes]:
    """The file's packets, framed in memory (for the bare-decode loop)."""
    data = path.read_bytes()
    packets, pos = [], 0
    while pos < len(data):
        length = data[pos + 9] + (12 + (13 if data[pos + 10] & 1 else 0) if data[pos + 8] == 0xFD else 8)
        packets.append(data[pos + 8:pos + 8 + length])
        pos += 8 + length
    return packets


def loop_mavlogfile(path: Path) -> int:
    mlog = mavutil.mavlogfile(str(path))
    n = 0
    while mlog.recv_msg() is not None:
        n += 1
    mlog.close()
    return n


def loop_bare_decode(packets: list[bytes]) -> int:
    decode = mavlink.MAVLink(None).decode
    for packet in packets:
        decode(bytearray(packet))
    return len(packets)


def loop_reader(path: Path, want: frozenset[int] | None) -> int:
    n = 0
    with TlogReader(path, Counters(), want_ids=want) as reader:
        for _ in reader:
            n += 1
    return n


def loop_ours(path: Path) -> int:
    """tlog -> typed reports -> track store: the ingest path of `gcs replay`."""
    counters = Counters()
    translate = Translator(InputConfig(), counters).translate
    store = TrackStore(STATION, 10.0, counters)
    ingest, ingest_heartbeat = store.ingest, store.ingest_heartbeat
    n = 0
    with TlogReader(path, counters, want_ids=Translator.WANTED_IDS) as reader:
        for rec in reader:
            n += 1
            if rec.msg is not None:
                report = translate(rec.msg, rec.time_s)
                if isinstance(report, PositionReport):
                    ingest(report)
                elif isinstance(report, HeartbeatReport):
                    ingest_heartbeat(report)
    problems = {k: v for k, v in counters.as_dict().items() if not k.startswith("adsb_field_not_valid")}
    if problems or len(store) != 550:
        raise SystemExit(f"ingest went wrong: {len(store)} tracks, counters {problems}")
    return n


def best_rate(run: Callable[[], int], repeat: int) -> float:
    """Records per second of CPU time (process time: a shared machine's other jobs do not count)."""
    best = math.inf
    n = 0
    for _ in range(repeat):
        start = time.process_time()
        n = run()
        best = min(best, time.process_time() - start)
    return n / best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--records", type=int, default=300_000)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--write", action="store_true", help=f"update the '{SECTION}' section of {DOC}")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "ingest.tlog"
        build_tlog(path, args.records)
        packets = frame_packets(path)
        size_mb = path.stat().st_size / 1e6
        load_before = load()
        rows = [  # interleaved in one run, so that load from other jobs hits all of them alike
            ("pymavlink `mavlogfile` + `recv_msg()` loop", best_rate(lambda: loop_mavlogfile(path), args.repeat)),
            ("pymavlink bare `MAVLink.decode` per packet (framed in memory)",
             best_rate(lambda: loop_bare_decode(packets), args.repeat)),
            ("`TlogReader`, all decoded", best_rate(lambda: loop_reader(path, None), args.repeat)),
            ("`TlogReader(want_ids=WANTED_IDS)`", best_rate(lambda: loop_reader(path, Translator.WANTED_IDS),
                                                            args.repeat)),
            ("**ours: `TlogReader` -> `Translator` -> `TrackStore`**", best_rate(lambda: loop_ours(path),
                                                                                args.repeat)),
        ]
        load_after = load()
    ref_log, ref_decode = rows[0][1], rows[1][1]
    table = ["| loop | k msg/s | vs `mavlogfile` | vs bare decode |", "| --- | ---: | ---: | ---: |"]
    table += [f"| {name} | {rate / 1e3:.0f} | {rate / ref_log:.0%} | {rate / ref_decode:.0%} |"
              for name, rate in rows]
    mix = ", ".join(f"{name} {share:.0%}" for name, share in MIX)
    text = "\n".join([
        SECTION, "",
        f"`python bench/bench_ingest.py --records {args.records} --repeat {args.repeat}` (best of {args.repeat}), "
        f"{datetime.date.today().isoformat()}, {machine('pymavlink', 'fastcrc')}. Load average {load_before} before, {load_after} "
        "after (the machine is shared with other jobs; the loops run interleaved in one process, so the ratios "
        "are steadier than the rates).", "",
        f"One tlog of {args.records:,} records ({size_mb:.1f} MB): {mix}; 50 vehicles, 500 ADS-B aircraft "
        "(one in five without velocity). Rates are records of the file per second of CPU time (process time; "
        "the loops are single-threaded, so on an idle machine this is wall time).", "",
        *table, "",
        "Ours decodes only the wanted types (the others are framed and CRC-checked, and yielded undecoded for "
        "re-recording), with `PacketDecoder`: the same pymavlink message objects as `MAVLink.decode`, without "
        "its per-call overhead (tested equal on every message type of the dialect). `mavlogfile` goes through "
        "pymavlink's byte-stream parser (`parse_char`), which is why it is much slower than the bare decode.",
        "",
    ])
    emit(SECTION, text, args.write)


if __name__ == "__main__":
    main()
