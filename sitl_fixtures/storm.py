"""A conflict storm: many fleet vehicles converging on one point, again and again, recorded to a tlog.

``python -m sitl_fixtures.storm --seed N --out X.tlog [--config-out X.toml] [--vehicles K]
[--group-size G] [--duration-s S]``

The ``K`` vehicles (sysids 1..K, all in the fleet, GUIDED, at nearly one altitude) fly in groups of
``--group-size``, each group round its own centre (the centres on a grid ``spacing_m`` apart, far
enough for the groups to be separate clusters).  Each vehicle starts on a circle round its group's
centre and flies back and forth through it, between its start and the antipode, at its own
speed, so the paths of a group cross near its centre over and over: many confirmed conflicts among
fleet vehicles, in several clusters at once, again and again.  A replay asks for a plan at each
of them, and (the recorded vehicles fly on regardless, as a recording does) for replans when
they do not conform: the load that ``resolution.replay_*_evals`` bounds.  Seeded: the same
arguments give the same bytes (real pymavlink packets, :func:`sitl_fixtures.record.record_tlog`).
"""

from __future__ import annotations

import argparse
import math
import random
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from gcs.errors import GcsError, ScenarioError
from sitl_fixtures.record import gcs_config_toml, record_tlog
from sitl_fixtures.scenario import MotionSpec, Scenario, Station, VehicleSpec

STATION = Station(47.397742, 8.545594, 488.0)
DETECTION: dict[str, float | int] = {  # the daemon's defaults, stated so that the config says what it assumes
    "horizontal_separation_m": 100.0, "vertical_separation_m": 30.0, "lookahead_s": 60.0,
    "max_horizontal_speed_mps": 30.0, "cycle_s": 1.0, "confirm_cycles": 3, "track_timeout_s": 10.0}


@dataclass(frozen=True)
class StormParams:
    seed: int = 0
    vehicles: int = 24
    duration_s: float = 300.0
    group_size: int = 4  # vehicles per group (the last group may be smaller)
    radius_m: float = 300.0  # the circle round its group's centre that a vehicle starts on
    spacing_m: float = 5000.0  # between the groups' centres (east/north grid round the station)
    min_speed_mps: float = 8.0
    max_speed_mps: float = 14.0
    alt_m: float = 60.0  # every vehicle within 5 m of this (inside D_ver of each other)
    start_unix_s: float = 1_765_000_000.0


def storm_scenario(p: StormParams) -> Scenario:
    """The storm as a scenario (deterministic in ``p``)."""
    if not 2 <= p.vehicles <= 250 or not 2 <= p.group_size <= p.vehicles:
        raise ScenarioError("storm", f"vehicles must be in 2..250 and group_size in 2..vehicles "
                            f"(got {p.vehicles} and {p.group_size})")
    rng = random.Random(p.seed)
    groups = math.ceil(p.vehicles / p.group_size)
    side = math.ceil(math.sqrt(groups))
    vehicles = []
    for i in range(p.vehicles):
        g, k = divmod(i, p.group_size)
        size = min(p.group_size, p.vehicles - g * p.group_size)
        ce, cn = ((g % side - (side - 1) / 2.0) * p.spacing_m, (g // side - (side - 1) / 2.0) * p.spacing_m)
        angle = 2.0 * math.pi * k / size + rng.uniform(-0.2, 0.2)
        r = p.radius_m * rng.uniform(0.8, 1.2)
        start = (round(ce + r * math.cos(angle), 1), round(cn + r * math.sin(angle), 1))
        far = (round(2.0 * ce - start[0], 1), round(2.0 * cn - start[1], 1))
        speed = round(rng.uniform(p.min_speed_mps, p.max_speed_mps), 2)
        legs = math.ceil(p.duration_s * speed / (2.0 * r)) + 1  # enough crossings for the whole log
        via = tuple(far if k % 2 == 0 else start for k in range(legs))
        motion = MotionSpec(start_m=start, alt_m=round(p.alt_m + rng.uniform(-5.0, 5.0), 1), goal_m=via[-1],
                            speed_mps=speed, via_m=via[:-1])
        vehicles.append(VehicleSpec(sysid=i + 1, motion=motion, mode="GUIDED"))
    return Scenario(name=f"storm-{p.seed}", duration_s=p.duration_s, station=STATION, vehicles=tuple(vehicles),
                    start_unix_s=p.start_unix_s,
                    description=f"{p.vehicles} fleet vehicles in groups of {p.group_size}, each group crossing "
                    "its centre again and again")


def storm_config_toml(p: StormParams, resolution: dict[str, object] | None = None) -> str:
    """A gcs config for the storm: every vehicle in the fleet; ``resolution`` adds ``[resolution]`` keys."""
    sections: dict[str, dict[str, object]] = {"fleet": {"sysids": tuple(range(1, p.vehicles + 1))}}
    if resolution:
        sections["resolution"] = dict(resolution)
    return gcs_config_toml(STATION, DETECTION, f"gcs config for a conflict storm (sitl_fixtures.storm, seed {p.seed})",
                           sections)


def write_storm(p: StormParams, out: str | Path, config_out: str | Path | None = None) -> int:
    """Write the storm's tlog (and its gcs config); returns the number of records."""
    records = record_tlog(storm_scenario(p), out)
    if config_out is not None:
        Path(config_out).write_text(storm_config_toml(p), encoding="utf-8")
    return records


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sitl_fixtures.storm", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True, help="the tlog to write")
    ap.add_argument("--config-out", type=Path, default=None, help="the gcs config to write")
    ap.add_argument("--vehicles", type=int, default=StormParams.vehicles)
    ap.add_argument("--group-size", type=int, default=StormParams.group_size)
    ap.add_argument("--duration-s", type=float, default=StormParams.duration_s)
    args = ap.parse_args(argv)
    p = StormParams(seed=args.seed, vehicles=args.vehicles, duration_s=args.duration_s, group_size=args.group_size)
    try:
        records = write_storm(p, args.out, args.config_out)
    except (GcsError, OSError) as exc:
        print(f"python -m sitl_fixtures.storm: {exc}", file=sys.stderr)
        return 1
    print(f"storm: {records} records, {p.vehicles} vehicles, {p.duration_s:g} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
