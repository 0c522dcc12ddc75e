"""Busy airspace for the sector split: many straight-line ADS-B tracks over a square, and its sectors.

``python -m sitl_fixtures.airspace --tracks 5000 --out busy5000.tlog --config-out busy5000.gcs.toml
[--sectors-out DIR] [--seed 1] [--duration-s 60]``

Tracks are uniform over a ``side_m`` square round the station, at 20-60 m/s in random
directions, in a few altitude bands so that many pairs are level, with a 500 m / 120 s zone:
thousands of conflicts a cycle at 5,000 tracks, as in the busy traffic of the scale issues.
:func:`quadrant_sectors` splits the airspace into four lat/lon boxes that tile it (their
shared borders through the station, their outer borders far beyond the traffic).
Deterministic for a seed.
"""

from __future__ import annotations

import argparse
import math
import random
from collections.abc import Sequence
from pathlib import Path

from sitl_fixtures.record import gcs_config_toml, record_tlog
from sitl_fixtures.scenario import MotionSpec, Scenario, Station, TrafficSpec, VehicleSpec

STATION = Station(47.3977, 8.5456, 400.0)
DETECTION = {"horizontal_separation_m": 500.0, "vertical_separation_m": 100.0, "lookahead_s": 120.0,
             "max_horizontal_speed_mps": 60.0, "cycle_s": 1.0}
_BANDS_M = (600.0, 900.0, 1200.0, 1500.0)


def busy_airspace(tracks: int, *, seed: int = 1, side_m: float = 40_000.0, duration_s: float = 60.0,
                  start_unix_s: float = 1_760_000_000.0) -> Scenario:
    """``tracks`` ADS-B targets (and one parked vehicle, the ADS-B relay) over a ``side_m`` square."""
    rng = random.Random(seed)
    half = side_m / 2.0
    traffic = []
    for k in range(tracks):
        speed = rng.uniform(20.0, 60.0)
        course = rng.uniform(0.0, 2.0 * math.pi)  # counter-clockwise from east (seed convention)
        alt = rng.choice(_BANDS_M) + rng.uniform(-40.0, 40.0)
        motion = MotionSpec(start_m=(rng.uniform(-half, half), rng.uniform(-half, half)), alt_m=alt,
                            velocity_mps=(speed * math.cos(course), speed * math.sin(course)),
                            climb_mps=rng.choice((0.0, 0.0, 0.0, rng.uniform(-3.0, 3.0))))
        traffic.append(TrafficSpec(icao=0x400000 + k, motion=motion, callsign=f"B{k:05d}"))
    relay = VehicleSpec(sysid=1, motion=MotionSpec(start_m=(0.0, 0.0), alt_m=STATION.alt_m, velocity_mps=(0.0, 0.0)),
                        on_ground=True)
    return Scenario(name=f"airspace{tracks}", duration_s=duration_s, station=STATION, vehicles=(relay,),
                    traffic=tuple(traffic), start_unix_s=start_unix_s,
                    description=f"{tracks} straight-line ADS-B tracks over a {side_m / 1000:g} km square, seed {seed}")


def quadrant_sectors(station: Station = STATION, reach_deg: float = 1.0) -> list[tuple[str, tuple[float, ...]]]:
    """Four ``[zenoh] sector_deg`` boxes meeting at the station: (name, [lat_min, lon_min, lat_max, lon_max])."""
    la, lo = station.lat_deg, station.lon_deg
    return [("sw", (la - reach_deg, lo - reach_deg, la, lo)), ("se", (la - reach_deg, lo, la, lo + reach_deg)),
            ("nw", (la, lo - reach_deg, la + reach_deg, lo)), ("ne", (la, lo, la + reach_deg, lo + reach_deg))]


def config_toml(sector: Sequence[float] = (), name: str = "whole", zenoh: dict[str, object] | None = None) -> str:
    """The gcs config of the busy airspace: detection only; with ``sector``, that daemon's share."""
    z: dict[str, object] = {"station": name, **(zenoh or {})}
    if sector:
        z["sector_deg"] = tuple(sector)
    return gcs_config_toml(STATION, DETECTION, comment=f"busy airspace, daemon {name}",
                           sections={"resolution": {"enabled": False}, "zenoh": z})


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", type=int, default=5000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--duration-s", type=float, default=60.0)
    ap.add_argument("--out", required=True)
    ap.add_argument("--config-out")
    ap.add_argument("--sectors-out", help="directory for the four sector configs (sw, se, nw, ne .gcs.toml)")
    args = ap.parse_args(argv)
    n = record_tlog(busy_airspace(args.tracks, seed=args.seed, duration_s=args.duration_s), args.out)
    print(f"{args.out}: {n} records")
    if args.config_out:
        Path(args.config_out).write_text(config_toml())
    if args.sectors_out:
        out = Path(args.sectors_out)
        out.mkdir(parents=True, exist_ok=True)
        for name, box in quadrant_sectors():
            (out / f"{name}.gcs.toml").write_text(config_toml(box, name))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
