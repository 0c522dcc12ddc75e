"""Floods of ADS-B addresses through the Monitor: RSS and Python allocations after each one is dropped.

    python bench/bench_flood.py [--floods 3] [--addresses 50000] [--reports 2] [--write]

A steady scene (4 fleet vehicles and 20 ADS-B targets at 1 Hz) runs all along; every
``--gap-s`` seconds of the injected clock a flood of ``--addresses`` new ADS-B addresses
(distinct per flood, spread over 400 km x 400 km around the station, no velocity, a
callsign each) arrives, each reporting ``--reports`` times within one second, then falls
silent and is dropped at the track timeout.  Everything goes through ``Monitor.ingest``
and ``Monitor.cycle`` as the daemon runs them (no links, no decoding; the reports are
made one at a time, as a link yields them, and the CPU figure includes making them).

Each configuration runs in a fresh child process, once for RSS (``/proc/self/statm``)
and once under tracemalloc (Python-level allocations still held); both are read
after ``gc.collect()``, at the start (the baseline, the steady scene warmed up) and
after each flood has been dropped.  The last column is RSS after ``malloc_trim(0)``
(glibc), read right after: what the allocator keeps cached but could give back.
Configurations: the store's default track cap (``gcs.tracks.MAX_TRACKS``); no cap; no cap
with ``PYTHONMALLOC=malloc`` (every object from glibc malloc, no pymalloc arenas), which
tells the allocators' share apart.
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import json
import os
import subprocess
import sys
import time
import tracemalloc
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchdoc import emit, load, machine

from gcs.config import Config, DetectionConfig, FleetConfig, StationConfig
from gcs.counters import Counters
from gcs.geodesy import LocalFrame
from gcs.model import PositionReport, Source, adsb_track_id, vehicle_track_id
from gcs.monitor import Monitor
from gcs.tracks import MAX_TRACKS, TrackStore

SECTION = "## Floods and memory"
NOTES = """
Each flood: 50,000 new ADS-B addresses x 2 reports within one second, spread over 400 km x 400 km
around the station, then dropped at the track timeout (10 s), beside a steady scene of 24
tracks. *RSS after malloc_trim*: read right after glibc's `malloc_trim(0)`, i.e. what glibc kept
cached. *tracemalloc*: Python-level allocations still held, against the baseline.

**Not a leak.** After a flood is dropped, Python-level allocations are back within 0.1 MB of the
baseline (`tests/test_tracks_hostile.py` asserts it for two floods of 8,000). Before this change
(commit 2b958a1) the same bench kept 6.0 MB after the first flood and 8.1 MB after each later one,
with RSS 53 -> 75 -> 82 -> 85 MB over three floods: hash tables that never shrink on deletion (the
Monitor's set of announced tracks, 4 MB; the store's callsign and velocity-window dicts, 1.9 MB
each), now rebuilt after a drop that removes most rows. The RSS that stays is the allocators':
with `PYTHONMALLOC=malloc`, `malloc_trim(0)` gives everything back to within ~2 MB of the baseline
after every flood, so the memory is free and glibc only keeps it cached. With pymalloc (the
default), an arena goes back to the system only when wholly empty, and the few objects that live on
(the steady scene's latest reports, allocated during the flood) pin some: uncapped, RSS after trim
creeps by ~3 MB a flood of 50,000 (an earlier run of `--floods 10`: +28 MB in all, 2-3 MB a flood,
the tenth +0). The ~10 kB a flood that tracemalloc still shows is outside the store's and the
Monitor's containers (they are back to the 24 steady tracks' size); it was not traced further.

**Bounded.** The track cap (`gcs.tracks.MAX_TRACKS` = 10,000; the rest refused and counted,
`track_limit`; MAVLink systems, so the fleet, always admitted) bounds what a flood can allocate in
the first place: with it, RSS levels off ~7 MB over the baseline from the second flood on, and a
flood costs 0.6 s of CPU instead of 1.45 s. To hand the cached memory back as well, the daemon could call
`malloc_trim(0)` after a cycle that dropped thousands of tracks (an adapter's job: gcs's core does
no I/O and no libc calls); not done.
"""
T0 = 1_700_000_000.0
STATION = StationConfig(lat_deg=45.0, lon_deg=7.0, alt_m=0.0)
FRAME = LocalFrame(45.0, 7.0, 0.0)


def rss_mb() -> float:
    pages = int(Path("/proc/self/statm").read_text().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 1e6


def trimmed_rss_mb() -> float:
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        return float("nan")
    return rss_mb()


_STEADY_LAT, _STEADY_LON = (a.tolist() for a in FRAME.geodetic_at_altitude(
    1000.0 * (np.arange(24) % 6), 1000.0 * (np.arange(24) // 6), 100.0 + 50.0 * np.arange(24)))


def steady(t: float) -> list[PositionReport]:
    """The steady scene at time t (positions computed once: nothing but the reports is allocated per call)."""
    out = []
    for k in range(24):
        lat, lon = _STEADY_LAT[k], _STEADY_LON[k]
        tid = vehicle_track_id(k + 1) if k < 4 else adsb_track_id(0x100000 + k)
        src = Source.GLOBAL_POSITION if k < 4 else Source.ADSB
        out.append(PositionReport(tid, t, lat, lon, 100.0 + 50.0 * k, 1.0, 0.0, 0.0, src))
    return out


def flood_positions(seed: int, addresses: int) -> tuple[list[float], list[float]]:
    rng = np.random.default_rng(seed)
    e, n = rng.uniform(-200_000.0, 200_000.0, (2, addresses))
    lat, lon = FRAME.geodetic_at_altitude(e, n, 3000.0)
    return lat.tolist(), lon.tolist()


def flood_reports(seed: int, positions: tuple[list[float], list[float]], reports: int,
                  t: float) -> Iterator[PositionReport]:
    """The flood's reports one by one, as a link yields them (never all alive at once)."""
    lat, lon = positions
    base = 0x200000 + seed * len(lat)
    for r in range(reports):
        dt = r / max(reports, 1)
        for k in range(len(lat)):
            yield PositionReport(adsb_track_id(base + k), t + dt, lat[k], lon[k], 3000.0, None, None, None,
                                 Source.ADSB, callsign=f"F{k:06d}")


