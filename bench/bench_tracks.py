"""Track store figures: ingest cost per message and snapshot cost per cycle.

    python bench/bench_tracks.py [--messages N] [--repeat R]

Ingest is measured on PositionReports built beforehand (the store alone, no decoding):
the tlog -> track store figure, decoding included, is the ingest benchmark's.  Snapshot
is one cycle (ENU conversion, velocity rotation, extrapolation) over N tracks spread
over a 100 km square.  Best of ``--repeat`` runs.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

from gcs.config import StationConfig
from gcs.counters import Counters
from gcs.geodesy import LocalFrame
from gcs.model import PositionReport, Source
from gcs.tracks import TrackStore

STATION = StationConfig(lat_deg=45.0, lon_deg=7.0, alt_m=0.0)
T0 = 1_700_000_000.0


def _reports(n_messages: int, n_tracks: int, with_velocity: bool) -> list[PositionReport]:
    frame = LocalFrame(45.0, 7.0, 0.0)
    rng = np.random.default_rng(1)
    east, north = rng.uniform(-50_000.0, 50_000.0, (2, n_tracks))
    lat, lon = frame.geodetic_at_altitude(east, north, 100.0)
    vn, ve, vu = (3.0, 4.0, 0.5) if with_velocity else (None, None, None)
    source = Source.GLOBAL_POSITION if with_velocity else Source.ADSB
    return [PositionReport(f"sys:{k % n_tracks}", T0 + 0.001 * k, float(lat[k % n_tracks]), float(lon[k % n_tracks]),
                           100.0, vn, ve, vu, source) for k in range(n_messages)]


def _best(run: Callable[[], None], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return min(times)


def bench_ingest(n_messages: int, repeat: int) -> None:
    for with_velocity in (True, False):
        reports = _reports(n_messages, 500, with_velocity)

        def run(reports: list[PositionReport] = reports) -> None:
            store = TrackStore(STATION, 10.0, Counters())
            ingest = store.ingest
            for r in reports:
                ingest(r)

        best = _best(run, repeat)
        kind = "with velocity (GLOBAL_POSITION_INT)" if with_velocity else "no velocity (estimated, ADS-B)"
        print(f"ingest {kind:38s} {n_messages / best / 1e3:8.0f} k msg/s  {best / n_messages * 1e9:6.0f} ns/msg")


def bench_snapshot(repeat: int) -> None:
    for n in (100, 1_000, 10_000, 100_000):
        store = TrackStore(STATION, 1e6, Counters())  # no timeouts here
        for r in _reports(n, n, True):
            store.ingest(r)
        now = T0 + 0.001 * n

        def run(store: TrackStore = store, now: float = now) -> None:
            store.snapshot(now)

        best = _best(run, repeat)
        print(f"snapshot {n:7d} tracks  {best * 1e3:8.2f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--messages", type=int, default=500_000)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    bench_ingest(args.messages, args.repeat)
    bench_snapshot(args.repeat)


if __name__ == "__main__":
    main()
