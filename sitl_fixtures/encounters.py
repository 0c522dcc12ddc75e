"""Random straight-line encounters, recorded to a tlog, with their exact truth.

``python -m sitl_fixtures.encounters --seed N --out X.tlog --truth X.json [--pairs K]
[--config-out X.toml] [--scenario-out X.scenario.toml]``

Each of the K pairs is built around a closest point of approach: a random place, time,
crossing angle, speeds and a miss distance chosen by category, cycling through
``conflict`` (well inside D_hor, nearly level), ``near_miss`` (just outside D_hor),
``climb`` (one climbs or descends through the other's altitude near the CPA),
``vertical_miss`` (horizontally close, just outside D_ver) and ``far``.  Pairs mix
vehicles (GLOBAL_POSITION_INT at 2 Hz) and ADS-B traffic (ADSB_VEHICLE at 1 Hz), and
the station is placed at a random spot on the globe.  ``--extra-vehicles`` /
``--extra-traffic`` add background tracks that conflict with nothing (the busy scenario).

A candidate is kept only if, against everything already placed, the outcome is robust
to the errors a correct gcs can make: the set of conflicting pairs is the same for the
zone scaled by 0.97 and by 1.03; each conflict's t_in moves by at most 0.1 s when the
zone grows or shrinks by 2 m horizontally and 1 m vertically; and every conflict starts
at least ``--margin-s`` after the log starts and before it ends.  These hold up to one
look-ahead past the end of the log, so no conflict a gcs could predict from inside the
log falls outside the truth.  All tracks exist for the whole log.  The truth JSON lists every conflict (absolute UNIX times) for the zone,
computed over the final set of tracks, cross-pair conflicts included.
"""

from __future__ import annotations

import argparse
import functools
import math
import random
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from gcs.errors import GcsError, ScenarioError
from sitl_fixtures.motion import Leg
from sitl_fixtures.record import gcs_config_toml, record_tlog, write_truth
from sitl_fixtures.scenario import MotionSpec, Scenario, Station, TrafficSpec, VehicleSpec, scenario_to_toml
from sitl_fixtures.truth import TrueConflict, conflicts, scenario_truth

CATEGORIES = ("conflict", "near_miss", "climb", "vertical_miss", "conflict", "far")
_ATTEMPTS = 500
_T_IN_SENSITIVITY_S = 0.1
_ZONE_SLACK = 0.03  # the conflict set must not change when the zone is scaled by 1 -/+ this
_BACKGROUND_SLACK = 0.1  # background tracks keep clear of everything by this fraction of the zone
_JITTER_HOR_M, _JITTER_VER_M = 2.0, 1.0
_CEILING_M = 12000.0


@dataclass(frozen=True)
class EncounterParams:
    seed: int
    pairs: int = 12
    extra_vehicles: int = 0
    extra_traffic: int = 0
    duration_s: float = 600.0
    margin_s: float = 60.0
    area_m: float = 40000.0  # side of the square around the station where CPAs lie
    d_hor_m: float = 300.0
    d_ver_m: float = 50.0
    lookahead_s: float = 120.0
    start_unix_s: float = 1_750_000_000.0
    name: str = ""

    @property
    def horizon_s(self) -> float:
        """Outcomes are checked up to here: what a gcs may predict at the log's last cycle."""
        return self.duration_s + self.lookahead_s


Spec = VehicleSpec | TrafficSpec


def _legs(spec: Spec) -> tuple[Leg, ...]:
    return spec.motion.legs()