def child(floods: int, addresses: int, reports: int, gap_s: float, timeout_s: float, trace: bool,
          max_tracks: int) -> list[dict[str, Any]]:
    config = Config(station=STATION, detection=DetectionConfig(track_timeout_s=timeout_s),
                    fleet=FleetConfig(sysids=(1, 2, 3, 4)))
    counters = Counters(log_first=0, log_every=10**9)
    monitor = Monitor(config, counters)
    monitor.store = TrackStore(config.station, timeout_s, counters, config.input, max_tracks=max_tracks)
    rows: list[dict[str, Any]] = []
    t = T0

    def run_steady(seconds: int) -> None:
        nonlocal t
        for _ in range(seconds):
            for r in steady(t):
                monitor.ingest(r)
            monitor.cycle(t)
            t += 1.0

    def sample(label: str, peak: int, cpu_s: float) -> None:
        gc.collect()
        row: dict[str, Any] = {"label": label, "peak_tracks": peak, "tracks": len(monitor.store), "cpu_s": cpu_s,
                               "refused": counters["track_limit"], "rss_mb": rss_mb(),
                               "traced_mb": tracemalloc.get_traced_memory()[0] / 1e6 if trace else None}
        row["trimmed_mb"] = trimmed_rss_mb() if not trace else None
        rows.append(row)

    run_steady(int(gap_s))
    positions = [flood_positions(f + 1, addresses) for f in range(floods)]  # before the baseline: constant
    if trace:
        tracemalloc.start()
    sample("baseline", len(monitor.store), 0.0)
    for f in range(floods):
        start = time.process_time()
        for r in flood_reports(f + 1, positions[f], reports, t):
            monitor.ingest(r)
        peak = len(monitor.store)
        run_steady(int(gap_s))
        sample(f"after flood {f + 1}", peak, time.process_time() - start)
    if trace:
        tracemalloc.stop()
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--floods", type=int, default=3)
    ap.add_argument("--addresses", type=int, default=50_000)
    ap.add_argument("--reports", type=int, default=2, help="reports per flooding address")
    ap.add_argument("--gap-s", type=float, default=15.0, help="clock seconds between floods (> the track timeout)")
    ap.add_argument("--timeout-s", type=float, default=10.0, help="detection.track_timeout_s")
    ap.add_argument("--write", action="store_true", help=f"put the table into docs/benchmarks.md ({SECTION})")
    ap.add_argument("--child", help=argparse.SUPPRESS)  # "rss:<max_tracks>" or "traced:<max_tracks>"
    args = ap.parse_args()
    if args.child:
        mode, cap = args.child.split(":")
        rows = child(args.floods, args.addresses, args.reports, args.gap_s, args.timeout_s, mode == "traced",
                     int(cap))
        print(json.dumps(rows))
        return
    load_before = load()
    started = time.monotonic()
    common = [sys.executable, __file__, "--floods", str(args.floods), "--addresses", str(args.addresses),
              "--reports", str(args.reports), "--gap-s", str(args.gap_s), "--timeout-s", str(args.timeout_s)]
    table = ["| track cap | moment | tracks at the flood's peak | refused (`track_limit`, total) | tracks after | "
             "RSS MB | RSS after malloc_trim MB | tracemalloc MB | CPU s, flood + drop |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for cap, allocator in ((MAX_TRACKS, "pymalloc"), (10**9, "pymalloc"), (10**9, "malloc")):
        runs = {}
        env = dict(os.environ)
        env.pop("PYTHONMALLOC", None)
        if allocator == "malloc":
            env["PYTHONMALLOC"] = "malloc"
        for mode in ("rss", "traced"):
            out = subprocess.run([*common, "--child", f"{mode}:{cap}"], capture_output=True, text=True, check=True,
                                 env=env)
            runs[mode] = json.loads(out.stdout)
        cap_text = f"{cap:,} (default)" if cap == MAX_TRACKS else "none"
        if allocator == "malloc":
            cap_text += ", `PYTHONMALLOC=malloc`"
        for r, tr in zip(runs["rss"], runs["traced"], strict=True):
            table.append(f"| {cap_text} | {r['label']} | {r['peak_tracks']:,} | {r['refused']:,} | {r['tracks']:,} | "
                         f"{r['rss_mb']:.1f} | {r['trimmed_mb']:.1f} | {tr['traced_mb']:.2f} | {r['cpu_s']:.2f} |")
    head = (f"`python bench/bench_flood.py --floods {args.floods} --addresses {args.addresses} "
            f"--reports {args.reports}`, {time.strftime('%Y-%m-%d')}, {machine('numpy')}; "
            f"{time.monotonic() - started:.0f} s wall. Load average {load_before} before, {load()} after.")
    lines = [SECTION, "", head, "", *table, NOTES]
    emit(SECTION, "\n".join(lines) + "\n", args.write)


if __name__ == "__main__":
    main()