class _Builder:
    """Places tracks one candidate group at a time, keeping only robust outcomes."""

    def __init__(self, p: EncounterParams) -> None:
        self.p = p
        self.rng = random.Random(p.seed)
        self.station = Station(round(self.rng.uniform(-60.0, 60.0), 6), round(self.rng.uniform(-179.0, 179.0), 6),
                               round(self.rng.uniform(0.0, 500.0), 1))
        self.placed: list[Spec] = []
        self._next_sysid = 1
        self._icaos: set[int] = set()

    # ---- random pieces -------------------------------------------------------------
    def _vehicle(self, motion: MotionSpec) -> VehicleSpec:
        self._next_sysid += 1
        return VehicleSpec(self._next_sysid - 1, motion, self.rng.choice(("GUIDED", "AUTO")))

    def _traffic(self, motion: MotionSpec, altitude_type: str = "geometric") -> TrafficSpec:
        icao = self.rng.randrange(0x100000, 0x1000000)
        while icao in self._icaos:
            icao = self.rng.randrange(0x100000, 0x1000000)
        self._icaos.add(icao)
        return TrafficSpec(icao, motion, callsign=f"ENC{len(self._icaos):04d}", altitude_type=altitude_type,
                           emitter_type=self.rng.choice((1, 2, 14)), squawk=self.rng.choice((1200, 7000, 4512)))

    def _speed(self, is_vehicle: bool) -> float:
        return self.rng.uniform(5.0, 20.0) if is_vehicle else self.rng.uniform(30.0, 80.0)

    def _alt(self) -> float:
        return self.station.alt_m + self.rng.uniform(60.0, 400.0)

    def _motion(self, pos_at_cpa: tuple[float, float], course_deg: float, speed: float, alt_at_cpa: float,
                climb: float, t_cpa: float) -> MotionSpec:
        c = math.radians(course_deg)  # clockwise from north
        ve, vn = speed * math.sin(c), speed * math.cos(c)
        return MotionSpec((round(pos_at_cpa[0] - ve * t_cpa, 3), round(pos_at_cpa[1] - vn * t_cpa, 3)),
                          round(alt_at_cpa - climb * t_cpa, 3), round(climb, 3),
                          velocity_mps=(round(ve, 4), round(vn, 4)))

    # ---- candidates ----------------------------------------------------------------
    def pair(self, category: str) -> list[Spec]:
        p, rng = self.p, self.rng
        kinds = rng.choice(((True, True), (True, False), (False, False)))
        half = p.area_m / 2.0
        where = (rng.uniform(-half, half), rng.uniform(-half, half))
        t_cpa = rng.uniform(p.margin_s + 40.0, p.duration_s - p.margin_s - 20.0)
        c1 = rng.uniform(0.0, 360.0)
        c2 = c1 + rng.choice((-1.0, 1.0)) * rng.uniform(20.0, 180.0)
        s1, s2 = self._speed(kinds[0]), self._speed(kinds[1])
        v1 = (s1 * math.sin(math.radians(c1)), s1 * math.cos(math.radians(c1)))
        v2 = (s2 * math.sin(math.radians(c2)), s2 * math.cos(math.radians(c2)))
        dv = (v2[0] - v1[0], v2[1] - v1[1])
        norm = math.hypot(*dv)
        side = (-dv[1] / norm, dv[0] / norm)  # perpendicular to the relative velocity: CPA offset
        miss_fraction, dz, climb1, climb2 = {
            "conflict": (rng.uniform(0.0, 0.8), rng.uniform(-0.6, 0.6) * p.d_ver_m, 0.0, 0.0),
            "near_miss": (rng.uniform(1.05, 1.3), rng.uniform(-0.5, 0.5) * p.d_ver_m, 0.0, 0.0),
            "climb": (rng.uniform(0.0, 0.7), rng.uniform(-1.0, 1.0) * p.d_ver_m, 0.0,
                      rng.choice((-1.0, 1.0)) * rng.uniform(0.5, 3.0)),
            "vertical_miss": (rng.uniform(0.0, 0.5), rng.choice((-1.0, 1.0)) * rng.uniform(1.1, 1.6) * p.d_ver_m,
                              0.0, 0.0),
            "far": (rng.uniform(1.5, 4.0), rng.uniform(-2.0, 2.0) * p.d_ver_m, rng.uniform(-2.0, 2.0), 0.0),
        }[category]
        miss = miss_fraction * p.d_hor_m
        where2 = (where[0] + side[0] * miss, where[1] + side[1] * miss)
        alt = self._alt()
        m1 = self._motion(where, c1, s1, alt, climb1, t_cpa)
        m2 = self._motion(where2, c2 % 360.0, s2, alt + dz, climb2, t_cpa)
        return [self._make(kinds[0], m1), self._make(kinds[1], m2)]

    def background(self, is_vehicle: bool) -> list[Spec]:
        rng, half = self.rng, self.p.area_m / 2.0
        where = (rng.uniform(-half, half), rng.uniform(-half, half))
        high = not is_vehicle and rng.random() < 0.5
        alt = self.station.alt_m + rng.uniform(1500.0, 4000.0) if high else self._alt()
        climb = rng.uniform(-2.0, 2.0) if rng.random() < 0.3 else 0.0
        motion = self._motion(where, rng.uniform(0.0, 360.0), self._speed(is_vehicle), alt, climb,
                              rng.uniform(0.0, self.p.duration_s))
        if is_vehicle:
            return [self._vehicle(motion)]
        return [self._traffic(motion, "pressure" if high and rng.random() < 0.4 else "geometric")]

    def _make(self, is_vehicle: bool, motion: MotionSpec) -> Spec:
        return self._vehicle(motion) if is_vehicle else self._traffic(motion)

    # ---- acceptance ----------------------------------------------------------------
    def _conflicts(self, group: Sequence[Spec], scale: float, d_hor_extra: float = 0.0,
                   d_ver_extra: float = 0.0) -> list[TrueConflict]:
        """Conflicts that involve at least one member of ``group`` (with the placed tracks or each other)."""
        new = [(s.track_id, _legs(s)) for s in group]
        old = [(s.track_id, _legs(s)) for s in self.placed]
        d_hor = self.p.d_hor_m * scale + d_hor_extra
        d_ver = self.p.d_ver_m * scale + d_ver_extra
        return conflicts(new, 0.0, self.p.horizon_s, d_hor, d_ver, others=old)

    def acceptable(self, group: Sequence[Spec], background: bool) -> bool:
        p = self.p
        floor = self.station.alt_m + 20.0
        for s in group:
            ends = (s.motion.alt_m, s.motion.alt_m + s.motion.climb_mps * p.horizon_s)
            if min(ends) < floor or max(ends) > _CEILING_M:
                return False
        if background:
            return not self._conflicts(group, 1.0 + _BACKGROUND_SLACK)
        inner = {(c.a, c.b) for c in self._conflicts(group, 1.0 - _ZONE_SLACK)}
        outer = {(c.a, c.b) for c in self._conflicts(group, 1.0 + _ZONE_SLACK)}
        if inner != outer:
            return False
        nominal = self._conflicts(group, 1.0)
        if any(c.t_in_s < p.margin_s or c.t_in_s > p.duration_s - p.margin_s for c in nominal):
            return False
        for sign in (-1.0, 1.0):
            jittered = {(c.a, c.b): c.t_in_s
                        for c in self._conflicts(group, 1.0, sign * _JITTER_HOR_M, sign * _JITTER_VER_M)}
            if any(abs(jittered.get((c.a, c.b), math.inf) - c.t_in_s) > _T_IN_SENSITIVITY_S for c in nominal):
                return False
        return True

    def place(self, make: Callable[[], list[Spec]], background: bool, what: str) -> None:
        """Place one group from ``make``, retrying until it is acceptable."""
        for _ in range(_ATTEMPTS):
            saved = (self._next_sysid, set(self._icaos))
            group = make()
            if self.acceptable(group, background):
                self.placed += group
                return
            self._next_sysid, self._icaos = saved
        raise ScenarioError("generating encounters", f"could not place {what} in {_ATTEMPTS} attempts: "
                                                     "the area is too crowded for the zone")


def generate(p: EncounterParams) -> Scenario:
    """The random encounter scenario for ``p`` (deterministic in ``p.seed``)."""
    b = _Builder(p)
    if p.pairs + p.extra_vehicles > 255:
        raise ScenarioError("generating encounters", "more than 255 vehicles (MAVLink sysids)")
    for i in range(p.pairs):
        category = CATEGORIES[i % len(CATEGORIES)]
        b.place(functools.partial(b.pair, category), False, f"pair {i} ({category})")
    for i in range(p.extra_vehicles + p.extra_traffic):
        is_vehicle = i < p.extra_vehicles
        b.place(functools.partial(b.background, is_vehicle), True, f"background track {i}")
    vehicles = tuple(s for s in b.placed if isinstance(s, VehicleSpec))
    traffic = tuple(s for s in b.placed if isinstance(s, TrafficSpec))
    if not vehicles:  # ADS-B is relayed by a vehicle: give the fleet a quiet one, far above everything
        vehicles = (VehicleSpec(b._next_sysid, MotionSpec((0.0, 0.0), b.station.alt_m + 9000.0, 0.0,
                                                          velocity_mps=(0.0, 0.0))),)
    return Scenario(p.name or f"encounters-seed{p.seed}", p.duration_s, b.station, vehicles, traffic,
                    p.start_unix_s, f"random encounters: seed {p.seed}, {p.pairs} pairs, zone "
                                    f"{p.d_hor_m} m / {p.d_ver_m} m")


def detection_config(p: EncounterParams) -> dict[str, float | int]:
    return {"horizontal_separation_m": p.d_hor_m, "vertical_separation_m": p.d_ver_m,
            "lookahead_s": p.lookahead_s, "max_horizontal_speed_mps": 100.0, "max_vertical_speed_mps": 10.0,
            "cycle_s": 1.0, "confirm_cycles": 3, "track_timeout_s": 10.0}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sitl_fixtures.encounters", description=__doc__.split("\n\n")[0])
    d = EncounterParams(seed=0)
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--out", type=Path, help="tlog to write")
    ap.add_argument("--truth", type=Path, help="truth JSON to write")
    ap.add_argument("--config-out", type=Path, help="gcs config TOML to write (station, detection zone)")
    ap.add_argument("--scenario-out", type=Path, help="the scenario TOML (for the live simulator)")
    ap.add_argument("--pairs", type=int, default=d.pairs)
    ap.add_argument("--extra-vehicles", type=int, default=d.extra_vehicles)
    ap.add_argument("--extra-traffic", type=int, default=d.extra_traffic)
    ap.add_argument("--duration-s", type=float, default=d.duration_s)
    ap.add_argument("--margin-s", type=float, default=d.margin_s)
    ap.add_argument("--area-m", type=float, default=d.area_m)
    ap.add_argument("--d-hor-m", type=float, default=d.d_hor_m)
    ap.add_argument("--d-ver-m", type=float, default=d.d_ver_m)
    ap.add_argument("--lookahead-s", type=float, default=d.lookahead_s)
    ap.add_argument("--start-unix-s", type=float, default=d.start_unix_s)
    ap.add_argument("--name", default="")
    a = ap.parse_args(argv)
    p = EncounterParams(a.seed, a.pairs, a.extra_vehicles, a.extra_traffic, a.duration_s, a.margin_s, a.area_m,
                        a.d_hor_m, a.d_ver_m, a.lookahead_s, a.start_unix_s, a.name)
    try:
        s = generate(p)
        if a.scenario_out:
            command = " ".join(["python -m sitl_fixtures.encounters", *(argv if argv is not None else sys.argv[1:])])
            a.scenario_out.write_text(f"# Generated by: {command}\n\n" + scenario_to_toml(s), encoding="utf-8")
        if a.out:
            record_tlog(s, a.out)
        truth = scenario_truth(s, p.d_hor_m, p.d_ver_m)
        if a.truth:
            write_truth(truth, a.truth)
        if a.config_out:
            a.config_out.write_text(gcs_config_toml(s.station, detection_config(p),
                                                    f"gcs config for {s.name}"), encoding="utf-8")
    except (GcsError, OSError) as exc:
        print(f"encounters: {exc}", file=sys.stderr)
        return 1
    print(f"{s.name}: {len(s.vehicles)} vehicles, {len(s.traffic)} traffic, {len(truth.conflicts)} true conflicts",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
